"""Onboard flight control of the simulated Crazyflie 2.x on the legacy roll/pitch/yaw-rate/thrust path.

This mirrors what the real firmware does between a decoded RPYT setpoint and the motor PWM ratios
(reference ``crtp-firmware.md`` §8.2-§8.3; firmware ``bitcraze/crazyflie-firmware`` at 2a18fc2):

* :class:`OnboardPidController`: one 500 Hz tick of ``controllerPid()`` (``controller_pid.c``)
  with the attitude and rate PIDs of ``attitude_pid_controller.c`` built on ``utils/src/pid.c``,
  and the default gains of ``platform/interface/platform_defaults_cf2.h``.
* :class:`PowerDistribution`: the legacy mixer and cap of ``power_distribution_quadrotor.c``, the
  battery-voltage filter of ``stabilizer.c`` (``batteryCompensation``) and the thrust-to-PWM
  inversion of ``drivers/src/motors.c`` (``motorsCompensateBatteryVoltage``).

Units are the firmware's, because this module lives in ``drivers/crazyradio`` where firmware units
belong: degrees, deg/s, thrust commands 0..65535 and int16 controller outputs. Attitude is in the
firmware's *legacy* convention (pitch positive = nose UP, i.e. minus the right-handed pitch; §8.1).

Pure: no I/O, no threads, no clock; every input is an argument and the state is held explicitly in
the objects. Arithmetic is double precision where the firmware uses float32, so results can differ
in the last float32 digit; every float-to-integer conversion (int16 saturation, ``(int16_t)``
casts, int32 motor values, uint16 PWM) is reproduced with C's truncation toward zero.

Known mismatch (measured in tests/drivers/crazyradio/sim/test_sim_onboard_control.py): with these default
gains the
project's nominal Crazyflie 2.0 model (groundstation.control.vehicle.params, Table 2.1 motor constants as
printed) is
unstable; roll, pitch and yaw oscillate at about 4 Hz and diverge within about a second. The cause
is Table 2.1's armature pole (L_m/R_m = 52 ms), which costs the rate loop its phase margin
(control/attitude/rate_loop_margins.py). The simulated vehicle
(groundstation.control.vehicle.params.CRAZYFLIE_2_0_SIMULATED:
70 ms rotors both ways, 1 ms electrical pole, Förster's inertia) gives the stock rate loop a 6.4 Hz
crossover with 34° of phase margin (yaw: 5.3 Hz, 19°; its yaw torque per thrust is still 6.5 times
the firmware's THRUST2TORQUE), and the same code settles a 10 deg step within 1 deg in 0.29 s.
The gains are the firmware's on purpose: this module mirrors the firmware.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields

from groundstation.control.attitude.attitude_smc import AttitudeSmc, AttitudeSmcGains
from groundstation.control.vehicle.params import CRAZYFLIE_2_0

#: Largest magnitude of a controller output. The firmware saturates to ±INT16_MAX, not INT16_MIN,
#: so that the output can be negated safely (``saturateSignedInt16``, attitude_pid_controller.c).
INT16_LIMIT = 32767
#: Full scale of a motor PWM ratio (``UINT16_MAX``).
PWM_MAX = 65535
#: Largest thrust command a setpoint can carry: the commanders clamp to 60000, the position
#: controller to UINT16_MAX; anything above is not a firmware setpoint.
THRUST_COMMAND_MAX = 65535.0


def _finite(name: str, value: float) -> float:
    """``value`` as a float, or ValueError naming it if it is not a finite real number."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return float(value)


def _wrap180(angle_deg: float) -> float:
    """Angle brought into [-180, 180] deg by whole turns (``capAngle``, controller_pid.c)."""
    while angle_deg > 180.0:
        angle_deg -= 360.0
    while angle_deg < -180.0:
        angle_deg += 360.0
    return angle_deg


def _half_turn_once(angle_deg: float) -> float:
    """One ±360 deg correction outside ±180 deg, exactly as pid.c wraps the yaw error and delta."""
    if angle_deg > 180.0:
        return angle_deg - 360.0
    if angle_deg < -180.0:
        return angle_deg + 360.0
    return angle_deg


def saturate_int16(value: float) -> int:
    """Controller output to int16: clamp to ±32767, else truncate toward zero as a C cast does
    (``saturateSignedInt16``, attitude_pid_controller.c)."""
    if value > INT16_LIMIT:
        return INT16_LIMIT
    if value < -INT16_LIMIT:
        return -INT16_LIMIT
    return int(value)


