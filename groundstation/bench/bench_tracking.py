"""``groundstation bench tracking``: how well the station flies what a lab flies on its first day.

Every flight goes through the full pipeline (estimator, MPC planner, position SMC, thrust map) and
the simulated firmware (its PID on the simulated plant, docs/MODEL_NOTES.md N-9), in lockstep, once
per estimator (``kf``: Algorithm 2; ``esekf``: Algorithm 1 on the IMU telemetry):

* ``helix``: the thesis's helix (SPEC §2.6: r 0.2 m, 0.2 Hz, climbing 0.1 m/s), and once in real
  time over loopback (stock cflib on UDP to the simulated firmware, NatNet datagrams);
* ``figure8``: 1.0 x 0.6 m, an 8 s period;
* ``fast_helix``: r 0.5 m at 0.4 Hz (1.26 m/s), flown if the configuration accepts it, else the
  refusal and the figure it names;
* ``headings``: a take-off, a hover and a landing from each of 12 initial yaws from −165° to 180°;
* ``yaw_step``: the reference's heading stepped by 90° in mid-hover (the yaw-rate command
  saturates); ``yaw_turn``: the same change configured (``yaw_deg``), turned by the timeline;
* ``obstacle`` and ``swap4``: the shipped scenarios (configs/scenarios/): goals reached, clearance,
  collisions, and the MPC's accuracy on their QPs against a reference solver (clarabel at 1e-10).

RMSE keeps the run summary's definition (groundstation/station/run_summary.py: the distance to the mission
reference over the mission phase), so the figures compare with the run summaries'. JSON (``--json``): the
``kf`` figures at the top level, and every estimator's under ``estimators``.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import sys
import time
from collections.abc import Callable

import numpy as np

from groundstation.bench.bench_sim import machine_description, write_bench_json
from groundstation.config.shipped_configs import SCENARIO_DIR
from groundstation.config.station_config import Config, ConfigError, load_config, parse_config
from groundstation.control.math.quaternion import yaw_of_unit
from groundstation.core.flight_state import FlightState
from groundstation.station.fleet import StepView
from groundstation.station.lockstep_sim import LockstepSimulation

ESTIMATORS = ("kf", "esekf")
HEADINGS_DEG = tuple(float(x) for x in np.linspace(-165.0, 180.0, 12))
"""12 initial yaws evenly from −165° to 180° (about 31° apart): every quadrant, both signs."""
GOAL_REACHED_M = 0.2
"""A drone's mission counts as reached when it was this close to its goal (truth) when the landing
began. The pipeline ends a mission late from a detour once its estimate is within
MISSION_ARRIVAL_M = 0.15 m of the goal, so the truth at that tick is up to a few millimetres
beyond it (swap4: 0.12-0.155 m); a mission that ran out (MISSION_OVERRUN_S) lands far off."""


def _base(drone: dict, *, duration_s: float = 45.0, mission: dict | None = None) -> dict:
    return {
        "mission": mission or {},
        "drones": [{"name": "cf1", "uri": "sim://cf1", "rigid_body": "cf1", **drone}],
        "sim": {"duration_s": duration_s, "seed": 1},
        "outputs": {"rerun": "none"},
    }


def helix_config() -> dict:
    return _base({"trajectory": {"kind": "helix", "centre": [0.0, 0.0, 1.0], "radius_m": 0.2,
                                 "frequency_hz": 0.2, "climb_mps": 0.1, "duration_s": 10.0}})


def figure8_config() -> dict:
    return _base({"trajectory": {"kind": "figure8", "centre": [0.0, 0.0, 1.0], "half_length_m": 0.5,
                                 "half_width_m": 0.3, "period_s": 8.0, "duration_s": 16.0}})


def fast_helix_config() -> dict:
    return _base({"trajectory": {"kind": "helix", "centre": [0.0, 0.0, 1.0], "radius_m": 0.5,
                                 "frequency_hz": 0.4, "climb_mps": 0.0, "duration_s": 10.0}})


def heading_config(yaw_deg: float) -> dict:
    return _base({"start_yaw_deg": yaw_deg, "trajectory": {"kind": "hover", "duration_s": 4.0}},
                 duration_s=25.0)


def yaw_turn_config() -> dict:
    """Take off at yaw 0, hover 2 s, then a hover at the same point with the heading 90°: the
    mission timeline turns the reference's heading in a minimum-jerk join (at most 45°/s)."""
    return _base({"trajectory": {"kind": "hover", "position": [0.0, 0.0, 1.0], "yaw_deg": 90.0,
                                 "duration_s": 6.0}}, duration_s=30.0, mission={"hover_before_s": 2.0})


