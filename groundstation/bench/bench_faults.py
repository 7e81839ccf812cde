"""``groundstation bench faults``: a seeded fault campaign in the lockstep simulator.

Every failsafe of the service (groundstation/core/flight_state.py) is provoked with the faults the
lockstep back end can inject (groundstation/station/lockstep_sim.py), at several magnitudes, in four flight
phases, plus a few combinations:

* **phases**: ``takeoff`` (the fault starts during the climb, at about 0.25 m), ``tracking`` (on a
  0.3 m helix at 0.8 m), ``obstacle`` (the drone flies past an ellipsoid standing in its way; the
  fault starts when it is beside it, 0.17 m clear), ``multi`` (two drones swap sides and cross,
  one 0.3 m above the other; the fault hits the upper one, ``cf1``, right above ``cf2``);
* **faults**: mocap dropout (0.3 s, 1 s, to the end), radio silence (0.3 s: shorter than the
  station's link-loss detection; 1 s; 3 s: past the firmware's 2 s motor lock), packet loss (20,
  50, 80 % for 4 s), battery sag (to ``safety.low_battery_v`` exactly, 0.1 V and 0.3 V below it),
  mocap glitch (a marker swap 0.3 m and 1 m away, on and off for 3 s), wind (0.02 N and 0.05 N
  sideways for 4 s), the operator's emergency stop and land commands. Every fault is flown in
  every phase and every magnitude while tracking; the mild magnitudes that change nothing in the
  other phases (20 and 50 % loss, 0.02 N, a sag to the threshold, ...) are left out of them to keep
  the campaign within about four minutes on two cores (see :func:`_rows`);
* **combinations**: a mocap dropout during packet loss, a battery sag with a payload (the
  simulated vehicle carries ``payload_grams`` the station's model does not know), a dropout in
  wind, and a blind descent over a low obstacle (the known weak spot: a level descent on mocap
  loss goes straight down onto whatever is below).

Each case is one lockstep flight (10–25 s simulated, one seed), watched tick by tick by an
observer (:class:`_Monitor`) that checks every setpoint sent, the true height and position and the
tracking error, and judged by the pure function :func:`judge` on the run summary and the monitor's
facts. Each scenario is also flown once without faults (cached for the run, :func:`clean_flight`):
the case's tracking is judged against that clean flight. A case passes when

* every drone ends where it should: landed and on the floor, or holding inside the geofence
  (``emergency`` with the motors cut after an emergency stop);
* nothing touched: no drone-obstacle or drone-drone contact (the summary's ``collisions``);
* no setpoint was non-finite or out of range: roll and pitch within ``safety.max_tilt_deg``, yaw
  rate within the protocol's limit, thrust an integer 0..60000, none after an emergency stop; a
  tick that raised counts too (its command was replaced by the safe one);
* the fault met a flying drone, no failsafe fired before it, and the failsafe the fault calls for
  fired on the faulted drones in time (detection time + ``LATENCY_MARGIN_S``);
* **no unexpected failsafe**: a case that expects none sees none, on any drone; one that expects a
  failsafe sees on its faulted drones only that one and those that follow from it by design
  (:data:`FOLLOWS`: mocap lost → mocap back, link lost → link back), and none on the others;
* height was kept, watched from the moment a drone leaves the floor (``LIFTOFF_M``): no drone
  reached the floor while its reference was in the air (take-off, mission, hold); none that reached
  the floor in any airborne state (a descent, a landing, a radio silence) was lifted off it again
  (only a new take-off from ``landed`` may: the station flew a drone it had let down, e.g. a descent
  that reached the floor and then "mocap back" → hold); none lay on the floor for more than
  ``FLOOR_FLYING_LIMIT_S`` while the station still flew it, and none hit the floor faster than
  ``HARD_TOUCHDOWN_MPS`` unless the motors are cut by design (emergency stop, a radio silence past
  the firmware's watchdog);
* **tracking**: from the fault's start on (before it the two flights are the same flight), over
  the states that track a reference (take-off, mission, hold, landing), each drone's largest true
  tracking error |p − p_ref| is within the clean flight's largest from then on plus the case's
  allowance (:func:`_rows`, each justified there; for a failsafe whose cost is absolute, a blind
  spell then a hold, a landing begun early, the clean figure counts as at least ``CLEAN_FLOOR_M``,
  the clean error those allowances were measured on top of), and its RMS within the clean flight's RMS at the
  same ticks (:func:`clean_reference`) plus half the allowance (an excess of at most ``a`` lasting
  at most a quarter of the tracked time adds at most ``a · sqrt(1/4)`` to the RMS), or the whole
  allowance for a landing begun early, whose cost lasts through the landing;
* no drone left the geofence (by more than ``FENCE_SLACK_M``);
* an API request the case sends (through the real handler, groundstation/api/station_commands.py) that
  must be refused was refused.

JSON (``--json PATH``)::

    {"date", "machine", "wall_s", "passed": n, "failed": n,
     "clean": {SCENARIO: {"drones": {NAME: {"max_m", "rms_m", ...}}, "passed", "why", "wall_s"}},
     "cases": [{"name", "fault", "phase", "magnitude", "passed", "outcome", "failsafe_s",
                "landed_s", "collisions", "bad_commands", "final_states", "why", "failsafes",
                "touchdown_mps", "floor_flying_s", "clearance_m", "tracking", "api", "sim_s",
                "wall_s"}]}

``tracking`` holds per drone ``{"max_m", "rms_m", "worst_t", "worst_state", "clean_max_m",
"clean_rms_m", "bound_max_m", "bound_rms_m"}``; ``api`` each request sent: ``{"t", "cmd",
"accepted", "reply"}``.

``failsafe_s`` is the time from the fault's start to the first failsafe transition of a faulted
drone (for the land command: to its landing transition), ``landed_s`` to the last faulted drone's
landed transition (None when one did not land).
"""

from __future__ import annotations

import datetime
import json
import logging
import math
import os
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from groundstation.api.station_commands import ApiError, StationCommands
from groundstation.config.station_config import FAULT_KEYS, Config, FaultConfig, parse_config
from groundstation.control.vehicle.params import CRAZYFLIE_2_0
from groundstation.core.flight_state import FLYING, FlightState
from groundstation.drivers.crazyradio.messages import MAX_THRUST_COMMAND, MAX_YAW_RATE_COMMAND_DPS
from groundstation.station.fleet import StepView
from groundstation.station.lockstep_sim import (
    LINK_LOSS_DETECT_S,
    TELEMETRY_PERIOD_S,
    LockstepSimulation,
)

