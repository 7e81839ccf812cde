"""Linear margins of the stock firmware rate loop (control/attitude/rate_loop_margins.py, MODEL_NOTES N-9).

The duty-per-command slope is the simulated firmware's own power distribution (battery-compensated,
its default, or raw PWM), taken at the hover command, so the loop gain is the one the simulated
back end flies.
"""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from groundstation.control.attitude.rate_loop_margins import (
    RateLoop,
    firmware_rate_loop,
    margins,
    torque_per_command,
)
from groundstation.control.parameter_error import ParameterError
from groundstation.control.vehicle.motor_model import duty_for_rotor_speed
from groundstation.control.vehicle.params import (
    CRAZYFLIE_2_0,
    CRAZYFLIE_2_0_SIMULATED,
    CrazyflieParams,
    motor_with_time_constants,
)
from groundstation.drivers.crazyradio.sim.onboard_control import PWM_MAX, PowerDistributionConfig

VBAT = 3.7


def compensated_duty_per_command(params: CrazyflieParams, vbat: float = VBAT) -> float:
    """d(duty)/d(command) of the compensated firmware at the command that gives hover duty:
    duty = v(F)/vbat with F = command/65535 · THRUST_MAX (motors.c)."""
    cfg = PowerDistributionConfig()
    v = duty_for_rotor_speed(params, params.hover_rotor_speed, vbat) * vbat
    h = 1e-6
    dthrust_dv = (cfg.thrust_n(v + h) - cfg.thrust_n(v - h)) / (2.0 * h)
    return cfg.thrust_max_n / PWM_MAX / dthrust_dv / vbat


def loop(params: CrazyflieParams, axis: str = "roll", delay_s: float = 0.0, accelerating: bool = True,
         raw: bool = False) -> RateLoop:
    slope = 1.0 / PWM_MAX if raw else compensated_duty_per_command(params)
    return firmware_rate_loop(params, axis, slope, delay_s=delay_s, accelerating=accelerating)


@pytest.mark.parametrize("axis", ["roll", "pitch"])
def test_stock_rate_loop_on_the_simulated_plant_crosses_over_near_7_hz_with_a_sound_margin(axis):
    m = margins(loop(CRAZYFLIE_2_0_SIMULATED, axis))
    # Measured: 6.4 Hz, 34° (compensated, as the simulated firmware runs by default).
    assert 4.0 < m.crossover_hz < 10.0
    assert 25.0 < m.phase_margin_deg < 50.0
    assert m.gain_margin_db is not None and m.gain_margin_db > 6.0
    assert m.stable
    # A real board adds gyro filtering and computation: 2 ms more delay still leaves about 30°.
    slow = margins(loop(CRAZYFLIE_2_0_SIMULATED, axis, delay_s=0.002))
    assert 20.0 < slow.phase_margin_deg < m.phase_margin_deg
    # Raw PWM (the thesis's 2018 firmware) has about 20 % more gain at hover: still stable.
    assert margins(loop(CRAZYFLIE_2_0_SIMULATED, axis, raw=True)).phase_margin_deg > 25.0


def test_stock_yaw_rate_loop_on_the_simulated_plant_is_stable():
    m = margins(loop(CRAZYFLIE_2_0_SIMULATED, "yaw"))
    # Measured: 5.3 Hz, 19° (the thesis's b/k_l is 6.5x the firmware's THRUST2TORQUE, N-9).
    assert 3.0 < m.crossover_hz < 8.0
    assert 10.0 < m.phase_margin_deg < 40.0
    assert m.stable


def test_rotors_and_electrics_set_the_margin_the_inertia_does_not_rescue_table_2_1():
    """The old failure: Table 2.1 as printed is unstable in both inertia modes, because of its
    electrical pole L_m/R_m = 52 ms; the same motor with the inductance divided by 1000 is stable
    (about +29° accelerating, +10° decelerating, 2 ms extra delay), inertia unchanged."""
    for accelerating in (True, False):
        printed = margins(loop(CRAZYFLIE_2_0, accelerating=accelerating, delay_s=0.002))
        assert printed.phase_margin_deg < -20.0 and not printed.stable
        fast_electrics = replace(CRAZYFLIE_2_0, motor=replace(CRAZYFLIE_2_0.motor,
                                                               L_m=CRAZYFLIE_2_0.motor.L_m / 1000.0))
        fixed = margins(loop(fast_electrics, accelerating=accelerating, delay_s=0.002))
        assert fixed.phase_margin_deg > 5.0 and fixed.stable


def test_slower_rotors_lower_the_crossover_and_the_margin():
    # The published range of rotor time constants, 50-140 ms: all stable, monotone trend.
    results = []
    for tau in (0.05, 0.07, 0.10, 0.14):
        p = replace(CRAZYFLIE_2_0_SIMULATED, motor=motor_with_time_constants(CRAZYFLIE_2_0.motor, tau, 0.001))
        results.append(margins(loop(p, delay_s=0.002)))
    assert all(r.stable for r in results)
    crossovers = [r.crossover_hz for r in results]
    phase_margins = [r.phase_margin_deg for r in results]
    assert crossovers == sorted(crossovers, reverse=True)  # 7.6, 6.4, 5.3, 4.5 Hz
    assert phase_margins == sorted(phase_margins, reverse=True)  # 35°, 29°, 24°, 20°
    assert results[-1].phase_margin_deg > 15.0


def test_torque_gain_matches_a_hand_computation_for_raw_pwm():
    p = CRAZYFLIE_2_0_SIMULATED
    k = torque_per_command(p, "roll", 1.0 / PWM_MAX, VBAT)
    # Raw: 1 command = 1/65535 duty; at hover dΩ/dduty ≈ 2074 rad/s per unit duty (h(d) and (2.35)),
    # so ΔΩ per motor for a roll command c is 2074·(c/2)/65535, and τ = (k_l l/√2)·4·2Ω·ΔΩ.
    d_omega = 0.031644  # rad/s per command unit, finite difference of the static chain
    expected = p.k_l * p.arm_length / math.sqrt(2.0) * 4.0 * 2.0 * p.hover_rotor_speed * d_omega * 0.5
    assert k == pytest.approx(expected, rel=2e-3)
    assert torque_per_command(p, "yaw", 1.0 / PWM_MAX, VBAT) == pytest.approx(
        p.b * 4.0 * 2.0 * p.hover_rotor_speed * d_omega, rel=2e-3)


def test_bad_inputs_are_refused_by_name():
    with pytest.raises(ParameterError, match="axis"):
        torque_per_command(CRAZYFLIE_2_0_SIMULATED, "thrust", 1e-5)
    with pytest.raises(ParameterError, match="duty_per_command"):
        torque_per_command(CRAZYFLIE_2_0_SIMULATED, "roll", float("nan"))
    with pytest.raises(ParameterError, match="delay_s"):
        replace(loop(CRAZYFLIE_2_0_SIMULATED), delay_s=-1.0)
    with pytest.raises(ParameterError, match="band"):
        margins(loop(CRAZYFLIE_2_0_SIMULATED), f_min_hz=10.0, f_max_hz=1.0)
