"""MPC with obstacle, agent and plane avoidance by sequential convexification (SPEC §5.5, (6.28)–(6.30)).

(6.28) is not a QP: the "outside" constraints are non-convex and the sigmoid costs (6.15)/(6.23)
are neither convex nor quadratic. Each tick solves at most ``convexification_passes`` QPs on the
condensed ΔU problem of planning/mpc/linear_mpc.py, each built around linearisation points P̄ (the
previous tick's prediction shifted by one sample, then the last pass's prediction):

* **Hard constraints** (6.19), (6.25), (6.27) become tangent half-spaces nᵀ P ≥ b at P̄
  (planning/scene/obstacles.py; conservative, so a point that satisfies them is outside the true set).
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

Size. Each interpolated point gets ``slots_per_point`` constraint rows (default 3), filled with the
nearest half-spaces (by distance of P̄ to the tangent plane) among all ellipsoids, agents and
planes, and only those within ``activation_distance_m`` (1 m) of P̄; unused rows are 0 ≥ −10⁶
(finite, so that OSQP's row types, hence its ρ, never change). The KKT pattern is therefore fixed
and small whatever the scene (3 × 40 slot rows, not one per obstacle and point), because the
refactorisation after each matrix update is, with the ADMM iterations, what the solve costs; in the
open the matrix does not change at all. A point nearer than 1 m to more than three obstacles is
left with the nearest three; the next pass or tick picks up the rest. A second pass runs only when
the plan moved more than ``relinearise_tol_m`` from its linearisation points (the half-spaces are
conservative wherever they were taken, so the pass improves optimality, not safety). The sigmoid
curvature is re-sent only with a matrix update or when it changed by more than a quarter.

Per tick: update q, l, u (and Px/Ax values on the fixed pattern when they changed), warm-started
from that instance's previous primal and dual solution. The hard QP runs without OSQP's Ruiz
scaling, which OSQP redoes on every matrix update (more than half of the update's cost; its rows
are metres and m/s of order one, and its iterations stayed the same); the soft QP keeps it. OSQP's
``time_limit`` counts its update (the refactorisation) and the iterations.

Answers that are right. ADMM's answer, solved at eps = 1e-3, inaccurate, or cut short by
the time limit or ``max_iter``, is never applied as it is: it seeds planning/mpc/qp_polish.py, which
solves the QP on the active set it suggests and applies the result only with its KKT certificate
(every row met to 1e-7, every multiplier of the right sign: the optimum). Measured before on the
swap4 scenario against Clarabel at 1e-10: "solved" answers up to 0.19 m/s from the optimum's first
move, inaccurate and iteration-limited ones up to 0.38 m/s and 5 mm outside their rows. With no
certified answer from the hard or the soft QP, the fallbacks are, in order: the last plan shifted
by one sample when it meets every row of this tick's hard QP (at most ``MAX_SHIFTED_PLANS`` in a
row; ``shifted`` says so), then the brake below. The commands are clipped to their bounds in any
case. A previous command beyond |u| ≤ u_max is clipped to it first.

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

from groundstation.control.math.frozen_records import fast_init
from groundstation.planning.mpc.linear_mpc import (
    LinearMpc,
    MpcConfig,
    MpcSolution,
    clip_to_bounds,
    csc_coordinates,
)
from groundstation.planning.mpc.mpc_model import discretise
from groundstation.planning.mpc.qp_polish import feasible, polish
from groundstation.planning.mpc.qp_reference import QpRecord
from groundstation.planning.scene.agent_prediction import AgentPrediction
from groundstation.planning.scene.obstacles import (
    CRAZYFLIE_HALF_SIZE_M,
    SF_CONSTRAINT,
    SF_COST,
    Ellipsoid,
    Plane,
)

FloatArray = np.ndarray
_INF = 1e30         # OSQP_INFTY: what OSQP reads as no bound
MAX_SHIFTED_PLANS = 3
"""Shifted previous plans applied in a row at most before the planner brakes (0.3 s at T_s 0.1)."""
_FAR = 1e6          # the lower bound of an unused slot row: an inequality that never binds, so
                    # that OSQP's row type (and its ρ, whose change means a refactorisation) stays
_ELLIPSOID, _AGENT, _PLANE = 0, 1, 2
MAX_ELLIPSOIDS = 4
"""Ellipsoid slots of the planner's fixed QP (:attr:`ObstacleMpcConfig.max_ellipsoids`'s default, the
one the pipeline flies): a configuration or an API request with more obstacles is refused."""
#: OSQP outcomes whose iterate can seed the certified polish (qp_polish.py)
_ITERATE_STATUSES = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
                     osqp.SolverStatus.OSQP_MAX_ITER_REACHED, osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED)


@dataclass(frozen=True)
class ObstacleMpcConfig:
    """Obstacle-handling parameters. Q_coe = Q_coa = 2, κ = 6, sf_cost = 1.8, sf_con = 1.6 (SPEC §5.6);
    the slack weights are not given by the thesis ([A-33]: 10³–10⁵)."""

    substeps: int = 2
    max_ellipsoids: int = MAX_ELLIPSOIDS
    max_agents: int = 8
    max_planes: int = 6
    slots_per_point: int = 3
    slack_weight: float = 1e4
    slack_linear_weight: float = 1e3
    convexification_passes: int = 2
    relinearise_tol_m: float = 0.15
    activation_distance_m: float = 1.0
    self_radius_m: float = CRAZYFLIE_HALF_SIZE_M
    safety_factor: float = SF_CONSTRAINT
    cost_safety_factor: float = SF_COST
    cost_weight: float = 2.0
    cost_steepness: float = 6.0
    soft_slack_tol_m: float = 1e-3
    hard_max_iter: int = 100
    agent_velocity_memory_s: float | None = 0.5
    """Time constant [s] of another drone's velocity error in its predicted uncertainty
    (groundstation.planning.scene.obstacles.velocity_growth); None: the thesis's (6.21), the error kept over
    the whole
    horizon. Measured in hover and take-off: the KF's velocity error is white (autocorrelation
    under 0.01 s; 1.5 cm/s, the KF claims 2.7), not a velocity the drone has, so half a second of
    it is kept (a velocity change the board has not seen yet: the state's age and the planner's
    period). Two drones 0.3 m apart off their columns during take-off: 14 cm with None, 5 cm with
    1 s (1/λ of the (6.1) response), 2.3 cm with 0.5 s, 1.1 cm with 0.3 s (lockstep)."""
    agent_cost_normalised: bool = True
    """The agent cost (6.15) on the argument the ellipsoid cost (6.23) uses, z = d²/r_th² − 1
    (the agent is the sphere of radius r_th), so that κ = 6 means the same for both; False: as
    printed, z = d − r_th in metres, where κ = 6 /m makes the cost live 0.5 m beyond r_th (for
    an ellipsoid of 0.4 m half-axes it is about 0.1 m): two drones 0.3 m apart (r_th 0.17 m)
    were pushed 0.2 m apart by it during take-off."""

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
                     "activation_distance_m",
                     "cost_steepness"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"obstacle MPC {name} must be a positive finite number, got {v!r}")
        for name in ("self_radius_m", "cost_weight"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"obstacle MPC {name} must be a finite number >= 0, got {v!r}")
        m = self.agent_velocity_memory_s
        if m is not None and not (isinstance(m, (int, float)) and math.isfinite(m) and m > 0):
            raise ValueError("obstacle MPC agent_velocity_memory_s must be None or a positive number of "
                             f"seconds, got {m!r}")
        if not (1.0 <= self.safety_factor <= self.cost_safety_factor):
            raise ValueError("safety factors must satisfy 1 <= sf_con <= sf_cost (SPEC §5.4), got "
                             f"sf_con={self.safety_factor!r}, sf_cost={self.cost_safety_factor!r}")


@fast_init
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
    shifted: bool = False
    """No certified optimum this tick: the previous plan shifted by one sample, feasible on this
    tick's constraints (``reason`` says why); ``fallback`` stays False, the plan is a safe one."""

    @property
    def command(self) -> FloatArray:
        return self.solution.command

    @property
    def predicted(self) -> FloatArray:
        return self.solution.predicted


