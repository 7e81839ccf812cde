"""The geofence guard: what keeps a drone inside the walls and ceiling when its plans do not.

The planner's planes (6.27) keep its plans inside the geofence; two guards act past the planner, on
the command u of the (6.1) reference model (planning/reference/reference_model.py):

* the **brake** (:meth:`GeofenceGuard.brake`): where the model, driven by the command for one planner
  period and then braking at the full command, would not stop inside the walls and ceiling (and the
  floor, in mission and hold), that axis brakes now at the full command: a plan that does not keep
  inside (a soft QP trading a plane's slack for an obstacle's, a planner gone wrong) is caught before
  the drone is out, not after;
* the **pull back inside** (:meth:`GeofenceGuard.update_pull`, :meth:`GeofenceGuard.nearest_inside`):
  an estimate outside the geofence (beyond ``GEOFENCE_SLACK_M``) drives the model straight back to
  the reference kept ``FENCE_INSIDE_M`` inside, until the drone is there; after the second such
  pull in a flight the planner is not trusted again until the drone lands.

Brakes in a row count as one spell (:attr:`GeofenceGuard.brake_since`): plans the brake keeps
overruling are no better than a planner braking to hover (the failsafe's fallback clock).

Units SI, world frame z up; times on the pipeline's clock [s].
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np

from groundstation.core.pipeline_outputs import PipelineCounters
from groundstation.drivers.rate_limited_log import RateLimitedLog
from groundstation.planning.reference.reference_model import ReferenceModel, stopping_point
from groundstation.planning.scene.obstacles import self_radius

GEOFENCE_SLACK_M = 0.05
"""The geofence check's allowance [m] for the estimate's noise (a drone on a floor at the lower bound)."""
FENCE_INSIDE_M = 0.1
"""Where a drone is brought back to after a geofence breach: this far inside the walls and ceiling [m];
the pull back inside ends once the estimate is there."""
FENCE_BRAKE_RESET_S = 0.5
"""The fence brake overruling plans on and off counts as one spell until this long [s] passes without."""
FENCE_PULL_PER_S = 1.0
"""Gain [1/s] of the pull back inside the geofence, past the planner: u = V_ref + k (P_inside − P_r)."""
TRUSTED_PULLS = 2
"""Pulls back inside in one flight after which the planner is not trusted again until the drone lands
(it took the drone out, or could not keep it in, twice)."""


class GeofenceGuard:
    """The geofence ``lower``..``upper`` [m] of one drone (module docstring). ``planner_period_s``: the
    planner's T_s [s]; ``response_lambda``: Λ of (6.1) [1/s]; ``max_command_mps``: the command's bound
    u_max [m/s]. Counts into ``counters``, logs through ``log``."""

    def __init__(self, name: str, lower: Sequence[float], upper: Sequence[float], planner_period_s: float,
                 response_lambda: Sequence[float], max_command_mps: float, counters: PipelineCounters,
                 log: RateLimitedLog) -> None:
        self.name = name
        self.lo, self.hi = np.asarray(lower, float), np.asarray(upper, float)
        self._lo_f = tuple(float(x) for x in lower)
        self._hi_f = tuple(float(x) for x in upper)
        r_d = self_radius()
        # the planner's own planes: the drone's sphere inside the walls (6.27)
        self._brake_lo = tuple(x + r_d for x in self._lo_f)
        self._brake_hi = tuple(x - r_d for x in self._hi_f)
        # the health check's bounds as floats, with the slack for the estimate's noise at the walls
        self._inside_lo = tuple(float(x) - GEOFENCE_SLACK_M for x in lower)
        self._inside_hi = tuple(float(x) + GEOFENCE_SLACK_M for x in upper)
        self.planner_period_s = planner_period_s
        self.max_command_mps = max_command_mps
        self._brake_horizon_s = planner_period_s + 1.0 / min(response_lambda)
        """How long a drone moving at its speed can go on before the brake stops it [s] (the reach's
        time in :meth:`brake`: the planner period, then the coast of (6.1))."""
        self.counters = counters
        self._log = log
        self.pulling = False
        """Outside the geofence: the reference model is pulled back inside, past the planner."""
        self.pulls = 0
        """Pulls back inside in this flight."""
        self.brake_since: float | None = None
        """Since when the brake has overruled the plans (until ``FENCE_BRAKE_RESET_S`` without)."""
        self._last_brake_t = -math.inf

    def start_flight(self) -> None:
        """A take-off: no pull, none counted."""
        self.pulls = 0
        self.pulling = False

    # ------------------------------------------------------------------------------------ checks
    def inside(self, p: Sequence[float]) -> bool:
        """``p`` [m] inside the geofence, within ``GEOFENCE_SLACK_M`` (the health check's test)."""
        lo, hi = self._inside_lo, self._inside_hi
        return lo[0] <= p[0] <= hi[0] and lo[1] <= p[1] <= hi[1] and lo[2] <= p[2] <= hi[2]

    def outside_by(self, position: Sequence[float]) -> float:
        """How far [m] ``position`` is outside the geofence on its worst axis (0 inside)."""
        (x, y, z), lo, hi = position, self._lo_f, self._hi_f
        return max(0.0, lo[0] - x, lo[1] - y, lo[2] - z, x - hi[0], y - hi[1], z - hi[2])

    def nearest_inside(self, position: Sequence[float]) -> np.ndarray:
        """The point [m] nearest ``position`` that is ``FENCE_INSIDE_M`` inside the walls and ceiling and
        not below the floor."""
        inside = np.clip(np.asarray(position, float), self.lo + FENCE_INSIDE_M, self.hi - FENCE_INSIDE_M)
        inside[2] = min(max(float(position[2]), self.lo[2]), self.hi[2] - FENCE_INSIDE_M)
        return inside

    # ------------------------------------------------------------------------------------ the pull
    def update_pull(self, p: Sequence[float]) -> None:
        """Start the pull back inside when the estimate ``p`` [m] leaves the geofence (beyond the health
        check's slack), end it once the drone is ``FENCE_INSIDE_M`` inside the walls and ceiling again."""
        outside = not self.inside(p)
        if outside and not self.pulling:
            self.pulling = True
            self.pulls += 1
            self._log.warn("fence_pull", f"{self.name}: outside the geofence at ({p[0]:.2f}, {p[1]:.2f}, "
                           f"{p[2]:.2f}) m: pulled back inside, past the planner", level=logging.WARNING)
        elif self.pulling and not outside:
            a, b = self.lo + FENCE_INSIDE_M, self.hi - FENCE_INSIDE_M
            if a[0] <= p[0] <= b[0] and a[1] <= p[1] <= b[1] and p[2] <= b[2]:
                self.pulling = False

    @property
    def past_the_planner(self) -> bool:
        """The reference model is driven back inside, not by the planner: pulling now, or the planner
        took the drone out ``TRUSTED_PULLS`` times in this flight."""
        return self.pulling or self.pulls >= TRUSTED_PULLS

    # ------------------------------------------------------------------------------------ the brake
    def brake(self, t: float, model: ReferenceModel, with_floor: bool) -> np.ndarray | None:
        """The command [m/s] that brakes the axes whose stop (the model driven by its command for one
        planner period, then braking at the full command, :func:`stopping_point`) would not be inside
        the walls and ceiling (and the floor, ``with_floor``) at ``t`` [s]; None when every axis stops
        inside (the model's command stands)."""
        lam, tau = model.response_lambda, self.planner_period_s
        limit = self.max_command_mps
        p_r, v_r = model.state[0:3].tolist(), model.state[3:6].tolist()
        u = model.command.tolist()
        # the planner's own planes: its plans respect them with a slower braking (Δu bounded), so a
        # plan it can fly never trips this
        lo, hi = self._brake_lo, self._brake_hi
        floor = with_floor
        # most ticks are far from every wall: no stop can reach one (a speed of at most max(|V|, |u|)
        # for the period, then |V| / Λ of coasting, bounds it) and nothing is computed
        reach = max(abs(v_r[0]), abs(v_r[1]), abs(v_r[2]), abs(u[0]), abs(u[1]), abs(u[2])) \
            * self._brake_horizon_s
        if (hi[0] - p_r[0] > reach and p_r[0] - lo[0] > reach and hi[1] - p_r[1] > reach
                and p_r[1] - lo[1] > reach and hi[2] - p_r[2] > reach
                and (not floor or p_r[2] - lo[2] > reach)):
            self._end_brake_spell(t)
            return None
        braked = False
        for i in range(3):
            stop = stopping_point(p_r[i], v_r[i], u[i], lam[i], tau, limit)
            low = lo[i] if (i < 2 or floor) else -math.inf
            if (stop > hi[i] and v_r[i] > 0.0) or (stop < low and v_r[i] < 0.0):
                u[i] = -math.copysign(limit, v_r[i])
                braked = True
        if not braked:
            self._end_brake_spell(t)
            return None
        self._last_brake_t = t
        if self.brake_since is None:
            self.brake_since = t
        self.counters.fence_brakes += 1
        self._log.warn("fence_brake", f"{self.name}: the plan would not stop inside the geofence: braking")
        return np.asarray(u, float)

    def _end_brake_spell(self, t: float) -> None:
        """A tick without a brake: the spell is over once ``FENCE_BRAKE_RESET_S`` has passed without."""
        if self.brake_since is not None and t - self._last_brake_t > FENCE_BRAKE_RESET_S:
            self.brake_since = None
