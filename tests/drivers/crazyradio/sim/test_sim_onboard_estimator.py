"""The simulated firmware's onboard estimators, fed by the physics through the simulated IMU.

Complementary (sensfusion6 + altitude estimator): levels itself, legacy pitch sign, yaw unobserved,
baro altitude above sea level, external poses dropped. Kalman: tracks an extpose (yaw included),
keeps a wrong yaw with extpos only, resets itself out of bounds.
"""

import dataclasses
import math

import numpy as np
import pytest

from groundstation.control.math import quaternion as quat
from groundstation.control.vehicle.params import CrazyflieParams
from groundstation.control.vehicle.quadrotor_fleet import QuadrotorFleet
from groundstation.drivers.crazyradio.sim.onboard_estimator import (
    ComplementaryEstimator,
    EstimatedState,
    KalmanEstimator,
    KalmanParams,
    make_estimator,
)
from groundstation.drivers.crazyradio.sim.sensors import (
    IDEAL_IMU,
    Barometer,
    BarometerParams,
    ImuModel,
    ImuNoise,
)

P = CrazyflieParams()

#: The BMI088 model after the firmware's boot calibration has removed the gyro's power-up bias
#: (sensors_bmi088_bmp3xx.c); white noise, bias walks and the accelerometer bias remain.
CALIBRATED_IMU = dataclasses.replace(ImuNoise(), gyro_initial_bias_std=0.0)


def held_fleet(quaternion=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 1.0)):
    """One Crazyflie in the air, rotors off, held still by an external force equal to its weight."""
    fleet = QuadrotorFleet([P])
    fleet.set_state(0, position=position, quaternion=quaternion)
    fleet.set_external_wrench(np.array([[0.0, 0.0, P.weight]]), np.zeros((1, 3)))
    return fleet


def run_complementary(fleet, imu, seconds, est=None, gyro_offset_dps=(0.0, 0.0, 0.0)):
    """The firmware's 250 Hz attitude loop on the simulated IMU (physics stepped at 1 kHz)."""
    est = est or ComplementaryEstimator()
    offset = np.asarray(gyro_offset_dps)
    for _ in range(round(seconds * 250)):
        fleet.step(4)
        s = fleet.state(0)
        acc, gyro = imu.sample(fleet.specific_force_body(0), s.angular_velocity, 0.004)
        est.update_imu(gyro + offset, acc, 0.004)
    return est


def rpy_deg(q):
    return tuple(math.degrees(float(a)) for a in quat.to_euler_zyx(np.asarray(q)))


# ------------------------------------------------------------------ complementary


def test_complementary_level_at_rest_converges_to_zero_roll_and_pitch():
    fleet = QuadrotorFleet([P])
    fleet.set_state(0, position=(0.0, 0.0, 0.0))  # on the floor
    imu = ImuModel(dataclasses.replace(CALIBRATED_IMU, accel_initial_bias_std=0.0), np.random.default_rng(1))
    est = run_complementary(fleet, imu, 3.0)
    s = est.state()
    assert abs(s.roll_deg) < 0.3
    assert abs(s.pitch_deg) < 0.3
    assert s.quaternion[0] == pytest.approx(1.0, abs=1e-4)


def test_complementary_tilted_static_drone_converges_to_roll_and_legacy_pitch():
    # RH roll +20 deg, RH pitch +10 deg (nose down): the firmware reports roll +20 and LEGACY
    # pitch -10 (positive = nose up); its quaternion stays right-handed (RH pitch +10).
    q_true = quat.from_euler_zyx(math.radians(20.0), math.radians(10.0), 0.0)
    fleet = held_fleet(q_true)
    imu = ImuModel(dataclasses.replace(CALIBRATED_IMU, accel_initial_bias_std=0.0), np.random.default_rng(2))
    est = run_complementary(fleet, imu, 3.0)
    early = est.state()
    # Mahony with 2Kp = 0.8: the tilt error decays with τ = 1/Kp = 2.5 s.
    assert 10.0 < early.roll_deg < 17.0
    assert -8.5 < early.pitch_deg < -4.0
    run_complementary(fleet, imu, 7.0, est)
    s = est.state()
    assert s.roll_deg == pytest.approx(20.0, abs=1.0)
    assert s.pitch_deg == pytest.approx(-10.0, abs=1.0)
    roll, pitch, _ = rpy_deg(s.quaternion)
    assert roll == pytest.approx(20.0, abs=1.0)
    assert pitch == pytest.approx(10.0, abs=1.0)  # the quaternion is NOT pitch-negated


