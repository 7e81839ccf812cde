"""The flight envelope: one set of checks for every way a mission or a scene can change.

A configuration file (groundstation/config/station_config.py), an API request
(groundstation/api/station_commands.py)
and anything later that changes what a drone flies or what it must avoid pass the same checks,
with the same messages. A change is accepted only if

* every reference sample keeps the drone's sphere (radius r_d = l, (6.14)) inside the geofence's
  walls and ceiling (the planner's planes (6.27),
  :func:`groundstation.planning.scene.scene_check.check_scene`);
* the airborne part of the reference stays ``MIN_FLIGHT_HEIGHT_M`` above the geofence's floor;
* the reference can be flown: on each axis no faster than the MPC's velocity bound
  (``planner.max_speed_mps``, a box per axis in (6.7)), and with a thrust vector tilted at most
  ``REFERENCE_TILT_SHARE`` of ``safety.max_tilt_deg`` (the rest is the controller's, for feedback),
  which the rotors can give (g + a_z at least ``MIN_VERTICAL_SHARE`` g: they cannot pull down);
* the goal lies outside every obstacle inflated as the MPC's hard constraint (6.24)-(6.26) (the
  path may cross an obstacle: the planner goes round it);
* the obstacles are at most the planner's slots, each fits inside the geofence's walls and
  ceiling (it may reach below the floor: a box standing on it is modelled sunk into it), no two
  overlap once inflated, and none contains or touches a drone or a place a drone is bound for
  (the drone's sphere inside the obstacle inflated as the hard constraint is).

Why sampled per piece. A reference is a timeline of pieces (hover, minimum-jerk moves, a helix,
a figure-eight, waypoints); an API request is checked inside the 100 Hz loop, so checking an hour
of helix at 20 samples a second (0.3 s) would stall it. Each piece is sampled where its extremes
are: a hover at its ends, a minimum-jerk segment (monotone along its line, speed and acceleration
peaking inside) at those five points (``MIN_JERK_TAUS``), a periodic trajectory over its first two periods
and its last (position, speed and acceleration repeat each period; the helix's climb is linear, so
its extremes are at the ends), at ``SAMPLES_PER_PERIOD`` a period. An hour-long request costs the
same few hundred samples as a minute.

Pure: numpy and the planning module's geometry; no clock, no I/O. Positions in the world frame
(z up) [m], times [s] since the reference began.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from groundstation.planning.reference.reference_trajectories import (
    FigureEight,
    Helix,
    Hover,
    MinimumJerkSegment,
    Waypoints,
)
from groundstation.planning.scene.obstacles import (
    CRAZYFLIE_HALF_SIZE_M,
    SF_CONSTRAINT,
    Ellipsoid,
    Plane,
    flight_planes,
)
from groundstation.planning.scene.scene_check import SceneError, check_scene, overlap_problems

GRAVITY = 9.81
MIN_FLIGHT_HEIGHT_M = 0.15
"""The airborne part of a reference stays this far above the geofence's floor [m] (a reference
below it flies the drone into the floor, or leaves it skimming it with its motors on)."""
REFERENCE_TILT_SHARE = 0.8
"""The reference's own tilt may use this share of ``safety.max_tilt_deg``; the rest is left to the
controller's feedback."""
MIN_VERTICAL_SHARE = 0.3
"""g + a_z of the reference must be at least this share of g (the rotors push, they cannot pull)."""
MIN_JERK_TAUS = (0.0, (3.0 - 3.0**0.5) / 6.0, 0.5, (3.0 + 3.0**0.5) / 6.0, 1.0)
"""Where a minimum-jerk segment's extremes are, as fractions of its duration: its ends (the path is
a straight line, so position and height are extreme there), its speed peak (τ = 1/2) and its
acceleration peaks (s''(τ) = 60 τ (1 − 3τ + 2τ²) is extreme at τ = (3 ± √3)/6)."""
SAMPLES_PER_PERIOD = 48
MAX_GENERIC_SAMPLES = 4000
SPEED_TOLERANCE = 1e-6
"""[m/s]: a minimum-jerk move at exactly the speed limit is within it."""


