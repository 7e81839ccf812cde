"""A hostile peer on loopback, for ``groundstation bench attack``: malformed NatNet datagrams at the
station's NatNet socket and malformed requests at its ZeroMQ API, bounded in count and time.

Run as ``python -m groundstation.attack_peer --natnet HOST:PORT --api ENDPOINT --seconds S`` (its own
process, so that its work does not hold the station's interpreter lock). It prints one JSON line
with what it sent. Only malformed or invalid input is sent, never a valid command or a plausible
pose: the point is that bad input is counted and changes nothing.

NatNet datagrams, in turn:
* random bytes of random length (1..1400);
* a FRAMEOFDATA header with a random body, and real frames cut at a random length;
* real frames with one random bit flipped in their counts or sizes region;
* frames with the flown rigid body's id whose pose is NaN, infinite, 10 km away or a zero
  quaternion, with frame numbers far ahead of Motive's (a peer that could make the client drop
  Motive's own frames as "out of order" would be an attack that works).
API requests: random bytes, JSON that is not an object, deeply nested JSON, unknown commands,
commands with wrong types or values, unknown drones, and messages above the 64 KiB limit.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import socket
import sys
import time

from drivers.optitrack_natnet.natnet_codec import encode_frame
from drivers.optitrack_natnet.natnet_types import FrameOfData, MessageId, NatNetVersion, RigidBody

MAX_DATAGRAMS = 100_000
MAX_REQUESTS = 20_000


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


def attack(natnet: tuple[str, int] | None, api: str | None, seconds: float, natnet_rate: float,
           api_rate: float, drone: str, body_id: int, version: str, seed: int) -> dict:
    if natnet is not None and natnet[0] not in ("127.0.0.1", "localhost"):
        raise ValueError(f"the attack peer only sends to loopback, got {natnet[0]}")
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
    natnet_due = api_due = start
    try:
        while (now := time.monotonic()) - start < seconds:
            if sock is not None and now >= natnet_due and sent["natnet"] < MAX_DATAGRAMS:
                sock.sendto(next(datagrams), natnet)
                sent["natnet"] += 1
                natnet_due += 1.0 / natnet_rate
            if dealer is not None and now >= api_due and sent["api"] < MAX_REQUESTS:
                import zmq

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
            time.sleep(max(0.0, min(natnet_due, api_due) - time.monotonic()))
    finally:
        if sock is not None:
            sock.close()
        if dealer is not None:
            dealer.close(0)
            ctx.term()
    sent["seconds"] = round(time.monotonic() - start, 2)
    return sent


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m groundstation.attack_peer",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--natnet", metavar="HOST:PORT", help="the station's NatNet socket")
    ap.add_argument("--api", metavar="ENDPOINT", help="the station's command endpoint (tcp://127.0.0.1:N)")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--natnet-rate", type=float, default=1000.0, help="datagrams per second")
    ap.add_argument("--api-rate", type=float, default=200.0, help="requests per second")
    ap.add_argument("--drone", default="cf1")
    ap.add_argument("--body-id", type=int, default=1)
    ap.add_argument("--version", default="4.1")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--wait-stdin", action="store_true", help="start up, then read 'HOST:PORT ENDPOINT' "
                    "from stdin and attack those (so that the interpreter's start-up is over by then)")
    a = ap.parse_args(argv)
    if a.wait_stdin:
        a.natnet, a.api = sys.stdin.readline().split()
    if not 0 < a.seconds <= 600 or not 0 < a.natnet_rate <= 20_000 or not 0 < a.api_rate <= 5000:
        ap.error("bounds: 0 < seconds <= 600, natnet rate <= 20000/s, api rate <= 5000/s")
    natnet = None
    if a.natnet:
        host, _, port = a.natnet.rpartition(":")
        natnet = (host, int(port))
    result = attack(natnet, a.api, a.seconds, a.natnet_rate, a.api_rate, a.drone, a.body_id, a.version,
                    a.seed)
    print(json.dumps(result))
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
