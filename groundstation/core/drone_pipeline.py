"""One drone's pipeline, the same object in every mode (lab, real-time simulation, lockstep, replay).

Per control tick (``tick(t)``, 100 Hz by default), with the newest mocap pose and telemetry handed
in before it:

1. the estimation stage (groundstation/core/estimation_stage.py: the position KF, Algorithm 2, predicting
   with the last command; or the ESEKF, Algorithm 1, driven by the IMU telemetry) takes a new pose;
2. the flight state machine (groundstation/core/flight_state.py) steps on the tick's health;
3. on every ``control_rate / planner_rate``-th tick (staggered per drone, so that N drones do not
   all plan on the same tick) the obstacle MPC (Algorithm 4) plans from the estimate against the
   obstacles, the geofence walls and ceiling (6.27) and the other drones on the agent board, after
   Algorithm 3 refreshed Λ̂_c when enabled;
4. its velocity command u drives the reference model V̇_r = Λ (u − V_r), Ṗ_r = V_r ((6.1), [A-34]),
   whose state is the position SMC's reference (P_d, V_d, V̇_d);
5. the position SMC (3.48)–(3.59) gives the world thrust vector, the command conversion the roll,
   pitch, yaw rate and thrust command through the thrust map (battery-compensated);
6. out goes an :class:`~groundstation.drivers.crazyradio.messages.RpytSetpoint` (validated: never NaN, never
out
   of range), the extpose at its rate, and the flags for notify-stop and emergency stop.

Pure: no sockets, no threads, no wall clock; ``t`` [s] is the caller's clock (monotonic or
simulated). Nothing raises out of :meth:`DronePipeline.tick`: an exception inside is counted, logged
rate-limited, and the tick sends the level descent command of the mocap-lost failsafe instead.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from groundstation.config.station_config import Config, DroneConfig, TrajectoryConfig, config_to_data
from groundstation.control.estimation.position_kf import PositionKf, PositionKfNoise
from groundstation.control.math.quaternion import yaw_of_unit
from groundstation.control.position.command_conversion import thrust_vector_to_attitude_command
from groundstation.control.position.position_smc import (
    FALLBACK_WEIGHT_FRACTION,
    PositionReference,
    PositionSmc,
    PositionSmcGains,
)
from groundstation.control.vehicle.params import CRAZYFLIE_2_0, CrazyflieParams
from groundstation.control.vehicle.thrust_map import ThrustMap
from groundstation.core.blind_descent import (
    FLOOR_MARGIN_M,
    SPIKE_HEIGHT_M,
    SinkRateLoop,
    VerticalImu,
    reference_step,
)
from groundstation.core.esekf_estimate import EsekfEstimate
from groundstation.core.estimation_stage import (
    GATED,
    LATE,
    RESTARTED,
    USED,
    EsekfStage,
    EstimateSnapshot,
    KfStage,
    estimator_kind,
    finite_vec3,
)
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
from groundstation.core.mission import (
    MissionTimeline,
    Reference,
    build_timeline,
    commanded_timeline,
    landing_reference,
)
from groundstation.core.mocap_jump_gate import MocapJumpGate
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
from groundstation.drivers.crazyradio.messages import ZERO_SETPOINT, ExternalPose, RpytSetpoint
from groundstation.drivers.rate_limited_log import RateLimitedLog
from groundstation.planning.mpc.linear_mpc import MpcConfig
from groundstation.planning.mpc.mpc_model import discretise
from groundstation.planning.mpc.obstacle_mpc import ObstacleMpc, ObstacleMpcConfig, ObstacleSolution
from groundstation.planning.mpc.time_constant_ekf import (
    TimeConstantEkf,
    TimeConstantEkfConfig,
    lambda_changed_enough,
)
from groundstation.planning.reference.reference_trajectories import Hover, come_to_rest
from groundstation.planning.scene.agent_board import AgentBoard
from groundstation.planning.scene.blind_sidestep import SIDESTEP_TILT_DEG, Sidestep, plan_sidestep
from groundstation.planning.scene.obstacles import (
    AgentState,
    Ellipsoid,
    Plane,
    flight_planes,
    geofence,
    self_radius,
)
from groundstation.station.planner_worker import InlinePlanner, PlannerProcess, PlanRequest

_log = logging.getLogger(__name__)
PIPELINE_INPUT_REFERENCE = "model"
"""What the MPC penalises u against (planning/mpc/linear_mpc.py): ``"model"``, the input that makes the
discretised (6.1) model with the current Λ̂_c follow the reference window's velocities, so that with no
active constraint the reference model reproduces the mission reference and the SMC gets its position,
velocity and acceleration (a_r = Λ(u − V_r)) as feedforward (issue 19 item 1; measured: the thesis
helix 8.8 → 1.1 cm RMSE in lockstep); ``"velocity"`` (V_d) lagged it by 27-29° at 0.2 Hz."""
GRAVITY = 9.81
ESTIMATOR_READY_UPDATES = 20
"""Mocap updates the KF needs before the drone counts as ready (0.2 s at 100 Hz)."""
LANDED_HEIGHT_M = 0.06
TOUCHDOWN_SPEED_MPS = 0.05
"""A landing is done when the estimate is below ``LANDED_HEIGHT_M`` *and* sinks slower than this [m/s]:
it is on the floor (the landing's descent has stopped), so the motors stop without a drop."""
FLOOR_CONTACT_M = 0.01
"""Mocap within this height [m] of where the drone stood before its take-off: it is on the floor."""
TOUCHDOWN_M = 0.002
"""... with mocap or the landing's reference at the floor (within this [m] of it)."""
TOUCHDOWN_SETTLE_S = 1.0
"""... or has been below ``LANDED_HEIGHT_M`` this long [s] (a floor mocap puts higher than the
configured start, a drone rocking on its legs)."""
DESCENT_ACCEL_MPS2 = 0.8
"""The blind descent's acceleration [m/s²] from the speed it starts with to the descent speed."""
DESCENT_HOLD_FRACTION = 0.97
"""Without IMU telemetry only: the open-loop descent's thrust, this fraction of the learned hover
thrust, once at the descent speed (with the IMU the sink rate is a closed loop:
groundstation/core/blind_descent.py)."""
KF_ACCEL_PROCESS_STD = 2.0
"""[m/s²]: the KF's model (5.2) predicts the acceleration from the *commanded* thrust and attitude,
which in flight differs from the achieved one by up to ~1–2 m/s² (thrust-map error, motor lag, an
unknown payload); at the filter's default 0.3 the 0.5 mm mocap then looks like outliers (measured:
50 rejections in a row on every payload take-off and touchdown)."""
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
KF_RESET_WINDOW_S = 5.0
GEOFENCE_SLACK_M = 0.05
"""The geofence check's allowance [m] for the estimate's noise (a drone on a floor at the lower bound)."""
FENCE_INSIDE_M = 0.1
"""Where a drone is brought back to after a geofence breach: this far inside the walls and ceiling [m];
the pull back inside ends once the estimate is there."""
FENCE_BRAKE_RESET_S = 0.5
"""The fence brake overruling plans on and off counts as one spell until this long [s] passes without."""
FENCE_PULL_PER_S = 1.0
"""Gain [1/s] of the pull back inside the geofence, past the planner: u = V_ref + k (P_inside − P_r)."""
KF_DEAD_RECKON_AFTER_S = 0.03
"""With no pose for this long the filter predicts to the tick's time (a dropout); before that it
waits at the last pose's time, so that a late pose can still be used at its own time."""
KF_TRUST_MOCAP_AFTER = 10
"""The KF refusing this many poses in a row that the jump gate passed (continuous with the track:
groundstation/core/mocap_jump_gate.py) is the filter's model being wrong, not mocap: it is restarted from
mocap (measured: with a 6 g payload and a battery sagged to 2.9 V the filter refused 0.5 s of poses
while the drone sank 0.3 m and hit the floor)."""
KF_MAX_RESETS = 3
"""More re-initialisations than this within the window: the estimator is unhealthy (failsafe)."""
SIDESTEP_POSE_AGE_S = 1.0
"""With no estimate, a pose this recent [s] still says where a sidestep starts."""
AGENT_SIDESTEP_RADIUS_M = 0.45
"""Another drone, for the sidestep: its size, the downwash round it and its planner's room [m]
(measured: with 0.3 the two drones of ``bench faults``' stacked case touched)."""
FLOOR_AGENT_COVARIANCE = np.diag([1e-6] * 3 + [1e-4] * 3)
FLOOR_AGENT_COVARIANCE.setflags(write=False)
"""The covariance [m², m²/s²] a drone on the floor is shared with: mocap's millimetre, at rest."""
MAX_TRIM_DEG = 3.0
"""The largest attitude drift [deg] the blind descent takes off (a wrong estimate cannot tilt it far)."""
HOVER_LEARN_TAU_S = 0.5
"""Time constant [s] of the low-pass that learns the hover thrust from the position SMC in flight
(:meth:`DronePipeline.hover_thrust_n`): the SMC's boundary layer settles in ε/β = 0.05 s (Table 3.1
z), so 0.5 s averages its chatter and the mocap noise and still learns within a take-off."""
HOVER_LEARN_MIN_HEIGHT_M = 0.15
"""Learned only this high above the start [m]: on the floor its reaction, and near it the ground
effect, carry part of the weight."""
HOVER_THRUST_BOUNDS = (0.5, 2.0)
"""The learned hover thrust is kept within these multiples of the nominal m̄ g: the SMC's mass box
(×1..1.8, control/position/position_smc.py UncertaintyBounds) times a map gain error of ±25 % (the release
build's CF2.1+ curve on a CF2.0 hovers at ~0.8 m̄ g of its map), and within the thrust limit (~2 m̄ g)."""


@dataclass(frozen=True)
class TickOutput:
    """What one tick sends and what the view and the summary want to know about it."""

    t: float
    state: FlightState
    setpoint: RpytSetpoint | None
    """None: send nothing this tick (disconnected, link lost, after notify-stop, emergency)."""
    extpose: ExternalPose | None = None
    notify_stop: bool = False
    emergency_stop: bool = False
    transitions: tuple[Transition, ...] = ()
    reference: tuple[float, float, float] | None = None
    estimate: tuple[float, float, float] | None = None
    velocity: tuple[float, float, float] | None = None
    thrust_n: float = 0.0
    sliding: tuple[float, float, float] = (0.0, 0.0, 0.0)
    plan: ObstacleSolution | None = None
    """The planner's solution when it ran on this tick."""
    error: str = ""


@dataclass
class PipelineCounters:
    ticks: int = 0
    poses: int = 0
    poses_rejected: int = 0
    plans: int = 0
    plan_fallbacks: int = 0
    tick_errors: int = 0
    estimator_resets: int = 0
    setpoints: int = 0
    extposes: int = 0
    poses_late_for_kf: int = 0
    poses_jumped: int = 0
    """Poses off the drone's track (a marker swap): groundstation/core/mocap_jump_gate.py."""
    jumps_accepted: int = 0
    obstacles_ignored: int = 0
    """Times the drone was found inside an obstacle's own surface (that obstacle then not avoided)."""
    fence_brakes: int = 0
    """Ticks whose plan would not have stopped inside the geofence (braked at the full command)."""
    fallback_reasons: dict[str, int] = field(default_factory=dict)


class DronePipeline:
    """Estimator → MPC → position SMC → command conversion for one drone (module docstring)."""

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
        planner: InlinePlanner | PlannerProcess | None = None,
    ) -> None:
        self.config, self.drone, self.index = config, drone, index
        self.name = drone.name
        self.params = params
        self.thrust_map = thrust_map
        self.board = board
        st, pl = config.station, config.planner
        self.dt = 1.0 / st.control_rate_hz
        self.ts = 1.0 / st.planner_rate_hz
        self.plan_every = round(st.control_rate_hz / st.planner_rate_hz)
        self.plan_offset = index % self.plan_every
        self.extpose_every = round(st.control_rate_hz / st.extpose_rate_hz) if st.extpose_rate_hz > 0 else 0
        self.response_lambda = np.asarray(pl.response_lambda, float)
        self._lambda_r = tuple(float(x) for x in pl.response_lambda)
        initial = pl.initial_lambda or pl.response_lambda
        self.mpc_config = MpcConfig(
            sample_time_s=self.ts,
            max_speed_mps=pl.max_speed_mps,
            max_command_mps=pl.max_speed_mps,
            time_limit_s=planner_time_limit_s,
            input_reference=PIPELINE_INPUT_REFERENCE,
        )
        self.obstacle_config = ObstacleMpcConfig()
        self.mpc = ObstacleMpc(self.mpc_config, self.obstacle_config, initial)
        self.planner = planner if planner is not None else InlinePlanner(board)
        self.planner.register(self.name, self.mpc)
        self._scene: tuple | None = None
        self._plan_sequence = 0
        self._pending_plan: tuple[PlanRequest, int] | None = None
        """The plan request submitted and not yet applied, with its tick index."""
        self.lambda_ekf: TimeConstantEkf | None = None
        self.estimator_kind = estimator_kind(drone)
        self.kf: PositionKf | None = None
        """The position KF when the drone's estimator is ``"kf"`` (None for the ESEKF)."""
        if self.estimator_kind == "esekf":
            self.estimation: KfStage | EsekfStage = EsekfStage(EsekfEstimate())
        else:
            self.kf = PositionKf(params.total_mass, PositionKfNoise(accel_process_std=KF_ACCEL_PROCESS_STD))
            self.estimation = KfStage(self.kf, KF_DEAD_RECKON_AFTER_S)
        self.smc = PositionSmc(params, PositionSmcGains.cascade())
        self.fsm = FlightStateMachine(drone.name, config.safety, config.mission.autostart)
        self.timeline: MissionTimeline = build_timeline(drone, config.mission)
        self._mission_end_point = tuple(float(x) for x in self.timeline(self.timeline.end_s).position)
        self.obstacles = config.obstacles
        lo, hi = config.safety.geofence_lower, config.safety.geofence_upper
        self.planes: tuple[Plane, ...] = flight_planes(lo, hi)
        # in mission and hold the floor is a plane too: nothing else keeps a planner that makes way
        # for a drone above from pushing its own into the floor (measured in ``bench faults``: the
        # hard QP's plan went 0.8 m below it). Not in take-off and landing, which start and end on it
        self._planes_in_the_air: tuple[Plane, ...] = self.planes + tuple(
            p for p in geofence(lo, hi) if p.normal[2] > 0.5)
        self.fence_lo, self.fence_hi = np.asarray(lo, float), np.asarray(hi, float)
        self._fence_lo_f = tuple(float(x) for x in lo)
        self._fence_hi_f = tuple(float(x) for x in hi)
        r_d = self_radius()
        self._brake_lo = tuple(x + r_d for x in self._fence_lo_f)
        self._brake_hi = tuple(x - r_d for x in self._fence_hi_f)
        # the health check's bounds as floats, with the slack for the estimate's noise at the walls
        self._inside_lo = tuple(float(x) - GEOFENCE_SLACK_M for x in lo)
        self._inside_hi = tuple(float(x) + GEOFENCE_SLACK_M for x in hi)
        self.shaper_a, self.shaper_b = discretise(self.response_lambda, self.dt)
        self.counters = PipelineCounters()
        self._log = RateLimitedLog(_log, period_s=2.0, clock=lambda: self._t)
        self._t = 0.0
        self._tick_index = 0
        # state of the loop
        self.pose: PoseSample | None = None
        self._pose_fresh = False
        self.telemetry: TelemetrySample | None = None
        self.link_up = False
        self._kf_updates = 0
        self._kf_resets: list[float] = []
        self._kf_state: EstimateSnapshot | None = None
        """This tick's estimate snapshot (either estimator), for the health check and the planner."""
        self._yaw_pose: PoseSample | None = None
        self._yaw = 0.0
        self._last_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._previous_pose: PoseSample | None = None
        self._jump_gate = MocapJumpGate()
        self._kf_gated_in_row = 0
        self._command_u = np.zeros(3)
        self._shaper = np.zeros(6)
        self._last_cmd = (0.0, 0.0, params.total_mass * GRAVITY)  # roll, pitch [rad], thrust [N] for the KF
        self._last_yaw_rate = 0.0
        """The yaw rate last sent [rad/s, right-handed], for the KF's yaw row ([AnyYaw])."""
        self._last_cmd_from_smc = False
        """``_last_cmd``'s thrust is the SMC's, in the map's newtons (else a physical one: m̄ g on the
        floor, a fraction of the weight in the blind descent)."""
        self._flight_t0: float | None = None  # when the take-off began
        self._reference: Reference | None = None
        self._reference_t0 = 0.0
        self._fallback_since: float | None = None
        self._descent_vz0 = 0.0
        """The estimate's vertical speed when the blind descent began [m/s, up], within ±1."""
        self._descent_t0 = 0.0
        """When the level descent begins [s] (after a sidestep, if there is one)."""
        self._sidestep: Sidestep | None = None
        self._descent_trim = (0.0, 0.0)
        self._vertical = VerticalImu()
        """Height and vertical speed from the accelerometer, corrected by mocap: the blind descent's
        measurement (groundstation/core/blind_descent.py)."""
        self._sink_loop = SinkRateLoop()
        self._descent_v_ref = 0.0
        """The blind descent's reference vertical speed [m/s, up]: from the speed it starts with to 0
        (sidestep), then to −v_d, at ``DESCENT_ACCEL_MPS2``."""
        self._descent_ref_t: float | None = None
        self._descent_began = 0.0
        """When this blind descent began [s] (its sidestep, if any, included)."""
        self._thrust_z_mean = params.total_mass * GRAVITY
        """Low-passed vertical thrust command T̄_z [N, the map's units] (:meth:`_learn_hover_thrust`):
        m̄ g until the SMC has flown; kept from flight to flight (the airframe, payload and map stay)."""
        self._velocity_z_mean: float | None = None
        """Low-passed vertical velocity v̄_z [m/s] of the estimate, over the same ticks."""
        self._accel_z_mean = 0.0
        """The low-passed vertical acceleration ā_z [m/s²] at the last learning tick."""
        self.hover_learned_s = 0.0
        """Seconds of flight the hover thrust was learned over (0: nothing learned, nominal m̄ g)."""
        self._notify_stopped = False
        self._emergency_sent = False
        self._last_plan: ObstacleSolution | None = None
        self._pending_commands: list[tuple[str, object]] = []
        self.recorder: Callable[[str, str, dict], None] | None = None
        """Called with (drone, kind, fields) for every input, before it is used (replay/recorder.py):
        a flight log holds exactly what the pipeline saw, in order."""
        self._window_memo: tuple[object, dict[float, tuple]] = (None, {})
        self._commanded_mission = False
        """True once the API gave a goto or a trajectory: the drone then flies until told to land."""
        self._fence_pull = False
        """Outside the geofence: the reference model is pulled back inside, past the planner."""
        self._fence_recoveries = 0
        """Pulls back inside in this flight; after the second the planner is not trusted again until
        the drone lands (it took the drone out, or could not keep it in, twice)."""
        self._obstacles_ignored: tuple[Ellipsoid, ...] = ()
        self._landing_without_planner = False
        self._floor_z = float(drone.start[2])
        """The floor's height [m]: mocap's at the last take-off (the configured start before it)."""
        self._low_since: float | None = None
        """Since when a landing drone has been below ``LANDED_HEIGHT_M`` [s] (None: it is not)."""
        self._brake_since: float | None = None
        """Since when the fence brake has overruled the plans (until ``FENCE_BRAKE_RESET_S`` without)."""
        self._last_brake_t = -math.inf
        self._brake_horizon_s = self.ts + 1.0 / min(self._lambda_r)
        """How long a drone moving at its speed can go on before the brake stops it [s] (the reach's
        time in :meth:`_brake_at_the_fence`: the planner period, then the coast of (6.1))."""
        self._kept_obstacles: tuple[Ellipsoid, ...] | None = None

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
        """The newest mocap pose (checked: finite, a unit quaternion, inside 50 m)."""
        if self.recorder is not None:
            self.recorder(self.name, "pose", {"t": pose.t, "position": pose.position,
                                              "quaternion": pose.quaternion})
        p, q = pose.position, pose.quaternion
        ok = (
            len(p) == 3
            and len(q) == 4
            and all(math.isfinite(v) for v in (*p, *q, pose.t))
            and max(abs(v) for v in p) < 50.0
            and abs(math.fsum(v * v for v in q) - 1.0) < 0.05
        )
        if not ok:
            self.counters.poses_rejected += 1
            self._log.warn(
                "bad_pose", f"{self.name}: pose rejected (not finite, not unit or not in a lab): {pose!r}"
            )
            return
        if self.pose is not None and pose.t <= self.pose.t:
            self.counters.poses_rejected += 1
            return
        verdict = self._jump_gate.check(pose.t, pose.position)
        if verdict.accepted_jump:
            self.counters.jumps_accepted += 1
            self._log.warn("mocap_jump_accepted", f"{self.name}: mocap stayed off the drone's track for "
                           f"{self._jump_gate.accept_after_s:g} s: taken as the truth from now on")
        elif not verdict.on_drone:
            self.counters.poses_jumped += 1
            self._log.warn("mocap_jump", f"{self.name}: mocap pose {verdict.offset_m:.2f} m off the drone's "
                           "track (a marker swap?): not used")
            return
        self._previous_pose = self.pose
        self.pose = pose
        self._pose_fresh = True
        self._vertical.on_pose(pose.t, pose.position[2], pose.quaternion)
        self.counters.poses += 1

    def on_telemetry(self, sample: TelemetrySample) -> None:
        """Battery voltage (kept if plausible) and, when the log block carries them, the IMU sample
        (to the ESEKF; the KF's model does not read it)."""
        if self.recorder is not None:
            fields: dict[str, object] = {"t": sample.t, "battery_v": sample.battery_v}
            if sample.gyro_rad_s is not None and sample.accel_mps2 is not None:
                fields["gyro_rad_s"] = list(sample.gyro_rad_s)
                fields["accel_mps2"] = list(sample.accel_mps2)
            self.recorder(self.name, "telemetry", fields)
        if math.isfinite(sample.battery_v) and 0.0 < sample.battery_v < 6.0:
            self.telemetry = sample
        if sample.gyro_rad_s is not None and sample.accel_mps2 is not None:
            gyro, accel = finite_vec3(sample.gyro_rad_s), finite_vec3(sample.accel_mps2)
            if gyro is None or accel is None or not math.isfinite(sample.t):
                self._log.warn("bad_imu", f"{self.name}: IMU sample rejected (not three finite numbers "
                               f"each): gyro {sample.gyro_rad_s!r}, accel {sample.accel_mps2!r}")
            else:
                self.estimation.on_imu(sample.t, gyro, accel)
                self._vertical.on_imu(sample.t, gyro, accel)

    def set_link(self, up: bool) -> None:
        if self.recorder is not None:
            self.recorder(self.name, "link", {"up": bool(up)})
        self.link_up = bool(up)

    def request(self, command: str) -> None:
        if self.recorder is not None:
            self.recorder(self.name, "request", {"command": command})
        self.fsm.request(command)

    def set_obstacles(self, obstacles: tuple[Ellipsoid, ...]) -> None:
        """Replace the obstacles the planner avoids (from the next plan on)."""
        if self.recorder is not None:
            self.recorder(self.name, "obstacles", {"obstacles": [
                {"centre": [float(x) for x in e.centre], "half_axes": [float(x) for x in e.half_axes]}
                for e in obstacles]})
        self.obstacles = tuple(obstacles)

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
        if self.recorder is not None:
            data = ({"target": list(payload[0]), "speed_mps": payload[1]} if kind == "goto"
                    else {"trajectory": config_to_data(payload)})
            self.recorder(self.name, kind, data)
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
        (groundstation/core/flight_envelope.py): an obstacle must not contain or touch any of them."""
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

    @property
    def state(self) -> FlightState:
        return self.fsm.state

    # --------------------------------------------------------------------------------- the tick
    def tick(self, t: float) -> TickOutput:
        """One control tick at ``t`` [s]. Never raises (module docstring)."""
        if self.recorder is not None:
            self.recorder(self.name, "tick", {"t": t})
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
        est = self._estimate(t)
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
        if state in (FlightState.DISCONNECTED, FlightState.LINK_LOST):
            return TickOutput(t, state, None, transitions=transitions)
        if state in (FlightState.CONNECTED, FlightState.READY, FlightState.LANDED):
            self._offer_floor_state(t)
            notify = self.fsm.notify_stop_due(t)
            if self.fsm.notify_sent and not notify:
                return TickOutput(t, state, None, extpose, transitions=transitions)
            # on the floor: the floor's reaction holds the weight, so the KF's model (5.2) is told
            # "level, thrust = m g" (with 0 N it would predict a free fall into the floor)
            self._last_cmd = (0.0, 0.0, self.params.total_mass * GRAVITY)
            self._last_yaw_rate = 0.0
            self._last_cmd_from_smc = False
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

    # --------------------------------------------------------------------------------- estimation
    def _estimate(self, t: float) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None:
        """This tick's (position, velocity) from the estimation stage (groundstation/core/estimation_stage.py,
        the same rules for both estimators), or None while it is not initialised or not healthy."""
        st = self.estimation
        pose = self.pose
        if pose is not None and self._kf_updates == 0 and self._pose_fresh:
            st.initialize(t, pose.position, pose.quaternion, self._pose_yaw())
            self._kf_updates = 1
            self._pose_fresh = False
        elif self._kf_updates:
            roll, pitch, thrust = self._last_cmd
            weight = self.params.total_mass * GRAVITY
            floor_holds = pose is not None and pose.position[2] - self._floor_z < FLOOR_CONTACT_M \
                and thrust < (self.hover_thrust_n if self._last_cmd_from_smc else weight)
            if floor_holds:
                # on the floor with less than hover thrust (a landing's last moments under the SMC, a
                # take-off's first, the blind descent's end): the floor holds the rest of the weight.
                # Told the thrust alone, the model (5.2) predicted a fall through the floor and refused
                # the poses (measured: the estimate 5 cm below the floor, a geofence breach)
                thrust = weight
            elif self._last_cmd_from_smc:
                # the SMC's command is in the map's newtons; the model (5.2) must be told the force it
                # gives, m̄ g T/T̂_h (T̂_h the hover thrust learned in flight). Told the map's newtons,
                # the map's gain error and an unknown payload were a constant acceleration error that
                # biased the velocity, and the SMC held the drone off its reference by it (measured
                # in lockstep: the thesis helix 1.10 → 0.72 cm RMSE; with a 6 g payload 6.8 → 1.3 cm);
                # alone (dead reckoning) it made the drone fall or climb (+0.16 m/s within the 0.25 s
                # before a blind descent, the release map on the simulated CF2.0)
                thrust *= weight / self.hover_thrust_n
            if self._pose_fresh and pose is not None:
                self._pose_fresh = False
                verdict = st.on_pose(pose.t, pose.position, pose.quaternion, self._pose_yaw(),
                                     (roll, pitch, thrust, self._last_yaw_rate))
                if verdict == USED:
                    self._kf_updates += 1
                    self._kf_gated_in_row = 0
                elif verdict == GATED:
                    self._kf_gated_in_row += 1
                    if self._kf_gated_in_row >= KF_TRUST_MOCAP_AFTER:
                        why = f"refused {self._kf_gated_in_row} poses in a row, continuous with the track"
                        self._restart_kf_from_mocap(why)
                elif verdict == RESTARTED:
                    # the ESEKF restarted itself from this pose (it refused a run of them)
                    self.counters.estimator_resets += 1
                    self._log.warn("kf_reset", f"{self.name}: {st.kind} restarted from mocap (it refused "
                                   "poses continuous with the track)")
                    self._kf_gated_in_row = 0
                elif verdict == LATE:
                    self.counters.poses_late_for_kf += 1
            else:
                st.advance(t, (roll, pitch, thrust, self._last_yaw_rate))   # no pose: dead-reckon
        if not self._kf_updates:
            self._kf_state = None
            return None
        s = st.snapshot(t)
        if not s.healthy and s.restartable and pose is not None \
                and t - pose.t <= self.config.safety.mocap_timeout_s:
            # the estimator refuses fresh, plausible mocap (a bump the KF's model (5.2) cannot
            # explain, a gap): restart it from the pose; only one that keeps failing is unhealthy
            self._kf_resets = [r for r in self._kf_resets if t - r < KF_RESET_WINDOW_S] + [t]
            self.counters.estimator_resets += 1
            touchdown = pose.position[2] - self.drone.start[2] < 0.15
            self._log.warn(
                "kf_reset",
                f"{self.name}: {self._estimator_name} re-initialised from mocap ({s.reason})",
                level=logging.INFO if touchdown else logging.WARNING,
            )
            st.initialize(t, pose.position, pose.quaternion, self._pose_yaw(), self._last_velocity)
            self._kf_gated_in_row = 0
            s = st.snapshot(t)
        self._kf_state = s          # this tick's snapshot, for the health check and the planner
        if not s.healthy:
            if not s.restartable and self.fsm.state is FlightState.CONNECTED:
                self._log.warn("estimator_not_ready", f"{self.name}: {self._estimator_name} not ready: "
                               f"{s.reason}")
            return None
        self._last_velocity = s.velocity
        dt = t - s.time
        if dt > 0.0:
            # the estimate is at the last pose's time: brought forward to the tick at its velocity
            p, v = s.position, s.velocity
            return (p[0] + v[0] * dt, p[1] + v[1] * dt, p[2] + v[2] * dt), v
        return s.position, s.velocity

    @property
    def _estimator_name(self) -> str:
        return "position KF" if self.estimator_kind == "kf" else "ESEKF"

    def _offer_floor_state(self, t: float) -> None:
        """A drone on the floor is on the board too, where mocap sees it, at rest: the others' planners
        must not land on it (measured in ``bench faults``: a drone that had come down blind beside its
        mission's place was landed on by the other drone, whose landing began above it)."""
        pose = self.pose
        if pose is None or (self._tick_index - self.plan_offset) % self.plan_every \
                or t - pose.t > self.config.safety.mocap_timeout_s:
            return
        self.board.offer(AgentState(self.name, np.asarray(pose.position, float), np.zeros(3),
                                    FLOOR_AGENT_COVARIANCE, t), t)

    def _restart_kf_from_mocap(self, why: str) -> None:
        """Re-initialise the KF at the newest pose with mocap's velocity.

        Counted and logged, but not towards ``KF_MAX_RESETS``: the estimate restarts from a fresh,
        continuous track, and declaring it unhealthy would trade it for a blind descent (measured: a
        drone at full thrust, sinking, was switched to the descent's lower thrust and hit the floor at
        1.7 m/s)."""
        self.counters.estimator_resets += 1
        self._log.warn("kf_reset", f"{self.name}: {self._estimator_name} re-initialised from mocap ({why})")
        pose = self.pose
        self.estimation.initialize(pose.t, pose.position, pose.quaternion, self._pose_yaw(),
                                   self._mocap_velocity())
        self._kf_gated_in_row = 0

    def _mocap_velocity(self) -> tuple[float, float, float]:
        """The velocity [m/s] between the last two poses (0 if they are not 5-100 ms apart)."""
        a, b = self._previous_pose, self.pose
        if a is None or b is None or not 0.005 <= b.t - a.t <= 0.1:
            return (0.0, 0.0, 0.0)
        dt = b.t - a.t
        return tuple((b.position[i] - a.position[i]) / dt for i in range(3))  # type: ignore[return-value]

    def _heading(self) -> float:
        """The drone's yaw now [rad]: the newest pose's (0 before the first)."""
        return self._pose_yaw() if self.pose is not None else 0.0

    def _timeline_from(self, yaw_rad: float) -> MissionTimeline:
        """The mission timeline starting at the heading ``yaw_rad`` [rad] (take-off and hover hold it;
        groundstation/core/mission.py turns smoothly to the trajectory's yaw)."""
        return build_timeline(self.drone, self.config.mission, initial_yaw_rad=yaw_rad)

    def _pose_yaw(self) -> float:
        """Yaw [rad] of the newest pose, computed once per pose (the KF and the command both use it)."""
        if self._yaw_pose is not self.pose:
            self._yaw_pose = self.pose
            self._yaw = yaw_of_unit(self.pose.quaternion)
        return self._yaw

    def _health(self, t: float, est) -> HealthSample:
        mocap_age = t - self.pose.t if self.pose is not None else math.inf
        mocap_outside = 0.0
        if self.pose is not None and mocap_age <= self.config.safety.mocap_timeout_s:
            (x, y, z), lo, hi = self.pose.position, self._fence_lo_f, self._fence_hi_f
            mocap_outside = max(0.0, lo[0] - x, lo[1] - y, lo[2] - z, x - hi[0], y - hi[1], z - hi[2])
        kf_state = self._kf_state
        healthy = (
            kf_state is not None
            and kf_state.healthy
            and len([r for r in self._kf_resets if t - r < KF_RESET_WINDOW_S]) <= KF_MAX_RESETS
        )
        height = (est[0][2] - self.drone.start[2]) if est else None
        inside = True
        if est:
            p, lo, hi = est[0], self._inside_lo, self._inside_hi
            inside = lo[0] <= p[0] <= hi[0] and lo[1] <= p[1] <= hi[1] and lo[2] <= p[2] <= hi[2]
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
        # drone was on the floor, refused the fall (the touchdown restart, issue 19 item 7); stopped
        # with mocap or the descent's reference at the floor (the reference slows down to rest
        # there: stopped before, the drone is still a centimetre up)
        at_floor = ref_height < TOUCHDOWN_M or (
            self.pose is not None and self.pose.position[2] - self._floor_z < TOUCHDOWN_M)
        landing_done = low and ((at_floor and abs(est[1][2]) < TOUCHDOWN_SPEED_MPS)  # type: ignore[index]
                                or t - self._low_since >= TOUCHDOWN_SETTLE_S)
        fallback_s = t - self._fallback_since if self._fallback_since is not None else 0.0
        if self._brake_since is not None:
            # plans the fence brake has to overrule are no better than a planner braking to hover
            fallback_s = max(fallback_s, t - self._brake_since)
        return HealthSample(
            t,
            self.link_up,
            mocap_age,
            healthy and self._kf_updates >= ESTIMATOR_READY_UPDATES,
            healthy or self._kf_updates == 0,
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
            descent_closed_loop=self.fsm.state is FlightState.DESCENT and self._sink_closed_loop(t),
            descent_floor=self._descent_floor(t),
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
            self._fence_recoveries = 0
            self._fence_pull = False
            if self.pose is not None:
                self._floor_z = float(self.pose.position[2])   # where it stands: the floor for the KF
            # the mission from the heading the drone stands at (mocap's): take-off and hover hold it
            self.timeline = self._timeline_from(self._heading())
            self._mission_end_point = tuple(float(x) for x in self.timeline(self.timeline.end_s).position)
            self._reference, self._reference_t0 = self.timeline, tr.t
            self._shaper = np.concatenate([p, np.zeros(3)])
            self._command_u = np.zeros(3)
            self.smc = PositionSmc(self.params, PositionSmcGains.cascade())
            if self.config.planner.estimate_lambda:
                self.lambda_ekf = TimeConstantEkf(
                    p, self.mpc.lambda_c, TimeConstantEkfConfig(sample_time_s=self.ts, position_variance=1e-4)
                )
        elif tr.new is FlightState.HOLD:
            if tr.old is FlightState.LINK_LOST and self.pose is not None \
                    and tr.t - self.pose.t <= self.config.safety.mocap_timeout_s:
                # back from a radio silence: the KF predicted with the last command throughout (a
                # climb, during a take-off), not what the firmware did, and its gate refused the
                # poses; hold where mocap says the drone is, at the velocity mocap shows
                v0 = self._mocap_velocity()
                self.estimation.initialize(tr.t, self.pose.position, self.pose.quaternion,
                                           self._pose_yaw(), v0)
                self.counters.estimator_resets += 1
                p, v = np.asarray(self.pose.position, float), np.asarray(v0, float)
            self._reference, self._reference_t0 = self._hold_reference(p, v), tr.t
            if tr.old not in FLYING or tr.old is FlightState.DESCENT:
                # back from link_lost or a blind descent (the closed loop did not run): restart the
                # reference model from the estimate. Kept, its state from before the descent (a
                # climb's 0.29 m/s and u = 0.56 m/s, measured) flew the hold 0.2 m up first
                self._shaper = np.concatenate([p, v])
                self._command_u = np.zeros(3)
        elif tr.new is FlightState.LANDING:
            floor = self.drone.start[2]
            speed = self.config.mission.landing_speed_mps
            if self.fsm.fast_landing:
                speed = max(speed, min(FAST_LANDING_FACTOR * speed, FAST_LANDING_MAX_MPS))
            # from the nearest point inside the walls and ceiling: a landing that begins outside (a
            # breach) comes back in on the way down (the fence pull drives it there)
            inner_lo = self.fence_lo + FENCE_INSIDE_M
            inner_hi = self.fence_hi - FENCE_INSIDE_M
            start = (float(np.clip(p[0], inner_lo[0], inner_hi[0])),
                     float(np.clip(p[1], inner_lo[1], inner_hi[1])),
                     float(min(max(p[2], self.fence_lo[2]), inner_hi[2])))
            # at the heading the drone has now: a landing does not turn
            self._reference = landing_reference(start, floor, speed, yaw_rad=self._heading())
            self._reference_t0 = tr.t
            self._landing_without_planner = False
        elif tr.new is FlightState.DESCENT:
            self._descent_t0 = tr.t
            self._sidestep = None
            self._descent_trim = self._attitude_trim()
            # the vertical speed it starts with (a dropout in the climb: +0.39 m/s): the acceleration
            # phase first takes that off, then accelerates down to v_d
            self._descent_vz0 = min(max(float(est[1][2]), -1.0), 1.0) if est else 0.0
            # the closed loop starts from the speed the accelerometer and mocap say (not the KF's,
            # which rests on the thrust model), and from nothing integrated
            self._sink_loop.reset()
            self._descent_began = tr.t
            self._descent_ref_t = tr.t
            vz = self._vertical.velocity(tr.t) if self._vertical.usable(tr.t) else self._descent_vz0
            self._descent_v_ref = min(max(vz, -1.0), 1.0)
            where = tuple(p) if est else None
            if where is None and self.pose is not None and tr.t - self.pose.t <= SIDESTEP_POSE_AGE_S:
                where = self.pose.position
            if where is not None:
                # the other drones too, as spheres where the board last saw them: one below would be
                # landed on (its planner then sees this one come down beside it, not onto it)
                others = tuple(Ellipsoid(a.position, (AGENT_SIDESTEP_RADIUS_M,) * 3)
                               for a in self.board.agents(tr.t, exclude=self.name))
                self._sidestep = plan_sidestep(
                    where, tuple(self.obstacles) + others, self.drone.start[2], self.fence_lo, self.fence_hi,
                    self_radius(), min(SIDESTEP_TILT_DEG, self.config.safety.max_tilt_deg))
            if self._sidestep is not None:
                side = self._sidestep
                self._descent_t0 = tr.t + side.duration_s
                self.fsm.extend_descent(side.duration_s)
                self._log.warn("sidestep", f"{self.name}: an obstacle or a drone below: blind sidestep of "
                               f"{side.distance_m:.2f} m towards ({side.direction[0]:+.2f}, "
                               f"{side.direction[1]:+.2f}) before the descent", level=logging.WARNING)

    # --------------------------------------------------------------------------------- flying
    def _closed_loop(self, t: float, est, extpose, transitions) -> TickOutput:
        state = self.fsm.state
        if est is None or self._reference is None:
            return TickOutput(t, state, self._safe_setpoint(), extpose, transitions=transitions)
        p, v = est
        # plan at k, apply at k+1 (groundstation/station/planner_worker.py): the same in every mode
        plan = self._apply_pending_plan(t)
        if (self._tick_index - self.plan_offset) % self.plan_every == 0:
            self._submit_plan(t, np.asarray(p, float), np.asarray(v, float))
        self._update_fence_pull(p)
        if self._fence_pull or self._fence_recoveries >= 2:
            # outside the geofence (or the planner took it out twice): the reference model is driven
            # straight back inside, past the planner, towards the reference kept inside the walls
            # and ceiling (hold: the braking point; landing: the descent from the nearest point inside)
            r = self._reference(self._ref_time(t))
            inside = np.clip(np.asarray(r.position, float), self.fence_lo + FENCE_INSIDE_M,
                             self.fence_hi - FENCE_INSIDE_M)
            inside[2] = min(max(float(r.position[2]), self.fence_lo[2]), self.fence_hi[2] - FENCE_INSIDE_M)
            pull = np.asarray(r.velocity) + FENCE_PULL_PER_S * (inside - self._shaper[0:3])
            limit = self.mpc_config.max_command_mps
            self._command_u = np.clip(pull, -limit, limit)
        elif state is FlightState.LANDING and (self._fallback_since is not None
                                               or self._brake_since is not None or self._landing_overdue(t)):
            # the planner keeps braking, or has not brought the drone down in time: land without it,
            # the reference model driven straight by the landing reference (its velocity plus a pull
            # towards it), so a broken planner can never keep a drone in the air
            r = self._reference(self._ref_time(t))
            pull = np.asarray(r.velocity) + LANDING_PULL_PER_S * (np.asarray(r.position) - self._shaper[0:3])
            limit = self.mpc_config.max_command_mps
            self._command_u = np.clip(pull, -limit, limit)
        self._brake_at_the_fence(state)
        # (6.1) reference model driven by u, integrated exactly over one control period
        self._shaper = self.shaper_a @ self._shaper + self.shaper_b @ self._command_u
        shaped = self._shaper.tolist()
        p_r, v_r, u = shaped[0:3], shaped[3:6], self._command_u.tolist()
        lam = self._lambda_r
        a_r = (lam[0] * (u[0] - v_r[0]), lam[1] * (u[1] - v_r[1]), lam[2] * (u[2] - v_r[2]))
        ref = PositionReference(tuple(p_r), tuple(v_r), a_r, 0.0)
        out = self.smc.update(t, p, v, ref)
        if out.safe_fallback:
            # the SMC's level fallback is a fraction of the nominal m̄ g; the fraction of the hover
            # thrust learned in flight is what the map needs to give that fraction of the weight
            tz = FALLBACK_WEIGHT_FRACTION * self.hover_thrust_n
            out = dataclasses.replace(out, thrust_vector_n=(0.0, 0.0, tz), thrust_n=tz)
        else:
            self._learn_hover_thrust(t, out, p, v)
        yaw = self._heading()
        ref_now = self._reference(self._ref_time(t))
        yaw_d, yaw_ff = self._yaw_reference(ref_now, yaw)
        battery = self.telemetry.battery_v if self.telemetry else None
        cmd = thrust_vector_to_attitude_command(
            out.thrust_vector_n,
            yaw_d,
            yaw,
            self.thrust_map,
            battery_voltage=battery,
            max_tilt_deg=self.config.safety.max_tilt_deg,
            fallback_thrust_n=FALLBACK_WEIGHT_FRACTION * self.hover_thrust_n,
            yaw_rate_feedforward_rps=yaw_ff,
        )
        sp = RpytSetpoint(float(cmd.roll_deg), float(cmd.pitch_deg), float(cmd.yaw_rate_dps), int(cmd.thrust))
        self._last_cmd = (math.radians(cmd.roll_deg), math.radians(cmd.pitch_deg), float(out.thrust_n))
        self._last_yaw_rate = -math.radians(cmd.yaw_rate_dps)   # cflib's sign is −(right-handed)
        self._last_cmd_from_smc = True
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
        spare, else the hold is at the (clipped) point where it began, as before."""
        lo, hi = self.fence_lo + 0.1, self.fence_hi - 0.1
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

    def _obstacles_to_avoid(self, p: np.ndarray) -> tuple[Ellipsoid, ...]:
        """The obstacles the planner gets: all, except one whose own surface (not inflated) holds the
        estimate. A drone cannot be inside a real obstacle, so that one is wrong (a hostile or mistaken
        scene, or mocap calibrated off): measured with a 100 m ellipsoid round a hovering drone, the
        planner's soft constraint drove it out along the nearest way, into the floor, at full speed.
        Inside its inflation only (a soft tick beside a real obstacle), it stays: the slack (6.29)
        pushes the drone out gently."""
        inside = tuple(e for e in self.obstacles if _inside_ellipsoid(e, p))
        if not inside:
            self._obstacles_ignored = ()
            return self.obstacles
        kept = tuple(e for e in self.obstacles if not any(e is x for x in inside))
        # compared by identity: an Ellipsoid's == compares numpy arrays, which has no truth value
        if not _same_objects(inside, self._obstacles_ignored):
            self._obstacles_ignored = inside
            self.counters.obstacles_ignored += 1
            self._log.warn("obstacle_ignored", f"{self.name}: inside obstacle(s) "
                           + ", ".join(f"centre {tuple(round(float(x), 2) for x in e.centre)}"
                                       for e in inside)
                           + ": a drone cannot be inside a real one, so it is not avoided while the drone is",
                           level=logging.WARNING)
        # the same tuple object while the set is unchanged (the planner caches its arrays on it)
        if self._kept_obstacles is None or not _same_objects(self._kept_obstacles, kept):
            self._kept_obstacles = kept
        return self._kept_obstacles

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

    def _brake_at_the_fence(self, state: FlightState) -> None:
        """Where the reference model, driven by this command for one planner period and then braking
        at the full command, would not stop inside the geofence's walls and ceiling (and floor, in
        mission and hold), brake now at the full command on that axis. The planner's planes (6.27)
        keep its plans inside; this catches a plan that does not (a soft QP trading a plane's slack
        for an obstacle's, a planner gone wrong) before the drone is out, not after."""
        lam, tau = self._lambda_r, self.ts
        limit = self.mpc_config.max_command_mps
        p_r, v_r = self._shaper[0:3].tolist(), self._shaper[3:6].tolist()
        u = self._command_u.tolist()
        # the planner's own planes: the drone's sphere inside the walls (6.27); its plans respect them
        # with a slower braking (Δu bounded), so a plan it can fly never trips this
        lo, hi = self._brake_lo, self._brake_hi
        floor = state in (FlightState.MISSION, FlightState.HOLD)
        # most ticks are far from every wall: no stop can reach one (a speed of at most max(|V|, |u|)
        # for the period, then |V| / Λ of coasting, bounds it) and nothing is computed
        reach = max(abs(v_r[0]), abs(v_r[1]), abs(v_r[2]), abs(u[0]), abs(u[1]), abs(u[2])) \
            * self._brake_horizon_s
        t = self._t
        if (hi[0] - p_r[0] > reach and p_r[0] - lo[0] > reach and hi[1] - p_r[1] > reach
                and p_r[1] - lo[1] > reach and hi[2] - p_r[2] > reach
                and (not floor or p_r[2] - lo[2] > reach)):
            self._end_brake_spell(t)
            return
        braked = False
        for i in range(3):
            decay = math.exp(-lam[i] * tau)
            v1 = u[i] + (v_r[i] - u[i]) * decay
            p1 = p_r[i] + u[i] * tau + (v_r[i] - u[i]) * (1.0 - decay) / lam[i]
            speed = abs(v1)
            # V̇ = Λ (−u_max sign V − V): stops after ln((|V| + u_max) / u_max) / Λ, |V| / Λ − u_max t on
            stop = p1 + math.copysign(speed / lam[i] - limit * math.log1p(speed / limit) / lam[i], v1)
            low = lo[i] if (i < 2 or floor) else -math.inf
            if (stop > hi[i] and v_r[i] > 0.0) or (stop < low and v_r[i] < 0.0):
                u[i] = -math.copysign(limit, v_r[i])
                braked = True
        if not braked:
            self._end_brake_spell(t)
            return
        self._last_brake_t = t
        if self._brake_since is None:
            self._brake_since = t
        self._command_u = np.asarray(u, float)
        self.counters.fence_brakes += 1
        self._log.warn("fence_brake", f"{self.name}: the plan would not stop inside the geofence: braking")

    def _end_brake_spell(self, t: float) -> None:
        """A tick without a brake: the spell is over once ``FENCE_BRAKE_RESET_S`` has passed without."""
        if self._brake_since is not None and t - self._last_brake_t > FENCE_BRAKE_RESET_S:
            self._brake_since = None

    def _update_fence_pull(self, p) -> None:
        """Start the pull back inside when the estimate leaves the geofence (beyond the health check's
        slack), end it once the drone is ``FENCE_INSIDE_M`` inside the walls and ceiling again."""
        lo, hi = self._inside_lo, self._inside_hi
        outside = not (lo[0] <= p[0] <= hi[0] and lo[1] <= p[1] <= hi[1] and lo[2] <= p[2] <= hi[2])
        if outside and not self._fence_pull:
            self._fence_pull = True
            self._fence_recoveries += 1
            self._log.warn("fence_pull", f"{self.name}: outside the geofence at ({p[0]:.2f}, {p[1]:.2f}, "
                           f"{p[2]:.2f}) m: pulled back inside, past the planner", level=logging.WARNING)
        elif self._fence_pull and not outside:
            a, b = self.fence_lo + FENCE_INSIDE_M, self.fence_hi - FENCE_INSIDE_M
            if a[0] <= p[0] <= b[0] and a[1] <= p[1] <= b[1] and p[2] <= b[2]:
                self._fence_pull = False

    def _submit_plan(self, t: float, p: np.ndarray, v: np.ndarray) -> None:
        """Algorithm 4's inputs at ``t`` (state, u(k−1), reference window, scene) to the planner."""
        c = self.mpc_config
        cov = self._kf_state.covariance[0:3, 0:3]
        # rounded up to the millimetre: as safe, and the planner's cached obstacle arrays (keyed on
        # r_d) survive from tick to tick instead of being rebuilt for a micrometre's change
        r_d = math.ceil(self_radius(cov) * 1000.0) / 1000.0
        self.board.offer(AgentState(self.name, p, v, self._shared_covariance(), t), t)
        if self.lambda_ekf is not None:
            if self.counters.plans > 0:
                self.lambda_ekf.predict(self._command_u)
            self.lambda_ekf.update_position(p)
            if lambda_changed_enough(self.mpc.lambda_c, self.lambda_ekf.lambda_c):
                self.mpc.set_model(self.lambda_ekf.lambda_c)
        assert self._reference is not None
        window = self._reference_window(t - self._reference_t0, c.sample_time_s, c.horizon + 1,
                                        self.timeline.takeoff_end_s if self.fsm.state is FlightState.TAKEOFF
                                        else math.inf)
        airborne = self.fsm.state in (FlightState.MISSION, FlightState.HOLD)
        scene = (self._obstacles_to_avoid(p), self._planes_in_the_air if airborne else self.planes)
        if self._scene is None or self._scene[0] is not scene[0] or self._scene[1] is not scene[1]:
            self._scene = scene
            self.planner.set_scene(self.name, *scene)
        self._plan_sequence += 1
        req = PlanRequest(
            self.name,
            self._plan_sequence,
            t,
            np.concatenate([p, v]),
            self._command_u.copy(),
            window,
            r_d,
            tuple(float(x) for x in self.mpc.lambda_c),
        )
        if not self.planner.submit(req) and self.planner.process:
            self._log.warn("planner_inline", f"{self.name}: planner worker gone "
                           f"({self.planner.dead_reason}): planning inline", level=logging.ERROR)
            self.planner = InlinePlanner(self.board)
            self.planner.register(self.name, self.mpc)
            self.planner.set_scene(self.name, *scene)
            self.planner.submit(req)
        self._pending_plan = (req, self._tick_index)

    def _reference_window(self, t0: float, ts: float, n: int, cap: float = math.inf) -> np.ndarray:
        """The reference's (position, velocity) at ``min(t0 + i ts, cap)``, i < n [s since the
        reference began]; ``cap``: the take-off waits at the climb's end (:meth:`_ref_time`).

        Consecutive plans' windows overlap in all but one sample, so samples are kept, keyed on
        their time to the nanosecond (and the reference object): a plan evaluates one new sample
        where it evaluated n."""
        reference = self._reference
        assert reference is not None
        if self._window_memo[0] is not reference:
            self._window_memo = (reference, {})
        memo = self._window_memo[1]
        rows, keep = [], {}
        for i in range(n):
            tau = min(t0 + i * ts, cap)
            key = round(tau, 9)
            row = memo.get(key)
            if row is None:
                r = reference(tau)
                row = (*r.position, *r.velocity)
            keep[key] = row
            rows.append(row)
        self._window_memo = (reference, keep)
        return np.array(rows, dtype=float)

    def _apply_pending_plan(self, t: float) -> ObstacleSolution | None:
        """The plan submitted on the previous tick, applied now; one older than that (the drone left
        the closed loop in between) is dropped."""
        pending, self._pending_plan = self._pending_plan, None
        if pending is None:
            return None
        req, tick = pending
        if tick != self._tick_index - 1:
            return None
        sol = self.planner.collect(self.name, req.sequence)
        if isinstance(sol, str):
            sol = self.mpc.brake_to_hover(req.state, req.previous_command, sol)
        self.counters.plans += 1
        if sol.fallback:
            self.counters.plan_fallbacks += 1
            key = sol.reason.split(" after ")[0][:80]
            self.counters.fallback_reasons[key] = self.counters.fallback_reasons.get(key, 0) + 1
            self._log.warn("plan_fallback", f"{self.name}: planner brakes to hover: {sol.reason}")
            if self._fallback_since is None:
                self._fallback_since = t
        else:
            self._fallback_since = None
        self._command_u = np.asarray(sol.command, float)
        self._last_plan = sol
        return sol

    def _shared_covariance(self) -> np.ndarray:
        return self._kf_state.covariance[0:6, 0:6]

    # --------------------------------------------------------------------------------- hover thrust
    @property
    def hover_thrust_n(self) -> float:
        """The thrust [N, in the thrust map's units] that carries the drone, learned in flight from
        the position SMC (:meth:`_learn_hover_thrust`); the nominal m̄ g before anything is learned;
        within ``HOVER_THRUST_BOUNDS`` of m̄ g.

        Every open-loop thrust is a fraction of it sent through the map at the current battery
        voltage (``command_for_thrust(f·T̂_h, V)``): the blind descent and its sidestep, the safe
        command, the SMC's fallback. Being in the map's own newtons, the map's gain error (a payload,
        the release build's CF2.1+ curve on another airframe, the (5.1) fit's 60000/255 scaling)
        cancels; the battery is then accounted for where the build needs it: by the firmware on
        ``release``, by the map's ``(V_nominal/V)²`` on ``uncompensated``
        (groundstation/station/firmware_build.py)."""
        w = self.params.total_mass * GRAVITY
        lo, hi = HOVER_THRUST_BOUNDS
        h = self._thrust_z_mean * GRAVITY / (GRAVITY + self._accel_z_mean)
        if not math.isfinite(h):
            return w
        return min(max(h, lo * w), hi * w)

    def _learn_hover_thrust(self, t: float, out, p, v) -> None:
        """One sample of the hover thrust, from the thrust the position SMC settles on (SPEC §2.5).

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
        pose = self.pose
        if out.saturated or pose is None or t - pose.t > KF_DEAD_RECKON_AFTER_S:
            return
        if p[2] - self.drone.start[2] < HOVER_LEARN_MIN_HEIGHT_M:
            return
        t_z, v_z = float(out.thrust_vector_n[2]), float(v[2])
        if not (math.isfinite(t_z) and math.isfinite(v_z)):
            return
        k = min(1.0, self.dt / HOVER_LEARN_TAU_S)
        if self._velocity_z_mean is None:
            self._velocity_z_mean = v_z
        self._thrust_z_mean += (t_z - self._thrust_z_mean) * k
        self._velocity_z_mean += (v_z - self._velocity_z_mean) * k
        self._accel_z_mean = (v_z - self._velocity_z_mean) / HOVER_LEARN_TAU_S
        self.hover_learned_s += self.dt

    # --------------------------------------------------------------------------------- open loop
    def _hover_command(self, factor: float) -> int:
        """The command for ``factor`` × the learned hover thrust (:meth:`hover_thrust_n`) through the
        map at the current battery voltage (used by the map only where the build needs it)."""
        battery = self.telemetry.battery_v if self.telemetry else None
        thrust = factor * self.hover_thrust_n
        return int(min(max(self.thrust_map.command_for_thrust(thrust, battery), 0), 60000))

    def _descent_setpoint(self, t: float) -> RpytSetpoint:
        """Level attitude (after the blind sidestep, if there is one) and a controlled descent at
        ``safety.descent_speed_mps``.

        With the IMU (:meth:`_sink_closed_loop`): the thrust is a PI loop on the vertical speed the
        accelerometer and mocap give (groundstation/core/blind_descent.py), the learned hover thrust
        (:meth:`hover_thrust_n`) its feedforward, within ``THRUST_BAND`` of it; the reference speed
        goes from the speed the descent starts with to 0 in the sidestep, then to −v_d, at
        ``DESCENT_ACCEL_MPS2``. Without (no IMU telemetry, samples missing since mocap was lost):
        open loop, ``(1 − a_d/g) T̂_h`` for (v_d + v_z0)/a_d seconds, then ``DESCENT_HOLD_FRACTION``
        × T̂_h."""
        side = self._sidestep
        closed = self._sink_closed_loop(t)
        sidestepping = side is not None and t < self._descent_t0
        fz = 1.0
        if closed:
            target = 0.0 if sidestepping else -self.config.safety.descent_speed_mps
            dt = t - self._descent_ref_t if self._descent_ref_t is not None else 0.0
            self._descent_ref_t = t
            self._descent_v_ref, a_ff = reference_step(self._descent_v_ref, target, DESCENT_ACCEL_MPS2, dt)
            fz = self._sink_loop.factor(t, self._descent_v_ref, a_ff, self._vertical.velocity(t))
        if sidestepping:
            # the blind sidestep first (planning/scene/blind_sidestep.py): tilted, height kept
            ax, ay = side.acceleration(t - (self._descent_t0 - side.duration_s))
            m = self.params.total_mass
            yaw = self._pose_yaw() if self.pose is not None else 0.0
            # the tilted thrust whose vertical part is the learned hover thrust (height kept), times
            # the sink-rate loop's factor with the IMU (its reference: no vertical speed)
            k = self.hover_thrust_n / (m * GRAVITY)
            cmd = thrust_vector_to_attitude_command(
                (k * m * ax, k * m * ay, k * fz * m * GRAVITY), yaw, yaw, self.thrust_map,
                battery_voltage=self.telemetry.battery_v if self.telemetry else None,
                max_tilt_deg=self.config.safety.max_tilt_deg)
            roll, pitch = self._trimmed(cmd.roll_deg, cmd.pitch_deg)
            # the KF is told what is sent: its drift states add the rest (true = sent + drift)
            self._last_cmd = (math.radians(roll), math.radians(pitch),
                              m * math.sqrt(ax * ax + ay * ay + (fz * GRAVITY) ** 2))
            self._last_yaw_rate = 0.0
            self._last_cmd_from_smc = False
            return RpytSetpoint(roll, pitch, 0.0, int(cmd.thrust))
        if closed:
            factor = fz
        else:
            v_d = self.config.safety.descent_speed_mps
            accel_time = max(v_d + self._descent_vz0, 0.0) / DESCENT_ACCEL_MPS2
            factor = 1.0 - DESCENT_ACCEL_MPS2 / GRAVITY if t - self._descent_t0 < accel_time \
                else DESCENT_HOLD_FRACTION
        roll, pitch = self._trimmed(0.0, 0.0)
        self._last_cmd = (math.radians(roll), math.radians(pitch), factor * self.params.total_mass * GRAVITY)
        self._last_yaw_rate = 0.0
        self._last_cmd_from_smc = False
        return RpytSetpoint(roll, pitch, 0.0, self._hover_command(factor))

    def _sink_closed_loop(self, t: float) -> bool:
        """The blind descent's sink rate is a closed loop on the IMU at ``t``: the vertical filter is
        usable (IMU samples arriving, none missing since mocap last corrected it)."""
        return self._vertical.usable(t)

    def _descent_floor(self, t: float) -> str:
        """Why the blind descent is on the floor at ``t`` ("" while it is not, or cannot tell): the
        integrated height ``FLOOR_MARGIN_M`` below the floor, or the touchdown spike near it."""
        if self.fsm.state is not FlightState.DESCENT or not self._sink_closed_loop(t) \
                or t < self._descent_t0:
            return ""
        above = self._vertical.height(t) - self._floor_z
        if above <= -FLOOR_MARGIN_M:
            return f"the integrated height {FLOOR_MARGIN_M:g} m below the floor"
        spike = self._vertical.spike_t
        if spike is not None and spike >= self._descent_began and above < SPIKE_HEIGHT_M:
            return f"touchdown at {above:+.2f} m by the integrated height"
        return ""

    def _attitude_trim(self) -> tuple[float, float]:
        """The KF's attitude drift (φ̂_b, θ̂_b) [deg], clamped to ``MAX_TRIM_DEG``: what a truly level
        attitude needs on top of the command (SPEC §4.3: send φ_r − φ̂_b). (0, 0) from a filter that
        has not converged, and with the ESEKF (which estimates no drift of the onboard estimator)."""
        s = self._kf_state
        if s is None or self._kf_updates < ESTIMATOR_READY_UPDATES:
            return (0.0, 0.0)
        b = s.attitude_drift
        if b is None or not (math.isfinite(b[0]) and math.isfinite(b[1])):
            return (0.0, 0.0)
        lim = MAX_TRIM_DEG
        return (min(max(math.degrees(b[0]), -lim), lim), min(max(math.degrees(b[1]), -lim), lim))

    def _trimmed(self, roll_deg: float, pitch_deg: float) -> tuple[float, float]:
        """A blind command with the descent's trim taken off, within ``safety.max_tilt_deg``."""
        lim = self.config.safety.max_tilt_deg
        trim = self._descent_trim
        return (min(max(roll_deg - trim[0], -lim), lim) + 0.0, min(max(pitch_deg - trim[1], -lim), lim) + 0.0)

    def _safe_setpoint(self) -> RpytSetpoint:
        """The command sent when the tick cannot compute one: level, 0.97 of the learned hover thrust
        (a slow sink, -0.3 m/s²)."""
        if self.fsm.state in FLYING:
            return RpytSetpoint(0.0, 0.0, 0.0, self._hover_command(0.97))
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


def _same_objects(a: Sequence, b: Sequence) -> bool:
    """The same objects in the same order."""
    return len(a) == len(b) and all(x is y for x, y in zip(a, b, strict=True))


def _inside_ellipsoid(e: Ellipsoid, p) -> bool:
    """``p`` [m] inside the ellipsoid's own surface (not inflated)."""
    d = np.asarray(p, float) - np.asarray(e.centre, float)
    local = np.asarray(e.rotation, float).T @ d
    return float(np.sum((local / np.asarray(e.half_axes, float)) ** 2)) < 1.0


def world_truth_pose(
    t: float, position: Sequence[float], quaternion: Sequence[float], noise_m: float, rng: np.random.Generator
) -> PoseSample:
    """A simulated mocap pose: the truth plus white position noise [m] (the lockstep back end)."""
    p = np.asarray(position, float) + (rng.normal(0.0, noise_m, 3) if noise_m > 0 else 0.0)
    q = np.asarray(quaternion, float)
    q = q / np.linalg.norm(q)
    return PoseSample(t, (float(p[0]), float(p[1]), float(p[2])), tuple(float(x) for x in q))  # type: ignore[arg-type]
