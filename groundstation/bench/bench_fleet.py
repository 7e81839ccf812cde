"""``groundstation bench fleet``: a fleet flying figure-eights in real time over loopback, its
simulated back end on one core, its drones sharing simulated Crazyradios.

N drones (``--drones``, default 10) fly the same figure-eight, each round its own centre on a grid
1 m apart (in step, so they never close on each other), for ``--seconds`` (default 120) through the
full service: stock cflib on UDP to the simulated firmwares, real NatNet datagrams from the
simulated Motive, the planner worker. The drones share ``--radios`` simulated Crazyradios (drone k
on radio k mod R; ``--protocol``: ``inline``, a Crazyradio 2.0 in inline mode, or ``legacy``, what
cflib 0.1.34 speaks; drivers/crazyradio/radio_capacity.py has the figures), modelled packet by packet
(drivers/crazyradio/sim/shared_radio.py). The station refuses a configuration over a radio's
capacity; this bench builds it past that check on purpose (``--radios 1``): to show what the lab
would see.

The simulated back end (one process: firmwares, physics, the UDP server, the radios, the simulated
Motive) is pinned to one CPU (``--cpu``, default the last this process may use), and the station
and its planner worker keep to the other CPUs (``--share-cpu`` lets them onto the back end's too).
Figures:

* ``backend.lateness.max_ms``: how far the back end's world ran behind real time during the flight,
  at worst (each 1 ms step measured as it starts); the target is at most 5 ms;
* ``backend.cpu_per_drone``: its CPU time (utime + stime, /proc/<pid>/stat) over the flight's wall
  time, per drone;
* ``backend.motive``: how late the simulated Motive's frames left (their schedule is the clock's,
  not the world's);
* ``failsafes``, ``collisions``, ``final_states``, ``rmse_m``;
* ``radio_model``: per simulated radio its busy share (cflib polls whenever telemetry flows), load (the
  transactions that carried a packet), uplink and downlink loss, the uplink wait, and per drone the
  setpoints per second that reached its firmware;
* the issue's summary: ``fleet`` {``drones``, ``max_lag_ms``, ``backend_cpu_per_drone``,
  ``failsafes`` (a count), ``collisions``} and ``radios`` [{``uri_index``, ``drones``,
  ``packets_per_s``, ``loss``, ``latency_ms_p99``, ``setpoint_hz``}] (``radio_count`` is the count);
* ``loop``: the station's loop: lateness p99, deadline misses, ticks skipped, the time it ran under
  90 % of its ticks (``overloaded_s``) and the worst share of its ticks it ran in a second.

The real-time figures need a quiet machine: the load average is printed with them.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import sys

from groundstation.config.station_config import Config, parse_config

MAX_DRONES = 10
COLUMNS = 5
SPACING_M = 1.0
ROW_Y_M = 0.8
LATENESS_TARGET_MS = 5.0
PROTOCOLS = ("inline", "legacy")


def fleet_config(drones: int = 10, radios: int = 3, seconds: float = 120.0, protocol: str = "inline",
                 seed: int = 7) -> Config:
    """``drones`` figure-eights on a 5 x 2 grid, drone k on simulated radio k mod ``radios``.

    Validated as the station would (each drone on a radio of its own), then put on the shared
    radios without the station's capacity check: a fleet over a radio's capacity is what this bench
    may be asked to show."""
    if isinstance(drones, bool) or not isinstance(drones, int) or not 1 <= drones <= MAX_DRONES:
        raise ValueError(f"--drones must be within 1..{MAX_DRONES}, got {drones!r}")
    if isinstance(radios, bool) or not isinstance(radios, int) or not 1 <= radios <= drones:
        raise ValueError(f"--radios must be within 1..{drones} (the drones), got {radios!r}")
    if not 1.0 <= seconds <= 3600.0:
        raise ValueError(f"--seconds must be within 1..3600, got {seconds!r}")
    if protocol not in PROTOCOLS:
        raise ValueError(f"--protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    rows = (drones + COLUMNS - 1) // COLUMNS
    specs = []
    for k in range(drones):
        r, c = divmod(k, COLUMNS)
        cols = min(COLUMNS, drones - r * COLUMNS)
        x = (c - (cols - 1) / 2) * SPACING_M
        y = 0.0 if rows == 1 else (-ROW_Y_M if r == 0 else ROW_Y_M)
        specs.append({
            "name": f"cf{k + 1}", "uri": f"sim://cf{k + 1}", "start": [x, y, 0.0],
            "trajectory": {"kind": "figure8", "centre": [x, y, 1.0], "half_length_m": 0.3,
                           "half_width_m": 0.2, "period_s": 8.0, "duration_s": float(seconds)},
        })
    cfg = parse_config({
        "mission": {"takeoff_height_m": 1.0, "hover_before_s": 1.0},
        "drones": specs,
        "safety": {"geofence_lower": [-3.0, -2.0, 0.0], "geofence_upper": [3.0, 2.0, 2.5]},
        "radio": {"protocol": protocol},
        # the batteries held (a real one lasts about 7 minutes)
        "sim": {"duration_s": float(seconds) + 30.0, "seed": seed,
                "faults": [{"kind": "battery_sag", "start_s": 0.0, "value": 3.9}]},
        "outputs": {"rerun": "none"},
        # any free port: the API must not collide with a station already running
        "api": {"command_endpoint": "tcp://127.0.0.1:*", "publish_endpoint": "tcp://127.0.0.1:*"},
    }, "<bench fleet>", name="bench-fleet")
    return dataclasses.replace(cfg, drones=tuple(dataclasses.replace(d, radio=k % radios)
                                                 for k, d in enumerate(cfg.drones)))


def default_cpu() -> int | None:
    """The last CPU this process may run on (the station's threads keep the others)."""
    try:
        return max(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None


def _loadavg() -> str:
    try:
        with open("/proc/loadavg") as f:
            return " ".join(f.read().split()[:3])
    except OSError:
        return "unknown"


def fleet_report(cfg: Config, radios: int, protocol: str, seconds: float, cpu: int | None,
                 summary: dict, load_before: str) -> dict:
    """The bench's JSON from the run summary (the back end's report in ``summary["backend"]``)."""
    from groundstation.bench.bench_sim import machine_description

    d = summary["drones"]
    backend = summary.get("backend") or {}
    lateness = backend.get("lateness") or {}
    failsafes = {n: v["failsafes"] for n, v in d.items() if v["failsafes"]}
    worst = lateness.get("max_ms")
    return {
        "date": datetime.date.today().isoformat(), "machine": machine_description(),
        "load_average": {"before": load_before, "after": _loadavg()},
        "drones": len(cfg.drones), "radio_count": radios, "protocol": protocol, "seconds": seconds,
        "backend_cpu": cpu, "flown_s": summary["duration_s"],
        "backend": backend,
        "max_lateness_ms": worst,
        "lateness_target_ms": LATENESS_TARGET_MS,
        "kept_real_time": worst is not None and worst <= LATENESS_TARGET_MS and not backend.get("skipped_s"),
        "cpu_per_drone": backend.get("cpu_per_drone"),
        "failsafes": failsafes,
        "collisions": summary["collisions"],
        "final_states": {n: v["final_state"] for n, v in d.items()},
        "rmse_m": {n: v["rmse_m"] for n, v in d.items()},
        "loop": {k: summary.get("loop", {}).get(k) for k in (
            "lateness_p99_ms", "deadline_misses", "ticks_skipped", "overloaded_s", "worst_ran_fraction",
            "overload_landing_t")},
        "mocap_to_setpoint_ms": summary.get("mocap_to_setpoint_ms"),
        "radio_model": backend.get("radios", {}),
        # the summary keys (issue 21): the fleet in one record, and each radio's figures
        "fleet": {"drones": len(cfg.drones), "max_lag_ms": worst,
                  "backend_cpu_per_drone": backend.get("cpu_per_drone"),
                  "failsafes": sum(len(v) for v in failsafes.values()),
                  "collisions": summary["collisions"]},
        "radios": radio_figures(backend.get("radios", {})),
    }


def radio_figures(model: dict) -> list[dict]:
    """Per simulated radio (the back end's ``radios`` report): its index, its drones, the packets a
    second it carried (its drones' uplink packets and telemetry), the uplink loss, the
    uplink wait's 99th percentile [ms] and the setpoints a second each drone's firmware got."""
    out = []
    for index, r in sorted(model.items(), key=lambda kv: int(kv[0])):
        drones = r.get("drones", {})
        carried = sum(d.get("uplink_carried_per_s", 0.0) + d.get("downlink_carried_per_s", 0.0)
                      for d in drones.values())
        out.append({"uri_index": int(index), "drones": sorted(drones),
                    "packets_per_s": round(carried, 1),
                    "loss": r.get("uplink_loss"),
                    "latency_ms_p99": (r.get("uplink_wait") or {}).get("p99_ms_at_most"),
                    "setpoint_hz": {n: d.get("setpoint_hz") for n, d in sorted(drones.items())}})
    return out


def print_report(out: dict) -> None:
    b = out["backend"]
    lat = b.get("lateness") or {}
    print(f"  flown {out['flown_s']:.0f} s; load average before {out['load_average']['before']}, after "
          f"{out['load_average']['after']}")
    verdict = "kept real time" if out["kept_real_time"] else "FELL BEHIND real time"
    where = f"CPU {out['backend_cpu']}" + (f", the station on CPUs {out['station_cpus']}"
                                           if out.get("station_cpus") else ", shared with the station")
    print(f"  back end ({where}): {verdict}: at worst {lat.get('max_ms')} ms behind "
          f"(target <= {out['lateness_target_ms']:g} ms), {100 * (lat.get('over_2ms') or 0):.2f} % of steps "
          f"over 2 ms late, skipped {b.get('skipped_s')} s")
    print(f"  back end CPU: {b.get('flight_cpu_fraction')} of a core for {out['drones']} drones = "
          f"{out['cpu_per_drone']} per drone")
    loop = out.get("loop") or {}
    if loop.get("worst_ran_fraction") is not None:
        print(f"  station loop: lateness p99 {loop.get('lateness_p99_ms')} ms, {loop.get('ticks_skipped')} "
              f"ticks skipped, {loop.get('overloaded_s')} s under 90 % of its ticks (worst second "
              f"{100 * loop['worst_ran_fraction']:.0f} %)"
              + (f", the fleet landed for it at t = {loop['overload_landing_t']} s"
                 if loop.get("overload_landing_t") is not None else ""))
    m = b.get("motive") or {}
    print(f"  simulated Motive: {m.get('frames')} frames, sent at worst {m.get('max_ms')} ms late, "
          f"{100 * (m.get('within_1ms') or 0):.1f} % within 1 ms")
    print(f"  failsafes: {out['failsafes'] or 'none'}; collisions: {out['collisions']}; final states: "
          f"{sorted(set(out['final_states'].values()))}")
    for key, r in sorted(out["radio_model"].items()):
        w = r["uplink_wait"]
        print(f"  radio {key} ({r['protocol']}, {r['links']} drones, {r['capacity_pps']:.0f} pk/s): busy "
              f"{100 * r['busy']:.0f} %, load {100 * r['load']:.0f} %, uplink {r['uplink_offered_per_s']:.0f}"
              f" pk/s lost {100 * r['uplink_loss']:.1f} %, downlink {r['downlink_offered_per_s']:.0f} pk/s "
              f"lost {100 * r['downlink_loss']:.1f} %, uplink wait mean {w['mean_ms']:.1f} ms, p99 <= "
              f"{w['p99_ms_at_most']:.0f} ms, max {w['max_ms']:.0f} ms")
        for name, s in r["drones"].items():
            dw = s["downlink_wait"]
            print(f"    {name}: setpoints {s['setpoint_hz']:.0f} Hz reach the firmware, telemetry "
                  f"{s['downlink_carried_per_s']:.0f} pk/s (wait mean {dw['mean_ms']:.0f} ms), "
                  f"superseded {s['uplink_superseded']}, telemetry dropped {s['downlink_dropped']}")


def isolate_station(cpu: int | None) -> str | None:
    """Keep this process (the station) and the processes it starts next (the planner worker) off
    the back end's CPU ``cpu``, so that the back end has its core to itself; a sentence saying why
    not, or None."""
    if cpu is None:
        return "no CPU to pin the back end to"
    try:
        others = set(os.sched_getaffinity(0)) - {cpu}
        if not others:
            return f"CPU {cpu} is the only one this process may use"
        os.sched_setaffinity(0, others)
    except (AttributeError, OSError) as exc:
        return f"cannot move the station off CPU {cpu}: {exc}"
    return None


def run_bench_fleet(drones: int = 10, radios: int = 3, seconds: float = 120.0, protocol: str = "inline",
                    cpu: int | None = None, json_path: str | None = None, share_cpu: bool = False) -> int:
    from groundstation.bench.bench_sim import write_bench_json
    from groundstation.station.sim_backend import run_realtime_sim

    try:
        cfg = fleet_config(drones, radios, seconds, protocol)
    except ValueError as exc:
        print(f"groundstation bench fleet: {exc}", file=sys.stderr)
        return 2
    cpu = default_cpu() if cpu is None else cpu
    station_cpus = None
    if not share_cpu:
        problem = isolate_station(cpu)
        if problem:
            print(f"  (the station shares the back end's CPU: {problem})")
        else:
            station_cpus = sorted(os.sched_getaffinity(0))
    load_before = _loadavg()
    print(f"bench fleet: {drones} drones on {radios} simulated {protocol} radio(s), figure-eights for "
          f"{seconds:g} s in real time over loopback, the back end pinned to CPU {cpu} ...", flush=True)
    try:
        summary = run_realtime_sim(cfg, "bench-fleet", cfg.sim.duration_s, backend_cpu=cpu)
    except RuntimeError as exc:          # the back end did not start (e.g. no such CPU)
        print(f"groundstation bench fleet: {exc}", file=sys.stderr)
        return 1
    if (summary.get("backend") or {}).get("error"):
        print(f"groundstation bench fleet: {summary['backend']['error']}", file=sys.stderr)
    out = fleet_report(cfg, radios, protocol, seconds, cpu, summary, load_before)
    out["station_cpus"] = station_cpus
    print_report(out)
    if json_path and not write_bench_json(json_path, json.dumps(out, indent=2)):
        return 2
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The command's options (for ``groundstation bench fleet`` and ``python -m``)."""
    p.add_argument("--drones", type=int, default=10, help=f"drones (1..{MAX_DRONES}, default 10)")
    p.add_argument("--radios", type=int, default=3, help="simulated Crazyradios they share (default 3)")
    p.add_argument("--seconds", type=float, default=120.0, help="figure-eight flight time [s] (default 120)")
    p.add_argument("--protocol", choices=PROTOCOLS, default="inline",
                   help="the radios' capacity profile (default inline: Crazyradio 2.0)")
    p.add_argument("--cpu", type=int, default=None, help="the CPU the back end is pinned to "
                   "(default: the last this process may use)")
    p.add_argument("--share-cpu", action="store_true", help="let the station run on the back end's CPU "
                   "too (default: the station and the planner worker keep to the other CPUs)")
    p.add_argument("--json", metavar="PATH", default=None, help="also write the figures as JSON to PATH")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m groundstation.bench.bench_fleet", description=__doc__.split(
        "\n\n")[0])
    add_arguments(p)
    a = p.parse_args(argv)
    return run_bench_fleet(a.drones, a.radios, a.seconds, a.protocol, a.cpu, a.json, a.share_cpu)


if __name__ == "__main__":
    sys.exit(main())
