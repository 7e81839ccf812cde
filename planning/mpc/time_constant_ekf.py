"""Online estimation of the MPC's reciprocal time constants Λ_c (SPEC §5.3, (6.8)–(6.11), Algorithm 3).

EKF on X_es = [P_G; V_G; λ] (9 states: m, m/s, 1/s; world frame), with the ZOH model (6.2)–(6.3)
and a random walk on λ (6.8):
    X_es(k+1) = [[A_d(λ), 0], [0, I]] X_es + [B_d(λ); 0] u + [[B_d(λ), 0], [0, I]] w_es   (6.9a)
w_es = [w_pe; w_λ] ~ N(0, Σ_es) (6.10), covariance step F C Fᵀ + E T_s Σ_es Eᵀ as printed.
Measurement (6.9b): positions (H = [I_3 0], (6.37) R_es = 0.1 I) or position and velocity from the
ESEKF (H = [I_6 0], (6.11)). SPEC fixes three errata here: F and E are taken at X̂(k|k), the gain is
C Hᵀ S⁻¹, and the state update, missing in the thesis, is applied. λ is clipped to
[MIN_LAMBDA, max_lambda] because (6.3) divides by it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from groundstation.planning.mpc.mpc_model import MIN_LAMBDA, discretise

FloatArray = np.ndarray


@dataclass(frozen=True)
class TimeConstantEkfConfig:
    """Defaults from SPEC §5.6: Σ_es = diag(0.001 I_3, 0 I_3) (6.35), C_es0 = diag(0.01 I_6, 2 I_3)
    (6.36), R_es = 0.1 I_3 for position measurements (6.37)."""

    sample_time_s: float = 0.1
    input_noise: float = 1e-3
    lambda_walk: float = 0.0
    initial_state_variance: float = 0.01
    initial_lambda_variance: float = 2.0
    position_variance: float = 0.1
    max_lambda: float = 50.0

    def __post_init__(self) -> None:
        for name in ("sample_time_s", "input_noise", "initial_state_variance", "initial_lambda_variance",
                     "position_variance", "max_lambda"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"time-constant EKF {name} must be a positive finite number, got {v!r}")
        if not (math.isfinite(self.lambda_walk) and self.lambda_walk >= 0):
            raise ValueError(f"time-constant EKF lambda_walk must be >= 0, got {self.lambda_walk!r}")


def _jacobian_lambda(p_v_u: tuple[FloatArray, FloatArray], lam: FloatArray, ts: float) -> FloatArray:
    """∂[p⁺; v⁺]/∂λ (6×3, diagonal blocks), SPEC §5.3 [D]:
    ∂p⁺/∂λ = (1 − e − λT e)/λ² (u − v), ∂v⁺/∂λ = T e (u − v), e = e^{−λT}."""
    v, u = p_v_u
    e = np.exp(-lam * ts)
    j = np.zeros((6, 3))
    j[0:3, :] = np.diag((1.0 - e - lam * ts * e) / lam**2 * (u - v))
    j[3:6, :] = np.diag(ts * e * (u - v))
    return j


class TimeConstantEkf:
    """Algorithm 3. ``predict(u)`` once per MPC sample with the applied command u(k) [m/s], then
    ``update_position`` (or ``update_position_velocity``) with the newest measurement."""

    def __init__(self, initial_position: Sequence[float], initial_lambda: Sequence[float] = (1.0, 1.0, 1.0),
                 config: TimeConstantEkfConfig | None = None,
                 initial_velocity: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        self.config = c = config or TimeConstantEkfConfig()
        x = np.concatenate([np.asarray(initial_position, float), np.asarray(initial_velocity, float),
                            np.asarray(initial_lambda, float)])
        if x.shape != (9,) or not np.all(np.isfinite(x)) or np.any(x[6:9] < MIN_LAMBDA):
            raise ValueError(f"initial position, velocity and Lambda_c must be finite 3-vectors with "
                             f"Lambda_c >= {MIN_LAMBDA}, got {initial_position!r}, {initial_velocity!r}, "
                             f"{initial_lambda!r}")
        self.x = x
        self.cov = np.diag([c.initial_state_variance] * 6 + [c.initial_lambda_variance] * 3)
        self._sigma = np.diag([c.input_noise] * 3 + [c.lambda_walk] * 3)
        self.rejected = 0

    @property
    def lambda_c(self) -> FloatArray:
        return self.x[6:9].copy()

    def predict(self, command: Sequence[float]) -> bool:
        """Time update with u(k); returns False (and changes nothing) for a non-finite command."""
        u = np.asarray(command, dtype=float)
        if u.shape != (3,) or not np.all(np.isfinite(u)):
            self.rejected += 1
            return False
        ts = self.config.sample_time_s
        lam = self.x[6:9]
        a_d, b_d = discretise(lam, ts)
        f = np.eye(9)
        f[0:6, 0:6] = a_d
        f[0:6, 6:9] = _jacobian_lambda((self.x[3:6], u), lam, ts)
        e = np.zeros((9, 6))
        e[0:6, 0:3] = b_d
        e[6:9, 3:6] = np.eye(3)
        self.x[0:6] = a_d @ self.x[0:6] + b_d @ u
        self.cov = f @ self.cov @ f.T + e @ (ts * self._sigma) @ e.T
        return True

    def update_position(self, position: Sequence[float], variance: float | None = None) -> bool:
        """Measurement update with a position [m] (H = [I_3 0], (6.37))."""
        r = self.config.position_variance if variance is None else variance
        h = np.zeros((3, 9))
        h[:, 0:3] = np.eye(3)
        return self._update(np.asarray(position, float), h, np.eye(3) * r)

    def update_position_velocity(self, state: Sequence[float], covariance: FloatArray) -> bool:
        """Measurement update with the ESEKF's [P; V] and its 6×6 covariance (H = [I_6 0], (6.11))."""
        h = np.zeros((6, 9))
        h[:, 0:6] = np.eye(6)
        return self._update(np.asarray(state, float), h, np.asarray(covariance, float))

    def _update(self, y: FloatArray, h: FloatArray, r: FloatArray) -> bool:
        n = h.shape[0]
        if (y.shape != (n,) or r.shape != (n, n) or not np.all(np.isfinite(y))
                or not np.all(np.isfinite(r))):
            self.rejected += 1
            return False
        s = h @ self.cov @ h.T + r
        try:
            k = np.linalg.solve(s, h @ self.cov).T       # C Hᵀ S⁻¹ (S symmetric)
        except np.linalg.LinAlgError:
            self.rejected += 1
            return False
        self.x = self.x + k @ (y - h @ self.x)
        i_kh = np.eye(9) - k @ h
        self.cov = i_kh @ self.cov @ i_kh.T + k @ r @ k.T   # Joseph form
        self.x[6:9] = np.clip(self.x[6:9], MIN_LAMBDA, self.config.max_lambda)
        return True


def lambda_changed_enough(current: Sequence[float], candidate: Sequence[float],
                          relative: float = 0.05) -> bool:
    """True when any λ moved by more than ``relative`` of its current value: only then is the MPC
    model re-discretised (each re-discretisation costs a matrix exponential and a new QP)."""
    a = np.asarray(current, float)
    b = np.asarray(candidate, float)
    return bool(np.any(np.abs(b - a) > relative * np.abs(a)))
