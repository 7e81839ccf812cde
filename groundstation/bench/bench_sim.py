"""``groundstation bench sim``: real-time factor of the lockstep simulator, one CPU core.

Without ``--full``: **firmware + physics**. Each fleet size boots its simulated Crazyflies
(drivers/crazyradio/sim/firmware.py: gyro calibration, pre-flight checks), then hovers at 1 m
under a small outer loop that streams legacy RPYT setpoints at 100 Hz from the true state (the
outer loop is outside the measurement), and the simulated firmware of every drone and the physics
advance together in 1 ms steps (``drivers/crazyradio/sim/server.py`` ``advance``) for about
``seconds`` of wall time. The physics alone (motor duties held at the hover) is measured too.

With ``--full``: **the whole lockstep stack**: firmware + physics + the station's pipelines + the
planner (groundstation/station/lockstep_sim.py, as ``sim --fast`` runs it) flying the shipped
helix scenario with 1, 4 and 10 copies of its drone (``--drones N`` of ``sim``) for
:data:`FULL_SIM_S` of simulated time (boot, take-off, most of the helix).

The ``firmware`` column says which loop ran the firmwares: each drone's own tick (``scalar``) or the
fleet's array state (``vector``, drivers/crazyradio/sim/fleet_firmware.py), chosen by the fleet's size
as ``server.advance`` chooses it. The real-time factor is simulated time over wall time
(``cpu_real_time_factor``: over the process's CPU time, less sensitive to other load on the machine).
Figures are printed and, with ``--json``, written as ``{"real_time_factor": {"1": x, "10": y, ...}, ...}``,
the same figures also under ``firmware_physics`` (the firmware with the physics) or ``full`` (``--full``).
"""

from __future__ import annotations

import datetime
import json
import math
import os
import platform
import struct
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from groundstation.control.vehicle.mixer import allocate_rotor_speeds
from groundstation.control.vehicle.motor_model import duty_for_rotor_speed
from groundstation.control.vehicle.params import CRAZYFLIE_2_0_SIMULATED, GRAVITY, CrazyflieParams
from groundstation.drivers.crazyradio.crtp import Port, encode
from groundstation.drivers.crazyradio.sim.firmware import SimulatedCrazyflie
from groundstation.drivers.crazyradio.sim.world import SimWorld, WorldConfig

FIRMWARE_STEP_S = 1e-3
"""The simulated firmware runs on a 1 ms physics step; at another ``--step`` only the physics is
measured."""
BOOT_STEPS = 700
"""Firmware milliseconds before the first setpoint: gyro calibration and the pre-flight checks."""
FULL_SCENARIO = "helix"
FULL_DRONE_COUNTS = (1, 4, 10)
FULL_SIM_S = 12.0
"""Simulated seconds of the flight ``--full`` measures (after the 0.7 s boot)."""


def hovering_world(n: int, config: WorldConfig, params: CrazyflieParams | None = None) -> SimWorld:
    """N drones at 1 m on a 0.5 m grid, rotors spinning at the M⁻¹ hover speeds, duty to hold them."""
    p = params or CrazyflieParams()
    world = SimWorld([p] * n, config, initial_positions=_grid(n, 1.0))
    omega = allocate_rotor_speeds(p, p.weight, np.zeros(3))
    for i in range(n):
        world.fleet.set_state(i, position=_grid(n, 1.0)[i], rotor_speed=omega)
    duty = [duty_for_rotor_speed(p, float(w)) for w in omega]
    world.set_motor_duty(np.tile(duty, (n, 1)))
    return world


