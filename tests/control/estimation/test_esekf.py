"""groundstation.control.estimation.esekf (SPEC §3, (4.17)-(4.28)) on an analytic helix with a rotating
attitude.

Truth: p(t) on a climbing helix, q(t) = q_z(ψ) ⊗ q_y(θ) ⊗ q_x(φ) with smooth angles. IMU at 100 Hz:
the gyro sample of interval [t_k, t_k+1] is the exact mean body rate Log(q(t_k)* ⊗ q(t_k+1)) / Ts,
the accelerometer sample the specific force R(t_k)ᵀ(ā + g ẑ) with ā the interval's mean
acceleration, so the discrete model (4.17) is exact and the tests measure the filter rather than the
100 Hz discretisation. Plus constant biases and white noise of the EsekfNoise densities (seeded
numpy Generators). Mocap position (and pose) at 100 Hz with 0.5 mm / 0.005 rad noise.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass

import numpy as np
import pytest

from groundstation.control.estimation.esekf import Esekf, EsekfNoise
from groundstation.control.math import quaternion as quat
from groundstation.control.vehicle.params import GRAVITY

TS = 0.01
NOISE = EsekfNoise()
GYRO_BIAS = np.array([0.01, -0.02, 0.015])     # rad/s
ACCEL_BIAS = np.array([0.05, -0.08, 0.1])      # m/s²
# chi-square 95 % two-sided band for 9 dof (scipy.stats.chi2.ppf([0.025, 0.975], 9)).
CHI2_9_LO, CHI2_9_HI = 2.700, 19.023
INIT_STD = np.concatenate((np.full(3, 0.01), np.full(3, 1.0), np.full(3, 0.05), np.full(3, 0.2),
                           np.full(3, 0.05)))


def truth(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity, acceleration (N,3) and attitude (N,4) of the helix at times t."""
    r, w, c = 1.0, 0.5, 0.1
    p = np.stack((r * np.cos(w * t), r * np.sin(w * t), 1.0 + c * t), axis=-1)
    v = np.stack((-r * w * np.sin(w * t), r * w * np.cos(w * t), np.full_like(t, c)), axis=-1)
    a = np.stack((-r * w * w * np.cos(w * t), -r * w * w * np.sin(w * t), np.zeros_like(t)), axis=-1)
    yaw = 0.3 * t + 0.2 * np.sin(0.7 * t)
    pitch = 0.15 * np.sin(1.1 * t)
    roll = 0.2 * np.sin(0.9 * t + 0.3)
    return p, v, a, quat.from_euler_zyx(roll, pitch, yaw)


@dataclass
class Data:
    t: np.ndarray          # (N+1,) sample times, t[0] = 0
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    gyro: np.ndarray       # (N,): sample k drives t[k] -> t[k+1]
    accel: np.ndarray
    mocap_p: np.ndarray    # (N+1, 3)
    mocap_q: np.ndarray    # (N+1, 4)


def make_data(seed: int, duration: float) -> Data:
    rng = np.random.default_rng(seed)
    n = round(duration / TS)
    t = np.arange(n + 1) * TS
    p, v, _, q = truth(t)
    rate = quat.to_rotation_vector(quat.multiply(quat.conjugate(q[:-1]), q[1:])) / TS
    a_mean = (v[1:] - v[:-1]) / TS
    f = quat.rotate_inverse(q[:-1], a_mean + np.array([0.0, 0.0, GRAVITY]))
    gyro = rate + GYRO_BIAS + rng.standard_normal((n, 3)) * NOISE.gyro_noise_density / np.sqrt(TS)
    accel = f + ACCEL_BIAS + rng.standard_normal((n, 3)) * NOISE.accel_noise_density / np.sqrt(TS)
    mp = p + rng.standard_normal(p.shape) * NOISE.position_std
    mq = quat.multiply(q, quat.from_rotation_vector(rng.standard_normal((n + 1, 3)) * NOISE.attitude_std))
    return Data(t, p, v, q, gyro, accel, mp, mq)


def new_filter(d: Data, **kw) -> Esekf:
    f = Esekf(**kw)
    f.initialize(0.0, d.mocap_p[0], d.mocap_q[0], covariance=INIT_STD ** 2)
    return f


