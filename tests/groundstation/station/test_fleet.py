"""The fleet shell (groundstation/station/fleet.py): one entry for every pipeline input, recorded in
order; a tick's records, recorder calls, clearance, observers and done test; the airborne rule;
and the operator's and the API's requests through the same entry. Unit level with fakes of the
pipeline where the pipeline's own behaviour is not the point; one short lockstep flight."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest

from groundstation.api.station_commands import ApiError, StationCommands
from groundstation.config.station_config import FaultConfig, TrajectoryConfig, parse_config
from groundstation.control.vehicle.thrust_map import LinearThrustMap
from groundstation.core.flight_state import FlightState, Transition
from groundstation.core.pipeline_inputs import (
    GotoRequest,
    LinkChange,
    ObstacleUpdate,
    OperatorRequest,
    PoseSample,
    TelemetrySample,
    Tick,
    TrajectoryRequest,
)
from groundstation.core.pipeline_outputs import TickOutput
from groundstation.drivers.crazyradio.messages import ZERO_SETPOINT
from groundstation.planning.scene.obstacles import Ellipsoid
from groundstation.station.fleet import (
    AIRBORNE_HEIGHT_M,
    DONE_GRACE_S,
    FleetShell,
    Observation,
    airborne,
)
from groundstation.station.lockstep_sim import LockstepSimulation
from groundstation.station.operator_commands import OperatorCommands

S = FlightState


def _config(n: int = 2, obstacles=(), **extra):
    return parse_config({
        "drones": [{"name": f"cf{i + 1}", "uri": f"sim://cf{i + 1}", "start": [float(i), 0.0, 0.0],
                    "trajectory": {"kind": "hover", "duration_s": 0.5}} for i in range(n)],
        "obstacles": [{"centre": list(c), "half_axes": list(h)} for c, h in obstacles],
        **extra,
    }, "<test>", name="fleet-test")


def _fleet(cfg) -> FleetShell:
    return FleetShell(cfg, [LinearThrustMap()] * len(cfg.drones))


class _Recorder:
    """A FleetRecorder that keeps every call, in order."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def input(self, drone, msg):
        self.calls.append(("in", drone, msg))

    def output(self, drone, out):
        self.calls.append(("out", drone, out))

    def event(self, transition):
        self.calls.append(("event", transition))

    def loop_timing(self, t, tick_ms, lateness_ms):
        self.calls.append(("loop", t, tuple(tick_ms), lateness_ms))

    def natnet_datagram(self, data, received_s, channel):
        self.calls.append(("raw", received_s))


class _FakePipeline:
    """What the shell reads of a pipeline, with a scripted tick: ``outputs(t)`` gives its TickOutput."""

    def __init__(self, drone, script, journal: list, obstacles: tuple = ()) -> None:
        self.name, self.drone = drone.name, drone
        self.state = S.CONNECTED
        self.fsm = SimpleNamespace(notify_sent=False, failsafes=[], time_in_state={})
        self.counters = SimpleNamespace(plan_fallbacks=0, tick_errors=0)
        self.obstacles = obstacles
        self.link_up = True
        self.pose: PoseSample | None = None
        self.script, self.journal = script, journal

    def handle(self, msg):
        self.journal.append(("pipe", self.name, msg))
        if isinstance(msg, PoseSample):
            self.pose = msg
        if isinstance(msg, Tick):
            out = self.script(self, msg.t)
            self.state = out.state
            return out
        return None


def _faked(cfg, script, journal):
    fleet = _fleet(cfg)
    fleet.pipelines[:] = [_FakePipeline(d, script, journal, cfg.obstacles) for d in cfg.drones]
    return fleet


def _at_start(fleet, heights=None) -> Observation:
    pos = np.array([d.start for d in fleet.config.drones], float)
    if heights is not None:
        pos[:, 2] = heights
    return Observation(pos, np.tile([1.0, 0.0, 0.0, 0.0], (len(pos), 1)), (4.0,) * len(pos))


# ------------------------------------------------------------------------------ the one entry

