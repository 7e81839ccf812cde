"""Mixing matrix (2.8)-(2.9) of the (x)-configuration Crazyflie."""

import math

import numpy as np

from groundstation.control.vehicle.mixer import (
    allocate_rotor_speeds,
    mixer_inverse,
    mixer_matrix,
    thrust_and_torque,
)
from groundstation.control.vehicle.params import CRAZYFLIE_2_0 as P


def test_inverse_matches_the_printed_2_9b_with_the_row_3_sign_corrected():
    kl, b, arm = P.k_l, P.b, P.arm_length
    s = math.sqrt(2.0)
    printed = np.array([
        [1 / (4 * kl), -s / (4 * kl * arm), -s / (4 * kl * arm), -1 / (4 * b)],
        [1 / (4 * kl), -s / (4 * kl * arm), s / (4 * kl * arm), 1 / (4 * b)],
        [1 / (4 * kl), s / (4 * kl * arm), s / (4 * kl * arm), -1 / (4 * b)],  # [A-3]: -1/(4b)
        [1 / (4 * kl), s / (4 * kl * arm), -s / (4 * kl * arm), 1 / (4 * b)],
    ])
    np.testing.assert_allclose(mixer_inverse(P), printed, rtol=1e-12)
    np.testing.assert_allclose(mixer_matrix(P) @ mixer_inverse(P), np.eye(4), atol=1e-9)
    assert math.isclose(np.linalg.det(mixer_matrix(P)), -8 * b * kl ** 3 * arm ** 2, rel_tol=1e-9)


def test_rotor_positions_follow_from_the_torque_signs():
    # τ = r × f with f = k_l Ω² ẑ: rotor 1 at (+x, -y) gives τ_x < 0 and τ_y < 0.
    arm = P.arm_length / math.sqrt(2.0)
    positions = np.array([[arm, -arm, 0], [-arm, -arm, 0], [-arm, arm, 0], [arm, arm, 0]])
    for i in range(4):
        omega = np.zeros(4)
        omega[i] = 1000.0
        wrench = thrust_and_torque(P, omega)
        expected = np.cross(positions[i], [0.0, 0.0, P.k_l * 1e6])
        np.testing.assert_allclose(wrench[1:3], expected[:2], rtol=1e-12)
        assert wrench[3] == (-1) ** (i + 1) * P.b * 1e6  # (2.5)


def test_allocation_round_trips_and_clips():
    wrench = np.array([0.3, 1e-4, -2e-4, 1e-6])
    omega = allocate_rotor_speeds(P, wrench[0], wrench[1:])
    np.testing.assert_allclose(thrust_and_torque(P, omega), wrench, rtol=1e-9)
    # A torque the rotors cannot produce: no negative Ω², no speed above Ω_max.
    omega = allocate_rotor_speeds(P, 0.05, np.array([5e-3, 0.0, 0.0]))
    assert omega.min() == 0.0
    omega = allocate_rotor_speeds(P, 5.0, np.zeros(3))
    np.testing.assert_allclose(omega, P.max_rotor_speed)
