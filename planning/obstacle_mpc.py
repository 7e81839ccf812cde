"""MPC with obstacle, agent and plane avoidance by sequential convexification (SPEC §5.5, (6.28)–(6.30)).

(6.28) is not a QP: the "outside" constraints are non-convex and the sigmoid costs (6.15)/(6.23)
are neither convex nor quadratic. Each tick solves at most ``convexification_passes`` QPs on the
condensed ΔU problem of planning/linear_mpc.py, each built around linearisation points P̄ (the
previous tick's prediction shifted by one sample, then the last pass's prediction):

* **Hard constraints** (6.19), (6.25), (6.27) become tangent half-spaces nᵀ P ≥ b at P̄
  (planning/obstacles.py; conservative, so a point that satisfies them is outside the true set).
  They are imposed at the H_p nodes and at N_c − 1 interpolated points inside each interval
  (T_sc = T_s / N_c, thesis Fig. 6.5), all linear in ΔU. Planes need no linearisation.
* **Sigmoid costs** (6.15) at the agents and (6.23) at the ellipsoids, on the nodes: the local
  model c(φ̄) + c′ gᵀδ + ½ max(c″, 0) (gᵀδ)² in δ = P − P̄, g = ∇φ(P̄); the negative-curvature part is
  dropped so that the QP stays convex.
* **Hard, then soft** (Algorithm 4): each pass first solves the hard QP (ΔU only, at most
  ``hard_max_iter`` ADMM iterations); when OSQP finds it infeasible or does not solve it, the
  soft QP (6.29)–(6.30) with one slack per constraint type (ellipsoid, agent, plane) and interval,
  shared by all points and obstacles of that type in the interval, s ≥ 0, cost Q s² plus a linear
  ρ s. The linear term makes the penalty exact once ρ exceeds the sum of the multipliers sharing a
  slack; with ρ = 10³ that holds in open scenes but not at a wall with the goal behind it (measured
  duals up to 1.8·10⁴), where a soft solve opens slacks of a few mm although the hard problem is
  feasible. So the hard QP is tried first on every tick (OSQP detects infeasibility in about ten
  iterations) and the soft one serves only when the hard one is infeasible or unsolved; within a
  tick, once the hard one failed, the later passes go soft directly. ``soft`` reports an open slack
  (> ``soft_slack_tol_m``). The two QPs are two OSQP instances: the hard one has a third of the
  variables and needs about half the iterations.

Size. Each interpolated point gets ``slots_per_point`` constraint rows (default 3), filled with
the nearest half-spaces (by distance of P̄ to the tangent plane) among all ellipsoids, agents and
planes, and only those within ``activation_distance_m`` (1 m) of P̄; unused rows are 0 ≥ −∞. The
KKT pattern is therefore fixed and small whatever the scene (3 × 40 slot rows, not one per
obstacle and point), because the refactorisation after each matrix update is, with the ADMM
iterations, what the solve costs; in the open the matrix does not change at all. A point nearer
than 1 m to more than three obstacles is left with the nearest three; the next pass or tick
picks up the rest. A second pass runs only when the plan moved more than ``relinearise_tol_m``
from its linearisation points (the half-spaces are conservative wherever they were taken, so
the pass improves optimality, not safety). The sigmoid curvature is re-sent only with a matrix
update or when it changed by more than a quarter.

Per tick: update q, l, u (and Px/Ax values on the fixed pattern when they changed), warm-started
from that instance's previous primal and dual solution. OSQP's ``time_limit`` counts its update (the
refactorisation) and the iterations; an inaccurate solution, or an iterate cut short by that
limit or by ``max_iter``, is kept only when it satisfies every row to ``iterate_tolerance`` (a
feasible if not optimal plan), and the commands are clipped to their bounds in any case (ADMM
meets bounds only to within eps). A previous command beyond |u| ≤ u_max is clipped to it first.

Fallback: when the QP fails (solver status, time limit without a usable iterate, non-finite
output) or the input is unusable, the result is ``fallback`` with a ``reason``: brake to hover,
u ramping to zero at the Δu limit, which on the (6.1) model stops as fast as the bounds allow.
Never raises in :meth:`ObstacleMpc.solve`; configuration errors raise at construction.

Variables: z = ΔU (3 H_u) for the hard QP, z = [ΔU; s_ellipsoid (H_p); s_agent (H_p); s_plane (H_p)]
for the soft one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.sparse as sp

from planning.linear_mpc import LinearMpc, MpcConfig, MpcSolution, clip_to_bounds, csc_coordinates
from planning.mpc_model import discretise
from planning.obstacles import (
    SF_CONSTRAINT,
    SF_COST,
    AgentState,
    Ellipsoid,
    Plane,
    agent_radius,
    linearise_many,
    sigmoid_terms,
)

FloatArray = np.ndarray
_INF = np.inf       # OSQP's wrapper clamps it to its own OSQP_INFTY
_ELLIPSOID, _AGENT, _PLANE = 0, 1, 2


@dataclass(frozen=True)
class ObstacleMpcConfig:
    """Obstacle-handling parameters. Q_coe = Q_coa = 2, κ = 6, sf_cost = 1.8, sf_con = 1.6 (SPEC §5.6);
    the slack weights are not given by the thesis ([A-33]: 10³–10⁵)."""

    substeps: int = 2
    max_ellipsoids: int = 4
    max_agents: int = 8
    max_planes: int = 6
    slots_per_point: int = 3
    slack_weight: float = 1e4
    slack_linear_weight: float = 1e3
    convexification_passes: int = 2
    relinearise_tol_m: float = 0.15
    activation_distance_m: float = 1.0
    self_radius_m: float = 0.046
    safety_factor: float = SF_CONSTRAINT
    cost_safety_factor: float = SF_COST
    cost_weight: float = 2.0
    cost_steepness: float = 6.0
    soft_slack_tol_m: float = 1e-3
    iterate_tolerance: float = 5e-3
    hard_max_iter: int = 100

    def __post_init__(self) -> None:
        if not (isinstance(self.hard_max_iter, int) and self.hard_max_iter >= 10):
            raise ValueError("obstacle MPC hard_max_iter must be an integer >= 10, "
                             f"got {self.hard_max_iter!r}")
        for name in ("substeps", "convexification_passes", "slots_per_point"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 1 <= v <= 64):
                raise ValueError(f"obstacle MPC {name} must be an integer in 1..64, got {v!r}")
        for name in ("max_ellipsoids", "max_agents", "max_planes"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 0 <= v <= 64):
                raise ValueError(f"obstacle MPC {name} must be an integer in 0..64, got {v!r}")
        for name in ("slack_weight", "slack_linear_weight", "relinearise_tol_m", "soft_slack_tol_m",
                     "activation_distance_m", "iterate_tolerance",
                     "cost_steepness"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"obstacle MPC {name} must be a positive finite number, got {v!r}")
        for name in ("self_radius_m", "cost_weight"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"obstacle MPC {name} must be a finite number >= 0, got {v!r}")
        if not (1.0 <= self.safety_factor <= self.cost_safety_factor):
            raise ValueError("safety factors must satisfy 1 <= sf_con <= sf_cost (SPEC §5.4), got "
                             f"sf_con={self.safety_factor!r}, sf_cost={self.cost_safety_factor!r}")


@dataclass(frozen=True)
class AgentPrediction:
    """Another drone over the horizon: positions (H_p+1, 3) [m] at k..k+H_p, the constraint radius
    r_omin (6.18) and the cost threshold r_th (6.16) per step [m], both growing with its covariance."""

    positions: FloatArray
    constraint_radii: FloatArray
    cost_radii: FloatArray

    def __post_init__(self) -> None:
        # validated once here, at the edge, so that the planner's tick need not re-check each agent
        pos = np.asarray(self.positions, dtype=float)
        con = np.asarray(self.constraint_radii, dtype=float).reshape(-1)
        cost = np.asarray(self.cost_radii, dtype=float).reshape(-1)
        if pos.ndim != 2 or pos.shape[1] != 3 or con.shape != (pos.shape[0],) or cost.shape != con.shape:
            raise ValueError("agent prediction needs positions (n, 3) and radii (n,), got "
                             f"{pos.shape}, {con.shape}, {cost.shape}")
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(con)) and np.all(np.isfinite(cost))):
            raise ValueError("agent prediction positions and radii must be finite")
        if np.min(con) <= 0 or np.any(cost < con):
            raise ValueError("agent prediction radii must be > 0 m with the cost radius at least the "
                             "constraint radius (sf_cost >= sf_con)")
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "constraint_radii", con)
        object.__setattr__(self, "cost_radii", cost)

    @classmethod
    def from_state(cls, agent: AgentState, sample_time_s: float, horizon: int, self_radius_m: float,
                   sf_con: float = SF_CONSTRAINT, sf_cost: float = SF_COST,
                   age_s: float = 0.0) -> AgentPrediction:
        """Constant-velocity prediction (6.20)–(6.21) from ``agent``, first brought forward by
        ``age_s`` (the message's age) so that index 0 is now."""
        if age_s > 0.0:
            a = np.eye(6)
            a[0:3, 3:6] = age_s * np.eye(3)
            agent = AgentState(agent.name, a[0:3] @ np.concatenate([agent.position, agent.velocity]),
                               agent.velocity, a @ agent.covariance @ a.T, agent.stamp_s + age_s,
                               agent.half_size_m)
        pos, sig3 = agent.predict(sample_time_s, horizon)
        return cls(pos, agent_radius(sig3, agent.half_size_m, self_radius_m, sf_con),
                   agent_radius(sig3, agent.half_size_m, self_radius_m, sf_cost))


@dataclass(frozen=True)
class ObstacleSolution:
    """One tick. ``solution`` as in LinearMpc (``ok`` False on fallback, its command and prediction
    then being the brake-to-hover ones); ``soft`` True when a slack opened (Algorithm 4 step 5);
    ``points`` (H_p N_c, 3) the predicted constraint points; ``max_slack`` [m]; ``passes`` QPs
    solved; ``solve_time_s`` OSQP's iteration time summed over them; ``reason`` why it fell back."""

    solution: MpcSolution
    soft: bool
    points: FloatArray
    max_slack: float
    fallback: bool = False
    reason: str = ""
    passes: int = 0
    solve_time_s: float = 0.0
    active_rows: int = field(default=0)
    osqp_time_s: float = 0.0
    """OSQP's run time: its updates (the refactorisations) and solves, summed over the passes."""

    @property
    def command(self) -> FloatArray:
        return self.solution.command

    @property
    def predicted(self) -> FloatArray:
        return self.solution.predicted


class ObstacleMpc:
    """One drone's local planner (Algorithm 4 without step 1, which is planning/time_constant_ekf.py)."""

    def __init__(self, config: MpcConfig | None = None, obstacle_config: ObstacleMpcConfig | None = None,
                 lambda_c: Sequence[float] = (1.0, 1.0, 1.0)) -> None:
        self.base = LinearMpc(config, lambda_c, with_solver=False)
        self.config = self.base.config
        self.oc = obstacle_config or ObstacleMpcConfig()
        c, oc = self.config, self.oc
        self._nu = 3 * c.control_horizon
        self._npts = c.horizon * oc.substeps
        self._k = oc.slots_per_point
        self._nodes = np.arange(c.horizon) * oc.substeps + oc.substeps - 1   # point index of node i+1
        self._interval = np.arange(self._npts) // oc.substeps
        # point p in interval i at fraction (m+1)/N_c: linear interpolation of the agents' nodes
        frac = ((np.arange(self._npts) % oc.substeps) + 1) / oc.substeps
        self._interpolation = np.zeros((self._npts, c.horizon + 1))
        self._interpolation[np.arange(self._npts), self._interval] = 1.0 - frac
        self._interpolation[np.arange(self._npts), self._interval + 1] += frac
        self._build_point_maps()
        self._n_slot = self._npts * self._k
        self._hard = _SlotQp(self, slacks=False)
        self._soft = _SlotQp(self, slacks=True)
        self._last_qp_owner: _SlotQp = self._hard
        self._last_points: FloatArray | None = None
        self._static_key: tuple | None = None
        self._static: tuple = ()

    @property
    def lambda_c(self) -> FloatArray:
        return self.base.lambda_c

    def set_model(self, lambda_c: Sequence[float]) -> None:
        """New Λ_c (6.2)–(6.5): re-discretise; the next solve sends the new matrix values."""
        self.base.set_model(lambda_c)
        self._build_point_maps()
        for qp in (self._hard, self._soft):
            qp.refresh_templates()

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
                # X_p(k+i+(m+1)/N_c) = A_f^(m+1) X_p(k+i) + S_(m+1) u(k+i), u(k+i) = X_pa(k+i+1)[6:9]
                phi[k] = (powers[m] @ pred.phi[i][0:6] + sums[m] @ pred.phi[i + 1][6:9])[0:3]
                gam[k] = (powers[m] @ pred.gamma[i][0:6] + sums[m] @ pred.gamma[i + 1][6:9])[0:3]
        self._pos_phi, self._pos_gamma = phi, gam
        self._pos_phi_flat, self._pos_gamma_flat = phi.reshape(-1, 9), gam.reshape(-1, self._nu)

    # ---------------------------------------------------------------------------- solve
    def solve(self, state: Sequence[float], previous_command: Sequence[float], reference: FloatArray,
              ellipsoids: Sequence[Ellipsoid] = (), agents: Sequence[AgentPrediction] = (),
              planes: Sequence[Plane] = (), self_radius_m: float | None = None) -> ObstacleSolution:
        """One tick of Algorithm 4 (steps 2–6). ``state`` X_p(k|k) = [P; V] [m, m/s], world frame;
        ``previous_command`` u(k−1) [m/s]; ``reference`` (H_p+1, 6) [P_d; V_d] at k..k+H_p;
        ``self_radius_m`` r_d (6.14), default the config's. Never raises: bad input or solver
        trouble gives the brake-to-hover fallback with a reason."""
        no_state = np.full(9, np.nan)
        try:
            x0 = np.concatenate([np.asarray(state, float).reshape(-1),
                                 np.asarray(previous_command, float).reshape(-1)])
        except (TypeError, ValueError) as exc:
            return self._fallback(no_state, f"state or previous command unusable: {exc}")
        if x0.shape != (9,) or not np.all(np.isfinite(x0)):
            return self._fallback(x0 if x0.shape == (9,) else no_state,
                                  "state [P; V] and previous command must be 9 finite values, got "
                                  f"{x0.tolist()}")
        try:
            return self._checked_solve(x0, reference, ellipsoids, agents, planes, self_radius_m)
        except Exception as exc:   # the promise is absolute: nothing leaves the control loop
            return self._fallback(x0, f"planner error: {type(exc).__name__}: {exc}")

    def _checked_solve(self, x0: FloatArray, reference, ellipsoids, agents, planes,
                       self_radius_m) -> ObstacleSolution:
        c, oc = self.config, self.oc
        # a previous command beyond the bound would make the Δu-limited QP infeasible: start from
        # the bound (the command actually sent was clipped there anyway)
        x0 = x0.copy()
        x0[6:9] = np.clip(x0[6:9], -c.max_command_mps, c.max_command_mps)
        try:
            ref = np.asarray(reference, dtype=float)
        except (TypeError, ValueError) as exc:
            return self._fallback(x0, f"reference unusable: {exc}")
        if ref.shape != (c.horizon + 1, 6) or not np.all(np.isfinite(ref)):
            return self._fallback(x0, f"reference must be ({c.horizon + 1}, 6) finite values, got shape "
                                      f"{ref.shape}")
        ellipsoids, agents, planes = tuple(ellipsoids or ()), tuple(agents or ()), tuple(planes or ())
        kinds = ((ellipsoids, Ellipsoid, "ellipsoids"), (agents, AgentPrediction, "agents"),
                 (planes, Plane, "planes"))
        for items, kind, name in kinds:
            bad = [type(x).__name__ for x in items if not isinstance(x, kind)]
            if bad:
                return self._fallback(x0, f"{name} must be {kind.__name__} objects, got {', '.join(bad)}")
        counts = (len(ellipsoids), len(agents), len(planes))
        limits = (oc.max_ellipsoids, oc.max_agents, oc.max_planes)
        if any(n > lim for n, lim in zip(counts, limits, strict=True)):
            return self._fallback(x0, f"at most {limits[0]} ellipsoids, {limits[1]} agents and {limits[2]} "
                                      f"planes, got {counts[0]}, {counts[1]}, {counts[2]}")
        try:
            r_d = oc.self_radius_m if self_radius_m is None else float(self_radius_m)
        except (TypeError, ValueError):
            r_d = math.nan
        if not (math.isfinite(r_d) and r_d >= 0):
            return self._fallback(x0, f"self radius must be a finite number >= 0 m, got {self_radius_m!r}")
        if any(a.positions.shape[0] != c.horizon + 1 for a in agents):
            return self._fallback(x0, f"agents must be AgentPrediction over H_p+1 = {c.horizon + 1} steps "
                                      "(AgentPrediction.from_state or AgentBoard.predictions)")
        return self._solve(x0, ref, ellipsoids, agents, planes, r_d)

    def _solve(self, x0: FloatArray, ref: FloatArray, ellipsoids: Sequence[Ellipsoid],
               agents: Sequence[AgentPrediction], planes: Sequence[Plane], r_d: float) -> ObstacleSolution:
        c, oc = self.config, self.oc
        _, q_base, _, l_base, u_base = self.base.qp_terms(x0[0:6], x0[6:9], ref)
        free = (self._pos_phi_flat @ x0).reshape(-1, 3)
        if self._last_points is not None:
            last = self._last_points
            lin = np.vstack([last[oc.substeps:], np.repeat(last[-1:], oc.substeps, axis=0)])
        else:
            lin = free.copy()
        scene = _Scene.build(self._static_scene(ellipsoids, planes, r_d), agents, self._interpolation,
                             self._npts, self._nodes, len(ellipsoids), len(planes))
        total_time, run_time, iterations, passes = 0.0, 0.0, 0, 0
        res = None
        z = None
        used = self._hard
        hard_failed = False
        for _ in range(oc.convexification_passes):
            block, slot_lower, active = self._slot_rows(lin, free, scene)
            p_sig, q_sig = self._sigmoid_model(lin, free, scene)
            # Algorithm 4: the hard problem first (no slacks: a third of the variables, half the
            # ADMM iterations), the soft one (6.29)–(6.30) when it is infeasible or not solved in
            # ``hard_max_iter`` iterations; once the hard one failed, this tick stays soft
            order = (self._soft,) if hard_failed else (self._hard, self._soft)
            good = False
            for qp in order:
                res, good = qp.solve(block, slot_lower, p_sig, q_base + q_sig, l_base, u_base)
                passes += 1
                total_time += float(res.info.solve_time)
                run_time += float(res.info.run_time)
                iterations += int(res.info.iter)
                if good:
                    used = qp
                    break
                hard_failed = hard_failed or qp is self._hard
            if not good:
                self._last_points = None
                if res.x is None or not np.all(np.isfinite(res.x)):
                    for qp in order:     # a poisoned iterate must not seed the next tick
                        qp.cold_start()
                # otherwise keep the iterate: it is the best warm start the next tick can have
                return self._fallback(x0, f"OSQP status {res.info.status} after {iterations} iterations",
                                      passes=passes, solve_time_s=total_time, osqp_time_s=run_time)
            z = res.x
            new_lin = free + (self._pos_gamma_flat @ z[:self._nu]).reshape(-1, 3)
            moved = float(np.max(np.linalg.norm(new_lin - lin, axis=1)))
            lin = new_lin
            if moved < oc.relinearise_tol_m:
                break
        assert z is not None and res is not None
        self._last_qp_owner = used
        du = clip_to_bounds(z[:self._nu].reshape(c.control_horizon, 3), x0[6:9], c).reshape(-1)
        predicted = (self.base._pred_phi @ x0 + self.base._pred_gamma @ du).reshape(-1, 9)
        dmat = du.reshape(c.control_horizon, 3)
        slack = float(np.max(z[self._nu:], initial=0.0))
        soft = slack > oc.soft_slack_tol_m
        result = MpcSolution(True, dmat, x0[6:9] + dmat[0], predicted, iterations, total_time,
                             str(res.info.status), objective=float(res.info.obj_val))
        self._last_points = lin
        return ObstacleSolution(result, soft, lin, slack, passes=passes,
                                solve_time_s=total_time, active_rows=active, osqp_time_s=run_time)

    def _static_scene(self, ellipsoids: Sequence[Ellipsoid], planes: Sequence[Plane], r_d: float):
        """Ellipsoid shape matrices and plane offsets, recomputed only when the lists change."""
        key = self._static_key
        if (key is not None and key[0] == r_d and len(key[1]) == len(ellipsoids)
                and len(key[2]) == len(planes)
                and all(a is b for a, b in zip(key[1], ellipsoids, strict=True))
                and all(a is b for a, b in zip(key[2], planes, strict=True))):
            return self._static
        oc = self.oc
        n_e, n_p = len(ellipsoids), len(planes)
        ell_c = np.array([e.centre for e in ellipsoids], float).reshape(n_e, 3)
        ell_con = np.array([e.shape_matrix(r_d, oc.safety_factor) for e in ellipsoids]).reshape(n_e, 3, 3)
        ell_cost = np.array([e.shape_matrix(r_d, oc.cost_safety_factor)
                             for e in ellipsoids]).reshape(n_e, 3, 3)
        p_n = np.array([p.normal for p in planes], float).reshape(n_p, 3)
        p_b = np.array([float(np.asarray(p.normal) @ np.asarray(p.point)) + r_d for p in planes]).reshape(n_p)
        self._static = (ell_c, ell_con, ell_cost, p_n, p_b)
        self._static_key = (r_d, tuple(ellipsoids), tuple(planes))
        return self._static

    def last_qp_vectors(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """q, l, u of the last QP solved (with :meth:`qp_matrices`: the whole QP, for checks)."""
        q, lower, upper, _ = self._last_qp_owner.last_qp
        return q, lower, upper

    def last_qp_solution(self) -> FloatArray:
        """OSQP's z = [ΔU; slacks, if the soft problem was solved] of the last QP solved."""
        return self._last_qp_owner.last_qp[3]

    def qp_matrices(self) -> tuple[FloatArray, FloatArray]:
        """The dense P and A of the last QP solved (for checks and the CVXPY comparison)."""
        return self._last_qp_owner.matrices()

    # ---------------------------------------------------------------------------- terms
    def _slot_rows(self, lin: FloatArray, free: FloatArray, scene: _Scene):
        """The ``slots_per_point`` nearest tangent half-spaces at every point, as the slot block
        [nᵀ G | one-hot slack type] (n_slot, nu + 3) and its lower bounds b − nᵀ free."""
        k, nu = self._k, self._nu
        block = np.zeros((self._npts, k, nu + 3))
        lower = np.full((self._npts, k), -_INF)
        if scene.count == 0:
            return block, lower.reshape(-1), 0
        normals, offsets = scene.halfspaces(lin)                    # (npts, C, 3), (npts, C)
        margin = np.einsum("pca,pa->pc", normals, lin) - offsets
        n_c = margin.shape[1]
        if n_c > k:
            # sorted by candidate so that a slot keeps its obstacle from tick to tick (the dual
            # warm start then stays meaningful)
            pick = np.sort(np.argpartition(margin, k - 1, axis=1)[:, :k], axis=1)
            sel_n = np.take_along_axis(normals, pick[:, :, None], axis=1)
            sel_b = np.take_along_axis(offsets, pick, axis=1)
            sel_t = scene.types[pick]
        else:
            sel_n, sel_b = normals, offsets
            sel_t = np.broadcast_to(scene.types, (self._npts, n_c))
        # half-spaces farther than the activation distance from P̄ stay out (zero rows, l = −∞):
        # the matrix then does not change while the drone flies in the open, so OSQP need not
        # refactorise; the relinearisation pass catches a plan that moved much farther than that
        sel_m = np.einsum("pca,pa->pc", sel_n, lin) - sel_b
        near = sel_m < self.oc.activation_distance_m
        n_near = int(np.count_nonzero(near))
        if n_near == 0:
            return block, lower.reshape(-1), 0
        used = sel_n.shape[1]
        sel_n = sel_n * near[:, :, None]
        block[:, :used, :nu] = np.matmul(sel_n, self._pos_gamma)
        # nᵀ (free + G ΔU) + s ≥ b  ⇔  nᵀ G ΔU + s ≥ b − nᵀ free
        lower[:, :used] = np.where(near, sel_b - np.matmul(sel_n, free[:, :, None])[:, :, 0], -_INF)
        pts, slots = np.nonzero(near)
        block[pts, slots, nu + sel_t[pts, slots]] = 1.0
        return block, lower.reshape(-1), n_near

    def _sigmoid_model(self, lin: FloatArray, free: FloatArray, scene: _Scene):
        """Convex local model of (6.15) + (6.23) on the nodes: the ΔU block of P (None when no
        term is live) and q. Per term c′ a + c″⁺ (gᵀe₀) a in q and c″⁺ a aᵀ in P, a = Gᵀ g."""
        nu = self._nu
        if scene.cost_count == 0 or self.oc.cost_weight == 0.0:
            return None, np.zeros(nu)
        pts = lin[self._nodes]
        if scene.work.get("lin") is lin:
            ratio = (self.oc.safety_factor / self.oc.cost_safety_factor) ** 2
            z, grad = scene.cost_from_work(self._nodes, ratio)
        else:
            z, grad = scene.cost_arguments(pts)                     # (nodes, C), (nodes, C, 3)
        _, d1, d2 = sigmoid_terms(z, self.oc.cost_weight, self.oc.cost_steepness)
        # terms whose slope is under a thousandth of the steepest (Q κ / 4) push by nothing that
        # matters against the tracking cost; leaving them out keeps P unchanged in the open
        node, cand = np.nonzero(np.abs(d1) > 2.5e-4 * self.oc.cost_weight * self.oc.cost_steepness)
        if node.size == 0:
            return None, np.zeros(nu)
        g = grad[node, cand]                                        # (T, 3)
        a = np.matmul(g[:, None, :], self._pos_gamma[self._nodes[node]])[:, 0, :]   # (T, nu)
        e0 = np.einsum("ta,ta->t", g, free[self._nodes[node]] - pts[node])
        h = np.maximum(d2[node, cand], 0.0)
        q = (d1[node, cand] + h * e0) @ a
        p = (a * h[:, None]).T @ a
        return p, q

    # ---------------------------------------------------------------------------- fallback
    def _fallback(self, x0: FloatArray, reason: str, passes: int = 0, solve_time_s: float = 0.0,
                  osqp_time_s: float = 0.0) -> ObstacleSolution:
        """Brake to hover: u(k+j) ramps to 0 at the Δu limit; predicted on the (6.1) model."""
        c = self.config
        self._last_points = None
        if not np.all(np.isfinite(x0)):
            # no usable state: a zero velocity command and no prediction
            n = c.horizon + 1
            sol = MpcSolution(False, np.zeros((c.control_horizon, 3)), np.zeros(3), np.full((n, 9), np.nan),
                              0, solve_time_s, "fallback", reason)
            return ObstacleSolution(sol, False, np.full((self._npts, 3), np.nan), 0.0, True, reason, passes,
                                    solve_time_s, osqp_time_s=osqp_time_s)
        u = np.clip(x0[6:9], -c.max_command_mps, c.max_command_mps)
        du_max = c.delta_u_max
        steps = np.zeros((c.control_horizon, 3))
        for j in range(c.control_horizon):
            steps[j] = np.clip(-u, -du_max, du_max)
            u = u + steps[j]
        steps[0] += np.clip(x0[6:9], -c.max_command_mps, c.max_command_mps) - x0[6:9]
        du = steps.reshape(-1)
        pred = self.base.prediction
        predicted = np.einsum("iab,b->ia", pred.phi, x0) + np.einsum("iak,k->ia", pred.gamma, du)
        points = np.einsum("kab,b->ka", self._pos_phi, x0) + np.einsum("kab,b->ka", self._pos_gamma, du)
        sol = MpcSolution(False, steps, x0[6:9] + steps[0], predicted, 0, solve_time_s, "fallback", reason)
        return ObstacleSolution(sol, False, points, 0.0, True, reason, passes, solve_time_s,
                                osqp_time_s=osqp_time_s)


class _SlotQp:
    """One OSQP instance of the planner's QP: the hard problem (ΔU only) or the soft one
    (ΔU and the slacks of (6.29)). Fixed sparsity pattern, value updates only when they changed."""

    def __init__(self, mpc: ObstacleMpc, slacks: bool) -> None:
        self.mpc = mpc
        c, oc = mpc.config, mpc.oc
        nu, k = mpc._nu, mpc._k
        ns = 3 * c.horizon if slacks else 0
        self.nu, self.ns = nu, ns
        nz = nu + ns
        n_base = mpc.base._a_dense.shape[0]
        n_slot = mpc._n_slot
        self.n_base, self.n_slot = n_base, n_slot
        # structural pattern: base rows; slot rows = causal ΔU columns of the point (+ the three
        # slack columns of its interval); slack rows s >= 0 = identity
        mask = np.zeros((n_base + n_slot + ns, nz))
        mask[:n_base, :nu] = mpc.base._a_dense != 0.0
        causal = np.any(mpc._pos_gamma != 0.0, axis=1)                 # (npts, nu)
        for p in range(mpc._npts):
            rows = slice(n_base + p * k, n_base + (p + 1) * k)
            mask[rows, :nu] = causal[p]
            if ns:
                for t in (_ELLIPSOID, _AGENT, _PLANE):
                    mask[rows, nu + t * c.horizon + mpc._interval[p]] = 1.0
        mask[n_base + n_slot:, nu:] = np.eye(ns)
        a_pat = sp.csc_matrix(mask)
        a_pat.sort_indices()
        self.a_pattern = a_pat
        self.a_rows, self.a_cols = csc_coordinates(a_pat)
        # P: the full upper triangle of the ΔU block (the sigmoid terms couple the axes) + slack diagonal
        p_mask = np.zeros((nz, nz))
        p_mask[:nu, :nu] = np.triu(np.ones((nu, nu)))
        p_mask[nu:, nu:] = np.eye(ns)
        p_pat = sp.csc_matrix(p_mask)
        p_pat.sort_indices()
        self.p_rows, self.p_cols = csc_coordinates(p_pat)
        # Ax = template (base and slack rows) with the slot entries scattered in from the slot
        # block B (n_slot, nu + 3) = [nᵀ G | one-hot slack type]; Px likewise for the ΔU block
        in_slot = (self.a_rows >= n_base) & (self.a_rows < n_base + n_slot)
        local = self.a_rows[in_slot] - n_base
        col = self.a_cols[in_slot]
        self.slot_pos = np.flatnonzero(in_slot)
        self.slot_flat = local * (nu + 3) + np.where(col < nu, col, nu + (col - nu) // c.horizon)
        self.du_pos = np.flatnonzero(self.p_cols < nu)
        self.refresh_templates()
        p = sp.csc_matrix((self.px_template, p_pat.indices, p_pat.indptr), shape=(nz, nz))
        a = sp.csc_matrix((self.ax_template, a_pat.indices, a_pat.indptr), shape=mask.shape)
        self.m = a.shape[0]
        self.max_iter = oc.hard_max_iter if not slacks else max(c.max_iter, 400)
        # the soft problem is the degraded mode: its plan need not be as exact as the clearance it
        # restores, and its slack scaling makes ADMM slow, so it runs at a tenfold tolerance
        # (measured: about half the iterations). Seeding it with the hard attempt's ΔU was tried
        # and made it worse (400-iteration stalls): it keeps its own previous solution.
        eps = c.eps if not slacks else min(10.0 * c.eps, 1e-2)
        self.solver = osqp.OSQP()
        self.solver.setup(p, np.zeros(nz), a, -np.full(self.m, _INF), np.full(self.m, _INF), verbose=False,
                          eps_abs=eps, eps_rel=eps, max_iter=self.max_iter, polishing=False,
                          warm_starting=True, time_limit=c.time_limit_s, check_termination=5)
        self.last_ax: FloatArray | None = None
        self.last_px: FloatArray | None = None
        self.last_qp: tuple = ()
        self.slack_q = np.full(ns, oc.slack_linear_weight)
        self.upper_tail = np.full(n_slot + ns, _INF)
        self.lower_tail = np.zeros(ns)

    def refresh_templates(self) -> None:
        """Matrix values that do not change from tick to tick (they change with Λ_c)."""
        mpc, nu, ns = self.mpc, self.nu, self.ns
        a = np.zeros((self.n_base + self.n_slot + ns, nu + ns))
        a[:self.n_base, :nu] = mpc.base._a_dense
        a[self.n_base + self.n_slot:, nu:] = np.eye(ns)
        self.ax_template = a[self.a_rows, self.a_cols]
        p = np.zeros((nu + ns, nu + ns))
        p[:nu, :nu] = mpc.base._hessian
        p[nu:, nu:] = 2.0 * mpc.oc.slack_weight * np.eye(ns)
        self.px_template = p[self.p_rows, self.p_cols]
        self.du_rows, self.du_cols = self.p_rows[self.du_pos], self.p_cols[self.du_pos]
        self.last_ax = self.last_px = None

    def solve(self, block: FloatArray, slot_lower: FloatArray, p_sig: FloatArray | None, q_du: FloatArray,
              l_base: FloatArray, u_base: FloatArray):
        """Send the tick's values and solve; returns (OSQP result, usable)."""
        q = np.concatenate([q_du, self.slack_q]) if self.ns else q_du
        lower = np.concatenate([l_base, slot_lower, self.lower_tail])
        upper = np.concatenate([u_base, self.upper_tail])
        ax = self.ax_template.copy()
        ax[self.slot_pos] = block.reshape(-1)[self.slot_flat]
        px = self.px_template.copy()
        if p_sig is not None:
            px[self.du_pos] += p_sig[self.du_rows, self.du_cols]
        update: dict[str, FloatArray] = {"q": q, "l": lower, "u": upper}
        if self.last_ax is None or not np.array_equal(ax, self.last_ax):
            update["Ax"] = ax
            self.last_ax = ax
        # the sigmoid curvature alone does not justify a refactorisation: it is sent with a
        # matrix update that happens anyway, or when it changed by more than a quarter
        if self.last_px is None or ("Ax" in update and not np.array_equal(px, self.last_px)):
            update["Px"] = px
        elif not np.array_equal(px, self.last_px):
            scale = float(np.max(np.abs(p_sig))) if p_sig is not None else 0.0
            if float(np.max(np.abs(px - self.last_px))) > 0.25 * scale:
                update["Px"] = px
        if "Px" in update:
            self.last_px = px
        self.solver.update(**update)
        res = self.solver.solve(raise_error=False)
        good = (res.x is not None and bool(np.all(np.isfinite(res.x)))
                and (res.info.status_val == osqp.SolverStatus.OSQP_SOLVED
                     or self._usable_iterate(res, lower, upper)))
        if good:
            self.last_qp = (q, lower, upper, res.x.copy())
        return res, good

    def _usable_iterate(self, res, lower: FloatArray, upper: FloatArray) -> bool:
        """An inaccurate solution, or an iterate cut short by the iteration or time limit, is kept
        when it satisfies every row within ``iterate_tolerance`` (m, m/s): a plan that keeps the
        (linearised) clearance, if not quite the optimal one. The soft problem's iterate must also
        have its slacks closed, or it could trade clearance for speed."""
        if res.info.status_val not in (osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
                                       osqp.SolverStatus.OSQP_MAX_ITER_REACHED,
                                       osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED):
            return False
        assert self.last_ax is not None
        a = sp.csc_matrix((self.last_ax, self.a_pattern.indices, self.a_pattern.indptr),
                          shape=self.a_pattern.shape)
        az = a @ res.x
        tol = self.mpc.oc.iterate_tolerance
        feasible = bool(np.all(az >= lower - tol) and np.all(az <= upper + tol))
        return feasible and (self.ns == 0 or float(np.max(res.x[self.nu:])) <= self.mpc.oc.soft_slack_tol_m)

    def cold_start(self) -> None:
        self.solver.warm_start(x=np.zeros(self.nu + self.ns), y=np.zeros(self.m))

    def matrices(self) -> tuple[FloatArray, FloatArray]:
        p = np.zeros((self.nu + self.ns,) * 2)
        a = np.zeros((self.m, self.nu + self.ns))
        assert self.last_px is not None and self.last_ax is not None
        p[self.p_rows, self.p_cols] = self.last_px
        a[self.a_rows, self.a_cols] = self.last_ax
        return p + np.triu(p, 1).T, a


@dataclass(frozen=True)
class _Scene:
    """The obstacles of one tick as arrays: candidates for the half-space slots and cost terms."""

    types: FloatArray               # (C,) int type per candidate
    count: int
    cost_count: int
    ell_centres: FloatArray          # (E, 3)
    ell_con: FloatArray              # (E, 3, 3) constraint shape matrices (6.26)
    ell_cost: FloatArray             # (E, 3, 3) cost shape matrices (6.24)
    agent_centres: FloatArray        # (A, npts, 3) interpolated agent positions
    agent_radii: FloatArray          # (A, npts) interpolated constraint radii
    agent_node_centres: FloatArray   # (A, H_p, 3) at the nodes i = 1..H_p
    agent_cost_radii: FloatArray     # (A, H_p)
    plane_normals: FloatArray        # (Pl, 3)
    plane_offsets: FloatArray        # (Pl,)
    work: dict = field(default_factory=dict)   # halfspaces' intermediates, reused by the cost

    @classmethod
    def build(cls, static: tuple, agents: Sequence[AgentPrediction], interpolation: FloatArray, npts: int,
              nodes: FloatArray, n_e: int, n_p: int) -> _Scene:
        """``interpolation`` (npts, H_p+1) maps values at the nodes k..k+H_p to the constraint points."""
        ell_c, ell_con, ell_cost, p_n, p_b = static
        n_a = len(agents)
        if n_a:
            pos = np.stack([np.asarray(a.positions, float) for a in agents])        # (A, H_p+1, 3)
            rad = np.stack([np.asarray(a.constraint_radii, float) for a in agents])  # (A, H_p+1)
            crad = np.stack([np.asarray(a.cost_radii, float) for a in agents])
            # at the interpolated points (the constraint radius already holds the self radius)
            a_c = np.matmul(interpolation, pos)
            a_r = rad @ interpolation.T
            node_c, node_r = pos[:, 1:], crad[:, 1:]
        else:
            a_c, a_r = np.zeros((0, npts, 3)), np.zeros((0, npts))
            node_c, node_r = np.zeros((0, len(nodes), 3)), np.zeros((0, len(nodes)))
        types = np.array([_ELLIPSOID] * n_e + [_AGENT] * n_a + [_PLANE] * n_p, dtype=int)
        return cls(types, n_e + n_a + n_p, n_e + n_a, ell_c, ell_con, ell_cost, a_c, a_r, node_c, node_r,
                   p_n, p_b)

    def halfspaces(self, lin: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Tangent half-spaces of every candidate at every point: (npts, C, 3), (npts, C)."""
        parts_n, parts_b = [], []
        self.work.clear()
        if self.ell_centres.shape[0]:
            d = lin[None] - self.ell_centres[:, None]                          # (E, npts, 3)
            grad = 2.0 * np.matmul(d, self.ell_con)                            # M symmetric
            g = np.linalg.norm(grad, axis=2)
            if np.any(g < 1e-9):
                # a point at an ellipsoid's centre: the general routine has the fallback direction
                n_e, npts = g.shape
                n, b = linearise_many(np.repeat(self.ell_centres, npts, axis=0),
                                      np.repeat(self.ell_con, npts, axis=0), np.tile(lin, (n_e, 1)))
                parts_n.append(n.reshape(n_e, npts, 3))
                parts_b.append(b.reshape(n_e, npts))
            else:
                phi = 0.5 * np.einsum("epa,epa->ep", d, grad)
                rho = np.sqrt(phi)
                self.work.update(e_phi=phi, e_grad=grad)
                parts_n.append(grad / g[:, :, None])
                parts_b.append((2.0 * rho * (1.0 - rho) + np.einsum("epa,pa->ep", grad, lin)) / g)
        if self.agent_centres.shape[0]:
            d = lin[None] - self.agent_centres                                 # (A, npts, 3)
            dist = np.linalg.norm(d, axis=2)
            # at the centre: push upwards (the general routine's fallback direction)
            safe = dist > 1e-9
            n = np.where(safe[:, :, None], d / np.maximum(dist, 1e-9)[:, :, None], np.array([0.0, 0.0, 1.0]))
            self.work.update(a_dist=dist, a_n=n)
            # tangent plane of the sphere at c + r n: nᵀ P ≥ nᵀ c + r
            parts_n.append(n)
            parts_b.append(np.einsum("kpx,kpx->kp", n, self.agent_centres) + self.agent_radii)
        if self.plane_normals.shape[0]:
            shape = (self.plane_normals.shape[0], lin.shape[0])
            parts_n.append(np.broadcast_to(self.plane_normals[:, None], (*shape, 3)))
            parts_b.append(np.broadcast_to(self.plane_offsets[:, None], shape))
        normals = np.concatenate(parts_n, axis=0).transpose(1, 0, 2)
        offsets = np.concatenate(parts_b, axis=0).T
        if self.ell_centres.shape[0] == 0 or "e_phi" in self.work:
            self.work["lin"] = lin          # the cost may reuse these at the same points
        return normals, offsets

    def cost_from_work(self, nodes: FloatArray, ratio: float) -> tuple[FloatArray, FloatArray]:
        """:meth:`cost_arguments` from :meth:`halfspaces`' intermediates at the node points: the
        cost ellipsoid is the constraint one scaled by sf_cost / sf_con, so φ_cost = ratio φ_con
        with ratio = (sf_con / sf_cost)²; an agent's distance is the same, its threshold differs."""
        n_e = self.ell_centres.shape[0]
        n_a = self.agent_node_centres.shape[0]
        z = np.empty((len(nodes), n_e + n_a))
        grad = np.empty((len(nodes), n_e + n_a, 3))
        if n_e:
            z[:, :n_e] = ratio * self.work["e_phi"][:, nodes].T - 1.0
            grad[:, :n_e] = ratio * self.work["e_grad"][:, nodes].transpose(1, 0, 2)
        if n_a:
            z[:, n_e:] = self.work["a_dist"][:, nodes].T - self.agent_cost_radii.T
            grad[:, n_e:] = self.work["a_n"][:, nodes].transpose(1, 0, 2)
        return z, grad

    def cost_arguments(self, pts: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Sigmoid arguments z and their gradients ∂z/∂P at the nodes: z = φ_th − 1 (6.23) for the
        ellipsoids, z = d − r_th (6.15) for the agents. (nodes, E + A), (nodes, E + A, 3)."""
        n_e = self.ell_centres.shape[0]
        n_a = self.agent_node_centres.shape[0]
        z = np.empty((pts.shape[0], n_e + n_a))
        grad = np.empty((pts.shape[0], n_e + n_a, 3))
        if n_e:
            d = pts[:, None, :] - self.ell_centres[None]                      # (n, E, 3)
            md = np.einsum("eab,neb->nea", self.ell_cost, d)
            z[:, :n_e] = np.einsum("nea,nea->ne", d, md) - 1.0
            grad[:, :n_e] = 2.0 * md
        if n_a:
            d = pts[:, None, :] - self.agent_node_centres.transpose(1, 0, 2)   # (n, A, 3)
            dist = np.maximum(np.linalg.norm(d, axis=2), 1e-6)
            z[:, n_e:] = dist - self.agent_cost_radii.T
            grad[:, n_e:] = d / dist[:, :, None]
        return z, grad
