"""Scalar-first Hamilton quaternions, as in the thesis (SPEC §0.2).

A quaternion is an array ``[..., 4]`` holding ``[q0, qx, qy, qz]`` (scalar FIRST). Every function
broadcasts over leading axes. Unit quaternions represent rotations; ``q_GB`` rotates body vectors
into the global frame: ``v_G = R{q_GB} v_B`` (2.14).

Conventions fixed here and nowhere else:

* Hamilton product (SPEC §0.2): ``q ⊗ p = [q0 p0 - qv·pv,  q0 pv + p0 qv + qv × pv]``.
* ``R{q} = (q0² - qv·qv) I + 2 qv qvᵀ + 2 q0 [qv]×`` (the thesis's (C.23), reconstructed).
* ``Exp(φ) = [cos(|φ|/2), sin(|φ|/2) φ/|φ|]`` maps a rotation vector [rad] to a unit quaternion,
  used as ``q_δ = e^{δθ/2}`` in (4.8); ``Log`` is its inverse, returning the vector of the
  shortest rotation (angle in [0, π]).
* Euler angles are ZYX (yaw-pitch-roll), ``q = q_z(ψ) ⊗ q_y(θ) ⊗ q_x(φ)`` [A-20].

scipy's ``Rotation`` and Rerun are scalar-LAST; convert only where they are called, with
:func:`to_xyzw` / :func:`from_xyzw`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: Below this rotation angle [rad] the series forms of Exp/Log are used (their error is ~θ⁴/1920).
_SMALL_ANGLE = 1e-6


def _as_quat(q: ArrayLike) -> FloatArray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise ValueError(f"quaternion must have a last axis of length 4, got shape {q.shape}")
    return q


def _as_vec3(v: ArrayLike, what: str = "vector") -> FloatArray:
    v = np.asarray(v, dtype=np.float64)
    if v.shape[-1:] != (3,):
        raise ValueError(f"{what} must have a last axis of length 3, got shape {v.shape}")
    return v


def identity(shape: tuple[int, ...] = ()) -> FloatArray:
    """Identity rotation ``[1, 0, 0, 0]`` broadcast to ``shape + (4,)``."""
    q = np.zeros((*shape, 4))
    q[..., 0] = 1.0
    return q


def skew(v: ArrayLike) -> FloatArray:
    """Skew-symmetric matrix ``[v]×`` (SPEC §0.2), so that ``[v]× w = v × w``. Shape ``[..., 3, 3]``."""
    v = _as_vec3(v)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = np.zeros_like(x)
    return np.stack(
        (
            np.stack((zero, -z, y), axis=-1),
            np.stack((z, zero, -x), axis=-1),
            np.stack((-y, x, zero), axis=-1),
        ),
        axis=-2,
    )


def multiply(q: ArrayLike, p: ArrayLike) -> FloatArray:
    """Hamilton product ``q ⊗ p`` (SPEC §0.2). Composition: ``q_AC = q_AB ⊗ q_BC``."""
    q = _as_quat(q)
    p = _as_quat(p)
    q0, q1, q2, q3 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    p0, p1, p2, p3 = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    return np.stack(
        (
            q0 * p0 - q1 * p1 - q2 * p2 - q3 * p3,
            q0 * p1 + q1 * p0 + q2 * p3 - q3 * p2,
            q0 * p2 - q1 * p3 + q2 * p0 + q3 * p1,
            q0 * p3 + q1 * p2 - q2 * p1 + q3 * p0,
        ),
        axis=-1,
    )


def conjugate(q: ArrayLike) -> FloatArray:
    """``q* = [q0, -qv]``; the inverse of a unit quaternion."""
    q = _as_quat(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def norm(q: ArrayLike) -> FloatArray:
    """Euclidean norm ``|q|`` over the last axis."""
    return np.linalg.norm(_as_quat(q), axis=-1)


def inverse(q: ArrayLike) -> FloatArray:
    """``q⁻¹ = q* / |q|²`` for any non-zero quaternion."""
    q = _as_quat(q)
    n2 = np.sum(q * q, axis=-1, keepdims=True)
    if (n2 == 0.0).any():
        raise ValueError("the zero quaternion has no inverse")
    return conjugate(q) / n2


def normalize(q: ArrayLike) -> FloatArray:
    """Scale ``q`` to unit norm. Raises on a zero or non-finite quaternion."""
    q = _as_quat(q)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.isfinite(n).all() or (n == 0.0).any():
        raise ValueError("cannot normalise a zero or non-finite quaternion")
    return q / n


def canonical(q: ArrayLike) -> FloatArray:
    """Return ``q`` or ``-q`` (the same rotation) with a non-negative scalar part."""
    q = _as_quat(q)
    return np.where(q[..., :1] < 0.0, -q, q)


def to_rotation_matrix(q: ArrayLike) -> FloatArray:
    """Rotation matrix ``R{q}`` [..., 3, 3] of a unit quaternion (C.23): ``v_G = R{q_GB} v_B``."""
    q = _as_quat(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    ww, xx, yy, zz = w * w, x * x, y * y, z * z
    wx, wy, wz = w * x, w * y, w * z
    xy, xz, yz = x * y, x * z, y * z
    return np.stack(
        (
            np.stack((ww + xx - yy - zz, 2 * (xy - wz), 2 * (xz + wy)), axis=-1),
            np.stack((2 * (xy + wz), ww - xx + yy - zz, 2 * (yz - wx)), axis=-1),
            np.stack((2 * (xz - wy), 2 * (yz + wx), ww - xx - yy + zz), axis=-1),
        ),
        axis=-2,
    )


def from_rotation_matrix(R: ArrayLike) -> FloatArray:
    """Unit quaternion (scalar >= 0) of a rotation matrix, by Shepperd's method (stable near 180°)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrix must have shape [..., 3, 3], got {R.shape}")
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    trace = m00 + m11 + m22
    # Four candidate formulas; each is well conditioned when its pivot is the largest.
    cands = np.stack(
        (
            np.stack((1 + trace, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                      R[..., 1, 0] - R[..., 0, 1]), axis=-1),
            np.stack((R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22,
                      R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]), axis=-1),
            np.stack((R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0],
                      1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1]), axis=-1),
            np.stack((R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0],
                      R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22), axis=-1),
        ),
        axis=-2,
    )
    pivots = np.stack((trace, m00, m11, m22), axis=-1)
    best = np.argmax(pivots, axis=-1)
    q = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    return canonical(normalize(q))