@dataclass(frozen=True)
class FlightEnvelope:
    """What every reference and scene must respect (module docstring), from a configuration."""

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]
    """The geofence [m, world]."""
    max_speed_mps: float
    """The MPC's velocity bound, per axis [m/s]."""
    max_tilt_deg: float
    """``safety.max_tilt_deg``: the reference may use ``REFERENCE_TILT_SHARE`` of it."""
    max_obstacles: int
    self_radius_m: float = CRAZYFLIE_HALF_SIZE_M

    @classmethod
    def of(cls, config) -> FlightEnvelope:
        from groundstation.planning.mpc.obstacle_mpc import MAX_ELLIPSOIDS

        return cls(tuple(config.safety.geofence_lower), tuple(config.safety.geofence_upper),
                   float(config.planner.max_speed_mps), float(config.safety.max_tilt_deg), MAX_ELLIPSOIDS)

    @property
    def planes(self) -> tuple[Plane, ...]:
        return flight_planes(self.lower, self.upper)

    @property
    def floor_z(self) -> float:
        return float(self.lower[2])


@dataclass(frozen=True)
class ReferenceSamples:
    """A reference sampled where its extremes are: times [s], positions [m], velocities [m/s] and
    accelerations [m/s²], rows in time order; the last row is the goal."""

    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray

    @property
    def rows(self) -> np.ndarray:
        """(N, 4) [t, x, y, z], as groundstation.planning.scene.scene_check takes them."""
        return np.column_stack([self.t, self.position])


def _piece_times(piece: Callable, span: float) -> np.ndarray:
    """Times within one piece [s from its start] that cover its extremes (module docstring)."""
    if span <= 0.0 or not math.isfinite(span):
        return np.array([0.0])
    if isinstance(piece, Hover):
        return np.array([0.0, span])
    taus = np.asarray(MIN_JERK_TAUS)
    if isinstance(piece, MinimumJerkSegment):
        return np.append(taus[taus * piece.duration_s < span] * piece.duration_s, span)
    if isinstance(piece, Waypoints):
        parts = [s + taus * seg.duration_s for s, seg in zip(piece.starts, piece.segments, strict=True)]
        times = np.concatenate([*parts, np.array([span])])
        return times[times <= span]
    period = None
    if isinstance(piece, Helix):
        period = 1.0 / piece.frequency_hz
    elif isinstance(piece, FigureEight):
        period = piece.period_s
    if period is not None:
        step = period / SAMPLES_PER_PERIOD
        if span <= 3.0 * period:
            return np.append(np.arange(0.0, span, step), span)
        head = np.arange(0.0, 2.0 * period, step)
        tail = span - period + np.arange(0.0, period, step)
        return np.concatenate([head, tail, [span]])
    n = min(MAX_GENERIC_SAMPLES, max(2, math.ceil(span / 0.05) + 1))
    return np.linspace(0.0, span, n)


def _piece_rows(piece: Callable, span: float) -> list[tuple[float, object]]:
    """(time [s from the piece's start], reference) at the piece's extremes. A waypoints piece is
    evaluated segment by segment (its own dispatch costs 20 µs a call: 500 waypoints took 56 ms)."""
    if isinstance(piece, Waypoints) and span > 0.0 and math.isfinite(span):
        rows = []
        for start, seg in zip(piece.starts, piece.segments, strict=True):
            for tau in MIN_JERK_TAUS:
                t = start + tau * seg.duration_s
                if t <= span:
                    rows.append((t, seg(tau * seg.duration_s)))
        rows.append((span, piece(span)))
        return rows
    return [(float(t), piece(float(t))) for t in _piece_times(piece, span)]


def sample_timeline(timeline, end_s: float | None = None) -> ReferenceSamples:
    """Samples of a :class:`groundstation.planning.reference.mission_timeline.MissionTimeline` from 0
    to ``end_s`` (default its ``end_s``), piece by piece (module docstring): each piece is evaluated
    on its own clock, as the timeline does; a joint is sampled as the end of one piece and the start
    of the next."""
    end = float(timeline.end_s if end_s is None else end_s)
    pieces = timeline.pieces
    rows: list[tuple[float, object]] = []
    for k, (start, piece) in enumerate(pieces):
        if start > end:
            break
        stop = min(pieces[k + 1][0] if k + 1 < len(pieces) else end, end)
        rows.extend((start + t, r) for t, r in _piece_rows(piece, stop - start))
    if not rows or rows[-1][0] < end:
        rows.append((end, timeline(end)))
    rows.sort(key=lambda row: row[0])
    times = np.array([t for t, _ in rows])
    pos = np.array([r.position for _, r in rows], dtype=float)
    vel = np.array([r.velocity for _, r in rows], dtype=float)
    acc = np.array([r.acceleration for _, r in rows], dtype=float)
    return ReferenceSamples(times, pos, vel, acc)


