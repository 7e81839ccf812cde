"""The simulated back end of ``groundstation sim`` in real time, and the entry that flies it.

The back end is the one ``serve-sim`` runs: the simulated Crazyflie firmwares answer CRTP on UDP
(cflib's ``udp://`` link, one port per drone, paced by the wall clock) and the simulated Motive
streams NatNet frames of the same physics world, on 127.0.0.1, in a process of its own
(:class:`BackendProcess`), which also injects the scenario's faults on the station's clock
(:class:`_FaultInjector`). :func:`run_realtime_sim` starts it and flies it with the lab's station
(groundstation/station/realtime_service.py), which cannot tell it from the lab: the lab path
imports nothing of this module.

The back end talks to the station over one pipe and nothing else (no lock is shared with it, so a
killed back end cannot block the station), every wait on it is bounded, and it ends with the
station (its pipe's end of file; on Linux the kernel kills it with the station:
``planner_worker.end_with_parent``).

Drones that share a Crazyradio in the configuration (``radio://N/...`` with the same N, or
``[[drones]] radio``) share a simulated one (drivers/crazyradio/sim/shared_radio.py: its capacity,
the latency and loss as it fills). The simulated Motive reads the poses the server publishes after
every step, never the world's lock, so its frames keep their own clock however busy the world is;
each frame carries them as of its own mid-exposure (moved on at the snapshot's velocities and body
rates), the time its timestamp gives, not the newest step's (up to a step old, more while the world
runs late).
The back end's report says how late its world ran (per step), its CPU share, how late Motive's
frames left, and each shared radio's counters.
"""

from __future__ import annotations

import asyncio
import dataclasses
import gc
import logging
import os
import signal
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from groundstation.config.station_config import Config, radio_groups
from groundstation.drivers.crazyradio.sim.firmware import SimFirmwareConfig, SimulatedCrazyflie
from groundstation.drivers.crazyradio.sim.server import LatenessStats, SimServer
from groundstation.drivers.crazyradio.sim.world import SimWorld, WorldConfig
from groundstation.drivers.optitrack_natnet.sim.motive import MotiveBodies, MotiveConfig, SimulatedMotive
from groundstation.planning.mpc.fleet_planner import InlinePlanner
from groundstation.planning.scene.agent_board import AgentBoard
from groundstation.station.lockstep_sim import GLITCH_PERIOD_S, initial_yaws_rad, simulated_vehicles
from groundstation.station.planner_worker import PlannerProcess, end_with_parent
from groundstation.station.realtime_service import PLANNER_TICK_WAIT, RealtimeStation
from groundstation.station.sim_firmware_build import sim_firmware_config_for, simulated_thrust_map_for

_log = logging.getLogger(__name__)
BACKEND_START_TIMEOUT_S = 60.0
BACKEND_STOP_TIMEOUT_S = 10.0


def simulated_thrust_maps(config: Config) -> list:
    """Each drone's station map for its declared firmware build, calibrated on the simulated vehicle
    (groundstation/station/sim_firmware_build.py ``simulated_thrust_map_for``): what a simulated
    station flies."""
    return [simulated_thrust_map_for(d) for d in config.drones]


def free_udp_port(count: int = 1) -> int:
    """A base port with ``count`` consecutive free UDP ports on 127.0.0.1 (probed, then released)."""
    for _ in range(50):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            base = s.getsockname()[1]
        if base + count >= 65535:
            continue
        socks = []
        try:
            for k in range(count):
                t = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(t)
                t.bind(("127.0.0.1", base + k))
            return base
        except OSError:
            continue
        finally:
            for t in socks:
                t.close()
    raise OSError(f"no {count} consecutive free UDP ports on 127.0.0.1")


