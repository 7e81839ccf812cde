"""Mission timelines (planning/reference/mission_timeline.py) are continuous at every joint.

Take-off, hover, the transfer into the trajectory's start state, the trajectory, its stop and the
end hover; an API goto / set_trajectory from the current reference's full state. A step in the
reference's velocity or acceleration is a transient the whole closed loop has to absorb (measured:
the joints were the remaining tracking error), so each joint is sampled on both sides and
the whole timeline densely.
"""

from __future__ import annotations

import numpy as np
import pytest

from groundstation.config.station_config import DroneConfig, MissionConfig, TrajectoryConfig
from groundstation.control.position.position_smc import PositionReference
from groundstation.planning.reference.mission_timeline import build_timeline, commanded_timeline
from groundstation.planning.reference.reference_trajectories import Helix

THESIS_HELIX = {"kind": "helix", "centre": (-0.2, 0.0, 1.0), "radius_m": 0.2, "frequency_hz": 0.2,
                "climb_mps": 0.1, "duration_s": 10.0}
KINDS = {
    "hover": {"kind": "hover", "position": (0.3, 0.2, 1.2), "duration_s": 3.0},
    "helix": {"kind": "helix", "centre": (0.0, 0.0, 1.0), "radius_m": 0.3, "frequency_hz": 0.2,
              "duration_s": 7.0},
    "helix-climbing": THESIS_HELIX,        # starts where the take-off ends: no distance to move
    "figure8": {"kind": "figure8", "centre": (0.0, 0.0, 1.2), "half_length_m": 0.5, "half_width_m": 0.3,
                "period_s": 8.0, "duration_s": 9.0},
    "waypoints": {"kind": "waypoints", "points": ((0.0, 0.0, 1.0), (0.8, 0.0, 1.0), (0.8, 0.6, 1.4)),
                  "max_speed_mps": 0.5, "dwell_s": 0.3, "duration_s": 1.0},
}
H = 1e-7
"""Half the gap a joint is sampled across [s]: a continuous acceleration moves by jerk · 2H there."""


def _timeline(trajectory: dict):
    drone = DroneConfig("cf1", "sim://cf1", "cf1", trajectory=TrajectoryConfig(**trajectory))
    return build_timeline(drone, MissionConfig())


def _state(r: PositionReference) -> np.ndarray:
    return np.array([*r.position, *r.velocity, *r.acceleration], float)


def _joint_steps(timeline) -> list[tuple[float, float, float, float]]:
    """(time, |Δp|, |Δv|, |Δa|) across each joint, max over the axes."""
    steps = []
    for start, _piece in timeline.pieces[1:]:
        d = np.abs(_state(timeline(start + H)) - _state(timeline(start - H)))
        steps.append((start, d[:3].max(), d[3:6].max(), d[6:].max()))
    return steps


@pytest.mark.parametrize("kind", list(KINDS))
def test_every_joint_of_every_trajectory_kind_is_continuous_in_velocity_and_acceleration(kind):
    timeline = _timeline(KINDS[kind])
    assert len(timeline.pieces) >= 4                            # climb, hover, (transfer,) trajectory, hover
    for t, dp, dv, da in _joint_steps(timeline):
        assert dp < 1e-6 and dv < 1e-5 and da < 1e-4, (kind, t, dp, dv, da)
    # and nowhere a step inside a piece either: dense samples change by at most a bounded jerk
    ts = np.arange(0.0, timeline.end_s + 1.0, 2e-3)
    x = np.array([_state(timeline(float(t))) for t in ts])
    dv = np.abs(np.diff(x[:, 3:6], axis=0)).max()
    da = np.abs(np.diff(x[:, 6:], axis=0)).max()
    assert dv < 2.0 * 2e-3, (kind, dv)                         # |a| < 2 m/s²
    assert da < 5.0 * 2e-3, (kind, da)                         # |jerk| < 5 m/s³
    # the end is at rest where the mission says it ends
    end = timeline(timeline.end_s + 0.5)
    assert np.abs(_state(end)[3:]).max() == 0.0
    assert end.position == pytest.approx(timeline(timeline.end_s).position, abs=1e-9)