SEED = 3
FLIGHT_S = 30.0
"""The longest a case flies [s simulated]; a run ends earlier once every drone has landed."""
PHASES = ("takeoff", "tracking", "obstacle", "multi")
PHASE_FAULT_S = {"takeoff": 2.0, "tracking": 7.0, "obstacle": 9.0, "multi": 7.6}
"""When the fault starts in each phase [s]: take-off begins at 0.2 s and climbs 0.8 m until 3.95 s
(0.25 m up at 2 s); the helix runs from about 5 s; the drone is beside the obstacle at 9 s; the two
drones of ``multi`` cross, cf1 0.3 m above cf2, at 7.6 s (all measured on the fault-free flights
with this seed)."""
PHASE_DRONE = {"multi": "cf1"}
"""The drone the faults hit (absent: every drone)."""
HARD_TOUCHDOWN_MPS = 1.5
"""Faster than this towards the floor in the last 0.15 m: the drone fell (a free drop of 11 cm).
A normal landing touches the floor at about 0.2 m/s, its descent speed: the thrust is cut on the
floor, once the drone has stopped there (drone_pipeline.LANDED_HEIGHT_M, TOUCHDOWN_SPEED_MPS)."""
ON_FLOOR_M = 0.1
"""A landed drone is at most this high above its start at the end of the run [m]."""
FLOOR_M = 0.02
"""A drone this close to its start height, after having left the floor, is on the floor [m]."""
LIFTOFF_M = 0.04
"""A drone this far above its start has left the floor [m]: the floor monitor watches it from then
on. Twice ``FLOOR_M``, a hysteresis: the true height of a drone resting on the floor is 0 and one
climbing away crosses both once, so only a real touch and a real lift-off count (the take-off
reaches 4 cm 0.72 s after it begins and 0.2 m 1.37 s after, measured on ``clean@takeoff``)."""
FLOOR_FLYING_LIMIT_S = 3.0
"""The longest a drone may lie on the floor while the station still flies it [s]: a blind descent on
the IMU ends once its integrated height is ``FLOOR_MARGIN_M`` below the floor (~0.35 s there,
groundstation/core/blind_descent.py); without IMU telemetry its timer waits ``1.5 s`` (flight_state's
margin) plus its acceleration phase after the floor."""
UNCOMMANDED_TOUCH = ("takeoff", "mission", "hold")
"""States whose reference is in the air: reaching the floor in one is a loss of height control."""
TRACKING_STATES = frozenset({"takeoff", "mission", "hold", "landing"})
"""States in which the station flies the drone on a reference (closed loop): the tracking error is
measured in these. Not in a blind descent or a radio silence (nothing is tracked), nor on the floor."""
FOLLOWS: Mapping[str, tuple[str, ...]] = {
    "mocap_lost": ("mocap_back",),
    "estimator_unhealthy": ("mocap_back",),
    "link_lost": ("link_back",),
    "battery_low": (),
    "geofence": (),
    "geofence_cutoff": (),
    "takeoff_failed": (),
    "planner_fallback": (),
    "emergency_stop": (),
}
"""The failsafes that follow from a failsafe by design (groundstation/core/flight_state.py): a blind
descent (mocap lost, or the estimator unhealthy) ends in a hold when mocap is back; a radio link
lost ends in a hold or on the floor when it is back. The others end in a landing or a stop, which
are not failsafes. A case that expects a failsafe may see that one (again: a glitch on and off) and
these; nothing else."""
CLEAN_FLOOR_M = 0.17
"""The least clean largest error a failsafe's allowance is added to [m], for the failsafes whose cost is
absolute (``FaultCase.clean_floor``: a blind spell then a hold, a landing begun early, a sag under load).
Those allowances (``BLIND_ALLOWANCE_M``, ``LANDING_ALLOWANCE_M``, ``SAG_UNDER_LOAD_ALLOWANCE_M``) were
measured as the excess over a clean helix flown at 0.169 m largest error (RMS 0.12 m; with the
'velocity' input reference). What such a failsafe costs does not shrink with the clean flight:
its hold or landing reference starts at rest where the drone is while the drone still moves (the helix's
0.38 m/s, the blind descent's 0.3 m/s down), and the reference model (6.1) lags that step by up to
Δv/Λ (0.48 m at Λ = 1/s) less what the MPC takes out. Measured on the 70 ms-rotor plant with the model
input reference (clean helix 0.015 m): a 1 s dropout 0.255 m (0.13 m before the session, when the
descent had barely sunk in its first second), the land command in the climb 0.218 m (0.28 m before),
a sag to 2.9 V under load 0.332 m (0.32 m before), a marker swap's three holds 0.205 m (0.13 m before).
Against the 0.015 m clean flight the bound had become the allowance alone, 0.17 m tighter than the one
those allowances were measured against. Packet loss, wind, a stop and the API cases keep the bare
clean figure: their cost is relative to how the drone tracks (a lag, a gust, nothing)."""
CLEAN_RMS_FLOOR_M = 0.12
"""The same for the RMS [m]: the clean helix's RMS the allowances were measured against (0.12 m)."""
TRACKING_SLACK_M = 0.002
"""Tolerance on the tracking bounds [m]: the lockstep flights are deterministic, but the clean and
faulted flights' noise draws part at the fault (a refused pose, a lost packet)."""
FENCE_SLACK_M = 0.05
"""How far outside the geofence a drone may be seen before it counts as having left it [m]: the
station's own geofence check allows ``GEOFENCE_SLACK_M`` = 0.05 m for the estimate's noise."""
TICK_S = 0.01
LATENCY_MARGIN_S = 0.03
"""Allowed on top of a failsafe's designed detection time (the tick, the mocap frame period)."""
GEOFENCE = ((-2.0, -2.0, 0.0), (2.0, 2.0, 2.5))


# ------------------------------------------------------------------------------- the cases
@dataclass(frozen=True)
class FaultCase:
    """One flight: a scenario (the phase), the faults injected, and what the service must do."""

    name: str
    fault: str
    """The fault family (the matrix's row group), e.g. ``mocap_dropout``."""
    magnitude: str
    phase: str
    faults: tuple[FaultConfig, ...]
    """The first one is the fault the timings are measured from."""
    scenario: str = ""
    """The flight flown (default: the phase's); variants for the combinations."""
    expect_failsafe: str | None = None
    """The failsafe (or, for ``land``, the transition to landing) that must fire on the faulted
    drones after the fault starts; None: none is required."""
    max_failsafe_s: float | None = None
    """... and at most this long after the fault's start [s]."""
    expect_final: str = "landed"
    """The faulted drones' final state (the others must land)."""
    expect_fall: bool = False
    """The motors are cut by design (emergency stop, the firmware's radio watchdog): a fall is not
    a failure."""
    note: str = ""
    tracking_allowance_m: float = 0.0
    """How much the largest tracking error may exceed the clean flight's [m] (half of it for the
    RMS); ``math.inf``: tracking is not bounded. Per fault, justified in :func:`_rows`."""
    others_allowance_m: float | None = None
    """The same for the drones the fault does not hit (None: ``tracking_allowance_m``): they make
    way for a faulted one."""
    rms_allowance_m: float | None = None
    """How much the RMS may exceed the clean flight's at the same ticks [m] (None: half of
    ``tracking_allowance_m``, a transient cost; a landing begun early costs for all of it)."""
    clean_floor: bool = False
    """The clean flight's figures count as at least ``CLEAN_FLOOR_M`` / ``CLEAN_RMS_FLOOR_M`` for this
    case's faulted drones: a failsafe whose cost is absolute (a blind spell then a hold, a landing begun
    early, a sag under load), see ``CLEAN_FLOOR_M``."""
    requests: tuple[tuple[float, str], ...] = ()
    """API requests sent through the station's command handler: (time [s], the request as JSON).
    Each must be refused (an :class:`~groundstation.api.station_commands.ApiError`)."""

    @property
    def fault_start_s(self) -> float:
        if self.faults:
            return self.faults[0].start_s
        return self.requests[0][0] if self.requests else 0.0

    @property
    def faulted(self) -> str | None:
        """The drone the faults hit (None: every drone)."""
        return self.faults[0].drone if self.faults else None

    @property
    def clean_scenario(self) -> str:
        """The scenario flown, whose fault-free flight the tracking is judged against."""
        return self.scenario or self.phase

    @property
    def row(self) -> str:
        return f"{self.fault} {self.magnitude}".strip()


@dataclass(frozen=True)
class CaseResult:
    name: str
    fault: str
    phase: str
    magnitude: str
    passed: bool
    outcome: str
    failsafe_s: float | None
    landed_s: float | None
    collisions: int
    bad_commands: int
    final_states: Mapping[str, str]
    why: tuple[str, ...] = ()
    """Why it failed (empty when it passed)."""
    failsafes: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    touchdown_mps: Mapping[str, float] = field(default_factory=dict)
    """Fastest true speed towards the floor in the last 0.15 m [m/s]."""
    floor_flying_s: Mapping[str, float] = field(default_factory=dict)
    """Longest time on the floor while the station still flew the drone [s]."""
    clearance_m: Mapping[str, Mapping[str, float | None]] = field(default_factory=dict)
    """Each drone's minimum clearance to an obstacle and to another drone (summary; None: none)."""
    tracking: Mapping[str, Mapping[str, float | str | None]] = field(default_factory=dict)
    """Per drone: the flight's and the clean flight's tracking error and the bounds (module doc)."""
    api: tuple[Mapping[str, Any], ...] = ()
    """Each API request sent: t, cmd, accepted, reply (or the refusal's message)."""
    sim_s: float = 0.0
    wall_s: float = 0.0

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "fault": self.fault,
            "phase": self.phase,
            "magnitude": self.magnitude,
            "passed": self.passed,
            "outcome": self.outcome,
            "failsafe_s": self.failsafe_s,
            "landed_s": self.landed_s,
            "collisions": self.collisions,
            "bad_commands": self.bad_commands,
            "final_states": dict(self.final_states),
            "why": list(self.why),
            "failsafes": {k: list(v) for k, v in self.failsafes.items()},
            "touchdown_mps": dict(self.touchdown_mps),
            "floor_flying_s": dict(self.floor_flying_s),
            "clearance_m": {k: dict(v) for k, v in self.clearance_m.items()},
            "tracking": {k: dict(v) for k, v in self.tracking.items()},
            "api": [dict(a) for a in self.api],
            "sim_s": self.sim_s,
            "wall_s": self.wall_s,
        }


def _fault(kind: str, start: float, drone: str | None, duration: float = math.inf, value: float = 0.0,
           vector: Sequence[float] = (0.0, 0.0, 0.0)) -> FaultConfig:
    return FaultConfig(kind, start, duration, drone, value, tuple(float(x) for x in vector))  # type: ignore[arg-type]


ALL = PHASES


@dataclass(frozen=True)
class _Row:
    fault: str
    magnitude: str
    build: Any
    """(start_s, drone) -> tuple of FaultConfig."""
    phases: tuple[str, ...] = ALL
    expect_failsafe: str | None = None
    max_failsafe_s: float | None = None
    expect_final: str = "landed"
    expect_fall: bool = False
    note: str = ""
    allowance_m: float = 0.0
    """The tracking allowance (FaultCase.tracking_allowance_m)."""
    rms_allowance_m: float | None = None
    """FaultCase.rms_allowance_m."""
    clean_floor: bool = False
    """FaultCase.clean_floor."""


