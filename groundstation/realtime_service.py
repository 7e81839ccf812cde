"""``groundstation sim`` (real time): the pipelines against the simulated back end over loopback sockets.

The simulated back end is the one ``serve-sim`` runs, started in this process on 127.0.0.1: the
simulated Crazyflie firmwares answer CRTP on UDP (cflib's ``udp://`` link, one port per drone, paced
by the wall clock) and the simulated Motive streams NatNet frames of the same physics world. The
station side is what flies the lab: stock cflib links (drivers/crazyradio, one thread each) and the
asyncio NatNet client, so nothing in the control path knows it is a simulation.

The loop is asyncio on the monotonic clock, drift-free: tick k is due at start + k·period, and each
tick records its lateness and its compute time; a tick that starts after the next one was due is a
deadline miss. The Rerun view gets copies through its bounded queue (never blocks the loop).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import queue
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivers.crazyradio.async_link import AsyncCrazyflieLink
from drivers.crazyradio.link import LinkConfig
from drivers.crazyradio.messages import AttitudeTelemetry, LinkEvent
from drivers.crazyradio.sim_firmware import SimFirmwareConfig, SimulatedCrazyflie
from drivers.crazyradio.sim_server import SimServer
from drivers.crazyradio.sim_world import SimWorld, WorldConfig
from drivers.optitrack_natnet.client import MocapPose, NatNetClient, NatNetClientConfig
from drivers.optitrack_natnet.sim_motive import MotiveBody, MotiveConfig, SimulatedMotive
from groundstation.config import Config
from groundstation.drone_pipeline import DronePipeline, PoseSample, TelemetrySample
from groundstation.flight_state import FLYING, FlightState, Transition
from groundstation.lockstep_sim import DONE_GRACE_S, StepView, simulated_thrust_map, simulated_vehicles
from groundstation.operator_commands import OperatorCommands
from groundstation.planner_worker import InlinePlanner, PlannerProcess
from groundstation.recent_samples import RecentSamples
from groundstation.run_summary import ClearanceTracker, DroneRecord, build_summary
from planning.agent_board import AgentBoard

_log = logging.getLogger(__name__)
SESSION_END_LANDING_S = 60.0
"""When the session's duration is up, drones still flying get this long to land before the links close."""
RIGID_BODY_TIMEOUT_S = 3.0
"""How long Motive gets to describe and stream every configured rigid body before the run stops."""


def natnet_client_config(mocap, command_port: int) -> NatNetClientConfig:
    """The NatNet client's settings from the configuration's ``[mocap]`` (the station and the
    preflight check connect alike)."""
    return NatNetClientConfig(
        server=mocap.server,
        command_port=command_port,
        multicast=mocap.multicast,
        multicast_group=mocap.multicast_group if mocap.multicast else None,
        interface=mocap.interface,
        up_axis=mocap.up_axis,
        version=mocap.version,
    )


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
    world: SimWorld = field(init=False)
    server: SimServer = field(init=False)
    motive: SimulatedMotive = field(init=False)

    def __post_init__(self) -> None:
        cfg = self.config
        vehicles = simulated_vehicles(cfg)
        self.world = SimWorld(
            vehicles, WorldConfig(seed=cfg.sim.seed), initial_positions=[list(d.start) for d in cfg.drones]
        )
        firmwares = [
            SimulatedCrazyflie(self.world, i, SimFirmwareConfig(battery_compensated=True))
            for i in range(len(cfg.drones))
        ]
        self.firmwares = firmwares
        self.server = SimServer(self.world, firmwares, base_port=self.base_port, seed=cfg.sim.seed)
        names = [str(d.rigid_body) for d in cfg.drones]

        def poses() -> list[MotiveBody]:
            with self.server.lock:
                positions, quaternions = self.world.poses()
            return [
                MotiveBody(i + 1, names[i], tuple(positions[i]), tuple(quaternions[i]))
                for i in range(len(names))
            ]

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
        )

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


@dataclass
class LoopStats:
    lateness_s: RecentSamples = field(default_factory=RecentSamples)
    misses: int = 0


