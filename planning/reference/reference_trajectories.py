"""Reference trajectories: the global planner's output Tr_d(t) (SPEC §5.1).

Each trajectory is a pure function of time t [s] (from the start of the trajectory) returning a
:class:`groundstation.control.position.position_smc.PositionReference` — position [m], velocity [m/s] and
acceleration
[m/s²] in the world frame (z up) and yaw [rad]. Positions are continuous and differentiable
inside every trajectory; before t = 0 a trajectory holds its start, after its end its final point
at rest (``duration_s`` is ``math.inf`` for the periodic ones).

Segments between two points use the quintic minimum-jerk profile
s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ (zero velocity and acceleration at both ends), whose peak speed is
15/8 · L/T; the duration of each segment is chosen so that peak speed stays at or under the
speed limit, and its peak acceleration 10/√3 · L/T² at or under the acceleration limit.
The thesis's helix is SPEC §2.6 (radius 0.2 m, 0.2 Hz, climb 0.1 m/s; phase and centre are
not given [A-17], here phase 0 about the given centre).

Joints between pieces whose ends move (a transfer into a helix that starts at speed, a helix's end
brought to rest) are :class:`JoinSegment` quintics, one per axis and one for yaw, that take both
end states (position, velocity, acceleration; yaw, yaw rate, yaw acceleration) exactly, so a
timeline built from them is continuous in position, velocity and acceleration (and in yaw and yaw
rate) at every joint; :func:`join` picks the shortest duration within the speed, acceleration and
yaw-rate limits, :func:`come_to_rest` the free-end (quartic) stop from a moving state.

Yaw [rad] is wrapped to (−π, π]; ``yaw_rate_rps`` [rad/s] is its derivative (right-handed about
world z). ``yaw_mode`` ``"constant"`` holds ``yaw_rad``; ``"along_path"`` faces the horizontal
velocity, ψ = atan2(v_y, v_x), ψ̇ = (v_x a_y − v_y a_x) / (v_x² + v_y²), and keeps the last heading
where the horizontal speed is under ``ALONG_PATH_MIN_SPEED_MPS`` (a hover, a vertical segment).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from groundstation.control.position.position_smc import PositionReference

_MIN_JERK_PEAK_SPEED = 15.0 / 8.0
_MIN_JERK_PEAK_ACCEL = 10.0 / math.sqrt(3.0)
YAW_MODES = ("constant", "along_path")
ALONG_PATH_MIN_SPEED_MPS = 0.02
"""Below this horizontal speed [m/s] the path has no usable direction: the heading is kept."""
JOIN_ACCEL_MPS2 = 0.5
"""Default acceleration limit [m/s²] of joins and stops: with Λ = 1/s the (6.1) model needs
u = v + Λ⁻¹ a, so a transfer at 0.4 m/s stays inside a 1 m/s |u| bound."""
JOIN_YAW_RATE_RPS = math.radians(45.0)
"""Default peak yaw rate [rad/s] of a turn in a join: half the command conversion's 90 °/s limit,
the rest is the yaw loop's feedback."""
WAYPOINT_TURN_SHARE = 0.25
"""Along the path through waypoints, the heading turns from one segment's direction to the next's
over the last and the first this share of the two segments (and the dwell between them), where
the minimum-jerk speed is low: continuous yaw and yaw rate, no turn on the spot at rest."""


def wrap_angle(angle_rad: float) -> float:
    """``angle_rad`` wrapped to (−π, π]."""
    a = math.remainder(float(angle_rad), 2.0 * math.pi)
    return math.pi if a == -math.pi else a


def _yaw_mode(name: str, mode: str, yaw_rad: float) -> None:
    if mode not in YAW_MODES:
        raise ValueError(f"{name} yaw_mode must be 'constant' or 'along_path', got {mode!r}")
    if not math.isfinite(float(yaw_rad)):
        raise ValueError(f"{name} yaw must be a finite number of radians, got {yaw_rad!r}")


