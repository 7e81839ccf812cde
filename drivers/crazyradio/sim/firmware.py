"""One simulated Crazyflie 2.x firmware: CRTP in, CRTP out, stepped with the physics world.

It answers everything cflib 0.1.34 and the ground station use, as current firmware does
(shared/reference/crtp-firmware.md; firmware tag 2026.08, CRTP protocol version 12): link and
platform services, log TOC v2 and log blocks, parameter TOC v2, memory count 0, console, supervisor,
legacy RPYT and generic STOP setpoints, the meta channel, external position and pose. Onboard it runs
the loops of the real flight software at their rates, on the world's 1 ms clock:

    1 kHz  physics step; the IMU at 1 kHz during the boot calibration only
    500 Hz IMU sample (specific force and body rate from the physics, with noise and biases): every
           loop that reads it runs on even milliseconds, so it is sampled at the rate it is read;
           commander -> supervisor filter -> PID attitude and rate controllers; power distribution
           of the control output -> motor PWM ratios -> motor duty (its input changes at 500 Hz;
           the battery filter still advances per 1 kHz tick, two at a time in closed form)
    250 Hz complementary estimator (default) / 100 Hz Kalman (``stabilizer.estimator = 2``)
    100 Hz battery model and the idle high-level planner's null setpoints
    50 Hz  barometer
    25 Hz  supervisor (watchdog, tumble, e-stop)

At boot the gyroscope bias is measured from 512 samples while the drone rests, as the firmware's
sensor task does (``sensors_bmi088_bmp3xx.c``); until then the pre-flight checks do not pass and
the motors stay off.

"Boot" state (thrust lock, supervisor state, parameter values, uptime) survives a reconnect; only
the log blocks are reset, as on the real drone. The class is pure given its world and generator:
no sockets and no wall clock (the UDP server owns those).

A large fleet runs the 2 ms loops of its drones as one array state instead of one tick each
(fleet_firmware.py, chosen by ``server.advance`` from the fleet's size; the same numbers): the
drone's hot state then lives in the fleet's arrays, and reading it here (log variables, ``acc_g``,
``motor_ratio``, ``estimate()``...) brings it up to date first.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from groundstation.control.math import quaternion as quat
from groundstation.control.parameter_error import ParameterError
from groundstation.control.vehicle.params import GRAVITY
from groundstation.control.vehicle.thrust_map import (
    FIRMWARE_COMMAND_FULL_SCALE,
    FIRMWARE_THRUST_MAX_PER_MOTOR_N,
    MOTOR_COUNT,
)
from groundstation.drivers.crazyradio.crtp import MAX_PAYLOAD, CrtpError, Port, decode, encode
from groundstation.drivers.crazyradio.sim.battery import BatteryModel, BatteryParams, motor_current_estimate
from groundstation.drivers.crazyradio.sim.commander import Commander
from groundstation.drivers.crazyradio.sim.log_blocks import LogBlocks
from groundstation.drivers.crazyradio.sim.onboard_control import (
    PWM_MAX,
    AttitudeSetpoint,
    ControlOutput,
    OnboardPidController,
    PowerDistribution,
    PowerDistributionConfig,
    onboard_attitude_smc,
)
from groundstation.drivers.crazyradio.sim.onboard_estimator import (
    DEFAULT_EXT_POS_STD_M,
    DEFAULT_EXT_QUAT_STD,
    ESTIMATOR_COMPLEMENTARY,
    ESTIMATOR_KALMAN,
    ComplementaryEstimator,
    KalmanEstimator,
    KalmanParams,
)
from groundstation.drivers.crazyradio.sim.sensors import Barometer, BarometerParams, ImuModel, ImuNoise
from groundstation.drivers.crazyradio.sim.supervisor import Supervisor
from groundstation.drivers.crazyradio.sim.toc import (
    LOG_FLOAT,
    LOG_INT8,
    LOG_UINT8,
    LOG_UINT16,
    PARAM_CORE,
    PARAM_FLOAT,
    PARAM_RONLY,
    PARAM_UINT8,
    PARAM_UINT16,
    PARAM_UINT32,
    Toc,
    TocSpec,
)
from groundstation.drivers.crazyradio.sim.world import SimWorld

CRTP_PROTOCOL_VERSION = 12
FIRMWARE_VERSION = "2026.08-sim"
FIRMWARE_REVISION = (0x2A18FC29, 0x9D7B)
"""``firmware.revision0/revision1``: the first 8 and next 4 hex digits of the firmware commit the
simulation follows (2a18fc299d7b, Aug 2026; src/utils/src/version.vtpl); ``firmware.modified`` 0."""
DEVICE_TYPE = "Crazyflie 2.0 (simulated)"
STEP_S = 1e-3
"""The firmware's tick [s]: one per physics step (its 1 kHz loops; the 500 Hz ones every second)."""
LINK_INACTIVITY_MS = 1000
"""No datagram for this long resets the log blocks (RADIO_ACTIVITY_TIMEOUT_MS, reference §4)."""

CONTROLLER_PID = 1
CONTROLLER_SMC = 6
"""Simulation only (not a firmware value): the thesis's attitude SMC (3.25)-(3.47) onboard."""

# Link port channels and platform commands
LINK_ECHO, LINK_SOURCE, LINK_SINK = 0, 1, 2
PLATFORM_COMMAND, PLATFORM_VERSION = 0, 1
VERSION_GET_PROTOCOL, VERSION_GET_FIRMWARE, VERSION_GET_DEVICE_TYPE = 0, 1, 2
PARAM_TOC, PARAM_READ, PARAM_WRITE, PARAM_MISC = 0, 1, 2, 3
TOC_GET_ITEM_V2, TOC_GET_INFO_V2 = 2, 3
LOG_TOC, LOG_CONTROL, LOG_DATA = 0, 1, 2
SUPERVISOR_INFO, SUPERVISOR_COMMAND = 0, 1
LOCALIZATION_EXTPOS, LOCALIZATION_GENERIC = 0, 1
EXT_POSE = 8
LEGACY_ESTOP, LEGACY_ESTOP_WATCHDOG = 3, 4


