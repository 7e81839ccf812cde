"""Fuzzing the NatNet decoder (shared/reference/natnet.md §10 item 7).

Every case must either decode or raise :class:`NatNetDecodeError`: never another exception, never
the decoder's internal fallback error, never a slow case or a big allocation. All randomness is
seeded, so a failure reproduces. The corpus is synthetic frames and model definitions of every
supported version (built with the encoder, so this file runs without ``shared/``), plus the real
captures when ``shared/fixtures/natnet`` is present beside the project root.

Case budget (about 190,000 decodes, well under 30 s here): random datagrams 30,000; every corpus
datagram truncated at every length, with and without a fixed-up header (~60,000); bit flips 40,000;
int32 overwrites with huge/negative values at every offset of every frame and model definition
(~55,000); every corpus frame decoded with every version's layout; and a tracemalloc-watched batch
of inflated counts.
"""

from __future__ import annotations

import contextlib
import random
import struct
import time
import tracemalloc

import pytest
from repo_paths import NATNET_FIXTURES

from groundstation.drivers.optitrack_natnet.natnet_codec import (
    SUPPORTED_VERSIONS,
    decode_packet,
    encode_frame,
    encode_model_definitions,
)
from groundstation.drivers.optitrack_natnet.natnet_types import (
    AnalogData,
    Asset,
    AssetDescription,
    AssetMarkerDescription,
    CameraDescription,
    DeviceDescription,
    ForcePlateDescription,
    FrameOfData,
    LabeledMarker,
    MarkerSet,
    MarkerSetDescription,
    MessageId,
    ModelDefinitions,
    NatNetDecodeError,
    NatNetVersion,
    RigidBody,
    RigidBodyDescription,
    Skeleton,
    SkeletonDescription,
)

FIXTURES = NATNET_FIXTURES
VERSIONS = [NatNetVersion(*v) for v in SUPPORTED_VERSIONS]
SLOWEST_CASE_S = 0.05  # a decode is ~10 µs; anything near this means a hang-like blow-up
NASTY_INT32 = (-1, -5, -(2**31), 2**31 - 1, 0x7FFF, 0x10000, 1_000_000, 0x40000000, 38, 4096)

CASES: dict[str, int] = {}


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def with_length(datagram: bytes) -> bytes:
    """Rewrite n_data_bytes to match, so the decoder gets past the header check."""
    if len(datagram) < 4:
        return datagram
    return (
        struct.pack("<HH", struct.unpack_from("<H", datagram)[0], (len(datagram) - 4) & 0xFFFF) + datagram[4:]
    )


# ----- corpus --------------------------------------------------------------------------------------


def synthetic_frame(v: NatNetVersion) -> FrameOfData:
    """Something in every section the version has (natnet.md §5.1)."""
    old = v < (3, 0)

    def rb(i: int) -> RigidBody:
        return RigidBody(
            i,
            (f32(0.1 * i), 1.0, -0.5),
            (0.0, f32(0.6), 0.0, f32(0.8)),
            f32(1e-4),
            1 if v >= (2, 6) else None,
            ((0.5, 0.5, 0.5), (1.0, 1.0, 1.0)) if old else (),
            (1, 2) if old else (),
            (f32(0.014), f32(0.014)) if old else (),
        )

    def lm(i: int) -> LabeledMarker:
        return LabeledMarker(
            LabeledMarker.make_id(2, i),
            (f32(0.1 * i), 1.5, -0.75),
            f32(0.014),
            10 if v >= (2, 6) else None,
            f32(2e-4) if v >= (3, 0) else None,
        )

    return FrameOfData(
        frame_number=1000 + v.minor,
        marker_sets=(MarkerSet("cf1", ((0.1, 0.2, 0.3),) * 3), MarkerSet("all", ((0.5, 0.5, 0.5),))),
        unlabeled_markers=((0.25, 0.5, 0.75),) * 2,
        rigid_bodies=tuple(rb(i) for i in range(1, 4)),
        skeletons=(Skeleton(4, (rb(262145), rb(262146))),),
        assets=(Asset(9, (rb(90),), (lm(1),)),) if v >= (4, 1) else (),
        labeled_markers=tuple(lm(i) for i in range(1, 5)),
        force_plates=(AnalogData(1, ((1.0, 2.0), (3.0,))),) if v >= (2, 9) else (),
        devices=(AnalogData(2, ((0.5,) * 3,)),) if v >= (2, 11) else (),
        legacy_latency=f32(1.25) if old else None,
        timecode=0x01020304,
        timecode_subframe=1,
        timestamp=None if v < (2, 6) else (f32(12.5) if v < (2, 7) else 12.508333333333333),
        camera_mid_exposure_ticks=None if old else 10_000,
        camera_data_received_ticks=None if old else 10_500,
        transmit_ticks=None if old else 10_600,
        precision_timestamp_secs=1_700_000_000 if v >= (4, 1) else None,
        precision_timestamp_fraction=12345 if v >= (4, 1) else None,
        params=2 if v >= (2, 6) else None,
    )


