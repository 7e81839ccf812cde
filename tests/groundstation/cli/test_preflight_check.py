"""``groundstation check`` against the simulated back end over loopback (stock cflib on UDP, real
NatNet datagrams): go when the lab is as configured, no-go naming the drone and the check for a
missing rigid body, a Y-up mismatch, an up axis the drones' starts cannot tell, a low battery, a dead
link, a link that answers no ping and a firmware build other than the declared one. The judgments
themselves are tested without a back end in tests/groundstation/cli/test_check_rows.py."""

from __future__ import annotations

import asyncio
import json

import pytest

from groundstation.cli.preflight_check import check_simulated, run_checks
from groundstation.config.station_config import parse_config

WINDOW_S = 1.5   # the command listens 3 s; half as long is enough for rates and loss here


def _config(drones: list[dict], up_axis: str = "z", faults: list[dict] | None = None):
    return parse_config({
        "mocap": {"up_axis": up_axis},
        "drones": [{"uri": f"sim://{d['name']}", **d} for d in drones],
        "sim": {"faults": faults or []},
    }, "<test>", name="check-test")


def _by(report, subject: str) -> dict:
    return {r.item: r for r in report.rows if r.subject == subject}


def test_a_simulated_lab_as_configured_is_go():
    cfg = _config([{"name": "cf1", "start": [0.4, -0.3, 0.0]}])
    report = check_simulated(cfg, window_s=WINDOW_S)
    assert report.go, report.table()
    rows = _by(report, "cf1")
    assert set(rows) == {"radio link", "firmware protocol", "firmware build", "battery", "onboard estimator",
                         "rigid body", "up axis", "geofence", "on the floor at its start",
                         "yaw: mocap vs onboard"}
    assert "CRTP protocol 12" in rows["firmware protocol"].value
    assert "sim.batComp = 1" in rows["firmware build"].value
    build = rows["firmware build"].value
    assert "revision 2a18fc299d7b" in build and "local changes" not in build
    assert "not reported over udp" in rows["radio link"].value
    assert "complementary" in rows["onboard estimator"].value
    assert {r.item for r in report.rows if r.subject == "motive"} == {"NatNet stream", "clock sync"}
    assert json.loads(json.dumps(report.to_dict()))["go"] is True
    assert report.table().splitlines()[-1].startswith("GO")


def test_missing_rigid_body_low_battery_and_dead_link_are_each_no_go_for_that_drone_only():
    # the simulated lab: drone b's battery sagged below ready_battery_v (3.6 V), drone c's radio silent
    streamed = _config([{"name": "a", "start": [-0.6, 0.5, 0.0]},
                        {"name": "b", "start": [0.0, 0.5, 0.0]},
                        {"name": "c", "start": [0.6, 0.5, 0.0]}],
                       faults=[{"kind": "battery_sag", "start_s": 0.0, "value": 3.4, "drone": "b"},
                               {"kind": "radio_silence", "start_s": 0.0, "drone": "c"}])
    # the station's configuration names a rigid body Motive does not stream for drone a
    expected = _config([{"name": "a", "start": [-0.6, 0.5, 0.0], "rigid_body": "ghost"},
                        {"name": "b", "start": [0.0, 0.5, 0.0]},
                        {"name": "c", "start": [0.6, 0.5, 0.0]}])
    report = check_simulated(expected, window_s=WINDOW_S, backend_config=streamed, connect_timeout_s=1.5)
    assert not report.go
    failed = {(r.subject, r.item) for r in report.no_go}
    # a: no rigid body, hence no pose-based checks
    assert ("a", "rigid body") in failed
    assert "ghost" in {r.subject: r for r in report.no_go if r.item == "rigid body"}["a"].need
    assert "not among Motive's rigid bodies" in _by(report, "a")["rigid body"].value
    assert _by(report, "a")["radio link"].go and _by(report, "a")["battery"].go
    # b: only the battery
    b = _by(report, "b")
    assert not b["battery"].go and "3.40 V" in b["battery"].value
    assert [item for item, r in b.items() if not r.go] == ["battery"], [r for r in b.values() if not r.go]
    # c: the link, with the reason; its mocap checks still pass
    c = _by(report, "c")
    assert not c["radio link"].go
    assert "connection failed" in c["radio link"].value or "no complete answer" in c["radio link"].value, c
    assert c["rigid body"].go and c["on the floor at its start"].go
    assert report.table().splitlines()[-1].startswith("NO-GO")


