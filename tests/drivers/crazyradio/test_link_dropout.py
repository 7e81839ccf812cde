"""Issue 18, items 1, 5, 6 and 7 (link level): a link cflib closes after a dropout is reopened at
once, the flight state machine is told, the connect reports progress and says how to fill the TOC
cache, the onboard Kalman estimator is set up echo-confirmed (or the start stops), and the link's
health carries cflib's ping counts and radio statistics.

The link tests talk to the simulated firmware over real UDP on 127.0.0.1 (stock cflib); the two
flights at the end are real time (marked), one session of two drones: cf1's link is closed for
0.3 s mid-flight, cf2's for good.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time

import pytest

from groundstation.control.math.quaternion import yaw_of_unit
from groundstation.drivers.crazyradio.link import (
    RADIO_ATTEMPT_MAX_S,
    RADIO_ATTEMPT_MIN_S,
    RADIO_RETRIES_BEFORE_DISCONNECT,
    REOPEN_BUDGET_S,
    ConnectTimeoutError,
    CrazyflieLink,
    LinkConfig,
    LinkError,
)
from groundstation.drivers.crazyradio.messages import ImuTelemetry, LinkEvent, LinkHealth, RpytSetpoint
from groundstation.drivers.crazyradio.sim.firmware import SimFirmwareConfig
from groundstation.drivers.crazyradio.sim.server import LinkFaults, SimServer, build_simulation
from groundstation.drivers.crazyradio.sim.supervisor import FlightState as FwState
from groundstation.station.onboard_estimator_setup import (
    EXT_QUAT_STD_DEV,
    EstimatorSetupError,
    setup_onboard_estimator,
)

FIRMWARE_WATCHDOG_LEVEL_OUT_S = 0.5   # supervisor.c COMMANDER_WDT_TIMEOUT_STABILIZE


class Sim:
    def __init__(self, firmware: SimFirmwareConfig | None = None, n: int = 1) -> None:
        self.world, self.firmwares = build_simulation(n, firmware=firmware)
        self.server = SimServer(self.world, self.firmwares, base_port=0).start()

    @property
    def uri(self) -> str:
        return self.server.uris[0]

    @property
    def fw(self):
        return self.firmwares[0]

    def stop(self) -> None:
        self.server.stop()
        assert self.server.error is None, f"the simulator failed: {self.server.error!r}"


def wait_for(predicate, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def kinds(messages) -> list[str]:
    return [m.kind for m in messages if isinstance(m, LinkEvent)]


# ---------------------------------------------------------------------------- the retry budget

def test_the_radio_retry_budget_fits_the_firmware_watchdog_and_is_handed_to_cflib():
    from cflib.crtp import radiodriver

    n = RADIO_RETRIES_BEFORE_DISCONNECT
    # cflib gives up, the link reopens and the next tick sends, all before the firmware levels out
    assert n * RADIO_ATTEMPT_MAX_S + REOPEN_BUDGET_S + 0.01 <= FIRMWARE_WATCHDOG_LEVEL_OUT_S
    assert n * RADIO_ATTEMPT_MIN_S >= 0.1          # a 100 ms blip does not close the link
    assert LinkConfig().radio_retries_before_disconnect == n
    for bad in (0, 9, 401, True, 50.5):
        with pytest.raises(ValueError, match="radio_retries_before_disconnect"):
            LinkConfig(radio_retries_before_disconnect=bad)
    before = radiodriver._nr_of_retries
    try:
        radiodriver.set_retries_before_disconnect(100)
        link = CrazyflieLink("radio://0/80/2M/E7E7E7E7E7", LinkConfig(cache_dir="", connect_timeout_s=1.0,
                                                                     radio_retries_before_disconnect=77))
        with pytest.raises(LinkError):    # no Crazyradio here: what matters is what cflib was given
            link.connect()
        assert radiodriver._nr_of_retries == 77
    finally:
        radiodriver.set_retries_before_disconnect(before)


# ------------------------------------------------------------- a link cflib closes, reopened at once

def test_a_link_the_driver_closes_is_reopened_and_setpoints_and_telemetry_flow_again(tmp_path):
    sim = Sim()
    got: list = []
    link = CrazyflieLink(sim.uri, LinkConfig(cache_dir=str(tmp_path / "toc")), on_message=got.append)
    try:
        link.connect()
        assert wait_for(lambda: sim.fw.supervisor.state is FwState.READY_TO_FLY, 3.0)
        link.unlock_thrust()
        time.sleep(0.2)
        sim.server.set_faults(0, LinkFaults(closed=True))
        t_closed = time.monotonic()
        end = t_closed + 0.3
        while time.monotonic() < end:          # the station keeps "sending" through the dropout
            if link.is_connected:
                link.send_setpoint(RpytSetpoint(0.0, 0.0, 0.0, 0))
            time.sleep(0.01)
        uptime_closed = sim.fw.uptime_ms
        sim.server.set_faults(0, LinkFaults())
        t_open = time.monotonic()
        assert wait_for(lambda: "reconnected" in kinds(got), 3.0), kinds(got)
        t_back = time.monotonic()
        accepted = sim.fw.commander.accepted
        for _ in range(20):
            link.send_setpoint(RpytSetpoint(0.0, 0.0, 0.0, 0))
            time.sleep(0.01)
        k = kinds(got).index("reconnected")
        assert wait_for(lambda: any(isinstance(m, ImuTelemetry) for m in got[k:]), 2.0)
    finally:
        link.close()
        sim.stop()
    events = kinds(got)
    assert events.index("link_lost") < events.index("reconnected")
    assert events.count("link_lost") == 1 and "link_restored" not in events
    lost = next(m for m in got if isinstance(m, LinkEvent) and m.kind == "link_lost")
    assert "closed" in lost.detail                     # cflib closed it: not a mere silence
    assert sim.server.counters(0).closures == 1
    assert uptime_closed > 0 and sim.fw.uptime_ms > uptime_closed   # the firmware ran on meanwhile
    assert sim.fw.commander.accepted > accepted        # setpoints reach the firmware again
    health = link.health()
    assert health.reconnects == 1 and health.last_reconnect_ms is not None and health.last_reconnect_ms > 0
    print(f"reopened {1e3 * (t_back - t_open):.0f} ms after the port answered again; "
          f"{health.last_reconnect_ms:.0f} ms after cflib closed the link "
          f"({1e3 * (t_back - t_closed):.0f} ms after the dropout began)")


@contextlib.contextmanager
def closed_link(tmp_path, **config):
    """A connected link whose simulated port was then closed, once the link reported it lost:
    (sim, link, the messages it got); closed and stopped afterwards."""
    sim = Sim()
    got: list = []
    link = CrazyflieLink(sim.uri, LinkConfig(cache_dir=str(tmp_path / "toc"), **config),
                         on_message=got.append)
    try:
        link.connect()
        sim.server.set_faults(0, LinkFaults(closed=True))
        link.send_setpoint(RpytSetpoint(0.0, 0.0, 0.0, 0))
        assert wait_for(lambda: "link_lost" in kinds(got), 2.0)
        yield sim, link, got
    finally:
        link.close()
        sim.stop()


def test_a_link_that_cannot_be_reopened_stays_lost_and_keeps_trying(tmp_path):
    with closed_link(tmp_path) as (_, link, got):
        assert wait_for(lambda: link.reconnect_attempts_failed >= 3, 3.0)
        assert not link.is_connected and "reconnected" not in kinds(got)


def test_reopen_attempts_nobody_answers_are_abandoned_and_the_next_one_gets_through(tmp_path):
    """Attempts on an open port that answers nothing (a drone still out of range) are given up
    after a wait that doubles (REOPEN_ATTEMPT_TIMEOUT_S), never waited on for good: once the drone
    answers, the link is back."""
    with closed_link(tmp_path) as (sim, link, got):
        sim.server.set_faults(0, LinkFaults(silent=True))      # the port open, nothing answers
        failed = link.reconnect_attempts_failed
        assert wait_for(lambda: link.reconnect_attempts_failed >= failed + 2, 3.0)
        assert "reconnected" not in kinds(got)
        sim.server.set_faults(0, LinkFaults())
        assert wait_for(lambda: "reconnected" in kinds(got), 3.0), kinds(got)
        assert link.is_connected


def test_reconnect_false_leaves_a_closed_link_closed(tmp_path):
    with closed_link(tmp_path, reconnect=False) as (sim, link, got):
        sim.server.set_faults(0, LinkFaults())
        time.sleep(0.5)
        assert not link.is_connected and "reconnected" not in kinds(got)
        assert link.reconnects == 0 and link.reconnect_attempts_failed == 0


# ----------------------------------------------------------- the station: lost, then back, in order

def test_a_link_lost_and_reopened_within_one_tick_still_shows_the_loss_to_the_state_machine():
    from groundstation.core.pipeline_inputs import LinkChange
    from groundstation.station.realtime_service import RealtimeStation, _LinkLog

    station = type("S", (), {})()
    station._link_up_next_tick = [False]
    station.link_health = [None]
    station.link_log = [_LinkLog("cf1")]
    batch = [LinkEvent("udp://x", 1.0, "link_lost", "closed"),
             LinkEvent("udp://x", 1.004, "reconnected", "link reopened 4 ms after cflib closed it"),
             LinkHealth("udp://x", 1.005, True, 0.0, 1.0, 100.0, 10, 0, pings_sent=3, pings_answered=3)]
    # this tick's state machine sees the loss...
    assert RealtimeStation._link_inputs(station, 0, 1.0, batch) == [LinkChange(False)]
    # ...and the next one the link back
    assert RealtimeStation._link_inputs(station, 0, 1.01, []) == [LinkChange(True)]
    assert station.link_health[0].pings_answered == 3
    log = station.link_log[0].to_dict()
    assert log["losses"] == 1 and log["reconnects"] == 1


def test_the_link_close_fault_of_a_scenario_closes_the_simulated_port():
    from groundstation.config.station_config import FaultConfig, parse_config
    from groundstation.station.sim_backend import SimulatedBackEnd, _FaultInjector, free_udp_port

    cfg = parse_config({"drones": [{"name": "cf1", "uri": "udp://127.0.0.1:19850", "start": [0, 0, 0]}]},
                       "<test>")
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(
        cfg.sim, faults=(FaultConfig("link_close", 1.0, 0.5, "cf1"),)))
    backend = SimulatedBackEnd(cfg, free_udp_port(1), free_udp_port(1))   # its sockets, not started
    backend.motive_started_at = 0.0
    try:
        injector = _FaultInjector(cfg, backend)
        closed = []
        for t in (0.5, 1.0, 1.2, 1.6):
            injector.apply(t, 0.0)
            closed.append(backend.server.faults(0).closed)
    finally:
        backend.server.close()
    assert closed == [False, True, True, False]


# ------------------------------------------------------------------------------ connect progress

def test_a_slow_first_connect_reports_progress_and_a_timeout_says_how_to_fill_the_cache(tmp_path):
    sim = Sim(SimFirmwareConfig(toc_request_delay_ms=12))
    lines: list[str] = []
    try:
        link = CrazyflieLink(sim.uri, LinkConfig(cache_dir=str(tmp_path / "toc"), connect_timeout_s=20.0))
        link.connect(progress=lines.append)
        assert link.toc_cached is False
        link.close()
        partial = [s for s in lines if "log TOC" in s and "/" in s]
        assert partial, lines
        got, total = (int(x) for x in partial[0].split("log TOC ")[1].split(",")[0].split("/"))
        assert 0 < got < total == len(sim.fw.log_toc)          # a line while the TOC came in
        assert "now cached" in lines[-1] and f"{len(sim.fw.param_toc)} parameter values read" in lines[-1]
        again = CrazyflieLink(sim.uri, LinkConfig(cache_dir=str(tmp_path / "toc")))
        again.connect()
        assert again.toc_cached is True
        again.close()
        slow = CrazyflieLink(sim.uri, LinkConfig(cache_dir=str(tmp_path / "other"), connect_timeout_s=0.3))
        with pytest.raises(ConnectTimeoutError) as exc:
            slow.connect()
        slow.close()
    finally:
        sim.stop()
    text = str(exc.value)
    assert "groundstation check" in text and "TOC cache" in text and "connect_timeout_s" in text
    assert "log TOC" in text                    # how far it got


# ---------------------------------------------------------------------- the onboard Kalman estimator

def test_the_kalman_estimator_is_reset_at_the_mocap_yaw_each_write_echo_confirmed(tmp_path):
    sim = Sim(SimFirmwareConfig(estimator=2))
    link = CrazyflieLink(sim.uri, LinkConfig(cache_dir=str(tmp_path / "toc")))
    try:
        link.connect()
        yaw = yaw_of_unit((math.cos(0.6), 0.0, 0.0, math.sin(0.6)))   # 1.2 rad about +z
        done = setup_onboard_estimator(link, "cf1", yaw)
        time.sleep(0.05)
        est_yaw = math.radians(sim.fw.estimate().yaw_deg)
        cflib_reset = link.get_param("kalman.resetEstimation")
    finally:
        link.close()
        sim.stop()
    assert done.applied and abs(done.initial_yaw_rad - 1.2) < 1e-9
    assert abs(sim.fw.ext_quat_std - EXT_QUAT_STD_DEV) < 1e-7
    assert abs(sim.fw.kalman_initial_yaw - 1.2) < 1e-6
    assert abs(est_yaw - 1.2) < 0.05            # the filter restarted at the mocap heading
    assert sim.fw.reset_estimation == 0 and cflib_reset == "0"


def test_the_complementary_estimator_is_left_alone(tmp_path):
    sim = Sim(SimFirmwareConfig(estimator=1))
    link = CrazyflieLink(sim.uri, LinkConfig(cache_dir=str(tmp_path / "toc")))
    try:
        link.connect()
        done = setup_onboard_estimator(link, "cf1", 1.0)
    finally:
        link.close()
        sim.stop()
    assert not done.applied and sim.fw.ext_quat_std == pytest.approx(4.5e-3)


@pytest.mark.parametrize("how, param", [("silent", "kalman.initialYaw"), ("other", "locSrv.extQuatStdDev"),
                                        ("read_only", "kalman.resetEstimation"),
                                        ("missing", "kalman.initialYaw")])
def test_a_firmware_that_refuses_a_setup_parameter_gives_one_no_go_line(tmp_path, how, param):
    sim = Sim(SimFirmwareConfig(estimator=2, param_refusals=((param, how),)))
    link = CrazyflieLink(sim.uri, LinkConfig(cache_dir=str(tmp_path / "toc"), connect_timeout_s=30.0))
    try:
        link.connect()
        with pytest.raises(EstimatorSetupError) as exc:
            # the echo of every write the firmware does accept must come within the timeout, on a
            # busy machine too (the silent one waits it out: 2 s, not 0.3)
            setup_onboard_estimator(link, "cf1", 0.3, timeout_s=2.0)
    finally:
        link.close()
        sim.stop()
    text = str(exc.value)
    assert "\n" not in text and text.startswith("cf1: ") and param in text
    assert "does not take off" in text


@pytest.mark.realtime  # a real-time station over loopback: alone in phase 2, as the other starts
def test_the_station_does_not_start_on_a_firmware_that_refuses_the_setup(tmp_path):
    """The real-time station's start (fly and sim alike): the refusal ends it before any take-off."""
    import asyncio

    from groundstation.config.station_config import parse_config
    from groundstation.planning.mpc.fleet_planner import InlinePlanner
    from groundstation.planning.scene.agent_board import AgentBoard
    from groundstation.station.realtime_service import RealtimeStation
    from groundstation.station.sim_backend import SimulatedBackEnd, free_udp_port, simulated_thrust_maps

    cfg = parse_config({"drones": [{"name": "cf1", "uri": "udp://127.0.0.1:19850", "start": [0, 0, 0]}],
                        "api": {"enabled": False}, "station": {"planner_process": False}}, "<test>")
    firmware = SimFirmwareConfig(estimator=2, param_refusals=(("kalman.initialYaw", "other"),))
    backend = SimulatedBackEnd(cfg, free_udp_port(1), free_udp_port(2), firmware_configs=(firmware,))
    backend.start()
    try:
        station = RealtimeStation(dataclasses.replace(cfg, drones=tuple(
            dataclasses.replace(d, uri=u) for d, u in zip(cfg.drones, backend.uris, strict=True))),
            backend.uris, backend.natnet_port, thrust_maps=simulated_thrust_maps(cfg),
            planner=InlinePlanner(AgentBoard()))
        station.connect_progress = None
        with pytest.raises(EstimatorSetupError, match=r"kalman\.initialYaw"):
            asyncio.run(asyncio.wait_for(station.run(5.0), 30.0))
        fw = backend.firmwares[0]
        # not one setpoint from the station, not even the thrust unlock (cflib's close sends a zero)
        assert station.links[0].link.setpoints_sent == 0 and station.records[0].setpoints_sent == 0
        assert not fw.supervisor.is_flying and backend.world.state(0).position[2] < 0.01
    finally:
        backend.stop()


