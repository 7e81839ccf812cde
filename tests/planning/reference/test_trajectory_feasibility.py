"""Feasibility of a trajectory against the planner's bounds and the drone's tilt
(planning/reference/trajectory_feasibility.py; issue 19 item 2): refused with the figure that can be flown,
never flown smaller."""

from __future__ import annotations

import math
import re

import pytest

from groundstation.config.station_config import TrajectoryConfig, flight_limits, parse_config
from groundstation.planning.reference.mission_timeline import trajectory_problem
from groundstation.planning.reference.reference_trajectories import (
    FigureEight,
    Helix,
    MinimumJerkSegment,
    Waypoints,
)
from groundstation.planning.reference.trajectory_feasibility import FlightLimits, check_trajectory, needs

CFG = parse_config({"drones": [{"name": "cf1", "uri": "sim://cf1"}]}, "<test>")
LIMITS = flight_limits(CFG)         # |u| <= 1 m/s, |Δu| <= 0.74 m/s a 0.1 s step, Λ = 1/s, 25° tilt


def test_the_limits_are_the_configurations():
    assert (LIMITS.max_command_mps, LIMITS.planner_sample_s, LIMITS.response_lambda, LIMITS.max_tilt_deg) \
        == (1.0, 0.1, (1.0, 1.0, 1.0), 25.0)
    assert LIMITS.delta_u_max_mps == pytest.approx(7.4 * 0.1)


def test_the_fast_helix_is_refused_with_what_it_needs_and_the_frequency_that_fits():
    fast = Helix((0.0, 0.0, 1.0), 0.5, 0.4, 0.0, 20.0)
    message = check_trajectory(fast, 20.0, LIMITS)
    assert message is not None
    assert "needs 1.26 m/s" in message and "1.00 m/s (planner.max_speed_mps)" in message
    found = re.search(r"at most ([0-9.]+) Hz \(frequency_hz", message)
    assert found, message
    best = float(found.group(1))
    # the figure given flies; a little more does not: it is the boundary, not a guess
    assert check_trajectory(Helix((0.0, 0.0, 1.0), 0.5, best, 0.0, 20.0), 20.0, LIMITS) is None
    assert check_trajectory(Helix((0.0, 0.0, 1.0), 0.5, best + 0.01, 0.0, 20.0), 20.0, LIMITS) is not None
    # the input (6.1) needs, u = V_d + Λ⁻¹ V̇_d, is what binds: 0.2 Hz, below the 0.32 Hz of the speed alone
    assert 0.15 < best < 0.25


@pytest.mark.parametrize("trajectory", [
    {"kind": "helix", "centre": (0.0, 0.0, 1.0), "radius_m": 0.2, "frequency_hz": 0.2, "climb_mps": 0.1,
     "duration_s": 30.0},                                                   # the thesis helix
    {"kind": "figure8", "centre": (0.0, 0.0, 1.0), "half_length_m": 0.5, "half_width_m": 0.3,
     "period_s": 8.0, "duration_s": 30.0},                                  # 1.0 x 0.6 m, 8 s
    {"kind": "hover"}, {"kind": "helix"}, {"kind": "figure8"},             # the defaults
    {"kind": "waypoints", "points": ((0.0, 0.0, 1.0), (1.0, 0.5, 1.2))},
], ids=["thesis-helix", "figure8-1.0x0.6-8s", "hover", "helix-default", "figure8-default",
        "waypoints-default"])
def test_the_issues_trajectories_and_the_defaults_are_accepted(trajectory):
    assert trajectory_problem(TrajectoryConfig(**trajectory), LIMITS) is None


def test_a_figure_eight_too_fast_for_its_size_gets_the_shortest_period():
    message = check_trajectory(FigureEight((0.0, 0.0, 1.0), 0.5, 0.3, 3.0, 30.0), 30.0, LIMITS)
    assert message is not None and "figure-eight (1 x 0.6 m, period 3 s)" in message
    best = float(re.search(r"period of at least ([0-9.]+) s \(period_s\)", message).group(1))
    assert 3.0 < best < 8.0
    assert check_trajectory(FigureEight((0.0, 0.0, 1.0), 0.5, 0.3, best, 30.0), 30.0, LIMITS) is None


def test_waypoints_too_fast_get_the_speed_that_fits():
    wp = Waypoints([(-2.0, 0.0, 1.0), (2.0, 0.0, 1.0)], max_speed_mps=1.2)      # reaches its speed
    message = check_trajectory(wp, wp.duration_s, LIMITS)
    assert message is not None and "needs 1.20 m/s along x" in message
    best = float(re.search(r"at most ([0-9.]+) m/s \(max_speed_mps\)", message).group(1))
    # the speed bound alone: a segment's start and end, where the planner input saturates a moment,
    # are not a reason to refuse waypoints (the module docstring)
    assert 0.95 <= best <= 1.0
    slower = Waypoints([(-2.0, 0.0, 1.0), (2.0, 0.0, 1.0)], max_speed_mps=best)
    assert check_trajectory(slower, slower.duration_s, LIMITS) is None


