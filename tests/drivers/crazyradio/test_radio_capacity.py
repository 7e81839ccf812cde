"""The radio capacity figures and the shared-radio model (drivers/crazyradio/radio_capacity.py)."""

from __future__ import annotations

import itertools
import math

import pytest

from groundstation.drivers.crazyradio.radio_capacity import (
    INLINE,
    LEGACY,
    PROFILES,
    LinkDemand,
    RadioProfile,
    radio_load,
)

STATION = LinkDemand.of(100.0, 50.0, [10, 10, 100])   # the station's rates and log blocks


def test_a_station_link_needs_the_larger_of_its_uplink_and_its_downlink():
    assert STATION.uplink_pps == pytest.approx(100 + 50 + 10)
    assert STATION.downlink_pps == pytest.approx(100 + 100 + 10 + 10)
    assert STATION.packets_per_s == pytest.approx(220.0)
    quiet = LinkDemand.of(100.0, 0.0, [100])           # the uplink dominates now
    assert quiet.packets_per_s == pytest.approx(110.0)


def test_the_profiles_reproduce_the_measured_saturated_round_trips():
    # inline (crazyradio2-firmware#23): 3 / 5.7 / 8 ms for 1 / 2 / 3 CFs; legacy (PR #25): ~30 ms for 2
    for profile, links, measured in ((INLINE, 1, 3.0), (INLINE, 2, 5.7), (INLINE, 3, 8.0), (LEGACY, 2, 30.0)):
        saturated = profile.base_rtt_ms + 1e3 * profile.max_wait_s(links)
        assert saturated == pytest.approx(measured, rel=0.3), (profile.name, links)
    assert INLINE.capacity_pps(3) == pytest.approx(1368, rel=0.01)
    assert LEGACY.capacity_pps(2) / 2 == pytest.approx(100.0)
    assert set(PROFILES) == {"legacy", "inline"}


def test_one_drone_fits_a_legacy_radio_and_two_do_not():
    one = radio_load(LEGACY, [STATION])
    assert not one.over_capacity and not one.crowded
    assert one.utilisation == pytest.approx(220 / 400)
    assert one.loss == 0.0 and one.shares[0].setpoint_hz == pytest.approx(100.0)
    two = radio_load(LEGACY, [STATION, STATION])
    assert two.over_capacity
    assert two.utilisation == pytest.approx(440 / 200)
    assert two.loss == pytest.approx(1 - 200 / 440)
    # each link gets 100 transactions: its 160 uplink packets are cut to 100, setpoints with them
    assert two.shares[0].setpoint_hz == pytest.approx(100 * 100 / 160)
    assert "2 drones × 220 pk/s = 440 pk/s of its 200 pk/s (legacy protocol)" in two.describe()
    assert "setpoints at 62 Hz" in two.describe()


def test_latency_grows_as_the_radio_fills_and_is_bounded_when_full():
    """A client that sends only what it has: the M/D/1 wait, bounded by the queues."""
    rtts = [radio_load(INLINE, [STATION] * n, polling=False).rtt_ms for n in range(1, 9)]
    assert all(b >= a for a, b in itertools.pairwise(rtts))
    assert rtts[0] == pytest.approx(INLINE.base_rtt_ms, abs=0.3)      # idle-ish: two transactions
    full = radio_load(INLINE, [STATION] * 8, polling=False)
    assert full.over_capacity
    assert full.wait_ms == pytest.approx(1e3 * INLINE.max_wait_s(8))
    # M/D/1 below capacity: rho / (2 C (1 - rho))
    five = radio_load(INLINE, [STATION] * 5, polling=False)
    rho = 1100 / 1370
    assert five.wait_ms == pytest.approx(1e3 * rho / (2 * 1370 * (1 - rho)))
    assert 0.75 <= five.utilisation < 1.0 and five.crowded and not five.over_capacity


def test_cflibs_polling_keeps_a_shared_radio_busy_whatever_the_demand():
    """cflib polls after every ack and relaxes only after 10 empty ones: at 220 packets/s a link
    never does, so a packet waits behind the others' polls from the start (the saturated round
    trip: about 10 ms for four drones on an inline radio), while a link of 10 packets/s relaxes."""
    four = radio_load(INLINE, [STATION] * 4)
    assert four.utilisation == pytest.approx(880 / 1370) and not four.over_capacity
    assert four.wait_ms == pytest.approx(1e3 * INLINE.max_wait_s(4))
    assert 8.0 < four.rtt_ms < 12.0
    quiet = LinkDemand.of(10.0, 0.0, [1000])
    assert radio_load(INLINE, [quiet] * 4).rtt_ms == pytest.approx(
        radio_load(INLINE, [quiet] * 4, polling=False).rtt_ms)
    assert radio_load(INLINE, [quiet] * 4).rtt_ms < 2.0


def test_a_full_radio_shares_fairly_and_a_light_link_keeps_what_it_needs():
    light = LinkDemand.of(10.0, 0.0, [1000])            # 20 up, 11 down
    load = radio_load(LEGACY, [STATION, STATION, light])
    assert load.over_capacity
    got = [s.served_pps for s in load.shares]
    assert got[2] == pytest.approx(light.packets_per_s)
    assert got[0] == pytest.approx(got[1]) == pytest.approx((200 - got[2]) / 2)
    assert sum(got) == pytest.approx(200.0)
    assert load.shares[2].loss == 0.0 and load.shares[0].loss > 0.5


def test_a_measured_capacity_replaces_the_figures():
    measured = LEGACY.with_capacity(300.0)
    assert measured.capacity_pps(1) == measured.capacity_pps(4) == 300.0
    assert measured.base_rtt_ms == pytest.approx(2e3 / 300.0)


@pytest.mark.parametrize("bad", [0, -1.0, math.nan, math.inf, True, "400"])
def test_bad_figures_are_refused_with_the_name(bad):
    with pytest.raises(ValueError, match="capacity_single_pps"):
        RadioProfile("x", "x", bad, 100.0, 1.0, 1.0)


def test_bad_demands_are_refused():
    with pytest.raises(ValueError, match="setpoint_hz"):
        LinkDemand(-1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="period"):
        LinkDemand.of(100.0, 0.0, [0])
    with pytest.raises(ValueError, match="at least one"):
        radio_load(LEGACY, [])
    with pytest.raises(ValueError, match="links"):
        LEGACY.capacity_pps(0)
