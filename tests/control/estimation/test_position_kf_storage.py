"""The position KF's per-block storage (control/estimation/position_kf.py ``_blk``): the 12-state
arrays are built from the blocks only when read, and reading them (or a snapshot) never changes
what the filter does next; a refused update leaves the filter as it was before its prediction."""

from __future__ import annotations

import math

import numpy as np

from groundstation.control.estimation.position_kf import PositionKf, PositionKfNoise


def _kf() -> PositionKf:
    kf = PositionKf(0.033, PositionKfNoise(accel_process_std=2.0))
    kf.initialize(0.0, (0.1, 0.2, 0.3), (0.05, -0.02, 0.0), yaw_rad=0.7)
    return kf


def _step(kf: PositionKf, i: int) -> bool:
    t = 0.01 * (i + 1)
    kf.predict(t, 0.03 * math.sin(i / 20), -0.02 * math.cos(i / 25), 0.33, 0.5 * math.sin(i / 40))
    return kf.update(t, (0.1 + 0.001 * i, 0.2 + 0.0005 * math.sin(i / 9), 0.3 + 0.002 * i), 0.7 + 0.01 * i)


def test_reading_the_state_between_steps_changes_nothing_after() -> None:
    quiet, read = _kf(), _kf()
    for i in range(300):
        assert _step(quiet, i) == _step(read, i)
        if i % 3 == 0:
            read.state()
        if i % 5 == 0:
            read.estimate_parts()
            _ = read._x, read._P                  # the arrays, built from the blocks and kept
    np.testing.assert_array_equal(quiet._x, read._x)
    np.testing.assert_array_equal(quiet._P, read._P)
    assert quiet.last_nis == read.last_nis


def test_snapshot_covariance_is_a_read_only_copy_of_the_blocks() -> None:
    kf = _kf()
    for i in range(20):
        _step(kf, i)
    *_, cov, healthy, _ = kf.estimate_parts()
    # the position-velocity part (what the planner reads, as the ESEKF's 6x6)
    assert healthy and cov.shape == (6, 6) and not cov.flags.writeable
    np.testing.assert_array_equal(cov, kf._P[0:6, 0:6])
    # the blocks in their places: x-z none, z-vz and x-vx coupled
    assert cov[0, 2] == 0.0 and cov[2, 5] != 0.0 and cov[0, 3] != 0.0 and cov[0, 0] > 0.0
    before = kf._P.copy()
    cov.setflags(write=True)
    cov[:] = 1e6                                                          # the caller's copy only
    _step(kf, 20)
    assert kf._P[0, 0] < 1.0 and np.all(np.isfinite(kf._P))
    assert not np.array_equal(kf._P, before)


def test_a_refused_update_restores_the_state_before_its_prediction() -> None:
    kf = _kf()
    for i in range(10):
        _step(kf, i)
    x0, P0, t0 = kf._x.copy(), kf._P.copy(), kf.time
    # an innovation covariance that cannot be inverted (a negative yaw variance) makes the update
    # refuse after its prediction and roll that prediction back
    P = kf._P.copy()
    P[8, 8] = -1.0                                                        # S_ψ = −1 + r < 0: singular
    kf._P = P
    assert not kf.update(t0 + 0.01, (0.1, 0.2, 0.3), 0.7)
    assert not kf.state().healthy and "singular" in kf.state().reason
    np.testing.assert_array_equal(kf._P, P)
    np.testing.assert_array_equal(kf._x, x0)
    assert P0[8, 8] > 0.0