def test_a_trajectory_that_starts_moving_is_entered_at_its_own_speed_not_from_rest():
    """The thesis helix starts where the take-off ends, at 0.27 m/s: the old timeline started it
    from the hover with a 0.25 m/s step in y and a 0.32 m/s² step in x (and ended it with one)."""
    timeline = _timeline(THESIS_HELIX)
    helix = Helix((-0.2, 0.0, 1.0), 0.2, 0.2, 0.1)
    at_start = timeline(timeline.trajectory_start_s + 1e-9)
    assert _state(at_start) == pytest.approx(_state(helix(0.0)), abs=1e-6)
    just_before = timeline(timeline.trajectory_start_s - 1e-6)
    assert just_before.velocity == pytest.approx(helix(0.0).velocity, abs=1e-5)
    assert just_before.acceleration == pytest.approx(helix(0.0).acceleration, abs=1e-4)
    # the run-in takes its time from the transfer speed: a move, not a jump
    assert timeline.trajectory_start_s - timeline.takeoff_end_s > MissionConfig().hover_before_s + 0.5
    # and the helix's end is brought to rest with its acceleration within the join's 0.5 m/s²
    end_of_helix = timeline.trajectory_start_s + THESIS_HELIX["duration_s"]
    ts = np.linspace(end_of_helix, timeline.end_s, 200)
    acc = np.array([timeline(float(t)).acceleration for t in ts])
    assert np.linalg.norm(acc, axis=1).max() <= 0.5 * 1.002              # peaks are met on samples
    assert timeline.end_s > end_of_helix + 0.2


MOVING = PositionReference((0.5, -0.1, 1.2), (0.0, 0.25, 0.1), (-0.3, 0.0, 0.0), 1.2, 0.8)
"""A reference mid-helix: moving, accelerating and turning."""


@pytest.mark.parametrize("what", ["goto", "set_trajectory-helix", "set_trajectory-hover"])
def test_api_commands_start_from_the_current_references_full_state(what):
    if what == "goto":
        timeline = commanded_timeline(MOVING, None, (1.0, 0.0, 1.0), 0.4)
    elif what == "set_trajectory-helix":
        timeline = commanded_timeline(MOVING, TrajectoryConfig(**KINDS["helix"]), None, 0.4)
    else:
        timeline = commanded_timeline(MOVING, TrajectoryConfig(**KINDS["hover"]), None, 0.4)
    first = timeline(0.0)
    assert _state(first) == pytest.approx(_state(MOVING), abs=1e-9)
    assert first.yaw_rad == pytest.approx(MOVING.yaw_rad) and first.yaw_rate_rps == pytest.approx(0.8)
    for t, dp, dv, da in _joint_steps(timeline):
        assert dp < 1e-6 and dv < 1e-5 and da < 1e-4, (what, t, dp, dv, da)
    ts = np.arange(0.0, timeline.end_s + 0.5, 2e-3)
    rate = np.array([timeline(float(t)).yaw_rate_rps for t in ts])
    assert np.abs(np.diff(rate)).max() < 0.01                 # the turn under way is stopped smoothly
    end = timeline(timeline.end_s + 1.0)
    assert np.abs(_state(end)[3:]).max() == 0.0 and end.yaw_rate_rps == 0.0
    if what == "goto":
        assert end.position == pytest.approx((1.0, 0.0, 1.0), abs=1e-9)


def test_a_goto_from_rest_to_where_the_drone_is_stays_a_hover():
    here = PositionReference((0.2, 0.3, 1.0), yaw_rad=0.5)
    timeline = commanded_timeline(here, None, (0.2, 0.3, 1.0), 0.4)
    assert timeline.end_s == 0.0
    r = timeline(3.0)
    assert r.position == pytest.approx((0.2, 0.3, 1.0)) and r.yaw_rad == pytest.approx(0.5)
    # a bare point (the old call) is taken at rest
    assert commanded_timeline((0.2, 0.3, 1.0), None, (0.2, 0.3, 1.0), 0.4)(1.0).velocity == (0.0, 0.0, 0.0)
