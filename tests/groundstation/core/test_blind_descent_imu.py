"""The blind descent's sink rate closed on the onboard accelerometer (groundstation/core/blind_descent.py):
the vertical filter, the PI loop and its band, the end on the floor, and flights whose learned hover
thrust is deliberately 5 % wrong."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.config.station_config import SafetyConfig, parse_config
from groundstation.core.blind_descent import (
    GRAVITY,
    THRUST_BAND,
    TOUCHDOWN_SPIKE_MPS2,
    SinkRateLoop,
    VerticalImu,
)
from groundstation.core.flight_state import (
    DESCENT_BACKSTOP_SPEED_FRACTION,
    DESCENT_MARGIN_S,
    FlightState,
    FlightStateMachine,
    HealthSample,
)
from groundstation.station.lockstep_sim import LockstepSimulation

LEVEL = (1.0, 0.0, 0.0, 0.0)


def _at_rest_then_blind(bias: float, seconds_on_mocap: float = 3.0) -> VerticalImu:
    """A filter fed 100 Hz mocap (z = 0.5 m, still) and an accelerometer with ``bias`` [m/s²] on z."""
    f = VerticalImu()
    for k in range(round(seconds_on_mocap * 100)):
        t = k * 0.01
        f.on_imu(t - 0.001, (0.0, 0.0, 0.0), (0.0, 0.0, GRAVITY + bias))
        f.on_pose(t, 0.5, LEVEL)
    return f


@pytest.mark.parametrize("bias", [-0.2, 0.15])
def test_the_filter_learns_the_accelerometer_bias_on_mocap_and_dead_reckons_a_descent(bias):
    f = _at_rest_then_blind(bias)
    assert f.bias == pytest.approx(bias, abs=0.005)
    t0 = 3.0
    assert f.usable(t0)
    # mocap lost: 1 s at -0.3 m/s², then 2 s at constant speed; the truth, integrated exactly
    v = z = 0.0
    for k in range(1, 301):
        t = t0 + k * 0.01
        a = -0.3 if k <= 100 else 0.0
        z += v * 0.01 + 0.5 * a * 1e-4
        v += a * 0.01
        f.on_imu(t, (0.0, 0.0, 0.0), (0.0, 0.0, GRAVITY + a + bias))
    t = t0 + 3.0
    assert f.velocity(t) == pytest.approx(v, abs=0.01)        # -0.3 m/s
    assert f.height(t) - 0.5 == pytest.approx(z, abs=0.02)   # -0.75 m


def test_the_attitude_is_the_pose_propagated_by_the_gyro_not_the_last_pose():
    """A roll of 10 deg after the last pose (the blind sidestep tilts the drone): the thrust's
    vertical part is cos(10 deg) of it. Read with the last pose's level attitude, the drone would
    seem to climb at 0.15 m/s² while it holds its height."""
    f = _at_rest_then_blind(0.0)
    t0, rate = 2.99, math.radians(10.0) / 0.5          # from the last pose on
    roll = 0.0
    for k in range(1, 201):
        t = t0 + k * 0.01
        gyro = (rate, 0.0, 0.0) if k <= 50 else (0.0, 0.0, 0.0)
        roll += gyro[0] * 0.01
        # height kept: the specific force along body z is g / cos(roll), its world z part exactly g
        f.on_imu(t, gyro, (0.0, 0.0, GRAVITY / math.cos(roll)))
    assert roll == pytest.approx(math.radians(10.0))
    assert abs(f.velocity(t0 + 2.0)) < 0.01


def test_an_imu_gap_since_mocap_was_lost_makes_the_filter_unusable_blind():
    f = _at_rest_then_blind(0.0)
    f.on_imu(3.0, (0.0, 0.0, 0.0), (0.0, 0.0, GRAVITY))
    assert f.usable(3.05)
    f.on_imu(3.3, (0.0, 0.0, 0.0), (0.0, 0.0, GRAVITY))     # 0.3 s of samples missing
    assert not f.usable(3.3)
    assert not f.usable(3.5)                                 # samples stopped altogether
    f.on_pose(3.31, 0.5, LEVEL)                              # mocap corrects it again
    f.on_imu(3.32, (0.0, 0.0, 0.0), (0.0, 0.0, GRAVITY))
    assert f.usable(3.32)


def test_a_touchdown_spike_is_seen():
    f = _at_rest_then_blind(0.0)
    f.on_imu(3.0, (0.0, 0.0, 0.0), (0.0, 0.0, GRAVITY - 0.2))
    assert f.spike_t is None
    f.on_imu(3.01, (0.0, 0.0, 0.0), (0.0, 0.0, GRAVITY + TOUCHDOWN_SPIKE_MPS2 + 5.0))
    assert f.spike_t == 3.01


@pytest.mark.parametrize("hover_error", [-0.05, 0.05])
def test_the_sink_loop_holds_the_descent_speed_with_a_hover_thrust_5_percent_off(hover_error):
    """1-D plant m v̇ = T − m g − c v (c/m = 0.49 1/s, the simulated drag), the thrust a first-order
    lag of 70 ms on the command; T̂_h off the true hover thrust by ``hover_error``."""
    loop = SinkRateLoop()
    t_hat = 1.0 + hover_error           # in units of the true hover thrust, m g
    v, thrust, dt = 0.0, 1.0, 0.001
    speeds, factors = [], []
    for k in range(4000):
        t = k * dt
        v_ref = max(-0.8 * t, -0.3)
        a_ff = -0.8 if v_ref > -0.3 else 0.0
        if k % 10 == 0:
            factor = loop.factor(t, v_ref, a_ff, v)
            factors.append(factor)
        thrust += (factor * t_hat - thrust) * dt / 0.07
        v += (GRAVITY * (thrust - 1.0) - 0.49 * v) * dt
        speeds.append(v)
    assert all(THRUST_BAND[0] <= f <= THRUST_BAND[1] for f in factors)
    assert max(speeds) < 0.02, "it climbed"
    assert np.mean(speeds[-1000:]) == pytest.approx(-0.3, abs=0.01)


def test_the_sink_loop_stays_in_its_band_and_does_not_wind_up():
    loop = SinkRateLoop()
    # told for 5 s that the drone climbs at 1 m/s (a measurement gone wrong): the band's floor
    for k in range(500):
        assert loop.factor(k * 0.01, -0.3, 0.0, 1.0) == THRUST_BAND[0]
    # the moment it reads right again, the thrust leaves the band's floor (no 5 s of wind-up to undo)
    assert loop.factor(5.0, -0.3, 0.0, -0.3) > THRUST_BAND[0] + 0.05


def test_the_closed_loop_descent_ends_on_the_floor_or_at_its_backstop_not_at_the_nominal_timer():
    safety = SafetyConfig()
    v_d = safety.descent_speed_mps

    def fly(t, **kw):
        base = dict(link_up=True, mocap_age_s=0.01, estimator_ready=True, estimator_healthy=True,
                    battery_v=4.0, height_m=1.0, inside_geofence=True, planner_fallback_s=0.0,
                    takeoff_done=True, mission_done=False, landing_done=False, mocap_height_m=1.0)
        base.update(kw)
        return HealthSample(t, **base)

    def descending() -> tuple[FlightStateMachine, float]:
        m = FlightStateMachine("cf1", safety)
        for k, state in enumerate(("connected", "ready", "takeoff", "mission")):
            m.step(fly(0.1 * k, height_m=0.0 if k < 2 else 1.0))
            assert m.state.value == state
        m.step(fly(1.0, mocap_age_s=0.5))
        assert m.state is FlightState.DESCENT
        return m, 1.0

    nominal = 1.0 / v_d + DESCENT_MARGIN_S
    backstop = 1.0 / (DESCENT_BACKSTOP_SPEED_FRACTION * v_d) + DESCENT_MARGIN_S
    m, t0 = descending()
    blind = dict(mocap_age_s=9.0, height_m=None, descent_closed_loop=True)
    assert m.step(fly(t0 + nominal + 0.1, **blind)) == [] and m.state is FlightState.DESCENT
    [tr] = m.step(fly(t0 + backstop + 0.01, **blind))
    assert (tr.new, tr.reason) == (FlightState.LANDED, "blind descent complete")
    m, t0 = descending()
    [tr] = m.step(fly(t0 + 1.0, descent_floor="the integrated height 0.1 m below the floor", **blind))
    assert tr.new is FlightState.LANDED and "on the floor (the integrated height" in tr.reason
    m, t0 = descending()          # open loop (no IMU): the nominal timer
    [tr] = m.step(fly(t0 + nominal + 0.01, mocap_age_s=9.0, height_m=None))
    assert tr.new is FlightState.LANDED


def test_without_imu_telemetry_the_descent_is_the_open_loop_fraction():
    from groundstation.core.drone_pipeline import DronePipeline
    from groundstation.core.failsafe_descent import DESCENT_HOLD_FRACTION
    from groundstation.core.pipeline_inputs import PoseSample
    from groundstation.planning.scene.agent_board import AgentBoard
    from groundstation.station.lockstep_sim import simulated_thrust_map

    cfg = _config(1.0, 7.0)
    p = DronePipeline(cfg, cfg.drones[0], 0, simulated_thrust_map(), AgentBoard())
    for k in range(300):
        p.on_pose(PoseSample(k * 0.01, (0.0, 0.0, 0.5), LEVEL))
    assert not p.descent.closed_loop(3.0)
    p.descent.t0, p.descent.vz0 = 2.0, 0.0
    sp, _ = p.descent.setpoint(3.0, 0.0, None)
    assert sp.thrust == p.hover_thrust.command(DESCENT_HOLD_FRACTION, None)


# ------------------------------------------------------------------------------ lockstep flights
DROPOUT_S = 4.5


def _config(hover_scale: float, duration: float):
    faults = [{"kind": "mocap_dropout", "start_s": DROPOUT_S, "duration_s": 60.0}]
    drone = {"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0],
             "trajectory": {"kind": "hover", "duration_s": 20.0}}
    data = {"drones": [drone], "sim": {"duration_s": duration, "seed": 3, "faults": faults},
            "mission": {"takeoff_height_m": 0.7, "hover_before_s": 0.5}}
    return parse_config(data, "<test>", name=f"hover-x{hover_scale}")


@pytest.mark.parametrize("hover_scale", [0.95, 1.05])
def test_a_learned_hover_thrust_5_percent_off_still_descends_at_the_descent_speed_and_lands_softly(
        hover_scale):
    cfg = _config(hover_scale, 8.6)
    sim = LockstepSimulation(cfg, "wrong-hover")
    p = sim.pipelines[0]
    rows = []

    def observe(step) -> None:
        state = step.outputs[0].state
        if state is FlightState.DESCENT and not rows:
            p.hover_thrust.thrust_z_mean *= hover_scale      # the hover thrust it learned, made 5 % wrong
        truth = sim.world.fleet.state(0)
        if state is FlightState.DESCENT or rows:
            rows.append((step.t, float(truth.position[2]), float(truth.velocity[2]), state))

    sim.observer = observe
    sim.run()
    t0, v_d = rows[0][0], cfg.safety.descent_speed_mps
    steady = [r for r in rows if r[0] >= t0 + 1.0 and r[1] > 0.05 and r[3] is FlightState.DESCENT]
    vz = np.array([r[2] for r in steady])
    impact = float(sim.world.fleet.max_impact_speed[0])
    print(f"T̂_h x{hover_scale}: vz {vz.min():+.3f}..{vz.max():+.3f} m/s, touchdown {impact:.3f} m/s")
    assert len(steady) > 100
    assert np.all(vz < 0.0), "it climbed"
    assert np.all(np.abs(vz + v_d) < 0.1), (vz.min(), vz.max())
    assert impact < 1.0
    landed = next(r for r in rows if r[3] is FlightState.LANDED)
    assert landed[1] < 0.005, f"motors cut {landed[1]:.3f} m up"
    assert any("on the floor" in tr.reason for tr in sim.events if tr.new is FlightState.LANDED)
