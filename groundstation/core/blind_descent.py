"""The blind descent's vertical loop: sink rate and height from the onboard accelerometer.

With mocap lost in flight the drone comes down level (groundstation/core/failsafe_descent.py). An
open-loop thrust, a fraction of the hover thrust learned in flight (T̂_h), is not good enough: on the
simulated plant with 70 ms rotors T̂_h is off the truly holding thrust by +0.6..+1.6 % (a concave
command → thrust map under a rippling SMC command), and with linear air drag the sink rate moves by
about 0.2 m/s per 1 % of thrust, so no fixed fraction keeps every firmware build and battery between
"never climbs" and "never drops", and a timer cuts the motors in mid-air (measured: ``bench faults``'
``mocap_dropout_to_end@takeoff`` hit the floor at 2.0 m/s open loop).

Every Crazyflie streams its IMU (100 Hz log block, SI at the driver, body frame x forward, y left,
z up, specific force). Two pieces:

* :class:`VerticalImu`: a third-order complementary filter on world z, state (z, v_z, b) with
  ``ż = v_z``, ``v̇_z = a_m − b``, ``a_m = (R(q) f_b)_z − g`` the accelerometer's world-z specific force
  less gravity and b its bias, corrected by every mocap height (innovation e = z_m − ẑ, gains
  ``(3p, 3p², p³)``: a triple pole at ``−p``, ``FILTER_POLE_RAD_S``). On the floor before the take-off
  (true acceleration zero) it calibrates b from rest; in flight it keeps learning it against mocap.
  It reads neither the KF nor the thrust model, so a payload, a sagging battery or a wrong map do not
  bias it. Without mocap it dead-reckons: v_z from the bias-corrected accelerometer, z from v_z.
  The attitude R(q) is the newest pose's quaternion propagated by the gyro between poses (and
  through the dropout): the blind sidestep tilts the drone by up to ``SIDESTEP_TILT_DEG`` after the
  last pose, and the frozen pose would read cos(10°) = 1.5 % of g (0.15 m/s²) as a vertical
  acceleration; the firmware removes the gyro's bias at boot (what is left, ~0.05 °/s, tilts the
  propagated attitude by a quarter degree in 5 s: 1e-5 of g).
* :class:`SinkRateLoop`: a PI loop on the sink rate, ``T = T̂_h (1 + (a_ff + k_v e + k_i ∫e)/g)``,
  ``e = v_ref − v̂_z``, clamped to ``THRUST_BAND`` × T̂_h (with conditional integration, no wind-up): the
  learned hover thrust is only the loop's feedforward, so its error is taken out by the integral.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from groundstation.control.math.quaternion import integrate_body_rate_unit, world_z_of_unit
from groundstation.control.vehicle.params import GRAVITY

FILTER_POLE_RAD_S = 2.0
"""The complementary filter's triple pole [rad/s]: the bias settles in a few seconds (a hover is
long enough), mocap's 0.5 mm noise gives ~1 mm/s on v_z."""
MAX_IMU_GAP_S = 0.1
"""IMU samples further apart than this [s] (packet loss, a radio silence): the dead-reckoned v_z
missed that motion; the filter is not usable blind until mocap has corrected it again."""
MIN_CONVERGED_S = 1.0
"""The filter is trusted blind only this long [s] after it started on mocap (a few time constants
of its faster poles; the take-off's time on the floor and its climb give more)."""
RESTART_INNOVATION_M = 0.2
"""A mocap height this far [m] off the filter's is a new track (a jump the pipeline's gate accepted,
mocap back after a long gap): the filter restarts at it, keeping its bias."""
TOUCHDOWN_SPIKE_MPS2 = 4.0
"""A bias-corrected vertical acceleration above this [m/s²] is the floor's reaction: the descent's
thrust is at most ``THRUST_BAND[1]`` of hover (+0.6 m/s²), ground effect is smooth, so only a contact
gives it (a real touchdown stops the drone in milliseconds; a 100 Hz sample can miss it, hence the
integrated height as well)."""
SPIKE_HEIGHT_M = 0.3
"""... counted only within this height [m] of the floor by the integrated height."""
FLOOR_MARGIN_M = 0.1
"""The descent ends once the integrated height is this far [m] below the floor: a dead-reckoned
height a few centimetres ahead of the truth must not cut the motors above it (measured on the
simulated plant: within ±3 cm on a 0.7 m descent); on the floor the loop's thrust is below the
weight, so the extra third of a second there costs nothing."""
SINK_KP = 4.0
"""Proportional gain of the sink-rate loop [1/s]: crossover ~4 rad/s, well below the 70 ms rotors'
14 rad/s (the rate loop and the rotors add ~20° of lag there)."""
SINK_KI = 5.0
"""Integral gain [1/s²]: closed-loop poles of s² + k_v s + k_i (2 ± 1i rad/s, damping 0.89); a
hover thrust 5 % off is taken out within about 1.5 s."""
THRUST_BAND = (0.85, 1.06)
"""The descent's thrust stays within these multiples of the learned hover thrust: at most 1.5 m/s²
down, and at most 0.6 m/s² up, whatever the loop asks (a dead-reckoned v_z gone wrong cannot climb the
drone far); 1.06 still holds a hover thrust learned 5 % too low at the descent speed (1.034 needed:
1.05 less the air drag's 1.5 % at 0.3 m/s)."""


