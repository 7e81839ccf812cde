"""The groundstation command line: help, honest not-built stubs, bench JSON, clear errors; output
paths checked before anything runs, a summary that survives a failed write, `| head`, keygen."""

import argparse
import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from groundstation.cli.main import build_parser, main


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
    path = tmp_path / "bench.json"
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


@pytest.mark.realtime
def test_bench_reconnect_closes_the_port_and_the_link_comes_back_before_the_motor_cut(tmp_path):
    path = tmp_path / "reconnect.json"
    out = run_cli("bench", "reconnect", "--closures", "2", "--close-ms", "100", "--json", str(path))
    assert out.returncode == 0, out.stderr
    assert "reconnected after the port opens" in out.stdout
    report = json.loads(path.read_text())
    assert report["failed"] == 0 and len(report["rows"]) == 2
    for row in report["rows"]:
        assert row["detect_ms"] is not None and row["back_ms"] is not None
        # the firmware really went without setpoints for the closure, and got them back in time
        assert 100 <= row["setpoint_age_max_ms"] < 2000, row


def test_bench_reconnect_rejects_bad_arguments():
    out = run_cli("bench", "reconnect", "--closures", "0")
    assert out.returncode == 2 and "closures must be within 1..100" in out.stderr
    out = run_cli("bench", "reconnect", "--close-ms", "5000")
    assert out.returncode == 2 and "close_ms must be within 20..1900" in out.stderr


def test_physics_demo_prints_a_summary():
    out = run_cli("physics-demo")
    assert out.returncode == 0, out.stderr
    assert "hover 10 s" in out.stdout and "static thrust vs Bitcraze" in out.stdout


@pytest.mark.realtime
def test_serve_sim_serves_cflib_and_stops_after_its_duration():
    import contextlib
    import queue
    import socket
    import threading
    import time

    from groundstation.drivers.crazyradio.link import CrazyflieLink, LinkConfig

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


@pytest.mark.realtime
def test_mocap_monitor_json_lines_against_the_simulated_motive():
    import json as _json

    from groundstation.drivers.optitrack_natnet.sim.motive import MotiveBody, MotiveConfig, SimulatedMotive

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
                 "--no-rerun", "--no-record", "--summary-json", str(out)])   # no log left in runs/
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


# ----------------------------------------------------------------------------- output paths

def _subcommands(parser: argparse.ArgumentParser, prefix: tuple = ()):
    """(argv prefix, parser) of every leaf subcommand."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield prefix, parser
        return
    for name, sub in subs[0].choices.items():
        yield from _subcommands(sub, (*prefix, name))


def _path_arguments():
    """Every PATH or DIR argument of every subcommand: (argv prefix, flag or None, metavar, dest)."""
    out = []
    for prefix, p in _subcommands(build_parser()):
        for a in p._actions:
            if a.metavar in ("PATH", "DIR"):
                out.append((prefix, a.option_strings[0] if a.option_strings else None, a.metavar, a.dest))
    return out


def _argv(prefix: tuple, flag: str | None, value: str, tmp: Path) -> list[str]:
    """A command line that would run (and, unchecked, fly or connect) with ``flag value``."""
    base = {"sim": ["--fast", "--scenario", "hover", "--duration", "1", "--no-rerun", "--no-record"],
            "fly": ["--config", str(tmp / "lab.toml")], "check": ["--config", str(tmp / "lab.toml")],
            "replay": [str(tmp / "flight.mcap")],
            "log": ["udp://127.0.0.1:9", "pm.vbat", "--rerun", "save"]}.get(prefix[0], [])
    if prefix[0] == "sim" and flag in ("--rrd", "--record"):
        base = [b for b in base if b not in ("--no-rerun", "--no-record")]
    return [*prefix, *base, *([flag, value] if flag else [value])]


def test_every_output_path_on_the_command_line_is_checked_before_anything_runs(tmp_path, capsys):
    """Every PATH and DIR argument of every subcommand (found in the parser, so that a new flag is
    covered): a directory where a file is expected (or a file where a directory is), a missing
    directory, a file in the way, an existing flight log: one line naming the flag, status 2,
    before anything runs (nothing is written, nothing flies or connects: the run would be long)."""
    found = _path_arguments()
    assert len(found) >= 20
    a_file = tmp_path / "a_file"
    a_file.write_text("someone's file")
    for prefix, flag, metavar, dest in found:
        kind = "dir" if metavar == "DIR" else "log" if dest in ("record", "log") else "file"
        bad = {  # value: what the one-line error must say
            str(tmp_path / "missing" / "x"): "does not exist",
            str(a_file / "x"): "is a file, not a directory",
        }
        if kind == "dir":
            bad[str(a_file)] = "is a file: expected a directory"
        else:
            bad[str(tmp_path)] = "is a directory: expected a file name"
        if kind == "log":
            bad[str(a_file)] = "never overwritten"
        for value, says in bad.items():
            code = main(_argv(prefix, flag, value, tmp_path))
            err = capsys.readouterr().err
            assert code == 2, (prefix, flag, value, err)
            assert err.count("\n") == 1 and f"{flag or metavar} {value}: " in err and says in err, err
    assert a_file.read_text() == "someone's file" and sorted(os.listdir(tmp_path)) == ["a_file"]
    # and the checker knows every one of them, with the kind the errors above showed
    for prefix, p in _subcommands(build_parser()):
        checked = {flag for flag, _, _ in p.get_default("output_paths") or ()}
        assert checked == {flag or metavar for pre, flag, metavar, _ in found if pre == prefix}, prefix


def test_an_output_that_names_an_input_or_another_output_is_refused(tiny_log, tmp_path, capsys):
    before = tiny_log.read_bytes()
    assert main(["replay", str(tiny_log), "--summary-json", str(tiny_log)]) == 2
    assert "is the LOG.mcap input" in capsys.readouterr().err
    assert tiny_log.read_bytes() == before                        # the flight log is untouched
    assert main(["sim", "--fast", "--scenario", "hover", "--duration", "1", "--record", f"{tmp_path}/./x",
                 "--summary-json", str(tmp_path / "x"), "--no-rerun"]) == 2
    assert "names the same path" in capsys.readouterr().err and not (tmp_path / "x").exists()


@pytest.fixture(scope="module")
def tiny_log(tmp_path_factory):
    """A 2 s lockstep flight's log, written by the command itself."""
    path = tmp_path_factory.mktemp("cli_log") / "flight.mcap"
    assert main(["sim", "--fast", "--scenario", "hover", "--duration", "2", "--no-rerun",
                 "--record", str(path)]) == 0
    return path


