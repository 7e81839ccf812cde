"""Process faults of a real-time session (issue 17, defects 4, 6 and 9): a back end killed mid-flight
ends the run with its failsafes and a report of what died; a station killed with ``kill -9`` takes
its children with it; ``fly`` never carries out a simulation's schedule.

The two kill tests run a small station script (the real ``run_realtime_sim``: planner worker,
simulated back end, cflib over UDP, NatNet) in its own interpreter, so that the kill is a real one
and a hang is a failed wait, not a hung suite. Every wait is bounded; every process started is
killed in the end, whatever happened."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

STATION = '''
import json, multiprocessing, sys
from groundstation.config.station_config import parse_config
from groundstation.station.sim_backend import run_realtime_sim

def main(out):
    cfg = parse_config({
        "mission": {"takeoff_height_m": 0.5, "hover_before_s": 0.2},
        "drones": [{"name": "cf1", "uri": "udp://127.0.0.1:19850", "start": [0.0, 0.0, 0.0],
                    "trajectory": {"kind": "hover", "duration_s": 30.0}}],
        "sim": {"duration_s": 30.0}, "api": {"enabled": False},
    }, "<test>", name="process-faults")
    said = []

    def hook(station):
        # the children by their multiprocessing names, and the station's own account of them
        children = {p.name: p.pid for p in multiprocessing.active_children()}
        print(json.dumps({"children": children, "processes": getattr(station, "processes", {})}),
              flush=True)

    def observer(step):
        if not said and step.t > 1.0 and any(o.state.value in ("takeoff", "mission") for o in step.outputs):
            said.append(step.t)
            print(json.dumps({"airborne": step.t}), flush=True)

    summary = run_realtime_sim(cfg, "process-faults", 30.0, observer=observer, station_hook=hook)
    from groundstation.station.run_summary import format_table
    summary["table"] = format_table(summary)
    with open(out, "w") as f:
        json.dump(summary, f)

if __name__ == "__main__":
    main(sys.argv[1])
'''
START_TIMEOUT_S = 90.0
"""Planner worker, calibration hover, back end and links on a loaded 2-core machine."""


def _children_of(pid: int) -> set[int]:
    """Every descendant of ``pid``, from /proc (no psutil)."""
    parents: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            parents[int(entry)] = int(stat.rsplit(")", 1)[1].split()[1])
    found, frontier = set(), {pid}
    while frontier:
        frontier = {c for c, p in parents.items() if p in frontier} - found
        found |= frontier
    return found


def _alive(pid: int) -> bool:
    """Running (a zombie, dead but not yet reaped by whoever adopted it, counts as gone)."""
    try:
        os.kill(pid, 0)
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (ProcessLookupError, FileNotFoundError):
        return False
    except PermissionError:
        return True
    return state not in ("Z", "X")


def _read_line(proc: subprocess.Popen, key: str, timeout_s: float) -> dict:
    """The station's next JSON line holding ``key`` (bounded)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], max(0.0, deadline - time.monotonic()))
        if not ready:
            break
        line = proc.stdout.readline()
        if not line:
            raise AssertionError(f"the station exited (code {proc.wait(5)}) before it said {key!r}")
        if line.startswith("{") and key in (got := json.loads(line)):
            return got
    raise AssertionError(f"the station did not say {key!r} within {timeout_s:.0f} s")


def _station(tmp_path):
    script = tmp_path / "station.py"
    script.write_text(STATION)
    out = tmp_path / "summary.json"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, str(script), str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=tmp_path, env=env)
    return proc, out


def _kill_all(proc: subprocess.Popen, pids) -> None:
    for pid in [proc.pid, *pids]:
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)
    proc.stdout.close()
    proc.stderr.close()
    proc.wait(10)


def test_a_back_end_killed_mid_flight_ends_the_run_with_its_failsafes_and_names_what_died(tmp_path):
    proc, out = _station(tmp_path)
    children: dict = {}
    try:
        started = _read_line(proc, "children", START_TIMEOUT_S)
        children = started["children"]
        backend = children["simulated-back-end"]
        airborne = _read_line(proc, "airborne", START_TIMEOUT_S)["airborne"]
        os.kill(backend, signal.SIGKILL)
        # the old station ran out its 30 s, then hung for ever in multiprocessing.Event.set()
        try:
            proc.wait(60.0)
        except subprocess.TimeoutExpired:
            pytest.fail("the station did not return after its back end was killed (60 s)")
        assert proc.returncode == 0, proc.stderr.read()[-3000:]
        summary = json.loads(out.read_text())
    finally:
        _kill_all(proc, children.values())
    ended = summary["ended_by"]
    assert ended["what"] == "backend" and ended["t"] >= airborne
    assert f"process {backend}" in ended["reason"] and "SIGKILL" in ended["reason"]
    error = summary["backend"]["error"]
    assert "SIGKILL" in error and f"t = {ended['t']:.2f} s" in error
    # ended early, after a grace (past the firmware's 2 s motor lock), not at the session's 30 s
    # (duration_s counts from the loop's start, the events' t from the station's, before connecting)
    assert ended["t"] < summary["duration_s"] < 30.0
    # the drone's failsafe: its radio link lost when the back end died
    d = summary["drones"]["cf1"]
    assert d["failsafes"][0] == "link_lost" and d["final_state"] == "link_lost"
    lost = next(e for e in summary["events"] if e["failsafe"] == "link_lost")
    assert airborne <= lost["t"] <= ended["t"] + 0.5
    assert "SESSION ENDED EARLY" in summary["table"] and "SIGKILL" in summary["table"]
    # the station's own account of its children (the hook's view)
    assert started["processes"]["simulated back end"] == backend
    assert started["processes"]["planner worker"] == children["planner-worker"]


