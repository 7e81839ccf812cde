"""Per-drone flight state machine with its failsafes (pure: every input, time included, is passed in).

    disconnected → connected → ready → takeoff → mission → landing → landed
                                 (any) → emergency (motors cut, terminal)

Failsafes while flying (takeoff, mission, hold, landing, descent):

* mocap lost for more than ``mocap_timeout_s`` → **descent**: level attitude and an open-loop
  controlled descent at ``descent_speed_mps`` (the pipeline holds the thrust map's hover thrust
  less a small margin); when it has had time to reach the floor → landed;
* mocap back during a descent → **hold** at the current position, then landing;
* radio link lost → **link_lost**: nothing can be sent, the firmware's watchdog takes over (level
  after 0.5 s, motors locked after 2 s); when the link returns, landed if on the floor, else hold;
* battery below ``low_battery_v`` for ``low_battery_s`` → landing;
* geofence breach → hold (brake at the nearest point inside), then landing;
* the planner braking to hover for ``planner_fallback_s`` → landing;
* estimator unhealthy (refusing updates) → descent, as without mocap.

A failsafe never makes the state less safe: the order is emergency > link_lost/descent > landing >
hold > mission. Landed keeps zero thrust for ``landed_zero_thrust_s`` (past the firmware's 2 s
flying window), then asks for notify-stop once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from groundstation.config import SafetyConfig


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
    mission_done: bool
    landing_done: bool
    mocap_height_m: float | None = None
    """Height of the newest usable pose above the drone's start [m] (None without one)."""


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
        self._hold_end: float = math.inf
        self._landed_at: float | None = None
        self._notify_sent = False
        self.time_in_state: dict[str, float] = {}
        self._last_t: float | None = None

    # ----------------------------------------------------------------------------------- commands
    def request(self, command: str) -> None:
        """Queue a command for the next tick; unknown commands raise ValueError."""
        if command not in COMMANDS:
            raise ValueError(f"unknown flight command {command!r}; expected one of {', '.join(COMMANDS)}")
        self._pending.append(command)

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
        elif s is FlightState.MISSION and h.mission_done:
            self._go(h, FlightState.LANDING, "mission complete", out)
        elif s is FlightState.HOLD and h.t >= self._hold_end:
            self._go(h, FlightState.LANDING, "hold over: landing", out)
        elif s is FlightState.LANDING and h.landing_done:
            self._go(h, FlightState.LANDED, "on the floor", out)
        elif s is FlightState.DESCENT and h.t >= self._descent_end:
            self._go(h, FlightState.LANDED, "blind descent complete", out)
        return out

    def extend_descent(self, seconds: float) -> None:
        """Let the blind descent in progress last ``seconds`` [s] longer (a sidestep before it)."""
        if self.state is FlightState.DESCENT and math.isfinite(seconds) and seconds > 0.0:
            self._descent_end += seconds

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
        return (
            h.estimator_ready
            and h.mocap_age_s <= self.safety.mocap_timeout_s
            and h.battery_v is not None
            and h.battery_v >= self.safety.ready_battery_v
        )

    def _not_ready_reason(self, h: HealthSample) -> str:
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
        s = self.state
        if cmd == "emergency_stop":
            if s is not FlightState.EMERGENCY:
                self._go(h, FlightState.EMERGENCY, "emergency stop requested", out, "emergency_stop")
        elif cmd == "takeoff":
            # readiness is re-checked on this very sample: a request queued while ready must not
            # launch a drone whose estimator or battery just stopped being ready
            if s is FlightState.READY and self._ready(h):
                self._go(h, FlightState.TAKEOFF, "take-off requested", out)
        elif cmd in ("land", "land_now"):
            if s in (FlightState.TAKEOFF, FlightState.MISSION, FlightState.HOLD):
                self._go(h, FlightState.LANDING, "landing requested", out)
        elif cmd == "hold" and s in (FlightState.TAKEOFF, FlightState.MISSION):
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
                on_floor = height is not None and height <= 0.15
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
        if s is FlightState.DESCENT:
            if h.mocap_age_s <= sf.mocap_timeout_s and h.estimator_healthy:
                self._hold(h, "mocap back: holding", out, "mocap_back")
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
        if not h.inside_geofence and s in (FlightState.TAKEOFF, FlightState.MISSION):
            self._hold(h, "geofence breach: braking, then landing", out, "geofence")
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

    def _hold(self, h: HealthSample, reason: str, out: list[Transition], failsafe: str | None) -> None:
        self._hold_end = h.t + self.safety.hold_s
        self._go(h, FlightState.HOLD, reason, out, failsafe)

    def _descent(self, h: HealthSample, reason: str, out: list[Transition], failsafe: str) -> None:
        height = h.height_m if h.height_m is not None else 2.0
        # the descent's acceleration phase and a margin on top of height / speed
        self._descent_end = h.t + max(height, 0.0) / self.safety.descent_speed_mps + 1.5
        self._go(h, FlightState.DESCENT, reason, out, failsafe)

    def _go(
        self,
        h: HealthSample,
        new: FlightState,
        reason: str,
        out: list[Transition],
        failsafe: str | None = None,
    ) -> None:
        if new is self.state:
            return
        out.append(Transition(h.t, self.drone, self.state, new, reason, failsafe))
        if failsafe is not None:
            self.failsafes.append(failsafe)
        self.state = new
        self.since = h.t
        if new is FlightState.LANDED:
            self._landed_at = h.t
