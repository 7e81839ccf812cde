"""End-to-end flights through the whole pipeline in the lockstep back end (`sim --fast`).

Each flight runs the real pipeline (position KF, obstacle MPC on OSQP, position SMC, command
conversion) against the simulated firmware, which receives the very CRTP bytes cflib would send,
and the physics world; each asserts on the run summary and on the Rerun recording read back with
``rerun.chunk.RrdReader``. The same flights over loopback sockets (real-time mode) are not built yet.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from rrd_read import component_rows, log_texts, scalar_series

from groundstation.config.station_config import parse_config
from groundstation.core.failsafe_descent import MAX_TRIM_DEG
from groundstation.drivers.crazyradio.messages import MAX_THRUST_COMMAND, MAX_TILT_COMMAND_DEG
from groundstation.station.lockstep_sim import LockstepSimulation
from groundstation.views.rerun_view import RunView


def _config(drones, *, faults=(), obstacles=(), duration=30.0, mission=None, safety=None, planner=None):
    data = {"drones": list(drones), "sim": {"duration_s": duration, "seed": 3, "faults": list(faults)},
            "mission": {"takeoff_height_m": 0.8, "hover_before_s": 0.5, **(mission or {})},
            "obstacles": list(obstacles)}
    if safety:
        data["safety"] = safety
    if planner:
        data["planner"] = planner
    return parse_config(data, "<test>", name="test")


def _drone(name="cf1", start=(0.0, 0.0, 0.0), **trajectory):
    traj = {"kind": "hover", "duration_s": 3.0, **trajectory}
    return {"name": name, "uri": f"sim://{name}", "start": list(start), "trajectory": traj}


class _Watch:
    """Observer: the setpoints sent and the firmwares' states over the run."""

    def __init__(self, sim: LockstepSimulation, view: RunView | None) -> None:
        self.sim, self.view = sim, view
        self.setpoints: list[tuple[float, str, tuple]] = []
        self.samples: list[tuple[float, np.ndarray, tuple[str, ...], tuple[str, ...]]] = []

    def __call__(self, step) -> None:
        for o, p in zip(step.outputs, self.sim.pipelines, strict=True):
            if o.setpoint is not None:
                s = o.setpoint
                self.setpoints.append((step.t, p.name, (s.roll_deg, s.pitch_deg, s.yaw_rate_dps, s.thrust)))
        self.samples.append((step.t, step.positions.copy(), tuple(o.state.value for o in step.outputs),
                             tuple(fw.supervisor.state.name for fw in self.sim.firmwares)))
        if self.view is not None:
            self.view.observe(step)


def _fly(cfg, tmp_path):
    view = RunView(cfg, "save", tmp_path / "run.rrd")
    sim = LockstepSimulation(cfg, "test")
    watch = _Watch(sim, view)
    sim.observer = watch
    try:
        summary = sim.run()
    finally:
        view.close()
    # a tick that raised would have sent the safe command instead: none may have
    assert all(d["tick_errors"] == 0 for d in summary["drones"].values()), summary["drones"]
    return summary, sim, watch, tmp_path / "run.rrd"


def _assert_setpoints_valid(watch: _Watch) -> None:
    for _, _, (roll, pitch, yaw_rate, thrust) in watch.setpoints:
        assert all(math.isfinite(v) for v in (roll, pitch, yaw_rate))
        assert abs(roll) <= MAX_TILT_COMMAND_DEG and abs(pitch) <= MAX_TILT_COMMAND_DEG
        assert isinstance(thrust, int) and 0 <= thrust <= MAX_THRUST_COMMAND


