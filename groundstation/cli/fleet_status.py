"""``groundstation status``: the fleet's state as a live terminal table, over the station's API.

Asks a running station (``sim`` in real time, ``fly``: their ``[api] command_endpoint``) for
``status`` every ``--period`` and draws one row per drone: flight state, position, battery, link
and failsafes. On a terminal the table is redrawn in place; in a pipe or with ``--once`` it is
printed (once, or each period). A station that does not answer yet (still connecting its drones:
its loop polls the API only once it flies) is waited for up to ``--wait`` seconds, saying so, before
the command gives up with exit 1.
"""

from __future__ import annotations

import math
import sys
import time

WAIT_S = 15.0
"""How long to wait for a station's first answer [s]."""


def format_status(reply: dict, endpoint: str, t_wall: float | None = None) -> str:
    """The ``status`` reply as a table."""
    drones = reply.get("drones") or {}
    head = (f"{'drone':8s} {'state':14s} {'x m':>7s} {'y m':>7s} {'z m':>7s} {'battery':>8s} {'link':5s}  "
            "failsafes")
    lines = [f"station {endpoint}" + (f"  ({time.strftime('%H:%M:%S', time.localtime(t_wall))})"
                                      if t_wall is not None else ""), head, "-" * len(head)]
    for name, d in sorted(drones.items()):
        p = d.get("position") or [math.nan] * 3
        v = d.get("battery_v")
        battery = f"{v:7.2f}V" if isinstance(v, int | float) else f"{'—':>8s}"
        link = "up" if d.get("link_up") else "DOWN"
        fails = ", ".join(d.get("failsafes") or []) or "none"
        lines.append(f"{name:8s} {str(d.get('state'))[:14]:14s} {p[0]:7.2f} {p[1]:7.2f} {p[2]:7.2f} "
                     f"{battery} {link:5s}  {fails}")
    obstacles = reply.get("obstacles") or []
    lines.append(f"obstacles: {', '.join(obstacles) if obstacles else 'none'}")
    return "\n".join(lines)


def endpoint_problem(endpoint: str) -> str | None:
    """Why ``endpoint`` is not a ZeroMQ endpoint a station can bind (``tcp://HOST:PORT``, ``ipc://``),
    or None."""
    if endpoint.startswith("ipc://") and len(endpoint) > len("ipc://"):
        return None
    if not endpoint.startswith("tcp://"):
        return "expected tcp://HOST:PORT (the station's [api] command_endpoint, e.g. tcp://127.0.0.1:7770)"
    host, _, port = endpoint[len("tcp://"):].rpartition(":")
    if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        return "expected tcp://HOST:PORT with a port in 1..65535"
    return None


def run_status(endpoint: str, keys_dir: str | None = None, period_s: float = 0.5, once: bool = False,
               duration_s: float | None = None, wait_s: float = WAIT_S) -> int:
    import zmq

    from groundstation.api.station_api import StationClient

    problem = endpoint_problem(endpoint)
    if problem:
        print(f"groundstation status: --endpoint {endpoint!r}: {problem}", file=sys.stderr)
        return 2
    try:
        client = StationClient(endpoint, timeout_s=1.0, keys_dir=keys_dir)
    except (OSError, ValueError, zmq.ZMQError) as exc:
        print(f"groundstation status: cannot use {endpoint}" + (f" with the keys in {keys_dir}" if keys_dir
              else "") + f": {exc}", file=sys.stderr)
        return 2
    tty = sys.stdout.isatty() and not once
    started = time.monotonic()
    said_waiting = False
    answered = False
    try:
        while True:
            try:
                reply = client.request("status")
            except TimeoutError:
                if answered:
                    print(f"groundstation status: the station at {endpoint} stopped answering",
                          file=sys.stderr)
                    return 1
                if time.monotonic() - started > wait_s:
                    print(f"groundstation status: no answer from a station at {endpoint} within {wait_s:g} s "
                          "(is `groundstation sim` or `fly` running, with this [api] command_endpoint?)",
                          file=sys.stderr)
                    return 1
                if not said_waiting:
                    print(f"waiting for the station at {endpoint} ...", file=sys.stderr, flush=True)
                    said_waiting = True
                # a DEALER's unanswered request stays queued: a fresh socket for the next try
                client.close()
                client = StationClient(endpoint, timeout_s=1.0, keys_dir=keys_dir)
                continue
            answered = True
            if not reply.get("ok", False):
                print(f"groundstation status: the station refused: {reply.get('error')}", file=sys.stderr)
                return 1
            table = format_status(reply.get("result") or {}, endpoint, time.time())
            if tty:
                sys.stdout.write("\x1b[H\x1b[J" + table + "\n")
                sys.stdout.flush()
            else:
                print(table, flush=True)
            if once or (duration_s is not None and time.monotonic() - started >= duration_s):
                return 0
            time.sleep(period_s)
    except KeyboardInterrupt:
        return 0
    finally:
        client.close()
