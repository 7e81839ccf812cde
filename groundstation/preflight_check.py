"""``groundstation check``: the go/no-go table before a flight, without spinning a motor.

It connects to Motive (NatNet) and to every configured drone (cflib), listens for
``window_s`` (3 s), and judges, per drone:

============================  =====================================================================
radio link                    connected; packet loss over the window (the 100 Hz IMU log block's
                              own counters) ≤ 5 %; cflib's ping latency (95th percentile) ≤ 25 ms
firmware protocol             the CRTP protocol version the firmware reports ≥ 10 (tested with 12,
                              shared/reference/crtp-firmware.md: firmware 2025.12 has 10, 2026.x 12)
battery                       ≥ ``safety.ready_battery_v`` (the state machine's take-off minimum)
onboard estimator             ``stabilizer.estimator`` is 1 (complementary) or 2 (Kalman)
rigid body                    listed by Motive and streaming: tracked, rate ≥ 80 % of
                              ``mocap.expected_rate_hz``, latency ≤ 20 ms
up axis                       the configured ``mocap.up_axis`` puts the drone on the floor; if the
                              other one does, Motive streams the other axis up (no-go)
yaw: mocap vs onboard         the mocap yaw and the onboard estimator's yaw within 15°: the
                              onboard yaw starts at 0 where the drone was switched on, so a drone
                              switched on facing away from the room's +x flies tilted wrongly
geofence                      the mocap position inside ``safety.geofence_lower/upper``
on the floor at its start     within 10 cm of ``start`` in height and 30 cm across (the take-off
                              reference begins at ``start``)
============================  =====================================================================

and for Motive: the NatNet stream (server, version, frames) and the clock sync (the echo round trip
≤ 10 ms, so that pose latencies and times are on the station's clock).

The result is a :class:`CheckReport`; ``go`` only when every row is go. ``groundstation fly`` runs
the same check first (see :mod:`groundstation.sim_command`).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
import time
from dataclasses import asdict, dataclass

from control.quaternion import yaw_of_unit
from drivers.crazyradio.link import CrazyflieLink, LinkConfig, LinkError
from drivers.crazyradio.messages import AttitudeTelemetry
from drivers.optitrack_natnet.axes import AxisConvention
from drivers.optitrack_natnet.client import MocapError, NatNetClient
from groundstation.config import Config, DroneConfig
from groundstation.drone_pipeline import GEOFENCE_SLACK_M
from groundstation.realtime_service import natnet_client_config

WINDOW_S = 3.0
MAX_LINK_LOSS = 0.05
MAX_LINK_LATENCY_MS = 25.0
MIN_PROTOCOL_VERSION = 10
ESTIMATORS = {1: "complementary", 2: "Kalman"}
MIN_MOCAP_RATE_FRACTION = 0.8
MAX_MOCAP_LATENCY_MS = 20.0
MAX_YAW_DIFFERENCE_DEG = 15.0
FLOOR_TOLERANCE_M = 0.10
START_TOLERANCE_M = 0.30
MAX_CLOCK_ROUND_TRIP_MS = 10.0
MOCAP = "motive"
"""The subject of the rows about Motive itself."""


@dataclass(frozen=True)
class CheckRow:
    """One line of the table: ``subject`` (a drone's name or "motive"), what was checked, the
    verdict, what was measured and what go needs."""

    subject: str
    item: str
    go: bool
    value: str
    need: str


@dataclass(frozen=True)
class CheckReport:
    rows: tuple[CheckRow, ...]
    window_s: float
    protocols: tuple[tuple[str, int | None], ...] = ()

    @property
    def go(self) -> bool:
        return bool(self.rows) and all(r.go for r in self.rows)

    @property
    def no_go(self) -> tuple[CheckRow, ...]:
        return tuple(r for r in self.rows if not r.go)

    def table(self) -> str:
        w_subject = max([len(r.subject) for r in self.rows] + [7])
        w_item = max([len(r.item) for r in self.rows] + [4])
        w_value = min(max([len(r.value) for r in self.rows] + [5]), 58)
        lines = [f"{'subject':<{w_subject}}  {'check':<{w_item}}  {'':5}  {'measured':<{w_value}}  needed",
                 "-" * (w_subject + w_item + w_value + 24)]
        for r in self.rows:
            lines.append(f"{r.subject:<{w_subject}}  {r.item:<{w_item}}  {'go' if r.go else 'NO-GO':5}  "
                         f"{r.value:<{w_value}}  {r.need}")
        verdict = ("GO: every check passed" if self.go else
                   f"NO-GO: {len(self.no_go)} check(s) failed: "
                   + "; ".join(f"{r.subject} {r.item}" for r in self.no_go))
        return "\n".join([*lines, "", verdict])

    @property
    def protocol_versions(self) -> dict[str, int | None]:
        """Each drone's reported CRTP protocol version (None where it was not read)."""
        return dict(self.protocols)

    def to_dict(self) -> dict:
        return {"go": self.go, "window_s": self.window_s, "rows": [asdict(r) for r in self.rows],
                "firmware_protocol": self.protocol_versions}


class _Listener:
    """One drone's link for the check: the newest attitude telemetry, from cflib's threads."""

    def __init__(self, uri: str, connect_timeout_s: float) -> None:
        self._lock = threading.Lock()
        self.attitude: AttitudeTelemetry | None = None
        self.link = CrazyflieLink(uri, LinkConfig(connect_timeout_s=connect_timeout_s, motor_period_ms=100),
                                  on_message=self._on_message)
        self.error: str | None = None

    def _on_message(self, msg) -> None:
        if isinstance(msg, AttitudeTelemetry):
            with self._lock:
                self.attitude = msg

    def latest_attitude(self) -> AttitudeTelemetry | None:
        with self._lock:
            return self.attitude


def _fmt3(p) -> str:
    return "(" + ", ".join(f"{v:.2f}" for v in p) + ")"


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _mocap_rows(cfg: Config, client: NatNetClient | None, mocap_error: str | None) -> list[CheckRow]:
    if client is None:
        return [CheckRow(MOCAP, "NatNet stream", False, mocap_error or "not connected",
                         f"Motive streaming to {cfg.mocap.server}")]
    h = client.health()
    version = str(h.stream_version) if h.stream_version else "?"
    app = h.server.app_name if h.server else "?"
    rows = [CheckRow(MOCAP, "NatNet stream", h.frames > 0,
                     f"{app} at {cfg.mocap.server}, NatNet {version}, {h.frames} frames, "
                     f"{h.malformed} malformed", "frames arriving")]
    rtt = h.clock_round_trip_s
    rows.append(CheckRow(MOCAP, "clock sync", rtt is not None and rtt * 1e3 <= MAX_CLOCK_ROUND_TRIP_MS,
                         "no echo answered" if rtt is None else
                         f"echo round trip {rtt * 1e3:.2f} ms, offset {h.clock_offset_s:.3f} s",
                         f"round trip <= {MAX_CLOCK_ROUND_TRIP_MS:g} ms"))
    return rows


def _pose_rows(cfg: Config, drone: DroneConfig, client: NatNetClient | None
               ) -> tuple[list[CheckRow], float | None]:
    """The rigid body, up-axis, geofence and floor rows of one drone; and its mocap yaw [rad]."""
    body = str(drone.rigid_body)
    name = drone.name
    if client is None:
        return [CheckRow(name, "rigid body", False, "no NatNet stream", f"'{body}' streamed")], None
    names = client.body_names
    listed = body in names.values() or body in {str(i) for i in names}
    pose = client.latest(body, max_age_s=0.5)
    health = {h.name: h for h in client.health().bodies}
    bh = health.get(body)
    if bh is None and body.isdigit():
        bh = next((h for h in client.health().bodies if h.id == int(body)), None)
    expected = cfg.mocap.expected_rate_hz
    need = (f"'{body}' tracked, >= {MIN_MOCAP_RATE_FRACTION * expected:.0f} Hz, "
            f"latency <= {MAX_MOCAP_LATENCY_MS:g} ms")
    if pose is None or bh is None:
        streamed = ", ".join(sorted(str(n) for n in names.values())) or "none"
        why = (f"not among Motive's rigid bodies ({streamed})" if not listed
               else "listed but no fresh pose (not tracked? out of the cameras' view?)")
        return [CheckRow(name, "rigid body", False, why, need)], None
    latency = bh.latency_ms
    ok = (bh.tracking_valid and pose.tracking_valid and bh.rate_hz >= MIN_MOCAP_RATE_FRACTION * expected
          and (latency is None or latency <= MAX_MOCAP_LATENCY_MS))
    rows = [CheckRow(name, "rigid body", ok,
                     f"'{body}' {'tracked' if bh.tracking_valid else 'NOT tracked'}, {bh.rate_hz:.0f} Hz, "
                     f"latency {'?' if latency is None else f'{latency:.1f}'} ms", need)]
    p = pose.position
    start = drone.start

    def fits(q) -> bool:
        return (abs(q[2] - start[2]) <= FLOOR_TOLERANCE_M
                and math.hypot(q[0] - start[0], q[1] - start[1]) <= START_TOLERANCE_M)

    configured = cfg.mocap.up_axis
    other = "y" if configured == "z" else "z"
    raw = AxisConvention(configured).position_from_world(p)
    alt = AxisConvention(other).position_to_world(raw)
    if fits(p):
        ambiguous = fits(alt) and math.dist(p, alt) > 1e-6
        rows.append(CheckRow(name, "up axis", True,
                             f"{configured} up puts it at {_fmt3(p)}"
                             + (" (either axis would: place it off y = 0 to tell)" if ambiguous else ""),
                             f"mocap.up_axis = {configured!r} matches Motive"))
    elif fits(alt):
        rows.append(CheckRow(name, "up axis", False,
                             f"Motive streams {other.upper()} up: with {configured} up the drone is at "
                             f"{_fmt3(p)}, with {other} up at its start {_fmt3(alt)}",
                             f"Motive's Up Axis = mocap.up_axis ({configured!r})"))
    else:
        rows.append(CheckRow(name, "up axis", False,
                             f"neither axis puts it at its start {_fmt3(start)}: {configured} up gives "
                             f"{_fmt3(p)}, {other} up {_fmt3(alt)}", "the drone at its start"))
    lo, hi = cfg.safety.geofence_lower, cfg.safety.geofence_upper
    # the flight's own allowance (drone_pipeline's health check): a drone on a floor at the fence's
    # lower bound reads a millimetre below it through the mocap noise
    inside = all(lo[i] - GEOFENCE_SLACK_M <= p[i] <= hi[i] + GEOFENCE_SLACK_M for i in range(3))
    rows.append(CheckRow(name, "geofence", inside, f"at {_fmt3(p)}",
                         f"inside {_fmt3(lo)} .. {_fmt3(hi)} (+{GEOFENCE_SLACK_M * 100:.0f} cm)"))
    dz = p[2] - start[2]
    across = math.hypot(p[0] - start[0], p[1] - start[1])
    rows.append(CheckRow(name, "on the floor at its start", fits(p),
                         f"{dz * 100:+.1f} cm above, {across * 100:.1f} cm across from {_fmt3(start)}",
                         f"<= {FLOOR_TOLERANCE_M * 100:.0f} cm above, <= {START_TOLERANCE_M * 100:.0f} cm "
                         "across"))
    yaw = yaw_of_unit(pose.quaternion)
    return rows, yaw


def _radio_rows(name: str, listener: _Listener, cfg: Config,
                window_s: float) -> tuple[list[CheckRow], float | None]:
    link = listener.link
    if listener.error is not None or not link.is_connected:
        return [CheckRow(name, "radio link", False, listener.error or "link lost during the check",
                         "connected")], None
    health = link.health()
    loss, latency = health.packet_loss, health.latency_ms
    rows = [CheckRow(name, "radio link", loss <= MAX_LINK_LOSS and latency <= MAX_LINK_LATENCY_MS,
                     f"{link.uri}: loss {loss * 100:.1f} % over {window_s:g} s, latency {latency:.1f} ms, "
                     f"log {health.log_rate_hz:.0f} Hz",
                     f"loss <= {MAX_LINK_LOSS * 100:.0f} %, latency <= {MAX_LINK_LATENCY_MS:g} ms")]
    version = link.protocol_version
    rows.append(CheckRow(name, "firmware protocol", version is not None and version >= MIN_PROTOCOL_VERSION,
                         "not reported" if version is None else f"CRTP protocol {version}",
                         f">= {MIN_PROTOCOL_VERSION}"))
    att = listener.latest_attitude()
    v = att.battery_voltage if att is not None else None
    rows.append(CheckRow(name, "battery", v is not None and v >= cfg.safety.ready_battery_v,
                         "no telemetry" if v is None else f"{v:.2f} V",
                         f">= {cfg.safety.ready_battery_v:.2f} V (safety.ready_battery_v)"))
    try:
        estimator = int(float(link.get_param("stabilizer.estimator")))
        text = f"{estimator} ({ESTIMATORS.get(estimator, 'not supported')})"
    except (LinkError, KeyError, ValueError) as exc:
        estimator, text = None, f"unreadable: {exc}"
    rows.append(CheckRow(name, "onboard estimator", estimator in ESTIMATORS, text,
                         "stabilizer.estimator 1 or 2"))
    return rows, (att.yaw if att is not None else None)


async def run_checks(cfg: Config, uris: list[str] | None = None, natnet_port: int | None = None, *,
                     window_s: float = WINDOW_S, connect_timeout_s: float = 5.0) -> CheckReport:
    """Connect, listen ``window_s`` [s], judge (module docstring). ``uris`` and ``natnet_port``
    default to the configuration's (a simulated back end passes its own). Never raises for a
    drone or a Motive that does not answer: that is a no-go row."""
    uris = uris or [d.uri for d in cfg.drones]
    m = cfg.mocap
    bodies = [d.rigid_body for d in cfg.drones]
    client: NatNetClient | None = NatNetClient(natnet_client_config(m, natnet_port or m.command_port, bodies),
                                               on_pose=lambda pose: None)  # latest() is all we read
    mocap_error = None
    listeners = [_Listener(uri, connect_timeout_s) for uri in uris]

    async def connect(listener: _Listener) -> None:
        try:
            await asyncio.to_thread(listener.link.connect)
        except (LinkError, OSError) as exc:
            listener.error = str(exc)

    try:
        try:
            await client.connect()  # type: ignore[union-attr]
        except (MocapError, OSError) as exc:
            mocap_error = str(exc)
            with contextlib.suppress(Exception):
                await client.close()  # type: ignore[union-attr]
            client = None
        await asyncio.gather(*(connect(x) for x in listeners))
        for x in listeners:
            if x.error is None:
                x.link.reset_loss_counters()
        await asyncio.sleep(window_s)
        rows = _mocap_rows(cfg, client, mocap_error)
        for drone, listener in zip(cfg.drones, listeners, strict=True):
            radio, onboard_yaw = _radio_rows(drone.name, listener, cfg, window_s)
            pose_rows, mocap_yaw = _pose_rows(cfg, drone, client)
            rows += radio + pose_rows
            if mocap_yaw is not None and onboard_yaw is not None:
                diff = _wrap_deg(math.degrees(mocap_yaw - onboard_yaw))
                rows.append(CheckRow(drone.name, "yaw: mocap vs onboard", abs(diff) <= MAX_YAW_DIFFERENCE_DEG,
                                     f"mocap {math.degrees(mocap_yaw):+.1f}°, onboard "
                                     f"{math.degrees(onboard_yaw):+.1f}°: {diff:+.1f}°",
                                     f"within {MAX_YAW_DIFFERENCE_DEG:g}° (switch the drone on facing +x)"))
            else:
                rows.append(CheckRow(drone.name, "yaw: mocap vs onboard", False,
                                     "no " + ("mocap pose" if mocap_yaw is None else "onboard attitude"),
                                     "both yaws known"))
        protocols = tuple((d.name, x.link.protocol_version if x.error is None else None)
                          for d, x in zip(cfg.drones, listeners, strict=True))
        return CheckReport(tuple(rows), window_s, protocols)
    finally:
        for x in listeners:
            if x.error is None:
                await asyncio.to_thread(x.link.close)
        if client is not None:
            await client.close()


def check_simulated(cfg: Config, *, window_s: float = WINDOW_S, backend_config: Config | None = None,
                    connect_timeout_s: float = 5.0) -> CheckReport:
    """:func:`run_checks` against a simulated back end (the simulated firmwares on UDP and the
    simulated Motive on 127.0.0.1) of ``backend_config`` (default ``cfg``: what the lab should look
    like; its ``[[sim.faults]]`` run from the start: a sagged battery, a silent radio), in its own
    process, as ``sim`` runs it: in this one its threads would share the interpreter lock with the
    check's and the rates and latencies measured would be this interpreter's (seen: 55 Hz instead
    of 120, 290 ms latency spikes)."""
    from groundstation.realtime_service import BackendProcess, free_udp_port

    base, natnet = free_udp_port(len(cfg.drones)), free_udp_port(2)
    backend = BackendProcess(backend_config or cfg, base, natnet)
    try:
        backend.wait_ready()
        backend.start_clock(time.monotonic())
        time.sleep(0.2)  # the firmwares' boot (gyro calibration) before cflib asks for the TOCs
        uris = [f"udp://127.0.0.1:{base + i}" for i in range(len(cfg.drones))]
        return asyncio.run(run_checks(cfg, uris, natnet, window_s=window_s,
                                      connect_timeout_s=connect_timeout_s))
    finally:
        backend.stop()


def run_check_command(config_path: str, *, sim: bool = False, window_s: float = WINDOW_S,
                      json_path: str | None = None) -> int:
    """``groundstation check``: print the table; exit 0 only when every check is go (1 otherwise,
    2 for a configuration that does not load)."""
    import json
    import sys
    from pathlib import Path

    from groundstation.config import ConfigError, load_config

    try:
        cfg = load_config(config_path)
    except ConfigError as exc:
        print(f"groundstation check: {exc}", file=sys.stderr)
        return 2
    if not sim:
        bad = [d.name for d in cfg.drones if d.uri.startswith("sim://")]
        if bad:
            print(f"groundstation check: drones {', '.join(bad)} have sim:// URIs; check the lab's "
                  "radio:// (or udp://) URIs, or pass --sim for a simulated back end", file=sys.stderr)
            return 2
    where = "a simulated back end" if sim else f"Motive at {cfg.mocap.server} and {len(cfg.drones)} drone(s)"
    print(f"groundstation check: connecting to {where}, listening {window_s:g} s (no motor spins) ...")
    if sim:
        report = check_simulated(cfg, window_s=window_s)
    else:
        report = asyncio.run(run_checks(cfg, window_s=window_s))
    print(report.table())
    if json_path:
        from groundstation.sim_command import save_json_output

        data = report.to_dict()
        # the table is out already; a write that fails (a full disk) puts the JSON on stderr instead
        if not save_json_output(lambda: Path(json_path).write_text(json.dumps(data, indent=2)), data,
                                json_path, "--json", "check"):
            return 1
        print(f"wrote {json_path}")
    return 0 if report.go else 1
