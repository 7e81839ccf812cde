"""A Crazyflie link through stock cflib, for ``radio://`` and ``udp://`` URIs alike.

Threads. cflib blocks (``send_packet`` up to 2 s on a radio) and calls back from its own threads,
so each link owns one thread that creates the ``Crazyflie`` object, opens the link, and then sends:
the newest setpoint and the newest external pose from one-slot mailboxes (a setpoint that is
superseded before it is sent is dropped and counted, never queued), and commands (stop,
notify-stop, emergency stop) from a small queue that goes first. Telemetry arrives on cflib's
threads and is handed to ``on_message`` as typed SI messages
(:mod:`groundstation.drivers.crazyradio.messages`);
the asyncio adapter (:mod:`groundstation.drivers.crazyradio.async_link`) forwards them thread-safely. The
link's watchdog (link lost and restored, health) runs on a thread of its own: a link thread stuck in
cflib must not silence it (cflib's UDP driver reports a send error from inside ``send_packet``,
holding cflib's send lock, and its ``disconnected`` callbacks then join the ping thread, which waits
for that lock: the link thread never returns, and a watchdog on it would never say "link_lost").

Connect. cflib's ``open_link`` never times out by itself (and over UDP never resends), so
:meth:`CrazyflieLink.connect` waits for "fully connected" (TOCs and parameter values) at most
``connect_timeout_s`` and fails with a message that says what to check. TOCs are cached on disk
(keyed by CRC), so a second connect skips the TOC download. A first connect over radio fetches
every TOC entry (current firmware: about 626 log and 403 parameter entries, one request each) and
then every parameter value one by one: it can take tens of seconds, so ``connect(progress=...)``
reports how far it got (counted from the packets themselves: cflib has no callback for it).

Dropouts. cflib's radio driver counts packets the Crazyflie did not acknowledge; after
``radio_retries_before_disconnect`` in a row it reports a link error, and ``Crazyflie`` closes the
link: from then on ``send_packet`` silently does nothing (shared/reference/crtp-firmware.md §14).
The budget is matched to the firmware's watchdog (:data:`RADIO_RETRIES_BEFORE_DISCONNECT`), and
with ``reconnect`` the link reopens at once on a fresh ``Crazyflie`` object (not the closed one:
its packet thread may sleep 1 s on a closed link, and a send error can leave its send lock held
for good), from a thread of its own (the link thread may be stuck in cflib). Setpoints need no
TOC, so they flow as soon as the Crazyflie answers the reopened link ("reconnected"); the log
blocks restart once the (cached) TOCs are in, and parameter values follow in the background.

Health. Packet loss is measured on the 100 Hz IMU block from the Crazyflie's own timestamps
(expected samples versus received ones), which works the same over radio and UDP; latency is
cflib's ping (95th percentile), with the pings sent and answered counted (cflib's latency reads 0
until the first answer, so only ``pings_answered`` says whether any came back); over radio also
cflib's link quality, uplink RSSI and congestion. "link_lost" fires when nothing at all arrived for
``link_lost_timeout_s``, or when cflib reports the link lost (it then has closed it), and
:meth:`CrazyflieLink.reconnect` opens the link again by hand (``reconnect`` does it by itself after
cflib closed the link). "link_restored" fires only when packets flow again after a silence:
received after the loss, over at least :data:`RESTORE_SPAN_S` (a backlog handed over at once shows
the link was up, not that it is), and never after cflib closed the link (nothing arrives on a
closed link until it is reopened: then "reconnected").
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
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from groundstation.drivers.crazyradio.messages import (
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
    imu_to_si,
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


class _QuietReopenNoise(logging.Filter):
    """While a link is reopened, cflib warns for every failed attempt ("Got link error callback ...
    in state [1]": the drone still out of reach) and for log packets of the previous session's
    blocks, which the firmware streams until cflib's log RESET arrives ("Error no LogEntry to handle
    id=..."). Both are expected then, and the link reports the loss and the reopen itself (rate
    limited): they are demoted to DEBUG."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno == logging.WARNING:
            try:
                text = record.getMessage()
            except Exception:  # a record cflib formatted wrongly: leave it to the handler
                return True
            # cflib's State.INITIALIZED is 1: a connect attempt that failed (the drone not back yet)
            failed_attempt = text.startswith("Got link error callback") and text.endswith("state [1]")
            if failed_attempt or text.startswith("Error no LogEntry to handle id"):
                record.levelno, record.levelname = logging.DEBUG, "DEBUG"
        return True


