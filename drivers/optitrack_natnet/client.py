"""asyncio NatNet client: rigid-body poses from Motive, in the ground station's Z-up world frame.

Transport (natnet.md §2): a command socket for CONNECT, requests, echoes and keep-alives, bound to
the configured interface (an ephemeral port; ``0.0.0.0`` only when the interface is); in unicast
Motive sends the frames back to that socket, so they are read there; in multicast a second socket
bound to ``('', data_port)`` joins the group on the chosen interface: on Linux a socket bound to a
unicast address does not receive group traffic, so this one listens on every interface and relies
on the source filter below. The stream's NatNet version comes from SERVERINFO (or the version asked
for with ``Bitstream,x.y``) and chooses the layout, never Motive's version.

Stream versions: NatNet 3.0, 3.1, 4.0, 4.1 and 4.2 (:data:`SUPPORTED_STREAM_VERSIONS`). A pinned
version (``NatNetClientConfig.version``, the station's ``mocap.version``) is asked for with the
``Bitstream,x.y`` request, which the SDK samples allow in unicast only (SDK 4.2 PacketClient.cpp
@a4627eb: ``gCanChangeBitstream`` only when not multicast; SDK 4.3 PythonSample.py @c9d37e4: "Can only
change bitstream in Unicast Mode"), so in multicast it is never sent. A server that streams a version
outside the set (NatNet 5.0, 4.3, 2.x) is refused at :meth:`NatNetClient.connect` with
:class:`UnsupportedVersionError`, one line that says what to set, and its frames are never decoded
(the layout of an unknown version is unknowable: decoding it with a known one would read garbage).

Every datagram is untrusted. With ``accept_only_server`` (default) a datagram whose source is not the
server's address (the name resolved once at connect), or a reply that is not from its command port,
is counted and dropped; a MODELDEF nobody asked for is dropped unread. A malformed datagram is
counted and dropped with a rate-limited log line; a pose that is non-finite, far from the lab, or
whose quaternion norm is far from 1 is counted and never presented; duplicate rigid-body ids in a
frame keep the first; an out-of-order frame is dropped. :meth:`NatNetClient.latest` returns a body's
newest valid pose only while it is fresh.

Per-body state (the latest pose and a :class:`BodyTracker`) is bounded whatever the stream holds:
with ``bodies`` configured, only those bodies have any; without, at most ``max_bodies``, where a
new id takes the slot of the body unseen longest only once that one has been gone for
``_EVICT_AFTER_S``, so a burst of forged ids cannot push out the bodies Motive streams every frame.
A frame's work is proportional to the bodies in it and in the frame before, never to the ids ever
seen.

Latency: Motive's own exposure-to-transmit latency is in every frame (tick stamps / clock
frequency); with echo-based clock sync (Cristian's algorithm, :mod:`clock_sync`) the client also
maps the mid-exposure time onto its monotonic clock, so each pose carries its exposure time and the
full exposure-to-arrival latency.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import logging
import math
import socket
import time
from collections import OrderedDict, deque
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, replace

from groundstation.drivers.optitrack_natnet.axes import AxisConvention
from groundstation.drivers.optitrack_natnet.body_health import BodyHealth, BodyTracker
from groundstation.drivers.optitrack_natnet.clock_sync import ClockSync
from groundstation.drivers.optitrack_natnet.natnet_codec import (
    decode_frame,
    decode_packet,
    encode_connect,
    encode_echo_request,
    encode_keepalive,
    encode_request,
    encode_request_modeldef,
    is_supported_version,
)
from groundstation.drivers.optitrack_natnet.natnet_types import (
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
from groundstation.drivers.rate_limited_log import RateLimitedLog

log = logging.getLogger(__name__)

_SUPPORTED = ((3, 0), (3, 1), (4, 0), (4, 1), (4, 2))
SUPPORTED_STREAM_VERSIONS: tuple[str, ...] = tuple(f"{a}.{b}" for a, b in _SUPPORTED)
"""The NatNet stream versions this client decodes, as ``mocap.version`` spells them."""
_SUPPORTED_TEXT = f"{SUPPORTED_STREAM_VERSIONS[0]}-{SUPPORTED_STREAM_VERSIONS[-1]}"
#: A frame number this far behind the last one is a new numbering (restart), not a late frame.
_RESYNC_FRAMES = 1000
_MAX_FRAME_JUMP = 100
"""A frame number further ahead of the last is a discontinuity (confirmed by the next frame: after
a real gap of more than 100 frames, 0.8 s at 120 Hz, one frame is lost), not dropped frames."""
_CONFIRM_BEHIND = 3
"""This many consecutive frames in sequence behind the stream's number are the stream itself."""
_CONFIRM_FRAMES = 10
"""After a discontinuity, the next frame must be at most this far ahead for the new numbering to hold."""
_EVICT_AFTER_S = 2.0
"""Without a ``bodies`` filter and with the table full, a new rigid-body id replaces the body unseen
longest only if that one has not been in a frame for this long (Motive's bodies are in every frame;
an occluded one is still listed, with tracking invalid)."""
_MODELDEF_MIN_PERIOD_S = 1.0
"""At most one MODELDEF request per this period when frames flag "tracked models changed" (a later
flag is served when the period is over): a flood of flagged frames must not make the client ask
Motive for its whole model list at the flood's rate."""
_MAX_MODELDEF_WINDOWS = 8
_RCVBUF_BYTES = 1 << 20
"""Receive buffer asked for on the sockets frames arrive on (Linux caps it at net.core.rmem_max)."""


