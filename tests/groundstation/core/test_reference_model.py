"""The (6.1) reference model (planning/reference/reference_model.py): the SMC's reference follows the
planner's velocity command as V̇_r = Λ (u − V_r), exactly over each control period, and its stop, as
the geofence brake predicts it, is where (6.1) really stops. (That it knows nothing of the station is
the import contract ``core-knows-no-station``, pyproject.toml.)"""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.planning.reference.reference_model import ReferenceModel, stopping_point

LAMBDA = (0.8, 1.0, 2.0)
DT = 0.01


def test_a_constant_command_is_followed_as_a_first_order_lag_exactly():
    m = ReferenceModel(LAMBDA, DT)
    m.reset((1.0, -1.0, 0.5), (0.0, 0.0, 0.0))
    m.command = np.array([0.5, -0.2, 0.1])
    for _ in range(100):                                     # 1 s
        ref = m.step()
    lam, u = np.array(LAMBDA), m.command
    v = u * (1.0 - np.exp(-lam))                             # V_r(1 s) of (6.1) from rest
    p = np.array([1.0, -1.0, 0.5]) + u * (1.0 - (1.0 - np.exp(-lam)) / lam)
    assert np.allclose(ref.velocity, v, atol=1e-12) and np.allclose(ref.position, p, atol=1e-12)
    # the SMC's feedforward is (6.1)'s acceleration at the new state, and the model gives no yaw
    assert np.allclose(ref.acceleration, lam * (u - v), atol=1e-12)
    assert ref.yaw_rad == 0.0


def test_a_reset_starts_where_the_drone_is_with_no_command():
    m = ReferenceModel(LAMBDA, DT)
    m.command = np.array([1.0, 1.0, 1.0])
    m.reset((0.1, 0.2, 0.3), (0.4, 0.5, 0.6))
    assert m.position.tolist() == [0.1, 0.2, 0.3] and m.velocity.tolist() == [0.4, 0.5, 0.6]
    assert m.command.tolist() == [0.0, 0.0, 0.0]


def test_a_pull_drives_straight_at_the_reference_within_the_command_bound():
    m = ReferenceModel(LAMBDA, DT)
    m.reset((0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
    m.pull_towards((0.3, -5.0, 1.0), (0.1, 0.0, 0.0), 1.0, 1.5)
    assert m.command.tolist() == pytest.approx([0.1 + 0.3, -1.5, 0.0])     # V_ref + k ΔP, y at the bound


@pytest.mark.parametrize("p, v, u", [(0.0, 1.2, 1.5), (0.3, 0.8, -0.4), (-0.2, -1.0, 0.5)])
def test_the_stopping_point_is_where_the_model_stops_braking_at_the_full_command(p, v, u):
    lam, period, u_max = 1.0, 0.1, 1.5
    stop = stopping_point(p, v, u, lam, period, u_max)
    # integrate (6.1) finely: u for the period, then −u_max sign(V) until V crosses zero
    h, x, vel, t = 1e-5, p, v, 0.0
    while t < period:
        vel += h * lam * (u - vel)
        x += h * vel
        t += h
    sign = math.copysign(1.0, vel)
    while vel * sign > 0.0:
        vel += h * lam * (-u_max * sign - vel)
        x += h * vel
    assert stop == pytest.approx(x, abs=1e-4)
    assert stopping_point(-p, -v, -u, lam, period, u_max) == pytest.approx(-stop, abs=1e-12)

