"""The KF's model (5.2) is told the force the SMC's command gives, m̄ g T/T̂_h (T̂_h the hover thrust
learned in flight), not the command in the thrust map's newtons: with an unknown payload the map's
newtons were a constant acceleration error that biased the KF's velocity, and the SMC held the
drone below its reference by it."""

from __future__ import annotations

import numpy as np

from groundstation.config.station_config import parse_config
from groundstation.station.lockstep_sim import LockstepSimulation


def test_a_hover_with_an_unknown_6_g_payload_holds_its_height():
    drone = {"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0], "payload_grams": 6.0,
             "trajectory": {"kind": "hover", "duration_s": 3.0}}
    cfg = parse_config({"drones": [drone], "sim": {"duration_s": 7.0, "seed": 3},
                        "mission": {"takeoff_height_m": 0.5, "hover_before_s": 0.5}}, "<test>", name="t")
    sim = LockstepSimulation(cfg, "t")
    dz: list[float] = []

    def observe(step) -> None:
        o = step.outputs[0]
        if o.state.value == "mission":
            dz.append(float(step.positions[0][2] - o.reference[2]))

    sim.observer = observe
    sim.run()
    assert len(dz) > 250
    # the last 1.5 s of the hover, the hover thrust learned: within 2.5 cm (told the map's newtons,
    # 3.7 cm low)
    assert abs(float(np.mean(dz[-150:]))) < 0.025
    assert sim.pipelines[0].counters.estimator_resets == 0
