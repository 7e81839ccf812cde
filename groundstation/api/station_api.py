"""The station's ZeroMQ API: a ROUTER socket for commands and a PUB socket for states and events.

Commands (JSON object per message, at most ``MAX_REQUEST_BYTES``)::

    {"id": <anything, echoed>, "cmd": "status" | "takeoff" | "land" | "hold" | "emergency_stop"
            | "goto" | "set_trajectory" | "add_obstacle" | "remove_obstacle",
     "drone": "cf1" | null (all drones; required for goto and set_trajectory), ...arguments}

    goto            {"position": [x, y, z] m, "speed_mps": 0.5 (optional)}
    set_trajectory  {"trajectory": {"kind": "helix", ...}}   (the keys of a [[drones]] trajectory)
    add_obstacle    {"name": "box", "centre": [x, y, z], "half_axes": [a, b, c]}
    remove_obstacle {"name": "box"}

Replies: ``{"id": .., "ok": true, "result": {...}}`` or ``{"id": .., "ok": false, "error": "..."}``;
the error names the field and what was expected. Malformed JSON, unknown commands and oversized
messages get an error reply too (oversized ones are dropped by ZeroMQ's ``MAXMSGSIZE`` and
counted). The loop polls the socket without blocking, at most ``MAX_REQUESTS_PER_TICK`` per tick.

Published (topic, then JSON): ``state.<drone>`` at ``STATE_RATE_HZ`` with
``{"t", "drone", "state", "position", "reference", "battery_v", "link_up"}``, and ``event.<drone>``
on every state change ``{"t", "drone", "from", "to", "reason", "failsafe"}``.

Security: bound to 127.0.0.1 by default. Binding to any other interface requires CurveZMQ keys
(``groundstation keygen DIR``); then only clients holding a key listed in ``DIR/clients`` connect,
everyone else is refused by the ZAP handler.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zmq

from groundstation.api.station_commands import COMMANDS, ApiError, drone_status  # noqa: F401 (re-exported)
from groundstation.drivers.rate_limited_log import RateLimitedLog

_log = logging.getLogger(__name__)
DEFAULT_COMMAND_ENDPOINT = "tcp://127.0.0.1:7770"
DEFAULT_PUBLISH_ENDPOINT = "tcp://127.0.0.1:7771"
MAX_REQUEST_BYTES = 64 * 1024
MAX_REQUESTS_PER_TICK = 16
STATE_RATE_HZ = 10.0
def _is_loopback(endpoint: str) -> bool:
    if not endpoint.startswith("tcp://"):
        return endpoint.startswith(("ipc://", "inproc://"))
    host = endpoint[len("tcp://") :].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class CurveKeys:
    """The server's key pair and the directory of allowed clients' public keys (zmq.auth layout)."""

    server_public: bytes
    server_secret: bytes
    clients_dir: Path

    @classmethod
    def load(cls, directory: str | Path) -> CurveKeys:
        """The keys in ``directory``; ApiError if missing, or if the server's secret key can be read
        by other users (as ssh refuses such a key: it may have been copied already)."""
        import zmq.auth

        d = Path(directory)
        secret = d / "server.key_secret"
        if not secret.exists():
            raise ApiError(f"{secret} not found: create keys with `groundstation keygen {d}`")
        mode = secret.stat().st_mode & 0o777
        if mode & 0o077:
            raise ApiError(f"{secret} can be read by other users (mode {mode:04o}): `chmod 600 {secret}`, "
                           f"or make new keys with `groundstation keygen --force {d}`")
        public, private = zmq.auth.load_certificate(str(secret))
        if private is None:
            raise ApiError(f"{secret} holds no secret key")
        clients = d / "clients"
        if not clients.is_dir() or not any(clients.glob("*.key")):
            raise ApiError(f"{clients} holds no client public keys: copy them there (groundstation keygen)")
        return cls(public, private, clients)


class KeysExistError(ApiError):
    """``generate_keys`` would replace keys that exist (nothing was written)."""


SECRET_MODE = 0o600
PUBLIC_MODE = 0o644
KEYS_DIR_MODE = 0o700


def key_files(clients: int) -> list[str]:
    """The files ``generate_keys`` writes, relative to its directory."""
    names = ["server.key", "server.key_secret"]
    for k in range(1, clients + 1):
        names += [f"client{k}.key", f"client{k}.key_secret", f"clients/client{k}.key"]
    return names


def stale_client_keys(directory: str | Path, clients: int) -> list[str]:
    """Public keys in ``directory/clients`` that ``generate_keys(directory, clients)`` did not make
    (still allowed in: an earlier keygen's, or copied there by hand)."""
    ours = {f"client{k}.key" for k in range(1, clients + 1)}
    allow = Path(directory) / "clients"
    return sorted(p.name for p in allow.glob("*.key") if p.name not in ours) if allow.is_dir() else []


def generate_keys(directory: str | Path, clients: int = 1, *, force: bool = False) -> list[Path]:
    """Server and client key pairs for CurveZMQ: ``server.key(_secret)``, ``client<N>.key(_secret)``
    and the public client keys copied into ``clients/`` (the allow list).

    Secret keys are mode 0600 from the moment they exist: every file is written, under umask 077,
    into a fresh owner-only directory beside the keys and then renamed into place (a rename replaces
    a file whole, so a key written over an old world-readable one never inherits its mode); public
    keys are then made 0644. A directory created here is 0700. Keys that exist already are
    KeysExistError (nothing written) unless ``force``."""
    import os
    import shutil
    import tempfile

    import zmq.auth

    d = Path(directory)
    names = key_files(clients)
    existing = [n for n in names if (d / n).exists()]
    if existing and not force:
        more = f" and {len(existing) - 1} more key file(s)" if len(existing) > 1 else ""
        raise KeysExistError(f"{d / existing[0]}{more} exist already: pass --force to replace them (clients "
                             "holding the old keys are then locked out), or choose another directory")
    previous = os.umask(0o077)
    try:
        d.mkdir(mode=KEYS_DIR_MODE, exist_ok=True)
        (d / "clients").mkdir(mode=KEYS_DIR_MODE, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix=".keygen-", dir=d) as tmp:    # 0700, same filesystem
            t = Path(tmp)
            (t / "clients").mkdir()
            zmq.auth.create_certificates(str(t), "server")
            for k in range(1, clients + 1):
                public, _ = zmq.auth.create_certificates(str(t), f"client{k}")
                shutil.copyfile(public, t / "clients" / Path(public).name)
            for name in names:
                os.chmod(t / name, SECRET_MODE if name.endswith("_secret") else PUBLIC_MODE)
                os.replace(t / name, d / name)
    finally:
        os.umask(previous)
    order = ["server.key", "server.key_secret"] + [n for n in names[2:] if not n.startswith("clients/")]
    return [d / n for n in order]


class StationApi:
    """The two sockets and the request handling; :meth:`poll` once per loop tick (never blocks)."""

    def __init__(
        self,
        handler: Callable[[dict], dict],
        command_endpoint: str = DEFAULT_COMMAND_ENDPOINT,
        publish_endpoint: str = DEFAULT_PUBLISH_ENDPOINT,
        keys: CurveKeys | None = None,
        context: zmq.Context | None = None,
    ) -> None:
        for ep in (command_endpoint, publish_endpoint):
            if not _is_loopback(ep) and keys is None:
                raise ApiError(
                    f"binding the API to {ep} (not loopback) needs CurveZMQ keys: "
                    "groundstation keygen DIR, then --api-keys DIR"
                )
        self.handler = handler
        self.ctx = context or zmq.Context.instance()
        self._auth = None
        self.router = self.ctx.socket(zmq.ROUTER)
        self.pub = self.ctx.socket(zmq.PUB)
        for s in (self.router, self.pub):
            s.setsockopt(zmq.LINGER, 0)
        self.router.setsockopt(zmq.MAXMSGSIZE, MAX_REQUEST_BYTES)
        self.router.setsockopt(zmq.RCVHWM, 1000)
        self.router.setsockopt(zmq.SNDHWM, 1000)
        self.pub.setsockopt(zmq.SNDHWM, 1000)
        if keys is not None:
            from zmq.auth.thread import ThreadAuthenticator

            self._auth = ThreadAuthenticator(self.ctx)
            self._auth.start()
            self._auth.configure_curve(domain="*", location=str(keys.clients_dir))
            for s in (self.router, self.pub):
                s.curve_server = True
                s.curve_publickey = keys.server_public
                s.curve_secretkey = keys.server_secret
        try:
            self.router.bind(command_endpoint)
            self.pub.bind(publish_endpoint)
        except zmq.ZMQError as exc:
            self.close()
            raise ApiError(f"cannot bind the API ({command_endpoint}, {publish_endpoint}): {exc}") from None
        self.command_endpoint = self.router.getsockopt_string(zmq.LAST_ENDPOINT)
        self.publish_endpoint = self.pub.getsockopt_string(zmq.LAST_ENDPOINT)
        self.requests = 0
        self.errors = 0
        self.log = RateLimitedLog(_log, period_s=5.0)

    def poll(self, max_requests: int = MAX_REQUESTS_PER_TICK) -> int:
        """Answer up to ``max_requests`` waiting requests; returns how many. Never blocks, never raises."""
        done = 0
        while done < max_requests:
            try:
                frames = self.router.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                break
            except zmq.ZMQError as exc:
                self.errors += 1
                self.log.warn("recv", f"API receive error: {exc}")
                break
            done += 1
            self.requests += 1
            if len(frames) < 2:
                continue
            identity, body = frames[0], frames[-1]
            reply = self._answer(body)
            try:
                self.router.send_multipart([identity, *frames[1:-1], json.dumps(reply).encode()], zmq.NOBLOCK)
            except zmq.ZMQError as exc:
                self.errors += 1
                self.log.warn("send", f"API reply not sent: {exc}")
        return done

    def _answer(self, body: bytes) -> dict:
        request_id = None
        try:
            try:
                request = json.loads(body.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise ApiError(f"request is not JSON text: {exc}") from None
            except RecursionError:
                # the decoder's own limit (about 1000 levels): hostile input, not a handler bug
                raise ApiError("request nests arrays or objects too deeply to be a command") from None
            if not isinstance(request, dict):
                raise ApiError(f"request must be a JSON object, got {type(request).__name__}")
            request_id = request.get("id")
            if isinstance(request_id, dict | list) or (isinstance(request_id, str) and len(request_id) > 200):
                request_id = None
                raise ApiError("id must be a number or a short string")
            result = self.handler(request)
            return {"id": request_id, "ok": True, "result": result}
        except ApiError as exc:
            self.errors += 1
            return {"id": request_id, "ok": False, "error": str(exc)}
        except Exception as exc:  # a handler bug must not reach the loop
            self.errors += 1
            self.log.warn("handler", f"API handler failed: {type(exc).__name__}: {exc}", level=logging.ERROR)
            return {"id": request_id, "ok": False, "error": f"internal error: {type(exc).__name__}"}

    def publish(self, topic: str, message: dict) -> None:
        # no subscriber or a full queue: drop, never block
        with contextlib.suppress(zmq.ZMQError):
            self.pub.send_multipart([topic.encode(), json.dumps(message).encode()], zmq.NOBLOCK)

    def close(self) -> None:
        for s in (self.router, self.pub):
            s.close(0)
        if self._auth is not None:
            self._auth.stop()


class StationClient:
    """A small client: ``StationClient().request("takeoff", drone="cf1")`` → the reply dict."""

    def __init__(
        self,
        endpoint: str = DEFAULT_COMMAND_ENDPOINT,
        timeout_s: float = 2.0,
        keys_dir: str | Path | None = None,
        client_name: str = "client1",
        context: zmq.Context | None = None,
    ) -> None:
        self.ctx = context or zmq.Context.instance()
        self.sock = self.ctx.socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        if keys_dir is not None:
            from zmq.auth import load_certificate

            d = Path(keys_dir)
            public, secret = load_certificate(str(d / f"{client_name}.key_secret"))
            server_public, _ = load_certificate(str(d / "server.key"))
            self.sock.curve_publickey, self.sock.curve_secretkey = public, secret
            self.sock.curve_serverkey = server_public
        self.sock.connect(endpoint)
        self.timeout_ms = int(timeout_s * 1000)
        self._next_id = 0

    def request(self, cmd: str, **args: Any) -> dict:
        self._next_id += 1
        self.send_raw(json.dumps({"id": self._next_id, "cmd": cmd, **args}).encode())
        return self.receive()

    def send_raw(self, body: bytes) -> None:
        # a DEALER blocks a send while it has no connected peer (a station that is down, or that
        # refused this client's key): wait at most the timeout, then say so
        if not self.sock.poll(self.timeout_ms, zmq.POLLOUT):
            raise TimeoutError(f"cannot send to the station within {self.timeout_ms} ms (not connected)")
        try:
            self.sock.send_multipart([b"", body], zmq.NOBLOCK)
        except zmq.Again:
            raise TimeoutError("cannot send to the station (not connected)") from None

    def receive(self) -> dict:
        if not self.sock.poll(self.timeout_ms):
            raise TimeoutError(f"no reply from the station within {self.timeout_ms} ms")
        frames = self.sock.recv_multipart()
        return json.loads(frames[-1])

    def close(self) -> None:
        self.sock.close(0)


class StatePublisher:
    """Publishes each drone's state at ``STATE_RATE_HZ`` and every transition as it happens."""

    def __init__(self, api: StationApi, control_rate_hz: float) -> None:
        self.api = api
        self.every = max(1, round(control_rate_hz / STATE_RATE_HZ))
        self.k = 0

    def __call__(self, t: float, pipelines: Sequence, outputs: Sequence) -> None:
        for o in outputs:
            for tr in o.transitions:
                self.api.publish(
                    f"event.{tr.drone}",
                    {
                        "t": tr.t,
                        "drone": tr.drone,
                        "from": tr.old.value,
                        "to": tr.new.value,
                        "reason": tr.reason,
                        "failsafe": tr.failsafe,
                    },
                )
        if self.k % self.every == 0:
            for p, o in zip(pipelines, outputs, strict=True):
                self.api.publish(
                    f"state.{p.name}",
                    {
                        "t": t,
                        "drone": p.name,
                        **drone_status(p),
                        "reference": list(o.reference) if o.reference else None,
                    },
                )
        self.k += 1