def synthetic_definitions(v: NatNetVersion) -> ModelDefinitions:
    modern = v >= (3, 0)
    n = 2 if modern else 0

    def rbd(name: str, i: int, parent: int = -1) -> RigidBodyDescription:
        return RigidBodyDescription(
            name,
            i,
            parent,
            (0.0, 0.1, 0.0),
            ((0.01, 0.02, 0.03),) * n,
            (0,) * n,
            ("m1", "m2")[:n] if v >= (4, 0) else (),
        )

    return ModelDefinitions(
        marker_sets=(MarkerSetDescription("cf1", ("Marker1", "Marker2")),),
        rigid_bodies=(rbd("cf1", 1), rbd("cf2", 2)),
        skeletons=(SkeletonDescription("Karlie", 4, (rbd("Hip", 1, 0), rbd("Ab", 2, 1))),),
        force_plates=(
            ForcePlateDescription(
                1,
                "FP1",
                0.6,
                0.4,
                (0.0, 0.0, 0.0),
                ((0.0,) * 12,) * 12,
                ((0.0, 0.0, 0.0),) * 4,
                1,
                1,
                ("Fz",),
            ),
        )
        if modern
        else (),
        devices=(DeviceDescription(2, "daq", "SN", 1, 1, ("ai0",)),) if modern else (),
        cameras=(CameraDescription("Prime 13 #1", (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0)),) if modern else (),
        assets=(
            AssetDescription(
                "a", 1, 9, (rbd("p", 91),), (AssetMarkerDescription("m", 1, (0.0, 0.0, 0.0), 0.01, 0),)
            ),
        )
        if v >= (4, 1)
        else (),
    )


def build_corpus() -> list[tuple[str, bytes, NatNetVersion]]:
    corpus = []
    for v in VERSIONS:
        corpus.append((f"frame {v}", encode_frame(synthetic_frame(v), v), v))
        corpus.append((f"modeldef {v}", encode_model_definitions(synthetic_definitions(v), v), v))
    if FIXTURES.is_dir():
        versions = {"1.5.0": (2, 5), "1.6b2": (2, 6), "1.7.2": (2, 7), "1.9.0": (2, 9)}
        for path in sorted(FIXTURES.rglob("*.bin")):
            if path.name == "traffic_v3_packets.bin":
                continue
            version = next((vv for key, vv in versions.items() if key in path.name), None)
            version = version or ((2, 10) if "_v2" in path.name else (3, 0))
            corpus.append((path.name, path.read_bytes(), NatNetVersion(*version)))
        # One capture packet of each message type (the 518 frames are alike; three are enough).
        blob = (FIXTURES / "python_natnet" / "traffic_v3_packets.bin").read_bytes()
        seen: dict[int, int] = {}
        off = 0
        while off < len(blob):
            msg_id, n = struct.unpack_from("<HH", blob, off)
            if seen.get(msg_id, 0) < (3 if msg_id == MessageId.FRAMEOFDATA else 1):
                seen[msg_id] = seen.get(msg_id, 0) + 1
                corpus.append((f"capture id {msg_id} @{off}", blob[off : off + 4 + n], NatNetVersion(3, 0)))
            off += 4 + n
    return corpus


CORPUS = build_corpus()
STRUCTURED = [item for item in CORPUS if item[1][:2] in (b"\x05\x00", b"\x07\x00")]  # MODELDEF, FRAME
# Offsets holding a small non-negative int32 (0..2000): the counts, byte counts, ids and flags,
# where an inflated value hurts; floats rarely look like that.
COUNT_LIKE = {
    label: [o for o in range(4, len(d) - 3) if 0 <= struct.unpack_from("<i", d, o)[0] <= 2000] or [4]
    for label, d, _ in STRUCTURED
}


# ----- the oracle ----------------------------------------------------------------------------------


