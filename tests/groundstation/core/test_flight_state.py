"""The per-drone flight state machine and its failsafes (groundstation/core/flight_state.py).

Pure object: every sample carries its own time, so the tests drive time explicitly.
"""

from __future__ import annotations

import json

import pytest

from groundstation.config.station_config import SafetyConfig
from groundstation.core.flight_state import (
    COMMANDS,
    GEOFENCE_MOCAP_SLACK_M,
    MOCAP_BACK_ON_FLOOR_M,
    TAKEOFF_TIMEOUT_S,
    FlightState,
    FlightStateMachine,
    HealthSample,
    Transition,
)

S = FlightState
SAFETY = SafetyConfig()  # mocap_timeout 0.25 s, hold 2 s, low battery 3.2 V for 1 s, ready 3.6 V, ...


def sample(t: float, **overrides) -> HealthSample:
    """A healthy tick at time ``t``: link up, fresh mocap, converged estimator, full battery, on the floor."""
    values = {
        "t": t,
        "link_up": True,
        "mocap_age_s": 0.01,
        "estimator_ready": True,
        "estimator_healthy": True,
        "battery_v": 4.0,
        "height_m": 0.0,
        "inside_geofence": True,
        "planner_fallback_s": 0.0,
        "takeoff_done": False,
        "mission_done": False,
        "landing_done": False,
    }
    values.update(overrides)
    return HealthSample(**values)


def machine(safety: SafetyConfig = SAFETY, autostart: bool = True) -> FlightStateMachine:
    return FlightStateMachine("cf1", safety, autostart=autostart)


def to_ready(m: FlightStateMachine, t: float = 0.0) -> float:
    m.step(sample(t))
    m.step(sample(t + 0.01))
    assert m.state is S.READY
    return t + 0.01


def to_mission(m: FlightStateMachine, t: float = 0.0) -> float:
    """Connected, ready, taken off (autostart) and in the mission at 1 m; returns the last tick's time."""
    t = to_ready(m, t)
    m.step(sample(t + 0.01))
    assert m.state is S.TAKEOFF
    m.step(sample(t + 2.0, height_m=1.0, takeoff_done=True))
    assert m.state is S.MISSION
    return t + 2.0


def fly(t: float, **overrides) -> HealthSample:
    """A healthy tick in flight at 1 m."""
    return sample(t, **{"height_m": 1.0, **overrides})


def one(transitions: list[Transition]) -> Transition:
    assert len(transitions) == 1, transitions
    return transitions[0]


# ------------------------------------------------------------------------------ nominal flight
def test_nominal_sequence_with_reasons():
    m = machine()
    assert m.state is S.DISCONNECTED
    steps = [
        (sample(0.0), S.DISCONNECTED, S.CONNECTED, "radio link up"),
        (sample(0.5), S.CONNECTED, S.READY, "estimator converged, mocap fresh, battery 4.00 V"),
        (sample(1.0), S.READY, S.TAKEOFF, "autostart"),
        (sample(3.0, height_m=1.0, takeoff_done=True), S.TAKEOFF, S.MISSION, "take-off height reached"),
        (sample(13.0, height_m=1.0, mission_done=True), S.MISSION, S.LANDING, "mission complete"),
        (sample(16.0, height_m=0.02, landing_done=True), S.LANDING, S.LANDED, "on the floor"),
    ]
    for h, old, new, reason in steps:
        tr = one(m.step(h))
        assert (tr.t, tr.drone, tr.old, tr.new) == (h.t, "cf1", old, new)
        assert (tr.reason, tr.failsafe) == (reason, None)
        assert m.state is new
        assert m.since == h.t
    assert m.failsafes == []
    # landed is the end of the flight: nothing further happens on healthy ticks
    assert m.step(sample(17.0, takeoff_done=True, mission_done=True)) == []
    assert m.state is S.LANDED


def test_a_step_changes_the_state_at_most_once_on_healthy_ticks():
    m = machine()
    m.step(sample(0.0))
    assert m.state is S.CONNECTED  # not straight through to ready or take-off


def test_states_wait_for_their_completion_flags():
    m = machine()
    t = to_mission(m)
    for k in range(1, 5):
        assert m.step(fly(t + k)) == []
    assert m.state is S.MISSION


def test_disconnected_stays_without_a_link():
    m = machine()
    assert m.step(sample(0.0, link_up=False)) == []
    assert m.state is S.DISCONNECTED


def test_link_down_on_the_ground_goes_back_to_disconnected():
    m = machine(autostart=False)
    t = to_ready(m)
    tr = one(m.step(sample(t + 0.01, link_up=False)))
    assert (tr.old, tr.new, tr.reason, tr.failsafe) == (S.READY, S.DISCONNECTED, "radio link down", None)


