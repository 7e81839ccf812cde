"""``groundstation bench mpc``: the MPC local planner (SPEC chapter 5) in closed loop and its solve time.

Closed loop: the station's own pipelines (groundstation/core/drone_pipeline.py) in the fleet shell,
in lockstep with the simulated firmware and physics (groundstation/station/lockstep_sim.py), as
``sim --fast`` flies them. Each drone takes off, holds its start, and at its departure gets its
goal as a goto whose move is a step (:data:`STEP_SPEED_MPS`): from there the planner alone decides
the way. Per drone, every T_s = 0.1 s: Algorithm 3 updates Λ̂_c from the mocap position (truth +
1 mm noise, OptiTrack-like), the MPC model is re-discretised when Λ̂_c moved by > 5 %, the drone
publishes its estimate to the agent board and the obstacle MPC plans against the others' stamped
states. Every 10 ms the velocity command u drives the reference model V̇_r = Λ_actual (u − V_r),
Ṗ_r = V_r (the (6.1) model with Λ_actual = 0.5 I, (6.33): ``planner.response_lambda``), whose
state is the position SMC's reference (P_d, V_d, V̇_d); the SMC's thrust vector goes through the
thrust map to RPYT setpoints for the simulated firmware (onboard PID attitude). So "Λ_actual" is
the closed loop that the planner sees, which is what (6.1) models [A-36]; the SMC and the real
drone dynamics sit in between.

Solve time. Planner-only swaps on the (6.1) plant (N+1 drones crossing through the centre, so that
the agents are near) with 0, 1 or 4 ellipsoids, timing every ``ObstacleMpc.solve`` call (Python
included). The CVXPY comparison builds the very QP of each tick (P, q, A, l, u taken from the
planner) as a user would write it in CVXPY and solves it with Clarabel.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import logging
import math
import platform
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from groundstation.bench.bench_sim import one_core
from groundstation.core.flight_state import FlightState
from groundstation.core.pipeline_inputs import GotoRequest, ObstacleUpdate
from groundstation.drivers.rate_limited_log import RateLimitedLog
from groundstation.planning.mpc.linear_mpc import MpcConfig
from groundstation.planning.mpc.mpc_model import discretise
from groundstation.planning.mpc.obstacle_mpc import AgentPrediction, ObstacleMpc
from groundstation.planning.scene.obstacles import (
    CRAZYFLIE_HALF_SIZE_M,
    SF_CONSTRAINT,
    AgentState,
    Ellipsoid,
    agent_radius,
    ellipsoid_distance,
)

_log = logging.getLogger(__name__)
L = CRAZYFLIE_HALF_SIZE_M
#: The thesis's obstacle (SPEC §5.7): centre [2, 2, 2] m, half-axes 8l, 8l, 10l.
THESIS_ELLIPSOID = Ellipsoid((2.0, 2.0, 2.0), (8 * L, 8 * L, 10 * L))
GOAL_TOLERANCE_M = 0.1
#: The scenarios run without the solver's real-time limit, so that their figures are the same on
#: every machine; the timing runs keep the default limit and count its fallbacks.
SCENARIO_MPC = MpcConfig(time_limit_s=1.0)
POSITION_NOISE_M = 1e-3
VELOCITY_NOISE_MPS = 5e-3
#: The covariance every drone shares with its state, and its own sphere r_d = l + 3σ (6.14), in
#: the planner-only timing runs (the flights use the pipeline's own, from its estimate).
SHARED_COVARIANCE = np.diag([POSITION_NOISE_M**2] * 3 + [VELOCITY_NOISE_MPS**2] * 3)
SELF_RADIUS_M = L + 3 * POSITION_NOISE_M
HOLD_MIN_M = 0.3
"""A start below this height [m] is held this high (the station takes off before it flies anywhere)."""
FENCE_ROOM_M = 2.0
"""The flights' geofence: this much room [m] round every start and goal (the planner's walls far off)."""
STEP_SPEED_MPS = 1e4
"""The goto's speed: its move takes under a millisecond, so the planner's reference window holds
the goal from the first sample on, a step as SPEC §5.7's scenario gives it."""
THESIS_INPUT_REFERENCE = "zero"
"""The flights' MPC penalises u against zero, as the thesis writes (6.7) (the station's pipeline
uses ``"model"``: groundstation/core/drone_pipeline.py ``PIPELINE_INPUT_REFERENCE``): the planner
of SPEC §5.7's scenarios, whose figures these are to compare with."""
TAKEOFF_SPEED_MPS = 1.0
"""The flights' climb [m/s]: what the bench measures begins at the departure; the climb before it
is simulated time to pay for (the mission's default 0.4 m/s took 7.6 s to the 1 m hold)."""
TAKEOFF_BOUND_S = 30.0
"""At most this long [s] for every drone to take off and reach the mission (the run's length bound;
it ends when the flight has been flown)."""


