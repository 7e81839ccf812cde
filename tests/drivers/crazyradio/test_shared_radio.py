"""The simulated shared Crazyradio (drivers/crazyradio/sim/shared_radio.py), driven without a clock:
its capacity, the latency and loss as it fills, cflib's polling and retries, the station's
one-slot mailboxes; and the same radio under the UDP server."""

from __future__ import annotations

import socket
import time

import pytest

from groundstation.control.parameter_error import ParameterError
from groundstation.drivers.crazyradio.radio_capacity import PROFILES, LinkDemand, radio_load
from groundstation.drivers.crazyradio.sim.shared_radio import (
    CFLIB_EMPTY_ACKS_BEFORE_RELAX,
    CRTP_TX_QUEUE_SIZE,
    SharedRadio,
    SharedRadioConfig,
)

SETPOINT = bytes([0x30]) + bytes(14)          # commander port 3, RPYT
POSE = bytes([0x61, 8]) + bytes(20)           # localization port 6, generic channel, ext pose
PING = bytes([0xF0, 0])                       # link control echo
LOG = bytes([0x52]) + bytes(20)               # log data
TOC = bytes([0x50, 1])                        # log TOC request (port 5, channel 0)


def fly(links: int, protocol: str = "inline", seconds: float = 4.0, config: SharedRadioConfig | None = None,
        setpoint_hz: int = 100, pose_hz: int = 50, telemetry_hz: int = 200) -> tuple[SharedRadio, list]:
    """``links`` drones as the station flies them (setpoints, poses, pings up; log blocks down), each
    offset a little in phase; returns the radio and what reached each firmware."""
    got: list[list[tuple[bytes, float]]] = [[] for _ in range(links)]
    radio = SharedRadio(protocol, links, lambda i, d, t: got[i].append((d, t)), lambda i, d, t: None,
                        config=config)
    events = []
    for i in range(links):
        ph = i * 0.00037
        for k in range(int(seconds * setpoint_hz)):
            events.append((ph + k / setpoint_hz, 0, i, SETPOINT))
        for k in range(int(seconds * pose_hz)):
            events.append((ph + k / pose_hz + 0.001, 0, i, POSE))
        for k in range(int(seconds * 10)):
            events.append((ph + k * 0.1 + 0.003, 0, i, PING))
        for k in range(int(seconds * telemetry_hz)):
            events.append((ph + k / telemetry_hz + 0.002, 1, i, LOG))
    for t, down, i, p in sorted(events):
        (radio.offer_down if down else radio.offer_up)(i, p, t)
    radio.run_until(seconds)
    return radio, got


def test_under_capacity_every_setpoint_arrives_in_milliseconds():
    radio, _ = fly(3)
    rep = radio.report()
    assert rep["uplink_loss"] == 0.0 and rep["downlink_loss"] == 0.0
    for name, d in rep["drones"].items():
        assert d["setpoint_hz"] == pytest.approx(100.0, abs=1.0), name
        assert d["downlink_carried_per_s"] == pytest.approx(200.0, abs=3.0), name
    # three links in turn at 1370 transactions/s: a packet waits a few transactions, not tens of ms
    assert 0.5 < rep["uplink_wait"]["mean_ms"] < 8.0
    assert rep["capacity_pps"] == pytest.approx(PROFILES["inline"].capacity_pps(3))


def test_over_capacity_each_drone_gets_a_fair_share_and_the_rest_is_lost():
    n = 10
    radio, _ = fly(n, seconds=3.0)
    rep = radio.report()
    model = radio_load(PROFILES["inline"], [LinkDemand(100, 50, 210)] * n)
    assert model.over_capacity
    rates = [d["setpoint_hz"] for d in rep["drones"].values()]
    # the links share the dongle in turn: each gets about C/n transactions, so fewer than 100
    # setpoints/s, the same for all, near the capacity model's figure
    assert max(rates) < 95.0
    assert max(rates) - min(rates) < 0.1 * max(rates)
    assert min(rates) > 0.7 * model.shares[0].setpoint_hz
    assert rep["uplink_loss"] > 0.05
    # the Crazyflies' transmit queues fill and drop telemetry; the telemetry that does arrive is
    # about a full queue late
    assert rep["downlink_loss"] > 0.1
    worst = max(d["downlink_wait"]["mean_ms"] for d in rep["drones"].values())
    assert worst > 1e3 * CRTP_TX_QUEUE_SIZE / (2 * model.capacity_pps / n)


def test_latency_grows_as_the_radio_fills():
    waits = [fly(n, seconds=2.0)[0].report()["uplink_wait"]["mean_ms"] for n in (1, 3, 6)]
    assert waits[0] < waits[1] < waits[2]


def test_legacy_radio_of_two_drones_is_over_capacity():
    rep = fly(2, protocol="legacy", seconds=3.0)[0].report()
    assert rep["capacity_pps"] == pytest.approx(200.0)
    assert all(d["setpoint_hz"] < 60.0 for d in rep["drones"].values())


