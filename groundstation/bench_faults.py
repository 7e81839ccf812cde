"""``groundstation bench faults``: a seeded fault campaign in the lockstep simulator.

Every failsafe of the service (groundstation/flight_state.py) is provoked with the faults the
lockstep back end can inject (groundstation/lockstep_sim.py), at several magnitudes, in four flight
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
observer (:class:`_Monitor`) that checks every setpoint sent and the true height, and judged by
the pure function :func:`judge` on the run summary and the monitor's facts. A case passes when

* every drone ends where it should: landed and on the floor, or holding inside the geofence
  (``emergency`` with the motors cut after an emergency stop);
* nothing touched: no drone-obstacle or drone-drone contact (the summary's ``collisions``);
* no setpoint was non-finite or out of range: roll and pitch within ``safety.max_tilt_deg``, yaw
  rate within the protocol's limit, thrust an integer 0..60000, none after an emergency stop; a
  tick that raised counts too (its command was replaced by the safe one);
* the fault met a flying drone, no failsafe fired before it, and the failsafe the fault calls for
  fired on the faulted drones in time (detection time + ``LATENCY_MARGIN_S``);
* height was kept: no drone reached the floor while its reference was in the air (take-off,
  mission, hold), none lay on the floor for more than ``FLOOR_FLYING_LIMIT_S`` while the station
  still flew it, and none hit the floor faster than ``HARD_TOUCHDOWN_MPS`` unless the motors are cut
  by design (emergency stop, a radio silence past the firmware's watchdog).

JSON (``--json PATH``)::

    {"date", "machine", "wall_s", "passed": n, "failed": n,
     "cases": [{"name", "fault", "phase", "magnitude", "passed", "outcome", "failsafe_s",
                "landed_s", "collisions", "bad_commands", "final_states", "why", "failsafes",
                "touchdown_mps", "floor_flying_s", "clearance_m", "sim_s", "wall_s"}]}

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

from drivers.crazyradio.messages import MAX_THRUST_COMMAND, MAX_YAW_RATE_COMMAND_DPS
from groundstation.config import Config, FaultConfig, parse_config
from groundstation.flight_state import FLYING, FlightState
from groundstation.lockstep_sim import LINK_LOSS_DETECT_S, TELEMETRY_PERIOD_S, LockstepSimulation, StepView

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
A normal landing hits the floor at about 1.1 m/s: the station cuts the thrust at 6 cm
(drone_pipeline.LANDED_HEIGHT_M) while descending at 0.2 m/s."""
ON_FLOOR_M = 0.1
"""A landed drone is at most this high above its start at the end of the run [m]."""
FLOOR_M = 0.02
"""A drone this close to its start height, after having flown, is on the floor [m]."""
FLOOR_FLYING_LIMIT_S = 3.0
"""The longest a drone may lie on the floor while the station still flies it [s]: a blind descent
waits ``1.5 s`` (flight_state's margin) plus its acceleration phase after reaching the floor."""
UNCOMMANDED_TOUCH = ("takeoff", "mission", "hold")
"""States whose reference is in the air: reaching the floor in one is a loss of height control."""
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

    @property
    def fault_start_s(self) -> float:
        return self.faults[0].start_s

    @property
    def faulted(self) -> str | None:
        """The drone the faults hit (None: every drone)."""
        return self.faults[0].drone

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


