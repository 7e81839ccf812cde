"""The judgments behind ``groundstation check``'s rows, from measured values alone (no back end):
the up axis (the two readings of one Motive stream), the radio link (pings, link statistics), the
firmware build, the onboard estimator's parameters and the NatNet stream's version."""

from __future__ import annotations

import math
from dataclasses import replace
from types import SimpleNamespace

import pytest

from groundstation.cli.preflight_check import (
    KALMAN_SETUP_PARAMETERS,
    MAX_LINK_LATENCY_MS,
    MIN_LINK_QUALITY,
    MIN_UPLINK_RSSI_DBM,
    firmware_build_judgment,
    natnet_stream_judgment,
    onboard_estimator_judgment,
    radio_link_judgment,
    tilt_deg,
    up_axis_judgment,
)
from groundstation.control.math.quaternion import from_euler_zyx
from groundstation.drivers.crazyradio.messages import LinkHealth
from groundstation.drivers.optitrack_natnet.axes import AxisConvention

PIVOT_M = 0.04   # the rigid body's pivot above the floor, a Crazyflie standing on it


def _seen(truth_xyz, truth_q, motive: str, station: str):
    """What the station reads, through ``station``'s up axis, of a drone whose world pose is
    ``truth`` when Motive streams ``motive`` up."""
    raw_p = AxisConvention(motive).position_from_world(tuple(truth_xyz))
    raw_q = AxisConvention(motive).quaternion_from_world(tuple(truth_q))
    conv = AxisConvention(station)
    return conv.position_to_world(raw_p), conv.quaternion_to_world(raw_q)


def _level(yaw_deg: float = 0.0, pitch_deg: float = 0.0):
    return tuple(float(v) for v in from_euler_zyx(0.0, math.radians(pitch_deg), math.radians(yaw_deg)))


def _judge(x: float, y: float, motive: str, station: str, onboard_tilt: float | None = None, **attitude):
    """The up-axis judgment of a drone standing at its start (x, y, 0) with ``attitude``."""
    seen = _seen((x, y, PIVOT_M), _level(**attitude), motive, station)
    return up_axis_judgment(station, *seen, (x, y, 0.0), onboard_tilt)


@pytest.mark.parametrize("motive,station", [("z", "z"), ("y", "y"), ("y", "z"), ("z", "y")])
def test_a_drone_on_y_0_facing_x_is_ambiguous_whichever_axis_motive_streams(motive, station):
    j = _judge(0.6, 0.0, motive, station)
    assert not j.go and j.value.startswith("ambiguous"), j
    assert "off y = 0" in j.need


@pytest.mark.parametrize("motive,station", [("z", "z"), ("y", "z")])
def test_the_origin_is_ambiguous_and_x_0_alone_is_not(motive, station):
    """The conversion is a rotation about x: x is kept, so a start on x = 0 but off y = 0 tells the
    axes apart (a mismatch is then named), and only the y = 0 line (the origin included) does not."""
    origin = _judge(0.0, 0.0, motive, station)
    assert not origin.go and origin.value.startswith("ambiguous")
    on_x0 = _judge(0.0, 0.6, motive, station)
    assert on_x0.go == (motive == station), on_x0
    if motive != station:
        assert on_x0.value.startswith(f"Motive streams {motive.upper()} up")


@pytest.mark.parametrize("motive,station", [("z", "z"), ("y", "z"), ("z", "y")])
def test_moved_off_y_0_the_axes_are_told_apart(motive, station):
    j = _judge(0.6, 0.3, motive, station)
    assert j.go == (motive == station), j
    assert "ambiguous" not in j.value


def test_the_wrong_axis_reads_a_level_yawed_drone_as_pitched_and_its_yaw_as_0():
    """What a level drone looks like through the wrong up axis (docs/hardware.md §3.2): facing +x,
    level (the identity maps to the identity); turned by ψ, pitched by ±ψ with yaw 0."""
    for motive, station, sign in (("z", "y", -1.0), ("y", "z", 1.0)):
        _, q = _seen((0.6, 0.0, PIVOT_M), _level(yaw_deg=30.0), motive, station)
        roll, pitch, yaw = (math.degrees(v) for v in _euler(q))
        assert roll == pytest.approx(0.0, abs=1e-9) and yaw == pytest.approx(0.0, abs=1e-9)
        assert pitch == pytest.approx(sign * 30.0)
        _, q0 = _seen((0.6, 0.0, PIVOT_M), _level(), motive, station)
        assert tilt_deg(q0) == pytest.approx(0.0, abs=1e-6)


def _euler(q):
    from groundstation.control.math.quaternion import to_euler_zyx
    return tuple(float(v) for v in to_euler_zyx(q))


@pytest.mark.parametrize("motive", ["z", "y"])
def test_on_y_0_the_tilt_tells_a_turned_or_pitched_drone(motive):
    station = "z"
    # turned 30° on the floor, level (onboard attitude unknown: taken as level)
    turned = _judge(0.6, 0.0, motive, station, yaw_deg=30.0)
    # pitched 25° nose up by hand, and the onboard estimator says so
    pitched = _judge(0.6, 0.0, motive, station, onboard_tilt=25.0, pitch_deg=-25.0)
    for j in (turned, pitched):
        assert "ambiguous" not in j.value, j
        assert j.go == (motive == station), j
    # turned only 10°: too little to tell, still a no-go
    slight = _judge(0.6, 0.0, motive, station, yaw_deg=10.0)
    assert not slight.go and slight.value.startswith("ambiguous")


def test_a_stream_that_puts_the_drone_nowhere_near_its_start_is_no_go():
    j = up_axis_judgment("z", (1.5, 1.5, PIVOT_M), _level(), (0.6, 0.3, 0.0))
    assert not j.go and j.value.startswith("neither axis")


