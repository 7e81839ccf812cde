"""The MPC planners in a worker process (groundstation/station/planner_worker.py): the same plans as inline,
a late or dead worker turned into a usable fallback, and the batched agent prediction."""

from __future__ import annotations

import math

import numpy as np

from groundstation.config.station_config import parse_config
from groundstation.planning.mpc.fleet_planner import InlinePlanner, PlanRequest
from groundstation.planning.mpc.linear_mpc import MpcConfig
from groundstation.planning.mpc.obstacle_mpc import ObstacleMpc, ObstacleMpcConfig
from groundstation.planning.scene.agent_board import AgentBoard
from groundstation.planning.scene.agent_prediction import AgentPrediction, predict_agents
from groundstation.planning.scene.obstacles import AgentState, Ellipsoid, geofence
from groundstation.station.lockstep_sim import LockstepSimulation
from groundstation.station.planner_worker import PlannerProcess

CFG = MpcConfig(sample_time_s=0.1, max_speed_mps=1.0, max_command_mps=1.0, time_limit_s=1.0,
                input_reference="velocity")
OBSTACLE = Ellipsoid((0.6, 0.0, 0.8), (0.2, 0.2, 0.3))
PLANES = tuple(geofence((-2.0, -2.0, 0.0), (2.0, 2.0, 2.5)))


def _requests(n: int) -> list[tuple[PlanRequest, AgentState]]:
    """A drone flying +x towards the obstacle with another drone coming the other way (its state
    offered to the board before each plan); Λ_c changes half-way."""
    out = []
    for k in range(n):
        t = 0.1 * k
        other = AgentState("cf2", (1.6 - 0.3 * t, 0.1, 0.8), (-0.3, 0.0, 0.0), np.eye(6) * 1e-4, t - 0.02)
        p = np.array([0.05 * k, 0.0, 0.8])
        v = np.array([0.5, 0.0, 0.0])
        ref = np.zeros((CFG.horizon + 1, 6))
        ref[:, 0] = 1.5
        ref[:, 2] = 0.8
        lam = (0.5, 0.5, 0.5) if k < n // 2 else (0.6, 0.55, 0.5)
        out.append((PlanRequest("cf1", k + 1, t, np.concatenate([p, v]), np.array([0.4, 0.0, 0.0]), ref,
                                0.1, lam), other))
    return out


def _plans(make_planner, requests):
    board = AgentBoard()
    planner = make_planner(board)
    try:
        planner.register("cf1", ObstacleMpc(CFG, ObstacleMpcConfig(), (0.5, 0.5, 0.5)))
        planner.set_scene("cf1", (OBSTACLE,), PLANES)
        out = []
        for req, other in requests:
            assert board.offer(other, req.t)      # the station's board; the worker's copy follows
            planner.submit(req)
            out.append(planner.collect("cf1", req.sequence))
        return out
    finally:
        planner.close()


def test_the_worker_process_plans_exactly_what_the_inline_planner_plans():
    requests = _requests(12)
    inline = _plans(InlinePlanner, requests)
    remote = _plans(lambda board: PlannerProcess(board, timeout_s=30.0), requests)
    assert all(not isinstance(s, str) for s in remote), remote
    assert not any(s.fallback for s in inline)
    assert any(abs(s.command[1]) > 1e-3 for s in inline)      # the obstacle and agent bend the plan
    for a, b in zip(inline, remote, strict=True):
        assert np.array_equal(a.command, b.command) and np.array_equal(a.predicted, b.predicted)


def test_a_late_reply_is_a_reason_and_is_dropped_when_it_comes():
    requests = _requests(2)
    worker = PlannerProcess(AgentBoard(), timeout_s=0.0)
    try:
        worker.register("cf1", ObstacleMpc(CFG, ObstacleMpcConfig(), (0.5, 0.5, 0.5)))
        worker.set_scene("cf1", (OBSTACLE,), PLANES)
        worker.submit(requests[0][0])
        # asked at once, with no time to wait: a plan takes OSQP's iterations at the least
        late = worker.collect("cf1", 1)
        assert isinstance(late, str) and "late" in late and worker.late == 1
        worker.timeout_s = 30.0
        worker.submit(requests[1][0])
        sol = worker.collect("cf1", 2)                     # the reply to 1 arrives first: dropped
        assert not isinstance(sol, str) and not sol.fallback
    finally:
        worker.close()


