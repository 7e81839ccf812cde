"""UDP server of the simulated Crazyflies: cflib's ``udp://`` link talks to it as to a drone.

One socket per drone on ``host:base_port + i`` (default 127.0.0.1:19850, 19851, ...). One CRTP
packet per datagram; replies go from the listening socket to the LATEST sender address, because
every cflib ``open_link`` connects from a new ephemeral port (reference §1). The world and the
firmwares advance in real time (or ``speed`` times it) on the monotonic clock through the
:class:`~groundstation.drivers.crazyradio.sim.world.RealTimePacer`; datagrams are handled between 1 ms steps.

Link faults can be injected per drone while it runs: a loss probability (both directions, from a
seeded generator), an extra one-way latency, a link that goes silent, or a link the DRIVER closes:
``LinkFaults(closed=True)`` closes that drone's socket, so the client's datagrams draw ICMP "port
unreachable" and its connected UDP socket gets ECONNREFUSED. cflib's UDP receive thread then calls
the link error callback and ``Crazyflie`` closes the link: the very path of the radio driver's "Too
many packets lost" (crtp/udpdriver.py ``_UdpReceiveThread.run``; crtp/radiodriver.py lines 612-622),
which a silent UDP link never takes (the UDP driver has no retry counter). The firmware keeps
running meanwhile (its watchdog levels the drone out at 500 ms and cuts the motors at 2 s), and the
port answers again, at the same number, once the fault is cleared.

Shared radios: drones given the same radio (``radios=[0, 0, 1, ...]``, from the configuration's
``radio://N/...`` URIs) share one simulated Crazyradio
(:class:`~groundstation.drivers.crazyradio.sim.shared_radio.SharedRadio`): their packets, both ways,
pass through its per-dongle capacity, so they wait and are superseded or dropped as the radio fills,
as in the lab. A drone with no radio (``None``) talks over an ideal link, as before.

Pose snapshot: after every 1 ms step the world's poses are published (:meth:`SimServer.pose_snapshot`)
for readers in other threads (the simulated Motive), which must never wait for a world that is busy
stepping; :meth:`SimServer.world_time_at` and :meth:`PoseSnapshot.positions_at` /
:meth:`PoseSnapshot.quaternions_at` carry them to a reader's own time (a frame's mid-exposure).
"""

from __future__ import annotations

import contextlib
import dataclasses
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

from groundstation.control.parameter_error import ParameterError
from groundstation.control.vehicle.params import CRAZYFLIE_2_0_SIMULATED, CrazyflieParams
from groundstation.drivers.crazyradio.radio_capacity import RadioProfile
from groundstation.drivers.crazyradio.sim.firmware import SimFirmwareConfig, SimulatedCrazyflie
from groundstation.drivers.crazyradio.sim.fleet_firmware import firmware_backend, fleet_for, release_fleet
from groundstation.drivers.crazyradio.sim.shared_radio import LatencyStats, SharedRadio, SharedRadioConfig
from groundstation.drivers.crazyradio.sim.world import RealTimePacer, SimWorld, WorldConfig

log = logging.getLogger(__name__)

DEFAULT_BASE_PORT = 19850
IO_PERIOD_S = 2e-3
"""While the world catches up, the sockets and radios are served at least this often [s]."""


@dataclass
class LinkFaults:
    """Faults of one drone's radio link (set them at any time)."""

    loss: float = 0.0
    """Probability in [0, 1) that a datagram, in either direction, is lost."""
    extra_latency_s: float = 0.0
    """Added one-way delay [s] in each direction."""
    silent: bool = False
    """The drone neither receives nor answers (out of range, or its radio died)."""
    closed: bool = False
    """The drone's port is closed: the client's driver reports a link error and cflib closes the
    link (module docstring), as the radio driver does after a dropout."""

    def validate(self) -> None:
        for name in ("silent", "closed"):
            if not isinstance(getattr(self, name), bool):
                raise ParameterError(f"link fault {name} must be true or false, got {getattr(self, name)!r}")
        if not (0.0 <= self.loss < 1.0):
            raise ParameterError(f"packet loss must be in [0, 1), got {self.loss!r}")
        if not math.isfinite(self.extra_latency_s) or self.extra_latency_s < 0.0:
            raise ParameterError(f"extra latency must be >= 0 s, got {self.extra_latency_s!r}")


