"""Reading a flight log (replay/log_schema.py), complete or cut short.

The non-seeking reader goes through the file front to back, so a log whose writer was killed
(no summary, an unfinished chunk) reads up to the last chunk that reached the disk; what was
recovered, and why the file ended, is in :attr:`FlightLog.notes`. A file that is not MCAP, an MCAP
from another program, a newer schema version or a missing channel raise :class:`FlightLogError`
naming what is wrong.
"""

from __future__ import annotations

import itertools
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from mcap.reader import NonSeekingReader

from replay.log_schema import INPUTS, RUN_INFO, SCHEMA_VERSION

MCAP_MAGIC = b"\x89MCAP0\r\n"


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

    @property
    def last_log_ns(self) -> int | None:
        ends = [c.last_ns for c in self.channels.values() if c.last_ns is not None]
        return max(ends) if ends else None


# the recorder's compact JSON: {"t":..,"state":"..","setpoint":[r,p,y,thrust] or null,...}
_SETPOINT_MEMBER = re.compile(rb'^\{"t":[^,]*,"state":"[a-z_]*","setpoint":(null|\[[^\]]*\])')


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
    run_info: dict | None = None
    notes: list[str] = []
    complete = True
    with open(p, "rb") as f:
        reader = NonSeekingReader(f, validate_crcs=True)
        try:
            for schema, channel, message in reader.iter_messages(log_time_order=False):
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
                    inputs.append(data)
                else:
                    run_info = data
        except Exception as exc:   # mcap, zstd, lz4 or struct errors: a damaged file, whatever raised
            if isinstance(exc, MemoryError):
                raise
            complete = False
            count = sum(c.messages for c in channels.values())
            notes.append(f"the file ends early or is damaged after {count} messages "
                         f"({type(exc).__name__}: {exc}); everything before that was recovered")
    if run_info is None:
        found = ", ".join(sorted(channels)) or "no channels"
        raise FlightLogError(f"{p}: an MCAP file, but not a ground-station flight log: no {RUN_INFO} "
                             f"message (it has {found})")
    version = run_info.get("schema_version")
    if not isinstance(version, int) or version > SCHEMA_VERSION:
        raise FlightLogError(f"{p}: flight log schema version {version!r} is newer than this ground "
                             f"station reads ({SCHEMA_VERSION}): replay it with a newer version")
    for key in ("config", "thrust_map", "mode"):
        if key not in run_info:
            raise FlightLogError(f"{p}: {RUN_INFO} has no {key!r}: the log cannot be replayed")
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
    for _, note in log.decoded("/recorder"):
        notes.append(f"recorder: {note.get('note', '')} ({note.get('dropped', 0)})")
    return log