@dataclass(frozen=True)
class DroneTask:
    """Start on the floor below ``start`` (x, y), take off and hold ``start`` (at least
    :data:`HOLD_MIN_M` up) for ``depart_s`` once every drone is in the mission, then the goal."""

    name: str
    start: tuple[float, float, float]
    goal: tuple[float, float, float]
    depart_s: float = 0.0


@dataclass
class DroneFlight:
    name: str
    goal: np.ndarray
    depart_s: float
    times: list[float] = field(default_factory=list)
    positions: list[np.ndarray] = field(default_factory=list)
    solve_ms: list[float] = field(default_factory=list)
    fallbacks: int = 0
    fallback_reasons: dict[str, int] = field(default_factory=dict)
    soft_ticks: int = 0
    lambda_final: tuple[float, float, float] = (math.nan,) * 3

    def path(self) -> np.ndarray:
        return np.asarray(self.positions)

    def time_to_goal_s(self) -> float:
        """First time after departure from which the drone stays within GOAL_TOLERANCE_M of its goal."""
        d = np.linalg.norm(self.path() - self.goal, axis=1)
        outside = np.flatnonzero(d >= GOAL_TOLERANCE_M)
        if outside.size == 0:
            return 0.0
        last = outside[-1] + 1
        if last >= len(self.times):
            return math.inf
        return self.times[last] - self.depart_s

    def reached(self) -> bool:
        return bool(np.linalg.norm(self.positions[-1] - self.goal) < GOAL_TOLERANCE_M)


def _reference(target: np.ndarray, horizon: int) -> np.ndarray:
    ref = np.zeros((horizon + 1, 6))
    ref[:, 0:3] = target
    return ref


def _task_config(tasks: Sequence[DroneTask], estimate_lambda: bool, lambda_actual: float, lambda_mpc: float,
                 seed: int, max_speed_mps: float):
    """The station configuration that flies ``tasks``: each drone on the floor below its start,
    taking off to hold its start (at least :data:`HOLD_MIN_M` up), the planner's (6.1) Λ, its
    initial Λ_c and its Algorithm 3 as asked, a geofence with room round every start and goal, and
    mocap of the truth with the bench's 1 mm noise."""
    from groundstation.config.station_config import parse_config

    holds = [(t.start[0], t.start[1], max(t.start[2], HOLD_MIN_M)) for t in tasks]
    points = np.array([*holds, *(t.goal for t in tasks)], float)
    lo, hi = points.min(axis=0) - FENCE_ROOM_M, points.max(axis=0) + FENCE_ROOM_M
    takeoff = float(np.mean([h[2] for h in holds]))
    return parse_config({
        "safety": {"geofence_lower": [float(lo[0]), float(lo[1]), 0.0],
                   "geofence_upper": [float(hi[0]), float(hi[1]), float(hi[2])]},
        "planner": {"response_lambda": [lambda_actual] * 3, "initial_lambda": [lambda_mpc] * 3,
                    "estimate_lambda": estimate_lambda, "max_speed_mps": max_speed_mps},
        "mission": {"takeoff_height_m": takeoff, "takeoff_speed_mps": TAKEOFF_SPEED_MPS,
                    "hover_before_s": 0.2},
        "drones": [{"name": t.name, "uri": f"sim://{t.name}", "start": [t.start[0], t.start[1], 0.0],
                    # held until the goto; the mission would land it at the end of this
                    "trajectory": {"kind": "hover", "position": list(h), "duration_s": 3600.0}}
                   for t, h in zip(tasks, holds, strict=True)],
        "sim": {"duration_s": 3600.0, "seed": seed, "mocap_noise_m": POSITION_NOISE_M},
        "api": {"enabled": False},
    }, "<bench mpc>", name="bench-mpc")


