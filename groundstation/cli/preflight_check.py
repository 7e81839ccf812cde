"""``groundstation check``: the go/no-go table before a flight, without spinning a motor.

It connects to Motive (NatNet) and to every configured drone (cflib), listens for
``window_s`` (3 s), and judges, per drone:

============================  =====================================================================
radio link                    connected; packet loss over the window (the 100 Hz IMU log block's
                              own counters) <= 5 %; at least one of cflib's pings answered in the
                              window (its latency reads 0 until one is), their latency (95th
                              percentile) <= 25 ms; where the driver reports them (radio, not udp),
                              cflib's link quality >= 90 %, uplink RSSI >= -75 dBm and uplink
                              congestion <= 90 % (:func:`radio_link_judgment`)
firmware protocol             the CRTP protocol version the firmware reports >= 10 (tested with 12,
                              shared/reference/crtp-firmware.md: firmware 2025.12 has 10, 2026.x 12);
                              and whether the TOCs came from the cache
firmware build                ``drones[].firmware`` against the build: the simulated firmware reports
                              its battery compensation (``sim.batComp``); real firmware does not, so
                              the row shows the build's identity (``firmware.revision0/1``,
                              ``modified``) and what to confirm by hand
battery                       >= ``safety.ready_battery_v`` (the state machine's take-off minimum)
onboard estimator             ``stabilizer.estimator`` is 1 (complementary) or 2 (Kalman); with Kalman,
                              the parameters the station sets (``KALMAN_SETUP_PARAMETERS``) are in
                              the firmware's TOC and writable
rigid body                    listed by Motive and streaming: tracked, rate >= 80 % of
                              ``mocap.expected_rate_hz``, latency <= 20 ms
up axis                       the configured ``mocap.up_axis`` puts the drone at its start and the
                              other one does not; where both do (a start on y = 0: the conversion
                              is a rotation about x), the drone's tilt must tell them apart, else
                              no-go (:func:`up_axis_judgment`)
yaw: mocap vs onboard         the mocap yaw and the onboard estimator's yaw within 15°: the
                              onboard yaw starts at 0 where the drone was switched on, so a drone
                              switched on facing away from the room's +x flies tilted wrongly
geofence                      the mocap position inside ``safety.geofence_lower/upper``
on the floor at its start     within 10 cm of ``start`` in height and 30 cm across (the take-off
                              reference begins at ``start``)
============================  =====================================================================

and for Motive: the NatNet stream (server, version, frames; no-go for a version the client cannot
decode) and the clock sync (the echo round trip <= 10 ms, so that pose latencies and times are on
the station's clock); and per Crazyradio (``radio 0``, or a drone's own radio) its load: the
configured budget (groundstation/station/radio_budget.py: packets/s of its capacity, utilisation,
the model's loss, round trip and setpoint rate; no-go over its capacity, which a parsed configuration
never is), and what its links measured in the window (the worst loss and ping latency of its drones;
over radio, cflib's packets per second).

A drone that answers nothing is a no-go after ``connect_timeout_s``; one that answered has the whole
``[radio] connect_timeout_s`` to complete its connect (``LinkConfig.first_answer_timeout_s``): a busy
machine slows a connect, it does not silence it, so a short timeout for the dead links of a test does
not fail the live ones on a loaded machine.

The judgments are functions of what was measured (``*_judgment``), so that they are tested without
a back end. The result is a :class:`CheckReport`; ``go`` only when every row is go.
``groundstation fly`` runs the same check first (see :mod:`groundstation.cli.sim_command`).
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from groundstation.config.station_config import MOCAP_VERSIONS, Config, DroneConfig, station_link_config
from groundstation.control.math.quaternion import yaw_of_unit
from groundstation.core.geofence_guard import GEOFENCE_SLACK_M
from groundstation.drivers.crazyradio.link import CrazyflieLink, LinkConfig, LinkError
from groundstation.drivers.crazyradio.messages import AttitudeTelemetry, LinkHealth
from groundstation.drivers.crazyradio.radio_capacity import WARN_UTILISATION
from groundstation.drivers.optitrack_natnet.axes import AxisConvention
from groundstation.drivers.optitrack_natnet.client import MocapError, NatNetClient
from groundstation.station.onboard_estimator_setup import SETUP_PARAMETERS
from groundstation.station.radio_budget import MeasuredRadio, RadioBudget, measured_radio, radio_budgets
from groundstation.station.realtime_service import natnet_client_config

WINDOW_S = 3.0
MAX_LINK_LOSS = 0.05
MAX_LINK_LATENCY_MS = 25.0
MIN_LINK_QUALITY = 90.0
"""cflib's link quality [%] is 100 - 10 x the mean retransmissions per packet over the last 100
(``crtp/radio_link_statistics.py``); with the ARC of 3 that cflib sets (Crazyradio firmware >= 0.4,
``drivers/crazyradio.py``) it lies in 70..100. Below 90 the packets need more than one retransmission
on average: a busy channel or a distant drone, and every retransmission delays the setpoints."""
MIN_UPLINK_RSSI_DBM = -75.0
"""About 10 dB above the nRF51's receive sensitivity at 2 Mbps (about -85 dBm): a weaker uplink
has no margin left for a body or a propeller between radio and drone."""
MAX_UPLINK_CONGESTION = 0.9
"""cflib's uplink congestion is the fraction of the radio's uplink packets that carry data (the rest
are empty polls); near 1 the out queue never empties and setpoints wait in it."""
MIN_PROTOCOL_VERSION = 10
ESTIMATORS = {1: "complementary", 2: "Kalman"}
KALMAN_SETUP_PARAMETERS = SETUP_PARAMETERS
"""What the station writes to a Kalman estimator once mocap flows (docs/hardware.md §5.3; cflib's
``utils/reset_estimator.py`` resets it the same way): each must be in the TOC and writable."""
FIRMWARE_BUILD_PARAMETER = "sim.batComp"
"""The simulated firmware's read-only report of its battery compensation; real firmware reports the
Kconfig option nowhere (``CONFIG_ENABLE_THRUST_BAT_COMPENSATED``, the firmware's top-level Kconfig)."""
FIRMWARE_IDENTITY_PARAMETERS = ("firmware.revision0", "firmware.revision1", "firmware.modified")
"""The build's git revision (its first 8 and next 4 hex digits) and local changes
(``src/utils/src/version.vtpl``, ``tools/make/versionTemplate.py``)."""
MIN_MOCAP_RATE_FRACTION = 0.8
MAX_MOCAP_LATENCY_MS = 20.0
MAX_YAW_DIFFERENCE_DEG = 15.0
FLOOR_TOLERANCE_M = 0.10
START_TOLERANCE_M = 0.30
TILT_MATCH_DEG = 5.0
"""A reading of the rigid body's tilt this close to the onboard tilt (level, where the onboard
attitude is unknown) is taken to be the true one (the rigid body created level, docs/hardware.md §4)."""
TILT_DISTINCT_DEG = 15.0
"""The other reading at least this far from it: the two up axes are told apart by the tilt."""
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

    def __init__(self, uri: str, connect_timeout_s: float, link_config: LinkConfig | None = None,
                 first_answer_timeout_s: float | None = None) -> None:
        """``connect_timeout_s`` [s] bounds the whole connect, ``first_answer_timeout_s`` (default:
        the same) the wait for the drone's first answer; ``link_config`` the station's link settings
        (its log blocks) that the two replace."""
        import dataclasses

        self._lock = threading.Lock()
        self.attitude: AttitudeTelemetry | None = None
        self.connect_timeout_s = connect_timeout_s
        self.first_answer_timeout_s = first_answer_timeout_s
        self.link = CrazyflieLink(uri, dataclasses.replace(link_config or LinkConfig(),
                                                           connect_timeout_s=connect_timeout_s,
                                                           first_answer_timeout_s=first_answer_timeout_s),
                                  on_message=self._on_message)
        self.error: str | None = None

    def _on_message(self, msg) -> None:
        if isinstance(msg, AttitudeTelemetry):
            with self._lock:
                self.attitude = msg

    def latest_attitude(self) -> AttitudeTelemetry | None:
        with self._lock:
            return self.attitude

    def connect(self, progress: Callable[[str], None] | None) -> None:
        """Connect, passing ``progress`` (TOC download, parameter values) where the link reports it."""
        connect = self.link.connect
        if progress is not None and "progress" in inspect.signature(connect).parameters:
            connect(progress=progress)  # type: ignore[call-arg]
        else:
            connect()


def _fmt3(p) -> str:
    return "(" + ", ".join(f"{v:.2f}" for v in p) + ")"


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


# ---------------------------------------------------------------------- judgments (no I/O)

@dataclass(frozen=True)
class Judgment:
    """A row's verdict before it has a subject: go, what was measured, what go needs."""

    go: bool
    value: str
    need: str

    def row(self, subject: str, item: str) -> CheckRow:
        return CheckRow(subject, item, self.go, self.value, self.need)


def _fits_start(q: Sequence[float], start: Sequence[float]) -> bool:
    """On the floor at ``start``: the row "on the floor at its start"'s tolerances [m]."""
    return (abs(q[2] - start[2]) <= FLOOR_TOLERANCE_M
            and math.hypot(q[0] - start[0], q[1] - start[1]) <= START_TOLERANCE_M)


def tilt_deg(q_wxyz: Sequence[float]) -> float:
    """The angle [°] between a unit quaternion's body z axis and the world's z (0 = level)."""
    _, x, y, _ = q_wxyz
    return math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y)))))


