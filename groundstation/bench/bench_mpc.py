"""``groundstation bench mpc``: the MPC local planner (SPEC chapter 5) in closed loop and its solve time.

Closed loop. Per drone, every T_s = 0.1 s: Algorithm 3 updates Λ̂_c from the measured position
(truth + 1 mm noise, OptiTrack-like), the MPC model is re-discretised when Λ̂_c moved by > 5 %,
the drone publishes its state to the in-memory agent board and the obstacle MPC plans against the
others' stamped states. Every 10 ms the velocity command u drives a reference model
V̇_r = Λ_actual (u − V_r), Ṗ_r = V_r (the (6.1) model with Λ_actual = 0.5 I, (6.33)), whose state is
the position SMC's reference (P_d, V_d, V̇_d); the SMC's thrust vector goes through the thrust map
to RPYT setpoints for the simulated firmware (the chapter-5 path: onboard PID attitude), stepped
in lockstep with the physics. So "Λ_actual" is the closed loop that the planner sees, which is
what (6.1) models [A-36]; the SMC and the real drone dynamics sit in between.

Solve time. Planner-only swaps on the (6.1) plant (N+1 drones crossing through the centre, so that
the agents are near) with 0, 1 or 4 ellipsoids, timing every ``ObstacleMpc.solve`` call (Python
included). The CVXPY comparison builds the very QP of each tick (P, q, A, l, u taken from the
planner) as a user would write it in CVXPY and solves it with Clarabel.
"""

from __future__ import annotations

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

from groundstation.bench.bench_control import _rpyt, hover_calibrated_map
from groundstation.bench.bench_sim import one_core
from groundstation.control.math import quaternion as quat
from groundstation.control.position.command_conversion import thrust_vector_to_attitude_command
from groundstation.control.position.position_smc import PositionReference, PositionSmc, PositionSmcGains
from groundstation.control.vehicle.params import CRAZYFLIE_2_0, CRAZYFLIE_2_0_SIMULATED
from groundstation.drivers.crazyradio.sim.firmware import SimFirmwareConfig, SimulatedCrazyflie
from groundstation.drivers.crazyradio.sim.server import advance
from groundstation.drivers.crazyradio.sim.world import SimWorld, WorldConfig
from groundstation.drivers.rate_limited_log import RateLimitedLog
from groundstation.planning.mpc.linear_mpc import MpcConfig
from groundstation.planning.mpc.mpc_model import discretise
from groundstation.planning.mpc.obstacle_mpc import AgentPrediction, ObstacleMpc, ObstacleMpcConfig
from groundstation.planning.mpc.time_constant_ekf import (
    TimeConstantEkf,
    TimeConstantEkfConfig,
    lambda_changed_enough,
)
from groundstation.planning.scene.agent_board import AgentBoard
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
#: The covariance every drone shares with its state, and its own sphere r_d = l + 3σ (6.14).
SHARED_COVARIANCE = np.diag([POSITION_NOISE_M**2] * 3 + [VELOCITY_NOISE_MPS**2] * 3)
SELF_RADIUS_M = L + 3 * POSITION_NOISE_M


@dataclass(frozen=True)
class DroneTask:
    """Start on the floor below ``start`` (x, y), hold ``start`` until ``depart_s``, then the goal."""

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


