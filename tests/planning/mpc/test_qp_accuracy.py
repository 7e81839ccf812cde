"""Issue 19 item 5: the plans the obstacle MPC applies are the optimum of their QP (against
Clarabel at 1e-10), or a safe fallback; never an inaccurate or infeasible answer."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from groundstation.planning.mpc.linear_mpc import MpcConfig
from groundstation.planning.mpc.mpc_model import discretise
from groundstation.planning.mpc.obstacle_mpc import ObstacleMpc
from groundstation.planning.mpc.qp_polish import certified, dual_active_set, polish
from groundstation.planning.mpc.qp_reference import QpRecord, mpc_accuracy, solve_reference
from groundstation.planning.scene.agent_prediction import AgentPrediction
from groundstation.planning.scene.obstacles import AgentState, Ellipsoid

pytest.importorskip("clarabel")
L = 0.046
COV = np.diag([1e-6] * 3 + [2.5e-5] * 3)


def _record(p, q, a, lower, upper) -> QpRecord:
    return QpRecord(sp.csc_matrix(p), q, sp.csc_matrix(a), lower, upper, None, np.zeros(3), 3, "", "qp")


def test_the_dual_active_set_method_finds_the_optimum_with_nearly_parallel_rows():
    # the planner's slot rows at neighbouring points on one obstacle are nearly parallel: the
    # active-set guess alone cycles there (measured), Goldfarb-Idnani does not
    rng = np.random.default_rng(1)
    for _ in range(30):
        n, m = int(rng.integers(3, 30)), int(rng.integers(2, 80))
        g = rng.normal(size=(n, n))
        p = g @ g.T + 0.1 * np.eye(n)
        q = 5 * rng.normal(size=n)
        a = rng.normal(size=(m, n))
        a[m // 2:] = a[:m - m // 2] + 1e-4 * rng.normal(size=(m - m // 2, n))
        ax = a @ rng.normal(size=n)
        lower = np.where(rng.random(m) < 0.7, ax - rng.random(m), -1e30)
        upper = np.where(rng.random(m) < 0.5, ax + rng.random(m), 1e30)
        out = dual_active_set(p, q, a, lower, upper)
        assert out is not None and certified(p, q, a, lower, upper, out.x, out.y)
        assert np.abs(out.x - solve_reference(_record(p, q, a, lower, upper))).max() < 1e-6


def test_an_infeasible_qp_gets_no_certified_answer():
    p, q = np.eye(2), np.zeros(2)
    a = np.array([[1.0, 0.0], [1.0, 0.0]])
    lower, upper = np.array([1.0, -1e30]), np.array([1e30, 0.0])       # x ≥ 1 and x ≤ 0
    assert polish(p, q, a, lower, upper, np.zeros(2), np.zeros(2)) is None


def _crossing(ticks: int, log: bool):
    """Two drones head-on through the thesis's ellipsoid, planner only, on the (6.1) model."""
    cfg = MpcConfig(time_limit_s=1.0)
    starts = [np.array([-1.5, 0.05, 1.0]), np.array([1.5, -0.05, 1.0])]
    mpcs = [ObstacleMpc(cfg) for _ in starts]
    if log:
        for m in mpcs:
            m.qp_log = []
    obstacle = Ellipsoid((0.0, 0.0, 1.0), (8 * L, 8 * L, 10 * L))
    a, b = discretise((1.0, 1.0, 1.0), cfg.sample_time_s)
    xs = [np.concatenate([s, np.zeros(3)]) for s in starts]
    us = [np.zeros(3), np.zeros(3)]
    worst, violation = 0.0, 0.0
    for _ in range(ticks):
        states = [AgentState(f"cf{i}", x[0:3], x[3:6], COV, 0.0) for i, x in enumerate(xs)]
        for i, mpc in enumerate(mpcs):
            ref = np.zeros((cfg.horizon + 1, 6))
            ref[:, 0:3] = -starts[i]
            ref[:, 2] = 1.0
            other = AgentPrediction.from_state(states[1 - i], cfg.sample_time_s, cfg.horizon, L + 0.003)
            sol = mpc.solve(xs[i], us[i], ref, ellipsoids=[obstacle], agents=[other], self_radius_m=L + 0.003)
            if not sol.fallback and not getattr(sol, "shifted", False):
                # the tick's last QP as the planner had it (this API predates the QP log)
                pm, am = mpc.qp_matrices()
                qv, lo, hi = mpc.last_qp_vectors()
                z_ref = solve_reference(_record(pm, qv, am, lo, hi))
                worst = max(worst, float(np.abs(sol.solution.delta_u[0] - z_ref[0:3]).max()))
                z = np.array(mpc.last_qp_solution(), dtype=float)       # [ΔU; slacks]
                z[:30] = sol.solution.delta_u.reshape(-1)                 # ΔU as applied (clipped)
                az = am @ z
                violation = max(violation, float(np.max(np.maximum(lo - az, 0.0))),
                                float(np.max(np.maximum(az - hi, 0.0))))
            us[i] = np.asarray(sol.command)
        for i in range(2):
            xs[i] = a @ xs[i] + b @ us[i]
    return mpcs, worst, violation


def test_applied_first_moves_are_the_optimum_and_feasible():
    # before (OSQP's answer at eps 1e-3 applied, inaccurate ones kept within 5 mm): 0.28 m/s from
    # the optimum on this crossing
    _, worst, violation = _crossing(60, log=False)
    assert worst < 0.02
    assert violation < 1e-6


def test_the_qp_log_and_mpc_accuracy_report_the_same():
    mpcs, _, _ = _crossing(25, log=True)
    records = [r for m in mpcs for r in m.qp_log]
    acc = mpc_accuracy(records)
    assert acc["ticks"] == 50
    assert acc["first_move_within_0_02"] == 1.0
    assert acc["max_violation_m"] < 1e-6 and acc["max_first_move_error_mps"] < 1e-4


def test_without_a_certified_answer_the_previous_plan_shifted_then_the_brake(monkeypatch):
    import groundstation.planning.mpc.obstacle_mpc as om

    mpc = ObstacleMpc(MpcConfig(time_limit_s=1.0))
    obstacle = Ellipsoid((2.0, 2.0, 2.0), (8 * L, 8 * L, 10 * L))
    ref = np.zeros((21, 6))
    ref[:, 0:3] = 3.0
    x, u = np.zeros(6), np.zeros(3)
    first = mpc.solve(x, u, ref, ellipsoids=[obstacle])
    assert first.solution.ok and not first.shifted
    monkeypatch.setattr(om, "polish", lambda *args, **kwargs: None)     # no certified optimum
    u = first.command
    plans = [mpc.solve(x, u, ref, ellipsoids=[obstacle]) for _ in range(om.MAX_SHIFTED_PLANS + 1)]
    assert all(p.shifted and not p.fallback for p in plans[:-1])
    # the first shifted plan is the previous plan one sample on
    assert np.allclose(plans[0].solution.delta_u[:-1], first.solution.delta_u[1:])
    assert "previous plan shifted" in plans[0].reason
    assert plans[-1].fallback and not plans[-1].shifted      # at most MAX_SHIFTED_PLANS in a row
