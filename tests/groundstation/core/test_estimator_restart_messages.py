"""A clean flight prints no estimator warning: the ESEKF's restart on the floor after a landing (the
touchdown's impact, the motors' stop) is said at INFO, as the KF's re-initialisation there is."""

from __future__ import annotations

import dataclasses
import logging

from groundstation.config.shipped_configs import SCENARIO_DIR
from groundstation.config.station_config import load_config
from groundstation.station.lockstep_sim import LockstepSimulation


def test_a_clean_esekf_hover_warns_of_no_estimator_restart(caplog):
    cfg = load_config(SCENARIO_DIR / "hover.toml")
    esekf = tuple(dataclasses.replace(d, estimator="esekf") for d in cfg.drones)
    cfg = dataclasses.replace(cfg, drones=esekf)
    with caplog.at_level(logging.INFO):
        summary = LockstepSimulation(cfg, "esekf-hover").run(duration_s=30.0)
    assert summary["drones"]["cf1"]["final_state"] == "landed"
    restarts = [r for r in caplog.records if "restarted from mocap" in r.getMessage()
                or "re-initialised from mocap" in r.getMessage()]
    assert all(r.levelno == logging.INFO for r in restarts), [(r.levelname, r.getMessage())
                                                              for r in restarts]