def _rows(cfg: Config) -> list[_Row]:
    """The fault × magnitude rows and the phases each is flown in; thresholds and detection times
    from ``cfg`` (the service's defaults) and the lockstep back end.

    Every magnitude is flown while tracking. The other phases get the magnitudes that make a
    difference there: the dropout that never ends (a blind descent beside the obstacle, over cf2's
    path), the silence past the firmware's motor lock, the worst loss, sag, glitch and wind; the
    short dropout and silence also during the climb, where the loop restarts from a climbing state.
    Each two-drone flight costs about 8 s of wall time, a one-drone flight about 4 s."""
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
                         "mocap_lost", mocap_lost_s))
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
        ))
    for ratio, phases in ((0.2, ("tracking",)), (0.5, ("tracking",)), (0.8, ALL)):
        rows.append(_Row("packet_loss", f"{ratio:.0%}",
                         lambda t, d, r=ratio: (_fault("packet_loss", t, d, 4.0, r),), phases))
    for volts, below, phases in ((lbv, False, ("tracking",)), (round(lbv - 0.1, 2), True, ALL),
                                 (round(lbv - 0.3, 2), True, ("takeoff", "tracking"))):
        rows.append(_Row(
            "battery_sag", f"{volts:.2f} V" + ("" if below else " (= threshold)"),
            lambda t, d, v=volts: (_fault("battery_sag", t, d, value=v),), phases,
            "battery_low" if below else None, battery_s if below else None,
            note="" if below else "at low_battery_v, not below it: no landing by design",
        ))
    # the swapped marker is reported on the -y side: a station that believed it would pull the
    # drone towards +y (in ``obstacle``, towards the ellipsoid; in ``multi``, across cf2's path).
    # The jump gate refuses the swapped poses (groundstation/mocap_jump_gate.py), so a swap is mocap
    # lost for as long as it lasts: the descent, then a hold when the true poses are back
    for offset, phases in ((0.3, ("tracking",)), (1.0, ALL)):
        rows.append(_Row(
            "mocap_glitch", f"{offset:g} m",
            lambda t, d, o=offset: (_fault("mocap_glitch", t, d, 3.0, vector=(0, -o, 0)),),
            phases, "mocap_lost", mocap_lost_s))
    for force, phases in ((0.02, ("tracking",)), (0.05, ALL)):
        rows.append(_Row("wind", f"{force:g} N",
                         lambda t, d, f=force: (_fault("wind", t, d, 4.0, vector=(0.0, f, 0.0)),), phases))
    rows.append(_Row("emergency_stop", "", lambda t, d: (_fault("emergency_stop", t, d),), ALL,
                     "emergency_stop", TICK_S + 1e-6, expect_final="emergency", expect_fall=True))
    rows.append(_Row("land", "", lambda t, d: (_fault("land", t, d),), ALL, "land", TICK_S + 1e-6))
    return rows


QUICK = (
    ("mocap_dropout", "1 s", "tracking"),
    ("radio_silence", "1 s", "tracking"),
    ("battery_sag", "3.10 V", "takeoff"),
    ("emergency_stop", "", "tracking"),
    ("mocap_dropout+packet_loss", "1 s in 50%", "tracking"),
)


def fault_cases(quick: bool = False) -> list[FaultCase]:
    """The campaign: every row in its phases (:func:`_rows`), then the combinations; ``quick``: the
    handful of :data:`QUICK`."""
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
            ))
    cases.extend(_combinations(cfg))
    if quick:
        keep = {(f, m, p) for f, m, p in QUICK}
        cases = [c for c in cases if (c.fault, c.magnitude, c.phase) in keep]
    return cases


