"""Pure NatNet codec: datagram bytes to typed messages, and back for a simulated Motive server.

Written from the byte-level spec ``shared/reference/natnet.md`` (section numbers below are its
sections; source keys such as C41, P43, LMC are its table of sources) and checked against the real
Motive captures in ``shared/fixtures/natnet/``. No socket, no clock, no state: the caller passes the
**stream's** NatNet version (from SERVERINFO or the ``Bitstream`` reply, natnet.md §1) to every
version-dependent call, never the Motive version.

Supported versions: NatNet 3.0, 3.1, 4.0, 4.1 and 4.2 fully (decode and encode); 2.5-2.11 frames,
server info and model definitions as far as the version gates of natnet.md §5 and §8 describe them
(tested on the 2.5, 2.6, 2.7, 2.9 and 2.10 captures). Other versions (< 2.5, 3.2+, 4.3+, 5.x) raise
:class:`NatNetDecodeError` for frames and model definitions: ask the server for 4.2 (unicast:
``Bitstream,4.2``) instead.

NatNet 4.2 against 4.1 (``git diff 5a803c7 a4627eb -- samples/ include/`` in
whoenig/NatNetSDKCrossplatform: SDK 4.1.1 -> 4.2.0; PacketClient.cpp compared with its print
statements removed, which leaves only one new version gate): the **frame** layout is unchanged (no
frame-path gate mentions 4.2, the section byte counts, assets and precision stamps are the 4.1 ones),
and the **MODELDEF** gains one field, the f32[4] rotation offset after the position offset of every
rigid-body description (``UnpackRigidBodyDescription``, gate ``major > 4 || (major == 4 && minor >= 2)``),
which skeleton bones (``UnpackSkeletonDescription``) and asset bodies (``UnpackAssetDescription``)
share because they are parsed by the same function. Marker set, force plate, device, camera and asset
marker descriptions are unchanged. SDK 4.3 (c9d37e4) leaves PacketClient.cpp byte for byte as in 4.2
and ``include/NatNetTypes.h`` still says "version 4.2.0.0": 4.2 is the newest bitstream the SDK
samples know, and the 4.3 Python sample asks for 4.2 in its CONNECT (``NatNetClient.py``
``send_request``: ``tmp_version = [4, 2, 0, 0]``).

Robustness (natnet.md §1, §10 items 1 and 7): every malformed datagram raises
:class:`NatNetDecodeError` naming the field and the byte offset from the start of the datagram.
Counts are checked against the bytes left *before* anything is allocated, strings must end inside the
datagram, a FRAMEOFDATA parse must end exactly at the declared length, and in 4.1 every section's
and description's byte count must match what its items take. A datagram shorter than its header says
is rejected; trailing bytes are tolerated only on client requests (the official Python sample appends
a NUL to empty requests, natnet.md §3).

Speed: the frame decoder is "allocation-light": precompiled :class:`struct.Struct` objects,
``iter_unpack`` over whole sections, tuples for vectors, an empty section skipped with one
``startswith``, and the hot frozen dataclasses (RigidBody, LabeledMarker, FrameOfData) built with one
``tuple.__new__`` call each (they are tuple-backed, see ``natnet_types._TupleRecord``; a generated
``__init__`` costs one ``object.__setattr__`` per field). :func:`bench_decode` measures it.
"""

from __future__ import annotations

import dataclasses
import functools
import ipaddress
import math
import struct
import time
from collections.abc import Callable, Iterable, Sequence
from struct import Struct
from typing import Any

from groundstation.drivers.optitrack_natnet.natnet_types import (
    AnalogData,
    Asset,
    AssetDescription,
    AssetMarkerDescription,
    CameraDescription,
    Connect,
    DescriptionType,
    DeviceDescription,
    Disconnect,
    DisconnectByTimeout,
    Discovery,
    EchoRequest,
    EchoResponse,
    ForcePlateDescription,
    FrameOfData,
    KeepAlive,
    LabeledMarker,
    MarkerSet,
    MarkerSetDescription,
    Message,
    MessageId,
    MessageString,
    ModelDefinitions,
    NatNetDecodeError,
    NatNetVersion,
    Request,
    RequestFrameOfData,
    RequestModelDef,
    Response,
    RigidBody,
    RigidBodyDescription,
    ServerInfo,
    Skeleton,
    SkeletonDescription,
    UnrecognizedRequest,
    Vec3,
)

__all__ = [
    "HEADER_SIZE",
    "MAX_PAYLOAD",
    "SUPPORTED_VERSIONS",
    "NatNetDecodeError",
    "bench_decode",
    "decode_frame",
    "decode_header",
    "decode_model_definitions",
    "decode_packet",
    "encode_connect",
    "encode_disconnect",
    "encode_discovery",
    "encode_echo_request",
    "encode_echo_response",
    "encode_frame",
    "encode_keepalive",
    "encode_message_string",
    "encode_model_definitions",
    "encode_packet",
    "encode_request",
    "encode_request_frame_of_data",
    "encode_request_modeldef",
    "encode_response_float",
    "encode_response_int",
    "encode_response_string",
    "encode_server_info",
    "encode_unrecognized_request",
    "is_supported_version",
    "peek_frame_params",
]

HEADER_SIZE = 4
"""uint16 msg_id, uint16 n_data_bytes (natnet.md §3)."""

MAX_PAYLOAD = 0xFFFF
"""n_data_bytes is a uint16, so no payload can be larger (Motive's MAX_PACKETSIZE is 65503, T43)."""

SUPPORTED_VERSIONS: tuple[tuple[int, int], ...] = (
    (2, 5),
    (2, 6),
    (2, 7),
    (2, 8),
    (2, 9),
    (2, 10),
    (2, 11),
    (3, 0),
    (3, 1),
    (4, 0),
    (4, 1),
    (4, 2),
)
"""(major, minor) stream versions whose frame and MODELDEF layouts this codec knows."""

_NAME_FIELD = 256  # the fixed-width name of CONNECT/DISCOVERY/SERVERINFO (natnet.md §4.1, §4.2)
_SERVERINFO_2X = 264
_SERVERINFO_3X = 279

_HEADER = Struct("<HH")
_I32 = Struct("<i")
_I32X2 = Struct("<ii")
_I32X3 = Struct("<iii")
_U64 = Struct("<Q")
_U64X2 = Struct("<QQ")
_F32 = Struct("<f")
_VEC3 = Struct("<3f")
_POSE = Struct("<i7f")  # id, x, y, z, qx, qy, qz, qw: the head of every rigid body (natnet.md §5.2)
_RB38 = Struct("<i7ffH")  # >= 3.0 rigid body: pose, mean error, params (38 bytes, verified)
_ERR_PARAMS = Struct("<fH")
_LM26 = Struct("<i4fHf")  # >= 3.0 labeled marker: id, pos, size, params, residual (natnet.md §5.3)
_LM22 = Struct("<i4fH")  # 2.6 .. 2.x: no residual
_LM20 = Struct("<i4f")  # 2.3 .. 2.5: no params
_RBDESC_HEAD = Struct("<ii3f")  # id, parent id, offset (natnet.md §6 RBDesc)
_QUAT = Struct("<4f")  # the 4.2 RBDesc rotation offset qx, qy, qz, qw (C42 UnpackRigidBodyDescription)
_CAMERA = Struct("<7f")
_ASSET_MARKER_DESC = Struct("<i3ffH")
_FORCE_PLATE_DESC = Struct("<2f3f144f12f")  # width, length, origin, 12x12 calibration, 4x3 corners
_SERVERINFO_TAIL = Struct("<QHB4s")  # clock, data port, is multicast, group (natnet.md §4.2)
_PARAMS_TAIL = Struct("<Hi")

# Client-to-server messages: trailing bytes after the declared payload are tolerated (natnet.md §3).
_CLIENT_IDS = frozenset(
    {
        MessageId.CONNECT,
        MessageId.REQUEST,
        MessageId.REQUEST_MODELDEF,
        MessageId.REQUEST_FRAMEOFDATA,
        MessageId.DISCONNECT,
        MessageId.KEEPALIVE,
        MessageId.DISCONNECTBYTIMEOUT,
        MessageId.ECHOREQUEST,
        MessageId.DISCOVERY,
    }
)

_tnew = tuple.__new__  # builds the tuple-backed RigidBody, LabeledMarker, FrameOfData in one C call
_E: tuple = ()


# ==================================================================================================
# Version layouts
# ==================================================================================================