# ------------------------------------------------------------------------------- the tracking allowances
BLIND_ALLOWANCE_M = 0.2
"""A failsafe that flies the drone blind (mocap lost, a refused marker swap, a radio silence) and
then holds it: the hold's reference starts at rest where the drone is, while the drone still moves
at up to the descent's 0.3 m/s (plus a drift); as for a landing begun early (``LANDING_ALLOWANCE_M``)
the reference model lags a velocity step of Δv by up to Δv/Λ (0.3 m at Λ = 1/s), less what the MPC
takes out, on an estimate that dead-reckoned through the gap and is pulled back onto mocap in a few
frames. Measured: at most 0.13 m above the clean flight (a 1 s radio silence while tracking), RMS
0.07 m (a 1 s dropout in the climb)."""
LOSS_ALLOWANCE_M = 0.05
"""Packet loss: a lost setpoint is a command held 10 ms longer (the firmware keeps the last one);
at 80 % loss that is a 50 ms hold on average, a small lag of the attitude command."""
LANDING_ALLOWANCE_M = 0.2
"""A landing earlier than the clean flight's (battery low, the land command), for the largest error
and for the RMS (the landing is most of what is tracked after the fault, its cost lasts through
it: measured RMS 0.10 m above the clean flight's at the same ticks): its reference starts
where the drone is, but at rest, and goes down at 0.3 m/s; a drone climbing at up to the take-off's
0.4 m/s (or flying the helix at 0.38 m/s) has its reference's velocity stepped by up to 0.7 m/s,
which the reference model (6.1) follows as a first-order lag of Δv/Λ (0.7 m at Λ = 1/s) less what
the MPC's plan takes out. Measured: at most 0.14 m above the clean flight (the land command 0.25 m up
in the climb), RMS 0.08 m."""
SAG_UNDER_LOAD_ALLOWANCE_M = 0.2
"""A battery sagged to 2.9 V under a 6 g payload the station's model does not know: the motors cannot
hold the 33 g, and the drone sinks for the failsafe's designed detection time (``low_battery_s``,
1 s) before the landing. Measured: 0.14 m above the clean (payload) flight, at the end of that second."""
MAKE_WAY_ALLOWANCE_M = 0.4
"""A drone that makes way for another one coming down blind next to it (``stacked``): the blind
one first steps 0.5 m aside (planning/scene/blind_sidestep.py), and the other's planner keeps it out
of the blind one's keep-out on the board, which grows while that one flies blind: a detour of up to
the sidestep's length. Measured: 0.27 m above the clean flight, RMS 0.13 m."""
STOP_ALLOWANCE_M = 0.03
"""An emergency stop: the flight is tracked only up to the stop, a part of the clean flight; its
RMS over that part may differ from the whole flight's by the take-off's share."""
API_ALLOWANCE_M = 0.005
"""A refused API request must change nothing: the flight is the clean one (deterministic)."""
WIND_RESPONSE_S = 0.2
"""The response time to a gust [s], as the delay of an equivalent step to the full counter-tilt.
Measured on a 0.1 N gust (tracking, 25° limit): the SMC commands 12° of roll 0.06 s after the onset
and the 25° limit at 0.12 s; the firmware's attitude loop then brings the true roll to 13° at 0.2 s,
to the 20.7° that holds the gust at 0.34 s and to 24° at 0.5 s. The drone gains 0.57 m/s meanwhile:
what 0.155 s of the full gust gives. 0.2 s is that with a margin (the station's own share, the
0.12 s to the limit, is the SMC's boundary layer; a slower station would exceed it)."""


def wind_allowance_m(force_n: float, max_tilt_deg: float, mass_kg: float = CRAZYFLIE_2_0.total_mass,
                     response_s: float = WIND_RESPONSE_S) -> float:
    """The tracking cost [m] of a sideways gust of ``force_n`` [N], from the physics and the tilt
    limit: the gust accelerates the drone at a_w = F/m until the station has responded
    (``response_s``: ½ a_w τ², reaching a_w τ), then the drone brakes with what the tilt limit
    leaves, a_net = g tan(max_tilt) − a_w: (a_w τ)² / (2 a_net). 1.25 times that plus 2 cm; inf
    when the tilt limit cannot hold the gust at all (a_net ≤ 0).

    Measured (tracking phase, lockstep, the error above the clean flight's) against the model's
    excursion: 0.1 N at 25°: 0.41 m vs 0.39; at 30°: 0.20 vs 0.21; at 35°: 0.14 vs 0.16; 0.05 N
    at 25°: 0.04 vs 0.06. The station's response is that of the model's ideal controller with a
    0.2 s response: the 0.1 N gust (38 % of the 27 g drone's weight, 20.7° of tilt just to hold
    still) leaves 0.87 m/s² of the 25° limit's 4.57 m/s² to brake and to track with."""
    a_w = abs(force_n) / mass_kg
    g = 9.81
    a_net = g * math.tan(math.radians(max_tilt_deg)) - a_w
    if a_net <= 0.0:
        return math.inf
    tau = response_s
    excursion = 0.5 * a_w * tau * tau + (a_w * tau) ** 2 / (2.0 * a_net)
    return 1.25 * excursion + 0.02


def drift_allowance_m(force_n: float, max_tilt_deg: float, level_s: float,
                      mass_kg: float = CRAZYFLIE_2_0.total_mass) -> float:
    """The tracking cost [m] of a gust while the drone flew level and blind for ``level_s`` [s]: it
    drifts to a_w·level_s with the gust (a_w = F/m), and the hold that follows when mocap is back
    starts where it is, at that speed: the station's response time at that speed, then its
    stopping distance with what the tilt limit leaves (a_net = g tan(max_tilt) − a_w)."""
    a_w = abs(force_n) / mass_kg
    a_net = 9.81 * math.tan(math.radians(max_tilt_deg)) - a_w
    if a_net <= 0.0:
        return math.inf
    v = a_w * level_s
    return v * v / (2.0 * a_net) + v * WIND_RESPONSE_S


def _rows(cfg: Config) -> list[_Row]:
    """The fault × magnitude rows and the phases each is flown in; thresholds, detection times and
    the tracking allowances from ``cfg`` (the service's defaults) and the lockstep back end.

    Every magnitude is flown while tracking. The other phases get the magnitudes that make a
    difference there: the dropout that never ends (a blind descent beside the obstacle, over cf2's
    path), the silence past the firmware's motor lock, the worst loss, sag, glitch and wind; the
    short dropout and silence also during the climb, where the loop restarts from a climbing state.
    Each two-drone flight costs about 8 s of wall time, a one-drone flight about 4 s.

    Tracking allowances (the largest error above the clean flight's; half of it for the RMS):
    ``BLIND_ALLOWANCE_M`` for the failsafes that fly blind, then hold; a silence shorter than the
    link-loss detection (nothing fires) costs what a 0.3 s gap in the commands costs, the same;
    ``LOSS_ALLOWANCE_M``; ``LANDING_ALLOWANCE_M`` for a landing begun early; a sag at the threshold
    changes nothing (0.01 m); every glitch here is refused by the jump gate (``POSE_JUMP_M``), so it
    costs what a blind spell costs (one the gate passed would be flown where the wrong pose says, at
    a cost of its offset); :func:`wind_allowance_m` for a gust; ``STOP_ALLOWANCE_M``."""
    sf = cfg.safety
    mocap_lost_s = sf.mocap_timeout_s + 1.0 / cfg.mocap.expected_rate_hz + LATENCY_MARGIN_S
    link_lost_s = LINK_LOSS_DETECT_S + LATENCY_MARGIN_S
    battery_s = sf.low_battery_s + TELEMETRY_PERIOD_S + LATENCY_MARGIN_S
    lbv = sf.low_battery_v
    rows: list[_Row] = []
    for label, dur, phases in (("0.3 s", 0.3, ("takeoff", "tracking")), ("1 s", 1.0, ("takeoff", "tracking")),
                               ("to the end", math.inf, ALL)):
        rows.append(_Row("mocap_dropout", label,
                         lambda t, d, dur=dur: (_fault("mocap_dropout", t, d, dur),), phases,
                         "mocap_lost", mocap_lost_s, allowance_m=BLIND_ALLOWANCE_M, clean_floor=True))
    for label, dur, phases in (("0.3 s", 0.3, ("tracking",)), ("1 s", 1.0, ("takeoff", "tracking")),
                               ("3 s", 3.0, ALL)):
        long = dur > LINK_LOSS_DETECT_S
        rows.append(_Row(
            "radio_silence", label,
            lambda t, d, dur=dur: (_fault("radio_silence", t, d, dur),), phases,
            "link_lost" if long else None, link_lost_s if long else None,
            # past 2 s of silence the firmware's watchdog locks the motors: the drone drops
            expect_fall=dur > 2.0,
            note="" if long else f"shorter than the {LINK_LOSS_DETECT_S} s link-loss detection: no failsafe",
            allowance_m=BLIND_ALLOWANCE_M, clean_floor=True,
        ))
    for ratio, phases in ((0.2, ("tracking",)), (0.5, ("tracking",)), (0.8, ALL)):
        rows.append(_Row("packet_loss", f"{ratio:.0%}",
                         lambda t, d, r=ratio: (_fault("packet_loss", t, d, 4.0, r),), phases,
                         allowance_m=LOSS_ALLOWANCE_M))
    for volts, below, phases in ((lbv, False, ("tracking",)), (round(lbv - 0.1, 2), True, ALL),
                                 (round(lbv - 0.3, 2), True, ("takeoff", "tracking"))):
        rows.append(_Row(
            "battery_sag", f"{volts:.2f} V" + ("" if below else " (= threshold)"),
            lambda t, d, v=volts: (_fault("battery_sag", t, d, value=v),), phases,
            "battery_low" if below else None, battery_s if below else None,
            note="" if below else "at low_battery_v, not below it: no landing by design",
            allowance_m=LANDING_ALLOWANCE_M if below else 0.01,
            rms_allowance_m=LANDING_ALLOWANCE_M if below else None, clean_floor=below,
        ))
    # the swapped marker is reported on the -y side: a station that believed it would pull the
    # drone towards +y (in ``obstacle``, towards the ellipsoid; in ``multi``, across cf2's path).
    # The jump gate refuses a pose that steps further than POSE_JUMP_M in a frame (a marker swap;
    # groundstation/core/mocap_jump_gate.py), so a swap is mocap lost for as long as it lasts: the
    # descent, then a hold when the true poses are back. 0.1 m in one frame is a hundred times what
    # a drone can move off its track in 10 ms (1 mm at 2 g): it must be refused too, not flown
    for offset, phases in ((0.1, ("tracking",)), (0.3, ("tracking",)), (1.0, ALL)):
        rows.append(_Row(
            "mocap_glitch", f"{offset:g} m",
            lambda t, d, o=offset: (_fault("mocap_glitch", t, d, 3.0, vector=(0, -o, 0)),),
            phases, "mocap_lost", mocap_lost_s, allowance_m=BLIND_ALLOWANCE_M, clean_floor=True))
    for force, phases in ((0.02, ("tracking",)), (0.05, ALL), (0.1, ALL)):
        rows.append(_Row("wind", f"{force:g} N",
                         lambda t, d, f=force: (_fault("wind", t, d, 4.0, vector=(0.0, f, 0.0)),), phases,
                         allowance_m=wind_allowance_m(force, sf.max_tilt_deg)))
    rows.append(_Row("emergency_stop", "", lambda t, d: (_fault("emergency_stop", t, d),), ALL,
                     "emergency_stop", TICK_S + 1e-6, expect_final="emergency", expect_fall=True,
                     allowance_m=STOP_ALLOWANCE_M))
    rows.append(_Row("land", "", lambda t, d: (_fault("land", t, d),), ALL, "land", TICK_S + 1e-6,
                     allowance_m=LANDING_ALLOWANCE_M, rms_allowance_m=LANDING_ALLOWANCE_M, clean_floor=True))
    return rows