def rotate(q: ArrayLike, v: ArrayLike) -> FloatArray:
    """Rotate vectors: ``[0; v'] = q ⊗ [0; v] ⊗ q*`` (2.14), i.e. ``v' = R{q} v``."""
    q = _as_quat(q)
    v = _as_vec3(v)
    qv = q[..., 1:]
    t = 2.0 * np.cross(qv, v)
    return v + q[..., :1] * t + np.cross(qv, t)


def rotate_inverse(q: ArrayLike, v: ArrayLike) -> FloatArray:
    """``R{q}ᵀ v``: express a global vector in the body frame of ``q_GB``."""
    return rotate(conjugate(q), v)


def exp(q: ArrayLike) -> FloatArray:
    """Quaternion exponential ``e^q = e^{q0} [cos|qv|, sin|qv| qv/|qv|]`` (general, not only pure)."""
    q = _as_quat(q)
    qv = q[..., 1:]
    a = np.linalg.norm(qv, axis=-1, keepdims=True)
    safe = np.where(a < _SMALL_ANGLE, 1.0, a)
    sinc = np.where(a < _SMALL_ANGLE, 1.0 - a * a / 6.0, np.sin(safe) / safe)
    return np.exp(q[..., :1]) * np.concatenate((np.cos(a), sinc * qv), axis=-1)


def log(q: ArrayLike) -> FloatArray:
    """Quaternion logarithm ``log q = [ln|q|, atan2(|qv|, q0) qv/|qv|]`` (principal branch)."""
    q = _as_quat(q)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if (n == 0.0).any():
        raise ValueError("the zero quaternion has no logarithm")
    qv = q[..., 1:]
    a = np.linalg.norm(qv, axis=-1, keepdims=True)
    theta = np.arctan2(a, q[..., :1])
    safe = np.where(a == 0.0, 1.0, a)
    scale = np.where(a == 0.0, 1.0 / n, theta / safe)
    return np.concatenate((np.log(n), scale * qv), axis=-1)