class RealtimeStation:
    """The 100 Hz service loop over real sockets (module docstring)."""

    def __init__(
        self,
        config: Config,
        uris: list[str],
        natnet_port: int,
        scenario: str = "",
        *,
        observer: Callable[[StepView], None] | None = None,
        planner_time_limit_s: float = 4e-3,
        thrust_map=None,
        planner: InlinePlanner | PlannerProcess | None = None,
    ) -> None:
        """``planner``: a planner already started on this station's board (``planner.board``);
        default: one started here as ``station.planner_process`` says."""
        self.config = config
        self.scenario = scenario or config.name or "sim"
        self.uris = uris
        self.natnet_port = natnet_port
        self.observer = observer
        self.board = AgentBoard()
        tmap = thrust_map if thrust_map is not None else simulated_thrust_map()
        # one control period to answer, on top of the tick since the submit (planner_worker.py)
        if planner is not None:
            self.board = planner.board
            self.planner = planner
        else:
            self.planner = (PlannerProcess(self.board, timeout_s=1.0 / config.station.control_rate_hz)
                            if config.station.planner_process else InlinePlanner(self.board))
        self.pipelines = [
            DronePipeline(config, d, i, tmap, self.board, planner_time_limit_s=planner_time_limit_s,
                          planner=self.planner)
            for i, d in enumerate(config.drones)
        ]
        self.records = [DroneRecord(d.name) for d in config.drones]
        self.recorder = None
        self.clearance = ClearanceTracker(self.records, config.obstacles)
        self.events: list[Transition] = []
        self.stats = LoopStats()
        self.operator = OperatorCommands(self.pipelines, config.sim.faults)
        self._t0 = 0.0
        self._by_body = {str(d.rigid_body): i for i, d in enumerate(config.drones)}
        self.links: list[AsyncCrazyflieLink] = []
        self.mocap: NatNetClient | None = None
        self.latencies_s = RecentSamples()
        self.api = None
        self.publisher = None
        self.on_clock_start: Callable[[float], None] | None = None
        self._frame: asyncio.Event | None = None

    def interrupt(self) -> None:
        self.operator.interrupt()

    @property
    def interrupts(self) -> int:
        return self.operator.interrupts

    async def _check_rigid_bodies(self, timeout_s: float = RIGID_BODY_TIMEOUT_S) -> None:
        """Every configured rigid body must be in Motive's model list and streaming before anything
        connects to a drone; a missing one stops the run with a clear message."""
        assert self.mocap is not None
        wanted = {str(d.rigid_body): d.name for d in self.config.drones}
        deadline = time.monotonic() + timeout_s
        while True:
            names = self.mocap.body_names
            known = set(names.values()) | {str(i) for i in names}
            seen = {
                str(self.pipelines[i].drone.rigid_body)
                for i in range(len(self.pipelines))
                if self.pipelines[i].pose is not None
            }
            missing = [b for b in wanted if b not in known or b not in seen]
            if not missing:
                return
            if time.monotonic() > deadline:
                listed = ", ".join(sorted(names.values())) or "none"
                raise RuntimeError(
                    "rigid bod"
                    + ("ies " if len(missing) > 1 else "y ")
                    + ", ".join(f"{b!r} (drone {wanted[b]!r})" for b in missing)
                    + f" not streamed by Motive within {timeout_s:.0f} s; Motive streams: {listed}"
                )
            await asyncio.sleep(0.05)

    def _start_api(self) -> None:
        cfg = self.config.api
        if not cfg.enabled:
            return
        from groundstation.station_api import CurveKeys, StatePublisher, StationApi
        from groundstation.station_commands import StationCommands

        keys = CurveKeys.load(cfg.keys_dir) if cfg.keys_dir else None
        self.api = StationApi(
            StationCommands(self.pipelines, self.config), cfg.command_endpoint, cfg.publish_endpoint, keys
        )
        self.publisher = StatePublisher(self.api, self.config.station.control_rate_hz)
        _log.info("API: commands on %s, states on %s", self.api.command_endpoint, self.api.publish_endpoint)

    def _on_pose(self, pose: MocapPose) -> None:
        i = self._by_body.get(str(pose.name)) if pose.name is not None else None
        if i is None:
            i = self._by_body.get(str(pose.body_id))  # a rigid body configured by streaming id
        if i is None or not pose.tracking_valid:
            return
        self.pipelines[i].on_pose(PoseSample(pose.receive_time - self._t0, pose.position, pose.quaternion))
        self.records[i].poses += 1
        if self._frame is not None:
            self._frame.set()

    async def run(self, duration_s: float, progress: Callable[[float, float], None] | None = None) -> dict:
        cfg = self.config
        self._t0 = time.monotonic()
        m = cfg.mocap
        self.mocap = NatNetClient(natnet_client_config(m, self.natnet_port), on_pose=self._on_pose)
        if self.recorder is not None:
            t0, recorder = self._t0, self.recorder
            self.mocap.on_datagram = lambda data, now, ch: recorder.natnet_datagram(data, now - t0, ch)
        try:
            await self.mocap.connect()
            await self._check_rigid_bodies()
            self._start_api()
            self.links = [AsyncCrazyflieLink(uri, LinkConfig(motor_period_ms=100)) for uri in self.uris]
            await asyncio.gather(*(link.connect() for link in self.links))
            for link, p in zip(self.links, self.pipelines, strict=True):
                link.unlock_thrust()
                p.set_link(True)
            return await self._loop(duration_s, progress)
        finally:
            for link in self.links:
                try:
                    await asyncio.wait_for(link.close(), 5.0)
                except Exception as exc:  # closing must not hide the run's result
                    _log.warning("closing %s: %s", link.uri, exc)
            await self.mocap.close()
            if self.api is not None:
                self.api.close()
            self.planner.close()

    async def _loop(self, duration_s: float, progress) -> dict:
        period = 1.0 / self.config.station.control_rate_hz
        start = time.monotonic()
        if self.on_clock_start is not None:
            self.on_clock_start(self._t0)  # the back end's faults run on this clock
        k = 0
        time_up = False
        done_since = None
        frame_sync = self.config.station.tick_on_mocap
        if frame_sync:
            self._frame = asyncio.Event()
        due = start
        while True:
            now = time.monotonic()
            if frame_sync:
                # tick when Motive's frame lands; the clock (half a period late) only as a fallback
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._frame.wait(), timeout=max(0.0, due + 0.5 * period - now))
                got_frame = self._frame.is_set()
                self._frame.clear()
                now = time.monotonic()
                lateness = 0.0 if got_frame else max(0.0, now - due - 0.5 * period)
                due = now + period if got_frame else due + period
            else:
                due = start + k * period
                if now < due:
                    await asyncio.sleep(due - now)
                    now = time.monotonic()
                lateness = now - due
            self.stats.lateness_s.append(lateness)
            if lateness > period:
                self.stats.misses += 1
            t = now - self._t0
            if now - start >= duration_s:
                # the session's time is up: a drone still in the air lands first (closing its link
                # would send a zero setpoint, and the firmware's watchdog stops its motors: it drops)
                airborne = [p for p in self.pipelines if p.fsm.state in FLYING]
                if not airborne or now - start >= duration_s + SESSION_END_LANDING_S:
                    break
                if not time_up:
                    time_up = True
                    _log.warning("session time (%.0f s) is up: landing %s first", duration_s,
                                 ", ".join(p.name for p in airborne))
                    for p in airborne:
                        p.request("land")
            self.operator.apply(t)
            if self.api is not None:
                self.api.poll()
            outputs = []
            for i, (p, link) in enumerate(zip(self.pipelines, self.links, strict=True)):
                for msg in link.latest_nowait():
                    if isinstance(msg, AttitudeTelemetry):
                        p.on_telemetry(TelemetrySample(t, msg.battery_voltage))
                    elif isinstance(msg, LinkEvent):
                        if msg.kind in ("link_lost", "disconnected", "connection_failed"):
                            p.set_link(False)
                        elif msg.kind in ("connected", "reconnected", "link_restored"):
                            # link_restored: telemetry flows again after a silence (link.py _watch);
                            # the state machine then holds an airborne drone or lands one on the floor
                            p.set_link(True)
                c0 = time.perf_counter()
                out = p.tick(t)
                self._send(link, out, i)
                elapsed = time.perf_counter() - c0
                rec = self.records[i]
                rec.tick_s.append(elapsed)
                if lateness + elapsed > period:
                    rec.deadline_misses += 1
                if out.state is FlightState.MISSION and out.reference is not None and p.pose is not None:
                    rec.errors.append(
                        float(np.linalg.norm(np.asarray(p.pose.position) - np.asarray(out.reference)))
                    )
                if p.pose is not None and out.setpoint is not None:
                    self.latencies_s.append(time.monotonic() - self._t0 - p.pose.t)
                self.events.extend(out.transitions)
                if self.recorder is not None:
                    self.recorder.output(p.name, out)
                    for tr in out.transitions:
                        self.recorder.event(tr)
                outputs.append(out)
            if self.recorder is not None:
                self.recorder.loop_timing(t, {r.name: round(r.tick_s.last * 1e3, 4) for r in self.records},
                                          round(lateness * 1e3, 4))
            positions = np.array(
                [
                    p.pose.position if p.pose else d.start
                    for p, d in zip(self.pipelines, self.config.drones, strict=True)
                ]
            )
            quats = np.array([p.pose.quaternion if p.pose else (1.0, 0.0, 0.0, 0.0) for p in self.pipelines])
            if self.publisher is not None:
                self.publisher(t, self.pipelines, outputs)
            airborne = [p.state in FLYING for p in self.pipelines]
            self.clearance.update(positions, airborne)
            if self.observer is not None:
                self.observer(
                    StepView(
                        t,
                        positions,
                        quats,
                        tuple(outputs),
                        tuple(p.telemetry.battery_v if p.telemetry else math.nan for p in self.pipelines),
                        tuple(p.link_up for p in self.pipelines),
                        tuple(r.tick_s.last * 1e3 if r.tick_s.count else 0.0 for r in self.records),
                        tuple(t - p.pose.t if p.pose else math.inf for p in self.pipelines),
                    )
                )
            if progress is not None and k % 100 == 0:
                progress(t, duration_s)
            if all(
                p.state is FlightState.EMERGENCY or (p.state is FlightState.LANDED and p.fsm.notify_sent)
                for p in self.pipelines
            ):
                done_since = t if done_since is None else done_since
                if t - done_since > DONE_GRACE_S:
                    break
            else:
                done_since = None
            k += 1
        flown = time.monotonic() - start
        for rec, p in zip(self.records, self.pipelines, strict=True):
            rec.finish(p)
        self.clearance.flush()
        summary = build_summary(
            self.scenario, "realtime", flown, self.records, self.clearance.collisions, self.events
        )
        late = self.stats.lateness_s.values() * 1e3
        summary["loop"] = {
            "lateness_p50_ms": round(float(np.median(late)), 3),
            "lateness_p99_ms": round(float(np.percentile(late, 99)), 3),
            "deadline_misses": self.stats.misses,
        }
        return summary

    def _send(self, link: AsyncCrazyflieLink, out, i: int) -> None:
        try:
            if out.setpoint is not None and link.link.is_connected:
                link.send_setpoint(out.setpoint)
                self.records[i].setpoints_sent += 1
            elif out.setpoint is not None:
                self.records[i].setpoints_lost += 1
            if out.extpose is not None and link.link.is_connected:
                link.send_extpose(out.extpose)
            if out.notify_stop and link.link.is_connected:
                link.link.notify_setpoint_stop()
            if out.emergency_stop:
                link.emergency_stop()
        except Exception as exc:  # a link error must not stop the other drones' ticks
            self.records[i].setpoints_lost += 1
            _log.warning("%s: send failed: %s", link.uri, exc)