def test_complementary_yaw_starts_at_zero_whatever_the_heading_and_drifts_with_gyro_bias():
    q_true = quat.from_euler_zyx(0.0, 0.0, math.radians(90.0))
    imu = ImuModel(dataclasses.replace(IDEAL_IMU, accel_noise_density=175e-6, gyro_noise_density=0.014),
                   np.random.default_rng(3))
    est = run_complementary(held_fleet(q_true), imu, 4.0)
    assert abs(est.state().yaw_deg) < 0.5  # no magnetometer: heading 90 deg is not seen
    assert abs(est.state().roll_deg) < 0.5

    # A +0.5 deg/s z bias integrates straight into yaw: the accelerometer cannot correct it.
    drifting = run_complementary(held_fleet(q_true), imu, 6.0, gyro_offset_dps=(0.0, 0.0, 0.5))
    s = drifting.state()
    assert s.yaw_deg == pytest.approx(3.0, abs=0.2)
    assert abs(s.roll_deg) < 0.5 and abs(s.pitch_deg) < 0.5


def test_complementary_roll_pitch_gyro_bias_is_corrected_by_the_accelerometer():
    # A 1 deg/s x bias would roll the estimate 10 deg in 10 s; the accelerometer holds it to
    # bias/Kp = 1 / 0.4 ≈ 2.5 deg, and the small integral term slowly trims it further.
    imu = ImuModel(IDEAL_IMU, np.random.default_rng(0))
    est = run_complementary(held_fleet(), imu, 10.0, gyro_offset_dps=(1.0, 0.0, 0.0))
    assert 1.5 < est.state().roll_deg < 2.6


def test_complementary_altitude_is_filtered_baro_above_sea_level_not_zeroed():
    est = ComplementaryEstimator()
    baro = Barometer(BarometerParams(lab_altitude_asl_m=40.0, bias_random_walk_m=0.0),
                     np.random.default_rng(6))
    fleet = held_fleet(position=(0.7, -0.3, 1.0))
    imu = ImuModel(CALIBRATED_IMU, np.random.default_rng(7))
    first = baro.sample(1.0, 0.01)
    est.update_baro(first.asl_m, 0.01)
    assert est.state().position[2] == first.asl_m  # the first sample is taken as is
    zs = []
    for k in range(300):  # 3 s: baro at 100 Hz, IMU at 250 Hz
        if k % 2 == 0:
            run_complementary(fleet, imu, 0.02, est)
        est.update_baro(baro.sample(float(fleet.state(0).position[2]), 0.01).asl_m, 0.01)
        zs.append(est.state().position[2])
    s = est.state()
    assert s.position[0] == 0.0 and s.position[1] == 0.0  # no horizontal estimate
    assert np.mean(zs[100:]) == pytest.approx(41.0, abs=0.05)
    # The IIR (α = 0.9 at 100 Hz) smooths the 0.1 m baro noise to a few centimetres.
    assert np.std(zs[100:]) < 0.05
    assert abs(s.velocity[2]) < 1.0


def test_complementary_altitude_follows_a_climb_with_the_iir_lag():
    est = ComplementaryEstimator()
    baro = Barometer(BarometerParams(noise_std_m=0.0, bias_random_walk_m=0.0), np.random.default_rng(0))
    for _ in range(100):
        est.update_baro(baro.sample(0.0, 0.01).asl_m, 0.01)
    for _ in range(100):  # step of +1 m: after 1 s the 0.9 IIR has converged
        est.update_baro(baro.sample(1.0, 0.01).asl_m, 0.01)
    assert est.state().position[2] == pytest.approx(41.0, abs=1e-3)
    est2 = ComplementaryEstimator()
    est2.update_baro(40.0, 0.01)
    est2.update_baro(41.0, 0.01)
    assert est2.state().position[2] == pytest.approx(40.1)  # one IIR step: 0.9·40 + 0.1·41
    assert est2.state().velocity[2] == pytest.approx(10.0)  # Δz/dt


def test_complementary_drops_external_position_and_pose():
    est = ComplementaryEstimator()
    assert est.accepts_external_pose is False
    before = est.state()
    assert est.update_pose((1.0, 2.0, 3.0), (0.0, 0.0, math.sin(0.5), math.cos(0.5)), 0.01, 0.005) is False
    assert est.update_position((1.0, 2.0, 3.0), 0.01) is False
    assert est.state() == before
    assert est.dropped_external == 2


