"""NatNet 4.2: frames and descriptions checked against bytes built from the SDK's own layout, the
simulated Motive streaming 4.2 (and pinned to it with ``Bitstream,4.2``), and a Motive that streams
a version the client cannot decode (one clear line, never a decoded frame, never a flight).

The layout the byte builders below follow is the official SDK 4.2 PacketClient, read from
whoenig/NatNetSDKCrossplatform @a4627eb ``samples/PacketClient/PacketClient.cpp`` (unchanged in SDK
4.3, c9d37e4): ``UnpackDescription`` (int32 count; per description int32 type, int32 byte size,
body), ``UnpackRigidBodyDescription`` (name, id, parent, f32[3] offset, **f32[4] rotation offset
from 4.2**, nMarkers, positions, labels, names), ``UnpackSkeletonDescription``,
``UnpackAssetDescription`` / ``UnpackMarkerDescription``, ``UnpackForcePlateDescription``,
``UnpackDeviceDescription``, ``UnpackCameraDescription``, ``UnpackMarkersetDescription``, and for
frames ``UnpackFrameData`` with ``UnpackDataSize`` (byte count after each count, from 4.1),
``UnpackAssetData`` and ``UnpackFrameSuffixData``. They use only ``struct``, never the project's
encoder, so an encoder and decoder wrong in the same way cannot pass.
"""

from __future__ import annotations

import asyncio
import dataclasses
import socket
import struct
import threading

import numpy as np
import pytest

from groundstation.drivers.optitrack_natnet.client import (
    SUPPORTED_STREAM_VERSIONS,
    MocapError,
    NatNetClient,
    NatNetClientConfig,
    UnsupportedVersionError,
)
from groundstation.drivers.optitrack_natnet.natnet_codec import (
    decode_frame,
    decode_model_definitions,
    decode_packet,
    encode_model_definitions,
    encode_response_float,
    encode_response_int,
    encode_server_info,
    peek_frame_params,
)
from groundstation.drivers.optitrack_natnet.natnet_types import (
    Connect,
    ModelDefinitions,
    NatNetDecodeError,
    NatNetVersion,
    Request,
    RequestModelDef,
    RigidBodyDescription,
    ServerInfo,
)
from groundstation.drivers.optitrack_natnet.sim.motive import (
    NO_NOISE,
    MotiveBody,
    MotiveConfig,
    SimulatedMotive,
)

V42 = NatNetVersion(4, 2)


def f32(x: float) -> float:
    return float(np.float32(x))


# ----- bytes from the SDK's layout (PacketClient.cpp @a4627eb), struct only ---------------------------


def cstr(text: str) -> bytes:
    return text.encode() + b"\x00"


def sdk_rb_description(name, rb_id, parent, offset, rotation, markers) -> bytes:
    """UnpackRigidBodyDescription, 4.2: ... offset f32[3], rotation f32[4], nMarkers, positions
    (all), labels (all), names (all)."""
    body = cstr(name) + struct.pack("<ii3f4f", rb_id, parent, *offset, *rotation)
    body += struct.pack("<i", len(markers))
    body += b"".join(struct.pack("<3f", *pos) for pos, _, _ in markers)
    body += b"".join(struct.pack("<i", label) for _, label, _ in markers)
    return body + b"".join(cstr(n) for _, _, n in markers)


def sdk_modeldef(descriptions: list[tuple[int, bytes]]) -> bytes:
    """UnpackDescription: int32 count, then per description int32 type, int32 size, body."""
    payload = struct.pack("<i", len(descriptions))
    payload += b"".join(struct.pack("<ii", t, len(b)) + b for t, b in descriptions)
    return struct.pack("<HH", 5, len(payload)) + payload


MARKERS = [((0.01, 0.0, 0.02), 0, "m1"), ((-0.01, 0.0, 0.02), 7, "m2")]
ROT_CF1 = (0.0, 0.0, 0.6, 0.8)
ROT_HIP = (0.6, 0.0, 0.0, 0.8)
ROT_AB = (0.0, 0.8, 0.0, 0.6)
ROT_PART = (0.0, 0.0, 0.0, 1.0)


