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

from groundstation.control.parameter_error import ParameterError
from groundstation.control.vehicle.params import CRAZYFLIE_2_0_SIMULATED, CrazyflieParams
from groundstation.drivers.crazyradio.sim.firmware import SimFirmwareConfig, SimulatedCrazyflie
from groundstation.drivers.crazyradio.sim.world import RealTimePacer, SimWorld, WorldConfig

log = logging.getLogger(__name__)

DEFAULT_BASE_PORT = 19850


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


class SimServer:
    """Serve the firmwares of ``world`` over UDP in real time, in a background thread."""

    def __init__(self, world: SimWorld, firmwares: Sequence[SimulatedCrazyflie], *,
                 host: str = "127.0.0.1", base_port: int = DEFAULT_BASE_PORT, speed: float = 1.0,
                 seed: int = 0) -> None:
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
        self._delayed: list[tuple[float, int, str, int, bytes]] = []
        self._seq = itertools.count()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.pacer = RealTimePacer(world, speed=speed, step_fn=self._advance, max_batch=20)
        self.lock = threading.Lock()
        """Held while the world steps: take it to read a consistent snapshot from another thread."""
        self.error: BaseException | None = None
        self._socket_check = False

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
        timeout = 0.0 if due > 0 else max(0.0, min(0.001, self._next_delayed() - time.monotonic()))
        for key, _ in self._selector.select(timeout):
            self._receive(key.data)
        self._release_delayed()
        self.pacer.poll()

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
            d.counters.client = addr
            if d.faults.silent or (d.faults.loss and self._rng.random() < d.faults.loss):
                d.counters.dropped_in += 1
                continue
            if d.faults.extra_latency_s > 0.0:
                self._delay(d.faults.extra_latency_s, "in", index, data)
            else:
                self._deliver_in(index, data)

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
        heapq.heappush(self._delayed, (time.monotonic() + latency, next(self._seq), direction,
                                       index, data))

    def _release_delayed(self) -> None:
        now = time.monotonic()
        while self._delayed and self._delayed[0][0] <= now:
            _, _, direction, index, data = heapq.heappop(self._delayed)
            if direction == "in":
                self._deliver_in(index, data)
            else:
                self._transmit(index, data)

    def _advance(self, steps: int) -> None:
        with self.lock:
            advance(self.world, [d.firmware for d in self.drones], steps, self._send)


def advance(world: SimWorld, firmwares: Sequence[SimulatedCrazyflie], steps: int,
            send: Callable[[int, bytes], None] | None = None) -> None:
    """Advance firmwares and physics together by ``steps`` 1 ms steps: each firmware runs its
    loops on the current state (setting its motors), then the world steps. The UDP server and the
    lockstep simulation both advance through here; ``send(i, datagram)`` receives what drone ``i``
    transmits (dropped when None)."""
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