class _Flights:
    """The observer of a bench flight: holds the drones at their starts until every one is in the
    mission and ``depart_s`` more have passed (settled there), then sends each its goal (a goto
    through the fleet shell, at a speed that makes it a step: the MPC alone decides how the drone
    gets there), and records the true positions for ``fly_s`` (:meth:`over` then ends the run)."""

    def __init__(self, sim, tasks: Sequence[DroneTask], fly_s: float) -> None:
        self.sim, self.tasks, self.fly_s = sim, list(tasks), fly_s
        self.hold_s = max(t.depart_s for t in tasks)
        self.flights = [DroneFlight(t.name, np.asarray(t.goal, float), math.inf) for t in tasks]
        self._mission_since: float | None = None
        self._end_s = math.inf

    def __call__(self, view) -> None:
        if self._mission_since is None:
            if any(o.state is not FlightState.MISSION for o in view.outputs):
                return
            self._mission_since = view.t
        if math.isinf(self.flights[0].depart_s):
            if view.t < self._mission_since + self.hold_s:
                return
            for i, task in enumerate(self.tasks):
                self.sim.fleet.submit(i, GotoRequest(tuple(float(x) for x in task.goal), STEP_SPEED_MPS))
                self.flights[i].depart_s = view.t
            self._end_s = view.t + self.fly_s
        if self.over(view.t):
            return
        for i, f in enumerate(self.flights):
            f.times.append(view.t)
            f.positions.append(np.asarray(view.positions[i], float).copy())

    def over(self, t: float) -> bool:
        """Whether the flight has been flown at ``t`` [s] (the run ends there)."""
        return t >= self._end_s


def _timed(flight: DroneFlight, mpc: ObstacleMpc, log: RateLimitedLog, clock) -> None:
    """Time every solve of ``mpc`` (wall time of ObstacleMpc.solve, Python included) into
    ``flight``, with its fallbacks and soft ticks."""
    solve = mpc.solve

    def timed(*args, **kwargs):
        t0 = time.perf_counter()
        sol = solve(*args, **kwargs)
        flight.solve_ms.append((time.perf_counter() - t0) * 1e3)
        if sol.fallback:
            log.warn(f"fallback_{flight.name}", f"{flight.name} at t={clock():.2f} s: planner brakes to "
                     f"hover: {sol.reason}")
            flight.fallbacks += 1
            key = sol.reason.split(" after ")[0][:80]
            flight.fallback_reasons[key] = flight.fallback_reasons.get(key, 0) + 1
        flight.soft_ticks += int(sol.soft)
        return sol

    mpc.solve = timed  # type: ignore[method-assign]