@dataclass
class Run:
    pos_err: np.ndarray
    vel_err: np.ndarray
    att_err: np.ndarray
    nees: np.ndarray
    pos_var: np.ndarray
    filt: Esekf


def run(d: Data, pose: bool = True, dropout: tuple[float, float] | None = None) -> Run:
    f = new_filter(d)
    n = len(d.gyro)
    pe, ve, ae, ne, pv = (np.zeros(n) for _ in range(5))
    for k in range(n):
        tk = d.t[k + 1]
        f.predict(tk, d.gyro[k], d.accel[k])
        if dropout is None or not (dropout[0] <= tk < dropout[1]):
            if pose:
                f.update_pose(tk, d.mocap_p[k + 1], d.mocap_q[k + 1])
            else:
                f.update_position(tk, d.mocap_p[k + 1])
        s = f.state()
        pe[k] = np.linalg.norm(s.position - d.p[k + 1])
        ve[k] = np.linalg.norm(s.velocity - d.v[k + 1])
        ae[k] = quat.angle_between(s.quaternion, d.q[k + 1])
        ne[k] = f.nees(d.p[k + 1], d.v[k + 1], d.q[k + 1])
        pv[k] = np.trace(s.covariance[:3, :3])
    return Run(pe, ve, ae, ne, pv, f)


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x ** 2)))


@pytest.fixture(scope="module")
def pose_runs() -> list[tuple[Data, Run]]:
    out = []
    for seed in range(4):
        d = make_data(seed, 12.0)
        out.append((d, run(d, pose=True)))
    return out


WARM = 300   # samples (3 s) of convergence excluded from the statistics


def test_accuracy_pose_updates(pose_runs):
    d, r = pose_runs[0]
    s = r.filt.state()
    raw = rms(np.linalg.norm(d.mocap_p - d.p, axis=1))
    fd = rms(np.linalg.norm(np.diff(d.mocap_p, axis=0) / TS - (d.v[1:] + d.v[:-1]) / 2, axis=1))
    pos, vel, att = rms(r.pos_err[WARM:]), rms(r.vel_err[WARM:]), np.degrees(rms(r.att_err[WARM:]))
    print(f"\npose: pos RMSE {pos * 1e3:.3f} mm (raw mocap {raw * 1e3:.3f} mm), "
          f"vel RMSE {vel * 1e3:.2f} mm/s (mocap finite difference {fd * 1e3:.1f} mm/s), "
          f"att RMSE {att:.3f} deg")
    print(f"gyro bias err {s.gyro_bias - GYRO_BIAS}, accel bias err {s.accel_bias - ACCEL_BIAS}")
    assert pos < raw
    assert pos > 0.2 * raw
    assert vel < 0.2 * fd
    assert att < 0.3
    assert np.all(np.abs(s.gyro_bias - GYRO_BIAS) < 2e-3)
    assert np.all(np.abs(s.accel_bias - ACCEL_BIAS) < 0.02)
    st = r.filt.stats()
    assert s.healthy and st["gated_position"] + st["gated_attitude"] < 0.01 * len(d.gyro)


def test_accuracy_position_only():
    d = make_data(7, 12.0)
    r = run(d, pose=False)
    raw = rms(np.linalg.norm(d.mocap_p - d.p, axis=1))
    pos, vel = rms(r.pos_err[WARM:]), rms(r.vel_err[WARM:])
    s = r.filt.state()
    tilt = quat.angle_between(s.quaternion, d.q[-1])
    print(f"\nposition only: pos RMSE {pos * 1e3:.3f} mm, vel RMSE {vel * 1e3:.2f} mm/s, "
          f"att RMSE {np.degrees(rms(r.att_err[WARM:])):.3f} deg, NEES mean {r.nees[WARM:].mean():.2f}")
    assert pos < raw
    assert vel < 0.03
    assert np.degrees(tilt) < 2.0


def test_nees_consistency(pose_runs):
    means = [float(r.nees[WARM:].mean()) for _, r in pose_runs]
    inside = [float(np.mean((r.nees[WARM:] > CHI2_9_LO) & (r.nees[WARM:] < CHI2_9_HI))) for _, r in pose_runs]
    print("\ntime-averaged NEES (9 dof) per seed:", [f"{m:.2f}" for m in means],
          " fraction of samples in the 95 % band:", [f"{x:.2f}" for x in inside])
    assert sum(CHI2_9_LO < m < CHI2_9_HI for m in means) >= 3
    # tighter: the mean over seeds within ±40 % of 9
    assert 0.6 * 9 < np.mean(means) < 1.4 * 9