class _NoDongleIsReportedByTheStation(logging.Filter):
    """cflib logs "Couldn't load link driver: ..." (no Crazyradio plugged in, a driver that cannot
    open) as an ERROR before it calls the link's ``connection_failed``, whose reason the station
    reports itself: the check table's radio row, the link's event. The duplicate goes to DEBUG."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno >= logging.WARNING and isinstance(record.msg, str) \
                and record.msg.startswith("Couldn't load link driver"):
            record.levelno, record.levelname = logging.DEBUG, "DEBUG"
        return True


# the noise filters first: the traceback filter rewrites the message (its text is what both read)
logging.getLogger("cflib.crazyflie").addFilter(_NoDongleIsReportedByTheStation())
logging.getLogger("cflib.crazyflie").addFilter(_QuietReopenNoise())
logging.getLogger("cflib.crazyflie").addFilter(_NoTracebackInCflibWarnings())
logging.getLogger("cflib.crazyflie.log").addFilter(_QuietReopenNoise())

_DRIVERS_LOCK = threading.Lock()
_DRIVERS_READY = False
RESTORE_SPAN_S = 0.1
"""After a silence, packets must keep arriving over this long [s] before the link counts as back:
ten 100 Hz IMU samples, while a backlog cflib hands over at once spans a few milliseconds."""

# --- The radio driver's retry budget, matched to the firmware's watchdog --------------------------
# cflib's radio thread resends an unacknowledged packet at once, and after N failures in a row calls
# the link error callback (crtp/radiodriver.py lines 612-622; N = _nr_of_retries, 100 by default,
# set by set_retries_before_disconnect, read when a link opens). One failed attempt is one USB
# write + read to the Crazyradio (drivers/crazyradio.py send_packet) in which the dongle transmits
# 1 + ARC = 4 times (cflib sets ARC 3, and ARD "long enough for a 32-byte ack", set_ard_bytes(32);
# ARD is 250 us steps up to 4 ms, set_ard_time): about 4 x (0.13 ms settling + 0.17 ms packet at
# 2 Mbit/s + 0.25-0.5 ms ARD) + 1 ms of USB frame = 2.2-4 ms; the reference puts cflib's default 100
# at 0.1-0.3 s (shared/reference/crtp-firmware.md §14), i.e. 1-3 ms. So 1 ms <= t_attempt <= 4 ms.
# The firmware levels out after 500 ms without a setpoint and cuts the motors at 2 s
# (COMMANDER_WDT_TIMEOUT_STABILIZE / _SHUTDOWN, src/modules/src/supervisor.c lines 58-59; the
# reference §7.5). The budget must
#   1. let cflib give up, and the link reopen (REOPEN_BUDGET_S: a fresh driver thread, its 10
#      safelink probes, the first answer) and the next 100 Hz tick send a setpoint, inside the 500 ms:
#      N x 4 ms + 50 ms + 10 ms <= 500 ms  ->  N <= 110;
#   2. ride out a blip without closing: N x 1 ms >= 100 ms (ten setpoint periods)  ->  N >= 100;
#   3. stay far below the radio driver's 2 s send timeout (RadioDriver.send_packet, out_queue.put(...,
#      2)): past it the error is reported from the SENDING thread with cflib's send lock held, whose
#      "disconnected" callbacks then wait for that lock (the stuck-link case above).
# N = 110 (0.11-0.44 s): the largest that meets 1, as cflib's default nearly does, set explicitly so
# that nothing else in the process (another cflib user) changes it under the station.
FIRMWARE_LEVEL_OUT_S = 0.5
RADIO_ATTEMPT_MIN_S = 1e-3
RADIO_ATTEMPT_MAX_S = 4e-3
REOPEN_ATTEMPT_TIMEOUT_S = (0.15, 2.0)
"""A reopen attempt with no answer from the Crazyflie after the first value [s] is abandoned for a
fresh one (the next starts ``reconnect_retry_s`` later; the abandoned one is closed on a throwaway
thread); each abandoned attempt doubles the next one's wait, up to the second value, so that a
radio whose reopen is slow (the Crazyradio's USB opened again) still gets there."""
REOPEN_BUDGET_S = 0.05
CONTROL_PERIOD_S = 0.01
RADIO_RETRIES_BEFORE_DISCONNECT = int(
    (FIRMWARE_LEVEL_OUT_S - REOPEN_BUDGET_S - CONTROL_PERIOD_S) / RADIO_ATTEMPT_MAX_S + 1e-9)
assert RADIO_RETRIES_BEFORE_DISCONNECT * RADIO_ATTEMPT_MIN_S >= 0.1 - 1e-9

UDP_STUCK_SEND_S = 0.1
"""A ``udp://`` link whose send has been inside cflib this long while nothing arrived is reopened:
cflib's UDP driver reports a send error (ECONNREFUSED) from the SENDING thread, with cflib's send
lock held, and its close then waits up to 1 s for its receive thread before "connection_lost" (if
ever: its "disconnected" callbacks then wait for that lock). A UDP send never blocks otherwise. Not
for radio links: there a blocked send is the driver retrying, which its retry budget bounds."""

_PORT_PARAM, _PORT_LOG, _PORT_LINKCTRL = 0x02, 0x05, 0x0F
_TOC_ITEM_V2, _TOC_INFO_V2 = 2, 3
_PARAM_READ_CHANNEL = 1


class LinkError(RuntimeError):
    """The link could not be opened or used; the message says what to check."""


class ConnectTimeoutError(LinkError):
    """Nothing (or not enough) answered within the connect timeout."""


def default_cache_dir() -> Path:
    """Where TOCs are cached: ``$XDG_CACHE_HOME/crazyflie-groundstation/toc``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "crazyflie-groundstation" / "toc"


def valid_log_period_ms(period_ms: object) -> bool:
    """A log block period cflib can send [ms]: it sends it in 10 ms units, 1..254 (reference §4)."""
    return isinstance(period_ms, int) and not isinstance(period_ms, bool) and period_ms % 10 == 0 \
        and 10 <= period_ms <= 2540


@dataclass(frozen=True)
class LinkConfig:
    """Settings of one link."""

    connect_timeout_s: float = 5.0
    """How long a connect may take; the station sets it from ``[radio] connect_timeout_s`` (about
    30 s covers an uncached first connect over radio)."""
    first_answer_timeout_s: float | None = None
    """A connect that got no answer at all from the Crazyflie within this long [s] fails then (None:
    ``connect_timeout_s``); once anything answered it has ``connect_timeout_s``. A drone that is off
    or silent is told in seconds, while a busy machine, which slows a connect but does not silence
    it, gets the whole connect timeout (``groundstation check`` uses it)."""
    link_lost_timeout_s: float = 0.5
    """Nothing received for this long -> a ``link_lost`` event."""
    cache_dir: str | None = None
    """TOC cache directory (default :func:`default_cache_dir`); ``""`` disables the cache."""
    imu_period_ms: int = 10
    """The IMU block (the ESEKF's input, the blind descent's vertical accelerometer, the loss clock)."""
    attitude_period_ms: int = 100
    """The attitude block: of it the station reads the battery voltage and the supervisor's state,
    so 10 Hz. At 100 Hz (before) it was half the downlink and a quarter of the station's core spent
    in cflib's packet threads at 10 drones (measured), for readings nobody used."""
    motor_period_ms: int = 100
    health_period_s: float = 1.0
    reconnect: bool = True
    """Reopen the link at once, by itself, whenever cflib closes it (``[radio] reconnect``)."""
    reconnect_retry_s: float = 0.05
    """Pause between reopen attempts that failed (the Crazyflie still out of reach; over radio an
    attempt itself lasts until the driver's retry budget runs out). An attempt costs about 1 ms of
    CPU (a ``Crazyflie`` object: 0.7 ms measured), so 20 a second cost nothing."""
    radio_retries_before_disconnect: int = RADIO_RETRIES_BEFORE_DISCONNECT
    """Unacknowledged packets in a row after which cflib's radio driver closes a ``radio://`` link
    (module comment above: the arithmetic)."""

    def __post_init__(self) -> None:
        for name in ("connect_timeout_s", "link_lost_timeout_s", "health_period_s", "reconnect_retry_s",
                     "first_answer_timeout_s"):
            v = getattr(self, name)
            if v is None and name == "first_answer_timeout_s":
                continue
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"LinkConfig.{name} must be a positive number of seconds, got {v!r}")
        for name in ("imu_period_ms", "attitude_period_ms", "motor_period_ms"):
            v = getattr(self, name)
            if not valid_log_period_ms(v):
                raise ValueError(f"LinkConfig.{name} must be a multiple of 10 ms in 10..2540, got {v!r}")
        if not isinstance(self.reconnect, bool):
            raise ValueError(f"LinkConfig.reconnect must be true or false, got {self.reconnect!r}")
        n = self.radio_retries_before_disconnect
        # 400 x 4 ms = 1.6 s: below the radio driver's 2 s send timeout (point 3 above)
        if not isinstance(n, int) or isinstance(n, bool) or not 10 <= n <= 400:
            raise ValueError(f"LinkConfig.radio_retries_before_disconnect must be an integer in 10..400, "
                             f"got {n!r}")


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


