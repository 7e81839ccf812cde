"""The geofence guard on its own (groundstation/core/geofence_guard.py): the brake overrules a command
that could not stop inside the walls (the floor only in mission and hold) and counts its spell; the
pull back inside starts beyond the slack, ends only well inside, and after two pulls the planner is
not trusted again in the flight."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from groundstation.core.geofence_guard import (
    FENCE_BRAKE_RESET_S,
    FENCE_INSIDE_M,
    GEOFENCE_SLACK_M,
    GeofenceGuard,
)
from groundstation.core.pipeline_outputs import PipelineCounters
from groundstation.drivers.rate_limited_log import RateLimitedLog
from groundstation.planning.reference.reference_model import ReferenceModel

LO, HI = (-2.0, -2.0, 0.0), (2.0, 2.0, 2.5)
U_MAX = 1.0


def _guard() -> GeofenceGuard:
    log = RateLimitedLog(logging.getLogger("test_geofence_guard"), period_s=2.0, clock=lambda: 0.0)
    return GeofenceGuard("cf1", LO, HI, 0.1, (1.0, 1.0, 1.0), U_MAX, PipelineCounters(), log)


def _model(p, v, u) -> ReferenceModel:
    m = ReferenceModel((1.0, 1.0, 1.0), 0.01)
    m.reset(p, v)
    m.command = np.asarray(u, float)
    return m


def test_far_from_the_walls_the_command_stands():
    g = _guard()
    assert g.brake(0.0, _model((0.0, 0.0, 1.0), (0.5, 0.5, 0.0), (1.0, 1.0, 0.0)), True) is None
    assert g.brake_since is None and g.counters.fence_brakes == 0


def test_a_command_that_cannot_stop_inside_a_wall_brakes_that_axis_at_the_full_command():
    g = _guard()
    u = g.brake(1.0, _model((1.7, 0.0, 1.0), (1.0, 0.2, 0.0), (1.0, 0.2, 0.0)), True)
    assert u is not None and u.tolist() == [-U_MAX, 0.2, 0.0]            # x braked, y and z kept
    assert g.brake_since == 1.0 and g.counters.fence_brakes == 1
    # the spell lasts while brakes come within FENCE_BRAKE_RESET_S of each other
    calm = _model((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert g.brake(1.0 + 0.5 * FENCE_BRAKE_RESET_S, calm, True) is None and g.brake_since == 1.0
    assert g.brake(1.0 + 1.5 * FENCE_BRAKE_RESET_S, calm, True) is None and g.brake_since is None


def test_the_floor_is_a_wall_only_when_asked_in_mission_and_hold():
    sinking = _model((0.0, 0.0, 0.4), (0.0, 0.0, -1.0), (0.0, 0.0, -1.0))
    assert _guard().brake(0.0, sinking, with_floor=False) is None          # a landing goes down
    u = _guard().brake(0.0, sinking, with_floor=True)
    assert u is not None and u[2] == U_MAX
    # beside a wall too: that wall brakes, the landing still goes down
    u = _guard().brake(0.0, _model((1.7, 0.0, 0.4), (1.0, 0.0, -1.0), (1.0, 0.0, -1.0)), with_floor=False)
    assert u is not None and u.tolist() == [-U_MAX, 0.0, -1.0]


def test_outside_beyond_the_slack_pulls_back_until_well_inside_and_twice_is_for_the_flight():
    g = _guard()
    g.update_pull((2.0 + 0.5 * GEOFENCE_SLACK_M, 0.0, 1.0))              # within the slack
    assert not g.pulling
    g.update_pull((2.0 + 2.0 * GEOFENCE_SLACK_M, 0.0, 1.0))
    assert g.pulling and g.past_the_planner and g.pulls == 1
    g.update_pull((2.0 - 0.5 * FENCE_INSIDE_M, 0.0, 1.0))                # inside, not far enough
    assert g.pulling
    g.update_pull((2.0 - 2.0 * FENCE_INSIDE_M, 0.0, 1.0))
    assert not g.pulling and not g.past_the_planner
    g.update_pull((0.0, 0.0, 2.5 + 2.0 * GEOFENCE_SLACK_M))             # the ceiling, a second time
    g.update_pull((0.0, 0.0, 1.0))
    assert not g.pulling and g.past_the_planner                           # not trusted again ...
    g.start_flight()
    assert not g.past_the_planner                                         # ... until the next flight


def test_the_nearest_point_inside_keeps_off_the_walls_and_ceiling_and_not_below_the_floor():
    g = _guard()
    assert g.nearest_inside((3.0, -0.5, 3.0)).tolist() == pytest.approx([2.0 - FENCE_INSIDE_M, -0.5,
                                                                         2.5 - FENCE_INSIDE_M])
    assert g.nearest_inside((0.0, 0.0, -0.3)).tolist() == [0.0, 0.0, 0.0]


def test_how_far_outside_and_inside_with_the_slack():
    g = _guard()
    assert g.outside_by((0.0, 0.0, 1.0)) == 0.0
    assert g.outside_by((2.3, -2.1, 1.0)) == pytest.approx(0.3)
    assert g.inside((2.0 + 0.5 * GEOFENCE_SLACK_M, 0.0, 0.0)) and not g.inside((0.0, 0.0, -0.1))