def up_axis_judgment(configured: str, position: Sequence[float], quaternion: Sequence[float],
                     start: Sequence[float], onboard_tilt: float | None = None) -> Judgment:
    """Does Motive stream the configured up axis? ``position`` [m] and ``quaternion`` (w, x, y, z)
    are the pose as the station read it (world frame, through ``configured``); ``start`` the
    drone's configured start; ``onboard_tilt`` [°] the onboard estimator's tilt (None: unknown,
    taken as level, as a drone standing on the floor is).

    The same stream is read through the other axis too. Y up to Z up is the rotation of +90° about x
    (``drivers/optitrack_natnet/axes.py``): x is kept, and a pose read through the wrong axis has
    its height on y and its y on z: Motive Y up read as Z up puts the drone at (x, h, -y), Motive Z up
    read as Y up at (x, -h, y). Both readings put a drone at its start when the start is on the floor
    at y = 0 (within the floor tolerance); x = 0 alone does not (x is kept). The orientation: a
    rotation about x reads the same through both; one about y (the drone pitched by θ) reads as a
    level drone yawed by ±θ, and a level drone yawed by ψ reads as one pitched by ±ψ with yaw 0,
    so a level drone facing +x (the identity) reads the identity through both. The readings'
    tilts differ by the drone's pitch or yaw: where one matches the onboard tilt (within
    ``TILT_MATCH_DEG``) and the other is ``TILT_DISTINCT_DEG`` off, the tilt tells. Otherwise an
    ambiguous up axis is a no-go: the first move would fly the wrong way."""
    other = "y" if configured == "z" else "z"
    raw_p = AxisConvention(configured).position_from_world(tuple(position))
    raw_q = AxisConvention(configured).quaternion_from_world(tuple(quaternion))
    alt = AxisConvention(other).position_to_world(raw_p)
    alt_q = AxisConvention(other).quaternion_to_world(raw_q)
    need = f"mocap.up_axis = {configured!r} matches Motive's Up Axis"
    fits, fits_alt = _fits_start(position, start), _fits_start(alt, start)
    if fits and not fits_alt:
        return Judgment(True, f"{configured} up puts it at {_fmt3(position)}", need)
    if fits_alt and not fits:
        return Judgment(False, f"Motive streams {other.upper()} up: with {configured} up the drone is at "
                               f"{_fmt3(position)}, with {other} up at its start {_fmt3(alt)}",
                        f"Motive's Up Axis = mocap.up_axis ({configured!r})")
    if not fits:
        return Judgment(False, f"neither axis puts it at its start {_fmt3(start)}: {configured} up gives "
                               f"{_fmt3(position)}, {other} up {_fmt3(alt)}", "the drone at its start")
    ref = 0.0 if onboard_tilt is None else onboard_tilt
    off, off_alt = abs(tilt_deg(quaternion) - ref), abs(tilt_deg(alt_q) - ref)
    against = "level" if onboard_tilt is None else f"the onboard {onboard_tilt:.0f}°"
    if off <= TILT_MATCH_DEG and off_alt >= TILT_DISTINCT_DEG:
        return Judgment(True, f"{configured} up puts it at {_fmt3(position)}; {other} up would too, but "
                              f"reads it tilted {tilt_deg(alt_q):.0f}° ({against})", need)
    if off_alt <= TILT_MATCH_DEG and off >= TILT_DISTINCT_DEG:
        return Judgment(False, f"Motive streams {other.upper()} up: either axis puts it at its start, "
                               f"but {configured} up reads it tilted {tilt_deg(quaternion):.0f}° ({against})",
                        f"Motive's Up Axis = mocap.up_axis ({configured!r})")
    return Judgment(False, f"ambiguous: {configured} up puts it at {_fmt3(position)}, {other} up at "
                           f"{_fmt3(alt)}, both at its start, and it reads tilted alike",
                    f"move the drone and its start more than {FLOOR_TOLERANCE_M * 100:.0f} cm off y = 0 "
                    f"(or pitch it {TILT_DISTINCT_DEG:.0f}°) so that the two up axes differ")


