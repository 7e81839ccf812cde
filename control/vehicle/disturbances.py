"""External force and torque disturbances as functions of time (SPEC §2.4-§2.6, [A-6]).

A disturbance gives, at simulated time ``t`` [s], a force [N] in the world frame and a torque
[N·m] in the body frame for every drone it acts on. The thesis's cases are sinusoids, e.g.
``0.1 cos(2t)`` N on all global axes (§2.5 scenario 3) and ``0.1 cos(3t)`` N in the cascade
(§2.6). Following [A-6] a force enters the model as the acceleration ``F/m`` (the simulator
divides by each drone's true mass).

Disturbances are deterministic: :class:`Gust` draws from the generator the simulated world passes
in (seeded from the world's seed), once per physics step, so the same seed gives the same wind.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from groundstation.control.parameter_error import ParameterError


def _finite_vector(name: str, value: tuple[float, float, float]) -> tuple[float, float, float]:
    v = tuple(float(c) for c in value)
    if len(v) != 3 or not all(math.isfinite(c) for c in v):
        raise ParameterError(f"{name} must be 3 finite numbers, got {value!r}")
    return v  # type: ignore[return-value]


@dataclass(frozen=True)
class Disturbance:
    """Base: acts on ``drones`` (indices; empty means all) from ``start`` to ``stop`` [s]."""

    drones: tuple[int, ...] = ()
    start: float = 0.0
    stop: float = math.inf

    def __post_init__(self) -> None:
        if not math.isfinite(self.start) or self.stop < self.start:
            raise ParameterError(
                f"disturbance window must satisfy finite start <= stop, got [{self.start}, "
                f"{self.stop}]")

    def active(self, t: float) -> bool:
        return self.start <= t < self.stop

    def wrench(self, t: float, dt: float, rng: np.random.Generator) -> tuple[NDArray, NDArray]:
        """Force [N] (world) and torque [N·m] (body), each shape (3,), at time ``t``; ``dt`` [s]
        is the step it will be held for; ``rng`` is the world's seeded generator. Called exactly
        once per physics step, in order."""
        raise NotImplementedError


@dataclass(frozen=True)
class ConstantWrench(Disturbance):
    """A constant force [N, world] and torque [N·m, body], e.g. a payload offset or steady wind."""

    force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "force", _finite_vector("force", self.force))
        object.__setattr__(self, "torque", _finite_vector("torque", self.torque))

    def wrench(self, t: float, dt: float, rng: np.random.Generator) -> tuple[NDArray, NDArray]:
        return np.array(self.force), np.array(self.torque)


@dataclass(frozen=True)
class SinusoidalWrench(Disturbance):
    """``amplitude · cos(ω t + phase)`` on the chosen axes, as force [N] or torque [N·m].

    The thesis's ``0.1 cos 2t`` N on all global axes is
    ``SinusoidalWrench(amplitude=0.1, angular_frequency=2.0)``.
    """

    amplitude: float = 0.1
    angular_frequency: float = 2.0
    phase: float = 0.0
    axes: tuple[float, float, float] = (1.0, 1.0, 1.0)
    kind: str = "force"

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("amplitude", "angular_frequency", "phase"):
            if not math.isfinite(getattr(self, name)):
                raise ParameterError(f"SinusoidalWrench.{name} must be finite, "
                                     f"got {getattr(self, name)!r}")
        object.__setattr__(self, "axes", _finite_vector("axes", self.axes))
        if self.kind not in ("force", "torque"):
            raise ParameterError(f"SinusoidalWrench.kind must be 'force' or 'torque', "
                                 f"got {self.kind!r}")

    def wrench(self, t: float, dt: float, rng: np.random.Generator) -> tuple[NDArray, NDArray]:
        v = self.amplitude * math.cos(self.angular_frequency * t + self.phase) * np.array(self.axes)
        zero = np.zeros(3)
        return (v, zero) if self.kind == "force" else (zero, v)


@dataclass(frozen=True)
class Gust(Disturbance):
    """Turbulent wind force: a mean [N, world] plus an Ornstein-Uhlenbeck process with standard
    deviation ``sigma`` [N] and correlation time ``tau`` [s], driven by the world's generator.

    It carries its filter state; the simulated world deep-copies its disturbances, so one object
    can configure several worlds without sharing state."""

    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sigma: float = 0.005
    tau: float = 0.5
    _state: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "mean", _finite_vector("mean", self.mean))
        if not math.isfinite(self.sigma) or self.sigma < 0.0:
            raise ParameterError(f"Gust.sigma must be a finite force >= 0 N, got {self.sigma!r}")
        if not math.isfinite(self.tau) or self.tau <= 0.0:
            raise ParameterError(f"Gust.tau must be a positive time in s, got {self.tau!r}")
        self._state["x"] = np.zeros(3)

    def wrench(self, t: float, dt: float, rng: np.random.Generator) -> tuple[NDArray, NDArray]:
        # Exact discretisation of dx = -x/τ dt + σ sqrt(2/τ) dW.
        a = math.exp(-dt / self.tau)
        x = self._state["x"]
        x = a * x + self.sigma * math.sqrt(1.0 - a * a) * rng.standard_normal(3)
        self._state["x"] = x
        return np.array(self.mean) + x, np.zeros(3)
