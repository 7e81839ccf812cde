"""The fault campaign (groundstation/bench/bench_faults.py): its quick run flown, and its judge on
constructed flights whose verdict is known."""

from __future__ import annotations

import dataclasses
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from groundstation.bench.bench_faults import (
    API_OBSTACLE,
    API_TRAJECTORY,
    CLEAN_FLOOR_M,
    CLEAN_RMS_FLOOR_M,
    FOLLOWS,
    HARD_TOUCHDOWN_MPS,
    LIFTOFF_M,
    NEAR_FLOOR_FAULT_S,
    PHASES,
    QUICK,
    FaultCase,
    FlightFacts,
    Tracking,
    _fault,
    _Monitor,
    case_config,
    clean_flight,
    clean_reference,
    fault_cases,
    judge,
    run_bench_faults,
    run_case,
    wind_allowance_m,
)
from groundstation.config.station_config import SafetyConfig
from groundstation.core.flight_state import FlightState

JSON_CASE_KEYS = {"name", "fault", "phase", "magnitude", "passed", "outcome", "failsafe_s", "landed_s",
                  "collisions", "bad_commands", "final_states", "tracking", "api"}


# ------------------------------------------------------------------------------- the quick campaign
@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("faults") / "faults.json"
    code = run_bench_faults(str(path), quick=True)
    return code, json.loads(path.read_text())


def _case(report: dict, fault: str, phase: str) -> dict:
    return next(c for c in report["cases"] if c["fault"] == fault and c["phase"] == phase)


def test_the_quick_campaign_passes_and_its_json_has_the_keys(quick_run):
    code, report = quick_run
    assert {"date", "machine", "cases", "passed", "failed"} <= set(report)
    assert report["machine"].endswith("cores")
    assert len(report["cases"]) == len(QUICK) == report["passed"] and report["failed"] == 0
    assert code == 0
    # one clean flight, of the scenario every quick case flies, judged clean itself
    assert set(report["clean"]) == {"takeoff"} and report["clean"]["takeoff"]["passed"] is True
    clean = clean_flight("takeoff")[0].tracking["cf1"]
    assert report["clean"]["takeoff"]["drones"]["cf1"] == {"max_m": clean.max_m, "rms_m": clean.rms_m,
                                                           "worst_t": clean.worst_t}
    for c in report["cases"]:
        assert set(c) >= JSON_CASE_KEYS, c
        assert c["passed"] is True and c["collisions"] == 0 and c["bad_commands"] == 0, c
        for tr in c["tracking"].values():                   # judged against the clean flight
            assert tr["max_m"] <= tr["bound_max_m"] and tr["rms_m"] <= tr["bound_rms_m"], c["name"]


def test_a_mocap_dropout_in_the_climb_descends_then_holds_and_lands(quick_run):
    _, report = quick_run
    c = _case(report, "mocap_dropout", "takeoff")
    safety = SafetyConfig()
    # lost once the newest pose is mocap_timeout_s old (the last one arrived up to a tick, 10 ms, before
    # the dropout began: lockstep hands poses in on the ticks)
    assert safety.mocap_timeout_s - 0.01 - 1e-9 <= c["failsafe_s"] <= safety.mocap_timeout_s + 0.02
    assert c["final_states"] == {"cf1": "landed"}
    assert c["failsafes"]["cf1"][:2] == ["mocap_lost", "mocap_back"]
    assert c["outcome"] == "landed after mocap_lost → mocap_back"
    # back after 1 s, a 2 s hold, then a landing from 0.3-0.5 m at 0.3 m/s: on the floor 4-8 s after
    assert 4.0 < c["landed_s"] < 8.0


def test_the_other_quick_cases_fire_their_failsafe_in_time(quick_run):
    _, report = quick_run
    radio = _case(report, "radio_silence", "takeoff")
    assert radio["failsafes"]["cf1"][:2] == ["link_lost", "link_back"]
    assert 0.45 <= radio["failsafe_s"] <= 0.55                   # LINK_LOSS_DETECT_S
    battery = _case(report, "battery_sag", "takeoff")
    assert battery["failsafes"]["cf1"] == ["battery_low"]
    assert 1.0 <= battery["failsafe_s"] <= 1.15                  # low_battery_s, telemetry at 10 Hz
    assert battery["final_states"] == {"cf1": "landed"}
    stop = _case(report, "emergency_stop", "takeoff")
    assert stop["final_states"] == {"cf1": "emergency"} and stop["landed_s"] is None
    assert stop["failsafe_s"] <= 0.011


