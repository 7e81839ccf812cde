"""Flight logs (replay/): record a simulated flight to MCAP, replay it through the pipeline, and the
logs that are cut short, damaged or not ours."""

from __future__ import annotations

import contextlib
import csv
import errno
import io
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from repo_paths import REPO_ROOT

from groundstation.config.station_config import parse_config
from groundstation.core.pipeline_inputs import Tick
from groundstation.replay.flight_log import FlightLog, FlightLogError, read_flight_log
from groundstation.replay.recorder import FlightRecorder, attach, record_loop, run_info
from groundstation.replay.replayer import export_csv, info, replay
from groundstation.station.lockstep_sim import LockstepSimulation

ROOT = REPO_ROOT


def _config(response_lambda=(1.0, 1.0, 1.0)):
    return parse_config({
        "drones": [{"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0],
                    "trajectory": {"kind": "helix", "centre": [0.0, 0.0, 0.8], "radius_m": 0.2,
                                   "frequency_hz": 0.2, "duration_s": 4.0}}],
        "mission": {"takeoff_height_m": 0.8, "hover_before_s": 0.5},
        "planner": {"response_lambda": list(response_lambda)},
        "sim": {"duration_s": 20.0, "seed": 5},
    }, "<test>", name="log-test")


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """One recorded lockstep flight (take-off, helix, landing) and its summary."""
    path = tmp_path_factory.mktemp("log") / "flight.mcap"
    cfg = _config()
    sim = LockstepSimulation(cfg, "log-test")
    recorder = FlightRecorder(path, run_info(cfg, "lockstep", "log-test", sim.pipelines[0].thrust_map, 1.0))
    attach(recorder, sim.fleet)
    summary = sim.run()
    recorder.close()
    assert summary["drones"]["cf1"]["final_state"] == "landed"
    return path, summary, recorder


def test_a_recorded_flight_replays_to_identical_commands(flight):
    path, _, recorder = flight
    assert recorder.dropped == 0 and not recorder.failed
    log = read_flight_log(path)
    assert log.complete and not log.notes
    result = replay(log)
    assert result.compared == len(log.outputs("cf1")) == result.ticks > 1500
    assert result.mismatched_ticks == 0 and result.max_command_diff == 0.0
    s = result.summary()
    assert s["max_command_diff"] == 0 and s["messages"] == log.message_count and s["duration_s"] > 15.0
    flying = [m for m in log.outputs("cf1") if m["setpoint"] and m["setpoint"][3] > 0]
    assert len(flying) > 1000                       # it really flew


def test_retuned_response_gives_other_commands_and_says_how_far(flight):
    path, _, _ = flight
    log = read_flight_log(path)
    result = replay(log, _config(response_lambda=(2.0, 2.0, 2.0)))
    assert result.max_command_diff > 0.5            # degrees or thrust counts: a real change
    assert result.max_diff["thrust"] > 10 and result.max_diff["roll_deg"] > 0.01
    # side by side in Rerun: the recorded and the recomputed thrust differ where the report says
    from rrd_read import scalar_series

    from groundstation.replay.replayer import write_comparison_rrd

    rrd = path.with_name("compare.rrd")
    write_comparison_rrd(log, result, rrd)
    recorded = scalar_series(rrd, "/cf1/recorded/thrust")
    replayed = scalar_series(rrd, "/cf1/replayed/thrust")
    assert len(recorded) == len(replayed) > 1000
    assert abs(np.max(np.abs(recorded[:, 1] - replayed[:, 1])) - result.max_diff["thrust"]) < 1e-6


def test_the_log_is_valid_mcap_with_documented_schemas(flight):
    path, _, _ = flight
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        names = {s.name for s in summary.schemas.values()}
        count = sum(1 for _ in reader.iter_messages())
    assert count == summary.statistics.message_count > 3000
    assert {"groundstation.RunInfo.v1", "groundstation.PipelineInput.v1", "groundstation.TickOutput.v1",
            "foxglove.PoseInFrame"} <= names
    doc = (ROOT / "docs" / "FLIGHT_LOG.md").read_text()
    for name in names:
        assert name in doc, f"{name} is not documented in docs/FLIGHT_LOG.md"


