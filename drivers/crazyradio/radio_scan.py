"""Finding Crazyflies: every Crazyradio's channels, and the simulated ones on UDP, through cflib.

cflib's ``scan_interfaces`` asks each of its link drivers in turn; its radio driver *prints* (to
stdout, not its log) "Cannot find a Crazyradio Dongle" when none is plugged in, and raises on a
dongle that cannot be opened. :func:`scan` asks the radio and UDP drivers itself, with cflib's
prints caught and routed to the log at DEBUG, and says separately whether a dongle was there, so
the command line can tell "no radio" from "a radio, and no Crazyflie in range".

UDP: cflib's UDP driver probes ``udp://SCAN_ADDRESS:19850`` .. ``19859`` (its ``SCAN_ADDRESS``
environment variable, default 127.0.0.1) with one null CRTP byte and lists the ports that answer:
``groundstation serve-sim``'s drones answer it as firmware would (cflib/crtp/udpdriver.py).
"""

from __future__ import annotations

import contextlib
import io
import logging
from dataclasses import dataclass, field

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ScanResult:
    """What a scan found: ``uris`` (radio:// with channel and data rate, udp:// host and port),
    whether a Crazyradio ``dongle`` was found, and ``problems`` (one line each) a driver reported."""

    uris: tuple[str, ...]
    dongle: bool
    problems: tuple[str, ...] = field(default=())


def _quiet_call(what: str, fn, *args):
    """``fn(*args)`` with what cflib prints captured (logged at DEBUG), and its exception returned
    as the second value instead of raised."""
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            value = fn(*args)
        error = None
    except Exception as exc:  # cflib's drivers raise bare Exception for a missing dongle
        value, error = None, exc
    printed = out.getvalue().strip()
    if printed:
        log.debug("%s: cflib printed: %s", what, " | ".join(printed.splitlines()))
    return value, error, printed


def scan(address: int | None = None, *, radio: bool = True, udp: bool = True) -> ScanResult:
    """Scan the first Crazyradio (cflib's radio driver scans dongle 0) for Crazyflies on every
    channel and data rate (``address``: a 5-byte radio address, default cflib's E7E7E7E7E7), and
    the UDP ports of the simulator. Never raises for a missing dongle: ``dongle`` is False."""
    import cflib.crtp
    from cflib.crtp.radiodriver import RadioDriver
    from cflib.crtp.udpdriver import UdpDriver

    with contextlib.redirect_stdout(io.StringIO()):
        cflib.crtp.init_drivers()
    uris: list[str] = []
    problems: list[str] = []
    dongle = False
    if radio:
        driver = RadioDriver()
        found, error, printed = _quiet_call("radio scan", driver.scan_interface, address)
        dongle = error is None and not ("Cannot find" in printed and not found)
        if error is not None:
            problems.append(f"Crazyradio: {error}")
        for entry in found or ():
            uris.append(str(entry[0]))
        with contextlib.suppress(Exception):
            driver.close()
    if udp:
        found, error, _ = _quiet_call("udp scan", UdpDriver().scan_interface, None)
        if error is not None:
            problems.append(f"UDP: {error}")
        uris.extend(str(entry[0]) for entry in found or ())
    return ScanResult(tuple(uris), dongle, tuple(problems))
