"""The service in real time against the simulated back end over loopback sockets.

The back end runs in its own process on 127.0.0.1 (simulated firmwares answering CRTP on UDP, the
simulated Motive streaming NatNet); the station flies through stock cflib ``udp://`` links and the
asyncio NatNet client, exactly as in the lab. What is under test here is that real-time path: NatNet
over a socket, cflib's links and their events, the session's clock, a real-time flight's record.
What the drones then do (the descent, the hold, the watchdog's lock, the landing) is flown and
judged in lockstep (tests/e2e/test_sim_flights.py), where it does not depend on this machine.

So the flights are short (a 0.4 m take-off, a few seconds each), three in all, each flown once
for several tests (module-scoped fixtures), and the assertions are on events and states: which
events came, in which order, each after its cause and within a bound that only catches a hang,
and the end states. A real-time flight on a starved machine is a different flight (on 2 cores at a
load of 5 the simulated world fell 0.1-1.1 s behind real time, mocap was lost on both drones at
once during the take-off, and the station rightly failed safe): a flight is judged only when it
says it kept real time (tests/realtime_runs.py: the back end's own lag report and the station's
median tick lateness); the tests of one that did not are skipped saying why, never failed for the
machine's load.
"""

from __future__ import annotations

import numpy as np
import pytest
from realtime_runs import skip_if_lagged
from rrd_read import log_texts, scalar_series

from groundstation.config.station_config import parse_config
from groundstation.core.drone_pipeline import DronePipeline
from groundstation.core.pipeline_inputs import Tick
from groundstation.planning.scene.agent_board import AgentBoard
from groundstation.replay.flight_log import read_flight_log
from groundstation.replay.recorder import FlightRecorder, attach, run_info
from groundstation.replay.replayer import replay
from groundstation.station.lockstep_sim import simulated_thrust_map
from groundstation.station.sim_backend import run_realtime_sim
from groundstation.views.rerun_view import RunView

QUICK = {"takeoff_height_m": 0.4, "takeoff_speed_mps": 0.6, "landing_speed_mps": 0.5, "hover_before_s": 0.3}
"""A short take-off and landing: the real-time path is the same at 0.4 m as at 1 m."""
FAULT_S = 2.5
"""When the faults act [s of run clock]: the drones hover at 0.4 m by then (take-off ends ~1.6 s)."""
HANG_S = 3.0
"""An event this long after its cause is a hang, not a busy machine (a bound, not a timing check)."""


def _config(faults=(), drones=None, natnet_version=None, onboard_estimator="complementary", duration=20.0):
    return parse_config({
        "mission": QUICK,
        "mocap": {} if natnet_version is None else {"version": natnet_version},
        "drones": drones,
        "sim": {"duration_s": duration, "faults": list(faults), "onboard_estimator": onboard_estimator},
        "api": {"command_endpoint": "tcp://127.0.0.1:*", "publish_endpoint": "tcp://127.0.0.1:*"},
    }, "<test>", name="realtime")


def _two(trajectory_1, trajectory_2):
    """cf1 at the origin and cf2 1 m along x, each over its own cflib link (one fault each: two
    real-time flights in one)."""
    return [{"name": "cf1", "uri": "udp://127.0.0.1:19850", "start": [0.0, 0.0, 0.0],
             "trajectory": {**trajectory_1, "position": [0.0, 0.0, 0.4]}},
            {"name": "cf2", "uri": "udp://127.0.0.1:19851", "start": [1.0, 0.0, 0.0],
             "trajectory": {**trajectory_2, "position": [1.0, 0.0, 0.4]}}]


def _first(summary, drone, failsafe, after=0.0):
    """The time [s] of ``drone``'s first ``failsafe`` event at or after ``after``."""
    times = [e["t"] for e in summary["events"]
             if e["drone"] == drone and e["failsafe"] == failsafe and e["t"] >= after]
    assert times, (drone, failsafe, summary["events"])
    return times[0]


def _fly_once(tmp_path, cfg, duration, **kw):
    rrd = tmp_path / "rt.rrd"
    view = RunView(cfg, "save", rrd)
    try:
        summary = run_realtime_sim(cfg, "realtime", duration, observer=view.observe, **kw)
    finally:
        view.close()
    assert summary["backend"]["error"] is None
    assert all(d["tick_errors"] == 0 for d in summary["drones"].values()), summary["drones"]
    return summary, rrd


