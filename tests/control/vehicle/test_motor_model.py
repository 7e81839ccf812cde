"""The motor input map and (2.35) against Bitcraze's measured static thrust (SPEC §4.2)."""

import numpy as np
import pytest

from groundstation.control.vehicle.motor_model import (
    MotorInputMap,
    duty_for_rotor_speed,
    motor_time_constants,
    static_thrust_grams,
    zoh_discretization,
)
from groundstation.control.vehicle.params import BITCRAZE_THRUST_TABLE
from groundstation.control.vehicle.params import CRAZYFLIE_2_0 as P
from groundstation.control.vehicle.params import CRAZYFLIE_2_0_SIMULATED as SIM
from groundstation.control.vehicle.quadrotor_fleet import QuadrotorFleet


def simulated_static_thrust_grams(duty: float, voltage: float = 3.7) -> float:
    """Hold a duty from rest until the rotors settle; thrust from the simulated rotor speeds."""
    fleet = QuadrotorFleet([P.perturbed(battery_voltage=voltage)])
    fleet.set_state(0, position=(0.0, 0.0, 1000.0))  # high up: nothing touches the floor
    fleet.set_motor_duty(np.full((1, 4), duty))
    fleet.step(4000)  # 4 s: the slowest pole (I_r⁻) is -3.4 1/s, so past 13 time constants
    omega = fleet.rotor_speeds[0]
    return float(P.k_l * np.sum(omega * omega) * 1000.0 / P.gravity)


@pytest.mark.parametrize(("pct", "grams"), [(r[0], r[1]) for r in BITCRAZE_THRUST_TABLE
                                            if 20.0 <= r[0] <= 90.0])
def test_static_thrust_agrees_with_bitcraze_table_within_10_percent(pct, grams):
    sim = simulated_static_thrust_grams(pct / 100.0)
    assert sim == pytest.approx(grams, rel=0.10)
    assert static_thrust_grams(P, pct / 100.0, 3.7) == pytest.approx(sim, rel=1e-6)


def test_thrust_grows_with_duty_and_battery_voltage():
    low, high = simulated_static_thrust_grams(0.4), simulated_static_thrust_grams(0.6)
    assert high > low
    assert simulated_static_thrust_grams(0.6, voltage=2.5) < high * 0.5  # ∝ B_e²: (2.5/3.7)² ≈ 0.46
    # Full duty saturates at the steady state of (2.35) at U_m = 1.
    assert simulated_static_thrust_grams(1.0) == pytest.approx(
        P.max_thrust * 1000.0 / P.gravity, rel=1e-6)


def test_input_map_is_monotonic_and_inverts():
    hmap = MotorInputMap(P)
    _duty, ratio = hmap.drive_ratio_table(201)
    assert np.all(np.diff(ratio) >= 0.0) and ratio[0] == 0.0 and ratio[-1] == 1.0
    for d in (0.1, 0.3, 0.54, 0.8, 0.9):
        assert hmap.duty_for_drive_ratio(hmap.drive_ratio(d)) == pytest.approx(d, rel=1e-9)
    # Hover at 27 g needs about 54 % duty (SPEC §4.2: PWM ≈ 137.7 of 255).
    assert duty_for_rotor_speed(P, P.hover_rotor_speed) == pytest.approx(137.7 / 255, abs=0.003)


def test_the_simulator_applies_the_same_input_map_h():
    # The fleet maps a duty with a closed form of h; it must be MotorInputMap's h, which the
    # controllers invert and the station's thrust calibration goes through.
    duty = np.linspace(-0.1, 1.1, 120).reshape(-1, 4)
    for p in (P, SIM, P.perturbed(k_l_factor=1.1, battery_voltage=3.1)):
        fleet = QuadrotorFleet([p])
        ratios = []
        for row in duty:
            fleet.set_motor_duty([row])
            ratios.append(fleet.drive_ratio[0])
        expected = [[MotorInputMap(p).drive_ratio(float(d)) for d in row] for row in duty]
        np.testing.assert_allclose(ratios, expected, rtol=1e-12, atol=1e-15)
        assert np.min(ratios) == 0.0 and np.max(ratios) == 1.0