def test_drones_on_y_0_are_no_go_for_an_ambiguous_up_axis_and_x_0_alone_tells_the_axes_apart():
    """Motive streams Y up to a station configured Z up. On y = 0 (the origin too) both axes put the
    drones at their starts and, level and facing +x, at the same attitude: no-go, asking to move
    them. On x = 0 off y = 0 the axes differ (the conversion keeps x): the mismatch is named."""
    drones = [{"name": "on_y0", "start": [0.6, 0.0, 0.0]}, {"name": "origin", "start": [0.0, 0.0, 0.0]},
              {"name": "on_x0", "start": [0.0, 0.6, 0.0]}]
    report = check_simulated(_config(drones, up_axis="z"), window_s=1.0,
                             backend_config=_config(drones, up_axis="y"))
    for name in ("on_y0", "origin"):
        row = _by(report, name)["up axis"]
        assert not row.go and row.value.startswith("ambiguous"), row
        assert "off y = 0" in row.need
        assert _by(report, name)["on the floor at its start"].go   # the row the old check relied on
    on_x0 = _by(report, "on_x0")
    assert not on_x0["up axis"].go and on_x0["up axis"].value.startswith("Motive streams Y up"), on_x0
    assert not on_x0["on the floor at its start"].go
    assert not report.go


def test_a_link_that_answers_no_ping_and_a_firmware_build_other_than_declared_are_no_go():
    """Drone a's firmware answers every CRTP request but the link-control echo cflib pings with
    (cflib's latency then stays 0, which the old row passed); drone b runs firmware without battery
    compensation while the configuration declares the release build. In process, as the slow link
    below: the faults are the firmware's, not a scenario's."""
    from dataclasses import replace

    from groundstation.station.sim_backend import SimulatedBackEnd, free_udp_port

    cfg = _config([{"name": "a", "start": [0.0, 0.5, 0.0]}, {"name": "b", "start": [0.6, 0.5, 0.0]}])
    backend = SimulatedBackEnd(cfg, free_udp_port(2), free_udp_port(1))
    deaf = backend.firmwares[0]
    deaf.config = replace(deaf.config, answer_pings=False)
    uncompensated = backend.firmwares[1]
    uncompensated.config = replace(uncompensated.config, battery_compensated=False)
    backend.start()
    try:
        report = asyncio.run(run_checks(cfg, backend.uris, backend.natnet_port, window_s=1.0,
                                        connect_timeout_s=10.0))
    finally:
        backend.stop()
    a, b = _by(report, "a"), _by(report, "b")
    # (latencies and rates are left alone: a busy machine can push loopback past their bounds)
    assert not a["radio link"].go and a["radio link"].value.startswith("no ping answered in the window")
    assert a["firmware build"].go and a["up axis"].go
    assert "no ping answered" not in b["radio link"].value and "pings answered" in b["radio link"].value
    assert not b["firmware build"].go and "sim.batComp = 0" in b["firmware build"].value
    assert "'release'" in b["firmware build"].need
    assert not report.go


@pytest.mark.parametrize("up_axis", ["y"])
def test_the_same_y_up_stream_with_a_y_up_configuration_is_go(up_axis):
    drone = {"name": "cf1", "start": [0.5, 0.4, 0.0]}
    report = check_simulated(_config([drone], up_axis=up_axis), window_s=WINDOW_S)
    assert report.go, report.table()
    assert "y up puts it at (0.50, 0.40" in _by(report, "cf1")["up axis"].value


