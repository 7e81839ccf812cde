"""``groundstation bench sim``: real-time factor of the lockstep physics simulator.

Each fleet size flies a hover (rotor speeds from M⁻¹, (2.9b)) in the lockstep world for about
``seconds`` of wall time, pinned to one CPU core, and the real-time factor is simulated time over
wall time. Figures are printed and, with ``--json``, written as
``{"real_time_factor": {"1": x, "10": y, "50": z}, ...}``.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from groundstation.control.vehicle.mixer import allocate_rotor_speeds
from groundstation.control.vehicle.motor_model import duty_for_rotor_speed
from groundstation.control.vehicle.params import CrazyflieParams
from groundstation.drivers.crazyradio.sim.world import SimWorld, WorldConfig


def hovering_world(n: int, config: WorldConfig, params: CrazyflieParams | None = None) -> SimWorld:
    """N drones at 1 m on a 0.5 m grid, rotors spinning at the M⁻¹ hover speeds, duty to hold them."""
    p = params or CrazyflieParams()
    side = int(np.ceil(np.sqrt(n)))
    grid = np.array([[0.5 * (i % side), 0.5 * (i // side), 1.0] for i in range(n)])
    world = SimWorld([p] * n, config, initial_positions=grid)
    omega = allocate_rotor_speeds(p, p.weight, np.zeros(3))
    for i in range(n):
        world.fleet.set_state(i, position=grid[i], rotor_speed=omega)
    duty = [duty_for_rotor_speed(p, float(w)) for w in omega]
    world.set_motor_duty(np.tile(duty, (n, 1)))
    return world


@contextmanager
def one_core() -> Iterator[str]:
    """Pin this process to one CPU core while measuring (Linux); yields a description."""
    if not hasattr(os, "sched_getaffinity"):
        yield "not pinned (no sched_setaffinity on this platform)"
        return
    before = os.sched_getaffinity(0)
    core = min(before)
    os.sched_setaffinity(0, {core})
    try:
        yield f"pinned to core {core}"
    finally:
        os.sched_setaffinity(0, before)


def measure_real_time_factor(n: int, config: WorldConfig, seconds: float) -> dict[str, float]:
    """Real-time factor of ``n`` hovering drones, measured for about ``seconds`` of wall time."""
    world = hovering_world(n, config)
    world.step(20)  # warm caches and lazy set-up out of the measurement
    chunk = 10
    steps = 0
    start_sim = world.time
    t0 = time.perf_counter()
    while True:
        world.step(chunk)
        steps += chunk
        wall = time.perf_counter() - t0
        if wall >= seconds:
            break
        # Grow the chunk so the timer is read about every 50 ms.
        chunk = max(10, min(5000, int(steps / max(wall, 1e-6) * 0.05)))
    sim = world.time - start_sim
    return {"real_time_factor": sim / wall, "sim_seconds": sim, "wall_seconds": wall,
            "steps": float(steps), "us_per_step": wall / steps * 1e6,
            "backend": world.fleet.backend}  # type: ignore[dict-item]


def write_bench_json(json_path: str, text: str) -> bool:
    """Write a bench's JSON ``text`` to ``json_path`` (its folder made), printing "wrote PATH";
    False, with one error line, where it cannot be written (the bench then exits 2)."""
    path = Path(json_path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n", encoding="utf-8")
    except OSError as exc:
        print(f"groundstation: error: cannot write {json_path}: {exc.strerror}", file=sys.stderr)
        return False
    print(f"  wrote {path}")
    return True


def machine_description() -> dict[str, object]:
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "platform": platform.platform()}


def run_bench_sim(drone_counts: Sequence[int], step: float, seconds: float, integrator: str,
                  backend: str, json_path: str | None) -> int:
    config = WorldConfig(step=step, integrator=integrator, backend=backend)
    machine = machine_description()
    print(f"bench sim: lockstep physics at {1.0 / step:.0f} Hz, {integrator}, backend={backend}; "
          f"{machine['cpu']}, {machine['cores']} cores")
    results: dict[str, dict[str, float]] = {}
    with one_core() as pinning:
        print(f"  ({pinning}; about {seconds:g} s of wall time per fleet size)")
        print(f"  {'drones':>6}  {'kernel':>6}  {'real-time factor':>16}  {'µs/step':>9}")
        for n in drone_counts:
            r = measure_real_time_factor(n, config, seconds)
            results[str(n)] = r
            print(f"  {n:>6}  {r['backend']:>6}  {r['real_time_factor']:>15.1f}x  "
                  f"{r['us_per_step']:>9.1f}", flush=True)
    report = {
        "benchmark": "sim",
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "step_s": step,
        "integrator": integrator,
        "backend": backend,
        "pinning": pinning,
        "machine": machine,
        "real_time_factor": {k: round(v["real_time_factor"], 2) for k, v in results.items()},
        "details": results,
    }
    if json_path and not write_bench_json(json_path, json.dumps(report, indent=2)):
        return 2
    return 0
