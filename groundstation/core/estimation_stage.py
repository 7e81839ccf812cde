"""The pipeline's estimation stage: mocap and IMU in, this tick's position and velocity out, with the
rules around the filter (when it starts, restarts, counts as ready or unhealthy).

Two filters behind one interface (:class:`KfFilter`, :class:`EsekfFilter`):

* ``"kf"``: the position KF (Algorithm 2, control/estimation/position_kf.py). It predicts (5.2) with
  the command held since the last pose (:meth:`EstimationStage.hold_command`: the commanded roll,
  pitch, thrust and yaw rate), updates (5.4) with the mocap position and yaw at the pose's time;
  without a pose for ``KF_DEAD_RECKON_AFTER_S`` it dead-reckons to the tick.
* ``"esekf"``: the ESEKF (Algorithm 1, groundstation/core/esekf_estimate.py), driven by the IMU
  telemetry and the mocap pose; it reads no command. Without IMU telemetry it is unhealthy with the
  reason (never a silent fallback to the KF): a drone configured so stays ``connected``.

:class:`EstimationStage` is the stage the pipeline runs, the same rules for both filters:

* a mocap pose (:meth:`~EstimationStage.on_pose`) is checked (finite, a unit quaternion, inside
  50 m, newer than the last) and passed through the jump gate (groundstation/core/mocap_jump_gate.py):
  a pose off the drone's track (a marker swap) never reaches the filter;
* per tick (:meth:`~EstimationStage.estimate`): the filter starts on the first pose; it is told the
  force the command gives (the floor's reaction added on the floor, the SMC's thrust as m̄ g T/T̂_h);
  ``KF_TRUST_MOCAP_AFTER`` poses in a row refused although continuous with the track restart it from
  mocap; an unhealthy estimate with fresh mocap restarts it too, and more than ``KF_MAX_RESETS`` of
  those within ``KF_RESET_WINDOW_S`` make it unhealthy (:meth:`~EstimationStage.health`, the
  failsafe's input); ready after ``ESTIMATOR_READY_UPDATES`` updates.

Units SI, world frame z up, quaternions [w, x, y, z] body → world, times on the pipeline's clock [s].
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from groundstation.config.station_config import ESTIMATORS
from groundstation.control.estimation.position_kf import PositionKf, PositionKfNoise
from groundstation.control.math.frozen_records import fast_init
from groundstation.control.math.quaternion import yaw_of_unit
from groundstation.control.vehicle.params import GRAVITY
from groundstation.core.esekf_estimate import EsekfEstimate
from groundstation.core.flight_state import FlightState
from groundstation.core.mocap_jump_gate import MocapJumpGate
from groundstation.core.pipeline_inputs import PoseSample
from groundstation.core.pipeline_outputs import PipelineCounters
from groundstation.drivers.rate_limited_log import RateLimitedLog

USED, GATED, REFUSED, LATE, RESTARTED = "used", "gated", "refused", "late", "restarted"
"""How a filter's ``on_pose`` went: used; refused by the filter's outlier gate; refused otherwise (bad input,
a fault); older than the filter (skipped); the stage restarted itself from this pose."""

KF_DEAD_RECKON_AFTER_S = 0.03
"""With no pose for this long the filter predicts to the tick's time (a dropout); before that it
waits at the last pose's time, so that a late pose can still be used at its own time."""
KF_ACCEL_PROCESS_STD = 2.0
"""[m/s²]: the KF's model (5.2) predicts the acceleration from the *commanded* thrust and attitude,
which in flight differs from the achieved one by up to ~1–2 m/s² (thrust-map error, motor lag, an
unknown payload); at the filter's default 0.3 the 0.5 mm mocap then looks like outliers (measured:
50 rejections in a row on every payload take-off and touchdown)."""
ESTIMATOR_READY_UPDATES = 20
"""Mocap updates the KF needs before the drone counts as ready (0.2 s at 100 Hz)."""
FLOOR_CONTACT_M = 0.01
"""Mocap within this height [m] of where the drone stood before its take-off: it is on the floor."""
KF_TRUST_MOCAP_AFTER = 10
"""The KF refusing this many poses in a row that the jump gate passed (continuous with the track:
groundstation/core/mocap_jump_gate.py) is the filter's model being wrong, not mocap: it is restarted from
mocap (measured: with a 6 g payload and a battery sagged to 2.9 V the filter refused 0.5 s of poses
while the drone sank 0.3 m and hit the floor)."""
KF_RESET_WINDOW_S = 5.0
"""The window [s] the restarts of an unhealthy estimate are counted over."""
KF_MAX_RESETS = 3
"""More re-initialisations than this within the window: the estimator is unhealthy (failsafe)."""
TOUCHDOWN_LOG_HEIGHT_M = 0.15
"""A restart this close [m] above the start is a touchdown's (logged as information, not a warning)."""
MAX_POSE_COORDINATE_M = 50.0
"""A pose further than this [m] from the origin on any axis is not in a lab."""

