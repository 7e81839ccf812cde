"""Obstacle MPC by sequential convexification (planning/mpc/obstacle_mpc.py), on the MPC's own model.

The closed loop with the position SMC and the simulated drone is issue 7's bench; here the plant is
the (6.1) model itself, integrated at 10 ms, so the planner alone is under test."""

from __future__ import annotations

import numpy as np
import pytest

from groundstation.planning.mpc.linear_mpc import MpcConfig
from groundstation.planning.mpc.mpc_model import discretise
from groundstation.planning.mpc.obstacle_mpc import ObstacleMpc, ObstacleMpcConfig
from groundstation.planning.scene.agent_prediction import AgentPrediction
from groundstation.planning.scene.obstacles import AgentState, Ellipsoid, agent_radius, geofence

L = 0.046


def _fly(mpc: ObstacleMpc, goal, ticks: int, **obstacles):
    ref = np.zeros((mpc.config.horizon + 1, 6))
    ref[:, 0:3] = goal
    a, b = discretise((1.0, 1.0, 1.0), 0.01)
    x, u = np.zeros(6), np.zeros(3)
    path = []
    for _ in range(ticks):
        sol = mpc.solve(x, u, ref, **obstacles)
        assert sol.solution.ok, sol.solution.reason
        u = sol.solution.command
        for _ in range(10):
            x = a @ x + b @ u
            path.append(x[0:3].copy())
    return np.array(path)


def test_thesis_obstacle_is_avoided_and_the_goal_reached():
    """SPEC §5.7 scenario (6.1.5.2): origin → [3, 3, 3] through an ellipsoid at [2, 2, 2]."""
    e = Ellipsoid((2, 2, 2), (8 * L, 8 * L, 10 * L))
    mpc = ObstacleMpc(MpcConfig(time_limit_s=1.0))
    path = _fly(mpc, (3.0, 3.0, 3.0), 200, ellipsoids=[e])
    m_body = e.shape_matrix(self_radius_m=L)          # the drone's own sphere must stay outside
    phi = np.einsum("ij,jk,ik->i", path - e.centre, m_body, path - e.centre)
    assert phi.min() > 1.0
    assert np.linalg.norm(path[-1] - 3.0) < 0.05
    # without the obstacle the straight line goes through the centre
    free = _fly(ObstacleMpc(MpcConfig(time_limit_s=1.0)), (3.0, 3.0, 3.0), 100)
    assert np.einsum("ij,jk,ik->i", free - e.centre, m_body, free - e.centre).min() < 0.1


def test_geofence_ceiling_holds_a_goal_above_it_below_the_ceiling():
    planes = geofence((-5, -5, 0), (5, 5, 1.5))
    mpc = ObstacleMpc(MpcConfig(time_limit_s=1.0))
    path = _fly(mpc, (0.0, 0.0, 3.0), 100, planes=list(planes))
    assert path[:, 2].max() <= 1.5 - L + 1e-2
    assert path[-1, 2] == pytest.approx(1.5 - L, abs=0.03)


def test_too_many_obstacles_at_run_time_brakes_with_a_reason():
    mpc = ObstacleMpc()
    e = Ellipsoid((2, 2, 2), (0.1, 0.1, 0.1))
    sol = mpc.solve(np.zeros(6), np.array([1.0, 0.0, 0.0]), np.zeros((21, 6)), ellipsoids=[e] * 5)
    assert sol.fallback and "at most 4 ellipsoids" in sol.reason
    # brake: the velocity command steps towards zero by at most a_max T_s
    assert sol.command[0] == pytest.approx(1.0 - mpc.config.delta_u_max)


def _phi(path, e: Ellipsoid, self_radius=L, sf=1.0):
    m = e.shape_matrix(self_radius_m=self_radius, safety_factor=sf)
    d = np.asarray(path) - e.centre
    return np.einsum("ij,jk,ik->i", d, m, d)


def test_hard_feasible_ticks_keep_the_slacks_closed():
    """The exact penalty (linear + quadratic slack cost) reproduces the hard problem when it is
    feasible: on the thesis scenario no slack ever opens."""
    e = Ellipsoid((2, 2, 2), (8 * L, 8 * L, 10 * L))
    mpc = ObstacleMpc(MpcConfig(time_limit_s=1.0))
    ref = np.zeros((21, 6))
    ref[:, 0:3] = 3.0
    a, b = discretise((1.0, 1.0, 1.0), 0.1)
    x, u = np.zeros(6), np.zeros(3)
    for _ in range(80):
        sol = mpc.solve(x, u, ref, ellipsoids=[e])
        assert sol.solution.ok and not sol.soft and sol.max_slack < 1e-3
        u = sol.command
        x = a @ x + b @ u


