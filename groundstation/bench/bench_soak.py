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
{process: {"start", "end", "max", "slope_mb_per_min"}}, "station_heap": {"pymalloc_blocks_per_min",
"malloc_mb_per_min"}, "misses_per_minute", "miss_drift",
"lateness_p99_ms", "log", "drones_final", "collisions", "failsafes", "failsafe_count", "verdict"}``;
``start`` is the first sample after one minute of flight (the interpreters' and caches' warm-up),
``end`` the last, ``slope_mb_per_min`` the least-squares slope of the samples after the warm-up
(what "memory flat" is judged on: the end minus the start is one sample's noise on a short run);
``miss_drift`` compares the deadline misses per minute of the second half of the run with the
first (``{"first_half_per_min", "second_half_per_min", "slope_per_min2"}``: a loop that slowly falls
behind shows as a positive slope). ``verdict`` says whether memory is flat (the station's slope
below :data:`FLAT_MB_PER_MIN`), misses do not drift and no drone had a failsafe.

``tracemalloc_frames`` > 0 traces the station's allocations (Python's ``tracemalloc``, that many
frames each) and reports the lines whose memory grew most between the end of the warm-up and the
end of the run (``tracemalloc_top``: file:line, KB grown, blocks): where a slope comes from. It
slows the station's Python by about a third: a diagnosis, not a benchmark.
"""

from __future__ import annotations

import datetime
import itertools
import json
import math
import multiprocessing
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

from groundstation.config.station_config import parse_config

SAMPLE_PERIOD_S = 10.0
WARM_UP_S = 60.0
FLAT_MB_PER_MIN = 0.05
"""The station's resident memory counts as flat below this slope: 1.5 MB over a 30-minute soak
(before issue 21's fix it grew 0.16 MB/min with two drones; a few minutes' RSS carries about
0.05 MB/min of allocator noise, which the heap figures, ``station_heap``, do not)."""
TRACEMALLOC_TOP = 15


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
        # the API as in a flight, on free ports: 7770/7771 may be another station's on this machine
        "api": {"command_endpoint": "tcp://127.0.0.1:*", "publish_endpoint": "tcp://127.0.0.1:*"},
    }, "<bench soak>", name="bench-soak")


def _malloc_in_use_mb() -> float | None:
    """The C heap in use [MB] (glibc ``mallinfo2``: allocated chunks and mmapped blocks); None
    where there is no glibc. Python objects live in pymalloc's arenas on top of it: the two tell a
    growing heap from a resident size that only creeps (fragmentation)."""
    global _MALLINFO
    if _MALLINFO is None:
        try:
            import ctypes

            class _MallInfo2(ctypes.Structure):
                _fields_ = [(n, ctypes.c_size_t) for n in (
                    "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
                    "fordblks", "keepcost")]

            libc = ctypes.CDLL("libc.so.6")
            libc.mallinfo2.restype = _MallInfo2
            _MALLINFO = libc.mallinfo2
        except (OSError, AttributeError):
            _MALLINFO = False
    if not _MALLINFO:
        return None
    m = _MALLINFO()
    return (m.uordblks + m.hblkhd) / 1e6


_MALLINFO = None


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


class _Sampler(threading.Thread):
    def __init__(self, tracemalloc_frames: int = 0) -> None:
        super().__init__(daemon=True, name="soak sampler")
        self.station = None
        self.samples: list[dict] = []
        self.stop = threading.Event()
        self.tracemalloc_frames = tracemalloc_frames
        self.warm_snapshot = None
        """tracemalloc's snapshot at the end of the warm-up (with ``tracemalloc_frames``)."""
        self.last_snapshot = None
        """The newest one after it (every minute of flight: the end of the run frees the links)."""

    def run(self) -> None:
        t0 = time.monotonic()
        warm_at = None
        next_snapshot = math.inf
        while not self.stop.wait(SAMPLE_PERIOD_S):
            st = self.station
            if st is None:
                continue
            if warm_at is None:
                warm_at = time.monotonic() + WARM_UP_S   # one minute after the station started
            if self.tracemalloc_frames and self.warm_snapshot is None and time.monotonic() >= warm_at:
                import tracemalloc

                self.warm_snapshot = _snapshot()
                next_snapshot = time.monotonic() + 60.0
                traced_mb = tracemalloc.get_traced_memory()[0] / 1e6
                print(f"  tracemalloc: warm-up snapshot taken ({traced_mb:.1f} MB traced)", flush=True)
            elif self.warm_snapshot is not None and time.monotonic() >= next_snapshot:
                self.last_snapshot = _snapshot()
                next_snapshot = time.monotonic() + 60.0
            rss = {"station": _rss_mb(os.getpid())}
            heap = {"pymalloc_blocks": sys.getallocatedblocks(), "malloc_mb": _malloc_in_use_mb()}
            for child in multiprocessing.active_children():
                rss[child.name] = _rss_mb(child.pid)
            self.samples.append({
                "t": round(time.monotonic() - t0, 1), "rss_mb": rss, "heap": heap,
                "loop_misses": st.stats.misses,
                "deadline_misses": sum(r.deadline_misses for r in st.records),
                "ticks": st.records[0].tick_s.count if st.records else 0,
            })


