"""Rate-limited logging for bad network input: count everything, print a line at most so often.

A malformed datagram stream can arrive at hundreds per second; each kind of problem is counted
and logged at most once per ``period_s`` with the number suppressed since the last line.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable


class RateLimitedLog:
    """``log.warn(key, message)``: counts by key, emits at most one line per key per period."""

    def __init__(self, logger: logging.Logger, period_s: float = 5.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.logger = logger
        self.period_s = period_s
        self.clock = clock
        self.counts: dict[str, int] = {}
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warn(self, key: str, message: str, level: int = logging.WARNING) -> None:
        self.counts[key] = self.counts.get(key, 0) + 1
        now = self.clock()
        last = self._last.get(key)
        if last is not None and now - last < self.period_s:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        suppressed = self._suppressed.pop(key, 0)
        self._last[key] = now
        suffix = f" (+{suppressed} more since the last report)" if suppressed else ""
        self.logger.log(level, "%s%s", message, suffix)

    def total(self) -> int:
        return sum(self.counts.values())
