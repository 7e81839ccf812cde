"""Can the planner and the drone fly a reference trajectory as it is given?

A trajectory that needs more than the MPC's bounds allow is not refused by the MPC: it is flown
smaller and late (measured: a helix of r 0.4 m at 0.5 Hz flown as a 0.135 m circle, 0.23 s
behind, with no warning). So it is refused before it is flown, with the figure that can be flown.
Checked per axis (the MPC's bounds (6.32)-(6.34) are boxes per axis), over the trajectory's motion:

* **speed**: |V_d| ≤ ``max_command_mps`` (the pipeline sets the MPC's velocity and |u| bounds both
  to ``planner.max_speed_mps``);
* **the input the (6.1) model needs**: the discretised model V(k+1) = a V(k) + (1 − a) u(k),
  a = e^{−λ T_s} per axis, follows V_d only with u_k = (V_d(k+1) − a V_d(k)) / (1 − a) (the MPC's
  "model" input reference, ≈ V_d + Λ⁻¹ V̇_d): |u_k| ≤ ``max_command_mps``;
* **its change per planner step**: |u_{k+1} − u_k| ≤ ``delta_u_max_mps`` (MpcConfig.delta_u_max,
  a_max T_s);
* **tilt**: the thrust vector the acceleration needs, atan(|a_xy| / (g + a_z)), at most
  ``tilt_share`` of ``max_tilt_deg`` (the rest is the controller's, for feedback; the same share
  as planning/reference/flight_envelope.py's REFERENCE_TILT_SHARE);
* **yaw rate**: the reference's yaw-rate feedforward |ψ̇_d| at most ``max_yaw_rate_rps`` (the
  command conversion clamps the yaw-rate command there: facing along a tight figure-eight needs
  a |ψ̇| of a ω / b at its ends).

The input and its change are checked for the periodic shapes (helix, figure-eight, any other
callable), where an input beyond the bound is a shape flown smaller and late for as long as it is
flown. Waypoints are rest-to-rest segments (a minimum-jerk profile at 1 m/s²): there the input is
beyond the bound only in a segment's first and last moments, which the planner flies saturated
and a fraction of a second late, on the same path to the same point; they are checked for speed,
tilt and yaw rate (else waypoints at 0.5 m/s, an ordinary request, would be refused).

For a helix the message gives the highest frequency that passes every check at its radius and
climb, for a figure-eight the shortest period at its size, for waypoints the highest speed (each
found by bisection: every check grows with the frequency or speed).

Pure: numpy only; no clock, no I/O; does not import the ground station (a configuration's bounds
are groundstation/config/station_config.py's ``flight_limits``; planning/reference/mission_timeline.py's
``trajectory_problem`` checks a configured trajectory). World frame, z up; SI units.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from groundstation.control.vehicle.params import GRAVITY
from groundstation.planning.reference.reference_trajectories import (
    ALONG_PATH_MIN_SPEED_MPS,
    FigureEight,
    Helix,
    MinimumJerkSegment,
    Waypoints,
)

TILT_SHARE = 0.8
"""Share of ``max_tilt_deg`` the reference's own acceleration may use."""
SAMPLES_PER_PERIOD = 96
SAMPLES_PER_SEGMENT = 48
MAX_GENERIC_SAMPLES = 4000
GENERIC_SPAN_S = 600.0
"""A reference of unknown kind is sampled over at most its first this many seconds."""
TOLERANCE = 1e-6


@dataclass(frozen=True)
class FlightLimits:
    """What a reference may need (module docstring)."""

    max_command_mps: float
    """The MPC's |u| bound per axis [m/s] (and its velocity bound: ``planner.max_speed_mps``)."""
    delta_u_max_mps: float
    """The MPC's |Δu| bound per axis per planner step [m/s]."""
    planner_sample_s: float
    """T_s [s]."""
    response_lambda: tuple[float, float, float]
    """Λ of (6.1) per axis [1/s]."""
    max_tilt_deg: float
    """``safety.max_tilt_deg`` [deg]; the reference may use ``tilt_share`` of it."""
    tilt_share: float = TILT_SHARE
    max_yaw_rate_rps: float = math.inf
    """The yaw-rate command's clamp [rad/s] (inf: not checked)."""

    def __post_init__(self) -> None:
        for name in ("max_command_mps", "delta_u_max_mps", "planner_sample_s", "max_tilt_deg"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"flight limit {name} must be a positive finite number, got {v!r}")
        lam = tuple(float(x) for x in self.response_lambda)
        if len(lam) != 3 or not all(math.isfinite(x) and x > 0 for x in lam):
            raise ValueError(f"flight limit response_lambda must be three positive rates [1/s], "
                             f"got {self.response_lambda!r}")
        object.__setattr__(self, "response_lambda", lam)
        if not (0.0 < self.tilt_share <= 1.0):
            raise ValueError(f"flight limit tilt_share must be in (0, 1], got {self.tilt_share!r}")
        if not (isinstance(self.max_yaw_rate_rps, (int, float)) and self.max_yaw_rate_rps > 0):
            raise ValueError(f"flight limit max_yaw_rate_rps must be a positive number (inf: unchecked), "
                             f"got {self.max_yaw_rate_rps!r}")


