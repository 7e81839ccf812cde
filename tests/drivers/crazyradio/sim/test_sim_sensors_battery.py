"""Simulated IMU, barometer and battery: firmware units, signs, noise statistics, determinism."""

import dataclasses
import itertools
import math

import numpy as np
import pytest

from groundstation.control.math import quaternion as quat
from groundstation.control.vehicle.params import BITCRAZE_THRUST_TABLE, GRAVITY, CrazyflieParams
from groundstation.control.vehicle.quadrotor_fleet import QuadrotorFleet
from groundstation.drivers.crazyradio.sim.battery import BatteryModel, BatteryParams, motor_current_estimate
from groundstation.drivers.crazyradio.sim.sensors import (
    IDEAL_IMU,
    Barometer,
    BarometerModel,
    BarometerParams,
    ImuModel,
    ImuNoise,
    asl_from_pressure,
    pressure_from_asl,
)

P = CrazyflieParams()


def held_fleet(quaternion=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 1.0), angular_velocity=(0.0, 0.0, 0.0)):
    """One Crazyflie in the air, rotors off, held up by an external force equal to its weight."""
    fleet = QuadrotorFleet([P])
    fleet.set_state(0, position=position, quaternion=quaternion, angular_velocity=angular_velocity)
    fleet.set_external_wrench(np.array([[0.0, 0.0, P.weight]]), np.zeros((1, 3)))
    return fleet


def sample_many(imu, fleet, n, dt=1e-3):
    acc, gyro = [], []
    for _ in range(n):
        s = fleet.state(0)
        a, g = imu.sample(fleet.specific_force_body(0), s.angular_velocity, dt)
        acc.append(a)
        gyro.append(g)
    return np.array(acc), np.array(gyro)


# ------------------------------------------------------------------ IMU


def test_accelerometer_reads_plus_one_g_on_z_at_rest_on_the_floor():
    fleet = QuadrotorFleet([P])
    fleet.set_state(0, position=(0.0, 0.0, 0.0))
    fleet.step(5)
    assert fleet.state(0).on_ground
    imu = ImuModel(ImuNoise(), np.random.default_rng(11))
    acc, gyro = sample_many(imu, fleet, 400)
    mean = acc.mean(axis=0)
    # Within the bias (0.01 g std) and the averaged white noise; z is +1 g, not -1 g or 9.81.
    assert mean[2] == pytest.approx(1.0, abs=0.04)
    assert np.all(np.abs(mean[:2]) < 0.04)
    assert np.all(np.abs(gyro.mean(axis=0)) < 2.0)  # deg/s: bias (0.5 deg/s std) only


def test_ideal_accelerometer_is_exactly_one_g_at_rest_and_zero_in_free_fall():
    imu = ImuModel(IDEAL_IMU, np.random.default_rng(0))
    rest = QuadrotorFleet([P])
    rest.set_state(0, position=(0.0, 0.0, 0.0))
    rest.step(2)
    acc, _ = imu.sample(rest.specific_force_body(0), rest.state(0).angular_velocity, 1e-3)
    np.testing.assert_allclose(acc, [0.0, 0.0, 1.0], atol=1e-12)

    # Released at rest: nothing but gravity acts, and gravity is not felt.
    falling = QuadrotorFleet([P])
    falling.set_state(0, position=(0.0, 0.0, 20.0))
    acc, _ = imu.sample(falling.specific_force_body(0), falling.state(0).angular_velocity, 1e-3)
    np.testing.assert_allclose(acc, [0.0, 0.0, 0.0], atol=1e-12)
    falling.step(30)  # 30 ms later only the air drag d_air·v/m (v ≈ 0.3 m/s) is felt
    assert not falling.state(0).on_ground
    assert falling.state(0).velocity[2] == pytest.approx(-0.29, abs=0.01)
    acc, _ = imu.sample(falling.specific_force_body(0), falling.state(0).angular_velocity, 1e-3)
    assert np.all(np.abs(acc) < 0.03)


