"""The plan scheduler on its own (groundstation/core/plan_scheduler.py): drones plan on their own
staggered ticks, a plan submitted on tick k is applied on tick k+1 and dropped later, a planner that
gives no plan brakes to hover and is counted, a dead worker is replaced by an inline planner, an
obstacle the drone is inside of is not avoided, and a drone on the floor is on the agent board."""

from __future__ import annotations

import logging
import math

import numpy as np

from groundstation.core.pipeline_inputs import PoseSample
from groundstation.core.pipeline_outputs import PipelineCounters
from groundstation.core.plan_scheduler import PIPELINE_INPUT_REFERENCE, PlanScheduler
from groundstation.drivers.rate_limited_log import RateLimitedLog
from groundstation.planning.mpc.linear_mpc import MpcConfig
from groundstation.planning.reference.reference_trajectories import Hover
from groundstation.planning.scene.agent_board import AgentBoard
from groundstation.planning.scene.obstacles import Ellipsoid

LO, HI = (-2.0, -2.0, 0.0), (2.0, 2.0, 2.5)
COV = np.diag([1e-6] * 3 + [1e-4] * 3)


def _scheduler(planner=None, obstacles=(), index: int = 0, board: AgentBoard | None = None) -> PlanScheduler:
    config = MpcConfig(sample_time_s=0.1, max_speed_mps=1.0, max_command_mps=1.0, time_limit_s=0.05,
                       input_reference=PIPELINE_INPUT_REFERENCE)
    log = RateLimitedLog(logging.getLogger("test_plan_scheduler"), period_s=2.0, clock=lambda: 0.0)
    board = board if board is not None else AgentBoard()         # an empty board is falsy
    return PlanScheduler(f"cf{index}", 10, index % 10, config, (1.0, 1.0, 1.0), tuple(obstacles), LO, HI,
                         False, planner, board, PipelineCounters(), log)


def _submit(s: PlanScheduler, tick: int, p=(0.0, 0.0, 0.5), target=(0.0, 0.0, 1.0)) -> None:
    s.submit(0.1 * tick, tick, np.asarray(p, float), np.zeros(3), COV, np.zeros(3), Hover(target), 0.0,
             math.inf, True)


def test_drones_plan_on_their_own_staggered_ticks():
    assert [k for k in range(25) if _scheduler(index=0).due(k)] == [0, 10, 20]
    assert [k for k in range(25) if _scheduler(index=3).due(k)] == [3, 13, 23]


def test_a_plan_is_applied_on_the_next_tick_towards_the_reference():
    s = _scheduler()
    _submit(s, 10)
    plan = s.apply_pending(1.1, 11)
    assert plan is not None and not plan.fallback
    assert plan.command[2] > 0.05 and abs(plan.command[0]) < 1e-3        # up, towards the hover point
    assert s.counters.plans == 1 and s.last_plan is plan
    assert s.apply_pending(1.2, 12) is None                               # applied once


def test_a_plan_not_applied_on_the_next_tick_is_dropped():
    s = _scheduler()
    _submit(s, 10)
    assert s.apply_pending(1.2, 12) is None                               # the drone left the loop
    assert s.counters.plans == 0


class _FailingPlanner:
    process = False
    dead_reason = ""

    def register(self, name, mpc) -> None: ...

    def set_scene(self, name, obstacles, planes) -> None: ...

    def submit(self, req) -> bool:
        return True

    def collect(self, name, sequence):
        return "planner worker late: no plan within 40 ms"

    def close(self) -> None: ...


def test_no_plan_brakes_to_hover_and_is_counted_with_its_reason():
    s = _scheduler(_FailingPlanner())
    _submit(s, 10)
    plan = s.apply_pending(1.1, 11)
    assert plan.fallback and s.fallback_since == 1.1
    assert s.counters.plan_fallbacks == 1
    assert s.counters.fallback_reasons == {"planner worker late: no plan within 40 ms": 1}
    _submit(s, 20)
    s.apply_pending(2.1, 21)
    assert s.fallback_since == 1.1                                        # a spell, from its start


