"""The position KF's process model (5.2)/(5.3) entry by entry, and its snapshot.

The RMSE tests of test_position_kf.py fly symmetric commands and look at the estimate as a whole;
here each input is moved on its own, with different sizes on the two tilt axes, so that a pitch
term written into the y rows (or a roll term into x, or a position row into a velocity row) shows.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.control.estimation.position_kf import PositionKf, PositionKfNoise
from groundstation.control.vehicle.params import GRAVITY

MASS = 0.027
TS = 0.01


def expected_model(kf: PositionKf, ts: float, yaw: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A, B, Q of (5.2)/(5.3) written from the physics rather than from the code's loops: the tilt
    acceleration ``R_z(ψ) [s_θ g θ, s_φ g φ]`` over a step, a constant acceleration (Ts²/2, Ts) on
    position and velocity, the drift and yaw moved by their rate biases, thrust ``T/m - g`` in z."""
    n = kf.noise
    g = kf.g
    rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    tilt = rot @ np.diag([kf.pitch_sign * g, kf.roll_sign * g])  # (vx, vy) per (θ, φ) per second
    hold = np.array([0.5 * ts * ts, ts])  # what a held acceleration does to (position, velocity)
    A = np.eye(12)
    B = np.zeros((12, 5))
    for axis in range(3):
        A[axis, 3 + axis] = ts
        A[6 + axis, 9 + axis] = ts
    for rows, k in ((slice(0, 2), hold[0]), (slice(3, 5), hold[1])):
        B[rows, 1] = k * tilt[:, 0]  # pitch command θ_r
        B[rows, 0] = k * tilt[:, 1]  # roll command φ_r
        A[rows, 7] = k * tilt[:, 0]  # pitch drift θ_b acts like the command
        A[rows, 6] = k * tilt[:, 1]  # roll drift φ_b
    B[[2, 5], 2] = hold / kf.mass  # thrust [N]
    B[[2, 5], 3] = -hold  # gravity
    B[8, 4] = ts  # commanded yaw rate
    Q = np.zeros((12, 12))
    for axis in range(3):
        i, j = axis, 3 + axis
        Q[np.ix_([i, j], [i, j])] = n.accel_process_std**2 * np.outer(hold, hold)
        Q[9 + axis, 9 + axis] = n.gyro_bias_walk_std**2 * ts
    Q[8, 8] = (n.yaw_rate_process_std * ts) ** 2
    return A, B, Q


@pytest.mark.parametrize("signs", [(-1.0, 1.0), (1.0, -1.0)], ids=["right-handed", "flipped"])
@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.3])
def test_model_is_5_2_rotated_by_the_yaw_entry_by_entry(yaw, signs):
    roll_sign, pitch_sign = signs
    kf = PositionKf(MASS, roll_sign=roll_sign, pitch_sign=pitch_sign)
    A, B, Q = kf.model(0.02, yaw)
    eA, eB, eQ = expected_model(kf, 0.02, yaw)
    np.testing.assert_allclose(A, eA, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(B, eB, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(Q, eQ, rtol=1e-12, atol=1e-20)


def _predict_from_rest(kf: PositionKf, steps: int, roll: float, pitch: float, yaw: float = 0.0,
                       yaw_rate: float = 0.0) -> None:
    kf.initialize(0.0, (0.0, 0.0, 1.0), yaw_rad=yaw)
    for k in range(1, steps + 1):
        kf.predict(k * TS, roll, pitch, MASS * GRAVITY, yaw_rate)


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2])
def test_pitch_and_roll_commands_move_their_own_axes(yaw):
    # 0.1 rad of pitch and 0.03 rad of roll held for 0.1 s from rest (the filter's own prediction,
    # through its cached model): at yaw 0, +θ accelerates +x at g θ and +φ accelerates −y at g φ;
    # turned 90° left, forward is +y and left is −x.
    kf = PositionKf(MASS)
    _predict_from_rest(kf, 10, roll=0.03, pitch=0.1, yaw=yaw)
    s = kf.state()
    fwd, left = GRAVITY * 0.1, -GRAVITY * 0.03  # [m/s²] in the yaw frame
    c, si = math.cos(yaw), math.sin(yaw)
    ax, ay = c * fwd - si * left, si * fwd + c * left
    assert s.velocity == pytest.approx((ax * 0.1, ay * 0.1, 0.0), abs=1e-12)
    assert s.position == pytest.approx((0.5 * ax * 0.01, 0.5 * ay * 0.01, 1.0), abs=1e-12)
    assert s.yaw == pytest.approx(yaw, abs=1e-12)


