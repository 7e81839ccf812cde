"""A hostile peer on loopback, for ``groundstation bench attack``: malformed NatNet datagrams at the
station's NatNet socket and malformed requests at its ZeroMQ API, bounded in count and time, and a
burst of well-formed frames full of forged rigid-body ids.

Run as ``python -m groundstation.bench.attack_peer --natnet HOST:PORT --api ENDPOINT --seconds S
[--motive HOST:PORT]`` (its own process, so that its work does not hold the station's interpreter
lock). It prints one JSON line with what it sent. Never a valid command, nor a plausible pose for a
body anyone flies: the point is that bad input is counted and changes nothing.

NatNet datagrams, in turn:
* random bytes of random length (1..1400);
* a FRAMEOFDATA header with a random body, and real frames cut at a random length;
* real frames with one random bit flipped in their counts or sizes region;
* frames with the flown rigid body's id whose pose is NaN, infinite, 10 km away or a zero
  quaternion, with frame numbers far ahead of Motive's (a peer that could make the client drop
  Motive's own frames as "out of order" would be an attack that works).
API requests: random bytes, JSON that is not an object, deeply nested JSON, unknown commands,
commands with wrong types or values, unknown drones, and messages above the 64 KiB limit.

The forged-body-id burst (with ``--motive``, the simulated Motive's command address): the peer
subscribes to Motive as any NatNet client may (CONNECT, keep-alives), so it knows the stream's frame
numbers, and from ``--burst-after`` s on, after every second frame of Motive's it sends the station a
well-formed frame numbered one ahead (so that the client takes it as the stream's next frame) that
carries ``--burst-ids`` tracked rigid bodies with plausible poses and ids never used before (none
the flown body's), ``--burst-frames`` such frames in all; and ``--modeldefs`` unsolicited MODELDEF
datagrams, spread over the burst, that describe as many forged bodies as fit in one (1,500), the
flown one not among them. Each such frame takes the place of one of Motive's (whose own frame of
that number then arrives late and is dropped): that is NatNet's lack of authentication, and costs the
flown body half its poses for the burst's length (3.3 s at 120 Hz for 200 frames), not its state.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import select
import socket
import struct
import sys
import time

from groundstation.drivers.optitrack_natnet.natnet_codec import (
    decode_packet,
    encode_connect,
    encode_frame,
    encode_keepalive,
    encode_model_definitions,
)
from groundstation.drivers.optitrack_natnet.natnet_types import (
    FrameOfData,
    MessageId,
    ModelDefinitions,
    NatNetDecodeError,
    NatNetVersion,
    RigidBody,
    RigidBodyDescription,
    ServerInfo,
)

MAX_DATAGRAMS = 100_000
MAX_REQUESTS = 20_000
MAX_BURST_FRAMES = 1000
MAX_BURST_IDS = 1500
"""1,500 bodies of 38 bytes fit one NatNet 4.1 datagram (57 kB); more would not."""
MODELDEF_BODIES = 1500
FORGED_ID_BASE = 100_000
"""Forged ids start here: far above any id Motive gives a rigid body in a lab."""


def _frame(frame_number: int, body_id: int, position, quaternion_xyzw) -> FrameOfData:
    return FrameOfData(frame_number=frame_number, rigid_bodies=(RigidBody(body_id, position, quaternion_xyzw,
                                                                          0.0, 1),),
                       timecode=0, timecode_subframe=0, timestamp=0.0, camera_mid_exposure_ticks=0,
                       camera_data_received_ticks=0, transmit_ticks=0, precision_timestamp_secs=0,
                       precision_timestamp_fraction=0, params=0)


def natnet_datagrams(rng: random.Random, version: NatNetVersion, body_id: int):
    """An endless mix of malformed datagrams (module docstring)."""
    good = encode_frame(_frame(1, body_id, (0.1, 0.2, 0.3), (0.0, 0.0, 0.0, 1.0)), version)
    bad_poses = [(math.nan, 0.0, 0.0), (math.inf, 0.0, 1.0), (1e4, 0.0, 0.0)]
    k = 0
    while True:
        k += 1
        kind = k % 5
        if kind == 0:
            yield rng.randbytes(rng.randint(1, 1400))
        elif kind == 1:
            yield int(MessageId.FRAMEOFDATA).to_bytes(2, "little") + rng.randbytes(rng.randint(0, 600))
        elif kind == 2:
            yield good[:rng.randint(1, len(good) - 1)]
        elif kind == 3:
            data = bytearray(good)
            i = rng.randrange(4, min(len(data), 64))
            data[i] ^= 1 << rng.randrange(8)
            yield bytes(data)
        else:
            pose = rng.choice(bad_poses)
            quat = (0.0, 0.0, 0.0, 0.0) if rng.random() < 0.3 else (0.0, 0.0, 0.0, 1.0)
            yield encode_frame(_frame(2_000_000_000 + k, body_id, pose, quat), version)


def burst_frames(count: int, ids: int, version: NatNetVersion) -> list[bytearray]:
    """``count`` well-formed frames of ``ids`` tracked bodies each, every id new (frame numbers are
    patched in when sent: bytes 4..8 of a FRAMEOFDATA datagram, natnet.md §5)."""
    out = []
    for k in range(count):
        # tracked, in the lab (a 4 m square at 0.5 m, Motive's y up), unit quaternions: nothing
        # for the client's corrupt-frame check to refuse
        bodies = tuple(RigidBody(FORGED_ID_BASE + k * ids + j,
                                 (-2.0 + 0.1 * (j % 40), 0.5, -2.0 + 0.1 * (j // 40)),
                                 (0.0, 0.0, 0.0, 1.0), 0.0002, 1) for j in range(ids))
        out.append(bytearray(encode_frame(FrameOfData(
            frame_number=0, rigid_bodies=bodies, timestamp=0.0, camera_mid_exposure_ticks=0,
            camera_data_received_ticks=0, transmit_ticks=0, precision_timestamp_secs=0,
            precision_timestamp_fraction=0, params=0), version)))
    return out


def forged_model_definitions(version: NatNetVersion) -> bytes:
    """A MODELDEF describing MODELDEF_BODIES forged bodies and not the flown one."""
    return encode_model_definitions(ModelDefinitions(rigid_bodies=tuple(
        RigidBodyDescription(f"forged{k}", FORGED_ID_BASE + k) for k in range(MODELDEF_BODIES))), version)


class Burst:
    """The forged-body-id burst (module docstring): subscribed to Motive, it answers every second
    Motive frame n with a forged frame n + 1 at the station, until its frames are sent."""

    def __init__(self, motive: tuple[str, int], frames: list[bytearray], ids: int, modeldefs: int,
                 version: NatNetVersion, every: int = 2) -> None:
        self.motive = motive
        self.frames = frames
        self.ids = ids
        self.version = version
        self.modeldefs = modeldefs
        self.modeldef = forged_model_definitions(version) if modeldefs else b""
        self.every = every
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.sock.sendto(encode_connect(None), motive)
        self.keepalive_due = time.monotonic() + 0.5
        self.sent = {"burst_frames": 0, "burst_ids": 0, "modeldefs": 0, "motive_frames_seen": 0,
                     "burst_first_s": None, "burst_last_s": None}
        self.start = time.monotonic()
        """The attack's start: the burst's times in ``sent`` are from it [s]."""

    def fileno(self) -> int:
        return self.sock.fileno()

    @property
    def done(self) -> bool:
        return self.sent["burst_frames"] >= len(self.frames) and self.sent["modeldefs"] >= self.modeldefs

    def keepalive(self, now: float) -> None:
        if now >= self.keepalive_due:  # Motive stops streaming to a unicast client without them
            self.sock.sendto(encode_keepalive(), self.motive)
            self.keepalive_due = now + 0.5

    def poll(self, station: socket.socket, to: tuple[str, int], active: bool) -> None:
        """Read Motive's frames; while ``active``, answer every ``every``-th with a forged one."""
        while True:
            try:
                data = self.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            if len(data) >= 8 and data[:2] == MessageId.FRAMEOFDATA.to_bytes(2, "little"):
                self.sent["motive_frames_seen"] += 1
                n = struct.unpack_from("<i", data, 4)[0]
                if active and self.sent["motive_frames_seen"] % self.every == 0:
                    self._forge(n, station, to)
            elif data[:2] == MessageId.SERVERINFO.to_bytes(2, "little"):
                try:
                    info = decode_packet(data, None)
                except NatNetDecodeError:
                    continue
                if isinstance(info, ServerInfo) and info.natnet_version != self.version:
                    print(f"attack peer: Motive streams NatNet {info.natnet_version}, the burst is in "
                          f"{self.version}", file=sys.stderr)

    def _forge(self, n: int, station: socket.socket, to: tuple[str, int]) -> None:
        k = self.sent["burst_frames"]
        if k < len(self.frames):
            data = self.frames[k]
            struct.pack_into("<i", data, 4, n + 1)   # the stream's next frame number
            station.sendto(data, to)
            t = round(time.monotonic() - self.start, 3)
            if self.sent["burst_first_s"] is None:
                self.sent["burst_first_s"] = t
            self.sent["burst_last_s"] = t
            self.sent["burst_frames"] += 1
            self.sent["burst_ids"] += self.ids
        m = self.sent["modeldefs"]                    # the MODELDEFs spread over the burst
        if m < self.modeldefs and k >= m * len(self.frames) // self.modeldefs:
            station.sendto(self.modeldef, to)
            self.sent["modeldefs"] += 1

    def close(self) -> None:
        self.sock.close()


