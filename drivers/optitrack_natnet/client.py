"""asyncio NatNet client: rigid-body poses from Motive, in the ground station's Z-up world frame.

Transport (natnet.md §2): a command socket (ephemeral port) for CONNECT, requests, echoes and
keep-alives; in unicast Motive sends the frames back to that socket, so they are read there; in
multicast a second socket bound to ``('', data_port)`` joins the group on the chosen interface (on
Linux a socket bound to a unicast address does not receive group traffic). The stream's NatNet
version comes from SERVERINFO (or the version asked for with ``Bitstream,x.y``) and chooses the
layout, never Motive's version.

Every datagram is untrusted: a malformed one is counted and dropped with a rate-limited log line;
a pose that is non-finite, far from the lab, or whose quaternion norm is far from 1 is counted and
never presented; duplicate rigid-body ids in a frame keep the first; an out-of-order frame is
dropped. :meth:`NatNetClient.latest` returns a body's newest valid pose only while it is fresh.

Latency: Motive's own exposure-to-transmit latency is in every frame (tick stamps / clock
frequency); with echo-based clock sync (Cristian's algorithm, :mod:`clock_sync`) the client also
maps the mid-exposure time onto its monotonic clock, so each pose carries its exposure time and the
full exposure-to-arrival latency.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import socket
import time
from collections import deque
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, replace

from drivers.optitrack_natnet.axes import AxisConvention
from drivers.optitrack_natnet.body_health import BodyHealth, BodyTracker
from drivers.optitrack_natnet.clock_sync import ClockSync
from drivers.optitrack_natnet.natnet_codec import (
    decode_frame,
    decode_packet,
    encode_connect,
    encode_echo_request,
    encode_keepalive,
    encode_request,
    encode_request_modeldef,
    is_supported_version,
)
from drivers.optitrack_natnet.natnet_types import (
    EchoResponse,
    FrameOfData,
    MessageId,
    ModelDefinitions,
    NatNetDecodeError,
    NatNetVersion,
    Response,
    ServerInfo,
    UnrecognizedRequest,
)
from drivers.rate_limited_log import RateLimitedLog

log = logging.getLogger(__name__)

_SUPPORTED = ((3, 0), (3, 1), (4, 0), (4, 1))
#: A frame number this far behind the last one is a new numbering (restart), not a late frame.
_RESYNC_FRAMES = 1000
_MAX_FRAME_JUMP = 100
"""A frame number further ahead of the last is a discontinuity (confirmed by the next frame: after
a real gap of more than 100 frames, 0.8 s at 120 Hz, one frame is lost), not dropped frames."""
_CONFIRM_BEHIND = 3
"""This many consecutive frames in sequence behind the stream's number are the stream itself."""
_CONFIRM_FRAMES = 10
"""After a discontinuity, the next frame must be at most this far ahead for the new numbering to hold."""


class MocapError(RuntimeError):
    """The NatNet server could not be reached or configured; the message says what to check."""


@dataclass(frozen=True)
class NatNetClientConfig:
    """Where Motive is and how it streams."""

    server: str = "127.0.0.1"
    command_port: int = 1510
    multicast: bool = False
    """Receive frames from the multicast group (Motive's default) instead of unicast."""
    multicast_group: str | None = None
    """Group to join; None: the one SERVERINFO announces."""
    data_port: int | None = None
    """Multicast data port; None: the one SERVERINFO announces (1511 by default)."""
    interface: str = "0.0.0.0"
    """Local interface address to join the group on (the NIC facing Motive when there are several)."""
    up_axis: str = "y"
    """Motive's streaming Up Axis setting: ``"y"`` (default) or ``"z"``."""
    version: str | None = None
    """NatNet version to ask for with ``Bitstream,x.y`` (unicast); None: the server's."""
    connect_timeout_s: float = 2.0
    keepalive_period_s: float = 1.0
    echo_period_s: float = 0.2
    stale_after_s: float = 0.1
    """A pose older than this is not fresh (:meth:`NatNetClient.latest` returns None)."""
    max_abs_position_m: float = 50.0
    quaternion_norm_tolerance: float = 0.05
    queue_size: int = 1024

    def __post_init__(self) -> None:
        AxisConvention(self.up_axis)
        for name in ("connect_timeout_s", "keepalive_period_s", "echo_period_s", "stale_after_s",
                     "max_abs_position_m", "quaternion_norm_tolerance"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"NatNetClientConfig.{name} must be a positive number, got {v!r}")
        if not 0 < self.command_port < 65536:
            raise ValueError(f"command_port must be 1..65535, got {self.command_port}")
        if self.version is not None:
            v = NatNetVersion.parse(self.version)
            if (v.major, v.minor) not in _SUPPORTED:
                raise ValueError(f"version must be one of 3.0, 3.1, 4.0, 4.1, got {self.version!r}")