class _Layout:
    """Which fields a stream version carries: natnet.md §5.1-§5.5 (frames) and §6, §8 (MODELDEF)."""

    __slots__ = (
        "assets",
        "desc_marker_names",
        "desc_markers",
        "desc_rotation",
        "desc_types",
        "devices",
        "empty_section",
        "force_plates",
        "frame_params",
        "labeled",
        "legacy_latency",
        "lm",
        "modern",
        "precision",
        "rb_min",
        "rb_params",
        "sized",
        "skeletons",
        "suffix",
        "suffix_fields",
        "timestamp",
        "version",
    )

    def __init__(self, version: NatNetVersion) -> None:
        v = (version.major, version.minor)
        self.version = version
        self.modern = v >= (3, 0)  # 38-byte rigid bodies (no per-RB markers, §5.2), tick stamps
        self.sized = v >= (4, 1)  # int32 byte count after every section count (§5.1, C41 UnpackDataSize)
        self.empty_section = b"\x00" * (8 if self.sized else 4)  # count 0 (and byte count 0)
        self.rb_params = v >= (2, 6)
        self.skeletons = v >= (2, 1)
        self.assets = v >= (4, 1)
        self.labeled = v >= (2, 3)
        self.force_plates = v >= (2, 9)
        self.devices = v >= (2, 11)
        self.legacy_latency = v < (3, 0)
        self.timestamp = "d" if v >= (2, 7) else ("f" if v >= (2, 6) else None)
        self.precision = v >= (4, 1)
        self.frame_params = v >= (2, 6)
        if v >= (3, 0):
            self.lm = _LM26
        elif v >= (2, 6):
            self.lm = _LM22
        else:
            self.lm = _LM20
        # The smallest rigid body: 38 bytes from 3.0; before, pose + marker count + error (+ params).
        self.rb_min = 38 if self.modern else 32 + 4 + 4 + (2 if self.rb_params else 0)
        fields: list[tuple[str, str]] = []
        if self.legacy_latency:
            fields.append(("legacy_latency", "f"))
        fields += [("timecode", "I"), ("timecode_subframe", "I")]
        if self.timestamp is not None:
            fields.append(("timestamp", self.timestamp))
        if self.modern:
            fields += [
                ("camera_mid_exposure_ticks", "Q"),
                ("camera_data_received_ticks", "Q"),
                ("transmit_ticks", "Q"),
            ]
        if self.precision:
            fields += [("precision_timestamp_secs", "I"), ("precision_timestamp_fraction", "I")]
        if self.frame_params:
            fields.append(("params", "H"))
        fields.append(("end_of_data", "i"))
        self.suffix_fields = tuple(name for name, _ in fields)
        self.suffix = Struct("<" + "".join(fmt for _, fmt in fields))
        self.desc_markers = v >= (3, 0)  # marker positions and active labels in RBDesc (§6)
        self.desc_marker_names = v >= (4, 0)
        # 4.2: RBDesc rotation offset after the position offset (PacketClient.cpp @a4627eb); the
        # frame layout of 4.2 is the 4.1 one, so no frame gate changes.
        self.desc_rotation = v >= (4, 2)
        types = {DescriptionType.MARKER_SET, DescriptionType.RIGID_BODY, DescriptionType.SKELETON}
        if v >= (3, 0):
            # Force plate/device bodies are gated on >= 3.0 in C41; cameras appear in 3.0 streams
            # (modeldef_packet_v3_2.bin). Their 2.x layout is undocumented, so 2.x stops on them.
            types |= {DescriptionType.FORCE_PLATE, DescriptionType.DEVICE, DescriptionType.CAMERA}
        if v >= (4, 1):
            types.add(DescriptionType.ASSET)
        self.desc_types = frozenset(int(t) for t in types)


_LAYOUTS: dict[Any, _Layout] = {}


def is_supported_version(version: NatNetVersion | str | tuple[int, ...]) -> bool:
    """True when frames and MODELDEFs of this stream version can be decoded and encoded."""
    try:
        v = NatNetVersion.coerce(version)
    except ValueError:
        return False
    return (v.major, v.minor) in SUPPORTED_VERSIONS


def _layout(version: Any) -> _Layout:
    """The layout of a stream version, cached; NatNetDecodeError for an unsupported version."""
    try:
        lay = _LAYOUTS.get(version)
    except TypeError:  # an unhashable "version" such as a list
        lay = None
    if lay is not None:
        return lay
    if version is None:
        raise NatNetDecodeError("frames and model definitions need the stream's NatNet version")
    try:
        v = NatNetVersion.coerce(version)
    except (TypeError, ValueError) as exc:
        raise NatNetDecodeError(f"not a NatNet version: {version!r}") from exc
    if (v.major, v.minor) not in SUPPORTED_VERSIONS:
        raise NatNetDecodeError(
            f"NatNet {v.major}.{v.minor} streams are not supported (supported: 2.5-2.11, 3.0, 3.1, "
            "4.0, 4.1, 4.2); request 4.2 with Bitstream,4.2 (unicast)"
        )
    lay = _Layout(v)
    if isinstance(version, NatNetVersion | tuple | str):  # immutable keys only
        if len(_LAYOUTS) > 64:  # keys are caller objects; keep the cache bounded
            _LAYOUTS.clear()
        _LAYOUTS[version] = lay
    return lay


# ==================================================================================================
# Decoding helpers (offsets are from the start of the datagram, header included)
# ==================================================================================================


def _short(what: str, need: int, off: int, end: int) -> NatNetDecodeError:
    return NatNetDecodeError(
        f"{what} runs past the end of the datagram (needs {need} bytes at {off}, {max(end - off, 0)} left)"
    )


def _count(data: bytes, off: int, end: int, what: str, min_item: int, sized: bool) -> tuple[int, int, int]:
    """Read a section count (and, in 4.1, its byte count); return (n, offset after, section end).

    The count is rejected when negative or when ``n * min_item`` bytes cannot fit, before anything
    is allocated. Without a byte count the returned section end is -1.
    """
    if sized:
        if end - off < 8:
            raise _short(f"{what} count and byte count", 8, off, end)
        n, nbytes = _I32X2.unpack_from(data, off)
        if n < 0:
            raise NatNetDecodeError(f"{what} count {n} at offset {off}")
        if nbytes < 0 or nbytes > end - off - 8:
            raise NatNetDecodeError(
                f"{what} byte count {nbytes} at offset {off + 4} does not fit the datagram "
                f"({end - off - 8} bytes left)"
            )
        off += 8
        if n * min_item > nbytes:
            raise NatNetDecodeError(
                f"{what} section of {n} items needs at least {n * min_item} bytes at {off}, "
                f"but its byte count is {nbytes}"
            )
        return n, off, off + nbytes
    if end - off < 4:
        raise _short(f"{what} count", 4, off, end)
    n = _I32.unpack_from(data, off)[0]
    if n < 0:
        raise NatNetDecodeError(f"{what} count {n} at offset {off}")
    off += 4
    if n * min_item > end - off:
        raise _short(f"{what} section", n * min_item, off, end)
    return n, off, -1


def _inner_count(data: bytes, off: int, end: int, what: str, min_item: int) -> tuple[int, int]:
    """A count inside an item (never followed by a byte count)."""
    if end - off < 4:
        raise _short(f"{what} count", 4, off, end)
    n = _I32.unpack_from(data, off)[0]
    if n < 0:
        raise NatNetDecodeError(f"{what} count {n} at offset {off}")
    off += 4
    if n * min_item > end - off:
        raise _short(f"{what} list", n * min_item, off, end)
    return n, off


def _check_section(what: str, start: int, off: int, sec_end: int) -> None:
    if sec_end >= 0 and off != sec_end:
        raise NatNetDecodeError(
            f"{what} section at offset {start} declares {sec_end - start} bytes but its items take "
            f"{off - start}"
        )


def _cstr(data: bytes, off: int, end: int, what: str) -> tuple[str, int]:
    """A NUL-terminated string, UTF-8 with replacement characters (natnet.md §1, TS PR #5)."""
    nul = data.find(b"\x00", off, end)
    if nul < 0:
        raise NatNetDecodeError(f"{what} at offset {off} has no NUL terminator before offset {end}")
    return data[off:nul].decode("utf-8", "replace"), nul + 1


def _fixed_name(payload: bytes) -> str:
    """A 256-byte name field read up to its first NUL; the rest may be garbage (natnet.md §4.2)."""
    field = payload[:_NAME_FIELD]
    nul = field.find(b"\x00")
    return (field if nul < 0 else field[:nul]).decode("utf-8", "replace")


def _vec3s(data: bytes, off: int, n: int) -> tuple[tuple[Vec3, ...], int]:
    stop = off + 12 * n
    return tuple(_VEC3.iter_unpack(data[off:stop])), stop


def decode_header(datagram: bytes | bytearray | memoryview) -> tuple[int, int]:
    """(msg_id, n_data_bytes) of a datagram, checked against its length (natnet.md §3).

    Raises :class:`NatNetDecodeError` when the datagram is shorter than 4 bytes or than its header
    says. Trailing bytes are not checked here.
    """
    if type(datagram) is not bytes:
        datagram = _as_bytes(datagram)
    size = len(datagram)
    if size < HEADER_SIZE:
        raise NatNetDecodeError(f"datagram of {size} bytes is shorter than the {HEADER_SIZE}-byte header")
    msg_id, n = _HEADER.unpack_from(datagram, 0)
    if size < HEADER_SIZE + n:
        raise NatNetDecodeError(
            f"datagram of {size} bytes is shorter than its header says ({HEADER_SIZE} + {n} bytes)"
        )
    return msg_id, n


