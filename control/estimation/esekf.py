"""IMU-driven error-state extended Kalman filter (ESEKF) of the thesis's chapter 4 (SPEC §3).

The IMU drives the prediction: the nominal state ``[P_G, V_G, q_GB, a_b, ω_b]`` is propagated with
(4.17) from each gyro/accelerometer sample, and the 15-dimensional deviation covariance with
(4.19)-(4.20). Motion-capture position (4.4), and optionally attitude, correct it with (4.21)-(4.28)
in the executable form of Algorithm 1 recommended by [A-25].

Conventions and decisions (SPEC §3 and §8):

* Quaternions are scalar-first Hamilton ``[w, x, y, z]`` (``groundstation.control.math.quaternion``);
``q_GB`` rotates
  body vectors into the global frame (z up).
* Deviation order (4.18): ``[δP (0:3), δV (3:6), δθ (6:9), δa_b (9:12), δω_b (12:15)]``; the attitude
  error is local (right) perturbation ``q_t = q_n ⊗ Exp(δθ)`` (Table 4.1).
* [A-19] ``specific_force_model=True`` (default): the accelerometer measures specific force, and
  ``a_tG = R(a_m - a_b) - g ẑ`` in both the position and velocity rows of (4.17). ``False`` uses (4.10)
  as printed (the accelerometer measures kinematic acceleration, simulation only). ``F`` is the same.
* [A-23] attitude row of ``F`` (4.19a): ``R{(ω_m - ω_b) Ts}ᵀ`` and ``-Ts I``. The position row is kept as
  printed (no ``Ts²/2`` coupling terms).
* [A-24] ``Q = Ts blkdiag(0, Σ_aw, Σ_ωw, Σ_ba, Σ_bω)`` in the deviation order with the unit-block
  ``E`` (4.19b). With Σ read as continuous-time power spectral densities (noise density squared),
  this is exactly the first-order discretisation: e.g. the angle error of one step has variance
  ``σ_g² Ts``. No extra ``Ts²`` factor is applied.
* [A-22] measurement noise: (4.13) scales ``Σ_meas`` by ``Ts``, which [A-22] leaves as tuning. Here
  the measurement covariance is simply ``diag(std²)`` of one mocap sample (std in metres / radians).
* No reset Jacobian after injection (4.27)-(4.28), as in the thesis.
* The attitude measurement (mocap pose, beyond the thesis) uses the local residual
  ``δθ_m = Log(q_n* ⊗ q_m)`` with ``H = [0 0 I 0 0]``; ``Log`` takes the shortest rotation, so ``q_m``
  and ``-q_m`` give the same residual.

Time handling. ``predict(t, ω_m, a_m)`` moves the state from its time to ``t`` holding the sample
constant over the interval (the ``u(k)`` of (4.17) that takes ``k`` to ``k+1``). A measurement is
applied to the latest state whose time is <= its timestamp (the "nearest earlier" state, no
extrapolation). A measurement older than the latest IMU time is *late*: the filter restores the
snapshot at its time from a short event log (``history_s``), applies it there and re-runs every
later event (IMU samples and measurements) in time order, so a late measurement gives the same
result as one that arrived in order. One older than the log is dropped and counted.

Health. Bad input is refused and leaves the state untouched: non-finite or mis-shaped samples,
non-increasing IMU timestamps, a zero quaternion. An IMU gap longer than ``max_gap_s`` is not
integrated: the time jumps, the position/velocity/attitude covariance is reset to its initial value
and the event log is cleared. An update after which the covariance fails a Cholesky factorisation
is rolled back. Each of these sets ``healthy=False`` with a ``reason``; the next accepted
measurement update sets ``healthy`` back to True. Gate rejections are normal operation: they are
counted (:meth:`Esekf.stats`) but do not change the health flag. The module is pure: no I/O, no
clock; every timestamp is passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from groundstation.control.math import quaternion as quat
from groundstation.control.vehicle.params import GRAVITY

FloatArray = NDArray[np.float64]

_DEG = math.pi / 180.0
_MICRO_G = 1e-6 * GRAVITY

#: Indices of the deviation blocks (4.18).
def _qmul(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product of two single quaternions on floats (the same formula as
    groundstation.control.math.quaternion.multiply, without its broadcasting overhead)."""
    a0, a1, a2, a3 = float(a[0]), float(a[1]), float(a[2]), float(a[3])
    b0, b1, b2, b3 = float(b[0]), float(b[1]), float(b[2]), float(b[3])
    return np.array((a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3, a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
                     a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1, a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0))


