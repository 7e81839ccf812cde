"""What a run leaves behind for a person and for a script: the per-drone summary table and its JSON.

JSON (``--summary-json PATH``), documented in the README::

    {"scenario": str, "mode": "lockstep" | "realtime", "duration_s": float, "collisions": int,
     "drones": {NAME: {"rmse_m", "max_error_m", "min_clearance_obstacle_m", "min_clearance_drone_m",
                       "final_state", "failsafes": [..], "time_in_state_s": {state: s},
                       "tick_p50_ms", "tick_p99_ms", "tick_max_ms", "deadline_misses",
                       "mocap_rate_hz", "radio_loss", "planner_fallbacks", "tick_errors", "setpoints"}},
     "events": [{"t", "drone", "from", "to", "reason", "failsafe"}]}

In real time also ``"ended_by"``: null, or ``{"what": "backend" | "radio" | "mocap", "t", "reason"}``
when the session ended because what it flies through died (groundstation/station/realtime_service.py
``SessionWatch``); ``"planner_worker": {"error"}`` when the planner worker died (the pipelines then
planned inline); in ``sim`` ``"backend": {"error", ...}`` (the simulated back end's death or failure).

Tracking error is |position − reference| over the mission phase [m] (the simulated truth in
simulation, the mocap pose on hardware). Clearance to an obstacle is the distance from the
drone's centre to the ellipsoid's surface less the drone's half size l; to another drone, the
centre distance less 2 l. A collision is a contact event: a clearance going negative (counted once
per contact, per pair).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from groundstation.core.flight_state import Transition
from groundstation.planning.scene.obstacles import CRAZYFLIE_HALF_SIZE_M, Ellipsoid, ellipsoid_distance
from groundstation.station.recent_samples import RecentSamples


@dataclass
class DroneRecord:
    """One drone's run, accumulated per tick by the fleet shell (groundstation/station/fleet.py)."""

    name: str
    errors: RecentSamples = field(default_factory=RecentSamples)
    """Tracking error [m] per mission tick."""
    tick_s: RecentSamples = field(default_factory=RecentSamples)
    """Pipeline compute time [s] per tick."""
    min_clearance_obstacle: float = math.inf
    min_clearance_drone: float = math.inf
    deadline_misses: int = 0
    poses: int = 0
    setpoints_sent: int = 0
    setpoints_lost: int = 0
    final_state: str = ""
    failsafes: list[str] = field(default_factory=list)
    time_in_state: dict[str, float] = field(default_factory=dict)
    planner_fallbacks: int = 0
    tick_errors: int = 0
    contacts_obstacle: int = 0
    _touching: set = field(default_factory=set)

    def finish(self, pipeline) -> None:
        """Take the end-of-run state from a drone's pipeline (its state machine and counters)."""
        self.final_state = pipeline.state.value
        self.failsafes = list(pipeline.fsm.failsafes)
        self.time_in_state = dict(pipeline.fsm.time_in_state)
        self.planner_fallbacks = pipeline.counters.plan_fallbacks
        self.tick_errors = pipeline.counters.tick_errors

    def summary(self, duration_s: float) -> dict:
        e = self.errors
        t = self.tick_s.values() * 1e3
        sent = self.setpoints_sent + self.setpoints_lost
        return {
            "rmse_m": round(e.rms, 4) if e.count else None,
            "max_error_m": round(e.max, 4) if e.count else None,
            "min_clearance_obstacle_m": _finite(self.min_clearance_obstacle),
            "min_clearance_drone_m": _finite(self.min_clearance_drone),
            "final_state": self.final_state,
            "failsafes": list(self.failsafes),
            "time_in_state_s": {k: round(v, 2) for k, v in self.time_in_state.items()},
            "tick_p50_ms": round(float(np.median(t)), 3) if t.size else None,
            "tick_p99_ms": round(float(np.percentile(t, 99)), 3) if t.size else None,
            "tick_max_ms": round(self.tick_s.max * 1e3, 3) if t.size else None,
            "deadline_misses": self.deadline_misses,
            "mocap_rate_hz": round(self.poses / duration_s, 1) if duration_s > 0 else 0.0,
            "radio_loss": round(self.setpoints_lost / sent, 4) if sent else 0.0,
            "planner_fallbacks": self.planner_fallbacks,
            "tick_errors": self.tick_errors,
            "setpoints": self.setpoints_sent,
        }


