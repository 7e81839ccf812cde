"""A hold after a blind descent starts the reference model (6.1) from the estimate: the closed loop
does not run in the descent, so the model's state from before it would begin the hold with the SMC's
reference 6-9 cm off the drone."""

from __future__ import annotations

from groundstation.config.station_config import parse_config
from groundstation.station.lockstep_sim import LockstepSimulation


def test_mocap_back_in_the_climb_holds_where_the_drone_is_not_where_the_climb_was_going():
    drone = {"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0],
             "trajectory": {"kind": "hover", "duration_s": 1.0}}
    # mocap gone for 0.6 s in the middle of the climb (0.25 s to notice, 0.35 s blind)
    cfg = parse_config({"drones": [drone],
                        "sim": {"duration_s": 4.5, "seed": 3, "faults": [
                            {"kind": "mocap_dropout", "start_s": 2.0, "duration_s": 0.6}]},
                        "mission": {"takeoff_height_m": 0.8, "hover_before_s": 0.5}}, "<test>", name="t")
    sim = LockstepSimulation(cfg, "t")
    pipeline = sim.pipelines[0]
    first_hold: list[tuple] = []

    def observe(step) -> None:
        o = step.outputs[0]
        if o.state.value == "hold" and not first_hold:
            # the SMC's reference on the first tick of the hold (the model's state after one step)
            model = pipeline.reference_model
            first_hold.append((tuple(model.position), tuple(model.velocity), o.estimate, o.velocity))

    sim.observer = observe
    summary = sim.run()
    assert summary["drones"]["cf1"]["failsafes"][:2] == ["mocap_lost", "mocap_back"]
    (p_r, v_r, p, v), = first_hold
    # where the drone is and as fast as it goes (the state from before the descent was 9 cm below
    # and climbing at 0.39 m/s while the drone was at 0.1 m/s)
    assert max(abs(a - b) for a, b in zip(p_r, p, strict=True)) < 0.01
    assert max(abs(a - b) for a, b in zip(v_r, v, strict=True)) < 0.05