def _combinations(cfg: Config) -> list[FaultCase]:
    sf = cfg.safety
    mocap_lost_s = sf.mocap_timeout_s + 1.0 / cfg.mocap.expected_rate_hz + LATENCY_MARGIN_S
    battery_s = sf.low_battery_s + TELEMETRY_PERIOD_S + LATENCY_MARGIN_S
    t = PHASE_FAULT_S["tracking"]
    out = []
    out.append(FaultCase(
        "mocap_dropout_1s_in_packet_loss_50@tracking", "mocap_dropout+packet_loss", "1 s in 50%", "tracking",
        (_fault("mocap_dropout", t, None, 1.0), _fault("packet_loss", t - 1.0, None, 4.0, 0.5)),
        expect_failsafe="mocap_lost", max_failsafe_s=mocap_lost_s,
        note="the mocap dropout starts 1 s into 4 s of 50 % packet loss",
    ))
    for volts in (round(sf.low_battery_v - 0.1, 2), round(sf.low_battery_v - 0.3, 2)):
        out.append(FaultCase(
            f"battery_sag_{_slug(f'{volts:.2f}V')}_payload_{PAYLOAD_G:g}g@tracking", "battery_sag+payload",
            f"{volts:.2f} V, {PAYLOAD_G:g} g", "tracking", (_fault("battery_sag", t, None, value=volts),),
            scenario="tracking_payload", expect_failsafe="battery_low", max_failsafe_s=battery_s,
            note=f"a {PAYLOAD_G:g} g payload the station's model does not know (the robustness scenario's)",
        ))
    out.append(FaultCase(
        "mocap_dropout_1s_in_wind_0.05N@tracking", "mocap_dropout+wind", "1 s in 0.05 N", "tracking",
        (_fault("mocap_dropout", t, None, 1.0), _fault("wind", t - 1.0, None, 4.0, vector=(0.0, 0.05, 0.0))),
        expect_failsafe="mocap_lost", max_failsafe_s=mocap_lost_s,
        note="the blind level descent drifts with the wind",
    ))
    out.append(FaultCase(
        "mocap_dropout_to_end_over_low_obstacle@obstacle", "mocap_dropout over obstacle", "to the end",
        "obstacle", (_fault("mocap_dropout", LOW_OBSTACLE_FAULT_S, None),), scenario="obstacle_low",
        expect_failsafe="mocap_lost", max_failsafe_s=mocap_lost_s,
        note="mocap lost while the drone hovers 0.35 m above a low obstacle: the level descent goes "
             "straight down (the known weak spot)",
    ))
    out.append(FaultCase(
        "mocap_dropout_to_end_over_drone@multi", "mocap_dropout over drone", "to the end", "multi",
        (_fault("mocap_dropout", STACKED_FAULT_S, "cf1"),), scenario="stacked",
        expect_failsafe="mocap_lost", max_failsafe_s=mocap_lost_s,
        note="mocap lost for cf1 while it hovers 0.7 m above cf2: its level descent goes down onto "
             "cf2's place (the other known weak spot); cf2's planner must get out of the way",
    ))
    return out


