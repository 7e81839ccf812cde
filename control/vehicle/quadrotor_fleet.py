"""Rigid-body and rotor physics of N Crazyflies, stepped at a fixed step (SPEC §1.2-§1.6).

Per drone the state is the thesis's 13-state model (2.22) ``X = [q_GB; ω_B; P_G; V_G]`` plus four
rotors of the DC-motor model (2.35) ``[Ω_i; i_a,i]``. Inputs, held over a step (ZOH, as the thesis
does [A-21]): the PWM duty of each motor (mapped to the drive ratio U_m, see
:mod:`groundstation.control.vehicle.motor_model`), the battery voltage B_e, an external force [N, world
frame] and an external torque [N·m, body frame].

Dynamics (2.22) in the reparametrised form (2.24), (2.27), with the drag (2.13) and the external
force and torque entering as accelerations ([A-6]):

    q̇ = ½ q ⊗ [0; ω]                                                     (2.21)
    ω̇ = α ⊙ τ_m + γ ⊙ (ω_y ω_z, ω_x ω_z, ω_x ω_y) + I⁻¹ τ_ext              (2.27)
    V̇ = α₁ R{q} [0, 0, Σ Ω²] − g ẑ + γ₁ V + F_ext/m                        (2.24)
    Ṗ = V

Integration. The rotors do not depend on the rigid body, and (2.35) is linear for a fixed I_r, so
they are solved exactly over each step (matrix exponential). The inertia switch (2.34) is decided
once per step: I_r⁺ if the I_r⁺ solution ends the step at least as fast as it started (Ω·Ω̇ >= 0 with
Ω >= 0), I_r⁻ otherwise. Deciding on the change over the step rather than on Ω̇ at its start keeps
the choice right when a new input arrives at an equilibrium, where Ω̇(t) is exactly zero.
The rigid body is then integrated with an explicit Runge-Kutta tableau (RK4 by default, or the
5th-order Dormand-Prince weights, [A-21]) driven by the exact rotor speeds at the stage nodes.
Rotor speeds never go below zero. The quaternion is renormalised each step.

Held intervals. The inputs are held between the calls that set them, so :meth:`QuadrotorFleet.step`
only counts steps of h, and the interval since the last integration is integrated as ONE step of its
length (k·h, with the rotor solution and the tableau's weights of that length) when it reaches
``max_held_steps``, or earlier, as soon as the state is read or an input that changes the
derivative is set (every reader and setter does that first; setting an input to the value it has
does not). So nobody sees a stale state, and the result depends on who reads when only through the
step-size error of the integrator: RK4's global error grows as (k h)⁴, about 4e-8 m and 1e-7 in
the quaternion after 1 s of 500 Hz closed-loop flight at 2 ms (3e-9 and 7e-9 at 1 ms; the tests
check it). ``max_held_steps = 1`` integrates every step, exactly as before.

Floor. The ground is the plane z = 0. A drone whose step ends below it is put back on it, at rest,
with its roll and pitch levelled and its yaw kept (it sits on its four motor mounts), or upside
down if it arrived with its body z pointing down (so a crash can leave it on its back, as the
firmware's tumble detection expects); the vertical speed at contact is recorded as the impact speed.

One model, two evaluations. Each equation is written once, as a function of plain arithmetic
(+, −, ×) on its arguments: :func:`rotor_accelerations` ((2.4), (2.6)), :func:`rigid_body_derivative`
((2.21), (2.24), (2.27)), :func:`rest_on_floor`, :func:`specific_force`, :func:`drive_ratios`. Two
kernels evaluate it. The per-drone kernel ("scalar") calls the functions on Python floats, with the
classical RK4 step written out; for up to about eight drones it is the fastest, because numpy's per-call
overhead dominates arrays of four. The fleet kernel ("vector") holds all drones in arrays, and its
cost barely grows with N: it turns (2.22) into products of state columns with constant
coefficients and steps any tableau with a few matrix products. Its tables are not typed in: they
are read off the same functions, run once on symbols instead of floats (:class:`_Polynomial`).
Only the rotor update (2.34)-(2.35) has a form per kernel (a loop over four rotors; one matrix
product), both applying the same exact discretisation Φ, Γ of
:func:`~groundstation.control.vehicle.motor_model.zoh_discretization`. The kernels agree to rounding
(their sums are ordered differently); the tests check it. ``backend="auto"`` takes the per-drone
kernel for RK4 and up to :data:`SCALAR_BACKEND_MAX_DRONES` drones, the fleet kernel otherwise.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from groundstation.control.math.quaternion import yaw_of_unit
from groundstation.control.math.runge_kutta import RK4, ButcherTableau, tableau
from groundstation.control.parameter_error import ParameterError
from groundstation.control.vehicle.mixer import mixer_row_scale
from groundstation.control.vehicle.motor_model import zoh_discretization
from groundstation.control.vehicle.params import CrazyflieParams, DCMotorParams

#: Up to this many drones the per-drone kernel is faster than the fleet kernel (measured with
#: ``groundstation bench sim --backend scalar|vector``, firmware + physics, issue 21: scalar 262 µs
#: and vector 273 µs per step at 8 drones, 332 and 309 at 10; see docs/BENCHMARKS.md).
SCALAR_BACKEND_MAX_DRONES = 8


# ================================================================== the model, written once
#
# rotor_accelerations and rigid_body_derivative use only +, −, × on their arguments, so that they
# run on floats (the per-drone kernel) and on _Polynomial symbols (the fleet kernel's tables). The
# other functions run on floats for both kernels.


def rotor_accelerations(thrust_gain: float, roll_gain: float, pitch_gain: float, yaw_gain: float,
                        s1: float, s2: float, s3: float, s4: float,
                        tx: float, ty: float, tz: float) -> tuple[float, float, float, float]:
    """Thrust per mass and body angular accelerations of the rotors, from their squared speeds
    ``s_i = Ω_i²`` [(rad/s)²]: ``(α₁ Σ s_i, α₂ τ_xm + tx, α₃ τ_ym + ty, α₄ τ_zm + tz)``.

    Thrust (2.3)-(2.4) and the (x)-configuration torques (2.6), i.e. M Ω² of (2.9a) with its rows
    divided by m, I_xx, I_yy, I_zz (the tests check the signs against
    :data:`~groundstation.control.vehicle.mixer.MIXER_SIGNS`). The gains are ``α₁ = k_l/m``
    [m/s² per (rad/s)²] and ``k_l l/(√2 I_xx)``, ``k_l l/(√2 I_yy)``, ``b/I_zz`` [rad/s² per
    (rad/s)²]: α₂..α₄ of (2.27) with τ_m's 1/√2 (2.19) folded in. ``tx, ty, tz`` is the external
    torque over inertia I⁻¹ τ_ext [rad/s²], added here ([A-6]).
    """
    return (thrust_gain * (s1 + s2 + s3 + s4),
            roll_gain * (-s1 - s2 + s3 + s4) + tx,
            pitch_gain * (-s1 + s2 + s3 - s4) + ty,
            yaw_gain * (-s1 + s2 - s3 + s4) + tz)


def rigid_body_derivative(q0: float, q1: float, q2: float, q3: float,
                          wx: float, wy: float, wz: float, vx: float, vy: float, vz: float,
                          thrust: float, ax: float, ay: float, az: float,
                          fx: float, fy: float, fz: float,
                          g2: float, g3: float, g4: float, g1: float) -> tuple[float, ...]:
    """Ẋ of (2.22) for one drone: ``(q̇ (4), ω̇ (3), V̇ (3), Ṗ (3))``.

    State: ``q = q_GB`` (scalar first), ``ω_B`` [rad/s], ``V_G`` [m/s] (P_G does not enter).
    Inputs held over the step: ``thrust`` = α₁ ΣΩ² [m/s²] and ``ax, ay, az`` = α ⊙ τ_m + I⁻¹ τ_ext
    [rad/s²] from :func:`rotor_accelerations`, and ``fx, fy, fz`` = F_ext/m − g ẑ [m/s²] ([A-6]).
    Constants: ``g2, g3, g4`` = γ₂..γ₄ and ``g1`` = γ₁ = −d/m of (2.24), (2.27) [A-7].

    q̇ = ½ q ⊗ [0; ω] (2.21); ω̇ = a + γ ⊙ (ω_y ω_z, ω_x ω_z, ω_x ω_y) (2.27), the gyroscopic term
    −I⁻¹ ω × I ω of (2.18); V̇ = thrust · R{q} ẑ + f + γ₁ V (2.24), R{q} ẑ being the third column of
    R{q} (SPEC §0.2); Ṗ = V.
    """
    return (
        -0.5 * (q1 * wx + q2 * wy + q3 * wz),
        0.5 * (q0 * wx + q2 * wz - q3 * wy),
        0.5 * (q0 * wy + q3 * wx - q1 * wz),
        0.5 * (q0 * wz + q1 * wy - q2 * wx),
        ax + g2 * wy * wz,
        ay + g3 * wx * wz,
        az + g4 * wx * wy,
        thrust * 2.0 * (q1 * q3 + q0 * q2) + fx + g1 * vx,
        thrust * 2.0 * (q2 * q3 - q0 * q1) + fy + g1 * vy,
        thrust * (q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3) + fz + g1 * vz,
        vx, vy, vz,
    )


def rest_on_floor(x: Sequence[float]) -> list[float]:
    """The 14-float state ``[q, ω, V, 1, P]`` of a drone whose step ended below z = 0, put back on
    the floor at rest: roll and pitch levelled with the yaw kept, or, if it arrived with its body z
    pointing down (R₃₃ < 0), upside down (q_z(yaw) ⊗ q_x(π)) with the yaw kept; x and y kept."""
    q0, q1, q2, q3 = x[0], x[1], x[2], x[3]
    yaw = yaw_of_unit((q0, q1, q2, q3))
    c, s = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    upside_down = q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3 < 0.0
    attitude = (0.0, c, s, 0.0) if upside_down else (c, 0.0, 0.0, s)
    return [*attitude, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, x[11], x[12], 0.0]


def specific_force(x: Sequence[float], rotor_speed: Sequence[float], force_over_mass: Sequence[float],
                   k_l: float, inv_mass: float, drag_over_mass: float, gravity: float,
                   on_ground: bool) -> tuple[float, float, float]:
    """What an ideal accelerometer measures [m/s²], body frame: ``R{q}ᵀ (V̇ + g ẑ)`` [A-19].

    In flight ``(k_l ΣΩ²/m) ẑ + R{q}ᵀ (F_ext/m − (d/m) V)`` (the thrust (2.4) is along body z;
    gravity is not felt). On the floor the ground carries the drone: ``R{q}ᵀ g ẑ`` (+g on body z when level).
    ``x`` is the 14-float state of :func:`rest_on_floor`'s layout.
    """
    q0, q1, q2, q3 = x[0], x[1], x[2], x[3]
    if on_ground:
        wx, wy, wz = 0.0, 0.0, gravity
        thrust = 0.0
    else:
        om = rotor_speed
        wx = force_over_mass[0] - drag_over_mass * x[7]
        wy = force_over_mass[1] - drag_over_mass * x[8]
        wz = force_over_mass[2] - drag_over_mass * x[9]
        thrust = k_l * (om[0] * om[0] + om[1] * om[1] + om[2] * om[2] + om[3] * om[3]) * inv_mass
    # R{q}ᵀ w (SPEC §0.2)
    sx = ((q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3) * wx + 2 * (q1 * q2 + q0 * q3) * wy
          + 2 * (q1 * q3 - q0 * q2) * wz)
    sy = (2 * (q1 * q2 - q0 * q3) * wx + (q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3) * wy
          + 2 * (q2 * q3 + q0 * q1) * wz)
    sz = (2 * (q1 * q3 + q0 * q2) * wx + 2 * (q2 * q3 - q0 * q1) * wy
          + (q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3) * wz + thrust)
    return sx, sy, sz


def drive_ratios(duty: Sequence[float], a: float, b: float, c: float, pwm_max: float,
                 speed_scale: float) -> list[float]:
    """The motor driver's static map ``U_m = h(d)`` ∈ [0, 1] of each PWM duty ``d`` (clipped to [0, 1]).

    ``h(d) = Ω*(d)/Ω_ss(U_m=1)`` with ``4 k_l Ω*² = T_(5.1)(d·pwm_max)·g/1000``, in closed form:
    ``sqrt(max(T_(5.1), 0)) · speed_scale`` with ``speed_scale = sqrt(g/1000/(4 k_l))/Ω_ss(1)``;
    ``a, b, c`` are the coefficients of (5.1) [g/PWM², g/PWM, g] (see
    :class:`groundstation.control.vehicle.motor_model.MotorInputMap`).
    """
    # (conditional expressions rather than min/max: the simulated firmware calls this every 2 ms)
    sqrt = math.sqrt
    ratios = []
    for d in duty:
        pwm = (0.0 if d < 0.0 else d if d < 1.0 else 1.0) * pwm_max
        grams = (a * pwm + b) * pwm + c
        ratio = sqrt(grams) * speed_scale if grams > 0.0 else 0.0
        ratios.append(ratio if ratio < 1.0 else 1.0)
    return ratios


# ================================================================== the fleet kernel's tables


class _Polynomial:
    """A polynomial with float coefficients in named symbols, built by running a model function
    on symbols: ``terms`` maps each monomial (its factors in the order they were multiplied) to
    its coefficient. The fleet kernel reads its tables off these, so that they hold exactly the
    terms the per-drone kernel computes."""

    __slots__ = ("terms",)

    def __init__(self, terms: dict[tuple[str, ...], float]) -> None:
        self.terms = terms

    @classmethod
    def symbol(cls, name: str) -> _Polynomial:
        return cls({(name,): 1.0})

    @classmethod
    def lift(cls, value: _Polynomial | float) -> _Polynomial:
        if isinstance(value, _Polynomial):
            return value
        return cls({(): float(value)} if value != 0.0 else {})

    def __add__(self, other: _Polynomial | float) -> _Polynomial:
        terms = dict(self.terms)
        for monomial, coef in _Polynomial.lift(other).terms.items():
            terms[monomial] = terms.get(monomial, 0.0) + coef
        return _Polynomial(terms)

    def __radd__(self, other: float) -> _Polynomial:
        return _Polynomial.lift(other) + self

    def __neg__(self) -> _Polynomial:
        return _Polynomial({m: -c for m, c in self.terms.items()})

    def __sub__(self, other: _Polynomial | float) -> _Polynomial:
        return self + -_Polynomial.lift(other)

    def __rsub__(self, other: float) -> _Polynomial:
        return _Polynomial.lift(other) + -self

    def __mul__(self, other: _Polynomial | float) -> _Polynomial:
        terms: dict[tuple[str, ...], float] = {}
        for m1, c1 in self.terms.items():
            for m2, c2 in _Polynomial.lift(other).terms.items():
                terms[m1 + m2] = terms.get(m1 + m2, 0.0) + c1 * c2
        return _Polynomial(terms)

    def __rmul__(self, other: float) -> _Polynomial:
        return _Polynomial.lift(other) * self

    def ordered_terms(self) -> list[tuple[tuple[str, ...], float]]:
        """Non-zero terms, highest degree first, else in the order they arose: the order in which
        the fleet kernel sums them, which fixes its results to the last bit."""
        return sorted(((m, c) for m, c in self.terms.items() if c != 0.0), key=lambda t: -len(t[0]))


# State layout of one drone, shared by both kernels:
#   [q0..q3, ωx, ωy, ωz, vx, vy, vz, 1, px, py, pz]
# The fleet kernel appends per-stage inputs and per-drone constants as extra columns, named as the
# arguments of rigid_body_derivative, so that every term of (2.22) is a product of at most three
# columns with a constant coefficient.
_WIDE_COLUMNS = ("q0", "q1", "q2", "q3", "wx", "wy", "wz", "vx", "vy", "vz", "one", "px", "py", "pz",
                 "thrust", "ax", "ay", "az", "fx", "fy", "fz", "g2", "g3", "g4", "g1")
_Q, _W, _V, _ONE, _P = slice(0, 4), slice(4, 7), slice(7, 10), 10, slice(11, 14)
_NSTATE = 14
_TACC, _ANG, _ACC, _GAM, _G1 = 14, slice(15, 18), slice(18, 21), slice(21, 24), 24
_NWIDE = len(_WIDE_COLUMNS)
#: The state rows that the outputs of rigid_body_derivative are the derivatives of.
_DERIVATIVE_ROWS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13)


def _product_tables() -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Selection and coefficient matrices of the fleet kernel's derivative, read off
    :func:`rigid_body_derivative` run on symbols.

    ``Y = xs @ SELECT`` gives three factor blocks; ``(Y₁ ⊙ Y₂ ⊙ Y₃) @ COEF`` is the derivative in
    the wide layout (zero in the constant columns).
    """
    column = {name: i for i, name in enumerate(_WIDE_COLUMNS)}
    symbols = {name: _Polynomial.symbol(name) for name in _WIDE_COLUMNS[14:]}
    symbols.update((name, _Polynomial.symbol(name)) for name in _WIDE_COLUMNS[:10])
    outputs = rigid_body_derivative(**symbols)  # type: ignore[arg-type]
    terms = []
    for row, poly in zip(_DERIVATIVE_ROWS, outputs, strict=True):
        for factors, coef in _Polynomial.lift(poly).ordered_terms():
            if not 1 <= len(factors) <= 3:
                raise ValueError(f"rigid_body_derivative: term {factors} of row {row} is not a "
                                 "product of one to three columns")
            padded = factors + ("one",) * (3 - len(factors))
            terms.append((row, *(column[f] for f in padded), coef))
    k = len(terms)
    select = np.zeros((_NWIDE, 3 * k))
    coef = np.zeros((k, _NWIDE))
    for i, (out, a, b, c, value) in enumerate(terms):
        select[a, i] = select[b, k + i] = select[c, 2 * k + i] = 1.0
        coef[i, out] = value
    return select, coef