@dataclass
class SimulatedBackEnd:
    """The simulated firmwares on UDP and the simulated Motive, both fed by one world."""

    config: Config
    base_port: int
    natnet_port: int
    firmware_configs: tuple[SimFirmwareConfig, ...] | None = None
    """Per drone; default: each built like its declared firmware (``[[drones]] firmware``)."""
    mocap_glitches: tuple[tuple[float, float, int | None, tuple[float, float, float]], ...] = ()
    """Marker swaps the simulated Motive reports, ``(start, stop [s of world time], drone index or
    None for all, offset [m])``: on for ``GLITCH_PERIOD_S``, off as long, as in lockstep."""
    world: SimWorld = field(init=False)
    server: SimServer = field(init=False)
    motive: SimulatedMotive = field(init=False)

    def __post_init__(self) -> None:
        cfg = self.config
        vehicles = simulated_vehicles(cfg)
        self.world = SimWorld(
            vehicles, WorldConfig(seed=cfg.sim.seed), initial_positions=[list(d.start) for d in cfg.drones],
            initial_yaws_rad=initial_yaws_rad(cfg),
        )
        configs = self.firmware_configs or tuple(sim_firmware_config_for(d, cfg.sim.onboard_estimator)
                                                 for d in cfg.drones)
        if len(configs) != len(cfg.drones):
            raise ValueError(f"firmware_configs: one per drone ({len(cfg.drones)}), got {len(configs)}")
        firmwares = [SimulatedCrazyflie(self.world, i, configs[i]) for i in range(len(cfg.drones))]
        self.firmwares = firmwares
        # drones that share a Crazyradio in the configuration share a simulated one (its capacity,
        # the latency and loss as it fills); a drone with none keeps an ideal link
        radios: list[int | str | None] = [None] * len(cfg.drones)
        profiles = {}
        for group in radio_groups(cfg):
            if group.key is None:
                continue
            profiles[group.key] = group.profile
            for i in group.drones:
                radios[i] = group.key
        self.server = SimServer(self.world, firmwares, base_port=self.base_port, seed=cfg.sim.seed,
                                radios=radios if profiles else None, radio_profiles=profiles)
        ids = tuple(range(1, len(cfg.drones) + 1))
        names = tuple(str(d.rigid_body) for d in cfg.drones)

        def poses() -> MotiveBodies:
            # the snapshot the server publishes after every step: never the world's lock, which
            # a busy world holds (the simulated Motive keeps its frame times whatever the world does)
            snap = self.server.pose_snapshot()
            positions = snap.positions
            if self.mocap_glitches:
                positions = positions + self.mocap_offsets_at(snap.time)
            return MotiveBodies(ids, names, positions, snap.quaternions)

        def poses_at(exposure: float) -> MotiveBodies:
            # the poses at the frame's mid-exposure, the time its timestamp gives (the newest
            # snapshot is up to a step old, more while the world runs late, by a varying amount)
            snap = self.server.pose_snapshot()
            world_t = self.server.world_time_at(exposure)
            positions = snap.positions_at(world_t)
            if self.mocap_glitches:
                positions = positions + self.mocap_offsets_at(world_t)
            return MotiveBodies(ids, names, positions, snap.quaternions_at(world_t))

        rate = (
            cfg.mocap.expected_rate_hz
            if cfg.mocap.expected_rate_hz in (100.0, 120.0, 240.0, 360.0)
            else 120.0
        )
        self.motive = SimulatedMotive(
            poses,
            MotiveConfig(
                rate_hz=rate, up_axis=cfg.mocap.up_axis, command_port=self.natnet_port, seed=cfg.sim.seed
            ),
            pose_at=poses_at,
        )

    def mocap_offsets_at(self, world_t: float) -> np.ndarray:
        """Each body's reported offset [m] at world time ``world_t`` (the active marker swaps)."""
        out = np.zeros((len(self.config.drones), 3))
        for start, stop, index, vector in self.mocap_glitches:
            if start <= world_t < stop and int((world_t - start) / GLITCH_PERIOD_S) % 2 == 0:
                if index is None:
                    out += np.asarray(vector)
                else:
                    out[index] += np.asarray(vector)
        return out

    @property
    def uris(self) -> list[str]:
        return list(self.server.uris)

    def start(self) -> None:
        self.server.start()
        self.motive_started_at = time.monotonic()
        self.motive.start()

    def stop(self) -> None:
        self.motive.stop()
        self.server.stop()


def _send_quietly(conn, msg: tuple) -> bool:
    """Send on a pipe whose other end may be gone (then False, never an exception)."""
    try:
        conn.send(msg)
        return True
    except (OSError, ValueError):
        return False


BACKEND_SWITCH_INTERVAL_S = 5e-4
"""The back end's interpreter hands its lock to a waiting thread after this long [s] (Python's
default is 5 ms): the simulated Motive's thread, woken for a frame while the server thread steps
the world, gets to run within half a millisecond instead of five."""


