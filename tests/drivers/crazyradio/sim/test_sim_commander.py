"""The simulated firmware's commander on its own: every bad packet refused and counted once, under
its own counter, and the setpoints it keeps (drivers/crazyradio/sim/commander.py)."""

from __future__ import annotations

import dataclasses
import struct

import pytest

from groundstation.drivers.crazyradio.sim.commander import (
    MODE_ABS,
    MODE_DISABLE,
    MODE_VELOCITY,
    PRIORITY_CRTP,
    PRIORITY_DISABLE,
    PRIORITY_LOWEST,
    RPYT_MODE,
    Commander,
    Setpoint,
)


def rpyt(roll: float, pitch: float, yaw: float, thrust: int) -> bytes:
    return struct.pack("<fffH", roll, pitch, yaw, thrust)


def counters(c: Commander) -> tuple[int, int, int, int]:
    return c.accepted, c.rejected_malformed, c.rejected_non_finite, c.ignored_unsupported


def streaming() -> Commander:
    """A commander the ground station streams to: unlocked, CRTP priority, one setpoint accepted."""
    c = Commander()
    assert c.rpyt(rpyt(1.0, 2.0, 3.0, 0), 100)
    assert c.priority == PRIORITY_CRTP and not c.thrust_locked
    return c


def test_boot_state_is_the_null_setpoint_at_time_zero():
    c = Commander()
    assert c.thrust_locked and c.priority == PRIORITY_DISABLE
    assert c.active == Setpoint(0.0, 0.0, 0.0, 0.0, (MODE_DISABLE,) * 6, 0, PRIORITY_DISABLE)
    assert c.age_ms(1234) == 1234  # the watchdog counts from boot until the first setpoint
    assert counters(c) == (0, 0, 0, 0)


def test_an_empty_meta_packet_is_refused_and_counted_without_touching_the_setpoint():
    c = streaming()
    before = c.active
    assert c.meta(b"", 200) is False
    assert counters(c) == (1, 1, 0, 0)
    assert c.active is before and c.priority == PRIORITY_CRTP  # not relaxed to LOWEST


def test_meta_notify_stop_relaxes_the_priority_and_says_so():
    c = streaming()
    assert c.meta(bytes((0, 0, 0, 0, 0)), 200) is True
    assert c.priority == PRIORITY_LOWEST
    assert c.active.thrust == 0.0 and c.active.timestamp_ms == 100  # the setpoint itself is kept
    assert counters(c) == (1, 0, 0, 0)  # a priority change, not a new setpoint
    assert c.meta(b"\x07", 210) is False  # an unknown meta type
    assert counters(c) == (1, 1, 0, 0)


@pytest.mark.parametrize(("send", "expected"), [
    (lambda c: c.rpyt(b"", 200), (1, 1, 0, 0)),
    (lambda c: c.rpyt(rpyt(0, 0, 0, 0) + b"\x00", 200), (1, 1, 0, 0)),
    (lambda c: c.rpyt(rpyt(float("nan"), 0, 0, 0), 200), (1, 0, 1, 0)),
    (lambda c: c.generic(b"", 200), (1, 1, 0, 0)),
    (lambda c: c.generic(b"\x07\x00\x00", 200), (1, 0, 0, 1)),  # a setpoint type it has no controller for
    (lambda c: c.meta(b"", 200), (1, 1, 0, 0)),
], ids=["rpyt-empty", "rpyt-long", "rpyt-nan", "generic-empty", "generic-unsupported", "meta-empty"])
def test_each_bad_packet_is_refused_and_counted_once_under_its_own_counter(send, expected):
    c = streaming()
    before = c.active
    assert send(c) is False
    assert counters(c) == expected
    assert c.active is before
    assert send(c) is False  # and again: one count per packet, still the one setpoint accepted
    assert counters(c) == (1, *(2 * n for n in expected[1:]))


def test_generic_stop_is_a_full_stop_at_crtp_priority():
    c = streaming()
    assert c.generic(b"\x00", 300)
    sp = c.active
    assert (sp.roll_deg, sp.pitch_deg, sp.yaw_rate_dps, sp.thrust) == (0.0, 0.0, 0.0, 0.0)
    assert sp.mode == (MODE_DISABLE,) * 6 and sp.timestamp_ms == 300 and sp.priority == PRIORITY_CRTP
    assert sp.is_stop and c.age_ms(350) == 50


def test_is_stop_needs_every_axis_disabled_and_zero_thrust():
    assert Setpoint().is_stop
    assert not Setpoint(thrust=1000.0).is_stop
    assert not Setpoint(mode=RPYT_MODE).is_stop
    assert not Setpoint(mode=(MODE_VELOCITY,) * 6).is_stop  # a velocity mode is not a stop
    assert not Setpoint(mode=(MODE_ABS,) * 6).is_stop


def test_the_active_setpoint_cannot_be_changed_by_a_reader():
    c = streaming()
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.active.thrust = 40000.0  # type: ignore[misc]


@pytest.mark.parametrize(("raw", "thrust"), [(999, 0.0), (1000, 1000.0), (60000, 60000.0), (60001, 60000.0)])
def test_thrust_below_min_thrust_is_zero_and_above_max_thrust_is_clamped(raw, thrust):
    c = streaming()
    assert c.rpyt(rpyt(0.0, 0.0, 0.0, raw), 200)
    assert c.active.thrust == thrust
