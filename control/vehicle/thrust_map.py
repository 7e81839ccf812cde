"""Versioned, calibratable maps from total thrust [N] to the Crazyflie's uint16 thrust command.

Two firmware behaviours need two maps:

* :class:`PolynomialThrustMap`: raw-PWM firmware, the thesis's fit (5.1) with the corrected
  coefficients of SPEC §4.2, ``T[g] = a·PWM² + b·PWM + c`` for the TOTAL thrust of the four
  motors, ``PWM`` in ``[0, 255]``, and the command ``round(PWM·60000/255)``. On such firmware the
  thrust at a given duty falls with the battery: it scales with ``(V/V_nominal)²`` (thrust ∝ Ω²,
  Ω ∝ duty·V), so an optional correction raises the command as the battery sags.
* :class:`LinearThrustMap`: current firmware with ``CONFIG_ENABLE_THRUST_BAT_COMPENSATED``
  (reference §8.3), which makes each motor's thrust linear in the command,
  ``F_motor = command/65535·THRUST_MAX`` (0.12 N on CF2.1+), already battery-compensated onboard.

Both are frozen dataclasses with a ``version`` and a ``source`` string, serialise with ``to_dict``
/ :func:`thrust_map_from_dict`, and can be refitted from logged hover data
(:func:`fit_polynomial_thrust_map`, :func:`fit_linear_thrust_map`).

Errors: a bad configuration raises :class:`ValueError` naming the field. At run time nothing
raises and nothing is NaN: a non-finite, negative or zero thrust gives command 0, a non-finite
command gives thrust 0.0, and a non-finite or non-positive battery voltage disables the voltage
correction for that call.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from groundstation.control.vehicle.params import GRAVITY, ThrustMapParams

FIRMWARE_COMMAND_FULL_SCALE = 65535
"""The firmware's thrust command full scale: a command is a fraction of 65535 (reference §8.3)."""
LEGACY_MAX_COMMAND = 60000
"""Largest legacy RPYT thrust the firmware accepts (``MAX_THRUST``, reference §7.1)."""
FIRMWARE_THRUST_MAX_PER_MOTOR_N = 0.12
"""``THRUST_MAX`` [N] per motor of the battery-compensated CF2.1+ firmware (reference §8.3)."""
MOTOR_COUNT = 4

POLYNOMIAL_DEFAULT_VERSION = "thesis-5.1-corrected"
POLYNOMIAL_DEFAULT_SOURCE = ("thesis (5.1) as corrected in SPEC §4.2: T[g] = 4.09e-4 PWM² + 0.1405 PWM "
                             "- 0.099, fit of Bitcraze's pwm-to-thrust table (total of 4 motors)")
LINEAR_DEFAULT_VERSION = "firmware-cf21plus-batcomp"
LINEAR_DEFAULT_SOURCE = ("crazyflie-firmware battery-compensated thrust: F_motor = command/65535 * "
                         "THRUST_MAX (0.12 N, CF2.1+), 4 motors (reference §8.3)")


# --- validation helpers -------------------------------------------------------------------------

def _number(owner: str, name: str, value: Any) -> float:
    if not isinstance(value, int | float | np.floating | np.integer) or isinstance(value, bool | np.bool_):
        raise ValueError(f"{owner}.{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{owner}.{name} must be finite, got {value!r}")
    return value


def _positive(owner: str, name: str, value: Any) -> float:
    value = _number(owner, name, value)
    if value <= 0.0:
        raise ValueError(f"{owner}.{name} must be > 0, got {value!r}")
    return value


def _command_max(owner: str, value: Any) -> int:
    if not isinstance(value, int | np.integer) or isinstance(value, bool | np.bool_):
        raise ValueError(f"{owner}.command_max must be an integer, got {value!r}")
    if not 1 <= int(value) <= FIRMWARE_COMMAND_FULL_SCALE:
        raise ValueError(f"{owner}.command_max must be in 1..{FIRMWARE_COMMAND_FULL_SCALE}, got {value!r}")
    return int(value)