# Log blocks: (name, period attribute, variables with their log types). Each within 26 bytes: a log
# data packet is the block id and a 24-bit millisecond timestamp (firmware 2a18fc299d7b,
# src/modules/src/log.c lines 571-575), then at most LOG_MAX_LEN = 26 bytes of values (log.c line
# 88), LOG_FLOAT taking 4 and LOG_FP16 / LOG_INT16 / LOG_UINT16 2 (log.c typeLength[]). The IMU block's
# six floats are 24 bytes: full precision, no need for FP16 (whose 0.1 % steps would be 1.8 °/s at
# 2000 °/s). It runs at 100 Hz whatever the estimator: its timestamps are the link's loss and rate
# clock (LinkHealth), and flight logs stay uniform (a KF flight can be replayed with the ESEKF).
# Over the radio each packet rides in the ack of one of the station's packets (the 100 Hz setpoints,
# 50 Hz extpose and cflib's null-packet polling): 100 + 10 + 10 log packets/s
# (drivers/crazyradio/radio_capacity.py; shared/reference/libraries.md, "Capacity at 100 Hz per drone").
# The IMU block was already there for the loss clock: logging it for the ESEKF costs no extra packet.
IMU_BLOCK = ("imu", "imu_period_ms", [("gyro.x", "float"), ("gyro.y", "float"), ("gyro.z", "float"),
                                      ("acc.x", "float"), ("acc.y", "float"), ("acc.z", "float")])
ATTITUDE_BLOCK = ("attitude", "attitude_period_ms", [
    ("stabilizer.roll", "float"), ("stabilizer.pitch", "float"), ("stabilizer.yaw", "float"),
    ("stabilizer.thrust", "float"), ("pm.vbat", "float"), ("supervisor.info", "uint16_t")])
MOTOR_BLOCK = ("motors", "motor_period_ms", [
    ("motor.m1", "uint16_t"), ("motor.m2", "uint16_t"), ("motor.m3", "uint16_t"),
    ("motor.m4", "uint16_t"), ("baro.asl", "float"), ("pm.state", "int8_t")])


def log_block_periods_ms(config: LinkConfig) -> tuple[int, ...]:
    """The periods [ms] of the log blocks a link with ``config`` starts (IMU, attitude, motors): the
    downlink the radio carries (drivers/crazyradio/radio_capacity.py ``LinkDemand.of``)."""
    return tuple(int(getattr(config, attr)) for _, attr, _ in (IMU_BLOCK, ATTITUDE_BLOCK, MOTOR_BLOCK))


