"""The pipeline's estimation stage: one small interface in front of the position KF (Algorithm 2,
control/estimation/position_kf.py) and the ESEKF (Algorithm 1, groundstation/core/esekf_estimate.py), so that
both go
through the same readiness, gating, restart and health rules in groundstation/core/drone_pipeline.py.

The pipeline calls, per tick: :meth:`on_pose` with a fresh mocap pose (or :meth:`advance` without
one), then :meth:`snapshot`. It decides when to (re)start the stage (:meth:`initialize`: the first
pose, poses refused in a row, an unhealthy estimate, back from a radio silence); the stage says how a
pose went (:data:`USED`, :data:`GATED`, :data:`REFUSED`, :data:`LATE`, :data:`RESTARTED`) and whether an
unhealthy estimate is one a restart from mocap can mend (``restartable``: a filter fault, not missing
IMU telemetry).

* ``"kf"`` (:class:`KfStage`): predicts (5.2) with the command held since the last pose (the
  commanded roll, pitch, thrust and yaw rate), updates (5.4) with the mocap position and yaw at the
  pose's time; without a pose for ``dead_reckon_after_s`` it dead-reckons to the tick.
* ``"esekf"`` (:class:`EsekfStage`): driven by the IMU telemetry (:meth:`on_imu`) and the mocap pose;
  it reads no command. Without IMU telemetry it is unhealthy with the reason (never a silent fallback
  to the KF): a drone configured so stays ``connected``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from groundstation.control.estimation.position_kf import PositionKf

USED, GATED, REFUSED, LATE, RESTARTED = "used", "gated", "refused", "late", "restarted"
"""How :meth:`on_pose` went: used; refused by the filter's outlier gate; refused otherwise (bad input,
a fault); older than the filter (skipped); the stage restarted itself from this pose."""

ESTIMATORS = ("kf", "esekf")

Vec3 = tuple[float, float, float]
Command = tuple[float, float, float, float]
"""(roll [rad], pitch [rad], thrust [N], yaw rate [rad/s]): right-handed, the commands held."""


@dataclass(frozen=True)
class EstimateSnapshot:
    """The stage's estimate as the pipeline uses it."""

    time: float
    """Time [s] the position and velocity are at (the KF: its last pose; the ESEKF: the tick)."""
    position: Vec3
    """[m], world frame."""
    velocity: Vec3
    """[m/s], world frame."""
    covariance: np.ndarray
    """At least 6x6; its [0:6, 0:6] block is the (position, velocity) covariance [m², m²/s²]."""
    healthy: bool
    reason: str
    """Why it is unhealthy ("" otherwise)."""
    attitude_drift: tuple[float, float] | None = None
    """The KF's onboard roll/pitch drift (φ̂_b, θ̂_b) [rad] (SPEC §4.3); None for the ESEKF."""
    restartable: bool = True
    """Unhealthy in a way a restart from mocap mends (a filter fault or a gap; not missing IMU)."""