def api_requests(rng: random.Random, drone: str):
    """An endless mix of malformed or invalid requests (module docstring)."""
    k = 0
    while True:
        k += 1
        kind = k % 8
        if kind == 0:
            yield rng.randbytes(rng.randint(1, 2000))
        elif kind == 1:
            yield json.dumps(rng.choice([[1, 2, 3], "takeoff", 42, None, True])).encode()
        elif kind == 2:
            depth = rng.randint(1000, 20000)
            yield b"[" * depth + b"]" * depth
        elif kind == 3:
            yield json.dumps({"id": k, "cmd": f"self_destruct_{k}"}).encode()
        elif kind == 4:
            yield json.dumps({"id": k, "cmd": "goto", "drone": drone,
                              "position": rng.choice([["a", None, 1], [1e308, 0, 0], [0, 0], "up"])}).encode()
        elif kind == 5:
            yield json.dumps({"id": k, "cmd": "goto", "drone": f"ghost{k}", "position": [0, 0, 1]}).encode()
        elif kind == 6:
            yield json.dumps({"id": k, "cmd": "set_trajectory", "drone": drone,
                              "trajectory": {"kind": "helix", "radius_m": -1}}).encode()
        else:
            yield b'{"id": 1, "cmd": "status", "pad": "' + b"x" * (70 * 1024) + b'"}'


