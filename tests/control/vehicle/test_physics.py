"""The Crazyflie 2.0 model and simulator core (SPEC chapter 1): physical checks that can fail."""

import math

import numpy as np
import pytest

from groundstation.control.math import quaternion as quat
from groundstation.control.parameter_error import ParameterError
from groundstation.control.vehicle.disturbances import Gust, SinusoidalWrench
from groundstation.control.vehicle.mixer import allocate_rotor_speeds, mixer_matrix
from groundstation.control.vehicle.motor_model import duty_for_rotor_speed, system_matrices
from groundstation.control.vehicle.params import CRAZYFLIE_2_0_SIMULATED, CrazyflieParams
from groundstation.control.vehicle.quadrotor_fleet import (
    QuadrotorFleet,
    rigid_body_derivative,
    rotor_accelerations,
)
from groundstation.drivers.crazyradio.sim.world import SimWorld, WorldConfig

P = CrazyflieParams()
BACKENDS = ("scalar", "vector")


def hover_fleet(params: CrazyflieParams, backend: str, height: float = 1.0, n: int = 1,
                integrator: str = "rk4") -> QuadrotorFleet:
    fleet = QuadrotorFleet([params] * n, backend=backend, integrator=integrator)
    omega = allocate_rotor_speeds(params, params.weight, np.zeros(3))
    for i in range(n):
        fleet.set_state(i, position=(0.5 * i, 0.0, height), rotor_speed=omega)
    fleet.set_motor_duty(np.tile([duty_for_rotor_speed(params, float(w)) for w in omega], (n, 1)))
    return fleet


