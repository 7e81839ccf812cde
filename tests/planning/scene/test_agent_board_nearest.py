"""The agent board's nearest-first selection and the planner's within-reach filter, computed for all
agents in one numpy pass: the same agents, in the same order, as one computation per agent."""

from __future__ import annotations

import numpy as np

from groundstation.planning.mpc.fleet_planner import within_reach
from groundstation.planning.mpc.linear_mpc import MpcConfig
from groundstation.planning.mpc.obstacle_mpc import ObstacleMpcConfig
from groundstation.planning.scene.agent_board import AgentBoard
from groundstation.planning.scene.obstacles import AgentState

_COV = np.diag([1e-4, 1e-4, 1e-4, 1e-2, 1e-2, 1e-2])


def _board(positions, velocities, stamps, now: float) -> AgentBoard:
    board = AgentBoard()
    for i, (p, v, s) in enumerate(zip(positions, velocities, stamps, strict=True)):
        assert board.offer(AgentState(f"cf{i:02d}", p, v, _COV, s), now_s=now)
    return board


def test_nearest_agents_are_chosen_by_their_distance_now_nearest_first_ties_by_name() -> None:
    now = 10.0
    # cf00 is far but flies towards "here" fast: brought forward by its 0.2 s age it is the nearest;
    # cf01 and cf03 are at the same distance (a tie keeps the board's name order); cf02 is farthest
    positions = [(3.0, 0.0, 1.0), (0.0, 1.0, 1.0), (0.0, 4.0, 1.0), (0.0, -1.0, 1.0), (2.0, 2.0, 1.0)]
    velocities = [(-14.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)]
    stamps = [now - 0.2, now, now, now, now]
    board = _board(positions, velocities, stamps, now)
    preds = board.predictions(now, None, 0.1, 5, 0.05, nearest_to=np.array([0.0, 0.0, 1.0]),
                              limit=3)
    firsts = [tuple(np.round(p.positions[0], 9)) for p in preds]
    assert firsts == [(0.2, 0.0, 1.0), (0.0, 1.0, 1.0), (0.0, -1.0, 1.0)]
    # each prediction's table is its positions and radii side by side (the planner's scene reads it)
    for p in preds:
        np.testing.assert_array_equal(p.table, np.column_stack((p.positions, p.constraint_radii,
                                                                p.cost_radii)))


def test_within_reach_keeps_exactly_the_agents_one_test_per_agent_keeps() -> None:
    rng = np.random.default_rng(4)
    c, oc = MpcConfig(sample_time_s=0.1, max_speed_mps=1.0, max_command_mps=1.0), ObstacleMpcConfig()
    now = 3.0
    for _ in range(20):
        n = int(rng.integers(1, 9))
        board = _board([tuple(rng.uniform(-6.0, 6.0, 3)) for _ in range(n)],
                       [tuple(rng.uniform(-1.0, 1.0, 3)) for _ in range(n)], [now] * n, now)
        agents = board.predictions(now, None, c.sample_time_s, c.horizon, 0.05)
        p, v = rng.uniform(-2.0, 2.0, 3), rng.uniform(-0.5, 0.5, 3)
        _, kept, _ = within_reach(p, v, 0.05, agents, (), (), c, oc)
        reach = max(float(np.linalg.norm(v)), c.max_command_mps) * c.horizon * c.sample_time_s
        near = reach + oc.activation_distance_m
        expected = [a for a in agents
                    if float(np.min(np.linalg.norm(a.positions - p, axis=1) - 1.6 * a.cost_radii)) < near]
        assert [id(a) for a in kept] == [id(a) for a in expected]
    assert within_reach(np.zeros(3), np.zeros(3), 0.05, [], (), (), c, oc)[1] == []
