"""The onboard Kalman estimator, set up once mocap flows and before take-off (issue 18, item 6).

A Crazyflie boots with its estimator's yaw at 0 whatever its heading, and with the firmware's
default trust in the external orientation. With the Kalman estimator (``stabilizer.estimator`` =
2), which fuses the station's extpose (position and quaternion), the station therefore:

1. sets ``locSrv.extQuatStdDev`` [rad] to :data:`EXT_QUAT_STD_DEV` (below);
2. sets ``kalman.initialYaw`` [rad] to the yaw mocap measures (world frame, Z up, about +z);
3. pulses ``kalman.resetEstimation`` (1, then 0 after :data:`RESET_PULSE_S`), as cflib's
   ``utils/reset_estimator.py`` does (``set_value('kalman.resetEstimation', '1')``, 0.1 s,
   ``'0'``): the filter restarts at rest with the mocap yaw (firmware ``kalman_core.c``
   ``kalmanCoreInit``: the initial quaternion from ``initialYaw``), and the extposes that follow pull
   its position in.

Every write goes through :meth:`CrazyflieLink.set_param` and must be echoed with the value written
(float32 rounding allowed). The firmware clears ``resetEstimation`` itself once the estimator task
has reset, *without* a VALUE_UPDATED (``estimator_kalman.c``; shared/reference/crtp-firmware.md §5),
so cflib still holds the 1 afterwards; the write of 0 is what leaves it at 0 on both sides.

A firmware that refuses any of them (no echo, read-only, unknown, or an echo of another value) ends
the start with one line (:class:`EstimatorSetupError`): the drone never takes off on an estimator
left as it booted. The complementary estimator ignores extpose: nothing is written then.

Why 0.05 for ``extQuatStdDev``: Bitcraze's mocap example (crazyflie-lib-python
``examples/mocap/mocap_hl_commander.py`` at 84a0d17, lines 60-62 and 119-127) used 8e-3, warning
that with full pose "the estimator can be sensitive to noise in the orientation data when yaw is
close to +/- 90 degrees" and to "increase orientation_std_dev a bit", and the same file's Kalman set-up
uses 0.06 ("the default value seems to be a bit too low"); Crazyswarm2 sets 0.05 for every drone
(``crazyflie/config/crazyflies.yaml`` line 121 at f6154e2). A lab drone may start at any heading, so
the station takes Crazyswarm2's 0.05 rad (≈ 3°): orientation noise near ±90° yaw cannot upset the
filter, and yaw still converges within a second at 50 Hz extpose. The firmware default is 4.5e-3.
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

ESTIMATOR_PARAMETER = "stabilizer.estimator"
ESTIMATOR_KALMAN = 2
EXT_QUAT_STD_DEV = 0.05
"""``locSrv.extQuatStdDev`` [rad] the station sets (module docstring: the sources)."""
RESET_PULSE_S = 0.1
"""Between ``kalman.resetEstimation`` = 1 and = 0, as cflib's ``reset_estimator`` waits."""
WRITE_TIMEOUT_S = 2.0
SETUP_PARAMETERS = ("locSrv.extQuatStdDev", "kalman.initialYaw", "kalman.resetEstimation")
"""What the set-up writes (``groundstation check`` checks them: preflight_check.KALMAN_SETUP_PARAMETERS)."""


class EstimatorSetupError(RuntimeError):
    """The firmware did not take a set-up write: the message is the one line the user sees."""


class ParameterLink(Protocol):
    """What the set-up needs of a link (:class:`groundstation.drivers.crazyradio.link.CrazyflieLink`)."""

    def get_param(self, name: str) -> str: ...

    def set_param(self, name: str, value: float, timeout: float = 2.0) -> str: ...