def test_start_inside_an_obstacle_gives_a_slack_solution_that_moves_out():
    e = Ellipsoid((0.0, 0.0, 1.0), (0.3, 0.3, 0.3))
    mpc = ObstacleMpc(MpcConfig(time_limit_s=1.0))
    ref = np.zeros((21, 6))
    ref[:, 0:3] = (2.0, 0.1, 1.0)                    # goal on the far side
    start = np.array([0.1, 0.0, 1.0, 0, 0, 0])       # inside the inflated ellipsoid
    assert _phi([start[0:3]], e, sf=1.6)[0] < 1.0
    sol = mpc.solve(start, np.zeros(3), ref, ellipsoids=[e])
    assert sol.solution.ok and sol.soft and sol.max_slack > 0.05
    assert sol.command[0] > 0.0                      # out along +x, the shortest way out and on
    a, b = discretise((1.0, 1.0, 1.0), 0.01)
    x, u = start.copy(), np.zeros(3)
    soft = []
    path = []
    for _ in range(150):
        s = mpc.solve(x, u, ref, ellipsoids=[e])
        assert s.solution.ok
        soft.append(s.soft)
        u = s.command
        for _ in range(10):
            x = a @ x + b @ u
            path.append(x[0:3].copy())
    assert not any(soft[20:])                        # once out, the hard problem is feasible again
    assert _phi(path[200:], e, sf=1.0).min() > 1.0   # and the drone stays out of the real one
    assert np.linalg.norm(np.asarray(path[-1]) - (2.0, 0.1, 1.0)) < 0.1


def test_sigmoid_cost_widens_the_berth():
    """The cost (6.23) acts before the constraint (sf_cost 1.8 > sf_con 1.6): the detour is wider."""
    e = Ellipsoid((1.5, 0.0, 1.0), (0.3, 0.3, 0.3))
    clear, berth = {}, {}
    for w in (0.0, 2.0):
        mpc = ObstacleMpc(MpcConfig(time_limit_s=1.0), ObstacleMpcConfig(cost_weight=w))
        start = np.array([0.0, 0.02, 1.0])
        ref = np.zeros((21, 6))
        ref[:, 0:3] = (3.0, 0.02, 1.0)
        a, b = discretise((1.0, 1.0, 1.0), 0.01)
        x, u = np.concatenate([start, np.zeros(3)]), np.zeros(3)
        path = []
        for _ in range(60):
            s = mpc.solve(x, u, ref, ellipsoids=[e])
            u = s.command
            for _ in range(10):
                x = a @ x + b @ u
                path.append(x[0:3].copy())
        clear[w] = _phi(path, e, sf=1.0).min()
        berth[w] = np.abs(np.asarray(path)[:, 1:3] - (0.02, 1.0)).max()
    assert clear[0.0] > 1.0 and clear[2.0] > 1.0
    assert berth[2.0] > berth[0.0] + 0.03


def test_an_obstacle_list_that_changes_mid_flight_is_taken_as_it_comes():
    e = Ellipsoid((1.5, 0.0, 1.0), (0.3, 0.3, 0.3))
    mpc = ObstacleMpc(MpcConfig(time_limit_s=1.0))
    ref = np.zeros((21, 6))
    ref[:, 0:3] = (3.0, 0.0, 1.0)
    a, b = discretise((1.0, 1.0, 1.0), 0.01)
    x, u = np.array([0.0, 0.0, 1.0, 0, 0, 0]), np.zeros(3)
    path = []
    for k in range(150):
        scene = [e] if 5 <= k < 40 else []           # appears in front, later vanishes
        s = mpc.solve(x, u, ref, ellipsoids=scene)
        assert s.solution.ok and not s.fallback
        u = s.command
        for _ in range(10):
            x = a @ x + b @ u
            path.append(x[0:3].copy())
    assert _phi(path[50:400], e, sf=1.0).min() > 1.0
    assert np.linalg.norm(path[-1] - np.array([3.0, 0.0, 1.0])) < 0.05