def test_one_drone_takeoff_helix_land(tmp_path):
    cfg = _config([_drone(kind="helix", centre=[0.0, 0.0, 0.8], radius_m=0.2, frequency_hz=0.2,
                          climb_mps=0.0, duration_s=6.0)])
    summary, sim, watch, rrd = _fly(cfg, tmp_path)
    d = summary["drones"]["cf1"]
    assert d["final_state"] == "landed" and d["failsafes"] == []
    assert summary["collisions"] == 0
    assert d["rmse_m"] < 0.12 and d["max_error_m"] < 0.2
    assert d["time_in_state_s"]["mission"] > 6.0
    assert sim.firmwares[0].supervisor.state.name != "CRASHED"
    # it flew: the helix's height, then back on the floor
    heights = np.array([s[1][0][2] for s in watch.samples])
    assert heights.max() > 0.7 and heights[-1] < 0.05
    _assert_setpoints_valid(watch)
    texts = log_texts(rrd)
    assert any("ready → takeoff" in x for x in texts) and any("landing → landed" in x for x in texts)
    err = scalar_series(rrd, "/cf1/plots/error")
    assert len(err) > 100 and np.sqrt(np.mean(err[:, 1] ** 2)) < 0.25
    # measured attitude beside the commanded one, and the loop's timing, are in the recording
    roll, roll_cmd = scalar_series(rrd, "/cf1/plots/roll_deg"), scalar_series(rrd, "/cf1/plots/roll_cmd_deg")
    assert len(roll) > 100 and np.abs(roll[:, 1]).max() < 25.0 and len(roll_cmd) > 100
    tick = scalar_series(rrd, "/loop/cf1/tick_ms")
    assert len(tick) > 100 and np.all(tick[:, 1] > 0.0)
    # the MPC's predicted path, every plan applied (about one per 0.1 s of closed loop): H_p + 1 points
    plans = component_rows(rrd, "/world/plans/cf1", "LineStrips3D:strips")
    closed_loop_s = sum(d["time_in_state_s"].get(s, 0.0) for s in ("takeoff", "mission", "landing"))
    assert len(plans) >= 0.8 * closed_loop_s / 0.1, (len(plans), closed_loop_s)
    assert all(len(strip[0]) == sim.pipelines[0].scheduler.mpc_config.horizon + 1 for strip in plans[:5])
    # x, y and z of the position plot in three colours, each series named in the legend
    colours = {axis: component_rows(rrd, f"/cf1/plots/position/{axis}", "SeriesLines:colors")[0][0]
               for axis in "xyz"}
    assert len(set(colours.values())) == 3
    names = [component_rows(rrd, f"/cf1/plots/{kind}/{axis}", "SeriesLines:names")[0][0]
             for kind in ("position", "reference") for axis in "xyz"]
    assert names == ["x measured", "y measured", "z measured", "x reference", "y reference", "z reference"]


def test_three_drones_cross_an_obstacle_without_collision(tmp_path):
    # three drones on a circle fly to the opposite side through the ellipsoid at the centre
    r = 1.2
    drones = []
    for k in range(3):
        a = 2 * math.pi * k / 3
        start = (r * math.cos(a), r * math.sin(a), 0.0)
        goal = [-r * math.cos(a), -r * math.sin(a), 0.8]
        drones.append(_drone(f"cf{k + 1}", start, position=goal, duration_s=2.0))
    cfg = _config(drones, obstacles=[{"centre": [0.0, 0.0, 0.8], "half_axes": [0.3, 0.3, 0.4]}],
                  mission={"transfer_speed_mps": 0.6}, duration=40.0)
    summary, _, watch, rrd = _fly(cfg, tmp_path)
    assert summary["collisions"] == 0
    for name in ("cf1", "cf2", "cf3"):
        d = summary["drones"][name]
        assert d["final_state"] == "landed", (name, d)
        assert d["min_clearance_obstacle_m"] > 0.0 and d["min_clearance_drone_m"] > 0.0
    # each reached the far side
    final = watch.samples[-1][1]
    for k in range(3):
        a = 2 * math.pi * k / 3
        assert np.linalg.norm(final[k][:2] - np.array([-r * math.cos(a), -r * math.sin(a)])) < 0.15
    _assert_setpoints_valid(watch)
    texts = log_texts(rrd)
    assert sum("landing → landed" in x for x in texts) == 3


def test_emergency_stop_cuts_the_motors_and_nothing_is_sent_after(tmp_path):
    cfg = _config([_drone(duration_s=8.0)], faults=[{"kind": "emergency_stop", "start_s": 5.0}], duration=8.0)
    summary, sim, watch, rrd = _fly(cfg, tmp_path)
    d = summary["drones"]["cf1"]
    assert d["final_state"] == "emergency" and d["failsafes"] == ["emergency_stop"]
    assert sim.firmwares[0].supervisor.locked
    assert np.all(np.asarray(sim.world.motor_duty) == 0.0)
    assert max(t for t, _, _ in watch.setpoints) < 5.0 + 0.011     # not one setpoint after the stop
    assert any("emergency stop requested" in x for x in log_texts(rrd))


