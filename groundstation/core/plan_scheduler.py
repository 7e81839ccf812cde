"""The plan scheduler: when one drone plans, what the obstacle MPC (Algorithm 4) is given, and how its
plan comes back as the velocity command u of the (6.1) reference model.

Every ``plan_every``-th control tick (staggered by the drone's index, so that N drones do not all
plan on the same tick) :meth:`PlanScheduler.submit` shares the drone's state on the agent board,
refreshes Λ̂_c with Algorithm 3 when enabled (planning/mpc/time_constant_ekf.py), and sends the
planner (planning/mpc/fleet_planner.py: inline, or the station's worker process) the state, the
previous command u(k−1), the reference window over the horizon, the self radius r_d (6.14) and the
scene: the obstacles (less one the drone is inside of, :meth:`PlanScheduler.obstacles_to_avoid`),
the geofence walls and ceiling (6.27), and the floor too in mission and hold. The plan submitted on
tick k is applied on tick k+1 (:meth:`PlanScheduler.apply_pending`), in every mode (in real time a
worker's plan still on its way waits for the next tick, within the worker's deadline); a planner that
gives no plan is replaced by the MPC's brake to hover. A worker process that died is replaced by
an inline planner.

A drone on the floor is on the board too (:meth:`PlanScheduler.offer_floor_state`), at the same
cadence, so that the others' planners avoid it.

Units SI, world frame z up; times on the pipeline's clock [s].
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence

import numpy as np

from groundstation.control.position.position_smc import PositionReference
from groundstation.core.pipeline_inputs import PoseSample
from groundstation.core.pipeline_outputs import PipelineCounters
from groundstation.drivers.rate_limited_log import RateLimitedLog
from groundstation.planning.mpc.fleet_planner import InlinePlanner, Planner, PlanRequest
from groundstation.planning.mpc.linear_mpc import MpcConfig
from groundstation.planning.mpc.obstacle_mpc import ObstacleMpc, ObstacleMpcConfig, ObstacleSolution
from groundstation.planning.mpc.time_constant_ekf import (
    TimeConstantEkf,
    TimeConstantEkfConfig,
    lambda_changed_enough,
)
from groundstation.planning.scene.agent_board import AgentBoard
from groundstation.planning.scene.obstacles import (
    AgentState,
    Ellipsoid,
    Plane,
    flight_planes,
    geofence,
    self_radius,
)

PIPELINE_INPUT_REFERENCE = "model"
"""What the MPC penalises u against (planning/mpc/linear_mpc.py): ``"model"``, the input that makes the
discretised (6.1) model with the current Λ̂_c follow the reference window's velocities, so that with no
active constraint the reference model reproduces the mission reference and the SMC gets its position,
velocity and acceleration (a_r = Λ(u − V_r)) as feedforward (measured: the thesis helix 8.8 → 1.1 cm
RMSE in lockstep); ``"velocity"`` (V_d) lagged it by 27-29° at 0.2 Hz."""
FLOOR_AGENT_COVARIANCE = np.diag([1e-6] * 3 + [1e-4] * 3)
FLOOR_AGENT_COVARIANCE.setflags(write=False)
"""The covariance [m², m²/s²] a drone on the floor is shared with: mocap's millimetre, at rest."""

Reference = Callable[[float], PositionReference]
"""A reference trajectory: its (position, velocity, ...) at a time [s] since it began."""


MAX_PLAN_DEFER_TICKS = 3
"""The latest tick after its submit a plan is applied on (the worker's deadline, two periods, falls
before it: a plan not in by then has become its brake-to-hover fallback)."""


