"""The simulated world over held inputs: its clock keeps 1 ms steps while the physics integrates
each held interval (default 2 ms) once; the fleet-wide accessors a vectorised firmware uses; the
disturbances sampled on the world's grid; the firmware in the loop integrates once per 2 ms."""

import math
from dataclasses import dataclass

import numpy as np
import pytest

from groundstation.control.math import quaternion as quat
from groundstation.control.parameter_error import ParameterError
from groundstation.control.vehicle.disturbances import ConstantWrench, Disturbance, Gust, SinusoidalWrench
from groundstation.control.vehicle.params import CRAZYFLIE_2_0_SIMULATED as P
from groundstation.drivers.crazyradio.sim.world import SimWorld, WorldConfig

BACKENDS = ("scalar", "vector")


def flying_world(backend: str, held: float = 2e-3, disturbances=()) -> SimWorld:
    """Three drones: one low over the floor, two in flight, tumbling a little, rotors spinning."""
    params = [P, P.perturbed(mass_factor=1.2, drag_factor=1.5), P.perturbed(battery_voltage=3.5)]
    world = SimWorld(params, WorldConfig(seed=4, backend=backend, max_held_interval=held),
                     disturbances=disturbances)
    for i in range(3):
        world.fleet.set_state(i, position=(i, 0.0, 0.02 if i == 0 else 1.0),
                              quaternion=quat.from_euler_zyx(0.05 * i, -0.02, 0.3),
                              velocity=(0.1, -0.1 * i, 0.2 - 0.6 * (i == 0)),
                              angular_velocity=(0.5, -0.3, 0.2), rotor_speed=[1700.0, 1750.0, 1800.0, 1650.0])
    return world


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_fleet_wide_accessors_are_the_per_drone_calls_row_by_row(backend):
    # what a vectorised firmware reads and writes: bit for bit the per-drone calls, on the floor
    # and in flight, with an external force acting
    wind = [ConstantWrench(drones=(1,), force=(0.01, -0.02, 0.003))]
    each, fleet_wide = flying_world(backend, disturbances=wind), flying_world(backend, disturbances=wind)
    rng = np.random.default_rng(1)
    landed = 0
    for k in range(300):
        if k % 2 == 0:
            duty = rng.uniform(0.45, 0.8, (3, 4))
            duty[0] = rng.uniform(0.0, 0.3, 4)
            for i in range(3):
                each.set_drone_motor_duty_trusted(i, duty[i].tolist())
            fleet_wide.set_motor_duty_trusted_all(duty)
            duty[:] = 0.0                       # the world keeps no reference to the array
            rates, forces, heights, speeds = fleet_wide.fleet.sensor_truth_all()
            assert rates.shape == forces.shape == (3, 3) and heights.shape == (3,) and speeds.shape == (3, 4)
            for i in range(3):
                w, f, z, om = each.fleet.sensor_truth(i)
                assert (tuple(rates[i]), tuple(forces[i]), heights[i], tuple(speeds[i])) == (w, f, z, om)
            landed += bool(each.fleet.on_ground[0])
        each.step(1)
        fleet_wide.step(1)
    assert 0 < landed < 150                     # drone 0 was in the air, then on the floor
    np.testing.assert_array_equal(each.fleet.state_vector(), fleet_wide.fleet.state_vector())
    np.testing.assert_array_equal(each.motor_duty, fleet_wide.motor_duty)


def test_the_clock_keeps_its_step_while_the_physics_holds():
    world = SimWorld([P], WorldConfig(max_held_interval=2e-3))
    assert world.dt == 1e-3 and world.config.held_steps == 2
    for k in range(1, 6):
        world.step(1)
        assert world.step_count == k and world.time == k * 1e-3
        assert world.fleet.pending_steps == k % 2
    assert WorldConfig(step=2e-3).held_steps == 1          # rounded down to whole steps, >= 1
    assert WorldConfig(step=1e-3, max_held_interval=2.5e-3).held_steps == 2
    assert WorldConfig(step=4e-3, max_held_interval=1e-2).held_steps == 2
    for bad in (0.0, -1e-3, math.nan, math.inf, 0.02, True, "2ms"):
        with pytest.raises(ParameterError, match="max_held_interval"):
            WorldConfig(max_held_interval=bad)  # type: ignore[arg-type]


