"""The NatNet client's per-body state stays bounded under forged input (issue 17, defect 7): a burst
of frames with thousands of new rigid-body ids, forged or unsolicited model definitions, flagged
frames, and datagrams from other addresses. Unit level: datagrams go through the client's handler
with a test clock; the socket tests use 127.0.0.1 and 127.0.0.2 only."""

from __future__ import annotations

import asyncio
import socket
import threading

import pytest

from groundstation.drivers.optitrack_natnet.body_health import MAX_TIMES, BodyTracker
from groundstation.drivers.optitrack_natnet.client import (
    MocapError,
    NatNetClient,
    NatNetClientConfig,
    check_route,
)
from groundstation.drivers.optitrack_natnet.natnet_codec import (
    decode_packet,
    encode_frame,
    encode_model_definitions,
    encode_response_float,
    encode_server_info,
)
from groundstation.drivers.optitrack_natnet.natnet_types import (
    Connect,
    FrameOfData,
    ModelDefinitions,
    NatNetVersion,
    Request,
    RigidBody,
    RigidBodyDescription,
    ServerInfo,
)

V = NatNetVersion(4, 1)
SERVER = ("127.0.0.1", 1510)
CF1 = RigidBody(1, (0.1, 1.0, -0.2), (0.0, 0.0, 0.0, 1.0), 0.0002, 1)
BURST_FRAMES = 20
BURST_IDS = 1000


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def frame(n: int, bodies, params: int = 0) -> bytes:
    return encode_frame(FrameOfData(frame_number=n, rigid_bodies=tuple(bodies), timestamp=n / 120,
                                    camera_mid_exposure_ticks=0, camera_data_received_ticks=0,
                                    transmit_ticks=0, precision_timestamp_secs=0,
                                    precision_timestamp_fraction=0, params=params), V)


def forged(k: int) -> list[RigidBody]:
    """Frame k of the burst: BURST_IDS well-formed, tracked bodies with ids never seen before."""
    return [RigidBody(100_000 + k * BURST_IDS + j, (0.5, 0.5, 1.0), (0.0, 0.0, 0.0, 1.0), 0.0, 1)
            for j in range(BURST_IDS)]


BURST = [frame(2 + k, forged(k)) for k in range(BURST_FRAMES)]   # numbered in sequence: accepted


def make_client(clock: Clock, **config) -> NatNetClient:
    c = NatNetClient(NatNetClientConfig(**config), clock=clock)
    c.version = V   # as after SERVERINFO
    return c


def feed(c: NatNetClient, clock: Clock, data: bytes, addr=SERVER) -> None:
    clock.t += 1 / 120
    c._datagram(data, addr, "command")


def test_a_burst_of_forged_ids_leaves_the_state_bounded_and_the_flown_body_served():
    clock = Clock()
    c = make_client(clock)
    cap = 256                                                 # max_bodies's default
    feed(c, clock, frame(1, [CF1]))
    for data in BURST:
        feed(c, clock, data)
    feed(c, clock, frame(2 + BURST_FRAMES, [CF1]))
    assert c.frames == BURST_FRAMES + 2                       # the burst was accepted as frames
    # 20 000 ids seen, state (a pose and a tracker each, about 1 kB) for at most 256
    assert len(c._trackers) <= cap and len(c._latest) <= cap and len(c.health().bodies) <= cap
    pose = c.latest("1")
    assert pose is not None and pose.frame_number == 2 + BURST_FRAMES
    assert c.config.max_bodies == cap
    cf1 = next(b for b in c.health().bodies if b.id == 1)     # kept its slot: seen in every frame
    assert cf1.tracking_valid and cf1.tracking_lost == 1           # gone in the burst's frames
    h = c.health()
    assert h.table_full > 0 and h.table_full + len(h.bodies) - 1 == BURST_FRAMES * BURST_IDS
    assert c.log.counts["table-full"] >= 1


def test_a_frame_after_the_burst_walks_its_own_bodies_not_every_id_ever_seen(monkeypatch):
    clock = Clock()
    c = make_client(clock)
    feed(c, clock, frame(1, [CF1]))
    for data in BURST:
        feed(c, clock, data)
    feed(c, clock, frame(2 + BURST_FRAMES, [CF1]))
    calls = {"update": 0, "missing": 0}
    update, missing = BodyTracker.update, BodyTracker.missing

    def counting_update(self, *a, **kw):
        calls["update"] += 1
        return update(self, *a, **kw)

    def counting_missing(self):
        calls["missing"] += 1
        return missing(self)

    monkeypatch.setattr(BodyTracker, "update", counting_update)
    monkeypatch.setattr(BodyTracker, "missing", counting_missing)
    feed(c, clock, frame(3 + BURST_FRAMES, [CF1]))          # a normal frame: one body, as before
    assert calls == {"update": 1, "missing": 0}, calls
    # and a frame after a forged one walks at most the bodies that frame left with state
    feed(c, clock, frame(4 + BURST_FRAMES, forged(BURST_FRAMES)))
    calls.update(update=0, missing=0)
    feed(c, clock, frame(5 + BURST_FRAMES, [CF1]))
    assert calls["update"] == 1 and calls["missing"] <= c.config.max_bodies, calls


