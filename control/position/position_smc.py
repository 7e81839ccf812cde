"""Position integral sliding-mode controller (3.48)-(3.59) of the thesis, as a pure component.

No I/O and no wall clock: the caller passes the time ``t`` [s], the measured position and
velocity (world frame G, z up, m and m/s) and a :class:`PositionReference`; the controller keeps
its own explicit state (the integral ``P_GI`` of (3.48) and the previous sample) and returns the
commanded thrust VECTOR in the world frame [N]. Turn it into a desired attitude and a thrust
magnitude with :func:`groundstation.control.attitude.desired_attitude.desired_attitude` (3.4)-(3.10).

The law, per SPEC §2.5 (errors are "measured minus desired", ``P_Ge = P_G - P_Gd``,
``V_Ge = V_G - V_Gd``):

* integral state (3.48): ``Ṗ_GI = P_Ge``;
* sliding variable (3.49): ``s_p = V_Ge + Λ_p P_Ge + Λ_I P_GI``;
* thrust law (3.54), sign corrected [A-14] (``-Λ_I P_Ge``):
  ``T_Gm = (1/ᾱ₁)(g ẑ_G - γ̄₁ V_G + V̇_Gd - Λ_p V_Ge - Λ_I P_Ge + u_p)``, so that ``ṡ_p = u_p``
  on the nominal plant (3.55);
* boundary-layer switching input (3.59): ``u_pi = -β_pi sat(s_pi/ε_pi)``.

``T_Gm`` is in the scaled units of ``T_Bm`` (Σ Ω²); the physical thrust vector is
``k̄_l T_Gm = m̄ (g ẑ - γ̄₁ V + V̇_d - Λ_p V_e - Λ_I P_e + u_p)`` [N] [A-10].

Switching gain β (SPEC [A-5], both selectable with ``switching=``):

* ``"beta0"``: ``β = β₀`` (zero assumed uncertainty, the simple fallback of [A-5]);
* ``"bounds"``: ``β = ρ_p/(1 - a_pmax) + β₀`` from (3.63) and (3.65), with ``a_pmax`` in place of
  ``a_up`` (SPEC §2.5 [D]: the worst case of ``(1 + a)β`` is the most negative ``a``), and
  ``ρ_p = a_pmax |g ẑ + V̇_d - Λ_p V_e - Λ_I P_e| + r_pmax |V| + U_f,bound`` in the (3.61) form
  [A-15]. The parameter box is an :class:`UncertaintyBounds`.

Additions that are NOT in the thesis (documented choices):

* Limits, in this order: the z component is clamped to ``[min_thrust_n, max_thrust_n]``, the tilt
  of the vector from ẑ to ``max_tilt_rad`` by shrinking the horizontal part, then the norm to
  ``max_thrust_n``. The thesis saturates the thrust at an unstated value [A-17]; the default is
  ``4 k_l Ω_max²`` of the nominal parameters (≈ 0.538 N).
* Discretisation of (3.48): forward Euler over the interval since the previous call, with the
  previous sample's ``P_Ge`` (the controller output is held over that interval, ZOH [A-21]). The
  first call after construction, :meth:`PositionSmc.reset` or a fallback integrates nothing.
* Anti-windup by conditional integration (switchable): while the previous output was limited,
  axis ``i`` is not integrated if that would push the raw (unlimited) command further away from
  the limited one. Increasing ``P_GI,i`` lowers the commanded force on axis ``i`` (through
  ``+Λ_I P_GI`` in ``s``), so the step ``P_Ge,i dt`` deepens the saturation exactly when
  ``P_Ge,i (raw_i - limited_i) < 0``.
* Safe fallback: non-finite or malformed time, state or reference, a time stamp earlier than the
  previous one, or a reference farther than ``max_reference_distance_m`` from the vehicle, give
  the level thrust ``(0, 0, 0.9 m̄ g)`` (hover or less, so the vehicle sinks slowly instead of
  doing anything violent), ``safe_fallback=True`` and a ``reason`` naming the bad value. The
  integral is kept, not updated, and nothing is integrated across the bad interval.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from groundstation.control.math.frozen_records import fast_init
from groundstation.control.vehicle.params import CRAZYFLIE_2_0, CrazyflieParams

Vec3 = tuple[float, float, float]
FloatArray = NDArray[np.float64]

#: Fraction of the nominal weight m̄ g commanded (straight up) by the safe fallback.
FALLBACK_WEIGHT_FRACTION = 0.9

#: A limit counts as active when it changed a component by more than this [N].
_LIMIT_TOL = 1e-12


def _positive_triple(owner: str, name: str, value: object) -> Vec3:
    try:
        items = tuple(float(v) for v in value)  # type: ignore[union-attr]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{owner}.{name} must be three numbers, got {value!r}") from exc
    if len(items) != 3:
        raise ValueError(f"{owner}.{name} must have 3 entries (x, y, z), got {len(items)}")
    for i, v in enumerate(items):
        if not math.isfinite(v) or v <= 0.0:
            raise ValueError(f"{owner}.{name}[{i}] must be finite and > 0, got {v!r}")
    return items  # type: ignore[return-value]


@dataclass(frozen=True)
class PositionSmcGains:
    """Diagonals of Λ_p, Λ_I, β₀_p, ε_p (x, y, z). Every entry must be finite and > 0 (ValueError
    naming the gain otherwise): Λ_p, Λ_I > 0 make ``s² + λ_p s + λ_I`` Hurwitz (3.51), β₀ > 0 is
    required by (3.65) and ε > 0 by (3.59). The defaults are Table 3.1 (cascade)."""

    lambda_p: Vec3 = (5.0, 5.0, 10.0)
    """Λ_p [1/s] (3.49)."""
    lambda_i: Vec3 = (7.5e-7, 7.5e-7, 0.0025)
    """Λ_I [1/s²] (3.49)."""
    beta0: Vec3 = (6.0, 6.0, 20.0)
    """β₀_p [m/s²], the additive margin of (3.65)."""
    epsilon: Vec3 = (1.0, 1.0, 1.0)
    """ε_p [m/s], boundary-layer width of (3.59)."""

    def __post_init__(self) -> None:
        for name in ("lambda_p", "lambda_i", "beta0", "epsilon"):
            object.__setattr__(self, name, _positive_triple("PositionSmcGains", name, getattr(self, name)))

    @staticmethod
    def thesis_position_only() -> PositionSmcGains:
        """(3.73), tuned for the position loop alone (perfect attitude)."""
        return PositionSmcGains(lambda_p=(8.0, 8.0, 50.0), lambda_i=(0.035, 0.035, 1e-4),
                                beta0=(20.0, 20.0, 80.0), epsilon=(0.1, 0.1, 0.1))

    @staticmethod
    def cascade() -> PositionSmcGains:
        """Table 3.1, re-tuned for the cascade with the attitude SMC (the defaults)."""
        return PositionSmcGains()

    @staticmethod
    def station() -> PositionSmcGains:
        """What the station flies: Table 3.1 with boundary layers ε_p = 2 m/s on every axis
        (Table 3.1: 1 m/s), so the linear gain β₀/ε inside them is halved.

        Table 3.1 was tuned in simulation for the thesis's attitude SMC, with the battery held and
        no link delays. Flown through the stock firmware's attitude PID (closed-loop roll about
        15.7 rad/s, SPEC §1.6) with the delays of a real link (the mocap frame 4-12 ms old, the
        radio's 5 ms, the firmware's 2 ms tick), its horizontal loop (a PD of 30 /s² and 11 /s in
        the boundary layer) keeps about 10° of phase margin: measured in lockstep, 15 ms of radio
        latency (a shared radio) gives a 1.1 Hz roll oscillation of ±15°; its height loop, behind
        70 ms rotors, about 2 dB of gain margin, which a battery that does not sag takes (a 1.2 Hz
        limit cycle, 0.29 m RMSE). With ε = 2 the helix tracks at 8 mm per horizontal axis (5.5 mm
        before) with up to 25 ms of radio latency, and the height loop holds up to 100 ms rotors on
        a held battery (slower ones: the opt-in lead, control/position/rotor_lag_lead.py;
        tests/groundstation/station/test_lockstep_delays.py)."""
        return PositionSmcGains(epsilon=(2.0, 2.0, 2.0))

    @staticmethod
    def hardware() -> PositionSmcGains:
        """(5.5), the gains of the hardware tests (SPEC §4.4)."""
        return PositionSmcGains(lambda_p=(0.1, 0.1, 0.2), lambda_i=(0.6, 0.6, 1e-5),
                                beta0=(10.0, 10.0, 30.0), epsilon=(0.01, 0.01, 1.0))


def _factor_range(name: str, value: object, *, allow_zero: bool = False) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)  # type: ignore[union-attr]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"UncertaintyBounds.{name} must be a (min, max) pair, got {value!r}") from exc
    for v in (lo, hi):
        if not math.isfinite(v) or v < 0.0 or (v == 0.0 and not allow_zero):
            raise ValueError(f"UncertaintyBounds.{name} entries must be finite and > 0, got {value!r}")
    if lo > hi:
        raise ValueError(f"UncertaintyBounds.{name} must have min <= max, got {value!r}")
    return lo, hi


@dataclass(frozen=True)
class UncertaintyBounds:
    """The parameter box (2.23) and the disturbance bound, for the switching gain (3.62)-(3.65).

    Each factor range multiplies the NOMINAL value: true ``m ∈ [m̄·lo, m̄·hi]`` and so on. The
    defaults are chosen to cover the thesis's cascade scenario (§3.5, SPEC §2.6): the mass grows by
    up to +80 % (it can only grow: payload), ``k_l`` and the drag are taken as certain, and the
    disturbance is the 0.1 N per axis of that scenario as an acceleration on the LIGHTEST vehicle of
    the box, ``U_f,bound = 0.1 N / 0.027 kg ≈ 3.70 m/s²`` [A-6]. It is used element-wise in (3.63),
    which is what the proof (3.64) needs (|U_fi| ≤ bound on each axis).

    With these ranges ``a = α₁/ᾱ₁ - 1 ∈ [-0.444, 0]``, so ``a_pmax = 0.444`` and the factor
    ``1/(1 - a_pmax) = 1.8`` (SPEC §2.5 [D]); ``r = γ̄₁(d/d̄ - k_l/k̄_l)/(m/m̄) = 0``.
    """

    mass_factor: tuple[float, float] = (1.0, 1.8)
    """(min, max) of m/m̄."""
    k_l_factor: tuple[float, float] = (1.0, 1.0)
    """(min, max) of k_l/k̄_l."""
    drag_factor: tuple[float, float] = (1.0, 1.0)
    """(min, max) of d/d̄ (may reach 0)."""
    disturbance_accel_bound: float = 0.1 / 0.027
    """U_f,bound [m/s²] per axis (2.25)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "mass_factor", _factor_range("mass_factor", self.mass_factor))
        object.__setattr__(self, "k_l_factor", _factor_range("k_l_factor", self.k_l_factor))
        object.__setattr__(self, "drag_factor",
                           _factor_range("drag_factor", self.drag_factor, allow_zero=True))
        u = self.disturbance_accel_bound
        if not isinstance(u, int | float) or not math.isfinite(u) or u < 0.0:
            raise ValueError(f"UncertaintyBounds.disturbance_accel_bound must be finite and >= 0, got {u!r}")
        if self.a_pmax >= 1.0:
            raise ValueError(f"UncertaintyBounds give a_pmax = {self.a_pmax:.3f} >= 1; the gain condition "
                             "(3.65) needs a_pmax < 1 (k_l_factor max / mass_factor min < 2)")

    def _corners(self) -> list[tuple[float, float, float]]:
        return [(m, k, d) for m in self.mass_factor for k in self.k_l_factor for d in self.drag_factor]

    @property
    def a_pmax(self) -> float:
        """``max |(α₁ - ᾱ₁)/ᾱ₁|`` over the box (SPEC §2.5); ``α₁/ᾱ₁ = (k_l/k̄_l)/(m/m̄)`` is monotone in
        each factor, so the maximum is at a corner."""
        return max(abs(k / m - 1.0) for m, k, _ in self._corners())

    def r_pmax(self, nominal: CrazyflieParams) -> float:
        """``max |(ᾱ₁γ₁ - α₁γ̄₁)/ᾱ₁|`` [1/s] over the box (SPEC §2.5): with ``γ₁ = γ̄₁ (d/d̄)/(m/m̄)``
        this is ``|γ̄₁| |d/d̄ - k_l/k̄_l| / (m/m̄)``, extreme at a corner."""
        g1 = nominal.gamma1
        return max(abs(g1 * (d - k) / m) for m, k, d in self._corners())