_SELECT, _COEF = _product_tables()
_NTERMS = _COEF.shape[0]


# ================================================================== the sensors' truth over the fleet
#
# sensor_truth_all / imu_truth_all evaluate specific_force for every drone with the per-drone
# code's own operations in its own order (so each row is bit for bit sensor_truth), as a few numpy
# calls on contiguous (rows, N) buffers: a gather of state rows, their products, then sums over
# row blocks. Small arrays make numpy's per-call cost dominate (about 0.4 µs a call on N = 10, three
# times that with a strided or broadcast operand), so the buffers, their row views and these tables
# are made once; every row of a block that has nothing to do carries an exact identity (a product
# with 1, a sum with −0.0) instead of costing a call of its own.
#
# The rotation R{q}ᵀ w of specific_force, its 3×3 entries in "blocks" by the component of w they
# multiply, block j = [R₀ⱼ, R₁ⱼ, R₂ⱼ] (so that s = block₀ wx + block₁ wy + block₂ wz, summed in that
# order, as specific_force does). Each entry is a sum of up to four signed quadratic terms, in
# specific_force's order; its 2·(a ± b) are summed as 2a ± 2b (exact: doubling is). The products
# are (left state row, right state row, multiplier); _Z is the −0.0 that an entry with fewer terms
# adds (x + −0.0 is x, to the last bit, also for x = ±0.0).
_Z = (_ONE, _ONE, -0.0)
_ST_M_TERMS = (
    # R₀₀ = q0² + q1² − q2² − q3²; R₁₀ = 2(q1q2 − q0q3); R₂₀ = 2(q1q3 + q0q2)
    ((0, 0, 1.0), (1, 1, 1.0), (2, 2, -1.0), (3, 3, -1.0)),
    ((1, 2, 2.0), (0, 3, -2.0), _Z, _Z),
    ((1, 3, 2.0), (0, 2, 2.0), _Z, _Z),
    # R₀₁ = 2(q1q2 + q0q3); R₁₁ = q0² − q1² + q2² − q3²; R₂₁ = 2(q2q3 − q0q1)
    ((1, 2, 2.0), (0, 3, 2.0), _Z, _Z),
    ((0, 0, 1.0), (1, 1, -1.0), (2, 2, 1.0), (3, 3, -1.0)),
    ((2, 3, 2.0), (0, 1, -2.0), _Z, _Z),
    # R₀₂ = 2(q1q3 − q0q2); R₁₂ = 2(q2q3 + q0q1); R₂₂ = q0² − q1² − q2² + q3²
    ((1, 3, 2.0), (0, 2, -2.0), _Z, _Z),
    ((2, 3, 2.0), (0, 1, 2.0), _Z, _Z),
    ((0, 0, 1.0), (1, 1, -1.0), (2, 2, -1.0), (3, 3, 1.0)),
)
# Product rows P (per drone: the multiplier is a float or the name of a per-drone constant):
#   0..8    the entries' first terms     9 k_l·ΣΩ² (P[9] is set to ΣΩ² before the multipliers)
#   10..18  −(d/m)·V, each component three times (the w of block 0, 1, 2)       19 1/m
#   20..28  the entries' second terms    29 −0.0
#   30..38  F_ext/m, each component three times (set_external_wrench)         39 −0.0
#   40..48  the entries' third terms     49..57 their fourth terms
#   58..60  scratch: the specific force is summed here    61..63 ω_B    64 z
# so that Q = P[0:20] + P[20:40] holds [the entries' first two terms summed (0..8), k_l ΣΩ² (9)]
# and [w = F_ext/m − (d/m) V per block (10..18), 1/m (19)]; two more sums complete the entries;
# T = Q[0:10] ⊙ Q[10:20] is [every entry times its w (0..8), k_l ΣΩ²/m (9)], and the specific
# force is T[0:3] + T[3:6] + T[6:9], plus the thrust on z; P[58:64] is then (f_B, ω_B).
_ST_ROWS: tuple[tuple[int, int, float | str], ...] = (
    *(terms[0] for terms in _ST_M_TERMS), (_ONE, _ONE, "k_l"),
    *((row, _ONE, "-drag") for row in (7, 7, 7, 8, 8, 8, 9, 9, 9)), (_ONE, _ONE, "inv_mass"),
    *(terms[1] for terms in _ST_M_TERMS), _Z,
    *((_ONE, _ONE, f"fom{j}") for j in (0, 0, 0, 1, 1, 1, 2, 2, 2)), _Z,
    *(terms[2] for terms in _ST_M_TERMS),
    *(terms[3] for terms in _ST_M_TERMS),
    (_ONE, _ONE, 0.0), (_ONE, _ONE, 0.0), (_ONE, _ONE, 0.0),
    (4, _ONE, 1.0), (5, _ONE, 1.0), (6, _ONE, 1.0), (13, _ONE, 1.0),
)
_ST_THRUST, _ST_FOM, _ST_OUT = 9, slice(30, 39), slice(58, 64)


