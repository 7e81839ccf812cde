"""asyncio adapter of :class:`~groundstation.drivers.crazyradio.link.CrazyflieLink`.

cflib's threads hand each message to the event loop with ``call_soon_threadsafe``; the loop keeps
them in a bounded queue that drops the OLDEST message when full (counted), so a stalled consumer
never makes memory grow and never blocks cflib. Connecting runs in the default executor, so the
loop keeps running while cflib downloads the TOCs.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections import deque
from collections.abc import AsyncIterator, Callable

from groundstation.drivers.crazyradio.link import CrazyflieLink, LinkConfig
from groundstation.drivers.crazyradio.messages import ExternalPose, RpytSetpoint, TelemetryMessage


class AsyncCrazyflieLink:
    """A Crazyflie link whose telemetry is consumed with ``async for msg in link.messages()``."""

    def __init__(self, uri: str, config: LinkConfig | None = None, *, max_queued: int = 1024) -> None:
        if max_queued < 1:
            raise ValueError(f"max_queued must be >= 1, got {max_queued}")
        self.link = CrazyflieLink(uri, config, on_message=self._from_cflib_thread)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._queue: deque[TelemetryMessage] = deque(maxlen=max_queued)
        self._ready = asyncio.Event()
        self.dropped = 0

    @property
    def uri(self) -> str:
        return self.link.uri

    async def connect(self, progress: Callable[[str], None] | None = None) -> None:
        """Connect in the default executor; ``progress`` gets the link's progress lines (from that
        thread: it must be thread-safe, as ``print`` or a logger is)."""
        self._loop = asyncio.get_running_loop()
        await self._loop.run_in_executor(None, self.link.connect, progress)

    @property
    def toc_cached(self) -> bool | None:
        return self.link.toc_cached

    async def close(self) -> None:
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(None, self.link.close)

    def _from_cflib_thread(self, msg: TelemetryMessage) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # the loop is shutting down
            loop.call_soon_threadsafe(self._enqueue, msg)

    def _enqueue(self, msg: TelemetryMessage) -> None:
        if len(self._queue) == self._queue.maxlen:
            self.dropped += 1
        self._queue.append(msg)
        self._ready.set()

    async def messages(self) -> AsyncIterator[TelemetryMessage]:
        """Telemetry, link health and events, in arrival order."""
        while True:
            while self._queue:
                yield self._queue.popleft()
            self._ready.clear()
            await self._ready.wait()

    def latest_nowait(self) -> list[TelemetryMessage]:
        """Everything queued so far (non-blocking), oldest first."""
        out = list(self._queue)
        self._queue.clear()
        return out

    # Sending never blocks the loop: these only fill the link thread's mailboxes.
    def send_setpoint(self, setpoint: RpytSetpoint) -> None:
        self.link.send_setpoint(setpoint)

    def send_extpose(self, pose: ExternalPose) -> None:
        self.link.send_extpose(pose)

    def unlock_thrust(self) -> None:
        self.link.unlock_thrust()

    def stop(self) -> None:
        self.link.stop()

    def emergency_stop(self) -> None:
        self.link.emergency_stop()
