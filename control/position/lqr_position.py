"""Integral LQR position controller, the robustness baseline of the thesis's §5.4 (SPEC §4.4).

The thesis's design (Appendix F.1) is absent [SPEC §6], so this is a reconstruction. Per axis the
error model is the double integrator with an integral state,

    x = [∫e, e, ė],   ẋ = A x + B a,   A = [[0, 1, 0], [0, 0, 1], [0, 0, 0]],   B = [0, 0, 1]ᵀ,

with ``e = P_G - P_Gd`` [m] and the input ``a`` [m/s²] the acceleration commanded on top of the
reference feed-forward. The gain ``K = R⁻¹ Bᵀ X`` comes from the continuous algebraic Riccati
equation ``Aᵀ X + X A - X B R⁻¹ Bᵀ X + Q = 0`` (scipy.linalg.solve_continuous_are), and

    a_cmd = -K x,   thrust vector [N] = m̄ (g ẑ + V̇_d + a_cmd)

(gravity and the reference acceleration fed forward; drag and mass errors are left to the integral).

Weights (Bryson's rule): ``Q = diag(1/0.1², 1/0.1², 1/0.5²) = diag(100, 100, 4)`` for an accepted
0.1 m·s of integrated error, 0.1 m of error and 0.5 m/s of speed error, ``R = 1/2² = 0.25`` for
2 m/s² of commanded acceleration. Then ``K = [20, 27.1, 8.38]`` and the closed-loop poles are
``-1.02`` and ``-3.68 ± 2.46j`` [1/s]. On the nominal point mass a 0.5 m step settles to 1 cm in
about 3.3 s with about 18 % overshoot (the zero of the integral action); the cascade SMC of
Table 3.1 settles the same step in about 1.2 s (x) and 0.6 s (z) without overshoot. Weaker integral
weights (q_∫e = 10 or 25) cut the overshoot to 9-12 % but stretch the settling to 5-6 s, so the
Bryson weights are kept as the faster, comparable baseline.

The limits, the conditional-integration anti-windup and the safe fallback are the same as the
SMC's (:mod:`groundstation.control.position.position_smc`); ``∫e`` is integrated by forward Euler with the
previous error.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_continuous_are

from groundstation.control.position.position_smc import (
    PositionLimits,
    PositionReference,
    Vec3,
    apply_thrust_limits,
    check_inputs,
    conditional_integration_step,
    fallback_thrust,
    is_finite_real,
)
from groundstation.control.vehicle.params import CrazyflieParams

FloatArray = NDArray[np.float64]

#: Default state weights (∫e, e, ė), Bryson's rule; see the module docstring.
DEFAULT_Q_WEIGHTS: tuple[float, float, float] = (100.0, 100.0, 4.0)
#: Default input weight on the commanded acceleration.
DEFAULT_R_WEIGHT = 0.25

_A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
_B = np.array([[0.0], [0.0], [1.0]])


def integral_lqr_gain(q_weights: Sequence[float], r_weight: float) -> FloatArray:
    """LQR gain ``K`` (shape (3,)) of one axis for ``Q = diag(q_weights)``, ``R = r_weight``."""
    Q = np.diag(np.asarray(q_weights, dtype=np.float64))
    X = solve_continuous_are(_A, _B, Q, np.array([[float(r_weight)]]))
    return (_B.T @ X)[0] / float(r_weight)


@dataclass(frozen=True)
class LqrPositionOutput:
    """One output of :class:`IntegralLqrPosition`; shares its field names with
    :class:`groundstation.control.position.position_smc.PositionSmcOutput` (no ``sliding``/``beta``)."""

    thrust_vector_n: Vec3
    """Thrust vector [N], world frame, after the limits."""
    thrust_n: float
    """Its norm [N]."""
    acceleration_cmd: Vec3
    """a_cmd = -K x [m/s²], before the limits."""
    integral: Vec3
    """∫e [m·s]."""
    saturated: bool
    safe_fallback: bool
    reason: str = ""


class IntegralLqrPosition:
    """Per-axis integral LQR on the double integrator (see the module docstring).

    ``q_weights`` is ``(q_∫e, q_e, q_ė)`` for all axes, or three such rows (x, y, z); all entries
    must be finite and > 0, as must ``r_weight`` (ValueError naming the weight otherwise).
    """

    def __init__(self, nominal: CrazyflieParams, q_weights: ArrayLike = DEFAULT_Q_WEIGHTS,
                 r_weight: float | Sequence[float] = DEFAULT_R_WEIGHT,
                 limits: PositionLimits | None = None, anti_windup: bool = True) -> None:
        if not isinstance(nominal, CrazyflieParams):
            raise ValueError(f"nominal must be CrazyflieParams, got {type(nominal).__name__}")
        try:
            qw = np.broadcast_to(np.asarray(q_weights, dtype=np.float64), (3, 3)).copy()
            rw = np.broadcast_to(np.asarray(r_weight, dtype=np.float64), (3,)).copy()
        except (TypeError, ValueError) as exc:
            raise ValueError(f"q_weights must be 3 or 3x3 numbers and r_weight 1 or 3, got "
                             f"{q_weights!r}, {r_weight!r}") from exc
        if not np.all(np.isfinite(qw)) or np.any(qw <= 0.0):
            raise ValueError(f"q_weights must be finite and > 0, got {np.asarray(q_weights).tolist()}")
        if not np.all(np.isfinite(rw)) or np.any(rw <= 0.0):
            raise ValueError(f"r_weight must be finite and > 0, got {r_weight!r}")
        self.nominal = nominal
        self.limits = PositionLimits.for_params(nominal) if limits is None else limits
        self.anti_windup = bool(anti_windup)
        self.q_weights = qw
        self.r_weight = rw
        #: Gains per axis, rows x, y, z; columns (∫e, e, ė).
        self.gains = np.stack([integral_lqr_gain(qw[i], rw[i]) for i in range(3)])
        self._gz = np.array([0.0, 0.0, nominal.gravity])
        self.reset()

    def closed_loop_poles(self, axis: int = 0) -> FloatArray:
        """Eigenvalues of ``A - B K`` for one axis [1/s]."""
        return np.linalg.eigvals(_A - _B @ self.gains[axis][None, :])

    def reset(self) -> None:
        """Zero the integral state and forget the previous sample."""
        self._ie = np.zeros(3)
        self._t_prev: float | None = None
        self._e_prev: FloatArray | None = None
        self._sat_err_prev = np.zeros(3)

    @property
    def integral(self) -> Vec3:
        return (float(self._ie[0]), float(self._ie[1]), float(self._ie[2]))

    def _fallback(self, t: object, reason: str) -> LqrPositionOutput:
        if is_finite_real(t):
            self._t_prev = float(t)  # type: ignore[arg-type]
        self._e_prev = None
        self._sat_err_prev = np.zeros(3)
        tv = fallback_thrust(self.nominal, self.limits)
        return LqrPositionOutput(thrust_vector_n=tv, thrust_n=tv[2], acceleration_cmd=(0.0, 0.0, 0.0),
                                 integral=self.integral, saturated=False, safe_fallback=True, reason=reason)

    def update(self, t: float, position: Sequence[float], velocity: Sequence[float],
               ref: PositionReference) -> LqrPositionOutput:
        """One control step at time ``t`` [s]; returns the limited world thrust vector [N]."""
        reason, arrays = check_inputs(t, self._t_prev, position, velocity, ref, self.limits)
        if reason:
            return self._fallback(t, reason)
        p, v, pd, vd, ad = arrays
        e = p - pd
        ed = v - vd
        ie = self._ie
        if self._t_prev is not None and self._e_prev is not None:
            ie = self._ie + conditional_integration_step(self._e_prev, float(t) - self._t_prev,
                                                         self._sat_err_prev, self.anti_windup)
        k = self.gains
        a_cmd = -(k[:, 0] * ie + k[:, 1] * e + k[:, 2] * ed)
        raw = self.nominal.total_mass * (self._gz + ad + a_cmd)
        if not (np.all(np.isfinite(raw)) and np.all(np.isfinite(ie))):
            return self._fallback(t, f"non-finite command {raw.tolist()} (integral {ie.tolist()})")
        limited, saturated = apply_thrust_limits(raw, self.limits)
        self._ie = ie
        self._t_prev = float(t)
        self._e_prev = e
        self._sat_err_prev = raw - limited
        return LqrPositionOutput(
            thrust_vector_n=(float(limited[0]), float(limited[1]), float(limited[2])),
            thrust_n=float(np.linalg.norm(limited)),
            acceleration_cmd=(float(a_cmd[0]), float(a_cmd[1]), float(a_cmd[2])),
            integral=(float(ie[0]), float(ie[1]), float(ie[2])), saturated=saturated, safe_fallback=False)