def _along(vx: float, vy: float, ax: float, ay: float, keep: float) -> tuple[float, float]:
    """(ψ, ψ̇) facing the horizontal velocity; ``keep`` [rad] with rate 0 when nearly at rest."""
    v2 = vx * vx + vy * vy
    if v2 < ALONG_PATH_MIN_SPEED_MPS**2:
        return keep, 0.0
    return math.atan2(vy, vx), (vx * ay - vy * ax) / v2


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
    return PositionReference(tuple(position), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), yaw, 0.0)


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
    """SPEC §2.6: P_d = c + [r cos 2πft, r sin 2πft, v_z t] with analytic V_d and V̇_d.

    ``yaw_mode`` "along_path": ψ = 2πft + π/2 (the tangent), ψ̇ = 2πf; "constant": ``yaw_rad``."""

    centre: Sequence[float] = (0.0, 0.0, 0.0)
    radius_m: float = 0.2
    frequency_hz: float = 0.2
    climb_mps: float = 0.1
    duration_s: float = math.inf
    yaw_rad: float = 0.0
    yaw_mode: str = "constant"

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre", _vec3("helix centre", self.centre))
        _positive("helix radius", self.radius_m, "m")
        _positive("helix frequency", self.frequency_hz, "Hz")
        if not math.isfinite(self.climb_mps):
            raise ValueError(f"helix climb rate must be finite (m/s), got {self.climb_mps!r}")
        _yaw_mode("helix", self.yaw_mode, self.yaw_rad)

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
        vx, vy, ax, ay = -r * w * s, r * w * c, -r * w * w * c, -r * w * w * s
        yaw, rate = self.yaw_rad, 0.0
        if self.yaw_mode == "along_path":
            yaw, rate = _along(vx, vy, ax, ay, self.yaw_rad)
        return PositionReference(
            (cx + r * c, cy + r * s, cz + self.climb_mps * t),
            (vx, vy, self.climb_mps) if moving else (0.0, 0.0, 0.0),
            (ax, ay, 0.0) if moving else (0.0, 0.0, 0.0),
            yaw, rate if moving else 0.0)


