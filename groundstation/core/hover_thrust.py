"""The hover thrust T̂_h, learned in flight from the position SMC, and the open-loop commands made of it.

T̂_h [N, in the thrust map's units] is the command that carries the drone. Every open-loop thrust
is a fraction of it sent through the map at the current battery voltage (``command_for_thrust(f·T̂_h,
V)``): the blind descent and its sidestep (groundstation/core/failsafe_descent.py), the safe
command, the SMC's fallback; the position KF is told the force the SMC's command gives as
m̄ g T/T̂_h (groundstation/core/estimation_stage.py). Being in the map's own newtons, the map's gain
error (a payload, the release build's CF2.1+ curve on another airframe, the (5.1) fit's 60000/255
scaling) cancels; the battery is then accounted for where the build needs it: by the firmware on
``release``, by the map's ``(V_nominal/V)²`` on ``uncompensated`` (groundstation/station/firmware_build.py).

How it is learned: :meth:`HoverThrust.learn`. Kept from flight to flight (the airframe, payload and
map stay).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from groundstation.control.position.position_smc import PositionSmcOutput
from groundstation.control.vehicle.params import GRAVITY
from groundstation.control.vehicle.thrust_map import ThrustMap
from groundstation.drivers.crazyradio.messages import MAX_THRUST_COMMAND

HOVER_LEARN_TAU_S = 0.5
"""Time constant [s] of the low-pass that learns the hover thrust from the position SMC in flight:
the SMC's boundary layer settles in ε/β = 0.05 s (Table 3.1 z), so 0.5 s averages its chatter and
the mocap noise and still learns within a take-off."""
HOVER_LEARN_MIN_HEIGHT_M = 0.15
"""Learned only this high above the start [m]: on the floor its reaction, and near it the ground
effect, carry part of the weight."""
HOVER_THRUST_BOUNDS = (0.5, 2.0)
"""The learned hover thrust is kept within these multiples of the nominal m̄ g: the SMC's mass box
(×1..1.8, control/position/position_smc.py UncertaintyBounds) times a map gain error of ±25 % (the release
build's CF2.1+ curve on a CF2.0 hovers at ~0.8 m̄ g of its map), and within the thrust limit (~2 m̄ g)."""


class HoverThrust:
    """The learned hover thrust of one drone (module docstring).

    ``mass_kg``: the nominal m̄; ``control_period_s``: the period :meth:`learn` is called at [s];
    ``start_height_m``: the height [m, world z] the drone takes off from."""

    def __init__(self, mass_kg: float, control_period_s: float, start_height_m: float,
                 thrust_map: ThrustMap) -> None:
        self.mass_kg = mass_kg
        self.dt = control_period_s
        self.start_height_m = start_height_m
        self.thrust_map = thrust_map
        self.thrust_z_mean = mass_kg * GRAVITY
        """Low-passed vertical thrust command T̄_z [N, the map's units]: m̄ g until the SMC has flown."""
        self.velocity_z_mean: float | None = None
        """Low-passed vertical velocity v̄_z [m/s] of the estimate, over the same ticks."""
        self.accel_z_mean = 0.0
        """The low-passed vertical acceleration ā_z [m/s²] at the last learning tick."""
        self.learned_s = 0.0
        """Seconds of flight the hover thrust was learned over (0: nothing learned, nominal m̄ g)."""

    @property
    def thrust_n(self) -> float:
        """T̂_h = T̄_z g/(g + ā_z) [N, the map's units] (:meth:`learn`); the nominal m̄ g before anything
        is learned; within ``HOVER_THRUST_BOUNDS`` of m̄ g."""
        w = self.mass_kg * GRAVITY
        lo, hi = HOVER_THRUST_BOUNDS
        h = self.thrust_z_mean * GRAVITY / (GRAVITY + self.accel_z_mean)
        if not math.isfinite(h):
            return w
        return min(max(h, lo * w), hi * w)

    def learn(self, out: PositionSmcOutput, position: Sequence[float], velocity: Sequence[float],
              fresh_pose: bool) -> None:
        """One sample of the hover thrust, from the thrust the position SMC settles on (SPEC §2.5), with
        the estimate's ``position`` [m] and ``velocity`` [m/s] (world, z up); ``fresh_pose``: the
        estimate rests on a pose of this tick (not dead reckoning).

        The SMC's learned state is its steady thrust: with the thrust law (3.54)
        ``T_z = m̄ (g − γ̄₁ v_z + V̇_dz − Λ_p V_ez − Λ_I P_ez + u_pz)`` and the sliding variable (3.49)
        ``s_z = V_ez + Λ_p P_ez + Λ_I P_GI,z``, ``ṡ_z = u_pz + Δ_z`` on the real plant (``u_pz`` alone on
        the nominal one, (3.55)); on the surface the switching input (3.59) takes the value that
        cancels the unmodelled ``Δ_z`` (the equivalent control). The integral ``P_GI,z`` (3.48) is part
        of ``s_z``, but with Table 3.1's ``Λ_I,z = 0.0025`` and ``Λ_p,z = 10`` it takes over with a time
        constant ``Λ_p/Λ_I = 4000 s``: within a flight the offset is held by ``u_pz`` at a small steady
        ``P_ez``. ``u_pz`` cannot be read alone, though: until the hover thrust is learned the KF
        predicts (5.2) with the map's error in its thrust (it is told m̄ g T/T̂_h), so its velocity is
        biased, and ``Λ_p V_ez`` holds part of the offset (measured, when the KF was told the map's
        newtons: 1.2 m/s² of 5.4 with a linear map on raw-PWM firmware).

        So the thrust command itself is read against the acceleration it gives: with the map's gain
        error and the unknown mass as one factor ``κ`` (the drone accelerates at ``κ T_z/m̄ − g``),
        low-passing both sides over ``HOVER_LEARN_TAU_S`` gives ``κ T̄_z/m̄ = g + ā_z``, and the command
        that hovers is ``T̂_h = m̄ g/κ = T̄_z g/(g + ā_z)``; ``ā_z = (v_z − v̄_z)/τ`` is the low-passed
        acceleration (the derivative of the low-passed velocity; a constant velocity bias cancels).
        Learned on ticks with a fresh pose (not dead reckoning), an unlimited command and the drone
        ``HOVER_LEARN_MIN_HEIGHT_M`` up."""
        if out.saturated or not fresh_pose:
            return
        if position[2] - self.start_height_m < HOVER_LEARN_MIN_HEIGHT_M:
            return
        t_z, v_z = float(out.thrust_vector_n[2]), float(velocity[2])
        if not (math.isfinite(t_z) and math.isfinite(v_z)):
            return
        k = min(1.0, self.dt / HOVER_LEARN_TAU_S)
        if self.velocity_z_mean is None:
            self.velocity_z_mean = v_z
        self.thrust_z_mean += (t_z - self.thrust_z_mean) * k
        self.velocity_z_mean += (v_z - self.velocity_z_mean) * k
        self.accel_z_mean = (v_z - self.velocity_z_mean) / HOVER_LEARN_TAU_S
        self.learned_s += self.dt

    def command(self, factor: float, battery_v: float | None) -> int:
        """The thrust command [0, 60000] for ``factor`` × T̂_h through the map at the battery voltage
        ``battery_v`` [V] (None: not known; used by the map only where the build needs it)."""
        thrust = factor * self.thrust_n
        return int(min(max(self.thrust_map.command_for_thrust(thrust, battery_v), 0), MAX_THRUST_COMMAND))
