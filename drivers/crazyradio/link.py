"""A Crazyflie link through stock cflib, for ``radio://`` and ``udp://`` URIs alike.

Threads. cflib blocks (``send_packet`` up to 2 s on a radio) and calls back from its own threads,
so each link owns one thread that creates the ``Crazyflie`` object, opens the link, and then sends:
the newest setpoint and the newest external pose from one-slot mailboxes (a setpoint that is
superseded before it is sent is dropped and counted, never queued), and commands (stop,
notify-stop, emergency stop) from a small queue that goes first. Telemetry arrives on cflib's
threads and is handed to ``on_message`` as typed SI messages (:mod:`drivers.crazyradio.messages`);
the asyncio adapter (:mod:`drivers.crazyradio.async_link`) forwards them thread-safely. The
link's watchdog (link lost and restored, health) runs on a thread of its own: a link thread stuck in
cflib must not silence it (cflib's UDP driver reports a send error from inside ``send_packet``,
holding cflib's send lock, and its ``disconnected`` callbacks then join the ping thread, which waits
for that lock: the link thread never returns, and a watchdog on it would never say "link_lost").

Connect. cflib's ``open_link`` never times out by itself (and over UDP never resends), so
:meth:`CrazyflieLink.connect` waits for "fully connected" (TOCs and parameter values) at most
``connect_timeout_s`` and fails with a message that says what to check. TOCs are cached on disk
(keyed by CRC), so a second connect skips the TOC download.

Health. Packet loss is measured on the 100 Hz IMU block from the Crazyflie's own timestamps
(expected samples versus received ones), which works the same over radio and UDP; latency is
cflib's ping (95th percentile); "link_lost" fires when nothing at all arrived for
``link_lost_timeout_s``, or when cflib reports the link lost (it then has closed it), and
:meth:`CrazyflieLink.reconnect` opens the link again. "link_restored" fires only when packets flow
again after a silence: received after the loss, over at least :data:`RESTORE_SPAN_S` (a backlog
handed over at once shows the link was up, not that it is), and never after cflib closed the link
(nothing arrives on a closed link until a reconnect).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers.crazyradio.messages import (
    G_TO_MPS2,
    AttitudeTelemetry,
    ConsoleText,
    ExternalPose,
    ImuTelemetry,
    LinkEvent,
    LinkHealth,
    MotorTelemetry,
    RpytSetpoint,
    SetpointError,
    TelemetryMessage,
)

log = logging.getLogger(__name__)


class _NoTracebackInCflibWarnings(logging.Filter):
    """cflib logs a link error with the driver's whole traceback in the message (a simulator that
    stopped: ECONNREFUSED; a radio unplugged): keep the lines before the traceback. The link reports
    the loss itself (a ``link_lost`` event), and a user is never shown a traceback."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno >= logging.WARNING and not record.exc_info:
            try:
                text = record.getMessage()
            except Exception:  # a record cflib formatted wrongly: leave it to the handler
                return True
            if "Traceback (most recent call last)" in text:
                head, _, tail = text.partition("Traceback (most recent call last)")
                last = tail.rstrip().splitlines()[-1] if tail.strip() else ""
                record.msg = " ".join(line.strip() for line in head.splitlines() if line.strip())
                if last.startswith("]"):      # cflib's "...] in state [N]" closes the message
                    record.msg += last
                record.args = ()
        return True


logging.getLogger("cflib.crazyflie").addFilter(_NoTracebackInCflibWarnings())

_DRIVERS_LOCK = threading.Lock()
_DRIVERS_READY = False
RESTORE_SPAN_S = 0.1
"""After a silence, packets must keep arriving over this long [s] before the link counts as back:
ten 100 Hz IMU samples, while a backlog cflib hands over at once spans a few milliseconds."""


class LinkError(RuntimeError):
    """The link could not be opened or used; the message says what to check."""


class ConnectTimeoutError(LinkError):
    """Nothing (or not enough) answered within the connect timeout."""


