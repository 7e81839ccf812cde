"""The flight log opens in other tools (Foxglove, ``rerun mcap convert``): every channel declares its
message encoding and schema, and every message on a Foxglove well-known channel is what Foxglove
publishes for that schema.

The reference is Foxglove's own published JSON schemas (``test_foxglove_published_schemas.json`` beside
this file: copied from github.com/foxglove/foxglove-sdk, schemas/jsonschema/, at the commit it names,
descriptions left out), never the recorder's schema table (replay/log_schema.py), so that a message or
a schema the recorder gets wrong fails here. The MCAP is read back with the ``mcap`` library."""

from __future__ import annotations

import io
import json
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from groundstation.config.station_config import load_config, parse_config
from groundstation.core.pipeline_inputs import ObstacleUpdate, Tick
from groundstation.planning.scene.obstacles import Ellipsoid
from groundstation.replay.flight_log import read_flight_log
from groundstation.replay.log_schema import natnet_datagram_bytes
from groundstation.replay.recorder import FlightRecorder, attach, run_info
from groundstation.station.lockstep_sim import LockstepSimulation

PUBLISHED_FILE = Path(__file__).with_name("test_foxglove_published_schemas.json")
PUBLISHED: dict[str, dict] = json.loads(PUBLISHED_FILE.read_text())["schemas"]
FOXGLOVE_IN_THE_LOG = {"foxglove.PoseInFrame", "foxglove.FrameTransform", "foxglove.SceneUpdate",
                       "foxglove.Log"}
SCENARIO = Path(__file__).resolve().parents[2] / "configs" / "scenarios" / "obstacle.toml"
NATNET_DATAGRAM_DESCRIPTOR = bytes.fromhex(
    "0a680a2667726f756e6473746174696f6e2f76312f6e61746e65745f646174616772616d2e70726f746f121067726f75"
    "6e6473746174696f6e2e763122240a0e4e61744e6574446174616772616d12120a046461746118012001280c52046461"
    "7461620670726f746f33")
"""``syntax = "proto3"; package groundstation.v1; message NatNetDatagram { bytes data = 1; }`` as a
FileDescriptorSet, made with the protobuf package (7.37: ``descriptor_pb2.FileDescriptorSet``, the
field ``data`` number 1, optional, TYPE_BYTES, json_name "data"; ``SerializeToString``): what the
log's ``/natnet/raw`` schema must be."""


