"""``groundstation bench soak``: several simulated drones flying a repeating mission in real time over
loopback sockets for a long time (30 minutes by default): is memory flat, do deadline misses drift,
is the flight log readable at the end?

Four drones (``--drones``) fly figure-eights round the four quadrants of the default geofence for
the whole run (the simulated batteries held at 3.9 V: a real one lasts about 7 minutes), through
the full service (stock cflib on UDP to the simulated firmwares, real NatNet
datagrams, the planner worker, the flight recorder on). A sampler thread reads, every
``SAMPLE_PERIOD_S``, the resident memory of the station's process and of its children (the
simulated back end, the planner worker) from /proc, and the loop's deadline misses. After the run
the log is read back with the non-seeking reader. JSON: ``{"minutes", "drones", "rss_mb":
{process: {"start", "end", "max"}}, "misses_per_minute", "lateness_p99_ms", "log", "drones_final",
"collisions", "failsafes"}``; ``start`` is the first sample after one minute of flight (the
interpreters' and caches' warm-up), ``end`` the last.
"""

from __future__ import annotations

import datetime
import json
import multiprocessing
import os
import tempfile
import threading
import time
from pathlib import Path

from groundstation.config.station_config import parse_config

SAMPLE_PERIOD_S = 10.0
WARM_UP_S = 60.0


def soak_config(minutes: float, drones: int = 4):
    if not 1 <= drones <= 4:
        raise ValueError(f"the soak flies 1 to 4 drones (one per quadrant), got {drones}")
    flight_s = minutes * 60.0
    corners = [(0.8, 0.8), (-0.8, 0.8), (-0.8, -0.8), (0.8, -0.8)]
    return parse_config({
        "mission": {"takeoff_height_m": 1.0, "hover_before_s": 1.0},
        "drones": [{"name": f"cf{i + 1}", "uri": f"sim://cf{i + 1}", "start": [x, y, 0.0],
                    "trajectory": {"kind": "figure8", "centre": [x, y, 1.0], "half_length_m": 0.4,
                                   "half_width_m": 0.3, "period_s": 8.0, "duration_s": flight_s}}
                   for i, (x, y) in enumerate(corners[:drones])],
        # the battery held at 3.9 V: a real Crazyflie's lasts about 7 minutes (the simulated one
        # too), a soak runs for 30
        "sim": {"duration_s": flight_s + 40.0, "seed": 5,
                "faults": [{"kind": "battery_sag", "start_s": 0.0, "value": 3.9}]},
        "outputs": {"rerun": "none"},
    }, "<bench soak>", name="bench-soak")


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


class _Sampler(threading.Thread):
    def __init__(self) -> None:
        super().__init__(daemon=True, name="soak sampler")
        self.station = None
        self.samples: list[dict] = []
        self.stop = threading.Event()

    def run(self) -> None:
        t0 = time.monotonic()
        while not self.stop.wait(SAMPLE_PERIOD_S):
            st = self.station
            if st is None:
                continue
            rss = {"station": _rss_mb(os.getpid())}
            for child in multiprocessing.active_children():
                rss[child.name] = _rss_mb(child.pid)
            self.samples.append({
                "t": round(time.monotonic() - t0, 1), "rss_mb": rss, "loop_misses": st.stats.misses,
                "deadline_misses": sum(r.deadline_misses for r in st.records),
                "ticks": st.records[0].tick_s.count if st.records else 0,
            })