def test_mocap_dropout_descends_level_then_holds_and_lands(tmp_path):
    # the mission starts at about 3 s (take-off 0.8 m, 0.5 s hover); mocap disappears for 1.2 s
    dropout = {"kind": "mocap_dropout", "start_s": 5.0, "duration_s": 1.2}
    cfg = _config([_drone(duration_s=6.0)], faults=[dropout])
    summary, sim, watch, rrd = _fly(cfg, tmp_path)
    d = summary["drones"]["cf1"]
    assert d["failsafes"][:2] == ["mocap_lost", "mocap_back"]
    assert d["final_state"] == "landed"
    descent = [t for t, _, states, _ in watch.samples if states[0] == "descent"]
    # lost 0.25 s after the last pose, back with the first pose after the dropout
    assert 5.2 <= descent[0] <= 5.3 and 6.15 <= descent[-1] <= 6.21
    # level while descending: one roll and pitch throughout, the KF's attitude drift taken off
    # (within MAX_TRIM_DEG), nothing of a closed loop
    in_descent = [sp for t, _, sp in watch.setpoints if descent[0] <= t <= descent[-1]]
    assert in_descent and len({(sp[0], sp[1]) for sp in in_descent}) == 1
    roll, pitch = in_descent[0][0], in_descent[0][1]
    assert max(abs(roll), abs(pitch)) <= MAX_TRIM_DEG
    trim = sim.pipelines[0].descent.trim_deg    # the KF's drift [deg] when the descent began
    assert (roll, pitch) == pytest.approx((-trim[0], -trim[1]), abs=1e-9) and trim != (0.0, 0.0)
    z = {round(t, 2): pos[0][2] for t, pos, _, _ in watch.samples}
    assert z[round(descent[-1], 2)] < z[round(descent[0], 2)] - 0.03      # it went down
    assert z[round(descent[-1], 2)] > 0.3                                  # but did not fall
    assert sim.firmwares[0].supervisor.state.name != "CRASHED"
    texts = log_texts(rrd)
    assert any("mocap lost" in x for x in texts) and any("mocap back" in x for x in texts)


def test_radio_silence_leaves_the_drone_to_the_firmware_watchdog(tmp_path):
    silence = {"kind": "radio_silence", "start_s": 5.0, "duration_s": 3.0}
    cfg = _config([_drone(duration_s=6.0)], faults=[silence], duration=20.0)
    summary, sim, watch, rrd = _fly(cfg, tmp_path)
    d = summary["drones"]["cf1"]
    assert d["failsafes"][:2] == ["link_lost", "link_back"]
    assert d["final_state"] == "landed"
    # the station sent setpoints into the silence until it noticed (0.5 s at 100 Hz), then stopped
    assert 45 <= sim.records[0].setpoints_lost <= 55 and d["radio_loss"] > 0.0
    level_out = [t for t, _, _, fw in watch.samples if fw[0] == "WARNING_LEVEL_OUT"]
    locked = [t for t, _, _, fw in watch.samples if fw[0] == "LOCKED"]
    # the firmware's watchdog: level after 0.5 s of silence, motors locked after 2 s (shared/reference)
    assert level_out and 5.4 <= level_out[0] <= 5.8
    assert locked and 6.9 <= locked[0] <= 7.3
    assert sim.firmwares[0].supervisor.locked
    assert any("radio link lost" in x for x in log_texts(rrd))


def test_low_battery_lands(tmp_path):
    cfg = _config([_drone(duration_s=20.0)], faults=[{"kind": "battery_sag", "start_s": 6.0, "value": 3.1}])
    summary, _, watch, rrd = _fly(cfg, tmp_path)
    d = summary["drones"]["cf1"]
    assert d["failsafes"] == ["battery_low"]
    assert d["final_state"] == "landed"
    landing = next(t for t, _, states, _ in watch.samples if states[0] == "landing")
    assert 6.9 <= landing <= 7.3      # 1 s below 3.2 V (low_battery_s), telemetry at 10 Hz
    battery = scalar_series(rrd, "/cf1/health/battery_v")
    assert battery[-1, 1] == pytest.approx(3.1, abs=0.01)
    assert any("battery low" in x for x in log_texts(rrd))