def _health(**kw) -> LinkHealth:
    base = LinkHealth("udp://127.0.0.1:19850", 0.0, True, 0.0, 0.4, 100.0, 0, 0)
    fields = set(LinkHealth.__dataclass_fields__)
    known = {k: v for k, v in kw.items() if k in fields}
    extra = {k: v for k, v in kw.items() if k not in fields}
    h = replace(base, **known)
    # the counters and statistics helper A adds to LinkHealth, read the same way before they land
    return SimpleNamespace(**{**{f: getattr(h, f) for f in fields}, **extra}) if extra else h


def test_no_ping_answered_is_no_go_even_with_a_perfect_loss_figure():
    j = radio_link_judgment(_health(latency_ms=0.0, pings_sent=30, pings_answered=0), 3.0)
    assert not j.go
    assert j.value.startswith("no ping answered in the window (30 sent)")
    # the same without the ping counters: cflib's latency 0 is "never measured"
    old = radio_link_judgment(_health(latency_ms=0.0), 3.0)
    assert not old.go and old.value.startswith("no ping answered")


def test_answered_pings_over_udp_are_go_and_say_the_statistics_are_not_reported():
    j = radio_link_judgment(_health(latency_ms=0.4, pings_sent=30, pings_answered=30), 3.0)
    assert j.go, j
    assert "30/30 pings answered" in j.value
    assert "link quality, RSSI, congestion not reported over udp" in j.value


def test_a_slow_lossy_link_names_each_problem():
    j = radio_link_judgment(_health(latency_ms=MAX_LINK_LATENCY_MS + 5.0, packet_loss=0.2,
                                    pings_sent=30, pings_answered=12), 3.0)
    assert not j.go
    problems = j.value.split(" | ")[0]
    assert "loss 20.0 %" in problems and "latency 30.0 ms" in problems


@pytest.mark.parametrize("stat,value,go", [
    ("link_quality", MIN_LINK_QUALITY, True), ("link_quality", 80.0, False),
    ("uplink_rssi_dbm", MIN_UPLINK_RSSI_DBM, True), ("uplink_rssi_dbm", -82.0, False),
    ("uplink_congestion", 0.5, True), ("uplink_congestion", 0.97, False),
])
def test_radio_statistics_are_judged_where_reported(stat, value, go):
    good = {"link_quality": 100.0, "uplink_rssi_dbm": -45.0, "uplink_congestion": 0.2}
    h = _health(uri="radio://0/80/2M/E7E7E7E701", latency_ms=3.0, pings_sent=30, pings_answered=30,
                **{**good, stat: value})
    j = radio_link_judgment(h, 3.0)
    assert j.go == go, j
    assert "not reported" not in j.value


def test_the_firmware_build_reported_by_the_simulator_must_match_the_declared_one():
    assert firmware_build_judgment("release", True, {}).go
    assert firmware_build_judgment("uncompensated", False, {}).go
    bad = firmware_build_judgment("release", False, {})
    assert not bad.go and "sim.batComp = 0" in bad.value and "'uncompensated'" in bad.value
    assert not firmware_build_judgment("uncompensated", True, {}).go


def test_a_real_firmware_build_is_go_with_its_identity_and_what_to_confirm_by_hand():
    ids = {"firmware.revision0": 0x2A18FC29, "firmware.revision1": 0x1B3C, "firmware.modified": 1}
    j = firmware_build_judgment("release", None, ids)
    assert j.go
    assert "revision 2a18fc291b3c, with local changes" in j.value
    assert "CONFIG_ENABLE_THRUST_BAT_COMPENSATED = y" in j.need
    assert "= n" in firmware_build_judgment("uncompensated", None, ids).need
    assert "revision not reported" in firmware_build_judgment("release", None, {}).value


def test_a_kalman_estimator_needs_the_parameters_the_station_sets():
    everything = onboard_estimator_judgment(2, "2 (Kalman)", lambda name: "rw")
    assert everything.go
    missing = onboard_estimator_judgment(2, "2 (Kalman)",
                                         lambda n: "missing" if n == "kalman.initialYaw" else "rw")
    assert not missing.go and "kalman.initialYaw is not in the TOC" in missing.value
    ro = onboard_estimator_judgment(2, "2 (Kalman)",
                                    lambda n: "ro" if n == "locSrv.extQuatStdDev" else "rw")
    assert not ro.go and "locSrv.extQuatStdDev is read-only" in ro.value
    # the complementary filter ignores the extpose: nothing of the Kalman setup is needed
    asked: list[str] = []
    assert onboard_estimator_judgment(1, "1 (complementary)", lambda n: asked.append(n) or "missing").go
    assert asked == []
    assert not onboard_estimator_judgment(None, "unreadable: ...", lambda n: "rw").go
    assert set(KALMAN_SETUP_PARAMETERS) == {"locSrv.extQuatStdDev", "kalman.initialYaw",
                                            "kalman.resetEstimation"}


def test_a_natnet_version_the_client_cannot_decode_is_one_clear_no_go():
    server = SimpleNamespace(app_name="Motive")
    streaming = SimpleNamespace(stream_version="4.1.0.0", server=server, frames=120, malformed=0)
    assert natnet_stream_judgment(streaming, "192.168.1.10").go
    newer = SimpleNamespace(stream_version=None, server=server, frames=0, malformed=40,
                            unsupported_version="5.0")
    j = natnet_stream_judgment(newer, "192.168.1.10")
    assert not j.go
    assert j.value == "Motive streams NatNet 5.0; this station decodes 3.0-4.2"
    assert "mocap.version" in j.need