def radio_link_judgment(health: LinkHealth, window_s: float) -> Judgment:
    """The radio link row from the link's :class:`~groundstation.drivers.crazyradio.messages.LinkHealth` over
    the
    window. No ping answered is a no-go whatever else the link shows: cflib's latency reads 0 until
    the first answer. Link quality, RSSI and congestion are judged where the driver reports them
    (cflib's radio driver; its UDP driver reports none)."""
    uri = str(health.uri)
    scheme = uri.split(":", 1)[0] if ":" in uri else "this link"
    loss, latency = float(health.packet_loss), float(health.latency_ms)
    sent, answered = health.pings_sent, health.pings_answered
    no_answer = answered == 0
    parts = [f"{uri}: loss {loss * 100:.1f} % over {window_s:g} s"]
    problems: list[str] = []
    if no_answer:
        problems.append(f"no ping answered in the window ({sent} sent)")
    else:
        parts.append(f"latency {latency:.1f} ms ({answered}/{sent} pings answered)")
    if loss > MAX_LINK_LOSS:
        problems.append(f"loss {loss * 100:.1f} %")
    if not no_answer and latency > MAX_LINK_LATENCY_MS:
        problems.append(f"latency {latency:.1f} ms")
    stats = (("link quality", health.link_quality, "{:.0f} %",
              lambda v: v >= MIN_LINK_QUALITY),
             ("RSSI", health.uplink_rssi_dbm, "{:.0f} dBm",
              lambda v: v >= MIN_UPLINK_RSSI_DBM),
             ("congestion", health.uplink_congestion, "{:.2f}",
              lambda v: v <= MAX_UPLINK_CONGESTION))
    missing = [label for label, v, _, _ in stats if v is None]
    for label, v, fmt, ok in stats:
        if v is not None:
            parts.append(f"{label} {fmt.format(v)}")
            if not ok(float(v)):
                problems.append(f"{label} {fmt.format(v)}")
    if missing:
        parts.append(f"{', '.join(missing)} not reported over {scheme}")
    parts.append(f"log {float(health.log_rate_hz):.0f} Hz")
    value = ", ".join(parts)
    if problems:
        value = "; ".join(problems) + " | " + value
    need = (f"a ping answered, loss <= {MAX_LINK_LOSS * 100:.0f} %, latency <= {MAX_LINK_LATENCY_MS:g} ms; "
            f"radio: quality >= {MIN_LINK_QUALITY:.0f} %, RSSI >= {MIN_UPLINK_RSSI_DBM:.0f} dBm, "
            f"congestion <= {MAX_UPLINK_CONGESTION:g}")
    return Judgment(not problems, value, need)


