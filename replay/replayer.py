"""``groundstation replay``: a flight log's inputs through the same pipelines, and what changed.

The recorded configuration (or another, e.g. with retuned gains) builds the fleet shell exactly as
the run did (groundstation/station/fleet.py: same drones, same thrust maps, one agent board,
planners inline: the same plans as the run's worker, groundstation/station/planner_worker.py); the
recorded inputs, read back as the typed messages they were, go through its one entry in their
recorded order, and each tick's setpoint is compared with the recorded one.

Plans go through replay/plan_replay.py: each is solved again and handed over on the tick the run
applied it (a real-time run's worker delivers some a tick or two late). With the recording's own
configuration, a plan the run applied that the re-solve does not reproduce (OSQP's wall-clock time
limit, a late worker) is taken from the log, and the tick named in :attr:`ReplayResult.plan_notes`:
lockstep and real-time logs both replay bit for bit. Every tick whose setpoint still differs is
counted in ``mismatched_ticks`` and the first :data:`MAX_LISTED` are listed with the reason
(:attr:`ReplayResult.differences`): the plan applied on that tick differs, a setpoint on one side
only, or the consequence of an earlier difference.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import re
import time
from collections.abc import Callable
from pathlib import Path

from groundstation.config.station_config import (
    TRAJECTORY_KEYS,
    YAW_KEYS,
    Config,
    TrajectoryConfig,
    parse_config,
    parse_trajectory,
    without_unread_keys,
)
from groundstation.control.vehicle.thrust_map import thrust_map_from_dict
from groundstation.core.pipeline_inputs import (
    GotoRequest,
    LinkChange,
    ObstacleUpdate,
    OperatorRequest,
    PipelineInput,
    PoseSample,
    TelemetrySample,
    Tick,
    TrajectoryRequest,
)
from groundstation.planning.scene.agent_board import AgentBoard
from groundstation.planning.scene.obstacles import Ellipsoid
from groundstation.replay.flight_log import FlightLog
from groundstation.replay.log_schema import INPUTS, RUN_INFO
from groundstation.replay.plan_replay import PlanReplayer
from groundstation.station.fleet import FleetShell

FIELDS = ("roll_deg", "pitch_deg", "yaw_rate_dps", "thrust")


MAX_LISTED = 100
"""At most this many differing ticks are listed with their reason (all are counted)."""


@dataclasses.dataclass
class ReplayResult:
    """How the recomputed setpoints compare with the recorded ones. ``max_diff``: the largest absolute
    difference per field over the ticks where both sides sent a setpoint (degrees, deg/s or thrust
    counts); ``mismatched_ticks``: every compared tick whose setpoint differs in any way, of which
    ``one_sided_ticks`` sent one on one side only; ``max_command_diff`` is 0 exactly when no tick
    differs (infinite when a tick sent a setpoint on one side only)."""

    messages: int
    duration_s: float
    ticks: int = 0
    compared: int = 0
    mismatched_ticks: int = 0
    one_sided_ticks: int = 0
    max_diff: dict[str, float] = dataclasses.field(default_factory=lambda: {f: 0.0 for f in FIELDS})
    recomputed: dict[str, list] = dataclasses.field(default_factory=dict)
    wall_s: float = 0.0
    differences: list[dict] = dataclasses.field(default_factory=list)
    """The first :data:`MAX_LISTED` differing ticks: drone, tick, t, the fields' differences, reason."""
    reasons: dict[str, int] = dataclasses.field(default_factory=dict)
    """How many differing ticks each kind of reason explains."""
    plan_notes: list[dict] = dataclasses.field(default_factory=list)
    """Ticks where the run's plan and the replay's re-solve differ (replay/plan_replay.py PlanNote)."""
    plans_from_log: int = 0
    """Ticks on which the run's recorded plan was applied in place of a re-solve that differed."""
    plans_differing: int = 0
    plans_deferred: int = 0
    """Plans handed over later than the tick after their submit, as the run applied them."""

    @property
    def max_command_diff(self) -> float:
        return math.inf if self.one_sided_ticks else max(self.max_diff.values())

    @property
    def identical(self) -> bool:
        return self.mismatched_ticks == 0

    def summary(self) -> dict:
        return {"max_command_diff": None if math.isinf(self.max_command_diff) else self.max_command_diff,
                "max_diff": self.max_diff, "mismatched_ticks": self.mismatched_ticks,
                "one_sided_ticks": self.one_sided_ticks, "identical": self.identical,
                "messages": self.messages, "duration_s": round(self.duration_s, 3), "ticks": self.ticks,
                "compared_ticks": self.compared, "wall_s": round(self.wall_s, 3),
                "speed_x": round(self.duration_s / self.wall_s, 1) if self.wall_s > 0 else None,
                "reasons": dict(self.reasons), "differences": self.differences,
                "plans_from_log": self.plans_from_log, "plans_differing": self.plans_differing,
                "plans_deferred": self.plans_deferred, "plan_notes": self.plan_notes}


