"""The simulated firmware's hot path (issue 21): sensors sampled at the rate they are read, the
power distribution at the rate its input changes, float fast paths without per-step checks. Each
fast form is held to the model it stands for, and the firmware still reacts within 1 ms to what
arrives between its 500 Hz ticks."""

import math
import struct

import numpy as np
import pytest

from groundstation.control.vehicle.params import CRAZYFLIE_2_0_SIMULATED
from groundstation.control.vehicle.quadrotor_fleet import QuadrotorFleet
from groundstation.drivers.crazyradio.crtp import Port, encode
from groundstation.drivers.crazyradio.sim.firmware import SimFirmwareConfig
from groundstation.drivers.crazyradio.sim.onboard_control import (
    AttitudeSetpoint,
    ControlOutput,
    OnboardPidController,
    PowerDistribution,
    PowerDistributionConfig,
)
from groundstation.drivers.crazyradio.sim.sensors import ImuModel, ImuNoise
from groundstation.drivers.crazyradio.sim.server import advance, build_simulation

HOVER = 29000


def rpyt(roll=0.0, pitch=0.0, yaw=0.0, thrust=0) -> bytes:
    return encode(Port.SETPOINT_RPYT, 0, struct.pack("<fffH", roll, pitch, yaw, thrust))


def flying(seed=0, **config):
    world, (fw,) = build_simulation(1, seed=seed, firmware=SimFirmwareConfig(**config))
    advance(world, [fw], 700)
    fw.handle(rpyt())
    for _ in range(100):  # 1 s of hover thrust: off the floor, motors running
        fw.handle(rpyt(thrust=HOVER + 1000))
        advance(world, [fw], 10)
    return world, fw


def test_fast_imu_samples_have_the_chips_noise_bias_walk_and_lsb():
    noise = ImuNoise()
    imu = ImuModel(noise, np.random.default_rng(5))
    bias_a, bias_g = imu.accel_bias_g, imu.gyro_bias_dps
    samples = np.array([imu.sample_floats(0.0, 0.0, 9.81, 0.0, 0.0, 0.0, 0.002) for _ in range(4000)])
    acc, gyro = samples[:, :3], samples[:, 3:]
    # white noise of one sample (N·sqrt(B)) around truth + bias; the walk over 8 s is far smaller
    assert np.allclose(acc.std(axis=0), noise.accel_white_std_g, rtol=0.1)
    assert np.allclose(gyro.std(axis=0), noise.gyro_white_std_dps, rtol=0.1)
    assert np.allclose(acc.mean(axis=0), bias_a + np.array([0.0, 0.0, 1.0]), atol=5e-4)
    assert np.allclose(gyro.mean(axis=0), bias_g, atol=0.02)
    # 16-bit outputs: every value a whole number of LSBs
    assert np.allclose(np.round(acc / noise.accel_lsb_g) * noise.accel_lsb_g, acc, rtol=0, atol=1e-12)
    # the biases walked (and the array view follows the fast path's floats)
    assert not np.array_equal(imu.gyro_bias_dps, bias_g)
    # saturation at the 16-bit range
    big = imu.sample_floats(1000.0, 0.0, 0.0, 100.0, 0.0, 0.0, 0.002)
    assert big[0] == pytest.approx(32767 * noise.accel_lsb_g)
    assert big[3] == pytest.approx(32767 * noise.gyro_lsb_dps)


def test_fast_imu_bias_walk_grows_with_the_time_each_sample_covers():
    walks = {}
    for dt in (0.001, 0.004):
        finals = []
        for seed in range(40):
            imu = ImuModel(ImuNoise(gyro_initial_bias_std=0.0), np.random.default_rng(seed))
            for _ in range(500):
                imu.sample_floats(0.0, 0.0, 9.81, 0.0, 0.0, 0.0, dt)
            finals.append(imu.gyro_bias_dps)
        walks[dt] = float(np.std(finals))
    # N(0, dt σ²) per sample: four times the time per sample, twice the spread after as many samples
    assert walks[0.004] / walks[0.001] == pytest.approx(2.0, rel=0.25)


@pytest.mark.parametrize("compensated", [True, False])
def test_power_distribution_fast_form_is_the_reference_and_two_ticks_fold_into_one(compensated):
    rng = np.random.default_rng(3)
    cfg = PowerDistributionConfig(battery_compensated=compensated)
    fast, ref, twice = PowerDistribution(cfg), PowerDistribution(cfg), PowerDistribution(cfg)
    for _ in range(300):
        c = ControlOutput(int(rng.integers(-9000, 9000)), int(rng.integers(-9000, 9000)),
                          int(rng.integers(-5000, 5000)), float(rng.choice([0.0, rng.uniform(1000, 65535)])))
        vbat = float(rng.uniform(3.0, 4.2))
        assert fast.update_floats(c.roll, c.pitch, c.yaw, c.thrust, vbat) == ref._update_reference(c, vbat)
        assert fast.filtered_vbat == ref.filtered_vbat and fast.requested == ref.requested
        # two 1 kHz ticks with the input held, in one call: the same filter state
        one = PowerDistribution(cfg)
        one._filtered_vbat = twice._filtered_vbat
        one.update_floats(c.roll, c.pitch, c.yaw, c.thrust, vbat)
        expected = one.update_floats(c.roll, c.pitch, c.yaw, c.thrust, vbat)
        got = twice.update_floats(c.roll, c.pitch, c.yaw, c.thrust, vbat, filter_steps=2)
        assert twice.filtered_vbat == pytest.approx(one.filtered_vbat, abs=1e-12)
        assert all(abs(a - b) <= 1 for a, b in zip(got, expected, strict=True))