def test_export_writes_one_csv_per_channel_with_the_recorded_values(flight, tmp_path):
    path, _, _ = flight
    log = read_flight_log(path)
    files = {f.name for f in export_csv(log, tmp_path)}
    assert {"cf1_setpoint.csv", "cf1_pose.csv", "inputs.csv", "events.csv", "run_info.csv"} <= files
    with open(tmp_path / "cf1_setpoint.csv") as f:
        rows = list(csv.DictReader(f))
    outputs = log.outputs("cf1")
    assert len(rows) == len(outputs)
    for row, m in zip(rows, outputs, strict=True):
        assert float(row["t"]) == m["t"]
        if m["setpoint"] is not None:
            assert int(row["setpoint[3]"]) == m["setpoint"][3]
            assert float(row["setpoint[0]"]) == m["setpoint"][0]
    with open(tmp_path / "cf1_pose.csv") as f:
        poses = list(csv.DictReader(f))
    assert "pose.position.z" in poses[0] and max(float(r["pose.position.z"]) for r in poses) > 0.7
    # every input with its log time, in the order written; no column that no row fills
    with open(tmp_path / "inputs.csv") as f:
        inputs = list(csv.DictReader(f))
    stamps = [int(r["log_time_ns"]) for r in inputs]
    assert len(inputs) == len(log.inputs) and min(stamps) > 0 and stamps == sorted(stamps)
    for name in files:
        with open(tmp_path / name) as f:
            table = list(csv.DictReader(f))
        empty = [c for c in table[0] if all(r[c] == "" for r in table)]
        assert empty == [], (name, empty)


def test_a_truncated_log_reads_and_replays_what_was_recovered(flight, tmp_path):
    path, _, _ = flight
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    log = read_flight_log(cut)
    full = read_flight_log(path)
    assert not log.complete and any("ends early" in n for n in log.notes)
    assert 0.3 * len(full.inputs) < len(log.inputs) < len(full.inputs)
    result = replay(log)
    assert result.compared > 500 and result.max_command_diff == 0.0


def _chunk_records(data: bytes) -> list[tuple[int, int]]:
    """(offset, length) of every Chunk record (opcode 0x06): the MCAP framing is magic, then
    records of opcode (1 byte) and length (uint64 LE) up to the footer."""
    out, off = [], 8
    while off + 9 <= len(data) - 8:
        op, length = data[off], int.from_bytes(data[off + 1:off + 9], "little")
        if op == 0x06:
            out.append((off + 9, length))
        off += 9 + length
    assert out, "no chunk records found"
    return out


def test_a_damaged_chunk_is_reported_with_the_part_before_it(flight, tmp_path):
    path, _, _ = flight
    data = bytearray(path.read_bytes())
    chunks = _chunk_records(bytes(data))
    start, length = chunks[len(chunks) // 2]             # a chunk in the middle of the flight
    middle = start + length // 2
    data[middle:middle + 64] = bytes(64)                # zeros over its compressed bytes
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    log = read_flight_log(bad)
    assert not log.complete and log.notes
    assert 0 < len(log.inputs) < len(read_flight_log(path).inputs)


def test_files_that_are_not_our_flight_logs_are_refused_by_name(tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("hello")
    with pytest.raises(FlightLogError, match="not an MCAP file"):
        read_flight_log(text)
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="someone else")
        sid = w.register_schema("std_msgs/String", "jsonschema", b"{}")
        cid = w.register_channel("/chatter", "json", sid)
        w.add_message(cid, 1, b'{"data": "hi"}', 1)
        w.finish()
    with pytest.raises(FlightLogError, match=r"not a ground-station flight log.*/chatter"):
        read_flight_log(other)


def _log_with(tmp_path, run_info_msg, topics=("/inputs",)) -> Path:
    p = tmp_path / "custom.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start(profile="groundstation", library="test")
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/run_info", "json", sid)
        w.add_message(cid, 1, json.dumps(run_info_msg).encode(), 1)
        for topic in topics:
            c = w.register_channel(topic, "json", sid)
            w.add_message(c, 2, b'{"seq": 0, "drone": "cf1", "kind": "tick", "t": 0.0}', 2)
        w.finish()
    return p


def test_a_newer_schema_version_and_a_missing_channel_are_named(flight, tmp_path):
    info = read_flight_log(flight[0]).run_info
    newer = _log_with(tmp_path, {**info, "schema_version": 99})
    with pytest.raises(FlightLogError, match="schema version 99 is newer"):
        read_flight_log(newer)
    no_inputs = _log_with(tmp_path, info, topics=("/cf1/setpoint",))
    with pytest.raises(FlightLogError, match="no /inputs channel"):
        read_flight_log(no_inputs)


@pytest.mark.realtime
def test_kill_9_of_a_running_sim_leaves_a_log_readable_to_within_a_second(tmp_path):
    log_path = tmp_path / "killed.mcap"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "groundstation", "sim", "--fast", "--scenario", "hover",
                             "--duration", "600", "--no-rerun", "--record", str(log_path)],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        # wait (bounded) until the flight is well under way: the log has grown past its first flushes
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and (not log_path.exists() or log_path.stat().st_size < 60_000):
            time.sleep(0.2)
        assert log_path.exists() and log_path.stat().st_size >= 60_000, "the sim never wrote its log"
        time.sleep(2.0)
        killed_ns = time.time_ns()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    log = read_flight_log(log_path)
    assert not log.complete
    lost_s = (killed_ns - log.last_log_ns) / 1e9
    assert lost_s <= 1.0, f"the log ends {lost_s:.2f} s before the kill"
    assert len(log.inputs) > 1000
    result = replay(log)
    assert result.compared > 300 and result.max_command_diff == 0.0


