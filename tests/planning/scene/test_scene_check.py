"""Configuration-time scene validation (planning/scene/scene_check.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.planning.mpc.obstacle_mpc import ObstacleMpcConfig
from groundstation.planning.reference.reference_trajectories import (
    Helix,
    Hover,
    MinimumJerkSegment,
    Waypoints,
)
from groundstation.planning.scene.obstacles import SF_CONSTRAINT, Ellipsoid, Plane, geofence
from groundstation.planning.scene.scene_check import (
    SceneError,
    check_scene,
    ellipsoid_separation,
    sample_reference,
    separating_value,
)

L = 0.046
THESIS_OBSTACLE = Ellipsoid((2, 2, 2), (8 * L, 8 * L, 10 * L))
FENCE = geofence((0, 0, 0), (4, 4, 4))


# ------------------------------------------------------------------------------ sampling
def test_sample_reference_includes_the_end_time_and_positions():
    seg = MinimumJerkSegment((0, 0, 1), (1, 0, 1))
    s = sample_reference(seg, seg.duration_s, step_s=0.1)
    assert s.shape[1] == 4
    assert s[0, 0] == 0.0 and s[-1, 0] == seg.duration_s
    assert np.all(np.diff(s[:, 0]) > 0)
    np.testing.assert_allclose(s[0, 1:], (0, 0, 1))
    np.testing.assert_allclose(s[-1, 1:], (1, 0, 1))
    exact = sample_reference(Hover((1, 1, 1)), 1.0, step_s=0.25)
    np.testing.assert_allclose(exact[:, 0], [0, 0.25, 0.5, 0.75, 1.0])


def test_sample_reference_rejects_open_ended_spans():
    with pytest.raises(SceneError, match=r"finite number of seconds .*span to check"):
        sample_reference(Helix(), math.inf)
    with pytest.raises(SceneError, match="step must be a positive"):
        sample_reference(Hover((1, 1, 1)), 1.0, step_s=0.0)


# ------------------------------------------------------------------------------ (a) geofence
def test_hover_outside_the_geofence_names_time_point_plane_and_excess():
    s = sample_reference(Hover((2, 2, 4.1)), 1.0)
    with pytest.raises(SceneError, match=r"^goal \(t=1\.000 s\) \(2\.000, 2\.000, 4\.100\) m is 0\.146 m "
                                         r"beyond the ceiling, z = 4\.00 m \(plane 5\): expected at least "
                                         r"the drone's radius 0\.046 m inside it, got -0\.100 m") as info:
        check_scene(s, planes=FENCE)
    # a hover is on the wrong side at every sample: reported once, with where the reference starts
    assert len(info.value.problems) == 1
    assert f"from reference at t=0.000 s (2.000, 2.000, 4.100) m ({len(s)} of {len(s)} samples" \
        in str(info.value)
    check_scene(sample_reference(Hover((2, 2, 3.9)), 1.0), planes=FENCE)


def test_waypoints_leaving_the_geofence_report_the_first_reference_time_not_the_goal():
    wp = Waypoints([(1, 1, 1), (1, 1, 3.99), (1, 1, 1)])
    s = sample_reference(wp, wp.duration_s)
    with pytest.raises(SceneError, match=r"reference at t=\d+\.\d{3} s \(1\.000, 1\.000, 3\.9\d\d\) m is "
                                         r"0\.0\d\d m beyond the ceiling, z = 4\.00 m \(plane 5\)"
                                         r".*worst 0\.036 m outside") as info:
        check_scene(s, planes=FENCE)
    assert "goal" not in str(info.value)
    # the same trajectory inside a taller room is fine
    check_scene(s, planes=geofence((0, 0, 0), (4, 4, 4.1)))


def test_within_the_drone_radius_of_a_wall_is_outside():
    floor = Plane((0, 0, 1), (0, 0, 0))
    check_scene(np.array([[0.0, 0.0, 0.046]]), planes=[floor])
    with pytest.raises(SceneError, match=r"goal \(sample 0\).*0\.016 m beyond the floor, z = 0\.00 m "
                                         r"\(plane 0\).*got 0\.030 m"):
        check_scene(np.array([[0.0, 0.0, 0.03]]), planes=[floor])


# ------------------------------------------------------------------------------ (b) inside
def test_thesis_scene_passes_and_a_goal_inside_the_inflated_obstacle_fails():
    around = Waypoints([(0.5, 0.5, 1.0), (3, 0.5, 1.0), (3, 3, 3)])     # round the obstacle to (3, 3, 3)
    check_scene(sample_reference(around, around.duration_s), [THESIS_OBSTACLE], FENCE,
                max_ellipsoids=4, max_planes=6)
    goal = Waypoints([(3, 3, 3), (2, 2, 2.3)])
    with pytest.raises(SceneError, match=r"goal \(t=\d+\.\d{3} s\) \(2\.000, 2\.000, 2\.300\) m is inside "
                                         r"ellipsoid 0 \(centre \(2\.000, 2\.000, 2\.000\) m.*"
                                         r"move the goal outside.*the reference on the way is too"):
        check_scene(sample_reference(goal, goal.duration_s), [THESIS_OBSTACLE], FENCE)


def test_a_reference_through_an_obstacle_is_reported_as_a_reference():
    seg = MinimumJerkSegment((1, 1, 1), (3, 3, 3))       # straight through the centre (2, 2, 2)
    with pytest.raises(SceneError, match=r"reference at t=.*inside ellipsoid 0.*move the reference outside"):
        check_scene(sample_reference(seg, seg.duration_s), [THESIS_OBSTACLE])


def test_inside_uses_the_hard_constraint_inflation():
    # 0.6 m above the centre: outside the bare obstacle (0.46 m) but inside sf (r_d + r) = 0.81 m
    p = np.array([[2, 2, 2.6]])
    assert THESIS_OBSTACLE.quadratic_form(p[0], THESIS_OBSTACLE.shape_matrix()) > 1
    check_scene(p, [THESIS_OBSTACLE], safety_factor=1.0, self_radius_m=0.0)
    with pytest.raises(SceneError, match=r"inflated for the hard constraint to \(0\.662, 0\.662, 0\.810\)"):
        check_scene(p, [THESIS_OBSTACLE])


# ------------------------------------------------------------------------------ (c) overlap
def test_spheres_overlap_once_inflated():
    a = Ellipsoid((0, 0, 1), (0.3, 0.3, 0.3))
    near = Ellipsoid((0.5, 0, 1), (0.3, 0.3, 0.3))
    far = Ellipsoid((2.0, 0, 1), (0.3, 0.3, 0.3))
    goal = np.array([[1.0, 2.0, 1.0]])
    check_scene(goal, [a, far])
    with pytest.raises(SceneError, match=r"ellipsoids 0 \(centre \(0\.000, 0\.000, 1\.000\) m\) and 1 "
                                         r"\(centre \(0\.500, 0\.000, 1\.000\) m\) overlap once inflated.*"
                                         r"merge them into one enclosing ellipsoid or move them apart"):
        check_scene(goal, [a, near])


def test_separation_matches_the_sphere_formula():
    # spheres of radii r1, r2 at distance D: min_x max(φ1, φ2) = (D / (r1 + r2))²
    for r1, r2, dist in ((0.5, 0.5, 2.0), (0.2, 0.7, 0.6), (1.0, 0.1, 3.0)):
        k = ellipsoid_separation(np.eye(3) / r1**2, (0, 0, 0), np.eye(3) / r2**2, (dist, 0, 0))
        assert k == pytest.approx((dist / (r1 + r2)) ** 2, rel=1e-7)


def _random_ellipsoid(rng: np.random.Generator, centre: np.ndarray) -> Ellipsoid:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    rot = q * np.sign(np.diag(r))                  # Haar-random orthogonal matrix
    rot[:, 0] *= np.sign(np.linalg.det(rot))       # ... made proper (det = +1)
    return Ellipsoid(centre, rng.uniform(0.1, 0.6, 3), rotation=rot)


def _inside_points(e: Ellipsoid, m: np.ndarray, rng: np.random.Generator, n: int) -> np.ndarray:
    axes = np.sqrt(1.0 / np.linalg.eigvalsh(m))
    box = rng.uniform(-1, 1, (n, 3)) * axes.max() + np.asarray(e.centre)
    d = box - np.asarray(e.centre)
    return box[np.einsum("na,ab,nb->n", d, m, d) <= 1.0]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_overlap_test_agrees_with_brute_force_sampling(seed):
    rng = np.random.default_rng(seed)
    goal = np.array([[10.0, 10.0, 10.0]])
    e1 = _random_ellipsoid(rng, np.zeros(3))
    m1 = e1.shape_matrix(L, SF_CONSTRAINT)
    pts = _inside_points(e1, m1, rng, 20000)
    for dist in np.linspace(0.2, 3.0, 8):
        e2 = _random_ellipsoid(rng, dist * rng.normal(size=3) / math.sqrt(3))
        m2 = e2.shape_matrix(L, SF_CONSTRAINT)
        d2 = pts - np.asarray(e2.centre)
        phi2 = np.einsum("na,ab,nb->n", d2, m2, d2)
        k = ellipsoid_separation(m1, e1.centre, m2, e2.centre)
        # weak duality: K(t) <= max(φ1, φ2) at every point, so a common point means K <= 1
        d1 = pts - np.asarray(e1.centre)
        phi1 = np.einsum("na,ab,nb->n", d1, m1, d1)
        assert k <= np.min(np.maximum(phi1, phi2)) + 1e-9
        reach = (1.0 / np.sqrt(np.linalg.eigvalsh(m1).min()) + 1.0 / np.sqrt(np.linalg.eigvalsh(m2).min()))
        if np.any(phi2 <= 1.0):
            with pytest.raises(SceneError, match="overlap once inflated"):
                check_scene(goal, [e1, e2])
        elif np.linalg.norm(np.asarray(e2.centre)) > reach:
            check_scene(goal, [e1, e2])        # bounding spheres apart: must not report


def test_separation_is_tight_for_rotated_ellipsoids():
    """Strong duality: some point attains max_t K(t) as max(φ1, φ2) (found by a local search)."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(7)
    for _ in range(2):
        e1 = _random_ellipsoid(rng, np.zeros(3))
        e2 = _random_ellipsoid(rng, rng.normal(size=3))
        m1, m2 = e1.shape_matrix(L), e2.shape_matrix(L)
        k = ellipsoid_separation(m1, e1.centre, m2, e2.centre)
        t = np.linspace(0.01, 0.99, 50)
        assert k >= max(separating_value(m1, e1.centre, m2, e2.centre, ti) for ti in t) - 1e-12

        # min_x max(φ1, φ2) as the smooth epigraph problem min s s.t. s >= φi(x), analytic gradients
        cons = [{"type": "ineq",
                 "fun": lambda z, m=m, c=c: z[3] - (z[:3] - c) @ m @ (z[:3] - c),
                 "jac": lambda z, m=m, c=c: np.append(-2.0 * m @ (z[:3] - c), 1.0)}
                for m, c in ((m1, e1.centre), (m2, e2.centre))]
        x0 = 0.5 * (e1.centre + e2.centre)
        z0 = np.append(x0, 2.0 * max((x0 - e1.centre) @ m1 @ (x0 - e1.centre),
                                     (x0 - e2.centre) @ m2 @ (x0 - e2.centre)))
        res = minimize(lambda z: z[3], z0, jac=lambda z: np.array([0, 0, 0, 1.0]), method="SLSQP",
                       constraints=cons, options={"ftol": 1e-12, "maxiter": 500})
        x = res.x[:3]
        attained = max((x - e1.centre) @ m1 @ (x - e1.centre), (x - e2.centre) @ m2 @ (x - e2.centre))
        assert attained >= k - 1e-9                      # weak duality, at the point found
        assert attained == pytest.approx(k, rel=1e-6)    # strong duality: K's maximum is attained