class _DeadWorker(_FailingPlanner):
    process = True
    dead_reason = "killed"

    def submit(self, req) -> bool:
        return False


def test_a_dead_worker_is_replaced_by_an_inline_planner_that_still_plans():
    s = _scheduler(_DeadWorker())
    _submit(s, 10)
    assert not s.planner.process
    plan = s.apply_pending(1.1, 11)
    assert plan is not None and not plan.fallback and plan.command[2] > 0.05


def test_an_obstacle_the_drone_is_inside_of_is_not_avoided_and_counted_once():
    around = Ellipsoid((0.0, 0.0, 0.5), (1.0, 1.0, 1.0))
    beside = Ellipsoid((1.5, 1.5, 1.0), (0.2, 0.2, 0.2))
    s = _scheduler(obstacles=(around, beside))
    here = np.array([0.0, 0.0, 0.5])
    kept = s.obstacles_to_avoid(here)
    assert kept == (beside,)
    assert s.obstacles_to_avoid(here) is kept                             # the same tuple while unchanged
    assert s.counters.obstacles_ignored == 1
    assert s.obstacles_to_avoid(np.array([-1.5, -1.5, 1.0])) == (around, beside)


def test_a_drone_on_the_floor_is_on_the_board_on_its_planner_ticks_with_fresh_mocap():
    pose = PoseSample(0.0, (0.4, -0.2, 0.0), (1.0, 0.0, 0.0, 0.0))
    board = AgentBoard()
    s = _scheduler(index=0, board=board)
    s.offer_floor_state(0.05, 5, pose, 0.25)                              # not its tick
    assert board.agents(0.05) == []
    s.offer_floor_state(0.1, 10, pose, 0.25)
    (me,) = board.agents(0.1)
    assert np.allclose(me.position, (0.4, -0.2, 0.0)) and np.allclose(me.velocity, 0.0)
    board = AgentBoard()
    s = _scheduler(index=0, board=board)
    s.offer_floor_state(0.5, 10, pose, 0.25)                              # mocap 0.5 s old
    assert board.agents(0.5) == []


class _SlowPlanner:
    """A worker whose answer comes ``after`` collects late (None until then), then the inline plan."""

    process = True
    dead_reason = ""

    def __init__(self, after: int) -> None:
        from groundstation.planning.mpc.fleet_planner import InlinePlanner

        self.inline = InlinePlanner(AgentBoard())
        self.after = after
        self.asked = 0
        self.board = self.inline.board

    def register(self, name, mpc) -> None:
        self.inline.register(name, mpc)

    def set_scene(self, name, obstacles, planes) -> None:
        self.inline.set_scene(name, obstacles, planes)

    def submit(self, req) -> bool:
        self.asked = 0
        return self.inline.submit(req)

    def collect(self, name, sequence):
        self.asked += 1
        return None if self.asked <= self.after else self.inline.collect(name, sequence)

    def flush(self) -> None: ...

    def close(self) -> None: ...


def test_a_plan_still_on_its_way_is_applied_on_a_later_tick_within_the_limit():
    s = _scheduler(planner=_SlowPlanner(after=1))
    _submit(s, 10)
    assert s.apply_pending(1.1, 11) is None                  # not in yet: the command stays
    plan = s.apply_pending(1.2, 12)
    assert plan is not None and not plan.fallback and s.counters.plans == 1
    assert s.apply_pending(1.3, 13) is None                  # applied once


def test_a_plan_later_than_the_defer_limit_is_dropped():
    from groundstation.core.plan_scheduler import MAX_PLAN_DEFER_TICKS

    slow = _SlowPlanner(after=10)
    s = _scheduler(planner=slow)
    _submit(s, 10)
    got = [s.apply_pending(0.1 * k, k) for k in range(11, 11 + MAX_PLAN_DEFER_TICKS + 2)]
    assert got == [None] * len(got) and s.counters.plans == 0
    assert slow.asked == MAX_PLAN_DEFER_TICKS                # asked on each tick up to the limit only