def _fly(tmp_path_factory, name, cfg, duration, hook_factory=None, **kw):
    """Fly ``cfg`` once and return the flight (with what ``hook_factory``'s station hook collected)
    if it kept real time; else skip its tests, saying why (flying again on a starved machine was
    measured to starve again: at a load of 5 on 2 cores none of three second attempts kept time).
    A failure that is not the machine's (an error, a tick that raised) fails."""
    tmp_path = tmp_path_factory.mktemp(name)
    extra = {} if hook_factory is None else hook_factory(tmp_path)
    hook, close = extra.pop("hook", None), extra.pop("close", None)
    try:
        summary, rrd = _fly_once(tmp_path, cfg, duration, station_hook=hook, **kw)
    finally:
        if close is not None:
            close()
    skip_if_lagged(summary)
    return {"summary": summary, "rrd": rrd, **extra}


# ------------------------------------------------------------------- one clean flight, many checks

SESSION_S = 6.0
"""The session's length [s]: it ends in the middle of the helix (which would fly for 20 s)."""


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """One drone flying a helix that the session's end cuts short, with the station pinning NatNet
    4.2 in unicast (``mocap.version``; the simulated Motive announces 4.1 and switches on
    ``Bitstream,4.2``) and the firmware running its Kalman estimator (the station sets it up over
    cflib), recorded to a Rerun file and to a flight log, and every input the loop handed the
    pipeline kept beside it. OSQP's wall-clock limit is lifted, so that no plan depends on how fast
    this machine was (the replay below compares bit for bit)."""
    helix = {"kind": "helix", "centre": [0.0, 0.0, 0.4], "radius_m": 0.2, "frequency_hz": 0.2,
             "climb_mps": 0.0, "duration_s": 20.0}
    cfg = _config(drones=[{"name": "cf1", "uri": "udp://127.0.0.1:19850", "start": [0.0, 0.0, 0.0],
                           "trajectory": helix}], natnet_version="4.2", onboard_estimator="kalman")

    def hook_factory(tmp_path):
        got = {"log": tmp_path / "rt.mcap", "calls": [], "sent": [], "stations": [], "cfg": cfg}
        recorders = []

        def hook(station):
            got["stations"].append(station)
            info = run_info(cfg, "realtime", "realtime", station.pipelines[0].thrust_map, 1.0)
            recorders.append(FlightRecorder(got["log"], info))
            attach(recorders[0], station.fleet)
            p = station.pipelines[0]
            handle = p.handle

            def spy(msg):
                got["calls"].append(msg)
                out = handle(msg)
                if isinstance(msg, Tick):
                    got["sent"].append(out.setpoint)
                return out

            p.handle = spy

        def close():
            for r in recorders:
                r.close()

        return {**got, "hook": hook, "close": close}

    flight = _fly(tmp_path_factory, "clean", cfg, SESSION_S, hook_factory, planner_time_limit_s=1.0)
    flight["station"] = flight.pop("stations")[0]
    return flight


def test_natnet_4_2_frames_and_model_definitions_are_decoded_over_the_socket(clean):
    from groundstation.drivers.optitrack_natnet.natnet_types import NatNetVersion

    mocap = clean["station"].mocap
    assert mocap.version == NatNetVersion(4, 2) and mocap.health().malformed == 0
    assert mocap.models.rigid_bodies[0].rotation_offset_xyzw == (0.0, 0.0, 0.0, 1.0)
    summary = clean["summary"]
    d = summary["drones"]["cf1"]
    # NatNet at Motive's 120 Hz reached the pipeline, setpoints went out over cflib, telemetry back
    assert 100.0 <= d["mocap_rate_hz"] <= 125.0
    assert d["setpoints"] > 300 and d["radio_loss"] < 0.02


def test_the_session_s_end_lands_the_drone_before_the_link_closes(clean):
    # a 20 s helix in a 6 s session: the link must not close (a zero setpoint, motors stopped by
    # the firmware's watchdog) while the drone is in the air
    summary = clean["summary"]
    d = summary["drones"]["cf1"]
    assert summary["mode"] == "realtime" and d["final_state"] == "landed", summary["events"]
    assert summary["collisions"] == 0
    assert d["failsafes"] == []
    landing = next(e for e in summary["events"] if e["to"] == "landing")
    assert landing["t"] >= SESSION_S and landing["from"] == "mission"
    states = [e["to"] for e in summary["events"]]
    order = [states.index(state) for state in ("takeoff", "mission", "landing", "landed")]
    assert order == sorted(order)
    assert d["rmse_m"] < 0.15