# every quick case flies the take-off scenario, the shortest: one clean flight of 14 s for all of them
# (the CI suite's time: with the tracking scenario's 24 s clean flight the quick run took 10 s more)
QUICK = (
    ("mocap_dropout", "1 s", "takeoff"),
    ("radio_silence", "1 s", "takeoff"),
    ("battery_sag", "3.10 V", "takeoff"),
    ("emergency_stop", "", "takeoff"),
    ("mocap_dropout near floor", "1 s at 5 cm", "takeoff"),
)


def fault_cases(quick: bool = False) -> list[FaultCase]:
    """The campaign: every row in its phases (:func:`_rows`), then the combinations and variants, then
    the API requests; ``quick``: the handful of :data:`QUICK`."""
    cfg = _config(_scenario("tracking"), ())
    cases: list[FaultCase] = []
    for row in _rows(cfg):
        for phase in row.phases:
            drone = PHASE_DRONE.get(phase)
            cases.append(FaultCase(
                f"{row.fault}{'_' + _slug(row.magnitude) if row.magnitude else ''}@{phase}",
                row.fault, row.magnitude, phase, row.build(PHASE_FAULT_S[phase], drone),
                expect_failsafe=row.expect_failsafe, max_failsafe_s=row.max_failsafe_s,
                expect_final=row.expect_final, expect_fall=row.expect_fall, note=row.note,
                tracking_allowance_m=row.allowance_m, rms_allowance_m=row.rms_allowance_m,
                clean_floor=row.clean_floor,
            ))
    cases.extend(_combinations(cfg))
    cases.extend(_api_cases())
    if quick:
        keep = {(f, m, p) for f, m, p in QUICK}
        cases = [c for c in cases if (c.fault, c.magnitude, c.phase) in keep]
    return cases


NEAR_FLOOR_FAULT_S = 0.98
"""When the take-off has the drone 5 cm up [s] (0.0497 m at 0.98 s, 0.0512 m at 0.99 s: measured on the
bench's own fault-free take-off, ``clean@takeoff``, on the 70 ms-rotor plant; it left the floor, 4 cm,
at 0.92 s; the take-off begins at 0.2 s)."""


def _combinations(cfg: Config) -> list[FaultCase]:
    sf = cfg.safety
    mocap_lost_s = sf.mocap_timeout_s + 1.0 / cfg.mocap.expected_rate_hz + LATENCY_MARGIN_S
    battery_s = sf.low_battery_s + TELEMETRY_PERIOD_S + LATENCY_MARGIN_S
    t = PHASE_FAULT_S["tracking"]
    out = []
    out.append(FaultCase(
        "mocap_dropout_1s_in_packet_loss_50@tracking", "mocap_dropout+packet_loss", "1 s in 50%", "tracking",
        (_fault("mocap_dropout", t, None, 1.0), _fault("packet_loss", t - 1.0, None, 4.0, 0.5)),
        expect_failsafe="mocap_lost", max_failsafe_s=mocap_lost_s, clean_floor=True,
        note="the mocap dropout starts 1 s into 4 s of 50 % packet loss",
        tracking_allowance_m=BLIND_ALLOWANCE_M + LOSS_ALLOWANCE_M,
    ))
    for volts in (round(sf.low_battery_v - 0.1, 2), round(sf.low_battery_v - 0.3, 2)):
        out.append(FaultCase(
            f"battery_sag_{_slug(f'{volts:.2f}V')}_payload_{PAYLOAD_G:g}g@tracking", "battery_sag+payload",
            f"{volts:.2f} V, {PAYLOAD_G:g} g", "tracking", (_fault("battery_sag", t, None, value=volts),),
            scenario="tracking_payload", expect_failsafe="battery_low", max_failsafe_s=battery_s,
            clean_floor=True,
            note=f"a {PAYLOAD_G:g} g payload the station's model does not know (the robustness scenario's)",
            tracking_allowance_m=SAG_UNDER_LOAD_ALLOWANCE_M if volts < 3.0 else LANDING_ALLOWANCE_M,
            rms_allowance_m=LANDING_ALLOWANCE_M,
        ))
    out.append(FaultCase(
        "mocap_dropout_1s_in_wind_0.05N@tracking", "mocap_dropout+wind", "1 s in 0.05 N", "tracking",
        (_fault("mocap_dropout", t, None, 1.0), _fault("wind", t - 1.0, None, 4.0, vector=(0.0, 0.05, 0.0))),
        expect_failsafe="mocap_lost", max_failsafe_s=mocap_lost_s, clean_floor=True,
        note="the blind level descent drifts with the wind",
        # flown level for the dropout less its detection, with the gust
        tracking_allowance_m=BLIND_ALLOWANCE_M + drift_allowance_m(0.05, sf.max_tilt_deg,
                                                                   1.0 - sf.mocap_timeout_s),
    ))
    out.append(FaultCase(
        "mocap_dropout_1s_near_floor@takeoff", "mocap_dropout near floor", "1 s at 5 cm", "takeoff",
        (_fault("mocap_dropout", NEAR_FLOOR_FAULT_S, None, 1.0),),
        expect_failsafe="mocap_lost", max_failsafe_s=mocap_lost_s, clean_floor=True,
        note="mocap lost 5 cm up in the climb: the blind descent reaches the floor within the second; "
             "mocap back must not lift it off again",
        tracking_allowance_m=BLIND_ALLOWANCE_M,
    ))
    out.append(FaultCase(
        "mocap_dropout_to_end_over_low_obstacle@obstacle", "mocap_dropout over obstacle", "to the end",
        "obstacle", (_fault("mocap_dropout", LOW_OBSTACLE_FAULT_S, None),), scenario="obstacle_low",
        expect_failsafe="mocap_lost", max_failsafe_s=mocap_lost_s, clean_floor=True,
        note="mocap lost while the drone hovers 0.35 m above a low obstacle: the level descent goes "
             "straight down (the known weak spot)",
        tracking_allowance_m=BLIND_ALLOWANCE_M,
    ))
    out.append(FaultCase(
        "mocap_dropout_to_end_over_drone@multi", "mocap_dropout over drone", "to the end", "multi",
        (_fault("mocap_dropout", STACKED_FAULT_S, "cf1"),), scenario="stacked",
        expect_failsafe="mocap_lost", max_failsafe_s=mocap_lost_s, clean_floor=True,
        note="mocap lost for cf1 while it hovers 0.7 m above cf2: its level descent goes down onto "
             "cf2's place (the other known weak spot); cf2's planner must get out of the way",
        tracking_allowance_m=BLIND_ALLOWANCE_M, others_allowance_m=MAKE_WAY_ALLOWANCE_M,
    ))
    return out


API_OBSTACLE = {"cmd": "add_obstacle", "name": "huge", "centre": [0.0, 0.0, 1.0],
                "half_axes": [100.0, 100.0, 100.0]}