def test_noisy_accelerometer_reads_zero_in_free_fall_within_noise():
    fleet = QuadrotorFleet([P])
    fleet.set_state(0, position=(0.0, 0.0, 50.0))  # the instant of release: v = 0, no drag yet
    noise = dataclasses.replace(ImuNoise(), accel_initial_bias_std=0.0)
    imu = ImuModel(noise, np.random.default_rng(5))
    acc, _ = sample_many(imu, fleet, 300)
    assert np.all(np.abs(acc.mean(axis=0)) < 0.001)
    # Per-sample white noise: N·sqrt(B) = 175 µg/√Hz · √145 Hz ≈ 2.1 mg.
    assert noise.accel_white_std_g == pytest.approx(2.107e-3, abs=1e-5)
    assert acc.std(axis=0) == pytest.approx([noise.accel_white_std_g] * 3, rel=0.2)


def test_gyro_reads_deg_per_s_right_handed_for_a_known_rotation():
    # Spin about body z (up) at +0.5 rad/s: yaw must grow (counter-clockwise seen from above) and
    # the gyro read +28.65 deg/s on z.
    fleet = held_fleet(angular_velocity=(0.0, 0.0, 0.5))
    imu = ImuModel(IDEAL_IMU, np.random.default_rng(0))
    _, gyro = imu.sample(fleet.specific_force_body(0), fleet.state(0).angular_velocity, 1e-3)
    np.testing.assert_allclose(gyro, [0.0, 0.0, math.degrees(0.5)], atol=1e-9)
    fleet.step(1000)
    yaw = float(quat.yaw_of(fleet.state(0).quaternion))
    assert yaw == pytest.approx(0.5, abs=0.01)

    # Roll rate about x (forward): +ω_x tips the left side (+y) up, i.e. RH roll grows.
    fleet = held_fleet(angular_velocity=(0.3, 0.0, 0.0))
    _, gyro = imu.sample(fleet.specific_force_body(0), fleet.state(0).angular_velocity, 1e-3)
    assert gyro[0] == pytest.approx(math.degrees(0.3))
    fleet.step(500)
    roll, _, _ = quat.to_euler_zyx(fleet.state(0).quaternion)
    assert float(roll) == pytest.approx(0.15, abs=0.01)


def test_accelerometer_sees_gravity_along_the_tilted_body_axes():
    # RH roll +20 deg: body y tilts up, so gravity's reaction has a +y component of sin(20 deg).
    q = quat.from_euler_zyx(math.radians(20.0), 0.0, 0.0)
    fleet = held_fleet(quaternion=q)
    imu = ImuModel(IDEAL_IMU, np.random.default_rng(0))
    acc, _ = imu.sample(fleet.specific_force_body(0), (0.0, 0.0, 0.0), 1e-3)
    np.testing.assert_allclose(acc, [0.0, math.sin(math.radians(20)), math.cos(math.radians(20))],
                               atol=1e-9)


def test_gyro_white_noise_matches_the_datasheet_density():
    noise = dataclasses.replace(ImuNoise(), gyro_initial_bias_std=0.0, gyro_bias_random_walk=0.0)
    imu = ImuModel(noise, np.random.default_rng(2))
    fleet = held_fleet()
    _, gyro = sample_many(imu, fleet, 2000)
    # 0.014 deg/s/√Hz · √116 Hz ≈ 0.151 deg/s (quantisation, 0.061 deg/s LSB, adds ~2 %).
    assert noise.gyro_white_std_dps == pytest.approx(0.1508, abs=1e-3)
    assert gyro.std(axis=0) == pytest.approx([noise.gyro_white_std_dps] * 3, rel=0.1)


