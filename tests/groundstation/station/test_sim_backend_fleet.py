"""The simulated back end at fleet scale, without real time where it can: a world that falls
behind still serves its sockets and says how late it ran (a virtual clock), the configuration's
radios become shared simulated radios, and ``bench fleet``'s fleet."""

from __future__ import annotations

import os
import socket

import pytest

from groundstation.config.station_config import parse_config
from groundstation.drivers.crazyradio.sim.server import SimServer, advance, build_simulation


def _slow_server(step_s: float):
    """One drone whose every 1 ms step takes ``step_s`` of a virtual clock."""
    world, firmwares = build_simulation(1)
    now = [0.0]
    hooks: list = []

    def slow(steps: int, send) -> None:
        for _ in range(steps):
            advance(world, firmwares, 1, send)
            now[0] += step_s
            for h in hooks:
                h(world.step_count)

    server = SimServer(world, firmwares, base_port=0, advance_fn=slow, clock=lambda: now[0])
    return server, now, hooks


def test_a_world_catching_up_still_serves_its_sockets_and_measures_its_lateness():
    server, now, hooks = _slow_server(step_s=1.5e-3)
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.connect(("127.0.0.1", server.drones[0].port))
    seen: dict[int, int] = {}

    def at_step(step: int) -> None:
        if step == 10:
            client.send(bytes([0xF0, 0x07]))        # arrives while the world is 50 ms behind
        seen[step] = server.counters(0).received

    hooks.append(at_step)
    try:
        server.pacer.start()
        server._anchor, server._anchor_steps = 0.0, 0
        now[0] = 0.050                                # 50 steps due at once
        server._serve_once()
        assert server.world.step_count == 50
        # read between steps, not after the whole backlog (before: only on the next pass)
        assert seen[40] == 1
        # step k starts at 50 ms + 1.5 ms k and was due at (k + 1) ms: the last, 73.5 ms late
        assert server.lateness.max_s == pytest.approx(0.050 + 49 * 0.5e-3 - 1e-3, abs=1e-6)
        summary = server.lateness.summary()
        assert summary["batches"] == 50 and summary["over_5ms"] == 1.0
        # where to look: the world time of the latest step and of the first ones over 5 ms
        assert summary["max_at_s"] == pytest.approx(0.049) and len(summary["over_5ms_at_s"]) == 20
        assert summary["over_5ms_at_s"][0] == pytest.approx(0.0)
    finally:
        client.close()
        server.close()


def test_a_world_on_time_reports_no_lateness():
    server, now, _ = _slow_server(step_s=0.0)
    try:
        server.pacer.start()
        for k in range(1, 21):
            now[0] = k * 1e-3
            server._serve_once()
        assert server.world.step_count == 20
        assert server.lateness.max_s == 0.0
    finally:
        server.close()


def _radio_config():
    drones = [{"name": f"cf{k + 1}", "uri": f"sim://cf{k + 1}", "start": [0.8 * k - 0.8, 0.0, 0.0],
               "trajectory": {"kind": "hover", "duration_s": 5.0}} for k in range(3)]
    drones[0]["radio"] = 0
    drones[1]["radio"] = 0
    return parse_config({"drones": drones, "outputs": {"rerun": "none"}, "radio": {"protocol": "inline"},
                         "api": {"command_endpoint": "tcp://127.0.0.1:*",
                                 "publish_endpoint": "tcp://127.0.0.1:*"}}, "<test>", name="test")


def test_drones_that_share_a_radio_in_the_configuration_share_a_simulated_one():
    from groundstation.station.sim_backend import SimulatedBackEnd

    backend = SimulatedBackEnd(_radio_config(), 0, 0)
    try:
        radios = backend.server.radios
        assert list(radios) == [0]
        assert len(radios[0].links) == 2 and radios[0].profile.name == "inline"
        assert [d.radio is radios[0] for d in backend.server.drones] == [True, True, False]
    finally:
        backend.server.close()
        backend.motive.close()


def test_process_cpu_time_and_pinning():
    from groundstation.station.sim_backend import pin_to_cpu, process_cpu_s

    a = process_cpu_s()
    sum(i * i for i in range(200_000))
    b = process_cpu_s()
    assert a is not None and b is not None and b > a
    assert pin_to_cpu(None) is None
    message = pin_to_cpu(10_000)
    assert message is not None and "10000" in message
    assert os.sched_getaffinity(0)                    # left as it was