def _finite(x: float) -> float | None:
    return round(float(x), 4) if math.isfinite(x) else None


class ClearanceTracker:
    """Minimum clearances and contact events from the drones' positions each tick.

    :meth:`update` only buffers the tick (the control loop calls it); every ``flush_every`` ticks,
    and when :attr:`collisions` or a record's clearance is read after :meth:`flush`, the buffered
    ticks are measured at once, vectorised (the exact distance to an ellipsoid is an iteration:
    once per point per tick it cost the real-time loop milliseconds near an obstacle)."""

    def __init__(
        self,
        records: Sequence[DroneRecord],
        obstacles: Sequence[Ellipsoid],
        half_size_m: float = CRAZYFLIE_HALF_SIZE_M,
        flush_every: int = 100,
    ) -> None:
        self.records = list(records)
        self.obstacles = tuple(obstacles)
        self._reach = [float(np.max(e.half_axes)) for e in self.obstacles]
        self.l = half_size_m
        self.flush_every = int(flush_every)
        self._collisions = 0
        self._pairs_touching: set[tuple[int, int]] = set()
        self._positions: list[np.ndarray] = []
        self._airborne: list[np.ndarray] = []

    @property
    def collisions(self) -> int:
        """Contact events so far (a drone touching an obstacle or another drone), all ticks measured."""
        self.flush()
        return self._collisions

    def set_obstacles(self, obstacles: Sequence[Ellipsoid]) -> None:
        """The obstacles from now on (an API ``add_obstacle`` or ``remove_obstacle``): the ticks so
        far are measured against the old ones first."""
        obstacles = tuple(obstacles)
        if obstacles is self.obstacles:
            return
        self.flush()
        self.obstacles = obstacles
        self._reach = [float(np.max(e.half_axes)) for e in self.obstacles]
        for rec in self.records:
            # a contact continues only with the same obstacle object
            rec._touching = {k for k in rec._touching if k[0] != "o"}

    def update(self, positions: np.ndarray, airborne: Sequence[bool]) -> None:
        self._positions.append(np.array(positions, float, copy=True))
        self._airborne.append(np.array(airborne, bool))
        if len(self._positions) >= self.flush_every:
            self.flush()

    @staticmethod
    def _new_contacts(clearance: np.ndarray, touching: bool) -> tuple[int, bool]:
        """Contacts that begin in ``clearance`` (in tick order) given whether the first tick
        continues one; and whether the last tick is in contact."""
        neg = clearance < 0.0
        before = np.concatenate(([touching], neg[:-1]))
        return int(np.count_nonzero(neg & ~before)), bool(neg[-1])

    def flush(self) -> None:
        """Measure the buffered ticks."""
        if not self._positions:
            return
        pos = np.stack(self._positions)            # (T, n, 3)
        air = np.stack(self._airborne)             # (T, n)
        self._positions, self._airborne = [], []
        n = len(self.records)
        for i, rec in enumerate(self.records):
            pts = pos[air[:, i], i]
            if not len(pts):
                continue
            for j, e in enumerate(self.obstacles):
                # |p − c| − a_max bounds the distance to the surface from below: where that bound
                # is positive and above the minimum so far, the exact distance is not needed
                c = np.linalg.norm(pts - e.centre, axis=1) - self._reach[j] - self.l
                exact = ~((c > 0.0) & (c > rec.min_clearance_obstacle))
                if exact.any():
                    c[exact] = ellipsoid_distance(e, pts[exact]) - self.l
                rec.min_clearance_obstacle = min(rec.min_clearance_obstacle, float(c.min()))
                key = ("o", j)
                new, now = self._new_contacts(c, key in rec._touching)
                rec.contacts_obstacle += new
                self._collisions += new
                if now:
                    rec._touching.add(key)
                else:
                    rec._touching.discard(key)
        for i in range(n):
            for j in range(i + 1, n):
                rows = air[:, i] | air[:, j]
                if not rows.any():
                    continue
                c = np.linalg.norm(pos[rows, i] - pos[rows, j], axis=1) - 2 * self.l
                low = float(c.min())
                self.records[i].min_clearance_drone = min(self.records[i].min_clearance_drone, low)
                self.records[j].min_clearance_drone = min(self.records[j].min_clearance_drone, low)
                new, now = self._new_contacts(c, (i, j) in self._pairs_touching)
                self._collisions += new
                if now:
                    self._pairs_touching.add((i, j))
                else:
                    self._pairs_touching.discard((i, j))