class MocapError(RuntimeError):
    """The NatNet server could not be reached or configured; the message says what to check."""


class UnsupportedVersionError(MocapError):
    """The server streams a NatNet version this client cannot decode (``version``, e.g. "5.0");
    the message is the one line a user needs (:func:`unsupported_version_message`)."""

    def __init__(self, version: str, multicast: bool) -> None:
        super().__init__(unsupported_version_message(version, multicast))
        self.version = version


def unsupported_version_message(version: str, multicast: bool) -> str:
    """The no-go line for a stream in NatNet ``version`` that this station cannot decode."""
    newest = SUPPORTED_STREAM_VERSIONS[-1]
    fix = (f'pin a version it decodes with mocap.version = "{newest}", which works in unicast only '
           f'(mocap.multicast = false and Motive\'s Transmission Type Unicast)' if multicast else
           f'pin a version it decodes with mocap.version = "{newest}" (unicast: the station asks '
           f'Motive for it with Bitstream,{newest})')
    return f"Motive streams NatNet {version}; this station decodes NatNet {_SUPPORTED_TEXT}: {fix}"


def _short_version(v: NatNetVersion) -> str:
    return f"{v.major}.{v.minor}"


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
    """This computer's IPv4 address facing Motive (the NIC on the Motive network when there are
    several): the command socket binds to it, and the multicast group is joined on it. ``0.0.0.0``:
    any interface."""
    up_axis: str = "y"
    """Motive's streaming Up Axis setting: ``"y"`` (default) or ``"z"``."""
    version: str | None = None
    """NatNet version to ask for with ``Bitstream,x.y`` (unicast only; in multicast it is not sent,
    and a server streaming another decodable version is decoded as it announces); None: the server's."""
    connect_timeout_s: float = 2.0
    keepalive_period_s: float = 1.0
    echo_period_s: float = 0.2
    stale_after_s: float = 0.1
    """A pose older than this is not fresh (:meth:`NatNetClient.latest` returns None)."""
    max_abs_position_m: float = 50.0
    quaternion_norm_tolerance: float = 0.05
    queue_size: int = 1024
    bodies: tuple[str | int, ...] | None = None
    """The rigid bodies to keep state for and deliver, by Motive name or streaming id (a string of
    digits also matches that id, as the station's ``rigid_body`` does); every other body in the
    frames is counted in ``ignored_bodies`` and costs nothing more. None: every body (mocap-monitor),
    up to ``max_bodies``."""
    max_bodies: int = 256
    """Without ``bodies``: the most rigid bodies that have state (pose, health) at once. A new id
    beyond it is ignored (counted in ``table_full``) unless the body unseen longest has been absent
    for 2 s; then that one is evicted (``evicted_bodies``)."""
    accept_only_server: bool = True
    """Drop, and count in ``foreign_datagrams``, every datagram whose source address is not the
    server's, and every reply (not a frame) that does not come from its command port: Motive sends
    everything from its own address (frames in unicast and multicast, replies from the command
    port). Off only for a Motive PC that streams from another of its addresses than ``server``."""

    def __post_init__(self) -> None:
        AxisConvention(self.up_axis)
        try:
            ipaddress.IPv4Address(self.interface)
        except ValueError:
            raise ValueError(f"NatNetClientConfig.interface must be an IPv4 address of this computer "
                             f"(or 0.0.0.0 for any), got {self.interface!r}") from None
        if not isinstance(self.accept_only_server, bool):
            raise ValueError(f"NatNetClientConfig.accept_only_server must be true or false, got "
                             f"{self.accept_only_server!r}")
        if isinstance(self.max_bodies, bool) or not isinstance(self.max_bodies, int) \
                or not 1 <= self.max_bodies <= 65536:
            raise ValueError(f"NatNetClientConfig.max_bodies must be an integer 1..65536, got "
                             f"{self.max_bodies!r}")
        if self.bodies is not None:
            if isinstance(self.bodies, str | int) or not isinstance(self.bodies, tuple | list):
                raise ValueError(f"NatNetClientConfig.bodies must be a list of rigid-body names or "
                                 f"streaming ids, got {self.bodies!r}")
            for b in self.bodies:
                name = isinstance(b, str) and b != ""
                streaming_id = isinstance(b, int) and not isinstance(b, bool) and b >= 0
                if not (name or streaming_id):
                    raise ValueError(f"NatNetClientConfig.bodies: {b!r} is neither a rigid-body name "
                                     "nor a streaming id (an integer >= 0)")
            object.__setattr__(self, "bodies", tuple(self.bodies))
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
                raise ValueError(f"version must be one of {', '.join(SUPPORTED_STREAM_VERSIONS)}, "
                                 f"got {self.version!r}")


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
    transmit_latency_s: float | None = None
    """Motive's own mid-exposure to transmit [s] from the frame's stamps (natnet.md §7), None when
    the frame has none: what takes a pose stamped on arrival back to its exposure."""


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
    """The bodies that have state: the configured ones, or at most ``max_bodies``."""
    ignored_bodies: int = 0
    """Rigid-body entries in accepted frames that are not among the configured ``bodies``."""
    table_full: int = 0
    """Rigid-body entries ignored because ``max_bodies`` bodies, all recently seen, had state."""
    evicted_bodies: int = 0
    """Bodies whose state was dropped to make room (absent for 2 s, the table full)."""
    foreign_datagrams: int = 0
    """Datagrams dropped because they did not come from the server's address (or its command port)."""
    unsolicited_modeldefs: int = 0
    """MODELDEF datagrams dropped unread because no request of ours was waiting for one."""
    unsupported_version: str | None = None
    """The NatNet version the server streams when this client cannot decode it ("5.0"; its frames
    are dropped undecoded and :meth:`NatNetClient.connect` refused it); None otherwise."""


