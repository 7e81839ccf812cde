"""Suite-wide settings: which tests run on the wall clock.

``make test`` runs the suite in two phases: every test not marked ``realtime`` on both cores
(pytest-xdist, ``-n 2``: lockstep flights and unit tests are deterministic whatever the load), then
the ``realtime`` ones alone, one at a time, so that a real-time flight has the machine to itself as
it would in the lab. A test is ``realtime`` when it flies or paces something on the wall clock
(the simulated back end over loopback, the simulated firmware's UDP server, socket round trips with
timing windows): whole modules below, or single tests marked ``@pytest.mark.realtime``. The planner
worker's tests are not: they wait for its replies as long as a lockstep flight does. ``pytest``
alone still runs everything, serially.
"""

from __future__ import annotations

import pytest

REALTIME_MODULES = frozenset({
    "test_sim_realtime",
    "test_bench_attack",
    "test_process_faults",
    "test_crazyradio_link_sim",
    "test_preflight_check",
})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1] if item.module else ""
        if module in REALTIME_MODULES:
            item.add_marker(pytest.mark.realtime)
