"""The safety envelope against API requests and a planner gone wrong, in lockstep flights.

The requests go through the real command handler (groundstation/api/station_commands.py) that the
ZeroMQ API calls, on the pipelines of a lockstep flight (the socket layer is tested in
tests/groundstation/api/test_station_api.py). Every request that would fly a drone out of its envelope is
refused
with the reason; every request that is answered "queued" does something.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from groundstation.api.station_commands import ApiError, StationCommands
from groundstation.config.station_config import parse_config
from groundstation.station.lockstep_sim import LockstepSimulation

FENCE = ((-2.0, -2.0, 0.0), (2.0, 2.0, 2.5))


def _config(drones=None, duration=30.0, autostart=True, height=0.8):
    drones = drones or [{"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0],
                         "trajectory": {"kind": "hover", "duration_s": 1.0}}]
    return parse_config({
        "mission": {"takeoff_height_m": height, "hover_before_s": 0.5, "autostart": autostart},
        "drones": drones, "sim": {"duration_s": duration, "seed": 3},
        "safety": {"geofence_lower": list(FENCE[0]), "geofence_upper": list(FENCE[1])},
    }, "<test>", name="api")


def _refused(commands: StationCommands, request: dict) -> str:
    with pytest.raises(ApiError) as info:
        commands(request)
    return str(info.value)


class _Outside:
    """Observer: the farthest any drone got outside the geofence [m], and the states seen."""

    def __init__(self) -> None:
        self.worst = 0.0
        self.states: set[str] = set()

    def __call__(self, step) -> None:
        lo, hi = np.asarray(FENCE[0]), np.asarray(FENCE[1])
        for pos, out in zip(step.positions, step.outputs, strict=True):
            self.worst = max(self.worst, float(np.max(np.maximum(lo - pos, pos - hi))))
            self.states.add(out.state.value)


_WRONG = ([], [1, 2], {}, {"x": 1}, "", "cf1", True, None, float("nan"), 1e308, -1, 10**30)
_GOOD = {
    "goto": {"drone": "cf1", "position": [0.5, 0.0, 1.0], "speed_mps": 0.5},
    "set_trajectory": {"drone": "cf1", "trajectory": {"kind": "helix", "centre": [0, 0, 1], "radius_m": 0.3,
                                                      "frequency_hz": 0.2, "duration_s": 5.0}},
    "add_obstacle": {"name": "b2", "centre": [-1.0, -1.0, 1.0], "half_axes": [0.2, 0.2, 0.2]},
}


def _wrong_types(commands: StationCommands) -> int:
    """Each field of each reference and scene request (and each trajectory key) given a wrong type or
    value: every one is refused as bad input naming the problem, never an internal error, and none
    changes the flight. Returns how many were sent."""
    sent = 0
    for cmd, good in _GOOD.items():
        fields = [(k,) for k in good] + [("trajectory", k) for k in good.get("trajectory", {})]
        for path in fields:
            for value in _WRONG:
                request = {"cmd": cmd, **{k: dict(v) if isinstance(v, dict) else v for k, v in good.items()}}
                target = request
                for key in path[:-1]:
                    target = target[key]
                if path[-1] == "duration_s" or (path[-1] in ("drone", "name") and value == "cf1") \
                        or (path == ("trajectory",) and value == {}):
                    continue          # a valid value for these keys (an empty table: a hover here)
                target[path[-1]] = value
                try:
                    message = _refused(commands, request)
                except BaseException:
                    raise AssertionError(f"accepted: {request}") from None
                assert "internal error" not in message, (request, message)
                sent += 1
    return sent


HOSTILE_TRAJECTORIES = [
    ({"kind": "helix", "centre": [0, 0, 1], "radius_m": 9.0}, "beyond the "),
    ({"kind": "waypoints", "points": [[0, 0, 1], [10, 10, 10]]}, "beyond the "),
    ({"kind": "hover", "position": [0, 0, -1]}, "below the lowest flying height"),
    ({"kind": "helix", "centre": [0, 0, 1], "radius_m": 0.3, "climb_mps": 1.0, "duration_s": 3600},
     "beyond the ceiling, z = 2.50 m (plane 4)"),
    ({"kind": "figure8", "centre": [0, 0, 1], "half_length_m": 10.0}, "beyond the "),
    # issue 19: flown as a 0.135 m circle, 0.23 s late, with no warning; now refused with what fits
    ({"kind": "helix", "centre": [0, 0, 1], "radius_m": 0.4, "frequency_hz": 0.5}, "at most 0.227 Hz"),
]


def test_requests_that_would_leave_the_envelope_are_refused_during_a_flight_and_the_flight_stays_clean():
    """During a hover (defects 1-3 of the issue): huge obstacles, an obstacle on the drone, a goto into
    an obstacle, trajectories out of the fence, below the floor, too long or too fast, a take-off while
    taking off, in the mission and after landing. Each is refused with its reason, the good ones are
    carried out, and the drone never leaves the geofence. cf2 stays on the floor (no autostart): a
    command to every drone applies to cf1 and names cf2."""
    cfg = _config([{"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0],
                    "trajectory": {"kind": "hover", "duration_s": 1.0}},
                   {"name": "cf2", "uri": "sim://cf2", "start": [-1.0, 1.0, 0.0]}], autostart=False)
    sim = LockstepSimulation(cfg, "api")
    commands = StationCommands(sim.fleet)
    p = sim.pipelines[0]
    seen: dict[str, object] = {}
    outside = _Outside()

    def observe(step) -> None:
        outside(step)
        state = p.state.value
        if state == "ready" and "go" not in seen:
            seen["go"] = commands({"cmd": "takeoff", "drone": "cf1"})
        if state == "takeoff" and "takeoff" not in seen:
            seen["takeoff"] = _refused(commands, {"cmd": "takeoff", "drone": "cf1"})
        if state == "mission" and "mission" not in seen:
            here = list(p.pose.position)
            seen["mission_t"] = step.t
            seen["mission"] = {
                "huge": _refused(commands, {"cmd": "add_obstacle", "name": "sky", "centre": [0, 0, 1],
                                            "half_axes": [100, 100, 100]}),
                "3m": _refused(commands, {"cmd": "add_obstacle", "name": "room", "centre": [0, 0, 1],
                                          "half_axes": [3, 3, 3]}),
                "on_drone": _refused(commands, {"cmd": "add_obstacle", "name": "hat",
                                                "centre": [here[0], here[1], here[2] + 0.1],
                                                "half_axes": [0.1, 0.1, 0.1]}),
                "on_cf2": _refused(commands, {"cmd": "add_obstacle", "name": "lid",
                                              "centre": [-1.0, 1.0, 0.2], "half_axes": [0.1, 0.1, 0.1]}),
                "box": commands({"cmd": "add_obstacle", "name": "box", "centre": [1.0, 1.0, 1.0],
                                 "half_axes": [0.2, 0.2, 0.3]}),
                "goto_box": _refused(commands, {"cmd": "goto", "drone": "cf1", "position": [1.0, 1.0, 1.0]}),
                "goto_fast": _refused(commands, {"cmd": "goto", "drone": "cf1", "position": [1.8, 0.0, 1.0],
                                                 "speed_mps": 2.0}),
                "trajectories": [
                    _refused(commands, {"cmd": "set_trajectory", "drone": "cf1", "trajectory": t})
                    for t, _ in HOSTILE_TRAJECTORIES],
                "takeoff": _refused(commands, {"cmd": "takeoff", "drone": "cf1"}),
                "wrong_types": _wrong_types(commands),
                "goto": commands({"cmd": "goto", "drone": "cf1", "position": [0.5, -0.5, 1.0]}),
            }
        if state == "mission" and "land" not in seen and step.t > seen.get("mission_t", 1e9) + 5.0:
            seen["land"] = commands({"cmd": "land"})
        if state == "landed" and "after" not in seen:
            seen["after"] = _refused(commands, {"cmd": "takeoff", "drone": "cf1"})
            seen["land_again"] = _refused(commands, {"cmd": "land"})

    sim.observer = observe
    summary = sim.run(25.0)
    assert seen["go"] == {"queued": ["cf1"]}
    assert "already flying (takeoff)" in seen["takeoff"]
    m = seen["mission"]
    assert "does not fit inside the geofence" in m["huge"] and "does not fit inside the geofence" in m["3m"]
    assert "would contain or touch drone 'cf1' (now)" in m["on_drone"]
    assert "would contain or touch drone 'cf2' (now)" in m["on_cf2"]
    assert m["box"] == {"obstacles": ["box"]}
    assert "inside obstacle" in m["goto_box"]
    assert "max_speed_mps" in m["goto_fast"]
    for message, (_, needle) in zip(m["trajectories"], HOSTILE_TRAJECTORIES, strict=True):
        assert message.startswith("set_trajectory refused for cf1") and needle in message, message
    assert "already flying (mission)" in m["takeoff"]
    assert m["wrong_types"] >= 140
    assert m["goto"] == {"drone": "cf1", "position": [0.5, -0.5, 1.0]}
    assert seen["land"] == {"queued": ["cf1"], "not_applied": {"cf2": "not flying (ready)"}}
    assert "has landed" in seen["after"]
    assert "applies to no drone" in seen["land_again"] and "cf1 not flying (landed)" in seen["land_again"]
    d = summary["drones"]["cf1"]
    assert d["final_state"] == "landed" and d["failsafes"] == []
    # the clearance counts the obstacle the API added (it used to count the configured ones only)
    assert d["min_clearance_obstacle_m"] is not None and 0.8 < d["min_clearance_obstacle_m"] < 1.3
    assert outside.worst <= 0.0
    final = sim.world.poses()[0][0]
    assert np.linalg.norm(final[:2] - np.array([0.5, -0.5])) < 0.1    # it flew the accepted goto
    assert summary["drones"]["cf2"]["final_state"] == "ready"


class _OutwardPlanner:
    """A planner gone wrong: from ``start_s`` every plan's command flies the drone towards +x at 0.8 m/s
    (a stand-in for a scene or a solver that pushes the drone out of the fence)."""

    def __init__(self, sim: LockstepSimulation, start_s: float) -> None:
        self.sim, self.start_s = sim, start_s
        mpc = sim.pipelines[0].scheduler.mpc
        self.solve = mpc.solve
        mpc.solve = self

    def __call__(self, state, previous, reference, **kw):
        sol = self.solve(state, previous, reference, **kw)
        if self.sim.t < self.start_s:
            return sol
        bad = dataclasses.replace(sol.solution, command=np.array([0.8, 0.0, 0.0]))
        return dataclasses.replace(sol, solution=bad)


HOSTILE_S = 4.6
"""When the planner turns hostile [s]: 2 s into the mission of a 0.5 m take-off."""


@pytest.mark.parametrize("state", ["mission", "hold", "landing"])
def test_the_geofence_holds_in_every_closed_loop_state_against_a_planner_that_pushes_out(state):
    """Before, a breach was acted on in take-off and mission only: a hold or a landing flew whatever
    the planner said (measured with a hostile obstacle: 12 m outside after 14 s). Now a plan that
    would not stop inside the walls is overruled by the fence brake, in every state, a planner
    overruled for ``planner_fallback_s`` lands the drone without it, and a landing that does not come
    down goes on without the planner too. A 0.5 m take-off (the mission from 2.6 s) and a short
    landing: the fence's walls are what is under test, not the height."""
    cfg = _config([{"name": "cf1", "uri": "sim://cf1", "start": [1.2, 0.0, 0.0],
                    "trajectory": {"kind": "hover", "duration_s": 12.0}}], height=0.5)
    sim = LockstepSimulation(cfg, "api")
    _OutwardPlanner(sim, HOSTILE_S)
    p = sim.pipelines[0]
    outside = _Outside()
    asked: list[float] = []

    def observe(step) -> None:
        outside(step)
        if state != "mission" and p.state.value == "mission" and step.t > HOSTILE_S - 0.2 and not asked:
            p.request("hold" if state == "hold" else "land")
            asked.append(step.t)

    sim.observer = observe
    summary = sim.run()
    d = summary["drones"]["cf1"]
    assert d["final_state"] == "landed", d
    assert "geofence_cutoff" not in d["failsafes"]
    assert outside.worst < 0.05, outside.worst        # the drone's own size past the wall at most
    assert p.counters.fence_brakes > 0
    final = sim.world.poses()[0][0]
    assert final[0] <= FENCE[1][0] and final[2] < 0.05
    if state == "mission":
        # overruled for planner_fallback_s (1 s): landed without the planner (a hold or a landing
        # is over before that)
        assert d["failsafes"] == ["planner_fallback"]


def test_obstacles_holding_the_drone_are_compared_by_identity_not_by_value():
    """Two equal obstacles in turn around the drone (an API replace of the same name): the pipeline's
    memo of the obstacles it leaves out must not compare Ellipsoids by value (numpy arrays: no truth
    value, a ValueError in the planner tick)."""
    from groundstation.planning.scene.obstacles import Ellipsoid

    sim = LockstepSimulation(_config(), "api")
    p = sim.pipelines[0]
    here = np.array([0.0, 0.0, 1.0])
    for _ in range(2):
        p.set_obstacles((Ellipsoid((0.0, 0.0, 1.0), (0.5, 0.5, 0.5)),))
        assert p.scheduler.obstacles_to_avoid(here) == ()
    assert p.counters.obstacles_ignored == 2
