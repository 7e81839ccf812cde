"""``groundstation bench replay``: how fast a flight log replays through the pipeline.

Records a one-drone lockstep flight of ``--seconds`` (take-off, a helix, landing; 60 s by
default) to MCAP, then times reading the log and replaying it (the same pipeline, planners
inline) and checks that the replay is bit-identical. Writes JSON with ``{"flight_s", "messages",
"read_s", "replay_s", "speed_x", "max_command_diff"}``.
"""

from __future__ import annotations

import datetime
import json
import tempfile
import time
from pathlib import Path

from groundstation.config.station_config import parse_config


def run_bench_replay(seconds: float = 60.0, json_path: str | None = None) -> int:
    from groundstation.replay.flight_log import read_flight_log
    from groundstation.replay.recorder import record_loop
    from groundstation.replay.replayer import replay
    from groundstation.station.lockstep_sim import LockstepSimulation

    helix_s = max(seconds - 12.0, 1.0)
    cfg = parse_config({
        "drones": [{"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0],
                    "trajectory": {"kind": "helix", "centre": [0.0, 0.0, 0.8], "radius_m": 0.3,
                                   "frequency_hz": 0.2, "duration_s": helix_s}}],
        "mission": {"takeoff_height_m": 0.8, "hover_before_s": 0.5},
        "sim": {"duration_s": seconds, "seed": 2},
    }, "<bench replay>", name="bench-replay")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "flight.mcap"
        print(f"bench replay: recording a {seconds:.0f} s one-drone lockstep flight ...")
        sim = LockstepSimulation(cfg, "bench-replay")
        recorder = record_loop(path, cfg, "lockstep", "bench-replay", sim.fleet, 1.0)
        summary = sim.run(seconds)
        recorder.close()
        size = path.stat().st_size
        t0 = time.perf_counter()
        log = read_flight_log(path)
        read_s = time.perf_counter() - t0
        result = replay(log)
        total = read_s + result.wall_s
    flight = summary["duration_s"]
    out = {
        "date": datetime.date.today().isoformat(),
        "flight_s": round(flight, 2),
        "final_state": summary["drones"]["cf1"]["final_state"],
        "log_bytes": size,
        "messages": log.message_count,
        "read_s": round(read_s, 3),
        "replay_s": round(result.wall_s, 3),
        "speed_x": round(flight / total, 1),
        "max_command_diff": result.summary()["max_command_diff"],
    }
    print(f"  {flight:.1f} s flight, {out['messages']} messages, {size / 1e6:.2f} MB: read {read_s:.2f} s, "
          f"replay {result.wall_s:.2f} s: {out['speed_x']}x real time; max command difference "
          f"{out['max_command_diff']}")
    if json_path:
        Path(json_path).write_text(json.dumps(out, indent=2))
        print(f"wrote {json_path}")
    return 0
