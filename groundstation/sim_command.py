"""``groundstation sim``: fly a simulated scenario through the full pipeline and print the summary.

Without ``--fast`` it starts the simulated back end on 127.0.0.1 (the firmwares on UDP, the
simulated Motive on NatNet) and flies it in real time through stock cflib links and the NatNet
client (groundstation/realtime_service.py). ``--fast`` runs the lockstep back end in process
(groundstation/lockstep_sim.py): the same pipeline, the same CRTP bytes, virtual time.

Scenarios are TOML files in ``configs/scenarios/`` (``hover``, ``helix``, ``obstacle``, ``swap4``,
``robustness``) or any path; ``--config`` takes a full configuration instead (default
``configs/sim.toml``). ``--drones N`` copies the first drone N times on a grid inside the geofence,
each flying its trajectory shifted by its start offset.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import sys
import time
from pathlib import Path

from groundstation.config import Config, ConfigError, DroneConfig, load_config
from groundstation.run_summary import format_table, write_summary
from replay.recorder import default_log_path

REPO_ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = REPO_ROOT / "configs"
SCENARIO_DIR = CONFIG_DIR / "scenarios"


def scenario_names() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml")) if SCENARIO_DIR.is_dir() else []


def resolve_config(config: str | None, scenario: str | None) -> tuple[Config, str]:
    """The configuration to fly and the scenario's name; ConfigError with a clear message."""
    if config and scenario:
        raise ConfigError("give --config or --scenario, not both (a scenario file is a full configuration)")
    if scenario:
        path = Path(scenario)
        if not path.suffix and not path.exists():
            path = SCENARIO_DIR / f"{scenario}.toml"
            if not path.exists():
                raise ConfigError(
                    f"no scenario named {scenario!r}; shipped: {', '.join(scenario_names()) or 'none'} "
                    "(or give a TOML file)"
                )
        return load_config(path), path.stem
    path = Path(config) if config else CONFIG_DIR / "sim.toml"
    return load_config(path), path.stem


BACKEND_LAG_WARN_MS = 100.0
"""A simulated world this far behind the wall clock is a slower plant than the station models."""


def backend_lag_warning(backend: dict) -> str:
    """A warning when the simulated back end could not keep real time (a busy machine), else ''."""
    lag, skipped = backend.get("max_lag_ms", 0.0), backend.get("skipped_s", 0.0)
    if lag <= BACKEND_LAG_WARN_MS and skipped <= 0.0:
        return ""
    return (f"WARNING: the simulated back end fell behind real time by up to {lag:.0f} ms "
            f"({skipped:.2f} s of simulated time skipped; it used {backend.get('cpu_fraction', 0):.0%} "
            "of a core): this machine is too busy for this many simulated drones, so the failsafes "
            "and figures of this run say more about the machine than about the station")


