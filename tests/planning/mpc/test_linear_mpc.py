"""Obstacle-free linear MPC (planning/mpc/mpc_model.py, planning/mpc/linear_mpc.py), SPEC (6.1)–(6.7)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from groundstation.planning.mpc.linear_mpc import LinearMpc, MpcConfig
from groundstation.planning.mpc.mpc_model import augment, discretise, predict


def _goal_reference(cfg: MpcConfig, goal) -> np.ndarray:
    ref = np.zeros((cfg.horizon + 1, 6))
    ref[:, 0:3] = goal
    return ref


@pytest.mark.parametrize("lam", [(1.0, 1.0, 1.0), (0.5, 2.0, 7.0), (1e-3, 0.3, 40.0)])
@pytest.mark.parametrize("ts", [0.01, 0.1, 0.5])
def test_zoh_discretisation_matches_the_matrix_exponential(lam, ts):
    a_d, b_d = discretise(lam, ts)
    a_c = np.zeros((6, 6))
    a_c[0:3, 3:6] = np.eye(3)
    a_c[3:6, 3:6] = -np.diag(lam)
    b_c = np.vstack([np.zeros((3, 3)), np.diag(lam)])
    big = np.zeros((9, 9))
    big[0:6, 0:6], big[0:6, 6:9] = a_c, b_c
    e = expm(big * ts)
    assert np.allclose(a_d, e[0:6, 0:6], atol=1e-10)
    assert np.allclose(b_d, e[0:6, 6:9], atol=1e-10)


def test_discretisation_rejects_non_positive_lambda():
    with pytest.raises(ValueError, match="Lambda_c"):
        discretise((1.0, 0.0, 1.0), 0.1)
    with pytest.raises(ValueError, match="sample time"):
        discretise((1.0, 1.0, 1.0), -0.1)


def test_condensed_prediction_matches_step_by_step_simulation():
    rng = np.random.default_rng(3)
    a_da, b_da = augment(*discretise((0.5, 1.0, 2.0), 0.1))
    hp, hu = 20, 10
    pred = predict(a_da, b_da, hp, hu)
    x0 = rng.normal(size=9)
    du = rng.normal(size=(hu, 3))
    x = x0.copy()
    for i in range(hp + 1):
        assert np.allclose(pred.phi[i] @ x0 + pred.gamma[i] @ du.reshape(-1), x, atol=1e-10)
        x = a_da @ x + b_da @ (du[i] if i < hu else np.zeros(3))
    # the last block of X_pa is u(k+i-1) = u(k-1) + the sum of the Δu so far
    assert np.allclose((pred.phi[hp] @ x0 + pred.gamma[hp] @ du.reshape(-1))[6:9], x0[6:9] + du.sum(axis=0))


@pytest.mark.parametrize("max_command", [5.0, 8.0])         # 8 > V_max: the velocity rows are there
def test_the_read_only_qp_views_are_the_qp_that_is_solved(max_command):
    """The obstacle MPC builds its QPs on these: P and A of :meth:`LinearMpc.qp_terms`, unwritable,
    and the prediction of a ΔU the condensed maps (6.4)-(6.5) give."""
    cfg = MpcConfig(max_command_mps=max_command)
    mpc = LinearMpc(cfg, lambda_c=(0.7, 1.0, 1.5))
    p, _, a, lower, _ = mpc.qp_terms(np.zeros(6), np.zeros(3), _goal_reference(cfg, (1.0, 0.0, 1.0)))
    np.testing.assert_array_equal(mpc.hessian, p)
    np.testing.assert_array_equal(mpc.constraint_matrix, a)
    nu = 3 * cfg.control_horizon
    assert mpc.constraint_matrix.shape == (len(lower), nu) == (2 * nu + (3 * cfg.horizon if max_command > 5.0
                                                                       else 0), nu)
    for view in (mpc.hessian, mpc.constraint_matrix):
        with pytest.raises(ValueError, match="read-only"):
            view[0, 0] = 1.0
    assert mpc.hessian[0, 0] == p[0, 0] != 1.0
    rng = np.random.default_rng(4)
    x0, du = rng.normal(size=9), rng.normal(size=nu)
    expected = np.array([mpc.prediction.phi[i] @ x0 + mpc.prediction.gamma[i] @ du
                         for i in range(cfg.horizon + 1)])
    assert mpc.predicted_states(x0, du).shape == (cfg.horizon + 1, 9)
    np.testing.assert_allclose(mpc.predicted_states(x0, du), expected, atol=1e-12)
    mpc.set_model((2.0, 2.0, 2.0))                              # a new Λ_c: the views follow it
    assert not np.array_equal(mpc.hessian, p)


def test_unconstrained_solution_equals_the_closed_form_least_squares():
    cfg = MpcConfig(max_speed_mps=1e3, max_command_mps=1e3, max_accel_mps2=1e4, eps=1e-9, max_iter=20000,
                    time_limit_s=1.0)
    mpc = LinearMpc(cfg, lambda_c=(0.7, 1.0, 1.5))
    state, u_prev = np.array([0.2, -0.1, 0.0, 0.0, 0.3, 0.0]), np.array([0.0, 0.2, 0.1])
    ref = _goal_reference(cfg, (1.0, 0.5, 1.5))
    sol = mpc.solve(state, u_prev, ref)
    assert sol.ok
    # closed form: min Σ_i ||W(Γ_i ΔU − (r_i − Φ_i x0))||² + ΔUᵀ R ΔU as one stacked least squares
    x0 = np.concatenate([state, u_prev])
    rows, rhs = [], []
    w = np.sqrt(np.asarray(cfg.state_weights))
    for i in range(1, cfg.horizon + 1):
        r = np.concatenate([ref[i], np.zeros(3)])
        rows.append(w[:, None] * mpc.prediction.gamma[i])
        rhs.append(w * (r - mpc.prediction.phi[i] @ x0))
    rows.append(np.diag(np.sqrt(np.tile(cfg.delta_u_weights, cfg.control_horizon))))
    rhs.append(np.zeros(3 * cfg.control_horizon))
    expected, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    assert np.allclose(sol.delta_u.reshape(-1), expected, atol=1e-5)
    # from rest, the first command points towards the goal on every axis
    rest = mpc.solve(np.zeros(6), np.zeros(3), _goal_reference(cfg, (1.0, -0.5, 0.2)))
    assert np.all(np.sign(rest.command) == np.array([1.0, -1.0, 1.0]))


def test_delta_u_bound_is_active_for_a_far_goal_and_respected():
    cfg = MpcConfig(max_accel_mps2=2.0, time_limit_s=1.0)
    mpc = LinearMpc(cfg)
    sol = mpc.solve(np.zeros(6), np.zeros(3), _goal_reference(cfg, (10.0, 0.0, 0.0)))
    assert sol.ok
    bound = cfg.delta_u_max
    assert np.max(np.abs(sol.delta_u)) <= bound * (1 + 1e-3) + 1e-6
    assert sol.delta_u[0, 0] == pytest.approx(bound, rel=1e-3)        # active on x
    assert abs(sol.delta_u[0, 1]) < 1e-4 and abs(sol.delta_u[0, 2]) < 1e-4  # y and z have no error


def test_velocity_and_command_bounds_are_active_exactly_where_they_bind():
    cfg = MpcConfig(max_speed_mps=0.4, max_command_mps=0.6, max_accel_mps2=50.0, eps=1e-6, max_iter=4000,
                    time_limit_s=1.0)
    mpc = LinearMpc(cfg)
    sol = mpc.solve(np.zeros(6), np.zeros(3), _goal_reference(cfg, (20.0, 0.05, 0.0)))
    assert sol.ok
    v = sol.predicted[:, 3:6]
    u = sol.predicted[1:cfg.control_horizon + 1, 6:9]
    assert np.max(np.abs(v)) <= 0.4 + 1e-4
    assert np.max(v[:, 0]) == pytest.approx(0.4, abs=1e-3)     # binds on x (far goal)
    assert np.max(np.abs(v[:, 1])) < 0.3                       # not on y (goal 5 cm away)
    assert np.max(np.abs(u)) <= 0.6 + 1e-4


def test_lambda_change_is_a_value_update_that_matches_a_fresh_solver():
    cfg = MpcConfig(eps=1e-7, max_iter=4000, time_limit_s=1.0)
    ref = _goal_reference(cfg, (1.0, -1.0, 0.5))
    updated = LinearMpc(cfg, lambda_c=(1.0, 1.0, 1.0))
    updated.solve(np.zeros(6), np.zeros(3), ref)
    updated.set_model((0.5, 0.6, 0.7))
    updated.reset_warm_start()
    fresh = LinearMpc(cfg, lambda_c=(0.5, 0.6, 0.7))
    a = updated.solve(np.zeros(6), np.zeros(3), ref)
    b = fresh.solve(np.zeros(6), np.zeros(3), ref)
    assert a.ok and b.ok
    assert np.allclose(a.delta_u, b.delta_u, atol=1e-4)


def _closed_loop(mpc: LinearMpc, goal, lam_true, steps: int, warm: bool):
    a_d, b_d = discretise(lam_true, mpc.config.sample_time_s)
    x, u = np.zeros(6), np.zeros(3)
    iters = []
    ref = _goal_reference(mpc.config, goal)
    for _ in range(steps):
        if not warm:
            mpc.reset_warm_start()
        sol = mpc.solve(x, u, ref)
        assert sol.ok
        iters.append(sol.iterations)
        u = sol.command
        x = a_d @ x + b_d @ u
    return x, iters


def test_closed_loop_on_its_own_model_reaches_the_goal():
    mpc = LinearMpc(MpcConfig(time_limit_s=1.0))
    x, _ = _closed_loop(mpc, (3.0, 3.0, 3.0), (1.0, 1.0, 1.0), steps=150, warm=True)
    assert np.linalg.norm(x[0:3] - 3.0) < 0.05
    assert np.linalg.norm(x[3:6]) < 0.05


def test_warm_start_reduces_iterations():
    cfg = MpcConfig(time_limit_s=1.0)
    _, warm = _closed_loop(LinearMpc(cfg), (3.0, 3.0, 3.0), (1.0, 1.0, 1.0), 60, warm=True)
    _, cold = _closed_loop(LinearMpc(cfg), (3.0, 3.0, 3.0), (1.0, 1.0, 1.0), 60, warm=False)
    assert sum(warm[1:]) < sum(cold[1:])


def test_bad_inputs_give_a_failed_solution_not_an_exception():
    mpc = LinearMpc(MpcConfig(time_limit_s=1.0))   # the time limit is not under test
    ref = _goal_reference(mpc.config, (1.0, 0.0, 1.0))
    bad = mpc.solve([0, 0, np.nan, 0, 0, 0], np.zeros(3), ref)
    assert not bad.ok and "finite" in bad.reason and np.all(bad.command == 0)
    bad_ref = mpc.solve(np.zeros(6), np.zeros(3), ref[:5])
    assert not bad_ref.ok and "reference" in bad_ref.reason
    assert mpc.solve(np.zeros(6), np.zeros(3), ref).ok       # and it still works afterwards


@pytest.mark.parametrize("kwargs, match", [
    ({"horizon": 5, "control_horizon": 10}, "horizons"),
    ({"sample_time_s": 0.0}, "sample_time_s"),
    ({"state_weights": (1.0,) * 8}, "Q_s"),
    ({"delta_u_weights": (1.0, -1.0, 1.0)}, "R_Δ"),
])
def test_bad_configuration_is_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MpcConfig(**kwargs)


def test_a_model_only_mpc_has_no_solver_and_says_so():
    """The obstacle MPC builds on LinearMpc's model and QP terms without its OSQP instance."""
    mpc = LinearMpc(with_solver=False)
    mpc.set_model((0.5, 0.5, 0.5))                       # a value change with nothing to refactorise
    sol = mpc.solve(np.zeros(6), np.zeros(3), np.zeros((21, 6)))
    assert not sol.ok and "with_solver=False" in sol.reason
    _, q, _, lower, upper = mpc.qp_terms(np.zeros(6), np.zeros(3), np.zeros((21, 6)))
    assert np.all(lower <= upper) and q.shape == (30,)


