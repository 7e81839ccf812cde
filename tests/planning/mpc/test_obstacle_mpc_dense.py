"""The dense P and A the obstacle MPC keeps for its polish (planning/mpc/obstacle_mpc.py
``_SlotQp.dense``: rebuilt from a template only where the values sent changed) are the QP OSQP was
given, on every solve of a flight past an obstacle (slot rows changing) and in the open."""

from __future__ import annotations

import numpy as np

from groundstation.planning.mpc.linear_mpc import MpcConfig
from groundstation.planning.mpc.mpc_model import discretise
from groundstation.planning.mpc.obstacle_mpc import ObstacleMpc
from groundstation.planning.scene.obstacles import Ellipsoid

L = 0.046


def _from_scratch(qp) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """P, A and the live rows built from the values last sent, as the polish needs them."""
    p = np.zeros((qp.nu + qp.ns,) * 2)
    a = np.zeros((qp.m, qp.nu + qp.ns))
    p[qp.p_rows, qp.p_cols] = qp.last_px
    a[qp.a_rows, qp.a_cols] = qp.last_ax
    return p + np.triu(p, 1).T, a, np.any(a != 0.0, axis=1)


def test_kept_dense_matrices_are_the_values_sent():
    e = Ellipsoid((1.0, 1.0, 1.0), (4 * L, 4 * L, 5 * L))
    mpc = ObstacleMpc(MpcConfig(time_limit_s=1.0))
    ref = np.zeros((mpc.config.horizon + 1, 6))
    ref[:, 0:3] = (2.0, 2.0, 2.0)
    a_d, b_d = discretise((1.0, 1.0, 1.0), 0.01)
    x, u = np.zeros(6), np.zeros(3)
    checked = changed = 0
    sent = {}
    for _ in range(60):
        sol = mpc.solve(x, u, ref, ellipsoids=[e])
        assert sol.solution.ok
        for qp in (mpc._hard, mpc._soft):
            if qp.last_px is None or qp.last_ax is None:
                continue
            changed += sent.get(id(qp), qp.last_ax) is not qp.last_ax
            sent[id(qp)] = qp.last_ax
            p, a, live = qp.dense()
            p0, a0, live0 = _from_scratch(qp)
            assert np.array_equal(p, p0) and np.array_equal(a, a0) and np.array_equal(live, live0)
            assert not (p.flags.writeable or a.flags.writeable)
            checked += 1
        u = sol.solution.command
        for _ in range(10):
            x = a_d @ x + b_d @ u
    assert checked >= 60 and changed >= 2          # the slot rows changed on the way past it
