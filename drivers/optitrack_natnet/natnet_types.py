"""Typed NatNet messages: what :mod:`groundstation.drivers.optitrack_natnet.natnet_codec` decodes and encodes.

Everything here is a frozen dataclass (or an enum) and carries no behaviour beyond small derived
properties. Conventions, as on the wire (shared/reference/natnet.md §1):

* positions and sizes in **metres**, in Motive's streaming frame (Y-up by default, Z-up optional);
* quaternions as **(qx, qy, qz, qw)**, the wire order (natnet.md §1, §5.2), never reordered here;
* tick stamps in **server ticks** (the server's QueryPerformanceCounter); seconds = ticks divided by
  :attr:`ServerInfo.clock_frequency_hz` (natnet.md §7);
* ``timestamp`` in **seconds since Motive started**, a different clock from the ticks (natnet.md §5.5, §7).

Fields that a stream version does not carry are ``None`` (e.g. ``residual`` before NatNet 3.0), so a
caller can tell "absent in this version" from "zero". NaN and infinite values are kept as decoded:
validating a pose is the caller's job.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass, fields
from enum import IntEnum
from operator import itemgetter
from typing import Any, TypeVar

Vec3 = tuple[float, float, float]
"""x, y, z [m] in Motive's streaming frame."""

QuatXYZW = tuple[float, float, float, float]
"""A unit quaternion in wire order qx, qy, qz, qw (natnet.md §5.2)."""


_T = TypeVar("_T")


class _TupleRecord(tuple):
    """Storage of the frozen dataclasses the frame decoder builds by the thousand.

    :class:`RigidBody`, :class:`LabeledMarker` and :class:`FrameOfData` are ordinary frozen
    dataclasses (``dataclasses.fields``, ``replace``, ``asdict`` and ``FrozenInstanceError`` all
    work) whose fields live in the slots of a tuple instead of an instance ``__dict__``: the
    decoder builds one with a single ``tuple.__new__`` call, about a third cheaper per rigid body
    than a ``__dict__``-backed instance and several times cheaper than the generated ``__init__``
    (natnet_codec's speed target). A side effect: instances are also tuples of their field
    values (``len``, indexing, iteration). Equality and hashing are the dataclass's, by field.
    """

    __slots__ = ()

    def __getnewargs__(self) -> tuple[Any, ...]:  # pickle and copy call __new__(cls, *fields)
        return tuple(self)


def _tuple_backed(cls: type[_T]) -> type[_T]:
    """Make each dataclass field of ``cls`` a read-only property over its tuple slot."""
    for index, field in enumerate(fields(cls)):  # type: ignore[arg-type]
        setattr(cls, field.name, property(itemgetter(index), doc=f"field {field.name!r} (slot {index})"))
    return cls


class NatNetDecodeError(ValueError):
    """A datagram that is not a well-formed NatNet message for the given stream version.

    The one exception the decoder raises for bad input; the message names what was wrong and the
    byte offset from the start of the datagram (header included), e.g.
    ``"rigid body count -5 at offset 76"``.
    """


class MessageId(IntEnum):
    """NatNet message ids, decimal (natnet.md §3; T43 ``NAT_*``). 100 is decimal 100, not 0x100."""

    CONNECT = 0
    SERVERINFO = 1
    REQUEST = 2
    RESPONSE = 3
    REQUEST_MODELDEF = 4
    MODELDEF = 5
    REQUEST_FRAMEOFDATA = 6
    FRAMEOFDATA = 7
    MESSAGESTRING = 8
    DISCONNECT = 9
    KEEPALIVE = 10
    DISCONNECTBYTIMEOUT = 11
    ECHOREQUEST = 12
    ECHORESPONSE = 13
    DISCOVERY = 14
    UNRECOGNIZED_REQUEST = 100


class DescriptionType(IntEnum):
    """Data description types inside a MODELDEF (natnet.md §6)."""

    MARKER_SET = 0
    RIGID_BODY = 1
    SKELETON = 2
    FORCE_PLATE = 3
    DEVICE = 4
    CAMERA = 5
    ASSET = 6


_VERSION_RE = re.compile(r"^\s*(\d+)(?:\.(\d+))?(?:\.(\d+))?(?:\.(\d+))?\s*$")