@dataclass
class LinkCounters:
    received: int = 0
    sent: int = 0
    dropped_in: int = 0
    dropped_out: int = 0
    client: tuple[str, int] | None = None
    closures: int = 0
    """Times the port was closed by a ``closed`` fault."""


@dataclass
class _Drone:
    firmware: SimulatedCrazyflie
    sock: socket.socket | None
    """None while a ``closed`` fault holds the port closed."""
    port: int
    faults: LinkFaults = field(default_factory=LinkFaults)
    counters: LinkCounters = field(default_factory=LinkCounters)
    radio: SharedRadio | None = None
    link: int = 0
    """This drone's link number on ``radio``."""


MAX_POSE_EXTRAPOLATION_S = 0.02
""":meth:`PoseSnapshot.positions_at` carries the poses at most this far [s] from the snapshot's
time: a world further behind than this is stalled, and its poses are as old as it is."""


@dataclass(frozen=True)
class PoseSnapshot:
    """The world's poses after a step (copies: safe to read from any thread without a lock)."""

    time: float
    """World time [s]."""
    positions: np.ndarray
    """(N, 3) [m]."""
    quaternions: np.ndarray
    """(N, 4) scalar first."""
    velocities: np.ndarray | None = None
    """(N, 3) [m/s] (None: not taken; :meth:`positions_at` then holds the positions)."""
    angular_velocities: np.ndarray | None = None
    """(N, 3) body rates ω_B [rad/s] (None: :meth:`quaternions_at` holds the attitudes)."""

    def _dt(self, world_t: float) -> float:
        return min(max(world_t - self.time, -MAX_POSE_EXTRAPOLATION_S), MAX_POSE_EXTRAPOLATION_S)

    def positions_at(self, world_t: float) -> np.ndarray:
        """The positions [m] at world time ``world_t`` [s], carried from the snapshot's time at its
        velocities (at most :data:`MAX_POSE_EXTRAPOLATION_S`). A reader in another thread asks for a
        time between the world's steps (a mocap frame's mid-exposure): the newest snapshot is up to a
        step old, more when the world runs late, and the last step's 1 ms at 1 m/s is a millimetre,
        twice the mocap noise the station's filter expects."""
        dt = self._dt(world_t)
        if self.velocities is None or dt == 0.0:
            return self.positions
        return self.positions + self.velocities * dt

    def quaternions_at(self, world_t: float) -> np.ndarray:
        """The attitudes (N, 4) at world time ``world_t`` [s]: q ⊗ Exp(ω_B dt) at the snapshot's body
        rates (at most :data:`MAX_POSE_EXTRAPOLATION_S`; a flip at 5 rad/s turns 5 mrad a step, the
        station's mocap yaw noise)."""
        dt = self._dt(world_t)
        if self.angular_velocities is None or dt == 0.0:
            return self.quaternions
        phi = self.angular_velocities * dt
        angle = np.linalg.norm(phi, axis=1)
        half = 0.5 * angle
        scale = np.where(angle > 0.0, np.sin(half) / np.where(angle > 0.0, angle, 1.0), 0.0)
        w1 = np.cos(half)
        x1, y1, z1 = (phi * scale[:, None]).T
        w0, x0, y0, z0 = self.quaternions.T
        q = np.stack((w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1, w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
                      w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1, w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1), axis=1)
        return q / np.linalg.norm(q, axis=1)[:, None]


LATENESS_BINS_MS = (0.5, 1.0, 2.0, 5.0, 10.0, 50.0, math.inf)


