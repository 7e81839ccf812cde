"""``groundstation bench loop``: the service loop's cost and latency.

* **Per-tick compute per drone** for 1, 4 and 10 drones, in lockstep: the wall time of one
  ``DronePipeline.tick`` (estimator, state machine, the planner on its tick, SMC, conversion), over a
  take-off, hover and landing of every drone on a grid; p50/p99 include the ticks that run the MPC
  (one in ten per drone). The planners run in their worker process as in the real-time service
  (groundstation/station/planner_worker.py): a tick submits a plan or applies the one it submitted on the
  previous tick, waiting for it if it is not there yet. The lockstep physics and firmware are not
  counted. Ten drones fly a full minute (the deadline-miss target is stated over 60 s).
* **Real time over loopback sockets** (the simulated back end in its own process, cflib and
  NatNet as in the lab) for 1 drone: loop lateness, deadline misses, and the age of the newest
  mocap pose when its setpoint leaves (arrival of the NatNet datagram to the setpoint handed to
  cflib; the loop is clock-driven at 100 Hz, so with Motive at 120 Hz the pose waits up to a period).

Writes JSON with ``{"tick_ms": {"1": {"p50", "p99"}, "4": .., "10": ..}, "deadline_misses": {..},
"latency_ms": {"p50", "p99"}, "realtime": {...}}``.
"""

from __future__ import annotations

import datetime
import json
import platform
import time
from pathlib import Path

import numpy as np

from groundstation.config.shipped_configs import with_drone_count
from groundstation.config.station_config import parse_config


def _base_config(duration_s: float, tick_on_mocap: bool = False):
    return parse_config(
        {
            "station": {"tick_on_mocap": tick_on_mocap},
            "mocap": {"expected_rate_hz": 100.0 if tick_on_mocap else 120.0},
            "mission": {"takeoff_height_m": 0.8, "hover_before_s": 0.5},
            "drones": [
                {
                    "name": "cf1",
                    "uri": "udp://127.0.0.1:19850",
                    "start": [0.0, 0.0, 0.0],
                    "trajectory": {"kind": "hover", "duration_s": duration_s},
                }
            ],
            "safety": {"geofence_lower": [-2.5, -2.5, 0.0], "geofence_upper": [2.5, 2.5, 2.5]},
            "sim": {"duration_s": max(60.0, duration_s + 20.0)},
            "api": {"command_endpoint": "tcp://127.0.0.1:*", "publish_endpoint": "tcp://127.0.0.1:*"},
        },
        "<bench loop>",
        name="bench-loop",
    )


def lockstep_tick_times(n: int, hover_s: float) -> dict:
    from groundstation.station.lockstep_sim import LockstepSimulation

    cfg = with_drone_count(_base_config(hover_s), n)
    # the real-time service's OSQP limit (4 ms), not the lockstep default (1 s, for reproducible
    # scenario results): the loop's worst case is what the service would see
    # and the planners in their worker process, as in the real-time service
    sim = LockstepSimulation(cfg, f"bench{n}", planner_time_limit_s=4e-3, planner_process=True)
    summary = sim.run()
    ticks = np.concatenate([r.tick_s.values() for r in sim.records]) * 1e3
    period_ms = 1e3 / cfg.station.control_rate_hz
    # one loop tick runs every drone's pipeline: that sum is what must fit in the period
    per_tick = np.sum(np.stack([r.tick_s.values() for r in sim.records]), axis=0) * 1e3
    return {
        "drones": n,
        "ticks": int(ticks.size),
        "p50": round(float(np.median(ticks)), 3),
        "p99": round(float(np.percentile(ticks, 99)), 3),
        "max": round(float(ticks.max()), 3),
        "loop_tick_p50_ms": round(float(np.median(per_tick)), 3),
        "loop_tick_p99_ms": round(float(np.percentile(per_tick, 99)), 3),
        "loop_ticks_over_period": int(np.count_nonzero(per_tick > period_ms)),
        "flight_s": round(per_tick.size * period_ms / 1e3, 1),
        "final_states": sorted({d["final_state"] for d in summary["drones"].values()}),
        "collisions": summary["collisions"],
    }


def realtime_loop(hover_s: float, tick_on_mocap: bool = False) -> dict:
    from groundstation.station.sim_backend import run_realtime_sim

    cfg = _base_config(hover_s, tick_on_mocap)
    summary = run_realtime_sim(cfg, "bench-loop", 60.0)
    d = summary["drones"]["cf1"]
    return {
        "duration_s": summary["duration_s"],
        "final_state": d["final_state"],
        **summary["loop"],
        "latency_ms": summary.get("mocap_to_setpoint_ms"),
        "tick_p50_ms": d["tick_p50_ms"],
        "tick_p99_ms": d["tick_p99_ms"],
        "mocap_rate_hz": d["mocap_rate_hz"],
        "radio_loss": d["radio_loss"],
    }


def _print_realtime(rt: dict) -> None:
    lat = rt["latency_ms"] or {"p50": float("nan"), "p99": float("nan")}
    print(
        f"    lateness p50 {rt['lateness_p50_ms']:.3f} ms p99 {rt['lateness_p99_ms']:.3f} ms, "
        "deadline misses "
        f"{rt['deadline_misses']} in {rt['duration_s']:.0f} s; mocap datagram to setpoint p50 "
        f"{lat['p50']:.2f} ms p99 {lat['p99']:.2f} ms; mocap {rt['mocap_rate_hz']} Hz, {rt['final_state']}"
    )


def run_bench_loop(json_path: str | None, quick: bool = False) -> int:
    started = time.perf_counter()
    hover = 4.0 if quick else 10.0
    out: dict = {
        "date": datetime.date.today().isoformat(),
        "machine": platform.processor() or platform.machine(),
        "tick_ms": {},
        "deadline_misses": {},
    }
    print("bench loop: per-drone pipeline tick in lockstep (take-off, hover, landing of every drone)")
    for n in (1, 4) if quick else (1, 4, 10):
        # ten drones over a full minute: the deadline-miss target is stated over 60 s
        r = lockstep_tick_times(n, 55.0 if n == 10 and not quick else hover)
        out["tick_ms"][str(n)] = r
        out["deadline_misses"][str(n)] = r["loop_ticks_over_period"]
        print(
            f"  {n:2d} drones: per drone p50 {r['p50']:.3f} ms  p99 {r['p99']:.3f} ms  "
            f"max {r['max']:.2f} ms | "
            f"all drones per tick p50 {r['loop_tick_p50_ms']:.2f} ms p99 {r['loop_tick_p99_ms']:.2f} ms, "
            f"{r['loop_ticks_over_period']} of {r['ticks'] // n} ticks over 10 ms in {r['flight_s']:.0f} s; "
            f"{r['final_states']}"
        )
    print("bench loop: real time over loopback sockets, 1 drone (back end in its own process)")
    print("  clock-driven 100 Hz loop, Motive at 120 Hz:")
    rt = realtime_loop(hover)
    out["realtime"] = rt
    _print_realtime(rt)
    print("  ticks on Motive's frames (station.tick_on_mocap), Motive at 100 Hz:")
    sync = realtime_loop(hover, tick_on_mocap=True)
    out["realtime_frame_synchronous"] = sync
    _print_realtime(sync)
    out["latency_ms"] = sync["latency_ms"]
    out["wall_s"] = round(time.perf_counter() - started, 1)
    if json_path:
        Path(json_path).write_text(json.dumps(out, indent=2))
        print(f"wrote {json_path}")
    return 0