@dataclass(frozen=True)
class PositionLimits:
    """Output limits of the position controllers (not in the thesis, [A-17]).

    ``max_thrust_n`` defaults to ``4 k_l Ω_max²`` of the nominal :data:`CRAZYFLIE_2_0` (≈ 0.538 N);
    use :meth:`for_params` for another vehicle. ``max_reference_distance_m`` is the largest
    accepted distance between the reference position and the vehicle.
    """

    max_thrust_n: float = field(default_factory=lambda: CRAZYFLIE_2_0.max_thrust)
    min_thrust_n: float = 0.0
    max_tilt_rad: float = math.radians(35.0)
    max_reference_distance_m: float = 100.0

    def __post_init__(self) -> None:
        for name in ("max_thrust_n", "min_thrust_n", "max_tilt_rad", "max_reference_distance_m"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"PositionLimits.{name} must be a finite number, got {v!r}")
        if self.max_thrust_n <= 0.0:
            raise ValueError(f"PositionLimits.max_thrust_n must be > 0, got {self.max_thrust_n!r}")
        if not 0.0 <= self.min_thrust_n < self.max_thrust_n:
            raise ValueError("PositionLimits.min_thrust_n must be in [0, max_thrust_n), "
                             f"got {self.min_thrust_n!r}")
        if not 0.0 < self.max_tilt_rad < math.pi / 2:
            raise ValueError(f"PositionLimits.max_tilt_rad must be in (0, π/2), got {self.max_tilt_rad!r}")
        if self.max_reference_distance_m <= 0.0:
            raise ValueError("PositionLimits.max_reference_distance_m must be > 0, "
                             f"got {self.max_reference_distance_m!r}")

    @staticmethod
    def for_params(params: CrazyflieParams, *, min_thrust_n: float = 0.0,
                   max_tilt_rad: float = math.radians(35.0),
                   max_reference_distance_m: float = 100.0) -> PositionLimits:
        """Limits with ``max_thrust_n = params.max_thrust`` (4 k_l Ω_max², [A-17])."""
        return PositionLimits(max_thrust_n=params.max_thrust, min_thrust_n=min_thrust_n,
                              max_tilt_rad=max_tilt_rad, max_reference_distance_m=max_reference_distance_m)