def fly(tasks: Sequence[DroneTask], ellipsoids: Sequence[Ellipsoid] = (), duration_s: float = 20.0,
        estimate_lambda: bool = True, lambda_actual: float = 0.5, lambda_mpc: float = 1.0,
        seed: int = 3, mpc_config: MpcConfig | None = None,
        obstacle_config: ObstacleMpcConfig | None = None) -> list[DroneFlight]:
    """Fly ``tasks`` together in the lockstep simulator (module docstring). Returns one record per drone."""
    n = len(tasks)
    cfg = mpc_config or MpcConfig()
    ocfg = obstacle_config or ObstacleMpcConfig()
    rng = np.random.default_rng(seed)
    vehicle = CRAZYFLIE_2_0_SIMULATED
    starts = np.array([t.start for t in tasks], float)
    floor = np.column_stack([starts[:, 0:2], np.zeros(n)])
    world = SimWorld([vehicle] * n, WorldConfig(seed=seed), initial_positions=floor.tolist())
    fws = [SimulatedCrazyflie(world, i, SimFirmwareConfig(battery_compensated=True)) for i in range(n)]
    advance(world, fws, 700)                       # gyro calibration, pre-flight checks
    for fw in fws:
        fw.handle(_rpyt(0.0, 0.0, 0.0, 0))         # release the thrust lock
    tmap = hover_calibrated_map(vehicle, True, 3.8)
    smcs = [PositionSmc(CRAZYFLIE_2_0, PositionSmcGains.cascade()) for _ in range(n)]
    mpcs = [ObstacleMpc(cfg, ocfg, (lambda_mpc,) * 3) for _ in range(n)]
    ekfs = [TimeConstantEkf(floor[i], (lambda_mpc,) * 3,
                            TimeConstantEkfConfig(sample_time_s=cfg.sample_time_s, position_variance=1e-4))
            for i in range(n)]
    board = AgentBoard()
    a_r, b_r = discretise((lambda_actual,) * 3, 0.01)
    shaper = [np.concatenate([floor[i], np.zeros(3)]) for i in range(n)]
    commands = [np.zeros(3) for _ in range(n)]
    flights = [DroneFlight(t.name, np.asarray(t.goal, float), t.depart_s) for t in tasks]
    cov, r_d = SHARED_COVARIANCE, SELF_RADIUS_M
    ticks_per_mpc = round(cfg.sample_time_s / 0.01)
    # on the simulated clock, so that the log is the same on every run
    fallback_log = RateLimitedLog(_log, period_s=1.0, clock=lambda: world.time)
    for k in range(round(duration_s * 100)):
        t = k * 0.01
        states = [world.state(i) for i in range(n)]
        if k % ticks_per_mpc == 0:
            measured = []
            for i in range(n):
                p = np.asarray(states[i].position) + rng.normal(0, POSITION_NOISE_M, 3)
                v = np.asarray(states[i].velocity) + rng.normal(0, VELOCITY_NOISE_MPS, 3)
                measured.append((p, v))
                board.offer(AgentState(tasks[i].name, p, v, cov, t), t)
            for i, task in enumerate(tasks):
                p, v = measured[i]
                if estimate_lambda:
                    if k > 0:
                        ekfs[i].predict(commands[i])
                    ekfs[i].update_position(p)
                    if lambda_changed_enough(mpcs[i].lambda_c, ekfs[i].lambda_c):
                        mpcs[i].set_model(ekfs[i].lambda_c)
                target = np.asarray(task.start if t < task.depart_s else task.goal, float)
                preds = board.predictions(t, task.name, cfg.sample_time_s, cfg.horizon, r_d,
                                          ocfg.safety_factor, ocfg.cost_safety_factor,
                                          velocity_memory_s=ocfg.agent_velocity_memory_s)
                t0 = time.perf_counter()
                sol = mpcs[i].solve(np.concatenate([p, v]), commands[i], _reference(target, cfg.horizon),
                                    ellipsoids=ellipsoids, agents=preds, self_radius_m=r_d)
                flights[i].solve_ms.append((time.perf_counter() - t0) * 1e3)
                if sol.fallback:
                    fallback_log.warn(f"fallback_{task.name}", f"{task.name} at t={t:.2f} s: planner "
                                      f"brakes to hover: {sol.reason}")
                    flights[i].fallbacks += 1
                    key = sol.reason.split(" after ")[0][:80]
                    flights[i].fallback_reasons[key] = flights[i].fallback_reasons.get(key, 0) + 1
                flights[i].soft_ticks += int(sol.soft)
                commands[i] = np.asarray(sol.command, float)
        for i in range(n):
            shaper[i] = a_r @ shaper[i] + b_r @ commands[i]
            p_r, v_r = shaper[i][0:3], shaper[i][3:6]
            ref = PositionReference(tuple(p_r), tuple(v_r), tuple(lambda_actual * (commands[i] - v_r)), 0.0)
            s = states[i]
            out = smcs[i].update(t, tuple(s.position), tuple(s.velocity), ref)
            yaw = quat.to_euler_zyx(s.quaternion)[2]
            cmd = thrust_vector_to_attitude_command(out.thrust_vector_n, 0.0, yaw, tmap,
                                                    battery_voltage=fws[i].battery_voltage)
            fws[i].handle(_rpyt(cmd.roll_deg, cmd.pitch_deg, cmd.yaw_rate_dps, cmd.thrust))
        advance(world, fws, 10)
        for i in range(n):
            flights[i].times.append(t + 0.01)
            flights[i].positions.append(np.asarray(world.state(i).position, float).copy())
    for i in range(n):
        flights[i].lambda_final = tuple(float(x) for x in (ekfs[i].lambda_c if estimate_lambda
                                                           else mpcs[i].lambda_c))
    return flights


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
    depart = round(tasks[0].depart_s * 100)
    for a in range(n):
        for b in range(a + 1, n):
            d = np.linalg.norm(paths[a, depart:] - paths[b, depart:], axis=1)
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


def record_qps(pipelines) -> list[list]:
    """Switch on the QP log of every pipeline's planner (lockstep, planning inline): one list per
    drone, filled as they fly; give them to :func:`groundstation.planning.mpc.qp_reference.mpc_accuracy`."""
    logs = []
    for p in pipelines:
        p.mpc.qp_log = []
        logs.append(p.mpc.qp_log)
    return logs


def scenario_accuracy(config_path: str, duration_s: float | None = None,
                      input_reference: str | None = None) -> dict:
    """Fly a scenario file (configs/scenarios/obstacle.toml, swap4.toml) in lockstep through the full
    pipeline with the planners' QP log on; the MPC accuracy of every applied plan against Clarabel
    (planning/mpc/qp_reference.py), and the flight's outcome. ``input_reference`` overrides the
    pipeline's MPC input reference (for before/after measurements)."""
    import dataclasses

    from groundstation.config.station_config import load_config
    from groundstation.planning.mpc.qp_reference import mpc_accuracy
    from groundstation.station.lockstep_sim import LockstepSimulation

    sim = LockstepSimulation(load_config(config_path))
    if input_reference is not None:
        for p in sim.pipelines:
            p.mpc_config = dataclasses.replace(p.mpc_config, input_reference=input_reference)
            p.mpc = ObstacleMpc(p.mpc_config, p.obstacle_config, tuple(p.mpc.lambda_c))
            p.planner.register(p.name, p.mpc)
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
