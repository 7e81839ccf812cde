"""``groundstation sim`` (real time): the pipelines against the simulated back end over loopback sockets.

The simulated back end is the one ``serve-sim`` runs, started in this process on 127.0.0.1: the
simulated Crazyflie firmwares answer CRTP on UDP (cflib's ``udp://`` link, one port per drone, paced
by the wall clock) and the simulated Motive streams NatNet frames of the same physics world. The
station side is what flies the lab: stock cflib links (drivers/crazyradio, one thread each) and the
asyncio NatNet client, so nothing in the control path knows it is a simulation.

The loop is asyncio on the monotonic clock, drift-free: tick k is due at start + k·period, and each
tick records its lateness and its compute time; a tick that starts after the next one was due is a
deadline miss. The Rerun view gets copies through its bounded queue (never blocks the loop).

What the session flies through can die: the simulated back end's process, a Crazyradio, Motive.
:class:`SessionWatch` ends the session then, after the drones' own failsafes, with the cause in
the summary (``ended_by``): a drone still flying is never abandoned. The back end talks to the
station over one pipe and nothing else (no lock is shared with it, so a killed back end cannot
block the station), every wait on it is bounded, and it ends with the station (its pipe's end of
file; on Linux the kernel kills it with the station: ``planner_worker.end_with_parent``).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import os
import signal
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from groundstation.config.station_config import Config, FaultConfig
from groundstation.control.math.quaternion import yaw_of_unit
from groundstation.core.drone_pipeline import DronePipeline
from groundstation.core.firmware_clock import FirmwareClock
from groundstation.core.flight_state import FLYING, FlightState, Transition
from groundstation.core.pipeline_inputs import PoseSample, TelemetrySample
from groundstation.drivers.crazyradio.async_link import AsyncCrazyflieLink
from groundstation.drivers.crazyradio.link import LinkConfig
from groundstation.drivers.crazyradio.messages import AttitudeTelemetry, ImuTelemetry, LinkEvent, LinkHealth
from groundstation.drivers.crazyradio.sim.firmware import SimFirmwareConfig, SimulatedCrazyflie
from groundstation.drivers.crazyradio.sim.server import SimServer
from groundstation.drivers.crazyradio.sim.world import SimWorld, WorldConfig
from groundstation.drivers.optitrack_natnet.client import MocapPose, NatNetClient, NatNetClientConfig
from groundstation.drivers.optitrack_natnet.sim.motive import MotiveBody, MotiveConfig, SimulatedMotive
from groundstation.planning.scene.agent_board import AgentBoard
from groundstation.station.firmware_build import sim_firmware_config_for, simulated_thrust_map_for
from groundstation.station.lockstep_sim import (
    DONE_GRACE_S,
    GLITCH_PERIOD_S,
    StepView,
    initial_yaws_rad,
    simulated_vehicles,
)
from groundstation.station.onboard_estimator_setup import EstimatorSetupError, setup_onboard_estimator
from groundstation.station.operator_commands import OperatorCommands
from groundstation.station.planner_worker import InlinePlanner, PlannerProcess, end_with_parent
from groundstation.station.recent_samples import RecentSamples
from groundstation.station.run_summary import ClearanceTracker, DroneRecord, build_summary

_log = logging.getLogger(__name__)
SESSION_END_LANDING_S = 60.0
"""When the session's duration is up, drones still flying get this long to land before the links close."""
RIGID_BODY_TIMEOUT_S = 3.0
"""How long Motive gets to describe and stream every configured rigid body before the run stops."""
DEAD_BACKEND_GRACE_S = 2.5
"""After the back end (radios and Motive at once) is known dead, the loop runs this long before
the session ends: past the firmware's 2 s motor lock (a drone that hears no setpoint for 2 s has
its motors locked: shared/reference/crtp-firmware.md §7.5), so every drone's link-lost and mocap-lost
failsafes are recorded as they happen on hardware, and nothing is closed under a drone in the air."""
RADIO_SILENT_END_S = 5.0
"""Every drone's radio link down this long ends the session: each has then had no setpoint for
3 s past its firmware's 2 s motor lock (the station sends nothing on a lost link), and a link that
was only silent for a moment (an obstacle in the way) has had time to come back."""
MOCAP_SILENT_END_S = 5.0
"""No usable pose of any drone from Motive for this long, with no drone flying, ends the session:
nothing can take off without mocap, and a drone that was flying has descended blind and landed
(mocap lost is declared after ``mocap_timeout_s`` ≤ 5 s). Not a hiccup: Motive streams at ≥ 100 Hz."""
BACKEND_START_TIMEOUT_S = 60.0
BACKEND_STOP_TIMEOUT_S = 10.0