def yaw_step_config() -> dict:
    """A hover of 8 s at yaw 0; :class:`_YawStep` steps its reference's heading by 90° mid-hover."""
    return _base({"trajectory": {"kind": "hover", "duration_s": 8.0}}, duration_s=30.0)


YAW_STEP_AFTER_S = 3.0
"""The step comes this long [s] into the mission (the hover)."""


class _YawStep:
    """Steps the hovering drone's reference heading by +90° at once, ``YAW_STEP_AFTER_S`` into the
    mission: a bench's fault injection, past the mission timeline (which would turn it smoothly),
    so that the yaw-rate command saturates (90°/s) and the KF's yaw-rotated model turns with it."""

    def __init__(self, sim: LockstepSimulation, watch: _Watch) -> None:
        self.sim, self.watch, self.mission_t0, self.done = sim, watch, None, False

    def __call__(self, view: StepView) -> None:
        self.watch(view)
        out = view.outputs[0]
        if out.state is not FlightState.MISSION or self.done:
            return
        if self.mission_t0 is None:
            self.mission_t0 = view.t
        if view.t - self.mission_t0 >= YAW_STEP_AFTER_S:
            from groundstation.planning.reference.reference_trajectories import Hover

            p = self.sim.pipelines[0]
            ref = p._reference(p._ref_time(view.t))
            p._reference = Hover(tuple(float(x) for x in ref.position), yaw_rad=ref.yaw_rad + math.pi / 2)
            p._reference_t0 = view.t
            self.done = True


def _with_estimator(cfg: Config, estimator: str) -> Config:
    drones = tuple(dataclasses.replace(d, estimator=estimator) for d in cfg.drones)
    return dataclasses.replace(cfg, drones=drones)


@dataclasses.dataclass
class _Watch:
    """Per-drone facts the summary does not keep: the truth yaw in the mission, where each drone was
    when its landing began."""

    config: Config
    mission_yaws: list[list[float]] = dataclasses.field(default_factory=list)
    landing_at: dict[int, tuple[float, float, float]] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        self.mission_yaws = [[] for _ in self.config.drones]

    def __call__(self, view: StepView) -> None:
        for i, out in enumerate(view.outputs):
            if out.state is FlightState.MISSION:
                self.mission_yaws[i].append(math.degrees(yaw_of_unit(view.quaternions[i])))
            for tr in out.transitions:
                if tr.old is FlightState.MISSION and tr.new is FlightState.LANDING:
                    self.landing_at.setdefault(i, tuple(float(x) for x in view.positions[i]))


def fly_lockstep(cfg: Config, scenario: str, *, mpc_log: bool = False) -> tuple[dict, _Watch, list]:
    """One lockstep flight: (summary, the watch, the MPC's QP records if ``mpc_log``)."""
    watch = _Watch(cfg)
    sim = LockstepSimulation(cfg, scenario, observer=watch, planner_time_limit_s=4e-3)
    records: list = []
    if mpc_log:
        for p in sim.pipelines:
            p.scheduler.mpc.qp_log = records
    summary = sim.run()
    return summary, watch, records


def _flight_figures(summary: dict) -> dict:
    d = next(iter(summary["drones"].values()))
    return {"rmse_m": d["rmse_m"], "max_error_m": d["max_error_m"], "final_state": d["final_state"],
            "failsafes": d["failsafes"]}


def _mission_goals(cfg: Config) -> list[tuple[float, float, float]]:
    from groundstation.planning.reference.mission_timeline import build_timeline

    out = []
    for d in cfg.drones:
        tl = build_timeline(d, cfg.mission)
        out.append(tuple(float(x) for x in tl(tl.end_s).position))
    return out