def _as_bytes(datagram: bytes | bytearray | memoryview) -> bytes:
    if type(datagram) is bytes:
        return datagram
    try:
        return memoryview(datagram).tobytes()  # not bytes(x): bytes(12345) would be 12345 zeros
    except TypeError as exc:
        raise NatNetDecodeError(f"a datagram must be bytes-like, got {type(datagram).__name__}") from exc


def _server_datagram(data: bytes, expected_id: int, what: str) -> None:
    """Header checks for a server message: the id, and the length exactly 4 + n_data_bytes."""
    msg_id, n = decode_header(data)
    if msg_id != expected_id:
        raise NatNetDecodeError(f"expected a {what} (message id {expected_id}), got message id {msg_id}")
    if len(data) != HEADER_SIZE + n:
        raise NatNetDecodeError(
            f"{what} datagram has {len(data) - HEADER_SIZE - n} bytes after its declared {n}-byte payload"
        )


# ==================================================================================================
# FRAMEOFDATA (natnet.md §5)
# ==================================================================================================


def peek_frame_params(datagram: bytes | bytearray | memoryview) -> int:
    """The frame params word without parsing: the uint16 at ``len - 6`` (natnet.md §5.5, C41 ``Unpack``).

    Lets a client see bit 3 (bitstream version changed) before it decodes with a possibly stale
    layout (natnet.md §5.6).
    """
    data = _as_bytes(datagram)
    _server_datagram(data, MessageId.FRAMEOFDATA, "FRAMEOFDATA")
    if len(data) < HEADER_SIZE + 6:
        raise _short("FRAMEOFDATA params and end tag", 6, HEADER_SIZE, len(data))
    return _PARAMS_TAIL.unpack_from(data, len(data) - 6)[0]


def decode_frame(
    datagram: bytes | bytearray | memoryview, version: NatNetVersion | tuple[int, ...] | str
) -> FrameOfData:
    """Decode a whole NAT_FRAMEOFDATA datagram (header included) in the layout of ``version``.

    The parse must end exactly at the declared length (natnet.md §5.5: "A correct parse ends exactly
    at len"), which is what catches a frame decoded with the wrong version's layout.
    """
    # One-entry identity cache: a client passes the same version object for every frame.
    last = _last_layout
    lay = last[1] if version is last[0] else _remember_layout(version)
    data = datagram if type(datagram) is bytes else _as_bytes(datagram)
    size = len(data)
    if (
        size < HEADER_SIZE
        or _HEADER.unpack_from(data)[0] != 7  # MessageId.FRAMEOFDATA, as a plain int for speed
        or (size != HEADER_SIZE + _HEADER.unpack_from(data)[1])
    ):
        _server_datagram(data, MessageId.FRAMEOFDATA, "FRAMEOFDATA")  # raises with the reason
    try:
        return _frame(data, lay)
    except NatNetDecodeError:
        raise
    except Exception as exc:  # pragma: no cover
        # Unreachable when the explicit checks are complete (the fuzz tests assert that it never
        # fires); kept so that a client's receive loop can rely on one exception type.
        raise NatNetDecodeError(f"internal decoder error on a FRAMEOFDATA: {exc!r}") from exc


_last_layout: tuple[Any, Any] = (object(), None)  # a key no caller can pass


def _remember_layout(version: Any) -> _Layout:
    global _last_layout
    lay = _layout(version)
    if isinstance(version, NatNetVersion | tuple | str):  # immutable keys only
        _last_layout = (version, lay)  # one binding, so threads never see a mismatched pair
    return lay


def _rigid_bodies(data: bytes, off: int, end: int, n: int, lay: _Layout, what: str) -> tuple[tuple, int]:
    """``n`` rigid bodies at ``off`` (natnet.md §5.2); the count was already checked against rb_min."""
    if lay.modern:
        stop = off + 38 * n
        # RigidBody fields in order: id, position, quaternion, mean error, params, 3 x no markers.
        return (
            tuple(
                [
                    _tnew(RigidBody, (rb_id, (x, y, z), (qx, qy, qz, qw), err, params, _E, _E, _E))
                    for rb_id, x, y, z, qx, qy, qz, qw, err, params in _RB38.iter_unpack(data[off:stop])
                ]
            ),
            stop,
        )
    # NatNet 2.x: pose, int32 m, m x f32[3], m x int32 ids, m x f32 sizes, mean error, [params].
    # Skeleton bones carry the same (empty) marker block: verified on the 2.10 capture.
    out = []
    tail = 6 if lay.rb_params else 4
    for _ in range(n):
        if end - off < 36:
            raise _short(what, 36, off, end)
        pose = _POSE.unpack_from(data, off)
        m, off = _inner_count(data, off + 32, end, f"{what} marker", 20)
        positions, off = _vec3s(data, off, m)
        ids = struct.unpack_from(f"<{m}i", data, off)
        off += 4 * m
        sizes = struct.unpack_from(f"<{m}f", data, off)
        off += 4 * m
        if end - off < tail:
            raise _short(f"{what} mean error", tail, off, end)
        if lay.rb_params:
            err, params = _ERR_PARAMS.unpack_from(data, off)
        else:
            err, params = _F32.unpack_from(data, off)[0], None
        off += tail
        out.append(RigidBody(pose[0], pose[1:4], pose[4:8], err, params, positions, ids, sizes))
    return tuple(out), off


def _labeled_markers(data: bytes, off: int, n: int, lay_lm: Struct) -> tuple[tuple, int]:
    """``n`` labeled markers in the layout ``lay_lm`` (26, 22 or 20 bytes; natnet.md §5.3)."""
    stop = off + lay_lm.size * n
    items = lay_lm.iter_unpack(data[off:stop])
    # LabeledMarker fields in order: id, position, size, params, residual.
    if lay_lm is _LM26:
        out = [_tnew(LabeledMarker, (i, (x, y, z), size, p, r)) for i, x, y, z, size, p, r in items]
    elif lay_lm is _LM22:
        out = [_tnew(LabeledMarker, (i, (x, y, z), size, p, None)) for i, x, y, z, size, p in items]
    else:
        out = [_tnew(LabeledMarker, (i, (x, y, z), size, None, None)) for i, x, y, z, size in items]
    return tuple(out), stop


def _analog(data: bytes, off: int, end: int, n: int, what: str) -> tuple[tuple[AnalogData, ...], int]:
    """Force plates or devices: n x {int32 id; int32 nch; nch x {int32 nf; nf x f32}} (natnet.md §5.1)."""
    out = []
    for _ in range(n):
        if end - off < 8:
            raise _short(what, 8, off, end)
        item_id = _I32.unpack_from(data, off)[0]
        nch, off = _inner_count(data, off + 4, end, f"{what} channel", 4)
        channels = []
        for _ in range(nch):
            nf, off = _inner_count(data, off, end, f"{what} sample", 4)
            channels.append(struct.unpack_from(f"<{nf}f", data, off))
            off += 4 * nf
        out.append(AnalogData(item_id, tuple(channels)))
    return tuple(out), off


def _marker_sets(data: bytes, off: int, limit: int, n: int) -> tuple[tuple[MarkerSet, ...], int]:
    sets = []
    for _ in range(n):
        name, off = _cstr(data, off, limit, "marker set name")
        m, off = _inner_count(data, off, limit, "marker set marker", 12)
        positions, off = _vec3s(data, off, m)
        sets.append(MarkerSet(name, positions))
    return tuple(sets), off


def _skeletons(data: bytes, off: int, limit: int, n: int, lay: _Layout) -> tuple[tuple[Skeleton, ...], int]:
    skels = []
    for _ in range(n):
        if limit - off < 4:
            raise _short("skeleton id", 4, off, limit)
        skel_id = _I32.unpack_from(data, off)[0]
        nrb, off = _inner_count(data, off + 4, limit, "skeleton bone", lay.rb_min)
        bones, off = _rigid_bodies(data, off, limit, nrb, lay, "skeleton bone")
        skels.append(Skeleton(skel_id, bones))
    return tuple(skels), off


def _assets(data: bytes, off: int, limit: int, n: int, lay: _Layout) -> tuple[tuple[Asset, ...], int]:
    """n x {int32 id; int32 nrb; nrb x RB38; int32 nm; nm x marker26} (natnet.md §5.4)."""
    items = []
    for _ in range(n):
        if limit - off < 4:
            raise _short("asset id", 4, off, limit)
        asset_id = _I32.unpack_from(data, off)[0]
        nrb, off = _inner_count(data, off + 4, limit, "asset rigid body", 38)
        bodies, off = _rigid_bodies(data, off, limit, nrb, lay, "asset rigid body")
        nm, off = _inner_count(data, off, limit, "asset marker", _LM26.size)
        markers, off = _labeled_markers(data, off, nm, _LM26)
        items.append(Asset(asset_id, bodies, markers))
    return tuple(items), off


