"""The failsafe descent: with mocap lost in flight the drone comes down level, blind, at
``safety.descent_speed_mps``, after a blind sidestep when something is below it.

The flight state machine (groundstation/core/flight_state.py) decides when the descent begins and
ends; this stage flies it:

* :meth:`FailsafeDescent.begin` (the transition to ``descent``): the attitude trim (the KF's drift,
  SPEC §4.3: a truly level attitude is φ_r − φ̂_b), the vertical speed it starts with, and the blind
  sidestep (planning/scene/blind_sidestep.py) away from the obstacles and the other drones below.
* :meth:`FailsafeDescent.setpoint` per tick: the sidestep, tilted at the learned hover thrust
  (groundstation/core/hover_thrust.py), then level. With IMU telemetry the thrust is a PI loop on
  the sink rate the accelerometer and mocap give (groundstation/core/blind_descent.py
  :class:`~groundstation.core.blind_descent.SinkRateLoop` on
  :class:`~groundstation.core.blind_descent.VerticalImu`), its reference going from the speed the
  descent starts with to 0 in the sidestep, then to −v_d, at ``DESCENT_ACCEL_MPS2``. Without: open
  loop, ``(1 − a_d/g) T̂_h`` for (v_d + v_z0)/a_d seconds, then ``DESCENT_HOLD_FRACTION`` × T̂_h.
* :meth:`FailsafeDescent.floor_reason`: whether the integrated height says the drone is down.

Units SI, world frame z up; roll and pitch commands in degrees as cflib sends them.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np

from groundstation.control.position.command_conversion import thrust_vector_to_attitude_command
from groundstation.control.vehicle.params import GRAVITY
from groundstation.core.blind_descent import (
    FLOOR_MARGIN_M,
    SPIKE_HEIGHT_M,
    SinkRateLoop,
    VerticalImu,
    reference_step,
)
from groundstation.core.estimation_stage import Estimate, EstimateSnapshot, Vec3
from groundstation.core.hover_thrust import HoverThrust
from groundstation.core.pipeline_inputs import PoseSample
from groundstation.drivers.crazyradio.messages import RpytSetpoint
from groundstation.drivers.rate_limited_log import RateLimitedLog
from groundstation.planning.scene.agent_board import AgentBoard
from groundstation.planning.scene.blind_sidestep import SIDESTEP_TILT_DEG, Sidestep, plan_sidestep
from groundstation.planning.scene.obstacles import Ellipsoid, self_radius

DESCENT_ACCEL_MPS2 = 0.8
"""The blind descent's acceleration [m/s²] from the speed it starts with to the descent speed."""
DESCENT_HOLD_FRACTION = 0.97
"""Without IMU telemetry only: the open-loop descent's thrust, this fraction of the learned hover
thrust, once at the descent speed (with the IMU the sink rate is a closed loop)."""
MAX_TRIM_DEG = 3.0
"""The largest attitude drift [deg] the blind descent takes off (a wrong estimate cannot tilt it far)."""
SIDESTEP_POSE_AGE_S = 1.0
"""With no estimate, a pose this recent [s] still says where a sidestep starts."""
AGENT_SIDESTEP_RADIUS_M = 0.45
"""Another drone, for the sidestep: its size, the downwash round it and its planner's room [m]
(measured: with 0.3 the two drones of ``bench faults``' stacked case touched)."""

ToldCommand = tuple[float, float, float]
"""(roll [rad], pitch [rad], thrust [N, physical]): what the estimator's model is told was sent."""


def attitude_trim(snapshot: EstimateSnapshot | None, converged: bool) -> tuple[float, float]:
    """The KF's attitude drift (φ̂_b, θ̂_b) [deg], clamped to ``MAX_TRIM_DEG``: what a truly level
    attitude needs on top of the command (SPEC §4.3: send φ_r − φ̂_b). (0, 0) from a filter that
    has not ``converged``, and with the ESEKF (which estimates no drift of the onboard estimator)."""
    s = snapshot
    if s is None or not converged:
        return (0.0, 0.0)
    b = s.attitude_drift
    if b is None or not (math.isfinite(b[0]) and math.isfinite(b[1])):
        return (0.0, 0.0)
    lim = MAX_TRIM_DEG
    return (min(max(math.degrees(b[0]), -lim), lim), min(max(math.degrees(b[1]), -lim), lim))


