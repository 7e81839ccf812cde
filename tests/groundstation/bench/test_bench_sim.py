"""``bench sim`` measures the simulated firmware with the physics, and ``--full`` the whole lockstep
stack (figures are judged in the bench, never here: these check what is measured)."""

import json

from groundstation.bench.bench_sim import measure_full_stack, run_bench_sim
from groundstation.drivers.crazyradio.sim.fleet_firmware import firmware_backend


def test_bench_sim_flies_the_firmware_with_the_physics_and_reports_both(tmp_path, capsys):
    path = tmp_path / "sim.json"
    assert run_bench_sim([1, 2], 1e-3, 0.05, "rk4", "auto", str(path)) == 0
    report = json.loads(path.read_text())
    assert report["measures"] == "firmware+physics"
    assert set(report["real_time_factor"]) == set(report["physics_real_time_factor"]) == {"1", "2"}
    assert report["firmware_physics"] == report["real_time_factor"]     # the key
    for n in ("1", "2"):
        d = report["details"][n]
        # the drones took off from the floor under their firmware and hover: the firmware was in the loop
        assert d["min_height_m"] > 0.5 and d["steps"] > 0 and d["real_time_factor"] > 0.0
        assert d["firmware"] == firmware_backend(int(n))  # the loop advance chose for that size
    assert "load average" in capsys.readouterr().out


def test_bench_sim_at_another_step_measures_the_physics_alone(tmp_path):
    path = tmp_path / "sim.json"
    assert run_bench_sim([1], 2e-3, 0.05, "rk4", "auto", str(path)) == 0
    report = json.loads(path.read_text())
    assert report["measures"] == "physics" and "firmware_physics" not in report


def test_full_stack_measurement_flies_the_shipped_helix_through_the_pipelines():
    r = measure_full_stack(2, sim_s=3.0)
    assert r["sim_seconds"] > 3.0 and r["real_time_factor"] > 0.0
    assert r["failsafes"] == 0 and r["collisions"] == 0
    assert r["final_states"] and all(s != "stopped" for s in r["final_states"])


def test_one_core_pins_to_an_allowed_core_and_restores_the_affinity():
    import os

    from groundstation.bench.bench_sim import one_core

    if not hasattr(os, "sched_getaffinity"):
        return
    before = os.sched_getaffinity(0)
    with one_core() as pinning:
        now = os.sched_getaffinity(0)
        assert len(now) == 1 and now <= before and pinning == f"pinned to core {min(now)}"
    assert os.sched_getaffinity(0) == before