Vec3 = tuple[float, float, float]
Estimate = tuple[Vec3, Vec3]
"""(position [m], velocity [m/s]) in the world frame, at the tick."""
Command = tuple[float, float, float, float]
"""(roll [rad], pitch [rad], thrust [N], yaw rate [rad/s]): right-handed, the commands held."""


@fast_init
@dataclass(frozen=True)
class EstimateSnapshot:
    """A filter's estimate as the stage uses it."""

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


class KfFilter:
    """The position KF (Algorithm 2) behind the stage's filter interface (module docstring)."""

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
        time, position, velocity, drift, covariance, healthy, reason = self.kf.estimate_parts()
        return EstimateSnapshot(time, position, velocity, covariance, healthy, reason, drift, True)


class EsekfFilter:
    """The ESEKF (Algorithm 1, groundstation/core/esekf_estimate.py) behind the stage's filter interface."""

    kind = "esekf"

    def __init__(self, estimate: EsekfEstimate) -> None:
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
    if type(x) is tuple and len(x) == 3:
        a, b, c = x
        if type(a) is float and type(b) is float and type(c) is float:   # the link's IMU samples
            return x if math.isfinite(a) and math.isfinite(b) and math.isfinite(c) else None
    try:
        a, b, c = (float(v) for v in x)
    except (TypeError, ValueError):
        return None
    return (a, b, c) if math.isfinite(a + b + c) else None