def _messages(path: Path) -> tuple[list[tuple], dict]:
    """Every message as (schema, channel, message), and the summary, read with the mcap library."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        return list(reader.iter_messages()), summary


def _record(path: Path, cfg, scenario: str) -> FlightRecorder:
    sim = LockstepSimulation(cfg, scenario)
    recorder = FlightRecorder(path, run_info(cfg, "lockstep", scenario, sim.pipelines[0].thrust_map, 1.0))
    attach(recorder, sim.fleet)
    summary = sim.run()
    recorder.close()
    assert summary["drones"]["cf1"]["final_state"] == "landed"
    assert recorder.dropped == 0 and not recorder.failed
    return recorder


@pytest.fixture(scope="module")
def obstacle_flight(tmp_path_factory):
    """The obstacle scenario (configs/scenarios/obstacle.toml: one ellipsoid, the MPC planning round
    it), flown in lockstep and recorded."""
    path = tmp_path_factory.mktemp("foxglove") / "obstacle.mcap"
    cfg = load_config(SCENARIO)
    _record(path, cfg, "obstacle")
    return path, cfg


def _check_foxglove_messages(records) -> dict[str, int]:
    """Validate every message whose schema is a foxglove.* one against Foxglove's published schema;
    the count per schema."""
    validators = {name: jsonschema.Draft202012Validator(schema) for name, schema in PUBLISHED.items()}
    counts: dict[str, int] = {}
    problems: list[str] = []
    for schema, channel, message in records:
        if schema is None or not schema.name.startswith("foxglove."):
            continue
        assert schema.name in validators, f"{channel.topic}: {schema.name} is not one of the published copies"
        assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
        counts[schema.name] = counts.get(schema.name, 0) + 1
        for error in validators[schema.name].iter_errors(json.loads(message.data)):
            if len(problems) < 10:
                where = list(error.absolute_path)
                problems.append(f"{channel.topic} ({schema.name}) at {where}: {error.message}")
    assert not problems, "\n".join(problems)
    return counts


def _check_channels(summary) -> None:
    """Every channel has a message encoding and a schema (the MCAP spec requires the encoding)."""
    assert summary.channels
    for channel in summary.channels.values():
        assert channel.message_encoding, f"{channel.topic} has no message encoding"
        assert channel.schema_id != 0, f"{channel.topic} has no schema"
        schema = summary.schemas[channel.schema_id]
        assert schema.name and schema.encoding and schema.data, f"{channel.topic}: schema {schema}"


def test_every_foxglove_message_is_what_foxglove_publishes(obstacle_flight):
    path, _ = obstacle_flight
    records, summary = _messages(path)
    counts = _check_foxglove_messages(records)
    assert set(counts) == FOXGLOVE_IN_THE_LOG, counts
    topics = {c.topic: c for c in summary.channels.values()}
    assert counts["foxglove.FrameTransform"] == counts["foxglove.PoseInFrame"] > 1000   # one per pose
    assert {"/tf", "/scene", "/log", "/cf1/plan", "/cf1/pose"} <= set(topics)


def test_every_channel_declares_its_encoding_and_schema(obstacle_flight):
    path, _ = obstacle_flight
    _, summary = _messages(path)
    _check_channels(summary)


def test_the_schemas_in_the_log_are_foxglove_s_published_ones(obstacle_flight):
    path, _ = obstacle_flight
    _, summary = _messages(path)
    found = {s.name: s for s in summary.schemas.values() if s.name.startswith("foxglove.")}
    assert set(found) == FOXGLOVE_IN_THE_LOG
    for name, schema in found.items():
        assert json.loads(schema.data) == PUBLISHED[name], f"{name} differs from Foxglove's published schema"


def _entities(records, topic: str) -> list[dict]:
    return [e for _, c, m in records if c.topic == topic for e in json.loads(m.data)["entities"]]


def test_the_scene_holds_the_geofence_the_obstacles_and_the_plans(obstacle_flight):
    path, cfg = obstacle_flight
    records, _ = _messages(path)
    scene = {e["id"]: e for e in _entities(records, "/scene")}
    lo, hi = cfg.safety.geofence_lower, cfg.safety.geofence_upper
    (box,) = scene["geofence"]["cubes"]
    assert [box["size"][k] for k in "xyz"] == pytest.approx([b - a for a, b in zip(lo, hi, strict=True)])
    assert [box["pose"]["position"][k] for k in "xyz"] == pytest.approx([(a + b) / 2 for a, b in zip(lo, hi,
                                                                                                   strict=True)])
    assert len(scene["geofence"]["lines"][0]["points"]) == 24                    # the 12 edges
    spheres = scene["obstacles"]["spheres"]
    assert len(spheres) == len(cfg.obstacles) == 1
    for sphere, e in zip(spheres, cfg.obstacles, strict=True):
        assert [sphere["pose"]["position"][k] for k in "xyz"] == pytest.approx(list(e.centre))
        assert [sphere["size"][k] for k in "xyz"] == pytest.approx([2 * a for a in e.half_axes])
    assert all(e["frame_id"] == "world" for e in scene.values())
    # each plan applied: a line strip through the predicted positions (H_p + 1 of them)
    plans = _entities(records, "/cf1/plan")
    log = read_flight_log(path)
    applied = [p for p in log.plans("cf1") if p is not None]
    assert len(plans) == len(applied) > 10
    for entity in plans:
        (line,) = entity["lines"]
        assert entity["id"] == "cf1/plan" and line["type"] == 0 and len(line["points"]) == 21
    # the plans go round the obstacle: some predicted point is beside it, none inside it
    centre, axes = cfg.obstacles[0].centre, cfg.obstacles[0].half_axes
    closest = min(sum(((p[k] - c) / a) ** 2 for k, c, a in zip("xyz", centre, axes, strict=True))
                  for entity in plans for p in entity["lines"][0]["points"])
    assert 1.0 < closest < 4.0


def test_the_transforms_are_the_poses_and_the_log_lines_the_events(obstacle_flight):
    path, _ = obstacle_flight
    records, _ = _messages(path)
    poses = [json.loads(m.data) for _, c, m in records if c.topic == "/cf1/pose"]
    transforms = [json.loads(m.data) for _, c, m in records if c.topic == "/tf"]
    assert len(transforms) == len(poses)
    for tf, pose in zip(transforms, poses, strict=True):
        assert tf["parent_frame_id"] == "world" and tf["child_frame_id"] == "cf1"
        assert tf["translation"] == pose["pose"]["position"] and tf["rotation"] == pose["pose"]["orientation"]
        assert tf["timestamp"] == pose["timestamp"]
    events = [json.loads(m.data) for _, c, m in records if c.topic == "/events"]
    lines = [json.loads(m.data) for _, c, m in records if c.topic == "/log"]
    assert len(lines) == len(events) >= 4
    for line, ev in zip(lines, events, strict=True):
        assert line["name"] == ev["drone"] and f"{ev['from']} → {ev['to']}" in line["message"]
        assert line["level"] == (3 if ev["failsafe"] else 2)
        assert line["timestamp"]["sec"] + line["timestamp"]["nsec"] * 1e-9 == pytest.approx(ev["t"], abs=1e-6)


def _bare_recorder(path: Path, obstacles=()) -> FlightRecorder:
    cfg = parse_config({
        "drones": [{"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0]}],
        "obstacles": [{"centre": list(c), "half_axes": list(a)} for c, a in obstacles],
    }, "<test>", name="bare")
    sim = LockstepSimulation(cfg, "bare")
    return FlightRecorder(path, run_info(cfg, "lockstep", "bare", sim.pipelines[0].thrust_map, 1.0))


def test_an_obstacle_update_rewrites_the_scene_once(tmp_path):
    path = tmp_path / "update.mcap"
    recorder = _bare_recorder(path, obstacles=[((1.0, 1.0, 1.0), (0.2, 0.2, 0.3))])
    moved = ObstacleUpdate((Ellipsoid((0.5, -0.5, 1.0), (0.1, 0.2, 0.3)),
                            Ellipsoid((-1.0, 0.0, 1.0), (0.2, 0.2, 0.2))))
    recorder.input("cf1", moved)
    recorder.input("cf2", moved)               # the same update for another drone: no second scene
    recorder.close()
    records, summary = _messages(path)
    _check_channels(summary)
    _check_foxglove_messages(records)
    scenes = [json.loads(m.data) for _, c, m in records if c.topic == "/scene"]
    assert len(scenes) == 2
    assert {e["id"] for e in scenes[0]["entities"]} == {"geofence", "obstacles"}
    (update,) = scenes[1]["entities"]
    assert update["id"] == "obstacles"
    sizes = [s["size"][k] for s in update["spheres"] for k in "xyz"]
    assert sizes == pytest.approx([0.2, 0.4, 0.6, 0.4, 0.4, 0.4])


def test_raw_natnet_datagrams_are_protobuf_bytes_and_come_back_as_received(tmp_path):
    path = tmp_path / "raw.mcap"
    recorder = _bare_recorder(path)
    datagrams = [b"\x07\x00\x04\x00abcd", bytes(range(256)) * 200, b"\x00"]
    for k, d in enumerate(datagrams):
        recorder.natnet_datagram(d, 1.0 + k, "data")
    recorder.close()
    records, summary = _messages(path)
    _check_channels(summary)
    raw = [(s, c, m) for s, c, m in records if c.topic == "/natnet/raw"]
    assert len(raw) == len(datagrams)
    for (schema, channel, message), d in zip(raw, datagrams, strict=True):
        assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf"
        assert schema.name == "groundstation.v1.NatNetDatagram" and schema.data == NATNET_DATAGRAM_DESCRIPTOR
        assert natnet_datagram_bytes(channel.message_encoding, message.data) == d
        assert len(message.data) - len(d) <= 4               # a tag and a length: no more than that
    assert [m.publish_time for _, _, m in raw] == [1_000_000_000, 2_000_000_000, 3_000_000_000]
    # and this package's reader counts them (a log with inputs: the reader needs them)
    recorder = _bare_recorder(tmp_path / "raw2.mcap")
    recorder.input("cf1", Tick(0.0))
    recorder.natnet_datagram(datagrams[0], 0.0, "data")
    recorder.close()
    stats = read_flight_log(tmp_path / "raw2.mcap").channels["/natnet/raw"]
    assert stats.messages == 1 and stats.schema == "groundstation.v1.NatNetDatagram"


def test_an_older_log_s_raw_datagrams_without_encoding_still_read(tmp_path):
    """Logs written before /natnet/raw had an encoding: message_encoding "" and no schema."""
    buf = io.BytesIO()
    w = Writer(buf)
    w.start(profile="groundstation")
    sid = w.register_schema("groundstation.RunInfo.v1", "jsonschema", b"{}")
    info = w.register_channel("/run_info", "json", sid)
    inputs = w.register_channel("/inputs", "json", w.register_schema("groundstation.PipelineInput.v1",
                                                                     "jsonschema", b"{}"))
    raw = w.register_channel("/natnet/raw", "", 0)
    w.add_message(info, 1, json.dumps({"schema_version": 1, "mode": "realtime", "config": {},
                                       "thrust_map": {}}).encode(), 1)
    w.add_message(inputs, 2, json.dumps({"seq": 0, "drone": "cf1", "kind": "tick", "t": 0.0}).encode(), 2)
    w.add_message(raw, 3, b"\x07\x00\x00\x00", 3)
    w.finish()
    path = tmp_path / "old.mcap"
    path.write_bytes(buf.getvalue())
    log = read_flight_log(path)
    stats = log.channels["/natnet/raw"]
    assert log.complete and stats.messages == 1 and stats.schema == ""
    records, _ = _messages(path)
    (raw_message,) = [(c, m) for _, c, m in records if c.topic == "/natnet/raw"]
    assert natnet_datagram_bytes(raw_message[0].message_encoding, raw_message[1].data) == b"\x07\x00\x00\x00"


@pytest.mark.realtime
def test_a_real_time_log_is_valid_in_the_same_way(tmp_path):
    """A short real-time flight (the simulated back end over loopback: NatNet and cflib links): the
    same checks, and every raw datagram, decoded from the log, is a whole NatNet packet (its header's
    size is the rest of it). Whether the machine kept real time does not matter to these checks."""
    from groundstation.station.sim_backend import run_realtime_sim

    cfg = parse_config({
        "mission": {"takeoff_height_m": 0.4, "takeoff_speed_mps": 0.6, "landing_speed_mps": 0.5,
                    "hover_before_s": 0.3},
        "drones": [{"name": "cf1", "uri": "udp://127.0.0.1:19850", "start": [0.0, 0.0, 0.0],
                    "trajectory": {"kind": "hover", "position": [0.0, 0.0, 0.4], "duration_s": 2.0}}],
        "api": {"command_endpoint": "tcp://127.0.0.1:*", "publish_endpoint": "tcp://127.0.0.1:*"},
    }, "<test>", name="realtime")
    path = tmp_path / "rt.mcap"
    recorders: list[FlightRecorder] = []

    def hook(station):
        info = run_info(cfg, "realtime", "realtime", station.pipelines[0].thrust_map, 1.0)
        recorders.append(FlightRecorder(path, info))
        attach(recorders[0], station.fleet)

    try:
        run_realtime_sim(cfg, "realtime", 4.0, station_hook=hook)
    finally:
        for r in recorders:
            r.close()
    records, summary = _messages(path)
    _check_channels(summary)
    counts = _check_foxglove_messages(records)
    assert counts["foxglove.FrameTransform"] == counts["foxglove.PoseInFrame"] > 100
    raw = [natnet_datagram_bytes(c.message_encoding, m.data)
           for _, c, m in records if c.topic == "/natnet/raw"]
    assert len(raw) >= counts["foxglove.PoseInFrame"]
    assert all(len(d) >= 4 and int.from_bytes(d[2:4], "little") == len(d) - 4 for d in raw)
