"""The flight log's channels and their JSON schemas (version 1), shared by the recorder and the reader.

Every channel but ``/natnet/raw`` is JSON (``message_encoding = "json"``) with a ``jsonschema``
schema whose name carries the version (``groundstation.PipelineInput.v1``). Beside them, in Foxglove's
well-known JSON schemas (so that Foxglove shows them without any set-up): the poses
(``foxglove.PoseInFrame``), the drones as transforms (``foxglove.FrameTransform``), the geofence,
obstacles and MPC plans (``foxglove.SceneUpdate``) and the flight-state events (``foxglove.Log``).
``/natnet/raw`` is protobuf (the datagram as a ``bytes`` field). docs/FLIGHT_LOG.md describes each
field. A reader refuses a log whose ``/run_info`` says a newer ``schema_version``.

Times: ``t`` fields are the pipeline's clock [s] (the station's monotonic clock from the start of
the run, or the lockstep's virtual time) and are what a replay uses; an MCAP message's
``log_time`` is the wall clock (Unix ns) when the recorder got it, which is what tells how much of
a flight a killed writer left.
"""

from __future__ import annotations

import json

SCHEMA_VERSION = 1
PROFILE = "groundstation"

RUN_INFO = "/run_info"
INPUTS = "/inputs"
EVENTS = "/events"
LOOP = "/loop"
RECORDER = "/recorder"
NATNET_RAW = "/natnet/raw"
"""Raw NatNet datagrams (real time only), one message each: protobuf ``groundstation.v1.NatNetDatagram``
(:data:`NATNET_DATAGRAM_DESCRIPTOR`, its one field ``bytes data = 1`` the datagram as received);
``publish_time`` is the receive time on the pipeline clock [ns], ``log_time`` the wall clock. Logs
written before this have message_encoding "" and no schema: the message is the datagram itself."""
TRANSFORMS = "/tf"
"""``foxglove.FrameTransform``: world -> each drone's body frame (``child_frame_id`` the drone's name),
one per mocap pose the pipeline got."""
SCENE = "/scene"
"""``foxglove.SceneUpdate``: the geofence box and the obstacles (ellipsoids), at the start and again
on each obstacle update."""
LOG = "/log"
"""``foxglove.Log``: the flight-state transitions of ``/events`` as log lines (failsafes as warnings)."""


def setpoint_topic(drone: str) -> str:
    return f"/{drone}/setpoint"


def pose_topic(drone: str) -> str:
    return f"/{drone}/pose"


def plan_topic(drone: str) -> str:
    """``foxglove.SceneUpdate``: each MPC plan applied, its predicted path as a line strip."""
    return f"/{drone}/plan"


# ---------------------------------------------------------------- Foxglove's well-known schemas
# Foxglove's published JSON schemas, field for field (names, types, ``required``, bounds, enum values;
# the descriptions left out): https://github.com/foxglove/foxglove-sdk/tree/main/schemas/jsonschema
# (PoseInFrame.json, FrameTransform.json, SceneUpdate.json, Log.json, as of foxglove-sdk commit
# ca8a1ced73b2737d03e2e3f282b57359a1a4cb72). Foxglove knows these messages by the schema name;
# tests/replay/test_foxglove_log.py checks both these schemas and every message written in them
# against a copy of the published files. Times are {sec, nsec}: the pipeline clock, as ``t``.


def _fg_object(title: str | None, properties: dict, required: bool = True) -> dict:
    out: dict = {"type": "object"}
    if title:
        out = {"title": title, **out}
    out["properties"] = properties
    if required:
        out["required"] = list(properties)
    return out