class FailsafeDescent:
    """The blind descent and its sidestep for one drone (module docstring).

    ``descent_speed_mps``: v_d [m/s] (``safety.descent_speed_mps``); ``max_tilt_deg``: the tilt limit of
    every command [deg] (``safety.max_tilt_deg``); ``hover_thrust``: the learned hover thrust and the thrust
    map the commands go through; ``floor_height_m``: the height [m] the sidestep
    keeps its distance above (the configured start); ``fence_lo``, ``fence_hi`` [m]: the geofence
    the sidestep stays inside; ``board``: where the other drones are; ``log``: the pipeline's
    rate-limited log."""

    def __init__(self, name: str, mass_kg: float, descent_speed_mps: float, max_tilt_deg: float,
                 hover_thrust: HoverThrust, board: AgentBoard, floor_height_m: float,
                 fence_lo: np.ndarray, fence_hi: np.ndarray, log: RateLimitedLog) -> None:
        self.name = name
        self.mass_kg = mass_kg
        self.descent_speed_mps = descent_speed_mps
        self.max_tilt_deg = max_tilt_deg
        self.hover_thrust = hover_thrust
        self.board = board
        self.floor_height_m = floor_height_m
        self.fence_lo, self.fence_hi = fence_lo, fence_hi
        self._log = log
        self.vertical = VerticalImu()
        """Height and vertical speed from the accelerometer, corrected by mocap: the descent's
        measurement (groundstation/core/blind_descent.py)."""
        self.sink_loop = SinkRateLoop()
        self.t0 = 0.0
        """When the level descent begins [s] (after a sidestep, if there is one)."""
        self.began = 0.0
        """When this blind descent began [s] (its sidestep, if any, included)."""
        self.vz0 = 0.0
        """The estimate's vertical speed when the blind descent began [m/s, up], within ±1."""
        self.sidestep: Sidestep | None = None
        self.trim_deg = (0.0, 0.0)
        """The attitude trim (φ̂_b, θ̂_b) [deg] taken off every command of this descent."""
        self.v_ref = 0.0
        """The reference vertical speed [m/s, up]: from the speed it starts with to 0 (sidestep), then
        to −v_d, at ``DESCENT_ACCEL_MPS2``."""
        self._ref_t: float | None = None

    # ------------------------------------------------------------------------------------ inputs
    def on_pose(self, pose: PoseSample) -> None:
        """A mocap pose the estimation stage accepted (it corrects the vertical filter)."""
        self.vertical.on_pose(pose.t, pose.position[2], pose.quaternion)

    def on_imu(self, t: float, gyro_rad_s: Vec3, accel_mps2: Vec3) -> None:
        """A checked IMU sample: body rate [rad/s], specific force [m/s²], body frame."""
        self.vertical.on_imu(t, gyro_rad_s, accel_mps2)

    # ------------------------------------------------------------------------------------ the descent
    def begin(self, t: float, est: Estimate | None, pose: PoseSample | None, trim_deg: tuple[float, float],
              obstacles: Sequence[Ellipsoid]) -> Sidestep | None:
        """The descent begins at ``t`` [s] from the estimate ``est`` (None: none) or, without one, the
        newest ``pose`` when it is at most ``SIDESTEP_POSE_AGE_S`` old; returns the blind sidestep when
        there is one (the state machine's descent is longer by its duration)."""
        self.t0 = t
        self.sidestep = None
        self.trim_deg = trim_deg
        # the vertical speed it starts with (a dropout in the climb: +0.39 m/s): the acceleration
        # phase first takes that off, then accelerates down to v_d
        self.vz0 = min(max(float(est[1][2]), -1.0), 1.0) if est else 0.0
        # the closed loop starts from the speed the accelerometer and mocap say (not the KF's,
        # which rests on the thrust model), and from nothing integrated
        self.sink_loop.reset()
        self.began = t
        self._ref_t = t
        vz = self.vertical.velocity(t) if self.vertical.usable(t) else self.vz0
        self.v_ref = min(max(vz, -1.0), 1.0)
        where = tuple(np.asarray(est[0])) if est else None
        if where is None and pose is not None and t - pose.t <= SIDESTEP_POSE_AGE_S:
            where = pose.position
        if where is not None:
            # the other drones too, as spheres where the board last saw them: one below would be
            # landed on (its planner then sees this one come down beside it, not onto it)
            others = tuple(Ellipsoid(a.position, (AGENT_SIDESTEP_RADIUS_M,) * 3)
                           for a in self.board.agents(t, exclude=self.name))
            self.sidestep = plan_sidestep(
                where, tuple(obstacles) + others, self.floor_height_m, self.fence_lo, self.fence_hi,
                self_radius(), min(SIDESTEP_TILT_DEG, self.max_tilt_deg))
        if self.sidestep is not None:
            side = self.sidestep
            self.t0 = t + side.duration_s
            self._log.warn("sidestep", f"{self.name}: an obstacle or a drone below: blind sidestep of "
                           f"{side.distance_m:.2f} m towards ({side.direction[0]:+.2f}, "
                           f"{side.direction[1]:+.2f}) before the descent", level=logging.WARNING)
        return self.sidestep

    def setpoint(self, t: float, yaw_rad: float,
                 battery_v: float | None) -> tuple[RpytSetpoint, ToldCommand]:
        """The command at ``t`` [s] (module docstring) and what it asks of the drone, for the
        estimator's model; ``yaw_rad``: the drone's heading (the sidestep's tilt is in the world
        frame), ``battery_v`` [V] for the thrust map (None: not known)."""
        side = self.sidestep
        closed = self.closed_loop(t)
        sidestepping = side is not None and t < self.t0
        fz = 1.0
        if closed:
            target = 0.0 if sidestepping else -self.descent_speed_mps
            dt = t - self._ref_t if self._ref_t is not None else 0.0
            self._ref_t = t
            self.v_ref, a_ff = reference_step(self.v_ref, target, DESCENT_ACCEL_MPS2, dt)
            fz = self.sink_loop.factor(t, self.v_ref, a_ff, self.vertical.velocity(t))
        if sidestepping:
            # the blind sidestep first (planning/scene/blind_sidestep.py): tilted, height kept
            ax, ay = side.acceleration(t - (self.t0 - side.duration_s))
            m = self.mass_kg
            yaw = yaw_rad
            # the tilted thrust whose vertical part is the learned hover thrust (height kept), times
            # the sink-rate loop's factor with the IMU (its reference: no vertical speed)
            k = self.hover_thrust.thrust_n / (m * GRAVITY)
            cmd = thrust_vector_to_attitude_command(
                (k * m * ax, k * m * ay, k * fz * m * GRAVITY), yaw, yaw, self.hover_thrust.thrust_map,
                battery_voltage=battery_v, max_tilt_deg=self.max_tilt_deg)
            roll, pitch = self.trimmed(cmd.roll_deg, cmd.pitch_deg)
            # the estimator is told what is sent: the KF's drift states add the rest (true = sent + drift)
            told = (math.radians(roll), math.radians(pitch),
                    m * math.sqrt(ax * ax + ay * ay + (fz * GRAVITY) ** 2))
            return RpytSetpoint(roll, pitch, 0.0, int(cmd.thrust)), told
        if closed:
            factor = fz
        else:
            v_d = self.descent_speed_mps
            accel_time = max(v_d + self.vz0, 0.0) / DESCENT_ACCEL_MPS2
            factor = 1.0 - DESCENT_ACCEL_MPS2 / GRAVITY if t - self.t0 < accel_time \
                else DESCENT_HOLD_FRACTION
        roll, pitch = self.trimmed(0.0, 0.0)
        told = (math.radians(roll), math.radians(pitch), factor * self.mass_kg * GRAVITY)
        return RpytSetpoint(roll, pitch, 0.0, self.hover_thrust.command(factor, battery_v)), told

    def closed_loop(self, t: float) -> bool:
        """The sink rate is a closed loop on the IMU at ``t``: the vertical filter is usable (IMU
        samples arriving, none missing since mocap last corrected it)."""
        return self.vertical.usable(t)

    def floor_reason(self, t: float, floor_z: float) -> str:
        """Why the descent is on the floor at ``t`` ("" while it is not, or cannot tell): the integrated
        height ``FLOOR_MARGIN_M`` below the floor at ``floor_z`` [m], or the touchdown spike near it."""
        if not self.closed_loop(t) or t < self.t0:
            return ""
        above = self.vertical.height(t) - floor_z
        if above <= -FLOOR_MARGIN_M:
            return f"the integrated height {FLOOR_MARGIN_M:g} m below the floor"
        spike = self.vertical.spike_t
        if spike is not None and spike >= self.began and above < SPIKE_HEIGHT_M:
            return f"touchdown at {above:+.2f} m by the integrated height"
        return ""

    def trimmed(self, roll_deg: float, pitch_deg: float) -> tuple[float, float]:
        """A blind command [deg] with the descent's trim taken off, within ``safety.max_tilt_deg``."""
        lim = self.max_tilt_deg
        trim = self.trim_deg
        return (min(max(roll_deg - trim[0], -lim), lim) + 0.0,
                min(max(pitch_deg - trim[1], -lim), lim) + 0.0)
