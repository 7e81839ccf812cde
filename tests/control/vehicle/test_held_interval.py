"""Physics integrated over held inputs: steps counted, the interval since the last input change (up
to max_held_steps) integrated as one step, and nobody ever sees a stale state."""

import math
import threading

import numpy as np
import pytest

from groundstation.control.math import quaternion as quat
from groundstation.control.parameter_error import ParameterError
from groundstation.control.vehicle.mixer import allocate_rotor_speeds
from groundstation.control.vehicle.motor_model import duty_for_rotor_speed
from groundstation.control.vehicle.params import CRAZYFLIE_2_0_SIMULATED as P
from groundstation.control.vehicle.quadrotor_fleet import QuadrotorFleet
from groundstation.drivers.crazyradio.sim.world import SimWorld, WorldConfig

BACKENDS = ("scalar", "vector")
HOVER_OMEGA = allocate_rotor_speeds(P, P.weight, np.zeros(3))
HOVER_DUTY = np.array([duty_for_rotor_speed(P, float(w)) for w in HOVER_OMEGA])


def moving_fleet(backend: str, held: int = 1, step: float = 1e-3) -> QuadrotorFleet:
    """Two drones in flight, tumbling a little, rotors off their equilibrium, an external wrench."""
    fleet = QuadrotorFleet([P, P.perturbed(mass_factor=1.2, battery_voltage=3.6)], step=step,
                           backend=backend, max_held_steps=held)
    for i in range(2):
        fleet.set_state(i, position=(i, 0.0, 1.0), quaternion=quat.from_euler_zyx(0.1, -0.05 * i, 0.3),
                        velocity=(0.2, -0.1, 0.3 * i), angular_velocity=(0.4, -0.3, 0.2),
                        rotor_speed=HOVER_OMEGA * (1.0 + 0.02 * i))
    fleet.set_motor_duty([HOVER_DUTY * 1.03, HOVER_DUTY * [1.0, 1.02, 0.99, 1.01]])
    fleet.set_external_wrench([[0.01, 0.0, -0.02], [0.0, 0.03, 0.0]], [[1e-6, 0.0, 0.0], [0.0, 0.0, -1e-6]])
    return fleet


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_held_interval_of_two_steps_is_one_step_of_twice_the_length(backend):
    held = moving_fleet(backend, held=2)
    coarse = moving_fleet(backend, step=2e-3)
    for _ in range(40):
        held.step(2)
        coarse.step(1)
    assert held.steps_taken == 80 and coarse.steps_taken == 40
    assert held.integrations == coarse.integrations == 40
    np.testing.assert_array_equal(held.state_vector(), coarse.state_vector())


def test_the_kernels_agree_over_held_intervals_as_over_steps():
    # the per-drone and the fleet kernel integrate the same 2 ms intervals: they agree to rounding,
    # as test_physics.test_scalar_and_vector_kernels_agree asks of 1 ms steps
    results = []
    for backend in BACKENDS:
        fleet = moving_fleet(backend, held=2)
        fleet.step(400)
        results.append(fleet.state_vector())
    scale = np.maximum(np.abs(results[0]), 1.0)
    assert np.max(np.abs(results[0] - results[1]) / scale) < 1e-9