def test_a_dead_worker_makes_the_pipelines_plan_inline_and_the_flight_goes_on(tmp_path):
    cfg = parse_config({
        "drones": [{"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0],
                    "trajectory": {"kind": "hover", "duration_s": 4.0}}],
        "sim": {"duration_s": 20.0, "seed": 3},
        "mission": {"takeoff_height_m": 0.8, "hover_before_s": 0.5},
    }, "<test>", name="test")
    sim = LockstepSimulation(cfg, "test", planner_process=True)
    worker = sim.planner
    killed = []

    def observer(step):
        if step.t >= 3.0 and not killed:
            worker._proc.kill()
            worker._proc.join(5.0)
            killed.append(step.t)

    sim.observer = observer
    summary = sim.run()
    d = summary["drones"]["cf1"]
    assert killed and not worker.alive
    assert d["final_state"] == "landed" and d["tick_errors"] == 0
    assert isinstance(sim.pipelines[0].scheduler.planner, InlinePlanner)   # it switched, and kept planning
    assert sim.pipelines[0].counters.plans > 100
    # at most the one plan in flight when the worker died fell back
    assert sim.pipelines[0].counters.plan_fallbacks <= 1


def test_two_drones_through_the_worker_fly_the_same_setpoints_as_inline():
    r = 1.0
    drones = []
    for k in range(2):
        a = math.pi * k
        drones.append({"name": f"cf{k + 1}", "uri": f"sim://cf{k + 1}",
                       "start": [r * math.cos(a), r * math.sin(a) + 0.05 * k, 0.0],
                       "trajectory": {"kind": "hover", "duration_s": 2.0,
                                      "position": [-r * math.cos(a), -r * math.sin(a), 0.8]}})
    cfg = parse_config({"drones": drones, "sim": {"duration_s": 14.0, "seed": 3},
                        "mission": {"takeoff_height_m": 0.8, "hover_before_s": 0.5},
                        "obstacles": [{"centre": [0.0, 0.0, 0.8], "half_axes": [0.25, 0.25, 0.4]}]},
                       "<test>", name="test")
    runs = []
    for process in (False, True):
        sim = LockstepSimulation(cfg, "test", planner_process=process)
        sent: list = []
        sim.observer = lambda step, sent=sent: sent.append(tuple(o.setpoint for o in step.outputs))
        summary = sim.run()
        assert summary["collisions"] == 0
        runs.append((sent, sim.pipelines[0].counters.plans, sim.pipelines[0].counters.plan_fallbacks))
    (a, plans_a, fb_a), (b, plans_b, fb_b) = runs
    assert plans_a > 50 and plans_a == plans_b and fb_a == fb_b
    assert a == b                                          # every setpoint of both drones, bit for bit


def test_batched_agent_predictions_equal_the_one_by_one_ones():
    rng = np.random.default_rng(1)
    states, ages = [], []
    for k in range(5):
        m = rng.normal(size=(6, 6)) * 0.02
        states.append(AgentState(f"cf{k}", rng.uniform(-2, 2, 3), rng.uniform(-1, 1, 3), m @ m.T,
                                 1.0, 0.05 + 0.01 * k))
        ages.append(0.03 * k)
    batched = predict_agents(states, ages, 0.1, 20, 0.12)
    for s, age, b in zip(states, ages, batched, strict=True):
        one = AgentPrediction.from_state(s, 0.1, 20, 0.12, age_s=age)
        assert b is not None
        np.testing.assert_allclose(b.table, one.table, rtol=1e-12, atol=1e-12)
        # brought forward by the age: index 0 is where the agent is now
        np.testing.assert_allclose(b.positions[0], np.asarray(s.position) + age * np.asarray(s.velocity))


