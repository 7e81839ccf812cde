"""The simulated firmware's onboard PID cascade and power distribution (crtp-firmware.md §8.2-§8.3).

Expected numbers are worked out by hand from the firmware formulas (controller_pid.c,
attitude_pid_controller.c, pid.c, platform_defaults_cf2.h, power_distribution_quadrotor.c,
stabilizer.c, motors.c), not read back from the code under test.

Motor layout used for every sign expectation (body x forward, y left, z up; seen from above):

    M4 front-left (CW)    M1 front-right (CCW)
    M3 rear-left  (CCW)   M2 rear-right  (CW)

* Roll: right side down is positive roll (a rotation about +x takes +y, the left, up). To get
  there the LEFT motors M3/M4 must push harder: control.roll > 0 does that (m3, m4 = T + r).
* Pitch (legacy, positive = nose up): the FRONT motors M1/M4 must push harder: control.pitch > 0
  does that (m1, m4 = T + p). The right-handed pitch is then negative.
* Yaw: a rotor's drag torque on the body is opposite to its spin, so the CW rotors M2/M4 yaw the
  body CCW (positive yaw rate about z up). control.yaw > 0 speeds up M1/M3 (m1, m3 = T + y),
  i.e. yaws clockwise; the firmware negates the yaw PID output so that a positive (CCW) yaw-rate
  setpoint gives control.yaw < 0 and speeds up M2/M4.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from groundstation.control.math import quaternion as quat
from groundstation.control.vehicle.params import CRAZYFLIE_2_0_SIMULATED, CrazyflieParams
from groundstation.control.vehicle.quadrotor_fleet import QuadrotorFleet
from groundstation.drivers.crazyradio.sim.onboard_control import (
    AttitudeSetpoint,
    ControlOutput,
    OnboardPidController,
    OnboardPidGains,
    PidGains,
    PowerDistribution,
    PowerDistributionConfig,
    saturate_int16,
)

DT = 0.002
FLYING = (1,)  # any opaque mode tuple; held constant unless a test changes it on purpose
RAW = PowerDistributionConfig(battery_compensated=False)


def setpoint(roll=0.0, pitch=0.0, yaw_rate=0.0, thrust=30000.0, mode=FLYING, **kw) -> AttitudeSetpoint:
    return AttitudeSetpoint(roll, pitch, yaw_rate, thrust, mode=mode, **kw)


def tick(ctl: OnboardPidController, sp: AttitudeSetpoint, roll=0.0, pitch=0.0, yaw=0.0,
         gyro=(0.0, 0.0, 0.0)) -> ControlOutput:
    return ctl.update(sp, roll, pitch, yaw, gyro)


# --- gains -----------------------------------------------------------------------------------------


def test_default_gains_are_the_firmwares():
    g = OnboardPidGains.firmware_defaults()
    assert g == OnboardPidGains()
    # platform_defaults_cf2.h (firmware 2a18fc2): (kp, ki, kd, iLimit) per axis
    expected = {
        "roll_attitude": (6, 3, 0, 20), "pitch_attitude": (6, 3, 0, 20), "yaw_attitude": (6, 1, 0.35, 360),
        "roll_rate": (250, 500, 2.5, 33.3), "pitch_rate": (250, 500, 2.5, 33.3),
        "yaw_rate": (120, 16.7, 0, 166.7),
    }
    for axis, gains in expected.items():
        pid = getattr(g, axis)
        assert (pid.kp, pid.ki, pid.kd, pid.i_limit) == gains, axis
    assert all(getattr(g, axis).kff == 0.0 for axis in
               ("roll_attitude", "pitch_attitude", "yaw_attitude", "roll_rate", "pitch_rate", "yaw_rate"))


def test_power_distribution_defaults_are_the_cf2_constants():
    c = PowerDistributionConfig()
    assert c.battery_compensated is True
    assert (c.a0, c.a1, c.a2, c.a3) == pytest.approx((-0.024765, 0.065238, -0.026793, 0.0067768), abs=1e-6)
    assert c.thrust_min_n == pytest.approx(0.012818, abs=1e-6)
    assert c.thrust_max_n == 0.12
    assert (c.idle_thrust, c.vbat_filter_gain, c.vbat_initial, c.vbat_cutoff) == (0, 0.01, 4.2, 2.0)


# --- one tick, by hand ---------------------------------------------------------------------------------


def test_roll_error_of_one_degree_gives_the_firmware_rate_setpoint_and_output():
    ctl = OnboardPidController()
    out = tick(ctl, setpoint(roll=1.0))
    # attitude PID: P = 6·1, I = 3·(1·0.002), D = 0 (kd 0)  ->  6.006 deg/s
    rate_sp = 6.0 * 1.0 + 3.0 * (1.0 * DT)
    assert ctl.rate_desired_dps[0] == pytest.approx(rate_sp)
    assert rate_sp == pytest.approx(6.006)
    # rate PID on gyro.x = 0: P = 250·6.006, I = 500·(6.006·0.002), D = 0 (first tick after the reset)
    expected = 250.0 * rate_sp + 500.0 * rate_sp * DT
    assert expected == pytest.approx(1507.506)
    assert out == ControlOutput(roll=1507, pitch=0, yaw=0, thrust=30000.0)


def test_rate_derivative_acts_on_the_measured_gyro():
    ctl = OnboardPidController()
    tick(ctl, setpoint())
    out = tick(ctl, setpoint(), gyro=(10.0, 0.0, 0.0))
    # e = 0 - 10; P = -2500; D = 2.5·(-(10 - 0)/0.002) = -12500; I = 500·(-10·0.002) = -10
    assert out.roll == -15010


def test_gyro_y_enters_the_pitch_rate_loop_negated():
    ctl = OnboardPidController()
    tick(ctl, setpoint())
    # gyro.y = +10 deg/s right-handed is the nose going DOWN, i.e. -10 deg/s of legacy pitch rate:
    # the controller answers with nose-up control.pitch, same magnitude as the roll case above.
    out = tick(ctl, setpoint(), gyro=(0.0, 10.0, 0.0))
    assert out.pitch == 15010
    assert out.roll == 0


def test_positive_legacy_pitch_speeds_up_the_front_motors():
    ctl = OnboardPidController()
    out = tick(ctl, setpoint(pitch=1.0))
    assert out.pitch == 1507  # same numbers as the roll case
    m1, m2, m3, m4 = PowerDistribution(RAW).update(out, 3.7)
    p = 1507 // 2
    assert (m1, m2, m3, m4) == (30000 + p, 30000 - p, 30000 - p, 30000 + p)
    assert min(m1, m4) > max(m2, m3)  # front M1/M4 faster: nose up


def test_positive_roll_speeds_up_the_left_motors():
    ctl = OnboardPidController()
    out = tick(ctl, setpoint(roll=1.0))
    m1, m2, m3, m4 = PowerDistribution(RAW).update(out, 3.7)
    r = 1507 // 2
    assert (m1, m2, m3, m4) == (30000 - r, 30000 - r, 30000 + r, 30000 + r)
    assert min(m3, m4) > max(m1, m2)  # left M3/M4 faster: right side down


def test_positive_yaw_rate_setpoint_speeds_up_the_clockwise_motors():
    ctl = OnboardPidController()
    out = tick(ctl, setpoint(yaw_rate=90.0))
    assert ctl.yaw_desired_deg == pytest.approx(90.0 * DT)
    # yaw PID: e = 0.18; P = 6·0.18, I = 1·0.18·0.002, D = 0.35·0 -> 1.08036 deg/s
    yaw_rate_sp = 6.0 * 0.18 + 1.0 * 0.18 * DT
    assert ctl.rate_desired_dps[2] == pytest.approx(yaw_rate_sp)
    # yaw rate PID: 120·1.08036 + 16.7·(1.08036·0.002) = 129.68 -> 129; control.yaw = -129
    assert out.yaw == -int(120.0 * yaw_rate_sp + 16.7 * yaw_rate_sp * DT) == -129
    m1, m2, m3, m4 = PowerDistribution(RAW).update(out, 3.7)
    assert (m1, m2, m3, m4) == (30000 - 129, 30000 + 129, 30000 - 129, 30000 + 129)
    assert min(m2, m4) > max(m1, m3)  # CW M2/M4 faster: the body turns CCW


def test_roll_rate_mode_replaces_the_rate_setpoint():
    ctl = OnboardPidController()
    out = tick(ctl, setpoint(roll=0.0, roll_rate_mode=True, roll_rate_dps=20.0))
    assert ctl.rate_desired_dps[0] == 20.0
    assert out.roll == int(250.0 * 20.0 + 500.0 * 20.0 * DT)  # 5020
    ctl = OnboardPidController()
    out = tick(ctl, setpoint(pitch=0.0, pitch_rate_mode=True, pitch_rate_dps=-20.0))
    assert out.pitch == -5020


# --- limits --------------------------------------------------------------------------------------------


def test_rate_integral_is_limited_to_33_3_deg_s_times_s():
    ctl = OnboardPidController()
    sp = setpoint(roll_rate_mode=True, roll_rate_dps=10.0)
    outs = [tick(ctl, sp).roll for _ in range(2000)]
    # After 100 ticks: ∫e = 10·0.2 = 2 -> 2500 + 500·2; far later the integral sits at 33.3.
    assert outs[99] == 3500
    assert outs[-1] == int(2500.0 + 500.0 * 33.3) == 19150


def test_attitude_integral_is_limited_to_20_deg_s():
    ctl = OnboardPidController()
    for _ in range(15000):  # 30 s at 1 deg of error: the unlimited integral would be 30 deg·s
        tick(ctl, setpoint(roll=1.0, pitch=-1.0, thrust=30000.0))
    assert ctl.rate_desired_dps[0] == pytest.approx(6.0 + 3.0 * 20.0)
    assert ctl.rate_desired_dps[1] == pytest.approx(-(6.0 + 3.0 * 20.0))


def test_zero_integral_limit_means_unlimited():
    unlimited = replace(OnboardPidGains(), roll_rate=PidGains(0.0, 1.0, 0.0, 0.0))
    ctl = OnboardPidController(unlimited)
    sp = setpoint(roll_rate_mode=True, roll_rate_dps=125.0)  # 0.25 deg/s·s a tick, exact in binary
    for _ in range(1000):
        out = tick(ctl, sp)
    assert out.roll == 250  # ∫e = 125·2 s, far past any clamp


def test_outputs_saturate_symmetrically_at_int16():
    ctl = OnboardPidController()
    out = tick(ctl, setpoint(roll=30.0, pitch=-30.0, yaw_rate=0.0))
    assert (out.roll, out.pitch) == (32767, -32767)  # 250·180 = 45000 would overflow
    for yaw_setpoint, expected in ((90.0, -32767), (-90.0, 32767)):
        ctl = OnboardPidController()
        ctl.reset(0.0, 0.0, yaw_setpoint)  # yaw setpoint 90 deg away from a drone at 0 deg
        # The yaw PID output saturates at ±32767 (never -32768), so its negation fits an int16.
        assert tick(ctl, setpoint()).yaw == expected
    assert saturate_int16(-1.9) == -1 and saturate_int16(1.9) == 1  # C truncation toward zero
    assert saturate_int16(1e9) == 32767 and saturate_int16(-1e9) == -32767


# --- resets --------------------------------------------------------------------------------------------


def test_zero_thrust_zeroes_the_outputs_resets_the_pids_and_aligns_the_yaw_setpoint():
    ctl = OnboardPidController()
    for _ in range(200):  # wind up integrals and move the yaw setpoint
        tick(ctl, setpoint(roll=1.0, yaw_rate=50.0), yaw=10.0)
    assert ctl.yaw_desired_deg == pytest.approx(20.0)
    assert tick(ctl, setpoint(roll=1.0, yaw_rate=50.0), yaw=10.0).roll > 1507  # integral grew

    out = tick(ctl, setpoint(roll=1.0, yaw_rate=50.0, thrust=0.0), yaw=42.0)
    assert out == ControlOutput(0, 0, 0, 0.0)
    assert ctl.yaw_desired_deg == 42.0  # follows the drone on the ground
    tick(ctl, setpoint(thrust=0.0), yaw=-7.5)
    assert ctl.yaw_desired_deg == -7.5

    # Taking off again: the first tick is the fresh first tick (integrals 0), no yaw error.
    out = tick(ctl, setpoint(roll=1.0), yaw=-7.5)
    assert (out.roll, out.yaw) == (1507, 0)


def test_mode_change_resets_the_pids_but_keeps_outputs_and_yaw_setpoint():
    ctl = OnboardPidController()
    for _ in range(100):
        out = tick(ctl, setpoint(roll=1.0, yaw_rate=90.0, mode=("a",)))
    assert out.roll > 1507
    yaw_before = ctl.yaw_desired_deg
    assert yaw_before == pytest.approx(18.0)

    out = tick(ctl, setpoint(roll=1.0, yaw_rate=90.0, mode=("b",)))
    assert out.roll == 1507  # integrals restarted, the output is not zeroed
    assert ctl.yaw_desired_deg == pytest.approx(yaw_before + 0.18)  # kept, and integrated on

    # Switching roll to rate mode is a mode change too (setpoint.mode.roll changes).
    for _ in range(100):
        tick(ctl, setpoint(roll=1.0, mode=("b",)))
    out = tick(ctl, setpoint(roll=0.0, mode=("b",), roll_rate_mode=True, roll_rate_dps=6.006))
    assert out.roll == 1507


def test_same_mode_does_not_reset():
    ctl = OnboardPidController()
    first = tick(ctl, setpoint(roll=1.0))
    second = tick(ctl, setpoint(roll=1.0))
    assert second.roll > first.roll  # the integrals kept growing


def test_explicit_reset_aligns_yaw_and_clears_integrals():
    ctl = OnboardPidController()
    for _ in range(100):
        tick(ctl, setpoint(roll=1.0))
    ctl.reset(0.0, 0.0, 33.0)
    assert ctl.yaw_desired_deg == 33.0
    out = tick(ctl, setpoint(roll=1.0), yaw=33.0)
    assert (out.roll, out.yaw) == (1507, 0)


# --- yaw ---------------------------------------------------------------------------------------------


def test_yaw_setpoint_integrates_the_rate_and_wraps_at_180():
    ctl = OnboardPidController()
    yaws = [(tick(ctl, setpoint(yaw_rate=100.0)), ctl.yaw_desired_deg)[1] for _ in range(1000)]
    assert yaws[449] == pytest.approx(90.0)
    assert max(yaws) <= 180.0
    assert yaws[-1] == pytest.approx(-160.0)  # 200 deg wrapped
    ctl = OnboardPidController()
    for _ in range(1000):
        tick(ctl, setpoint(yaw_rate=-100.0))
    assert ctl.yaw_desired_deg == pytest.approx(160.0)


def test_yaw_error_and_derivative_take_the_short_way_across_180():
    ctl = OnboardPidController()
    ctl.reset(0.0, 0.0, 179.0)
    out = tick(ctl, setpoint(), yaw=-179.0)
    # 179 - (-179) = 358 deg is -2 deg the short way: turn negative (clockwise)
    rate_sp = 6.0 * -2.0 + 1.0 * -2.0 * DT
    assert ctl.rate_desired_dps[2] == pytest.approx(rate_sp)
    assert out.yaw == -int(120.0 * rate_sp + 16.7 * rate_sp * DT) == 1440

    ctl = OnboardPidController()
    ctl.reset(0.0, 0.0, 179.9)
    tick(ctl, setpoint(), yaw=179.9)
    tick(ctl, setpoint(), yaw=-179.9)  # a 0.2 deg CCW step across the seam, not -359.8 deg
    # e = -0.2 (wrapped), D = 0.35·(-0.2/0.002) = -35, I = 1·(-0.2·0.002)
    assert ctl.rate_desired_dps[2] == pytest.approx(6.0 * -0.2 - 35.0 - 0.2 * DT, abs=1e-6)


# --- validation and determinism --------------------------------------------------------------------


@pytest.mark.parametrize("field", ["roll_deg", "pitch_deg", "yaw_rate_dps", "thrust", "roll_rate_dps"])
def test_non_finite_setpoint_is_rejected_by_name(field):
    values = {"roll_deg": 0.0, "pitch_deg": 0.0, "yaw_rate_dps": 0.0, "thrust": 1.0}
    values[field] = math.nan
    with pytest.raises(ValueError, match=field):
        AttitudeSetpoint(**values)


def test_non_finite_or_malformed_measurement_is_rejected_by_name():
    ctl = OnboardPidController()
    with pytest.raises(ValueError, match="pitch_deg"):
        ctl.update(setpoint(), 0.0, math.inf, 0.0, (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match=r"gyro_dps\[1\]"):
        ctl.update(setpoint(), 0.0, 0.0, 0.0, (0.0, math.nan, 0.0))
    with pytest.raises(ValueError, match="gyro_dps"):
        ctl.update(setpoint(), 0.0, 0.0, 0.0, (0.0, 0.0))
    with pytest.raises(ValueError, match="thrust"):
        setpoint(thrust=-1.0)
    with pytest.raises(ValueError, match="vbat"):
        PowerDistribution().update(ControlOutput(0, 0, 0, 1000.0), math.nan)
    with pytest.raises(ValueError, match="roll"):
        ControlOutput(40000, 0, 0, 1000.0)
    with pytest.raises(ValueError, match="dt"):
        OnboardPidController(dt=0.0)


def test_controller_is_deterministic():
    rng = np.random.default_rng(7)
    inputs = [(setpoint(*rng.uniform(-20, 20, 3), thrust=30000.0), *rng.uniform(-20, 20, 3),
               tuple(rng.uniform(-200, 200, 3))) for _ in range(300)]
    a, b = OnboardPidController(), OnboardPidController()
    assert [a.update(*i) for i in inputs] == [b.update(*i) for i in inputs]


# --- power distribution ------------------------------------------------------------------------------

HOVER_COMMAND = 0.029 * 9.81 / 4 / 0.12 * 65535  # ≈ 38842: per-motor weight of the firmware's 29 g CF


def test_hover_command_with_compensation_gives_the_weight_per_motor_at_full_battery():
    pd = PowerDistribution()
    motors = pd.update(ControlOutput(0, 0, 0, HOVER_COMMAND), 4.2)
    assert round(HOVER_COMMAND) == 38842
    assert len(set(motors)) == 1
    pwm = motors[0]
    c = pd.config
    # The PWM is the truncated inverse of the thrust curve at v = 4.2 V·PWM/65535.
    target = HOVER_COMMAND / 65535 * 0.12
    assert c.thrust_n(4.2 * pwm / 65535) <= target < c.thrust_n(4.2 * (pwm + 1) / 65535)
    assert target == pytest.approx(0.029 * 9.81 / 4)
    assert 37000 < pwm < 38000  # a full battery needs less than the linear ratio


def test_without_compensation_the_command_is_the_pwm_ratio():
    assert PowerDistribution(RAW).update(ControlOutput(0, 0, 0, HOVER_COMMAND), 4.2) == (38841,) * 4
    assert PowerDistribution(RAW).update(ControlOutput(0, 0, 0, 36000.0), 2.5) == (36000,) * 4


def test_compensation_raises_the_ratio_as_the_battery_sags():
    pd = PowerDistribution()
    full = pd.update(ControlOutput(0, 0, 0, HOVER_COMMAND), 4.2)[0]
    for _ in range(3000):  # 3 s at 1 kHz: the filter has long converged on 3.7 V
        sagged = pd.update(ControlOutput(0, 0, 0, HOVER_COMMAND), 3.7)[0]
    assert pd.filtered_vbat == pytest.approx(3.7, abs=1e-6)
    # Same motor voltage from a lower supply: the ratio scales with 4.2/3.7.
    assert sagged == pytest.approx(full * 4.2 / 3.7, abs=2)


def test_vbat_filter_is_first_order_with_gain_0_01_and_starts_at_4_2():
    pd = PowerDistribution(RAW)
    assert pd.filtered_vbat == 4.2
    pd.update(ControlOutput(0, 0, 0, 0.0), 3.2)
    assert pd.filtered_vbat == pytest.approx(4.2 + 0.01 * (3.2 - 4.2))
    for _ in range(9):
        pd.update(ControlOutput(0, 0, 0, 0.0), 3.2)
    assert pd.filtered_vbat == pytest.approx(3.2 + 1.0 * 0.99 ** 10)


def test_vbat_filter_holds_while_motors_may_not_run():
    pd = PowerDistribution()
    assert pd.update(ControlOutput(0, 0, 0, 40000.0), 3.0, motors_allowed=False) == (0, 0, 0, 0)
    assert pd.filtered_vbat == 4.2


def test_mixer_signs_and_halving():
    pd = PowerDistribution(RAW)
    assert pd.update(ControlOutput(1000, 0, 0, 30000.0), 3.7) == (29500, 29500, 30500, 30500)
    assert pd.update(ControlOutput(0, 1000, 0, 30000.0), 3.7) == (30500, 29500, 29500, 30500)
    assert pd.update(ControlOutput(0, 0, 1000, 30000.0), 3.7) == (31000, 29000, 31000, 29000)
    # (int16)(-3/2) truncates toward zero to -1
    assert pd.update(ControlOutput(-3, 0, 0, 30000.0), 3.7) == (30001, 30001, 29999, 29999)


def test_cap_keeps_the_differences_when_a_motor_exceeds_full_scale():
    pd = PowerDistribution(RAW)
    motors = pd.update(ControlOutput(2000, 0, 0, 65000.0), 3.7)
    # m3 = m4 = 66000 is 465 too many; all four lose 465.
    assert motors == (64000 - 465, 64000 - 465, 65535, 65535)
    assert motors[2] - motors[1] == 2000


def test_negative_mix_is_floored_at_idle():
    pd = PowerDistribution(RAW)
    assert pd.update(ControlOutput(4000, 0, 0, 1000.0), 3.7) == (0, 0, 3000, 3000)


def test_thrust_below_thrust_min_gives_zero_with_compensation():
    pd = PowerDistribution()
    threshold = 0.012817578393224994 / 0.12 * 65535  # ≈ 7000: THRUST_MIN as a command
    assert pd.update(ControlOutput(0, 0, 0, math.floor(threshold) - 1.0), 4.2) == (0, 0, 0, 0)
    assert all(m > 0 for m in pd.update(ControlOutput(0, 0, 0, math.ceil(threshold) + 1.0), 4.2))


def test_zero_thrust_stops_the_motors_whatever_the_attitude_outputs():
    for config in (PowerDistributionConfig(), RAW):
        assert PowerDistribution(config).update(ControlOutput(8000, -8000, 3000, 0.0), 3.7) == (0, 0, 0, 0)


def test_filtered_vbat_below_2_volts_cuts_the_motors():
    pd = PowerDistribution()
    command = ControlOutput(0, 0, 0, 40000.0)
    # 1.5 + 2.7·0.99ⁿ < 2.0 first at n = 168 (0.99ⁿ < 0.185).
    for n in range(1, 168):
        assert pd.update(command, 1.5)[0] > 0, n
    assert pd.filtered_vbat >= 2.0
    assert pd.update(command, 1.5) == (0, 0, 0, 0)
    assert pd.filtered_vbat < 2.0
    # Without compensation there is no cut-off (the check lives in motors.c's compensation).
    raw = PowerDistribution(RAW)
    for _ in range(500):
        motors = raw.update(command, 1.5)
    assert motors == (40000,) * 4


# --- closed loop with the project's physics ------------------------------------------------------------

THRUST_COMMAND = 36000.0  # about hover for the 27 g model at 3.7 V without compensation
HOVER_ROTOR_SPEED = 1735.0  # rad/s, sqrt(m g / (4 k_l)) of the nominal model
NOMINAL = CrazyflieParams()
#: The firmware's yaw torque per unit of rotor thrust (THRUST2TORQUE, platform_defaults_cf2.h) [m].
FIRMWARE_THRUST2TORQUE = 0.0069928948992470565


def faster_motors(params: CrazyflieParams, factor: float) -> CrazyflieParams:
    """The plant with rotor inertias and armature inductance divided by ``factor``: the same static
    thrust map, motor time constants ``factor`` times shorter."""
    m = params.motor
    return replace(params, motor=replace(m, I_r_plus=m.I_r_plus / factor, I_r_minus=m.I_r_minus / factor,
                                         L_m=m.L_m / factor))


#: The vehicle the simulated back end flies
#: (groundstation.control.vehicle.params.CRAZYFLIE_2_0_SIMULATED): the nominal
#: model with realistic rotors (70 ms both ways, 1 ms electrical pole; see
#: test_nominal_plant_is_unstable_with_the_firmware_gains) and Förster's identified inertia. Mass,
#: arm, yaw drag b and thrust map are the nominal ones.
FIRMWARE_LIKE = CRAZYFLIE_2_0_SIMULATED


def fly(params: CrazyflieParams, sp: AttitudeSetpoint, seconds: float,
        angular_velocity_dps=(0.0, 0.0, 0.0), compensated: bool = False) -> dict[str, np.ndarray]:
    """Close the loop at 500 Hz: ideal attitude and gyro from the physics, vbat 3.7 V, raw PWM
    (default) or the battery-compensated power distribution the simulated firmware runs by
    default (its voltage filter started at 3.7 V); motors updated at 1 kHz as the stabilizer does."""
    fleet = QuadrotorFleet([params])
    fleet.set_state(0, position=(0.0, 0.0, 1.0), rotor_speed=[HOVER_ROTOR_SPEED] * 4,
                    angular_velocity=np.radians(angular_velocity_dps))
    ctl = OnboardPidController()
    pd = PowerDistribution(PowerDistributionConfig(vbat_initial=3.7) if compensated else RAW)
    rows = []
    for k in range(round(seconds / DT)):
        s = fleet.state(0)
        roll, pitch, yaw = (math.degrees(float(a)) for a in quat.to_euler_zyx(s.quaternion))
        gyro = tuple(math.degrees(float(w)) for w in s.angular_velocity)
        out = ctl.update(sp, roll, -pitch, yaw, gyro)  # legacy pitch = -RH pitch
        for _ in range(2):  # physics at 1 kHz, controller output held for 2 ms
            motors = pd.update(out, 3.7)
            fleet.set_motor_duty(np.array([motors], dtype=float) / 65535.0)
            fleet.step(1)
        rows.append((k * DT, roll, pitch, yaw, *gyro, out.roll, out.pitch, out.yaw))
    a = np.array(rows)
    return {"t": a[:, 0], "roll": a[:, 1], "pitch_rh": a[:, 2], "yaw": a[:, 3], "gyro": a[:, 4:7],
            "u": a[:, 7:10]}


def settle_time(t: np.ndarray, x: np.ndarray, target: float, band: float) -> float:
    """First time after which x stays within target ± band until the end."""
    outside = np.nonzero(np.abs(x - target) > band)[0]
    return 0.0 if outside.size == 0 else float(t[outside[-1]] + DT)


def extrema(x: np.ndarray) -> list[int]:
    return [k for k in range(1, len(x) - 1) if (x[k] - x[k - 1]) * (x[k + 1] - x[k]) < 0]


def test_nominal_plant_level_hover_stays_level():
    """(a) on the project's nominal Crazyflie 2.0: from exact level hover nothing moves."""
    run = fly(NOMINAL, setpoint(thrust=THRUST_COMMAND), 1.0)
    assert np.abs(run["u"]).max() == 0
    assert np.abs(run["roll"]).max() < 1e-9 and np.abs(run["pitch_rh"]).max() < 1e-9


