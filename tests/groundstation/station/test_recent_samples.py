"""The bounded per-tick record behind the run summary (groundstation/station/recent_samples.py)."""

from __future__ import annotations

import math

import numpy as np

from groundstation.station.recent_samples import RecentSamples


def test_whole_run_rms_and_max_with_the_newest_samples_kept_in_order():
    s = RecentSamples(capacity=4)
    for x in (1.0, 5.0, 2.0, 3.0, 4.0, 0.5):
        s.append(x)
    assert len(s) == 6 and s.last == 0.5 and s.max == 5.0
    assert math.isclose(s.rms, math.sqrt((1 + 25 + 4 + 9 + 16 + 0.25) / 6))
    np.testing.assert_array_equal(s.values(), [2.0, 3.0, 4.0, 0.5])


def test_a_short_run_keeps_everything_and_the_memory_is_taken_up_front():
    s = RecentSamples(capacity=1000)
    for k in range(10):
        s.append(float(k))
    np.testing.assert_array_equal(s.values(), np.arange(10.0))
    assert s._buf.nbytes == 8000
    assert math.isnan(RecentSamples().rms) and RecentSamples().count == 0
