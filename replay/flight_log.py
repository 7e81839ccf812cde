"""Reading a flight log (replay/log_schema.py), complete or cut short.

The reader goes through the file front to back (it never seeks to the summary), so a log whose
writer was killed (no summary, an unfinished chunk) reads up to the last chunk that reached the
disk; what was recovered, and why the file ended, is in :attr:`FlightLog.notes`. A file that is
not MCAP, an MCAP from another program, a newer schema version or a missing channel raise
:class:`FlightLogError` naming what is wrong.

The MCAP framing (records of opcode, uint64 length, body; chunks of compressed records) is walked
here rather than by ``mcap``'s stream reader, whose record parsers are used on each body: that
reader allocates whatever a length field asks for (one flipped bit in a chunk's length made it
ask for petabytes: MemoryError), and decompresses a chunk into the size its zstd frame claims.
Here every length is checked against the bytes that remain (in the file, the record or the chunk)
before anything is read or allocated, a chunk is decompressed in 1 MiB pieces up to the size its
header gives (at most :data:`MAX_CHUNK_BYTES`), and its CRC is checked: a length, size or CRC that
does not fit is damage, and the log is read up to it.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Schema

from groundstation.replay.log_schema import INPUTS, RUN_INFO, SCHEMA_VERSION

MCAP_MAGIC = b"\x89MCAP0\r\n"
MAX_CHUNK_BYTES = 256 * 2**20
"""The largest uncompressed chunk read: the recorder's are 64 KiB, the mcap writer's default 1 MiB;
a size field above this is damage (a flipped bit), not a reason to allocate."""
_PIECE = 2**20
_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_FIELDS = struct.Struct("<HIQQ")
"""A Message record's fixed fields: channel id, sequence, log time [ns], publish time [ns]."""


class FlightLogError(ValueError):
    """A file that is not a flight log this version can read."""


@dataclass
class ChannelStats:
    topic: str
    schema: str
    messages: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    max_gap_ns: int = 0

    def add(self, log_ns: int) -> None:
        if self.first_ns is None:
            self.first_ns = log_ns
        elif self.last_ns is not None:
            self.max_gap_ns = max(self.max_gap_ns, log_ns - self.last_ns)
        self.last_ns = log_ns if self.last_ns is None else max(self.last_ns, log_ns)
        self.messages += 1


@dataclass
class FlightLog:
    """A log: ``run_info`` and ``inputs`` (in order) decoded, the other channels' raw messages
    per topic (:meth:`decoded` decodes one)."""

    path: Path
    run_info: dict
    inputs: list[dict]
    messages: dict[str, list[tuple[int, bytes]]]
    channels: dict[str, ChannelStats]
    complete: bool
    notes: list[str] = field(default_factory=list)
    input_log_ns: list[int] = field(default_factory=list)
    """The MCAP log time [ns] of each of :attr:`inputs`."""
    _decoded: dict[str, list[tuple[int, dict]]] = field(default_factory=dict, repr=False)

    @property
    def message_count(self) -> int:
        return sum(c.messages for c in self.channels.values())

    def decoded(self, topic: str) -> list[tuple[int, dict]]:
        """``topic``'s messages as (log time [ns], JSON object); undecodable ones are skipped."""
        cached = self._decoded.get(topic)
        if cached is None:
            cached = []
            for log_ns, raw in self.messages.get(topic, []):
                try:
                    cached.append((log_ns, json.loads(raw)))
                except ValueError:
                    continue
            self._decoded[topic] = cached
        return cached

    def outputs(self, drone: str) -> list[dict]:
        return [m for _, m in self.decoded(f"/{drone}/setpoint")]

    def setpoints(self, drone: str) -> list[list | None]:
        """The ``setpoint`` field of each of ``drone``'s outputs (what a replay compares), in order.

        Parsed from each message's ``"setpoint":`` member alone, as the recorder writes it (compact
        JSON): decoding whole messages was a tenth of a replay's time. A message where that member
        is not found so is decoded whole; an undecodable one is skipped (as in :meth:`decoded`)."""
        cached = self._decoded.get(f"/{drone}/setpoint")
        if cached is not None:
            return [m.get("setpoint") for _, m in cached]
        out: list[list | None] = []
        for _, raw in self.messages.get(f"/{drone}/setpoint", []):
            match = _SETPOINT_MEMBER.search(raw, 0, 200)
            try:
                out.append(json.loads(match.group(1)) if match else json.loads(raw).get("setpoint"))
            except (ValueError, AttributeError):
                continue
        return out

    def plans(self, drone: str) -> list[dict | None]:
        """The ``plan`` member of each of ``drone``'s outputs (the MPC plan applied on that tick, None
        on a tick that applied none), aligned with :meth:`setpoints`: the same messages are skipped.
        A log written before plans were recorded, or a plan member that is not an object, gives None."""
        cached = self._decoded.get(f"/{drone}/setpoint")
        if cached is not None:
            return [_plan_or_none(m.get("plan")) for _, m in cached]
        out: list[dict | None] = []
        for _, raw in self.messages.get(f"/{drone}/setpoint", []):
            match = _SETPOINT_MEMBER.search(raw, 0, 200)
            if match is None:
                try:
                    whole = json.loads(raw)
                    whole.get("setpoint")          # as :meth:`setpoints`: a non-object is skipped
                except (ValueError, AttributeError):
                    continue
                out.append(_plan_or_none(whole.get("plan")))
                continue
            try:
                json.loads(match.group(1))     # as :meth:`setpoints`: an undecodable setpoint is skipped
            except ValueError:
                continue
            at = raw.find(_PLAN_MEMBER, match.end())
            if at < 0:
                out.append(None)
                continue
            try:
                value, _ = _JSON.raw_decode(raw[at + len(_PLAN_MEMBER):].decode("utf-8", "replace"))
            except ValueError:
                value = None
            out.append(_plan_or_none(value))
        return out

    @property
    def last_log_ns(self) -> int | None:
        ends = [c.last_ns for c in self.channels.values() if c.last_ns is not None]
        return max(ends) if ends else None