def test_nominal_plant_responds_in_the_commanded_direction():
    """The sign conventions on the nominal plant, over the first 0.15 s (before the oscillation
    documented below has grown): roll right-side-down, legacy pitch nose-up (RH pitch negative),
    stored yaw rate CCW."""
    early = slice(0, round(0.15 / DT))
    roll = fly(NOMINAL, setpoint(roll=10.0, thrust=THRUST_COMMAND), 0.15)
    assert roll["roll"][early].min() > -1e-6 and roll["roll"][-1] > 5.0
    pitch = fly(NOMINAL, setpoint(pitch=10.0, thrust=THRUST_COMMAND), 0.15)
    assert pitch["pitch_rh"][early].max() < 1e-6 and pitch["pitch_rh"][-1] < -5.0
    yaw = fly(NOMINAL, setpoint(yaw_rate=90.0, thrust=THRUST_COMMAND), 0.15)
    assert yaw["gyro"][early, 2].min() > -1e-6 and yaw["gyro"][-1, 2] > 20.0


def test_nominal_plant_is_unstable_with_the_firmware_gains():
    """DOCUMENTS A KNOWN MISMATCH, not a wish: the firmware's default gains do not stabilise the
    project's nominal Crazyflie 2.0 model.

    * Roll/pitch: from a 0.01 deg setpoint step the roll oscillates at about 3.8 Hz and grows about
      2.8x every half period, saturating the int16 outputs and tumbling within about 1 s. Table
      2.1's rotor poles are -11.2 ± 10.4j 1/s accelerating, -3.4 and -16.6 1/s decelerating
      (docs/MODEL_NOTES.md N-3): its armature pole L_m/R_m = 52 ms sits next to the mechanical
      one and costs the loop its phase margin (-35°, control/attitude/rate_loop_margins.py); with the
      inductance divided by 1000 and the inertias as printed the linear margin is positive.
    * Yaw: it oscillates at about 4 Hz and grows 3x every half period. Besides the slow motors,
      the model's drag-to-thrust ratio b/k_l = 0.045 m is 6.5x the firmware's THRUST2TORQUE
      (0.007 m), so the yaw loop gain is several times the design's; with 5x faster motors alone it
      still oscillates at about 10 Hz (Table 2.1's 52 ms electrical pole, scaled by 1/5, is still
      there); the simulated vehicle's yaw loop has a 19° margin
      (tests/control/attitude/test_rate_loop_margins.py).
    The simulated back end therefore flies CRAZYFLIE_2_0_SIMULATED, whose rotors have a 70 ms time
    constant both ways and a 1 ms electrical pole (control/vehicle/params.py), with the thesis's b kept.
    If this test fails, the plant or the controller changed: update these notes and the
    closed-loop tests below.
    """
    run = fly(NOMINAL, setpoint(roll=0.01, thrust=THRUST_COMMAND), 1.2)
    error = run["roll"] - 0.01
    peaks = extrema(error)[:7]
    half_periods = np.diff(run["t"][peaks])
    assert 1.0 / (2.0 * half_periods.mean()) == pytest.approx(3.8, abs=0.4)
    growth = np.abs(error[peaks[1:]]) / np.abs(error[peaks[:-1]])
    assert growth[1:].min() > 2.0  # diverges, every half period
    assert np.abs(run["u"][:, 0]).max() == 32767

    run = fly(NOMINAL, setpoint(thrust=THRUST_COMMAND), 1.0, angular_velocity_dps=(0.0, 0.0, 0.5))
    rate = run["gyro"][:, 2]
    peaks = extrema(rate)[:6]
    assert 1.0 / (2.0 * np.diff(run["t"][peaks]).mean()) == pytest.approx(4.0, abs=0.5)
    assert (np.abs(rate[peaks[1:]]) / np.abs(rate[peaks[:-1]]))[1:].min() > 2.0

    fast = fly(faster_motors(NOMINAL, 5.0), setpoint(thrust=THRUST_COMMAND), 0.6,
               angular_velocity_dps=(0.0, 0.0, 0.5))
    peaks = extrema(fast["gyro"][:, 2])[:8]
    assert 1.0 / (2.0 * np.diff(fast["t"][peaks]).mean()) == pytest.approx(10.0, abs=1.5)
    assert abs(fast["gyro"][peaks[-1], 2]) > 10 * abs(fast["gyro"][peaks[0], 2])