def test_non_finite_solver_output_falls_back_to_braking(monkeypatch):
    """Fault injection: OSQP is replaced by a stub returning NaN (a real OSQP does not do that on
    demand); the planner must brake, not raise."""
    mpc = ObstacleMpc()
    for qp in (mpc._hard, mpc._soft):              # the hard and the soft problem's OSQP instances
        real = qp.solver.solve

        def nan_solve(*args, _real=real, **kwargs):
            res = _real(*args, **kwargs)
            res.x[:] = np.nan
            return res

        monkeypatch.setattr(qp.solver, "solve", nan_solve)
    sol = mpc.solve(np.array([0, 0, 1.0, 2.0, 0, 0]), np.array([2.0, 0.0, 0.0]), np.zeros((21, 6)))
    assert sol.fallback and "OSQP" in sol.reason
    assert np.all(np.isfinite(sol.command)) and sol.command[0] == pytest.approx(2.0 - mpc.config.delta_u_max)
    # the command ramps to zero; the predicted speed only decreases
    assert sol.predicted[-1, 6] == pytest.approx(0.0, abs=1e-12)
    assert np.all(np.isfinite(sol.predicted)) and np.all(np.diff(sol.predicted[1:, 3]) <= 1e-12)


def test_two_drones_head_on_pass_each_other():
    """Two planners sharing constant-velocity predictions (6.20)–(6.21) fly through each other's path."""
    cfg = MpcConfig(time_limit_s=1.0)
    mpcs = [ObstacleMpc(cfg), ObstacleMpc(cfg)]
    goals = [np.array([3.0, 0.0, 1.0]), np.array([0.0, 0.01, 1.0])]
    xs = [np.array([0.0, 0.0, 1.0, 0, 0, 0]), np.array([3.0, 0.01, 1.0, 0, 0, 0])]
    us = [np.zeros(3), np.zeros(3)]
    a, b = discretise((1.0, 1.0, 1.0), 0.01)
    cov = np.diag([1e-6] * 3 + [1e-4] * 3)
    r_min = agent_radius(3 * 1e-3, L, L)
    dmin = np.inf
    for _ in range(150):
        preds = [AgentPrediction.from_state(AgentState(f"cf{j}", xs[j][0:3], xs[j][3:6], cov, 0.0),
                                            0.1, 20, L) for j in range(2)]
        for j in range(2):
            ref = np.zeros((21, 6))
            ref[:, 0:3] = goals[j]
            s = mpcs[j].solve(xs[j], us[j], ref, agents=[preds[1 - j]])
            assert s.solution.ok
            us[j] = s.command
        for _ in range(10):
            xs = [a @ x + b @ u for x, u in zip(xs, us, strict=True)]
            dmin = min(dmin, float(np.linalg.norm(xs[0][0:3] - xs[1][0:3])))
    assert dmin > 0.9 * r_min
    for j in range(2):
        assert np.linalg.norm(xs[j][0:3] - goals[j]) < 0.05


def test_bad_obstacle_configuration_is_rejected():
    with pytest.raises(ValueError, match="slots_per_point"):
        ObstacleMpcConfig(slots_per_point=0)
    with pytest.raises(ValueError, match="sf_con"):
        ObstacleMpcConfig(safety_factor=2.0, cost_safety_factor=1.8)


def test_ellipsoid_constraint_binds_only_where_the_free_plan_would_enter_it():
    cfg = MpcConfig(time_limit_s=1.0, eps=1e-5, max_iter=4000)
    x0 = np.array([0.0, 0.0, 1.0, 0.8, 0.0, 0.0])
    u0 = np.array([0.8, 0.0, 0.0])
    ref = np.zeros((21, 6))
    ref[:, 0:3] = (3.0, 0.0, 1.0)
    free = ObstacleMpc(cfg).solve(x0, u0, ref)
    # off the path (2 m to the side): not active, the plan is the obstacle-free one
    aside = Ellipsoid((1.5, 2.0, 1.0), (0.3, 0.3, 0.3))
    off = ObstacleMpc(cfg).solve(x0, u0, ref, ellipsoids=[aside])
    assert np.allclose(off.solution.delta_u, free.solution.delta_u, atol=1e-4)
    # on the path: flying past it, the plan touches the inflated surface (φ = 1, active) and no
    # slack opens once the linearisation has settled
    ahead = Ellipsoid((1.5, 0.05, 1.0), (0.3, 0.3, 0.3))
    mpc = ObstacleMpc(cfg, ObstacleMpcConfig(cost_weight=0.0))
    a, b = discretise((1.0, 1.0, 1.0), 0.1)
    x, u = x0.copy(), u0.copy()
    touching, soft = [], []
    for _ in range(40):
        s = mpc.solve(x, u, ref, ellipsoids=[ahead])
        touching.append(_phi(s.points, ahead, sf=1.6).min())
        soft.append(s.soft)
        u = s.command
        x = a @ x + b @ u
    assert not any(soft[3:])
    assert min(touching[3:]) == pytest.approx(1.0, abs=0.03)
    assert _phi(free.points, ahead, sf=1.6).min() < 0.5   # which the free plan would have crossed