def run_bench_soak(minutes: float = 30.0, drones: int = 4, json_path: str | None = None,
                   log_path: str | None = None) -> int:
    from groundstation.replay.flight_log import read_flight_log
    from groundstation.replay.recorder import record_loop
    from groundstation.station.sim_backend import run_realtime_sim

    cfg = soak_config(minutes, drones)
    sampler = _Sampler()
    holder: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(log_path) if log_path else Path(tmp) / "soak.mcap"

        def hook(station) -> None:
            holder["recorder"] = record_loop(path, cfg, "realtime", "bench-soak", station.fleet, 4e-3)
            sampler.station = station

        def progress(t: float, total: float) -> None:
            if int(t) % 60 == 0 and int(t) not in holder.setdefault("printed", set()):
                holder["printed"].add(int(t))
                last = sampler.samples[-1] if sampler.samples else {}
                rss = last.get("rss_mb", {}).get("station") or 0.0
                print(f"  {t / 60:5.1f} min: station RSS {rss:.1f} MB, deadline misses "
                      f"{last.get('deadline_misses', 0)}", flush=True)

        print(f"bench soak: {drones} drones, figure-eights for {minutes:g} min in real time over "
              "loopback ...")
        sampler.start()
        try:
            summary = run_realtime_sim(cfg, "bench-soak", cfg.sim.duration_s, station_hook=hook,
                                       progress=progress)
        finally:
            sampler.stop.set()
            if "recorder" in holder:
                holder["recorder"].close()
        rec = holder.get("recorder")
        t0 = time.perf_counter()
        log = read_flight_log(path)
        read_s = time.perf_counter() - t0
        log_facts = {"complete": log.complete, "messages": log.message_count, "bytes": path.stat().st_size,
                     "read_s": round(read_s, 1), "notes": log.notes,
                     "recorder_dropped": rec.dropped if rec else None}
    out = _report(minutes, drones, sampler.samples, summary, log_facts)
    _print(out)
    if json_path:
        Path(json_path).write_text(json.dumps(out, indent=2))
        print(f"wrote {json_path}")
    return 0


def _report(minutes: float, drones: int, samples: list[dict], summary: dict, log_facts: dict) -> dict:
    warm = [s for s in samples if s["t"] >= WARM_UP_S] or samples
    procs = sorted({p for s in samples for p in s["rss_mb"]})
    rss = {}
    for p in procs:
        vals = [s["rss_mb"].get(p) for s in warm if s["rss_mb"].get(p) is not None]
        if vals:
            rss[p] = {"start": round(vals[0], 1), "end": round(vals[-1], 1), "max": round(max(vals), 1)}
    per_minute = []
    by_minute: dict[int, dict] = {}
    for s in samples:
        by_minute[int(s["t"] // 60)] = s
    prev = 0
    for m in sorted(by_minute):
        per_minute.append(by_minute[m]["deadline_misses"] - prev)
        prev = by_minute[m]["deadline_misses"]
    d = summary["drones"]
    return {
        "date": datetime.date.today().isoformat(), "machine": f"{os.cpu_count()} cores",
        "minutes": minutes, "drones": drones, "flown_s": summary["duration_s"],
        "rss_mb": rss, "misses_per_minute": per_minute,
        "lateness_p99_ms": summary.get("loop", {}).get("lateness_p99_ms"),
        "loop_deadline_misses": summary.get("loop", {}).get("deadline_misses"),
        "tick_p99_ms": {n: v["tick_p99_ms"] for n, v in d.items()},
        "rmse_m": {n: v["rmse_m"] for n, v in d.items()},
        "drones_final": {n: v["final_state"] for n, v in d.items()},
        "failsafes": {n: v["failsafes"] for n, v in d.items()},
        "collisions": summary["collisions"],
        "backend": summary.get("backend"),
        "log": log_facts,
    }


def _print(out: dict) -> None:
    print(f"  flown {out['flown_s'] / 60:.1f} min, final states {out['drones_final']}, collisions "
          f"{out['collisions']}, failsafes {out['failsafes']}")
    for p, v in out["rss_mb"].items():
        print(f"  RSS {p}: {v['start']} MB after the warm-up, {v['end']} MB at the end (max {v['max']})")
    print(f"  deadline misses per minute: {out['misses_per_minute']}")
    print(f"  loop lateness p99 {out['lateness_p99_ms']} ms; tick p99 {out['tick_p99_ms']}")
    lg = out["log"]
    print(f"  log: {lg['messages']} messages, {lg['bytes'] / 1e6:.0f} MB, complete {lg['complete']}, read in "
          f"{lg['read_s']} s, recorder dropped {lg['recorder_dropped']}")