def test_a_station_killed_with_kill_9_leaves_no_child_running(tmp_path):
    proc, _ = _station(tmp_path)
    descendants: set[int] = set()
    try:
        children = _read_line(proc, "children", START_TIMEOUT_S)["children"]
        _read_line(proc, "airborne", START_TIMEOUT_S)         # mid-flight: every child busy
        descendants = _children_of(proc.pid)
        # the simulated back end, the planner worker (and multiprocessing's resource tracker)
        assert {children["simulated-back-end"], children["planner-worker"]} <= descendants
        os.kill(proc.pid, signal.SIGKILL)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and any(_alive(pid) for pid in descendants):
            time.sleep(0.05)
        left = {pid: Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")[:120]
                for pid in descendants if _alive(pid)}
        assert not left, f"still running 10 s after the station was killed: {left}"
    finally:
        _kill_all(proc, descendants)


def test_fly_builds_a_station_on_which_no_scheduled_sim_fault_acts():
    from groundstation.config.station_config import parse_config
    from groundstation.station.realtime_service import run_fly

    cfg = parse_config({
        "drones": [{"name": "cf1", "uri": "radio://0/80/2M/E7E7E7E7E7", "start": [0.0, 0.0, 0.0]}],
        "sim": {"faults": [{"kind": "emergency_stop", "start_s": 0.0},
                           {"kind": "land", "start_s": 1.0, "drone": "cf1"}]},
        "station": {"planner_process": False}, "api": {"enabled": False},
    }, "<test>", name="lab")
    assert len(cfg.sim.faults) == 2
    seen = {}

    class BuiltError(Exception):
        pass

    def hook(station):
        seen["station"] = station
        raise BuiltError          # stop before anything connects to a radio

    with pytest.raises(BuiltError):
        run_fly(cfg, "lab", 10.0, station_hook=hook)
    station = seen["station"]
    requests = []
    for p in station.pipelines:
        p.handle = lambda msg, name=p.name: requests.append((name, msg.command))
    for t in (0.0, 1.0, 5.0, 100.0):
        station.operator.apply(t)
    assert requests == [] and station.config.sim.faults == ()
    station.interrupt()      # the operator's Ctrl-C still reaches every drone
    station.operator.apply(100.0)
    assert requests == [("cf1", "land")]


def _watch_until(watch, seconds, link_up, last_pose_t, flying, dt=0.01, t0=0.0):
    """Tick the watch every ``dt`` from ``t0`` for ``seconds``; the run time it said "end", or None.
    ``last_pose_t``: a function of t (the newest pose's time)."""
    for k in range(round(seconds / dt) + 1):
        t = t0 + k * dt
        if watch.update(t, link_up, last_pose_t(t), flying):
            return t
    return None


def test_the_lab_session_ends_when_every_radio_link_or_motive_is_gone_never_over_a_flying_drone():
    from groundstation.station.realtime_service import MOCAP_SILENT_END_S, RADIO_SILENT_END_S, SessionWatch

    fresh = lambda t: t            # noqa: E731  (Motive streaming)
    # every link down at t = 0 (a radio unplugged): the session ends 5 s later, naming the radio
    w = SessionWatch(["cf1", "cf2"])
    end = _watch_until(w, 10.0, [False, False], fresh, [False, False])
    assert end == pytest.approx(RADIO_SILENT_END_S) and w.cause.what == "radio"
    assert "cf1 at t = 0.00 s" in w.cause.reason and "cf2" in w.cause.reason
    # one drone's link alone down: the other still flies, nothing ends
    w = SessionWatch(["cf1", "cf2"])
    assert _watch_until(w, 30.0, [False, True], fresh, [False, True]) is None and w.cause is None
    # Motive silent from t = 2 s: nothing ends while a drone descends blind; then 5 s after the last pose
    w = SessionWatch(["cf1"])
    assert _watch_until(w, 8.0, [True], lambda t: min(t, 2.0), [True]) is None
    end = _watch_until(w, 10.0, [True], lambda t: 2.0, [False], t0=8.0)
    assert end == pytest.approx(8.0) and w.cause.what == "mocap" and "since t = 2.00 s" in w.cause.reason
    w = SessionWatch(["cf1"])
    end = _watch_until(w, 10.0, [True], lambda t: min(t, 2.0), [False])
    assert end == pytest.approx(2.0 + MOCAP_SILENT_END_S)
    # the radio and Motive gone together (a dead network): both named
    w = SessionWatch(["cf1"])
    end = _watch_until(w, 10.0, [False], lambda t: 0.5, [False], t0=1.0)
    assert end == pytest.approx(0.5 + MOCAP_SILENT_END_S) and w.cause.what == "radio+mocap"
    assert "no drone's radio link" in w.cause.reason and "Motive silent" in w.cause.reason
    # a dead back end: the grace, then the end, with its own reason
    w = SessionWatch(["cf1"])
    w.dead(1.0, "backend", "the simulated back end (process 1) was killed by SIGKILL")
    end = _watch_until(w, 10.0, [False], lambda t: min(t, 1.0), [False], t0=1.0)
    assert end == pytest.approx(1.0 + w.dead_grace_s) and w.cause.what == "backend"
