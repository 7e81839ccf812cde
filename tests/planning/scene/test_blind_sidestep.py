"""The blind sidestep: out from over an obstacle before the level descent, and only then."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.planning.scene.blind_sidestep import CLEARANCE_M, plan_sidestep
from groundstation.planning.scene.obstacles import CRAZYFLIE_HALF_SIZE_M, Ellipsoid

BOX = Ellipsoid((0.8, 0.0, 0.15), (0.3, 0.3, 0.3))
FENCE = ((-2.0, -2.0, 0.0), (2.0, 2.0, 2.5))
R = CRAZYFLIE_HALF_SIZE_M


def _inside(e: Ellipsoid, p, grow: float) -> bool:
    q = (np.asarray(p, float) - np.asarray(e.centre)) @ np.asarray(e.rotation)
    return float(np.sum((q / (np.asarray(e.half_axes) + grow)) ** 2)) <= 1.0


def _fly(step, dt: float = 0.001):
    """Integrate the commanded acceleration (no drag): the end point and the end velocity."""
    x = np.zeros(2)
    v = np.zeros(2)
    for k in range(round((step.duration_s + 0.2) / dt)):
        a = np.asarray(step.acceleration(k * dt))
        v += a * dt
        x += v * dt
    return x, v


def test_over_a_box_the_drone_steps_out_to_the_nearest_clear_column_and_stops_there():
    start = (0.8, 0.0, 0.8)
    step = plan_sidestep(start, (BOX,), 0.0, *FENCE, radius_m=R)
    assert step is not None
    assert math.hypot(*step.direction) == pytest.approx(1.0)
    # the nearest way out of a 0.3 m box from its middle: its half-width, the drone and the margin
    assert 0.3 + R + CLEARANCE_M <= step.distance_m <= 0.3 + R + CLEARANCE_M + 0.05 + 1e-9
    moved, v_end = _fly(step)
    assert np.linalg.norm(moved) == pytest.approx(step.distance_m, rel=0.02)
    assert np.linalg.norm(v_end) < 0.01
    end = np.asarray(start[:2]) + moved
    for z in np.linspace(0.0, start[2], 20):        # nothing under the new place, down to the floor
        assert not _inside(BOX, (end[0], end[1], z), R)


def test_beside_a_box_or_with_nothing_around_there_is_no_sidestep():
    assert plan_sidestep((0.0, 0.0, 0.8), (BOX,), 0.0, *FENCE, radius_m=R) is None
    assert plan_sidestep((0.8, 0.0, 0.8), (), 0.0, *FENCE, radius_m=R) is None


def test_the_step_stays_inside_the_geofence():
    # a box against the +x wall: the way out is not through the wall
    box = Ellipsoid((1.8, 0.0, 0.15), (0.3, 0.3, 0.3))
    step = plan_sidestep((1.8, 0.0, 0.8), (box,), 0.0, *FENCE, radius_m=R)
    assert step is not None
    end = np.asarray((1.8, 0.0)) + step.distance_m * np.asarray(step.direction)
    assert end[0] <= FENCE[1][0] - 0.15 + 1e-9
    assert not _inside(box, (end[0], end[1], 0.3), R)


def test_a_step_blocked_by_a_taller_neighbour_goes_round_it():
    # a tall column right beside the box on the -x side and two more on the +-y sides: out towards +x
    tall = [Ellipsoid((0.8 + dx, dy, 1.0), (0.25, 0.25, 1.0))
            for dx, dy in ((-0.55, 0.0), (0.0, 0.55), (0.0, -0.55))]
    step = plan_sidestep((0.8, 0.0, 0.8), (BOX, *tall), 0.0, *FENCE, radius_m=R)
    assert step is not None
    assert step.direction[0] > 0.9


def test_a_drone_boxed_in_gets_no_sidestep_rather_than_a_bad_one():
    cage = Ellipsoid((0.0, 0.0, 0.5), (3.0, 3.0, 0.4))      # a floor-to-fence slab under it
    assert plan_sidestep((0.0, 0.0, 1.0), (cage,), 0.0, *FENCE, radius_m=R) is None


def test_a_non_finite_position_gets_no_sidestep():
    assert plan_sidestep((math.nan, 0.0, 1.0), (BOX,), 0.0, *FENCE, radius_m=R) is None