DRAIN_MAX = 64
"""The most datagrams read from a socket in one event-loop iteration (:class:`_Protocol`)."""


class _Protocol(asyncio.DatagramProtocol):
    """Hands each datagram to the client, and drains the socket on every ready event (at most
    :data:`DRAIN_MAX`): asyncio reads one datagram per loop iteration, so a loop that runs a 10-15 ms
    tick per iteration read about 70 of Motive's 120 frames a second, the rest queued in the
    socket, and the poses aged without bound until every drone's mocap timed out (measured with 10
    drones). The bound keeps a flood from holding the loop."""

    def __init__(self, client: NatNetClient, channel: str, sock: socket.socket | None = None) -> None:
        self.client = client
        self.channel = channel
        self._sock = sock
        """The transport's own (non-blocking) socket; asyncio's wrapper of it has no recvfrom."""

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.client._datagram(data, addr, self.channel)
        sock = self._sock
        if sock is None:
            return
        for _ in range(DRAIN_MAX - 1):
            try:
                data, addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self.error_received(exc)
                return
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
        self._trackers: OrderedDict[int, BodyTracker] = OrderedDict()
        """Per-body state, least recently seen first (without a ``bodies`` filter: the eviction order)."""
        self._present: list[int] = []
        """Ids with state in the last accepted frame: the only ones a frame can newly find missing."""
        self._wanted: frozenset[str] | None = (
            None if self.config.bodies is None else frozenset(str(b) for b in self.config.bodies))
        self._accepted: set[int] = set()
        self._update_accepted()
        self._server_addr: tuple[str, int] | None = None
        """(IPv4, command port) of the server: what replies come from and commands go to."""
        with contextlib.suppress(ValueError):
            self._server_addr = (str(ipaddress.IPv4Address(self.config.server)), self.config.command_port)
        self._modeldef_windows: deque[float] = deque(maxlen=_MAX_MODELDEF_WINDOWS)
        """Deadlines of our MODELDEF requests not yet answered: one MODELDEF accepted per request."""
        self._modeldef_next_s = -math.inf
        self._models_wanted = False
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
        self.ignored_bodies = 0
        self.table_full = 0
        self.evicted_bodies = 0
        self.foreign_datagrams = 0
        self.unsolicited_modeldefs = 0
        self.duplicate_model_names = 0
        self.unsupported_version: str | None = None

    # ------------------------------------------------------------------ lifecycle

    async def connect(self) -> ServerInfo:
        """CONNECT, wait for SERVERINFO, fetch the model definitions and the frame rate, start
        keep-alives and clock sync, and (multicast) join the group.

        Raises :class:`MocapError` when the server cannot be reached or refuses the pinned version,
        and :class:`UnsupportedVersionError` when it streams a version this client cannot decode
        (``health().unsupported_version`` says which); the sockets are closed then."""
        try:
            return await self._connect()
        except BaseException:
            await self.close()
            raise

    async def _connect(self) -> ServerInfo:
        cfg = self.config
        loop = asyncio.get_running_loop()
        self._server_addr = (await _resolve(loop, cfg.server), cfg.command_port)
        check_route(cfg.interface, self._server_addr, cfg.server)
        command = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            command.bind((cfg.interface, 0))
            command.setblocking(False)
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _Protocol(self, "command", command), sock=command)
        except OSError as exc:
            command.close()
            raise MocapError(f"cannot open a UDP socket on interface {cfg.interface}: "
                             f"{exc.strerror}") from None
        self._command = transport
        # unicast frames arrive here: a large buffer holds Motive's frames while the loop is
        # busy, rather than losing them to a full one (a flood of big forged frames fills the
        # default 208 KiB in a few datagrams); as the multicast socket's
        with contextlib.suppress(OSError):
            command.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF_BYTES)
        wanted = NatNetVersion.parse(cfg.version) if cfg.version else None
        info = await self._ask("serverinfo", encode_connect(wanted), retries=3)
        if not isinstance(info, ServerInfo):
            raise MocapError("the NatNet server answered CONNECT with something else")
        self.server_info = info
        self.version = info.natnet_version
        if info.clock_frequency_hz:
            self._clock_sync = ClockSync(info.clock_frequency_hz)
        if wanted is not None and (wanted.major, wanted.minor) != (self.version.major, self.version.minor) \
                and cfg.multicast:
            # Bitstream,x.y is unicast only (module docstring): the multicast stream is what it is
            self.log.warn("version-multicast", f"NatNet: mocap.version {cfg.version} is not asked for in "
                                               f"multicast; the server streams {self.version}")
        elif wanted is not None and (wanted.major, wanted.minor) != (self.version.major, self.version.minor):
            reply = await self._ask("response", encode_request(f"Bitstream,{wanted.major}.{wanted.minor}"))
            if isinstance(reply, Response) and len(reply.raw) == 4 and reply.as_int() == 0:
                # Frames already on their way keep the old layout until one carries the
                # "bitstream changed" flag (natnet.md §5.6): skip those, they are not malformed.
                self._switching_from = self.version
                self.version = NatNetVersion(wanted.major, wanted.minor)
            else:
                raise MocapError(f"the NatNet server refused to stream version {cfg.version} "
                                 f"(it streams {info.natnet_version})")
        if not self._supported(self.version):
            # never decoded: an unknown layout read with a known one is garbage (module docstring)
            # raised, not logged: the caller shows it (a no-go row, the monitor's error line)
            self.unsupported_version = _short_version(self.version)
            raise UnsupportedVersionError(self.unsupported_version, cfg.multicast)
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
        server_ip = self._server_addr[0] if self._server_addr else cfg.server
        if interface == "0.0.0.0" and server_ip.startswith("127."):
            interface = "127.0.0.1"  # a local server sends its group traffic on the loopback
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF_BYTES)
            # not the NIC address: Linux would not deliver the group's traffic to it. Bound to every
            # interface, this socket also gets unicast to the port: the source filter drops what is
            # not the server's (accept_only_server)
            sock.bind(("", port))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                            socket.inet_aton(group) + socket.inet_aton(interface))
        except OSError as exc:
            sock.close()
            raise MocapError(f"cannot join multicast group {group}:{port} on interface "
                             f"{interface}: {exc.strerror} (is the group a multicast address, and "
                             "is there a route for it on that interface?)") from None
        sock.setblocking(False)
        loop = asyncio.get_running_loop()
        self._data, _ = await loop.create_datagram_endpoint(lambda: _Protocol(self, "data", sock), sock=sock)

    def _send(self, datagram: bytes) -> None:
        if self._command is not None:
            # the resolved address: a host name would be looked up again on every send
            addr = self._server_addr or (self.config.server, self.config.command_port)
            self._command.sendto(datagram, addr)

    async def _ask(self, kind: str, datagram: bytes, retries: int = 2) -> object:
        """Send a command and wait for the reply of ``kind`` (replies come back in order)."""
        loop = asyncio.get_running_loop()
        timeout = self.config.connect_timeout_s / retries
        for _ in range(retries):
            fut: asyncio.Future = loop.create_future()
            self._pending[kind] = fut
            if kind == "modeldef":
                self._modeldef_windows.append(self.clock() + self.config.connect_timeout_s)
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
        """Take Motive's model list (replacing the last one, never added to it). Its size is bounded
        by one datagram: at most about 1,980 rigid-body descriptions fit in a MODELDEF (33 bytes each
        at least in 4.1, uint16 payload size). Names are unique in Motive: a repeated name or id keeps
        its first description (counted), so that one name cannot stand for several streaming ids."""
        self.models = models
        names: dict[int, str] = {}
        ids: dict[str, int] = {}
        for d in models.rigid_bodies:
            if d.id in names or d.name in ids:
                self.duplicate_model_names += 1
                self.log.warn("model-duplicate", f"NatNet: model definitions list rigid body {d.name!r} "
                                                 f"(id {d.id}) twice or under a name already used; "
                                                 "keeping the first")
                continue
            names[d.id] = d.name
            ids[d.name] = d.id
        self._names, self._ids = names, ids
        self._update_accepted()
        for body_id in [b for b in self._trackers if not self._keeps(b)]:
            del self._trackers[body_id]   # renamed in Motive: no longer a configured body
            self._latest.pop(body_id, None)
        for body_id, tracker in self._trackers.items():
            tracker.name = self._names.get(body_id)

    def _update_accepted(self) -> None:
        """The streaming ids of the configured ``bodies`` (by id, and by name once Motive named them)."""
        if self._wanted is None:
            return
        self._accepted = {int(w) for w in self._wanted if w.isdigit()}
        self._accepted.update(self._ids[w] for w in self._wanted if w in self._ids)

    def _keeps(self, body_id: int) -> bool:
        return self._wanted is None or body_id in self._accepted

    @property
    def local_address(self) -> tuple[str, int] | None:
        """(host, port) of the socket Motive's unicast frames and replies arrive on, while connected."""
        if self._command is None:
            return None
        return self._command.get_extra_info("sockname")[:2]

    def body_id(self, body: str | int) -> int | None:
        """Resolve a rigid body by streaming id or by its name in Motive; a string of digits that is
        not a name is an id (as the station's ``rigid_body`` setting)."""
        if isinstance(body, int):
            return body
        found = self._ids.get(body)
        if found is None and body.isdigit():
            return int(body)
        return found

    @property
    def body_names(self) -> dict[int, str]:
        """Rigid bodies Motive described (MODELDEF): streaming id → name (empty before the reply)."""
        return dict(self._names)

    def latest(self, body: str | int, max_age_s: float | None = None) -> MocapPose | None:
        """The newest valid, tracked pose of ``body`` if it is at most ``max_age_s`` old (default
        ``stale_after_s``); None otherwise (unknown body, lost tracking, silent server). Named as
        :meth:`poses` names it: a pose decoded before the model definitions came in gets its
        body's name when it is handed out."""
        body_id = self.body_id(body)
        pose = None if body_id is None else self._latest.get(body_id)
        if pose is None or not pose.tracking_valid:
            return None
        limit = self.config.stale_after_s if max_age_s is None else max_age_s
        if self.clock() - pose.receive_time > limit:
            return None
        if pose.name is None and body_id in self._names:
            pose = replace(pose, name=self._names[body_id])
        return pose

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
            bodies=tuple(t.snapshot(now) for t in self._trackers.values()),
            ignored_bodies=self.ignored_bodies, table_full=self.table_full,
            evicted_bodies=self.evicted_bodies, foreign_datagrams=self.foreign_datagrams,
            unsolicited_modeldefs=self.unsolicited_modeldefs,
            unsupported_version=self.unsupported_version)

    # ------------------------------------------------------------------ receive

    @staticmethod
    def _supported(version: NatNetVersion | None) -> bool:
        return version is not None and (version.major, version.minor) in _SUPPORTED

    def _datagram(self, data: bytes, addr: tuple[str, int], channel: str) -> None:
        now = self.clock()
        msg_id = int.from_bytes(data[:2], "little") if len(data) >= 2 else -1
        if self.config.accept_only_server and not self._from_server(addr, msg_id == MessageId.FRAMEOFDATA):
            return
        if self.on_datagram is not None:
            self.on_datagram(data, now, channel)
        if msg_id == MessageId.FRAMEOFDATA:
            self._frame_datagram(data, now)
            return
        if channel != "command":
            return
        if msg_id == MessageId.MODELDEF and not self._modeldef_expected(now):
            # Motive sends its model list only when asked; decoding one costs as much as ~2000
            # bodies, and taking it would rename (or unname) the flown bodies
            self.unsolicited_modeldefs += 1
            self.log.warn("modeldef-unsolicited", f"NatNet: model definitions from {addr[0]}:{addr[1]} "
                                                  "that no request asked for; dropped")
            return
        try:
            msg = decode_packet(data, self.version)
        except NatNetDecodeError as exc:
            msg = self._decode_in_old_layout(data, msg_id)
            if msg is None:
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

    def _decode_in_old_layout(self, data: bytes, msg_id: int) -> object | None:
        """A MODELDEF that does not decode in the version just switched to, read in the one switched
        from, or None: the reply to our request can still be in the old layout, as frames are until
        one is flagged (natnet.md §5.6). Between 4.1 and 4.2 only the MODELDEF differs (the 4.2
        rotation offset), so this is where that switch can show."""
        if msg_id != MessageId.MODELDEF or self._switching_from is None:
            return None
        try:
            return decode_packet(data, self._switching_from)
        except NatNetDecodeError:
            return None

    def _from_server(self, addr: tuple[str, int], is_frame: bool) -> bool:
        """Whether a datagram from ``addr`` may be the server's: its address; for a reply also its
        command port (frames may come from another port: the data port in multicast). Counted and
        logged (rate-limited, with the fix) when not."""
        server = self._server_addr
        if server is None:  # a host name not resolved yet: nothing can have arrived but a test's
            return True
        if addr[0] == server[0] and (is_frame or addr[1] == server[1]):
            return True
        self.foreign_datagrams += 1
        what = "frame" if is_frame else "datagram"
        self.log.warn("foreign", f"NatNet: dropped a {what} from {addr[0]}:{addr[1]}, not the NatNet "
                                 f"server {self.config.server} ({server[0]}, replies from port {server[1]}). "
                                 "If that is Motive streaming from another of its addresses, set the "
                                 "server to that address, or accept every sender with accept_only_server "
                                 "= false in [mocap]")
        return False

    def _modeldef_expected(self, now: float) -> bool:
        """One MODELDEF is taken per request of ours still within its timeout."""
        windows = self._modeldef_windows
        while windows and windows[0] < now:
            windows.popleft()
        if not windows:
            return False
        windows.popleft()
        return True

    def _request_models(self, now: float) -> None:
        """Ask for the model list again (frames flagged a change), at most once per period."""
        if self._command is None:
            return
        if now < self._modeldef_next_s:
            self._models_wanted = True  # served by a frame after the period
            return
        self._models_wanted = False
        self._modeldef_next_s = now + _MODELDEF_MIN_PERIOD_S
        self._modeldef_windows.append(now + self.config.connect_timeout_s)
        self._send(encode_request_modeldef())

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
        # only an accepted frame's flag counts: a dropped one is not Motive's stream
        if frame.tracked_models_changed or self._models_wanted:
            self._request_models(now)   # Motive's list of models changed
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
        """Why a tracked rigid body of ``frame`` cannot be Motive's, or None. Every body of a frame
        passes through here, so the common case is one chained comparison per body (a frame of
        1000 bodies: 0.4 ms, was 7 ms with generator expressions): a NaN fails every comparison and
        an infinity is out of range, so finiteness, the lab's bounds and the quaternion's norm
        (|q|^2 within [(1 - tol)^2, (1 + tol)^2]) are one test."""
        cfg = self.config
        lim = cfg.max_abs_position_m
        tol = cfg.quaternion_norm_tolerance
        lo, hi = max(0.0, 1.0 - tol) ** 2, (1.0 + tol) ** 2
        for rb in frame.rigid_bodies:
            x, y, z = rb.position
            qx, qy, qz, qw = rb.quaternion_xyzw
            if -lim <= x <= lim and -lim <= y <= lim and -lim <= z <= lim \
                    and lo <= qx * qx + qy * qy + qz * qz + qw * qw <= hi:
                continue
            if rb.tracking_valid is False:
                continue              # Motive's stale pose of an untracked body is not presented
            p, q = rb.position, rb.quaternion_xyzw
            if not all(math.isfinite(v) for v in (*p, *q)) or max(abs(v) for v in p) > lim:
                return f"rigid body {rb.id} has a non-finite or out-of-lab pose {p} {q}"
            return f"rigid body {rb.id} quaternion norm {math.sqrt(sum(c * c for c in q)):.3f}"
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
        transmit = frame.system_latency_s(clock_hz) if clock_hz else None
        if transmit is not None and not 0.0 <= transmit < 1.0:
            transmit = None               # stamps out of order or implausible: not used
        if latency is None:
            latency = transmit
        seen: set[int] = set()
        present: list[int] = []
        full = 0
        accepted = None if self._wanted is None else self._accepted
        ignored = 0
        locked = False
        """The table is full of bodies seen lately: no new undescribed id gets state in this frame
        (the oldest body cannot turn stale within one frame), so the rest are refused at once."""
        for rb in frame.rigid_bodies:
            if accepted is not None:
                if rb.id not in accepted:
                    ignored += 1  # not a configured body: no state, no pose, nothing more to do
                    continue
            elif locked and rb.id not in self._trackers and rb.id not in self._names:
                full += 1
                continue
            if rb.id in seen:
                self.duplicate_ids += 1
                self.log.warn("duplicate", f"NatNet: rigid body id {rb.id} twice in frame "
                                           f"{frame.frame_number}; keeping the first")
                continue
            seen.add(rb.id)
            if accepted is not None:
                tracker = self._trackers.get(rb.id)
                if tracker is None:
                    tracker = self._trackers[rb.id] = BodyTracker(rb.id, self._names.get(rb.id))
            else:
                tracker = self._admit(rb.id, now)
                if tracker is None:
                    full += 1
                    locked = True
                    continue
            present.append(rb.id)
            valid = rb.tracking_valid is not False
            pose = self._pose(rb, frame, now, exposure, latency, transmit) if valid else None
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
        self.ignored_bodies += ignored
        if full:
            self.table_full += full
            self.log.warn("table-full", f"NatNet: {full} rigid bodies of frame {frame.frame_number} ignored: "
                                        f"{len(self._trackers)} bodies (max_bodies) already have state, all "
                                        f"seen in the last {_EVICT_AFTER_S:g} s (forged ids?)")
        # a body absent from this frame: only those of the last frame can have just gone missing
        # (missing() again on one already missing would change nothing)
        for body_id in self._present:
            if body_id not in seen:
                tracker = self._trackers.get(body_id)
                if tracker is not None:
                    tracker.missing()
        self._present = present

    def _admit(self, body_id: int, now: float) -> BodyTracker | None:
        """Without a ``bodies`` filter: the tracker of ``body_id``, made if there is room (module
        docstring); None if the table is full of bodies seen lately."""
        trackers = self._trackers
        tracker = trackers.get(body_id)
        if tracker is not None:
            trackers.move_to_end(body_id)
            return tracker
        if len(trackers) >= self.config.max_bodies:
            oldest_id, oldest = next(iter(trackers.items()))
            if now - oldest.last_receive_time < _EVICT_AFTER_S and body_id not in self._names:
                return None   # counted and logged once per frame by the caller
            del trackers[oldest_id]
            self._latest.pop(oldest_id, None)
            self.evicted_bodies += 1
            self.log.warn("evicted", f"NatNet: state of rigid body id {oldest_id} dropped to make room "
                                     f"for id {body_id} ({len(trackers) + 1} bodies, max_bodies)")
        tracker = trackers[body_id] = BodyTracker(body_id, self._names.get(body_id))
        return tracker

    def _pose(self, rb, frame: FrameOfData, now: float, exposure: float | None,
              latency: float | None, transmit: float | None = None) -> MocapPose:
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
            exposure_time=exposure, latency_s=latency, transmit_latency_s=transmit)

    # test/diagnostic helper
    def stream_version_supported(self) -> bool:
        return self.version is not None and is_supported_version(self.version)