class _DiskThatFills(io.RawIOBase):
    """A file on a disk with ``room`` bytes left: then every write fails with ENOSPC, as a full
    disk's does (a full disk cannot be made here without privileges)."""

    def __init__(self, room: int) -> None:
        self.data = bytearray()
        self.room = room

    def writable(self) -> bool:
        return True

    def tell(self) -> int:
        return len(self.data)

    def write(self, b) -> int:
        if len(self.data) + len(b) > self.room:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.data += b
        return len(b)


def test_a_disk_that_fills_up_stops_the_log_with_a_warning_and_the_flight_goes_on(tmp_path, caplog):
    # a short hover (the whole log would be ~350 kB): the disk is full after its first 40 kB, in
    # the take-off, and the flight goes on to its landing
    cfg = parse_config({
        "drones": [{"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0],
                    "trajectory": {"kind": "hover", "duration_s": 1.0}}],
        "mission": {"takeoff_height_m": 0.4, "hover_before_s": 0.2},
        "sim": {"duration_s": 10.0, "seed": 5},
    }, "<test>", name="log-test")
    sim = LockstepSimulation(cfg, "log-test")
    disk = _DiskThatFills(room=40_000)
    recorder = FlightRecorder(tmp_path / "full.mcap", run_info(cfg, "lockstep", "log-test",
                                                              sim.pipelines[0].thrust_map, 1.0),
                              stream=disk, flush_period_s=0.05)
    attach(recorder, sim.fleet)
    summary = sim.run()
    recorder.close()
    assert summary["drones"]["cf1"]["final_state"] == "landed"      # the flight went on
    assert summary["drones"]["cf1"]["tick_errors"] == 0
    assert "No space left" in recorder.failed
    assert any("flight recorder stopped" in r.message for r in caplog.records)
    # what reached the disk before it filled is a readable, recovered log
    (tmp_path / "full.mcap").write_bytes(bytes(disk.data))
    log = read_flight_log(tmp_path / "full.mcap")
    assert not log.complete and len(log.inputs) > 100


class _StalledDisk(io.BytesIO):
    """A disk that takes writes only once ``go`` is set: the writer thread stalls in its first
    write after the start, as on a disk that hangs, while the loop keeps queueing."""

    def __init__(self) -> None:
        super().__init__()
        self.go = threading.Event()
        self.started = False

    def write(self, b) -> int:
        if self.started:
            self.go.wait(10.0)
        return super().write(b)