def _rotor_matrix(thrust_gain: float, roll_gain: float, pitch_gain: float,
                  yaw_gain: float) -> NDArray[np.float64]:
    """The 4×4 matrix of :func:`rotor_accelerations` in Ω² (its external-torque part checked to be
    the identity), read off the function run on symbols: (2.9a)'s M with rows scaled by 1/m, I⁻¹."""
    squares = [_Polynomial.symbol(f"s{j}") for j in range(4)]
    torques = [_Polynomial.symbol(f"t{r}") for r in range(3)]
    rows = rotor_accelerations(thrust_gain, roll_gain, pitch_gain, yaw_gain,
                               *squares, *torques)  # type: ignore[arg-type]
    matrix = np.zeros((4, 4))
    for r, poly in enumerate(rows):
        terms = dict(_Polynomial.lift(poly).terms)
        for j in range(4):
            matrix[r, j] = terms.pop((f"s{j}",), 0.0)
        if terms != ({} if r == 0 else {(f"t{r - 1}",): 1.0}):
            raise ValueError(f"rotor_accelerations: row {r} is not linear in Ω² plus the torque")
    return matrix


# ================================================================== per-drone constants


@dataclass(frozen=True)
class _Constants:
    """Per-drone constants of the step, precomputed once from :class:`CrazyflieParams`."""

    inv_mass: float
    drag_over_mass: float
    gravity: float
    inv_inertia: tuple[float, float, float]
    gamma: tuple[float, float, float]
    gamma1: float
    k_l: float
    # rotor_accelerations' gains: (2.9a)'s row scales over m, I_xx, I_yy, I_zz.
    gains: tuple[float, float, float, float]
    # Rotor coefficients per mode (0: accelerating I_r⁺, 1: decelerating I_r⁻): for every stage
    # node τ, Ω(t+τ) = c0 Ω + c1 i + c2 V; then i(t+h) = d0 Ω + d1 i + d2 V.
    omega_coef: tuple[tuple[tuple[float, float, float], ...], tuple[tuple[float, float, float], ...]]
    current_coef: tuple[tuple[float, float, float], tuple[float, float, float]]
    # drive_ratios' arguments after the duties: (5.1)'s a, b, c, its PWM full scale, the speed scale.
    duty_map: tuple[float, float, float, float, float]