def natnet_client_config(mocap, command_port: int, bodies=None) -> NatNetClientConfig:
    """The NatNet client's settings from the configuration's ``[mocap]`` (the station and the
    preflight check connect alike). ``bodies``: the configured rigid bodies (names or streaming
    ids), the only ones the client keeps state for (a forged burst of ids cannot grow it)."""
    return NatNetClientConfig(
        server=mocap.server,
        command_port=command_port,
        multicast=mocap.multicast,
        multicast_group=mocap.multicast_group if mocap.multicast else None,
        interface=mocap.interface,
        up_axis=mocap.up_axis,
        version=mocap.version,
        bodies=None if bodies is None else tuple(bodies),
        accept_only_server=mocap.accept_only_server,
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
        self.server = SimServer(self.world, firmwares, base_port=self.base_port, seed=cfg.sim.seed)
        names = [str(d.rigid_body) for d in cfg.drones]

        def poses() -> list[MotiveBody]:
            with self.server.lock:
                positions, quaternions = self.world.poses()
                now = self.world.time
            offsets = self.mocap_offsets_at(now) if self.mocap_glitches else None
            return [
                MotiveBody(i + 1, names[i],
                           tuple(positions[i] + offsets[i]) if offsets is not None else tuple(positions[i]),
                           tuple(quaternions[i]))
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


@dataclass(frozen=True)
class SessionEnd:
    """Why a session ended before its time: ``what`` went (``"backend"``, ``"radio"``,
    ``"mocap"`` or ``"radio+mocap"``), noticed at ``t`` [s] on the run clock, and a sentence saying so."""

    what: str
    t: float
    reason: str

    def to_dict(self) -> dict:
        return {"what": self.what, "t": round(self.t, 3), "reason": self.reason}


class SessionWatch:
    """When the session must end because what it flies through has died (pure: time passed in).

    The rule, checked once per tick after the drones' own failsafes have run:

    * a drone still flying (takeoff, mission, hold, landing, descent) is never abandoned: while one
      is, the session goes on (flying needs its radio, so this only waits for blind descents);
    * a process the radios and Motive run in (the simulated back end) reported dead
      (:meth:`dead`) → the session ends :data:`DEAD_BACKEND_GRACE_S` later;
    * every drone's radio link down for :data:`RADIO_SILENT_END_S` → ends ("radio");
    * no usable pose of any drone from Motive for :data:`MOCAP_SILENT_END_S` → ends ("mocap");
      both named ("radio+mocap") when both have been silent for a second or more by then.

    The first cause is kept in :attr:`cause` (the summary's ``ended_by``)."""

    def __init__(self, names: Sequence[str], dead_grace_s: float = DEAD_BACKEND_GRACE_S,
                 radio_silent_s: float = RADIO_SILENT_END_S,
                 mocap_silent_s: float = MOCAP_SILENT_END_S) -> None:
        self.names = list(names)
        self.dead_grace_s = dead_grace_s
        self.radio_silent_s, self.mocap_silent_s = radio_silent_s, mocap_silent_s
        self.cause: SessionEnd | None = None
        self._dead_at: float | None = None
        self._radio_down_since: float | None = None
        self._link_lost_at: dict[str, float] = {}

    def dead(self, t: float, what: str, reason: str) -> None:
        """A process the session depends on died (``reason`` says which and how)."""
        if self._dead_at is None:
            self._dead_at = t
            if self.cause is None:
                self.cause = SessionEnd(what, t, reason)

    def update(self, t: float, link_up: Sequence[bool], last_pose_t: float | None,
               flying: Sequence[bool]) -> bool:
        """True when the session must end now. ``last_pose_t``: run time [s] of the newest usable
        pose of any drone (None: none yet)."""
        for name, up in zip(self.names, link_up, strict=True):
            if up:
                self._link_lost_at.pop(name, None)
            else:
                self._link_lost_at.setdefault(name, t)
        if any(link_up):
            self._radio_down_since = None
        elif self._radio_down_since is None:
            self._radio_down_since = t
        if any(flying):
            return False
        if self._dead_at is not None:
            return t - self._dead_at >= self.dead_grace_s
        radio_down = -1.0 if self._radio_down_since is None else t - self._radio_down_since
        silent = t - (last_pose_t if last_pose_t is not None else 0.0)
        if radio_down < self.radio_silent_s and silent < self.mocap_silent_s:
            return False
        # what went silent: both, when both did (a dead back end or a dead network takes both)
        kinds, parts = [], []
        if radio_down >= min(1.0, self.radio_silent_s):
            lost = ", ".join(f"{n} at t = {self._link_lost_at[n]:.2f} s" for n in self.names)
            kinds.append("radio")
            parts.append(f"no drone's radio link for {radio_down:.1f} s (lost: {lost})")
        if silent >= min(1.0, self.mocap_silent_s):
            since = "since the start" if last_pose_t is None else f"since t = {last_pose_t:.2f} s"
            kinds.append("mocap")
            parts.append(f"Motive silent: no usable pose of any drone {since} ({silent:.1f} s)")
        self.cause = SessionEnd("+".join(kinds), t, "; ".join(parts) + "; no drone flying")
        return True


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
        fault_schedule: Sequence[FaultConfig] = (),
        thrust_maps: Sequence | None = None,
    ) -> None:
        """``thrust_maps``: each drone's map (``fly``: the declared firmware build's,
        groundstation/station/firmware_build.py); else ``thrust_map`` for every drone; else each drone's
        simulated build's calibrated map. ``planner``: a planner already started on this station's
        board (``planner.board``); default: one started here as ``station.planner_process`` says.
        ``fault_schedule``: the simulation's ``[[sim.faults]]`` whose ``land`` and ``emergency_stop``
        the station requests on their time (``run_realtime_sim`` passes them); none by default, and
        never in ``fly``: a simulation's schedule must not cut a real drone's motors."""
        self.config = config
        self.scenario = scenario or config.name or "sim"
        self.uris = uris
        self.natnet_port = natnet_port
        self.observer = observer
        self.board = AgentBoard()
        if thrust_maps is not None:
            maps = list(thrust_maps)
            if len(maps) != len(config.drones):
                raise ValueError(f"thrust_maps: {len(maps)} maps for {len(config.drones)} drones")
        else:
            maps = [thrust_map if thrust_map is not None else simulated_thrust_map_for(d)
                    for d in config.drones]
        # one control period to answer, on top of the tick since the submit (planner_worker.py)
        if planner is not None:
            self.board = planner.board
            self.planner = planner
        else:
            self.planner = (PlannerProcess(self.board, timeout_s=1.0 / config.station.control_rate_hz)
                            if config.station.planner_process else InlinePlanner(self.board))
        self.pipelines = [
            DronePipeline(config, d, i, maps[i], self.board, planner_time_limit_s=planner_time_limit_s,
                          planner=self.planner)
            for i, d in enumerate(config.drones)
        ]
        self.records = [DroneRecord(d.name) for d in config.drones]
        self.recorder = None
        self.clearance = ClearanceTracker(self.records, config.obstacles)
        self.events: list[Transition] = []
        self.stats = LoopStats()
        self.operator = OperatorCommands(self.pipelines, fault_schedule)
        self.watch = SessionWatch([d.name for d in config.drones])
        self.backend_watch: Callable[[], str | None] | None = None
        """The process the radios and Motive run in (the simulated back end), checked every tick:
        None while it runs, else a sentence saying what happened to it."""
        self.processes: dict[str, int] = {}
        """The child processes this station works with, by name: their process ids."""
        if isinstance(self.planner, PlannerProcess) and self.planner.pid is not None:
            self.processes["planner worker"] = self.planner.pid
        self._last_pose_t: float | None = None
        self._t0 = 0.0
        self._by_body = {str(d.rigid_body): i for i, d in enumerate(config.drones)}
        self.links: list[AsyncCrazyflieLink] = []
        self.mocap: NatNetClient | None = None
        self.latencies_s = RecentSamples()
        self.api = None
        self.publisher = None
        self.on_clock_start: Callable[[float], None] | None = None
        self._frame: asyncio.Event | None = None
        self.connect_progress: Callable[[str], None] | None = _say_progress
        """Gets the links' connect progress lines (TOC download, parameter values); None: quiet."""
        self.link_health: list[LinkHealth | None] = [None] * len(config.drones)
        """The newest LinkHealth of each drone's link (about once a second)."""
        self.link_log = [_LinkLog(d.name) for d in config.drones]
        self.estimator_setups: list = []
        self._link_up_next_tick = [False] * len(config.drones)
        self._imu_clocks = [FirmwareClock() for _ in config.drones]
        """Each link's log timestamps on the station clock (the IMU samples' times)."""
        self._battery_v: list[float | None] = [None] * len(config.drones)
        """The newest ``pm.vbat`` of each drone, carried by its IMU samples."""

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
        from groundstation.api.station_api import CurveKeys, StatePublisher, StationApi
        from groundstation.api.station_commands import StationCommands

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
        self._last_pose_t = pose.receive_time - self._t0
        self.pipelines[i].on_pose(PoseSample(self._last_pose_t, pose.position, pose.quaternion))
        self.records[i].poses += 1
        if self._frame is not None:
            self._frame.set()

    async def run(self, duration_s: float, progress: Callable[[float, float], None] | None = None) -> dict:
        cfg = self.config
        self._t0 = time.monotonic()
        m = cfg.mocap
        bodies = [d.rigid_body for d in cfg.drones]
        self.mocap = NatNetClient(natnet_client_config(m, self.natnet_port, bodies), on_pose=self._on_pose)
        if self.recorder is not None:
            t0, recorder = self._t0, self.recorder
            self.mocap.on_datagram = lambda data, now, ch: recorder.natnet_datagram(data, now - t0, ch)
        try:
            await self.mocap.connect()
            await self._check_rigid_bodies()
            self._start_api()
            radio = cfg.radio
            link_config = LinkConfig(motor_period_ms=100, connect_timeout_s=radio.connect_timeout_s,
                                     reconnect=radio.reconnect)
            self.links = [AsyncCrazyflieLink(uri, link_config) for uri in self.uris]
            await asyncio.gather(*(link.connect(self.connect_progress) for link in self.links))
            await self._setup_onboard_estimators()
            for link, p in zip(self.links, self.pipelines, strict=True):
                link.unlock_thrust()
                p.set_link(True)
            return await self._loop(duration_s, progress)
        finally:
            # all at once: a link stuck in cflib takes its whole close timeout, not N of them in turn
            closed = await asyncio.gather(*(asyncio.wait_for(link.close(), 6.0) for link in self.links),
                                          return_exceptions=True)
            for link, result in zip(self.links, closed, strict=True):
                if isinstance(result, BaseException):  # closing must not hide the run's result
                    _log.warning("closing %s: %s", link.uri, result or type(result).__name__)
            await self.mocap.close()
            if self.api is not None:
                self.api.close()
            self.planner.close()

    async def _setup_onboard_estimators(self) -> None:
        """Every drone's onboard estimator set up from mocap, before anything can take off
        (groundstation/station/onboard_estimator_setup.py): a firmware that refuses a write stops the start
        with its one line (EstimatorSetupError, a RuntimeError: ``fly`` exits 1 with it)."""
        loop = asyncio.get_running_loop()

        def one(link: AsyncCrazyflieLink, p: DronePipeline):
            if p.pose is None:
                raise EstimatorSetupError(f"{p.name}: no mocap pose to reset the onboard estimator with; "
                                          "the drone does not take off")
            return setup_onboard_estimator(link.link, p.name, yaw_of_unit(p.pose.quaternion))

        results = await asyncio.gather(*(loop.run_in_executor(None, one, link, p)
                                         for link, p in zip(self.links, self.pipelines, strict=True)),
                                       return_exceptions=True)
        failures = [r for r in results if isinstance(r, BaseException)]
        if failures:
            first = failures[0]
            if isinstance(first, EstimatorSetupError):
                raise EstimatorSetupError("; ".join(str(f) for f in failures)) from None
            raise first
        self.estimator_setups = list(results)
        for r in results:
            _log.info("%s", r.line())

    def _link_events(self, i: int, p: DronePipeline, t: float, msgs, link=None) -> None:
        """One tick's messages of drone ``i``'s link. A link that went down and came back within one
        tick (a reopen takes milliseconds) still shows the state machine the loss: the "up" waits for
        the next tick, so link_lost, then link back, are both on record."""
        if self._link_up_next_tick[i]:
            self._link_up_next_tick[i] = False
            p.set_link(True)
        went_down = False
        for msg in msgs:
            if isinstance(msg, ImuTelemetry):
                # every IMU sample, at its own time: the firmware's timestamp on the station clock
                # (a tick can drain two or none of them). Carried with the newest battery reading;
                # none before the first one (a few ms after connect), so that no sample has no voltage.
                battery = self._battery_v[i]
                t_imu = self._imu_clocks[i].to_receive_clock(msg.cf_time_s, msg.receive_time) - self._t0
                if battery is not None:
                    p.on_telemetry(TelemetrySample(t_imu, battery, gyro_rad_s=msg.angular_velocity,
                                                   accel_mps2=msg.specific_force))
            elif isinstance(msg, AttitudeTelemetry):
                self._battery_v[i] = msg.battery_voltage
                p.on_telemetry(TelemetrySample(t, msg.battery_voltage))
            elif isinstance(msg, LinkHealth):
                self.link_health[i] = msg
            elif isinstance(msg, LinkEvent):
                self.link_log[i].event(t, msg, None if link is None else link.link.last_reconnect_ms)
                if msg.kind in ("link_lost", "disconnected", "connection_failed"):
                    p.set_link(False)
                    went_down = True
                    self._link_up_next_tick[i] = False
                elif msg.kind in ("connected", "reconnected", "link_restored"):
                    # link_restored: telemetry flows again after a silence (link.py _watch); the
                    # state machine then holds an airborne drone or lands one on the floor
                    if went_down:
                        self._link_up_next_tick[i] = True
                    else:
                        p.set_link(True)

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
            if self.backend_watch is not None and self.watch.cause is None:
                self._check_backend(t)
            self.operator.apply(t)
            if self.api is not None:
                self.api.poll()
            outputs = []
            for i, (p, link) in enumerate(zip(self.pipelines, self.links, strict=True)):
                self._link_events(i, p, t, link.latest_nowait(), link)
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
            # the obstacles the API may have changed (one tuple shared by every pipeline)
            self.clearance.set_obstacles(self.pipelines[0].obstacles)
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
            if self.watch.update(t, [p.link_up for p in self.pipelines], self._last_pose_t, airborne):
                _log.error("the session ends at t = %.2f s: %s", t, self.watch.cause.reason)
                break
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
        summary["ended_by"] = self.watch.cause.to_dict() if self.watch.cause is not None else None
        self._link_summary(summary, flown)
        if isinstance(self.planner, PlannerProcess) and not self.planner.alive and self.planner.dead_reason:
            summary["planner_worker"] = {"error": self.planner.dead_reason}
        return summary

    def _link_summary(self, summary: dict, flown: float) -> None:
        """Each drone's radio link in the summary (``drones.<name>.link``), and a line for a link
        that never came back: the drone was left to its firmware's failsafe, and the station knows."""
        for i, (p, link) in enumerate(zip(self.pipelines, self.links, strict=True)):
            h = self.link_health[i]
            inner = link.link
            entry = self.link_log[i].to_dict()
            entry.update({
                "up_at_end": bool(p.link_up),
                "reconnect_attempts_failed": inner.reconnect_attempts_failed,
                "last_close_after_s": _round(inner.last_close_after_s, 3),
                "packet_loss": _round(h.packet_loss if h else None, 4),
                "latency_ms": _round(h.latency_ms if h else None, 2),
                "pings_sent": inner.pings_sent,
                "pings_answered": inner.pings_answered,
                "link_quality": _round(inner.link_quality, 1),
                "uplink_rssi_dbm": _round(inner.uplink_rssi_dbm, 1),
                "uplink_congestion": _round(inner.uplink_congestion, 3),
            })
            drone = summary.get("drones", {}).get(p.name)
            if drone is not None:
                drone["link"] = entry
            if not p.link_up:
                lost = entry["lost_at"][-1] if entry["lost_at"] else None
                when = "" if lost is None else f" at t = {lost:.2f} s"
                line = (f"{p.name}: the radio link was lost{when} and never came back "
                        f"({inner.reconnect_attempts_failed} reopen attempts failed): the drone was left to "
                        "its firmware's failsafe (level at 0.5 s, motors cut at 2 s)")
                entry["never_back"] = line
                _log.error("%s", line)

    def _check_backend(self, t: float) -> None:
        """The back end died: its radios went with it (every link down, the drones' link-lost
        failsafes), and Motive (mocap lost follows); the session ends after the grace."""
        try:
            reason = self.backend_watch()
        except Exception as exc:  # a broken check must not stop the loop; it says so once
            reason = f"the back end's check failed: {type(exc).__name__}: {exc}"
        if reason is None:
            return
        self.watch.dead(t, "backend", reason)
        _log.error("%s (t = %.2f s): every radio link is down; the session ends in %.1f s",
                   reason, t, self.watch.dead_grace_s)
        for p in self.pipelines:
            if p.link_up:
                p.set_link(False)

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



def _say_progress(line: str) -> None:
    """A connect progress line on stderr (a first connect over radio can take tens of seconds)."""
    import sys

    print(f"connecting: {line}", file=sys.stderr, flush=True)


def _round(x: float | None, digits: int) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), digits)