def process_cpu_s(pid: int | str = "self") -> float | None:
    """CPU time [s] (user + system) a process has used, from /proc/<pid>/stat (utime, stime:
    fields 14 and 15, in clock ticks); None where there is no /proc."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            text = f.read()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()     # after the command name, which may hold spaces
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _cpu_now() -> float:
    cpu = process_cpu_s()
    return time.process_time() if cpu is None else cpu


def pin_to_cpu(cpu: int | None) -> str | None:
    """Pin this process to CPU ``cpu`` (None: leave it); a sentence saying why not, or None."""
    if cpu is None:
        return None
    try:
        os.sched_setaffinity(0, {int(cpu)})
    except (AttributeError, OSError, ValueError) as exc:
        return f"cannot pin the simulated back end to CPU {cpu}: {exc}"
    return None


def _backend_process(config: Config, base_port: int, natnet_port: int, conn, parent_pid: int,
                     cpu: int | None = None) -> None:
    """The simulated back end's own process: its physics and firmware threads must not compete with
    the station's loop for one interpreter lock (measured in one process: loop lateness p99 84 ms,
    mocap lost every few seconds). It also injects the scenario's faults on the station's clock.

    One duplex pipe ``conn`` is all it shares with the station (no lock: a process killed while
    holding a multiprocessing lock blocks whoever waits on it for ever). To the station:
    ("ready",), ("error", text), ("report", stats) at the end; from it: ("clock", t0) (the
    station's t = 0 on the shared monotonic clock), ("stop",). It stops at "stop", at the pipe's end
    of file (the station is gone), or when its simulator fails; on Linux the kernel also kills it
    when the station dies. ``cpu``: the CPU to pin it to (``bench fleet``: one core for the whole
    back end); ("radios",) asks for each shared radio's counters now (answered ("radios", report))."""
    end_with_parent(parent_pid)
    sys.setswitchinterval(BACKEND_SWITCH_INTERVAL_S)
    pin_error = pin_to_cpu(cpu)
    if pin_error is not None:
        _send_quietly(conn, ("error", pin_error))
        return
    try:
        backend = SimulatedBackEnd(config, base_port, natnet_port)
        # the start-up's objects (modules, firmware tables) out of the collector's way, before the
        # world runs: a full collection then walks only what the flight allocates
        gc.collect()
        gc.freeze()
        backend.start()
    except Exception as exc:
        _send_quietly(conn, ("error", f"{type(exc).__name__}: {exc}"))
        return
    _send_quietly(conn, ("ready",))
    faults = _FaultInjector(config, backend)
    names = [d.name for d in config.drones]
    t0 = None
    wall0, cpu0 = time.monotonic(), _cpu_now()
    flight_wall0, flight_cpu0 = wall0, cpu0
    lateness_start = None
    try:
        while True:
            if backend.server.error is not None:
                _send_quietly(conn, ("error", f"simulator stopped: {backend.server.error}"))
                break
            try:
                if conn.poll(0.005):
                    msg = conn.recv()
                    if msg[0] == "stop":
                        break
                    if msg[0] == "clock":
                        t0 = float(msg[1])
                        # the flight's figures from the station's t = 0 (the connect's TOC traffic
                        # and the interpreters' warm-up before it are in the whole run's)
                        flight_wall0, flight_cpu0 = time.monotonic(), _cpu_now()
                        lateness_start, backend.server.lateness = backend.server.lateness, LatenessStats()
                        backend.server.restart_radio_counters()
                    elif msg[0] == "radios":
                        _send_quietly(conn, ("radios", backend.server.radio_report(names)))
            except (EOFError, OSError):
                break          # the station is gone: nobody to simulate for
            if t0 is not None:
                faults.apply(time.monotonic() - t0, t0)
    finally:
        backend.stop()
        st = backend.server.pacer.stats
        now, cpu_now = time.monotonic(), _cpu_now()
        wall = max(now - wall0, 1e-9)
        flight_wall = max(now - flight_wall0, 1e-9)
        # whether the simulator kept real time: a lagging world is a slower plant to the station
        _send_quietly(conn, ("report", {
            "wall_s": round(wall, 2),
            "cpu_fraction": round((cpu_now - cpu0) / wall, 3),
            "flight_cpu_fraction": round((cpu_now - flight_cpu0) / flight_wall, 3),
            "cpu_per_drone": round((cpu_now - flight_cpu0) / flight_wall / len(names), 4),
            "pinned_cpu": cpu,
            "max_lag_ms": round(st.max_lag_s * 1e3, 2),
            "skipped_s": round(st.skipped_s, 3),
            "lateness": backend.server.lateness.summary(),
            "lateness_before_flight": lateness_start.summary() if lateness_start else None,
            "motive": backend.motive.stats.send_late_summary(),
            "radios": backend.server.radio_report(names),
        }))
        conn.close()


def describe_exit(name: str, pid: int | None, exitcode: int | None) -> str:
    """``name`` (process ``pid``) and how it ended, from its exit code (negative: the signal)."""
    who = f"the {name} (process {pid})"
    if exitcode is None:
        return f"{who} closed its pipe"
    if exitcode < 0:
        try:
            how = f"was killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            how = f"was killed by signal {-exitcode}"
        return f"{who} {how}"
    return f"{who} exited with code {exitcode} without being asked to stop"


class BackendProcess:
    """The simulated back end's process, from the station's side: start it, hand it the clock,
    notice its death, stop it. Every wait is bounded and a dead process is never waited on."""

    NAME = "simulated back end"

    def __init__(self, config: Config, base_port: int, natnet_port: int, cpu: int | None = None) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_backend_process, args=(config, base_port, natnet_port, child,
                                                               os.getpid(), cpu),
                                name="simulated-back-end", daemon=True)
        self.proc.start()
        child.close()       # only the child holds its end: its death is this end's EOF
        self.error: str | None = None
        """What the back end reported, or how it died (None while it runs)."""
        self.report: dict = {}
        self.radios: dict = {}
        """The shared radios' counters last reported (:meth:`ask_radios`)."""
        self._eof = False
        self._stopping = False

    @property
    def pid(self) -> int | None:
        return self.proc.pid

    def _take(self, timeout_s: float) -> tuple | None:
        """The next message within ``timeout_s`` [s], or None (EOF noted in ``_eof``)."""
        if self._eof:
            return None
        try:
            if not self._conn.poll(max(0.0, timeout_s)):
                return None
            msg = self._conn.recv()
        except (EOFError, OSError):
            self._eof = True
            return None
        except Exception as exc:       # a message cut short by the child's death
            self._eof = True
            _log.warning("%s: unreadable message: %s", self.NAME, exc)
            return None
        if msg[0] == "error" and self.error is None:
            self.error = f"the {self.NAME} (process {self.pid}) failed: {msg[1]}"
        elif msg[0] == "report":
            self.report = dict(msg[1])
        elif msg[0] == "radios":
            self.radios = dict(msg[1])
        return msg

    def wait_ready(self, timeout_s: float = BACKEND_START_TIMEOUT_S) -> None:
        """Block (at most ``timeout_s``) until the back end serves; RuntimeError saying why not."""
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self._take(0.2)
            if msg is not None and msg[0] == "ready":
                return
            if self.error is not None:
                self.stop()
                raise RuntimeError(self.error)
            if self._eof or not self.proc.is_alive():
                self.proc.join(1.0)
                raise RuntimeError(
                    f"the simulated back end exited (code {self.proc.exitcode}) before it started; a "
                    'script that calls this needs an `if __name__ == "__main__":` guard '
                    "(multiprocessing spawn)")
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"the simulated back end did not start within {timeout_s:.0f} s")

    def start_clock(self, t0: float) -> None:
        """The station's t = 0 on the shared monotonic clock (the faults run on it)."""
        _send_quietly(self._conn, ("clock", t0))

    def ask_radios(self) -> None:
        """Ask for the shared radios' counters; they land in :attr:`radios` at a later
        :meth:`check` (non-blocking: the station's loop calls it)."""
        _send_quietly(self._conn, ("radios",))

    def check(self) -> str | None:
        """None while the back end runs; once it died or failed, a sentence saying which and how.
        Non-blocking (a poll and a waitpid), called every tick."""
        if self.error is not None:
            return self.error
        while self._take(0.0) is not None and self.error is None:
            pass
        if self.error is None and (self._eof or self.proc.exitcode is not None):
            if self.proc.exitcode is None:
                self.proc.join(0.05)       # it is exiting: its pipe closed first
            self.error = describe_exit(self.NAME, self.pid, self.proc.exitcode)
        return self.error

    def stop(self, timeout_s: float = BACKEND_STOP_TIMEOUT_S) -> dict:
        """Ask it to stop, collect its report (bounded), and make sure the process is gone."""
        if not self._stopping:
            self._stopping = True
            if not self._eof:
                _send_quietly(self._conn, ("stop",))
            deadline = time.monotonic() + timeout_s
            while not self._eof and not self.report and time.monotonic() < deadline:
                self._take(min(0.2, max(0.0, deadline - time.monotonic())))
            self.proc.join(max(0.0, min(5.0, deadline - time.monotonic())))
            if self.proc.is_alive():
                self.proc.terminate()
                self.proc.join(2.0)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join(2.0)
            self._conn.close()
        return self.report