def test_the_commanded_yaw_rate_turns_the_yaw_estimate_and_nothing_else():
    kf = PositionKf(MASS)
    _predict_from_rest(kf, 10, roll=0.0, pitch=0.0, yaw_rate=0.5)
    s = kf.state()
    assert s.yaw == pytest.approx(0.05, rel=1e-12)
    assert s.position == pytest.approx((0.0, 0.0, 1.0), abs=1e-15)
    assert s.velocity == pytest.approx((0.0, 0.0, 0.0), abs=1e-15)
    assert s.attitude_bias[:2] == (0.0, 0.0) and s.gyro_bias == (0.0, 0.0, 0.0)


def test_the_snapshot_covariance_is_a_read_only_copy():
    kf = PositionKf(MASS)
    _predict_from_rest(kf, 3, roll=0.0, pitch=0.0)
    snap = kf.state()
    before = snap.covariance.copy()
    with pytest.raises(ValueError, match="read-only"):
        snap.covariance[0, 0] = 1.0
    # even a caller that forces it writable only changes its own copy, never the filter
    snap.covariance.setflags(write=True)
    snap.covariance[:] = 1e6
    np.testing.assert_array_equal(kf.state().covariance, before)
    assert kf.update(3 * TS, (0.0, 0.0, 1.0), 0.0)
    assert kf.state().covariance[0, 0] < before[0, 0]  # the filter went on from its own covariance


def test_q_uses_each_noise_where_it_belongs():
    noise = PositionKfNoise(accel_process_std=0.2, gyro_bias_walk_std=3e-3, yaw_rate_process_std=0.7)
    kf = PositionKf(MASS, noise)
    _, _, Q = kf.model(TS)
    assert Q[3, 3] == pytest.approx((0.2 * TS) ** 2, rel=1e-12)  # velocity: the held acceleration
    assert Q[0, 0] == pytest.approx((0.2 * 0.5 * TS * TS) ** 2, rel=1e-12)
    assert Q[9, 9] == pytest.approx(3e-3**2 * TS, rel=1e-12)  # random walk: variance grows with Ts
    assert Q[8, 8] == pytest.approx((0.7 * TS) ** 2, rel=1e-12)
    assert Q[6, 6] == 0.0 and Q[7, 7] == 0.0  # the drift moves only through its rate bias


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"max_consecutive_rejects": 0}, "max_consecutive_rejects must be >= 1"),
    ({"max_consecutive_rejects": -3}, "max_consecutive_rejects must be >= 1"),
    ({"gate_chi2": 0.0}, "gate_chi2 must be finite and > 0"),
    ({"gate_chi2": math.inf}, "gate_chi2 must be finite and > 0"),
    ({"max_gap_s": 0.0}, "max_gap_s must be finite and > 0"),
    ({"max_gap_s": math.nan}, "max_gap_s must be finite and > 0"),
    ({"pitch_sign": 0.0}, r"roll_sign and pitch_sign must be \+1 or -1"),
])
def test_bad_filter_settings_are_refused_naming_them(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PositionKf(MASS, **kwargs)


def test_the_smallest_settings_are_accepted():
    kf = PositionKf(MASS, max_consecutive_rejects=1, gate_chi2=1e-6, max_gap_s=1e-3)
    assert (kf.max_consecutive_rejects, kf.gate_chi2, kf.max_gap_s) == (1, 1e-6, 1e-3)


def test_steps_of_different_lengths_use_each_its_own_model():
    # a held tilt over 10 ms, then 20 ms, then 10 ms again: the constant-acceleration model is exact
    # for any split, so the prediction is the closed form over 40 ms (a model cached for the wrong
    # step length would not be)
    kf = PositionKf(MASS)
    kf.initialize(0.0, (0.0, 0.0, 1.0))
    for t in (0.01, 0.03, 0.04):
        kf.predict(t, 0.0, 0.1, MASS * GRAVITY)
    a = GRAVITY * 0.1
    s = kf.state()
    assert s.velocity[0] == pytest.approx(a * 0.04, rel=1e-12)
    assert s.position[0] == pytest.approx(0.5 * a * 0.04**2, rel=1e-12)


@pytest.mark.parametrize("axis", [0, 1, 2, 3], ids=["x", "y", "z", "yaw"])
def test_the_gate_statistic_weighs_each_measured_axis_by_its_own_variance(axis):
    # an innovation on one axis only: NIS = ỹ² / S_ii, with S_ii from the predicted covariance
    kf = PositionKf(MASS)
    kf.initialize(0.0, (0.0, 0.0, 1.0))
    kf.predict(TS, 0.0, 0.0, MASS * GRAVITY)
    P = kf.state().covariance
    meas = [0.0, 0.0, 1.0, 0.0]
    meas[axis] += 0.003
    idx = (0, 1, 2, 8)[axis]
    s_ii = P[idx, idx] + (kf.noise.mocap_yaw_std_rad if axis == 3 else kf.noise.mocap_position_std_m) ** 2
    kf.update(TS, tuple(meas[:3]), meas[3])
    assert kf.last_nis == pytest.approx(0.003**2 / s_ii, rel=1e-12)