class EstimationStage:
    """One drone's estimation stage (module docstring): the filter its ``estimator`` names and the
    rules around it.

    ``mass_kg``: the nominal m̄ the KF's model (5.2) uses; ``start_height_m``: the height [m] the drone
    stands at before its first take-off; ``mocap_timeout_s``: the age [s] up to which a pose counts as
    fresh (``safety.mocap_timeout_s``). Counts into ``counters`` and logs through ``log`` (the
    pipeline's)."""

    def __init__(self, name: str, estimator: str, mass_kg: float, start_height_m: float,
                 mocap_timeout_s: float, counters: PipelineCounters, log: RateLimitedLog) -> None:
        self.name = name
        self.kind = estimator
        self.mass_kg = mass_kg
        self.start_height_m = start_height_m
        self.mocap_timeout_s = mocap_timeout_s
        self.counters = counters
        self._log = log
        self.kf: PositionKf | None = None
        """The position KF when the drone's estimator is ``"kf"`` (None for the ESEKF)."""
        if estimator == "esekf":
            self.filter: KfFilter | EsekfFilter = EsekfFilter(EsekfEstimate())
        else:
            self.kf = PositionKf(mass_kg, PositionKfNoise(accel_process_std=KF_ACCEL_PROCESS_STD))
            self.filter = KfFilter(self.kf, KF_DEAD_RECKON_AFTER_S)
        self.pose: PoseSample | None = None
        """The newest accepted mocap pose."""
        self._previous_pose: PoseSample | None = None
        self._pose_pending = False
        """The newest pose has not been given to the filter yet."""
        self._jump_gate = MocapJumpGate()
        self._yaw_pose: PoseSample | None = None
        self._yaw = 0.0
        self.updates = 0
        """Poses the filter used since it first started (0: not started)."""
        self._resets: list[float] = []
        self.snapshot: EstimateSnapshot | None = None
        """This tick's filter snapshot (None before the filter started)."""
        self._last_velocity: Vec3 = (0.0, 0.0, 0.0)
        self._gated_in_row = 0
        self._command = (0.0, 0.0, mass_kg * GRAVITY)
        """(roll [rad], pitch [rad], thrust [N]) last sent, for the KF's model (5.2)."""
        self._yaw_rate = 0.0
        """The yaw rate last sent [rad/s, right-handed], for the KF's yaw row ([AnyYaw])."""
        self._command_from_smc = False
        """The thrust is the SMC's, in the map's newtons (else a physical one: m̄ g on the floor, a
        fraction of the weight in the blind descent)."""

    @property
    def filter_name(self) -> str:
        """The filter's name in messages."""
        return "position KF" if self.kind == "kf" else "ESEKF"

    @property
    def converged(self) -> bool:
        """The filter has used ``ESTIMATOR_READY_UPDATES`` poses."""
        return self.updates >= ESTIMATOR_READY_UPDATES

    # ------------------------------------------------------------------------------------ inputs
    def on_pose(self, pose: PoseSample) -> bool:
        """A mocap pose (checked: finite, a unit quaternion, inside ``MAX_POSE_COORDINATE_M``, newer
        than the last, on the drone's track); True when it is accepted as the newest pose."""
        p, q = pose.position, pose.quaternion
        ok = len(p) == 3 and len(q) == 4
        if ok:
            # the checks written out per component (a generator per check cost more than the checks)
            (x, y, z), (qw, qx, qy, qz) = p, q
            isfinite = math.isfinite
            ok = (
                isfinite(x) and isfinite(y) and isfinite(z) and isfinite(qw) and isfinite(qx)
                and isfinite(qy) and isfinite(qz) and isfinite(pose.t)
                and max(abs(x), abs(y), abs(z)) < MAX_POSE_COORDINATE_M
                and abs(math.fsum((qw * qw, qx * qx, qy * qy, qz * qz)) - 1.0) < 0.05
            )
        if not ok:
            self.counters.poses_rejected += 1
            self._log.warn(
                "bad_pose", f"{self.name}: pose rejected (not finite, not unit or not in a lab): {pose!r}"
            )
            return False
        if self.pose is not None and pose.t <= self.pose.t:
            self.counters.poses_rejected += 1
            return False
        verdict = self._jump_gate.check(pose.t, pose.position)
        if verdict.accepted_jump:
            self.counters.jumps_accepted += 1
            self._log.warn("mocap_jump_accepted", f"{self.name}: mocap stayed off the drone's track for "
                           f"{self._jump_gate.accept_after_s:g} s: taken as the truth from now on")
        elif not verdict.on_drone:
            self.counters.poses_jumped += 1
            self._log.warn("mocap_jump", f"{self.name}: mocap pose {verdict.offset_m:.2f} m off the drone's "
                           "track (a marker swap?): not used")
            return False
        self._previous_pose = self.pose
        self.pose = pose
        self._pose_pending = True
        self.counters.poses += 1
        return True

    def on_imu(self, t: float, gyro_rad_s: Vec3, accel_mps2: Vec3) -> None:
        """A checked IMU sample: body rate [rad/s], specific force [m/s²] (the ESEKF's input)."""
        self.filter.on_imu(t, gyro_rad_s, accel_mps2)

    def hold_command(self, roll_rad: float, pitch_rad: float, thrust_n: float, yaw_rate_rps: float,
                     from_smc: bool) -> None:
        """What was sent this tick, held until the next (the KF's model (5.2) predicts with it):
        ``thrust_n`` in the thrust map's newtons when ``from_smc`` (the SMC's command), else a
        physical force; the yaw rate right-handed."""
        self._command = (roll_rad, pitch_rad, thrust_n)
        self._yaw_rate = yaw_rate_rps
        self._command_from_smc = from_smc

    # ------------------------------------------------------------------------------------ per tick
    def estimate(self, t: float, floor_z: float, hover_thrust_n: float,
                 state: FlightState) -> Estimate | None:
        """This tick's (position, velocity) at ``t`` [s], or None while the filter has not started or is
        not healthy. ``floor_z``: the floor's height [m]; ``hover_thrust_n``: the learned hover thrust
        T̂_h [N, the map's units]; ``state``: the flight state (for the messages)."""
        st = self.filter
        pose = self.pose
        if pose is not None and self.updates == 0 and self._pose_pending:
            st.initialize(t, pose.position, pose.quaternion, self.pose_yaw())
            self.updates = 1
            self._pose_pending = False
        elif self.updates:
            roll, pitch, thrust = self._command
            weight = self.mass_kg * GRAVITY
            floor_holds = pose is not None and pose.position[2] - floor_z < FLOOR_CONTACT_M \
                and thrust < (hover_thrust_n if self._command_from_smc else weight)
            if floor_holds:
                # on the floor with less than hover thrust (a landing's last moments under the SMC, a
                # take-off's first, the blind descent's end): the floor holds the rest of the weight.
                # Told the thrust alone, the model (5.2) predicted a fall through the floor and refused
                # the poses (measured: the estimate 5 cm below the floor, a geofence breach)
                thrust = weight
            elif self._command_from_smc:
                # the SMC's command is in the map's newtons; the model (5.2) must be told the force it
                # gives, m̄ g T/T̂_h (T̂_h the hover thrust learned in flight). Told the map's newtons,
                # the map's gain error and an unknown payload were a constant acceleration error that
                # biased the velocity, and the SMC held the drone off its reference by it (measured
                # in lockstep: the thesis helix 1.10 → 0.72 cm RMSE; with a 6 g payload 6.8 → 1.3 cm);
                # alone (dead reckoning) it made the drone fall or climb (+0.16 m/s within the 0.25 s
                # before a blind descent, the release map on the simulated CF2.0)
                thrust *= weight / hover_thrust_n
            if self._pose_pending and pose is not None:
                self._pose_pending = False
                verdict = st.on_pose(pose.t, pose.position, pose.quaternion, self.pose_yaw(),
                                     (roll, pitch, thrust, self._yaw_rate))
                if verdict == USED:
                    self.updates += 1
                    self._gated_in_row = 0
                elif verdict == GATED:
                    self._gated_in_row += 1
                    if self._gated_in_row >= KF_TRUST_MOCAP_AFTER:
                        why = f"refused {self._gated_in_row} poses in a row, continuous with the track"
                        self._restart_from_mocap(why)
                elif verdict == RESTARTED:
                    # the ESEKF restarted itself from this pose (it refused a run of them); on the
                    # floor (a touchdown's impact, the motors' stop) that is expected, as for the KF's
                    # re-initialisation below: said at INFO there, a warning in the air
                    self.counters.estimator_resets += 1
                    touchdown = pose.position[2] - self.start_height_m < TOUCHDOWN_LOG_HEIGHT_M
                    self._log.warn("kf_reset", f"{self.name}: {st.kind} restarted from mocap (it refused "
                                   "poses continuous with the track)",
                                   level=logging.INFO if touchdown else logging.WARNING)
                    self._gated_in_row = 0
                elif verdict == LATE:
                    self.counters.poses_late_for_kf += 1
            else:
                st.advance(t, (roll, pitch, thrust, self._yaw_rate))   # no pose: dead-reckon
        if not self.updates:
            self.snapshot = None
            return None
        s = st.snapshot(t)
        if not s.healthy and s.restartable and pose is not None \
                and t - pose.t <= self.mocap_timeout_s:
            # the estimator refuses fresh, plausible mocap (a bump the KF's model (5.2) cannot
            # explain, a gap): restart it from the pose; only one that keeps failing is unhealthy
            self._resets = [r for r in self._resets if t - r < KF_RESET_WINDOW_S] + [t]
            self.counters.estimator_resets += 1
            touchdown = pose.position[2] - self.start_height_m < TOUCHDOWN_LOG_HEIGHT_M
            self._log.warn(
                "kf_reset",
                f"{self.name}: {self.filter_name} re-initialised from mocap ({s.reason})",
                level=logging.INFO if touchdown else logging.WARNING,
            )
            st.initialize(t, pose.position, pose.quaternion, self.pose_yaw(), self._last_velocity)
            self._gated_in_row = 0
            s = st.snapshot(t)
        self.snapshot = s          # this tick's snapshot, for the health check and the planner
        if not s.healthy:
            if not s.restartable and state is FlightState.CONNECTED:
                self._log.warn("estimator_not_ready", f"{self.name}: {self.filter_name} not ready: "
                               f"{s.reason}")
            return None
        self._last_velocity = s.velocity
        dt = t - s.time
        if dt > 0.0:
            # the estimate is at the last pose's time: brought forward to the tick at its velocity
            p, v = s.position, s.velocity
            return (p[0] + v[0] * dt, p[1] + v[1] * dt, p[2] + v[2] * dt), v
        return s.position, s.velocity

    def health(self, t: float) -> tuple[bool, bool]:
        """(ready, healthy) at ``t`` [s] for the flight state machine: healthy while this tick's
        estimate is and the restarts within ``KF_RESET_WINDOW_S`` are at most ``KF_MAX_RESETS`` (or
        the filter has not started), ready once healthy and :attr:`converged`."""
        s = self.snapshot
        healthy = (
            s is not None
            and s.healthy
            and len([r for r in self._resets if t - r < KF_RESET_WINDOW_S]) <= KF_MAX_RESETS
        )
        return healthy and self.converged, healthy or self.updates == 0

    def restart_at_pose(self, t: float, velocity: Sequence[float]) -> None:
        """Restart the filter at ``t`` [s] from the newest pose at ``velocity`` [m/s] (back from a radio
        silence); counted, not towards ``KF_MAX_RESETS``."""
        pose = self.pose
        assert pose is not None
        self.filter.initialize(t, pose.position, pose.quaternion, self.pose_yaw(), velocity)
        self.counters.estimator_resets += 1

    def _restart_from_mocap(self, why: str) -> None:
        """Re-initialise the filter at the newest pose with mocap's velocity.

        Counted and logged, but not towards ``KF_MAX_RESETS``: the estimate restarts from a fresh,
        continuous track, and declaring it unhealthy would trade it for a blind descent (measured: a
        drone at full thrust, sinking, was switched to the descent's lower thrust and hit the floor at
        1.7 m/s)."""
        self.counters.estimator_resets += 1
        self._log.warn("kf_reset", f"{self.name}: {self.filter_name} re-initialised from mocap ({why})")
        pose = self.pose
        assert pose is not None
        self.filter.initialize(pose.t, pose.position, pose.quaternion, self.pose_yaw(),
                               self.mocap_velocity())
        self._gated_in_row = 0

    # ------------------------------------------------------------------------------------ mocap
    def fresh_pose(self, t: float) -> bool:
        """The estimate at ``t`` [s] rests on a pose, not on dead reckoning (one at most
        ``KF_DEAD_RECKON_AFTER_S`` old)."""
        pose = self.pose
        return not (pose is None or t - pose.t > KF_DEAD_RECKON_AFTER_S)

    def mocap_velocity(self) -> Vec3:
        """The velocity [m/s] between the last two poses (0 if they are not 5-100 ms apart)."""
        a, b = self._previous_pose, self.pose
        if a is None or b is None or not 0.005 <= b.t - a.t <= 0.1:
            return (0.0, 0.0, 0.0)
        dt = b.t - a.t
        return tuple((b.position[i] - a.position[i]) / dt for i in range(3))  # type: ignore[return-value]

    def pose_yaw(self) -> float:
        """Yaw [rad] of the newest pose (there must be one), computed once per pose (the filter and
        the command both use it)."""
        if self._yaw_pose is not self.pose:
            self._yaw_pose = self.pose
            assert self.pose is not None
            self._yaw = yaw_of_unit(self.pose.quaternion)
        return self._yaw

    def heading(self) -> float:
        """The drone's yaw now [rad]: the newest pose's (0 before the first)."""
        return self.pose_yaw() if self.pose is not None else 0.0