def _scenario_figures(cfg: Config, summary: dict, watch: _Watch) -> dict:
    goals = _mission_goals(cfg)
    reached = []
    for i, d in enumerate(cfg.drones):
        at = watch.landing_at.get(i)
        reached.append(at is not None and math.dist(at, goals[i]) < GOAL_REACHED_M
                       and summary["drones"][d.name]["final_state"] == "landed")
    clear_obst = [v["min_clearance_obstacle_m"] for v in summary["drones"].values()
                  if v["min_clearance_obstacle_m"] is not None]
    clear_drone = [v["min_clearance_drone_m"] for v in summary["drones"].values()
                   if v["min_clearance_drone_m"] is not None]
    return {"drones": len(cfg.drones), "reached": int(sum(reached)), "collisions": summary["collisions"],
            "min_clearance_obstacle_m": min(clear_obst) if clear_obst else None,
            "min_clearance_drone_m": min(clear_drone) if clear_drone else None,
            "failsafes": sorted({f for v in summary["drones"].values() for f in v["failsafes"]})}


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def run_estimator(estimator: str, say: Callable[[str], None], *, realtime: bool = True) -> dict:
    """Every lockstep flight (and the real-time helix) with ``estimator``."""
    out: dict = {}

    def parsed(data: dict, name: str) -> Config:
        return _with_estimator(parse_config(data, f"<bench tracking {name}>", name=name), estimator)

    summary, _, _ = fly_lockstep(parsed(helix_config(), "helix"), "helix")
    out["helix"] = {"lockstep": _flight_figures(summary)}
    say(f"  helix (lockstep)       RMSE {_cm(out['helix']['lockstep']['rmse_m'])}, "
        f"max {_cm(out['helix']['lockstep']['max_error_m'])}")
    if realtime:
        from groundstation.station.sim_backend import run_realtime_sim

        cfg = parsed(helix_config(), "helix-realtime")
        rt = run_realtime_sim(cfg, "bench-tracking", cfg.sim.duration_s)
        out["helix"]["realtime"] = _flight_figures(rt)
        say(f"  helix (real time)      RMSE {_cm(out['helix']['realtime']['rmse_m'])}, "
            f"max {_cm(out['helix']['realtime']['max_error_m'])}")
    summary, _, _ = fly_lockstep(parsed(figure8_config(), "figure8"), "figure8")
    out["figure8"] = {"lockstep": _flight_figures(summary)}
    say(f"  figure-eight 1.0x0.6 m RMSE {_cm(out['figure8']['lockstep']['rmse_m'])}, "
        f"max {_cm(out['figure8']['lockstep']['max_error_m'])}")
    try:
        cfg = parsed(fast_helix_config(), "fast-helix")
    except ConfigError as exc:
        out["fast_helix"] = {"refused": True, "reason": str(exc), "lockstep": {"rmse_m": None}}
        say(f"  fast helix r 0.5 m, 0.4 Hz: refused: {exc}")
    else:
        summary, _, _ = fly_lockstep(cfg, "fast-helix")
        out["fast_helix"] = {"refused": False, "lockstep": _flight_figures(summary)}
        say(f"  fast helix r 0.5 m, 0.4 Hz: RMSE {_cm(out['fast_helix']['lockstep']['rmse_m'])}")
    rows = []
    for yaw in HEADINGS_DEG:
        summary, watch, _ = fly_lockstep(parsed(heading_config(yaw), "heading"), f"heading {yaw:+.0f}")
        d = summary["drones"]["cf1"]
        yaws = watch.mission_yaws[0]
        heading_err = max((abs(_wrap_deg(y - yaw)) for y in yaws), default=None)
        took_off = d["time_in_state_s"].get("mission", 0.0) > 0.0
        rows.append({"start_yaw_deg": round(yaw, 1), "took_off": took_off,
                     "hover_rmse_m": d["rmse_m"], "final_state": d["final_state"],
                     "max_heading_error_deg": None if heading_err is None else round(heading_err, 2)})
    took = [r for r in rows if r["took_off"]]
    hover = [r["hover_rmse_m"] for r in took if r["hover_rmse_m"] is not None]
    out["headings"] = {"count": len(rows), "took_off": len(took),
                       "landed": sum(r["final_state"] == "landed" for r in rows),
                       "max_hover_rmse_m": max(hover) if hover else None, "flights": rows}
    say(f"  headings: {len(took)} of {len(rows)} took off, {out['headings']['landed']} landed, "
        f"hover RMSE at most {_cm(out['headings']['max_hover_rmse_m'])}")
    for key, data, label in (("yaw_step", yaw_step_config(), "yaw step 90° mid-hover (raw step)"),
                             ("yaw_turn", yaw_turn_config(), "yaw turn 90° configured (yaw_deg)")):
        cfg = parsed(data, key)
        watch = _Watch(cfg)
        sim = LockstepSimulation(cfg, key, planner_time_limit_s=4e-3)
        sim.observer = _YawStep(sim, watch) if key == "yaw_step" else watch
        summary = sim.run()
        d = summary["drones"]["cf1"]
        final_yaw = watch.mission_yaws[0][-1] if watch.mission_yaws[0] else None
        out[key] = {"max_position_error_m": d["max_error_m"], "rmse_m": d["rmse_m"],
                    "final_yaw_deg": None if final_yaw is None else round(final_yaw, 2),
                    "final_state": d["final_state"]}
        say(f"  {label}: position error at most {_cm(d['max_error_m'])}, heading at the end "
            f"{out[key]['final_yaw_deg']}°, {d['final_state']}")
    records: list = []
    for name in ("obstacle", "swap4"):
        cfg = _with_estimator(load_config(SCENARIO_DIR / f"{name}.toml"), estimator)
        cfg = dataclasses.replace(cfg, outputs=dataclasses.replace(cfg.outputs, rerun="none"))
        summary, watch, qps = fly_lockstep(cfg, name, mpc_log=True)
        records += qps
        out[name] = _scenario_figures(cfg, summary, watch)
        f = out[name]
        say(f"  {name}: {f['reached']} of {f['drones']} reached their goals, collisions {f['collisions']}, "
            f"clearance obstacle {_cm(f['min_clearance_obstacle_m'])}, "
            f"drones {_cm(f['min_clearance_drone_m'])}")
    out["mpc_accuracy"] = _mpc_accuracy(records)
    a = out["mpc_accuracy"]
    if "error" in a:
        say(f"  MPC accuracy: not measured: {a['error']}")
    else:
        say(f"  MPC accuracy: {a['ticks']} plans, {100 * a['first_move_within_0_02']:.1f} % of applied first "
            f"moves within 0.02 m/s of clarabel's, largest violation {a['max_violation_m'] * 1000:.2f} mm")
    return out


