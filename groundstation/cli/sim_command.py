"""``groundstation sim``: fly a simulated scenario through the full pipeline and print the summary.

Without ``--fast`` it starts the simulated back end on 127.0.0.1 (the firmwares on UDP, the
simulated Motive on NatNet) and flies it in real time through stock cflib links and the NatNet
client (groundstation/station/realtime_service.py). ``--fast`` runs the lockstep back end in process
(groundstation/station/lockstep_sim.py): the same pipeline, the same CRTP bytes, virtual time.

Scenarios are TOML files in ``configs/scenarios/`` (``hover``, ``helix``, ``obstacle``, ``swap4``,
``robustness``) or any path; ``--config`` takes a full configuration instead (default
``configs/sim.toml``). ``--drones N`` copies the first drone N times on a grid inside the geofence,
each flying its trajectory shifted by its start offset.

Outputs: the paths given on the command line were checked by groundstation/cli/main.py; the
configuration's ``[outputs]`` paths (their directory is created) are checked here, before anything
flies. After the flight the table is printed first; an output that still cannot be written (a full
disk, a directory removed during the flight) is one line on stderr, the summary JSON then follows
on stderr (the disk that refused it may refuse a fallback file too, and a script reading stdout
gets no stray JSON), and the exit status is 1. The flight log is the other copy of the run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import sys
import time
from pathlib import Path

from groundstation.cli.console_output import output_path_problem, quiet_stdout, save_json_output
from groundstation.config.shipped_configs import CONFIG_DIR, SCENARIO_DIR, with_drone_count
from groundstation.config.station_config import Config, ConfigError, load_config
from groundstation.replay.recorder import default_log_path
from groundstation.station.run_summary import format_table, write_summary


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


def _fault_text(f) -> str:
    drone = f.drone
    who = ("every drone" if drone is None else drone if isinstance(drone, str)
           else ", ".join(str(d) for d in drone))
    return f"{f.kind} at {f.start_s:g} s ({who})"


def sim_faults_refusal(cfg: Config, source: str, command: str) -> str | None:
    """The refusal for a lab command (``fly``, ``check``) given a configuration that schedules
    ``[[sim.faults]]``, or None: a simulation's schedule (a ``land``, an ``emergency_stop`` that
    cuts the motors) must never act on real drones."""
    faults = cfg.sim.faults
    if not faults:
        return None
    listed = "; ".join(_fault_text(f) for f in faults[:6]) + ("; ..." if len(faults) > 6 else "")
    return (f"groundstation {command}: {source} schedules simulated faults ([[sim.faults]]: {listed}); "
            "those are for the simulator only and would act on real drones: remove the [[sim.faults]] "
            "tables from the lab's configuration")


def refuse_sim_faults(config_path: str, command: str) -> bool:
    """Print :func:`sim_faults_refusal` for ``config_path`` and return True when it applies; False
    otherwise (a configuration that does not load is left to the command to report)."""
    try:
        cfg = load_config(config_path)
    except ConfigError:
        return False
    message = sim_faults_refusal(cfg, config_path, command)
    if message:
        print(message, file=sys.stderr)
    return message is not None


def with_rerun_mode(cfg: Config, mode: str | None) -> Config:
    """``cfg`` with [outputs] rerun set to ``mode`` (``--rerun``; None: unchanged)."""
    if mode is None or mode == cfg.outputs.rerun:
        return cfg
    return dataclasses.replace(cfg, outputs=dataclasses.replace(cfg.outputs, rerun=mode))


def _config_output_problem(cfg: Config, rrd: str | None, summary_json: str | None, no_rerun: bool) -> str:
    """Why the configuration's own output paths cannot be written (their directories are created),
    as ``"[outputs] key PATH: what"``, or ''; the command line's paths override them."""
    out = cfg.outputs
    wanted = []
    if not rrd and not no_rerun and out.rerun == "save" and out.rrd_path:
        wanted.append(("rrd_path", out.rrd_path))
    if not summary_json and out.summary_json:
        wanted.append(("summary_json", out.summary_json))
    for key, path in wanted:
        problem = output_path_problem(path, "file", create_parent=True)
        if problem:
            return f"[outputs] {key} {path}: {problem}"
    return ""


def new_log_path() -> Path:
    """The default flight log, ``runs/<date-time>.mcap``, or ``...-2.mcap`` and on if a run in the
    same second wrote that one already: a flight log is never overwritten."""
    path = default_log_path()
    k = 1
    while path.exists():
        k += 1
        path = path.with_name(f"{default_log_path().stem}-{k}.mcap")
    return path


