"""The simulated firmware stepped in lockstep with the physics (no sockets, deterministic):
onboard behaviour and the faults it can inject."""

import struct

import numpy as np
import pytest

from groundstation.drivers.crazyradio.crtp import Port, encode
from groundstation.drivers.crazyradio.sim.firmware import SimFirmwareConfig
from groundstation.drivers.crazyradio.sim.server import advance, build_simulation
from groundstation.drivers.crazyradio.sim.supervisor import FlightState

HOVER = 29000


def rpyt(roll=0.0, pitch=0.0, yaw=0.0, thrust=0) -> bytes:
    return encode(Port.SETPOINT_RPYT, 0, struct.pack("<fffH", roll, pitch, yaw, thrust))


def fly(world, fw, seconds: float, **setpoint) -> None:
    """Stream a setpoint at 100 Hz in simulated time."""
    for _ in range(round(seconds * 100)):
        fw.handle(rpyt(**setpoint))
        advance(world, [fw], 10)


def booted(seed=0, **config):
    world, (fw,) = build_simulation(1, seed=seed, firmware=SimFirmwareConfig(**config))
    advance(world, [fw], 700)  # gyro calibration (512 samples) and the pre-flight checks
    assert fw.supervisor.state is FlightState.READY_TO_FLY
    fw.handle(rpyt())  # unlock the thrust
    return world, fw


def test_hover_thrust_flies_level_and_the_battery_drains_and_sags():
    world, fw = booted()
    v_rest = fw.battery.voltage
    fly(world, fw, 4.0, thrust=HOVER + 1000)
    s = world.state(0)
    assert s.position[2] > 0.5 and not s.on_ground
    roll, pitch, _ = fw.true_attitude_deg()
    assert abs(roll) < 5.0 and abs(pitch) < 5.0
    assert fw.supervisor.state is FlightState.FLYING
    assert fw.battery.voltage < v_rest - 0.3  # sags under about 2 A
    assert fw.battery.soc < 0.995
    # Estimated attitude follows the truth (complementary filter, gyro bias removed at boot).
    est = fw.estimate()
    assert abs(est.roll_deg - roll) < 2.0 and abs(est.pitch_deg - fw.true_attitude_deg()[1]) < 2.0


def test_raw_pwm_firmware_needs_a_different_hover_command():
    comp_world, comp = booted()
    raw_world, raw = booted(battery_compensated=False)
    fly(comp_world, comp, 2.0, thrust=HOVER + 1000)
    fly(raw_world, raw, 2.0, thrust=HOVER + 1000)
    assert raw.motor_ratio != comp.motor_ratio
    assert abs(raw.motor_ratio[0] - (HOVER + 1000)) < 3000  # raw: the command is (about) the duty


def test_nearly_empty_battery_reports_low_power_and_cannot_hold_hover():
    world, fw = booted()
    fw.set_battery_charge(0.02)
    fly(world, fw, 3.0, thrust=HOVER + 1000)
    assert fw.battery.voltage < 3.2
    assert fw._pm_state() == 3.0  # pm.state: low power
    full_world, full = booted()
    fly(full_world, full, 3.0, thrust=HOVER + 1000)
    assert world.state(0).position[2] < full_world.state(0).position[2] - 0.3


def test_stuck_motor_loses_attitude_control_and_falls():
    world, fw = booted()
    fly(world, fw, 3.0, thrust=HOVER + 3000)
    assert world.state(0).position[2] > 1.5
    fw.set_stuck_motor(0, 0.0)  # M1 (front right) stops
    tilts = []
    for _ in range(100):
        fly(world, fw, 0.01, thrust=HOVER + 3000)
        roll, pitch, _ = fw.true_attitude_deg()
        tilts.append(max(abs(roll), abs(pitch)))
    assert max(tilts) > 90.0  # three motors cannot hold attitude
    assert world.state(0).position[2] < 1.5  # it is coming down
    with pytest.raises(ValueError, match=r"0\.\.3"):
        fw.set_stuck_motor(4)


def test_a_drone_on_its_back_is_tumbled_and_crashed_until_righted():
    world, fw = booted()
    fly(world, fw, 1.5, thrust=HOVER + 2000)
    assert fw.supervisor.state is FlightState.FLYING
    # Flip it just above the floor with the motors running: it lands on its back.
    s = world.state(0)
    world.fleet.set_state(0, position=(s.position[0], s.position[1], 0.02),
                          quaternion=(0.0, 1.0, 0.0, 0.0), rotor_speed=s.rotor_speed)
    fly(world, fw, 0.5, thrust=HOVER + 2000)
    assert world.state(0).on_ground
    assert fw.acc_g[2] < -0.8  # the floor pushes on its back: -1 g on body z
    assert fw.supervisor.tumbled and fw.supervisor.state is FlightState.CRASHED
    fly(world, fw, 0.2, thrust=HOVER + 2000)
    assert fw.motor_ratio == [0, 0, 0, 0]  # crashed: motors off
    reply = fw.handle(encode(Port.SUPERVISOR, 1, b"\x02"))  # crash recovery while on its back
    assert reply[0][1:] == bytes((0x82, 0, 0))


