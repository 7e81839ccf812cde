"""The flight log's pipeline inputs: each typed message the fleet shell hands a pipeline is written
with the fields logs have always held (so old logs replay and new ones read alike), and read back
by the replayer as the very message it was."""

from __future__ import annotations

import json

import numpy as np
import pytest

from groundstation.config.station_config import TRAJECTORY_KEYS, YAW_KEYS, TrajectoryConfig
from groundstation.core.pipeline_inputs import (
    INPUT_TYPES,
    GotoRequest,
    LinkChange,
    ObstacleUpdate,
    OperatorRequest,
    PoseSample,
    TelemetrySample,
    Tick,
    TrajectoryRequest,
)
from groundstation.planning.scene.obstacles import Ellipsoid
from groundstation.replay.recorder import input_fields
from groundstation.replay.replayer import input_message

HELIX = TrajectoryConfig(kind="helix", centre=(0.0, 0.0, 0.8), radius_m=0.2, frequency_hz=0.2, duration_s=4.0)
CASES = [
    (PoseSample(1.25, (0.1, -0.2, 0.8), (1.0, 0.0, 0.0, 0.0)),
     {"t": 1.25, "position": [0.1, -0.2, 0.8], "quaternion": [1.0, 0.0, 0.0, 0.0]}),
    (TelemetrySample(1.0, 4.05), {"t": 1.0, "battery_v": 4.05}),
    (TelemetrySample(1.01, 4.0, (0.01, -0.02, 0.5), (0.1, 0.0, 9.81)),
     {"t": 1.01, "battery_v": 4.0, "gyro_rad_s": [0.01, -0.02, 0.5], "accel_mps2": [0.1, 0.0, 9.81]}),
    (LinkChange(False), {"up": False}),
    (OperatorRequest("land_now"), {"command": "land_now"}),
    (GotoRequest((0.5, 0.25, 1.0), 0.8), {"target": [0.5, 0.25, 1.0], "speed_mps": 0.8}),
    (Tick(2.5), {"t": 2.5}),
]


def _round_trip(msg):
    """What the recorder writes for ``msg`` (as JSON, the way it reaches the file) and what the
    replayer reads from it."""
    fields = json.loads(json.dumps(input_fields(msg)))
    return fields, input_message({"seq": 7, "drone": "cf1", "kind": msg.kind, **fields})


@pytest.mark.parametrize("msg, fields", CASES, ids=[type(m).__name__ for m, _ in CASES])
def test_each_input_is_written_with_its_fields_and_read_back_as_itself(msg, fields):
    written, back = _round_trip(msg)
    assert written == fields
    assert back == msg and type(back) is type(msg)


def test_a_telemetry_sample_with_half_an_imu_sample_is_written_as_the_battery_alone():
    written, back = _round_trip(TelemetrySample(1.0, 4.0, gyro_rad_s=(0.0, 0.0, 1.0)))
    assert written == {"t": 1.0, "battery_v": 4.0} and back == TelemetrySample(1.0, 4.0)


def test_obstacles_and_trajectories_round_trip():
    obstacles = (Ellipsoid((2.0, 2.0, 2.0), (0.368, 0.368, 0.46)),
                 Ellipsoid((0.0, 1.0, 1.0), (0.2, 0.3, 0.4)))
    written, back = _round_trip(ObstacleUpdate(obstacles))
    assert written == {"obstacles": [{"centre": [2.0, 2.0, 2.0], "half_axes": [0.368, 0.368, 0.46]},
                                     {"centre": [0.0, 1.0, 1.0], "half_axes": [0.2, 0.3, 0.4]}]}
    assert isinstance(back, ObstacleUpdate) and len(back.obstacles) == 2
    for a, b in zip(obstacles, back.obstacles, strict=True):
        assert np.array_equal(a.centre, b.centre) and np.array_equal(a.half_axes, b.half_axes)
    written, back = _round_trip(TrajectoryRequest(HELIX))
    assert written["trajectory"]["kind"] == "helix" and written["trajectory"]["radius_m"] == 0.2
    assert back == TrajectoryRequest(HELIX)


@pytest.mark.parametrize("trajectory", [
    HELIX,
    TrajectoryConfig(kind="hover", position=(0.5, 0.0, 1.0), duration_s=2.0),
    TrajectoryConfig(kind="figure8", centre=(0.0, 0.0, 1.0), half_length_m=0.6, half_width_m=0.3,
                     period_s=10.0, duration_s=10.0, yaw_mode="along_path"),
    TrajectoryConfig(kind="waypoints", points=((0.0, 0.0, 1.0), (0.5, 0.0, 1.0)), max_speed_mps=0.3,
                     dwell_s=0.5, duration_s=8.0, yaw_deg=45.0),
], ids=lambda t: t.kind)
def test_a_recorded_trajectory_of_every_kind_reads_back_as_itself(trajectory):
    """The recorder writes every field of the trajectory, the ones its kind does not read too (as
    logs always have); the parser refuses those, so a set_trajectory in a log could not be replayed."""
    written, back = _round_trip(TrajectoryRequest(trajectory))
    assert set(written["trajectory"]) - {"kind", *TRAJECTORY_KEYS[trajectory.kind], *YAW_KEYS}   # unread keys
    assert back == TrajectoryRequest(trajectory)


def test_every_input_type_has_its_fields_and_an_unknown_kind_is_skipped():
    kinds = {type(m).kind for m, _ in CASES} | {"obstacles", "trajectory"}
    assert kinds == set(INPUT_TYPES)
    assert input_message({"kind": "a_kind_from_a_newer_version", "t": 0.0}) is None
    with pytest.raises(KeyError):
        input_message({"kind": "pose", "t": 0.0})          # a pose without its position
    with pytest.raises(TypeError, match="not a pipeline input"):
        input_fields(object())