def fly(tasks: Sequence[DroneTask], ellipsoids: Sequence[Ellipsoid] = (), duration_s: float = 20.0,
        estimate_lambda: bool = True, lambda_actual: float = 0.5, lambda_mpc: float = 1.0,
        seed: int = 3, mpc_config: MpcConfig | None = None,
        input_reference: str = THESIS_INPUT_REFERENCE) -> list[DroneFlight]:
    """Fly ``tasks`` together through the station's own pipelines in the fleet shell, lockstep
    (module docstring). ``duration_s``: the flight from the start: the drones fly
    ``duration_s − depart_s`` after their departure. ``mpc_config``: the planner's time limit and
    velocity bound (the rest is the pipeline's MPC, its input reference ``input_reference``).
    Returns one record per drone."""
    from groundstation.station.lockstep_sim import LockstepSimulation

    mpc = mpc_config or MpcConfig()
    cfg = _task_config(tasks, estimate_lambda, lambda_actual, lambda_mpc, seed, mpc.max_speed_mps)
    sim = LockstepSimulation(cfg, "bench-mpc", planner_time_limit_s=mpc.time_limit_s)
    watch = _Flights(sim, tasks, duration_s - max(t.depart_s for t in tasks))
    sim.observer = watch
    use_input_reference(sim.pipelines, input_reference)
    # on the simulated clock, so that the log is the same on every run
    fallback_log = RateLimitedLog(_log, period_s=1.0, clock=lambda: sim.t)
    for flight, p in zip(watch.flights, sim.pipelines, strict=True):
        _timed(flight, p.scheduler.mpc, fallback_log, lambda: sim.t)
    for i in range(len(tasks)):
        sim.fleet.submit(i, ObstacleUpdate(tuple(ellipsoids)))
    sim.run(TAKEOFF_BOUND_S + duration_s, until=watch.over)
    for flight, p in zip(watch.flights, sim.pipelines, strict=True):
        scheduler = p.scheduler
        est = scheduler.lambda_ekf if estimate_lambda and scheduler.lambda_ekf is not None else scheduler.mpc
        flight.lambda_final = tuple(float(x) for x in est.lambda_c)
        if not flight.positions:
            raise RuntimeError(f"bench mpc: {flight.name} never reached the mission state "
                               f"({p.state.value}): {p.fsm.failsafes}")
    return watch.flights


# ----------------------------------------------------------------------------------- scenarios


def obstacle_scenario(estimate_lambda: bool = True, lambda_mpc: float = 1.0, duration_s: float = 20.0,
                      seed: int = 3, mpc_config: MpcConfig | None = None, recording=None,
                      name: str = "obstacle") -> dict:
    """SPEC §5.7 scenario 1 in closed loop: origin → [3, 3, 3] past the thesis's ellipsoid.
    ``recording``: a groundstation.views.planner_view.PlannerRecording to draw the flight into."""
    flight = fly([DroneTask("cf1", (0.0, 0.0, 0.0), (3.0, 3.0, 3.0))], [THESIS_ELLIPSOID], duration_s,
                 estimate_lambda=estimate_lambda, lambda_mpc=lambda_mpc, seed=seed, mpc_config=mpc_config)[0]
    if recording is not None:
        recording.add_scenario(name, [flight], [THESIS_ELLIPSOID])
    dist = ellipsoid_distance(THESIS_ELLIPSOID, flight.path())
    return {"reached": flight.reached(), "time_to_goal_s": round(flight.time_to_goal_s(), 2),
            "min_clearance_m": round(float(dist.min()) - L, 4),
            "lambda_c_final": [round(x, 4) for x in flight.lambda_final],
            "fallbacks": flight.fallbacks, "soft_ticks": flight.soft_ticks,
            "solve_ms_p50": round(float(np.median(flight.solve_ms)), 3),
            "solve_ms_p99": round(float(np.percentile(flight.solve_ms, 99)), 3)}


def swap_tasks(n: int, radius_m: float = 1.5, height_m: float = 1.0,
               depart_s: float = 3.0) -> list[DroneTask]:
    """``n`` drones on a circle round the origin, each to the opposite point; heights alternate by
    ±5 cm and the circle is turned by 5° so the crossing is not perfectly symmetric."""
    tasks = []
    for j in range(n):
        ang = 2 * math.pi * j / n + math.radians(5)
        h = height_m + (0.05 if j % 2 else -0.05)
        start = (radius_m * math.cos(ang), radius_m * math.sin(ang), h)
        goal = (-start[0], -start[1], h)
        tasks.append(DroneTask(f"cf{j + 1}", start, goal, depart_s))
    return tasks


