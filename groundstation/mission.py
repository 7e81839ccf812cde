"""A drone's flight as one reference timeline: take-off, hover, the trajectory, landing.

Times are seconds since the take-off began (the flight state machine starts the clock). Each
piece is a planning/reference_trajectories.py function; the moves between them are minimum-jerk
segments at the configured transfer speed, so the reference is continuous in position and at
rest at every joint. The landing is not part of the timeline: it starts where the drone is when it
is decided (mission end, low battery, a failsafe), see :func:`landing_reference`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from control.position_smc import PositionReference
from groundstation.config import DroneConfig, MissionConfig, TrajectoryConfig
from planning.reference_trajectories import (
    FigureEight,
    Helix,
    Hover,
    MinimumJerkSegment,
    Waypoints,
    landing,
    takeoff,
)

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


def trajectory_for(cfg: TrajectoryConfig, hover_point: tuple[float, float, float]) -> tuple[Reference, float]:
    """The configured trajectory and its duration [s]."""
    if cfg.kind == "hover":
        return Hover(cfg.position or hover_point), cfg.duration_s
    if cfg.kind == "helix":
        return Helix(
            cfg.centre, cfg.radius_m, cfg.frequency_hz, cfg.climb_mps, cfg.duration_s
        ), cfg.duration_s
    if cfg.kind == "figure8":
        return FigureEight(
            cfg.centre, cfg.half_length_m, cfg.half_width_m, cfg.period_s, cfg.duration_s
        ), cfg.duration_s
    if cfg.kind == "waypoints":
        w = Waypoints(
            cfg.points if len(cfg.points) > 1 else (cfg.points[0], cfg.points[0]),
            cfg.max_speed_mps,
            dwell_s=cfg.dwell_s,
        )
        return w, w.duration_s + cfg.duration_s if len(cfg.points) > 1 else cfg.duration_s
    raise ValueError(f"unknown trajectory kind {cfg.kind!r}")


def build_timeline(drone: DroneConfig, mission: MissionConfig) -> MissionTimeline:
    """Take-off from ``drone.start`` to the take-off height, hover, move to the trajectory's first
    point, fly it for its duration."""
    ground = drone.start
    climb = takeoff(ground, mission.takeoff_height_m, mission.takeoff_speed_mps)
    hover_point = climb.end
    traj, duration = trajectory_for(drone.trajectory, hover_point)  # type: ignore[arg-type]
    first = traj(0.0).position
    pieces: list[tuple[float, Reference]] = [(0.0, climb)]
    t = climb.duration_s
    takeoff_end = t
    pieces.append((t, Hover(hover_point)))
    t += mission.hover_before_s
    if math.dist(first, hover_point) > 1e-3:
        move = MinimumJerkSegment(hover_point, first, mission.transfer_speed_mps)
        pieces.append((t, move))
        t += move.duration_s
    trajectory_start = t
    pieces.append((t, traj))
    t += duration
    end = traj(duration).position
    pieces.append((t, Hover(end)))
    return MissionTimeline(tuple(pieces), takeoff_end, trajectory_start, t)


def landing_reference(above: tuple[float, float, float], floor_z_m: float, speed_mps: float) -> Reference:
    """A vertical descent from ``above`` to the floor, then rest there (t from the decision)."""
    if above[2] <= floor_z_m + 0.02:
        return Hover((above[0], above[1], floor_z_m))
    seg = landing(above, floor_z_m, speed_mps)
    return seg


def commanded_timeline(
    current: tuple[float, float, float],
    traj: TrajectoryConfig | None,
    target: tuple[float, float, float] | None,
    speed_mps: float,
) -> MissionTimeline:
    """A new mission from the drone's current reference point: a minimum-jerk move to ``target``
    (goto) or to the first point of ``traj`` and then ``traj`` (set_trajectory), then hover there."""
    pieces: list[tuple[float, Reference]] = []
    if traj is not None:
        ref, duration = trajectory_for(traj, current)
        first = ref(0.0).position
    else:
        assert target is not None
        ref, duration, first = Hover(target), 0.0, target
    t = 0.0
    if math.dist(current, first) > 1e-3:
        move = MinimumJerkSegment(current, first, speed_mps)
        pieces.append((0.0, move))
        t = move.duration_s
    else:
        pieces.append((0.0, Hover(current)))
    start = t
    pieces.append((t, ref))
    t += duration
    pieces.append((t, Hover(ref(duration).position)))
    return MissionTimeline(tuple(pieces), 0.0, start, t)
