"""The fleet shell: the drones' pipelines and everything around them that every mode shares.

A mode is a clock and its I/O. Real time (groundstation/station/realtime_service.py), lockstep
(groundstation/station/lockstep_sim.py), replay (replay/replayer.py) and the benches each build one
:class:`FleetShell`, hand every pipeline input to :meth:`FleetShell.submit` (the one way in: the
typed messages of groundstation/core/pipeline_inputs.py), and, once per control tick, call
:meth:`FleetShell.step` with how to deliver a tick's output (to the simulated firmware, to the
radio) and what the mode knows of where the drones are (the simulated truth, or mocap).

The shell owns the agent board and the planner (inline, or its worker process), the pipelines, the
run records (per drone: tick compute times, deadline misses, tracking errors, poses, setpoints
sent and lost), the flight recorder, the clearance monitor, the observers (each gets a
:class:`StepView` after every tick), the done test and the summary. The recorder is anything with
the :class:`FleetRecorder` methods (replay/recorder.py ``FlightRecorder``): the shell hands it
every input it hands a pipeline, in the same order, then each tick's output and transitions, so a
flight log holds exactly what the pipelines saw. This module does not import ``groundstation.replay``:
replay uses the shell, never the other way round.

**Airborne** (:func:`airborne`), for the clearance monitor: a drone the station flies (a flying
state: take-off, mission, hold, landing, descent), or one whose measured height is more than
:data:`AIRBORNE_HEIGHT_M` above its start (the station has stopped flying it, after an emergency
stop or with its link lost, and it has not come down yet). "Measured": the simulated truth in
simulation, the newest mocap pose on hardware (a drone with no pose yet stands at its start).

**Done** (:meth:`FleetShell.step`'s result): every drone has landed and sent notify-stop, or is in
emergency, for more than :data:`DONE_GRACE_S` (to see it settle).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from groundstation.config.station_config import Config
from groundstation.control.vehicle.thrust_map import ThrustMap
from groundstation.core.drone_pipeline import DronePipeline
from groundstation.core.flight_state import FLYING, FlightState, Transition
from groundstation.core.pipeline_inputs import (
    GotoRequest,
    OperatorRequest,
    PipelineInput,
    PoseSample,
    Tick,
    TrajectoryRequest,
)
from groundstation.core.pipeline_outputs import TickOutput
from groundstation.planning.mpc.fleet_planner import InlinePlanner
from groundstation.planning.scene.agent_board import AgentBoard
from groundstation.station.planner_worker import PlannerProcess
from groundstation.station.run_summary import ClearanceTracker, DroneRecord, build_summary

DONE_GRACE_S = 1.5
"""The run goes on this long after every drone has landed or stopped (to see it settle)."""
AIRBORNE_HEIGHT_M = 0.05
"""Above its start by more than this [m], a drone counts as airborne whatever its state."""
PROGRESS_EVERY = 100
"""The progress callback is called on every this-many-th tick (once a second at 100 Hz)."""


def airborne(state: FlightState, height_m: float, start_height_m: float) -> bool:
    """Whether a drone is in the air for the clearance monitor (module docstring): flown by the
    station (``state`` a flying one), or measured more than :data:`AIRBORNE_HEIGHT_M` above the
    height it started at [m]."""
    return height_m > start_height_m + AIRBORNE_HEIGHT_M or state in FLYING


class FleetRecorder(Protocol):
    """What the shell records through (replay/recorder.py ``FlightRecorder``): each call only
    queues, never blocks the tick."""

    def input(self, drone: str, msg: PipelineInput) -> None:
        """One pipeline input, before the pipeline gets it."""

    def output(self, drone: str, out: TickOutput) -> None:
        """One tick's output."""

    def event(self, transition: Transition) -> None:
        """One flight-state transition."""

    def loop_timing(self, t: float, tick_ms: dict[str, float], lateness_ms: float | None) -> None:
        """Each drone's compute time on tick ``t`` [ms] and the tick's lateness (None: no wall clock)."""

    def natnet_datagram(self, data: bytes, received_s: float, channel: str) -> None:
        """A raw mocap datagram as received (the real-time station's NatNet client)."""


@dataclass(frozen=True)
class StepView:
    """What an observer (the Rerun view, the API's state publisher, a test) gets after every tick."""

    t: float
    positions: np.ndarray
    """(n, 3) [m, world]: the simulated truth in simulation, the newest mocap pose on hardware."""
    quaternions: np.ndarray
    """(n, 4) [w, x, y, z], as the positions."""
    outputs: tuple[TickOutput, ...]
    battery_v: tuple[float, ...]
    link_up: tuple[bool, ...]
    tick_ms: tuple[float, ...] = ()
    """Each pipeline's compute time on this tick [ms]."""
    mocap_age_s: tuple[float, ...] = ()
    """Age of each drone's newest pose at this tick [s] (inf before the first)."""