def _open_view(cfg: Config, output: str, path: str | None, command: str):
    """The Rerun view, or None after a one-line error if it cannot be opened (nothing has flown)."""
    from groundstation.views.rerun_view import RunView

    try:
        return RunView(cfg, output, path, cfg.outputs.rerun_url), ""
    except (OSError, RuntimeError, ValueError) as exc:
        return None, f"groundstation {command}: cannot open the Rerun output ({output} {path or ''}): {exc}"


_stdout_gone = False
"""stdout's reader went away during this command (:func:`_say`)."""


def _reset_stdout_state() -> None:
    global _stdout_gone
    _stdout_gone = False


def _say(text: str = "") -> None:
    """``print`` to stdout that survives a reader that went away (``| head``): after a flight, the
    files still get written; the command then exits 1."""
    global _stdout_gone
    if _stdout_gone:
        return
    try:
        print(text, flush=True)
    except BrokenPipeError:
        _stdout_gone = True
        quiet_stdout()





def _finish_outputs(summary: dict, view, summary_target: str | None, command: str) -> int:
    """After the table: the Rerun recording's and the summary JSON's fate; 0, or 1 if one of them
    (or stdout) failed, or the session ended early because something it depends on died
    (``ended_by``: the simulated back end, the radios, Motive)."""
    status = 1 if summary.get("ended_by") else 0
    saved = getattr(view, "saved_path", None) if view is not None else None
    if saved is not None:
        try:
            written = saved.is_file() and saved.stat().st_size > 0
        except OSError:
            written = False
        if written:
            _say(f"Rerun recording: {saved} (open it with: rerun {saved})")
        else:
            print(f"groundstation {command}: the Rerun recording {saved} was not written (its directory was "
                  "removed or the disk refused it during the flight)", file=sys.stderr)
            status = 1
    if summary_target:
        if save_json_output(lambda: write_summary(summary, summary_target), summary, summary_target,
                            "--summary-json", command):
            _say(f"summary JSON: {summary_target}")
        else:
            status = 1
    return 1 if _stdout_gone else status





def _ctrl_c(target):
    """A SIGINT handler that passes each Ctrl-C to the running loop (``target()``, None until it
    exists) and says what that press does."""

    def on_sigint(signum, frame) -> None:
        loop = target()
        if loop is not None:
            loop.interrupt()
            what = {1: "landing every drone", 2: "landing at once, twice as fast"}.get(loop.interrupts,
                                                                                 "cutting the motors")
            with contextlib.suppress(OSError):    # stderr gone: the press still counts, nothing raises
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
    rerun: str | None = None,
) -> int:
    """``rerun``: the [outputs] rerun mode for this run (``--rerun``), else the configuration's."""
    try:
        cfg, name = resolve_config(config, scenario)
        cfg = with_rerun_mode(cfg, rerun)
        if drones is not None:
            cfg = with_drone_count(cfg, drones)
        if seed is not None:
            cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, seed=seed))
    except ConfigError as exc:
        print(f"groundstation sim: {exc}", file=sys.stderr)
        return 2
    problem = _config_output_problem(cfg, rrd, summary_json, no_rerun)
    if problem:
        print(f"groundstation sim: {problem}", file=sys.stderr)
        return 2
    _reset_stdout_state()
    from groundstation.station.lockstep_sim import LockstepSimulation

    view = None
    out = cfg.outputs
    rrd_path = rrd or (out.rrd_path if out.rerun == "save" else None)
    if not no_rerun and (rrd or out.rerun != "none"):
        view, error = _open_view(cfg, "save" if rrd else out.rerun, rrd_path, "sim")
        if view is None:
            print(error, file=sys.stderr)
            return 2
    duration_s = duration if duration is not None else cfg.sim.duration_s
    print(
        f"groundstation sim{' --fast' if fast else ' (real time, loopback sockets)'}: scenario {name!r}, "
        f"{len(cfg.drones)} drone(s), up to {duration_s:.0f} s "
        f"of simulated time (Ctrl-C lands every drone; again lands at once, faster; a third cuts the motors)",
        file=sys.stderr,
    )
    observer = view.observe if view else None
    log_path = None if no_record else (record or str(new_log_path()))
    target = summary_json or out.summary_json
    if not fast:
        return _run_realtime(cfg, name, duration_s, view, observer, target, log_path)
    sim = LockstepSimulation(cfg, name, observer=observer)
    recorder = _start_recording(log_path, cfg, "lockstep", name, sim, 1.0)
    started = time.perf_counter()
    from groundstation.views.progress_line import ProgressLine

    line = ProgressLine("  sim", duration_s)       # on a terminal only, after 2 s (views/progress_line.py)

    def progress(t: float, total: float) -> None:
        line.total = total
        line.update(t, " ".join(f"{p.name}:{p.state.value}" for p in sim.pipelines[:6]))

    previous = signal.signal(signal.SIGINT, _ctrl_c(lambda: sim))
    try:
        summary = sim.run(duration_s, progress)
    finally:
        signal.signal(signal.SIGINT, previous)
        if view is not None:
            view.close()
        line.close()
        _stop_recording(recorder)
    wall = time.perf_counter() - started
    _say(format_table(summary))
    flown = summary["duration_s"]
    _say(f"\n{flown:.1f} s simulated in {wall:.1f} s ({flown / wall:.1f}x real time)")
    return _finish_outputs(summary, view, target, "sim")


