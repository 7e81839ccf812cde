"""The import directions of ARCHITECTURE.md ("Directions that never reverse"), as import-linter
contracts (pyproject.toml ``[tool.importlinter]``), checked on every run of the suite.

Why the layout is assembled first: installed, the product folders are subpackages of
``groundstation`` (``control/`` is ``groundstation.control``, pyproject's ``package-dir``). In a
source checkout they sit beside ``groundstation/``; Python finds them through the editable
install's finder or through ``groundstation.__path__`` (extended when the package is imported),
but import-linter's graph builder (grimp) walks only the folder of ``groundstation/__init__.py``
and imports nothing, so a bare ``lint-imports`` in the checkout sees no ``groundstation.control``
at all (and stops with "Module 'groundstation.control' does not exist"). The test therefore builds
the tree the wheel installs out of symlinks (grimp follows them), one per entry of
``groundstation/`` and one per ``package-dir`` mapping, from pyproject itself, so that a new product
folder is covered as soon as it is packaged, and runs ``lint-imports`` there. From a shell::

    .venv/bin/python -m pytest -q tests/test_architecture.py
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import importlinter  # noqa: F401  (the contracts need it: the test extra installs it)
from repo_paths import REPO_ROOT

CONFIG = REPO_ROOT / "pyproject.toml"
CONTRACT_LINE = re.compile(r"^(?P<name>.+?) (?P<state>KEPT|BROKEN)(?: \(.*\))?$", re.MULTILINE)


def installed_layout(checkout: Path, dest: Path) -> Path:
    """``dest`` holding ``groundstation/`` as the wheel installs it, as symlinks into ``checkout``:
    every entry of ``checkout/groundstation`` and every ``groundstation.X`` of pyproject's
    ``package-dir`` (``groundstation/control`` -> ``checkout/control``, ...). Returns ``dest``."""
    mapping = tomllib.loads((checkout / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    package = dest / "groundstation"
    package.mkdir(parents=True)
    for entry in (checkout / mapping["groundstation"]).iterdir():
        if entry.name != "__pycache__":
            (package / entry.name).symlink_to(entry)
    for name, folder in mapping.items():
        parts = name.split(".")
        if len(parts) == 2 and parts[0] == "groundstation":
            (package / parts[1]).symlink_to(checkout / folder)
    return dest


def lint_imports(layout: Path, *contracts: str) -> tuple[int, str, dict[str, str]]:
    """Run ``lint-imports`` (this interpreter's import-linter) on ``layout`` with the contracts of
    pyproject.toml (only ``contracts`` if given, by id). Returns (exit code, output, {contract name:
    "KEPT" or "BROKEN"}). The working directory is the layout: import-linter puts it first on the
    path, ahead of the checkout's editable install."""
    limit = [arg for c in contracts for arg in ("--contract", c)]
    run = subprocess.run(
        [sys.executable, "-c", "from importlinter.cli import lint_imports_command; lint_imports_command()",
         str(CONFIG), "--no-cache", "--no-logo", *limit],
        cwd=layout, capture_output=True, text=True, timeout=120,
        env={**os.environ, "COLUMNS": "400", "NO_COLOR": "1"},     # one line per report line
    )
    out = run.stdout + run.stderr
    return run.returncode, out, {m["name"]: m["state"] for m in CONTRACT_LINE.finditer(out)}


def contract_names() -> dict[str, str]:
    """{id: name} of the contracts in pyproject.toml."""
    contracts = tomllib.loads(CONFIG.read_text())["tool"]["importlinter"]["contracts"]
    return {c["id"]: c["name"] for c in contracts}


def test_the_import_contracts_hold(tmp_path: Path) -> None:
    code, out, states = lint_imports(installed_layout(REPO_ROOT, tmp_path))
    names = contract_names()
    assert set(states) == set(names.values()), f"not every contract was checked:\n{out}"
    broken = sorted(name for name, state in states.items() if state != "KEPT")
    assert broken == [] and code == 0, f"broken import contracts {broken}:\n{out}"


def test_a_forbidden_import_breaks_its_contract(tmp_path: Path) -> None:
    """One line that opens a socket from the vehicle parameters breaks the functional core's
    contract, and the report names the contract and the import."""
    checkout = tmp_path / "checkout"
    checkout.mkdir()
    shutil.copy2(REPO_ROOT / "pyproject.toml", checkout)
    mapping = tomllib.loads(CONFIG.read_text())["tool"]["setuptools"]["package-dir"]
    for folder in set(mapping.values()):
        shutil.copytree(REPO_ROOT / folder, checkout / folder, ignore=shutil.ignore_patterns("__pycache__"))
    name = contract_names()["core-does-no-io"]
    code, out, states = lint_imports(installed_layout(checkout, tmp_path / "clean"), "core-does-no-io")
    assert (code, states) == (0, {name: "KEPT"}), out
    params = checkout / "control" / "vehicle" / "params.py"
    params.write_text(params.read_text() + "\nimport socket  # a deliberate violation\n")
    code, out, states = lint_imports(installed_layout(checkout, tmp_path / "violated"), "core-does-no-io")
    assert code != 0 and states == {name: "BROKEN"}, out
    assert "groundstation.control is not allowed to import socket" in out, out
    assert re.search(r"groundstation\.control\.vehicle\.params -> socket \(l\.\d+\)", out), out