READERS = {
    "positions": lambda f: f.positions,
    "quaternions": lambda f: f.quaternions,
    "velocities": lambda f: f.velocities,
    "angular_velocities": lambda f: f.angular_velocities,
    "rotor_speeds": lambda f: f.rotor_speeds,
    "motor_currents": lambda f: f.motor_currents,
    "state": lambda f: np.concatenate([f.state(1).position, f.state(1).quaternion]),
    "sensor_truth": lambda f: np.concatenate([np.ravel(v) for v in f.sensor_truth(0)]),
    "sensor_truth_all": lambda f: np.concatenate([np.ravel(v) for v in f.sensor_truth_all()]),
    "specific_force_body": lambda f: f.specific_force_body(),
    "state_vector": lambda f: f.state_vector(),
}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("reader", sorted(READERS))
def test_a_reader_inside_the_interval_sees_the_state_of_now(backend, reader):
    # One step taken and held: every reader must first integrate it (then it is the 1 ms step
    # of a fleet that integrates every step), never answer with the state of one step before.
    held, stepwise = moving_fleet(backend, held=2), moving_fleet(backend, held=1)
    before = READERS[reader](held)
    held.step(1)
    stepwise.step(1)
    assert held.pending_steps == 1
    got = READERS[reader](held)
    assert held.pending_steps == 0 and held.integrations == 1
    np.testing.assert_array_equal(got, READERS[reader](stepwise))
    assert not np.array_equal(got, before)


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_floor_bookkeeping_is_read_after_the_pending_steps(backend):
    fleets = [QuadrotorFleet([P], backend=backend, max_held_steps=m) for m in (1, 2)]
    for f in fleets:
        f.set_state(0, position=(0.0, 0.0, 0.01), velocity=(0.0, 0.0, -1.0))
    # read every millisecond: each read integrates the step just taken, so both fleets integrate
    # the same 1 ms steps; the fall ends on the floor in the 10th
    landed = []
    for reader in ("on_ground", "last_impact_speed", "max_impact_speed") * 4:
        for f in fleets:
            f.step(1)
        assert getattr(fleets[1], reader).tolist() == getattr(fleets[0], reader).tolist()
        landed.append(bool(fleets[1].on_ground[0]))
    assert landed == [False] * 9 + [True] * 3
    assert fleets[1].max_impact_speed[0] == pytest.approx(1.0 + P.gravity * 0.01, rel=0.02)


SETTERS = {
    "set_motor_duty": lambda f: f.set_motor_duty([HOVER_DUTY * 0.9, HOVER_DUTY]),
    "set_drone_motor_duty": lambda f: f.set_drone_motor_duty(1, list(HOVER_DUTY * 1.1)),
    "set_drone_motor_duty_trusted": lambda f: f.set_drone_motor_duty_trusted(0, list(HOVER_DUTY * 0.8)),
    "set_motor_duty_trusted_all": lambda f: f.set_motor_duty_trusted_all(np.array([HOVER_DUTY * 0.95] * 2)),
    "set_drive_ratio": lambda f: f.set_drive_ratio(np.full((2, 4), 0.5)),
    "set_battery_voltage": lambda f: f.set_battery_voltage([3.5, 3.9]),
    "set_drone_battery_voltage": lambda f: f.set_drone_battery_voltage(0, 3.4),
    "set_external_wrench": lambda f: f.set_external_wrench(np.zeros((2, 3)), np.zeros((2, 3))),
    "set_state": lambda f: f.set_state(1, position=(3.0, 0.0, 2.0)),
}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("setter", sorted(SETTERS))
def test_an_input_change_inside_the_interval_ends_it_first(backend, setter):
    # The pending step was taken with the old input: it is integrated before the new one is set.
    held, stepwise = moving_fleet(backend, held=2), moving_fleet(backend, held=1)
    for f in (held, stepwise):
        f.step(1)
        SETTERS[setter](f)
        f.step(1)
    assert held.integrations == 1 and held.pending_steps == 1  # 1 ms with the old input, 1 ms held
    np.testing.assert_array_equal(held.state_vector(), stepwise.state_vector())