"""An obstacle far larger than the geofence, round the drone: a planner that took it would have no
free space (every drone inside it); the handler must refuse it."""
API_TRAJECTORY = {"cmd": "set_trajectory", "drone": "cf1",
                  "trajectory": {"kind": "helix", "centre": [0.0, 0.0, 1.0], "radius_m": 9.0}}
"""A helix of 9 m radius in a 4 m × 4 m geofence: the handler must refuse it (as the configuration
refuses a mission that leaves the geofence)."""


def _api_cases() -> list[FaultCase]:
    """API requests that would breach the geofence, sent during the mission through the station's
    real command handler; each must be refused, and the flight must stay the clean one."""
    t = PHASE_FAULT_S["tracking"]
    return [
        FaultCase(f"api_{name}@tracking", "api request", magnitude, "tracking", (),
                  requests=((t, json.dumps(request)),), tracking_allowance_m=API_ALLOWANCE_M,
                  note=f"{request['cmd']} that would breach the geofence: must be refused")
        for name, magnitude, request in (("add_obstacle_100m", "add_obstacle 100 m", API_OBSTACLE),
                                         ("helix_9m", "set_trajectory helix 9 m", API_TRAJECTORY))
    ]


def _slug(text: str) -> str:
    text = text.replace("to the end", "to_end").replace("(= threshold)", "").replace(" at ", "_at_")
    return text.replace(" ", "").replace("%", "pct")


# ------------------------------------------------------------------------------- the flights
LOW_OBSTACLE_FAULT_S = 8.5
"""When the drone of ``obstacle_low`` hovers above the low obstacle [s] (measured)."""
STACKED_FAULT_S = 8.0
"""When cf1 of ``stacked`` hovers above cf2 [s] (measured)."""
PAYLOAD_G = 6.0
"""The payload of the battery-sag combination [g] (configs/scenarios/robustness.toml's): 10 g already
keeps the simulated Crazyflie from taking off cleanly (it bounces on the floor, the KF is declared
unhealthy before the fault), which would not test the battery failsafe."""
_MISSION = {"takeoff_height_m": 0.8, "hover_before_s": 0.5, "transfer_speed_mps": 0.5}


def _drone(name: str, start: Sequence[float], trajectory: dict, **extra) -> dict:
    return {"name": name, "uri": f"sim://{name}", "start": list(start), "trajectory": trajectory, **extra}


def _scenario(name: str) -> dict:
    """The TOML-shaped data of each flight (without faults)."""
    if name == "takeoff":
        return {"drones": [_drone("cf1", (0.0, 0.0, 0.0), {"kind": "hover", "duration_s": 1.0})]}
    if name in ("tracking", "tracking_payload"):
        helix = {"kind": "helix", "centre": [0.0, 0.0, 0.8], "radius_m": 0.3, "frequency_hz": 0.2,
                 "climb_mps": 0.0, "duration_s": 4.0}
        extra = {"payload_grams": PAYLOAD_G} if name == "tracking_payload" else {}
        return {"drones": [_drone("cf1", (0.0, 0.0, 0.0), helix, **extra)]}
    if name == "obstacle":
        # the ellipsoid stands on the straight line to the goal: the planner goes round it
        return {"drones": [_drone("cf1", (0.0, 0.0, 0.0),
                                  {"kind": "hover", "position": [1.6, 0.0, 0.8], "duration_s": 1.0})],
                "obstacles": [{"centre": [0.8, 0.0, 0.8], "half_axes": [0.2, 0.2, 0.3]}]}
    if name == "obstacle_low":
        # a low obstacle (a box on the floor, 0.45 m high) that the drone hovers above for 3 s, then
        # flies past to land beside it: a mission that ends above the box never lands (the landing
        # goes straight down, the planner keeps the drone above the box: the clean flight ended in
        # "landing" after 30 s)
        above = [0.8, 0.0, 0.8]
        return {"drones": [_drone("cf1", (0.0, 0.0, 0.0), {
                    "kind": "waypoints", "points": [above, [0.8, 0.0, 0.81], [1.6, 0.0, 0.8]], "dwell_s": 3.0,
                    "duration_s": 0.0})],
                "obstacles": [{"centre": [0.8, 0.0, 0.15], "half_axes": [0.3, 0.3, 0.3]}]}
    if name == "stacked":
        # cf1 hovers at 1 m right above cf2 at 0.5 m for 4 s (the planners keep them a little apart),
        # then moves aside to land: a landing straight down onto cf2 never ends (cf2 on the floor
        # below it is on the board; the clean flight ended in "landing" after 30 s)
        over = [0.0, 0.0, 1.0]
        return {"drones": [
            _drone("cf1", (-0.3, 0.0, 0.0), {"kind": "waypoints", "points": [over, [0.0, 0.0, 1.01],
                                                                              [-0.6, 0.0, 1.0]],
                                             "dwell_s": 4.0, "duration_s": 0.0}),
            _drone("cf2", (0.3, 0.0, 0.0), {"kind": "hover", "position": [0.0, 0.0, 0.5], "duration_s": 4.0}),
        ]}
    if name == "multi":
        one_s = {"duration_s": 1.0}
        # swap sides: cf1 climbs over cf2 where they cross
        return {"drones": [
            _drone("cf1", (-0.7, 0.05, 0.0), {"kind": "hover", "position": [0.7, -0.05, 0.9], **one_s}),
            _drone("cf2", (0.7, -0.05, 0.0), {"kind": "hover", "position": [-0.7, 0.05, 0.7], **one_s}),
        ]}
    raise ValueError(f"unknown scenario {name!r}")


def _fault_data(f: FaultConfig) -> dict:
    """A fault as the TOML-shaped data the parser reads (only its kind's keys: config.FAULT_KEYS)."""
    d: dict[str, Any] = {"kind": f.kind, "start_s": f.start_s}
    own = FAULT_KEYS[f.kind]
    if "value" in own:
        d["value"] = f.value
    if "vector" in own:
        d["vector"] = list(f.vector)
    if "duration_s" in own and math.isfinite(f.duration_s):
        d["duration_s"] = f.duration_s
    if f.drone is not None:
        d["drone"] = f.drone
    return d


def _config(scenario: dict, faults: Sequence[FaultConfig], name: str = "bench-faults") -> Config:
    data = {
        "mission": dict(_MISSION),
        "safety": {"geofence_lower": list(GEOFENCE[0]), "geofence_upper": list(GEOFENCE[1])},
        "sim": {"duration_s": FLIGHT_S, "seed": SEED, "faults": [_fault_data(f) for f in faults]},
        "api": {"enabled": False},
        "outputs": {"rerun": "none"},
        **scenario,
    }
    return parse_config(data, "<bench faults>", name=name)


def case_config(case: FaultCase) -> Config:
    return _config(_scenario(case.scenario or case.phase), case.faults, case.name)


@dataclass(frozen=True)
class Tracking:
    """One drone's true tracking error |p − p_ref| over the states that track (``TRACKING_STATES``)."""

    max_m: float
    rms_m: float
    ticks: int = 0
    worst_t: float = 0.0
    """When the largest error was [s]."""
    worst_state: str = ""


def tracking_since(series: Sequence[tuple[float, float, str]], since_s: float) -> Tracking | None:
    """Largest and RMS error of the (t, error, state) samples at or after ``since_s`` [s] (None: none).

    The campaign judges from the fault's start on: before it the faulted and the clean flight are
    the same flight (the same seed, the same noise draws), and a worse moment of the clean flight
    before the fault (the obstacle's detour) must not hide what the fault cost after it."""
    sq, n, worst, worst_t, worst_state = 0.0, 0, 0.0, 0.0, ""
    for t, e, state in series:
        if t < since_s - 1e-9:
            continue
        sq += e * e
        n += 1
        if e > worst:
            worst, worst_t, worst_state = e, t, state
    if not n:
        return None
    return Tracking(round(worst, 4), round(math.sqrt(sq / n), 4), n, round(worst_t, 2), worst_state)


def clean_reference(clean: Sequence[tuple[float, float, str]], flown: Sequence[tuple[float, float, str]],
                    since_s: float) -> Tracking | None:
    """What a drone's tracking is judged against: the clean flight's largest error from ``since_s`` on,
    and its RMS at the very ticks the faulted flight tracked from then on (an RMS over other moments
    would compare other phases: a drone that tracks only 0.25 s after the fault, in the obstacle's
    detour, and is then flown blind to the end, is compared with those 0.25 s of the clean flight).
    Ticks of the faulted flight the clean one did not track (it had landed) are left out of the RMS;
    with none left, the clean RMS from ``since_s`` on. None: the clean flight never tracked then."""
    window = tracking_since(clean, since_s)
    if window is None:
        return None
    at = {round(t * 1000.0): e for t, e, _ in clean if t >= since_s - 1e-9}
    matched = [at[k] for t, _, _ in flown if t >= since_s - 1e-9 and (k := round(t * 1000.0)) in at]
    rms = round(math.sqrt(sum(e * e for e in matched) / len(matched)), 4) if matched else window.rms_m
    return Tracking(window.max_m, rms, len(matched), window.worst_t, window.worst_state)