def _qexp(phi: FloatArray) -> FloatArray:
    """Exp of a rotation vector (SPEC §0.2), single vector on floats."""
    x, y, z = float(phi[0]), float(phi[1]), float(phi[2])
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-6:
        k = 0.5 - angle * angle / 48.0
        c = math.cos(0.5 * angle)
    else:
        k = math.sin(0.5 * angle) / angle
        c = math.cos(0.5 * angle)
    return np.array((c, k * x, k * y, k * z))


def _qnormalize(q: FloatArray) -> FloatArray:
    return q / math.sqrt(float(q @ q))


def _qrotmat(q: FloatArray) -> FloatArray:
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    return np.array(((w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)),
                     (2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)),
                     (2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z)))


def _skew(v: FloatArray) -> FloatArray:
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return np.array(((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0)))


def _mahalanobis3(S: FloatArray, r: FloatArray) -> float:
    """rᵀ S⁻¹ r for a symmetric positive-definite 3x3 S, by cofactors on floats."""
    a, b, c = float(S[0, 0]), float(S[0, 1]), float(S[0, 2])
    d, e, f = float(S[1, 1]), float(S[1, 2]), float(S[2, 2])
    x, y, z = float(r[0]), float(r[1]), float(r[2])
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * c00 + b * c01 + c * c02
    if not det > 0.0:
        return math.inf
    return (x * (c00 * x + c01 * y + c02 * z) + y * (c01 * x + c11 * y + c12 * z)
            + z * (c02 * x + c12 * y + c22 * z)) / det


def _qlog_rel(q: FloatArray, qm: FloatArray) -> FloatArray:
    """Log(q* ⊗ qm) on floats: the rotation vector taking q to qm, shortest (sign-free)."""
    w0, x0, y0, z0 = float(q[0]), -float(q[1]), -float(q[2]), -float(q[3])
    b0, b1, b2, b3 = float(qm[0]), float(qm[1]), float(qm[2]), float(qm[3])
    w = w0 * b0 - x0 * b1 - y0 * b2 - z0 * b3
    x = w0 * b1 + x0 * b0 + y0 * b3 - z0 * b2
    y = w0 * b2 - x0 * b3 + y0 * b0 + z0 * b1
    z = w0 * b3 + x0 * b2 - y0 * b1 + z0 * b0
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    k = 2.0 / max(w, 1e-06) if s < 1e-06 else 2.0 * math.atan2(s, w) / s
    return np.array((k * x, k * y, k * z))


P_IDX = slice(0, 3)
V_IDX = slice(3, 6)
TH_IDX = slice(6, 9)
AB_IDX = slice(9, 12)
WB_IDX = slice(12, 15)
_I3 = np.eye(3)
_DIAG = np.diag_indices(15)
_POS_SEL = np.arange(0, 3)
_POSE_SEL = np.array([0, 1, 2, 6, 7, 8])
_POS_IX = np.ix_(_POS_SEL, _POS_SEL)
_POSE_IX = np.ix_(_POSE_SEL, _POSE_SEL)

#: chi-square 99.9 % quantile for 3 degrees of freedom (the default gate of both measurement blocks).
CHI2_3DOF_999 = 16.266
CHI2_1DOF_999 = 10.828
"""99.9 % point of the chi-square distribution with 1 degree of freedom (barometer gate)."""