def swap_scenario(n: int, duration_s: float = 30.0, seed: int = 4,
                  mpc_config: MpcConfig | None = None, recording=None) -> dict:
    """Thesis §6.1.5 scenario 2 (results missing from the text): ``n`` drones swap across a
    stationary ellipsoid at the centre, sharing their states through the agent board."""
    obstacle = Ellipsoid((0.0, 0.0, 1.0), (8 * L, 8 * L, 10 * L))
    tasks = swap_tasks(n)
    flights = fly(tasks, [obstacle], duration_s, estimate_lambda=True, seed=seed, mpc_config=mpc_config)
    if recording is not None:
        recording.add_scenario(f"swap{n}", flights, [obstacle])
    paths = np.stack([f.path() for f in flights])                 # (n, T, 3)
    r_min = agent_radius(3 * POSITION_NOISE_M, L, SELF_RADIUS_M, SF_CONSTRAINT)   # (6.18)
    min_pair = math.inf
    violations = 0
    contacts = 0
    for a in range(n):                  # the paths begin at the departure
        for b in range(a + 1, n):
            d = np.linalg.norm(paths[a] - paths[b], axis=1)
            min_pair = min(min_pair, float(d.min()))
            violations += int(d.min() < r_min)
            contacts += int(d.min() < 2 * L)
    clearance = min(float(ellipsoid_distance(obstacle, f.path()).min()) for f in flights) - L
    solve = np.concatenate([f.solve_ms for f in flights])
    return {"drones": n, "collisions": violations, "min_pair_distance_m": round(min_pair, 4),
            "constraint_distance_m": round(r_min, 4), "frame_contacts": contacts,
            "min_clearance_m": round(clearance, 4), "inside_ellipsoid": int(clearance < 0),
            "all_reached": all(f.reached() for f in flights),
            "time_to_goal_s": round(max(f.time_to_goal_s() for f in flights), 2),
            "fallbacks": sum(f.fallbacks for f in flights), "soft_ticks": sum(f.soft_ticks for f in flights),
            "solve_ms_p50": round(float(np.median(solve)), 3),
            "solve_ms_p99": round(float(np.percentile(solve, 99)), 3)}


# ----------------------------------------------------------------------------------- solve time


def _timing_obstacles(count: int) -> list[Ellipsoid]:
    """0, 1 or 4 ellipsoids round the crossing: the thesis's one at the centre plus three others."""
    centre = Ellipsoid((0.0, 0.0, 1.0), (8 * L, 8 * L, 10 * L))
    others = [Ellipsoid((0.9, 0.6, 1.0), (0.15, 0.15, 0.3)), Ellipsoid((-0.8, 0.7, 1.1), (0.2, 0.12, 0.25)),
              Ellipsoid((0.2, -0.95, 0.9), (0.12, 0.2, 0.3))]
    return [centre, *others][:count]


def planner_timing(obstacles: int, agents: int, ticks: int = 80, cvxpy_ticks: int = 0,
                   seed: int = 5, mpc_config: MpcConfig | None = None) -> dict:
    """Planner-only swap on the (6.1) plant with ``agents`` + 1 drones; times every solve."""
    cfg = mpc_config or MpcConfig()
    n = agents + 1
    tasks = swap_tasks(n, depart_s=0.0) if n > 1 else [DroneTask("cf1", (-1.5, -0.1, 1.0), (1.5, 0.1, 1.0))]
    ells = _timing_obstacles(obstacles)
    mpcs = [ObstacleMpc(cfg) for _ in range(n)]
    a, b = discretise((1.0, 1.0, 1.0), cfg.sample_time_s)
    xs = [np.concatenate([t.start, np.zeros(3)]) for t in tasks]
    us = [np.zeros(3) for _ in range(n)]
    cov, r_d = SHARED_COVARIANCE, SELF_RADIUS_M
    times, osqp_times = [], []
    cvx: list[dict] = []
    fallbacks = 0
    rng = np.random.default_rng(seed)
    for k in range(ticks):
        states = [AgentState(t.name, x[0:3], x[3:6], cov, 0.0) for t, x in zip(tasks, xs, strict=True)]
        for i, task in enumerate(tasks):
            preds = [AgentPrediction.from_state(s, cfg.sample_time_s, cfg.horizon, r_d)
                     for j, s in enumerate(states) if j != i]
            t0 = time.perf_counter()
            sol = mpcs[i].solve(xs[i], us[i], _reference(np.asarray(task.goal), cfg.horizon), ellipsoids=ells,
                                agents=preds, self_radius_m=r_d)
            times.append((time.perf_counter() - t0) * 1e3)
            osqp_times.append(sol.osqp_time_s * 1e3)
            fallbacks += int(sol.fallback)
            if i == 0 and k < cvxpy_ticks and not sol.fallback:
                cvx.append(cvxpy_compare(mpcs[i], times[-1]))
            us[i] = np.asarray(sol.command)
        for i in range(n):
            xs[i] = a @ xs[i] + b @ us[i]
            xs[i][0:3] += rng.normal(0, POSITION_NOISE_M, 3)
    t = np.asarray(times)
    out = {"obstacles": obstacles, "agents": agents, "solves": len(times),
           "p50": round(float(np.median(t)), 3), "p99": round(float(np.percentile(t, 99)), 3),
           "max": round(float(t.max()), 3), "osqp_p50": round(float(np.median(osqp_times)), 3),
           "osqp_p99": round(float(np.percentile(osqp_times, 99)), 3),
           "fallbacks": fallbacks}
    if cvx:
        out["cvxpy"] = {"ticks": len(cvx),
                        "build_solve_ms_p50": round(float(np.median([c["ms"] for c in cvx])), 3),
                        "ours_ms_p50": round(float(np.median([c["ours_ms"] for c in cvx])), 3),
                        "max_abs_diff_delta_u": float(max(c["diff"] for c in cvx)),
                        "max_rel_objective_diff": float(max(c["obj_rel"] for c in cvx)),
                        "max_abs_diff_delta_u_osqp_tight": float(max(c["diff_tight"] for c in cvx))}
    return out