@dataclass(frozen=True)
class FigureEight:
    """Lemniscate of Gerono in the horizontal plane through ``centre``:
    x = c_x + a sin ωt, y = c_y + (b/2) sin 2ωt, ω = 2π / period. Starts at the centre.

    Its horizontal speed never vanishes (cos ωt and cos 2ωt are never both zero), so
    ``yaw_mode`` "along_path" always has a direction."""

    centre: Sequence[float] = (0.0, 0.0, 1.0)
    half_length_m: float = 1.0
    half_width_m: float = 0.5
    period_s: float = 10.0
    duration_s: float = math.inf
    yaw_rad: float = 0.0
    yaw_mode: str = "constant"

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre", _vec3("figure-eight centre", self.centre))
        _positive("figure-eight half length", self.half_length_m, "m")
        _positive("figure-eight half width", self.half_width_m, "m")
        _positive("figure-eight period", self.period_s, "s")
        _yaw_mode("figure-eight", self.yaw_mode, self.yaw_rad)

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
        vx, vy = a * w * math.cos(w * t), b * w * math.cos(2 * w * t)
        ax, ay = -a * w * w * math.sin(w * t), -2.0 * b * w * w * math.sin(2 * w * t)
        yaw, rate = self.yaw_rad, 0.0
        if self.yaw_mode == "along_path":
            yaw, rate = _along(vx, vy, ax, ay, self.yaw_rad)
        position = (cx + a * math.sin(w * t), cy + 0.5 * b * math.sin(2 * w * t), cz)
        if t >= self.duration_s:
            return _hold(position, yaw)
        return PositionReference(position, (vx, vy, 0.0), (ax, ay, 0.0), yaw, rate)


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
    acceleration limits, with an optional ``dwell_s`` at each intermediate waypoint.

    ``yaw_mode`` "along_path": each segment faces its horizontal direction (a vertical one keeps
    the previous heading; before the first horizontal one, ``yaw_rad``); between two segments the
    heading turns the short way by a minimum-jerk profile over the last and first
    ``WAYPOINT_TURN_SHARE`` of them and the dwell between (``turns``); where that is too short for
    a peak yaw rate of ``JOIN_YAW_RATE_RPS``, the drone waits at the corner until it fits."""

    points: Sequence[Sequence[float]]
    max_speed_mps: float = 0.5
    max_accel_mps2: float = 1.0
    dwell_s: float = 0.0
    yaw_rad: float = 0.0
    yaw_mode: str = "constant"
    segments: tuple[MinimumJerkSegment, ...] = field(default=(), init=False)
    starts: tuple[float, ...] = field(default=(), init=False)
    headings: tuple[float, ...] = field(default=(), init=False)
    """Each segment's heading [rad] (all ``yaw_rad`` for "constant")."""
    turns: tuple[tuple[float, float, float, float], ...] = field(default=(), init=False)
    """(start [s], duration [s], from heading [rad], turn [rad, short way]) of each turn, in order."""

    def __post_init__(self) -> None:
        pts = [_vec3(f"waypoint {i}", p) for i, p in enumerate(self.points)]
        if len(pts) < 2:
            raise ValueError(f"waypoints need at least two points, got {len(pts)}")
        if not (math.isfinite(self.dwell_s) and self.dwell_s >= 0.0):
            raise ValueError(f"dwell must be a finite number of seconds >= 0, got {self.dwell_s!r}")
        _yaw_mode("waypoints", self.yaw_mode, self.yaw_rad)
        segs = tuple(MinimumJerkSegment(a, b, self.max_speed_mps, self.max_accel_mps2, self.yaw_rad)
                     for a, b in itertools.pairwise(pts))
        headings, heading = [], float(self.yaw_rad)
        for a, b in itertools.pairwise(pts):
            if self.yaw_mode == "along_path" and math.hypot(b[0] - a[0], b[1] - a[1]) > 1e-6:
                heading = math.atan2(b[1] - a[1], b[0] - a[0])
            headings.append(heading)
        deltas = [wrap_angle(b - a) for a, b in itertools.pairwise(headings)]
        starts, t = [], 0.0
        for i, s in enumerate(segs):
            starts.append(t)
            t += s.duration_s + self.dwell_s
            if i < len(deltas):
                # a corner waits until the turn fits at the join yaw rate (peak 15/8 Δψ / span)
                need = _MIN_JERK_PEAK_SPEED * abs(deltas[i]) / JOIN_YAW_RATE_RPS
                have = WAYPOINT_TURN_SHARE * (s.duration_s + segs[i + 1].duration_s) + self.dwell_s
                t += max(0.0, need - have)
        turns = []
        for i, delta in enumerate(deltas):
            if abs(delta) > 1e-12:
                begin = starts[i] + (1.0 - WAYPOINT_TURN_SHARE) * segs[i].duration_s
                end = starts[i + 1] + WAYPOINT_TURN_SHARE * segs[i + 1].duration_s
                turns.append((begin, end - begin, headings[i], delta))
        object.__setattr__(self, "points", tuple(pts))
        object.__setattr__(self, "segments", segs)
        object.__setattr__(self, "starts", tuple(starts))
        object.__setattr__(self, "headings", tuple(headings))
        object.__setattr__(self, "turns", tuple(turns))

    @property
    def duration_s(self) -> float:
        return self.starts[-1] + self.segments[-1].duration_s

    @property
    def start(self) -> tuple[float, float, float]:
        return self.points[0]  # type: ignore[return-value]

    def yaw(self, t: float) -> tuple[float, float]:
        """(ψ [rad], ψ̇ [rad/s]) at ``t``."""
        heading = self.headings[0]
        for begin, span, frm, delta in self.turns:
            if t < begin:
                break
            if t < begin + span:
                tau = (t - begin) / span
                s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
                ds = 30.0 * tau * tau * (1.0 - tau) ** 2 / span
                return wrap_angle(frm + s * delta), ds * delta
            heading = frm + delta
        return wrap_angle(heading), 0.0

    def __call__(self, t: float) -> PositionReference:
        i = int(np.searchsorted(self.starts, t, side="right")) - 1
        i = min(max(i, 0), len(self.segments) - 1)
        ref = self.segments[i](t - self.starts[i])
        if not self.turns and self.headings[0] == self.yaw_rad:
            return ref
        yaw, rate = self.yaw(t)
        return PositionReference(ref.position, ref.velocity, ref.acceleration, yaw, rate)


