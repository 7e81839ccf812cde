"""Hostile input on loopback while a real-time simulated flight runs (groundstation/bench/bench_attack.py):
a separate process floods the station's NatNet socket with malformed datagrams and its ZeroMQ API
with malformed requests, and sends a burst of frames with forged rigid-body ids; the flight must be
as a clean one (no failsafe, the tracking error within the clean flight's and a margin), the bad input
counted and the client's per-body state bounded."""

from __future__ import annotations

from realtime_runs import skip_if_lagged

from groundstation.bench.bench_attack import fly, judge

ATTACKED_RMSE_MAX_M = 0.02
"""The attacked 6 s helix's tracking error bound [m]. The clean helix tracks at 0.5-0.7 cm since
issue 19 (docs/BENCHMARKS.md: `bench attack`'s 15 s helix, 0.69 cm on an idle machine); the
defects the attack found cost +2 cm and +9 cm (2.5-2.7 cm and 9.5-9.7 cm), and a fresh-clone run
with the flood's CPU on two cores shared with the simulated back end measured 1.22 cm. The ratio
to a clean flight flown beside it (15 %) is `bench attack`'s to judge: in the suite it compared two
real-time flights on a machine whose load differed between them, and failed under load."""


def test_a_flight_under_a_malformed_natnet_and_api_flood_counts_it_all_and_lands_on_track():
    attacked, sent, counted = fly(6.0, 6.0, natnet_rate=1000.0, api_rate=200.0)
    assert sent["natnet"] >= 5000 and sent["api"] >= 500, sent
    # the garbage was seen and counted: malformed, or (not a frame, not from Motive's command port)
    # dropped unread as foreign (how much of it the kernel's socket buffer held for a station a busy
    # machine slowed down is judged below, with the flight)
    garbage = counted["natnet_malformed"] + counted["natnet_foreign_datagrams"]
    assert garbage > 0 and counted["natnet_invalid_poses"] > 0 and counted["api_errors"] > 100
    # the forged-id burst reached the client, which gave state to at most max_bodies bodies
    assert sent["burst_frames"] > 0 and counted["natnet_table_full"] + counted["natnet_ignored_bodies"] > 0
    assert counted["natnet_bodies_with_state"] <= counted["natnet_max_bodies"]
    assert counted["natnet_bodies_named"] == 1                          # no forged model list taken
    # how the flight went is judged only if the run kept real time (tests/realtime_runs.py)
    skip_if_lagged(attacked)
    assert garbage > 0.5 * sent["natnet"], (garbage, sent)
    d = attacked["drones"]["cf1"]
    assert d["final_state"] == "landed" and d["failsafes"] == [], d
    assert d["rmse_m"] is not None and d["rmse_m"] <= ATTACKED_RMSE_MAX_M, d


def _facts(rmse: float, final: str = "landed", failsafes=()):
    return {"rmse_m": rmse, "final_state": final, "failsafes": list(failsafes)}


def test_the_judge_fails_a_degraded_flight_and_uncounted_input():
    counted = {"natnet_malformed": 10, "natnet_invalid_poses": 0, "natnet_out_of_order": 0, "api_errors": 5}
    sent = {"natnet": 100, "api": 10}
    assert judge(_facts(0.10), _facts(0.109), sent, counted)["passed"]
    assert not judge(_facts(0.10), _facts(0.111), sent, counted)["passed"]
    # a flight tracked at millimetres: 3 mm more is allowed, 3.1 mm more is not
    assert judge(_facts(0.006), _facts(0.0089), sent, counted)["passed"]
    assert not judge(_facts(0.006), _facts(0.0091), sent, counted)["passed"]
    assert not judge(_facts(0.10), _facts(0.10, "hold", ["mocap_lost"]), sent, counted)["passed"]
    never_flew = judge(_facts(None, "emergency"), _facts(0.10), sent, counted)   # no mission: no ratio
    assert not never_flew["passed"] and never_flew["rmse_ratio"] is None
    silent = dict(counted, natnet_malformed=0)
    assert "no malformed NatNet datagram was counted" in judge(_facts(0.1), _facts(0.1), sent, silent)["why"]


def test_the_judge_fails_unbounded_body_state_and_growing_memory():
    sent = {"natnet": 100, "api": 10, "burst_frames": 200}
    counted = {"natnet_malformed": 10, "natnet_invalid_poses": 0, "natnet_out_of_order": 0, "api_errors": 5,
               "natnet_ignored_bodies": 0, "natnet_table_full": 199_745, "natnet_bodies_with_state": 256,
               "natnet_max_bodies": 256}
    flat = {"attacked": {"growth_mb": 1.3}}
    assert judge(_facts(0.1), _facts(0.1), sent, counted, flat)["passed"]
    grown = judge(_facts(0.1), _facts(0.1), sent, counted, {"attacked": {"growth_mb": 200.0}})
    assert not grown["passed"] and "memory grew 200.0 MB" in grown["why"][0]
    unbounded = dict(counted, natnet_bodies_with_state=200_001, natnet_max_bodies=None)   # the old client
    assert not judge(_facts(0.1), _facts(0.1), sent, unbounded, flat)["passed"]
    untouched = dict(counted, natnet_table_full=0, natnet_bodies_with_state=1)
    why = judge(_facts(0.1), _facts(0.1), sent, untouched, flat)["why"]
    assert "no forged rigid-body id reached" in why[0]