# ------------------------------------------------------------------------------ readiness
@pytest.mark.parametrize(
    ("overrides", "reason"),
    [
        ({"battery_v": 3.5}, "battery 3.5 V below 3.6 V"),
        ({"battery_v": None}, None),
        ({"mocap_age_s": 0.3}, "mocap stale (0.30 s)"),
        ({"mocap_age_s": float("inf")}, "mocap stale (inf s)"),
        ({"estimator_ready": False}, "estimator not converged"),
    ],
    ids=["battery-low", "battery-unknown", "mocap-stale", "mocap-none", "estimator-not-ready"],
)
def test_not_ready_unless_everything_is_fine(overrides, reason):
    m = machine()
    m.step(sample(0.0, **overrides))
    assert m.state is S.CONNECTED
    for k in range(1, 20):
        assert m.step(sample(k * 0.1, **overrides)) == []
    assert m.state is S.CONNECTED  # never ready, so never takes off

    # a ready drone that stops being ready goes back to connected, with the reason
    m2 = machine(autostart=False)
    t = to_ready(m2)
    tr = one(m2.step(sample(t + 0.01, **overrides)))
    assert (tr.old, tr.new) == (S.READY, S.CONNECTED)
    if reason is not None:
        assert tr.reason == reason


def test_ready_at_exactly_the_thresholds():
    m = machine()
    m.step(sample(0.0))
    tr = one(m.step(sample(0.1, battery_v=3.6, mocap_age_s=0.25)))
    assert tr.new is S.READY
    assert tr.reason == "estimator converged, mocap fresh, battery 3.60 V"


def test_without_autostart_a_ready_drone_waits_for_the_takeoff_command():
    m = machine(autostart=False)
    t = to_ready(m)
    for k in range(1, 50):
        assert m.step(sample(t + k * 0.1)) == []
    assert m.state is S.READY
    m.request("takeoff")
    assert m.state is S.READY  # a request is applied on the next tick
    tr = one(m.step(sample(t + 6.0)))
    assert (tr.old, tr.new, tr.reason) == (S.READY, S.TAKEOFF, "take-off requested")
    # the command is consumed: it does not linger
    m.step(sample(t + 7.0, height_m=1.0, takeoff_done=True))
    assert m.state is S.MISSION


def test_a_takeoff_requested_before_ready_does_not_fly():
    m = machine(autostart=False)
    m.step(sample(0.0))
    assert m.state is S.CONNECTED
    m.request("takeoff")
    m.step(sample(0.1, battery_v=3.4))
    assert m.state is S.CONNECTED
    m.step(sample(0.2))
    m.step(sample(0.3))
    assert m.state is S.READY


@pytest.mark.parametrize(
    "overrides", [{"estimator_ready": False}, {"battery_v": 3.4}], ids=["estimator", "battery"]
)
def test_a_takeoff_request_is_refused_when_the_current_sample_is_not_ready(overrides):
    m = machine(autostart=False)
    t = to_ready(m)
    m.request("takeoff")
    m.step(sample(t + 0.01, **overrides))
    assert m.state is not S.TAKEOFF


# ------------------------------------------------------------------------------ commands
def test_unknown_command_raises_and_names_it():
    m = machine()
    with pytest.raises(ValueError, match="'flip'") as info:
        m.request("flip")
    for known in COMMANDS:
        assert known in str(info.value)
    t = to_mission(m)
    assert m.step(fly(t + 0.01)) == []  # nothing was queued
    assert m.state is S.MISSION


@pytest.mark.parametrize(("command", "reason", "fast"), [
    ("land", "landing requested", False), ("land_now", "landing at once requested (faster)", True)])
def test_land_command_in_mission(command, reason, fast):
    m = machine()
    t = to_mission(m)
    m.request(command)
    tr = one(m.step(fly(t + 0.01)))
    assert (tr.old, tr.new, tr.reason, tr.failsafe) == (S.MISSION, S.LANDING, reason, None)
    assert m.fast_landing is fast


@pytest.mark.parametrize(("command", "state", "fast"), [
    ("land", S.LANDING, False), ("land_now", S.LANDING, True), ("hold", S.HOLD, False),
    ("emergency_stop", S.EMERGENCY, False)])
def test_a_command_parsed_at_run_time_acts_like_the_literal_in_flight(command, state, fast):
    # the API hands over strings it decoded from JSON: equal to the command names, not the same
    # objects, so the state machine must compare them by value
    parsed = json.loads(json.dumps(command))
    m = machine()
    t = to_mission(m)
    m.request(parsed)
    tr = one(m.step(fly(t + 0.01)))
    assert (tr.new, m.fast_landing) == (state, fast)


def test_ctrl_c_levels_land_then_land_faster_then_cut():
    """The three presses (groundstation/station/operator_commands.py): land; land at once (a landing in
    progress restarts at the fast speed); emergency stop."""
    m = machine()
    t = to_mission(m)
    m.request("land")
    tr = one(m.step(fly(t + 0.01)))
    assert (tr.new, m.fast_landing) == (S.LANDING, False)
    m.request("land_now")
    tr = one(m.step(fly(t + 0.5)))
    assert (tr.old, tr.new, tr.reason) == (S.LANDING, S.LANDING, "landing at once requested (faster)")
    assert m.fast_landing is True
    assert m.refusal("land_now") == "already landing"   # a fourth land_now changes nothing
    m.request("emergency_stop")
    tr = one(m.step(fly(t + 0.6)))
    assert (tr.new, tr.failsafe) == (S.EMERGENCY, "emergency_stop")


