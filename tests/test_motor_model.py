"""The motor input map and (2.35) against Bitcraze's measured static thrust (SPEC §4.2)."""

import numpy as np
import pytest

from control.motor_model import (
    MotorInputMap,
    duty_for_rotor_speed,
    static_thrust_grams,
    zoh_discretization,
)
from control.params import BITCRAZE_THRUST_TABLE
from control.params import CRAZYFLIE_2_0 as P
from control.quadrotor_fleet import QuadrotorFleet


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