def default_cache_dir() -> Path:
    """Where TOCs are cached: ``$XDG_CACHE_HOME/crazyflie-groundstation/toc``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "crazyflie-groundstation" / "toc"


@dataclass(frozen=True)
class LinkConfig:
    """Settings of one link."""

    connect_timeout_s: float = 5.0
    link_lost_timeout_s: float = 0.5
    """Nothing received for this long -> a ``link_lost`` event."""
    cache_dir: str | None = None
    """TOC cache directory (default :func:`default_cache_dir`); ``""`` disables the cache."""
    imu_period_ms: int = 10
    attitude_period_ms: int = 10
    motor_period_ms: int = 100
    health_period_s: float = 1.0
    auto_reconnect: bool = False
    """Reopen the link by itself after a ``link_lost`` event."""

    def __post_init__(self) -> None:
        for name in ("connect_timeout_s", "link_lost_timeout_s", "health_period_s"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"LinkConfig.{name} must be a positive number of seconds, got {v!r}")
        for name in ("imu_period_ms", "attitude_period_ms", "motor_period_ms"):
            v = getattr(self, name)
            # cflib sends the period in 10 ms units, 1..254 (reference §4).
            if not isinstance(v, int) or v % 10 != 0 or not 10 <= v <= 2540:
                raise ValueError(f"LinkConfig.{name} must be a multiple of 10 ms in 10..2540, got {v!r}")


class OneSlotMailbox:
    """Holds only the newest item: ``put`` replaces, ``take`` empties. Thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._item: Any = None
        self.superseded = 0

    def put(self, item: Any) -> None:
        with self._lock:
            if self._item is not None:
                self.superseded += 1
            self._item = item

    def take(self) -> Any:
        with self._lock:
            item, self._item = self._item, None
            return item

    def clear(self) -> None:
        with self._lock:
            self._item = None


# Log blocks: (name, period attribute, variables with their log types). Each within 26 bytes.
IMU_BLOCK = ("imu", "imu_period_ms", [("gyro.x", "float"), ("gyro.y", "float"), ("gyro.z", "float"),
                                      ("acc.x", "float"), ("acc.y", "float"), ("acc.z", "float")])
ATTITUDE_BLOCK = ("attitude", "attitude_period_ms", [
    ("stabilizer.roll", "float"), ("stabilizer.pitch", "float"), ("stabilizer.yaw", "float"),
    ("stabilizer.thrust", "float"), ("pm.vbat", "float"), ("supervisor.info", "uint16_t")])
MOTOR_BLOCK = ("motors", "motor_period_ms", [
    ("motor.m1", "uint16_t"), ("motor.m2", "uint16_t"), ("motor.m3", "uint16_t"),
    ("motor.m4", "uint16_t"), ("baro.asl", "float"), ("pm.state", "int8_t")])


