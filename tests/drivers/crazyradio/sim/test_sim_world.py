"""The simulated world: lockstep and real-time stepping share the physics and agree exactly."""

import math

import numpy as np
import pytest

from groundstation.control.parameter_error import ParameterError
from groundstation.control.vehicle.disturbances import ConstantWrench, Gust, SinusoidalWrench
from groundstation.control.vehicle.params import CRAZYFLIE_2_0 as P
from groundstation.drivers.crazyradio.sim.world import RealTimePacer, SimWorld, WorldConfig


class VirtualClock:
    """A monotonic clock that only moves when slept on, or when the simulation 'costs' time."""

    def __init__(self, cost_per_step: float = 0.0) -> None:
        self.now = 100.0
        self.cost_per_step = cost_per_step
        self.sleeps: list[float] = []

    def clock(self) -> float:
        return self.now

    def sleep(self, dt: float) -> None:
        self.sleeps.append(dt)
        self.now += dt


def scripted_world(seed: int = 3) -> SimWorld:
    world = SimWorld([P, P.perturbed(mass_factor=1.2)], WorldConfig(seed=seed),
                     disturbances=[Gust(sigma=0.005), SinusoidalWrench(amplitude=0.02)],
                     initial_positions=[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    world.set_motor_duty(np.full((2, 4), 0.62))
    return world


def test_real_time_pacing_gives_the_same_trajectory_as_lockstep():
    lockstep = scripted_world()
    lockstep.run_for(1.5)
    paced = scripted_world()
    clock = VirtualClock()
    pacer = RealTimePacer(paced, clock=clock.clock, sleep=clock.sleep, max_batch=7)
    pacer.run(1.5)
    assert paced.step_count == lockstep.step_count == 1500
    assert np.array_equal(paced.fleet.state_vector(), lockstep.fleet.state_vector())
    assert clock.now == pytest.approx(101.5, abs=2e-3)  # it took 1.5 s of (virtual) wall time
    assert pacer.stats.max_batch <= 7


def test_pacer_catches_up_in_bounded_batches_and_gives_up_excess_lag():
    world = scripted_world()
    clock = VirtualClock()
    pacer = RealTimePacer(world, clock=clock.clock, sleep=clock.sleep, max_batch=20, max_lag_s=0.2)
    pacer.start()
    clock.now += 0.1  # 100 steps due
    assert pacer.poll() == 100
    assert pacer.stats.batches == 5 and pacer.stats.max_batch == 20
    clock.now += 1.0  # 1000 steps due, but only 0.2 s of lag is worth catching up
    assert pacer.poll() == 200
    assert pacer.stats.skipped_s == pytest.approx(0.8, abs=1e-9)
    assert pacer.due_steps() == 0
    # At 2x speed, 0.05 s of wall time is 100 steps.
    fast = RealTimePacer(scripted_world(), speed=2.0, clock=clock.clock, sleep=clock.sleep)
    fast.start()
    clock.now += 0.05
    assert fast.poll() == 100


def test_simulated_time_is_exact_and_run_for_rounds_to_steps():
    world = SimWorld([P], WorldConfig(step=0.002))
    world.run_for(0.0101)
    assert world.step_count == 5 and world.time == 5 * 0.002
    world.step(1_000)
    assert world.time == 1005 * 0.002


@pytest.mark.parametrize("held", [1e-3, 2e-3])
def test_sinusoidal_force_disturbance_enters_as_F_over_m(held):
    # Free-floating (gravity cancelled by a constant upward force, no drag): the thesis's
    # 0.1 cos(2t) N on all axes gives v(t) = (0.1/m) sin(2t)/2.
    p = P.perturbed(drag_factor=0.0)
    world = SimWorld([p], WorldConfig(max_held_interval=held),
                     disturbances=[SinusoidalWrench(amplitude=0.1, angular_frequency=2.0),
                                   ConstantWrench(force=(0.0, 0.0, p.weight))],
                     initial_positions=[[0.0, 0.0, 5.0]])
    world.run_for(1.0)
    v = world.state(0).velocity
    # Sampled once per held interval and held over it (zero-order hold on the world's grid):
    # the exact ZOH sum, not the continuous integral.
    t = np.arange(round(1.0 / held)) * held
    expected = np.sum(0.1 / p.total_mass * np.cos(2.0 * t) * held)
    np.testing.assert_allclose(v, expected, rtol=1e-9)
    assert expected == pytest.approx(0.1 / p.total_mass * math.sin(2.0) / 2.0, rel=3e-3 * held / 1e-3)


def test_disturbance_window_and_drone_selection():
    world = SimWorld([P, P], disturbances=[
        ConstantWrench(drones=(1,), start=0.5, force=(0.01, 0.0, 0.0))],
        initial_positions=[[0.0, 0.0, 5.0], [1.0, 0.0, 5.0]])
    world.run_for(0.5)
    assert world.state(1).velocity[0] == 0.0
    world.run_for(0.5)
    assert world.state(0).velocity[0] == 0.0
    assert world.state(1).velocity[0] > 0.0
    with pytest.raises(ParameterError, match=r"drones 0\.\.1"):
        SimWorld([P, P], disturbances=[ConstantWrench(drones=(2,))])


def test_one_gust_object_configures_independent_worlds():
    gust = Gust(sigma=0.01)
    a = SimWorld([P], WorldConfig(seed=1), disturbances=[gust], initial_positions=[[0, 0, 5]])
    a.run_for(0.3)
    b = SimWorld([P], WorldConfig(seed=1), disturbances=[gust], initial_positions=[[0, 0, 5]])
    b.run_for(0.3)
    assert np.array_equal(a.fleet.state_vector(), b.fleet.state_vector())
    assert np.abs(a.state(0).velocity[:2]).max() > 0.0


def test_world_rejects_bad_input_with_clear_messages():
    with pytest.raises(ParameterError, match="positive finite number of seconds"):
        WorldConfig(step=-0.001)
    with pytest.raises(ParameterError, match="seed"):
        WorldConfig(seed=-1)
    world = SimWorld([P])
    with pytest.raises(ParameterError, match="out of range"):
        world.set_motor_duty([0.5] * 4, index=3)
    with pytest.raises(ParameterError, match=r"shape \(4,\)"):
        world.set_motor_duty([0.5] * 3, index=0)
    with pytest.raises(ParameterError, match="non-negative integer"):
        world.step(-5)
    with pytest.raises(ParameterError, match="initial_positions"):
        SimWorld([P], initial_positions=[[0.0, math.nan, 0.0]])
    with pytest.raises(ParameterError, match="speed"):
        RealTimePacer(world, speed=0.0)
