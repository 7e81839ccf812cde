"""docs/hardware.md's first-flight procedure walked against the simulated back end: the guide's own
first-hover file, checked with ``groundstation check --sim``; a drone placed on y = 0 is a no-go
that says what to do, and once moved off it the check is go. And the lab template the guide starts
from (configs/lab.example.toml) loads and follows the guide's advice."""

from __future__ import annotations

import itertools
import json
import re
from pathlib import Path

import pytest
from repo_paths import REPO_ROOT

from groundstation.cli.preflight_check import FLOOR_TOLERANCE_M, run_check_command
from groundstation.config.station_config import load_config

ROOT = REPO_ROOT
GUIDE = ROOT / "docs" / "hardware.md"
LAB_EXAMPLE = ROOT / "configs" / "lab.example.toml"


def _first_hover_file() -> str:
    """The TOML block of the guide's §6.4 (the file it tells the user to write)."""
    text = GUIDE.read_text()
    section = text[text.index("### 6.4 "):]
    match = re.search(r"```toml\n(.*?)```", section, re.S)
    assert match, "docs/hardware.md §6.4 has no ```toml block"
    return match.group(1)


def test_the_lab_example_loads_z_up_with_starts_off_both_axes_and_channels_at_most_83():
    text = LAB_EXAMPLE.read_text()
    cfg = load_config(LAB_EXAMPLE)
    assert cfg.mocap.up_axis == "z"
    assert re.search(r"^connect_timeout_s\s*=", text, re.M) and re.search(r"^firmware\s*=", text, re.M)
    for d in cfg.drones:
        assert abs(d.start[1]) > FLOOR_TOLERANCE_M + 0.2, d       # off y = 0, with margin
        assert abs(d.start[0]) > 0.2, d                             # and off x = 0
        channel = int(d.uri.split("/")[3])
        assert channel <= 83, d.uri
        assert d.firmware in ("release", "uncompensated")
    channels = sorted(int(d.uri.split("/")[3]) for d in cfg.drones)
    assert all(b - a >= 2 for a, b in itertools.pairwise(channels)), channels


TIMED_ROWS = {"radio link", "rigid body", "clock sync"}
"""Rows that judge a real-time latency or rate: a busy machine (the suite runs beside other work) can
push loopback past their bounds, so the procedure's verdict is asserted on the other rows."""


def _check(path: Path, tmp_path: Path) -> tuple[int, dict[str, dict]]:
    """``groundstation check --config PATH --sim --json``: its exit status and rows by item."""
    out = tmp_path / "check.json"
    status = run_check_command(str(path), sim=True, window_s=1.0, json_path=str(out))
    rows = json.loads(out.read_text())["rows"]
    return status, {r["item"]: r for r in rows if r["subject"] == "cf1"} | {
        f"motive {r['item']}": r for r in rows if r["subject"] == "motive"}


def _untimed_no_go(rows: dict[str, dict]) -> list[str]:
    return [item for item, r in rows.items()
            if not r["go"] and item.removeprefix("motive ") not in TIMED_ROWS]


@pytest.mark.realtime   # the check listens to a simulated back end on the wall clock
def test_the_guides_first_hover_checks_no_go_on_y_0_and_go_once_moved_off(tmp_path, capsys):
    guide_file = _first_hover_file()
    start = re.search(r"^start = \[([^\]]*)\]", guide_file, re.M)
    assert start, "the first-hover file has no start"
    x, y, _ = (float(v) for v in start.group(1).split(","))
    assert abs(y) > FLOOR_TOLERANCE_M, "the guide's own start must be off y = 0"
    path = tmp_path / "my-first-hover.toml"
    # step 1, as a user who put the drone on the room's x axis: the check cannot tell the up axis
    path.write_text(guide_file.replace(start.group(0), f"start = [{x}, 0.0, 0.0]"))
    status, rows = _check(path, tmp_path)
    out = capsys.readouterr().out
    assert status == 1
    assert "TOC" in out and "connect_timeout_s" in out           # the cache the first connect fills
    assert _untimed_no_go(rows) == ["up axis"], rows
    assert rows["up axis"]["value"].startswith("ambiguous") and "off y = 0" in rows["up axis"]["need"]
    line = next(line for line in out.splitlines() if line.startswith("cf1") and " up axis " in line)
    assert "NO-GO" in line and "off y = 0" in line, out
    # step 2, the drone and its start moved off y = 0, as the guide's file has it: go
    path.write_text(guide_file)
    status, rows = _check(path, tmp_path)
    out = capsys.readouterr().out
    assert rows["up axis"]["go"] and _untimed_no_go(rows) == [], rows
    assert status == (0 if all(r["go"] for r in rows.values()) else 1)
    assert (out.splitlines()[-2] == "GO: every check passed") == (status == 0), out