# --- gains ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PidGains:
    """Gains of one PID axis with the semantics of the firmware's ``pid.c``.

    ``out = kp·e + kd·(−Δmeasured/dt) + ki·clamp(∫e dt, ±i_limit) + kff·desired``: the derivative
    acts on the measurement (no derivative kick), the limit bounds the integral of the error (not
    ``ki`` times it) and ``i_limit == 0`` means no limit. There is no output limit
    (``DEFAULT_PID_OUTPUT_LIMIT 0``, pid.h) and no D filter (``ATTITUDE_LPF_ENABLE`` and
    ``ATTITUDE_RATE_LPF_ENABLE`` false, platform_defaults.h).
    """

    kp: float
    """Proportional gain [output per unit of error]."""
    ki: float
    """Integral gain [output per unit of error·s]."""
    kd: float
    """Derivative gain [output per unit of error/s]."""
    i_limit: float
    """Bound on the error integral [unit of error·s]; 0 = unbounded."""
    kff: float = 0.0
    """Feed-forward gain on the desired value [output per unit]."""

    def __post_init__(self) -> None:
        for f in fields(self):
            _finite(f"PidGains.{f.name}", getattr(self, f.name))
        if self.i_limit < 0.0:
            raise ValueError(f"PidGains.i_limit must be >= 0 (0 = no limit), got {self.i_limit!r}")


@dataclass(frozen=True)
class OnboardPidGains:
    """The six PIDs of the attitude cascade; defaults are the firmware's (platform_defaults_cf2.h).

    Attitude PIDs map an angle error [deg] to a rate setpoint [deg/s]; rate PIDs map a rate error
    [deg/s] to an int16 actuator command (half of it reaches each motor through the mixer).
    """

    roll_attitude: PidGains = field(default_factory=lambda: PidGains(6.0, 3.0, 0.0, 20.0))
    """``PID_ROLL_KP/KI/KD``, ``PID_ROLL_INTEGRATION_LIMIT``."""
    pitch_attitude: PidGains = field(default_factory=lambda: PidGains(6.0, 3.0, 0.0, 20.0))
    """``PID_PITCH_*``."""
    yaw_attitude: PidGains = field(default_factory=lambda: PidGains(6.0, 1.0, 0.35, 360.0))
    """``PID_YAW_*``; its error is wrapped to ±180 deg."""
    roll_rate: PidGains = field(default_factory=lambda: PidGains(250.0, 500.0, 2.5, 33.3))
    """``PID_ROLL_RATE_*``."""
    pitch_rate: PidGains = field(default_factory=lambda: PidGains(250.0, 500.0, 2.5, 33.3))
    """``PID_PITCH_RATE_*``."""
    yaw_rate: PidGains = field(default_factory=lambda: PidGains(120.0, 16.7, 0.0, 166.7))
    """``PID_YAW_RATE_*``."""

    def __post_init__(self) -> None:
        for f in fields(self):
            if not isinstance(getattr(self, f.name), PidGains):
                raise ValueError(f"OnboardPidGains.{f.name} must be PidGains, got {getattr(self, f.name)!r}")

    @staticmethod
    def firmware_defaults() -> OnboardPidGains:
        """The CF2 defaults of ``platform_defaults_cf2.h`` (firmware 2a18fc2)."""
        return OnboardPidGains()