def cvxpy_compare(mpc: ObstacleMpc, ours_ms: float) -> dict:
    """Build and solve the tick's last QP through CVXPY (Clarabel) as a user would write it, and
    compare its ΔU and objective with OSQP's; ``ours_ms`` is our whole tick (all passes)."""
    import cvxpy as cp

    p, a = mpc.qp_matrices()
    q, lower, upper = mpc.last_qp_vectors()
    t0 = time.perf_counter()
    z = cp.Variable(p.shape[0])
    lo = lower > -1e19
    hi = upper < 1e19
    cons = [a[lo] @ z >= lower[lo], a[hi] @ z <= upper[hi]]
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(z, cp.psd_wrap(p)) + q @ z), cons)
    prob.solve(solver=cp.CLARABEL)
    ms = (time.perf_counter() - t0) * 1e3
    z_ours = mpc.last_qp_solution()
    nu = 3 * mpc.config.control_horizon
    zc = np.asarray(z.value)

    def objective(v: np.ndarray) -> float:
        return float(0.5 * v @ p @ v + q @ v)

    # the same QP data through OSQP at a tight tolerance: shows the two problems are one and the
    # same, and that the production difference is OSQP's eps = 1e-3
    import osqp
    import scipy.sparse as sp

    tight = osqp.OSQP()
    tight.setup(sp.csc_matrix(np.triu(p)), q, sp.csc_matrix(a), lower, upper, verbose=False, eps_abs=1e-9,
                eps_rel=1e-9, max_iter=200000, polishing=False)
    z_tight = tight.solve(raise_error=False).x
    return {"ms": ms, "ours_ms": ours_ms, "diff": float(np.max(np.abs(zc[:nu] - z_ours[:nu]))),
            "obj_rel": abs(objective(zc) - objective(z_ours)) / max(1.0, abs(objective(zc))),
            "diff_tight": float(np.max(np.abs(zc[:nu] - z_tight[:nu])))}


# ----------------------------------------------------------------------------------- accuracy


def use_input_reference(pipelines, input_reference: str) -> None:
    """Give every pipeline's planner ``input_reference`` (planning/mpc/linear_mpc.py MpcConfig), its
    Λ_c kept: a fresh MPC in the pipeline's plan scheduler (groundstation/core/plan_scheduler.py),
    registered with the fleet's planner under the drone's name."""
    for p in pipelines:
        s = p.scheduler
        s.mpc_config = dataclasses.replace(s.mpc_config, input_reference=input_reference)
        s.mpc = ObstacleMpc(s.mpc_config, s.obstacle_config, tuple(s.mpc.lambda_c))
        s.planner.register(p.name, s.mpc)