class _LinkLog:
    """One drone's link losses and reopens on the run clock, and their log lines: one per event,
    at most :data:`LINK_LOG_PER_S` a second (a link that flaps must not flood the terminal; the
    suppressed ones are counted in the next line)."""

    LINK_LOG_PER_S = 1.0

    def __init__(self, name: str) -> None:
        self.name = name
        self.lost_at: list[float] = []
        self.reconnected_at: list[float] = []
        self.reconnect_ms: list[float] = []
        self._said_at = -math.inf
        self._quiet = 0

    def event(self, t: float, msg: LinkEvent, reconnect_ms: float | None = None) -> None:
        """``reconnect_ms``: the link's own measure of a reopen (cflib's close to the first answer)."""
        if msg.kind == "link_lost":
            self.lost_at.append(t)
            self._say(t, f"radio link lost at t = {t:.2f} s: {msg.detail}")
        elif msg.kind == "reconnected":
            self.reconnected_at.append(t)
            if reconnect_ms is not None and math.isfinite(reconnect_ms):
                self.reconnect_ms.append(float(reconnect_ms))
            self._say(t, f"radio link back at t = {t:.2f} s: {msg.detail}")
        elif msg.kind == "link_restored":
            self._say(t, f"radio link back at t = {t:.2f} s (packets flow again)")

    def _say(self, t: float, text: str) -> None:
        if t - self._said_at < 1.0 / self.LINK_LOG_PER_S:
            self._quiet += 1
            return
        more = f" ({self._quiet} more link events not shown)" if self._quiet else ""
        self._said_at, self._quiet = t, 0
        _log.warning("%s: %s%s", self.name, text, more)

    def to_dict(self) -> dict:
        return {
            "losses": len(self.lost_at),
            "reconnects": len(self.reconnected_at),
            "lost_at": [round(x, 3) for x in self.lost_at],
            "reconnected_at": [round(x, 3) for x in self.reconnected_at],
            "reconnect_ms": [round(x, 1) for x in self.reconnect_ms],
        }