def test_a_case_flies_the_same_every_run():
    case = next(c for c in fault_cases() if c.name == "mocap_dropout_to_end@takeoff")
    a, b = run_case(case, against_clean=False), run_case(case, against_clean=False)
    assert dataclasses.replace(a, wall_s=0.0) == dataclasses.replace(b, wall_s=0.0)
    # mocap never comes back: the blind descent from the climb ends on the floor
    assert a.passed and a.final_states == {"cf1": "landed"} and a.failsafes == {"cf1": ("mocap_lost",)}
    assert a.touchdown_mps["cf1"] < HARD_TOUCHDOWN_MPS


def _named(name: str) -> FaultCase:
    return next(c for c in fault_cases() if c.name == name)


# the flights below check what they name and every rule but tracking, which ``bench faults`` judges
# against each scenario's clean flight (flying those here would cost 18 s of suite time)


def test_a_sagging_battery_with_a_payload_is_flown_down_on_mocap_not_on_a_stale_estimate():
    # the KF's model (5.2) is far off (6 g it does not know, motors at full command and sinking): it
    # refused the continuous poses for 0.5 s and the drone hit the floor in mission at 1.4 m/s; the
    # KF is now restarted from mocap after 10, and the estimate stays healthy
    r = run_case(_named("battery_sag_2.90V_payload_6g@tracking"), against_clean=False)
    assert r.passed, r.why
    assert r.failsafes == {"cf1": ("battery_low",)}
    assert r.touchdown_mps["cf1"] < 1.0


def test_a_marker_swap_beside_the_obstacle_is_refused_not_flown_into_it():
    # the swapped pose (1 m towards -y) is never believed: mocap counts as lost while it lasts
    r = run_case(_named("mocap_glitch_1m@obstacle"), against_clean=False)
    assert r.passed, r.why
    assert r.failsafes["cf1"][0] == "mocap_lost"
    assert r.clearance_m["cf1"]["obstacle"] > 0.1


def test_a_blind_descent_over_a_low_obstacle_steps_aside_first():
    # level and straight down it went 0.19 m into the box 0.35 m below; the sidestep takes it out
    r = run_case(_named("mocap_dropout_to_end_over_low_obstacle@obstacle"), against_clean=False)
    assert r.passed, r.why
    assert r.collisions == 0 and r.clearance_m["cf1"]["obstacle"] > 0.1
    assert r.final_states == {"cf1": "landed"}


def test_a_drone_below_one_that_lost_mocap_makes_way_without_touching_the_floor():
    # cf1 loses mocap for good 0.7 m above cf2: it steps aside blind and comes down; cf2's planner,
    # which had no floor plane in mission, pushed cf2 into the floor (0.8 m below it in its plan)
    r = run_case(_named("mocap_dropout_to_end_over_drone@multi"), against_clean=False)
    assert r.passed, r.why
    assert r.collisions == 0 and r.final_states == {"cf1": "landed", "cf2": "landed"}
    assert r.failsafes["cf2"] == ()


# ------------------------------------------------------------------------------- the cases
def test_every_fault_is_flown_in_every_phase_and_every_magnitude_while_tracking():
    cases = fault_cases()
    names = [c.name for c in cases]
    assert len(names) == len(set(names))
    single = [c for c in cases if "+" not in c.fault and " " not in c.fault]
    for fault in {c.fault for c in single}:
        assert {c.phase for c in single if c.fault == fault} == set(PHASES), fault
    for row in {c.row for c in single}:
        assert any(c.phase == "tracking" for c in single if c.row == row), row
    assert {c.magnitude for c in single if c.fault == "mocap_dropout"} == {"0.3 s", "1 s", "to the end"}
    assert {c.magnitude for c in single if c.fault == "packet_loss"} == {"20%", "50%", "80%"}
    kinds = {f.kind for c in cases for f in c.faults}
    assert kinds == {"mocap_dropout", "mocap_glitch", "radio_silence", "packet_loss", "battery_sag", "wind",
                     "emergency_stop", "land"}
    assert {c.name for c in fault_cases(quick=True)} <= set(names)
    assert fault_cases() == cases
    # the thresholds come from the service's safety configuration
    sag = {c.magnitude for c in cases if c.fault == "battery_sag"}
    assert sag == {"3.20 V (= threshold)", "3.10 V", "2.90 V"}
    # the multi-drone phase faults one drone, the others fly on
    assert all(c.faulted == "cf1" for c in cases if c.phase == "multi")
    payload = next(c for c in cases if c.fault == "battery_sag+payload")
    assert case_config(payload).drones[0].payload_grams > 0