def record_qps(pipelines) -> list[list]:
    """Switch on the QP log of every pipeline's planner (lockstep, planning inline): one list per
    drone, filled as they fly; give them to :func:`groundstation.planning.mpc.qp_reference.mpc_accuracy`."""
    logs = []
    for p in pipelines:
        p.scheduler.mpc.qp_log = []
        logs.append(p.scheduler.mpc.qp_log)
    return logs


def scenario_accuracy(config_path: str, duration_s: float | None = None,
                      input_reference: str | None = None) -> dict:
    """Fly a scenario file (configs/scenarios/obstacle.toml, swap4.toml) in lockstep through the full
    pipeline with the planners' QP log on; the MPC accuracy of every applied plan against Clarabel
    (planning/mpc/qp_reference.py), and the flight's outcome. ``input_reference`` overrides the
    pipeline's MPC input reference (for before/after measurements)."""
    from groundstation.config.station_config import load_config
    from groundstation.planning.mpc.qp_reference import mpc_accuracy
    from groundstation.station.lockstep_sim import LockstepSimulation

    sim = LockstepSimulation(load_config(config_path))
    if input_reference is not None:
        use_input_reference(sim.pipelines, input_reference)
    logs = record_qps(sim.pipelines)
    summary = sim.run(duration_s)
    acc = mpc_accuracy(r for log in logs for r in log)
    drones = summary["drones"]
    acc["collisions"] = summary["collisions"]
    acc["drones"] = {name: {k: d.get(k) for k in ("final_state", "rmse_m", "min_clearance_obstacle_m",
                                                  "min_clearance_drone_m", "planner_fallbacks")}
                     for name, d in drones.items()}
    return acc


# ----------------------------------------------------------------------------------- command


def timing_grid(quick: bool, have_cvxpy: bool) -> dict:
    """The solve-time grid: 0/1/4 ellipsoids × 1/4/8 agents, each cell printed as it is measured."""
    grid: dict = {}
    repeats = 1 if quick else 3
    for obs in (0, 1, 4):
        for ag in (1, 4, 8):
            ticks = 30 if quick else 80
            # the same deterministic flight timed ``repeats`` times: the machine's speed drifts by
            # tens of percent between runs, so each figure is the median over the repeats
            runs = [planner_timing(obs, ag, ticks=ticks,
                                   cvxpy_ticks=(30 if (obs, ag) == (4, 4) and have_cvxpy and k == 0 else 0))
                    for k in range(repeats)]
            r = dict(runs[0])
            for key in ("p50", "p99", "max", "osqp_p50", "osqp_p99"):
                r[key] = round(float(np.median([x[key] for x in runs])), 3)
            r["fallbacks"] = sum(x["fallbacks"] for x in runs)
            r["solves"] = sum(x["solves"] for x in runs)
            r["runs_p50"] = [x["p50"] for x in runs]
            r["runs_p99"] = [x["p99"] for x in runs]
            grid[f"{obs}_obstacles_{ag}_agents"] = r
            print(f"  {obs} obstacles, {ag} agents: p50 {r['p50']:.2f}  p99 {r['p99']:.2f}  "
                  f"max {r['max']:.2f}  "
                  f"| OSQP update+solve p50 {r['osqp_p50']:.2f} p99 {r['osqp_p99']:.2f} "
                  f"({r['solves']} solves, {r['fallbacks']} fallbacks)")
    return grid


