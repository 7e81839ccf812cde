"""Simulated drones placed at any heading (issue 19 item 3; common.md interface 8).

The world starts each drone level, at rest, at its ``initial_yaws_rad``; the simulated onboard
estimators can start at that heading (a drone switched on facing +x and turned by hand: its gyro
followed the turn), so the station's preflight yaw check sees onboard and mocap yaw agree.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.control.math import quaternion as quat
from groundstation.control.parameter_error import ParameterError
from groundstation.control.vehicle.params import CRAZYFLIE_2_0_SIMULATED
from groundstation.drivers.crazyradio.sim.onboard_estimator import (
    ComplementaryEstimator,
    KalmanEstimator,
    make_estimator,
)
from groundstation.drivers.crazyradio.sim.world import SimWorld

YAWS = [math.radians(d) for d in (-165.0, 0.0, 90.0, 180.0)]


def yaw_of(q) -> float:
    return float(quat.to_euler_zyx(np.asarray(q))[2])


def wrapped(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def test_world_starts_each_drone_level_at_its_initial_yaw_and_it_stays_there():
    world = SimWorld([CRAZYFLIE_2_0_SIMULATED] * len(YAWS), initial_yaws_rad=YAWS)
    assert world.initial_yaws_rad == tuple(YAWS)
    world.run_for(0.5)  # rotors off: resting on the floor
    positions, quaternions = world.poses()
    for i, yaw in enumerate(YAWS):
        roll, pitch, got = quat.to_euler_zyx(quaternions[i])
        assert wrapped(float(got) - yaw) == pytest.approx(0.0, abs=1e-9)
        assert abs(float(roll)) < 1e-9 and abs(float(pitch)) < 1e-9
        assert positions[i, 2] == pytest.approx(0.0, abs=1e-9)


def test_world_default_heading_is_zero():
    world = SimWorld([CRAZYFLIE_2_0_SIMULATED] * 2)
    assert world.initial_yaws_rad == (0.0, 0.0)
    np.testing.assert_allclose(world.poses()[1], [[1.0, 0.0, 0.0, 0.0]] * 2)


@pytest.mark.parametrize("bad", [[0.0], [0.0, float("nan")], [[0.0, 1.0]], "north", [0.0, None]])
def test_bad_initial_yaws_are_refused_naming_the_value(bad):
    with pytest.raises(ParameterError, match="initial_yaws_rad"):
        SimWorld([CRAZYFLIE_2_0_SIMULATED] * 2, initial_yaws_rad=bad)


@pytest.mark.parametrize("yaw", YAWS)
def test_onboard_estimators_start_at_the_given_heading_and_keep_it_at_rest(yaw):
    complementary = ComplementaryEstimator(initial_yaw_rad=yaw)
    kalman = make_estimator(2, initial_yaw_rad=yaw)
    assert isinstance(kalman, KalmanEstimator)
    for _ in range(500):  # 2 s level at rest, ideal IMU
        complementary.update_imu((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.004)
    for _ in range(1000):
        kalman.update_imu((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.002)
    for est in (complementary, kalman):
        s = est.state()
        assert wrapped(math.radians(s.yaw_deg) - yaw) == pytest.approx(0.0, abs=1e-6)
        assert abs(s.roll_deg) < 1e-6 and abs(s.pitch_deg) < 1e-6
        assert wrapped(yaw_of(s.quaternion) - yaw) == pytest.approx(0.0, abs=1e-6)
    fresh = make_estimator(1, initial_yaw_rad=yaw).state().yaw_deg
    assert wrapped(math.radians(fresh) - yaw) == pytest.approx(0.0, abs=1e-9)


def test_estimator_default_heading_is_still_zero_and_bad_yaw_is_refused():
    assert ComplementaryEstimator().state().yaw_deg == 0.0
    assert make_estimator(2).state().yaw_deg == 0.0
    with pytest.raises(ValueError, match="initial_yaw_rad"):
        ComplementaryEstimator(initial_yaw_rad=float("inf"))
    with pytest.raises(ValueError, match="initial_yaw_rad"):
        make_estimator(2, initial_yaw_rad=float("nan"))