def recorded_config(log: FlightLog) -> Config:
    """The configuration the log recorded (keys its kinds never read, which older logs hold, left
    out: they did not fly)."""
    data = log.run_info["config"]
    if isinstance(data, dict):
        data = without_unread_keys(data)
    return parse_config(data, f"{log.path} (recorded configuration)", name=log.run_info.get("scenario", ""))


def build_fleet(config: Config, log: FlightLog, planner_process: bool = False,
                planner: PlanReplayer | None = None) -> FleetShell:
    """The run's fleet: its pipelines with the recorded thrust maps and planner limit.
    ``planner``: the replay's planner (replay/plan_replay.py); else ``planner_process``: the planners
    in a worker process (the same plans as inline), or inline. The worker is off by default: a replay
    runs its ticks back to back, so the tick after a submit waits for the plan anyway, and one drone
    replays slower that way (measured 9.7x against 16.6x real time)."""
    tmap = thrust_map_from_dict(log.run_info["thrust_map"])
    # each drone's own map (a fleet may mix firmware builds); older logs hold the first drone's only
    per_drone = log.run_info.get("thrust_maps") or {}
    maps = [thrust_map_from_dict(per_drone[d.name]) if isinstance(per_drone, dict) and d.name in per_drone
            else tmap for d in config.drones]
    limit = float(log.run_info.get("planner_time_limit_s", 1.0))
    # no real-time budget here: the worker's reply is awaited however long a plan takes
    return FleetShell(config, maps, scenario=str(log.run_info.get("scenario", "")), planner=planner,
                      planner_process=planner_process, planner_timeout_s=60.0, planner_time_limit_s=limit)