def from_rotation_vector(phi: ArrayLike) -> FloatArray:
    """``Exp(φ)``: unit quaternion of the rotation by ``|φ|`` rad about ``φ/|φ|`` (SPEC §0.2).

    Near zero the limit ``[1, φ/2]`` is used (normalised), as the thesis's ``e^{δθ/2}`` in (4.8).
    """
    phi = _as_vec3(phi, "rotation vector")
    angle = np.linalg.norm(phi, axis=-1, keepdims=True)
    half = 0.5 * angle
    safe = np.where(angle < _SMALL_ANGLE, 1.0, angle)
    # sin(θ/2)/θ with its series near zero: 1/2 - θ²/48.
    k = np.where(angle < _SMALL_ANGLE, 0.5 - angle * angle / 48.0, np.sin(half) / safe)
    return np.concatenate((np.cos(half), k * phi), axis=-1)


def to_rotation_vector(q: ArrayLike) -> FloatArray:
    """``Log(q)``: rotation vector [rad] of the shortest rotation equal to unit ``q`` (|φ| <= π).

    ``q`` and ``-q`` give the same vector.
    """
    q = canonical(_as_quat(q))
    qv = q[..., 1:]
    s = np.linalg.norm(qv, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    safe = np.where(s < _SMALL_ANGLE, 1.0, s)
    k = np.where(s < _SMALL_ANGLE, 2.0 / np.maximum(q[..., :1], _SMALL_ANGLE), angle / safe)
    return k * qv


def angle(q: ArrayLike) -> FloatArray:
    """Rotation angle [rad] in [0, π] of unit ``q`` (sign of ``q`` ignored)."""
    q = _as_quat(q)
    return 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0]))


def angle_between(q: ArrayLike, p: ArrayLike) -> FloatArray:
    """Angle [rad] of the rotation taking ``p`` to ``q`` (the geodesic distance on SO(3))."""
    return angle(multiply(conjugate(p), q))


def from_axis_angle(axis: ArrayLike, angle_rad: ArrayLike) -> FloatArray:
    """Unit quaternion of a rotation by ``angle_rad`` about ``axis`` (normalised here)."""
    axis = _as_vec3(axis, "axis")
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    if (n == 0.0).any():
        raise ValueError("rotation axis must be non-zero")
    half = 0.5 * np.asarray(angle_rad, dtype=np.float64)[..., None]
    return np.concatenate((np.cos(half), np.sin(half) * axis / n), axis=-1)