@dataclass(frozen=True)
class SimFirmwareConfig:
    """Settings of one simulated Crazyflie."""

    battery_compensated: bool = True
    """Current firmware's battery-compensated thrust (default), or the raw PWM duty of the
    thesis's 2018 firmware (``False``)."""
    estimator: int = ESTIMATOR_COMPLEMENTARY
    """Boot value of ``stabilizer.estimator`` (1 complementary, 2 Kalman)."""
    imu_noise: ImuNoise = field(default_factory=ImuNoise)
    barometer: BarometerParams = field(default_factory=BarometerParams)
    battery: BatteryParams = field(default_factory=BatteryParams)
    tumble_check: bool = True
    toc_request_delay_ms: int = 0
    """Each reply of the connect sequence's one-by-one requests (a TOC entry, a parameter value) is
    held this long [ms of firmware time]: a radio link's round trip, or a slow firmware, so that a
    first connect takes as long as over radio (current firmware: ~1030 TOC entries + 403 values)."""
    param_refusals: tuple[tuple[str, str], ...] = ()
    """Parameters this firmware refuses, as ``(group.name, how)``: ``"silent"`` (a write gets no
    answer), ``"other"`` (a write is ignored and the old value echoed), ``"read_only"`` (RONLY in the
    TOC) or ``"missing"`` (not in the TOC: an older or differently built firmware)."""
    answer_pings: bool = True
    """Answer the link-control echo cflib pings with (False: every other request is answered, the
    pings never, so cflib's latency never updates: the case a link check must not pass)."""

    def __post_init__(self) -> None:
        if self.estimator not in (ESTIMATOR_COMPLEMENTARY, ESTIMATOR_KALMAN):
            raise ParameterError(f"estimator must be 1 (complementary) or 2 (Kalman), "
                                 f"got {self.estimator!r}")
        d = self.toc_request_delay_ms
        if not isinstance(d, int) or isinstance(d, bool) or not 0 <= d <= 1000:
            raise ParameterError(f"toc_request_delay_ms must be an integer 0..1000 ms, got {d!r}")
        for item in self.param_refusals:
            if (not isinstance(item, tuple) or len(item) != 2 or not isinstance(item[0], str)
                    or "." not in item[0] or item[1] not in PARAM_REFUSALS):
                raise ParameterError(f"param_refusals entries must be (\"group.name\", how) with how one "
                                     f"of {', '.join(PARAM_REFUSALS)}; got {item!r}")


PARAM_REFUSALS = ("silent", "other", "read_only", "missing")


@dataclass
class FirmwareFaults:
    """Faults of the drone itself, injected on request (link faults live in the UDP server)."""

    stuck_motor: int | None = None
    """Index 0..3 of a motor whose duty is frozen at ``stuck_duty``."""
    stuck_duty: float = 0.0


@dataclass
class FirmwareStats:
    """Counters a person debugging the link wants to see."""

    packets_in: int = 0
    packets_out: int = 0
    malformed: int = 0
    unknown_port: int = 0
    extpos_dropped: int = 0
    extpos_accepted: int = 0
    toc_item_requests: int = 0
    log_resets_on_inactivity: int = 0


