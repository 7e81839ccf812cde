"""Time-constant EKF (planning/mpc/time_constant_ekf.py), SPEC §5.3 Algorithm 3."""

from __future__ import annotations

import numpy as np
import pytest

from groundstation.planning.mpc.mpc_model import discretise
from groundstation.planning.mpc.time_constant_ekf import (
    TimeConstantEkf,
    TimeConstantEkfConfig,
    _jacobian_lambda,
    lambda_changed_enough,
)


def _propagate(x6, u, lam, ts):
    a, b = discretise(lam, ts)
    return a @ x6 + b @ u


def test_lambda_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    ts = 0.1
    for _ in range(5):
        x6, u = rng.normal(size=6), rng.normal(size=3)
        lam = rng.uniform(0.2, 5.0, size=3)
        jac = _jacobian_lambda((x6[3:6], u), lam, ts)
        h = 1e-6
        for i in range(3):
            d = np.zeros(3)
            d[i] = h
            fd = (_propagate(x6, u, lam + d, ts) - _propagate(x6, u, lam - d, ts)) / (2 * h)
            assert np.allclose(jac[:, i], fd, atol=1e-7)


def _square_wave(k: int, ts: float) -> np.ndarray:
    # persistently exciting velocity commands, different period per axis
    t = k * ts
    return np.array([np.sign(np.sin(2 * np.pi * t / p)) or 1.0 for p in (4.0, 5.0, 6.0)])


@pytest.mark.parametrize("noise_var, seconds, seeds", [(0.1, 400.0, (0, 3, 6)), (1e-6, 20.0, (0, 1))])
def test_estimate_converges_to_the_true_time_constant(noise_var, seconds, seeds):
    """Thesis set-up (6.33)–(6.37): true Λ_c = 0.5 I, initial guess I. With the thesis's GPS-like
    noise (σ ≈ 0.32 m) 120 s of data leaves up to 15 % error on some seeds, 400 s under 10 % on all;
    with OptiTrack-like noise 20 s is plenty."""
    ts = 0.1
    for seed in seeds:
        rng = np.random.default_rng(seed)
        ekf = TimeConstantEkf((0, 0, 0), (1.0, 1.0, 1.0), TimeConstantEkfConfig(position_variance=noise_var))
        x = np.zeros(6)
        for k in range(int(seconds / ts)):
            u = _square_wave(k, ts)
            x = _propagate(x, u, (0.5, 0.5, 0.5), ts)
            assert ekf.predict(u)
            assert ekf.update_position(x[0:3] + rng.normal(scale=np.sqrt(noise_var), size=3))
        assert np.all(np.abs(ekf.lambda_c - 0.5) < 0.05), (seed, ekf.lambda_c)   # within 10 %
        # the variance of λ shrank from its prior of 2
        assert np.all(np.diag(ekf.cov)[6:9] < 0.01)


def test_without_excitation_lambda_is_not_learned_and_stays_near_the_prior():
    ekf = TimeConstantEkf((1, 1, 1), (1.0, 1.0, 1.0), TimeConstantEkfConfig(position_variance=1e-4))
    for _ in range(100):
        ekf.predict(np.zeros(3))
        ekf.update_position((1.0, 1.0, 1.0))
    # hovering at rest says nothing about the time constant
    assert np.allclose(ekf.lambda_c, 1.0, atol=1e-6)


def test_velocity_and_position_measurements_also_converge():
    ts = 0.1
    ekf = TimeConstantEkf((0, 0, 0), (1.0, 1.0, 1.0))
    x = np.zeros(6)
    for k in range(200):
        u = _square_wave(k, ts)
        x = _propagate(x, u, (0.5, 0.8, 2.0), ts)
        ekf.predict(u)
        assert ekf.update_position_velocity(x, np.eye(6) * 1e-4)
    assert np.allclose(ekf.lambda_c, (0.5, 0.8, 2.0), rtol=0.05)


def test_lambda_stays_positive_and_bad_measurements_are_rejected():
    ekf = TimeConstantEkf((0, 0, 0), (0.01, 0.01, 0.01))
    ekf.predict((1.0, 1.0, 1.0))
    # a wild measurement that would drive λ negative is clipped, not accepted as is
    ekf.update_position((-50.0, -50.0, -50.0), variance=1e-6)
    assert np.all(ekf.lambda_c > 0)
    before = ekf.x.copy()
    assert not ekf.update_position((np.nan, 0.0, 0.0))
    assert not ekf.predict((np.inf, 0.0, 0.0))
    assert not ekf.update_position_velocity(np.zeros(5), np.eye(5))
    assert ekf.rejected == 3
    assert np.array_equal(ekf.x, before)


def test_rediscretise_only_when_lambda_moved_enough():
    assert not lambda_changed_enough((1.0, 1.0, 1.0), (1.04, 0.97, 1.0))
    assert lambda_changed_enough((1.0, 1.0, 1.0), (1.0, 1.0, 0.9))


def test_bad_configuration_is_rejected():
    with pytest.raises(ValueError, match="position_variance"):
        TimeConstantEkfConfig(position_variance=0.0)
    with pytest.raises(ValueError, match="Lambda_c"):
        TimeConstantEkf((0, 0, 0), (1.0, -1.0, 1.0))
