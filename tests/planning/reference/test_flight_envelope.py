"""The flight envelope's checks (planning/reference/flight_envelope.py): one set for configuration and API.

Pure: references and obstacles in, problems out. The same references are refused through a
configuration file (tests/groundstation/config/test_config.py) and through the API
(tests/groundstation/api/test_api_envelope.py).
"""

from __future__ import annotations

import time

import pytest

from groundstation.config.station_config import DroneConfig, MissionConfig, TrajectoryConfig, parse_config
from groundstation.planning.reference.flight_envelope import (
    MIN_FLIGHT_HEIGHT_M,
    FlightEnvelope,
    obstacle_problems,
    reference_problems,
    sample_timeline,
)
from groundstation.planning.reference.mission_timeline import build_timeline, commanded_timeline
from groundstation.planning.scene.obstacles import Ellipsoid

CFG = parse_config({"drones": [{"name": "cf1", "uri": "sim://cf1"}]}, "<test>")
ENV = FlightEnvelope.of(CFG)      # geofence (-2, -2, 0)..(2, 2, 2.5), 1 m/s, 25°


def _from_hover(**trajectory) -> list[str]:
    """Problems of a trajectory flown from a hover at (0, 0, 1), as the API's set_trajectory builds it."""
    traj = TrajectoryConfig(**trajectory)
    timeline = commanded_timeline((0.0, 0.0, 1.0), traj, None, 0.4)
    return reference_problems(ENV, sample_timeline(timeline), 0.0, ())


@pytest.mark.parametrize(("trajectory", "needle"), [
    ({"kind": "helix", "centre": (0.0, 0.0, 1.0), "radius_m": 9.0}, "beyond the "),
    ({"kind": "waypoints", "points": ((0.0, 0.0, 1.0), (10.0, 10.0, 10.0))}, "beyond the "),
    ({"kind": "hover", "position": (0.0, 0.0, -1.0)}, "below the lowest flying height"),
    ({"kind": "helix", "centre": (0.0, 0.0, 1.0), "radius_m": 0.3, "climb_mps": 1.0, "duration_s": 3600.0},
     "beyond the ceiling"),                                     # the ceiling
    ({"kind": "figure8", "centre": (0.0, 0.0, 1.0), "half_length_m": 10.0}, "beyond the "),
    ({"kind": "helix", "centre": (0.0, 0.0, 1.0), "radius_m": 0.4, "frequency_hz": 0.5},
     "faster than the planner's velocity bound"),           # 1.26 m/s
    ({"kind": "helix", "centre": (0.0, 0.0, 1.0), "radius_m": 0.25, "frequency_hz": 0.62},
     "needs a tilt of"),                                    # 0.97 m/s, 3.8 m/s² sideways: 21° > 20°
], ids=["helix-9m", "waypoints-far", "hover-below-floor", "climb-an-hour", "figure8-10m", "too-fast",
        "too-steep"])
def test_references_that_leave_the_envelope_are_refused_with_what_and_where(trajectory, needle):
    problems = _from_hover(**trajectory)
    assert any(needle in p for p in problems), problems
    assert all("t=" in p for p in problems)                 # each names when the reference goes wrong


def test_references_inside_the_envelope_pass():
    for trajectory in ({"kind": "helix", "centre": (0.0, 0.0, 1.0), "radius_m": 0.3, "frequency_hz": 0.2},
                       {"kind": "figure8", "centre": (0.0, 0.0, 1.2), "half_length_m": 0.8,
                        "half_width_m": 0.5, "period_s": 8.0},
                       {"kind": "waypoints", "points": ((1.0, 1.0, 1.0), (-1.0, 1.0, 2.0)),
                        "max_speed_mps": 1.0},
                       {"kind": "hover", "position": (1.9 - 0.046, 0.0, MIN_FLIGHT_HEIGHT_M)}):
        assert _from_hover(**trajectory) == [], trajectory


def test_an_hour_of_helix_is_checked_from_a_few_hundred_samples_in_milliseconds():
    """The API checks inside the 100 Hz loop: the cost must not grow with the duration."""
    traj = TrajectoryConfig(kind="helix", centre=(0.0, 0.0, 1.0), radius_m=0.3, frequency_hz=0.2,
                            duration_s=3600.0)
    timeline = commanded_timeline((0.0, 0.0, 1.0), traj, None, 0.4)
    samples = sample_timeline(timeline)
    assert samples.t.size < 1000
    assert samples.t[-1] == pytest.approx(timeline.end_s)
    # the extremes are all there: the full radius and the full speed of the helix
    assert abs(samples.position[:, 0]).max() == pytest.approx(0.3, abs=1e-3)
    started = time.process_time()
    assert reference_problems(ENV, samples) == []
    assert time.process_time() - started < 0.5            # generous: it is about 5 ms