def test_a_stopped_worker_never_blocks_the_station_and_the_pipelines_fall_back():
    import dataclasses
    import os
    import signal
    import threading

    # SIGSTOP: the worker lives but reads nothing; the station's sends filled the pipe and then
    # blocked the control loop for good (a plan request is 1.5 kB, the pipe holds about 200 kB)
    worker = PlannerProcess(AgentBoard(), timeout_s=0.05)
    pid = worker._proc.pid
    req = _requests(1)[0][0]
    refused: list[int] = []

    def flood() -> None:
        for k in range(5000):
            if not worker.submit(dataclasses.replace(req, sequence=k)):
                refused.append(k)
                return

    try:
        os.kill(pid, signal.SIGSTOP)
        sender = threading.Thread(target=flood, daemon=True)
        sender.start()
        sender.join(30.0)
        assert not sender.is_alive(), "submit blocked on a stopped worker"
        assert refused and not worker.alive and "stopped or hung" in worker.dead_reason
        worker.close()                                      # bounded: the stopped worker is killed
        assert worker._proc.exitcode == -signal.SIGKILL
    finally:
        if worker._proc.is_alive():
            os.kill(pid, signal.SIGKILL)
        worker._proc.join(5.0)


def test_the_worker_exits_when_the_station_end_of_its_pipe_closes():
    worker = PlannerProcess(AgentBoard(), timeout_s=1.0)
    try:
        worker._conn.close()                                # the station gone, however it went
        worker._proc.join(10.0)
        assert worker._proc.exitcode == 0
    finally:
        if worker._proc.is_alive():
            worker._proc.kill()
            worker._proc.join(5.0)


def test_a_late_worker_costs_the_loop_its_tick_wait_not_a_period_per_drone():
    """Real time gives the collects of one fleet tick a shared wait (``tick_wait_s``): a plan not in
    by then is asked for again on the next tick (None), and turns into the "late" reason only at its
    deadline, the tick since the submit plus ``timeout_s``. Measured before: each of 8 drones' collects
    waited a whole period for a busy worker, and the loop read no datagram for 50-90 ms."""
    import dataclasses
    import os
    import signal
    import time

    board = AgentBoard()
    worker = PlannerProcess(board, timeout_s=0.05, tick_wait_s=0.002)
    pid = worker._proc.pid
    try:
        worker.register("cf1", ObstacleMpc(CFG, ObstacleMpcConfig(), (0.5, 0.5, 0.5)))
        worker.register("cf2", ObstacleMpc(CFG, ObstacleMpcConfig(), (0.5, 0.5, 0.5)))
        req = _requests(1)[0][0]
        other = dataclasses.replace(req, drone="cf2")
        os.kill(pid, signal.SIGSTOP)                  # busy: it answers nothing for now
        worker.flush()
        worker.submit(req)
        worker.submit(other)
        c0 = time.perf_counter()
        assert worker.collect("cf1", req.sequence) is None      # not yet: ask again next tick
        assert worker.collect("cf2", other.sequence) is None    # the tick's wait is spent: at once
        waited = time.perf_counter() - c0
        assert waited < 0.045, f"the loop waited {waited * 1e3:.1f} ms for a stopped worker"
        os.kill(pid, signal.SIGCONT)
        worker.flush()                                # the next tick: its own wait
        got = None
        for _ in range(200):                          # bounded: at most the deadline, then "late"
            got = worker.collect("cf1", req.sequence)
            if got is not None:
                break
            worker.flush()
        assert got is not None and not isinstance(got, str) and not got.fallback   # the plan came
        os.kill(pid, signal.SIGSTOP)
        worker.flush()
        late = dataclasses.replace(req, sequence=req.sequence + 1)
        worker.submit(late)
        time.sleep(0.11)                              # past its deadline (2 x 50 ms)
        worker.flush()
        said = worker.collect("cf1", late.sequence)
        assert isinstance(said, str) and "late" in said and worker.late == 1
    finally:
        if worker._proc.is_alive():
            os.kill(pid, signal.SIGCONT)
        worker.close()