@functools.lru_cache(maxsize=512)
def _rotor_zoh(motor: DCMotorParams, accelerating: bool,
               duration: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Rows ``(Φ₀₀, Φ₀₁, Γ₀)`` and ``(Φ₁₀, Φ₁₁, Γ₁)`` of :func:`zoh_discretization`, as floats,
    remembered: the matrix exponential is the costly part of building a fleet (scipy's expm on a
    3×3 matrix takes 20 µs on a quiet machine but several ms when OpenBLAS's threads wait for a
    busy core), and the drones of a fleet, and the step multiples of a held interval, share most
    of their (motor, duration) pairs."""
    phi, gamma = zoh_discretization(motor, accelerating, duration)
    return ((float(phi[0, 0]), float(phi[0, 1]), float(gamma[0])),
            (float(phi[1, 0]), float(phi[1, 1]), float(gamma[1])))


def _constants(p: CrazyflieParams, nodes: Sequence[float], step: float) -> _Constants:
    omega_coef = []
    current_coef = []
    for accelerating in (True, False):
        omega_coef.append(tuple(_rotor_zoh(p.motor, accelerating, c * step)[0] for c in nodes))
        current_coef.append(_rotor_zoh(p.motor, accelerating, step)[1])
    ixx, iyy, izz = p.inertia
    inv_mass = 1.0 / p.total_mass
    inv_inertia = (1.0 / ixx, 1.0 / iyy, 1.0 / izz)
    k_l, arm_k, _, b = (float(v) for v in mixer_row_scale(p))
    full_speed = p.motor.steady_state_speed(p.thrust_map.calibration_voltage)
    tm = p.thrust_map
    return _Constants(
        inv_mass=inv_mass,
        drag_over_mass=p.d_air / p.total_mass,
        gravity=p.gravity,
        inv_inertia=inv_inertia,
        gamma=p.gamma_rot,
        k_l=p.k_l,
        gamma1=p.gamma1,
        gains=(k_l * inv_mass, arm_k * inv_inertia[0], arm_k * inv_inertia[1], b * inv_inertia[2]),
        omega_coef=(omega_coef[0], omega_coef[1]),
        current_coef=(current_coef[0], current_coef[1]),
        duty_map=(tm.a, tm.b, tm.c, tm.pwm_max,
                  math.sqrt(p.gravity / 1000.0 / (4.0 * p.k_l)) / full_speed),
    )


@dataclass(frozen=True)
class DroneState:
    """A copy of one drone's physical state (SI units; world frame Z up; q scalar-first)."""

    quaternion: NDArray[np.float64]
    """q_GB [w, x, y, z], body to world."""
    angular_velocity: NDArray[np.float64]
    """ω_B [rad/s] in the body frame."""
    position: NDArray[np.float64]
    """P_G [m]."""
    velocity: NDArray[np.float64]
    """V_G [m/s]."""
    rotor_speed: NDArray[np.float64]
    """Ω_1..4 [rad/s]."""
    motor_current: NDArray[np.float64]
    """i_a,1..4 [A]."""
    on_ground: bool
    """True if the last step ended in contact with the floor."""


class QuadrotorFleet:
    """State and fixed-step physics of N Crazyflies (pure: no clock, no I/O, deterministic).

    Args:
        params: one :class:`CrazyflieParams` per drone (the TRUE plant, perturbed or not).
        step: integration step h [s] (default 1 ms); positive, finite, at most 10 ms.
        integrator: ``"rk4"`` or ``"rk5"`` (Dormand-Prince 5th-order weights, fixed step).
        backend: ``"auto"``, ``"scalar"`` (the per-drone kernel, RK4 only) or ``"vector"`` (the
            fleet kernel); the same model, evaluated at a different speed.
        max_held_steps: the longest interval, in steps, integrated as one step (:meth:`step`);
            1 (the default) integrates every step.
        guard: a context manager (a lock) that :meth:`step` and the integration of pending steps
            run under, for a fleet read from several threads (the simulated world passes one):
            a read may integrate the pending steps, and without the guard a read beside a step
            in another thread could integrate the same steps twice. None: no guard.
    """

    def __init__(self, params: Sequence[CrazyflieParams], step: float = 1e-3,
                 integrator: str = "rk4", backend: str = "auto", max_held_steps: int = 1,
                 guard: contextlib.AbstractContextManager | None = None) -> None:
        if (not isinstance(step, int | float) or isinstance(step, bool)
                or not math.isfinite(step) or step <= 0.0):
            raise ParameterError(
                f"physics step must be a positive finite number of seconds, got {step!r}")
        if step > 0.01:
            raise ParameterError(f"physics step {step} s is too coarse for the rotor and attitude "
                                 "dynamics; expected at most 0.01 s")
        if (not isinstance(max_held_steps, int | np.integer) or isinstance(max_held_steps, bool)
                or max_held_steps < 1):
            raise ParameterError(
                f"max_held_steps must be a whole number of steps >= 1, got {max_held_steps!r}")
        if max_held_steps * step > 0.01 + 1e-12:
            raise ParameterError(f"a held interval of {max_held_steps} steps of {step} s is too coarse for "
                                 "the rotor and attitude dynamics; expected at most 0.01 s")
        params = list(params)
        if not params:
            raise ParameterError("a fleet needs at least one drone")
        for i, p in enumerate(params):
            if not isinstance(p, CrazyflieParams):
                raise ParameterError(f"params[{i}] must be CrazyflieParams, got {type(p).__name__}")
        if backend not in ("auto", "scalar", "vector"):
            raise ParameterError(
                f"unknown backend {backend!r}; expected 'auto', 'scalar' or 'vector'")
        self.params: tuple[CrazyflieParams, ...] = tuple(params)
        self.n = len(params)
        self.step_size = float(step)
        self.tableau: ButcherTableau = tableau(integrator)
        if backend == "scalar" and self.tableau != RK4:
            raise ParameterError(f"the scalar backend integrates with rk4 only, not {integrator!r}; "
                                 "use backend 'vector' or 'auto'")
        if backend == "auto":
            small = self.n <= SCALAR_BACKEND_MAX_DRONES and self.tableau == RK4
            backend = "scalar" if small else "vector"
        self.backend = backend
        nodes = self.tableau.distinct_nodes
        if nodes[0] != 0.0 or nodes[-1] != 1.0:
            raise ParameterError(f"integrator {integrator!r} must have nodes spanning [0, 1]")
        self._nodes = nodes
        self._stage_node = tuple(nodes.index(c) for c in self.tableau.c)
        h = self.step_size
        self.max_held_steps = int(max_held_steps)
        """Longest interval, in steps of h, integrated as one step (see :meth:`step`)."""
        self._consts = [_constants(p, nodes, h) for p in params]
        self._consts_by_steps: dict[int, list[_Constants]] = {1: self._consts}
        self.steps_taken = 0
        """Steps of h the fleet has been advanced by (integrated or pending)."""
        self._pending = 0  # steps of h advanced but not integrated yet (< max_held_steps)
        # step() and _flush() under the guard: the pending steps integrated once (module docstring)
        self._integrating = guard if guard is not None else contextlib.nullcontext()
        self.integrations = 0
        """Integration steps taken (each over one held interval of 1 .. max_held_steps steps)."""
        n = self.n
        # Canonical state as arrays; the per-drone kernel works on lists and syncs on access.
        self._x = np.zeros((n, _NSTATE))
        self._x[:, 0] = 1.0
        self._x[:, _ONE] = 1.0
        self._z = np.zeros((n, 4, 3))  # per rotor [Ω, i_a, applied voltage B_e·U_m]
        self._drive = np.zeros((n, 4))
        self._drive_rows = self._drive.tolist()  # the per-drone kernel's copy (_sync_drive)
        self._drive_dirty = False
        self._voltage = np.array([p.battery_voltage for p in params])
        self._s_voltage = self._voltage.tolist()  # the same as floats, for the per-drone fast paths
        self._force = np.zeros((n, 3))
        self._force_over_mass = [(0.0, 0.0, 0.0)] * n  # F_ext/m per drone as floats (sensor_truth)
        self._torque = np.zeros((n, 3))
        self._on_ground = np.zeros(n, dtype=bool)
        self._any_on_ground = False
        self._last_impact_speed = np.zeros(n)
        self._max_impact_speed = np.zeros(n)
        self._scalar_dirty = False
        self._setup_fleet_access()
        if self.backend == "vector":
            self._setup_vector()
        else:
            self._setup_scalar()
        # the tables of every interval length up to the held limit, now rather than at the first
        # interval of that length (their matrix exponentials would stall that step)
        for k in range(2, self.max_held_steps + 1):
            if self.backend == "vector":
                self._vector_tables(k)
            else:
                self._scalar_steppers(k)
        self._inputs_changed()

    def _setup_fleet_access(self) -> None:
        """The buffers, row views and tables of the fleet-wide accessors (:meth:`sensor_truth_all`,
        :meth:`imu_truth_all`, :meth:`set_motor_duty_trusted_all`), made once: their per-call cost
        on a few drones is numpy's per-call cost, so each is a fixed sequence of numpy calls on
        contiguous preallocated arrays (see :data:`_ST_ROWS`)."""
        n = self.n
        consts = self._consts
        per_drone = {"k_l": [k.k_l for k in consts], "-drag": [-k.drag_over_mass for k in consts],
                     "inv_mass": [k.inv_mass for k in consts]}
        rows = len(_ST_ROWS)
        mult = np.empty((rows, n))
        for r, (_, _, m) in enumerate(_ST_ROWS):
            # F_ext/m starts at 0 (no external force) and follows set_external_wrench
            mult[r] = (0.0 if m.startswith("fom") else per_drone[m]) if isinstance(m, str) else m
        self._st_mult = mult
        index = np.array([a for a, _, _ in _ST_ROWS] + [b for _, b, _ in _ST_ROWS], dtype=np.intp)
        pair = np.empty((2 * rows, n))
        prod = np.empty((rows, n))
        q = np.empty((20, n))
        t = np.empty((10, n))
        om = np.empty((4, n))
        sq = np.empty((4, n))
        speed_t = self._z[:, :, 0].T   # _z is never replaced: a view for good
        on_ground = self._on_ground    # (idem)
        ground = np.zeros((10, n))     # q[9:19] of a drone on the floor: no thrust, w = g ẑ
        ground[7:10] = [k.gravity for k in consts]
        left, right = pair[:rows], pair[rows:]
        sq0, sq1, sq2, sq3 = sq
        thrust = prod[_ST_THRUST]
        first, second, third, fourth = prod[0:20], prod[20:40], prod[40:49], prod[49:58]
        entries, q_m, q_w, q_ground = q[0:9], q[0:10], q[10:20], q[9:19]
        t0, t1, t2, t_thrust = t[0:3], t[3:6], t[6:9], t[9]
        force, force_z = prod[58:61], prod[60]
        mul, add, copyto = np.multiply, np.add, np.copyto

        def sensor_rows(x: NDArray[np.float64], any_on_ground: bool) -> None:
            """prod[58:64] = (f_B, ω_B) and prod[64] = z of every drone, from the state rows ``x``
            ((≥ 14, N), the state layout) and the rotor speeds."""
            x.take(index, 0, pair, "clip")   # (the method, positional: np.take's keywords cost 3x)
            mul(left, right, prod)
            om[:] = speed_t
            mul(om, om, sq)
            add(sq0, sq1, thrust)            # ΣΩ², summed in specific_force's order
            add(thrust, sq2, thrust)
            add(thrust, sq3, thrust)
            mul(prod, mult, prod)
            add(first, second, q)
            if any_on_ground:
                copyto(q_ground, ground, "same_kind", on_ground)
            add(entries, third, entries)
            add(entries, fourth, entries)
            mul(q_m, q_w, t)
            add(t0, t1, force)
            add(force, t2, force)
            add(force_z, t_thrust, force_z)

        self._st_rows = sensor_rows
        self._st_source = np.empty((_NSTATE, n))   # the per-drone kernel's state, transposed
        self._st_imu = prod[_ST_OUT].T             # (N, 6) [f_B, ω_B]
        self._st_force, self._st_rate, self._st_height = prod[58:61].T, prod[61:64].T, prod[64]
        self._st_speed = self._z[:, :, 0]
        self._vector = self.backend == "vector"
        # drive_ratios over the fleet: its constants expanded to (N, 4) (a broadcast operand costs
        # twice a plain one), the applied voltage B_e per motor kept beside _voltage
        duty_map = [np.array([[k.duty_map[j]] * 4 for k in consts]) for j in range(5)]
        a4, b4, c4, pwm4, scale4 = duty_map
        zeros4, ones4 = np.zeros((n, 4)), np.ones((n, 4))
        work, grams = np.empty((n, 4)), np.empty((n, 4))
        maximum, minimum, sqrt = np.maximum, np.minimum, np.sqrt

        def drive_ratios_all(duty: NDArray[np.float64], out: NDArray[np.float64]) -> None:
            """out = drive_ratios of every row of ``duty`` (N, 4), with its operations in its
            order: min(sqrt(max((a p + b) p + c, 0)) · scale, 1) for p = clip(d, 0, 1) · pwm_max."""
            maximum(duty, zeros4, out=work)
            minimum(work, ones4, out=work)
            mul(work, pwm4, work)
            mul(a4, work, grams)
            add(grams, b4, grams)
            mul(grams, work, grams)
            add(grams, c4, grams)
            maximum(grams, zeros4, out=grams)
            sqrt(grams, grams)
            mul(grams, scale4, grams)
            minimum(grams, ones4, out=out)

        self._drive_ratios_all = drive_ratios_all
        self._drive_new = np.empty((n, 4))
        self._applied = np.empty((n, 4))
        self._voltage4 = np.repeat(self._voltage[:, None], 4, axis=1)
        self._applied_view = self._z[:, :, 2]

    # ------------------------------------------------------------------ inputs

    def set_motor_duty(self, duty: ArrayLike) -> None:
        """PWM duty [0, 1] per motor, shape (N, 4) (or (4,) for all drones). Clipped to [0, 1];
        non-finite values raise. The duty is mapped to the drive ratio U_m = h(d)
        (:func:`drive_ratios`)."""
        d = self._checked(duty, (self.n, 4), "motor duty").tolist()
        if self._pending:
            self._flush()
        self._sync_drive()
        for i, c in enumerate(self._consts):
            self._drive[i] = drive_ratios(d[i], *c.duty_map)
        self._drive_written()
        self._inputs_changed()

    def set_drone_motor_duty(self, index: int, duty: Sequence[float]) -> None:
        """Fast path of :meth:`set_motor_duty` for one drone (four floats, same map and clipping),
        for the simulated firmware that sets its motors every millisecond."""
        values = list(map(float, duty))
        for d in values:
            if not math.isfinite(d):
                raise ParameterError(f"motor duty must be finite, got {list(duty)}")
        if len(values) != 4:
            raise ParameterError(f"motor duty of one drone must be 4 numbers, got {list(duty)}")
        ratios = drive_ratios(values, *self._consts[index].duty_map)
        if self._pending:
            self._flush()
        self._sync_drive()
        self._drive[index] = ratios
        self._drive_written()
        self._drone_inputs_changed(index, ratios)

    def set_drone_motor_duty_trusted(self, index: int, duty: Sequence[float]) -> None:
        """:meth:`set_drone_motor_duty` without its checks, for a caller whose four duties are
        finite floats by construction (the simulated firmware's PWM ratios); ``index`` must be a
        drone of this fleet. Duties outside [0, 1] are still clipped by the map."""
        ratios = drive_ratios(duty, *self._consts[index].duty_map)
        if self._pending:
            if ratios == self._drive_row(index):
                return  # the same input: the pending interval goes on
            self._flush()
        if self.backend == "scalar":
            # the array copy of U_m is brought up to date when it is read (_sync_drive)
            self._drive_rows[index] = ratios
            self._drive_dirty = True
            v = self._s_voltage[index]
            self._s_inputs[index] = ([u * v for u in ratios], self._s_inputs[index][1])
        else:
            self._drive[index] = ratios
            self._drone_inputs_changed(index, ratios)

    def set_motor_duty_trusted_all(self, duty: NDArray[np.float64]) -> None:
        """:meth:`set_drone_motor_duty_trusted` of every drone at once: ``duty`` an (N, 4) float64
        array of finite values (a vectorised simulated firmware's PWM ratios), not checked; values
        outside [0, 1] are still clipped by the map. The same result, to the last bit, as calling
        the per-drone method for each row (the same map, :func:`drive_ratios`, in numpy). The
        array is not kept. About a dozen numpy calls on preallocated (N, 4) arrays."""
        if self._pending:
            new = self._drive_new
            self._drive_ratios_all(duty, new)
            self._sync_drive()
            if np.array_equal(new, self._drive):
                return  # the same input: the pending interval goes on
            self._flush()
            self._drive[:] = new
        else:
            self._drive_ratios_all(duty, self._drive)
            self._drive_dirty = False  # (every row written)
        if self._vector:
            # (the fleet kernel never reads _drive_rows: they are left as they are)
            applied = self._applied
            np.multiply(self._drive, self._voltage4, applied)
            self._applied_view[:] = applied
        else:
            self._drive_written()
            volts = (self._drive * self._voltage4).tolist()
            inputs = self._s_inputs
            for i in range(self.n):
                inputs[i] = (volts[i], inputs[i][1])

    def _drive_row(self, index: int) -> list[float]:
        """Drone ``index``'s U_m as floats (the trusted path's comparison with a new input)."""
        if self.backend == "scalar":
            return self._drive_rows[index]
        return self._drive[index].tolist()

    def _sync_drive(self) -> None:
        """Bring the (N, 4) array of U_m up to date with the trusted path's rows (scalar kernel)."""
        if self._drive_dirty:
            self._drive[:] = self._drive_rows
            self._drive_dirty = False

    def _drive_written(self) -> None:
        """After a write to the array of U_m: the trusted path's rows follow it."""
        self._drive_rows = self._drive.tolist()

    def set_drone_battery_voltage(self, index: int, voltage: float) -> None:
        """Fast path of :meth:`set_battery_voltage` for one drone [V], in [0, 5]."""
        v = float(voltage)
        if not math.isfinite(v) or not 0.0 <= v <= 5.0:
            raise ParameterError(f"battery voltage must be within [0, 5] V, got {voltage!r}")
        if self._pending:
            if v == self._s_voltage[index]:
                return  # the same input: the pending interval goes on
            self._flush()
        self._voltage[index] = v
        self._s_voltage[index] = v
        self._voltage4[index] = v
        self._drone_inputs_changed(index)

    def _drone_inputs_changed(self, i: int, ratios: Sequence[float] | None = None) -> None:
        """Drone ``i``'s applied voltages B_e·U_m, from ``ratios`` (its U_m as floats) if given."""
        v = float(self._voltage[i])
        self._sync_drive()
        applied = [float(u) * v for u in (self._drive[i] if ratios is None else ratios)]
        if self.backend == "vector":
            self._z[i, :, 2] = applied
        else:
            self._s_inputs[i] = (applied, self._s_inputs[i][1])

    def set_drive_ratio(self, drive_ratio: ArrayLike) -> None:
        """Set U_m ∈ [0, 1] of (2.33) directly (bypassing the PWM map), shape (N, 4)."""
        u = self._checked(drive_ratio, (self.n, 4), "drive ratio")
        if self._pending:
            self._flush()
        self._sync_drive()
        self._drive[:] = np.clip(u, 0.0, 1.0)
        self._drive_written()
        self._inputs_changed()

    def set_battery_voltage(self, voltage: ArrayLike) -> None:
        """Battery voltage B_e [V] per drone, shape (N,), in [0, 5]."""
        v = self._checked(voltage, (self.n,), "battery voltage")
        if np.any(v < 0.0) or np.any(v > 5.0):
            raise ParameterError(f"battery voltage must be within [0, 5] V, got {v.tolist()}")
        if self._pending:
            self._flush()
        self._voltage[:] = v
        self._s_voltage = self._voltage.tolist()
        self._voltage4[:] = self._voltage[:, None]
        self._inputs_changed()

    def set_external_wrench(self, force_world: ArrayLike, torque_body: ArrayLike) -> None:
        """External force [N] in the world frame and torque [N·m] in the body frame, (N, 3)."""
        force = self._checked(force_world, (self.n, 3), "external force")
        torque = self._checked(torque_body, (self.n, 3), "external torque")
        if self._pending:
            if np.array_equal(force, self._force) and np.array_equal(torque, self._torque):
                return  # the same input: the pending interval goes on
            self._flush()
        self._force[:] = force
        self._force_over_mass = [(fx * c.inv_mass, fy * c.inv_mass, fz * c.inv_mass)
                                 for (fx, fy, fz), c in zip(self._force.tolist(), self._consts, strict=True)]
        # sensor_truth_all's F_ext/m rows, each component three times (_ST_ROWS)
        self._st_mult[_ST_FOM] = np.repeat(np.array(self._force_over_mass).T, 3, axis=0)
        self._torque[:] = torque
        self._inputs_changed()

    @property
    def drive_ratio(self) -> NDArray[np.float64]:
        """Current U_m per motor, (N, 4) copy."""
        self._sync_drive()
        return self._drive.copy()

    @property
    def battery_voltage(self) -> NDArray[np.float64]:
        """Current B_e [V] per drone, (N,) copy."""
        return self._voltage.copy()

    @staticmethod
    def _checked(value: ArrayLike, shape: tuple[int, ...], what: str) -> NDArray:
        a = np.asarray(value, dtype=np.float64)
        try:
            a = np.broadcast_to(a, shape)
        except ValueError:
            raise ParameterError(f"{what} must have shape {shape}, got {a.shape}") from None
        if not np.all(np.isfinite(a)):
            raise ParameterError(f"{what} must be finite, got {a.tolist()}")
        return a

    def _inputs_changed(self) -> None:
        """The held inputs as the kernels take them: applied voltage B_e·U_m per rotor, the
        external force as F/m − g ẑ and the external torque as I⁻¹ τ [A-6]."""
        self._sync_drive()
        applied = self._drive * self._voltage[:, None]
        inv_m = np.array([[c.inv_mass] for c in self._consts])
        inv_i = np.array([c.inv_inertia for c in self._consts])
        grav = np.array([[0.0, 0.0, c.gravity] for c in self._consts])
        acc_const = self._force * inv_m - grav
        tau_acc = self._torque * inv_i
        if self.backend == "vector":
            self._z[:, :, 2] = applied
            self._x[:, _ACC] = acc_const
            self._v_tau_acc[:] = tau_acc
        else:
            volts = applied.tolist()
            ext = np.concatenate((acc_const, tau_acc), axis=1).tolist()
            self._s_inputs = [(volts[i], tuple(ext[i])) for i in range(self.n)]

    # ------------------------------------------------------------------ state access

    def set_state(self, index: int, *, position: ArrayLike = (0.0, 0.0, 0.0),
                  quaternion: ArrayLike = (1.0, 0.0, 0.0, 0.0),
                  velocity: ArrayLike = (0.0, 0.0, 0.0),
                  angular_velocity: ArrayLike = (0.0, 0.0, 0.0),
                  rotor_speed: ArrayLike | None = None,
                  motor_current: ArrayLike | None = None) -> None:
        """Place drone ``index``. Rotor speeds default to 0; the current defaults to the steady
        state of the given rotor speeds (so spinning rotors start in equilibrium)."""
        if not isinstance(index, int | np.integer) or not 0 <= index < self.n:
            raise ParameterError(f"drone index {index!r} out of range 0..{self.n - 1}")
        if self._pending:
            self._flush()
        self._sync_to_arrays()
        q = np.asarray(quaternion, dtype=np.float64)
        nq = float(np.linalg.norm(q)) if q.shape == (4,) else 0.0
        if q.shape != (4,) or not math.isfinite(nq) or nq == 0.0:
            raise ParameterError(f"quaternion must be 4 finite numbers, not all zero; got {q!r}")
        row = np.empty(_NSTATE)
        row[_Q] = q / nq
        row[_W] = self._vec(angular_velocity, 3, "angular velocity")
        row[_V] = self._vec(velocity, 3, "velocity")
        row[_ONE] = 1.0
        row[_P] = self._vec(position, 3, "position")
        self._x[index, :_NSTATE] = row
        om = np.zeros(4) if rotor_speed is None else self._vec(rotor_speed, 4, "rotor speed")
        if np.any(om < 0.0):
            raise ParameterError(f"rotor speeds must be >= 0 rad/s, got {om.tolist()}")
        motor = self.params[index].motor
        self._z[index, :, 0] = om
        self._z[index, :, 1] = (om * motor.b_m / motor.K_I if motor_current is None
                                else self._vec(motor_current, 4, "motor current"))
        self._on_ground[index] = False
        self._any_on_ground = bool(self._on_ground.any())
        self._sync_from_arrays()

    @staticmethod
    def _vec(value: ArrayLike, size: int, what: str) -> NDArray:
        v = np.asarray(value, dtype=np.float64).reshape(-1)
        if v.shape != (size,) or not np.all(np.isfinite(v)):
            raise ParameterError(f"{what} must be {size} finite numbers, got {value!r}")
        return v

    def state(self, index: int) -> DroneState:
        """A copy of drone ``index``'s state."""
        if self._pending:
            self._flush()
        self._sync_to_arrays()
        x = self._x[index]
        return DroneState(quaternion=x[_Q].copy(), angular_velocity=x[_W].copy(),
                          position=x[_P].copy(), velocity=x[_V].copy(),
                          rotor_speed=self._z[index, :, 0].copy(),
                          motor_current=self._z[index, :, 1].copy(),
                          on_ground=bool(self._on_ground[index]))

    @property
    def positions(self) -> NDArray[np.float64]:
        """P_G [m] of all drones, (N, 3) copy."""
        if self._pending:
            self._flush()
        self._sync_to_arrays()
        return self._x[:, _P].copy()

    @property
    def quaternions(self) -> NDArray[np.float64]:
        """q_GB of all drones, (N, 4) copy."""
        if self._pending:
            self._flush()
        self._sync_to_arrays()
        return self._x[:, _Q].copy()

    @property
    def velocities(self) -> NDArray[np.float64]:
        """V_G [m/s], (N, 3) copy."""
        if self._pending:
            self._flush()
        self._sync_to_arrays()
        return self._x[:, _V].copy()

    @property
    def angular_velocities(self) -> NDArray[np.float64]:
        """ω_B [rad/s], (N, 3) copy."""
        if self._pending:
            self._flush()
        self._sync_to_arrays()
        return self._x[:, _W].copy()

    @property
    def rotor_speeds(self) -> NDArray[np.float64]:
        """Ω [rad/s], (N, 4) copy."""
        if self._pending:
            self._flush()
        self._sync_to_arrays()
        return self._z[:, :, 0].copy()

    @property
    def motor_currents(self) -> NDArray[np.float64]:
        """i_a [A], (N, 4) copy."""
        if self._pending:
            self._flush()
        self._sync_to_arrays()
        return self._z[:, :, 1].copy()

    def integrated_state(self) -> tuple[int, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64],
                                        NDArray[np.float64]]:
        """The state at the end of the last integrated interval, WITHOUT integrating the pending
        steps: ``(behind, P_G (N, 3), q_GB (N, 4), V_G (N, 3), ω_B (N, 3))``, copies, ``behind``
        being how many steps of h it is older than the fleet (:attr:`pending_steps`). For a
        reader that carries the state to its own time anyway (a motion-capture snapshot moved on
        to each frame's exposure), so that reading after every step does not cut the held
        interval; every other reader gets the current state. Under the guard: consistent even
        beside a step in another thread."""
        with self._integrating:
            self._sync_to_arrays()
            x = self._x
            return self._pending, x[:, _P].copy(), x[:, _Q].copy(), x[:, _V].copy(), x[:, _W].copy()

    def sensor_truth(self, index: int) -> tuple[tuple[float, float, float], tuple[float, float, float],
                                                float, tuple[float, float, float, float]]:
        """What the simulated sensors need of drone ``index``, as floats: body rates ω_B [rad/s],
        specific force in the body frame [m/s²] (:func:`specific_force`), height z [m], and rotor
        speeds Ω [rad/s]. Cheaper than :meth:`state` + :meth:`specific_force_body`."""
        if self._pending:
            self._flush()
        if self.backend == "scalar":
            x = self._s_x[index]
            om = self._s_om[index]
        else:
            x = self._x[index, :_NSTATE].tolist()
            om = self._z[index, :, 0].tolist()
        c = self._consts[index]
        acc = specific_force(x, om, self._force_over_mass[index], c.k_l, c.inv_mass, c.drag_over_mass,
                             c.gravity, bool(self._on_ground[index]))
        return (x[4], x[5], x[6]), acc, x[13], (om[0], om[1], om[2], om[3])

    def sensor_truth_all(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64],
                                        NDArray[np.float64]]:
        """:meth:`sensor_truth` of every drone at once, as new arrays (copies, the caller may keep
        or change them): body rates ω_B (N, 3) [rad/s], specific force in the body frame (N, 3)
        [m/s²], heights z (N,) [m] and rotor speeds Ω (N, 4) [rad/s]. Each row is the same, to
        the last bit, as :meth:`sensor_truth` of that drone (the same operations in the same
        order, in numpy: :data:`_ST_ROWS`). A reader of the IMU only: :meth:`imu_truth_all`.
        About 20 numpy calls on the fleet's own preallocated buffers: call it (and
        :meth:`imu_truth_all`, :meth:`set_motor_duty_trusted_all`) from one thread at a time (the
        simulated firmware's), not beside itself in another thread."""
        self._fleet_sensor_rows()
        return (self._st_rate.copy(), self._st_force.copy(), self._st_height.copy(),
                self._st_speed.copy())

    def imu_truth_all(self, out: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """What an ideal IMU measures on every drone: one (N, 6) array, row i
        ``[specific force f_B (3) [m/s²], body rate ω_B (3) [rad/s]]``, bit for bit
        ``(*sensor_truth(i)[1], *sensor_truth(i)[0])``; the cheaper half of
        :meth:`sensor_truth_all` (heights: ``positions[:, 2]``, rotor speeds: :attr:`rotor_speeds`).
        A new array, or written into ``out`` (an (N, 6) float64 array, returned) if given."""
        self._fleet_sensor_rows()
        if out is None:
            return self._st_imu.copy()
        out[...] = self._st_imu
        return out

    def _fleet_sensor_rows(self) -> None:
        """Evaluate specific_force (and gather ω_B, z) of every drone into the accessors' rows."""
        if self._pending:
            self._flush()
        if self._vector:
            self._st_rows(self._X, self._any_on_ground)
        else:
            self._sync_to_arrays()
            source = self._st_source
            source[...] = self._x.T
            self._st_rows(source, self._any_on_ground)

    def specific_force_body(self, index: int | None = None) -> NDArray[np.float64]:
        """What an ideal accelerometer measures [m/s²], body frame, (N, 3): R{q}ᵀ (V̇ + g ẑ)
        (:func:`specific_force`, [A-19]); with ``index``, only that drone's (3,)."""
        if index is not None:
            return np.array(self.sensor_truth(index)[1])
        return np.array([self.sensor_truth(i)[1] for i in range(self.n)])

    def state_vector(self) -> NDArray[np.float64]:
        """All states as one (N, 21) array [q, ω, P, V, Ω, i_a] (for logging and determinism)."""
        if self._pending:
            self._flush()
        self._sync_to_arrays()
        x = self._x
        return np.concatenate((x[:, _Q], x[:, _W], x[:, _P], x[:, _V], self._z[:, :, 0],
                               self._z[:, :, 1]), axis=1)

    # ------------------------------------------------------------------ stepping

    def step(self, count: int = 1) -> None:
        """Advance all drones by ``count`` steps of h with the inputs held.

        The inputs are held between calls that set them, so the integration is deferred: steps
        are counted, and the interval they make is integrated as one step of its length when it
        reaches :attr:`max_held_steps`, or earlier, when the state is read or an input changes
        (every reader and setter of this class does that first, :meth:`_flush`). Nobody sees a
        stale state, and the result does not depend on who reads when, beyond the step-size
        error of the integrator (the rotors are solved exactly over any interval). With
        ``max_held_steps = 1`` every step is integrated at once, as before."""
        with self._integrating:
            self.steps_taken += count
            pending = self._pending + count
            held = self.max_held_steps
            if pending >= held:
                integrate = self._integrate
                while pending >= held:
                    integrate(held)
                    pending -= held
            self._pending = pending

    @property
    def pending_steps(self) -> int:
        """Steps of h advanced but not yet integrated (0 .. :attr:`max_held_steps` − 1)."""
        return self._pending

    def _flush(self) -> None:
        """Integrate the pending steps now, as one step of their length (before a read, or before
        an input that changes the derivative is set). Under the guard with :meth:`step`: a reader
        in another thread (a status print beside the real-time server's stepping thread) may
        integrate the pending steps, but never the same ones twice."""
        with self._integrating:
            k = self._pending
            if k:
                self._pending = 0
                self._integrate(k)

    def _integrate(self, k: int) -> None:
        """One integration step of ``k`` h with the inputs held."""
        self.integrations += 1
        if self.backend == "vector":
            tables = self._v_tables.get(k)
            self._step_vector(*(tables or self._vector_tables(k)))
        else:
            steppers = self._s_steppers.get(k)
            self._step_scalar(steppers or self._scalar_steppers(k))

    def _consts_for(self, k: int) -> list[_Constants]:
        """The per-drone constants of a step of ``k`` h (the rotor coefficients differ)."""
        consts = self._consts_by_steps.get(k)
        if consts is None:
            consts = [_constants(p, self._nodes, k * self.step_size) for p in self.params]
            self._consts_by_steps[k] = consts
        return consts

    @property
    def on_ground(self) -> NDArray[np.bool_]:
        """(N,) True where the last integrated step ended in contact with the floor (the array
        itself: read it, do not write it)."""
        if self._pending:
            self._flush()
        return self._on_ground

    @property
    def last_impact_speed(self) -> NDArray[np.float64]:
        """(N,) vertical speed [m/s] of each drone's last arrival on the floor (the array itself)."""
        if self._pending:
            self._flush()
        return self._last_impact_speed

    @property
    def max_impact_speed(self) -> NDArray[np.float64]:
        """(N,) highest vertical speed [m/s] at which each drone arrived on the floor (the array
        itself)."""
        if self._pending:
            self._flush()
        return self._max_impact_speed

    def _touch_floor(self, i: int, vz: float) -> None:
        """Record drone ``i``'s impact at vertical speed ``vz`` [m/s] as it ends a step on the floor
        (before :attr:`on_ground` is updated for that step)."""
        impact = max(-vz, 0.0)
        if not self._on_ground[i]:
            self._last_impact_speed[i] = impact
        if impact > self._max_impact_speed[i]:
            self._max_impact_speed[i] = impact

    # ---- fleet kernel ("vector")

    def _setup_vector(self) -> None:
        c = self._consts
        n = self.n
        s = len(self._nodes)
        # The fleet kernel keeps its state transposed, (25, N): every row is contiguous, which
        # makes numpy's small-array operations cheaper. self._x stays an (N, 25) view of it.
        wide = np.zeros((_NWIDE, n))
        wide[:_NSTATE] = self._x.T
        wide[_GAM] = np.array([k.gamma for k in c]).T
        wide[_G1] = [k.gamma1 for k in c]
        self._X = wide
        self._x = wide.T
        # rotor_accelerations as one product: [M | τ_ext/I] (N, 4, 5) times [Ω²; 1] (N, 5, S), so
        # that the external torque needs no separate addition (column 4, set by _inputs_changed)
        mixer = np.zeros((n, 4, 5))
        mixer[:, :, :4] = [_rotor_matrix(*k.gains) for k in c]
        self._v_mixer = mixer
        self._v_tau_acc = mixer[:, 1:4, 4]
        self._v_squares = np.ones((n, 5, s))  # rows 0..3: Ω² at the nodes; row 4 stays 1
        # SELECTᵀ is a selection (one 1 per row): the factor blocks of a state are a gather of
        # its rows, cheaper than the product with the 0/1 matrix and equal to it.
        self._v_factor_rows = np.argmax(_SELECT, axis=0)
        self._v_coef_t = np.ascontiguousarray(_COEF.T)
        self._v_chain = np.ascontiguousarray(_SELECT.T @ _COEF.T)
        self._v_products = np.zeros((self.tableau.stages, _NTERMS, n))
        self._v_ones4 = np.ones(4)
        self._v_x_nodes = np.zeros((s, _NWIDE, n))
        self._v_tmp = np.zeros((3 * _NTERMS, n))
        self._v_tmp2 = np.zeros((3 * _NTERMS, n))
        self._v_spare = np.empty_like(wide)
        self._v_tables: dict[int, tuple] = {}
        self._vector_tables(1)

    def _vector_tables(self, k: int) -> tuple:
        """The fleet kernel's step-size dependent tables for a step of ``k`` h: the rotor maps
        [Ω, i, V] -> [Ω(t + c_j H) at each node, i(t + H)] for I_r⁺ then I_r⁻ (H = k h), the stage
        maps h a_sj (SELECTᵀ COEFᵀ) and the weights H b_j."""
        consts = self._consts_for(k)
        n = self.n
        s = len(self._nodes)
        big_h = k * self.step_size
        maps = np.zeros((n, 3, 2 * (s + 1)))
        for i, c in enumerate(consts):
            for mode in (0, 1):
                base = mode * (s + 1)
                for j, coef in enumerate(c.omega_coef[mode]):
                    maps[i, :, base + j] = coef
                maps[i, :, base + s] = c.current_coef[mode]
        # Stage algebra on the products P_j: f_s = SELECTᵀ x_node(s) + Σ_j H a_sj (SELECTᵀ COEFᵀ) P_j.
        stage_maps = tuple(tuple((j, (big_h * a) * self._v_chain) for j, a in enumerate(row) if a != 0.0)
                           for row in self.tableau.a)
        hb = np.array([big_h * b for b in self.tableau.b])
        tables = (maps, stage_maps, hb)
        self._v_tables[k] = tables
        return tables

    def _step_vector(self, motor_maps: NDArray[np.float64], stage_maps: tuple,
                     hb: NDArray[np.float64]) -> None:
        n = self.n
        s = len(self._nodes)
        z = self._z
        # Rotors: exact solution of (2.35), I_r chosen by the change over the step (2.34).
        both = z @ motor_maps
        accelerating = both[..., s - 1] >= z[:, :, 0]
        r = np.where(accelerating[..., None], both[..., :s + 1], both[..., s + 1:])
        om_nodes = np.maximum(r[..., :s], 0.0)
        squares = self._v_squares
        np.multiply(om_nodes, om_nodes, out=squares[:, :4, :])
        acc = np.matmul(self._v_mixer, squares)  # (N, 4, S): rotor_accelerations
        # Rigid body (2.22): explicit Runge-Kutta driven by the rotor speeds at the stage nodes.
        x = self._X
        x_nodes = self._v_x_nodes
        x_nodes[:] = x
        x_nodes[:, 14:18, :] = acc.transpose(2, 1, 0)
        f_nodes = np.take(x_nodes, self._v_factor_rows, axis=1)  # (S, 3K, N) = SELECTᵀ x_node
        k = _NTERMS
        prods = self._v_products
        tmp, tmp2 = self._v_tmp, self._v_tmp2
        for stage, node in enumerate(self._stage_node):
            f = f_nodes[node]
            maps = stage_maps[stage]
            if maps:
                # (the product's buffer takes the sum: a + b is b + a to the last bit)
                f = np.matmul(maps[0][1], prods[maps[0][0]], out=tmp)
                f += f_nodes[node]
                for j, m in maps[1:]:
                    f += np.matmul(m, prods[j], out=tmp2)
            p = prods[stage]
            np.multiply(f[:k], f[k:2 * k], out=p)
            p *= f[2 * k:]
        weighted = (hb @ prods.reshape(prods.shape[0], -1)).reshape(k, n)
        # the new state goes to the other of two buffers (the old one is the x of this step)
        xn = self._v_spare
        np.add(x, self._v_coef_t @ weighted, out=xn)
        self._v_spare = x
        q = xn[0:4]
        q *= 1.0 / np.sqrt(self._v_ones4 @ (q * q))
        z[:, :, 0] = om_nodes[..., s - 1]
        z[:, :, 1] = r[..., s]
        self._X = xn
        self._x = xn.T
        if xn[13].min() < 0.0:
            below = xn[13] < 0.0
            for i in np.flatnonzero(below).tolist():
                row = self._x[i]
                self._touch_floor(i, float(row[9]))
                row[:_NSTATE] = rest_on_floor(row)
            self._on_ground[:] = below
            self._any_on_ground = True
        elif self._any_on_ground:
            self._on_ground[:] = False
            self._any_on_ground = False

    # ---- per-drone kernel ("scalar")

    def _setup_scalar(self) -> None:
        self._s_steppers: dict[int, list] = {}
        self._scalar_steppers(1)
        self._sync_from_arrays()

    def _scalar_steppers(self, k: int) -> list:
        """The per-drone RK4 closures of a step of ``k`` h."""
        steppers = [self._make_scalar_rk4(c, k * self.step_size) for c in self._consts_for(k)]
        self._s_steppers[k] = steppers
        return steppers

    def _sync_from_arrays(self) -> None:
        if self.backend != "scalar":
            return
        self._s_x = self._x.tolist()
        self._s_om = self._z[:, :, 0].tolist()
        self._s_ia = self._z[:, :, 1].tolist()
        self._scalar_dirty = False

    def _sync_to_arrays(self) -> None:
        if not self._scalar_dirty:
            return
        self._x = np.array(self._s_x)
        self._z[:, :, 0] = self._s_om
        self._z[:, :, 1] = self._s_ia
        self._scalar_dirty = False

    def _make_scalar_rk4(self, c: _Constants, h: float):
        """Closure: one step of ``h`` of one drone on floats. Rotors (2.34)-(2.35) exactly, then the
        classical RK4 step of :func:`rigid_body_derivative` with :func:`rotor_accelerations` at the
        nodes 0, ½ and 1."""
        hh, h6 = 0.5 * h, h / 6.0
        g2, g3, g4 = c.gamma
        g1 = c.gamma1
        gains = c.gains
        omega_plus, omega_minus = c.omega_coef
        cur_plus, cur_minus = c.current_coef
        a_end, b_end, c_end = omega_plus[-1]
        # per mode, flat: Ω at the three nodes (3 coefficients each), then i at the end of the step
        flat_plus = (*omega_plus[0], *omega_plus[1], *omega_plus[2], *cur_plus)
        flat_minus = (*omega_minus[0], *omega_minus[1], *omega_minus[2], *cur_minus)
        tg, rg, pg, yg = gains
        deriv = rigid_body_derivative
        rotor_acc = rotor_accelerations
        sqrt = math.sqrt

        def stepper(x, om, ia, volts, ext):
            fx, fy, fz, tx, ty, tz = ext
            # Rotors: exact solution of (2.35), I_r chosen by the change over the step (2.34).
            # Speeds are clamped at 0; sqrt(w·w) is w again for w >= 0, so the end speed is w.
            sq0 = []
            sq1 = []
            sq2 = []
            new_om = []
            new_ia = []
            for o, i, v in zip(om, ia, volts, strict=True):
                if a_end * o + b_end * i + c_end * v >= o:
                    k00, k01, k02, k10, k11, k12, k20, k21, k22, d0, d1, d2 = flat_plus
                else:
                    k00, k01, k02, k10, k11, k12, k20, k21, k22, d0, d1, d2 = flat_minus
                w = k00 * o + k01 * i + k02 * v
                sq0.append(w * w if w > 0.0 else 0.0)
                w = k10 * o + k11 * i + k12 * v
                sq1.append(w * w if w > 0.0 else 0.0)
                w = k20 * o + k21 * i + k22 * v
                if w < 0.0:
                    w = 0.0
                sq2.append(w * w)
                new_om.append(w)
                new_ia.append(d0 * o + d1 * i + d2 * v)
            t0, a0, b0, c0 = rotor_acc(tg, rg, pg, yg, sq0[0], sq0[1], sq0[2], sq0[3], tx, ty, tz)
            t1, a1, b1, c1 = rotor_acc(tg, rg, pg, yg, sq1[0], sq1[1], sq1[2], sq1[3], tx, ty, tz)
            t2, a2, b2, c2 = rotor_acc(tg, rg, pg, yg, sq2[0], sq2[1], sq2[2], sq2[3], tx, ty, tz)
            # Rigid body: RK4 on (2.22).
            q0, q1, q2, q3, wx, wy, wz, vx, vy, vz, _, px, py, pz = x
            k1 = deriv(q0, q1, q2, q3, wx, wy, wz, vx, vy, vz, t0, a0, b0, c0, fx, fy, fz,
                       g2, g3, g4, g1)
            k2 = deriv(q0 + hh * k1[0], q1 + hh * k1[1], q2 + hh * k1[2], q3 + hh * k1[3],
                       wx + hh * k1[4], wy + hh * k1[5], wz + hh * k1[6],
                       vx + hh * k1[7], vy + hh * k1[8], vz + hh * k1[9],
                       t1, a1, b1, c1, fx, fy, fz, g2, g3, g4, g1)
            k3 = deriv(q0 + hh * k2[0], q1 + hh * k2[1], q2 + hh * k2[2], q3 + hh * k2[3],
                       wx + hh * k2[4], wy + hh * k2[5], wz + hh * k2[6],
                       vx + hh * k2[7], vy + hh * k2[8], vz + hh * k2[9],
                       t1, a1, b1, c1, fx, fy, fz, g2, g3, g4, g1)
            k4 = deriv(q0 + h * k3[0], q1 + h * k3[1], q2 + h * k3[2], q3 + h * k3[3],
                       wx + h * k3[4], wy + h * k3[5], wz + h * k3[6],
                       vx + h * k3[7], vy + h * k3[8], vz + h * k3[9],
                       t2, a2, b2, c2, fx, fy, fz, g2, g3, g4, g1)
            n0 = q0 + h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
            n1 = q1 + h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
            n2 = q2 + h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2])
            n3 = q3 + h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3])
            inv = 1.0 / sqrt(n0 * n0 + n1 * n1 + n2 * n2 + n3 * n3)
            xn = [
                n0 * inv, n1 * inv, n2 * inv, n3 * inv,
                wx + h6 * (k1[4] + 2.0 * (k2[4] + k3[4]) + k4[4]),
                wy + h6 * (k1[5] + 2.0 * (k2[5] + k3[5]) + k4[5]),
                wz + h6 * (k1[6] + 2.0 * (k2[6] + k3[6]) + k4[6]),
                vx + h6 * (k1[7] + 2.0 * (k2[7] + k3[7]) + k4[7]),
                vy + h6 * (k1[8] + 2.0 * (k2[8] + k3[8]) + k4[8]),
                vz + h6 * (k1[9] + 2.0 * (k2[9] + k3[9]) + k4[9]),
                1.0,
                px + h6 * (k1[10] + 2.0 * (k2[10] + k3[10]) + k4[10]),
                py + h6 * (k1[11] + 2.0 * (k2[11] + k3[11]) + k4[11]),
                pz + h6 * (k1[12] + 2.0 * (k2[12] + k3[12]) + k4[12]),
            ]
            return xn, new_om, new_ia

        return stepper

    def _step_scalar(self, steppers: list) -> None:
        on_ground = self._on_ground
        for i, stepper in enumerate(steppers):
            volts, ext = self._s_inputs[i]
            xn, om, ia = stepper(self._s_x[i], self._s_om[i], self._s_ia[i], volts, ext)
            if xn[13] < 0.0:
                self._touch_floor(i, xn[9])
                xn = rest_on_floor(xn)
                on_ground[i] = True
                self._any_on_ground = True
            elif self._any_on_ground and on_ground[i]:
                on_ground[i] = False
            self._s_x[i] = xn
            self._s_om[i] = om
            self._s_ia[i] = ia
        self._scalar_dirty = True