def _mpc_accuracy(records: list) -> dict:
    try:
        from groundstation.planning.mpc.qp_reference import mpc_accuracy
    except ImportError as exc:
        return {"error": f"no reference solver ({exc})", "ticks": len(records)}
    try:
        return mpc_accuracy(records)
    except ImportError as exc:
        return {"error": f"{exc} (pip install -e '.[bench]')", "ticks": len(records)}


def _cm(x: float | None) -> str:
    return "—" if x is None else f"{100.0 * x:.2f} cm"


def run_bench_tracking(json_path: str | None = None, estimators: tuple[str, ...] = ESTIMATORS,
                       realtime: bool = True) -> int:
    machine = machine_description()
    print(f"bench tracking: lockstep flights through the full pipeline and the simulated firmware; "
          f"{machine['cpu']}")
    started = time.monotonic()
    results = {}
    for est in estimators:
        print(f"estimator {est}:")
        sys.stdout.flush()
        results[est] = run_estimator(est, lambda line: print(line, flush=True), realtime=realtime)
    top = dict(results.get("kf") or next(iter(results.values())))
    now = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    report = {"benchmark": "tracking", "date": now,
              "machine": machine, "wall_s": round(time.monotonic() - started, 1), **top,
              "estimators": results}
    print(f"done in {report['wall_s']:.0f} s")
    if json_path and not write_bench_json(json_path, json.dumps(report, indent=2)):
        return 2
    return 0
