"""``groundstation init [DIR]``: a lab's configuration to start from.

Writes ``lab.toml`` (the shipped ``lab.example.toml``: a real OptiTrack room, two Crazyflies on
Crazyradios) and ``sim.toml`` (the default simulated flight) into DIR, from the package data of
the installed station, so that an install from a wheel has them as well as a checkout. A file that
is already there is never replaced unless ``--force`` is given: if either exists, nothing is
written. Each written file is parsed back with the station's own checks before the
command says it is done.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from groundstation import __version__
from groundstation.config.shipped_configs import CONFIG_DIR

INIT_FILES = (("lab.toml", "lab.example.toml"), ("sim.toml", "sim.toml"))
"""(written name, shipped name) of the files ``init`` writes."""


def _header(shipped: str) -> str:
    return (f"# Written by `groundstation init` (groundstation {__version__}) from the shipped "
            f"{shipped}.\n")


def run_init(directory: str, force: bool = False) -> int:
    """Write the starting configuration into ``directory`` (created if missing: its parent must
    exist, the CLI checked that). Returns the exit status: 0 written, 2 refused."""
    from groundstation.config.station_config import ConfigError, load_config

    target = Path(directory)
    sources = []
    for name, shipped in INIT_FILES:
        src = CONFIG_DIR / shipped
        try:
            text = src.read_text(encoding="utf-8")
        except OSError as exc:
            print(f"groundstation init: the shipped {shipped} cannot be read ({src}: "
                  f"{exc.strerror or exc}): reinstall the station", file=sys.stderr)
            return 2
        sources.append((target / name, _header(shipped) + text))
    existing = [str(path) for path, _ in sources if path.exists() or path.is_symlink()]
    if existing and not force:
        print(f"groundstation init: {', '.join(existing)} already exist(s): nothing was written "
              "(--force replaces them)", file=sys.stderr)
        return 2
    try:
        target.mkdir(exist_ok=True)
        for path, text in sources:
            tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
            tmp.write_text(text, encoding="utf-8")
            os.replace(tmp, path)       # never a half-written configuration
    except OSError as exc:
        print(f"groundstation init: cannot write into {target}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    for path, _ in sources:
        try:
            cfg = load_config(path)
        except ConfigError as exc:       # a shipped file the station itself refuses: a packaging bug
            print(f"groundstation init: {path} was written but does not load: {exc}", file=sys.stderr)
            return 2
        print(f"wrote {path} ({len(cfg.drones)} drone(s): {', '.join(d.name for d in cfg.drones)})")
    lab = target / "lab.toml"
    print("next:\n"
          f"  groundstation sim --fast --config {target / 'sim.toml'}   fly the simulated flight\n"
          f"  edit {lab}: the Motive PC's and this laptop's addresses, the drones' radio URIs, the geofence\n"
          f"  groundstation check --config {lab}   the preflight go/no-go table (no motor spins)\n"
          f"  groundstation fly --config {lab}     fly (runs the check first)")
    return 0