def _reference_world_step(world: SimWorld, count: int) -> None:
    """The world's step as it was before held intervals (issue 21 session 3): every disturbance
    sampled every step for one step, the fleet integrated every step."""
    h = world.dt
    for _ in range(count):
        t = world.time
        force, torque = np.zeros((world.n, 3)), np.zeros((world.n, 3))
        for d in world.disturbances:
            f, tau = d.wrench(t, h, world.rng)
            if not d.active(t):
                continue
            idx = list(d.drones) if d.drones else slice(None)
            force[idx] += f
            torque[idx] += tau
        world.fleet.set_external_wrench(force, torque)
        world.fleet.step(1)
        world.step_count += 1


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_1_ms_held_interval_is_the_step_by_step_world_bit_for_bit(backend):
    def wind():
        return [Gust(sigma=0.01, tau=0.3),
                SinusoidalWrench(amplitude=0.01, angular_frequency=3.0, drones=(1,)),
                ConstantWrench(drones=(2,), start=0.0405, stop=0.1203, force=(0.0, 0.02, 0.0))]

    worlds = [flying_world(backend, held=1e-3, disturbances=wind()) for _ in range(2)]
    rng = np.random.default_rng(2)
    for k in range(200):
        duty = rng.uniform(0.45, 0.75, (3, 4))
        for w in worlds:
            if k % 2 == 0:
                w.set_motor_duty_trusted_all(duty)
                w.fleet.sensor_truth(1)
            if k % 50 == 7:
                w.set_battery_voltage(3.6 - k * 1e-4, 2)
        worlds[0].step(1)
        _reference_world_step(worlds[1], 1)
        assert worlds[0].fleet.pending_steps == 0
    np.testing.assert_array_equal(worlds[0].fleet.state_vector(), worlds[1].fleet.state_vector())
    assert worlds[0].fleet.max_impact_speed.tolist() == worlds[1].fleet.max_impact_speed.tolist()


@dataclass(frozen=True)
class _Recorder(Disturbance):
    """A disturbance that records when it is sampled and for how long."""

    calls: list = None  # type: ignore[assignment]

    def wrench(self, t, dt, rng):
        self.calls.append((round(t * 1e3), round(dt * 1e3)))
        return np.array([1e-3 * t, 0.0, 0.0]), np.zeros(3)


@pytest.mark.parametrize("held", [1e-3, 2e-3])
def test_disturbances_are_sampled_once_per_held_interval_on_the_worlds_grid(held):
    world = SimWorld([P], WorldConfig(max_held_interval=held), initial_positions=[[0.0, 0.0, 1.0]])
    world.disturbances = (_Recorder(calls=[]),)
    recorder = world.disturbances[0]
    for count in (1, 3, 1, 2, 5):                # whatever the callers' chunks and reads
        world.step(count)
        world.poses()
    per = round(held / 1e-3)
    assert recorder.calls == [(t, per) for t in range(0, 12, per)]


def test_a_constant_wind_costs_no_integration_and_a_gust_keeps_its_statistics():
    calm = SimWorld([P], WorldConfig(max_held_interval=2e-3),
                    disturbances=[ConstantWrench(force=(0.0, 0.0, P.weight))], initial_positions=[[0, 0, 1]])
    calm.step(100)
    assert calm.fleet.integrations == 50
    # the Ornstein-Uhlenbeck gust drawn once per 2 ms (as the world now samples it) has the
    # stationary spread of one drawn every 1 ms: its discretisation is exact for any dt
    spread = {}
    for dt in (1e-3, 2e-3):
        gust, rng = Gust(sigma=0.02, tau=0.05), np.random.default_rng(9)
        spread[dt] = float(np.std([gust.wrench(0.0, dt, rng)[0][0] for _ in range(round(40.0 / dt))]))
    assert spread[1e-3] == pytest.approx(0.02, rel=0.15) and spread[2e-3] == pytest.approx(0.02, rel=0.15)


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_integrated_snapshot_does_not_cut_the_interval_and_says_its_time(backend):
    world = flying_world(backend)
    world.step(3)
    t, p, _, v, _ = world.integrated_snapshot()
    assert world.fleet.pending_steps == 1 and t == pytest.approx(2e-3)
    positions, quaternions = world.poses()                   # a real reader: integrates the pending step
    assert world.fleet.pending_steps == 0
    # carried on by 1 ms with its own velocity, the snapshot is the state of now to within the
    # change of velocity over 1 ms (the drones accelerate at up to a few g)
    np.testing.assert_allclose(p + v * 1e-3, positions, atol=5e-5)
    assert not np.array_equal(p, positions)
    t2, p2, q2, _, _ = world.integrated_snapshot()
    assert t2 == world.time and np.array_equal(p2, positions) and np.array_equal(q2, quaternions)