def _snapshot():
    import tracemalloc

    return tracemalloc.take_snapshot().filter_traces((
        tracemalloc.Filter(False, tracemalloc.__file__),
        tracemalloc.Filter(False, "<frozen importlib._bootstrap>"), tracemalloc.Filter(False, "<unknown>")))


def tracemalloc_growth(before, after, top: int = TRACEMALLOC_TOP) -> list[dict]:
    """The ``top`` source lines whose traced memory grew most from snapshot ``before`` to ``after``."""
    out = []
    for stat in after.compare_to(before, "lineno")[: 4 * top]:
        if stat.size_diff <= 0:
            continue
        frame = stat.traceback[0]
        out.append({"where": f"{frame.filename}:{frame.lineno}", "grew_kb": round(stat.size_diff / 1024, 1),
                    "blocks_grew": stat.count_diff, "now_kb": round(stat.size / 1024, 1)})
        if len(out) == top:
            break
    return out


def run_bench_soak(minutes: float = 30.0, drones: int = 4, json_path: str | None = None,
                   log_path: str | None = None, tracemalloc_frames: int = 0) -> int:
    from groundstation.replay.flight_log import read_flight_log
    from groundstation.replay.recorder import record_loop
    from groundstation.station.sim_backend import run_realtime_sim

    cfg = soak_config(minutes, drones)
    if tracemalloc_frames:
        import tracemalloc

        tracemalloc.start(tracemalloc_frames)
    sampler = _Sampler(tracemalloc_frames)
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
            end_snapshot = sampler.last_snapshot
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
    if end_snapshot is not None:
        out["tracemalloc_top"] = tracemalloc_growth(sampler.warm_snapshot, end_snapshot)
    _print(out)
    if json_path:
        Path(json_path).write_text(json.dumps(out, indent=2))
        print(f"wrote {json_path}")
    return 0


def slope_per_min(points: list[tuple[float, float]]) -> float | None:
    """Least-squares slope of ``(t [s], value)`` points, per minute; None for fewer than 2 times."""
    if len(points) < 2:
        return None
    n = len(points)
    mt = sum(t for t, _ in points) / n
    mv = sum(v for _, v in points) / n
    var = sum((t - mt) ** 2 for t, _ in points)
    if var <= 0:
        return None
    return 60.0 * sum((t - mt) * (v - mv) for t, v in points) / var


def miss_drift(samples: list[dict]) -> dict:
    """Deadline misses per minute in the first and second halves of the samples after the warm-up,
    and the slope of the per-sample miss rate [misses/min per min]."""
    warm = [s for s in samples if s["t"] >= WARM_UP_S]
    if len(warm) < 3:      # a flight shorter than the warm-up and two samples: nothing to judge
        return {"first_half_per_min": None, "second_half_per_min": None, "slope_per_min2": None}
    rates = []
    for a, b in itertools.pairwise(warm):
        dt = b["t"] - a["t"]
        if dt > 0:
            rates.append((b["t"], 60.0 * (b["deadline_misses"] - a["deadline_misses"]) / dt))
    mid = len(warm) // 2

    def per_min(a: dict, b: dict) -> float | None:
        dt = b["t"] - a["t"]
        return None if dt <= 0 else round(60.0 * (b["deadline_misses"] - a["deadline_misses"]) / dt, 2)

    slope = slope_per_min(rates)
    return {"first_half_per_min": per_min(warm[0], warm[mid]),
            "second_half_per_min": per_min(warm[mid], warm[-1]),
            "slope_per_min2": None if slope is None else round(slope, 3)}


def _steady_slope(points: list[tuple[float, float]]) -> float | None:
    """The slope of the points after the warm-up [1/min]; None with fewer than three of them (a
    flight that ended within its warm-up: its slope would be the warm-up's)."""
    steady = [(t, v) for t, v in points if t >= WARM_UP_S]
    return slope_per_min(steady) if len(steady) >= 3 else None


