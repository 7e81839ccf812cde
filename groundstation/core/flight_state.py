"""Per-drone flight state machine with its failsafes (pure: every input, time included, is passed in).

    disconnected → connected → ready → takeoff → mission → landing → landed
                                 (any) → emergency (motors cut, terminal)

Failsafes while flying (takeoff, mission, hold, landing, descent):

* mocap lost for more than ``mocap_timeout_s`` → **descent**: level attitude and a controlled
  descent at ``descent_speed_mps`` (the pipeline closes the sink rate on the onboard accelerometer,
  groundstation/core/blind_descent.py; open loop at a fraction of the learned hover thrust without IMU
  telemetry); → landed when the pipeline says it is on the floor, or when its timer runs out
  (height / speed + margin open loop; at half the speed as a backstop closed loop);
* mocap back during a descent → **hold** at the current position, then landing;
* radio link lost → **link_lost**: nothing can be sent, the firmware's watchdog takes over (level
  after 0.5 s, motors locked after 2 s); when the link returns, landed if on the floor, else hold;
* battery below ``low_battery_v`` for ``low_battery_s`` → landing;
* geofence breach, in every airborne state (the pipeline also pulls the reference back inside,
  past the planner, for as long as the drone is out): in take-off or mission → hold (brake at the
  nearest point inside), then landing; in hold → landing; in landing → the landing restarts from
  the nearest point inside; in the blind descent → noted (nothing better can be done blind);
* a drone that mocap sees ``geofence_cutoff_m`` beyond the geofence, in any airborne state →
  **emergency** (motors cut): the last resort when braking did not keep it in;
* take-off height not reached ``TAKEOFF_TIMEOUT_S`` after the climb's planned end → landing;
* the planner braking to hover for ``planner_fallback_s`` → landing;
* estimator unhealthy (refusing updates) → descent, as without mocap.

Commands (:meth:`FlightStateMachine.request`, from the API, Ctrl-C or a schedule): ``takeoff``
(ready only), ``land`` (take-off, mission, hold), ``land_now`` (the same, or a landing already in
progress, at ``FAST_LANDING_FACTOR`` × the landing speed: the second Ctrl-C), ``hold`` (take-off,
mission), ``emergency_stop`` (always). :meth:`FlightStateMachine.refusal` says why a command would
not apply now (the API answers with it); a queued command that no longer applies when its tick
comes (the state changed meanwhile) is counted in ``dropped`` and named in ``last_dropped``.

A failsafe never makes the state less safe: the order is emergency > link_lost/descent > landing >
hold > mission. Landed keeps zero thrust for ``landed_zero_thrust_s`` (past the firmware's 2 s
flying window), then asks for notify-stop once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from groundstation.config.station_config import SafetyConfig
from groundstation.control.math.frozen_records import fast_init


class FlightState(StrEnum):
    DISCONNECTED = "disconnected"
    CONNECTED = "connected"
    READY = "ready"
    TAKEOFF = "takeoff"
    MISSION = "mission"
    HOLD = "hold"
    LANDING = "landing"
    DESCENT = "descent"
    LANDED = "landed"
    LINK_LOST = "link_lost"
    EMERGENCY = "emergency"


FLYING = frozenset(
    {FlightState.TAKEOFF, FlightState.MISSION, FlightState.HOLD, FlightState.LANDING, FlightState.DESCENT}
)
COMMANDS = ("takeoff", "land", "land_now", "hold", "emergency_stop")
TAKEOFF_ARRIVAL_M = 0.1
"""Take-off ends when the estimated height is this close to the take-off height [m]."""
TAKEOFF_TIMEOUT_S = 5.0
"""... and fails (the drone lands) if that has not happened this long after the climb's planned
end [s] (measured: a 10 g payload kept the simulated Crazyflie on the floor while the take-off's
clock ran out, and the mission began on the floor)."""
FAST_LANDING_FACTOR = 2.0
"""``land_now`` lands this many times faster than ``mission.landing_speed_mps`` ..."""
FAST_LANDING_MAX_MPS = 0.6
"""... but not faster than this [m/s] (a touchdown at 0.6 m/s with the thrust cut 6 cm up meets
the floor at about 1.2 m/s, under the fault campaign's 1.5 m/s hard-touchdown bound)."""
GEOFENCE_MOCAP_SLACK_M = 0.05
"""Fresh mocap this far outside the geofence [m] is a breach in the blind descent (the estimate's
check, in the pipeline, has the same allowance)."""
LINK_BACK_ON_FLOOR_M = 0.15
"""Mocap height above the start [m] at or below which a drone whose radio link comes back is on
the floor: the firmware's watchdog has levelled it, then stopped its motors."""
DESCENT_MARGIN_S = 1.5
"""The blind descent's timer: height / speed plus this [s] (its acceleration phase and a margin)."""
DESCENT_BACKSTOP_SPEED_FRACTION = 0.5
"""With the sink rate a closed loop, the descent ends on the floor; its timer is then a backstop for
a descent at half the nominal speed: the loop holds v_d (±0.05 m/s measured), and a timer that ran
out at v_d cut the motors in mid-air whenever the drone came down slower (the open-loop descent hit
the floor at 2.0 m/s that way)."""
MOCAP_BACK_ON_FLOOR_M = 0.06
"""... and at or below which a drone whose mocap comes back during a blind descent is landed
rather than held (the height below which a landing may end, drone_pipeline.LANDED_HEIGHT_M; the
thrust is cut on the floor): a hold would lift it off the floor again."""


@fast_init
@dataclass(frozen=True)
class HealthSample:
    """What the state machine looks at on one tick (computed by the pipeline)."""

    t: float
    link_up: bool
    mocap_age_s: float
    """Age of the newest usable pose [s] (inf when none yet)."""
    estimator_ready: bool
    estimator_healthy: bool
    battery_v: float | None
    height_m: float | None
    """Estimated height above the drone's start [m] (None without an estimate)."""
    inside_geofence: bool
    planner_fallback_s: float
    """How long the planner has been braking to hover without a break [s]."""
    takeoff_done: bool
    """The take-off's climb is over and the drone is at the take-off height (``TAKEOFF_ARRIVAL_M``)."""
    mission_done: bool
    landing_done: bool
    mocap_height_m: float | None = None
    """Height of the newest usable pose above the drone's start [m] (None without one)."""
    takeoff_overdue_s: float = 0.0
    """How long past the climb's planned end the take-off is without reaching its height [s]."""
    mocap_outside_m: float = 0.0
    """How far outside the geofence the newest fresh pose is [m] (0 inside, or without one)."""
    descent_closed_loop: bool = False
    """The blind descent's sink rate is a closed loop on the IMU (groundstation/core/blind_descent.py):
    it ends on the floor (``descent_floor``), its timer is only a backstop at
    ``DESCENT_BACKSTOP_SPEED_FRACTION`` of the descent speed. False: open loop, the nominal timer."""
    descent_floor: str = ""
    """Why the blind descent is on the floor ("" while it is not, or the pipeline cannot tell)."""


@dataclass(frozen=True)
class Transition:
    """One state change: when, from what to what, why, and the failsafe that caused it (if any)."""

    t: float
    drone: str
    old: FlightState
    new: FlightState
    reason: str
    failsafe: str | None = None


class FlightStateMachine:
    """One drone's state. :meth:`step` once per control tick; :meth:`request` for commands."""

    def __init__(self, drone: str, safety: SafetyConfig, autostart: bool = True) -> None:
        self.drone = drone
        self.safety = safety
        self.autostart = autostart
        self.state = FlightState.DISCONNECTED
        self.since = 0.0
        self.failsafes: list[str] = []
        self._pending: list[str] = []
        self._low_battery_since: float | None = None
        self._descent_end: float = math.inf
        """The open-loop descent's end [s] (height / speed + margin)."""
        self._descent_backstop: float = math.inf
        """The closed-loop descent's backstop [s] (height / (fraction × speed) + margin)."""
        self._hold_end: float = math.inf
        self._landed_at: float | None = None
        self._notify_sent = False
        self.time_in_state: dict[str, float] = {}
        self._last_t: float | None = None
        self._was_inside = True
        self.fast_landing = False
        """The landing in progress is ``land_now``'s (the pipeline lands at the fast speed)."""
        self.geofence_breaches = 0
        """Breaches (the drone leaving the geofence) in this flight."""
        self.dropped = 0
        """Queued commands that did not apply when their tick came (the state had changed)."""
        self.last_dropped = ""
        self._not_ready_text = "no health sample yet"

    # ----------------------------------------------------------------------------------- commands
    def request(self, command: str) -> None:
        """Queue a command for the next tick; unknown commands raise ValueError."""
        if command not in COMMANDS:
            raise ValueError(f"unknown flight command {command!r}; expected one of {', '.join(COMMANDS)}")
        self._pending.append(command)

    def refusal(self, command: str) -> str | None:
        """Why ``command`` would not apply in the current state (None: it applies). The API refuses
        with this instead of answering "queued" for a command that would then do nothing."""
        if command not in COMMANDS:
            return f"unknown flight command {command!r}; expected one of {', '.join(COMMANDS)}"
        s = self.state
        if command == "emergency_stop":
            return "the motors are already cut (emergency)" if s is FlightState.EMERGENCY else None
        if s is FlightState.EMERGENCY:
            return "the motors are cut (emergency): restart the run to fly again"
        if command == "takeoff":
            if s is FlightState.READY:
                return None
            if s is FlightState.DISCONNECTED:
                return "not connected (radio link down)"
            if s is FlightState.CONNECTED:
                return f"not ready to take off ({self._not_ready_text})"
            if s is FlightState.LANDED:
                return "has landed; a drone takes off once per run (start a new run to fly it again)"
            if s is FlightState.LINK_LOST:
                return "radio link lost"
            return f"already flying ({s.value})"
        if command in ("land", "land_now"):
            if s in (FlightState.TAKEOFF, FlightState.MISSION, FlightState.HOLD):
                return None
            if s is FlightState.LANDING:
                if command == "land_now" and not self.fast_landing:
                    return None
                return "already landing"
            if s is FlightState.DESCENT:
                return "descending blind (mocap lost or estimator unhealthy): it lands by itself"
            if s is FlightState.LINK_LOST:
                return "radio link lost: nothing can be sent (the firmware's watchdog stops the motors)"
            return f"not flying ({s.value})"
        # hold
        if s in (FlightState.TAKEOFF, FlightState.MISSION):
            return None
        if s is FlightState.HOLD:
            return "already holding"
        return f"hold needs take-off or mission, the drone is {s.value}"

    # ----------------------------------------------------------------------------------- stepping
    def step(self, h: HealthSample) -> list[Transition]:
        if self._last_t is not None:
            key = self.state.value
            self.time_in_state[key] = self.time_in_state.get(key, 0.0) + max(h.t - self._last_t, 0.0)
        self._last_t = h.t
        out: list[Transition] = []
        pending, self._pending = self._pending, []
        for cmd in pending:
            self._command(cmd, h, out)
        if self.state is FlightState.EMERGENCY:
            return out
        self._track_battery(h)
        s = self.state
        if s in FLYING or s is FlightState.LINK_LOST:
            self._failsafes(h, out)
        s = self.state
        if s is FlightState.DISCONNECTED and h.link_up:
            self._go(h, FlightState.CONNECTED, "radio link up", out)
        elif s is FlightState.CONNECTED:
            if not h.link_up:
                self._go(h, FlightState.DISCONNECTED, "radio link down", out)
            elif self._ready(h):
                self._go(
                    h,
                    FlightState.READY,
                    f"estimator converged, mocap fresh, battery {h.battery_v:.2f} V",
                    out,
                )
        elif s is FlightState.READY:
            if not h.link_up:
                self._go(h, FlightState.DISCONNECTED, "radio link down", out)
            elif not self._ready(h):
                self._go(h, FlightState.CONNECTED, self._not_ready_reason(h), out)
            elif self.autostart:
                self._go(h, FlightState.TAKEOFF, "autostart", out)
        elif s is FlightState.TAKEOFF and h.takeoff_done:
            self._go(h, FlightState.MISSION, "take-off height reached", out)
        elif s is FlightState.TAKEOFF and h.takeoff_overdue_s >= TAKEOFF_TIMEOUT_S:
            height = "unknown" if h.height_m is None else f"{h.height_m:.2f} m"
            self._go(h, FlightState.LANDING, f"take-off height not reached {TAKEOFF_TIMEOUT_S:g} s after "
                     f"the climb's end (height {height}): landing", out, "takeoff_failed")
        elif s is FlightState.MISSION and h.mission_done:
            self._go(h, FlightState.LANDING, "mission complete", out)
        elif s is FlightState.HOLD and h.t >= self._hold_end:
            self._go(h, FlightState.LANDING, "hold over: landing", out)
        elif s is FlightState.LANDING and h.landing_done:
            self._go(h, FlightState.LANDED, "on the floor", out)
        elif s is FlightState.DESCENT and h.descent_floor:
            self._go(h, FlightState.LANDED, f"blind descent complete: on the floor ({h.descent_floor})", out)
        elif s is FlightState.DESCENT and h.t >= (self._descent_backstop if h.descent_closed_loop
                                                  else self._descent_end):
            self._go(h, FlightState.LANDED, "blind descent complete", out)
        return out

    def extend_descent(self, seconds: float) -> None:
        """Let the blind descent in progress last ``seconds`` [s] longer (a sidestep before it)."""
        if self.state is FlightState.DESCENT and math.isfinite(seconds) and seconds > 0.0:
            self._descent_end += seconds
            self._descent_backstop += seconds

    def notify_stop_due(self, t: float) -> bool:
        """True once, ``landed_zero_thrust_s`` after landing (the pipeline then sends notify-stop)."""
        if (
            self.state is FlightState.LANDED
            and self._landed_at is not None
            and not self._notify_sent
            and t - self._landed_at >= self.safety.landed_zero_thrust_s
        ):
            self._notify_sent = True
            return True
        return False

    @property
    def notify_sent(self) -> bool:
        return self._notify_sent

    # ----------------------------------------------------------------------------------- internals
    def _ready(self, h: HealthSample) -> bool:
        ready = (
            h.estimator_ready
            and h.mocap_age_s <= self.safety.mocap_timeout_s
            and h.battery_v is not None
            and h.battery_v >= self.safety.ready_battery_v
        )
        self._not_ready_text = "" if ready else self._not_ready_reason(h)
        return ready

    def _not_ready_reason(self, h: HealthSample) -> str:
        if not h.link_up:
            return "radio link down"
        if not h.estimator_ready:
            return "estimator not converged"
        if h.mocap_age_s > self.safety.mocap_timeout_s:
            return f"mocap stale ({h.mocap_age_s:.2f} s)"
        return f"battery {h.battery_v} V below {self.safety.ready_battery_v} V"

    def _track_battery(self, h: HealthSample) -> None:
        # a missing reading (telemetry gap) neither starts nor resets the low-battery timer
        if h.battery_v is None:
            return
        if h.battery_v < self.safety.low_battery_v:
            if self._low_battery_since is None:
                self._low_battery_since = h.t
        else:
            self._low_battery_since = None

    def _command(self, cmd: str, h: HealthSample, out: list[Transition]) -> None:
        refused = self.refusal(cmd)
        if cmd == "takeoff" and refused is None and not self._ready(h):
            # readiness is re-checked on this very sample: a request queued while ready must not
            # launch a drone whose estimator or battery just stopped being ready
            refused = f"not ready to take off ({self._not_ready_text})"
        if refused is not None:
            self.dropped += 1
            self.last_dropped = f"{cmd} at {h.t:.2f} s: {refused}"
            return
        if cmd == "emergency_stop":
            self._go(h, FlightState.EMERGENCY, "emergency stop requested", out, "emergency_stop")
        elif cmd == "takeoff":
            self._go(h, FlightState.TAKEOFF, "take-off requested", out)
        elif cmd == "land":
            self._go(h, FlightState.LANDING, "landing requested", out)
        elif cmd == "land_now":
            self._go(h, FlightState.LANDING, "landing at once requested (faster)", out, again=True)
            self.fast_landing = True
        else:
            self._hold(h, "hold requested", out, None)

    def _failsafes(self, h: HealthSample, out: list[Transition]) -> None:
        s = self.state
        sf = self.safety
        if s is FlightState.LINK_LOST:
            if h.link_up:
                # the estimate ran on the last command through the silence, not on what the firmware
                # did (it levels, then stops the motors): fresh mocap says where the drone is
                fresh = h.mocap_age_s <= sf.mocap_timeout_s and h.mocap_height_m is not None
                height = h.mocap_height_m if fresh else h.height_m
                on_floor = height is not None and height <= LINK_BACK_ON_FLOOR_M
                if on_floor:
                    self._go(h, FlightState.LANDED, "radio link back, on the floor", out, "link_back")
                elif h.mocap_age_s <= sf.mocap_timeout_s:
                    self._hold(h, "radio link back, airborne", out, "link_back")
                else:
                    # airborne, or not known to be on the floor, and blind: never "landed" (zero
                    # thrust) on a guess; the level descent ends on the floor either way
                    msg = "radio link back, mocap stale: level attitude, controlled descent"
                    self._descent(h, msg, out, "link_back")
            return
        if not h.link_up:
            self._go(
                h,
                FlightState.LINK_LOST,
                "radio link lost: the firmware's watchdog takes over",
                out,
                "link_lost",
            )
            return
        if h.mocap_outside_m >= sf.geofence_cutoff_m:
            self._go(h, FlightState.EMERGENCY, f"{h.mocap_outside_m:.2f} m outside the geofence (cut-off "
                     f"{sf.geofence_cutoff_m:g} m): motors cut", out, "geofence_cutoff")
            return
        # blind, the estimate is dead-reckoned (it drifts by decimetres a second): a breach in the
        # descent is judged on fresh mocap only (measured: a drone on the floor "left" the fence as
        # its estimate sank through it)
        blind = s is FlightState.DESCENT
        inside = h.mocap_outside_m <= GEOFENCE_MOCAP_SLACK_M if blind else h.inside_geofence
        breach = self._geofence_onset(inside)
        if s is FlightState.DESCENT:
            if h.mocap_age_s <= sf.mocap_timeout_s and h.estimator_healthy:
                if h.mocap_height_m is not None and h.mocap_height_m <= MOCAP_BACK_ON_FLOOR_M:
                    # it came down blind onto the floor (or nearly): landed, never lifted again
                    self._go(h, FlightState.LANDED, "mocap back, on the floor", out, "mocap_back")
                else:
                    self._hold(h, "mocap back: holding", out, "mocap_back")
            elif breach:
                self._go(h, FlightState.DESCENT, "geofence breach during the blind descent: descending on",
                         out, "geofence", again=True)
            return
        if h.mocap_age_s > sf.mocap_timeout_s:
            self._descent(
                h,
                f"mocap lost for {h.mocap_age_s:.2f} s: level attitude, controlled descent",
                out,
                "mocap_lost",
            )
            return
        if not h.estimator_healthy:
            self._descent(
                h, "estimator unhealthy: level attitude, controlled descent", out, "estimator_unhealthy"
            )
            return
        if (
            self._low_battery_since is not None
            and h.t - self._low_battery_since >= sf.low_battery_s
            and s is not FlightState.LANDING
        ):
            self._go(
                h,
                FlightState.LANDING,
                f"battery low ({h.battery_v:.2f} V < {sf.low_battery_v} V): landing",
                out,
                "battery_low",
            )
            return
        if breach:
            if s in (FlightState.TAKEOFF, FlightState.MISSION):
                self._hold(h, "geofence breach: braking, then landing", out, "geofence")
            elif s is FlightState.HOLD:
                self._go(h, FlightState.LANDING, "geofence breach while holding: landing", out, "geofence")
            else:
                self._go(h, FlightState.LANDING, "geofence breach while landing: landing from inside",
                         out, "geofence", again=True)
            return
        if h.planner_fallback_s >= sf.planner_fallback_s and s in (
            FlightState.TAKEOFF,
            FlightState.MISSION,
            FlightState.HOLD,
        ):
            self._go(
                h,
                FlightState.LANDING,
                f"planner braking for {h.planner_fallback_s:.1f} s: landing",
                out,
                "planner_fallback",
            )

    def _geofence_onset(self, inside: bool) -> bool:
        """True on the tick the drone leaves the geofence (it was inside on the tick before)."""
        onset = self._was_inside and not inside
        self._was_inside = inside
        if onset:
            self.geofence_breaches += 1
        return onset

    def _hold(self, h: HealthSample, reason: str, out: list[Transition], failsafe: str | None) -> None:
        self._hold_end = h.t + self.safety.hold_s
        self._go(h, FlightState.HOLD, reason, out, failsafe)

    def _descent(self, h: HealthSample, reason: str, out: list[Transition], failsafe: str) -> None:
        height = h.height_m if h.height_m is not None else 2.0
        # the descent's acceleration phase and a margin on top of height / speed
        v_d = self.safety.descent_speed_mps
        self._descent_end = h.t + max(height, 0.0) / v_d + DESCENT_MARGIN_S
        self._descent_backstop = h.t + max(height, 0.0) / (DESCENT_BACKSTOP_SPEED_FRACTION * v_d) \
            + DESCENT_MARGIN_S
        self._go(h, FlightState.DESCENT, reason, out, failsafe)

    def _go(
        self,
        h: HealthSample,
        new: FlightState,
        reason: str,
        out: list[Transition],
        failsafe: str | None = None,
        *,
        again: bool = False,
    ) -> None:
        """Change state. ``again``: a transition to the state it is in is made too (a landing
        restarted: faster, or from inside the geofence), as an event the pipeline acts on."""
        if new is self.state and not again:
            return
        if new is FlightState.LANDING and self.state is not FlightState.LANDING:
            self.fast_landing = False
        out.append(Transition(h.t, self.drone, self.state, new, reason, failsafe))
        if failsafe is not None:
            self.failsafes.append(failsafe)
        self.state = new
        self.since = h.t
        if new is FlightState.LANDED:
            self._landed_at = h.t
