"""The asyncio NatNet client against the simulated Motive (and against rogue servers), over real
UDP on 127.0.0.1: every supported version, unicast and multicast, noise, occlusion, bad input.

A busy machine delays datagrams and the threads that send them; it cannot change what is in them.
So each test waits for what it needs (so many poses, every frame of a rogue server sent), bounded by
HANG_S, rather than for a span of the wall clock, and a time it measures (a latency, a round
trip) is bounded below by what is simulated and above only against a hang."""

from __future__ import annotations

import asyncio
import math
import socket
import struct
import threading
from dataclasses import replace

import numpy as np
import pytest

from groundstation.control.math import quaternion as quat
from groundstation.drivers.optitrack_natnet.client import MocapError, NatNetClient, NatNetClientConfig
from groundstation.drivers.optitrack_natnet.natnet_codec import (
    decode_packet,
    encode_frame,
    encode_model_definitions,
    encode_server_info,
)
from groundstation.drivers.optitrack_natnet.natnet_types import (
    Connect,
    FrameOfData,
    ModelDefinitions,
    NatNetVersion,
    RigidBody,
    RigidBodyDescription,
    ServerInfo,
)
from groundstation.drivers.optitrack_natnet.sim.motive import (
    NO_NOISE,
    MocapEvent,
    MocapNoise,
    MotiveBody,
    MotiveConfig,
    SimulatedMotive,
)

pytestmark = pytest.mark.slow

TRUTH = [
    MotiveBody(1, "cf1", (0.5, -0.25, 1.0), tuple(quat.from_euler_zyx(0.1, -0.2, 0.8))),
    MotiveBody(2, "cf2", (-1.0, 2.0, 0.3), tuple(quat.from_euler_zyx(0.0, 0.0, -2.5))),
]
OBSTACLE = MotiveBody(10, "pillar", (1.5, 1.5, 1.0), (1.0, 0.0, 0.0, 0.0))


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


HANG_S = 10.0
"""A wait this long is a hang, not a busy machine: it bounds, it does not time."""


def run(coro, timeout: float = 3 * HANG_S):
    return asyncio.run(asyncio.wait_for(coro, timeout))


