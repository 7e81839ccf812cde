"""Log and parameter tables of contents of the simulated firmware (reference §4, §5).

A TOC is an ordered list of named variables, ids 0..n-1, grouped as the firmware groups them.
Log types (TOC byte, firmware ``log.h``): 1 uint8, 2 uint16, 3 uint32, 4 int8, 5 int16, 6 int32,
7 float, 8 FP16. Parameter type byte (firmware ``param.h``): ``size code | float << 2 | unsigned << 3``
plus flags CORE 0x20 and RONLY 0x40 (EXTENDED 0x10 is never set, so cflib never asks for the
extended type, reference §5).

The CRC is the firmware's (``logInit`` / ``paramLogicInit``, ``utils/src/crc32.c``): standard CRC-32
chained over every entry including the group start (type 0x81, group name) and stop (type 0x80,
``stop_<group>``) markers. cflib caches TOCs keyed only by this CRC, so any change of a name, type
or order changes it.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass

# Log types: code -> (struct format, size).
LOG_TYPES: dict[int, tuple[str, int]] = {
    1: ("<B", 1), 2: ("<H", 2), 3: ("<I", 4), 4: ("<b", 1),
    5: ("<h", 2), 6: ("<i", 4), 7: ("<f", 4), 8: ("<e", 2),
}
LOG_UINT8, LOG_UINT16, LOG_UINT32, LOG_INT8, LOG_INT16, LOG_INT32, LOG_FLOAT, LOG_FP16 = range(1, 9)

# Parameter types: type byte (low nibble) -> struct format.
PARAM_TYPES: dict[int, str] = {
    0x00: "<b", 0x01: "<h", 0x02: "<i", 0x08: "<B", 0x09: "<H", 0x0A: "<I", 0x06: "<f",
}
PARAM_INT8, PARAM_INT16, PARAM_INT32 = 0x00, 0x01, 0x02
PARAM_UINT8, PARAM_UINT16, PARAM_UINT32, PARAM_FLOAT = 0x08, 0x09, 0x0A, 0x06
PARAM_CORE = 0x20
PARAM_RONLY = 0x40

_INT_RANGES = {"<b": (-128, 127), "<h": (-32768, 32767), "<i": (-(2 ** 31), 2 ** 31 - 1),
               "<B": (0, 255), "<H": (0, 65535), "<I": (0, 2 ** 32 - 1)}

Getter = Callable[[], float]
Setter = Callable[[float], None]


@dataclass(frozen=True)
class TocEntry:
    """One variable: ``group.name``, its type byte, how to read it, and (params) how to write it."""

    ident: int
    group: str
    name: str
    type_byte: int
    getter: Getter
    setter: Setter | None = None

    @property
    def complete_name(self) -> str:
        return f"{self.group}.{self.name}"

    @property
    def read_only(self) -> bool:
        return bool(self.type_byte & PARAM_RONLY) or self.setter is None


@dataclass(frozen=True)
class TocSpec:
    """What a module declares: ``group.name``, type byte, getter, optional setter."""

    group: str
    name: str
    type_byte: int
    getter: Getter
    setter: Setter | None = None


def _crc_step(crc: int, type_byte: int, name: str) -> int:
    return zlib.crc32(crc.to_bytes(4, "little") + bytes((type_byte,)) + name.encode("ascii"))


class Toc:
    """An immutable TOC with the firmware's CRC. ``kind`` is ``"log"`` or ``"param"``."""

    def __init__(self, specs: Sequence[TocSpec], kind: str) -> None:
        if kind not in ("log", "param"):
            raise ValueError(f"TOC kind must be 'log' or 'param', got {kind!r}")
        self.kind = kind
        # Group entries as the firmware does (a group's variables are contiguous), keeping the
        # order in which groups first appear.
        order: list[str] = []
        for s in specs:
            if s.group not in order:
                order.append(s.group)
        entries: list[TocEntry] = []
        crc = 0
        for group in order:
            crc = _crc_step(crc, 0x81, group)
            for s in specs:
                if s.group != group:
                    continue
                self._validate(s)
                entries.append(TocEntry(len(entries), s.group, s.name, s.type_byte, s.getter,
                                        s.setter))
                crc = _crc_step(crc, s.type_byte, s.name)
            crc = _crc_step(crc, 0x80, f"stop_{group}")
        names = [e.complete_name for e in entries]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate names in the {kind} TOC")
        self.entries: tuple[TocEntry, ...] = tuple(entries)
        self.crc = crc
        self._by_name = {e.complete_name: e for e in entries}

    def _validate(self, s: TocSpec) -> None:
        if len(s.group) + len(s.name) > 24:
            raise ValueError(f"{s.group}.{s.name}: group + name longer than the firmware's 24 bytes")
        if self.kind == "log" and s.type_byte not in LOG_TYPES:
            raise ValueError(f"log variable {s.group}.{s.name} has unknown type {s.type_byte}")
        if self.kind == "param" and (s.type_byte & 0x0F) not in PARAM_TYPES:
            raise ValueError(f"parameter {s.group}.{s.name} has unknown type {s.type_byte:#x}")

    def __len__(self) -> int:
        return len(self.entries)

    def get(self, ident: int) -> TocEntry | None:
        return self.entries[ident] if 0 <= ident < len(self.entries) else None

    def by_name(self, complete_name: str) -> TocEntry | None:
        return self._by_name.get(complete_name)

    def item_payload(self, ident: int) -> bytes | None:
        """``[02, id:u16, type, group\\0, name\\0]`` (nothing after the last NUL, reference §4)."""
        e = self.get(ident)
        if e is None:
            return None
        return (struct.pack("<BHB", 0x02, ident, e.type_byte) + e.group.encode("ascii") + b"\0"
                + e.name.encode("ascii") + b"\0")

    # -- parameter values

    def param_format(self, e: TocEntry) -> str:
        return PARAM_TYPES[e.type_byte & 0x0F]

    def pack_param(self, e: TocEntry) -> bytes:
        """The current value in exactly sizeof(type) bytes (C cast semantics for ints)."""
        fmt = self.param_format(e)
        value = e.getter()
        if fmt == "<f":
            return struct.pack(fmt, float(value))
        lo, hi = _INT_RANGES[fmt]
        return struct.pack(fmt, min(max(int(value), lo), hi))

    def unpack_param(self, e: TocEntry, raw: bytes) -> float | None:
        """Decode a written value; None if the byte count is wrong or the float is not finite."""
        fmt = self.param_format(e)
        if len(raw) != struct.calcsize(fmt):
            return None
        (value,) = struct.unpack(fmt, raw)
        if fmt == "<f" and not math.isfinite(value):
            return None
        return value
