"""The station's thrust map calibrated on the simulated firmware
(groundstation/drivers/crazyradio/sim/thrust_calibration.py): the closed-form settled filter gives the
hover command a settling loop gives, and the command carries the vehicle."""

from __future__ import annotations

import pytest

from groundstation.control.vehicle.motor_model import static_thrust_grams
from groundstation.control.vehicle.params import CRAZYFLIE_2_0_SIMULATED as VEHICLE
from groundstation.drivers.crazyradio.sim.onboard_control import (
    PWM_MAX,
    ControlOutput,
    PowerDistribution,
    PowerDistributionConfig,
)
from groundstation.drivers.crazyradio.sim.thrust_calibration import hover_calibrated_map


def _settled_by_loop(command: int, compensated: bool, volts: float) -> int:
    """The PWM ratio after the firmware's battery filter has run from boot until it settles."""
    pd = PowerDistribution(PowerDistributionConfig(battery_compensated=compensated))
    for _ in range(2000):
        ratio = pd.update(ControlOutput(0, 0, 0, float(command)), volts)[0]
    return ratio


@pytest.mark.parametrize("compensated", [True, False])
@pytest.mark.parametrize("volts", [3.3, 3.8, 4.2])
def test_hover_command_is_the_one_a_settling_loop_finds(compensated, volts):
    fitted = hover_calibrated_map(VEHICLE, compensated, volts)
    command = round(fitted.command_for_thrust(VEHICLE.weight))
    weight_g = VEHICLE.weight * 1000.0 / VEHICLE.gravity
    below = static_thrust_grams(VEHICLE, _settled_by_loop(command - 1, compensated, volts) / PWM_MAX, volts)
    at = static_thrust_grams(VEHICLE, _settled_by_loop(command, compensated, volts) / PWM_MAX, volts)
    # the smallest command whose settled thrust carries the vehicle, by the firmware's own loop
    assert below < weight_g <= at


def test_a_weaker_battery_needs_a_larger_raw_command():
    """Raw PWM (the thesis's firmware): thrust falls with the battery, so the hover command rises."""
    low = hover_calibrated_map(VEHICLE, False, 3.4).command_for_thrust(VEHICLE.weight)
    high = hover_calibrated_map(VEHICLE, False, 4.1).command_for_thrust(VEHICLE.weight)
    assert low > high * 1.1
