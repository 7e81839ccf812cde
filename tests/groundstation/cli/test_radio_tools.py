"""The everyday radio tools against ``groundstation serve-sim`` over real UDP sockets and stock
cflib (no Crazyradio here: the scan's radio part is the "no dongle" case), and ``status`` against a
real-time ``groundstation sim``'s API. These run with the real-time tests, one at a time
(tests/conftest.py): the scan probes cflib's fixed UDP ports 19850-19859, which the real-time
flights also use; every wait is bounded by a timeout that only catches a hang."""

from __future__ import annotations

import socket
import subprocess
import sys
import time

import pytest
from repo_paths import REPO_ROOT

CLI = [sys.executable, "-m", "groundstation"]


def _run(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout)


def _wait_for_udp(port: int, deadline_s: float = 30.0) -> None:
    """serve-sim answers a null CRTP packet on ``port`` (as cflib's scan probes it)."""
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(0.2)
            try:
                s.sendto(b"\xff", ("127.0.0.1", port))
                s.recv(64)
                return
            except OSError:
                time.sleep(0.1)
    raise AssertionError(f"serve-sim did not answer on udp://127.0.0.1:{port} within {deadline_s} s")


@pytest.fixture(scope="module")
def served():
    proc = subprocess.Popen([*CLI, "serve-sim", "--drones", "2", "--base-port", "19850", "--no-natnet",
                             "--duration", "120"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_udp(19850)
        _wait_for_udp(19851)
        yield "udp://127.0.0.1:19850"
    finally:
        proc.terminate()
        proc.wait(10)


def test_scan_lists_the_simulated_crazyflies_and_says_there_is_no_crazyradio(served):
    out = _run("radio", "scan")
    assert out.returncode == 0, out.stderr
    found = out.stdout.split()
    assert "udp://127.0.0.1:19850" in found and "udp://127.0.0.1:19851" in found
    assert "no Crazyradio found" in out.stderr and "Traceback" not in out.stderr
    assert "Cannot find a Crazyradio Dongle" not in out.stdout      # cflib's print, kept off stdout


def test_a_scan_with_no_radio_and_nothing_on_udp_is_a_one_line_error():
    out = _run("radio", "scan", "--no-udp")
    if "no Crazyradio found" not in out.stderr:
        pytest.skip("a Crazyradio is plugged in here")
    assert out.returncode == 2 and out.stdout == "" and len(out.stderr.strip().splitlines()) == 1


def test_param_get_and_set_round_trip_over_cflib(served):
    uri = served.replace("19850", "19851")
    got = _run("param", "get", uri, "stabilizer.estimator")
    assert got.returncode == 0, got.stderr
    assert got.stdout.strip() == "stabilizer.estimator = 1"           # complementary, as configured
    out = _run("param", "set", uri, "stabilizer.estimator", "2")      # the Kalman filter
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "stabilizer.estimator = 2 (was 1)"
    assert _run("param", "get", uri, "stabilizer.estimator").stdout.strip() == "stabilizer.estimator = 2"
    back = _run("param", "set", uri, "stabilizer.estimator", "1")
    assert back.returncode == 0 and back.stdout.strip() == "stabilizer.estimator = 1 (was 2)"


def test_a_value_the_firmware_does_not_take_is_said_and_exits_1(served):
    # the simulated firmware runs the PID controller only: it echoes 1 back for a write of 2
    out = _run("param", "set", served, "stabilizer.controller", "2")
    assert out.returncode == 1 and "did not take 2" in out.stdout
    assert "kept stabilizer.controller = 1" in out.stderr


@pytest.mark.parametrize(("args", "needle"), [
    (("get", "stabilizer.estimatr"), "unknown parameter 'stabilizer.estimatr'"),
    (("get", "estimator"), "expected group.name"),
    (("set", "stabilizer.estimator", "two"), "expected a finite number"),
    (("set", "stabilizer.estimator", "nan"), "expected a finite number"),
])
def test_bad_parameters_are_one_line_errors_with_exit_2(served, args, needle):
    action, *rest = args
    out = _run("param", action, served, *rest)
    assert out.returncode == 2 and needle in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr


def test_a_float_parameter_takes_a_value_float32_cannot_hold_exactly(served):
    out = _run("param", "set", served, "locSrv.extPosStdDev", "0.01")
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.startswith("locSrv.extPosStdDev = 0.0099999") and "did not take" not in out.stdout
    assert _run("param", "set", served, "locSrv.extPosStdDev", "0.05").returncode == 0


@pytest.mark.parametrize(("value", "needle"), [("2.5", "expected a whole number (the parameter is uint8_t)"),
                                               ("1e20", "expected 0..255 (the parameter is uint8_t)"),
                                               ("-1", "expected 0..255")])
def test_a_value_an_integer_parameter_cannot_hold_is_refused_before_writing(served, value, needle):
    before = _run("param", "get", served, "stabilizer.estimator").stdout
    out = _run("param", "set", served, "stabilizer.estimator", value)
    assert out.returncode == 2 and needle in out.stderr, out.stderr
    assert _run("param", "get", served, "stabilizer.estimator").stdout == before     # nothing written


def test_a_log_period_cflib_cannot_send_is_refused_before_connecting():
    out = _run("log", "udp://127.0.0.1:9", "pm.vbat", "--period-ms", "15")
    assert out.returncode == 2 and "--period-ms 15: expected a multiple of 10 ms" in out.stderr


def test_a_read_only_parameter_is_refused(served):
    from groundstation.control.vehicle.params import CRAZYFLIE_2_0_SIMULATED
    from groundstation.drivers.crazyradio.sim.firmware import SimulatedCrazyflie
    from groundstation.drivers.crazyradio.sim.world import SimWorld

    fw = SimulatedCrazyflie(SimWorld([CRAZYFLIE_2_0_SIMULATED]), 0)
    read_only = sorted(e.complete_name for e in fw.param_toc.entries if e.read_only)
    assert read_only, "the simulated firmware has no read-only parameter to test with"
    out = _run("param", "set", served, read_only[0], "1")
    assert out.returncode == 2 and f"parameter {read_only[0]} is read-only" in out.stderr, out.stderr


def test_log_streams_the_variables_asked_for(served, tmp_path):
    rrd = tmp_path / "log.rrd"
    out = _run("log", served, "pm.vbat", "stabilizer.roll", "--period-ms", "50", "--duration", "1.5",
               "--rerun", "save", "--rrd", str(rrd))
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert lines[0].split() == ["t_ms", "pm.vbat", "stabilizer.roll"]
    rows = [[float(x) for x in ln.split()] for ln in lines[1:]]
    assert len(rows) >= 10                                            # 20 Hz for 1.5 s
    stamps = [r[0] for r in rows]
    assert stamps == sorted(stamps) and 40 <= (stamps[-1] - stamps[0]) / (len(stamps) - 1) <= 60
    assert all(3.0 < r[1] < 4.3 for r in rows)                         # a LiPo cell [V]
    from rrd_read import component_rows

    assert len(component_rows(rrd, "/log/pm/vbat", "Scalars:scalars")) >= 10


def test_log_of_a_variable_that_does_not_exist_names_it(served):
    out = _run("log", served, "pm.vbat", "stateEstimate.q", "--duration", "1")
    assert out.returncode == 2 and "no log variable 'stateEstimate.q'" in out.stderr
    assert "stateEstimate.qw" in out.stderr                           # what it might have meant


def test_status_shows_the_fleet_of_a_running_station(tmp_path):
    """``groundstation status`` against a real-time ``sim`` (its API on ports of its own)."""
    ports = []
    for _ in range(2):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    cfg = tmp_path / "hover.toml"
    api = (f'\n[api]\ncommand_endpoint = "tcp://127.0.0.1:{ports[0]}"\n'
           f'publish_endpoint = "tcp://127.0.0.1:{ports[1]}"\n')
    cfg.write_text((REPO_ROOT / "configs" / "scenarios" / "hover.toml").read_text() + api)
    sim = subprocess.Popen([*CLI, "sim", "--config", str(cfg), "--duration", "6", "--no-rerun",
                            "--no-record"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           cwd=tmp_path)
    endpoint = f"tcp://127.0.0.1:{ports[0]}"
    try:
        first = _run("status", "--endpoint", endpoint, "--once", "--wait", "30")
        assert first.returncode == 0, first.stderr                      # waited for its first answer
        assert first.stdout.splitlines()[1].split()[:2] == ["drone", "state"]
        # a table per period (not a terminal): the last one, 2.5 s on, has the drone connected
        out = _run("status", "--endpoint", endpoint, "--duration", "2.5", "--period", "0.5")
        assert out.returncode == 0, out.stderr
        rows = [ln for ln in out.stdout.splitlines() if ln.startswith("cf1 ")]
        assert len(rows) >= 3
        state = rows[-1].split()[1]
        assert state in ("connected", "ready", "takeoff", "mission", "landing", "landed"), rows[-1]
        assert " up " in rows[-1] and rows[-1].rstrip().endswith("none")   # link up, no failsafe
    finally:
        sim.wait(60)
    gone = _run("status", "--endpoint", f"tcp://127.0.0.1:{ports[0]}", "--once", "--wait", "1")
    assert gone.returncode == 1 and "no answer from a station" in gone.stderr


def test_completion_script_knows_every_subcommand_and_parses_in_bash(tmp_path):
    out = _run("completion", "bash")
    assert out.returncode == 0
    script = tmp_path / "gs.bash"
    script.write_text(out.stdout)
    for word in ("sim", "replay", "radio", "param", "log", "status", "init", "--rerun", "spawn", "hover"):
        assert word in out.stdout
    check = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
    assert check.returncode == 0, check.stderr
    # completing "groundstation param g" offers get; "groundstation sim --rerun s" offers save, serve, spawn
    probe = (f'source {script}; COMP_WORDS=(groundstation param g); COMP_CWORD=2; _groundstation; '
             'echo "${COMPREPLY[@]}"; COMP_WORDS=(groundstation sim --rerun s); COMP_CWORD=3; '
             '_groundstation; echo "${COMPREPLY[@]}"')
    got = subprocess.run(["bash", "-c", probe], capture_output=True, text=True).stdout.splitlines()
    assert got[0].split() == ["get"] and sorted(got[1].split()) == ["save", "serve", "spawn"]
    probe = (f'source {script}; COMP_WORDS=(groundstation completion ""); COMP_CWORD=2; _groundstation; '
             'echo "${COMPREPLY[@]}"')
    words = subprocess.run(["bash", "-c", probe], capture_output=True, text=True).stdout.split()
    assert {"bash", "zsh"} <= set(words)


@pytest.mark.parametrize("endpoint", ["garbage", "tcp://127.0.0.1:99999", "tcp://:7770", "udp://127.0.0.1:7770"])
def test_status_with_a_bad_endpoint_is_a_one_line_error(endpoint):
    out = _run("status", "--endpoint", endpoint, "--once", "--wait", "1")
    assert out.returncode == 2 and f"--endpoint {endpoint!r}" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.parametrize(("uri", "needle"), [
    ("udp://127.0.0.1:99999", "a port in 1..65535"),
    ("radio://0/200/2M/E7E7E7E701", "channel '200': expected an integer 0..125"),
    ("notauri", "expected a cflib URI"),
])
def test_a_uri_cflib_cannot_open_is_refused_before_connecting(uri, needle):
    for args in (("param", "get", uri, "stabilizer.estimator"), ("log", uri, "pm.vbat")):
        out = _run(*args)
        assert out.returncode == 2 and needle in out.stderr and "Traceback" not in out.stderr, out.stderr