def firmware_build_judgment(declared: str, battery_compensated: bool | None,
                            identity: dict[str, int | None]) -> Judgment:
    """``drones[].firmware`` (``declared``) against the build. ``battery_compensated`` is what the
    firmware reports (only the simulator's ``sim.batComp``; None where it reports nothing);
    ``identity`` the ``firmware.*`` parameters (None where absent)."""
    r0, r1, modified = (identity.get(k) for k in FIRMWARE_IDENTITY_PARAMETERS)
    if r0 is None or r1 is None:
        ident = "revision not reported"
    elif r0 == 0 and r1 == 0:
        ident = "revision 0 (built without git information)"
    else:
        ident = f"revision {r0:08x}{r1:04x}"
    if modified:
        ident += ", with local changes"
    if battery_compensated is not None:
        build = "release" if battery_compensated else "uncompensated"
        what = "battery-compensated thrust" if battery_compensated else "raw PWM thrust"
        return Judgment(build == declared, f"{FIRMWARE_BUILD_PARAMETER} = {int(battery_compensated)}: {what} "
                                           f"({build!r}); {ident}",
                        f"drones[].firmware ({declared!r}) = the build the drone runs")
    flag = "y" if declared == "release" else "n"
    return Judgment(True, f"{ident}; the build does not report its thrust compensation",
                    f"confirm by hand that this build has CONFIG_ENABLE_THRUST_BAT_COMPENSATED = {flag} "
                    f"(drones[].firmware = {declared!r}; docs/hardware.md §5.2)")


