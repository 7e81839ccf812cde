"""What the wheel installs: one top-level name, ``groundstation``, with the product card's folders
inside it (``groundstation.control``, ``groundstation.planning``, ``groundstation.replay``,
``groundstation.drivers``), so that a project installing ``control`` (python-control), ``drivers``,
``planning`` or ``replay`` beside it cannot merge folders with it; every module and the shipped
configs are in it."""

from __future__ import annotations

import os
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


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The project's wheel, built once for this module (not an editable install: what ``pip install .``
    puts into site-packages)."""
    out = tmp_path_factory.mktemp("wheel")
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(out), str(REPO_ROOT)],
        capture_output=True, text=True, timeout=240,
    )
    if build.returncode != 0 and "No matching distribution" in build.stderr:
        pytest.skip("no package index reachable to fetch the build backend (setuptools>=68)")
    assert build.returncode == 0, build.stderr[-2000:]
    (made,) = out.glob("*.whl")
    return made


@pytest.mark.slow
def test_the_wheel_installs_only_the_groundstation_namespace(wheel: Path) -> None:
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


def _site_packages(python: str) -> list[str]:
    code = "import sysconfig; p = sysconfig.get_paths(); print(p['purelib']); print(p['platlib'])"
    out = subprocess.run([python, "-c", code], capture_output=True, text=True, check=True).stdout
    return list(dict.fromkeys(out.split()))


@pytest.mark.slow
def test_an_installed_wheel_flies_the_hover_scenario_from_another_directory(wheel: Path,
                                                                           tmp_path: Path) -> None:
    """``pip install`` of the wheel (not editable) into a fresh venv outside the repository, then
    ``groundstation init`` and ``groundstation sim --fast --scenario hover`` from a directory that is
    neither: the configurations and scenarios come from the package data. The dependencies (numpy,
    scipy, osqp, cflib, ...) are this interpreter's, put on the new venv's path by a .pth file, so
    the test needs no package index; only the station itself is installed from the wheel."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = str(venv / "bin" / "python")
    install = subprocess.run([sys.executable, "-m", "pip", "--python", python, "install", "--quiet",
                              "--no-deps", "--no-index", str(wheel)], capture_output=True, text=True,
                             timeout=240)
    assert install.returncode == 0, install.stderr[-2000:]
    new_site = _site_packages(python)[0]
    ours = [p for p in _site_packages(sys.executable) if p not in _site_packages(python)]
    (Path(new_site) / "borrowed_dependencies.pth").write_text("".join(f"{p}\n" for p in ours))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["OPENBLAS_NUM_THREADS"] = "1"
    where = subprocess.run([python, "-c", "import groundstation; print(groundstation.__file__)"],
                           cwd=elsewhere, env=env, capture_output=True, text=True, timeout=60)
    assert where.returncode == 0, where.stderr[-2000:]
    assert Path(where.stdout.strip()).is_relative_to(venv), where.stdout   # the wheel's, not the repo's
    command = str(venv / "bin" / "groundstation")
    init = subprocess.run([command, "init", "lab"], cwd=elsewhere, env=env, capture_output=True, text=True,
                          timeout=120)
    assert init.returncode == 0, init.stderr[-2000:]
    assert (elsewhere / "lab" / "lab.toml").is_file() and (elsewhere / "lab" / "sim.toml").is_file()
    fly = subprocess.run([command, "sim", "--fast", "--scenario", "hover", "--no-rerun", "--no-record"],
                         cwd=elsewhere, env=env, capture_output=True, text=True, timeout=240)
    assert fly.returncode == 0, fly.stderr[-2000:]
    assert "hover (lockstep" in fly.stdout and "landed" in fly.stdout, fly.stdout[-2000:]
    assert "Traceback" not in fly.stderr