def _report(minutes: float, drones: int, samples: list[dict], summary: dict, log_facts: dict) -> dict:
    warm = [s for s in samples if s["t"] >= WARM_UP_S] or samples
    procs = sorted({p for s in samples for p in s["rss_mb"]})
    rss = {}
    for p in procs:
        points = [(s["t"], s["rss_mb"][p]) for s in warm if s["rss_mb"].get(p) is not None]
        vals = [v for _, v in points]
        if vals:
            slope = _steady_slope(points)
            rss[p] = {"start": round(vals[0], 1), "end": round(vals[-1], 1), "max": round(max(vals), 1),
                      "slope_mb_per_min": None if slope is None else round(slope, 4)}
    heap = {}
    for key, unit in (("pymalloc_blocks", "pymalloc_blocks_per_min"), ("malloc_mb", "malloc_mb_per_min")):
        points = [(s["t"], s["heap"][key]) for s in warm if s.get("heap", {}).get(key) is not None]
        slope = _steady_slope(points)
        heap[unit] = None if slope is None else round(slope, 4)
    per_minute = []
    by_minute: dict[int, dict] = {}
    for s in samples:
        by_minute[int(s["t"] // 60)] = s
    prev = 0
    for m in sorted(by_minute):
        per_minute.append(by_minute[m]["deadline_misses"] - prev)
        prev = by_minute[m]["deadline_misses"]
    d = summary["drones"]
    drift = miss_drift(samples)
    failsafes = {n: v["failsafes"] for n, v in d.items()}
    station_slope = rss.get("station", {}).get("slope_mb_per_min")
    first, second = drift["first_half_per_min"], drift["second_half_per_min"]
    verdict = {
        "memory_flat": None if station_slope is None else station_slope < FLAT_MB_PER_MIN,
        # drifting: the second half misses more than the first by more than one a minute and half again
        "misses_drift": None if first is None or second is None else second > 1.5 * first + 1.0,
        "failsafes": sum(len(f) for f in failsafes.values()),
    }
    return {
        "date": datetime.date.today().isoformat(), "machine": f"{os.cpu_count()} cores",
        "minutes": minutes, "drones": drones, "flown_s": summary["duration_s"],
        "rss_mb": rss, "station_heap": heap, "misses_per_minute": per_minute,
        "lateness_p99_ms": summary.get("loop", {}).get("lateness_p99_ms"),
        "loop_deadline_misses": summary.get("loop", {}).get("deadline_misses"),
        "tick_p99_ms": {n: v["tick_p99_ms"] for n, v in d.items()},
        "rmse_m": {n: v["rmse_m"] for n, v in d.items()},
        "drones_final": {n: v["final_state"] for n, v in d.items()},
        "failsafes": failsafes,
        "failsafe_count": verdict["failsafes"],
        "miss_drift": drift,
        "verdict": verdict,
        "collisions": summary["collisions"],
        "backend": summary.get("backend"),
        "log": log_facts,
    }


def _print(out: dict) -> None:
    print(f"  flown {out['flown_s'] / 60:.1f} min, final states {out['drones_final']}, collisions "
          f"{out['collisions']}, failsafes {out['failsafes']}")
    for p, v in out["rss_mb"].items():
        print(f"  RSS {p}: {v['start']} MB after the warm-up, {v['end']} MB at the end (max {v['max']}), "
              f"slope {v['slope_mb_per_min']} MB/min")
    h = out["station_heap"]
    print(f"  station heap: {h['pymalloc_blocks_per_min']} pymalloc blocks/min, "
          f"C heap {h['malloc_mb_per_min']} MB/min")
    drift = out["miss_drift"]
    print(f"  deadline misses per minute: {out['misses_per_minute']}; first half "
          f"{drift['first_half_per_min']}/min, second half {drift['second_half_per_min']}/min")
    v = out["verdict"]
    print(f"  verdict: memory flat {v['memory_flat']} (< {FLAT_MB_PER_MIN} MB/min), misses drift "
          f"{v['misses_drift']}, failsafes {v['failsafes']}")
    for row in out.get("tracemalloc_top", []):
        print(f"  grew {row['grew_kb']:8.1f} KB ({row['blocks_grew']:+d} blocks) at {row['where']}")
    print(f"  loop lateness p99 {out['lateness_p99_ms']} ms; tick p99 {out['tick_p99_ms']}")
    lg = out["log"]
    print(f"  log: {lg['messages']} messages, {lg['bytes'] / 1e6:.0f} MB, complete {lg['complete']}, read in "
          f"{lg['read_s']} s, recorder dropped {lg['recorder_dropped']}")