class _ConnectProgress:
    """How far cflib got in the connect sequence, counted from the packets it receives (cflib has no
    callback for it): the TOC sizes (TOC_INFO_V2 replies), TOC entries fetched (TOC_ITEM_V2 replies)
    and parameter values read (PARAM READ replies). Written by cflib's packet thread, read by the
    thread waiting for the connect; plain ints, so a torn read is at worst one packet behind."""

    def __init__(self) -> None:
        self.log_total: int | None = None
        self.param_total: int | None = None
        self.log_items = 0
        self.param_items = 0
        self.param_values = 0
        self.answered = False
        """Anything at all arrived from the Crazyflie."""

    def count(self, pk: Any) -> None:
        self.answered = True
        port, channel, data = pk.port, pk.channel, pk.data
        if not data:
            return
        if channel == 0 and port in (_PORT_LOG, _PORT_PARAM):
            if data[0] == _TOC_INFO_V2 and len(data) >= 3:
                total = int(data[1]) | int(data[2]) << 8
                if port == _PORT_LOG:
                    self.log_total = total
                else:
                    self.param_total = total
            elif data[0] == _TOC_ITEM_V2:
                if port == _PORT_LOG:
                    self.log_items += 1
                else:
                    self.param_items += 1
        elif port == _PORT_PARAM and channel == _PARAM_READ_CHANNEL:
            self.param_values += 1

    def line(self) -> str:
        """Where the connect is, in words."""
        parts = []
        if self.log_total is None:
            return "waiting for the Crazyflie's first answer"
        parts.append("log TOC " + ("from the cache" if self.log_items == 0 and self.param_total is not None
                                   else f"{self.log_items}/{self.log_total}"))
        if self.param_total is not None:
            parts.append("parameter TOC " + ("from the cache" if self.param_items == 0
                                             and self.param_values > 0
                                             else f"{self.param_items}/{self.param_total}"))
            if self.param_values:
                parts.append(f"parameter values {self.param_values}/{self.param_total}")
        return ", ".join(parts)


def _join(thread: threading.Thread | None, timeout_s: float) -> None:
    """Join ``thread`` for at most ``timeout_s`` [s]; nothing for None, the calling thread itself,
    or a thread not started (a reopen racing with close: its stop flag is already set)."""
    if thread is None or thread is threading.current_thread():
        return
    with contextlib.suppress(RuntimeError):
        thread.join(timeout_s)


