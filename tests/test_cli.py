"""The groundstation command line: help, honest not-built stubs, bench JSON, clear errors."""

import json
import subprocess
import sys

import pytest

from groundstation.cli import main


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "groundstation", *args], capture_output=True,
                          text=True, timeout=120, check=False)


def test_help_lists_every_subcommand():
    out = run_cli("--help")
    assert out.returncode == 0
    for name in ("sim", "fly", "replay", "keygen", "bench", "physics-demo", "serve-sim", "mocap-monitor"):
        assert name in out.stdout


def test_replay_of_a_file_that_is_not_a_log_is_a_clear_error(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_text("not mcap")
    out = run_cli("replay", str(bad))
    assert out.returncode == 2 and "not an MCAP file" in out.stderr and "Traceback" not in out.stderr


def test_unknown_subcommand_is_a_clear_error_without_traceback():
    out = run_cli("takeoff")
    assert out.returncode == 2
    assert "invalid choice: 'takeoff'" in out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.parametrize("value", ["-0.001", "0", "nan", "inf", "fast"])
def test_bad_step_size_names_the_value(value):
    out = run_cli("bench", "sim", "--step", value)
    assert out.returncode == 2
    assert repr(value) in out.stderr
    assert "Traceback" not in out.stderr


def test_too_coarse_step_is_reported_by_the_physics_not_a_traceback():
    out = run_cli("physics-demo", "--step", "0.05")
    assert out.returncode == 2
    assert "0.05 s is too coarse" in out.stderr and "Traceback" not in out.stderr


def test_bench_sim_prints_and_writes_real_time_factors(tmp_path):
    path = tmp_path / "out" / "bench.json"
    out = run_cli("bench", "sim", "--drones", "1,3", "--seconds", "0.2", "--json", str(path))
    assert out.returncode == 0, out.stderr
    assert "real-time factor" in out.stdout
    report = json.loads(path.read_text())
    rtf = report["real_time_factor"]
    assert set(rtf) == {"1", "3"}
    assert all(v > 0.0 for v in rtf.values())  # a measurement, not a target: never fails on speed
    assert report["step_s"] == 0.001 and report["machine"]["cores"] >= 1


def test_bench_sim_rejects_bad_drone_counts():
    out = run_cli("bench", "sim", "--drones", "0,10")
    assert out.returncode == 2 and "between 1 and 1000" in out.stderr


def test_physics_demo_prints_a_summary():
    out = run_cli("physics-demo")
    assert out.returncode == 0, out.stderr
    assert "hover 10 s" in out.stdout and "static thrust vs Bitcraze" in out.stdout


def test_serve_sim_serves_cflib_and_stops_after_its_duration():
    import contextlib
    import queue
    import socket
    import threading
    import time

    from drivers.crazyradio.link import CrazyflieLink, LinkConfig

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    # a duration long enough for cflib to connect on a loaded machine; the server is waited for by
    # its "Ctrl-C to stop." line, not by sleeping
    proc = subprocess.Popen([sys.executable, "-m", "groundstation", "serve-sim", "--drones", "2",
                             "--base-port", str(port), "--duration", "8", "--status-period", "1",
                             "--natnet-port", str(port + 5)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: queue.Queue[str] = queue.Queue()
    reader = threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True)
    reader.start()
    seen: list[str] = []
    try:
        deadline = time.monotonic() + 60.0
        while not any("Ctrl-C to stop" in line for line in seen):
            assert time.monotonic() < deadline and proc.poll() is None, "serve-sim did not start"
            with contextlib.suppress(queue.Empty):
                seen.append(lines.get(timeout=0.5))
        link = CrazyflieLink(f"udp://127.0.0.1:{port + 1}", LinkConfig(cache_dir=""))
        link.connect()
        assert link.get_param("stabilizer.controller") == "1"
        link.close()
        proc.wait(timeout=60)
        err = proc.stderr.read()
    finally:
        proc.kill()
    reader.join(timeout=10)                           # stdout is at EOF: the reader has it all
    while not lines.empty():
        seen.append(lines.get())
    out = "".join(seen)
    assert proc.returncode == 0, err
    assert f"udp://127.0.0.1:{port}" in out and f"udp://127.0.0.1:{port + 1}" in out
    assert "cf2" in out and "stopped after" in out


def test_serve_sim_rejects_bad_values():
    out = run_cli("serve-sim", "--loss", "1.5")
    assert out.returncode == 2 and "fraction in [0, 1)" in out.stderr
    out = run_cli("serve-sim", "--drones", "11", "--duration", "0.1")
    assert out.returncode == 2 and "1 to 10 drones" in out.stderr


def test_mocap_monitor_json_lines_against_the_simulated_motive():
    import json as _json

    from drivers.optitrack_natnet.sim_motive import MotiveBody, MotiveConfig, SimulatedMotive

    body = MotiveBody(3, "cf3", (1.0, 2.0, 0.5), (1.0, 0.0, 0.0, 0.0))
    with SimulatedMotive(lambda: [body], MotiveConfig(command_port=0, data_port=0)) as motive:
        out = run_cli("mocap-monitor", "--port", str(motive.command_port), "--duration", "1.2",
                      "--json")
    assert out.returncode == 0, out.stderr
    lines = [_json.loads(line) for line in out.stdout.splitlines() if line.strip()]
    assert len(lines) >= 2
    last = lines[-1]
    assert set(last) >= {"t", "bodies", "malformed"}
    (b,) = last["bodies"]
    assert b["name"] == "cf3" and b["id"] == 3 and b["tracking_valid"]
    assert b["position"] == pytest.approx([1.0, 2.0, 0.5], abs=0.002)  # Z-up world frame
    # Rates and latencies are wall-clock figures: bounds loose enough for a loaded CI machine.
    assert len(b["quaternion_wxyz"]) == 4 and b["rate_hz"] > 50
    assert 0 < b["latency_ms"] < 500 and last["malformed"] == 0


def test_mocap_monitor_without_a_server_fails_clearly():
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    out = run_cli("mocap-monitor", "--port", str(port), "--duration", "1")
    assert out.returncode == 1 and "no serverinfo reply" in out.stderr and "Traceback" not in out.stderr


def test_sim_fast_writes_the_summary_json(tmp_path, capsys):
    out = tmp_path / "summary.json"
    code = main(["sim", "--fast", "--scenario", "hover", "--drones", "2", "--duration", "3",
                 "--no-rerun", "--summary-json", str(out)])
    assert code == 0
    summary = json.loads(out.read_text())
    assert summary["scenario"] == "hover" and summary["mode"] == "lockstep"
    assert set(summary["drones"]) == {"cf1", "cf2"} and summary["duration_s"] == 3.0
    assert summary["drones"]["cf1"]["final_state"] in ("takeoff", "mission")   # 3 s: still climbing
    assert "hover (lockstep" in capsys.readouterr().out                        # the table was printed


def test_sim_with_an_unknown_scenario_names_the_shipped_ones(capsys):
    assert main(["sim", "--fast", "--scenario", "loop-the-loop"]) == 2
    err = capsys.readouterr().err
    assert "no scenario named 'loop-the-loop'" in err and "swap4" in err and "helix" in err
