"""The declared firmware build in simulation: the simulated firmware built like it, and the
station's thrust map calibrated on it.

The lab's side of a build (which map the station flies on a real drone) is
groundstation/station/firmware_build.py. In simulation the station's map is calibrated from one
simulated hover of the simulated vehicle (:func:`simulated_thrust_map_for`, through
groundstation/drivers/crazyradio/sim/thrust_calibration.py), as a lab would refit it from a logged
hover, and the simulated firmware is built like the declared one (:func:`sim_firmware_config_for`):
a configuration that declares ``uncompensated`` flies a raw-PWM firmware.
"""

from __future__ import annotations

from typing import Any

from groundstation.config.station_config import DroneConfig
from groundstation.control.vehicle.params import CRAZYFLIE_2_0_SIMULATED
from groundstation.control.vehicle.thrust_map import ThrustMap, fit_polynomial_thrust_map
from groundstation.drivers.crazyradio.sim.firmware import SimFirmwareConfig
from groundstation.drivers.crazyradio.sim.onboard_estimator import ESTIMATOR_COMPLEMENTARY, ESTIMATOR_KALMAN
from groundstation.drivers.crazyradio.sim.thrust_calibration import hover_calibrated_map
from groundstation.station.firmware_build import battery_compensated

SIM_CALIBRATION_V = 3.8
"""Battery voltage [V] of the simulated calibration hover (a battery in the middle of its curve)."""

_SIM_MAP_CACHE: dict[tuple[bool, float], ThrustMap] = {}


def simulated_thrust_map_for(drone: DroneConfig | None = None, battery_v: float = SIM_CALIBRATION_V
                             ) -> ThrustMap:
    """The station's map in simulation: refitted from one simulated hover of the simulated vehicle at
    ``battery_v`` through the declared build's firmware (computed once per process and build).

    ``release``: the linear map through that hover point (battery ignored, as on the real build).
    ``uncompensated``: the polynomial's shape scaled through the hover point, the point referred to
    the nominal voltage (``·(V_nominal/V)²``), so that the map carries the station's battery correction
    as the lab's does (the simulated raw-PWM thrust scales as ``(V/3.7 V)²``, MODEL_NOTES N-2)."""
    compensated = True if drone is None else battery_compensated(drone)
    key = (compensated, float(battery_v))
    if key not in _SIM_MAP_CACHE:
        vehicle = CRAZYFLIE_2_0_SIMULATED
        fitted = hover_calibrated_map(vehicle, compensated, battery_v)
        if not compensated:
            # the same hover command, now fitted with its voltage: the map gains the correction
            command = fitted.command_for_thrust(vehicle.weight)
            fitted = fit_polynomial_thrust_map([command], [vehicle.weight], mode="scale",
                                               battery_voltages=[battery_v])
        _SIM_MAP_CACHE[key] = fitted
    return _SIM_MAP_CACHE[key]


def sim_firmware_config_for(drone: DroneConfig, onboard_estimator: str = "complementary",
                            **settings: Any) -> SimFirmwareConfig:
    """A :class:`SimFirmwareConfig` built like the declared firmware (``battery_compensated``),
    booting with ``onboard_estimator`` (``[sim] onboard_estimator``), with any other ``settings``
    of it passed through."""
    estimators = {"complementary": ESTIMATOR_COMPLEMENTARY, "kalman": ESTIMATOR_KALMAN}
    if onboard_estimator not in estimators:
        raise ValueError(f"onboard_estimator must be one of {', '.join(estimators)}, "
                         f"got {onboard_estimator!r}")
    settings.setdefault("estimator", estimators[onboard_estimator])
    return SimFirmwareConfig(battery_compensated=battery_compensated(drone), **settings)