def test_the_summary_survives_outputs_that_fail_after_the_flight(tmp_path, monkeypatch, capsys):
    """The directory of --summary-json and --rrd exists when checked and is gone (a file in its place,
    which no user, root included, can write into) when the flight ends: the table is printed, each
    failure is one line, the summary JSON goes to stderr, the exit status is 1."""
    from groundstation.station.lockstep_sim import LockstepSimulation

    out = tmp_path / "out"
    out.mkdir()
    real_run = LockstepSimulation.run

    def run_then_lose_the_directory(self, *args, **kwargs):
        summary = real_run(self, *args, **kwargs)
        shutil.rmtree(out)
        out.write_text("not a directory any more")
        return summary

    monkeypatch.setattr(LockstepSimulation, "run", run_then_lose_the_directory)
    code = main(["sim", "--fast", "--scenario", "hover", "--duration", "2", "--no-record",
                 "--rrd", str(out / "run.rrd"), "--summary-json", str(out / "summary.json")])
    captured = capsys.readouterr()
    assert code == 1
    assert "hover (lockstep" in captured.out and "cf1" in captured.out        # the table came first
    lines = captured.err.strip().splitlines()
    assert any(f"the Rerun recording {out / 'run.rrd'} was not written" in line for line in lines)
    refusal = f"--summary-json {out / 'summary.json'}: cannot write"
    refused = [i for i, line in enumerate(lines) if refusal in line]
    assert refused, captured.err
    summary = json.loads(lines[refused[0] + 1])                             # nothing was lost
    assert summary["scenario"] == "hover" and summary["duration_s"] == 2.0 and "cf1" in summary["drones"]
    assert "Traceback" not in captured.err


