"""The simulated firmware's CRTP services on their own (no sockets): exact replies and errors."""

import math
import struct
import zlib

import pytest

from groundstation.drivers.crazyradio.crtp import CrtpError, decode, encode, header
from groundstation.drivers.crazyradio.sim.commander import PRIORITY_CRTP, PRIORITY_LOWEST, Commander
from groundstation.drivers.crazyradio.sim.log_blocks import (
    E2BIG,
    EEXIST,
    ENOENT,
    ENOEXEC,
    ENOMEM,
    LogBlocks,
    pack_value,
)
from groundstation.drivers.crazyradio.sim.supervisor import FlightState, Supervisor
from groundstation.drivers.crazyradio.sim.toc import LOG_FLOAT, LOG_UINT8, LOG_UINT16, Toc, TocSpec


def test_crtp_header_and_limits():
    assert header(5, 1) == 0x5D and header(15, 3) == 0xFF
    pk = decode(bytes((0x2D, 1, 2)))
    assert (pk.port, pk.channel, pk.data) == (2, 1, b"\x01\x02")
    assert decode(b"\xff").is_null
    with pytest.raises(CrtpError, match="exceeds 31"):
        decode(bytes(32))
    with pytest.raises(CrtpError, match="empty"):
        decode(b"")
    with pytest.raises(CrtpError, match="exceeds 30"):
        encode(5, 2, bytes(31))


def test_toc_crc_follows_the_firmware_scheme_and_changes_with_names():
    specs = [TocSpec("acc", "x", LOG_FLOAT, lambda: 1.0), TocSpec("acc", "y", LOG_FLOAT, lambda: 2.0),
             TocSpec("pm", "vbat", LOG_FLOAT, lambda: 3.7)]
    toc = Toc(specs, "log")
    crc = 0
    for t, name in ((0x81, "acc"), (7, "x"), (7, "y"), (0x80, "stop_acc"), (0x81, "pm"), (7, "vbat"),
                    (0x80, "stop_pm")):
        crc = zlib.crc32(crc.to_bytes(4, "little") + bytes((t,)) + name.encode())
    assert toc.crc == crc
    renamed = Toc([*specs[:2], TocSpec("pm", "vbatt", LOG_FLOAT, lambda: 3.7)], "log")
    assert renamed.crc != toc.crc
    assert toc.item_payload(2) == b"\x02\x02\x00\x07pm\x00vbat\x00"  # no padding after the NUL
    assert toc.item_payload(3) is None
    with pytest.raises(ValueError, match="24 bytes"):
        Toc([TocSpec("averyveryverylonggroup", "andalongname", LOG_FLOAT, lambda: 0.0)], "log")


def make_blocks():
    values = {"a": 1.5, "b": 300.0, "c": 7.0}
    specs = [TocSpec("g", name, LOG_FLOAT, (lambda n=name: values[n])) for name in values]
    specs += [TocSpec("big", f"v{i}", LOG_FLOAT, lambda: 0.0) for i in range(8)]
    return LogBlocks(Toc(specs, "log")), values


def create(block_id: int, *var_ids: int, fetch: int = LOG_FLOAT) -> bytes:
    return bytes((6, block_id)) + b"".join(struct.pack("<BH", fetch, v) for v in var_ids)


def test_log_block_lifecycle_and_error_codes():
    logs, _values = make_blocks()
    assert logs.control(b"\x05", 0) == b"\x05\x00\x00"  # RESET: exactly 3 bytes
    assert logs.control(create(1, 0, 1), 0) == b"\x06\x01\x00"
    assert logs.control(create(1, 2), 0) == bytes((6, 1, EEXIST))
    assert logs.control(create(2, 99), 0) == bytes((6, 2, ENOENT))  # unknown variable
    assert logs.control(create(3, *range(3, 10)), 0) == bytes((6, 3, E2BIG))  # 28 bytes > 26
    assert logs.control(bytes((7, 9, LOG_FLOAT, 0, 0)), 0) == bytes((7, 9, ENOENT))  # append: no block
    assert logs.control(bytes((3, 1, 1)), 0) == b"\x03\x01\x00"  # start at 10 ms
    assert logs.control(bytes((3, 8, 1)), 0) == bytes((3, 8, ENOENT))
    assert logs.control(bytes((0, 1)), 0) == bytes((0, 1, ENOEXEC))  # V1 create is not supported
    packets = logs.due(0)
    assert len(packets) == 1
    block_id, ts_lo, ts_mid, ts_hi = packets[0][:4]
    assert block_id == 1 and (ts_lo, ts_mid, ts_hi) == (0, 0, 0)
    assert struct.unpack("<ff", packets[0][4:]) == (1.5, 300.0)
    assert logs.due(5) == [] and len(logs.due(10)) == 1 and len(logs.due(20)) == 1
    assert logs.control(bytes((4, 1)), 25) == b"\x04\x01\x00"  # stop keeps the block
    assert logs.due(30) == []
    assert logs.control(bytes((2, 1)), 30) == b"\x02\x01\x00"
    assert logs.control(bytes((2, 1)), 30) == bytes((2, 1, ENOENT))
    for i in range(16):
        assert logs.control(create(10 + i, 0), 0)[2] == 0
    assert logs.control(create(40, 0), 0) == bytes((6, 40, ENOMEM))  # 16 blocks at most