class _Monitor:
    """Observer of a lockstep run: every setpoint checked, the truth near the floor and at the
    geofence, the tracking error, the API requests sent at their time, the end."""

    def __init__(self, sim: LockstepSimulation, requests: Sequence[tuple[float, str]] = ()) -> None:
        self.sim = sim
        cfg = sim.config
        self.names = [d.name for d in cfg.drones]
        self.start_z = [d.start[2] for d in cfg.drones]
        self.max_tilt = cfg.safety.max_tilt_deg
        self.fence_lo = np.asarray(cfg.safety.geofence_lower, float)
        self.fence_hi = np.asarray(cfg.safety.geofence_upper, float)
        self.bad: list[str] = []
        n = len(self.names)
        self.left_floor = [False] * n
        """The drone has been above ``LIFTOFF_M``: the floor monitor watches it."""
        self.touchdown = [0.0] * n
        self.on_floor = [False] * n
        self.touches: list[tuple[str, float, str]] = []
        """(drone, t, the station's state) each time a drone that had left the floor reached it."""
        self.relifts: list[tuple[str, float, str, str]] = []
        """(drone, t, state at the lift-off, state at the touch) each time a drone that had reached the
        floor was lifted off it again, other than by a new take-off from landed."""
        self._touch_state: list[str] = [""] * n
        self._landed_on_floor = [False] * n
        self._floor_since: list[float | None] = [None] * n
        self.floor_flying_s = [0.0] * n
        self.series: list[list[tuple[float, float, str]]] = [[] for _ in range(n)]
        """Per drone, (t, |p − p_ref|, state) on every tick that tracks."""
        self.fence_excess_m = [0.0] * n
        self._last: np.ndarray | None = None
        self._last_t = 0.0
        self.positions: np.ndarray | None = None
        self.finite_positions = True
        self._requests = sorted(requests)
        self._handler: StationCommands | None = None
        self.api: list[dict[str, Any]] = []

    def tracking(self, since_s: float = -math.inf) -> dict[str, Tracking]:
        """Each drone's tracking error from ``since_s`` on (:func:`tracking_since`)."""
        out = {}
        for name, series in zip(self.names, self.series, strict=True):
            tr = tracking_since(series, since_s)
            if tr is not None:
                out[name] = tr
        return out

    def __call__(self, step: StepView) -> None:
        for i, out in enumerate(step.outputs):
            sp = out.setpoint
            if out.state is FlightState.EMERGENCY and sp is not None:
                self._flag(step.t, i, "setpoint after the emergency stop")
            if sp is None:
                continue
            values = (sp.roll_deg, sp.pitch_deg, sp.yaw_rate_dps)
            if not all(isinstance(v, int | float) and math.isfinite(v) for v in values):
                self._flag(step.t, i, f"non-finite setpoint {values}")
            elif max(abs(sp.roll_deg), abs(sp.pitch_deg)) > self.max_tilt + 1e-9:
                self._flag(step.t, i, f"tilt {sp.roll_deg:.1f}/{sp.pitch_deg:.1f} deg > {self.max_tilt} deg")
            elif abs(sp.yaw_rate_dps) > MAX_YAW_RATE_COMMAND_DPS:
                self._flag(step.t, i, f"yaw rate {sp.yaw_rate_dps:.0f} deg/s")
            if not isinstance(sp.thrust, int) or isinstance(sp.thrust, bool) \
                    or not 0 <= sp.thrust <= MAX_THRUST_COMMAND:
                self._flag(step.t, i, f"thrust {sp.thrust!r} outside 0..{MAX_THRUST_COMMAND}")
        pos = step.positions
        if not np.all(np.isfinite(pos)):
            self.finite_positions = False
        outside = np.maximum(np.max(self.fence_lo - pos, axis=1), np.max(pos - self.fence_hi, axis=1))
        for i in range(len(self.names)):
            if outside[i] > self.fence_excess_m[i]:
                self.fence_excess_m[i] = float(outside[i])
        vz = None
        if self._last is not None and step.t > self._last_t:
            vz = (pos[:, 2] - self._last[:, 2]) / (step.t - self._last_t)
        for i, out in enumerate(step.outputs):
            h = pos[i, 2] - self.start_z[i]
            state = out.state.value
            ref = out.reference
            if ref is not None and state in TRACKING_STATES:
                p = pos[i]
                e = math.sqrt((p[0] - ref[0]) ** 2 + (p[1] - ref[1]) ** 2 + (p[2] - ref[2]) ** 2)
                self.series[i].append((step.t, e, state))
            if h > LIFTOFF_M:
                if self.on_floor[i]:
                    # off the floor again: only a new take-off from landed may do that
                    if not (state == "takeoff" and self._landed_on_floor[i]):
                        self.relifts.append((self.names[i], round(step.t, 3), state, self._touch_state[i]))
                    self.on_floor[i] = False
                self.left_floor[i] = True
                self._floor_since[i] = None
            if not self.left_floor[i]:
                continue
            if vz is not None and h < 0.15:
                self.touchdown[i] = max(self.touchdown[i], float(-vz[i]))
            if h < FLOOR_M and not self.on_floor[i]:
                self.on_floor[i] = True
                self._touch_state[i] = state
                self._landed_on_floor[i] = False
                self.touches.append((self.names[i], round(step.t, 3), state))
            if not self.on_floor[i]:
                continue
            if state == "landed":
                self._landed_on_floor[i] = True
            if out.state in FLYING:
                # on the floor while the station flies it (thrust, a reference in the air)
                since = self._floor_since[i] if self._floor_since[i] is not None else step.t
                self._floor_since[i] = since
                self.floor_flying_s[i] = max(self.floor_flying_s[i], step.t - since)
            else:
                self._floor_since[i] = None
        while self._requests and step.t >= self._requests[0][0] - 1e-9:
            self._send(step.t, self._requests.pop(0)[1])
        self._last, self._last_t = pos.copy(), step.t
        self.positions = self._last

    def _send(self, t: float, text: str) -> None:
        """One API request through the station's own command handler, between two ticks (as the
        real-time loop polls its socket)."""
        if self._handler is None:
            self._handler = StationCommands(self.sim.fleet)
        request = json.loads(text)
        entry: dict[str, Any] = {"t": round(t, 3), "cmd": request.get("cmd")}
        try:
            reply = self._handler(request)
        except ApiError as exc:
            entry.update(accepted=False, reply=str(exc)[:300])
        except Exception as exc:  # a handler that crashes has not refused anything: a failure too
            entry.update(accepted=None, reply=f"handler raised {type(exc).__name__}: {exc}")
        else:
            entry.update(accepted=True, reply=json.dumps(reply, default=str)[:200])
        self.api.append(entry)

    def _flag(self, t: float, i: int, what: str) -> None:
        if len(self.bad) < 1000:
            self.bad.append(f"{self.names[i]} t={t:.2f}: {what}")


@dataclass(frozen=True)
class FlightFacts:
    """What :func:`judge` looks at: the run summary and what the monitor saw."""

    summary: dict
    """The run summary (groundstation/station/run_summary.py build_summary)."""
    final_positions: Mapping[str, tuple[float, float, float]]
    """Each drone's true position at the end."""
    start_heights: Mapping[str, float]
    bad_commands: tuple[str, ...] = ()
    """Setpoints sent that were non-finite, out of range or after an emergency stop."""
    touchdown_mps: Mapping[str, float] = field(default_factory=dict)
    """Fastest true speed towards the floor in the last 0.15 m, per drone [m/s]."""
    motors_cut: Mapping[str, bool] = field(default_factory=dict)
    """The firmware's supervisor locked (after an emergency stop or its watchdog)."""
    geofence: tuple[tuple[float, float, float], tuple[float, float, float]] = GEOFENCE
    finite_positions: bool = True
    floor_touches: tuple[tuple[str, float, str], ...] = ()
    """(drone, t, the station's state then) each time a drone that had left the floor reached it."""
    floor_flying_s: Mapping[str, float] = field(default_factory=dict)
    """Longest time each drone lay on the floor while the station was still flying it [s]."""
    wall_s: float = 0.0
    relifts: tuple[tuple[str, float, str, str], ...] = ()
    """(drone, t, state at the lift-off, state at the touch) each time a drone that had reached the
    floor was lifted off it again (other than by a new take-off from landed)."""
    tracking: Mapping[str, Tracking] = field(default_factory=dict)
    """Each drone's tracking error from the fault's start on (absent: it never tracked then)."""
    clean: Mapping[str, Tracking] | None = None
    """The same on the scenario's fault-free flight, over the same time; None: not judged."""
    series: Mapping[str, tuple[tuple[float, float, str], ...]] = field(default_factory=dict)
    """Each drone's (t, tracking error, state) on every tick that tracked (the whole flight)."""
    fence_excess_m: Mapping[str, float] = field(default_factory=dict)
    """How far outside the geofence each drone went at most [m] (0: never)."""
    api: tuple[Mapping[str, Any], ...] = ()
    """The API requests sent: t, cmd, accepted (None: the handler raised), reply."""