def test_every_input_goes_through_submit_recorded_before_the_pipeline_gets_it():
    cfg = _config(1)
    fleet = _fleet(cfg)
    p = fleet.pipelines[0]
    journal: list = []
    recorder = _Recorder()
    recorder.calls = journal                          # one journal for both sides: their order
    handle = p.handle

    def spy(msg):
        journal.append(("pipe", p.name, msg))
        return handle(msg)

    p.handle = spy
    fleet.recorder = recorder
    msgs = [LinkChange(True), TelemetrySample(0.0, 4.1),
            TelemetrySample(0.0, 4.1, (0.0, 0.0, 0.1), (0.0, 0.0, 9.8)),
            PoseSample(0.01, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)), OperatorRequest("takeoff"),
            ObstacleUpdate((Ellipsoid((2.0, 2.0, 1.0), (0.2, 0.2, 0.2)),)), Tick(0.02)]
    outs = [fleet.submit(0, m) for m in msgs]
    assert outs[:-1] == [None] * (len(msgs) - 1) and outs[-1].t == 0.02      # a tick returns its output
    expected = []
    for m in msgs:
        expected += [("in", "cf1", m), ("pipe", "cf1", m)]
    assert journal == expected
    assert fleet.records[0].poses == 1
    assert p.obstacles == msgs[5].obstacles and p.link_up


def test_a_goto_or_trajectory_refused_outside_the_mission_is_not_recorded():
    fleet = _fleet(_config(1))
    recorder = _Recorder()
    fleet.recorder = recorder
    with pytest.raises(ValueError, match="cf1 is disconnected: goto needs the mission state"):
        fleet.submit(0, GotoRequest((0.5, 0.5, 1.0), 0.5))
    with pytest.raises(ValueError, match="trajectory needs the mission state"):
        fleet.submit(0, TrajectoryRequest(TrajectoryConfig()))
    assert recorder.calls == []


def test_the_operator_and_the_api_ask_through_the_one_entry_with_the_same_refusals():
    cfg = _config(2)
    fleet = _fleet(cfg)
    recorder = _Recorder()
    fleet.recorder = recorder
    operator = OperatorCommands(fleet, (FaultConfig("land", 1.0, 0.0, "cf2"),))
    operator.apply(0.5)
    operator.interrupt()
    operator.apply(1.0)
    assert [(c[1], c[2]) for c in recorder.calls] == [
        ("cf1", OperatorRequest("land")), ("cf2", OperatorRequest("land")),       # the Ctrl-C
        ("cf2", OperatorRequest("land"))]                                          # the schedule
    recorder.calls.clear()
    commands = StationCommands(fleet)
    with pytest.raises(ApiError, match=r"^takeoff refused: cf1 "):
        commands({"cmd": "takeoff", "drone": "cf1"})
    with pytest.raises(ApiError, match=r"^goto refused: cf1 is disconnected: goto needs the mission state"):
        commands({"cmd": "goto", "drone": "cf1", "position": [0.5, 0.5, 1.0]})
    assert recorder.calls == []                                      # refused: nothing reached a pipeline
    reply = commands({"cmd": "add_obstacle", "name": "box", "centre": [1.0, 1.0, 1.0],
                      "half_axes": [0.2, 0.2, 0.2]})
    assert reply == {"obstacles": ["box"]}
    assert [(c[0], c[1], type(c[2])) for c in recorder.calls] == [("in", "cf1", ObstacleUpdate),
                                                                  ("in", "cf2", ObstacleUpdate)]
    assert all(p.obstacles == recorder.calls[0][2].obstacles for p in fleet.pipelines)


# ------------------------------------------------------------------------------ a tick

def _flying_script(error_m: float = 0.0):
    def script(p, t):
        ref = (p.drone.start[0] + error_m, p.drone.start[1], 1.0)
        tr = (Transition(t, p.name, p.state, S.MISSION, "test"),) if p.state is not S.MISSION else ()
        return TickOutput(t, S.MISSION, ZERO_SETPOINT, transitions=tr, reference=ref)
    return script