def _backend_process(
    config: Config, base_port: int, natnet_port: int, ready, stop, errors, clock_start, report=None
) -> None:
    """The simulated back end's own process: its physics and firmware threads must not compete with
    the station's loop for one interpreter lock (measured in one process: loop lateness p99 84 ms,
    mocap lost every few seconds). It also injects the scenario's faults on the station's clock
    (``clock_start`` delivers the station's t = 0 on the shared monotonic clock)."""
    try:
        backend = SimulatedBackEnd(config, base_port, natnet_port)
        backend.start()
    except Exception as exc:
        errors.put(f"{type(exc).__name__}: {exc}")
        ready.set()
        return
    ready.set()
    faults = _FaultInjector(config, backend)
    t0 = None
    wall0, cpu0 = time.monotonic(), time.process_time()
    try:
        while not stop.wait(0.005):
            if backend.server.error is not None:
                errors.put(f"simulator stopped: {backend.server.error}")
                break
            if t0 is None and not clock_start.empty():
                t0 = clock_start.get()
            if t0 is not None:
                faults.apply(time.monotonic() - t0, t0)
    finally:
        backend.stop()
        if report is not None:
            st = backend.server.pacer.stats
            wall = max(time.monotonic() - wall0, 1e-9)
            # whether the simulator kept real time: a lagging world is a slower plant to the station
            report.put({
                "wall_s": round(wall, 2),
                "cpu_fraction": round((time.process_time() - cpu0) / wall, 3),
                "max_lag_ms": round(st.max_lag_s * 1e3, 2),
                "skipped_s": round(st.skipped_s, 3),
            })