def test_complementary_rejects_non_finite_inputs_naming_them():
    est = ComplementaryEstimator()
    with pytest.raises(ValueError, match="gyro_dps"):
        est.update_imu((0.0, float("nan"), 0.0), (0.0, 0.0, 1.0), 0.004)
    with pytest.raises(ValueError, match="acc_g"):
        est.update_imu((0.0, 0.0, 0.0), (0.0, 0.0), 0.004)
    with pytest.raises(ValueError, match="dt"):
        est.update_imu((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), -0.004)
    with pytest.raises(ValueError, match="asl_m"):
        est.update_baro(float("inf"), 0.01)


# ------------------------------------------------------------------ Kalman


def run_kalman(fleet, est, seconds, rng, pose=True, imu=None, pos_noise_m=0.001, quat_noise_rad=0.001,
               flying=False):
    """IMU at 500 Hz into the Kalman filter; extpose (or extpos) at 100 Hz from noisy truth."""
    imu = imu or ImuModel(CALIBRATED_IMU, rng)
    for k in range(round(seconds * 500)):
        fleet.step(2)
        s = fleet.state(0)
        acc, gyro = imu.sample(fleet.specific_force_body(0), s.angular_velocity, 0.002)
        est.update_imu(gyro, acc, 0.002, flying=flying)
        if k % 5 == 4:
            xyz = s.position + rng.normal(0.0, pos_noise_m, 3)
            if pose:
                tilt = quat.from_rotation_vector(rng.normal(0.0, quat_noise_rad, 3))
                q_meas = quat.multiply(s.quaternion, tilt)
                # On the wire (and in update_pose) the quaternion is x, y, z, w.
                est.update_pose(xyz, quat.to_xyzw(q_meas), 0.01, 4.5e-3)
            else:
                est.update_position(xyz, 0.01)
    return est


def test_kalman_with_extpose_tracks_true_yaw_and_position():
    q_true = quat.from_euler_zyx(0.0, 0.0, math.radians(90.0))
    fleet = held_fleet(q_true, position=(1.0, -0.5, 1.2))
    est = run_kalman(fleet, KalmanEstimator(), 2.0, np.random.default_rng(10))
    s = est.state()
    assert s.yaw_deg == pytest.approx(90.0, abs=2.0)
    assert abs(s.roll_deg) < 1.0 and abs(s.pitch_deg) < 1.0
    np.testing.assert_allclose(s.position, (1.0, -0.5, 1.2), atol=0.03)
    assert np.linalg.norm(s.velocity) < 0.15
    assert est.reset_count == 0


def test_kalman_attitude_reversion_acts_on_the_ground_only():
    # Not flying, the firmware pulls the attitude towards the boot one (attitudeReversion 0.001 per
    # prediction): against a 100 Hz extpose this leaves a small yaw offset towards 0. In flight it
    # does not, and the yaw error is the measurement noise only.
    q_true = quat.from_euler_zyx(0.0, 0.0, math.radians(90.0))
    ground = run_kalman(held_fleet(q_true), KalmanEstimator(), 1.0, np.random.default_rng(14))
    flying = run_kalman(held_fleet(q_true), KalmanEstimator(), 1.0, np.random.default_rng(14), flying=True)
    ground_err = ground.state().yaw_deg - 90.0
    flying_err = flying.state().yaw_deg - 90.0
    assert -1.5 < ground_err < -0.3
    assert abs(flying_err) < 0.3


def test_kalman_in_flight_uses_only_the_thrust_axis_of_the_accelerometer():
    # 0.3 g along body x: on the ground it is a real acceleration; in flight the firmware takes the
    # accelerometer to measure thrust along body z only, so it is ignored.
    ground, flying = KalmanEstimator(), KalmanEstimator()
    for _ in range(50):  # 0.1 s at 500 Hz
        ground.update_imu((0.0, 0.0, 0.0), (0.3, 0.0, 1.0), 0.002)
        flying.update_imu((0.0, 0.0, 0.0), (0.3, 0.0, 1.0), 0.002, flying=True)
    assert ground.state().velocity[0] == pytest.approx(0.3 * 9.81 * 0.1, rel=0.05)
    assert abs(flying.state().velocity[0]) < 1e-9


def test_kalman_extpose_keeps_the_legacy_pitch_sign():
    q_true = quat.from_euler_zyx(math.radians(-15.0), math.radians(10.0), math.radians(30.0))
    fleet = held_fleet(q_true, position=(0.0, 0.0, 0.5))
    est = run_kalman(fleet, KalmanEstimator(), 1.5, np.random.default_rng(11))
    s = est.state()
    assert s.roll_deg == pytest.approx(-15.0, abs=1.5)
    assert s.pitch_deg == pytest.approx(-10.0, abs=1.5)  # legacy: RH +10 (nose down) is -10
    assert s.yaw_deg == pytest.approx(30.0, abs=2.0)
    assert rpy_deg(s.quaternion)[1] == pytest.approx(10.0, abs=1.5)