class PlanScheduler:
    """One drone's planning (module docstring).

    ``plan_every``: control ticks per plan; ``plan_offset``: the tick (mod ``plan_every``) this drone
    plans on; ``initial_lambda``: Λ_c [1/s] the MPC starts with; ``obstacles``: the scene's ellipsoids;
    ``fence_lower``, ``fence_upper`` [m]: the geofence; ``estimate_lambda``: run Algorithm 3;
    ``planner``: where plans are solved (None: inline). Counts into ``counters``, logs through ``log``."""

    def __init__(self, name: str, plan_every: int, plan_offset: int, mpc_config: MpcConfig,
                 initial_lambda: Sequence[float], obstacles: tuple[Ellipsoid, ...],
                 fence_lower: Sequence[float], fence_upper: Sequence[float], estimate_lambda: bool,
                 planner: Planner | None, board: AgentBoard,
                 counters: PipelineCounters, log: RateLimitedLog) -> None:
        self.name = name
        self.plan_every = plan_every
        self.plan_offset = plan_offset
        self.mpc_config = mpc_config
        self.obstacle_config = ObstacleMpcConfig()
        self.mpc = ObstacleMpc(self.mpc_config, self.obstacle_config, initial_lambda)
        self.board = board
        self.planner: Planner = planner if planner is not None else InlinePlanner(board)
        self.planner.register(self.name, self.mpc)
        self.estimate_lambda = estimate_lambda
        self.lambda_ekf: TimeConstantEkf | None = None
        """Algorithm 3's estimate of Λ_c (from each take-off on, when enabled)."""
        self.counters = counters
        self._log = log
        self.obstacles = obstacles
        """The ellipsoids to avoid (replaced by the pipeline's obstacle updates)."""
        lo, hi = fence_lower, fence_upper
        self.planes: tuple[Plane, ...] = flight_planes(lo, hi)
        # in mission and hold the floor is a plane too: nothing else keeps a planner that makes way
        # for a drone above from pushing its own into the floor (measured in ``bench faults``: the
        # hard QP's plan went 0.8 m below it). Not in take-off and landing, which start and end on it
        self.planes_in_the_air: tuple[Plane, ...] = self.planes + tuple(
            p for p in geofence(lo, hi) if p.normal[2] > 0.5)
        self._scene: tuple | None = None
        self._plan_sequence = 0
        self._pending_plan: tuple[PlanRequest, int] | None = None
        """The plan request submitted and not yet applied, with its tick index."""
        self._deferred: int | None = None
        """The sequence number of the request the worker had not answered on its next tick."""
        self.last_plan: ObstacleSolution | None = None
        """The plan applied last."""
        self.fallback_since: float | None = None
        """Since when every plan has been a brake to hover [s] (None: the last one was not)."""
        self._window_memo: tuple[object, dict[float, tuple]] = (None, {})
        self._obstacles_ignored: tuple[Ellipsoid, ...] = ()
        self._kept_obstacles: tuple[Ellipsoid, ...] | None = None

    def due(self, tick_index: int) -> bool:
        """This drone plans on control tick ``tick_index``."""
        return (tick_index - self.plan_offset) % self.plan_every == 0

    def start_flight(self, position: np.ndarray) -> None:
        """A take-off from ``position`` [m]: Algorithm 3 starts afresh from the MPC's Λ_c (when enabled)."""
        if self.estimate_lambda:
            self.lambda_ekf = TimeConstantEkf(
                position, self.mpc.lambda_c,
                TimeConstantEkfConfig(sample_time_s=self.mpc_config.sample_time_s, position_variance=1e-4)
            )

    def offer_floor_state(self, t: float, tick_index: int, pose: PoseSample | None,
                          mocap_timeout_s: float) -> None:
        """A drone on the floor is on the board too, where mocap sees it, at rest: the others' planners
        must not land on it (measured in ``bench faults``: a drone that had come down blind beside its
        mission's place was landed on by the other drone, whose landing began above it). Only with a
        pose at most ``mocap_timeout_s`` old, on this drone's planner ticks."""
        if pose is None or (tick_index - self.plan_offset) % self.plan_every \
                or t - pose.t > mocap_timeout_s:
            return
        self.board.offer(AgentState.own(self.name, np.asarray(pose.position, float), np.zeros(3),
                                        FLOOR_AGENT_COVARIANCE, t), t)

    def submit(self, t: float, tick_index: int, p: np.ndarray, v: np.ndarray, covariance: np.ndarray,
               previous_command: np.ndarray, reference: Reference, reference_t0: float, cap: float,
               airborne: bool) -> None:
        """Algorithm 4's inputs at ``t`` (state ``p`` [m], ``v`` [m/s], u(k−1) ``previous_command`` [m/s],
        the window of ``reference`` (begun at ``reference_t0`` [s], waiting at ``cap`` [s] into it),
        the scene) to the planner. ``covariance``: the estimate's, at least 6x6 (position, velocity
        first); ``airborne``: in mission or hold (the floor is then a plane too)."""
        c = self.mpc_config
        cov = covariance[0:3, 0:3]
        # rounded up to the millimetre: as safe, and the planner's cached obstacle arrays (keyed on
        # r_d) survive from tick to tick instead of being rebuilt for a micrometre's change
        r_d = math.ceil(self_radius(cov) * 1000.0) / 1000.0
        # the drone's own estimate (its filter's covariance): checked for finiteness only (AgentState.own)
        self.board.offer(AgentState.own(self.name, p, v, covariance[0:6, 0:6], t), t)
        if self.lambda_ekf is not None:
            if self.counters.plans > 0:
                self.lambda_ekf.predict(previous_command)
            self.lambda_ekf.update_position(p)
            if lambda_changed_enough(self.mpc.lambda_c, self.lambda_ekf.lambda_c):
                self.mpc.set_model(self.lambda_ekf.lambda_c)
        window = self.reference_window(reference, t - reference_t0, c.sample_time_s, c.horizon + 1, cap)
        scene = (self.obstacles_to_avoid(p), self.planes_in_the_air if airborne else self.planes)
        if self._scene is None or self._scene[0] is not scene[0] or self._scene[1] is not scene[1]:
            self._scene = scene
            self.planner.set_scene(self.name, *scene)
        self._plan_sequence += 1
        req = PlanRequest(
            self.name,
            self._plan_sequence,
            t,
            np.concatenate([p, v]),
            previous_command.copy(),
            window,
            r_d,
            tuple(float(x) for x in self.mpc.lambda_c),
        )
        if not self.planner.submit(req) and self.planner.process:
            self._log.warn("planner_inline", f"{self.name}: planner worker gone "
                           f"({self.planner.dead_reason}): planning inline", level=logging.ERROR)
            self.planner = InlinePlanner(self.board)
            self.planner.register(self.name, self.mpc)
            self.planner.set_scene(self.name, *scene)
            self.planner.submit(req)
        self._pending_plan = (req, tick_index)

    def reference_window(self, reference: Reference, t0: float, ts: float, n: int,
                         cap: float = math.inf) -> np.ndarray:
        """The reference's (position, velocity) at ``min(t0 + i ts, cap)``, i < n [s since the
        reference began], (n, 6) [m, m/s]; ``cap``: the take-off waits at the climb's end.

        Consecutive plans' windows overlap in all but one sample, so samples are kept, keyed on
        their time to the nanosecond (and the reference object): a plan evaluates one new sample
        where it evaluated n."""
        if self._window_memo[0] is not reference:
            self._window_memo = (reference, {})
        memo = self._window_memo[1]
        rows, keep = [], {}
        for i in range(n):
            tau = min(t0 + i * ts, cap)
            key = round(tau, 9)
            row = memo.get(key)
            if row is None:
                r = reference(tau)
                row = (*r.position, *r.velocity)
            keep[key] = row
            rows.append(row)
        self._window_memo = (reference, keep)
        return np.array(rows, dtype=float)

    def apply_pending(self, t: float, tick_index: int) -> ObstacleSolution | None:
        """The plan submitted on the previous tick, to apply now at ``t`` (its ``command`` is the new
        u). In real time a worker's plan not in yet is asked for again on the next ticks, at most
        :data:`MAX_PLAN_DEFER_TICKS` after the submit (None until then: the command stays); one older
        than that (the drone left the closed loop in between) is dropped (None)."""
        pending = self._pending_plan
        if pending is None:
            return None
        req, tick = pending
        age = tick_index - tick
        if not (age == 1 or (req.sequence == self._deferred and 1 < age <= MAX_PLAN_DEFER_TICKS)):
            self._pending_plan = None
            return None
        sol = self.planner.collect(self.name, req.sequence)
        if sol is None:
            # not in yet, within its deadline (a worker with a per-tick wait): the command stays, and
            # the next tick asks again; the worker says "late" at the deadline
            self._deferred = req.sequence
            return None
        self._pending_plan = None
        if isinstance(sol, str):
            sol = self.mpc.brake_to_hover(req.state, req.previous_command, sol)
        self.counters.plans += 1
        if sol.fallback:
            self.counters.plan_fallbacks += 1
            key = sol.reason.split(" after ")[0][:80]
            self.counters.fallback_reasons[key] = self.counters.fallback_reasons.get(key, 0) + 1
            self._log.warn("plan_fallback", f"{self.name}: planner brakes to hover: {sol.reason}")
            if self.fallback_since is None:
                self.fallback_since = t
        else:
            self.fallback_since = None
        self.last_plan = sol
        return sol

    def obstacles_to_avoid(self, p: np.ndarray) -> tuple[Ellipsoid, ...]:
        """The obstacles the planner gets at ``p`` [m]: all, except one whose own surface (not inflated)
        holds the estimate. A drone cannot be inside a real obstacle, so that one is wrong (a hostile
        or mistaken scene, or mocap calibrated off): measured with a 100 m ellipsoid round a hovering
        drone, the planner's soft constraint drove it out along the nearest way, into the floor, at
        full speed. Inside its inflation only (a soft tick beside a real obstacle), it stays: the
        slack (6.29) pushes the drone out gently."""
        inside = tuple(e for e in self.obstacles if _inside_ellipsoid(e, p))
        if not inside:
            self._obstacles_ignored = ()
            return self.obstacles
        kept = tuple(e for e in self.obstacles if not any(e is x for x in inside))
        # compared by identity: an Ellipsoid's == compares numpy arrays, which has no truth value
        if not _same_objects(inside, self._obstacles_ignored):
            self._obstacles_ignored = inside
            self.counters.obstacles_ignored += 1
            self._log.warn("obstacle_ignored", f"{self.name}: inside obstacle(s) "
                           + ", ".join(f"centre {tuple(round(float(x), 2) for x in e.centre)}"
                                       for e in inside)
                           + ": a drone cannot be inside a real one, so it is not avoided while the drone is",
                           level=logging.WARNING)
        # the same tuple object while the set is unchanged (the planner caches its arrays on it)
        if self._kept_obstacles is None or not _same_objects(self._kept_obstacles, kept):
            self._kept_obstacles = kept
        return self._kept_obstacles


def _same_objects(a: Sequence, b: Sequence) -> bool:
    """The same objects in the same order."""
    return len(a) == len(b) and all(x is y for x, y in zip(a, b, strict=True))


def _inside_ellipsoid(e: Ellipsoid, p) -> bool:
    """``p`` [m] inside the ellipsoid's own surface (not inflated)."""
    d = np.asarray(p, float) - np.asarray(e.centre, float)
    local = np.asarray(e.rotation, float).T @ d
    return float(np.sum((local / np.asarray(e.half_axes, float)) ** 2)) < 1.0
