"""Everyday Crazyflie tasks without another program: ``groundstation radio scan``,
``groundstation param get|set URI NAME [VALUE]`` and ``groundstation log URI VAR...``.

All go through the station's driver (drivers/crazyradio/link.py ``CrazyflieLink``: cflib, the TOC
cache, one-line errors) and work the same against real Crazyflies (``radio://``) and
``groundstation serve-sim`` (``udp://``). Bad input (an unknown parameter or log variable, a
read-only parameter, a value that is not a number, no Crazyradio to scan with) is a one-line error
naming the value, exit 2; a Crazyflie that does not answer is exit 1.
"""

from __future__ import annotations

import difflib
import math
import struct
import sys
import threading
import time

_INT_RANGES = {"uint8_t": (0, 2**8 - 1), "uint16_t": (0, 2**16 - 1), "uint32_t": (0, 2**32 - 1),
               "uint64_t": (0, 2**64 - 1), "int8_t": (-(2**7), 2**7 - 1), "int16_t": (-(2**15), 2**15 - 1),
               "int32_t": (-(2**31), 2**31 - 1), "int64_t": (-(2**63), 2**63 - 1)}
"""The integer parameter types (cflib's ParamTocElement.types) and the values each holds."""
_FLOAT_MAX = {"float": 3.4028234663852886e38, "FP16": 65504.0, "double": 1.7976931348623157e308}


def value_problem(ctype: str | None, value: float) -> str | None:
    """Why ``value`` cannot be written to a parameter of C type ``ctype``, or None."""
    if ctype in _INT_RANGES:
        lo, hi = _INT_RANGES[ctype]
        if not float(value).is_integer():
            return f"expected a whole number (the parameter is {ctype})"
        if not lo <= value <= hi:
            return f"expected {lo}..{hi} (the parameter is {ctype})"
    elif ctype in _FLOAT_MAX and abs(value) > _FLOAT_MAX[ctype]:
        return f"expected at most {_FLOAT_MAX[ctype]:g} in size (the parameter is {ctype})"
    return None


def _as_stored(ctype: str | None, value: float) -> float:
    """``value`` as the firmware stores it: a float parameter echoes its float32 (or half)."""
    if ctype == "float":
        return struct.unpack("<f", struct.pack("<f", value))[0]
    if ctype == "FP16":
        return struct.unpack("<e", struct.pack("<e", value))[0]
    return float(value)

CONNECT_TIMEOUT_S = 10.0
"""A connect with the TOCs cached takes about a second; an uncached first one over radio up to 30 s
(raise it with --timeout)."""
FIRST_ANSWER_S = 3.0
"""No answer at all within this long: the Crazyflie is off or out of range (fail fast)."""


def _err(command: str, text: str) -> None:
    print(f"groundstation {command}: {text}", file=sys.stderr)


def _like(name: str, names: list[str]) -> str:
    close = difflib.get_close_matches(name, names, n=4, cutoff=0.6)
    if not close and "." in name:
        group = name.split(".", 1)[0]
        close = [n for n in names if n.startswith(group + ".")][:4]
    return f"; did you mean {', '.join(close)}?" if close else ""


def _connect(command: str, uri: str, timeout_s: float):
    """A connected link, or (None, exit status) after a one-line error."""
    from groundstation.config.station_config import link_uri_problem
    from groundstation.drivers.crazyradio.link import CrazyflieLink, LinkConfig, LinkError

    problem = link_uri_problem(uri)
    if problem:
        _err(command, problem)
        return None, 2
    try:
        link = CrazyflieLink(uri, LinkConfig(connect_timeout_s=timeout_s, reconnect=False,
                                             first_answer_timeout_s=min(FIRST_ANSWER_S, timeout_s)))
    except LinkError as exc:
        _err(command, str(exc))
        return None, 2
    try:
        link.connect()
    except LinkError as exc:
        _err(command, f"cannot connect: {exc}")
        link.close()
        return None, 1
    return link, 0


# ----------------------------------------------------------------------------------- scan
def run_radio_scan(address: str | None = None, udp: bool = True) -> int:
    """``groundstation radio scan``: the Crazyflies the first Crazyradio hears (every channel and
    data rate) and, with ``udp``, the simulated ones on 127.0.0.1:19850-19859."""
    from groundstation.drivers.crazyradio.radio_scan import scan

    addr = None
    if address is not None:
        try:
            addr = int(address, 16)
            if not 0 <= addr < 2**40 or len(address) != 10:
                raise ValueError
        except ValueError:
            _err("radio scan", f"--address {address!r}: expected 10 hex digits, e.g. E7E7E7E7E7")
            return 2
    result = scan(addr, udp=udp)
    for uri in result.uris:
        print(uri)
    for problem in result.problems:
        _err("radio scan", problem)
    if not result.dongle:
        where = " (the simulated ones on udp:// are listed above)" if result.uris else ""
        _err("radio scan", "no Crazyradio found: plug in a Crazyradio PA or 2.0 (on Linux check the udev "
                           f"rule that lets your user open it){where}")
        return 0 if result.uris else 2
    if not result.uris:
        _err("radio scan", "a Crazyradio is there, and no Crazyflie answered on any channel: is one switched "
                           "on (and on this address)?")
        return 1
    return 0