def test_a_tick_records_times_deliveries_outputs_and_transitions_in_order():
    cfg = _config(2)
    journal: list = []
    fleet = _faked(cfg, _flying_script(), journal)
    recorder = _Recorder()
    fleet.recorder = recorder
    verdicts = {0: True, 1: False}
    delivered: list = []

    def deliver(i, out):
        journal.append(("deliver", i, out.t))
        delivered.append(i)
        return verdicts[i]

    fleet.begin(10.0)
    done = fleet.step(0.0, deliver, lambda: _at_start(fleet, [1.0, 1.0]), lateness_s=0.002,
                      before_tick=lambda i: journal.append(("before", i)))
    assert not done and delivered == [0, 1]
    assert [j[0] for j in journal] == ["before", "pipe", "deliver", "before", "pipe", "deliver"]
    kinds = [(c[0], c[1] if c[0] in ("in", "out") else None) for c in recorder.calls]
    assert kinds == [("in", "cf1"), ("out", "cf1"), ("event", None), ("in", "cf2"), ("out", "cf2"),
                     ("event", None), ("loop", None)]
    assert recorder.calls[-1][1:] == (0.0, ("cf1", "cf2"), 2.0)       # lateness in ms
    r1, r2 = fleet.records
    assert (r1.setpoints_sent, r1.setpoints_lost, r2.setpoints_sent, r2.setpoints_lost) == (1, 0, 0, 1)
    assert r1.tick_s.count == r2.tick_s.count == 1 and r1.tick_s.last > 0.0
    assert [e.new for e in fleet.events] == [S.MISSION, S.MISSION]


def test_a_tick_late_by_more_than_the_period_is_a_deadline_miss():
    fleet = _faked(_config(1), _flying_script(), [])
    fleet.begin(1.0)
    fleet.step(0.0, lambda i, out: True, lambda: _at_start(fleet), lateness_s=0.0)
    fleet.step(0.01, lambda i, out: True, lambda: _at_start(fleet), lateness_s=fleet.dt)
    assert fleet.records[0].deadline_misses == 1
    assert fleet.summary("realtime", 0.02)["drones"]["cf1"]["deadline_misses"] == 1


def test_tracking_error_is_measured_in_the_mission_from_measured_positions_only():
    cfg = _config(2)
    fleet = _faked(cfg, _flying_script(error_m=0.3), [])
    fleet.begin(1.0)
    for k in range(3):
        seen = _at_start(fleet, [1.0, 1.0])
        # cf2 has no pose (real time before its first): no error from a position that was not measured
        seen = dataclasses.replace(seen, measured=(True, False))
        fleet.step(k * 0.01, lambda i, out: True, lambda seen=seen: seen)
    s = fleet.summary("lockstep", 0.03)["drones"]
    assert s["cf1"]["rmse_m"] == pytest.approx(0.3) and s["cf1"]["max_error_m"] == pytest.approx(0.3)
    assert s["cf2"]["rmse_m"] is None


def test_observers_get_every_tick_and_progress_comes_every_100_ticks():
    fleet = _faked(_config(1), _flying_script(), [])
    views, calls = [], []
    fleet.observers.append(views.append)
    fleet.begin(5.0, lambda t, total: calls.append((round(t, 2), total)))
    seen = _at_start(fleet, [1.0])
    for k in range(250):
        fleet.step(k * 0.01, lambda i, out: True, lambda: seen)
    assert len(views) == 250 and views[0].outputs[0].state is S.MISSION
    assert views[0].positions is not seen.positions                     # a copy: the loop's is its own
    assert views[-1].battery_v == (4.0,) and views[-1].mocap_age_s == (math.inf,)
    assert calls == [(0.0, 5.0), (1.0, 5.0), (2.0, 5.0)]


# ------------------------------------------------------------------------------ airborne and done

def test_airborne_is_a_flying_state_or_measured_above_the_start():
    assert airborne(S.MISSION, 0.0, 0.0) and airborne(S.DESCENT, 0.0, 0.0)
    # stopped in the air (emergency, link lost): airborne until it is down
    assert airborne(S.EMERGENCY, 0.8, 0.0) and airborne(S.LINK_LOST, 0.3 + AIRBORNE_HEIGHT_M + 1e-6, 0.3)
    assert not airborne(S.EMERGENCY, AIRBORNE_HEIGHT_M, 0.0)             # on the floor (5 cm is not above)
    assert not airborne(S.LANDED, 0.02, 0.0) and not airborne(S.READY, 0.3, 0.3)