def _send_quietly(conn, msg: tuple) -> bool:
    """Send on a pipe whose other end may be gone (then False, never an exception)."""
    try:
        conn.send(msg)
        return True
    except (OSError, ValueError):
        return False


def _backend_process(config: Config, base_port: int, natnet_port: int, conn, parent_pid: int) -> None:
    """The simulated back end's own process: its physics and firmware threads must not compete with
    the station's loop for one interpreter lock (measured in one process: loop lateness p99 84 ms,
    mocap lost every few seconds). It also injects the scenario's faults on the station's clock.

    One duplex pipe ``conn`` is all it shares with the station (no lock: a process killed while
    holding a multiprocessing lock blocks whoever waits on it for ever). To the station:
    ("ready",), ("error", text), ("report", stats) at the end; from it: ("clock", t0) (the
    station's t = 0 on the shared monotonic clock), ("stop",). It stops at "stop", at the pipe's end
    of file (the station is gone), or when its simulator fails; on Linux the kernel also kills it
    when the station dies."""
    end_with_parent(parent_pid)
    try:
        backend = SimulatedBackEnd(config, base_port, natnet_port)
        backend.start()
    except Exception as exc:
        _send_quietly(conn, ("error", f"{type(exc).__name__}: {exc}"))
        return
    _send_quietly(conn, ("ready",))
    faults = _FaultInjector(config, backend)
    t0 = None
    wall0, cpu0 = time.monotonic(), time.process_time()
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
            except (EOFError, OSError):
                break          # the station is gone: nobody to simulate for
            if t0 is not None:
                faults.apply(time.monotonic() - t0, t0)
    finally:
        backend.stop()
        st = backend.server.pacer.stats
        wall = max(time.monotonic() - wall0, 1e-9)
        # whether the simulator kept real time: a lagging world is a slower plant to the station
        _send_quietly(conn, ("report", {
            "wall_s": round(wall, 2),
            "cpu_fraction": round((time.process_time() - cpu0) / wall, 3),
            "max_lag_ms": round(st.max_lag_s * 1e3, 2),
            "skipped_s": round(st.skipped_s, 3),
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

    def __init__(self, config: Config, base_port: int, natnet_port: int) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_backend_process, args=(config, base_port, natnet_port, child,
                                                               os.getpid()),
                                name="simulated-back-end", daemon=True)
        self.proc.start()
        child.close()       # only the child holds its end: its death is this end's EOF
        self.error: str | None = None
        """What the back end reported, or how it died (None while it runs)."""
        self.report: dict = {}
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
) -> dict:
    """Start the simulated back end (its own process) on free loopback ports, fly, stop it.
    ``planner_time_limit_s``: OSQP's real-time limit (a test that compares runs lifts it).
    ``station_hook`` gets the station before it connects (``station.processes`` holds the back
    end's and the planner worker's process ids). A back end that dies mid-run ends the session
    (:class:`SessionWatch`): the summary's ``ended_by`` and ``backend.error`` say which process
    died, how, and when on the run clock."""
    # the planner worker and the thrust map's calibration hover first: their CPU (imports,
    # compiling, a simulated hover) must not be taken from a back end whose world already runs in
    # real time (measured: 267 ms behind, and mocap-lost failsafes, in a clean-clone run)
    for d in config.drones:
        simulated_thrust_map_for(d)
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
    base = free_udp_port(len(config.drones))
    natnet = free_udp_port(2)
    uris = [f"udp://127.0.0.1:{base + i}" for i in range(len(config.drones))]
    backend = BackendProcess(config, base, natnet)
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
            config, uris, natnet, scenario, observer=observer, planner_time_limit_s=planner_time_limit_s,
            planner=planner, fault_schedule=faults,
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


def run_fly(
    config: Config,
    name: str,
    duration_s: float,
    observer=None,
    progress=None,
    station_hook: Callable[[RealtimeStation], None] | None = None,
) -> dict:
    """Real Crazyflies and Motive, as configured: the same station as the simulation's, without
    the simulation's schedule: ``[[sim.faults]]`` never reach a real drone (the station gets no
    fault schedule, and the configuration it holds has none either, whatever the file says). A
    radio or a Motive that goes silent ends the session as :class:`SessionWatch` says."""
    from groundstation.station.firmware_build import thrust_map_for

    if config.sim.faults:
        _log.warning("fly: the configuration's %d [[sim.faults]] are ignored (simulation only)",
                     len(config.sim.faults))
    config = dataclasses.replace(config, sim=dataclasses.replace(config.sim, faults=()))
    # each drone's map for the firmware build it declares: release firmware compensates for the
    # battery itself (a station correction on top made the blind descent climb at 3.3 V)
    maps = [thrust_map_for(d) for d in config.drones]
    station = RealtimeStation(
        config,
        [d.uri for d in config.drones],
        config.mocap.command_port,
        name,
        observer=observer,
        thrust_maps=maps,
        fault_schedule=(),
    )
    try:
        if station_hook is not None:
            station_hook(station)
        return asyncio.run(station.run(duration_s, progress))
    finally:
        station.planner.close()      # run() closes it too; this covers a hook or a start that fails