# ------------------------------------------------------------------------------- the judge
def _summary(final="landed", failsafes=(), events=(), collisions=0, clearance_obstacle=None,
             clearance_drone=None, tick_errors=0, name="cf1"):
    return {
        "scenario": "t", "mode": "lockstep", "duration_s": 15.0, "collisions": collisions,
        "drones": {name: {"final_state": final, "failsafes": list(failsafes), "tick_errors": tick_errors,
                          "min_clearance_obstacle_m": clearance_obstacle,
                          "min_clearance_drone_m": clearance_drone}},
        "events": list(events),
    }


def _ev(t, old, new, failsafe=None, reason="", drone="cf1"):
    return {"t": t, "drone": drone, "from": old, "to": new, "reason": reason, "failsafe": failsafe}


DROPOUT = FaultCase("dropout", "mocap_dropout", "1 s", "tracking", (_fault("mocap_dropout", 7.0, None, 1.0),),
                    expect_failsafe="mocap_lost", max_failsafe_s=0.3, tracking_allowance_m=0.15)
CLEAN = {"cf1": Tracking(0.165, 0.108, 1400, 8.3, "mission")}
GOOD_EVENTS = (
    _ev(0.2, "ready", "takeoff"), _ev(3.95, "takeoff", "mission"),
    _ev(7.25, "mission", "descent", "mocap_lost"), _ev(8.0, "descent", "hold", "mocap_back"),
    _ev(10.0, "hold", "landing"), _ev(13.84, "landing", "landed", reason="on the floor"),
)


def _facts(summary, z=0.0, bad=(), touchdown=1.1, cut=False, touches=(("cf1", 13.9, "landed"),),
           floor_flying=0.0, relifts=(), tracking=None, clean=CLEAN, fence=0.0, api=()):
    return FlightFacts(summary, {"cf1": (0.1, 0.2, z)}, {"cf1": 0.0}, tuple(bad), {"cf1": touchdown},
                       {"cf1": cut}, floor_touches=tuple(touches), floor_flying_s={"cf1": floor_flying},
                       relifts=tuple(relifts), tracking=tracking if tracking is not None else CLEAN,
                       clean=clean, fence_excess_m={"cf1": fence}, api=tuple(api))


def test_the_judge_passes_a_flight_that_did_the_right_thing():
    r = judge(DROPOUT, _facts(_summary(failsafes=("mocap_lost", "mocap_back"), events=GOOD_EVENTS)))
    assert r.passed and r.why == ()
    assert r.failsafe_s == pytest.approx(0.25) and r.landed_s == pytest.approx(6.84)
    assert r.outcome == "landed after mocap_lost → mocap_back"
    assert r.final_states == {"cf1": "landed"} and r.collisions == 0 and r.bad_commands == 0


def test_the_judge_fails_a_collision():
    s = _summary(events=GOOD_EVENTS, collisions=1, clearance_obstacle=-0.012)
    r = judge(DROPOUT, _facts(s))
    assert not r.passed and r.collisions == 1
    assert any("collision" in w and "cf1-obstacle -0.012" in w for w in r.why)


def test_the_judge_fails_a_bad_command_or_a_tick_that_raised():
    bad = ["cf1 t=7.30: thrust 70000 outside 0..60000"]
    r = judge(DROPOUT, _facts(_summary(events=GOOD_EVENTS), bad=bad))
    assert not r.passed and r.bad_commands == 1 and "bad setpoints" in r.why[0]
    r = judge(DROPOUT, _facts(_summary(events=GOOD_EVENTS, tick_errors=2)))
    assert not r.passed and r.bad_commands == 2 and "ticks raised" in r.why[0]


def test_the_judge_fails_a_missing_or_late_failsafe():
    no_failsafe = tuple(e for e in GOOD_EVENTS if e["failsafe"] is None)
    r = judge(DROPOUT, _facts(_summary(events=no_failsafe)))
    assert not r.passed and r.why == ("no mocap_lost on cf1",) and r.failsafe_s is None
    late = tuple(dict(e, t=7.6) if e["failsafe"] == "mocap_lost" else e for e in GOOD_EVENTS)
    r = judge(DROPOUT, _facts(_summary(events=late)))
    assert not r.passed and r.failsafe_s == pytest.approx(0.6) and "after 0.60 s" in r.why[0]