def test_the_simulated_firmware_clears_reset_estimation_without_telling_and_resets_at_initial_yaw():
    import struct

    from groundstation.drivers.crazyradio.crtp import Port, decode, encode

    world, (fw,) = build_simulation(1, firmware=SimFirmwareConfig(estimator=2))
    ids = {e.complete_name: e.ident for e in fw.param_toc.entries}
    fw.handle(encode(Port.PARAM, 2, struct.pack("<Hf", ids["kalman.initialYaw"], -2.0)))
    write = encode(Port.PARAM, 2, struct.pack("<HB", ids["kalman.resetEstimation"], 1))
    echo = [decode(d) for d in fw.handle(write)]
    assert [(p.port, p.channel, bytes(p.data)) for p in echo] == [
        (Port.PARAM, 2, struct.pack("<HB", ids["kalman.resetEstimation"], 1))]   # echoes what was written
    out = []
    for _ in range(5):
        out += fw.tick()
        world.step(1)
    assert fw.reset_estimation == 0
    assert not any(decode(d).port == Port.PARAM for d in out)          # no VALUE_UPDATED
    assert abs(math.radians(fw.estimate().yaw_deg) - (-2.0)) < 1e-3


# -------------------------------------------------------------------------------- link statistics

def test_link_health_carries_ping_counts_and_the_radio_statistics_where_reported(tmp_path):
    link = CrazyflieLink("udp://127.0.0.1:9", LinkConfig())
    h = link.health()
    assert h.pings_sent == h.pings_answered == 0 and h.latency_ms == 0.0   # no answer, nothing to trust
    assert h.link_quality is None and h.uplink_rssi_dbm is None and h.uplink_congestion is None
    link._on_link_quality(87.5)
    link._on_rssi(42.0)
    link._on_congestion(0.25)
    h = link.health()
    assert (h.link_quality, h.uplink_rssi_dbm, h.uplink_congestion) == (87.5, -42.0, 0.25)
    sim = Sim()
    udp = CrazyflieLink(sim.uri, LinkConfig(cache_dir=str(tmp_path / "toc")))
    try:
        udp.connect()
        assert wait_for(lambda: udp.health().pings_answered >= 3, 3.0)
        h = udp.health()
    finally:
        udp.close()
        sim.stop()
    assert h.pings_sent >= h.pings_answered >= 3 and h.latency_ms > 0.0
    assert h.link_quality is None            # cflib's UDP driver reports none