# ------------------------------------------------------------------------------ (d), (e)
def test_too_many_obstacles_for_the_planner():
    oc = ObstacleMpcConfig()
    many = [Ellipsoid((i, 0, 1), (0.1, 0.1, 0.1)) for i in range(oc.max_ellipsoids + 1)]
    goal = np.array([[0.5, 3.0, 1.0]])
    with pytest.raises(SceneError, match=r"5 ellipsoids but the planner takes at most 4 "
                                         r"\(ObstacleMpcConfig\.max_ellipsoids\)"):
        check_scene(goal, many, max_ellipsoids=oc.max_ellipsoids)
    planes = [*FENCE, Plane((1, 0, 0), (-1, 0, 0))]
    with pytest.raises(SceneError, match=r"7 planes but the planner takes at most 6"):
        check_scene(goal, planes=planes, max_planes=oc.max_planes)
    check_scene(goal, many, planes)          # no limits given: only geometry checked


def test_nan_samples_and_wrong_shapes():
    s = sample_reference(Hover((1, 1, 1)), 1.0)
    s[3, 2] = np.nan
    with pytest.raises(SceneError, match=r"must be finite: 1 of 21 rows are not, first row 3"):
        check_scene(s)
    with pytest.raises(SceneError, match=r"shape \(N, 4\) .* got shape \(2, 5\)"):
        check_scene(np.zeros((2, 5)))
    with pytest.raises(SceneError, match=r"got shape \(0, 3\)"):
        check_scene(np.zeros((0, 3)))
    with pytest.raises(SceneError, match=r"got shape \(3,\)"):
        check_scene(np.zeros(3))


def test_all_problems_are_reported_together():
    bad = np.array([[0.0, 2.0, 2.0, 2.3]])          # goal inside the obstacle and above a low ceiling
    with pytest.raises(SceneError, match=r"2 problems in the scene") as info:
        check_scene(bad, [THESIS_OBSTACLE], geofence((0, 0, 0), (4, 4, 2.2)))
    assert len(info.value.problems) == 2
    assert isinstance(info.value, ValueError)
