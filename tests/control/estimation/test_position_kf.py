"""Tests of the position/drift Kalman filter (5.2)-(5.4), Algorithm 2 (SPEC §4.3, A-26, A-27).

The truth is the small-angle model (5.2) itself with the right-handed signs (ẍ = g(θ_r + θ_b),
ÿ = −g(φ_r + φ_b), z̈ = T/m − g), a constant attitude drift, a small white acceleration disturbance
and 0.5 mm / 0.005 rad mocap noise, sampled at 100 Hz.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.control.estimation.position_kf import PositionKf, PositionKfNoise, wrap_angle
from groundstation.control.vehicle.params import GRAVITY

MASS = 0.027
DT = 0.01
SIGMA_P = 0.0005
SIGMA_YAW = 0.005


def simulate(
    duration: float = 8.0,
    bias: tuple[float, float, float] = (0.02, -0.015, 0.03),
    seed: int = 1,
    accel_dist: float = 0.05,
    cmd_amp: float = 0.05,
) -> dict[str, np.ndarray]:
    """Truth and measurements of a point mass tilted by command + constant drift, right-handed."""
    rng = np.random.default_rng(seed)
    n = round(duration / DT)
    t = np.arange(n + 1) * DT
    roll = cmd_amp * np.sin(2 * math.pi * 0.4 * t)
    pitch = cmd_amp * np.cos(2 * math.pi * 0.3 * t)
    thrust = MASS * GRAVITY * (1.0 + 0.05 * np.sin(2 * math.pi * 0.5 * t))
    pos = np.zeros((n + 1, 3))
    vel = np.zeros((n + 1, 3))
    pos[0] = (0.1, -0.2, 0.3)
    phb, thb, psb = bias
    for k in range(n):
        acc = np.array(
            [
                GRAVITY * (pitch[k] + thb),
                -GRAVITY * (roll[k] + phb),
                thrust[k] / MASS - GRAVITY,
            ]
        )
        acc = acc + accel_dist * rng.standard_normal(3)
        pos[k + 1] = pos[k] + DT * vel[k] + 0.5 * DT**2 * acc
        vel[k + 1] = vel[k] + DT * acc
    meas = pos + SIGMA_P * rng.standard_normal(pos.shape)
    yaw = psb + SIGMA_YAW * rng.standard_normal(n + 1)
    return {"t": t, "roll": roll, "pitch": pitch, "thrust": thrust, "pos": pos, "vel": vel,
            "meas": meas, "yaw": yaw, "bias": np.array(bias)}


def run_filter(
    sim: dict[str, np.ndarray], kf: PositionKf | None = None, strict: bool = True
) -> dict[str, np.ndarray]:
    """Run the filter over ``sim``; with ``strict`` every measurement must pass the gate."""
    kf = kf or PositionKf(MASS)
    rejected = 0
    t = sim["t"]
    kf.initialize(t[0], sim["meas"][0])
    est_p, est_v, est_b = [], [], []
    for k in range(1, len(t)):
        kf.predict(t[k], sim["roll"][k - 1], sim["pitch"][k - 1], sim["thrust"][k - 1])
        used = kf.update(t[k], sim["meas"][k], sim["yaw"][k])
        rejected += not used
        s = kf.state()
        if strict:
            assert used and s.healthy, s.reason
        est_p.append(s.position)
        est_v.append(s.velocity)
        est_b.append(s.attitude_bias)
    return {"p": np.array(est_p), "v": np.array(est_v), "b": np.array(est_b), "kf": kf,
            "rejected": rejected}


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


@pytest.fixture(scope="module")
def sim() -> dict[str, np.ndarray]:
    return simulate()


@pytest.fixture(scope="module")
def nominal(sim: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return run_filter(sim)


def test_position_rmse_near_mocap_noise(sim, nominal) -> None:
    skip = 100  # after the first second
    err = rmse(nominal["p"][skip:], sim["pos"][1:][skip:])
    mocap_err = rmse(sim["meas"][1:][skip:], sim["pos"][1:][skip:])  # ≈ √3 · 0.5 mm
    assert err < 1.2 * mocap_err
    assert err < 1.0e-3


def test_velocity_much_better_than_finite_differences(sim, nominal) -> None:
    skip = 100
    fd = np.diff(sim["meas"], axis=0) / DT  # velocity over each interval
    fd_truth = np.diff(sim["pos"], axis=0) / DT
    fd_err = rmse(fd[skip:], fd_truth[skip:])  # ≈ √6 · 0.5 mm / 10 ms ≈ 0.12 m/s
    kf_err = rmse(nominal["v"][skip:], sim["vel"][1:][skip:])
    assert fd_err > 0.08
    assert kf_err < 0.25 * fd_err
    assert kf_err < 0.02


def test_constant_attitude_bias_converges(sim, nominal) -> None:
    b_true = sim["bias"]
    b_est = nominal["b"]
    # Within 3 s the roll/pitch drift is within 3 mrad (0.17°) and stays there.
    k3 = round(3.0 / DT)
    err = np.abs(b_est[k3:, :2] - b_true[:2])
    assert np.max(err) < 3e-3, np.max(err, axis=0)
    # The yaw is measured directly (and followed closely: [AnyYaw]'s yaw-rate noise); unbiased.
    assert abs(float(np.mean(b_est[-100:, 2])) - b_true[2]) < 2e-3
    # The estimate started at 0: it really had to move.
    assert np.all(np.abs(b_est[0, :2] - b_true[:2]) > 0.5 * np.abs(b_true[:2]))


def test_compensated_command_removes_drift(nominal, sim) -> None:
    kf = nominal["kf"]
    r, p = kf.compensated_attitude_command(0.1, -0.05)
    assert r + sim["bias"][0] == pytest.approx(0.1, abs=2e-3)
    assert p + sim["bias"][1] == pytest.approx(-0.05, abs=2e-3)


def test_sign_convention_flips_bias_estimate() -> None:
    """Hovering with level commands, the thesis's printed +g on y (roll_sign=+1) finds −φ_b [A-26]."""
    sim0 = simulate(duration=5.0, cmd_amp=0.0, seed=2)
    right = run_filter(sim0)
    wrong = run_filter(sim0, PositionKf(MASS, roll_sign=+1.0))
    b_true = sim0["bias"][0]
    assert right["b"][-1, 0] == pytest.approx(b_true, abs=2e-3)
    assert wrong["b"][-1, 0] == pytest.approx(-b_true, abs=2e-3)
    # The x-axis (pitch, same sign in both) is unaffected.
    assert wrong["b"][-1, 1] == pytest.approx(sim0["bias"][1], abs=2e-3)