# the recorder's compact JSON: {"t":..,"state":"..","setpoint":[r,p,y,thrust] or null,...}
_SETPOINT_MEMBER = re.compile(rb'^\{"t":[^,]*,"state":"[a-z_]*","setpoint":(null|\[[^\]]*\])')
_PLAN_MEMBER = b'"plan":'
_JSON = json.JSONDecoder()


def _plan_or_none(value) -> dict | None:
    return value if isinstance(value, dict) else None


class _DamageError(Exception):
    """The file stops making sense at byte ``offset``: cut short there, or damaged."""

    def __init__(self, offset: int, reason: str) -> None:
        super().__init__(reason)
        self.offset = offset
        self.reason = reason


class _Bounded:
    """A record's body for mcap's record parsers: a read past its end (a length field that does not
    fit) raises instead of returning short, so that no parser trusts a length."""

    def __init__(self, data: bytes, what: str) -> None:
        self._data = data
        self._pos = 0
        self._what = what

    def read(self, n: int = -1) -> bytes:
        left = len(self._data) - self._pos
        if n is None or n < 0 or n > left:
            raise ValueError(f"a length field in the {self._what} says {n} bytes where {left} remain")
        out = self._data[self._pos:self._pos + n]
        self._pos += n
        return out


def _opname(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower()
    except ValueError:
        return f"unknown (opcode 0x{opcode:02x})"


def _decompress(chunk: Chunk, zstd: zstandard.ZstdDecompressor) -> bytes:
    """A chunk's records, never more than its header's uncompressed size (bounded); ValueError for
    a size, compression or CRC that does not fit."""
    claim = chunk.uncompressed_size
    if claim > MAX_CHUNK_BYTES:
        raise ValueError(f"its uncompressed size field says {claim} bytes (this reader takes chunks up "
                         f"to {MAX_CHUNK_BYTES})")
    if chunk.compression == "":
        data = chunk.data
    elif chunk.compression == "zstd":
        # in pieces, whatever size the zstd frame header claims: memory follows what really decompresses
        reader = zstd.stream_reader(chunk.data, read_across_frames=True)
        parts: list[bytes] = []
        got = 0
        while got <= claim:
            piece = reader.read(min(_PIECE, claim + 1 - got))
            if not piece:
                break
            parts.append(piece)
            got += len(piece)
        data = b"".join(parts)
    elif chunk.compression == "lz4":
        try:
            import lz4.frame
        except ImportError:
            raise ValueError("it is lz4-compressed and the lz4 package is not installed") from None
        data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=claim + 1)
    else:
        raise ValueError(f"unknown chunk compression {chunk.compression[:40]!r}")
    if len(data) != claim:
        more = "more than " if len(data) > claim else ""
        raise ValueError(f"it decompresses to {more}{len(data)} bytes where its header says {claim}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("its CRC does not match its data")
    return data


class _Records:
    """The messages of an MCAP file in file order (``(schema, channel, message)``, as mcap's
    readers give them), read front to back with every length checked (module docstring).
    ``complete`` once the footer and the closing magic were read; :class:`_DamageError` where the file
    ends early or stops making sense."""

    def __init__(self, f, size: int) -> None:
        self._f = f
        self._size = size
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._zstd = zstandard.ZstdDecompressor()
        self.complete = False
        self.offset = len(MCAP_MAGIC)

    def __iter__(self) -> Iterator[tuple[Schema | None, Channel, Message]]:
        f, size = self._f, self._size
        f.seek(len(MCAP_MAGIC))
        crc = zlib.crc32(MCAP_MAGIC)
        in_data = True                         # the data-section CRC covers everything before DataEnd
        while True:
            pos = self.offset
            head = f.read(_RECORD_HEAD.size)
            if len(head) < _RECORD_HEAD.size:
                raise _DamageError(pos, "the file ends before its footer (a writer that was stopped)")
            opcode, length = _RECORD_HEAD.unpack(head)
            left = size - pos - _RECORD_HEAD.size
            if length > left:
                raise _DamageError(pos, f"a {_opname(opcode)} record there says {length} bytes where {left} "
                                   "remain in the file")
            body = f.read(length)
            if len(body) < length:
                raise _DamageError(pos, "the file ends inside a record (it shrank while being read)")
            try:
                if opcode == Opcode.DATA_END:
                    expected = DataEnd.read(ReadDataStream(_Bounded(body, "data end"))).data_section_crc
                    if expected and expected != crc:
                        raise ValueError("the data section's CRC does not match its data")
                    in_data = False
                elif opcode == Opcode.FOOTER:
                    Footer.read(ReadDataStream(_Bounded(body, "footer")))
                    if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                        raise ValueError("the footer is not followed by the closing magic")
                    self.complete = True
                    return
                elif opcode == Opcode.CHUNK:
                    chunk = Chunk.read(ReadDataStream(_Bounded(body, "chunk")))
                    yield from self._chunk(_decompress(chunk, self._zstd))
                else:
                    yield from self._record(opcode, body)
            except (ValueError, McapError, zstandard.ZstdError, RuntimeError) as exc:
                # RuntimeError: what lz4 raises for bad data; ValueError includes UnicodeDecodeError
                raise _DamageError(pos, f"the {_opname(opcode)} record there is damaged: "
                                   f"{type(exc).__name__}: {exc}") from None
            if in_data:
                crc = zlib.crc32(body, zlib.crc32(head, crc))
            self.offset = pos + _RECORD_HEAD.size + length

    def _chunk(self, data: bytes) -> Iterator[tuple[Schema | None, Channel, Message]]:
        off, n = 0, len(data)
        unpack_head, unpack_message = _RECORD_HEAD.unpack_from, _MESSAGE_FIELDS.unpack_from
        while off < n:
            if n - off < _RECORD_HEAD.size:
                raise ValueError(f"its last record is cut ({n - off} bytes)")
            opcode, length = unpack_head(data, off)
            left = n - off - _RECORD_HEAD.size
            if length > left:
                raise ValueError(f"a {_opname(opcode)} record in it says {length} bytes where {left} remain")
            start = off + _RECORD_HEAD.size
            off = start + length
            if opcode == Opcode.MESSAGE and length >= _MESSAGE_FIELDS.size:
                # the hot path (nearly every record), parsed in place: the same fields as Message.read
                channel_id, sequence, log_time, publish_time = unpack_message(data, start)
                yield self._message(Message(channel_id=channel_id, sequence=sequence, log_time=log_time,
                                            publish_time=publish_time,
                                            data=data[start + _MESSAGE_FIELDS.size:off]))
            else:
                yield from self._record(opcode, data[start:off])

    def _message(self, message: Message) -> tuple[Schema | None, Channel, Message]:
        channel = self._channels.get(message.channel_id)
        if channel is None:
            raise ValueError(f"a message on channel {message.channel_id}, which the file has not defined")
        return self._schemas.get(channel.schema_id) if channel.schema_id else None, channel, message

    def _record(self, opcode: int, body: bytes) -> Iterator[tuple[Schema | None, Channel, Message]]:
        if opcode == Opcode.SCHEMA:
            schema = Schema.read(ReadDataStream(_Bounded(body, "schema record")))
            self._schemas[schema.id] = schema
        elif opcode == Opcode.CHANNEL:
            channel = Channel.read(ReadDataStream(_Bounded(body, "channel record")))
            if channel.schema_id != 0 and channel.schema_id not in self._schemas:
                raise ValueError(f"channel {channel.topic[:80]!r} names schema {channel.schema_id}, "
                                 "which the file has not defined")
            self._channels[channel.id] = channel
        elif opcode == Opcode.MESSAGE:
            if len(body) < _MESSAGE_FIELDS.size:
                raise ValueError(f"a message record of {len(body)} bytes (at least {_MESSAGE_FIELDS.size})")
            yield self._message(Message.read(ReadDataStream(_Bounded(body, "message record")), len(body)))
        # anything else (header, indexes, statistics, attachments, metadata): not needed here


def read_flight_log(path: str | Path) -> FlightLog:
    """Read ``path`` (module docstring). Raises FlightLogError for what cannot be replayed at all."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise FlightLogError(f"{p}: cannot read: {exc.strerror or exc}") from None
    if head != MCAP_MAGIC:
        raise FlightLogError(f"{p}: not an MCAP file (it starts with {head[:8]!r}, an MCAP file with "
                             f"{MCAP_MAGIC!r})")
    channels: dict[str, ChannelStats] = {}
    messages: dict[str, list[tuple[int, bytes]]] = {}
    inputs: list[dict] = []
    input_log_ns: list[int] = []
    run_info: dict | None = None
    notes: list[str] = []
    complete = True
    with open(p, "rb") as f:
        size = os.fstat(f.fileno()).st_size        # a file still being written is read as it was now
        records = _Records(f, size)
        try:
            for schema, channel, message in records:
                stats = channels.get(channel.topic)
                if stats is None:
                    name = schema.name if schema else ""
                    stats = channels[channel.topic] = ChannelStats(channel.topic, name)
                stats.add(message.log_time)
                if channel.message_encoding != "json":
                    continue
                topic = channel.topic
                if topic != INPUTS and topic != RUN_INFO:
                    # decoded when asked for (FlightLog.decoded): a replay needs only a few channels
                    messages.setdefault(topic, []).append((message.log_time, message.data))
                    continue
                try:
                    data = json.loads(message.data)
                except ValueError:
                    notes.append(f"{topic}: a message that is not JSON was skipped")
                    continue
                if topic == INPUTS:
                    if isinstance(data, dict):
                        inputs.append(data)
                        input_log_ns.append(message.log_time)
                    else:
                        notes.append(f"{topic}: a message that is not a JSON object was skipped")
                elif isinstance(data, dict):
                    run_info = data
        except MemoryError:
            raise FlightLogError(f"{p}: too large to read into memory (after {_count(channels)} "
                                 "messages)") from None
        except _DamageError as exc:
            complete = False
            notes.append(_recovered(exc.offset, size, exc.reason, channels))
        except Exception as exc:   # whatever else a damaged file raises is damage too
            complete = False
            notes.append(_recovered(records.offset, size, f"{type(exc).__name__}: {exc}", channels))
        else:
            complete = records.complete
    if run_info is None:
        found = ", ".join(sorted(channels)) or "no channels"
        raise FlightLogError(f"{p}: an MCAP file, but not a ground-station flight log: no {RUN_INFO} "
                             f"message (it has {found})")
    version = run_info.get("schema_version")
    if not isinstance(version, int) or version > SCHEMA_VERSION:
        raise FlightLogError(f"{p}: flight log schema version {version!r} is newer than this ground "
                             f"station reads ({SCHEMA_VERSION}): replay it with a newer version")
    for key, kind in (("config", dict), ("thrust_map", dict), ("mode", str)):
        if key not in run_info:
            raise FlightLogError(f"{p}: {RUN_INFO} has no {key!r}: the log cannot be replayed")
        if not isinstance(run_info[key], kind):
            what = "object" if kind is dict else "string"
            raise FlightLogError(f"{p}: {RUN_INFO} {key!r} is not a JSON {what}: the log cannot be replayed")
    if INPUTS not in channels:
        raise FlightLogError(f"{p}: no {INPUTS} channel: the log holds no pipeline inputs to replay "
                             f"(channels: {', '.join(sorted(channels))})")
    # the inputs must be the unbroken sequence the recorder numbered; a gap is named, not hidden
    seqs = [m.get("seq") for m in inputs]
    gaps = sum(1 for a, b in itertools.pairwise(seqs) if not (isinstance(a, int) and b == a + 1))
    if gaps:
        notes.append(f"{gaps} gap(s) in the input sequence: the recorder dropped messages; the replay "
                     "of the ticks after a gap may differ")
    log = FlightLog(p, run_info, inputs, messages, channels, complete, notes)
    log.input_log_ns = input_log_ns
    for _, note in log.decoded("/recorder"):
        if isinstance(note, dict):
            notes.append(f"recorder: {note.get('note', '')} ({note.get('dropped', 0)})")
    return log


def _count(channels: dict[str, ChannelStats]) -> int:
    return sum(c.messages for c in channels.values())


def _recovered(offset: int, size: int, reason: str, channels: dict[str, ChannelStats]) -> str:
    """The note for a log read up to damage: where, why, and how much came before it."""
    firsts = [c.first_ns for c in channels.values() if c.first_ns is not None]
    lasts = [c.last_ns for c in channels.values() if c.last_ns is not None]
    span = (max(lasts) - min(firsts)) / 1e9 if firsts and lasts else 0.0
    return (f"the file ends early or is damaged at byte {offset} of {size} ({reason}); the "
            f"{_count(channels)} messages before it ({span:.1f} s of recording, {offset / max(size, 1):.0%} "
            "of the file) were recovered")
