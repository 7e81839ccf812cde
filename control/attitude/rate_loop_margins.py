"""Linear stability margins of the stock firmware's body-rate loop on a vehicle model (MODEL_NOTES N-9).

One axis of the loop the simulated (and the real) firmware closes at 500 Hz, linearised at hover:

    gyro rate ω [deg/s] → rate PID (pid.c, derivative on the measurement) → int16 command, held
    for one controller period (ZOH) and delayed by ``delay_s`` → mixer (±½ command per motor on
    roll/pitch, ±1 on yaw) → duty → drive ratio h(d) → rotor speed through (2.35) → torque
    (k_l l/√2 · ΣΩ² on roll/pitch, b · ΣΩ² on yaw) → ω̇ = τ / I.

Open loop, with z = e^{sT} and T the controller period:

    L(s) = C(z) · (1 − e^{−sT})/(sT) · e^{−s·delay} · G_m(s) · K_τ · (180/π) / (I s)
    C(z) = kp + ki·T/(1 − z⁻¹) + kd·(1 − z⁻¹)/T          (pid.c: ∫ includes the current error)
    G_m(s) = Ω(s)/Ω_ss of (2.35), DC gain 1             (groundstation.control.vehicle.motor_model)

K_τ [N·m per command unit] is the slope of the static chain at hover; the duty per command slope
is passed in by the caller (it is the firmware's power distribution: raw PWM or battery-compensated),
so this module does not depend on the simulated firmware. The ZOH-times-continuous form is the usual
sampled-data approximation, exact below the Nyquist frequency up to aliasing.

Pure functions on frozen dataclasses; frequencies in Hz at the interface, rad/s inside.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from groundstation.control.parameter_error import ParameterError
from groundstation.control.vehicle.motor_model import (
    MotorInputMap,
    duty_for_rotor_speed,
    small_signal_speed_response,
)
from groundstation.control.vehicle.params import CrazyflieParams

#: The rate-PID gains of platform_defaults_cf2.h (firmware 2a18fc2), (kp, ki, kd) per axis.
FIRMWARE_RATE_GAINS = {"roll": (250.0, 500.0, 2.5), "pitch": (250.0, 500.0, 2.5), "yaw": (120.0, 16.7, 0.0)}
#: ``ATTITUDE_UPDATE_DT`` [s]: the rate PID runs at 500 Hz.
FIRMWARE_CONTROL_PERIOD_S = 0.002


@dataclass(frozen=True)
class RateLoop:
    """One linearised rate-loop axis; see the module docstring for the transfer function."""

    kp: float
    """Proportional gain [command per deg/s]."""
    ki: float
    """Integral gain [command per deg]."""
    kd: float
    """Derivative gain [command per deg/s²] (on the measurement)."""
    inertia: float
    """Vehicle inertia about the axis [kg·m²]."""
    torque_per_command: float
    """K_τ [N·m per command unit] at hover."""
    params: CrazyflieParams
    """The vehicle whose motor (2.35) gives G_m(s)."""
    accelerating: bool = True
    """Use I_r⁺ (True) or I_r⁻ for G_m (the same on the simulated vehicle)."""
    period_s: float = FIRMWARE_CONTROL_PERIOD_S
    """Controller period T [s] (sampling and hold)."""
    delay_s: float = 0.0
    """Pure delay [s] beyond the hold: gyro filtering, computation (0 in the simulated firmware,
    which reads the gyro and applies the output in the same millisecond)."""

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd", "delay_s"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0.0:
                raise ParameterError(f"RateLoop.{name} must be finite and >= 0, got {v!r}")
        for name in ("inertia", "torque_per_command", "period_s"):
            v = getattr(self, name)
            if not math.isfinite(v) or v <= 0.0:
                raise ParameterError(f"RateLoop.{name} must be finite and > 0, got {v!r}")

    def open_loop(self, frequency_hz: NDArray[np.float64]) -> NDArray[np.complex128]:
        """L(j2πf) at the given frequencies [Hz] (> 0)."""
        w = 2.0 * math.pi * np.asarray(frequency_hz, dtype=np.float64)
        s = 1j * w
        t = self.period_s
        z_inv = np.exp(-s * t)
        pid = self.kp + self.ki * t / (1.0 - z_inv) + self.kd * (1.0 - z_inv) / t
        hold = (1.0 - z_inv) / (s * t)
        motor = small_signal_speed_response(self.params.motor, self.accelerating, s)
        body = self.torque_per_command * (180.0 / math.pi) / (self.inertia * s)
        return pid * hold * np.exp(-s * self.delay_s) * motor * body


@dataclass(frozen=True)
class LoopMargins:
    """Classical margins of a :class:`RateLoop`."""

    crossover_hz: float
    """Gain crossover |L| = 1 [Hz] (the highest one)."""
    phase_margin_deg: float
    """180° + ∠L at the crossover; > 0 means a stable closed loop for this loop shape (the phase
    starts above −180° at low frequency and only crosses −180° once, above the crossover)."""
    gain_margin_db: float | None
    """−20 log10 |L| where the phase first falls through −180° above the crossover; None if it does
    not within the band."""
    phase_crossover_hz: float | None
    """Where that happens [Hz]."""

    @property
    def stable(self) -> bool:
        """Phase margin and gain margin both positive."""
        return self.phase_margin_deg > 0.0 and (self.gain_margin_db is None or self.gain_margin_db > 0.0)


def margins(loop: RateLoop, f_min_hz: float = 0.05, f_max_hz: float | None = None,
            points: int = 20000) -> LoopMargins:
    """Gain crossover, phase margin and gain margin of ``loop`` on a log grid from ``f_min_hz`` to
    ``f_max_hz`` (default: the Nyquist frequency 1/(2T)), refined by linear interpolation."""
    f_max = 0.5 / loop.period_s if f_max_hz is None else f_max_hz
    if not (0.0 < f_min_hz < f_max) or points < 100:
        raise ParameterError(f"frequency band must satisfy 0 < f_min < f_max with >= 100 points, got "
                             f"{f_min_hz}, {f_max}, {points}")
    f = np.logspace(math.log10(f_min_hz), math.log10(f_max), points)
    response = loop.open_loop(f)
    mag = np.abs(response)
    phase = np.degrees(np.unwrap(np.angle(response)))
    # Two integrators (PID and body): the phase starts near −180°; put the branch there.
    phase -= 360.0 * math.floor((phase[0] + 270.0) / 360.0)
    down = np.nonzero((mag[:-1] >= 1.0) & (mag[1:] < 1.0))[0]
    if down.size == 0:
        raise ParameterError("the loop gain never crosses 1 in the band; widen it")
    k = int(down[-1])
    x = (math.log(mag[k]) - 0.0) / (math.log(mag[k]) - math.log(mag[k + 1]))
    crossover = float(f[k] * (f[k + 1] / f[k]) ** x)
    pm = float(180.0 + phase[k] + x * (phase[k + 1] - phase[k]))
    below = np.nonzero((phase[:-1] > -180.0) & (phase[1:] <= -180.0) & (f[:-1] >= crossover))[0]
    if below.size == 0:
        return LoopMargins(crossover, pm, None, None)
    j = int(below[0])
    y = (phase[j] + 180.0) / (phase[j] - phase[j + 1])
    f180 = float(f[j] * (f[j + 1] / f[j]) ** y)
    mag180 = math.exp(math.log(mag[j]) + y * (math.log(mag[j + 1]) - math.log(mag[j])))
    return LoopMargins(crossover, pm, -20.0 * math.log10(mag180), f180)


def torque_per_command(params: CrazyflieParams, axis: str, duty_per_command: float,
                       battery_voltage: float | None = None) -> float:
    """K_τ [N·m per command unit] at hover: the firmware's duty-per-command slope (raw PWM:
    1/65535; battery-compensated: from its thrust curve) through the map h(d), (2.35) at rest and
    the mixer. ``axis`` is ``"roll"``, ``"pitch"`` or ``"yaw"``."""
    if axis not in ("roll", "pitch", "yaw"):
        raise ParameterError(f"axis must be 'roll', 'pitch' or 'yaw', got {axis!r}")
    if not math.isfinite(duty_per_command) or duty_per_command <= 0.0:
        raise ParameterError(f"duty_per_command must be finite and > 0, got {duty_per_command!r}")
    voltage = params.battery_voltage if battery_voltage is None else battery_voltage
    hmap = MotorInputMap(params)
    omega_hover = params.hover_rotor_speed
    duty = duty_for_rotor_speed(params, omega_hover, voltage)
    step = 1e-4

    def speed(d: float) -> float:
        return params.motor.steady_state_speed(voltage * hmap.drive_ratio(d))

    d_omega_d_duty = (speed(duty + step) - speed(duty - step)) / (2.0 * step)
    d_omega = d_omega_d_duty * duty_per_command  # per motor, per command unit on that motor
    if axis == "yaw":
        # each motor ±command; τ_z = b Σ ±Ω²
        return 4.0 * params.b * 2.0 * omega_hover * d_omega
    # the mixer halves roll and pitch: each motor ±command/2; τ = (k_l l/√2) Σ ±Ω²
    return 4.0 * params.k_l * params.arm_length / math.sqrt(2.0) * 2.0 * omega_hover * d_omega * 0.5


def firmware_rate_loop(params: CrazyflieParams, axis: str, duty_per_command: float, *,
                       delay_s: float = 0.0, accelerating: bool = True,
                       battery_voltage: float | None = None) -> RateLoop:
    """The stock firmware's rate loop (:data:`FIRMWARE_RATE_GAINS`, 500 Hz) on ``params``."""
    k_tau = torque_per_command(params, axis, duty_per_command, battery_voltage)  # checks axis
    kp, ki, kd = FIRMWARE_RATE_GAINS[axis]
    inertia = {"roll": params.I_xx, "pitch": params.I_yy, "yaw": params.I_zz}[axis]
    return RateLoop(kp=kp, ki=ki, kd=kd, inertia=inertia, torque_per_command=k_tau, params=params,
                    accelerating=accelerating, delay_s=delay_s)