def test_zoh_discretization_composes_over_time():
    # Φ(2τ) = Φ(τ)², and the steady state is a fixed point.
    for accelerating in (True, False):
        phi1, gam1 = zoh_discretization(P.motor, accelerating, 1e-3)
        phi2, gam2 = zoh_discretization(P.motor, accelerating, 2e-3)
        np.testing.assert_allclose(phi2, phi1 @ phi1, rtol=1e-12)
        np.testing.assert_allclose(gam2, phi1 @ gam1 + gam1, rtol=1e-12)
        v = 3.0
        x_ss = np.array([P.motor.steady_state_speed(v), P.motor.steady_state_current(v)])
        np.testing.assert_allclose(phi1 @ x_ss + gam1 * v, x_ss, rtol=1e-12)


# --- the simulated vehicle's rotors (docs/MODEL_NOTES.md N-9) -------------------------------------

RPM = 60.0 / (2.0 * np.pi)


def test_simulated_rotor_time_constant_is_70_ms_both_ways_with_a_fast_electrical_pole():
    for accelerating in (True, False):
        rotor, electrical = motor_time_constants(SIM.motor, accelerating)
        assert rotor == pytest.approx(0.070, rel=1e-6)  # 50-140 ms published; 70 ms chosen
        assert electrical < 0.003  # L/R about 1 ms: does not shape the loop
    assert SIM.motor.L_m / SIM.motor.R_m == pytest.approx(0.001)


def test_simulated_vehicle_keeps_the_static_speed_and_thrust_maps():
    assert SIM.max_rotor_speed == P.max_rotor_speed
    for d in (0.2, 0.54, 0.8, 1.0):
        assert static_thrust_grams(SIM, d) == pytest.approx(static_thrust_grams(P, d), rel=1e-12)
        assert duty_for_rotor_speed(SIM, 1500.0) == pytest.approx(duty_for_rotor_speed(P, 1500.0), rel=1e-12)


def _rotor_run(params, duty_from, duty_to, seconds, voltage):
    p = params.perturbed(battery_voltage=voltage)
    fleet = QuadrotorFleet([p])
    w0 = p.motor.steady_state_speed(voltage * MotorInputMap(p).drive_ratio(duty_from))
    fleet.set_state(0, position=(0.0, 0.0, 1000.0), rotor_speed=[w0] * 4,
                    motor_current=[w0 * p.motor.b_m / p.motor.K_I] * 4)
    fleet.set_motor_duty(np.full((1, 4), duty_to))
    omega = []
    for _ in range(round(seconds / 1e-3)):
        fleet.step(1)
        omega.append(fleet.rotor_speeds[0, 0])
    return np.arange(1, len(omega) + 1) * 1e-3, np.array(omega)


def test_full_duty_step_from_rest_reaches_25k_rpm_in_about_180_ms_and_falls_as_fast():
    """Bitcraze (blog "Measuring propeller RPM part 3", 2015): 0 to 25k rpm in about 180 ms on a
    full battery, falling slope "quite similar". At 4.2 V full duty settles at 26.8k rpm here."""
    t, omega = _rotor_run(SIM, 0.0, 1.0, 0.6, 4.2)
    assert omega[-1] * RPM == pytest.approx(26800.0, rel=0.01)
    t25k = t[np.argmax(omega * RPM >= 25000.0)]
    assert 0.150 <= t25k <= 0.230  # 0.19 s
    rise = t[np.argmax(omega >= 0.9 * omega[-1])] - t[np.argmax(omega >= 0.1 * omega[-1])]
    t, down = _rotor_run(SIM, 1.0, 0.0, 0.6, 4.2)
    fall = t[np.argmax(down <= 0.1 * down[0])] - t[np.argmax(down <= 0.9 * down[0])]
    assert fall == pytest.approx(rise, rel=0.05)  # symmetric: 154 ms each


def test_table_2_1_as_printed_falls_three_times_slower_than_it_rises():
    """What the simulated vehicle replaced: I_r⁻ = 4.2 I_r⁺ makes the fall far slower than the rise,
    where Bitcraze measured them alike."""
    t, up = _rotor_run(P, 0.0, 1.0, 1.5, 4.2)
    rise = t[np.argmax(up >= 0.9 * up[-1])] - t[np.argmax(up >= 0.1 * up[-1])]
    t, down = _rotor_run(P, 1.0, 0.0, 1.5, 4.2)
    fall = t[np.argmax(down <= 0.1 * down[0])] - t[np.argmax(down <= 0.9 * down[0])]
    assert fall > 3.0 * rise
