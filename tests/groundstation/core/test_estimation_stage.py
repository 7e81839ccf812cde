"""The estimation stage on its own (groundstation/core/estimation_stage.py), fed poses and commands
tick by tick: it starts on the first pose and is ready after ESTIMATOR_READY_UPDATES, refuses bad and
swapped poses, restarts from mocap when the filter refuses a continuous track, and is told the force
a command really gives (the floor's reaction, the SMC's thrust in the map's newtons)."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from groundstation.control.vehicle.params import CRAZYFLIE_2_0, GRAVITY
from groundstation.core.estimation_stage import (
    ESTIMATOR_READY_UPDATES,
    KF_TRUST_MOCAP_AFTER,
    EstimationStage,
)
from groundstation.core.flight_state import FlightState
from groundstation.core.pipeline_inputs import PoseSample
from groundstation.core.pipeline_outputs import PipelineCounters
from groundstation.drivers.rate_limited_log import RateLimitedLog

LEVEL = (1.0, 0.0, 0.0, 0.0)
MASS = CRAZYFLIE_2_0.total_mass
WEIGHT = MASS * GRAVITY


class _Feed:
    """A stage and its clock, 100 Hz."""

    def __init__(self, estimator: str = "kf") -> None:
        self.counters = PipelineCounters()
        log = RateLimitedLog(logging.getLogger("test_estimation_stage"), period_s=2.0, clock=lambda: self.t)
        self.stage = EstimationStage("cf1", estimator, MASS, 0.0, 0.25, self.counters, log)
        self.t = 0.0

    def run(self, seconds: float, position=(0.0, 0.0, 1.0), *, thrust_n: float = WEIGHT, from_smc=False,
            hover_thrust_n: float = WEIGHT, poses: bool = True):
        est = None
        for _ in range(round(seconds * 100)):
            if poses:
                self.stage.on_pose(PoseSample(self.t, position, LEVEL))
            self.stage.hold_command(0.0, 0.0, thrust_n, 0.0, from_smc)
            est = self.stage.estimate(self.t, 0.0, hover_thrust_n, FlightState.MISSION)
            self.t += 0.01
        return est


def test_the_first_pose_starts_the_filter_and_it_is_ready_after_its_updates():
    f = _Feed()
    assert f.stage.estimate(0.0, 0.0, WEIGHT, FlightState.CONNECTED) is None   # no pose yet
    assert f.stage.health(0.0) == (False, True)          # not started: not ready, not unhealthy
    f.run((ESTIMATOR_READY_UPDATES - 1) / 100)
    assert f.stage.health(f.t) == (False, True)
    p, v = f.run(0.02)
    assert f.stage.health(f.t) == (True, True)
    assert np.allclose(p, (0.0, 0.0, 1.0), atol=1e-3) and np.allclose(v, 0.0, atol=0.01)


@pytest.mark.parametrize("position, quaternion", [
    ((math.nan, 0.0, 1.0), LEVEL),                         # not finite
    ((0.0, 0.0, 1.0), (0.9, 0.0, 0.0, 0.0)),               # not a unit quaternion
    ((60.0, 0.0, 1.0), LEVEL),                             # not in a lab
])
def test_a_bad_pose_is_refused_and_counted(position, quaternion):
    f = _Feed()
    assert not f.stage.on_pose(PoseSample(0.0, position, quaternion))
    assert f.stage.pose is None and f.counters.poses_rejected == 1


def test_an_older_pose_is_refused():
    f = _Feed()
    assert f.stage.on_pose(PoseSample(1.0, (0.0, 0.0, 1.0), LEVEL))
    assert not f.stage.on_pose(PoseSample(1.0, (0.0, 0.0, 1.1), LEVEL))
    assert f.stage.pose.position == (0.0, 0.0, 1.0) and f.counters.poses_rejected == 1


def test_a_marker_swap_never_reaches_the_estimate():
    f = _Feed()
    f.run(0.5)
    p, _ = f.run(0.2, position=(0.3, 0.0, 1.0))           # the body reported 0.3 m away
    assert f.counters.poses_jumped == 20
    assert f.stage.pose.position == (0.0, 0.0, 1.0)
    assert abs(p[0]) < 0.01


def test_a_continuous_track_the_filter_refuses_restarts_it_from_mocap_without_a_failsafe():
    f = _Feed()
    f.run(0.5)
    resets = f.counters.estimator_resets
    # a 4 cm step: continuous for the jump gate (< 5 cm), far outside the filter's 0.5 mm mocap noise
    p, _ = f.run((KF_TRUST_MOCAP_AFTER - 1) / 100, position=(0.04, 0.0, 1.0))
    assert f.counters.estimator_resets == resets and abs(p[0]) < 0.01      # refused so far
    p, _ = f.run(0.01, position=(0.04, 0.0, 1.0))
    assert f.counters.estimator_resets == resets + 1
    assert p[0] == pytest.approx(0.04, abs=1e-3)                           # where mocap is
    assert f.stage.health(f.t) == (True, True)             # not counted towards the failsafe


def test_on_the_floor_with_the_motors_stopped_the_filter_is_told_the_floor_holds_the_weight():
    f = _Feed()
    f.run(0.5, position=(0.0, 0.0, 0.0))
    p, v = f.run(1.0, position=(0.0, 0.0, 0.0), thrust_n=0.0)
    assert abs(p[2]) < 0.005 and abs(v[2]) < 0.05
    assert f.counters.estimator_resets == 0


def test_the_smc_s_thrust_is_told_as_the_force_it_gives_through_the_learned_hover_thrust():
    # the map's newtons carry 1.2 m g; the SMC's hover command is 1.2 m g of them: dead reckoning
    # (no poses) must stay at rest, where told the map's newtons it climbed at 0.2 g
    for hover, rising in ((1.2 * WEIGHT, False), (WEIGHT, True)):
        f = _Feed()
        f.run(0.5)
        _, v = f.run(0.3, thrust_n=1.2 * WEIGHT, from_smc=True, hover_thrust_n=hover, poses=False)
        assert (v[2] > 0.3) is rising, v


def test_an_esekf_stage_without_imu_telemetry_gives_no_estimate_and_needs_no_restart():
    f = _Feed("esekf")
    assert f.stage.kf is None and f.stage.kind == "esekf"
    assert f.run(0.5) is None
    assert f.counters.estimator_resets == 0
    assert not f.stage.health(f.t)[0]