def _start_recording(path: str | None, cfg, mode: str, name: str, loop, planner_time_limit_s: float,
                     extra: dict | None = None):
    """The flight recorder on ``loop``'s fleet shell (replay/recorder.py), or None; a log that cannot
    be opened is a warning, not a reason not to fly."""
    if path is None:
        return None
    from groundstation.replay.recorder import record_loop

    try:
        return record_loop(path, cfg, mode, name, loop.fleet, planner_time_limit_s, extra)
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
        _say(f"flight log: {recorder.path} ({recorder.written} messages{note}; "
             f"replay it with: groundstation replay {recorder.path})")


def _run_realtime(cfg, name, duration_s, view, observer, summary_json, log_path=None) -> int:
    """Real time against the simulated back end on 127.0.0.1: stock cflib over UDP, NatNet datagrams."""
    from groundstation.station.sim_backend import run_realtime_sim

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
    _say(format_table(summary))
    loop = summary.get("loop", {})
    lat = summary.get("mocap_to_setpoint_ms", {})
    _say(
        f"\nloop lateness p50 {loop.get('lateness_p50_ms')} ms, p99 {loop.get('lateness_p99_ms')} ms, "
        f"deadline misses {loop.get('deadline_misses')}; mocap pose to setpoint p50 {lat.get('p50')} ms "
        f"({time.perf_counter() - started:.1f} s wall)"
    )
    warning = backend_lag_warning(summary.get("backend", {}))
    if warning:
        _say(warning)
    return _finish_outputs(summary, view, summary_json, "sim")


def run_fly_command(config_path: str, duration_s: float, rrd: str | None, summary_json: str | None,
                    record: str | None = None, no_record: bool = False, force: str | None = None,
                    rerun: str | None = None) -> int:
    """``groundstation fly``: the lab. Runs ``groundstation check`` first and refuses to take off on
    a no-go unless ``force`` gives a reason (printed, and kept in the flight log's ``/run_info``
    with the whole check); then connects to Motive and every drone; a drone or Motive that does not
    answer stops the session with a clear message before anything flies."""
    try:
        cfg = with_rerun_mode(load_config(config_path), rerun)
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
    refusal = sim_faults_refusal(cfg, config_path, "fly")
    if refusal:                                   # before the check: nothing has connected yet
        print(refusal, file=sys.stderr)
        return 2
    if force is not None and not force.strip():
        print("groundstation fly: --force needs a reason (it goes into the flight log)", file=sys.stderr)
        return 2
    problem = _config_output_problem(cfg, rrd, summary_json, False)
    if problem:
        print(f"groundstation fly: {problem}", file=sys.stderr)
        return 2
    _reset_stdout_state()
    import asyncio

    from groundstation.cli.preflight_check import run_checks
    from groundstation.station.realtime_service import run_fly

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
        view, error = _open_view(cfg, "save" if rrd else out.rerun, rrd or out.rrd_path, "fly")
        if view is None:
            print(error, file=sys.stderr)
            return 2
    holder: dict = {}
    log_path = None if no_record else (record or str(new_log_path()))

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
    _say(format_table(summary))
    return _finish_outputs(summary, view, summary_json or out.summary_json, "fly")
