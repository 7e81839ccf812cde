"""The fleet-wide accessors of a vectorised simulated firmware (sensor_truth_all, imu_truth_all,
set_motor_duty_trusted_all): bit for bit the per-drone calls, arrays the caller owns, and every
input they depend on followed (external force, battery voltage, the floor)."""

import numpy as np
import pytest

from groundstation.control.math import quaternion as quat
from groundstation.control.vehicle.params import CRAZYFLIE_2_0_SIMULATED as P
from groundstation.control.vehicle.quadrotor_fleet import QuadrotorFleet

BACKENDS = ("scalar", "vector")


def tumbling_fleet(backend: str, held: int = 2) -> QuadrotorFleet:
    """Three different drones: one just above the floor and falling, two tumbling in flight."""
    params = [P, P.perturbed(mass_factor=1.2, drag_factor=1.5), P.perturbed(battery_voltage=3.5)]
    fleet = QuadrotorFleet(params, backend=backend, max_held_steps=held)
    for i in range(3):
        fleet.set_state(i, position=(i, 0.0, 0.003 if i == 0 else 1.0),
                        quaternion=quat.from_euler_zyx(0.4 * i - 0.3, -0.2, 0.3 + i),
                        velocity=(0.1, -0.1 * i, -0.5 if i == 0 else 0.2),
                        angular_velocity=(0.5, -0.3 * i, 0.2), rotor_speed=[1700.0, 1750.0, 1800.0, 1650.0])
    fleet.set_external_wrench([[0.0, 0.0, 0.0], [0.01, -0.02, 0.003], [-0.004, 0.0, 0.02]], np.zeros((3, 3)))
    return fleet


@pytest.mark.parametrize("backend", BACKENDS)
def test_imu_truth_all_is_sensor_truth_row_by_row_in_flight_and_on_the_floor(backend):
    fleet = tumbling_fleet(backend)
    mine = np.full((3, 6), np.nan)
    on_floor = 0
    for k in range(40):
        imu = fleet.imu_truth_all()
        assert fleet.imu_truth_all(out=mine) is mine
        for i in range(3):
            rate, force, _, _ = fleet.sensor_truth(i)
            assert tuple(imu[i]) == (*force, *rate) and tuple(mine[i]) == (*force, *rate)
        on_floor += bool(fleet.on_ground[0])
        if k == 20:   # the wind changes: its F/m enters the specific force
            wind = [[0.02, 0.0, -0.01], [0.0, 0.0, 0.0], [0.0, 0.03, 0.0]]
            fleet.set_external_wrench(wind, np.zeros((3, 3)))
        fleet.step(1)
    assert 0 < on_floor < 40                      # drone 0 fell onto the floor during the test
    assert np.abs(imu[1:, 2]).min() > 1.0         # the thrust is in it


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_accessors_return_arrays_the_caller_may_keep_and_change(backend):
    fleet = tumbling_fleet(backend)
    first = fleet.sensor_truth_all()
    kept = [a.copy() for a in first]
    imu = fleet.imu_truth_all()
    imu_kept = imu.copy()
    for a in (*first, imu):
        a[...] = 7.0                              # the caller scribbles on what it got
    again = fleet.sensor_truth_all()
    for a, b in zip(again, kept, strict=True):
        np.testing.assert_array_equal(a, b)       # nothing of the fleet's was changed
    fleet.step(3)
    fleet.sensor_truth_all()
    fleet.imu_truth_all()
    for a, b in zip(again, kept, strict=True):    # and what it keeps is not overwritten later
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(fleet.imu_truth_all(), imu_kept)


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_fleet_wide_duty_follows_the_battery_voltage_as_the_per_drone_one(backend):
    each, fleet_wide = tumbling_fleet(backend), tumbling_fleet(backend)
    rng = np.random.default_rng(3)
    for k in range(60):
        if k % 10 == 3:
            for f in (each, fleet_wide):
                f.set_drone_battery_voltage(1, 3.9 - 0.01 * k)
        if k == 31:
            for f in (each, fleet_wide):
                f.set_battery_voltage([3.6, 3.7, 3.8])
        if k % 2 == 0:
            duty = rng.uniform(0.4, 0.8, (3, 4))
            for i in range(3):
                each.set_drone_motor_duty_trusted(i, duty[i].tolist())
            fleet_wide.set_motor_duty_trusted_all(duty)
        each.step(1)
        fleet_wide.step(1)
    np.testing.assert_array_equal(each.state_vector(), fleet_wide.state_vector())
    np.testing.assert_array_equal(each.drive_ratio, fleet_wide.drive_ratio)
