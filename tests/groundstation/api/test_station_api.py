"""The ZeroMQ API: real ROUTER/PUB sockets on 127.0.0.1, the real command handler and pipelines.

The station side polls in the test's thread (as the loop does once per tick); the client runs in a
second thread. Every loop below is bounded in count and time.
"""

from __future__ import annotations

import json
import os
import stat
import threading
import time

import pytest
import zmq

from groundstation.api.station_api import (
    ApiError,
    CurveKeys,
    KeysExistError,
    StatePublisher,
    StationApi,
    StationClient,
    generate_keys,
)
from groundstation.api.station_commands import StationCommands
from groundstation.config.station_config import parse_config
from groundstation.station.fleet import FleetShell
from groundstation.station.lockstep_sim import LockstepSimulation, simulated_thrust_map

WILDCARD = "tcp://127.0.0.1:*"


def _config(**extra):
    data = {"drones": [{"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0]},
                       {"name": "cf2", "uri": "sim://cf2", "start": [1.0, 0.0, 0.0]}], **extra}
    return parse_config(data, "<test>")


@pytest.fixture
def station():
    cfg = _config()
    fleet = FleetShell(cfg, [simulated_thrust_map()] * len(cfg.drones), planner_time_limit_s=4e-3)
    commands = StationCommands(fleet)
    api = StationApi(commands, WILDCARD, WILDCARD)
    yield api, fleet.pipelines, commands
    api.close()


HANG_S = 60.0
"""A client that has no reply this long is a hang, not a busy machine (a bound: every wait below
ends with its reply; only the refusals wait out a short timeout, which a busy machine cannot turn
into a reply)."""
REPLY_S = 30.0
"""A client's wait for a reply it must get (StationClient's default, 2 s, is a lab's setting: under
load the CURVE handshake alone took longer and the known client's exchange returned nothing)."""


def _exchange(api: StationApi, client_fn, timeout_s: float = HANG_S):
    """Run ``client_fn`` in a thread while polling the API here; returns what it returned (a client
    still running after ``timeout_s`` fails the test: it hung)."""
    result: dict = {}

    def run() -> None:
        try:
            result["value"] = client_fn()
        except Exception as exc:   # surfaced below
            result["error"] = exc

    th = threading.Thread(target=run)
    th.start()
    deadline = time.monotonic() + timeout_s
    while th.is_alive() and time.monotonic() < deadline:
        api.poll()
        time.sleep(0.001)
    th.join(1.0)
    assert not th.is_alive(), f"the client still waits after {timeout_s:g} s"
    if "error" in result:
        raise result["error"]
    return result["value"]


def test_status_and_commands_round_trip(station):
    api, pipelines, _ = station

    def client():
        c = StationClient(api.command_endpoint, timeout_s=REPLY_S)
        try:
            return [c.request("status"), c.request("takeoff", drone="cf2"), c.request("status", drone="cf1")]
        finally:
            c.close()

    status, takeoff, one = _exchange(api, client)
    assert status["ok"] and set(status["result"]["drones"]) == {"cf1", "cf2"}
    assert status["result"]["drones"]["cf1"]["state"] == "disconnected"
    # a drone that is not ready is refused with the reason, not answered "queued" for nothing
    assert takeoff == {"id": 2, "ok": False, "error": "takeoff refused: cf2 not connected (radio link down)"}
    assert pipelines[1].fsm._pending == [] and pipelines[0].fsm._pending == []
    assert list(one["result"]["drones"]) == ["cf1"]


@pytest.mark.parametrize("body, needle", [
    (b"{not json", "not JSON"),
    (b"\xff\xfe", "not JSON"),
    (b"[1, 2]", "JSON object"),
    (b'{"cmd": "fly_to_the_moon"}', "unknown cmd 'fly_to_the_moon'"),
    (b'{"cmd": "takeoff", "drone": "cf9"}', "unknown drone 'cf9'"),
    (b'{"cmd": "goto", "drone": "cf1", "position": [0, 0]}', "position must be three finite numbers"),
    (b'{"cmd": "goto", "drone": "cf1", "position": [0, 0, 9]}', "outside the geofence"),
    (b'{"cmd": "goto", "drone": "cf1", "position": [0, 0, 1]}', "cf1 is disconnected: goto needs"),
    (b'{"cmd": "goto", "position": [0, 0, 1]}', "drone is required"),
    (b'{"cmd": "add_obstacle", "name": "box", "centre": [0, 0, 1], "half_axes": [0, 1, 1]}', "half-axes"),
    (b'{"cmd": "remove_obstacle", "name": "nothing"}', "no obstacle named 'nothing'"),
    (b'{"cmd": "set_trajectory", "drone": "cf1", "trajectory": {"kind": "spiral"}}', "trajectory.kind"),
    (b'{"cmd": "status", "id": {"a": 1}}', "id must be"),
    (b"[" * 5000 + b"]" * 5000, "nests arrays or objects too deeply"),
])
def test_bad_requests_get_an_error_reply_naming_the_problem(station, body, needle):
    api, _, _ = station

    def client():
        c = StationClient(api.command_endpoint, timeout_s=REPLY_S)
        try:
            c.send_raw(body)
            return c.receive()
        finally:
            c.close()

    reply = _exchange(api, client)
    assert reply["ok"] is False and needle in reply["error"], reply
    assert "internal error" not in reply["error"]       # refused as bad input, not a handler failure


def test_a_flood_is_answered_in_bounded_slices_and_an_oversized_message_is_dropped(station):
    api, _, _ = station
    n = 2000

    def client():
        c = StationClient(api.command_endpoint, timeout_s=REPLY_S)
        try:
            for k in range(n):
                c.send_raw(json.dumps({"id": k, "cmd": "status"}).encode())
            replies = [c.receive() for _ in range(n)]
            big = StationClient(api.command_endpoint, timeout_s=0.5)
            big.send_raw(b" " * (70 * 1024))
            try:
                big.receive()
                oversized_answered = True
            except TimeoutError:
                oversized_answered = False
            big.close()
            return replies, oversized_answered
        finally:
            c.close()

    slices: list[int] = []
    original = api.poll

    def counting_poll(max_requests: int = 16) -> int:
        done = original(max_requests)
        slices.append(done)
        return done

    api.poll = counting_poll
    replies, oversized_answered = _exchange(api, client)
    assert [r["id"] for r in replies] == list(range(n)) and all(r["ok"] for r in replies)
    assert max(slices) <= 16                      # never more than a slice per tick
    assert not oversized_answered                 # ZeroMQ dropped it (MAXMSGSIZE 64 KiB)


def test_a_non_loopback_bind_needs_keys():
    cfg = _config()
    with pytest.raises(ApiError, match="needs CurveZMQ keys"):
        StationApi(StationCommands(FleetShell(cfg, [simulated_thrust_map()] * len(cfg.drones))),
                   "tcp://0.0.0.0:7790", "tcp://0.0.0.0:7791")


def test_curve_keys_let_known_clients_in_and_refuse_the_others(tmp_path):
    generate_keys(tmp_path / "keys")
    keys = CurveKeys.load(tmp_path / "keys")
    cfg = _config()
    api = StationApi(StationCommands(FleetShell(cfg, [simulated_thrust_map()] * len(cfg.drones))),
                     WILDCARD, WILDCARD, keys)
    try:
        def client():
            good = StationClient(api.command_endpoint, keys_dir=tmp_path / "keys", timeout_s=REPLY_S)
            stranger = StationClient(api.command_endpoint, timeout_s=0.5)
            try:
                ok = good.request("status")
                try:
                    stranger.request("status")
                    refused = False
                except TimeoutError:
                    refused = True
                # and the known client is still answered after the stranger's attempt
                again = good.request("status")
                return ok, refused, again
            finally:
                good.close()
                stranger.close()

        ok, refused, again = _exchange(api, client)
        assert ok["ok"] is True and refused and again["ok"] is True
    finally:
        api.close()
    with pytest.raises(ApiError, match="keygen"):
        CurveKeys.load(tmp_path / "nothing")


def test_goto_land_and_obstacles_steer_a_lockstep_flight():
    """The handler the socket calls, driving a flight: goto during the mission, then land."""
    cfg = parse_config({
        "mission": {"takeoff_height_m": 0.5, "hover_before_s": 0.5},
        "drones": [{"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0],
                    "trajectory": {"kind": "hover", "duration_s": 1.0}}],
        "sim": {"duration_s": 30.0},
    }, "<test>")
    sim = LockstepSimulation(cfg, "api")
    commands = StationCommands(sim.fleet)
    replies: dict[str, dict] = {}
    reached: list[float] = []

    def observe(step) -> None:
        p = sim.pipelines[0]
        if p.state.value == "mission" and "goto" not in replies:
            replies["goto"] = commands({"cmd": "goto", "drone": "cf1", "position": [0.6, 0.4, 0.7]})
            pillar = {"name": "pillar", "centre": [-1.0, -1.0, 1.0], "half_axes": [0.2, 0.2, 1.0]}
            replies["obstacle"] = commands({"cmd": "add_obstacle", **pillar})
        x, y = step.positions[0][0], step.positions[0][1]
        if "goto" in replies and abs(x - 0.6) < 0.05 and abs(y - 0.4) < 0.05:
            reached.append(step.t)
        if reached and step.t - reached[0] > 2.0 and "land" not in replies:
            replies["land"] = commands({"cmd": "land", "drone": "cf1"})

    sim.observer = observe
    summary = sim.run()
    assert replies["goto"]["position"] == [0.6, 0.4, 0.7]
    assert replies["obstacle"]["obstacles"] == ["pillar"] and len(sim.pipelines[0].obstacles) == 1
    assert reached, "the drone never reached the goto point"
    assert summary["drones"]["cf1"]["final_state"] == "landed"
    # it stayed at the goto point until told to land (the mission no longer ended by itself)
    landing = next(e for e in summary["events"] if e["to"] == "landing")
    assert landing["reason"] == "landing requested" and landing["t"] >= reached[0] + 2.0


def test_states_and_events_are_published():
    cfg = _config()
    fleet = FleetShell(cfg, [simulated_thrust_map()] * len(cfg.drones), planner_time_limit_s=4e-3)
    pipelines = fleet.pipelines
    api = StationApi(StationCommands(fleet), WILDCARD, WILDCARD)
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.connect(api.publish_endpoint)
    publisher = StatePublisher(api, cfg.station.control_rate_hz)
    try:
        got: list[tuple[str, dict]] = []

        def run(ticks: range, link: bool, until) -> None:
            for k in ticks:                         # bounded in count, 10 ms apart at most
                for p in pipelines:
                    p.set_link(link)
                publisher(k * 0.01, pipelines, [p.tick(k * 0.01) for p in pipelines])
                while sub.poll(0):
                    topic, body = sub.recv_multipart()
                    got.append((topic.decode(), json.loads(body)))
                if until():
                    return
                sub.poll(10)

        # first until the subscription is live (a PUB drops what it sends before that), link down
        run(range(0, 500), False, lambda: any(t == "state.cf1" for t, _ in got))
        assert got, "no state message within 500 ticks"
        run(range(500, 800), True, lambda: any(t == "event.cf2" for t, _ in got))
        events = [m for t, m in got if t == "event.cf2"]
        assert events and events[0]["from"] == "disconnected" and events[0]["to"] == "connected"
        assert events[0]["reason"] == "radio link up"
        states = [m for t, m in got if t == "state.cf1"]
        assert states[0]["state"] == "disconnected" and states[0]["link_up"] is False
    finally:
        sub.close(0)
        api.close()


@pytest.fixture
def umask_022():
    """The usual umask, whatever the test runner's: a file created plainly is then 0644."""
    previous = os.umask(0o022)
    yield
    os.umask(previous)


def _mode(path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_keygen_writes_secret_keys_for_the_owner_only(tmp_path, umask_022):
    keys = tmp_path / "keys"
    made = generate_keys(keys, clients=2)
    secrets = sorted(keys.glob("*.key_secret"))
    assert [p.name for p in secrets] == ["client1.key_secret", "client2.key_secret", "server.key_secret"]
    assert set(made) >= set(secrets)
    for secret in secrets:
        assert _mode(secret) == 0o600, secret                   # never readable by others
        assert b"secret-key" in secret.read_bytes()
    for public in [*keys.glob("*.key"), *(keys / "clients").glob("*.key")]:
        assert _mode(public) == 0o644 and b"secret-key" not in public.read_bytes()
    assert _mode(keys) == 0o700 and _mode(keys / "clients") == 0o700
    assert not [p for p in keys.iterdir() if p.name.startswith(".keygen")]    # no temporary left
    CurveKeys.load(keys)                                        # and the station takes them


def test_keygen_refuses_to_replace_keys_and_force_replaces_them_privately(tmp_path, umask_022):
    keys = tmp_path / "keys"
    generate_keys(keys)
    old = {p.name: p.read_bytes() for p in keys.glob("*.key*")}
    with pytest.raises(KeysExistError, match=r"server\.key and 4 more key file\(s\) exist already.*--force"):
        generate_keys(keys)
    assert {p.name: p.read_bytes() for p in keys.glob("*.key*")} == old
    # an old key left world-readable (as the keygen before this one wrote them): --force must not
    # write the new secret into that file and inherit its mode
    os.chmod(keys / "server.key_secret", 0o644)
    generate_keys(keys, force=True)
    new = {p.name: p.read_bytes() for p in keys.glob("*.key*")}
    assert set(new) == set(old) and all(new[n] != old[n] for n in new)
    assert _mode(keys / "server.key_secret") == 0o600 and _mode(keys / "client1.key_secret") == 0o600
    assert (keys / "clients" / "client1.key").read_bytes() == new["client1.key"]


def test_the_station_refuses_a_server_secret_others_can_read(tmp_path, umask_022):
    keys = tmp_path / "keys"
    generate_keys(keys)
    os.chmod(keys / "server.key_secret", 0o644)
    with pytest.raises(ApiError, match=r"can be read by other users \(mode 0644\): `chmod 600"):
        CurveKeys.load(keys)