def test_a_flood_of_raw_natnet_datagrams_queues_at_most_its_byte_budget(tmp_path, monkeypatch):
    """A local process may send the station 64 KiB datagrams as fast as it likes (NatNet has no
    authentication); the recorder's queue was bounded in items only: 200 000 of them is 13 GB."""
    from groundstation.replay import recorder as rec

    monkeypatch.setattr(rec, "RAW_QUEUE_BYTES", 1_000_000)
    disk = _StalledDisk()
    recorder = FlightRecorder(tmp_path / "flood.mcap", {"note": "test"}, stream=disk)
    disk.started = True
    try:
        datagram = bytes(60_000)
        for _ in range(200):                      # 12 MB offered; bounded in count
            recorder.natnet_datagram(datagram, 0.0, "data")
        assert recorder._raw_queued <= 1_000_000
        assert recorder.dropped >= 200 - 1_000_000 // 60_000
        recorder.input("cf1", Tick(0.0))          # other messages still go in
    finally:
        disk.go.set()
        recorder.close()
    assert recorder._raw_queued == 0 and recorder.written > 0


# A real-time flight over loopback replays to identical commands: tests/e2e/test_sim_realtime.py
# (test_a_real_time_flight_replays_to_identical_commands), on the real-time flight it shares with
# the session's and NatNet's tests.


# ----------------------------------------------------------------------------- damaged framing

