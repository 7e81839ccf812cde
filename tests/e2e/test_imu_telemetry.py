"""IMU telemetry end to end (issue 19 item 4): the firmware's gyro.*/acc.* log block, its SI
conversion, its times on the station clock, the lockstep's samples, and the flight log's replay."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.config.station_config import parse_config
from groundstation.control.vehicle.params import CRAZYFLIE_2_0_SIMULATED
from groundstation.core.firmware_clock import WRAP_S, FirmwareClock
from groundstation.core.pipeline_inputs import TelemetrySample
from groundstation.drivers.crazyradio.link import IMU_BLOCK
from groundstation.drivers.crazyradio.messages import imu_to_si
from groundstation.drivers.crazyradio.sim.firmware import SimulatedCrazyflie
from groundstation.drivers.crazyradio.sim.log_blocks import MAX_BLOCK_BYTES
from groundstation.drivers.crazyradio.sim.toc import LOG_FLOAT, LOG_TYPES
from groundstation.drivers.crazyradio.sim.world import SimWorld
from groundstation.replay import replayer
from groundstation.station.lockstep_sim import LockstepSimulation


def test_the_firmware_units_become_si_in_the_body_frame():
    gyro, acc = imu_to_si((90.0, -180.0, 0.0), (0.0, 0.5, 1.0))
    assert gyro == pytest.approx((math.pi / 2, -math.pi, 0.0))
    assert acc == pytest.approx((0.0, 4.905, 9.81))


def test_the_imu_block_fits_one_log_packet_and_the_simulated_toc_serves_it():
    size = sum(LOG_TYPES[LOG_FLOAT][1] for _, kind in IMU_BLOCK[2] if kind == "float")
    assert len(IMU_BLOCK[2]) == 6 and size == 24 <= MAX_BLOCK_BYTES
    fw = SimulatedCrazyflie(SimWorld([CRAZYFLIE_2_0_SIMULATED]), 0)
    for name, _ in IMU_BLOCK[2]:
        entry = fw.log_toc.by_name(name)
        assert entry is not None and entry.type_byte == LOG_FLOAT


def test_the_simulated_firmware_starts_its_estimators_at_the_world_s_heading():
    world = SimWorld([CRAZYFLIE_2_0_SIMULATED] * 2, initial_positions=[[0, 0, 0], [1, 0, 0]],
                     initial_yaws_rad=[0.0, math.radians(135.0)])
    a, b = SimulatedCrazyflie(world, 0), SimulatedCrazyflie(world, 1)
    assert a.complementary.state().yaw_deg == pytest.approx(0.0, abs=1e-9)
    assert b.complementary.state().yaw_deg == pytest.approx(135.0, abs=1e-6)
    assert b.kalman.state().yaw_deg == pytest.approx(135.0, abs=1e-6)


def test_log_timestamps_keep_the_firmware_spacing_on_the_station_clock():
    rng = np.random.default_rng(3)
    clock = FirmwareClock()
    cf = 100.0 + 0.01 * np.arange(300)
    latency = 0.004 + rng.exponential(0.003, 300)       # radio and USB: never less than 4 ms
    mapped = np.array([clock.to_receive_clock(c, 50.0 + c + d) for c, d in zip(cf, latency, strict=True)])
    late = mapped[100:] - (50.0 + cf[100:])
    # once the fastest packets are in the window, every sample sits at the smallest latency seen
    assert np.all(np.abs(late - latency[:200 + 100].min()) < 1e-3)
    assert np.allclose(np.diff(mapped[100:]), 0.01, atol=1e-3)
    assert np.all(mapped <= 50.0 + cf + latency + 1e-12)   # never after its arrival
    # the 24-bit millisecond wrap and a firmware restart
    c2 = FirmwareClock()
    t1 = c2.to_receive_clock(WRAP_S - 0.005, 10.0)
    t2 = c2.to_receive_clock(0.005, 10.01)
    assert t2 - t1 == pytest.approx(0.01, abs=1e-9) and c2.restarts == 0
    c2.to_receive_clock(1.0, 12.0)
    c2.to_receive_clock(0.3, 12.01)                         # back in time: it rebooted
    assert c2.restarts == 1


@pytest.fixture(scope="module")
def lockstep_samples():
    cfg = parse_config({
        "drones": [{"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0], "start_yaw_deg": 90.0,
                    "trajectory": {"kind": "hover", "duration_s": 1.0}}],
        "mission": {"autostart": False},
        "sim": {"duration_s": 1.0, "seed": 2},
    }, "<test>", name="imu")
    sim = LockstepSimulation(cfg)
    got: list[TelemetrySample] = []
    p = sim.pipelines[0]
    original = p.on_telemetry
    p.on_telemetry = lambda s: (got.append(s), original(s))[1]
    sim.run(1.0)
    return sim, got


def test_lockstep_hands_the_pipeline_an_imu_sample_every_10_ms_in_si(lockstep_samples):
    sim, got = lockstep_samples
    imu = [s for s in got if s.gyro_rad_s is not None]
    assert len(imu) >= 99 and all(s.accel_mps2 is not None for s in imu)
    assert np.allclose(np.diff([s.t for s in imu]), 0.01, atol=1e-9)
    acc = np.array([s.accel_mps2 for s in imu])
    gyro = np.array([s.gyro_rad_s for s in imu])
    # on the floor: +1 g up the body z axis (within the BMI088's power-up offset), no rotation
    assert np.all(np.abs(acc[:, 2] - 9.81) < 0.5) and np.all(np.abs(acc[:, :2]) < 0.5)
    assert np.all(np.abs(gyro) < 0.02)
    assert all(s.battery_v == pytest.approx(sim.firmwares[0].battery_voltage, abs=0.05) for s in imu)
    assert sim.world.initial_yaws_rad[0] == pytest.approx(math.pi / 2)


def test_replay_feeds_recorded_imu_samples_and_older_logs_without_them():
    read = replayer.input_message
    assert read({"kind": "telemetry", "t": 1.0, "battery_v": 3.9, "gyro_rad_s": [0.1, 0.2, 0.3],
                 "accel_mps2": [0.0, 0.1, 9.8]}) == TelemetrySample(1.0, 3.9, gyro_rad_s=(0.1, 0.2, 0.3),
                                                                      accel_mps2=(0.0, 0.1, 9.8))
    assert read({"kind": "telemetry", "t": 1.1, "battery_v": 3.9}) == TelemetrySample(1.1, 3.9)
    with pytest.raises(ValueError, match="3 numbers"):
        read({"kind": "telemetry", "t": 1.2, "battery_v": 3.9, "gyro_rad_s": [0.1]})
