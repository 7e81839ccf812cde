"""DC-motor model of one rotor, (2.32)-(2.35) and Table 2.1, and its PWM input map (SPEC §1.6).

State ``x = [Ω, i_a]`` (rotor speed [rad/s], armature current [A]); input the duty ratio
``U_m ∈ [0, 1]`` of the battery voltage ``B_e`` [V]:

    ẋ = A(I_r) x + B(B_e) U_m,  A = [[-b_m/I_r, K_I/I_r], [-K_E/L_m, -R_m/L_m]],  B = [0, B_e/L_m]

with ``I_r = I_r⁺`` while ``Ω·Ω̇ >= 0`` and ``I_r⁻`` otherwise (2.34). ``sign Ω̇ = sign(K_I i_a -
b_m Ω)`` does not depend on I_r, so the switch has no algebraic loop.

**Reconciling (2.35) with Bitcraze's thrust stand (see docs/MODEL_NOTES.md).** Fed the PWM duty
directly, (2.35) makes Ω proportional to the duty and the static thrust 4 k_l Ω² quadratic in it
with no linear term: 13.7 g at 50 % where Bitcraze measured 24.4 g. The vehicle's measured static
thrust is the thesis's fit (5.1). We therefore model the motor driver as a Hammerstein system: a
static map ``U_m = h(d)`` from the firmware's PWM duty ``d`` to the effective drive ratio, followed
by the linear dynamics (2.35) unchanged. ``h`` is chosen so that the steady state of (2.35) at the
calibration voltage (3.7 V) gives exactly the thrust of (5.1): ``h(d) = Ω*(d) / Ω_ss(U_m=1)`` with
``4 k_l Ω*(d)² = T_(5.1)(255 d)·g/1000``, clipped to [0, 1]. The transient from any U_m step is
therefore (2.35) exactly, and the static thrust agrees with the measured table where the motor can
reach it (up to ≈ 91.5 % duty; above, (2.35) saturates at ≈ 54.8 g where Bitcraze measured up to
57.9 g at 93.75 %). At other battery voltages Ω scales with B_e, as (2.33) says.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from groundstation.control.vehicle.params import CrazyflieParams, DCMotorParams


def system_matrices(motor: DCMotorParams, accelerating: bool) -> tuple[NDArray, NDArray]:
    """``A(I_r)`` and the per-volt input column ``B/B_e = [0, 1/L_m]`` of (2.35)."""
    inertia = motor.I_r_plus if accelerating else motor.I_r_minus
    a = np.array([
        [-motor.b_m / inertia, motor.K_I / inertia],
        [-motor.K_E / motor.L_m, -motor.R_m / motor.L_m],
    ])
    b = np.array([0.0, 1.0 / motor.L_m])
    return a, b


def zoh_discretization(motor: DCMotorParams, accelerating: bool,
                       duration: float) -> tuple[NDArray, NDArray]:
    """Exact solution of (2.35) over ``duration`` [s] with the input held: ``x(t+τ) = Φ x + Γ V``.

    ``V = B_e·U_m`` is the mean applied voltage [V]; Γ is per volt. Computed with the matrix
    exponential of the augmented system [[A, B], [0, 0]].
    """
    a, b = system_matrices(motor, accelerating)
    aug = np.zeros((3, 3))
    aug[:2, :2] = a
    aug[:2, 2] = b
    e = scipy.linalg.expm(aug * duration)
    return e[:2, :2], e[:2, 2]


@dataclass(frozen=True)
class MotorInputMap:
    """The static PWM-duty → drive-ratio map ``h`` of the Hammerstein motor model, and inverses."""

    params: CrazyflieParams

    @property
    def _full_speed_at_calibration(self) -> float:
        return self.params.motor.steady_state_speed(self.params.thrust_map.calibration_voltage)

    def target_speed(self, duty: float) -> float:
        """Ω*(d) [rad/s]: the per-rotor speed whose thrust, times four, is (5.1) at duty ``d``."""
        tm = self.params.thrust_map
        grams = tm.thrust_grams(min(max(duty, 0.0), 1.0) * tm.pwm_max)
        newtons = grams * self.params.gravity / 1000.0
        return math.sqrt(newtons / (4.0 * self.params.k_l))

    def drive_ratio(self, duty: float) -> float:
        """``U_m = h(d)`` ∈ [0, 1] for a PWM duty ``d`` ∈ [0, 1] (values outside are clipped)."""
        return min(1.0, self.target_speed(duty) / self._full_speed_at_calibration)

    def duty_for_drive_ratio(self, drive_ratio: float) -> float:
        """Inverse of :meth:`drive_ratio` on its increasing range; 1.0 where h saturates."""
        u = min(max(drive_ratio, 0.0), 1.0)
        tm = self.params.thrust_map
        omega = u * self._full_speed_at_calibration
        grams = 4.0 * self.params.k_l * omega * omega * 1000.0 / self.params.gravity
        return tm.pwm_for_thrust_grams(grams) / tm.pwm_max

    def drive_ratio_table(self, points: int = 1025) -> tuple[NDArray, NDArray]:
        """Sampled ``(duty, h(duty))`` for vectorised interpolation in the simulator."""
        duty = np.linspace(0.0, 1.0, points)
        return duty, np.array([self.drive_ratio(float(d)) for d in duty])


def drive_ratio_for_speed(motor: DCMotorParams, rotor_speed: float, battery_voltage: float) -> float:
    """Steady-state inverse of (2.35) [A-8]: ``U_m = Ω (R_m b_m + K_I K_E) / (K_I B_e)``, in [0, 1]."""
    u = rotor_speed * (motor.R_m * motor.b_m + motor.K_I * motor.K_E) / (motor.K_I * battery_voltage)
    return min(max(u, 0.0), 1.0)


def duty_for_rotor_speed(params: CrazyflieParams, rotor_speed: float,
                         battery_voltage: float | None = None) -> float:
    """PWM duty that holds ``rotor_speed`` [rad/s] at rest, through (2.35) and the map h."""
    voltage = params.battery_voltage if battery_voltage is None else battery_voltage
    u = drive_ratio_for_speed(params.motor, rotor_speed, voltage)
    return MotorInputMap(params).duty_for_drive_ratio(u)


def static_thrust_grams(params: CrazyflieParams, duty: float,
                        battery_voltage: float | None = None) -> float:
    """Total static thrust [g] of four rotors held at ``duty`` until (2.35) settles."""
    voltage = params.battery_voltage if battery_voltage is None else battery_voltage
    u = MotorInputMap(params).drive_ratio(duty)
    omega = params.motor.steady_state_speed(voltage * u)
    return 4.0 * params.k_l * omega * omega * 1000.0 / params.gravity


def motor_time_constants(motor: DCMotorParams, accelerating: bool) -> tuple[float, float]:
    """Time constants [s] of the two poles of (2.35) for I_r⁺ (``accelerating``) or I_r⁻, slowest
    first: ``−1/Re(λ)`` of the eigenvalues λ of ``A(I_r)``. Both poles are real for the simulated
    motor (rotor and armature well apart); Table 2.1's accelerating pair is complex (−11.2 ± 10.4j),
    in which case both entries are the same ``−1/Re(λ)``."""
    a, _ = system_matrices(motor, accelerating)
    real = sorted(float(np.real(lam)) for lam in np.linalg.eigvals(a))
    return (-1.0 / real[1], -1.0 / real[0])


def small_signal_speed_response(motor: DCMotorParams, accelerating: bool,
                                s: complex | NDArray[np.complex128]) -> complex | NDArray[np.complex128]:
    """Ω(s)/Ω_ss of (2.35) linearised around any speed (it is linear): the rotor-speed response to a
    drive-voltage change, normalised to a DC gain of 1,
    ``(b_m R_m + K_I K_E) / ((I_r s + b_m)(L_m s + R_m) + K_I K_E)``."""
    inertia = motor.I_r_plus if accelerating else motor.I_r_minus
    dc = motor.b_m * motor.R_m + motor.K_I * motor.K_E
    return dc / ((inertia * s + motor.b_m) * (motor.L_m * s + motor.R_m) + motor.K_I * motor.K_E)