def sdk_42_modeldef() -> bytes:
    """One description of every type, in the order the project's encoder writes them (so that the
    encoder can be checked against these bytes too)."""
    rb = sdk_rb_description("cf1", 1, -1, (0.1, 0.2, -0.3), ROT_CF1, MARKERS)
    skeleton = cstr("Karlie") + struct.pack("<ii", 4, 2)
    skeleton += sdk_rb_description("Hip", 1, 0, (0.0, 1.0, 0.0), ROT_HIP, [])
    skeleton += sdk_rb_description("Ab", 2, 1, (0.0, 0.1, 0.0), ROT_AB, [])
    asset = cstr("trained") + struct.pack("<iii", 1, 9, 1)
    asset += sdk_rb_description("part", 91, -1, (0.0, 0.0, 0.0), ROT_PART, [((0.0, 0.0, 0.01), 0, "p")])
    asset += struct.pack("<i", 1) + cstr("am1") + struct.pack("<i3ffh", 3, 0.5, 0.25, 0.0, 0.014, 2)
    marker_set = cstr("cf1") + struct.pack("<i", 2) + cstr("Marker1") + cstr("Marker2")
    plate = struct.pack("<i", 1) + cstr("FP-001") + struct.pack("<2f3f", 0.6, 0.4, 0.0, 0.01, 0.0)
    plate += struct.pack("<144f", *[r + c / 16 for r in range(12) for c in range(12)])
    plate += struct.pack("<12f", 0, 0, 0, 0.6, 0, 0, 0.6, 0, 0.4, 0, 0, 0.4)
    plate += struct.pack("<iii", 2, 1, 2) + cstr("Fx") + cstr("Fy")
    device = struct.pack("<i", 5) + cstr("NI-DAQ") + cstr("SN5") + struct.pack("<iii", 3, 1, 1) + cstr("ai0")
    camera = cstr("Prime 13 #28108") + struct.pack("<3f4f", -1.6858, 2.58214, 0.5, 0.0, 0.0, 0.0, 1.0)
    return sdk_modeldef([(1, rb), (2, skeleton), (6, asset), (0, marker_set), (3, plate), (4, device),
                         (5, camera)])


def sdk_42_frame(params: int = 0x02) -> bytes:
    """UnpackFrameData, 4.2 (the 4.1 layout): every section count is followed by its byte size."""
    def section(n: int, items: bytes) -> bytes:
        return struct.pack("<ii", n, len(items)) + items

    rb1 = struct.pack("<i7ffh", 1, 0.5, 1.0, -0.25, 0.0, 0.6, 0.0, 0.8, 0.0003, 1)
    rb2 = struct.pack("<i7ffh", 2, -1.0, 0.3, 2.0, 0.0, 0.0, 0.0, 1.0, 0.0004, 0)  # not tracked
    bone = struct.pack("<i7ffh", (4 << 16) | 1, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1)
    asset_rb = struct.pack("<i7ffh", 91, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0, 0.0001, 1)
    asset_marker = struct.pack("<i4fhf", 3, 0.5, 0.25, 0.0, 0.014, 2, 0.0002)
    labeled = struct.pack("<i4fhf", (1 << 16) | 2, 0.51, 1.02, -0.25, 0.014, 0x0A, 0.0001)
    payload = struct.pack("<i", 162734)
    payload += section(1, cstr("cf1") + struct.pack("<i6f", 2, 0.51, 1.02, -0.25, 0.49, 1.0, -0.26))
    payload += section(1, struct.pack("<3f", 3.0, 0.0, 3.0))                     # legacy markers
    payload += section(2, rb1 + rb2)
    payload += section(1, struct.pack("<ii", 4, 1) + bone)                         # skeletons
    payload += section(1, struct.pack("<ii", 9, 1) + asset_rb + struct.pack("<i", 1) + asset_marker)
    payload += section(1, labeled)
    payload += section(1, struct.pack("<iii2f", 1, 1, 2, 10.0, 11.0))             # force plates
    payload += section(0, b"")                                                     # devices
    payload += struct.pack("<IId3Q", 0x01020304, 0, 1356.1166666666666, 1416497730518, 1416497745808,
                           1416497748722)
    payload += struct.pack("<II", 1734567890, 123456)      # precision (PTP) stamps, from 4.1
    payload += struct.pack("<hi", params, 0)                # params, end-of-data tag
    return struct.pack("<HH", 7, len(payload)) + payload


# ----- codec -------------------------------------------------------------------------------------------


