"""groundstation.core.esekf_estimate: the ESEKF stage of the pipeline.

Truth: the thesis's helix (r 0.2 m, 0.2 Hz, climbing 0.1 m/s) with a rocking attitude and a turning
heading. IMU at 100 Hz as the firmware's log block gives it: the sample stamped t_k+1 is the mean body
rate and specific force over [t_k, t_k+1] (the interval it drives), with constant biases and the
telemetry's white noise; mocap at 100 Hz (0.5 mm, 0.005 rad), on the IMU's clock or offset from it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.control.math import quaternion as quat
from groundstation.control.vehicle.params import GRAVITY
from groundstation.core.esekf_estimate import RESET_AFTER_GATED, EsekfEstimate

TS = 0.01
GYRO_BIAS = np.array([0.004, -0.006, 0.003])   # rad/s: what the boot calibration leaves
ACCEL_BIAS = np.array([0.10, -0.15, 0.08])     # m/s²: the BMI088 offset the firmware leaves in
GYRO_STD = 0.15 * math.pi / 180.0              # one 1 kHz sample's white noise (sim_sensors)
ACCEL_STD = 2.1e-3 * GRAVITY


def truth(t: np.ndarray):
    r, w, c = 0.2, 2.0 * math.pi * 0.2, 0.1
    p = np.stack((r * np.cos(w * t), r * np.sin(w * t), 0.5 + c * t), axis=-1)
    v = np.stack((-r * w * np.sin(w * t), r * w * np.cos(w * t), np.full_like(t, c)), axis=-1)
    q = quat.from_euler_zyx(0.05 * np.sin(1.3 * t), 0.06 * np.sin(0.9 * t + 0.4), 0.3 * t)
    return p, v, q


def stream(seed: int, duration: float, pose_offset_s: float = 0.0):
    """(IMU samples [(t, gyro, accel)], poses [(t, p, q)], truth at the pose times (p, v))."""
    rng = np.random.default_rng(seed)
    n = round(duration / TS)
    t = np.arange(n + 1) * TS
    _, v, q = truth(t)
    rate = quat.to_rotation_vector(quat.multiply(quat.conjugate(q[:-1]), q[1:])) / TS
    f = quat.rotate_inverse(q[:-1], (v[1:] - v[:-1]) / TS + np.array([0.0, 0.0, GRAVITY]))
    gyro = rate + GYRO_BIAS + rng.normal(0.0, GYRO_STD, (n, 3))
    acc = f + ACCEL_BIAS + rng.normal(0.0, ACCEL_STD, (n, 3))
    imu = [(float(t[k + 1]), gyro[k], acc[k]) for k in range(n)]
    tp = t + pose_offset_s
    pp, vp, qp = truth(tp)
    mp = pp + rng.normal(0.0, 0.5e-3, pp.shape)
    mq = quat.multiply(qp, quat.from_rotation_vector(rng.normal(0.0, 0.005, (n + 1, 3))))
    poses = [(float(tp[k]), mp[k], mq[k]) for k in range(n + 1)]
    return imu, poses, (pp, vp)


def fly(est: EsekfEstimate, imu, poses, late_by: int = 0):
    """Feed in time order (poses ``late_by`` samples late); the estimate at each pose time."""
    events = [(ti, 0, k) for k, (ti, _, _) in enumerate(imu)]
    # (the first pose starts the filter: it comes in time)
    events += [(poses[k][0] + (late_by * TS + 1e-6 if late_by and k else 0.0), 1, k)
               for k in range(len(poses))]
    out = {}
    for _, kind, k in sorted(events):
        if kind == 0:
            est.on_imu(*imu[k])
        else:
            est.on_pose(*poses[k])
            out[k] = est.estimate(poses[k][0] + (late_by * TS if k else 0.0))
    return out


def errors(out, truth_pv, late_by: int = 0, warm_s: float = 2.0):
    pp, vp = truth_pv
    pe, ve = [], []
    for k, e in out.items():
        if k * TS < warm_s or e is None or k + late_by >= len(pp):
            continue
        pe.append(np.linalg.norm(np.asarray(e[0]) - pp[k + late_by]))
        ve.append(np.linalg.norm(np.asarray(e[1]) - vp[k + late_by]))
    return np.array(pe), np.array(ve)


def test_tracks_the_helix_within_millimetres():
    imu, poses, tr = stream(1, 10.0)
    est = EsekfEstimate()
    pe, ve = errors(fly(est, imu, poses), tr)
    rms_p, rms_v = math.sqrt(np.mean(pe ** 2)), math.sqrt(np.mean(ve ** 2))
    print(f"\nposition RMSE {rms_p * 1e3:.2f} mm (max {pe.max() * 1e3:.2f}), velocity RMSE "
          f"{rms_v * 1e3:.1f} mm/s (max {ve.max() * 1e3:.1f})")
    assert est.healthy and est.reason == ""
    assert rms_p < 1e-3 and pe.max() < 3e-3
    assert rms_v < 0.01 and ve.max() < 0.04
    ab, wb = est.biases()
    assert np.all(np.abs(np.asarray(ab) - ACCEL_BIAS) < 0.05)
    assert np.all(np.abs(np.asarray(wb) - GYRO_BIAS) < 3e-3)
    cov = est.covariance()
    assert cov.shape == (6, 6) and np.all(np.diag(cov) > 0.0) and math.sqrt(cov[0, 0]) < 2e-3


def test_poses_between_imu_samples_meet_the_state_of_their_time():
    """Mocap stamped 5 ms after each IMU sample (mocap and radio are not in phase): the pose is
    applied after holding the IMU sample up to its time, so the estimate keeps millimetres."""
    imu, poses, tr = stream(2, 10.0, pose_offset_s=0.005)
    pe, ve = errors(fly(EsekfEstimate(), imu, poses), tr)
    # measured 0.29 mm; applied to the state 5 ms before its time, 1.41 mm
    assert math.sqrt(np.mean(pe ** 2)) < 0.8e-3
    assert math.sqrt(np.mean(ve ** 2)) < 0.02


def test_late_poses_give_what_poses_in_time_give():
    imu, poses, tr = stream(3, 6.0)
    a, b = EsekfEstimate(), EsekfEstimate()
    fly(a, imu, poses)
    out_late = fly(b, imu, poses, late_by=3)      # each pose 30 ms late, after three IMU samples
    t_end = imu[-1][0]
    ea, eb = a.estimate(t_end), b.estimate(t_end)
    assert np.allclose(ea[0], eb[0], atol=1e-9) and np.allclose(ea[1], eb[1], atol=1e-9)
    pe, _ = errors(out_late, tr, late_by=3)
    assert math.sqrt(np.mean(pe ** 2)) < 2e-3
    assert b.stats()["esekf_late_applied"] > 500


def test_without_imu_it_is_unhealthy_and_says_so():
    _, poses, _ = stream(4, 1.0)
    est = EsekfEstimate()
    assert not est.healthy and est.reason == "no IMU telemetry"
    for t, p, q in poses:
        est.on_pose(t, p, q)
    assert est.initialized
    assert not est.healthy and est.reason == "no IMU telemetry"
    assert est.estimate(1.0) is None


def test_before_a_pose_it_is_unhealthy():
    imu, _, _ = stream(4, 0.5)
    est = EsekfEstimate()
    for s in imu:
        est.on_imu(*s)
    assert est.reason == "no mocap pose yet" and est.estimate(0.5) is None


def test_an_imu_gap_makes_it_unhealthy_until_the_samples_and_a_pose_are_back():
    imu, poses, tr = stream(5, 8.0)
    est = EsekfEstimate()
    gap = (4.0, 4.4)
    seen = []
    events = sorted([(s[0], 0, k) for k, s in enumerate(imu) if not gap[0] <= s[0] < gap[1]]
                    + [(p[0], 1, k) for k, p in enumerate(poses)])
    for t, kind, k in events:
        if kind == 0:
            est.on_imu(*imu[k])
        else:
            est.on_pose(*poses[k])
            seen.append((t, est.healthy, est.reason, est.estimate(t), k))
    during = [s for s in seen if gap[0] + 0.15 <= s[0] < gap[1]]
    assert during and all(not h for _, h, _, _, _ in during)
    assert all(r.startswith("IMU telemetry stale") and e is None for _, _, r, e, _ in during)
    after = [s for s in seen if s[0] >= gap[1] + 0.5]
    assert after and all(h for _, h, _, _, _ in after)
    pp, _ = tr
    err = [np.linalg.norm(np.asarray(e[0]) - pp[k]) for _, _, _, e, k in after]
    assert max(err) < 5e-3


def test_bad_samples_are_refused_counted_and_change_nothing():
    imu, poses, _ = stream(6, 2.0)
    est = EsekfEstimate()
    fly(est, imu, poses)
    t = imu[-1][0]
    before = est.estimate(t)
    bad = [(t + 0.01, (math.nan, 0.0, 0.0), (0.0, 0.0, 9.81)),
           (t + 0.01, (0.0, 0.0), (0.0, 0.0, 9.81)),
           (t + 0.01, (0.0, 0.0, 0.0), (0.0, math.inf, 9.81)),
           (t + 0.01, (50.0, 0.0, 0.0), (0.0, 0.0, 9.81)),          # beyond ±2000 °/s
           (t + 0.01, (0.0, 0.0, 0.0), (0.0, 0.0, 400.0)),          # beyond ±24 g
           (t, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81)),                  # not after the last sample
           (math.nan, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81)),
           ("soon", (0.0, 0.0, 0.0), (0.0, 0.0, 9.81))]
    assert not any(est.on_imu(*b) for b in bad)
    assert not est.on_pose(t, (0.0, math.nan, 1.0), (1.0, 0.0, 0.0, 0.0))
    assert not est.on_pose(t, (0.0, 0.0, 1.0), (2.0, 0.0, 0.0, 0.0))   # not a unit quaternion
    stats = est.stats()
    assert stats["imu_refused"] == len(bad) and stats["poses_refused"] == 2
    assert est.healthy and est.estimate(t) == before


def test_mocap_it_cannot_explain_for_a_tenth_of_a_second_restarts_it_there():
    imu, poses, _ = stream(7, 4.0)
    est = EsekfEstimate()
    shift = np.array([0.3, 0.0, 0.0])
    for t, kind, k in sorted([(s[0], 0, k) for k, s in enumerate(imu)]
                             + [(p[0], 1, k) for k, p in enumerate(poses)]):
        if kind == 0:
            est.on_imu(*imu[k])
        else:
            t, p, q = poses[k]
            est.on_pose(t, p + shift if t >= 3.0 else p, q)
    stats = est.stats()
    # (a pose or two outside the 99.9 % gates is normal: 2 in 1000 expected)
    assert stats["resets"] == 1 and RESET_AFTER_GATED <= stats["poses_gated"] <= RESET_AFTER_GATED + 3
    e = est.estimate(4.0)
    pp, _, _ = truth(np.array([4.0]))
    assert np.linalg.norm(np.asarray(e[0]) - (pp[0] + shift)) < 0.01


def test_reset_checks_its_input():
    with pytest.raises(ValueError, match=r"EsekfEstimate\.reset"):
        EsekfEstimate().reset(0.0, (0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="max_imu_age_s"):
        EsekfEstimate(max_imu_age_s=0.0)