def _frame(data: bytes, lay: _Layout) -> FrameOfData:
    """Parse the payload of a FRAMEOFDATA whose header was checked (len == 4 + n_data_bytes).

    Each section starts with a fast path: an empty section (count 0, and byte count 0 in 4.1) is
    recognised with one ``startswith`` and skipped, because most sections of a drone-room frame are
    empty. Anything else goes through :func:`_count`, which validates before allocating.
    """
    end = len(data)
    if end < 8:
        raise _short("frame number", 4, 4, end)
    frame_number = _I32.unpack_from(data, 4)[0]
    sized = lay.sized
    zero = lay.empty_section
    width = len(zero)
    off = 8

    # 2. marker sets: n x {cstr name; int32 m; m x f32[3]}
    marker_sets: tuple = ()
    if data.startswith(zero, off):
        off += width
    else:
        n, off, sec_end = _count(data, off, end, "marker set", 5, sized)
        start = off
        marker_sets, off = _marker_sets(data, off, sec_end if sized else end, n)
        _check_section("marker set", start, off, sec_end)

    # 3. legacy "other" markers: n x f32[3]
    unlabeled: tuple = ()
    if data.startswith(zero, off):
        off += width
    else:
        n, off, sec_end = _count(data, off, end, "legacy marker", 12, sized)
        start = off
        unlabeled, off = _vec3s(data, off, n)
        _check_section("legacy marker", start, off, sec_end)

    # 4. rigid bodies (natnet.md §5.2)
    rigid_bodies: tuple = ()
    if data.startswith(zero, off):
        off += width
    else:
        n, off, sec_end = _count(data, off, end, "rigid body", lay.rb_min, sized)
        start = off
        rigid_bodies, off = _rigid_bodies(data, off, sec_end if sized else end, n, lay, "rigid body")
        _check_section("rigid body", start, off, sec_end)

    # 5. skeletons (>= 2.1): n x {int32 id; int32 nrb; nrb x RB}
    skeletons: tuple = ()
    if not lay.skeletons:
        pass
    elif data.startswith(zero, off):
        off += width
    else:
        n, off, sec_end = _count(data, off, end, "skeleton", 8, sized)
        start = off
        skeletons, off = _skeletons(data, off, sec_end if sized else end, n, lay)
        _check_section("skeleton", start, off, sec_end)

    # 6. assets (>= 4.1, always sized)
    assets: tuple = ()
    if not lay.assets:
        pass
    elif data.startswith(zero, off):
        off += width
    else:
        n, off, sec_end = _count(data, off, end, "asset", 12, sized)
        start = off
        assets, off = _assets(data, off, sec_end, n, lay)
        _check_section("asset", start, off, sec_end)

    # 7. labeled markers (>= 2.3; natnet.md §5.3)
    labeled: tuple = ()
    if not lay.labeled:
        pass
    elif data.startswith(zero, off):
        off += width
    else:
        n, off, sec_end = _count(data, off, end, "labeled marker", lay.lm.size, sized)
        start = off
        labeled, off = _labeled_markers(data, off, n, lay.lm)
        _check_section("labeled marker", start, off, sec_end)

    # 8. force plates (>= 2.9) and 9. devices (>= 2.11)
    force_plates: tuple = ()
    if not lay.force_plates:
        pass
    elif data.startswith(zero, off):
        off += width
    else:
        n, off, sec_end = _count(data, off, end, "force plate", 8, sized)
        start = off
        force_plates, off = _analog(data, off, sec_end if sized else end, n, "force plate")
        _check_section("force plate", start, off, sec_end)
    devices: tuple = ()
    if not lay.devices:
        pass
    elif data.startswith(zero, off):
        off += width
    else:
        n, off, sec_end = _count(data, off, end, "device", 8, sized)
        start = off
        devices, off = _analog(data, off, sec_end if sized else end, n, "device")
        _check_section("device", start, off, sec_end)

    # 10. suffix (natnet.md §5.5)
    suffix = lay.suffix
    if end - off != suffix.size:
        if end - off < suffix.size:
            raise _short("frame suffix", suffix.size, off, end)
        raise NatNetDecodeError(
            f"FRAMEOFDATA parse ends at offset {off + suffix.size} but the datagram is {end} bytes "
            f"({end - off - suffix.size} bytes left over): wrong NatNet version?"
        )
    values = suffix.unpack_from(data, off)
    # FrameOfData fields in order (checked at import by _FRAME_FIELDS).
    if lay.modern:
        if sized:
            timecode, subframe, stamp, mid, received, transmit, psecs, pfrac, params, eod = values
        else:
            timecode, subframe, stamp, mid, received, transmit, params, eod = values
            psecs = pfrac = None
        return _tnew(
            FrameOfData,
            (
                frame_number, marker_sets, unlabeled, rigid_bodies, skeletons, assets, labeled,
                force_plates, devices, None, timecode, subframe, stamp, mid, received, transmit,
                psecs, pfrac, params, eod,
            ),
        )  # fmt: skip
    fields: dict[str, Any] = dict.fromkeys(_FRAME_FIELDS)
    fields.update(
        frame_number=frame_number,
        marker_sets=marker_sets,
        unlabeled_markers=unlabeled,
        rigid_bodies=rigid_bodies,
        skeletons=skeletons,
        assets=assets,
        labeled_markers=labeled,
        force_plates=force_plates,
        devices=devices,
    )
    fields.update(zip(lay.suffix_fields, values, strict=True))
    return _tnew(FrameOfData, tuple(fields.values()))


_FRAME_FIELDS = (
    "frame_number", "marker_sets", "unlabeled_markers", "rigid_bodies", "skeletons", "assets",
    "labeled_markers", "force_plates", "devices", "legacy_latency", "timecode", "timecode_subframe",
    "timestamp", "camera_mid_exposure_ticks", "camera_data_received_ticks", "transmit_ticks",
    "precision_timestamp_secs", "precision_timestamp_fraction", "params", "end_of_data",
)  # fmt: skip
# The decoder builds these tuple-backed types positionally: fail at import if a field moves.
if (
    tuple(f.name for f in dataclasses.fields(FrameOfData)) != _FRAME_FIELDS
    or tuple(f.name for f in dataclasses.fields(RigidBody))[:5]
    != ("id", "position", "quaternion_xyzw", "mean_error", "params")
    or tuple(f.name for f in dataclasses.fields(LabeledMarker))
    != ("id", "position", "size", "params", "residual")
):  # pragma: no cover
    raise ImportError("natnet_types field order changed: update the positional builders in natnet_codec")


# ==================================================================================================
# MODELDEF (natnet.md §6)
# ==================================================================================================


def decode_model_definitions(
    datagram: bytes | bytearray | memoryview, version: NatNetVersion | tuple[int, ...] | str
) -> ModelDefinitions:
    """Decode a whole NAT_MODELDEF datagram (header included) in the layout of ``version``."""
    lay = _layout(version)
    data = _as_bytes(datagram)
    _server_datagram(data, MessageId.MODELDEF, "MODELDEF")
    try:
        return _model_definitions(data, lay)
    except NatNetDecodeError:
        raise
    except Exception as exc:  # pragma: no cover - see decode_frame
        raise NatNetDecodeError(f"internal decoder error on a MODELDEF: {exc!r}") from exc


def _rb_description_min(lay: _Layout) -> int:
    return 1 + _RBDESC_HEAD.size + (_QUAT.size if lay.desc_rotation else 0) + (4 if lay.desc_markers else 0)


def _rb_description(
    data: bytes, off: int, end: int, lay: _Layout, what: str
) -> tuple[RigidBodyDescription, int]:
    name, off = _cstr(data, off, end, f"{what} name")
    if end - off < _RBDESC_HEAD.size:
        raise _short(f"{what} id, parent and offset", _RBDESC_HEAD.size, off, end)
    rb_id, parent, ox, oy, oz = _RBDESC_HEAD.unpack_from(data, off)
    off += _RBDESC_HEAD.size
    rotation = None
    if lay.desc_rotation:
        if end - off < _QUAT.size:
            raise _short(f"{what} rotation offset", _QUAT.size, off, end)
        rotation = _QUAT.unpack_from(data, off)
        off += _QUAT.size
    positions: tuple = ()
    labels: tuple = ()
    names: tuple = ()
    if lay.desc_markers:
        per_marker = 16 + (1 if lay.desc_marker_names else 0)
        m, off = _inner_count(data, off, end, f"{what} marker", per_marker)
        positions, off = _vec3s(data, off, m)
        labels = struct.unpack_from(f"<{m}i", data, off)
        off += 4 * m
        if lay.desc_marker_names:
            marker_names = []
            for _ in range(m):
                marker_name, off = _cstr(data, off, end, f"{what} marker name")
                marker_names.append(marker_name)
            names = tuple(marker_names)
    return RigidBodyDescription(name, rb_id, parent, (ox, oy, oz), positions, labels, names, rotation), off


def _names(data: bytes, off: int, end: int, n: int, what: str) -> tuple[tuple[str, ...], int]:
    out = []
    for _ in range(n):
        name, off = _cstr(data, off, end, what)
        out.append(name)
    return tuple(out), off


