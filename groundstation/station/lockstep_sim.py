"""``sim --fast``: the pipelines against the simulated back end in process, in lockstep virtual time.

This module is the clock and the simulated I/O; the fleet shell (groundstation/station/fleet.py)
runs the pipelines and keeps the run's records, recorder, clearance, observers and done test.

The simulated firmware of each drone receives the very CRTP datagrams cflib would send
(drivers/crazyradio/command_packets.py) and the pipelines get mocap poses from the physics world
(truth + white noise, at Motive's configured rate), so this mode runs the same pipeline code on the
same bytes as the real-time simulation over sockets, without sockets or a wall clock: 1 ms physics
steps, the firmware's 500 Hz loops inside them, a control tick every 10 ms.

With the delays of real time, deterministically: Motive exposes a frame at ``[mocap]
expected_rate_hz`` on its own schedule (the world's truth at that millisecond) and the station gets
it ``[sim] mocap_latency_s`` later, stamped with its exposure, as the real-time service stamps a
frame (Motive's frame time less its exposure-to-transmit latency; at 120 Hz and a 100 Hz tick the
newest pose is 4-12 ms old when it is used); each packet of a tick reaches its
firmware ``[sim] radio_latency_s`` later (5 ms: the simulated legacy radio's mean uplink wait for
one drone). Without them lockstep flew a height loop that limit-cycled in every real-time soak
(tests/groundstation/station/test_lockstep_delays.py).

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

import dataclasses
import math
import struct
from collections import deque
from collections.abc import Callable

import numpy as np

from groundstation.config.station_config import Config, DroneConfig, FaultConfig
from groundstation.control.vehicle.disturbances import ConstantWrench
from groundstation.control.vehicle.params import (
    CRAZYFLIE_2_0_SIMULATED,
    SIMULATED_ELECTRICAL_TIME_CONSTANT_S,
    SIMULATED_ROTOR_TIME_CONSTANT_S,
    DCMotorParams,
    motor_with_time_constants,
)
from groundstation.core.drone_pipeline import world_truth_pose
from groundstation.core.flight_state import Transition
from groundstation.core.pipeline_inputs import LinkChange, TelemetrySample
from groundstation.core.pipeline_outputs import TickOutput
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
from groundstation.station.fleet import FleetShell, Observation, StepView
from groundstation.station.operator_commands import OperatorCommands
from groundstation.station.run_summary import DroneRecord
from groundstation.station.sim_firmware_build import (
    SIM_CALIBRATION_V,
    sim_firmware_config_for,
    simulated_thrust_map_for,
)

LINK_LOSS_DETECT_S = 0.5
GLITCH_PERIOD_S = 0.6
"""A mocap_glitch alternates this long with the wrong pose, then this long with the right one."""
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
    hover (groundstation/station/sim_firmware_build.py ``simulated_thrust_map_for``); computed once per
    process."""
    return simulated_thrust_map_for(drone, battery_v)


def simulated_vehicles(config: Config) -> list:
    """The true plant of each simulated drone: the simulated Crazyflie 2.0 with its payload, if any,
    and ``[sim] plant_rotor_lag_s`` (the station's own model stays the nominal vehicle: a payload
    and the rotors' lag are unknown to it)."""
    base = CRAZYFLIE_2_0_SIMULATED
    if config.sim.plant_rotor_lag_s != SIMULATED_ROTOR_TIME_CONSTANT_S:
        motor = motor_with_time_constants(DCMotorParams(), config.sim.plant_rotor_lag_s,
                                          SIMULATED_ELECTRICAL_TIME_CONSTANT_S)
        base = dataclasses.replace(base, motor=motor)
    return [base.perturbed(payload_grams=d.payload_grams) if d.payload_grams else base
            for d in config.drones]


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