def _fg_time(title: str = "time") -> dict:
    # time: sec >= 0; duration: sec signed. Neither lists its members as required.
    sec = {"type": "integer", "minimum": 0} if title == "time" else {"type": "integer"}
    return {"type": "object", "title": title,
            "properties": {"sec": sec, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}


def _fg_numbers(title: str, keys: str) -> dict:
    return _fg_object(title, {k: {"type": "number"} for k in keys})


def _fg_enum(title: str, values: list[str]) -> dict:
    return {"title": title, "oneOf": [{"title": v, "const": i} for i, v in enumerate(values)]}


def _fg_array(items: dict) -> dict:
    return {"type": "array", "items": items}


def _fg_pose() -> dict:
    return _fg_object("foxglove.Pose", {"position": _fg_numbers("foxglove.Vector3", "xyz"),
                                        "orientation": _fg_numbers("foxglove.Quaternion", "xyzw")})


def _fg_color() -> dict:
    return _fg_numbers("foxglove.Color", "rgba")


def _fg_number() -> dict:
    return {"type": "number"}


def _fg_boolean() -> dict:
    return {"type": "boolean"}


def _fg_string() -> dict:
    return {"type": "string"}


def _fg_indices() -> dict:
    return _fg_array({"type": "integer", "minimum": 0})


def _fg_scene_entity() -> dict:
    def sized(title: str) -> dict:
        return _fg_object(title, {"pose": _fg_pose(), "size": _fg_numbers("foxglove.Vector3", "xyz"),
                                  "color": _fg_color()})

    return _fg_object("foxglove.SceneEntity", {
        "timestamp": _fg_time(),
        "frame_id": _fg_string(),
        "id": _fg_string(),
        "lifetime": _fg_time("duration"),
        "frame_locked": _fg_boolean(),
        "metadata": _fg_array(_fg_object("foxglove.KeyValuePair",
                                         {"key": _fg_string(), "value": _fg_string()})),
        "arrows": _fg_array(_fg_object("foxglove.ArrowPrimitive", {
            "pose": _fg_pose(), "shaft_length": _fg_number(), "shaft_diameter": _fg_number(),
            "head_length": _fg_number(), "head_diameter": _fg_number(), "color": _fg_color()})),
        "cubes": _fg_array(sized("foxglove.CubePrimitive")),
        "spheres": _fg_array(sized("foxglove.SpherePrimitive")),
        "cylinders": _fg_array(_fg_object("foxglove.CylinderPrimitive", {
            "pose": _fg_pose(), "size": _fg_numbers("foxglove.Vector3", "xyz"), "bottom_scale": _fg_number(),
            "top_scale": _fg_number(), "color": _fg_color()})),
        "lines": _fg_array(_fg_object("foxglove.LinePrimitive", {
            "type": _fg_enum("foxglove.LineType", ["LINE_STRIP", "LINE_LOOP", "LINE_LIST"]),
            "pose": _fg_pose(), "thickness": _fg_number(), "scale_invariant": _fg_boolean(),
            "points": _fg_array(_fg_numbers("foxglove.Point3", "xyz")), "color": _fg_color(),
            "colors": _fg_array(_fg_color()), "indices": _fg_indices()})),
        "triangles": _fg_array(_fg_object("foxglove.TriangleListPrimitive", {
            "pose": _fg_pose(), "points": _fg_array(_fg_numbers("foxglove.Point3", "xyz")),
            "color": _fg_color(), "colors": _fg_array(_fg_color()), "indices": _fg_indices()})),
        "texts": _fg_array(_fg_object("foxglove.TextPrimitive", {
            "pose": _fg_pose(), "billboard": _fg_boolean(), "font_size": _fg_number(),
            "scale_invariant": _fg_boolean(), "color": _fg_color(), "text": _fg_string()})),
        "models": _fg_array(_fg_object("foxglove.ModelPrimitive", {
            "pose": _fg_pose(), "scale": _fg_numbers("foxglove.Vector3", "xyz"), "color": _fg_color(),
            "override_color": _fg_boolean(), "url": _fg_string(), "media_type": _fg_string(),
            "data": {"type": "string", "contentEncoding": "base64"}})),
    })


_FOXGLOVE: dict[str, dict] = {
    "foxglove.PoseInFrame": _fg_object("foxglove.PoseInFrame", {
        "timestamp": _fg_time(), "frame_id": _fg_string(), "pose": _fg_pose()}),
    "foxglove.FrameTransform": _fg_object("foxglove.FrameTransform", {
        "timestamp": _fg_time(), "parent_frame_id": _fg_string(), "child_frame_id": _fg_string(),
        "translation": _fg_numbers("foxglove.Vector3", "xyz"),
        "rotation": _fg_numbers("foxglove.Quaternion", "xyzw")}),
    "foxglove.SceneUpdate": _fg_object("foxglove.SceneUpdate", {
        "deletions": _fg_array(_fg_object("foxglove.SceneEntityDeletion", {
            "timestamp": _fg_time(),
            "type": _fg_enum("foxglove.SceneEntityDeletionType", ["MATCHING_ID", "ALL"]),
            "id": _fg_string()})),
        "entities": _fg_array(_fg_scene_entity())}),
    "foxglove.Log": _fg_object("foxglove.Log", {
        "timestamp": _fg_time(),
        "level": _fg_enum("foxglove.LogLevel", ["UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"]),
        "message": _fg_string(), "name": _fg_string(), "file": _fg_string(),
        "line": {"type": "integer", "minimum": 0}}),
}
FOXGLOVE_SCHEMAS = tuple(_FOXGLOVE)
"""The Foxglove well-known schemas the log uses (all JSON)."""


_VEC3 = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
_QUAT = {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4}

SCHEMAS: dict[str, dict] = {
    "groundstation.RunInfo.v1": {
        "title": "groundstation.RunInfo.v1",
        "description": "Once, first: what flew and with what software.",
        "type": "object",
        "required": ["schema_version", "package_version", "mode", "scenario", "config", "thrust_map"],
        "properties": {
            "schema_version": {"type": "integer"},
            "package_version": {"type": "string"},
            "cflib_version": {"type": ["string", "null"]},
            "natnet_version": {"type": ["string", "null"], "description": "as configured or negotiated"},
            "firmware_protocol": {"type": ["integer", "null"]},
            "mode": {"type": "string", "enum": ["lockstep", "realtime", "fly"]},
            "scenario": {"type": "string"},
            "started_utc": {"type": "string"},
            "planner_time_limit_s": {"type": "number"},
            "config": {"type": "object", "description": "groundstation.config.station_config.config_to_data"},
            "thrust_map": {"type": "object", "description":
                           "groundstation.control.vehicle.thrust_map to_dict (the first drone's)"},
            "thrust_maps": {"type": "object", "description": "each drone's thrust map by name",
                            "additionalProperties": {"type": "object"}},
        },
    },
    "groundstation.PipelineInput.v1": {
        "title": "groundstation.PipelineInput.v1",
        "description": "Every input a drone's pipeline got, in the order it got them (all drones on "
                       "one channel): what a replay feeds back.",
        "type": "object",
        "required": ["seq", "drone", "kind"],
        "properties": {
            "seq": {"type": "integer", "description": "0, 1, 2, ... over the whole log"},
            "drone": {"type": "string"},
            "kind": {"type": "string",
                     "enum": ["pose", "telemetry", "link", "request", "goto", "trajectory", "obstacles",
                              "tick"]},
            "t": {"type": "number", "description": "pose, telemetry, tick: pipeline clock [s]"},
            "position": {**_VEC3, "description": "pose: world, z up [m]"},
            "quaternion": {**_QUAT, "description": "pose: [w, x, y, z] body to world"},
            "battery_v": {"type": "number"},
            "gyro_rad_s": {**_VEC3, "description": "telemetry with an IMU sample: body rate [rad/s], "
                                                   "body frame x forward, y left, z up (absent in logs "
                                                   "before issue 19 and in battery-only samples)"},
            "accel_mps2": {**_VEC3, "description": "telemetry with an IMU sample: specific force [m/s²], "
                                                   "body frame (+9.81 on z at rest)"},
            "up": {"type": "boolean"},
            "command": {"type": "string"},
            "target": _VEC3,
            "speed_mps": {"type": "number"},
            "trajectory": {"type": "object"},
            "obstacles": {"type": "array"},
        },
    },
    "groundstation.TickOutput.v1": {
        "title": "groundstation.TickOutput.v1",
        "description": "What one tick of the drone's pipeline sent.",
        "type": "object",
        "required": ["t", "state", "setpoint"],
        "properties": {
            "t": {"type": "number"},
            "state": {"type": "string"},
            "setpoint": {"type": ["array", "null"], "items": {"type": "number"},
                         "description": "[roll deg, pitch deg, yaw rate deg/s, thrust 0..65535] (cflib "
                                        "send_setpoint's arguments) or null (nothing sent)"},
            "extpose": {"type": ["array", "null"], "description": "[x, y, z, qx, qy, qz, qw] sent"},
            "emergency_stop": {"type": "boolean"},
            "notify_stop": {"type": "boolean"},
            "estimate": {"type": ["array", "null"]},
            "reference": {"type": ["array", "null"]},
            "thrust_n": {"type": ["number", "null"]},
            "plan": {"type": ["object", "null"], "description": "the MPC plan applied this tick"},
            "error": {"type": ["string", "null"]},
        },
    },
    "groundstation.Transition.v1": {
        "title": "groundstation.Transition.v1",
        "type": "object",
        "required": ["t", "drone", "from", "to", "reason"],
        "properties": {"t": {"type": "number"}, "drone": {"type": "string"}, "from": {"type": "string"},
                       "to": {"type": "string"}, "reason": {"type": "string"},
                       "failsafe": {"type": ["string", "null"]}},
    },
    "groundstation.LoopTiming.v1": {
        "title": "groundstation.LoopTiming.v1",
        "type": "object",
        "properties": {"t": {"type": "number"}, "tick_ms": {"type": "object"},
                       "lateness_ms": {"type": ["number", "null"]}},
    },
    "groundstation.RecorderNote.v1": {
        "title": "groundstation.RecorderNote.v1",
        "description": "The recorder's own notes: messages it had to drop (queue full).",
        "type": "object",
        "properties": {"dropped": {"type": "integer"}, "note": {"type": "string"}},
    },
    **{name: _FOXGLOVE[name] for name in FOXGLOVE_SCHEMAS},
}

TOPIC_SCHEMA = {
    RUN_INFO: "groundstation.RunInfo.v1",
    INPUTS: "groundstation.PipelineInput.v1",
    EVENTS: "groundstation.Transition.v1",
    LOOP: "groundstation.LoopTiming.v1",
    RECORDER: "groundstation.RecorderNote.v1",
    TRANSFORMS: "foxglove.FrameTransform",
    SCENE: "foxglove.SceneUpdate",
    LOG: "foxglove.Log",
}


def schema_for(topic: str) -> str:
    """The schema name of ``topic`` (per-drone topics by their suffix)."""
    if topic in TOPIC_SCHEMA:
        return TOPIC_SCHEMA[topic]
    if topic.endswith("/setpoint"):
        return "groundstation.TickOutput.v1"
    if topic.endswith("/pose"):
        return "foxglove.PoseInFrame"
    if topic.endswith("/plan"):
        return "foxglove.SceneUpdate"
    raise KeyError(topic)


def schema_bytes(name: str) -> bytes:
    return json.dumps(SCHEMAS[name], sort_keys=True).encode()


# ---------------------------------------------------------------- /natnet/raw: protobuf
# The raw datagrams stay bytes: a protobuf message whose one field is the datagram costs 2-4 bytes
# more than the datagram (a JSON message with base64 a third more, and less compressible), and
# protobuf is an encoding Foxglove and ``rerun mcap convert`` decode from the schema in the file. The
# schema is this FileDescriptorSet, written out here (no protobuf package needed):
#     syntax = "proto3"; package groundstation.v1; message NatNetDatagram { bytes data = 1; }
NATNET_DATAGRAM_SCHEMA = "groundstation.v1.NatNetDatagram"


def _pb_varint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _pb_bytes(field: int, payload: bytes | str) -> bytes:
    """A length-delimited protobuf field."""
    data = payload.encode() if isinstance(payload, str) else payload
    return _pb_varint(field << 3 | 2) + _pb_varint(len(data)) + data


def _pb_int(field: int, value: int) -> bytes:
    return _pb_varint(field << 3) + _pb_varint(value)


NATNET_DATAGRAM_DESCRIPTOR = _pb_bytes(1, b"".join((           # FileDescriptorSet.file
    _pb_bytes(1, "groundstation/v1/natnet_datagram.proto"),      # FileDescriptorProto.name
    _pb_bytes(2, "groundstation.v1"),                            # .package
    _pb_bytes(4, _pb_bytes(1, "NatNetDatagram") + _pb_bytes(2, b"".join((   # .message_type: name, field
        _pb_bytes(1, "data"), _pb_int(3, 1), _pb_int(4, 1), _pb_int(5, 12),  # name, number, optional, bytes
        _pb_bytes(10, "data"))))),                               # json_name
    _pb_bytes(12, "proto3"),                                     # .syntax
)))
"""The ``groundstation.v1.NatNetDatagram`` schema's data (schema encoding ``protobuf``)."""


def natnet_datagram_message(datagram: bytes) -> bytes:
    """A ``/natnet/raw`` message: ``NatNetDatagram{data: datagram}`` (field 1, length-delimited)."""
    return b"\x0a" + _pb_varint(len(datagram)) + datagram if datagram else b""   # proto3: empty left out


def natnet_datagram_bytes(message_encoding: str, data: bytes) -> bytes:
    """The datagram in a ``/natnet/raw`` message of either form: protobuf (this version) or the bytes
    themselves (logs written before, message_encoding ""). ValueError for a message that is neither."""
    if message_encoding == "":
        return data
    if message_encoding != "protobuf":
        raise ValueError(f"/natnet/raw: unknown message encoding {message_encoding[:40]!r}")
    if not data:
        return b""                      # proto3 leaves out an empty field
    if data[0] != 0x0A:
        raise ValueError("/natnet/raw: the message does not start with field 1 (bytes)")
    n = shift = 0
    at = 1
    while True:
        if at >= len(data) or shift > 63:
            raise ValueError("/natnet/raw: the message's length is cut")
        byte = data[at]
        n |= (byte & 0x7F) << shift
        at += 1
        shift += 7
        if not byte & 0x80:
            break
    if at + n != len(data):
        raise ValueError(f"/natnet/raw: the message says {n} bytes where {len(data) - at} follow")
    return data[at:]