@dataclass(frozen=True)
class EstimatorSetup:
    """What was done for one drone."""

    drone: str
    estimator: int
    applied: bool
    """False: not the Kalman estimator, nothing written."""
    ext_quat_std_dev: float | None = None
    initial_yaw_rad: float | None = None

    def line(self) -> str:
        if not self.applied:
            return (f"{self.drone}: onboard estimator {self.estimator} (not Kalman): extpose unused, "
                    "nothing set")
        yaw_deg = math.degrees(self.initial_yaw_rad or 0.0)
        return (f"{self.drone}: onboard Kalman estimator reset at mocap yaw {yaw_deg:.1f}°, "
                f"extQuatStdDev {self.ext_quat_std_dev:g} rad")


def _as_float32(value: float) -> float:
    return struct.unpack("<f", struct.pack("<f", value))[0]


def _write(link: ParameterLink, drone: str, name: str, value: float, timeout_s: float) -> None:
    """Write ``name`` and require its echo to be ``value`` (as the firmware stores it: float32 or an
    integer); else :class:`EstimatorSetupError` with the one line."""
    stop = "; the drone does not take off (`groundstation check` lists the parameters the station sets)"
    try:
        echo = link.set_param(name, value, timeout=timeout_s)
    except Exception as exc:  # LinkError (no echo, read-only, unknown), or the link itself failed
        raise EstimatorSetupError(f"{drone}: the Crazyflie refused {name} = {value:g}: {exc}{stop}") from None
    try:
        got = float(echo)
    except (TypeError, ValueError):
        got = math.nan
    want = _as_float32(value)
    if not (math.isfinite(got) and abs(got - want) <= 1e-6 * max(1.0, abs(want))):
        raise EstimatorSetupError(f"{drone}: the Crazyflie answered {name} = {echo!r} to a write of {value:g}"
                                  f"{stop}")


def setup_onboard_estimator(link: ParameterLink, drone: str, yaw_rad: float, *,
                            ext_quat_std_dev: float = EXT_QUAT_STD_DEV, timeout_s: float = WRITE_TIMEOUT_S,
                            sleep: Callable[[float], None] = time.sleep) -> EstimatorSetup:
    """Set up drone ``drone``'s onboard estimator through ``link`` (module docstring), its heading
    ``yaw_rad`` [rad, world, about +z] measured by mocap. Blocking (each write waits for its echo, at
    most ``timeout_s``): run it off the event loop. Raises :class:`EstimatorSetupError`."""
    if not isinstance(yaw_rad, int | float) or isinstance(yaw_rad, bool) or not math.isfinite(yaw_rad):
        raise EstimatorSetupError(f"{drone}: no usable mocap yaw to reset the onboard estimator with "
                                  f"(got {yaw_rad!r}); the drone does not take off")
    if not (isinstance(ext_quat_std_dev, int | float) and math.isfinite(ext_quat_std_dev)
            and 0.0 < ext_quat_std_dev <= 1.0):
        raise EstimatorSetupError(f"{drone}: extQuatStdDev must be within (0, 1] rad, "
                                  f"got {ext_quat_std_dev!r}")
    try:
        estimator = int(float(link.get_param(ESTIMATOR_PARAMETER)))
    except Exception as exc:
        raise EstimatorSetupError(f"{drone}: cannot read {ESTIMATOR_PARAMETER}: {exc}; the drone does not "
                                  "take off") from None
    if estimator != ESTIMATOR_KALMAN:
        return EstimatorSetup(drone, estimator, applied=False)
    yaw = math.atan2(math.sin(yaw_rad), math.cos(yaw_rad))
    _write(link, drone, "locSrv.extQuatStdDev", float(ext_quat_std_dev), timeout_s)
    _write(link, drone, "kalman.initialYaw", yaw, timeout_s)
    _write(link, drone, "kalman.resetEstimation", 1, timeout_s)
    sleep(RESET_PULSE_S)
    _write(link, drone, "kalman.resetEstimation", 0, timeout_s)
    return EstimatorSetup(drone, estimator, applied=True, ext_quat_std_dev=float(ext_quat_std_dev),
                          initial_yaw_rad=yaw)
