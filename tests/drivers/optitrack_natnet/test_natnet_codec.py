"""NatNet codec: real Motive captures, round trips and version layouts (shared/reference/natnet.md §10).

The capture tests read ``shared/fixtures/natnet/`` beside the project root and skip, saying so, when
it is absent; the round-trip and layout tests build their frames with the encoder and always run.
"""

from __future__ import annotations

import csv
import math
import re
import struct
from dataclasses import replace
from decimal import ROUND_HALF_UP, Decimal

import numpy as np
import pytest
from repo_paths import NATNET_FIXTURES

from groundstation.drivers.optitrack_natnet import natnet_codec as codec
from groundstation.drivers.optitrack_natnet.natnet_codec import (
    SUPPORTED_VERSIONS,
    bench_decode,
    decode_frame,
    decode_header,
    decode_model_definitions,
    decode_packet,
    encode_connect,
    encode_disconnect,
    encode_discovery,
    encode_echo_request,
    encode_echo_response,
    encode_frame,
    encode_keepalive,
    encode_message_string,
    encode_model_definitions,
    encode_packet,
    encode_request,
    encode_request_frame_of_data,
    encode_request_modeldef,
    encode_response_float,
    encode_response_int,
    encode_response_string,
    encode_server_info,
    encode_unrecognized_request,
    is_supported_version,
    peek_frame_params,
)
from groundstation.drivers.optitrack_natnet.natnet_types import (
    AnalogData,
    Asset,
    AssetDescription,
    AssetMarkerDescription,
    CameraDescription,
    Connect,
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
)

FIXTURES = NATNET_FIXTURES
needs_fixtures = pytest.mark.skipif(
    not FIXTURES.is_dir(),
    reason=f"NatNet captures not found at {FIXTURES} (shared/fixtures/natnet beside the project root)",
)

V30 = NatNetVersion(3, 0)
CLOCK_HZ = 3312787  # the SERVERINFO clock of the capture (natnet.md §7)

# Every single-packet fixture, with the stream version its SERVERINFO reports and the message type.
FIXTURE_FILES: dict[str, tuple[tuple[int, int], type]] = {
    "natnet-decode/frame-motive-1.5.0-000.bin": ((2, 5), ServerInfo),
    "natnet-decode/frame-motive-1.5.0-001.bin": ((2, 5), FrameOfData),
    "natnet-decode/frame-motive-1.5.0-002.bin": ((2, 5), FrameOfData),
    "natnet-decode/frame-motive-1.7.2-000.bin": ((2, 7), ServerInfo),
    "natnet-decode/frame-motive-1.7.2-001.bin": ((2, 7), FrameOfData),
    "natnet-decode/frame-motive-1.7.2-002.bin": ((2, 7), FrameOfData),
    "natnet-decode/frame-motive-1.9.0-000.bin": ((2, 9), ServerInfo),
    "natnet-decode/frame-motive-1.9.0-001.bin": ((2, 9), FrameOfData),
    "natnet-decode/frame-motive-1.9.0-002.bin": ((2, 9), FrameOfData),
    "python-optirx/frame-motive-1.6b2-000.bin": ((2, 6), ServerInfo),
    "python-optirx/frame-motive-1.6b2-001.bin": ((2, 6), FrameOfData),
    "python-optirx/frame-motive-1.6b2-002.bin": ((2, 6), FrameOfData),
    "python_natnet/connect_packet_v2.bin": ((2, 10), Connect),
    "python_natnet/connect_packet_v3.bin": ((3, 0), Connect),
    "python_natnet/discovery_packet_v3.bin": ((3, 0), Discovery),
    "python_natnet/echorequest_packet_v3.bin": ((3, 0), EchoRequest),
    "python_natnet/echoresponse_packet_v3.bin": ((3, 0), EchoResponse),
    "python_natnet/mocapframe_packet_occluded_v3.bin": ((3, 0), FrameOfData),
    "python_natnet/mocapframe_packet_v2.bin": ((2, 10), FrameOfData),
    "python_natnet/mocapframe_packet_v3.bin": ((3, 0), FrameOfData),
    "python_natnet/modeldef_packet_skeleton_v3.bin": ((3, 0), ModelDefinitions),
    "python_natnet/modeldef_packet_v2.bin": ((2, 10), ModelDefinitions),
    "python_natnet/modeldef_packet_v3.bin": ((3, 0), ModelDefinitions),
    "python_natnet/modeldef_packet_v3_2.bin": ((3, 0), ModelDefinitions),
    "python_natnet/requestmodeldef_packet_v2.bin": ((2, 10), RequestModelDef),
    "python_natnet/requestmodeldef_packet_v3.bin": ((3, 0), RequestModelDef),
    "python_natnet/serverinfo_packet_v2.bin": ((2, 10), ServerInfo),
    "python_natnet/serverinfo_packet_v3.bin": ((3, 0), ServerInfo),
}


def read(rel: str) -> bytes:
    return (FIXTURES / rel).read_bytes()


def f32(x: float) -> float:
    """x rounded to float32, so that it survives a trip through the wire."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def close(got, want, atol: float) -> None:
    np.testing.assert_allclose(np.asarray(got, dtype=float), np.asarray(want, dtype=float), rtol=0, atol=atol)


def printed(x: float) -> str:
    """``printf("%.2f")`` as the Windows SampleClient printed it.

    Its C runtime (MSVC before VS2015) rounds the value to 17 significant digits and then rounds
    that decimal half away from zero, where Python rounds the exact binary value: 1356.125 printed
    as 1356.13 (not .12) and 1356.17499999999995 as 1356.18 (not .17) in SampleClient_output.txt.
    """
    return str(Decimal(format(x, ".17g")).quantize(Decimal("0.01"), ROUND_HALF_UP))


def walk(blob: bytes) -> list[bytes]:
    """Split a concatenation of NatNet packets with 4 + n_data_bytes (fixtures README)."""
    packets, off = [], 0
    while off < len(blob):
        _, n = struct.unpack_from("<HH", blob, off)
        packets.append(blob[off : off + 4 + n])
        off += 4 + n
    assert off == len(blob)
    return packets


def sections_41(datagram: bytes) -> list[tuple[int, int, int]]:
    """(offset, count, byte count) of the 8 sections of a 4.1 frame, found by skipping with the counts."""
    out, off = [], 8
    for _ in range(8):
        count, nbytes = struct.unpack_from("<ii", datagram, off)
        out.append((off, count, nbytes))
        off += 8 + nbytes
    assert off == len(datagram) - 54
    return out


def with_length(datagram: bytes) -> bytes:
    """Rewrite the header's n_data_bytes to match the datagram (after truncation or splicing)."""
    return struct.pack("<HH", struct.unpack_from("<H", datagram)[0], len(datagram) - 4) + datagram[4:]


# ==================================================================================================
# Real captures
# ==================================================================================================


@needs_fixtures
def test_fixture_list_covers_every_capture_file():
    on_disk = {p.relative_to(FIXTURES).as_posix() for p in FIXTURES.rglob("*.bin")}
    assert on_disk - {"python_natnet/traffic_v3_packets.bin"} == set(FIXTURE_FILES)


@needs_fixtures
@pytest.mark.parametrize("rel", sorted(FIXTURE_FILES))
def test_every_fixture_decodes_with_zero_bytes_left(rel):
    version, kind = FIXTURE_FILES[rel]
    data = read(rel)
    _, n = decode_header(data)
    assert len(data) == 4 + n
    msg = decode_packet(data, version)
    assert type(msg) is kind
    if isinstance(msg, FrameOfData):
        # decode_frame insists on ending exactly at the declared length; the spec's cross-check too.
        assert msg.end_of_data == 0
        assert peek_frame_params(data) == (msg.params or 0)
        assert encode_frame(msg, version) == data  # the encoder reproduces Motive byte for byte
    if isinstance(msg, ModelDefinitions):
        assert msg.complete and msg.skipped_unknown == 0
        encoded = encode_model_definitions(msg, version)
        if version >= (3, 0):
            assert encoded == data
        else:  # the 2.10 capture interleaves types; the encoder groups them
            assert len(encoded) == len(data) and decode_model_definitions(encoded, version) == msg
    assert encode_packet(msg, version) is not None


