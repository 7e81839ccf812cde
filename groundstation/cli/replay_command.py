"""``groundstation replay LOG.mcap [--config FILE] [--info] [--export DIR] [--realtime] [--rrd PATH]
[--summary-json PATH]``.

The output paths were checked before the log was read (groundstation/cli/main.py); a write that still
fails (a full disk) is said in one line after the comparison was printed, the summary JSON goes to
stderr instead, and the exit status is 1.
"""

from __future__ import annotations

import contextlib
import json
import sys
from pathlib import Path

from groundstation.config.station_config import ConfigError, load_config
from groundstation.replay.flight_log import FlightLogError, read_flight_log
from groundstation.replay.replayer import (
    FIELDS,
    ExportError,
    export_csv,
    info,
    recorded_config,
    replay,
    write_comparison_rrd,
)
from groundstation.views.progress_line import ProgressLine

LISTED_ON_TERMINAL = 10
"""Differing ticks and plan notes printed (all are in ``--summary-json``)."""


def print_plan_notes(result, recorded_config_used: bool) -> None:
    """The plans the run applied that a re-solve does not reproduce, and what was done with them."""
    if result.plans_deferred:
        print(f"  {result.plans_deferred} plan(s) handed over a tick or two after their submit, as the run's "
              "planner worker delivered them")
    if not result.plans_differing:
        return
    if recorded_config_used:
        print(f"  {result.plans_from_log} plan(s) taken from the log: the run applied another plan than "
              "the replay's re-solve (the run reproduced; the ticks below)")
    else:
        print(f"  {result.plans_differing} plan(s) re-solved differ from the run's (another configuration: "
              "the re-solved ones were used)")
    for n in result.plan_notes[:LISTED_ON_TERMINAL]:
        d = "no plan" if n["difference_mps"] is None else f"|du| {n['difference_mps']:.3g} m/s"
        print(f"    {n['drone']} tick {n['tick']}: {d}: {n['cause']}")
    if result.plans_differing > LISTED_ON_TERMINAL:
        print(f"    ... {result.plans_differing - LISTED_ON_TERMINAL} more (--summary-json lists "
              f"up to {len(result.plan_notes)})")


def print_differences(result) -> None:
    """Each differing tick's reason, by kind, then the first few ticks."""
    if result.identical:
        return
    kinds = ", ".join(f"{k} {v}" for k, v in sorted(result.reasons.items(), key=lambda kv: -kv[1]))
    print(f"  why: {kinds}" + (f"; {result.one_sided_ticks} sent a setpoint on one side only"
                               if result.one_sided_ticks else ""))
    for d in result.differences[:LISTED_ON_TERMINAL]:
        shown = (f"{k} {'NaN' if v is None else format(v, '.4g')}" for k, v in d["fields"].items())
        fields = ", ".join(shown) or "setpoint on one side"
        print(f"    {d['drone']} tick {d['tick']} (t = {d['t']:.3f} s): {fields}: {d['reason']}")
    if result.mismatched_ticks > LISTED_ON_TERMINAL:
        print(f"    ... {result.mismatched_ticks - LISTED_ON_TERMINAL} more (--summary-json lists "
              f"up to {len(result.differences)})")


def run_replay(path: str, *, config: str | None = None, info_only: bool = False, export: str | None = None,
               realtime: bool = False, rrd: str | None = None, summary_json: str | None = None,
               strict: bool = False, rerun: str | None = None) -> int:
    """``strict``: exit 1 when any tick differs. ``rerun``: where the comparison goes in Rerun
    (spawn, serve, save: to ``rrd``, none); default save when ``rrd`` is given."""
    if rerun == "save" and not rrd:
        print("groundstation replay: --rerun save needs --rrd PATH (where to save it)", file=sys.stderr)
        return 2
    try:
        log = read_flight_log(path)
    except FlightLogError as exc:
        print(f"groundstation replay: {exc}", file=sys.stderr)
        return 2
    for note in log.notes:
        print(f"groundstation replay: note: {note}", file=sys.stderr)
    if info_only:
        print(info(log))
        return 0
    if export:
        try:
            line = ProgressLine("export", 1.0, "messages", show_rate=False)
            try:
                files = export_csv(log, export, progress=lambda done, total: (
                    setattr(line, "total", float(total)), line.update(done)))
            finally:
                line.close()
        except ExportError as exc:
            print(f"groundstation replay: --export {export}: {exc}", file=sys.stderr)
            return 2
        except OSError as exc:
            print(f"groundstation replay: --export {export}: cannot write the CSV files: "
                  f"{exc.strerror or exc} (the files written before it are left there)", file=sys.stderr)
            return 1
        print(f"wrote {len(files)} CSV files to {export}: {', '.join(f.name for f in files)}")
        return 0
    try:
        # None: the recorded configuration, whose plans the run applied are reproduced
        cfg = load_config(config) if config else None
        if cfg is None:
            recorded_config(log)          # a log whose configuration does not load: said here
    except ConfigError as exc:
        print(f"groundstation replay: {exc}", file=sys.stderr)
        return 2
    try:
        line = ProgressLine("replay", 100.0, "% of the log")   # a terminal only, after 2 s
        try:
            result = replay(log, cfg, realtime=realtime,
                            progress=(lambda f: line.update(100.0 * f)) if line.enabled else None)
        finally:
            line.close()
    except ValueError as exc:
        print(f"groundstation replay: {exc}", file=sys.stderr)
        return 2
    s = result.summary()
    what = "the recorded configuration" if not config else f"the configuration {config}"
    print(f"replayed {log.path} with {what}: {s['ticks']} ticks over {s['duration_s']:.1f} s of flight "
          f"in {s['wall_s']:.2f} s ({s['speed_x']}x real time), {s['messages']} messages")
    print_plan_notes(result, config is None)
    diffs = ", ".join(f"{f} {result.max_diff[f]:.6g}" for f in FIELDS)
    verdict = ("identical to the recorded commands" if result.identical
               else f"{result.mismatched_ticks} of {result.compared} ticks differ from the recorded ones")
    print(f"  max |recomputed - recorded|: {diffs}: {verdict}")
    print_differences(result)
    if not log.complete:
        print("  (the log was cut short: the replay covers what was recovered)")
    status = 1 if strict and not result.identical else 0
    mode = rerun or ("save" if rrd else "none")
    if mode != "none":
        try:
            used = write_comparison_rrd(log, result, rrd, mode=mode)
            if used == "save" and mode == "spawn":
                print("groundstation replay: no Rerun viewer to spawn (rerun not on PATH): saved instead",
                      file=sys.stderr)
            if used == "save":
                print(f"Rerun recording: {rrd} (recorded and replayed setpoints; open it with: rerun {rrd})")
            elif used == "spawn":
                print("Rerun: the recorded and replayed setpoints sent to the viewer")
            else:
                print("Rerun web viewer: http://127.0.0.1:9090 (the recorded and replayed setpoints); "
                      "Ctrl-C stops serving it", flush=True)
                import threading

                with contextlib.suppress(KeyboardInterrupt):
                    threading.Event().wait()
        except (OSError, RuntimeError) as exc:        # rerun's file sink raises RuntimeError
            print(f"groundstation replay: --rerun {mode}: the Rerun recording could not be written: {exc}",
                  file=sys.stderr)
            status = 1
    if summary_json:
        from groundstation.cli.console_output import save_json_output

        if save_json_output(lambda: Path(summary_json).write_text(json.dumps(s, indent=2)), s,
                            summary_json, "--summary-json", "replay"):
            print(f"summary JSON: {summary_json}")
        else:
            status = 1
    return status