def test_a_4_2_modeldef_built_from_the_sdk_layout_decodes_with_every_rotation_offset():
    data = sdk_42_modeldef()
    defs = decode_model_definitions(data, V42)
    assert defs.complete and defs.unknown_types == ()
    (rb,) = defs.rigid_bodies
    assert (rb.name, rb.id, rb.parent_id) == ("cf1", 1, -1)
    assert rb.offset == (f32(0.1), f32(0.2), f32(-0.3))
    assert rb.rotation_offset_xyzw == tuple(f32(v) for v in ROT_CF1)
    # what follows the rotation offset is still read in place: the markers, labels and names
    assert rb.marker_positions == tuple(tuple(f32(v) for v in pos) for pos, _, _ in MARKERS)
    assert rb.marker_labels == (0, 7) and rb.marker_names == ("m1", "m2")
    (skel,) = defs.skeletons
    assert [(b.name, b.parent_id, b.rotation_offset_xyzw) for b in skel.bones] == [
        ("Hip", 0, tuple(f32(v) for v in ROT_HIP)), ("Ab", 1, tuple(f32(v) for v in ROT_AB))]
    (asset,) = defs.assets
    assert asset.rigid_bodies[0].rotation_offset_xyzw == ROT_PART
    assert asset.rigid_bodies[0].marker_names == ("p",)
    assert (asset.markers[0].name, asset.markers[0].id, asset.markers[0].params) == ("am1", 3, 2)
    # the description types 4.2 leaves as in 4.1
    assert defs.marker_sets[0].marker_names == ("Marker1", "Marker2")
    assert defs.force_plates[0].channel_names == ("Fx", "Fy") and defs.force_plates[0].plate_type == 2
    assert defs.force_plates[0].calibration_matrix[11][11] == f32(11 + 11 / 16)
    assert defs.devices[0].name == "NI-DAQ" and defs.devices[0].channel_names == ("ai0",)
    assert defs.cameras[0].name == "Prime 13 #28108"
    assert decode_packet(data, "4.2") == defs
    # the project's encoder writes exactly the SDK's bytes
    assert encode_model_definitions(defs, V42) == data
    # read with the 4.1 layout, the 16 bytes are a size mismatch, not a silent misparse
    with pytest.raises(NatNetDecodeError, match=r"declares .* bytes but parses to"):
        decode_model_definitions(data, (4, 1))


def test_a_4_2_frame_built_from_the_sdk_layout_decodes():
    data = sdk_42_frame()
    frame = decode_frame(data, V42)
    assert frame.frame_number == 162734
    assert [rb.id for rb in frame.rigid_bodies] == [1, 2]
    rb1, rb2 = frame.rigid_bodies
    assert rb1.position == (0.5, 1.0, -0.25) and rb1.quaternion_xyzw == (0.0, f32(0.6), 0.0, f32(0.8))
    assert rb1.tracking_valid and rb2.tracking_valid is False and rb1.mean_error == f32(0.0003)
    assert frame.marker_sets[0].name == "cf1" and len(frame.marker_sets[0].positions) == 2
    assert frame.unlabeled_markers == ((3.0, 0.0, 3.0),)
    assert frame.skeletons[0].rigid_bodies[0].id == (4 << 16) | 1
    assert frame.assets[0].id == 9 and frame.assets[0].rigid_bodies[0].id == 91
    assert frame.assets[0].markers[0].residual == f32(0.0002)
    lm = frame.labeled_markers[0]
    assert (lm.model_id, lm.marker_id, lm.has_model, lm.point_cloud_solved) == (1, 2, True, True)
    assert frame.force_plates[0].channels == ((10.0, 11.0),) and frame.devices == ()
    assert frame.timecode_hmsf == (1, 2, 3, 4) and frame.timestamp == 1356.1166666666666
    assert (frame.precision_timestamp_secs, frame.precision_timestamp_fraction) == (1734567890, 123456)
    assert frame.system_latency_s(3312787) == pytest.approx(18204 / 3312787)
    assert frame.tracked_models_changed and frame.params == 0x02 and frame.end_of_data == 0
    assert peek_frame_params(data) == 0x02
    # 4.2 frames are 4.1 frames (no frame-path gate in the SDK mentions 4.2) ...
    assert decode_frame(data, (4, 1)) == frame
    # ... and not 4.0 ones (no byte counts, assets or precision stamps there)
    with pytest.raises(NatNetDecodeError):
        decode_frame(data, (4, 0))