def _marker_set_description(data: bytes, off: int, end: int, lay: _Layout) -> tuple[Any, int]:
    name, off = _cstr(data, off, end, "marker set description name")
    n, off = _inner_count(data, off, end, "marker set description marker", 1)
    names, off = _names(data, off, end, n, "marker set description marker name")
    return MarkerSetDescription(name, names), off


def _skeleton_description(data: bytes, off: int, end: int, lay: _Layout) -> tuple[Any, int]:
    name, off = _cstr(data, off, end, "skeleton description name")
    if end - off < 4:
        raise _short("skeleton description id", 4, off, end)
    skel_id = _I32.unpack_from(data, off)[0]
    n, off = _inner_count(data, off + 4, end, "skeleton description bone", _rb_description_min(lay))
    bones = []
    for _ in range(n):
        bone, off = _rb_description(data, off, end, lay, "skeleton bone description")
        bones.append(bone)
    return SkeletonDescription(name, skel_id, tuple(bones)), off


def _force_plate_description(data: bytes, off: int, end: int, lay: _Layout) -> tuple[Any, int]:
    if end - off < 4:
        raise _short("force plate description id", 4, off, end)
    plate_id = _I32.unpack_from(data, off)[0]
    serial, off = _cstr(data, off + 4, end, "force plate serial number")
    need = _FORCE_PLATE_DESC.size + 8
    if end - off < need:
        raise _short("force plate geometry and calibration", need, off, end)
    v = _FORCE_PLATE_DESC.unpack_from(data, off)
    off += _FORCE_PLATE_DESC.size
    plate_type, channel_type = _I32X2.unpack_from(data, off)
    n, off = _inner_count(data, off + 8, end, "force plate channel", 1)
    names, off = _names(data, off, end, n, "force plate channel name")
    cal = tuple(v[5 + 12 * r : 17 + 12 * r] for r in range(12))
    corners = tuple(v[149 + 3 * c : 152 + 3 * c] for c in range(4))
    desc = ForcePlateDescription(
        plate_id, serial, v[0], v[1], v[2:5], cal, corners, plate_type, channel_type, names
    )
    return desc, off


def _device_description(data: bytes, off: int, end: int, lay: _Layout) -> tuple[Any, int]:
    if end - off < 4:
        raise _short("device description id", 4, off, end)
    dev_id = _I32.unpack_from(data, off)[0]
    name, off = _cstr(data, off + 4, end, "device name")
    serial, off = _cstr(data, off, end, "device serial number")
    if end - off < 8:
        raise _short("device type and channel data type", 8, off, end)
    dev_type, channel_type = _I32X2.unpack_from(data, off)
    n, off = _inner_count(data, off + 8, end, "device channel", 1)
    names, off = _names(data, off, end, n, "device channel name")
    return DeviceDescription(dev_id, name, serial, dev_type, channel_type, names), off


def _camera_description(data: bytes, off: int, end: int, lay: _Layout) -> tuple[Any, int]:
    # Variable length: the name is a C string (natnet.md §6; PN dev's fixed 44 bytes was wrong).
    name, off = _cstr(data, off, end, "camera name")
    if end - off < _CAMERA.size:
        raise _short("camera position and orientation", _CAMERA.size, off, end)
    v = _CAMERA.unpack_from(data, off)
    return CameraDescription(name, v[0:3], v[3:7]), off + _CAMERA.size


def _asset_description(data: bytes, off: int, end: int, lay: _Layout) -> tuple[Any, int]:
    name, off = _cstr(data, off, end, "asset description name")
    if end - off < 8:
        raise _short("asset type and id", 8, off, end)
    asset_type, asset_id = _I32X2.unpack_from(data, off)
    n, off = _inner_count(data, off + 8, end, "asset description rigid body", _rb_description_min(lay))
    bodies = []
    for _ in range(n):
        body, off = _rb_description(data, off, end, lay, "asset rigid body description")
        bodies.append(body)
    nm, off = _inner_count(data, off, end, "asset description marker", 1 + _ASSET_MARKER_DESC.size)
    markers = []
    for _ in range(nm):
        marker_name, off = _cstr(data, off, end, "asset marker name")
        if end - off < _ASSET_MARKER_DESC.size:
            raise _short("asset marker description", _ASSET_MARKER_DESC.size, off, end)
        mid, x, y, z, size, params = _ASSET_MARKER_DESC.unpack_from(data, off)
        off += _ASSET_MARKER_DESC.size
        markers.append(AssetMarkerDescription(marker_name, mid, (x, y, z), size, params))
    return AssetDescription(name, asset_type, asset_id, tuple(bodies), tuple(markers)), off


_DESCRIPTION_DECODERS: dict[int, tuple[str, Callable[[bytes, int, int, _Layout], tuple[Any, int]]]] = {
    DescriptionType.MARKER_SET: ("marker_sets", _marker_set_description),
    DescriptionType.RIGID_BODY: (
        "rigid_bodies",
        lambda data, off, end, lay: _rb_description(data, off, end, lay, "rigid body description"),
    ),
    DescriptionType.SKELETON: ("skeletons", _skeleton_description),
    DescriptionType.FORCE_PLATE: ("force_plates", _force_plate_description),
    DescriptionType.DEVICE: ("devices", _device_description),
    DescriptionType.CAMERA: ("cameras", _camera_description),
    DescriptionType.ASSET: ("assets", _asset_description),
}


def _model_definitions(data: bytes, lay: _Layout) -> ModelDefinitions:
    end = len(data)
    sized = lay.sized
    # Each description has at least a type (and in 4.1 a byte count).
    n, off = _inner_count(data, HEADER_SIZE, end, "data description", 8 if sized else 4)
    groups: dict[str, list] = {name: [] for name, _ in _DESCRIPTION_DECODERS.values()}
    unknown: list[int] = []
    skipped = 0
    stopped: int | None = None
    for index in range(n):
        if end - off < (8 if sized else 4):
            raise _short(f"data description {index} type", 8 if sized else 4, off, end)
        if sized:
            dtype, nbytes = _I32X2.unpack_from(data, off)
            if nbytes < 0 or nbytes > end - off - 8:
                raise NatNetDecodeError(
                    f"data description {index} (type {dtype}) byte count {nbytes} at offset {off + 4} "
                    f"does not fit the datagram ({end - off - 8} bytes left)"
                )
            off += 8
            limit = off + nbytes
        else:
            dtype = _I32.unpack_from(data, off)[0]
            off += 4
            limit = end
        if dtype not in lay.desc_types:
            unknown.append(dtype)
            if sized:
                # 4.1: skip by size (natnet.md §6, libmotioncapture PR #18/#20).
                skipped += 1
                off = limit
                continue
            # < 4.1: the body's length is unknowable, so stop rather than misparse (C41 does the same).
            stopped = dtype
            break
        group, decoder = _DESCRIPTION_DECODERS[dtype]
        start = off
        desc, off = decoder(data, off, limit, lay)
        if sized and off != limit:
            raise NatNetDecodeError(
                f"data description {index} (type {dtype}) at offset {start} declares {limit - start} "
                f"bytes but parses to {off - start}"
            )
        groups[group].append(desc)
    if stopped is None and off != end:
        raise NatNetDecodeError(
            f"MODELDEF parse ends at offset {off} but the datagram is {end} bytes "
            f"({end - off} bytes left over): wrong NatNet version?"
        )
    return ModelDefinitions(
        marker_sets=tuple(groups["marker_sets"]),
        rigid_bodies=tuple(groups["rigid_bodies"]),
        skeletons=tuple(groups["skeletons"]),
        force_plates=tuple(groups["force_plates"]),
        devices=tuple(groups["devices"]),
        cameras=tuple(groups["cameras"]),
        assets=tuple(groups["assets"]),
        skipped_unknown=skipped,
        unknown_types=tuple(unknown),
        stopped_at_unknown=stopped,
    )


# ==================================================================================================
# Command channel (natnet.md §3, §4)
# ==================================================================================================


def _decode_connect(payload: bytes, cls: type[Connect]) -> Connect:
    # Real clients send 0 (LMC, MO), 5 ("Ping\0"), 264, 271 or 273 bytes (natnet.md §4.1).
    size = len(payload)
    app = natnet = bitstream = None
    subscribed = None
    if size >= 264:
        app = NatNetVersion.from_bytes(payload[256:260])
        natnet = NatNetVersion.from_bytes(payload[260:264])
    if size >= 265:
        subscribed = payload[264] != 0
    if size >= 269:
        bitstream = NatNetVersion.from_bytes(payload[265:269])
    return cls(_fixed_name(payload), app, natnet, subscribed, bitstream)


def _decode_server_info(payload: bytes) -> ServerInfo:
    size = len(payload)
    if size < _SERVERINFO_2X:
        raise NatNetDecodeError(
            f"SERVERINFO payload of {size} bytes is shorter than the {_SERVERINFO_2X} bytes of NatNet 2.x"
        )
    app = NatNetVersion.from_bytes(payload[256:260])
    natnet = NatNetVersion.from_bytes(payload[260:264])
    name = _fixed_name(payload)
    # Gate on the NatNet version inside the packet (natnet.md §4.2, PN dev fix, natnet_ros#3).
    if natnet.major < 3:
        return ServerInfo(name, app, natnet)
    if size < _SERVERINFO_3X:
        raise NatNetDecodeError(
            f"SERVERINFO for NatNet {natnet} has a {size}-byte payload; NatNet >= 3.0 needs "
            f"{_SERVERINFO_3X} (clock, data port, multicast fields at offset {HEADER_SIZE + 264})"
        )
    clock, port, multicast, group = _SERVERINFO_TAIL.unpack_from(payload, 264)
    return ServerInfo(name, app, natnet, clock, port, multicast != 0, str(ipaddress.IPv4Address(group)))