def test_bias_random_walk_grows_like_sqrt_t():
    noise = dataclasses.replace(IDEAL_IMU, gyro_bias_random_walk=0.002, accel_bias_random_walk=5e-5)
    dt, steps, models = 0.5, 32, 300  # to 16 s; the walk is exact for any dt: N(0, dt·σ²) per step
    gyro_b = np.empty((models, steps, 3))
    acc_b = np.empty((models, steps, 3))
    rng = np.random.default_rng(1234)
    for m in range(models):
        imu = ImuModel(noise, rng)
        for k in range(steps):
            imu.sample((0.0, 0.0, GRAVITY), (0.0, 0.0, 0.0), dt)
            gyro_b[m, k] = imu.gyro_bias_dps
            acc_b[m, k] = imu.accel_bias_g
    t4, t16 = 7, 31  # indices of t = 4 s and t = 16 s
    for biases, sigma in ((gyro_b, 0.002), (acc_b, 5e-5)):
        s4 = float(biases[:, t4].std())
        s16 = float(biases[:, t16].std())
        assert s4 == pytest.approx(sigma * 2.0, rel=0.12)
        assert s16 == pytest.approx(sigma * 4.0, rel=0.12)
        # sqrt(t): quadrupling the time doubles the spread (a linear-in-t walk would give 4).
        assert s16 / s4 == pytest.approx(2.0, rel=0.15)


def test_same_seed_gives_identical_samples_and_another_seed_does_not():
    def run(seed):
        imu = ImuModel(ImuNoise(), np.random.default_rng(seed))
        baro = Barometer(BarometerParams(), np.random.default_rng(seed))
        out = []
        for k in range(50):
            a, g = imu.sample((0.1 * k, 0.0, GRAVITY), (0.0, 0.01 * k, 0.0), 1e-3)
            r = baro.sample(0.01 * k, 0.02)
            out.append(np.concatenate((a, g, [r.asl_m, r.pressure_mbar, r.temperature_c])))
        return np.array(out)

    assert np.array_equal(run(42), run(42))
    assert not np.array_equal(run(42), run(43))


def test_initial_biases_are_drawn_from_the_generator():
    a = ImuModel(ImuNoise(), np.random.default_rng(9))
    b = ImuModel(ImuNoise(), np.random.default_rng(9))
    assert np.array_equal(a.gyro_bias_dps, b.gyro_bias_dps)
    assert np.any(a.gyro_bias_dps != 0.0)
    assert np.all(np.abs(a.gyro_bias_dps) < 3.0)  # 0.5 deg/s std
    assert np.all(np.abs(a.accel_bias_g) < 0.06)  # 0.01 g std


def test_outputs_saturate_at_the_firmware_ranges_and_are_quantised():
    imu = ImuModel(dataclasses.replace(IDEAL_IMU, quantize=True), np.random.default_rng(0))
    acc, gyro = imu.sample((0.0, 0.0, 40.0 * GRAVITY), (0.0, 0.0, math.radians(3000.0)), 1e-3)
    assert acc[2] == pytest.approx(24.0, abs=1e-3)
    assert gyro[2] == pytest.approx(2000.0, abs=0.07)
    acc, gyro = imu.sample((0.0, 0.0, GRAVITY), (math.radians(1.0), 0.0, 0.0), 1e-3)
    lsb = 4000.0 / 65536.0
    assert gyro[0] / lsb == pytest.approx(round(gyro[0] / lsb), abs=1e-9)
    assert abs(gyro[0] - 1.0) <= lsb / 2