class ObstacleMpc:
    """One drone's local planner (Algorithm 4 without step 1, which is planning/mpc/time_constant_ekf.py)."""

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
        self._node_slice = slice(oc.substeps - 1, None, oc.substeps)       # the same, as a view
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
        self._static: _Static | None = None
        self._point_index = np.arange(self._npts)[None, :]
        self._zero_block = np.zeros((self._npts, self._k, self._nu))
        self._far_lower = np.full(self._n_slot, -_FAR)
        self._last_du: FloatArray | None = None
        self._shifts = 0
        self.qp_log: list[QpRecord] | None = None
        """Opt-in (a bench's): set to a list and every tick appends its QP and what it applied
        (planning/mpc/qp_reference.py: :func:`~groundstation.planning.mpc.qp_reference.mpc_accuracy` judges
        them)."""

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
        # the same for the known input steps beyond H_u ("model" input reference)
        pred_tail = self.base.tail_gamma
        n_tail = pred_tail.shape[2]
        tail_map = np.empty((self._npts, 3, n_tail))
        for i in range(c.horizon):
            for m in range(oc.substeps):
                k = i * oc.substeps + m
                tail_map[k] = (powers[m] @ pred_tail[i][0:6] + sums[m] @ pred_tail[i + 1][6:9])[0:3]
        self._pos_tail_flat = tail_map.reshape(-1, n_tail)
        self._pos_phi, self._pos_gamma = phi, gam
        self._node_gamma = np.ascontiguousarray(gam[oc.substeps - 1::oc.substeps])   # (H_p, 3, nu)
        self._pos_phi_flat, self._pos_gamma_flat = phi.reshape(-1, 9), gam.reshape(-1, self._nu)

    # ---------------------------------------------------------------------------- solve
    def solve(self, state: Sequence[float], previous_command: Sequence[float], reference: FloatArray,
              ellipsoids: Sequence[Ellipsoid] = (), agents: Sequence[AgentPrediction] = (),
              planes: Sequence[Plane] = (), self_radius_m: float | None = None) -> ObstacleSolution:
        """One tick of Algorithm 4 (steps 2–6). ``state`` X_p(k|k) = [P; V] [m, m/s], world frame;
        ``previous_command`` u(k−1) [m/s]; ``reference`` (H_p+1, 6) [P_d; V_d] at k..k+H_p;
        ``self_radius_m`` r_d (6.14), default the config's. Never raises: bad input or solver
        trouble gives the brake-to-hover fallback with a reason."""
        try:
            x0 = np.concatenate([np.asarray(state, float).reshape(-1),
                                 np.asarray(previous_command, float).reshape(-1)])
        except (TypeError, ValueError) as exc:
            return self._fallback(np.full(9, np.nan), f"state or previous command unusable: {exc}")
        if x0.shape != (9,) or not np.isfinite(x0).all():
            return self._fallback(x0 if x0.shape == (9,) else np.full(9, np.nan),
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
        x0[6:9] = np.minimum(np.maximum(x0[6:9], -c.max_command_mps), c.max_command_mps)
        try:
            ref = np.asarray(reference, dtype=float)
        except (TypeError, ValueError) as exc:
            return self._fallback(x0, f"reference unusable: {exc}")
        if ref.shape != (c.horizon + 1, 6) or not np.isfinite(ref).all():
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
        terms = self.base.reference_terms(ref) if c.input_reference == "model" else None
        q_base, l_base, u_base = self.base.qp_vectors(x0, ref, terms)
        free = (self._pos_phi_flat @ x0).reshape(-1, 3)
        offset = None
        if terms is not None and c.control_horizon < c.horizon:
            # beyond H_u the input follows u_ref (LinearMpc.reference_offset): the points' free
            # motion includes it, so the constraints judge the plan that the cost judges
            _, tail, offset = terms
            free = free + (self._pos_tail_flat @ tail).reshape(-1, 3)
        if self._last_points is not None:
            last = self._last_points
            lin = np.concatenate((last[oc.substeps:], last[-1:].repeat(oc.substeps, axis=0)))
        else:
            lin = free
        scene = _Scene.build(self._static_scene(ellipsoids, planes, r_d), agents, self._interpolation,
                             oc.agent_cost_normalised)
        total_time, run_time, iterations, passes = 0.0, 0.0, 0, 0
        res = None
        z = None
        used = self._hard
        hard_failed = hard_tried = False
        for _ in range(oc.convexification_passes):
            slots = self._slot_rows(lin, free, scene)
            p_sig, q_sig = self._sigmoid_model(lin, free, scene)
            # Algorithm 4: the hard problem first (no slacks: a third of the variables, half the
            # ADMM iterations), the soft one (6.29)–(6.30) when it is infeasible or not solved in
            # ``hard_max_iter`` iterations; once the hard one failed, this tick stays soft
            order = (self._soft,) if hard_failed else (self._hard, self._soft)
            good = False
            q_du = q_base + q_sig if q_sig is not None else q_base
            for qp in order:
                res, good = qp.solve(slots, p_sig, q_du, l_base, u_base)
                hard_tried = hard_tried or qp is self._hard
                passes += 1
                total_time += res.solve_time
                run_time += res.run_time
                iterations += res.iterations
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
                why = f"OSQP status {res.status} after {iterations} iterations, no certified optimum"
                out = self._shifted_plan(x0, free, offset, why, passes, total_time, run_time, hard_tried)
                if out is None:
                    out = self._fallback(x0, why, passes=passes, solve_time_s=total_time,
                                         osqp_time_s=run_time)
                    if self.qp_log is not None:
                        self._record(order[-1], None, out.solution.delta_u[0], res.status, "brake")
                return out
            z = res.x
            new_lin = free + (self._pos_gamma_flat @ z[:self._nu]).reshape(-1, 3)
            step = new_lin - lin
            moved = float(np.einsum("pa,pa->p", step, step).max())
            lin = new_lin
            if moved < oc.relinearise_tol_m**2:
                break
        assert z is not None and res is not None
        self._last_qp_owner = used
        dmat = clip_to_bounds(z[:self._nu].reshape(c.control_horizon, 3), x0[6:9], c)
        predicted = self.base.predicted_states(x0, dmat.reshape(-1))
        if offset is not None:
            predicted = predicted + offset
        slack = float(z[self._nu:].max()) if used.ns else 0.0
        soft = slack > oc.soft_slack_tol_m
        result = MpcSolution(True, dmat, x0[6:9] + dmat[0], predicted, iterations, total_time,
                             res.status, objective=res.objective)
        self._last_points = lin
        self._last_du, self._shifts = dmat, 0
        if self.qp_log is not None:
            self._record(used, np.concatenate((dmat.reshape(-1), z[self._nu:])), dmat[0], res.status, "qp",
                         soft)
        return ObstacleSolution(result, soft, lin, max(slack, 0.0), passes=passes,
                                solve_time_s=total_time, active_rows=slots.active, osqp_time_s=run_time)

    def _shifted_plan(self, x0: FloatArray, free: FloatArray, offset: FloatArray | None, why: str,
                      passes: int, solve_time: float, run_time: float,
                      hard_tried: bool) -> ObstacleSolution | None:
        """The fallback before braking: the last applied plan one sample on (Δu(k+1..), then 0),
        if it satisfies every row of this tick's hard QP (tangent half-spaces, wherever they were
        taken, are conservative: a plan that meets them keeps its clearance) and fewer than
        :data:`MAX_SHIFTED_PLANS` plans in a row were shifted ones. None otherwise."""
        if self._last_du is None or self._shifts >= MAX_SHIFTED_PLANS or not hard_tried:
            return None
        dmat = np.vstack((self._last_du[1:], np.zeros((1, 3))))
        hard = self._hard
        _, lower, upper, _ = hard.tried
        _, a = hard.matrices()
        if not feasible(a, lower, upper, dmat.reshape(-1)):
            return None
        du = dmat.reshape(-1)
        predicted = self.base.predicted_states(x0, du)
        if offset is not None:
            predicted = predicted + offset
        points = free + (self._pos_gamma_flat @ du).reshape(-1, 3)
        self._last_points, self._last_du = points, dmat
        self._shifts += 1
        reason = f"previous plan shifted ({why})"
        if self.qp_log is not None:
            self._record(hard, du, dmat[0], "shifted", "shifted")
        sol = MpcSolution(True, dmat, x0[6:9] + dmat[0], predicted, 0, solve_time, "shifted", reason)
        return ObstacleSolution(sol, False, points, 0.0, passes=passes, solve_time_s=solve_time,
                                osqp_time_s=run_time, reason=reason, shifted=True)

    def _record(self, qp: _SlotQp, z: FloatArray | None, first_move: FloatArray, status: str, kind: str,
                soft: bool = False) -> None:
        """Append this tick's QP (the one ``qp`` last solved) to :attr:`qp_log`."""
        assert self.qp_log is not None
        q, lower, upper, _ = qp.tried
        p, a = qp.matrices()
        self.qp_log.append(QpRecord(sp.csc_matrix(p), q.copy(), sp.csc_matrix(a), lower.copy(), upper.copy(),
                                    None if z is None else z.copy(), np.asarray(first_move, float).copy(),
                                    self._nu, status, kind, soft))

    def _static_scene(self, ellipsoids: Sequence[Ellipsoid], planes: Sequence[Plane], r_d: float) -> _Static:
        """The ellipsoids and planes as arrays, rebuilt only when the lists change."""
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
        p_n = np.array([p.normal for p in planes], float).reshape(n_p, 3)
        p_b = np.array([float(np.asarray(p.normal) @ np.asarray(p.point)) + r_d for p in planes]).reshape(n_p)
        npts, nodes = self._npts, len(self._nodes)
        self._static = _Static(
            n_e, n_p, np.ascontiguousarray(np.broadcast_to(ell_c[:, None], (n_e, npts, 3))),
            ell_con, np.linalg.inv(ell_con) if n_e else np.zeros((0, 3, 3)), p_n, p_b,
            # the cost ellipsoid is the constraint one scaled by sf_cost / sf_con: φ_cost = ratio φ_con
            (oc.safety_factor / oc.cost_safety_factor) ** 2, np.full((n_e, nodes), -1.0),
            np.zeros((n_e, nodes)))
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
        """The dense P and A of the last QP solved (for checks and the CVXPY comparison; copies)."""
        p, a = self._last_qp_owner.matrices()
        return p.copy(), a.copy()

    # ---------------------------------------------------------------------------- terms
    def _slot_rows(self, lin: FloatArray, free: FloatArray, scene: _Scene) -> _Slots:
        """The ``slots_per_point`` nearest tangent half-spaces at every point: their rows nᵀ G
        (npts, k, nu), lower bounds b − nᵀ free (npts k,) and slack types, zero rows and a far
        lower bound where a slot is unused (so that OSQP's row types, hence its ρ, never change)."""
        k, nu = self._k, self._nu
        if scene.count == 0:
            return _Slots(self._zero_block, self._far_lower, None, None, 0)
        normals, margin = scene.halfspaces(lin)                     # (C, npts, 3), (C, npts)
        n_c = margin.shape[0]
        if n_c > k:
            # sorted by candidate so that a slot keeps its obstacle from tick to tick (the dual
            # warm start then stays meaningful)
            pick = margin.argpartition(k - 1, axis=0)[:k]                             # (k, npts)
            pick.sort(axis=0)
            sel_m = margin[pick, self._point_index]
            sel_n = normals[pick, self._point_index]
            sel_t = scene.types[pick]
        else:
            sel_m, sel_n = margin, normals
            sel_t = np.broadcast_to(scene.types[:, None], margin.shape)
        # half-spaces farther than the activation distance from P̄ stay out (zero rows): the
        # matrix then does not change while the drone flies in the open, so OSQP need not
        # refactorise; the relinearisation pass catches a plan that moved much farther than that
        near = sel_m < self.oc.activation_distance_m
        n_near = int(np.count_nonzero(near))
        if n_near == 0:
            return _Slots(self._zero_block, self._far_lower, None, None, 0)
        sel_n = sel_n * near[:, :, None]
        # nᵀ (free + G ΔU) + s ≥ b  ⇔  nᵀ G ΔU + s ≥ b − nᵀ free = nᵀ (P̄ − free) − margin
        low = np.where(near, np.einsum("spa,pa->sp", sel_n, lin - free) - sel_m, -_FAR)
        rows = np.matmul(sel_n.transpose(1, 0, 2), self._pos_gamma)                   # (npts, used, nu)
        used = sel_n.shape[0]
        if used < k:
            block = np.zeros((self._npts, k, nu))
            block[:, :used] = rows
            lower = np.full((self._npts, k), -_FAR)
            lower[:, :used] = low.T
            near_full = np.zeros((self._npts, k), dtype=bool)
            near_full[:, :used] = near.T
            types = np.zeros((self._npts, k), dtype=int)
            types[:, :used] = sel_t.T
            return _Slots(block, lower.reshape(-1), near_full, types, n_near)
        return _Slots(rows, low.T.reshape(-1), near.T, sel_t.T, n_near)

    def _sigmoid_model(self, lin: FloatArray, free: FloatArray, scene: _Scene):
        """Convex local model of (6.15) + (6.23) on the nodes: the ΔU block of P (None when no
        term is live) and q (None likewise). Per term c′ a + c″⁺ (gᵀe₀) a in q and c″⁺ a aᵀ in P,
        a = Gᵀ g, from :meth:`_Scene.halfspaces`' intermediates at the node points."""
        if scene.n_round == 0 or self.oc.cost_weight == 0.0:
            return None, None
        z, grad = scene.cost_arguments(self._node_slice)            # (R, H_p), (R, H_p, 3)
        oc = self.oc
        # with t = tanh(κ z / 2): s = (1 − t) / 2 is Q's share, c′ = −(Q κ / 4)(1 − t²) and
        # c″ = (Q κ² / 4) t (1 − t²) (the derivatives of sigmoid_terms, in t)
        t = np.tanh((0.5 * oc.cost_steepness) * z)
        u = 1.0 - t * t
        # terms whose slope is under a thousandth of the steepest (Q κ / 4) push by nothing that
        # matters against the tracking cost; leaving them out keeps P unchanged in the open
        live = u > 1e-3
        if not live.any():
            return None, None
        u = np.where(live, u, 0.0)
        d1 = (-0.25 * oc.cost_weight * oc.cost_steepness) * u
        h = np.maximum((0.25 * oc.cost_weight * oc.cost_steepness**2) * t * u, 0.0)      # c″⁺
        # all (candidate, node) terms at once, the dead ones with zero weights: a fixed-size product
        # is cheaper here than gathering the live ones
        a = np.matmul(grad[:, :, None, :], self._node_gamma)[:, :, 0, :].reshape(-1, self._nu)   # (R H_p, nu)
        ns = self._node_slice
        e0 = np.einsum("rna,na->rn", grad, free[ns] - lin[ns])
        h = h.reshape(-1)
        return a.T @ (a * h[:, None]), (d1 + h.reshape(d1.shape) * e0).reshape(-1) @ a

    # ---------------------------------------------------------------------------- fallback
    def brake_to_hover(self, state: Sequence[float], previous_command: Sequence[float],
                       reason: str) -> ObstacleSolution:
        """The fallback plan (brake to hover from u(k−1)) for ``state`` [P; V], with ``reason``: for
        a caller whose plan never came (a late or stopped planner worker)."""
        x0 = np.concatenate([np.asarray(state, float).reshape(-1),
                             np.asarray(previous_command, float).reshape(-1)])
        return self._fallback(x0 if x0.shape == (9,) else np.full(9, np.nan), reason)

    def _fallback(self, x0: FloatArray, reason: str, passes: int = 0, solve_time_s: float = 0.0,
                  osqp_time_s: float = 0.0) -> ObstacleSolution:
        """Brake to hover: u(k+j) ramps to 0 at the Δu limit; predicted on the (6.1) model."""
        c = self.config
        self._last_points = self._last_du = None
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


class _Osqp:
    """A thin handle on one OSQP 1.x solver for the planner's hot path. The Python wrapper's
    ``update`` looks up OSQP_INFTY through importlib on every call and ``solve`` copies every info
    field into a namespace (measured together: about 0.1 ms of a 1 ms tick); this calls the
    extension object the wrapper holds when it is there (osqp 1.x), bounds already clamped, and
    reads only the fields the planner uses. Anything else goes through the public API."""

    def __init__(self, p: sp.csc_matrix, a: sp.csc_matrix, lower: FloatArray, upper: FloatArray,
                 **settings) -> None:
        self.public = osqp.OSQP()
        self.public.setup(p, np.zeros(p.shape[0]), a, lower, upper, **settings)
        self._ext = getattr(self.public, "_solver", None)
        if not all(hasattr(self._ext, n) for n in ("update_data_vec", "update_data_mat", "solve", "info",
                                                    "solution")):
            self._ext = None

    def update(self, q: FloatArray, lower: FloatArray, upper: FloatArray, px: FloatArray | None,
               ax: FloatArray | None) -> None:
        if self._ext is None:
            kwargs = {"q": q, "l": lower, "u": upper}
            if px is not None:
                kwargs["Px"] = px
            if ax is not None:
                kwargs["Ax"] = ax
            self.public.update(**kwargs)
            return
        self._ext.update_data_vec(q=q, l=lower, u=upper)
        if px is not None or ax is not None:
            self._ext.update_data_mat(P_x=px, P_i=None, A_x=ax, A_i=None)

    def solve(self) -> _QpResult:
        if self._ext is None:
            res = self.public.solve(raise_error=False)
            info, x, y = res.info, res.x, res.y
        else:
            self._ext.solve()
            info, x, y = self._ext.info, self._ext.solution.x, self._ext.solution.y
        return _QpResult(None if x is None else np.array(x), info.status_val, str(info.status),
                         int(info.iter), float(info.solve_time), float(info.run_time), float(info.obj_val),
                         None if y is None else np.array(y))

    def warm_start(self, x: FloatArray, y: FloatArray) -> None:
        self.public.warm_start(x=x, y=y)


@fast_init
@dataclass(frozen=True)
class _QpResult:
    x: FloatArray | None
    status_val: int
    status: str
    iterations: int
    solve_time: float
    run_time: float
    objective: float
    y: FloatArray | None = None
    certified: bool = False
    """x is the QP's optimum with its KKT certificate (planning/mpc/qp_polish.py), not ADMM's iterate."""


@fast_init
@dataclass(frozen=True)
class _Slots:
    """The slot rows of one pass: ΔU coefficients (npts, k, nu), lower bounds (npts k,), which
    slots hold a half-space and of which type (npts, k) (None when none does), and their count."""

    block: FloatArray
    lower: FloatArray
    near: FloatArray | None
    types: FloatArray | None
    active: int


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
        n_base = mpc.base.constraint_matrix.shape[0]
        n_slot = mpc._n_slot
        self.n_base, self.n_slot = n_base, n_slot
        # structural pattern: base rows; slot rows = causal ΔU columns of the point (+ the three
        # slack columns of its interval); slack rows s >= 0 = identity
        mask = np.zeros((n_base + n_slot + ns, nz))
        mask[:n_base, :nu] = mpc.base.constraint_matrix != 0.0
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
        # Ax = template (base and slack rows) with the slot entries scattered in: the ΔU ones from
        # the slot block (npts, k, nu), the slack ones (soft QP) from the slots' one-hot types
        in_slot = (self.a_rows >= n_base) & (self.a_rows < n_base + n_slot)
        local = self.a_rows[in_slot] - n_base
        col = self.a_cols[in_slot]
        is_du = col < nu
        self.slot_du_pos = np.flatnonzero(in_slot)[is_du]
        self.slot_du_flat = local[is_du] * nu + col[is_du]
        self.slot_s_pos = np.flatnonzero(in_slot)[~is_du]
        self.slot_s_row = local[~is_du]
        self.slot_s_type = (col[~is_du] - nu) // c.horizon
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
        # Ruiz scaling is redone by OSQP on every matrix update (measured 0.23 of 0.40 ms per
        # update); the hard QP's rows are all metres or m/s of order one, so it runs unscaled
        # (iterations measured the same or fewer); the soft one's slack weights need the scaling
        self.lower_tail = np.zeros(ns)
        self.upper_tail = np.full(n_slot + ns, _INF)
        lower0 = np.concatenate((np.full(n_base, -_INF), np.full(n_slot, -_FAR), self.lower_tail))
        self.solver = _Osqp(p, a, lower0, np.full(self.m, _INF), verbose=False, eps_abs=eps, eps_rel=eps,
                            max_iter=self.max_iter, polishing=False, warm_starting=True,
                            time_limit=c.time_limit_s, check_termination=5, scaling=10 if slacks else 0)
        self.last_block: FloatArray | None = None
        self.last_near: FloatArray | None = None
        self.last_types: FloatArray | None = None
        self.last_ax: FloatArray | None = None
        self.last_px: FloatArray | None = None
        self.last_qp: tuple = ()
        self.tried: tuple = ()
        self._dense: tuple | None = None
        """(last_px, last_ax, (P, A, live rows)): :meth:`dense` for the values last sent."""
        self.slack_q = np.full(ns, oc.slack_linear_weight)

    def refresh_templates(self) -> None:
        """Matrix values that do not change from tick to tick (they change with Λ_c)."""
        mpc, nu, ns = self.mpc, self.nu, self.ns
        a = np.zeros((self.n_base + self.n_slot + ns, nu + ns))
        a[:self.n_base, :nu] = mpc.base.constraint_matrix
        a[self.n_base + self.n_slot:, nu:] = np.eye(ns)
        self.ax_template = a[self.a_rows, self.a_cols]
        p = np.zeros((nu + ns, nu + ns))
        p[:nu, :nu] = mpc.base.hessian
        p[nu:, nu:] = 2.0 * mpc.oc.slack_weight * np.eye(ns)
        self.px_template = p[self.p_rows, self.p_cols]
        self.du_rows, self.du_cols = self.p_rows[self.du_pos], self.p_cols[self.du_pos]
        self.last_ax = self.last_px = self.last_block = None
        # the dense A of the template (the slot entries 0), for :meth:`dense` to scatter the slots into
        a_dense = np.zeros(a.shape)
        a_dense[self.a_rows, self.a_cols] = self.ax_template
        self._a_template_dense = a_dense
        self._slot_pos = np.concatenate((self.slot_du_pos, self.slot_s_pos))
        self._slot_rows_cols = (self.a_rows[self._slot_pos], self.a_cols[self._slot_pos])
        self._dense = None

    def solve(self, slots: _Slots, p_sig: FloatArray | None, q_du: FloatArray, l_base: FloatArray,
              u_base: FloatArray) -> tuple[_QpResult, bool]:
        """Send the tick's values and solve; returns (result, usable)."""
        q = np.concatenate((q_du, self.slack_q)) if self.ns else q_du
        lower = np.concatenate((l_base, slots.lower, self.lower_tail))
        upper = np.concatenate((u_base, self.upper_tail))
        ax = None
        # the slack columns follow the ΔU ones (a slot's type is fixed while its row is unchanged)
        changed = self.last_block is None or (slots.block is not self.last_block
                                               and not _equal(slots.block, self.last_block))
        if self.ns and not changed and slots.near is not None:
            changed = not (_equal(slots.near, self.last_near) and _equal(slots.types, self.last_types))
        if changed:
            ax = self.ax_template.copy()
            ax[self.slot_du_pos] = slots.block.reshape(-1)[self.slot_du_flat]
            if self.ns and slots.near is not None:
                near = slots.near.reshape(-1)[self.slot_s_row]
                ax[self.slot_s_pos] = near & (slots.types.reshape(-1)[self.slot_s_row] == self.slot_s_type)
            self.last_block, self.last_ax = slots.block, ax
            self.last_near, self.last_types = slots.near, slots.types
        if p_sig is not None:
            px = self.px_template.copy()
            px[self.du_pos] += p_sig[self.du_rows, self.du_cols]
        else:
            px = self.px_template      # never written to: last_px may hold it
        send_px = None
        # the sigmoid curvature alone does not justify a refactorisation: it is sent with a
        # matrix update that happens anyway, or when it changed by more than a quarter
        if self.last_px is None or (ax is not None and not _equal(px, self.last_px)):
            send_px = px
        elif p_sig is not None or not _equal(px, self.last_px):
            scale = float(np.abs(p_sig).max()) if p_sig is not None else 0.0
            if float(np.abs(px - self.last_px).max()) > 0.25 * scale:
                send_px = px
        if send_px is not None:
            self.last_px = px
        self.solver.update(q, lower, upper, send_px, ax)
        res = self.solver.solve()
        self.tried = (q, lower, upper, res.x)
        if not (res.x is not None and res.y is not None and bool(np.isfinite(res.x).all())
                and bool(np.isfinite(res.y).all()) and res.status_val in _ITERATE_STATUSES):
            return res, False
        # ADMM's answer at eps 1e-3 (solved or not) is only the guess of the active set: what is
        # applied is the certified optimum of this QP, or nothing (module docstring)
        p_dense, a_dense, live = self.dense()
        pol = polish(p_dense, q, a_dense, lower, upper, res.x, res.y, live_rows=live)
        if pol is None:
            return res, False
        # (dataclasses.replace, field by field: its generic path cost more than the record)
        res = _QpResult(pol.x, res.status_val, res.status, res.iterations, res.solve_time, res.run_time,
                        res.objective, pol.y, True)
        # the next tick starts from the optimum rather than from ADMM's last iterate
        self.solver.warm_start(x=pol.x, y=pol.y)
        self.tried = self.last_qp = (q, lower, upper, res.x)
        return res, True

    def cold_start(self) -> None:
        self.solver.warm_start(x=np.zeros(self.nu + self.ns), y=np.zeros(self.m))

    def matrices(self) -> tuple[FloatArray, FloatArray]:
        """The dense P (symmetric) and A of the values last sent, read-only."""
        p, a, _ = self.dense()
        return p, a

    def dense(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(P, A, the rows of A that are not all zero) of the values last sent: built when those
        changed (they are new arrays then; a tick in the open sends none) and kept, read-only (the
        polish needs them on every solve: rebuilding them was a tenth of a plan)."""
        assert self.last_px is not None and self.last_ax is not None
        kept = self._dense
        if kept is not None and kept[0] is self.last_px and kept[1] is self.last_ax:
            return kept[2]
        if kept is not None and kept[0] is self.last_px:
            p = kept[2][0]                  # P unchanged (a tick in the open: the template's)
        else:
            p = np.zeros((self.nu + self.ns,) * 2)
            p[self.p_rows, self.p_cols] = self.last_px
            p = p + np.triu(p, 1).T
        if kept is not None and kept[1] is self.last_ax:
            a, live = kept[2][1], kept[2][2]
        else:
            # only the slot entries differ from the template's (:meth:`solve`)
            a = self._a_template_dense.copy()
            a[self._slot_rows_cols] = self.last_ax[self._slot_pos]
            # the rows with a non-zero entry: np.any(a != 0, axis=1), from the stored entries
            live = np.zeros(self.m, dtype=bool)
            live[self.a_rows[self.last_ax != 0.0]] = True
        for x in (p, a, live):
            x.setflags(write=False)
        self._dense = (self.last_px, self.last_ax, (p, a, live))
        return p, a, live


@dataclass(frozen=True)
class _Static:
    """The tick-independent part of a scene: E ellipsoids and Pl planes as arrays."""

    n_e: int
    n_p: int
    ell_centres: FloatArray          # (E, npts, 3), repeated per point
    ell_con: FloatArray              # (E, 3, 3) constraint shape matrices (6.26)
    ell_con_inv: FloatArray          # (E, 3, 3) their inverses (the support at a centre point)
    plane_normals: FloatArray        # (Pl, 3)
    plane_offsets: FloatArray        # (Pl,)
    cost_ratio: float                # (sf_con / sf_cost)²
    ell_cost_offset: FloatArray      # (E, H_p) −1
    ell_cost_beta: FloatArray        # (E, H_p) 0


_TYPES: dict[tuple[int, int, int], FloatArray] = {}


def _equal(a: FloatArray | None, b: FloatArray | None) -> bool:
    """``np.array_equal(a, b)`` (same shape, equal entries), for the arrays the planner's tick compares
    without the function's generic conversions (None: numpy's own)."""
    if a is None or b is None:
        return bool(np.array_equal(a, b))
    return a.shape == b.shape and bool((a == b).all())


def _candidate_types(n_e: int, n_a: int, n_p: int) -> FloatArray:
    """The type of each candidate, ellipsoids then agents then planes (cached per count)."""
    key = (n_e, n_a, n_p)
    types = _TYPES.get(key)
    if types is None:
        types = _TYPES[key] = np.array([_ELLIPSOID] * n_e + [_AGENT] * n_a + [_PLANE] * n_p, dtype=int)
        types.setflags(write=False)
    return types


@dataclass(frozen=True)
class _Scene:
    """The obstacles of one tick as arrays: R = E + A "round" candidates (ellipsoids, then agents
    as spheres, M = I / r²) and Pl planes, for the half-space slots and the sigmoid costs."""

    static: _Static
    n_round: int
    count: int
    types: FloatArray               # (C,) int type per candidate, C = R + Pl
    centres: FloatArray              # (R, npts, 3) (agents interpolated to the points)
    agent_inv_r2: FloatArray         # (A, npts) 1 / r_omin² at the points (6.18)
    cost_beta: FloatArray            # (R, H_p) z = α φ + β ρ + γ: ellipsoids α = ratio, β = 0,
    cost_gamma: FloatArray           # γ = −1 (6.23); agents α = 0, β = r_omin, γ = −r_th (6.15)
    work: dict = field(default_factory=dict)   # halfspaces' intermediates, reused by the cost
    normalised: bool = True                     # the agents' cost argument (ObstacleMpcConfig)

    @classmethod
    def build(cls, static: _Static, agents: Sequence[AgentPrediction], interpolation: FloatArray,
              normalised: bool = True) -> _Scene:
        """``interpolation`` (npts, H_p+1) maps values at the nodes k..k+H_p to the constraint points."""
        n_e, n_p, n_a = static.n_e, static.n_p, len(agents)
        n_r = n_e + n_a
        types = _candidate_types(n_e, n_a, n_p)
        if n_a:
            table = np.array([a.table for a in agents])                   # (A, H_p+1, 5)
            at_points = np.matmul(interpolation, table)                  # (A, npts, 5)
            centres = np.concatenate((static.ell_centres, at_points[:, :, 0:3])) if n_e else \
                at_points[:, :, 0:3]
            # at the nodes the interpolation is the table itself; the constraint radius already
            # holds the self radius
            return cls(static, n_r, n_r + n_p, types, centres, at_points[:, :, 3] ** -2.0,
                       np.concatenate((static.ell_cost_beta, table[:, 1:, 3])),
                       np.concatenate((static.ell_cost_offset, -table[:, 1:, 4])), normalised=normalised)
        return cls(static, n_r, n_r + n_p, types, static.ell_centres, np.zeros((0, interpolation.shape[0])),
                   static.ell_cost_beta, static.ell_cost_offset)

    def halfspaces(self, lin: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Tangent half-spaces nᵀ P ≥ b of every candidate at every point P̄ = ``lin`` (npts, 3):
        unit normals (C, npts, 3) and margins nᵀ P̄ − b (C, npts) [m], positive outside.

        Round candidates (planning/scene/obstacles.py): with d = P̄ − c, g = ∇φ = 2 M d, ρ = √φ, the tangent
        plane at the surface point c + d / ρ has n = g / |g| and margin 2ρ(ρ − 1) / |g| (for a sphere
        |d| − r). A point at a centre (g = 0) takes the surface point straight above it."""
        st = self.static
        n_e, n_r = st.n_e, self.n_round
        parts_n, parts_m = [], []
        if n_r:
            d = lin[None] - self.centres                                      # (R, npts, 3)
            md = np.empty_like(d)
            if n_e:
                md[:n_e] = np.matmul(d[:n_e], st.ell_con)                     # M symmetric
            if n_r > n_e:
                md[n_e:] = d[n_e:] * self.agent_inv_r2[:, :, None]
            phi = np.einsum("rpa,rpa->rp", d, md)
            rho = np.sqrt(phi)
            g = 2.0 * md
            gn = np.sqrt(np.einsum("rpa,rpa->rp", g, g))
            self.work.update(phi=phi, rho=rho, g=g, gn=gn)
            if gn.min() < 1e-9:
                normals, margin = self._at_centre(gn < 1e-9, g, gn, phi, rho)
            else:
                normals = g / gn[:, :, None]
                margin = 2.0 * rho * (rho - 1.0) / gn
            parts_n.append(normals)
            parts_m.append(margin)
        if st.n_p:
            parts_n.append(np.broadcast_to(st.plane_normals[:, None], (st.n_p, lin.shape[0], 3)))
            parts_m.append(st.plane_normals @ lin.T - st.plane_offsets[:, None])
        if len(parts_n) == 1:
            return parts_n[0], parts_m[0]
        return np.concatenate(parts_n), np.concatenate(parts_m)

    def _at_centre(self, bad: FloatArray, g: FloatArray, gn: FloatArray, phi: FloatArray,
                   rho: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Normals and margins where a point sits at a centre: n = e_z, margin = −h(e_z), h the
        support of the inflated ellipsoid (√(e_zᵀ M⁻¹ e_z)) or the sphere's radius."""
        n_e = self.static.n_e
        safe = np.where(bad, 1.0, gn)
        normals = np.where(bad[:, :, None], np.array([0.0, 0.0, 1.0]), g / safe[:, :, None])
        margin = 2.0 * rho * (rho - 1.0) / safe
        support = np.empty(bad.shape)
        support[:n_e] = np.sqrt(self.static.ell_con_inv[:, 2, 2])[:, None]
        support[n_e:] = 1.0 / np.sqrt(self.agent_inv_r2)
        return normals, np.where(bad, -support, margin)

    def cost_arguments(self, nodes: slice) -> tuple[FloatArray, FloatArray]:
        """Sigmoid arguments z and their gradients ∂z/∂P at the nodes, from :meth:`halfspaces`'
        intermediates: z = ratio φ − 1 (6.23) and gradient ratio g for the ellipsoids (the cost
        ellipsoid is the constraint one scaled by sf_cost / sf_con); for the agents the same on their
        sphere, z = d² / r_th² − 1 (``normalised``, ObstacleMpcConfig.agent_cost_normalised), or
        z = d − r_th (6.15) as printed, d = ρ r, gradient n. (R, H_p), (R, H_p, 3)."""
        st = self.static
        n_e = st.n_e
        w = self.work
        rho, g = w["rho"][:, nodes], w["g"][:, nodes]
        z = self.cost_beta * rho + self.cost_gamma
        grad = np.empty_like(g)
        if n_e:
            z[:n_e] += st.cost_ratio * w["phi"][:n_e, nodes]
            grad[:n_e] = st.cost_ratio * g[:n_e]
        if self.n_round > n_e:
            if self.normalised:
                # (r_omin / r_th)² per agent and node: d² / r_th² = ratio φ, as for an ellipsoid
                ratio = (self.cost_beta[n_e:] / self.cost_gamma[n_e:]) ** 2
                z[n_e:] = ratio * w["phi"][n_e:, nodes] - 1.0
                grad[n_e:] = ratio[:, :, None] * g[n_e:]
            else:
                grad[n_e:] = g[n_e:] / np.maximum(w["gn"][n_e:, nodes], 1e-12)[:, :, None]
        return z, grad