class _FaultInjector:
    """The scenario's back-end faults in real time: radio silence, packet loss and a link the driver
    closes (``link_close``) on the UDP links, battery sag in the firmware, wind in the physics world,
    mocap dropout and marker swaps (``mocap_glitch``) in the simulated Motive. Times are the
    station's run clock; the world's own clock is mapped to it at the first call."""

    def __init__(self, config: Config, backend: SimulatedBackEnd) -> None:
        from groundstation.drivers.crazyradio.sim.server import LinkFaults

        self.config, self.backend = config, backend
        self.link_faults = LinkFaults
        self.names = [d.name for d in config.drones]
        self._link_state: list[tuple] = [(False, 0.0, False)] * len(self.names)
        self._battery: list[float | None] = [None] * len(self.names)
        self._mocap_set = False

    def _active(self, kind: str, i: int, t: float):
        for f in self.config.sim.faults:
            if (
                f.kind == kind
                and (f.drone is None or f.drone == self.names[i])
                and f.start_s <= t < f.start_s + f.duration_s
            ):
                return f
        return None

    def _schedule_in_world(self, t: float) -> None:
        """Wind (a ConstantWrench, as lockstep's) and marker swaps, in the world's time: the world
        runs from the back end's start, the run clock from the station's."""
        from groundstation.control.vehicle.disturbances import ConstantWrench

        b = self.backend
        with b.server.lock:
            offset = b.world.time - t

            def window(f) -> tuple[float, float]:
                return offset + f.start_s, offset + f.start_s + min(f.duration_s, 1e6)

            def drones(f) -> tuple[int, ...]:
                return () if f.drone is None else (self.names.index(f.drone),)

            wind = tuple(ConstantWrench(drones=drones(f), start=window(f)[0], stop=window(f)[1],
                                        force=f.vector)
                         for f in self.config.sim.faults if f.kind == "wind")
            if wind:
                b.world.disturbances = tuple(b.world.disturbances) + wind
            b.mocap_glitches = tuple(
                (*window(f), None if f.drone is None else self.names.index(f.drone), tuple(f.vector))
                for f in self.config.sim.faults if f.kind == "mocap_glitch")

    def apply(self, t: float, t0: float) -> None:
        from groundstation.drivers.optitrack_natnet.sim.motive import MocapEvent

        b = self.backend
        if not self._mocap_set:
            self._schedule_in_world(t)
            # the simulated Motive counts seconds since its own start: translate the station's times
            offset = t0 - b.motive_started_at
            b.motive.builder.events = tuple(
                MocapEvent(
                    offset + f.start_s,
                    offset + f.start_s + min(f.duration_s, 1e6),
                    "missing",
                    None if f.drone is None else self.names.index(f.drone) + 1,
                )
                for f in self.config.sim.faults
                if f.kind == "mocap_dropout"
            )
            self._mocap_set = True
        for i in range(len(self.names)):
            loss = self._active("packet_loss", i, t)
            # link_close: the driver closes the link (sim_server.LinkFaults.closed), as cflib's radio
            # driver does after a dropout
            state = (self._active("radio_silence", i, t) is not None, loss.value if loss else 0.0,
                     self._active("link_close", i, t) is not None)
            if state != self._link_state[i]:
                b.server.set_faults(i, self.link_faults(loss=state[1], silent=state[0], closed=state[2]))
                self._link_state[i] = state
            sag = self._active("battery_sag", i, t)
            want = sag.value if sag else None
            if want != self._battery[i]:
                with b.server.lock:
                    b.firmwares[i].set_battery_voltage_override(want)
                self._battery[i] = want


