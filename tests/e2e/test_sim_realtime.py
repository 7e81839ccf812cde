"""The service in real time against the simulated back end over loopback sockets.

The back end runs in its own process on 127.0.0.1 (simulated firmwares answering CRTP on UDP, the
simulated Motive streaming NatNet); the station flies through stock cflib ``udp://`` links and the
asyncio NatNet client, exactly as in the lab. Assertions are on what the flight did (states, errors,
rates, the recording), never on the wall clock's speed: a loaded machine may miss deadlines, which
the summary then reports.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from rrd_read import log_texts, scalar_series

from groundstation.cli.sim_command import backend_lag_warning
from groundstation.config.station_config import parse_config
from groundstation.station.sim_backend import run_realtime_sim
from groundstation.views.rerun_view import RunView

HELIX = {"kind": "helix", "centre": [0.0, 0.0, 0.7], "radius_m": 0.2, "frequency_hz": 0.2,
         "climb_mps": 0.0, "duration_s": 5.0}


def _config(faults=(), trajectory=None, drones=None, obstacles=(), natnet_version=None,
            onboard_estimator="complementary"):
    return parse_config({
        "mission": {"takeoff_height_m": 0.7, "hover_before_s": 0.5},
        "mocap": {} if natnet_version is None else {"version": natnet_version},
        "drones": drones or [{"name": "cf1", "uri": "udp://127.0.0.1:19850", "start": [0.0, 0.0, 0.0],
                              "trajectory": trajectory or HELIX}],
        "obstacles": list(obstacles),
        "sim": {"duration_s": 40.0, "faults": list(faults), "onboard_estimator": onboard_estimator},
        "api": {"command_endpoint": "tcp://127.0.0.1:*", "publish_endpoint": "tcp://127.0.0.1:*"},
    }, "<test>", name="realtime")


def test_one_drone_takeoff_helix_land_over_loopback_sockets_at_natnet_4_2(tmp_path):
    """The helix, with the station pinning NatNet 4.2 in unicast (``mocap.version``; the simulated
    Motive announces 4.1 and switches on ``Bitstream,4.2``): frames and the 4.2 model definitions
    (with the rigid-body rotation offset) decoded as current Motive streams them."""
    from groundstation.drivers.optitrack_natnet.natnet_types import NatNetVersion

    cfg = _config(natnet_version="4.2")
    rrd = tmp_path / "rt.rrd"
    view = RunView(cfg, "save", rrd)
    stations = []
    try:
        summary = run_realtime_sim(cfg, "realtime", 40.0, observer=view.observe, station_hook=stations.append)
    finally:
        view.close()
    mocap = stations[0].mocap
    assert mocap.version == NatNetVersion(4, 2) and mocap.health().malformed == 0
    assert mocap.models.rigid_bodies[0].rotation_offset_xyzw == (0.0, 0.0, 0.0, 1.0)
    assert summary["mode"] == "realtime" and summary["backend"]["error"] is None
    d = summary["drones"]["cf1"]
    assert d["final_state"] == "landed", d
    assert d["failsafes"] == [] and summary["collisions"] == 0
    assert d["rmse_m"] < 0.15
    # NatNet at Motive's 120 Hz reached the pipeline, setpoints went out over cflib
    assert 100.0 <= d["mocap_rate_hz"] <= 125.0
    assert d["setpoints"] > 1500 and d["radio_loss"] < 0.02
    texts = log_texts(rrd)
    assert any("ready → takeoff" in x for x in texts) and any("landing → landed" in x for x in texts)
    z = scalar_series(rrd, "/cf1/plots/position/z")[:, 1]
    assert z.max() > 0.6 and z[-1] < 0.1        # it flew, and it is back on the floor
    assert np.isfinite(z).all()


@pytest.mark.skipif((os.cpu_count() or 1) < 4, reason=(
    "needs 4 cores: on 2 the simulated back end of three drones (physics at 1 kHz, three firmwares "
    "at 500 Hz, Motive) falls 0.24-0.75 s behind real time in every run measured, so the flight "
    "cannot be judged (it was flown and then skipped, 14 s for nothing); the lockstep test of the "
    "same crossing (tests/e2e/test_sim_flights.py) runs everywhere"))
def test_three_drones_cross_an_obstacle_over_loopback_without_collision(tmp_path):
    import math

    # three drones on a circle fly to the opposite side through the ellipsoid at the centre, each
    # over its own cflib udp:// link, all three bodies in one NatNet stream
    # (the paths are not quite symmetric, crossing at different heights: three drones meeting
    # exactly at the centre can hold each other there, a known trait of distributed MPC that
    # real time's timing brings out now and then)
    r, drones = 1.2, []
    for k in range(3):
        a = 2 * math.pi * k / 3 + 0.2 * k
        drones.append({"name": f"cf{k + 1}", "uri": f"udp://127.0.0.1:{19850 + k}",
                       "start": [r * math.cos(a), r * math.sin(a), 0.0],
                       "trajectory": {"kind": "hover", "duration_s": 2.0,
                                      "position": [-r * math.cos(a), -r * math.sin(a), 0.7 + 0.1 * k]}})
    cfg = _config(drones=drones, obstacles=[{"centre": [0.0, 0.0, 0.8], "half_axes": [0.3, 0.3, 0.4]}])
    summary, rrd = _fly(tmp_path, cfg, 45.0)
    backend = summary["backend"]
    warning = backend_lag_warning(backend)
    lost = [e["t"] for e in summary["events"] if e["failsafe"] == "mocap_lost"]
    if not warning and len(lost) >= 3 and max(lost[:3]) - min(lost[:3]) < 0.1:
        # all three bodies vanished from the one NatNet stream at once: the simulated Motive stalled
        warning = f"the simulated Motive stopped streaming all three bodies at t = {min(lost):.2f} s"
    if warning:
        # the simulated world itself fell behind real time (a busy machine: two busy loops on 2
        # cores put it 0.7 s behind; in a clean-clone CI run its NatNet stream stopped for 0.26 s,
        # all three drones descended blind at once). Nothing about the station can be judged from
        # such a flight, so it is skipped, saying what happened, rather than passed or failed.
        outcome = {n: (d["final_state"], d["failsafes"]) for n, d in summary["drones"].items()}
        pytest.skip(f"{warning}. Outcome: collisions {summary['collisions']}, {outcome}")
    assert summary["collisions"] == 0
    for k, (name, d) in enumerate(summary["drones"].items()):
        assert d["final_state"] == "landed" and d["failsafes"] == [], (name, d, backend)
        assert d["min_clearance_obstacle_m"] > 0.0 and d["min_clearance_drone_m"] > 0.0
        assert 100.0 <= d["mocap_rate_hz"] <= 125.0 and d["radio_loss"] < 0.02
        # it really crossed: it ended on the far side of the obstacle from where it started
        a = 2 * math.pi * k / 3 + 0.2 * k
        x = scalar_series(rrd, f"/{name}/plots/position/x")[:, 1]
        y = scalar_series(rrd, f"/{name}/plots/position/y")[:, 1]
        assert x[-1] * math.cos(a) + y[-1] * math.sin(a) < -0.9
    texts = log_texts(rrd)
    assert sum("landing → landed" in x for x in texts) == 3


def _fly(tmp_path, cfg, duration=40.0):
    rrd = tmp_path / "rt.rrd"
    view = RunView(cfg, "save", rrd)
    try:
        summary = run_realtime_sim(cfg, "realtime", duration, observer=view.observe)
    finally:
        view.close()
    assert summary["backend"]["error"] is None
    assert all(d["tick_errors"] == 0 for d in summary["drones"].values()), summary["drones"]
    return summary, rrd


HOVER = {"kind": "hover", "duration_s": 6.0}


def _two(trajectory_1, trajectory_2):
    """cf1 at the origin and cf2 1 m along x, each over its own cflib link (one fault each: two
    real-time flights in one, as the suite's budget wants)."""
    return [{"name": "cf1", "uri": "udp://127.0.0.1:19850", "start": [0.0, 0.0, 0.0],
             "trajectory": {**trajectory_1, "position": [0.0, 0.0, 0.7]}},
            {"name": "cf2", "uri": "udp://127.0.0.1:19851", "start": [1.0, 0.0, 0.0],
             "trajectory": {**trajectory_2, "position": [1.0, 0.0, 0.7]}}]


def test_radio_silence_and_an_emergency_stop_over_loopback(tmp_path):
    # cf1: 4 s without radio from 6 s; cf2: the operator's emergency stop at 5 s
    faults = [{"kind": "radio_silence", "start_s": 6.0, "duration_s": 4.0, "drone": "cf1"},
              {"kind": "emergency_stop", "start_s": 5.0, "drone": "cf2"}]
    summary, rrd = _fly(tmp_path, _config(faults, drones=_two(HOVER, HOVER)), 25.0)
    one, two = summary["drones"]["cf1"], summary["drones"]["cf2"]
    # the silence: cflib's link-lost event after its 0.5 s (drivers/crazyradio LinkConfig), then the
    # firmware's watchdog: levels out at 0.5 s, locks the motors at 2 s: the drone comes down
    assert one["failsafes"][0] == "link_lost"
    lost = next(e["t"] for e in summary["events"] if e["failsafe"] == "link_lost")
    assert 6.3 <= lost <= 7.2
    z1 = scalar_series(rrd, "/cf1/plots/position/z")
    assert z1[(z1[:, 0] > 9.0) & (z1[:, 0] < 10.0), 1].max() < 0.1
    # the stop: motors cut, it fell and stays on the floor
    assert two["final_state"] == "emergency" and two["failsafes"] == ["emergency_stop"]
    stop = next(e["t"] for e in summary["events"] if e["to"] == "emergency")
    z2 = scalar_series(rrd, "/cf2/plots/position/z")
    after = z2[z2[:, 0] > stop + 1.0, 1]
    assert after.size and after.max() < 0.1
    texts = log_texts(rrd)
    assert any("radio link lost" in x for x in texts) and any("emergency stop requested" in x for x in texts)


def test_a_mocap_dropout_and_a_low_battery_over_loopback(tmp_path):
    # cf1: Motive stops sending its body for 1 s at 6 s; cf2: its battery sags to 3.1 V at 6 s
    faults = [{"kind": "mocap_dropout", "start_s": 6.0, "duration_s": 1.0, "drone": "cf1"},
              {"kind": "battery_sag", "start_s": 6.0, "value": 3.1, "drone": "cf2"}]
    summary, rrd = _fly(tmp_path, _config(faults, drones=_two(HOVER, {"kind": "hover", "duration_s": 20.0})))
    one, two = summary["drones"]["cf1"], summary["drones"]["cf2"]
    assert one["failsafes"][:2] == ["mocap_lost", "mocap_back"] and one["final_state"] == "landed"
    lost = next(e["t"] for e in summary["events"] if e["failsafe"] == "mocap_lost")
    back = next(e["t"] for e in summary["events"] if e["failsafe"] == "mocap_back")
    # the station declares it lost 0.25 s after the last pose, back with the first pose after
    assert 6.15 <= lost <= 6.5 and 6.9 <= back <= 7.3
    assert two["failsafes"] == ["battery_low"] and two["final_state"] == "landed"
    landing = next(e["t"] for e in summary["events"] if e["drone"] == "cf2" and e["to"] == "landing")
    assert 6.9 <= landing <= 7.6           # 1 s below 3.2 V, telemetry at 100 Hz over the link
    texts = log_texts(rrd)
    assert any("mocap lost" in x for x in texts) and any("mocap back" in x for x in texts)
    assert any("battery low" in x for x in texts)


def test_a_rigid_body_that_never_appears_stops_the_run_before_any_drone_is_contacted():
    import asyncio
    import dataclasses

    import pytest

    from groundstation.station.realtime_service import RealtimeStation
    from groundstation.station.sim_backend import SimulatedBackEnd, free_udp_port, simulated_thrust_maps

    cfg = _config(trajectory=HOVER)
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


def test_a_session_whose_time_runs_out_mid_flight_lands_the_drone_before_closing_the_link():
    # a 20 s hover in a 9 s session: the link must not close (a zero setpoint, motors stopped by the
    # firmware's watchdog) while the drone is in the air. The firmware runs the Kalman estimator: the
    # station sets it up and resets it at the mocap yaw before the take-off, as on a real Crazyflie
    stations = []
    summary = run_realtime_sim(_config(trajectory={"kind": "hover", "duration_s": 20.0},
                                       onboard_estimator="kalman"), "realtime", 9.0,
                               station_hook=stations.append)
    (setup,) = stations[0].estimator_setups
    assert setup.applied and setup.estimator == 2 and setup.ext_quat_std_dev == 0.05
    assert abs(setup.initial_yaw_rad) < 0.05                # the simulated drone stands at yaw 0
    d = summary["drones"]["cf1"]
    assert d["final_state"] == "landed", summary["events"]
    landing = next(e for e in summary["events"] if e["to"] == "landing")
    assert landing["t"] >= 9.0 and summary["collisions"] == 0
    assert d["failsafes"] == []