@dataclass(frozen=True)
class NatNetVersion:
    """A 4-byte version ``major.minor.build.revision`` (natnet.md §1), ordered like a tuple.

    The codec chooses every layout from the *stream's* NatNet version (SERVERINFO's NatNetVersion
    or the answer to the ``Bitstream`` request), never from the Motive (app) version.
    Versions order against each other and against tuples (``v >= (4, 1)``); equality is between
    versions only, so that equal objects hash alike.
    """

    major: int
    minor: int
    build: int = 0
    revision: int = 0

    def __post_init__(self) -> None:
        for name in ("major", "minor", "build", "revision"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= 255:
                raise ValueError(f"NatNet version {name} must be an int in 0..255, got {value!r}")

    @classmethod
    def parse(cls, text: str) -> NatNetVersion:
        """``"4.1"``, ``"4.1.0"``, ``"4.1.0.0"`` or a ``Bitstream`` reply such as ``"Bitstream,4.1.0"``."""
        tail = text.rsplit(",", 1)[-1]
        match = _VERSION_RE.match(tail)
        if match is None:
            raise ValueError(f"not a NatNet version: {text!r}")
        parts = [int(p) if p is not None else 0 for p in match.groups()]
        return cls(*parts)

    @classmethod
    def from_bytes(cls, raw: bytes) -> NatNetVersion:
        """The 4-byte wire form (natnet.md §4.2)."""
        if len(raw) != 4:
            raise ValueError(f"a NatNet version is 4 bytes, got {len(raw)}")
        return cls(raw[0], raw[1], raw[2], raw[3])

    @classmethod
    def coerce(cls, value: NatNetVersion | str | tuple[int, ...] | list[int]) -> NatNetVersion:
        """Accept a :class:`NatNetVersion`, a string (see :meth:`parse`) or a tuple of 2-4 ints."""
        if isinstance(value, NatNetVersion):
            return value
        if isinstance(value, str):
            return cls.parse(value)
        if isinstance(value, tuple | list) and 2 <= len(value) <= 4:
            return cls(*value)
        raise ValueError(f"not a NatNet version: {value!r}")

    def as_tuple(self) -> tuple[int, int, int, int]:
        return (self.major, self.minor, self.build, self.revision)

    @staticmethod
    def _key(other: object) -> tuple[int, ...] | None:
        if isinstance(other, NatNetVersion):
            return other.as_tuple()
        if isinstance(other, tuple) and all(isinstance(x, int) for x in other):
            return (*other, 0, 0, 0, 0)[:4]
        return None

    def __lt__(self, other: object) -> bool:
        key = self._key(other)
        return NotImplemented if key is None else self.as_tuple() < key

    def __le__(self, other: object) -> bool:
        key = self._key(other)
        return NotImplemented if key is None else self.as_tuple() <= key

    def __gt__(self, other: object) -> bool:
        key = self._key(other)
        return NotImplemented if key is None else self.as_tuple() > key

    def __ge__(self, other: object) -> bool:
        key = self._key(other)
        return NotImplemented if key is None else self.as_tuple() >= key

    def to_bytes(self) -> bytes:
        return bytes((self.major, self.minor, self.build, self.revision))

    def at_least(self, major: int, minor: int = 0) -> bool:
        """True when this version is >= major.minor (build and revision ignored)."""
        return (self.major, self.minor) >= (major, minor)

    def __str__(self) -> str:
        return f"{self.major}.{self.minor}.{self.build}.{self.revision}"


# --------------------------------------------------------------------------------------------------
# Command channel (natnet.md §3, §4)
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Connect:
    """NAT_CONNECT from a client (natnet.md §4.1).

    Real clients send anything from 0 to 273 bytes, so every field after the name is optional:
    ``app_version``/``natnet_version`` need 264 bytes, ``subscribed_data_only`` 265,
    ``bitstream_version`` 269 (``0.0.0.0`` asks for the server's current version).
    """

    name: str = ""
    app_version: NatNetVersion | None = None
    natnet_version: NatNetVersion | None = None
    subscribed_data_only: bool | None = None
    bitstream_version: NatNetVersion | None = None


@dataclass(frozen=True)
class Discovery(Connect):
    """NAT_DISCOVERY: the CONNECT payload, broadcast to port 1510 (natnet.md §2, §3)."""


@dataclass(frozen=True)
class ServerInfo:
    """NAT_SERVERINFO (natnet.md §4.2): 264-byte payload in 2.x, 279 bytes from NatNet 3.0.

    ``app_name`` is read up to the first NUL of its 256-byte field (the rest can be garbage).
    The last four fields exist only from NatNet 3.0 and are ``None`` before.
    """

    app_name: str
    app_version: NatNetVersion
    natnet_version: NatNetVersion
    clock_frequency_hz: int | None = None
    """HighResClockFrequency [ticks/s] of the server; divide tick stamps by it."""
    data_port: int | None = None
    is_multicast: bool | None = None
    multicast_group: str | None = None
    """Dotted IPv4 address, e.g. ``"239.255.42.99"``."""


@dataclass(frozen=True)
class Request:
    """NAT_REQUEST: an ASCII command such as ``"FrameRate"`` or ``"Bitstream,4.1"`` (natnet.md §4.3)."""

    command: str


@dataclass(frozen=True)
class Response:
    """NAT_RESPONSE: the payload is kept raw because its type depends on the request (natnet.md §3).

    ``FrameRate`` and ``UnitsToMillimeters`` answer a float, most commands an int32 result, and
    ``Bitstream`` a NUL-terminated string.
    """

    raw: bytes

    def as_float(self) -> float:
        """The first 4 bytes as a little-endian f32 (``FrameRate``: ``00 00 f0 42`` = 120.0)."""
        if len(self.raw) < 4:
            raise NatNetDecodeError(f"response of {len(self.raw)} bytes is too short for a float (4)")
        return struct.unpack_from("<f", self.raw)[0]

    def as_int(self) -> int:
        """The first 4 bytes as a little-endian int32 (0 = success for most commands)."""
        if len(self.raw) < 4:
            raise NatNetDecodeError(f"response of {len(self.raw)} bytes is too short for an int32 (4)")
        return int.from_bytes(self.raw[:4], "little", signed=True)

    def as_string(self) -> str:
        """The payload up to the first NUL, UTF-8 with replacement characters."""
        end = self.raw.find(b"\x00")
        return (self.raw if end < 0 else self.raw[:end]).decode("utf-8", "replace")

    def as_version(self) -> NatNetVersion:
        """The answer to the ``Bitstream`` query (``"Bitstream,4.1.0"``, P43) as a version."""
        try:
            return NatNetVersion.parse(self.as_string())
        except ValueError as exc:
            raise NatNetDecodeError(f"response {self.as_string()!r} is not a version") from exc


@dataclass(frozen=True)
class RequestModelDef:
    """NAT_REQUEST_MODELDEF: empty payload (natnet.md §3)."""


@dataclass(frozen=True)
class RequestFrameOfData:
    """NAT_REQUEST_FRAMEOFDATA: empty payload, rarely used (natnet.md §3)."""


@dataclass(frozen=True)
class MessageString:
    """NAT_MESSAGESTRING: a NUL-terminated string from the server (natnet.md §3)."""

    text: str


@dataclass(frozen=True)
class Disconnect:
    """NAT_DISCONNECT: empty payload, sent by unicast clients (natnet.md §3)."""


@dataclass(frozen=True)
class KeepAlive:
    """NAT_KEEPALIVE: empty payload, sent on the command socket in unicast (natnet.md §2)."""


@dataclass(frozen=True)
class DisconnectByTimeout:
    """NAT_DISCONNECTBYTIMEOUT (11): defined by the SDK, sent by nobody (natnet.md §2)."""


@dataclass(frozen=True)
class EchoRequest:
    """NAT_ECHOREQUEST: a uint64 client stamp in any unit the client likes (natnet.md §3, §7)."""

    stamp: int


@dataclass(frozen=True)
class EchoResponse:
    """NAT_ECHORESPONSE: the echoed client stamp and the server's receive time [server ticks]."""

    client_stamp: int
    server_ticks: int


@dataclass(frozen=True)
class UnrecognizedRequest:
    """NAT_UNRECOGNIZED_REQUEST (100): the payload is unspecified (Motive 2.1 sent a stale buffer)."""

    raw: bytes = b""


# --------------------------------------------------------------------------------------------------
# Frame of mocap data (natnet.md §5)
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MarkerSet:
    """A named marker set of a frame: marker positions [m] (natnet.md §5.1 row 2)."""

    name: str
    positions: tuple[Vec3, ...] = ()


@_tuple_backed
@dataclass(frozen=True, init=False)
class RigidBody(_TupleRecord):
    """One rigid body of a frame, also used for skeleton bones and 4.1 asset bodies (natnet.md §5.2).

    ``id`` is the streaming ID (for bones ``skeleton_id << 16 | bone_id``). ``position`` [m] and
    ``quaternion_xyzw`` are exactly as on the wire. ``mean_error`` is the mean marker error [m].
    ``params`` is the uint16 flag word (bit 0 = tracking valid), ``None`` before NatNet 2.6.
    The three ``marker_*`` tuples are the per-body marker data that only NatNet < 3.0 sends.
    Tuple-backed (see :class:`_TupleRecord`).
    """

    __slots__ = ()

    id: int
    position: Vec3
    quaternion_xyzw: QuatXYZW
    mean_error: float = 0.0
    params: int | None = 1
    marker_positions: tuple[Vec3, ...] = ()
    marker_ids: tuple[int, ...] = ()
    marker_sizes: tuple[float, ...] = ()

    def __new__(
        cls,
        id: int,  # the NatNet field name
        position: Vec3,
        quaternion_xyzw: QuatXYZW,
        mean_error: float = 0.0,
        params: int | None = 1,
        marker_positions: tuple[Vec3, ...] = (),
        marker_ids: tuple[int, ...] = (),
        marker_sizes: tuple[float, ...] = (),
    ) -> RigidBody:
        return tuple.__new__(
            cls,
            (
                id,
                tuple(position),
                tuple(quaternion_xyzw),
                mean_error,
                params,
                tuple(marker_positions),
                tuple(marker_ids),
                tuple(marker_sizes),
            ),
        )

    @property
    def tracking_valid(self) -> bool | None:
        """params bit 0: the pose was tracked in this frame (when False it is stale; natnet.md §5.6).

        ``None`` when the stream carries no params (NatNet < 2.6).
        """
        params = self.params
        return None if params is None else (params & 1) == 1


@dataclass(frozen=True)
class Skeleton:
    """A skeleton of a frame: its id and bones (rigid bodies with ids ``id << 16 | bone``)."""

    id: int
    rigid_bodies: tuple[RigidBody, ...] = ()


@_tuple_backed
@dataclass(frozen=True, init=False)
class LabeledMarker(_TupleRecord):
    """A labeled (or point-cloud) marker of a frame (natnet.md §5.3); also a 4.1 asset marker.

    ``id`` is the raw int32: ``model_id`` in the high word, ``marker_id`` in the low word (for
    unlabeled markers model 0 and the point-cloud id, e.g. 0:50007). ``size`` [m]; ``params`` is the
    uint16 flag word (``None`` before 2.6); ``residual`` [m] is ``None`` before 3.0.
    Tuple-backed (see :class:`_TupleRecord`).
    """

    __slots__ = ()

    id: int
    position: Vec3
    size: float = 0.0
    params: int | None = 0
    residual: float | None = 0.0

    def __new__(
        cls,
        id: int,  # the NatNet field name
        position: Vec3,
        size: float = 0.0,
        params: int | None = 0,
        residual: float | None = 0.0,
    ) -> LabeledMarker:
        return tuple.__new__(cls, (id, tuple(position), size, params, residual))

    @staticmethod
    def make_id(model_id: int, marker_id: int) -> int:
        """The wire id of ``model_id:marker_id`` (both 0..65535) as a signed int32."""
        if not (0 <= model_id <= 0xFFFF and 0 <= marker_id <= 0xFFFF):
            raise ValueError(f"model and marker ids must be 0..65535, got {model_id}:{marker_id}")
        raw = (model_id << 16) | marker_id
        return raw - (1 << 32) if raw >= 1 << 31 else raw

    @property
    def model_id(self) -> int:
        """High word of ``id`` (the asset/model id; 0 for point-cloud markers)."""
        return (self.id >> 16) & 0xFFFF

    @property
    def marker_id(self) -> int:
        """Low word of ``id`` (the member id, or the point-cloud id)."""
        return self.id & 0xFFFF

    def _flag(self, bit: int) -> bool:
        return self.params is not None and bool(self.params & bit)

    @property
    def occluded(self) -> bool:
        return self._flag(0x01)

    @property
    def point_cloud_solved(self) -> bool:
        return self._flag(0x02)

    @property
    def model_solved(self) -> bool:
        return self._flag(0x04)

    @property
    def has_model(self) -> bool:
        return self._flag(0x08)

    @property
    def unlabeled(self) -> bool:
        return self._flag(0x10)

    @property
    def active(self) -> bool:
        return self._flag(0x20)


@dataclass(frozen=True)
class AnalogData:
    """Force-plate or device samples of one frame (natnet.md §5.1 rows 8-9).

    ``channels[c]`` is the tuple of sub-frame samples of channel ``c`` (units depend on the device).
    """

    id: int
    channels: tuple[tuple[float, ...], ...] = ()


@dataclass(frozen=True)
class Asset:
    """A NatNet 4.1 asset (trained markerset) of a frame (natnet.md §5.4).

    Asset rigid bodies have the 38-byte RB layout and asset markers the 26-byte 3.x labeled-marker
    layout (id, pos, size, params, residual: C41 ``UnpackAssetMarkerData`` and P43
    ``__unpack_asset_marker_data`` both read 26 bytes; natnet.md §5.4's "30 B" is a slip), so they
    reuse :class:`RigidBody` and :class:`LabeledMarker`.
    """

    id: int
    rigid_bodies: tuple[RigidBody, ...] = ()
    markers: tuple[LabeledMarker, ...] = ()


@_tuple_backed
@dataclass(frozen=True, init=False)
class FrameOfData(_TupleRecord):
    """NAT_FRAMEOFDATA (natnet.md §5): one mocap frame with every section and the suffix.

    Sections a version lacks are empty; suffix fields it lacks are ``None`` (natnet.md §5.1, §5.5):
    ``legacy_latency`` exists only before 3.0 (its content varies, don't interpret it),
    ``timestamp`` [s since Motive started] is absent in 2.5, f32 in 2.6, f64 from 2.7;
    the three ``*_ticks`` stamps [server ticks] exist from 3.0 (mid-exposure is 0 when the cameras
    cannot provide it); the precision (PTP) stamps exist from 4.1 (0 without a PTP source);
    ``params`` from 2.6 (b0 recording, b1 tracked models changed, b2 edit mode, b3 bitstream changed).
    Tuple-backed (see :class:`_TupleRecord`).
    """

    __slots__ = ()

    frame_number: int
    marker_sets: tuple[MarkerSet, ...] = ()
    unlabeled_markers: tuple[Vec3, ...] = ()
    """The deprecated legacy "other" marker list [m]."""
    rigid_bodies: tuple[RigidBody, ...] = ()
    skeletons: tuple[Skeleton, ...] = ()
    assets: tuple[Asset, ...] = ()
    labeled_markers: tuple[LabeledMarker, ...] = ()
    force_plates: tuple[AnalogData, ...] = ()
    devices: tuple[AnalogData, ...] = ()
    legacy_latency: float | None = None
    timecode: int = 0
    """SMPTE packed: hours b31..24, minutes b23..16, seconds b15..8, frame b7..0."""
    timecode_subframe: int = 0
    timestamp: float | None = None
    camera_mid_exposure_ticks: int | None = None
    camera_data_received_ticks: int | None = None
    transmit_ticks: int | None = None
    precision_timestamp_secs: int | None = None
    precision_timestamp_fraction: int | None = None
    params: int | None = None
    end_of_data: int = 0
    """The end-of-data tag, 0 in every real capture."""

    def __new__(
        cls,
        frame_number: int,
        marker_sets: tuple[MarkerSet, ...] = (),
        unlabeled_markers: tuple[Vec3, ...] = (),
        rigid_bodies: tuple[RigidBody, ...] = (),
        skeletons: tuple[Skeleton, ...] = (),
        assets: tuple[Asset, ...] = (),
        labeled_markers: tuple[LabeledMarker, ...] = (),
        force_plates: tuple[AnalogData, ...] = (),
        devices: tuple[AnalogData, ...] = (),
        legacy_latency: float | None = None,
        timecode: int = 0,
        timecode_subframe: int = 0,
        timestamp: float | None = None,
        camera_mid_exposure_ticks: int | None = None,
        camera_data_received_ticks: int | None = None,
        transmit_ticks: int | None = None,
        precision_timestamp_secs: int | None = None,
        precision_timestamp_fraction: int | None = None,
        params: int | None = None,
        end_of_data: int = 0,
    ) -> FrameOfData:
        return tuple.__new__(
            cls,
            (
                frame_number,
                tuple(marker_sets),
                tuple(unlabeled_markers),
                tuple(rigid_bodies),
                tuple(skeletons),
                tuple(assets),
                tuple(labeled_markers),
                tuple(force_plates),
                tuple(devices),
                legacy_latency,
                timecode,
                timecode_subframe,
                timestamp,
                camera_mid_exposure_ticks,
                camera_data_received_ticks,
                transmit_ticks,
                precision_timestamp_secs,
                precision_timestamp_fraction,
                params,
                end_of_data,
            ),
        )

    def rigid_body(self, rb_id: int) -> RigidBody | None:
        """The rigid body with streaming id ``rb_id``, or None."""
        for rb in self.rigid_bodies:
            if rb.id == rb_id:
                return rb
        return None

    def system_latency_s(self, clock_hz: float) -> float | None:
        """Mid-exposure to transmit [s] (natnet.md §7); None when mid-exposure is 0 or absent."""
        mid, tx = self.camera_mid_exposure_ticks, self.transmit_ticks
        if not mid or tx is None:
            return None
        return (tx - mid) / _positive(clock_hz)

    def software_latency_s(self, clock_hz: float) -> float | None:
        """Camera data received to transmit, Motive's processing time [s]; None before 3.0."""
        rx, tx = self.camera_data_received_ticks, self.transmit_ticks
        if rx is None or tx is None:
            return None
        return (tx - rx) / _positive(clock_hz)

    def camera_latency_s(self, clock_hz: float) -> float | None:
        """Mid-exposure to camera data received [s]; None when mid-exposure is 0 or absent."""
        mid, rx = self.camera_mid_exposure_ticks, self.camera_data_received_ticks
        if not mid or rx is None:
            return None
        return (rx - mid) / _positive(clock_hz)

    @property
    def timecode_hmsf(self) -> tuple[int, int, int, int]:
        """(hours, minutes, seconds, frame) of the SMPTE timecode (C41 ``DecodeTimecode``)."""
        tc = self.timecode
        return (tc >> 24) & 0xFF, (tc >> 16) & 0xFF, (tc >> 8) & 0xFF, tc & 0xFF

    def _flag(self, bit: int) -> bool:
        return self.params is not None and bool(self.params & bit)

    @property
    def is_recording(self) -> bool:
        return self._flag(0x01)

    @property
    def tracked_models_changed(self) -> bool:
        """Frame params b1: re-request the MODELDEF (natnet.md §5.6)."""
        return self._flag(0x02)

    @property
    def edit_mode(self) -> bool:
        """Frame params b2: Motive is in Edit mode (playback), not Live."""
        return self._flag(0x04)

    @property
    def bitstream_changed(self) -> bool:
        """Frame params b3: the bitstream version changed after a ``Bitstream,x.y`` request."""
        return self._flag(0x08)


def _positive(clock_hz: float) -> float:
    if not clock_hz > 0:
        raise ValueError(f"clock frequency must be > 0 Hz, got {clock_hz!r}")
    return clock_hz


# --------------------------------------------------------------------------------------------------
# Model definitions (natnet.md §6)
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MarkerSetDescription:
    """Type 0: a marker set's name and its marker names."""

    name: str
    marker_names: tuple[str, ...] = ()


@dataclass(frozen=True)
class RigidBodyDescription:
    """Type 1 (and skeleton bones, asset bodies): natnet.md §6 RBDesc.

    ``offset`` [m] is from the parent (``parent_id`` -1 = none). ``marker_positions`` [m, body
    frame] and ``marker_labels`` (required active labels, 0 = none) exist from NatNet 3.0,
    ``marker_names`` from 4.0; they are empty before.

    ``rotation_offset_xyzw`` (qx, qy, qz, qw, wire order) exists from NatNet 4.2, where it follows
    ``offset`` in every RBDesc, the bones of a skeleton and the bodies of an asset included: the SDK
    4.2 ``UnpackRigidBodyDescription`` reads it behind the gate "major > 4 or (4 and minor >= 2)"
    (whoenig/NatNetSDKCrossplatform a4627eb ``samples/PacketClient/PacketClient.cpp``; unchanged in
    SDK 4.3, c9d37e4, whose Python sample ``samples/PythonClient/NatNetClient.py`` reads it in
    ``__unpack_rigid_body_descript_4_2_to_current``), and ``include/NatNetTypes.h`` @a4627eb
    documents it as the "Quaternion rotational offset relative to parent for skeleton bones".
    ``None`` before 4.2 (absent on the wire, not the identity).
    """

    name: str
    id: int
    parent_id: int = -1
    offset: Vec3 = (0.0, 0.0, 0.0)
    marker_positions: tuple[Vec3, ...] = ()
    marker_labels: tuple[int, ...] = ()
    marker_names: tuple[str, ...] = ()
    rotation_offset_xyzw: QuatXYZW | None = None


@dataclass(frozen=True)
class SkeletonDescription:
    """Type 2: a skeleton and its bones (bone ``id`` = index, ``parent_id`` = parent bone)."""

    name: str
    id: int
    bones: tuple[RigidBodyDescription, ...] = ()


@dataclass(frozen=True)
class ForcePlateDescription:
    """Type 3 (NatNet >= 3.0): a force plate's geometry and calibration (natnet.md §6).

    ``width``/``length`` and ``origin``/``corners`` are in the plate's units as Motive sends them;
    ``calibration_matrix`` is 12 rows of 12 floats, ``corners`` 4 points.
    """

    id: int
    serial: str
    width: float
    length: float
    origin: Vec3
    calibration_matrix: tuple[tuple[float, ...], ...]
    corners: tuple[Vec3, ...]
    plate_type: int
    channel_data_type: int
    channel_names: tuple[str, ...] = ()


@dataclass(frozen=True)
class DeviceDescription:
    """Type 4 (NatNet >= 3.0): an analog device (natnet.md §6)."""

    id: int
    name: str
    serial: str
    device_type: int
    channel_data_type: int
    channel_names: tuple[str, ...] = ()


@dataclass(frozen=True)
class CameraDescription:
    """Type 5: a camera's name, position [m] and orientation (xyzw, wire order)."""

    name: str
    position: Vec3
    quaternion_xyzw: QuatXYZW


@dataclass(frozen=True)
class AssetMarkerDescription:
    """A marker of a 4.1 asset description: name, id, position [m], size [m], params."""

    name: str
    id: int
    position: Vec3
    size: float
    params: int


@dataclass(frozen=True)
class AssetDescription:
    """Type 6 (NatNet >= 4.1): an asset (1 = trained markerset), its bodies and markers."""

    name: str
    asset_type: int
    id: int
    rigid_bodies: tuple[RigidBodyDescription, ...] = ()
    markers: tuple[AssetMarkerDescription, ...] = ()


@dataclass(frozen=True)
class ModelDefinitions:
    """NAT_MODELDEF: the data descriptions, grouped by type, each group in wire order (natnet.md §6).

    From NatNet 4.1 every description carries its byte size, so descriptions of an unknown type are
    skipped (counted in ``skipped_unknown``). Before 4.1 an unknown type cannot be skipped: decoding
    stops there, ``stopped_at_unknown`` holds that type and the descriptions after it are missing.
    ``unknown_types`` lists every unknown type id met, in order.
    """

    marker_sets: tuple[MarkerSetDescription, ...] = ()
    rigid_bodies: tuple[RigidBodyDescription, ...] = ()
    skeletons: tuple[SkeletonDescription, ...] = ()
    force_plates: tuple[ForcePlateDescription, ...] = ()
    devices: tuple[DeviceDescription, ...] = ()
    cameras: tuple[CameraDescription, ...] = ()
    assets: tuple[AssetDescription, ...] = ()
    skipped_unknown: int = 0
    unknown_types: tuple[int, ...] = ()
    stopped_at_unknown: int | None = None

    @property
    def complete(self) -> bool:
        """False when decoding stopped at an unknown description type (NatNet < 4.1)."""
        return self.stopped_at_unknown is None

    def rigid_body_by_id(self, rb_id: int) -> RigidBodyDescription | None:
        for desc in self.rigid_bodies:
            if desc.id == rb_id:
                return desc
        return None

    def rigid_body_by_name(self, name: str) -> RigidBodyDescription | None:
        for desc in self.rigid_bodies:
            if desc.name == name:
                return desc
        return None


Message = (
    Connect
    | Discovery
    | ServerInfo
    | Request
    | Response
    | RequestModelDef
    | ModelDefinitions
    | RequestFrameOfData
    | FrameOfData
    | MessageString
    | Disconnect
    | KeepAlive
    | DisconnectByTimeout
    | EchoRequest
    | EchoResponse
    | UnrecognizedRequest
)
"""Every message :func:`~groundstation.drivers.optitrack_natnet.natnet_codec.decode_packet` can return."""
