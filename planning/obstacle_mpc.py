"""MPC with obstacle, agent and plane constraints by sequential convexification (SPEC §5.5, (6.28)–(6.30)).

The QP of planning/linear_mpc.py gains, at every constraint point, half-spaces nᵀ P ≥ b − s:
the tangent planes of planning/obstacles.py linearised at the previous solution's prediction. The
points are the H_p nodes and N_c − 1 interpolated points inside each interval (sample time
T_sc = T_s / N_c, thesis Fig. 6.5), all linear in ΔU. One slack per constraint type and interval
(6.29), penalised by Q_s s² (6.30), bounded 0 ≤ s ≤ 0 for the hard problem and 0 ≤ s ≤ ∞ for the
soft one, so Algorithm 4's "hard, then soft if infeasible" is two bound updates on one set-up QP.
Variables z = [ΔU (3 H_u); s_ellipsoid (H_p); s_agent (H_p); s_plane (H_p)].
Constraint slots are allocated once per type (``max_*``); unused slots get l = −∞.
Not yet here: the sigmoid costs (6.15)/(6.23) (the hard constraints alone keep the clearance).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from planning.linear_mpc import LinearMpc, MpcConfig, MpcSolution, csc_coordinates
from planning.mpc_model import discretise
from planning.obstacles import SF_CONSTRAINT, Ellipsoid, HalfSpace, Plane, sphere_halfspace

FloatArray = np.ndarray
_INF = 1e20


@dataclass(frozen=True)
class ObstacleMpcConfig:
    substeps: int = 2
    max_ellipsoids: int = 4
    max_agents: int = 8
    max_planes: int = 6
    slack_weight: float = 1e4
    convexification_passes: int = 2
    self_radius_m: float = 0.046
    safety_factor: float = SF_CONSTRAINT

    def __post_init__(self) -> None:
        for name in ("substeps", "convexification_passes"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"obstacle MPC {name} must be an integer >= 1, got {v!r}")
        for name in ("max_ellipsoids", "max_agents", "max_planes"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 0 <= v <= 64):
                raise ValueError(f"obstacle MPC {name} must be an integer in 0..64, got {v!r}")
        if not (math.isfinite(self.slack_weight) and self.slack_weight > 0):
            raise ValueError(f"slack weight must be > 0, got {self.slack_weight!r}")
        if not (math.isfinite(self.self_radius_m) and self.self_radius_m >= 0):
            raise ValueError(f"self radius must be >= 0 m, got {self.self_radius_m!r}")


@dataclass(frozen=True)
class ObstacleSolution:
    """``solution`` as in LinearMpc; ``soft`` True when the slacks had to open (Algorithm 4 step 5);
    ``points`` (H_p N_c, 3) the predicted constraint points; ``max_slack`` [m-ish]."""

    solution: MpcSolution
    soft: bool
    points: FloatArray
    max_slack: float


class ObstacleMpc:
    def __init__(self, config: MpcConfig | None = None, obstacle_config: ObstacleMpcConfig | None = None,
                 lambda_c: Sequence[float] = (1.0, 1.0, 1.0)) -> None:
        self.base = LinearMpc(config, lambda_c)
        self.config = self.base.config
        self.oc = obstacle_config or ObstacleMpcConfig()
        c, oc = self.config, self.oc
        self._nu = 3 * c.control_horizon
        self._ns = 3 * c.horizon
        self._npts = c.horizon * oc.substeps
        self._slots = oc.max_ellipsoids + oc.max_agents + oc.max_planes
        self._build_point_maps()
        self._solver: osqp.OSQP | None = None
        self._setup()
        self._last_points: FloatArray | None = None

    # ---------------------------------------------------------------------------- predictions
    def _build_point_maps(self) -> None:
        """P(point) = pos_phi x0 + pos_gamma ΔU for every point (i, m), m = 1..N_c (m = N_c: node i+1)."""
        c, oc = self.config, self.oc
        pred = self.base.prediction
        a_f, b_f = discretise(self.base.lambda_c, c.sample_time_s / oc.substeps)
        phi = np.empty((self._npts, 3, 9))
        gam = np.empty((self._npts, 3, self._nu))
        am = np.eye(6)
        powers, sums = [], []
        s = np.zeros((6, 3))
        for _ in range(oc.substeps):
            s = a_f @ s + b_f
            am = a_f @ am
            powers.append(am.copy())
            sums.append(s.copy())
        for i in range(c.horizon):
            for m in range(oc.substeps):
                k = i * oc.substeps + m
                # X_p(k+i+m/N) = A_f^m X_p(k+i) + S_m u(k+i), u(k+i) = X_pa(k+i+1)[6:9]
                phi[k] = (powers[m] @ pred.phi[i][0:6] + sums[m] @ pred.phi[i + 1][6:9])[0:3]
                gam[k] = (powers[m] @ pred.gamma[i][0:6] + sums[m] @ pred.gamma[i + 1][6:9])[0:3]
        self._pos_phi, self._pos_gamma = phi, gam

    def _setup(self) -> None:
        c, oc = self.config, self.oc
        nz = self._nu + self._ns
        h = np.zeros((nz, nz))
        h[:self._nu, :self._nu] = self.base._hessian
        h[self._nu:, self._nu:] = 2.0 * oc.slack_weight * np.eye(self._ns)
        base_rows = np.hstack([self.base._a_dense, np.zeros((self.base._a_dense.shape[0], self._ns))])
        slack_rows = np.hstack([np.zeros((self._ns, self._nu)), np.eye(self._ns)])
        # half-space rows: pattern = causal ΔU columns (all axes) + its slack column
        n_hs = self._npts * self._slots
        mask = np.zeros((n_hs, nz))
        types = [0] * oc.max_ellipsoids + [1] * oc.max_agents + [2] * oc.max_planes
        for k in range(self._npts):
            cols = np.any(self._pos_gamma[k] != 0.0, axis=0)
            i = k // oc.substeps
            for slot, t in enumerate(types):
                r = k * self._slots + slot
                mask[r, :self._nu] = cols
                mask[r, self._nu + t * c.horizon + i] = 1.0
        full_mask = np.vstack([np.where(base_rows != 0, 1.0, 0.0), mask, slack_rows])
        a_pat = sp.csc_matrix(full_mask)
        a_pat.sort_indices()
        self._a_rows, self._a_cols = csc_coordinates(a_pat)
        self._a_dense = np.vstack([base_rows, mask, slack_rows])   # values fixed per tick below
        self._n_base = base_rows.shape[0]
        p_pat = sp.csc_matrix(np.triu(np.where(h != 0, 1.0, 0.0)))
        p_pat.sort_indices()
        p = sp.csc_matrix((h[csc_coordinates(p_pat)], p_pat.indices, p_pat.indptr), shape=h.shape)
        a = sp.csc_matrix((self._a_dense[self._a_rows, self._a_cols], a_pat.indices, a_pat.indptr),
                          shape=self._a_dense.shape)
        m = a.shape[0]
        self._solver = osqp.OSQP()
        self._solver.setup(p, np.zeros(nz), a, -np.ones(m) * _INF, np.ones(m) * _INF, verbose=False,
                           eps_abs=c.eps, eps_rel=c.eps, max_iter=max(c.max_iter, 400), polishing=False,
                           warm_starting=True, time_limit=c.time_limit_s, check_termination=5)

    # ---------------------------------------------------------------------------- solve
    def solve(self, state: Sequence[float], previous_command: Sequence[float], reference: FloatArray,
              ellipsoids: Sequence[Ellipsoid] = (), agents: Sequence[tuple[FloatArray, float]] = (),
              planes: Sequence[Plane] = ()) -> ObstacleSolution:
        """One tick. ``agents`` are (predicted positions (H_p+1, 3), constraint radius [m]) pairs."""
        c, oc = self.config, self.oc
        x0 = np.concatenate([np.asarray(state, float), np.asarray(previous_command, float)])
        if len(ellipsoids) > oc.max_ellipsoids or len(agents) > oc.max_agents or len(planes) > oc.max_planes:
            raise ValueError(f"at most {oc.max_ellipsoids} ellipsoids, {oc.max_agents} agents and "
                             f"{oc.max_planes} planes, got {len(ellipsoids)}, {len(agents)}, {len(planes)}")
        _, q_base, _, l_base, u_base = self.base.qp_terms(state, previous_command, reference)
        free = np.einsum("kab,b->ka", self._pos_phi, x0)
        # linearisation points: the previous prediction shifted by one interval, else the free response
        if self._last_points is not None:
            last = self._last_points
            lin = np.vstack([last[oc.substeps:], np.repeat(last[-1:], oc.substeps, axis=0)])
        else:
            lin = free.copy()
        q = np.concatenate([q_base, np.zeros(self._ns)])
        masks = [m.shape_matrix(oc.self_radius_m, oc.safety_factor) for m in ellipsoids]
        soft = False
        z = None
        for _ in range(oc.convexification_passes):
            rows_a, rows_l = self._halfspace_rows(lin, free, ellipsoids, masks, agents, planes)
            a_vals = self._a_dense.copy()
            a_vals[self._n_base:self._n_base + rows_a.shape[0], :self._nu] = rows_a
            lower = np.concatenate([l_base, rows_l, np.zeros(self._ns)])
            for hard in (True, False):
                upper = np.concatenate([u_base, np.full(rows_l.shape[0], _INF),
                                        np.zeros(self._ns) if hard else np.full(self._ns, _INF)])
                assert self._solver is not None
                # Ax is re-sent on the soft retry too: sending only the opened bounds was tried and
                # the soft solve then failed in the ceiling test (not understood yet)
                self._solver.update(q=q, l=lower, u=upper, Ax=a_vals[self._a_rows, self._a_cols])
                res = self._solver.solve(raise_error=False)
                good = (res.info.status_val in (osqp.SolverStatus.OSQP_SOLVED,
                                                osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
                        and res.x is not None and np.all(np.isfinite(res.x)))
                if good:
                    z = res.x
                    soft = soft or not hard
                    break
            if z is None:
                break
            lin = free + np.einsum("kab,b->ka", self._pos_gamma, z[:self._nu])
        if z is None:
            self._last_points = None
            fail = self.base._failed(x0, "no feasible solution even with slacks (or solver failure)")
            return ObstacleSolution(fail, True, np.full((self._npts, 3), np.nan), math.inf)
        du = z[:self._nu]
        pred = self.base.prediction
        predicted = np.einsum("iab,b->ia", pred.phi, x0) + np.einsum("iak,k->ia", pred.gamma, du)
        dmat = du.reshape(c.control_horizon, 3)
        result = MpcSolution(True, dmat, x0[6:9] + dmat[0], predicted, int(res.info.iter),
                             float(res.info.solve_time), str(res.info.status))
        self._last_points = lin
        return ObstacleSolution(result, soft, lin, float(np.max(z[self._nu:], initial=0.0)))

    def _halfspace_rows(self, lin: FloatArray, free: FloatArray, ellipsoids, masks, agents, planes):
        oc = self.oc
        n_rows = self._npts * self._slots
        rows = np.zeros((n_rows, self._nu))
        lower = np.full(n_rows, -_INF)
        for k in range(self._npts):
            i = k // oc.substeps
            base = k * self._slots
            hs_list: list[tuple[int, HalfSpace]] = []
            for e_idx, (e, m) in enumerate(zip(ellipsoids, masks, strict=True)):
                hs_list.append((e_idx, e.linearised(lin[k], m)))
            for a_idx, (a_pos, radius) in enumerate(agents):
                frac = (k % oc.substeps + 1) / oc.substeps
                centre = (1 - frac) * a_pos[i] + frac * a_pos[i + 1]
                hs_list.append((oc.max_ellipsoids + a_idx, sphere_halfspace(centre, radius, lin[k])))
            for p_idx, p in enumerate(planes):
                hs_list.append((oc.max_ellipsoids + oc.max_agents + p_idx, p.halfspace(oc.self_radius_m)))
            for slot, hs in hs_list:
                r = base + slot
                # nᵀ (free + G ΔU) + s ≥ b  ⇔  nᵀ G ΔU + s ≥ b − nᵀ free
                rows[r] = hs.normal @ self._pos_gamma[k]
                lower[r] = hs.offset - float(hs.normal @ free[k])
        return rows, lower