class _FaultInjector:
    """The scenario's back-end faults in real time: radio silence and packet loss on the UDP links,
    battery sag in the firmware, mocap dropout in the simulated Motive (``wind`` is lockstep only)."""

    def __init__(self, config: Config, backend: SimulatedBackEnd) -> None:
        from drivers.crazyradio.sim_server import LinkFaults

        self.config, self.backend = config, backend
        self.link_faults = LinkFaults
        self.names = [d.name for d in config.drones]
        self._link_state: list[tuple] = [(False, 0.0)] * len(self.names)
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

    def apply(self, t: float, t0: float) -> None:
        from drivers.optitrack_natnet.sim_motive import MocapEvent

        b = self.backend
        if not self._mocap_set:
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
            state = (self._active("radio_silence", i, t) is not None, loss.value if loss else 0.0)
            if state != self._link_state[i]:
                b.server.set_faults(i, self.link_faults(loss=state[1], silent=state[0]))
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
) -> dict:
    """Start the simulated back end (its own process) on free loopback ports, fly, stop it.
    ``planner_time_limit_s``: OSQP's real-time limit (a test that compares runs lifts it)."""
    # the planner worker and the thrust map's calibration hover first: their CPU (imports,
    # compiling, a simulated hover) must not be taken from a back end whose world already runs in
    # real time (measured: 267 ms behind, and mocap-lost failsafes, in a clean-clone run)
    simulated_thrust_map()
    board = AgentBoard()
    planner = (PlannerProcess(board, timeout_s=1.0 / config.station.control_rate_hz)
               if config.station.planner_process else InlinePlanner(board))
    try:
        return _run_realtime_sim(config, scenario, duration_s, observer, progress, station_hook,
                                 planner_time_limit_s, planner)
    finally:
        planner.close()