class Checker:
    """Decode a case and insist on "a message or NatNetDecodeError", fast."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.cases = self.ok = 0
        self.slowest = 0.0

    def __call__(self, data: bytes, version: object, label: str) -> None:
        self.cases += 1
        t0 = time.perf_counter()
        try:
            msg = decode_packet(data, version)  # type: ignore[arg-type]
        except NatNetDecodeError as exc:
            # The decoder's last-resort wrapper means an explicit check is missing.
            assert "internal decoder error" not in str(exc), f"{label}: {exc}"
            msg = None
        except Exception as exc:  # anything else is the bug this file hunts
            pytest.fail(
                f"{self.name}/{label}: {type(exc).__name__}: {exc} on {data[:64].hex()}... ({len(data)} B)"
            )
        dt = time.perf_counter() - t0
        if dt > SLOWEST_CASE_S:  # a GC pause or a VM hiccup is not a hang: time it again
            dt = min(_time_once(data, version) for _ in range(3))
        self.slowest = max(self.slowest, dt)
        assert dt < SLOWEST_CASE_S, f"{label}: decode took {dt * 1e3:.1f} ms"
        if msg is None:
            return
        self.ok += 1
        if isinstance(msg, FrameOfData) and self.ok % 4 == 1:  # a quarter: repr + encode cost 10x a decode
            # An accepted frame is self-consistent: re-encoding gives the same bytes (unless a NaN
            # payload or an invalid UTF-8 name could not survive the trip).
            text = repr(msg)
            if "nan" not in text and "\ufffd" not in text:
                assert encode_frame(msg, version) == data, label  # type: ignore[arg-type]

    def done(self, minimum: int) -> None:
        CASES[self.name] = self.cases
        assert self.cases >= minimum, f"{self.name}: only {self.cases} cases"
        assert self.slowest < SLOWEST_CASE_S


def _time_once(data: bytes, version: object) -> float:
    t0 = time.perf_counter()
    with contextlib.suppress(NatNetDecodeError):
        decode_packet(data, version)  # type: ignore[arg-type]
    return time.perf_counter() - t0


def random_version(rng: random.Random) -> object:
    roll = rng.random()
    if roll < 0.85:
        return rng.choice(VERSIONS)
    return rng.choice([None, NatNetVersion(4, 2), NatNetVersion(1, 0), (9, 9), "3.0", (2, 5), [4, 1], "x"])


# ----- strategies ----------------------------------------------------------------------------------


def test_random_datagrams():
    rng = random.Random(0x4E61744E)
    check = Checker("random")
    ids = [int(m) for m in MessageId] + [7, 7, 7, 5, 5, 1, 200, 0xFFFF]
    for i in range(30_000):
        size = int(rng.expovariate(1 / 120)) if rng.random() < 0.9 else rng.randrange(0, 65540)
        body = rng.randbytes(size)
        if rng.random() < 0.6 and size >= 4:  # a plausible header gets the parser past the first check
            body = struct.pack("<HH", rng.choice(ids), (size - 4) & 0xFFFF) + body[4:]
        check(body, random_version(rng), f"random #{i}")
    check.done(30_000)


def test_every_datagram_truncated_at_every_length():
    check = Checker("truncate")
    for label, data, version in CORPUS:
        for cut in range(len(data)):
            check(data[:cut], version, f"{label}[:{cut}]")  # shorter than the header says
            check(with_length(data[:cut]), version, f"{label}[:{cut}] fixed")  # ends mid-field
        check(data, version, label)
        check(data + b"\x00", version, f"{label} + NUL")
    check.done(2 * sum(len(d) for _, d, _ in CORPUS))


def test_bit_flips():
    rng = random.Random(7)
    check = Checker("bitflip")
    for i in range(40_000):
        label, data, version = rng.choice(CORPUS)
        raw = bytearray(data)
        for _ in range(rng.choice((1, 1, 2, 3, 8))):
            bit = rng.randrange(8 * len(raw))
            raw[bit // 8] ^= 1 << (bit % 8)
        body = bytes(raw)
        if rng.random() < 0.7:
            body = with_length(body)
        check(body, version, f"{label} flip #{i}")
    check.done(40_000)


def test_int32_overwrites_at_every_offset():
    """Count fields (and everything else) set to huge, negative or off-by-a-bit values."""
    rng = random.Random(11)
    check = Checker("inflate")
    for label, data, version in STRUCTURED:
        for off in range(4, len(data) - 3):
            for value in rng.sample(NASTY_INT32, 2):
                raw = bytearray(data)
                struct.pack_into("<i", raw, off, value)
                check(bytes(raw), version, f"{label} @{off}={value}")
    check.done(2 * sum(len(d) - 7 for _, d, _ in STRUCTURED))


def test_every_frame_with_every_versions_layout():
    check = Checker("cross-version")
    for label, data, _ in STRUCTURED:
        for version in VERSIONS:
            check(data, version, f"{label} as {version}")
    check.done(len(STRUCTURED) * len(VERSIONS))


def test_inflated_counts_allocate_nothing_big():
    """Huge counts are rejected before anything is allocated (USC-ACTLab/libmotioncapture#6)."""
    rng = random.Random(13)
    check = Checker("memory")
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        base, _ = tracemalloc.get_traced_memory()
        for i in range(3_000):
            label, data, version = rng.choice(STRUCTURED)
            offsets = COUNT_LIKE[label]
            raw = bytearray(data)
            struct.pack_into(
                "<i", raw, rng.choice(offsets), rng.choice((2**31 - 1, 0x40000000, 10**8, 65536))
            )
            check(bytes(raw), version, f"{label} memory #{i}")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak - base < 2_000_000, f"peak {peak - base} bytes"
    check.done(3_000)


def test_largest_datagrams_decode_quickly():
    """A 65 KB frame full of rigid bodies, and one of labeled markers, in every modern version."""
    check = Checker("large")
    for v in VERSIONS:
        if v < (3, 0):
            continue
        bodies = tuple(RigidBody(i, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)) for i in range(1700))
        markers = tuple(LabeledMarker(i, (0.0, 0.0, 0.0)) for i in range(2400))
        for frame in (FrameOfData(1, rigid_bodies=bodies), FrameOfData(2, labeled_markers=markers)):
            data = encode_frame(frame, v)
            assert len(data) > 60_000
            check(data, v, f"large {v}")
            check(with_length(data[:-1000]), v, f"large {v} cut")
    check.done(16)


