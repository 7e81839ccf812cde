"""A blind sidestep before the level descent: never come down onto an obstacle.

Not in the thesis. The mocap-lost (and estimator-unhealthy) failsafe flies a level, open-loop
descent straight down from where the drone was (groundstation/core/flight_state.py). Over a known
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

from groundstation.control.vehicle.params import GRAVITY
from groundstation.planning.scene.obstacles import Ellipsoid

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
    """Which of the (..., 3) points lie inside an obstacle grown by ``grow_m`` on every half-axis."""
    hit = np.zeros(points.shape[:-1], dtype=bool)
    for e in obstacles:
        q = (points - np.asarray(e.centre, float)) @ np.asarray(e.rotation, float)   # R_GOᵀ (p − c)
        hit |= np.sum((q / (np.asarray(e.half_axes, float) + grow_m)) ** 2, axis=-1) <= 1.0
    return hit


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
    clear already (or nothing clear is in reach; module docstring).

    It runs in the tick of a failsafe transition, so every candidate (distance × heading) is judged
    in one array pass: about 2 ms, where a loop over them took 5–17 ms."""
    x, y, z = (float(v) for v in position)
    if not obstacles or not all(math.isfinite(v) for v in (x, y, z)) or z <= floor_z:
        return None
    heights = np.linspace(floor_z, z, max(2, math.ceil((z - floor_z) / _HEIGHT_STEP_M) + 1))
    below = np.column_stack((np.full(len(heights), x), np.full(len(heights), y), heights))
    if not _inside_any(below, obstacles, radius_m).any():
        return None          # nothing below (the grown-only test: no detour for a graze)
    steps = round(MAX_SIDESTEP_M / _STEP_M)
    dist = _STEP_M * np.arange(steps + 1)                                 # (K+1,), 0 first
    angle = 2.0 * math.pi * np.arange(_HEADINGS) / _HEADINGS
    ux, uy = np.cos(angle), np.sin(angle)                                 # (H,)
    gx = x + dist[:, None] * ux[None, :]                                  # (K+1, H)
    gy = y + dist[:, None] * uy[None, :]
    lo = np.asarray(fence_lo, float)[:2] + FENCE_MARGIN_M
    hi = np.asarray(fence_hi, float)[:2] - FENCE_MARGIN_M
    inside = (lo[0] <= gx) & (gx <= hi[0]) & (lo[1] <= gy) & (gy <= hi[1])
    # the whole column under each candidate, clear of the obstacles grown by radius and clearance
    columns = np.stack(np.broadcast_arrays(gx[..., None], gy[..., None], heights), axis=-1)  # (K+1,H,n,3)
    column_clear = ~_inside_any(columns, obstacles, radius_m + CLEARANCE_M).any(axis=-1)
    # the straight path at the drone's height, sampled every 5 cm: clear up to a candidate when every
    # sample up to it is
    at_height = np.stack((gx, gy, np.full_like(gx, z)), axis=-1)
    path_clear = np.logical_and.accumulate(~_inside_any(at_height, obstacles, radius_m), axis=0)
    ok = inside & column_clear & path_clear
    ok[0] = False                                                         # 0 m is no step
    hits = np.argwhere(ok)                                                # distance-major order
    if not len(hits):
        return None
    k, j = (int(v) for v in hits[0])
    d = k * _STEP_M
    accel = GRAVITY * math.tan(math.radians(tilt_deg))
    half = math.sqrt(d / accel)
    return Sidestep((math.cos(angle[j]), math.sin(angle[j])), d, accel, half, half)
