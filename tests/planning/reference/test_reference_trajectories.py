"""Reference trajectories (planning/reference/reference_trajectories.py): values, derivatives, limits,
errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.planning.reference.reference_trajectories import (
    FigureEight,
    Helix,
    Hover,
    MinimumJerkSegment,
    Waypoints,
    landing,
    takeoff,
)


def _sample(traj, t_end: float, dt: float = 1e-3):
    ts = np.arange(0.0, t_end, dt)
    refs = [traj(float(t)) for t in ts]
    p = np.array([r.position for r in refs])
    v = np.array([r.velocity for r in refs])
    a = np.array([r.acceleration for r in refs])
    return ts, p, v, a


TRAJECTORIES = [
    MinimumJerkSegment((0, 0, 0), (1.0, -2.0, 0.5), max_speed_mps=0.8, max_accel_mps2=1.5),
    Helix(),
    FigureEight(period_s=6.0),
    Waypoints([(0, 0, 1), (1, 0, 1), (1, 1, 1.5)], max_speed_mps=0.6, dwell_s=0.5),
    takeoff((0.3, -0.2, 0.0), height_m=1.0),
]


@pytest.mark.parametrize("traj", TRAJECTORIES, ids=lambda t: type(t).__name__)
def test_velocity_and_acceleration_are_the_derivatives_of_position(traj):
    t_end = min(getattr(traj, "duration_s", 8.0), 8.0)
    ts, p, v, a = _sample(traj, t_end)
    dt = ts[1] - ts[0]
    v_fd = np.gradient(p, dt, axis=0)
    a_fd = np.gradient(v, dt, axis=0)
    # interior points only: np.gradient is one-sided at the ends
    assert np.max(np.abs(v_fd[1:-1] - v[1:-1])) < 2e-3
    assert np.max(np.abs(a_fd[1:-1] - a[1:-1])) < 2e-2


def test_helix_is_the_thesis_helix():
    h = Helix()
    for t in (0.0, 1.3, 4.0, 7.7):
        r = h(t)
        w = 2 * math.pi * 0.2
        assert r.position == pytest.approx((0.2 * math.cos(w * t), 0.2 * math.sin(w * t), 0.1 * t), abs=1e-12)
    # one full turn every 5 s, radius 0.2 m
    assert h(5.0).position[:2] == pytest.approx(h(0.0).position[:2], abs=1e-12)
    assert math.hypot(*h(2.2).position[:2]) == pytest.approx(0.2, abs=1e-12)


def test_segment_respects_speed_and_acceleration_limits_and_ends_at_rest():
    seg = MinimumJerkSegment((0, 0, 0), (3.0, 3.0, 3.0), max_speed_mps=0.5, max_accel_mps2=0.4)
    _ts, _p, v, a = _sample(seg, seg.duration_s + 0.5)
    speed = np.linalg.norm(v, axis=1)
    accel = np.linalg.norm(a, axis=1)
    assert speed.max() <= 0.5 + 1e-9
    assert accel.max() <= 0.4 + 1e-9
    # the tighter of the two limits is reached, not merely respected
    assert max(speed.max() / 0.5, accel.max() / 0.4) > 0.99
    end = seg(seg.duration_s + 1.0)
    assert end.position == pytest.approx((3.0, 3.0, 3.0), abs=1e-12)
    assert end.velocity == (0.0, 0.0, 0.0)
    assert seg(-1.0).position == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)


def test_segment_duration_too_short_for_the_limits_is_rejected():
    with pytest.raises(ValueError, match="shorter than"):
        MinimumJerkSegment((0, 0, 0), (2, 0, 0), max_speed_mps=0.5, duration_s=1.0)


def test_waypoints_pass_through_every_point_and_dwell_there():
    wp = Waypoints([(0, 0, 1), (1, 0, 1), (1, 1, 1.5), (0, 0, 1)], max_speed_mps=0.6, dwell_s=0.5)
    for seg, start, point in zip(wp.segments, wp.starts, wp.points[1:], strict=True):
        arrive = start + seg.duration_s
        for t in (arrive, arrive + 0.25):
            r = wp(t)
            assert r.position == pytest.approx(point, abs=1e-9)
            assert np.linalg.norm(r.velocity) < 1e-9
    _ts, p, v, _ = _sample(wp, wp.duration_s)
    assert np.linalg.norm(v, axis=1).max() <= 0.6 + 1e-9
    # continuous: no jump between consecutive samples larger than the speed limit allows
    assert np.max(np.linalg.norm(np.diff(p, axis=0), axis=1)) <= 0.6 * 1e-3 + 1e-9
    assert wp(wp.duration_s + 10).position == pytest.approx((0, 0, 1), abs=1e-12)


def test_figure_eight_crosses_its_centre_and_stays_in_its_box():
    f = FigureEight(centre=(0.5, -0.5, 1.2), half_length_m=1.0, half_width_m=0.4, period_s=8.0)
    _ts, p, v, _ = _sample(f, 8.0, dt=1e-2)
    assert np.all(np.abs(p[:, 0] - 0.5) <= 1.0 + 1e-12)
    assert np.all(np.abs(p[:, 1] + 0.5) <= 0.2 + 1e-12)
    assert np.allclose(p[:, 2], 1.2)
    assert f(4.0).position == pytest.approx((0.5, -0.5, 1.2), abs=1e-9)  # half period: back at the centre
    assert np.linalg.norm(v, axis=1).max() <= f.peak_speed_mps + 1e-9


def test_takeoff_and_landing_are_vertical():
    up = takeoff((0.3, -0.2, 0.0), height_m=0.8)
    assert up(up.duration_s).position == pytest.approx((0.3, -0.2, 0.8), abs=1e-12)
    assert up(0.5 * up.duration_s).velocity[2] > 0
    down = landing((0.3, -0.2, 0.8))
    assert down(down.duration_s).position == pytest.approx((0.3, -0.2, 0.0), abs=1e-12)
    mid = down(0.5 * down.duration_s)
    assert mid.velocity[2] < 0 and mid.velocity[:2] == (0.0, 0.0)
    with pytest.raises(ValueError, match="above the floor"):
        landing((0, 0, -0.1))


@pytest.mark.parametrize("make, match", [
    (lambda: Hover((0, 0, math.nan)), "hover position"),
    (lambda: Hover((0, 0)), "three finite numbers"),
    (lambda: Helix(radius_m=-0.2), "helix radius"),
    (lambda: FigureEight(period_s=0.0), "figure-eight period"),
    (lambda: MinimumJerkSegment((0, 0, 0), (1, 0, 0), max_speed_mps=math.inf), "max speed"),
    (lambda: Waypoints([(0, 0, 1)]), "at least two"),
    (lambda: Waypoints([(0, 0, 1), (1, 0, 1)], dwell_s=-1.0), "dwell"),
    (lambda: takeoff((0, 0, 0), height_m=0.0), "takeoff height"),
])
def test_bad_parameters_are_rejected_with_a_message_naming_them(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_a_join_takes_both_end_states_exactly_and_keeps_within_its_limits():
    from groundstation.control.position.position_smc import PositionReference
    from groundstation.planning.reference.reference_trajectories import come_to_rest, join

    a = PositionReference((0.0, 0.0, 1.0), (0.1, 0.0, 0.0), (0.0, 0.2, 0.0), 3.0, 0.2)
    b = PositionReference((0.6, 0.4, 1.2), (0.0, 0.3, 0.1), (-0.3, 0.0, 0.0), -3.0, 1.0)
    j = join(a, b, max_speed_mps=0.4, max_accel_mps2=0.5)
    for t, want in ((1e-12, a), (j.duration_s - 1e-12, b)):
        got = j(t)
        for field in ("position", "velocity", "acceleration"):
            assert getattr(got, field) == pytest.approx(getattr(want, field), abs=1e-6)
        assert math.remainder(got.yaw_rad - want.yaw_rad, 2 * math.pi) == pytest.approx(0.0, abs=1e-6)
        assert got.yaw_rate_rps == pytest.approx(want.yaw_rate_rps, abs=1e-6)
    _ts, _p, v, acc = _sample(j, j.duration_s)
    assert np.linalg.norm(v, axis=1).max() <= 0.4 * 1.002
    assert np.linalg.norm(acc, axis=1).max() <= 0.5 * 1.002
    # 3.0 → −3.0 rad is 0.28 rad the short way (through ±π), not 6 rad back
    yaws = [j(float(t)).yaw_rad for t in np.linspace(0.0, j.duration_s, 200)]
    assert min(abs(y) for y in yaws) > 2.0                       # the long way passes through 0
    # from rest to rest it is the minimum-jerk segment, with the same duration
    rest = join(PositionReference((0, 0, 1)), PositionReference((1, 0, 1)), max_speed_mps=0.4,
                max_accel_mps2=1.0)
    segment = MinimumJerkSegment((0, 0, 1), (1, 0, 1), 0.4)
    assert rest.duration_s == pytest.approx(segment.duration_s, rel=1e-4)
    stop = come_to_rest(b)
    assert stop.end.velocity == (0.0, 0.0, 0.0) and stop.end.yaw_rate_rps == 0.0
    assert stop(stop.duration_s - 1e-9).velocity == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
