"""Agent states between ground stations over ZeroMQ publish/subscribe (one laptop per group of drones).

Each station binds one :class:`AgentPublisher` and publishes its own drones' states; it connects one
:class:`AgentSubscriber` to every other station's publisher and feeds what arrives into its
:class:`~groundstation.planning.scene.agent_board.AgentBoard`, from which its planners take the other drones.

A message is two frames: the topic ``b"agent"`` and the payload of
:func:`groundstation.planning.scene.agent_board.encode_agent_state` (format in
planning/scene/agent_board.py). PUB/SUB is
lossy by design (a slow or late subscriber misses messages; the next state replaces the lost one
anyway) and the board drops stale and future-stamped states, so the stations' clocks must share a
time base (see planning/scene/agent_board.py).

Bad input never raises out of :meth:`AgentSubscriber.poll`: a wrong frame count or topic, an
undecodable payload or an implausible stamp is counted in the board's ``rejected`` and logged
through :class:`~groundstation.drivers.rate_limited_log.RateLimitedLog` with the board's reason.

Endpoints are ZeroMQ strings: ``tcp://host:port``, ``ipc://path`` or ``inproc://name``. A publisher
may bind ``tcp://host:*`` to let the OS pick a free port; the bound address is then
:attr:`AgentPublisher.endpoint` (from ZMQ_LAST_ENDPOINT), which is what the tests use.

Sockets are not thread-safe: each object belongs to the thread that polls or publishes.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Collection, Sequence
from types import TracebackType

import zmq

from groundstation.drivers.rate_limited_log import RateLimitedLog
from groundstation.planning.scene.agent_board import (
    MAX_MESSAGE_BYTES,
    AgentBoard,
    AgentMessageError,
    decode_agent_state,
    encode_agent_state,
)
from groundstation.planning.scene.obstacles import AgentState

TOPIC = b"agent"
DEFAULT_ENDPOINT = "tcp://127.0.0.1:5571"
_SCHEMES = ("tcp://", "ipc://", "inproc://")

_log = logging.getLogger(__name__)


def validate_endpoint(endpoint: str, bind: bool) -> str:
    """``endpoint`` if it is a ZeroMQ endpoint this module accepts, else a ValueError saying why.
    ``bind``: a tcp port may be ``*`` (any free port) only when binding."""
    if not isinstance(endpoint, str):
        raise ValueError(f"endpoint must be a str such as {DEFAULT_ENDPOINT!r}, got {endpoint!r}")
    scheme = next((s for s in _SCHEMES if endpoint.startswith(s)), None)
    if scheme is None:
        raise ValueError(f"endpoint {endpoint!r} must start with one of {', '.join(_SCHEMES)} "
                         f"(e.g. {DEFAULT_ENDPOINT!r})")
    rest = endpoint[len(scheme):]
    if not rest:
        raise ValueError(f"endpoint {endpoint!r} has nothing after {scheme!r}")
    if scheme == "tcp://":
        host, sep, port = rest.rpartition(":")
        any_port = bind and port == "*"
        if not sep or not host or not (any_port or (port.isdigit() and 1 <= int(port) <= 65535)):
            allowed = "1..65535 or * (any free port)" if bind else "1..65535"
            raise ValueError(f"endpoint {endpoint!r} must be tcp://host:port with port {allowed}")
    return endpoint


class AgentPublisher:
    """PUB socket bound to ``endpoint``; :meth:`publish` sends [b"agent", payload] to every subscriber.

    ``context`` defaults to the process-wide ``zmq.Context.instance()`` (never terminated here)."""

    def __init__(self, endpoint: str = DEFAULT_ENDPOINT, context: zmq.Context | None = None) -> None:
        validate_endpoint(endpoint, bind=True)
        ctx = context if context is not None else zmq.Context.instance()
        self._socket: zmq.Socket | None = ctx.socket(zmq.PUB)
        # don't keep unsent states around at close: they would be stale by the time they went out
        self._socket.setsockopt(zmq.LINGER, 0)
        try:
            self._socket.bind(endpoint)
        except zmq.ZMQError as exc:
            self._socket.close()
            self._socket = None
            raise OSError(f"agent publisher cannot bind {endpoint!r}: {exc}") from exc
        #: The bound endpoint, with the actual port when ``tcp://host:*`` was asked for.
        self.endpoint: str = self._socket.getsockopt_string(zmq.LAST_ENDPOINT)
        self.published = 0

    def publish(self, state: AgentState) -> None:
        """Send ``state`` (encoded; raises AgentMessageError for a name longer than 32 UTF-8 bytes).
        Never blocks: a PUB socket drops messages for a subscriber whose queue is full."""
        if self._socket is None:
            raise RuntimeError("agent publisher is closed")
        self._socket.send_multipart([TOPIC, encode_agent_state(state)], flags=zmq.NOBLOCK)
        self.published += 1

    def close(self) -> None:
        """Close the socket (idempotent)."""
        if self._socket is not None:
            self._socket.close(linger=0)
            self._socket = None

    @property
    def closed(self) -> bool:
        return self._socket is None

    def __enter__(self) -> AgentPublisher:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


class AgentSubscriber:
    """SUB socket connected to each of ``endpoints`` (other stations' publishers), feeding ``board``.

    ``clock`` returns now [s] on the stamps' time base, read once per message. ``ignore_names``:
    this station's own drones, dropped after decoding (counted in ``ignored``, not a rejection) so
    that a station subscribed to a publisher that echoes its own drones does not plan around
    itself with a delayed copy. ``log``: where rejections go, default a RateLimitedLog on this
    module's logger (one line per reason per 5 s)."""

    def __init__(self, endpoints: Sequence[str], board: AgentBoard, clock: Callable[[], float],
                 context: zmq.Context | None = None, ignore_names: Collection[str] = (),
                 log: RateLimitedLog | None = None) -> None:
        if isinstance(endpoints, (str, bytes)):
            raise ValueError(f"endpoints must be a sequence of endpoint strings, got the single "
                             f"{endpoints!r}; wrap it in a list")
        eps = [validate_endpoint(e, bind=False) for e in endpoints]
        if not eps:
            raise ValueError(f"endpoints must name at least one publisher, e.g. [{DEFAULT_ENDPOINT!r}]")
        self.board = board
        self.clock = clock
        self.endpoints = tuple(eps)
        self.ignore_names = frozenset(ignore_names)
        self.log = log or RateLimitedLog(_log)
        self.received = 0
        self.accepted = 0
        self.ignored = 0
        ctx = context if context is not None else zmq.Context.instance()
        self._socket: zmq.Socket | None = ctx.socket(zmq.SUB)
        self._socket.setsockopt(zmq.LINGER, 0)
        # a peer sending a frame larger than any agent message is disconnected by libzmq before the
        # frame is buffered, so a rogue or misconfigured sender cannot make us allocate megabytes
        self._socket.setsockopt(zmq.MAXMSGSIZE, 4 * MAX_MESSAGE_BYTES)
        self._socket.setsockopt(zmq.SUBSCRIBE, TOPIC)
        try:
            for e in eps:
                # connect succeeds before the publisher is up: libzmq reconnects in the background
                self._socket.connect(e)
        except zmq.ZMQError as exc:
            self.close()
            raise OSError(f"agent subscriber cannot connect to {e!r}: {exc}") from exc

    def poll(self, max_messages: int = 256) -> int:
        """Read without blocking at most ``max_messages`` messages (bounded, so a flood cannot
        starve the control loop) and offer them to the board. Returns how many were accepted.
        Never raises on bad input: rejections are counted by the board and logged, rate-limited."""
        if isinstance(max_messages, bool) or not (isinstance(max_messages, int) and max_messages >= 1):
            raise ValueError(f"max_messages must be an integer >= 1, got {max_messages!r}")
        if self._socket is None:
            raise RuntimeError("agent subscriber is closed")
        accepted = 0
        for _ in range(max_messages):
            try:
                frames = self._socket.recv_multipart(flags=zmq.NOBLOCK)
            except zmq.Again:
                break
            self.received += 1
            if self._handle(frames):
                accepted += 1
        self.accepted += accepted
        return accepted

    def _handle(self, frames: list[bytes]) -> bool:
        board = self.board
        # SUBSCRIBE filters on a prefix, so b"agentX" gets here too: check the topic exactly
        if len(frames) != 2 or frames[0] != TOPIC:
            topic = bytes(frames[0][:16]) if frames else b""
            board.note_malformed(f"malformed agent frames: expected 2 frames [{TOPIC!r}, payload], got "
                                 f"{len(frames)} with topic {topic!r}")
            self._log_rejection()
            return False
        now = self.clock()
        # decode here rather than board.offer_bytes(): the name must be known to drop own drones,
        # and decoding twice would be wasted work; the outcome is the same as offer_bytes
        try:
            state = decode_agent_state(frames[1])
        except AgentMessageError as exc:
            board.note_malformed(f"malformed agent message: {exc}")
            self._log_rejection()
            return False
        if state.name in self.ignore_names:
            self.ignored += 1
            return False
        if board.offer(state, now):
            return True
        self._log_rejection()
        return False

    def _log_rejection(self) -> None:
        self.log.warn(f"agent_{self.board.last_reason}", self.board.last_rejection)

    def close(self) -> None:
        """Close the socket (idempotent)."""
        if self._socket is not None:
            self._socket.close(linger=0)
            self._socket = None

    @property
    def closed(self) -> bool:
        return self._socket is None

    def __enter__(self) -> AgentSubscriber:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