def test_pid_fast_form_gives_the_checked_forms_outputs():
    rng = np.random.default_rng(8)
    checked, fast = OnboardPidController(), OnboardPidController()
    for k in range(400):
        sp = AttitudeSetpoint(float(rng.normal(0, 5)), float(rng.normal(0, 5)), float(rng.normal(0, 30)),
                              0.0 if k % 97 == 0 else 30000.0, mode=("abs",) if k < 200 else ("rate",))
        att = rng.normal(0, 10, 3)
        gyro = tuple(rng.normal(0, 50, 3))
        out = checked.update(sp, *att, gyro)
        got = fast.update_floats((sp.mode, False, False), sp.roll_deg, sp.pitch_deg, sp.yaw_rate_dps,
                                 sp.thrust, False, False, 0.0, 0.0, *att, *gyro)
        assert got == (out.roll, out.pitch, out.yaw, out.thrust)


def test_an_emergency_stop_between_the_500_hz_ticks_cuts_the_motors_at_the_supervisors_next_tick():
    world, fw = flying()
    if fw.uptime_ms % 2 == 0:
        advance(world, [fw], 1)  # the packet arrives before an odd millisecond: no controller tick
    assert any(world.motor_duty[0] > 0.0)
    fw.handle(encode(Port.LOCALIZATION, 1, bytes((3,))))  # legacy localization e-stop
    # the 25 Hz supervisor acts on it (as the firmware's does); the motors stop in that same tick
    while fw.uptime_ms % 40 != 0:   # the next tick runs the supervisor
        advance(world, [fw], 1)
    assert any(world.motor_duty[0] > 0.0)
    advance(world, [fw], 1)
    assert world.motor_duty[0].tolist() == [0.0, 0.0, 0.0, 0.0]
    assert fw.motor_ratio == [0, 0, 0, 0] and not fw.supervisor.motors_allowed


def test_a_stuck_motor_set_between_the_500_hz_ticks_holds_from_the_next_millisecond():
    world, fw = flying()
    if fw.uptime_ms % 2 == 0:
        advance(world, [fw], 1)
    fw.set_stuck_motor(2, 0.0)
    advance(world, [fw], 1)
    assert world.motor_duty[0][2] == 0.0 and world.motor_duty[0][0] > 0.0


def test_the_imu_the_logs_and_the_controller_see_is_the_latest_500_hz_sample():
    world, fw = flying()
    advance(world, [fw], 1 if fw.uptime_ms % 2 == 0 else 2)   # now on an odd millisecond
    before = fw.acc_g, fw.gyro_dps
    advance(world, [fw], 1)   # odd: nothing reads the IMU, it is not sampled
    assert (fw.acc_g, fw.gyro_dps) == before
    advance(world, [fw], 1)   # even: sampled
    assert fw.acc_g != before[0]
    assert fw.acc_g[2] == pytest.approx(1.0, abs=0.2)   # hovering: about 1 g on body z
    entry = fw.log_toc.by_name("acc.z")
    assert entry.getter() == fw.acc_g[2]


def test_the_fleets_trusted_duty_path_is_the_checked_one():
    """The firmware's unchecked per-drone duty gives the same drive ratios and flight as the checked
    call, on both kernels, and the (N, 4) views follow it."""
    for backend in ("scalar", "vector"):
        a = QuadrotorFleet([CRAZYFLIE_2_0_SIMULATED] * 2, backend=backend)
        b = QuadrotorFleet([CRAZYFLIE_2_0_SIMULATED] * 2, backend=backend)
        for k in range(50):
            duty = [0.5 + 0.01 * math.sin(k + m) for m in range(4)]
            a.set_drone_motor_duty(1, duty)
            b.set_drone_motor_duty_trusted(1, duty)
            if k == 20:
                a.set_drone_battery_voltage(1, 3.7)
                b.set_drone_battery_voltage(1, 3.7)
            a.step(1)
            b.step(1)
        assert np.array_equal(a.drive_ratio, b.drive_ratio)
        assert np.array_equal(a.state_vector(), b.state_vector())
        b.set_drive_ratio(np.full((2, 4), 0.3))       # an array write after trusted writes wins
        b.set_drone_motor_duty_trusted(0, [0.5] * 4)  # and a trusted write after it keeps drone 1's
        assert b.drive_ratio[1].tolist() == [0.3] * 4