@pytest.mark.parametrize("force_n", [0.2, 0.11])
def test_a_geofence_breach_brakes_and_lands_or_past_the_cutoff_cuts_the_motors(tmp_path, force_n):
    # a gust pushes the drone through the wall 0.5 m away. 0.2 N is more than the 25° tilt limit can
    # hold (0.29 N × tan 25° = 0.135 N): before the cut-off it blew the drone 9.95 m past the wall,
    # braking at full tilt all the way. 0.11 N it can hold: it brakes, comes back inside and lands.
    # (0.12 N, 89 % of the limit, was held until lockstep had the link's delays; with the mocap
    # frame's 4 ms age the braking at the edge of the tilt limit no longer stops it inside the cut-off)
    gust = {"kind": "wind", "start_s": 4.0, "duration_s": 2.5, "vector": [force_n, 0.0, 0.0]}
    cfg = _config([_drone(start=(0.5, 0.0, 0.0), duration_s=8.0)], faults=[gust],
                  safety={"geofence_lower": [-1.0, -1.0, 0.0], "geofence_upper": [1.0, 1.0, 2.0]})
    summary, sim, watch, rrd = _fly(cfg, tmp_path)
    d = summary["drones"]["cf1"]
    breach = next(e for e in summary["events"] if e["failsafe"] == "geofence")
    assert breach["from"] == "mission" and breach["to"] == "hold" and 4.0 < breach["t"] < 6.5
    x = np.array([pos[0][0] for _, pos, _, _ in watch.samples])
    z = np.array([pos[0][2] for _, pos, _, _ in watch.samples])
    assert any("geofence breach" in t for t in log_texts(rrd))
    if force_n < 0.135:
        assert d["failsafes"][0] == "geofence" and d["final_state"] == "landed"
        assert 1.0 < x.max() < 1.0 + cfg.safety.geofence_cutoff_m    # outside, then back
        assert abs(x[-1]) <= 1.0 and sim.firmwares[0].supervisor.state.name != "CRASHED"
    else:
        # the last resort: mocap sees it 0.5 m past the wall, and the motors are cut there
        assert d["failsafes"] == ["geofence", "geofence_cutoff"] and d["final_state"] == "emergency"
        cut = next(e for e in summary["events"] if e["failsafe"] == "geofence_cutoff")
        i = next(k for k, (t, *_rest) in enumerate(watch.samples) if t >= cut["t"])
        assert 1.5 <= x[i] < 1.55 and sim.firmwares[0].supervisor.locked
        assert z[-1] < 0.05                    # down (the simulated gust still pushes it as it falls)


def test_a_take_off_that_cannot_reach_its_height_lands_instead_of_starting_the_mission(tmp_path):
    """A 15 g payload the station does not know: the simulated Crazyflie does not climb past about
    0.5 m. Take-off used to end on the climb's clock, and the mission began 0.11 m up; it ends at the
    take-off height now, or fails with the reason 5 s after the climb's end and lands."""
    cfg = _config([{**_drone(duration_s=3.0), "payload_grams": 15.0}], duration=20.0)
    summary, sim, watch, _rrd = _fly(cfg, tmp_path)
    d = summary["drones"]["cf1"]
    assert d["failsafes"] == ["takeoff_failed"] and d["final_state"] == "landed"
    assert "mission" not in {state for _, _, (state,), _ in watch.samples}
    failed = next(e for e in summary["events"] if e["failsafe"] == "takeoff_failed")
    assert failed["from"] == "takeoff" and failed["to"] == "landing"
    assert "take-off height not reached" in failed["reason"]
    climb_end = sim.pipelines[0].timeline.takeoff_end_s + 0.2          # take-off begins at 0.2 s
    assert climb_end + 5.0 <= failed["t"] <= climb_end + 5.05


def test_a_planner_that_keeps_failing_lands_the_drone_without_it(tmp_path):
    """Fault injection: from 5 s the real planner's own brake-to-hover fallback is returned every tick
    (a stand-in for a solver that fails; OSQP cannot be made to fail on demand)."""
    cfg = _config([_drone(duration_s=20.0)])
    view = RunView(cfg, "save", tmp_path / "run.rrd")
    sim = LockstepSimulation(cfg, "test")
    mpc = sim.pipelines[0].scheduler.mpc
    solve = mpc.solve

    def failing(state, previous, reference, **kw):
        if sim.t >= 5.0:
            x0 = np.concatenate([np.asarray(state, float), np.asarray(previous, float)])
            return mpc._fallback(x0, "injected solver failure")
        return solve(state, previous, reference, **kw)

    mpc.solve = failing
    watch = _Watch(sim, view)
    sim.observer = watch
    try:
        summary = sim.run()
    finally:
        view.close()
    d = summary["drones"]["cf1"]
    assert d["failsafes"] == ["planner_fallback"] and d["final_state"] == "landed"
    landing = next(e for e in summary["events"] if e["failsafe"] == "planner_fallback")
    assert 5.9 <= landing["t"] <= 6.3                        # planner_fallback_s = 1 s after the first
    assert d["planner_fallbacks"] > 10
    z = np.array([pos[0][2] for _, pos, _, _ in watch.samples])
    assert z[-1] < 0.05                                      # down, although the planner never recovered


