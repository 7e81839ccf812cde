"""The flight recorder: every pipeline input and output, events and loop timing, to MCAP.

The control loop only puts a tuple into a bounded queue (about a microsecond); a writer thread
encodes JSON and writes MCAP (replay/log_schema.py) with small zstd chunks, flushed every
``flush_period_s`` (0.5 s), so that a crash, a power cut or ``kill -9`` loses at most the last
flush period of the flight. A full queue drops (counted, and noted in the log); a disk that
fills up (any OSError) stops the recording with a warning and the flight goes on.

Beside the ground station's own channels the writer thread derives Foxglove's well-known messages
(log_schema.py): a ``foxglove.FrameTransform`` per pose, a ``foxglove.SceneUpdate`` per plan applied
(from the TickOutput's ``plan``), a ``foxglove.Log`` per transition, and the static scene (geofence,
obstacles) once from ``/run_info``'s configuration before the writer starts, again on an obstacle
update. None of it is the control loop's: it queues what it queued before.

The file has chunk indexes but no message indexes (``MESSAGE_INDEXES``): with a message index per
channel per chunk the writer's summary was 5 MB per half hour (measured with tracemalloc, 20
channels). A chunk holds at most 0.5 s, so its index alone seeks to within half a second, and this
package's reader reads the file front to back (replay/flight_log.py).

The chunk indexes themselves go to a temporary file as the chunks are written
(:class:`SpooledChunkIndexes`), not into the writer's list: mcap's ``Writer`` keeps one
``ChunkIndex`` object (432 bytes) per chunk until ``finish``, and at 64 KB chunks two real-time
drones cut 6 chunks a second: 0.16 MB a minute, the station's whole memory growth in the bench
soak (issue 21: found with a census of the station's live objects every minute, the only type that
grew). Spooled, each costs 56 bytes of disk and nothing in memory; ``finish`` reads them back one
at a time into the summary, so the file is the same.
"""

from __future__ import annotations

import datetime
import json
import logging
import math
import queue
import struct
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

from mcap.records import ChunkIndex
from mcap.writer import CompressionType, IndexType, Writer

from groundstation.replay.log_schema import (
    EVENTS,
    INPUTS,
    LOG,
    LOOP,
    NATNET_DATAGRAM_DESCRIPTOR,
    NATNET_DATAGRAM_SCHEMA,
    NATNET_RAW,
    PROFILE,
    RECORDER,
    RUN_INFO,
    SCENE,
    SCHEMA_VERSION,
    TRANSFORMS,
    natnet_datagram_message,
    plan_topic,
    pose_topic,
    schema_bytes,
    schema_for,
    setpoint_topic,
)

_log = logging.getLogger(__name__)

CHUNK_BYTES = 64 * 1024
MESSAGE_INDEXES = False
"""Whether the file gets per-chunk message indexes (module docstring)."""
FLUSH_PERIOD_S = 0.5
QUEUE_LIMIT = 200_000
"""About 5 minutes of ten drones' messages: a writer that falls that far behind is broken."""
RAW_QUEUE_BYTES = 32 * 1024 * 1024
"""Raw NatNet datagrams queued for the writer at most [bytes] (``FlightRecorder.natnet_datagram``)."""


def default_log_path(now: datetime.datetime | None = None) -> Path:
    """``runs/<date-time>.mcap`` (local time, to the second)."""
    now = now or datetime.datetime.now()
    return Path("runs") / f"{now:%Y-%m-%d_%H-%M-%S}.mcap"