@pytest.mark.parametrize("backend", BACKENDS)
def test_hover_from_mixer_inverse_holds_altitude_within_1mm_for_10s(backend):
    fleet = hover_fleet(P, backend, n=2)
    omega = allocate_rotor_speeds(P, P.weight, np.zeros(3))
    np.testing.assert_allclose(omega, P.hover_rotor_speed, rtol=1e-12)  # equal speeds, no torque
    worst = 0.0
    for _ in range(10):
        fleet.step(1000)
        worst = max(worst, float(np.abs(fleet.positions[:, 2] - 1.0).max()))
    assert worst < 1e-3
    assert np.abs(fleet.positions[:, :2] - [[0.0, 0.0], [0.5, 0.0]]).max() < 1e-6
    np.testing.assert_allclose(fleet.rotor_speeds, P.hover_rotor_speed, rtol=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_hover_duty_does_not_hold_a_heavier_drone(backend):
    # The same duty on the thesis's +80 % mass must sink: guards the sign and the mass scaling.
    fleet = hover_fleet(P, backend)
    heavy = QuadrotorFleet([P.perturbed(mass_factor=1.8)], backend=backend)
    heavy.set_state(0, position=(0.0, 0.0, 1.0), rotor_speed=[P.hover_rotor_speed] * 4)
    heavy.set_motor_duty(np.full((1, 4), duty_for_rotor_speed(P, P.hover_rotor_speed)))
    fleet.step(300)
    heavy.step(300)
    expected_drop = 0.5 * P.gravity * (1 - 1 / 1.8) * 0.3 ** 2
    assert heavy.positions[0, 2] == pytest.approx(1.0 - expected_drop, abs=0.01)
    assert fleet.positions[0, 2] == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize(("backend", "integrator"),
                         [("scalar", "rk4"), ("vector", "rk4"), ("vector", "rk5"), ("auto", "rk5")])
def test_free_fall_from_rest_matches_half_g_t_squared(backend, integrator):
    no_drag = P.perturbed(drag_factor=0.0)
    fleet = QuadrotorFleet([no_drag], backend=backend, integrator=integrator)
    fleet.set_state(0, position=(0.0, 0.0, 2.0))
    fleet.step(500)
    t = 0.5
    assert fleet.positions[0, 2] == pytest.approx(2.0 - 0.5 * P.gravity * t * t, abs=1e-12)
    assert fleet.velocities[0, 2] == pytest.approx(-P.gravity * t, abs=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_free_fall_with_drag_matches_the_exponential_solution(backend):
    # v̇ = -g - (d/m) v  (2.13): v = (g/k)(e^{-kt} - 1), z = z0 - (g/k) t + (g/k²)(1 - e^{-kt}).
    fleet = QuadrotorFleet([P], backend=backend)
    fleet.set_state(0, position=(0.0, 0.0, 3.0))
    fleet.step(700)
    k = P.d_air / P.total_mass
    t = 0.7
    g = P.gravity
    assert fleet.velocities[0, 2] == pytest.approx((g / k) * (math.exp(-k * t) - 1.0), rel=1e-10)
    z = 3.0 - (g / k) * t + (g / k ** 2) * (1.0 - math.exp(-k * t))
    assert fleet.positions[0, 2] == pytest.approx(z, rel=1e-10)


@pytest.mark.parametrize("backend", BACKENDS)
def test_pure_yaw_torque_spins_about_z_only(backend):
    fleet = hover_fleet(P, backend)
    tau = 3e-6
    fleet.set_external_wrench(np.zeros((1, 3)), [[0.0, 0.0, tau]])
    fleet.step(1000)
    s = fleet.state(0)
    # ω_z = τ/I_zz · t exactly (no gyroscopic coupling about a principal axis); x and y stay 0.
    assert s.angular_velocity[2] == pytest.approx(tau / P.I_zz * 1.0, rel=1e-9)
    assert np.abs(s.angular_velocity[:2]).max() < 1e-12
    roll, pitch, yaw = quat.to_euler_zyx(s.quaternion)
    assert abs(roll) < 1e-12 and abs(pitch) < 1e-12
    assert yaw == pytest.approx(0.5 * tau / P.I_zz, rel=1e-6)
    assert s.position[2] == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("backend", BACKENDS)
def test_faster_rotors_2_and_4_yaw_positive_and_keep_level(backend):
    # (2.6): τ_z = b(-Ω1² + Ω2² - Ω3² + Ω4²); rotors 2 and 4 faster give a positive yaw rate.
    fleet = hover_fleet(P, backend)
    omega = allocate_rotor_speeds(P, P.weight, np.array([0.0, 0.0, 2e-6]))
    assert omega[1] > omega[0] and omega[3] > omega[2]
    fleet.set_motor_duty([[duty_for_rotor_speed(P, float(w)) for w in omega]])
    fleet.step(1000)
    w = fleet.angular_velocities[0]
    assert w[2] > 0.02
    assert np.abs(w[:2]).max() < 1e-9


@pytest.mark.parametrize("backend", BACKENDS)
def test_roll_and_pitch_torques_have_the_crazyflie_signs(backend):
    # Front rotors (1, 4) faster pitch the nose up: negative pitch rate about +y? (2.6) gives
    # τ_y = (k_l l/√2)(-Ω1² + Ω2² + Ω3² - Ω4²), so front rotors faster -> τ_y < 0.
    for torque, axis in (((1e-6, 0.0, 0.0), 0), ((0.0, 1e-6, 0.0), 1)):
        fleet = hover_fleet(P, backend)
        omega = allocate_rotor_speeds(P, P.weight, np.array(torque))
        fleet.set_motor_duty([[duty_for_rotor_speed(P, float(w)) for w in omega]])
        fleet.step(50)
        w = fleet.angular_velocities[0]
        assert w[axis] > 0.0
        assert abs(w[1 - axis]) < 1e-3 * abs(w[axis])
    omega = allocate_rotor_speeds(P, P.weight, np.array([0.0, 1e-6, 0.0]))
    assert omega[1] > omega[0] and omega[2] > omega[3]  # rear rotors 2, 3 faster for +τ_y


def analytic_motor(x0: np.ndarray, volts: float, accelerating: bool, t: np.ndarray) -> np.ndarray:
    """Closed-form solution of (2.35) for a constant input, by eigen-decomposition."""
    a, b = system_matrices(P.motor, accelerating)
    x_ss = -np.linalg.solve(a, b * volts)
    lam, vec = np.linalg.eig(a)
    c = np.linalg.solve(vec, (x0 - x_ss).astype(complex))
    return np.real(x_ss[None, :] + (vec @ (c[:, None] * np.exp(np.outer(lam, t)))).T)


@pytest.mark.parametrize("backend", BACKENDS)
def test_motor_step_up_matches_the_linear_model_until_it_overshoots(backend):
    fleet = QuadrotorFleet([P], backend=backend)
    fleet.set_state(0, position=(0.0, 0.0, 10.0))
    u = 0.8
    fleet.set_drive_ratio(np.full((1, 4), u))
    omega, current = [], []
    for _ in range(600):
        fleet.step(1)
        omega.append(fleet.rotor_speeds[0, 0])
        current.append(fleet.motor_currents[0, 0])
    t = np.arange(1, 601) * 1e-3
    ref = analytic_motor(np.zeros(2), u * P.battery_voltage, True, t)
    # Accelerating (I_r⁺) until the first peak of the under-damped response (poles -11.2 ± 10.4j).
    peak = int(np.argmax(omega))
    assert 0.25 < t[peak] < 0.35
    np.testing.assert_allclose(omega[:peak], ref[:peak, 0], rtol=1e-9)
    np.testing.assert_allclose(current[:peak], ref[:peak, 1], rtol=1e-9, atol=1e-12)
    # After the peak Ω̇ < 0 and the heavier I_r⁻ takes over (2.34): it no longer follows I_r⁺.
    assert abs(omega[-1] - ref[-1, 0]) > 1.0
    assert omega[-1] == pytest.approx(P.motor.steady_state_speed(u * P.battery_voltage), rel=0.05)


@pytest.mark.parametrize("backend", BACKENDS)
def test_motor_step_down_follows_the_decelerating_model(backend):
    fleet = QuadrotorFleet([P], backend=backend)
    w0 = P.motor.steady_state_speed(P.battery_voltage)
    fleet.set_state(0, position=(0.0, 0.0, 100.0), rotor_speed=[w0] * 4)
    u = 0.4
    fleet.set_drive_ratio(np.full((1, 4), u))
    omega = []
    for _ in range(1500):
        fleet.step(1)
        omega.append(fleet.rotor_speeds[0, 2])
    t = np.arange(1, 1501) * 1e-3
    x0 = np.array([w0, P.motor.steady_state_current(P.battery_voltage)])
    ref = analytic_motor(x0, u * P.battery_voltage, False, t)
    np.testing.assert_allclose(omega, ref[:, 0], rtol=1e-9)  # over-damped: Ω̇ < 0 throughout


@pytest.mark.parametrize("backend", BACKENDS)
def test_rotor_speed_never_negative_when_motors_cut(backend):
    fleet = QuadrotorFleet([P], backend=backend)
    fleet.set_state(0, position=(0.0, 0.0, 100.0), rotor_speed=[2400.0] * 4)
    fleet.set_drive_ratio(np.zeros((1, 4)))
    lowest = np.inf
    for _ in range(40):
        fleet.step(100)
        lowest = min(lowest, float(fleet.rotor_speeds.min()))
    assert lowest >= 0.0
    assert fleet.rotor_speeds.max() < 60.0  # spun down


@pytest.mark.parametrize("backend", BACKENDS)
def test_quaternion_norm_stays_one_over_60s_of_tumbling(backend):
    fleet = QuadrotorFleet([P.perturbed(inertia_factor=1.05)], backend=backend)
    fleet.set_state(0, position=(0.0, 0.0, 5.0), angular_velocity=(4.0, -3.0, 6.0),
                    quaternion=quat.from_euler_zyx(0.4, -0.3, 1.0))
    # Hold it up with an external force and keep it tumbling with an off-axis torque.
    fleet.set_external_wrench([[0.0, 0.0, P.weight]], [[2e-7, -1e-7, 3e-7]])
    worst = 0.0
    for _ in range(60):
        fleet.step(1000)
        worst = max(worst, abs(float(np.linalg.norm(fleet.quaternions[0])) - 1.0))
    assert np.abs(fleet.angular_velocities[0]).max() > 1.0  # it did tumble
    assert worst < 1e-9


@pytest.mark.parametrize("backend", BACKENDS)
def test_torque_free_tumbling_conserves_angular_momentum(backend):
    # Euler's equations (2.18) with no torque: |I ω| and the kinetic energy are invariants.
    fleet = QuadrotorFleet([P], backend=backend)
    fleet.set_state(0, position=(0.0, 0.0, 5.0), angular_velocity=(5.0, 0.2, 3.0))
    fleet.set_external_wrench([[0.0, 0.0, P.weight]], np.zeros((1, 3)))
    inertia = np.array(P.inertia)
    w0 = fleet.angular_velocities[0]
    fleet.step(5000)
    w = fleet.angular_velocities[0]
    q = fleet.quaternions[0]
    # Angular momentum is constant in the WORLD frame: R{q} I ω.
    np.testing.assert_allclose(quat.rotate(q, inertia * w), inertia * w0, rtol=1e-8, atol=1e-14)
    assert np.sum(inertia * w * w) == pytest.approx(np.sum(inertia * w0 * w0), rel=1e-8)


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_drone_never_goes_below_the_floor_and_rests_on_it(backend):
    fleet = QuadrotorFleet([P.perturbed(drag_factor=0.0), P], backend=backend)
    fleet.set_state(0, position=(0.0, 0.0, 1.5), quaternion=quat.from_euler_zyx(0.5, 0.2, 1.0),
                    angular_velocity=(1.0, 2.0, 0.5))
    fleet.set_state(1, position=(1.0, 0.0, 0.0))
    fleet.set_motor_duty([[0.0] * 4, [0.3] * 4])  # 0.3 duty is below hover
    lowest = np.inf
    for _ in range(2000):
        fleet.step(1)
        lowest = min(lowest, float(fleet.positions[:, 2].min()))
    assert lowest >= 0.0
    s = fleet.state(0)
    assert s.on_ground and s.position[2] == 0.0
    np.testing.assert_allclose(s.velocity, 0.0, atol=0)
    roll, pitch, _yaw = quat.to_euler_zyx(s.quaternion)
    assert abs(roll) < 1e-12 and abs(pitch) < 1e-12  # settled level on its motor mounts
    assert fleet.last_impact_speed[0] == pytest.approx(math.sqrt(2 * P.gravity * 1.5), rel=0.01)
    assert fleet.state(1).on_ground and fleet.positions[1, 2] == 0.0
    # Arriving upside down, it stays on its back.
    flipped = QuadrotorFleet([P], backend=backend)
    flipped.set_state(0, position=(0.0, 0.0, 0.3), quaternion=quat.from_euler_zyx(3.0, 0.1, 0.5))
    flipped.step(400)
    s = flipped.state(0)
    assert s.on_ground and quat.rotate(s.quaternion, [0.0, 0.0, 1.0])[2] == pytest.approx(-1.0)
    assert quat.to_euler_zyx(s.quaternion)[2] == pytest.approx(0.5, abs=1e-9)  # yaw kept
    np.testing.assert_allclose(flipped.specific_force_body()[0], [0.0, 0.0, -P.gravity], atol=1e-9)
    # Enough duty lifts it off again.
    fleet.set_motor_duty([[0.7] * 4, [0.7] * 4])
    fleet.step(800)
    assert fleet.positions[:, 2].min() > 0.05
    assert not fleet.on_ground.any()


def gusty_world(seed: int, backend: str) -> SimWorld:
    world = SimWorld([P, P.perturbed(payload_grams=4.0)], WorldConfig(seed=seed, backend=backend),
                     disturbances=[Gust(sigma=0.01, tau=0.3),
                                   SinusoidalWrench(amplitude=0.01, angular_frequency=3.0)],
                     initial_positions=[[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]])
    world.set_motor_duty(np.full((2, 4), 0.56))
    return world


@pytest.mark.parametrize("backend", BACKENDS)
def test_same_seed_gives_bit_identical_trajectories(backend):
    a, b, c = gusty_world(7, backend), gusty_world(7, backend), gusty_world(8, backend)
    traj = {k: [] for k in "abc"}
    for _ in range(20):
        for key, w in zip("abc", (a, b, c), strict=True):
            w.step(50)
            traj[key].append(w.fleet.state_vector())
    assert np.array_equal(np.array(traj["a"]), np.array(traj["b"]))
    assert not np.array_equal(np.array(traj["a"]), np.array(traj["c"]))


def test_scalar_and_vector_kernels_agree():
    params = [P, P.perturbed(mass_factor=1.8, inertia_factor=1.05, battery_voltage=3.3),
              P.perturbed(payload_grams=3.0)]
    results = []
    for backend in BACKENDS:
        fleet = QuadrotorFleet(params, backend=backend)
        for i in range(3):
            fleet.set_state(i, position=(i, 0.0, 1.0), quaternion=quat.from_euler_zyx(0.05 * i, -0.02, 0.3),
                            velocity=(0.1, -0.1 * i, 0.2), angular_velocity=(0.2, -0.1, 0.05 * i),
                            rotor_speed=[1600.0 + 50 * i, 1700.0, 1750.0, 1650.0])
        fleet.set_motor_duty([[0.55, 0.54, 0.56, 0.55], [0.9] * 4, [0.5, 0.52, 0.5, 0.52]])
        fleet.set_external_wrench([[0.01, 0.0, -0.02], [0.0, 0.05, 0.0], [0.0, 0.0, 0.0]],
                                  [[1e-7, 0.0, 0.0], [0.0, 0.0, 2e-7], [0.0, -1e-7, 0.0]])
        fleet.step(400)
        results.append(fleet.state_vector())
    scale = np.maximum(np.abs(results[0]), 1.0)
    assert np.max(np.abs(results[0] - results[1]) / scale) < 1e-9


def test_rk4_and_rk5_agree_and_are_accurate():
    states = []
    for integrator in ("rk4", "rk5"):
        fleet = hover_fleet(P, "vector", integrator=integrator)
        fleet.set_state(0, position=(0.0, 0.0, 1.0), angular_velocity=(1.0, -2.0, 0.5),
                        rotor_speed=[P.hover_rotor_speed] * 4)
        fleet.step(500)
        states.append(fleet.state_vector())
    assert np.max(np.abs(states[0] - states[1])) < 1e-8


def test_each_drone_evolves_independently_in_a_fleet():
    params = [P, P.perturbed(mass_factor=1.5), P.perturbed(battery_voltage=3.0)]
    fleet = QuadrotorFleet(params, backend="vector")
    singles = [QuadrotorFleet([p], backend="vector") for p in params]
    duty = [[0.6, 0.6, 0.6, 0.6], [0.7, 0.71, 0.7, 0.69], [0.5, 0.5, 0.55, 0.55]]
    for i, s in enumerate(singles):
        fleet.set_state(i, position=(0.0, 0.0, 1.0))
        s.set_state(0, position=(0.0, 0.0, 1.0))
        s.set_motor_duty([duty[i]])
    fleet.set_motor_duty(duty)
    fleet.step(300)
    for i, s in enumerate(singles):
        s.step(300)
        np.testing.assert_allclose(fleet.state_vector()[i], s.state_vector()[0], rtol=1e-12,
                                   atol=1e-12)


@pytest.mark.parametrize("bad", [-1e-3, 0.0, math.nan, math.inf, 0.5])
def test_bad_step_sizes_are_rejected_with_the_value(bad):
    with pytest.raises(ParameterError, match="step"):
        QuadrotorFleet([P], step=bad)
    with pytest.raises(ParameterError, match="step"):
        WorldConfig(step=bad) if bad != 0.5 else QuadrotorFleet([P], step=bad)


def test_bad_inputs_are_rejected():
    fleet = QuadrotorFleet([P])
    with pytest.raises(ParameterError, match="motor duty must be finite"):
        fleet.set_motor_duty([[0.5, math.nan, 0.5, 0.5]])
    with pytest.raises(ParameterError, match="shape"):
        fleet.set_motor_duty([[0.5, 0.5]])
    with pytest.raises(ParameterError, match="battery voltage"):
        fleet.set_battery_voltage([7.0])
    with pytest.raises(ParameterError, match="quaternion"):
        fleet.set_state(0, quaternion=(0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ParameterError, match="rotor speeds"):
        fleet.set_state(0, rotor_speed=[-1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ParameterError, match="integrator"):
        QuadrotorFleet([P], integrator="euler")
    with pytest.raises(ParameterError, match="backend"):
        QuadrotorFleet([P], backend="gpu")
    # The per-drone kernel writes out the classical RK4 step; other tableaus run on the fleet kernel.
    with pytest.raises(ParameterError, match="scalar backend integrates with rk4 only, not 'rk5'"):
        QuadrotorFleet([P], backend="scalar", integrator="rk5")
    assert QuadrotorFleet([P], integrator="rk5").backend == "vector"
    assert QuadrotorFleet([P]).backend == "scalar"
    # Duty outside [0, 1] is clipped, not an error: a motor cannot exceed full duty.
    fleet.set_motor_duty([[2.0, -1.0, 1.0, 0.0]])
    np.testing.assert_allclose(fleet.drive_ratio[0, 1], 0.0)
    assert fleet.drive_ratio[0, 0] == fleet.drive_ratio[0, 2] <= 1.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_accelerometer_reads_plus_one_g_at_rest_and_thrust_over_mass_in_flight(backend):
    fleet = hover_fleet(P, backend, n=2)
    fleet.set_state(1, position=(1.0, 0.0, 0.0))  # resting on the floor, motors off
    fleet.set_motor_duty([[duty_for_rotor_speed(P, P.hover_rotor_speed)] * 4, [0.0] * 4])
    fleet.step(5)
    f = fleet.specific_force_body()
    np.testing.assert_allclose(f[0], [0.0, 0.0, P.gravity], atol=1e-6)  # hover: thrust = weight
    np.testing.assert_allclose(f[1], [0.0, 0.0, P.gravity], atol=1e-12)  # floor carries it
    # Free fall: an accelerometer reads nothing (no drag at rest, motors off).
    falling = QuadrotorFleet([P.perturbed(drag_factor=0.0)], backend=backend)
    falling.set_state(0, position=(0.0, 0.0, 5.0), quaternion=quat.from_euler_zyx(0.3, 0.2, 0.1))
    falling.step(10)
    np.testing.assert_allclose(falling.specific_force_body()[0], 0.0, atol=1e-12)
    # Tilted on the floor: gravity's reaction seen in the body frame (R^T g z).
    tilted = QuadrotorFleet([P], backend=backend)
    q = quat.from_euler_zyx(0.0, 0.0, 0.7)
    tilted.set_state(0, quaternion=q)
    tilted.step(2)
    np.testing.assert_allclose(tilted.specific_force_body()[0], [0.0, 0.0, P.gravity], atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_fast_single_drone_paths_match_the_array_paths(backend):
    a = QuadrotorFleet([P, P], backend=backend)
    b = QuadrotorFleet([P, P], backend=backend)
    for f in (a, b):
        f.set_state(0, position=(0.0, 0.0, 1.0), quaternion=quat.from_euler_zyx(0.2, -0.1, 0.4),
                    velocity=(0.3, 0.0, -0.2), rotor_speed=[1700.0] * 4)
        f.set_state(1, position=(1.0, 0.0, 0.0))
    duty = [[0.55, 0.5, 0.6, 0.52], [0.0, 0.0, 0.0, 0.0]]
    a.set_motor_duty(duty)
    a.set_battery_voltage([3.5, 3.7])
    b.set_drone_motor_duty(0, duty[0])
    b.set_drone_battery_voltage(0, 3.5)
    np.testing.assert_array_equal(a.drive_ratio, b.drive_ratio)
    a.step(50)
    b.step(50)
    np.testing.assert_array_equal(a.state_vector(), b.state_vector())
    for i in range(2):
        w, f, z, om = b.sensor_truth(i)
        np.testing.assert_array_equal(f, b.specific_force_body(i))
        np.testing.assert_allclose(w, b.angular_velocities[i], atol=0)
        assert z == b.positions[i, 2] and om == tuple(b.rotor_speeds[i])
    with pytest.raises(ParameterError, match="finite"):
        b.set_drone_motor_duty(0, [0.5, math.nan, 0.5, 0.5])
    with pytest.raises(ParameterError, match="battery voltage"):
        b.set_drone_battery_voltage(0, 6.0)


def random_drone_state(rng: np.random.Generator) -> dict[str, float]:
    """A tumbling, moving drone with arbitrary held inputs, as the arguments of rigid_body_derivative."""
    q = quat.from_euler_zyx(*rng.uniform(-3.0, 3.0, 3))
    names = ("q0", "q1", "q2", "q3", "wx", "wy", "wz", "vx", "vy", "vz", "thrust", "ax", "ay", "az",
             "fx", "fy", "fz")
    values = [*q, *rng.uniform(-8.0, 8.0, 3), *rng.uniform(-3.0, 3.0, 3), rng.uniform(5.0, 20.0),
              *rng.uniform(-50.0, 50.0, 3), *rng.uniform(-12.0, 2.0, 3)]
    return dict(zip(names, (float(v) for v in values), strict=True))


def test_rotor_accelerations_are_the_mixer_2_9a_over_mass_and_inertia():
    # (2.4), (2.6): [T, τ] = M Ω²; the kernels use T/m and I⁻¹ τ (+ the external I⁻¹ τ_ext).
    rng = np.random.default_rng(3)
    for p in (P, CRAZYFLIE_2_0_SIMULATED, P.perturbed(mass_factor=1.8, inertia_factor=1.05)):
        fleet = QuadrotorFleet([p])
        gains = fleet._consts[0].gains
        for _ in range(20):
            omega = rng.uniform(0.0, p.max_rotor_speed, 4)
            ext = rng.uniform(-5.0, 5.0, 3)
            got = rotor_accelerations(*gains, *(omega * omega), *ext)
            wrench = mixer_matrix(p) @ (omega * omega)
            expected = wrench / np.array([p.total_mass, *p.inertia]) + np.array([0.0, *ext])
            np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-9)


def test_rigid_body_derivative_is_2_22_written_with_the_quaternion_module():
    # Independent forms: q̇ = ½ q ⊗ [0; ω] (2.21), Euler's ω̇ = I⁻¹(τ − ω × Iω) (2.18),
    # V̇ = (T/m) R{q} ẑ − g ẑ − (d/m) V + F/m (2.15), Ṗ = V.
    rng = np.random.default_rng(4)
    p = P.perturbed(inertia_factor=1.05, mass_factor=1.3)
    inertia = np.array(p.inertia)
    for _ in range(50):
        a = random_drone_state(rng)
        out = rigid_body_derivative(**a, g2=p.gamma_rot[0], g3=p.gamma_rot[1], g4=p.gamma_rot[2],
                                    g1=p.gamma1)
        q = np.array([a["q0"], a["q1"], a["q2"], a["q3"]])
        w = np.array([a["wx"], a["wy"], a["wz"]])
        v = np.array([a["vx"], a["vy"], a["vz"]])
        np.testing.assert_allclose(out[0:4], quat.kinematics(q, w), rtol=1e-12, atol=1e-12)
        torque_acc = np.array([a["ax"], a["ay"], a["az"]])
        euler = torque_acc - np.cross(w, inertia * w) / inertia
        np.testing.assert_allclose(out[4:7], euler, rtol=1e-12, atol=1e-9)
        accel = (a["thrust"] * quat.to_rotation_matrix(q)[:, 2] + np.array([a["fx"], a["fy"], a["fz"]])
                 - p.d_air / p.total_mass * v)
        np.testing.assert_allclose(out[7:10], accel, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(out[10:13], v)


def test_the_fleet_kernel_tables_evaluate_the_same_derivative():
    # The fleet kernel reads its product tables off rigid_body_derivative; evaluated on the wide
    # layout [state, 1, P, inputs, γ₂..γ₄, γ₁] they must give the function's derivative.
    from groundstation.control.vehicle import quadrotor_fleet as qf

    rng = np.random.default_rng(5)
    p = CRAZYFLIE_2_0_SIMULATED
    constants = {"g2": p.gamma_rot[0], "g3": p.gamma_rot[1], "g4": p.gamma_rot[2], "g1": p.gamma1}
    for _ in range(20):
        a = random_drone_state(rng)
        wide = np.array([{**a, **constants, "one": 1.0, "px": 0.3, "py": -0.2, "pz": 1.1}[name]
                         for name in qf._WIDE_COLUMNS])
        y = wide @ qf._SELECT
        k = qf._NTERMS
        table = (y[:k] * y[k:2 * k] * y[2 * k:]) @ qf._COEF
        direct = rigid_body_derivative(**a, **constants)
        np.testing.assert_allclose(table[list(qf._DERIVATIVE_ROWS)], direct, rtol=1e-12, atol=1e-12)
        assert np.all(table[[qf._ONE, *range(qf._NSTATE, qf._NWIDE)]] == 0.0)  # constants stay

