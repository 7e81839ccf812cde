"""Rotor mixing of the (x)-configuration Crazyflie, (2.3)-(2.9) (SPEC §1.2).

Rotor i sits at: M1 (+x,-y) front-right, M2 (-x,-y) rear-right, M3 (-x,+y) rear-left,
M4 (+x,+y) front-left, with body x forward, y left, z up. Reaction torques alternate
τ_ri = (-1)^i b Ω_i² (2.5).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from groundstation.control.vehicle.params import CrazyflieParams

#: Sign pattern of (2.9a): rows [T_th, τ_x, τ_y, τ_z], columns rotors 1..4. Each row is scaled by
#: :func:`mixer_row_scale` (k_l, k_l l/√2, k_l l/√2, b).
MIXER_SIGNS = np.array(
    [
        [1.0, 1.0, 1.0, 1.0],
        [-1.0, -1.0, 1.0, 1.0],
        [-1.0, 1.0, 1.0, -1.0],
        [-1.0, 1.0, -1.0, 1.0],
    ]
)


def mixer_row_scale(params: CrazyflieParams) -> NDArray[np.float64]:
    """Row scales of M: ``[k_l, k_l l/√2, k_l l/√2, b]`` (2.9a)."""
    arm = params.k_l * params.arm_length / math.sqrt(2.0)
    return np.array([params.k_l, arm, arm, params.b])


def mixer_matrix(params: CrazyflieParams) -> NDArray[np.float64]:
    """M of (2.9a): ``[T_th; τ_B] = M Ω²`` with T_th [N], τ_B [N·m], Ω² [(rad/s)²]."""
    return MIXER_SIGNS * mixer_row_scale(params)[:, None]


def mixer_inverse(params: CrazyflieParams) -> NDArray[np.float64]:
    """M⁻¹ of (2.9b), computed numerically from (2.9a) (the printed row 3 has a sign typo [A-3])."""
    return np.linalg.inv(mixer_matrix(params))


def thrust_and_torque(params: CrazyflieParams, rotor_speed: ArrayLike) -> NDArray[np.float64]:
    """``[T_th, τ_x, τ_y, τ_z]`` (2.4), (2.6) for rotor speeds Ω [rad/s], shape [..., 4]."""
    omega = np.asarray(rotor_speed, dtype=np.float64)
    return (omega * omega) @ mixer_matrix(params).T


def allocate_rotor_speeds(params: CrazyflieParams, thrust: ArrayLike, torque: ArrayLike,
                          max_rotor_speed: float | None = None) -> NDArray[np.float64]:
    """Rotor speeds Ω [rad/s] for a total thrust [N] and body torque [N·m] through M⁻¹ (2.8).

    Negative Ω² are clipped to 0 because the Crazyflie cannot reverse its motors, and Ω is clipped
    at ``max_rotor_speed`` (default: the steady state at full duty), SPEC §1.2 [D].
    """
    thrust = np.asarray(thrust, dtype=np.float64)
    torque = np.asarray(torque, dtype=np.float64)
    wrench = np.concatenate((thrust[..., None], torque), axis=-1)
    omega_sq = wrench @ mixer_inverse(params).T
    omega_max = params.max_rotor_speed if max_rotor_speed is None else max_rotor_speed
    return np.sqrt(np.clip(omega_sq, 0.0, omega_max * omega_max))
