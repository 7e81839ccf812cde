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
import queue
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from groundstation.config import Config
from groundstation.lockstep_sim import StepView
from planning.obstacles import CRAZYFLIE_HALF_SIZE_M

_log = logging.getLogger(__name__)
LOG_EVERY_TICKS = 2
"""Log every second control tick (50 Hz): smooth to scrub, a tenth of the file of 100 Hz logging
with every series."""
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
        if output == "save":
            if self.path is None:
                raise ValueError("rerun output 'save' needs a path")
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(str(self.path), default_blueprint=self.blueprint())
        elif output == "spawn":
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
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._static()
        self._thread = threading.Thread(target=self._run, name="rerun-view", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------------------ layout
    def blueprint(self) -> rrb.Blueprint:
        series = [rrb.TimeSeriesView(origin=f"/{n}/plots", name=f"{n}") for n in self.names[:4]]
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.Spatial3DView(origin="/world", name="world"),
                    rrb.TextLogView(origin="/log", name="events"),
                    row_shares=[3, 1],
                ),
                rrb.Vertical(*series, rrb.TimeSeriesView(origin="/loop", name="loop timing")),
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
        for i, n in enumerate(self.names):
            c = _COLOURS[i % len(_COLOURS)]
            for axis in ("x", "y", "z"):
                rec.log(
                    f"/{n}/plots/position/{axis}", rr.SeriesLines(colors=[c], names=[f"{axis}"]), static=True
                )
                rec.log(
                    f"/{n}/plots/reference/{axis}",
                    rr.SeriesLines(colors=[(160, 160, 160)], names=[f"{axis} ref"]),
                    static=True,
                )

    # ------------------------------------------------------------------------------ feeding
    def observe(self, view: StepView) -> None:
        """Called by the loop after each tick: copy and enqueue (drops when full, never blocks)."""
        k = round(view.t * self.config.station.control_rate_hz)
        transitions = [tr for o in view.outputs for tr in o.transitions]
        if k % LOG_EVERY_TICKS and not transitions:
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
            )
            for i, o in enumerate(view.outputs)
        )
        try:
            self._queue.put_nowait(_Frame(view.t, view.positions.copy(), view.quaternions.copy(), rows))
        except queue.Full:
            self.dropped += 1

    def log_loop(self, t: float, tick_ms: Sequence[float]) -> None:
        try:
            self._queue.put_nowait(("loop", t, tuple(tick_ms)))
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        trails: dict[str, list] = {n: [] for n in self.names}
        while True:
            item = self._queue.get()
            if item is None:
                break
            try:
                if isinstance(item, tuple) and item[0] == "loop":
                    _, t, ms = item
                    self.rec.set_time("sim_time", duration=t)
                    for n, v in zip(self.names, ms, strict=False):
                        self.rec.log(f"/loop/{n}", rr.Scalars([v]))
                    continue
                self._log_frame(item, trails)
                self.logged += 1
            except Exception as exc:  # the view must never take the run down
                _log.warning("rerun view: %s: %s", type(exc).__name__, exc)

    def _log_frame(self, f: _Frame, trails: dict[str, list]) -> None:
        rec = self.rec
        rec.set_time("sim_time", duration=f.t)
        for i, n in enumerate(self.names):
            state, ref, _est, vel, thrust, sp, sliding, plan, battery, link, transitions = f.rows[i]
            p, q = f.positions[i], f.quaternions[i]
            colour = _COLOURS[i % len(_COLOURS)]
            rec.log(
                f"/world/{n}",
                rr.Transform3D(translation=p, quaternion=rr.Quaternion(xyzw=[q[1], q[2], q[3], q[0]])),
            )
            rec.log(
                f"/world/{n}/body",
                rr.Points3D(
                    [[0.0, 0.0, 0.0]], radii=CRAZYFLIE_HALF_SIZE_M, colors=[colour], labels=[f"{n} {state}"]
                ),
            )
            rec.log(
                f"/world/{n}/axes",
                rr.Arrows3D(vectors=np.eye(3) * 0.1, colors=[(255, 0, 0), (0, 255, 0), (0, 0, 255)]),
            )
            trail = trails[n]
            trail.append(p.copy())
            if len(trail) > 500:
                del trail[: len(trail) - 500]
            if len(trail) > 1:
                rec.log(
                    f"/world/trails/{n}", rr.LineStrips3D([np.asarray(trail)], colors=[colour], radii=0.003)
                )
            if ref is not None:
                rec.log(f"/world/references/{n}", rr.Points3D([ref], radii=0.012, colors=[(160, 160, 160)]))
            if plan is not None:
                rec.log(f"/world/plans/{n}", rr.LineStrips3D([plan], colors=[colour], radii=0.004))
            for axis, k in (("x", 0), ("y", 1), ("z", 2)):
                rec.log(f"/{n}/plots/position/{axis}", rr.Scalars([float(p[k])]))
                if ref is not None:
                    rec.log(f"/{n}/plots/reference/{axis}", rr.Scalars([float(ref[k])]))
                if vel is not None:
                    rec.log(f"/{n}/plots/velocity/{axis}", rr.Scalars([float(vel[k])]))
                rec.log(f"/{n}/plots/sliding/{axis}", rr.Scalars([float(sliding[k])]))
            if ref is not None:
                rec.log(f"/{n}/plots/error", rr.Scalars([float(np.linalg.norm(np.asarray(ref) - p))]))
            rec.log(f"/{n}/plots/thrust_n", rr.Scalars([float(thrust)]))
            if sp is not None:
                rec.log(f"/{n}/plots/roll_cmd_deg", rr.Scalars([float(sp[0])]))
                rec.log(f"/{n}/plots/pitch_cmd_deg", rr.Scalars([float(sp[1])]))
                rec.log(f"/{n}/plots/pwm", rr.Scalars([float(sp[2])]))
            rec.log(f"/{n}/health/battery_v", rr.Scalars([float(battery)]))
            rec.log(f"/{n}/health/link_up", rr.Scalars([1.0 if link else 0.0]))
            for tr in transitions:
                level = rr.TextLogLevel.WARN if tr.failsafe else rr.TextLogLevel.INFO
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
