"""The MPC's model of "position SMC + drone" (SPEC §5.2, (6.1)–(6.5)) and its condensed predictions.

Per axis, V̇ = λ (u − V): u is a velocity command and λ > 0 the reciprocal time constant (6.1).
State X_p = [P_G; V_G] (world frame, m and m/s), input u (m/s), sample time T_s (s).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

FloatArray = np.ndarray

#: Smallest accepted λ [1/s]; (6.3) divides by λ, and the EKF of §5.3 clips to this (SPEC §5.3).
MIN_LAMBDA = 1e-3


def _lambdas(lambda_c: Sequence[float]) -> FloatArray:
    lam = np.asarray(lambda_c, dtype=float).reshape(-1)
    if lam.shape != (3,) or not np.all(np.isfinite(lam)) or np.any(lam < MIN_LAMBDA):
        raise ValueError(f"Lambda_c must be three finite values >= {MIN_LAMBDA} 1/s, got {lambda_c!r}")
    return lam


def discretise(lambda_c: Sequence[float], sample_time_s: float) -> tuple[FloatArray, FloatArray]:
    """ZOH discretisation (6.2)–(6.3): X_p(k+1) = A_d X_p(k) + B_d u(k), A_d 6×6, B_d 6×3.

    A_d = [[I, Λ⁻¹(I − e^{−ΛT})], [0, e^{−ΛT}]], B_d = [[Λ⁻¹(e^{−ΛT} + TΛ − I)], [I − e^{−ΛT}]]."""
    lam = _lambdas(lambda_c)
    T = float(sample_time_s)
    if not (math.isfinite(T) and T > 0.0):
        raise ValueError(f"MPC sample time must be a positive number of seconds, got {sample_time_s!r}")
    e = np.exp(-lam * T)
    a = np.eye(6)
    a[0:3, 3:6] = np.diag((1.0 - e) / lam)
    a[3:6, 3:6] = np.diag(e)
    b = np.zeros((6, 3))
    b[0:3, :] = np.diag((e + T * lam - 1.0) / lam)
    b[3:6, :] = np.diag(1.0 - e)
    return a, b


def augment(a_d: FloatArray, b_d: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Δu-augmented model (6.4)–(6.5): X_pa = [X_p; u(k−1)] (9 states), input Δu (3).

    A_da = [[A_d, B_d], [0_{3×6}, I]] (the thesis's 0_{6×6} is a typo), B_da = [B_d; I]."""
    a = np.zeros((9, 9))
    a[0:6, 0:6] = a_d
    a[0:6, 6:9] = b_d
    a[6:9, 6:9] = np.eye(3)
    b = np.vstack([b_d, np.eye(3)])
    return a, b


@dataclass(frozen=True)
class Prediction:
    """Condensed prediction over the horizon (SPEC §5.2 [D]):
    X_pa(k+i|k) = phi[i] X_pa(k|k) + gamma[i] ΔU for i = 0..H_p, ΔU = [Δu(k); …; Δu(k+H_u−1)]
    stacked (3 H_u), with Δu = 0 beyond H_u."""

    phi: FloatArray
    """(H_p+1, 9, 9)."""
    gamma: FloatArray
    """(H_p+1, 9, 3 H_u)."""


def predict(a_da: FloatArray, b_da: FloatArray, horizon: int, control_horizon: int) -> Prediction:
    """Build Φ_i = A_da^i and Γ_i = Σ_{j<min(i,H_u)} A_da^{i−1−j} B_da E_j, by recursion over i."""
    if not (isinstance(horizon, int) and isinstance(control_horizon, int)
            and 1 <= control_horizon <= horizon):
        raise ValueError(f"need integers 1 <= H_u <= H_p, got H_p={horizon!r}, H_u={control_horizon!r}")
    nx, nu = b_da.shape
    phi = np.empty((horizon + 1, nx, nx))
    gamma = np.zeros((horizon + 1, nx, nu * control_horizon))
    phi[0] = np.eye(nx)
    for i in range(1, horizon + 1):
        phi[i] = a_da @ phi[i - 1]
        gamma[i] = a_da @ gamma[i - 1]
        j = i - 1
        if j < control_horizon:
            gamma[i][:, nu * j:nu * (j + 1)] += b_da
    return Prediction(phi, gamma)