class LockstepSimulation:
    """The configured drones and one world, in lockstep: the clock and the simulated I/O around one
    fleet shell (groundstation/station/fleet.py; module docstring)."""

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
        # the station's model of the vehicle is the nominal one: payloads are unknown to it. Lockstep
        # has no real-time budget: a worker's reply is awaited however long it takes
        self.fleet = FleetShell(config, [simulated_thrust_map(drone=d) for d in config.drones],
                                scenario=scenario, planner_process=planner_process, planner_timeout_s=60.0,
                                planner_time_limit_s=planner_time_limit_s)
        if observer is not None:
            self.fleet.observers.append(observer)
        self.scenario = self.fleet.scenario
        self.pipelines = self.fleet.pipelines
        self.board, self.planner = self.fleet.board, self.fleet.planner
        self.operator = OperatorCommands(self.fleet, sim.faults)
        self._faults: dict[tuple[str, int], tuple[FaultConfig, ...]] = {}
        for i, d in enumerate(config.drones):
            for f in sim.faults:
                if f.drone is None or f.drone == d.name:
                    self._faults[(f.kind, i)] = (*self._faults.get((f.kind, i), ()), f)
        self._silence_since: list[float | None] = [None] * n
        self._silence_end: list[float | None] = [None] * n
        # the delays of real time (module docstring): mocap frames exposed on Motive's own schedule,
        # packets to the drones on their way
        self._exposure_period = 1.0 / config.mocap.expected_rate_hz
        self._mocap_latency = sim.mocap_latency_s
        self._radio_steps = round(sim.radio_latency_s / self.world.dt)
        self._exposures = 0
        self._start_step = 0
        self._frames: deque[tuple[float, float, np.ndarray, np.ndarray]] = deque()
        """(arrival [s], mid-exposure [s], positions, quaternions) of the frames on their way."""
        self._outbox: deque[tuple[int, int, bytes]] = deque()
        self._next_telemetry = 0.0
        self._next_imu = 0.0
        self._battery_v: list[float | None] = [None] * n
        self.t = 0.0

    @property
    def observer(self) -> Callable[[StepView], None] | None:
        """The one observer of the run (the view, a test), or None."""
        return self.fleet.observers[0] if self.fleet.observers else None

    @observer.setter
    def observer(self, observer: Callable[[StepView], None] | None) -> None:
        self.fleet.observers[:] = [] if observer is None else [observer]

    @property
    def records(self) -> list[DroneRecord]:
        return self.fleet.records

    @property
    def events(self) -> list[Transition]:
        return self.fleet.events

    def _drone_indices(self, f: FaultConfig) -> tuple[int, ...]:
        if f.drone is None:
            return ()
        return (next(i for i, d in enumerate(self.config.drones) if d.name == f.drone),)

    def _active(self, kind: str, i: int, t: float) -> FaultConfig | None:
        """The first scheduled fault of ``kind`` on drone ``i`` at ``t`` [s], or None (looked up
        several times per drone and tick: each drone's faults of each kind are listed once)."""
        for f in self._faults.get((kind, i), ()):
            if f.start_s <= t < f.start_s + f.duration_s:
                return f
        return None

    # ----------------------------------------------------------------------------------- running
    def run(
        self, duration_s: float | None = None, progress: Callable[[float, float], None] | None = None,
        until: Callable[[float], bool] | None = None,
    ) -> dict:
        """Fly for ``duration_s`` of simulated time (default ``[sim] duration_s``), ending early once
        every drone has landed (and sent notify-stop) or stopped, or after a tick at ``t`` [s] for
        which ``until(t)`` is true (a bench that has what it measures); returns the summary dict."""
        try:
            return self._run(duration_s, progress, until)
        finally:
            self.fleet.close()

    def _run(self, duration_s: float | None, progress: Callable[[float, float], None] | None,
             until: Callable[[float], bool] | None = None) -> dict:
        """The clock: boot, then per tick the operator's schedule, the sensors, the fleet's tick and
        the physics steps of the control period, with the mocap frames exposed and the packets
        delivered at their own times inside it (:meth:`_advance_tick`)."""
        fleet = self.fleet
        duration = self.config.sim.duration_s if duration_s is None else duration_s
        dt = fleet.dt
        steps_per_tick = round(dt / self.world.dt)
        advance(self.world, self.firmwares, round(BOOT_S / self.world.dt))
        self._start_step = self.world.step_count
        for i in range(self.n):
            fleet.submit(i, LinkChange(True))
        fleet.begin(duration, progress)
        k = 0
        for k in range(round(duration / dt)):
            t = k * dt
            self.t = t
            self.operator.apply(t)
            self._expose_due()
            positions, quats = self.world.poses()
            self._sense(t)
            seen = Observation(positions, quats, tuple(fw.battery_voltage for fw in self.firmwares))
            done = fleet.step(t, self._deliver, lambda seen=seen: seen)
            self._advance_tick(self._start_step + (k + 1) * steps_per_tick)
            if done or (until is not None and until(t)):
                break
        return fleet.summary("lockstep", (k + 1) * dt)

    # ------------------------------------------------------------------- the delays of real time
    def _exposure_step(self) -> int:
        """The world step of the next mocap exposure."""
        return self._start_step + round(self._exposures * self._exposure_period / self.world.dt)

    def _expose_due(self) -> None:
        """Take the world's truth for every exposure due by now: the frame reaches the station
        ``[sim] mocap_latency_s`` after it, stamped with its exposure (as the real-time service
        stamps it)."""
        while self._exposure_step() <= self.world.step_count:
            exposed = self._exposures * self._exposure_period
            positions, quats = self.world.poses()       # copies
            self._frames.append((exposed + self._mocap_latency, exposed, positions, quats))
            self._exposures += 1

    def _advance_tick(self, end_step: int) -> None:
        """Advance the world to ``end_step``, stopping on the way for each mocap exposure and each
        packet due at the firmware (``[sim] radio_latency_s`` after its tick sent it)."""
        world, outbox = self.world, self._outbox
        while True:
            stop = end_step
            if outbox and outbox[0][0] < stop:
                stop = max(outbox[0][0], world.step_count)
            exposure = self._exposure_step()
            if exposure < stop:
                stop = exposure
            if stop > world.step_count:
                advance(world, self.firmwares, stop - world.step_count)
            while outbox and outbox[0][0] <= world.step_count:
                _, i, packet = outbox.popleft()
                self.firmwares[i].handle(packet)
            if world.step_count >= end_step:
                return
            self._expose_due()

    def _sense(self, t: float) -> None:
        """This tick's inputs from the simulated drones and Motive, as the station would receive
        them: link changes, telemetry (battery, IMU) and the mocap frames that have arrived by now,
        under the scheduled faults."""
        fleet = self.fleet
        imu_due = t >= self._next_imu - 1e-9
        telemetry_due = t >= self._next_telemetry
        frames = []
        while self._frames and self._frames[0][0] <= t + 1e-9:
            frames.append(self._frames.popleft())
        for i in range(self.n):
            self._battery_fault(i, t)
            silent = self._update_link(i, t)
            if telemetry_due and not silent:
                self._battery_v[i] = self.firmwares[i].battery_voltage
                fleet.submit(i, TelemetrySample(t, self._battery_v[i]))
            battery = self._battery_v[i]
            if imu_due and not silent and battery is not None:
                # the IMU log block's sample, as the link gets it; the firmware took it on its
                # last millisecond, before the last physics step
                gyro, acc = _imu_sample(self._imu_entries[i])
                fleet.submit(i, TelemetrySample(t - self.world.dt, battery, gyro_rad_s=gyro, accel_mps2=acc))
            for _arrived, exposed, frame_positions, frame_quats in frames:
                # the cameras' faults act at the exposure: a dropped or swapped frame is one
                # exposed while the fault lasts, whenever it reaches the station
                if self._active("mocap_dropout", i, exposed) is not None:
                    continue
                position = frame_positions[i]
                glitch = self._active("mocap_glitch", i, exposed)
                if glitch is not None and int((exposed - glitch.start_s) / GLITCH_PERIOD_S) % 2 == 0:
                    # a marker swap: the body is reported ``vector`` away, on and off
                    position = position + np.asarray(glitch.vector)
                # stamped at its exposure, as the real-time service stamps it (Motive's frame
                # time less its exposure-to-transmit latency): the estimators fuse it at the time
                # it was measured, and it reaches them ``mocap_latency_s`` later
                fleet.submit(i, world_truth_pose(exposed, position, frame_quats[i],
                                                 self.config.sim.mocap_noise_m, self.rng))
        if telemetry_due:
            self._next_telemetry += TELEMETRY_PERIOD_S
        if imu_due:
            self._next_imu += IMU_PERIOD_S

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
                self.fleet.submit(i, LinkChange(False))
        else:
            if self._silence_since[i] is not None:
                self._silence_since[i] = None
                self._silence_end[i] = t
            end = self._silence_end[i]
            if not p.link_up and end is not None and t - end >= LINK_BACK_S:
                self.fleet.submit(i, LinkChange(True))
                self._silence_end[i] = None
        return silent

    def _radio_out(self, i: int, t: float) -> bool:
        """Nothing gets through to or from drone ``i`` now (a radio silence, or a link closed)."""
        return self._active("radio_silence", i, t) is not None or self._active("link_close", i, t) is not None

    def _battery_fault(self, i: int, t: float) -> None:
        f = self._active("battery_sag", i, t)
        fw = self.firmwares[i]
        want = f.value if f is not None else None
        if fw.battery_voltage_override != want:
            fw.set_battery_voltage_override(want)

    def interrupt(self) -> None:
        """Ctrl-C: the first lands every flying drone, the second lands at once, the third cuts motors."""
        self.operator.interrupt()

    @property
    def interrupts(self) -> int:
        return self.operator.interrupts

    def _deliver(self, i: int, out: TickOutput) -> bool | None:
        """Drone ``i``'s tick output to its simulated firmware as CRTP packets, through the
        scheduled radio faults, each handed to the firmware ``[sim] radio_latency_s`` later; whether
        the setpoint got there (None: there was none)."""
        t = out.t
        if self._radio_out(i, t):
            return None if out.setpoint is None else False
        loss = self._active("packet_loss", i, t)
        due = self.world.step_count + self._radio_steps
        outbox = self._outbox

        def send(packet: bytes) -> bool:
            if loss is not None and self.rng.random() < loss.value:
                return False
            outbox.append((due, i, packet))
            return True

        sent = None
        if out.setpoint is not None:
            sent = send(setpoint_packet(out.setpoint))
        if out.extpose is not None:
            send(extpose_packet(out.extpose))
        if out.notify_stop:
            send(notify_stop_packet())
        if out.emergency_stop:
            # sent until acknowledged in the lab; here once, reliably
            outbox.append((due, i, emergency_stop_packet()))
        return sent