def _label(owner: str, name: str, value: Any, *, allow_empty: bool = False) -> None:
    if not isinstance(value, str) or (not allow_empty and not value.strip()):
        raise ValueError(f"{owner}.{name} must be a non-empty string, got {value!r}")


def _finite_real(x: Any) -> float | None:
    """``float(x)`` if ``x`` is a finite real number, else None (run-time inputs never raise)."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


# --- the interface ---------------------------------------------------------------------------

@runtime_checkable
class ThrustMap(Protocol):
    """What the controllers need of a thrust map."""

    version: str
    source: str

    def command_for_thrust(self, thrust_n: float, battery_voltage: float | None = None) -> int:
        """Integer command in ``[0, command_max]`` for a total thrust [N]; never raises."""
        ...

    def thrust_for_command(self, command: float, battery_voltage: float | None = None) -> float:
        """Total thrust [N] a command produces (the inverse); never raises."""
        ...

    def to_dict(self) -> dict[str, Any]:
        ...


# --- polynomial (raw PWM) map ---------------------------------------------------------------------

@dataclass(frozen=True)
class PolynomialThrustMap:
    """Total thrust ↔ PWM ↔ command through ``T[g] = a·PWM² + b·PWM + c`` (SPEC §4.2).

    ``command_for_thrust``: N → grams (``1000 F/g``) → PWM = positive root of
    ``a·PWM² + b·PWM + (c − T_g)``, clipped to ``[0, pwm_max]`` → ``round(PWM·command_max/pwm_max)``
    clipped to ``[0, command_max]``. A thrust ≤ 0 gives exactly 0 (not the ``c < 0`` offset's
    PWM ≈ 0.7), so that a zero-thrust setpoint still releases the firmware's thrust lock.

    Battery correction (only if ``voltage_correction`` and a voltage is passed): the fit holds at
    ``nominal_voltage``; at ``V`` (clamped to ``[voltage_min, voltage_max]``) the thrust at a duty
    is ``poly(PWM)·(V/V_nominal)²``, so the wanted grams are multiplied by ``(V_nominal/V)²``
    before inverting.
    """

    coefficients: tuple[float, float, float] = (4.09e-4, 0.1405, -0.099)
    """``(a, b, c)`` of (5.1): [g/PWM²], [g/PWM], [g]; total thrust of all four motors."""
    pwm_max: float = 255.0
    """PWM full scale of the fit (8-bit duty)."""
    command_max: int = LEGACY_MAX_COMMAND
    """Command at ``pwm_max`` and largest command sent (SPEC §4.2: 60000)."""
    nominal_voltage: float = 3.7
    """Battery voltage [V] at which the fit is taken to hold."""
    voltage_correction: bool = False
    """Raise the command as the battery sags (off by default: the thesis leaves it to the SMC)."""
    voltage_min: float = 2.5
    """Lower clamp [V] of the voltage used by the correction (at most ×(3.7/2.5)² ≈ 2.19)."""
    voltage_max: float = 4.2
    """Upper clamp [V] of the voltage used by the correction (a full LiPo)."""
    version: str = POLYNOMIAL_DEFAULT_VERSION
    source: str = POLYNOMIAL_DEFAULT_SOURCE

    def __post_init__(self) -> None:
        owner = "PolynomialThrustMap"
        coeffs = self.coefficients
        if not isinstance(coeffs, Sequence) or isinstance(coeffs, str) or len(coeffs) != 3:
            raise ValueError(f"{owner}.coefficients must be three numbers (a, b, c), got {coeffs!r}")
        a, b, c = (_number(owner, n, v) for n, v in zip(("a", "b", "c"), coeffs, strict=True))
        object.__setattr__(self, "coefficients", (a, b, c))
        if a <= 0.0:
            raise ValueError(f"{owner}.a must be > 0 (a convex, invertible map), got {a!r}")
        if b < 0.0:
            raise ValueError(f"{owner}.b must be >= 0 (thrust increasing from PWM 0), got {b!r}")
        object.__setattr__(self, "pwm_max", _positive(owner, "pwm_max", self.pwm_max))
        object.__setattr__(self, "command_max", _command_max(owner, self.command_max))
        for name in ("nominal_voltage", "voltage_min", "voltage_max"):
            object.__setattr__(self, name, _positive(owner, name, getattr(self, name)))
        if not self.voltage_min <= self.nominal_voltage <= self.voltage_max:
            raise ValueError(f"{owner} needs voltage_min <= nominal_voltage <= voltage_max, got "
                             f"{self.voltage_min}, {self.nominal_voltage}, {self.voltage_max}")
        if not isinstance(self.voltage_correction, bool):
            raise ValueError(f"{owner}.voltage_correction must be a bool, got {self.voltage_correction!r}")
        if self.grams_for_pwm(self.pwm_max) <= 0.0:
            raise ValueError(f"{owner}: the map gives no positive thrust up to pwm_max ({coeffs!r})")
        _label(owner, "version", self.version)
        _label(owner, "source", self.source, allow_empty=True)

    @classmethod
    def from_params(cls, params: ThrustMapParams, *, voltage_correction: bool = False,
                    version: str = POLYNOMIAL_DEFAULT_VERSION,
                    source: str = POLYNOMIAL_DEFAULT_SOURCE) -> PolynomialThrustMap:
        """The map of a :class:`groundstation.control.vehicle.params.ThrustMapParams` (the simulator's
        model)."""
        return cls(coefficients=(params.a, params.b, params.c), pwm_max=params.pwm_max,
                   command_max=params.command_max, nominal_voltage=params.calibration_voltage,
                   voltage_correction=voltage_correction, version=version, source=source)

    @property
    def a(self) -> float:
        return self.coefficients[0]

    @property
    def b(self) -> float:
        return self.coefficients[1]

    @property
    def c(self) -> float:
        return self.coefficients[2]

    # --- the polynomial and its inverse, unrounded ---------------------------------------------

    def grams_for_pwm(self, pwm: float) -> float:
        """``a·PWM² + b·PWM + c`` [g] with PWM clipped to ``[0, pwm_max]``; never negative."""
        p = _finite_real(pwm)
        if p is None:
            return 0.0
        p = min(max(p, 0.0), self.pwm_max)
        a, b, c = self.coefficients
        return max(0.0, (a * p + b) * p + c)

    def pwm_for_grams(self, grams: float) -> float:
        """Positive root of ``a·PWM² + b·PWM + (c − grams)``, clipped to ``[0, pwm_max]``.

        Computed as ``2(g − c)/(b + √(b² + 4a(g − c)))``, the cancellation-free form of
        ``(−b + √disc)/(2a)`` (``b >= 0``), so the round trip holds to ~1e-12 even near 0.
        """
        g = _finite_real(grams)
        if g is None:
            return 0.0
        a, b, c = self.coefficients
        d = g - c
        if d <= 0.0:
            return 0.0
        pwm = 2.0 * d / (b + math.sqrt(b * b + 4.0 * a * d))
        return min(max(pwm, 0.0), self.pwm_max)

    def voltage_factor(self, battery_voltage: float | None) -> float:
        """``(V/V_nominal)²``, the thrust at a fixed duty relative to the fit; 1 without correction."""
        if not self.voltage_correction or battery_voltage is None:
            return 1.0
        v = _finite_real(battery_voltage)
        if v is None or v <= 0.0:
            return 1.0
        v = min(max(v, self.voltage_min), self.voltage_max)
        return (v / self.nominal_voltage) ** 2

    # --- the public map --------------------------------------------------------------------------

    def pwm_for_thrust(self, thrust_n: float, battery_voltage: float | None = None) -> float:
        """Unrounded PWM in ``[0, pwm_max]`` for a total thrust [N] (0 for ≤ 0 or non-finite)."""
        f = _finite_real(thrust_n)
        if f is None or f <= 0.0:
            return 0.0
        grams = 1000.0 * f / GRAVITY / self.voltage_factor(battery_voltage)
        return self.pwm_for_grams(grams)

    def thrust_for_pwm(self, pwm: float, battery_voltage: float | None = None) -> float:
        """Total thrust [N] at a PWM value (clipped to ``[0, pwm_max]``)."""
        return self.grams_for_pwm(pwm) * GRAVITY / 1000.0 * self.voltage_factor(battery_voltage)

    def command_for_thrust(self, thrust_n: float, battery_voltage: float | None = None) -> int:
        """``round(PWM·command_max/pwm_max)`` clipped to ``[0, command_max]``; 0 for thrust ≤ 0/NaN."""
        pwm = self.pwm_for_thrust(thrust_n, battery_voltage)
        if pwm <= 0.0:
            return 0
        return min(max(round(pwm * self.command_max / self.pwm_max), 0), self.command_max)

    def thrust_for_command(self, command: float, battery_voltage: float | None = None) -> float:
        """Total thrust [N] of a command (clipped to ``[0, command_max]``); 0.0 for NaN."""
        cmd = _finite_real(command)
        if cmd is None:
            return 0.0
        cmd = min(max(cmd, 0.0), float(self.command_max))
        return self.thrust_for_pwm(cmd * self.pwm_max / self.command_max, battery_voltage)

    def max_thrust_n(self, battery_voltage: float | None = None) -> float:
        """Total thrust [N] at ``command_max``."""
        return self.thrust_for_command(self.command_max, battery_voltage)

    def to_dict(self) -> dict[str, Any]:
        a, b, c = self.coefficients
        return {"type": "polynomial", "version": self.version, "source": self.source,
                "coefficients": {"a": a, "b": b, "c": c}, "pwm_max": self.pwm_max,
                "command_max": self.command_max, "nominal_voltage": self.nominal_voltage,
                "voltage_correction": self.voltage_correction, "voltage_min": self.voltage_min,
                "voltage_max": self.voltage_max}


# --- linear (battery-compensated firmware) map --------------------------------------------------

@dataclass(frozen=True)
class LinearThrustMap:
    """``command = round(k·F_total)`` clipped to ``[0, command_max]``, for battery-compensated firmware.

    Default ``k = 65535/(4·0.12 N) ≈ 136 531 /N`` (``F_motor = command/65535·THRUST_MAX``, reference
    §8.3); the onboard compensation already accounts for the battery, so ``battery_voltage`` is
    accepted and ignored.
    """

    k: float = FIRMWARE_COMMAND_FULL_SCALE / (MOTOR_COUNT * FIRMWARE_THRUST_MAX_PER_MOTOR_N)
    """Command per newton of total thrust [1/N]."""
    command_max: int = LEGACY_MAX_COMMAND
    version: str = LINEAR_DEFAULT_VERSION
    source: str = LINEAR_DEFAULT_SOURCE

    def __post_init__(self) -> None:
        owner = "LinearThrustMap"
        object.__setattr__(self, "k", _positive(owner, "k", self.k))
        object.__setattr__(self, "command_max", _command_max(owner, self.command_max))
        _label(owner, "version", self.version)
        _label(owner, "source", self.source, allow_empty=True)

    @classmethod
    def from_firmware(cls, thrust_max_per_motor_n: float = FIRMWARE_THRUST_MAX_PER_MOTOR_N,
                      motors: int = MOTOR_COUNT, **kwargs: Any) -> LinearThrustMap:
        """The map of firmware constants: ``k = 65535/(motors·THRUST_MAX)``."""
        t = _positive("LinearThrustMap", "thrust_max_per_motor_n", thrust_max_per_motor_n)
        if not isinstance(motors, int) or isinstance(motors, bool) or motors < 1:
            raise ValueError(f"LinearThrustMap motors must be a positive integer, got {motors!r}")
        return cls(k=FIRMWARE_COMMAND_FULL_SCALE / (motors * t), **kwargs)

    def command_for_thrust(self, thrust_n: float, battery_voltage: float | None = None) -> int:
        f = _finite_real(thrust_n)
        if f is None or f <= 0.0:
            return 0
        return min(max(round(self.k * f), 0), self.command_max)

    def thrust_for_command(self, command: float, battery_voltage: float | None = None) -> float:
        cmd = _finite_real(command)
        if cmd is None:
            return 0.0
        return min(max(cmd, 0.0), float(self.command_max)) / self.k

    def max_thrust_n(self, battery_voltage: float | None = None) -> float:
        return self.command_max / self.k

    def to_dict(self) -> dict[str, Any]:
        return {"type": "linear", "version": self.version, "source": self.source,
                "coefficients": {"k": self.k}, "command_max": self.command_max}


# --- configuration files -------------------------------------------------------------------------

_POLY_KEYS = {"type", "version", "source", "coefficients", "pwm_max", "command_max", "nominal_voltage",
              "voltage_correction", "voltage_min", "voltage_max"}
_LINEAR_KEYS = {"type", "version", "source", "coefficients", "command_max"}


def thrust_map_from_dict(d: Mapping[str, Any]) -> PolynomialThrustMap | LinearThrustMap:
    """Build a map from its :meth:`to_dict` form (e.g. a TOML/JSON configuration section).

    ``type`` (``"polynomial"`` or ``"linear"``), ``version`` and ``coefficients`` are required
    (``{"a", "b", "c"}`` or ``{"k"}``); other fields default to the class defaults. Unknown
    types, unknown keys and bad values raise :class:`ValueError` naming them.
    """
    if not isinstance(d, Mapping):
        raise ValueError(f"thrust map configuration must be a mapping, got {type(d).__name__}")
    kind = d.get("type")
    if kind not in ("polynomial", "linear"):
        raise ValueError(f"unknown thrust map type {kind!r} (expected 'polynomial' or 'linear')")
    allowed = _POLY_KEYS if kind == "polynomial" else _LINEAR_KEYS
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise ValueError(f"unknown key(s) {unknown} in {kind} thrust map configuration")
    for key in ("version", "coefficients"):
        if key not in d:
            raise ValueError(f"{kind} thrust map configuration lacks {key!r}")
    coeffs = d["coefficients"]
    names = ("a", "b", "c") if kind == "polynomial" else ("k",)
    if not isinstance(coeffs, Mapping) or set(coeffs) != set(names):
        raise ValueError(f"{kind} thrust map coefficients must be a mapping with keys {list(names)}, "
                         f"got {coeffs!r}")
    kwargs = {k: v for k, v in d.items() if k not in ("type", "coefficients")}
    if kind == "polynomial":
        return PolynomialThrustMap(coefficients=tuple(coeffs[n] for n in names), **kwargs)
    return LinearThrustMap(k=coeffs["k"], **kwargs)


# --- refits from logged hover data ---------------------------------------------------------------

def _fit_inputs(commands: ArrayLike, thrusts_n: ArrayLike, command_max: int, min_points: int,
                battery_voltages: ArrayLike | None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    try:
        cmd = np.asarray(commands, dtype=np.float64)
        thr = np.asarray(thrusts_n, dtype=np.float64)
        volts = None if battery_voltages is None else np.asarray(battery_voltages, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"thrust map fit data must be numeric: {exc}") from exc
    arrays = [("commands", cmd), ("thrusts_n", thr)]
    if volts is not None:
        arrays.append(("battery_voltages", volts))
    for name, arr in arrays:
        if arr.ndim != 1:
            raise ValueError(f"thrust map fit: {name} must be one-dimensional, got shape {arr.shape}")
        if arr.shape != cmd.shape:
            raise ValueError(f"thrust map fit: {name} has {arr.size} points, commands has {cmd.size}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"thrust map fit: {name} contains non-finite values")
        if np.any(arr <= 0.0):
            raise ValueError(f"thrust map fit: {name} must all be > 0")
    if cmd.size < min_points:
        raise ValueError(f"thrust map fit needs at least {min_points} points, got {cmd.size}")
    if np.any(cmd > command_max):
        raise ValueError(f"thrust map fit: commands must be <= command_max {command_max}")
    return cmd, thr, volts


def _data_digest(*arrays: np.ndarray | None) -> str:
    h = hashlib.sha256()
    for arr in arrays:
        if arr is not None:
            h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
    return h.hexdigest()[:8]


def fit_polynomial_thrust_map(commands: ArrayLike, thrusts_n: ArrayLike, *,
                              template: PolynomialThrustMap | None = None,
                              mode: Literal["full", "scale"] = "full",
                              battery_voltages: ArrayLike | None = None,
                              version: str | None = None,
                              source: str | None = None) -> PolynomialThrustMap:
    """Least-squares refit of (5.1) from logged ``(command, total thrust [N])`` pairs.

    ``mode="full"`` fits ``a, b, c`` (at least 3 points at 3 distinct commands); ``mode="scale"``
    keeps the template's shape and fits one factor ``s`` on all three coefficients (one point is
    enough: what a hover log at one mass gives). Commands map to PWM by the template's
    ``pwm_max/command_max``. With ``battery_voltages`` each thrust is first referred to the
    nominal voltage (``·(V_nominal/V)²``, V clamped as in the map) and the result has
    ``voltage_correction=True``. The fitted map must pass the map's own checks (``a > 0``,
    ``b >= 0``), else :class:`ValueError`. The default ``version`` is
    ``"<template version>+fit-<mode>-<n>pts-<data digest>"``.
    """
    base = template if template is not None else PolynomialThrustMap()
    if mode not in ("full", "scale"):
        raise ValueError(f"unknown polynomial fit mode {mode!r} (expected 'full' or 'scale')")
    cmd, thr, volts = _fit_inputs(commands, thrusts_n, base.command_max, 3 if mode == "full" else 1,
                                  battery_voltages)
    pwm = cmd * base.pwm_max / base.command_max
    grams = 1000.0 * thr / GRAVITY
    correction = base.voltage_correction
    if volts is not None:
        v = np.clip(volts, base.voltage_min, base.voltage_max)
        grams = grams * (base.nominal_voltage / v) ** 2
        correction = True
    if mode == "full":
        if np.unique(pwm).size < 3:
            raise ValueError("thrust map fit (full) needs at least 3 distinct commands; use mode='scale'")
        A = np.stack((pwm * pwm, pwm, np.ones_like(pwm)), axis=1)
        sol, *_ = np.linalg.lstsq(A, grams, rcond=None)
        coeffs = (float(sol[0]), float(sol[1]), float(sol[2]))
    else:
        a, b, c = base.coefficients
        p = (a * pwm + b) * pwm + c
        if np.any(p <= 0.0):
            raise ValueError("thrust map fit (scale): a command is below the template's zero-thrust PWM")
        s = float(np.dot(p, grams) / np.dot(p, p))
        coeffs = (s * a, s * b, s * c)
    a, b, c = coeffs
    residual = grams - ((a * pwm + b) * pwm + c)
    rms = float(np.sqrt(np.mean(residual ** 2)))
    if version is None:
        version = f"{base.version}+fit-{mode}-{cmd.size}pts-{_data_digest(cmd, thr, volts)}"
    if source is None:
        source = (f"least-squares {mode} fit of {cmd.size} logged points (rms {rms:.3g} g) "
                  f"from template {base.version!r}")
    try:
        return replace(base, coefficients=coeffs, voltage_correction=correction, version=version,
                       source=source)
    except ValueError as exc:
        raise ValueError(f"thrust map fit gave an unusable map {coeffs}: {exc}") from exc


def fit_linear_thrust_map(commands: ArrayLike, thrusts_n: ArrayLike, *,
                          template: LinearThrustMap | None = None,
                          version: str | None = None,
                          source: str | None = None) -> LinearThrustMap:
    """Least-squares ``k`` of ``command = k·F`` through the origin: ``k = Σ c·F / Σ F²``.

    The command is the regressand: in hover logs the thrust (``m·g``) is known and the command is
    what the controller settled on. One point is enough.
    """
    base = template if template is not None else LinearThrustMap()
    cmd, thr, _ = _fit_inputs(commands, thrusts_n, base.command_max, 1, None)
    k = float(np.dot(cmd, thr) / np.dot(thr, thr))
    rms = float(np.sqrt(np.mean((cmd - k * thr) ** 2)))
    if version is None:
        version = f"{base.version}+fit-{cmd.size}pts-{_data_digest(cmd, thr)}"
    if source is None:
        source = (f"least-squares fit of {cmd.size} logged points (rms {rms:.3g} commands) "
                  f"from template {base.version!r}")
    return replace(base, k=k, version=version, source=source)