def _vec3_or_none(value) -> tuple[float, float, float] | None:
    """A recorded 3-vector as floats; None when absent. A malformed one is an error naming it."""
    if value is None:
        return None
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise ValueError(f"a recorded IMU vector must be 3 numbers, got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


def _recorded_trajectory(data) -> TrajectoryConfig:
    """A recorded ``set_trajectory``'s trajectory. The recorder writes every field of its
    TrajectoryConfig, the ones its kind does not read and the unset ones (null) too, which the
    parser refuses: only the kind's own keys and the yaw keys, set, are parsed (what was flown)."""
    if isinstance(data, dict) and data.get("kind", "hover") in TRAJECTORY_KEYS:
        own = ("kind", *TRAJECTORY_KEYS[data.get("kind", "hover")], *YAW_KEYS)
        data = {k: v for k, v in data.items() if k in own and v is not None}
    return parse_trajectory(data, "trajectory", str(INPUTS))


def input_message(m: dict) -> PipelineInput | None:
    """One ``/inputs`` message of a flight log as the typed input it recorded
    (replay/recorder.py ``input_fields`` wrote it); None for a kind this version does not know
    (skipped). KeyError, TypeError or ValueError for one the recorder could not have written."""
    kind = m["kind"]
    if kind == "tick":
        return Tick(float(m["t"]))
    if kind == "pose":
        return PoseSample(float(m["t"]), tuple(m["position"]), tuple(m["quaternion"]))
    if kind == "telemetry":
        # the IMU fields are absent from older logs' telemetry (the battery alone)
        return TelemetrySample(float(m["t"]), float(m["battery_v"]),
                               gyro_rad_s=_vec3_or_none(m.get("gyro_rad_s")),
                               accel_mps2=_vec3_or_none(m.get("accel_mps2")))
    if kind == "link":
        return LinkChange(bool(m["up"]))
    if kind == "request":
        return OperatorRequest(str(m["command"]))
    if kind == "goto":
        return GotoRequest(tuple(m["target"]), float(m["speed_mps"]))
    if kind == "trajectory":
        return TrajectoryRequest(_recorded_trajectory(m["trajectory"]))
    if kind == "obstacles":
        return ObstacleUpdate(tuple(Ellipsoid(o["centre"], o["half_axes"]) for o in m["obstacles"]))
    return None


def replay(log: FlightLog, config: Config | None = None, *, realtime: bool = False,
           progress: Callable[[float], None] | None = None, planner_process: bool = False) -> ReplayResult:
    """Feed ``log``'s inputs through fresh pipelines (module docstring). ``config`` None: the recorded
    one, whose plans the run applied are reproduced where a re-solve differs; another configuration
    re-solves every plan (the run's plan timing kept). ``planner_process``: plan in a worker process
    instead, as the run did (no recorded plan timing then)."""
    use_recorded = config is None
    config = config or recorded_config(log)
    names = [d.name for d in config.drones]
    drones = log.run_info["config"].get("drones", [])
    recorded_names = [d.get("name") if isinstance(d, dict) else None
                      for d in (drones if isinstance(drones, list) else [])]
    if names != recorded_names:
        raise ValueError(f"the configuration's drones {names} are not the recorded ones {recorded_names}: "
                         "a replay needs the same drones in the same order")
    started = time.perf_counter()
    planner = None
    if not planner_process:
        limit = log.run_info.get("planner_time_limit_s")
        planner = PlanReplayer(AgentBoard(), {n: log.plans(n) for n in names}, use_recorded=use_recorded,
                               realtime=log.run_info.get("mode") != "lockstep",
                               time_limit_s=float(limit) if isinstance(limit, int | float) else None)
    try:
        fleet = build_fleet(config, log, planner_process, planner)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{log.path}: the recorded thrust map or planner settings cannot be used: "
                         f"{type(exc).__name__}: {exc}") from None
    try:
        result = _replay(log, fleet, names, realtime, progress, started, planner)
    finally:
        fleet.close()
    if planner is not None:
        result.plan_notes = [n.as_dict() for n in planner.notes]
        result.plans_from_log = planner.replaced
        result.plans_differing = planner.differing
        result.plans_deferred = planner.deferred
    return result