@fast_init
@dataclass(frozen=True)
class PositionReference:
    """Desired state X_Gd = [P_Gd; V_Gd; V̇_Gd] (world frame, z up; m, m/s, m/s²) and yaw [rad].

    Not validated here: a bad reference is handled at run time by the controllers' fallback."""

    position: Sequence[float]
    velocity: Sequence[float] = (0.0, 0.0, 0.0)
    acceleration: Sequence[float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    yaw_rate_rps: float = 0.0
    """Yaw-rate feedforward ψ̇_d [rad/s] (world z); the command conversion adds it to its yaw
    feedback within the configured yaw-rate limit."""


@fast_init
@dataclass(frozen=True)
class PositionSmcOutput:
    """One output of :class:`PositionSmc`."""

    thrust_vector_n: Vec3
    """Thrust vector k̄_l T_Gm [N], world frame, after the limits."""
    thrust_n: float
    """Its norm [N]."""
    sliding: Vec3
    """s_p (3.49) [m/s]."""
    integral: Vec3
    """P_GI (3.48) [m·s]."""
    beta: Vec3
    """β_p used in (3.59) [m/s²]."""
    saturated: bool
    """True when any limit changed the command."""
    safe_fallback: bool
    """True when the input was rejected and the safe fallback returned."""
    reason: str = ""
    """Why the fallback was taken (empty otherwise)."""


# --- helpers shared with groundstation.control.position.lqr_position
# ---------------------------------------------------


def sat(x: FloatArray) -> FloatArray:
    """The saturation function of (3.38)/(3.59), element-wise: ``x`` clipped to [-1, 1]."""
    return np.clip(x, -1.0, 1.0)


def apply_thrust_limits(raw: FloatArray, limits: PositionLimits) -> tuple[FloatArray, bool]:
    """Limit a world-frame thrust vector [N]: z to [min, max], tilt to ``max_tilt_rad`` by shrinking
    the horizontal part, then the norm to ``max_thrust_n``. Returns (limited, any limit active)."""
    out = np.array(raw, dtype=np.float64)
    out[2] = min(max(out[2], limits.min_thrust_n), limits.max_thrust_n)
    h = math.hypot(out[0], out[1])
    h_max = math.tan(limits.max_tilt_rad) * out[2]
    if h > h_max:
        out[:2] *= h_max / h if h > 0.0 else 0.0
    n = float(np.linalg.norm(out))
    if n > limits.max_thrust_n:
        out *= limits.max_thrust_n / n
    saturated = bool((np.abs(out - raw) > _LIMIT_TOL).any())
    return out, saturated


def _limit_thrust(raw: Sequence[float], limits: PositionLimits) -> tuple[Vec3, bool]:
    """:func:`apply_thrust_limits` on floats (the same steps), for the per-axis controller."""
    x, y, z = raw
    z = min(max(z, limits.min_thrust_n), limits.max_thrust_n)
    h = math.hypot(x, y)
    h_max = math.tan(limits.max_tilt_rad) * z
    if h > h_max:
        k = h_max / h if h > 0.0 else 0.0
        x, y = x * k, y * k
    n = math.sqrt(x * x + y * y + z * z)
    if n > limits.max_thrust_n:
        k = limits.max_thrust_n / n
        x, y, z = x * k, y * k, z * k
    saturated = abs(x - raw[0]) > _LIMIT_TOL or abs(y - raw[1]) > _LIMIT_TOL or abs(z - raw[2]) > _LIMIT_TOL
    return (x, y, z), saturated


def conditional_integration_step(error_prev: FloatArray, dt: float, saturation_error: FloatArray,
                                 anti_windup: bool) -> FloatArray:
    """Increment of the integral state over ``dt`` (forward Euler of (3.48) with the previous error).

    With ``anti_windup``, axes whose increment would deepen the previous saturation are frozen:
    the integral LOWERS the command, so the step deepens it when ``error·(raw - limited) < 0``."""
    inc = error_prev * dt
    if anti_windup:
        deepen = (np.abs(saturation_error) > _LIMIT_TOL) & (error_prev * saturation_error < 0.0)
        inc = np.where(deepen, 0.0, inc)
    return inc


def is_finite_real(x: object) -> bool:
    """True for a finite real number (Python or numpy), False for bool, NaN, inf or anything else."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(float(x))


def check_inputs(t: object, t_prev: float | None, position: object, velocity: object,
                 ref: object, limits: PositionLimits) -> tuple[str, tuple[FloatArray, ...]]:
    """Validate one controller input. Returns (reason, ()) if bad, else ("", (p, v, pd, vd, ad))."""
    if isinstance(ref, PositionReference) and isinstance(t, float) and t_prev is not None and t >= t_prev:
        # the common case in one numpy call: five 3-vectors of finite numbers and a finite yaw
        try:
            a = np.array((position, velocity, ref.position, ref.velocity, ref.acceleration),
                         dtype=np.float64)
        except (TypeError, ValueError):
            a = None
        if (a is not None and a.shape == (5, 3) and math.isfinite(float(a.sum()))
                and is_finite_real(ref.yaw_rad) and math.isfinite(t)
                and float(np.linalg.norm(a[2] - a[0])) <= limits.max_reference_distance_m):
            return "", (a[0], a[1], a[2], a[3], a[4])
    if not is_finite_real(t):
        return f"non-finite or non-numeric time t={t!r}", ()
    if t_prev is not None and float(t) < t_prev:  # type: ignore[arg-type]
        return f"time went backwards: t={t!r} < previous {t_prev!r}", ()
    if not isinstance(ref, PositionReference):
        return f"reference must be a PositionReference, got {type(ref).__name__}", ()
    arrays = []
    for name, value in (("position", position), ("velocity", velocity),
                        ("reference position", ref.position), ("reference velocity", ref.velocity),
                        ("reference acceleration", ref.acceleration)):
        try:
            a = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            return f"{name} is not numeric: {value!r}", ()
        if a.shape != (3,):
            return f"{name} must have shape (3,), got {a.shape}", ()
        if not np.isfinite(a).all():
            return f"non-finite {name} {a.tolist()}", ()
        arrays.append(a)
    yaw = ref.yaw_rad
    if not is_finite_real(yaw):
        return f"non-finite reference yaw_rad {yaw!r}", ()
    dist = float(np.linalg.norm(arrays[2] - arrays[0]))
    if dist > limits.max_reference_distance_m:
        return (f"reference position {dist:.1f} m from the vehicle "
                f"(> {limits.max_reference_distance_m:g} m)"), ()
    return "", tuple(arrays)


def _valid_rows(t: object, t_prev: float | None, position: object, velocity: object, ref: object,
                limits: PositionLimits) -> list[list[float]] | None:
    """The five input 3-vectors as float lists when the input is valid (what :func:`check_inputs`
    accepts), else None; without numpy, for the 100 Hz path."""
    if not (type(t) is float and t_prev is not None and t >= t_prev and type(ref) is PositionReference):
        return None
    try:
        rows = [[float(a), float(b), float(c)]
                for a, b, c in (position, velocity, ref.position, ref.velocity, ref.acceleration)]
    except (TypeError, ValueError):
        return None
    if not (math.isfinite(sum(map(sum, rows)) + t) and is_finite_real(ref.yaw_rad)):
        return None
    p, pd = rows[0], rows[2]
    if math.dist(p, pd) > limits.max_reference_distance_m:
        return None
    return rows


def fallback_thrust(nominal: CrazyflieParams, limits: PositionLimits) -> Vec3:
    """The level, hover-or-less thrust of the safe fallback: (0, 0, 0.9 m̄ g) within the limits."""
    tz = FALLBACK_WEIGHT_FRACTION * nominal.weight
    tz = min(max(tz, limits.min_thrust_n), limits.max_thrust_n)
    return (0.0, 0.0, float(tz))


def _tuple3(a: FloatArray) -> Vec3:
    return (float(a[0]), float(a[1]), float(a[2]))


# --- the controller -----------------------------------------------------------------------------


class PositionSmc:
    """Integral sliding-mode position controller (3.48)-(3.59) with the sign fix [A-14].

    ``nominal`` is the controller's model (ᾱ₁ = k̄_l/m̄, γ̄₁ = -d̄/m̄, g); ``switching`` selects
    ``β = β₀`` (``"beta0"``) or ``β = ρ_p/(1 - a_pmax) + β₀`` (``"bounds"``, with ``bounds``, default
    :class:`UncertaintyBounds`) [A-5]. See the module docstring for the limits, anti-windup and
    fallback rules.
    """

    def __init__(self, nominal: CrazyflieParams, gains: PositionSmcGains | None = None,
                 limits: PositionLimits | None = None, switching: str = "beta0",
                 bounds: UncertaintyBounds | None = None, anti_windup: bool = True) -> None:
        if not isinstance(nominal, CrazyflieParams):
            raise ValueError(f"nominal must be CrazyflieParams, got {type(nominal).__name__}")
        gains = PositionSmcGains() if gains is None else gains
        if not isinstance(gains, PositionSmcGains):
            raise ValueError(f"gains must be PositionSmcGains, got {type(gains).__name__}")
        if switching not in ("beta0", "bounds"):
            raise ValueError(f"switching must be 'beta0' or 'bounds', got {switching!r}")
        self.nominal = nominal
        self.gains = gains
        self.limits = PositionLimits.for_params(nominal) if limits is None else limits
        self.switching = switching
        self.bounds = UncertaintyBounds() if bounds is None else bounds
        self.anti_windup = bool(anti_windup)
        # per-axis floats: the controller runs on 3-vectors at 100 Hz per drone, where a numpy
        # call costs more than the arithmetic it does (the loop's budget, issue 9's replay speed)
        self._lp = tuple(float(x) for x in gains.lambda_p)
        self._li = tuple(float(x) for x in gains.lambda_i)
        self._b0 = tuple(float(x) for x in gains.beta0)
        self._eps = tuple(float(x) for x in gains.epsilon)
        self._a_pmax = self.bounds.a_pmax
        self._r_pmax = self.bounds.r_pmax(nominal)
        self._gz = (0.0, 0.0, float(nominal.gravity))
        self._gamma1 = float(nominal.gamma1)
        self._mass = float(nominal.total_mass)
        self.reset()

    def reset(self) -> None:
        """Zero the integral state and forget the previous sample."""
        self._pi: Vec3 = (0.0, 0.0, 0.0)
        self._t_prev: float | None = None
        self._pe_prev: Vec3 | None = None
        self._sat_err_prev: Vec3 = (0.0, 0.0, 0.0)

    @property
    def integral(self) -> Vec3:
        """The integral state P_GI (3.48) [m·s]."""
        return self._pi

    def switching_gain(self, velocity: Sequence[float], pe: Sequence[float], ve: Sequence[float],
                       accel_ref: Sequence[float]) -> FloatArray:
        """β_p per axis: β₀, or ρ_p/(1 - a_pmax) + β₀ with ρ_p of (3.63) in the (3.61) form [A-15]."""
        return np.array(self._beta(tuple(velocity), tuple(pe), tuple(ve), tuple(accel_ref)))

    def _beta(self, v: Sequence[float], pe: Sequence[float], ve: Sequence[float],
              ad: Sequence[float]) -> Vec3:
        if self.switching == "beta0":
            return self._b0
        a, r, bound, k = self._a_pmax, self._r_pmax, self.bounds.disturbance_accel_bound, 1.0 - self._a_pmax
        lp, li, gz, b0 = self._lp, self._li, self._gz, self._b0
        return tuple((a * abs(gz[i] + ad[i] - lp[i] * ve[i] - li[i] * pe[i]) + r * abs(v[i]) + bound) / k
                     + b0[i] for i in range(3))  # type: ignore[return-value]

    def _fallback(self, t: object, reason: str) -> PositionSmcOutput:
        if is_finite_real(t):
            self._t_prev = float(t)  # type: ignore[arg-type]  # re-base the clock; nothing is integrated across the gap
        self._pe_prev = None
        self._sat_err_prev = (0.0, 0.0, 0.0)
        tv = fallback_thrust(self.nominal, self.limits)
        return PositionSmcOutput(thrust_vector_n=tv, thrust_n=tv[2], sliding=(0.0, 0.0, 0.0),
                                 integral=self.integral, beta=(0.0, 0.0, 0.0), saturated=False,
                                 safe_fallback=True, reason=reason)

    def update(self, t: float, position: Sequence[float], velocity: Sequence[float],
               ref: PositionReference) -> PositionSmcOutput:
        """One control step at time ``t`` [s]; returns the limited world thrust vector [N]."""
        rows = _valid_rows(t, self._t_prev, position, velocity, ref, self.limits)
        if rows is None:   # not the common, valid case: the full check names what is wrong
            reason, arrays = check_inputs(t, self._t_prev, position, velocity, ref, self.limits)
            if reason:
                return self._fallback(t, reason)
            rows = [x.tolist() for x in arrays]
        p, v, pd, vd, ad = rows
        lp, li, eps, gz = self._lp, self._li, self._eps, self._gz
        pe = (p[0] - pd[0], p[1] - pd[1], p[2] - pd[2])
        ve = (v[0] - vd[0], v[1] - vd[1], v[2] - vd[2])
        # (3.48), forward Euler over the held interval, conditional integration if enabled: with
        # anti-windup, an axis whose increment would deepen the previous saturation is frozen (the
        # integral LOWERS the command, so the step deepens it when error·(raw − limited) < 0)
        pi_new = pi = self._pi
        if self._t_prev is not None and self._pe_prev is not None:
            dt = float(t) - self._t_prev
            e_prev, sat_err = self._pe_prev, self._sat_err_prev
            aw = self.anti_windup
            # per axis written out (a generator per 3-vector cost more than its arithmetic)
            pi_new = (
                pi[0] + (0.0 if aw and abs(sat_err[0]) > _LIMIT_TOL and e_prev[0] * sat_err[0] < 0.0
                         else e_prev[0] * dt),
                pi[1] + (0.0 if aw and abs(sat_err[1]) > _LIMIT_TOL and e_prev[1] * sat_err[1] < 0.0
                         else e_prev[1] * dt),
                pi[2] + (0.0 if aw and abs(sat_err[2]) > _LIMIT_TOL and e_prev[2] * sat_err[2] < 0.0
                         else e_prev[2] * dt))
        s = (ve[0] + lp[0] * pe[0] + li[0] * pi_new[0], ve[1] + lp[1] * pe[1] + li[1] * pi_new[1],
             ve[2] + lp[2] * pe[2] + li[2] * pi_new[2])                                     # (3.49)
        beta = self._beta(v, pe, ve, ad)                                                    # (3.63), (3.65)
        g1, m = self._gamma1, self._mass
        raw = []
        for i in range(3):
            u = -beta[i] * min(max(s[i] / eps[i], -1.0), 1.0)                                # (3.59)
            accel = gz[i] - g1 * v[i] + ad[i] - lp[i] * ve[i] - li[i] * pe[i] + u          # (3.54)
            raw.append(m * accel)                      # k̄_l T_Gm = m̄ ᾱ₁ T_Gm [N]
        if not math.isfinite(sum(raw) + sum(pi_new)):
            return self._fallback(t, f"non-finite command {raw} (integral {list(pi_new)})")
        limited, saturated = _limit_thrust(raw, self.limits)
        self._pi = pi_new  # type: ignore[assignment]
        self._t_prev = float(t)
        self._pe_prev = pe
        self._sat_err_prev = (raw[0] - limited[0], raw[1] - limited[1], raw[2] - limited[2])
        return PositionSmcOutput(thrust_vector_n=limited,
                                 thrust_n=math.sqrt(limited[0] ** 2 + limited[1] ** 2 + limited[2] ** 2),
                                 sliding=s, integral=pi_new, beta=beta,  # type: ignore[arg-type]
                                 saturated=saturated, safe_fallback=False)