@dataclass(frozen=True)
class MocapPose:
    """One rigid body's pose from one frame, in the world frame (Z up, metres, q scalar first)."""

    body_id: int
    name: str | None
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    """Unit quaternion body -> world, [w, x, y, z] (normalised here)."""
    tracking_valid: bool
    mean_error: float
    """Motive's mean marker error [m]."""
    frame_number: int
    motive_time_s: float | None
    """Motive's frame timestamp (seconds since Motive started)."""
    receive_time: float
    """Local monotonic time the datagram arrived [s]."""
    exposure_time: float | None
    """Mid-exposure time on the local monotonic clock [s] (clock-synced), None before sync."""
    latency_s: float | None
    """Exposure to arrival [s] when clock-synced, else Motive's exposure-to-transmit; None if the
    cameras give no mid-exposure stamp."""


@dataclass(frozen=True)
class MocapHealth:
    """The client's view of the stream."""

    server: ServerInfo | None
    stream_version: NatNetVersion | None
    frames: int
    malformed: int
    invalid_poses: int
    duplicate_ids: int
    out_of_order: int
    version_mismatch: int
    last_frame_age_s: float | None
    clock_offset_s: float | None
    clock_round_trip_s: float | None
    bodies: tuple[BodyHealth, ...]


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, client: NatNetClient, channel: str) -> None:
        self.client = client
        self.channel = channel

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.client._datagram(data, addr, self.channel)

    def error_received(self, exc: Exception) -> None:
        self.client.log.warn(f"socket-{self.channel}", f"NatNet {self.channel} socket error: {exc}")


