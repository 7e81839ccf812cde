"""Obstacle models for the MPC (SPEC §5.4, (6.12)–(6.27)) and their linearisations.

All positions in the world frame G (z up) in metres. Every "outside" test is a quadratic form
φ(P) = (P − c)ᵀ M (P − c) ≥ 1 (the "−1" applied once, [A-32]), equivalently ρ(P) = √φ(P) ≥ 1.
ρ is a norm of P − c, hence convex, and its first-order expansion at a point P̄ is a lower bound,
so the half-space
    ∇ρ(P̄)ᵀ (P − P̄) + ρ(P̄) ≥ 1,   ∇ρ = M (P̄ − c) / ρ(P̄)
is conservative: any P that satisfies it is outside the ellipsoid. Linearising ρ rather than φ
gives exactly the tangent plane at the surface point on the ray from c through P̄ (linearising φ
would push the plane out by up to (φ − 1)/(2φ) of the distance for a far P̄). This is what the
sequential convexification of the MPC imposes, P̄ being the previous solution's prediction.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from groundstation.control.vehicle.params import CRAZYFLIE_2_0

FloatArray = np.ndarray

#: Half the motor-to-motor diagonal of a Crazyflie 2.0 [m] (SPEC §5.4, l = 0.046 m).
CRAZYFLIE_HALF_SIZE_M = CRAZYFLIE_2_0.arm_length
#: Safety factors of the text (SPEC §5.6): cost threshold and hard constraint.
SF_COST = 1.8
SF_CONSTRAINT = 1.6


def _vec3(name: str, value: Sequence[float]) -> FloatArray:
    v = np.asarray(value, dtype=float).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be three finite numbers, got {value!r}")
    return v


def _cov3(name: str, value: FloatArray | None) -> FloatArray:
    if value is None:
        return np.zeros((3, 3))
    c = np.asarray(value, dtype=float)
    if c.shape != (3, 3) or not np.all(np.isfinite(c)) or not np.allclose(c, c.T, atol=1e-12) \
            or np.linalg.eigvalsh(c).min() < -1e-12:
        raise ValueError(f"{name} must be a symmetric positive semi-definite 3×3 matrix [m²], got {value!r}")
    return c


def three_sigma(cov: FloatArray) -> float:
    """3 √λ_max(C) [m] — the conservative margin of (6.14) and [A-31]."""
    return 3.0 * math.sqrt(max(largest_eigenvalue(cov), 0.0))


_EPS = float(np.finfo(float).eps) / 2.0          # LAPACK dlamch('E'), the unit roundoff
_SAFMIN = float(np.finfo(float).tiny)            # dlamch('S')
# the range no LAPACK step rescales in: dsterf a block beyond [SSFMIN, SSFMAX], dsyevd a matrix
# beyond [RMIN, RMAX] = [√(SAFMIN/ε), 1/that] (about 1e-146, 1e146)
_SSFMIN = math.sqrt(_SAFMIN) / (_EPS * _EPS)
_RMAX = 1.0 / math.sqrt(_SAFMIN / (2.0 * _EPS))


def largest_eigenvalue(cov: FloatArray) -> float:
    """λ_max of a symmetric 3x3 ``cov``, bit for bit ``np.linalg.eigvalsh(cov).max()``.

    The planner asks for it on every plan (its own 3σ, (6.14)), where numpy's eigensolver costs
    more in its set-up than in LAPACK (measured: 12-15 µs a call). The station's position KF keeps
    z apart from x and y (control/estimation/position_kf.py's blocks): for such a matrix
    [[a, b, 0], [b, d, 0], [0, 0, e]] the LAPACK path ``eigvalsh`` takes (``dsyevd``, eigenvalues
    only, lower triangle: ``dsytd2`` leaves the matrix as it is, then ``dsterf``) splits off e and
    solves the 2x2 block in closed form (``dlae2`` on a, √(b²), d; the eigenvalues a and d where b
    is negligible). The same IEEE operations in floats give the same bits
    (tests/planning/scene/test_obstacles_eigenvalue.py); any other matrix goes to ``eigvalsh``."""
    c = np.asarray(cov, float)
    if c.shape == (3, 3):
        (a, _, _), (b, d, _), (c20, c21, e) = c.tolist()
        block = max(abs(a), abs(d), abs(b))
        if (c20 == 0.0 and c21 == 0.0 and math.isfinite(a + b + d + e) and a + d >= 0.0
                and _SSFMIN <= block <= _RMAX and abs(e) <= _RMAX):
            b2 = b * b
            if abs(b) <= (math.sqrt(abs(a)) * math.sqrt(abs(d))) * _EPS or b2 <= (_EPS * _EPS) * abs(a * d):
                top = max(a, d)                  # dsterf: the block splits
            else:                                # dlae2(a, √(b²), d), the larger root
                rte = math.sqrt(b2)
                ab, adf = abs(rte + rte), abs(a - d)
                if adf > ab:
                    rt = adf * math.sqrt(1.0 + (ab / adf) * (ab / adf))
                elif adf < ab:
                    rt = ab * math.sqrt(1.0 + (adf / ab) * (adf / ab))
                else:
                    rt = ab * math.sqrt(2.0)
                top = 0.5 * ((a + d) + rt)
            return top if top >= e else e
    return float(np.linalg.eigvalsh(c).max())


def self_radius(position_cov: FloatArray | None = None, half_size_m: float = CRAZYFLIE_HALF_SIZE_M) -> float:
    """The drone's own sphere r_d = l + 3σ_d (6.14) [m]."""
    return half_size_m + (three_sigma(position_cov) if position_cov is not None else 0.0)


@dataclass(frozen=True)
class HalfSpace:
    """nᵀ P ≥ b, with ‖n‖ = 1 (world frame, m)."""

    normal: FloatArray
    offset: float

    def margin(self, p: Sequence[float]) -> float:
        """Signed distance of ``p`` to the plane [m], positive on the allowed side."""
        return float(self.normal @ np.asarray(p, float) - self.offset)


def _linearise(centre: FloatArray, m: FloatArray, p_bar: FloatArray, fallback_dir: FloatArray) -> HalfSpace:
    """One point of :func:`linearise_many` as a :class:`HalfSpace`."""
    normals, offsets = linearise_many(centre, m, np.asarray(p_bar, float).reshape(1, 3), fallback_dir)
    return HalfSpace(normals[0], float(offsets[0]))


def linearise_many(centres: FloatArray, m: FloatArray, points: FloatArray,
                   fallback_dir: Sequence[float] = (0.0, 0.0, 1.0)) -> tuple[FloatArray, FloatArray]:
    """Tangent half-spaces of "outside" at many points at once (the MPC's hot path), with
    ∇ρᵀ (P − P̄) + ρ ≥ 1, ∇ρ = ∇φ / (2ρ)  ⇔  ∇φᵀ P ≥ 2ρ (1 − ρ) + ∇φᵀ P̄ (module docstring).

    ``centres`` (n, 3) or (3,), ``m`` (3, 3) shared or (n, 3, 3), ``points`` (n, 3) [m].
    Returns unit normals (n, 3) and offsets (n,) of the tangent half-spaces nᵀ P ≥ b; the margin
    nᵀ P̄ − b is the distance of P̄ to its tangent plane [m], positive outside."""
    centres = np.broadcast_to(np.asarray(centres, float), points.shape)
    mats = np.broadcast_to(m, (points.shape[0], 3, 3))
    d = points - centres
    at_centre = np.einsum("na,na->n", d, d) < 1e-18
    if np.any(at_centre):
        # the gradient vanishes at the centre: take the surface point where ``fallback_dir`` leaves it
        u = np.asarray(fallback_dir, float)
        u = u / max(float(np.linalg.norm(u)), 1e-12)
        t = 1.0 / np.sqrt(np.einsum("a,nab,b->n", u, mats[at_centre], u))
        d = d.copy()
        d[at_centre] = t[:, None] * u
        points = centres + d
    grad = 2.0 * np.einsum("nab,nb->na", mats, d)
    rho = np.sqrt(0.5 * np.einsum("na,na->n", d, grad))
    g = np.linalg.norm(grad, axis=1)
    normals = grad / g[:, None]
    offsets = (2.0 * rho * (1.0 - rho) + np.einsum("na,na->n", grad, points)) / g
    return normals, offsets


def sigmoid_terms(z: FloatArray, weight: float,
                  steepness: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Q / (1 + exp(κ z)) and its first and second derivatives in z, element-wise (vectorised
    :func:`sigmoid_cost` with z = φ − 1 for (6.23) or z = d − r_th for (6.15))."""
    s = 0.5 * (1.0 - np.tanh(0.5 * steepness * z))
    return (weight * s, -weight * steepness * s * (1.0 - s),
            weight * steepness**2 * s * (1.0 - s) * (1.0 - 2.0 * s))


@dataclass(frozen=True)
class Ellipsoid:
    """Non-agent obstacle (6.12)–(6.13): centre [m], half-axes r_x, r_y, r_z [m] in its own frame O,
    rotation R_GO (O → G, so M_G = R_GO M_O R_GOᵀ, [A-29]) and centre covariance [m²]."""

    centre: Sequence[float]
    half_axes: Sequence[float]
    rotation: FloatArray = field(default_factory=lambda: np.eye(3))
    centre_cov: FloatArray | None = None
    _sigma3: float = field(default=0.0, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre", _vec3("ellipsoid centre", self.centre))
        axes = _vec3("ellipsoid half-axes", self.half_axes)
        if np.any(axes <= 0):
            raise ValueError(f"ellipsoid half-axes must be > 0 m, got {self.half_axes!r}")
        object.__setattr__(self, "half_axes", axes)
        r = np.asarray(self.rotation, float)
        if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-9) or np.linalg.det(r) < 0:
            raise ValueError("ellipsoid rotation must be a proper 3×3 rotation matrix (obstacle to world)")
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "centre_cov", _cov3("ellipsoid centre covariance", self.centre_cov))
        object.__setattr__(self, "_sigma3", three_sigma(self.centre_cov))  # type: ignore[arg-type]

    def shape_matrix(self, self_radius_m: float = 0.0, safety_factor: float = 1.0) -> FloatArray:
        """M_G with inflated half-axes sf (r_d + r_i + 3σ) ((6.24), (6.26); σ the largest, [A-31])."""
        axes = safety_factor * (self_radius_m + np.asarray(self.half_axes) + self._sigma3)
        r = self.rotation
        return (r * axes**-2) @ r.T

    def quadratic_form(self, p: Sequence[float], m: FloatArray) -> float:
        d = np.asarray(p, float) - np.asarray(self.centre)
        return float(d @ m @ d)

    def linearised(self, p_bar: Sequence[float], m: FloatArray,
                   fallback_dir: Sequence[float] = (0.0, 0.0, 1.0)) -> HalfSpace:
        """Conservative half-space for "outside (M)" linearised at ``p_bar``."""
        return _linearise(np.asarray(self.centre), m, np.asarray(p_bar, float),
                          np.asarray(fallback_dir, float))


@dataclass(frozen=True)
class AgentState:
    """Another drone as shared between planners (SPEC §5.4): position [m], velocity [m/s], the 6×6
    covariance of [P; V] and its half size l_oa [m], stamped at ``stamp_s`` on the sender's clock."""

    name: str
    position: Sequence[float]
    velocity: Sequence[float]
    covariance: FloatArray
    stamp_s: float
    half_size_m: float = CRAZYFLIE_HALF_SIZE_M

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _vec3(f"agent {self.name!r} position", self.position))
        object.__setattr__(self, "velocity", _vec3(f"agent {self.name!r} velocity", self.velocity))
        c = np.asarray(self.covariance, float)
        # allclose's test (atol 1e-9, rtol 1e-5) written out: allclose itself took a third of this
        if c.shape != (6, 6) or not math.isfinite(float(c.sum())) \
                or not (np.abs(c - c.T) <= 1e-9 + 1e-5 * np.abs(c.T)).all() \
                or np.linalg.eigvalsh(c).min() < -1e-9:
            raise ValueError(f"agent {self.name!r} covariance must be a symmetric PSD 6×6 matrix")
        object.__setattr__(self, "covariance", c)
        if not math.isfinite(self.stamp_s):
            raise ValueError(f"agent {self.name!r} stamp must be finite seconds, got {self.stamp_s!r}")
        if not (math.isfinite(self.half_size_m) and self.half_size_m > 0):
            raise ValueError(f"agent {self.name!r} half size must be > 0 m, got {self.half_size_m!r}")

    @classmethod
    def own(cls, name: str, position: FloatArray, velocity: FloatArray, covariance: FloatArray,
            stamp_s: float) -> AgentState:
        """The station's own drone as the pipeline shares it on every plan: ``position`` and
        ``velocity`` float arrays (3,) and ``covariance`` (6, 6) from its own filter, symmetric and
        positive semi-definite by construction (the filters keep it so), so only their finiteness
        is checked here (ValueError otherwise); the full checks of the constructor stay at the
        board's edge for states from elsewhere (agent_board.py ``decode_agent_state``). The same
        values as the constructor's, without its eigen-decomposition on the planner's tick."""
        p = np.asarray(position, dtype=float).reshape(-1)
        v = np.asarray(velocity, dtype=float).reshape(-1)
        c = np.asarray(covariance, dtype=float)
        if (p.shape != (3,) or v.shape != (3,) or c.shape != (6, 6)
                or not math.isfinite(float(p.sum() + v.sum() + c.sum()) + stamp_s)):
            raise ValueError(f"agent {name!r}: own state must be finite (3,), (3,), (6, 6) arrays and "
                             f"a finite stamp, got shapes {p.shape}, {v.shape}, {c.shape}")
        self = object.__new__(cls)
        for field_name, value in (("name", name), ("position", p), ("velocity", v), ("covariance", c),
                                  ("stamp_s", stamp_s), ("half_size_m", CRAZYFLIE_HALF_SIZE_M)):
            object.__setattr__(self, field_name, value)
        return self

    def predict(self, sample_time_s: float, steps: int, offset_s: float = 0.0,
                velocity_memory_s: float | None = None) -> tuple[FloatArray, FloatArray]:
        """Constant-velocity prediction (6.20)–(6.21), recursive over i [A-30]:
        positions (steps+1, 3) and the position std-dev margins 3σ_oa(i) (steps+1,) at
        ``offset_s`` + i T_s after the stamp.
        The recursion C(i+1) = A C(i) Aᵀ has the closed form of A^i = [[I, i T_s I], [0, I]]:
        C_pp(i) = C_pp + iT (C_pv + C_vp) + (iT)² C_vv, evaluated for all i at once; bringing the
        state forward by ``offset_s`` first is the same closed form at τ = offset + iT.
        ``velocity_memory_s`` T_m: the velocity error decays at 1/T_m instead of persisting, so the
        covariance grows with g(τ) = T_m (1 − e^{−τ/T_m}) in place of τ (:func:`velocity_growth`)."""
        tau = offset_s + sample_time_s * np.arange(steps + 1)
        pos = self.position[None, :] + tau[:, None] * self.velocity[None, :]
        c = self.covariance
        g = velocity_growth(tau, velocity_memory_s)
        cpp = (c[0:3, 0:3][None] + g[:, None, None] * (c[0:3, 3:6] + c[3:6, 0:3])[None]
               + (g**2)[:, None, None] * c[3:6, 3:6][None])
        lam = np.linalg.eigvalsh(cpp)[:, -1]
        return pos, 3.0 * np.sqrt(np.maximum(lam, 0.0))


def velocity_growth(tau: FloatArray, velocity_memory_s: float | None) -> FloatArray:
    """How far [s × m/s] a velocity error carries a drone in τ [s]: τ itself for the thesis's
    constant-velocity model (6.21) (``velocity_memory_s`` None), T_m (1 − e^{−τ/T_m}) for an error
    that decays with time constant T_m.

    Why not τ: another drone of the station is position-controlled; its estimate's velocity error
    (3σ_v = 9 cm/s from the KF in hover) does not carry it 18 cm in the planner's 2 s horizon, its
    (6.1) loop brings it back at λ ≈ 1/s. Grown with τ, two drones 0.3 m apart (the closest
    spacing the configuration allows) saw each other's constraint radius grow to 0.43 m at the
    horizon's end and pushed each other 0.2 m apart during take-off."""
    tau = np.asarray(tau, dtype=float)
    if velocity_memory_s is None:
        return tau
    t_m = float(velocity_memory_s)
    return t_m * -np.expm1(-tau / t_m)


def agent_radius(agent_margin_3sigma: float, agent_half_size_m: float, self_radius_m: float,
                 safety_factor: float = SF_CONSTRAINT) -> float:
    """r = sf (l_oa + 3σ_oa + r_d) [m]: (6.18) with sf_con, (6.16) with sf_cost."""
    return safety_factor * (agent_half_size_m + agent_margin_3sigma + self_radius_m)


def sphere_halfspace(centre: Sequence[float], radius_m: float, p_bar: Sequence[float],
                     fallback_dir: Sequence[float] = (0.0, 0.0, 1.0)) -> HalfSpace:
    """Conservative half-space for ‖P − c‖ ≥ r linearised at ``p_bar`` ((6.19) with M = r⁻² I)."""
    m = np.eye(3) / radius_m**2
    return _linearise(_vec3("sphere centre", centre), m, np.asarray(p_bar, float),
                      np.asarray(fallback_dir, float))


@dataclass(frozen=True)
class Plane:
    """Planar obstacle (6.27): the allowed side is n̂ᵀ(P − P_op) ≥ r_d ([A-32] default margin)."""

    normal: Sequence[float]
    point: Sequence[float]

    def __post_init__(self) -> None:
        n = _vec3("plane normal", self.normal)
        norm = float(np.linalg.norm(n))
        if norm < 1e-9:
            raise ValueError(f"plane normal must be non-zero, got {self.normal!r}")
        object.__setattr__(self, "normal", n / norm)
        object.__setattr__(self, "point", _vec3("plane point", self.point))

    def halfspace(self, self_radius_m: float) -> HalfSpace:
        n = np.asarray(self.normal)
        return HalfSpace(n, float(n @ np.asarray(self.point)) + self_radius_m)


def geofence(lower: Sequence[float], upper: Sequence[float]) -> tuple[Plane, ...]:
    """Six planes of a box [m] (floor, ceiling and walls), normals pointing inside."""
    lo, hi = _vec3("geofence lower corner", lower), _vec3("geofence upper corner", upper)
    if np.any(hi <= lo):
        raise ValueError(f"geofence upper corner {tuple(hi)} must exceed the lower corner {tuple(lo)} "
                         "on every axis")
    planes = []
    for axis in range(3):
        n = np.zeros(3)
        n[axis] = 1.0
        planes.append(Plane(n, lo))
        planes.append(Plane(-n, hi))
    return tuple(planes)


def plane_name(plane: Plane) -> str | None:
    """A geofence plane as a lab names it ("the +x wall, x = 2.0 m", "the floor, z = 0.0 m",
    "the ceiling, z = 2.5 m"), or None for a plane that is not square to an axis. A plane's normal
    points inside, so the +x wall (the box's high-x side) has normal −x."""
    normal = np.asarray(plane.normal, float)
    axis = int(np.argmax(np.abs(normal)))
    if not (abs(abs(normal[axis]) - 1.0) < 1e-9 and np.count_nonzero(np.abs(normal) > 1e-9) == 1):
        return None
    letter = "xyz"[axis]
    value = float(np.asarray(plane.point, float)[axis])
    high = normal[axis] < 0.0
    if axis == 2:
        what = "the ceiling" if high else "the floor"
    else:
        what = f"the {'+' if high else '-'}{letter} wall"
    return f"{what}, {letter} = {value:.2f} m"


def flight_planes(lower: Sequence[float], upper: Sequence[float]) -> tuple[Plane, ...]:
    """The geofence's walls and ceiling as planner planes (6.27): the floor is left out, since
    take-off starts and landing ends on it (the pipeline adds it in mission and hold)."""
    return tuple(p for p in geofence(lower, upper)
                 if not (p.normal[2] > 0.5 and p.point[2] <= float(lower[2]) + 1e-9))


def sigmoid_cost(phi: float, weight: float = 2.0, steepness: float = 6.0) -> tuple[float, float, float]:
    """Q / (1 + exp(κ(φ − 1))) ((6.15), (6.23)) and its first and second derivatives in φ."""
    value, d1, d2 = sigmoid_terms(np.asarray(phi - 1.0), weight, steepness)
    return float(value), float(d1), float(d2)


def ellipsoid_distance(e: Ellipsoid, points: np.ndarray) -> np.ndarray:
    """Euclidean distance [m] from each point to the surface of ``e`` (negative inside: −(ρ − 1)·r_min
    as an approximation there). Outside points: closest point y_i = a_i² p_i / (a_i² + t) in the
    obstacle frame, t ≥ 0 the root of f(t) = Σ (a_i p_i / (a_i² + t))² − 1.

    f is convex and decreasing on t ≥ 0, so Newton's method started left of the root climbs to it
    without overshooting; it starts at t₀ = max(0, a_min |p| − a_max²), where f ≥ 0 (the root of
    the lower bound a_min² |p|² / (a_max² + t)² − 1 of f). A few iterations reach double precision
    where a bisection took eighty."""
    p = (np.asarray(points, float) - e.centre) @ e.rotation          # obstacle frame
    a2 = np.asarray(e.half_axes) ** 2
    rho2 = np.sum(p * p / a2, axis=1)
    out = np.empty(len(p))
    inside = rho2 <= 1.0
    out[inside] = -(1.0 - np.sqrt(rho2[inside])) * float(np.min(e.half_axes))
    po = p[~inside]
    if po.size:
        a2p2 = a2 * po**2
        t = np.maximum(np.sqrt(a2.min()) * np.linalg.norm(po, axis=1) - a2.max(), 0.0)
        for _ in range(100):
            d = a2 + t[:, None]
            f = np.sum(a2p2 / d**2, axis=1) - 1.0
            df = -2.0 * np.sum(a2p2 / d**3, axis=1)
            step = -f / df
            t = t + np.maximum(step, 0.0)          # f ≥ 0 left of the root: never a step back
            if float(np.max(step / (1.0 + t))) < 1e-15:
                break
        y = a2 * po / (a2 + t[:, None])
        out[~inside] = np.linalg.norm(po - y, axis=1)
    return out
