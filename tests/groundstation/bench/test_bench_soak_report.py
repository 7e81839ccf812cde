"""``bench soak``'s figures from its samples (groundstation/bench/bench_soak.py): the memory slope
[MB/min] after the warm-up, the deadline-miss drift and the verdict, without flying."""

from __future__ import annotations

import pytest

from groundstation.bench.bench_soak import FLAT_MB_PER_MIN, WARM_UP_S, _report, miss_drift, slope_per_min


def _samples(minutes: float, mb_per_min: float, misses_per_min: float, drift_per_min2: float = 0.0) -> list:
    out, misses = [], 0.0
    t = 10.0
    while t <= minutes * 60.0:
        m = t / 60.0
        misses += (misses_per_min + drift_per_min2 * m) * 10.0 / 60.0
        # a warm-up that allocates 30 MB in its first minute, then the steady slope (and 0.3 MB of noise)
        rss = 100.0 + min(t, WARM_UP_S) / WARM_UP_S * 30.0 + mb_per_min * m + (0.3 if int(t) % 20 else 0.0)
        out.append({"t": t, "rss_mb": {"station": rss}, "deadline_misses": int(misses), "loop_misses": 0,
                    "ticks": int(t * 100)})
        t += 10.0
    return out


def _summary(failsafes=()) -> dict:
    drone = {"tick_p99_ms": 1.0, "rmse_m": 0.05, "final_state": "landed", "failsafes": list(failsafes)}
    return {"duration_s": 1800.0, "drones": {"cf1": drone}, "collisions": 0,
            "loop": {"lateness_p99_ms": 2.0, "deadline_misses": 0}}


def test_the_memory_slope_is_fitted_after_the_warm_up():
    assert slope_per_min([(0.0, 1.0), (60.0, 2.0), (120.0, 3.0)]) == pytest.approx(1.0)
    assert slope_per_min([(5.0, 1.0)]) is None
    leaking = _report(30, 1, _samples(30, 0.16, 2.0), _summary(), {})
    assert leaking["rss_mb"]["station"]["slope_mb_per_min"] == pytest.approx(0.16, abs=0.01)
    assert leaking["verdict"]["memory_flat"] is False
    flat = _report(30, 1, _samples(30, 0.0, 2.0), _summary(), {})
    assert abs(flat["rss_mb"]["station"]["slope_mb_per_min"]) < FLAT_MB_PER_MIN      # the warm-up is left out
    assert flat["verdict"] == {"memory_flat": True, "misses_drift": False, "failsafes": 0}


def test_misses_that_grow_through_the_run_are_a_drift_and_failsafes_are_counted():
    steady = miss_drift(_samples(30, 0.0, 6.0))
    assert steady["first_half_per_min"] == pytest.approx(6.0, abs=0.5)
    assert steady["second_half_per_min"] == pytest.approx(6.0, abs=0.5)
    growing = _report(30, 1, _samples(30, 0.0, 1.0, drift_per_min2=1.0), _summary(["mocap_lost"]), {})
    assert growing["miss_drift"]["slope_per_min2"] == pytest.approx(1.0, abs=0.2)
    assert growing["verdict"]["misses_drift"] is True
    assert growing["failsafe_count"] == 1 and growing["verdict"]["failsafes"] == 1


def test_a_flight_that_ended_within_its_warm_up_has_no_slope_and_no_verdict_on_memory():
    short = _report(5, 2, _samples(0.9, 0.0, 2.0), _summary(["mocap_lost"]), {})
    assert short["rss_mb"]["station"]["slope_mb_per_min"] is None
    assert short["verdict"]["memory_flat"] is None and short["verdict"]["misses_drift"] is None