def _sinusoid_window(t0: float, cfg: MpcConfig, radius: float, freq: float) -> np.ndarray:
    w = 2 * np.pi * freq
    t = t0 + cfg.sample_time_s * np.arange(cfg.horizon + 1)
    ref = np.zeros((cfg.horizon + 1, 6))
    ref[:, 0], ref[:, 1] = radius * np.cos(w * t), radius * np.sin(w * t)
    ref[:, 3], ref[:, 4] = -radius * w * np.sin(w * t), radius * w * np.cos(w * t)
    ref[:, 2] = 1.0
    return ref


def _track_sinusoid(input_reference: str, lam=(1.0, 1.0, 1.0), initial_lam=None,
                    radius=0.2, freq=0.2, periods=2):
    """Closed loop on the MPC's own (6.1) model: amplitude ratio and phase lag [deg] of x."""
    cfg = MpcConfig(input_reference=input_reference, eps=1e-6, max_iter=4000, time_limit_s=1.0)
    mpc = LinearMpc(cfg, lambda_c=initial_lam or lam)
    if initial_lam is not None:
        mpc.set_model(lam)          # Algorithm 3's re-discretisation must carry to u_ref
    a_d, b_d = discretise(lam, cfg.sample_time_s)
    ref0 = _sinusoid_window(0.0, cfg, radius, freq)
    x = ref0[0].copy()
    u = ref0[0, 3:6].copy()
    n = round(periods / freq / cfg.sample_time_s)
    xs, ts = [], []
    for k in range(n):
        t = k * cfg.sample_time_s
        sol = mpc.solve(x, u, _sinusoid_window(t, cfg, radius, freq))
        assert sol.ok
        u = sol.command
        x = a_d @ x + b_d @ u
        xs.append(x[0])
        ts.append(t + cfg.sample_time_s)
    w = 2 * np.pi * freq
    ts, xs = np.asarray(ts), np.asarray(xs)
    basis = np.column_stack([np.cos(w * ts), np.sin(w * ts), np.ones_like(ts)])
    c, s, _ = np.linalg.lstsq(basis, xs, rcond=None)[0]
    return float(np.hypot(c, s) / radius), float(np.degrees(np.arctan2(s, c)))


@pytest.mark.parametrize("initial_lam", [None, (0.7, 0.7, 0.7)])
def test_model_input_reference_makes_the_model_follow_a_moving_reference(initial_lam):
    # issue 19: with u_ref = V_d the (6.1) model (λ = 1, the station's) lags a 0.2 Hz circle of
    # 0.2 m; with the model's own input (after a set_model too) it reproduces it (measured 0.986,
    # 0.5°: the ZOH position term)
    amplitude, lag = _track_sinusoid("model", initial_lam=initial_lam)
    assert abs(amplitude - 1.0) < 0.02
    assert abs(lag) < 1.0


def test_velocity_input_reference_lags_a_moving_reference():
    # the figure: 0.74 of the amplitude, 27-29° late (measured here 0.78, 30°)
    amplitude, lag = _track_sinusoid("velocity")
    assert amplitude < 0.85 and lag > 20.0


def test_model_input_reference_is_the_velocity_for_a_constant_velocity():
    mpc = LinearMpc(MpcConfig(input_reference="model"), lambda_c=(0.5, 1.0, 3.0))
    ref = np.zeros((21, 6))
    ref[:, 3:6] = (0.3, -0.2, 0.1)
    assert np.allclose(mpc.input_reference(ref), ref[1:, 3:6])