@dataclass(frozen=True)
class EsekfNoise:
    """Noise of the IMU model (4.1)-(4.2), (4.9) and of the mocap measurements (4.4).

    Appendix K (the thesis's sensor covariances) is absent, so the IMU numbers are those of a
    BMI088-class IMU (the Crazyflie 2.1's; the 2.0's MPU-9250 is of the same order). Densities are
    per axis; ``Σ = density² I`` is used as a continuous-time PSD, ``Q = Ts Σ`` [A-24].
    """

    gyro_noise_density: float = 0.014 * _DEG
    """Gyro white noise ω_w (4.2) [rad/s/√Hz]: BMI088 datasheet rate noise density 0.014 °/s/√Hz."""
    accel_noise_density: float = 175.0 * _MICRO_G
    """Accelerometer white noise a_w (4.1) [m/s²/√Hz]: BMI088 datasheet 175 µg/√Hz (≈1.7e-3)."""
    gyro_bias_random_walk: float = 1e-4
    """Gyro bias random walk ω_bw (4.9) [rad/s/√s]. Not in a datasheet; a small value typical of
    MEMS gyros (≈0.35 °/s per hour^½) that still lets the filter track slow thermal drift. The thesis's
    0.001 (4.30) is for its sinusoidal test biases (4.29)."""
    accel_bias_random_walk: float = 1e-3
    """Accelerometer bias random walk a_bw (4.9) [m/s²/√s]; small, chosen as for the gyro."""
    position_std: float = 0.5e-3
    """Mocap position noise P_w (4.4), one sample [m]: OptiTrack, ≈0.5 mm (Appendix M.3 absent)."""
    attitude_std: float = 0.005
    """Mocap attitude noise, one sample, per axis of the local rotation vector [rad] (≈0.3°)."""

    def __post_init__(self) -> None:
        for name in ("gyro_noise_density", "accel_noise_density", "gyro_bias_random_walk",
                     "accel_bias_random_walk", "position_std", "attitude_std"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"EsekfNoise.{name} must be finite and > 0, got {value!r}")

    def process_psd(self) -> FloatArray:
        """Diagonal (15,) of ``blkdiag(0, Σ_aw, Σ_ωw, Σ_ba, Σ_bω)`` in the deviation order [A-24]."""
        return np.concatenate((
            np.zeros(3),
            np.full(3, self.accel_noise_density ** 2),
            np.full(3, self.gyro_noise_density ** 2),
            np.full(3, self.accel_bias_random_walk ** 2),
            np.full(3, self.gyro_bias_random_walk ** 2),
        ))


#: Default initial standard deviations (diagonal of C_0) in the deviation order: position 1 cm
#: (mocap-initialised), velocity 0.1 m/s, attitude 0.05 rad (≈3°), accel bias 0.2 m/s², gyro bias
#: 0.05 rad/s (≈3 °/s, generous for a MEMS gyro at power-up).
DEFAULT_INITIAL_STD = np.concatenate((
    np.full(3, 0.01), np.full(3, 0.1), np.full(3, 0.05), np.full(3, 0.2), np.full(3, 0.05),
))


@dataclass(frozen=True)
class EsekfState:
    """Snapshot of the filter: nominal state (Table 4.1) and deviation covariance C (4.20b)."""

    time: float
    """Time of the state [s] (the last IMU sample's, or the initialisation time)."""
    position: FloatArray
    """P_G (3,) [m]."""
    velocity: FloatArray
    """V_G (3,) [m/s]."""
    quaternion: FloatArray
    """q_GB (4,), scalar first [w, x, y, z], unit."""
    gyro_bias: FloatArray
    """ω_b (3,) [rad/s]."""
    accel_bias: FloatArray
    """a_b (3,) [m/s²]."""
    covariance: FloatArray
    """C (15, 15) in the deviation order [δP, δV, δθ, δa_b, δω_b] (4.18)."""
    healthy: bool
    """False after a fault (see the module doc) until the next accepted measurement update."""
    reason: str
    """Why the filter is (or was last) unhealthy; empty when it never was."""


# A snapshot of the mutable nominal state: (t, p, v, q, a_b, ω_b, C). The arrays are never
# modified in place, so a snapshot can share them.
_Snapshot = tuple[float, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]


