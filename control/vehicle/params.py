"""Every physical constant of the Crazyflie 2.0 model, in one place (SPEC chapter 1).

Frozen dataclasses with SI units in each field's doc. Other modules take a
:class:`CrazyflieParams` and never hard-code a number of the vehicle. The robustness scenarios of
the thesis (mass x1.8, inertia x1.05, battery 2.5 V, added payload) are made with
:meth:`CrazyflieParams.perturbed`.

Decisions recorded here (see also docs/MODEL_NOTES.md):

* [A-1] ``k_l`` and ``b`` are per (rad/s)², and rotor speeds are in rad/s throughout.
* [A-4] mass 27 g (Bitcraze's Crazyflie 2.0 specification); the thesis gives no value.
* g = 9.81 m/s² (the thesis gives none).
* Table 2.1's DC-motor constants are used as printed; they are not credible SI values for a 7 mm
  motor, but the mechanical equation is invariant under a common scaling of (K_I, b_m, I_r) and
  the resulting speeds and time constants are realistic (SPEC §1.6).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

from groundstation.control.parameter_error import ParameterError

GRAVITY = 9.81
"""Standard gravity g [m/s²] (SPEC §1.3: the thesis gives no value)."""


def _check(owner: str, name: str, value: float, *, positive: bool = True,
           non_negative: bool = False, upper: float | None = None) -> None:
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise ParameterError(f"{owner}.{name} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ParameterError(f"{owner}.{name} must be finite, got {value!r}")
    if positive and not non_negative and value <= 0.0:
        raise ParameterError(f"{owner}.{name} must be > 0, got {value!r}")
    if non_negative and value < 0.0:
        raise ParameterError(f"{owner}.{name} must be >= 0, got {value!r}")
    if upper is not None and value > upper:
        raise ParameterError(f"{owner}.{name} must be <= {upper}, got {value!r}")


@dataclass(frozen=True)
class DCMotorParams:
    """Brushed DC motor and propeller, LPV model (2.32)-(2.35), Table 2.1 (thesis ref. [14])."""

    R_m: float = 2.3
    """Armature resistance R_m [Ω]."""
    L_m: float = 0.12
    """Armature inductance L_m [H]."""
    K_E: float = 0.0011
    """Back-EMF constant K_E [V·s/rad]."""
    K_I: float = 580.0
    """Torque constant K_I [N·m/A] (as printed; see the module note)."""
    I_r_plus: float = 0.031
    """Rotor inertia I_r⁺ [kg·m²] used while accelerating, Ω·Ω̇ >= 0 (2.34)."""
    I_r_minus: float = 0.13
    """Rotor inertia I_r⁻ [kg·m²] used while decelerating, Ω·Ω̇ < 0 (2.34)."""
    b_m: float = 0.1
    """Viscous friction b_m [N·m·s/rad]."""

    def __post_init__(self) -> None:
        for f in fields(self):
            _check("DCMotorParams", f.name, getattr(self, f.name))

    def steady_state_speed(self, voltage: float) -> float:
        """Rotor speed Ω [rad/s] at rest of (2.35) for an applied mean voltage B_e·U_m [V]."""
        return self.K_I * voltage / (self.R_m * self.b_m + self.K_I * self.K_E)

    def steady_state_current(self, voltage: float) -> float:
        """Armature current i_a [A] at rest of (2.35) for an applied mean voltage [V]."""
        return self.b_m * self.steady_state_speed(voltage) / self.K_I


@dataclass(frozen=True)
class ThrustMapParams:
    """Static thrust versus PWM of the whole vehicle, the thesis's fit (5.1) as corrected in SPEC §4.2.

    ``T[g] = a·PWM² + b·PWM + c`` for ``PWM`` in ``[0, pwm_max]``, total thrust of all four motors
    in grams-force, fitted to Bitcraze's measurement (:data:`BITCRAZE_THRUST_TABLE`).
    """

    a: float = 4.09e-4
    """Quadratic coefficient [g/PWM²]."""
    b: float = 0.1405
    """Linear coefficient [g/PWM]."""
    c: float = -0.099
    """Offset [g]."""
    pwm_max: float = 255.0
    """PWM full scale of the fit (8-bit duty)."""
    command_max: int = 60000
    """Largest legacy thrust command (uint16) the thesis sends; PWM·60000/255 (SPEC §4.2)."""
    calibration_voltage: float = 3.7
    """Battery voltage [V] at which the fit is taken to hold in the simulator."""

    def __post_init__(self) -> None:
        _check("ThrustMapParams", "a", self.a)
        _check("ThrustMapParams", "b", self.b, non_negative=True)
        _check("ThrustMapParams", "c", self.c, positive=False)
        _check("ThrustMapParams", "pwm_max", self.pwm_max)
        _check("ThrustMapParams", "command_max", float(self.command_max), upper=65535.0)
        _check("ThrustMapParams", "calibration_voltage", self.calibration_voltage)

    def thrust_grams(self, pwm: float) -> float:
        """Total static thrust [g] at a PWM value in [0, pwm_max] (5.1); never negative."""
        return max(0.0, (self.a * pwm + self.b) * pwm + self.c)

    def pwm_for_thrust_grams(self, grams: float) -> float:
        """Inverse of (5.1): the positive root, clipped to [0, pwm_max] (SPEC §4.2 steps 3)."""
        disc = self.b * self.b - 4.0 * self.a * (self.c - grams)
        if disc <= 0.0:
            return 0.0
        pwm = (-self.b + math.sqrt(disc)) / (2.0 * self.a)
        return min(max(pwm, 0.0), self.pwm_max)


#: Bitcraze's thrust stand measurement of a Crazyflie 2.0, 16 steps from 0 to 93.75 % PWM:
#: (PWM %, total thrust [g], battery voltage [V], average rotor speed [rpm], current [A]).
#: Source: Bitcraze, crazyflie-firmware docs "functional-areas/pwm-to-thrust" (formerly the wiki
#: page misc:investigations:thrust); the 43.25 % row is printed so in the source (SPEC §4.2).
BITCRAZE_THRUST_TABLE: tuple[tuple[float, float, float, float, float], ...] = (
    (0.0, 0.0, 4.01, 0.0, 0.24),
    (6.25, 1.6, 3.98, 4485.0, 0.37),
    (12.5, 4.8, 3.95, 7570.0, 0.56),
    (18.75, 7.9, 3.92, 9374.0, 0.75),
    (25.0, 10.9, 3.88, 10885.0, 0.94),
    (31.25, 13.9, 3.84, 12277.0, 1.15),
    (37.5, 17.3, 3.80, 13522.0, 1.37),
    (43.25, 21.0, 3.76, 14691.0, 1.59),
    (50.0, 24.4, 3.71, 15924.0, 1.83),
    (56.25, 28.6, 3.67, 17174.0, 2.11),
    (62.5, 32.8, 3.65, 18179.0, 2.39),
    (68.75, 37.3, 3.62, 19397.0, 2.71),
    (75.0, 41.7, 3.56, 20539.0, 3.06),
    (81.25, 46.0, 3.48, 21692.0, 3.46),
    (87.5, 51.9, 3.40, 22598.0, 3.88),
    (93.75, 57.9, 3.30, 23882.0, 4.44),
)


@dataclass(frozen=True)
class CrazyflieParams:
    """Crazyflie 2.0 rigid body, rotors, drag, battery (SPEC §1.2-§1.6).

    The nominal values are the thesis's; ``payload_kg`` is extra mass carried (e.g. the 3-4 g of
    the thesis's experiments) and is included in :attr:`total_mass`. Inertia is about the centre
    of mass in the body frame (x forward, y left, z up, (x)-configuration).
    """

    mass: float = 0.027
    """Vehicle mass m [kg] without payload (Bitcraze spec; [A-4])."""
    payload_kg: float = 0.0
    """Extra mass carried [kg], rigidly at the centre of mass."""
    k_l: float = 2.2e-8
    """Rotor thrust coefficient k_l [N/(rad/s)²], f_i = k_l Ω_i² (2.3) [A-1]."""
    b: float = 1e-9
    """Rotor drag-torque coefficient b [N·m/(rad/s)²], τ_ri = (-1)^i b Ω_i² (2.5) [A-1]."""
    arm_length: float = 0.046
    """Arm length l [m], centre to rotor axis (2.6)."""
    I_xx: float = 1.395e-5
    """Inertia I_xx [kg·m²] (2.11)."""
    I_yy: float = 1.436e-5
    """Inertia I_yy [kg·m²] (2.11)."""
    I_zz: float = 2.173e-5
    """Inertia I_zz [kg·m²] (2.11)."""
    d_air: float = 0.019
    """Translational air-drag coefficient d_air [N·s/m], F_d = d_air V_G (2.13)."""
    battery_voltage: float = 3.7
    """Battery voltage B_e [V] feeding the motors (2.33); the thesis holds it at 3.7 V."""
    gravity: float = GRAVITY
    """Gravitational acceleration g [m/s²]."""
    motor: DCMotorParams = field(default_factory=DCMotorParams)
    """DC motor model (Table 2.1)."""
    thrust_map: ThrustMapParams = field(default_factory=ThrustMapParams)
    """Static thrust-versus-PWM fit (5.1)."""

    def __post_init__(self) -> None:
        for name in ("mass", "k_l", "b", "arm_length", "I_xx", "I_yy", "I_zz", "gravity"):
            _check("CrazyflieParams", name, getattr(self, name))
        _check("CrazyflieParams", "payload_kg", self.payload_kg, non_negative=True)
        _check("CrazyflieParams", "d_air", self.d_air, non_negative=True)
        _check("CrazyflieParams", "battery_voltage", self.battery_voltage, upper=5.0)
        # The triangle inequality of a physical inertia tensor; catches swapped or mistyped axes.
        i = (self.I_xx, self.I_yy, self.I_zz)
        for k in range(3):
            if i[k] > i[(k + 1) % 3] + i[(k + 2) % 3]:
                raise ParameterError(
                    f"CrazyflieParams inertia ({self.I_xx}, {self.I_yy}, {self.I_zz}) kg·m² "
                    "violates the triangle inequality of a rigid body"
                )
        if not isinstance(self.motor, DCMotorParams):
            raise ParameterError(f"CrazyflieParams.motor must be DCMotorParams, got {self.motor!r}")
        if not isinstance(self.thrust_map, ThrustMapParams):
            raise ParameterError(
                f"CrazyflieParams.thrust_map must be ThrustMapParams, got {self.thrust_map!r}")

    # --- derived quantities -------------------------------------------------------------------

    @property
    def total_mass(self) -> float:
        """Mass including payload [kg]."""
        return self.mass + self.payload_kg

    @property
    def inertia(self) -> tuple[float, float, float]:
        """Diagonal of I_B [kg·m²] (2.10)."""
        return (self.I_xx, self.I_yy, self.I_zz)

    @property
    def weight(self) -> float:
        """Weight m·g [N] including payload."""
        return self.total_mass * self.gravity

    @property
    def alpha1(self) -> float:
        """α₁ = k_l/m [N/(kg·(rad/s)²)] (2.24)."""
        return self.k_l / self.total_mass

    @property
    def gamma1(self) -> float:
        """γ₁ = -d/m [1/s] (2.24)."""
        return -self.d_air / self.total_mass

    @property
    def alpha_rot(self) -> tuple[float, float, float]:
        """(α₂, α₃, α₄) = (k_l l/I_xx, k_l l/I_yy, b/I_zz) (2.27)."""
        return (self.k_l * self.arm_length / self.I_xx, self.k_l * self.arm_length / self.I_yy,
                self.b / self.I_zz)

    @property
    def gamma_rot(self) -> tuple[float, float, float]:
        """(γ₂, γ₃, γ₄) = ((I_yy-I_zz)/I_xx, (I_zz-I_xx)/I_yy, (I_xx-I_yy)/I_zz) (2.27) [A-7]."""
        ixx, iyy, izz = self.inertia
        return ((iyy - izz) / ixx, (izz - ixx) / iyy, (ixx - iyy) / izz)

    @property
    def max_rotor_speed(self) -> float:
        """Ω_max [rad/s]: steady state of (2.35) at full duty U_m = 1 and B_e = battery_voltage."""
        return self.motor.steady_state_speed(self.battery_voltage)

    @property
    def max_thrust(self) -> float:
        """Largest total thrust 4 k_l Ω_max² [N] (≈ 0.54 N at 3.7 V, [A-17])."""
        return 4.0 * self.k_l * self.max_rotor_speed ** 2

    @property
    def hover_rotor_speed(self) -> float:
        """Rotor speed [rad/s] at which four rotors carry the weight: sqrt(m g / (4 k_l))."""
        return math.sqrt(self.weight / (4.0 * self.k_l))

    # --- perturbed copies for the robustness scenarios ------------------------------------------

    def perturbed(self, *, mass_factor: float = 1.0, inertia_factor: float = 1.0,
                  battery_voltage: float | None = None, payload_grams: float = 0.0,
                  k_l_factor: float = 1.0, drag_factor: float = 1.0) -> CrazyflieParams:
        """A copy with the thesis's perturbations applied to the TRUE plant (controllers keep the
        nominal values): mass x``mass_factor`` (e.g. 1.8 for the cascade's +80 %), inertia
        diagonal x``inertia_factor`` (1.05), battery voltage [V] (2.5), payload [g] added to
        :attr:`payload_kg`, and optional thrust-coefficient and drag factors.
        """
        for name, value in (("mass_factor", mass_factor), ("inertia_factor", inertia_factor),
                            ("k_l_factor", k_l_factor)):
            _check("perturbed", name, value)
        _check("perturbed", "drag_factor", drag_factor, non_negative=True)
        _check("perturbed", "payload_grams", payload_grams, non_negative=True)
        changes: dict[str, float] = {
            "mass": self.mass * mass_factor,
            "I_xx": self.I_xx * inertia_factor,
            "I_yy": self.I_yy * inertia_factor,
            "I_zz": self.I_zz * inertia_factor,
            "payload_kg": self.payload_kg + payload_grams / 1000.0,
            "k_l": self.k_l * k_l_factor,
            "d_air": self.d_air * drag_factor,
        }
        if battery_voltage is not None:
            changes["battery_voltage"] = battery_voltage
        return replace(self, **changes)


CRAZYFLIE_2_0 = CrazyflieParams()
"""The nominal Crazyflie 2.0 of the thesis."""

#: Small-signal time constant [s] of the SIMULATED rotors, accelerating and decelerating alike
#: (docs/MODEL_NOTES.md N-9). Published figures for the Crazyflie 2.x brushed motor span about
#: 50-140 ms: Bitcraze, blog "Measuring propeller RPM part 3" (2015): 0 to 25k rpm in about 180 ms,
#: rising and falling slopes "quite similar"; rotorpy's Crazyflie ``tau_m`` = 0.072 s;
#: utiasDSL/drone-models ``first_principles`` ``rotor_dyn_coef``: about 136 ms accelerating and
#: 108 ms decelerating at hover. 70 ms is the middle of the small-signal figures.
SIMULATED_ROTOR_TIME_CONSTANT_S = 0.070

#: Armature time constant L_m/R_m [s] of the SIMULATED motor: far faster than the rotor, so that
#: it does not shape the loop (Table 2.1's 52 ms is what made the stock PID diverge, N-9).
SIMULATED_ELECTRICAL_TIME_CONSTANT_S = 0.001


def motor_with_time_constants(base: DCMotorParams, rotor_time_constant_s: float,
                              electrical_time_constant_s: float) -> DCMotorParams:
    """``base`` with I_r⁺ = I_r⁻ and L_m chosen so that (2.35) has its slow pole at exactly
    −1/``rotor_time_constant_s`` and L_m/R_m = ``electrical_time_constant_s`` [s].

    R_m, K_E, K_I and b_m are kept, so the static speed map Ω_ss(V) (and with it the thrust map)
    does not change. The characteristic polynomial of (2.35) is (I_r s + b_m)(L_m s + R_m) + K_I K_E;
    with s = −a, a = 1/τ_rotor, it vanishes for I_r = (b_m + K_I K_E / (R_m − L_m a)) / a, which
    needs the electrical time constant shorter than the rotor's.
    """
    _check("motor_with_time_constants", "rotor_time_constant_s", rotor_time_constant_s)
    _check("motor_with_time_constants", "electrical_time_constant_s", electrical_time_constant_s)
    if electrical_time_constant_s >= rotor_time_constant_s:
        raise ParameterError(
            f"motor_with_time_constants: the electrical time constant {electrical_time_constant_s} s "
            f"must be shorter than the rotor's {rotor_time_constant_s} s")
    a = 1.0 / rotor_time_constant_s
    inductance = electrical_time_constant_s * base.R_m
    inertia = (base.b_m + base.K_I * base.K_E / (base.R_m - inductance * a)) / a
    return replace(base, I_r_plus=inertia, I_r_minus=inertia, L_m=inductance)


SIMULATED_MOTOR = motor_with_time_constants(DCMotorParams(), SIMULATED_ROTOR_TIME_CONSTANT_S,
                                            SIMULATED_ELECTRICAL_TIME_CONSTANT_S)
"""Table 2.1's motor with symmetric rotor inertia I_r⁺ = I_r⁻ ≈ 0.0267 and L_m ≈ 2.3 mH: rotor
time constant 70 ms rising and falling, electrical pole at 1 ms (:func:`motor_with_time_constants`).

Same static speed and thrust map as Table 2.1 (neither depends on I_r or L_m). Why not Table 2.1
as printed: its electrical pole L_m/R_m = 52 ms sits next to the mechanical one and costs the stock
firmware rate loop about 65° of phase, so the PID tuned on the real vehicle diverges at about 4 Hz
(control/attitude/rate_loop_margins.py; tests/control/attitude/test_rate_loop_margins.py). Why not faster
(say 20 times, 4.5 ms / 15 ms): a real Crazyflie's rotors are 50-140 ms, and a plant that is 10-20 times
too fast makes every tracking figure optimistic. With these rotors the stock roll/pitch rate loop
crosses over at about 6.4 Hz with about 34° of phase margin, as a real one does (near 7 Hz).
"""

#: Inertia diagonal [kg·m²] of the Crazyflie 2.0 identified by J. Förster, "System identification
#: of the Crazyflie 2.0 nano quadrocopter", ETH Zürich, 2015 (I_xx = I_yy; the thesis's Table values
#: are about 16 % lower on x/y and 26 % lower on z).
FORSTER_INERTIA = (1.657e-5, 1.657e-5, 2.9262e-5)

CRAZYFLIE_2_0_SIMULATED = CrazyflieParams(motor=SIMULATED_MOTOR, I_xx=FORSTER_INERTIA[0],
                                          I_yy=FORSTER_INERTIA[1], I_zz=FORSTER_INERTIA[2])
"""The vehicle the simulated back end flies: the thesis's Crazyflie 2.0 with :data:`SIMULATED_MOTOR`
and Förster's identified inertia :data:`FORSTER_INERTIA`. Mass, arm, k_l, b, drag and the thrust
map are the thesis's. The thesis's controllers keep the nominal :data:`CRAZYFLIE_2_0` as their
model, so the simulated plant differs from the controller's model the way a real drone does."""