@pytest.mark.parametrize(("state", "command", "why"), [
    ("disconnected", "takeoff", "not connected (radio link down)"),
    ("connected", "takeoff", "not ready to take off (estimator not converged)"),
    ("takeoff", "takeoff", "already flying (takeoff)"),
    ("mission", "takeoff", "already flying (mission)"),
    ("landed", "takeoff", "has landed"),
    ("descent", "land", "descending blind"),
    ("landing", "land", "already landing"),
    ("landed", "land", "not flying (landed)"),
    ("ready", "hold", "hold needs take-off or mission, the drone is ready"),
    ("hold", "hold", "already holding"),
    ("link_lost", "land", "radio link lost"),
])
def test_a_command_that_would_do_nothing_is_refused_with_the_reason(state, command, why):
    m, t = _reach(state)
    if state == "connected":
        m.step(sample(t + 0.01, estimator_ready=False))
    assert m.state.value == state
    assert why in m.refusal(command)
    m.request(command)           # queued anyway (a schedule, Ctrl-C): dropped, counted and named
    before = m.state
    stay = {"disconnected": {"link_up": False, "height_m": 0.0}, "connected": {"estimator_ready": False},
            "landed": {"height_m": 0.0}, "descent": {"mocap_age_s": 0.5}, "link_lost": {"link_up": False},
            "ready": {"height_m": 0.0}}.get(state, {})
    m.step(fly(t + 0.02, **stay))
    assert m.dropped == 1 and m.last_dropped.startswith(command) and why in m.last_dropped
    assert m.state is before


@pytest.mark.parametrize(("state", "command"), [
    ("ready", "takeoff"), ("takeoff", "land"), ("mission", "hold"), ("hold", "land"), ("landing", "land_now"),
    ("descent", "emergency_stop")])
def test_a_command_that_applies_has_no_refusal(state, command):
    m, _ = _reach(state)
    assert m.refusal(command) is None


def test_hold_command_then_landing_after_hold_s():
    m = machine()
    t = to_mission(m)
    m.request("hold")
    tr = one(m.step(fly(t + 0.01)))
    assert (tr.new, tr.reason, tr.failsafe) == (S.HOLD, "hold requested", None)
    m.step(fly(t + 0.01 + SAFETY.hold_s - 0.01))
    assert m.state is S.HOLD
    tr = one(m.step(fly(t + 0.01 + SAFETY.hold_s)))
    assert (tr.new, tr.reason) == (S.LANDING, "hold over: landing")


def test_land_is_ignored_on_the_ground():
    m = machine(autostart=False)
    t = to_ready(m)
    m.request("land")
    assert m.step(sample(t + 0.01)) == []
    assert m.state is S.READY


# ------------------------------------------------------------------------------ mocap failsafe
def test_mocap_within_the_timeout_is_not_a_failsafe():
    m = machine()
    t = to_mission(m)
    assert m.step(fly(t + 0.1, mocap_age_s=0.2)) == []
    assert m.step(fly(t + 0.2, mocap_age_s=0.25)) == []
    assert m.state is S.MISSION


def test_mocap_lost_then_back_then_hold_then_landing():
    m = machine()
    t = to_mission(m)
    tr = one(m.step(fly(t + 1.0, mocap_age_s=0.3)))
    assert (tr.old, tr.new, tr.failsafe) == (S.MISSION, S.DESCENT, "mocap_lost")
    assert tr.reason == "mocap lost for 0.30 s: level attitude, controlled descent"
    # still blind: the descent goes on
    assert m.step(fly(t + 1.5, mocap_age_s=0.8, height_m=0.9)) == []
    assert m.state is S.DESCENT
    # mocap back: hold
    back = t + 2.0
    tr = one(m.step(fly(back, height_m=0.8)))
    assert (tr.old, tr.new, tr.failsafe) == (S.DESCENT, S.HOLD, "mocap_back")
    assert tr.reason == "mocap back: holding"
    m.step(fly(back + SAFETY.hold_s - 0.01, height_m=0.8))
    assert m.state is S.HOLD
    tr = one(m.step(fly(back + SAFETY.hold_s, height_m=0.8)))
    assert (tr.old, tr.new, tr.reason) == (S.HOLD, S.LANDING, "hold over: landing")
    one(m.step(fly(back + 6.0, height_m=0.0, landing_done=True)))
    assert m.state is S.LANDED
    assert m.failsafes == ["mocap_lost", "mocap_back"]


@pytest.mark.parametrize("state", ["takeoff", "hold", "landing"])
def test_mocap_lost_in_any_flying_state_descends(state):
    m = machine()
    t = to_ready(m)
    m.step(sample(t + 0.01))
    if state == "hold":
        m.step(fly(t + 1.0, takeoff_done=True))
        m.request("hold")
    elif state == "landing":
        m.request("land")
    m.step(fly(t + 1.5))
    assert m.state.value == state
    tr = one(m.step(fly(t + 2.0, mocap_age_s=1.0)))
    assert (tr.new, tr.failsafe) == (S.DESCENT, "mocap_lost")


