"""The blind descent on both firmware builds, in short lockstep flights.

Each flight: one drone takes off to 0.7 m, the battery is held at 4.1 V or 3.3 V from 2 s, in the
climb (the ``battery_sag`` fault: ``set_battery_voltage_override``, motors and ``pm.vbat``; a drone
below ``ready_battery_v`` would not take off), mocap drops out for good at 4.5 s, in the hover, and
the drone comes down blind. The sink rate and the touchdown speed are measured on the simulated
truth (the world's state), not on anything the station computes.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from groundstation.config.station_config import parse_config
from groundstation.control.vehicle.params import CRAZYFLIE_2_0
from groundstation.control.vehicle.thrust_map import LinearThrustMap, PolynomialThrustMap
from groundstation.core.flight_state import FlightState
from groundstation.station.lockstep_sim import LockstepSimulation

TAKEOFF_M = 0.7
DROPOUT_S = 4.5


def _config(firmware: str, volts: float, duration: float = 8.3):
    faults = [{"kind": "battery_sag", "start_s": 2.0, "duration_s": 60.0, "value": volts},
              {"kind": "mocap_dropout", "start_s": DROPOUT_S, "duration_s": 60.0}]
    drone = {"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0], "firmware": firmware,
             "trajectory": {"kind": "hover", "duration_s": 20.0}}
    data = {"drones": [drone], "sim": {"duration_s": duration, "seed": 3, "faults": faults},
            "mission": {"takeoff_height_m": TAKEOFF_M, "hover_before_s": 0.5}}
    return parse_config(data, "<test>", name="blind-descent")


def _fly(sim: LockstepSimulation) -> list[tuple[float, float, float, str]]:
    """(t, true z, true vz, state) per tick."""
    rows: list[tuple[float, float, float, str]] = []

    def observe(step) -> None:
        truth = sim.world.fleet.state(0)
        rows.append((step.t, float(truth.position[2]), float(truth.velocity[2]), step.outputs[0].state.value))

    sim.observer = observe
    sim.run()
    return rows


def _descent(rows):
    """The blind descent's steady part: from 0.5 s after it began (the acceleration to v_d) until
    0.1 m above the floor. Returns (mean sink rate [m/s, > 0 down], true vz there, hover z)."""
    descent = [r for r in rows if r[3] == "descent"]
    assert descent, "no blind descent"
    t0 = descent[0][0]
    steady = [r for r in descent if r[0] >= t0 + 0.5 and r[1] > 0.1]
    assert len(steady) > 20, f"the descent is over within 0.5 s: {[(r[0], r[1]) for r in descent[:60:10]]}"
    rate = (steady[0][1] - steady[-1][1]) / (steady[-1][0] - steady[0][0])
    hover = [r[1] for r in rows if DROPOUT_S - 1.0 <= r[0] < DROPOUT_S]
    return rate, np.array([r[2] for r in steady]), hover


@pytest.mark.parametrize("firmware", ["release", "uncompensated"])
@pytest.mark.parametrize("volts", [4.1, 3.3])
def test_the_blind_descent_descends_on_both_builds_at_full_and_low_battery(firmware, volts):
    cfg = _config(firmware, volts)
    sim = LockstepSimulation(cfg, "blind-descent")
    # the simulator flies the firmware the configuration declares
    assert sim.firmwares[0].config.battery_compensated is (firmware == "release")
    rows = _fly(sim)
    rate, vz, _ = _descent(rows)
    v_d = cfg.safety.descent_speed_mps
    impact = float(sim.world.fleet.max_impact_speed[0])
    print(f"{firmware} {volts} V: sink {rate:.3f} m/s, vz {vz.min():+.2f}..{vz.max():+.2f}, "
          f"touchdown {impact:.3f} m/s")
    assert np.all(vz < 0.0), f"{firmware} at {volts} V: not strictly downwards (vz up to {vz.max():+.2f} m/s)"
    # the sink rate is a closed loop on the accelerometer (groundstation/core/blind_descent.py): at the
    # descent speed within 15 %, whatever the build and the battery (open loop: 0.15..0.48 m/s)
    assert 0.85 * v_d <= rate <= 1.15 * v_d, f"{firmware} at {volts} V: sink rate {rate:.3f} m/s, v_d {v_d}"
    # it came down before the motors were cut: a soft touchdown, the descent over on the floor
    assert impact < 1.0, f"{firmware} at {volts} V: hit the floor at {impact:.2f} m/s"
    _landed_on_the_floor(rows, sim)
    assert sim.pipelines[0].hover_thrust.learned_s > 1.0


def _landed_on_the_floor(rows, sim) -> None:
    landed = [r for r in rows if r[3] == "landed"]
    assert landed, "the descent did not end"
    assert landed[0][1] < 0.005, f"motors cut {landed[0][1]:.3f} m above the floor"
    assert any("on the floor" in tr.reason for tr in sim.events if tr.new is FlightState.LANDED)


def test_fly_s_uncompensated_map_on_release_firmware_hovers_and_still_descends_blind():
    """The issue's case: a station that declares (or assumes) the uncompensated build, so applies
    the battery correction of its polynomial on top of the release firmware's own, at 3.3 V."""
    cfg = _config("release", 3.3)
    sim = LockstepSimulation(cfg, "mismatch")
    # what `fly` has used for every drone: the thesis's polynomial with the station's correction
    sim.pipelines[0].hover_thrust.thrust_map = PolynomialThrustMap.from_params(CRAZYFLIE_2_0.thrust_map,
                                                                        voltage_correction=True)
    rows = _fly(sim)
    rate, vz, hover = _descent(rows)
    print(f"release firmware, fly's polynomial map: hover z {min(hover):.3f}..{max(hover):.3f}, "
          f"sink {rate:.3f} m/s")
    assert all(abs(z - TAKEOFF_M) < 0.15 for z in hover), (min(hover), max(hover))
    assert np.all(vz < 0.0), f"not strictly downwards (vz up to {vz.max():+.2f} m/s)"
    assert 0.85 * cfg.safety.descent_speed_mps <= rate <= 1.15 * cfg.safety.descent_speed_mps, rate
    assert float(sim.world.fleet.max_impact_speed[0]) < 1.0
    _landed_on_the_floor(rows, sim)