def test_imu_rejects_non_finite_and_misshaped_inputs_naming_them():
    imu = ImuModel(ImuNoise(), np.random.default_rng(0))
    with pytest.raises(ValueError, match="specific_force_body_mps2"):
        imu.sample((0.0, float("nan"), 9.81), (0.0, 0.0, 0.0), 1e-3)
    with pytest.raises(ValueError, match="angular_velocity_body_rads"):
        imu.sample((0.0, 0.0, 9.81), (0.0, 0.0), 1e-3)
    with pytest.raises(ValueError, match="dt"):
        imu.sample((0.0, 0.0, 9.81), (0.0, 0.0, 0.0), 0.0)
    with pytest.raises(ValueError, match="gyro_noise_density"):
        ImuNoise(gyro_noise_density=-1.0)
    with pytest.raises(ValueError, match="accel_bandwidth_hz"):
        ImuNoise(accel_bandwidth_hz=float("inf"))
    with pytest.raises(ValueError, match="rng"):
        ImuModel(ImuNoise(), 42)


# ------------------------------------------------------------------ barometer


def test_barometer_gives_absolute_altitude_lab_offset_plus_true_height():
    assert BarometerModel is BarometerParams
    baro = Barometer(BarometerParams(lab_altitude_asl_m=40.0, bias_random_walk_m=0.0),
                     np.random.default_rng(4))
    readings = [baro.sample(1.5, 0.02) for _ in range(400)]
    asl = np.array([r.asl_m for r in readings])
    assert asl.mean() == pytest.approx(41.5, abs=0.02)  # not zeroed at boot
    assert asl.std() == pytest.approx(0.1, rel=0.15)
    floor = Barometer(BarometerParams(lab_altitude_asl_m=120.0), np.random.default_rng(4)).sample(0.0, 0.02)
    assert floor.asl_m == pytest.approx(120.0, abs=0.5)


def test_barometer_pressure_and_temperature_are_consistent_with_the_firmware_formula():
    r = Barometer(BarometerParams(), np.random.default_rng(8)).sample(2.0, 0.02)
    # sensorsScaleBaro turns the pressure back into exactly the reported altitude.
    assert asl_from_pressure(r.pressure_mbar) == pytest.approx(r.asl_m, abs=1e-9)
    # ~42 m above sea level: a little below the formula's 1015.7 mbar reference (≈ 8.5 m/mbar).
    assert 1009.0 < r.pressure_mbar < 1012.0
    assert pressure_from_asl(0.0) == pytest.approx(1015.7)
    assert r.temperature_c == pytest.approx(25.0, abs=0.1)


def test_barometer_bias_drifts_only_when_asked_and_rejects_bad_input():
    still = Barometer(BarometerParams(bias_random_walk_m=0.0), np.random.default_rng(1))
    drifting = Barometer(BarometerParams(bias_random_walk_m=0.05), np.random.default_rng(1))
    for _ in range(500):
        still.sample(0.0, 0.02)
        drifting.sample(0.0, 0.02)
    assert still.bias_m == 0.0
    assert drifting.bias_m != 0.0
    with pytest.raises(ValueError, match="altitude_m"):
        still.sample(float("nan"), 0.02)
    with pytest.raises(ValueError, match="noise_std_m"):
        BarometerParams(noise_std_m=-0.1)


# ------------------------------------------------------------------ battery


def flight_minutes(battery, current_a, cutoff_v=3.0, dt=0.1):
    t = 0.0
    while battery.step(current_a, dt) > cutoff_v:
        t += dt
        assert t < 3600.0
    return t / 60.0


def test_hover_current_of_about_two_amps_flies_five_to_seven_minutes_to_three_volts():
    hover_grams = P.weight / GRAVITY * 1000.0  # 27 g
    hover_current = motor_current_estimate(hover_grams)
    assert 1.9 < hover_current < 2.2
    battery = BatteryModel(BatteryParams())
    minutes = flight_minutes(battery, hover_current)
    # ≈ 7.0 min (Bitcraze quotes about 7 minutes of flight on the stock battery).
    assert 5.0 <= minutes <= 7.2
    assert battery.time_to_voltage(hover_current, 3.0) == 0.0  # it is there now
    fresh = BatteryModel()
    assert fresh.time_to_voltage(hover_current, 3.0) / 60.0 == pytest.approx(minutes, abs=0.01)
    # Exactly 2 A: the same order (the 250 mAh would last 7.5 min to empty at no sag).
    assert 5.0 <= flight_minutes(BatteryModel(), 2.0) <= 7.5