@needs_fixtures
def test_frame_162734_rigid_body_markers_and_stamps():
    data = read("python_natnet/mocapframe_packet_v3.bin")
    assert len(data) == 336
    frame = decode_frame(data, V30)
    assert frame.frame_number == 162734
    assert frame.marker_sets == ()
    assert len(frame.unlabeled_markers) == 5
    (rb,) = frame.rigid_bodies
    assert rb.id == 2
    assert rb.position == pytest.approx((0.1744466, 1.4471314, -0.7343040), abs=1e-7)
    assert rb.quaternion_xyzw == pytest.approx((-0.05459423, 0.5099482, 0.04370357, -0.8573577), abs=1e-7)
    assert math.sqrt(sum(q * q for q in rb.quaternion_xyzw)) == pytest.approx(1.0, abs=1e-6)  # xyzw order
    assert rb.mean_error == pytest.approx(0.0005152203, rel=1e-6)
    assert rb.params == 1 and rb.tracking_valid is True
    assert rb.marker_positions == () and frame.rigid_body(2) is rb and frame.rigid_body(3) is None
    assert frame.skeletons == () and frame.assets == () and frame.force_plates == () and frame.devices == ()
    ids = [(m.model_id, m.marker_id, m.params) for m in frame.labeled_markers]
    assert ids == [(2, 1, 10), (2, 2, 10), (2, 3, 10), (2, 4, 10), (2, 5, 10), (0, 50007, 18)]
    first = frame.labeled_markers[0]
    assert first.id == 0x00020001
    assert first.position == pytest.approx((0.1272162, 1.5050275, -0.8858284), abs=1e-7)
    assert first.size == pytest.approx(0.02143982, rel=1e-6)
    assert first.residual == pytest.approx(0.0002074828, rel=1e-6)
    assert first.point_cloud_solved and first.has_model and not first.occluded
    assert frame.labeled_markers[5].unlabeled  # params 18 = b1 | b4
    assert (frame.timecode, frame.timecode_subframe, frame.timecode_hmsf) == (0, 0, (0, 0, 0, 0))
    assert frame.timestamp == 1356.1166666666666
    assert frame.camera_mid_exposure_ticks == 1416497730518
    assert frame.camera_data_received_ticks == 1416497745808
    assert frame.transmit_ticks == 1416497748722
    assert frame.precision_timestamp_secs is None and frame.legacy_latency is None
    assert frame.params == 0 and frame.end_of_data == 0 and not frame.is_recording
    assert frame.system_latency_s(CLOCK_HZ) * 1e3 == pytest.approx(5.495, abs=5e-4)
    assert frame.software_latency_s(CLOCK_HZ) * 1e3 == pytest.approx(0.880, abs=5e-4)
    assert frame.camera_latency_s(CLOCK_HZ) == pytest.approx(15290 / CLOCK_HZ)


@needs_fixtures
def test_occluded_frame():
    frame = decode_frame(read("python_natnet/mocapframe_packet_occluded_v3.bin"), V30)
    assert frame.frame_number == 269007
    assert [(s.name, len(s.positions)) for s in frame.marker_sets] == [("FakeTree", 5), ("all", 5)]
    (rb,) = frame.rigid_bodies
    assert rb.id == 7 and rb.tracking_valid
    assert rb.position == pytest.approx((-0.154132, 0.282945, 0.470664), abs=1e-6)
    markers = [(m.model_id, m.marker_id) for m in frame.labeled_markers]
    assert markers == [(7, 2), (7, 3), (7, 4), (7, 5)]  # 7:1 is missing
    assert frame.labeled_markers[0].params == 11 and frame.labeled_markers[0].occluded
    assert not any(m.occluded for m in frame.labeled_markers[1:])


@needs_fixtures
def test_natnet_2_10_frame():
    frame = decode_frame(read("python_natnet/mocapframe_packet_v2.bin"), (2, 10))
    assert frame.frame_number == 109238
    assert [(s.name, len(s.positions)) for s in frame.marker_sets] == [
        ("RigidBody 1", 3),
        ("Karlie", 37),
        ("all", 40),
    ]
    assert len(frame.unlabeled_markers) == 4
    (rb,) = frame.rigid_bodies
    assert rb.id == 1
    assert rb.position == pytest.approx((1.38, 1.21, 1.62), abs=0.005)
    assert rb.quaternion_xyzw == pytest.approx((-0.74, 0.51, 0.12, -0.42), abs=0.005)
    assert rb.mean_error == 0.0 and rb.params == 0 and rb.tracking_valid is False
    assert len(rb.marker_positions) == 3 and rb.marker_ids == (1, 2, 3)  # the 2.x RB layout
    (skel,) = frame.skeletons
    assert skel.id == 4
    # ids 262145..262165 = 4 << 16 | bone; Motive sends bone 17 after 20.
    assert sorted(b.id for b in skel.rigid_bodies) == [(4 << 16) | i for i in range(1, 22)]
    assert len(frame.labeled_markers) == 44
    first, last = frame.labeled_markers[0], frame.labeled_markers[-1]
    assert (first.model_id, first.marker_id) == (4, 5) and (last.model_id, last.marker_id) == (0, 7637)
    assert first.residual is None  # no residual before 3.0
    assert frame.force_plates == () and frame.devices == ()
    assert frame.legacy_latency == pytest.approx(1.249, abs=1e-3)
    assert frame.timestamp == pytest.approx(910.32, abs=0.005)
    assert frame.camera_mid_exposure_ticks is None and frame.system_latency_s(CLOCK_HZ) is None


@needs_fixtures
def test_natnet_2_5_frames_have_no_timestamp_and_no_params():
    info = decode_packet(read("natnet-decode/frame-motive-1.5.0-000.bin"), None)
    assert info == ServerInfo("NatNetLib", NatNetVersion(2, 5), NatNetVersion(2, 5))
    frames = [
        decode_frame(read(f"natnet-decode/frame-motive-1.5.0-00{i}.bin"), info.natnet_version) for i in (1, 2)
    ]
    assert [f.frame_number for f in frames] == [92881, 92882]
    frame = frames[0]
    assert [s.name for s in frame.marker_sets] == ["Rigid Body 1", "all"]
    expected = [(-0.30157, 0.08478, 1.11433), (-0.23079, 0.04755, 1.13532), (-0.25712, -0.01496, 1.12091)]
    for got, want in zip(frame.marker_sets[0].positions, expected, strict=True):
        assert got == pytest.approx(want, abs=1e-5)
    close(frame.unlabeled_markers, [(-0.24561, 0.16878, 1.27533), (-0.11109, 0.12732, 1.24005)], 1e-5)
    (rb,) = frame.rigid_bodies
    assert rb.id == 1 and rb.marker_ids == (1, 2, 3)
    assert rb.position == pytest.approx((-0.26316, 0.03913, 1.12352), abs=1e-5)
    assert rb.quaternion_xyzw == pytest.approx((0, 0, 0, 1), abs=0.002)
    assert rb.params is None and rb.tracking_valid is None  # no params before 2.6
    assert frame.skeletons == () and len(frame.labeled_markers) == 3
    assert all(m.params is None and m.residual is None for m in frame.labeled_markers)
    assert frame.timestamp is None and frame.params is None
    assert [f.legacy_latency for f in frames] == pytest.approx([775.3009, 775.3092], abs=1e-4)


@needs_fixtures
def test_natnet_2_6_frames_have_f32_timestamp():
    info = decode_packet(read("python-optirx/frame-motive-1.6b2-000.bin"), None)
    assert info.natnet_version == NatNetVersion(2, 6) and info.app_name == "NatNetLib"
    frames = [decode_frame(read(f"python-optirx/frame-motive-1.6b2-00{i}.bin"), (2, 6)) for i in (1, 2)]
    assert [f.frame_number for f in frames] == [23796, 23797]
    frame = frames[0]
    assert [(s.name, len(s.positions)) for s in frame.marker_sets] == [("Rigid Body 1", 3), ("all", 3)]
    assert len(frame.unlabeled_markers) == 2
    (rb,) = frame.rigid_bodies
    assert rb.id == 1 and rb.params == 1
    assert rb.position == pytest.approx((-0.263210, 0.039225, 1.124788), abs=1e-6)
    assert rb.quaternion_xyzw == pytest.approx((0.000151, 0.001447, 0.002881, 0.999995), abs=1e-6)
    assert [m.params for m in frame.labeled_markers] == [2, 2, 2]
    assert frame.timestamp == f32(199.66487) and frame.legacy_latency == f32(199.66487)
    assert frame.params == 0