def _finite_or_none(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def input_fields(msg) -> dict:
    """A pipeline input (groundstation/core/pipeline_inputs.py) as the fields of its ``/inputs``
    message (replay/log_schema.py; replay/replayer.py ``input_message`` reads them back). The IMU
    fields of a telemetry sample are there only when it carries both."""
    kind = getattr(type(msg), "kind", None)
    if kind == "pose":
        return {"t": msg.t, "position": msg.position, "quaternion": msg.quaternion}
    if kind == "telemetry":
        fields: dict[str, object] = {"t": msg.t, "battery_v": msg.battery_v}
        if msg.gyro_rad_s is not None and msg.accel_mps2 is not None:
            fields["gyro_rad_s"] = list(msg.gyro_rad_s)
            fields["accel_mps2"] = list(msg.accel_mps2)
        return fields
    if kind == "link":
        return {"up": bool(msg.up)}
    if kind == "request":
        return {"command": msg.command}
    if kind == "obstacles":
        return {"obstacles": [{"centre": [float(x) for x in e.centre],
                               "half_axes": [float(x) for x in e.half_axes]} for e in msg.obstacles]}
    if kind == "goto":
        return {"target": list(msg.target), "speed_mps": msg.speed_mps}
    if kind == "trajectory":
        from groundstation.config.station_config import config_to_data

        return {"trajectory": config_to_data(msg.trajectory)}
    if kind == "tick":
        return {"t": msg.t}
    raise TypeError(f"not a pipeline input: {type(msg).__name__}")


def tick_output_fields(out) -> dict:
    """A :class:`groundstation.core.pipeline_outputs.TickOutput` as its log message."""
    sp = out.setpoint
    ep = out.extpose
    plan = out.plan
    return {
        "t": out.t,
        "state": out.state.value,
        "setpoint": None if sp is None else [sp.roll_deg, sp.pitch_deg, sp.yaw_rate_dps, sp.thrust],
        "extpose": None if ep is None else [*ep.position, ep.quaternion[1], ep.quaternion[2],
                                            ep.quaternion[3], ep.quaternion[0]],
        "emergency_stop": out.emergency_stop,
        "notify_stop": out.notify_stop,
        "estimate": None if out.estimate is None else list(out.estimate),
        "reference": None if out.reference is None else list(out.reference),
        "thrust_n": _finite_or_none(out.thrust_n),
        "plan": None if plan is None else {
            "command": [float(x) for x in plan.command], "fallback": bool(plan.fallback),
            "soft": bool(plan.soft), "reason": plan.reason},
        "error": out.error or None,
    }


# ---------------------------------------------------------------- Foxglove's messages (log_schema.py)
WORLD_FRAME = "world"
_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_GEOFENCE_COLOUR = {"r": 0.5, "g": 0.5, "b": 0.5, "a": 0.12}
_GEOFENCE_EDGE_COLOUR = {"r": 0.5, "g": 0.5, "b": 0.5, "a": 0.8}
_OBSTACLE_COLOUR = {"r": 0.8, "g": 0.24, "b": 0.24, "a": 0.45}
_PLAN_COLOUR = {"r": 0.1, "g": 0.6, "b": 1.0, "a": 1.0}
_SOFT_PLAN_COLOUR = {"r": 1.0, "g": 0.6, "b": 0.0, "a": 1.0}
_FALLBACK_PLAN_COLOUR = {"r": 1.0, "g": 0.1, "b": 0.1, "a": 1.0}
_LOG_INFO, _LOG_WARNING, _LOG_ERROR = 2, 3, 4
"""foxglove.LogLevel values."""
_PLAN_DECIMALS = 4
"""A plan's points in the scene to 0.1 mm (a view: the plan's command is in /<drone>/setpoint)."""


def foxglove_time(t: float) -> dict:
    """A pipeline-clock time [s] as Foxglove's ``{sec, nsec}`` (a time before 0 as 0)."""
    t = max(float(t), 0.0) if math.isfinite(t) else 0.0
    sec = math.floor(t)
    return {"sec": sec, "nsec": min(int((t - sec) * 1e9), 999_999_999)}


def _vec(p) -> dict:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _entity(entity_id: str, t: float, **primitives) -> dict:
    """A ``foxglove.SceneEntity`` in the world frame, kept until replaced (lifetime 0), with the
    primitives given and every other list empty (the schema requires them all)."""
    entity = {"timestamp": foxglove_time(t), "frame_id": WORLD_FRAME, "id": entity_id,
              "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": []}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        entity[kind] = primitives.pop(kind, [])
    if "metadata" in primitives:
        entity["metadata"] = [{"key": k, "value": str(v)} for k, v in primitives.pop("metadata").items()]
    if primitives:
        raise TypeError(f"not a scene entity field: {sorted(primitives)}")
    return entity


def _line(kind: int, points, colour: dict, thickness: float) -> dict:
    return {"type": kind, "pose": {"position": _vec((0, 0, 0)), "orientation": dict(_IDENTITY)},
            "thickness": thickness, "scale_invariant": False, "points": points, "color": colour,
            "colors": [], "indices": []}


def geofence_entity(lower, upper, t: float = 0.0) -> dict:
    """The geofence box: a translucent cube and its twelve edges (a line list)."""
    lo = [float(x) for x in lower]
    hi = [float(x) for x in upper]
    centre = [(a + b) / 2 for a, b in zip(lo, hi, strict=True)]
    size = [b - a for a, b in zip(lo, hi, strict=True)]
    corners = [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    edges = [_vec(corners[i]) for a in range(8) for b in range(a + 1, 8)
             if bin(a ^ b).count("1") == 1 for i in (a, b)]
    cube = {"pose": {"position": _vec(centre), "orientation": dict(_IDENTITY)}, "size": _vec(size),
            "color": _GEOFENCE_COLOUR}
    return _entity("geofence", t, cubes=[cube], lines=[_line(2, edges, _GEOFENCE_EDGE_COLOUR, 0.01)])


def obstacles_entity(obstacles, t: float = 0.0) -> dict:
    """The obstacles (``[{centre, half_axes}]`` as in the log, axis-aligned ellipsoids) as spheres
    scaled to their axes, all in one entity (an update replaces them all)."""
    spheres = [{"pose": {"position": _vec(o["centre"]), "orientation": dict(_IDENTITY)},
                "size": _vec([2 * float(a) for a in o["half_axes"]]), "color": _OBSTACLE_COLOUR}
               for o in obstacles]
    return _entity("obstacles", t, spheres=spheres)


def plan_entity(drone: str, t: float, plan) -> dict | None:
    """An MPC plan (an ObstacleSolution) as a line strip through its predicted positions (the first
    three columns of ``plan.predicted``); None when it has none or they are not finite."""
    predicted = getattr(plan, "predicted", None)
    if predicted is None:
        return None
    rows = [[float(v) for v in row[:3]] for row in predicted]
    if not rows or not all(math.isfinite(v) for row in rows for v in row):
        return None
    points = [{"x": round(x, _PLAN_DECIMALS), "y": round(y, _PLAN_DECIMALS), "z": round(z, _PLAN_DECIMALS)}
              for x, y, z in rows]
    fallback, soft = bool(plan.fallback), bool(plan.soft)
    colour = _FALLBACK_PLAN_COLOUR if fallback else _SOFT_PLAN_COLOUR if soft else _PLAN_COLOUR
    return _entity(f"{drone}/plan", t, lines=[_line(0, points, colour, 0.01)],
                   metadata={"drone": drone, "fallback": fallback, "soft": soft, "reason": plan.reason})


def scene_update(*entities: dict) -> dict:
    return {"deletions": [], "entities": list(entities)}


def scene_from_config(config_data: dict) -> list[dict]:
    """The static scene of a run's configuration (``config_to_data``'s form, as in ``/run_info``):
    the geofence and the obstacles; what the data does not hold is left out."""
    entities = []
    safety = config_data.get("safety")
    if isinstance(safety, dict) and "geofence_lower" in safety and "geofence_upper" in safety:
        entities.append(geofence_entity(safety["geofence_lower"], safety["geofence_upper"]))
    entities.append(obstacles_entity(config_data.get("obstacles") or []))
    return entities


def transition_log(tr) -> dict:
    """A flight-state transition as a ``foxglove.Log`` line: a failsafe's a warning, an emergency
    an error."""
    new = tr.new.value
    level = _LOG_ERROR if new == "emergency" else _LOG_WARNING if tr.failsafe else _LOG_INFO
    text = f"{tr.old.value} → {new}: {tr.reason}" + (f" (failsafe {tr.failsafe})" if tr.failsafe else "")
    return {"timestamp": foxglove_time(tr.t), "level": level, "message": text, "name": tr.drone,
            "file": "", "line": 0}


class SpooledChunkIndexes:
    """Stands in for ``mcap.writer.Writer``'s list of chunk indexes (module docstring): ``append``
    packs a chunk's index into a temporary file, iterating reads them back in order. Only for a
    writer without message indexes (a chunk index then has no message-index offsets) and with one
    compression for every chunk; anything else is kept as the object (the file stays right)."""

    _RECORD = struct.Struct("<7Q")   # start, end, offset, length, message_index_length, compressed, size
    _READ_RECORDS = 4096

    def __init__(self, compression: str) -> None:
        self.compression = compression
        self._file = tempfile.TemporaryFile()   # noqa: SIM115 (closed with the writer: close())
        self._count = 0
        self._kept: list[tuple[int, ChunkIndex]] = []
        """Indexes that do not pack (message-index offsets, another compression): (position, index)."""

    def append(self, index: ChunkIndex) -> None:
        if index.message_index_offsets or index.compression != self.compression:
            self._kept.append((self._count, index))
        else:
            self._file.seek(0, 2)        # at the end, whatever a read left
            self._file.write(self._RECORD.pack(
                index.message_start_time, index.message_end_time, index.chunk_start_offset,
                index.chunk_length, index.message_index_length, index.compressed_size,
                index.uncompressed_size))
        self._count += 1

    def __len__(self) -> int:
        return self._count

    def __iter__(self) -> Iterator[ChunkIndex]:
        self._file.flush()
        self._file.seek(0)
        kept = iter(self._kept)
        nxt = next(kept, None)
        position = 0
        size = self._RECORD.size
        while position < self._count:
            if nxt is not None and nxt[0] == position:
                yield nxt[1]
                nxt = next(kept, None)
                position += 1
                continue
            data = self._file.read(size)
            (start, end, offset, length, mi_length, compressed, uncompressed) = self._RECORD.unpack(data)
            yield ChunkIndex(message_start_time=start, message_end_time=end, chunk_start_offset=offset,
                             chunk_length=length, message_index_offsets={}, message_index_length=mi_length,
                             compression=self.compression, compressed_size=compressed,
                             uncompressed_size=uncompressed)
            position += 1

    def close(self) -> None:
        self._file.close()


def spool_chunk_indexes(writer: Writer, compression: str = "zstd") -> SpooledChunkIndexes | None:
    """Put ``writer``'s chunk indexes in a :class:`SpooledChunkIndexes` (before any chunk is
    written); None, and the writer left as it is, where this mcap keeps them otherwise (a newer
    release: the recording still works, with the index in memory)."""
    name = "_Writer__chunk_indices"          # mcap 1.6's Writer.__chunk_indices
    current = getattr(writer, name, None)
    if not isinstance(current, list) or current:
        _log.debug("mcap's Writer has no empty chunk index list: chunk indexes stay in memory")
        return None
    spool = SpooledChunkIndexes(compression)
    setattr(writer, name, spool)
    return spool


class FlightRecorder:
    """Writes one flight to ``path`` (module docstring). ``run_info`` is the ``/run_info`` message."""

    def __init__(self, path: str | Path, run_info: dict, *, flush_period_s: float = FLUSH_PERIOD_S,
                 queue_limit: int = QUEUE_LIMIT, stream=None) -> None:
        """``stream``: a binary file object to write instead of opening ``path`` (a test's disk)."""
        self.path = Path(path)
        if stream is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            stream = open(self.path, "wb")   # noqa: SIM115 (owned by the writer thread until close)
        self._file = stream
        indexes = IndexType.ALL if MESSAGE_INDEXES else IndexType.ALL & ~IndexType.MESSAGE
        self._writer = Writer(self._file, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD,
                              index_types=indexes)
        # a long flight's chunk indexes on disk, not in memory (module docstring)
        self._chunk_index_spool = None if MESSAGE_INDEXES else spool_chunk_indexes(self._writer)
        self._writer.start(profile=PROFILE, library=f"groundstation {run_info.get('package_version', '')}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._queue: queue.Queue = queue.Queue(maxsize=queue_limit)
        self.flush_period_s = flush_period_s
        self.dropped = 0
        self.written = 0
        self.failed = ""
        """Why the recording stopped early (a full disk), or ''."""
        self._seq = 0
        self._closed = False
        self._raw_lock = threading.Lock()
        self._raw_queued = 0
        """Bytes of raw datagrams in the queue (``natnet_datagram``)."""
        self._last_t = 0.0
        """The pipeline clock of the last pose or tick written (the time of an obstacle update)."""
        self._obstacles: list | None = None
        """The obstacles last written to ``/scene``."""
        wall = time.time_ns()
        self._write(RUN_INFO, {"schema_version": SCHEMA_VERSION, **run_info}, wall)
        config = run_info.get("config")
        config = config if isinstance(config, dict) else {}
        try:
            # the static scene once, before the flight (run_info's config, as config_to_data gives it)
            self._write(SCENE, scene_update(*scene_from_config(config)), wall)
            self._obstacles = list(config.get("obstacles") or [])
        except (TypeError, ValueError, KeyError, IndexError) as exc:
            _log.warning("flight recorder: no scene in the log: %s", exc)
        self._writer.flush()
        self._thread = threading.Thread(target=self._run, name="flight-recorder", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ the control path's side
    def _put(self, item: tuple) -> bool:
        if self._closed or self.failed:
            return False
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1
            return False
        return True

    def input(self, drone: str, msg) -> None:
        """One pipeline input (a groundstation/core/pipeline_inputs.py message), as the fleet shell
        hands it to ``drone``'s pipeline (encoded by the writer thread: :func:`input_fields`)."""
        self._put(("in", drone, msg, time.time_ns()))

    def output(self, drone: str, out) -> None:
        """One tick's output."""
        self._put(("out", drone, out, time.time_ns()))

    def event(self, transition) -> None:
        self._put(("event", transition, time.time_ns()))

    def loop_timing(self, t: float, tick_ms: dict, lateness_ms: float | None) -> None:
        self._put(("loop", {"t": t, "tick_ms": tick_ms, "lateness_ms": lateness_ms}, time.time_ns()))

    def natnet_datagram(self, data: bytes, received_s: float, channel: str) -> None:
        """A raw NatNet datagram as received (``received_s`` on the pipeline clock). The queue's
        item limit does not bound bytes, and a datagram is up to 64 KiB: a flood from a local process
        (NatNet has no authentication) could queue gigabytes, so raw datagrams have their own byte
        budget, ``RAW_QUEUE_BYTES``, and beyond it are dropped (counted)."""
        if channel == "data" or channel == "command":
            n = len(data)
            with self._raw_lock:
                if self._raw_queued + n > RAW_QUEUE_BYTES:
                    self.dropped += 1
                    return
                self._raw_queued += n
            if not self._put(("raw", bytes(data), received_s, time.time_ns())):
                with self._raw_lock:
                    self._raw_queued -= n

    # ------------------------------------------------------------------ the writer thread
    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            if topic == NATNET_RAW:
                name, encoding, schema, message_encoding = (NATNET_DATAGRAM_SCHEMA, "protobuf",
                                                            NATNET_DATAGRAM_DESCRIPTOR, "protobuf")
            else:
                name = schema_for(topic)
                encoding, schema, message_encoding = "jsonschema", schema_bytes(name), "json"
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._writer.register_schema(name, encoding, schema)
                self._schemas[name] = sid
            cid = self._writer.register_channel(topic, message_encoding, sid)
            self._channels[topic] = cid
        return cid

    def _write(self, topic: str, message: dict, wall_ns: int) -> None:
        data = json.dumps(message, allow_nan=False, separators=(",", ":")).encode()
        self._writer.add_message(self._channel(topic), wall_ns, data, wall_ns)
        self.written += 1

    def _encode(self, item: tuple) -> None:
        kind = item[0]
        if kind == "in":
            _, drone, msg, wall = item
            fields = input_fields(msg)
            what = msg.kind
            self._write(INPUTS, {"seq": self._seq, "drone": drone, "kind": what, **fields}, wall)
            self._seq += 1
            if what == "pose":
                w, x, y, z = fields["quaternion"]
                px, py, pz = fields["position"]
                stamp = foxglove_time(fields["t"])
                position = {"x": px, "y": py, "z": pz}
                orientation = {"x": x, "y": y, "z": z, "w": w}
                self._last_t = fields["t"]
                self._write(pose_topic(drone), {
                    "timestamp": stamp,
                    "frame_id": WORLD_FRAME,
                    "pose": {"position": position, "orientation": orientation},
                }, wall)
                self._write(TRANSFORMS, {"timestamp": stamp, "parent_frame_id": WORLD_FRAME,
                                         "child_frame_id": drone, "translation": position,
                                         "rotation": orientation}, wall)
            elif what == "tick":
                self._last_t = fields["t"]
            elif what == "obstacles" and fields["obstacles"] != self._obstacles:
                # one update reaches every drone's pipeline: the scene is written once for it
                self._obstacles = fields["obstacles"]
                self._write(SCENE, scene_update(obstacles_entity(fields["obstacles"], self._last_t)), wall)
        elif kind == "out":
            _, drone, out, wall = item
            self._write(setpoint_topic(drone), tick_output_fields(out), wall)
            if out.plan is not None:
                entity = plan_entity(drone, out.t, out.plan)
                if entity is not None:
                    self._write(plan_topic(drone), scene_update(entity), wall)
        elif kind == "event":
            _, tr, wall = item
            self._write(EVENTS, {"t": tr.t, "drone": tr.drone, "from": tr.old.value, "to": tr.new.value,
                                 "reason": tr.reason, "failsafe": tr.failsafe}, wall)
            self._write(LOG, transition_log(tr), wall)
        elif kind == "loop":
            self._write(LOOP, item[1], item[2])
        elif kind == "raw":
            _, data, received_s, wall = item
            with self._raw_lock:
                self._raw_queued -= len(data)
            self._writer.add_message(self._channel(NATNET_RAW), wall, natnet_datagram_message(data),
                                     max(int(received_s * 1e9), 0))
            self.written += 1

    def _run(self) -> None:
        next_flush = time.monotonic() + self.flush_period_s
        while True:
            timeout = max(next_flush - time.monotonic(), 0.0)
            try:
                item = self._queue.get(timeout=timeout)
            except queue.Empty:
                item = None
            try:
                if item == ("stop",):
                    self._writer.flush()
                    return
                if item is not None:
                    try:
                        self._encode(item)
                    except (TypeError, ValueError) as exc:   # one bad value must not end the log
                        self.dropped += 1
                        _log.warning("flight recorder: message dropped: %s", exc)
                if time.monotonic() >= next_flush:
                    self._writer.flush()
                    next_flush = time.monotonic() + self.flush_period_s
            except OSError as exc:
                self.failed = f"{type(exc).__name__}: {exc}"
                _log.warning("flight recorder stopped (%s): the flight goes on without a log", self.failed)
                return

    def close(self) -> None:
        """Write what is queued, the recorder's note and the MCAP summary; close the file."""
        if self._closed:
            return
        self._closed = True
        if not self.failed:
            self._queue.put(("stop",))
        self._thread.join(timeout=30.0)
        try:
            if not self.failed:
                if self.dropped:
                    self._write(RECORDER, {"dropped": self.dropped,
                                           "note": "queue full: messages dropped"}, time.time_ns())
                self._writer.finish()
        except OSError as exc:
            self.failed = self.failed or f"{type(exc).__name__}: {exc}"
        finally:
            self._file.close()
            if self._chunk_index_spool is not None:
                self._chunk_index_spool.close()


def attach(recorder: FlightRecorder, fleet) -> None:
    """Record ``fleet`` (a groundstation/station/fleet.py FleetShell): every input it hands a
    pipeline, as it hands it, and each tick's output and transitions."""
    fleet.recorder = recorder


def run_info(config, mode: str, scenario: str, thrust_map, planner_time_limit_s: float,
             natnet_version: str | None = None, thrust_maps: dict | None = None) -> dict:
    """The ``/run_info`` message for a run of ``config``. ``thrust_maps``: each drone's map by name
    (drones may fly different firmware builds, groundstation/station/firmware_build.py); ``thrust_map``
    is the first drone's, kept for readers of older logs."""
    import importlib.metadata

    from groundstation import __version__
    from groundstation.config.station_config import config_to_data

    try:
        cflib_version = importlib.metadata.version("cflib")
    except importlib.metadata.PackageNotFoundError:
        cflib_version = None
    return {
        "package_version": __version__,
        "cflib_version": cflib_version,
        "natnet_version": natnet_version or config.mocap.version,
        "firmware_protocol": None,
        "mode": mode,
        "scenario": scenario,
        "started_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "planner_time_limit_s": planner_time_limit_s,
        "config": config_to_data(config),
        "thrust_map": thrust_map.to_dict(),
        "thrust_maps": {name: m.to_dict() for name, m in (thrust_maps or {}).items()},
    }


def record_loop(path: str | Path, config, mode: str, scenario: str, fleet,
                planner_time_limit_s: float, extra: dict | None = None) -> FlightRecorder:
    """A recorder on ``path`` for ``fleet`` (the FleetShell of a run of ``config``), attached: the
    one way the commands and the benches start a flight log. ``extra``: more ``/run_info`` members
    (``fly``'s preflight check, the firmware protocol versions it read)."""
    info = run_info(config, mode, scenario, fleet.pipelines[0].thrust_map, planner_time_limit_s,
                    thrust_maps={p.name: p.thrust_map for p in fleet.pipelines})
    info.update(extra or {})
    recorder = FlightRecorder(path, info)
    attach(recorder, fleet)
    return recorder
