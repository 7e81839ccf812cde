"""Obstacle-free linear MPC (6.6)–(6.7) as a condensed QP solved by OSQP.

Why condensed: the decision vector is only ΔU (3 H_u = 30 values by default) and the problem
decouples per axis, so the Hessian is a 30×30 matrix with 300 structural non-zeros and the
constraint matrix at most 3 H_u + 3 H_u + 3 H_p = 120 rows. The sparse (state-as-variable) form would
carry 9 (H_p+1) + 30 = 219 variables and the dynamics as equality rows; for horizons this short
the condensed form is smaller to factorise and its warm start is just the shifted ΔU.

The sparsity pattern of P and A does not depend on Λ_c (every entry is a positive function of
λ > 0 where the per-axis structure says it is non-zero), so a change of Λ_c (SPEC §5.3) is an
OSQP value update on a fixed pattern, never a new setup. Per tick only q, l and u change.

Cost (6.7): Σ_{i=0}^{H_p} (r_i − X_pa(k+i|k))ᵀ Q_s (r_i − X_pa(k+i|k)) + Σ_j Δu_jᵀ R_Δ Δu_j, with
r_i = [Tr_d(k+i); 0_3] (MpcConfig.input_reference "zero"; "velocity" puts V_d(k+i) in the u part,
"model" the input u_ref(k+i−1) that makes the (6.1) model follow the window's velocities). The
i = 0 term does not depend on ΔU and is dropped.
Constraints: |Δu_j| ≤ a_max T_s per axis ([A-35] default), u_min ≤ u(k+j) ≤ u_max for
j = 0..H_u−1 (u is held after H_u), V_min ≤ V(k+i) ≤ V_max for i = 1..H_p (6.6), as rows only when
u_max > V_max (otherwise implied: MpcConfig.velocity_rows_needed).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.sparse as sp

from groundstation.control.math.frozen_records import fast_init
from groundstation.planning.mpc.mpc_model import Prediction, augment, discretise, predict

FloatArray = np.ndarray
INPUT_REFERENCES = ("zero", "velocity", "model")
"""What u is penalised against in (6.7) (:attr:`MpcConfig.input_reference`)."""


@dataclass(frozen=True)
class MpcConfig:
    """MPC parameters (SPEC §5.6). Defaults: H_p = 20, H_u = 10, Q_s = blkdiag(3 I_6, 5 I_3) and
    R_Δ = 5 I_3 (6.38); |V| ≤ 5 m/s (6.32); |u| ≤ 5 m/s and |Δu| ≤ a_max T_s with
    a_max = T_th,max / (3 m) ≈ 0.6 N / (3 · 0.027 kg) ≈ 7.4 m/s² ([A-35]).
    T_s is not given by the thesis; 0.1 s gives a 2 s look-ahead at H_p = 20."""

    sample_time_s: float = 0.1
    horizon: int = 20
    control_horizon: int = 10
    state_weights: tuple[float, ...] = (3.0, 3.0, 3.0, 3.0, 3.0, 3.0, 5.0, 5.0, 5.0)
    delta_u_weights: tuple[float, float, float] = (5.0, 5.0, 5.0)
    max_speed_mps: float = 5.0
    max_command_mps: float = 5.0
    max_accel_mps2: float = 7.4
    eps: float = 1e-3
    max_iter: int = 200
    time_limit_s: float = 4e-3
    input_reference: str = "zero"
    """The reference of u in (6.7). ``"zero"`` as the thesis writes it (Q_s's lower block then
    penalises the input's magnitude); ``"velocity"``: u's reference is the reference velocity V_d,
    the input that holds (6.1) at V_d in steady state; ``"model"``: the input under which the
    discretised (6.1) model, with the MPC's current Λ_c, follows the window's velocities,
    u_ref(k+i) = (V_d(k+i+1) − a V_d(k+i)) / (1 − a), a = e^{−λ T_s} per axis (the ground
    station's choice).

    Why "model": (6.1) is a first-order lag, so it reaches a moving V_d only with the input
    V_d + Λ⁻¹ V̇_d; penalising u against V_d (or zero) pulls the plan towards a lagging, shrunken
    copy of the reference. Measured with "velocity": the reference model's state lagged
    the mission reference by 27-29° at 0.74 of its amplitude at 0.2 Hz (thesis helix 9 cm RMSE).
    With "model", the unconstrained plan's model trajectory is the reference itself (to the ZOH
    position term), so with no active constraint nothing in the cost opposes following it.
    Λ_c is the one :meth:`LinearMpc.set_model` last set (Algorithm 3's estimate carries through)."""

    def __post_init__(self) -> None:
        if self.input_reference not in INPUT_REFERENCES:
            raise ValueError("MPC input_reference must be 'zero', 'velocity' or 'model', got "
                             f"{self.input_reference!r}")
        def positive(name: str, v: float) -> None:
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"MPC {name} must be a positive finite number, got {v!r}")
        for name in ("sample_time_s", "max_speed_mps", "max_command_mps", "max_accel_mps2", "eps",
                     "time_limit_s"):
            positive(name, getattr(self, name))
        if not (isinstance(self.horizon, int) and isinstance(self.control_horizon, int)
                and 1 <= self.control_horizon <= self.horizon <= 500):
            raise ValueError(f"MPC horizons must be integers with 1 <= H_u <= H_p <= 500, "
                             f"got H_p={self.horizon!r}, H_u={self.control_horizon!r}")
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise ValueError(f"MPC max_iter must be a positive integer, got {self.max_iter!r}")
        q = np.asarray(self.state_weights, dtype=float)
        r = np.asarray(self.delta_u_weights, dtype=float)
        if q.shape != (9,) or not np.all(np.isfinite(q)) or np.any(q <= 0):
            raise ValueError(f"Q_s must be 9 positive weights (X_pa = [P; V; u]), got {self.state_weights!r}")
        if r.shape != (3,) or not np.all(np.isfinite(r)) or np.any(r < 0):
            raise ValueError(f"R_Δ must be 3 weights >= 0, got {self.delta_u_weights!r}")

    @property
    def velocity_rows_needed(self) -> bool:
        """The velocity bound (6.32) needs its own rows only when u_max > V_max: otherwise it is
        implied, since the ZOH model (6.2) makes V(k+1) = e^{−λT} V(k) + (1 − e^{−λT}) u(k) a convex
        combination of V(k) and u(k), so |u| ≤ u_max ≤ V_max keeps |V| ≤ V_max once it holds (a
        measured |V(k)| above V_max then decays towards the bound instead of making the QP
        infeasible). Leaving out 3 H_p dense rows makes each solve about a fifth cheaper."""
        return self.max_command_mps > self.max_speed_mps

    @property
    def delta_u_max(self) -> float:
        """Per-axis bound on Δu [m/s per sample]: a_max T_s ([A-35])."""
        return self.max_accel_mps2 * self.sample_time_s


@fast_init
@dataclass(frozen=True)
class MpcSolution:
    """One solve. ``ok`` False means the solver gave no usable answer (``reason`` says why) and
    ``delta_u`` is zero: the caller must take its fallback."""

    ok: bool
    delta_u: FloatArray
    """(H_u, 3) Δu sequence [m/s per sample]."""
    command: FloatArray
    """u(k) = u(k−1) + Δu(k) [m/s]."""
    predicted: FloatArray
    """(H_p+1, 9) predicted X_pa = [P; V; u(k+i−1)]."""
    iterations: int
    solve_time_s: float
    status: str
    reason: str = ""
    objective: float = field(default=math.nan)


class LinearMpc:
    """Obstacle-free MPC for one drone. Pure: no I/O, no clock (OSQP's own timer aside)."""

    def __init__(self, config: MpcConfig | None = None,
                 lambda_c: Sequence[float] = (1.0, 1.0, 1.0), with_solver: bool = True) -> None:
        """``with_solver`` False: the model and QP terms only (the obstacle MPC builds on them and
        has OSQP instances of its own), no OSQP set-up here and no refactorisation on a new Λ_c."""
        self.config = config or MpcConfig()
        self._with_solver = with_solver
        c = self.config
        self._nu = 3 * c.control_horizon
        self._q_bar = np.asarray(c.state_weights, dtype=float)
        self._r_bar = np.tile(np.asarray(c.delta_u_weights, dtype=float), c.control_horizon)
        # u(k+j) = u(k-1) + S_j ΔU: block lower-triangular ones
        self._s = np.kron(np.tril(np.ones((c.control_horizon, c.control_horizon))), np.eye(3))
        self._solver: osqp.OSQP | None = None
        # Warm start: OSQP keeps the previous primal and dual solution. Measured on the 3 m goal
        # (60 ticks): that needs 930 iterations after the first tick, the solution shifted by one
        # sample 1185 (x and y shifted alike), a cold start 1475, so the unshifted one is kept.
        self._cold = False
        self.lambda_c = np.ones(3)
        self.set_model(lambda_c)

    # -------------------------------------------------------------------------------- model
    def set_model(self, lambda_c: Sequence[float]) -> None:
        """Re-discretise for a new Λ_c (6.2)–(6.5); on a set-up solver this is a value update."""
        c = self.config
        a_d, b_d = discretise(lambda_c, c.sample_time_s)
        self.a_d, self.b_d = a_d, b_d
        self.a_da, self.b_da = augment(a_d, b_d)
        self.prediction: Prediction = predict(self.a_da, self.b_da, c.horizon, c.control_horizon)
        self.lambda_c = np.asarray(lambda_c, dtype=float).copy()
        g = self.prediction.gamma[1:]                       # (H_p, 9, nu)
        h = np.einsum("iak,a,ial->kl", g, self._q_bar, g) + np.diag(self._r_bar)
        self._hessian = 2.0 * h
        # flattened maps for the per-tick products (matrix-vector, not einsum)
        self._phi_flat = self.prediction.phi[1:].reshape(-1, 9)             # (9 H_p, 9)
        self._gq_flat = (g * self._q_bar[None, :, None]).reshape(-1, self._nu)
        self._pred_phi = self.prediction.phi.reshape(-1, 9)
        self._pred_gamma = self.prediction.gamma.reshape(-1, self._nu)
        rows = [np.eye(self._nu), self._s]
        if c.velocity_rows_needed:
            rows.append(g[:, 3:6, :].reshape(-1, self._nu))  # V(k+i), i = 1..H_p
        self._a_dense = np.vstack(rows)
        # the tick's vectors as affine maps of x0 and the reference (two products each, see qp_vectors)
        self._q_x0 = 2.0 * self._phi_flat.T @ self._gq_flat                       # (9, nu)
        gq = g * self._q_bar[None, :, None]                                        # (H_p, 9, nu)
        self._q_ref = 2.0 * gq[:, 0:6, :].reshape(-1, self._nu)
        if c.input_reference == "velocity":
            # r_i = [P_d; V_d; V_d]: the u rows take the reference velocity too
            u_rows = np.pad(gq[:, 6:9, :], ((0, 0), (3, 0), (0, 0)))        # under V_d's columns
            self._q_ref = self._q_ref + 2.0 * u_rows.reshape(-1, self._nu)
        # "model": r_i's u part is u_ref(k+i−1), X_pa(k+i)'s last block being u(k+i−1); it needs
        # V_d(k+i−1) as well as V_d(k+i), so it is formed per tick in qp_vectors (one product)
        self._q_uref = 2.0 * gq[:, 6:9, :].reshape(-1, self._nu)
        e = np.exp(-self.lambda_c * c.sample_time_s)
        self._uref_a, self._uref_gain = e, 1.0 / (1.0 - e)
        # "model" beyond H_u: u follows u_ref with the deviation held, i.e. the known steps
        # Δu_ref(k+j) = u_ref(k+j) − u_ref(k+j−1), j = H_u..H_p−1, act as Δu there. Their response
        # (H_p+1, 9, 3 (H_p − H_u)) is the tail of the full-horizon Γ (see reference_offset)
        self.tail_gamma = predict(self.a_da, self.b_da, c.horizon, c.horizon).gamma[:, :, self._nu:]
        self._tail_gamma = self.tail_gamma.reshape(-1, self.tail_gamma.shape[2])
        bound_map = [np.zeros((self._nu, 9)), np.tile(np.eye(3, 9, 6), (c.control_horizon, 1))]
        lower = [np.full(self._nu, -c.delta_u_max), np.full(self._nu, -c.max_command_mps)]
        upper = [np.full(self._nu, c.delta_u_max), np.full(self._nu, c.max_command_mps)]
        if c.velocity_rows_needed:
            bound_map.append(self.prediction.phi[1:, 3:6, :].reshape(-1, 9))
            lower.append(np.full(3 * c.horizon, -c.max_speed_mps))
            upper.append(np.full(3 * c.horizon, c.max_speed_mps))
        self._bound_map = np.vstack(bound_map)
        self._lower_const, self._upper_const = np.concatenate(lower), np.concatenate(upper)
        if not self._with_solver:
            return
        if self._solver is None:
            self._setup()
        else:
            self._solver.update(Px=self._hessian[self._p_rows, self._p_cols],
                                Ax=self._a_dense[self._a_rows, self._a_cols])

    # -------------------------------------------------------------------------------- read-only views
    @property
    def hessian(self) -> FloatArray:
        """P of the QP (dense, symmetric, (3 H_u, 3 H_u)): 2 (Σ_i Γ_iᵀ Q_s Γ_i + R_Δ) for the current
        Λ_c. A read-only view: the obstacle MPC builds its own QPs on it."""
        return _read_only(self._hessian)

    @property
    def constraint_matrix(self) -> FloatArray:
        """A of the QP's bound rows (dense, (rows, 3 H_u)): the |Δu| rows, the |u| rows and, when
        needed, the |V| rows (:meth:`qp_vectors` gives their bounds). A read-only view."""
        return _read_only(self._a_dense)

    def predicted_states(self, x0: FloatArray, delta_u: FloatArray) -> FloatArray:
        """X_pa(k+i|k), i = 0..H_p (H_p+1, 9), of x0 = [P; V; u(k−1)] (9,) and ΔU (3 H_u,) by
        (6.4)–(6.5) as one product per map (without the "model" reference's tail:
        :meth:`reference_offset` adds it)."""
        return (self._pred_phi @ x0 + self._pred_gamma @ delta_u).reshape(-1, 9)

    def _setup(self) -> None:
        c = self.config
        p_upper = sp.csc_matrix(np.triu(np.where(self._hessian != 0.0, 1.0, 0.0)))
        a_mask = sp.csc_matrix(np.where(self._a_dense != 0.0, 1.0, 0.0))
        p_upper.sort_indices()
        a_mask.sort_indices()
        self._p_rows, self._p_cols = csc_coordinates(p_upper)
        self._a_rows, self._a_cols = csc_coordinates(a_mask)
        p = sp.csc_matrix((self._hessian[self._p_rows, self._p_cols], p_upper.indices, p_upper.indptr),
                          shape=p_upper.shape)
        a = sp.csc_matrix((self._a_dense[self._a_rows, self._a_cols], a_mask.indices, a_mask.indptr),
                          shape=a_mask.shape)
        m = a.shape[0]
        self._solver = osqp.OSQP()
        self._solver.setup(p, np.zeros(self._nu), a, -np.ones(m), np.ones(m), verbose=False,
                           eps_abs=c.eps, eps_rel=c.eps, max_iter=c.max_iter, polishing=False,
                           warm_starting=True, time_limit=c.time_limit_s, check_termination=5)

    # -------------------------------------------------------------------------------- QP terms
    def qp_terms(self, state: Sequence[float], previous_command: Sequence[float],
                 reference: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """(P, q, A, l, u) of the QP for the current state; P dense symmetric (for checks and CVXPY)."""
        c = self.config
        x0 = np.concatenate([np.asarray(state, dtype=float), np.asarray(previous_command, dtype=float)])
        ref = np.asarray(reference, dtype=float)
        if ref.shape != (c.horizon + 1, 6):
            raise ValueError(f"reference must be (H_p+1, 6) = ({c.horizon + 1}, 6) [P; V], got {ref.shape}")
        q, lower, upper = self.qp_vectors(x0, ref)
        return self._hessian, q, self._a_dense, lower, upper

    def reference_terms(self, reference: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(u_ref, Δu_ref beyond H_u, the offset they give) for a checked ``reference``: what
        :meth:`input_reference`, :meth:`tail_steps` and :meth:`reference_offset` give, each computed
        once (the obstacle MPC needs all three on every solve, and :meth:`qp_vectors` two)."""
        u_ref = self.input_reference(reference)
        tail = self.tail_steps(u_ref)
        return u_ref, tail, self.reference_offset(u_ref, tail)

    def qp_vectors(self, x0: FloatArray, reference: FloatArray,
                   terms: tuple[FloatArray, FloatArray, FloatArray] | None = None,
                   ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """q, l, u for x0 = [P; V; u(k−1)] (9,) and a checked ``reference`` (H_p+1, 6): affine in
        both, so two matrix products each. q = 2 Σ_i Γ_iᵀ Q_s (Φ_i x0 − r_i) (6.6); the bounds are
        |Δu| ≤ a_max T_s, |u(k−1) + S_j ΔU| ≤ u_max and, when needed, |V| ≤ V_max. ``terms``: the
        reference's :meth:`reference_terms`, if the caller has them."""
        q = x0 @ self._q_x0 - reference[1:].reshape(-1) @ self._q_ref
        moved = self._bound_map @ x0
        if self.config.input_reference == "model":
            if terms is None:
                terms = self.reference_terms(reference)
            u_ref, _, offset = terms
            # the tail's known response moves the free prediction: 2 Σ Γ_iᵀ Q_s offset_i
            q += offset[1:].reshape(-1) @ (2.0 * self._gq_flat) - u_ref.reshape(-1) @ self._q_uref
            # R_Δ against the reference's own steps, R_Δ (Δu − Δu_ref)²: against zero it bends a
            # moving reference's plan (measured: 2 mm on a 0.2 Hz, 0.2 m circle at λ = 1).
            # Δu_ref(k) needs u_ref(k−1), before the window: the next step stands in for it
            head = u_ref[:self.config.control_horizon]
            steps = head[1:] - head[:-1]               # np.diff(head, axis=0), without its wrapper
            first = u_ref[1] - u_ref[0] if len(u_ref) > 1 else np.zeros(3)
            q -= 2.0 * self._r_bar * np.concatenate((first, steps.reshape(-1)))
            if self.config.velocity_rows_needed:
                moved = moved.copy()
                moved[2 * self._nu:] += offset[1:, 3:6].reshape(-1)
        return q, self._lower_const - moved, self._upper_const - moved

    def reference_offset(self, u_ref: FloatArray, tail: FloatArray | None = None) -> FloatArray:
        """(H_p+1, 9): what the input beyond H_u adds to Φ_i x0 + Γ_i ΔU under the "model" input
        reference, where u(k+j) = u(k+H_u−1) + u_ref(k+j) − u_ref(k+H_u−1) for j ≥ H_u instead of
        being held (zeros otherwise, and for i ≤ H_u). Why: a held u cannot follow a moving
        reference, and the tail's mismatch, weighted in the cost, bent the first moves (measured on
        a 0.2 Hz circle at λ = 2: 1.5 % amplitude, 6 mm). ``u_ref`` from :meth:`input_reference`;
        ``tail``: its :meth:`tail_steps`, if the caller has them."""
        c = self.config
        if c.input_reference != "model" or c.control_horizon == c.horizon:
            return np.zeros((c.horizon + 1, 9))
        steps = self.tail_steps(u_ref) if tail is None else tail
        return (self._tail_gamma @ steps).reshape(c.horizon + 1, 9)

    def tail_steps(self, u_ref: FloatArray) -> FloatArray:
        """Δu_ref(k+j) = u_ref(k+j) − u_ref(k+j−1), j = H_u..H_p−1, stacked (3 (H_p − H_u),): the
        known input steps beyond H_u under the "model" input reference (:meth:`reference_offset`)."""
        tail = u_ref[self.config.control_horizon - 1:]
        return (tail[1:] - tail[:-1]).reshape(-1)     # np.diff(tail, axis=0), without its wrapper

    def input_reference(self, reference: FloatArray) -> FloatArray:
        """u_ref(k+i), i = 0..H_p−1 (H_p, 3) [m/s] for ``reference`` (H_p+1, 6) [P_d; V_d]: the
        input under which the ZOH (6.1) model with the current Λ_c goes from V_d(k+i) to
        V_d(k+i+1) in one sample, (V_d(k+i+1) − a V_d(k+i)) / (1 − a), a = e^{−λ T_s} per axis.
        A constant V_d gives u_ref = V_d (the "velocity" reference's steady state)."""
        v = reference[:, 3:6]
        return (v[1:] - self._uref_a * v[:-1]) * self._uref_gain

    def solve(self, state: Sequence[float], previous_command: Sequence[float],
              reference: FloatArray) -> MpcSolution:
        """Solve (6.6) for X_p(k|k) = ``state`` [P; V], u(k−1) = ``previous_command`` and the
        reference ``reference`` (H_p+1, 6) of [P_d; V_d] at k..k+H_p. Never raises on solver trouble."""
        c = self.config
        x0 = np.concatenate([np.asarray(state, dtype=float), np.asarray(previous_command, dtype=float)])
        if x0.shape != (9,) or not np.all(np.isfinite(x0)):
            return self._failed(x0, "state or previous command not 9 finite values")
        ref = np.asarray(reference, dtype=float)
        if ref.shape != (c.horizon + 1, 6) or not np.all(np.isfinite(ref)):
            return self._failed(x0, f"reference not ({c.horizon + 1}, 6) finite values")
        if self._solver is None:
            return self._failed(x0, "this LinearMpc was built with with_solver=False: no QP to solve")
        _, q, _, lower, upper = self.qp_terms(state, previous_command, ref)
        self._solver.update(q=q, l=lower, u=upper)
        if self._cold:
            self._solver.warm_start(x=np.zeros(self._nu), y=np.zeros(self._a_dense.shape[0]))
            self._cold = False
        res = self._solver.solve(raise_error=False)
        status = str(res.info.status)
        x = res.x
        usable = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
        if (res.info.status_val not in usable or x is None or not np.all(np.isfinite(x))):
            self._cold = True
            return self._failed(x0, f"OSQP status {status}", res.info.iter, res.info.solve_time)
        # ADMM meets the bounds only to within eps: clip, so that no command leaves its range
        delta_u = clip_to_bounds(x.reshape(c.control_horizon, 3), x0[6:9], c)
        x = delta_u.reshape(-1)
        predicted = np.einsum("iab,b->ia", self.prediction.phi, x0) + np.einsum(
            "iak,k->ia", self.prediction.gamma, x)
        if c.input_reference == "model":
            predicted = predicted + self.reference_offset(self.input_reference(ref))
        return MpcSolution(True, delta_u, x0[6:9] + delta_u[0], predicted, int(res.info.iter),
                           float(res.info.solve_time), status, objective=float(res.info.obj_val))

    def reset_warm_start(self) -> None:
        """Start the next solve from zero primal and dual values (a cold start)."""
        self._cold = True

    def _failed(self, x0: FloatArray, reason: str, iterations: int = 0,
                solve_time: float = 0.0) -> MpcSolution:
        c = self.config
        n = c.horizon + 1
        return MpcSolution(False, np.zeros((c.control_horizon, 3)), np.zeros(3), np.full((n, 9), np.nan),
                           int(iterations), float(solve_time), "failed", reason)


def _read_only(a: FloatArray) -> FloatArray:
    view = a.view()
    view.flags.writeable = False
    return view


def clip_to_bounds(delta_u: FloatArray, previous_command: FloatArray, c: MpcConfig) -> FloatArray:
    """Δu (H_u, 3) clipped to |Δu| ≤ a_max T_s and to |u(k+j)| ≤ u_max along the sequence."""
    out = np.minimum(np.maximum(delta_u, -c.delta_u_max), c.delta_u_max)
    u = np.asarray(previous_command, float).copy()
    if np.abs(u + np.cumsum(out, axis=0)).max() <= c.max_command_mps:
        return out                                  # the usual case: nothing to walk through
    for j in range(out.shape[0]):
        nxt = np.clip(u + out[j], -c.max_command_mps, c.max_command_mps)
        out[j] = nxt - u
        u = nxt
    return out


def csc_coordinates(m: sp.csc_matrix) -> tuple[FloatArray, FloatArray]:
    """Row and column of every stored entry of ``m``, in OSQP's CSC data order."""
    cols = np.repeat(np.arange(m.shape[1]), np.diff(m.indptr))
    return m.indices.copy(), cols
