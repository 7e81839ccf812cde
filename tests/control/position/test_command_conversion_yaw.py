"""The yaw-rate command follows the reference yaw with its rate as feedforward (issue 19 item 3):
``−deg(ψ̇_d + k·wrap(ψ_d − ψ))`` in cflib's sign, within the configured limit; a non-finite
feedforward is left out (never a NaN sent, never the level fallback for it); and the roll/pitch act
in the current yaw's frame at any heading."""

from __future__ import annotations

import math

import pytest

from groundstation.control.position.command_conversion import (
    attitude_command_to_world_thrust,
    thrust_vector_to_attitude_command,
)
from groundstation.control.vehicle.params import GRAVITY
from groundstation.control.vehicle.thrust_map import PolynomialThrustMap

POLY = PolynomialThrustMap()
HOVER = (0.0, 0.0, 0.027 * GRAVITY)


def test_the_yaw_rate_feedforward_adds_to_the_yaw_feedback():
    # turning CCW at 0.5 rad/s with the yaw 0.1 rad behind the reference: 0.5 + 1.0·0.1 rad/s
    cmd = thrust_vector_to_attitude_command(HOVER, 1.1, 1.0, POLY, yaw_rate_feedforward_rps=0.5)
    assert cmd.yaw_rate_dps == pytest.approx(-math.degrees(0.6))
    # on the reference yaw the feedforward alone
    cmd = thrust_vector_to_attitude_command(HOVER, -2.0, -2.0, POLY, yaw_rate_feedforward_rps=-0.3)
    assert cmd.yaw_rate_dps == pytest.approx(math.degrees(0.3))


def test_feedforward_and_feedback_together_stay_within_the_limit():
    cmd = thrust_vector_to_attitude_command(HOVER, 1.0, 0.0, POLY, yaw_rate_feedforward_rps=2.0,
                                            max_yaw_rate_dps=90.0)
    assert cmd.yaw_rate_dps == -90.0 and "yaw rate clamped" in cmd.reason


@pytest.mark.parametrize("bad", [math.nan, math.inf, None, "fast"])
def test_a_non_finite_feedforward_is_left_out_not_sent(bad):
    cmd = thrust_vector_to_attitude_command(HOVER, 0.2, 0.0, POLY, yaw_rate_feedforward_rps=bad)
    assert math.isfinite(cmd.yaw_rate_dps) and not cmd.safe_fallback
    assert cmd.yaw_rate_dps == pytest.approx(-math.degrees(0.2))
    assert "feedforward left out" in cmd.reason


@pytest.mark.parametrize("yaw_deg", [90.0, 180.0, -135.0])
def test_at_any_heading_the_command_gives_back_the_world_thrust_vector(yaw_deg):
    psi = math.radians(yaw_deg)
    t = (0.03, -0.02, 0.27)
    cmd = thrust_vector_to_attitude_command(t, psi, psi, POLY)
    back = attitude_command_to_world_thrust(cmd, psi, POLY)
    # the direction comes back exactly (the magnitude within the map's integer step)
    norm = math.sqrt(sum(x * x for x in t))
    bn = math.sqrt(sum(float(x) ** 2 for x in back))
    assert all(abs(float(b) / bn - x / norm) < 1e-4 for b, x in zip(back, t, strict=True))