def test_total_fuzz_budget():
    if len(CASES) < 7:
        pytest.skip("only part of the fuzz file ran")
    assert sum(CASES.values()) >= 100_000, CASES


# ----- property: decode(encode(x)) == x for generated frames (optional, needs hypothesis) ---------


def test_round_trip_property():
    hypothesis = pytest.importorskip(
        "hypothesis", reason="hypothesis is not installed (pip install hypothesis)"
    )
    st = hypothesis.strategies

    finite32 = st.floats(width=32, allow_nan=False)
    vec3 = st.tuples(finite32, finite32, finite32)
    quat = st.tuples(finite32, finite32, finite32, finite32)
    u16 = st.integers(0, 0xFFFF)
    i32 = st.integers(-(2**31), 2**31 - 1)
    u64 = st.integers(0, 2**64 - 1)
    rigid_body = st.builds(RigidBody, i32, vec3, quat, finite32, u16)
    labeled = st.builds(LabeledMarker, i32, vec3, finite32, u16, finite32)
    name = st.text(st.characters(blacklist_characters="\x00", blacklist_categories=("Cs",)), max_size=12)
    analog = st.builds(
        AnalogData, i32, st.lists(st.lists(finite32, max_size=4).map(tuple), max_size=3).map(tuple)
    )

    @hypothesis.settings(max_examples=300, derandomize=True, deadline=None, database=None)
    @hypothesis.given(
        version=st.sampled_from([v for v in VERSIONS if v >= (3, 0)]),
        number=i32,
        sets=st.lists(st.builds(MarkerSet, name, st.lists(vec3, max_size=3).map(tuple)), max_size=2),
        others=st.lists(vec3, max_size=3),
        bodies=st.lists(rigid_body, max_size=4),
        skeletons=st.lists(st.builds(Skeleton, i32, st.lists(rigid_body, max_size=2).map(tuple)), max_size=2),
        assets=st.lists(
            st.builds(
                Asset,
                i32,
                st.lists(rigid_body, max_size=2).map(tuple),
                st.lists(labeled, max_size=2).map(tuple),
            ),
            max_size=2,
        ),
        markers=st.lists(labeled, max_size=4),
        plates=st.lists(analog, max_size=2),
        devices=st.lists(analog, max_size=2),
        stamp=st.floats(allow_nan=False),
        ticks=st.tuples(u64, u64, u64),
        precision=st.tuples(st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1)),
        params=u16,
    )
    def round_trip(version, number, sets, others, bodies, skeletons, assets, markers, plates, devices, stamp,
                   ticks, precision, params):  # fmt: skip
        v41 = version >= (4, 1)
        frame = FrameOfData(
            frame_number=number,
            marker_sets=sets,
            unlabeled_markers=others,
            rigid_bodies=bodies,
            skeletons=skeletons,
            assets=assets if v41 else (),
            labeled_markers=markers,
            force_plates=plates,
            devices=devices,
            timecode=number & 0xFFFFFFFF,
            timecode_subframe=params,
            timestamp=stamp,
            camera_mid_exposure_ticks=ticks[0],
            camera_data_received_ticks=ticks[1],
            transmit_ticks=ticks[2],
            precision_timestamp_secs=precision[0] if v41 else None,
            precision_timestamp_fraction=precision[1] if v41 else None,
            params=params,
        )
        data = encode_frame(frame, version)
        assert decode_packet(data, version) == frame
        # read with any other layout it is refused or decoded, never a crash. Its content may well
        # decode under another layout: a frame carries no version, and hypothesis finds frames whose
        # bytes are valid 2.6 (zero-filled 3.x content) and valid 3.0 (a 4.1 frame with no assets
        # and small counts) with other content. The client never guesses: the version is the
        # SERVERINFO's (or the one asked for), and an unsupported one is refused at connect
        for other in VERSIONS:
            try:
                got = decode_packet(data, other)
            except NatNetDecodeError:
                continue
            assert isinstance(got, FrameOfData), (version, other)

    round_trip()