def test_log_values_are_cast_like_the_firmware():
    assert pack_value(300.7, LOG_UINT8) == bytes((300 & 0xFF,))  # truncation, low byte
    assert pack_value(-1.9, LOG_UINT16) == struct.pack("<H", 0xFFFF)  # -1 wraps
    assert pack_value(1e6, 8) == struct.pack("<e", 65504.0)  # FP16 saturates
    assert math.isnan(struct.unpack("<f", pack_value(math.nan, LOG_FLOAT))[0])


def rpyt(roll: float, pitch: float, yaw: float, thrust: int) -> bytes:
    return struct.pack("<fffH", roll, pitch, yaw, thrust)


def test_thrust_lock_until_a_zero_thrust_setpoint_and_legacy_signs():
    c = Commander()
    assert c.rpyt(rpyt(0, 0, 0, 40000), 0)
    assert c.active.thrust == 0.0 and c.thrust_locked  # ignored until unlocked
    c.rpyt(rpyt(0, 0, 0, 0), 10)
    assert not c.thrust_locked
    c.rpyt(rpyt(5.0, -3.0, 30.0, 40000), 20)
    sp = c.active
    assert sp.thrust == 40000.0 and sp.roll_deg == 5.0
    assert sp.pitch_deg == -3.0  # cflib already negated pitch; the firmware keeps it
    assert sp.yaw_rate_dps == -30.0  # the firmware negates the legacy yaw rate
    c.rpyt(rpyt(0, 0, 0, 500), 30)
    assert c.active.thrust == 0.0  # below MIN_THRUST
    c.rpyt(rpyt(0, 0, 0, 65000), 40)
    assert c.active.thrust == 60000.0  # clamped to MAX_THRUST


def test_commander_priorities_notify_stop_and_bad_setpoints():
    c = Commander()
    c.rpyt(rpyt(0, 0, 0, 0), 0)
    assert c.priority == PRIORITY_CRTP
    assert not c.high_level_idle(5)  # lower priority than the streaming client
    c.meta(bytes((0, 0, 0, 0, 0)), 10)
    assert c.priority == PRIORITY_LOWEST
    assert c.high_level_idle(20) and c.age_ms(25) == 5
    assert not c.rpyt(rpyt(math.nan, 0, 0, 1000), 30)
    assert not c.rpyt(rpyt(0, math.inf, 0, 1000), 30)
    assert c.rejected_non_finite == 2
    assert not c.rpyt(b"\x00" * 13, 30) and c.rejected_malformed == 1
    assert c.generic(b"\x00", 40) and c.active.is_stop


def test_supervisor_watchdog_levels_out_then_locks():
    s = Supervisor()
    t = 0
    for _ in range(3):
        s.update(t, 0, False, (0.0, 0.0, 1.0))
        t += 40
    assert s.state is FlightState.READY_TO_FLY and s.info_bits() == 0x020E
    s.update(t, 0, True, (0.0, 0.0, 1.0))
    assert s.state is FlightState.FLYING
    s.update(t + 40, 520, True, (0.0, 0.0, 1.0))
    assert s.state is FlightState.WARNING_LEVEL_OUT
    s.update(t + 80, 100, True, (0.0, 0.0, 1.0))
    assert s.state is FlightState.FLYING  # setpoints resumed
    s.update(t + 120, 600, True, (0.0, 0.0, 1.0))
    s.update(t + 160, 2040, True, (0.0, 0.0, 1.0))
    s.update(t + 200, 2080, True, (0.0, 0.0, 1.0))
    assert s.state is FlightState.LOCKED and s.locked
    s.update(t + 10000, 0, True, (0.0, 0.0, 1.0))
    assert s.state is FlightState.LOCKED  # only a reboot leaves Locked


def test_supervisor_tumble_crash_and_recovery():
    s = Supervisor()
    for k in range(3):
        s.update(40 * k, 0, False, (0.0, 0.0, 1.0))
    s.update(120, 0, True, (0.0, 0.0, 1.0))
    t = 160
    while s.state is FlightState.FLYING and t < 2000:
        s.update(t, 0, True, (0.0, 0.0, -0.9))  # upside down
        t += 40
    assert s.state is FlightState.CRASHED and 100 < t - 160 <= 240
    assert not s.recover(t)  # still upside down
    s.update(t + 40, 0, False, (0.0, 0.0, 1.0))
    assert s.recover(t + 80)