@dataclass
class LatenessStats(LatencyStats):
    """How far the world ran behind the clock [s], measured as each 1 ms step starts: its maximum
    and a histogram on :data:`LATENESS_BINS_MS` (``bench fleet``'s "never more than 5 ms")."""

    bins_ms: tuple[float, ...] = LATENESS_BINS_MS
    max_at_s: float | None = None
    """The world time of the latest step [s] (where to look for what held the world up)."""
    over_5ms_at_s: list[float] = field(default_factory=list)
    """The world times of the first steps more than 5 ms late [s] (at most 20 kept)."""

    def add_at(self, late_s: float, world_time_s: float) -> None:
        if late_s > self.max_s:
            self.max_at_s = world_time_s
        if late_s > 5e-3 and len(self.over_5ms_at_s) < 20:
            self.over_5ms_at_s.append(round(world_time_s, 3))
        self.add(late_s)

    def summary(self) -> dict:
        total = sum(self.hist) or 1
        return {"max_ms": round(self.max_s * 1e3, 3), "batches": sum(self.hist),
                "over_2ms": round(sum(self.hist[3:]) / total, 5),
                "over_5ms": round(sum(self.hist[4:]) / total, 5),
                "max_at_s": None if self.max_at_s is None else round(self.max_at_s, 3),
                "over_5ms_at_s": list(self.over_5ms_at_s)}