def test_dropout_covariance_grows_and_reconverges():
    d = make_data(11, 14.0)
    t0, t1 = 10.0, 10.5
    r = run(d, pose=False, dropout=(t0, t1))
    tt = d.t[1:]
    before = r.pos_var[np.searchsorted(tt, t0) - 1]
    end = r.pos_var[np.searchsorted(tt, t1) - 1]
    steady = rms(r.pos_err[(tt > 5.0) & (tt < t0)])
    peak = r.pos_err[(tt >= t0) & (tt < t1)].max()
    after = r.pos_err[(tt >= t1 + 0.5)]
    print(f"\ndropout: pos var trace {before:.2e} -> {end:.2e} m², err steady {steady * 1e3:.2f} mm, "
          f"peak {peak * 1e3:.2f} mm, max 0.5 s after return {after.max() * 1e3:.2f} mm")
    assert end > 10 * before
    assert after.max() < 4 * steady
    assert r.filt.stats()["gated_position"] <= 3


def test_outliers_rejected_state_unaffected(pose_runs):
    d = make_data(0, 4.0)
    f = new_filter(d)
    for k in range(len(d.gyro)):
        f.predict(d.t[k + 1], d.gyro[k], d.accel[k])
        f.update_pose(d.t[k + 1], d.mocap_p[k + 1], d.mocap_q[k + 1])
    t, p, q = d.t[-1], d.p[-1], d.q[-1]
    ref = f.state()

    def same(s):
        return all(np.array_equal(getattr(s, n), getattr(ref, n)) for n in
                   ("position", "velocity", "quaternion", "gyro_bias", "accel_bias", "covariance"))

    assert not f.update_position(t, p + np.array([0.5, 0.0, 0.0]))
    assert not f.update_pose(t, p + np.array([0.0, 0.0, -0.5]), q)
    flipped = quat.multiply(q, quat.from_axis_angle([1.0, 0.0, 0.0], np.pi))
    wrong90 = quat.multiply(q, quat.from_axis_angle([0.0, 0.0, 1.0], np.pi / 2))
    swapped = q[[0, 2, 1, 3]]
    for bad in (flipped, wrong90, swapped, -flipped):
        assert not f.update_pose(t, p, bad)
    assert same(f.state())
    assert f.state().healthy
    st = f.stats()
    assert st["gated_position"] == 2 and st["gated_attitude"] == 4
    # the quaternion sign does not matter
    g = copy.deepcopy(f)
    assert f.update_pose(t, d.mocap_p[-1], d.mocap_q[-1])
    assert g.update_pose(t, d.mocap_p[-1], -d.mocap_q[-1])
    a, b = f.state(), g.state()
    np.testing.assert_allclose(a.position, b.position, atol=1e-12)
    np.testing.assert_allclose(a.covariance, b.covariance, atol=1e-15)
    assert quat.angle_between(a.quaternion, b.quaternion) < 1e-9


