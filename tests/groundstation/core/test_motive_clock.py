"""Poses stamped by Motive's frame time on the station clock (groundstation/core/firmware_clock.py
MotiveClock): a loop that reads its socket late must not move the poses' times."""

import numpy as np
import pytest

from groundstation.core.firmware_clock import MotiveClock


def test_a_busy_loop_reading_frames_late_does_not_move_their_stamps():
    rng = np.random.default_rng(5)
    clock = MotiveClock()
    motive = 3.0 + np.arange(600) / 120.0                       # 5 s of 120 Hz frames
    network = 0.004 + rng.exponential(0.0005, motive.size)      # sender to socket: 4 ms and a little
    busy = np.where(rng.random(motive.size) < 0.3, rng.uniform(0.0, 0.012, motive.size), 0.0)
    read = 20.0 + motive + network + busy                       # when the loop got round to it
    stamps = np.array([clock.to_receive_clock(m, r) for m, r in zip(motive, read, strict=True)])
    settled = slice(240, None)                                  # the fastest frames are in the window
    arrival = (20.0 + motive + network)[settled]
    # within the network's own jitter of the arrival, whatever the loop's lateness (up to 12 ms)
    assert np.max(np.abs(stamps[settled] - arrival)) < 0.003
    assert np.max(busy[settled]) > 0.011
    # Motive's own spacing (the window's minimum moves by microseconds now and then)
    assert np.allclose(np.diff(stamps[settled]), 1 / 120.0, atol=1e-4)
    assert np.all(stamps <= read + 1e-12)                                # never after it was read


def test_motive_restarting_starts_the_mapping_over():
    clock = MotiveClock()
    clock.to_receive_clock(100.0, 50.0)
    clock.to_receive_clock(100.01, 50.01)
    assert clock.to_receive_clock(0.5, 50.02) == pytest.approx(50.02)   # back in time: Motive restarted
    assert clock.restarts == 1
    # no 24-bit millisecond wrap as for the firmware's clock: far back is a restart too
    clock.to_receive_clock(10000.0, 60.0)
    clock.to_receive_clock(10.0, 60.01)
    assert clock.restarts == 2