def _close_abandoned(cf: Any) -> None:
    """Close a ``Crazyflie`` whose link cflib already closed, on a throwaway daemon thread: its
    "disconnected" callbacks may wait for ever on a send lock a stuck thread holds."""
    def run() -> None:
        with contextlib.suppress(Exception):
            cf.close_link()
    threading.Thread(target=run, name="cflib-abandoned-close", daemon=True).start()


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
        """Counts ``Crazyflie`` objects: callbacks and the send loop of a replaced one are ignored."""
        self._session = 0
        """Counts connects: a watchdog ends when a newer connect replaced its own."""
        self._progress = _ConnectProgress()
        self._progress_cb: Callable[[str], None] | None = None
        self._toc_cached: bool | None = None
        # reopen after cflib closed the link
        self._reopen_lock = threading.Lock()
        self._reopening = False
        self._reopen_thread: threading.Thread | None = None
        self._logs_due = threading.Event()
        self._closed_mono: float | None = None
        self._shut_generation = -1
        self.reconnects = 0
        self.reconnect_attempts_failed = 0
        self.last_reconnect_ms: float | None = None
        """From cflib closing the link to the first answer on the reopened one [ms]."""
        self.last_close_after_s: float | None = None
        """How long cflib's driver went without an answer before it closed the link [s]: over radio
        ``radio_retries_before_disconnect`` x the time of one attempt (measure it in the lab)."""
        self.setpoints_sent = 0
        self.poses_sent = 0
        self.latency_ms = 0.0
        self.pings_sent = 0
        self.pings_answered = 0
        self.link_quality: float | None = None
        self.uplink_rssi_dbm: float | None = None
        self.uplink_congestion: float | None = None
        self.uplink_rate_pps: float | None = None
        """Over radio: cflib's transactions per second on this link (its ``uplink_rate``: every
        packet the driver sent, null polls included); None over UDP."""
        self.downlink_rate_pps: float | None = None
        """Over radio: acknowledgements per second that came back with data (cflib's
        ``downlink_rate``); None over UDP."""
        self._imu_times: deque[tuple[float, float]] = deque()  # (receive time, cf time) window
        self._imu_expected = 0
        self._imu_received = 0
        self._last_imu_cf_ms: int | None = None
        self._health_due = 0.0
        self._callback_errors = 0
        self._in_cflib_since: float | None = None
        """(link clock) When the send loop entered cflib, while it is inside."""

    # ------------------------------------------------------------------ lifecycle

    def connect(self, progress: Callable[[str], None] | None = None) -> None:
        """Open the link and start telemetry; blocks at most ``connect_timeout_s``. ``progress``
        gets a line now and then while the TOCs and parameter values come in (from this thread's
        wait; an exception it raises is logged and ignored)."""
        if self._thread is not None and self._thread.is_alive():
            raise LinkError(f"{self.uri}: already connected")
        if progress is not None and not callable(progress):
            raise LinkError(f"progress must be a callable taking a line of text, got {progress!r}")
        self._session += 1
        self._generation += 1
        self._stop.clear()
        self._connected.clear()
        self._connect_done.clear()
        self._connect_error = None
        self._progress = _ConnectProgress()
        self._progress_cb = progress
        self._toc_cached = None
        self._thread = threading.Thread(target=self._run, args=(self._generation,),
                                        name=f"cflib-link {self.uri}", daemon=True)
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
        got = self._progress.line()
        waited = self.config.connect_timeout_s
        first = self.config.first_answer_timeout_s
        if not self._progress.answered and first is not None:
            waited = min(waited, first)
        return (f"{self.uri}: no complete answer within {waited:g} s (got: {got}). "
                "Is the Crazyflie switched on and in range, on this channel and address, or is "
                "`groundstation serve-sim` running? A first connect over radio downloads every log and "
                "parameter TOC entry (current firmware: about 626 and 403) and can take tens of seconds: "
                "run `groundstation check` once to fill the TOC cache, or raise [radio] connect_timeout_s")

    @property
    def toc_cached(self) -> bool | None:
        """Whether the last connect found both TOCs in the cache (no TOC entry was downloaded);
        None before a connect completed."""
        return self._toc_cached

    def close(self) -> None:
        """Stop sending, close the link (cflib sends a zero setpoint on close) and end the thread.
        Bounded: 5 s for a live link to close, 1 s for a lost one (nobody hears the zero setpoint,
        and its thread may be stuck in cflib for good: it is a daemon, left behind)."""
        self._stop.set()
        self._wake.set()
        _join(self._reopen_thread, 1.0)
        thread = self._thread
        if thread is not None:
            _join(thread, 1.0 if self._lost else 5.0)
            if thread.is_alive():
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
        cf = self._cf
        cf.param.add_update_callback(group=group, name=short, cb=updated)
        try:
            try:
                cf.param.set_value(name, value)
            except Exception as exc:  # cflib: KeyError, AttributeError, "Connection timed out"
                raise LinkError(f"{self.uri}: cflib refused the write of {name}: "
                                f"{exc or type(exc).__name__}") from None
            if not done.wait(timeout):
                raise LinkError(f"{self.uri}: no answer to the write of {name} within {timeout:g} s")
        finally:
            with contextlib.suppress(Exception):
                cf.param.remove_update_callback(group=group, name=short, cb=updated)
        return result[-1]

    def param_access(self, name: str) -> str:
        """``"rw"``, ``"ro"`` or ``"missing"``: ``group.name`` in the connected firmware's parameter
        TOC, and whether it can be written. Looked up with cflib's ``Toc.get_element``, which (unlike
        the lookup behind :meth:`get_param`) logs nothing for a parameter the firmware lacks."""
        element = self._param_element(name)
        if element is None:
            return "missing"
        return "ro" if element.access == 1 else "rw"  # cflib's RO_ACCESS

    def param_type(self, name: str) -> str | None:
        """The C type of ``group.name`` in the parameter TOC (cflib's ``ctype``: ``uint8_t``,
        ``float``, ...), None if the firmware lacks it."""
        element = self._param_element(name)
        return None if element is None else str(element.ctype)

    def _param_element(self, name: str) -> Any:
        """cflib's TOC element of ``group.name``, or None (the quiet lookup: :meth:`param_access`)."""
        self._require_connected()
        group, _, short = name.partition(".")
        try:
            return self._cf.param.toc.get_element(group, short)
        except (AttributeError, KeyError):
            return None

    def param_names(self) -> list[str]:
        """Every ``group.name`` in the connected firmware's parameter TOC."""
        self._require_connected()
        return sorted(f"{g}.{n}" for g, names in self._cf.param.toc.toc.items() for n in names)

    # ------------------------------------------------------------------ log variables (any thread)

    def log_variable_names(self) -> list[str]:
        """Every ``group.name`` in the connected firmware's log TOC."""
        self._require_connected()
        return sorted(f"{g}.{n}" for g, names in self._cf.log.toc.toc.items() for n in names)

    def add_log_block(self, variables: Sequence[str], period_ms: int,
                      on_sample: Callable[[int, dict[str, float]], None], name: str = "user") -> None:
        """Stream ``variables`` (``group.name``, as the log TOC has them, each fetched as its own
        type) every ``period_ms`` [ms], 10..2540 in steps of 10: ``on_sample(timestamp_ms, values)``
        on cflib's thread. LinkError naming the variables the TOC lacks, or a block too large for
        one packet (26 bytes of values: cflib's limit)."""
        self._require_connected()
        from cflib.crazyflie.log import LogConfig

        if not valid_log_period_ms(period_ms):
            raise LinkError(f"log period must be a multiple of 10 ms in 10..2540, got {period_ms!r}")
        toc = self._cf.log.toc
        missing = [v for v in variables if "." not in v or toc.get_element_by_complete_name(v) is None]
        if missing:
            raise LinkError(f"{self.uri}: no log variable {', '.join(repr(v) for v in missing)} in the "
                            "Crazyflie's log TOC")
        conf = LogConfig(name=name, period_in_ms=period_ms)
        for v in variables:
            conf.add_variable(v)
        try:
            self._cf.log.add_config(conf)
        except AttributeError as exc:        # cflib: too large, or too many blocks/variables
            raise LinkError(f"{self.uri}: the log block {', '.join(variables)} cannot be added: "
                            f"{exc}") from None
        conf.data_received_cb.add_callback(lambda ts, data, logconf: on_sample(int(ts), dict(data)))
        conf.start()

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
                          self.setpoints_sent, self._setpoints.superseded,
                          pings_sent=self.pings_sent, pings_answered=self.pings_answered,
                          link_quality=self.link_quality, uplink_rssi_dbm=self.uplink_rssi_dbm,
                          uplink_congestion=self.uplink_congestion, reconnects=self.reconnects,
                          last_reconnect_ms=self.last_reconnect_ms)

    def reset_loss_counters(self) -> None:
        """Start a new measuring window: loss and the ping counts."""
        with self._lock:
            self._imu_expected = self._imu_received = 0
            self.pings_sent = self.pings_answered = 0

    # ------------------------------------------------------------------ the link thread

    def _emit(self, msg: TelemetryMessage) -> None:
        try:
            self.on_message(msg)
        except Exception:  # a consumer's bug must not kill cflib's threads
            log.exception("%s: message handler raised", self.uri)

    def _guard(self, generation: int, fn: Callable[..., None]) -> Callable[..., None]:
        """A cflib callback: ignored once a newer ``Crazyflie`` replaced the one it was made for, and
        never raising into cflib's threads (cflib's Caller does not catch: the exception would end
        its packet thread, or leave its send lock held)."""
        def callback(*args: Any) -> None:
            if generation != self._generation:
                return
            try:
                fn(*args)
            except Exception:
                self._callback_errors += 1
                if self._callback_errors <= 3 or self._callback_errors % 1000 == 0:
                    log.exception("%s: a cflib callback failed (%d so far)", self.uri, self._callback_errors)
        return callback

    def _run(self, generation: int) -> None:
        try:
            self._open(generation)
        except LinkError as exc:
            self._connect_error = exc
            self._connect_done.set()
            return
        except Exception as exc:
            self._connect_error = LinkError(f"{self.uri}: connection failed: {exc or type(exc).__name__}")
            self._connect_done.set()
            return
        ended = threading.Event()
        threading.Thread(target=self._watch_loop, args=(ended, self._session),
                         name=f"link-watch {self.uri}", daemon=True).start()
        try:
            self._send_loop(generation)
        finally:
            if self._generation == generation:
                ended.set()
                self._shutdown(generation)

    def _run_reopened(self, generation: int, ended_on_stop: threading.Event) -> None:
        """The send loop of a reopened link; the watchdog of the connect goes on watching it."""
        try:
            self._send_loop(generation)
        finally:
            if self._generation == generation and self._stop.is_set():
                self._shutdown(generation)
            ended_on_stop.set()

    def _watch_loop(self, ended: threading.Event, session: int) -> None:
        """The watchdog, every 20 ms, until the link is closed or a new connect replaced this one
        (a reopen after a dropout keeps it: same session)."""
        while not ended.wait(0.02) and not self._stop.is_set() and self._session == session:
            try:
                self._watch()
            except Exception:  # a consumer's or a clock's bug must not end the watchdog
                log.exception("%s: link watchdog failed", self.uri)

    def _new_crazyflie(self, generation: int) -> Any:
        """A ``Crazyflie`` with this link's callbacks, each bound to ``generation``; the radio
        driver's retry budget set before its link opens (cflib reads it then)."""
        global _DRIVERS_READY
        import cflib.crtp
        from cflib.crazyflie import Crazyflie

        with _DRIVERS_LOCK:
            if not _DRIVERS_READY:
                cflib.crtp.init_drivers()
                _DRIVERS_READY = True
            if self.uri.startswith("radio://"):
                from cflib.crtp import radiodriver
                radiodriver.set_retries_before_disconnect(self.config.radio_retries_before_disconnect)
        cache = self.config.cache_dir
        if cache is None:
            cache = str(default_cache_dir())
        if cache:
            Path(cache).mkdir(parents=True, exist_ok=True)
        cf = Crazyflie(rw_cache=cache or None)
        g = generation
        cf.connection_lost.add_callback(self._guard(g, self._on_connection_lost))
        cf.packet_received.add_callback(self._guard(g, self._on_packet))
        cf.packet_sent.add_callback(self._guard(g, self._on_packet_sent))
        cf.console.receivedChar.add_callback(
            self._guard(g, lambda text: self._emit(ConsoleText(self.uri, self.clock(), text))))
        stats = cf.link_statistics
        stats.latency.latency_updated.add_callback(self._guard(g, self._on_latency))
        stats.link_quality_updated.add_callback(self._guard(g, self._on_link_quality))
        stats.uplink_rssi_updated.add_callback(self._guard(g, self._on_rssi))
        stats.uplink_congestion_updated.add_callback(self._guard(g, self._on_congestion))
        stats.uplink_rate_updated.add_callback(self._guard(g, self._on_uplink_rate))
        stats.downlink_rate_updated.add_callback(self._guard(g, self._on_downlink_rate))
        return cf

    def _open(self, generation: int) -> None:
        cf = self._new_crazyflie(generation)
        self._cf = cf
        fully = threading.Event()
        failure: list[str] = []

        def failed(uri: str, msg: str) -> None:
            failure.append(msg.splitlines()[0] if msg else "unknown error")
            fully.set()

        progress = self._progress
        counting = self._guard(generation, progress.count)
        cf.fully_connected.add_callback(lambda uri: fully.set())
        cf.connection_failed.add_callback(failed)
        cf.packet_received.add_callback(counting)
        self._last_rx = self.clock()
        cf.open_link(self.uri)
        started = time.monotonic()
        deadline = started + self.config.connect_timeout_s
        first = self.config.first_answer_timeout_s
        said, said_at = "", started
        while not fully.wait(0.1):
            now = time.monotonic()
            if now >= deadline or (first is not None and not progress.answered and now - started >= first):
                break
            line = progress.line()
            if self._progress_cb is not None and line != said and now - said_at >= 0.5:
                said, said_at = line, now
                try:
                    self._progress_cb(f"{self.uri}: {line}")
                except Exception:
                    log.exception("%s: the connect progress callback raised", self.uri)
        with contextlib.suppress(ValueError):
            cf.packet_received.remove_callback(counting)
        if not fully.is_set() or failure:
            with contextlib.suppress(Exception):
                cf.close_link()
            if failure:
                hint = ""
                if "Crazyradio" in failure[0]:
                    hint = (" (plug in a Crazyradio PA/2.0; on Linux check the udev rule that lets "
                            "your user open it)")
                raise LinkError(f"{self.uri}: connection failed: {failure[0]}{hint}")
            raise ConnectTimeoutError(self._timeout_message())
        self._toc_cached = progress.log_items == 0 and progress.param_items == 0
        if self._progress_cb is not None and said:      # a connect long enough to have said something
            with contextlib.suppress(Exception):
                self._progress_cb(f"{self.uri}: connected ("
                                  + ("TOCs from the cache" if self._toc_cached else
                                     f"downloaded {progress.log_items} log and {progress.param_items} "
                                     "parameter TOC entries, now cached")
                                  + f", {progress.param_values} parameter values read)")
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
            g = self._generation
            conf.data_received_cb.add_callback(self._guard(g, self._on_log))
            conf.error_cb.add_callback(self._guard(
                g, lambda logconf, msg: self._emit(LinkEvent(self.uri, self.clock(), "log_error",
                                                             f"{logconf.name}: {msg}"))))
            conf.start()

    def _send_loop(self, generation: int) -> None:
        cf = self._cf
        while not self._stop.is_set() and self._generation == generation:
            self._wake.wait(0.02)
            self._wake.clear()
            if self._generation != generation:
                return
            if self._logs_due.is_set():
                # a reopened link's TOCs are in (cached: a few round trips): telemetry again
                self._logs_due.clear()
                try:
                    self._start_logs(cf)
                except Exception as exc:
                    log.warning("%s: the log blocks did not restart on the reopened link: %s", self.uri, exc)
            self._in_cflib_since = self.clock()
            try:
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
            finally:
                if self._generation == generation:
                    self._in_cflib_since = None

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
        since = self._in_cflib_since
        cf = self._cf
        if (not self._lost and cf is not None and self._connected.is_set() and not self._stop.is_set()
                and getattr(cf, "link", True) is None):
            # cflib closed the link: its error callback drops the driver before it calls anyone
            # back, and its "connection_lost" comes only after the ping thread's join (up to 0.1 s)
            self._closed_under_us(now, f"cflib closed the link (its driver reported an error; nothing "
                                       f"received for {now - self._last_rx:.2f} s)")
        elif (not self._lost and since is not None and self.uri.startswith("udp://")
                and now - since >= UDP_STUCK_SEND_S and now - self._last_rx >= UDP_STUCK_SEND_S):
            self._closed_under_us(now, f"cflib's UDP driver stuck in a send error for {now - since:.2f} s "
                                       "(nothing received): the link is closed")
        if self._lost and cf is not None and getattr(cf, "link", True) is None and not self._reopening:
            # cflib closed the link without a "connection_lost" (its callbacks stuck on a send lock)
            with self._state_lock:
                self._closed_by_cflib = True
            if self._closed_mono is None:
                self._closed_mono = time.monotonic()
            self._request_reopen()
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

    def _shutdown(self, generation: int) -> None:
        if self._shut_generation == generation:
            return
        self._shut_generation = generation
        cf = self._cf
        self._connected.clear()
        if cf is not None:
            try:
                cf.close_link()
            except Exception:
                log.debug("%s: close_link failed", self.uri, exc_info=True)
        self._emit(LinkEvent(self.uri, self.clock(), "disconnected"))

    def _closed_under_us(self, now: float, detail: str) -> None:
        """(watchdog) cflib closed the link, seen before its "connection_lost" (or without one: a
        UDP send stuck in its error path, :data:`UDP_STUCK_SEND_S`): lost, and reopened now."""
        with self._state_lock:
            if self._lost:
                return
            self._mark_lost(now)
            self._closed_by_cflib = True
        self._closed_mono = time.monotonic()
        self.last_close_after_s = max(0.0, now - self._last_rx)
        self._emit(LinkEvent(self.uri, now, "link_lost", detail))
        self._request_reopen()

    # ------------------------------------------------------------------ reopening after cflib closed it

    def _request_reopen(self) -> None:
        """Start reopening (once: a reopen already under way carries on), if this link reopens."""
        if not self.config.reconnect or self._stop.is_set() or not self._connected.is_set():
            return
        with self._reopen_lock:
            if self._reopening:
                return
            self._reopening = True
        # started before it is published: close() on another thread joins what it finds here
        reopen = threading.Thread(target=self._reopen_loop, name=f"cflib-reopen {self.uri}", daemon=True)
        reopen.start()
        self._reopen_thread = reopen

    def _reopen_loop(self) -> None:
        attempts = 0
        wait_s = REOPEN_ATTEMPT_TIMEOUT_S[0]
        try:
            while not self._stop.is_set():
                attempts += 1
                outcome = self._reopen_once(attempts, wait_s)
                if outcome == "answered":
                    return
                if outcome == "no answer":
                    wait_s = min(2.0 * wait_s, REOPEN_ATTEMPT_TIMEOUT_S[1])
                self.reconnect_attempts_failed += 1
                if attempts == 1 or attempts % 50 == 0:
                    log.warning("%s: the link cflib closed does not reopen yet (%d attempts); still "
                                "trying every %g s", self.uri, attempts, self.config.reconnect_retry_s)
                self._stop.wait(self.config.reconnect_retry_s)
        except Exception:
            log.exception("%s: reopening the link failed; it stays lost", self.uri)
        finally:
            with self._reopen_lock:
                self._reopening = False

    def _reopen_once(self, attempt: int, wait_s: float) -> str:
        """One attempt: a fresh ``Crazyflie`` on the same URI, its send loop started at once (the
        mailboxes emptied: what was queued before the loss is stale). ``"answered"`` once the
        Crazyflie answered (or the link is being closed); ``"failed"`` when cflib reports the attempt
        failed (the UDP port refused, the radio gave up); ``"no answer"`` after ``wait_s``."""
        old = self._cf
        self._generation += 1
        generation = self._generation
        self._setpoints.clear()
        self._poses.clear()
        self._logs_due.clear()
        self._in_cflib_since = None      # the old send loop may stay stuck in there: not this link's
        if old is not None:
            _close_abandoned(old)
        cf = self._new_crazyflie(generation)
        answered = threading.Event()
        failure: list[str] = []

        def failed(uri: str, msg: str) -> None:
            failure.append(msg.splitlines()[0] if msg else "unknown error")
            answered.set()

        cf.link_established.add_callback(self._guard(generation, lambda uri: answered.set()))
        cf.connection_failed.add_callback(self._guard(generation, failed))
        cf.connected.add_callback(self._guard(generation, lambda uri: (self._logs_due.set(),
                                                                       self._wake.set())))
        self._cf = cf
        cf.open_link(self.uri)
        ended = threading.Event()
        thread = threading.Thread(target=self._run_reopened, args=(generation, ended),
                                  name=f"cflib-link {self.uri} #{generation}", daemon=True)
        thread.start()                   # then published: close() joins what it finds in _thread
        self._thread = thread
        deadline = time.monotonic() + wait_s
        while not answered.wait(0.01):
            if self._stop.is_set():
                return "answered"
            if time.monotonic() >= deadline:
                # a reachable Crazyflie answers within milliseconds; an attempt whose failure cflib
                # reports from inside its close path can take a second more (UDP: the send error
                # joins the receive thread and its 1 s socket timeout; `bench reconnect` saw 1 in 10)
                return "no answer"
        if failure or self._generation != generation:
            return "failed"
        now = self.clock()
        with self._state_lock:
            self._lost = False
            self._closed_by_cflib = False
            self._first_rx_after_loss = None
            self._last_rx = now
        closed, self._closed_mono = self._closed_mono, None
        ms = None if closed is None else (time.monotonic() - closed) * 1e3
        self.reconnects += 1
        self.last_reconnect_ms = ms
        took = "" if ms is None else f" {ms:.0f} ms after cflib closed it"
        log.warning("%s: link reopened%s (attempt %d)", self.uri, took, attempt)
        self._emit(LinkEvent(self.uri, now, "reconnected", f"link reopened{took} (attempt {attempt})"))
        self._wake.set()
        return "answered"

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

    def _on_packet_sent(self, pk: Any) -> None:
        data = pk.data
        if pk.port == _PORT_LINKCTRL and pk.channel == 0 and len(data) == 9 and data[0] == 0:
            self.pings_sent += 1       # cflib's Latency.ping: LINKCTRL echo, [PING_HEADER 0, time:f64]

    def _on_latency(self, latency_ms: float) -> None:
        self.latency_ms = float(latency_ms)
        self.pings_answered += 1       # cflib calls it once per answered ping

    def _on_link_quality(self, percent: float) -> None:
        self.link_quality = float(percent)

    def _on_rssi(self, rssi: float) -> None:
        self.uplink_rssi_dbm = -float(rssi)   # the nRF51 reports the magnitude: N means -N dBm

    def _on_congestion(self, fraction: float) -> None:
        self.uplink_congestion = float(fraction)

    def _on_uplink_rate(self, pps: float) -> None:
        self.uplink_rate_pps = float(pps)

    def _on_downlink_rate(self, pps: float) -> None:
        self.downlink_rate_pps = float(pps)

    def _on_connection_lost(self, uri: str, msg: str) -> None:
        """cflib lost the link and closed it (its driver reported an error): lost until it is
        reopened, whatever arrived just before (the old code left ``_last_rx`` fresh here, and the
        next ``_watch`` reported a false "link_restored"). With ``reconnect`` it reopens at once."""
        detail = msg.splitlines()[0] if msg else "cflib reported the link lost"
        now = self.clock()
        silent = max(0.0, now - self._last_rx)
        with self._state_lock:
            if not self._lost:
                self.last_close_after_s = silent
            if self._closed_mono is None:       # reopen times count from cflib's close
                self._closed_mono = time.monotonic()
            already = self._lost
            self._closed_by_cflib = True
            if not already:
                self._mark_lost(now)
        detail = f"{detail} (cflib closed the link after {silent:.2f} s without an answer)"
        if already:   # declared lost on silence first: one event per loss, cflib's reason logged
            log.info("%s: cflib closed the lost link: %s", self.uri, detail)
        else:
            self._emit(LinkEvent(self.uri, now, "link_lost", detail))
        self._request_reopen()

    def _on_log(self, timestamp: int, data: dict[str, float], logconf: Any) -> None:
        now = self.clock()
        t = timestamp / 1000.0
        try:
            if logconf.name == "imu":
                self._count_imu(timestamp, now)
                gyro, acc = imu_to_si((data["gyro.x"], data["gyro.y"], data["gyro.z"]),
                                      (data["acc.x"], data["acc.y"], data["acc.z"]))
                self._emit(ImuTelemetry(self.uri, t, now, gyro, acc))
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
