"""Agent states over a real ZeroMQ PUB/SUB pair on tcp://127.0.0.1, and the subscriber against bad input.

Publishers bind ``tcp://127.0.0.1:*`` (libzmq picks a free port) and the tests connect to
``AgentPublisher.endpoint``, the address actually bound. Because of ZeroMQ's slow-joiner effect
(a SUB connected before or while the PUB binds misses what is sent before the TCP handshake
completes), every first delivery is a loop that publishes and polls, bounded by count and time.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
import zmq

from groundstation.drivers.rate_limited_log import RateLimitedLog
from groundstation.planning.scene.agent_board import AgentBoard, encode_agent_state
from groundstation.planning.scene.obstacles import AgentState
from groundstation.station.agent_exchange import AgentPublisher, AgentSubscriber, validate_endpoint

MAX_TRIES = 200
MAX_WAIT_S = 2.0
ANY_PORT = "tcp://127.0.0.1:*"


def _state(name: str, stamp_s: float, position=(1.0, 2.0, 0.5)) -> AgentState:
    cov = np.diag([1e-4, 2e-4, 3e-4, 1e-3, 2e-3, 3e-3])
    cov[0, 3] = cov[3, 0] = 5e-5
    return AgentState(name, position, (0.2, -0.1, 0.0), cov, stamp_s, 0.05)


def _until(condition: Callable[[], bool], action: Callable[[], None] = lambda: None) -> bool:
    """Run ``action`` then ``condition`` until it holds, at most MAX_TRIES times and MAX_WAIT_S."""
    deadline = time.monotonic() + MAX_WAIT_S
    for _ in range(MAX_TRIES):
        action()
        if condition():
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return False


def _deliver(pub: AgentPublisher, sub: AgentSubscriber, name: str) -> AgentState:
    """Publish fresh states of ``name`` until the subscriber accepts one; return the last one sent."""
    sent: list[AgentState] = []

    def send() -> None:
        sent.append(_state(name, time.monotonic()))
        pub.publish(sent[-1])

    assert _until(lambda: sub.poll() > 0, send), "no agent message arrived over ZeroMQ"
    # an earlier try may have been the one that arrived: drain until the last one is in too, so
    # that nothing of this warm-up is left in flight for the test's next step
    _poll_until_stored(sub, sent[-1])
    return sent[-1]


def _stored(board: AgentBoard, state: AgentState) -> bool:
    return any(a.name == state.name and a.stamp_s == state.stamp_s for a in board.agents(time.monotonic()))


def _poll_until_stored(sub: AgentSubscriber, state: AgentState, max_messages: int = 256) -> None:
    """Poll until ``state`` itself is on the board. Messages of one connection arrive in order, so
    everything the same peer sent before it has then been through poll()."""
    arrived = _until(lambda: (sub.poll(max_messages), _stored(sub.board, state))[1])
    assert arrived, f"{state.name} never arrived"


@pytest.fixture
def ctx() -> Iterator[zmq.Context]:
    context = zmq.Context()
    yield context
    context.term()


@pytest.fixture
def log_records(caplog: pytest.LogCaptureFixture) -> pytest.LogCaptureFixture:
    caplog.set_level(logging.WARNING, logger="groundstation.station.agent_exchange")
    return caplog


def _same(a: AgentState, b: AgentState) -> None:
    assert (a.name, a.stamp_s, a.half_size_m) == (b.name, b.stamp_s, b.half_size_m)
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(a.velocity, b.velocity)
    np.testing.assert_array_equal(a.covariance, b.covariance)


def test_state_arrives_and_bad_input_is_rejected_counted_and_logged(
        ctx: zmq.Context, log_records: pytest.LogCaptureFixture) -> None:
    board = AgentBoard()
    # a rogue station next to the real one: a raw PUB socket sending whatever it likes
    rogue = ctx.socket(zmq.PUB)
    rogue.setsockopt(zmq.LINGER, 0)
    rogue_port = rogue.bind_to_random_port("tcp://127.0.0.1")
    try:
        with AgentPublisher(ANY_PORT, context=ctx) as pub, \
                AgentSubscriber([pub.endpoint, f"tcp://127.0.0.1:{rogue_port}"], board, time.monotonic,
                                context=ctx) as sub:
            assert pub.endpoint.startswith("tcp://127.0.0.1:") and not pub.endpoint.endswith(":*")
            sent = _deliver(pub, sub, "cf1")
            (got,) = board.agents(time.monotonic())
            _same(got, sent)

            hellos: list[AgentState] = []

            def rogue_hello() -> None:
                hellos.append(_state("rogue", time.monotonic()))
                rogue.send_multipart([b"agent", encode_agent_state(hellos[-1])])

            assert _until(lambda: sub.poll() > 0, rogue_hello), "rogue publisher never connected"
            _poll_until_stored(sub, hellos[-1])
            before = dict(board.rejected)
            now = time.monotonic()
            future = encode_agent_state(_state("cf7", now + 10.0))
            nan_stamp = bytearray(encode_agent_state(_state("cf8", now)))
            struct.pack_into("<d", nan_stamp, 6 + 3, math.nan)              # stamp_s of a 3-byte name
            rogue.send_multipart([b"agent", future])
            rogue.send_multipart([b"agent", bytes(nan_stamp)])
            rogue.send_multipart([b"agent", b"garbage"])                    # undecodable payload
            rogue.send(b"just one frame")                                   # filtered out: not our topic
            rogue.send(b"agent")                                            # one frame, right topic
            rogue.send_multipart([b"agentX", future])                       # passes the prefix filter
            rogue.send_multipart([b"agent", future, b"extra"])              # three frames
            # a valid sentinel last: one connection delivers in order, so once it is stored
            # everything above has been through poll() (two at a time: poll is bounded)
            sentinel = _state("cf9", time.monotonic())
            rogue.send_multipart([b"agent", encode_agent_state(sentinel)])
            _poll_until_stored(sub, sentinel, max_messages=2)
            assert board.rejected["future"] == before["future"] + 1
            assert board.rejected["malformed"] == before["malformed"] + 5
            assert sub.log.counts["agent_future"] == 1 and sub.log.counts["agent_malformed"] == 5
            # one line per reason per period: the first future and the first malformed (the NaN stamp)
            assert "cf7" in log_records.text and "ahead" in log_records.text
            assert "stamp_s" in log_records.text and "finite" in log_records.text
            assert "expected 2 frames" in board.last_rejection            # the last bad one: 3 frames
            assert [a.name for a in board.agents(time.monotonic())] == ["cf1", "cf9", "rogue"]
            assert sum(board.rejected.values()) == 6                       # "just one frame" never arrives
            assert sub.received == sub.accepted + 6
    finally:
        rogue.close()


def test_ignore_names_drops_own_drones(ctx: zmq.Context) -> None:
    board = AgentBoard()
    with AgentPublisher(ANY_PORT, context=ctx) as pub, \
            AgentSubscriber([pub.endpoint], board, time.monotonic, context=ctx,
                            ignore_names={"own1", "own2"}) as sub:
        _deliver(pub, sub, "other")
        for name in ("own1", "own2"):
            pub.publish(_state(name, time.monotonic()))
        last = _state("other", time.monotonic())
        pub.publish(last)
        _poll_until_stored(sub, last)
        assert sub.ignored == 2
        assert [a.name for a in board.agents(time.monotonic())] == ["other"]
        assert sum(board.rejected.values()) == 0                           # ignoring is not rejecting
        _same(board.agents(time.monotonic())[0], last)


def test_subscriber_connects_to_several_publishers(ctx: zmq.Context) -> None:
    board = AgentBoard()
    with AgentPublisher(ANY_PORT, context=ctx) as a, AgentPublisher(ANY_PORT, context=ctx) as b, \
            AgentSubscriber([a.endpoint, b.endpoint], board, time.monotonic, context=ctx) as sub:
        _deliver(a, sub, "station_a")
        _deliver(b, sub, "station_b")
        assert [s.name for s in board.agents(time.monotonic())] == ["station_a", "station_b"]


def test_stale_messages_are_rejected_by_the_subscriber_clock(ctx: zmq.Context) -> None:
    # the subscriber's clock runs 1 s ahead of the stamps: every state is stale on arrival
    board = AgentBoard()
    with AgentPublisher(ANY_PORT, context=ctx) as pub, \
            AgentSubscriber([pub.endpoint], board, lambda: time.monotonic() + 1.0, context=ctx) as sub:
        assert _until(lambda: (sub.poll(), board.rejected["stale"] > 0)[1],
                      lambda: pub.publish(_state("cf1", time.monotonic())))
        assert board.accepted == 0 and board.last_reason == "stale"


def test_poll_is_bounded(ctx: zmq.Context) -> None:
    board = AgentBoard()
    with AgentPublisher(ANY_PORT, context=ctx) as pub, \
            AgentSubscriber([pub.endpoint], board, time.monotonic, context=ctx) as sub:
        _deliver(pub, sub, "cf0")
        for k in range(10):
            pub.publish(_state(f"cf{k + 1}", time.monotonic()))
        assert _until(lambda: sub.poll(max_messages=3) == 3)
        assert sub.poll(max_messages=3) <= 3
        with pytest.raises(ValueError, match="max_messages"):
            sub.poll(max_messages=0)


def test_rate_limited_log_counts_every_rejection(ctx: zmq.Context) -> None:
    log = RateLimitedLog(logging.getLogger("test.agents"), period_s=60.0)
    board = AgentBoard()
    with AgentPublisher(ANY_PORT, context=ctx) as pub, \
            AgentSubscriber([pub.endpoint], board, time.monotonic, context=ctx, log=log) as sub:
        _deliver(pub, sub, "cf1")
        for _ in range(5):
            pub.publish(_state("cf2", time.monotonic() + 5.0))
        assert _until(lambda: (sub.poll(), log.counts.get("agent_future", 0) == 5)[1])
        assert board.rejected["future"] == 5


def test_inproc_endpoint_works(ctx: zmq.Context) -> None:
    board = AgentBoard()
    with AgentPublisher("inproc://agents-test", context=ctx) as pub, \
            AgentSubscriber(["inproc://agents-test"], board, time.monotonic, context=ctx) as sub:
        assert pub.endpoint == "inproc://agents-test"
        _deliver(pub, sub, "cf1")


@pytest.mark.parametrize("endpoint", ["127.0.0.1:5571", "udp://127.0.0.1:5571", "tcp://", "tcp://127.0.0.1",
                                      "tcp://:5571", "tcp://127.0.0.1:0", "tcp://127.0.0.1:70000",
                                      "tcp://127.0.0.1:abc", "ipc://", "inproc://", 5571])
def test_bad_endpoints_are_rejected(endpoint) -> None:
    with pytest.raises(ValueError, match="endpoint"):
        validate_endpoint(endpoint, bind=True)
    with pytest.raises(ValueError, match="endpoint"):
        AgentPublisher(endpoint)


def test_any_port_only_for_bind_and_endpoint_lists(ctx: zmq.Context) -> None:
    assert validate_endpoint("tcp://127.0.0.1:*", bind=True) == "tcp://127.0.0.1:*"
    assert validate_endpoint("ipc:///tmp/agents", bind=False) == "ipc:///tmp/agents"
    with pytest.raises(ValueError, match=r"port 1\.\.65535"):
        validate_endpoint("tcp://127.0.0.1:*", bind=False)
    with pytest.raises(ValueError, match="sequence of endpoint strings"):
        AgentSubscriber("tcp://127.0.0.1:5571", AgentBoard(), time.monotonic, context=ctx)
    with pytest.raises(ValueError, match="at least one"):
        AgentSubscriber([], AgentBoard(), time.monotonic, context=ctx)


def test_bind_conflict_is_a_clear_error(ctx: zmq.Context) -> None:
    with AgentPublisher(ANY_PORT, context=ctx) as pub, pytest.raises(OSError, match="cannot bind"):
        AgentPublisher(pub.endpoint, context=ctx)


def test_closed_objects(ctx: zmq.Context) -> None:
    pub = AgentPublisher(ANY_PORT, context=ctx)
    sub = AgentSubscriber([pub.endpoint], AgentBoard(), time.monotonic, context=ctx)
    pub.close()
    pub.close()                                                             # idempotent
    sub.close()
    assert pub.closed and sub.closed
    with pytest.raises(RuntimeError, match="closed"):
        pub.publish(_state("cf1", 0.0))
    with pytest.raises(RuntimeError, match="closed"):
        sub.poll()
