"""Judging a real-time run in tests: only when it kept real time.

A real-time flight on a starved machine is a different flight: on 2 cores at a load of 5 the
simulated world fell 0.1-1.1 s behind real time, mocap was lost on both drones at once during the
take-off, and the station rightly failed safe. Such a run says more about the machine than about
the station, so its tests are skipped, saying why, rather than failed for the machine's load
(the issue: no test may fail because the machine is busy). Whether a run kept real time is what
the run itself measured: the simulated back end's lag behind the wall clock
(groundstation/cli/sim_command.py ``backend_lag_warning``) and the station's median tick lateness.
"""

from __future__ import annotations

import pytest

from groundstation.cli.sim_command import BACKEND_LAG_WARN_MS, backend_lag_warning

MAX_MEDIAN_LATENESS_MS = 10.0
"""The station's median tick lateness [ms] (``summary["loop"]["lateness_p50_ms"]``) beyond which a
run counts as starved: more than half its ticks a whole 100 Hz period late. A count of missed
deadlines is not that signal: a quiet machine's flight that records Rerun and a flight log and plans
inline without a time limit misses a few (18 of ~600 ticks were measured on an idle 2-core machine,
a clean flight that landed as planned)."""


def lag_reason(summary: dict) -> str:
    """Why the run did not keep real time, or '' if it did. The back end's lag during the flight
    (its ``lateness`` from the station's t = 0, where it reports one) is what counts: a lag while
    the station was still connecting (cflib's TOCs, the planner worker's start) is not the flight's."""
    backend = summary.get("backend") or {}
    flight = backend.get("lateness")
    if isinstance(flight, dict) and isinstance(flight.get("max_ms"), (int, float)):
        warning = ""
        if flight["max_ms"] > BACKEND_LAG_WARN_MS:
            warning = (f"the simulated back end fell behind real time by up to {flight['max_ms']:.0f} ms "
                       "during the flight (a busy machine)")
    else:
        warning = backend_lag_warning(backend)
    loop = summary.get("loop") or {}
    median = loop.get("lateness_p50_ms", 0.0)
    if not warning and median > MAX_MEDIAN_LATENESS_MS:
        warning = (f"the station's ticks were {median:.1f} ms late at the median "
                   f"({loop.get('deadline_misses', 0)} missed their deadline: a busy machine)")
    return warning


def skip_if_lagged(summary: dict) -> None:
    """Skip the calling test (or fixture's tests) when the run did not keep real time, saying why
    and what the run did."""
    lag = lag_reason(summary)
    if lag:
        outcome = {n: (d["final_state"], d["failsafes"]) for n, d in summary["drones"].items()}
        pytest.skip(f"the machine was too busy for a real-time flight to be judged: {lag}. "
                    f"Outcome: {outcome}")