def test_blind_descent_lands_after_height_over_speed_plus_margin():
    safety = SafetyConfig(descent_speed_mps=0.5)
    m = machine(safety)
    t = to_mission(m)
    t0 = t + 1.0
    m.step(fly(t0, mocap_age_s=0.5, height_m=1.0))
    assert m.state is S.DESCENT
    end = t0 + 1.0 / 0.5 + 1.5  # 2 s at 0.5 m/s from 1 m, and the 1.5 s margin
    for k in range(1, 35):
        m.step(fly(t0 + 0.1 * k, mocap_age_s=0.5 + 0.1 * k, height_m=None))
    assert m.state is S.DESCENT
    m.step(fly(end - 0.01, mocap_age_s=10.0, height_m=None))
    assert m.state is S.DESCENT
    tr = one(m.step(fly(end + 0.01, mocap_age_s=10.0, height_m=None)))
    assert (tr.old, tr.new, tr.reason) == (S.DESCENT, S.LANDED, "blind descent complete")


def test_blind_descent_without_a_height_estimate_assumes_two_metres():
    m = machine()
    t = to_mission(m)
    t0 = t + 1.0
    m.step(fly(t0, mocap_age_s=0.5, height_m=None))
    assert m.state is S.DESCENT
    end = t0 + 2.0 / SAFETY.descent_speed_mps + 1.5
    m.step(fly(end - 0.01, mocap_age_s=10.0, height_m=None))
    assert m.state is S.DESCENT
    m.step(fly(end + 0.01, mocap_age_s=10.0, height_m=None))
    assert m.state is S.LANDED


def test_estimator_unhealthy_descends_and_needs_it_healthy_to_hold():
    m = machine()
    t = to_mission(m)
    tr = one(m.step(fly(t + 1.0, estimator_healthy=False)))
    assert (tr.old, tr.new, tr.failsafe) == (S.MISSION, S.DESCENT, "estimator_unhealthy")
    assert tr.reason == "estimator unhealthy: level attitude, controlled descent"
    # mocap is fresh but the estimator still refuses updates: no hold yet
    assert m.step(fly(t + 1.5, estimator_healthy=False)) == []
    assert m.state is S.DESCENT
    tr = one(m.step(fly(t + 2.0)))
    assert (tr.new, tr.failsafe) == (S.HOLD, "mocap_back")


# ------------------------------------------------------------------------------ radio link
def test_link_lost_in_flight_then_back_airborne_holds():
    m = machine()
    t = to_mission(m)
    tr = one(m.step(fly(t + 1.0, link_up=False)))
    assert (tr.old, tr.new, tr.failsafe) == (S.MISSION, S.LINK_LOST, "link_lost")
    assert tr.reason == "radio link lost: the firmware's watchdog takes over"
    # while the link is down nothing else (mocap, battery) changes the state
    assert m.step(fly(t + 1.2, link_up=False, mocap_age_s=1.0, battery_v=3.0)) == []
    assert m.state is S.LINK_LOST
    tr = one(m.step(fly(t + 1.5, height_m=0.9)))
    assert (tr.old, tr.new, tr.failsafe) == (S.LINK_LOST, S.HOLD, "link_back")
    assert tr.reason == "radio link back, airborne"
    m.step(fly(t + 1.5 + SAFETY.hold_s, height_m=0.9))
    assert m.state is S.LANDING
    assert m.failsafes == ["link_lost", "link_back"]


@pytest.mark.parametrize("height", [0.05, 0.15], ids=["on-floor", "at-threshold"])
def test_link_back_on_the_floor_is_landed(height):
    m = machine()
    t = to_mission(m)
    m.step(fly(t + 1.0, link_up=False))
    tr = one(m.step(fly(t + 4.0, height_m=height)))
    assert (tr.old, tr.new, tr.failsafe) == (S.LINK_LOST, S.LANDED, "link_back")
    assert tr.reason == "radio link back, on the floor"


def test_link_back_judges_the_floor_by_fresh_mocap_not_by_an_estimate_that_drifted_in_the_silence():
    # the firmware stopped the motors during the silence; the estimate, fed the last command, says 3.3 m
    m = machine()
    t = to_mission(m)
    m.step(fly(t + 1.0, link_up=False))
    tr = one(m.step(fly(t + 4.0, height_m=3.3, mocap_height_m=0.02)))
    assert (tr.old, tr.new) == (S.LINK_LOST, S.LANDED)
    # and an airborne drone (by mocap) holds even if the estimate says it is on the floor
    m = machine()
    t = to_mission(m)
    m.step(fly(t + 1.0, link_up=False))
    tr = one(m.step(fly(t + 2.0, height_m=0.05, mocap_height_m=0.6)))
    assert (tr.old, tr.new) == (S.LINK_LOST, S.HOLD)
    # stale mocap: the estimate is all there is
    m = machine()
    t = to_mission(m)
    m.step(fly(t + 1.0, link_up=False))
    tr = one(m.step(fly(t + 2.0, height_m=0.05, mocap_height_m=0.6, mocap_age_s=1.0)))
    assert (tr.old, tr.new) == (S.LINK_LOST, S.LANDED)


