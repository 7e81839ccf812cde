"""Which firmware build a drone runs, and what follows from it: the station's thrust map and the
simulated firmware.

``[[drones]] firmware`` (:data:`groundstation.config.station_config.FIRMWARE_BUILDS`) declares the build:

* ``"release"``: Bitcraze's build with ``CONFIG_ENABLE_THRUST_BAT_COMPENSATED=y``, the Kconfig
  default. ``motorsCompensateBatteryVoltage`` (src/drivers/src/motors.c) reads the 16-bit command as
  a force, ``F_motor = command/65535 · THRUST_MAX`` (0.12 N per motor for the default CF2.1+ and the
  legacy propeller settings, platform_defaults_cf2.h), and picks the PWM ratio for the measured
  battery itself (reference crtp-firmware.md §8.3). The station's map is therefore the linear map of
  those constants, :class:`~groundstation.control.vehicle.thrust_map.LinearThrustMap`, with **no**
  station-side battery
  correction: a second correction on top of the firmware's raises the command twice as the battery
  sags (at 3.3 V the thesis's ``(3.7/V)²`` alone is +26 %).
* ``"uncompensated"``: a build with the option off; the command is the raw PWM ratio, so the thrust
  at a command falls with the battery as ``(V/V_nominal)²`` (docs/MODEL_NOTES.md N-2). The station's
  map is the thesis's fit (5.1), corrected as in SPEC §4.2 (``T[g] = 4.09e-4 PWM² + 0.1405 PWM −
  0.099``, of Bitcraze's thrust-stand table, the model's (2.3) static thrust), **with** the
  station's ``(V_nominal/V)²`` correction: the only place the battery is accounted for. Its
  ``PWM·60000/255`` scaling keeps the ~8 % duty gain error SPEC §4.2 leaves to the SMC.

Neither map is exact for a given airframe (the compensation's thrust curve is fitted to CF2.1+
motors and propellers; the polynomial to Bitcraze's stand). In closed loop the position SMC absorbs
the error, and every open-loop thrust (the blind descent, the safe command) comes from the hover
thrust the pipeline learned in flight in the map's own units
(:meth:`groundstation.core.drone_pipeline.DronePipeline.hover_thrust_n`), so the map's gain error cancels.

In simulation the station's map is calibrated from one simulated hover of the simulated vehicle and
the simulated firmware is built like the declared one (groundstation/station/sim_firmware_build.py):
this module is the lab's, and imports no simulator.
"""

from __future__ import annotations

from groundstation.config.station_config import FIRMWARE_BUILDS, DroneConfig
from groundstation.control.vehicle.params import CRAZYFLIE_2_0
from groundstation.control.vehicle.thrust_map import LinearThrustMap, PolynomialThrustMap, ThrustMap

BATTERY_COMPENSATED: dict[str, bool] = {"release": True, "uncompensated": False}
"""Per build: does the firmware compensate the thrust for the battery itself."""
assert set(BATTERY_COMPENSATED) == set(FIRMWARE_BUILDS), "a build without its compensation flag"


def firmware_build(drone: DroneConfig) -> str:
    """The declared build of ``drone``; :class:`ValueError` naming the value if it is not one."""
    build = drone.firmware
    if build not in BATTERY_COMPENSATED:
        raise ValueError(f"drone {drone.name!r}: firmware = {build!r} is not a known build "
                         f"(expected one of {', '.join(repr(b) for b in FIRMWARE_BUILDS)})")
    return build


def battery_compensated(drone: DroneConfig) -> bool:
    """True for a build that compensates the thrust for the battery onboard (``release``)."""
    return BATTERY_COMPENSATED[firmware_build(drone)]


def thrust_map_for(drone: DroneConfig) -> ThrustMap:
    """The station's thrust map for the real drone's declared build (module docstring).

    ``release``: ``command = k F`` with ``k = 65535/(4 · 0.12 N)`` (motors.c, platform_defaults_cf2.h),
    battery ignored. ``uncompensated``: (5.1)/SPEC §4.2 through ``PWM·60000/255`` with the
    ``(3.7 V/V)²`` battery correction."""
    if battery_compensated(drone):
        return LinearThrustMap.from_firmware()
    return PolynomialThrustMap.from_params(CRAZYFLIE_2_0.thrust_map, voltage_correction=True)

