"""World thrust vector → roll/pitch/yaw-rate/thrust command for the onboard PID (SPEC §4.1-§4.2 [D]).

The returned :class:`AttitudeCommand` is in the conventions of cflib's
``send_setpoint(roll, pitch, yawrate, thrust)`` (reference §7.1), so the driver hands it over
unchanged (it converts it to its own validated setpoint; control knows nothing of drivers):

* ``roll_deg`` > 0: right side down, accelerates towards −y body. That is a rotation about +x
  body by a positive angle (it tilts body z towards −y), i.e. a positive right-handed ZYX roll:
  **cflib roll = RH roll**.
* ``pitch_deg`` > 0: nose down, accelerates towards +x body. A rotation about +y by a positive
  angle tilts body z towards +x (nose down): a positive right-handed ZYX pitch, so
  **cflib pitch = RH pitch** (cflib negates it for the firmware's legacy nose-up convention).
* ``yaw_rate_dps`` > 0: clockwise seen from above, so **cflib yawrate = −RH yaw rate** [deg/s].
* ``thrust``: integer 0..60000 from a :mod:`groundstation.control.vehicle.thrust_map` map.

Angles (SPEC §4.2 [D]): the world thrust vector is rotated into the current-yaw frame,
``T_ψ = R_z(−ψ) T_G``; with ZYX angles ``T_ψ = |T|[cosφ sinθ, −sinφ, cosφ cosθ]``, so
``φ = asin(−T_y/|T|)`` and ``θ = atan2(T_x, T_z)``. Tilt (the angle of T from vertical) is clamped
to ``max_tilt_deg`` keeping the horizontal direction and the VERTICAL component (altitude has
priority; the magnitude only shrinks). A thrust with ``T_z <= 0`` cannot be flown: it gives
thrust 0 at the maximum tilt towards its horizontal direction (level if it has none).

Yaw rate (right-handed, then negated for cflib): ``ψ̇_d + k·wrap(ψ_d − ψ)``, the reference's yaw-rate
feedforward plus a first-order pull towards the reference yaw, clamped to ``±max_yaw_rate_dps``.

Non-finite thrust vector or yaws → :attr:`AttitudeCommand.safe_fallback`: level, yaw rate 0,
thrust for ``fallback_thrust_n`` (the caller passes hover or less; default 0). A non-finite yaw-rate
feedforward is left out (the yaw is still pulled to its reference; noted in ``reason``). A
non-finite battery voltage only disables the battery correction (see
:mod:`groundstation.control.vehicle.thrust_map`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from groundstation.control.math.frozen_records import fast_init
from groundstation.control.vehicle.thrust_map import ThrustMap

CFLIB_MAX_TILT_DEG = 60.0
"""Largest roll/pitch the driver accepts
(``groundstation.drivers.crazyradio.messages.MAX_TILT_COMMAND_DEG``)."""
CFLIB_MAX_YAW_RATE_DPS = 720.0
"""Largest yaw rate the driver accepts (``MAX_YAW_RATE_COMMAND_DPS``)."""

DEFAULT_YAW_RATE_GAIN = 1.0
"""Yaw-rate command per yaw error [1/s]: a first-order yaw loop with a 1 s time constant."""
DEFAULT_MAX_TILT_DEG = 30.0
DEFAULT_MAX_YAW_RATE_DPS = 90.0


@fast_init
@dataclass(frozen=True)
class AttitudeCommand:
    """A legacy RPYT command in cflib ``send_setpoint`` conventions (module docstring)."""

    roll_deg: float
    """> 0: right side down (towards −y body); = right-handed ZYX roll."""
    pitch_deg: float
    """> 0: nose down (towards +x body); = right-handed ZYX pitch."""
    yaw_rate_dps: float
    """> 0: clockwise seen from above; = −(right-handed yaw rate)."""
    thrust: int
    """0..command_max of the thrust map."""
    safe_fallback: bool = False
    """True if an input was non-finite and this is the safe level command."""
    reason: str = ""
    """Why the fallback or a clamp was applied ("" if neither)."""
    tilt_clamped: bool = False
    """True if the tilt was limited to ``max_tilt_deg`` (or T_z <= 0)."""
    thrust_map_version: str = ""

    def __post_init__(self) -> None:
        for name in ("roll_deg", "pitch_deg", "yaw_rate_dps"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"AttitudeCommand.{name} must be finite, got {value!r}")
        if not isinstance(self.thrust, int) or isinstance(self.thrust, bool) or self.thrust < 0:
            raise ValueError(f"AttitudeCommand.thrust must be a non-negative int, got {self.thrust!r}")

    def cflib_args(self) -> tuple[float, float, float, int]:
        """``(roll, pitch, yawrate, thrust)`` exactly as ``Commander.send_setpoint`` takes them."""
        return (self.roll_deg, self.pitch_deg, self.yaw_rate_dps, self.thrust)


def wrap_angle(angle_rad: float) -> float:
    """``angle`` wrapped to ``[−π, π]``."""
    return math.remainder(angle_rad, 2.0 * math.pi)


def _check_limit(name: str, value: float, upper: float, *, allow_zero: bool = False) -> float:
    if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if value < 0.0 or (value == 0.0 and not allow_zero) or value > upper:
        raise ValueError(f"{name} must be in {'[' if allow_zero else '('}0, {upper}], got {value!r}")
    return float(value)


_LIMITS_SEEN: dict[tuple[float, float, float], tuple[float, float, float]] = {}


def _checked_limits(max_tilt_deg: float, max_yaw_rate_dps: float,
                    yaw_rate_gain: float) -> tuple[float, float, float]:
    """The three limits checked (:func:`_check_limit`), remembered for float values: a pipeline
    passes the same ones on every tick."""
    key = (max_tilt_deg, max_yaw_rate_dps, yaw_rate_gain)
    checked = _LIMITS_SEEN.get(key) if all(type(x) is float for x in key) else None
    if checked is None:
        checked = (_check_limit("max_tilt_deg", max_tilt_deg, CFLIB_MAX_TILT_DEG),
                   _check_limit("max_yaw_rate_dps", max_yaw_rate_dps, CFLIB_MAX_YAW_RATE_DPS,
                                allow_zero=True),
                   _check_limit("yaw_rate_gain", yaw_rate_gain, math.inf, allow_zero=True))
        if all(type(x) is float for x in key) and len(_LIMITS_SEEN) < 64:
            _LIMITS_SEEN[key] = checked
    return checked


def _finite(x: object) -> bool:
    try:
        return math.isfinite(float(x))  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return False


def thrust_vector_to_attitude_command(
        thrust_vector_world_n: ArrayLike, desired_yaw_rad: float, current_yaw_rad: float,
        thrust_map: ThrustMap, *, yaw_rate_gain: float = DEFAULT_YAW_RATE_GAIN,
        max_tilt_deg: float = DEFAULT_MAX_TILT_DEG, max_yaw_rate_dps: float = DEFAULT_MAX_YAW_RATE_DPS,
        battery_voltage: float | None = None, fallback_thrust_n: float = 0.0,
        yaw_rate_feedforward_rps: float = 0.0) -> AttitudeCommand:
    """The command that points the body z axis along ``thrust_vector_world_n`` [N, world, z up].

    ``current_yaw_rad`` is the yaw the vehicle flies at (the frame the onboard roll/pitch act
    in); the yaw rate is ``−deg(ψ̇_d + yaw_rate_gain·wrap(desired − current))`` (cflib sign) with
    ψ̇_d = ``yaw_rate_feedforward_rps`` [rad/s, right-handed], clamped to ``±max_yaw_rate_dps``.
    ``max_tilt_deg`` ≤ 60 and ``max_yaw_rate_dps`` ≤ 720 (the driver's limits); bad limits or a
    thrust vector not of shape (3,) raise :class:`ValueError`.
    """
    max_tilt, max_rate, gain = _checked_limits(max_tilt_deg, max_yaw_rate_dps, yaw_rate_gain)
    t_world = thrust_vector_world_n
    if not (type(t_world) is tuple and len(t_world) == 3 and type(t_world[0]) is float
            and type(t_world[1]) is float and type(t_world[2]) is float):
        t_world = np.asarray(thrust_vector_world_n, dtype=np.float64)
        if t_world.shape != (3,):
            raise ValueError(f"thrust_vector_world_n must have shape (3,), got {t_world.shape}")
        t_world = tuple(t_world.tolist())
    version = str(getattr(thrust_map, "version", ""))

    oks = (math.isfinite(t_world[0] + t_world[1] + t_world[2]), _finite(desired_yaw_rad),
           _finite(current_yaw_rad))
    if not all(oks):
        bad = [name for name, ok in zip(("thrust vector", "desired yaw", "current yaw"), oks, strict=True)
               if not ok]
        fallback = float(fallback_thrust_n) if _finite(fallback_thrust_n) else 0.0
        thrust = thrust_map.command_for_thrust(max(fallback, 0.0), battery_voltage)
        return AttitudeCommand(0.0, 0.0, 0.0, int(thrust), safe_fallback=True,
                               reason="non-finite " + ", ".join(bad), thrust_map_version=version)

    psi = float(current_yaw_rad)
    cy, sy = math.cos(psi), math.sin(psi)
    tx = cy * t_world[0] + sy * t_world[1]          # R_z(−ψ) T_G
    ty = -sy * t_world[0] + cy * t_world[1]
    tz = float(t_world[2])
    horizontal = math.hypot(tx, ty)
    tilt_limit = math.radians(max_tilt)
    reasons: list[str] = []
    clamped = False
    if horizontal == 0.0 and tz == 0.0:
        magnitude, ux, uy, uz = 0.0, 0.0, 0.0, 1.0     # no thrust wanted: level, thrust 0
    elif tz <= 0.0 or math.atan2(horizontal, tz) > tilt_limit:
        clamped = True
        if tz <= 0.0:
            reasons.append("thrust vector not upwards: thrust 0")
            magnitude = 0.0
        else:
            reasons.append(f"tilt clamped to {max_tilt:g} deg")
            magnitude = tz / math.cos(tilt_limit)       # keeps the vertical component
        if horizontal > 0.0:
            scale = math.sin(tilt_limit) / horizontal
            ux, uy, uz = tx * scale, ty * scale, math.cos(tilt_limit)
        else:
            ux, uy, uz = 0.0, 0.0, 1.0
    else:
        magnitude = math.sqrt(horizontal * horizontal + tz * tz)
        if magnitude > 0.0:
            ux, uy, uz = tx / magnitude, ty / magnitude, tz / magnitude
        else:
            ux, uy, uz = 0.0, 0.0, 1.0

    roll = math.asin(min(max(-uy, -1.0), 1.0))
    pitch = math.atan2(ux, uz)
    feedforward = 0.0
    if _finite(yaw_rate_feedforward_rps):
        feedforward = float(yaw_rate_feedforward_rps)
    else:
        reasons.append("non-finite yaw-rate feedforward left out")
    yaw_rate_rh = feedforward + gain * wrap_angle(float(desired_yaw_rad) - psi)
    yaw_rate_raw = -math.degrees(yaw_rate_rh)
    yaw_rate_cflib = min(max(yaw_rate_raw, -max_rate), max_rate)
    if yaw_rate_cflib != yaw_rate_raw:
        reasons.append("yaw rate clamped")
    thrust = thrust_map.command_for_thrust(magnitude, battery_voltage)
    # The clamp is exact in exact arithmetic; keep rounding from nudging past the limit.
    roll_deg = min(max(math.degrees(roll), -max_tilt), max_tilt) + 0.0     # + 0.0: no −0.0
    pitch_deg = min(max(math.degrees(pitch), -max_tilt), max_tilt) + 0.0
    return AttitudeCommand(roll_deg, pitch_deg, float(yaw_rate_cflib), int(thrust), tilt_clamped=clamped,
                           reason="; ".join(reasons), thrust_map_version=version)


def attitude_command_to_world_thrust(cmd: AttitudeCommand, yaw_rad: float, thrust_map: ThrustMap,
                                     battery_voltage: float | None = None) -> np.ndarray:
    """The world thrust vector [N] a command produces at heading ``yaw_rad`` (inverse, for replay).

    ``R_z(ψ)·|T|[cosφ sinθ, −sinφ, cosφ cosθ]`` with ``φ, θ`` the command's (right-handed)
    roll and pitch and ``|T|`` the map's thrust of the command.
    """
    phi, theta = math.radians(cmd.roll_deg), math.radians(cmd.pitch_deg)
    magnitude = thrust_map.thrust_for_command(cmd.thrust, battery_voltage)
    bx = math.cos(phi) * math.sin(theta)
    by = -math.sin(phi)
    bz = math.cos(phi) * math.cos(theta)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return magnitude * np.array((cy * bx - sy * by, sy * bx + cy * by, bz))
