"""The real-time station: the fleet shell on the monotonic clock, with cflib links and NatNet as its I/O.

This is what flies the lab (``groundstation fly``: real Crazyflies and Motive) and the real-time
simulation (``groundstation sim`` without ``--fast``: groundstation/station/sim_backend.py starts
the simulated back end on 127.0.0.1 and flies it with this very station): stock cflib links
(drivers/crazyradio, one thread each) and the asyncio NatNet client, so nothing in the control path
knows whether it is a simulation. This module imports no simulator.

The loop is asyncio on the monotonic clock, drift-free: tick k is due at start + k·period, and each
tick records its lateness; a tick a whole period late skips the slots it missed, and every tick
waits through the event loop, however late (groundstation/station/loop_clock.py, which also lands
the fleet when the loop cannot keep its rate: ``station.overload_land_fraction``); the fleet shell
(groundstation/station/fleet.py) runs the pipelines' ticks, times them (a tick whose lateness and
compute time exceed the period is a deadline miss) and keeps the records, the recorder, the
clearance, the observers and the done test. The Rerun view gets copies through its bounded queue
(never blocks the loop).

What the session flies through can die: the simulated back end's process, a Crazyradio, Motive.
:class:`SessionWatch` ends the session then, after the drones' own failsafes, with the cause in
the summary (``ended_by``): a drone still flying is never abandoned.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from groundstation.config.station_config import Config, FaultConfig, station_link_config
from groundstation.control.math.quaternion import yaw_of_unit
from groundstation.control.vehicle.thrust_map import ThrustMap
from groundstation.core.drone_pipeline import DronePipeline
from groundstation.core.firmware_clock import FirmwareClock, MotiveClock
from groundstation.core.flight_state import Transition
from groundstation.core.pipeline_inputs import LinkChange, PipelineInput, PoseSample, TelemetrySample
from groundstation.core.pipeline_outputs import TickOutput
from groundstation.drivers.crazyradio.async_link import AsyncCrazyflieLink
from groundstation.drivers.crazyradio.messages import AttitudeTelemetry, ImuTelemetry, LinkEvent, LinkHealth
from groundstation.drivers.optitrack_natnet.client import MocapPose, NatNetClient, NatNetClientConfig
from groundstation.planning.mpc.fleet_planner import Planner
from groundstation.station.fleet import FleetShell, Observation, StepView
from groundstation.station.loop_clock import LoopLoad, OverloadGuard, TickClock, next_tick
from groundstation.station.onboard_estimator_setup import EstimatorSetupError, setup_onboard_estimator
from groundstation.station.operator_commands import OperatorCommands
from groundstation.station.planner_worker import PlannerProcess
from groundstation.station.radio_budget import log_budget_warnings, measured_radio, radio_budgets
from groundstation.station.recent_samples import RecentSamples
from groundstation.station.run_summary import DroneRecord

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


STATION_SWITCH_INTERVAL_S = 5e-4
"""The station's interpreter hands its lock to a waiting thread after this long [s] while it flies
(Python's default: 5 ms), so the loop's thread gets it back soon (:meth:`RealtimeStation.run`)."""

PLANNER_TICK_WAIT = 0.2
"""The share of a control period the loop may wait for the planner worker's replies in one tick, all
drones together (planner_worker.py ``tick_wait_s``)."""


@dataclass
class LoopStats:
    lateness_s: RecentSamples = field(default_factory=RecentSamples)
    misses: int = 0
    """Ticks that started a period late or more, and the ticks skipped."""
    skipped: int = 0


class RealtimeStation:
    """The 100 Hz service loop over real sockets (module docstring)."""

    def __init__(
        self,
        config: Config,
        uris: list[str],
        natnet_port: int,
        scenario: str = "",
        *,
        thrust_maps: Sequence[ThrustMap],
        observer: Callable[[StepView], None] | None = None,
        planner_time_limit_s: float = 4e-3,
        planner: Planner | None = None,
        fault_schedule: Sequence[FaultConfig] = (),
    ) -> None:
        """``thrust_maps``: each drone's map (``fly``: the declared firmware build's,
        groundstation/station/firmware_build.py; the simulation: the simulated build's calibrated
        one). ``planner``: a planner already started on its own board (``planner.board``); default:
        one started here as ``station.planner_process`` says. ``fault_schedule``: the simulation's
        ``[[sim.faults]]`` whose ``land`` and ``emergency_stop`` the station requests on their time
        (``run_realtime_sim`` passes them); none by default, and never in ``fly``: a simulation's
        schedule must not cut a real drone's motors."""
        self.config = config
        self.uris = uris
        self.natnet_port = natnet_port
        # a worker has one control period to answer, on top of the tick since the submit (planner_worker.py)
        self.fleet = FleetShell(config, thrust_maps, scenario=scenario, planner=planner,
                                planner_process=config.station.planner_process,
                                planner_timeout_s=1.0 / config.station.control_rate_hz,
                                planner_time_limit_s=planner_time_limit_s,
                                planner_tick_wait_s=PLANNER_TICK_WAIT / config.station.control_rate_hz)
        if observer is not None:
            self.fleet.observers.append(observer)
        self.scenario = self.fleet.scenario
        self.pipelines = self.fleet.pipelines
        self.board, self.planner = self.fleet.board, self.fleet.planner
        self.stats = LoopStats()
        self.overload: OverloadGuard | None = None
        """The loop's overload guard, while and after the loop runs (loop_clock.py)."""
        self.operator = OperatorCommands(self.fleet, fault_schedule)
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
        self._motive_clock = MotiveClock()
        """Motive's frame times on the station clock (the poses' stamps)."""
        self._battery_v: list[float | None] = [None] * len(config.drones)
        """The newest ``pm.vbat`` of each drone, carried by its IMU samples."""

    def interrupt(self) -> None:
        self.operator.interrupt()

    @property
    def interrupts(self) -> int:
        return self.operator.interrupts

    @property
    def records(self) -> list[DroneRecord]:
        return self.fleet.records

    @property
    def events(self) -> list[Transition]:
        return self.fleet.events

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
        self.api = StationApi(StationCommands(self.fleet), cfg.command_endpoint, cfg.publish_endpoint, keys)
        publisher = self.publisher = StatePublisher(self.api, self.config.station.control_rate_hz)
        # the states go out first after every tick, before the view
        self.fleet.observers.insert(0, lambda view: publisher(view.t, self.pipelines, view.outputs))
        _log.info("API: commands on %s, states on %s", self.api.command_endpoint, self.api.publish_endpoint)

    def _on_pose(self, pose: MocapPose) -> None:
        i = self._by_body.get(str(pose.name)) if pose.name is not None else None
        if i is None:
            i = self._by_body.get(str(pose.body_id))  # a rigid body configured by streaming id
        if i is None or not pose.tracking_valid:
            return
        self._last_pose_t = pose.receive_time - self._t0
        # stamped by Motive's own frame time on the receive clock: when the frame arrives at the
        # fastest, not when the loop read it (firmware_clock.py MotiveClock), less Motive's own
        # exposure-to-transmit latency: the estimators fuse a pose at its exposure (the ESEKF, its
        # IMU samples at theirs, refused poses stamped 4 ms late at 1 m/s and hit the obstacle)
        t = self._last_pose_t if pose.motive_time_s is None else \
            self._motive_clock.to_receive_clock(pose.motive_time_s, pose.receive_time) - self._t0
        if pose.motive_time_s is not None and pose.transmit_latency_s is not None:
            t -= pose.transmit_latency_s
        self.fleet.submit(i, PoseSample(t, pose.position, pose.quaternion))
        if self._frame is not None:
            self._frame.set()

    async def run(self, duration_s: float, progress: Callable[[float, float], None] | None = None) -> dict:
        # the loop's thread shares one interpreter lock with cflib's threads (four per link) and the
        # flight recorder's: at Python's 5 ms switch interval a tick that had to hand the lock over
        # got it back up to 5 ms later (bench soak, 4 drones: a drone's tick p99 6 ms)
        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(STATION_SWITCH_INTERVAL_S)
        try:
            return await self._run(duration_s, progress)
        finally:
            sys.setswitchinterval(switch_interval)

    async def _run(self, duration_s: float, progress: Callable[[float, float], None] | None) -> dict:
        cfg = self.config
        self._t0 = time.monotonic()
        m = cfg.mocap
        bodies = [d.rigid_body for d in cfg.drones]
        self.mocap = NatNetClient(natnet_client_config(m, self.natnet_port, bodies), on_pose=self._on_pose)
        if self.fleet.recorder is not None:
            t0, recorder = self._t0, self.fleet.recorder
            self.mocap.on_datagram = lambda data, now, ch: recorder.natnet_datagram(data, now - t0, ch)
        try:
            await self.mocap.connect()
            await self._check_rigid_bodies()
            self._start_api()
            # the radios' budgets (parsing refused one over its capacity): a crowded one is said now
            log_budget_warnings(cfg)
            link_config = station_link_config(cfg)
            self.links = [AsyncCrazyflieLink(uri, link_config) for uri in self.uris]
            await asyncio.gather(*(link.connect(self.connect_progress) for link in self.links))
            await self._setup_onboard_estimators()
            for i, link in enumerate(self.links):
                link.unlock_thrust()
                self.fleet.submit(i, LinkChange(True))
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

    def _link_inputs(self, i: int, t: float, msgs, link=None) -> list[PipelineInput]:
        """One tick's messages of drone ``i``'s link as its pipeline's inputs, in order. A link that
        went down and came back within one tick (a reopen takes milliseconds) still shows the state
        machine the loss: the "up" waits for the next tick, so link_lost, then link back, are both
        on record."""
        inputs: list[PipelineInput] = []
        if self._link_up_next_tick[i]:
            self._link_up_next_tick[i] = False
            inputs.append(LinkChange(True))
        went_down = False
        for msg in msgs:
            if isinstance(msg, ImuTelemetry):
                # every IMU sample, at its own time: the firmware's timestamp on the station clock
                # (a tick can drain two or none of them). Carried with the newest battery reading;
                # none before the first one (a few ms after connect), so that no sample has no voltage.
                battery = self._battery_v[i]
                t_imu = self._imu_clocks[i].to_receive_clock(msg.cf_time_s, msg.receive_time) - self._t0
                if battery is not None:
                    inputs.append(TelemetrySample(t_imu, battery, gyro_rad_s=msg.angular_velocity,
                                                  accel_mps2=msg.specific_force))
            elif isinstance(msg, AttitudeTelemetry):
                self._battery_v[i] = msg.battery_voltage
                inputs.append(TelemetrySample(t, msg.battery_voltage))
            elif isinstance(msg, LinkHealth):
                self.link_health[i] = msg
            elif isinstance(msg, LinkEvent):
                self.link_log[i].event(t, msg, None if link is None else link.link.last_reconnect_ms)
                if msg.kind in ("link_lost", "disconnected", "connection_failed"):
                    inputs.append(LinkChange(False))
                    went_down = True
                    self._link_up_next_tick[i] = False
                elif msg.kind in ("connected", "reconnected", "link_restored"):
                    # link_restored: telemetry flows again after a silence (link.py _watch); the
                    # state machine then holds an airborne drone or lands one on the floor
                    if went_down:
                        self._link_up_next_tick[i] = True
                    else:
                        inputs.append(LinkChange(True))
        return inputs

    def _receive(self, i: int, t: float) -> None:
        """What drone ``i``'s link brought since the last tick, to its pipeline (before its tick)."""
        link = self.links[i]
        for msg in self._link_inputs(i, t, link.latest_nowait(), link):
            self.fleet.submit(i, msg)

    def _observe(self) -> Observation:
        """Where the drones are as mocap says (a drone with no pose yet: at its start), and their
        batteries as telemetry says."""
        pipelines = self.fleet.pipelines
        return Observation(
            np.array([p.pose.position if p.pose else d.start
                      for p, d in zip(pipelines, self.config.drones, strict=True)]),
            np.array([p.pose.quaternion if p.pose else (1.0, 0.0, 0.0, 0.0) for p in pipelines]),
            tuple(p.telemetry.battery_v if p.telemetry else math.nan for p in pipelines),
            tuple(p.pose is not None for p in pipelines),
        )

    async def _loop(self, duration_s: float, progress) -> dict:
        """The clock: each tick, on time (or on Motive's frame), the session's end, the back end's
        health, the operator, the API, then the fleet's tick with the links as its I/O."""
        fleet = self.fleet
        period = fleet.dt
        start = time.monotonic()
        if self.on_clock_start is not None:
            self.on_clock_start(self._t0)  # the back end's faults run on this clock
        fleet.begin(duration_s, progress)
        time_up = False
        frame_sync = self.config.station.tick_on_mocap
        if frame_sync:
            self._frame = asyncio.Event()
        due = start
        clock = TickClock(start, period)
        load = LoopLoad(period)
        guard = self.overload = OverloadGuard(
            len(self.pipelines), period, land_fraction=self.config.station.overload_land_fraction,
            land_after_s=self.config.station.overload_land_after_s)
        work_s = 0.0
        while True:
            now = time.monotonic()
            skipped = 0
            if frame_sync:
                # tick when Motive's frame lands; the clock (half a period late) only as a fallback
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._frame.wait(), timeout=max(0.0, due + 0.5 * period - now))
                got_frame = self._frame.is_set()
                self._frame.clear()
                now = time.monotonic()
                lateness = 0.0 if got_frame else max(0.0, now - due - 0.5 * period)
                if not got_frame and lateness >= period:  # the fallback a whole period late: skip ahead
                    skipped = int(lateness // period)
                    due += skipped * period
                    lateness -= skipped * period
                due = now + period if got_frame else due + period
            else:
                # through the event loop even when late: ticks run back to back without yielding read
                # no socket (loop_clock.py: every drone's mocap timed out at once)
                now, start_of = await next_tick(clock)
                lateness, skipped = start_of.lateness_s, start_of.skipped
            self.stats.lateness_s.append(lateness)
            self.stats.skipped += skipped
            if lateness > period:
                self.stats.misses += 1
            self.stats.misses += skipped
            t = now - self._t0
            load.note(now, skipped, work_s)
            verdict = guard.update(t, load.figures(), any(fleet.flying()))
            if verdict.warning is not None:
                (_log.error if verdict.land else _log.warning)("%s", verdict.warning)
            if verdict.land:
                fleet.request("land", [i for i, flying in enumerate(fleet.flying()) if flying])
            if now - start >= duration_s:
                # the session's time is up: a drone still in the air lands first (closing its link
                # would send a zero setpoint, and the firmware's watchdog stops its motors: it drops)
                airborne = [i for i, flying in enumerate(fleet.flying()) if flying]
                if not airborne or now - start >= duration_s + SESSION_END_LANDING_S:
                    break
                if not time_up:
                    time_up = True
                    _log.warning("session time (%.0f s) is up: landing %s first", duration_s,
                                 ", ".join(self.pipelines[i].name for i in airborne))
                    fleet.request("land", airborne)
            if self.backend_watch is not None and self.watch.cause is None:
                self._check_backend(t)
            self.operator.apply(t)
            if self.api is not None:
                self.api.poll()
            w0 = time.perf_counter()
            done = fleet.step(t, self._send, self._observe, lateness_s=lateness,
                              before_tick=lambda i, t=t: self._receive(i, t))
            work_s = time.perf_counter() - w0
            if self.watch.update(t, [p.link_up for p in self.pipelines], self._last_pose_t, fleet.flying()):
                _log.error("the session ends at t = %.2f s: %s", t, self.watch.cause.reason)
                break
            if done:
                break
        flown = time.monotonic() - start
        summary = fleet.summary("realtime", flown)
        late = self.stats.lateness_s.values() * 1e3
        summary["loop"] = {
            "lateness_p50_ms": round(float(np.median(late)), 3),
            "lateness_p99_ms": round(float(np.percentile(late, 99)), 3),
            "deadline_misses": self.stats.misses,
            "ticks_skipped": self.stats.skipped,
            **guard.summary(),
        }
        summary["ended_by"] = self.watch.cause.to_dict() if self.watch.cause is not None else None
        self._link_summary(summary, flown)
        self._radio_summary(summary)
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

    def _radio_summary(self, summary: dict) -> None:
        """Each Crazyradio in the summary (``radios``): its budget as configured
        (groundstation/station/radio_budget.py) and what its drones' links measured at the end (the
        worst loss and ping latency; over radio, cflib's packets per second)."""
        index = {d.name: i for i, d in enumerate(self.config.drones)}
        out = []
        try:
            for budget in radio_budgets(self.config):
                members = [index[n] for n in budget.drones]
                healths = [self.link_health[i] for i in members if self.link_health[i] is not None]
                rates = [self.links[i].link.uplink_rate_pps for i in members if i < len(self.links)]
                got = measured_radio(healths, rates)
                out.append({**budget.to_dict(), "measured": {
                    "loss": _round(got.loss, 4), "latency_ms": _round(got.latency_ms, 2),
                    "packets_per_s": _round(got.packets_per_s, 1)}})
        except Exception:      # a report: it must not cost the flight's summary
            _log.exception("the radios' summary failed")
            out = []
        summary["radios"] = out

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
        for i, p in enumerate(self.pipelines):
            if p.link_up:
                self.fleet.submit(i, LinkChange(False))

    def _send(self, i: int, out: TickOutput) -> bool | None:
        """Drone ``i``'s tick output to its radio link; whether the setpoint went out (None: there
        was none). Then the mocap-pose-to-setpoint latency of a setpoint sent."""
        link = self.links[i]
        sent = None
        try:
            if out.setpoint is not None:
                sent = bool(link.link.is_connected)
                if sent:
                    link.send_setpoint(out.setpoint)
            if out.extpose is not None and link.link.is_connected:
                link.send_extpose(out.extpose)
            if out.notify_stop and link.link.is_connected:
                link.link.notify_setpoint_stop()
            if out.emergency_stop:
                link.emergency_stop()
        except Exception as exc:  # a link error must not stop the other drones' ticks
            _log.warning("%s: send failed: %s", link.uri, exc)
            sent = sent is True        # a setpoint that went out before the failure did go out
        p = self.pipelines[i]
        if p.pose is not None and out.setpoint is not None:
            self.latencies_s.append(time.monotonic() - self._t0 - p.pose.t)
        return sent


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
    KEEP = 1000
    """The most recent losses and reopens whose times are kept (a link that flaps for hours must
    not grow the station's memory; the counts cover the whole run)."""

    def __init__(self, name: str) -> None:
        from collections import deque

        self.name = name
        self.lost_at: deque[float] = deque(maxlen=self.KEEP)
        self.reconnected_at: deque[float] = deque(maxlen=self.KEEP)
        self.reconnect_ms: deque[float] = deque(maxlen=self.KEEP)
        self.losses = 0
        self.reconnects = 0
        self._said_at = -math.inf
        self._quiet = 0

    def event(self, t: float, msg: LinkEvent, reconnect_ms: float | None = None) -> None:
        """``reconnect_ms``: the link's own measure of a reopen (cflib's close to the first answer)."""
        if msg.kind == "link_lost":
            self.losses += 1
            self.lost_at.append(t)
            self._say(t, f"radio link lost at t = {t:.2f} s: {msg.detail}")
        elif msg.kind == "reconnected":
            self.reconnects += 1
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
            "losses": self.losses,
            "reconnects": self.reconnects,
            "lost_at": [round(x, 3) for x in self.lost_at],
            "reconnected_at": [round(x, 3) for x in self.reconnected_at],
            "reconnect_ms": [round(x, 1) for x in self.reconnect_ms],
        }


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