def run_realtime_sim(
    config: Config,
    scenario: str,
    duration_s: float,
    observer=None,
    progress=None,
    station_hook: Callable[[RealtimeStation], None] | None = None,
    planner_time_limit_s: float = 4e-3,
    backend_cpu: int | None = None,
) -> dict:
    """Start the simulated back end (its own process) on free loopback ports, fly, stop it.
    ``planner_time_limit_s``: OSQP's real-time limit (a test that compares runs lifts it).
    ``station_hook`` gets the station before it connects (``station.processes`` holds the back
    end's and the planner worker's process ids). A back end that dies mid-run ends the session
    (realtime_service.py ``SessionWatch``): the summary's ``ended_by`` and ``backend.error`` say which process
    died, how, and when on the run clock. ``backend_cpu``: pin the back end to that CPU; its report
    (``summary["backend"]``) holds its lateness behind real time, its CPU share (per drone), the
    simulated Motive's send lateness and the shared radios' counters."""
    # the planner worker and the thrust map's calibration hover first: their CPU (imports,
    # compiling, a simulated hover) must not be taken from a back end whose world already runs in
    # real time (measured: 267 ms behind, and mocap-lost failsafes, in a clean-clone run)
    maps = simulated_thrust_maps(config)
    board = AgentBoard()
    period = 1.0 / config.station.control_rate_hz
    planner = (PlannerProcess(board, timeout_s=period, tick_wait_s=PLANNER_TICK_WAIT * period)
               if config.station.planner_process else InlinePlanner(board))
    try:
        return _run_realtime_sim(config, scenario, duration_s, observer, progress, station_hook,
                                 planner_time_limit_s, planner, maps, backend_cpu)
    finally:
        planner.close()


