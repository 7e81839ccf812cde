"""The configuration the station ships: the default flight (``sim.toml``), the scenarios
(``scenarios/*.toml``), and fleets made of a configuration's first drone."""

from __future__ import annotations

import dataclasses
import math
from importlib import resources
from pathlib import Path

from groundstation.config.station_config import Config, ConfigError, parse_radio_uri, validate


def _shipped_config_dir() -> Path:
    """The shipped configs' folder, found as package data through ``importlib.resources``: installed
    (a wheel, editable or not) it is ``groundstation/configs`` inside the package; in a checkout on
    PYTHONPATH the package path covers the checkout's top (groundstation/__init__.py), so it is the
    top-level configs/. A pip install unpacks the data to files, so the folder is a real one."""
    try:
        sim = resources.files("groundstation.configs").joinpath("sim.toml")
    except ModuleNotFoundError:    # a damaged install without its package data
        sim = None
    if isinstance(sim, Path) and sim.is_file():
        return sim.parent
    # (callers then name the missing file: "...configs/sim.toml: cannot read the configuration")
    return Path(__file__).resolve().parents[1] / "configs"


CONFIG_DIR = _shipped_config_dir()
"""The shipped configuration (``sim.toml``, ``lab.example.toml``)."""
SCENARIO_DIR = CONFIG_DIR / "scenarios"


def _copy_uri(uri: str, k: int) -> str:
    """The link of copy ``k`` of a drone: the next UDP port, or on a radio the same Crazyradio and
    channel with the next address (so that the radio budget judges the copies as a lab's fleet)."""
    if uri.startswith("udp://"):
        return f"udp://127.0.0.1:{19850 + k}"
    if uri.startswith("radio://"):
        r = parse_radio_uri(uri)
        return f"radio://{r.dongle}/{r.channel}/{r.datarate}/{(r.address + k) & 0xFFFFFFFFFF:010X}"
    return f"{uri}-{k}"


def with_drone_count(cfg: Config, n: int) -> Config:
    """``n`` copies of the first drone on a grid 0.8 m apart, centred in the geofence."""
    if n < 1 or n > 20:
        raise ConfigError(f"--drones must be within 1..20, got {n}")
    first = cfg.drones[0]
    cols = math.ceil(math.sqrt(n))
    spacing = 0.8
    lo, hi = cfg.safety.geofence_lower, cfg.safety.geofence_upper
    cx, cy = (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2
    rows = math.ceil(n / cols)
    drones = []
    for k in range(n):
        r, c = divmod(k, cols)
        start = (cx + (c - (cols - 1) / 2) * spacing, cy + (r - (rows - 1) / 2) * spacing, first.start[2])
        dx, dy = start[0] - first.start[0], start[1] - first.start[1]
        traj = first.trajectory
        shift = dataclasses.replace(
            traj,
            centre=(traj.centre[0] + dx, traj.centre[1] + dy, traj.centre[2]),
            position=None
            if traj.position is None
            else (traj.position[0] + dx, traj.position[1] + dy, traj.position[2]),
            points=tuple((p[0] + dx, p[1] + dy, p[2]) for p in traj.points),
        )
        uri = _copy_uri(first.uri, k)
        # everything else as the first drone's (estimator, payload, firmware build, heading)
        drones.append(dataclasses.replace(first, name=f"cf{k + 1}", uri=uri, rigid_body=f"cf{k + 1}",
                                          start=start, trajectory=shift))
    out = dataclasses.replace(cfg, drones=tuple(drones))
    try:
        validate(out)
    except ConfigError as exc:
        raise ConfigError(f"{exc} (--drones {n} flies copies of the first drone on a grid "
                          f"{spacing} m apart, each trajectory shifted with its start)") from None
    return out