def test_lockstep_flight_is_deterministic_for_a_seed():
    runs = []
    for seed in (5, 5, 6):
        world, fw = booted(seed=seed)
        fly(world, fw, 1.0, thrust=HOVER + 1000, roll=3.0)
        runs.append(world.fleet.state_vector())
    assert np.array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])


def test_log_blocks_reset_after_a_second_of_silence_but_boot_state_stays():
    world, fw = booted()
    create = bytes((6, 1)) + struct.pack("<BH", 7, fw.log_toc.by_name("pm.vbat").ident)
    assert fw.handle(encode(Port.LOG, 1, create))[0][1:] == b"\x06\x01\x00"
    fw.handle(encode(Port.LOG, 1, bytes((3, 1, 1))))
    sent = []
    advance(world, [fw], 50, lambda i, d: sent.append(d))
    assert sum(1 for d in sent if d[0] >> 4 == Port.LOG) == 5
    advance(world, [fw], 1100)
    assert fw.logs.blocks == {} and fw.stats.log_resets_on_inactivity == 1
    assert not fw.commander.thrust_locked  # boot state is not connection state


def test_onboard_attitude_smc_flies_level_when_selected_by_parameter():
    """The onboard SMC (ONBOARD_SMC_GAINS, the boundary layer within the 70 ms rotors' bandwidth)
    takes off, holds level and tracks a roll command.

    Thrust 40000: the SMC reads the command through the firmware's linear map (0.12 N per motor at
    full scale), so 37000 is 0.271 N, 2 % over the 27 g weight (measured: 0.21 m in 2 s); on the
    old 20x faster, asymmetric rotors it climbed 3 m only because the chattering of the thesis's
    gains rectified into extra thrust (rotors averaged 1920 rad/s against 1755 commanded). 40000
    (0.293 N) climbs 1.07 m in 2 s, measured. The roll average starts 1.0 s after the command (was
    0.5 s): the attitude loop's time constant is now about 0.2 s, the rotors', not 20 ms; measured
    9.36 deg estimated, 12.45 deg true."""
    world, fw = booted()
    ident = fw.param_toc.by_name("stabilizer.controller").ident
    reply = fw.handle(encode(Port.PARAM, 2, struct.pack("<HB", ident, 6)))
    assert reply and reply[0][1:] == struct.pack("<HB", ident, 6)  # echoed: accepted
    assert fw.controller_type == 6
    tilts = []
    for _ in range(200):
        fly(world, fw, 0.01, thrust=40000)
        roll, pitch, _ = fw.true_attitude_deg()
        tilts.append(max(abs(roll), abs(pitch)))
    assert world.state(0).position[2] > 0.3  # it took off on the SMC
    assert max(tilts) < 5.0  # and held attitude
    # Roll command 10 deg: the SMC tracks it (right-handed roll = cflib roll).
    fly(world, fw, 1.0, thrust=40000, roll=10.0)
    rolls, estimated = [], []
    for _ in range(30):
        fly(world, fw, 0.01, thrust=40000, roll=10.0)
        rolls.append(fw.true_attitude_deg()[0])
        estimated.append(fw.estimate().roll_deg)
    # The SMC tracks its onboard estimate; the complementary filter itself reads a sustained,
    # accelerating bank a few degrees low, so the true roll ends up a little beyond 10 degrees.
    assert float(np.mean(estimated)) == pytest.approx(10.0, abs=1.0)
    assert 8.0 < float(np.mean(rolls)) < 15.0
    fw.handle(encode(Port.PARAM, 2, struct.pack("<HB", ident, 1)))
    assert fw.controller_type == 1


def test_battery_voltage_override_holds_the_motors_and_pm_vbat():
    world, fw = booted(battery_compensated=False)
    fw.set_battery_voltage_override(2.5)
    fly(world, fw, 1.0, thrust=50000)
    assert fw.battery_voltage == 2.5 and world.fleet.battery_voltage[0] == 2.5
    assert world.state(0).position[2] < 0.05  # raw PWM at 2.5 V cannot lift 27 g (0.25 N at most)
    fw.set_battery_voltage_override(None)
    fly(world, fw, 1.0, thrust=50000)
    assert world.state(0).position[2] > 0.2
    with pytest.raises(ValueError, match="override"):
        fw.set_battery_voltage_override(9.0)