class CrazyflieLink:
    """One Crazyflie over cflib, on its own thread."""

    def __init__(self, uri: str, config: LinkConfig | None = None,
                 on_message: Callable[[TelemetryMessage], None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not isinstance(uri, str) or not uri.startswith(("radio://", "udp://", "usb://", "debug://")):
            raise LinkError(f"unsupported Crazyflie URI {uri!r}; expected radio://0/80/2M/E7E7E7E7E7 "
                            "or udp://127.0.0.1:19850")
        self.uri = uri
        self.config = config or LinkConfig()
        self.on_message = on_message or (lambda msg: None)
        self.clock = clock
        self._setpoints = OneSlotMailbox()
        self._poses = OneSlotMailbox()
        self._commands: queue.Queue[Callable[[Any], None]] = queue.Queue(maxsize=32)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._connect_done = threading.Event()
        self._connect_error: LinkError | None = None
        self._thread: threading.Thread | None = None
        self._cf: Any = None
        self._lock = threading.Lock()
        self._last_rx = 0.0
        self._lost = False
        self._lost_at = 0.0
        self._closed_by_cflib = False
        """cflib reported the link lost and closed it: only a reconnect brings it back."""
        self._first_rx_after_loss: float | None = None
        self._state_lock = threading.Lock()   # lost/restored from the watchdog and cflib's threads
        self._generation = 0
        """Counts connections: a watchdog ends when a newer connection replaced its own."""
        self.setpoints_sent = 0
        self.poses_sent = 0
        self.latency_ms = 0.0
        self._imu_times: deque[tuple[float, float]] = deque()  # (receive time, cf time) window
        self._imu_expected = 0
        self._imu_received = 0
        self._last_imu_cf_ms: int | None = None
        self._health_due = 0.0

    # ------------------------------------------------------------------ lifecycle

    def connect(self) -> None:
        """Open the link and start telemetry; blocks at most ``connect_timeout_s``."""
        if self._thread is not None and self._thread.is_alive():
            raise LinkError(f"{self.uri}: already connected")
        self._generation += 1
        self._stop.clear()
        self._connected.clear()
        self._connect_done.clear()
        self._connect_error = None
        self._thread = threading.Thread(target=self._run, name=f"cflib-link {self.uri}", daemon=True)
        self._thread.start()
        # The link thread gives up after connect_timeout_s itself; the margin covers its clean-up.
        if not self._connect_done.wait(self.config.connect_timeout_s + 2.0):
            self._stop.set()
            self._wake.set()
            raise ConnectTimeoutError(self._timeout_message())
        if self._connect_error is not None:
            self._thread.join(2.0)
            raise self._connect_error

    def _timeout_message(self) -> str:
        return (f"{self.uri}: no complete answer within {self.config.connect_timeout_s:g} s (is the "
                "Crazyflie switched on and in range, on this channel and address, or is "
                "`groundstation serve-sim` running?)")

    def close(self) -> None:
        """Stop sending, close the link (cflib sends a zero setpoint on close) and end the thread.
        Bounded: 5 s for a live link to close, 1 s for a lost one (nobody hears the zero setpoint,
        and its thread may be stuck in cflib for good: it is a daemon, left behind)."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(1.0 if self._lost else 5.0)
            if self._thread.is_alive():
                log.warning("%s: the link thread did not end (stuck in cflib); left behind", self.uri)
        self._thread = None

    def reconnect(self) -> None:
        """Close and open the link again (the drone keeps its boot state)."""
        self.close()
        self.connect()
        self._emit(LinkEvent(self.uri, self.clock(), "reconnected"))

    @property
    def protocol_version(self) -> int | None:
        """The CRTP protocol version the firmware reported while connecting (cflib's platform
        service asks for it), or None before that or if it did not answer."""
        cf = self._cf
        if cf is None or not self._connected.is_set():
            return None
        try:
            version = int(cf.platform.get_protocol_version())
        except (AttributeError, TypeError, ValueError):
            return None
        return version if version >= 0 else None

    @property
    def is_connected(self) -> bool:
        return self._connected.is_set() and not self._lost

    def __enter__(self) -> CrazyflieLink:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ commands (any thread)

    def send_setpoint(self, setpoint: RpytSetpoint) -> None:
        """Queue the newest RPYT setpoint (it replaces one not yet sent). Validated: a NaN or
        out-of-range value raises :class:`SetpointError` here and nothing is sent."""
        if not isinstance(setpoint, RpytSetpoint):
            raise SetpointError(f"expected an RpytSetpoint, got {type(setpoint).__name__}")
        self._require_connected()
        self._setpoints.put(setpoint)
        self._wake.set()

    def send_extpose(self, pose: ExternalPose) -> None:
        """Queue the newest motion-capture pose for the onboard Kalman estimator."""
        if not isinstance(pose, ExternalPose):
            raise SetpointError(f"expected an ExternalPose, got {type(pose).__name__}")
        self._require_connected()
        self._poses.put(pose)
        self._wake.set()

    def unlock_thrust(self, repeats: int = 5) -> None:
        """Send zero setpoints, in order and never superseded: the firmware ignores thrust until
        it has seen a zero-thrust setpoint since boot (the thrust lock). Sent ``repeats`` times,
        10 ms apart, because nothing acknowledges it and one lost packet would leave the drone
        locked (over UDP cflib never resends)."""
        if not 1 <= repeats <= 50:
            raise LinkError(f"unlock repeats must be within 1..50, got {repeats!r}")
        self._setpoints.clear()

        def run(cf: Any) -> None:
            for k in range(repeats):
                if k:
                    time.sleep(0.01)
                cf.commander.send_setpoint(0.0, 0.0, 0.0, 0)
                self.setpoints_sent += 1
        self._command(run)

    def stop(self) -> None:
        """Motors off now (generic STOP setpoint), then hand over to the high-level commander
        (notify-setpoint-stop) so the supervisor's watchdog does not lock the drone."""
        self._setpoints.clear()

        def run(cf: Any) -> None:
            cf.commander.send_stop_setpoint()
            cf.commander.send_notify_setpoint_stop()
        self._command(run)

    def notify_setpoint_stop(self) -> None:
        self._command(lambda cf: cf.commander.send_notify_setpoint_stop())

    def emergency_stop(self) -> None:
        """Supervisor emergency stop: motors off and Locked until the drone is rebooted."""
        self._setpoints.clear()
        self._command(lambda cf: cf.supervisor.send_emergency_stop())

    def _command(self, fn: Callable[[Any], None]) -> None:
        self._require_connected()
        try:
            self._commands.put_nowait(fn)
        except queue.Full:
            raise LinkError(f"{self.uri}: command queue full (the link is not sending)") from None
        self._wake.set()

    def _require_connected(self) -> None:
        if not self._connected.is_set():
            raise LinkError(f"{self.uri}: not connected")

    # ------------------------------------------------------------------ parameters (any thread)

    def get_param(self, name: str) -> str:
        """The value cflib holds for ``group.name`` (read at connect, updated on writes)."""
        self._require_connected()
        self._check_param_name(name)
        return str(self._cf.param.get_value(name))

    def set_param(self, name: str, value: float, timeout: float = 2.0) -> str:
        """Write ``group.name`` and wait for the Crazyflie's echo; returns the value it reports."""
        self._require_connected()
        element = self._check_param_name(name)
        if element.access == 1:  # cflib's RO_ACCESS
            raise LinkError(f"{self.uri}: parameter {name} is read-only")
        if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
            raise LinkError(f"parameter {name} value must be a finite number, got {value!r}")
        group, short = name.split(".", 1)
        done = threading.Event()
        result: list[str] = []

        def updated(complete_name: str, new_value: str) -> None:
            result.append(new_value)
            done.set()
        self._cf.param.add_update_callback(group=group, name=short, cb=updated)
        try:
            self._cf.param.set_value(name, value)
            if not done.wait(timeout):
                raise LinkError(f"{self.uri}: no answer to the write of {name} within {timeout:g} s")
        finally:
            self._cf.param.remove_update_callback(group=group, name=short, cb=updated)
        return result[-1]

    def _check_param_name(self, name: str) -> Any:
        element = self._cf.param.toc.get_element_by_complete_name(name) if "." in name else None
        if element is None:
            raise LinkError(f"{self.uri}: unknown parameter {name!r} (not in the Crazyflie's TOC)")
        return element

    # ------------------------------------------------------------------ health

    def health(self) -> LinkHealth:
        with self._lock:
            expected, received = self._imu_expected, self._imu_received
            times = list(self._imu_times)
        loss = 0.0 if expected == 0 else max(0.0, 1.0 - received / expected)
        rate = 0.0
        if len(times) >= 2 and times[-1][0] > times[0][0]:
            rate = (len(times) - 1) / (times[-1][0] - times[0][0])
        return LinkHealth(self.uri, self.clock(), self.is_connected, loss, self.latency_ms, rate,
                          self.setpoints_sent, self._setpoints.superseded)

    def reset_loss_counters(self) -> None:
        with self._lock:
            self._imu_expected = self._imu_received = 0

    # ------------------------------------------------------------------ the link thread

    def _emit(self, msg: TelemetryMessage) -> None:
        try:
            self.on_message(msg)
        except Exception:  # a consumer's bug must not kill cflib's threads
            log.exception("%s: message handler raised", self.uri)

    def _run(self) -> None:
        try:
            self._open()
        except LinkError as exc:
            self._connect_error = exc
            self._connect_done.set()
            return
        except Exception as exc:
            self._connect_error = LinkError(f"{self.uri}: connection failed: {exc or type(exc).__name__}")
            self._connect_done.set()
            return
        ended = threading.Event()
        threading.Thread(target=self._watch_loop, args=(ended, self._generation),
                         name=f"link-watch {self.uri}", daemon=True).start()
        try:
            self._send_loop()
        finally:
            ended.set()
            self._shutdown()

    def _watch_loop(self, ended: threading.Event, generation: int) -> None:
        """The watchdog, every 20 ms, until this connection's thread ends, the link is closed, or a
        new connection replaced this one (whose thread may be stuck in cflib, never to end)."""
        while not ended.wait(0.02) and not self._stop.is_set() and self._generation == generation:
            try:
                self._watch()
            except Exception:  # a consumer's or a clock's bug must not end the watchdog
                log.exception("%s: link watchdog failed", self.uri)

    def _open(self) -> None:
        global _DRIVERS_READY
        import cflib.crtp
        from cflib.crazyflie import Crazyflie

        with _DRIVERS_LOCK:
            if not _DRIVERS_READY:
                cflib.crtp.init_drivers()
                _DRIVERS_READY = True
        cache = self.config.cache_dir
        if cache is None:
            cache = str(default_cache_dir())
        if cache:
            Path(cache).mkdir(parents=True, exist_ok=True)
        cf = Crazyflie(rw_cache=cache or None)
        self._cf = cf
        fully = threading.Event()
        failure: list[str] = []

        def failed(uri: str, msg: str) -> None:
            failure.append(msg.splitlines()[0] if msg else "unknown error")
            fully.set()

        cf.fully_connected.add_callback(lambda uri: fully.set())
        cf.connection_failed.add_callback(failed)
        cf.connection_lost.add_callback(self._on_connection_lost)
        cf.packet_received.add_callback(self._on_packet)
        cf.console.receivedChar.add_callback(
            lambda text: self._emit(ConsoleText(self.uri, self.clock(), text)))
        cf.link_statistics.latency.latency_updated.add_callback(self._on_latency)
        self._last_rx = self.clock()
        cf.open_link(self.uri)
        deadline = self.config.connect_timeout_s
        if not fully.wait(deadline) or failure:
            with contextlib.suppress(Exception):
                cf.close_link()
            if failure:
                hint = ""
                if "Crazyradio" in failure[0]:
                    hint = (" (plug in a Crazyradio PA/2.0; on Linux check the udev rule that lets "
                            "your user open it)")
                raise LinkError(f"{self.uri}: connection failed: {failure[0]}{hint}")
            raise ConnectTimeoutError(self._timeout_message())
        self._start_logs(cf)
        self._connected.set()
        with self._state_lock:
            self._lost = False
            self._closed_by_cflib = False
            self._first_rx_after_loss = None
        self._last_rx = self.clock()
        self._health_due = self.clock() + self.config.health_period_s
        self._connect_done.set()
        self._emit(LinkEvent(self.uri, self.clock(), "connected"))

    def _start_logs(self, cf: Any) -> None:
        from cflib.crazyflie.log import LogConfig

        for name, period_attr, variables in (IMU_BLOCK, ATTITUDE_BLOCK, MOTOR_BLOCK):
            conf = LogConfig(name=name, period_in_ms=getattr(self.config, period_attr))
            for var, ctype in variables:
                if cf.log.toc.get_element_by_complete_name(var) is None:
                    raise LinkError(f"the Crazyflie has no log variable {var} (firmware too old?)")
                conf.add_variable(var, ctype)
            cf.log.add_config(conf)
            conf.data_received_cb.add_callback(self._on_log)
            conf.error_cb.add_callback(
                lambda logconf, msg: self._emit(LinkEvent(self.uri, self.clock(), "log_error",
                                                          f"{logconf.name}: {msg}")))
            conf.start()

    def _send_loop(self) -> None:
        cf = self._cf
        while not self._stop.is_set():
            self._wake.wait(0.02)
            self._wake.clear()
            try:
                while True:
                    self._commands.get_nowait()(cf)
            except queue.Empty:
                pass
            sp = self._setpoints.take()
            if sp is not None:
                cf.commander.send_setpoint(sp.roll_deg, sp.pitch_deg, sp.yaw_rate_dps, sp.thrust)
                self.setpoints_sent += 1
            pose = self._poses.take()
            if pose is not None:
                w, x, y, z = pose.quaternion
                cf.extpos.send_extpose(*pose.position, x, y, z, w)
                self.poses_sent += 1
            if self._lost and self.config.auto_reconnect:
                return

    def _watch(self) -> None:
        now = self.clock()
        event = None
        with self._state_lock:
            last = self._last_rx
            if not self._lost and now - last > self.config.link_lost_timeout_s:
                self._mark_lost(now)
                event = LinkEvent(self.uri, now, "link_lost", f"nothing received for {now - last:.2f} s")
            elif self._lost and self._flowing_again(now):
                self._lost = False
                self._first_rx_after_loss = None
                event = LinkEvent(self.uri, now, "link_restored")
        if event is not None:
            self._emit(event)
        if now >= self._health_due:
            self._health_due = now + self.config.health_period_s
            self._emit(self.health())

    def _mark_lost(self, now: float) -> None:
        """(under ``_state_lock``) The link is lost from ``now``: what arrived before does not count."""
        self._lost = True
        self._lost_at = now
        self._first_rx_after_loss = None

    def _flowing_again(self, now: float) -> bool:
        """(under ``_state_lock``) Packets arrive again after the loss: received after it, recent,
        and over at least RESTORE_SPAN_S; never on a link cflib closed."""
        first = self._first_rx_after_loss
        return (not self._closed_by_cflib and first is not None
                and now - self._last_rx < self.config.link_lost_timeout_s
                and self._last_rx - first >= RESTORE_SPAN_S)

    def _shutdown(self) -> None:
        cf = self._cf
        self._connected.clear()
        if cf is not None:
            try:
                cf.close_link()
            except Exception:
                log.debug("%s: close_link failed", self.uri, exc_info=True)
        self._emit(LinkEvent(self.uri, self.clock(), "disconnected"))
        if self._lost and self.config.auto_reconnect and not self._stop.is_set():
            threading.Thread(target=self._auto_reconnect, args=(threading.current_thread(),),
                             daemon=True).start()

    def _auto_reconnect(self, old: threading.Thread) -> None:
        old.join()
        while not self._stop.is_set():
            try:
                self.connect()
                self._emit(LinkEvent(self.uri, self.clock(), "reconnected"))
                return
            except LinkError as exc:
                self._emit(LinkEvent(self.uri, self.clock(), "connection_failed", str(exc)))
                time.sleep(1.0)

    # ------------------------------------------------------------------ cflib callbacks

    def _on_packet(self, pk: Any) -> None:
        now = self.clock()
        previous, self._last_rx = self._last_rx, now
        if self._lost:
            with self._state_lock:
                # the stream after the loss starts here (again, after another silence)
                first = self._first_rx_after_loss
                if self._lost and now > self._lost_at and (
                        first is None or now - previous > self.config.link_lost_timeout_s):
                    self._first_rx_after_loss = now

    def _on_latency(self, latency_ms: float) -> None:
        self.latency_ms = float(latency_ms)

    def _on_connection_lost(self, uri: str, msg: str) -> None:
        """cflib lost the link and closed it (its driver reported an error): lost until a
        reconnect, whatever arrived just before (the old code left ``_last_rx`` fresh here, and
        the next ``_watch`` reported a false "link_restored")."""
        detail = msg.splitlines()[0] if msg else "cflib reported the link lost"
        now = self.clock()
        with self._state_lock:
            already = self._lost
            self._closed_by_cflib = True
            if not already:
                self._mark_lost(now)
        if already:   # declared lost on silence first: one event per loss, cflib's reason logged
            log.info("%s: cflib closed the lost link: %s", self.uri, detail)
        else:
            self._emit(LinkEvent(self.uri, now, "link_lost", detail))

    def _on_log(self, timestamp: int, data: dict[str, float], logconf: Any) -> None:
        now = self.clock()
        t = timestamp / 1000.0
        try:
            if logconf.name == "imu":
                self._count_imu(timestamp, now)
                self._emit(ImuTelemetry(
                    self.uri, t, now,
                    (math.radians(data["gyro.x"]), math.radians(data["gyro.y"]),
                     math.radians(data["gyro.z"])),
                    (data["acc.x"] * G_TO_MPS2, data["acc.y"] * G_TO_MPS2, data["acc.z"] * G_TO_MPS2)))
            elif logconf.name == "attitude":
                self._emit(AttitudeTelemetry(
                    self.uri, t, now, math.radians(data["stabilizer.roll"]),
                    -math.radians(data["stabilizer.pitch"]), math.radians(data["stabilizer.yaw"]),
                    float(data["stabilizer.thrust"]), float(data["pm.vbat"]),
                    int(data["supervisor.info"])))
            elif logconf.name == "motors":
                self._emit(MotorTelemetry(
                    self.uri, t, now, (int(data["motor.m1"]), int(data["motor.m2"]),
                                       int(data["motor.m3"]), int(data["motor.m4"])),
                    float(data["baro.asl"]), int(data["pm.state"])))
        except KeyError as exc:
            log.warning("%s: log block %s lacks %s", self.uri, logconf.name, exc)

    def _count_imu(self, cf_ms: int, now: float) -> None:
        period = self.config.imu_period_ms
        with self._lock:
            if self._last_imu_cf_ms is not None:
                gap = (cf_ms - self._last_imu_cf_ms) % (1 << 24)  # timestamps wrap at 24 bits
                self._imu_expected += max(1, round(gap / period))
            else:
                self._imu_expected += 1
            self._imu_received += 1
            self._last_imu_cf_ms = cf_ms
            self._imu_times.append((now, cf_ms / 1000.0))
            while self._imu_times and now - self._imu_times[0][0] > 2.0:
                self._imu_times.popleft()