def _lab_file(tmp_path, base_port: int, natnet_port: int, drones: list[dict]):
    """A lab configuration file whose drones and Motive are the simulated back end's."""
    # the API on free ports: the default 7770/7771 may be another station's on this machine (a
    # station left running bound them, and this test failed with "Address already in use")
    lines = ["[mocap]", 'server = "127.0.0.1"', 'up_axis = "z"', f"command_port = {natnet_port}",
             "[outputs]", 'rerun = "none"',
             "[api]", 'command_endpoint = "tcp://127.0.0.1:*"', 'publish_endpoint = "tcp://127.0.0.1:*"']
    for k, d in enumerate(drones):
        lines += ["[[drones]]", f'name = "{d["name"]}"', f'uri = "udp://127.0.0.1:{base_port + k}"',
                  f"start = {d['start']}"]
    path = tmp_path / "lab.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_fly_refuses_to_take_off_on_a_no_go_and_a_forced_flight_logs_the_reason(tmp_path, capsys):
    import time

    from groundstation.cli.sim_command import run_fly_command
    from groundstation.replay.flight_log import read_flight_log
    from groundstation.station.sim_backend import BackendProcess, free_udp_port

    drones = [{"name": "cf1", "start": [0.3, 0.2, 0.0]}]
    # below ready_battery_v: no-go
    sim = _config(drones, faults=[{"kind": "battery_sag", "start_s": 0.0, "value": 3.4}])
    base, natnet = free_udp_port(1), free_udp_port(2)
    backend = BackendProcess(sim, base, natnet)
    try:
        backend.wait_ready()
        backend.start_clock(time.monotonic())
        lab = _lab_file(tmp_path, base, natnet, drones)
        log = tmp_path / "forced.mcap"
        assert run_fly_command(str(lab), 2.0, None, None, record=str(tmp_path / "refused.mcap")) == 1
        err = capsys.readouterr().err
        assert "refusing to take off" in err and "--force" in err
        assert not (tmp_path / "refused.mcap").exists()          # nothing connected, nothing flew
        assert run_fly_command(str(lab), 2.0, None, None, record=str(log), force="bench test, props off") == 0
        assert "flying on a no-go, forced: bench test, props off" in capsys.readouterr().err
    finally:
        backend.stop()
    info = read_flight_log(log).run_info
    assert info["forced"] == "bench test, props off"
    assert info["preflight"]["go"] is False
    assert [r["item"] for r in info["preflight"]["rows"] if not r["go"]] == ["battery"]
    assert info["firmware_protocol"] == {"cf1": 12}


def test_a_slow_radio_link_is_no_go():
    """20 ms each way injected into the simulated radio link: a round trip of 40 ms and more, past the
    25 ms the check allows, however busy the machine (a busy one only adds to it). In process: a
    link's latency is not a scenario fault, and this one only needs to be too slow."""
    from groundstation.cli.preflight_check import MAX_LINK_LATENCY_MS
    from groundstation.drivers.crazyradio.sim.server import LinkFaults
    from groundstation.station.sim_backend import SimulatedBackEnd, free_udp_port

    cfg = _config([{"name": "a", "start": [0.0, 0.5, 0.0]}])
    backend = SimulatedBackEnd(cfg, free_udp_port(1), free_udp_port(1))
    backend.server.set_faults(0, LinkFaults(extra_latency_s=0.02))
    backend.start()
    try:
        report = asyncio.run(run_checks(cfg, backend.uris, backend.natnet_port, window_s=WINDOW_S,
                                        connect_timeout_s=10.0))
    finally:
        backend.stop()
    row = _by(report, "a")["radio link"]
    assert not row.go and not report.go
    latency = float(row.value.split("latency ")[1].split(" ms")[0])
    assert latency > MAX_LINK_LATENCY_MS + 10.0
