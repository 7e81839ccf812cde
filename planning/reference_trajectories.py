"""Reference trajectories: the global planner's output Tr_d(t) (SPEC §5.1).

Each trajectory is a pure function of time t [s] (from the start of the trajectory) returning a
:class:`control.position_smc.PositionReference` — position [m], velocity [m/s] and acceleration
[m/s²] in the world frame (z up) and yaw [rad]. Positions are continuous and differentiable
inside every trajectory; before t = 0 a trajectory holds its start, after its end its final point
at rest (``duration_s`` is ``math.inf`` for the periodic ones).

Segments between two points use the quintic minimum-jerk profile
s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ (zero velocity and acceleration at both ends), whose peak speed is
15/8 · L/T; the duration of each segment is chosen so that peak speed stays at or under the
speed limit, and its peak acceleration 10/√3 · L/T² at or under the acceleration limit.
The thesis's helix is SPEC §2.6 (radius 0.2 m, 0.2 Hz, climb 0.1 m/s; phase and centre are
not given [A-17], here phase 0 about the given centre).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from control.position_smc import PositionReference

_MIN_JERK_PEAK_SPEED = 15.0 / 8.0
_MIN_JERK_PEAK_ACCEL = 10.0 / math.sqrt(3.0)


def _vec3(name: str, value: Sequence[float]) -> tuple[float, float, float]:
    v = tuple(float(x) for x in value)
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise ValueError(f"{name} must be three finite numbers in metres, got {value!r}")
    return v  # type: ignore[return-value]


def _positive(name: str, value: float, unit: str) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be a positive finite number in {unit}, got {value!r}")
    return value


def _hold(position: Sequence[float], yaw: float) -> PositionReference:
    return PositionReference(tuple(position), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), yaw)


@dataclass(frozen=True)
class Hover:
    """Hold ``position`` [m] at rest for ``duration_s`` (default: forever)."""

    position: Sequence[float]
    duration_s: float = math.inf
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _vec3("hover position", self.position))
        if not (self.duration_s > 0.0):
            raise ValueError(f"hover duration must be > 0 s, got {self.duration_s!r}")

    @property
    def start(self) -> tuple[float, float, float]:
        return self.position  # type: ignore[return-value]

    @property
    def end(self) -> tuple[float, float, float]:
        return self.position  # type: ignore[return-value]

    def __call__(self, t: float) -> PositionReference:
        return _hold(self.position, self.yaw_rad)


@dataclass(frozen=True)
class MinimumJerkSegment:
    """Straight line from ``start`` to ``end`` [m] with the minimum-jerk profile, at rest at both ends.

    ``duration_s`` defaults to the shortest that keeps speed ≤ ``max_speed_mps`` and
    acceleration ≤ ``max_accel_mps2``."""

    start: Sequence[float]
    end: Sequence[float]
    max_speed_mps: float = 0.5
    max_accel_mps2: float = 1.0
    yaw_rad: float = 0.0
    duration_s: float = field(default=0.0)

    def __post_init__(self) -> None:
        a = _vec3("segment start", self.start)
        b = _vec3("segment end", self.end)
        object.__setattr__(self, "start", a)
        object.__setattr__(self, "end", b)
        vmax = _positive("max speed", self.max_speed_mps, "m/s")
        amax = _positive("max acceleration", self.max_accel_mps2, "m/s²")
        length = math.dist(a, b)
        shortest = max(_MIN_JERK_PEAK_SPEED * length / vmax,
                       math.sqrt(_MIN_JERK_PEAK_ACCEL * length / amax))
        if self.duration_s == 0.0:
            object.__setattr__(self, "duration_s", max(shortest, 1e-9))
        elif not (math.isfinite(self.duration_s) and self.duration_s >= shortest):
            raise ValueError(f"segment duration {self.duration_s!r} s is shorter than the {shortest:.3f} s "
                             f"the speed limit {vmax} m/s and acceleration limit {amax} m/s² allow")

    def __call__(self, t: float) -> PositionReference:
        a = self.start
        b = self.end
        d = (b[0] - a[0], b[1] - a[1], b[2] - a[2])  # floats, not numpy: evaluated ~20 times a plan
        T = self.duration_s
        tau = min(max(t / T, 0.0), 1.0)
        s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
        if 0.0 < tau < 1.0:
            ds = 30.0 * tau * tau * (1.0 - tau) ** 2 / T
            dds = 60.0 * tau * (1.0 - 3.0 * tau + 2.0 * tau * tau) / (T * T)
        else:
            ds = dds = 0.0
        return PositionReference((a[0] + s * d[0], a[1] + s * d[1], a[2] + s * d[2]),
                                 (ds * d[0], ds * d[1], ds * d[2]), (dds * d[0], dds * d[1], dds * d[2]),
                                 self.yaw_rad)


@dataclass(frozen=True)
class Helix:
    """SPEC §2.6: P_d = c + [r cos 2πft, r sin 2πft, v_z t] with analytic V_d and V̇_d."""

    centre: Sequence[float] = (0.0, 0.0, 0.0)
    radius_m: float = 0.2
    frequency_hz: float = 0.2
    climb_mps: float = 0.1
    duration_s: float = math.inf
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre", _vec3("helix centre", self.centre))
        _positive("helix radius", self.radius_m, "m")
        _positive("helix frequency", self.frequency_hz, "Hz")
        if not math.isfinite(self.climb_mps):
            raise ValueError(f"helix climb rate must be finite (m/s), got {self.climb_mps!r}")

    @property
    def start(self) -> tuple[float, float, float]:
        return self(0.0).position  # type: ignore[return-value]

    def __call__(self, t: float) -> PositionReference:
        t = min(max(t, 0.0), self.duration_s)
        w = 2.0 * math.pi * self.frequency_hz
        c, s = math.cos(w * t), math.sin(w * t)
        r = self.radius_m
        cx, cy, cz = self.centre  # type: ignore[misc]
        moving = t < self.duration_s
        return PositionReference(
            (cx + r * c, cy + r * s, cz + self.climb_mps * t),
            (-r * w * s, r * w * c, self.climb_mps) if moving else (0.0, 0.0, 0.0),
            (-r * w * w * c, -r * w * w * s, 0.0) if moving else (0.0, 0.0, 0.0),
            self.yaw_rad)


@dataclass(frozen=True)
class FigureEight:
    """Lemniscate of Gerono in the horizontal plane through ``centre``:
    x = c_x + a sin ωt, y = c_y + (b/2) sin 2ωt, ω = 2π / period. Starts at the centre."""

    centre: Sequence[float] = (0.0, 0.0, 1.0)
    half_length_m: float = 1.0
    half_width_m: float = 0.5
    period_s: float = 10.0
    duration_s: float = math.inf
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre", _vec3("figure-eight centre", self.centre))
        _positive("figure-eight half length", self.half_length_m, "m")
        _positive("figure-eight half width", self.half_width_m, "m")
        _positive("figure-eight period", self.period_s, "s")

    @property
    def start(self) -> tuple[float, float, float]:
        return self.centre  # type: ignore[return-value]

    @property
    def peak_speed_mps(self) -> float:
        w = 2.0 * math.pi / self.period_s
        return w * math.hypot(self.half_length_m, self.half_width_m)

    def __call__(self, t: float) -> PositionReference:
        t = min(max(t, 0.0), self.duration_s)
        w = 2.0 * math.pi / self.period_s
        a, b = self.half_length_m, self.half_width_m
        cx, cy, cz = self.centre  # type: ignore[misc]
        if t >= self.duration_s:
            return _hold((cx + a * math.sin(w * t), cy + b * math.sin(2 * w * t) / 2, cz), self.yaw_rad)
        return PositionReference(
            (cx + a * math.sin(w * t), cy + 0.5 * b * math.sin(2 * w * t), cz),
            (a * w * math.cos(w * t), b * w * math.cos(2 * w * t), 0.0),
            (-a * w * w * math.sin(w * t), -2.0 * b * w * w * math.sin(2 * w * t), 0.0),
            self.yaw_rad)


def takeoff(ground: Sequence[float], height_m: float = 1.0, max_speed_mps: float = 0.3,
            max_accel_mps2: float = 0.5, yaw_rad: float = 0.0) -> MinimumJerkSegment:
    """Vertical climb from ``ground`` to ``height_m`` above it (gentle defaults for a Crazyflie)."""
    g = _vec3("takeoff position", ground)
    _positive("takeoff height", height_m, "m")
    return MinimumJerkSegment(g, (g[0], g[1], g[2] + height_m), max_speed_mps, max_accel_mps2, yaw_rad)


def landing(above: Sequence[float], floor_z_m: float = 0.0, max_speed_mps: float = 0.2,
            max_accel_mps2: float = 0.5, yaw_rad: float = 0.0) -> MinimumJerkSegment:
    """Vertical descent from ``above`` to the floor at ``floor_z_m``."""
    p = _vec3("landing start", above)
    if not p[2] > floor_z_m:
        raise ValueError(f"landing must start above the floor z = {floor_z_m} m, got z = {p[2]} m")
    return MinimumJerkSegment(p, (p[0], p[1], floor_z_m), max_speed_mps, max_accel_mps2, yaw_rad)


@dataclass(frozen=True)
class Waypoints:
    """Rest-to-rest minimum-jerk segments through ``points`` [m], each within the speed and
    acceleration limits, with an optional ``dwell_s`` at each intermediate waypoint."""

    points: Sequence[Sequence[float]]
    max_speed_mps: float = 0.5
    max_accel_mps2: float = 1.0
    dwell_s: float = 0.0
    yaw_rad: float = 0.0
    segments: tuple[MinimumJerkSegment, ...] = field(default=(), init=False)
    starts: tuple[float, ...] = field(default=(), init=False)

    def __post_init__(self) -> None:
        pts = [_vec3(f"waypoint {i}", p) for i, p in enumerate(self.points)]
        if len(pts) < 2:
            raise ValueError(f"waypoints need at least two points, got {len(pts)}")
        if not (math.isfinite(self.dwell_s) and self.dwell_s >= 0.0):
            raise ValueError(f"dwell must be a finite number of seconds >= 0, got {self.dwell_s!r}")
        segs = tuple(MinimumJerkSegment(a, b, self.max_speed_mps, self.max_accel_mps2, self.yaw_rad)
                     for a, b in itertools.pairwise(pts))
        starts, t = [], 0.0
        for s in segs:
            starts.append(t)
            t += s.duration_s + self.dwell_s
        object.__setattr__(self, "points", tuple(pts))
        object.__setattr__(self, "segments", segs)
        object.__setattr__(self, "starts", tuple(starts))

    @property
    def duration_s(self) -> float:
        return self.starts[-1] + self.segments[-1].duration_s

    @property
    def start(self) -> tuple[float, float, float]:
        return self.points[0]  # type: ignore[return-value]

    def __call__(self, t: float) -> PositionReference:
        i = int(np.searchsorted(self.starts, t, side="right")) - 1
        i = min(max(i, 0), len(self.segments) - 1)
        return self.segments[i](t - self.starts[i])
