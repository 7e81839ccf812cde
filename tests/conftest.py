"""Suite-wide settings: which tests run on the wall clock.

``make test`` runs the suite in two parts at once: the ``realtime`` tests one at a time at normal
priority, and beside them every other test on both cores (pytest-xdist, ``-n 2``: lockstep flights
and unit tests are deterministic whatever the load) at the lowest priority (``nice -n 19``), which
only takes the CPU the real-time flights leave, so that a real-time flight runs as on an idle machine,
as it would in the lab. A test is ``realtime`` when it flies a station in real time against the
simulated back end (or times a socket round trip it then judges): whole modules below, or single
tests marked ``@pytest.mark.realtime``. Such a flight judges itself: one that did not keep real time
(the back end's lag report, the station's median tick lateness) has its tests skipped, saying why, never
failed for the machine's load (tests/realtime_runs.py).

Tests that talk to the simulated firmware or Motive over real sockets without flying a station
(tests/drivers/crazyradio/test_crazyradio_link_sim.py, the NatNet transport tests) run with the
first phase: they assert on what a busy machine cannot change (physics over a span of the simulated
world's time, the firmware's watchdog on its own clock, every datagram a rogue server sent), and
every wall-clock wait in them only bounds a hang (one of them asserts the link stayed up through
packet loss, which is the wall clock's: it is marked ``realtime``). The planner worker's tests are
not ``realtime`` either: they wait for its replies as long as a lockstep flight does. ``pytest``
alone still runs everything, serially.
"""

from __future__ import annotations

import os

import pytest

# One OpenBLAS thread per process, as the groundstation command and `make test` set it, also for a
# bare `pytest`: set before numpy is first imported. With OpenBLAS's default threads a planner worker
# and the inline planner can differ in the last bits of a plan under load (seen twice: the
# worker-equals-inline test failed beside a real-time flight).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

REALTIME_MODULES = frozenset({
    "test_sim_realtime",
    "test_bench_attack",
    "test_process_faults",
    "test_preflight_check",
    "test_radio_tools",
})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1] if item.module else ""
        if module in REALTIME_MODULES:
            item.add_marker(pytest.mark.realtime)