@needs_fixtures
def test_natnet_2_7_frames_have_f64_timestamp():
    frames = [decode_frame(read(f"natnet-decode/frame-motive-1.7.2-00{i}.bin"), (2, 7)) for i in (1, 2)]
    assert [f.frame_number for f in frames] == [411213, 411214]
    frame = frames[0]
    (rb,) = frame.rigid_bodies
    expected = [
        (-0.053690, 0.099419, -1.398518),
        (0.047905, 0.115714, -1.436263),
        (0.023839, 0.072290, -1.388070),
    ]
    for got, want in zip(rb.marker_positions, expected, strict=True):
        assert got == pytest.approx(want, abs=1e-4)  # the origin test's values are to ~1e-4
    close(frame.unlabeled_markers, [(-0.254053, 0.055445, -1.432309), (-0.281266, 0.049510, -1.421349)], 1e-4)
    assert rb.id == 1 and rb.params == 1
    assert rb.position == pytest.approx((0.006020, 0.095808, -1.407597), abs=1e-6)
    assert rb.quaternion_xyzw == pytest.approx((0, 0, 0, 1), abs=1e-3)
    assert [m.id for m in frame.labeled_markers] == [1, 2, 3]  # plain ids, no model word in 2.7
    assert frame.timestamp == pytest.approx(3426.775, abs=1e-9)
    assert frames[1].timestamp - frame.timestamp == pytest.approx(1 / 120, abs=1e-9)


@needs_fixtures
def test_natnet_2_9_frames_have_force_plate_section():
    frames = [decode_frame(read(f"natnet-decode/frame-motive-1.9.0-00{i}.bin"), (2, 9)) for i in (1, 2)]
    assert [f.frame_number for f in frames] == [11823217, 11823218]
    frame = frames[0]
    assert frame.marker_sets[0].name == "Triangle"
    close(
        frame.marker_sets[0].positions,
        [(0.344206, 0.015133, 0.150544), (0.193836, 0.015162, 0.155252), (0.200077, 0.016285, 0.355402)],
        1e-6,
    )
    assert frame.unlabeled_markers == ()
    (rb,) = frame.rigid_bodies
    assert rb.id == 2
    assert rb.position == pytest.approx((0.245339, 0.016960, 0.220160), abs=1e-6)
    assert rb.quaternion_xyzw == pytest.approx((0.001915, -0.016067, -0.000287, -0.999869), abs=1e-6)
    assert [m.id for m in frame.labeled_markers] == [131073, 131074, 131075]
    assert [(m.model_id, m.marker_id, m.params) for m in frame.labeled_markers] == [
        (2, 1, 10),
        (2, 2, 10),
        (2, 3, 10),
    ]
    assert frame.force_plates == () and frame.devices == ()


@needs_fixtures
def test_serverinfo_v3_reads_the_name_only_up_to_the_nul():
    data = read("python_natnet/serverinfo_packet_v3.bin")
    assert len(data) == 4 + 279
    assert data[4 + 6] == 0 and any(data[4 + 7 : 4 + 256])  # garbage after "Motive\0"
    info = decode_packet(data, None)
    assert info == ServerInfo(
        app_name="Motive",
        app_version=NatNetVersion(2, 1, 0, 0),
        natnet_version=NatNetVersion(3, 0, 0, 0),
        clock_frequency_hz=3312787,
        data_port=1511,
        is_multicast=True,
        multicast_group="239.255.42.99",
    )
    # Re-encode with the same garbage in the name field: byte for byte.
    assert encode_server_info(info, name_padding=data[4 + 7 : 4 + 256]) == data
    assert decode_packet(encode_server_info(info), None) == info


@needs_fixtures
def test_serverinfo_v2_has_no_connection_fields():
    data = read("python_natnet/serverinfo_packet_v2.bin")
    assert len(data) == 4 + 264
    info = decode_packet(data, None)
    assert info == ServerInfo("Motive", NatNetVersion(1, 10), NatNetVersion(2, 10))
    assert info.clock_frequency_hz is None and info.multicast_group is None
    assert len(encode_server_info(info)) == 268


@needs_fixtures
def test_connect_discovery_echo_and_requestmodeldef_fixtures():
    v3 = decode_packet(read("python_natnet/connect_packet_v3.bin"), None)
    assert v3 == Connect("NatNetLib", NatNetVersion(3, 0), NatNetVersion(3, 0), None, None)
    v2 = decode_packet(read("python_natnet/connect_packet_v2.bin"), None)
    assert v2 == Connect("NatNetLib", NatNetVersion(2, 10), NatNetVersion(2, 10), None, None)
    disc = decode_packet(read("python_natnet/discovery_packet_v3.bin"), None)
    assert isinstance(disc, Discovery) and disc.name == "NatNetLib"
    assert decode_packet(read("python_natnet/echorequest_packet_v3.bin"), None) == EchoRequest(278554190)
    assert decode_packet(read("python_natnet/echoresponse_packet_v3.bin"), None) == EchoResponse(
        278554190, 1416498545924
    )
    assert (
        read("python_natnet/requestmodeldef_packet_v3.bin")
        == encode_request_modeldef()
        == b"\x04\x00\x00\x00"
    )
    assert encode_echo_request(278554190) == read("python_natnet/echorequest_packet_v3.bin")
    assert encode_echo_response(278554190, 1416498545924) == read("python_natnet/echoresponse_packet_v3.bin")


@needs_fixtures
def test_modeldef_v3_racequad():
    defs = decode_model_definitions(read("python_natnet/modeldef_packet_v3.bin"), V30)
    (rb,) = defs.rigid_bodies
    assert (rb.name, rb.id, rb.parent_id, rb.offset) == ("RaceQuad", 2, -1, (0.0, 0.0, 0.0))
    expected = [
        (0.16115899, 0.0350516, -0.0321813),
        (-0.030819, 0.0397819, -0.0219901),
        (0.18753099, -0.0333833, 0.148081),
        (-0.0748715, 6.68607e-05, 0.0329233),
        (-0.0580382, -0.0319419, -0.136807),
    ]
    assert len(rb.marker_positions) == 5
    for got, want in zip(rb.marker_positions, expected, strict=True):
        assert np.array_equal(np.float32(got), np.float32(want))
    assert rb.marker_labels == (0, 0, 0, 0, 0) and rb.marker_names == ()  # names only from 4.0
    assert defs.marker_sets == (
        MarkerSetDescription("RaceQuad", tuple(f"Marker{i}" for i in range(1, 6))),
        MarkerSetDescription("all", tuple(f"RaceQuad_{i}" for i in range(1, 6))),
    )
    assert defs.rigid_body_by_id(2) is rb and defs.rigid_body_by_name("RaceQuad") is rb


@needs_fixtures
def test_modeldef_with_four_cameras():
    defs = decode_model_definitions(read("python_natnet/modeldef_packet_v3_2.bin"), V30)
    (rb,) = defs.rigid_bodies
    assert (rb.name, rb.id, len(rb.marker_positions)) == ("crossbow", 54, 7)
    assert [m.name for m in defs.marker_sets] == ["crossbow", "all"]
    assert [c.name for c in defs.cameras] == [f"Prime 13 #{n}" for n in (28108, 28107, 28105, 28106)]
    cam = defs.cameras[0]
    assert cam.position == pytest.approx((-1.68580, 2.58214, -3.47314), abs=1e-5)
    assert cam.quaternion_xyzw == pytest.approx((0.070312, 0.920340, 0.223471, -0.313194), abs=1e-6)