def onboard_estimator_judgment(estimator: int | None, text: str,
                               access: Callable[[str], str]) -> Judgment:
    """``stabilizer.estimator`` (None: unreadable, ``text`` says why); with Kalman, ``access(name)``
    ("rw", "ro" or "missing") of each of :data:`KALMAN_SETUP_PARAMETERS`."""
    need = "stabilizer.estimator 1 or 2; with 2, " + ", ".join(KALMAN_SETUP_PARAMETERS) + " writable"
    if estimator not in ESTIMATORS:
        return Judgment(False, text, need)
    if estimator != 2:
        return Judgment(True, text, need)
    found = {name: access(name) for name in KALMAN_SETUP_PARAMETERS}
    bad = [f"{name} {'is read-only' if how == 'ro' else 'is not in the TOC'}"
           for name, how in found.items() if how != "rw"]
    if bad:
        return Judgment(False, f"{text}, but {'; '.join(bad)} (the station sets it for the Kalman "
                               "estimator)", need)
    return Judgment(True, f"{text}; {', '.join(KALMAN_SETUP_PARAMETERS)} writable", need)


def natnet_stream_judgment(health: Any, server: str) -> Judgment:
    """The NatNet stream row from the client's health: no-go without frames, or when Motive streams
    a version the client cannot decode (``unsupported_version``)."""
    version = str(health.stream_version) if health.stream_version else "?"
    app = health.server.app_name if health.server else "?"
    unsupported = getattr(health, "unsupported_version", None)
    decoded = f"{MOCAP_VERSIONS[0]}-{MOCAP_VERSIONS[-1]}"
    if unsupported:
        return Judgment(False, f"Motive streams NatNet {unsupported}; this station decodes {decoded}",
                        f"set mocap.version (one of {', '.join(MOCAP_VERSIONS)}; Motive switches it in "
                        "unicast only) or Motive's streaming version (docs/hardware.md §3.5)")
    return Judgment(health.frames > 0, f"{app} at {server}, NatNet {version}, {health.frames} frames, "
                                       f"{health.malformed} malformed", "frames arriving")


# ---------------------------------------------------------------------- rows from the live links

def _mocap_rows(cfg: Config, client: NatNetClient | None, mocap_error: str | None) -> list[CheckRow]:
    if client is None:
        return [CheckRow(MOCAP, "NatNet stream", False, mocap_error or "not connected",
                         f"Motive streaming to {cfg.mocap.server}")]
    h = client.health()
    rows = [natnet_stream_judgment(h, cfg.mocap.server).row(MOCAP, "NatNet stream")]
    rtt = h.clock_round_trip_s
    rows.append(CheckRow(MOCAP, "clock sync", rtt is not None and rtt * 1e3 <= MAX_CLOCK_ROUND_TRIP_MS,
                         "no echo answered" if rtt is None else
                         f"echo round trip {rtt * 1e3:.2f} ms, offset {h.clock_offset_s:.3f} s",
                         f"round trip <= {MAX_CLOCK_ROUND_TRIP_MS:g} ms"))
    return rows


def _onboard_tilt_deg(att: AttitudeTelemetry | None) -> float | None:
    if att is None:
        return None
    return math.degrees(math.acos(max(-1.0, min(1.0, math.cos(att.roll) * math.cos(att.pitch)))))