def test_the_floor_rule_applies_from_the_take_off_on_not_to_the_climb():
    drone = DroneConfig("cf1", "sim://", "cf1", trajectory=TrajectoryConfig(duration_s=2.0))
    timeline = build_timeline(drone, MissionConfig())
    samples = sample_timeline(timeline)
    assert samples.position[0, 2] == 0.0                  # the climb starts on the floor
    assert reference_problems(ENV, samples, timeline.takeoff_end_s) == []
    assert any("below the lowest flying height" in p for p in reference_problems(ENV, samples, 0.0))


def test_a_goal_inside_an_obstacle_is_refused_but_a_path_through_one_is_not():
    box = Ellipsoid((0.5, 0.0, 1.0), (0.2, 0.2, 0.3))
    into = commanded_timeline((0.0, 0.0, 1.0), None, (0.5, 0.0, 1.0), 0.4)
    assert any("inside obstacle 0" in p for p in reference_problems(ENV, sample_timeline(into), 0.0, (box,)))
    past = commanded_timeline((0.0, 0.0, 1.0), None, (1.2, 0.0, 1.0), 0.4)
    assert reference_problems(ENV, sample_timeline(past), 0.0, (box,)) == []


@pytest.mark.parametrize(("obstacle", "needle"), [
    (((0.0, 0.0, 1.0), (100.0, 100.0, 100.0)), "does not fit inside the geofence"),
    (((0.0, 0.0, 1.0), (3.0, 3.0, 3.0)), "does not fit inside the geofence"),
    (((0.0, 0.0, 1.0), (1e308, 1e308, 1e308)), "does not fit inside the geofence"),  # NaN extents
    (((1.9, 0.0, 1.0), (0.3, 0.3, 0.3)), "spans x"),                       # through the wall
    (((0.0, 0.0, 2.4), (0.2, 0.2, 0.3)), "spans z"),                       # through the ceiling
    (((5.0, 0.0, 1.0), (0.1, 0.1, 0.1)), "spans x 4.900..5.100"),
    (((0.0, 0.0, 1.1), (0.1, 0.1, 0.1)), "would contain or touch drone"),  # on the drone
])
def test_obstacles_that_do_not_fit_or_touch_a_drone_are_refused(obstacle, needle):
    e = Ellipsoid(*obstacle)
    problems = obstacle_problems(ENV, (e,), [("drone 'cf1' (now)", (0.0, 0.0, 1.0))], ("box",))
    assert any(needle in p for p in problems), problems
    assert any("obstacle 'box'" in p for p in problems)


def test_an_obstacle_may_stand_on_the_floor_and_several_must_not_overlap():
    low = Ellipsoid((1.0, 0.0, 0.15), (0.3, 0.3, 0.3))       # reaches 0.15 m below the floor: a box on it
    assert obstacle_problems(ENV, (low,), [("drone", (0.0, 0.0, 1.0))]) == []
    twin = Ellipsoid((1.2, 0.0, 0.15), (0.3, 0.3, 0.3))
    assert any("overlap" in p for p in obstacle_problems(ENV, (low, twin)))
    many = tuple(Ellipsoid((-1.5 + k * 0.6, 1.5, 1.0), (0.1, 0.1, 0.1)) for k in range(5))
    assert any("at most 4" in p for p in obstacle_problems(ENV, many))


def test_only_the_obstacles_asked_for_must_keep_clear():
    """An added obstacle is checked against the drones; the ones accepted before are not again (a drone
    flying round one may be inside its inflation on a soft tick)."""
    old = Ellipsoid((0.0, 0.0, 1.2), (0.1, 0.1, 0.1))
    new = Ellipsoid((1.0, 1.0, 1.0), (0.1, 0.1, 0.1))
    here = [("drone 'cf1' (now)", (0.0, 0.0, 1.0))]
    assert obstacle_problems(ENV, (old, new), here, clear_of=(1,)) == []
    assert obstacle_problems(ENV, (old, new), here) != []


def test_the_largest_waypoints_request_is_checked_from_five_samples_a_segment():
    """500 waypoints (the most a trajectory takes), the slowest speed and the longest dwell: the
    check costs a tick, not seconds; a 501st point is refused when the trajectory is read."""
    import math

    from groundstation.config.station_config import MAX_WAYPOINTS, ConfigError, parse_trajectory

    points = [[1.5 * math.cos(k), 1.5 * math.sin(k), 1.0] for k in range(MAX_WAYPOINTS)]
    traj = parse_trajectory({"kind": "waypoints", "points": points, "max_speed_mps": 0.05, "dwell_s": 60.0})
    samples = sample_timeline(commanded_timeline((0.0, 0.0, 1.0), traj, None, 0.4))
    assert samples.t.size <= 5 * MAX_WAYPOINTS + 20
    assert reference_problems(ENV, samples) == []
    with pytest.raises(ConfigError, match="at most 500 waypoints, got 501"):
        parse_trajectory({"kind": "waypoints", "points": [*points, [0.0, 0.0, 1.0]]})