# --- messages --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AttitudeSetpoint:
    """The part of the firmware's ``setpoint_t`` that the legacy RPYT path fills (crtp_commander_rpyt.c).

    x, y and z are disabled (manual thrust, roll/pitch from the setpoint) and yaw is a rate, as the
    RPYT decoder sets them with the default flight modes. Out-of-range or non-finite values raise
    ValueError naming the field.
    """

    roll_deg: float
    """``setpoint.attitude.roll`` [deg], positive = right side down (angle mode)."""
    pitch_deg: float
    """``setpoint.attitude.pitch`` [deg], legacy sign: positive = nose UP (the packet's value;
    cflib's ``send_setpoint`` sends minus its argument)."""
    yaw_rate_dps: float
    """``setpoint.attitudeRate.yaw`` [deg/s] as stored, positive = counter-clockwise seen from above
    (the RPYT decoder has already negated the packet's value)."""
    thrust: float
    """``setpoint.thrust``, command 0..60000 (0 resets the controller and stops the motors)."""
    mode: tuple = ()
    """Opaque description of ``setpoint.mode``; any change from one tick to the next resets the PIDs."""
    roll_rate_mode: bool = False
    """``stabModeRoll == 0``: ``roll_rate_dps`` replaces the roll rate setpoint (mode.roll velocity)."""
    pitch_rate_mode: bool = False
    """``stabModePitch == 0``: ``pitch_rate_dps`` replaces the pitch rate setpoint."""
    roll_rate_dps: float = 0.0
    """``setpoint.attitudeRate.roll`` [deg/s], used in roll rate mode only."""
    pitch_rate_dps: float = 0.0
    """``setpoint.attitudeRate.pitch`` [deg/s] (legacy sign), used in pitch rate mode only."""

    def __post_init__(self) -> None:
        for name in ("roll_deg", "pitch_deg", "yaw_rate_dps", "thrust", "roll_rate_dps", "pitch_rate_dps"):
            _finite(f"AttitudeSetpoint.{name}", getattr(self, name))
        if not 0.0 <= self.thrust <= THRUST_COMMAND_MAX:
            raise ValueError(f"AttitudeSetpoint.thrust must be within [0, {THRUST_COMMAND_MAX:.0f}], "
                             f"got {self.thrust!r}")
        if not isinstance(self.mode, tuple):
            raise ValueError(f"AttitudeSetpoint.mode must be a tuple, got {self.mode!r}")
        for name in ("roll_rate_mode", "pitch_rate_mode"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"AttitudeSetpoint.{name} must be a bool, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class ControlOutput:
    """The firmware's legacy ``control_t``: int16 actuator commands and the thrust command.

    ``yaw`` is already negated as controller_pid.c does (``control->yaw = -control->yaw``), so it
    enters the mixer as is.
    """

    roll: int
    """``control.roll``, int16; positive speeds up the left motors M3/M4 (rolls right side down)."""
    pitch: int
    """``control.pitch``, int16; positive speeds up the front motors M1/M4 (pitches nose up)."""
    yaw: int
    """``control.yaw``, int16; positive speeds up the CCW motors M1/M3 (yaws clockwise)."""
    thrust: float
    """``control.thrust``, command 0..65535."""

    def __post_init__(self) -> None:
        for name in ("roll", "pitch", "yaw"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                raise ValueError(f"ControlOutput.{name} must be an integer, got {value!r}")
            if not -32768 <= value <= INT16_LIMIT:
                raise ValueError(f"ControlOutput.{name} must fit an int16, got {value!r}")
        _finite("ControlOutput.thrust", self.thrust)
        if not 0.0 <= self.thrust <= THRUST_COMMAND_MAX:
            raise ValueError(f"ControlOutput.thrust must be within [0, {THRUST_COMMAND_MAX:.0f}], "
                             f"got {self.thrust!r}")


# --- PID cascade -----------------------------------------------------------------------------------


class _PidAxis:
    """State and update of one firmware PID (``PidObject`` of pid.c)."""

    __slots__ = ("_fast", "dt", "gains", "integral", "is_yaw_angle", "prev_measured")

    def __init__(self, gains: PidGains, dt: float, is_yaw_angle: bool = False) -> None:
        self.gains = gains
        self.dt = dt
        self.is_yaw_angle = is_yaw_angle
        self.integral = 0.0  # ∫e dt [unit·s]
        self.prev_measured = 0.0  # pidInit starts it at 0
        self._fast = (dt, gains.i_limit, gains.kp, gains.kd, gains.ki, gains.kff)

    def step(self, desired: float, measured: float) -> float:
        """:meth:`update` for an axis that is not the yaw angle, with its constants read once (the
        same operations in the same order)."""
        dt, i_limit, kp, kd, ki, kff = self._fast
        error = desired - measured
        delta = -(measured - self.prev_measured)
        integral = self.integral + error * dt
        if i_limit != 0.0:
            if integral > i_limit:
                integral = i_limit
            elif integral < -i_limit:
                integral = -i_limit
        self.integral = integral
        self.prev_measured = measured
        return kp * error + kd * delta / dt + ki * integral + kff * desired

    def reset(self, measured: float) -> None:
        """``pidReset``: error and integral 0, previous measurement = ``measured``."""
        self.integral = 0.0
        self.prev_measured = measured

    def update(self, desired: float, measured: float) -> float:
        """``pidUpdate``: one step of dt; returns the unbounded output."""
        g = self.gains
        error = desired - measured
        delta = -(measured - self.prev_measured)
        if self.is_yaw_angle:
            # The firmware wraps the yaw error and the yaw step once, so ±180 deg crossings
            # neither reverse the correction nor spike the D term.
            error = _half_turn_once(error)
            delta = _half_turn_once(delta)
        self.integral += error * self.dt
        if g.i_limit != 0.0:
            self.integral = min(max(self.integral, -g.i_limit), g.i_limit)
        self.prev_measured = measured
        return g.kp * error + g.kd * delta / self.dt + g.ki * self.integral + g.kff * desired


class OnboardPidController:
    """The firmware's PID controller on the legacy path, one call per 500 Hz attitude tick.

    Args:
        gains: the six PIDs (default :meth:`OnboardPidGains.firmware_defaults`).
        dt: attitude update period [s] (``ATTITUDE_UPDATE_DT`` = 1/500 s, stabilizer_types.h),
            used by the PIDs and by the yaw-rate integration alike.

    The firmware checks the two reset rules on every 1 kHz stabilizer tick; here the in-between
    tick is folded into the next call, so a reset can come 1 ms later than in the firmware. On the
    legacy path that only changes the yaw-angle D term of the first tick after a mode change
    (thrust and setpoint are read on attitude ticks only). Note that, as in the firmware, the rate
    PIDs restart with a previous measurement of 0, so the first D term after a reset sees the
    whole gyro reading as a step.
    """

    def __init__(self, gains: OnboardPidGains | None = None, dt: float = 0.002) -> None:
        gains = OnboardPidGains.firmware_defaults() if gains is None else gains
        if not isinstance(gains, OnboardPidGains):
            raise ValueError(f"gains must be OnboardPidGains, got {gains!r}")
        dt = _finite("dt", dt)
        if dt <= 0.0:
            raise ValueError(f"dt must be > 0 s, got {dt!r}")
        self.gains = gains
        self.dt = dt
        self._roll = _PidAxis(gains.roll_attitude, dt)
        self._pitch = _PidAxis(gains.pitch_attitude, dt)
        self._yaw = _PidAxis(gains.yaw_attitude, dt, is_yaw_angle=True)
        self._roll_rate = _PidAxis(gains.roll_rate, dt)
        self._pitch_rate = _PidAxis(gains.pitch_rate, dt)
        self._yaw_rate = _PidAxis(gains.yaw_rate, dt)
        self._yaw_desired = 0.0  # attitudeDesired.yaw is a zero-initialised static
        # The firmware's previous mode starts all-disabled, which no flying setpoint matches, so
        # the first tick counts as a mode change; None plays that role for any mode tuple.
        self._previous_mode: tuple | None = None
        self._rate_desired = (0.0, 0.0, 0.0)

    @property
    def yaw_desired_deg(self) -> float:
        """``attitudeDesired.yaw`` [deg] in [-180, 180], integrated from the yaw-rate setpoint."""
        return self._yaw_desired

    @property
    def rate_desired_dps(self) -> tuple[float, float, float]:
        """``rateDesired`` (roll, pitch, yaw) [deg/s] of the last tick, legacy pitch sign."""
        return self._rate_desired

    def reset(self, roll_deg: float, pitch_deg: float, yaw_deg: float) -> None:
        """The zero-thrust reset of controller_pid.c: attitude PIDs restart at the given attitude
        [deg, legacy pitch], rate PIDs at 0, integrals 0, and the yaw setpoint at ``yaw_deg``.
        The previous setpoint mode is kept."""
        yaw = _finite("yaw_deg", yaw_deg)
        self._reinitialize(_finite("roll_deg", roll_deg), _finite("pitch_deg", pitch_deg), yaw)
        self._yaw_desired = yaw

    def _reinitialize(self, roll_deg: float, pitch_deg: float, yaw_deg: float) -> None:
        # controllerPidReinitialize -> attitudeControllerResetAllPID (attitude_pid_controller.c).
        # It also sets attitudeDesired.roll/pitch to the current attitude, but the legacy path
        # overwrites them from the setpoint on every tick, so they need no state here.
        self._roll.reset(roll_deg)
        self._pitch.reset(pitch_deg)
        self._yaw.reset(yaw_deg)
        for rate_pid in (self._roll_rate, self._pitch_rate, self._yaw_rate):
            rate_pid.reset(0.0)

    def update(self, setpoint: AttitudeSetpoint, roll_deg: float, pitch_deg: float, yaw_deg: float,
               gyro_dps: tuple[float, float, float]) -> ControlOutput:
        """One 500 Hz tick of ``controllerPid`` (controller_pid.c) on the legacy RPYT path.

        Args:
            setpoint: the active setpoint.
            roll_deg, pitch_deg, yaw_deg: the estimator's attitude (``state.attitude``) [deg],
                legacy convention (pitch positive = nose up).
            gyro_dps: body rates (``sensors.gyro``) [deg/s], right-handed: x forward, y left, z up.

        Returns:
            The int16-saturated actuator commands (yaw negated) and the thrust command.
        """
        if not isinstance(setpoint, AttitudeSetpoint):
            raise ValueError(f"setpoint must be an AttitudeSetpoint, got {setpoint!r}")
        roll = _finite("roll_deg", roll_deg)
        pitch = _finite("pitch_deg", pitch_deg)
        yaw = _finite("yaw_deg", yaw_deg)
        if len(gyro_dps) != 3:
            raise ValueError(f"gyro_dps must have 3 components, got {gyro_dps!r}")
        gyro_x, gyro_y, gyro_z = (_finite(f"gyro_dps[{i}]", g) for i, g in enumerate(gyro_dps))
        # setpoint.mode holds the roll/pitch stabilisation modes too, so a switch between angle
        # and rate mode is a mode change (setpointModeChanged compares the whole struct).
        mode = (setpoint.mode, setpoint.roll_rate_mode, setpoint.pitch_rate_mode)
        return ControlOutput(*self.update_floats(
            mode, setpoint.roll_deg, setpoint.pitch_deg, setpoint.yaw_rate_dps, setpoint.thrust,
            setpoint.roll_rate_mode, setpoint.pitch_rate_mode, setpoint.roll_rate_dps,
            setpoint.pitch_rate_dps, roll, pitch, yaw, gyro_x, gyro_y, gyro_z))

    def update_floats(self, mode: tuple, roll_sp: float, pitch_sp: float, yaw_rate_sp: float,
                      thrust: float, roll_rate_mode: bool, pitch_rate_mode: bool, roll_rate_sp: float,
                      pitch_rate_sp: float, roll: float, pitch: float, yaw: float,
                      gyro_x: float, gyro_y: float, gyro_z: float) -> tuple[int, int, int, float]:
        """:meth:`update` on plain floats, for the simulated firmware's 500 Hz loop: no checks (the
        firmware's setpoints are checked where the packet arrives, its attitude and gyro are its
        own finite floats) and no objects; returns ``(roll, pitch, yaw, thrust)`` of
        :class:`ControlOutput`. ``mode`` is any value whose change resets the PIDs (:meth:`update`
        passes the setpoint's mode with its two rate-mode flags)."""
        if mode != self._previous_mode:
            self._reinitialize(roll, pitch, yaw)  # "to prevent control bump"; yawDes is kept
        self._previous_mode = mode

        # Yaw is in rate mode on the legacy path: the rate moves the yaw angle setpoint.
        # YAW_MAX_DELTA is 0 on the CF2 (platform_defaults.h), so the setpoint is not tied to yaw.
        self._yaw_desired = _wrap180(self._yaw_desired + yaw_rate_sp * self.dt)

        # x/y disabled: roll and pitch come straight from the setpoint; z disabled: so does thrust.
        step = _PidAxis.step
        roll_rate_desired = step(self._roll, roll_sp, roll)
        pitch_rate_desired = step(self._pitch, pitch_sp, pitch)
        yaw_rate_desired = self._yaw.update(self._yaw_desired, yaw)
        if roll_rate_mode:
            roll_rate_desired = roll_rate_sp
        if pitch_rate_mode:
            pitch_rate_desired = pitch_rate_sp
        self._rate_desired = (roll_rate_desired, pitch_rate_desired, yaw_rate_desired)

        # The gyro's y is negated into the legacy pitch rate (nose up positive), matching the
        # legacy pitch angle.
        roll_out = step(self._roll_rate, roll_rate_desired, gyro_x)
        pitch_out = step(self._pitch_rate, pitch_rate_desired, -gyro_y)
        yaw_out = step(self._yaw_rate, yaw_rate_desired, gyro_z)
        # saturate_int16, written out for the three outputs (the usual case: within range)
        if (-INT16_LIMIT <= roll_out <= INT16_LIMIT and -INT16_LIMIT <= pitch_out <= INT16_LIMIT
                and -INT16_LIMIT <= yaw_out <= INT16_LIMIT):
            roll_out, pitch_out, yaw_out = int(roll_out), int(pitch_out), int(yaw_out)
        else:
            roll_out, pitch_out, yaw_out = (saturate_int16(roll_out), saturate_int16(pitch_out),
                                            saturate_int16(yaw_out))

        if thrust == 0.0:
            # On the ground: no output, no integral wind-up, and the yaw setpoint follows the
            # drone so that it does not spin to an old heading at take-off.
            self._reinitialize(roll, pitch, yaw)
            self._yaw_desired = yaw
            return (0, 0, 0, 0.0)
        # Saturation is symmetric, so the negation cannot overflow.
        return (roll_out, pitch_out, -yaw_out, float(thrust))


# --- power distribution ----------------------------------------------------------------------------


@dataclass(frozen=True)
class PowerDistributionConfig:
    """Mixer, battery compensation and motor constants of a CF2.x (defaults: firmware 2a18fc2).

    The thrust curve and limits are the CF2.1+ propeller set, the default
    ``CONFIG_CRAZYFLIE_21_PLUS`` of platform_defaults_cf2.h: per motor,
    ``F = a0 + a1·v + a2·v² + a3·v³`` [N] at motor voltage ``v = vbat·PWM/65535`` [V].
    """

    battery_compensated: bool = True
    """``CONFIG_ENABLE_THRUST_BAT_COMPENSATED`` (default y): thrust linear in the command whatever
    the battery. False: the mixed command is the PWM ratio itself, as in the 2018 thesis setup
    (no 2.0 V cut-off then, since that check lives inside the compensation, motors.c)."""
    a0: float = -0.02476537915958403
    """``VMOTOR2THRUST0`` [N]."""
    a1: float = 0.06523793527519485
    """``VMOTOR2THRUST1`` [N/V]."""
    a2: float = -0.026792504967750107
    """``VMOTOR2THRUST2`` [N/V²]."""
    a3: float = 0.006776789303971145
    """``VMOTOR2THRUST3`` [N/V³]."""
    thrust_min_n: float = 0.012817578393224994
    """``THRUST_MIN`` [N per motor]: below it the motor is off (keeps the cubic's inverse unique)."""
    thrust_max_n: float = 0.12
    """``THRUST_MAX`` [N per motor]: the thrust of a 65535 command."""
    idle_thrust: int = 0
    """Floor of every PWM ratio after capping (``powerDist.idleThrust``; forced to 0 on a CF2 with
    auto-arming, power_distribution_quadrotor.c)."""
    vbat_filter_gain: float = 0.01
    """Low-pass gain b per call, ``v += b·(vbat − v)`` (stabilizer.c; one call per 1 kHz tick)."""
    vbat_initial: float = 4.2
    """Filtered battery voltage at boot [V] (stabilizer.c)."""
    vbat_cutoff: float = 2.0
    """Filtered voltage [V] below which compensated motors get 0, as a damaged-battery guard (motors.c)."""

    def __post_init__(self) -> None:
        if not isinstance(self.battery_compensated, bool):
            raise ValueError(f"PowerDistributionConfig.battery_compensated must be a bool, "
                             f"got {self.battery_compensated!r}")
        for name in ("a0", "a1", "a2", "a3", "thrust_min_n", "thrust_max_n", "vbat_filter_gain",
                     "vbat_initial", "vbat_cutoff"):
            _finite(f"PowerDistributionConfig.{name}", getattr(self, name))
        if self.a3 <= 0.0 or 3.0 * self.a1 * self.a3 <= self.a2 * self.a2:
            # The closed-form inverse needs a strictly increasing cubic (one real root).
            raise ValueError("PowerDistributionConfig thrust curve a0..a3 must be strictly increasing "
                             f"(a3 > 0 and 3·a1·a3 > a2²), got {(self.a0, self.a1, self.a2, self.a3)}")
        if not 0.0 <= self.thrust_min_n < self.thrust_max_n:
            raise ValueError("PowerDistributionConfig needs 0 <= thrust_min_n < thrust_max_n, "
                             f"got {self.thrust_min_n!r}, {self.thrust_max_n!r}")
        if (isinstance(self.idle_thrust, bool) or not isinstance(self.idle_thrust, int)
                or not 0 <= self.idle_thrust <= PWM_MAX):
            raise ValueError(f"PowerDistributionConfig.idle_thrust must be an int in [0, {PWM_MAX}], "
                             f"got {self.idle_thrust!r}")
        if not 0.0 < self.vbat_filter_gain <= 1.0:
            raise ValueError(f"PowerDistributionConfig.vbat_filter_gain must be in (0, 1], "
                             f"got {self.vbat_filter_gain!r}")
        if self.vbat_initial < 0.0 or self.vbat_cutoff < 0.0:
            raise ValueError("PowerDistributionConfig voltages must be >= 0 V, got "
                             f"vbat_initial={self.vbat_initial!r}, vbat_cutoff={self.vbat_cutoff!r}")

    def thrust_n(self, motor_voltage: float) -> float:
        """Thrust of one motor [N] at a motor voltage [V], the fitted cubic."""
        v = motor_voltage
        return self.a0 + v * (self.a1 + v * (self.a2 + v * self.a3))

    def motor_voltage(self, thrust_n: float) -> float:
        """Motor voltage [V] that gives ``thrust_n`` [N]: the real root of the cubic, in closed form
        (Cardano, the method motors.c uses)."""
        # Shift v = w + s to remove the quadratic term: w³ + P·w + Q = 0.
        s = -self.a2 / (3.0 * self.a3)
        P = (self.a1 - self.a2 * self.a2 / (3.0 * self.a3)) / self.a3
        Q = (self.thrust_n(s) - thrust_n) / self.a3
        root = math.sqrt(Q * Q / 4.0 + P * P * P / 27.0)  # P > 0 for an increasing cubic
        return math.cbrt(-Q / 2.0 + root) + math.cbrt(-Q / 2.0 - root) + s


class PowerDistribution:
    """Control output to motor PWM ratios M1..M4, as the stabilizer does every 1 kHz tick.

    Motor layout (body x forward, y left): M1 front-right, M2 rear-right, M3 rear-left,
    M4 front-left; M1/M3 spin counter-clockwise and M2/M4 clockwise seen from above.
    """

    def __init__(self, config: PowerDistributionConfig | None = None) -> None:
        config = PowerDistributionConfig() if config is None else config
        if not isinstance(config, PowerDistributionConfig):
            raise ValueError(f"config must be PowerDistributionConfig, got {config!r}")
        self.config = config
        self._filtered_vbat = config.vbat_initial
        self._requested = (0, 0, 0, 0)
        # update_floats' constants: the filter gain over 1 and 2 ticks, the cubic's shift (see
        # PowerDistributionConfig.motor_voltage) and the limits
        c = config
        shift = -c.a2 / (3.0 * c.a3)
        big_p = (c.a1 - c.a2 * c.a2 / (3.0 * c.a3)) / c.a3
        self._gain = {1: c.vbat_filter_gain, 2: 1.0 - (1.0 - c.vbat_filter_gain) ** 2}
        self._fast = (c.battery_compensated, c.vbat_cutoff, c.thrust_max_n, c.thrust_min_n, c.a3, shift,
                      c.thrust_n(shift), big_p * big_p * big_p / 27.0, c.idle_thrust)

    @property
    def filtered_vbat(self) -> float:
        """The low-pass-filtered battery voltage [V] the compensation uses."""
        return self._filtered_vbat

    @property
    def requested(self) -> tuple[int, int, int, int]:
        """Last battery-compensated, uncapped motor requests (int32; logged as ``motor.m1req``..)."""
        return self._requested

    @staticmethod
    def mix(control: ControlOutput) -> tuple[int, int, int, int]:
        """Legacy X mix (``powerDistributionLegacy``, power_distribution_quadrotor.c), int32 per motor.

        Roll and pitch are halved into int16 first; the sums are truncated to int32 like the C
        assignment of a float to ``int32_t``.
        """
        r = int(control.roll / 2.0)
        p = int(control.pitch / 2.0)
        y = control.yaw
        t = control.thrust
        return (int(t - r + p + y), int(t - r - p - y), int(t + r - p + y), int(t + r + p - y))

    def _compensate(self, command: int) -> int:
        """One motor's command to its PWM ratio through the thrust curve (motors.c)."""
        c = self.config
        if self._filtered_vbat < c.vbat_cutoff:
            return 0
        thrust = command / PWM_MAX * c.thrust_max_n
        if thrust < c.thrust_min_n:
            return 0
        return int(PWM_MAX * c.motor_voltage(thrust) / self._filtered_vbat)

    def update_floats(self, roll: int, pitch: int, yaw: int, thrust: float, vbat: float,
                      filter_steps: int = 1) -> tuple[int, int, int, int]:
        """:meth:`update` with the motors allowed, for the simulated firmware's loop: the control
        output as its four numbers, no checks (the firmware's own finite values), and the battery
        filter advanced by ``filter_steps`` 1 kHz ticks at once, in closed form
        (``v += (1 − (1 − b)^k)·(vbat − v)``, exact for ``vbat`` held over those ticks), so that the
        firmware can run this at the rate its input changes (500 Hz) and still filter at 1 kHz."""
        gain = self._gain.get(filter_steps)
        if gain is None:
            gain = 1.0 - (1.0 - self.config.vbat_filter_gain) ** filter_steps
        v = self._filtered_vbat + gain * (vbat - self._filtered_vbat)
        self._filtered_vbat = v
        if thrust == 0.0:
            # controller_pid.c zeroes the attitude outputs at zero thrust; applied here too so that
            # a zero-thrust output from any source means motors off.
            roll = pitch = yaw = 0
        r = int(roll / 2.0)
        p = int(pitch / 2.0)
        t = thrust
        m1, m2 = int(t - r + p + yaw), int(t - r - p - yaw)
        m3, m4 = int(t + r - p + yaw), int(t + r + p - yaw)
        compensated, cutoff, tmax, low, a3, s, ts, p3, idle = self._fast
        if compensated:
            if v < cutoff:
                m1 = m2 = m3 = m4 = 0
            else:
                # motors.c per motor: thrust [N] of the command, the cubic's root, over the battery
                # (the same operations in the same order as _compensate and motor_voltage)
                cbrt, sqrt = math.cbrt, math.sqrt
                out = []
                for m in (m1, m2, m3, m4):
                    f = m / PWM_MAX * tmax
                    if f < low:
                        out.append(0)
                        continue
                    q = (ts - f) / a3
                    root = sqrt(q * q / 4.0 + p3)
                    out.append(int(PWM_MAX * (cbrt(-q / 2.0 + root) + cbrt(-q / 2.0 - root) + s) / v))
                m1, m2, m3, m4 = out
        self._requested = (m1, m2, m3, m4)
        top = max(m1, m2, m3, m4)
        if top > PWM_MAX or min(m1, m2, m3, m4) < idle:
            excess = top - PWM_MAX if top > PWM_MAX else 0
            return (min(max(m1 - excess, idle), PWM_MAX), min(max(m2 - excess, idle), PWM_MAX),
                    min(max(m3 - excess, idle), PWM_MAX), min(max(m4 - excess, idle), PWM_MAX))
        return (m1, m2, m3, m4)  # within [idle, PWM_MAX]: the cap changes nothing

    def update(self, control: ControlOutput, vbat: float, motors_allowed: bool = True
               ) -> tuple[int, int, int, int]:
        """One stabilizer tick of ``controlMotors`` (stabilizer.c): mix, compensate, cap.

        Args:
            control: the controller's output (held between its 500 Hz updates).
            vbat: measured battery voltage (``pm.vbat``) [V].
            motors_allowed: the supervisor lets the motors run. When False the motors are stopped
                and the voltage filter is not updated, as the firmware skips ``controlMotors``.

        Returns:
            PWM ratios M1..M4 (uint16, ``motor.m1``..``m4``).
        """
        if not isinstance(control, ControlOutput):
            raise ValueError(f"control must be a ControlOutput, got {control!r}")
        vbat = _finite("vbat", vbat)
        if vbat < 0.0:
            raise ValueError(f"vbat must be >= 0 V, got {vbat!r}")
        if not motors_allowed:
            self._requested = (0, 0, 0, 0)
            return (0, 0, 0, 0)
        return self.update_floats(control.roll, control.pitch, control.yaw, control.thrust, vbat)

    def _update_reference(self, control: ControlOutput, vbat: float) -> tuple[int, int, int, int]:
        """The straightforward form of :meth:`update_floats` (one filter tick), kept as the
        reference the tests compare the fast form with."""
        c = self.config
        self._filtered_vbat += c.vbat_filter_gain * (vbat - self._filtered_vbat)

        if control.thrust == 0.0:
            # controller_pid.c zeroes the attitude outputs at zero thrust; applied here too so that
            # a zero-thrust output from any source means motors off.
            control = ControlOutput(0, 0, 0, 0.0)
        mixed = self.mix(control)
        if c.battery_compensated:
            m1, m2, m3, m4 = mixed
            mixed = (self._compensate(m1), self._compensate(m2), self._compensate(m3), self._compensate(m4))
        # else the mixed command is the PWM ratio itself (motorsCompensateBatteryVoltage returns it)
        requested = mixed
        self._requested = requested

        # powerDistributionCap: take the excess of the largest motor off all four, which keeps
        # the differences (the attitude torques) at the expense of total thrust; then floor.
        excess = max(0, max(requested) - PWM_MAX)
        m1, m2, m3, m4 = (min(max(m - excess, c.idle_thrust), PWM_MAX) for m in requested)
        return (m1, m2, m3, m4)


# ----------------------------------------------------------------------------------- onboard SMC

ONBOARD_SMC_GAINS = AttitudeSmcGains.simulated_rotors()
"""Gains of the simulation-only onboard attitude SMC (``stabilizer.controller = 6``): both design
poles at half the simulated rotors' bandwidth (``AttitudeSmcGains.for_rotor_lag(0.070)``: Λ_q =
14.3, ε_q = 49-56 rad/s, Table 3.1's β_0q). The thesis's Table 3.1 attitude gains
(``AttitudeSmcGains.cascade()``, β/ε = 3500-4000 1/s) do not hold attitude on 70 ms rotors: the
drone never leaves the floor."""


def onboard_attitude_smc() -> AttitudeSmc:
    """The onboard attitude SMC the simulated firmware runs for ``stabilizer.controller = 6``: the
    thesis's law (3.31) on its nominal model :data:`groundstation.control.vehicle.params.CRAZYFLIE_2_0` with
    :data:`ONBOARD_SMC_GAINS`."""
    return AttitudeSmc(CRAZYFLIE_2_0, ONBOARD_SMC_GAINS)