def _pose_rows(cfg: Config, drone: DroneConfig, client: NatNetClient | None,
               attitude: AttitudeTelemetry | None = None) -> tuple[list[CheckRow], float | None]:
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
    rows.append(up_axis_judgment(cfg.mocap.up_axis, p, pose.quaternion, start,
                                 _onboard_tilt_deg(attitude)).row(name, "up axis"))
    lo, hi = cfg.safety.geofence_lower, cfg.safety.geofence_upper
    # the flight's own allowance (drone_pipeline's health check): a drone on a floor at the fence's
    # lower bound reads a millimetre below it through the mocap noise
    inside = all(lo[i] - GEOFENCE_SLACK_M <= p[i] <= hi[i] + GEOFENCE_SLACK_M for i in range(3))
    rows.append(CheckRow(name, "geofence", inside, f"at {_fmt3(p)}",
                         f"inside {_fmt3(lo)} .. {_fmt3(hi)} (+{GEOFENCE_SLACK_M * 100:.0f} cm)"))
    dz = p[2] - start[2]
    across = math.hypot(p[0] - start[0], p[1] - start[1])
    rows.append(CheckRow(name, "on the floor at its start", _fits_start(p, start),
                         f"{dz * 100:+.1f} cm above, {across * 100:.1f} cm across from {_fmt3(start)}",
                         f"<= {FLOOR_TOLERANCE_M * 100:.0f} cm above, <= {START_TOLERANCE_M * 100:.0f} cm "
                         "across"))
    yaw = yaw_of_unit(pose.quaternion)
    return rows, yaw


def _param_int(link: CrazyflieLink, name: str) -> int | None:
    """An integer parameter's value, None where the firmware does not have it (the check asks for
    some that only the simulator or only real firmware has)."""
    try:
        if link.param_access(name) == "missing":
            return None
        return int(float(link.get_param(name)))
    except (LinkError, KeyError, ValueError):
        return None


def _param_access(link: CrazyflieLink, name: str) -> str:
    """"rw", "ro" or "missing" (:meth:`CrazyflieLink.param_access`); "missing" on a link lost."""
    try:
        return link.param_access(name)
    except LinkError:
        return "missing"


def _radio_rows(drone: DroneConfig, listener: _Listener, cfg: Config,
                window_s: float) -> tuple[list[CheckRow], AttitudeTelemetry | None]:
    name = drone.name
    link = listener.link
    if listener.error is not None or not link.is_connected:
        first = listener.first_answer_timeout_s
        within = (f"an answer within {first:g} s, connected within {listener.connect_timeout_s:g} s"
                  if first is not None and first < listener.connect_timeout_s
                  else f"connected within {listener.connect_timeout_s:g} s")
        return [CheckRow(name, "radio link", False, listener.error or "link lost during the check",
                         f"{within} ([radio] connect_timeout_s; an uncached first connect over radio "
                         "takes up to about 30 s)")], None
    rows = [radio_link_judgment(link.health(), window_s).row(name, "radio link")]
    version = link.protocol_version
    cached = link.toc_cached
    toc = ("" if cached is None else "; TOCs from the cache" if cached
           else "; TOCs downloaded (cached for the next connect)")
    rows.append(CheckRow(name, "firmware protocol", version is not None and version >= MIN_PROTOCOL_VERSION,
                         ("not reported" if version is None else f"CRTP protocol {version}") + toc,
                         f">= {MIN_PROTOCOL_VERSION}"))
    compensated = _param_int(link, FIRMWARE_BUILD_PARAMETER)
    identity = {k: _param_int(link, k) for k in FIRMWARE_IDENTITY_PARAMETERS}
    rows.append(firmware_build_judgment(drone.firmware, None if compensated is None else bool(compensated),
                                        identity).row(name, "firmware build"))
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
    rows.append(onboard_estimator_judgment(estimator, text, lambda n: _param_access(link, n))
                .row(name, "onboard estimator"))
    return rows, att


def _simulated_radio_text(report: dict) -> str:
    """The simulated shared radio's own counters (drivers/crazyradio/sim/shared_radio.py ``report``)."""
    drones = report.get("drones") or {}
    rates = [d.get("setpoint_hz") for d in drones.values() if d.get("setpoint_hz") is not None]
    wait = report.get("uplink_wait") or {}
    parts = [f"simulated radio: busy {100 * float(report.get('busy', 0.0)):.0f} %",
             f"{float(report.get('transactions_per_s', 0.0)):.0f} transactions/s",
             f"uplink loss {100 * float(report.get('uplink_loss', 0.0)):.1f} %",
             f"downlink loss {100 * float(report.get('downlink_loss', 0.0)):.1f} %"]
    if wait:
        parts.append(f"wait {float(wait.get('mean_ms', 0.0)):.1f} ms mean")
    if rates and max(rates) > 0:         # a check sends no setpoints: nothing to say then
        parts.append(f"setpoints {min(rates):.0f} Hz at the least")
    return ", ".join(parts)


