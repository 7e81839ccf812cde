"""The terminal's log lines: one line each, rate-limited, never a traceback (cflib's included);
and ``check`` with no Crazyradio plugged in: the go/no-go table, no library noise before it."""

from __future__ import annotations

import io
import logging
import subprocess
import sys
from pathlib import Path

import pytest
from repo_paths import REPO_ROOT

from groundstation.cli.terminal_logging import RepeatFilter, install_terminal_logging, one_line


def _record(msg: str, *args, name: str = "cflib.crazyflie", exc_info=None) -> logging.LogRecord:
    return logging.LogRecord(name, logging.ERROR, __file__, 1, msg, args, exc_info)


def test_a_traceback_in_the_message_is_cut_to_its_last_line() -> None:
    text = ("Couldn't load link driver: %s\n\n%s", "boom",
            'Traceback (most recent call last):\n  File "x.py", line 1\n    f()\nException: boom\n')
    line = one_line(_record(*text))
    assert "\n" not in line and "Traceback" not in line
    assert line == "Couldn't load link driver: boom (Exception: boom)"


def test_an_attached_exception_is_named_not_printed_whole() -> None:
    try:
        raise ValueError("bad packet")
    except ValueError:
        rec = _record("decode failed", exc_info=sys.exc_info())
    assert one_line(rec) == "decode failed (ValueError: bad packet)"


def test_a_record_with_wrong_format_arguments_still_gives_a_line() -> None:
    assert "%d" in one_line(_record("value %d", "not-a-number"))


def test_the_same_line_is_held_back_within_the_period_and_counted() -> None:
    now = [0.0]
    f = RepeatFilter(period_s=10.0, clock=lambda: now[0])
    assert f.filter(_record("link error %s", 1))
    assert not f.filter(_record("link error %s", 2))     # the same template: held back
    assert f.filter(_record("other text"))                # another line passes
    now[0] = 10.5
    rec = _record("link error %s", 3)
    assert f.filter(rec) and rec.held_back == 1


def test_library_lines_go_through_the_station_handler_on_one_line() -> None:
    out = io.StringIO()
    handler = install_terminal_logging(stream=out, environ={})
    try:
        logging.getLogger("cflib.crtp.radiodriver").warning("Got link error callback [%s]\n\nTraceback "
                                                     "(most recent call last):\n  x\nOSError: gone", "e")
        logging.getLogger("cflib.crtp.radiodriver").warning("Got link error callback [%s]\n\nTraceback "
                                                     "(most recent call last):\n  x\nOSError: gone", "f")
        logging.getLogger("groundstation.station.fleet").info("not shown at the default level")
    finally:
        logging.getLogger().removeHandler(handler)
    lines = out.getvalue().splitlines()
    assert lines == ["groundstation: cflib: Got link error callback [e] (OSError: gone)"]


def test_a_bad_level_is_named_and_warning_used() -> None:
    out = io.StringIO()
    handler = install_terminal_logging(stream=out, environ={"GROUNDSTATION_LOG": "loud"})
    try:
        assert handler.level == logging.WARNING
    finally:
        logging.getLogger().removeHandler(handler)
    assert "GROUNDSTATION_LOG='loud' is not a level" in out.getvalue()


@pytest.mark.slow
def test_check_with_no_crazyradio_prints_the_table_and_no_traceback(tmp_path: Path) -> None:
    """The lab example's drones (radio:// URIs) with no Crazyradio plugged in (CI has none; a
    machine with one skips), Motive pointed at loopback where nobody streams."""
    text = (REPO_ROOT / "configs" / "lab.example.toml").read_text()
    text = (text.replace('server = "192.168.1.10"', 'server = "127.0.0.1"')
                .replace('interface = "192.168.1.20"', 'interface = "127.0.0.1"')
                .replace("multicast = true ", "multicast = false "))
    cfg = tmp_path / "lab.toml"
    cfg.write_text(text)
    out = subprocess.run([sys.executable, "-m", "groundstation", "check", "--config", str(cfg), "--window",
                          "0.5"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    if "Cannot find a Crazyradio Dongle" not in out.stdout:
        pytest.skip("a Crazyradio seems to be plugged in here: this test needs none")
    assert out.returncode == 1                                   # no-go, not a crash
    assert "subject  check" in out.stdout and "NO-GO" in out.stdout
    radio_rows = [ln for ln in out.stdout.splitlines() if "radio link  " in ln]
    assert len(radio_rows) == 2 and all("plug in a Crazyradio" in ln for ln in radio_rows)
    assert "Traceback" not in out.stdout + out.stderr
    # cflib's own copy of the reason is not printed beside the table's
    assert "Couldn't load link driver" not in out.stderr, out.stderr
    assert all(len(ln) < 400 for ln in out.stderr.splitlines())
