"""``sim --fast``: the pipelines against the simulated back end in process, in lockstep virtual time.

The simulated firmware of each drone receives the very CRTP datagrams cflib would send
(drivers/crazyradio/command_packets.py) and the pipelines get mocap poses from the physics world
(truth + white noise, at Motive's configured rate), so this mode runs the same pipeline code on the
same bytes as the real-time simulation over sockets, without sockets or a wall clock: 1 ms physics
steps, the firmware's 500 Hz loops inside them, a control tick every 10 ms.

Faults a scenario can schedule (``[[sim.faults]]``): ``mocap_dropout`` (no poses), ``mocap_glitch``
(the body reported ``vector`` [m] away, 0.6 s on, 0.6 s off: a marker swap), ``radio_silence``
(nothing reaches the drone and no telemetry comes back; the station notices after
``LINK_LOSS_DETECT_S``, as cflib's link-lost event does after 0.25–0.8 s, and sees the link again
``LINK_BACK_S`` after the silence ends), ``link_close`` (the driver closes the link, as cflib's
radio driver does after a dropout: over sockets the simulated server closes the drone's port; here,
with no sockets, nothing gets through while it lasts, the station is told at once, as cflib tells it
when it closes the link, and its reopen is the link seen again ``LINK_BACK_S`` after it ends),
``packet_loss`` (each datagram to the drone lost with
probability ``value``), ``battery_sag`` (the battery held at ``value`` V), ``wind`` (a constant
force ``vector`` [N, world]), and the commands ``emergency_stop`` and ``land`` at ``start_s``.
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from groundstation.config.station_config import Config, DroneConfig, FaultConfig
from groundstation.control.vehicle.disturbances import ConstantWrench
from groundstation.control.vehicle.params import CRAZYFLIE_2_0_SIMULATED
from groundstation.core.drone_pipeline import DronePipeline, TickOutput, world_truth_pose
from groundstation.core.flight_state import FLYING, FlightState, Transition
from groundstation.core.pipeline_inputs import TelemetrySample
from groundstation.drivers.crazyradio.command_packets import (
    emergency_stop_packet,
    extpose_packet,
    notify_stop_packet,
    setpoint_packet,
)
from groundstation.drivers.crazyradio.link import IMU_BLOCK
from groundstation.drivers.crazyradio.messages import imu_to_si
from groundstation.drivers.crazyradio.sim.firmware import SimulatedCrazyflie
from groundstation.drivers.crazyradio.sim.log_blocks import pack_value
from groundstation.drivers.crazyradio.sim.server import advance
from groundstation.drivers.crazyradio.sim.toc import LOG_FLOAT, LOG_TYPES
from groundstation.drivers.crazyradio.sim.world import SimWorld, WorldConfig
from groundstation.planning.scene.agent_board import AgentBoard
from groundstation.station.firmware_build import (
    SIM_CALIBRATION_V,
    sim_firmware_config_for,
    simulated_thrust_map_for,
)
from groundstation.station.operator_commands import OperatorCommands
from groundstation.station.planner_worker import InlinePlanner, PlannerProcess
from groundstation.station.run_summary import ClearanceTracker, DroneRecord, build_summary

LINK_LOSS_DETECT_S = 0.5
GLITCH_PERIOD_S = 0.6
"""A mocap_glitch alternates this long with the wrong pose, then this long with the right one."""
DONE_GRACE_S = 1.5
"""The run goes on this long after every drone has landed or stopped (to see it settle)."""
LINK_BACK_S = 0.2
TELEMETRY_PERIOD_S = 0.1
"""The battery reading's period [s] (the IMU samples carry the newest one)."""
IMU_PERIOD_S = 0.01
"""The IMU log block's period [s] (drivers/crazyradio/link.py ``imu_period_ms``): one sample per tick."""
_LOG_TYPE_CODE = {"float": LOG_FLOAT}
BOOT_S = 0.7
"""Firmware time before the first tick: gyro calibration and pre-flight checks."""
SIM_BATTERY_V = SIM_CALIBRATION_V


def simulated_thrust_map(battery_v: float = SIM_BATTERY_V, drone: DroneConfig | None = None):
    """The station's thrust map of the simulated vehicle for ``drone``'s declared firmware build
    (default: the release build), refitted from one simulated hover as a lab would from a logged
    hover (groundstation/station/firmware_build.py ``simulated_thrust_map_for``); computed once per
    process."""
    return simulated_thrust_map_for(drone, battery_v)


