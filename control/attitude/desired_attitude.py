"""Desired attitude and thrust magnitude from a world-frame thrust vector, (3.4)-(3.10) plus yaw.

The thesis's (3.10) gives the minimal (tilt-only) rotation taking ``T_Bm = [0, 0, T_th]`` onto
``T_Gm``; its yaw is not commanded independently (SPEC §2.2 [D]). Here it is composed with a
desired yaw ψ:

    q_yaw = q_z(ψ),   t' = R{q_yaw}ᵀ t,   q_tilt = (3.10) taking ẑ onto t',   q_d = q_yaw ⊗ q_tilt,

so ``R{q_d} ẑ = R{q_yaw} t'/|t'| = t/|t|`` and the heading is ψ in the swing-twist sense: ``q_d``
is a twist by ψ about the body z axis followed by a swing about a horizontal axis
(``q_yaw* ⊗ q_d`` has a zero z component). The ZYX Euler yaw of this ``q_d`` differs from ψ by
a term of second order in the tilt (worst azimuth: about 1° at 15° tilt, 5.7° at 35°). For firmware set-points
given as ZYX roll/pitch/yaw, use ``convention="euler_zyx"``: ``q_d = q_z(ψ) ⊗ q_y(θ) ⊗ q_x(φ)``
with ``θ = atan2(t'_x, t'_z)``, ``φ = atan2(-t'_y, √(t'_x² + t'_z²))``, which also puts ẑ on ``t/|t|``
and has ZYX yaw exactly ψ [A-20].

Degenerate thrust (Appendix D absent, [A-11]). The Crazyflie cannot reverse its thrust, so when
the demanded vector has ``t_z <= 0`` (level, downward or antiparallel to ``T_Bm``) or a norm below
:data:`MIN_THRUST_N`, the rule is: stay LEVEL at the desired yaw (``q_d = q_z(ψ)``) with ZERO thrust.
Flipping over to push down, or tilting 90°, is never commanded; the vehicle falls level instead.
The position controllers limit the tilt and keep ``t_z >= min_thrust``, so this case is reached
only by commands from elsewhere. Non-finite input raises ValueError.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from groundstation.control.math import quaternion as quat

FloatArray = NDArray[np.float64]

#: Below this thrust norm [N] the direction is meaningless; the degenerate rule applies.
MIN_THRUST_N = 1e-9

_EZ = np.array([0.0, 0.0, 1.0])


def desired_attitude(thrust_vector_world: ArrayLike, yaw_rad: float,
                     convention: str = "twist") -> tuple[FloatArray, float]:
    """Desired attitude ``q_GBd`` (scalar-first wxyz, unit) and thrust magnitude ``|t|`` [N or the
    caller's unit] for a world-frame thrust vector ``t`` and a desired yaw [rad].

    ``convention="twist"`` (default): ``q_yaw ⊗ q_tilt`` with ``q_tilt`` from (3.10)
    (:func:`groundstation.control.math.quaternion.shortest_arc`). ``"euler_zyx"``: the rotation with ZYX yaw
    exactly ψ.
    Both satisfy ``R{q_d} ẑ = t/|t|``. Degenerate thrust (``t_z <= 0`` or ``|t| < MIN_THRUST_N``):
    ``(q_z(ψ), 0.0)`` [A-11].
    """
    if convention not in ("twist", "euler_zyx"):
        raise ValueError(f"convention must be 'twist' or 'euler_zyx', got {convention!r}")
    t = np.asarray(thrust_vector_world, dtype=np.float64)
    if t.shape != (3,):
        raise ValueError(f"thrust_vector_world must have shape (3,), got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"thrust_vector_world must be finite, got {t.tolist()}")
    if not math.isfinite(yaw_rad):
        raise ValueError(f"yaw_rad must be finite, got {yaw_rad!r}")
    q_yaw = quat.from_axis_angle(_EZ, yaw_rad)
    magnitude = float(np.linalg.norm(t))
    if t[2] <= 0.0 or magnitude < MIN_THRUST_N:
        return q_yaw, 0.0                                          # level, zero thrust
    t_yaw = quat.rotate_inverse(q_yaw, t)                          # t' = R{q_yaw}ᵀ t
    if convention == "twist":
        q_tilt = quat.shortest_arc(_EZ, t_yaw)                     # (3.4)-(3.10)
        q_d = quat.multiply(q_yaw, q_tilt)
    else:
        pitch = math.atan2(t_yaw[0], t_yaw[2])
        roll = math.atan2(-t_yaw[1], math.hypot(t_yaw[0], t_yaw[2]))
        q_d = quat.from_euler_zyx(roll, pitch, yaw_rad)
    return quat.canonical(quat.normalize(q_d)), magnitude


def attitude_to_roll_pitch(q_d: ArrayLike) -> tuple[float, float]:
    """ZYX (right-handed, ``q = q_z(ψ) ⊗ q_y(θ) ⊗ q_x(φ)`` [A-20]) roll φ and pitch θ [rad] of a unit
    quaternion. Pair them with ``quaternion.yaw_of(q_d)`` (not the requested ψ, see the module note)
    to reproduce ``q_d`` exactly."""
    roll, pitch, _ = quat.to_euler_zyx(quat.normalize(q_d))
    return float(roll), float(pitch)