def test_the_onboard_kalman_estimator_is_set_up_over_cflib_before_the_take_off(clean):
    (setup,) = clean["station"].estimator_setups
    assert setup.applied and setup.estimator == 2 and setup.ext_quat_std_dev == 0.05
    assert abs(setup.initial_yaw_rad) < 0.05                # the simulated drone stands at yaw 0


def test_the_real_time_flight_s_rerun_recording_shows_the_flight(clean):
    rrd = clean["rrd"]
    texts = log_texts(rrd)
    assert any("ready → takeoff" in x for x in texts) and any("landing → landed" in x for x in texts)
    z = scalar_series(rrd, "/cf1/plots/position/z")[:, 1]
    assert np.isfinite(z).all()
    assert z.max() > 0.3 and z[-1] < 0.1        # it flew, and it is back on the floor


def test_a_real_time_flight_replays_to_identical_commands(clean):
    # the same calls into a fresh pipeline outside any loop: every setpoint, bit for bit (the
    # real-time pipeline is a function of its inputs, whatever the loop's timing was)
    cfg, sent = clean["cfg"], clean["sent"]
    fresh = DronePipeline(cfg, cfg.drones[0], 0, simulated_thrust_map(), AgentBoard(),
                          planner_time_limit_s=1.0)
    again = [out.setpoint for out in (fresh.handle(msg) for msg in clean["calls"]) if out is not None]
    assert len([s for s in sent if s is not None and s.thrust > 0]) > 300     # it really flew
    assert again == sent
    # and the flight log: the raw NatNet datagrams as received (at Motive's 120 Hz), the loop's
    # timing per tick, and its replay to the same commands
    log = read_flight_log(clean["log"])
    assert log.run_info["mode"] == "realtime" and log.complete
    raw = log.channels["/natnet/raw"]
    poses = log.channels["/cf1/pose"]
    assert raw.messages >= poses.messages > 500
    loop = log.decoded("/loop")
    assert len(loop) == len(log.outputs("cf1")) and all("cf1" in m["tick_ms"] for _, m in loop)
    result = replay(log)
    assert result.compared > 300 and result.mismatched_ticks == 0 and result.max_command_diff == 0.0


# ------------------------------------------------------------------- the link's faults, one flight

HOVER = {"kind": "hover", "duration_s": 8.0}
SILENCE_S = 3.0


@pytest.fixture(scope="module")
def link_faults(tmp_path_factory):
    """cf1: no radio for 3 s from FAULT_S; cf2: the operator's emergency stop at FAULT_S."""
    faults = [{"kind": "radio_silence", "start_s": FAULT_S, "duration_s": SILENCE_S, "drone": "cf1"},
              {"kind": "emergency_stop", "start_s": FAULT_S, "drone": "cf2"}]
    flight = _fly(tmp_path_factory, "link", _config(faults, drones=_two(HOVER, HOVER)), 12.0)
    return flight["summary"], flight["rrd"]


def test_radio_silence_is_cflib_s_link_lost_and_the_firmware_s_watchdog_brings_the_drone_down(link_faults):
    summary, rrd = link_faults
    one = summary["drones"]["cf1"]
    # cflib's link-lost event after its 0.5 s (drivers/crazyradio LinkConfig) of silence
    assert one["failsafes"][0] == "link_lost"
    lost = _first(summary, "cf1", "link_lost", after=FAULT_S)
    assert FAULT_S + 0.4 <= lost <= FAULT_S + HANG_S
    # then the firmware's watchdog (levels out at 0.5 s, locks the motors at 2 s; judged on its
    # clock in lockstep): the drone that was hovering is on the floor before the radio comes back
    z1 = scalar_series(rrd, "/cf1/plots/position/z")
    assert z1[z1[:, 0] < FAULT_S, 1].max() > 0.3
    during = z1[(z1[:, 0] > FAULT_S + SILENCE_S - 0.2) & (z1[:, 0] < FAULT_S + SILENCE_S), 1]
    assert during.size and during.max() < 0.1
    assert any("radio link lost" in x for x in log_texts(rrd))


