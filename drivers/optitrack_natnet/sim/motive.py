"""A simulated OptiTrack Motive: a NatNet server that streams real NatNet datagrams.

It answers the command channel as Motive does (natnet.md §3-§4): CONNECT -> SERVERINFO (with a
clock frequency and the data port/multicast group), REQUEST_MODELDEF -> MODELDEF of every rigid
body (the simulated drones and any static obstacles), requests (``FrameRate``,
``UnitsToMillimeters``, ``CurrentMode``, ``Bitstream``, ``Bitstream,x.y`` to switch the stream
version, ``SubscribeToData``, ...; anything else gets NAT_UNRECOGNIZED_REQUEST), ECHOREQUEST ->
ECHORESPONSE in its tick clock, KEEPALIVE and DISCONNECT. Frames go either to the multicast group
from the data port, or unicast to every client whose command packets (keep-alives) arrived in the
last ``unicast_timeout_s``, from the command socket, where Motive sends them (natnet.md §2).

Poses come from a callback (so this module needs nothing of the radio side): each frame it asks
for the true world poses (Z up, SI, scalar-first quaternions), converts them to Motive's streaming
frame (Y-up by default), and adds what a real system adds: measurement noise on position and
attitude, a mean marker error, the exposure-to-transmit latency (the frame is sent that long after
its mid-exposure time, and the tick stamps say so), and the occlusions and dropped frames a
scenario schedules. Frames are paced on the monotonic clock at 100, 120, 240 or 360 Hz; the tick
clock is the monotonic clock times the clock frequency, the same domain as the echo replies.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import logging
import math
import selectors
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from groundstation.drivers.optitrack_natnet.axes import AxisConvention
from groundstation.drivers.optitrack_natnet.natnet_codec import (
    decode_packet,
    encode_echo_response,
    encode_frame,
    encode_model_definitions,
    encode_response_float,
    encode_response_int,
    encode_response_string,
    encode_server_info,
    encode_unrecognized_request,
    is_supported_version,
)
from groundstation.drivers.optitrack_natnet.natnet_types import (
    Connect,
    Disconnect,
    EchoRequest,
    FrameOfData,
    KeepAlive,
    ModelDefinitions,
    NatNetDecodeError,
    NatNetVersion,
    Request,
    RequestModelDef,
    RigidBody,
    RigidBodyDescription,
    ServerInfo,
)
from groundstation.drivers.rate_limited_log import RateLimitedLog

log = logging.getLogger(__name__)

SUPPORTED_RATES_HZ = (100.0, 120.0, 240.0, 360.0)
SEND_LATE_BINS_MS = (0.5, 1.0, 2.0, 5.0, 10.0, 50.0, math.inf)
DEFAULT_COMMAND_PORT = 1510
DEFAULT_DATA_PORT = 1511
DEFAULT_MULTICAST_GROUP = "239.255.42.99"
#: Motive version reported for each NatNet stream version (app version field of SERVERINFO). Only
#: Motive 2.1 -> NatNet 3.0 is seen in a capture (natnet.md §4.1, CAP); the others are plausible
#: pairings, not documented ones (4.2 <- Motive 3.3: the Motive 3.3 MODELDEF that broke a 4.1-only
#: decoder in python-natnet-client PR #5, natnet.md §6). The client never reads this field.
_MOTIVE_FOR = {(3, 0): (2, 1, 0, 0), (3, 1): (2, 3, 0, 0), (4, 0): (3, 0, 0, 0), (4, 1): (3, 1, 0, 0),
               (4, 2): (3, 3, 0, 0)}


@dataclass(frozen=True)
class MotiveBody:
    """One rigid body's true pose in the ground station's world frame."""

    id: int
    name: str
    position: tuple[float, float, float]
    """World position [m], z up."""
    quaternion: tuple[float, float, float, float]
    """Body-to-world unit quaternion, scalar first [w, x, y, z]."""


@dataclass(frozen=True)
class MocapNoise:
    """Measurement noise of the simulated system (OptiTrack with a few cameras: sub-millimetre)."""

    position_std_m: float = 0.0002
    attitude_std_rad: float = 0.002
    """Standard deviation of a small random rotation applied to each body, per axis [rad]."""
    mean_marker_error_m: float = 0.0003

    def __post_init__(self) -> None:
        for name in ("position_std_m", "attitude_std_rad", "mean_marker_error_m"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0.0:
                raise ValueError(f"MocapNoise.{name} must be a finite number >= 0, got {v!r}")


NO_NOISE = MocapNoise(0.0, 0.0, 0.0)


@dataclass(frozen=True)
class MocapEvent:
    """A scheduled tracking problem, in seconds since the server started.

    ``kind``: ``"drop"`` (no frame is sent at all), ``"invalid"`` (the body is sent with
    tracking-valid cleared and its last valid pose, as Motive does when it loses it) or
    ``"missing"`` (the body is absent from the frames). ``body_id`` None means every body.
    """

    start_s: float
    end_s: float
    kind: str
    body_id: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("drop", "invalid", "missing"):
            raise ValueError(f"MocapEvent.kind must be 'drop', 'invalid' or 'missing', got {self.kind!r}")
        if not (math.isfinite(self.start_s) and self.end_s >= self.start_s):
            raise ValueError(f"MocapEvent needs finite start <= end, got {self.start_s}, {self.end_s}")

    def active(self, t: float, body_id: int | None = None) -> bool:
        return self.start_s <= t < self.end_s and (self.body_id is None or body_id is None
                                                     or self.body_id == body_id)


@dataclass(frozen=True)
class MotiveConfig:
    """Settings of the simulated Motive."""

    natnet_version: str = "4.1"
    rate_hz: float = 120.0
    up_axis: str = "y"
    host: str = "127.0.0.1"
    command_port: int = DEFAULT_COMMAND_PORT
    """0 picks a free port (tests)."""
    data_port: int = DEFAULT_DATA_PORT
    multicast: bool = False
    """Stream to the multicast group (Motive's default Transmission Type) instead of unicast to
    the clients that keep sending keep-alives."""
    multicast_group: str = DEFAULT_MULTICAST_GROUP
    clock_frequency_hz: int = 10_000_000
    noise: MocapNoise = field(default_factory=MocapNoise)
    latency_s: float = 0.004
    """Mid-exposure to transmit [s]."""
    camera_latency_s: float = 0.003
    """Mid-exposure to the cameras' data reaching Motive [s] (part of ``latency_s``)."""
    unicast_timeout_s: float = 5.0
    """Unicast clients that sent nothing for this long stop receiving frames."""
    seed: int = 0
    announce_version: str | None = None
    """Bad input: the NatNet version SERVERINFO announces and the ``Bitstream`` query answers instead
    of ``natnet_version`` (e.g. ``"5.0"``, a Motive newer than the station, or ``"2.10"``). Frames and
    model definitions stay in ``natnet_version``'s layout (an unknown version's cannot be built): a
    client that trusts the announcement cannot decode them and must not. A ``Bitstream,x.y`` request
    for a version this simulator streams switches to it and ends the announcement, as pinning the
    bitstream does."""

    def __post_init__(self) -> None:
        if not is_supported_version(self.natnet_version) or NatNetVersion.parse(
                self.natnet_version) < NatNetVersion(3, 0):
            raise ValueError(f"simulated Motive streams NatNet 3.0, 3.1, 4.0, 4.1 or 4.2, "
                             f"got {self.natnet_version!r}")
        if self.announce_version is not None:
            try:
                NatNetVersion.parse(self.announce_version)
            except ValueError:
                raise ValueError(f"announce_version must be a NatNet version such as \"5.0\", got "
                                 f"{self.announce_version!r}") from None
        if self.rate_hz not in SUPPORTED_RATES_HZ:
            raise ValueError(f"rate_hz must be one of {SUPPORTED_RATES_HZ}, got {self.rate_hz!r}")
        AxisConvention(self.up_axis)
        if not 0.0 <= self.camera_latency_s <= self.latency_s < 1.0:
            raise ValueError("latencies must satisfy 0 <= camera_latency_s <= latency_s < 1 s, got "
                             f"{self.camera_latency_s}, {self.latency_s}")
        if self.clock_frequency_hz <= 0:
            raise ValueError(f"clock_frequency_hz must be > 0, got {self.clock_frequency_hz}")


@dataclass
class MotiveStats:
    frames_built: int = 0
    frames_sent: int = 0
    frames_dropped: int = 0
    commands: int = 0
    malformed_commands: int = 0
    unicast_clients: int = 0
    max_send_late_s: float = 0.0
    """The latest a frame left after its scheduled send time (mid-exposure + latency) [s]."""
    send_late_hist: list[int] = field(default_factory=lambda: [0] * len(SEND_LATE_BINS_MS))
    """Frames whose send was late by at most each of :data:`SEND_LATE_BINS_MS` (the last: later)."""

    def note_send_late(self, late_s: float) -> None:
        self.max_send_late_s = max(self.max_send_late_s, late_s)
        ms = late_s * 1e3
        for k, edge in enumerate(SEND_LATE_BINS_MS):
            if ms <= edge:
                self.send_late_hist[k] += 1
                return
        self.send_late_hist[-1] += 1

    def send_late_summary(self) -> dict:
        """Frame send lateness [ms]: the maximum and the share of frames within 1 and 5 ms."""
        total = sum(self.send_late_hist) or 1
        within = dict(zip(SEND_LATE_BINS_MS, itertools.accumulate(self.send_late_hist), strict=True))
        return {"frames": sum(self.send_late_hist), "max_ms": round(self.max_send_late_s * 1e3, 2),
                "within_1ms": round(within[1.0] / total, 4), "within_5ms": round(within[5.0] / total, 4)}


@dataclass(frozen=True)
class MotiveBodies:
    """The true poses of several rigid bodies as arrays (what a pose source returns at fleet scale:
    one array copy instead of one :class:`MotiveBody` per body and frame)."""

    ids: tuple[int, ...]
    names: tuple[str, ...]
    positions: np.ndarray
    """(N, 3) world positions [m], z up."""
    quaternions: np.ndarray
    """(N, 4) body-to-world unit quaternions, scalar first [w, x, y, z]."""

    @staticmethod
    def of(bodies: Sequence[MotiveBody] | MotiveBodies) -> MotiveBodies:
        if isinstance(bodies, MotiveBodies):
            return bodies
        bodies = list(bodies)
        return MotiveBodies(tuple(b.id for b in bodies), tuple(b.name for b in bodies),
                            np.array([b.position for b in bodies], dtype=np.float64).reshape(-1, 3),
                            np.array([b.quaternion for b in bodies], dtype=np.float64).reshape(-1, 4))

    def __len__(self) -> int:
        return len(self.ids)

    def plus(self, other: MotiveBodies) -> MotiveBodies:
        if not len(other):
            return self
        return MotiveBodies(self.ids + other.ids, self.names + other.names,
                            np.concatenate((self.positions, other.positions)),
                            np.concatenate((self.quaternions, other.quaternions)))


class MotiveFrameBuilder:
    """The pure part: true poses and a time -> a FrameOfData in Motive's frame, with noise.

    ``rng`` drives the noise (seeded: the same seed gives the same frames). The bodies of a frame
    are converted together (one noise draw per quantity for all tracked bodies): at 10 bodies and
    120 Hz a per-body conversion cost about 6 % of a core."""

    def __init__(self, config: MotiveConfig, rng: np.random.Generator,
                 events: Sequence[MocapEvent] = ()) -> None:
        self.config = config
        self.rng = rng
        self.events = tuple(events)
        self.axes = AxisConvention(config.up_axis)
        self._last_valid: dict[int, RigidBody] = {}
        self.frame_number = 0

    def is_dropped(self, t: float) -> bool:
        return any(e.kind == "drop" and e.active(t) for e in self.events)

    def build(self, bodies: Sequence[MotiveBody] | MotiveBodies, t: float, mid_exposure_ticks: int,
              transmit_ticks: int, params: int = 0) -> FrameOfData:
        cfg = self.config
        noise = cfg.noise
        self.frame_number += 1
        arr = MotiveBodies.of(bodies)
        n = len(arr)
        # per body: 0 tracked, 1 invalid (last valid pose, tracking-valid cleared), 2 missing
        state = [0] * n
        if self.events:
            for k, body_id in enumerate(arr.ids):
                if any(e.kind == "missing" and e.active(t, body_id) for e in self.events):
                    state[k] = 2
                elif any(e.kind == "invalid" and e.active(t, body_id) for e in self.events):
                    state[k] = 1
        tracked = [k for k in range(n) if state[k] == 0]
        m = len(tracked)
        converted: dict[int, RigidBody] = {}
        if m:
            p = arr.positions[tracked] if m < n else arr.positions
            q = arr.quaternions[tracked] if m < n else arr.quaternions
            if noise.position_std_m > 0.0:
                p = p + self.rng.normal(0.0, noise.position_std_m, (m, 3))
            if noise.attitude_std_rad > 0.0:
                q = _perturb_all(q, self.rng.normal(0.0, noise.attitude_std_rad, (m, 3)))
            if noise.mean_marker_error_m > 0.0:
                err = np.abs(noise.mean_marker_error_m * (1.0 + 0.1 * self.rng.standard_normal(m)))
            else:
                err = np.zeros(m)
            # Motive's frame; what goes on the wire is float32: keep the frame equal to what a
            # decoder will read back
            if self.axes.up_axis == "z":
                pm = p
                qm = q[:, (1, 2, 3, 0)]
            else:                               # Y up: (x, y, z)_motive = (x, z, -y)_world
                pm = np.stack((p[:, 0], p[:, 2], -p[:, 1]), axis=1)
                qm = np.stack((q[:, 1], q[:, 3], -q[:, 2], q[:, 0]), axis=1)
            pl = pm.astype(np.float32).astype(np.float64).tolist()
            ql = qm.astype(np.float32).astype(np.float64).tolist()
            el = err.astype(np.float32).astype(np.float64).tolist()
            for j, k in enumerate(tracked):
                rb = RigidBody(arr.ids[k], tuple(pl[j]), tuple(ql[j]), el[j], 1)
                self._last_valid[arr.ids[k]] = rb
                converted[k] = rb
        rbs: list[RigidBody] = []
        for k in range(n):
            if state[k] == 2:
                continue
            if state[k] == 1:
                last = self._last_valid.get(arr.ids[k])
                pos, quat_xyzw = (last.position, last.quaternion_xyzw) if last else (
                    (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
                rbs.append(RigidBody(arr.ids[k], pos, quat_xyzw, 0.0, 0))
                continue
            rbs.append(converted[k])
        received = mid_exposure_ticks + round(cfg.camera_latency_s * cfg.clock_frequency_hz)
        return FrameOfData(
            frame_number=self.frame_number, rigid_bodies=tuple(rbs),
            timecode=0, timecode_subframe=0, timestamp=self.frame_number / cfg.rate_hz,
            camera_mid_exposure_ticks=mid_exposure_ticks, camera_data_received_ticks=received,
            transmit_ticks=transmit_ticks, precision_timestamp_secs=0,
            precision_timestamp_fraction=0, params=params)


def _perturb_all(q: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """q ⊗ Exp(phi) row by row: a small body-frame rotation error of each body ((M, 4), (M, 3))."""
    angle = np.linalg.norm(phi, axis=1)
    h = 0.5 * angle
    safe = np.where(angle > 0.0, angle, 1.0)
    s = np.where(angle > 0.0, np.sin(h) / safe, 0.0)
    w1 = np.cos(h)
    x1, y1, z1 = (phi * s[:, None]).T
    w0, x0, y0, z0 = q.T
    return np.stack((w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1, w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
                     w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1, w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1), axis=1)


class SimulatedMotive:
    """The NatNet server, in a background thread (``start``/``stop`` or a ``with`` block).

    Args:
        pose_source: returns the true world poses of all bodies now (thread-safe for the caller).
        config: version, rate, axes, ports, noise, latency.
        events: scheduled occlusions and dropped frames (seconds since :meth:`start`).
        static_bodies: extra rigid bodies that never move (obstacles), with their world poses.
        pose_at: the true world poses of all bodies at a mid-exposure time [s on ``clock``]; when
            given, each frame carries the poses at its own mid-exposure (what its timestamp says)
            instead of ``pose_source``'s whenever the frame is built (up to a millisecond or more
            later, by a varying amount: a timing error the station reads as motion).
    """

    def __init__(self, pose_source: Callable[[], Sequence[MotiveBody] | MotiveBodies],
                 config: MotiveConfig | None = None,
                 events: Sequence[MocapEvent] = (), static_bodies: Sequence[MotiveBody] = (),
                 clock: Callable[[], float] = time.monotonic,
                 pose_at: Callable[[float], Sequence[MotiveBody] | MotiveBodies] | None = None) -> None:
        self.config = config or MotiveConfig()
        self.pose_source = pose_source
        self.pose_at = pose_at
        self.static_bodies = tuple(static_bodies)
        self._static = MotiveBodies.of(self.static_bodies)
        self.clock = clock
        self.version = NatNetVersion.parse(self.config.natnet_version)
        """The layout frames and model definitions are encoded in."""
        announce = self.config.announce_version
        self.announced: NatNetVersion | None = None if announce is None else NatNetVersion.parse(announce)
        """What SERVERINFO and the ``Bitstream`` query say instead (MotiveConfig.announce_version)."""
        self.builder = MotiveFrameBuilder(self.config, np.random.default_rng(self.config.seed), events)
        self.stats = MotiveStats()
        self.log = RateLimitedLog(log)
        self._unicast: dict[tuple[str, int], float] = {}
        self._bitstream_changed = False
        self._outbox: list[tuple[float, int, bytes]] = []  # (send time, seq, datagram) heap
        self._seq = itertools.count()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self._descriptions: ModelDefinitions | None = None
        self._selector = selectors.DefaultSelector()
        cfg = self.config
        self.command_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.data_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.command_sock.bind((cfg.host, cfg.command_port))
            self.command_sock.setblocking(False)
            self.data_sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.data_sock.bind((cfg.host, 0 if cfg.data_port == 0 else cfg.data_port))
            if cfg.multicast:
                self.data_sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF,
                                          socket.inet_aton(cfg.host))
                self.data_sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
                self.data_sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
        except OSError as exc:
            self.close()
            raise ValueError(f"simulated Motive cannot listen on {cfg.host}:{cfg.command_port}/"
                             f"{cfg.data_port}: {exc.strerror}") from None
        self._selector.register(self.command_sock, selectors.EVENT_READ)
        self.command_port = self.command_sock.getsockname()[1]
        self.data_port = self.data_sock.getsockname()[1]
        self._t0 = self.clock()
        self._next_frame = self._anchor = self._t0
        self._frame_index = 0
        self._sleep = time.sleep if clock is time.monotonic else (lambda s: None)

    # ------------------------------------------------------------------ public

    @property
    def ticks_now(self) -> int:
        return round(self.clock() * self.config.clock_frequency_hz)

    def server_info(self) -> ServerInfo:
        cfg = self.config
        announced = self.announced or self.version
        return ServerInfo(
            app_name="Motive", app_version=NatNetVersion(*_MOTIVE_FOR.get(
                (announced.major, announced.minor), (3, 1, 0, 0))),
            natnet_version=announced, clock_frequency_hz=cfg.clock_frequency_hz,
            data_port=self.data_port, is_multicast=cfg.multicast,
            multicast_group=cfg.multicast_group)

    def model_definitions(self) -> ModelDefinitions:
        bodies = MotiveBodies.of(self.pose_source()).plus(self._static)
        return ModelDefinitions(rigid_bodies=tuple(
            RigidBodyDescription(name=name, id=i) for i, name in zip(bodies.ids, bodies.names, strict=True)))

    def start(self) -> SimulatedMotive:
        if self._thread is not None:
            raise RuntimeError("simulated Motive already started")
        self._t0 = self.clock()
        self._next_frame = self._anchor = self._t0
        self._frame_index = 0
        self._thread = threading.Thread(target=self._run_guarded, name="sim-motive", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self.close()

    def close(self) -> None:
        with contextlib.suppress(KeyError, ValueError):
            self._selector.unregister(self.command_sock)
        self.command_sock.close()
        self.data_sock.close()

    def __enter__(self) -> SimulatedMotive:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ loop

    def _run_guarded(self) -> None:
        try:
            while not self._stop.is_set():
                self._serve_once()
        except BaseException as exc:  # report instead of dying silently in a thread
            self.error = exc
            log.exception("simulated Motive stopped on an error")

    def _serve_once(self) -> None:
        # Frames run on their own schedule on this clock (exposure k at t0 + k / rate), whatever
        # the pose source's world is doing: the pose source must answer at once (a snapshot, never
        # a lock the world holds while it steps). epoll waits in whole milliseconds rounded up, so
        # the last millisecond before a deadline is slept instead (nanosleep).
        now = self.clock()
        wake = min(self._next_frame, self._outbox[0][0] if self._outbox else math.inf)
        wait = min(0.005, wake - now)
        if wait >= 1e-3:
            if self._selector.select(wait - 1e-3):
                self._read_commands()
        elif wait > 0.0:
            if self._selector.select(0.0):
                self._read_commands()
            self._sleep(max(0.0, wake - self.clock()))
        else:
            if self._selector.select(0.0):
                self._read_commands()
        now = self.clock()
        period = 1.0 / self.config.rate_hz
        if now >= self._next_frame:
            exposure = self._next_frame
            self._frame_index += 1
            self._next_frame = self._anchor + self._frame_index * period
            if now - self._next_frame > 0.5:  # fell far behind (paused process): resync
                self._anchor = now + period - self._frame_index * period
                self._next_frame = now + period
            self._make_frame(exposure)
        while self._outbox and self._outbox[0][0] <= self.clock():
            due, _, datagram = heapq.heappop(self._outbox)
            self._transmit(datagram, due)

    def _make_frame(self, exposure: float) -> None:
        cfg = self.config
        t = exposure - self._t0
        if self.builder.is_dropped(t):
            self.builder.frame_number += 1
            self.stats.frames_dropped += 1
            return
        poses = self.pose_source() if self.pose_at is None else self.pose_at(exposure)
        bodies = MotiveBodies.of(poses).plus(self._static)
        send_at = exposure + cfg.latency_s
        f = cfg.clock_frequency_hz
        params = 0
        if self._bitstream_changed:
            params |= 1 << 3  # "bitstream version changed" (natnet.md §5.6)
            self._bitstream_changed = False
        frame = self.builder.build(bodies, t, round(exposure * f), round(send_at * f), params)
        self.stats.frames_built += 1
        heapq.heappush(self._outbox, (send_at, next(self._seq), encode_frame(frame, self.version)))

    def _transmit(self, datagram: bytes, due: float | None = None) -> None:
        cfg = self.config
        now = self.clock()
        if due is not None:
            self.stats.note_send_late(now - due)
        sent = False
        if cfg.multicast:
            try:
                self.data_sock.sendto(datagram, (cfg.multicast_group, self.data_port))
                sent = True
            except OSError as exc:
                self.log.warn("multicast", f"simulated Motive: multicast send failed: {exc}")
        for addr, last in list(self._unicast.items()):
            if cfg.multicast:
                break  # Motive streams one way or the other
            if now - last > cfg.unicast_timeout_s:
                del self._unicast[addr]  # no keep-alive: Motive stops streaming to it
                continue
            try:
                self.command_sock.sendto(datagram, addr)
                sent = True
            except OSError:
                pass
        self.stats.unicast_clients = len(self._unicast)
        if sent:
            self.stats.frames_sent += 1

    def _read_commands(self) -> None:
        for _ in range(64):
            try:
                data, addr = self.command_sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionResetError:
                continue
            self.stats.commands += 1
            self._handle(data, addr)

    def _reply(self, datagram: bytes, addr: tuple[str, int]) -> None:
        try:
            self.command_sock.sendto(datagram, addr)
        except OSError as exc:
            self.log.warn("reply", f"simulated Motive: reply to {addr} failed: {exc}")

    def _handle(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            msg = decode_packet(data, self.version)
        except NatNetDecodeError as exc:
            self.stats.malformed_commands += 1
            self.log.warn("malformed", f"simulated Motive: bad command from {addr}: {exc}")
            return
        now = self.clock()
        if isinstance(msg, Connect):  # also Discovery
            self._unicast[addr] = now
            self._reply(encode_server_info(self.server_info()), addr)
        elif isinstance(msg, KeepAlive):
            self._unicast[addr] = now
        elif isinstance(msg, Disconnect):
            self._unicast.pop(addr, None)
        elif isinstance(msg, EchoRequest):
            self._unicast[addr] = now
            self._reply(encode_echo_response(msg.stamp, self.ticks_now), addr)
        elif isinstance(msg, RequestModelDef):
            self._reply(encode_model_definitions(self.model_definitions(), self.version), addr)
        elif isinstance(msg, Request):
            self._unicast[addr] = now
            self._reply(self._request(msg.command), addr)
        else:
            self.stats.malformed_commands += 1

    def _request(self, command: str) -> bytes:
        name, _, arg = command.partition(",")
        key = name.strip().lower()
        if key == "framerate":
            return encode_response_float(self.config.rate_hz)
        if key == "unitstomillimeters":
            return encode_response_float(1000.0)
        if key == "currentmode":
            return encode_response_int(0)  # live
        if key == "bitstream":
            if not arg:
                v = self.announced or self.version
                return encode_response_string(f"Bitstream,{v.major}.{v.minor}.{v.build}.{v.revision}")
            try:
                new = NatNetVersion.parse(arg)
            except ValueError:
                return encode_response_int(1)
            if not is_supported_version(new) or new < NatNetVersion(3, 0):
                return encode_response_int(1)
            self.version = new
            self.announced = None
            self._bitstream_changed = True
            return encode_response_int(0)
        if key in ("subscribetodata", "subscribebyid", "subscribeddataonly", "timelineplay",
                   "timelinestop", "livemode"):
            return encode_response_int(0)
        return encode_unrecognized_request(command.encode("utf-8", "replace")[:255])
