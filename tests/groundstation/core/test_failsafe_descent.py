"""The failsafe descent on its own (groundstation/core/failsafe_descent.py): the KF's drift is taken off
every blind command, within a few degrees; without the IMU the descent is the open-loop fraction of
the hover thrust; with an obstacle or a drone below, a tilted sidestep first, then level; with the IMU
the sink rate is a closed loop and the integrated height says when the drone is down."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from groundstation.control.vehicle.params import CRAZYFLIE_2_0, GRAVITY
from groundstation.control.vehicle.thrust_map import PolynomialThrustMap
from groundstation.core.estimation_stage import EstimateSnapshot
from groundstation.core.failsafe_descent import (
    DESCENT_ACCEL_MPS2,
    DESCENT_HOLD_FRACTION,
    MAX_TRIM_DEG,
    SIDESTEP_POSE_AGE_S,
    FailsafeDescent,
    attitude_trim,
)
from groundstation.core.hover_thrust import HoverThrust
from groundstation.core.pipeline_inputs import PoseSample
from groundstation.drivers.rate_limited_log import RateLimitedLog
from groundstation.planning.scene.agent_board import AgentBoard
from groundstation.planning.scene.obstacles import AgentState, Ellipsoid

MASS = CRAZYFLIE_2_0.total_mass
V_D, MAX_TILT = 0.3, 25.0
LEVEL = (1.0, 0.0, 0.0, 0.0)
HERE = ((0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
BOX_BELOW = Ellipsoid((0.0, 0.0, 0.4), (0.3, 0.3, 0.3))


def _map() -> PolynomialThrustMap:
    """The thesis's (5.1) map (any map will do: the commands are checked against the same one)."""
    return PolynomialThrustMap.from_params(CRAZYFLIE_2_0.thrust_map)


def _descent(board: AgentBoard | None = None) -> FailsafeDescent:
    hover = HoverThrust(MASS, 0.01, 0.0, _map())
    log = RateLimitedLog(logging.getLogger("test_failsafe_descent"), period_s=2.0, clock=lambda: 0.0)
    board = board if board is not None else AgentBoard()         # an empty board is falsy
    return FailsafeDescent("cf1", MASS, V_D, MAX_TILT, hover, board, 0.0, np.array([-2.0, -2.0, 0.0]),
                           np.array([2.0, 2.0, 2.5]), log)


def _snapshot(drift) -> EstimateSnapshot:
    return EstimateSnapshot(0.0, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), np.eye(6), True, "", drift)


def test_the_trim_is_the_kf_s_drift_clamped_and_only_from_a_converged_kf():
    assert attitude_trim(_snapshot((math.radians(1.0), math.radians(-9.0))), True) == \
        pytest.approx((1.0, -MAX_TRIM_DEG))
    assert attitude_trim(_snapshot((0.01, 0.01)), False) == (0.0, 0.0)
    assert attitude_trim(_snapshot(None), True) == (0.0, 0.0)            # the ESEKF: no drift
    assert attitude_trim(_snapshot((math.nan, 0.0)), True) == (0.0, 0.0)
    assert attitude_trim(None, True) == (0.0, 0.0)


def test_without_the_imu_the_descent_is_the_open_loop_fraction_with_the_trim_taken_off():
    d = _descent()
    assert d.begin(0.0, HERE, None, (1.0, -2.0), ()) is None             # nothing below: no sidestep
    assert not d.closed_loop(0.1)
    hover = d.hover_thrust
    sp, (roll, pitch, thrust) = d.setpoint(0.1, 0.0, None)
    accelerating = 1.0 - DESCENT_ACCEL_MPS2 / GRAVITY
    assert (sp.roll_deg, sp.pitch_deg, sp.yaw_rate_dps) == (-1.0, 2.0, 0.0)
    assert sp.thrust == hover.command(accelerating, None)
    assert (roll, pitch) == pytest.approx((math.radians(-1.0), math.radians(2.0)))
    assert thrust == pytest.approx(accelerating * MASS * GRAVITY)        # the estimator is told the force
    sp, _ = d.setpoint(V_D / DESCENT_ACCEL_MPS2 + 0.01, 0.0, None)        # at the descent speed
    assert sp.thrust == hover.command(DESCENT_HOLD_FRACTION, None)


