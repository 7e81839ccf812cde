"""Obstacles (planning/scene/obstacles.py): the distance to an ellipsoid against closed forms, the
linearisation at the centre with a fallback direction of any length, and the covariance checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.planning.scene.obstacles import AgentState, Ellipsoid, ellipsoid_distance, linearise_many


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


AXES = (0.6, 0.3, 0.4)


@pytest.mark.parametrize("yaw", [0.0, 0.9])
def test_distance_beyond_each_axis_tip_is_the_gap_to_the_tip(yaw):
    # outside an ellipsoid, a point on one of its axes is closest to that axis's tip
    e = Ellipsoid((0.5, -1.0, 1.5), AXES, rotation=_rot_z(yaw))
    pts, gaps = [], []
    for axis, a in enumerate(AXES):
        for sign in (1.0, -1.0):
            for gap in (1e-3, 0.25, 3.0):
                local = np.zeros(3)
                local[axis] = sign * (a + gap)
                pts.append(e.centre + e.rotation @ local)
                gaps.append(gap)
    np.testing.assert_allclose(ellipsoid_distance(e, np.array(pts)), gaps, rtol=1e-9, atol=1e-12)


def test_distance_to_a_sphere_is_the_centre_distance_less_the_radius():
    e = Ellipsoid((1.0, 2.0, 3.0), (0.5, 0.5, 0.5))
    rng = np.random.default_rng(3)
    pts = e.centre + rng.normal(size=(20, 3)) * 2.0
    r = np.linalg.norm(pts - e.centre, axis=1)
    pts, r = pts[r > 0.5], r[r > 0.5]
    np.testing.assert_allclose(ellipsoid_distance(e, pts), r - 0.5, rtol=1e-12, atol=1e-12)


def test_distance_off_the_axes_matches_a_fine_search_of_the_section():
    # points in the ellipsoid's x-y plane: the closest point is on the ellipse x²/a² + y²/b² = 1,
    # searched here over 200 000 angles (under 20 µm apart on the surface)
    e = Ellipsoid((0.0, 0.0, 0.0), AXES)
    theta = np.linspace(0.0, 2.0 * math.pi, 200_000, endpoint=False)
    ellipse = np.column_stack((AXES[0] * np.cos(theta), AXES[1] * np.sin(theta)))
    pts = np.array([[0.7, 0.2, 0.0], [-0.1, 0.45, 0.0], [0.5, -0.5, 0.0], [-2.0, 1.0, 0.0],
                    [0.61, 0.01, 0.0]])
    d = ellipsoid_distance(e, pts)
    for p, dp in zip(pts, d, strict=True):
        brute = float(np.min(np.hypot(ellipse[:, 0] - p[0], ellipse[:, 1] - p[1])))
        assert dp == pytest.approx(brute, abs=5e-6)
        assert dp <= brute + 1e-12  # the exact distance is never above a sampled one


def test_inside_the_distance_is_minus_the_depth_scaled_by_the_shortest_axis():
    e = Ellipsoid((0.0, 0.0, 1.0), AXES, rotation=_rot_z(0.4))
    local = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.0, -0.2], [0.6, 0.0, 0.0]])
    pts = e.centre + local @ e.rotation.T
    # ρ = 0, 0.5, 0.5, 1 (on the surface): −(1 − ρ)·0.3 m
    np.testing.assert_allclose(ellipsoid_distance(e, pts), [-0.3, -0.15, -0.15, 0.0], atol=1e-12)


@pytest.mark.parametrize("length", [1e-3, 1.0, 7.5])
def test_linearising_at_the_centre_uses_the_fallback_direction_whatever_its_length(length):
    m = np.diag(np.asarray(AXES) ** -2.0)
    centre = np.array([0.0, 0.0, 1.0])
    u = np.array([0.0, 1.0, 1.0]) / math.sqrt(2.0)
    normals, offsets = linearise_many(centre, m, centre.reshape(1, 3), fallback_dir=length * u)
    # the tangent plane where the ray along u leaves the ellipsoid
    t = 1.0 / math.sqrt(float(u @ m @ u))
    surface = centre + t * u
    grad = m @ (surface - centre)
    np.testing.assert_allclose(normals[0], grad / np.linalg.norm(grad), atol=1e-12)
    assert float(normals[0] @ surface) == pytest.approx(float(offsets[0]), abs=1e-12)


@pytest.mark.parametrize("cov", [np.eye(2) * 1e-4, np.full((3, 3), math.nan), np.diag([1e-4, -1e-3, 1e-4]),
                                 np.array([[1e-4, 1e-5, 0.0], [0.0, 1e-4, 0.0], [0.0, 0.0, 1e-4]])],
                         ids=["2x2", "nan", "negative", "asymmetric"])
def test_a_centre_covariance_must_be_a_symmetric_psd_3x3(cov):
    with pytest.raises(ValueError, match="centre covariance must be a symmetric positive semi-definite 3×3"):
        Ellipsoid((0, 0, 0), AXES, centre_cov=cov)


def test_the_velocity_block_alone_grows_the_agents_margin_linearly_in_time():
    # only a velocity variance (0.01 m²/s² on z): the position variance at τ is τ² · 0.01, so the
    # 3σ margin grows linearly, 3 · 0.1 · τ; the z row of the velocity block must be read
    cov = np.zeros((6, 6))
    cov[5, 5] = 0.01
    agent = AgentState("cf2", (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), cov, 0.0)
    _, margin = agent.predict(0.1, 10)
    np.testing.assert_allclose(margin, 3.0 * 0.1 * 0.1 * np.arange(11), rtol=1e-9, atol=1e-12)