def test_the_judge_fails_a_drone_that_did_not_end_on_the_floor():
    r = judge(DROPOUT, _facts(_summary(final="landing", events=GOOD_EVENTS[:-1])))
    assert not r.passed and r.why == ("cf1 ended landing",) and r.landed_s is None
    r = judge(DROPOUT, _facts(_summary(events=GOOD_EVENTS), z=0.5))     # "landed" in the air
    assert not r.passed and "landed but 0.50 m up" in r.why[0]
    hold = judge(DROPOUT, _facts(_summary(final="hold", events=GOOD_EVENTS[:-2]), z=0.8))
    assert hold.passed                                                  # holding inside the geofence


def test_the_judge_fails_a_fall_unless_the_motors_are_cut_by_design():
    r = judge(DROPOUT, _facts(_summary(events=GOOD_EVENTS), touchdown=3.5))
    assert not r.passed and "hit the floor at 3.5 m/s" in r.why[0]
    stop = FaultCase("stop", "emergency_stop", "", "tracking", (_fault("emergency_stop", 7.0, None),),
                     expect_failsafe="emergency_stop", max_failsafe_s=0.011, expect_final="emergency",
                     expect_fall=True)
    events = (*GOOD_EVENTS[:2], _ev(7.0, "mission", "emergency", "emergency_stop"))
    ok = judge(stop, _facts(_summary(final="emergency", events=events), touchdown=3.5, cut=True))
    assert ok.passed and ok.failsafe_s == 0.0 and ok.landed_s is None
    not_cut = judge(stop, _facts(_summary(final="emergency", events=events), touchdown=3.5, cut=False))
    assert not not_cut.passed and "motors are not cut" in not_cut.why[0]


def test_the_monitor_flags_every_kind_of_bad_setpoint():
    case = next(c for c in fault_cases() if c.phase == "tracking")
    cfg = case_config(case)
    monitor = _Monitor(SimpleNamespace(config=cfg, pipelines=[]))
    assert cfg.safety.max_tilt_deg == 25.0

    def step(t, sp, state=FlightState.MISSION):
        out = SimpleNamespace(setpoint=sp, state=state, reference=None)
        monitor(SimpleNamespace(t=t, outputs=(out,), positions=np.array([[0.0, 0.0, 0.8]])))

    def sp(roll=0.0, pitch=0.0, yaw=0.0, thrust=30000):
        return SimpleNamespace(roll_deg=roll, pitch_deg=pitch, yaw_rate_dps=yaw, thrust=thrust)

    step(0.00, sp())
    step(0.01, sp(roll=24.9, thrust=60000))
    assert monitor.bad == []
    step(0.02, sp(roll=math.nan))
    step(0.03, sp(pitch=-30.0))
    step(0.04, sp(thrust=60001))
    step(0.05, sp(thrust=31000.5))
    step(0.06, sp(), FlightState.EMERGENCY)
    step(0.07, None, FlightState.EMERGENCY)                     # nothing sent: right
    assert len(monitor.bad) == 5
    assert "non-finite" in monitor.bad[0] and "tilt" in monitor.bad[1] and "thrust 60001" in monitor.bad[2]
    assert "thrust 31000.5" in monitor.bad[3] and "after the emergency stop" in monitor.bad[4]


def test_the_judge_fails_a_loss_of_height_control():
    # the drone reached the floor while the station held it in the air
    touches = (("cf1", 9.2, "hold"), ("cf1", 13.9, "landed"))
    r = judge(DROPOUT, _facts(_summary(events=GOOD_EVENTS), touches=touches))
    assert not r.passed and r.why == ("cf1 hit the floor in hold at 9.20 s",)
    # ... or lay on the floor for long while the station still flew it (thrust on, "airborne")
    r = judge(DROPOUT, _facts(_summary(events=GOOD_EVENTS), floor_flying=12.5))
    assert not r.passed and "on the floor 12.5 s while the station flew it" in r.why[0]
    # a blind descent that waits its margin on the floor is the design
    assert judge(DROPOUT, _facts(_summary(events=GOOD_EVENTS), floor_flying=1.6)).passed


def test_the_judge_fails_a_fault_that_missed_the_flight():
    # the drone was already down (a failsafe of its own) when the fault started
    events = (GOOD_EVENTS[0], _ev(4.04, "takeoff", "descent", "estimator_unhealthy"),
              _ev(5.55, "descent", "landed", reason="blind descent complete"))
    r = judge(DROPOUT, _facts(_summary(failsafes=("estimator_unhealthy",), events=events)))
    assert not r.passed
    assert "the fault found cf1 landed" in r.why
    assert "cf1 estimator_unhealthy at 4.04 s, before the fault" in r.why
    assert "no mocap_lost on cf1" in r.why