def simulated_vehicles(config: Config) -> list:
    """The true plant of each simulated drone: the simulated Crazyflie 2.0 with its payload, if any
    (the station's own model stays the nominal vehicle: a payload is unknown to it)."""
    return [CRAZYFLIE_2_0_SIMULATED.perturbed(payload_grams=d.payload_grams) if d.payload_grams
            else CRAZYFLIE_2_0_SIMULATED for d in config.drones]


def initial_yaws_rad(config: Config) -> list[float]:
    """Each simulated drone's heading at switch-on [rad] (``[[drones]] start_yaw_deg``)."""
    return [math.radians(d.start_yaw_deg) for d in config.drones]


def _imu_entries(fw: SimulatedCrazyflie) -> list:
    """The firmware's log variables of the link's IMU block (by the names the link asks for), with
    their log types."""
    out = []
    for name, type_name in IMU_BLOCK[2]:
        entry = fw.log_toc.by_name(name)
        if entry is None:
            raise RuntimeError(f"the simulated firmware has no log variable {name}")
        out.append((entry, _LOG_TYPE_CODE[type_name]))
    return out


def _imu_sample(entries) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """One IMU block sample as the link decodes it (each value through its log type: float32), in SI."""
    v = [struct.unpack(LOG_TYPES[code][0], pack_value(entry.getter(), code))[0] for entry, code in entries]
    return imu_to_si(v[0:3], v[3:6])


@dataclass(frozen=True)
class StepView:
    """What an observer (the Rerun view, a test) gets after every control tick."""

    t: float
    positions: np.ndarray
    quaternions: np.ndarray
    outputs: tuple[TickOutput, ...]
    battery_v: tuple[float, ...]
    link_up: tuple[bool, ...]
    tick_ms: tuple[float, ...] = ()
    """Each pipeline's compute time on this tick [ms]."""
    mocap_age_s: tuple[float, ...] = ()
    """Age of each drone's newest pose at this tick [s] (inf before the first)."""