def _quintic(x0: float, v0: float, a0: float, x1: float, v1: float, a1: float,
             T: float) -> tuple[float, float, float, float, float, float]:
    """Coefficients c_0..c_5 of x(τ) = Σ c_k τ^k, τ = t/T ∈ [0, 1], taking (x, ẋ, ẍ) from
    (x0, v0, a0) at τ = 0 to (x1, v1, a1) at τ = 1 (the minimum-jerk curve between the two)."""
    c1, c2 = v0 * T, 0.5 * a0 * T * T
    p = x1 - x0 - c1 - c2
    v = v1 * T - c1 - 2.0 * c2
    a = a1 * T * T - 2.0 * c2
    return (x0, c1, c2, 10.0 * p - 4.0 * v + 0.5 * a, -15.0 * p + 7.0 * v - a, 6.0 * p - 3.0 * v + 0.5 * a)


@dataclass(frozen=True)
class JoinSegment:
    """A joint between two moving states: per axis (and for yaw) the quintic from ``start``'s
    position, velocity and acceleration (yaw, yaw rate and ``start_yaw_accel``) to ``end``'s over
    ``duration_s``; the yaw turns the short way (its end is taken modulo 2π nearest the start).
    Before t = 0 it gives ``start``, after its end ``end`` (each as given, with its motion)."""

    start: PositionReference
    end: PositionReference
    duration_s: float
    start_yaw_accel: float = 0.0
    end_yaw_accel: float = 0.0
    coefficients: tuple[tuple[float, ...], ...] = field(default=(), init=False)

    def __post_init__(self) -> None:
        _positive("join duration", self.duration_s, "s")
        rows = []
        for name, ref in (("join start", self.start), ("join end", self.end)):
            vals = [*ref.position, *ref.velocity, *ref.acceleration, ref.yaw_rad,
                    ref.yaw_rate_rps]
            if len(vals) != 11 or not all(math.isfinite(float(x)) for x in vals):
                raise ValueError(f"{name} must be a finite position, velocity, acceleration and yaw, "
                                 f"got {ref!r}")
        T = self.duration_s
        s, e = self.start, self.end
        for k in range(3):
            rows.append(_quintic(float(s.position[k]), float(s.velocity[k]), float(s.acceleration[k]),
                                 float(e.position[k]), float(e.velocity[k]), float(e.acceleration[k]), T))
        y0 = float(s.yaw_rad)
        y1 = y0 + wrap_angle(float(e.yaw_rad) - y0)
        rows.append(_quintic(y0, float(s.yaw_rate_rps), float(self.start_yaw_accel),
                             y1, float(e.yaw_rate_rps), float(self.end_yaw_accel), T))
        object.__setattr__(self, "coefficients", tuple(rows))

    def __call__(self, t: float) -> PositionReference:
        T = self.duration_s
        if t <= 0.0:
            return self.start
        if t >= T:
            return self.end
        tau = t / T
        out = []
        for c0, c1, c2, c3, c4, c5 in self.coefficients:
            x = c0 + tau * (c1 + tau * (c2 + tau * (c3 + tau * (c4 + tau * c5))))
            v = (c1 + tau * (2.0 * c2 + tau * (3.0 * c3 + tau * (4.0 * c4 + tau * 5.0 * c5)))) / T
            a = (2.0 * c2 + tau * (6.0 * c3 + tau * (12.0 * c4 + tau * 20.0 * c5))) / (T * T)
            out.append((x, v, a))
        (x, vx, ax), (y, vy, ay), (z, vz, az), (psi, rate, _) = out
        return PositionReference((x, y, z), (vx, vy, vz), (ax, ay, az), wrap_angle(psi), rate)


