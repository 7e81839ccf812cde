"""The Rerun view of a run: per drone its pose with axes, trail, reference, the MPC's predicted path
and uncertainty sphere, the obstacles and the geofence; time series of position vs reference,
velocity, thrust and PWM, commanded roll and pitch, sliding variables, battery, link and mocap
health, loop timing; a text log of state transitions and failsafes; a default blueprint.

Off the control path: :meth:`RunView.observe` only copies what it needs into a bounded queue (it
drops, never blocks, when the queue is full); a thread does the Rerun calls. Time is on the
``sim_time`` timeline (seconds of the run's clock), never the wall clock alone.

Outputs: ``save`` (a ``.rrd`` file, the headless default), ``spawn`` (a local viewer), ``connect``
(a running viewer's gRPC URL) or ``serve`` (the web viewer on 127.0.0.1).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from groundstation.config.station_config import Config
from groundstation.control.math import quaternion as quat
from groundstation.planning.scene.obstacles import CRAZYFLIE_HALF_SIZE_M
from groundstation.station.fleet import StepView

_log = logging.getLogger(__name__)
LOG_EVERY_TICKS = 2
"""Time series at every second control tick (50 Hz), sent in batches of columns."""
SPATIAL_EVERY_TICKS = 10
"""The 3-D scene (poses, trails, references) at 10 Hz: enough to scrub through a flight."""
FLUSH_ROWS = 2000
"""Send the batched time series every this many rows (about 1 s of a 1-drone run)."""
_COLOURS = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
]


_AXIS_COLOURS = {"x": (214, 39, 40), "y": (44, 160, 44), "z": (31, 119, 180)}


def _lighter(colour: tuple[int, int, int]) -> tuple[int, int, int]:
    return tuple(int(c + (255 - c) * 0.55) for c in colour)  # type: ignore[return-value]


_NAMED_SERIES = (
    ("plots/roll_deg", (214, 39, 40), "roll measured"),
    ("plots/pitch_deg", (31, 119, 180), "pitch measured"),
    ("plots/roll_cmd_deg", _lighter((214, 39, 40)), "roll commanded"),
    ("plots/pitch_cmd_deg", _lighter((31, 119, 180)), "pitch commanded"),
    ("plots/error", (148, 103, 189), "|reference - position| [m]"),
    ("plots/thrust_n", (255, 127, 14), "thrust [N]"),
    ("plots/pwm", (255, 127, 14), "thrust command (PWM)"),
    ("health/battery_v", (44, 160, 44), "battery [V]"),
    ("health/link_up", (31, 119, 180), "link up (1)"),
    ("health/mocap_age_ms", (214, 39, 40), "mocap pose age [ms]"),
)
"""(entity under /<drone>/, colour, legend name) of the other series."""


@dataclass(frozen=True)
class _Frame:
    t: float
    positions: np.ndarray
    quaternions: np.ndarray
    rows: tuple


class RunView:
    """One Rerun recording of a run (module docstring). ``close()`` flushes and ends it."""

    def __init__(
        self,
        config: Config,
        output: str = "save",
        path: str | Path | None = None,
        url: str | None = None,
        application_id: str = "crazyflie-groundstation",
        queue_size: int = 4096,
    ) -> None:
        self.config = config
        self.names = [d.name for d in config.drones]
        self.rec = rr.RecordingStream(application_id=application_id)
        self.path = Path(path) if path else None
        self.saved_path: Path | None = None
        """The ``.rrd`` file this view writes (``save``, or ``spawn`` without a viewer), else None."""
        if output == "save":
            if self.path is None:
                raise ValueError("rerun output 'save' needs a path")
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(str(self.path), default_blueprint=self.blueprint())
            self.saved_path = self.path
        elif output == "spawn":
            import shutil

            if shutil.which("rerun") is None:
                # no viewer binary on PATH (a headless machine): keep the recording instead
                self.path = self.path or Path("runs/latest.rrd")
                _log.warning("no Rerun viewer to spawn (rerun not on PATH); saving %s instead", self.path)
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self.rec.save(str(self.path), default_blueprint=self.blueprint())
                self.saved_path = self.path
            else:
                self.rec.spawn(default_blueprint=self.blueprint())
        elif output == "connect":
            self.rec.connect_grpc(
                url or "rerun+http://127.0.0.1:9876/proxy", default_blueprint=self.blueprint()
            )
        elif output == "serve":
            uri = self.rec.serve_grpc(default_blueprint=self.blueprint())
            rr.serve_web_viewer(open_browser=False, connect_to=uri)
            _log.info("Rerun web viewer on http://127.0.0.1:9090 (gRPC %s)", uri)
        else:
            raise ValueError(f"rerun output must be save, spawn, connect or serve, got {output!r}")
        self.dropped = 0
        self.logged = 0
        self._columns: dict[str, tuple[list, list]] = {}
        self._pending_rows = 0
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._static()
        self._thread = threading.Thread(target=self._run, name="rerun-view", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------------------ layout
    def blueprint(self) -> rrb.Blueprint:
        def drone_tab(n: str) -> rrb.Vertical:
            plots = f"/{n}/plots"
            return rrb.Vertical(
                rrb.TimeSeriesView(
                    name=f"{n} position vs reference [m]",
                    origin=plots,
                    contents=[f"+ {plots}/position/**", f"+ {plots}/reference/**"],
                ),
                rrb.TimeSeriesView(
                    name=f"{n} roll, pitch: measured and commanded [deg]",
                    origin=plots,
                    contents=[
                        f"+ {plots}/roll_deg",
                        f"+ {plots}/pitch_deg",
                        f"+ {plots}/roll_cmd_deg",
                        f"+ {plots}/pitch_cmd_deg",
                    ],
                ),
                rrb.TimeSeriesView(
                    name=f"{n} tracking error [m], sliding variables",
                    origin=plots,
                    contents=[f"+ {plots}/error", f"+ {plots}/sliding/**"],
                ),
                rrb.TimeSeriesView(
                    name=f"{n} thrust command (PWM)", origin=plots, contents=[f"+ {plots}/pwm"]
                ),
                rrb.TimeSeriesView(name=f"{n} battery, link, mocap age", origin=f"/{n}/health"),
                name=n,
            )

        tabs = [drone_tab(n) for n in self.names[:8]]
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.Spatial3DView(origin="/world", name="world"),
                    rrb.TextLogView(origin="/log", name="events"),
                    row_shares=[3, 1],
                ),
                rrb.Vertical(
                    rrb.Tabs(*tabs),
                    rrb.TimeSeriesView(origin="/loop", name="loop: tick compute [ms]"),
                    row_shares=[4, 1],
                ),
                column_shares=[3, 2],
            ),
            collapse_panels=True,
        )

    def _static(self) -> None:
        rec, cfg = self.rec, self.config
        rec.log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        lo, hi = np.asarray(cfg.safety.geofence_lower), np.asarray(cfg.safety.geofence_upper)
        rec.log(
            "/world/geofence",
            rr.Boxes3D(centers=[(lo + hi) / 2], half_sizes=[(hi - lo) / 2], colors=[(120, 120, 120, 60)]),
            static=True,
        )
        for k, e in enumerate(cfg.obstacles):
            rec.log(
                f"/world/obstacles/{k}",
                rr.Ellipsoids3D(
                    centers=[e.centre],
                    half_sizes=[e.half_axes],
                    colors=[(200, 60, 60, 110)],
                    fill_mode="solid",
                ),
                static=True,
            )
        for n in self.names:
            # each axis its own colour (x red, y green, z blue, as Rerun draws the axes), the
            # reference in the same colour, lighter and thinner, each with its legend entry
            for axis, colour in _AXIS_COLOURS.items():
                rec.log(f"/{n}/plots/position/{axis}",
                        rr.SeriesLines(colors=[colour], names=[f"{axis} measured"], widths=[2.0]),
                        static=True)
                rec.log(f"/{n}/plots/reference/{axis}",
                        rr.SeriesLines(colors=[_lighter(colour)], names=[f"{axis} reference"], widths=[1.0]),
                        static=True)
                rec.log(f"/{n}/plots/velocity/{axis}",
                        rr.SeriesLines(colors=[colour], names=[f"v{axis} estimated"]), static=True)
                rec.log(f"/{n}/plots/sliding/{axis}",
                        rr.SeriesLines(colors=[colour], names=[f"s{axis} sliding variable"]), static=True)
            for entity, colour, label in _NAMED_SERIES:
                rec.log(f"/{n}/{entity}", rr.SeriesLines(colors=[colour], names=[label]), static=True)

    # ------------------------------------------------------------------------------ feeding
    def observe(self, view: StepView) -> None:
        """Called by the loop after each tick: copy and enqueue (drops when full, never blocks)."""
        k = round(view.t * self.config.station.control_rate_hz)
        transitions = [tr for o in view.outputs for tr in o.transitions]
        # a plan is applied on one tick in ten (the tick after its submit, staggered per drone):
        # that tick is kept whatever its parity, or a drone whose plans land on odd ticks shows none
        if k % LOG_EVERY_TICKS and not transitions and all(o.plan is None for o in view.outputs):
            return
        rows = tuple(
            (
                o.state.value,
                o.reference,
                o.estimate,
                o.velocity,
                o.thrust_n,
                None
                if o.setpoint is None
                else (o.setpoint.roll_deg, o.setpoint.pitch_deg, o.setpoint.thrust),
                o.sliding,
                None if o.plan is None else np.asarray(o.plan.predicted)[:, 0:3].copy(),
                view.battery_v[i],
                view.link_up[i],
                tuple(o.transitions),
                view.tick_ms[i] if view.tick_ms else None,
                view.mocap_age_s[i] if view.mocap_age_s else None,
            )
            for i, o in enumerate(view.outputs)
        )
        try:
            self._queue.put_nowait(_Frame(view.t, view.positions.copy(), view.quaternions.copy(), rows))
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        trails: dict[str, list] = {n: [] for n in self.names}
        while True:
            item = self._queue.get()
            if item is None:
                break
            try:
                self._log_frame(item, trails)
                self.logged += 1
                if self._pending_rows >= FLUSH_ROWS:
                    self._flush_scalars()
            except Exception as exc:  # the view must never take the run down
                _log.warning("rerun view: %s: %s", type(exc).__name__, exc)
        try:
            self._flush_scalars()
        except Exception as exc:
            _log.warning("rerun view: %s: %s", type(exc).__name__, exc)

    # time series go out as columns, one call per entity per batch: the per-call cost of
    # ``log`` (about 20 µs of Python each) for ~30 series × 50 Hz × N drones would otherwise hold
    # the interpreter lock for a good part of every control period
    def _scalar(self, entity: str, t: float, value: float) -> None:
        column = self._columns.get(entity)
        if column is None:
            column = self._columns[entity] = ([], [])
        column[0].append(t)
        column[1].append(value)
        self._pending_rows += 1

    def _flush_scalars(self) -> None:
        for entity, (times, values) in self._columns.items():
            if times:
                self.rec.send_columns(
                    entity,
                    indexes=[rr.TimeColumn("sim_time", duration=np.asarray(times))],
                    columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=float)),
                )
                times.clear()
                values.clear()
        self._pending_rows = 0

    def _log_frame(self, f: _Frame, trails: dict[str, list]) -> None:
        rec = self.rec
        k = round(f.t * self.config.station.control_rate_hz)
        spatial = k % SPATIAL_EVERY_TICKS == 0
        if spatial:
            rec.set_time("sim_time", duration=f.t)
        for i, n in enumerate(self.names):
            state, ref, _est, vel, thrust, sp, sliding, plan, battery, link, transitions, tick_ms, age = (
                f.rows[i]
            )
            p, q = f.positions[i], f.quaternions[i]
            colour = _COLOURS[i % len(_COLOURS)]
            if spatial:
                rec.log(
                    f"/world/{n}",
                    rr.Transform3D(translation=p, quaternion=rr.Quaternion(xyzw=[q[1], q[2], q[3], q[0]])),
                )
                rec.log(
                    f"/world/{n}/body",
                    rr.Points3D(
                        [[0.0, 0.0, 0.0]],
                        radii=CRAZYFLIE_HALF_SIZE_M,
                        colors=[colour],
                        labels=[f"{n} {state}"],
                    ),
                )
                trail = trails[n]
                trail.append(p.copy())
                if len(trail) > 300:
                    del trail[: len(trail) - 300]
                if len(trail) > 1:
                    rec.log(
                        f"/world/trails/{n}",
                        rr.LineStrips3D([np.asarray(trail)], colors=[colour], radii=0.003),
                    )
                if ref is not None:
                    rec.log(
                        f"/world/references/{n}", rr.Points3D([ref], radii=0.012, colors=[(160, 160, 160)])
                    )
            if plan is not None:
                rec.set_time("sim_time", duration=f.t)
                rec.log(f"/world/plans/{n}", rr.LineStrips3D([plan], colors=[colour], radii=0.004))
            t = f.t
            for axis, j in (("x", 0), ("y", 1), ("z", 2)):
                self._scalar(f"/{n}/plots/position/{axis}", t, float(p[j]))
                if ref is not None:
                    self._scalar(f"/{n}/plots/reference/{axis}", t, float(ref[j]))
                if vel is not None:
                    self._scalar(f"/{n}/plots/velocity/{axis}", t, float(vel[j]))
                self._scalar(f"/{n}/plots/sliding/{axis}", t, float(sliding[j]))
            if ref is not None:
                self._scalar(f"/{n}/plots/error", t, float(np.linalg.norm(np.asarray(ref) - p)))
            self._scalar(f"/{n}/plots/thrust_n", t, float(thrust))
            if sp is not None:
                self._scalar(f"/{n}/plots/roll_cmd_deg", t, float(sp[0]))
                self._scalar(f"/{n}/plots/pitch_cmd_deg", t, float(sp[1]))
                self._scalar(f"/{n}/plots/pwm", t, float(sp[2]))
            if math.isfinite(battery):
                self._scalar(f"/{n}/health/battery_v", t, float(battery))
            self._scalar(f"/{n}/health/link_up", t, 1.0 if link else 0.0)
            if age is not None and math.isfinite(age):
                self._scalar(f"/{n}/health/mocap_age_ms", t, 1e3 * float(age))
            if tick_ms is not None:
                self._scalar(f"/loop/{n}/tick_ms", t, float(tick_ms))
            # measured roll and pitch (ZYX Euler of the pose) beside the commanded ones
            roll, pitch, _ = quat.to_euler_zyx(np.asarray(q))
            self._scalar(f"/{n}/plots/roll_deg", t, math.degrees(float(roll)))
            self._scalar(f"/{n}/plots/pitch_deg", t, math.degrees(float(pitch)))
            for tr in transitions:
                level = rr.TextLogLevel.WARN if tr.failsafe else rr.TextLogLevel.INFO
                rec.set_time("sim_time", duration=tr.t)
                rec.log(
                    "/log",
                    rr.TextLog(
                        f"{tr.t:7.2f} s {tr.drone}: {tr.old.value} → {tr.new.value}: {tr.reason}", level=level
                    ),
                )

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=60.0)
        self.rec.flush()
        self.rec.disconnect()