def test_sign_convention_matters_under_roll_commands(sim, nominal) -> None:
    """With varying roll commands the wrong y-sign pushes the model the wrong way: it does worse."""
    wrong = run_filter(sim, PositionKf(MASS, roll_sign=+1.0), strict=False)
    skip = 100

    def y_rmse(est: np.ndarray, truth: np.ndarray) -> float:
        return float(np.sqrt(np.mean((est[skip:, 1] - truth[1 + skip:, 1]) ** 2)))

    v_ok, v_bad = y_rmse(nominal["v"], sim["vel"]), y_rmse(wrong["v"], sim["vel"])
    p_ok, p_bad = y_rmse(nominal["p"], sim["pos"]), y_rmse(wrong["p"], sim["pos"])
    assert nominal["rejected"] == 0
    assert v_bad > 3.0 * v_ok
    assert p_bad > 2.0 * p_ok
    # Its roll drift is far from the truth (it tries to explain −g φ_r with +g (φ_r + φ_b)).
    assert abs(wrong["b"][-1, 0] - sim["bias"][0]) > 0.02


def test_state_update_follows_measurements() -> None:
    """The state update missing from Algorithm 2 is there: the estimate moves to the mocap."""
    kf = PositionKf(MASS)
    kf.initialize(0.0, (0.0, 0.0, 0.0))
    target = np.array([0.004, -0.003, 0.002])  # within the gate of the first fix
    t = 0.0
    for _ in range(200):
        t += DT
        kf.predict(t, 0.0, 0.0, MASS * GRAVITY)
        assert kf.update(t, target, 0.01)
    s = kf.state()
    assert np.allclose(s.position, target, atol=2e-4)
    assert np.allclose(s.velocity, 0.0, atol=5e-3)
    assert s.attitude_bias[2] == pytest.approx(0.01, abs=1e-3)
    # The covariance shrank below its prior, but a predict alone does not move the position.
    assert s.covariance[0, 0] < SIGMA_P**2
    before = kf.state().position
    kf.predict(t + DT, 0.0, 0.0, MASS * GRAVITY)
    assert np.allclose(kf.state().position, before, atol=1e-5)


def test_thrust_scaling_a27() -> None:
    """z̈ = T/m − g with T in N [A-27]: a 10 % excess thrust accelerates at 0.981 m/s²."""
    kf = PositionKf(MASS)
    kf.initialize(0.0, (0.0, 0.0, 0.0))
    kf.predict(1.0e-1, 0.0, 0.0, 1.1 * MASS * GRAVITY)
    s = kf.state()
    assert s.velocity[2] == pytest.approx(0.1 * GRAVITY * 0.1, rel=1e-9)
    assert s.position[2] == pytest.approx(0.5 * 0.1 * GRAVITY * 0.01, rel=1e-9)
    # Right-handed tilt: +θ → +x, +φ → −y.
    kf.initialize(0.0, (0.0, 0.0, 0.0))
    kf.predict(0.1, 0.1, 0.1, MASS * GRAVITY)
    s = kf.state()
    assert s.velocity[0] == pytest.approx(0.1 * GRAVITY * 0.1)
    assert s.velocity[1] == pytest.approx(-0.1 * GRAVITY * 0.1)
    assert s.velocity[2] == pytest.approx(0.0, abs=1e-12)


