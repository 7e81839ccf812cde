"""Log blocks of the simulated firmware (reference §4; firmware ``src/modules/src/log.c``).

CONTROL requests (log port, channel 1) each get exactly one 3-byte reply ``[cmd, blockId, errno]``;
running blocks send ``[blockId, timestamp:u24 ms, values...]`` on channel 2 every period, drift-free.
Limits as the firmware: 16 blocks, 128 variables in all, 26 data bytes per block.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

from groundstation.drivers.crazyradio.sim.toc import LOG_TYPES, Toc, TocEntry

CREATE_BLOCK, APPEND_BLOCK, DELETE_BLOCK, START_BLOCK, STOP_BLOCK, RESET = 0, 1, 2, 3, 4, 5
CREATE_BLOCK_V2, APPEND_BLOCK_V2, START_BLOCK_V2 = 6, 7, 8

ENOENT, E2BIG, ENOEXEC, ENOMEM, EEXIST, EINVAL = 2, 7, 8, 12, 17, 22

MAX_BLOCKS = 16
MAX_VARIABLES = 128
MAX_BLOCK_BYTES = 26

_UNSIGNED_MASK = {"<B": 0xFF, "<H": 0xFFFF, "<I": 0xFFFFFFFF}
_SIGNED_BITS = {"<b": 8, "<h": 16, "<i": 32}


def pack_value(value: float, fetch_type: int) -> bytes:
    """Convert a stored value to the fetch type as the firmware's C casts do.

    int types: truncation toward zero, then the low bytes (wrap-around); float and FP16 keep the
    value (FP16 saturates at ±65504, NaN stays NaN).
    """
    fmt, _ = LOG_TYPES[fetch_type]
    if fmt in ("<f", "<e"):
        v = float(value)
        if fmt == "<e" and math.isfinite(v):
            v = min(max(v, -65504.0), 65504.0)
        return struct.pack(fmt, v)
    iv = int(value) if math.isfinite(value) else 0
    if fmt in _UNSIGNED_MASK:
        return struct.pack(fmt, iv & _UNSIGNED_MASK[fmt])
    bits = _SIGNED_BITS[fmt]
    iv &= (1 << bits) - 1
    if iv >= 1 << (bits - 1):
        iv -= 1 << bits
    return struct.pack(fmt, iv)


@dataclass
class LogBlock:
    """A configured block: variables with their fetch types, period, and schedule."""

    ident: int
    variables: list[tuple[TocEntry, int]] = field(default_factory=list)
    period_ms: int = 0
    running: bool = False
    next_ms: int = 0

    @property
    def size(self) -> int:
        return sum(LOG_TYPES[t][1] for _, t in self.variables)


class LogBlocks:
    """The log subsystem of one simulated Crazyflie."""

    def __init__(self, toc: Toc) -> None:
        self.toc = toc
        self.blocks: dict[int, LogBlock] = {}
        self.rejected_requests = 0

    @property
    def variable_count(self) -> int:
        return sum(len(b.variables) for b in self.blocks.values())

    def reset(self) -> None:
        """Stop and delete every block (RESET, or link loss)."""
        self.blocks.clear()

    def control(self, payload: bytes, now_ms: int) -> bytes | None:
        """Handle a CONTROL request; return the 3-byte reply (None for an empty request)."""
        if not payload:
            self.rejected_requests += 1
            return None
        cmd = payload[0]
        block_id = payload[1] if len(payload) > 1 else 0
        errno = self._dispatch(cmd, payload, now_ms)
        if errno:
            self.rejected_requests += 1
        return bytes((cmd, block_id, errno))

    def _dispatch(self, cmd: int, payload: bytes, now_ms: int) -> int:
        if cmd == RESET:
            self.reset()
            return 0
        if len(payload) < 2:
            return EINVAL
        block_id = payload[1]
        if cmd == CREATE_BLOCK_V2:
            if block_id in self.blocks:
                return EEXIST
            if len(self.blocks) >= MAX_BLOCKS:
                return ENOMEM
            block = LogBlock(block_id)
            errno = self._append(block, payload[2:])
            if errno == 0:
                self.blocks[block_id] = block
            return errno
        block = self.blocks.get(block_id)
        if cmd == APPEND_BLOCK_V2:
            return ENOENT if block is None else self._append(block, payload[2:])
        if cmd == DELETE_BLOCK:
            if block is None:
                return ENOENT
            del self.blocks[block_id]
            return 0
        if cmd in (START_BLOCK, START_BLOCK_V2):
            if block is None:
                return ENOENT
            if cmd == START_BLOCK:
                if len(payload) < 3:
                    return EINVAL
                period = payload[2] * 10
            else:
                if len(payload) < 4:
                    return EINVAL
                period = struct.unpack_from("<H", payload, 2)[0]
            block.period_ms = period
            block.running = True
            block.next_ms = now_ms  # first sample at once, then every period
            return 0
        if cmd == STOP_BLOCK:
            if block is None:
                return ENOENT
            block.running = False
            return 0
        return ENOEXEC  # CREATE_BLOCK / APPEND_BLOCK (V1) and unknown commands

    def _append(self, block: LogBlock, items: bytes) -> int:
        # Items are 3 bytes each; a dangling byte (cflib may leave one when splitting) is ignored.
        new: list[tuple[TocEntry, int]] = []
        for k in range(len(items) // 3):
            settings, var_id = items[3 * k], struct.unpack_from("<H", items, 3 * k + 1)[0]
            entry = self.toc.get(var_id)
            if entry is None:
                return ENOENT
            fetch = settings & 0x0F
            if fetch not in LOG_TYPES:
                return EINVAL
            new.append((entry, fetch))
        size = block.size + sum(LOG_TYPES[t][1] for _, t in new)
        if size > MAX_BLOCK_BYTES:
            return E2BIG
        if self.variable_count + len(new) > MAX_VARIABLES:
            return ENOMEM
        block.variables.extend(new)
        return 0

    def due(self, now_ms: int) -> list[bytes]:
        """Data payloads of the blocks due at ``now_ms`` (ms since boot)."""
        out: list[bytes] = []
        for block in self.blocks.values():
            if not block.running or now_ms < block.next_ms:
                continue
            stamp = now_ms & 0xFFFFFF
            data = bytearray((block.ident, stamp & 0xFF, (stamp >> 8) & 0xFF, stamp >> 16))
            for entry, fetch in block.variables:
                data += pack_value(entry.getter(), fetch)
            out.append(bytes(data))
            if block.period_ms == 0:
                block.running = False  # period 0: send once
            else:
                block.next_ms += block.period_ms
                if block.next_ms <= now_ms:  # fell far behind (e.g. a paused sim): skip ahead
                    block.next_ms = now_ms + block.period_ms
        return out