def _cstr_payload(payload: bytes) -> str:
    nul = payload.find(b"\x00")
    return (payload if nul < 0 else payload[:nul]).decode("utf-8", "replace")


def decode_packet(
    datagram: bytes | bytearray | memoryview, version: NatNetVersion | tuple[int, ...] | str | None
) -> Message:
    """Decode any NatNet datagram into its typed message (natnet.md §3).

    ``version`` is the stream's NatNet version; it is needed only for FRAMEOFDATA and MODELDEF
    (pass None before SERVERINFO has told you, and those two raise). Raises
    :class:`NatNetDecodeError` for anything malformed, including an unknown message id.
    """
    data = _as_bytes(datagram)
    msg_id, n = decode_header(data)
    if msg_id == MessageId.FRAMEOFDATA:
        return decode_frame(data, version)  # type: ignore[arg-type]
    if msg_id == MessageId.MODELDEF:
        return decode_model_definitions(data, version)  # type: ignore[arg-type]
    try:
        return _command_message(data, msg_id, n)
    except NatNetDecodeError:
        raise
    except Exception as exc:  # pragma: no cover - see decode_frame
        raise NatNetDecodeError(f"internal decoder error on message id {msg_id}: {exc!r}") from exc


def _command_message(data: bytes, msg_id: int, n: int) -> Message:
    """The command-channel messages (natnet.md §3, §4), whose layout does not depend on the version."""
    if msg_id not in _CLIENT_IDS and len(data) != HEADER_SIZE + n:
        if msg_id not in MessageId._value2member_map_:
            raise NatNetDecodeError(f"unknown message id {msg_id}")
        raise NatNetDecodeError(
            f"{MessageId(msg_id).name} datagram has {len(data) - HEADER_SIZE - n} bytes after its "
            f"declared {n}-byte payload"
        )
    payload = data[HEADER_SIZE : HEADER_SIZE + n]
    if msg_id == MessageId.SERVERINFO:
        return _decode_server_info(payload)
    if msg_id == MessageId.RESPONSE:
        return Response(payload)
    if msg_id == MessageId.ECHORESPONSE:
        if n < 16:
            raise NatNetDecodeError(f"ECHORESPONSE payload of {n} bytes is shorter than 16 (two uint64)")
        return EchoResponse(*_U64X2.unpack_from(payload))
    if msg_id == MessageId.MESSAGESTRING:
        return MessageString(_cstr_payload(payload))
    if msg_id == MessageId.UNRECOGNIZED_REQUEST:
        return UnrecognizedRequest(payload)
    if msg_id == MessageId.CONNECT:
        return _decode_connect(payload, Connect)
    if msg_id == MessageId.DISCOVERY:
        return _decode_connect(payload, Discovery)
    if msg_id == MessageId.REQUEST:
        return Request(_cstr_payload(payload))
    if msg_id == MessageId.ECHOREQUEST:
        if n < 8:
            raise NatNetDecodeError(f"ECHOREQUEST payload of {n} bytes is shorter than 8 (uint64)")
        return EchoRequest(_U64.unpack_from(payload)[0])
    if msg_id == MessageId.REQUEST_MODELDEF:
        return RequestModelDef()
    if msg_id == MessageId.REQUEST_FRAMEOFDATA:
        return RequestFrameOfData()
    if msg_id == MessageId.KEEPALIVE:
        return KeepAlive()
    if msg_id == MessageId.DISCONNECT:
        return Disconnect()
    if msg_id == MessageId.DISCONNECTBYTIMEOUT:
        return DisconnectByTimeout()
    raise NatNetDecodeError(f"unknown message id {msg_id}")


# ==================================================================================================
# Encoding (for the simulated Motive server, clients and tests)
# ==================================================================================================


def _packet(msg_id: int, payload: bytes) -> bytes:
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(
            f"payload of {len(payload)} bytes does not fit the uint16 n_data_bytes (max {MAX_PAYLOAD})"
        )
    return _HEADER.pack(msg_id, len(payload)) + payload


def _enc_cstr(text: str) -> bytes:
    raw = text.encode("utf-8")
    if b"\x00" in raw:
        raise ValueError(f"string {text!r} contains a NUL")
    return raw + b"\x00"


def _enc_name_field(text: str, padding: bytes = b"") -> bytes:
    raw = text.encode("utf-8")
    if b"\x00" in raw or len(raw) >= _NAME_FIELD:
        raise ValueError(f"name {text!r} must be < {_NAME_FIELD} UTF-8 bytes without NUL")
    field = raw + b"\x00" + padding
    return field[:_NAME_FIELD].ljust(_NAME_FIELD, b"\x00")


def _version_bytes(version: NatNetVersion | tuple[int, ...] | str | None) -> bytes:
    return b"\x00\x00\x00\x00" if version is None else NatNetVersion.coerce(version).to_bytes()


def _packing(fn: Callable[..., bytes]) -> Callable[..., bytes]:
    """Turn struct.error (a value that does not fit its field) into ValueError for encoders."""

    @functools.wraps(fn)  # keeps the name, docstring and signature
    def wrapper(*args: Any, **kwargs: Any) -> bytes:
        try:
            return fn(*args, **kwargs)
        except struct.error as exc:
            raise ValueError(f"{fn.__name__}: a value does not fit its wire field: {exc}") from exc

    return wrapper


@_packing
def encode_connect(
    bitstream_version: NatNetVersion | tuple[int, ...] | str | None,
    *,
    name: str = "NatNetLib",
    app_version: NatNetVersion | tuple[int, ...] | str = (4, 1, 0, 0),
    natnet_version: NatNetVersion | tuple[int, ...] | str = (4, 1, 0, 0),
    subscribed_data_only: bool = False,
) -> bytes:
    """NAT_CONNECT with the full 269-byte payload (natnet.md §4.1: "send 269 or more bytes").

    ``bitstream_version`` is the NatNet version the client wants the server to stream (None sends
    0.0.0.0 = the server's current version). ``name`` defaults to what NatNetLib sends (CAP).
    """
    payload = (
        _enc_name_field(name)
        + _version_bytes(app_version)
        + _version_bytes(natnet_version)
        + bytes((1 if subscribed_data_only else 0,))
        + _version_bytes(bitstream_version)
    )
    return _packet(MessageId.CONNECT, payload)


@_packing
def encode_discovery(
    bitstream_version: NatNetVersion | tuple[int, ...] | str | None = None,
    *,
    name: str = "NatNetLib",
    app_version: NatNetVersion | tuple[int, ...] | str = (4, 1, 0, 0),
    natnet_version: NatNetVersion | tuple[int, ...] | str = (4, 1, 0, 0),
) -> bytes:
    """NAT_DISCOVERY: the CONNECT payload, to broadcast to port 1510 (natnet.md §2)."""
    body = encode_connect(
        bitstream_version, name=name, app_version=app_version, natnet_version=natnet_version
    )
    return _HEADER.pack(MessageId.DISCOVERY, len(body) - HEADER_SIZE) + body[HEADER_SIZE:]


@_packing
def encode_server_info(info: ServerInfo, *, name_padding: bytes = b"") -> bytes:
    """NAT_SERVERINFO: 264-byte payload for NatNet < 3.0, 279 bytes from 3.0 (natnet.md §4.2).

    For >= 3.0, ``clock_frequency_hz`` is required; ``data_port`` defaults to 1511, ``is_multicast``
    to True and ``multicast_group`` to 239.255.42.99. ``name_padding`` fills the name field after the
    NUL, like the garbage Motive leaves there (for tests).
    """
    natnet = NatNetVersion.coerce(info.natnet_version)
    payload = (
        _enc_name_field(info.app_name, name_padding) + _version_bytes(info.app_version) + natnet.to_bytes()
    )
    if natnet.major >= 3:
        if info.clock_frequency_hz is None:
            raise ValueError("a NatNet >= 3.0 SERVERINFO needs clock_frequency_hz")
        group = ipaddress.IPv4Address(info.multicast_group or "239.255.42.99").packed
        payload += _SERVERINFO_TAIL.pack(
            info.clock_frequency_hz,
            1511 if info.data_port is None else info.data_port,
            0 if info.is_multicast is False else 1,
            group,
        )
    return _packet(MessageId.SERVERINFO, payload)


def encode_request(command: str) -> bytes:
    """NAT_REQUEST: NUL-terminated ASCII command, n_data_bytes = strlen + 1 (natnet.md §3)."""
    return _packet(MessageId.REQUEST, _enc_cstr(command))