def test_an_emergency_stop_over_cflib_cuts_the_motors_and_the_drone_stays_down(link_faults):
    summary, rrd = link_faults
    two = summary["drones"]["cf2"]
    assert two["final_state"] == "emergency"
    assert two["failsafes"] == ["emergency_stop"]
    stop = next(e["t"] for e in summary["events"] if e["drone"] == "cf2" and e["to"] == "emergency")
    assert FAULT_S <= stop <= FAULT_S + HANG_S
    z2 = scalar_series(rrd, "/cf2/plots/position/z")
    after = z2[z2[:, 0] > stop + 1.0, 1]
    assert after.size and after.max() < 0.1
    assert any("emergency stop requested" in x for x in log_texts(rrd))


# ------------------------------------------------------------ mocap's and telemetry's faults, one flight

@pytest.fixture(scope="module")
def sensor_faults(tmp_path_factory):
    """cf1: Motive stops sending its body for 1 s at FAULT_S; cf2: its battery sags to 3.1 V then."""
    faults = [{"kind": "mocap_dropout", "start_s": FAULT_S, "duration_s": 1.0, "drone": "cf1"},
              {"kind": "battery_sag", "start_s": FAULT_S, "value": 3.1, "drone": "cf2"}]
    flight = _fly(tmp_path_factory, "sensors", _config(faults, drones=_two(HOVER, HOVER)), 15.0)
    return flight["summary"], flight["rrd"]


def test_a_mocap_dropout_over_natnet_is_mocap_lost_then_back_and_the_drone_lands(sensor_faults):
    summary, rrd = sensor_faults
    one = summary["drones"]["cf1"]
    assert one["final_state"] == "landed"
    # the station declares it lost 0.25 s after the last pose, back with the first pose after
    lost = _first(summary, "cf1", "mocap_lost", after=FAULT_S)
    back = _first(summary, "cf1", "mocap_back", after=lost)
    assert FAULT_S + 0.2 <= lost <= FAULT_S + HANG_S
    assert FAULT_S + 0.9 <= back <= FAULT_S + 1.0 + HANG_S
    assert one["failsafes"][:2] == ["mocap_lost", "mocap_back"]
    texts = log_texts(rrd)
    assert any("mocap lost" in x for x in texts) and any("mocap back" in x for x in texts)


def test_a_battery_sag_in_the_telemetry_over_cflib_lands_the_drone(sensor_faults):
    summary, rrd = sensor_faults
    two = summary["drones"]["cf2"]
    assert two["final_state"] == "landed"
    assert two["failsafes"] == ["battery_low"]
    landing = next(e for e in summary["events"] if e["drone"] == "cf2" and e["to"] == "landing")
    # 1 s below 3.2 V (low_battery_s), the telemetry at 100 Hz over the link
    assert landing["failsafe"] == "battery_low"
    assert FAULT_S + 0.9 <= landing["t"] <= FAULT_S + 1.0 + HANG_S
    assert any("battery low" in x for x in log_texts(rrd))


# ------------------------------------------------------------------------------ no flight at all

def test_a_rigid_body_that_never_appears_stops_the_run_before_any_drone_is_contacted():
    import asyncio
    import dataclasses

    from groundstation.station.realtime_service import RealtimeStation
    from groundstation.station.sim_backend import SimulatedBackEnd, free_udp_port, simulated_thrust_maps

    cfg = _config(drones=[{"name": "cf1", "uri": "udp://127.0.0.1:19850", "start": [0.0, 0.0, 0.0],
                           "trajectory": HOVER}])
    base, natnet = free_udp_port(1), free_udp_port(2)
    backend = SimulatedBackEnd(cfg, base, natnet)          # streams rigid body "cf1"
    ghost = dataclasses.replace(cfg, drones=(dataclasses.replace(cfg.drones[0], rigid_body="ghost"),))
    station = RealtimeStation(ghost, [f"udp://127.0.0.1:{base}"], natnet, "ghost",
                              thrust_maps=simulated_thrust_maps(ghost))
    backend.start()
    try:
        message = r"rigid body 'ghost' \(drone 'cf1'\) not streamed .* streams: cf1"
        with pytest.raises(RuntimeError, match=message):
            asyncio.run(station.run(5.0))
    finally:
        backend.stop()
    assert station.links == []                               # no drone was ever connected