# ---------------------------------------------------------------- real-time: the drone flies on, or not

@pytest.mark.realtime
def test_a_link_closed_mid_flight_reconnects_and_flies_on_and_one_closed_for_good_is_known_lost():
    from realtime_runs import skip_if_lagged

    from groundstation.config.station_config import FaultConfig, parse_config
    from groundstation.station.sim_backend import run_realtime_sim

    # a short take-off (0.4 m, done by ~1.6 s), the links closed at 2.5 s, the session over at
    # 5 s: what is under test is cflib's reopen and the station's link states, not the flight
    cfg = parse_config({
        "mission": {"takeoff_height_m": 0.4, "takeoff_speed_mps": 0.6, "landing_speed_mps": 0.5,
                    "hover_before_s": 0.2},
        "drones": [{"name": "cf1", "uri": "udp://127.0.0.1:19850", "start": [0.0, 0.0, 0.0],
                    "trajectory": {"kind": "hover", "duration_s": 30.0}},
                   {"name": "cf2", "uri": "udp://127.0.0.1:19851", "start": [1.0, 0.0, 0.0],
                    "trajectory": {"kind": "hover", "duration_s": 30.0}}],
        "sim": {"duration_s": 30.0}, "api": {"enabled": False},
    }, "<test>", name="link-close")
    close_at, short = 2.5, 0.3
    faults = (FaultConfig("link_close", close_at, short, "cf1"),
              FaultConfig("link_close", close_at, 1e6, "cf2"))
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, faults=faults))
    summary = run_realtime_sim(cfg, "link-close", 5.0)
    skip_if_lagged(summary)
    events = {name: [e for e in summary["events"] if e["drone"] == name] for name in ("cf1", "cf2")}
    one, two = summary["drones"]["cf1"], summary["drones"]["cf2"]
    # cf1: lost while flying, back (reopened), held airborne, then landed at the session's end
    states = [(e["from"], e["to"]) for e in events["cf1"]]
    k = states.index(next(s for s in states if s[1] == "link_lost"))
    assert states[k][0] in ("mission", "hold", "takeoff")
    assert states[k + 1] == ("link_lost", "hold")
    assert one["link"]["reconnects"] == 1 and one["link"]["up_at_end"] and one["final_state"] == "landed"
    back = one["link"]["reconnected_at"][0]
    # cf2: lost while flying and never back: link_lost to the end, never "flying" again, and said so
    after = [e["to"] for e in events["cf2"] if e["t"] >= close_at]
    assert after == ["link_lost"]
    assert two["final_state"] == "link_lost" and not two["link"]["up_at_end"]
    assert "never came back" in two["link"]["never_back"]
    print(f"cf1 reopened at t = {back:.3f} s: {1e3 * (back - close_at - short):.0f} ms after its port "
          f"answered again, {one['link']['reconnect_ms']} ms after cflib closed it "
          f"(lost at t = {one['link']['lost_at'][0]:.3f} s); cf2 {two['link']['reconnect_attempts_failed']} "
          f"reopen attempts failed")


def test_close_racing_a_reopen_that_has_not_started_yet_does_not_raise():
    """close() found a reopen thread created but not yet started (the reopen requested as the link
    closed): Thread.join raised "cannot join thread before it is started" out of close()."""
    import threading

    link = CrazyflieLink("udp://127.0.0.1:9", LinkConfig(cache_dir=""))
    link._reopen_thread = threading.Thread(target=lambda: None)        # created, never started
    link._thread = threading.Thread(target=lambda: None)
    link.close()                                                       # must not raise
    assert link._thread is None