def _grid(n: int, z: float) -> np.ndarray:
    side = int(np.ceil(np.sqrt(n)))
    return np.array([[0.5 * (i % side), 0.5 * (i // side), z] for i in range(n)])


@contextmanager
def one_core() -> Iterator[str]:
    """Pin this process to one CPU core while measuring (Linux); yields a description."""
    if not hasattr(os, "sched_getaffinity"):
        yield "not pinned (no sched_setaffinity on this platform)"
        return
    before = os.sched_getaffinity(0)
    core = _idlest_core(before)
    os.sched_setaffinity(0, {core})
    try:
        yield f"pinned to core {core}"
    finally:
        os.sched_setaffinity(0, before)


def _cpu_idle_ticks() -> dict[int, int]:
    """Idle + iowait ticks of each CPU since boot (Linux /proc/stat); empty where unreadable."""
    out: dict[int, int] = {}
    try:
        with open("/proc/stat", encoding="ascii") as f:
            for line in f:
                name, *fields = line.split()
                if name.startswith("cpu") and name[3:].isdigit() and len(fields) >= 5:
                    out[int(name[3:])] = int(fields[3]) + int(fields[4])
    except (OSError, ValueError):
        return {}
    return out


def _idlest_core(allowed: set[int], sample_s: float = 0.2) -> int:
    """The allowed core that was idle the most over ``sample_s``: several benches (and other work)
    pinning themselves to the lowest-numbered core would otherwise share it while another is idle.
    The lowest-numbered allowed core where /proc/stat is not available."""
    first = _cpu_idle_ticks()
    if not first:
        return min(allowed)
    time.sleep(sample_s)
    second = _cpu_idle_ticks()
    idle = {c: second.get(c, 0) - first.get(c, 0) for c in allowed if c in first}
    return max(sorted(idle), key=lambda c: idle[c]) if idle else min(allowed)


def _load_average() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "unknown"


def measure_real_time_factor(n: int, config: WorldConfig, seconds: float) -> dict[str, float]:
    """Real-time factor of the physics alone: ``n`` hovering drones (duties held), for about
    ``seconds`` of wall time."""
    world = hovering_world(n, config)
    world.step(20)  # warm caches and lazy set-up out of the measurement
    chunk = 10
    steps = 0
    start_sim = world.time
    c0 = time.process_time()
    t0 = time.perf_counter()
    while True:
        world.step(chunk)
        steps += chunk
        wall = time.perf_counter() - t0
        if wall >= seconds:
            break
        # Grow the chunk so the timer is read about every 50 ms.
        chunk = max(10, min(5000, int(steps / max(wall, 1e-6) * 0.05)))
    cpu = time.process_time() - c0
    sim = world.time - start_sim
    return {"real_time_factor": sim / wall, "cpu_real_time_factor": sim / max(cpu, 1e-9),
            "sim_seconds": sim, "wall_seconds": wall, "steps": float(steps),
            "us_per_step": wall / steps * 1e6, "cpu_us_per_step": cpu / steps * 1e6,
            "backend": world.fleet.backend}  # type: ignore[dict-item]


class _HoverOuterLoop:
    """The bench's stand-in for the station: a PD loop on the true position of each drone that
    sends a legacy RPYT setpoint every 10 ms (hover at 1 m over its start). Cheap, and outside the
    measured time."""

    HOVER_COMMAND = 29500.0
    """About the simulated vehicle's hover command on a full battery (a PD term does the rest)."""

    def __init__(self, world: SimWorld, firmwares: Sequence[SimulatedCrazyflie]) -> None:
        self.world = world
        self.firmwares = firmwares
        self.home = world.fleet.positions[:, :2].copy()

    @staticmethod
    def packet(roll: float, pitch: float, yaw_rate: float, thrust: float) -> bytes:
        return encode(Port.SETPOINT_RPYT, 0, struct.pack("<fffH", roll, pitch, yaw_rate, int(thrust)))

    def send(self) -> None:
        fleet = self.world.fleet
        positions, velocities = fleet.positions, fleet.velocities
        for i, fw in enumerate(self.firmwares):
            (x, y, z), (vx, vy, vz) = positions[i], velocities[i]
            # horizontal: a small tilt towards home (legacy pitch: nose up positive -> -x; roll: right
            # side down -> -y); vertical: thrust around the hover command
            ax = -1.0 * (x - self.home[i, 0]) - 1.2 * vx
            ay = -1.0 * (y - self.home[i, 1]) - 1.2 * vy
            pitch = max(-8.0, min(8.0, -math.degrees(ax / GRAVITY)))
            roll = max(-8.0, min(8.0, -math.degrees(ay / GRAVITY)))
            thrust = min(60000.0, max(0.0, self.HOVER_COMMAND + 20000.0 * (1.0 - z) - 8000.0 * vz))
            fw.handle(self.packet(roll, pitch, 0.0, thrust))


def firmware_fleet(n: int, config: WorldConfig | None = None) -> tuple[SimWorld, list[SimulatedCrazyflie]]:
    """``n`` simulated Crazyflies (the simulated vehicle) on the floor on a 0.5 m grid, booted
    (gyro calibrated, pre-flight checks passed) and their thrust unlocked."""
    from groundstation.drivers.crazyradio.sim.server import advance

    world = SimWorld([CRAZYFLIE_2_0_SIMULATED] * n, config or WorldConfig(), initial_positions=_grid(n, 0.0))
    firmwares = [SimulatedCrazyflie(world, i) for i in range(n)]
    advance(world, firmwares, BOOT_STEPS)
    for fw in firmwares:
        fw.handle(_HoverOuterLoop.packet(0.0, 0.0, 0.0, 0.0))  # unlock the thrust
    return world, firmwares


def measure_firmware_physics(n: int, seconds: float, config: WorldConfig | None = None) -> dict[str, float]:
    """Real-time factor of ``n`` simulated firmwares and the physics, hovering (module docstring),
    measured over about ``seconds`` of wall time after a 2 s take-off (not measured)."""
    from groundstation.drivers.crazyradio.sim.server import advance

    world, firmwares = firmware_fleet(n, config)
    outer = _HoverOuterLoop(world, firmwares)
    for _ in range(200):  # take off to the hover, unmeasured
        outer.send()
        advance(world, firmwares, 10)
    wall = cpu = 0.0
    steps = 0
    while wall < seconds:
        outer.send()
        c0 = time.process_time()
        t0 = time.perf_counter()
        advance(world, firmwares, 10)
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
        steps += 10
    heights = world.fleet.positions[:, 2]
    sim = steps * FIRMWARE_STEP_S
    from groundstation.drivers.crazyradio.sim.fleet_firmware import firmware_backend
    return {"real_time_factor": sim / wall, "cpu_real_time_factor": sim / max(cpu, 1e-9),
            "sim_seconds": sim, "wall_seconds": wall, "steps": float(steps),
            "us_per_step": wall / steps * 1e6, "cpu_us_per_step": cpu / steps * 1e6,
            "us_per_drone_step": wall / steps / n * 1e6,
            "min_height_m": round(float(heights.min()), 3),
            "backend": world.fleet.backend,  # type: ignore[dict-item]
            "firmware": firmware_backend(n)}  # type: ignore[dict-item]


def measure_full_stack(n: int, sim_s: float = FULL_SIM_S, scenario: str = FULL_SCENARIO) -> dict:
    """Real-time factor of the whole lockstep stack (module docstring) for ``n`` drones."""
    from groundstation.config.shipped_configs import SCENARIO_DIR, with_drone_count
    from groundstation.config.station_config import load_config
    from groundstation.station.lockstep_sim import LockstepSimulation

    cfg = with_drone_count(load_config(SCENARIO_DIR / f"{scenario}.toml"), n)
    sim = LockstepSimulation(cfg, scenario)  # set-up (thrust maps, planner) is not measured
    c0 = time.process_time()
    t0 = time.perf_counter()
    from groundstation.views.progress_line import ProgressLine

    line = ProgressLine(f"  {n} drone(s)", sim_s)       # a terminal only, after 2 s; nothing in a pipe
    try:
        summary = sim.run(duration_s=sim_s, progress=lambda t, total: line.update(t))
    finally:
        line.close()
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    simulated = sim.world.time
    drones = summary["drones"].values()
    return {"real_time_factor": simulated / wall, "cpu_real_time_factor": simulated / max(cpu, 1e-9),
            "sim_seconds": simulated, "wall_seconds": wall, "cpu_seconds": cpu,
            "ms_per_control_tick": wall / max(1, round(sim_s / 0.01)) * 1e3,
            "failsafes": sum(len(d["failsafes"]) for d in drones),
            "collisions": summary["collisions"],
            "max_rmse_m": max((d["rmse_m"] for d in drones if d["rmse_m"] is not None), default=None),
            "final_states": sorted({d["final_state"] for d in drones})}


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
                  backend: str, json_path: str | None, full: bool = False) -> int:
    machine = machine_description()
    if full:
        return _run_full(machine, json_path)
    config = WorldConfig(step=step, integrator=integrator, backend=backend)
    with_firmware = abs(step - FIRMWARE_STEP_S) < 1e-12
    what = ("simulated firmware + physics" if with_firmware
            else "physics only (the firmware needs a 1 ms step)")
    print(f"bench sim: lockstep {what} at {1.0 / step:.0f} Hz, {integrator}, backend={backend}; "
          f"{machine['cpu']}, {machine['cores']} cores; load average {_load_average()}")
    results: dict[str, dict[str, float]] = {}
    physics: dict[str, dict[str, float]] = {}
    with one_core() as pinning:
        print(f"  ({pinning}; about {seconds:g} s of wall time per fleet size and measurement)")
        print(f"  {'drones':>6}  {'kernel':>6}  {'firmware':>8}  {'real-time factor':>16}  {'µs/step':>9}  "
              f"{'µs/drone-step':>13}  {'physics alone':>13}  {'µs/step':>9}")
        for n in drone_counts:
            p = measure_real_time_factor(n, config, seconds)
            physics[str(n)] = p
            r = measure_firmware_physics(n, seconds, config) if with_firmware else p
            results[str(n)] = r
            print(f"  {n:>6}  {p['backend']:>6}  {r.get('firmware', '-'):>8}  "
                  f"{r['real_time_factor']:>15.1f}x  {r['us_per_step']:>9.1f}  "
                  f"{r['us_per_step'] / n:>13.1f}  {p['real_time_factor']:>12.1f}x  {p['us_per_step']:>9.1f}",
                  flush=True)
    report = {
        "benchmark": "sim",
        "measures": "firmware+physics" if with_firmware else "physics",
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "step_s": step,
        "integrator": integrator,
        "backend": backend,
        "pinning": pinning,
        "load_average": _load_average(),
        "machine": machine,
        "real_time_factor": {k: round(v["real_time_factor"], 2) for k, v in results.items()},
        # the key (issue 21): firmware + physics per fleet size (absent when physics only)
        **({"firmware_physics": {k: round(v["real_time_factor"], 2) for k, v in results.items()}}
           if with_firmware else {}),
        "physics_real_time_factor": {k: round(v["real_time_factor"], 2) for k, v in physics.items()},
        "details": results,
        "physics_details": physics,
    }
    if json_path and not write_bench_json(json_path, json.dumps(report, indent=2)):
        return 2
    return 0


def _run_full(machine: dict[str, object], json_path: str | None) -> int:
    print(f"bench sim --full: firmware + physics + pipelines + planner in lockstep, scenario "
          f"{FULL_SCENARIO!r} ({FULL_SIM_S:g} s simulated); {machine['cpu']}, {machine['cores']} cores; "
          f"load average {_load_average()}")
    results: dict[str, dict] = {}
    with one_core() as pinning:
        print(f"  ({pinning})")
        print(f"  {'drones':>6}  {'real-time factor':>16}  {'per CPU time':>12}  {'ms/tick':>8}  "
              f"{'failsafes':>9}  {'max RMSE':>8}")
        for n in FULL_DRONE_COUNTS:
            r = measure_full_stack(n)
            results[str(n)] = r
            print(f"  {n:>6}  {r['real_time_factor']:>15.1f}x  {r['cpu_real_time_factor']:>11.1f}x  "
                  f"{r['ms_per_control_tick']:>8.2f}  {r['failsafes']:>9}  "
                  f"{'-' if r['max_rmse_m'] is None else format(r['max_rmse_m'], '.3f') + ' m':>8}",
                  flush=True)
    report = {
        "benchmark": "sim --full",
        "measures": "firmware+physics+pipelines+planner",
        "scenario": FULL_SCENARIO,
        "sim_seconds": FULL_SIM_S,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "step_s": FIRMWARE_STEP_S,
        "pinning": pinning,
        "load_average": _load_average(),
        "machine": machine,
        "real_time_factor": {k: round(v["real_time_factor"], 2) for k, v in results.items()},
        "full": {k: round(v["real_time_factor"], 2) for k, v in results.items()},  # the key
        "details": results,
    }
    if json_path and not write_bench_json(json_path, json.dumps(report, indent=2)):
        return 2
    return 0