def test_a_drone_climbing_when_mocap_is_lost_first_takes_its_climb_off():
    d = _descent()
    d.begin(0.0, ((0.0, 0.0, 1.0), (0.0, 0.0, 0.4)), None, (0.0, 0.0), ())
    t = V_D / DESCENT_ACCEL_MPS2 + 0.01                                   # at v_d from rest, not from +0.4
    accelerating = d.hover_thrust.command(1.0 - DESCENT_ACCEL_MPS2 / GRAVITY, None)
    assert d.setpoint(t, 0.0, None)[0].thrust == accelerating


def test_an_obstacle_below_gives_a_tilted_sidestep_first_then_a_level_descent():
    d = _descent()
    side = d.begin(0.0, HERE, None, (0.0, 0.0), (BOX_BELOW,))
    assert side is not None and side.distance_m > 0.3 and d.t0 == pytest.approx(side.duration_s)
    sp, _ = d.setpoint(0.1, 0.0, None)
    assert 1.0 < math.hypot(sp.roll_deg, sp.pitch_deg) <= MAX_TILT
    sp, _ = d.setpoint(d.t0 + 0.01, 0.0, None)
    assert (sp.roll_deg, sp.pitch_deg) == (0.0, 0.0)


def test_without_an_estimate_a_recent_pose_says_where_the_sidestep_starts():
    pose = PoseSample(0.0, (0.0, 0.0, 1.0), LEVEL)
    assert _descent().begin(0.5 * SIDESTEP_POSE_AGE_S, None, pose, (0.0, 0.0), (BOX_BELOW,)) is not None
    assert _descent().begin(2.0 * SIDESTEP_POSE_AGE_S, None, pose, (0.0, 0.0), (BOX_BELOW,)) is None


def test_another_drone_below_gives_a_sidestep_too():
    board = AgentBoard()
    board.offer(AgentState("cf2", np.array([0.0, 0.0, 0.0]), np.zeros(3), np.eye(6) * 1e-6, 0.0), 0.0)
    assert _descent(board).begin(0.0, HERE, None, (0.0, 0.0), ()) is not None


def test_a_blind_command_stays_within_the_tilt_limit():
    d = _descent()
    d.trim_deg = (-MAX_TRIM_DEG, MAX_TRIM_DEG)
    assert d.trimmed(MAX_TILT, -MAX_TILT) == (MAX_TILT, -MAX_TILT)


def test_with_the_imu_the_sink_rate_is_a_closed_loop_and_the_integrated_height_finds_the_floor():
    d = _descent()
    t = 0.0
    for _ in range(150):                                                  # 1.5 s at rest on mocap
        d.on_pose(PoseSample(t, (0.0, 0.0, 1.0), LEVEL))
        d.on_imu(t, (0.0, 0.0, 0.0), (0.0, 0.0, GRAVITY))
        t += 0.01
    d.begin(t, HERE, None, (0.0, 0.0), ())
    assert d.closed_loop(t) and d.floor_reason(t, 0.0) == ""
    factors = []
    while t < 6.0 and not d.floor_reason(t, 0.0):                         # mocap gone; it sinks at 0.3 g
        d.on_imu(t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.7 * GRAVITY))
        _, (_, _, thrust) = d.setpoint(t, 0.0, None)
        factors.append(thrust / (MASS * GRAVITY))
        t += 0.01
    assert "below the floor" in d.floor_reason(t, 0.0)
    assert t < 3.5                                                        # 1.1 m at 0.3 g: 0.87 s
    assert max(factors) > 1.0                                             # the loop pushed against it