@pytest.mark.parametrize("presses, final, failsafes", [
    (1, "landed", []),
    (2, "landed", []),
    (3, "emergency", ["emergency_stop"]),
])
def test_ctrl_c_lands_and_a_third_press_cuts_the_motors(tmp_path, presses, final, failsafes):
    """What the CLI's SIGINT handler calls (LockstepSimulation.interrupt), pressed during the mission."""
    cfg = _config([_drone(duration_s=20.0)], duration=25.0)
    sim = LockstepSimulation(cfg, "test")
    pressed: list[float] = []

    def observe(step) -> None:
        mission = step.outputs[0].state.value == "mission" and step.t > 5.0
        if (pressed or mission) and len(pressed) < presses:      # presses on consecutive ticks
            sim.interrupt()
            pressed.append(step.t)

    sim.observer = observe
    summary = sim.run()
    d = summary["drones"]["cf1"]
    assert len(pressed) == presses
    assert d["final_state"] == final and d["failsafes"] == failsafes
    first = next(e for e in summary["events"] if e["from"] == "mission")
    assert first["t"] <= pressed[0] + 0.011                       # acted on at the next tick
    assert first["to"] == "landing"
    if presses == 3:
        stop = next(e for e in summary["events"] if e["to"] == "emergency")
        assert stop["t"] <= pressed[2] + 0.011 and sim.firmwares[0].supervisor.locked
    else:
        # 0.8 m down: at landing_speed_mps (0.3 m/s, a 5 s minimum-jerk descent) after one press; the
        # second press restarts it at twice the speed (2.5 s), as the README says
        landed = next(e for e in summary["events"] if e["to"] == "landed")["t"] - pressed[0]
        if presses == 1:
            assert 4.0 <= landed <= 6.5
        else:
            again = next(e for e in summary["events"] if e["from"] == e["to"] == "landing")
            assert again["t"] <= pressed[1] + 0.011 and "faster" in again["reason"]
            assert 2.0 <= landed <= 3.6
    # the mission (20 s of hover) did not run to its end
    assert summary["duration_s"] < 20.0


def test_a_mocap_glitch_is_refused_as_mocap_lost_and_the_drone_does_not_follow_it(tmp_path):
    # marker swaps: the body reported 0.6 m away for 0.6 s, then right for 0.6 s, for 4 s. The jump
    # gate refuses the swapped poses, so each swap is mocap lost (a blind descent) and each swap
    # back is mocap back (a hold). Before the gate the KF restarted on a swapped pose and flew the
    # drone 0.6 m towards the false place.
    glitch = {"kind": "mocap_glitch", "start_s": 5.0, "duration_s": 4.0, "vector": [0.0, 0.6, 0.0]}
    summary, sim, watch, rrd = _fly(_config([_drone(duration_s=10.0)], faults=[glitch]), tmp_path)
    d = summary["drones"]["cf1"]
    assert d["failsafes"][:2] == ["mocap_lost", "mocap_back"] and d["final_state"] == "landed"
    assert "estimator_unhealthy" not in d["failsafes"]
    event = next(e for e in summary["events"] if e["failsafe"] == "mocap_lost")
    assert event["to"] == "descent" and 5.25 <= event["t"] <= 5.3        # the mocap timeout, 0.25 s
    assert sim.pipelines[0].counters.poses_jumped >= 100
    y = np.array([pos[0][1] for t, pos, _, _ in watch.samples if t >= 5.0])
    assert np.abs(y).max() < 0.15          # never pulled towards +0.6 m
    assert sim.firmwares[0].supervisor.state.name != "CRASHED"
    assert any("mocap lost" in x for x in log_texts(rrd))


def watch_state(watch: _Watch, t: float) -> str:
    for ts, _, states, _ in watch.samples:
        if abs(ts - t) < 1e-9:
            return states[0]
    return ""