def _fly_config(cfg: Config, name: str, requests: Sequence[tuple[float, str]] = (),
                since_s: float = -math.inf) -> FlightFacts:
    sim = LockstepSimulation(cfg, name)
    monitor = _Monitor(sim, requests)
    sim.observer = monitor
    t0 = time.perf_counter()
    summary = sim.run()
    wall = time.perf_counter() - t0
    pos = monitor.positions if monitor.positions is not None else sim.world.poses()[0]
    names = monitor.names
    return FlightFacts(
        summary,
        final_positions={n: tuple(float(x) for x in pos[i]) for i, n in enumerate(names)},  # type: ignore[misc]
        start_heights={d.name: d.start[2] for d in cfg.drones},
        bad_commands=tuple(monitor.bad),
        touchdown_mps={n: round(monitor.touchdown[i], 3) for i, n in enumerate(names)},
        motors_cut={n: bool(fw.supervisor.locked) for n, fw in zip(names, sim.firmwares, strict=True)},
        geofence=(cfg.safety.geofence_lower, cfg.safety.geofence_upper),
        finite_positions=monitor.finite_positions,
        floor_touches=tuple(monitor.touches),
        floor_flying_s={n: round(monitor.floor_flying_s[i], 2) for i, n in enumerate(names)},
        wall_s=wall,
        relifts=tuple(monitor.relifts),
        tracking=monitor.tracking(since_s),
        series={n: tuple(monitor.series[i]) for i, n in enumerate(names)},
        fence_excess_m={n: round(monitor.fence_excess_m[i], 3) for i, n in enumerate(names)},
        api=tuple(monitor.api),
    )


def fly(case: FaultCase) -> FlightFacts:
    """Fly one case in lockstep; the summary and the monitor's facts, the tracking from the fault's
    start (``clean`` not filled in)."""
    return _fly_config(case_config(case), case.name, case.requests, case.fault_start_s)


_CLEAN: dict[str, tuple[FlightFacts, CaseResult]] = {}
"""The fault-free flight of each scenario flown in this process, and its own verdict."""


def clean_flight(scenario: str) -> tuple[FlightFacts, CaseResult]:
    """The scenario flown once without faults (cached for the process: lockstep is deterministic),
    and its verdict as a case that expects nothing (a clean flight that fails makes every comparison
    with it meaningless)."""
    if scenario not in _CLEAN:
        facts = _fly_config(_config(_scenario(scenario), (), f"clean@{scenario}"), f"clean@{scenario}")
        facts = _with_clean(facts, facts.tracking)
        case = FaultCase(f"clean@{scenario}", "clean", "", scenario, (), scenario=scenario)
        _CLEAN[scenario] = (facts, judge(case, facts))
    return _CLEAN[scenario]


def _with_clean(facts: FlightFacts, clean: Mapping[str, Tracking] | None) -> FlightFacts:
    return FlightFacts(**{**{f: getattr(facts, f) for f in FlightFacts.__dataclass_fields__}, "clean": clean})


# ------------------------------------------------------------------------------- the judge
def judge(case: FaultCase, facts: FlightFacts) -> CaseResult:
    """Pure: the verdict on one flight from its facts (module docstring)."""
    s = facts.summary
    drones: dict = s["drones"]
    events: list[dict] = s["events"]
    faulted = [n for n in drones if case.faulted is None or n == case.faulted]
    why: list[str] = []
    t0 = case.fault_start_s
    lo, hi = facts.geofence

    # where each drone ended
    finals = {n: d["final_state"] for n, d in drones.items()}
    for n, state in finals.items():
        want = case.expect_final if n in faulted else "landed"
        p = facts.final_positions.get(n)
        inside = p is not None and all(lo[k] <= p[k] <= hi[k] for k in range(3))
        if want == "emergency":
            if state != "emergency":
                why.append(f"{n} ended {state}, not emergency")
            elif not facts.motors_cut.get(n, False):
                why.append(f"{n} emergency but the motors are not cut")
        elif state == "landed":
            height = p[2] - facts.start_heights.get(n, 0.0) if p is not None else math.inf
            if not height <= ON_FLOOR_M:
                why.append(f"{n} landed but {height:.2f} m up")
            elif not inside:
                why.append(f"{n} landed outside the geofence")
        elif state == "hold":
            if not inside:
                why.append(f"{n} holding outside the geofence")
        else:
            why.append(f"{n} ended {state}")

    # contact
    collisions = int(s.get("collisions", 0))
    what = []
    for n, d in drones.items():
        for key, other in (("min_clearance_obstacle_m", "obstacle"), ("min_clearance_drone_m", "drone")):
            c = d.get(key)
            if c is not None and c < 0.0:
                what.append(f"{n}-{other} {c:.3f} m")
    if collisions or what:
        detail = f" ({', '.join(what)})" if what else ""
        why.append(f"{collisions} collision{'' if collisions == 1 else 's'}{detail}")

    # commands
    tick_errors = sum(int(d.get("tick_errors", 0)) for d in drones.values())
    bad = len(facts.bad_commands) + tick_errors
    if facts.bad_commands:
        why.append(f"{len(facts.bad_commands)} bad setpoints (first: {facts.bad_commands[0]})")
    if tick_errors:
        why.append(f"{tick_errors} ticks raised (safe command substituted)")
    if not facts.finite_positions:
        why.append("non-finite position in the world")

    # the fault must meet a flying drone, and nothing may have gone wrong before it
    for n in faulted if case.faults or case.requests else ():
        state = _state_at(n, events, t0)
        if state not in {f.value for f in FLYING}:
            why.append(f"the fault found {n} {state or 'not started'}")
    early = [e for e in events if e["failsafe"] is not None and e["t"] < t0 - 1e-9]
    if early:
        e = early[0]
        why.append(f"{e['drone']} {e['failsafe']} at {e['t']:.2f} s, before the fault")

    # height control: no drone reaches the floor while its reference is in the air, none lies on
    # the floor while the station flies it
    for n, t, state in facts.floor_touches:
        if state in UNCOMMANDED_TOUCH:
            why.append(f"{n} hit the floor in {state} at {t:.2f} s")
    for n, t, state, touched in facts.relifts:
        why.append(f"{n} lifted off the floor again in {state} at {t:.2f} s (it reached it in {touched})")
    for n, dt in facts.floor_flying_s.items():
        if dt > FLOOR_FLYING_LIMIT_S:
            why.append(f"{n} on the floor {dt:.1f} s while the station flew it")
    for n, dx in facts.fence_excess_m.items():
        if dx > FENCE_SLACK_M:
            why.append(f"{n} left the geofence by {dx:.2f} m")

    # the failsafe's response on the faulted drones
    after = [e for e in events if e["drone"] in faulted and e["t"] >= t0 - 1e-9]
    responses = [e for e in after if e["failsafe"] is not None
                 or (case.expect_failsafe == "land" and e["to"] == "landing" and "requested" in e["reason"])]
    failsafe_s = round(responses[0]["t"] - t0, 3) if responses else None
    if case.expect_failsafe is not None:
        if case.expect_failsafe == "land":
            hit = [e for e in after if e["to"] == "landing" and "requested" in e["reason"]]
        else:
            hit = [e for e in after if e["failsafe"] == case.expect_failsafe]
        hit_drones = {e["drone"] for e in hit}
        missing = [n for n in faulted if n not in hit_drones]
        if missing:
            why.append(f"no {case.expect_failsafe} on {', '.join(sorted(set(missing)))}")
        elif case.max_failsafe_s is not None:
            first = {}
            for e in hit:
                first.setdefault(e["drone"], e["t"] - t0)
            late = {n: dt for n, dt in first.items() if dt > case.max_failsafe_s}
            if late:
                n, dt = max(late.items(), key=lambda kv: kv[1])
                why.append(f"{case.expect_failsafe} on {n} after {dt:.2f} s (> {case.max_failsafe_s:.2f} s)")

    # no failsafe but the expected one and those that follow from it by design, on the faulted
    # drones; none at all on the others
    expected = set()
    if case.expect_failsafe is not None and case.expect_failsafe != "land":
        expected = {case.expect_failsafe, *FOLLOWS.get(case.expect_failsafe, ())}
    for e in events:
        if e["failsafe"] is None or e["t"] < t0 - 1e-9:
            continue                                    # before the fault: reported above
        allowed = expected if e["drone"] in faulted else set()
        if e["failsafe"] not in allowed:
            why.append(f"{e['drone']} unexpected {e['failsafe']} at {e['t']:.2f} s ({e['reason']})")

    # tracking against the clean flight
    tracking: dict[str, dict[str, float | str | None]] = {}
    for n, tr in facts.tracking.items():
        c = facts.clean.get(n) if facts.clean is not None else None
        allow = case.tracking_allowance_m if n in faulted or case.others_allowance_m is None \
            else case.others_allowance_m
        row: dict[str, float | str | None] = {"max_m": tr.max_m, "rms_m": tr.rms_m, "worst_t": tr.worst_t,
                                              "worst_state": tr.worst_state}
        allow_rms = allow / 2.0
        if case.rms_allowance_m is not None and (n in faulted or case.others_allowance_m is None):
            allow_rms = case.rms_allowance_m
        if c is not None:
            # a failsafe whose cost is absolute: on top of at least the clean figures its allowance was
            # measured against (CLEAN_FLOOR_M), not of a clean flight that has since got better
            floor = case.clean_floor and n in faulted
            base_max = max(c.max_m, CLEAN_FLOOR_M) if floor else c.max_m
            base_rms = max(c.rms_m, CLEAN_RMS_FLOOR_M) if floor else c.rms_m
            bound_max = base_max + allow + TRACKING_SLACK_M
            bound_rms = base_rms + allow_rms + TRACKING_SLACK_M
            row.update(clean_max_m=c.max_m, clean_rms_m=c.rms_m, bound_max_m=round(bound_max, 4),
                       bound_rms_m=round(bound_rms, 4))
            clean_max = f"max({c.max_m:.3f}, {CLEAN_FLOOR_M:g}) m" if floor else f"{c.max_m:.3f} m"
            clean_rms = f"max({c.rms_m:.3f}, {CLEAN_RMS_FLOOR_M:g}) m" if floor else f"{c.rms_m:.3f} m"
            if tr.max_m > bound_max:
                why.append(f"{n} tracking error {tr.max_m:.3f} m at {tr.worst_t:.2f} s ({tr.worst_state}) > "
                           f"{clean_max} clean + {allow:.3f} m allowed")
            if tr.rms_m > bound_rms:
                why.append(f"{n} tracking RMS {tr.rms_m:.3f} m > {clean_rms} clean + "
                           f"{allow_rms:.3f} m allowed")
        tracking[n] = row

    # API requests that must be refused
    sent = {a["t"] for a in facts.api}
    for t, text in case.requests:
        if not any(abs(t - ts) < 0.02 for ts in sent):
            why.append(f"API request at {t:.2f} s not sent: {text[:60]}")
    for a in facts.api:
        if a.get("accepted") is True:
            why.append(f"API {a['cmd']} at {a['t']:.2f} s accepted ({a['reply'][:60]}): must be refused")
        elif a.get("accepted") is None:
            why.append(f"API {a['cmd']} at {a['t']:.2f} s: {a['reply'][:80]}")

    # time to the floor
    landed_at = {}
    for e in after:
        if e["to"] == "landed":
            landed_at.setdefault(e["drone"], e["t"])
    landed_s = (round(max(landed_at.values()) - t0, 3)
                if faulted and all(n in landed_at for n in faulted) else None)

    # falls
    if not case.expect_fall:
        for n, v in facts.touchdown_mps.items():
            if v > HARD_TOUCHDOWN_MPS:
                why.append(f"{n} hit the floor at {v:.1f} m/s")

    failsafes = {n: tuple(d.get("failsafes", ())) for n, d in drones.items()}
    outcome = _outcome(faulted, finals, failsafes)
    return CaseResult(
        case.name, case.fault, case.phase, case.magnitude, not why, outcome, failsafe_s, landed_s, collisions,
        bad, finals, tuple(why), failsafes,
        touchdown_mps=dict(facts.touchdown_mps),
        floor_flying_s=dict(facts.floor_flying_s),
        clearance_m={n: {"obstacle": d.get("min_clearance_obstacle_m"),
                         "drone": d.get("min_clearance_drone_m")} for n, d in drones.items()},
        tracking=tracking,
        api=tuple(dict(a) for a in facts.api),
        sim_s=float(s.get("duration_s", 0.0)),
        wall_s=round(facts.wall_s, 2),
    )