@needs_fixtures
def test_modeldef_skeleton_v3():
    defs = decode_model_definitions(read("python_natnet/modeldef_packet_skeleton_v3.bin"), V30)
    (skel,) = defs.skeletons
    assert (skel.name, skel.id, len(skel.bones)) == ("Skeleton 002", 3, 21)
    assert skel.bones[0].name == "Skeleton 002_Hip" and skel.bones[-1].name == "Skeleton 002_RToe"
    bone = skel.bones[0]
    assert (bone.id, bone.parent_id) == (1, 0)
    assert bone.offset == pytest.approx((0, 0.81755, 0), abs=1e-5)
    assert all(b.marker_positions == () for b in skel.bones)  # each bone carries nMarkers = 0
    assert sorted(b.id for b in skel.bones) == list(range(1, 22))
    assert [(m.name, len(m.marker_names)) for m in defs.marker_sets] == [("Skeleton 002", 37), ("all", 37)]


@needs_fixtures
def test_modeldef_v2_karlie():
    defs = decode_model_definitions(read("python_natnet/modeldef_packet_v2.bin"), (2, 10))
    assert defs.rigid_bodies == (RigidBodyDescription("RigidBody 1", 1, -1, (0.0, 0.0, 0.0)),)
    assert [(m.name, len(m.marker_names)) for m in defs.marker_sets] == [
        ("RigidBody 1", 3),
        ("Karlie", 37),
        ("all", 40),
    ]
    assert defs.marker_sets[0].marker_names == ("Marker1", "Marker2", "Marker3")
    (skel,) = defs.skeletons
    assert (skel.name, skel.id, len(skel.bones)) == ("Karlie", 4, 21)
    assert skel.bones[0].name == "Karlie_Hip"


# ----- the whole capture --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def capture() -> dict:
    if not FIXTURES.is_dir():
        pytest.skip(f"NatNet captures not found at {FIXTURES}")
    packets = walk(read("python_natnet/traffic_v3_packets.bin"))
    info = decode_packet(packets[1], None)
    assert isinstance(info, ServerInfo)
    decoded = [decode_packet(p, info.natnet_version) for p in packets]
    return {"packets": packets, "info": info, "decoded": decoded}


def test_capture_every_packet_decodes(capture):
    packets, decoded = capture["packets"], capture["decoded"]
    assert len(packets) == 550
    kinds: dict[str, int] = {}
    for msg in decoded:
        kinds[type(msg).__name__] = kinds.get(type(msg).__name__, 0) + 1
    assert kinds["FrameOfData"] == 518
    assert kinds["EchoRequest"] == kinds["EchoResponse"] == 9
    assert kinds["UnrecognizedRequest"] == 1 and kinds["ModelDefinitions"] == 1
    assert capture["info"].clock_frequency_hz == CLOCK_HZ and capture["info"].natnet_version == V30
    for packet, msg in zip(packets, decoded, strict=True):
        if isinstance(msg, FrameOfData):
            assert len(packet) == 336 and encode_frame(msg, V30) == packet


def test_capture_responses(capture):
    decoded = capture["decoded"]
    requests = [(i, m.command) for i, m in enumerate(decoded) if isinstance(m, Request)]
    commands = [c for _, c in requests]
    assert "FrameRate" in commands and "AnalogSamplesPerMocapFrame" in commands and "TestRequest" in commands

    def reply_to(command: str, kind: type) -> object:
        index = commands.index(command)
        start = requests[index][0]
        return next(m for m in decoded[start + 1 :] if isinstance(m, kind))

    frame_rate = reply_to("FrameRate", Response)
    assert frame_rate.raw == b"\x00\x00\xf0\x42"
    assert frame_rate.as_float() == 120.0 and frame_rate.as_int() == 1123024896
    assert reply_to("AnalogSamplesPerMocapFrame", Response).as_int() == 0
    unrecognized = reply_to("TestRequest", UnrecognizedRequest)
    assert len(unrecognized.raw) == 264
    # Echo server stamps are in the frame tick domain (natnet.md §7).
    echo = next(m for m in decoded if isinstance(m, EchoResponse))
    assert echo == EchoResponse(278237946, 1416497739791)


