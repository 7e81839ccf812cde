"""Yaw references of a mission (planning/reference/mission_timeline.py,
planning/reference/reference_trajectories.py): take-off and hover hold the initial heading,
the transfer turns the short way with a continuous yaw rate, a trajectory flies a constant
yaw or faces along its path with a consistent yaw-rate feedforward, the end hover holds the
last heading."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from groundstation.config.station_config import DroneConfig, MissionConfig, TrajectoryConfig
from groundstation.planning.reference.mission_timeline import build_timeline
from groundstation.planning.reference.reference_trajectories import FigureEight, Helix, Waypoints, wrap_angle

DEG = math.pi / 180.0


def _timeline(initial_yaw_rad: float, **trajectory):
    drone = DroneConfig("cf1", "sim://cf1", "cf1", trajectory=TrajectoryConfig(**trajectory))
    return build_timeline(drone, MissionConfig(), initial_yaw_rad=initial_yaw_rad)


def _yaws(timeline, t0: float, t1: float, dt: float = 2e-3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ts = np.arange(t0, t1, dt)
    refs = [timeline(float(t)) for t in ts]
    return ts, np.array([r.yaw_rad for r in refs]), np.array([r.yaw_rate_rps for r in refs])


def _assert_rate_is_the_derivative(ts, yaw, rate, tol=2e-3):
    """Yaw is continuous (no wrapped jump other than ±2π) and its rate is its derivative."""
    step = np.array([wrap_angle(b - a) for a, b in itertools.pairwise(yaw)])
    dt = np.diff(ts)
    assert np.abs(step).max() < 0.05                             # < 2.9° in 2 ms: no jump
    assert np.abs(step / dt - 0.5 * (rate[:-1] + rate[1:])).max() < tol
    assert np.abs(np.diff(rate)).max() < 0.01                    # the rate is continuous too


def test_take_off_and_hover_hold_the_initial_yaw_and_the_transfer_turns_the_short_way():
    timeline = _timeline(170.0 * DEG, kind="hover", position=(0.5, 0.0, 1.0), yaw_deg=-170.0,
                         duration_s=2.0)
    ts, yaw, rate = _yaws(timeline, 0.0, timeline.end_s + 1.0)
    before = ts < timeline.takeoff_end_s + MissionConfig().hover_before_s
    assert np.allclose(yaw[before], 170.0 * DEG) and np.all(rate[before] == 0.0)
    # 20° through ±180°, never the 340° the other way round
    assert all(abs(wrap_angle(y - math.pi)) <= 10.0 * DEG + 1e-9 for y in yaw)
    assert timeline(timeline.trajectory_start_s).yaw_rad == pytest.approx(-170.0 * DEG)
    assert timeline(timeline.end_s + 5.0).yaw_rad == pytest.approx(-170.0 * DEG)
    _assert_rate_is_the_derivative(ts, yaw, rate)


def test_no_yaw_deg_keeps_the_heading_the_drone_took_off_with():
    timeline = _timeline(-100.0 * DEG, kind="helix", centre=(0.0, 0.0, 1.0), radius_m=0.3,
                         frequency_hz=0.2, duration_s=6.0)
    _ts, yaw, rate = _yaws(timeline, 0.0, timeline.end_s + 1.0, dt=0.05)
    assert np.allclose(yaw, -100.0 * DEG) and np.all(rate == 0.0)


@pytest.mark.parametrize("trajectory", [
    {"kind": "helix", "centre": (0.0, 0.0, 1.0), "radius_m": 0.2, "frequency_hz": 0.2, "climb_mps": 0.1},
    {"kind": "figure8", "centre": (0.0, 0.0, 1.0), "half_length_m": 0.5, "half_width_m": 0.3,
     "period_s": 8.0},
], ids=["helix", "figure8"])
def test_along_path_faces_the_horizontal_velocity_with_a_consistent_yaw_rate(trajectory):
    timeline = _timeline(30.0 * DEG, yaw_mode="along_path", duration_s=8.0, **trajectory)
    ts, yaw, rate = _yaws(timeline, 0.0, timeline.end_s + 1.0)
    _assert_rate_is_the_derivative(ts, yaw, rate)
    inside = (ts > timeline.trajectory_start_s) & (ts < timeline.trajectory_start_s + 8.0)
    v = np.array([timeline(float(t)).velocity for t in ts[inside]])
    facing = np.arctan2(v[:, 1], v[:, 0])
    assert np.abs([wrap_angle(a - b) for a, b in zip(yaw[inside], facing, strict=True)]).max() < 1e-9
    # the end hover holds the last heading
    assert timeline(timeline.end_s + 3.0).yaw_rad == pytest.approx(timeline(timeline.end_s).yaw_rad)


def test_along_path_helix_turns_at_its_angular_rate_and_wraps():
    h = Helix((0.0, 0.0, 1.0), 0.2, 0.2, 0.1, yaw_mode="along_path")
    for t in (0.0, 1.1, 2.6, 4.9):
        r = h(t)
        assert r.yaw_rate_rps == pytest.approx(2.0 * math.pi * 0.2)
        assert r.yaw_rad == pytest.approx(wrap_angle(2.0 * math.pi * 0.2 * t + math.pi / 2), abs=1e-12)
        assert -math.pi < r.yaw_rad <= math.pi


def test_along_path_waypoints_face_each_segment_and_turn_between_them_smoothly():
    wp = Waypoints([(0, 0, 1), (1, 0, 1), (1, 0, 1.5), (1, 1, 1.5), (0, 1, 1.5)], max_speed_mps=0.5,
                   dwell_s=0.4, yaw_rad=2.0, yaw_mode="along_path")
    # east; the vertical climb keeps east; north; west (+90° each, the short way)
    assert wp.headings == pytest.approx((0.0, 0.0, math.pi / 2, math.pi))
    for seg, start, heading in zip(wp.segments, wp.starts, wp.headings, strict=True):
        assert wp(start + 0.5 * seg.duration_s).yaw_rad == pytest.approx(wrap_angle(heading), abs=1e-12)
    ts = np.arange(0.0, wp.duration_s + 1.0, 2e-3)
    refs = [wp(float(t)) for t in ts]
    _assert_rate_is_the_derivative(ts, np.array([r.yaw_rad for r in refs]),
                                   np.array([r.yaw_rate_rps for r in refs]))
    assert wp(wp.duration_s + 5.0).yaw_rad == pytest.approx(math.pi)


def test_a_figure_eight_along_its_path_never_loses_its_direction():
    f = FigureEight((0.0, 0.0, 1.0), 0.5, 0.3, 8.0, yaw_mode="along_path")
    speeds = [math.hypot(*f(float(t)).velocity[:2]) for t in np.linspace(0.0, 8.0, 801)]
    assert min(speeds) > 0.1                                     # the heading is always defined


@pytest.mark.parametrize("make, match", [
    (lambda: Helix(yaw_mode="sideways"), "yaw_mode"),
    (lambda: FigureEight(yaw_rad=math.nan), "yaw"),
    (lambda: Waypoints([(0, 0, 1), (1, 0, 1)], yaw_mode="facing"), "yaw_mode"),
])
def test_bad_yaw_parameters_are_rejected(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_a_non_finite_initial_yaw_is_refused():
    with pytest.raises(ValueError, match="initial yaw"):
        _timeline(math.nan, kind="hover")


def test_along_path_waypoints_wait_at_a_sharp_corner_until_the_turn_fits_the_yaw_rate():
    from groundstation.planning.reference.reference_trajectories import JOIN_YAW_RATE_RPS

    points = [(0, 0, 1), (0.2, 0, 1), (0, 0.001, 1)]                # short legs, a 180° corner
    along = Waypoints(points, max_speed_mps=0.5, yaw_mode="along_path")
    constant = Waypoints(points, max_speed_mps=0.5)
    assert along.starts[1] > constant.starts[1] + 1.0               # it waits at the corner
    ts = np.arange(0.0, along.duration_s, 2e-3)
    assert max(abs(along(float(t)).yaw_rate_rps) for t in ts) <= JOIN_YAW_RATE_RPS * 1.001