async def wait_until(predicate, timeout: float = HANG_S) -> bool:
    """Poll ``predicate`` every 10 ms until it holds (True) or ``timeout`` [s] passed (False)."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while not predicate():
        if loop.time() > end:
            return False
        await asyncio.sleep(0.01)
    return True


async def collect(client: NatNetClient, count: int, body_id: int = 1) -> list:
    """Every pose until ``count`` of body ``body_id`` have arrived (bounded by HANG_S)."""
    poses = []

    async def reader():
        async for p in client.poses():
            poses.append(p)
            if p.body_id == body_id and sum(q.body_id == body_id for q in poses) >= count:
                return
    await asyncio.wait_for(reader(), HANG_S)
    return poses


@pytest.mark.parametrize("version", ["3.0", "3.1", "4.0", "4.1"])
@pytest.mark.parametrize("multicast", [False, True])
def test_round_trip_equals_truth_in_every_version_and_mode(version, multicast):
    config = MotiveConfig(natnet_version=version, command_port=0,
                          data_port=free_port() if multicast else 0, multicast=multicast,
                          noise=NO_NOISE, rate_hz=120.0)
    with SimulatedMotive(lambda: TRUTH, config, static_bodies=[OBSTACLE]) as motive:
        async def main():
            async with NatNetClient(NatNetClientConfig(command_port=motive.command_port,
                                                       multicast=multicast)) as client:
                poses = await collect(client, 30)
                return client, poses
        client, poses = run(main())
    assert client.version == NatNetVersion.parse(version)
    assert client.frame_rate_hz == 120.0
    names = {d.id: d.name for d in client.models.rigid_bodies}
    assert names == {1: "cf1", 2: "cf2", 10: "pillar"}  # model definitions give names
    by_body = {b.body_id: b for b in poses}  # the last of each
    assert {p.name for p in poses} == {"cf1", "cf2", "pillar"}
    # 120 Hz in Motive's own stamps (how many arrive per second of wall time is the machine's)
    ones = [p for p in poses if p.body_id == 1]
    assert len(ones) >= 30
    steps = np.diff([p.motive_time_s for p in ones])
    assert np.median(steps) == pytest.approx(1 / 120.0, rel=1e-6)
    for body in [*TRUTH, OBSTACLE]:
        got = by_body[body.id]
        np.testing.assert_allclose(got.position, body.position, atol=1e-6)  # float32 on the wire
        assert quat.angle_between(got.quaternion, body.quaternion) < 1e-6
        # exposure to arrival: at least the simulated camera-to-send delay; the upper bound is a
        # sanity bound only, a loaded machine delays the datagram
        assert got.tracking_valid and got.latency_s is not None and 0.003 < got.latency_s < 1.0
    assert client.health().malformed == 0


def test_noise_has_the_configured_size():
    noise = MocapNoise(position_std_m=0.001, attitude_std_rad=0.01, mean_marker_error_m=0.0005)
    config = MotiveConfig(command_port=0, data_port=0, noise=noise, rate_hz=360.0, seed=4)
    with SimulatedMotive(lambda: TRUTH[:1], config) as motive:
        async def main():
            async with NatNetClient(NatNetClientConfig(command_port=motive.command_port)) as client:
                return await collect(client, 300)
        poses = run(main())
    pos = np.array([p.position for p in poses])
    assert len(pos) >= 300
    err = pos - np.array(TRUTH[0].position)
    assert np.abs(err.mean(axis=0)).max() < 0.0003  # unbiased
    np.testing.assert_allclose(err.std(axis=0), 0.001, rtol=0.2)
    angles = np.array([quat.angle_between(p.quaternion, TRUTH[0].quaternion) for p in poses])
    # |rotation vector| of a 3-D Gaussian with σ = 0.01 rad per axis: RMS = σ√3
    assert math.sqrt(np.mean(angles ** 2)) == pytest.approx(0.01 * math.sqrt(3), rel=0.2)
    assert np.mean([p.mean_error for p in poses]) == pytest.approx(0.0005, rel=0.1)


def test_z_up_streaming_needs_no_conversion_and_y_up_is_converted():
    for up in ("y", "z"):
        config = MotiveConfig(command_port=0, data_port=0, noise=NO_NOISE, up_axis=up)
        with SimulatedMotive(lambda: TRUTH[:1], config) as motive:
            async def main(up=up, motive=motive):
                cfg = NatNetClientConfig(command_port=motive.command_port, up_axis=up)
                async with NatNetClient(cfg) as client:
                    await wait_until(lambda: client.latest("cf1") is not None)
                    return client.latest("cf1")
            pose = run(main())
        np.testing.assert_allclose(pose.position, TRUTH[0].position, atol=1e-6)
    # A client configured for the wrong up axis sees the body in the wrong place: the setting matters.
    config = MotiveConfig(command_port=0, data_port=0, noise=NO_NOISE, up_axis="y")
    with SimulatedMotive(lambda: TRUTH[:1], config) as motive:
        async def wrong():
            async with NatNetClient(NatNetClientConfig(command_port=motive.command_port,
                                                       up_axis="z")) as client:
                await wait_until(lambda: client.latest(1) is not None)
                return client.latest(1)
        pose = run(wrong())
    assert abs(pose.position[2] - TRUTH[0].position[2]) > 0.5


def test_occlusion_missing_and_dropped_frames_show_in_health():
    events = [MocapEvent(0.4, 0.7, "invalid", body_id=1), MocapEvent(0.9, 1.1, "missing", body_id=2),
              MocapEvent(1.3, 1.4, "drop")]
    config = MotiveConfig(command_port=0, data_port=0, noise=NO_NOISE, rate_hz=100.0)
    with SimulatedMotive(lambda: TRUTH, config, events=events) as motive:
        def motive_t() -> float:                   # the events' clock: seconds since Motive started
            return motive.clock() - motive._t0

        async def main():
            async with NatNetClient(NatNetClientConfig(command_port=motive.command_port)) as client:
                presented = []

                async def reader():
                    async for p in client.poses():
                        presented.append(p)
                task = asyncio.create_task(reader())
                await wait_until(lambda: motive_t() >= 0.55)
                during, read_at = client.latest("cf1"), motive_t()
                # past the last event, and its frames read
                await wait_until(lambda: any(p.motive_time_s is not None and p.motive_time_s > 1.6
                                             for p in presented))
                task.cancel()
                return client, during, read_at, presented
        client, during, read_at, presented = run(main())
    # tracking lost: no pose presented, on the stream or as the latest (that read judged if it was
    # made inside the window: a busy machine may have made it late)
    assert not [p for p in presented if p.body_id == 1 and 0.4 + 0.01 < p.motive_time_s < 0.7 - 0.01]
    assert [p for p in presented if p.body_id == 1 and p.motive_time_s > 0.7 + 0.01]    # and back after
    if read_at < 0.7:
        assert during is None
    health = {b.id: b for b in client.health().bodies}
    assert health[1].tracking_lost == 1 and health[1].tracking_valid
    assert health[2].tracking_lost == 1
    assert 8 <= health[1].dropped <= 12  # 0.1 s of frames dropped at 100 Hz
    assert motive.stats.frames_dropped >= 8


def test_unicast_frames_stop_without_keepalives_and_silence_makes_poses_stale():
    config = MotiveConfig(command_port=0, data_port=0, noise=NO_NOISE, unicast_timeout_s=0.5)
    motive = SimulatedMotive(lambda: TRUTH[:1], config).start()
    try:
        async def main():
            cfg = NatNetClientConfig(command_port=motive.command_port, keepalive_period_s=10.0,
                                     echo_period_s=10.0)
            async with NatNetClient(cfg) as client:
                fresh = await wait_until(lambda: client.latest("cf1") is not None)
                # no keep-alive for > 0.5 s: the server stops streaming, and the pose goes stale
                # (a server that kept streaming keeps it fresh: the wait runs out)
                await wait_until(lambda: client.latest("cf1") is None
                                 and client.health().last_frame_age_s > 0.3)
                return fresh, client.latest("cf1"), client.health().last_frame_age_s
        fresh, stale, age = run(main())
    finally:
        motive.stop()
    assert fresh and stale is None and age > 0.3


def test_bitstream_request_switches_the_stream_version():
    config = MotiveConfig(natnet_version="4.1", command_port=0, data_port=0, noise=NO_NOISE)
    with SimulatedMotive(lambda: TRUTH[:1], config) as motive:
        async def main():
            cfg = NatNetClientConfig(command_port=motive.command_port, version="3.1")
            async with NatNetClient(cfg) as client:
                await wait_until(lambda: client.latest("cf1") is not None)
                return client.version, client.latest("cf1"), client.health().malformed
        version, pose, malformed = run(main())
    assert version == NatNetVersion(3, 1) and pose is not None and malformed == 0
    assert motive.version == NatNetVersion(3, 1)


def test_clock_sync_gives_exposure_times_on_the_local_clock():
    config = MotiveConfig(command_port=0, data_port=0, noise=NO_NOISE, latency_s=0.02,
                          camera_latency_s=0.01)
    with SimulatedMotive(lambda: TRUTH[:1], config) as motive:
        async def main():
            cfg = NatNetClientConfig(command_port=motive.command_port, echo_period_s=0.05)
            async with NatNetClient(cfg) as client:
                # a dozen echoes (every 50 ms): the sync keeps the one of the shortest round trip
                await asyncio.sleep(0.6)
                await wait_until(lambda: client.latest("cf1") is not None
                                 and client.health().clock_round_trip_s is not None)
                return client.latest("cf1"), client.health()
        pose, health = run(main())
    rtt = health.clock_round_trip_s
    assert rtt is not None and 0.0 < rtt < 1.0
    # Same monotonic clock on both sides here, so the offset is about 0: within half the round trip
    # it was measured with (the sync's own bound, whatever the machine's load did to that trip), and
    # the latency is the configured 20 ms plus the loopback and loop delays.
    assert abs(health.clock_offset_s) <= rtt / 2 + 0.001, (health.clock_offset_s, rtt)
    assert 0.019 < pose.latency_s < 0.02 + 1.0
    assert pose.receive_time - pose.exposure_time == pytest.approx(pose.latency_s)


def test_nothing_listening_is_a_clear_error():
    async def main():
        await NatNetClient(NatNetClientConfig(command_port=free_port(), connect_timeout_s=0.6)).connect()
    with pytest.raises(MocapError, match="no serverinfo reply"):
        run(main())
    with pytest.raises(ValueError, match="up_axis"):
        NatNetClientConfig(up_axis="x")
    with pytest.raises(ValueError, match="version"):
        NatNetClientConfig(version="2.9")


class RogueServer:
    """Announces one version, then sends whatever frames a test wants."""

    def __init__(self, announced: str = "4.1") -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.version = NatNetVersion.parse(announced)
        self.client = None
        self.frames: list[bytes] = []
        self.sent = 0
        """Frames sent so far (the last counted after its send)."""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except (TimeoutError, OSError):
                if self.client and self.frames:
                    self.sock.sendto(self.frames[0], self.client)
                    self.frames.pop(0)
                    self.sent += 1
                continue
            msg = decode_packet(data, self.version)
            if isinstance(msg, Connect):
                self.client = addr
                info = ServerInfo("Motive", NatNetVersion(3, 1), self.version, 10_000_000, 1511,
                                  False, "239.255.42.99")
                self.sock.sendto(encode_server_info(info), addr)
            elif type(msg).__name__ == "RequestModelDef":
                defs = ModelDefinitions(rigid_bodies=(RigidBodyDescription("cf1", 1),))
                self.sock.sendto(encode_model_definitions(defs, self.version), addr)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


def frame(n: int, bodies, version: str = "4.1") -> bytes:
    return encode_frame(FrameOfData(frame_number=n, rigid_bodies=tuple(bodies), timestamp=n / 120,
                                    camera_mid_exposure_ticks=n * 1000, camera_data_received_ticks=n * 1000,
                                    transmit_ticks=n * 1000 + 40_000, precision_timestamp_secs=0,
                                    precision_timestamp_fraction=0, params=0), version)


GOOD = RigidBody(1, (0.1, 1.0, -0.2), (0.0, 0.0, 0.0, 1.0), 0.0002, 1)


def _client_of(rogue: RogueServer) -> NatNetClient:
    """A client that listened to ``rogue`` until it had sent all its frames (one per 50 ms once the
    client connected; bounded by HANG_S), and a little longer for the last to be read, for its
    counters and poses (rogue stopped after)."""
    total = rogue.sent + len(rogue.frames)
    try:
        async def main():
            async with NatNetClient(NatNetClientConfig(command_port=rogue.port)) as client:
                assert await wait_until(lambda: rogue.sent == total), f"{rogue.sent} of {total} frames sent"
                await asyncio.sleep(0.2)        # the last datagram is in the socket: read on the next turns
                return client
        return run(main())
    finally:
        rogue.stop()


def test_rogue_server_bad_frames_are_counted_never_presented():
    rogue = RogueServer("4.1")
    nan_body = RigidBody(1, (math.nan, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.0, 1)
    bad_quat = RigidBody(1, (0.1, 1.0, 0.0), (0.0, 0.0, 0.0, 3.0), 0.0, 1)
    good = frame(10, [GOOD])
    rogue.frames = [
        good,
        frame(11, [GOOD], version="3.1"),  # another layout than announced
        frame(12, [GOOD], version="3.1"),
        frame(13, [GOOD], version="3.1"),
        good[:-7],  # shorter than its header says
        struct.pack("<HH", 7, 8) + struct.pack("<ii", 14, -5),  # negative count
        frame(15, [nan_body]),
        frame(16, [bad_quat]),
        frame(17, [GOOD, RigidBody(1, (9.0, 9.0, 9.0), (0.0, 0.0, 0.0, 1.0), 0.0, 1)]),  # duplicate
        frame(9, [GOOD]),  # out of order
        frame(18, [GOOD]),
    ]
    client = _client_of(rogue)
    h = client.health()
    assert h.malformed == 5
    assert h.version_mismatch >= 1
    assert h.invalid_poses == 2 and h.duplicate_ids == 1 and h.out_of_order == 1
    # 15 and 16 carry a tracked body that cannot be Motive's: dropped whole, numbering untouched
    assert h.frames == 3 and client.corrupt_frames == 2  # 10, 17, 18
    last = client._latest[1]
    assert last.frame_number == 18
    np.testing.assert_allclose(last.position, (0.1, 0.2, 1.0), atol=1e-6)  # y-up converted
    assert client.log.counts["version-mismatch"] >= 1


def test_client_keeps_serving_good_frames_under_a_flood_of_garbage():
    """2000 seeded garbage datagrams (random bytes, truncated and bit-flipped real frames) sent to
    the client's socket while the simulated Motive streams: all counted, none presented, and the
    good frames keep coming.

    The flood goes in bursts of 25, each sent once the client has read the one before: the sender
    shares the client's event loop, so on a starved machine an unpaced flood overflows the socket's
    buffer and the kernel, not the client, drops what this test means to count (CI saw 816 of 2000)."""
    rng = np.random.default_rng(11)
    config = MotiveConfig(command_port=0, data_port=0, noise=NO_NOISE, rate_hz=240.0)
    burst = 25
    with SimulatedMotive(lambda: TRUTH[:1], config) as motive:
        async def main():
            async with NatNetClient(NatNetClientConfig(command_port=motive.command_port)) as client:
                await asyncio.sleep(0.2)
                port = client._command.get_extra_info("sockname")[1]
                good = frame(1, [GOOD])
                junks: list[bytes] = []
                for k in range(2000):
                    kind = k % 3
                    if kind == 0:
                        junk = rng.bytes(int(rng.integers(0, 600)))
                        junk = struct.pack("<H", 7) + junk[2:] if len(junk) > 2 else junk
                    elif kind == 1:
                        junk = good[: int(rng.integers(0, len(good) - 1))]
                    else:
                        b = bytearray(good)
                        b[int(rng.integers(4, len(b)))] ^= 1 << int(rng.integers(0, 8))
                        junk = bytes(b)
                    junks.append(junk)
                flood = set(junks)
                delivered = [0]

                def seen(data: bytes, _now: float, _channel: str) -> None:
                    delivered[0] += data in flood

                client.on_datagram = seen
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                frames_before = client.frames
                for start in range(0, len(junks), burst):
                    for junk in junks[start:start + burst]:
                        sock.sendto(junk, ("127.0.0.1", port))
                    # datagrams the client drops as foreign never reach on_datagram
                    await wait_until(lambda s=start: delivered[0] + client.foreign_datagrams
                                     >= s + burst, timeout=5.0)
                sock.close()
                await wait_until(lambda: client.frames - frames_before > 50)
                return client, client.frames - frames_before, client.latest("cf1"), delivered[0]
        client, good_frames, pose, delivered = run(main())
    assert good_frames > 50  # the stream went on
    assert pose is not None
    np.testing.assert_allclose(pose.position, TRUTH[0].position, atol=1e-6)
    h = client.health()
    assert delivered + h.foreign_datagrams >= 1990  # the flood reached the client
    assert h.malformed + h.out_of_order + h.invalid_poses >= 1000  # counted, not crashed


def test_the_latest_pose_decoded_before_the_model_definitions_is_named_too():
    """The sibling of the race below, found by a fresh-clone run: ``latest("cf1")`` found the body
    by the name the model definitions gave it since, and returned its pose still named None."""
    from groundstation.drivers.optitrack_natnet.client import MocapPose

    client = NatNetClient(NatNetClientConfig())
    early = MocapPose(body_id=1, name=None, position=(0.0, 0.0, 1.0), quaternion=(1.0, 0.0, 0.0, 0.0),
                      tracking_valid=True, mean_error=0.0, frame_number=7, motive_time_s=None,
                      receive_time=client.clock(), exposure_time=None, latency_s=None)
    client._latest[1] = early
    client._names = {1: "cf1"}                        # the MODELDEF reply has arrived since
    client._ids = {"cf1": 1}
    pose = client.latest("cf1", max_age_s=10.0)
    assert pose is not None and pose.name == "cf1" and pose.position == early.position
    assert client.latest(1, max_age_s=10.0).name == "cf1"


def test_a_pose_decoded_before_the_model_definitions_gets_its_name_when_handed_out():
    """CI found this race: in unicast, after a bitstream switch, frames overtake the MODELDEF reply
    during connect, so poses were queued with name None. The name is now filled in on delivery."""
    from groundstation.drivers.optitrack_natnet.client import MocapPose

    client = NatNetClient(NatNetClientConfig())
    early = MocapPose(body_id=1, name=None, position=(0.0, 0.0, 1.0), quaternion=(1.0, 0.0, 0.0, 0.0),
                      tracking_valid=True, mean_error=0.0, frame_number=7, motive_time_s=None,
                      receive_time=0.0, exposure_time=None, latency_s=None)
    unknown = replace(early, body_id=99)
    client._queue.extend([early, unknown])
    client._names = {1: "cf1"}                        # the MODELDEF reply has arrived since

    async def first_two():
        got = []
        async for p in client.poses():
            got.append(p)
            if len(got) == 2:
                return got

    got = run(first_two())
    assert got[0].name == "cf1" and got[0].position == early.position
    assert got[1].name is None                        # still unknown: stays None, not dropped


def test_one_frame_numbered_far_away_cannot_stall_the_stream_and_a_restart_is_followed():
    rogue = RogueServer("4.1")
    far = RigidBody(1, (5.0, 5.0, 5.0), (0.0, 0.0, 0.0, 1.0), 0.0, 1)   # a plausible but foreign pose
    rogue.frames = [
        frame(5000, [GOOD]), frame(5001, [GOOD]),
        frame(2_000_000_000, [far]),                 # one frame far ahead: held, not followed
        frame(5002, [GOOD]), frame(5003, [GOOD]),
        frame(3, [far]),                             # a big step back alone: held
        frame(5004, [GOOD]),
        frame(7, [GOOD]), frame(8, [GOOD]),          # Motive restarted: 7, then 8 confirms it
    ]
    client = _client_of(rogue)
    assert client.frame_number_jumps == 3 and client.frame_number_resets == 1
    assert client.health().frames == 6            # 5000-5004 but the foreign ones, and 8
    last = client._latest[1]
    assert last.frame_number == 8
    np.testing.assert_allclose(last.position, (0.1, 0.2, 1.0), atol=1e-6)   # never the foreign pose


def test_motives_stream_held_back_by_a_foreign_frame_numbered_just_ahead_recovers_in_three_frames():
    rogue = RogueServer("4.1")
    near = RigidBody(1, (5.0, 5.0, 5.0), (0.0, 0.0, 0.0, 1.0), 0.0, 1)
    rogue.frames = [frame(100, [GOOD]), frame(101, [GOOD]), frame(150, [near]),   # 49 ahead: taken
                    frame(102, [GOOD]), frame(103, [GOOD]), frame(104, [GOOD]), frame(105, [GOOD])]
    client = _client_of(rogue)
    assert client.out_of_order == 2 and client.frame_number_resets == 1   # 102, 103 held; 104 resyncs
    assert client._latest[1].frame_number == 105
    np.testing.assert_allclose(client._latest[1].position, (0.1, 0.2, 1.0), atol=1e-6)
