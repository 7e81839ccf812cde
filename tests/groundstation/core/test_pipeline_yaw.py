"""Any heading, any yaw, through the pipeline.

Unit level (the pipeline fed poses tick by tick): a drone standing at 90° becomes ready (the KF
written about the yaw, started from the mocap yaw); an ``esekf`` drone without IMU telemetry is not
ready and says why, with IMU telemetry it is; a NaN yaw reference is never sent.
Lockstep (the full pipeline against the simulated firmware, short flights): take-off, hover and
landing at 90° and −135°, and from 180° a 90° yaw turn mid-hover across ±180°, each with no
estimator restart and a touchdown at the landing speed, not a drop; the ESEKF flies a yawed hover.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from groundstation.config.station_config import parse_config
from groundstation.control.math.quaternion import yaw_of_unit
from groundstation.control.position.position_smc import PositionReference
from groundstation.core.drone_pipeline import DronePipeline
from groundstation.core.flight_state import FlightState
from groundstation.core.pipeline_inputs import PoseSample, TelemetrySample
from groundstation.planning.scene.agent_board import AgentBoard
from groundstation.station.lockstep_sim import LockstepSimulation, simulated_thrust_map


def _yaw_q(deg: float) -> tuple[float, float, float, float]:
    h = 0.5 * math.radians(deg)
    return (math.cos(h), 0.0, 0.0, math.sin(h))


def _pipeline(estimator: str = "kf") -> DronePipeline:
    cfg = parse_config({"drones": [{"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0],
                                    "estimator": estimator}],
                        "mission": {"autostart": False}}, "<test>")
    p = DronePipeline(cfg, cfg.drones[0], 0, simulated_thrust_map(), AgentBoard())
    p.set_link(True)
    return p


def _sit(p: DronePipeline, seconds: float, yaw_deg: float, *, imu: bool = False) -> None:
    t = 0.0
    for _ in range(round(seconds * 100)):
        p.on_pose(PoseSample(t, (0.0, 0.0, 0.0), _yaw_q(yaw_deg)))
        p.on_telemetry(TelemetrySample(t, 4.0, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81)) if imu
                       else TelemetrySample(t, 4.0))
        p.tick(t)
        t += 0.01


@pytest.mark.parametrize("yaw_deg", [90.0, 180.0, -135.0])
def test_a_drone_standing_at_any_heading_becomes_ready_without_a_kf_restart(yaw_deg):
    p = _pipeline()
    _sit(p, 0.5, yaw_deg)
    assert p.fsm.state is FlightState.READY
    assert p.counters.estimator_resets == 0
    yaw = math.radians(yaw_deg) if yaw_deg != 180.0 else math.pi
    assert p.estimation.kf.state().yaw == pytest.approx(yaw, abs=0.01)


def test_an_esekf_drone_without_imu_telemetry_is_not_ready_and_says_why(caplog):
    p = _pipeline("esekf")
    assert p.estimation.kf is None
    with caplog.at_level(logging.INFO, logger="groundstation.core.drone_pipeline"):
        _sit(p, 1.0, 90.0)
    assert p.fsm.state is FlightState.CONNECTED
    assert p.counters.estimator_resets == 0           # not a filter fault: nothing to restart
    assert any("ESEKF not ready: no IMU telemetry" in r.getMessage() for r in caplog.records)
    # rate-limited: not one message per tick
    assert sum("not ready" in r.getMessage() for r in caplog.records) <= 2


def test_an_esekf_drone_with_imu_telemetry_becomes_ready_at_any_heading():
    p = _pipeline("esekf")
    _sit(p, 0.5, -135.0, imu=True)
    assert p.fsm.state is FlightState.READY
    assert p.counters.estimator_resets == 0
    assert np.allclose(p.estimation.snapshot.position, 0.0, atol=0.005)


def test_a_nan_yaw_reference_holds_the_heading_and_a_nan_yaw_rate_is_left_out():
    p = _pipeline()
    ref = PositionReference((0.0, 0.0, 0.5), yaw_rad=math.nan)
    assert p._yaw_reference(ref, 1.2) == (1.2, 0.0)
    ref = PositionReference((0.0, 0.0, 0.5), yaw_rad=0.3, yaw_rate_rps=math.inf)
    assert p._yaw_reference(ref, 1.2) == (0.3, 0.0)
    ref = PositionReference((0.0, 0.0, 0.5), yaw_rad=0.3, yaw_rate_rps=0.2)
    assert p._yaw_reference(ref, 1.2) == (0.3, 0.2)


# ------------------------------------------------------------------------------------------ lockstep
def _fly(yaw_deg: float, trajectory: dict, duration_s: float, estimator: str = "kf"):
    d = {"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0], "start_yaw_deg": yaw_deg,
         "estimator": estimator, "trajectory": trajectory}
    cfg = parse_config({"drones": [d], "sim": {"duration_s": duration_s, "seed": 3},
                        "mission": {"takeoff_height_m": 0.5, "hover_before_s": 0.5}}, "<test>", name="t")
    sim = LockstepSimulation(cfg, "t")
    rows = []

    def observe(step) -> None:
        o = step.outputs[0]
        rows.append((step.t, o.state, step.positions[0].copy(),
                     None if o.reference is None else np.asarray(o.reference, float),
                     math.degrees(yaw_of_unit(tuple(step.quaternions[0]))),
                     None if o.setpoint is None else o.setpoint.yaw_rate_dps))

    sim.observer = observe
    summary = sim.run()
    assert summary["drones"]["cf1"]["tick_errors"] == 0
    return summary, sim, rows


def _touchdown_speed(rows) -> float:
    """The fastest sink [m/s] in the last centimetre above the floor after the take-off (the truth):
    the speed the drone meets the floor at."""
    z = np.array([r[2][2] for r in rows])
    t = np.array([r[0] for r in rows])
    vz = np.diff(z) / np.diff(t)
    top = int(np.argmax(z))
    low = [i for i in range(top, len(vz)) if z[i] < 0.01]
    return float(-min(vz[low]))


def _assert_flown_and_landed(summary, sim, rows, yaw_deg: float) -> list:
    states = [r[1] for r in rows]
    assert FlightState.MISSION in states and states[-1] is FlightState.LANDED, summary["drones"]["cf1"]
    # never a restart: not at the heading (item 3), not at the touchdown (item 7)
    assert sim.pipelines[0].counters.estimator_resets == 0
    # set down on the floor, not dropped from 6 cm (0.9-1.1 m/s before)
    assert _touchdown_speed(rows) < 0.35
    mission = [r for r in rows if r[1] is FlightState.MISSION]
    # the take-off and the hover hold the heading the drone stood at
    held = [r[4] for r in rows if r[1] in (FlightState.TAKEOFF,)]
    assert max(abs((h - yaw_deg + 180.0) % 360.0 - 180.0) for h in held) < 2.0
    return mission


@pytest.mark.parametrize("yaw_deg", [90.0, -135.0])
def test_lockstep_takes_off_hovers_and_lands_at_a_heading(yaw_deg):
    summary, sim, rows = _fly(yaw_deg, {"kind": "hover", "duration_s": 1.5}, 9.0)
    mission = _assert_flown_and_landed(summary, sim, rows, yaw_deg)
    horizontal = [float(np.linalg.norm((r[2] - r[3])[:2])) for r in mission]
    assert max(horizontal) < 0.01
    assert max(abs((r[4] - yaw_deg + 180.0) % 360.0 - 180.0) for r in mission) < 2.0


def test_lockstep_a_90_degree_yaw_turn_mid_hover_across_180_keeps_the_position():
    summary, sim, rows = _fly(180.0, {"kind": "hover", "duration_s": 3.0, "yaw_deg": -90.0}, 15.0)
    mission = _assert_flown_and_landed(summary, sim, rows, 180.0)
    horizontal = [float(np.linalg.norm((r[2] - r[3])[:2])) for r in mission]
    assert max(horizontal) < 0.01
    # from the start of the turn on (the take-off's climb has settled by then)
    turning = next(i for i, r in enumerate(mission) if abs(abs(r[4]) - 180.0) > 0.5)
    assert max(float(np.linalg.norm(r[2] - r[3])) for r in mission[turning:]) < 0.03
    # it turned (the short way, through ±180°) and holds the new heading
    yaws = [r[4] for r in mission]
    assert abs(yaws[-1] + 90.0) < 2.0
    assert all(y > 90.0 or y < -80.0 for y in yaws)
    # never a NaN or an over-limit yaw rate sent
    rates = [r[5] for r in rows if r[5] is not None]
    assert all(math.isfinite(x) and abs(x) <= 90.0 for x in rates)


def test_lockstep_the_esekf_flies_a_yawed_hover():
    _, sim, rows = _fly(-135.0, {"kind": "hover", "duration_s": 1.5}, 9.0, estimator="esekf")
    states = [r[1] for r in rows]
    assert FlightState.MISSION in states and states[-1] is FlightState.LANDED
    mission = [r for r in rows if r[1] is FlightState.MISSION]
    assert max(float(np.linalg.norm((r[2] - r[3])[:2])) for r in mission) < 0.015
    assert sim.pipelines[0].estimation.kind == "esekf"