async def _resolve(loop: asyncio.AbstractEventLoop, server: str) -> str:
    """The server's IPv4 address, looked up once (commands go to it, datagrams must come from it)."""
    try:
        infos = await loop.getaddrinfo(server, None, family=socket.AF_INET, type=socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise MocapError(f"cannot resolve the NatNet server {server!r}: {exc}") from None
    if not infos:
        raise MocapError(f"the NatNet server {server!r} has no IPv4 address")
    return infos[0][4][0]


def check_route(interface: str, server_addr: tuple[str, int], server: str) -> None:
    """Raise :class:`MocapError` if a socket bound to ``interface`` cannot send to the server
    (a UDP ``connect`` only looks the route up: nothing is sent). Binding to a loopback address
    with Motive on another PC is the usual case: Linux refuses every send with EINVAL, and the
    client would only time out."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        try:
            probe.bind((interface, 0))
        except OSError as exc:
            raise MocapError(f"cannot bind the NatNet socket to interface {interface}: {exc.strerror} "
                             "(mocap.interface must be an address of this computer, or 0.0.0.0)") from None
        try:
            probe.connect(server_addr)
        except OSError as exc:
            raise MocapError(f"the NatNet server {server} ({server_addr[0]}) cannot be reached from "
                             f"interface {interface}: {exc.strerror} (set mocap.interface to this "
                             "computer's address on the Motive network, or 0.0.0.0)") from None
    finally:
        probe.close()
