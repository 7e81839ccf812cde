"""CRTP packets as the simulated firmware sees them (shared/reference/crtp-firmware.md §1-§2).

One CRTP packet per UDP datagram: byte 0 is the header ``port << 4 | reserved(2) | channel(2)``,
then 0-30 payload bytes (firmware ``CRTP_MAX_DATA_SIZE 30``, ``src/modules/interface/crtp.h``;
cflib ``crtpstack.py``). All multi-byte values are little-endian. A header with
``(h & 0xF3) == 0xF3`` is the null packet of the link port.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

MAX_PAYLOAD = 30
"""Largest CRTP payload [bytes] (firmware CRTP_MAX_DATA_SIZE)."""


class Port(IntEnum):
    """CRTP ports used by cflib 0.1.34 and current firmware (reference §2)."""

    CONSOLE = 0
    PARAM = 2
    SETPOINT_RPYT = 3
    MEM = 4
    LOG = 5
    LOCALIZATION = 6
    SETPOINT_GENERIC = 7
    SUPERVISOR = 9
    PLATFORM = 13
    LINK = 15


class CrtpError(ValueError):
    """A datagram that is not a valid CRTP packet."""


@dataclass(frozen=True)
class CrtpPacket:
    """A decoded CRTP packet: port (0-15), channel (0-3) and payload (<= 30 bytes)."""

    port: int
    channel: int
    data: bytes

    @property
    def is_null(self) -> bool:
        """The link port's null packet (channel 3), which carries nothing and is dropped."""
        return self.port == Port.LINK and self.channel == 3


def header(port: int, channel: int) -> int:
    """Header byte with the reserved bits set, as cflib sends it (``| 0x0C``)."""
    if not 0 <= port <= 15 or not 0 <= channel <= 3:
        raise CrtpError(f"CRTP port must be 0..15 and channel 0..3, got {port}, {channel}")
    return (port << 4) | 0x0C | channel


def decode(datagram: bytes) -> CrtpPacket:
    """Parse one datagram; raises :class:`CrtpError` if it is empty or too long."""
    if not datagram:
        raise CrtpError("empty datagram: a CRTP packet needs at least its header byte")
    if len(datagram) > MAX_PAYLOAD + 1:
        raise CrtpError(f"CRTP packet of {len(datagram)} bytes exceeds {MAX_PAYLOAD + 1} "
                        "(header + 30 payload bytes)")
    h = datagram[0]
    return CrtpPacket(port=h >> 4, channel=h & 0x03, data=bytes(datagram[1:]))


def encode(port: int, channel: int, data: bytes = b"") -> bytes:
    """Datagram for a packet; raises if the payload exceeds 30 bytes."""
    if len(data) > MAX_PAYLOAD:
        raise CrtpError(f"CRTP payload of {len(data)} bytes exceeds {MAX_PAYLOAD}")
    return bytes((header(port, channel),)) + bytes(data)