def test_voltage_sags_when_the_current_rises_and_recovers_when_it_falls():
    b = BatteryModel(BatteryParams(internal_resistance_ohm=0.25))
    v_idle = b.step(0.24, 0.01)
    v_hover = b.step(2.1, 0.01)
    v_full = b.step(4.44, 0.01)
    assert v_idle > v_hover > v_full
    assert v_idle - v_full == pytest.approx((4.44 - 0.24) * 0.25, abs=1e-3)
    assert b.step(0.0, 0.01) == pytest.approx(b.ocv)
    assert b.ocv == pytest.approx(4.2, abs=1e-3)  # full at power-up


def test_fully_discharged_battery_stays_at_the_floor_voltage():
    b = BatteryModel()
    for _ in range(2000):
        b.step(4.0, 1.0)  # far more than 250 mAh
    assert b.soc == 0.0
    assert b.ocv == pytest.approx(3.0)
    v1 = b.step(1.0, 10.0)
    v2 = b.step(1.0, 10.0)
    assert v1 == v2 == pytest.approx(3.0 - 1.0 * b.params.internal_resistance_ohm)
    assert b.step(0.0, 1.0) == pytest.approx(3.0)


def test_state_of_charge_integrates_the_current_and_can_be_set_for_fault_injection():
    b = BatteryModel(BatteryParams(capacity_mah=250.0))
    b.step(2.5, 36.0)  # 25 mAh
    assert b.soc == pytest.approx(0.9)
    b.set_state_of_charge(0.05)
    assert b.ocv == pytest.approx(3.39, abs=0.005)  # halfway between 3.00 (0 %) and 3.78 (10 %)
    assert b.step(2.0, 0.01) < 3.0
    b.step(-1.0, 3600.0)  # charging stops at full
    assert b.soc == 1.0


def test_motor_current_estimate_interpolates_bitcrazes_table():
    assert motor_current_estimate(0.0) == pytest.approx(0.24)
    assert motor_current_estimate(57.9) == pytest.approx(4.44)
    for _, grams, _, _, amps in BITCRAZE_THRUST_TABLE:
        assert motor_current_estimate(grams) == pytest.approx(amps)
    assert motor_current_estimate(26.5) == pytest.approx((1.83 + 2.11) / 2, abs=1e-9)
    assert motor_current_estimate(80.0) == pytest.approx(4.44)  # held beyond the table
    values = [motor_current_estimate(g) for g in np.linspace(0.0, 57.9, 50)]
    assert all(b >= a for a, b in itertools.pairwise(values))


def test_battery_rejects_bad_inputs_naming_the_value():
    with pytest.raises(ValueError, match="capacity_mah"):
        BatteryParams(capacity_mah=-250.0)
    with pytest.raises(ValueError, match="internal_resistance_ohm"):
        BatteryParams(internal_resistance_ohm=float("nan"))
    with pytest.raises(ValueError, match="initial_soc"):
        BatteryParams(initial_soc=1.5)
    with pytest.raises(ValueError, match="ocv_table"):
        BatteryParams(ocv_table=((0.0, 3.0), (0.5, 2.9), (1.0, 4.2)))
    b = BatteryModel()
    with pytest.raises(ValueError, match="current_a"):
        b.step(float("nan"), 0.01)
    with pytest.raises(ValueError, match="dt"):
        b.step(1.0, float("inf"))
    with pytest.raises(ValueError, match="soc"):
        b.set_state_of_charge(-0.1)
    with pytest.raises(ValueError, match="total_thrust_grams"):
        motor_current_estimate(float("nan"))
    with pytest.raises(ValueError, match="total_thrust_grams"):
        motor_current_estimate(-1.0)