# ------------------------------------------------------------------------------- the strict judge
def test_the_judge_fails_a_drone_lifted_off_the_floor_it_had_reached_in_a_descent():
    # issue 17 #13: a 1 s dropout 5 cm up, the descent reached the floor, "mocap back" held it 0.1 m up
    touches = (("cf1", 1.9, "descent"),)
    relift = (("cf1", 2.41, "hold", "descent"),)
    r = judge(DROPOUT, _facts(_summary(failsafes=("mocap_lost", "mocap_back"), events=GOOD_EVENTS),
                              touches=touches, relifts=relift))
    assert not r.passed
    assert r.why == ("cf1 lifted off the floor again in hold at 2.41 s (it reached it in descent)",)
    # reaching the floor in the descent and staying there is the design
    assert judge(DROPOUT, _facts(_summary(failsafes=("mocap_lost", "mocap_back"), events=GOOD_EVENTS),
                                 touches=touches)).passed


def _step(monitor, t, z, state, reference=None, sp=None):
    out = SimpleNamespace(setpoint=sp, state=state, reference=reference)
    monitor(SimpleNamespace(t=t, outputs=(out,), positions=np.array([[0.0, 0.0, z]])))


def _monitor(requests=()):
    cfg = case_config(next(c for c in fault_cases() if c.phase == "tracking"))
    fleet = SimpleNamespace(config=cfg, pipelines=[])
    return _Monitor(SimpleNamespace(config=cfg, pipelines=[], fleet=fleet), requests)


def test_the_floor_monitor_watches_from_lift_off_not_from_0_2_m():
    m = _monitor()
    t = 0.0
    for z in (0.0, 0.02, LIFTOFF_M + 0.01, 0.07):             # the climb: 7 cm, never 0.2 m
        _step(m, t, z, FlightState.TAKEOFF)
        t += 0.01
    for z in (0.05, 0.03, 0.01, 0.0):                       # a blind descent to the floor
        _step(m, t, z, FlightState.DESCENT)
        t += 0.01
    assert m.touches == [("cf1", 0.06, "descent")] and m.relifts == []
    _step(m, t, 0.03, FlightState.HOLD)                     # below lift-off: not yet
    _step(m, t + 0.01, 0.06, FlightState.HOLD)              # "mocap back" → hold lifts it
    assert m.relifts == [("cf1", 0.09, "hold", "descent")]


def test_a_new_take_off_from_landed_is_not_a_relift():
    m = _monitor()
    seq = [(0.3, FlightState.LANDING), (0.0, FlightState.LANDING), (0.0, FlightState.LANDED),
           (0.0, FlightState.READY), (0.06, FlightState.TAKEOFF)]
    for k, (z, st) in enumerate(seq):
        _step(m, k * 0.01, z, st)
    assert m.touches == [("cf1", 0.01, "landing")] and m.relifts == []
    # ... but a landing that bounces off the floor (never landed) is one
    m = _monitor()
    for k, (z, st) in enumerate([(0.3, FlightState.LANDING), (0.0, FlightState.LANDING),
                                 (0.06, FlightState.LANDING)]):
        _step(m, k * 0.01, z, st)
    assert m.relifts == [("cf1", 0.02, "landing", "landing")]


def test_the_monitor_measures_tracking_only_while_the_drone_tracks():
    m = _monitor()
    _step(m, 0.00, 0.5, FlightState.MISSION, reference=(0.0, 0.0, 0.8))     # 0.3 m
    _step(m, 0.01, 0.5, FlightState.MISSION, reference=(0.0, 0.0, 0.6))     # 0.1 m
    _step(m, 0.02, 0.5, FlightState.DESCENT, reference=(0.0, 0.0, 2.0))     # blind: not tracked
    _step(m, 0.03, 0.5, FlightState.HOLD, reference=(0.0, 0.0, 0.5))        # 0 m
    tr = m.tracking()["cf1"]
    assert tr.max_m == pytest.approx(0.3) and tr.worst_t == 0.0 and tr.worst_state == "mission"
    assert tr.ticks == 3 and tr.rms_m == pytest.approx(math.sqrt((0.09 + 0.01) / 3), abs=1e-4)


