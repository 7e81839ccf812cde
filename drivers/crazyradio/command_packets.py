"""The CRTP datagrams cflib 0.1.34 sends for the ground station's commands, byte for byte.

The lockstep simulation hands these to the simulated firmware directly, so that it receives
exactly what it would over ``udp://`` (shared/reference/crtp-firmware.md):

* ``send_setpoint(roll, pitch, yawrate, thrust)``: port 3 ch 0, ``<fffH`` of (roll, −pitch, yawrate,
  thrust): cflib negates pitch (§7.1, CFL ``commander.py``);
* ``send_extpose``: port 6 ch 1, ``[0x08, <7f>]`` with the quaternion as x, y, z, w (§10);
* ``send_notify_setpoint_stop(0)``: port 7 ch 1, ``[0x00, <I>]`` (§7.3);
* ``supervisor.send_emergency_stop``: port 9 ch 1, ``[0x03]`` (cflib reroutes e-stop to the
  supervisor port at protocol ≥ 12, §12.7).
"""

from __future__ import annotations

import struct

from groundstation.drivers.crazyradio.crtp import Port, encode
from groundstation.drivers.crazyradio.messages import ExternalPose, RpytSetpoint

_EXT_POSE = 0x08
_META_NOTIFY_SETPOINT_STOP = 0x00
_SUPERVISOR_COMMAND_CHANNEL = 1
_SUPERVISOR_EMERGENCY_STOP = 0x03


def setpoint_packet(sp: RpytSetpoint) -> bytes:
    return encode(
        Port.SETPOINT_RPYT, 0, struct.pack("<fffH", sp.roll_deg, -sp.pitch_deg, sp.yaw_rate_dps, sp.thrust)
    )


def extpose_packet(pose: ExternalPose) -> bytes:
    w, x, y, z = pose.quaternion
    return encode(Port.LOCALIZATION, 1, struct.pack("<B7f", _EXT_POSE, *pose.position, x, y, z, w))


def notify_stop_packet(remain_valid_ms: int = 0) -> bytes:
    return encode(Port.SETPOINT_GENERIC, 1, struct.pack("<BI", _META_NOTIFY_SETPOINT_STOP, remain_valid_ms))


def emergency_stop_packet() -> bytes:
    return encode(Port.SUPERVISOR, _SUPERVISOR_COMMAND_CHANNEL, bytes((_SUPERVISOR_EMERGENCY_STOP,)))