class VerticalImu:
    """Height and vertical speed from the accelerometer, corrected by mocap (module docstring).

    Inputs on the pipeline's clock [s]: :meth:`on_imu` (body rate [rad/s], specific force [m/s²]),
    :meth:`on_pose` (mocap height [m, world z up] and quaternion). Read :meth:`usable`,
    :meth:`velocity` and :meth:`height` at a tick's time."""

    def __init__(self, pole_rad_s: float = FILTER_POLE_RAD_S) -> None:
        p = float(pole_rad_s)
        self._l1, self._l2, self._l3 = 3.0 * p, 3.0 * p * p, p ** 3
        self.z = 0.0
        self.v = 0.0
        self.bias = 0.0
        """The accelerometer's world-z bias b [m/s²]."""
        self._t: float | None = None
        """The time of (z, v) [s]; None before the first pose."""
        self._started_t = 0.0
        self._accel = 0.0
        """The last bias-corrected vertical acceleration [m/s²], held until the next sample."""
        self._last_raw: float | None = None
        self._q: tuple[float, float, float, float] | None = None
        self._q_t = 0.0
        self._last_imu_t: float | None = None
        self._last_pose_t: float | None = None
        self._gap = False
        """IMU samples went missing since the last mocap correction: not usable blind."""
        self.spike_t: float | None = None
        """When the last touchdown spike was seen [s] (None: never)."""
        self.samples = 0
        self._bias_from_rest = False
        """Started without a sample: the first one after the start gives the bias (at rest)."""

    # ----------------------------------------------------------------------------- inputs
    def on_imu(self, t: float, gyro: Sequence[float], accel: Sequence[float]) -> None:
        if self._last_imu_t is not None:
            if t <= self._last_imu_t:
                return
            if t - self._last_imu_t > MAX_IMU_GAP_S:
                self._gap = True
        self._last_imu_t = t
        if self._q is None:
            return       # no attitude yet: nothing to project the specific force with
        if t > self._q_t:
            self._q = integrate_body_rate_unit(self._q, gyro, t - self._q_t)
            self._q_t = t
        raw = world_z_of_unit(self._q, accel) - GRAVITY
        self._last_raw = raw
        self.samples += 1
        if self._t is None:
            return
        if self._bias_from_rest:
            self._bias_from_rest = False
            self.bias = raw
        self._advance(t)
        self._accel = raw - self.bias
        if self._accel > TOUCHDOWN_SPIKE_MPS2:
            self.spike_t = t

    def on_pose(self, t: float, z: float, quaternion: Sequence[float]) -> None:
        self._q = tuple(float(c) for c in quaternion)   # type: ignore[assignment]
        self._q_t = t
        if self._t is None:
            # started at rest on the floor (the station connects to a drone standing there): the
            # first sample's acceleration is its bias
            self._restart(t, z, 0.0, self._last_raw if self._last_raw is not None else 0.0)
            self._bias_from_rest = self._last_raw is None
            return
        if t > self._t:
            self._advance(t)
        e = z - self.z
        if abs(e) > RESTART_INNOVATION_M:
            self._restart(t, z, self.v, self.bias)
            return
        dt = min(max(t - (self._last_pose_t if self._last_pose_t is not None else t), 0.001), 0.05)
        self.z += self._l1 * dt * e
        self.v += self._l2 * dt * e
        self.bias -= self._l3 * dt * e
        self._last_pose_t = t
        self._gap = False

    def _restart(self, t: float, z: float, v: float, bias: float) -> None:
        self._t, self.z, self.v, self.bias = t, float(z), float(v), float(bias)
        self._accel = 0.0
        self._started_t = t
        self._last_pose_t = t
        self._gap = False

    def _advance(self, t: float) -> None:
        """(z, v) brought to ``t`` at the held acceleration."""
        assert self._t is not None
        dt = t - self._t
        if dt <= 0.0:
            return
        self.z += self.v * dt + 0.5 * self._accel * dt * dt
        self.v += self._accel * dt
        self._t = t

    # ----------------------------------------------------------------------------- outputs
    def usable(self, t: float) -> bool:
        """Trusted to fly blind on at ``t``: started on mocap ``MIN_CONVERGED_S`` ago, the IMU samples
        arriving (none older than ``MAX_IMU_GAP_S``) and none missing since mocap last corrected it."""
        return (self._t is not None and not self._gap and self._last_imu_t is not None
                and t - self._last_imu_t <= MAX_IMU_GAP_S and t - self._started_t >= MIN_CONVERGED_S
                and math.isfinite(self.z) and math.isfinite(self.v) and math.isfinite(self.bias))

    def velocity(self, t: float) -> float:
        """v̂_z at ``t`` [m/s, up]: the state held at its acceleration for at most ``MAX_IMU_GAP_S``."""
        if self._t is None:
            return 0.0
        return self.v + self._accel * min(max(t - self._t, 0.0), MAX_IMU_GAP_S)

    def height(self, t: float) -> float:
        """ẑ at ``t`` [m, world z]."""
        if self._t is None:
            return 0.0
        dt = min(max(t - self._t, 0.0), MAX_IMU_GAP_S)
        return self.z + self.v * dt + 0.5 * self._accel * dt * dt


