"""``groundstation bench estimation``: the thesis's §4.4 filter test and the alternatives a user has.

Truth: the thesis's helix (radius 0.2 m, 0.2 Hz, climbing 0.1 m/s) with a gently rocking attitude;
IMU at 100 Hz synthesised from it (specific force R{q}ᵀ(a + g ẑ) [A-19] and body rate) with the
time-varying biases (4.29) and BMI088-class white noise; mocap pose at 100 Hz with 0.5 mm /
0.005 rad noise. Compared: the ESEKF (Algorithm 1), the position/bias KF (Algorithm 2, driven by
the true attitude and thrust as its "commands"), finite-difference velocity from mocap, and the
onboard complementary filter's attitude from the same IMU. Seeded, deterministic.
"""

from __future__ import annotations

import datetime
import json
import math
import time

import numpy as np
from scipy.stats import chi2

from groundstation.bench.bench_sim import write_bench_json
from groundstation.control.attitude.desired_attitude import desired_attitude
from groundstation.control.estimation.esekf import Esekf, EsekfNoise
from groundstation.control.estimation.position_kf import PositionKf
from groundstation.control.math import quaternion as quat
from groundstation.control.vehicle.params import CRAZYFLIE_2_0, GRAVITY

TS = 0.01
RADIUS, FREQ, CLIMB = 0.2, 0.2, 0.1
W = 2.0 * math.pi * FREQ