def test_kalman_with_extpos_only_tracks_position_but_not_yaw():
    q_true = quat.from_euler_zyx(0.0, 0.0, math.radians(90.0))
    fleet = held_fleet(q_true, position=(1.0, -0.5, 1.2))
    est = run_kalman(fleet, KalmanEstimator(), 2.0, np.random.default_rng(12), pose=False)
    s = est.state()
    np.testing.assert_allclose(s.position, (1.0, -0.5, 1.2), atol=0.03)
    # A still drone gives no horizontal acceleration, so the booted yaw (0) is kept.
    assert abs(s.yaw_deg) < 10.0
    assert abs(s.yaw_deg - 90.0) > 45.0


def test_kalman_resets_itself_when_the_position_goes_out_of_bounds():
    est = KalmanEstimator(KalmanParams(initial_position=(0.5, 0.5, 0.0)))
    est.update_position((3.0, 4.0, 1.0), 0.01)
    assert est.state().position == pytest.approx((3.0, 4.0, 1.0), abs=0.01)
    # A position far away (> kalman.maxPos = 100 m): the confident filter moves halfway at first
    # (P ≈ R), then passes 100 m at the next updates and re-initialises itself.
    est.update_position((150.0, 0.0, 0.0), 0.01)
    assert est.reset_count == 0
    assert 50.0 < est.state().position[0] < 100.0
    for _ in range(3):
        est.update_position((150.0, 0.0, 0.0), 0.01)
        if est.reset_count:
            break
    assert est.reset_count == 1
    assert est.state().position == pytest.approx((0.5, 0.5, 0.0))
    assert est.state().yaw_deg == 0.0


def test_kalman_resets_itself_when_the_velocity_goes_out_of_bounds():
    est = KalmanEstimator()
    # 3 g forward on the ground: the body velocity passes kalman.maxVel = 10 m/s after ~0.34 s.
    for _ in range(250):
        est.update_imu((0.0, 0.0, 0.0), (3.0, 0.0, 1.0), 0.002)
    assert est.reset_count >= 1
    assert np.linalg.norm(est.state().velocity) < 10.0


def test_kalman_accepts_external_pose_and_rejects_bad_packets():
    est = KalmanEstimator()
    assert est.accepts_external_pose is True
    assert est.update_pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.01, 0.0045) is True
    with pytest.raises(ValueError, match="quat_xyzw"):
        est.update_pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), 0.01, 0.0045)
    with pytest.raises(ValueError, match="xyz_m"):
        est.update_position((float("nan"), 0.0, 0.0), 0.01)
    with pytest.raises(ValueError, match="std_m"):
        est.update_position((0.0, 0.0, 0.0), 0.0)
    with pytest.raises(ValueError, match="gyro_dps"):
        est.update_imu((0.0, 0.0, float("inf")), (0.0, 0.0, 1.0), 0.01)
    assert est.update_baro(40.0, 0.02) is False  # the firmware's Kalman does not fuse the baro


def test_kalman_reset_sets_the_initial_pose():
    est = KalmanEstimator()
    est.reset(position_m=(1.0, 2.0, 0.0), yaw_rad=math.pi / 2)
    s = est.state()
    assert s.position == pytest.approx((1.0, 2.0, 0.0))
    assert s.yaw_deg == pytest.approx(90.0)
    assert est.reset_count == 0  # a commanded reset is not an out-of-bounds one


def test_kalman_at_rest_without_external_data_stays_put_and_level():
    fleet = held_fleet()
    est = KalmanEstimator()
    imu = ImuModel(dataclasses.replace(CALIBRATED_IMU, accel_initial_bias_std=0.0), np.random.default_rng(13))
    for _ in range(500):  # 1 s at 500 Hz
        s = fleet.state(0)
        acc, gyro = imu.sample(fleet.specific_force_body(0), s.angular_velocity, 0.002)
        est.update_imu(gyro, acc, 0.002)
    s = est.state()
    assert abs(s.roll_deg) < 0.5 and abs(s.pitch_deg) < 0.5
    assert np.linalg.norm(s.position) < 0.05
    assert isinstance(s, EstimatedState)


def test_make_estimator_follows_the_stabilizer_estimator_parameter():
    assert isinstance(make_estimator(0), ComplementaryEstimator)
    assert isinstance(make_estimator(1), ComplementaryEstimator)
    assert isinstance(make_estimator(2), KalmanEstimator)
    with pytest.raises(ValueError, match="estimator_type"):
        make_estimator(3)
