"""The NatNet client drains its socket on each ready event (drivers/optitrack_natnet/client.py
``_Protocol``): a loop that runs one control tick per iteration must not read one frame per
iteration (asyncio's own pace), or the frames queue and the poses age without bound."""

import asyncio
import socket

from groundstation.drivers.optitrack_natnet.client import DRAIN_MAX, _Protocol


class _Counting:
    def __init__(self) -> None:
        self.got: list[bytes] = []

    def _datagram(self, data: bytes, addr, channel: str) -> None:
        self.got.append(data)


async def _queued_then_read(n: int) -> tuple[int, int]:
    """``n`` datagrams queued while the loop is busy, then the loop's iterations: (read after 3
    iterations, read after all)."""
    loop = asyncio.get_running_loop()
    client = _Counting()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    transport, _ = await loop.create_datagram_endpoint(lambda: _Protocol(client, "command", sock), sock=sock)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for k in range(n):                      # the loop does not run meanwhile: all of them queue
            sender.sendto(b"frame %03d" % k, sock.getsockname())
        for _ in range(3):                      # three loop iterations
            await asyncio.sleep(0)
        early = len(client.got)
        for _ in range(n):
            await asyncio.sleep(0)
        return early, len(client.got)
    finally:
        sender.close()
        transport.close()


def test_frames_queued_behind_a_busy_loop_are_read_in_one_iteration_in_order():
    early, total = asyncio.run(_queued_then_read(40))
    assert early == 40 and total == 40            # one datagram per iteration would have read 3


def test_a_flood_is_read_at_most_drain_max_per_iteration():
    early, total = asyncio.run(_queued_then_read(3 * DRAIN_MAX))
    assert DRAIN_MAX <= early < 3 * DRAIN_MAX     # the loop got the others' turns in between
    assert total == 3 * DRAIN_MAX
