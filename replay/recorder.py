"""The flight recorder: every pipeline input and output, events and loop timing, to MCAP.

The control loop only puts a tuple into a bounded queue (about a microsecond); a writer thread
encodes JSON and writes MCAP (replay/log_schema.py) with small zstd chunks, flushed every
``flush_period_s`` (0.5 s), so that a crash, a power cut or ``kill -9`` loses at most the last
flush period of the flight. A full queue drops (counted, and noted in the log); a disk that
fills up (any OSError) stops the recording with a warning and the flight goes on.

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
    LOOP,
    NATNET_RAW,
    PROFILE,
    RECORDER,
    RUN_INFO,
    SCHEMA_VERSION,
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
        self._write(RUN_INFO, {"schema_version": SCHEMA_VERSION, **run_info}, time.time_ns())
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
            name = schema_for(topic)
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._writer.register_schema(name, "jsonschema", schema_bytes(name))
                self._schemas[name] = sid
            cid = self._writer.register_channel(topic, "json", sid)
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
                sec = math.floor(fields["t"])
                self._write(pose_topic(drone), {
                    "timestamp": {"sec": sec, "nsec": int((fields["t"] - sec) * 1e9)},
                    "frame_id": "world",
                    "pose": {"position": {"x": px, "y": py, "z": pz},
                             "orientation": {"x": x, "y": y, "z": z, "w": w}},
                }, wall)
        elif kind == "out":
            _, drone, out, wall = item
            self._write(setpoint_topic(drone), tick_output_fields(out), wall)
        elif kind == "event":
            _, tr, wall = item
            self._write(EVENTS, {"t": tr.t, "drone": tr.drone, "from": tr.old.value, "to": tr.new.value,
                                 "reason": tr.reason, "failsafe": tr.failsafe}, wall)
        elif kind == "loop":
            self._write(LOOP, item[1], item[2])
        elif kind == "raw":
            _, data, received_s, wall = item
            with self._raw_lock:
                self._raw_queued -= len(data)
            cid = self._channels.get(NATNET_RAW)
            if cid is None:
                cid = self._channels[NATNET_RAW] = self._writer.register_channel(NATNET_RAW, "", 0)
            self._writer.add_message(cid, wall, data, max(int(received_s * 1e9), 0))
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