def test_late_measurement_equals_in_order():
    d = make_data(3, 3.0)
    lag = 3   # samples: 30 ms
    f_in = new_filter(d)
    f_late = new_filter(d)
    n = len(d.gyro)
    results_in, results_late = [], []
    for k in range(n):
        tk = d.t[k + 1]
        f_in.predict(tk, d.gyro[k], d.accel[k])
        results_in.append(f_in.update_pose(tk, d.mocap_p[k + 1], d.mocap_q[k + 1]))
        f_late.predict(tk, d.gyro[k], d.accel[k])
        j = k - lag   # the measurement of sample j arrives now, 30 ms after its timestamp
        if j >= 0:
            results_late.append(f_late.update_pose(d.t[j + 1], d.mocap_p[j + 1], d.mocap_q[j + 1]))
    # deliver the last `lag` measurements, then compare
    for j in range(n - lag, n):
        results_late.append(f_late.update_pose(d.t[j + 1], d.mocap_p[j + 1], d.mocap_q[j + 1]))
    a, b = f_in.state(), f_late.state()
    assert results_in == results_late
    assert f_late.stats()["late_applied"] == n - 1   # all but the last, which is in order
    np.testing.assert_allclose(b.position, a.position, atol=1e-9)
    np.testing.assert_allclose(b.velocity, a.velocity, atol=1e-9)
    np.testing.assert_allclose(b.gyro_bias, a.gyro_bias, atol=1e-9)
    np.testing.assert_allclose(b.covariance, a.covariance, atol=1e-12)
    assert quat.angle_between(a.quaternion, b.quaternion) < 1e-9
    # single late measurement vs. in order, on top of a converged filter
    g_in, g_late = copy.deepcopy(f_in), copy.deepcopy(f_in)
    t_last = d.t[-1]
    extra = make_data(99, 0.1)
    m_p = None
    for i in range(3):
        g_late.predict(t_last + (i + 1) * TS, extra.gyro[i], extra.accel[i])
        g_in.predict(t_last + (i + 1) * TS, extra.gyro[i], extra.accel[i])
        if i == 0:
            m_p = g_in.state().position + 1e-3 * np.array([1.0, -1.0, 0.5])
            assert g_in.update_position(t_last + TS, m_p)
    assert g_late.update_position(t_last + TS, m_p)    # 20 ms late
    np.testing.assert_allclose(g_late.state().position, g_in.state().position, atol=1e-12)
    # older than the history: dropped and counted, state unchanged
    before = g_late.state()
    assert not g_late.update_position(t_last - 0.6, m_p)
    assert g_late.stats()["late_dropped"] == 1
    np.testing.assert_array_equal(g_late.state().position, before.position)


def test_bad_input_refused_and_flagged():
    d = make_data(5, 1.0)
    f = new_filter(d)
    for k in range(50):
        f.predict(d.t[k + 1], d.gyro[k], d.accel[k])
        f.update_position(d.t[k + 1], d.mocap_p[k + 1])
    ref = f.state()
    assert ref.healthy
    t = d.t[51]
    f.predict(t, [np.nan, 0.0, 0.0], d.accel[50])
    s = f.state()
    assert not s.healthy and "IMU" in s.reason
    np.testing.assert_array_equal(s.position, ref.position)
    assert s.time == ref.time
    f.predict(t, d.gyro[50], [0.0, np.inf, 9.8])
    f.predict(t, d.gyro[50][:2], d.accel[50])
    assert f.stats()["imu_refused"] == 3
    assert not f.update_position(t, [np.nan, 0.0, 1.0])
    assert not f.update_pose(t, d.mocap_p[51], [0.0, 0.0, 0.0, 0.0])
    assert not f.update_pose(t, d.mocap_p[51], [np.nan, 0.0, 0.0, 1.0])
    assert not f.update_position(t, d.mocap_p[51], std=-1.0)
    assert f.stats()["meas_refused"] == 4
    # a good sample and an accepted update restore health
    f.predict(t, d.gyro[50], d.accel[50])
    assert f.update_position(t, d.mocap_p[51])
    assert f.state().healthy
    # non-monotonic timestamp
    f.predict(t - 0.005, d.gyro[50], d.accel[50])
    assert not f.state().healthy and "timestamp" in f.state().reason
    assert f.state().time == t
    # IMU gap > max_gap_s: not integrated, covariance reset, flagged
    f.predict(t + 1.0, d.gyro[51], d.accel[51])
    s = f.state()
    assert not s.healthy and "gap" in s.reason and s.time == t + 1.0
    assert np.all(np.isfinite(s.covariance)) and np.all(np.isfinite(s.position))
    np.testing.assert_allclose(np.diag(s.covariance)[:9], INIT_STD[:9] ** 2)
    # covariance that is not positive definite: the update is rolled back and flagged
    g = new_filter(d)
    snap = list(g._snap)
    bad = snap[6].copy()
    bad[9, 9] = -1.0
    snap[6] = bad
    g._snap = tuple(snap)
    assert not g.update_position(0.0, d.mocap_p[0])
    assert not g.state().healthy and "positive definite" in g.state().reason
    # nothing ever became NaN
    for s in (f.state(), g.state()):
        assert np.all(np.isfinite(s.position)) and np.all(np.isfinite(s.quaternion))
    with pytest.raises(RuntimeError):
        Esekf().predict(0.1, [0, 0, 0], [0, 0, 9.81])


