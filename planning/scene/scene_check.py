"""Configuration-time validation of a planner scene: reference, goal, obstacles and planes.

Bad input — a reference outside the geofence, a goal inside an obstacle, overlapping obstacles,
more obstacles than the planner was sized for — is a mistake in how the scene was written down,
known before the drone leaves the ground. :func:`check_scene` finds it then and raises a
:class:`SceneError` that names the offending value and what was expected.

Why at configuration time. At run time :meth:`groundstation.planning.mpc.obstacle_mpc.ObstacleMpc.solve` never
raises, on purpose: it is inside the control loop, and a flying drone must always get a command.
It handles the same situations by softening or giving up: a reference point on the wrong side of a
plane or inside an inflated ellipsoid only makes the slacks (6.29) open (``soft``), so the drone
stops at the wall or on the obstacle's surface while the tracking error grows; too many obstacles
or unusable input give the brake-to-hover ``fallback`` with a ``reason``. Both are correct run-time
behaviour, but in a flight they look like a drone that hovers somewhere for no visible reason.
The checks here catch the deterministic part up front, with a clear message, and are cheap because
they run once per scene and not per tick.

The tests use exactly the run-time constraint sets, so that a scene that passes has no reference
sample the hard constraints exclude:

* planes (6.27): the drone's own sphere of radius r_d on the allowed side,
  n̂ᵀ(P − P_op) ≥ r_d (:meth:`Plane.halfspace` margin ≥ 0);
* ellipsoids (6.24)–(6.26): P outside the ellipsoid inflated as the MPC's hard constraint does,
  φ(P) = (P − c)ᵀ M (P − c) ≥ 1 with M = ``Ellipsoid.shape_matrix(r_d, sf_con)``;
* overlapping ellipsoids: the planner linearises each ellipsoid on its own, at the tangent plane
  on the ray from its centre through the predicted point. In the pocket where two inflated
  ellipsoids overlap, these tangent half-spaces can together exclude every point near the drone,
  which traps it (slack open) between the two obstacles instead of letting it go round them. Such
  a pair should be merged into one enclosing ellipsoid or moved apart.

The test for two ellipsoids {φ₁ ≤ 1} and {φ₂ ≤ 1} is the separating function
K(t) = min_x [t φ₁(x) + (1 − t) φ₂(x)], t ∈ (0, 1), a concave function in closed form (the
minimiser is x* = (t M₁ + (1 − t) M₂)⁻¹ (t M₁ c₁ + (1 − t) M₂ c₂)). By convex duality
max_t K(t) = min_x max(φ₁(x), φ₂(x)), so the ellipsoids are disjoint iff max_t K(t) > 1, and
√(max_t K) is the factor by which both could be scaled about their centres until they touch.

Not checked here: other agents (they move; the planner's agent constraints are for run time), and
whether the drone can follow the reference dynamically — only the reference samples themselves.
Pure: numpy and scipy only, no I/O.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence

import numpy as np
from scipy.optimize import minimize_scalar

from groundstation.control.position.position_smc import PositionReference
from groundstation.planning.scene.obstacles import (
    CRAZYFLIE_HALF_SIZE_M,
    SF_CONSTRAINT,
    Ellipsoid,
    Plane,
    plane_name,
)

FloatArray = np.ndarray

#: Grid of t in (0, 1) for the separating function, refined by a bounded scalar search.
_SEPARATION_GRID = 400
#: Upper bound on the number of reference samples (a guard against a typo in the step or duration).
_MAX_SAMPLES = 2_000_000


class SceneError(ValueError):
    """A planner scene that cannot be flown as written. ``problems`` lists every problem found."""

    def __init__(self, problems: Sequence[str]) -> None:
        self.problems: tuple[str, ...] = tuple(problems)
        if len(self.problems) == 1:
            message = self.problems[0]
        else:
            message = f"{len(self.problems)} problems in the scene:\n" + "\n".join(
                f"  - {p}" for p in self.problems)
        super().__init__(message)


def _fmt(v: Sequence[float]) -> str:
    return "(" + ", ".join(f"{round(float(x), 3) + 0.0:.3f}" for x in v) + ")"   # no "-0.000"


def sample_reference(reference: Callable[[float], PositionReference], duration_s: float,
                     step_s: float = 0.05) -> FloatArray:
    """Positions of ``reference`` at t = 0, step, 2 step, … and at t = ``duration_s`` itself [s].

    Returns (N, 4) rows [t, x, y, z] (s, m, world frame). The last row is the goal. For periodic
    or open-ended trajectories (``duration_s`` = ∞ on the object) pass the span you mean to fly."""
    try:
        duration_s, step_s = float(duration_s), float(step_s)
    except (TypeError, ValueError) as exc:
        raise SceneError([f"duration and step must be numbers of seconds, got {duration_s!r}, "
                          f"{step_s!r}"]) from exc
    if not (math.isfinite(duration_s) and duration_s >= 0.0):
        raise SceneError([f"sampling duration must be a finite number of seconds >= 0, got {duration_s!r}"
                          " (for an open-ended trajectory pass the span to check)"])
    if not (math.isfinite(step_s) and step_s > 0.0):
        raise SceneError([f"sampling step must be a positive finite number of seconds, got {step_s!r}"])
    n = math.floor(duration_s / step_s)
    if n + 2 > _MAX_SAMPLES:
        raise SceneError([f"{duration_s} s at a step of {step_s} s is more than {_MAX_SAMPLES} samples; "
                          "use a larger step"])
    times = np.arange(n + 1) * step_s
    times = times[times < duration_s - 1e-9 * max(step_s, 1.0)]
    times = np.append(times, duration_s)
    out = np.empty((times.size, 4))
    out[:, 0] = times
    for i, t in enumerate(times):
        p = np.asarray(reference(float(t)).position, dtype=float).reshape(-1)
        if p.shape != (3,):
            raise SceneError([f"reference at t={t:.3f} s returned a position of {p.size} values, "
                              "expected 3 (x, y, z in m)"])
        out[i, 1:] = p
    return out


def _interior_minimiser(m1: FloatArray, c1: FloatArray, m2: FloatArray, c2: FloatArray,
                        t: float) -> FloatArray:
    a = t * m1 + (1.0 - t) * m2
    return np.linalg.solve(a, t * m1 @ c1 + (1.0 - t) * m2 @ c2)


def separating_value(m1: FloatArray, c1: Sequence[float], m2: FloatArray, c2: Sequence[float],
                     t: float) -> float:
    """K(t) = min_x [t φ₁(x) + (1 − t) φ₂(x)] for φᵢ(x) = (x − cᵢ)ᵀ Mᵢ (x − cᵢ), t ∈ (0, 1)."""
    c1, c2 = np.asarray(c1, float), np.asarray(c2, float)
    x = _interior_minimiser(m1, c1, m2, c2, t)
    d1, d2 = x - c1, x - c2
    return float(t * (d1 @ m1 @ d1) + (1.0 - t) * (d2 @ m2 @ d2))


def ellipsoid_separation(m1: FloatArray, c1: Sequence[float], m2: FloatArray,
                         c2: Sequence[float]) -> float:
    """max_{t ∈ (0,1)} K(t) = min_x max(φ₁(x), φ₂(x)); > 1 iff {φ₁ ≤ 1} and {φ₂ ≤ 1} are disjoint.

    Vectorised on a grid of t, then refined by a bounded scalar search around the best grid point
    (K is concave in t, so the refinement finds the maximum to the solver's tolerance)."""
    m1, m2 = np.asarray(m1, float), np.asarray(m2, float)
    c1, c2 = np.asarray(c1, float), np.asarray(c2, float)
    ts = np.linspace(0.0, 1.0, _SEPARATION_GRID + 2)[1:-1]
    a = ts[:, None, None] * m1 + (1.0 - ts)[:, None, None] * m2
    b = ts[:, None] * (m1 @ c1) + (1.0 - ts)[:, None] * (m2 @ c2)
    x = np.linalg.solve(a, b[:, :, None])[:, :, 0]
    d1, d2 = x - c1, x - c2
    k = ts * np.einsum("na,ab,nb->n", d1, m1, d1) + (1.0 - ts) * np.einsum("na,ab,nb->n", d2, m2, d2)
    i = int(np.argmax(k))
    best = float(k[i])
    h = 1.0 / (_SEPARATION_GRID + 1)
    lo, hi = max(ts[i] - h, 1e-12), min(ts[i] + h, 1.0 - 1e-12)
    res = minimize_scalar(lambda t: -separating_value(m1, c1, m2, c2, t), bounds=(lo, hi),
                          method="bounded", options={"xatol": 1e-10})
    if res.success and math.isfinite(res.fun):
        best = max(best, -float(res.fun))
    return best


def _real(x: object) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _check_inputs(samples: object, ellipsoids: Sequence[Ellipsoid], planes: Sequence[Plane],
                  self_radius_m: float, safety_factor: float, max_ellipsoids: int | None,
                  max_planes: int | None) -> tuple[FloatArray | None, FloatArray]:
    problems: list[str] = []
    try:
        arr = np.asarray(samples, dtype=float)
    except (TypeError, ValueError) as exc:
        raise SceneError([f"reference samples must be numbers, (N, 4) [t, x, y, z] or (N, 3) [x, y, z]: "
                          f"{exc}"]) from exc
    if arr.ndim != 2 or arr.shape[1] not in (3, 4) or arr.shape[0] < 1:
        raise SceneError([f"reference samples must have shape (N, 4) [t, x, y, z] or (N, 3) [x, y, z] "
                          f"with N >= 1, got shape {arr.shape}"])
    bad = ~np.all(np.isfinite(arr), axis=1)
    if np.any(bad):
        rows = np.flatnonzero(bad)
        raise SceneError([f"reference samples must be finite: {rows.size} of {arr.shape[0]} rows are not, "
                          f"first row {int(rows[0])} = {arr[rows[0]].tolist()}"])
    times = arr[:, 0] if arr.shape[1] == 4 else None
    points = arr[:, -3:]
    if not (_real(self_radius_m) and math.isfinite(self_radius_m) and self_radius_m >= 0):
        problems.append(f"self radius must be a finite number >= 0 m, got {self_radius_m!r}")
    if not (_real(safety_factor) and math.isfinite(safety_factor) and safety_factor > 0):
        problems.append(f"safety factor must be a positive finite number, got {safety_factor!r}")
    for i, e in enumerate(ellipsoids):
        if not isinstance(e, Ellipsoid):
            problems.append(f"ellipsoid {i} must be a groundstation.planning.scene.obstacles.Ellipsoid, "
                            f"got {type(e).__name__}")
    for j, p in enumerate(planes):
        if not isinstance(p, Plane):
            problems.append(f"plane {j} must be a groundstation.planning.scene.obstacles.Plane, "
                            f"got {type(p).__name__}")
    for kind, n, limit in (("ellipsoids", len(ellipsoids), max_ellipsoids),
                           ("planes", len(planes), max_planes)):
        if limit is not None and n > limit:
            problems.append(f"{n} {kind} but the planner takes at most {limit} "
                            f"(ObstacleMpcConfig.max_{kind}); merge or drop {n - limit}, or raise the limit")
    if problems:
        raise SceneError(problems)
    return times, points


def _where(i: int, n: int, times: FloatArray | None, points: FloatArray) -> str:
    """'goal (t=…) (x, y, z) m' for the last sample, 'reference at t=… (x, y, z) m' otherwise."""
    when = f"t={times[i]:.3f} s" if times is not None else f"sample {i}"
    if i == n - 1:
        return f"goal ({when}) {_fmt(points[i])} m"
    return f"reference at {when} {_fmt(points[i])} m"


def _pick(idx: FloatArray, n: int, times: FloatArray | None, points: FloatArray) -> tuple[int, str]:
    """The sample to report among the offending ``idx``: the goal if it is one of them (the root
    cause: the approach to a bad goal is bad too), else the first. Also a note on the others."""
    if idx[-1] == n - 1:
        if idx.size == 1:
            return n - 1, ""
        return n - 1, (f"; the reference on the way is too, from {_where(int(idx[0]), n, times, points)} "
                       f"({idx.size} of {n} samples affected)")
    return int(idx[0]), (f"; {idx.size} of {n} samples affected" if idx.size > 1 else "")


def check_scene(samples: FloatArray, ellipsoids: Sequence[Ellipsoid] = (), planes: Sequence[Plane] = (),
                self_radius_m: float = CRAZYFLIE_HALF_SIZE_M, safety_factor: float = SF_CONSTRAINT,
                max_ellipsoids: int | None = None, max_planes: int | None = None) -> None:
    """Raise :class:`SceneError` unless the scene can be flown as written (see the module docstring).

    ``samples`` (N, 4) [t, x, y, z] as from :func:`sample_reference`, or (N, 3) positions [m]; the
    last sample is the goal. ``self_radius_m`` r_d [m] and ``safety_factor`` sf_con as the MPC's
    hard constraints use them; ``max_ellipsoids`` / ``max_planes`` the planner's limits
    (``ObstacleMpcConfig``), None for no limit. Every problem found is reported in one error."""
    ellipsoids, planes = tuple(ellipsoids), tuple(planes)
    times, points = _check_inputs(samples, ellipsoids, planes, self_radius_m, safety_factor,
                                  max_ellipsoids, max_planes)
    problems: list[str] = []
    n = points.shape[0]
    r_d = float(self_radius_m)

    # (a) planes: n̂ᵀ(P − P_op) ≥ r_d
    for j, plane in enumerate(planes):
        normal, point = np.asarray(plane.normal), np.asarray(plane.point)
        hs = plane.halfspace(r_d)
        margins = points @ hs.normal - hs.offset
        idx = np.flatnonzero(margins < 0.0)
        if idx.size == 0:
            continue
        i, others = _pick(idx, n, times, points)
        worst = int(idx[np.argmin(margins[idx])])
        signed = float(normal @ (points[i] - point))
        named = plane_name(plane)
        if named is not None:
            msg = (f"{_where(i, n, times, points)} is {-margins[i]:.3f} m beyond {named} (plane {j}): "
                   f"expected at least the drone's radius {r_d:.3f} m inside it, got {signed:.3f} m")
        else:
            msg = (f"{_where(i, n, times, points)} is {-margins[i]:.3f} m outside plane {j} "
                   f"(normal {_fmt(normal)}, point {_fmt(point)} m): expected n·(p − point) >= {r_d:.3f} m "
                   f"(the drone's radius), got {signed:.3f} m")
        if margins[worst] < margins[i] - 5e-4:
            msg += f"; worst {-margins[worst]:.3f} m outside at {_where(worst, n, times, points)}"
        problems.append(msg + others)

    # (b) ellipsoids: φ = dᵀ M d ≥ 1 with the hard-constraint inflation
    mats = [e.shape_matrix(r_d, float(safety_factor)) for e in ellipsoids]
    for k, (e, m) in enumerate(zip(ellipsoids, mats, strict=True)):
        c = np.asarray(e.centre)
        d = points - c
        phi = np.einsum("na,ab,nb->n", d, m, d)
        idx = np.flatnonzero(phi < 1.0)
        if idx.size == 0:
            continue
        i, others = _pick(idx, n, times, points)
        axes = 1.0 / np.sqrt(np.diag(e.rotation.T @ m @ e.rotation))   # the inflated half-axes, in O
        what = "goal" if i == n - 1 else "reference"
        problems.append(
            f"{_where(i, n, times, points)} is inside ellipsoid {k} (centre {_fmt(c)} m, half-axes "
            f"{_fmt(e.half_axes)} m, inflated for the hard constraint to {_fmt(axes)} m "
            f"= sf {float(safety_factor):g} × (r_d {r_d:.3f} + half-axis + 3σ)): φ = {phi[i]:.3f}, "
            f"expected φ >= 1; move the {what} outside the inflated ellipsoid{others}")

    # (c) overlapping inflated ellipsoids
    problems.extend(overlap_problems(ellipsoids, r_d, float(safety_factor), mats))

    if problems:
        raise SceneError(problems)


def overlap_problems(ellipsoids: Sequence[Ellipsoid], self_radius_m: float = CRAZYFLIE_HALF_SIZE_M,
                     safety_factor: float = SF_CONSTRAINT, mats: Sequence[FloatArray] | None = None,
                     label: str = "ellipsoids") -> list[str]:
    """The pairs of ``ellipsoids`` that overlap once inflated for the hard constraint (module
    docstring, test (c)); [] when none do. ``mats``: their shape matrices, if already built."""
    ellipsoids = tuple(ellipsoids)
    r_d = float(self_radius_m)
    if mats is None:
        mats = [e.shape_matrix(r_d, float(safety_factor)) for e in ellipsoids]
    problems: list[str] = []
    for a in range(len(ellipsoids)):
        for b in range(a + 1, len(ellipsoids)):
            ca, cb = np.asarray(ellipsoids[a].centre), np.asarray(ellipsoids[b].centre)
            k_max = ellipsoid_separation(mats[a], ca, mats[b], cb)
            if k_max > 1.0:
                continue
            problems.append(
                f"{label} {a} (centre {_fmt(ca)} m) and {b} (centre {_fmt(cb)} m) overlap once inflated "
                f"for the hard constraint (sf {float(safety_factor):g}, r_d {r_d:.3f} m): separation "
                f"max_t K(t) = {k_max:.3f}, expected > 1 (they would only touch with both scaled by "
                f"{math.sqrt(max(k_max, 0.0)):.3f}); merge them into one enclosing ellipsoid or move them "
                "apart — the planner's tangent-plane linearisation can trap the drone between overlapping "
                "ellipsoids")
    return problems
