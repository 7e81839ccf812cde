"""The MPC planner in closed loop with the position SMC and the simulated drone
(groundstation/bench/bench_mpc.py).

These fly the lockstep simulator (firmware + physics), so they are deterministic; they are the
issue's scenarios at full length and take tens of seconds."""

from __future__ import annotations

import numpy as np
import pytest

from groundstation.bench.bench_mpc import (
    THESIS_ELLIPSOID,
    ellipsoid_distance,
    obstacle_scenario,
    planner_timing,
    swap_scenario,
)
from groundstation.planning.mpc.linear_mpc import MpcConfig
from groundstation.planning.scene.obstacles import Ellipsoid

#: The solver's time limit is a real-time safeguard; under test the machine may be slow, and the
#: planner's behaviour, not its speed, is under test (speed is `groundstation bench mpc`'s job).
NO_TIME_LIMIT = MpcConfig(time_limit_s=1.0)


def test_ellipsoid_distance_matches_brute_force():
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    e = Ellipsoid((1.0, -0.5, 2.0), (0.4, 0.2, 0.3), rotation=rot)
    rng = np.random.default_rng(0)
    pts = e.centre + rng.normal(0, 0.8, (40, 3))
    # brute force: a dense sampling of the surface
    u, v = np.meshgrid(np.linspace(0, np.pi, 300), np.linspace(0, 2 * np.pi, 600))
    local = np.stack([np.sin(u) * np.cos(v), np.sin(u) * np.sin(v), np.cos(u)], -1).reshape(-1, 3)
    surface = (local * e.half_axes) @ rot.T + e.centre
    d = ellipsoid_distance(e, pts)
    for p, dp in zip(pts, d, strict=True):
        phi = float((p - e.centre) @ e.shape_matrix() @ (p - e.centre))
        if phi > 1.0:
            assert dp == pytest.approx(np.min(np.linalg.norm(surface - p, axis=1)), abs=3e-3)
        else:
            assert dp <= 0.0


@pytest.mark.slow
def test_thesis_obstacle_scenario_with_lambda_estimation():
    """SPEC §5.7: origin → [3, 3, 3] past the ellipsoid, Λ_actual = 0.5 I, MPC starting from I."""
    r = obstacle_scenario(estimate_lambda=True, duration_s=20.0, mpc_config=NO_TIME_LIMIT)
    assert r["reached"]
    assert r["min_clearance_m"] > 0.0                 # the drone's sphere never touched the ellipsoid
    assert np.all(np.abs(np.asarray(r["lambda_c_final"]) - 0.5) < 0.05)   # within 10 % of 0.5
    assert r["fallbacks"] == 0
    # the straight line passes through the centre: the planner really went round
    assert ellipsoid_distance(THESIS_ELLIPSOID, np.array([[2.0, 2.0, 2.0]]))[0] < 0


@pytest.mark.slow
def test_four_drones_swap_across_an_ellipsoid_without_conflict():
    r = swap_scenario(4, duration_s=22.0, mpc_config=NO_TIME_LIMIT)
    assert r["collisions"] == 0
    assert r["min_pair_distance_m"] > r["constraint_distance_m"]      # (6.18)
    assert r["inside_ellipsoid"] == 0 and r["min_clearance_m"] > 0.0
    assert r["all_reached"]


def test_planner_timing_runs_the_swap_without_fallbacks():
    r = planner_timing(obstacles=1, agents=4, ticks=25, mpc_config=NO_TIME_LIMIT)
    assert r["solves"] == 125 and r["fallbacks"] == 0
    assert 0.0 < r["osqp_p50"] <= r["p50"]


def test_cvxpy_solves_the_same_qp():
    """Benchmark extra (pip install -e '.[bench]'); CI installs only the test extra."""
    pytest.importorskip("cvxpy", reason="cvxpy is a benchmark extra, not installed here")
    r = planner_timing(obstacles=4, agents=4, ticks=12, cvxpy_ticks=10, mpc_config=NO_TIME_LIMIT)
    c = r["cvxpy"]
    assert c["ticks"] >= 8
    assert c["max_abs_diff_delta_u"] < 5e-2         # m/s per sample, OSQP at eps 1e-3
    assert c["max_abs_diff_delta_u_osqp_tight"] < 1e-4   # the same QP: same solution at tight tolerance


def test_flights_are_written_as_a_rerun_recording(tmp_path):
    """`bench mpc --rrd` draws the flights for Rerun: the file is a Rerun recording (RRF2 header)
    that grows with what was logged."""
    from groundstation.bench.bench_mpc import DroneTask, fly
    from groundstation.views.planner_view import PlannerRecording

    flights = fly([DroneTask("cf1", (0.0, 0.0, 0.0), (0.5, 0.0, 0.5))], [THESIS_ELLIPSOID], duration_s=2.0,
                  mpc_config=NO_TIME_LIMIT)
    empty, full = tmp_path / "empty.rrd", tmp_path / "flight.rrd"
    with PlannerRecording(empty):
        pass
    with PlannerRecording(full) as rec:
        rec.add_scenario("obstacle", flights, [THESIS_ELLIPSOID])
    assert full.read_bytes()[:4] == b"RRF2"
    assert full.stat().st_size > empty.stat().st_size + 1000
