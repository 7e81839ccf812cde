"""Typed messages of the Crazyradio driver, in SI units and right-handed frames.

The firmware's units and signs end here: telemetry is converted on arrival (deg -> rad, deg/s ->
rad/s, g -> m/s², the legacy pitch sign -> right-handed), and a setpoint is validated before it
is handed to cflib, in the firmware's legacy RPYT convention that cflib's ``send_setpoint``
expects (SPEC §4.1, reference §7.1):

* ``roll_deg``  > 0: right side down, the drone accelerates towards -y body;
* ``pitch_deg`` > 0: nose DOWN, the drone accelerates towards +x body (cflib negates pitch, the
  firmware reads it as a legacy nose-up angle);
* ``yaw_rate_dps`` > 0: clockwise seen from above (the firmware negates it);
* ``thrust`` 0..60000, a uint16 command; the firmware zeroes values below 1000 and ignores thrust
  until one zero-thrust setpoint has unlocked it.

Every message carries the Crazyflie's own timestamp (``cf_time_s``, from the log block's
milliseconds since boot) and the monotonic receive time (``receive_time``) of this computer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

G_TO_MPS2 = 9.81
"""Accelerometer unit: the firmware logs specific force in g (reference §4)."""

MAX_THRUST_COMMAND = 60000
MAX_TILT_COMMAND_DEG = 60.0
"""Largest roll or pitch the driver will send: beyond it a Crazyflie cannot hold altitude."""
MAX_YAW_RATE_COMMAND_DPS = 720.0


class SetpointError(ValueError):
    """A setpoint that must not be sent (non-finite or out of range); the message names it."""


@dataclass(frozen=True)
class RpytSetpoint:
    """A legacy roll/pitch/yaw-rate/thrust setpoint, exactly as ``cflib send_setpoint`` takes it."""

    roll_deg: float
    pitch_deg: float
    yaw_rate_dps: float
    thrust: int

    def __post_init__(self) -> None:
        for name, limit in (("roll_deg", MAX_TILT_COMMAND_DEG), ("pitch_deg", MAX_TILT_COMMAND_DEG),
                            ("yaw_rate_dps", MAX_YAW_RATE_COMMAND_DPS)):
            value = getattr(self, name)
            if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
                raise SetpointError(f"setpoint {name} must be a finite number, got {value!r}")
            if abs(value) > limit:
                raise SetpointError(f"setpoint {name} = {value} is outside ±{limit}")
        if not isinstance(self.thrust, int) or isinstance(self.thrust, bool):
            raise SetpointError(f"setpoint thrust must be an integer 0..{MAX_THRUST_COMMAND}, "
                                f"got {self.thrust!r}")
        if not 0 <= self.thrust <= MAX_THRUST_COMMAND:
            raise SetpointError(f"setpoint thrust = {self.thrust} is outside 0..{MAX_THRUST_COMMAND}")


ZERO_SETPOINT = RpytSetpoint(0.0, 0.0, 0.0, 0)
"""Releases the thrust lock, and is what to keep sending after landing."""


@dataclass(frozen=True)
class ExternalPose:
    """Motion-capture pose for the onboard estimator (``send_extpose``): world frame [m], unit
    quaternion scalar-first [w, x, y, z] (the driver reorders to cflib's x, y, z, w)."""

    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        values = (*self.position, *self.quaternion)
        if len(self.position) != 3 or len(self.quaternion) != 4 or not all(
                isinstance(v, int | float) and math.isfinite(v) for v in values):
            raise SetpointError(f"external pose must be 3 + 4 finite numbers, got {self!r}")
        n = math.sqrt(sum(q * q for q in self.quaternion))
        if abs(n - 1.0) > 1e-3:
            raise SetpointError(f"external pose quaternion must be unit, |q| = {n}")
        if max(abs(p) for p in self.position) > 100.0:
            raise SetpointError(f"external pose position {self.position} m is not in a lab")


def imu_to_si(gyro_dps: tuple[float, float, float] | list[float],
              acc_g: tuple[float, float, float] | list[float],
              ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The firmware's ``gyro.x/y/z`` [deg/s] and ``acc.x/y/z`` [g] as (body rate [rad/s], specific
    force [m/s²]), in the firmware's body frame, which is the station's (x forward, y left, z up):
    ``sensorData.gyro`` and ``sensorData.acc``, logged by ``stabilizer.c`` (firmware 2a18fc299d7b,
    src/modules/src/stabilizer.c, log groups ``acc`` and ``gyro``: "[Gs]" and "after filtering
    [deg/s]"). The one conversion of these units: the link and the lockstep simulation both use it."""
    k = math.pi / 180.0
    return ((float(gyro_dps[0]) * k, float(gyro_dps[1]) * k, float(gyro_dps[2]) * k),
            (float(acc_g[0]) * G_TO_MPS2, float(acc_g[1]) * G_TO_MPS2, float(acc_g[2]) * G_TO_MPS2))


@dataclass(frozen=True)
class ImuTelemetry:
    """Gyroscope and accelerometer from one log sample (``gyro.*``, ``acc.*``; :func:`imu_to_si`)."""

    uri: str
    cf_time_s: float
    receive_time: float
    angular_velocity: tuple[float, float, float]
    """Body rates [rad/s], right-handed (x forward, y left, z up)."""
    specific_force: tuple[float, float, float]
    """Body-frame specific force [m/s²]; (0, 0, +9.81) at rest."""


@dataclass(frozen=True)
class AttitudeTelemetry:
    """The onboard estimate and state from one log sample."""

    uri: str
    cf_time_s: float
    receive_time: float
    roll: float
    """Right-handed roll [rad] (``stabilizer.roll``)."""
    pitch: float
    """Right-handed pitch [rad] = -``stabilizer.pitch`` (the firmware logs the legacy sign)."""
    yaw: float
    """Right-handed yaw [rad] about z up (``stabilizer.yaw``; starts at 0 at boot)."""
    thrust_command: float
    """``stabilizer.thrust``, the thrust command the controller uses (0..60000)."""
    battery_voltage: float
    """``pm.vbat`` [V]."""
    supervisor_info: int
    """``supervisor.info`` bitfield (bit 3 can fly, 4 flying, 5 tumbled, 6 locked, 7 crashed)."""

    @property
    def is_flying(self) -> bool:
        return bool(self.supervisor_info & (1 << 4))

    @property
    def is_locked(self) -> bool:
        return bool(self.supervisor_info & (1 << 6))

    @property
    def is_tumbled(self) -> bool:
        return bool(self.supervisor_info & (1 << 5))


@dataclass(frozen=True)
class MotorTelemetry:
    """Motor outputs and slower signals (``motor.m1..m4``, ``baro.asl``, ``pm.state``)."""

    uri: str
    cf_time_s: float
    receive_time: float
    motor_ratio: tuple[int, int, int, int]
    """PWM ratios 0..65535 of M1 (front right), M2 (rear right), M3 (rear left), M4 (front left)."""
    barometer_asl: float
    """Altitude above sea level [m] (not zeroed at boot)."""
    battery_state: int
    """``pm.state``: 0 battery, 1 charging, 2 charged, 3 low power, 4 shutdown."""


@dataclass(frozen=True)
class LinkHealth:
    """What the link measured over its last window (sent about once a second)."""

    uri: str
    receive_time: float
    connected: bool
    packet_loss: float
    """Fraction of expected log packets that did not arrive (from the Crazyflie timestamps)."""
    latency_ms: float
    """cflib's ping round trip, 95th percentile [ms] (0 until measured)."""
    log_rate_hz: float
    """Rate of the 100 Hz IMU block as received."""
    setpoints_sent: int
    setpoints_superseded: int
    """Setpoints replaced in the one-slot mailbox before the sender got to them."""
    pings_sent: int = 0
    """cflib ping requests (LINKCTRL echo, 10 Hz) sent since connect or the last counter reset."""
    pings_answered: int = 0
    """Ping answers received over the same span: 0 means no ping ever came back, whatever
    ``latency_ms`` reads (cflib's latency is 0 until the first answer)."""
    link_quality: float | None = None
    """cflib's ``link_statistics.link_quality_updated``, 0..100 % (from the Crazyradio's ARC retry
    counts over the last 100 packets); None where the driver reports none (``udp://``)."""
    uplink_rssi_dbm: float | None = None
    """Received signal strength at the Crazyflie [dBm] (cflib's ``uplink_rssi_updated`` reports the
    nRF51's RSSI sample, a positive magnitude N meaning -N dBm); None where not reported."""
    uplink_congestion: float | None = None
    """Fraction 0..1 of uplink packets that carried data (cflib's ``uplink_congestion_updated``:
    1 - null packets / packets); None where not reported."""
    reconnects: int = 0
    """Times the link was reopened after cflib closed it, since this link object was made."""
    last_reconnect_ms: float | None = None
    """From cflib closing the link to the Crazyflie's first answer on the reopened one [ms]."""


@dataclass(frozen=True)
class LinkEvent:
    """A connection event: ``"connected"``, ``"link_lost"``, ``"link_restored"``, ``"reconnected"``
    (cflib closed the link and it was reopened), ``"disconnected"``, ``"connection_failed"``,
    ``"log_error"``, with a human-readable detail."""

    uri: str
    receive_time: float
    kind: str
    detail: str = ""


@dataclass(frozen=True)
class ConsoleText:
    uri: str
    receive_time: float
    text: str


TelemetryMessage = ImuTelemetry | AttitudeTelemetry | MotorTelemetry | LinkHealth | LinkEvent | ConsoleText
