"""``groundstation mocap-monitor``: what Motive streams, checked before a flight.

A live table of rigid bodies (name, id, position and yaw in the ground station's Z-up frame, rate,
latency, drops, tracking), refreshed in place; with ``--json`` one JSON object per refresh on its
own line, for scripts. A Motive that cannot be reached, refuses the pinned ``--version``, or streams a
NatNet version the client cannot decode is one error line and exit status 1
(:class:`~groundstation.drivers.optitrack_natnet.client.UnsupportedVersionError` says what to set).
"""

from __future__ import annotations

import asyncio
import json
import math
import sys
import time

from groundstation.control.math.quaternion import yaw_of_unit
from groundstation.drivers.optitrack_natnet.client import MocapError, NatNetClient, NatNetClientConfig


def _yaw_deg(q: tuple[float, float, float, float]) -> float:
    return math.degrees(yaw_of_unit(q))


def snapshot(client: NatNetClient, t: float) -> dict:
    health = client.health()
    bodies = []
    for h in sorted(health.bodies, key=lambda b: b.id):
        pose = client.latest(h.id, max_age_s=1.0)
        bodies.append({
            "name": h.name, "id": h.id,
            "position": None if pose is None else [round(v, 5) for v in pose.position],
            "quaternion_wxyz": None if pose is None else [round(v, 6) for v in pose.quaternion],
            "tracking_valid": bool(h.tracking_valid and pose is not None),
            "rate_hz": round(h.rate_hz, 1),
            "latency_ms": None if h.latency_ms is None else round(h.latency_ms, 2),
            "dropped": h.dropped,
        })
    return {"t": round(t, 3), "bodies": bodies, "malformed": health.malformed,
            "frames": health.frames, "version": str(health.stream_version)}


def render(snap: dict, server: str, mode: str) -> str:
    lines = [f"NatNet {snap['version']} from {server} ({mode}), t = {snap['t']:.1f} s, "
             f"frames {snap['frames']}, malformed {snap['malformed']}",
             f"{'name':<16} {'id':>4}  {'x':>8} {'y':>8} {'z':>8}  {'yaw°':>7}  {'Hz':>6}  "
             f"{'lat ms':>6}  {'drop':>5}  tracked"]
    for b in snap["bodies"]:
        pos = b["position"]
        xyz = "        -        -        -" if pos is None else f"{pos[0]:8.3f} {pos[1]:8.3f} {pos[2]:8.3f}"
        yaw = "      -" if b["quaternion_wxyz"] is None else f"{_yaw_deg(tuple(b['quaternion_wxyz'])):7.1f}"
        lat = "     -" if b["latency_ms"] is None else f"{b['latency_ms']:6.2f}"
        lines.append(f"{(b['name'] or '?'):<16} {b['id']:>4}  {xyz}  {yaw}  {b['rate_hz']:6.1f}  {lat}  "
                     f"{b['dropped']:>5}  {'yes' if b['tracking_valid'] else 'NO'}")
    if not snap["bodies"]:
        lines.append("(no rigid bodies streamed yet)")
    return "\n".join(lines)


async def _monitor(config: NatNetClientConfig, duration: float | None, as_json: bool,
                   period: float) -> int:
    client = NatNetClient(config)
    try:
        info = await client.connect()
    except MocapError as exc:
        print(f"groundstation mocap-monitor: error: {exc}", file=sys.stderr)
        return 1
    mode = "multicast" if config.multicast else "unicast"
    if not as_json:
        # the stream's version, which a pinned version (Bitstream,x.y) changes from SERVERINFO's
        pinned = "" if client.version == info.natnet_version else f" (server announced {info.natnet_version})"
        print(f"connected to {info.app_name} {info.app_version}, NatNet {client.version}{pinned}, "
              f"{client.frame_rate_hz or '?'} Hz", flush=True)
    t0 = time.monotonic()
    interactive = sys.stdout.isatty() and not as_json
    try:
        while duration is None or time.monotonic() - t0 < duration:
            left = None if duration is None else duration - (time.monotonic() - t0)
            await asyncio.sleep(period if left is None else max(0.0, min(period, left)))
            snap = snapshot(client, time.monotonic() - t0)
            if as_json:
                print(json.dumps(snap), flush=True)
            else:
                text = render(snap, config.server, mode)
                if interactive:
                    sys.stdout.write("\x1b[H\x1b[2J" + text + "\n")  # redraw in place
                else:
                    sys.stdout.write(text + "\n\n")
                sys.stdout.flush()
    finally:
        await client.close()
    return 0


def run_mocap_monitor(server: str, port: int, multicast: bool, version: str | None,
                      duration: float | None, as_json: bool, up_axis: str, interface: str,
                      period: float = 0.5) -> int:
    config = NatNetClientConfig(server=server, command_port=port, multicast=multicast,
                                version=version, up_axis=up_axis, interface=interface,
                                stale_after_s=1.0)
    try:
        return asyncio.run(_monitor(config, duration, as_json, period))
    except KeyboardInterrupt:
        return 130
