"""groundstation.control.math.quaternion against scipy's Rotation (scalar-LAST, so every comparison
converts)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from groundstation.control.math import quaternion as quat

RNG = np.random.default_rng(1234)


def random_unit(n: int) -> np.ndarray:
    q = RNG.standard_normal((n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def near_180(n: int) -> np.ndarray:
    """Rotations within 1e-4 rad of half a turn about random axes."""
    axes = RNG.standard_normal((n, 3))
    angles = np.pi - RNG.uniform(0.0, 1e-4, n)
    return quat.from_axis_angle(axes, angles)


SAMPLES = np.concatenate((random_unit(200), near_180(50), quat.identity((1,)),
                          -quat.identity((1,)), -random_unit(20)))


def scipy_rot(q: np.ndarray) -> Rotation:
    return Rotation.from_quat(quat.to_xyzw(q))


def same_rotation(q: np.ndarray, p: np.ndarray, atol: float = 1e-12) -> bool:
    """q and p are the same rotation (q = ±p)."""
    return bool(np.all(np.minimum(np.abs(q - p).max(-1), np.abs(q + p).max(-1)) < atol))


def test_scalar_first_conversion_is_explicit():
    # A 90° rotation about z: scalar-first [cos45, 0, 0, sin45], scipy's xyzw [0, 0, sin45, cos45].
    q = quat.from_axis_angle([0.0, 0.0, 1.0], np.pi / 2)
    c = np.sqrt(0.5)
    np.testing.assert_allclose(q, [c, 0.0, 0.0, c], atol=1e-15)
    np.testing.assert_allclose(quat.to_xyzw(q), [0.0, 0.0, c, c], atol=1e-15)
    np.testing.assert_allclose(quat.to_xyzw(q), Rotation.from_euler("z", 90, degrees=True).as_quat(),
                               atol=1e-15)
    np.testing.assert_allclose(quat.from_xyzw(quat.to_xyzw(SAMPLES)), SAMPLES, atol=0)


def test_rotation_matrix_matches_scipy():
    np.testing.assert_allclose(quat.to_rotation_matrix(SAMPLES), scipy_rot(SAMPLES).as_matrix(),
                               atol=1e-12)


def test_q_and_minus_q_give_the_same_matrix_and_vector_rotation():
    v = RNG.standard_normal((len(SAMPLES), 3))
    np.testing.assert_allclose(quat.to_rotation_matrix(-SAMPLES), quat.to_rotation_matrix(SAMPLES),
                               atol=1e-15)
    np.testing.assert_allclose(quat.rotate(-SAMPLES, v), quat.rotate(SAMPLES, v), atol=1e-12)


def test_rotate_matches_scipy_and_sandwich_product():
    v = RNG.standard_normal((len(SAMPLES), 3))
    expected = scipy_rot(SAMPLES).apply(v)
    np.testing.assert_allclose(quat.rotate(SAMPLES, v), expected, atol=1e-12)
    pure = np.concatenate((np.zeros((len(v), 1)), v), axis=1)
    sandwich = quat.multiply(quat.multiply(SAMPLES, pure), quat.conjugate(SAMPLES))
    np.testing.assert_allclose(sandwich[:, 1:], expected, atol=1e-12)
    np.testing.assert_allclose(sandwich[:, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(quat.rotate_inverse(SAMPLES, expected), v, atol=1e-12)


def test_hamilton_product_composes_like_scipy():
    q, p = random_unit(100), random_unit(100)
    composed = quat.multiply(q, p)
    expected = (scipy_rot(q) * scipy_rot(p)).as_quat()  # scipy: apply p first, then q
    assert same_rotation(composed, quat.from_xyzw(expected))
    # Non-commutative, and the identity is neutral.
    assert not np.allclose(quat.multiply(q, p), quat.multiply(p, q))
    np.testing.assert_allclose(quat.multiply(q, quat.identity((100,))), q, atol=0)


def test_inverse_conjugate_and_normalize():
    q = SAMPLES * 3.0
    np.testing.assert_allclose(quat.multiply(q, quat.inverse(q)),
                               quat.identity((len(q),)), atol=1e-12)
    np.testing.assert_allclose(quat.norm(quat.normalize(q)), 1.0, atol=1e-15)
    np.testing.assert_allclose(quat.conjugate(SAMPLES), quat.inverse(SAMPLES), atol=1e-12)
    with pytest.raises(ValueError, match="zero"):
        quat.normalize([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="length 4"):
        quat.multiply([1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])


def test_rotation_vector_maps_match_scipy_including_near_pi_and_zero():
    rotvec = quat.to_rotation_vector(SAMPLES)
    expected = scipy_rot(SAMPLES).as_rotvec()
    # Near π the vector's sign is ambiguous (φ and -φ are almost the same rotation): compare both.
    diff = np.minimum(np.abs(rotvec - expected).max(1), np.abs(rotvec + expected).max(1))
    assert diff.max() < 1e-8
    assert np.all(np.linalg.norm(rotvec, axis=1) <= np.pi + 1e-12)
    assert same_rotation(quat.from_rotation_vector(rotvec), SAMPLES, atol=1e-9)
    # Identity and a tiny rotation use the series branch.
    np.testing.assert_allclose(quat.to_rotation_vector(quat.identity()), 0.0, atol=0)
    tiny = np.array([1e-9, -2e-9, 3e-9])
    np.testing.assert_allclose(quat.to_rotation_vector(quat.from_rotation_vector(tiny)), tiny,
                               rtol=1e-9)
    np.testing.assert_allclose(quat.from_rotation_vector(tiny),
                               quat.from_xyzw(Rotation.from_rotvec(tiny).as_quat()), atol=1e-15)


def test_general_exp_log_are_inverse():
    q = RNG.standard_normal((50, 4))  # not unit
    np.testing.assert_allclose(quat.exp(quat.log(q)), q, atol=1e-12)
    # exp of a pure quaternion [0, φ/2] is the rotation Exp(φ) (SPEC §0.2).
    phi = RNG.standard_normal((50, 3))
    pure = np.concatenate((np.zeros((50, 1)), 0.5 * phi), axis=1)
    np.testing.assert_allclose(quat.exp(pure), quat.from_rotation_vector(phi), atol=1e-12)


def test_matrix_to_quaternion_round_trip_is_stable_near_pi():
    back = quat.from_rotation_matrix(quat.to_rotation_matrix(SAMPLES))
    assert same_rotation(back, SAMPLES, atol=1e-9)
    assert np.all(back[:, 0] >= 0.0)


def test_euler_zyx_matches_scipy_intrinsic_ZYX():
    angles = np.column_stack((RNG.uniform(-np.pi, np.pi, 200), RNG.uniform(-1.5, 1.5, 200),
                              RNG.uniform(-np.pi, np.pi, 200)))  # roll, pitch, yaw
    q = quat.from_euler_zyx(angles[:, 0], angles[:, 1], angles[:, 2])
    expected = Rotation.from_euler("ZYX", angles[:, ::-1]).as_quat()
    assert same_rotation(q, quat.from_xyzw(expected))
    roll, pitch, yaw = quat.to_euler_zyx(q)
    np.testing.assert_allclose(np.column_stack((roll, pitch, yaw)), angles, atol=1e-9)
    # Composition order q_z ⊗ q_y ⊗ q_x.
    qx = quat.from_axis_angle([1, 0, 0], angles[:, 0])
    qy = quat.from_axis_angle([0, 1, 0], angles[:, 1])
    qz = quat.from_axis_angle([0, 0, 1], angles[:, 2])
    np.testing.assert_allclose(quat.multiply(qz, quat.multiply(qy, qx)), q, atol=1e-12)


def test_positive_pitch_tilts_the_thrust_axis_towards_plus_x():
    # Sign convention the controllers rely on: pitch up by +θ (ZYX) rotates body z towards +x.
    z_body = quat.rotate(quat.from_euler_zyx(0.0, 0.3, 0.0), [0.0, 0.0, 1.0])
    assert z_body[0] > 0.29 and abs(z_body[1]) < 1e-15
    z_body = quat.rotate(quat.from_euler_zyx(0.3, 0.0, 0.0), [0.0, 0.0, 1.0])
    assert z_body[1] < -0.29  # positive roll tilts thrust towards -y


def test_shortest_arc_is_the_minimal_rotation_and_handles_antiparallel():
    a = RNG.standard_normal((100, 3))
    b = RNG.standard_normal((100, 3)) * 5.0
    q = quat.shortest_arc(a, b)
    np.testing.assert_allclose(quat.norm(q), 1.0, atol=1e-12)
    ua = a / np.linalg.norm(a, axis=1, keepdims=True)
    ub = b / np.linalg.norm(b, axis=1, keepdims=True)
    np.testing.assert_allclose(quat.rotate(q, ua), ub, atol=1e-12)
    # Minimal: its angle equals the angle between the vectors.
    np.testing.assert_allclose(quat.angle(q), np.arccos(np.clip(np.sum(ua * ub, 1), -1, 1)),
                               atol=1e-7)
    # The thesis's (3.10) from body z: no yaw component.
    qz = quat.shortest_arc([0.0, 0.0, 1.0], b)
    np.testing.assert_allclose(qz[:, 3], 0.0, atol=1e-15)
    # Antiparallel: a half turn about an axis perpendicular to a.
    flip = quat.shortest_arc([0.0, 0.0, 2.0], [0.0, 0.0, -1.0])
    np.testing.assert_allclose(quat.rotate(flip, [0.0, 0.0, 1.0]), [0.0, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(flip, [0.0, 1.0, 0.0, 0.0], atol=1e-15)
    flip_x = quat.shortest_arc([1.0, 0.0, 0.0], [-3.0, 0.0, 0.0])
    np.testing.assert_allclose(quat.rotate(flip_x, [1.0, 0.0, 0.0]), [-1.0, 0.0, 0.0], atol=1e-12)
    with pytest.raises(ValueError):
        quat.shortest_arc([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])


def test_kinematics_integrates_to_the_exponential_map():
    # Constant body rate ω for time t: q(t) = q0 ⊗ Exp(ω t) (2.21).
    q0 = random_unit(1)[0]
    w = np.array([0.3, -1.2, 2.0])
    q = q0.copy()
    h = 1e-4
    for _ in range(10000):  # RK4 on (2.21)
        k1 = quat.kinematics(q, w)
        k2 = quat.kinematics(q + 0.5 * h * k1, w)
        k3 = quat.kinematics(q + 0.5 * h * k2, w)
        k4 = quat.kinematics(q + h * k3, w)
        q = q + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(q, quat.multiply(q0, quat.from_rotation_vector(w * 1.0)), atol=1e-10)


def test_skew_is_the_cross_product_matrix():
    a = RNG.standard_normal((10, 3))
    b = RNG.standard_normal((10, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", quat.skew(a), b), np.cross(a, b), atol=1e-14)


def test_yaw_of_unit_equals_the_vectorised_yaw():
    import numpy as np

    from groundstation.control.math.quaternion import yaw_of, yaw_of_unit

    rng = np.random.default_rng(7)
    for q in rng.normal(size=(200, 4)):
        q = q / np.linalg.norm(q)
        assert abs(yaw_of_unit(tuple(q)) - float(yaw_of(q))) < 1e-12
