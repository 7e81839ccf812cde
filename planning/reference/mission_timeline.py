"""A drone's flight as one reference timeline: take-off, hover, the trajectory, landing.

Times are seconds since the take-off began (the flight state machine starts the clock). Each
piece is a planning/reference/reference_trajectories.py function; the moves between them are minimum-jerk
curves at the configured transfer speed that take both end states exactly, so the reference is
continuous in position, velocity and acceleration (and yaw and yaw rate) at every joint: the
transfer ends in the trajectory's start state (a helix starts at speed), a trajectory that ends
moving is brought to rest by a free-end minimum-jerk stop before the end hover, and an API
``goto``/``set_trajectory`` starts from the current reference's full state.

Yaw: take-off and the first hover hold the initial yaw (the drone's heading at take-off); the
transfer turns, the short way, to the trajectory's start yaw (``yaw_deg``, or the path's direction
for ``yaw_mode = "along_path"``; no ``yaw_deg``: the initial yaw); the end hover holds the last yaw.
The landing is not part of the timeline: it starts where the drone is when it is decided (mission
end, low battery, a failsafe), see :func:`landing_reference`.

What a mission is made of comes in as the small read-only shapes below (:class:`TrajectorySpec`,
:class:`MissionSpec`, :class:`DroneSpec`): the configuration's frozen dataclasses
(groundstation/config/station_config.py) are such shapes, and the configuration checks its missions
with this module, so the planner's reference cannot depend on the configuration.

Pure: no clock, no I/O. Positions in the world frame (z up) [m], yaw [rad], times [s].
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

from groundstation.control.position.position_smc import PositionReference
from groundstation.planning.reference.reference_trajectories import (
    FigureEight,
    Helix,
    Hover,
    MinimumJerkSegment,
    Waypoints,
    come_to_rest,
    is_at_rest,
    join,
    landing,
    takeoff,
    wrap_angle,
    yaw_acceleration,
)
from groundstation.planning.reference.trajectory_feasibility import FlightLimits, check_trajectory


class TrajectorySpec(Protocol):
    """A trajectory as configured (``[[drones]] trajectory``): its ``kind`` ("hover", "helix",
    "figure8" or "waypoints") and the values that kind reads, lengths [m], speeds [m/s], times [s],
    the frequency [Hz], ``yaw_deg`` [deg] or None, ``yaw_mode`` "constant" or "along_path"."""

    @property
    def kind(self) -> str: ...
    @property
    def position(self) -> tuple[float, float, float] | None: ...
    @property
    def centre(self) -> tuple[float, float, float]: ...
    @property
    def radius_m(self) -> float: ...
    @property
    def frequency_hz(self) -> float: ...
    @property
    def climb_mps(self) -> float: ...
    @property
    def half_length_m(self) -> float: ...
    @property
    def half_width_m(self) -> float: ...
    @property
    def period_s(self) -> float: ...
    @property
    def points(self) -> tuple[tuple[float, float, float], ...]: ...
    @property
    def max_speed_mps(self) -> float: ...
    @property
    def dwell_s(self) -> float: ...
    @property
    def duration_s(self) -> float: ...
    @property
    def yaw_deg(self) -> float | None: ...
    @property
    def yaw_mode(self) -> str: ...


class MissionSpec(Protocol):
    """The mission's common values (``[mission]``): take-off height [m], speeds [m/s], the hover
    before the trajectory [s]."""

    @property
    def takeoff_height_m(self) -> float: ...
    @property
    def takeoff_speed_mps(self) -> float: ...
    @property
    def hover_before_s(self) -> float: ...
    @property
    def transfer_speed_mps(self) -> float: ...


class DroneSpec(Protocol):
    """One drone's part of a mission (``[[drones]]``): where it stands [m, world], its heading there
    [deg] and its trajectory."""

    @property
    def start(self) -> tuple[float, float, float]: ...
    @property
    def start_yaw_deg(self) -> float: ...
    @property
    def trajectory(self) -> TrajectorySpec: ...


Reference = Callable[[float], PositionReference]


@dataclass(frozen=True)
class MissionTimeline:
    """The pieces and when each starts [s since take-off]: ``takeoff_end_s`` (at the take-off
    height), ``trajectory_start_s`` and ``end_s`` (the trajectory's last point reached)."""

    pieces: tuple[tuple[float, Reference], ...]
    takeoff_end_s: float
    trajectory_start_s: float
    end_s: float

    def __call__(self, t: float) -> PositionReference:
        start, piece = self.pieces[0]
        for s, p in self.pieces:
            if t >= s:
                start, piece = s, p
            else:
                break
        return piece(t - start)


def trajectory_yaw(cfg: TrajectorySpec, default_yaw_rad: float) -> tuple[float, str]:
    """(constant yaw [rad], yaw mode) of ``cfg``: ``yaw_deg`` if given, else ``default_yaw_rad``
    (the heading the drone has); "along_path" keeps that as the heading to fall back on."""
    yaw = math.radians(cfg.yaw_deg) if cfg.yaw_deg is not None else default_yaw_rad
    return wrap_angle(yaw), cfg.yaw_mode


def trajectory_for(cfg: TrajectorySpec, hover_point: tuple[float, float, float],
                   yaw_rad: float = 0.0) -> tuple[Reference, float]:
    """The configured trajectory and its duration [s]. ``yaw_rad``: the heading it holds when the
    configuration gives no ``yaw_deg`` (the drone's heading when it starts the trajectory)."""
    yaw, mode = trajectory_yaw(cfg, yaw_rad)
    if cfg.kind == "hover":
        return Hover(cfg.position or hover_point, yaw_rad=yaw), cfg.duration_s
    if cfg.kind == "helix":
        return Helix(
            cfg.centre, cfg.radius_m, cfg.frequency_hz, cfg.climb_mps, cfg.duration_s, yaw, mode
        ), cfg.duration_s
    if cfg.kind == "figure8":
        return FigureEight(
            cfg.centre, cfg.half_length_m, cfg.half_width_m, cfg.period_s, cfg.duration_s, yaw, mode
        ), cfg.duration_s
    if cfg.kind == "waypoints":
        w = Waypoints(
            cfg.points if len(cfg.points) > 1 else (cfg.points[0], cfg.points[0]),
            cfg.max_speed_mps,
            dwell_s=cfg.dwell_s,
            yaw_rad=yaw,
            yaw_mode=mode,
        )
        return w, w.duration_s + cfg.duration_s if len(cfg.points) > 1 else cfg.duration_s
    raise ValueError(f"unknown trajectory kind {cfg.kind!r}")


def _rest(point: Sequence[float], yaw_rad: float) -> PositionReference:
    return PositionReference(tuple(float(x) for x in point), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                             wrap_angle(yaw_rad), 0.0)


def _into_and_out_of(pieces: list[tuple[float, Reference]], t: float, here: PositionReference,
                     traj: Reference, duration: float, speed_mps: float,
                     here_yaw_accel: float = 0.0) -> tuple[float, float]:
    """Append the move from the state ``here`` into ``traj``'s start state, ``traj``, and its stop
    and end hover to ``pieces`` from time ``t``. Returns (trajectory start, end) [s]."""
    first = traj(0.0)
    if is_at_rest(here) and is_at_rest(first) and abs(wrap_angle(here.yaw_rad - first.yaw_rad)) <= 1e-6:
        if math.dist(here.position, first.position) > 1e-3:
            move: Reference = MinimumJerkSegment(here.position, first.position, speed_mps,
                                                 yaw_rad=first.yaw_rad)
            pieces.append((t, move))
            t += move.duration_s                                         # type: ignore[attr-defined]
    else:                              # either end moves or turns: a join takes both states exactly
        into = join(here, first, speed_mps, start_yaw_accel=here_yaw_accel,
                    end_yaw_accel=yaw_acceleration(traj, 0.0))
        pieces.append((t, into))
        t += into.duration_s
    start = t
    pieces.append((t, traj))
    if not math.isfinite(duration):
        return start, math.inf
    t += duration
    # the trajectory's last moving state (its own value at the end is already at rest)
    last = traj(max(duration - 1e-9, 0.0))
    if not is_at_rest(last, 1e-6):
        stop = come_to_rest(last, yaw_accel=yaw_acceleration(traj, max(duration - 2e-4, 0.0)))
        pieces.append((t, stop))
        t += stop.duration_s
        last = stop.end
    pieces.append((t, Hover(last.position, yaw_rad=last.yaw_rad)))
    return start, t


def build_timeline(drone: DroneSpec, mission: MissionSpec,
                   initial_yaw_rad: float | None = None) -> MissionTimeline:
    """Take-off from ``drone.start`` to the take-off height, hover, move into the trajectory's start
    state, fly it for its duration, come to rest, hover. ``initial_yaw_rad``: the drone's heading at
    take-off [rad] (the pipeline rebuilds the timeline with the mocap yaw); default the
    configuration's ``start_yaw_deg``."""
    if initial_yaw_rad is None:
        initial_yaw_rad = math.radians(drone.start_yaw_deg)
    if not math.isfinite(initial_yaw_rad):
        raise ValueError(f"initial yaw must be a finite number of radians, got {initial_yaw_rad!r}")
    psi = wrap_angle(initial_yaw_rad)
    ground = drone.start
    climb = takeoff(ground, mission.takeoff_height_m, mission.takeoff_speed_mps, yaw_rad=psi)
    hover_point = climb.end
    traj, duration = trajectory_for(drone.trajectory, hover_point, psi)  # type: ignore[arg-type]
    pieces: list[tuple[float, Reference]] = [(0.0, climb)]
    t = climb.duration_s
    takeoff_end = t
    pieces.append((t, Hover(hover_point, yaw_rad=psi)))
    t += mission.hover_before_s
    start, end = _into_and_out_of(pieces, t, _rest(hover_point, psi), traj, duration,
                                  mission.transfer_speed_mps)
    return MissionTimeline(tuple(pieces), takeoff_end, start, end)


def landing_reference(above: tuple[float, float, float], floor_z_m: float, speed_mps: float,
                      yaw_rad: float = 0.0) -> Reference:
    """A vertical descent from ``above`` to the floor, then rest there (t from the decision), at the
    heading ``yaw_rad`` [rad] (the one the drone holds when the landing is decided)."""
    if above[2] <= floor_z_m + 0.02:
        return Hover((above[0], above[1], floor_z_m), yaw_rad=yaw_rad)
    seg = landing(above, floor_z_m, speed_mps, yaw_rad=yaw_rad)
    return seg


def commanded_timeline(
    current_ref: PositionReference | Sequence[float],
    traj: TrajectorySpec | None,
    target: tuple[float, float, float] | None,
    speed_mps: float,
) -> MissionTimeline:
    """A new mission from the current reference's full state (position, velocity, acceleration,
    yaw, yaw rate; a bare point [m] is taken at rest, yaw 0): a move to ``target`` (goto), coming
    to rest there at the heading the current yaw rate brings it to, or into the start state of
    ``traj`` and then ``traj`` (set_trajectory; no ``yaw_deg``: it keeps the current yaw), then
    come to rest and hover there."""
    here = current_ref if isinstance(current_ref, PositionReference) else _rest(current_ref, 0.0)
    if traj is not None:
        ref, duration = trajectory_for(traj, tuple(here.position), here.yaw_rad)  # type: ignore[arg-type]
    else:
        assert target is not None
        goal_yaw = here.yaw_rad
        if abs(here.yaw_rate_rps) > 1e-9:
            # the turn under way is brought to a stop, not reversed: where a free-end stop ends
            goal_yaw = come_to_rest(here).end.yaw_rad
        ref, duration = Hover(target, yaw_rad=goal_yaw), 0.0
    pieces: list[tuple[float, Reference]] = []
    start, end = _into_and_out_of(pieces, 0.0, here, ref, duration, speed_mps)
    return MissionTimeline(tuple(pieces), 0.0, start, end)


def trajectory_problem(cfg: TrajectorySpec, limits: FlightLimits,
                       hover_point: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> str | None:
    """:func:`groundstation.planning.reference.trajectory_feasibility.check_trajectory` of the configured
    trajectory: None
    when the planner and the drone can fly it, else the message (what it needs, the bound, what can
    be flown). ``hover_point``: where a hover without a position is (it is feasible anywhere)."""
    ref, duration = trajectory_for(cfg, hover_point)
    return check_trajectory(ref, duration, limits)