def radio_load_judgment(budget: RadioBudget, measured: MeasuredRadio,
                        simulated: dict | None = None) -> Judgment:
    """A Crazyradio's row: the configured budget (no-go over its capacity), what its links measured
    (reported, judged per drone in its "radio link" row) and, against a simulated back end, the
    simulated shared radio's own counters (``simulated``: its report)."""
    parts = [budget.load.describe()]
    if budget.status == "crowded":
        parts[0] += " (crowded)"
    got = []
    if measured.packets_per_s is not None:
        got.append(f"{measured.packets_per_s:.0f} pk/s (cflib)")
    if measured.loss is not None:
        got.append(f"loss {100 * measured.loss:.1f} %")
    if measured.latency_ms is not None:
        got.append(f"ping {measured.latency_ms:.1f} ms")
    if got:
        parts.append("measured: " + ", ".join(got) + (" (worst drone)" if len(budget.drones) > 1 else ""))
    if simulated:
        try:
            parts.append(_simulated_radio_text(simulated))
        except (TypeError, ValueError, AttributeError):   # a report of another shape: said, not fatal
            parts.append("simulated radio: its counters could not be read")
    return Judgment(budget.status != "over", "; ".join(parts),
                    f"<= {budget.load.capacity_pps:.0f} pk/s ({budget.load.profile.name}); "
                    f"crowded from {100 * WARN_UTILISATION:.0f} %")


def _radio_load_rows(cfg: Config, listeners: Sequence[_Listener],
                     simulated: dict | None = None) -> list[CheckRow]:
    by_name = dict(zip((d.name for d in cfg.drones), listeners, strict=True))
    rows = []
    for budget in radio_budgets(cfg):
        live = [by_name[n].link for n in budget.drones
                if by_name[n].error is None and by_name[n].link.is_connected]
        measured = measured_radio([link.health() for link in live], [link.uplink_rate_pps for link in live])
        sim = (simulated or {}).get(str(budget.key)) if budget.key is not None else None
        rows.append(radio_load_judgment(budget, measured, sim).row(budget.label, "radio load"))
    return rows