class KfStage:
    """The position KF (Algorithm 2) as the estimation stage (module docstring)."""

    kind = "kf"

    def __init__(self, kf: PositionKf, dead_reckon_after_s: float) -> None:
        self.kf = kf
        self.dead_reckon_after_s = float(dead_reckon_after_s)

    def initialize(self, t: float, position: Sequence[float], quaternion: Sequence[float], yaw_rad: float,
                   velocity: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Restart at ``t`` [s] from a mocap position and yaw [rad] (the KF's ψ state, [AnyYaw])."""
        self.kf.initialize(t, position, velocity, yaw_rad=yaw_rad)

    def on_imu(self, t: float, gyro_rad_s: Sequence[float], accel_mps2: Sequence[float]) -> None:
        """The KF's model (5.2) is driven by the commands, not the IMU."""

    def on_pose(self, t: float, position: tuple[float, float, float], quaternion: Sequence[float],
                yaw_rad: float, command: Command) -> str:
        """Predict to the pose's own time with the command held, then update with it. At its own time
        (its arrival on the station clock), not the tick's: in real time a pose is 0-10 ms old when
        the tick runs, and at 1 m/s that age alone put the innovation 5-10 sigma out. A pose older
        than the filter (it arrived after a dead-reckoning step) is skipped (:data:`LATE`)."""
        kf = self.kf
        if t < kf.time:
            return LATE
        kf.predict(t, *command)
        if kf.update(t, position, yaw_rad):
            return USED
        return GATED if kf.last_nis > kf.gate_chi2 else REFUSED

    def advance(self, t: float, command: Command) -> None:
        """No pose this tick: after ``dead_reckon_after_s`` without one, predict to ``t`` (a dropout);
        before that wait at the last pose's time, so that a late pose can still be used at its own."""
        if t - self.kf.time > self.dead_reckon_after_s:
            self.kf.predict(t, *command)

    def snapshot(self, t: float) -> EstimateSnapshot:
        s = self.kf.state()
        b = s.attitude_bias
        return EstimateSnapshot(s.time, s.position, s.velocity, s.covariance, s.healthy, s.reason,
                                (b[0], b[1]), True)


class EsekfStage:
    """The ESEKF (Algorithm 1, groundstation/core/esekf_estimate.py) as the estimation stage."""

    kind = "esekf"

    def __init__(self, estimate) -> None:
        self.estimate = estimate
        self._last: tuple[Vec3, Vec3] = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))

    def initialize(self, t: float, position: Sequence[float], quaternion: Sequence[float], yaw_rad: float,
                   velocity: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Restart at ``t`` [s] from a mocap pose (its attitude is the quaternion's; the yaw is in it)."""
        self.estimate.reset(t, position, quaternion, velocity)

    def on_imu(self, t: float, gyro_rad_s: Sequence[float], accel_mps2: Sequence[float]) -> None:
        self.estimate.on_imu(t, gyro_rad_s, accel_mps2)

    def on_pose(self, t: float, position: tuple[float, float, float], quaternion: Sequence[float],
                yaw_rad: float, command: Command) -> str:
        """The pose at its own time (a late one is applied from the filter's history)."""
        before = self.estimate.stats()
        if self.estimate.on_pose(t, position, quaternion):
            return USED
        after = self.estimate.stats()
        if after.get("resets", 0) > before.get("resets", 0):
            return RESTARTED          # it restarted itself from this pose (poses gated in a row)
        if after.get("poses_gated", 0) > before.get("poses_gated", 0):
            return GATED
        return REFUSED

    def advance(self, t: float, command: Command) -> None:
        """Nothing to do: the IMU samples drive the prediction, :meth:`snapshot` brings it to ``t``."""

    def snapshot(self, t: float) -> EstimateSnapshot:
        e = self.estimate.estimate(t)
        reason = self.estimate.reason
        if e is not None:
            self._last = e
        p, v = self._last
        cov = np.asarray(self.estimate.covariance(), float)
        cov.setflags(write=False)
        # only a fault of the filter itself is mended by a restart from mocap; no or stale IMU
        # telemetry, or no pose yet, is not (a restart would only be counted towards the failsafe)
        return EstimateSnapshot(float(t), p, v, cov, e is not None, reason if e is None else "", None,
                                reason.startswith("ESEKF"))


def estimator_kind(drone) -> str:
    """The drone's configured estimator (``"kf"`` by default); ValueError naming it if unknown."""
    kind = drone.estimator
    if kind not in ESTIMATORS:
        raise ValueError(f"drone {drone.name!r}: estimator {kind!r} is not one of "
                         f"{', '.join(ESTIMATORS)}")
    return kind


def finite_vec3(x) -> tuple[float, float, float] | None:
    """``x`` as three finite floats, or None."""
    try:
        a, b, c = (float(v) for v in x)
    except (TypeError, ValueError):
        return None
    return (a, b, c) if math.isfinite(a + b + c) else None
