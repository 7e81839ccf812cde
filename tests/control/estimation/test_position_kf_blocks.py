"""The position KF's per-block path (control/estimation/position_kf.py module constants) against the
dense filter it replaces on the pipeline's hot path: the same estimates, covariances, gate decisions
and health, to rounding."""

import math

import numpy as np

from groundstation.control.estimation.position_kf import N_STATE, PositionKf, PositionKfNoise


def _filter(structured: bool, yaw: float, covariance=None) -> PositionKf:
    kf = PositionKf(0.033, PositionKfNoise(accel_process_std=2.0), max_consecutive_rejects=5)
    kf.structured = structured
    kf.initialize(0.0, (0.1, 0.2, 0.3), (0.05, -0.02, 0.0), covariance=covariance, yaw_rad=yaw)
    return kf


def _fly(kf: PositionKf, yaw: float, steps: int = 400, seed: int = 3):
    """A flight's calls: commands and yaw rate changing, the step length changing now and then, a
    mocap jump (gated) in the middle, the yaw turning through ±π."""
    rng = np.random.default_rng(seed)
    t, used, nis = 0.0, [], []
    for i in range(steps):
        t += 0.01 if i % 9 else 0.013
        kf.predict(t, 0.03 * math.sin(i / 20), -0.02 * math.cos(i / 25), 0.33 + 0.01 * math.sin(i / 7),
                   0.8 * math.sin(i / 60))
        jump = 0.5 if 200 <= i < 203 else 0.0
        p = (0.1 + 0.05 * math.sin(i / 30) + jump + 5e-4 * rng.standard_normal(),
             0.2 + 5e-4 * rng.standard_normal(), 0.3 + 0.001 * i + 5e-4 * rng.standard_normal())
        used.append(kf.update(t, p, yaw + 0.01 * i + 0.003 * rng.standard_normal()))
        nis.append(kf.last_nis)
    return used, nis


def _close(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.allclose(a, b, rtol=1e-9, atol=1e-12 * float(np.max(np.abs(b)))))


def test_per_block_filter_gives_the_dense_filters_numbers():
    for yaw in (0.0, 0.4, 3.0):
        fast, ref = _filter(True, yaw), _filter(False, yaw)
        used_fast, nis_fast = _fly(fast, yaw)
        used_ref, nis_ref = _fly(ref, yaw)
        assert used_fast == used_ref
        assert not all(used_ref) and any(used_ref)          # the jump was gated, the rest used
        assert np.allclose(nis_fast, nis_ref, rtol=1e-9)
        assert _close(fast._x, ref._x) and _close(fast._P, ref._P)
        a, b = fast.state(), ref.state()
        assert (a.healthy, a.reason) == (b.healthy, b.reason)
        assert math.isclose(a.yaw, b.yaw, abs_tol=1e-12)


def test_dense_filter_keeps_the_blocks_apart_exactly():
    """The premise of the per-block path: from the default covariance the dense filter never couples
    the horizontal, vertical and yaw blocks (the entries between them stay exactly 0)."""
    kf = _filter(False, 0.7)
    _fly(kf, 0.7)
    blocks = [(0, 1, 3, 4, 6, 7, 9, 10), (2, 5), (8, 11)]
    mask = np.ones((N_STATE, N_STATE), dtype=bool)
    for b in blocks:
        mask[np.ix_(b, b)] = False
    assert not np.any(kf._P[mask])
    assert np.any(kf._P[~mask] != 0.0)


def test_a_covariance_coupling_the_blocks_takes_the_dense_path():
    cov = PositionKf(0.033).default_covariance()
    cov[0, 2] = cov[2, 0] = 1e-8                              # x couples with z
    fast, ref = _filter(True, 0.2, cov), _filter(False, 0.2, cov)
    assert not fast._blocks
    assert _fly(fast, 0.2) == _fly(ref, 0.2)
    assert np.array_equal(fast._P, ref._P) and np.array_equal(fast._x, ref._x)


def test_per_block_filter_turns_unhealthy_after_the_same_rejections():
    fast, ref = _filter(True, 0.3), _filter(False, 0.3)
    for kf in (fast, ref):
        for i in range(1, 7):
            kf.predict(0.01 * i, 0.0, 0.0, 0.33, 0.0)
            assert not kf.update(0.01 * i, (3.0, 0.2, 0.3), 0.3)   # 2.9 m off: out of the gate
    assert fast.state().healthy == ref.state().healthy is False
    assert fast.state().reason == ref.state().reason
    assert "in a row" in fast.state().reason


def test_block_model_written_out_is_the_dense_models_numbers_for_any_step():
    """Real time steps the filter by a different Ts on every tick, so the per-block model is written
    out entry by entry instead of cut from the 12x12 one: the same numbers, bit for bit, for steps
    from 0.1 ms to 0.2 s (and a noise setting other than the default)."""
    from groundstation.control.estimation.position_kf import _HH

    for kf in (PositionKf(0.033), PositionKf(0.041, PositionKfNoise(accel_process_std=2.0,
                                                                   gyro_bias_walk_std=0.03))):
        for Ts in [*np.random.default_rng(7).uniform(1e-4, 0.2, 300), 0.01, 1 / 120]:
            A0, B0, Q = kf._base_model(float(Ts))
            A, Qh, vertical, yaw = kf._block_entries(float(Ts))
            np.testing.assert_array_equal(A, A0[_HH])
            np.testing.assert_array_equal(Qh, Q[_HH])
            assert vertical == tuple(float(v) for v in (A0[2, 5], B0[2, 2], B0[2, 3], B0[5, 2], B0[5, 3],
                                                        Q[2, 2], Q[2, 5], Q[5, 2], Q[5, 5]))
            assert yaw == tuple(float(v) for v in (A0[8, 11], B0[8, 4], Q[8, 8], Q[8, 11], Q[11, 8],
                                                   Q[11, 11]))