async def run_checks(cfg: Config, uris: list[str] | None = None, natnet_port: int | None = None, *,
                     window_s: float = WINDOW_S, connect_timeout_s: float | None = None,
                     progress: Callable[[str], None] | None = None,
                     simulated_radios: Callable[[], dict] | None = None) -> CheckReport:
    """Connect, listen ``window_s`` [s], judge (module docstring). ``uris`` and ``natnet_port``
    default to the configuration's (a simulated back end passes its own). ``connect_timeout_s`` [s]
    (default ``[radio] connect_timeout_s``) is how long a drone may stay silent before it is a
    no-go; one that answered has at least ``[radio] connect_timeout_s`` to complete its connect.
    ``progress`` gets the links' connect progress lines (from cflib's threads);
    ``simulated_radios`` the simulated back end's shared-radio counters by radio key, asked for
    after the window. Never raises for a drone or a Motive that does not answer: that is a no-go
    row."""
    uris = uris or [d.uri for d in cfg.drones]
    first_answer = cfg.radio.connect_timeout_s if connect_timeout_s is None else connect_timeout_s
    timeout = max(first_answer, cfg.radio.connect_timeout_s)
    m = cfg.mocap
    bodies = [d.rigid_body for d in cfg.drones]
    client: NatNetClient | None = NatNetClient(natnet_client_config(m, natnet_port or m.command_port, bodies),
                                               on_pose=lambda pose: None)  # latest() is all we read
    mocap_error = None
    link_config = station_link_config(cfg)
    listeners = [_Listener(uri, timeout, link_config, first_answer) for uri in uris]

    async def connect(listener: _Listener) -> None:
        try:
            await asyncio.to_thread(listener.connect, progress)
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
            radio, attitude = _radio_rows(drone, listener, cfg, window_s)
            pose_rows, mocap_yaw = _pose_rows(cfg, drone, client, attitude)
            rows += radio + pose_rows
            onboard_yaw = attitude.yaw if attitude is not None else None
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
        simulated = None
        if simulated_radios is not None:
            try:
                simulated = await asyncio.to_thread(simulated_radios)
            except Exception as exc:       # the counters are a report: the check goes on without them
                simulated = None
                if progress is not None:
                    progress(f"the simulated radios' counters: {exc}")
        rows += _radio_load_rows(cfg, listeners, simulated)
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
                    connect_timeout_s: float | None = None,
                    progress: Callable[[str], None] | None = None) -> CheckReport:
    """:func:`run_checks` against a simulated back end (the simulated firmwares on UDP and the
    simulated Motive on 127.0.0.1) of ``backend_config`` (default ``cfg``: what the lab should look
    like; its ``[[sim.faults]]`` run from the start: a sagged battery, a silent radio), in its own
    process, as ``sim`` runs it: in this one its threads would share the interpreter lock with the
    check's and the rates and latencies measured would be this interpreter's (seen: 55 Hz instead
    of 120, 290 ms latency spikes). The check reaches the simulated Motive by unicast on 127.0.0.1
    whatever ``cfg``'s ``[mocap]`` names (``check --sim`` of a lab file rehearses the lab)."""
    import dataclasses

    from groundstation.station.sim_backend import BackendProcess, free_udp_port

    base, natnet = free_udp_port(len(cfg.drones)), free_udp_port(2)
    backend = BackendProcess(backend_config or cfg, base, natnet)
    # the station's side talks to the simulated Motive where it is (a lab file's [mocap] names the
    # lab's Motive PC and multicast interface), as ``sim`` does; the rest of [mocap] is kept
    cfg = dataclasses.replace(cfg, mocap=dataclasses.replace(cfg.mocap, server="127.0.0.1",
                                                             interface="127.0.0.1", multicast=False))
    try:
        backend.wait_ready()
        backend.start_clock(time.monotonic())
        time.sleep(0.2)  # the firmwares' boot (gyro calibration) before cflib asks for the TOCs
        uris = [f"udp://127.0.0.1:{base + i}" for i in range(len(cfg.drones))]
        return asyncio.run(run_checks(cfg, uris, natnet, window_s=window_s,
                                      connect_timeout_s=connect_timeout_s, progress=progress,
                                      simulated_radios=lambda: _ask_radios(backend)))
    finally:
        backend.stop()


def _ask_radios(backend, timeout_s: float = 2.0) -> dict:
    """The simulated back end's shared-radio counters now (``BackendProcess.ask_radios``), waited
    for at most ``timeout_s`` [s]; {} when it has none or does not answer."""
    ask = getattr(backend, "ask_radios", None)
    if ask is None:
        return {}
    backend.radios = {}
    ask()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if backend.check() is not None:
            return {}
        if backend.radios:
            return dict(backend.radios)
        time.sleep(0.02)
    return {}


def run_check_command(config_path: str, *, sim: bool = False, window_s: float = WINDOW_S,
                      json_path: str | None = None) -> int:
    """``groundstation check``: print the table; exit 0 only when every check is go (1 otherwise,
    2 for a configuration that does not load)."""
    import json
    import sys
    from pathlib import Path

    from groundstation.config.station_config import ConfigError, load_config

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
    print(f"  a drone's first connect downloads its TOCs (up to [radio] connect_timeout_s = "
          f"{cfg.radio.connect_timeout_s:g} s over radio) and caches them for the next", flush=True)

    def progress(line: str) -> None:
        print(f"  {line}", flush=True)
    if sim:
        report = check_simulated(cfg, window_s=window_s, progress=progress)
    else:
        report = asyncio.run(run_checks(cfg, window_s=window_s, progress=progress))
    print(report.table())
    if json_path:
        from groundstation.cli.console_output import save_json_output

        data = report.to_dict()
        # the table is out already; a write that fails (a full disk) puts the JSON on stderr instead
        if not save_json_output(lambda: Path(json_path).write_text(json.dumps(data, indent=2)), data,
                                json_path, "--json", "check"):
            return 1
        print(f"wrote {json_path}")
    return 0 if report.go else 1