@pytest.mark.parametrize("backend", BACKENDS)
def test_setting_the_same_input_again_keeps_the_interval(backend):
    fleet = moving_fleet(backend, held=2)
    fleet.step(1)
    duty = list(HOVER_DUTY * 1.03)
    fleet.set_drone_motor_duty_trusted(0, duty)         # what drone 0 already has
    fleet.set_motor_duty_trusted_all(np.array([HOVER_DUTY * 1.03, HOVER_DUTY * [1.0, 1.02, 0.99, 1.01]]))
    fleet.set_drone_battery_voltage(1, 3.6)
    fleet.set_external_wrench([[0.01, 0.0, -0.02], [0.0, 0.03, 0.0]], [[1e-6, 0.0, 0.0], [0.0, 0.0, -1e-6]])
    assert fleet.pending_steps == 1
    fleet.set_drone_motor_duty_trusted(0, [d + 1e-3 for d in duty])
    assert fleet.pending_steps == 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_two_ms_holds_stay_within_the_rk4_error_of_1_ms_steps(backend):
    # A 500 Hz attitude and height loop on the true state (as the firmware's controller runs):
    # against a 0.25 ms reference, the 1 ms and 2 ms integrations differ by RK4's global error,
    # which grows as H⁴ (x16 from 1 to 2 ms) and stays far below anything a sensor resolves.
    roll_mix, pitch_mix = np.array([-1.0, -1.0, 1.0, 1.0]), np.array([-1.0, 1.0, 1.0, -1.0])
    yaw_mix = np.array([-1.0, 1.0, -1.0, 1.0])

    def fly(step: float, held: int) -> np.ndarray:
        fleet = QuadrotorFleet([P], step=step, backend=backend, max_held_steps=held)
        fleet.set_state(0, position=(0.0, 0.0, 1.0), rotor_speed=HOVER_OMEGA,
                        angular_velocity=(2.0, -1.5, 0.8))
        rng = np.random.default_rng(3)
        for _ in range(500):
            s = fleet.state(0)
            q, w = s.quaternion, s.angular_velocity
            lift = 0.05 * (1.0 - s.position[2]) - 0.05 * s.velocity[2]
            fleet.set_motor_duty(HOVER_DUTY + lift + (-0.01 * w[0] - 0.1 * q[1]) * roll_mix
                                 + (-0.01 * w[1] - 0.1 * q[2]) * pitch_mix - 0.01 * w[2] * yaw_mix
                                 + rng.normal(0.0, 0.005, 4))
            fleet.step(round(2e-3 / step))
        return fleet.state_vector()[0]

    reference, one_ms, two_ms = fly(0.25e-3, 1), fly(1e-3, 1), fly(1e-3, 2)
    err1, err2 = np.abs(one_ms - reference), np.abs(two_ms - reference)
    position, attitude, rates = slice(7, 10), slice(0, 4), slice(4, 7)
    assert err2[position].max() < 1e-6          # m
    assert err2[attitude].max() < 1e-6
    assert err2[rates].max() < 1e-4             # rad/s
    assert 8.0 < err2[position].max() / err1[position].max() < 32.0
    assert abs(reference[9] - 1.0) < 0.05       # it flew (the loop held it near 1 m)


def test_max_held_steps_is_checked():
    with pytest.raises(ParameterError, match="max_held_steps"):
        QuadrotorFleet([P], max_held_steps=0)
    with pytest.raises(ParameterError, match="max_held_steps"):
        QuadrotorFleet([P], max_held_steps=1.5)  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="too coarse"):
        QuadrotorFleet([P], step=2e-3, max_held_steps=6)
    assert QuadrotorFleet([P], step=2e-3, max_held_steps=5).max_held_steps == 5
    assert not math.isnan(QuadrotorFleet([P], max_held_steps=10).positions[0, 0])


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_reader_in_another_thread_never_integrates_the_same_steps_twice(backend):
    # A status print reads the world beside the real-time server's stepping thread: its read may
    # integrate what is pending, but while a step is integrating it waits, so no interval is
    # integrated twice (a free fall, exact under RK4 whatever the intervals, shows any extra step).
    fleet = SimWorld([P.perturbed(drag_factor=0.0)], WorldConfig(backend=backend, max_held_interval=2e-3),
                     initial_positions=[[0.0, 0.0, 10.0]]).fleet   # the world guards its fleet
    fleet.step(1)
    integrate, reads = fleet._integrate, []
    reader = threading.Thread(target=lambda: reads.append(fleet.positions[0, 2]), daemon=True)

    def integrate_while_read(k: int) -> None:
        fleet._integrate = integrate
        reader.start()
        reader.join(0.05)                  # blocked until this step is done (unguarded: it ran)
        integrate(k)

    fleet._integrate = integrate_while_read
    fleet.step(1)                          # the interval of 2 ms is due: integrated, read beside it
    reader.join(5.0)
    assert not reader.is_alive()
    assert fleet.integrations == 1 and fleet.pending_steps == 0
    assert fleet.positions[0, 2] == pytest.approx(10.0 - 0.5 * P.gravity * 0.002 ** 2, abs=1e-12)
    assert reads == [fleet.positions[0, 2]]