@dataclass(frozen=True)
class SinkLoopGains:
    kp: float = SINK_KP
    ki: float = SINK_KI
    band: tuple[float, float] = THRUST_BAND


class SinkRateLoop:
    """PI on the vertical speed; its output is a multiple of the learned hover thrust (module
    docstring). :meth:`reset` at the start of each blind descent."""

    def __init__(self, gains: SinkLoopGains = SinkLoopGains()) -> None:
        self.gains = gains
        self.integral = 0.0
        """∫ e dt [m/s · s]."""
        self._t: float | None = None

    def reset(self) -> None:
        self.integral, self._t = 0.0, None

    def factor(self, t: float, v_ref: float, a_ff: float, v_hat: float) -> float:
        """T / T̂_h for the reference vertical speed ``v_ref`` [m/s, up] with its acceleration ``a_ff``
        [m/s²] as feedforward and the measured ``v_hat``, within the band."""
        g = self.gains
        e = v_ref - v_hat
        dt = 0.0 if self._t is None else min(max(t - self._t, 0.0), 0.05)
        self._t = t
        lo, hi = g.band
        raw = 1.0 + (a_ff + g.kp * e + g.ki * (self.integral + e * dt)) / GRAVITY
        # integrate only where it does not wind up against the band
        if lo < raw < hi or (raw >= hi and e < 0.0) or (raw <= lo and e > 0.0):
            self.integral += e * dt
        f = 1.0 + (a_ff + g.kp * e + g.ki * self.integral) / GRAVITY
        return min(max(f, lo), hi)


def reference_step(v_ref: float, target: float, accel: float, dt: float) -> tuple[float, float]:
    """The descent's reference speed one step on: towards ``target`` [m/s] at ``accel`` [m/s²];
    returns (v_ref, its acceleration over the step)."""
    step = min(max(target - v_ref, -accel * dt), accel * dt)
    return v_ref + step, (step / dt if dt > 0.0 else 0.0)