class NatNetClient:
    """Connect with ``await client.connect()``; poses via ``latest()``, and either ``poses()`` or
    ``on_pose`` (with a callback set, poses go to it and are not queued for ``poses()``)."""

    def __init__(self, config: NatNetClientConfig | None = None,
                 on_pose: Callable[[MocapPose], None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config or NatNetClientConfig()
        self.on_pose = on_pose
        self.on_datagram: Callable[[bytes, float, str], None] | None = None
        """A tap on every datagram as it arrives: (bytes, receive time on ``clock``, channel), before
        any decoding (a flight recorder's raw log). It must not raise."""
        self.clock = clock
        self.axes = AxisConvention(self.config.up_axis)
        self.log = RateLimitedLog(log, clock=clock)
        self.server_info: ServerInfo | None = None
        self.version: NatNetVersion | None = None
        self.models: ModelDefinitions | None = None
        self.frame_rate_hz: float | None = None
        self._names: dict[int, str] = {}
        self._ids: dict[str, int] = {}
        self._latest: dict[int, MocapPose] = {}
        self._trackers: dict[int, BodyTracker] = {}
        self._queue: deque[MocapPose] = deque(maxlen=self.config.queue_size)
        self._ready = asyncio.Event()
        self._pending: dict[str, asyncio.Future] = {}
        self._echo_sent: dict[int, float] = {}
        self._clock_sync: ClockSync | None = None
        self._command: asyncio.DatagramTransport | None = None
        self._data: asyncio.DatagramTransport | None = None
        self._tasks: list[asyncio.Task] = []
        self._last_frame_number: int | None = None
        self._last_frame_time: float | None = None
        self.frames = 0
        self.malformed = 0
        self.invalid_poses = 0
        self.duplicate_ids = 0
        self.out_of_order = 0
        self.version_mismatch = 0
        self.skipped_during_switch = 0
        self.frame_number_resets = 0
        self.frame_number_jumps = 0
        """Frames dropped because their number broke the stream's numbering (unconfirmed)."""
        self.corrupt_frames = 0
        """Frames dropped whole because a tracked body in them was NaN, out of the lab or not unit."""
        self._frame_candidate: int | None = None
        self._behind_run = 0
        self._behind_last = -2
        self.before_server_info = 0
        self._switching_from: NatNetVersion | None = None
        self._consecutive_bad = 0

    # ------------------------------------------------------------------ lifecycle

    async def connect(self) -> ServerInfo:
        """CONNECT, wait for SERVERINFO, fetch the model definitions and the frame rate, start
        keep-alives and clock sync, and (multicast) join the group."""
        cfg = self.config
        loop = asyncio.get_running_loop()
        try:
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _Protocol(self, "command"), local_addr=("0.0.0.0", 0), family=socket.AF_INET)
        except OSError as exc:
            raise MocapError(f"cannot open a UDP socket: {exc.strerror}") from None
        self._command = transport
        wanted = NatNetVersion.parse(cfg.version) if cfg.version else None
        info = await self._ask("serverinfo", encode_connect(wanted), retries=3)
        if not isinstance(info, ServerInfo):
            raise MocapError("the NatNet server answered CONNECT with something else")
        self.server_info = info
        self.version = info.natnet_version
        if not self._supported(self.version):
            self.log.warn("version", f"NatNet server {cfg.server} streams version {self.version}, "
                                     "which this client does not decode (3.0, 3.1, 4.0, 4.1)")
        if info.clock_frequency_hz:
            self._clock_sync = ClockSync(info.clock_frequency_hz)
        if wanted is not None and (wanted.major, wanted.minor) != (self.version.major, self.version.minor):
            reply = await self._ask("response", encode_request(f"Bitstream,{wanted.major}.{wanted.minor}"))
            if isinstance(reply, Response) and len(reply.raw) == 4 and reply.as_int() == 0:
                # Frames already on their way keep the old layout until one carries the
                # "bitstream changed" flag (natnet.md §5.6): skip those, they are not malformed.
                self._switching_from = self.version
                self.version = NatNetVersion(wanted.major, wanted.minor)
            else:
                raise MocapError(f"the NatNet server refused to stream version {cfg.version} "
                                 f"(it streams {info.natnet_version})")
        with contextlib.suppress(MocapError):
            models = await self._ask("modeldef", encode_request_modeldef())
            if isinstance(models, ModelDefinitions):
                self._set_models(models)
        with contextlib.suppress(MocapError):
            rate = await self._ask("response", encode_request("FrameRate"))
            if isinstance(rate, Response) and len(rate.raw) == 4:
                value = rate.as_float()
                self.frame_rate_hz = value if math.isfinite(value) and 0 < value < 10000 else None
        if cfg.multicast:
            await self._join_multicast(info)
        self._tasks.append(asyncio.create_task(self._keepalive_loop()))
        if self._clock_sync is not None:
            self._tasks.append(asyncio.create_task(self._echo_loop()))
        return info

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._tasks.clear()
        for transport in (self._command, self._data):
            if transport is not None:
                transport.close()
        self._command = self._data = None

    async def __aenter__(self) -> NatNetClient:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def _join_multicast(self, info: ServerInfo) -> None:
        cfg = self.config
        group = cfg.multicast_group or info.multicast_group or "239.255.42.99"
        port = cfg.data_port or info.data_port or 1511
        interface = cfg.interface
        if interface == "0.0.0.0" and cfg.server.startswith("127."):
            interface = "127.0.0.1"  # a local server sends its group traffic on the loopback
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.bind(("", port))  # not the NIC address: Linux would filter out the group's traffic
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                            socket.inet_aton(group) + socket.inet_aton(interface))
        except OSError as exc:
            sock.close()
            raise MocapError(f"cannot join multicast group {group}:{port} on interface "
                             f"{interface}: {exc.strerror} (is the group a multicast address, and "
                             "is there a route for it on that interface?)") from None
        sock.setblocking(False)
        loop = asyncio.get_running_loop()
        self._data, _ = await loop.create_datagram_endpoint(lambda: _Protocol(self, "data"), sock=sock)

    def _send(self, datagram: bytes) -> None:
        if self._command is not None:
            self._command.sendto(datagram, (self.config.server, self.config.command_port))

    async def _ask(self, kind: str, datagram: bytes, retries: int = 2) -> object:
        """Send a command and wait for the reply of ``kind`` (replies come back in order)."""
        loop = asyncio.get_running_loop()
        timeout = self.config.connect_timeout_s / retries
        for _ in range(retries):
            fut: asyncio.Future = loop.create_future()
            self._pending[kind] = fut
            self._send(datagram)
            try:
                return await asyncio.wait_for(fut, timeout)
            except TimeoutError:
                continue
            finally:
                self._pending.pop(kind, None)
        raise MocapError(f"no {kind} reply from the NatNet server at {self.config.server}:"
                         f"{self.config.command_port} within {self.config.connect_timeout_s:g} s (is "
                         "Motive running with streaming enabled, and its Local Interface set to an "
                         "address this computer can reach?)")

    async def _keepalive_loop(self) -> None:
        # Unicast streams stop without keep-alives; they cost nothing in multicast.
        while True:
            await asyncio.sleep(self.config.keepalive_period_s)
            self._send(encode_keepalive())

    async def _echo_loop(self) -> None:
        stamp = 0
        while True:
            stamp += 1
            self._echo_sent[stamp] = self.clock()
            if len(self._echo_sent) > 64:
                self._echo_sent.pop(next(iter(self._echo_sent)))
            self._send(encode_echo_request(stamp))
            await asyncio.sleep(self.config.echo_period_s)

    # ------------------------------------------------------------------ bodies

    def _set_models(self, models: ModelDefinitions) -> None:
        self.models = models
        self._names = {d.id: d.name for d in models.rigid_bodies}
        self._ids = {d.name: d.id for d in models.rigid_bodies}
        for body_id, tracker in self._trackers.items():
            tracker.name = self._names.get(body_id)

    @property
    def local_address(self) -> tuple[str, int] | None:
        """(host, port) of the socket Motive's unicast frames and replies arrive on, while connected."""
        if self._command is None:
            return None
        return self._command.get_extra_info("sockname")[:2]

    def body_id(self, body: str | int) -> int | None:
        """Resolve a rigid body by streaming id or by its name in Motive."""
        if isinstance(body, int):
            return body
        return self._ids.get(body)

    @property
    def body_names(self) -> dict[int, str]:
        """Rigid bodies Motive described (MODELDEF): streaming id → name (empty before the reply)."""
        return dict(self._names)

    def latest(self, body: str | int, max_age_s: float | None = None) -> MocapPose | None:
        """The newest valid, tracked pose of ``body`` if it is at most ``max_age_s`` old (default
        ``stale_after_s``); None otherwise (unknown body, lost tracking, silent server)."""
        body_id = self.body_id(body)
        pose = None if body_id is None else self._latest.get(body_id)
        if pose is None or not pose.tracking_valid:
            return None
        limit = self.config.stale_after_s if max_age_s is None else max_age_s
        return pose if self.clock() - pose.receive_time <= limit else None

    async def poses(self) -> AsyncIterator[MocapPose]:
        """Every valid pose as it arrives (a bounded queue: the oldest is dropped when full).
        A pose decoded before the model definitions came in (frames can overtake the MODELDEF
        reply during connect) gets its body's name here, when it is handed out, if known by then."""
        while True:
            while self._queue:
                pose = self._queue.popleft()
                if pose.name is None and pose.body_id in self._names:
                    pose = replace(pose, name=self._names[pose.body_id])
                yield pose
            self._ready.clear()
            await self._ready.wait()

    def health(self) -> MocapHealth:
        now = self.clock()
        est = self._clock_sync.estimate() if self._clock_sync else None
        return MocapHealth(
            server=self.server_info, stream_version=self.version, frames=self.frames,
            malformed=self.malformed, invalid_poses=self.invalid_poses,
            duplicate_ids=self.duplicate_ids, out_of_order=self.out_of_order,
            version_mismatch=self.version_mismatch,
            last_frame_age_s=None if self._last_frame_time is None else now - self._last_frame_time,
            clock_offset_s=est.offset_s if est else None,
            clock_round_trip_s=est.round_trip_s if est else None,
            bodies=tuple(t.snapshot(now) for t in self._trackers.values()))

    # ------------------------------------------------------------------ receive

    @staticmethod
    def _supported(version: NatNetVersion | None) -> bool:
        return version is not None and (version.major, version.minor) in _SUPPORTED

    def _datagram(self, data: bytes, addr: tuple[str, int], channel: str) -> None:
        now = self.clock()
        if self.on_datagram is not None:
            self.on_datagram(data, now, channel)
        if len(data) >= 2 and int.from_bytes(data[:2], "little") == MessageId.FRAMEOFDATA:
            self._frame_datagram(data, now)
            return
        if channel != "command":
            return
        try:
            msg = decode_packet(data, self.version)
        except NatNetDecodeError as exc:
            self.malformed += 1
            self.log.warn("malformed-command", f"NatNet: malformed reply from {addr}: {exc}")
            return
        if isinstance(msg, ServerInfo):
            if self.version is None:
                # Set it here, not after connect() resumes: frames can follow in the same batch.
                self.server_info = msg
                self.version = msg.natnet_version
            self._resolve("serverinfo", msg)
        elif isinstance(msg, ModelDefinitions):
            self._set_models(msg)
            self._resolve("modeldef", msg)
        elif isinstance(msg, Response | UnrecognizedRequest):
            self._resolve("response", msg)
        elif isinstance(msg, EchoResponse):
            sent = self._echo_sent.pop(msg.client_stamp, None)
            if sent is not None and self._clock_sync is not None:
                self._clock_sync.add(sent, now, msg.server_ticks)

    def _resolve(self, kind: str, msg: object) -> None:
        fut = self._pending.get(kind)
        if fut is not None and not fut.done():
            fut.set_result(msg)

    def _frame_datagram(self, data: bytes, now: float) -> None:
        version = self.version
        if version is None:
            self.before_server_info += 1  # not malformed: we just cannot read it yet
            return
        if not self._supported(version):
            self.malformed += 1
            self.log.warn("no-version", f"NatNet: frame in unsupported version {version}")
            return
        try:
            frame = decode_frame(data, version)
        except NatNetDecodeError as exc:
            if self._switching_from is not None:
                try:
                    decode_frame(data, self._switching_from)
                    self.skipped_during_switch += 1
                    return
                except NatNetDecodeError:
                    pass
            self.malformed += 1
            self._consecutive_bad += 1
            self._diagnose(data, exc)
            return
        self._consecutive_bad = 0
        if self._switching_from is not None and frame.bitstream_changed:
            self._switching_from = None
        if frame.tracked_models_changed and self._command is not None:
            self._send(encode_request_modeldef())  # Motive's list of models changed
        bad = self._corrupt_body(frame)
        if bad is not None:
            # Motive never streams a tracked body with a NaN, out-of-lab or non-unit pose: the frame
            # is corrupt (or not Motive's), and its number must not move the stream's numbering
            self.corrupt_frames += 1
            self.invalid_poses += 1
            self.log.warn("corrupt-frame", f"NatNet: frame {frame.frame_number} dropped: {bad}")
            return
        last = self._last_frame_number
        n = frame.frame_number
        if last is not None and not last < n <= last + _MAX_FRAME_JUMP:
            if n <= last and last - n < _RESYNC_FRAMES:
                # behind the stream: a late duplicate, unless frames keep coming in sequence behind
                # it, which is Motive's stream held back by one foreign frame numbered ahead of it
                run = self._behind_run + 1 if n == self._behind_last + 1 else 1
                self._behind_run, self._behind_last = run, n
                if run < _CONFIRM_BEHIND:
                    self.out_of_order += 1
                    return
                self._follow_new_numbering(last, n)
            else:
                # A discontinuity: Motive restarted (a big step back), or a corrupt or foreign frame
                # (a big step either way). The new numbering is followed once the next frame
                # continues it: one frame alone could otherwise hold Motive's own stream back.
                candidate, self._frame_candidate = self._frame_candidate, n
                if candidate is None or not candidate < n <= candidate + _CONFIRM_FRAMES:
                    self.frame_number_jumps += 1
                    return
                self._follow_new_numbering(last, n)
        self._frame_candidate = None
        self._behind_run = 0
        self._last_frame_number = n
        self._last_frame_time = now
        self.frames += 1
        self._frame(frame, now)

    def _diagnose(self, data: bytes, exc: NatNetDecodeError) -> None:
        """After a few undecodable frames, find out whether they decode in another version."""
        if self._consecutive_bad < 3:
            self.log.warn("malformed-frame", f"NatNet: malformed frame dropped: {exc}")
            return
        for major, minor in _SUPPORTED:
            candidate = NatNetVersion(major, minor)
            if self.version is not None and (major, minor) == (self.version.major, self.version.minor):
                continue
            try:
                decode_frame(data, candidate)
            except NatNetDecodeError:
                continue
            self.version_mismatch += 1
            self.log.warn("version-mismatch",
                          f"NatNet: frames decode as version {major}.{minor}, not the {self.version} "
                          "the server announced; dropping them (check Motive's streaming settings)",
                          level=logging.ERROR)
            return
        self.log.warn("malformed-frame", f"NatNet: malformed frame dropped: {exc}")

    def _follow_new_numbering(self, last: int, n: int) -> None:
        self.frame_number_resets += 1
        self.log.warn("frame-reset", f"NatNet: frame number went from {last} to {n}; following the new "
                                     "numbering")
        for tracker in self._trackers.values():
            tracker.last_frame = None

    def _corrupt_body(self, frame: FrameOfData) -> str | None:
        """Why a tracked rigid body of ``frame`` cannot be Motive's, or None."""
        cfg = self.config
        for rb in frame.rigid_bodies:
            if rb.tracking_valid is False:
                continue
            p, q = rb.position, rb.quaternion_xyzw
            if not all(math.isfinite(v) for v in (*p, *q)) or max(abs(v) for v in p) > cfg.max_abs_position_m:
                return f"rigid body {rb.id} has a non-finite or out-of-lab pose {p} {q}"
            norm = math.sqrt(sum(c * c for c in q))
            if abs(norm - 1.0) > cfg.quaternion_norm_tolerance:
                return f"rigid body {rb.id} quaternion norm {norm:.3f}"
        return None

    def _frame(self, frame: FrameOfData, now: float) -> None:
        clock_hz = self.server_info.clock_frequency_hz if self.server_info else None
        exposure = None
        latency = None
        mid = frame.camera_mid_exposure_ticks
        if self._clock_sync is not None and mid:
            exposure = self._clock_sync.to_local(mid)
            if exposure is not None:
                latency = now - exposure
        if latency is None and clock_hz:
            latency = frame.system_latency_s(clock_hz)
        seen: set[int] = set()
        for rb in frame.rigid_bodies:
            if rb.id in seen:
                self.duplicate_ids += 1
                self.log.warn("duplicate", f"NatNet: rigid body id {rb.id} twice in frame "
                                           f"{frame.frame_number}; keeping the first")
                continue
            seen.add(rb.id)
            tracker = self._trackers.get(rb.id)
            if tracker is None:
                tracker = self._trackers[rb.id] = BodyTracker(rb.id, self._names.get(rb.id))
            valid = rb.tracking_valid is not False
            pose = self._pose(rb, frame, now, exposure, latency) if valid else None
            tracker.update(frame.frame_number, now, valid,
                           None if latency is None else 1000.0 * latency)
            if pose is None:
                continue
            self._latest[rb.id] = pose
            if self.on_pose is None:
                # the poses() queue is for consumers that iterate; with a callback nobody would
                # drain it (it would only fill and warn)
                if len(self._queue) == self._queue.maxlen:
                    self.log.warn("queue", "NatNet: pose queue full, dropping the oldest")
                self._queue.append(pose)
                self._ready.set()
            else:
                try:
                    self.on_pose(pose)
                except Exception:  # a consumer's bug must not stop the stream
                    log.exception("NatNet pose callback raised")
        for body_id, tracker in self._trackers.items():
            if body_id not in seen:
                tracker.missing()

    def _pose(self, rb, frame: FrameOfData, now: float, exposure: float | None,
              latency: float | None) -> MocapPose:
        """A tracked body's pose in the world frame; :meth:`_corrupt_body` has already refused any
        frame whose tracked bodies are not finite, in the lab and unit quaternions."""
        p = rb.position
        q = rb.quaternion_xyzw
        n = math.sqrt(sum(c * c for c in q))
        qw = self.axes.quaternion_to_world((q[0] / n, q[1] / n, q[2] / n, q[3] / n))
        return MocapPose(
            body_id=rb.id, name=self._names.get(rb.id), position=self.axes.position_to_world(p),
            quaternion=qw, tracking_valid=True, mean_error=rb.mean_error,
            frame_number=frame.frame_number, motive_time_s=frame.timestamp, receive_time=now,
            exposure_time=exposure, latency_s=latency)

    # test/diagnostic helper
    def stream_version_supported(self) -> bool:
        return self.version is not None and is_supported_version(self.version)