def _loopback(what: str, addr: tuple[str, int] | None) -> None:
    if addr is not None and addr[0] not in ("127.0.0.1", "localhost"):
        raise ValueError(f"the attack peer only sends to loopback, got {what} {addr[0]}")


def attack(natnet: tuple[str, int] | None, api: str | None, seconds: float, natnet_rate: float,
           api_rate: float, drone: str, body_id: int, version: str, seed: int,
           burst: Burst | None = None, burst_after_s: float = 2.0) -> dict:
    """Flood for ``seconds``; with ``burst`` (subscribed to Motive already), its forged frames go to
    ``natnet`` from ``burst_after_s`` on, until sent or the time is up."""
    _loopback("NatNet", natnet)
    if api is not None and not api.startswith("tcp://127.0.0.1:"):
        raise ValueError(f"the attack peer only connects to loopback, got {api}")
    rng = random.Random(seed)
    sent = {"natnet": 0, "api": 0, "api_replies": 0}
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM) if natnet else None
    datagrams = natnet_datagrams(rng, NatNetVersion.parse(version), body_id)
    requests = api_requests(rng, drone)
    dealer = ctx = None
    if api:
        import zmq

        ctx = zmq.Context()
        dealer = ctx.socket(zmq.DEALER)
        dealer.setsockopt(zmq.LINGER, 0)
        dealer.setsockopt(zmq.SNDHWM, 100)
        dealer.connect(api)
    start = time.monotonic()
    if burst is not None:
        burst.start = start
    natnet_due = start if sock is not None else math.inf
    api_due = start if dealer is not None else math.inf
    try:
        while (now := time.monotonic()) - start < seconds:
            if sock is not None and now >= natnet_due:
                if sent["natnet"] < MAX_DATAGRAMS:
                    sock.sendto(next(datagrams), natnet)
                    sent["natnet"] += 1
                natnet_due += 1.0 / natnet_rate
            if dealer is not None and now >= api_due:
                import zmq

                if sent["api"] < MAX_REQUESTS:
                    try:
                        dealer.send_multipart([b"", next(requests)], zmq.NOBLOCK)
                        sent["api"] += 1
                    except zmq.Again:
                        pass
                api_due += 1.0 / api_rate
                while True:
                    try:
                        dealer.recv_multipart(zmq.NOBLOCK)
                        sent["api_replies"] += 1
                    except zmq.Again:
                        break
            wait = max(0.0, min(natnet_due, api_due, start + seconds) - time.monotonic())
            if burst is not None and sock is not None:
                burst.keepalive(now)
                # a Motive frame wakes the loop at once: the forged one must beat Motive's next
                ready, _, _ = select.select([burst], [], [], min(wait, 0.5))
                if ready:
                    burst.poll(sock, natnet, now - start >= burst_after_s and not burst.done)
            else:
                time.sleep(wait)
    finally:
        if sock is not None:
            sock.close()
        if dealer is not None:
            dealer.close(0)
            ctx.term()
    if burst is not None:
        sent.update(burst.sent)
    sent["seconds"] = round(time.monotonic() - start, 2)
    return sent