def _run_realtime_sim(config, scenario, duration_s, observer, progress, station_hook,
                      planner_time_limit_s, planner) -> dict:
    import dataclasses
    import multiprocessing as mp

    base = free_udp_port(len(config.drones))
    natnet = free_udp_port(2)
    uris = [f"udp://127.0.0.1:{base + i}" for i in range(len(config.drones))]
    ctx = mp.get_context("spawn")
    ready, stop, errors, clock_start = ctx.Event(), ctx.Event(), ctx.Queue(), ctx.Queue()
    report = ctx.Queue()
    proc = ctx.Process(
        target=_backend_process,
        args=(config, base, natnet, ready, stop, errors, clock_start, report),
        name="simulated-back-end",
        daemon=True,
    )
    proc.start()
    deadline = time.monotonic() + 60.0
    while not ready.wait(0.2):
        if not proc.is_alive():
            raise RuntimeError(
                f"the simulated back end exited (code {proc.exitcode}) before it started; a "
                'script that calls this needs an `if __name__ == "__main__":` guard '
                "(multiprocessing spawn)"
            )
        if time.monotonic() > deadline:
            proc.terminate()
            raise RuntimeError("the simulated back end did not start within 60 s")
    if not errors.empty():
        proc.join(5.0)
        raise RuntimeError(f"the simulated back end failed: {errors.get()}")
    # the station addresses the drones by the back end's URIs (the config's are for serve-sim)
    config = dataclasses.replace(
        config, drones=tuple(dataclasses.replace(d, uri=u) for d, u in zip(config.drones, uris, strict=True))
    )
    local_mocap = dataclasses.replace(
        config.mocap, server="127.0.0.1", interface="127.0.0.1", multicast=False
    )
    config = dataclasses.replace(config, mocap=local_mocap)
    station = RealtimeStation(
        config, uris, natnet, scenario, observer=observer, planner_time_limit_s=planner_time_limit_s,
        planner=planner,
    )
    station.on_clock_start = clock_start.put
    if station_hook is not None:
        station_hook(station)
    try:
        summary = asyncio.run(station.run(duration_s, progress))
    finally:
        stop.set()
        proc.join(10.0)
        if proc.is_alive():
            proc.terminate()
    if station.latencies_s.count:
        lat = station.latencies_s.values() * 1e3
        summary["mocap_to_setpoint_ms"] = {
            "p50": round(float(np.median(lat)), 3),
            "p99": round(float(np.percentile(lat, 99)), 3),
        }
    summary["backend"] = {"error": None if errors.empty() else errors.get()}
    with contextlib.suppress(queue.Empty):
        summary["backend"].update(report.get(timeout=2.0))
    return summary


def run_fly(
    config: Config,
    name: str,
    duration_s: float,
    observer=None,
    progress=None,
    station_hook: Callable[[RealtimeStation], None] | None = None,
) -> dict:
    """Real Crazyflies and Motive, as configured: the same station as the simulation's."""
    from control.params import CRAZYFLIE_2_0
    from control.thrust_map import PolynomialThrustMap

    # the thesis's fitted polynomial (2.3) with the battery correction: a real Crazyflie 2.0's map
    tmap = PolynomialThrustMap.from_params(CRAZYFLIE_2_0.thrust_map, voltage_correction=True)
    station = RealtimeStation(
        config,
        [d.uri for d in config.drones],
        config.mocap.command_port,
        name,
        observer=observer,
        thrust_map=tmap,
    )
    if station_hook is not None:
        station_hook(station)
    return asyncio.run(station.run(duration_s, progress))
