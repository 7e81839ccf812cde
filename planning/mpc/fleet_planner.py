"""The planners of a fleet behind one interface, and the one that plans inline.

Each pipeline hands its planner a :class:`PlanRequest` on its planner tick k and collects the
solution on tick k+1 (groundstation/core/plan_scheduler.py). A :class:`Planner` is anything that
takes such requests: :class:`InlinePlanner` solves them at submit time with the pipeline's own
:class:`~groundstation.planning.mpc.obstacle_mpc.ObstacleMpc` and the station's agent board
(lockstep, or ``station.planner_process = false``); the station's worker process
(groundstation/station/planner_worker.py) solves them on another core with a
:class:`DronePlanner` per drone, the same code. What is within reach of a plan
(:func:`within_reach`) is chosen in the planner, with the agents' predictions.

Pure: no I/O, no clock; the request carries its time. World frame, SI units.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from groundstation.control.math.frozen_records import fast_init
from groundstation.planning.mpc.linear_mpc import MpcConfig
from groundstation.planning.mpc.obstacle_mpc import ObstacleMpc, ObstacleMpcConfig, ObstacleSolution
from groundstation.planning.scene.agent_board import AgentBoard
from groundstation.planning.scene.agent_prediction import AgentPrediction
from groundstation.planning.scene.obstacles import Ellipsoid, Plane


@fast_init
@dataclass(frozen=True)
class PlanRequest:
    """One plan of Algorithm 4 at time ``t`` [s] (the agent board's clock).

    ``state`` [P; V] [m, m/s] and ``previous_command`` u(k−1) [m/s], world frame; ``reference``
    (H_p+1, 6) [P_d; V_d]; ``self_radius_m`` r_d (6.14); ``lambda_c`` the model the plan must use
    (6.2); ``sequence`` numbers the drone's requests."""

    drone: str
    sequence: int
    t: float
    state: np.ndarray
    previous_command: np.ndarray
    reference: np.ndarray
    self_radius_m: float
    lambda_c: tuple[float, float, float]


class Planner(Protocol):
    """What a pipeline's plan scheduler needs of a planner: :class:`InlinePlanner`, or the station's
    worker process (groundstation/station/planner_worker.py, ``PlannerProcess``)."""

    process: bool
    """True when the plans are made in another process (which can die: see ``dead_reason``)."""
    dead_reason: str
    """Why a process planner stopped ("" while it runs)."""

    def register(self, name: str, mpc: ObstacleMpc) -> None: ...

    def set_scene(self, name: str, obstacles: tuple[Ellipsoid, ...], planes: tuple[Plane, ...]) -> None: ...

    def submit(self, req: PlanRequest) -> bool: ...

    def collect(self, name: str, sequence: int) -> ObstacleSolution | str | None:
        """The plan, the reason there is none, or None: not in yet, ask again next tick (a worker)."""

    def flush(self) -> None:
        """Send what is queued for the planner (the fleet shell calls it after every tick)."""

    def close(self) -> None: ...


def within_reach(p: np.ndarray, v: np.ndarray, r_d: float, agents: list[AgentPrediction],
                 obstacles: tuple[Ellipsoid, ...], planes: tuple[Plane, ...], mpc_config: MpcConfig,
                 obstacle_config: ObstacleMpcConfig):
    """The obstacles, other drones and planes that can matter to a plan from ``p``, ``v``: within
    the distance the plan can cover over the horizon (max(|V|, u_max) H_p T_s) plus the
    constraint's activation distance, or, for the sigmoid costs, where they are still live (2.8×
    the inflated size: z < 1.4, beyond which the cost's slope is under the planner's threshold).
    The others would only give zero rows and dead terms, at a price per candidate on every tick."""
    c, oc = mpc_config, obstacle_config
    reach = max(float(np.linalg.norm(v)), c.max_command_mps) * c.horizon * c.sample_time_s
    near = reach + oc.activation_distance_m
    ellipsoids = tuple(
        e for e in obstacles
        if float(np.linalg.norm(p - e.centre))
        - 2.8 * oc.cost_safety_factor * (float(np.max(e.half_axes)) + r_d) < near
    )
    near_planes = tuple(pl for pl in planes if float(np.dot(pl.normal, p - pl.point)) < near + r_d)
    if not agents:
        return ellipsoids, [], near_planes
    # every agent's closest approach over the horizon in one numpy pass (the same numbers as one
    # pass per agent: elementwise, then 3-term sums per row; a pass per agent was a tenth of a plan)
    table = np.array([a.table for a in agents])                                   # (A, H_p+1, 5)
    closest = (np.linalg.norm(table[:, :, 0:3] - p, axis=2) - 1.6 * table[:, :, 4]).min(axis=1)
    kept = [a for a, d in zip(agents, closest.tolist(), strict=True) if d < near]
    return ellipsoids, kept, near_planes


class DronePlanner:
    """One drone's planner and scene, inline or in the worker."""

    def __init__(self, mpc: ObstacleMpc) -> None:
        self.mpc = mpc
        self.obstacles: tuple[Ellipsoid, ...] = ()
        self.planes: tuple[Plane, ...] = ()
        self._near_planes: tuple[Plane, ...] = ()

    def solve(self, board: AgentBoard, req: PlanRequest) -> ObstacleSolution:
        mpc, c, oc = self.mpc, self.mpc.config, self.mpc.oc
        if tuple(float(x) for x in mpc.lambda_c) != req.lambda_c:
            mpc.set_model(req.lambda_c)
        p, v = req.state[0:3], req.state[3:6]
        agents = board.predictions(req.t, req.drone, c.sample_time_s, c.horizon, req.self_radius_m,
                                   oc.safety_factor, oc.cost_safety_factor,
                                   # the planner has slots for the nearest few; the others are farther
                                   nearest_to=p, limit=oc.max_agents,
                                   velocity_memory_s=oc.agent_velocity_memory_s)
        ellipsoids, agents, planes = within_reach(p, v, req.self_radius_m, agents, self.obstacles,
                                                  self.planes, c, oc)
        # the same tuple object while the set is unchanged: the planner keeps its cached arrays
        old = self._near_planes
        if len(planes) != len(old) or any(a is not b for a, b in zip(planes, old, strict=True)):
            self._near_planes = planes
        return mpc.solve(req.state, req.previous_command, req.reference, ellipsoids=ellipsoids,
                         agents=agents, planes=self._near_planes, self_radius_m=req.self_radius_m)


class InlinePlanner:
    """Plans in the caller's thread with the pipeline's own planner object and the station's board
    (lockstep, or ``station.planner_process = false``)."""

    process = False
    dead_reason = ""
    """Never set: an inline planner cannot die apart from the loop."""

    def __init__(self, board: AgentBoard) -> None:
        self.board = board
        self._drones: dict[str, DronePlanner] = {}
        self._results: dict[str, tuple[int, ObstacleSolution]] = {}

    def register(self, name: str, mpc: ObstacleMpc) -> None:
        self._drones[name] = DronePlanner(mpc)

    def set_scene(self, name: str, obstacles: tuple[Ellipsoid, ...], planes: tuple[Plane, ...]) -> None:
        d = self._drones[name]
        d.obstacles, d.planes = obstacles, planes

    def submit(self, req: PlanRequest) -> bool:
        self._results[req.drone] = (req.sequence, self._drones[req.drone].solve(self.board, req))
        return True

    def collect(self, name: str, sequence: int) -> ObstacleSolution | str:
        seq, sol = self._results.pop(name, (-1, None))
        return sol if seq == sequence and sol is not None else f"no plan {sequence} was submitted"

    def flush(self) -> None:
        """Nothing queued inline (the worker's planner sends its board updates here)."""

    def close(self) -> None:
        self._results.clear()