def _hover_thrust(z: float, vz: float) -> float:
    return min(60000.0, max(0.0, 29500.0 + 20000.0 * (1.0 - z) - 8000.0 * vz))


def test_with_the_firmware_in_the_loop_the_physics_integrates_once_per_2_ms():
    # The firmware reads the IMU and sets its motors on even milliseconds only: after its boot
    # calibration (every millisecond) the world integrates one held interval per 2 ms, and the
    # flight is the one of 1 ms steps to well within a millimetre.
    import struct

    from groundstation.drivers.crazyradio.crtp import Port, encode
    from groundstation.drivers.crazyradio.sim.firmware import SimulatedCrazyflie
    from groundstation.drivers.crazyradio.sim.server import advance

    def setpoint(thrust: float) -> bytes:
        return encode(Port.SETPOINT_RPYT, 0, struct.pack("<fffH", 0.0, 0.0, 0.0, int(thrust)))

    heights = {}
    for held in (1e-3, 2e-3):
        world = SimWorld([P], WorldConfig(max_held_interval=held), initial_positions=[[0.0, 0.0, 0.0]])
        fw = SimulatedCrazyflie(world, 0)
        advance(world, [fw], 1500)                   # boot: gyro calibration, pre-flight checks
        fw.handle(setpoint(0.0))                     # unlock the thrust
        start, integrations = world.step_count, world.fleet.integrations
        trace = []
        for _ in range(150):                         # 1.5 s: take off towards 1 m
            s = world.state(0)
            fw.handle(setpoint(_hover_thrust(s.position[2], s.velocity[2])))
            advance(world, [fw], 10)
            trace.append(s.position[2])
        heights[held] = np.array(trace)
        steps = world.step_count - start
        assert world.fleet.integrations - integrations == steps * 1e-3 / held
    assert heights[2e-3].max() > 0.5                 # it took off
    assert np.abs(heights[2e-3] - heights[1e-3]).max() < 1e-4


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_duty_read_back_after_fleet_wide_and_per_drone_setters_in_any_order(backend):
    # set_motor_duty_trusted_all keeps its duty as an array, made rows again when a per-drone
    # setter changes one drone: motor_duty and the physics are those of per-drone calls only
    each, mixed = flying_world(backend), flying_world(backend)
    rng = np.random.default_rng(5)
    for k in range(24):
        duty = rng.uniform(0.45, 0.8, (3, 4))
        for i in range(3):
            each.set_drone_motor_duty_trusted(i, duty[i].tolist())
        mixed.set_motor_duty_trusted_all(duty)
        if k % 3:
            mixed.set_drone_motor_duty_trusted(k % 3, duty[k % 3].tolist())  # the same again
        if k % 4 == 1:    # one drone changed on its own, by either per-drone setter
            row = (duty[2] * 0.9).tolist()
            each.set_drone_motor_duty_trusted(2, row)
            if k % 8 == 1:
                mixed.set_motor_duty(row, index=2)
            else:
                mixed.set_drone_motor_duty_trusted(2, row)
        np.testing.assert_array_equal(mixed.motor_duty, each.motor_duty)
        each.step(1)
        mixed.step(1)
    np.testing.assert_array_equal(mixed.fleet.state_vector(), each.fleet.state_vector())