class LockstepSimulation:
    """The configured drones, one world, one agent board, one loop (module docstring)."""

    def __init__(
        self,
        config: Config,
        scenario: str = "",
        *,
        planner_time_limit_s: float = 1.0,
        observer: Callable[[StepView], None] | None = None,
        planner_process: bool = False,
    ) -> None:
        """``planner_process``: plan in a worker process as the real-time service does (the same
        plans; ``bench loop`` measures the loop that way), rather than inline."""
        self.config = config
        self.scenario = scenario or config.name or "sim"
        self.observer = observer
        n = len(config.drones)
        self.n = n
        sim = config.sim
        self.rng = np.random.default_rng(sim.seed)
        vehicles = simulated_vehicles(config)
        wind = [
            ConstantWrench(
                drones=self._drone_indices(f),
                start=BOOT_S + f.start_s,
                stop=BOOT_S + f.start_s + f.duration_s,
                force=f.vector,
            )
            for f in sim.faults
            if f.kind == "wind"
        ]
        self.world = SimWorld(
            vehicles,
            WorldConfig(seed=sim.seed),
            disturbances=wind,
            initial_positions=[list(d.start) for d in config.drones],
            initial_yaws_rad=initial_yaws_rad(config),
        )
        # each firmware built as its drone declares (release: battery-compensated; uncompensated:
        # raw PWM), and the station's map calibrated for that build
        self.firmwares = [
            # (lockstep has no parameter path for the station's Kalman set-up; a simulated drone's
            # estimators start at its start_yaw_deg, which is what the set-up would give it)
            SimulatedCrazyflie(self.world, i, sim_firmware_config_for(d, config.sim.onboard_estimator))
            for i, d in enumerate(config.drones)
        ]
        for fw in self.firmwares:
            fw.set_battery_voltage_override(None)
        self._imu_entries = [_imu_entries(fw) for fw in self.firmwares]
        self.board = AgentBoard()
        # lockstep has no real-time budget: the worker's reply is awaited however long it takes
        self.planner = (PlannerProcess(self.board, timeout_s=60.0) if planner_process
                        else InlinePlanner(self.board))
        # the station's model of the vehicle is the nominal one: payloads are unknown to it
        self.pipelines = [
            DronePipeline(config, d, i, simulated_thrust_map(drone=d), self.board,
                          planner_time_limit_s=planner_time_limit_s, planner=self.planner)
            for i, d in enumerate(config.drones)
        ]
        self.records = [DroneRecord(d.name) for d in config.drones]
        self.recorder = None
        self.clearance = ClearanceTracker(self.records, config.obstacles)
        self.events: list[Transition] = []
        self.operator = OperatorCommands(self.pipelines, sim.faults)
        self._silence_since: list[float | None] = [None] * n
        self._silence_end: list[float | None] = [None] * n
        self.t = 0.0

    def _drone_indices(self, f: FaultConfig) -> tuple[int, ...]:
        if f.drone is None:
            return ()
        return (next(i for i, d in enumerate(self.config.drones) if d.name == f.drone),)

    def _active(self, kind: str, i: int, t: float) -> FaultConfig | None:
        name = self.config.drones[i].name
        for f in self.config.sim.faults:
            if (
                f.kind == kind
                and (f.drone is None or f.drone == name)
                and f.start_s <= t < f.start_s + f.duration_s
            ):
                return f
        return None

    # ----------------------------------------------------------------------------------- running
    def run(
        self, duration_s: float | None = None, progress: Callable[[float, float], None] | None = None
    ) -> dict:
        """Fly for ``duration_s`` of simulated time (default ``[sim] duration_s``), ending early once
        every drone has landed (and sent notify-stop) or stopped; returns the summary dict."""
        try:
            return self._run(duration_s, progress)
        finally:
            self.planner.close()

    def _run(self, duration_s: float | None, progress: Callable[[float, float], None] | None) -> dict:
        duration = self.config.sim.duration_s if duration_s is None else duration_s
        dt = 1.0 / self.config.station.control_rate_hz
        steps_per_tick = round(dt / self.world.dt)
        advance(self.world, self.firmwares, round(BOOT_S / self.world.dt))
        for p in self.pipelines:
            p.set_link(True)
        mocap_period = 1.0 / self.config.mocap.expected_rate_hz
        next_pose = [0.0] * self.n
        next_telemetry = 0.0
        next_imu = 0.0
        battery_v: list[float | None] = [None] * self.n
        done_since: float | None = None
        k = 0
        total_ticks = round(duration / dt)
        for k in range(total_ticks):
            t = k * dt
            self.t = t
            self.operator.apply(t)
            positions, quats = self.world.poses()
            imu_due = t >= next_imu - 1e-9
            for i, p in enumerate(self.pipelines):
                self._battery_fault(i, t)
                silent = self._update_link(i, t)
                if t >= next_telemetry and not silent:
                    battery_v[i] = self.firmwares[i].battery_voltage
                    p.on_telemetry(TelemetrySample(t, battery_v[i]))
                if imu_due and not silent and battery_v[i] is not None:
                    # the IMU log block's sample, as the link gets it; the firmware took it on its
                    # last millisecond, before the last physics step
                    gyro, acc = _imu_sample(self._imu_entries[i])
                    p.on_telemetry(TelemetrySample(t - self.world.dt, battery_v[i], gyro_rad_s=gyro,
                                                   accel_mps2=acc))
                if t >= next_pose[i]:
                    next_pose[i] += mocap_period * max(1, math.floor((t - next_pose[i]) / mocap_period) + 1)
                    if self._active("mocap_dropout", i, t) is None:
                        position = positions[i]
                        glitch = self._active("mocap_glitch", i, t)
                        if glitch is not None and int((t - glitch.start_s) / GLITCH_PERIOD_S) % 2 == 0:
                            # a marker swap: the body is reported ``vector`` away, on and off
                            position = position + np.asarray(glitch.vector)
                        p.on_pose(
                            world_truth_pose(t, position, quats[i], self.config.sim.mocap_noise_m, self.rng)
                        )
                        self.records[i].poses += 1
            if t >= next_telemetry:
                next_telemetry += TELEMETRY_PERIOD_S
            if imu_due:
                next_imu += IMU_PERIOD_S
            outputs = []
            for i, p in enumerate(self.pipelines):
                t0 = time.perf_counter()
                out = p.tick(t)
                elapsed = time.perf_counter() - t0
                rec = self.records[i]
                rec.tick_s.append(elapsed)
                if elapsed > dt:
                    rec.deadline_misses += 1
                self._deliver(i, t, out)
                self.events.extend(out.transitions)
                if self.recorder is not None:
                    self.recorder.output(p.name, out)
                    for tr in out.transitions:
                        self.recorder.event(tr)
                if out.state is FlightState.MISSION and out.reference is not None:
                    rec.errors.append(float(np.linalg.norm(positions[i] - np.asarray(out.reference))))
                outputs.append(out)
            if self.recorder is not None:
                ms = {r.name: round(r.tick_s.last * 1e3, 4) for r in self.records}
                self.recorder.loop_timing(t, ms, None)
            airborne = [
                positions[i][2] > self.config.drones[i].start[2] + 0.05 or self.pipelines[i].state in FLYING
                for i in range(self.n)
            ]
            # the obstacles the API may have changed (one tuple shared by every pipeline)
            self.clearance.set_obstacles(self.pipelines[0].obstacles)
            self.clearance.update(positions, airborne)
            if self.observer is not None:
                self.observer(
                    StepView(
                        t,
                        positions.copy(),
                        quats.copy(),
                        tuple(outputs),
                        tuple(fw.battery_voltage for fw in self.firmwares),
                        tuple(p.link_up for p in self.pipelines),
                        tuple(r.tick_s.last * 1e3 if r.tick_s.count else 0.0 for r in self.records),
                        tuple(t - p.pose.t if p.pose else math.inf for p in self.pipelines),
                    )
                )
            if progress is not None and k % 100 == 0:
                progress(t, duration)
            advance(self.world, self.firmwares, steps_per_tick)
            if self._all_done():
                done_since = t if done_since is None else done_since
                if t - done_since > DONE_GRACE_S:
                    break
            else:
                done_since = None
        flown = (k + 1) * dt
        for rec, p in zip(self.records, self.pipelines, strict=True):
            rec.finish(p)
        self.clearance.flush()
        return build_summary(
            self.scenario, "lockstep", flown, self.records, self.clearance.collisions, self.events
        )

    def _all_done(self) -> bool:
        for p in self.pipelines:
            s = p.state
            if s is FlightState.EMERGENCY:
                continue
            if s is FlightState.LANDED and p.fsm.notify_sent:
                continue
            return False
        return True

    # ----------------------------------------------------------------------------------- faults
    def _update_link(self, i: int, t: float) -> bool:
        """Radio silence now? Also moves the station's view of the link (detection delays)."""
        silent = self._radio_out(i, t)
        p = self.pipelines[i]
        if silent:
            self._silence_end[i] = None
            if self._silence_since[i] is None:
                self._silence_since[i] = t
            closed = self._active("link_close", i, t) is not None   # cflib says so when it closes
            if p.link_up and (closed or t - self._silence_since[i] >= LINK_LOSS_DETECT_S):
                p.set_link(False)
        else:
            if self._silence_since[i] is not None:
                self._silence_since[i] = None
                self._silence_end[i] = t
            end = self._silence_end[i]
            if not p.link_up and end is not None and t - end >= LINK_BACK_S:
                p.set_link(True)
                self._silence_end[i] = None
        return silent

    def _radio_out(self, i: int, t: float) -> bool:
        """Nothing gets through to or from drone ``i`` now (a radio silence, or a link closed)."""
        return self._active("radio_silence", i, t) is not None or self._active("link_close", i, t) is not None

    def _battery_fault(self, i: int, t: float) -> None:
        f = self._active("battery_sag", i, t)
        fw = self.firmwares[i]
        want = f.value if f is not None else None
        if getattr(fw, "_voltage_override", None) != want:
            fw.set_battery_voltage_override(want)

    def interrupt(self) -> None:
        """Ctrl-C: the first lands every flying drone, the second lands at once, the third cuts motors."""
        self.operator.interrupt()

    @property
    def interrupts(self) -> int:
        return self.operator.interrupts

    def _deliver(self, i: int, t: float, out: TickOutput) -> None:
        if self._radio_out(i, t):
            if out.setpoint is not None:
                self.records[i].setpoints_lost += 1
            return
        loss = self._active("packet_loss", i, t)
        fw = self.firmwares[i]

        def send(packet: bytes, count: bool = False) -> None:
            if loss is not None and self.rng.random() < loss.value:
                if count:
                    self.records[i].setpoints_lost += 1
                return
            if count:
                self.records[i].setpoints_sent += 1
            fw.handle(packet)

        if out.setpoint is not None:
            send(setpoint_packet(out.setpoint), count=True)
        if out.extpose is not None:
            send(extpose_packet(out.extpose))
        if out.notify_stop:
            send(notify_stop_packet())
        if out.emergency_stop:
            fw.handle(emergency_stop_packet())  # sent until acknowledged in the lab; here once, reliably
