"""The fleet's simulated firmwares run as one array state (issue 21, item 1): the vector loop gives
the numbers of each drone's own tick to the last bit (the same random streams, the same operations
in the same order), drones outside the common configuration run their own tick and come back, what
the arrays hold is what the firmware objects show when read, and the cross-over picks the loop."""

import struct

import numpy as np
import pytest

from groundstation.drivers.crazyradio.crtp import Port, encode
from groundstation.drivers.crazyradio.sim import fleet_firmware as ff
from groundstation.drivers.crazyradio.sim.battery import BatteryModel, motor_current_estimate
from groundstation.drivers.crazyradio.sim.firmware import CONTROLLER_SMC, SimFirmwareConfig
from groundstation.drivers.crazyradio.sim.server import advance, build_simulation

PARAM_WRITE = 2


def rpyt(roll=0.0, pitch=0.0, yaw=0.0, thrust=0) -> bytes:
    return encode(Port.SETPOINT_RPYT, 0, struct.pack("<fffH", roll, pitch, yaw, thrust))


def param_write(fw, name: str, value: int) -> bytes:
    ident = fw.param_toc.by_name(name).ident
    return encode(Port.PARAM, PARAM_WRITE, struct.pack("<HB", ident, value))


def flight(backend: str, n: int = 3, ms: int = 2200, events=None):
    """``n`` drones booted, then flown on varied RPYT setpoints every 10 ms for ``ms``; ``events``
    maps a 10 ms tick to a function of the firmwares run before it. Returns the world's state
    (N, 21) after every 10 ms, each drone's published values at the end, and the firmwares."""
    world, fws = build_simulation(n, seed=11)
    advance(world, fws, 700, backend=backend)
    for fw in fws:
        fw.handle(rpyt())
    states = []
    for t in range(ms // 10):
        if events and t in events:
            events[t](world, fws)
        for i, fw in enumerate(fws):
            fw.handle(rpyt(roll=3.0 * np.sin(t / 7 + i), pitch=2.0 * np.cos(t / 9), yaw=20.0 * np.sin(t / 13),
                           thrust=31000 + 400 * i))
        advance(world, fws, 10, backend=backend)
        states.append(world.fleet.state_vector())
    in_arrays = ff.fleet_for(world, fws).vector_drones if backend == "vector" else ()
    published = [(fw.acc_g, fw.gyro_dps, tuple(fw.motor_ratio), fw.control, fw.target, fw.estimate(),
                  fw.battery_voltage, fw.supervisor.state, fw.power.filtered_vbat,
                  fw.controller.rate_desired_dps, tuple(fw.imu.gyro_bias_dps)) for fw in fws]
    return np.array(states), published, in_arrays


def test_the_array_loop_flies_the_fleet_exactly_as_each_drones_own_tick():
    # boot, take-off, varied attitude and yaw-rate setpoints: every state of the physics after
    # every 10 ms and every value the firmwares publish are the same floats
    scalar, published_scalar, _ = flight("scalar")
    vector, published_vector, in_arrays = flight("vector")
    assert np.array_equal(scalar, vector)
    assert published_scalar == published_vector
    assert scalar[-1][:, 9].min() > 0.05          # the drones flew: z of state_vector's [q, ω, P, V, ...]
    assert in_arrays == (0, 1, 2)


def test_drones_that_leave_the_common_configuration_run_their_own_tick_and_come_back_exactly():
    # mid-flight: drone 1 switches to the onboard SMC and back to the PID, drone 2 gets a stuck
    # motor and then a battery override; drone 0 stays in the arrays throughout
    seen = {}

    def smc_on(world, fws):
        fws[1].handle(param_write(fws[1], "stabilizer.controller", CONTROLLER_SMC))
        fws[2].set_stuck_motor(3, 0.4)

    def watch(world, fws):
        seen.setdefault("vector", []).append(ff.fleet_for(world, fws).vector_drones if len(fws) > 1 else ())

    def smc_off(world, fws):
        watch(world, fws)
        fws[1].handle(param_write(fws[1], "stabilizer.controller", 1))
        fws[2].set_stuck_motor(None)
        fws[2].set_battery_voltage_override(3.7)

    events = {100: smc_on, 104: watch, 130: smc_off, 160: watch}
    scalar, published_scalar, _ = flight("scalar", events=events, ms=1800)
    seen.clear()
    vector, published_vector, _ = flight("vector", events=events, ms=1800)
    assert np.array_equal(scalar, vector)
    assert published_scalar == published_vector
    assert seen["vector"][0] == (0,)            # SMC and stuck motor: their own ticks
    assert seen["vector"][-1] == (0, 1, 2)       # back in the arrays


def test_reading_a_drone_held_by_the_arrays_shows_its_current_values_and_hands_it_back():
    world, fws = build_simulation(2, seed=4)
    advance(world, fws, 720, backend="vector")
    fleet = ff.fleet_for(world, fws)
    assert fleet.vector_drones == (0, 1)
    fw = fws[1]
    for _ in range(30):
        fw.handle(rpyt(thrust=33000))
        fws[0].handle(rpyt(thrust=33000))
        advance(world, fws, 10, backend="vector")
    # the log variables read the arrays' values (no hand-back): the IMU sample the loop took last
    acc_z = fw.log_toc.by_name("acc.z").getter()
    k = 1
    assert acc_z == fleet._acc[k, 2] and fleet.vector_drones == (0, 1)
    assert fw.motor_ratio == [int(r) for r in fleet._ratio[k]]
    # an object taken from outside hands the drone back to its own tick; the loop reloads it after
    assert fw.controller is fw._controller and fleet.vector_drones == (0,)
    fw.handle(rpyt(thrust=33000))
    advance(world, fws, 2, backend="vector")
    assert fleet.vector_drones == (0, 1)


def test_the_fleet_battery_step_is_the_battery_models_own():
    a = [BatteryModel() for _ in range(3)]
    b = [BatteryModel() for _ in range(3)]
    a[1].set_state_of_charge(0.3)
    b[1].set_state_of_charge(0.3)
    grams = np.array([0.0, 31.5, 80.0])  # idle, hover, beyond the thrust table
    for _ in range(50):
        volts = ff._battery_steps(a, grams, 0.01)
        assert volts == [m.step(motor_current_estimate(g), 0.01)
                         for m, g in zip(b, grams.tolist(), strict=True)]
    assert [m.soc for m in a] == [m.soc for m in b] and [m.current for m in a] == [m.current for m in b]


def test_the_cross_over_picks_the_array_loop_for_large_fleets_and_backend_forces_either():
    m = ff.VECTOR_MIN_DRONES
    assert ff.firmware_backend(m) == "vector" and ff.firmware_backend(10) == "vector"
    assert ff.firmware_backend(m - 1) == "scalar" and ff.firmware_backend(1) == "scalar"
    assert ff.firmware_backend(10, "scalar") == "scalar" and ff.firmware_backend(1, "vector") == "vector"
    with pytest.raises(ValueError, match="firmware backend must be one of"):
        ff.firmware_backend(3, "gpu")
    # advance under "auto": a small fleet ticks itself, a large one goes through the arrays
    world, fws = build_simulation(m - 1)
    advance(world, fws, 1)
    assert ff._FLEETS.get(world) is None
    world, fws = build_simulation(m)
    advance(world, fws, 1)
    assert ff._FLEETS.get(world) is not None and ff._FLEETS[world].matches(fws)


def test_an_unusual_firmware_build_stays_on_its_own_tick():
    # an ideal IMU (no quantisation) is not the array loop's configuration
    from groundstation.drivers.crazyradio.sim.sensors import IDEAL_IMU
    world, fws = build_simulation(2, firmware=SimFirmwareConfig(imu_noise=IDEAL_IMU))
    advance(world, fws, 700, backend="vector")
    assert ff.fleet_for(world, fws).vector_drones == ()
