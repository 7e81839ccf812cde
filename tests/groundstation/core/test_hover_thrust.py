"""The hover thrust learned in flight (groundstation/core/hover_thrust.py): the nominal weight before
anything is learned, the SMC's steady thrust read against the acceleration it gives, learned only in
trustworthy ticks, bounded, and every open-loop command a fraction of it through the map."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from groundstation.control.vehicle.params import CRAZYFLIE_2_0, GRAVITY
from groundstation.control.vehicle.thrust_map import PolynomialThrustMap
from groundstation.core.hover_thrust import HOVER_LEARN_MIN_HEIGHT_M, HOVER_THRUST_BOUNDS, HoverThrust
from groundstation.drivers.crazyradio.messages import MAX_THRUST_COMMAND

MASS = CRAZYFLIE_2_0.total_mass
WEIGHT = MASS * GRAVITY
DT = 0.01


def _map() -> PolynomialThrustMap:
    """The thesis's (5.1) map (any map will do: the commands are checked against the same one)."""
    return PolynomialThrustMap.from_params(CRAZYFLIE_2_0.thrust_map)


def _smc(thrust_z: float, saturated: bool = False):
    """What :meth:`HoverThrust.learn` reads of the SMC's output."""
    return SimpleNamespace(thrust_vector_n=(0.0, 0.0, thrust_z), saturated=saturated)


def _learn(h: HoverThrust, seconds: float, thrust_z: float, accel_z: float = 0.0, z: float = 1.0,
           saturated: bool = False, fresh_pose: bool = True) -> None:
    vz = 0.0
    for _ in range(round(seconds / DT)):
        h.learn(_smc(thrust_z, saturated), (0.0, 0.0, z), (0.0, 0.0, vz), fresh_pose)
        vz += accel_z * DT


def test_nothing_learned_is_the_nominal_weight():
    h = HoverThrust(MASS, DT, 0.0, _map())
    assert h.thrust_n == pytest.approx(WEIGHT) and h.learned_s == 0.0


def test_a_steady_thrust_at_rest_is_the_hover_thrust_and_one_that_accelerates_is_scaled():
    h = HoverThrust(MASS, DT, 0.0, _map())
    _learn(h, 5.0, 1.1 * WEIGHT)                        # a payload, or a map 10 % off: it hovers at 1.1
    assert h.thrust_n == pytest.approx(1.1 * WEIGHT, rel=1e-3) and h.learned_s == pytest.approx(5.0)
    h = HoverThrust(MASS, DT, 0.0, _map())
    _learn(h, 5.0, 1.1 * WEIGHT, accel_z=0.1 * GRAVITY)  # the same thrust climbs at 0.1 g
    assert h.thrust_n == pytest.approx(WEIGHT, rel=5e-3)  # (the discrete low-pass lags a ramp by 2 %)


@pytest.mark.parametrize("why", ["saturated", "low", "dead reckoning"])
def test_it_is_not_learned_from_untrustworthy_ticks(why):
    h = HoverThrust(MASS, DT, 0.0, _map())
    _learn(h, 2.0, 1.3 * WEIGHT, saturated=why == "saturated",
           z=0.5 * HOVER_LEARN_MIN_HEIGHT_M if why == "low" else 1.0,
           fresh_pose=why != "dead reckoning")
    assert h.thrust_n == pytest.approx(WEIGHT) and h.learned_s == 0.0


def test_a_learned_value_gone_wild_is_bounded():
    h = HoverThrust(MASS, DT, 0.0, _map())
    h.thrust_z_mean = 10.0 * WEIGHT
    assert h.thrust_n == pytest.approx(HOVER_THRUST_BOUNDS[1] * WEIGHT)
    h.thrust_z_mean = 0.01 * WEIGHT
    assert h.thrust_n == pytest.approx(HOVER_THRUST_BOUNDS[0] * WEIGHT)


def test_an_open_loop_command_is_a_fraction_of_it_through_the_map_within_the_command_range():
    tmap = _map()
    h = HoverThrust(MASS, DT, 0.0, tmap)
    assert h.command(0.97, 3.7) == int(tmap.command_for_thrust(0.97 * WEIGHT, 3.7))
    assert h.command(0.0, None) == 0
    h.thrust_z_mean = 2.0 * WEIGHT
    assert h.command(100.0, None) == MAX_THRUST_COMMAND