_JOIN_TAUS = np.linspace(0.0, 1.0, 81)
"""Where a join's peaks are looked for (1/80 of its duration apart: a peak is met to about 0.1 %)."""


_JOIN_POWERS = _JOIN_TAUS[None, :] ** np.arange(5)[:, None]                    # (5, m): τ^k
_JOIN_D1 = np.arange(1, 6, dtype=float)
_JOIN_D2 = np.arange(1, 5, dtype=float)


def _join_peaks(c: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Peak speed [m/s], acceleration [m/s²] and |yaw rate| [rad/s] of quintics with coefficients
    ``c`` (n, 4, 6) and durations ``T`` (n,), sampled at ``_JOIN_TAUS``."""
    dc = c[..., 1:] * _JOIN_D1                                                  # (n, 4, 5)
    ddc = dc[..., 1:] * _JOIN_D2                                                # (n, 4, 4)
    v = dc @ _JOIN_POWERS                                                       # (n, 4, m) · T
    a = ddc @ _JOIN_POWERS[:4]                                                  # (n, 4, m) · T²
    speed = np.sqrt(np.einsum("nam,nam->nm", v[:, :3], v[:, :3]).max(axis=1)) / T
    accel = np.sqrt(np.einsum("nam,nam->nm", a[:, :3], a[:, :3]).max(axis=1)) / (T * T)
    return speed, accel, np.abs(v[:, 3]).max(axis=1) / T


def join(start: PositionReference, end: PositionReference, max_speed_mps: float,
         max_accel_mps2: float = JOIN_ACCEL_MPS2, max_yaw_rate_rps: float = JOIN_YAW_RATE_RPS,
         start_yaw_accel: float = 0.0, end_yaw_accel: float = 0.0,
         free_end: bool = False) -> JoinSegment:
    """The shortest :class:`JoinSegment` from ``start`` to ``end`` whose speed stays within
    max(``max_speed_mps``, |v| at either end), acceleration within max(``max_accel_mps2``, |a| at
    either end) and yaw rate within max(``max_yaw_rate_rps``, |ψ̇| at either end); when none of
    the durations tried (0.05-300 s) meets all three, the one that exceeds them least.

    ``free_end``: ``end`` gives only the final velocity, acceleration and yaw rate; its position
    and yaw are where the minimum-jerk curve with a free end arrives, x0 + v0 T/2 + a0 T²/12 (a
    quartic: the stop from a moving state, :func:`come_to_rest`)."""
    vmax = _positive("join speed limit", max_speed_mps, "m/s")
    amax = _positive("join acceleration limit", max_accel_mps2, "m/s²")
    wmax = _positive("join yaw-rate limit", max_yaw_rate_rps, "rad/s")
    rate0, rate1 = float(start.yaw_rate_rps), float(end.yaw_rate_rps)
    p0, v0, a0 = (np.asarray(x, float) for x in (start.position, start.velocity, start.acceleration))
    p1, v1, a1 = (np.asarray(x, float) for x in (end.position, end.velocity, end.acceleration))
    y0 = float(start.yaw_rad)
    y1 = y0 + wrap_angle(float(end.yaw_rad) - y0)
    x0 = np.append(p0, y0)
    d0 = np.append(v0, rate0)
    dd0 = np.append(a0, start_yaw_accel)
    d1 = np.append(v1, rate1)
    dd1 = np.append(a1, end_yaw_accel)
    if not all(np.all(np.isfinite(x)) for x in (x0, d0, dd0, d1, dd1, p1)) or not math.isfinite(y1):
        raise ValueError(f"a join needs finite end states, got {start!r} and {end!r}")
    vlim = max(vmax, float(np.linalg.norm(v0)), float(np.linalg.norm(v1)))
    alim = max(amax, float(np.linalg.norm(a0)), float(np.linalg.norm(a1)))
    wlim = max(wmax, abs(rate0), abs(rate1))

    def ends(T: np.ndarray) -> np.ndarray:
        if free_end:
            return x0[None, :] + d0[None, :] * T[:, None] / 2.0 + dd0[None, :] * T[:, None] ** 2 / 12.0
        return np.broadcast_to(np.append(p1, y1), (T.size, 4))

    def excess(T: np.ndarray) -> np.ndarray:
        x1 = ends(T)
        TT = T[:, None]
        c1, c2 = d0 * TT, 0.5 * dd0 * TT * TT
        p = x1 - x0 - c1 - c2
        v = d1 * TT - c1 - 2.0 * c2
        a = dd1 * TT * TT - 2.0 * c2
        c = np.stack([np.broadcast_to(x0, p.shape), c1, c2, 10 * p - 4 * v + 0.5 * a,
                      -15 * p + 7 * v - a, 6 * p - 3 * v + 0.5 * a], axis=-1)
        speed, accel, rate = _join_peaks(c, T)
        return np.maximum(np.maximum(speed / vlim, accel / alim), rate / wlim)

    # the shortest duration that fits: a geometric grid (0.05-300 s, 10 % apart), then twice a
    # finer grid between the last one too short and the first that fits (to 0.1 / 64² ≈ 2.4e-5)
    grid = 0.05 * 1.1 ** np.arange(0, 92)
    grid = grid[grid <= 300.0]
    with np.errstate(over="ignore", invalid="ignore"):   # absurd (huge) end states: refused later
        ex = np.nan_to_num(excess(grid), nan=math.inf)
        ok = np.flatnonzero(ex <= 1.0 + 1e-9)
        if ok.size:
            k = int(ok[0])
            T = float(grid[k])
            lo = float(grid[k - 1]) if k > 0 else T
            for _ in range(2 if k > 0 else 0):
                fine = np.linspace(lo, T, 65)
                fits = np.flatnonzero(np.nan_to_num(excess(fine), nan=math.inf) <= 1.0 + 1e-9)
                j = int(fits[0])                           # the last one (T) fits
                lo, T = float(fine[max(j - 1, 0)]), float(fine[j])
        else:
            T = float(grid[int(np.argmin(ex))])
    if free_end:
        x1 = ends(np.array([T]))[0]
        end = PositionReference(tuple(float(x) for x in x1[:3]), tuple(float(x) for x in v1),
                                tuple(float(x) for x in a1), wrap_angle(float(x1[3])), rate1)
    return JoinSegment(start, end, T, float(start_yaw_accel), float(end_yaw_accel))


def come_to_rest(state: PositionReference, max_accel_mps2: float = JOIN_ACCEL_MPS2,
                 max_yaw_rate_rps: float = JOIN_YAW_RATE_RPS, yaw_accel: float = 0.0) -> JoinSegment:
    """Bring a moving ``state`` to rest with continuous velocity and acceleration (and yaw rate):
    the free-end minimum-jerk stop (:func:`join` with ``free_end``); it ends where it stops."""
    rest = PositionReference(tuple(state.position), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), state.yaw_rad, 0.0)
    speed = float(np.linalg.norm(np.asarray(state.velocity, float)))
    return join(state, rest, max(speed, 1e-3), max_accel_mps2, max_yaw_rate_rps,
                start_yaw_accel=yaw_accel, free_end=True)


def is_at_rest(ref: PositionReference, tol: float = 1e-9) -> bool:
    """Velocity, acceleration and yaw rate all (numerically) zero."""
    return (max(abs(float(x)) for x in (*ref.velocity, *ref.acceleration)) <= tol
            and abs(float(ref.yaw_rate_rps)) <= tol)


def yaw_acceleration(reference, t: float, h: float = 1e-4) -> float:
    """ψ̈ [rad/s²] of ``reference`` at ``t`` by a one-sided difference of its yaw rate (forward:
    the start of a trajectory is its first instant)."""
    r0 = float(reference(t).yaw_rate_rps)
    r1 = float(reference(t + h).yaw_rate_rps)
    return (r1 - r0) / h
