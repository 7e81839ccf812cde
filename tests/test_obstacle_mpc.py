"""Obstacle MPC by sequential convexification (planning/obstacle_mpc.py), on the MPC's own model.

The closed loop with the position SMC and the simulated drone is issue 7's bench; here the plant is
the (6.1) model itself, integrated at 10 ms, so the planner alone is under test."""

from __future__ import annotations

import numpy as np
import pytest

from planning.linear_mpc import MpcConfig
from planning.mpc_model import discretise
from planning.obstacle_mpc import ObstacleMpc
from planning.obstacles import Ellipsoid, geofence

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


def test_too_many_obstacles_is_a_configuration_error():
    mpc = ObstacleMpc()
    e = Ellipsoid((2, 2, 2), (0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match="at most 4 ellipsoids"):
        mpc.solve(np.zeros(6), np.zeros(3), np.zeros((21, 6)), ellipsoids=[e] * 5)