# ------------------------------------------------------------------------------ unit level


def test_the_station_map_follows_the_declared_build():
    from groundstation.station.firmware_build import thrust_map_for
    from groundstation.station.sim_firmware_build import sim_firmware_config_for

    cfg = _config("release", 3.3)
    release = cfg.drones[0]
    raw = dataclasses.replace(release, firmware="uncompensated")
    lin = thrust_map_for(release)
    assert isinstance(lin, LinearThrustMap)
    assert lin.k == pytest.approx(65535 / (4 * 0.12))
    # the firmware compensates: no second correction by the station
    assert lin.command_for_thrust(0.26, 3.3) == lin.command_for_thrust(0.26, 4.1)
    poly = thrust_map_for(raw)
    assert isinstance(poly, PolynomialThrustMap) and poly.voltage_correction
    assert poly.command_for_thrust(0.26, 3.3) > poly.command_for_thrust(0.26, 4.1)
    assert sim_firmware_config_for(release).battery_compensated is True
    assert sim_firmware_config_for(raw).battery_compensated is False
    with pytest.raises(ValueError, match="'beta'"):
        thrust_map_for(dataclasses.replace(release, firmware="beta"))


def test_release_flights_keep_their_calibrated_map_and_raw_pwm_gets_the_battery_correction():
    from groundstation.drivers.crazyradio.sim.thrust_calibration import hover_calibrated_map
    from groundstation.station.lockstep_sim import simulated_thrust_map
    from groundstation.station.sim_firmware_build import simulated_thrust_map_for

    release = _config("release", 3.3).drones[0]
    raw = dataclasses.replace(release, firmware="uncompensated")
    from groundstation.control.vehicle.params import CRAZYFLIE_2_0_SIMULATED
    assert simulated_thrust_map_for(release).to_dict() == \
        hover_calibrated_map(CRAZYFLIE_2_0_SIMULATED, True, 3.8).to_dict() == simulated_thrust_map().to_dict()
    m = simulated_thrust_map_for(raw)
    assert isinstance(m, PolynomialThrustMap) and m.voltage_correction
    # at the calibration voltage it gives the same hover command as the uncorrected fit
    plain = hover_calibrated_map(CRAZYFLIE_2_0_SIMULATED, False, 3.8)
    w = CRAZYFLIE_2_0_SIMULATED.weight
    assert abs(m.command_for_thrust(w, 3.8) - plain.command_for_thrust(w)) <= 1


def test_nothing_learned_falls_back_to_the_nominal_weight_and_learning_is_bounded():
    from groundstation.core.drone_pipeline import DronePipeline
    from groundstation.core.hover_thrust import HOVER_THRUST_BOUNDS
    from groundstation.planning.scene.agent_board import AgentBoard
    from groundstation.station.lockstep_sim import simulated_thrust_map

    cfg = _config("release", 3.3)
    tmap = simulated_thrust_map()
    p = DronePipeline(cfg, cfg.drones[0], 0, tmap, AgentBoard())
    w = p.params.total_mass * 9.81
    assert p.hover_thrust_n == pytest.approx(w) and p.hover_thrust.learned_s == 0.0
    assert p.hover_thrust.command(0.99, None) == tmap.command_for_thrust(0.99 * w)
    p.hover_thrust.thrust_z_mean = 10.0 * w    # a learned value gone wild cannot command a climb of 10 g
    assert p.hover_thrust_n == pytest.approx(HOVER_THRUST_BOUNDS[1] * w)
    p.hover_thrust.thrust_z_mean = 0.01 * w
    assert p.hover_thrust_n == pytest.approx(HOVER_THRUST_BOUNDS[0] * w)


def test_fly_gives_each_drone_the_map_of_the_firmware_build_it_declares():
    """``fly`` built one polynomial map with the station's battery correction for every drone, on
    release firmware that corrects for the battery itself (the climbing blind descent)."""
    from groundstation.station.realtime_service import run_fly

    cfg = parse_config({
        "station": {"planner_process": False},
        "drones": [{"name": "cf1", "uri": "radio://0/80/2M/E7E7E7E701", "start": [-0.5, 0.5, 0.0]},
                   {"name": "cf2", "uri": "radio://1/83/2M/E7E7E7E702", "start": [0.5, -0.5, 0.0],
                    "firmware": "uncompensated"}],
    }, "<test>", name="lab")
    seen = []

    class _StopError(Exception):
        pass

    def hook(station):
        seen.extend(p.thrust_map for p in station.pipelines)
        raise _StopError          # before anything connects

    with pytest.raises(_StopError):
        run_fly(cfg, "lab", 1.0, station_hook=hook)
    release, raw = seen
    assert isinstance(release, LinearThrustMap)
    assert release.command_for_thrust(0.3, 3.3) == release.command_for_thrust(0.3, 4.1)
    assert isinstance(raw, PolynomialThrustMap)
    assert raw.command_for_thrust(0.3, 3.3) > raw.command_for_thrust(0.3, 4.1)
