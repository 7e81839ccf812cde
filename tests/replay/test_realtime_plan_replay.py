"""A real-time flight's log replays bit for bit: the plans its planner worker delivered late, and
the ones it solved to another iterate (OSQP's wall-clock limit), are reproduced from the log; with
another configuration each differing tick is named with its reason.

The real-time planner's two departures from inline planning are made deterministic here, in a
lockstep flight: a planner between the pipelines and the inline one that holds every third plan
back a tick ("not in yet", as the worker answers) and, every fifth, hands over a plan whose command
is slightly off (as a solve cut short by the time limit ends elsewhere). The flight is recorded as a
real-time run would be (mode "realtime")."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest

from groundstation.config.station_config import parse_config
from groundstation.planning.mpc.fleet_planner import InlinePlanner
from groundstation.replay.flight_log import read_flight_log
from groundstation.replay.recorder import FlightRecorder, attach, run_info
from groundstation.replay.replayer import recorded_config, replay
from groundstation.station.lockstep_sim import LockstepSimulation


class WorkerLikePlanner:
    """Holds every third plan back one tick and nudges every fifth plan's command (module docstring)."""

    process = False
    dead_reason = ""

    def __init__(self, inner: InlinePlanner) -> None:
        self.inner, self.board = inner, inner.board
        self.held: set[tuple[str, int]] = set()
        self.deferred = self.nudged = 0

    def register(self, name, mpc):
        self.inner.register(name, mpc)

    def set_scene(self, name, obstacles, planes):
        self.inner.set_scene(name, obstacles, planes)

    def submit(self, req):
        return self.inner.submit(req)

    def flush(self):
        self.inner.flush()

    def close(self):
        self.inner.close()

    def collect(self, name, sequence):
        if sequence % 3 == 0 and (name, sequence) not in self.held:
            self.held.add((name, sequence))
            self.deferred += 1
            return None                                   # "not in yet": asked again next tick
        sol = self.inner.collect(name, sequence)
        if sequence % 5 == 0 and not isinstance(sol, str):
            self.nudged += 1
            nudged = dataclasses.replace(sol.solution, command=sol.command + np.array([0.01, -0.01, 0.0]))
            sol = dataclasses.replace(sol, solution=nudged)
        return sol


def _config():
    return parse_config({
        "drones": [{"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0],
                    "trajectory": {"kind": "helix", "centre": [0.0, 0.0, 0.8], "radius_m": 0.3,
                                   "frequency_hz": 0.15, "duration_s": 5.0}},
                   {"name": "cf2", "uri": "sim://cf2", "start": [1.0, 0.0, 0.0],
                    "trajectory": {"kind": "hover", "position": [1.0, 0.0, 0.6], "duration_s": 5.0}}],
        "mission": {"takeoff_height_m": 0.8, "hover_before_s": 0.5},
        "sim": {"duration_s": 24.0, "seed": 3},
    }, "<test>", name="rt-plans")


@pytest.fixture(scope="module")
def worker_like_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("rtlog") / "rt.mcap"
    cfg = _config()
    sim = LockstepSimulation(cfg, "rt-plans")
    planner = WorkerLikePlanner(sim.fleet.planner)
    for p in sim.pipelines:
        p.scheduler.planner = planner
    recorder = FlightRecorder(path, run_info(cfg, "realtime", "rt-plans", sim.pipelines[0].thrust_map, 0.004))
    attach(recorder, sim.fleet)
    summary = sim.run()
    recorder.close()
    assert all(d["final_state"] == "landed" for d in summary["drones"].values())
    assert planner.deferred > 10 and planner.nudged > 10        # the run really departed from inline
    return path, planner


