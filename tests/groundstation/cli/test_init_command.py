"""``groundstation init``: a lab's configuration to start from, never over the user's files."""

from __future__ import annotations

from pathlib import Path

from groundstation.cli.main import main
from groundstation.config.station_config import load_config


def test_init_writes_a_lab_and_a_sim_configuration_that_load(tmp_path: Path, capsys) -> None:
    target = tmp_path / "my-lab"          # missing: created (its parent exists)
    assert main(["init", str(target)]) == 0
    lab, sim = load_config(target / "lab.toml"), load_config(target / "sim.toml")
    assert all(d.uri.startswith("radio://") for d in lab.drones) and len(lab.drones) == 2
    assert all(d.uri.startswith("udp://") for d in sim.drones)
    out = capsys.readouterr().out
    assert f"groundstation check --config {target / 'lab.toml'}" in out


def test_init_never_replaces_a_file_without_force(tmp_path: Path, capsys) -> None:
    mine = tmp_path / "lab.toml"
    mine.write_text("# my edited lab\n")
    assert main(["init", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert str(mine) in err and "nothing was written" in err and "--force" in err
    assert mine.read_text() == "# my edited lab\n" and not (tmp_path / "sim.toml").exists()
    assert main(["init", str(tmp_path), "--force"]) == 0
    assert "groundstation init" in mine.read_text() and (tmp_path / "sim.toml").is_file()


def test_init_into_a_directory_whose_parent_is_missing_names_it(tmp_path: Path, capsys) -> None:
    assert main(["init", str(tmp_path / "nope" / "lab")]) == 2
    err = capsys.readouterr().err
    assert f"the directory {tmp_path / 'nope'} does not exist" in err


def test_init_into_a_file_is_refused(tmp_path: Path, capsys) -> None:
    f = tmp_path / "lab"
    f.write_text("x")
    assert main(["init", str(f)]) == 2
    assert "is a file: expected a directory" in capsys.readouterr().err