def test_a_drone_stopped_in_the_air_counts_in_the_clearance_and_one_on_the_floor_does_not():
    cfg = _config(1, obstacles=[((1.0, 0.0, 0.3), (0.2, 0.2, 0.2))])

    def stopped(p, t):
        return TickOutput(t, S.EMERGENCY, None)

    fleet = _faked(cfg, stopped, [])
    fleet.begin(1.0)
    for k, z in enumerate((0.0, 0.03, 1.0)):   # on the floor, still on it, then (falling) 1 m up
        fleet.step(k * 0.01, lambda i, out: None, lambda z=z: _at_start(fleet, [z]))
    d = fleet.summary("lockstep", 0.03)["drones"]["cf1"]
    # from 1 m up only (on the floor it was 0.84 m from the surface, closer than that)
    assert d["min_clearance_obstacle_m"] == pytest.approx(math.hypot(1.0, 0.7) - 0.2 - fleet.clearance.l,
                                                          abs=1e-4)


def test_the_run_is_done_a_grace_after_every_drone_has_landed_and_stopped_or_is_in_emergency():
    cfg = _config(2)
    states = {"cf1": S.LANDED, "cf2": S.EMERGENCY}

    def script(p, t):
        return TickOutput(t, states[p.name], None)

    fleet = _faked(cfg, script, [])
    fleet.begin(10.0)
    step = lambda t: fleet.step(t, lambda i, out: None, lambda: _at_start(fleet))   # noqa: E731
    assert not step(0.0)                                # cf1 landed but has not sent notify-stop
    fleet.pipelines[0].fsm.notify_sent = True
    ticks = [round(k * 0.01, 2) for k in range(1, 400)]
    first = next(t for t in ticks if step(t))
    assert first == pytest.approx(0.01 + DONE_GRACE_S + 0.01)
    states["cf2"] = S.MISSION                           # one flies again: the grace starts over
    assert not step(5.0)
    states["cf2"] = S.LANDED
    fleet.pipelines[1].fsm.notify_sent = True
    assert not step(5.01) and not step(5.01 + DONE_GRACE_S) and step(5.02 + DONE_GRACE_S)


# ------------------------------------------------------------------------------ a real flight

def test_a_short_lockstep_flight_records_exactly_what_the_pipelines_saw_in_order():
    cfg = parse_config({
        "drones": [{"name": "cf1", "uri": "sim://cf1", "start": [-0.4, 0.0, 0.0],
                    "trajectory": {"kind": "hover", "duration_s": 0.3}},
                   {"name": "cf2", "uri": "sim://cf2", "start": [0.4, 0.0, 0.0],
                    "trajectory": {"kind": "hover", "duration_s": 0.3}}],
        "mission": {"takeoff_height_m": 0.3, "hover_before_s": 0.1},
        "sim": {"duration_s": 1.0, "seed": 5},
    }, "<test>", name="fleet-flight")
    sim = LockstepSimulation(cfg, "fleet-flight")
    recorder = _Recorder()
    sim.fleet.recorder = recorder
    seen: dict[str, list] = {"cf1": [], "cf2": []}
    for p in sim.pipelines:
        handle = p.handle

        def spy(msg, name=p.name, handle=handle):
            seen[name].append(msg)
            return handle(msg)

        p.handle = spy
    summary = sim.run()
    for name in ("cf1", "cf2"):
        assert [c[2] for c in recorder.calls if c[0] == "in" and c[1] == name] == seen[name]
    kinds = {type(m).__name__ for m in seen["cf1"]}
    assert {"LinkChange", "TelemetrySample", "PoseSample", "Tick"} <= kinds
    # each output right after its own tick's input; one loop timing per tick, after every drone's
    for k, c in enumerate(recorder.calls):
        if c[0] == "out":
            last_in = next(x for x in reversed(recorder.calls[:k]) if x[0] == "in" and x[1] == c[1])
            assert isinstance(last_in[2], Tick) and last_in[2].t == c[2].t
    loops = [k for k, c in enumerate(recorder.calls) if c[0] == "loop"]
    assert len(loops) == sum(isinstance(m, Tick) for m in seen["cf1"]) == 100
    for a, b in zip([-1, *loops], loops, strict=False):
        assert [c[1] for c in recorder.calls[a + 1:b] if c[0] == "out"] == ["cf1", "cf2"]
    d = summary["drones"]["cf1"]
    assert d["setpoints"] == sum(1 for c in recorder.calls if c[0] == "out" and c[1] == "cf1"
                                 and c[2].setpoint is not None)
    assert sim.records[0].poses == sum(isinstance(m, PoseSample) for m in seen["cf1"]) > 90
