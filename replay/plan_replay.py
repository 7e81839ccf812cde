"""The replay's planner: each plan solved again, handed over on the tick the run applied it.

A real-time run plans in a worker process (groundstation/station/planner_worker.py): a plan that
is not in by the tick after its submit is applied one or two ticks later, and a solve that OSQP's
wall-clock limit (``planner_time_limit_s``) or the worker's deadline cut short ends at another
iterate than the same solve run to completion. Neither depends on the pipeline's inputs, so a
replay that plans inline and applies every plan on the next tick reproduces a lockstep log, but not
a real-time one (measured: a 15 s real-time helix differed from tick 591 on, where the run applied
its plan a tick late, by up to 31 854 thrust counts afterwards).

The flight log records the plan each tick applied (its command u, whether it was a fallback, soft,
and why: replay/recorder.py ``tick_output_fields``). :class:`PlanReplayer` solves each request
inline, as the run's planner did (the same MPC objects, the same board), and:

- **when**: answers "not in yet" (None, as the worker does) until the tick on which the recording
  applied a plan, within the scheduler's :data:`MAX_PLAN_DEFER_TICKS` of the submit; where the
  recording applied none in that window (a log before plans were recorded, or a replay whose
  flight has gone another way), on the next tick, as inline;
- **what**: with the recorded configuration (``use_recorded=True``), a re-solved plan whose command
  or fallback differs from the one the run applied is replaced by the recorded one (its command,
  fallback, soft flag and reason; the prediction stays the re-solve's, the pipeline steers by the
  command only), and the tick is listed in :attr:`notes` with the difference and its cause: the run
  reproduced. With another configuration the re-solved plan is used (that is the point of replaying
  with other settings) and only the timing follows the run.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from groundstation.core.plan_scheduler import MAX_PLAN_DEFER_TICKS
from groundstation.planning.mpc.fleet_planner import InlinePlanner, PlanRequest
from groundstation.planning.mpc.obstacle_mpc import ObstacleMpc, ObstacleSolution
from groundstation.planning.scene.agent_board import AgentBoard
from groundstation.planning.scene.obstacles import Ellipsoid, Plane

MAX_NOTES = 200
"""At most this many plan notes are kept (each tick's is counted in :attr:`PlanReplayer.replaced`)."""


@dataclasses.dataclass(frozen=True)
class PlanNote:
    """A tick where the run's plan and the replay's re-solve of it differ."""

    drone: str
    tick: int
    """The drone's tick index (0 = its first output in the log)."""
    recorded_command: tuple[float, ...]
    """u the run applied [m/s]."""
    resolved_command: tuple[float, ...] | None
    """u the replay's solve gave [m/s] (None: it gave no plan)."""
    cause: str
    used: str
    """"recorded" (the run reproduced) or "re-solved" (another configuration)."""

    @property
    def difference_mps(self) -> float:
        if self.resolved_command is None:
            return math.inf
        pairs = zip(self.recorded_command, self.resolved_command, strict=True)
        return float(max(abs(a - b) for a, b in pairs))

    def as_dict(self) -> dict:
        d = self.difference_mps
        return {"drone": self.drone, "tick": self.tick, "recorded_command": list(self.recorded_command),
                "resolved_command": None if self.resolved_command is None else list(self.resolved_command),
                "difference_mps": None if math.isinf(d) else d, "cause": self.cause, "used": self.used}


def _command(plan: dict) -> tuple[float, ...] | None:
    """A recorded plan's command, or None for one that is not three finite numbers (a damaged log)."""
    cmd = plan.get("command")
    if not isinstance(cmd, list) or len(cmd) != 3:
        return None
    try:
        out = tuple(float(x) for x in cmd)
    except (TypeError, ValueError):
        return None
    return out if all(math.isfinite(x) for x in out) else None


class PlanReplayer:
    """The Planner (planning/mpc/fleet_planner.py protocol) of a replay (module docstring).

    ``recorded``: per drone, the plan each of its recorded ticks applied (FlightLog.plans);
    ``realtime``: the log is of a real-time run (names the cause of a difference);
    ``time_limit_s``: the run's OSQP limit. The replay sets :attr:`tick` (drone → the index of the
    tick it is about to run) before each tick."""

    process = False
    dead_reason = ""

    def __init__(self, board: AgentBoard, recorded: dict[str, Sequence[dict | None]], *,
                 use_recorded: bool, realtime: bool, time_limit_s: float | None) -> None:
        self.board = board
        self.inline = InlinePlanner(board)
        self.recorded = recorded
        self.use_recorded = use_recorded
        self.realtime = realtime
        self.time_limit_s = time_limit_s
        self.tick: dict[str, int] = {}
        self._submitted: dict[str, tuple[int, int]] = {}
        """drone → (sequence, the tick index it was submitted on)."""
        self._solved: dict[str, tuple[int, ObstacleSolution | str]] = {}
        self.notes: list[PlanNote] = []
        self.replaced = 0
        """Ticks where the recorded plan was used in place of a re-solve that differed."""
        self.differing = 0
        """Ticks where the run's plan and the replay's re-solve differ (replaced or not)."""
        self.deferred = 0
        """Plans handed over later than the tick after their submit, as the run applied them."""

    # ---------------------------------------------------------------- the Planner protocol
    def register(self, name: str, mpc: ObstacleMpc) -> None:
        self.inline.register(name, mpc)

    def set_scene(self, name: str, obstacles: tuple[Ellipsoid, ...], planes: tuple[Plane, ...]) -> None:
        self.inline.set_scene(name, obstacles, planes)

    def submit(self, req: PlanRequest) -> bool:
        self.inline.submit(req)
        self._solved[req.drone] = (req.sequence, self.inline.collect(req.drone, req.sequence))
        self._submitted[req.drone] = (req.sequence, self.tick.get(req.drone, 0))
        return True

    def flush(self) -> None:
        """Nothing is queued inline."""

    def close(self) -> None:
        self.inline.close()
        self._solved.clear()

    def collect(self, name: str, sequence: int) -> ObstacleSolution | str | None:
        k = self.tick.get(name, 0)
        plans = self.recorded.get(name, ())
        seq_at = self._submitted.get(name)
        submitted = seq_at[1] if seq_at is not None and seq_at[0] == sequence else k - 1
        here = plans[k] if 0 <= k < len(plans) else None
        if here is None:
            later = any(0 <= j < len(plans) and plans[j] is not None
                        for j in range(k + 1, submitted + MAX_PLAN_DEFER_TICKS + 1))
            if later:
                return None                 # the run applied it on a later tick: not in yet
        seq, own = self._solved.pop(name, (-1, None))
        if own is None or seq != sequence:
            own = f"no plan {sequence} was submitted"
        if k > submitted + 1:
            self.deferred += 1
        if here is None:
            return own
        return self._compare(name, k, here, own)

    # ---------------------------------------------------------------- what the run applied
    def _compare(self, name: str, k: int, recorded: dict,
                 own: ObstacleSolution | str) -> ObstacleSolution | str:
        rec_cmd = _command(recorded)
        if rec_cmd is None:
            return own
        rec_fallback = bool(recorded.get("fallback"))
        if isinstance(own, ObstacleSolution):
            mine = tuple(float(x) for x in own.command)
            if mine == rec_cmd and bool(own.fallback) == rec_fallback:
                return own
        else:
            mine = None
        self.differing += 1
        cause = self._cause(recorded, own)
        used = "recorded" if self.use_recorded else "re-solved"
        if len(self.notes) < MAX_NOTES:
            self.notes.append(PlanNote(name, k, rec_cmd, mine, cause, used))
        if not self.use_recorded:
            return own
        self.replaced += 1
        return _recorded_solution(own, recorded, rec_cmd, rec_fallback)

    def _cause(self, recorded: dict, own: ObstacleSolution | str) -> str:
        reason = str(recorded.get("reason") or "")
        if "worker" in reason:
            return f"the run's planner worker gave no plan in time ({reason[:120]})"
        if isinstance(own, str):
            return f"the replay's planner gave no plan ({own[:120]})"
        if not self.realtime:
            return "the same solve gave another plan (a lockstep log: not expected)"
        limit = f" (planner_time_limit_s = {self.time_limit_s:g} s)" if self.time_limit_s else ""
        return ("a real-time solve: OSQP's wall-clock time limit" + limit + " or an earlier such solve's "
                "warm start ended it at another iterate than the replay's")


def _recorded_solution(own: ObstacleSolution | str, recorded: dict, command: tuple[float, ...],
                       fallback: bool) -> ObstacleSolution:
    """The plan the run applied, as an ObstacleSolution: its command, fallback, soft flag and reason
    (the prediction is the re-solve's where there is one: the pipeline steers by the command)."""
    cmd = np.array(command, dtype=float)
    reason = str(recorded.get("reason") or "")
    soft = bool(recorded.get("soft"))
    if isinstance(own, ObstacleSolution):
        solution = dataclasses.replace(own.solution, command=cmd, ok=not fallback)
        return dataclasses.replace(own, solution=solution, fallback=fallback, soft=soft, reason=reason)
    from groundstation.planning.mpc.linear_mpc import MpcSolution

    solution = MpcSolution(ok=not fallback, delta_u=np.zeros((1, 3)), command=cmd,
                           predicted=np.zeros((1, 9)), iterations=0, solve_time_s=0.0,
                           status="recorded", reason=reason)
    return ObstacleSolution(solution=solution, soft=soft, points=np.zeros((0, 3)), max_slack=0.0,
                            fallback=fallback, reason=reason)