def test_link_lost_during_a_blind_descent():
    m = machine()
    t = to_mission(m)
    m.step(fly(t + 1.0, mocap_age_s=0.5))
    assert m.state is S.DESCENT
    tr = one(m.step(fly(t + 1.1, mocap_age_s=0.6, link_up=False)))
    assert (tr.old, tr.new, tr.failsafe) == (S.DESCENT, S.LINK_LOST, "link_lost")


def test_link_back_airborne_but_blind_is_not_declared_landed():
    m = machine()
    t = to_mission(m)
    m.step(fly(t + 1.0, link_up=False))
    tr = one(m.step(fly(t + 1.3, height_m=1.0, mocap_age_s=0.3)))
    assert m.state is not S.LANDED
    # blind and not known to be on the floor: the level descent, not a hold on a stale position
    assert (tr.new, tr.failsafe) == (S.DESCENT, "link_back")


# ------------------------------------------------------------------------------ battery
def test_low_battery_for_low_battery_s_lands():
    m = machine()
    t = to_mission(m)
    t0 = t + 1.0
    assert m.step(fly(t0, battery_v=3.1)) == []
    assert m.step(fly(t0 + 0.5, battery_v=3.1)) == []
    assert m.step(fly(t0 + 0.99, battery_v=3.15)) == []
    assert m.state is S.MISSION
    tr = one(m.step(fly(t0 + SAFETY.low_battery_s, battery_v=3.1)))
    assert (tr.old, tr.new, tr.failsafe) == (S.MISSION, S.LANDING, "battery_low")
    assert tr.reason == "battery low (3.10 V < 3.2 V): landing"
    # landing already: no repeated failsafe while the battery stays low
    assert m.step(fly(t0 + 2.0, battery_v=3.0)) == []
    assert m.failsafes == ["battery_low"]


def test_a_shorter_battery_dip_does_not_land_and_restarts_the_timer():
    m = machine()
    t = to_mission(m)
    t0 = t + 1.0
    m.step(fly(t0, battery_v=3.1))
    m.step(fly(t0 + 0.9, battery_v=3.1))
    m.step(fly(t0 + 1.0, battery_v=3.3))  # recovered
    m.step(fly(t0 + 1.1, battery_v=3.1))
    m.step(fly(t0 + 2.0, battery_v=3.1))  # 0.9 s into the second dip, 2 s after the first began
    assert m.state is S.MISSION
    assert m.failsafes == []
    m.step(fly(t0 + 2.1, battery_v=3.1))
    assert m.state is S.LANDING


def test_battery_at_the_threshold_is_not_low():
    m = machine()
    t = to_mission(m)
    for k in range(30):
        m.step(fly(t + 0.1 * k, battery_v=SAFETY.low_battery_v))
    assert m.state is S.MISSION


# ------------------------------------------------------------------------------ geofence, planner
def test_geofence_breach_holds_then_lands():
    m = machine()
    t = to_mission(m)
    tr = one(m.step(fly(t + 1.0, inside_geofence=False)))
    assert (tr.old, tr.new, tr.failsafe) == (S.MISSION, S.HOLD, "geofence")
    assert tr.reason == "geofence breach: braking, then landing"
    # still outside while braking: no new failsafe, the hold ends on time
    assert m.step(fly(t + 1.5, inside_geofence=False)) == []
    tr = one(m.step(fly(t + 1.0 + SAFETY.hold_s, inside_geofence=False)))
    assert (tr.new, tr.reason) == (S.LANDING, "hold over: landing")
    assert m.failsafes == ["geofence"]


def test_geofence_breach_while_landing_restarts_the_landing_from_inside():
    m = machine()
    t = to_mission(m)
    m.request("land")
    m.step(fly(t + 0.5))
    tr = one(m.step(fly(t + 1.0, inside_geofence=False)))
    assert (tr.old, tr.new, tr.failsafe) == (S.LANDING, S.LANDING, "geofence")
    assert tr.reason == "geofence breach while landing: landing from inside"
    assert m.step(fly(t + 1.1, inside_geofence=False)) == []   # once per breach, not per tick


def test_geofence_breach_while_holding_lands():
    m = machine()
    t = to_mission(m)
    m.request("hold")
    m.step(fly(t + 0.1))
    tr = one(m.step(fly(t + 0.5, inside_geofence=False)))
    assert (tr.old, tr.new, tr.failsafe) == (S.HOLD, S.LANDING, "geofence")