def run_bench_mpc(json_path: str | None, quick: bool = False, rrd_path: str | None = None) -> int:
    started = time.perf_counter()
    recording = None
    if rrd_path:
        from groundstation.views.planner_view import PlannerRecording

        recording = PlannerRecording(rrd_path)
    results: dict = {"date": datetime.date.today().isoformat(), "machine": platform.processor() or
                     platform.machine(), "cores": _cores()}
    print("MPC local planner (SPEC ch. 5) — closed loop with the position SMC and the simulated drone")
    dur = 14.0 if quick else 20.0
    for key, est, lam in (("obstacle", True, 1.0), ("obstacle_without_estimation", False, 1.0),
                          ("obstacle_nominal", False, 0.5)):
        r = obstacle_scenario(estimate_lambda=est, lambda_mpc=lam, duration_s=dur, mpc_config=SCENARIO_MPC,
                              recording=recording, name=key)
        results[key] = r
        print(f"  {key:28s} reached {r['reached']!s:5s} time to goal {r['time_to_goal_s']:6.2f} s  "
              f"min clearance {r['min_clearance_m']:+.3f} m  Λ̂_c {r['lambda_c_final']}  "
              f"fallbacks {r['fallbacks']}")
    for n, key in ((4, "swap4"), (8, "swap8")):
        if quick and n == 8:
            continue
        r = swap_scenario(n, duration_s=30.0 if n == 4 else 40.0, mpc_config=SCENARIO_MPC,
                          recording=recording)
        results[key] = r
        print(f"  {key:28s} all reached {r['all_reached']!s:5s} collisions {r['collisions']} "
              f"min pair {r['min_pair_distance_m']:.3f} m (constraint {r['constraint_distance_m']:.3f} m)  "
              f"min clearance {r['min_clearance_m']:+.3f} m  time {r['time_to_goal_s']:.1f} s")
    if recording is not None:
        recording.close()
        print(f"wrote {rrd_path} (open it with: rerun {rrd_path})")
    print("Solve time per tick [ms] (planner-only swaps; wall time of ObstacleMpc.solve, Python included;"
          " median of 3 timings of the same flight)")
    have_cvxpy = _have_cvxpy()
    # one core, as the other benches: OSQP is single-threaded and a migration shows up as a tail
    with one_core():
        steal0 = cpu_steal_ticks()
        grid = timing_grid(quick, have_cvxpy)
        steal = steal_percent(steal0, cpu_steal_ticks())
    if steal is not None:
        print(f"  CPU steal time during the timing runs: {steal} % (a virtual machine's hypervisor taking "
              "the CPU; above a few % the p99 figures measure the host, not the planner)")
    key44 = grid["4_obstacles_4_agents"]
    results["solve_ms"] = {"p50": key44["p50"], "p99": key44["p99"], "targets": {"p50": 1.0, "p99": 3.0},
                           "what": "wall time of one planner tick (ObstacleMpc.solve, Python included)",
                           "osqp_p50": key44["osqp_p50"], "osqp_p99": key44["osqp_p99"],
                           "cpu_steal_percent": steal, "grid": grid}
    if "cvxpy" in key44:
        c = key44["cvxpy"]
        results["cvxpy_speedup"] = round(c["build_solve_ms_p50"] / c["ours_ms_p50"], 1)
        results["cvxpy"] = c
        print(f"  CVXPY (Clarabel) build+solve p50 {c['build_solve_ms_p50']:.2f} ms vs ours "
              f"{c['ours_ms_p50']:.2f} ms: ×{results['cvxpy_speedup']}; max |ΔU diff| "
              f"{c['max_abs_diff_delta_u']:.1e} m/s (OSQP eps 1e-3; "
              f"{c['max_abs_diff_delta_u_osqp_tight']:.1e} with OSQP at 1e-9 on the same QP), "
              f"objective rel. diff {c['max_rel_objective_diff']:.1e}")
    else:
        results["cvxpy_speedup"] = None
        print("  CVXPY not installed: pip install -e '.[bench]' for the comparison")
    results["wall_s"] = round(time.perf_counter() - started, 1)
    if json_path:
        Path(json_path).write_text(json.dumps(results, indent=2))
        print(f"wrote {json_path}")
    return 0


def cpu_steal_ticks() -> tuple[int, int] | None:
    """(steal, total) jiffies from /proc/stat, None where there is no such file. On a virtual
    machine the hypervisor's steal time lands in the tail latencies: the bench reports it."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    except OSError:
        return None
    values = [int(v) for v in fields[:8]]
    return values[7], sum(values)


def steal_percent(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    if before is None or after is None or after[1] <= before[1]:
        return None
    return round(100.0 * (after[0] - before[0]) / (after[1] - before[1]), 1)


def _have_cvxpy() -> bool:
    try:
        import cvxpy  # noqa: F401
    except ImportError:
        return False
    return True


def _cores() -> int:
    import os
    return os.cpu_count() or 1
