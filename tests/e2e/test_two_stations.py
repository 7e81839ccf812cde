"""Two ground stations, two drones each, planning against each other over ZeroMQ (127.0.0.1).

Each station has its own agent board; it publishes its drones' stamped states on its PUB socket
and reads the other station's from its SUB socket. The plant is the MPC's own model (6.1) stepped
in lockstep; the only real-time part is the socket delivery, which each tick waits for with a
bounded poll (a lost message would simply leave the older state on the board)."""

from __future__ import annotations

import time

import numpy as np

from groundstation.bench.bench_mpc import swap_tasks
from groundstation.planning.mpc.linear_mpc import MpcConfig
from groundstation.planning.mpc.mpc_model import discretise
from groundstation.planning.mpc.obstacle_mpc import ObstacleMpc
from groundstation.planning.scene.agent_board import AgentBoard
from groundstation.planning.scene.obstacles import CRAZYFLIE_HALF_SIZE_M as L
from groundstation.planning.scene.obstacles import AgentState, agent_radius
from groundstation.station.agent_exchange import AgentPublisher, AgentSubscriber

COV = np.diag([1e-6] * 3 + [2.5e-5] * 3)


def _deliver(sub: AgentSubscriber, board: AgentBoard, names: list[str], stamp: float) -> None:
    """Poll until ``board`` holds ``names`` at ``stamp`` (at most 2 s, 400 polls)."""
    deadline = time.monotonic() + 2.0
    for _ in range(400):
        sub.poll()
        if all(s.stamp_s >= stamp for s in board.agents(stamp) if s.name in names) and \
                {s.name for s in board.agents(stamp)} >= set(names):
            return
        if time.monotonic() > deadline:
            break
        time.sleep(0.005)
    raise AssertionError(f"states of {names} at t={stamp} did not arrive over ZeroMQ")


def test_four_drones_on_two_stations_swap_without_conflict():
    tasks = swap_tasks(4, depart_s=0.0)
    stations = [tasks[0::2], tasks[1::2]]                 # interleaved: neighbours are on the other laptop
    clock = {"t": 0.0}
    boards = [AgentBoard(), AgentBoard()]
    pubs = [AgentPublisher("tcp://127.0.0.1:*"), AgentPublisher("tcp://127.0.0.1:*")]
    subs = [AgentSubscriber([pubs[1 - s].endpoint], boards[s], lambda: clock["t"],
                            ignore_names=[t.name for t in stations[s]]) for s in range(2)]
    try:
        cfg = MpcConfig(time_limit_s=1.0)
        a, b = discretise((1.0, 1.0, 1.0), cfg.sample_time_s)
        state = {t.name: np.concatenate([t.start, np.zeros(3)]) for t in tasks}
        command = {t.name: np.zeros(3) for t in tasks}
        mpc = {t.name: ObstacleMpc(cfg) for t in tasks}
        r_d = L + 3e-3
        dmin = np.inf
        for k in range(120):
            t = k * cfg.sample_time_s
            clock["t"] = t
            own = [[AgentState(task.name, state[task.name][0:3], state[task.name][3:6], COV, t)
                    for task in stations[s]] for s in range(2)]
            for s in range(2):
                for st in own[s]:
                    boards[s].offer(st, t)                # own drones: in memory
            # to the other station; at first until the subscriptions are up (ZeroMQ's slow joiner)
            for _ in range(200 if k == 0 else 1):
                for s in range(2):
                    for st in own[s]:
                        pubs[s].publish(st)
                if k > 0 or all(len(boards[s]) == 4 for s in range(2) if subs[s].poll() >= 0):
                    break
                time.sleep(0.01)
            for s in range(2):
                _deliver(subs[s], boards[s], [task.name for task in stations[1 - s]], t)
            for s in range(2):
                for task in stations[s]:
                    preds = boards[s].predictions(t, task.name, cfg.sample_time_s, cfg.horizon, r_d)
                    assert len(preds) == 3                # the other three, one of them local
                    ref = np.zeros((cfg.horizon + 1, 6))
                    ref[:, 0:3] = task.goal
                    sol = mpc[task.name].solve(state[task.name], command[task.name], ref,
                                               agents=preds, self_radius_m=r_d)
                    assert not sol.fallback, sol.reason
                    command[task.name] = sol.command
            for name in state:
                state[name] = a @ state[name] + b @ command[name]
            pos = np.array([state[task.name][0:3] for task in tasks])
            for i in range(4):
                for j in range(i + 1, 4):
                    dmin = min(dmin, float(np.linalg.norm(pos[i] - pos[j])))
        assert dmin > agent_radius(3e-3, L, r_d)          # (6.18), checked at the MPC samples
        for task in tasks:
            assert np.linalg.norm(state[task.name][0:3] - task.goal) < 0.1
        assert all(sub.accepted > 100 for sub in subs)    # the states really came over the sockets
    finally:
        for sub in subs:
            sub.close()
        for pub in pubs:
            pub.close()