def _run_realtime_sim(config, scenario, duration_s, observer, progress, station_hook,
                      planner_time_limit_s, planner, maps, backend_cpu=None) -> dict:
    base = free_udp_port(len(config.drones))
    natnet = free_udp_port(2)
    uris = [f"udp://127.0.0.1:{base + i}" for i in range(len(config.drones))]
    backend = BackendProcess(config, base, natnet, cpu=backend_cpu)
    try:
        backend.wait_ready()
        faults = config.sim.faults
        # the station addresses the drones by the back end's URIs (the config's are for serve-sim)
        config = dataclasses.replace(
            config,
            drones=tuple(dataclasses.replace(d, uri=u) for d, u in zip(config.drones, uris, strict=True)),
        )
        local_mocap = dataclasses.replace(
            config.mocap, server="127.0.0.1", interface="127.0.0.1", multicast=False
        )
        config = dataclasses.replace(config, mocap=local_mocap)
        station = RealtimeStation(
            config, uris, natnet, scenario, thrust_maps=maps, observer=observer,
            planner_time_limit_s=planner_time_limit_s, planner=planner, fault_schedule=faults,
        )
        station.on_clock_start = backend.start_clock
        station.backend_watch = backend.check
        station.processes[BackendProcess.NAME] = backend.pid
        if station_hook is not None:
            station_hook(station)
        try:
            summary = asyncio.run(station.run(duration_s, progress))
        except Exception as exc:
            dead = backend.check()
            if dead is not None:     # the station failed because the back end died: say so first
                raise RuntimeError(f"{dead}; then: {type(exc).__name__}: {exc}") from exc
            raise
    finally:
        report = backend.stop()
    if station.latencies_s.count:
        lat = station.latencies_s.values() * 1e3
        summary["mocap_to_setpoint_ms"] = {
            "p50": round(float(np.median(lat)), 3),
            "p99": round(float(np.percentile(lat, 99)), 3),
        }
    cause = summary.get("ended_by")
    error = backend.error
    if error is not None and cause is not None and cause["what"] == "backend":
        error = f"{error} at t = {cause['t']:.2f} s"
    summary["backend"] = {"error": error, **report}
    return summary