def _slug(text: str) -> str:
    text = text.replace("to the end", "to_end").replace("(= threshold)", "")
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
        # a low obstacle (a box on the floor, 0.45 m high) that the drone hovers above
        return {"drones": [_drone("cf1", (0.0, 0.0, 0.0),
                                  {"kind": "hover", "position": [0.8, 0.0, 0.8], "duration_s": 3.0})],
                "obstacles": [{"centre": [0.8, 0.0, 0.15], "half_axes": [0.3, 0.3, 0.3]}]}
    if name == "stacked":
        # cf1 hovers at 1 m right above cf2 at 0.5 m (the planners keep them a little apart)
        four_s = {"duration_s": 4.0}
        return {"drones": [
            _drone("cf1", (-0.3, 0.0, 0.0), {"kind": "hover", "position": [0.0, 0.0, 1.0], **four_s}),
            _drone("cf2", (0.3, 0.0, 0.0), {"kind": "hover", "position": [0.0, 0.0, 0.5], **four_s}),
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
    d: dict[str, Any] = {"kind": f.kind, "start_s": f.start_s, "value": f.value, "vector": list(f.vector)}
    if math.isfinite(f.duration_s):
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


class _Monitor:
    """Observer of a lockstep run: every setpoint checked, the truth near the floor, the end."""

    def __init__(self, sim: LockstepSimulation) -> None:
        self.sim = sim
        cfg = sim.config
        self.names = [d.name for d in cfg.drones]
        self.start_z = [d.start[2] for d in cfg.drones]
        self.max_tilt = cfg.safety.max_tilt_deg
        self.bad: list[str] = []
        n = len(self.names)
        self.airborne = [False] * n
        self.touchdown = [0.0] * n
        self.on_floor = [False] * n
        self.touches: list[tuple[str, float, str]] = []
        """(drone, t, the station's state) each time a drone that had flown reached the floor."""
        self._floor_since: list[float | None] = [None] * n
        self.floor_flying_s = [0.0] * n
        self._last: np.ndarray | None = None
        self._last_t = 0.0
        self.positions: np.ndarray | None = None
        self.finite_positions = True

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
        if self._last is not None and step.t > self._last_t:
            vz = (pos[:, 2] - self._last[:, 2]) / (step.t - self._last_t)
            for i in range(len(self.names)):
                h = pos[i, 2] - self.start_z[i]
                if h > 0.2:
                    self.airborne[i] = True
                elif self.airborne[i] and h < 0.15:
                    self.touchdown[i] = max(self.touchdown[i], float(-vz[i]))
        for i, out in enumerate(step.outputs):
            h = pos[i, 2] - self.start_z[i]
            if h >= FLOOR_M or not self.airborne[i]:
                self.on_floor[i], self._floor_since[i] = False, None
                continue
            if not self.on_floor[i]:
                self.on_floor[i] = True
                self.touches.append((self.names[i], round(step.t, 3), out.state.value))
            if out.state in FLYING:
                # on the floor while the station flies it (thrust, a reference in the air)
                since = self._floor_since[i] if self._floor_since[i] is not None else step.t
                self._floor_since[i] = since
                self.floor_flying_s[i] = max(self.floor_flying_s[i], step.t - since)
            else:
                self._floor_since[i] = None
        self._last, self._last_t = pos.copy(), step.t
        self.positions = pos.copy()

    def _flag(self, t: float, i: int, what: str) -> None:
        if len(self.bad) < 1000:
            self.bad.append(f"{self.names[i]} t={t:.2f}: {what}")


@dataclass(frozen=True)
class FlightFacts:
    """What :func:`judge` looks at: the run summary and what the monitor saw."""

    summary: dict
    """The run summary (groundstation/run_summary.py build_summary)."""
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
    """(drone, t, the station's state then) each time a drone that had flown reached the floor."""
    floor_flying_s: Mapping[str, float] = field(default_factory=dict)
    """Longest time each drone lay on the floor while the station was still flying it [s]."""
    wall_s: float = 0.0


def fly(case: FaultCase) -> FlightFacts:
    """Fly one case in lockstep; the summary and the monitor's facts."""
    cfg = case_config(case)
    sim = LockstepSimulation(cfg, case.name)
    monitor = _Monitor(sim)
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
    )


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
    for n in faulted:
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
    for n, dt in facts.floor_flying_s.items():
        if dt > FLOOR_FLYING_LIMIT_S:
            why.append(f"{n} on the floor {dt:.1f} s while the station flew it")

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


def run_case(case: FaultCase) -> CaseResult:
    """Fly and judge one case."""
    return judge(case, fly(case))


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
    print(f"bench faults: {len(cases)} seeded lockstep flights (seed {SEED}); failsafe time from the fault's "
          "start")
    results: list[CaseResult] = []
    for i, case in enumerate(cases, 1):
        r = run_case(case)
        results.append(r)
        verdict = "ok  " if r.passed else "FAIL"
        fs = "—" if r.failsafe_s is None else f"{r.failsafe_s:.2f} s"
        ld = "—" if r.landed_s is None else f"{r.landed_s:.2f} s"
        print(f"  [{i:2d}/{len(cases)}] {verdict} {case.name:<48s} failsafe {fs:>7s} landed {ld:>7s}  "
              f"{r.outcome}  ({r.sim_s:.0f} s sim, {r.wall_s:.1f} s wall)"
              + (f"\n          why: {'; '.join(r.why)}" if r.why else ""), flush=True)
    print()
    print(format_matrix(cases, results))
    failed = [r for r in results if not r.passed]
    wall = time.perf_counter() - started
    print(f"\n{len(results) - len(failed)} passed, {len(failed)} failed in {wall:.0f} s")
    for r in failed:
        print(f"  FAIL {r.name}: {'; '.join(r.why)} [{r.outcome}]")
    out = {
        "date": datetime.date.today().isoformat(),
        "machine": f"{os.cpu_count()} cores",
        "seed": SEED,
        "wall_s": round(wall, 1),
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
    return 0 if not failed else 1