def test_a_link_the_driver_closes_is_seen_at_once_and_back_after_the_reopen(tmp_path):
    """``link_close`` in lockstep: the station is told when the link closes (not after a silence),
    holds once it is back, and lands. The firmware goes without setpoints for the close, the
    reopen's LINK_BACK_S (0.2 s) and the radio's latency (5 ms): 0.455 s, inside its 0.5 s level-out
    (a 0.3 s close was 10 ms inside it before lockstep had the radio's latency, and 5 ms past it with)."""
    close = {"kind": "link_close", "start_s": 5.0, "duration_s": 0.25}
    cfg = _config([_drone(duration_s=6.0)], faults=[close], duration=16.0)
    summary, sim, watch, _ = _fly(cfg, tmp_path)
    d = summary["drones"]["cf1"]
    assert d["failsafes"][:2] == ["link_lost", "link_back"]
    assert d["final_state"] == "landed"
    lost = next(t for t, _, states, _ in watch.samples if states[0] == "link_lost")
    assert 5.0 <= lost <= 5.02
    assert not any(fw[0] in ("WARNING_LEVEL_OUT", "LOCKED") for _, _, _, fw in watch.samples)
    assert not sim.firmwares[0].supervisor.locked


def test_a_drone_whose_firmware_runs_the_kalman_estimator_flies_the_hover(tmp_path):
    """``[sim] onboard_estimator = "kalman"``: the simulated firmware's attitude comes from its
    Kalman filter fed with the station's extpose (a wrong set-up would tilt or drift it)."""
    cfg = _config([_drone(duration_s=3.0)], duration=14.0)   # the landing ends at about 12 s
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, onboard_estimator="kalman"))
    summary, sim, _, _ = _fly(cfg, tmp_path)
    assert sim.firmwares[0].estimator_type == 2
    d = summary["drones"]["cf1"]
    assert d["final_state"] == "landed" and d["failsafes"] == []
    assert d["rmse_m"] < 0.05


def test_wind_and_marker_swaps_reach_the_real_time_back_end_on_the_run_clock():
    """``sim`` in real time ignored ``wind`` and ``mocap_glitch`` (lockstep only): the scenario flew
    without them and said nothing. The back end's fault injector puts them in its world and its
    simulated Motive, mapped from the run clock (checked here without sockets running)."""
    from groundstation.station.lockstep_sim import GLITCH_PERIOD_S
    from groundstation.station.sim_backend import SimulatedBackEnd, _FaultInjector, free_udp_port

    cfg = _config([_drone(), _drone("cf2", start=(0.6, 0.0, 0.0))], faults=[
        {"kind": "wind", "start_s": 2.0, "duration_s": 3.0, "vector": [0.05, 0.0, 0.0], "drone": "cf2"},
        {"kind": "mocap_glitch", "start_s": 1.0, "duration_s": 2.0, "vector": [0.0, 0.3, 0.0]}])
    backend = SimulatedBackEnd(cfg, free_udp_port(2), free_udp_port(1))
    try:
        backend.world.step(500)                        # the world has run 0.5 s when the run starts
        backend.motive_started_at = 0.0               # (set by start(), which this test does not run)
        _FaultInjector(cfg, backend).apply(0.0, 0.0)
        (wind,) = backend.world.disturbances
        assert wind.force == (0.05, 0.0, 0.0) and wind.drones == (1,)
        assert (wind.start, wind.stop) == pytest.approx((2.5, 5.5))
        before = backend.mocap_offsets_at(1.4)         # run clock 0.9 s: not yet
        on = backend.mocap_offsets_at(1.6)             # 0.1 s into the swap: both bodies, 0.3 m in y
        off = backend.mocap_offsets_at(1.5 + GLITCH_PERIOD_S + 0.1)
        assert not before.any() and off.tolist() == [[0.0] * 3] * 2
        assert on.tolist() == [[0.0, 0.3, 0.0]] * 2
        backend.world.step(1200)                       # world 1.7 s: the Motive reports the swap
        if hasattr(backend.server, "_take_snapshot"):
            # the simulated Motive reads the poses the server publishes after each of its steps
            # (stepped here by hand, with the server not running): publish them
            backend.server._snapshot = backend.server._take_snapshot()
        truth, _ = backend.world.poses()
        source = backend.motive.pose_source()
        # MotiveBody per body, or (the fleet-scale form, drivers/optitrack_natnet/sim/motive.py
        # MotiveBodies) one array of positions
        reported = list(source.positions) if hasattr(source, "positions") else [b.position for b in source]
        assert reported[0][1] - truth[0][1] == pytest.approx(0.3)
    finally:
        backend.server.close()