def test_a_breach_from_mission_does_not_escalate_while_the_drone_is_still_outside():
    """The hold a breach starts takes the drone back inside over a few ticks: those ticks outside are
    the same breach, not a new one that would turn the hold into a landing at once."""
    m = machine()
    t = to_mission(m)
    assert one(m.step(fly(t + 1.0, inside_geofence=False))).new is S.HOLD
    for k in range(1, 20):
        assert m.step(fly(t + 1.0 + 0.01 * k, inside_geofence=False)) == []
    assert m.state is S.HOLD and m.geofence_breaches == 1
    m.step(fly(t + 1.3))                                    # back inside
    tr = one(m.step(fly(t + 1.4, inside_geofence=False)))     # out again: a second breach
    assert (tr.new, tr.failsafe, m.geofence_breaches) == (S.LANDING, "geofence", 2)


def test_geofence_breach_during_the_blind_descent_is_an_event_and_the_descent_goes_on():
    m = machine()
    t = to_mission(m)
    m.step(fly(t + 0.5, estimator_healthy=False))
    assert m.state is S.DESCENT
    # the dead-reckoned estimate leaving the fence is not a breach (blind, it drifts)
    assert m.step(fly(t + 0.55, estimator_healthy=False, inside_geofence=False)) == []
    # fresh mocap seeing the drone out is
    tr = one(m.step(fly(t + 0.6, estimator_healthy=False, inside_geofence=False, mocap_outside_m=0.1)))
    assert (tr.old, tr.new, tr.failsafe) == (S.DESCENT, S.DESCENT, "geofence")
    assert m.failsafes == ["estimator_unhealthy", "geofence"]


@pytest.mark.parametrize("state", ["takeoff", "mission", "hold", "landing", "descent"])
def test_a_drone_mocap_sees_past_the_cutoff_has_its_motors_cut_in_every_airborne_state(state):
    m, t = _reach(state)
    assert m.state.value == state
    assert m.step(fly(t + 0.01, mocap_outside_m=SAFETY.geofence_cutoff_m - 0.01,
                      estimator_healthy=state != "descent", mocap_age_s=0.01)) == [] \
        or m.state is not S.EMERGENCY
    tr = one(m.step(fly(t + 0.02, mocap_outside_m=SAFETY.geofence_cutoff_m, mocap_age_s=0.01,
                        estimator_healthy=state != "descent")))
    assert (tr.new, tr.failsafe) == (S.EMERGENCY, "geofence_cutoff")
    assert "outside the geofence" in tr.reason


# ------------------------------------------------------------------------------ take-off
def test_takeoff_ends_at_the_height_not_on_the_clock_and_fails_after_the_timeout():
    m = machine()
    t = to_ready(m)
    m.step(sample(t + 0.01))
    assert m.state is S.TAKEOFF
    # the climb's clock ran out with the drone still low: no mission yet
    assert m.step(sample(t + 3.0, height_m=0.02, takeoff_overdue_s=0.5)) == []
    assert m.state is S.TAKEOFF
    tr = one(m.step(sample(t + 3.0 + TAKEOFF_TIMEOUT_S, height_m=0.02,
                           takeoff_overdue_s=TAKEOFF_TIMEOUT_S)))
    assert (tr.old, tr.new, tr.failsafe) == (S.TAKEOFF, S.LANDING, "takeoff_failed")
    assert "take-off height not reached" in tr.reason and "0.02 m" in tr.reason


# ------------------------------------------------------------------------------ mocap back on the floor
def test_mocap_back_after_a_blind_descent_reached_the_floor_lands_rather_than_holds():
    m = machine()
    t = to_ready(m)
    m.step(sample(t + 0.01))                                          # take-off
    m.step(sample(t + 0.5, height_m=0.05, mocap_age_s=0.3))          # lost at 5 cm
    assert m.state is S.DESCENT
    tr = one(m.step(sample(t + 1.5, height_m=0.0, mocap_height_m=MOCAP_BACK_ON_FLOOR_M - 0.01)))
    assert (tr.old, tr.new, tr.reason, tr.failsafe) == (S.DESCENT, S.LANDED, "mocap back, on the floor",
                                                        "mocap_back")


def test_mocap_back_in_the_air_during_a_blind_descent_holds():
    m = machine()
    t = to_mission(m)
    m.step(fly(t + 0.5, mocap_age_s=0.3))
    tr = one(m.step(fly(t + 1.0, mocap_height_m=0.6)))
    assert (tr.new, tr.reason) == (S.HOLD, "mocap back: holding")


def test_planner_fallback_exceeded_lands():
    m = machine()
    t = to_mission(m)
    assert m.step(fly(t + 1.0, planner_fallback_s=0.9)) == []
    assert m.state is S.MISSION
    tr = one(m.step(fly(t + 1.1, planner_fallback_s=1.0)))
    assert (tr.old, tr.new, tr.failsafe) == (S.MISSION, S.LANDING, "planner_fallback")
    assert tr.reason == "planner braking for 1.0 s: landing"


def test_planner_fallback_ends_a_hold_early():
    m = machine()
    t = to_mission(m)
    m.step(fly(t + 1.0, inside_geofence=False))
    assert m.state is S.HOLD
    tr = one(m.step(fly(t + 1.5, planner_fallback_s=1.2)))
    assert (tr.old, tr.new, tr.failsafe) == (S.HOLD, S.LANDING, "planner_fallback")