def encode_request_modeldef() -> bytes:
    """NAT_REQUEST_MODELDEF, empty payload."""
    return _packet(MessageId.REQUEST_MODELDEF, b"")


def encode_request_frame_of_data() -> bytes:
    """NAT_REQUEST_FRAMEOFDATA, empty payload."""
    return _packet(MessageId.REQUEST_FRAMEOFDATA, b"")


def encode_keepalive() -> bytes:
    """NAT_KEEPALIVE, empty payload (send while in unicast, natnet.md §2)."""
    return _packet(MessageId.KEEPALIVE, b"")


def encode_disconnect() -> bytes:
    """NAT_DISCONNECT, empty payload."""
    return _packet(MessageId.DISCONNECT, b"")


@_packing
def encode_echo_request(stamp: int) -> bytes:
    """NAT_ECHOREQUEST with a uint64 client stamp (natnet.md §3, §7)."""
    return _packet(MessageId.ECHOREQUEST, _U64.pack(stamp))


@_packing
def encode_echo_response(client_stamp: int, server_ticks: int) -> bytes:
    """NAT_ECHORESPONSE: echoed client stamp, server receive time [server ticks]."""
    return _packet(MessageId.ECHORESPONSE, _U64X2.pack(client_stamp, server_ticks))


@_packing
def encode_response_float(value: float) -> bytes:
    """NAT_RESPONSE carrying an f32 (``FrameRate``, ``UnitsToMillimeters``)."""
    return _packet(MessageId.RESPONSE, _F32.pack(value))


@_packing
def encode_response_int(value: int) -> bytes:
    """NAT_RESPONSE carrying an int32 result (0 = success)."""
    return _packet(MessageId.RESPONSE, _I32.pack(value))


def encode_response_string(text: str) -> bytes:
    """NAT_RESPONSE carrying a NUL-terminated string (e.g. ``"Bitstream,4.1.0"``)."""
    return _packet(MessageId.RESPONSE, _enc_cstr(text))


def encode_message_string(text: str) -> bytes:
    """NAT_MESSAGESTRING: a NUL-terminated string."""
    return _packet(MessageId.MESSAGESTRING, _enc_cstr(text))


def encode_unrecognized_request(raw: bytes = b"") -> bytes:
    """NAT_UNRECOGNIZED_REQUEST (id 100) with an arbitrary payload (empty by default)."""
    return _packet(MessageId.UNRECOGNIZED_REQUEST, bytes(raw))


def _enc_vec3s(points: Iterable[Sequence[float]]) -> bytes:
    return b"".join(_VEC3.pack(*p) for p in points)


def _enc_section(lay: _Layout, n: int, items: bytes) -> bytes:
    if lay.sized:
        return _I32X2.pack(n, len(items)) + items
    return _I32.pack(n) + items


def _enc_rigid_body(rb: RigidBody, lay: _Layout) -> bytes:
    head = _POSE.pack(rb.id, *rb.position, *rb.quaternion_xyzw)
    params = 0 if rb.params is None else rb.params
    if lay.modern:
        if rb.marker_positions or rb.marker_ids or rb.marker_sizes:
            raise ValueError(f"rigid body {rb.id}: per-body marker data exists only before NatNet 3.0")
        return head + _ERR_PARAMS.pack(rb.mean_error, params)
    m = len(rb.marker_positions)
    if len(rb.marker_ids) != m or len(rb.marker_sizes) != m:
        raise ValueError(f"rigid body {rb.id}: marker positions, ids and sizes differ in length")
    body = head + _I32.pack(m) + _enc_vec3s(rb.marker_positions)
    body += struct.pack(f"<{m}i", *rb.marker_ids) + struct.pack(f"<{m}f", *rb.marker_sizes)
    return body + (_ERR_PARAMS.pack(rb.mean_error, params) if lay.rb_params else _F32.pack(rb.mean_error))


def _enc_labeled_marker(lm: LabeledMarker, st: Struct) -> bytes:
    values: list[Any] = [lm.id, *lm.position, lm.size]
    if st.size > 20:
        values.append(0 if lm.params is None else lm.params)
    if st.size > 22:
        values.append(0.0 if lm.residual is None else lm.residual)
    return st.pack(*values)


def _enc_analog(items: Sequence[AnalogData]) -> bytes:
    parts = []
    for item in items:
        parts.append(_I32X2.pack(item.id, len(item.channels)))
        for channel in item.channels:
            parts.append(_I32.pack(len(channel)) + struct.pack(f"<{len(channel)}f", *channel))
    return b"".join(parts)


def _require_empty(items: Sequence[Any], what: str, lay: _Layout) -> None:
    if items:
        v = lay.version
        raise ValueError(f"NatNet {v.major}.{v.minor} frames cannot carry {what}")


@_packing
def encode_frame(frame: FrameOfData, version: NatNetVersion | tuple[int, ...] | str) -> bytes:
    """NAT_FRAMEOFDATA in the layout of ``version`` (natnet.md §5), 4.1 byte counts included.

    Sections the version lacks must be empty (ValueError otherwise: dropping data silently would
    hide a bug). Suffix fields the version lacks are left out, as Motive does, and suffix fields it
    has but that are None are sent as 0. Round-trip tested for every supported version; it also
    re-creates every real capture (2.5, 2.6, 2.7, 2.9, 2.10 and 3.0) byte for byte.
    """
    lay = _layout(version)
    parts = [_I32.pack(frame.frame_number)]
    sets = b"".join(
        _enc_cstr(s.name) + _I32.pack(len(s.positions)) + _enc_vec3s(s.positions) for s in frame.marker_sets
    )
    parts.append(_enc_section(lay, len(frame.marker_sets), sets))
    parts.append(_enc_section(lay, len(frame.unlabeled_markers), _enc_vec3s(frame.unlabeled_markers)))
    bodies = b"".join(_enc_rigid_body(rb, lay) for rb in frame.rigid_bodies)
    parts.append(_enc_section(lay, len(frame.rigid_bodies), bodies))
    if lay.skeletons:
        skels = b"".join(
            _I32X2.pack(s.id, len(s.rigid_bodies))
            + b"".join(_enc_rigid_body(rb, lay) for rb in s.rigid_bodies)
            for s in frame.skeletons
        )
        parts.append(_enc_section(lay, len(frame.skeletons), skels))
    else:
        _require_empty(frame.skeletons, "skeletons", lay)
    if lay.assets:
        assets = b"".join(
            _I32X2.pack(a.id, len(a.rigid_bodies))
            + b"".join(_enc_rigid_body(rb, lay) for rb in a.rigid_bodies)
            + _I32.pack(len(a.markers))
            + b"".join(_enc_labeled_marker(m, _LM26) for m in a.markers)
            for a in frame.assets
        )
        parts.append(_enc_section(lay, len(frame.assets), assets))
    else:
        _require_empty(frame.assets, "assets", lay)
    if lay.labeled:
        markers = b"".join(_enc_labeled_marker(m, lay.lm) for m in frame.labeled_markers)
        parts.append(_enc_section(lay, len(frame.labeled_markers), markers))
    else:
        _require_empty(frame.labeled_markers, "labeled markers", lay)
    if lay.force_plates:
        parts.append(_enc_section(lay, len(frame.force_plates), _enc_analog(frame.force_plates)))
    else:
        _require_empty(frame.force_plates, "force plates", lay)
    if lay.devices:
        parts.append(_enc_section(lay, len(frame.devices), _enc_analog(frame.devices)))
    else:
        _require_empty(frame.devices, "devices", lay)
    suffix = []
    for name in lay.suffix_fields:
        value = getattr(frame, name)
        if value is None:
            value = 0.0 if name in ("legacy_latency", "timestamp") else 0
        suffix.append(value)
    parts.append(lay.suffix.pack(*suffix))
    return _packet(MessageId.FRAMEOFDATA, b"".join(parts))


def _enc_rb_description(desc: RigidBodyDescription, lay: _Layout) -> bytes:
    body = _enc_cstr(desc.name) + _RBDESC_HEAD.pack(desc.id, desc.parent_id, *desc.offset)
    if lay.desc_rotation:
        rotation = desc.rotation_offset_xyzw
        body += _QUAT.pack(*((0.0, 0.0, 0.0, 1.0) if rotation is None else rotation))
    elif desc.rotation_offset_xyzw is not None:
        raise ValueError(f"rigid body description {desc.name!r}: a rotation offset needs NatNet >= 4.2")
    m = len(desc.marker_positions)
    if not lay.desc_markers:
        if m or desc.marker_labels or desc.marker_names:
            raise ValueError(f"rigid body description {desc.name!r}: marker data needs NatNet >= 3.0")
        return body
    labels = desc.marker_labels or (0,) * m
    if len(labels) != m:
        raise ValueError(f"rigid body description {desc.name!r}: {m} markers but {len(labels)} labels")
    body += _I32.pack(m) + _enc_vec3s(desc.marker_positions) + struct.pack(f"<{m}i", *labels)
    if lay.desc_marker_names:
        names = desc.marker_names or ("",) * m
        if len(names) != m:
            raise ValueError(f"rigid body description {desc.name!r}: {m} markers but {len(names)} names")
        body += b"".join(_enc_cstr(name) for name in names)
    elif desc.marker_names:
        raise ValueError(f"rigid body description {desc.name!r}: marker names need NatNet >= 4.0")
    return body


