"""A bounded record of a per-tick quantity: whole-run count, mean square and maximum, and the most
recent samples (a numpy ring buffer allocated up front) for percentiles.

A session can last hours; the per-tick lists it used to keep grew by about 10 MB an hour per drone.
With :data:`DEFAULT_CAPACITY` samples kept (11 minutes at 100 Hz), the percentiles a summary gives
are over the last 11 minutes of a longer run and exact for a shorter one; RMS and maximum are
always over the whole run.
"""

from __future__ import annotations

import math

import numpy as np

DEFAULT_CAPACITY = 65_536


class RecentSamples:
    """``append`` floats; ``values()`` the retained ones oldest first; ``count``, ``rms``, ``max``
    over everything appended; ``last`` the newest; ``len()`` the count."""

    def __init__(self, capacity: int = DEFAULT_CAPACITY) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self._buf = np.zeros(capacity)
        self._buf[:] = 0.0          # touched now: the memory it takes is taken at the start
        self.count = 0
        self._sumsq = 0.0
        self.max = -math.inf
        self.last = math.nan

    def append(self, x: float) -> None:
        self._buf[self.count % self._buf.size] = x
        self.count += 1
        self._sumsq += x * x
        if x > self.max:
            self.max = x
        self.last = x

    def __len__(self) -> int:
        return self.count

    @property
    def rms(self) -> float:
        return math.sqrt(self._sumsq / self.count) if self.count else math.nan

    def values(self) -> np.ndarray:
        n, cap = self.count, self._buf.size
        if n <= cap:
            return self._buf[:n].copy()
        i = n % cap
        return np.concatenate([self._buf[i:], self._buf[:i]])