def _replay(log: FlightLog, fleet: FleetShell, names: list[str], realtime: bool,
            progress: Callable[[float], None] | None, started: float,
            planner: PlanReplayer | None = None) -> ReplayResult:
    """The clock of a replay: the log's inputs in their order, each through the fleet shell's one
    entry; each tick's setpoint compared with the recorded one, and each difference explained."""
    by_name = {p.name: i for i, p in enumerate(fleet.pipelines)}
    recorded = {n: log.setpoints(n) for n in names}
    plans = planner.recorded if planner is not None else {n: log.plans(n) for n in names}
    first_diff: dict[str, tuple[int, float]] = {}
    index = dict.fromkeys(names, 0)
    ticks = [m for m in log.inputs if m.get("kind") == "tick"]
    try:
        t_end = float(ticks[-1]["t"]) if ticks else 0.0
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{log.path}: the last tick has no time: {type(exc).__name__}: {exc}") from None
    if not math.isfinite(t_end):
        raise ValueError(f"{log.path}: the last tick's time is {t_end}: not a flight to replay")
    result = ReplayResult(messages=log.message_count, duration_s=t_end,
                          recomputed={n: [] for n in names})
    total = len(log.inputs)
    for k, m in enumerate(log.inputs):
        if progress is not None and k % 2000 == 0:
            progress(k / total)
        drone = m.get("drone")
        i = by_name.get(drone) if isinstance(drone, str) else None
        if i is None:
            continue
        p = fleet.pipelines[i]
        try:
            msg = input_message(m)
            if msg is None:
                continue
            if realtime and isinstance(msg, Tick):
                # 1x: wait until the wall clock reaches the tick's time since the replay began
                # (never longer than the whole flight: a nonsense time in a damaged log is no hang)
                delay = msg.t - (time.perf_counter() - started)
                if delay > 0:
                    time.sleep(min(delay, t_end + 1.0))
            if planner is not None and isinstance(msg, Tick):
                planner.tick[p.name] = index[p.name]
            out = fleet.submit(i, msg)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            # a message the recorder could not have written (a damaged or foreign log): named, not a traceback
            raise ValueError(f"{log.path}: input #{m.get('seq')} ({str(m.get('kind'))[:40]} for "
                             f"{p.name}) cannot be replayed: {type(exc).__name__}: {exc}") from None
        if out is None:
            continue
        result.ticks += 1
        mine = None if out.setpoint is None else (out.setpoint.roll_deg, out.setpoint.pitch_deg,
                                                  out.setpoint.yaw_rate_dps, out.setpoint.thrust)
        result.recomputed[p.name].append((out.t, mine))
        i = index[p.name]
        index[p.name] += 1
        if i >= len(recorded[p.name]):
            continue                              # the log ended before this tick's output
        theirs = recorded[p.name][i]
        result.compared += 1
        diffs: dict[str, float] | None = None
        if (mine is None) != (theirs is None):
            result.one_sided_ticks += 1
            diffs = {}
        elif mine is not None:
            for f, a, b in zip(FIELDS, mine, theirs, strict=True):
                d = abs(float(a) - float(b))
                if d > result.max_diff[f]:
                    result.max_diff[f] = d
                both_nan = isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)
                if not both_nan and (d != 0.0 or a != b):     # NaN on one side only counts too
                    diffs = diffs or {}
                    diffs[f] = d if math.isfinite(d) else None
        if diffs is not None:
            rec_plan = plans[p.name][i] if i < len(plans[p.name]) else None
            reason = _difference_reason(mine, theirs, out.plan, rec_plan, first_diff.get(p.name))
            result.mismatched_ticks += 1
            kind = reason.split(":")[0]
            result.reasons[kind] = result.reasons.get(kind, 0) + 1
            if len(result.differences) < MAX_LISTED:
                result.differences.append({"drone": p.name, "tick": i, "t": out.t, "fields": diffs,
                                           "reason": reason})
            first_diff.setdefault(p.name, (i, out.t))
    result.wall_s = time.perf_counter() - started
    if progress is not None:
        progress(1.0)
    return result


def _difference_reason(mine, theirs, plan, recorded_plan: dict | None,
                       earlier: tuple[int, float] | None) -> str:
    """Why a tick's setpoint differs from the recorded one (the text before the first colon is its
    kind, counted in ``ReplayResult.reasons``)."""
    if (mine is None) != (theirs is None):
        side = "the replay" if mine is not None else "the run"
        what = f"a setpoint on one side only: only {side} sent one"
        return what if earlier is None else f"{what} (after the difference at tick {earlier[0]})"
    if (plan is None) != (recorded_plan is None):
        applied = "the run" if recorded_plan is not None else "the replay"
        return f"plan timing: only {applied} applied a plan on this tick"
    if plan is not None and recorded_plan is not None:
        rec = recorded_plan.get("command")
        own = [float(x) for x in plan.command]
        if rec != own:
            return f"plan: the plan applied differs (recorded u = {rec}, replayed u = {own})"
    if earlier is not None:
        return f"follows: from the difference at tick {earlier[0]} (t = {earlier[1]:.3f} s)"
    return ("unexplained: the same inputs and the same plan gave another setpoint (please report it "
            "with the log)")