def test_specific_force_switch_and_hover():
    """[A-19]: at rest, specific force +g ẑ gives zero acceleration; the kinematic model needs 0."""
    for sf, a_m in ((True, [0.0, 0.0, GRAVITY]), (False, [0.0, 0.0, 0.0])):
        f = Esekf(specific_force_model=sf)
        f.initialize(0.0, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0])
        for k in range(100):
            f.predict((k + 1) * TS, [0.0, 0.0, 0.0], a_m)
        s = f.state()
        np.testing.assert_allclose(s.position, [0.0, 0.0, 1.0], atol=1e-12)
        np.testing.assert_allclose(s.velocity, 0.0, atol=1e-12)
        assert s.covariance[0, 0] > (0.01 ** 2)   # grew with velocity uncertainty


def test_cost_of_predict_and_update():
    d = make_data(2, 10.0)
    f = new_filter(d)
    n = len(d.gyro)
    t0 = time.perf_counter()
    for k in range(n):
        f.predict(d.t[k + 1], d.gyro[k], d.accel[k])
        f.update_position(d.t[k + 1], d.mocap_p[k + 1])
    dt = (time.perf_counter() - t0) / n
    print(f"\npredict + update_position: {dt * 1e6:.0f} µs per step ({n} steps)")
    assert f.state().healthy


def test_barometer_and_magnetometer_updates_correct_height_and_yaw():
    """(4.5) and (4.3) [A-22]: a barometer pulls z, a magnetometer observes yaw (which position
    alone observes only weakly); outliers are gated; bad values refused."""
    import math as _m

    import numpy as _np

    from groundstation.control.estimation.esekf import Esekf as _Esekf
    from groundstation.control.math import quaternion as _q

    yaw = 0.2  # a linearised filter pulls in a small initial yaw error (large ones converge slowly)
    q_true = _q.from_euler_zyx(0.0, 0.0, yaw)
    e = _Esekf()
    e.initialize(0.0, (0.0, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0),
                 covariance=_np.concatenate((_np.full(3, 0.2), _np.full(3, 0.1), _np.full(3, 1.0),
                                             _np.full(3, 0.01), _np.full(3, 0.001))) ** 2)
    # A mostly horizontal field: yaw is a rotation about z, so a vertical field would barely see it.
    b_world = _np.array([0.9, 0.0, -0.4])
    for k in range(1, 201):
        t = 0.01 * k
        e.predict(t, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81))
        assert e.update_barometer(t, 1.2 + 40.0, std=0.05, offset_m=40.0)
        assert e.update_magnetometer(t, _q.rotate_inverse(q_true, b_world), b_world, std=0.02)
    st = e.state()
    assert st.position[2] == pytest.approx(1.2, abs=0.02)
    assert _q.to_euler_zyx(st.quaternion)[2] == pytest.approx(yaw, abs=0.02)
    assert not e.update_barometer(2.01, 41.2 + 5.0, std=0.05, offset_m=40.0)  # 5 m jump: gated
    assert not e.update_barometer(2.01, _m.nan)
    assert not e.update_magnetometer(2.01, (_m.inf, 0.0, 0.0), b_world)


def test_a_late_measurement_counts_and_mends_the_health_like_one_in_order():
    """A late pose was applied with the re-run's silence: not counted as accepted or gated, and it
    never set ``healthy`` back after a fault, so a filter fed only late poses (real time: the pose
    is older than the newest IMU sample) stayed unhealthy after a fault."""
    d = make_data(21, 3.0)
    f = new_filter(d)
    for k in range(100):
        f.predict(d.t[k + 1], d.gyro[k], d.accel[k])
        f.update_pose(d.t[k + 1], d.mocap_p[k + 1], d.mocap_q[k + 1])
    f.predict(d.t[101], (float("nan"), 0.0, 0.0), d.accel[100])    # a refused sample: a fault
    assert not f.state().healthy
    for k in range(100, 103):                                       # three samples, then a late pose
        f.predict(d.t[k + 1], d.gyro[k], d.accel[k])
    assert f.update_pose(d.t[102], d.mocap_p[102], d.mocap_q[102])
    assert f.state().healthy
    s = f.stats()
    assert s["late_applied"] == 1 and s["meas_accepted"] == 101
    assert not f.update_pose(d.t[102] + 0.001, d.mocap_p[102] + 1.0, d.mocap_q[102])   # late, 1 m off
    assert f.stats()["gated_position"] == s["gated_position"] + 1