def test_capture_frames_match_the_oracle_csv_exactly(capture):
    frames = [m for m in capture["decoded"] if isinstance(m, FrameOfData)]
    with (FIXTURES / "python_natnet" / "traffic_v3_rigidbodies.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(frames) == 518
    assert list(rows[0]) == [
        "frame_number", "rb_id", "x", "y", "z", "qx", "qy", "qz", "qw", "mean_error", "rb_params",
        "n_other_markers", "n_labeled_markers", "timestamp_s", "t_mid_exposure", "t_data_received",
        "t_transmit", "frame_params",
    ]  # fmt: skip
    for frame, row in zip(frames, rows, strict=True):
        assert frame.frame_number == int(row["frame_number"])
        (rb,) = frame.rigid_bodies
        assert rb.id == int(row["rb_id"])
        decoded = (*rb.position, *rb.quaternion_xyzw, rb.mean_error)
        texts = [row[k] for k in ("x", "y", "z", "qx", "qy", "qz", "qw", "mean_error")]
        assert [np.float32(v) for v in decoded] == [np.float32(t) for t in texts], frame.frame_number
        assert rb.params == int(row["rb_params"])
        assert len(frame.unlabeled_markers) == int(row["n_other_markers"])
        assert len(frame.labeled_markers) == int(row["n_labeled_markers"])
        assert frame.timestamp == float(row["timestamp_s"])
        assert frame.camera_mid_exposure_ticks == int(row["t_mid_exposure"])
        assert frame.camera_data_received_ticks == int(row["t_data_received"])
        assert frame.transmit_ticks == int(row["t_transmit"])
        assert frame.params == int(row["frame_params"])
    numbers = [f.frame_number for f in frames]
    assert numbers == list(range(162734, 163252))
    steps = np.diff([f.timestamp for f in frames])
    assert np.allclose(steps, 1 / 120, rtol=0, atol=1e-9)


def test_capture_latencies_match_what_sample_client_printed(capture):
    frames = {m.frame_number: m for m in capture["decoded"] if isinstance(m, FrameOfData)}
    clock = capture["info"].clock_frequency_hz
    text = (FIXTURES / "python_natnet" / "raw" / "SampleClient_output.txt").read_text(errors="replace")
    blocks = re.split(r"^FrameID : ", text, flags=re.M)[1:]
    assert len(blocks) == 251
    for block in blocks:
        number = int(block.split("\n", 1)[0])
        frame = frames[number]
        software = re.search(r"^Software latency : ([\d.]+) milliseconds", block, re.M).group(1)
        system = re.search(r"^System latency : ([\d.]+) milliseconds", block, re.M).group(1)
        stamp = re.search(r"^Timestamp : ([\d.]+)", block, re.M).group(1)
        assert printed(frame.software_latency_s(clock) * 1e3) == software, number
        assert printed(frame.system_latency_s(clock) * 1e3) == system, number
        assert printed(frame.timestamp) == stamp, number
        pose = re.search(r"^\tx\ty\tz\tqx\tqy\tqz\tqw\n\t(.*)$", block, re.M).group(1).split("\t")
        rb = frame.rigid_bodies[0]
        assert [printed(v) for v in (*rb.position, *rb.quaternion_xyzw)] == pose, number
        assert f"Labeled Markers [Count={len(frame.labeled_markers)}]" in block
    assert min(frames) == 162734 and "5.50" in blocks[0] and "0.88" in blocks[0]


# ==================================================================================================
# Version layouts (natnet.md §5.1, §10 item 3)
# ==================================================================================================


def shaped_like_162734() -> FrameOfData:
    """Without the capture: a frame with the same sections (5 legacy markers, 1 RB, 6 labeled)."""
    return FrameOfData(
        frame_number=162734,
        unlabeled_markers=((f32(0.13), f32(1.51), f32(-0.89)),) * 5,
        rigid_bodies=(
            RigidBody(2, (f32(0.17), f32(1.45), f32(-0.73)), (0.0, f32(0.6), 0.0, f32(0.8)), f32(5e-4), 1),
        ),
        labeled_markers=tuple(
            LabeledMarker(LabeledMarker.make_id(m, k), (0.0, 1.5, 0.0), f32(0.02), 10, f32(2e-4))
            for m, k in ((2, 1), (2, 2), (2, 3), (2, 4), (2, 5), (0, 50007))
        ),
        timestamp=1356.1166666666666,
        camera_mid_exposure_ticks=1416497730518,
        camera_data_received_ticks=1416497745808,
        transmit_ticks=1416497748722,
        params=0,
    )


@pytest.fixture
def frame_162734() -> FrameOfData:
    if FIXTURES.is_dir():
        return decode_frame(read("python_natnet/mocapframe_packet_v3.bin"), V30)
    return shaped_like_162734()


def test_4_0_and_3_1_frames_are_the_3_0_layout(frame_162734):
    b30 = encode_frame(frame_162734, (3, 0))
    assert encode_frame(frame_162734, (3, 1)) == b30 == encode_frame(frame_162734, (4, 0))
    for version in ((3, 1), (4, 0)):
        assert decode_frame(b30, version) == frame_162734


def test_4_1_frame_has_byte_counts_and_precision_stamps(frame_162734):
    frame = replace(
        frame_162734, precision_timestamp_secs=1_700_000_000, precision_timestamp_fraction=123456789
    )
    frame = replace(frame, params=0x0B)  # recording, models changed, bitstream changed
    b41 = encode_frame(frame, (4, 1))
    b30 = encode_frame(frame, (3, 0))
    n_sections = 8  # marker sets, legacy markers, RBs, skeletons, assets, labeled, force plates, devices
    # 3.x has 7 of the 8 sections; 4.1 adds the asset count, 8 byte counts and 8 precision bytes.
    assert len(b41) == len(b30) + 4 + 4 * n_sections + 8
    sections = sections_41(b41)  # walking the byte counts alone lands on the 54-byte suffix
    assert len(b30) == 336 and len(b41) == 380
    assert [(count, nbytes) for _, count, nbytes in sections] == [
        (0, 0),
        (5, 60),
        (1, 38),
        (0, 0),
        (0, 0),
        (6, 156),
        (0, 0),
        (0, 0),
    ]  # marker sets, legacy, RBs, skeletons, assets, labeled (6 x 26), force plates, devices
    assert struct.unpack_from("<QQQII", b41, len(b41) - 38) == (
        frame.camera_mid_exposure_ticks,
        frame.camera_data_received_ticks,
        frame.transmit_ticks,
        1_700_000_000,
        123456789,
    )
    assert peek_frame_params(b41) == peek_frame_params(b30) == 0x0B  # the len-6 cross-check agrees
    decoded = decode_frame(b41, (4, 1))
    assert decoded == frame and decoded.bitstream_changed and decoded.is_recording
    # A 4.1 frame read with the 3.x layout must fail, not give wrong values, and vice versa.
    for version in ((3, 0), (3, 1), (4, 0)):
        with pytest.raises(NatNetDecodeError):
            decode_frame(b41, version)
    with pytest.raises(NatNetDecodeError):
        decode_frame(b30, (4, 1))
    # 4.1 without the precision stamps (what P43, TS and LMC assume) is rejected...
    no_stamps = with_length(b41[: len(b41) - 14] + b41[len(b41) - 6 :])
    with pytest.raises(NatNetDecodeError):
        decode_frame(no_stamps, (4, 1))
    # ...and so is a 4.1 frame with one byte count wrong.
    bad = bytearray(b41)
    rb_offset, _, rb_bytes = sections[2]
    struct.pack_into("<i", bad, rb_offset + 4, rb_bytes - 1)  # the rigid body section's byte count
    with pytest.raises(NatNetDecodeError, match="rigid body"):
        decode_frame(bytes(bad), (4, 1))


# ==================================================================================================
# Round trips (natnet.md §5, §6): decode(encode(x)) == x for every supported version
# ==================================================================================================


def rich_rb(i: int, version: NatNetVersion) -> RigidBody:
    markers = version < (3, 0)
    return RigidBody(
        id=i,
        position=(f32(0.1 * i), f32(1.5), f32(-0.25 * i)),
        quaternion_xyzw=(f32(0.1), f32(-0.2), f32(0.3), f32(math.sqrt(1 - 0.14))),
        mean_error=f32(0.0003 * i),
        params=(i % 2) if version >= (2, 6) else None,
        marker_positions=((f32(0.5), f32(0.25), f32(i)),) * 2 if markers else (),
        marker_ids=(i, i + 100) if markers else (),
        marker_sizes=(f32(0.014), f32(0.016)) if markers else (),
    )


def rich_lm(model: int, marker: int, version: NatNetVersion) -> LabeledMarker:
    return LabeledMarker(
        id=LabeledMarker.make_id(model, marker),
        position=(f32(0.125 * marker), f32(-1.0), f32(2.5)),
        size=f32(0.0142),
        params=0x1A if version >= (2, 6) else None,
        residual=f32(0.00021) if version >= (3, 0) else None,
    )


def rich_frame(version: NatNetVersion | tuple[int, int]) -> FrameOfData:
    """A frame with something in every section the version has (natnet.md §5.1)."""
    v = NatNetVersion.coerce(version)
    modern, v41 = v >= (3, 0), v >= (4, 1)
    return FrameOfData(
        frame_number=162734 + v.minor,
        marker_sets=(
            MarkerSet("RaceQuad", ((f32(0.1), f32(0.2), f32(0.3)),) * 5),
            MarkerSet("all", ()),
            MarkerSet("ünïcode", ((0.0, 0.0, 0.0),)),
        ),
        unlabeled_markers=((f32(0.5), f32(-0.5), f32(1.25)),) * 3,
        rigid_bodies=tuple(rich_rb(i, v) for i in range(1, 4)),
        skeletons=(
            Skeleton(4, tuple(rich_rb((4 << 16) | b, v) for b in range(1, 4))),
            Skeleton(5, ()),
        ),
        assets=(
            Asset(7, (rich_rb(70, v),), (rich_lm(7, 1, v), rich_lm(7, 2, v))),
            Asset(8, (), ()),
        )
        if v41
        else (),
        labeled_markers=(rich_lm(2, 1, v), rich_lm(2, 5, v), rich_lm(0, 50007, v), rich_lm(65535, 65535, v)),
        force_plates=(AnalogData(1, ((f32(1.5), f32(2.5)), (), (f32(-3.0),))),) if v >= (2, 9) else (),
        devices=(AnalogData(2, ((f32(0.25),) * 4,)), AnalogData(3, ())) if v >= (2, 11) else (),
        legacy_latency=None if modern else f32(1.249),
        timecode=(1 << 24) | (2 << 16) | (3 << 8) | 4,
        timecode_subframe=7,
        timestamp=None if v < (2, 6) else (f32(910.3166) if v < (2, 7) else 1356.1166666666666),
        camera_mid_exposure_ticks=1416497730518 if modern else None,
        camera_data_received_ticks=1416497745808 if modern else None,
        transmit_ticks=1416497748722 if modern else None,
        precision_timestamp_secs=1_700_000_123 if v41 else None,
        precision_timestamp_fraction=0x89ABCDEF if v41 else None,
        params=0x03 if v >= (2, 6) else None,
        end_of_data=0,
    )


def rich_definitions(version: NatNetVersion | tuple[int, int]) -> ModelDefinitions:
    v = NatNetVersion.coerce(version)
    modern = v >= (3, 0)

    def rb_desc(name: str, rb_id: int, parent: int = -1) -> RigidBodyDescription:
        n = 3 if modern else 0
        return RigidBodyDescription(
            name=name,
            id=rb_id,
            parent_id=parent,
            offset=(f32(0.1), f32(0.2), f32(-0.3)),
            marker_positions=tuple((f32(0.01 * k), f32(0.02), f32(-0.03)) for k in range(n)),
            marker_labels=tuple(range(10, 10 + n)),
            marker_names=tuple(f"{name}_{k}" for k in range(n)) if v >= (4, 0) else (),
            # 4.2: every RBDesc (bones and asset bodies too) carries a rotation offset
            rotation_offset_xyzw=(0.0, f32(0.6), 0.0, f32(0.8)) if v >= (4, 2) else None,
        )

    return ModelDefinitions(
        marker_sets=(MarkerSetDescription("cf1", ("Marker1", "Marker2")), MarkerSetDescription("all", ())),
        rigid_bodies=(rb_desc("cf1", 1), rb_desc("cf2", 2)),
        skeletons=(SkeletonDescription("Karlie", 4, (rb_desc("Hip", 1, 0), rb_desc("Ab", 2, 1))),),
        force_plates=(
            ForcePlateDescription(
                id=1,
                serial="FP-001",
                width=f32(0.6),
                length=f32(0.4),
                origin=(0.0, f32(0.01), 0.0),
                calibration_matrix=tuple(tuple(f32(r + c / 16) for c in range(12)) for r in range(12)),
                corners=(
                    (0.0, 0.0, 0.0),
                    (f32(0.6), 0.0, 0.0),
                    (f32(0.6), 0.0, f32(0.4)),
                    (0.0, 0.0, f32(0.4)),
                ),
                plate_type=2,
                channel_data_type=1,
                channel_names=("Fx", "Fy", "Fz", "Mx", "My", "Mz"),
            ),
        )
        if modern
        else (),
        devices=(DeviceDescription(5, "NI-DAQ", "SN5", 3, 1, ("ai0", "ai1")),) if modern else (),
        cameras=(
            CameraDescription("Prime 13 #28108", (f32(-1.6858), f32(2.58214), 0.5), (0.0, 0.0, 0.0, 1.0)),
        )
        if modern
        else (),
        assets=(
            AssetDescription(
                "trained",
                1,
                9,
                (rb_desc("part", 91),),
                (AssetMarkerDescription("m1", 3, (0.5, 0.25, 0.0), f32(0.014), 2),),
            ),
        )
        if v >= (4, 1)
        else (),
    )


ALL_VERSIONS = [NatNetVersion(*v) for v in SUPPORTED_VERSIONS]


@pytest.mark.parametrize("version", ALL_VERSIONS, ids=str)
def test_frame_round_trip(version):
    frame = rich_frame(version)
    data = encode_frame(frame, version)
    assert decode_frame(data, version) == frame
    assert decode_packet(data, version) == frame
    assert encode_frame(decode_frame(data, version), version) == data
    assert peek_frame_params(data) == (frame.params or 0)
    empty = FrameOfData(frame_number=1)  # every section empty, suffix defaults
    assert encode_frame(decode_frame(encode_frame(empty, version), version), version) == encode_frame(
        empty, version
    )


@pytest.mark.parametrize("version", ALL_VERSIONS, ids=str)
def test_model_definitions_round_trip(version):
    defs = rich_definitions(version)
    data = encode_model_definitions(defs, version)
    assert decode_model_definitions(data, version) == defs
    assert decode_packet(data, version) == defs


def layout_signature(version: NatNetVersion) -> tuple:
    lay = codec._layout(version)
    return (lay.suffix.format, lay.sized, lay.rb_min, lay.lm.size, lay.skeletons, lay.labeled,
            lay.force_plates, lay.devices, lay.assets)  # fmt: skip


@pytest.mark.parametrize("encoded_as", ALL_VERSIONS, ids=str)
def test_frames_never_decode_with_another_versions_layout(encoded_as):
    data = encode_frame(rich_frame(encoded_as), encoded_as)
    for decode_as in ALL_VERSIONS:
        if layout_signature(decode_as) == layout_signature(encoded_as):
            assert decode_frame(data, decode_as) == rich_frame(encoded_as)
        else:
            with pytest.raises(NatNetDecodeError):
                decode_frame(data, decode_as)


def test_unknown_description_is_skipped_in_4_1_and_stops_before():
    defs = rich_definitions((4, 1))
    data = encode_model_definitions(defs, (4, 1), raw_descriptions=[(42, b"future\x00" + bytes(13))])
    got = decode_model_definitions(data, (4, 1))
    assert got.skipped_unknown == 1 and got.unknown_types == (42,) and got.complete
    assert replace(got, skipped_unknown=0, unknown_types=()) == defs

    # < 4.1: known descriptions before the unknown one are kept, the rest is not guessed at.
    rb = RigidBodyDescription("cf1", 1, -1, (0.0, 0.0, 0.0), ((0.5, 0.5, 0.5),), (0,), ())
    one = encode_model_definitions(ModelDefinitions(rigid_bodies=(rb,)), V30)
    payload = struct.pack("<i", 3) + one[8:] + struct.pack("<i", 42) + b"garbage that must not be parsed"
    got = decode_model_definitions(struct.pack("<HH", 5, len(payload)) + payload, V30)
    assert got.rigid_bodies == (rb,) and got.stopped_at_unknown == 42 and not got.complete
    assert got.unknown_types == (42,) and got.marker_sets == () and got.skipped_unknown == 0
    # Types a version does not have are unknown in it (assets are 4.1; cameras, plates, devices 3.0).
    asset_only = ModelDefinitions(assets=rich_definitions((4, 1)).assets)
    with pytest.raises(ValueError, match="cannot carry ASSET"):
        encode_model_definitions(asset_only, (4, 0))
    body = encode_model_definitions(asset_only, (4, 1))
    as_40 = struct.pack("<ii", 1, 6) + body[16:]  # drop the 4.1 size field
    got = decode_model_definitions(with_length(struct.pack("<HH", 5, 0) + as_40), (4, 0))
    assert got.stopped_at_unknown == 6


def test_4_1_description_byte_count_must_match():
    data = bytearray(
        encode_model_definitions(ModelDefinitions(marker_sets=(MarkerSetDescription("a", ("b",)),)), (4, 1))
    )
    struct.pack_into("<i", data, 12, struct.unpack_from("<i", data, 12)[0] + 1)  # size + 1
    with pytest.raises(NatNetDecodeError, match="byte count 9 at offset 12 does not fit"):
        decode_model_definitions(bytes(data), (4, 1))
    with pytest.raises(NatNetDecodeError, match="declares 9 bytes but parses to 8"):
        decode_model_definitions(with_length(bytes(data) + b"\x00"), (4, 1))


def test_command_messages_round_trip():
    messages = [
        Connect("NatNetLib", NatNetVersion(4, 1), NatNetVersion(4, 1), False, NatNetVersion(4, 1)),
        Connect("Ping", NatNetVersion(0, 0), NatNetVersion(0, 0), True, None),
        Discovery("NatNetLib", NatNetVersion(3, 0), NatNetVersion(3, 0), False, None),
        ServerInfo(
            "Motive",
            NatNetVersion(3, 1, 0, 0),
            NatNetVersion(4, 1, 0, 0),
            10_000_000,
            1511,
            False,
            "239.255.42.100",
        ),
        ServerInfo("Motive", NatNetVersion(1, 10), NatNetVersion(2, 10)),
        Request("Bitstream,4.1"),
        Response(b"\x00\x00\xf0\x42"),
        RequestModelDef(),
        RequestFrameOfData(),
        MessageString("Recording started"),
        Disconnect(),
        KeepAlive(),
        DisconnectByTimeout(),
        EchoRequest(2**64 - 1),
        EchoResponse(278554190, 1416498545924),
        UnrecognizedRequest(b"\x01\x02"),
    ]
    for msg in messages:
        got = decode_packet(encode_packet(msg), None)
        if isinstance(msg, Connect) and msg.bitstream_version is None:
            msg = replace(msg, bitstream_version=NatNetVersion(0, 0))  # sent as 0.0.0.0 = "current"
        assert got == msg


def test_encoders_write_the_documented_bytes():
    assert encode_keepalive() == b"\x0a\x00\x00\x00"
    assert encode_disconnect() == b"\x09\x00\x00\x00"
    assert encode_request_frame_of_data() == b"\x06\x00\x00\x00"
    assert encode_request("FrameRate") == b"\x02\x00\x0a\x00FrameRate\x00"
    assert encode_response_float(120.0) == b"\x03\x00\x04\x00\x00\x00\xf0\x42"
    assert decode_packet(encode_response_int(-3), None).as_int() == -3
    reply = decode_packet(encode_response_string("Bitstream,4.1.0"), None)
    assert reply.as_string() == "Bitstream,4.1.0" and reply.as_version() == NatNetVersion(4, 1, 0)
    assert decode_packet(encode_message_string("hi"), None) == MessageString("hi")
    assert encode_unrecognized_request()[:2] == b"\x64\x00"  # 100 decimal (natnet.md §3)
    connect = encode_connect((4, 1))
    assert len(connect) == 4 + 269 and connect[:4] == b"\x00\x00\x0d\x01"
    assert decode_packet(connect, None).bitstream_version == NatNetVersion(4, 1)
    assert decode_packet(encode_discovery(), None) == Discovery(
        "NatNetLib", NatNetVersion(4, 1), NatNetVersion(4, 1), False, NatNetVersion(0, 0)
    )
    with pytest.raises(ValueError):
        encode_echo_request(-1)
    with pytest.raises(ValueError):
        encode_request("bad\x00command")
    with pytest.raises(ValueError):
        encode_frame(FrameOfData(frame_number=2**31), (4, 1))


def test_encoder_refuses_sections_the_version_lacks():
    with pytest.raises(ValueError, match="assets"):
        encode_frame(rich_frame((4, 1)), (4, 0))
    with pytest.raises(ValueError, match="per-body marker"):
        encode_frame(FrameOfData(1, rigid_bodies=(rich_rb(1, NatNetVersion(2, 10)),)), (3, 0))
    with pytest.raises(ValueError, match="devices"):
        encode_frame(rich_frame((3, 0)), (2, 10))


def test_clients_requests_tolerate_a_trailing_nul():
    # The official Python sample sends 5 bytes for empty requests (natnet.md §3).
    assert decode_packet(b"\x0a\x00\x00\x00\x00", None) == KeepAlive()
    assert decode_packet(b"\x04\x00\x00\x00\x00", None) == RequestModelDef()
    assert decode_packet(encode_request("FrameRate") + b"\x00", None) == Request("FrameRate")
    assert decode_packet(b"\x00\x00\x05\x00Ping\x00", None) == Connect("Ping")  # P30/TS's CONNECT
    assert decode_packet(b"\x00\x00\x00\x00", None) == Connect("")  # LMC/MO's empty CONNECT


# ==================================================================================================
# Malformed input (natnet.md §1, §10 item 7)
# ==================================================================================================


def bytes_162734() -> bytes:
    """The 336-byte capture of frame 162734, or an encoding of a frame with its layout."""
    if FIXTURES.is_dir():
        return read("python_natnet/mocapframe_packet_v3.bin")
    return encode_frame(shaped_like_162734(), V30)


def test_negative_count_names_field_and_offset():
    data = bytearray(bytes_162734())
    struct.pack_into("<i", data, 76, -5)
    with pytest.raises(NatNetDecodeError) as err:
        decode_frame(bytes(data), V30)
    assert str(err.value) == "rigid body count -5 at offset 76"


def test_section_past_the_end_names_needs_and_left():
    data = with_length(bytes_162734()[:166])
    with pytest.raises(NatNetDecodeError) as err:
        decode_frame(data, V30)
    assert str(err.value) == (
        "labeled marker section runs past the end of the datagram (needs 156 bytes at 126, 40 left)"
    )


def test_header_checks():
    frame = encode_frame(rich_frame(V30), V30)
    with pytest.raises(NatNetDecodeError, match="shorter than the 4-byte header"):
        decode_packet(b"\x07\x00", V30)
    with pytest.raises(NatNetDecodeError, match="shorter than its header says"):
        decode_packet(frame[:-1], V30)
    with pytest.raises(NatNetDecodeError, match="after its declared"):
        decode_packet(frame + b"\x00", V30)  # server messages get no slack
    with pytest.raises(NatNetDecodeError, match="unknown message id 77"):
        decode_packet(b"\x4d\x00\x00\x00", V30)
    with pytest.raises(NatNetDecodeError, match="need the stream's NatNet version"):
        decode_packet(frame, None)
    for unknown in ((4, 3), (5, 0), (2, 4)):  # layouts no SDK sample describes: never guessed at
        with pytest.raises(NatNetDecodeError, match="not supported"):
            decode_frame(frame, unknown)
    with pytest.raises(NatNetDecodeError, match="expected a FRAMEOFDATA"):
        decode_frame(encode_keepalive(), V30)
    with pytest.raises(NatNetDecodeError, match="ends at offset"):
        decode_frame(with_length(frame + b"\x00\x00"), V30)  # two stray bytes inside the payload


def test_serverinfo_length_is_gated_on_its_version():
    info = ServerInfo(
        "Motive", NatNetVersion(3, 1), NatNetVersion(4, 1), 10_000_000, 1511, True, "239.255.42.99"
    )
    data = encode_server_info(info)
    assert len(data) == 4 + 279
    with pytest.raises(NatNetDecodeError, match="needs 279"):
        decode_packet(with_length(data[: 4 + 264]), None)
    with pytest.raises(NatNetDecodeError, match="shorter than the 264"):
        decode_packet(with_length(data[:100]), None)


def test_string_without_nul_and_bad_utf8():
    frame = rich_frame(V30)
    data = encode_frame(replace(frame, marker_sets=(MarkerSet("abc", ()),)), V30)
    cut = with_length(data[:12] + b"abcdefgh")  # the name never ends
    with pytest.raises(NatNetDecodeError, match="marker set name at offset 12 has no NUL"):
        decode_frame(cut, V30)
    raw = bytearray(data)
    raw[12:15] = b"\xff\xfe\x80"  # invalid UTF-8 is replaced, not an exception (TS PR #5)
    assert decode_frame(bytes(raw), V30).marker_sets[0].name == "\ufffd" * 3


def test_nan_and_inf_poses_are_exposed_not_rejected():
    rb = RigidBody(1, (math.nan, math.inf, -math.inf), (0.0, 0.0, 0.0, math.nan), math.nan, 1)
    frame = decode_frame(encode_frame(FrameOfData(5, rigid_bodies=(rb,)), (4, 1)), (4, 1))
    (got,) = frame.rigid_bodies
    assert math.isnan(got.position[0]) and got.position[1:] == (math.inf, -math.inf)
    assert math.isnan(got.quaternion_xyzw[3]) and math.isnan(got.mean_error)


def test_latency_helpers():
    frame = FrameOfData(1, camera_mid_exposure_ticks=0, camera_data_received_ticks=100, transmit_ticks=130)
    assert frame.system_latency_s(1000) is None and frame.camera_latency_s(1000) is None  # USB cameras
    assert frame.software_latency_s(1000) == pytest.approx(0.030)
    assert FrameOfData(1).software_latency_s(1000) is None  # 2.x: no ticks
    with pytest.raises(ValueError):
        frame.software_latency_s(0)


def test_versions():
    assert NatNetVersion.parse("4.1") == NatNetVersion(4, 1, 0, 0)
    assert NatNetVersion.parse("Bitstream,4.1.0") == NatNetVersion(4, 1)
    assert str(NatNetVersion.parse("3.0.1.2")) == "3.0.1.2"
    assert NatNetVersion(2, 10) < NatNetVersion(3, 0) < NatNetVersion(3, 0, 1) < NatNetVersion(4, 1)
    assert (
        NatNetVersion.coerce((4, 1))
        == NatNetVersion.coerce("4.1")
        == NatNetVersion.from_bytes(b"\x04\x01\x00\x00")
    )
    assert NatNetVersion(4, 1).at_least(4, 1) and not NatNetVersion(4, 0).at_least(4, 1)
    for bad in ("x", "4.1.0.0.0", "256.0"):
        with pytest.raises(ValueError):
            NatNetVersion.parse(bad)
    assert is_supported_version("4.1") and is_supported_version((2, 5)) and is_supported_version("4.2")
    assert not is_supported_version((4, 3)) and not is_supported_version((5, 0))
    assert [int(m) for m in MessageId] == [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 100]


def test_decode_accepts_any_bytes_like():
    data = encode_frame(rich_frame((4, 1)), (4, 1))
    expected = decode_frame(data, (4, 1))
    assert decode_frame(bytearray(data), (4, 1)) == expected
    assert decode_packet(memoryview(data), NatNetVersion(4, 1)) == expected
    with pytest.raises(NatNetDecodeError):
        decode_packet(12345, V30)  # type: ignore[arg-type]


# ==================================================================================================
# Speed (the brief: >= 50,000 frames/s for a 4.1 frame of 10 rigid bodies on one core)
# ==================================================================================================


def test_bench_decode_reports_consistent_figures():
    """A measurement, not a target: the throughput figure lives in docs/BENCHMARKS.md (a test must
    not fail because the machine is slow or a hypervisor takes the CPU)."""
    result = bench_decode(frames=2_000)
    assert set(result) == {"frames_per_s", "us_per_frame", "bytes"}
    assert result["bytes"] == 4 + 4 + 8 * 8 + 10 * 38 + 54  # header, frame no., 8 sized sections, suffix
    assert result["frames_per_s"] > 0.0
    assert result["us_per_frame"] == pytest.approx(1e6 / result["frames_per_s"], rel=1e-6)


# ==================================================================================================
# Encoder limits, one at a time (each refusal alone, so that two checks cannot hide behind each other)
# ==================================================================================================


@pytest.mark.parametrize("encode", [
    lambda name: encode_connect((4, 1), name=name),
    lambda name: encode_discovery(name=name),
    lambda name: encode_server_info(ServerInfo(name, NatNetVersion(4, 1), NatNetVersion(4, 1), 1_000_000)),
], ids=["connect", "discovery", "serverinfo"])
def test_the_256_byte_name_field_takes_255_bytes_and_no_nul(encode):
    assert len(encode("n" * 255)) in (4 + 269, 4 + 279)  # the longest name: 255 bytes and its NUL
    with pytest.raises(ValueError, match="must be < 256 UTF-8 bytes without NUL"):
        encode("n" * 256)  # no room for the NUL
    with pytest.raises(ValueError, match="must be < 256 UTF-8 bytes without NUL"):
        encode("é" * 128)  # 128 characters, 256 bytes
    with pytest.raises(ValueError, match="without NUL"):
        encode("Motive\x00")  # short, but a NUL would end it early


@pytest.mark.parametrize(("kwargs", "ok"), [
    ({"frames": 1, "rigid_bodies": 0}, True),
    ({"frames": 0, "rigid_bodies": 1}, False),
    ({"frames": 1, "rigid_bodies": -1}, False),
])
def test_bench_decode_refuses_an_empty_run_and_a_negative_body_count(kwargs, ok):
    if ok:
        assert bench_decode(**kwargs)["bytes"] == 4 + 4 + 8 * 8 + 54  # no body: sections and suffix
    else:
        with pytest.raises(ValueError, match="frames must be >= 1 and rigid_bodies >= 0"):
            bench_decode(**kwargs)


def test_a_4_1_section_with_items_but_no_bytes_is_named_for_its_items():
    # a marker-set section that claims one set in a byte count of 0: the byte count itself fits the
    # datagram, its items do not fit the byte count, and that is what the error says
    data = bytearray(encode_frame(FrameOfData(7), (4, 1)))
    assert data[8:16] == bytes(8)  # the empty marker-set section: count 0, byte count 0
    data[8:16] = struct.pack("<ii", 1, 0)
    with pytest.raises(NatNetDecodeError, match="marker set section of 1 items needs at least 5 bytes at 16, "
                                                "but its byte count is 0"):
        decode_frame(bytes(data), (4, 1))


def test_a_4_2_rigid_body_description_without_rotation_offset_sends_the_identity():
    rb = RigidBodyDescription("cf1", 1, -1, (0.0, 0.0, 0.0), ((0.01, 0.0, 0.0),), (0,), ("m1",))
    got = decode_model_definitions(encode_model_definitions(ModelDefinitions(rigid_bodies=(rb,)), (4, 2)),
                                   (4, 2))
    assert got.rigid_bodies[0].rotation_offset_xyzw == (0.0, 0.0, 0.0, 1.0)


@pytest.mark.parametrize("markers", [
    {"marker_positions": ((0.01, 0.0, 0.0),)},
    {"marker_labels": (3,)},
    {"marker_names": ("m1",)},
], ids=["positions", "labels", "names"])
def test_marker_data_of_a_rigid_body_description_needs_natnet_3(markers):
    rb = RigidBodyDescription("cf1", 1, **markers)
    with pytest.raises(ValueError, match=r"marker data needs NatNet >= 3\.0"):
        encode_model_definitions(ModelDefinitions(rigid_bodies=(rb,)), (2, 10))
    assert encode_model_definitions(ModelDefinitions(rigid_bodies=(RigidBodyDescription("cf1", 1),)), (2, 10))


# ==================================================================================================
# Truncated and inconsistent frames: every error is a NatNetDecodeError that says what ran short
# ==================================================================================================


def _with_length(payload: bytes) -> bytes:
    """A FRAMEOF DATA datagram around ``payload`` (the frame after its 4-byte header)."""
    return struct.pack("<HH", MessageId.FRAMEOFDATA, len(payload)) + payload


@pytest.mark.parametrize("version", [NatNetVersion(2, 10), V30, NatNetVersion(4, 1)], ids=str)
def test_every_truncation_of_a_frame_is_named_not_an_internal_error(version):
    full = encode_frame(rich_frame(version), version)
    for cut in range(0, len(full) - 4):
        data = _with_length(full[4:4 + cut])
        with pytest.raises(NatNetDecodeError) as err:
            decode_frame(data, version)
        assert "internal decoder error" not in str(err.value), (cut, err.value)


def test_a_frame_too_short_for_its_number_says_so():
    with pytest.raises(NatNetDecodeError, match=r"^frame number runs past the end of the datagram "
                                                r"\(needs 4 bytes at 4, 2 left\)$"):
        decode_frame(_with_length(b"\x07\x00"), V30)


def test_section_and_list_counts_that_cannot_fit_name_the_bytes_they_need():
    rb = RigidBody(5, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0))
    data = bytearray(encode_frame(FrameOfData(7, skeletons=(Skeleton(1, (rb,)),)), V30))
    # 3.0: marker sets, legacy markers, rigid bodies (empty, 4 bytes each), then the skeletons at 20
    assert struct.unpack_from("<iii", data, 20) == (1, 1, 1)  # 1 skeleton, id 1, 1 bone
    too_many_skeletons = bytearray(data)
    struct.pack_into("<i", too_many_skeletons, 20, 1000)
    with pytest.raises(NatNetDecodeError, match=r"skeleton section runs past .* \(needs 8000 bytes at 24, "):
        decode_frame(bytes(too_many_skeletons), V30)
    # two skeletons, the datagram cut right after the second one's id: what runs short is its bone
    # count, not the id
    two = encode_frame(FrameOfData(7, skeletons=(Skeleton(1, (rb,)), Skeleton(2, ()))), V30)
    second = two.index(struct.pack("<ii", 2, 0), 32)
    with pytest.raises(NatNetDecodeError, match=rf"^skeleton bone count runs past the end of the datagram "
                                                rf"\(needs 4 bytes at {second + 4}, 0 left\)$"):
        decode_frame(_with_length(two[4:second + 4]), V30)
    too_many_bones = bytearray(data)
    struct.pack_into("<i", too_many_bones, 28, 1000)
    need = 1000 * codec._layout(V30).rb_min
    with pytest.raises(NatNetDecodeError,
                       match=rf"skeleton bone list runs past .* \(needs {need} bytes at 32, "):
        decode_frame(bytes(too_many_bones), V30)


