"""Health of each rigid body as the ground station sees it: rate, latency, drops, tracking.

Fed with every decoded frame's frame number and receive time; pure (times are passed in).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

MAX_TIMES = 4096
"""Receive times kept per body for its rate: 2 s at 2 kHz, past any Motive frame rate. A stream
faster than that (only a flood can be) keeps the newest, and the rate over them stays right."""


@dataclass(frozen=True)
class BodyHealth:
    """Snapshot of one rigid body's stream."""

    id: int
    name: str | None
    rate_hz: float
    """Frames with this body per second over the last window (receive times)."""
    latency_ms: float | None
    """Latest exposure-to-arrival latency [ms] (clock-synced), or Motive's own exposure-to-
    transmit latency when no clock sync is available yet; None if neither is known."""
    dropped: int
    """Frames missing between consecutive frame numbers."""
    out_of_order: int
    """Frames that arrived with a frame number not greater than the last one (discarded)."""
    tracking_valid: bool
    tracking_lost: int
    """Times tracking went from valid to invalid (or the body vanished from the frames)."""
    last_receive_time: float
    last_frame: int


class BodyTracker:
    """Accumulates :class:`BodyHealth` of one rigid body."""

    def __init__(self, body_id: int, name: str | None = None, window_s: float = 2.0) -> None:
        self.id = body_id
        self.name = name
        self.window_s = window_s
        self._times: deque[float] = deque(maxlen=MAX_TIMES)
        self.last_frame: int | None = None
        self.dropped = 0
        self.out_of_order = 0
        self.tracking_valid = False
        self.tracking_lost = 0
        self.latency_ms: float | None = None
        self.last_receive_time = float("nan")

    def accept(self, frame_number: int) -> bool:
        """Order check: False (and counted) for a frame not newer than the last one."""
        if self.last_frame is not None and frame_number <= self.last_frame:
            self.out_of_order += 1
            return False
        return True

    def update(self, frame_number: int, receive_time: float, tracking_valid: bool,
               latency_ms: float | None) -> None:
        if self.last_frame is not None and frame_number > self.last_frame + 1:
            self.dropped += frame_number - self.last_frame - 1
        self.last_frame = frame_number
        if self.tracking_valid and not tracking_valid:
            self.tracking_lost += 1
        self.tracking_valid = tracking_valid
        self.latency_ms = latency_ms
        self.last_receive_time = receive_time
        self._times.append(receive_time)
        while self._times and receive_time - self._times[0] > self.window_s:
            self._times.popleft()

    def missing(self) -> None:
        """The body was absent from a frame (occluded or deleted in Motive)."""
        if self.tracking_valid:
            self.tracking_lost += 1
        self.tracking_valid = False

    def snapshot(self, now: float) -> BodyHealth:
        times = [t for t in self._times if now - t <= self.window_s]
        rate = 0.0
        if len(times) >= 2 and times[-1] > times[0]:
            rate = (len(times) - 1) / (times[-1] - times[0])
        if times and now - times[-1] > 2.0 / max(rate, 1.0):
            rate = 0.0 if now - times[-1] > self.window_s else rate
        return BodyHealth(self.id, self.name, rate, self.latency_ms, self.dropped, self.out_of_order,
                          self.tracking_valid, self.tracking_lost, self.last_receive_time,
                          -1 if self.last_frame is None else self.last_frame)