@dataclass(frozen=True)
class Needs:
    """The peaks a reference needs, with where (t [s]) and which axis (0, 1, 2)."""

    speed_mps: float
    speed_axis: int
    speed_t: float
    command_mps: float
    command_axis: int
    command_t: float
    delta_u_mps: float
    delta_u_axis: int
    delta_u_t: float
    tilt_deg: float
    tilt_t: float
    yaw_rate_rps: float = 0.0
    yaw_rate_t: float = 0.0


def _vel_acc(reference: Callable, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration (n, 3) of ``reference`` at times ``t`` (n,); vectorised for the
    kinds the station builds (a helix or a figure-eight as its motion, ignoring its end)."""
    if isinstance(reference, Helix):
        w = 2.0 * math.pi * reference.frequency_hz
        r = reference.radius_m
        c, s = np.cos(w * t), np.sin(w * t)
        z = np.zeros_like(t)
        return (np.column_stack([-r * w * s, r * w * c, z + reference.climb_mps]),
                np.column_stack([-r * w * w * c, -r * w * w * s, z]))
    if isinstance(reference, FigureEight):
        w = 2.0 * math.pi / reference.period_s
        a, b = reference.half_length_m, reference.half_width_m
        z = np.zeros_like(t)
        return (np.column_stack([a * w * np.cos(w * t), b * w * np.cos(2 * w * t), z]),
                np.column_stack([-a * w * w * np.sin(w * t), -2.0 * b * w * w * np.sin(2 * w * t), z]))
    if isinstance(reference, (Waypoints, MinimumJerkSegment)):
        segs = reference.segments if isinstance(reference, Waypoints) else (reference,)
        starts = np.asarray(reference.starts if isinstance(reference, Waypoints) else (0.0,))
        dur = np.array([s.duration_s for s in segs])
        d = np.array([np.subtract(s.end, s.start) for s in segs])
        i = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(segs) - 1)
        T = dur[i]
        tau = (t - starts[i]) / T
        inside = (tau > 0.0) & (tau < 1.0)
        tau = np.clip(tau, 0.0, 1.0)
        ds = np.where(inside, 30.0 * tau**2 * (1.0 - tau) ** 2 / T, 0.0)
        dds = np.where(inside, 60.0 * tau * (1.0 - 3.0 * tau + 2.0 * tau**2) / T**2, 0.0)
        return d[i] * ds[:, None], d[i] * dds[:, None]
    refs = [reference(float(x)) for x in t]
    return (np.array([r.velocity for r in refs], float).reshape(-1, 3),
            np.array([r.acceleration for r in refs], float).reshape(-1, 3))


def _yaw_rates(reference: Callable, t: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
    """|ψ̇_d| [rad/s] at ``t``, given the reference's velocity ``v`` and acceleration ``a`` there."""
    mode = getattr(reference, "yaw_mode", "constant")
    if isinstance(reference, (Helix, FigureEight)):
        if mode != "along_path":
            return np.zeros_like(t)
        v2 = v[:, 0] ** 2 + v[:, 1] ** 2
        rate = (v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]) / np.maximum(v2, 1e-12)
        return np.where(v2 < ALONG_PATH_MIN_SPEED_MPS**2, 0.0, np.abs(rate))
    if isinstance(reference, Waypoints):
        if not reference.turns:
            return np.zeros_like(t)
        # each turn's peak (15/8 Δψ / span), at its middle
        return np.array([abs(reference.yaw(float(x))[1]) for x in t])
    if isinstance(reference, MinimumJerkSegment):
        return np.zeros_like(t)
    return np.array([abs(float(reference(float(x)).yaw_rate_rps)) for x in t])