def _enc_description(desc: Any, lay: _Layout) -> tuple[int, bytes]:
    if isinstance(desc, MarkerSetDescription):
        names = b"".join(_enc_cstr(n) for n in desc.marker_names)
        return DescriptionType.MARKER_SET, _enc_cstr(desc.name) + _I32.pack(len(desc.marker_names)) + names
    if isinstance(desc, RigidBodyDescription):
        return DescriptionType.RIGID_BODY, _enc_rb_description(desc, lay)
    if isinstance(desc, SkeletonDescription):
        bones = b"".join(_enc_rb_description(b, lay) for b in desc.bones)
        return DescriptionType.SKELETON, _enc_cstr(desc.name) + _I32X2.pack(desc.id, len(desc.bones)) + bones
    if isinstance(desc, ForcePlateDescription):
        cal = [x for row in desc.calibration_matrix for x in row]
        corners = [x for corner in desc.corners for x in corner]
        if len(cal) != 144 or len(corners) != 12:
            raise ValueError("a force plate needs a 12x12 calibration matrix and 4 corners")
        body = _I32.pack(desc.id) + _enc_cstr(desc.serial)
        body += _FORCE_PLATE_DESC.pack(desc.width, desc.length, *desc.origin, *cal, *corners)
        body += _I32X3.pack(desc.plate_type, desc.channel_data_type, len(desc.channel_names))
        return DescriptionType.FORCE_PLATE, body + b"".join(_enc_cstr(n) for n in desc.channel_names)
    if isinstance(desc, DeviceDescription):
        body = _I32.pack(desc.id) + _enc_cstr(desc.name) + _enc_cstr(desc.serial)
        body += _I32X3.pack(desc.device_type, desc.channel_data_type, len(desc.channel_names))
        return DescriptionType.DEVICE, body + b"".join(_enc_cstr(n) for n in desc.channel_names)
    if isinstance(desc, CameraDescription):
        body = _enc_cstr(desc.name) + _CAMERA.pack(*desc.position, *desc.quaternion_xyzw)
        return DescriptionType.CAMERA, body
    if isinstance(desc, AssetDescription):
        body = _enc_cstr(desc.name) + _I32X3.pack(desc.asset_type, desc.id, len(desc.rigid_bodies))
        body += b"".join(_enc_rb_description(b, lay) for b in desc.rigid_bodies)
        body += _I32.pack(len(desc.markers))
        for m in desc.markers:
            body += _enc_cstr(m.name) + _ASSET_MARKER_DESC.pack(m.id, *m.position, m.size, m.params)
        return DescriptionType.ASSET, body
    raise ValueError(f"not a data description: {type(desc).__name__}")


@_packing
def encode_model_definitions(
    defs: ModelDefinitions,
    version: NatNetVersion | tuple[int, ...] | str,
    *,
    raw_descriptions: Sequence[tuple[int, bytes]] = (),
) -> bytes:
    """NAT_MODELDEF in the layout of ``version`` (natnet.md §6), 4.1 per-description sizes included.

    Descriptions go out grouped: rigid bodies, skeletons, assets, marker sets, force plates, devices,
    cameras. ``raw_descriptions`` are (type, body bytes) pairs written verbatim *before* them, e.g.
    to simulate a description type the client does not know. The decoder's annotations (``skipped_unknown``,
    ``unknown_types``, ``stopped_at_unknown``) are not encoded.
    """
    lay = _layout(version)
    ordered: list[Any] = [
        *defs.rigid_bodies,
        *defs.skeletons,
        *defs.assets,
        *defs.marker_sets,
        *defs.force_plates,
        *defs.devices,
        *defs.cameras,
    ]
    encoded = [_enc_description(d, lay) for d in ordered]
    for dtype, _ in encoded:
        if dtype not in lay.desc_types:
            v = lay.version
            raise ValueError(
                f"NatNet {v.major}.{v.minor} model definitions cannot carry {DescriptionType(dtype).name}"
            )
    # Raw descriptions go first, so that a decoder must get past them to reach the known ones.
    encoded = [(int(t), bytes(b)) for t, b in raw_descriptions] + encoded
    parts = [_I32.pack(len(encoded))]
    for dtype, body in encoded:
        parts.append(_I32X2.pack(dtype, len(body)) if lay.sized else _I32.pack(dtype))
        parts.append(body)
    return _packet(MessageId.MODELDEF, b"".join(parts))


def encode_packet(message: Message, version: NatNetVersion | tuple[int, ...] | str | None = None) -> bytes:
    """Encode any message :func:`decode_packet` returns; ``version`` is needed for frames and MODELDEFs."""
    if isinstance(message, FrameOfData):
        return encode_frame(message, _require_version(version))
    if isinstance(message, ModelDefinitions):
        return encode_model_definitions(message, _require_version(version))
    if isinstance(message, Discovery):
        return encode_discovery(
            message.bitstream_version,
            name=message.name,
            app_version=message.app_version or (0, 0, 0, 0),
            natnet_version=message.natnet_version or (0, 0, 0, 0),
        )
    if isinstance(message, Connect):
        return encode_connect(
            message.bitstream_version,
            name=message.name,
            app_version=message.app_version or (0, 0, 0, 0),
            natnet_version=message.natnet_version or (0, 0, 0, 0),
            subscribed_data_only=bool(message.subscribed_data_only),
        )
    if isinstance(message, ServerInfo):
        return encode_server_info(message)
    if isinstance(message, Request):
        return encode_request(message.command)
    if isinstance(message, Response):
        return _packet(MessageId.RESPONSE, bytes(message.raw))
    if isinstance(message, MessageString):
        return encode_message_string(message.text)
    if isinstance(message, EchoRequest):
        return encode_echo_request(message.stamp)
    if isinstance(message, EchoResponse):
        return encode_echo_response(message.client_stamp, message.server_ticks)
    if isinstance(message, UnrecognizedRequest):
        return encode_unrecognized_request(message.raw)
    empty = {
        RequestModelDef: MessageId.REQUEST_MODELDEF,
        RequestFrameOfData: MessageId.REQUEST_FRAMEOFDATA,
        KeepAlive: MessageId.KEEPALIVE,
        Disconnect: MessageId.DISCONNECT,
        DisconnectByTimeout: MessageId.DISCONNECTBYTIMEOUT,
    }
    msg_id = empty.get(type(message))
    if msg_id is None:
        raise ValueError(f"not a NatNet message: {type(message).__name__}")
    return _packet(msg_id, b"")


def _require_version(version: Any) -> Any:
    if version is None:
        raise ValueError("frames and model definitions need the stream's NatNet version")
    return version


# ==================================================================================================
# Benchmark
# ==================================================================================================


def _bench_frame(rigid_bodies: int) -> FrameOfData:
    bodies = []
    for i in range(rigid_bodies):
        angle = 0.1 * i
        bodies.append(
            RigidBody(
                id=i + 1,
                position=(0.1 * i, 1.0, -0.5),
                quaternion_xyzw=(0.0, math.sin(angle / 2), 0.0, math.cos(angle / 2)),
                mean_error=0.0005,
                params=1,
            )
        )
    return FrameOfData(
        frame_number=162734,
        rigid_bodies=tuple(bodies),
        timecode=0,
        timecode_subframe=0,
        timestamp=1356.1166666666666,
        camera_mid_exposure_ticks=1416497730518,
        camera_data_received_ticks=1416497745808,
        transmit_ticks=1416497748722,
        precision_timestamp_secs=0,
        precision_timestamp_fraction=0,
        params=0,
    )


def bench_decode(
    frames: int = 200_000, rigid_bodies: int = 10, version: NatNetVersion | tuple[int, ...] | str = (4, 1)
) -> dict[str, float | int]:
    """Time :func:`decode_frame` on a frame with ``rigid_bodies`` bodies and no markers.

    The frame is built with :func:`encode_frame` in the layout of ``version`` and decoded ``frames``
    times in a loop, timed on the wall clock (``time.perf_counter``) on one core. Returns
    ``{"frames_per_s", "us_per_frame", "bytes"}`` (bytes = the datagram size).
    """
    if frames < 1 or rigid_bodies < 0:
        raise ValueError("frames must be >= 1 and rigid_bodies >= 0")
    datagram = encode_frame(_bench_frame(rigid_bodies), version)
    decode = decode_frame
    decoded = decode(datagram, version)  # warm up the layout cache, and check the frame
    if len(decoded.rigid_bodies) != rigid_bodies:
        raise AssertionError("benchmark frame did not round-trip")
    t0 = time.perf_counter()
    for _ in range(frames):
        decode(datagram, version)
    elapsed = time.perf_counter() - t0
    return {
        "frames_per_s": frames / elapsed,
        "us_per_frame": elapsed / frames * 1e6,
        "bytes": len(datagram),
    }