class SimulatedCrazyflie:
    """The firmware of drone ``index`` of ``world``; call :meth:`handle` for every datagram and
    :meth:`tick` once per 1 ms physics step (before the step)."""

    def __init__(self, world: SimWorld, index: int, config: SimFirmwareConfig | None = None,
                 rng: np.random.Generator | None = None) -> None:
        if abs(world.dt - STEP_S) > 1e-12:
            raise ParameterError(f"the simulated firmware runs on a 1 ms physics step, "
                                 f"got {world.dt} s")
        world.check_index(index)
        self.world = world
        self.index = index
        self.config = config or SimFirmwareConfig()
        self.rng = rng if rng is not None else np.random.default_rng(world.config.seed + 1000 + index)
        self.params_physical = world.fleet.params[index]
        self._boot_step = world.step_count
        self.stats = FirmwareStats()
        self.faults = FirmwareFaults()
        self._outbox: list[bytes] = []
        # The fleet firmware (fleet_firmware.py) that holds this drone's hot state in its arrays
        # while the drone is in the fleet's common configuration (None: these objects hold it), the
        # fleet version these objects were last brought up to, and where this drone reports that
        # something outside the loops (a packet, a fault) may have changed its configuration.
        self._fleet = None
        self._fleet_synced = -1
        self._touch_sink: list[int] | None = None
        # onboard software
        self.commander = Commander()
        self.supervisor = Supervisor(tumble_check=self.config.tumble_check)
        self._controller = OnboardPidController()
        self.smc = onboard_attitude_smc()  # the thesis's law on its nominal model
        self._smc_yaw_deg = 0.0
        self._smc_duty: list[float] | None = None
        self._power = PowerDistribution(PowerDistributionConfig(
            battery_compensated=self.config.battery_compensated))
        # the estimators start at the heading the drone was switched on with (the world's initial
        # yaw): as if it had been switched on facing +x and turned there by hand, its gyro followed.
        # The firmware's own boot heading is 0 (the preflight check's yaw row and the station's
        # Kalman set-up are what a real lab relies on); kalman.initialYaw keeps its default 0.
        yaw0 = float(world.initial_yaws_rad[index])
        self._complementary = ComplementaryEstimator(initial_yaw_rad=yaw0)
        self.kalman = KalmanEstimator(KalmanParams(initial_yaw_rad=yaw0))
        self._imu = ImuModel(self.config.imu_noise, self.rng)
        self.baro = Barometer(self.config.barometer, self.rng)
        self.battery = BatteryModel(self.config.battery)
        # firmware state visible through log variables and parameters
        self.estimator_type = self.config.estimator
        self.controller_type = CONTROLLER_PID
        self._acc_g: tuple[float, float, float] = (0.0, 0.0, 1.0)
        """The last accelerometer sample [g] (``acc.x/y/z``)."""
        self._gyro_dps: tuple[float, float, float] = (0.0, 0.0, 0.0)
        """The last gyro sample less the boot bias [deg/s] (``gyro.x/y/z``; 0 until calibrated)."""
        self.baro_asl = self.config.barometer.lab_altitude_asl_m
        self.baro_pressure = 1013.25
        self.baro_temp = 20.0
        self._motor_ratio = [0, 0, 0, 0]
        # the controller's output and its setpoint as plain values (see the control and target
        # properties): built every 2 ms, they are read far less often
        self._control: tuple[int, int, int, float] = (0, 0, 0, 0.0)
        self._target: tuple = (0.0, 0.0, 0.0, 0.0, (), False, False)
        self._motors_were_allowed = False
        self._motors_dirty = True
        self._filter_ms = -1
        self.ext_pose = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
        self.ext_pos_std = DEFAULT_EXT_POS_STD_M
        self.ext_quat_std = DEFAULT_EXT_QUAT_STD
        self.kalman_initial_yaw = 0.0
        """``kalman.initialYaw`` [rad]: the yaw the Kalman filter starts from at its next reset."""
        self.reset_estimation = 0
        """``kalman.resetEstimation``: set by a write, cleared by the estimator task when it resets
        (``estimator_kalman.c``: ``resetEstimation = false``, no VALUE_UPDATED sent)."""
        self._refusals = dict(self.config.param_refusals)
        self._delayed: list[tuple[int, bytes]] = []
        self.en_high_level = 0
        self.stab_mode = [1, 1, 0]
        self.yaw_mode = 2
        self.crash_detect_gs = 0.0
        self._last_rx_ms: int | None = None
        self._gyro_calibration: list[tuple[float, float, float]] = []
        self._gyro_bias = (0.0, 0.0, 0.0)
        self._last_duty: list[float] = []
        self._voltage_override: float | None = None
        self.gyro_bias_estimate_dps: np.ndarray | None = None
        self._console_sent = False
        self.log_toc = Toc(self._log_specs(), "log")
        self.param_toc = Toc(self._refused(self._param_specs()), "param")
        if self.log_toc.crc == self.param_toc.crc:
            raise RuntimeError("log and parameter TOC CRCs collide; cflib's cache would mix them")
        self.logs = LogBlocks(self.log_toc)
        self.world.set_battery_voltage(self.battery.voltage, index)

    # ------------------------------------------------------------------ time

    @property
    def control(self) -> ControlOutput:
        """The controller's last output (``control_t``; held between its 500 Hz updates)."""
        self._fresh()
        return ControlOutput(*self._control)

    @property
    def target(self) -> AttitudeSetpoint:
        """The setpoint the controller used last (``ctrltarget.*``)."""
        self._fresh()
        roll, pitch, yaw_rate, thrust, mode, roll_rate_mode, pitch_rate_mode = self._target
        return AttitudeSetpoint(roll_deg=roll, pitch_deg=pitch, yaw_rate_dps=yaw_rate, thrust=thrust,
                                mode=mode, roll_rate_mode=roll_rate_mode, pitch_rate_mode=pitch_rate_mode,
                                roll_rate_dps=roll, pitch_rate_dps=pitch)

    @property
    def uptime_ms(self) -> int:
        """Milliseconds since this firmware booted (the log timestamps)."""
        return self.world.step_count - self._boot_step

    # ------------------------------------------------------------------ state held by a fleet

    def _fresh(self) -> None:
        """Bring the values the loops publish (IMU sample, motors, control, target, estimate) up to
        date from the fleet firmware that runs this drone, if one does (reading only)."""
        fleet = self._fleet
        if fleet is not None and self._fleet_synced != fleet.version:
            fleet.pull(self.index)

    def _release(self) -> None:
        """Take this drone's whole state back from the fleet firmware, if one holds it, before its
        objects are used from outside the loops (they may be changed; the fleet re-reads them)."""
        if self._fleet is not None:
            self._fleet.release(self.index)

    def _touched(self) -> None:
        """Something outside the loops (a packet, a fault) may have changed this drone's
        configuration: the fleet firmware re-reads it before the next millisecond."""
        sink = self._touch_sink
        if sink is not None:
            sink.append(self.index)

    @property
    def acc_g(self) -> tuple[float, float, float]:
        """The last accelerometer sample [g] (``acc.x/y/z``)."""
        self._fresh()
        return self._acc_g

    @acc_g.setter
    def acc_g(self, value: tuple[float, float, float]) -> None:
        self._release()
        self._acc_g = value

    @property
    def gyro_dps(self) -> tuple[float, float, float]:
        """The last gyro sample less the boot bias [deg/s] (``gyro.x/y/z``; 0 until calibrated)."""
        self._fresh()
        return self._gyro_dps

    @gyro_dps.setter
    def gyro_dps(self, value: tuple[float, float, float]) -> None:
        self._release()
        self._gyro_dps = value

    @property
    def motor_ratio(self) -> list[int]:
        """The PWM ratios M1..M4 (``motor.m1..m4``)."""
        self._fresh()
        return self._motor_ratio

    @motor_ratio.setter
    def motor_ratio(self, value: list[int]) -> None:
        self._release()
        self._motor_ratio = value

    @property
    def complementary(self) -> ComplementaryEstimator:
        """The complementary estimator (taken back from a fleet firmware first: see _release)."""
        self._release()
        return self._complementary

    @property
    def controller(self) -> OnboardPidController:
        """The PID controller (taken back from a fleet firmware first)."""
        self._release()
        return self._controller

    @property
    def power(self) -> PowerDistribution:
        """The power distribution (taken back from a fleet firmware first)."""
        self._release()
        return self._power

    @property
    def imu(self) -> ImuModel:
        """The IMU model (taken back from a fleet firmware first)."""
        self._release()
        return self._imu

    def _acc(self, k: int) -> float:
        self._fresh()
        return self._acc_g[k]

    def _gyro(self, k: int) -> float:
        self._fresh()
        return self._gyro_dps[k]

    def _motor(self, k: int) -> int:
        self._fresh()
        return self._motor_ratio[k]

    def _ctl(self, k: int) -> float:
        self._fresh()
        return self._control[k]

    def _tgt(self, k: int) -> float:
        self._fresh()
        return self._target[k]

    # ------------------------------------------------------------------ TOCs

    def estimate(self):
        """The onboard estimator's state (``stateEstimate.*``)."""
        self._fresh()
        return (self.kalman if self.estimator_type == ESTIMATOR_KALMAN
                else self._complementary).state()

    def _log_specs(self) -> list[TocSpec]:
        f = LOG_FLOAT
        est = self.estimate
        specs = [
            TocSpec("stabilizer", "roll", f, lambda: est().roll_deg),
            TocSpec("stabilizer", "pitch", f, lambda: est().pitch_deg),
            TocSpec("stabilizer", "yaw", f, lambda: est().yaw_deg),
            TocSpec("stabilizer", "thrust", f, lambda: self._ctl(3)),
            TocSpec("acc", "x", f, lambda: self._acc(0)),
            TocSpec("acc", "y", f, lambda: self._acc(1)),
            TocSpec("acc", "z", f, lambda: self._acc(2)),
            TocSpec("gyro", "x", f, lambda: self._gyro(0)),
            TocSpec("gyro", "y", f, lambda: self._gyro(1)),
            TocSpec("gyro", "z", f, lambda: self._gyro(2)),
            TocSpec("pm", "vbat", f, lambda: self.battery_voltage),
            TocSpec("pm", "vbatMV", LOG_UINT16, lambda: self.battery_voltage * 1000.0),
            TocSpec("pm", "batteryLevel", LOG_UINT8, lambda: 100.0 * self.battery.soc),
            TocSpec("pm", "state", LOG_INT8, self._pm_state),
            TocSpec("baro", "asl", f, lambda: self.baro_asl),
            TocSpec("baro", "pressure", f, lambda: self.baro_pressure),
            TocSpec("baro", "temp", f, lambda: self.baro_temp),
        ]
        for axis, k in (("x", 0), ("y", 1), ("z", 2)):
            specs.append(TocSpec("stateEstimate", axis, f, lambda k=k: est().position[k]))
        for axis, k in (("vx", 0), ("vy", 1), ("vz", 2)):
            specs.append(TocSpec("stateEstimate", axis, f, lambda k=k: est().velocity[k]))
        specs += [
            TocSpec("stateEstimate", "roll", f, lambda: est().roll_deg),
            TocSpec("stateEstimate", "pitch", f, lambda: est().pitch_deg),
            TocSpec("stateEstimate", "yaw", f, lambda: est().yaw_deg),
        ]
        for name, k in (("qw", 0), ("qx", 1), ("qy", 2), ("qz", 3)):
            specs.append(TocSpec("stateEstimate", name, f, lambda k=k: est().quaternion[k]))
        for m in range(4):
            specs.append(TocSpec("motor", f"m{m + 1}", LOG_UINT16, lambda m=m: self._motor(m)))
        specs += [
            TocSpec("supervisor", "info", LOG_UINT16,
                    lambda: self.supervisor.info_bits(hl_active=False)),
            TocSpec("ctrltarget", "roll", f, lambda: self._tgt(0)),
            TocSpec("ctrltarget", "pitch", f, lambda: self._tgt(1)),
            TocSpec("ctrltarget", "yaw", f, lambda: self._tgt(2)),
            TocSpec("ctrltarget", "thrust", f, lambda: self._tgt(3)),
        ]
        for name, k in (("x", 0), ("y", 1), ("z", 2), ("qx", 3), ("qy", 4), ("qz", 5), ("qw", 6)):
            specs.append(TocSpec("locSrv", name, f, lambda k=k: self.ext_pose[k]))
        return specs

    def _pm_state(self) -> float:
        # pm.state: 0 battery, 1 charging, 2 charged, 3 low power, 4 shutdown (pm_stm32f4.c)
        v = self.battery.voltage
        return 3.0 if v < 3.2 else 0.0

    def _param_specs(self) -> list[TocSpec]:
        u8c = PARAM_UINT8 | PARAM_CORE
        fc = PARAM_FLOAT | PARAM_CORE

        def setter(attr: str, cast: Callable[[float], object] = int) -> Callable[[float], None]:
            def set_value(v: float) -> None:
                setattr(self, attr, cast(v))
            return set_value

        def stab_mode(k: int) -> Callable[[float], None]:
            def set_value(v: float) -> None:
                self.stab_mode[k] = int(v)
            return set_value

        return [
            TocSpec("stabilizer", "estimator", u8c, lambda: self.estimator_type, self._set_estimator),
            TocSpec("stabilizer", "controller", u8c, lambda: self.controller_type,
                    self._set_controller),
            TocSpec("stabilizer", "stop", u8c, lambda: 1 if self.supervisor.locked else 0,
                    self._set_stop),
            TocSpec("commander", "enHighLevel", u8c, lambda: self.en_high_level,
                    setter("en_high_level")),
            TocSpec("kalman", "resetEstimation", u8c, lambda: self.reset_estimation, self._reset_kalman),
            TocSpec("kalman", "initialYaw", fc, lambda: self.kalman_initial_yaw,
                    setter("kalman_initial_yaw", float)),
            TocSpec("locSrv", "extPosStdDev", fc, lambda: self.ext_pos_std,
                    setter("ext_pos_std", float)),
            TocSpec("locSrv", "extQuatStdDev", fc, lambda: self.ext_quat_std,
                    setter("ext_quat_std", float)),
            TocSpec("flightmode", "stabModeRoll", u8c, lambda: self.stab_mode[0], stab_mode(0)),
            TocSpec("flightmode", "stabModePitch", u8c, lambda: self.stab_mode[1], stab_mode(1)),
            TocSpec("flightmode", "stabModeYaw", u8c, lambda: self.stab_mode[2], stab_mode(2)),
            TocSpec("flightmode", "yawMode", PARAM_UINT8, lambda: self.yaw_mode, setter("yaw_mode")),
            TocSpec("supervisor", "tmblChckEn", PARAM_UINT8,
                    lambda: 1 if self.supervisor.tumble_check else 0, self._set_tumble_check),
            TocSpec("supervisor", "crashDetectGs", PARAM_FLOAT, lambda: self.crash_detect_gs,
                    setter("crash_detect_gs", float)),
            TocSpec("cpu", "flash", PARAM_UINT16 | PARAM_RONLY | PARAM_CORE, lambda: 1024),
            TocSpec("firmware", "revision0", PARAM_UINT32 | PARAM_RONLY | PARAM_CORE,
                    lambda: FIRMWARE_REVISION[0]),
            TocSpec("firmware", "revision1", PARAM_UINT16 | PARAM_RONLY | PARAM_CORE,
                    lambda: FIRMWARE_REVISION[1]),
            TocSpec("firmware", "modified", PARAM_UINT8 | PARAM_RONLY | PARAM_CORE, lambda: 0),
            TocSpec("sim", "batComp", PARAM_UINT8 | PARAM_RONLY,
                    lambda: 1 if self.config.battery_compensated else 0),
        ]

    def _refused(self, specs: list[TocSpec]) -> list[TocSpec]:
        """The parameter TOC as this firmware declares it: ``missing`` ones left out, ``read_only``
        ones flagged RONLY (``SimFirmwareConfig.param_refusals``)."""
        names = {f"{sp.group}.{sp.name}" for sp in specs}
        unknown = sorted(set(self._refusals) - names)
        if unknown:
            raise ParameterError(f"param_refusals name parameters the simulated firmware does not have: "
                                 f"{', '.join(unknown)}")
        out = []
        for sp in specs:
            how = self._refusals.get(f"{sp.group}.{sp.name}")
            if how == "missing":
                continue
            if how == "read_only":
                sp = TocSpec(sp.group, sp.name, sp.type_byte | PARAM_RONLY, sp.getter, None)
            out.append(sp)
        return out

    def _set_estimator(self, v: float) -> None:
        value = int(v)
        if value == 0:
            value = ESTIMATOR_COMPLEMENTARY  # "auto" resolves to the complementary filter
        if value not in (ESTIMATOR_COMPLEMENTARY, ESTIMATOR_KALMAN):
            self.console(f"SIM: estimator {value} not simulated, keeping {self.estimator_type}")
            return
        if value == ESTIMATOR_KALMAN and self.estimator_type != ESTIMATOR_KALMAN:
            self.kalman.reset()
        self.estimator_type = value

    def _set_controller(self, v: float) -> None:
        self._motors_dirty = True
        value = int(v)
        if value == CONTROLLER_SMC:
            if self.controller_type != CONTROLLER_SMC:
                self.smc.reset()
            self.controller_type = CONTROLLER_SMC
            return
        if value not in (0, CONTROLLER_PID):
            self.console(f"SIM: controller {value} not simulated, keeping PID")
        self.controller_type = CONTROLLER_PID

    def _set_stop(self, v: float) -> None:
        if int(v) != 0:
            self.supervisor.emergency_stop("stabilizer.stop parameter")

    def _reset_kalman(self, v: float) -> None:
        # stored as written (the echo says what was written); the estimator task resets the filter
        # and clears it on its next run, silently (tick)
        self.reset_estimation = 1 if int(v) != 0 else 0

    def _set_tumble_check(self, v: float) -> None:
        self.supervisor.tumble_check = int(v) != 0

    # ------------------------------------------------------------------ console

    def console(self, text: str) -> None:
        """Queue console text (port 0), split in packets of at most 30 bytes on character
        boundaries (cflib decodes each packet separately)."""
        chunk = ""
        for ch in text + "\n":
            if len((chunk + ch).encode("utf-8")) > MAX_PAYLOAD:
                self._outbox.append(encode(Port.CONSOLE, 0, chunk.encode("utf-8")))
                chunk = ""
            chunk += ch
        if chunk:
            self._outbox.append(encode(Port.CONSOLE, 0, chunk.encode("utf-8")))

    # ------------------------------------------------------------------ CRTP in

    def handle(self, datagram: bytes) -> list[bytes]:
        """Process one datagram; return the datagrams to send back now (possibly none)."""
        self.stats.packets_in += 1
        now = self.uptime_ms
        self._last_rx_ms = now
        self._touched()
        try:
            pk = decode(datagram)
        except CrtpError:
            self.stats.malformed += 1
            return self._flush()
        if datagram == b"\xff":  # cflib's scan probe: answer with any packet
            self._outbox.append(b"\xf3")
            return self._flush()
        handler = {
            Port.LINK: self._link, Port.PLATFORM: self._platform, Port.LOG: self._log,
            Port.PARAM: self._param, Port.MEM: self._mem, Port.SETPOINT_RPYT: self._rpyt,
            Port.SETPOINT_GENERIC: self._generic, Port.SUPERVISOR: self._supervisor_port,
            Port.LOCALIZATION: self._localization,
        }.get(pk.port)
        if handler is None:
            self.stats.unknown_port += 1
        else:
            handler(pk.channel, pk.data, now)
        return self._flush()

    def _flush(self) -> list[bytes]:
        out, self._outbox = self._outbox, []
        self.stats.packets_out += len(out)
        return out

    def _reply(self, port: int, channel: int, data: bytes) -> None:
        self._outbox.append(encode(port, channel, data))

    def _reply_later(self, port: int, channel: int, data: bytes) -> None:
        """A reply to one of the connect sequence's one-by-one requests, after
        ``toc_request_delay_ms`` (released by :meth:`tick`, in order)."""
        delay = self.config.toc_request_delay_ms
        if delay <= 0:
            self._reply(port, channel, data)
        else:
            self._delayed.append((self.uptime_ms + delay, encode(port, channel, data)))

    def _link(self, ch: int, data: bytes, now: int) -> None:
        if ch == LINK_ECHO:
            if self.config.answer_pings:
                self._reply(Port.LINK, LINK_ECHO, data)
        elif ch == LINK_SOURCE and data[:1] == b"\x00":
            self._reply(Port.LINK, LINK_SOURCE, b"Bitcraze Crazyflie".ljust(30, b"\0"))
            if not self._console_sent:
                self._console_sent = True
                self.console(f"SIM: {DEVICE_TYPE}, firmware {FIRMWARE_VERSION}, CRTP "
                             f"{CRTP_PROTOCOL_VERSION}")

    def _platform(self, ch: int, data: bytes, now: int) -> None:
        if ch == PLATFORM_VERSION and data:
            if data[0] == VERSION_GET_PROTOCOL:
                self._reply(Port.PLATFORM, ch, struct.pack("<Bi", 0, CRTP_PROTOCOL_VERSION))
            elif data[0] == VERSION_GET_FIRMWARE:
                self._reply(Port.PLATFORM, ch, bytes((1,)) + FIRMWARE_VERSION.encode()[:29])
            elif data[0] == VERSION_GET_DEVICE_TYPE:
                self._reply(Port.PLATFORM, ch, bytes((2,)) + DEVICE_TYPE.encode()[:29])
        elif ch == PLATFORM_COMMAND and data[:1] == b"\x01":
            # Legacy arming request: a CF2 is auto-armed.
            self._reply(Port.PLATFORM, ch, bytes((1, 1, 1 if self.supervisor.is_armed else 0)))

    def _log(self, ch: int, data: bytes, now: int) -> None:
        if ch == LOG_TOC:
            self._toc(Port.LOG, self.log_toc, data, log=True)
        elif ch == LOG_CONTROL:
            reply = self.logs.control(data, now)
            if reply is not None:
                self._reply(Port.LOG, LOG_CONTROL, reply)

    def _toc(self, port: int, toc: Toc, data: bytes, log: bool) -> None:
        if not data:
            self.stats.malformed += 1
            return
        if data[0] == TOC_GET_INFO_V2:
            tail = struct.pack("<BB", 16, 128) if log else b""
            self._reply(port, 0, struct.pack("<BHI", TOC_GET_INFO_V2, len(toc), toc.crc) + tail)
        elif data[0] == TOC_GET_ITEM_V2 and len(data) >= 3:
            self.stats.toc_item_requests += 1
            ident = struct.unpack_from("<H", data, 1)[0]
            item = toc.item_payload(ident)
            if item is not None:
                self._reply_later(port, 0, item)
            # Unknown ids get no reply, as the firmware (cflib ignores other ids anyway).
        else:
            self.stats.malformed += 1

    def _param(self, ch: int, data: bytes, now: int) -> None:
        toc = self.param_toc
        if ch == PARAM_TOC:
            self._toc(Port.PARAM, toc, data, log=False)
            return
        if ch in (PARAM_READ, PARAM_WRITE) and len(data) < 2:
            self.stats.malformed += 1
            return
        if ch == PARAM_READ:
            ident = struct.unpack_from("<H", data)[0]
            e = toc.get(ident)
            if e is None:
                self._reply(Port.PARAM, PARAM_READ, struct.pack("<HB", ident, 2))  # ENOENT
            else:
                self._reply_later(Port.PARAM, PARAM_READ, struct.pack("<HB", ident, 0) + toc.pack_param(e))
        elif ch == PARAM_WRITE:
            ident = struct.unpack_from("<H", data)[0]
            e = toc.get(ident)
            if e is None:
                self._reply(Port.PARAM, PARAM_WRITE, struct.pack("<HB", ident, 2))
                return
            if e.read_only:
                return  # the firmware does not answer a write to a read-only parameter
            value = toc.unpack_param(e, data[2:])
            if value is None:
                self.stats.malformed += 1
                return
            how = self._refusals.get(e.complete_name)
            if how == "silent":
                return
            assert e.setter is not None
            if how != "other":
                e.setter(value)
            self._reply(Port.PARAM, PARAM_WRITE, struct.pack("<H", ident) + toc.pack_param(e))
        elif ch == PARAM_MISC and data[:1] == b"\x00":
            self._param_set_by_name(data)

    def _param_set_by_name(self, data: bytes) -> None:
        parts = data[1:].split(b"\0", 2)
        if len(parts) < 3:
            self.stats.malformed += 1
            return
        group, name, rest = parts[0], parts[1], parts[2]
        e = self.param_toc.by_name(f"{group.decode(errors='replace')}.{name.decode(errors='replace')}")
        errno = 2  # ENOENT
        if e is not None and rest:
            if e.read_only:
                errno = 30  # EACCES
            else:
                value = self.param_toc.unpack_param(e, rest[1:])
                if value is None:
                    errno = 22  # EINVAL
                else:
                    assert e.setter is not None
                    e.setter(value)
                    errno = 0
        self._reply(Port.PARAM, PARAM_MISC, bytes((0,)) + group + b"\0" + name + b"\0" + bytes((errno,)))

    def _mem(self, ch: int, data: bytes, now: int) -> None:
        if ch == 0 and data[:1] == b"\x01":
            self._reply(Port.MEM, 0, bytes((1, 0)))  # no memories

    def _rpyt(self, ch: int, data: bytes, now: int) -> None:
        self.commander.rpyt(data, now)

    def _generic(self, ch: int, data: bytes, now: int) -> None:
        if ch == 0:
            self.commander.generic(data, now)
        elif ch == 1:
            self.commander.meta(data, now)

    def _supervisor_port(self, ch: int, data: bytes, now: int) -> None:
        if not data:
            self.stats.malformed += 1
            return
        cmd = data[0]
        if ch == SUPERVISOR_INFO:
            bits = self.supervisor.info_bits()
            if cmd == 0x0C:
                self._reply(Port.SUPERVISOR, ch, struct.pack("<BH", 0x8C, bits))
            elif 0x01 <= cmd <= 0x0B:
                self._reply(Port.SUPERVISOR, ch, bytes((cmd | 0x80, (bits >> (cmd - 1)) & 1)))
        elif ch == SUPERVISOR_COMMAND:
            if cmd == 0x01:
                self._reply(Port.SUPERVISOR, ch, bytes((0x81, 1, 1 if self.supervisor.is_armed else 0)))
            elif cmd == 0x02:
                ok = self.supervisor.recover(now)
                self._reply(Port.SUPERVISOR, ch, bytes((0x82, 1 if ok else 0,
                                                        0 if self.supervisor.crashed else 1)))
            elif cmd == 0x03:
                self.supervisor.emergency_stop("supervisor command")
            elif cmd == 0x04:
                self.supervisor.estop_keepalive(now)

    def _localization(self, ch: int, data: bytes, now: int) -> None:
        if ch == LOCALIZATION_EXTPOS:
            if len(data) != 12:
                self.stats.malformed += 1
                return
            pos = struct.unpack("<fff", data)
            if not all(math.isfinite(v) for v in pos):
                self.stats.malformed += 1
                return
            self.ext_pose[0:3] = pos
            if self.estimator_type == ESTIMATOR_KALMAN:
                self.kalman.update_position(pos, self.ext_pos_std)
                self.stats.extpos_accepted += 1
            else:
                self.stats.extpos_dropped += 1
        elif ch == LOCALIZATION_GENERIC and data:
            if data[0] == EXT_POSE:
                if len(data) != 29:
                    self.stats.malformed += 1
                    return
                values = struct.unpack("<7f", data[1:])
                if not all(math.isfinite(v) for v in values) or not any(values[3:]):
                    self.stats.malformed += 1
                    return
                self.ext_pose[:] = values
                if self.estimator_type == ESTIMATOR_KALMAN:
                    self.kalman.update_pose(values[0:3], values[3:7], self.ext_pos_std,
                                            self.ext_quat_std)
                    self.stats.extpos_accepted += 1
                else:
                    self.stats.extpos_dropped += 1
            elif data[0] == LEGACY_ESTOP:
                self.supervisor.emergency_stop("legacy localization e-stop")
            elif data[0] == LEGACY_ESTOP_WATCHDOG:
                self.supervisor.estop_keepalive(now)

    # ------------------------------------------------------------------ onboard loops

    def tick(self) -> list[bytes]:
        """Run the firmware for the current 1 ms (call before each physics step); returns the
        datagrams it sends (log data, console).

        Every loop runs at the firmware's rate, and the sensors are sampled at the rate they are
        read: every loop that reads the IMU (the 500 Hz controller, the 250 Hz complementary
        filter, the Kalman filter's accumulation, the 25 Hz supervisor, the log blocks) runs on
        even milliseconds, so the IMU is sampled every 2 ms (each sample with the one-sample noise
        of the chip and the bias walk over 2 ms; the boot calibration keeps its 512 samples at
        1 kHz). The power distribution runs when its input changes, on the controller's 500 Hz
        ticks, with the battery filter advanced over both milliseconds in closed form; on odd
        milliseconds the motors are re-derived only if something changed them in between (the
        supervisor stopped or allowed them, a stuck motor, a controller switch)."""
        if self._fleet is not None:
            self._fleet.release(self.index)  # ticked on its own: these objects hold its state again
        now = self.world.step_count - self._boot_step
        calibrated = self.gyro_bias_estimate_dps is not None
        odd = now & 1
        if not odd or not calibrated:     # the boot calibration samples every millisecond
            self._sensor_step(now, calibrated)
        if not odd:
            self._control_step()
            self._motor_step(now)
        elif self._motors_dirty or self.supervisor.motors_allowed is not self._motors_were_allowed:
            self._motor_step(now)
        if self.logs.blocks or self._delayed or self._outbox:
            return self._io(now)
        return []

    def _io(self, now: int) -> list[bytes]:
        """The tick's output: due log blocks (link inactivity resets them, as the firmware does
        after 1 s of silence) and the delayed replies whose time has come."""
        logs = self.logs
        if logs.blocks:
            if self._last_rx_ms is not None and now - self._last_rx_ms >= LINK_INACTIVITY_MS:
                logs.reset()
                self.stats.log_resets_on_inactivity += 1
            for payload in logs.due(now):
                self._outbox.append(encode(Port.LOG, LOG_DATA, payload))
        while self._delayed and self._delayed[0][0] <= now:
            self._outbox.append(self._delayed.pop(0)[1])
        if not self._outbox:
            return []
        return self._flush()

    def _sensor_step(self, now: int, calibrated: bool) -> None:
        """The IMU sample and everything that runs on it (estimators, battery, supervisor)."""
        world = self.world
        body_rate, specific_force, height, rotor_speed = world.fleet.sensor_truth(self.index)
        ax, ay, az, gx, gy, gz = self._imu.sample_floats(
            specific_force[0], specific_force[1], specific_force[2],
            body_rate[0], body_rate[1], body_rate[2], 2 * STEP_S if calibrated else STEP_S)
        self._acc_g = (ax, ay, az)
        if not calibrated:
            self._calibrate_gyro((gx, gy, gz))
            self._gyro_dps = (0.0, 0.0, 0.0)
        else:
            bx, by, bz = self._gyro_bias
            self._gyro_dps = (gx - bx, gy - by, gz - bz)
        if now % 20 == 0:
            reading = self.baro.sample(height, 0.02)
            self.baro_asl, self.baro_pressure, self.baro_temp = (
                reading.asl_m, reading.pressure_mbar, reading.temperature_c)
            self._complementary.update_baro(self.baro_asl, 0.02)
        # Estimators (the stabilizer waits for the gyro calibration)
        if calibrated and now % 4 == 0:
            g, a = self._gyro_dps, self._acc_g
            self._complementary.update_imu_floats(g[0], g[1], g[2], a[0], a[1], a[2], 0.004)
        if self.reset_estimation and self.estimator_type == ESTIMATOR_KALMAN:
            # the estimator task's reset (estimator_kalman.c: estimatorKalmanInit, then
            # resetEstimation = false without VALUE_UPDATED), from kalman.initialYaw
            # (kalman_core.c kalmanCoreInit: the initial quaternion from initialYaw)
            self.kalman.reset(yaw_rad=self.kalman_initial_yaw)
            self.reset_estimation = 0
        if calibrated and self.estimator_type == ESTIMATOR_KALMAN:
            # one sample per 2 ms: the filter averages what it gets over its 10 ms prediction
            self.kalman.update_imu(self._gyro_dps, self._acc_g, 2 * STEP_S, flying=self.supervisor.is_flying)
        # 100 Hz: idle high-level planner and battery.
        if now % 10 == 0:
            if self.supervisor.can_fly:
                self.commander.high_level_idle(now)
            w1, w2, w3, w4 = rotor_speed
            grams = self.params_physical.k_l * (w1 * w1 + w2 * w2 + w3 * w3 + w4 * w4) * 1000.0 / GRAVITY
            v = self.battery.step(motor_current_estimate(grams), 0.01)
            if self._voltage_override is None:
                world.set_battery_voltage(v, self.index)
        # 25 Hz: supervisor.
        if calibrated and now % 40 == 0:
            self.supervisor.update(now, self.commander.age_ms(now), any(r > 0 for r in self._motor_ratio),
                                   self._acc_g)

    def _control_step(self) -> None:
        sp = self.supervisor.filter_setpoint(self.commander.active)
        roll_rate_mode = self.stab_mode[0] == 0
        pitch_rate_mode = self.stab_mode[1] == 0
        self._target = (sp.roll_deg, sp.pitch_deg, sp.yaw_rate_dps, sp.thrust, sp.mode, roll_rate_mode,
                        pitch_rate_mode)
        if self.controller_type == CONTROLLER_SMC:
            self._smc_step(sp, self.estimate())
            return
        self._smc_duty = None
        estimator = self.kalman if self.estimator_type == ESTIMATOR_KALMAN else self._complementary
        roll, pitch, yaw = estimator.attitude_deg()
        g = self._gyro_dps
        # in rate mode the setpoint's roll/pitch fields are the rates (AttitudeSetpoint's
        # roll_rate_dps/pitch_rate_dps, as the target property shows)
        self._control = self._controller.update_floats(
            (sp.mode, roll_rate_mode, pitch_rate_mode), sp.roll_deg, sp.pitch_deg, sp.yaw_rate_dps,
            sp.thrust, roll_rate_mode, pitch_rate_mode, sp.roll_deg, sp.pitch_deg, roll, pitch, yaw,
            g[0], g[1], g[2])

    def _smc_step(self, sp, est) -> None:
        """The thesis's attitude SMC in place of the PID: desired attitude from the RPYT setpoint
        (roll, legacy pitch, integrated yaw rate), thrust from the command read as the compensated
        firmware's linear map, motor duties straight from the controller's allocation."""
        if sp.thrust <= 0.0 or not self.supervisor.motors_allowed:
            self._smc_yaw_deg = est.yaw_deg
            self.smc.reset()
            self._smc_duty = [0.0, 0.0, 0.0, 0.0]
            self._control = (0, 0, 0, 0.0)
            return
        self._smc_yaw_deg = (self._smc_yaw_deg + sp.yaw_rate_dps * 0.002 + 180.0) % 360.0 - 180.0
        q_d = quat.from_euler_zyx(math.radians(sp.roll_deg), -math.radians(sp.pitch_deg),
                                  math.radians(self._smc_yaw_deg))
        # the RPYT thrust read as a total thrust, as the battery-compensated firmware reads it
        # (THRUST_MAX per motor at a full command, platform_defaults_cf2.h)
        thrust_n = sp.thrust / FIRMWARE_COMMAND_FULL_SCALE * MOTOR_COUNT * FIRMWARE_THRUST_MAX_PER_MOTOR_N
        out = self.smc.update(self.uptime_ms / 1000.0, tuple(est.quaternion),
                              tuple(math.radians(float(g)) for g in self._gyro_dps), tuple(q_d), thrust_n,
                              battery_voltage=self.battery_voltage)
        self._smc_duty = [float(d) for d in out.duty]
        self._control = (0, 0, 0, float(sp.thrust))

    def _motor_step(self, now: int) -> None:
        """Power distribution of the held control output -> PWM ratios -> motor duty, with the
        battery filter advanced over the milliseconds since the last call (stabilizer.c runs it
        every 1 kHz tick; its input changes at 500 Hz)."""
        allowed = self.supervisor.motors_allowed
        self._motors_were_allowed = allowed
        self._motors_dirty = False
        steps = now - self._filter_ms
        self._filter_ms = now
        if self.controller_type == CONTROLLER_SMC and self._smc_duty is not None:
            duty = list(self._smc_duty) if allowed else [0.0, 0.0, 0.0, 0.0]
            self._motor_ratio = [round(d * PWM_MAX) for d in duty]
        else:
            if allowed:
                r1, r2, r3, r4 = self._power.update_floats(*self._control, self.battery_voltage,
                                                           max(steps, 1))
            else:
                # the firmware skips controlMotors: motors stopped, the voltage filter not updated
                r1, r2, r3, r4 = self._power.update(self._ZERO_CONTROL, self.battery_voltage,
                                                   motors_allowed=False)
            self._motor_ratio = [r1, r2, r3, r4]
            duty = [r1 / PWM_MAX, r2 / PWM_MAX, r3 / PWM_MAX, r4 / PWM_MAX]
        if self.faults.stuck_motor is not None:
            duty[self.faults.stuck_motor] = self.faults.stuck_duty
        if duty != self._last_duty:  # re-deriving the motor inputs is not free; skip repeats
            self._last_duty = duty
            self.world.set_drone_motor_duty_trusted(self.index, duty)

    _ZERO_CONTROL = ControlOutput(0, 0, 0, 0.0)

    def _calibrate_gyro(self, raw_gyro: tuple[float, float, float]) -> None:
        # 512 still samples (variance below the firmware's threshold); restart if it moves.
        self._gyro_calibration.append(raw_gyro)
        if len(self._gyro_calibration) < 512:
            return
        samples = np.array(self._gyro_calibration)
        if np.all(samples.var(axis=0) < 100.0):
            self.gyro_bias_estimate_dps = samples.mean(axis=0)
            self._gyro_bias = tuple(float(b) for b in self.gyro_bias_estimate_dps)
            self.console(f"SIM: gyro bias calibrated ({', '.join(f'{b:+.2f}' for b in samples.mean(0))}"
                         " deg/s)")
        self._gyro_calibration.clear()

    # ------------------------------------------------------------------ fault injection

    def set_battery_charge(self, soc: float) -> None:
        """Fault: set the battery's state of charge (0..1), e.g. 0.05 for a nearly empty one."""
        self.battery.set_state_of_charge(soc)
        self._touched()

    def set_battery_voltage_override(self, voltage: float | None) -> None:
        """Fault/test: hold the battery at ``voltage`` [V] (motors and pm.vbat), below the LiPo
        curve if wanted (the thesis's 2.5 V battery); None returns to the battery model."""
        if voltage is not None and not (math.isfinite(voltage) and 0.0 < voltage <= 5.0):
            raise ParameterError(f"battery voltage override must be within (0, 5] V, got {voltage!r}")
        self._voltage_override = voltage
        self._touched()
        if voltage is not None:
            self.world.set_battery_voltage(voltage, self.index)

    @property
    def battery_voltage_override(self) -> float | None:
        """The voltage [V] :meth:`set_battery_voltage_override` holds the battery at (None: the
        battery model's)."""
        return self._voltage_override

    @property
    def battery_voltage(self) -> float:
        """What pm.vbat reports [V]."""
        return self.battery.voltage if self._voltage_override is None else self._voltage_override

    def set_stuck_motor(self, motor: int | None, duty: float = 0.0) -> None:
        """Fault: freeze motor 0..3 (M1..M4) at ``duty``; None clears it."""
        if motor is not None and motor not in (0, 1, 2, 3):
            raise ParameterError(f"stuck motor must be 0..3 (M1..M4) or None, got {motor!r}")
        if not 0.0 <= duty <= 1.0:
            raise ParameterError(f"stuck motor duty must be within [0, 1], got {duty!r}")
        self.faults = FirmwareFaults(stuck_motor=motor, stuck_duty=duty)
        self._motors_dirty = True
        self._touched()

    # ------------------------------------------------------------------ truth, for tests

    def true_attitude_deg(self) -> tuple[float, float, float]:
        """Ground-truth roll, LEGACY pitch (nose up positive) and yaw [deg] from the physics."""
        roll, pitch, yaw = quat.to_euler_zyx(self.world.fleet.state(self.index).quaternion)
        return math.degrees(roll), -math.degrees(pitch), math.degrees(yaw)
