"""``groundstation replay LOG.mcap [--config FILE] [--info] [--export DIR] [--realtime] [--rrd PATH]
[--summary-json PATH]``.

The output paths were checked before the log was read (groundstation/cli/main.py); a write that still
fails (a full disk) is said in one line after the comparison was printed, the summary JSON goes to
stderr instead, and the exit status is 1.
"""

from __future__ import annotations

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
    progress_bar,
    recorded_config,
    replay,
    write_comparison_rrd,
)


def run_replay(path: str, *, config: str | None = None, info_only: bool = False, export: str | None = None,
               realtime: bool = False, rrd: str | None = None, summary_json: str | None = None) -> int:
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
            files = export_csv(log, export)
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
        cfg = load_config(config) if config else recorded_config(log)
    except ConfigError as exc:
        print(f"groundstation replay: {exc}", file=sys.stderr)
        return 2
    try:
        result = replay(log, cfg, realtime=realtime, progress=progress_bar if sys.stderr.isatty() else None)
    except ValueError as exc:
        print(f"groundstation replay: {exc}", file=sys.stderr)
        return 2
    s = result.summary()
    what = "the recorded configuration" if not config else f"the configuration {config}"
    print(f"replayed {log.path} with {what}: {s['ticks']} ticks over {s['duration_s']:.1f} s of flight "
          f"in {s['wall_s']:.2f} s ({s['speed_x']}x real time), {s['messages']} messages")
    if result.mismatched_ticks:
        print(f"  {result.mismatched_ticks} of {result.compared} ticks sent a setpoint on one side only")
    diffs = ", ".join(f"{f} {result.max_diff[f]:.6g}" for f in FIELDS)
    verdict = ("identical to the recorded commands" if s["max_command_diff"] == 0
               else "the commands differ from the recorded ones")
    print(f"  max |recomputed - recorded|: {diffs}: {verdict}")
    if not log.complete:
        print("  (the log was cut short: the replay covers what was recovered)")
    status = 0
    if rrd:
        try:
            write_comparison_rrd(log, result, rrd)
            print(f"Rerun recording: {rrd} (recorded and replayed setpoints; open it with: rerun {rrd})")
        except (OSError, RuntimeError) as exc:        # rerun's file sink raises RuntimeError
            print(f"groundstation replay: --rrd {rrd}: the Rerun recording could not be written: {exc}",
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