def _fmt(v: Sequence[float]) -> str:
    return "(" + ", ".join(f"{round(float(x), 3) + 0.0:.3f}" for x in v) + ")"


def reference_problems(env: FlightEnvelope, samples: ReferenceSamples, airborne_from_s: float = 0.0,
                       obstacles: Sequence[Ellipsoid] = ()) -> list[str]:
    """Everything wrong with flying ``samples`` (module docstring); [] when it can be flown.
    ``airborne_from_s``: the floor rule applies from this time on (a take-off starts on the floor);
    ``obstacles``: the goal (last sample) must lie outside them."""
    problems: list[str] = []
    try:
        check_scene(samples.rows, (), env.planes, env.self_radius_m)
    except SceneError as exc:
        problems.extend(exc.problems)
    airborne = samples.t >= airborne_from_s - 1e-9
    lowest = env.floor_z + MIN_FLIGHT_HEIGHT_M
    low = np.flatnonzero(airborne & (samples.position[:, 2] < lowest - 1e-9))
    if low.size:
        i = int(low[np.argmin(samples.position[low, 2])])
        problems.append(f"reference at t={samples.t[i]:.3f} s {_fmt(samples.position[i])} m is "
                        f"{lowest - samples.position[i, 2]:.3f} m below the lowest flying height "
                        f"z = {lowest:.3f} m (the geofence's floor {env.floor_z:g} m + "
                        f"{MIN_FLIGHT_HEIGHT_M} m)")
    speed = np.abs(samples.velocity)
    fast = np.flatnonzero(speed.max(axis=1) > env.max_speed_mps + SPEED_TOLERANCE)
    if fast.size:
        i = int(fast[np.argmax(speed[fast].max(axis=1))])
        axis = "xyz"[int(np.argmax(speed[i]))]
        problems.append(f"reference at t={samples.t[i]:.3f} s moves at {speed[i].max():.3f} m/s along "
                        f"{axis}, "
                        f"faster than the planner's velocity bound planner.max_speed_mps = "
                        f"{env.max_speed_mps:g} m/s per axis: slow the trajectory down")
    a = samples.acceleration
    vertical = GRAVITY + a[:, 2]
    pull = np.flatnonzero(vertical < MIN_VERTICAL_SHARE * GRAVITY)
    if pull.size:
        i = int(pull[np.argmin(vertical[pull])])
        problems.append(f"reference at t={samples.t[i]:.3f} s accelerates downwards at "
                        f"{-a[i, 2]:.2f} m/s²: more than {1 - MIN_VERTICAL_SHARE:.0%} of g, which the "
                        "rotors cannot do (they push, they do not pull)")
    tilt = np.degrees(np.arctan2(np.hypot(a[:, 0], a[:, 1]), np.maximum(vertical, 1e-9)))
    limit = REFERENCE_TILT_SHARE * env.max_tilt_deg
    steep = np.flatnonzero(tilt > limit + 1e-6)
    if steep.size:
        i = int(steep[np.argmax(tilt[steep])])
        problems.append(f"reference at t={samples.t[i]:.3f} s needs a tilt of {tilt[i]:.1f}° "
                        f"(acceleration {np.hypot(a[i, 0], a[i, 1]):.2f} m/s² sideways), more than "
                        f"{REFERENCE_TILT_SHARE:.0%} of safety.max_tilt_deg = {env.max_tilt_deg:g}° "
                        f"({limit:.1f}°; the rest is the controller's): make it gentler")
    if obstacles:
        problems.extend(goal_problems(env, samples.position[-1], obstacles))
    return problems


def is_speed_or_tilt_problem(problem: str) -> bool:
    """A :func:`reference_problems` line about the reference's speed or tilt: the trajectory
    feasibility check (planning/reference/trajectory_feasibility.py) covers both for a trajectory, with the
    figure that fits, so its message replaces these."""
    return "planner.max_speed_mps" in problem or "safety.max_tilt_deg" in problem