# ------------------------------------------------------------------------------ emergency
def _reach(state: str) -> tuple[FlightStateMachine, float]:
    m = machine(autostart=state != "ready")
    if state == "disconnected":
        return m, 0.0
    if state == "connected":
        m.step(sample(0.0))
        return m, 0.0
    if state == "ready":
        return m, to_ready(m)
    if state == "takeoff":
        t = to_ready(m)
        m.step(sample(t + 0.01))
        return m, t + 0.01
    t = to_mission(m)
    if state == "hold":
        m.request("hold")
    elif state == "landing":
        m.request("land")
    elif state == "descent":
        m.step(fly(t + 0.5, mocap_age_s=0.5))
        return m, t + 0.5
    elif state == "link_lost":
        m.step(fly(t + 0.5, link_up=False))
        return m, t + 0.5
    elif state == "landed":
        m.request("land")
        m.step(fly(t + 0.5))
        m.step(fly(t + 1.0, height_m=0.0, landing_done=True))
        return m, t + 1.0
    m.step(fly(t + 0.5))
    return m, t + 0.5


EMERGENCY_FROM = [
    "disconnected",
    "connected",
    "ready",
    "takeoff",
    "mission",
    "hold",
    "landing",
    "descent",
    "link_lost",
    "landed",
]


@pytest.mark.parametrize("state", EMERGENCY_FROM)
def test_emergency_stop_from_any_state_is_terminal(state):
    m, t = _reach(state)
    assert m.state.value == state
    m.request("emergency_stop")
    tr = one(m.step(fly(t + 0.1)))
    assert (tr.old.value, tr.new, tr.failsafe) == (state, S.EMERGENCY, "emergency_stop")
    assert tr.reason == "emergency stop requested"
    assert m.failsafes[-1] == "emergency_stop"
    # nothing leaves emergency: commands, completion flags, failsafe conditions, link changes
    ticks = [
        sample(t + 1.0),
        sample(t + 2.0, takeoff_done=True, mission_done=True, landing_done=True),
        fly(t + 3.0, link_up=False),
        fly(t + 4.0, mocap_age_s=5.0, battery_v=2.9, inside_geofence=False, planner_fallback_s=9.0),
        sample(t + 20.0),
    ]
    for k, h in enumerate(ticks):
        m.request(COMMANDS[k % len(COMMANDS)])
        m.request("takeoff")
        assert m.step(h) == []
        assert m.state is S.EMERGENCY
    assert m.notify_stop_due(t + 100.0) is False


# ------------------------------------------------------------------------------ after landing
def test_notify_stop_is_due_once_landed_zero_thrust_s_after_landing():
    m = machine()
    t = to_mission(m)
    assert m.notify_stop_due(t) is False  # flying
    m.step(fly(t + 1.0, mission_done=True))
    landed = t + 4.0
    m.step(fly(landed, height_m=0.0, landing_done=True))
    assert m.state is S.LANDED
    assert m.notify_sent is False
    assert m.notify_stop_due(landed) is False
    assert m.notify_stop_due(landed + SAFETY.landed_zero_thrust_s - 0.01) is False
    assert m.notify_stop_due(landed + SAFETY.landed_zero_thrust_s) is True
    assert m.notify_sent is True
    assert m.notify_stop_due(landed + SAFETY.landed_zero_thrust_s + 0.01) is False
    assert m.notify_stop_due(landed + 100.0) is False


def test_notify_stop_after_a_blind_descent_counts_from_touchdown():
    safety = SafetyConfig(landed_zero_thrust_s=3.0)
    m = machine(safety)
    t = to_mission(m)
    m.step(fly(t + 1.0, mocap_age_s=0.5, height_m=0.3))
    landed = t + 1.0 + 0.3 / safety.descent_speed_mps + 1.5 + 0.01
    m.step(fly(landed, mocap_age_s=9.0, height_m=None))
    assert m.state is S.LANDED
    assert m.notify_stop_due(landed + 2.9) is False
    assert m.notify_stop_due(landed + 3.0) is True


def test_notify_stop_is_never_due_before_landing():
    m = machine(autostart=False)
    t = to_ready(m)
    assert m.notify_stop_due(t + 100.0) is False
    assert m.notify_sent is False


# ------------------------------------------------------------------------------ bookkeeping
def test_time_in_state_accumulates():
    m = machine()
    ticks = [
        sample(0.0),  # → connected
        sample(1.0),  # 1 s connected → ready
        sample(3.0),  # 2 s ready → takeoff
        sample(4.5, height_m=1.0, takeoff_done=True),  # 1.5 s takeoff → mission
        fly(6.0),
        fly(10.5, mission_done=True),  # 6 s mission → landing
        fly(12.0, height_m=0.0, landing_done=True),  # 1.5 s landing → landed
        sample(13.0),
        sample(15.0),  # 3 s landed
    ]
    for h in ticks:
        m.step(h)
    assert m.time_in_state == pytest.approx(
        {"connected": 1.0, "ready": 2.0, "takeoff": 1.5, "mission": 6.0, "landing": 1.5, "landed": 3.0}
    )
    assert "disconnected" not in m.time_in_state  # the first tick has no interval before it