def test_bench_fleet_builds_ten_figure_eights_on_three_radios_and_an_overloaded_one():
    from groundstation.bench.bench_fleet import fleet_config
    from groundstation.config.station_config import radio_groups

    cfg = fleet_config(10, 3, seconds=120.0)
    assert len(cfg.drones) == 10
    assert [d.radio for d in cfg.drones] == [k % 3 for k in range(10)]
    assert sorted(len(g.drones) for g in radio_groups(cfg)) == [3, 3, 4]
    centres = [d.trajectory.centre for d in cfg.drones]
    gaps = [((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2) ** 0.5 for i, a in enumerate(centres)
            for b in centres[i + 1:]]
    assert min(gaps) >= 0.99                          # in step, 1 m apart: never closer
    one = fleet_config(10, 1, seconds=10.0)          # over its capacity on purpose
    assert {d.radio for d in one.drones} == {0}


@pytest.mark.parametrize(("args", "word"), [((11, 3), "--drones"), ((4, 5), "--radios"),
                                            ((4, 0), "--radios")])
def test_bench_fleet_refuses_bad_sizes_naming_them(args, word):
    from groundstation.bench.bench_fleet import fleet_config

    with pytest.raises(ValueError, match=word):
        fleet_config(*args)


def test_bench_fleet_reports_the_back_end_and_each_radio(capsys):
    """The bench's JSON and its printout from a run's summary (no flight: a radio driven without a
    clock stands in for the back end's)."""
    from groundstation.bench.bench_fleet import fleet_config, fleet_report, print_report
    from groundstation.drivers.crazyradio.sim.shared_radio import SharedRadio

    cfg = fleet_config(2, 1, seconds=10.0)
    radio = SharedRadio("inline", 2, lambda *a: None, lambda *a: None)
    for k in range(100):
        for i in range(2):
            radio.offer_up(i, bytes([0x30]) + bytes(14), k * 0.01 + i * 1e-4)
    radio.run_until(1.0)
    drone = {"failsafes": [], "final_state": "landed", "rmse_m": 0.02}
    summary = {"duration_s": 12.0, "collisions": 0, "drones": {"cf1": drone, "cf2": drone},
               "loop": {"lateness_p99_ms": 1.0, "deadline_misses": 0},
               "backend": {"lateness": {"max_ms": 3.2, "batches": 100, "over_2ms": 0.01, "over_5ms": 0.0},
                           "skipped_s": 0.0, "flight_cpu_fraction": 0.2, "cpu_per_drone": 0.1,
                           "motive": {"frames": 1440, "max_ms": 0.8, "within_1ms": 1.0, "within_5ms": 1.0},
                           "radios": {"0": radio.report(["cf1", "cf2"])}}}
    out = fleet_report(cfg, 1, "inline", 10.0, 1, summary, "0.1 0.1 0.1")
    assert out["kept_real_time"] and out["max_lateness_ms"] == 3.2 and out["cpu_per_drone"] == 0.1
    assert out["radio_model"]["0"]["drones"]["cf1"]["setpoint_hz"] == pytest.approx(100.0, abs=1.0)
    assert out["fleet"] == {"drones": 2, "max_lag_ms": 3.2, "backend_cpu_per_drone": 0.1, "failsafes": 0,
                            "collisions": 0}
    (fig,) = out["radios"]                       # the key: one record per radio
    assert out["radio_count"] == 1
    assert fig["uri_index"] == 0 and fig["drones"] == ["cf1", "cf2"] and fig["loss"] == 0.0
    assert fig["packets_per_s"] == pytest.approx(200.0, rel=0.05)      # 2 drones x 100 setpoints
    assert fig["latency_ms_p99"] is not None and fig["setpoint_hz"]["cf2"] == pytest.approx(100.0, abs=1.0)
    print_report(out)
    text = capsys.readouterr().out
    assert "kept real time: at worst 3.2 ms behind" in text and "cf2: setpoints 100 Hz" in text
    summary["backend"]["lateness"]["max_ms"] = 7.5
    assert not fleet_report(cfg, 1, "inline", 10.0, 1, summary, "")["kept_real_time"]