class SimServer:
    """Serve the firmwares of ``world`` over UDP in real time, in a background thread."""

    def __init__(self, world: SimWorld, firmwares: Sequence[SimulatedCrazyflie], *,
                 host: str = "127.0.0.1", base_port: int = DEFAULT_BASE_PORT, speed: float = 1.0,
                 seed: int = 0, radios: Sequence[int | str | None] | None = None,
                 radio_profiles: dict[int | str, RadioProfile | str] | None = None,
                 radio_config: SharedRadioConfig | None = None,
                 advance_fn: Callable[[int, Callable[[int, bytes], None]], None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        """``radios``: per drone, the simulated Crazyradio it shares (None: an ideal link of its
        own); ``radio_profiles``: each radio's protocol (default ``legacy``, what cflib 0.1.34
        speaks); ``advance_fn(steps, send)``: what advances firmwares and physics by ``steps`` 1 ms
        steps (default :func:`advance` over ``firmwares``)."""
        if len(firmwares) != world.n:
            raise ParameterError(f"need one firmware per drone: {len(firmwares)} for {world.n}")
        if not 0 < base_port <= 65535 - world.n + 1 and base_port != 0:
            raise ParameterError(f"base port {base_port} leaves no room for {world.n} drones")
        self.world = world
        self.host = host
        self.speed = speed
        self._rng = np.random.default_rng(seed)
        self._selector = selectors.DefaultSelector()
        self.drones: list[_Drone] = []
        for i, fw in enumerate(firmwares):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.bind((host, 0 if base_port == 0 else base_port + i))
            except OSError as exc:
                sock.close()
                self.close()
                raise ParameterError(f"cannot listen on udp://{host}:{base_port + i}: {exc.strerror}"
                                     " (is another simulator running?)") from None
            sock.setblocking(False)
            port = sock.getsockname()[1]
            self._selector.register(sock, selectors.EVENT_READ, i)
            self.drones.append(_Drone(fw, sock, port))
        self.clock = clock
        self.radios: dict[int | str, SharedRadio] = {}
        if radios is not None:
            if len(radios) != world.n:
                self.close()
                raise ParameterError(f"radios: one entry per drone ({world.n}), got {len(radios)}")
            members: dict[int | str, list[int]] = {}
            for i, r in enumerate(radios):
                if r is not None:
                    members.setdefault(r, []).append(i)
            profiles = radio_profiles or {}
            for k, (r, idx) in enumerate(members.items()):
                radio = SharedRadio(
                    profiles.get(r, "legacy"), len(idx),
                    deliver_up=lambda link, data, t, idx=idx: self._deliver_in(idx[link], data),
                    deliver_down=lambda link, data, t, idx=idx: self._post_out(idx[link], data),
                    config=dataclasses.replace(radio_config or SharedRadioConfig(),
                                               seed=(radio_config.seed if radio_config else seed) + k),
                    start_s=clock())
                for link, i in enumerate(idx):
                    self.drones[i].radio, self.drones[i].link = radio, link
                    radio.set_open(link, False)       # polled once a station's link is open
                self.radios[r] = radio
        self._advance_fn = advance_fn
        self.lateness = LatenessStats()
        self._snapshot = self._take_snapshot()
        self._delayed: list[tuple[float, int, str, int, bytes]] = []
        self._seq = itertools.count()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.pacer = RealTimePacer(world, speed=speed, step_fn=self._advance, max_batch=20, clock=clock)
        self.lock = threading.Lock()
        """Held while the world steps: take it to read a consistent snapshot from another thread."""
        self.error: BaseException | None = None
        self._socket_check = False
        self._now = self._io_at = clock()
        self._anchor, self._anchor_steps = clock(), 0

    # ------------------------------------------------------------------ public

    @property
    def uris(self) -> list[str]:
        """The cflib URIs of the simulated drones."""
        return [f"udp://{self.host}:{d.port}" for d in self.drones]

    def faults(self, index: int) -> LinkFaults:
        return self.drones[index].faults

    def set_faults(self, index: int, faults: LinkFaults) -> None:
        """Any thread. A ``closed`` change takes effect on the server thread's next pass (within
        about a millisecond): the socket is closed or bound again there, never under its select."""
        faults.validate()
        self.drones[index].faults = faults
        self._socket_check = True

    def counters(self, index: int) -> LinkCounters:
        return self.drones[index].counters

    def pose_snapshot(self) -> PoseSnapshot:
        """The poses after the latest step; any thread, never waits (the world may be mid-step).
        :meth:`PoseSnapshot.positions_at` with :meth:`world_time_at` gives them at a clock time."""
        return self._snapshot

    def restart_radio_counters(self) -> None:
        """The shared radios count afresh from now (any thread)."""
        with self.lock:
            for radio in self.radios.values():
                radio.restart_counters(self.clock())

    def radio_report(self, names: Sequence[str] | None = None) -> dict[str, dict]:
        """Each shared radio's load, loss and latency, and what each of its drones gets (by drone
        name when ``names`` gives one per drone). Any thread: read under :attr:`lock`."""
        out = {}
        with self.lock:
            for r, radio in self.radios.items():
                idx = [i for i, d in enumerate(self.drones) if d.radio is radio]
                out[str(r)] = radio.report([names[i] if names else str(i) for i in idx])
        return out

    def start(self) -> SimServer:
        """Run in a daemon thread until :meth:`stop`."""
        if self._thread is not None:
            raise RuntimeError("simulator server already started")
        self._thread = threading.Thread(target=self._run_guarded, name="sim-crazyflie-server",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self.close()

    def close(self) -> None:
        for d in self.drones:
            if d.sock is None:
                continue
            with contextlib.suppress(KeyError, ValueError):
                self._selector.unregister(d.sock)
            d.sock.close()
            d.sock = None
        self.drones_closed = True

    def __enter__(self) -> SimServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def run(self, duration: float | None = None) -> None:
        """Serve in the calling thread for ``duration`` seconds (None: until :meth:`stop`)."""
        end = None if duration is None else time.monotonic() + duration
        self.pacer.start()
        self._anchor, self._anchor_steps = self.pacer.clock(), self.world.step_count
        while not self._stop.is_set() and (end is None or time.monotonic() < end):
            self._serve_once()

    # ------------------------------------------------------------------ internals

    def _run_guarded(self) -> None:
        try:
            self.run()
        except BaseException as exc:  # report instead of dying silently in a thread
            self.error = exc
            log.exception("simulated Crazyflie server stopped on an error")

    def _serve_once(self) -> None:
        if self._socket_check:
            self._apply_closed_faults()
        due = self.pacer.due_steps()
        timeout = 0.0 if due > 0 else max(0.0, min(0.001, self._next_delayed() - self.clock()))
        self._service_io(timeout)
        self.pacer.poll()

    def _service_io(self, timeout: float) -> None:
        """Read the sockets (waiting at most ``timeout`` [s]), play the radios up to now, release
        the delayed datagrams."""
        ready = self._selector.select(timeout)
        self._now = self._io_at = self.clock()
        if self.radios:
            with self.lock:
                for radio in self.radios.values():
                    radio.run_until(self._now)
        for key, _ in ready:
            self._receive(key.data)
        self._release_delayed()

    def _apply_closed_faults(self) -> None:
        """(server thread) Close the sockets of drones whose link is ``closed``, bind the others'
        again (at the same port: the client's URI stays valid). A port someone else took meanwhile
        is retried on the next pass."""
        pending = False
        for i, d in enumerate(self.drones):
            if d.faults.closed and d.sock is not None:
                with contextlib.suppress(KeyError, ValueError):
                    self._selector.unregister(d.sock)
                d.sock.close()
                d.sock = None
                d.counters.closures += 1
                log.info("simulated link %d: port %d closed (link_close fault)", i, d.port)
            elif not d.faults.closed and d.sock is None:
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    sock.bind((self.host, d.port))
                except OSError:
                    sock.close()
                    pending = True
                    continue
                sock.setblocking(False)
                self._selector.register(sock, selectors.EVENT_READ, i)
                d.sock = sock
                log.info("simulated link %d: port %d open again", i, d.port)
        self._socket_check = pending

    def _next_delayed(self) -> float:
        return self._delayed[0][0] if self._delayed else math.inf

    def _receive(self, index: int) -> None:
        d = self.drones[index]
        for _ in range(64):  # bounded: never starve the physics
            if d.sock is None:
                return
            try:
                data, addr = d.sock.recvfrom(256)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionResetError:  # Windows: the client's port closed
                continue
            d.counters.received += 1
            if d.counters.client is None and d.radio is not None:
                with self.lock:
                    d.radio.set_open(d.link, True)     # a station's link polls from now on
            d.counters.client = addr
            if d.faults.silent or (d.faults.loss and self._rng.random() < d.faults.loss):
                d.counters.dropped_in += 1
                continue
            if d.faults.extra_latency_s > 0.0:
                self._delay(d.faults.extra_latency_s, "in", index, data)
            else:
                self._arrive(index, data)

    def _arrive(self, index: int, data: bytes) -> None:
        """An uplink packet reaches the drone's radio (shared: it waits its turn there)."""
        d = self.drones[index]
        if d.radio is None:
            self._deliver_in(index, data)
        else:
            with self.lock:
                d.radio.offer_up(d.link, data, self._now)

    def _deliver_in(self, index: int, data: bytes) -> None:
        d = self.drones[index]
        for out in d.firmware.handle(data):
            self._send(index, out)

    def _send(self, index: int, data: bytes) -> None:
        d = self.drones[index]
        if d.counters.client is None:
            return
        if d.faults.silent or (d.faults.loss and self._rng.random() < d.faults.loss):
            d.counters.dropped_out += 1
            return
        if d.radio is not None:
            d.radio.offer_down(d.link, data, self._now)   # into the Crazyflie's transmit queue
            return
        self._post_out(index, data)

    def _post_out(self, index: int, data: bytes) -> None:
        d = self.drones[index]
        if d.faults.extra_latency_s > 0.0:
            self._delay(d.faults.extra_latency_s, "out", index, data)
            return
        self._transmit(index, data)

    def _transmit(self, index: int, data: bytes) -> None:
        d = self.drones[index]
        if d.sock is None:
            d.counters.dropped_out += 1     # the port is closed (a ``closed`` fault)
            return
        try:
            d.sock.sendto(data, d.counters.client)
            d.counters.sent += 1
        except OSError:
            d.counters.dropped_out += 1  # e.g. the client went away; UDP gives no guarantee

    def _delay(self, latency: float, direction: str, index: int, data: bytes) -> None:
        heapq.heappush(self._delayed, (self.clock() + latency, next(self._seq), direction,
                                       index, data))

    def _release_delayed(self) -> None:
        now = self.clock()
        while self._delayed and self._delayed[0][0] <= now:
            _, _, direction, index, data = heapq.heappop(self._delayed)
            if direction == "in":
                self._arrive(index, data)
            else:
                self._transmit(index, data)

    def _take_snapshot(self) -> PoseSnapshot:
        # the newest integrated state at its own time, not a read that would make the physics
        # integrate every millisecond: Motive moves each pose on to its frame's exposure anyway
        t, positions, quaternions, velocities, rates = self.world.integrated_snapshot()
        return PoseSnapshot(t, positions, quaternions, velocities, rates)

    def world_time_at(self, t: float) -> float:
        """The world time [s] due at ``t`` [s on :attr:`clock`] (the pacer's schedule: step k from
        its anchor is due k steps in, shifted by the time given up); any thread."""
        return (self._anchor_steps * self.world.dt
                + (t - self._anchor - self.pacer.stats.skipped_s) * self.speed)

    def _advance(self, steps: int) -> None:
        firmwares = [d.firmware for d in self.drones]
        dt = self.world.dt
        for _ in range(steps):
            # how late this step starts [wall s]: step k (from the pacer's anchor) is due k + 1
            # steps in (RealTimePacer.due_steps); the time it gave up (skipped_s) moves the anchor
            done = self.world.step_count - self._anchor_steps
            now = self.clock()
            late = now - self._anchor - self.pacer.stats.skipped_s - (done + 1) * dt / self.speed
            self.lateness.add_at(max(0.0, late), self.world.time)
            if now - self._io_at > IO_PERIOD_S:
                # catching up (the pacer runs every due step in one poll): the sockets and the
                # radios are served between steps all the same, not after the whole backlog
                self._service_io(0.0)
            # one step per lock hold, the poses published after each: readers (the fault
            # injector, the simulated Motive) wait at most one step, or not at all
            with self.lock:
                if self._advance_fn is None:
                    advance(self.world, firmwares, 1, self._send)
                else:
                    self._advance_fn(1, self._send)
                self._snapshot = self._take_snapshot()


def advance(world: SimWorld, firmwares: Sequence[SimulatedCrazyflie], steps: int,
            send: Callable[[int, bytes], None] | None = None, backend: str = "auto") -> None:
    """Advance firmwares and physics together by ``steps`` 1 ms steps: each firmware runs its
    loops on the current state (setting its motors), then the world steps. The UDP server and the
    lockstep simulation both advance through here; ``send(i, datagram)`` receives what drone ``i``
    transmits (dropped when None).

    ``backend``: ``"scalar"`` ticks each firmware; ``"vector"`` runs the fleet's hot loops as one
    array state (:class:`~groundstation.drivers.crazyradio.sim.fleet_firmware.FleetFirmware`, kept
    per world from one call to the next; the same numbers); ``"auto"`` picks by the fleet's size
    (:func:`~groundstation.drivers.crazyradio.sim.fleet_firmware.firmware_backend`)."""
    if firmware_backend(len(firmwares), backend) == "vector":
        fleet_for(world, firmwares).advance(steps, send)
        return
    release_fleet(world)
    for _ in range(steps):
        for i, fw in enumerate(firmwares):
            out = fw.tick()
            if send is not None:
                for datagram in out:
                    send(i, datagram)
        world.step(1)


def build_simulation(n: int, *, params: CrazyflieParams | None = None,
                     firmware: SimFirmwareConfig | None = None, seed: int = 0,
                     spacing_m: float = 0.5) -> tuple[SimWorld, list[SimulatedCrazyflie]]:
    """A world of ``n`` Crazyflies on the floor, ``spacing_m`` apart along x, and their firmwares.

    The vehicle defaults to :data:`~groundstation.control.vehicle.params.CRAZYFLIE_2_0_SIMULATED` (the
    thesis's model
    with rotors fast enough for the stock firmware PID)."""
    if n < 1 or n > 10:
        raise ParameterError(f"the simulator serves 1 to 10 drones (ports 19850-19859), got {n}")
    p = params or CRAZYFLIE_2_0_SIMULATED
    start = [[spacing_m * i, 0.0, 0.0] for i in range(n)]
    world = SimWorld([p] * n, WorldConfig(seed=seed), initial_positions=start)
    firmwares = [SimulatedCrazyflie(world, i, firmware) for i in range(n)]
    return world, firmwares
