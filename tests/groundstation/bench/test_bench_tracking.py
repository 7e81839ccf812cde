"""``groundstation bench tracking``'s flights are the ones issue 19 names (the bench itself is a
command: its figures are in docs/BENCHMARKS.md, never judged in a test)."""

from __future__ import annotations

import pytest

from groundstation.bench.bench_tracking import (
    HEADINGS_DEG,
    fast_helix_config,
    figure8_config,
    heading_config,
    helix_config,
    yaw_step_config,
    yaw_turn_config,
)
from groundstation.config.station_config import ConfigError, parse_config


def test_the_flights_are_issue_19s_and_parse():
    helix = parse_config(helix_config()).drones[0].trajectory
    assert (helix.radius_m, helix.frequency_hz, helix.climb_mps) == (0.2, 0.2, 0.1)
    eight = parse_config(figure8_config()).drones[0].trajectory
    assert (2 * eight.half_length_m, 2 * eight.half_width_m, eight.period_s) == (1.0, 0.6, 8.0)
    assert len(HEADINGS_DEG) == 12 and HEADINGS_DEG[0] == -165.0 and HEADINGS_DEG[-1] == 180.0
    for yaw in HEADINGS_DEG:
        assert parse_config(heading_config(yaw)).drones[0].start_yaw_deg == yaw
    turn = parse_config(yaw_turn_config()).drones[0]
    assert turn.start_yaw_deg == 0.0 and turn.trajectory.yaw_deg == 90.0
    assert parse_config(yaw_step_config()).drones[0].trajectory.kind == "hover"


def test_the_fast_helix_is_refused_with_the_frequency_that_fits():
    with pytest.raises(ConfigError, match=r"needs 1\.26 m/s.*at most 0\.[0-9]+ Hz"):
        parse_config(fast_helix_config())