def test_the_rotation_offset_exists_only_from_4_2():
    rb = RigidBodyDescription("cf1", 1, rotation_offset_xyzw=(0.0, 0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match=r"rotation offset needs NatNet >= 4\.2"):
        encode_model_definitions(ModelDefinitions(rigid_bodies=(rb,)), (4, 1))
    plain = ModelDefinitions(rigid_bodies=(RigidBodyDescription("cf1", 1),))
    as_41 = decode_model_definitions(encode_model_definitions(plain, (4, 1)), (4, 1))
    assert as_41.rigid_bodies[0].rotation_offset_xyzw is None           # absent, not the identity
    as_42 = decode_model_definitions(encode_model_definitions(plain, V42), V42)
    assert as_42.rigid_bodies[0].rotation_offset_xyzw == (0.0, 0.0, 0.0, 1.0)  # none given: identity
    # truncated inside the rotation offset: an error naming it, never a partial description
    body = cstr("cf1") + struct.pack("<ii3f", 1, -1, 0.0, 0.0, 0.0) + struct.pack("<2f", 0.0, 0.0)
    with pytest.raises(NatNetDecodeError, match="rotation offset"):
        decode_model_definitions(sdk_modeldef([(1, body)]), V42)


# ----- the client against the simulated Motive ----------------------------------------------------------

TRUTH = [MotiveBody(1, "cf1", (0.5, -0.25, 1.0), (1.0, 0.0, 0.0, 0.0))]


def run(coro, timeout: float = 20.0):
    return asyncio.run(asyncio.wait_for(coro, timeout))


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _listen(motive_config: MotiveConfig, client_config: dict, seconds: float = 10.0):
    """(client, motive, pose) once the client had a pose of cf1 from a simulated Motive (or
    ``seconds`` passed: a bound on a hang; a busy machine only delays the first pose)."""
    with SimulatedMotive(lambda: TRUTH, motive_config) as motive:
        async def main():
            cfg = NatNetClientConfig(command_port=motive.command_port, **client_config)
            async with NatNetClient(cfg) as client:
                end = asyncio.get_running_loop().time() + seconds
                while client.latest("cf1", max_age_s=1.0) is None and asyncio.get_running_loop().time() < end:
                    await asyncio.sleep(0.01)
                return client, client.latest("cf1", max_age_s=1.0)
        client, pose = run(main())
    return client, motive, pose


@pytest.mark.parametrize("multicast", [False, True])
def test_a_motive_streaming_4_2_is_decoded(multicast):
    config = MotiveConfig(natnet_version="4.2", command_port=0, noise=NO_NOISE, multicast=multicast,
                          data_port=_free_port() if multicast else 0)
    client, _, pose = _listen(config, {"multicast": multicast})
    assert client.version == V42 and client.health().unsupported_version is None
    assert client.models.rigid_bodies[0].rotation_offset_xyzw == (0.0, 0.0, 0.0, 1.0)   # a 4.2 MODELDEF
    assert pose is not None and pose.name == "cf1"
    np.testing.assert_allclose(pose.position, TRUTH[0].position, atol=1e-6)
    assert client.health().malformed == 0


def test_mocap_version_4_2_pins_the_bitstream_of_a_4_1_motive_in_unicast():
    config = MotiveConfig(natnet_version="4.1", command_port=0, data_port=0, noise=NO_NOISE)
    client, motive, pose = _listen(config, {"version": "4.2"})
    assert motive.version == V42 and client.version == V42       # Bitstream,4.2 asked and served
    assert client.models.rigid_bodies[0].rotation_offset_xyzw == (0.0, 0.0, 0.0, 1.0)
    assert pose is not None and client.health().malformed == 0
    assert "4.2" in SUPPORTED_STREAM_VERSIONS


def test_the_pin_is_not_asked_for_in_multicast():
    # Bitstream,x.y is unicast only (SDK 4.2 PacketClient, SDK 4.3 PythonSample): a multicast client
    # decodes what the server announces, as long as it can
    config = MotiveConfig(natnet_version="4.1", command_port=0, data_port=_free_port(), multicast=True,
                          noise=NO_NOISE)
    client, motive, pose = _listen(config, {"version": "4.2", "multicast": True})
    assert motive.version == NatNetVersion(4, 1) and client.version == NatNetVersion(4, 1)
    assert pose is not None and client.health().malformed == 0


@pytest.mark.parametrize("announced", ["5.0", "4.3", "2.10"])
def test_a_motive_streaming_a_version_the_client_cannot_decode_is_one_clear_line(announced):
    config = MotiveConfig(command_port=0, data_port=0, noise=NO_NOISE, announce_version=announced)
    with SimulatedMotive(lambda: TRUTH, config) as motive:
        client = NatNetClient(NatNetClientConfig(command_port=motive.command_port))

        async def main():
            with pytest.raises(UnsupportedVersionError) as caught:
                await client.connect()
            await asyncio.sleep(0.2)                 # frames keep coming: nothing may read them
            return caught.value
        error = run(main())
    line = str(error)
    assert isinstance(error, MocapError) and "\n" not in line and error.version == announced
    assert line.startswith(f"Motive streams NatNet {announced}; this station decodes NatNet 3.0-4.2")
    assert 'mocap.version = "4.2"' in line
    assert client.health().unsupported_version == announced
    assert client.frames == 0 and client.latest("cf1", max_age_s=10.0) is None and client.models is None
    assert client.local_address is None                                   # its sockets are closed


def test_a_pinned_version_makes_an_undecodable_motive_usable_in_unicast_only():
    config = MotiveConfig(command_port=0, data_port=0, noise=NO_NOISE, announce_version="5.0")
    client, motive, pose = _listen(config, {"version": "4.2"})
    assert client.version == V42 and client.health().unsupported_version is None and pose is not None
    assert motive.announced is None                   # the switch ended the announcement
    # in multicast the pin cannot be asked for: the line says unicast
    mc = MotiveConfig(command_port=0, data_port=_free_port(), multicast=True, noise=NO_NOISE,
                      announce_version="5.0")
    with SimulatedMotive(lambda: TRUTH, mc) as multicasting:
        async def main():
            cfg = NatNetClientConfig(command_port=multicasting.command_port, multicast=True, version="4.2")
            await NatNetClient(cfg).connect()
        with pytest.raises(UnsupportedVersionError, match="works in unicast only"):
            run(main())
    assert multicasting.version == NatNetVersion(4, 1) and multicasting.announced is not None  # no Bitstream


class _OldLayoutModeldefServer:
    """Accepts ``Bitstream,4.2`` but still answers the MODELDEF request in 4.1's layout (frames of a
    switch keep the old layout until one is flagged, natnet.md §5.6; a reply can too)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        v41 = NatNetVersion(4, 1)
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except (TimeoutError, OSError):
                continue
            msg = decode_packet(data, v41)
            if isinstance(msg, Connect):
                info = ServerInfo("Motive", NatNetVersion(3, 1), v41, 10_000_000, 1511, False, "239.1.1.1")
                self.sock.sendto(encode_server_info(info), addr)
            elif isinstance(msg, Request):
                reply = encode_response_float(120.0) if msg.command == "FrameRate" else encode_response_int(0)
                self.sock.sendto(reply, addr)
            elif isinstance(msg, RequestModelDef):
                defs = ModelDefinitions(rigid_bodies=(RigidBodyDescription("cf1", 1),))
                self.sock.sendto(encode_model_definitions(defs, v41), addr)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


def test_a_modeldef_still_in_the_old_layout_after_a_switch_to_4_2_is_read_in_that_layout():
    server = _OldLayoutModeldefServer()
    try:
        async def main():
            # (the timeout only bounds a hang: this connect must succeed, on a busy machine too)
            cfg = NatNetClientConfig(command_port=server.port, version="4.2", connect_timeout_s=10.0)
            async with NatNetClient(cfg) as client:
                return client
        client = run(main())
    finally:
        server.stop()
    assert client.version == V42 and client.body_names == {1: "cf1"} and client.malformed == 0


# ----- the station refuses to fly on a stream it cannot decode ------------------------------------------


@pytest.mark.realtime  # the simulated back end over loopback (tests/conftest.py), though nothing is timed
def test_the_realtime_station_never_contacts_a_drone_when_motive_streams_an_undecodable_version():
    from groundstation.config.station_config import parse_config
    from groundstation.station.realtime_service import RealtimeStation
    from groundstation.station.sim_backend import SimulatedBackEnd, free_udp_port, simulated_thrust_maps

    cfg = parse_config({
        "drones": [{"name": "cf1", "uri": "udp://127.0.0.1:19850", "start": [0.0, 0.0, 0.0],
                    "trajectory": {"kind": "hover", "duration_s": 1.0}}],
    }, "<test>", name="unsupported")
    base, natnet = free_udp_port(1), free_udp_port(2)
    backend = SimulatedBackEnd(cfg, base, natnet)
    # the back end's Motive, announcing a NatNet the station cannot decode
    pose_source = backend.motive.pose_source
    backend.motive.close()
    backend.motive = SimulatedMotive(pose_source, dataclasses.replace(backend.motive.config,
                                                                      announce_version="5.0"))
    station = RealtimeStation(cfg, [f"udp://127.0.0.1:{base}"], natnet, "unsupported",
                              thrust_maps=simulated_thrust_maps(cfg))
    backend.start()
    try:
        with pytest.raises(MocapError, match=r"^Motive streams NatNet 5\.0; this station decodes"):
            asyncio.run(station.run(5.0))
    finally:
        backend.stop()
    assert station.links == []                                      # no drone was ever connected
    assert station.mocap.health().unsupported_version == "5.0"
