"""Rotor-lag compensation of the collective thrust: a lead filter between the position SMC and the
thrust map (an addition to the thesis, whose controllers neglect the rotor dynamics). Opt-in, per
drone: ``[[drones]] rotor_lag_s`` (0, the default, passes the thrust through).

The Crazyflie's brushed rotors reach a new speed with a lag of about 50-140 ms (SPEC §1.6 [D]:
Bitcraze's 180 ms large step, rotorpy's ``tau_m`` 0.072 s, drone-models' 108-136 ms), and worn
motors are slower. With the station's height gains (``PositionSmcGains.station()``) the loop keeps
its margin up to about 100 ms rotors with the delays of a real link (measured in lockstep with the
mocap frame's 4-12 ms age and 5-15 ms of radio latency: helix 1.1-1.4 cm); at 120-140 ms it
limit-cycles (0.28-0.67 m RMSE and a geofence cut-off). The lead cancels the rotor's pole with the
drone's own lag and puts a faster one in its place:

    T_cmd(s) / T(s) = (τ_r s + 1) / (τ_f s + 1)

with τ_r the rotor lag [s] and τ_f = :data:`LEAD_FILTER_S`; the boost ``T_cmd − T`` is limited to
``max_boost_n``. With τ_r = 70 ms, plants of 50-140 ms fly the helix within 1.2 cm under 15 ms of
radio latency and a battery held at 3.9 V. The price: the high-frequency gain τ_r / τ_f (2.3)
doubles the thrust command's noise with the position KF (tick-to-tick 1220 → 2720 of 65535 at
0.5 mm mocap noise; the ESEKF's is 53), and a 1 s radio silence during take-off leaves the drone
holding a led command: in 2 of 5 seeds it climbed far enough to fail the fault campaign's hold
bound (0 of 5 without the lead). Hence opt-in, for slow rotors.

Discretised with the filter state advanced exactly over the control period (ZOH):
``x ← x + (1 − e^(−dt/τ_f))(T − x)``, ``T_cmd = T + (τ_r − τ_f)/τ_f · (T − x)``; at steady
state ``T_cmd = T``.
"""

from __future__ import annotations

import math

LEAD_FILTER_S = 0.03
"""τ_f [s]: the pole the lead leaves in place of the rotor's (its high-frequency gain τ_r / τ_f)."""

MAX_ROTOR_LAG_S = 0.5
"""The largest rotor lag accepted [s] (published Crazyflie figures are 50-140 ms)."""


class RotorLagLead:
    """The lead filter of one drone's collective thrust (module docstring); ``rotor_lag_s`` 0 (or
    at most :data:`LEAD_FILTER_S`) passes the thrust through unchanged."""

    def __init__(self, rotor_lag_s: float, dt: float, max_boost_n: float,
                 filter_s: float = LEAD_FILTER_S) -> None:
        for name, value, low in (("rotor_lag_s", rotor_lag_s, 0.0), ("dt", dt, 1e-6),
                                 ("max_boost_n", max_boost_n, 0.0), ("filter_s", filter_s, 1e-4)):
            if not isinstance(value, int | float) or not math.isfinite(value) or value < low:
                raise ValueError(f"RotorLagLead: {name} must be a finite number >= {low}, got {value!r}")
        if rotor_lag_s > MAX_ROTOR_LAG_S:
            raise ValueError(f"RotorLagLead: rotor_lag_s {rotor_lag_s} s is not a Crazyflie's "
                             f"(at most {MAX_ROTOR_LAG_S} s)")
        self.rotor_lag_s = float(rotor_lag_s)
        self.filter_s = float(filter_s)
        self._gain = max(0.0, (self.rotor_lag_s - self.filter_s) / self.filter_s)
        self.dt = float(dt)
        self.max_boost_n = float(max_boost_n)
        self._alpha = 1.0 - math.exp(-dt / self.filter_s)
        self._filtered: float | None = None
        self._last_t: float | None = None

    @property
    def active(self) -> bool:
        return self._gain > 0.0

    def reset(self) -> None:
        """Forget the past: the next thrust starts the filter at rest (after a fallback or on the
        ground, so a take-off begins without a stored difference)."""
        self._filtered = None
        self._last_t = None

    def step(self, t: float, thrust_n: float) -> float:
        """The compensated thrust [N] for the control tick at ``t`` [s] and its ``thrust_n`` [N]
        (>= 0; the caller clips the result to its thrust limits). A tick that does not follow the
        last one (a gap of more than 1.5 control periods: the link was lost, the drone was on a
        fallback or on the ground) starts the filter afresh, so an old thrust is never led against."""
        last, self._last_t = self._last_t, t
        if (self._filtered is None or not math.isfinite(self._filtered) or last is None
                or not 0.0 < t - last <= 1.5 * self.dt):
            self._filtered = thrust_n
        self._filtered += self._alpha * (thrust_n - self._filtered)
        boost = self._gain * (thrust_n - self._filtered)
        limit = self.max_boost_n
        return thrust_n + (limit if boost > limit else -limit if boost < -limit else boost)
