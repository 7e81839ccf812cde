"""One progress line on the terminal for the long commands (lockstep runs, benches, replay, export).

``label [##########..........]  12.4/30 s simulated  8.1x  ETA 0:02  cf1:mission`` redrawn in place on
stderr at most every :data:`REDRAW_S`, shown only when stderr is a terminal and only once the work
has taken :data:`SHOW_AFTER_S` (a run of a second or two stays as quiet as before); nothing at all
when stderr is a file or a pipe (CI logs, ``2> err.txt``). The ETA is the remaining work at the rate
measured so far. Written here rather than taken from tqdm or rich because neither is among the
product's dependencies (pyproject.toml), and the line needs the simulated-time rate beside the ETA.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO

SHOW_AFTER_S = 2.0
"""Wall time [s] before the line first appears."""
REDRAW_S = 0.2
"""At most one redraw per this many seconds [s] of wall time."""
WIDTH = 24


def _clock(seconds: float) -> str:
    whole = max(0, round(seconds))
    h, rest = divmod(whole, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class ProgressLine:
    """``update(done)`` with ``done`` of ``total`` (simulated seconds, ticks, messages: ``unit``);
    ``close()`` ends the line. ``enabled`` None: when ``stream`` is a terminal."""

    def __init__(self, label: str, total: float, unit: str = "s simulated", *, stream: TextIO | None = None,
                 enabled: bool | None = None, clock: Callable[[], float] = time.perf_counter,
                 show_rate: bool = True) -> None:
        self.label, self.total, self.unit = label, float(total), unit
        self.stream = stream if stream is not None else sys.stderr
        if enabled is None:
            isatty = getattr(self.stream, "isatty", None)
            enabled = bool(isatty and isatty())
        self.enabled = enabled
        self.clock = clock
        self.show_rate = show_rate
        self.started = clock()
        self._last_draw = -1e9
        self.drawn = False

    def text(self, done: float, extra: str = "") -> str:
        """The line for ``done`` (also what tests read)."""
        elapsed = max(self.clock() - self.started, 1e-9)
        frac = min(max(done / self.total, 0.0), 1.0) if self.total > 0 else 1.0
        bar = "#" * int(WIDTH * frac)
        rate = done / elapsed
        eta = (self.total - done) / rate if rate > 0 and done < self.total else 0.0
        if self.unit.startswith("s"):
            amount = f"{done:6.1f}/{self.total:.0f} {self.unit}"
        else:
            amount = f"{done:.0f}/{self.total:.0f} {self.unit}"
        speed = f"  {rate:.1f}x" if self.show_rate and self.unit.startswith("s simulated") else ""
        line = f"{self.label} [{bar:<{WIDTH}}] {amount}{speed}  ETA {_clock(eta)}"
        return f"{line}  {extra}" if extra else line

    def update(self, done: float, extra: str = "") -> None:
        if not self.enabled:
            return
        now = self.clock()
        if now - self.started < SHOW_AFTER_S or now - self._last_draw < REDRAW_S:
            return
        self._last_draw = now
        self.stream.write("\r" + self.text(done, extra)[:200] + "\x1b[K")
        self.stream.flush()
        self.drawn = True

    def close(self) -> None:
        """End the line (a newline, if anything was drawn)."""
        if self.drawn:
            self.stream.write("\n")
            self.stream.flush()
            self.drawn = False