def goal_problems(env: FlightEnvelope, goal: Sequence[float], obstacles: Sequence[Ellipsoid],
                  what: str = "goal") -> list[str]:
    """The goal [m] inside an obstacle inflated as the hard constraint: [the problem], else []."""
    g = np.asarray(goal, float).reshape(3)
    problems = []
    for k, e in enumerate(obstacles):
        phi = _hard_phi(env, e, g)
        if not phi >= 1.0:
            problems.append(f"{what} {_fmt(g)} m is inside obstacle {k} (centre {_fmt(e.centre)} m, "
                            f"half-axes {_fmt(e.half_axes)} m, inflated for the hard constraint by sf "
                            f"{SF_CONSTRAINT:g} × (r_d {env.self_radius_m:.3f} + half-axis)): "
                            f"φ = {phi:.3f}, expected φ >= 1; move the {what} outside the inflated obstacle")
    return problems


def _hard_phi(env: FlightEnvelope, e: Ellipsoid, point: Sequence[float]) -> float:
    """φ = dᵀ M d of ``point`` [m] for ``e`` inflated as the MPC's hard constraint (6.24)-(6.26): < 1
    inside. "Not >= 1" is the test, so that a NaN from an absurd size reads as inside."""
    d = np.asarray(point, float) - np.asarray(e.centre, float)
    with np.errstate(over="ignore", invalid="ignore"):
        return float(d @ e.shape_matrix(env.self_radius_m, SF_CONSTRAINT) @ d)


def _bounding_half_extent(e: Ellipsoid) -> np.ndarray:
    """Half the extent of an ellipsoid's axis-aligned bounding box [m, world axes]."""
    r = np.asarray(e.rotation, float)
    return np.sqrt((r**2) @ (np.asarray(e.half_axes, float) ** 2))


def obstacle_problems(env: FlightEnvelope, obstacles: Sequence[Ellipsoid],
                      keep_clear: Sequence[tuple[str, Sequence[float]]] = (),
                      names: Sequence[str] | None = None,
                      clear_of: Sequence[int] | None = None) -> list[str]:
    """Everything wrong with a set of obstacles (module docstring); [] when it can be flown.
    ``keep_clear``: (what, point [m]) pairs no obstacle may contain or touch (drones where they are,
    the places they are bound for); ``clear_of``: the obstacles (indices) that must keep clear of
    them (default all: an added obstacle alone, when the others were accepted before and the drones
    fly round them); ``names`` label the obstacles in the messages."""
    obstacles = tuple(obstacles)
    label = [f"obstacle {names[k]!r}" if names else f"obstacle {k}" for k in range(len(obstacles))]
    problems: list[str] = []
    if len(obstacles) > env.max_obstacles:
        problems.append(f"{len(obstacles)} obstacles, the planner takes at most {env.max_obstacles} "
                        "(its fixed QP has slots for that many)")
    lo, hi = np.asarray(env.lower, float), np.asarray(env.upper, float)
    for k, e in enumerate(obstacles):
        c = np.asarray(e.centre, float)
        with np.errstate(over="ignore", invalid="ignore"):
            ext = _bounding_half_extent(e)
            low, high = c - ext, c + ext
        # "not inside" rather than "outside": a NaN from an absurd size must not read as fitting
        out = [f"{'xyz'[i]} {low[i]:.3f}..{high[i]:.3f}" for i in range(3)
               if not high[i] <= hi[i] + 1e-9 or (i < 2 and not low[i] >= lo[i] - 1e-9)]
        if not np.all((lo <= c) & (c <= hi)) or out:
            problems.append(
                f"{label[k]} (centre {_fmt(c)} m, half-axes {_fmt(e.half_axes)} m) does not fit inside the "
                f"geofence {_fmt(lo)}..{_fmt(hi)} m (it may reach below the floor, not past a wall or the "
                f"ceiling){': spans ' + ', '.join(out) if out else ': its centre is outside'}")
    problems.extend(overlap_problems(obstacles, env.self_radius_m, SF_CONSTRAINT, label="obstacles"))
    for k, e in enumerate(obstacles):
        if clear_of is not None and k not in clear_of:
            continue
        for what, point in keep_clear:
            phi = _hard_phi(env, e, point)
            if not phi >= 1.0:
                problems.append(
                    f"{label[k]} (centre {_fmt(e.centre)} m, half-axes {_fmt(e.half_axes)} m) would "
                    f"contain or touch {what} at {_fmt(point)} m (φ = {phi:.3f} once inflated for the hard "
                    f"constraint, sf {SF_CONSTRAINT:g} × (r_d {env.self_radius_m:.3f} m + half-axis), "
                    "expected >= 1)")
    return problems
