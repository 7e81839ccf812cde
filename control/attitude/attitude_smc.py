"""Attitude sliding-mode controller of the thesis, (3.25)-(3.47) (SPEC §2.3, §2.4, §2.6).

Pure: no I/O and no wall clock. Time is passed in, and the only state is the finite-difference
history used to estimate the desired body rate ω_Bd and its derivative ω̇_Bd [A-18].

Per call of :meth:`AttitudeSmc.update`:

1. error quaternion (3.12) ``q_e = q_GBd* ⊗ q_GB`` (scalar first, Hamilton, SPEC §0.2); no sign
   switching on ``q_e0`` (no anti-unwinding, SPEC §2.4: the target is ``q_e = +1``);
2. rate error, faithful form [A-12]: ``ω_Be = ω_B − ω_Bd``;
3. sliding variable (3.25) ``s_q = ω_Be + Λ_q q_ev``;
4. the EXACT error kinematics of SPEC §2.3 (components of (3.16)):
   ``q̇_ev = ½ (q_e0 I + [q_ev]×) ω_Be + [q_ev]× ω_Bd``;
5. boundary-layer switching input (3.37)-(3.38) ``u_q = −β sat(s_q / ε)``, with
   ``β = ρ/(1 − a_max) + β0`` (3.43), [A-5]; with the default bounds ``a_max = r_max = 0`` this is
   the β0-only fallback ``β = β0``;
6. control law (3.31) ``τ_Bm = ᾱ⁻¹ [−γ̄ g(ω_B) + ω̇_Bd − Λ_q q̇_ev + u_q]`` with
   ``g(ω) = (ω_y ω_z, ω_x ω_z, ω_x ω_y)`` (2.31) and ᾱ, γ̄ of (2.27) [A-7], [A-9]; the sign of
   ω̇_Bd is that of (3.31) [A-13]; then ``ṡ_q = u_q`` (3.32) holds exactly on the nominal model;
7. physical torque (2.19) ``τ_B = B τ_Bm``, ``B = diag(k_l l, k_l l, b)``;
8. allocation (2.8)/(2.9b): ``Ω² = M⁻¹ [T; τ_B]``, negative Ω² clipped to 0 and Ω clipped at
   Ω_max (SPEC §1.2 [D]);
9. drive ratio: steady-state inverse of (2.35) at the battery voltage [A-8]; PWM duty through the
   Hammerstein input map of :class:`groundstation.control.vehicle.motor_model.MotorInputMap`.

Bad input (non-finite or zero quaternions or rates, non-finite time, negative or non-finite
thrust) gives a safe fallback: zero torque and equal rotor speeds carrying ``min(thrust, weight)``
(zero if the thrust itself is invalid). Bad gains or constructor arguments raise ``ValueError``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from groundstation.control.vehicle.mixer import mixer_inverse
from groundstation.control.vehicle.motor_model import MotorInputMap, drive_ratio_for_speed
from groundstation.control.vehicle.params import SIMULATED_ROTOR_TIME_CONSTANT_S, CrazyflieParams

FloatArray = NDArray[np.float64]

Vec3 = tuple[float, float, float]

_FEEDFORWARD_MODES = ("filtered", "zero")


def _positive_triple(name: str, value: Sequence[float], *, allow_zero: bool = False,
                     below_one: bool = False) -> Vec3:
    try:
        items = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"AttitudeSmcGains.{name} must be 3 numbers, got {value!r}") from None
    if len(items) != 3:
        raise ValueError(f"AttitudeSmcGains.{name} must have 3 entries, got {value!r}")
    for v in items:
        if not math.isfinite(v):
            raise ValueError(f"AttitudeSmcGains.{name} must be finite, got {value!r}")
        if allow_zero and v < 0.0:
            raise ValueError(f"AttitudeSmcGains.{name} must be >= 0, got {value!r}")
        if not allow_zero and v <= 0.0:
            raise ValueError(f"AttitudeSmcGains.{name} must be > 0, got {value!r}")
        if below_one and v >= 1.0:
            raise ValueError(f"AttitudeSmcGains.{name} must be < 1 (design condition of (3.43)), "
                             f"got {value!r}")
    return items  # type: ignore[return-value]


@dataclass(frozen=True)
class AttitudeSmcGains:
    """Gains of the attitude SMC: Λ_q (3.25), β_0q (3.43), ε_q (3.37), all diagonal.

    Defaults are Table 3.1 (cascade). ``a_max`` and ``r_max`` are the uncertainty bounds of
    (3.40)-(3.41), ``a_i,max = max|α_i/ᾱ_i − 1|`` and ``r_i,max = max|γ_i − α_i γ̄_i/ᾱ_i|`` over the
    parameter box (2.23); the thesis gives no box [A-5], so they default to 0 and the switching gain
    is then ``β = β0``. ``beta_max`` optionally caps the computed gain (None: no cap).

    Presets: the thesis's own gains, :meth:`cascade` (Table 3.1, the default) and
    :meth:`attitude_only` ((3.47)), designed on the ideal-torque model of §2.4; and
    :meth:`for_rotor_lag` / :meth:`simulated_rotors`, which respect the rotors' bandwidth. Inside the
    boundary layer (3.37) the law is linear: ``u_q = −(β/ε) s_q``, a pole at β/ε [1/s], and the
    sliding surface (3.25) adds one at Λ/2 (``q̇_ev ≈ ½ ω_Be``). The thesis's β/ε = 3500-4000 1/s
    and Λ/2 = 25-50 1/s are far beyond a real rotor's 1/τ ≈ 14 1/s (τ ≈ 70 ms,
    docs/MODEL_NOTES.md N-9): on such rotors they do not hold attitude at all.
    """

    lambda_q: Vec3 = (50.0, 50.0, 10.0)
    beta0: Vec3 = (350.0, 350.0, 400.0)
    epsilon: Vec3 = (0.1, 0.1, 0.1)
    a_max: Vec3 = (0.0, 0.0, 0.0)
    r_max: Vec3 = (0.0, 0.0, 0.0)
    beta_max: Vec3 | None = field(default=None)

    def __post_init__(self) -> None:
        object.__setattr__(self, "lambda_q", _positive_triple("lambda_q", self.lambda_q))
        object.__setattr__(self, "beta0", _positive_triple("beta0", self.beta0))
        object.__setattr__(self, "epsilon", _positive_triple("epsilon", self.epsilon))
        object.__setattr__(self, "a_max", _positive_triple("a_max", self.a_max, allow_zero=True,
                                                           below_one=True))
        object.__setattr__(self, "r_max", _positive_triple("r_max", self.r_max, allow_zero=True))
        if self.beta_max is not None:
            cap = _positive_triple("beta_max", self.beta_max)
            if any(c < b for c, b in zip(cap, self.beta0, strict=True)):
                raise ValueError(f"AttitudeSmcGains.beta_max {cap} must be >= beta0 {self.beta0}")
            object.__setattr__(self, "beta_max", cap)

    @staticmethod
    def attitude_only() -> AttitudeSmcGains:
        """The thesis's (3.47), the attitude loop alone: Λ_q = diag(100, 100, 80), β_0q = 350,
        ε_q = 0.1 (β/ε = 3500 1/s: needs rotors far faster than a real Crazyflie's, see the class)."""
        return AttitudeSmcGains(lambda_q=(100.0, 100.0, 80.0), beta0=(350.0, 350.0, 350.0),
                                epsilon=(0.1, 0.1, 0.1))

    @staticmethod
    def cascade() -> AttitudeSmcGains:
        """The thesis's Table 3.1 (cascade): Λ_q = diag(50, 50, 10), β_0q = diag(350, 350, 400),
        ε_q = 0.1 (β/ε = 3500-4000 1/s: needs rotors far faster than a real Crazyflie's)."""
        return AttitudeSmcGains()

    @staticmethod
    def for_rotor_lag(rotor_time_constant_s: float, beta0: Sequence[float] = (350.0, 350.0, 400.0),
                      fraction: float = 0.5) -> AttitudeSmcGains:
        """Gains whose boundary layer respects rotors of time constant τ = ``rotor_time_constant_s``
        [s]: both design poles at ``fraction``/τ [1/s] (default half the rotor bandwidth 1/τ).

        Inside the boundary layer, on the nominal model and with ideal torque, (3.31) with (3.37)
        gives ``(s + Λ/2)(s + β/ε)`` per axis (small angles, ``q_ev ≈ θ/2``), an angle PD with
        ``K_d = Λ/2 + β/ε`` and ``K_p = Λ β/(2ε)``. A first-order rotor lag 1/(τs + 1) then costs
        ``atan(ω_c τ)`` of phase at the crossover ω_c ≈ K_d, so both poles must stay below 1/τ;
        for a given K_d, K_p is largest with the two equal, hence ``Λ = 2 fraction/τ`` and
        ``ε = β0 τ/fraction`` (β0 keeps the thesis's reaching rate outside the layer).

        With τ = 70 ms and ``fraction`` 0.5 (Λ = 14.3, β/ε = 7.1 1/s, ε = 49-56 rad/s): linearised
        on the (2.35) rotor response with a 1.5-3 ms delay and the plant's inertia 1.0-1.35 times the
        nominal model's (Förster's is 1.19, 1.15, 1.35 times it), crossover 9.5-11.6 rad/s, phase
        margin 31-34°, gain margin 22-29 dB on every axis (the stock firmware's roll rate loop on
        the same rotors: 34°). ``fraction`` 0.7 gives 22-26°, 0.35 gives 40-43° but about 1.4 times
        the tracking error (tests/control/attitude/test_attitude_smc.py). The thesis's gains are unstable on
        these
        rotors (closed-loop poles in the right half-plane). The price of a boundary
        layer this wide: the law is linear for |s_q| < ε, so it no longer rejects model error the
        way the thesis's switching does (its β only acts outside the layer)."""
        tau = rotor_time_constant_s
        if isinstance(tau, bool) or not isinstance(tau, int | float) or not math.isfinite(tau) or tau <= 0:
            raise ValueError(f"rotor_time_constant_s must be a finite time > 0 s, got {tau!r}")
        if (isinstance(fraction, bool) or not isinstance(fraction, int | float)
                or not math.isfinite(fraction) or not 0.0 < fraction <= 1.0):
            raise ValueError(f"fraction must be in (0, 1] (of the rotor bandwidth 1/τ), got {fraction!r}")
        b = _positive_triple("beta0", beta0)
        pole = float(fraction) / float(tau)
        return AttitudeSmcGains(lambda_q=(2.0 * pole,) * 3, beta0=b,
                                epsilon=tuple(v / pole for v in b))  # type: ignore[arg-type]

    @staticmethod
    def simulated_rotors() -> AttitudeSmcGains:
        """:meth:`for_rotor_lag` for the simulated vehicle's rotors
        (:data:`groundstation.control.vehicle.params.SIMULATED_ROTOR_TIME_CONSTANT_S`, 70 ms), Table 3.1's β0:
        Λ_q = 14.3, β_0q = diag(350, 350, 400), ε_q = diag(49, 49, 56) rad/s."""
        return AttitudeSmcGains.for_rotor_lag(SIMULATED_ROTOR_TIME_CONSTANT_S)


@dataclass(frozen=True)
class AttitudeSmcOutput:
    """One control step. Arrays are fresh copies.

    * ``torque_scaled``: τ_Bm of (3.31) [(rad/s)²] (unconstrained);
    * ``torque_nm``: τ_B = B τ_Bm (2.19) [N·m] (unconstrained demand);
    * ``rotor_speed``: Ω [rad/s] after M⁻¹ (2.8)/(2.9b) with clipping at 0 and Ω_max;
    * ``drive_ratio``: U_m ∈ [0, 1], steady-state inverse of (2.35) [A-8];
    * ``duty``: PWM duty ∈ [0, 1] through the Hammerstein map h⁻¹;
    * ``sliding``: s_q (3.25) [rad/s]; ``q_error``: q_e (3.12);
    * ``safe_fallback``/``reason``: True and why, when the input was rejected.
    """

    torque_scaled: FloatArray
    torque_nm: FloatArray
    rotor_speed: FloatArray
    drive_ratio: FloatArray
    duty: FloatArray
    sliding: FloatArray
    q_error: FloatArray
    safe_fallback: bool = False
    reason: str = ""


def _quat_mul(q: FloatArray, p: FloatArray) -> FloatArray:
    """Hamilton product (SPEC §0.2), scalar first, for single quaternions."""
    q0, qv = q[0], q[1:]
    p0, pv = p[0], p[1:]
    return np.concatenate(([q0 * p0 - qv @ pv], q0 * pv + p0 * qv + np.cross(qv, pv)))


def _conj(q: FloatArray) -> FloatArray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def _unit_quat(value: ArrayLike) -> FloatArray | None:
    try:
        q = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        return None
    n = float(np.linalg.norm(q))
    if not n > 1e-9:
        return None
    return q / n


def _vec3(value: ArrayLike) -> FloatArray | None:
    try:
        v = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        return None
    return v


def g_of(omega: FloatArray) -> FloatArray:
    """``g(ω) = [ω_y ω_z, ω_x ω_z, ω_x ω_y]`` of (2.31)."""
    return np.array([omega[1] * omega[2], omega[0] * omega[2], omega[0] * omega[1]])


class AttitudeSmc:
    """Attitude SMC (3.31) with boundary layer (3.37), allocation (2.8) and motor input [A-8].

    Args:
        nominal: the controller's model ᾱ, γ̄, M, motor (the thesis keeps the nominal vehicle).
        gains: :class:`AttitudeSmcGains` (default Table 3.1; (3.47) via ``attitude_only()``; on
            rotors with a realistic lag ``AttitudeSmcGains.for_rotor_lag(τ)``).
        rate_filter_tau_s: time constant [s] of the first-order low-pass on the finite-difference
            estimates of ω_Bd and ω̇_Bd [A-18]; 0 disables the filter.
        feedforward: ``"filtered"`` (default [A-18]) estimates the ω_Bd, ω̇_Bd not passed to
            :meth:`update` from filtered finite differences of q_d (and of ω_Bd); ``"zero"`` uses 0.
        battery_voltage: B_e [V] for the drive ratio; default ``nominal.battery_voltage``.
    """

    def __init__(self, nominal: CrazyflieParams, gains: AttitudeSmcGains | None = None,
                 rate_filter_tau_s: float = 0.01, feedforward: str = "filtered",
                 battery_voltage: float | None = None) -> None:
        if not isinstance(nominal, CrazyflieParams):
            raise ValueError(f"nominal must be CrazyflieParams, got {type(nominal).__name__}")
        gains = AttitudeSmcGains() if gains is None else gains
        if not isinstance(gains, AttitudeSmcGains):
            raise ValueError(f"gains must be AttitudeSmcGains, got {type(gains).__name__}")
        if (not isinstance(rate_filter_tau_s, int | float) or isinstance(rate_filter_tau_s, bool)
                or not math.isfinite(rate_filter_tau_s) or rate_filter_tau_s < 0.0):
            raise ValueError(f"rate_filter_tau_s must be finite and >= 0, got {rate_filter_tau_s!r}")
        if feedforward not in _FEEDFORWARD_MODES:
            raise ValueError(f"feedforward must be one of {_FEEDFORWARD_MODES}, got {feedforward!r}")
        if battery_voltage is not None and not self._valid_voltage(battery_voltage):
            raise ValueError(f"battery_voltage must be in (0, 5] V, got {battery_voltage!r}")
        self.nominal = nominal
        self.gains = gains
        self.rate_filter_tau_s = float(rate_filter_tau_s)
        self.feedforward = feedforward
        self.battery_voltage = nominal.battery_voltage if battery_voltage is None else float(
            battery_voltage)
        self._lambda = np.array(gains.lambda_q)
        self._beta0 = np.array(gains.beta0)
        self._eps = np.array(gains.epsilon)
        self._a_max = np.array(gains.a_max)
        self._r_max = np.array(gains.r_max)
        self._beta_cap = None if gains.beta_max is None else np.array(gains.beta_max)
        self._alpha = np.array(nominal.alpha_rot)
        self._gamma = np.array(nominal.gamma_rot)
        self._b_diag = np.array([nominal.k_l * nominal.arm_length, nominal.k_l * nominal.arm_length,
                                 nominal.b])
        self._m_inv = mixer_inverse(nominal)
        self._input_map = MotorInputMap(nominal)
        self.reset()

    @staticmethod
    def _valid_voltage(v: object) -> bool:
        return (isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                and 0.0 < v <= 5.0)

    def reset(self) -> None:
        """Forget the finite-difference history (ω_Bd, ω̇_Bd estimates restart at 0)."""
        self._t_prev: float | None = None
        self._qd_prev: FloatArray | None = None
        self._have_wd = False
        self._wd_filt = np.zeros(3)
        self._wd_dot_filt = np.zeros(3)

    # ------------------------------------------------------------------ reference rates

    def _lowpass(self, state: FloatArray, sample: FloatArray, dt: float) -> FloatArray:
        if self.rate_filter_tau_s <= 0.0:
            return sample.copy()
        k = dt / (self.rate_filter_tau_s + dt)
        return state + k * (sample - state)

    def _reference_rates(self, t: float, q_d: FloatArray, omega_d: FloatArray | None,
                         omega_dot_d: FloatArray | None) -> tuple[FloatArray, FloatArray]:
        """ω_Bd and ω̇_Bd: given values where passed, else estimates (or 0 in ``"zero"`` mode)."""
        dt = None if self._t_prev is None else t - self._t_prev
        if dt is not None and dt < 0.0:  # time went backwards: restart the history
            self.reset()
            dt = None
        if dt is not None and dt > 0.0:
            assert self._qd_prev is not None
            if omega_d is None:
                # ω_Bd ≈ (2/T_s) Im(q_d*(k−1) ⊗ q_d(k)), on the shorter arc (q ≡ −q).
                dq = _quat_mul(_conj(self._qd_prev), q_d)
                wd_raw = (2.0 / dt) * (dq[1:] if dq[0] >= 0.0 else -dq[1:])
            else:
                wd_raw = omega_d
            if self._have_wd:
                new = self._lowpass(self._wd_filt, wd_raw, dt)
                self._wd_dot_filt = self._lowpass(self._wd_dot_filt, (new - self._wd_filt) / dt, dt)
                self._wd_filt = new
            else:  # first estimate: start the filter on it, ω̇_Bd stays 0 for this step
                self._wd_filt = np.array(wd_raw, dtype=np.float64)
                self._have_wd = True
        if dt is None or dt > 0.0:
            self._t_prev = t
            self._qd_prev = q_d
        if self.feedforward == "zero":
            est_w, est_wd = np.zeros(3), np.zeros(3)
        else:
            est_w, est_wd = self._wd_filt.copy(), self._wd_dot_filt.copy()
        return (est_w if omega_d is None else omega_d,
                est_wd if omega_dot_d is None else omega_dot_d)

    # ------------------------------------------------------------------ allocation

    def _allocate(self, thrust: float, torque_nm: FloatArray,
                  voltage: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Ω (2.8)/(2.9b) clipped at 0 and Ω_max, U_m [A-8] and PWM duty."""
        omega_max = self.nominal.motor.steady_state_speed(voltage)
        omega_sq = self._m_inv @ np.concatenate(([thrust], torque_nm))
        omega = np.sqrt(np.clip(omega_sq, 0.0, omega_max * omega_max))
        drive = np.array([drive_ratio_for_speed(self.nominal.motor, float(w), voltage) for w in omega])
        # U_m = 0 means the motor off: duty 0 (h⁻¹(0) would give the tiny PWM of (5.1)'s offset).
        duty = np.array([self._input_map.duty_for_drive_ratio(float(u)) if u > 0.0 else 0.0
                         for u in drive])
        return omega, drive, duty

    def _fallback(self, thrust: float, voltage: float, reason: str) -> AttitudeSmcOutput:
        valid = isinstance(thrust, int | float) and math.isfinite(thrust) and thrust >= 0.0
        t_safe = min(float(thrust), self.nominal.weight) if valid else 0.0
        omega, drive, duty = self._allocate(t_safe, np.zeros(3), voltage)
        return AttitudeSmcOutput(
            torque_scaled=np.zeros(3), torque_nm=np.zeros(3), rotor_speed=omega, drive_ratio=drive,
            duty=duty, sliding=np.zeros(3), q_error=np.array([1.0, 0.0, 0.0, 0.0]),
            safe_fallback=True, reason=reason)

    # ------------------------------------------------------------------ control law

    def switching_gain(self, e: FloatArray, g: FloatArray) -> FloatArray:
        """β_q = ρ_q/(1 − a_max) + β_0q with ρ_q = a_max|e| + r_max|g| (3.41), (3.43) [A-5]."""
        rho = self._a_max * np.abs(e) + self._r_max * np.abs(g)
        beta = rho / (1.0 - self._a_max) + self._beta0
        return beta if self._beta_cap is None else np.minimum(beta, self._beta_cap)

    def update(self, t: float, q: ArrayLike, omega_body: ArrayLike, q_desired: ArrayLike,
               thrust_n: float, omega_desired: ArrayLike | None = None,
               omega_dot_desired: ArrayLike | None = None,
               battery_voltage: float | None = None) -> AttitudeSmcOutput:
        """One control step at time ``t`` [s].

        Args:
            q: current attitude q_GB (body → world), scalar first; normalised here.
            omega_body: ω_B [rad/s] in the body frame.
            q_desired: q_GBd, scalar first; normalised here.
            thrust_n: total thrust T [N] to allocate with the torque.
            omega_desired, omega_dot_desired: ω_Bd [rad/s], ω̇_Bd [rad/s²] in the desired body
                frame (3.11); estimated from q_d when None (see ``feedforward``).
            battery_voltage: B_e [V] for this step; default the constructor's. An invalid value
                falls back to the constructor's voltage (noted in ``reason``).
        """
        voltage = self.battery_voltage
        note = ""
        if battery_voltage is not None:
            if self._valid_voltage(battery_voltage):
                voltage = float(battery_voltage)
            else:
                note = f"invalid battery_voltage {battery_voltage!r}; used {voltage} V"
        if not (isinstance(t, int | float) and math.isfinite(t)):
            return self._fallback(thrust_n, voltage, f"non-finite time {t!r}")
        if not (isinstance(thrust_n, int | float) and not isinstance(thrust_n, bool)
                and math.isfinite(thrust_n) and thrust_n >= 0.0):
            return self._fallback(float("nan"), voltage, f"invalid thrust {thrust_n!r}")
        q_u = _unit_quat(q)
        if q_u is None:
            return self._fallback(thrust_n, voltage, "invalid attitude quaternion q")
        qd_u = _unit_quat(q_desired)
        if qd_u is None:
            return self._fallback(thrust_n, voltage, "invalid desired quaternion q_desired")
        w = _vec3(omega_body)
        if w is None:
            return self._fallback(thrust_n, voltage, "invalid body rate omega_body")
        wd_in = None if omega_desired is None else _vec3(omega_desired)
        if omega_desired is not None and wd_in is None:
            return self._fallback(thrust_n, voltage, "invalid omega_desired")
        wdd_in = None if omega_dot_desired is None else _vec3(omega_dot_desired)
        if omega_dot_desired is not None and wdd_in is None:
            return self._fallback(thrust_n, voltage, "invalid omega_dot_desired")

        wd, wdd = self._reference_rates(float(t), qd_u, wd_in, wdd_in)

        q_e = _quat_mul(_conj(qd_u), q_u)  # (3.12)
        qe0, qev = q_e[0], q_e[1:]
        w_e = w - wd  # faithful form
        s = w_e + self._lambda * qev  # (3.25)
        # Exact components of (3.16), SPEC §2.3 [D]: q̇_ev = ½(q_e0 I + [q_ev]×) ω_Be + [q_ev]× ω_Bd.
        qev_dot = 0.5 * (qe0 * w_e + np.cross(qev, w_e)) + np.cross(qev, wd)
        gw = g_of(w)
        e = wdd - self._lambda * qev_dot
        beta = self.switching_gain(e, gw)
        u = -beta * np.clip(s / self._eps, -1.0, 1.0)  # (3.37)-(3.38)
        tau_m = (-self._gamma * gw + e + u) / self._alpha  # (3.31)
        tau = self._b_diag * tau_m  # (2.19)
        if not np.all(np.isfinite(tau)):
            return self._fallback(thrust_n, voltage, "non-finite torque (overflow)")
        omega, drive, duty = self._allocate(float(thrust_n), tau, voltage)
        return AttitudeSmcOutput(torque_scaled=tau_m, torque_nm=tau, rotor_speed=omega,
                                 drive_ratio=drive, duty=duty, sliding=s, q_error=q_e,
                                 safe_fallback=False, reason=note)