def test_the_judge_bounds_tracking_by_the_clean_flight_and_the_allowance():
    good = _summary(failsafes=("mocap_lost", "mocap_back"), events=GOOD_EVENTS)
    within = {"cf1": Tracking(0.165 + 0.14, 0.108 + 0.07, 1400, 7.5, "hold")}
    r = judge(DROPOUT, _facts(good, tracking=within))
    assert r.passed, r.why
    assert r.tracking["cf1"]["bound_max_m"] == pytest.approx(0.165 + 0.15 + 0.002)
    # issue 17 #13: 0.58 m in a gust against 0.17 m clean passed; here 0.35 m against 0.165 + 0.15
    worse = {"cf1": Tracking(0.35, 0.15, 1400, 8.3, "mission")}
    r = judge(DROPOUT, _facts(good, tracking=worse))
    assert not r.passed
    assert r.why == ("cf1 tracking error 0.350 m at 8.30 s (mission) > 0.165 m clean + 0.150 m allowed",)
    # the RMS: the clean one plus half the allowance
    spread = {"cf1": Tracking(0.2, 0.2, 1400, 8.3, "mission")}
    r = judge(DROPOUT, _facts(good, tracking=spread))
    assert not r.passed and r.why[0].startswith("cf1 tracking RMS 0.200 m > 0.108 m clean + 0.075 m")
    # a landing begun early costs for all of it: its RMS may take the whole allowance
    assert judge(dataclasses.replace(DROPOUT, rms_allowance_m=0.15), _facts(good, tracking=spread)).passed
    # without a clean flight tracking is reported, not judged
    assert judge(DROPOUT, _facts(good, tracking=worse, clean=None)).passed


def test_a_failsafes_absolute_cost_is_judged_on_the_clean_floor_it_was_measured_against():
    # issue 19 follow-up: the 'model' input reference brought the clean helix from 0.169 m to 0.015 m;
    # a 1 s dropout's hold still costs what a hold costs (0.255 m, the reference at rest while the
    # drone sinks at 0.3 m/s), which failed against 0.015 m clean + 0.2 m allowed
    cases = {c.name: c for c in fault_cases()}
    dropout = cases["mocap_dropout_1s@tracking"]
    good = _summary(failsafes=("mocap_lost", "mocap_back"), events=GOOD_EVENTS)
    clean = {"cf1": Tracking(0.015, 0.009, 1400, 11.9, "mission")}
    hold = {"cf1": Tracking(0.255, 0.131, 1400, 9.37, "hold")}
    r = judge(dropout, _facts(good, tracking=hold, clean=clean))
    assert r.passed, r.why
    assert r.tracking["cf1"]["bound_max_m"] == pytest.approx(CLEAN_FLOOR_M + 0.2 + 0.002)
    assert r.tracking["cf1"]["bound_rms_m"] == pytest.approx(CLEAN_RMS_FLOOR_M + 0.1 + 0.002)
    # the floor does not hide a worse hold: past it plus the allowance still fails
    far = {"cf1": Tracking(0.45, 0.131, 1400, 9.6, "hold")}
    r = judge(dropout, _facts(good, tracking=far, clean=clean))
    assert not r.passed
    assert r.why[0].startswith("cf1 tracking error 0.450 m at 9.60 s (hold) > max(0.015, 0.17)")
    # a clean flight worse than the floor is its own base
    worse_clean = {"cf1": Tracking(0.3, 0.2, 1400, 11.9, "mission")}
    assert judge(dropout, _facts(good, tracking=far, clean=worse_clean)).tracking["cf1"]["bound_max_m"] \
        == pytest.approx(0.3 + 0.2 + 0.002)
    # packet loss, wind, a stop and refused API requests cost relative to the clean flight: no floor
    loss = cases["packet_loss_80pct@tracking"]
    plain = (_ev(0.2, "ready", "takeoff"), _ev(3.95, "takeoff", "mission"), _ev(9.8, "mission", "landing"),
             _ev(13.8, "landing", "landed"))
    lag = {"cf1": Tracking(0.2, 0.05, 1400, 9.2, "mission")}
    r = judge(loss, _facts(_summary(events=plain), tracking=lag, clean=clean))
    assert not r.passed and r.tracking["cf1"]["bound_max_m"] == pytest.approx(0.015 + 0.05 + 0.002)
    floored = {n for n, c in cases.items() if c.clean_floor}
    absolute = ("mocap_dropout", "radio_silence", "mocap_glitch", "land")
    assert all(c.clean_floor == (c.fault.startswith(absolute)
                                 or (c.fault.startswith("battery_sag") and c.expect_failsafe is not None))
               for c in cases.values()), sorted(floored)