@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A 2 s lockstep flight recorded in many small chunks (a flush every 20 ms of wall time)."""
    path = tmp_path_factory.mktemp("tiny") / "tiny.mcap"
    cfg = parse_config({
        "drones": [{"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0],
                    "trajectory": {"kind": "hover", "duration_s": 0.5}}],
        "mission": {"takeoff_height_m": 0.3, "hover_before_s": 0.2},
        "sim": {"duration_s": 2.0, "seed": 5},
    }, "<test>", name="tiny")
    sim = LockstepSimulation(cfg, "tiny")
    recorder = FlightRecorder(path, run_info(cfg, "lockstep", "tiny", sim.pipelines[0].thrust_map, 1.0),
                              flush_period_s=0.02)
    attach(recorder, sim.fleet)
    sim.run()
    recorder.close()
    log = read_flight_log(path)
    assert log.complete and len(log.inputs) > 300 and len(_chunk_records(path.read_bytes())) >= 4
    return path


class _HangError(Exception):
    pass


@contextlib.contextmanager
def _bounded(seconds: float):
    """Fail a call that runs this long (a hang), without judging its speed: the bound is 100x the
    slowest case seen on a loaded machine."""
    def on_alarm(signum, frame):
        raise _HangError(f"still reading after {seconds} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _read_damaged(data: bytes, path: Path) -> FlightLog | None:
    """``data`` read as a flight log: the log, or None for the reader's own FlightLogError; anything
    else (MemoryError, an exception of the mcap or zstd libraries, a hang) fails the test."""
    path.write_bytes(data)
    with _bounded(20.0):
        try:
            log = read_flight_log(path)
        except FlightLogError:
            return None
        info(log)                                   # replay --info on what was recovered
    return log


def test_a_flipped_bit_in_a_length_field_is_damage_not_a_memory_error(tiny, tmp_path):
    """The chunk's record length, its compressed-data length and its uncompressed size: a high bit
    flipped in any of them (a petabyte asked for) is read as damage at that chunk, with the part
    before it recovered and said so."""
    data = tiny.read_bytes()
    full = read_flight_log(tiny)
    body, _ = _chunk_records(data)[2]               # the third chunk's body
    # body: start time 8, end time 8, uncompressed size 8, crc 4, compression (4 + "zstd"), data length 8
    fields = {"data length": body + 36, "record length": body - 8, "uncompressed size": body + 16}
    for name, offset in fields.items():
        for bit in (62, 50, 45, 33):
            bad = bytearray(data)
            bad[offset + bit // 8] ^= 1 << (bit % 8)
            log = _read_damaged(bytes(bad), tmp_path / "flip.mcap")
            assert log is not None and not log.complete, (name, bit)
            assert 0 < log.message_count < full.message_count, (name, bit)
            (note,) = log.notes
            assert f"damaged at byte {body - 9} of {len(data)}" in note and "were recovered" in note, note


def test_bit_flips_and_cuts_never_crash_or_hang_the_reader(tiny, tmp_path):
    """Bounded, seeded fuzz: every bit of the length fields of one chunk, then single bits flipped
    at random offsets (most in record headers, where the lengths are) and cuts at random lengths.
    Each gives a log (read up to the damage) or the reader's own FlightLogError; a few of those
    logs are also exported and replayed."""
    data = tiny.read_bytes()
    full = read_flight_log(tiny)
    rng = random.Random(17)
    body, _ = _chunk_records(data)[1]
    cases = [(body + 36 + byte, bit) for byte in reversed(range(8)) for bit in range(8)]   # data length
    cases += [(body - 8 + byte, bit) for byte in reversed(range(8)) for bit in range(8)]   # record length
    heads = [off - 9 for off, _ in _chunk_records(data)]
    for _ in range(120):
        offset = rng.choice(heads) + rng.randrange(60) if rng.random() < 0.6 else rng.randrange(len(data))
        cases.append((min(offset, len(data) - 1), rng.randrange(8)))
    cuts = [rng.randrange(len(data)) for _ in range(40)]
    outcomes = {"read": 0, "refused": 0, "replayed": 0}
    for k, (offset, bit) in enumerate(cases):
        bad = bytearray(data)
        bad[offset] ^= 1 << bit
        log = _read_damaged(bytes(bad), tmp_path / "flip.mcap")
        outcomes["read" if log else "refused"] += 1
        if log is not None:
            assert log.message_count <= full.message_count
            if not log.complete:
                # the recovery note; a flipped sequence number also adds a gap note after it
                assert any("were recovered" in n for n in log.notes), log.notes
            # the first three damaged logs with inputs, and every 40th case after (which cases give
            # one depends on the chunks, and those on the machine's speed: flushes are timed)
            if log.inputs and not log.complete and (outcomes["replayed"] < 3 or k % 40 == 0):
                with _bounded(60.0):
                    export_csv(log, tmp_path / f"csv{k}")
                    replay(log)
                outcomes["replayed"] += 1
    for cut in cuts:
        log = _read_damaged(data[:cut], tmp_path / "cut.mcap")
        outcomes["read" if log else "refused"] += 1
        assert log is None or (not log.complete and len(log.inputs) <= len(full.inputs))
    assert outcomes["read"] > 100 and outcomes["replayed"] >= 3, outcomes   # most damage leaves a log


def test_a_malformed_input_in_a_log_is_a_clear_replay_error(tiny, tmp_path, capsys):
    """A log whose framing is sound but whose inputs the recorder could not have written (a pose
    without a position): named with its sequence number, exit 2, no traceback."""
    from groundstation.cli.replay_command import run_replay

    info_msg = read_flight_log(tiny).run_info
    path = tmp_path / "odd.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="groundstation", library="test")
        sid = w.register_schema("x", "jsonschema", b"{}")
        run, inputs = w.register_channel("/run_info", "json", sid), w.register_channel("/inputs", "json", sid)
        w.add_message(run, 1, json.dumps(info_msg).encode(), 1)
        w.add_message(inputs, 2, b'{"seq": 0, "drone": "cf1", "kind": "tick", "t": 0.0}', 2)
        w.add_message(inputs, 3, b'{"seq": 1, "drone": "cf1", "kind": "pose", "t": 0.01}', 3)
        w.add_message(inputs, 4, b'[1, 2]', 4)
        w.finish()
    assert run_replay(str(path)) == 2
    err = capsys.readouterr().err
    assert "input #1 (pose for cf1) cannot be replayed: KeyError" in err
    assert "a message that is not a JSON object was skipped" in err


def test_export_file_names_stay_in_the_directory_and_never_collide(tmp_path):
    messages = {"/cf1/setpoint": [(1, b'{"a": 1}')], "/cf1_setpoint": [(2, b'{"a": 2}')],
                "/../../escape": [(3, b'{"a": 3}')], "/a:b*c?": [(4, b'{"a": 4}')]}
    log = FlightLog(tmp_path / "x.mcap", {"config": {}}, [], messages, {}, True)
    out = tmp_path / "csv"
    files = export_csv(log, out)
    assert len(files) == len(messages) + 2 and len({f.name for f in files}) == len(files)
    assert all(f.parent == out for f in files) and sorted(os.listdir(tmp_path)) == ["csv"]
    values = sorted(next(csv.DictReader(f.read_text().splitlines()))["a"] for f in files
                    if f.name not in ("inputs.csv", "run_info.csv"))
    assert values == ["1", "2", "3", "4"]           # every channel kept, none written over another


def test_the_api_requests_of_a_flight_are_recorded_and_replay_to_identical_commands(tmp_path):
    """A goto, an obstacle and a set_trajectory through the API's handler, during a recorded
    lockstep flight: they reach the pipeline through the fleet shell's one entry, so the log has
    them where the pipeline got them, and the replay flies them again (a recorded set_trajectory
    could not be read back: its unread keys were refused)."""
    from groundstation.api.station_commands import StationCommands

    cfg = parse_config({
        "drones": [{"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0],
                    "trajectory": {"kind": "hover", "duration_s": 0.5}}],
        "mission": {"takeoff_height_m": 0.4, "hover_before_s": 0.2},
        "sim": {"duration_s": 5.5, "seed": 5},
    }, "<test>", name="api-log")
    sim = LockstepSimulation(cfg, "api-log")
    commands = StationCommands(sim.fleet)
    replies: dict[str, dict] = {}

    def observe(step) -> None:
        if step.outputs[0].state.value != "mission":
            return
        if "goto" not in replies:
            replies["goto"] = commands({"cmd": "goto", "drone": "cf1", "position": [0.3, 0.2, 0.5]})
            replies["obstacle"] = commands({"cmd": "add_obstacle", "name": "box", "centre": [-1.0, -1.0, 1.0],
                                            "half_axes": [0.2, 0.2, 0.3]})
        elif step.t > 3.5 and "trajectory" not in replies:
            replies["trajectory"] = commands({"cmd": "set_trajectory", "drone": "cf1", "trajectory": {
                "kind": "helix", "centre": [0.3, 0.2, 0.6], "radius_m": 0.1, "frequency_hz": 0.2,
                "duration_s": 1.0}})

    sim.observer = observe
    recorder = record_loop(tmp_path / "api.mcap", cfg, "lockstep", "api-log", sim.fleet, 1.0)
    sim.run()
    recorder.close()
    assert set(replies) == {"goto", "obstacle", "trajectory"}
    log = read_flight_log(tmp_path / "api.mcap")
    kinds = [m["kind"] for m in log.inputs]
    assert kinds.count("goto") == kinds.count("trajectory") == kinds.count("obstacles") == 1
    result = replay(log)
    assert result.compared == 550 and result.mismatched_ticks == 0 and result.max_command_diff == 0.0


def test_a_fleet_mixing_firmware_builds_replays_each_drone_on_its_own_map(tmp_path):
    """Each drone's thrust map is recorded and replayed (one map for all made the second drone's
    replayed commands those of the other build)."""
    cfg = parse_config({
        "drones": [{"name": "cf1", "uri": "sim://cf1", "start": [-0.5, 0.0, 0.0],
                    "trajectory": {"kind": "hover", "duration_s": 0.5}},
                   {"name": "cf2", "uri": "sim://cf2", "start": [0.5, 0.0, 0.0], "firmware": "uncompensated",
                    "trajectory": {"kind": "hover", "duration_s": 0.5}}],
        "mission": {"takeoff_height_m": 0.3, "hover_before_s": 0.2},
        "sim": {"duration_s": 2.0, "seed": 5},
    }, "<test>", name="builds")
    sim = LockstepSimulation(cfg, "builds")
    maps = [p.thrust_map.to_dict() for p in sim.pipelines]
    assert maps[0] != maps[1]
    recorder = record_loop(tmp_path / "builds.mcap", cfg, "lockstep", "builds", sim.fleet, 1.0)
    sim.run()
    recorder.close()
    log = read_flight_log(tmp_path / "builds.mcap")
    assert log.run_info["thrust_maps"] == {"cf1": maps[0], "cf2": maps[1]}
    result = replay(log)
    assert result.compared > 300 and result.mismatched_ticks == 0 and result.max_command_diff == 0.0
