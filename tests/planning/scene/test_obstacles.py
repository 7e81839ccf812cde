"""Obstacle models and their conservative linearisations (planning/scene/obstacles.py), SPEC §5.4."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.planning.scene.obstacles import (
    AgentState,
    Ellipsoid,
    Plane,
    agent_radius,
    geofence,
    self_radius,
    sigmoid_cost,
    sphere_halfspace,
)

L = 0.046
THESIS_OBSTACLE = Ellipsoid((2, 2, 2), (8 * L, 8 * L, 10 * L))


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_shape_matrix_puts_the_inflated_surface_where_expected():
    m = THESIS_OBSTACLE.shape_matrix(self_radius_m=L, safety_factor=1.6)
    rz = 1.6 * (L + 10 * L)
    assert THESIS_OBSTACLE.quadratic_form((2, 2, 2 + rz), m) == pytest.approx(1.0)
    assert THESIS_OBSTACLE.quadratic_form((2, 2, 2), m) == 0.0


def test_rotation_convention_is_obstacle_to_world():
    """[A-29]: M_G = R_GO M_O R_GOᵀ; the long axis (x in O) turned 90° about z lies along world y."""
    e = Ellipsoid((0, 0, 0), (1.0, 0.2, 0.2), rotation=_rot_z(math.pi / 2))
    m = e.shape_matrix()
    assert e.quadratic_form((0, 1.0, 0), m) == pytest.approx(1.0)
    assert e.quadratic_form((1.0, 0, 0), m) == pytest.approx(25.0)


def test_centre_covariance_inflates_by_three_sigma_of_the_largest_eigenvalue():
    e = Ellipsoid((0, 0, 0), (0.5, 0.5, 0.5), centre_cov=np.diag([0.01, 0.0001, 0.0001]))
    m = e.shape_matrix()
    assert e.quadratic_form((0, 0, 0.5 + 0.3), m) == pytest.approx(1.0)   # 3·0.1 on all axes


def test_linearised_ellipsoid_constraint_is_conservative_and_tight_at_its_point():
    rng = np.random.default_rng(1)
    e = Ellipsoid((0.3, -0.2, 1.0), (0.6, 0.3, 0.4), rotation=_rot_z(0.7))
    m = e.shape_matrix()
    for _ in range(30):
        p_bar = e.centre + rng.normal(size=3)
        hs = e.linearised(p_bar, m)
        pts = e.centre + rng.uniform(-3, 3, size=(2000, 3))
        allowed = pts @ hs.normal >= hs.offset
        phis = np.einsum("ij,jk,ik->i", pts - e.centre, m, pts - e.centre)
        assert np.all(phis[allowed] >= 1.0 - 1e-9)        # never lets a point inside
        if e.quadratic_form(p_bar, m) >= 1.0:
            assert hs.margin(p_bar) >= -1e-12             # a point outside stays allowed
    # on the surface the half-space is the tangent plane: the point itself is on its boundary
    surface = e.centre + e.rotation @ np.array([0.6, 0, 0])
    assert e.linearised(surface, m).margin(surface) == pytest.approx(0.0, abs=1e-12)


def test_linearisation_at_the_centre_uses_the_fallback_direction():
    hs = THESIS_OBSTACLE.linearised((2, 2, 2), THESIS_OBSTACLE.shape_matrix(), fallback_dir=(1, 0, 0))
    assert np.allclose(hs.normal, (1, 0, 0))
    assert hs.offset == pytest.approx(2 + 8 * L)


def test_sphere_halfspace_separates_two_drones_by_the_radius():
    hs = sphere_halfspace((0, 0, 1), 0.3, (1.0, 0, 1))
    assert hs.margin((0.3, 0, 1)) == pytest.approx(0.0, abs=1e-12)
    assert hs.margin((0.2, 0, 1)) < 0


def test_agent_prediction_is_constant_velocity_with_growing_uncertainty():
    cov = np.diag([1e-4] * 3 + [1e-2] * 3)
    a = AgentState("cf2", (0, 0, 1), (1.0, 0, 0), cov, stamp_s=0.0)
    pos, sig3 = a.predict(0.1, 20)
    assert np.allclose(pos[:, 0], np.arange(21) * 0.1)
    # σ²(i) = 1e-4 + (i T)² 1e-2
    i = np.arange(21)
    assert np.allclose(sig3, 3 * np.sqrt(1e-4 + (0.1 * i) ** 2 * 1e-2))
    assert agent_radius(sig3[0], a.half_size_m, self_radius()) == pytest.approx(1.6 * (L + 0.03 + L))


def test_geofence_planes_keep_the_self_sphere_inside():
    planes = geofence((-2, -2, 0), (2, 2, 2.5))
    r = self_radius(np.eye(3) * 1e-4)
    assert r == pytest.approx(L + 0.03)
    inside, near_floor = np.array([0, 0, 1.0]), np.array([0, 0, 0.05])
    assert all(p.halfspace(r).margin(inside) > 0 for p in planes)
    assert min(p.halfspace(r).margin(near_floor) for p in planes) < 0   # 5 cm is closer than r_d


def test_sigmoid_cost_and_its_derivatives():
    v, d1, d2 = sigmoid_cost(1.0)
    assert v == pytest.approx(1.0)            # Q/2 on the threshold surface
    assert sigmoid_cost(-5.0)[0] == pytest.approx(2.0, abs=1e-6) and sigmoid_cost(10.0)[0] < 1e-20
    h = 1e-5
    for phi in (0.2, 0.9, 1.3, 2.0):
        v, d1, d2 = sigmoid_cost(phi)
        assert d1 == pytest.approx((sigmoid_cost(phi + h)[0] - sigmoid_cost(phi - h)[0]) / (2 * h), rel=1e-5)
        assert d2 == pytest.approx((sigmoid_cost(phi + h)[1] - sigmoid_cost(phi - h)[1]) / (2 * h), rel=1e-4)
    assert math.isfinite(sigmoid_cost(1e6)[0]) and math.isfinite(sigmoid_cost(-1e6)[0])


@pytest.mark.parametrize("make, match", [
    (lambda: Ellipsoid((0, 0, 0), (1, 0, 1)), "half-axes"),
    (lambda: Ellipsoid((0, 0, math.nan), (1, 1, 1)), "centre"),
    (lambda: Ellipsoid((0, 0, 0), (1, 1, 1), rotation=np.diag([1, 1, -1.0])), "rotation"),
    (lambda: Plane((0, 0, 0), (0, 0, 0)), "non-zero"),
    (lambda: geofence((0, 0, 0), (1, -1, 1)), "upper corner"),
    (lambda: AgentState("x", (0, 0, 0), (0, 0, 0), np.eye(3), 0.0), "6×6"),
    (lambda: AgentState("x", (0, 0, 0), (0, math.inf, 0), np.eye(6), 0.0), "velocity"),
])
def test_bad_obstacles_are_rejected(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_own_state_is_the_constructors_without_its_eigen_check():
    """``AgentState.own`` (the pipeline's own drone, every plan) holds what the constructor holds and
    still refuses a non-finite state."""
    p, v = np.array([0.1, -0.2, 1.0]), np.array([0.3, 0.0, -0.1])
    cov = np.diag([1e-6] * 3 + [1e-4] * 3)
    cov[0, 3] = cov[3, 0] = 2e-6
    a, b = AgentState.own("cf1", p, v, cov, 1.5), AgentState("cf1", p, v, cov, 1.5)
    assert (a.name, a.stamp_s, a.half_size_m) == (b.name, b.stamp_s, b.half_size_m)
    for x, y in ((a.position, b.position), (a.velocity, b.velocity), (a.covariance, b.covariance)):
        assert np.array_equal(x, y)
    np.testing.assert_array_equal(a.predict(0.1, 20)[1], b.predict(0.1, 20)[1])
    bad = cov.copy()
    bad[2, 2] = math.nan
    with pytest.raises(ValueError, match="finite"):
        AgentState.own("cf1", p, v, bad, 1.5)
    with pytest.raises(ValueError, match="finite"):
        AgentState.own("cf1", p, v, cov, math.inf)
