"""Lockstep flies with the delays of real time (groundstation/station/lockstep_sim.py): mocap frames
exposed on Motive's own schedule and stamped on arrival ``[sim] mocap_latency_s`` later, packets
reaching the firmware ``[sim] radio_latency_s`` after their tick. Without them lockstep hid a
height-loop limit cycle that every real-time soak showed; these tests pin the delays and the
flights they exposed."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from groundstation.config.shipped_configs import SCENARIO_DIR
from groundstation.config.station_config import FaultConfig, load_config
from groundstation.control.position.position_smc import PositionSmcGains
from groundstation.core.pipeline_inputs import PoseSample
from groundstation.station.lockstep_sim import LockstepSimulation


def _helix(**sim_changes):
    cfg = load_config(SCENARIO_DIR / "helix.toml")
    return dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, **sim_changes))


def test_poses_arrive_on_motives_schedule_with_their_age_and_the_truth_of_their_exposure():
    """Each frame reaches the station ``mocap_latency_s`` after its exposure (on the first tick
    after that), stamped with its exposure (as the real-time service stamps it: the estimators fuse
    it at the time it was measured), carrying the truth of that instant."""
    cfg = _helix(mocap_noise_m=0.0)
    sim = LockstepSimulation(cfg, "helix")
    poses: list[tuple[float, PoseSample]] = []
    submit = sim.fleet.submit

    def spy(i, msg):
        if isinstance(msg, PoseSample):      # the station's clock: world steps since the run began
            poses.append(((sim.world.step_count - sim._start_step) * sim.world.dt, msg))
        return submit(i, msg)

    sim.fleet.submit = spy
    truth: dict[int, np.ndarray] = {}
    expose = sim._expose_due

    def record():
        while sim._exposure_step() <= sim.world.step_count:
            truth[sim._exposures] = sim.world.poses()[0][0].copy()
            expose()

    sim._expose_due = record
    sim.run(duration_s=1.5)
    rate = cfg.mocap.expected_rate_hz
    latency = cfg.sim.mocap_latency_s
    assert latency == pytest.approx(0.004) and rate == 120.0
    stamps = np.array([p.t for _, p in poses])
    k = np.round(stamps * rate)
    np.testing.assert_allclose(stamps, k / rate, atol=1e-9)               # the exposure
    assert np.all(np.diff(k) == 1)                                        # every frame, in order
    for (_, p), j in zip(poses, k.astype(int), strict=True):
        np.testing.assert_allclose(p.position, truth[j], atol=1e-12)     # the truth at its exposure
    # handed over 4 ms after the exposure at the earliest, on the first tick after that
    handed = np.array([w for w, _ in poses])
    delay = handed - stamps
    assert delay.min() >= latency - 1e-9 and delay.max() <= latency + 0.01 + 1e-9
    # at a tick the newest pose is 4 ms (just arrived) to 4 + 8.3 ms (a frame period) old
    ticks = np.arange(0.01, 1.5, 0.01)
    newest = np.array([stamps[handed <= t + 1e-9].max() for t in ticks])
    age = ticks - newest
    assert age.min() >= latency - 1e-9 and age.max() <= latency + 1.0 / rate + 1e-9
    assert np.mean(age) > 0.007


def test_setpoints_reach_the_firmware_the_radio_latency_after_their_tick():
    cfg = _helix()
    sim = LockstepSimulation(cfg, "helix")
    fw = sim.firmwares[0]
    arrivals: list[int] = []
    handle = fw.handle

    def spy(datagram: bytes):
        arrivals.append(sim.world.step_count - sim._start_step)
        return handle(datagram)

    fw.handle = spy
    sim.run(duration_s=1.0)
    steps = round(cfg.sim.radio_latency_s / sim.world.dt)
    assert steps == 5
    # every packet lands 5 ms past a 10 ms tick
    assert arrivals and {a % 10 for a in arrivals} == {steps}


HELD_BATTERY = (FaultConfig("battery_sag", 0.0, value=3.9),)


FLIGHT_S = 16.0


def _fly(cfg) -> dict:
    return LockstepSimulation(cfg, "helix").run(duration_s=FLIGHT_S)["drones"]["cf1"]


def test_a_held_battery_and_the_links_delays_do_not_limit_cycle_the_station_but_did_table_3_1(monkeypatch):
    """The real-time soaks' limit cycle (a battery held at 3.9 V: no I·R sag, ~1.28x the height
    loop's gain) in lockstep: the station's gains track the helix; Table 3.1's, with half the
    boundary layer, climb and fall through it."""
    cfg = _helix(faults=HELD_BATTERY)
    d = _fly(cfg)
    assert d["failsafes"] == [] and d["rmse_m"] < 0.02, d
    monkeypatch.setattr(PositionSmcGains, "station", staticmethod(PositionSmcGains.cascade))
    old = _fly(cfg)
    assert old["rmse_m"] > 0.1, old


@pytest.mark.parametrize("rotor_lag_s, tracks", [(0.0, False), (0.07, True)])
def test_slow_rotors_limit_cycle_unless_the_lead_is_set(rotor_lag_s, tracks):
    """A 140 ms plant (worn motors; published Crazyflie figures reach 140 ms) on a held battery: the
    height loop limit-cycles, unless ``[[drones]] rotor_lag_s`` sets the thrust lead."""
    cfg = _helix(faults=HELD_BATTERY, plant_rotor_lag_s=0.14)
    cfg = dataclasses.replace(cfg, drones=tuple(dataclasses.replace(d, rotor_lag_s=rotor_lag_s)
                                                for d in cfg.drones))
    d = _fly(cfg)
    if tracks:
        assert d["failsafes"] == [] and d["rmse_m"] < 0.02, d
    else:
        assert d["rmse_m"] > 0.1 or d["failsafes"], d


def test_the_delays_are_configuration_checked_at_the_edge():
    from groundstation.config.station_config import ConfigError, parse_config

    base = {"drones": [{"name": "cf1", "uri": "sim://", "rigid_body": "cf1"}]}
    for key, value in (("mocap_latency_s", -0.001), ("radio_latency_s", 0.5), ("plant_rotor_lag_s", 0.0),
                       ("mocap_latency_s", math.inf)):
        with pytest.raises(ConfigError, match=key):
            parse_config({**base, "sim": {key: value}})