def info(log: FlightLog) -> str:
    """``replay --info``: the channels with counts, durations and the largest gap."""
    ri = log.run_info
    lines = [f"{log.path}: {ri.get('mode')} run of '{ri.get('scenario')}', groundstation "
             f"{ri.get('package_version')}, schema v{ri.get('schema_version')}, started "
             f"{ri.get('started_utc')}; {'complete' if log.complete else 'RECOVERED'}"]
    ticks = [m.get("t") for m in log.inputs if m.get("kind") == "tick"]
    ticks = [t for t in ticks if isinstance(t, int | float) and math.isfinite(t)]
    first, last = log.channels.get(RUN_INFO), log.last_log_ns
    written = (last - first.first_ns) / 1e9 if first and first.first_ns is not None and last else 0.0
    if ticks:
        drones = len({m.get("drone") for m in log.inputs if m.get("kind") == "tick"})
        lines.append(f"flight: {len(ticks)} ticks of {drones} drone(s), t = {min(ticks):.2f} .. "
                     f"{max(ticks):.2f} s on the pipeline's clock ({max(ticks) - min(ticks):.1f} s flown); "
                     f"written over {written:.1f} s of wall time ({ri.get('mode')}: the columns below "
                     "are wall time)")
    lines.append(f"{'channel':28s} {'schema':34s} {'messages':>9s} {'wall s':>11s} {'max gap s':>10s}")
    for topic in sorted(log.channels):
        c = log.channels[topic]
        span = (c.last_ns - c.first_ns) / 1e9 if c.first_ns is not None and c.last_ns is not None else 0.0
        lines.append(f"{topic:28s} {c.schema:34s} {c.messages:9d} {span:11.2f} {c.max_gap_ns / 1e9:10.3f}")
    lines += [f"note: {n}" for n in log.notes]
    return "\n".join(lines)


def _flatten(prefix: str, value, out: dict) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else k, v, out)
    elif isinstance(value, list) and all(not isinstance(v, dict | list) for v in value):
        for i, v in enumerate(value):
            out[f"{prefix}[{i}]"] = v
    else:
        out[prefix] = value if not isinstance(value, list) else repr(value)


class ExportError(ValueError):
    """An export that would replace files: nothing was written."""


_UNSAFE_NAME = re.compile(r"[^A-Za-z0-9_.-]")
MAX_NAME = 120
"""A CSV's name at most this long (before ``.csv``): a log's topic names are not ours to trust."""


def export_names(log: FlightLog) -> dict[str, str]:
    """The CSV file name for each exported channel (``/cf1/setpoint`` → ``cf1_setpoint.csv``): what a
    topic has beyond letters, digits, ``_.-`` becomes ``_``; two topics that come out the same get
    ``-2``, ``-3``; so no name leaves the directory and no channel overwrites another."""
    names: dict[str, str] = {}
    taken: set[str] = set()
    for topic in sorted({*log.messages, INPUTS, "/run_info"}):
        stem = _UNSAFE_NAME.sub("_", topic.strip("/").replace("/", "_"))[:MAX_NAME].lstrip(".") or "channel"
        name, k = f"{stem}.csv", 1
        while name.lower() in taken:
            k += 1
            name = f"{stem}-{k}.csv"
        taken.add(name.lower())
        names[topic] = name
    return names


