"""The flight log's channels and their JSON schemas (version 1), shared by the recorder and the reader.

Every channel is JSON (``message_encoding = "json"``) with a ``jsonschema`` schema whose name
carries the version (``groundstation.PipelineInput.v1``); poses are also written in Foxglove's
well-known ``foxglove.PoseInFrame`` so that Foxglove shows them without any set-up. docs/FLIGHT_LOG.md
describes each field. A reader refuses a log whose ``/run_info`` says a newer ``schema_version``.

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
"""Raw NatNet datagrams (real time only): message_encoding "" (bytes as received), no schema;
``publish_time`` is the receive time on the pipeline clock [ns], ``log_time`` the wall clock."""


def setpoint_topic(drone: str) -> str:
    return f"/{drone}/setpoint"


def pose_topic(drone: str) -> str:
    return f"/{drone}/pose"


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
    "foxglove.PoseInFrame": {
        "title": "foxglove.PoseInFrame",
        "type": "object",
        "properties": {
            "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                           "nsec": {"type": "integer"}}},
            "frame_id": {"type": "string"},
            "pose": {"type": "object", "properties": {
                "position": {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}},
                "orientation": {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}},
            }},
        },
    },
}

TOPIC_SCHEMA = {
    RUN_INFO: "groundstation.RunInfo.v1",
    INPUTS: "groundstation.PipelineInput.v1",
    EVENTS: "groundstation.Transition.v1",
    LOOP: "groundstation.LoopTiming.v1",
    RECORDER: "groundstation.RecorderNote.v1",
}


def schema_for(topic: str) -> str:
    """The schema name of ``topic`` (per-drone topics by their suffix)."""
    if topic in TOPIC_SCHEMA:
        return TOPIC_SCHEMA[topic]
    if topic.endswith("/setpoint"):
        return "groundstation.TickOutput.v1"
    if topic.endswith("/pose"):
        return "foxglove.PoseInFrame"
    raise KeyError(topic)


def schema_bytes(name: str) -> bytes:
    return json.dumps(SCHEMAS[name], sort_keys=True).encode()
