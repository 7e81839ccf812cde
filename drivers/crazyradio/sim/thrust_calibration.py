"""The station's thrust map calibrated on the simulated firmware, as a lab calibrates it from a hover.

A lab refits the map from a logged hover: the command at which the drone hovers carries its weight.
In simulation that command is found without flying: through the simulated firmware's power
distribution (its battery filter settled, the build's battery compensation on or off) and the
motors' static map (control/vehicle/motor_model.py) at the battery voltage, the command whose
settled thrust is the vehicle's weight, by bisection over the legacy command range.

Settled in closed form: the firmware's battery filter ``v += b·(vbat − v)`` has the fixed point
``v = vbat``, so a power distribution booted with its filter at the battery voltage is settled from
its first update. One update per bisection step (16 in all) replaces the 2000 updates per step a
settling loop would take: microseconds, not seconds, at start-up. The map through
that one point is the battery-compensated build's linear map, or the polynomial's shape scaled
through it for a raw-PWM build (control/vehicle/thrust_map.py).

Pure: no clock, no I/O. Commands are the RPYT thrust (uint16), thrusts [N], voltages [V].
"""

from __future__ import annotations

from groundstation.control.vehicle.motor_model import static_thrust_grams
from groundstation.control.vehicle.params import CrazyflieParams
from groundstation.control.vehicle.thrust_map import (
    ThrustMap,
    fit_linear_thrust_map,
    fit_polynomial_thrust_map,
)
from groundstation.drivers.crazyradio.sim.commander import MAX_THRUST, MIN_THRUST
from groundstation.drivers.crazyradio.sim.onboard_control import (
    PWM_MAX,
    ControlOutput,
    PowerDistribution,
    PowerDistributionConfig,
)


def hover_calibrated_map(vehicle: CrazyflieParams, battery_compensated: bool,
                         battery_voltage: float) -> ThrustMap:
    """The thrust map refitted from one simulated hover point, as one would from a logged hover:
    the command whose settled thrust carries the vehicle at ``battery_voltage`` (found through the
    simulated firmware's power distribution and the motors' static map)."""

    # the filter at its fixed point (module docstring): settled from the first update
    settled = PowerDistributionConfig(battery_compensated=battery_compensated, vbat_initial=battery_voltage)

    def grams(command: int) -> float:
        ratio = PowerDistribution(settled).update(ControlOutput(0, 0, 0, float(command)), battery_voltage)[0]
        return static_thrust_grams(vehicle, ratio / PWM_MAX, battery_voltage)

    target = vehicle.weight * 1000.0 / vehicle.gravity
    lo, hi = MIN_THRUST, MAX_THRUST          # the commands the commander passes on unchanged
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if grams(mid) < target else (lo, mid)
    if battery_compensated:
        return fit_linear_thrust_map([hi], [vehicle.weight])
    return fit_polynomial_thrust_map([hi], [vehicle.weight], mode="scale")