def export_csv(log: FlightLog, directory: str | Path,
               progress: Callable[[int, int], None] | None = None) -> list[Path]:
    """One CSV per channel (:func:`export_names`), JSON fields flattened (``setpoint[0]``,
    ``pose.position.x``), the MCAP log time in ``log_time_ns``. ``directory`` is created if missing
    (its parent must exist); a file there that the export would write is never replaced: ExportError
    before anything is written (an earlier export, or someone else's file of the same name)."""
    d = Path(directory)
    if d.exists() and not d.is_dir():
        raise ExportError(f"{d} is a file, not a directory: give a directory for the CSV files")
    names = export_names(log)
    existing = sorted(n for n in names.values() if (d / n).exists())
    if existing:
        more = f" and {len(existing) - 1} more of the files it would write" if len(existing) > 1 else ""
        raise ExportError(f"{d} already holds {existing[0]}{more}: export into an empty or new directory "
                          "(nothing was written)")
    d.mkdir(exist_ok=True)
    written = []
    topics = {topic: log.decoded(topic) for topic in log.messages}
    stamps = log.input_log_ns if len(log.input_log_ns) == len(log.inputs) else [None] * len(log.inputs)
    topics[INPUTS] = list(zip(stamps, log.inputs, strict=True))
    info_stats = log.channels.get("/run_info")
    topics["/run_info"] = [(info_stats.first_ns if info_stats else None, log.run_info)]
    total = sum(len(rows) for rows in topics.values())
    done = 0
    for topic, rows in sorted(topics.items()):
        if progress is not None:
            progress(done, total)
        done += len(rows)
        flat = []
        for log_ns, m in rows:
            row: dict = {"log_time_ns": log_ns}
            _flatten("", m, row)
            flat.append(row)
        columns: list[str] = []
        filled: set[str] = set()
        for row in flat:
            for k, v in row.items():
                if k not in columns:
                    columns.append(k)
                if v is not None and v != "":
                    filled.add(k)
        # a column no row fills (a null member, or one written as a list elsewhere: ``reference``
        # beside ``reference[0]``) is left out; DictWriter drops the rows' keys for it
        columns = [c for c in columns if c in filled]
        path = d / names[topic]
        with open(path, "x", newline="") as f:     # "x": never over a file that appeared meanwhile
            w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
            w.writeheader()
            w.writerows(flat)
        written.append(path)
    return written


def write_comparison_rrd(log: FlightLog, result: ReplayResult, path: str | Path | None,
                         mode: str = "save") -> str:
    """A Rerun recording with the recorded and the recomputed setpoints side by side, per drone, on
    the ``sim_time`` timeline (the pipeline clock): ``/cf1/recorded/thrust`` next to
    ``/cf1/replayed/thrust``. ``mode``: ``save`` to ``path``, ``spawn`` a viewer (saved to
    ``path`` instead when no viewer is installed), ``serve`` a web viewer on 127.0.0.1."""
    import shutil

    import numpy as np
    import rerun as rr

    rec = rr.RecordingStream("groundstation-replay")
    used = mode
    if mode == "spawn" and shutil.which("rerun") is not None:
        rec.spawn()
    elif mode == "serve":
        rr.serve_web_viewer(open_browser=False, connect_to=rec.serve_grpc())
    elif mode in ("save", "spawn"):
        if path is None:
            raise OSError("no Rerun viewer to spawn (rerun not on PATH) and no --rrd path to save to")
        rec.save(str(path))
        used = "save"
    else:
        raise ValueError(f"rerun mode {mode!r}: expected spawn, serve or save")
    for name, rows in result.recomputed.items():
        for side, data in (("recorded", [(m["t"], m.get("setpoint")) for m in log.outputs(name)]),
                           ("replayed", rows)):
            pts = [(t, sp) for t, sp in data if sp is not None]
            if not pts:
                continue
            times = np.array([t for t, _ in pts])
            values = np.array([sp for _, sp in pts], float)
            for j, f in enumerate(FIELDS):
                rec.send_columns(f"/{name}/{side}/{f}",
                                 indexes=[rr.TimeColumn("sim_time", duration=times)],
                                 columns=rr.Scalars.columns(scalars=values[:, j]))
    rec.flush()
    rec.disconnect()
    return used
