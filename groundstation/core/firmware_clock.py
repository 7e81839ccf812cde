"""The Crazyflie's log timestamps on the station's clock (for the IMU samples the ESEKF integrates).

A log packet carries the firmware's milliseconds since boot (24 bits, log.c), exact to the
millisecond at the sensor, while its arrival on this computer varies with the radio and the USB
scheduling by milliseconds. The ESEKF integrates each IMU sample over the interval since the last
one, so it wants the firmware's spacing; and it compares them with mocap poses stamped on the
station's clock. So: ``station = cf + offset``, ``offset`` the smallest ``receive − cf`` seen over the
last ``window_s`` (the packets that came through fastest; a sliding minimum follows the two crystals'
drift, some 50 ppm, and a lost or queued packet only ever makes ``receive − cf`` larger). A sample is
then placed at most the link's smallest latency before it really was, never after its arrival.

:class:`MotiveClock` does the same for Motive's frame timestamps (seconds since Motive started, no
wrap): a pose is then stamped when its frame arrives at the fastest, not when a busy loop got round
to reading the socket. Stamped on reading, a loop 7 ms late put a 1 m/s drone's pose 7 mm (14 σ of
the filter's mocap noise) off its track, and the KF refused it (measured, 8-10 drones at take-off).
"""

from __future__ import annotations

import math
from collections import deque

WRAP_S = (1 << 24) / 1000.0
"""The log timestamp wraps at 2^24 ms (4.66 h)."""


class FirmwareClock:
    """Maps one Crazyflie's log timestamps [s] to the receive clock [s] (module doc)."""

    wrap_s: float | None = WRAP_S
    """The sender's clock wraps after this long [s] (None: it never wraps; any step back is a restart)."""

    def __init__(self, window_s: float = 2.0) -> None:
        if not (isinstance(window_s, int | float) and math.isfinite(window_s) and window_s > 0.0):
            raise ValueError(f"FirmwareClock window_s must be a positive number of seconds, got {window_s!r}")
        self.window_s = float(window_s)
        self._offsets: deque[tuple[float, float]] = deque()   # (receive, offset), offsets increasing
        self._last_raw: float | None = None
        self._wraps = 0
        self.restarts = 0
        """Times the firmware's clock went back (a reboot): the mapping started over."""

    def to_receive_clock(self, cf_time_s: float, receive_time: float) -> float:
        """The firmware time ``cf_time_s`` of a packet received at ``receive_time`` on the receive clock."""
        raw = float(cf_time_s)
        if self._last_raw is not None and raw < self._last_raw:
            if self.wrap_s is not None and self._last_raw - raw > self.wrap_s / 2:
                self._wraps += 1
            else:   # back by less than half a wrap: the firmware restarted
                self._wraps = 0
                self._offsets.clear()
                self.restarts += 1
        self._last_raw = raw
        cf = raw + self._wraps * (self.wrap_s or 0.0)
        offset = receive_time - cf
        q = self._offsets
        while q and q[-1][1] >= offset:
            q.pop()
        q.append((receive_time, offset))
        while q[0][0] < receive_time - self.window_s:
            q.popleft()
        return cf + q[0][1]


class MotiveClock(FirmwareClock):
    """Maps Motive's frame timestamps [s since Motive started] to the receive clock [s] (module doc):
    no wrap; a timestamp that goes back is Motive restarted, and the mapping starts over."""

    wrap_s = None