def test_the_judge_fails_an_unexpected_failsafe():
    quiet = FaultCase("loss", "packet_loss", "20%", "tracking", (_fault("packet_loss", 7.0, None, 4.0, 0.2),),
                      tracking_allowance_m=0.05)
    plain = (_ev(0.2, "ready", "takeoff"), _ev(3.95, "takeoff", "mission"), _ev(9.8, "mission", "landing"),
             _ev(13.8, "landing", "landed"))
    assert judge(quiet, _facts(_summary(events=plain))).passed
    # a failsafe where none is due (issue 17 #13: nothing flagged it)
    fired = (*plain[:2], _ev(8.0, "mission", "descent", "estimator_unhealthy", "estimator unhealthy"),
             _ev(10.5, "descent", "landed", reason="blind descent complete"))
    r = judge(quiet, _facts(_summary(failsafes=("estimator_unhealthy",), events=fired)))
    assert not r.passed and r.why == ("cf1 unexpected estimator_unhealthy at 8.00 s (estimator unhealthy)",)
    # a dropout's mocap_lost → mocap_back is the design; anything else is not
    assert FOLLOWS["mocap_lost"] == ("mocap_back",) and FOLLOWS["link_lost"] == ("link_back",)
    extra = (*GOOD_EVENTS[:4], _ev(9.0, "hold", "landing", "battery_low", "battery low"),
             _ev(12.8, "landing", "landed"))
    r = judge(DROPOUT, _facts(_summary(failsafes=("mocap_lost", "mocap_back", "battery_low"), events=extra)))
    assert not r.passed and r.why == ("cf1 unexpected battery_low at 9.00 s (battery low)",)


def test_the_judge_fails_a_failsafe_on_a_drone_the_fault_did_not_hit():
    case = dataclasses.replace(DROPOUT, faults=(_fault("mocap_dropout", 7.0, "cf1", 1.0),))
    s = _summary(failsafes=("mocap_lost", "mocap_back"), events=GOOD_EVENTS)
    s["drones"]["cf2"] = dict(s["drones"]["cf1"], failsafes=["mocap_lost"])
    s["events"] = [*GOOD_EVENTS, _ev(7.4, "mission", "descent", "mocap_lost", drone="cf2"),
                   _ev(9.0, "descent", "landed", drone="cf2")]
    facts = dataclasses.replace(_facts(s), final_positions={"cf1": (0, 0, 0), "cf2": (1, 0, 0)},
                                start_heights={"cf1": 0.0, "cf2": 0.0})
    r = judge(case, facts)
    assert not r.passed and "cf2 unexpected mocap_lost at 7.40 s ()" in r.why


def test_the_judge_fails_a_drone_that_left_the_geofence():
    good = _summary(failsafes=("mocap_lost", "mocap_back"), events=GOOD_EVENTS)
    assert judge(DROPOUT, _facts(good, fence=0.03)).passed           # the station's own 5 cm slack
    r = judge(DROPOUT, _facts(good, fence=0.4))
    assert not r.passed and r.why == ("cf1 left the geofence by 0.40 m",)


API_CASE = FaultCase("api", "api request", "helix 9 m", "tracking", (),
                     requests=((7.0, json.dumps(API_TRAJECTORY)),), tracking_allowance_m=0.005)
PLAIN = (_ev(0.2, "ready", "takeoff"), _ev(3.95, "takeoff", "mission"), _ev(9.8, "mission", "landing"),
         _ev(13.8, "landing", "landed"))


def test_the_judge_passes_a_refused_api_request_and_fails_an_accepted_one():
    refused = ({"t": 7.0, "cmd": "set_trajectory", "accepted": False, "reply": "leaves the geofence"},)
    r = judge(API_CASE, _facts(_summary(events=PLAIN), api=refused))
    assert r.passed, r.why
    accepted = ({"t": 7.0, "cmd": "set_trajectory", "accepted": True, "reply": '{"drone": "cf1"}'},)
    r = judge(API_CASE, _facts(_summary(events=PLAIN), api=accepted))
    assert not r.passed and r.why[0].startswith("API set_trajectory at 7.00 s accepted")
    crashed = ({"t": 7.0, "cmd": "set_trajectory", "accepted": None, "reply": "handler raised KeyError"},)
    assert not judge(API_CASE, _facts(_summary(events=PLAIN), api=crashed)).passed
    r = judge(API_CASE, _facts(_summary(events=PLAIN)))                    # never sent
    assert not r.passed and r.why[0].startswith("API request at 7.00 s not sent")
    # refused, but the flight changed (a refused request must change nothing)
    moved = {"cf1": Tracking(0.2, 0.108, 1400, 7.5, "mission")}
    assert not judge(API_CASE, _facts(_summary(events=PLAIN), api=refused, tracking=moved)).passed