def with_drone_count(cfg: Config, n: int) -> Config:
    """``n`` copies of the first drone on a grid 0.8 m apart, centred in the geofence."""
    if n < 1 or n > 20:
        raise ConfigError(f"--drones must be within 1..20, got {n}")
    first = cfg.drones[0]
    cols = math.ceil(math.sqrt(n))
    spacing = 0.8
    lo, hi = cfg.safety.geofence_lower, cfg.safety.geofence_upper
    cx, cy = (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2
    rows = math.ceil(n / cols)
    drones = []
    for k in range(n):
        r, c = divmod(k, cols)
        start = (cx + (c - (cols - 1) / 2) * spacing, cy + (r - (rows - 1) / 2) * spacing, first.start[2])
        dx, dy = start[0] - first.start[0], start[1] - first.start[1]
        traj = first.trajectory
        shift = dataclasses.replace(
            traj,
            centre=(traj.centre[0] + dx, traj.centre[1] + dy, traj.centre[2]),
            position=None
            if traj.position is None
            else (traj.position[0] + dx, traj.position[1] + dy, traj.position[2]),
            points=tuple((p[0] + dx, p[1] + dy, p[2]) for p in traj.points),
        )
        uri = f"udp://127.0.0.1:{19850 + k}" if first.uri.startswith("udp://") else f"{first.uri}-{k}"
        drones.append(
            DroneConfig(f"cf{k + 1}", uri, f"cf{k + 1}", start, first.estimator, shift, first.payload_grams)
        )
    from groundstation.config import validate

    out = dataclasses.replace(cfg, drones=tuple(drones))
    try:
        validate(out)
    except ConfigError as exc:
        raise ConfigError(f"{exc} (--drones {n} flies copies of the first drone on a grid "
                          f"{spacing} m apart, each trajectory shifted with its start)") from None
    return out


def _ctrl_c(target):
    """A SIGINT handler that passes each Ctrl-C to the running loop (``target()``, None until it
    exists) and says what that press does."""

    def on_sigint(signum, frame) -> None:
        loop = target()
        if loop is not None:
            loop.interrupt()
            what = {1: "landing every drone", 2: "landing at once"}.get(loop.interrupts, "cutting the motors")
            print(f"\n  Ctrl-C ({loop.interrupts}): {what}", file=sys.stderr)

    return on_sigint


def run_sim(
    config: str | None = None,
    scenario: str | None = None,
    drones: int | None = None,
    duration: float | None = None,
    fast: bool = False,
    rrd: str | None = None,
    summary_json: str | None = None,
    seed: int | None = None,
    no_rerun: bool = False,
    record: str | None = None,
    no_record: bool = False,
) -> int:
    try:
        cfg, name = resolve_config(config, scenario)
        if drones is not None:
            cfg = with_drone_count(cfg, drones)
        if seed is not None:
            cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, seed=seed))
    except ConfigError as exc:
        print(f"groundstation sim: {exc}", file=sys.stderr)
        return 2
    from groundstation.lockstep_sim import LockstepSimulation

    view = None
    out = cfg.outputs
    rrd_path = rrd or (out.rrd_path if out.rerun == "save" else None)
    if not no_rerun and (rrd or out.rerun != "none"):
        from groundstation.rerun_view import RunView

        view = RunView(cfg, "save" if rrd else out.rerun, rrd_path, out.rerun_url)
    duration_s = duration if duration is not None else cfg.sim.duration_s
    print(
        f"groundstation sim{' --fast' if fast else ' (real time, loopback sockets)'}: scenario {name!r}, "
        f"{len(cfg.drones)} drone(s), up to {duration_s:.0f} s "
        f"of simulated time (Ctrl-C lands every drone; again lands at once; a third cuts the motors)",
        file=sys.stderr,
    )
    observer = view.observe if view else None
    log_path = None if no_record else (record or str(default_log_path()))
    if not fast:
        return _run_realtime(cfg, name, duration_s, view, observer, summary_json, log_path)
    sim = LockstepSimulation(cfg, name, observer=observer)
    recorder = _start_recording(log_path, cfg, "lockstep", name, sim, 1.0)
    started = time.perf_counter()
    tty = sys.stderr.isatty()

    def progress(t: float, total: float) -> None:
        if tty:
            done = min(t / total, 1.0)
            bar = "#" * int(30 * done)
            states = " ".join(f"{p.name}:{p.state.value}" for p in sim.pipelines[:6])
            print(f"\r  [{bar:<30}] {t:6.1f}/{total:.0f} s  {states}   ", end="", file=sys.stderr, flush=True)

    previous = signal.signal(signal.SIGINT, _ctrl_c(lambda: sim))
    try:
        summary = sim.run(duration_s, progress)
    finally:
        signal.signal(signal.SIGINT, previous)
        if view is not None:
            view.close()
        _stop_recording(recorder)
    if tty:
        print(file=sys.stderr)
    wall = time.perf_counter() - started
    print(format_table(summary))
    flown = summary["duration_s"]
    print(f"\n{flown:.1f} s simulated in {wall:.1f} s ({flown / wall:.1f}x real time)")
    if view is not None and rrd_path:
        print(f"Rerun recording: {rrd_path} (open it with: rerun {rrd_path})")
    target = summary_json or out.summary_json
    if target:
        write_summary(summary, target)
        print(f"summary JSON: {target}")
    return 0


def _start_recording(path: str | None, cfg, mode: str, name: str, loop, planner_time_limit_s: float,
                     extra: dict | None = None):
    """The flight recorder on ``loop``'s pipelines (replay/recorder.py), or None; a log that cannot
    be opened is a warning, not a reason not to fly."""
    if path is None:
        return None
    from replay.recorder import record_loop

    try:
        return record_loop(path, cfg, mode, name, loop, planner_time_limit_s, extra)
    except OSError as exc:
        print(f"groundstation: WARNING: no flight log ({path}: {exc}); flying without one", file=sys.stderr)
        return None


def _stop_recording(recorder) -> None:
    if recorder is None:
        return
    recorder.close()
    note = f" ({recorder.dropped} messages dropped)" if recorder.dropped else ""
    if recorder.failed:
        print(f"flight log: {recorder.path} STOPPED EARLY: {recorder.failed}{note}", file=sys.stderr)
    else:
        print(f"flight log: {recorder.path} ({recorder.written} messages{note}; "
              f"replay it with: groundstation replay {recorder.path})")


