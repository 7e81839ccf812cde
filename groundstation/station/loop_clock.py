"""The real-time loop's clock: when each tick is due, which ticks a late loop skips, and when the
loop is too loaded to fly its fleet.

Tick k is due at ``start + k·period`` (drift-free). A tick that starts a whole period or more late
does not make up the ticks it missed back to back: each of them would act on the same mocap pose, and
running them without yielding to the event loop starves every socket the station reads. Measured
(10 simulated drones, 2 cores): a 63 ms tick at take-off, then 0.3 s of late ticks run back to back,
no NatNet datagram read in that time, and every drone's mocap timed out at once (all ten in a
controlled descent). The clock jumps to the next slot instead and counts the ticks skipped.

:class:`LoopLoad` keeps the share of its ticks the loop ran over the last window and how much of each
period the ticks' work took; :class:`OverloadGuard` turns that into a warning (rate-limited, with the
figures) and, when the loop has run less than ``land_fraction`` of its ticks for ``land_after_s``
while a drone flies, a landing of the fleet: a station that cannot keep its rate loses the mocap of
all its drones together (the fleet's estimates age at once), so it lands them while it still can.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class TickStart:
    """A tick as it starts: how late against its slot [s], and the ticks skipped to reach it."""

    lateness_s: float
    skipped: int


class TickClock:
    """Slots ``start + k·period`` on a monotonic clock [s]; a tick a whole period late skips ahead."""

    def __init__(self, start_s: float, period_s: float) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f"loop period must be a positive number of seconds, got {period_s!r}")
        self.start_s = start_s
        self.period_s = period_s
        self.k = 0
        self.skipped = 0

    @property
    def due_s(self) -> float:
        """When the next tick is due [s, clock time]."""
        return self.start_s + self.k * self.period_s

    def wait_s(self, now_s: float) -> float:
        """How long to wait before the next tick [s] (0 when it is due or late)."""
        return max(0.0, self.due_s - now_s)

    def begin(self, now_s: float) -> TickStart:
        """The next tick starts at ``now_s``: its lateness against the slot it takes (after skipping
        every slot a whole period or more in the past) and the number of slots skipped."""
        late = now_s - self.due_s
        skipped = 0
        if late >= self.period_s:
            skipped = int(late // self.period_s)
            self.k += skipped
            self.skipped += skipped
            late = now_s - self.due_s
        self.k += 1
        return TickStart(max(0.0, late), skipped)


async def next_tick(clock: TickClock, now: Callable[[], float] = time.monotonic) -> tuple[float, TickStart]:
    """Wait for ``clock``'s next slot through the event loop and start it: (the clock time [s], the
    start). Even a late tick waits (``asyncio.sleep(0)``), so that the loop reads its sockets (Motive's
    frames, the links' events, the API) between any two ticks, however far behind it is."""
    await asyncio.sleep(clock.wait_s(now()))
    t = now()
    return t, clock.begin(t)


@dataclass(frozen=True)
class LoadFigures:
    """The loop's load over its last window."""

    ran_fraction: float
    """Ticks run / ticks due (1: every tick ran)."""
    busy_fraction: float
    """The ticks' work / the window's time (1: the loop's core did nothing else)."""
    window_s: float


class LoopLoad:
    """The ticks run, the ticks skipped and the work done over the last ``window_s`` [s]."""

    def __init__(self, period_s: float, window_s: float = 1.0) -> None:
        if not (math.isfinite(window_s) and window_s >= period_s > 0.0):
            raise ValueError(f"load window must be at least one period ({period_s} s), got {window_s!r}")
        self.period_s = period_s
        self.window_s = window_s
        self._ticks: deque[tuple[float, int, float]] = deque()  # (time, skipped before it, work [s])
        self._skipped = 0
        self._work = 0.0

    def note(self, now_s: float, skipped: int, work_s: float) -> None:
        """A tick ran at ``now_s`` after skipping ``skipped`` slots; its work took ``work_s`` [s]."""
        self._ticks.append((now_s, skipped, work_s))
        self._skipped += skipped
        self._work += work_s
        while self._ticks and self._ticks[0][0] <= now_s - self.window_s:
            _, s, w = self._ticks.popleft()
            self._skipped -= s
            self._work -= w

    def figures(self) -> LoadFigures | None:
        """The window's figures; None until a whole window of ticks is in."""
        span = self._ticks[-1][0] - self._ticks[0][0] if self._ticks else 0.0
        if len(self._ticks) < 2 or span < 0.9 * self.window_s - self.period_s:
            return None
        ran = len(self._ticks)
        return LoadFigures(ran / (ran + self._skipped), min(1.0, max(0.0, self._work) / self.window_s),
                           self.window_s)


@dataclass(frozen=True)
class OverloadVerdict:
    warning: str | None
    """A sentence for the log (at most one per ``warn_every_s``), or None."""
    land: bool
    """The fleet is to land now (said once per overload)."""


class OverloadGuard:
    """Warns when the loop runs less than ``warn_fraction`` of its ticks; lands the fleet once it has
    run less than ``land_fraction`` of them for ``land_after_s`` [s] while a drone flies
    (``land_fraction`` 0: never lands)."""

    def __init__(self, drones: int, period_s: float, *, warn_fraction: float = 0.9,
                 land_fraction: float = 0.5, land_after_s: float = 2.0, warn_every_s: float = 30.0) -> None:
        if not 0.0 <= land_fraction <= warn_fraction <= 1.0:
            raise ValueError(f"overload fractions must satisfy 0 <= land ({land_fraction}) <= warn "
                             f"({warn_fraction}) <= 1")
        if not (math.isfinite(land_after_s) and land_after_s > 0.0):
            raise ValueError(f"overload land_after_s must be a positive number of seconds, "
                             f"got {land_after_s!r}")
        self.drones = drones
        self.period_s = period_s
        self.warn_fraction = warn_fraction
        self.land_fraction = land_fraction
        self.land_after_s = land_after_s
        self.warn_every_s = warn_every_s
        self._below_since: float | None = None
        self._warned_at = -math.inf
        self.landed_at: float | None = None
        """When the guard landed the fleet [s, session time] (None: it never did)."""
        self.overloaded_s = 0.0
        """Session time spent under ``warn_fraction`` [s]."""
        self.worst_fraction = 1.0
        self._last_t: float | None = None

    def describe(self, f: LoadFigures) -> str:
        rate = 1.0 / self.period_s
        return (f"the station's loop ran {100 * f.ran_fraction:.0f} % of its ticks over the last "
                f"{f.window_s:g} s ({f.ran_fraction * rate:.0f} of {rate:g} Hz for {self.drones} "
                f"drone(s); its work took {100 * f.busy_fraction:.0f} % of the time)")

    def update(self, t: float, figures: LoadFigures | None, flying: bool) -> OverloadVerdict:
        """The loop's figures at session time ``t`` [s] and whether any drone is flying."""
        dt = 0.0 if self._last_t is None else max(0.0, t - self._last_t)
        self._last_t = t
        if figures is None:
            return OverloadVerdict(None, False)
        self.worst_fraction = min(self.worst_fraction, figures.ran_fraction)
        warning = None
        if figures.ran_fraction < self.warn_fraction:
            self.overloaded_s += dt
            if t - self._warned_at >= self.warn_every_s:
                self._warned_at = t
                warning = self.describe(figures) + ": the loop cannot keep its rate with this fleet here"
        land = False
        below = self.land_fraction > 0.0 and figures.ran_fraction < self.land_fraction
        if below and flying:
            if self._below_since is None:
                self._below_since = t
            if t - self._below_since >= self.land_after_s and self.landed_at is None:
                self.landed_at = t
                land = True
                warning = (self.describe(figures) + f", under {100 * self.land_fraction:.0f} % for "
                           f"{t - self._below_since:.1f} s: landing the fleet")
        else:
            self._below_since = None
        return OverloadVerdict(warning, land)

    def summary(self) -> dict:
        return {"overloaded_s": round(self.overloaded_s, 2),
                "worst_ran_fraction": round(self.worst_fraction, 3),
                "overload_landing_t": None if self.landed_at is None else round(self.landed_at, 2)}
