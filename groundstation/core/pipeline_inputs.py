"""The per-drone pipeline's inputs: one frozen message type per thing that can reach a drone's
pipeline, all handed to :meth:`groundstation.core.drone_pipeline.DronePipeline.handle`.

Every mode builds these and nothing else: the real-time station from NatNet and cflib, the
lockstep simulator from its world, the API and the operator schedule from their requests, and the
replayer from a flight log's records (the recorder writes each message the fleet shell hands to a
pipeline, so a log holds exactly what the pipeline saw, in order). Units are SI and the frames the
world's (z up); times are the pipeline's clock [s].

``kind`` is the message's name in a flight log (replay/log_schema.py ``INPUTS``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

from groundstation.control.math.frozen_records import fast_init

if TYPE_CHECKING:
    from groundstation.config.station_config import TrajectoryConfig
    from groundstation.planning.scene.obstacles import Ellipsoid


@fast_init
@dataclass(frozen=True)
class PoseSample:
    """A mocap pose in the pipeline's clock: world frame, z up [m], q = [w, x, y, z] body → world."""

    kind: ClassVar[str] = "pose"
    t: float
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]


@fast_init
@dataclass(frozen=True)
class TelemetrySample:
    """One telemetry packet in the pipeline's clock.

    IMU fields are the body frame (x forward, y left, z up), SI units (the driver converts deg/s
    and g); None when the drone's log block does not carry them. ``accel_mps2`` is the specific
    force (+9.81 on z at rest)."""

    kind: ClassVar[str] = "telemetry"
    t: float
    battery_v: float
    gyro_rad_s: tuple[float, float, float] | None = None
    """Body angular rate [rad/s]."""
    accel_mps2: tuple[float, float, float] | None = None
    """Body specific force [m/s²]."""


@dataclass(frozen=True)
class LinkChange:
    """The radio link to the drone came up (``up``) or went down."""

    kind: ClassVar[str] = "link"
    up: bool


@dataclass(frozen=True)
class OperatorRequest:
    """A flight request by name (takeoff, land, emergency, ... : FlightStateMachine.request),
    from the operator's schedule, the API or the session's end."""

    kind: ClassVar[str] = "request"
    command: str


@dataclass(frozen=True)
class ObstacleUpdate:
    """The obstacles the planner avoids from the next plan on (they replace the previous ones)."""

    kind: ClassVar[str] = "obstacles"
    obstacles: tuple[Ellipsoid, ...]


@dataclass(frozen=True)
class GotoRequest:
    """Fly to ``target`` [m, world] at ``speed_mps`` and hover there (mission state only)."""

    kind: ClassVar[str] = "goto"
    target: tuple[float, float, float]
    speed_mps: float = 0.5


@dataclass(frozen=True)
class TrajectoryRequest:
    """Replace the mission's trajectory (mission state only)."""

    kind: ClassVar[str] = "trajectory"
    trajectory: TrajectoryConfig


@fast_init
@dataclass(frozen=True)
class Tick:
    """Run one control tick at ``t`` [s]: the only input that produces an output."""

    kind: ClassVar[str] = "tick"
    t: float


PipelineInput = (PoseSample | TelemetrySample | LinkChange | OperatorRequest | ObstacleUpdate
                 | GotoRequest | TrajectoryRequest | Tick)
"""Everything :meth:`DronePipeline.handle` takes."""

INPUT_TYPES: dict[str, type] = {cls.kind: cls for cls in (
    PoseSample, TelemetrySample, LinkChange, OperatorRequest, ObstacleUpdate, GotoRequest,
    TrajectoryRequest, Tick)}
"""Each input type by its flight-log name."""
