"""One drone's pipeline, the same object in every mode (lab, real-time simulation, lockstep, replay):
the composition of its stages, wired per control tick.

Every input arrives typed through :meth:`DronePipeline.handle` (groundstation/core/pipeline_inputs.py);
a ``Tick`` at ``t`` (100 Hz by default) runs, with the newest mocap pose and telemetry handed in
before it:

1. the **estimation stage** (groundstation/core/estimation_stage.py: the position KF, Algorithm 2,
   predicting with the last command; or the ESEKF, Algorithm 1, driven by the IMU telemetry; with
   the mocap jump gate and the filter's restart rules) gives this tick's position and velocity;
2. the **flight state machine** (groundstation/core/flight_state.py) steps on the tick's health; its
   transitions choose the reference (the mission timeline, a hold, a landing) and start the stages
   (the reference model and the SMC at a take-off, the blind descent at a mocap loss);
3. the **plan scheduler** (groundstation/core/plan_scheduler.py) applies the plan submitted on the
   previous tick and, every ``control_rate / planner_rate``-th tick (staggered per drone), submits
   the next one to the obstacle MPC (Algorithm 4) against the obstacles, the geofence (6.27) and the
   other drones on the agent board;
4. the plan's velocity command u, checked by the **geofence guard** (groundstation/core/geofence_guard.py:
   the brake and the pull back inside, past the planner), drives the **reference model** (6.1)
   (planning/reference/reference_model.py), whose state is the position SMC's reference
   (P_d, V_d, V̇_d) [A-34];
5. the position SMC (3.48)–(3.59) gives the world thrust vector, the command conversion the roll,
   pitch, yaw rate and thrust command through the thrust map; the **hover thrust** it settles on is
   learned (groundstation/core/hover_thrust.py) for every open-loop command;
6. out goes a :class:`~groundstation.core.pipeline_outputs.TickOutput`: the
   :class:`~groundstation.drivers.crazyradio.messages.RpytSetpoint` (validated: never NaN, never out
   of range), the extpose at its rate, and the flags for notify-stop and emergency stop. With mocap
   lost the **failsafe descent** (groundstation/core/failsafe_descent.py) flies the drone down blind.

Pure: no sockets, no threads, no wall clock; ``t`` [s] is the caller's clock (monotonic or
simulated). Nothing raises out of :meth:`DronePipeline.tick`: an exception inside is counted, logged
rate-limited, and the tick sends the level descent command of the mocap-lost failsafe instead.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence

import numpy as np

from groundstation.config.station_config import Config, DroneConfig, TrajectoryConfig
from groundstation.control.position.command_conversion import thrust_vector_to_attitude_command
from groundstation.control.position.position_smc import (
    FALLBACK_WEIGHT_FRACTION,
    PositionReference,
    PositionSmc,
    PositionSmcGains,
)
from groundstation.control.position.rotor_lag_lead import RotorLagLead
from groundstation.control.vehicle.params import CRAZYFLIE_2_0, GRAVITY, CrazyflieParams
from groundstation.control.vehicle.thrust_map import ThrustMap
from groundstation.core.estimation_stage import EstimationStage, estimator_kind, finite_vec3
from groundstation.core.failsafe_descent import FailsafeDescent, attitude_trim
from groundstation.core.flight_state import (
    FAST_LANDING_FACTOR,
    FAST_LANDING_MAX_MPS,
    FLYING,
    TAKEOFF_ARRIVAL_M,
    FlightState,
    FlightStateMachine,
    HealthSample,
    Transition,
)
from groundstation.core.geofence_guard import FENCE_PULL_PER_S, GeofenceGuard
from groundstation.core.hover_thrust import HoverThrust
from groundstation.core.pipeline_inputs import (
    GotoRequest,
    LinkChange,
    ObstacleUpdate,
    OperatorRequest,
    PipelineInput,
    PoseSample,
    TelemetrySample,
    Tick,
    TrajectoryRequest,
)
from groundstation.core.pipeline_outputs import PipelineCounters, TickOutput
from groundstation.core.plan_scheduler import PIPELINE_INPUT_REFERENCE, PlanScheduler
from groundstation.drivers.crazyradio.messages import ZERO_SETPOINT, ExternalPose, RpytSetpoint
from groundstation.drivers.rate_limited_log import RateLimitedLog
from groundstation.planning.mpc.fleet_planner import Planner
from groundstation.planning.mpc.linear_mpc import MpcConfig
from groundstation.planning.reference.mission_timeline import (
    MissionTimeline,
    Reference,
    build_timeline,
    commanded_timeline,
    landing_reference,
)
from groundstation.planning.reference.reference_model import ReferenceModel
from groundstation.planning.reference.reference_trajectories import Hover, come_to_rest
from groundstation.planning.scene.agent_board import AgentBoard
from groundstation.planning.scene.obstacles import Ellipsoid

_log = logging.getLogger(__name__)
LANDED_HEIGHT_M = 0.06
TOUCHDOWN_SPEED_MPS = 0.05
"""A landing is done when the estimate is below ``LANDED_HEIGHT_M`` *and* sinks slower than this [m/s]:
it is on the floor (the landing's descent has stopped), so the motors stop without a drop."""
TOUCHDOWN_M = 0.002
"""... with mocap or the landing's reference at the floor (within this [m] of it)."""
TOUCHDOWN_SETTLE_S = 1.0
"""... or has been below ``LANDED_HEIGHT_M`` this long [s] (a floor mocap puts higher than the
configured start, a drone rocking on its legs)."""
HOLD_STOP_ACCEL_MPS2 = 1.0
"""Deceleration [m/s²] of the stop a hold begins with when the drone still moves (:meth:`DronePipeline.
_hold_reference`): 0.4 m/s stops in about 0.15 m; a tenth of g, well inside the tilt limit."""
HOLD_STOP_MIN_SPEED_MPS = 0.02
"""Below this speed [m/s] the hold is a plain hover where it began."""
HOLD_NO_SINK_M = 0.3
"""Within this height [m] of the floor a hold's stop does not continue downwards."""
LANDING_OVERRUN_S = 5.0
"""A landing not down this long after its reference reached the floor [s] goes on without the planner
(a planner that holds the drone up: a scene that blocks the way down, a solver gone wrong)."""
LANDING_PULL_PER_S = 1.0
"""Gain [1/s] of the planner-free landing (the planner braking): u = V_ref + k (P_ref − P_r)."""
MISSION_ARRIVAL_M = 0.15
MISSION_OVERRUN_S = 15.0
LEAD_MAX_BOOST_WEIGHTS = 0.3
"""The rotor-lag lead adds or takes at most this many times the nominal weight to the SMC's thrust
(``[[drones]] rotor_lag_s``): a transient is helped, never turned into a full-thrust kick."""
# the states the tick tells apart on every tick, as sets (a tuple of enum members is compared member
# by member; a frozenset is one hash look-up)
_SILENT = frozenset({FlightState.DISCONNECTED, FlightState.LINK_LOST})
"""Nothing is sent."""
_ON_THE_FLOOR = frozenset({FlightState.CONNECTED, FlightState.READY, FlightState.LANDED})
"""Zero thrust (notify-stop once landed)."""
_AIRBORNE = frozenset({FlightState.MISSION, FlightState.HOLD})
"""In the air under the planner: the floor is one of its planes."""


class DronePipeline:
    """Estimator → MPC → position SMC → command conversion for one drone (module docstring).

    The stages are its attributes: :attr:`estimation`, :attr:`fsm`, :attr:`scheduler`, :attr:`guard`,
    :attr:`reference_model`, :attr:`smc`, :attr:`hover_thrust` and :attr:`descent`; the pipeline holds what
    the drone is asked to fly (the mission timeline, the reference now, the API's commands) and the
    touchdown's bookkeeping, and wires them per tick."""

    def __init__(
        self,
        config: Config,
        drone: DroneConfig,
        index: int,
        thrust_map: ThrustMap,
        board: AgentBoard,
        *,
        params: CrazyflieParams = CRAZYFLIE_2_0,
        planner_time_limit_s: float = 4e-3,
        planner: Planner | None = None,
    ) -> None:
        self.config, self.drone, self.index = config, drone, index
        self.name = drone.name
        self.params = params
        self.board = board
        st, pl, safety = config.station, config.planner, config.safety
        self.dt = 1.0 / st.control_rate_hz
        self.extpose_every = round(st.control_rate_hz / st.extpose_rate_hz) if st.extpose_rate_hz > 0 else 0
        self.counters = PipelineCounters()
        self._t = 0.0
        self._tick_index = 0
        self._log = RateLimitedLog(_log, period_s=2.0, clock=lambda: self._t)
        # the stages (each module's docstring says what it holds)
        self.estimation = EstimationStage(drone.name, estimator_kind(drone), params.total_mass,
                                          drone.start[2], safety.mocap_timeout_s, self.counters, self._log)
        """Mocap and IMU in, this tick's estimate out."""
        self.fsm = FlightStateMachine(drone.name, safety, config.mission.autostart)
        self.reference_model = ReferenceModel(pl.response_lambda, self.dt)
        """(6.1) driven by the plan's command: the SMC's reference."""
        plan_every = round(st.control_rate_hz / st.planner_rate_hz)
        ts = 1.0 / st.planner_rate_hz
        mpc_config = MpcConfig(
            sample_time_s=ts,
            max_speed_mps=pl.max_speed_mps,
            max_command_mps=pl.max_speed_mps,
            time_limit_s=planner_time_limit_s,
            input_reference=PIPELINE_INPUT_REFERENCE,
        )
        lo, hi = safety.geofence_lower, safety.geofence_upper
        self.scheduler = PlanScheduler(drone.name, plan_every, index % plan_every, mpc_config,
                                       pl.initial_lambda or pl.response_lambda, config.obstacles, lo, hi,
                                       pl.estimate_lambda, planner, board, self.counters, self._log)
        """When the drone plans and what the MPC is given."""
        self.guard = GeofenceGuard(drone.name, lo, hi, ts, self.reference_model.response_lambda,
                                   mpc_config.max_command_mps, self.counters, self._log)
        """The geofence brake and the pull back inside, past the planner."""
        self.smc = PositionSmc(params, PositionSmcGains.station())
        self.thrust_lead = RotorLagLead(drone.rotor_lag_s, self.dt,
                                        LEAD_MAX_BOOST_WEIGHTS * params.total_mass * GRAVITY)
        """The rotor-lag lead between the SMC's thrust and the thrust map."""
        self.hover_thrust = HoverThrust(params.total_mass, self.dt, drone.start[2], thrust_map)
        """The hover thrust learned in flight, and the thrust map every command goes through."""
        self.descent = FailsafeDescent(
            drone.name, params.total_mass, safety.descent_speed_mps, safety.max_tilt_deg, self.hover_thrust,
            board, drone.start[2], self.guard.lo, self.guard.hi, self._log)
        """The blind descent and its sidestep."""
        # what the drone is asked to fly
        self.timeline: MissionTimeline = build_timeline(drone, config.mission)
        self._mission_end_point = tuple(float(x) for x in self.timeline(self.timeline.end_s).position)
        self._reference: Reference | None = None
        """The reference flown now (the mission timeline, a hold, a landing; None before a take-off)."""
        self._reference_t0 = 0.0
        """When [s] the reference began."""
        self._flight_t0: float | None = None
        """When the take-off began [s]."""
        self._pending_commands: list[tuple[str, object]] = []
        """The API's gotos and trajectories, applied at the next tick."""
        self._commanded_mission = False
        """True once the API gave a goto or a trajectory: the drone then flies until told to land."""
        self._landing_without_planner = False
        # the link, the floor and the touchdown
        self.telemetry: TelemetrySample | None = None
        self.link_up = False
        self._emergency_sent = False
        self._floor_z = float(drone.start[2])
        """The floor's height [m]: mocap's at the last take-off (the configured start before it)."""
        self._low_since: float | None = None
        """Since when a landing drone has been below ``LANDED_HEIGHT_M`` [s] (None: it is not)."""

    # --------------------------------------------------------------------------------- what it shows
    @property
    def state(self) -> FlightState:
        """The flight state."""
        return self.fsm.state

    @property
    def pose(self) -> PoseSample | None:
        """The newest accepted mocap pose (None before the first)."""
        return self.estimation.pose

    @property
    def obstacles(self) -> tuple[Ellipsoid, ...]:
        """The obstacles the planner avoids [m, world frame]."""
        return self.scheduler.obstacles

    @property
    def thrust_map(self) -> ThrustMap:
        """The drone's thrust map (command ↔ thrust), held by the hover-thrust stage."""
        return self.hover_thrust.thrust_map

    @property
    def hover_thrust_n(self) -> float:
        """The thrust [N, in the thrust map's units] that carries the drone, learned in flight from
        the position SMC (groundstation/core/hover_thrust.py)."""
        return self.hover_thrust.thrust_n

    # --------------------------------------------------------------------------------- inputs
    def handle(self, msg: PipelineInput) -> TickOutput | None:
        """The pipeline's one entry: every input of every mode arrives here, typed
        (groundstation/core/pipeline_inputs.py); a :class:`Tick` returns the tick's output, the others
        None. A goto or a trajectory outside the mission state raises ValueError (nothing changes)."""
        if isinstance(msg, Tick):
            return self.tick(msg.t)
        if isinstance(msg, PoseSample):
            self.on_pose(msg)
        elif isinstance(msg, TelemetrySample):
            self.on_telemetry(msg)
        elif isinstance(msg, LinkChange):
            self.set_link(msg.up)
        elif isinstance(msg, OperatorRequest):
            self.request(msg.command)
        elif isinstance(msg, ObstacleUpdate):
            self.set_obstacles(msg.obstacles)
        elif isinstance(msg, GotoRequest):
            self.goto(msg.target, msg.speed_mps)
        elif isinstance(msg, TrajectoryRequest):
            self.set_trajectory(msg.trajectory)
        else:
            raise TypeError(f"{self.name}: not a pipeline input: {type(msg).__name__}")
        return None

    def on_pose(self, pose: PoseSample) -> None:
        """The newest mocap pose (checked by the estimation stage; an accepted one also corrects the
        blind descent's vertical filter)."""
        if self.estimation.on_pose(pose):
            self.descent.on_pose(pose)

    def on_telemetry(self, sample: TelemetrySample) -> None:
        """Battery voltage (kept if plausible) and, when the log block carries them, the IMU sample
        (to the ESEKF; the KF's model does not read it)."""
        if math.isfinite(sample.battery_v) and 0.0 < sample.battery_v < 6.0:
            self.telemetry = sample
        if sample.gyro_rad_s is not None and sample.accel_mps2 is not None:
            gyro, accel = finite_vec3(sample.gyro_rad_s), finite_vec3(sample.accel_mps2)
            if gyro is None or accel is None or not math.isfinite(sample.t):
                self._log.warn("bad_imu", f"{self.name}: IMU sample rejected (not three finite numbers "
                               f"each): gyro {sample.gyro_rad_s!r}, accel {sample.accel_mps2!r}")
            else:
                self.estimation.on_imu(sample.t, gyro, accel)
                self.descent.on_imu(sample.t, gyro, accel)

    def set_link(self, up: bool) -> None:
        self.link_up = bool(up)

    def request(self, command: str) -> None:
        self.fsm.request(command)

    def set_obstacles(self, obstacles: tuple[Ellipsoid, ...]) -> None:
        """Replace the obstacles the planner avoids (from the next plan on)."""
        self.scheduler.obstacles = tuple(obstacles)

    def goto(self, target: tuple[float, float, float], speed_mps: float = 0.5) -> None:
        """Fly to ``target`` [m] from the current reference point and hover there until told otherwise
        (the mission no longer ends by itself). Only in the mission state; ValueError otherwise."""
        self._commanded("goto", (target, speed_mps))

    def set_trajectory(self, trajectory: TrajectoryConfig) -> None:
        """Replace the mission's trajectory: a move to its first point, the trajectory, then hover."""
        self._commanded("trajectory", trajectory)

    def _commanded(self, kind: str, payload) -> None:
        if self.fsm.state is not FlightState.MISSION:
            raise ValueError(f"{self.name} is {self.fsm.state.value}: {kind} needs the mission state")
        self._pending_commands.append((kind, payload))

    def commanded_timeline(self, kind: str, payload, t: float | None = None) -> MissionTimeline:
        """The reference a ``goto`` (payload (target, speed)) or a ``set_trajectory`` (payload a
        TrajectoryConfig) would fly from the current reference point at ``t`` (default: the last
        tick's time): what :meth:`_apply_commands` applies, and what the API checks first. Needs the
        mission state (ValueError otherwise)."""
        if self.fsm.state is not FlightState.MISSION or self._reference is None:
            raise ValueError(f"{self.name} is {self.fsm.state.value}: {kind} needs the mission state")
        t = self._t if t is None else t
        # from the current reference's full state (position, velocity, acceleration, yaw and its
        # rate): the joint is continuous, a goto during a turn or a move does not jerk
        now = self._reference(self._ref_time(t))
        if not math.isfinite(now.yaw_rad):
            now = dataclasses.replace(now, yaw_rad=self._heading(), yaw_rate_rps=0.0)
        if kind == "goto":
            target, speed = payload
            return commanded_timeline(now, None, target, speed)
        return commanded_timeline(now, payload, None, self.config.mission.transfer_speed_mps)

    def _apply_commands(self, t: float) -> None:
        while self._pending_commands:
            kind, payload = self._pending_commands.pop(0)
            if self.fsm.state is not FlightState.MISSION or self._reference is None:
                self.fsm.dropped += 1
                self.fsm.last_dropped = f"{kind} at {t:.2f} s: the drone is no longer in the mission " \
                                        f"({self.fsm.state.value})"
                self._log.warn("command_dropped", f"{self.name}: {self.fsm.last_dropped}")
                continue
            self._reference, self._reference_t0 = self.commanded_timeline(kind, payload, t), t
            self._commanded_mission = True

    def _ref_time(self, t: float) -> float:
        """Time [s] on the current reference at ``t``: in take-off it waits at the climb's end until
        the drone is at the take-off height (a slow climb must not start the mission's moves)."""
        tau = t - self._reference_t0
        if self.fsm.state is FlightState.TAKEOFF:
            return min(tau, self.timeline.takeoff_end_s)
        return tau

    def envelope_points(self) -> list[tuple[str, tuple[float, float, float]]]:
        """Where this drone is and where it is bound for, [(what, point [m])], for the scene checks
        (planning/reference/flight_envelope.py): an obstacle must not contain or touch any of them."""
        here = self.pose.position if self.pose is not None else self.drone.start
        points = [(f"drone {self.name!r} (now)", tuple(float(x) for x in here))]
        state = self.fsm.state
        if state in (FlightState.DISCONNECTED, FlightState.CONNECTED, FlightState.READY):
            hover = self.timeline(self.timeline.takeoff_end_s).position
            points.append((f"drone {self.name!r}'s take-off point", tuple(float(x) for x in hover)))
            points.append((f"drone {self.name!r}'s mission goal", self._mission_end_point))
        elif state in FLYING and self._reference is not None:
            ref = self._reference
            end = getattr(ref, "end_s", None)
            goal = ref(end if end is not None else self._ref_time(self._t)).position
            points.append((f"drone {self.name!r}'s goal", tuple(float(x) for x in goal)))
        return points

    # --------------------------------------------------------------------------------- the tick
    def tick(self, t: float) -> TickOutput:
        """One control tick at ``t`` [s]. Never raises (module docstring)."""
        self._t = t
        self.counters.ticks += 1
        try:
            out = self._tick(t)
        except Exception as exc:  # the loop must survive anything; the drone gets the safe command
            self.counters.tick_errors += 1
            self._log.warn(
                "tick_error",
                f"{self.name}: tick failed, level descent command sent: {type(exc).__name__}: {exc}",
                level=logging.ERROR,
            )
            out = TickOutput(t, self.fsm.state, self._safe_setpoint(), error=f"{type(exc).__name__}: {exc}")
        self._tick_index += 1
        if out.setpoint is not None:
            self.counters.setpoints += 1
        return out

    def _tick(self, t: float) -> TickOutput:
        self._apply_commands(t)
        est = self.estimation.estimate(t, self._floor_z, self.hover_thrust_n, self.fsm.state)
        health = self._health(t, est)
        transitions = tuple(self.fsm.step(health))
        for tr in transitions:
            self._on_transition(tr, est)
        state = self.fsm.state
        extpose = self._extpose()
        if state is FlightState.EMERGENCY:
            first = not self._emergency_sent
            self._emergency_sent = True
            return TickOutput(t, state, None, emergency_stop=first, transitions=transitions)
        if state in _SILENT:
            return TickOutput(t, state, None, transitions=transitions)
        if state in _ON_THE_FLOOR:
            self.scheduler.offer_floor_state(t, self._tick_index, self.pose,
                                             self.config.safety.mocap_timeout_s)
            notify = self.fsm.notify_stop_due(t)
            if self.fsm.notify_sent and not notify:
                return TickOutput(t, state, None, extpose, transitions=transitions)
            # on the floor: the floor's reaction holds the weight, so the KF's model (5.2) is told
            # "level, thrust = m g" (with 0 N it would predict a free fall into the floor)
            self.estimation.hold_command(0.0, 0.0, self.params.total_mass * GRAVITY, 0.0, False)
            return TickOutput(
                t,
                state,
                ZERO_SETPOINT,
                extpose,
                notify_stop=notify,
                transitions=transitions,
                estimate=est[0] if est else None,
            )
        if state is FlightState.DESCENT:
            return TickOutput(
                t,
                state,
                self._descent_setpoint(t),
                extpose,
                transitions=transitions,
                estimate=est[0] if est else None,
            )
        return self._closed_loop(t, est, extpose, transitions)

    # --------------------------------------------------------------------------------- helpers
    def _rotor_lag_compensated(self, t: float, thrust_vector_n: tuple[float, float, float],
                               thrust_n: float) -> tuple[float, float, float]:
        """The SMC's thrust vector [N, world] at ``t`` [s] with its magnitude ``thrust_n`` [N] through
        the rotor-lag lead (control/position/rotor_lag_lead.py), kept within the SMC's thrust limit;
        the direction, hence the attitude, is the SMC's."""
        lead = self.thrust_lead
        if not lead.active:
            return thrust_vector_n
        if thrust_n <= 0.0:
            lead.reset()
            return thrust_vector_n
        led = min(max(lead.step(t, thrust_n), 0.0), self.smc.limits.max_thrust_n)
        k = led / thrust_n
        return (thrust_vector_n[0] * k, thrust_vector_n[1] * k, thrust_vector_n[2] * k)

    def _heading(self) -> float:
        """The drone's yaw now [rad]: the newest pose's (0 before the first)."""
        return self.estimation.heading()

    def _timeline_from(self, yaw_rad: float) -> MissionTimeline:
        """The mission timeline starting at the heading ``yaw_rad`` [rad] (take-off and hover hold it;
        planning/reference/mission_timeline.py turns smoothly to the trajectory's yaw)."""
        return build_timeline(self.drone, self.config.mission, initial_yaw_rad=yaw_rad)

    def _health(self, t: float, est) -> HealthSample:
        mocap_age = t - self.pose.t if self.pose is not None else math.inf
        mocap_outside = 0.0
        if self.pose is not None and mocap_age <= self.config.safety.mocap_timeout_s:
            mocap_outside = self.guard.outside_by(self.pose.position)
        estimator_ready, estimator_healthy = self.estimation.health(t)
        height = (est[0][2] - self.drone.start[2]) if est else None
        inside = self.guard.inside(est[0]) if est else True
        flight_t = t - self._flight_t0 if self._flight_t0 is not None else -1.0
        climbed = self._flight_t0 is not None and flight_t >= self.timeline.takeoff_end_s
        # done when the drone is at the take-off height, not when the climb's clock ran out (a drone
        # that cannot lift, a payload, must not start its mission on the floor)
        climb = self.config.mission.takeoff_height_m
        at_height = height is not None and abs(height - climb) <= TAKEOFF_ARRIVAL_M
        takeoff_done = climbed and at_height
        overdue = flight_t - self.timeline.takeoff_end_s if climbed and not at_height else 0.0
        mission_done = False
        if self._flight_t0 is not None and flight_t >= self.timeline.end_s and not self._commanded_mission:
            # done when the drone is at the trajectory's last point (an avoidance detour delays it),
            # or when it has overrun the timeline by MISSION_OVERRUN_S
            last = self._mission_end_point
            near = est is not None and math.dist(est[0], last) < MISSION_ARRIVAL_M
            mission_done = near or flight_t >= self.timeline.end_s + MISSION_OVERRUN_S
        ref_height = math.inf
        if self.fsm.state is FlightState.LANDING and self._reference is not None:
            ref_height = self._reference(self._ref_time(t)).position[2] - self.drone.start[2]
        low = (
            est is not None
            and est[0][2] - self.drone.start[2] < LANDED_HEIGHT_M
            # the drone touches down a little before the descent's reference does
            and ref_height < 0.1
        )
        if not low:
            self._low_since = None
        elif self._low_since is None:
            self._low_since = t
        # down when it has stopped on the floor, not when it is low: cutting the thrust at 6 cm while
        # it still sank at the landing speed dropped it onto the floor at ~1 m/s, and the KF, told the
        # drone was on the floor, refused the fall (the touchdown restart); stopped with mocap or the
        # descent's reference at the floor (the reference slows down to rest there: stopped before,
        # the drone is still a centimetre up)
        at_floor = ref_height < TOUCHDOWN_M or (
            self.pose is not None and self.pose.position[2] - self._floor_z < TOUCHDOWN_M)
        landing_done = low and ((at_floor and abs(est[1][2]) < TOUCHDOWN_SPEED_MPS)  # type: ignore[index]
                                or t - self._low_since >= TOUCHDOWN_SETTLE_S)
        fallback_since = self.scheduler.fallback_since
        fallback_s = t - fallback_since if fallback_since is not None else 0.0
        if self.guard.brake_since is not None:
            # plans the fence brake has to overrule are no better than a planner braking to hover
            fallback_s = max(fallback_s, t - self.guard.brake_since)
        descending = self.fsm.state is FlightState.DESCENT
        return HealthSample(
            t,
            self.link_up,
            mocap_age,
            estimator_ready,
            estimator_healthy,
            self.telemetry.battery_v if self.telemetry else None,
            height,
            inside,
            fallback_s,
            takeoff_done,
            mission_done,
            landing_done,
            (self.pose.position[2] - self.drone.start[2]) if self.pose is not None else None,
            overdue,
            mocap_outside,
            descent_closed_loop=descending and self.descent.closed_loop(t),
            descent_floor=self.descent.floor_reason(t, self._floor_z) if descending else "",
        )

    # --------------------------------------------------------------------------------- transitions
    def _on_transition(self, tr: Transition, est) -> None:
        self._log.warn(
            f"state_{tr.new.value}",
            f"{self.name}: {tr.old.value} → {tr.new.value}: {tr.reason}",
            level=logging.WARNING if tr.failsafe else logging.INFO,
        )
        p = np.asarray(est[0]) if est else np.asarray(self.drone.start, float)
        v = np.asarray(est[1]) if est else np.zeros(3)
        if tr.new is tr.old is FlightState.DESCENT:
            return  # an event only (a breach during the blind descent): the descent goes on as planned
        if tr.new is FlightState.MISSION and tr.old is FlightState.TAKEOFF and self._flight_t0 is not None:
            late = tr.t - self._flight_t0 - self.timeline.takeoff_end_s
            if late > 0.0:
                # the climb took longer than planned: the mission starts from the climb's end now
                self._flight_t0 += late
                self._reference_t0 += late
        if tr.new is FlightState.TAKEOFF:
            self._flight_t0 = tr.t
            self.guard.start_flight()
            if self.pose is not None:
                self._floor_z = float(self.pose.position[2])   # where it stands: the floor for the KF
            # the mission from the heading the drone stands at (mocap's): take-off and hover hold it
            self.timeline = self._timeline_from(self._heading())
            self._mission_end_point = tuple(float(x) for x in self.timeline(self.timeline.end_s).position)
            self._reference, self._reference_t0 = self.timeline, tr.t
            self.reference_model.reset(p, np.zeros(3))
            self.smc = PositionSmc(self.params, PositionSmcGains.station())
            self.thrust_lead.reset()
            self.scheduler.start_flight(p)
        elif tr.new is FlightState.HOLD:
            if tr.old is FlightState.LINK_LOST and self.pose is not None \
                    and tr.t - self.pose.t <= self.config.safety.mocap_timeout_s:
                # back from a radio silence: the KF predicted with the last command throughout (a
                # climb, during a take-off), not what the firmware did, and its gate refused the
                # poses; hold where mocap says the drone is, at the velocity mocap shows
                v0 = self.estimation.mocap_velocity()
                self.estimation.restart_at_pose(tr.t, v0)
                p, v = np.asarray(self.pose.position, float), np.asarray(v0, float)
            self._reference, self._reference_t0 = self._hold_reference(p, v), tr.t
            if tr.old not in FLYING or tr.old is FlightState.DESCENT:
                # back from link_lost or a blind descent (the closed loop did not run): restart the
                # reference model from the estimate. Kept, its state from before the descent (a
                # climb's 0.29 m/s and u = 0.56 m/s, measured) flew the hold 0.2 m up first
                self.reference_model.reset(p, v)
        elif tr.new is FlightState.LANDING:
            floor = self.drone.start[2]
            speed = self.config.mission.landing_speed_mps
            if self.fsm.fast_landing:
                speed = max(speed, min(FAST_LANDING_FACTOR * speed, FAST_LANDING_MAX_MPS))
            # from the nearest point inside the walls and ceiling: a landing that begins outside (a
            # breach) comes back in on the way down (the fence pull drives it there)
            start = tuple(float(x) for x in self.guard.nearest_inside(p))
            # at the heading the drone has now: a landing does not turn
            self._reference = landing_reference(start, floor, speed, yaw_rad=self._heading())
            self._reference_t0 = tr.t
            self._landing_without_planner = False
        elif tr.new is FlightState.DESCENT:
            trim = attitude_trim(self.estimation.snapshot, self.estimation.converged)
            side = self.descent.begin(tr.t, est, self.pose, trim, self.obstacles)
            if side is not None:
                self.fsm.extend_descent(side.duration_s)

    # --------------------------------------------------------------------------------- flying
    def _closed_loop(self, t: float, est, extpose, transitions) -> TickOutput:
        state = self.fsm.state
        if est is None or self._reference is None:
            return TickOutput(t, state, self._safe_setpoint(), extpose, transitions=transitions)
        p, v = est
        # plan at k, apply at k+1 (groundstation/core/plan_scheduler.py): the same in every mode
        model = self.reference_model
        scheduler = self.scheduler
        plan = scheduler.apply_pending(t, self._tick_index)
        if plan is not None:
            model.command = np.asarray(plan.command, float)
        airborne = state in _AIRBORNE
        if scheduler.due(self._tick_index):
            # the take-off's window waits at the climb's end (:meth:`_ref_time`)
            cap = self.timeline.takeoff_end_s if state is FlightState.TAKEOFF else math.inf
            scheduler.submit(t, self._tick_index, np.asarray(p, float), np.asarray(v, float),
                             self.estimation.snapshot.covariance, model.command, self._reference,
                             self._reference_t0, cap, airborne)
        limit = scheduler.mpc_config.max_command_mps
        self.guard.update_pull(p)
        if self.guard.past_the_planner:
            # outside the geofence (or the planner took it out twice): the reference model is driven
            # straight back inside, past the planner, towards the reference kept inside the walls
            # and ceiling (hold: the braking point; landing: the descent from the nearest point inside)
            r = self._reference(self._ref_time(t))
            model.pull_towards(self.guard.nearest_inside(r.position), r.velocity, FENCE_PULL_PER_S,
                               limit)
        elif state is FlightState.LANDING and (scheduler.fallback_since is not None
                                               or self.guard.brake_since is not None
                                               or self._landing_overdue(t)):
            # the planner keeps braking, or has not brought the drone down in time: land without it,
            # the reference model driven straight by the landing reference (its velocity plus a pull
            # towards it), so a broken planner can never keep a drone in the air
            r = self._reference(self._ref_time(t))
            model.pull_towards(r.position, r.velocity, LANDING_PULL_PER_S, limit)
        braked = self.guard.brake(t, model, with_floor=airborne)
        if braked is not None:
            model.command = braked
        ref = model.step()
        out = self.smc.update(t, p, v, ref)
        if out.safe_fallback:
            # the SMC's level fallback is a fraction of the nominal m̄ g; the fraction of the hover
            # thrust learned in flight is what the map needs to give that fraction of the weight
            tz = FALLBACK_WEIGHT_FRACTION * self.hover_thrust_n
            out = dataclasses.replace(out, thrust_vector_n=(0.0, 0.0, tz), thrust_n=tz)
            self.thrust_lead.reset()
            thrust_vector = out.thrust_vector_n
        else:
            self.hover_thrust.learn(out, p, v, self.estimation.fresh_pose(t))
            thrust_vector = self._rotor_lag_compensated(t, out.thrust_vector_n, out.thrust_n)
        yaw = self._heading()
        ref_now = self._reference(self._ref_time(t))
        yaw_d, yaw_ff = self._yaw_reference(ref_now, yaw)
        battery = self._battery_v()
        cmd = thrust_vector_to_attitude_command(
            thrust_vector,
            yaw_d,
            yaw,
            self.thrust_map,
            battery_voltage=battery,
            max_tilt_deg=self.config.safety.max_tilt_deg,
            fallback_thrust_n=FALLBACK_WEIGHT_FRACTION * self.hover_thrust_n,
            yaw_rate_feedforward_rps=yaw_ff,
        )
        sp = RpytSetpoint(float(cmd.roll_deg), float(cmd.pitch_deg), float(cmd.yaw_rate_dps), int(cmd.thrust))
        # cflib's yaw rate sign is −(right-handed); the SMC's thrust, not the led one: the lead makes
        # the rotors deliver the SMC's thrust sooner, which is what the filter's model assumes
        self.estimation.hold_command(math.radians(cmd.roll_deg), math.radians(cmd.pitch_deg),
                                     float(out.thrust_n), -math.radians(cmd.yaw_rate_dps), True)
        ref_now = ref_now.position
        return TickOutput(
            t,
            state,
            sp,
            extpose,
            transitions=transitions,
            reference=tuple(ref_now),
            estimate=tuple(p),
            velocity=tuple(v),
            thrust_n=float(out.thrust_n),
            sliding=out.sliding,
            plan=plan,
        )

    def _yaw_reference(self, ref: PositionReference, yaw: float) -> tuple[float, float]:
        """(ψ_d [rad], ψ̇_d [rad/s]) for the command: the reference's yaw and yaw-rate feedforward. A
        non-finite yaw holds the current heading ``yaw`` (never a NaN to the command, whose fallback
        would drop the drone level at part thrust); a non-finite rate is left out."""
        yaw_d, rate = ref.yaw_rad, ref.yaw_rate_rps
        if not (isinstance(yaw_d, int | float) and math.isfinite(yaw_d)):
            self._log.warn("bad_yaw_reference", f"{self.name}: non-finite reference yaw {yaw_d!r}: "
                           "the current heading is held", level=logging.WARNING)
            return yaw, 0.0
        if not (isinstance(rate, int | float) and math.isfinite(rate)):
            self._log.warn("bad_yaw_reference", f"{self.name}: non-finite reference yaw rate {rate!r}: "
                           "left out", level=logging.WARNING)
            rate = 0.0
        return float(yaw_d), float(rate)

    def _hold_reference(self, p: np.ndarray, v: np.ndarray) -> Reference:
        """Where a hold holds: a drone still moving (after a blind spell or a radio silence it moves
        at 0.3-0.4 m/s) is brought to rest by a velocity- and acceleration-continuous stop
        (planning/reference/reference_trajectories.py ``come_to_rest``, at HOLD_STOP_ACCEL_MPS2) and held
        where that stops. A hover at the point where the hold began asked the reference model to
        turn back from 0.3 m/s at once: it overshot by about V/Λ and the drone sat 0.25 m off the
        hold point for 1.5 s (measured in ``bench faults``). No stop downwards within
        HOLD_NO_SINK_M of the floor, and the stop must end inside the geofence with 0.1 m to
        spare, else the hold is a hover at the (clipped) point where it began."""
        lo, hi = self.guard.lo + 0.1, self.guard.hi - 0.1
        here = np.clip(p, lo, hi)
        v = np.array(v, dtype=float)
        if p[2] - self.drone.start[2] < HOLD_NO_SINK_M:
            v[2] = max(v[2], 0.0)
        if float(np.linalg.norm(v)) > HOLD_STOP_MIN_SPEED_MPS and np.all(here == p):
            stop = come_to_rest(PositionReference(tuple(p), tuple(v), (0.0, 0.0, 0.0), self._heading()),
                                max_accel_mps2=HOLD_STOP_ACCEL_MPS2)
            end = np.asarray(stop.end.position, float)
            if np.all(end >= lo) and np.all(end <= hi) and end[2] - self.drone.start[2] >= HOLD_NO_SINK_M:
                rest = Hover(tuple(end), yaw_rad=self._heading())
                return MissionTimeline(((0.0, stop), (stop.duration_s, rest)), 0.0, 0.0, stop.duration_s)
        return Hover(tuple(here), yaw_rad=self._heading())

    def _landing_overdue(self, t: float) -> bool:
        """The landing has run ``LANDING_OVERRUN_S`` past its reference's end without touching down."""
        if self._reference is None:
            return False
        overdue = t - self._reference_t0 > getattr(self._reference, "duration_s", 0.0) + LANDING_OVERRUN_S
        if overdue and not self._landing_without_planner:
            self._landing_without_planner = True
            self._log.warn("landing_overdue", f"{self.name}: not down {LANDING_OVERRUN_S:g} s after the "
                           "landing's end: landing without the planner", level=logging.WARNING)
        return overdue

    # --------------------------------------------------------------------------------- open loop
    def _battery_v(self) -> float | None:
        return self.telemetry.battery_v if self.telemetry else None

    def _descent_setpoint(self, t: float) -> RpytSetpoint:
        """The blind descent's command (groundstation/core/failsafe_descent.py); the estimator is told
        what it asks of the drone."""
        sp, (roll, pitch, thrust) = self.descent.setpoint(t, self._heading(), self._battery_v())
        self.estimation.hold_command(roll, pitch, thrust, 0.0, False)
        return sp

    def _safe_setpoint(self) -> RpytSetpoint:
        """The command sent when the tick cannot compute one: level, 0.97 of the learned hover thrust
        (a slow sink, -0.3 m/s²)."""
        if self.fsm.state in FLYING:
            return RpytSetpoint(0.0, 0.0, 0.0, self.hover_thrust.command(0.97, self._battery_v()))
        return ZERO_SETPOINT

    def _extpose(self) -> ExternalPose | None:
        if not self.extpose_every or self.pose is None or self._tick_index % self.extpose_every:
            return None
        if self._t - self.pose.t > self.config.safety.mocap_timeout_s:
            return None
        try:
            pose = ExternalPose(self.pose.position, self.pose.quaternion)
        except ValueError:
            return None
        self.counters.extposes += 1
        return pose


def world_truth_pose(
    t: float, position: Sequence[float], quaternion: Sequence[float], noise_m: float, rng: np.random.Generator
) -> PoseSample:
    """A simulated mocap pose: the truth plus white position noise [m] (the lockstep back end)."""
    p = np.asarray(position, float) + (rng.normal(0.0, noise_m, 3) if noise_m > 0 else 0.0)
    q = np.asarray(quaternion, float)
    # |q| as np.linalg.norm computes it (sqrt of q·q), the division per component: the same floats
    norm = math.sqrt(float(q.dot(q)))
    x, y, z = p.tolist()
    w, qx, qy, qz = q.tolist()
    return PoseSample(t, (x, y, z), (w / norm, qx / norm, qy / norm, qz / norm))
