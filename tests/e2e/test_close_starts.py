"""Issue 19 item 6: drones side by side at the closest spacing the configuration allows (0.3 m)
keep their columns: their planners do not push each other apart."""

from __future__ import annotations

import numpy as np

from groundstation.planning.mpc.linear_mpc import MpcConfig
from groundstation.planning.mpc.obstacle_mpc import ObstacleMpc
from groundstation.planning.scene.agent_prediction import AgentPrediction
from groundstation.planning.scene.obstacles import AgentState

#: The covariance the pipeline shares in hover (its KF): σ_p 2.6 mm, σ_v 2.7 cm/s.
KF_COVARIANCE = np.diag([2.6e-3**2] * 3 + [2.7e-2**2] * 3)


def _hover_plan(**kwargs) -> np.ndarray:
    """The plan of a drone hovering at its reference, 0.3 m beside another hovering drone."""
    mpc = ObstacleMpc(MpcConfig(time_limit_s=1.0, input_reference="model"), **kwargs)
    ref = np.zeros((21, 6))
    ref[:, 0:3] = (0.0, 0.0, 1.0)
    other = AgentState("cf2", np.array([0.3, 0.0, 1.0]), np.zeros(3), KF_COVARIANCE, 0.0)
    pred = AgentPrediction.from_state(other, 0.1, 20, 0.048, velocity_memory_s=mpc.oc.agent_velocity_memory_s)
    sol = mpc.solve(np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]), np.zeros(3), ref, agents=[pred],
                    self_radius_m=0.048)
    assert sol.solution.ok, sol.reason
    return sol.predicted


def test_a_hovering_neighbour_at_the_closest_spacing_does_not_push_the_plan_off_its_column():
    # before: the plan moved 11 cm away over its 2 s (constraint radius grown to 0.43 m by the KF's
    # velocity covariance over the horizon, the agent cost live 0.5 m beyond its threshold);
    # measured now 1.8 cm at the horizon's end, 0.1 mm at its first step
    predicted = _hover_plan()
    assert np.abs(predicted[:, 0]).max() < 0.03


def test_close_take_off_side_by_side_stays_on_its_columns(tmp_path):
    # lockstep, full pipeline, take-off only: before, 0.19-0.20 m off the columns
    from groundstation.config.station_config import load_config
    from groundstation.station import lockstep_sim as ls

    path = tmp_path / "close.toml"
    path.write_text(
        '[[drones]]\nname = "cf1"\nuri = "udp://127.0.0.1:19850"\nstart = [0.0, 0.0, 0.0]\n'
        'trajectory = { kind = "hover", duration_s = 1.0 }\n'
        '[[drones]]\nname = "cf2"\nuri = "udp://127.0.0.1:19851"\nstart = [0.3, 0.0, 0.0]\n'
        'trajectory = { kind = "hover", duration_s = 1.0 }\n[sim]\nduration_s = 5.0\n')
    sim = ls.LockstepSimulation(load_config(path))
    starts = np.array([[0.0, 0.0], [0.3, 0.0]])
    off = np.zeros(2)
    top = np.zeros(2)
    advance = ls.advance

    def watched(world, firmwares, steps):
        advance(world, firmwares, steps)
        for i in range(2):
            p = np.asarray(world.state(i).position)
            off[i] = max(off[i], float(np.hypot(*(p[:2] - starts[i]))))
            top[i] = max(top[i], p[2])

    ls.advance = watched
    try:
        sim.run(5.0)
    finally:
        ls.advance = advance
    assert top.min() > 0.8                    # both climbed most of the way
    assert off.max() < 0.03, off