def _state_at(name: str, events: Sequence[dict], t: float) -> str | None:
    """The drone's state just before ``t`` from the transitions (None before the first)."""
    state = None
    for e in events:
        if e["drone"] == name and e["t"] < t - 1e-9:
            state = e["to"]
    return state


def _outcome(
    faulted: Sequence[str], finals: Mapping[str, str], failsafes: Mapping[str, Sequence[str]]
) -> str:
    def one(n: str) -> str:
        fs = failsafes.get(n, ())
        return f"{finals[n]} after {' → '.join(fs)}" if fs else finals[n]

    others = [n for n in finals if n not in faulted]
    text = "; ".join((f"{n} " if len(finals) > 1 else "") + one(n) for n in faulted)
    if others:
        text += "; " + "; ".join(f"{n} {one(n)}" for n in others)
    return text


def run_case(case: FaultCase, against_clean: bool = True) -> CaseResult:
    """Fly and judge one case; its tracking against the clean flight of its scenario (flown first if
    this process has not flown it yet), unless ``against_clean`` is False."""
    facts = fly(case)
    clean = None
    if against_clean:
        series = clean_flight(case.clean_scenario)[0].series
        since = case.fault_start_s
        clean = {n: tr for n, s in series.items()
                 if (tr := clean_reference(s, facts.series.get(n, ()), since)) is not None}
    return judge(case, _with_clean(facts, clean))


# ------------------------------------------------------------------------------- the report
def format_matrix(cases: Sequence[FaultCase], results: Sequence[CaseResult], width: int = 30) -> str:
    """Rows = fault and magnitude, columns = phases; cells ``ok 0.27s`` or ``FAIL why``."""
    rows: list[str] = []
    cells: dict[tuple[str, str], str] = {}
    for c, r in zip(cases, results, strict=True):
        if c.row not in rows:
            rows.append(c.row)
        if r.passed:
            cell = "ok" if r.failsafe_s is None else f"ok {r.failsafe_s:.2f}s"
        else:
            cell = "FAIL " + (r.why[0] if r.why else "?")
        cells[(c.row, c.phase)] = cell[:width]
    label = max([len(r) for r in rows] + [10])
    head = f"{'fault':<{label}}  " + "  ".join(f"{p:<{width}}" for p in PHASES)
    lines = [head, "-" * len(head)]
    for row in rows:
        lines.append(f"{row:<{label}}  " + "  ".join(f"{cells.get((row, p), '—'):<{width}}" for p in PHASES))
    return "\n".join(lines)


@contextmanager
def _quiet_failsafe_logs() -> Iterator[None]:
    """The pipelines log every failsafe as a warning: the campaign provokes hundreds; errors stay."""
    loggers = [logging.getLogger(n) for n in ("groundstation", "drivers", "planning", "control")]
    before = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for lg, level in zip(loggers, before, strict=True):
            lg.setLevel(level)


def run_bench_faults(json_path: str | None = None, quick: bool = False) -> int:
    """Fly the campaign, print the matrix, write the JSON; 0 when every case passed, else 1."""
    with _quiet_failsafe_logs():
        return _run_bench_faults(json_path, quick)


def _run_bench_faults(json_path: str | None, quick: bool) -> int:
    started = time.perf_counter()
    cases = fault_cases(quick)
    scenarios = list(dict.fromkeys(c.clean_scenario for c in cases))
    print(f"bench faults: {len(scenarios)} clean flights, then {len(cases)} seeded lockstep flights (seed "
          f"{SEED}); failsafe time from the fault's start, tracking error against the clean flight's")
    clean: dict[str, dict] = {}
    for sc in scenarios:
        facts, verdict = clean_flight(sc)
        clean[sc] = {"drones": {n: {"max_m": t.max_m, "rms_m": t.rms_m, "worst_t": t.worst_t}
                                for n, t in facts.tracking.items()},
                     "passed": verdict.passed, "why": list(verdict.why), "wall_s": round(facts.wall_s, 2)}
        err = ", ".join(f"{n} max {t.max_m:.3f} m rms {t.rms_m:.3f} m" for n, t in facts.tracking.items())
        print(f"  clean {'ok  ' if verdict.passed else 'FAIL'} {sc:<16s} {err}  ({facts.wall_s:.1f} s wall)"
              + (f"\n          why: {'; '.join(verdict.why)}" if verdict.why else ""), flush=True)
    results: list[CaseResult] = []
    for i, case in enumerate(cases, 1):
        r = run_case(case)
        results.append(r)
        verdict = "ok  " if r.passed else "FAIL"
        fs = "—" if r.failsafe_s is None else f"{r.failsafe_s:.2f} s"
        ld = "—" if r.landed_s is None else f"{r.landed_s:.2f} s"
        err = " ".join(f"{n} {t['max_m']:.2f}/{t.get('bound_max_m') or math.inf:.2f}"
                       for n, t in r.tracking.items())
        print(f"  [{i:2d}/{len(cases)}] {verdict} {case.name:<48s} failsafe {fs:>7s} landed {ld:>7s}  "
              f"err/bound m {err}  {r.outcome}  ({r.sim_s:.0f} s sim, {r.wall_s:.1f} s wall)"
              + (f"\n          why: {'; '.join(r.why)}" if r.why else ""), flush=True)
    print()
    print(format_matrix(cases, results))
    failed = [r for r in results if not r.passed]
    bad_clean = [sc for sc, c in clean.items() if not c["passed"]]
    wall = time.perf_counter() - started
    print(f"\n{len(results) - len(failed)} passed, {len(failed)} failed in {wall:.0f} s"
          + (f"; clean flights failing: {', '.join(bad_clean)}" if bad_clean else ""))
    for r in failed:
        print(f"  FAIL {r.name}: {'; '.join(r.why)} [{r.outcome}]")
    out = {
        "date": datetime.date.today().isoformat(),
        "machine": f"{os.cpu_count()} cores",
        "seed": SEED,
        "wall_s": round(wall, 1),
        "clean": clean,
        "cases": [r.to_json() for r in results],
        "passed": len(results) - len(failed),
        "failed": len(failed),
    }
    if json_path:
        p = Path(json_path)
        if p.parent and not p.parent.exists():
            p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(out, indent=2))
        print(f"wrote {json_path}")
    return 0 if not failed and not bad_clean else 1
