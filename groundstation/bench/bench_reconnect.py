"""``groundstation bench reconnect``: how fast a link that the driver closed comes back.

cflib closes a link for good when its driver reports an error (the radio driver after
``RADIO_RETRIES_BEFORE_DISCONNECT`` unanswered packets; the UDP driver on ECONNREFUSED), and the
station reopens it at once (drivers/crazyradio/link.py). This bench closes the simulated Crazyflie's
UDP port ``closures`` times for ``close_ms`` each, over stock cflib and real loopback sockets, while
a 100 Hz setpoint stream runs, and measures per closure:

* ``detect_ms``: from the port closing to the link's ``link_lost`` event;
* ``back_ms``: from the port answering again to the link's ``reconnected`` event;
* ``setpoint_age_max_ms``: the oldest the firmware's active setpoint got (what its watchdog judges:
  it levels out past 500 ms and cuts the motors past 2000 ms, shared/reference/crtp-firmware.md
  §7.5), so ``setpoint_age_max_ms - close_ms`` is what the reopen added to the dropout.

Only UDP is measured: a Crazyradio's reopen (USB, the radio's own retries) is not simulated.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import statistics
import sys
import tempfile
import threading
import time

from groundstation.bench.bench_sim import machine_description, write_bench_json
from groundstation.drivers.crazyradio.link import CrazyflieLink, LinkConfig, LinkError
from groundstation.drivers.crazyradio.messages import LinkEvent, RpytSetpoint
from groundstation.drivers.crazyradio.sim.server import LinkFaults, SimServer, build_simulation

WATCHDOG_LEVEL_OUT_MS = 500
MAX_CLOSURES = 100
CLOSE_MS_RANGE = (20, 1900)
WAIT_S = 5.0
"""The longest wait for an event (a loss, a reopen): a closure that takes longer is a failure."""


def measure_reconnects(closures: int, close_ms: int, cache_dir: str | None = None) -> dict:
    """``closures`` port closures of ``close_ms`` each (validated); the figures above, per closure."""
    if not isinstance(closures, int) or not 1 <= closures <= MAX_CLOSURES:
        raise ValueError(f"closures must be within 1..{MAX_CLOSURES}, got {closures!r}")
    lo, hi = CLOSE_MS_RANGE
    if not isinstance(close_ms, int) or not lo <= close_ms <= hi:
        raise ValueError(f"close_ms must be within {lo}..{hi} ms, got {close_ms!r}")
    world, firmwares = build_simulation(1)
    fw = firmwares[0]
    server = SimServer(world, firmwares, base_port=0).start()
    events: list[tuple[float, str]] = []
    lock = threading.Lock()

    def on_message(msg) -> None:
        if isinstance(msg, LinkEvent):
            with lock:
                events.append((time.monotonic(), msg.kind))

    def seen(kind: str, after: float) -> float | None:
        with lock:
            return next((t for t, k in events if k == kind and t >= after), None)

    link = CrazyflieLink(server.uris[0], LinkConfig(cache_dir=cache_dir, reconnect=True),
                         on_message=on_message)
    stop = threading.Event()

    def stream() -> None:               # the station's 100 Hz setpoints, sent whatever the link says
        while not stop.wait(0.01):
            with contextlib.suppress(LinkError):
                link.send_setpoint(RpytSetpoint(0.0, 0.0, 0.0, 0))

    def one_closure() -> dict:
        age_max = 0

        def wait(predicate, timeout_s: float) -> bool:
            nonlocal age_max
            end = time.monotonic() + timeout_s
            while True:
                age_max = max(age_max, fw.commander.age_ms(fw.uptime_ms))
                if predicate() or time.monotonic() >= end:
                    return bool(predicate())
                time.sleep(0.002)

        t_close = time.monotonic()
        server.set_faults(0, LinkFaults(closed=True))
        wait(lambda: seen("link_lost", t_close) is not None, WAIT_S)
        wait(lambda: False, max(close_ms / 1e3 - (time.monotonic() - t_close), 0.0))
        t_open = time.monotonic()
        server.set_faults(0, LinkFaults())
        wait(lambda: seen("reconnected", t_open) is not None, WAIT_S)
        wait(lambda: False, 0.1)                    # the first setpoints after the reopen land
        t_lost, t_back = seen("link_lost", t_close), seen("reconnected", t_open)
        return {"detect_ms": None if t_lost is None else round((t_lost - t_close) * 1e3, 1),
                "back_ms": None if t_back is None else round((t_back - t_open) * 1e3, 1),
                "setpoint_age_max_ms": int(age_max)}

    rows: list[dict] = []
    try:
        link.connect()
        link.unlock_thrust()
        threading.Thread(target=stream, name="bench-setpoints", daemon=True).start()
        time.sleep(0.3)
        for _ in range(closures):
            rows.append(one_closure())
            time.sleep(0.2)
    finally:
        stop.set()
        link.close()
        server.stop()
    return {"rows": rows, "closures": closures, "close_ms": close_ms,
            "failed": sum(1 for r in rows if r["detect_ms"] is None or r["back_ms"] is None),
            "server_error": None if server.error is None else repr(server.error)}


def _stats(values: list[float]) -> dict:
    if not values:
        return {"p50": None, "max": None}
    return {"p50": round(statistics.median(values), 1), "max": round(max(values), 1)}


def run_bench_reconnect(closures: int = 10, close_ms: int = 300, json_path: str | None = None) -> int:
    try:
        with tempfile.TemporaryDirectory(prefix="bench-reconnect-") as cache:   # TOCs cached, as in a lab
            result = measure_reconnects(closures, close_ms, cache_dir=cache)
    except ValueError as exc:
        print(f"groundstation: error: {exc}", file=sys.stderr)
        return 2
    except LinkError as exc:
        print(f"groundstation: error: bench reconnect: {exc}", file=sys.stderr)
        return 1
    rows = result["rows"]
    detect = _stats([r["detect_ms"] for r in rows if r["detect_ms"] is not None])
    back = _stats([r["back_ms"] for r in rows if r["back_ms"] is not None])
    age = _stats([float(r["setpoint_age_max_ms"]) for r in rows])
    extra = _stats([r["setpoint_age_max_ms"] - close_ms for r in rows])
    machine = machine_description()
    print(f"bench reconnect: {closures} closures of the simulated Crazyflie's UDP port, {close_ms} ms each, "
          f"cflib over loopback; {machine['cpu']}")
    print(f"  link_lost after the close:        p50 {detect['p50']} ms, max {detect['max']} ms")
    print(f"  reconnected after the port opens: p50 {back['p50']} ms, max {back['max']} ms")
    print(f"  oldest setpoint at the firmware:  p50 {age['p50']} ms, max {age['max']} ms "
          f"(the reopen added p50 {extra['p50']} ms, max {extra['max']} ms; level-out at "
          f"{WATCHDOG_LEVEL_OUT_MS} ms)")
    if result["failed"]:
        print(f"  {result['failed']} closure(s) not seen or not reopened within {WAIT_S:g} s")
    report = {"benchmark": "reconnect", "date": datetime.datetime.now(datetime.UTC).isoformat(
        timespec="seconds"), "machine": machine, "detect_ms": detect, "back_ms": back,
        "setpoint_age_max_ms": age, "reopen_added_ms": extra, **result}
    if json_path and not write_bench_json(json_path, json.dumps(report, indent=2)):
        return 2
    return 1 if result["failed"] or result["server_error"] else 0