def test_gate_rejects_outlier(sim) -> None:
    kf = PositionKf(MASS)
    t = sim["t"]
    kf.initialize(t[0], sim["meas"][0])
    k_out = 300
    for k in range(1, 400):
        kf.predict(t[k], sim["roll"][k - 1], sim["pitch"][k - 1], sim["thrust"][k - 1])
        z = sim["meas"][k] + (np.array([0.5, 0.0, 0.0]) if k == k_out else 0.0)
        used = kf.update(t[k], z, sim["yaw"][k])
        assert used == (k != k_out)
        if k == k_out:
            s = kf.state()
            assert s.healthy and "outlier" in s.reason
            assert kf.last_nis > 1e4
            assert abs(s.position[0] - sim["pos"][k, 0]) < 3e-3
    assert abs(kf.state().position[0] - sim["pos"][399, 0]) < 1.5e-3


def test_many_outliers_make_unhealthy() -> None:
    kf = PositionKf(MASS, max_consecutive_rejects=5)
    kf.initialize(0.0, (0.0, 0.0, 0.0))
    for k in range(1, 6):
        kf.predict(k * DT, 0.0, 0.0, MASS * GRAVITY)
        assert not kf.update(k * DT, (1.0, 0.0, 0.0), 0.0)
    s = kf.state()
    assert not s.healthy and "re-initialise" in s.reason


@pytest.mark.parametrize(
    "call",
    [
        lambda kf: kf.update(0.01, (math.nan, 0.0, 0.0), 0.0),
        lambda kf: kf.update(0.01, (0.0, 0.0, 0.0), math.inf),
        lambda kf: kf.update(math.nan, (0.0, 0.0, 0.0), 0.0),
        lambda kf: kf.predict(0.01, math.nan, 0.0, 0.26),
        lambda kf: kf.predict(0.01, 0.0, 0.0, math.inf),
        lambda kf: kf.predict(-0.01, 0.0, 0.0, 0.26),
    ],
)
def test_bad_input_refused_never_nan(call) -> None:
    kf = PositionKf(MASS)
    kf.initialize(0.0, (0.0, 0.0, 0.3))
    before = kf.state()
    result = call(kf)
    s = kf.state()
    assert result in (None, False)
    assert not s.healthy and s.reason
    assert s.position == before.position and s.velocity == before.velocity
    assert np.all(np.isfinite(s.covariance))
    # Transient: the next good call restores health.
    kf.predict(0.01, 0.0, 0.0, MASS * GRAVITY)
    assert kf.update(0.01, (0.0, 0.0, 0.3), 0.0)
    assert kf.state().healthy


def test_non_monotonic_update_refused() -> None:
    kf = PositionKf(MASS)
    kf.initialize(1.0, (0.0, 0.0, 0.0))
    kf.predict(1.02, 0.0, 0.0, MASS * GRAVITY)
    assert not kf.update(1.01, (0.0, 0.0, 0.0), 0.0)
    s = kf.state()
    assert not s.healthy and "before filter time" in s.reason
    assert s.time == 1.02


def test_gap_requires_reinitialisation() -> None:
    kf = PositionKf(MASS, max_gap_s=0.2)
    kf.initialize(0.0, (0.0, 0.0, 0.0))
    assert not kf.update(1.0, (0.0, 0.0, 0.0), 0.0)
    s = kf.state()
    assert not s.healthy and "gap" in s.reason
    # Stays refused, even for a call that would otherwise be fine.
    assert not kf.update(1.01, (0.0, 0.0, 0.0), 0.0)
    assert not kf.state().healthy
    kf.initialize(1.01, (0.0, 0.0, 0.0))
    kf.predict(1.02, 0.0, 0.0, MASS * GRAVITY)
    assert kf.update(1.02, (0.0, 0.0, 0.0), 0.0)
    assert kf.state().healthy


def test_uninitialised_refused() -> None:
    kf = PositionKf(MASS)
    assert not kf.update(0.0, (0.0, 0.0, 0.0), 0.0)
    s = kf.state()
    assert not s.healthy and "not initialised" in s.reason


def test_yaw_wrap() -> None:
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    kf = PositionKf(MASS)
    P0 = kf.default_covariance()
    P0[8, 8] = 10.0  # yaw drift unknown at start
    kf.initialize(0.0, (0.0, 0.0, 0.0), covariance=P0)
    for k in range(1, 100):
        kf.predict(k * DT, 0.0, 0.0, MASS * GRAVITY)
        assert kf.update(k * DT, (0.0, 0.0, 0.0), math.pi - 0.001 if k % 2 else -math.pi + 0.001)
    assert abs(abs(kf.state().attitude_bias[2]) - math.pi) < 0.01


def test_invalid_construction() -> None:
    with pytest.raises(ValueError):
        PositionKf(0.0)
    with pytest.raises(ValueError):
        PositionKf(MASS, roll_sign=0.5)
    with pytest.raises(ValueError):
        PositionKfNoise(accel_process_std=-1.0)
    kf = PositionKf(MASS)
    with pytest.raises(ValueError):
        kf.initialize(0.0, (0.0, math.nan, 0.0))
