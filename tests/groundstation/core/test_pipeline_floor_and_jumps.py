"""The pipeline on the floor and under a marker swap, driven tick by tick (no simulator needed):
a drone on the floor is on the agent board where mocap sees it; a swapped pose never reaches the
estimate."""

from __future__ import annotations

import numpy as np

from groundstation.config.station_config import parse_config
from groundstation.core.drone_pipeline import DronePipeline
from groundstation.core.flight_state import FlightState
from groundstation.core.pipeline_inputs import PoseSample, TelemetrySample
from groundstation.planning.scene.agent_board import AgentBoard
from groundstation.station.lockstep_sim import simulated_thrust_map

LEVEL = (1.0, 0.0, 0.0, 0.0)


def _pipeline(board: AgentBoard) -> DronePipeline:
    cfg = parse_config({"drones": [{"name": "cf1", "uri": "sim://cf1", "start": [0.4, -0.2, 0.0]}],
                        "mission": {"autostart": False}}, "<test>")
    p = DronePipeline(cfg, cfg.drones[0], 0, simulated_thrust_map(), board)
    p.set_link(True)
    return p


def _sit(p: DronePipeline, seconds: float, position=(0.4, -0.2, 0.0), t0: float = 0.0) -> float:
    t = t0
    for _ in range(round(seconds * 100)):
        p.on_pose(PoseSample(t, position, LEVEL))
        p.on_telemetry(TelemetrySample(t, 4.0))
        p.tick(t)
        t += 0.01
    return t


def test_a_drone_on_the_floor_is_on_the_board_where_mocap_sees_it_and_at_rest():
    board = AgentBoard()
    p = _pipeline(board)
    t = _sit(p, 1.0)
    assert p.fsm.state is FlightState.READY
    (me,) = board.agents(t - 0.01)
    assert me.name == "cf1"
    assert np.allclose(me.position, (0.4, -0.2, 0.0)) and np.allclose(me.velocity, 0.0)
    assert np.max(np.diag(me.covariance)) <= 1e-4


def test_a_drone_on_the_floor_without_fresh_mocap_is_not_on_the_board():
    board = AgentBoard()
    p = _pipeline(board)
    t = _sit(p, 0.5)
    for _ in range(100):              # 1 s without a pose
        p.on_telemetry(TelemetrySample(t, 4.0))
        p.tick(t)
        t += 0.01
    assert board.agents(t - 0.01) == []


def test_a_marker_swap_on_the_floor_does_not_move_the_estimate():
    board = AgentBoard()
    p = _pipeline(board)
    t = _sit(p, 0.5)
    t = _sit(p, 0.2, position=(0.4, 0.4, 0.0), t0=t)      # the body reported 0.6 m away
    assert p.counters.poses_jumped == 20
    assert np.allclose(p.pose.position, (0.4, -0.2, 0.0))
    assert np.allclose(p.estimation.kf.state().position, (0.4, -0.2, 0.0), atol=0.01)
    _sit(p, 0.2, t0=t)                                      # and back
    assert p.counters.poses_jumped == 20 and p.fsm.state is not FlightState.DESCENT
