"""A blind sidestep before the level descent: never come down onto an obstacle.

Not in the thesis. The mocap-lost (and estimator-unhealthy) failsafe flies a level, open-loop
descent straight down from where the drone was (groundstation/flight_state.py). Over a known
obstacle (a table, a box: the configuration's or the API's ellipsoids) that lands the drone on it
(measured in ``bench faults``: 0.19 m into a box 0.35 m below). So, when the column below the drone
meets an obstacle, the drone first moves sideways, still blind, by a bang-bang tilt:

* accelerate for ``T`` s at ``a = g·tan(tilt)`` towards the nearest clear column, then brake for
  ``T`` s at ``−a``: ``a·T²`` from rest to rest without drag (the thrust is ``m g / cos(tilt)``, so
  the height is kept). Symmetric on purpose: in the simulation a braking time shortened for the air
  drag (2.13) left the drone moving on at 0.25 m/s, the symmetric one at 0.1 m/s (something in the
  onboard attitude loop outweighs the drag; not pinned down);
* the clear column is searched on a grid round the drone (16 headings, 5 cm steps up to
  ``MAX_SIDESTEP_M``): inside the geofence by ``FENCE_MARGIN_M``, its whole height above the floor
  and the straight path to it at the drone's height clear of every obstacle grown by the drone's
  radius and ``CLEARANCE_M``; the shortest such step wins. None found: no sidestep.

The pipeline passes the static obstacles and the other drones where the board last saw them (as
spheres). Open loop, like the descent: an attitude trim error of 1° moves the end point by about
``g·tan(1°)·T²`` (3 cm for a 0.5 m step; the descent takes the KF's attitude drift off), hence the
clearance. Positions [m], world frame, z up. Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from planning.obstacles import Ellipsoid

GRAVITY = 9.81
SIDESTEP_TILT_DEG = 8.0
"""The tilt of the sidestep [deg]: 1.4 m/s², 0.5 m in 1.2 s."""
MAX_SIDESTEP_M = 1.5
CLEARANCE_M = 0.1
"""Margin [m] beyond the obstacle grown by the drone's radius, for the open loop's error."""
FENCE_MARGIN_M = 0.15
_STEP_M = 0.05
_HEADINGS = 16
_HEIGHT_STEP_M = 0.02


@dataclass(frozen=True)
class Sidestep:
    """An open-loop sideways move: ``direction`` (unit, world x-y), ``distance_m``, the tilt's
    acceleration ``accel_mps2``, accelerating for ``accel_s`` then braking for ``brake_s``."""

    direction: tuple[float, float]
    distance_m: float
    accel_mps2: float
    accel_s: float
    brake_s: float

    @property
    def duration_s(self) -> float:
        return self.accel_s + self.brake_s

    def acceleration(self, since_s: float) -> tuple[float, float]:
        """The commanded world x-y acceleration [m/s²] ``since_s`` after the start (0 outside)."""
        if since_s < 0.0 or since_s >= self.duration_s:
            return (0.0, 0.0)
        a = self.accel_mps2 if since_s < self.accel_s else -self.accel_mps2
        return (a * self.direction[0], a * self.direction[1])


def _inside_any(points: np.ndarray, obstacles: Sequence[Ellipsoid], grow_m: float) -> np.ndarray:
    """Which of the (N, 3) points lie inside an obstacle grown by ``grow_m`` on every half-axis."""
    hit = np.zeros(len(points), dtype=bool)
    for e in obstacles:
        q = (points - np.asarray(e.centre, float)) @ np.asarray(e.rotation, float)   # R_GOᵀ (p − c)
        hit |= np.sum((q / (np.asarray(e.half_axes, float) + grow_m)) ** 2, axis=1) <= 1.0
    return hit


def _column(x: float, y: float, floor_z: float, top_z: float) -> np.ndarray:
    n = max(2, math.ceil((top_z - floor_z) / _HEIGHT_STEP_M) + 1)
    z = np.linspace(floor_z, top_z, n)
    return np.column_stack((np.full(n, x), np.full(n, y), z))


def plan_sidestep(
    position: Sequence[float],
    obstacles: Sequence[Ellipsoid],
    floor_z: float,
    fence_lo: Sequence[float],
    fence_hi: Sequence[float],
    radius_m: float,
    tilt_deg: float = SIDESTEP_TILT_DEG,
) -> Sidestep | None:
    """The sidestep from ``position`` to the nearest clear column, or None if the column below is
    clear already (or nothing clear is in reach; module docstring)."""
    x, y, z = (float(v) for v in position)
    if not obstacles or not all(math.isfinite(v) for v in (x, y, z)) or z <= floor_z:
        return None
    grow = radius_m + CLEARANCE_M
    if not _inside_any(_column(x, y, floor_z, z), obstacles, radius_m).any():
        return None          # nothing below (the grown-only test: no detour for a graze)
    lo = np.asarray(fence_lo, float)[:2] + FENCE_MARGIN_M
    hi = np.asarray(fence_hi, float)[:2] - FENCE_MARGIN_M
    accel = GRAVITY * math.tan(math.radians(tilt_deg))
    for k in range(1, round(MAX_SIDESTEP_M / _STEP_M) + 1):
        d = k * _STEP_M
        for j in range(_HEADINGS):
            heading = 2.0 * math.pi * j / _HEADINGS
            ux, uy = math.cos(heading), math.sin(heading)
            gx, gy = x + d * ux, y + d * uy
            if not (lo[0] <= gx <= hi[0] and lo[1] <= gy <= hi[1]):
                continue
            if _inside_any(_column(gx, gy, floor_z, z), obstacles, grow).any():
                continue
            s = np.linspace(0.0, d, max(2, math.ceil(d / _STEP_M) + 1))
            path = np.column_stack((x + s * ux, y + s * uy, np.full(len(s), z)))
            if _inside_any(path, obstacles, radius_m).any():
                continue
            half = math.sqrt(d / accel)
            return Sidestep((ux, uy), d, accel, half, half)
    return None