def test_bad_agent_predictions_are_refused_at_the_edge_and_in_the_tick():
    with pytest.raises(ValueError, match="finite"):
        AgentPrediction(np.full((21, 3), np.nan), np.full(21, 0.2), np.full(21, 0.25))
    with pytest.raises(ValueError, match="radii"):
        AgentPrediction(np.zeros((21, 3)), np.zeros(21), np.zeros(21))
    short = AgentPrediction(np.zeros((5, 3)), np.full(5, 0.2), np.full(5, 0.25))
    sol = ObstacleMpc().solve(np.zeros(6), np.zeros(3), np.zeros((21, 6)), agents=[short])
    assert sol.fallback and "H_p+1 = 21" in sol.reason


@pytest.mark.parametrize("kwargs, match", [
    ({"state": np.zeros(5)}, "9 finite values"),
    ({"state": np.zeros(3)}, "9 finite values"),
    ({"previous_command": np.zeros(2)}, "9 finite values"),
    ({"previous_command": "fast"}, "unusable"),
    ({"reference": [[0.0, 1.0], [2.0]]}, "reference"),
    ({"reference": np.zeros((5, 6))}, "reference"),
    ({"self_radius_m": "a"}, "self radius"),
    ({"self_radius_m": [1, 2]}, "self radius"),
    ({"ellipsoids": [object()]}, "ellipsoids must be Ellipsoid"),
    ({"planes": [Ellipsoid((0, 0, 0), (1, 1, 1))]}, "planes must be Plane"),
    ({"ellipsoids": None, "agents": None, "planes": None}, None),
])
def test_no_input_makes_the_tick_raise(kwargs, match):
    """Found in review: each of these used to raise out of solve()."""
    args = {"state": np.zeros(6), "previous_command": np.zeros(3), "reference": np.zeros((21, 6))}
    args.update(kwargs)
    sol = ObstacleMpc(MpcConfig(time_limit_s=1.0)).solve(**args)   # speed is not under test
    if match is None:
        assert not sol.fallback                      # None means "no obstacles": a normal tick
    else:
        assert sol.fallback and match in sol.reason
        assert np.all(np.isfinite(sol.command))


def test_a_previous_command_beyond_the_bound_starts_from_the_bound():
    mpc = ObstacleMpc(MpcConfig(time_limit_s=1.0))
    ref = np.zeros((21, 6))
    sol = mpc.solve(np.zeros(6), np.array([6.0, 0.0, 0.0]), ref)
    assert sol.solution.ok and not sol.fallback
    assert sol.command[0] <= mpc.config.max_command_mps + 1e-9


def _circle_window(cfg: MpcConfig, t0: float) -> np.ndarray:
    w = 2 * np.pi * 0.2
    t = t0 + cfg.sample_time_s * np.arange(cfg.horizon + 1)
    ref = np.zeros((cfg.horizon + 1, 6))
    ref[:, 0], ref[:, 1], ref[:, 2] = 0.2 * np.cos(w * t), 0.2 * np.sin(w * t), 1.0
    ref[:, 3], ref[:, 4] = -0.2 * w * np.sin(w * t), 0.2 * w * np.cos(w * t)
    return ref


def test_model_input_reference_plans_the_reference_and_its_points_follow_the_plan():
    # issue 19: with no active constraint the obstacle MPC's plan is the linear MPC's, which under
    # the "model" input reference is the moving reference itself; its constraint points lie on
    # the predicted path beyond H_u too (where u follows u_ref), so constraints judge that plan
    from groundstation.planning.mpc.linear_mpc import LinearMpc

    cfg = MpcConfig(input_reference="model", eps=1e-7, max_iter=20000, time_limit_s=1.0)
    mpc = ObstacleMpc(cfg, lambda_c=(1.2, 1.2, 1.2))
    lin = LinearMpc(cfg, lambda_c=(1.2, 1.2, 1.2))
    far = Ellipsoid((5.0, 5.0, 5.0), (0.1, 0.1, 0.1))
    ref = _circle_window(cfg, 0.7)
    x, u = ref[0].copy(), lin.input_reference(ref)[0]
    sol = mpc.solve(x, u, ref, ellipsoids=[far])
    expect = lin.solve(x, u, ref)
    assert sol.solution.ok and expect.ok
    assert np.allclose(sol.command, expect.command, atol=1e-4)
    assert np.abs(sol.predicted[:, 0:6] - ref).max() < 3e-3        # "velocity": 0.17 (m, m/s)
    nodes = sol.points[mpc.oc.substeps - 1::mpc.oc.substeps]
    assert np.abs(nodes - sol.predicted[1:, 0:3]).max() < 1e-9