def _vec(x: ArrayLike, n: int) -> FloatArray | None:
    """``x`` as a finite float array of shape (n,), or None."""
    try:
        a = np.asarray(x, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    # One reduction instead of a boolean array: the sum is finite iff every entry is (a NaN or an
    # infinity makes it NaN or infinite; so does an overflow, which is just as unusable).
    if a.shape != (n,) or not math.isfinite(float(a.sum())):
        return None
    return a


def _std(x: ArrayLike | None, default: float) -> FloatArray | None:
    """A measurement std (scalar or (3,)) as a positive finite (3,) array, or None."""
    if x is None:
        return np.full(3, default)
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.size == 1:
        a = np.full(3, float(a[0]))
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.any(a <= 0.0):
        return None
    return a


class Esekf:
    """IMU-driven ESEKF (SPEC §3.4-3.5, Algorithm 1 in the form of [A-25]).

    Call :meth:`initialize`, then :meth:`predict` for every IMU sample and
    :meth:`update_position` / :meth:`update_pose` for every mocap sample (in any order within
    ``history_s``).
    """

    def __init__(
        self,
        noise: EsekfNoise | None = None,
        gating_chi2_position: float = CHI2_3DOF_999,
        gating_chi2_attitude: float = CHI2_3DOF_999,
        specific_force_model: bool = True,
        max_gap_s: float = 0.5,
        history_s: float = 0.5,
        gravity: float = GRAVITY,
    ) -> None:
        """``gating_chi2_*``: Mahalanobis-distance² gates of the 3-dof position and attitude
        innovations (99.9 % chi-square by default; ``math.inf`` disables a gate).
        ``specific_force_model``: [A-19] switch. ``max_gap_s``: longest IMU interval integrated.
        ``history_s``: length of the event log used for late measurements."""
        self.noise = noise if noise is not None else EsekfNoise()
        for name, value in (("gating_chi2_position", gating_chi2_position),
                            ("gating_chi2_attitude", gating_chi2_attitude),
                            ("max_gap_s", max_gap_s), ("gravity", gravity)):
            if not (value > 0.0):
                raise ValueError(f"{name} must be > 0, got {value!r}")
        if not (history_s >= 0.0 and math.isfinite(history_s)):
            raise ValueError(f"history_s must be finite and >= 0, got {history_s!r}")
        self.gating_chi2_position = float(gating_chi2_position)
        self.gating_chi2_attitude = float(gating_chi2_attitude)
        self.specific_force_model = bool(specific_force_model)
        self.max_gap_s = float(max_gap_s)
        self.history_s = float(history_s)
        self.gravity = float(gravity)
        self._psd = self.noise.process_psd()
        self._F = np.eye(15)
        self._initialized = False
        self._healthy = False
        self._reason = "not initialised"
        self._C0 = np.diag(DEFAULT_INITIAL_STD ** 2)
        self._snap: _Snapshot | None = None
        # Event log: (snapshot before the event, event). Events: ("imu", t, ω_m, a_m),
        # ("pos", t, p, std), ("pose", t, p, q, std_p, std_att).
        self._log: list[tuple[_Snapshot, tuple[Any, ...]]] = []
        self._replaying = False
        self._counts = dict.fromkeys(
            ("imu_samples", "imu_refused", "imu_gaps", "meas_accepted", "meas_refused",
             "gated_position", "gated_attitude", "gated_baro", "gated_mag", "late_applied",
             "late_dropped", "not_pd"), 0)

    # ------------------------------------------------------------------ initialisation / access
    def initialize(
        self,
        t: float,
        position: ArrayLike,
        quaternion: ArrayLike,
        velocity: ArrayLike = (0.0, 0.0, 0.0),
        accel_bias: ArrayLike = (0.0, 0.0, 0.0),
        gyro_bias: ArrayLike = (0.0, 0.0, 0.0),
        covariance: ArrayLike | None = None,
    ) -> None:
        """Set ``X_n(0|0) = μ_0``, ``X_δ(0|0) = 0`` and ``C(0|0) = C_0`` (Algorithm 1, [A-25]).

        ``covariance``: None (``diag(DEFAULT_INITIAL_STD²)``), a (15,) diagonal of variances, or a
        (15, 15) symmetric positive-definite matrix, in the deviation order. Raises ValueError on
        invalid input.
        """
        p, v = _vec(position, 3), _vec(velocity, 3)
        ab, wb = _vec(accel_bias, 3), _vec(gyro_bias, 3)
        q = _vec(quaternion, 4)
        if p is None or v is None or ab is None or wb is None or q is None or not math.isfinite(t):
            raise ValueError("initialize: non-finite or mis-shaped input")
        if np.linalg.norm(q) < 1e-9:
            raise ValueError("initialize: zero quaternion")
        if covariance is None:
            C = np.diag(DEFAULT_INITIAL_STD ** 2)
        else:
            C = np.asarray(covariance, dtype=np.float64)
            if C.shape == (15,):
                C = np.diag(C)
            if C.shape != (15, 15) or not np.all(np.isfinite(C)):
                raise ValueError("initialize: covariance must be (15,) or (15, 15) and finite")
            C = 0.5 * (C + C.T)
            try:
                np.linalg.cholesky(C)
            except np.linalg.LinAlgError as exc:
                raise ValueError("initialize: covariance is not positive definite") from exc
        self._C0 = C.copy()
        self._snap = (float(t), p.copy(), v.copy(), quat.normalize(q), ab.copy(), wb.copy(), C.copy())
        self._log = []
        self._initialized = True
        self._healthy = True
        self._reason = ""

    def state(self) -> EsekfState:
        """The current estimate (copies)."""
        s = self._require()
        t, p, v, q, ab, wb, C = s
        return EsekfState(time=t, position=p.copy(), velocity=v.copy(), quaternion=q.copy(),
                          gyro_bias=wb.copy(), accel_bias=ab.copy(), covariance=C.copy(),
                          healthy=self._healthy, reason=self._reason)

    def stats(self) -> dict[str, int]:
        """Event counters (accepted/refused/gated/late/dropped samples)."""
        return dict(self._counts)

    def nees(self, true_position: ArrayLike, true_velocity: ArrayLike, true_quaternion: ArrayLike) -> float:
        """Normalised estimation error squared over ``[δP, δV, δθ]`` (9 dof).

        ``e = [P_t - P_n, V_t - V_n, Log(q_n* ⊗ q_t)]`` (the deviations of Table 4.1) and
        ``NEES = eᵀ C[:9, :9]⁻¹ e``; for a consistent filter its mean is 9.
        """
        _, p, v, q, _, _, C = self._require()
        pt, vt, qt = _vec(true_position, 3), _vec(true_velocity, 3), _vec(true_quaternion, 4)
        if pt is None or vt is None or qt is None:
            raise ValueError("nees: non-finite or mis-shaped truth")
        dth = quat.to_rotation_vector(quat.multiply(quat.conjugate(q), quat.normalize(qt)))
        e = np.concatenate((pt - p, vt - v, dth))
        return float(e @ np.linalg.solve(C[:9, :9], e))

    def inflate_velocity(self, std_mps: float) -> None:
        """Add ``std_mps²`` to the velocity variances: an unmodelled shock (a touchdown, a bump) that
        the IMU samples missed between them. Not an event of the history: a late measurement
        replayed across it does not see it."""
        t, p, v, q, ab, wb, C = self._require()
        if not (math.isfinite(std_mps) and std_mps > 0.0):
            raise ValueError(f"inflate_velocity: std must be finite and > 0, got {std_mps!r}")
        C = C.copy()
        C[V_IDX, V_IDX] += np.eye(3) * std_mps * std_mps
        self._snap = (t, p, v, q, ab, wb, C)

    # ------------------------------------------------------------------ prediction
    def predict(self, t: float, gyro_rad_s: ArrayLike, specific_force_mps2: ArrayLike) -> None:
        """Propagate from the state time to ``t`` with one IMU sample held over the interval.

        Nominal state (4.17) (with [A-19]'s ``-g ẑ`` when ``specific_force_model``), then
        ``C ← F C Fᵀ + Q`` (4.20b) with ``F`` (4.19a, [A-23]) formed at the pre-step nominal state and
        ``Q`` of [A-24]. Refused (state untouched, ``healthy=False``): non-finite / mis-shaped sample,
        ``t`` not after the state time. A gap ``t - time > max_gap_s`` is not integrated (see module).
        """
        s = self._require()
        w, a = _vec(gyro_rad_s, 3), _vec(specific_force_mps2, 3)
        try:
            t = float(t)
        except (TypeError, ValueError):
            t = math.nan
        if w is None or a is None or not math.isfinite(t):
            self._counts["imu_refused"] += 1
            self._fault("refused non-finite or mis-shaped IMU sample")
            return
        if t <= s[0]:
            self._counts["imu_refused"] += 1
            self._fault(f"refused non-increasing IMU timestamp {t!r} <= {s[0]!r}")
            return
        dt = t - s[0]
        if dt > self.max_gap_s:
            self._counts["imu_gaps"] += 1
            _, p, v, q, ab, wb, C = s
            C = C.copy()
            C[:9, :] = 0.0
            C[:, :9] = 0.0
            C[:9, :9] = self._C0[:9, :9]
            self._snap = (t, p, v, q, ab, wb, C)
            self._log = []
            self._fault(f"IMU gap of {dt:.3f} s > max_gap_s; position/velocity/attitude covariance reset")
            return
        self._counts["imu_samples"] += 1
        self._record(("imu", t, w, a))
        new = self._propagate(s, t, w, a)
        if not (math.isfinite(float(new[6].sum())) and math.isfinite(float(new[1].sum()))):
            # cannot happen with finite input and a bounded dt; guard against NaN propagation anyway
            self._log.pop()
            self._fault("non-finite state after prediction; sample refused")
            return
        self._snap = new
        self._prune()

    def _propagate(self, s: _Snapshot, t: float, w_m: FloatArray, a_m: FloatArray) -> _Snapshot:
        """Nominal (4.17) and covariance (4.19)-(4.20b) from snapshot ``s`` to time ``t``."""
        t0, p, v, q, ab, wb, C = s
        Ts = t - t0
        R = _qrotmat(q)
        a_b = a_m - ab                      # bias-corrected accelerometer (Table 4.2)
        a_G = R @ a_b                       # R_GBn (a_m - a_bn)
        if self.specific_force_model:
            a_G[2] -= self.gravity
        phi = (w_m - wb) * Ts               # (ω_m - ω_bn) Ts
        dq = _qexp(phi)
        q_new = _qnormalize(_qmul(q, dq))                              # (4.17) attitude
        p_new = p + Ts * v + (0.5 * Ts * Ts) * a_G                     # (4.17) position
        v_new = v + Ts * a_G                                           # (4.17) velocity
        # (4.19a) with: attitude row R{(ω_m - ω_bn) Ts}ᵀ and -Ts I. F lives in a buffer whose
        # identity and zero blocks never change; only the state-dependent blocks are written.
        F = self._F
        F[P_IDX, V_IDX] = Ts * _I3
        F[V_IDX, TH_IDX] = -Ts * (R @ _skew(a_b))
        F[V_IDX, AB_IDX] = -Ts * R
        F[TH_IDX, TH_IDX] = _qrotmat(dq).T
        F[TH_IDX, WB_IDX] = -Ts * _I3
        C_new = F @ C @ F.T   # symmetric to rounding; the updates re-symmetrise
        C_new[_DIAG] += Ts * self._psd                                 # (4.20b), Q of
        return (t, p_new, v_new, q_new, ab, wb, C_new)

    # ------------------------------------------------------------------ updates
    def update_position(self, t: float, position: ArrayLike, std: ArrayLike | None = None) -> bool:
        """Mocap position update (4.4), (4.21)-(4.28). ``std``: scalar or (3,) [m], default noise's.

        Returns True if applied; False if gated (Mahalanobis² > ``gating_chi2_position``), refused
        (non-finite input, ``healthy=False``) or older than the event log (dropped).
        """
        self._require()
        y, sd = _vec(position, 3), _std(std, self.noise.position_std)
        if y is None or sd is None or not _finite_time(t):
            return self._refuse_meas("refused non-finite or mis-shaped position measurement")
        return self._measure(("pos", float(t), y, sd))

    def update_pose(self, t: float, position: ArrayLike, quaternion: ArrayLike,
                    std_pos: ArrayLike | None = None, std_att: ArrayLike | None = None) -> bool:
        """Mocap pose update: position (4.4) and attitude ``δθ_m = Log(q_n* ⊗ q_m)``.

        The sign of ``q_m`` does not matter. Each 3-dof block of the innovation is gated on its own
        (``gating_chi2_position`` / ``gating_chi2_attitude``); if either fails, the whole pose is
        rejected (a swapped/flipped rigid body is not trusted for position either) and False returned.
        """
        self._require()
        y, sp, sa = _vec(position, 3), _std(std_pos, self.noise.position_std), \
            _std(std_att, self.noise.attitude_std)
        qm = _vec(quaternion, 4)
        if (y is None or qm is None or sp is None or sa is None or not _finite_time(t)
                or float(qm @ qm) < 1e-12):
            return self._refuse_meas("refused non-finite or mis-shaped pose measurement")
        return self._measure(("pose", float(t), y, _qnormalize(qm), sp, sa))

    def update_barometer(self, t: float, altitude_m: float, std: float = 0.1,
                         offset_m: float = 0.0) -> bool:
        """Barometer update (4.5): ``y_bar = z_G + offset`` [m] (``offset`` maps the sensor's
        above-sea-level altitude to the world frame), std [m]. 1-dof Mahalanobis gate."""
        self._require()
        try:
            values = (float(t), float(altitude_m), float(std), float(offset_m))
        except (TypeError, ValueError):
            values = (math.nan,) * 4
        if not all(math.isfinite(v) for v in values) or values[2] <= 0.0:
            return self._refuse_meas("refused non-finite barometer measurement")
        return self._measure(("baro", values[0], values[1], values[2], values[3]))

    def update_magnetometer(self, t: float, field_body: ArrayLike, field_world: ArrayLike,
                            std: float = 0.05) -> bool:
        """Magnetometer update (4.3) with [A-22]'s transpose: ``y_m = R{q}ᵀ B_G``, in any consistent
        unit (e.g. normalised); ``std`` per axis in that unit. 3-dof Mahalanobis gate."""
        self._require()
        y, b = _vec(field_body, 3), _vec(field_world, 3)
        if y is None or b is None or not _finite_time(t) or not (math.isfinite(std) and std > 0.0):
            return self._refuse_meas("refused non-finite magnetometer measurement")
        return self._measure(("mag", float(t), y, b, float(std)))

    def _apply_general(self, H: FloatArray, r: FloatArray, Rm: FloatArray, gate: float,
                       counter: str) -> bool:
        """(4.21)-(4.28) for a general measurement Jacobian ``H`` (barometer, magnetometer)."""
        s = self._snap
        assert s is not None
        C = s[6]
        S = H @ C @ H.T + Rm
        try:
            Sinv = np.linalg.inv(S)
        except np.linalg.LinAlgError:
            return self._refuse_meas("singular innovation covariance")
        if float(r @ Sinv @ r) > gate:
            if not self._replaying:
                self._counts[counter] += 1
            return False
        K = C @ H.T @ Sinv
        A = np.eye(15) - K @ H
        C_new = A @ C @ A.T + K @ Rm @ K.T
        C_new = 0.5 * (C_new + C_new.T)
        dx = K @ r
        try:
            np.linalg.cholesky(C_new)
        except np.linalg.LinAlgError:
            self._counts["not_pd"] += 1
            self._fault("covariance lost positive definiteness in an update; update rolled back")
            return False
        if not math.isfinite(float(dx.sum())):
            return self._refuse_meas("non-finite correction")
        self._snap = self._inject(s, dx, C_new)
        if not self._replaying:
            self._counts["meas_accepted"] += 1
            self._healthy = True
        return True

    def _measure(self, event: tuple[Any, ...]) -> bool:
        """Apply a measurement event in time order, replaying later events if it is late."""
        t_m = event[1]
        s = self._snap
        assert s is not None
        if (self._log and self._log[-1][1][1] <= t_m) or (not self._log and t_m >= s[0]):
            # in order (or ahead of the IMU: applied to the latest state, no extrapolation)
            self._record(event)
            return self._apply(event)
        if not self._log:
            self._counts["late_dropped"] += 1
            return False
        # late: find the first logged event after t_m and restore the state before it
        idx = next(i for i, (_, ev) in enumerate(self._log) if ev[1] > t_m)
        snap_before = self._log[idx][0]
        if snap_before[0] > t_m:
            self._counts["late_dropped"] += 1
            return False
        self._counts["late_applied"] += 1
        tail = [ev for _, ev in self._log[idx:]]
        self._log = self._log[:idx]
        self._snap = snap_before
        # the late measurement itself counts (accepted, gated) and mends the health like one in
        # order; only the re-run of the later events is silent (they were counted when they came)
        self._record(event)
        accepted = self._apply(event)
        self._replaying = True
        try:
            for ev in tail:
                self._record(ev)
                if ev[0] == "imu":
                    self._snap = self._propagate(self._snap, ev[1], ev[2], ev[3])
                else:
                    self._apply(ev)
        finally:
            self._replaying = False
        return accepted

    def _apply(self, event: tuple[Any, ...]) -> bool:
        """(4.21)-(4.28) for one measurement event on the current snapshot."""
        s = self._snap
        assert s is not None
        _, p, _, q, _, _, C = s
        if event[0] == "baro":
            _, _, y, sd, offset = event
            H = np.zeros((1, 15))
            H[0, 2] = 1.0                                   # ∂y_bar/∂δz = 1 (4.5)
            return self._apply_general(H, np.array([y - offset - p[2]]), np.array([[sd * sd]]),
                                       CHI2_1DOF_999, "gated_baro")
        if event[0] == "mag":
            _, _, y, b, sd = event
            m = _qrotmat(q).T @ b                           # predicted field in the body frame
            H = np.zeros((3, 15))
            H[:, TH_IDX] = _skew(m)                         # R(q ⊗ Exp(δθ))ᵀ B ≈ m + [m]× δθ
            return self._apply_general(H, y - m, np.eye(3) * sd * sd, self.gating_chi2_attitude,
                                       "gated_mag")
        # H selects rows of the deviation ((4.21): ∂y_p/∂δP = I, ∂δθ_m/∂δθ = I), so H C = C[sel]
        # and H C Hᵀ = C[sel, sel]; written as selections instead of products with H.
        if event[0] == "pos":
            _, _, y, sd = event
            sel = _POS_SEL
            r = y - p                               # (4.22)
            Rm = np.diag(sd ** 2)
            S = C[_POS_IX] + Rm                     # (4.23)
            if _mahalanobis3(S, r) > self.gating_chi2_position:
                if not self._replaying:
                    self._counts["gated_position"] += 1
                return False
        else:
            _, _, y, qm, sp, sa = event
            sel = _POSE_SEL                         # q_m ≈ q_n ⊗ Exp(δθ) → ∂δθ_m/∂δθ = I
            dth = _qlog_rel(q, qm)
            r = np.concatenate((y - p, dth))
            Rm = np.diag(np.concatenate((sp ** 2, sa ** 2)))
            S = C[_POSE_IX] + Rm
            ok_p = _mahalanobis3(S[:3, :3], r[:3]) <= self.gating_chi2_position
            ok_a = _mahalanobis3(S[3:, 3:], r[3:]) <= self.gating_chi2_attitude
            if not (ok_p and ok_a):
                if not self._replaying:
                    self._counts["gated_position" if not ok_p else "gated_attitude"] += 1
                return False
        K = C[:, sel] @ np.linalg.inv(S)           # (4.24): K = C Hᵀ S⁻¹
        dx = K @ r                                  # (4.25)
        A = np.eye(15)
        A[:, sel] -= K                              # I - K H
        C_new = A @ C @ A.T + (K * np.diag(Rm)) @ K.T   # (4.26) Joseph form (Rm is diagonal)
        C_new = 0.5 * (C_new + C_new.T)
        try:
            np.linalg.cholesky(C_new)
            ok = math.isfinite(float(dx.sum()))
        except np.linalg.LinAlgError:
            ok = False
        if not ok:
            self._counts["not_pd"] += 1
            self._fault("covariance lost positive definiteness in an update; update rolled back")
            return False
        self._snap = self._inject(s, dx, C_new)   # (4.27)-(4.28)
        if not self._replaying:
            self._counts["meas_accepted"] += 1
            self._healthy = True
        return True

    @staticmethod
    def _inject(s: _Snapshot, dx: FloatArray, C: FloatArray) -> _Snapshot:
        """Injection (4.27) ``X_n ⊕ X_δ`` ([A-25] step 5) and reset (4.28) (no reset Jacobian)."""
        t, p, v, q, ab, wb, _ = s
        q_new = _qnormalize(_qmul(q, _qexp(dx[TH_IDX])))
        return (t, p + dx[P_IDX], v + dx[V_IDX], q_new, ab + dx[AB_IDX], wb + dx[WB_IDX], C)

    # ------------------------------------------------------------------ bookkeeping
    def _require(self) -> _Snapshot:
        if not self._initialized or self._snap is None:
            raise RuntimeError("Esekf: call initialize() first")
        return self._snap

    def _record(self, event: tuple[Any, ...]) -> None:
        assert self._snap is not None
        if self.history_s > 0.0:
            self._log.append((self._snap, event))

    def _prune(self) -> None:
        """Drop log entries whose event is older than ``history_s`` before the state time."""
        assert self._snap is not None
        horizon = self._snap[0] - self.history_s
        n = 0
        while n < len(self._log) and self._log[n][1][1] < horizon:
            n += 1
        if n:
            del self._log[:n]

    def _fault(self, reason: str) -> None:
        self._healthy = False
        self._reason = reason

    def _refuse_meas(self, reason: str) -> bool:
        self._counts["meas_refused"] += 1
        self._fault(reason)
        return False


def _finite_time(t: Any) -> bool:
    try:
        return math.isfinite(float(t))
    except (TypeError, ValueError):
        return False