def test_firmware_like_plant_level_hover_recovers_from_a_kick():
    """(a) on the simulated vehicle: a 100 deg/s roll and pitch kick (2.5 deg of tilt at most with
    70 ms rotors) is absorbed, back within 0.5 deg of level in 0.09 s, and stays."""
    run = fly(FIRMWARE_LIKE, setpoint(thrust=THRUST_COMMAND), 1.5, angular_velocity_dps=(100.0, -100.0, 0.0))
    assert np.abs(run["roll"]).max() > 1.0  # the kick did tilt it
    assert settle_time(run["t"], run["roll"], 0.0, 0.5) < 0.3
    assert settle_time(run["t"], run["pitch_rh"], 0.0, 0.5) < 0.3
    assert np.abs(run["roll"]).max() < 3.0 and np.abs(run["pitch_rh"]).max() < 3.0
    assert abs(run["roll"][-1]) < 0.1 and abs(run["pitch_rh"][-1]) < 0.1


def test_firmware_like_plant_roll_step_settles_within_a_second():
    """(b) a 10 deg roll step: right side down, within 1 deg in under 1 s (0.29 s), no divergence.

    After a 0.6 deg overshoot the last fraction of a degree creeps back slowly (10.37 deg at 2 s):
    with a fast inner loop the angle PI (kp 6, ki 3) has a closed-loop pole at -3 + √6 ≈ -0.55 1/s,
    which is the firmware's design, not a plant effect."""
    run = fly(FIRMWARE_LIKE, setpoint(roll=10.0, thrust=THRUST_COMMAND), 2.0)
    assert settle_time(run["t"], run["roll"], 10.0, 1.0) < 1.0
    assert run["roll"].max() < 11.0  # small overshoot
    assert abs(run["roll"][-1] - 10.0) < 0.5
    assert np.abs(run["pitch_rh"]).max() < 0.1