def test_a_4_1_asset_cut_inside_its_section_is_named():
    rb = RigidBody(5, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0))
    frame = FrameOfData(7, assets=(Asset(1, (rb,), ()), Asset(2, (), ())))
    data = bytearray(encode_frame(frame, (4, 1)))
    # four empty sized sections (8 bytes each) from 8, then the assets' count and byte count at 40:
    # the first asset is 4 + 4 + 38 + 4 = 50 bytes, the second 12
    assert struct.unpack_from("<ii", data, 40) == (2, 62)
    struct.pack_into("<i", data, 44, 52)  # the section ends 2 bytes into the second asset
    with pytest.raises(NatNetDecodeError,
                       match=r"^asset id runs past the end of the datagram \(needs 4 bytes at 98, 2 left\)$"):
        decode_frame(bytes(data), (4, 1))


def test_a_2_x_rigid_body_needs_as_many_marker_ids_and_sizes_as_positions():
    pose = (5, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0))
    for ids, sizes in (((1, 2), (0.01,)), ((1,), (0.01, 0.02)), ((), (0.01,)), ((1,), ())):
        rb = RigidBody(*pose, marker_positions=((0.0, 0.0, 0.0),), marker_ids=ids, marker_sizes=sizes)
        with pytest.raises(ValueError, match="marker positions, ids and sizes differ in length"):
            encode_frame(FrameOfData(1, rigid_bodies=(rb,)), NatNetVersion(2, 10))