# ---------------------------------------------------------------------------------- param
def run_param(action: str, uri: str, name: str, value: str | None = None,
              timeout_s: float = CONNECT_TIMEOUT_S) -> int:
    """``groundstation param get URI NAME`` / ``param set URI NAME VALUE``."""
    command = f"param {action}"
    number = None
    if action == "set":
        try:
            number = float(value) if value is not None else math.nan
        except ValueError:
            number = math.nan
        if not math.isfinite(number):
            _err(command, f"{name} = {value!r}: expected a finite number")
            return 2
        if number.is_integer():
            number = int(number)
    if "." not in name:
        _err(command, f"parameter {name!r}: expected group.name, e.g. stabilizer.estimator")
        return 2
    link, status = _connect(command, uri, timeout_s)
    if link is None:
        return status
    from groundstation.drivers.crazyradio.link import LinkError

    try:
        access = link.param_access(name)
        if access == "missing":
            _err(command, f"unknown parameter {name!r} on {uri}{_like(name, link.param_names())}")
            return 2
        before = link.get_param(name)
        if action == "get":
            print(f"{name} = {before}" + (" (read-only)" if access == "ro" else ""))
            return 0
        if access == "ro":
            _err(command, f"parameter {name} is read-only on {uri} (it is {before})")
            return 2
        ctype = link.param_type(name)
        problem = value_problem(ctype, number)
        if problem:
            _err(command, f"{name} = {value!r}: {problem}")
            return 2
        after = link.set_param(name, number)
        try:
            taken = float(after) in (float(number), _as_stored(ctype, number))
        except (ValueError, OverflowError, struct.error):
            taken = False
        if not taken:
            # the firmware echoes the value it keeps (a value it does not support is not taken)
            print(f"{name} = {after} (was {before}; the Crazyflie did not take {value})")
            _err(command, f"{uri} kept {name} = {after}: {value} is not a value its firmware accepts")
            return 1
        print(f"{name} = {after} (was {before})")
        return 0
    except LinkError as exc:
        _err(command, str(exc))
        return 1
    finally:
        link.close()


# ------------------------------------------------------------------------------------ log
def run_log(uri: str, variables: list[str], period_ms: int = 100, duration_s: float | None = None,
            rerun: str = "none", rrd: str | None = None, timeout_s: float = CONNECT_TIMEOUT_S) -> int:
    """``groundstation log URI VAR... [--period-ms N] [--duration S] [--rerun MODE]``: the values as
    they come (one line per sample: the Crazyflie's timestamp [ms] and each variable), and in Rerun
    as time series on the ``firmware_time`` timeline when asked."""
    bad = [v for v in variables if v.count(".") != 1 or not all(v.split("."))]
    if bad:
        _err("log", f"log variable {bad[0]!r}: expected group.name, e.g. stateEstimate.z")
        return 2
    if len(set(variables)) != len(variables):
        _err("log", "a log variable is named twice: give each once")
        return 2
    from groundstation.drivers.crazyradio.link import valid_log_period_ms

    if not valid_log_period_ms(period_ms):
        _err("log", f"--period-ms {period_ms}: expected a multiple of 10 ms in 10..2540 (cflib's unit)")
        return 2
    if rrd and rerun == "none":
        rerun = "save"                      # --rrd alone saves there, as replay's does
    if rerun == "save" and not rrd:
        _err("log", "--rerun save needs --rrd PATH (where to save it)")
        return 2
    link, status = _connect("log", uri, timeout_s)
    if link is None:
        return status
    from groundstation.drivers.crazyradio.link import LinkError

    rec = None
    try:
        names = link.log_variable_names()
        missing = [v for v in variables if v not in names]
        if missing:
            _err("log", f"no log variable {missing[0]!r} on {uri}{_like(missing[0], names)}")
            return 2
        if rerun != "none":
            rec = _rerun_stream(rerun, rrd)
        lock = threading.Lock()
        samples = [0]
        print("t_ms  " + "  ".join(variables), flush=True)

        def on_sample(ts: int, values: dict[str, float]) -> None:
            with lock:
                samples[0] += 1
                line = f"{ts}  " + "  ".join(f"{values.get(v, math.nan):.6g}" for v in variables)
                print(line, flush=True)
                if rec is not None:
                    _rerun_sample(rec, ts, values)

        link.add_log_block(variables, period_ms, on_sample)
        end = time.monotonic() + duration_s if duration_s is not None else math.inf
        try:
            while time.monotonic() < end:
                time.sleep(min(0.1, max(end - time.monotonic(), 0.0)))
        except KeyboardInterrupt:
            pass
        if samples[0] == 0:
            waited = f" in {duration_s:g} s" if duration_s is not None else ""
            _err("log", f"no sample of {', '.join(variables)} came from {uri}{waited}")
            return 1
        return 0
    except LinkError as exc:
        _err("log", str(exc))
        return 2 if "no log variable" in str(exc) or "cannot be added" in str(exc) else 1
    except BrokenPipeError:
        from groundstation.cli.console_output import quiet_stdout

        quiet_stdout()
        return 1
    finally:
        link.close()
        if rec is not None:
            rec.flush()
            rec.disconnect()


def _rerun_stream(mode: str, rrd: str | None):
    import shutil

    import rerun as rr

    rec = rr.RecordingStream("groundstation-log")
    if mode == "spawn" and shutil.which("rerun") is not None:
        rec.spawn()
    elif mode == "serve":
        rr.serve_web_viewer(open_browser=False, connect_to=rec.serve_grpc())
        print("Rerun web viewer: http://127.0.0.1:9090", file=sys.stderr)
    else:
        from pathlib import Path

        path = Path(rrd or "runs/log.rrd")
        path.parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(path))
        print(f"Rerun recording: {path} (open it with: rerun {path})", file=sys.stderr)
    return rec


def _rerun_sample(rec, ts: int, values: dict[str, float]) -> None:
    import rerun as rr

    rec.set_time("firmware_time", duration=ts / 1000.0)
    for name, value in values.items():
        rec.log(f"/log/{name.replace('.', '/')}", rr.Scalars(float(value)))
