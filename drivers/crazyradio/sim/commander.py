"""Commander of the simulated firmware: setpoint decoding, priorities, thrust lock (reference §7).

Sources: firmware ``crtp_commander_rpyt.c`` (legacy RPYT), ``crtp_commander_generic.c`` (generic
setpoints and the meta channel), ``commander.c`` / ``commander.h`` (priorities, acceptance).

Legacy RPYT ``<fffH`` = (roll, pitch, yaw, thrust) as cflib packs them: cflib has already negated
pitch, so ``attitude.pitch = packet.pitch`` is the firmware's legacy pitch (positive = nose up);
the yaw is a RATE and the firmware negates it (``attitudeRate.yaw = -packet.yaw``, "legacy rate
input is inverted"), so a positive cflib yaw-rate argument turns the drone clockwise seen from
above. Thrust below MIN_THRUST (1000) is 0, above MAX_THRUST (60000) is clamped.

Deviation from the firmware, on purpose: a setpoint with a NaN or infinite field is dropped (and
counted) instead of being fed to the controllers, because the real firmware would spin the motors
to a garbage command and the simulator must not crash. The ground-station driver refuses such a
setpoint before it is ever sent.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, replace

PRIORITY_DISABLE = 0
PRIORITY_LOWEST = 1  # = PRIORITY_HIGHLEVEL
PRIORITY_CRTP = 2
PRIORITY_EXTRX = 3

MIN_THRUST = 1000
MAX_THRUST = 60000

MODE_DISABLE = "disable"
MODE_ABS = "abs"
MODE_VELOCITY = "velocity"

GENERIC_STOP = 0
META_NOTIFY_SETPOINT_STOP = 0


@dataclass(frozen=True)
class Setpoint:
    """The commander's active setpoint (firmware ``setpoint_t``, legacy-attitude fields only)."""

    roll_deg: float = 0.0
    """attitude.roll [deg] (angle mode)."""
    pitch_deg: float = 0.0
    """attitude.pitch [deg], legacy sign: positive = nose up."""
    yaw_rate_dps: float = 0.0
    """attitudeRate.yaw [deg/s], right-handed (positive = counter-clockwise from above)."""
    thrust: float = 0.0
    """Thrust command 0..60000."""
    mode: tuple[str, str, str, str, str, str] = (MODE_DISABLE,) * 6
    """Modes of (x, y, z, roll, pitch, yaw); a change resets the onboard PIDs."""
    timestamp_ms: int = 0
    priority: int = PRIORITY_DISABLE

    @property
    def is_stop(self) -> bool:
        return all(m == MODE_DISABLE for m in self.mode) and self.thrust == 0.0


RPYT_MODE = (MODE_DISABLE, MODE_DISABLE, MODE_DISABLE, MODE_ABS, MODE_ABS, MODE_VELOCITY)


class Commander:
    """Accepts setpoints by priority and keeps the thrust lock (boot state: survives reconnects)."""

    def __init__(self) -> None:
        self.thrust_locked = True
        self._active = Setpoint()
        self.rejected_non_finite = 0
        self.rejected_malformed = 0
        self.ignored_unsupported = 0
        self.accepted = 0

    @property
    def active(self) -> Setpoint:
        return self._active

    @property
    def priority(self) -> int:
        return self._active.priority

    def age_ms(self, now_ms: int) -> int:
        """Age of the active setpoint [ms] (what the supervisor's watchdog checks)."""
        return now_ms - self._active.timestamp_ms

    def _accept(self, sp: Setpoint) -> bool:
        if sp.priority < self._active.priority:
            return False
        self._active = sp
        self.accepted += 1
        return True

    def rpyt(self, payload: bytes, now_ms: int) -> bool:
        """Legacy RPYT packet (port 3); True if it became the active setpoint."""
        if len(payload) != 14:
            self.rejected_malformed += 1
            return False
        roll, pitch, yaw, raw_thrust = struct.unpack("<fffH", payload)
        if not all(math.isfinite(v) for v in (roll, pitch, yaw)):
            self.rejected_non_finite += 1
            return False
        if self._active.priority == PRIORITY_DISABLE:
            self.thrust_locked = True
        if raw_thrust == 0:
            self.thrust_locked = False
        thrust = 0.0 if raw_thrust < MIN_THRUST else float(min(raw_thrust, MAX_THRUST))
        if self.thrust_locked:
            thrust = 0.0
        return self._accept(Setpoint(roll_deg=roll, pitch_deg=pitch, yaw_rate_dps=-yaw, thrust=thrust,
                                     mode=RPYT_MODE, timestamp_ms=now_ms, priority=PRIORITY_CRTP))

    def generic(self, payload: bytes, now_ms: int) -> bool:
        """Generic setpoint (port 7 channel 0). STOP is supported; other types are counted and
        ignored (this simulator has no onboard position controller)."""
        if not payload:
            self.rejected_malformed += 1
            return False
        if payload[0] == GENERIC_STOP:
            return self._accept(Setpoint(timestamp_ms=now_ms, priority=PRIORITY_CRTP))
        self.ignored_unsupported += 1
        return False

    def meta(self, payload: bytes, now_ms: int) -> bool:
        """Meta command (port 7 channel 1): notify-setpoint-stop relaxes the priority to LOWEST so
        the high-level commander's setpoints are accepted again (the ms argument is ignored). An
        empty packet (no meta type) is malformed, refused before its type is read."""
        if not payload:
            self.rejected_malformed += 1
            return False
        if payload[0] == META_NOTIFY_SETPOINT_STOP:
            self._active = replace(self._active, priority=PRIORITY_LOWEST)
            return True
        self.rejected_malformed += 1
        return False

    def high_level_idle(self, now_ms: int) -> bool:
        """The idle high-level planner's null setpoint (100 Hz, priority 1, only while canFly)."""
        if self._active.priority > PRIORITY_LOWEST:
            return False  # refused by _accept: not worth building (the firmware loops call this at 100 Hz)
        return self._accept(Setpoint(timestamp_ms=now_ms, priority=PRIORITY_LOWEST))
