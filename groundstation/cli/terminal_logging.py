"""What the station's and its libraries' loggers print on the terminal.

Without a handler, Python prints every WARNING of any library bare on stderr (its "last resort"),
tracebacks included: cflib logs a missing Crazyradio with the driver's whole traceback. The
command line installs one handler for all of them (:func:`install_terminal_logging`):

- **one line per record**, prefixed with where it comes from (``groundstation: cflib: ...``); a
  traceback in the message or attached to the record is cut to its last line (the exception),
  never printed whole: the station reports what a user must act on itself (the check table, a
  link event), and the full text is there at DEBUG for whoever asks for it;
- **rate-limited** per source and message template: the same line at most once per
  :data:`REPEAT_PERIOD_S`, the next one saying how many were held back;
- the level from ``GROUNDSTATION_LOG`` (``debug``, ``info``, ``warning`` (the default), ``error``);
  at ``debug`` nothing is cut or held back.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Callable

REPEAT_PERIOD_S = 10.0
"""The same line (source and message template) at most once per this many seconds [s]."""

LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}
TRACEBACK_MARK = "Traceback (most recent call last)"


def source_of(name: str) -> str:
    """The short name a line is prefixed with: the library for a library (``cflib``, ``osqp``),
    ``station`` for the station's own modules."""
    top = name.split(".")[0]
    return "station" if top in ("groundstation", "root", "") else top


def one_line(record: logging.LogRecord) -> str:
    """The record's message on one line, a traceback (in the text or attached) cut to its last line."""
    try:
        text = record.getMessage()
    except Exception:          # a library's bad format arguments: show the template, not a traceback
        text = f"{record.msg} {record.args!r}"
    if TRACEBACK_MARK in text:
        head, _, tail = text.partition(TRACEBACK_MARK)
        last = tail.strip().splitlines()[-1].strip() if tail.strip() else ""
        text = f"{head.strip()} ({last})" if last else head.strip()
    if record.exc_info and record.exc_info[1] is not None:
        exc = record.exc_info[1]
        text = f"{text} ({type(exc).__name__}: {exc})"
    return " ".join(part.strip() for part in text.splitlines() if part.strip())


class OneLineFormatter(logging.Formatter):
    """``groundstation: <source>: <message on one line>``; at DEBUG the whole record, as logged."""

    def __init__(self, verbose: bool = False) -> None:
        super().__init__()
        self.verbose = verbose

    def format(self, record: logging.LogRecord) -> str:
        if self.verbose:
            return f"groundstation: {record.name}: {logging.Formatter.format(self, record)}"
        suffix = getattr(record, "held_back", 0)
        more = f" (+{suffix} like it in the last {REPEAT_PERIOD_S:g} s)" if suffix else ""
        return f"groundstation: {source_of(record.name)}: {one_line(record)}{more}"


class RepeatFilter(logging.Filter):
    """Passes a (source, template) at most once per ``period_s``; counts the rest and hands the count
    to the next line that passes (``record.held_back``)."""

    def __init__(self, period_s: float = REPEAT_PERIOD_S, clock: Callable[[], float] = time.monotonic,
                 max_keys: int = 1000) -> None:
        super().__init__()
        self.period_s, self.clock, self.max_keys = period_s, clock, max_keys
        self._last: dict[tuple[str, str], float] = {}
        self._held: dict[tuple[str, str], int] = {}

    def filter(self, record: logging.LogRecord) -> bool:
        key = (record.name, str(record.msg)[:200])
        now = self.clock()
        last = self._last.get(key)
        if last is not None and now - last < self.period_s:
            self._held[key] = self._held.get(key, 0) + 1
            return False
        if len(self._last) >= self.max_keys:        # bounded: a flood of distinct texts
            self._last.clear()
        self._last[key] = now
        record.held_back = self._held.pop(key, 0)
        return True


class StderrHandler(logging.StreamHandler):
    """A stream handler on whatever ``sys.stderr`` is when it writes (as Python's own last-resort
    handler): a test or a caller that swaps stderr is followed, a closed one never written to."""

    def __init__(self) -> None:
        logging.Handler.__init__(self)

    @property
    def stream(self):  # type: ignore[override]
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:   # StreamHandler's own setter: stderr is looked up instead
        pass


_INSTALLED: list[logging.Handler] = []


def install_terminal_logging(stream=None, environ: dict[str, str] | None = None) -> logging.Handler:
    """Give the root logger the terminal handler (once; again replaces it): on ``stream``, default
    whatever stderr is at each line. Returns the handler."""
    env = os.environ if environ is None else environ
    wanted = env.get("GROUNDSTATION_LOG", "warning").strip().lower()
    level = LEVELS.get(wanted, logging.WARNING)
    handler = StderrHandler() if stream is None else logging.StreamHandler(stream)
    verbose = level <= logging.DEBUG
    handler.setFormatter(OneLineFormatter(verbose=verbose))
    if not verbose:
        handler.addFilter(RepeatFilter())
    handler.setLevel(level)
    root = logging.getLogger()
    for old in _INSTALLED:
        root.removeHandler(old)
    _INSTALLED[:] = [handler]
    root.addHandler(handler)
    root.setLevel(level)
    if wanted not in LEVELS:
        logging.getLogger("groundstation").warning(
            "GROUNDSTATION_LOG=%r is not a level: expected one of %s; using warning", wanted,
            ", ".join(LEVELS))
    return handler