def test_a_newer_setpoint_replaces_a_waiting_one_but_other_packets_keep_their_order():
    got: list[tuple[int, bytes, float]] = []
    radio = SharedRadio("legacy", 1, lambda i, d, t: got.append((i, d, t)), lambda i, d, t: None)
    radio.set_open(0, True)
    sp1, sp2 = bytes([0x30, 1]), bytes([0x30, 2])
    toc1, toc2 = bytes([0x50, 1]), bytes([0x50, 2])
    # all offered within one transaction (2.5 ms at 400/s): only the first goes with the poll
    # already queued at t = 0 ... which is a null packet, so everything waits
    for t, p in ((0.0001, sp1), (0.0002, toc1), (0.0003, sp2), (0.0004, toc2)):
        radio.offer_up(0, p, t)
    radio.run_until(0.1)
    sent = [d for _, d, _ in got]
    assert sp1 not in sent and sp2 in sent            # superseded, as the station's mailbox does
    assert sent.index(toc1) < sent.index(toc2)         # the others wait in order
    c = radio.counters(0)
    assert (c.up_offered, c.up_carried, c.up_superseded, c.up_dropped) == (4, 3, 1, 0)


def test_an_idle_link_relaxes_to_a_poll_every_10_ms():
    radio = SharedRadio("inline", 1, lambda *a: None, lambda *a: None)
    radio.run_until(1.0)
    # 11 polls at once, then one 10 ms after each ack (cflib: emptyCtr > 10 -> waitTime 0.01)
    tau = PROFILES["inline"].service_time_s(1)
    polls = CFLIB_EMPTY_ACKS_BEFORE_RELAX + 1 + (1.0 - 11 * tau) / (0.01 + tau)
    assert radio.counters(0).transactions == pytest.approx(polls, abs=2)
    radio.set_open(0, False)
    before = radio.counters(0).transactions
    radio.run_until(2.0)
    assert radio.counters(0).transactions <= before + 1   # a closed link is not polled


def test_lost_acks_delay_packets_but_lose_none_and_the_run_is_reproducible():
    cfg = SharedRadioConfig(air_loss=0.6, seed=3)
    a, got_a = fly(2, seconds=1.0, config=cfg, setpoint_hz=20, pose_hz=0, telemetry_hz=20)
    _, got_b = fly(2, seconds=1.0, config=cfg, setpoint_hz=20, pose_hz=0, telemetry_hz=20)
    ca = a.counters(0)
    assert ca.ack_failures > 0                       # 0.6 ** 4 of the transactions get no ack
    assert ca.up_carried == ca.up_offered            # cflib sends the packet again: none lost
    assert got_a == got_b                            # seeded
    clean, _ = fly(2, seconds=1.0, setpoint_hz=20, pose_hz=0, telemetry_hz=20)
    assert a.counters(0).up_wait.total_s > clean.counters(0).up_wait.total_s


@pytest.mark.parametrize("bad", [{"uplink_queue": 0}, {"downlink_queue": 1.5}, {"air_loss": 1.0},
                                 {"air_loss": -0.1}])
def test_bad_settings_are_refused_with_the_value(bad):
    with pytest.raises(ParameterError, match=repr(next(iter(bad.values())))):
        SharedRadioConfig(**bad)


def test_unknown_protocol_is_refused():
    with pytest.raises(ParameterError, match="'fast'"):
        SharedRadio("fast", 2, lambda *a: None, lambda *a: None)


def test_the_udp_server_carries_both_ways_through_the_shared_radio():
    """Two simulated drones on one radio: a ping to each is answered through the radio, counted
    there (real loopback UDP, a fraction of a second)."""
    from groundstation.drivers.crazyradio.sim.server import SimServer, build_simulation

    world, firmwares = build_simulation(3)
    server = SimServer(world, firmwares, base_port=0, radios=[0, 0, None], radio_profiles={0: "legacy"})
    assert set(server.radios) == {0} and len(server.radios[0].links) == 2
    clients = []
    with server:
        for port in (server.drones[0].port, server.drones[1].port):
            c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            c.settimeout(2.0)
            c.connect(("127.0.0.1", port))
            c.send(bytes([0xF0, 0x01, 0x02]))          # link echo
            clients.append(c)
        answers = [c.recv(64) for c in clients]
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and sum(
                server.radios[0].counters(k).up_carried for k in (0, 1)) < 2:
            time.sleep(0.01)
        report = server.radio_report(["cf1", "cf2", "cf3"])
    for c in clients:
        c.close()
    assert [a[1:] for a in answers] == [bytes([0x01, 0x02])] * 2     # the echo came back
    assert set(report) == {"0"} and set(report["0"]["drones"]) == {"cf1", "cf2"}
    assert all(d["uplink_wait"]["max_ms"] > 0.0 for d in report["0"]["drones"].values())