def test_firmware_like_plant_pitch_step_settles_within_a_second():
    """(c) a legacy +10 deg pitch step is nose UP: the right-handed pitch goes to -10 deg."""
    run = fly(FIRMWARE_LIKE, setpoint(pitch=10.0, thrust=THRUST_COMMAND), 2.0)
    assert settle_time(run["t"], run["pitch_rh"], -10.0, 1.0) < 1.0
    assert run["pitch_rh"].min() > -11.0
    assert abs(run["pitch_rh"][-1] + 10.0) < 0.5
    assert np.abs(run["roll"]).max() < 0.1


def test_firmware_like_plant_positive_stored_yaw_rate_turns_ccw():
    """(d) attitudeRate.yaw = +90 deg/s (what the firmware stores for cflib's yawrate -90) turns the
    drone counter-clockwise at 90 deg/s."""
    run = fly(FIRMWARE_LIKE, setpoint(yaw_rate=90.0, thrust=THRUST_COMMAND), 2.0)
    late = run["t"] >= 1.0
    assert run["gyro"][late, 2].mean() == pytest.approx(90.0, rel=0.1)
    assert run["gyro"][:, 2].min() > -1.0
    assert np.unwrap(np.radians(run["yaw"]))[-1] > math.radians(120.0)


def so_rpy_fit(run: dict[str, np.ndarray], command_deg: float) -> tuple[float, float]:
    """(ω_n [rad/s], ζ) of the second-order attitude model of utiasDSL/drone-models (``so_rpy``:
    φ̈ = c_φ φ + c_φ̇ φ̇ + c_u u) fitted by least squares on the roll acceleration, ω_n² = −c_φ and
    2ζω_n = −c_φ̇."""
    t = run["t"]
    roll = np.radians(run["roll"])
    rate = np.radians(run["gyro"][:, 0])
    regressors = np.column_stack([roll, rate, np.full_like(roll, math.radians(command_deg))])
    c, *_ = np.linalg.lstsq(regressors, np.gradient(rate, t), rcond=None)
    wn = math.sqrt(-c[0])
    return wn, -c[1] / (2.0 * wn)


def test_simulated_plant_roll_step_matches_the_published_second_order_fit():
    """drone-models' ``so_rpy`` fit of a real Crazyflie: ω_n about 15.7 rad/s, ζ about 0.55. A 2 deg
    roll step through the stock attitude+rate PID (compensated power distribution, as the simulated
    firmware runs) fitted the same way over 1 s gives ω_n 11.5 rad/s, ζ 0.66 on the simulated
    vehicle; the earlier 20x-fast rotors gave ζ 1.33 (over-damped: the real one rings)."""
    run = fly(FIRMWARE_LIKE, setpoint(roll=2.0, thrust=28764.0), 1.0, compensated=True)
    wn, zeta = so_rpy_fit(run, 2.0)
    assert 9.0 < wn < 20.0
    assert 0.4 < zeta < 0.8