def test_replay_export_never_replaces_a_file(tiny_log, tmp_path, capsys):
    a_file = tmp_path / "notes.txt"
    a_file.write_text("mine")
    assert main(["replay", str(tiny_log), "--export", str(a_file)]) == 2
    assert "is a file: expected a directory" in capsys.readouterr().err and a_file.read_text() == "mine"
    full = tmp_path / "csv"
    full.mkdir()
    (full / "cf1_pose.csv").write_text("mine")
    assert main(["replay", str(tiny_log), "--export", str(full)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already holds cf1_pose.csv" in err and "nothing was written" in err
    assert os.listdir(full) == ["cf1_pose.csv"] and (full / "cf1_pose.csv").read_text() == "mine"
    fresh = tmp_path / "fresh"
    assert main(["replay", str(tiny_log), "--export", str(fresh)]) == 0
    assert (fresh / "cf1_pose.csv").read_text().startswith("log_time_ns,")
    assert main(["replay", str(tiny_log), "--export", str(fresh)]) == 2     # again: refused, not clobbered
    assert "already holds" in capsys.readouterr().err


@pytest.mark.realtime
def test_a_closed_pipe_ends_the_command_quietly(tmp_path):
    """`groundstation mocap-monitor --json | head -1`: a real pipe whose reader goes away."""
    from groundstation.drivers.optitrack_natnet.sim.motive import MotiveBody, MotiveConfig, SimulatedMotive

    body = MotiveBody(1, "cf1", (0.0, 0.0, 0.5), (1.0, 0.0, 0.0, 0.0))
    with SimulatedMotive(lambda: [body], MotiveConfig(command_port=0, data_port=0)) as motive:
        proc = subprocess.Popen([sys.executable, "-m", "groundstation", "mocap-monitor", "--port",
                                 str(motive.command_port), "--json", "--duration", "60"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            first = proc.stdout.readline()
            proc.stdout.close()                                           # head has what it wanted
            code = proc.wait(timeout=60)
            err = proc.stderr.read().decode()
        finally:
            if proc.poll() is None:
                proc.kill()
    assert json.loads(first)["bodies"]
    assert code == 1, err
    assert "Traceback" not in err and "BrokenPipe" not in err and "Exception ignored" not in err, err


def _lab_config(tmp_path: Path, faults: str) -> Path:
    """A lab configuration whose drone and Motive addresses answer nothing (closed loopback ports)."""
    path = tmp_path / "lab.toml"
    path.write_text(f"""
[mocap]
server = "127.0.0.1"
command_port = 9
[[drones]]
name = "cf1"
uri = "udp://127.0.0.1:9"
rigid_body = "cf1"
start = [0.0, 0.0, 0.0]
trajectory = {{ kind = "hover", duration_s = 5.0 }}
{faults}
""")
    return path


def test_fly_and_check_refuse_simulated_faults_before_connecting(tmp_path, monkeypatch, capsys):
    import groundstation.cli.preflight_check as preflight
    import groundstation.station.realtime_service as realtime

    def connected(*args, **kwargs):
        raise AssertionError("it tried to connect")

    monkeypatch.setattr(preflight, "run_checks", connected)
    monkeypatch.setattr(realtime, "run_fly", connected)
    lab = _lab_config(tmp_path, """
[[sim.faults]]
kind = "land"
start_s = 5.0
[[sim.faults]]
kind = "emergency_stop"
start_s = 8.5
drone = "cf1"
""")
    for command in ("fly", "check"):
        assert main([command, "--config", str(lab)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1, err
        assert "land at 5 s (every drone)" in err and "emergency_stop at 8.5 s (cf1)" in err, err
        assert "remove the [[sim.faults]] tables from the lab's configuration" in err
    # without the faults, fly gets as far as the check (which is where it would connect)
    with pytest.raises(AssertionError, match="tried to connect"):
        main(["fly", "--config", str(_lab_config(tmp_path, ""))])


def test_keygen_refuses_to_overwrite_keys_without_force(tmp_path, capsys):
    keys = tmp_path / "keys"
    assert main(["keygen", str(keys)]) == 0
    secret = (keys / "server.key_secret").read_bytes()
    assert main(["keygen", str(keys)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{keys / 'server.key'} and 4 more key file(s) exist already" in err
    assert "--force" in err and (keys / "server.key_secret").read_bytes() == secret
    assert main(["keygen", str(keys), "--force"]) == 0
    assert (keys / "server.key_secret").read_bytes() != secret
    assert stat.S_IMODE((keys / "server.key_secret").stat().st_mode) == 0o600


def test_rerun_mode_flag_saves_the_live_view_and_contradictions_are_refused(tmp_path):
    rrd = tmp_path / "view.rrd"
    out = run_cli("sim", "--fast", "--scenario", "hover", "--duration", "2", "--rerun", "save", "--rrd",
                  str(rrd), "--no-record")
    assert out.returncode == 0, out.stderr
    assert rrd.is_file() and rrd.stat().st_size > 10_000
    bad = run_cli("sim", "--fast", "--no-rerun", "--rerun", "spawn")
    assert bad.returncode == 2 and "--no-rerun and --rerun spawn contradict" in bad.stderr
    unknown = run_cli("sim", "--fast", "--rerun", "browser")
    assert unknown.returncode == 2 and "invalid choice: 'browser'" in unknown.stderr


def test_replay_rerun_save_needs_a_path(tmp_path):
    out = run_cli("replay", str(tmp_path / "x.mcap"), "--rerun", "save")
    assert out.returncode == 2 and "--rerun save needs --rrd PATH" in out.stderr