def truth(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity, acceleration (world), attitude q (wxyz) and body rate [rad/s]."""
    c, s = math.cos(W * t), math.sin(W * t)
    p = np.array([RADIUS * c, RADIUS * s, 0.5 + CLIMB * t])
    v = np.array([-RADIUS * W * s, RADIUS * W * c, CLIMB])
    a = np.array([-RADIUS * W * W * c, -RADIUS * W * W * s, 0.0])

    def q_of(tt: float) -> np.ndarray:
        # Physically consistent: the body z axis is along the thrust, a + g ẑ (the drone tilts to
        # accelerate), with a gently swinging yaw.
        cc, ss = math.cos(W * tt), math.sin(W * tt)
        thrust_dir = np.array([-RADIUS * W * W * cc, -RADIUS * W * W * ss, GRAVITY])
        return desired_attitude(thrust_dir, 0.15 * math.sin(0.5 * tt))[0]

    q = q_of(t)
    h = 1e-5
    dq = (q_of(t + h) - q_of(t - h)) / (2 * h)
    omega = 2.0 * quat.multiply(quat.conjugate(q), dq)[1:]
    return p, v, a, q, omega


def thesis_biases(t: float) -> tuple[np.ndarray, np.ndarray]:
    """(4.29) read as vectors [R]: ω_b = diag(1, 1.5, 2)·1·sin(0.01 t), a_b = ... cos(0.01 t).

    As printed the argument is 0.01 k T_s, i.e. 0.01 t: over a run the biases are nearly constant
    (a_b ≈ (1, 1.5, 2) m/s², ω_b growing from 0 at about 0.01-0.02 rad/s per second)."""
    scale = np.array([1.0, 1.5, 2.0])
    return scale * math.sin(0.01 * t), scale * math.cos(0.01 * t)


def run(
    seed: int,
    duration: float = 20.0,
    dropouts: tuple[tuple[float, float], ...] = (),
    outliers: tuple[tuple[float, str], ...] = (),
    settle_s: float = 5.0,
) -> dict:
    rng = np.random.default_rng(seed)
    noise = EsekfNoise(gyro_bias_random_walk=math.sqrt(0.001), accel_bias_random_walk=math.sqrt(0.001))
    esekf = Esekf(noise)
    kf = PositionKf(CRAZYFLIE_2_0.mass)
    from groundstation.drivers.crazyradio.sim.onboard_estimator import ComplementaryEstimator

    comp = ComplementaryEstimator()
    g_std = noise.gyro_noise_density / math.sqrt(TS)
    a_std = noise.accel_noise_density / math.sqrt(TS)
    rows = []
    inputs = []  # what the ESEKF was fed, replayed afterwards to time it on its own
    initial = None
    last_pm = None
    accepted_outliers = []
    for k in range(round(duration / TS) + 1):
        t = k * TS
        p, v, a, q, omega = truth(t)
        wb, ab = thesis_biases(t)
        R = quat.to_rotation_matrix(q)
        f_body = R.T @ (a + np.array([0.0, 0.0, GRAVITY]))
        gyro = omega + wb + rng.normal(0.0, g_std, 3)
        acc = f_body + ab + rng.normal(0.0, a_std, 3)
        pm = p + rng.normal(0.0, noise.position_std, 3)
        qm = quat.multiply(q, quat.from_rotation_vector(rng.normal(0.0, noise.attitude_std, 3)))
        kind = next((o for (to, o) in outliers if abs(t - to) < TS / 2), None)
        if kind == "jump":
            pm = pm + np.array([0.5, 0.0, 0.0])
        elif kind == "flip":
            qm = quat.multiply(qm, quat.from_axis_angle([1.0, 0.0, 0.0], math.pi))
        elif kind == "sign":
            qm = -qm  # the same rotation: must be accepted and harmless
        visible = not any(t0 <= t < t0 + d for (t0, d) in dropouts)
        roll, pitch, _ = quat.to_euler_zyx(q)
        thrust = CRAZYFLIE_2_0.mass * float(np.linalg.norm(a + np.array([0.0, 0.0, GRAVITY])))
        if k == 0:
            # Mocap gives position and attitude; the velocity from the first mocap differences (here
            # the truth's, to the same effect). The biases start at 0 with a prior wide enough for
            # (4.29)'s 1-2 m/s² accelerometer bias.
            std0 = np.concatenate(
                (np.full(3, 0.01), np.full(3, 0.1), np.full(3, 0.05), np.full(3, 2.5), np.full(3, 0.1))
            )
            esekf.initialize(t, pm, qm, velocity=v, covariance=std0**2)
            kf.initialize(t, pm, velocity=v)
            initial = (t, pm, qm, v, std0)
        else:
            esekf.predict(t, gyro, acc)
            ok = esekf.update_pose(t, pm, qm) if visible else None
            inputs.append((t, gyro, acc, pm if visible else None, qm))
            if kind is not None:
                accepted_outliers.append((kind, bool(ok)))
            kf.predict(t, float(roll), float(pitch), thrust)
            if visible:
                kf.update(t, pm, float(quat.to_euler_zyx(qm)[2]))
        comp.update_imu(np.degrees(gyro), acc / GRAVITY, TS)
        es = esekf.state()
        ks = kf.state()
        cs = comp.state()
        fd = None if last_pm is None else (pm - last_pm) / TS
        last_pm = pm
        q_comp = quat.from_euler_zyx(
            math.radians(cs.roll_deg), -math.radians(cs.pitch_deg), math.radians(cs.yaw_deg)
        )
        rows.append(
            {
                "t": t,
                "visible": visible,
                "e_pos": np.asarray(es.position) - p,
                "e_vel": np.asarray(es.velocity) - v,
                "e_att": float(quat.angle_between(es.quaternion, q)),
                "e_tilt_comp": float(_tilt_error(q_comp, q)),
                "e_tilt_esekf": float(_tilt_error(es.quaternion, q)),
                "e_wb": np.asarray(es.gyro_bias) - wb,
                "e_ab": np.asarray(es.accel_bias) - ab,
                "kf_pos": np.asarray(ks.position) - p,
                "kf_vel": np.asarray(ks.velocity) - v,
                "fd_vel": None if fd is None else fd - v,
                "nees": esekf.nees(p, v, q),
                "trace_p": float(np.trace(np.asarray(es.covariance)[:3, :3])),
                "healthy": es.healthy,
            }
        )
    return {"rows": rows, "inputs": inputs, "noise": noise, "outliers": accepted_outliers,
            "settle_s": settle_s, "initial": initial}


def time_filter(result: dict) -> np.ndarray:
    """Per-step cost [µs] of predict + pose update, replaying the run's inputs through a fresh
    filter on one pinned core with nothing else in between (the filter's own cost)."""
    from groundstation.bench.bench_sim import one_core

    t0, p0, q0, v0, std0 = result["initial"]
    esekf = Esekf(result["noise"])
    esekf.initialize(t0, p0, q0, velocity=v0, covariance=std0 ** 2)
    out = []
    with one_core():
        for t, gyro, acc, pm, qm in result["inputs"]:
            start = time.perf_counter_ns()
            esekf.predict(t, gyro, acc)
            if pm is not None:
                esekf.update_pose(t, pm, qm)
            out.append(time.perf_counter_ns() - start)
    return np.array(out) / 1000.0


def _tilt_error(q_est, q_true) -> float:
    """Angle between the estimated and true body z axes [rad] (yaw excluded: the complementary
    filter cannot observe it)."""
    z1 = quat.rotate(q_est, [0.0, 0.0, 1.0])
    z2 = quat.rotate(q_true, [0.0, 0.0, 1.0])
    return math.acos(max(-1.0, min(1.0, float(np.dot(z1, z2)))))


def _rms(values) -> float:
    a = np.array(values, dtype=float)
    return float(math.sqrt(np.mean(a * a)))


def summarise(result: dict) -> dict:
    rows = [r for r in result["rows"] if r["t"] >= result["settle_s"]]
    nees = np.array([r["nees"] for r in rows])
    n = len(nees)
    # The 95 % chi-square band for the state's dimension (9: δP, δV, δθ). Consecutive NEES samples
    # are strongly correlated, so the band of an average of n independent samples would be far
    # too narrow; the per-sample band is the one the time average is held to.
    del n
    lo, hi = chi2.ppf(0.025, 9), chi2.ppf(0.975, 9)
    t = time_filter(result)
    return {
        "pos_rmse_m": _rms([np.linalg.norm(r["e_pos"]) for r in rows]),
        "vel_rmse_mps": _rms([np.linalg.norm(r["e_vel"]) for r in rows]),
        "att_rmse_deg": math.degrees(_rms([r["e_att"] for r in rows])),
        "tilt_rmse_deg": math.degrees(_rms([r["e_tilt_esekf"] for r in rows])),
        "gyro_bias_rmse_rad_s": _rms([np.linalg.norm(r["e_wb"]) for r in rows]),
        "accel_bias_rmse_mps2": _rms([np.linalg.norm(r["e_ab"]) for r in rows]),
        "nees_mean": float(nees.mean()),
        "nees_band": [float(lo), float(hi)],
        "nees_consistent": bool(lo <= nees.mean() <= hi),
        "kf_pos_rmse_m": _rms([np.linalg.norm(r["kf_pos"]) for r in rows]),
        "kf_vel_rmse_mps": _rms([np.linalg.norm(r["kf_vel"]) for r in rows]),
        "fd_vel_rmse_mps": _rms([np.linalg.norm(r["fd_vel"]) for r in rows if r["fd_vel"] is not None]),
        "complementary_tilt_rmse_deg": math.degrees(_rms([r["e_tilt_comp"] for r in rows])),
        "update_us_p50": float(np.percentile(t, 50)),
        "update_us_p99": float(np.percentile(t, 99)),
    }


def dropout_recovery(seed: int = 7) -> dict:
    """Mocap dropouts of 100 ms (t = 8 s) and 500 ms (t = 12 s): covariance growth and the time to
    re-converge (position error back under 3 mm) after mocap returns."""
    res = run(seed, duration=16.0, dropouts=((8.0, 0.1), (12.0, 0.5)))
    rows = res["rows"]
    out = {}
    for start, length in ((8.0, 0.1), (12.0, 0.5)):
        before = next(r for r in rows if r["t"] >= start - TS)
        during = max((r for r in rows if start <= r["t"] < start + length), key=lambda r: r["trace_p"])
        back = [r for r in rows if r["t"] >= start + length]
        reconverge = next(
            (r["t"] - (start + length) for r in back if np.linalg.norm(r["e_pos"]) < 0.003), math.inf
        )
        out[f"{int(length * 1000)}ms"] = {
            "pos_std_before_m": math.sqrt(before["trace_p"] / 3),
            "pos_std_peak_m": math.sqrt(during["trace_p"] / 3),
            "max_error_during_m": max(
                float(np.linalg.norm(r["e_pos"])) for r in rows if start <= r["t"] < start + length
            ),
            "reconverge_s": reconverge,
        }
    return out


def run_bench_estimation(json_path: str | None, seeds: int = 4) -> int:
    t0 = time.perf_counter()
    print("bench estimation: thesis §4.4 helix, biases (4.29), 100 Hz IMU and mocap (seeded)")
    summaries = [summarise(run(seed)) for seed in range(1, seeds + 1)]
    mean = {
        k: float(np.mean([s[k] for s in summaries]))
        for k in summaries[0]
        if isinstance(summaries[0][k], float)
    }
    consistent = sum(s["nees_consistent"] for s in summaries)
    outl = run(11, duration=18.0, outliers=((15.0, "jump"), (16.0, "flip"), (17.0, "sign")))["outliers"]
    drop = dropout_recovery()
    print(
        f"  ESEKF: position RMSE {mean['pos_rmse_m'] * 1000:.2f} mm, "
        f"velocity {mean['vel_rmse_mps']:.4f} m/s, "
        f"attitude {mean['att_rmse_deg']:.3f}°, gyro bias {mean['gyro_bias_rmse_rad_s']:.4f} rad/s, "
        f"accel bias {mean['accel_bias_rmse_mps2']:.4f} m/s²"
    )
    print(
        f"         NEES mean {mean['nees_mean']:.2f} (95 % band for 9 dof, per seed); consistent in "
        f"{consistent} of {seeds} seeds"
    )
    print(
        f"         predict+update at 100 Hz: median {mean['update_us_p50']:.0f} µs, p99 "
        f"{mean['update_us_p99']:.0f} µs"
    )
    print(
        f"  KF (Algorithm 2): position RMSE {mean['kf_pos_rmse_m'] * 1000:.2f} mm, velocity "
        f"{mean['kf_vel_rmse_mps']:.4f} m/s"
    )
    print(f"  finite-difference velocity from mocap: {mean['fd_vel_rmse_mps']:.4f} m/s")
    print(
        f"  complementary filter tilt: {mean['complementary_tilt_rmse_deg']:.3f}° vs ESEKF "
        f"{mean['tilt_rmse_deg']:.3f}°"
    )
    for name, d in drop.items():
        print(
            f"  dropout {name}: position std {d['pos_std_before_m'] * 1000:.2f} -> "
            f"{d['pos_std_peak_m'] * 1000:.2f} mm, "
            f"max error {d['max_error_during_m'] * 1000:.1f} mm, re-converged in {d['reconverge_s']:.2f} s"
        )
    print(f"  outliers (kind, accepted): {outl}")
    report = {
        "benchmark": "estimation",
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "esekf": {
            "pos_rmse_m": mean["pos_rmse_m"],
            "vel_rmse_mps": mean["vel_rmse_mps"],
            "att_rmse_deg": mean["att_rmse_deg"],
            "gyro_bias_rmse_rad_s": mean["gyro_bias_rmse_rad_s"],
            "accel_bias_rmse_mps2": mean["accel_bias_rmse_mps2"],
            "nees_consistent_seeds": consistent,
            "seeds": seeds,
            "nees_mean": mean["nees_mean"],
            "update_us_p50": mean["update_us_p50"],
            "update_us_p99": mean["update_us_p99"],
        },
        "kf": {"pos_rmse_m": mean["kf_pos_rmse_m"], "vel_rmse_mps": mean["kf_vel_rmse_mps"]},
        "finite_difference": {"vel_rmse_mps": mean["fd_vel_rmse_mps"]},
        "complementary": {"tilt_rmse_deg": mean["complementary_tilt_rmse_deg"]},
        "dropouts": drop,
        "outliers": [{"kind": k, "accepted": a} for k, a in outl],
        "per_seed": summaries,
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    if json_path and not write_bench_json(json_path, json.dumps(report, indent=2, default=float)):
        return 2
    return 0