def _run_realtime(cfg, name, duration_s, view, observer, summary_json, log_path=None) -> int:
    """Real time against the simulated back end on 127.0.0.1: stock cflib over UDP, NatNet datagrams."""
    from groundstation.realtime_service import run_realtime_sim

    holder = {}

    def hook(station) -> None:
        holder["station"] = station
        holder["recorder"] = _start_recording(log_path, cfg, "realtime", name, station, 4e-3)

    previous = signal.signal(signal.SIGINT, _ctrl_c(lambda: holder.get("station")))
    started = time.perf_counter()
    try:
        summary = run_realtime_sim(cfg, name, duration_s, observer=observer, station_hook=hook)
    except (OSError, RuntimeError, TimeoutError) as exc:
        print(f"groundstation sim: cannot start: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGINT, previous)
        if view is not None:
            view.close()
        _stop_recording(holder.get("recorder"))
    print(format_table(summary))
    loop = summary.get("loop", {})
    lat = summary.get("mocap_to_setpoint_ms", {})
    print(
        f"\nloop lateness p50 {loop.get('lateness_p50_ms')} ms, p99 {loop.get('lateness_p99_ms')} ms, "
        f"deadline misses {loop.get('deadline_misses')}; mocap pose to setpoint p50 {lat.get('p50')} ms "
        f"({time.perf_counter() - started:.1f} s wall)"
    )
    warning = backend_lag_warning(summary.get("backend", {}))
    if warning:
        print(warning)
    if view is not None and view.path:
        print(f"Rerun recording: {view.path} (open it with: rerun {view.path})")
    target = summary_json or cfg.outputs.summary_json
    if target:
        write_summary(summary, target)
        print(f"summary JSON: {target}")
    return 0


def run_fly_command(config_path: str, duration_s: float, rrd: str | None, summary_json: str | None,
                    record: str | None = None, no_record: bool = False, force: str | None = None) -> int:
    """``groundstation fly``: the lab. Runs ``groundstation check`` first and refuses to take off on
    a no-go unless ``force`` gives a reason (printed, and kept in the flight log's ``/run_info``
    with the whole check); then connects to Motive and every drone; a drone or Motive that does not
    answer stops the session with a clear message before anything flies."""
    try:
        cfg = load_config(config_path)
    except ConfigError as exc:
        print(f"groundstation fly: {exc}", file=sys.stderr)
        return 2
    bad = [d.name for d in cfg.drones if d.uri.startswith("sim://")]
    if bad:
        print(
            f"groundstation fly: drones {', '.join(bad)} have sim:// URIs; fly needs radio:// (or udp://) "
            "URIs",
            file=sys.stderr,
        )
        return 2
    import asyncio

    from groundstation.preflight_check import run_checks
    from groundstation.realtime_service import run_fly

    if force is not None and not force.strip():
        print("groundstation fly: --force needs a reason (it goes into the flight log)", file=sys.stderr)
        return 2
    print("preflight check (groundstation check) ...")
    report = asyncio.run(run_checks(cfg))
    print(report.table())
    if not report.go and force is None:
        print("groundstation fly: refusing to take off on a no-go. Fix what the table shows, or pass "
              "--force REASON to fly anyway.", file=sys.stderr)
        return 1
    if not report.go:
        print(f"groundstation fly: WARNING: flying on a no-go, forced: {force}", file=sys.stderr)
    extra = {"preflight": report.to_dict(), "forced": force if not report.go else None,
             "firmware_protocol": report.protocol_versions}
    view = None
    out = cfg.outputs
    if rrd or out.rerun != "none":
        from groundstation.rerun_view import RunView

        view = RunView(cfg, "save" if rrd else out.rerun, rrd or out.rrd_path, out.rerun_url)
    holder: dict = {}
    log_path = None if no_record else (record or str(default_log_path()))

    def hook(station) -> None:
        holder["station"] = station
        holder["recorder"] = _start_recording(log_path, cfg, "fly", Path(config_path).stem, station, 4e-3,
                                              extra)

    previous = signal.signal(signal.SIGINT, _ctrl_c(lambda: holder.get("station")))
    try:
        summary = run_fly(
            cfg,
            Path(config_path).stem,
            duration_s,
            observer=view.observe if view else None,
            station_hook=hook,
        )
    except (OSError, RuntimeError, TimeoutError) as exc:
        print(f"groundstation fly: cannot start: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGINT, previous)
        if view is not None:
            view.close()
        _stop_recording(holder.get("recorder"))
    print(format_table(summary))
    if summary_json or out.summary_json:
        write_summary(summary, summary_json or out.summary_json)
    return 0