def test_configured_bodies_by_name_or_id_are_delivered_and_no_other_gets_state():
    clock = Clock()
    got = []
    c = NatNetClient(NatNetClientConfig(bodies=("cf1", 7, "9")), on_pose=got.append, clock=clock)
    c.version = V
    c._set_models(ModelDefinitions(rigid_bodies=(RigidBodyDescription("cf1", 1),
                                                 RigidBodyDescription("pillar", 3))))
    body7 = RigidBody(7, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0, 1.0), 0.0, 1)
    body9 = RigidBody(9, (2.0, 1.0, 1.0), (0.0, 0.0, 0.0, 1.0), 0.0, 1)
    pillar = RigidBody(3, (0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.0, 1)
    feed(c, clock, frame(1, [CF1, body7, body9, pillar]))
    for data in BURST:
        feed(c, clock, data)
    feed(c, clock, frame(2 + BURST_FRAMES, [CF1, body7, body9, pillar]))
    assert sorted(c._trackers) == [1, 7, 9] and sorted(c._latest) == [1, 7, 9]
    assert {p.body_id for p in got} == {1, 7, 9} and len(got) == 6
    assert c.latest("cf1").name == "cf1" and c.latest(7) is not None and c.latest("9") is not None
    assert c.latest(3) is None                                 # not configured: no pose kept
    assert c.health().ignored_bodies == 2 + BURST_FRAMES * BURST_IDS


def test_a_model_list_naming_many_ids_alike_cannot_map_one_name_to_several_bodies():
    alike = ModelDefinitions(rigid_bodies=(
        RigidBodyDescription("cf1", 1), *(RigidBodyDescription("cf1", 500 + k) for k in range(1000))))
    c = NatNetClient(NatNetClientConfig())
    c._set_models(alike)
    assert c.body_id("cf1") == 1 and c.body_names == {1: "cf1"}   # the first description holds
    clock = Clock()
    got = []
    c = NatNetClient(NatNetClientConfig(bodies=("cf1",)), on_pose=got.append, clock=clock)
    c.version = V
    c._set_models(alike)
    assert c.duplicate_model_names == 1000
    feed(c, clock, frame(1, [CF1, RigidBody(500, (3.0, 3.0, 1.0), (0.0, 0.0, 0.0, 1.0), 0.0, 1)]))
    assert [p.body_id for p in got] == [1]


def test_model_definitions_nobody_asked_for_are_dropped_and_flagged_frames_ask_at_most_once_a_second():
    clock = Clock()
    c = make_client(clock)
    sent: list[bytes] = []

    class Transport:
        def sendto(self, data, addr):
            sent.append(data)

    c._command = Transport()
    c._set_models(ModelDefinitions(rigid_bodies=(RigidBodyDescription("cf1", 1),)))
    forged_defs = encode_model_definitions(ModelDefinitions(rigid_bodies=tuple(
        RigidBodyDescription(f"forged{k}", 100_000 + k) for k in range(1500))), V)
    feed(c, clock, forged_defs)                                # unsolicited
    assert c.body_names == {1: "cf1"} and c.health().unsolicited_modeldefs == 1
    for n in range(1, 101):                                    # 100 frames flagging "models changed"
        feed(c, clock, frame(n, [CF1], params=0x02))
    requests = [d for d in sent if d[:2] == b"\x04\x00"]
    assert len(requests) == 1                                  # not one per flagged frame
    # the request's reply is taken (once), later ones are not
    feed(c, clock, encode_model_definitions(ModelDefinitions(rigid_bodies=(
        RigidBodyDescription("cf1", 1), RigidBodyDescription("cf2", 2))), V))
    assert c.body_names == {1: "cf1", 2: "cf2"}
    feed(c, clock, forged_defs)
    assert c.body_names == {1: "cf1", 2: "cf2"} and c.health().unsolicited_modeldefs == 2
    # a change flagged during the hold-off is asked for once the second is over, not lost
    clock.t += 0.2
    feed(c, clock, frame(101, [CF1]))
    assert len([d for d in sent if d[:2] == b"\x04\x00"]) == 2


def test_a_body_trackers_receive_times_are_bounded_at_any_frame_rate():
    t = BodyTracker(1)
    for k in range(3 * MAX_TIMES):
        t.update(k, k / 10_000.0, True, None)                  # 10 kHz: only a flood can do that
    assert len(t._times) <= MAX_TIMES
    assert t.snapshot((3 * MAX_TIMES - 1) / 10_000.0).rate_hz == pytest.approx(10_000.0, rel=1e-6)


def test_config_is_validated_with_the_value_named():
    with pytest.raises(ValueError, match=r"interface.*'eth0'"):
        NatNetClientConfig(interface="eth0")
    with pytest.raises(ValueError, match=r"max_bodies.*0"):
        NatNetClientConfig(max_bodies=0)
    with pytest.raises(ValueError, match="bodies: ''"):
        NatNetClientConfig(bodies=("",))
    with pytest.raises(ValueError, match="bodies must be a list"):
        NatNetClientConfig(bodies="cf1")
    assert NatNetClientConfig(bodies=["cf1", 2]).bodies == ("cf1", 2)


def test_a_loopback_interface_cannot_reach_another_host_and_says_so():
    # a UDP connect only looks the route up: nothing is sent to 192.0.2.1 (TEST-NET-1)
    with pytest.raises(MocapError, match=r"cannot be reached from interface 127\.0\.0\.1"):
        check_route("127.0.0.1", ("192.0.2.1", 1510), "192.0.2.1")
    check_route("127.0.0.1", ("127.0.0.1", 1510), "127.0.0.1")


class TinyMotive:
    """Answers CONNECT, REQUEST_MODELDEF and requests on 127.0.0.1 and sends the frames a test queues."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.port = self.sock.getsockname()[1]
        self.client = None
        self.frames: list[bytes] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except (TimeoutError, OSError):
                if self.client and self.frames:
                    self.sock.sendto(self.frames.pop(0), self.client)
                continue
            msg = decode_packet(data, V)
            if isinstance(msg, Connect):
                self.client = addr
                self.sock.sendto(encode_server_info(ServerInfo("Motive", NatNetVersion(3, 1), V, 10_000_000,
                                                               1511, False, "239.255.42.99")), addr)
            elif type(msg).__name__ == "RequestModelDef":
                defs = ModelDefinitions(rigid_bodies=(RigidBodyDescription("cf1", 1),))
                self.sock.sendto(encode_model_definitions(defs, V), addr)
            elif isinstance(msg, Request):   # FrameRate
                self.sock.sendto(encode_response_float(120.0), addr)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


def _listen(config: NatNetClientConfig, foreign) -> NatNetClient:
    """Connect to a TinyMotive, let ``foreign(client)`` send, then stream frames from the server."""
    motive = TinyMotive()
    try:
        async def main():
            async with NatNetClient(config(motive.port)) as c:
                foreign(c)
                await asyncio.sleep(0.2)
                frames_before = c.frames
                motive.frames = [frame(10, [CF1]), frame(11, [CF1])]
                # until both are sent and the client has read what it takes of them (bounded: a
                # busy machine delays them, it does not lose them on loopback)
                loop = asyncio.get_running_loop()
                end = loop.time() + 10.0
                while (motive.frames or c.frames - frames_before < 1) and loop.time() < end:
                    await asyncio.sleep(0.01)
                await asyncio.sleep(0.2)
                return c
        return asyncio.run(asyncio.wait_for(main(), 30.0))
    finally:
        motive.close()


def _send_from(host: str, data: bytes, to: tuple[str, int]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        s.sendto(data, to)


def test_datagrams_from_another_address_or_replies_from_another_port_are_dropped_and_counted():
    body7 = RigidBody(7, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0, 1.0), 0.0, 1)
    rename = encode_model_definitions(ModelDefinitions(rigid_bodies=(RigidBodyDescription("cf1", 7),)), V)

    def foreign(c: NatNetClient) -> None:
        to = c.local_address
        _send_from("127.0.0.2", frame(1_000_000, [body7]), to)      # another host's frame
        _send_from("127.0.0.2", frame(1_000_001, [body7]), to)
        _send_from("127.0.0.1", rename, to)                          # a "reply" from another port

    c = _listen(lambda port: NatNetClientConfig(command_port=port, interface="127.0.0.1"), foreign)
    assert c.latest(7, max_age_s=30.0) is None and c.body_id("cf1") == 1   # neither reached the client
    assert c.health().foreign_datagrams == 3 and c.log.counts["foreign"] == 3
    pose = c.latest("cf1", max_age_s=30.0)
    assert pose is not None and pose.frame_number == 11             # the server's stream goes on
    # the filter can be turned off: then the other host's frames are taken
    c = _listen(lambda port: NatNetClientConfig(command_port=port, accept_only_server=False), foreign)
    assert c.health().foreign_datagrams == 0 and c.frames >= 1


def test_the_command_socket_binds_to_the_configured_interface():
    seen = {}

    def note(c: NatNetClient) -> None:
        seen["address"] = c.local_address

    _listen(lambda port: NatNetClientConfig(command_port=port, interface="127.0.0.1"), note)
    assert seen["address"][0] == "127.0.0.1"
    _listen(lambda port: NatNetClientConfig(command_port=port, interface="0.0.0.0"), note)
    assert seen["address"][0] == "0.0.0.0"                           # any: as configured
    with pytest.raises(MocapError, match=r"interface 203\.0\.113\.77"):  # not an address of this host
        _listen(lambda port: NatNetClientConfig(command_port=port, interface="203.0.113.77"), note)