def test_the_monitor_sends_api_requests_through_the_station_handler_at_their_time():
    bad = json.dumps({"cmd": "fly_to_the_moon"})
    ok = json.dumps({"cmd": "status"})
    m = _monitor(requests=((0.05, ok), (0.02, bad)))
    for k in range(8):
        _step(m, k * 0.01, 0.5, FlightState.MISSION)
    assert [(a["t"], a["cmd"], a["accepted"]) for a in m.api] == [(0.02, "fly_to_the_moon", False),
                                                                  (0.05, "status", True)]
    assert "unknown cmd" in m.api[0]["reply"]


def test_the_wind_allowance_is_the_physics_of_the_tilt_limit():
    # a 0.1 N gust on the 27 g Crazyflie at the 25° limit: 0.87 m/s² left to brake with
    a = wind_allowance_m(0.1, 25.0)
    assert 0.45 < a < 0.55
    assert wind_allowance_m(0.1, 35.0) < wind_allowance_m(0.1, 30.0) < a       # more tilt, less drift
    assert wind_allowance_m(0.02, 25.0) < wind_allowance_m(0.05, 25.0) < 0.1
    assert wind_allowance_m(0.1, 20.0) == math.inf                             # it cannot hold 0.1 N


def test_the_new_cases_are_in_the_campaign():
    cases = {c.name: c for c in fault_cases()}
    near = cases["mocap_dropout_1s_near_floor@takeoff"]
    assert near.fault_start_s == NEAR_FLOOR_FAULT_S and near.expect_failsafe == "mocap_lost"
    assert {c.phase for c in cases.values() if c.row == "wind 0.1 N"} == set(PHASES)
    assert all(c.rms_allowance_m == c.tracking_allowance_m for c in cases.values() if c.fault == "land")
    glitch = cases["mocap_glitch_0.1m@tracking"]
    assert glitch.expect_failsafe == "mocap_lost" and glitch.faults[0].vector == (0.0, -0.1, 0.0)
    for name, request in (("api_add_obstacle_100m@tracking", API_OBSTACLE), ("api_helix_9m@tracking",
                                                                             API_TRAJECTORY)):
        api = cases[name]
        assert [json.loads(text) for _, text in api.requests] == [request]
        assert api.expect_failsafe is None and api.tracking_allowance_m <= 0.005
    assert all(c.tracking_allowance_m >= 0.0 for c in cases.values())


def test_tracking_is_compared_from_the_fault_on_and_the_rms_at_the_same_ticks():
    # the clean flight: a 0.8 m detour error before 9 s, 0.1 m after; the faulted flight tracks only
    # 9.00-9.02 s (then blind to the end), still in the detour's tail at 0.5 m
    clean = [(k / 100, 0.8 if k < 900 else 0.1, "mission") for k in range(0, 1500)]
    clean[900] = (9.0, 0.5, "mission")
    clean[901] = (9.01, 0.5, "mission")
    flown = [(k / 100, 0.8, "mission") for k in range(0, 900)] + [(9.0, 0.5, "mission"),
                                                                   (9.01, 0.5, "mission")]
    ref = clean_reference(clean, flown, 9.0)
    assert ref.max_m == 0.5 and ref.worst_t == 9.0          # from the fault on: not the 0.8 m before it
    assert ref.rms_m == 0.5 and ref.ticks == 2              # at the ticks the faulted flight tracked
    # ticks the clean flight did not track (it had landed) are left out
    assert clean_reference(clean, [*flown, (20.0, 0.3, "hold")], 9.0).ticks == 2
    assert clean_reference(clean, flown, 16.0) is None


def test_a_hold_begun_while_moving_stops_smoothly_instead_of_turning_back():
    """After a 1 s blind spell (and after a 1 s radio silence) the drone still moves at 0.3-0.4 m/s
    when the hold begins. Held at the point where it began, the reference model overshot by about
    V/Λ and the drone sat 0.25 m (0.45 m) off its hold point for 1.5 s; the hold now begins with a
    velocity-continuous stop and holds where that ends: within 8 cm of its reference throughout."""
    from groundstation.bench.bench_faults import fault_cases, run_case

    for name in ("mocap_dropout_1s@tracking", "radio_silence_1s@tracking"):
        case = next(c for c in fault_cases() if c.name == name)
        result = run_case(case, against_clean=False)     # the bound here is absolute
        assert result.final_states == {"cf1": "landed"} and not result.collisions, result
        assert result.tracking["cf1"]["max_m"] < 0.09, (name, result.tracking["cf1"])