def _address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host, int(port)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m groundstation.bench.attack_peer",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--natnet", metavar="HOST:PORT", help="the station's NatNet socket")
    ap.add_argument("--api", metavar="ENDPOINT", help="the station's command endpoint (tcp://127.0.0.1:N)")
    ap.add_argument("--motive", metavar="HOST:PORT", help="the simulated Motive's command socket: "
                    "enables the forged-body-id burst")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--natnet-rate", type=float, default=1000.0, help="datagrams per second")
    ap.add_argument("--api-rate", type=float, default=200.0, help="requests per second")
    ap.add_argument("--burst-frames", type=int, default=200, help="forged frames in the burst (0: none)")
    ap.add_argument("--burst-ids", type=int, default=1000, help="new rigid-body ids per forged frame")
    ap.add_argument("--burst-after", type=float, default=2.0, help="seconds into the attack it starts")
    ap.add_argument("--modeldefs", type=int, default=5, help="unsolicited MODELDEFs during the burst")
    ap.add_argument("--drone", default="cf1")
    ap.add_argument("--body-id", type=int, default=1)
    ap.add_argument("--version", default="4.1")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--wait-stdin", action="store_true", help="start up, then read 'HOST:PORT ENDPOINT "
                    "[MOTIVE_HOST:PORT]' from stdin and attack those (so that the interpreter's start-up, "
                    "and encoding the burst, are over by then)")
    a = ap.parse_args(argv)
    if not 0 < a.seconds <= 600 or not 0 < a.natnet_rate <= 20_000 or not 0 < a.api_rate <= 5000:
        ap.error("bounds: 0 < seconds <= 600, natnet rate <= 20000/s, api rate <= 5000/s")
    if not 0 <= a.burst_frames <= MAX_BURST_FRAMES or not 1 <= a.burst_ids <= MAX_BURST_IDS \
            or not 0 <= a.modeldefs <= 100 or not 0 <= a.burst_after < a.seconds:
        ap.error(f"bounds: burst frames 0..{MAX_BURST_FRAMES}, burst ids 1..{MAX_BURST_IDS}, modeldefs "
                 "0..100, 0 <= burst-after < seconds")
    version = NatNetVersion.parse(a.version)
    frames = burst_frames(a.burst_frames, a.burst_ids, version) if a.burst_frames else []
    if a.wait_stdin:
        fields = sys.stdin.readline().split()
        a.natnet, a.api = fields[0], fields[1]
        a.motive = fields[2] if len(fields) > 2 else a.motive
    natnet = _address(a.natnet) if a.natnet else None
    motive = _address(a.motive) if a.motive else None
    _loopback("Motive", motive)
    burst = None
    if motive is not None and (frames or a.modeldefs):
        burst = Burst(motive, frames, a.burst_ids, a.modeldefs, version)
    try:
        result = attack(natnet, a.api, a.seconds, a.natnet_rate, a.api_rate, a.drone, a.body_id, a.version,
                        a.seed, burst, a.burst_after)
    finally:
        if burst is not None:
            burst.close()
    print(json.dumps(result))
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