def test_time_in_state_counts_a_state_revisited():
    m = machine(autostart=False)
    m.step(sample(0.0))  # connected
    m.step(sample(1.0))  # 1 s connected → ready
    m.step(sample(2.0, battery_v=3.5))  # 1 s ready → connected
    m.step(sample(4.0))  # 2 s connected → ready
    m.step(sample(4.5))  # 0.5 s ready
    assert m.time_in_state == pytest.approx({"connected": 3.0, "ready": 1.5})


def test_time_never_runs_backwards():
    m = machine(autostart=False)
    m.step(sample(5.0))
    m.step(sample(4.0))
    assert m.time_in_state.get("connected", 0.0) == 0.0


# ------------------------------------------------------------------ sidestep before a blind descent
def _blind_descent(m: FlightStateMachine, t0: float, height_m: float = 1.0) -> None:
    m.step(fly(t0, mocap_age_s=0.5, height_m=height_m))
    assert m.state is S.DESCENT


def _landed_at(m: FlightStateMachine, t0: float, end: float, closed_loop: bool = False) -> None:
    """The descent goes on just before ``end`` and ends just after it (blind ticks, no floor seen)."""
    blind = {"mocap_age_s": 10.0, "height_m": None, "descent_closed_loop": closed_loop}
    m.step(fly(end - 0.01, **blind))
    assert m.state is S.DESCENT
    tr = one(m.step(fly(end + 0.01, **blind)))
    assert (tr.old, tr.new, tr.reason) == (S.DESCENT, S.LANDED, "blind descent complete")


def test_a_sidestep_lengthens_the_open_loop_blind_descent_by_its_duration():
    safety = SafetyConfig(descent_speed_mps=0.5)
    m = machine(safety)
    t0 = to_mission(m) + 1.0
    _blind_descent(m, t0)
    m.extend_descent(0.8)
    _landed_at(m, t0, t0 + 1.0 / 0.5 + 1.5 + 0.8)  # height / speed + margin + the sidestep


def test_a_sidestep_lengthens_the_closed_loop_backstop_by_its_duration():
    safety = SafetyConfig(descent_speed_mps=0.5)
    m = machine(safety)
    t0 = to_mission(m) + 1.0
    _blind_descent(m, t0)
    m.extend_descent(0.8)
    # the backstop runs at half the speed: 1 m / 0.25 m/s + margin, then the sidestep
    _landed_at(m, t0, t0 + 1.0 / 0.25 + 1.5 + 0.8, closed_loop=True)


@pytest.mark.parametrize("seconds", [0.0, -0.8, float("nan"), float("inf")])
def test_a_sidestep_of_no_or_a_bad_duration_leaves_the_descent_timer(seconds):
    safety = SafetyConfig(descent_speed_mps=0.5)
    m = machine(safety)
    t0 = to_mission(m) + 1.0
    _blind_descent(m, t0)
    m.extend_descent(seconds)
    _landed_at(m, t0, t0 + 1.0 / 0.5 + 1.5)



@pytest.mark.parametrize("where", ["ready", "landed"])
def test_an_emergency_stop_parsed_at_run_time_applies_on_the_ground_too(where):
    m, t = _reach(where)
    parsed = json.loads('"emergency_stop"')
    assert m.refusal(parsed) is None
    m.request(parsed)
    tr = one(m.step(sample(t + 0.01)))
    assert (tr.new, tr.failsafe) == (S.EMERGENCY, "emergency_stop")


@pytest.mark.parametrize("closed_loop", [False, True])
def test_a_blind_descent_from_below_the_start_height_runs_for_the_margin_only(closed_loop):
    # an estimate that sank below the start (a drifting dead-reckoning): no negative flight time
    m = machine()
    t0 = to_mission(m) + 1.0
    _blind_descent(m, t0, height_m=-0.4)
    _landed_at(m, t0, t0 + 1.5, closed_loop=closed_loop)


def test_fresh_mocap_at_the_slack_past_the_fence_is_no_breach_in_the_blind_descent():
    m = machine()
    t0 = to_mission(m) + 1.0
    _blind_descent(m, t0)
    # mocap back for one frame but the estimator still unhealthy: the descent goes on, and a pose
    # exactly the slack outside the fence is not a breach (just past it is)
    at_slack = fly(t0 + 0.1, mocap_age_s=0.01, estimator_healthy=False,
                   mocap_outside_m=GEOFENCE_MOCAP_SLACK_M)
    assert m.step(at_slack) == [] and m.geofence_breaches == 0
    past = fly(t0 + 0.2, mocap_age_s=0.01, estimator_healthy=False,
               mocap_outside_m=GEOFENCE_MOCAP_SLACK_M + 0.001)
    tr = one(m.step(past))
    assert (tr.new, tr.failsafe, m.geofence_breaches) == (S.DESCENT, "geofence", 1)
