"""What the per-drone pipeline gives back: one :class:`TickOutput` per tick
(:meth:`groundstation.core.drone_pipeline.DronePipeline.handle` with a ``Tick``), and the
:class:`PipelineCounters` its stages count into.

Units SI, world frame z up; the setpoint in cflib's units (groundstation/drivers/crazyradio/messages.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from groundstation.control.math.frozen_records import fast_init
from groundstation.core.flight_state import FlightState, Transition
from groundstation.drivers.crazyradio.messages import ExternalPose, RpytSetpoint
from groundstation.planning.mpc.obstacle_mpc import ObstacleSolution


@fast_init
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
    """What one drone's pipeline counted since it was built; each stage counts what it decides."""

    ticks: int = 0
    poses: int = 0
    """Mocap poses accepted (the estimation stage)."""
    poses_rejected: int = 0
    """Poses refused as malformed (not finite, not a unit quaternion, not in a lab) or not newer."""
    plans: int = 0
    """Plans applied (the plan scheduler)."""
    plan_fallbacks: int = 0
    """Applied plans that brake to hover (the planner failed or was late)."""
    tick_errors: int = 0
    """Ticks that raised inside (the safe command was sent)."""
    estimator_resets: int = 0
    """Restarts of the filter from mocap (groundstation/core/estimation_stage.py)."""
    setpoints: int = 0
    extposes: int = 0
    poses_late_for_kf: int = 0
    """Poses older than the KF's state when they arrived (skipped)."""
    poses_jumped: int = 0
    """Poses off the drone's track (a marker swap): groundstation/core/mocap_jump_gate.py."""
    jumps_accepted: int = 0
    """Streams off the track long enough to be taken as the truth."""
    obstacles_ignored: int = 0
    """Times the drone was found inside an obstacle's own surface (that obstacle then not avoided)."""
    fence_brakes: int = 0
    """Ticks whose plan would not have stopped inside the geofence (braked at the full command)."""
    fallback_reasons: dict[str, int] = field(default_factory=dict)
    """Plan fallbacks by reason."""