def _times(reference: Callable, duration_s: float, ts: float) -> np.ndarray:
    """Times that cover the reference's extremes: a periodic one over two periods (it repeats), a
    rest-to-rest one around each segment (from 2 T_s before it: u looks ahead), else evenly."""
    period = None
    if isinstance(reference, Helix):
        period = 1.0 / reference.frequency_hz
    elif isinstance(reference, FigureEight):
        period = reference.period_s
    if period is not None:
        span = min(duration_s, 2.0 * period) if duration_s > 0 else 0.0
        n = max(2, math.ceil(SAMPLES_PER_PERIOD * span / period) + 1)
        return np.linspace(0.0, span, n)
    if isinstance(reference, (Waypoints, MinimumJerkSegment)):
        starts = reference.starts if isinstance(reference, Waypoints) else (0.0,)
        segs = reference.segments if isinstance(reference, Waypoints) else (reference,)
        turns = reference.turns if isinstance(reference, Waypoints) else ()
        return np.concatenate([np.linspace(s - 2.0 * ts, s + seg.duration_s, SAMPLES_PER_SEGMENT)
                               for s, seg in zip(starts, segs, strict=True)]
                              + [np.array([b + 0.5 * span for b, span, _, _ in turns])])
    span = min(duration_s, GENERIC_SPAN_S) if math.isfinite(duration_s) else GENERIC_SPAN_S
    n = min(MAX_GENERIC_SAMPLES, max(2, math.ceil(span / (0.25 * ts)) + 1))
    return np.linspace(0.0, max(span, 0.0), n)


def needs(reference: Callable, duration_s: float, limits: FlightLimits) -> Needs:
    """What flying ``reference`` for ``duration_s`` [s] needs (module docstring). A helix or a
    figure-eight is taken as its motion (its stop at the end is the timeline's, not its own)."""
    ts = limits.planner_sample_s
    t = _times(reference, float(duration_s), ts)
    v0, acc = _vel_acc(reference, t)
    v1, _ = _vel_acc(reference, t + ts)
    v2, _ = _vel_acc(reference, t + 2.0 * ts)
    a = np.exp(-np.asarray(limits.response_lambda) * ts)
    u0 = (v1 - a * v0) / (1.0 - a)
    u1 = (v2 - a * v1) / (1.0 - a)
    du = u1 - u0

    def peak(x: np.ndarray) -> tuple[float, int, float]:
        k = int(np.argmax(np.abs(x).max(axis=1)))
        axis = int(np.argmax(np.abs(x[k])))
        return float(abs(x[k, axis])), axis, float(t[k])

    vertical = np.maximum(GRAVITY + acc[:, 2], 1e-9)
    tilt = np.degrees(np.arctan2(np.hypot(acc[:, 0], acc[:, 1]), vertical))
    k = int(np.argmax(tilt))
    rate = _yaw_rates(reference, t, v0, acc) if math.isfinite(limits.max_yaw_rate_rps) else np.zeros_like(t)
    j = int(np.argmax(rate))
    return Needs(*peak(v0), *peak(u0), *peak(du), float(tilt[k]), float(t[k]), float(rate[j]), float(t[j]))


def _input_checked(reference: Callable) -> bool:
    """Whether the input and its change are checked for ``reference`` (module docstring)."""
    return not isinstance(reference, Waypoints)


def _violation(n: Needs, limits: FlightLimits, inputs: bool = True) -> str | None:
    """The first bound ``n`` exceeds, as "needs ... the planner allows ..."; None if none.
    ``inputs``: check the planner input and its change too (:func:`_input_checked`)."""
    axis = "xyz"
    tilt_limit = limits.tilt_share * limits.max_tilt_deg
    if n.speed_mps > limits.max_command_mps + TOLERANCE:
        return (f"needs {n.speed_mps:.2f} m/s along {axis[n.speed_axis]} (t={n.speed_t:.2f} s), the planner "
                f"allows {limits.max_command_mps:.2f} m/s (planner.max_speed_mps)")
    if inputs and n.command_mps > limits.max_command_mps + TOLERANCE:
        return (f"needs a planner input of {n.command_mps:.2f} m/s along {axis[n.command_axis]} "
                f"(t={n.command_t:.2f} s: u = V_d + Λ⁻¹ V̇_d, what the (6.1) response with Λ = "
                f"{limits.response_lambda[n.command_axis]:g}/s needs to follow it), the planner allows "
                f"{limits.max_command_mps:.2f} m/s (planner.max_speed_mps)")
    if inputs and n.delta_u_mps > limits.delta_u_max_mps + TOLERANCE:
        return (f"needs its planner input to change by {n.delta_u_mps:.2f} m/s along "
                f"{axis[n.delta_u_axis]} in one planner step of {limits.planner_sample_s:g} s "
                f"(t={n.delta_u_t:.2f} s), the planner allows {limits.delta_u_max_mps:.2f} m/s a step")
    if n.tilt_deg > tilt_limit + TOLERANCE:
        return (f"needs a tilt of {n.tilt_deg:.1f}° (t={n.tilt_t:.2f} s), more than "
                f"{limits.tilt_share:.0%} of safety.max_tilt_deg = {limits.max_tilt_deg:g}° "
                f"({tilt_limit:.1f}°; the rest is the controller's)")
    if n.yaw_rate_rps > limits.max_yaw_rate_rps + TOLERANCE:
        return (f"needs a yaw rate of {math.degrees(n.yaw_rate_rps):.0f}°/s (t={n.yaw_rate_t:.2f} s), the "
                f"yaw-rate command is limited to {math.degrees(limits.max_yaw_rate_rps):.0f}°/s")
    return None


