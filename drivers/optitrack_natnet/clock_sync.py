"""Mapping Motive's tick clock to this computer's monotonic clock (natnet.md §7).

Each NAT_ECHOREQUEST carries the local send time t0; the ECHORESPONSE returns it with the
server's receive time S in ticks, and arrives at t1. With Cristian's algorithm the offset is
``S/f - (t0 + t1)/2`` with an error below half the round trip, so the samples with the smallest
round trip are kept (the minimum of a sliding window). Skew between the two clocks is tracked by
re-syncing continuously; over the few seconds of a window it is far below the mocap jitter.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class ClockEstimate:
    offset_s: float
    """server_time_s (ticks / f) - local monotonic time [s]."""
    round_trip_s: float
    """Round trip of the sample the offset comes from [s] (the offset's error is below half)."""
    samples: int


class ClockSync:
    """Offset between the server's tick clock and the local clock, from echo round trips."""

    def __init__(self, clock_frequency_hz: float, window: int = 32) -> None:
        if not clock_frequency_hz > 0:
            raise ValueError(f"clock frequency must be > 0 Hz, got {clock_frequency_hz!r}")
        self.frequency = float(clock_frequency_hz)
        self._samples: deque[tuple[float, float]] = deque(maxlen=window)  # (rtt, offset)
        self.rejected = 0

    def add(self, t_send_s: float, t_receive_s: float, server_ticks: int) -> None:
        """One echo: local send and receive times [s], the server's receive stamp [ticks]."""
        rtt = t_receive_s - t_send_s
        if not 0.0 <= rtt < 1.0:  # a reply to an old request, or clocks gone wrong
            self.rejected += 1
            return
        offset = server_ticks / self.frequency - 0.5 * (t_send_s + t_receive_s)
        self._samples.append((rtt, offset))

    def estimate(self) -> ClockEstimate | None:
        if not self._samples:
            return None
        rtt, offset = min(self._samples)
        return ClockEstimate(offset, rtt, len(self._samples))

    def to_local(self, server_ticks: int) -> float | None:
        """A server tick stamp as local monotonic time [s], or None before the first echo."""
        est = self.estimate()
        if est is None:
            return None
        return server_ticks / self.frequency - est.offset_s
