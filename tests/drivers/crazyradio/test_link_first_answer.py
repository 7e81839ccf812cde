"""A connect is judged on the Crazyflie's first answer, not only on the clock (issue 21: the
preflight check's 1.5 s connect timeout failed a live link on a busy machine).

``LinkConfig.first_answer_timeout_s`` gives a drone that answers nothing a short time; one that
answered has the whole ``connect_timeout_s``. Over real UDP on 127.0.0.1 against the simulated
firmware (stock cflib); the slow link is made slow by injected latency, so that its connect takes
longer than the first-answer timeout however fast the machine is."""

from __future__ import annotations

import socket
import time

import pytest

from groundstation.drivers.crazyradio.link import ConnectTimeoutError, CrazyflieLink, LinkConfig
from groundstation.drivers.crazyradio.sim.server import LinkFaults, SimServer, build_simulation


def test_a_silent_drone_fails_at_the_first_answer_timeout_with_the_reason(tmp_path):
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)      # bound, never answers
    silent.bind(("127.0.0.1", 0))
    try:
        uri = f"udp://127.0.0.1:{silent.getsockname()[1]}"
        link = CrazyflieLink(uri, LinkConfig(cache_dir=str(tmp_path), connect_timeout_s=60.0,
                                             first_answer_timeout_s=0.3))
        t0 = time.monotonic()
        with pytest.raises(ConnectTimeoutError) as info:
            link.connect()
        took = time.monotonic() - t0
    finally:
        silent.close()
    # it gave up on the missing answer, long before the 60 s connect timeout
    assert took < 30.0, took
    assert "no complete answer within 0.3 s" in str(info.value)
    assert "waiting for the Crazyflie's first answer" in str(info.value)


def test_a_drone_that_answers_gets_the_whole_connect_timeout(tmp_path):
    """5 ms each way: the connect's round trips take far longer than the 0.2 s first-answer timeout
    (a busy machine does the same to a connect), and it completes."""
    world, firmwares = build_simulation(1)
    server = SimServer(world, firmwares, base_port=0).start()
    try:
        server.set_faults(0, LinkFaults(extra_latency_s=0.005))
        link = CrazyflieLink(server.uris[0], LinkConfig(cache_dir=str(tmp_path), connect_timeout_s=60.0,
                                                        first_answer_timeout_s=0.2))
        t0 = time.monotonic()
        link.connect()
        took = time.monotonic() - t0
        try:
            assert link.is_connected
            assert took > 0.2, took           # longer than the first-answer timeout, and it held
        finally:
            link.close()
    finally:
        server.stop()
    with pytest.raises(ValueError, match="first_answer_timeout_s"):
        LinkConfig(first_answer_timeout_s=0.0)