@dataclass(frozen=True)
class Observation:
    """What a mode knows of the drones at a tick, for the records, the clearance and the observers."""

    positions: np.ndarray
    """(n, 3) [m, world]: the truth in simulation; mocap on hardware (the start before a pose)."""
    quaternions: np.ndarray
    """(n, 4) [w, x, y, z]."""
    battery_v: tuple[float, ...]
    """Each drone's battery [V] (NaN: no reading yet)."""
    measured: tuple[bool, ...] | None = None
    """Which positions were measured (a pose arrived); None: all. Tracking errors need one."""


Deliver = Callable[[int, TickOutput], "bool | None"]
"""Sends drone ``i``'s tick output (to its firmware, or its radio link): True when the setpoint
went out, False when it was lost (no link, a radio fault), None when there was no setpoint."""


class FleetShell:
    """N drone pipelines, one agent board, one planner, and the run around them (module docstring).

    ``thrust_maps``: each drone's map, in the configuration's order. ``planner``: one already
    started on its own board (the shell then uses that board); else a worker process
    (``planner_process``, replies awaited ``planner_timeout_s``) or inline planning.
    ``planner_time_limit_s``: OSQP's per-solve limit."""

    def __init__(
        self,
        config: Config,
        thrust_maps: Sequence[ThrustMap],
        *,
        scenario: str = "",
        planner: InlinePlanner | PlannerProcess | None = None,
        planner_process: bool = False,
        planner_timeout_s: float = 60.0,
        planner_time_limit_s: float = 1.0,
        planner_tick_wait_s: float | None = None,
    ) -> None:
        maps = list(thrust_maps)
        if len(maps) != len(config.drones):
            raise ValueError(f"thrust_maps: {len(maps)} maps for {len(config.drones)} drones")
        self.config = config
        self.scenario = scenario or config.name or "sim"
        if planner is not None:
            self.board = planner.board
            self.planner = planner
        else:
            self.board = AgentBoard()
            self.planner = (PlannerProcess(self.board, timeout_s=planner_timeout_s,
                                           tick_wait_s=planner_tick_wait_s) if planner_process
                            else InlinePlanner(self.board))
        self.pipelines = [
            DronePipeline(config, d, i, maps[i], self.board, planner_time_limit_s=planner_time_limit_s,
                          planner=self.planner)
            for i, d in enumerate(config.drones)
        ]
        self.dt = 1.0 / config.station.control_rate_hz
        """The control period [s]: a tick whose lateness and compute time exceed it is a deadline miss."""
        self.records = [DroneRecord(d.name) for d in config.drones]
        self.clearance = ClearanceTracker(self.records, config.obstacles)
        self.events: list[Transition] = []
        self.recorder: FleetRecorder | None = None
        self.observers: list[Callable[[StepView], None]] = []
        self.progress: Callable[[float, float], None] | None = None
        """Called with (t, duration [s]) every :data:`PROGRESS_EVERY` ticks (:meth:`begin`)."""
        self.duration_s = 0.0
        self.steps = 0
        self._done_since: float | None = None

    def index(self, name: str) -> int:
        """Drone ``name``'s index (KeyError for a name the fleet does not have)."""
        for i, p in enumerate(self.pipelines):
            if p.name == name:
                return i
        raise KeyError(name)

    # ------------------------------------------------------------------------------ inputs
    def submit(self, i: int, msg: PipelineInput) -> TickOutput | None:
        """Hand ``msg`` to drone ``i``'s pipeline (``DronePipeline.handle``; a :class:`Tick`
        returns its output), recorded first. A goto or a trajectory the pipeline refuses (outside
        the mission: ValueError, nothing changes) is not recorded: a log holds what was accepted."""
        p = self.pipelines[i]
        if isinstance(msg, GotoRequest | TrajectoryRequest):
            out = p.handle(msg)
            if self.recorder is not None:
                self.recorder.input(p.name, msg)
            return out
        if self.recorder is not None:
            self.recorder.input(p.name, msg)
        if isinstance(msg, PoseSample):
            self.records[i].poses += 1
        return p.handle(msg)

    def request(self, command: str, drones: Sequence[int] | None = None) -> None:
        """A flight request (takeoff, land, land_now, hold, emergency_stop) to ``drones`` (indices;
        default every drone), in order."""
        for i in range(len(self.pipelines)) if drones is None else drones:
            self.submit(i, OperatorRequest(command))

    def flying(self) -> list[bool]:
        """Per drone: is the station flying it (a flying state)?"""
        return [p.state in FLYING for p in self.pipelines]

    # ------------------------------------------------------------------------------ the tick
    def begin(self, duration_s: float, progress: Callable[[float, float], None] | None = None) -> None:
        """A run of ``duration_s`` [s] begins: the step count and the done test start over."""
        self.duration_s = duration_s
        self.progress = progress
        self.steps = 0
        self._done_since = None

    def step(self, t: float, deliver: Deliver, observe: Callable[[], Observation], *,
             lateness_s: float | None = None, before_tick: Callable[[int], None] | None = None) -> bool:
        """One control tick of every drone at ``t`` [s], in the configuration's order: ``before_tick(i)``
        (the inputs that arrived for drone ``i``), its tick, timed, and ``deliver(i, out)``; then the
        records, the recorder, the clearance and the observers, from ``observe()`` (called after
        the ticks). ``lateness_s``: how late the tick started on the wall clock (None in virtual
        time). True when the run is done (module docstring)."""
        late = 0.0 if lateness_s is None else lateness_s
        outputs: list[TickOutput] = []
        tick = Tick(t)            # frozen: one message for every drone's tick
        for i, p in enumerate(self.pipelines):
            if before_tick is not None:
                before_tick(i)
            c0 = time.perf_counter()
            out = self.submit(i, tick)
            elapsed = time.perf_counter() - c0
            assert out is not None
            rec = self.records[i]
            rec.tick_s.append(elapsed)
            if late + elapsed > self.dt:
                rec.deadline_misses += 1
            sent = deliver(i, out)
            if sent is True:
                rec.setpoints_sent += 1
            elif sent is False:
                rec.setpoints_lost += 1
            self.events.extend(out.transitions)
            if self.recorder is not None:
                self.recorder.output(p.name, out)
                for tr in out.transitions:
                    self.recorder.event(tr)
            outputs.append(out)
        self.planner.flush()   # the worker's board updates of this tick, in one write
        if self.recorder is not None:
            self.recorder.loop_timing(t, {r.name: round(r.tick_s.last * 1e3, 4) for r in self.records},
                                      None if lateness_s is None else round(lateness_s * 1e3, 4))
        seen = observe()
        self._track(outputs, seen)
        heights = np.asarray(seen.positions, float)[:, 2].tolist() if self.pipelines else []
        in_air = [airborne(p.state, heights[i], float(p.drone.start[2]))
                  for i, p in enumerate(self.pipelines)]
        # the obstacles the API may have changed (one tuple shared by every pipeline)
        if self.pipelines:
            self.clearance.set_obstacles(self.pipelines[0].obstacles)
        self.clearance.update(seen.positions, in_air)
        if self.observers:
            view = StepView(
                t,
                np.array(seen.positions, float, copy=True),
                np.array(seen.quaternions, float, copy=True),
                tuple(outputs),
                tuple(seen.battery_v),
                tuple(p.link_up for p in self.pipelines),
                tuple(r.tick_s.last * 1e3 if r.tick_s.count else 0.0 for r in self.records),
                tuple(t - p.pose.t if p.pose else math.inf for p in self.pipelines),
            )
            for observer in self.observers:
                observer(view)
        if self.progress is not None and self.steps % PROGRESS_EVERY == 0:
            self.progress(t, self.duration_s)
        self.steps += 1
        return self._done(t)

    def _track(self, outputs: Sequence[TickOutput], seen: Observation) -> None:
        """Tracking error |position − reference| [m] of each drone in the mission whose position was
        measured."""
        for i, out in enumerate(outputs):
            if (out.state is FlightState.MISSION and out.reference is not None
                    and (seen.measured is None or seen.measured[i])):
                d = seen.positions[i] - np.asarray(out.reference)
                # |d| as np.linalg.norm computes it (sqrt of d·d), without its checks
                self.records[i].errors.append(math.sqrt(float(d.dot(d))))

    def _done(self, t: float) -> bool:
        if all(p.state is FlightState.EMERGENCY or (p.state is FlightState.LANDED and p.fsm.notify_sent)
               for p in self.pipelines):
            self._done_since = t if self._done_since is None else self._done_since
            return t - self._done_since > DONE_GRACE_S
        self._done_since = None
        return False

    # ------------------------------------------------------------------------------ the end
    def summary(self, mode: str, duration_s: float) -> dict:
        """The run summary (groundstation/station/run_summary.py) after ``duration_s`` [s] of ``mode``."""
        for rec, p in zip(self.records, self.pipelines, strict=True):
            rec.finish(p)
        self.clearance.flush()
        return build_summary(self.scenario, mode, duration_s, self.records, self.clearance.collisions,
                             self.events)

    def close(self) -> None:
        """Stop the planner (its worker process, if it has one)."""
        self.planner.close()