def build_summary(
    scenario: str,
    mode: str,
    duration_s: float,
    records: Sequence[DroneRecord],
    collisions: int,
    events: Sequence[Transition],
) -> dict:
    return {
        "scenario": scenario,
        "mode": mode,
        "duration_s": round(duration_s, 3),
        "collisions": collisions,
        "drones": {r.name: r.summary(duration_s) for r in records},
        "events": [
            {
                "t": round(e.t, 3),
                "drone": e.drone,
                "from": e.old.value,
                "to": e.new.value,
                "reason": e.reason,
                "failsafe": e.failsafe,
            }
            for e in events
        ],
    }


def format_table(summary: dict) -> str:
    """The summary as the table printed at the end of a run."""
    cols = [
        ("drone", 8),
        ("final", 10),
        ("RMSE m", 8),
        ("max err m", 9),
        ("clr obst m", 10),
        ("clr drone m", 11),
        ("tick p50/p99 ms", 15),
        ("misses", 6),
        ("mocap Hz", 8),
        ("radio loss", 10),
        ("failsafes", 0),
    ]
    head = "  ".join(f"{c:<{w}}" if w else c for c, w in cols)
    lines = [
        f"{summary['scenario']} ({summary['mode']}, {summary['duration_s']:.1f} s, "
        f"collisions {summary['collisions']})",
        head,
        "-" * len(head),
    ]

    def num(x, fmt="{:.3f}"):
        return "—" if x is None else fmt.format(x)

    for name, d in summary["drones"].items():
        row = [
            name,
            d["final_state"],
            num(d["rmse_m"]),
            num(d["max_error_m"]),
            num(d["min_clearance_obstacle_m"]),
            num(d["min_clearance_drone_m"]),
            f"{num(d['tick_p50_ms'], '{:.2f}')}/{num(d['tick_p99_ms'], '{:.2f}')}",
            str(d["deadline_misses"]),
            num(d["mocap_rate_hz"], "{:.0f}"),
            num(d["radio_loss"], "{:.1%}"),
            ", ".join(d["failsafes"]) or "none",
        ]
        lines.append("  ".join(f"{v:<{w}}" if w else v for v, (_, w) in zip(row, cols, strict=True)))
    lines.append(timing_note(summary["mode"]))
    lines.extend(process_fault_lines(summary))
    return "\n".join(lines)


def timing_note(mode: str) -> str:
    """What the tick and misses columns measure in ``mode`` (printed under the table)."""
    if mode == "lockstep":
        return ("(tick: the station's compute per control tick on this machine; misses: ticks whose compute "
                "alone took longer than the control period. Lockstep waits for nothing, so both are this "
                "machine's CPU time, not the flight's)")
    return ("(tick: the station's compute per control tick; misses: ticks whose start lateness plus compute "
            "exceeded the control period, so their setpoint went out after the next tick was due)")


def process_fault_lines(summary: dict) -> list[str]:
    """What died during the run, one line each (none in a clean run): the cause that ended the
    session early, and a planner worker that stopped."""
    out = []
    ended = summary.get("ended_by")
    if ended:
        out.append(f"SESSION ENDED EARLY at t = {ended['t']:.2f} s ({ended['what']}): {ended['reason']}")
    worker = summary.get("planner_worker")
    if worker and worker.get("error"):
        out.append(f"planner worker stopped ({worker['error']}): the drones planned inline from then on")
    return out


def write_summary(summary: dict, path: str | Path) -> None:
    """The summary as JSON at ``path``, whole or not at all: written beside it, then renamed (a full
    disk leaves the temporary, never a truncated summary under the real name)."""
    p = Path(path)
    if p.parent and not p.parent.exists():
        p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp")
    try:
        tmp.write_text(json.dumps(summary, indent=2))
        os.replace(tmp, p)
    finally:
        tmp.unlink(missing_ok=True)
