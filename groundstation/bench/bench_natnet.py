"""``groundstation bench natnet``: NatNet frame decode throughput on one core."""

from __future__ import annotations

import datetime
import json
import sys

from groundstation.bench.bench_sim import machine_description, one_core, write_bench_json
from groundstation.drivers.optitrack_natnet.natnet_codec import bench_decode


def run_bench_natnet(frames: int, rigid_bodies: int, version: str, json_path: str | None) -> int:
    if not 1_000 <= frames <= 10_000_000:
        print(f"groundstation: error: --frames must be within 1000..10000000, got {frames}",
              file=sys.stderr)
        return 2
    if not 0 <= rigid_bodies <= 1000:
        print(f"groundstation: error: --rigid-bodies must be within 0..1000, got {rigid_bodies}",
              file=sys.stderr)
        return 2
    machine = machine_description()
    major, minor = (int(v) for v in version.split("."))
    with one_core() as pinning:
        result = bench_decode(frames=frames, rigid_bodies=rigid_bodies, version=(major, minor))
    print(f"bench natnet: decode of a NatNet {version} frame with {rigid_bodies} rigid bodies "
          f"({result['bytes']} bytes), {frames} frames, {pinning}; {machine['cpu']}")
    print(f"  {result['frames_per_s']:,.0f} frames/s ({result['us_per_frame']:.2f} µs per frame)")
    if json_path:
        report = {"benchmark": "natnet", "date": datetime.datetime.now(datetime.UTC).isoformat(
            timespec="seconds"), "version": version, "rigid_bodies": rigid_bodies, "frames": frames,
            "pinning": pinning, "machine": machine, **result}
        if not write_bench_json(json_path, json.dumps(report, indent=2)):
            return 2
    return 0
