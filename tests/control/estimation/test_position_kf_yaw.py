"""The position KF (5.2)-(5.4) at any heading ([AnyYaw] in control/estimation/position_kf.py): the small-angle
model in the yaw-rotated frame, the yaw state started from mocap and moved by the commanded yaw rate.

The truth is a point mass whose body-frame tilt (command + a constant drift) accelerates it along
R_z(ψ)·[g θ, −g φ] (right-handed), with 0.5 mm / 0.005 rad mocap noise at 100 Hz; in the turn the
true yaw follows the integral of the commanded rate through the onboard yaw loop's lag (1/6 s).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.control.estimation.position_kf import PositionKf, wrap_angle
from groundstation.control.vehicle.params import GRAVITY

MASS = 0.027
DT = 0.01
SIGMA_P = 0.0005
SIGMA_YAW = 0.005
DRIFT = (0.02, -0.015)
YAW_LOOP_TAU_S = 1.0 / 6.0   # PID_YAW_KP 6 /s on the integrated rate setpoint


def _fly(yaw0: float, *, turn_rad: float = 0.0, turn_at_s: float = 3.0, duration: float = 8.0,
         seed: int = 2, rate_limit: float = math.radians(90.0)) -> dict:
    """Truth, measurements and the filter's estimates; the yaw-rate command is a P loop (gain 1/s,
    clamped to ``rate_limit``) towards yaw0 + turn_rad after ``turn_at_s``, as the pipeline sends."""
    rng = np.random.default_rng(seed)
    n = round(duration / DT)
    t = np.arange(n + 1) * DT
    roll = 0.05 * np.sin(2 * math.pi * 0.4 * t)
    pitch = 0.05 * np.cos(2 * math.pi * 0.3 * t)
    thrust = MASS * GRAVITY * (1.0 + 0.05 * np.sin(2 * math.pi * 0.5 * t))
    pos, vel = np.array([0.1, -0.2, 0.3]), np.zeros(3)
    psi, psi_d = yaw0, yaw0                   # true yaw, the onboard integrated yaw setpoint
    kf = PositionKf(MASS)
    kf.initialize(0.0, pos + SIGMA_P * rng.standard_normal(3),
                  yaw_rad=wrap_angle(yaw0 + SIGMA_YAW * rng.normal()))
    out = {"pos": [], "est": [], "drift": [], "yaw": [], "yaw_est": [], "used": [], "nis": []}
    rate = 0.0
    for k in range(n):
        target = yaw0 + (turn_rad if t[k] >= turn_at_s else 0.0)
        meas_yaw = wrap_angle(psi + SIGMA_YAW * rng.normal()) if k else wrap_angle(psi)
        rate = min(max(wrap_angle(target - meas_yaw), -rate_limit), rate_limit)
        c, s = math.cos(psi), math.sin(psi)
        a_f, a_l = GRAVITY * (pitch[k] + DRIFT[1]), -GRAVITY * (roll[k] + DRIFT[0])
        acc = np.array([c * a_f - s * a_l, s * a_f + c * a_l, thrust[k] / MASS - GRAVITY])
        acc += 0.05 * rng.standard_normal(3)
        pos = pos + DT * vel + 0.5 * DT**2 * acc
        vel = vel + DT * acc
        psi_d += DT * rate
        psi += DT * wrap_angle(psi_d - psi) / YAW_LOOP_TAU_S
        kf.predict(t[k + 1], roll[k], pitch[k], thrust[k], rate)
        used = kf.update(t[k + 1], tuple(pos + SIGMA_P * rng.standard_normal(3)),
                         wrap_angle(psi + SIGMA_YAW * rng.normal()))
        st = kf.state()
        out["pos"].append(pos.copy())
        out["est"].append(st.position)
        out["drift"].append(st.attitude_bias[:2])
        out["yaw"].append(wrap_angle(psi))
        out["yaw_est"].append(st.yaw)
        out["used"].append(used and st.healthy)
        out["nis"].append(kf.last_nis)
    return {k: np.array(v) for k, v in out.items()}


@pytest.mark.parametrize("yaw_deg", [90.0, 180.0, -135.0])
def test_at_any_heading_every_pose_is_used_and_the_body_frame_drift_converges(yaw_deg):
    r = _fly(math.radians(yaw_deg))
    # the old filter (yaw 0, ψ ≈ 0 model) refused every pose beyond ~31° from yaw 0
    assert r["used"].all(), f"{np.count_nonzero(~r['used'])} poses refused"
    skip = 100
    err = np.sqrt(np.mean(np.sum((r["est"][skip:] - r["pos"][skip:]) ** 2, axis=1)))
    assert err < 1.0e-3
    # the drift is the onboard estimator's, in the body frame: the same whatever the heading
    k3 = round(3.0 / DT)
    assert np.max(np.abs(r["drift"][k3:] - np.array(DRIFT))) < 3e-3
    yaw_err = np.abs([wrap_angle(a - b) for a, b in zip(r["yaw_est"], r["yaw"], strict=True)])
    assert np.max(yaw_err) < 0.02


def test_a_90_degree_turn_at_the_commanded_rate_is_followed_without_refusing_a_pose():
    r = _fly(math.radians(-170.0), turn_rad=math.radians(90.0))     # through ±180° on the way
    assert abs(wrap_angle(r["yaw"][-1] - math.radians(-80.0))) < 0.05   # it did turn
    assert r["used"].all(), f"{np.count_nonzero(~r['used'])} poses refused, NIS max {np.nanmax(r['nis']):.1f}"
    yaw_err = np.abs([wrap_angle(a - b) for a, b in zip(r["yaw_est"], r["yaw"], strict=True)])
    assert np.max(yaw_err) < 0.03
    err = np.sqrt(np.mean(np.sum((r["est"][100:] - r["pos"][100:]) ** 2, axis=1)))
    assert err < 1.0e-3
    assert np.max(np.abs(r["drift"][-100:] - np.array(DRIFT))) < 3e-3


def test_the_model_is_the_spec_one_at_yaw_0_and_rotated_at_90_degrees():
    kf = PositionKf(MASS)
    A0, B0, _ = kf.model(DT, 0.0)
    g = GRAVITY
    # yaw 0 (SPEC §4.3 (5.2) with ): vx ← +g θ, vy ← −g φ, no cross terms
    assert B0[3, 1] == pytest.approx(DT * g) and B0[4, 0] == pytest.approx(-DT * g)
    assert B0[3, 0] == pytest.approx(0.0) and B0[4, 1] == pytest.approx(0.0)
    assert A0[3, 7] == pytest.approx(DT * g) and A0[4, 6] == pytest.approx(-DT * g)
    # yaw 90°: the nose points along +y (so pitch drives +y) and the left side along −x (so a
    # positive roll, towards −y body, drives +x)
    A, B, _ = kf.model(DT, math.pi / 2)
    assert B[4, 1] == pytest.approx(DT * g) and B[3, 0] == pytest.approx(DT * g)
    assert B[3, 1] == pytest.approx(0.0, abs=1e-12) and B[4, 0] == pytest.approx(0.0, abs=1e-12)
    assert A[4, 7] == pytest.approx(DT * g) and A[3, 6] == pytest.approx(DT * g)
    # the commanded yaw rate moves the yaw state
    assert B[8, 4] == pytest.approx(DT)


def test_initialise_starts_the_yaw_from_the_given_one_and_refuses_a_non_finite_yaw():
    kf = PositionKf(MASS)
    kf.initialize(0.0, (0.0, 0.0, 0.0), yaw_rad=math.radians(200.0))
    assert kf.state().yaw == pytest.approx(math.radians(-160.0))
    with pytest.raises(ValueError, match="yaw"):
        kf.initialize(0.0, (0.0, 0.0, 0.0), yaw_rad=math.nan)
    kf.initialize(0.0, (0.0, 0.0, 0.0), yaw_rad=math.radians(135.0))
    kf.predict(0.01, 0.0, 0.0, MASS * GRAVITY, 0.0)
    assert kf.update(0.01, (0.0, 0.0, 0.0), math.radians(135.0))
    kf.predict(0.02, 0.0, 0.0, MASS * GRAVITY, math.nan)
    assert not kf.state().healthy and "non-finite" in kf.state().reason
