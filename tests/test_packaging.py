"""What the wheel installs: one top-level name, ``groundstation``, with the product card's folders
inside it (``groundstation.control``, ``groundstation.planning``, ``groundstation.replay``,
``groundstation.drivers``), so that a project installing ``control`` (python-control), ``drivers``,
``planning`` or ``replay`` beside it cannot merge folders with it; every module and the shipped
configs are in it."""

from __future__ import annotations

import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
from repo_paths import REPO_ROOT

PRODUCT_FOLDERS = ("control", "planning", "replay", "drivers")


def _installed_name(path: Path) -> str:
    """The dotted name a source folder or module installs as."""
    parts = path.relative_to(REPO_ROOT).with_suffix("").parts
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(("groundstation", *parts) if parts[0] in PRODUCT_FOLDERS else parts)


def test_every_package_folder_is_listed_and_mapped() -> None:
    tool = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(tool["packages"])
    folders = {
        _installed_name(init.parent / "__init__.py")
        for root in ("groundstation", *PRODUCT_FOLDERS)
        for init in (REPO_ROOT / root).rglob("__init__.py")
    }
    assert folders - listed == set(), "packages missing from pyproject's [tool.setuptools] packages"
    assert {name.split(".")[0] for name in listed} == {"groundstation"}
    mapping = tool["package-dir"]
    for folder in PRODUCT_FOLDERS:
        assert mapping[f"groundstation.{folder}"] == folder


@pytest.mark.slow
def test_the_wheel_installs_only_the_groundstation_namespace(tmp_path: Path) -> None:
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(tmp_path), str(REPO_ROOT)],
        capture_output=True, text=True, timeout=240,
    )
    if build.returncode != 0 and "No matching distribution" in build.stderr:
        pytest.skip("no package index reachable to fetch the build backend (setuptools>=68)")
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = tmp_path.glob("*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"groundstation"}
    tracked = subprocess.run(["git", "ls-files", "*.py"], cwd=REPO_ROOT, capture_output=True, text=True,
                             check=True).stdout.split()
    sources = [REPO_ROOT / f for f in tracked if f.split("/")[0] in ("groundstation", *PRODUCT_FOLDERS)]
    expected = {_installed_name(p).replace(".", "/") + ("/__init__.py" if p.name == "__init__.py" else ".py")
                for p in sources}
    assert expected - set(names) == set(), "modules left out of the wheel"
    shipped = {n for n in names if n.startswith("groundstation/configs/") and n.endswith(".toml")}
    assert "groundstation/configs/sim.toml" in shipped
    scenarios = (REPO_ROOT / "configs" / "scenarios").glob("*.toml")
    assert {f"groundstation/configs/scenarios/{p.name}" for p in scenarios} <= shipped