def test_each_bound_is_checked_and_named():
    helix = Helix((0.0, 0.0, 1.0), 0.25, 0.9, 0.0, 10.0)          # 1.41 m/s, 8 m/s²: 39° of tilt
    loose = FlightLimits(10.0, 10.0, 0.1, (1.0, 1.0, 1.0), 25.0)
    assert "needs a tilt of 39" in check_trajectory(helix, 10.0, loose)
    assert check_trajectory(helix, 10.0, FlightLimits(10.0, 10.0, 0.1, (1.0, 1.0, 1.0), 60.0)) is None
    # u = V + Λ⁻¹ V̇: a slow response (Λ = 0.2/s) needs a much larger input
    slow = FlightLimits(3.0, 10.0, 0.1, (0.2, 0.2, 0.2), 60.0)
    assert "needs a planner input of" in check_trajectory(helix, 10.0, slow)
    # |Δu| per planner step
    steppy = FlightLimits(20.0, 0.1, 0.1, (1.0, 1.0, 1.0), 60.0)
    assert "in one planner step of 0.1 s" in check_trajectory(helix, 10.0, steppy)
    # the model's input is the discretised one: a constant velocity needs exactly that velocity
    cruise = needs(Helix((0.0, 0.0, 1.0), 1e-6, 0.1, 0.3, 10.0), 10.0, LIMITS)
    assert cruise.command_mps == pytest.approx(0.3, abs=1e-6) and cruise.delta_u_mps < 1e-6


def test_a_helix_that_climbs_too_fast_says_no_frequency_helps():
    message = check_trajectory(Helix((0.0, 0.0, 1.0), 0.2, 0.1, 1.5, 5.0), 5.0, LIMITS)
    assert "needs 1.50 m/s along z" in message and "climb slower" in message


def test_any_callable_reference_is_checked_and_a_refusal_costs_milliseconds():
    seg = MinimumJerkSegment((0.0, 0.0, 1.0), (1.0, 0.0, 1.0), max_speed_mps=1.5, max_accel_mps2=3.0)
    message = check_trajectory(lambda t: seg(t), seg.duration_s, LIMITS)
    assert message is not None and message.startswith("trajectory needs")
    import time
    started = time.process_time()
    check_trajectory(Helix((0.0, 0.0, 1.0), 0.5, 0.4, 0.0, 3600.0), 3600.0, LIMITS)
    assert time.process_time() - started < 0.5                   # generous: about 10 ms


@pytest.mark.parametrize("bad", [
    {"max_command_mps": 0.0}, {"delta_u_max_mps": math.nan}, {"planner_sample_s": -0.1},
    {"response_lambda": (1.0, 1.0)}, {"response_lambda": (1.0, 0.0, 1.0)}, {"max_tilt_deg": math.inf},
])
def test_bad_limits_are_refused_with_their_name(bad):
    values = {"max_command_mps": 1.0, "delta_u_max_mps": 0.74, "planner_sample_s": 0.1,
              "response_lambda": (1.0, 1.0, 1.0), "max_tilt_deg": 25.0, **bad}
    with pytest.raises(ValueError, match=next(iter(bad))):
        FlightLimits(**values)


def test_facing_along_a_tight_figure_eight_needs_a_yaw_rate_the_command_does_not_have():
    """Near its lobes' tips the heading of a 0.8 x 0.5 m figure-eight in 6 s turns at 140°/s; the
    yaw-rate command is clamped at 90°/s. At a constant yaw the same figure is fine."""
    tight = FigureEight((0.0, 0.0, 1.0), 0.4, 0.25, 6.0, 30.0, yaw_mode="along_path")
    message = check_trajectory(tight, 30.0, LIMITS)
    assert message is not None and "needs a yaw rate of 140°/s" in message and "90°/s" in message
    best = float(re.search(r"period of at least ([0-9.]+) s", message).group(1))
    assert best == pytest.approx(6.0 * 140.13 / 90.0, abs=0.02)     # ψ̇ scales with ω
    assert check_trajectory(FigureEight((0.0, 0.0, 1.0), 0.4, 0.25, 6.0, 30.0), 30.0, LIMITS) is None
    # the issue's 1.0 x 0.6 m in 8 s needs 103°/s facing along; the default figure (66°/s) is fine
    issue = TrajectoryConfig(kind="figure8", half_length_m=0.5, half_width_m=0.3, period_s=8.0,
                             yaw_mode="along_path")
    assert "needs a yaw rate of 103°/s" in trajectory_problem(issue, LIMITS)
    assert trajectory_problem(TrajectoryConfig(kind="figure8", yaw_mode="along_path"), LIMITS) is None


def test_ordinary_waypoints_are_not_refused_for_the_input_their_corners_need():
    """Waypoints at 0.5 m/s (1 m/s² segments) need a planner input of ~1.4 m/s for a moment at each
    start and stop: flown saturated on the same path, not smaller, so they are accepted; a helix
    whose input is beyond the bound all along is refused on it."""
    wp = Waypoints([(0.0, 0.0, 0.5), (0.0, 0.0, 1.5), (1.0, 0.0, 1.5)], max_speed_mps=0.5)
    assert check_trajectory(wp, wp.duration_s, LIMITS) is None
    helix = Helix((0.0, 0.0, 1.0), 0.3, 0.45, 0.0, 10.0)     # 0.85 m/s, u = V + V̇/λ ≈ 2.5 m/s
    message = check_trajectory(helix, 10.0, LIMITS)
    assert message is not None and "planner input" in message