def from_euler_zyx(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> FloatArray:
    """``q = q_z(yaw) ⊗ q_y(pitch) ⊗ q_x(roll)`` [A-20]; angles in rad, ZYX intrinsic."""
    r = 0.5 * np.asarray(roll, dtype=np.float64)
    p = 0.5 * np.asarray(pitch, dtype=np.float64)
    y = 0.5 * np.asarray(yaw, dtype=np.float64)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.stack(
        (
            cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr,
        ),
        axis=-1,
    )


def to_euler_zyx(q: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Roll, pitch, yaw [rad] (ZYX) of unit ``q``; pitch in [-π/2, π/2], roll and yaw in (-π, π]."""
    q = _as_quat(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - x * z), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def yaw_of(q: ArrayLike) -> FloatArray:
    """ZYX yaw [rad] of unit ``q``."""
    return to_euler_zyx(q)[2]


def yaw_of_unit(q: Sequence[float]) -> float:
    """ZYX yaw [rad] of one unit ``q`` = (w, x, y, z), in plain floats: :func:`yaw_of` without numpy's
    per-call cost, for a pose at a time (the control loop, the mocap monitor)."""
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def world_z_of_unit(q: Sequence[float], v_body: Sequence[float]) -> float:
    """(R(q) v_b)_z, the world z of a body vector, for one unit ``q`` = (w, x, y, z) body → world, in plain
    floats (:func:`rotate` without numpy's per-call cost: the 100 Hz IMU path)."""
    w, x, y, z = q
    return (2.0 * (x * z - w * y) * v_body[0] + 2.0 * (y * z + w * x) * v_body[1]
            + (1.0 - 2.0 * (x * x + y * y)) * v_body[2])


def integrate_body_rate_unit(q: Sequence[float], omega_body: Sequence[float],
                             dt: float) -> tuple[float, float, float, float]:
    """q ⊗ exp(ω dt / 2) for one unit ``q`` and the body rate ω [rad/s] held over ``dt`` [s], renormalised,
    in plain floats (the 100 Hz IMU path)."""
    wx, wy, wz = omega_body[0] * dt, omega_body[1] * dt, omega_body[2] * dt
    angle = math.sqrt(wx * wx + wy * wy + wz * wz)
    if angle < 1e-12:
        return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
    s = math.sin(0.5 * angle) / angle
    dw, dx, dy, dz = math.cos(0.5 * angle), wx * s, wy * s, wz * s
    w, x, y, z = q
    r = (w * dw - x * dx - y * dy - z * dz, w * dx + x * dw + y * dz - z * dy,
         w * dy - x * dz + y * dw + z * dx, w * dz + x * dy - y * dx + z * dw)
    n = math.sqrt(sum(c * c for c in r))
    return (r[0] / n, r[1] / n, r[2] / n, r[3] / n)


def shortest_arc(a: ArrayLike, b: ArrayLike, antiparallel_axis: ArrayLike = (1.0, 0.0, 0.0)) -> FloatArray:
    """Unit quaternion of the smallest rotation taking direction ``a`` onto direction ``b``.

    This is the thesis's (3.10) generalised to vectors of any length:
    ``q_s = [|a||b| + a·b, a × b]``, ``q = q_s/|q_s|``. When ``a`` and ``b`` are antiparallel
    ``q_s`` vanishes and the rotation axis is not unique; then the 180° rotation about the part of
    ``antiparallel_axis`` perpendicular to ``a`` is returned (the thesis's Appendix D is absent, see
    [A-11]). Zero vectors raise.
    """
    a = _as_vec3(a)
    b = _as_vec3(b)
    na = np.linalg.norm(a, axis=-1, keepdims=True)
    nb = np.linalg.norm(b, axis=-1, keepdims=True)
    if (na == 0.0).any() or (nb == 0.0).any():
        raise ValueError("shortest_arc needs non-zero vectors")
    qs = np.concatenate((na * nb + np.sum(a * b, axis=-1, keepdims=True), np.cross(a, b)), axis=-1)
    qn = np.linalg.norm(qs, axis=-1, keepdims=True)
    degenerate = qn <= 1e-12 * (na * nb)
    if degenerate.any():
        ua = a / na
        axis = np.broadcast_to(np.asarray(antiparallel_axis, dtype=np.float64), ua.shape)
        perp = axis - np.sum(axis * ua, axis=-1, keepdims=True) * ua
        # If the preferred axis is itself parallel to a, any other perpendicular axis will do.
        alt = np.cross(ua, np.array([0.0, 1.0, 0.0]))
        alt = np.where(np.linalg.norm(alt, axis=-1, keepdims=True) < 1e-6,
                       np.cross(ua, np.array([0.0, 0.0, 1.0])), alt)
        perp = np.where(np.linalg.norm(perp, axis=-1, keepdims=True) < 1e-6, alt, perp)
        perp = perp / np.linalg.norm(perp, axis=-1, keepdims=True)
        flip = np.concatenate((np.zeros_like(na), perp), axis=-1)
        qs = np.where(degenerate, flip, qs)
        qn = np.where(degenerate, 1.0, qn)
    return qs / qn


def to_xyzw(q: ArrayLike) -> FloatArray:
    """Scalar-first ``[w, x, y, z]`` to scalar-last ``[x, y, z, w]`` (scipy, Rerun, NatNet)."""
    q = _as_quat(q)
    return np.concatenate((q[..., 1:], q[..., :1]), axis=-1)


def from_xyzw(q_xyzw: ArrayLike) -> FloatArray:
    """Scalar-last ``[x, y, z, w]`` to this module's scalar-first ``[w, x, y, z]``."""
    q = _as_quat(q_xyzw)
    return np.concatenate((q[..., 3:], q[..., :3]), axis=-1)


def kinematics(q: ArrayLike, omega_body: ArrayLike) -> FloatArray:
    """``q̇ = ½ q ⊗ [0; ω_B]`` (2.21), with ``ω_B`` [rad/s] in the body frame."""
    w = _as_vec3(omega_body, "angular velocity")
    return 0.5 * multiply(q, np.concatenate((np.zeros((*w.shape[:-1], 1)), w), axis=-1))