def _feasible(reference: Callable, duration_s: float, limits: FlightLimits) -> bool:
    return _violation(needs(reference, duration_s, limits), limits, _input_checked(reference)) is None


def _bisect(ok: Callable[[float], bool], good: float, bad: float, steps: int = 40) -> float:
    """The boundary between ``good`` (feasible) and ``bad`` (not), on the feasible side."""
    for _ in range(steps):
        mid = math.sqrt(good * bad) if good > 0 and bad > 0 else 0.5 * (good + bad)
        good, bad = (mid, bad) if ok(mid) else (good, mid)
    return good


def _floor(x: float, digits: int) -> float:
    return math.floor(x * 10**digits) / 10**digits


def _ceil(x: float, digits: int) -> float:
    return math.ceil(x * 10**digits) / 10**digits


def _possible(reference: Callable, duration_s: float, limits: FlightLimits) -> str:
    """What can be flown at this size (module docstring); "" for a kind without a knob."""
    def with_(**changes) -> Callable[[float], bool]:
        name, = changes
        return lambda x: _feasible(dataclasses.replace(reference, **{name: x}), duration_s, limits)

    if isinstance(reference, Helix):
        f = reference.frequency_hz
        ok = with_(frequency_hz=0.0)
        if not ok(f * 1e-3):
            return (f"no frequency flies it at the climb rate {reference.climb_mps:g} m/s (climb_mps): "
                    f"climb slower")
        best = _floor(_bisect(ok, f * 1e-3, f), 3)
        return (f"at this radius ({reference.radius_m:g} m) and climb, at most {best:.3f} Hz "
                f"(frequency_hz, a period of {1.0 / best:.1f} s) fits within the bounds" if best > 0 else
                "slow it down")
    if isinstance(reference, FigureEight):
        p = reference.period_s
        ok = with_(period_s=0.0)
        if not ok(p * 1e3):
            return "no period flies it at this size"
        best = _ceil(_bisect(ok, p * 1e3, p), 2)
        return (f"at this size ({2 * reference.half_length_m:g} x {2 * reference.half_width_m:g} m), a "
                f"period of at least {best:.2f} s (period_s) fits within the bounds")
    if isinstance(reference, Waypoints):
        v = reference.max_speed_mps
        ok = with_(max_speed_mps=0.0)
        if not ok(v * 1e-3):
            return "no speed flies it"
        best = _floor(_bisect(ok, v * 1e-3, v), 3)
        return f"at most {best:.3f} m/s (max_speed_mps) fits within the bounds"
    return "make it slower or gentler"


def _describe(reference: Callable) -> str:
    if isinstance(reference, Helix):
        return (f"helix (radius {reference.radius_m:g} m, {reference.frequency_hz:g} Hz, climb "
                f"{reference.climb_mps:g} m/s)")
    if isinstance(reference, FigureEight):
        return (f"figure-eight ({2 * reference.half_length_m:g} x {2 * reference.half_width_m:g} m, period "
                f"{reference.period_s:g} s)")
    if isinstance(reference, Waypoints):
        return f"waypoints at {reference.max_speed_mps:g} m/s"
    return "trajectory"


def check_trajectory(reference: Callable, duration_s: float, limits: FlightLimits) -> str | None:
    """None when ``reference`` (a planning/reference/reference_trajectories.py trajectory, or any callable
    t → PositionReference) flown for ``duration_s`` [s] is within ``limits``; else a message
    naming what it needs, the bound, and what can be flown at this size (module docstring), e.g.
    "helix (radius 0.5 m, 0.4 Hz, climb 0 m/s) needs 1.26 m/s along y (t=0.00 s), the planner
    allows 1.00 m/s (planner.max_speed_mps): at this radius (0.5 m) and climb, at most 0.198 Hz ..."."""
    if not (isinstance(duration_s, (int, float)) and duration_s >= 0 and not math.isnan(duration_s)):
        return f"trajectory duration must be a number of seconds >= 0, got {duration_s!r}"
    problem = _violation(needs(reference, float(duration_s), limits), limits, _input_checked(reference))
    if problem is None:
        return None
    return f"{_describe(reference)} {problem}: {_possible(reference, float(duration_s), limits)}"


__all__: Sequence[str] = ("FlightLimits", "Needs", "check_trajectory", "needs")