def test_a_real_time_log_replays_bit_for_bit_with_its_late_and_cut_short_plans(worker_like_log):
    path, planner = worker_like_log
    result = replay(read_flight_log(path))
    assert result.compared > 2000
    assert result.mismatched_ticks == 0 and result.max_command_diff == 0.0 and result.identical
    # every plan the run applied a tick late was handed over on that tick; the nudged ones (and a
    # later one whose warm start they changed, if any) were taken from the log and named
    assert result.plans_deferred == planner.deferred
    assert planner.nudged <= result.plans_from_log == result.plans_differing
    nudged = [n for n in result.plan_notes if n["difference_mps"] is not None
              and math.isclose(n["difference_mps"], 0.01, rel_tol=1e-6)]
    assert len(nudged) >= planner.nudged and all(n["used"] == "recorded" for n in nudged)
    assert all("OSQP's wall-clock time limit (planner_time_limit_s = 0.004 s)" in n["cause"] for n in nudged)


def test_re_solving_every_plan_names_each_differing_tick_and_counts_it(worker_like_log):
    path, _ = worker_like_log
    log = read_flight_log(path)
    # the recorded configuration given explicitly: every plan re-solved (as with retuned settings)
    result = replay(log, recorded_config(log))
    assert result.mismatched_ticks > 0 and result.max_command_diff > 0.0 and not result.identical
    assert result.mismatched_ticks == sum(result.reasons.values())
    assert len(result.differences) == min(result.mismatched_ticks, 100)
    first = result.differences[0]
    assert first["reason"].startswith("plan: the plan applied differs")     # the first cause is a plan
    assert set(result.reasons) <= {"plan", "plan timing", "follows", "a setpoint on one side only"}
    assert "unexplained" not in result.reasons
    ticks = [(d["drone"], d["tick"]) for d in result.differences]
    assert len(set(ticks)) == len(ticks)
    # the timing still follows the run: the plans it applied late are handed over late
    assert result.plans_deferred > 0


def test_mismatched_ticks_is_zero_exactly_when_the_commands_are_identical(worker_like_log):
    path, _ = worker_like_log
    log = read_flight_log(path)
    for result in (replay(log), replay(log, recorded_config(log))):
        assert (result.mismatched_ticks == 0) == (result.max_command_diff == 0.0)
        s = result.summary()
        assert (s["mismatched_ticks"] == 0) == (s["max_command_diff"] == 0.0)


def test_strict_replay_exits_non_zero_on_any_difference(worker_like_log, tmp_path):
    path, _ = worker_like_log
    same = subprocess.run([sys.executable, "-m", "groundstation", "replay", str(path), "--strict"],
                          capture_output=True, text=True, timeout=240)
    assert same.returncode == 0, same.stderr
    assert "identical to the recorded commands" in same.stdout and "taken from the log" in same.stdout
    cfg = tmp_path / "same-drones.toml"
    cfg.write_text('[[drones]]\nname = "cf1"\nuri = "sim://cf1"\n'
                   '[drones.trajectory]\nkind = "helix"\ncentre = [0.0, 0.0, 0.8]\nradius_m = 0.3\n'
                   'frequency_hz = 0.15\nduration_s = 5.0\n'
                   '[[drones]]\nname = "cf2"\nuri = "sim://cf2"\nstart = [1.0, 0.0, 0.0]\n'
                   '[drones.trajectory]\nkind = "hover"\nposition = [1.0, 0.0, 0.6]\nduration_s = 5.0\n'
                   '[mission]\ntakeoff_height_m = 0.8\nhover_before_s = 0.5\n[sim]\nseed = 3\n')
    differ = subprocess.run([sys.executable, "-m", "groundstation", "replay", str(path), "--config", str(cfg),
                             "--strict"], capture_output=True, text=True, timeout=240)
    assert differ.returncode == 1, differ.stdout + differ.stderr
    assert "ticks differ from the recorded ones" in differ.stdout and "why: " in differ.stdout
    loose = subprocess.run([sys.executable, "-m", "groundstation", "replay", str(path), "--config", str(cfg)],
                           capture_output=True, text=True, timeout=240)
    assert loose.returncode == 0


def test_the_replay_reports_its_progress_as_it_goes(worker_like_log):
    path, _ = worker_like_log
    calls: list[float] = []
    replay(read_flight_log(path), progress=calls.append)
    assert len(calls) > 3 and calls == sorted(calls) and calls[0] == 0.0 and calls[-1] == 1.0
