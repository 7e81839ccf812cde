"""Position controllers: the integral SMC (3.48)-(3.59), the desired attitude (3.4)-(3.10) and the
integral-LQR baseline (§5.4). The plant of the closed-loop tests is the point-mass translational
model (2.24)-(2.25) with the thrust vector applied directly (perfect attitude), integrated with RK4
and the controller output held over each step (ZOH); the TRUE parameters may be perturbed while the
controllers keep the nominal CrazyflieParams()."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.control.attitude.desired_attitude import attitude_to_roll_pitch, desired_attitude
from groundstation.control.math import quaternion as quat
from groundstation.control.position.lqr_position import IntegralLqrPosition
from groundstation.control.position.position_smc import (
    PositionLimits,
    PositionReference,
    PositionSmc,
    PositionSmcGains,
    UncertaintyBounds,
)
from groundstation.control.vehicle.params import CrazyflieParams

NOMINAL = CrazyflieParams()
WIDE = PositionLimits(max_thrust_n=20.0, max_tilt_rad=math.radians(89.0))


def simulate(ctrl, true: CrazyflieParams, ref: PositionReference, t_end: float, dt: float = 2e-3,
             p0=(0.0, 0.0, 0.0), v0=(0.0, 0.0, 0.0), force=lambda t: (0.0, 0.0, 0.0)):
    """Point mass (2.24) with F_ext/m [A-6]: V̇ = T/m - g ẑ - (d/m) V + F/m. Returns t, P, outputs."""
    m, g, d = true.total_mass, true.gravity, true.d_air
    y = np.array([*p0, *v0], dtype=float)
    ts, ps, outs = [], [], []
    for k in range(round(t_end / dt) + 1):
        t = k * dt
        out = ctrl.update(t, y[:3], y[3:], ref)
        ts.append(t)
        ps.append(y[:3].copy())
        outs.append(out)
        thrust = np.array(out.thrust_vector_n)

        def f(tt, yy, thrust=thrust):
            acc = thrust / m - np.array([0.0, 0.0, g]) - d / m * yy[3:] + np.asarray(force(tt)) / m
            return np.concatenate((yy[3:], acc))

        k1 = f(t, y)
        k2 = f(t + dt / 2, y + dt / 2 * k1)
        k3 = f(t + dt / 2, y + dt / 2 * k2)
        k4 = f(t + dt, y + dt * k3)
        y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return np.array(ts), np.array(ps), outs


def overshoot_and_settling(ts, x, target, band):
    over = (x.max() - target) / abs(target)
    outside = np.nonzero(np.abs(x - target) > band)[0]
    return over, (ts[outside[-1]] if len(outside) else 0.0)


# --- the thrust law -------------------------------------------------------------------------------


def test_thrust_law_against_a_hand_computed_case():
    # Table 3.1 gains: Λp = (5, 5, 10), ΛI = (7.5e-7, 7.5e-7, 0.0025), β0 = (6, 6, 20), ε = 1.
    # P = (0.1, -0.2, 0.4), V = (0.05, 0, -0.1), Pd = (0, 0, 0.5), Vd = 0, V̇d = (0.2, 0, 0).
    #   Pe = (0.1, -0.2, -0.1), Ve = (0.05, 0, -0.1), P_I = 0 on the first call.
    #   s = Ve + Λp Pe = (0.05 + 0.5, 0 - 1.0, -0.1 - 1.0) = (0.55, -1.0, -1.1)        (3.49)
    #   u = -β0 sat(s/ε) = (-6·0.55, +6, +20) = (-3.3, 6, 20)                           (3.59)
    #   γ̄1 = -0.019/0.027 = -0.703704, so -γ̄1 V = (0.0351852, 0, -0.0703704)
    #   -Λp Ve = (-0.25, 0, 1.0),  -ΛI Pe = (-7.5e-8, 1.5e-7, 2.5e-4)
    #   ᾱ1 T_Gm = g ẑ - γ̄1 V + V̇d - Λp Ve - ΛI Pe + u                                   (3.54)
    #     x: 0.0351852 + 0.2 - 0.25 - 7.5e-8 - 3.3 = -3.3148149
    #     y: 1.5e-7 + 6                           =  6.00000015
    #     z: 9.81 - 0.0703704 + 1.0 + 2.5e-4 + 20  = 30.7398796
    #   k̄l T_Gm = m̄ · that [N] [A-10] = (-0.08950000, 0.16200000, 0.82997675)
    ctrl = PositionSmc(NOMINAL, PositionSmcGains.cascade(), limits=WIDE)
    ref = PositionReference((0.0, 0.0, 0.5), (0.0, 0.0, 0.0), (0.2, 0.0, 0.0))
    out = ctrl.update(0.0, (0.1, -0.2, 0.4), (0.05, 0.0, -0.1), ref)
    np.testing.assert_allclose(out.sliding, (0.55, -1.0, -1.1), atol=1e-12)
    np.testing.assert_allclose(out.beta, (6.0, 6.0, 20.0))
    accel = np.array([-3.3148149, 6.00000015, 30.7398796])
    np.testing.assert_allclose(out.thrust_vector_n, 0.027 * accel, rtol=1e-7)
    np.testing.assert_allclose(out.thrust_vector_n, (-0.08950000, 0.16200000, 0.82997675), rtol=1e-6)
    # In scaled units T_Gm = thrust/k̄l, and ᾱ1 T_Gm is the acceleration above.
    np.testing.assert_allclose(NOMINAL.alpha1 * np.array(out.thrust_vector_n) / NOMINAL.k_l, accel, rtol=1e-7)
    assert out.thrust_n == pytest.approx(float(np.linalg.norm(0.027 * accel)))
    assert not out.saturated and not out.safe_fallback
    assert out.integral == (0.0, 0.0, 0.0)
    # Second call 10 ms later: P_I = Pe·dt (3.48), s gains ΛI P_I.
    out2 = ctrl.update(0.01, (0.1, -0.2, 0.4), (0.05, 0.0, -0.1), ref)
    np.testing.assert_allclose(out2.integral, (0.001, -0.002, -0.001), atol=1e-15)
    np.testing.assert_allclose(out2.sliding, (0.55 + 7.5e-10, -1.0 - 1.5e-9, -1.1 - 2.5e-6), atol=1e-13)


def test_corrected_3_54_gives_s_dot_equal_u_on_the_nominal_plant():
    # On the nominal plant, ṡ = u exactly with the corrected law: check by finite differences
    # over one tiny step inside the boundary layer (no limits).
    ctrl = PositionSmc(NOMINAL, PositionSmcGains.thesis_position_only(), limits=WIDE)
    ref = PositionReference((0.0, 0.0, 0.0))
    p, v = np.array([1e-4, -2e-4, 1e-4]), np.array([0.0, 1e-3, -1e-3])
    out = ctrl.update(0.0, p, v, ref)
    dt = 1e-6
    acc = np.array(out.thrust_vector_n) / NOMINAL.mass - [0, 0, 9.81] - NOMINAL.d_air / NOMINAL.mass * v
    out2 = ctrl.update(dt, p + v * dt + 0.5 * acc * dt * dt, v + acc * dt, ref)
    s, s2 = np.array(out.sliding), np.array(out2.sliding)
    u = -np.array(out.beta) * np.clip(s / np.array(PositionSmcGains.thesis_position_only().epsilon), -1, 1)
    assert not out.saturated and np.all(np.abs(s) < 0.1)
    np.testing.assert_allclose((s2 - s) / dt, u, rtol=1e-4, atol=1e-6)


# --- reaching (3.64)-(3.66) ---------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["nominal_beta0", "perturbed_bounds"])
def test_sliding_variable_decreases_outside_the_boundary_layer(case):
    gains = PositionSmcGains.cascade()
    bounds = UncertaintyBounds()  # mass x[1, 1.8], U_f,bound = 3.70 m/s² per axis
    if case == "nominal_beta0":
        true, switching, shrink = NOMINAL, "beta0", 1.0           # a = ρ = 0: ṡ = -β0 sgn(s)
        force = lambda t: (0.0, 0.0, 0.0)  # noqa: E731
    else:
        true, switching = NOMINAL.perturbed(mass_factor=1.8), "bounds"
        shrink = 1.0 - bounds.a_pmax                              # (3.66) with a_pmax [SPEC §2.5 D]
        force = lambda t: (0.1 * math.cos(3 * t),) * 3  # noqa: E731   |U_f| = 2.06 m/s² <= bound
    ctrl = PositionSmc(NOMINAL, gains, limits=WIDE, switching=switching, bounds=bounds)
    dt = 2e-3
    # Start 1 m off in x and y and falling at 3 m/s: |s(0)| = (5, 5, 3) > ε = 1 on every axis.
    ts, _, outs = simulate(ctrl, true, PositionReference((1.0, -1.0, 0.0)), 2.5, dt=dt,
                           v0=(0.0, 0.0, -3.0), force=force)
    s = np.array([o.sliding for o in outs])
    beta = np.array([o.beta for o in outs])
    eps, b0 = np.array(gains.epsilon), np.array(gains.beta0)
    assert not any(o.saturated for o in outs)
    assert np.all(beta >= b0 - 1e-12)
    for i in range(3):
        outside = np.abs(s[:-1, i]) > eps[i]
        assert outside[0] and outside.sum() > 20
        ds = np.abs(s[1:, i]) - np.abs(s[:-1, i])
        vs = 0.5 * s[:, i] ** 2
        # V_s = s²/2 decreases at every step outside the layer, and |s| at least at (1 - a)β0.
        assert np.all(np.diff(vs)[outside] < 0.0)
        assert np.all(ds[outside] <= -0.9 * shrink * b0[i] * dt), (i, ds[outside].max())
        # So the layer is reached before |s(0)|/((1 - a)β0) and never left again.
        t_reach = ts[np.argmax(~outside)]
        assert t_reach <= abs(s[0, i]) / (shrink * b0[i]) + dt
        assert np.all(np.abs(s[np.argmax(~outside):, i]) <= eps[i] + 1e-3)


# --- integral action (3.68)-(3.69) --------------------------------------------------------------------


def test_integral_state_absorbs_a_constant_disturbance_and_mass_error():
    gains = PositionSmcGains(lambda_p=(2.0, 2.0, 2.0), lambda_i=(1.0, 1.0, 1.0), beta0=(3.0, 3.0, 3.0),
                             epsilon=(1.0, 1.0, 1.0))
    true = NOMINAL.perturbed(mass_factor=1.3)
    force = np.array([0.02, -0.01, 0.03])                                   # N, constant
    ref = PositionReference((0.3, -0.2, 0.5))
    ctrl = PositionSmc(NOMINAL, gains)
    _, ps, outs = simulate(ctrl, true, ref, 25.0, dt=5e-3, force=lambda t: force)
    assert not outs[-1].saturated
    np.testing.assert_allclose(ps[-1], ref.position, atol=1e-5)             # P̄_Ge = 0
    # (3.69): P̄_GI = K_I⁻¹[a (g ẑ) + U_f], K_I = (1 + a) β ε⁻¹ Λ_I, a = α1/ᾱ1 - 1.
    a = 1.0 / 1.3 - 1.0
    u_f = force / true.total_mass
    k_i = (1.0 + a) * np.array(gains.beta0) / np.array(gains.epsilon) * np.array(gains.lambda_i)
    expected = (a * np.array([0.0, 0.0, 9.81]) + u_f) / k_i
    np.testing.assert_allclose(outs[-1].integral, expected, rtol=1e-4)
    # Without the integral the same loop keeps an offset (contrast, same gains otherwise).
    weak = PositionSmc(NOMINAL, PositionSmcGains(lambda_p=(2.0,) * 3, lambda_i=(1e-9,) * 3,
                                                 beta0=(3.0,) * 3, epsilon=(1.0,) * 3))
    _, ps_weak, _ = simulate(weak, true, ref, 8.0, dt=1e-2, force=lambda t: force)
    assert abs(ps_weak[-1, 2] - 0.5) > 0.1


# --- switching gains from bounds (3.62)-(3.65) ------------------------------------------------------


def test_switching_gains_from_bounds_are_at_least_beta0_and_grow_with_the_bounds():
    gains = PositionSmcGains.cascade()
    b0 = np.array(gains.beta0)
    zero = UncertaintyBounds(mass_factor=(1.0, 1.0), disturbance_accel_bound=0.0)
    default = UncertaintyBounds()
    larger = UncertaintyBounds(mass_factor=(1.0, 2.5), drag_factor=(0.5, 1.5), disturbance_accel_bound=7.4)
    assert default.a_pmax == pytest.approx(1 - 1 / 1.8)
    assert default.r_pmax(NOMINAL) == 0.0
    assert larger.r_pmax(NOMINAL) == pytest.approx(abs(NOMINAL.gamma1) * 0.5)
    rng = np.random.default_rng(1)
    for _ in range(50):
        p, v = rng.uniform(-1, 1, 3), rng.uniform(-2, 2, 3)
        ref = PositionReference(tuple(rng.uniform(-1, 1, 3)), acceleration=tuple(rng.uniform(-1, 1, 3)))
        betas = []
        for bounds in (zero, default, larger):
            ctrl = PositionSmc(NOMINAL, gains, switching="bounds", bounds=bounds)
            betas.append(np.array(ctrl.update(0.0, p, v, ref).beta))
        np.testing.assert_allclose(betas[0], b0)                            # no uncertainty: β = β0
        assert np.all(betas[1] >= b0) and np.all(betas[1] > betas[0])
        assert np.all(betas[2] > betas[1])
        # x, y of the default (r_pmax = 0): β = 1.8 (0.444 |V̇d - Λp Ve - ΛI Pe| + 3.70) + 6.
        pe, ve = p - np.array(ref.position), v
        lp, li = np.array(gains.lambda_p), np.array(gains.lambda_i)
        rho = (1 - 1 / 1.8) * np.abs(np.array(ref.acceleration) - lp * ve - li * pe) + 0.1 / 0.027
        np.testing.assert_allclose(betas[1][:2], (1.8 * rho + 6.0)[:2])
    with pytest.raises(ValueError, match="a_pmax"):
        UncertaintyBounds(k_l_factor=(1.0, 2.5))
    with pytest.raises(ValueError, match="mass_factor"):
        UncertaintyBounds(mass_factor=(1.8, 1.0))
    with pytest.raises(ValueError, match="switching"):
        PositionSmc(NOMINAL, switching="sign")


# --- limits and anti-windup -------------------------------------------------------------------------


@pytest.mark.parametrize("controller", ["smc", "lqr"])
def test_thrust_and_tilt_limits_are_respected(controller):
    limits = PositionLimits(max_thrust_n=0.5, min_thrust_n=0.05, max_tilt_rad=math.radians(25.0))
    rng = np.random.default_rng(7)
    n_sat = 0
    ctrl = (PositionSmc(NOMINAL, limits=limits, switching="bounds") if controller == "smc"
            else IntegralLqrPosition(NOMINAL, limits=limits))
    for _ in range(300):
        ctrl.reset()
        ref = PositionReference(tuple(rng.uniform(-5, 5, 3)), tuple(rng.uniform(-2, 2, 3)),
                                tuple(rng.uniform(-5, 5, 3)))
        out = ctrl.update(0.0, rng.uniform(-5, 5, 3), rng.uniform(-3, 3, 3), ref)
        t = np.array(out.thrust_vector_n)
        assert np.linalg.norm(t) <= limits.max_thrust_n + 1e-12
        assert t[2] >= limits.min_thrust_n - 1e-12
        assert math.atan2(math.hypot(t[0], t[1]), t[2]) <= limits.max_tilt_rad + 1e-9
        assert out.thrust_n == pytest.approx(float(np.linalg.norm(t)))
        n_sat += out.saturated
    assert n_sat > 100
    # A large climb demand: z pinned at the maximum; a large dive demand: z at the minimum.
    ctrl = PositionSmc(NOMINAL, limits=limits)
    up = ctrl.update(0.0, (0, 0, 0), (0, 0, 0), PositionReference((0, 0, 50.0)))
    assert up.saturated and up.thrust_vector_n == pytest.approx((0.0, 0.0, 0.5))
    ctrl.reset()
    down = ctrl.update(0.0, (0, 0, 0), (0, 0, 0), PositionReference((3.0, 0, -50.0)))
    assert down.saturated
    assert down.thrust_vector_n == pytest.approx((math.tan(math.radians(25)) * 0.05, 0, 0.05))
    ctrl.reset()
    side = ctrl.update(0.0, (0, 0, 0), (0, 0, 0), PositionReference((30.0, 0, 0)))
    assert side.saturated
    assert math.atan2(side.thrust_vector_n[0], side.thrust_vector_n[2]) == pytest.approx(math.radians(25))


def test_anti_windup_reduces_overshoot_and_settling_of_a_saturated_step():
    # Gains with a strong integral and a thrust limit of 0.32 N (1.9 m/s² of climb on the nominal
    # vehicle), so a 2 m climb saturates for over a second.
    gains = PositionSmcGains(lambda_p=(3.0,) * 3, lambda_i=(2.0,) * 3, beta0=(5.0,) * 3, epsilon=(1.0,) * 3)
    limits = PositionLimits(max_thrust_n=0.32)
    true = NOMINAL.perturbed(mass_factor=1.05)
    result = {}
    for aw in (True, False):
        ctrl = PositionSmc(NOMINAL, gains, limits=limits, anti_windup=aw)
        ts, ps, outs = simulate(ctrl, true, PositionReference((0.0, 0.0, 2.0)), 10.0, dt=4e-3)
        assert sum(o.saturated for o in outs) * 4e-3 > 1.0            # seconds saturated
        result[aw] = (*overshoot_and_settling(ts, ps[:, 2], 2.0, 0.04), abs(ps[-1, 2] - 2.0),
                      min(o.integral[2] for o in outs))
    (os_on, ts_on, err_on, pi_on), (os_off, ts_off, _, pi_off) = result[True], result[False]
    assert os_on < 0.15 and os_off > 0.3 and os_on < 0.5 * os_off, result
    assert ts_on < ts_off - 1.0, result
    assert abs(pi_on) < 0.5 * abs(pi_off)
    assert err_on < 2e-3


# --- desired attitude (3.4)-(3.10) ----------------------------------------------------------------


def test_desired_attitude_puts_ez_on_the_thrust_with_the_desired_yaw():
    rng = np.random.default_rng(3)
    ez = np.array([0.0, 0.0, 1.0])
    for _ in range(1000):
        d = rng.normal(size=3)
        d[2] = abs(d[2]) + 1e-3
        t = d / np.linalg.norm(d) * rng.uniform(0.01, 1.0)
        yaw = rng.uniform(-math.pi, math.pi)
        q_yaw = quat.from_axis_angle(ez, yaw)
        for convention in ("twist", "euler_zyx"):
            q, mag = desired_attitude(t, yaw, convention=convention)
            assert abs(mag - math.sqrt(t @ t)) <= 1e-12 * mag
            assert abs(q @ q - 1.0) < 1e-12
            assert np.max(np.abs(quat.rotate(q, ez) - t / mag)) < 1e-10
            if convention == "twist":
                # q_d = q_yaw ⊗ q_tilt with q_tilt the (3.10) arc: a swing about a horizontal axis.
                q_tilt = quat.canonical(quat.multiply(quat.conjugate(q_yaw), q))
                assert abs(q_tilt[3]) < 1e-10
                assert np.max(np.abs(q_tilt - quat.shortest_arc(ez, quat.rotate_inverse(q_yaw, t)))) < 1e-10
            else:
                dy = (float(quat.yaw_of(q)) - yaw + math.pi) % (2 * math.pi) - math.pi
                assert abs(dy) < 1e-9
    # Vertical thrust: both are the pure yaw rotation; small tilts: the twist's ZYX yaw is close.
    q, _ = desired_attitude((0, 0, 0.3), 0.7)
    np.testing.assert_allclose(q, quat.canonical(quat.from_axis_angle(ez, 0.7)), atol=1e-12)
    for az in np.linspace(0, 2 * math.pi, 13):
        t = (math.sin(0.2) * math.cos(az), math.sin(0.2) * math.sin(az), math.cos(0.2))
        assert abs(float(quat.yaw_of(desired_attitude(t, 0.0)[0]))) < math.radians(1.0)


@pytest.mark.parametrize("t", [(0, 0, -1.0), (0, 0, -1e-3), (0.3, 0.2, -0.5), (1.0, 0, 0), (0, 0, 0),
                               (1e-12, 0, 1e-12)])
def test_antiparallel_zero_and_downward_thrust_stay_level_with_zero_thrust(t):
    q, mag = desired_attitude(t, 1.2)
    assert mag == 0.0
    np.testing.assert_allclose(q, quat.canonical(quat.from_axis_angle((0, 0, 1), 1.2)), atol=1e-12)
    assert np.all(np.isfinite(q))
    roll, pitch = attitude_to_roll_pitch(q)
    assert abs(roll) < 1e-12 and abs(pitch) < 1e-12


def test_desired_attitude_rejects_non_finite_input_and_roll_pitch_is_zyx():
    with pytest.raises(ValueError, match="finite"):
        desired_attitude((0, math.nan, 1), 0.0)
    with pytest.raises(ValueError, match="yaw"):
        desired_attitude((0, 0, 1), math.inf)
    roll, pitch = attitude_to_roll_pitch(quat.from_euler_zyx(0.1, -0.2, 0.3))
    assert roll == pytest.approx(0.1) and pitch == pytest.approx(-0.2)
    # Right-handed: positive pitch tilts the thrust towards +x, positive roll towards -y.
    q, _ = desired_attitude((0.2, 0.0, 1.0), 0.0)
    assert attitude_to_roll_pitch(q)[1] == pytest.approx(math.atan2(0.2, 1.0))
    q, _ = desired_attitude((0.0, -0.2, 1.0), 0.0)
    assert attitude_to_roll_pitch(q)[0] == pytest.approx(math.atan2(0.2, 1.0))


# --- integral LQR baseline ------------------------------------------------------------------------


def test_integral_lqr_stabilises_a_z_step_without_steady_state_error():
    ctrl = IntegralLqrPosition(NOMINAL)
    for axis in range(3):
        assert np.all(ctrl.closed_loop_poles(axis).real < -0.9)
    np.testing.assert_allclose(ctrl.gains[2], (20.0, 27.1148, 8.3803), rtol=1e-4)
    true = NOMINAL.perturbed(mass_factor=1.2)            # +20 % mass and a constant push
    force = (0.005, 0.0, -0.02)
    ts, ps, outs = simulate(ctrl, true, PositionReference((0.0, 0.0, 0.5)), 12.0, dt=5e-3,
                           force=lambda t: force)
    over, settle = overshoot_and_settling(ts, ps[:, 2], 0.5, 0.01)
    assert np.all(np.abs(ps[:, 2]) < 0.8) and over < 0.3
    assert settle < 5.0
    np.testing.assert_allclose(ps[-1], (0.0, 0.0, 0.5), atol=2e-4)
    assert np.all(np.isfinite(np.array([o.thrust_vector_n for o in outs])))


# --- safe fallback and validation -------------------------------------------------------------------


BAD_INPUTS = [
    ("position", dict(p=(math.nan, 0, 0))),
    ("velocity", dict(v=(0, math.inf, 0))),
    ("reference position", dict(ref=PositionReference((0, 0, math.nan)))),
    ("reference acceleration", dict(ref=PositionReference((0, 0, 1), acceleration=(0, -math.inf, 0)))),
    ("yaw", dict(ref=PositionReference((0, 0, 1), yaw_rad=math.nan))),
    ("m from the vehicle", dict(ref=PositionReference((150.0, 0, 1)))),
    ("time", dict(t=math.nan)),
    ("shape", dict(p=(0, 0))),
]


@pytest.mark.parametrize("controller", ["smc", "lqr"])
@pytest.mark.parametrize(("word", "bad"), BAD_INPUTS, ids=[w for w, _ in BAD_INPUTS])
def test_bad_input_gives_the_safe_fallback_and_never_nan(controller, word, bad):
    ctrl = PositionSmc(NOMINAL, switching="bounds") if controller == "smc" else IntegralLqrPosition(NOMINAL)
    good = PositionReference((0.0, 0.0, 1.0))
    first = ctrl.update(0.0, (0, 0, 0.5), (0, 0, 0), good)
    assert not first.safe_fallback
    args = dict(t=0.01, p=(0, 0, 0.5), v=(0, 0, 0), ref=good) | bad
    out = ctrl.update(args["t"], args["p"], args["v"], args["ref"])
    assert out.safe_fallback and word in out.reason
    assert out.thrust_vector_n == pytest.approx((0.0, 0.0, 0.9 * NOMINAL.weight))
    assert np.all(np.isfinite(out.thrust_vector_n)) and np.all(np.isfinite(out.integral))
    # The next good sample is served normally, and the bad interval was not integrated.
    nxt = ctrl.update(0.02, (0, 0, 0.5), (0, 0, 0), good)
    assert not nxt.safe_fallback and np.all(np.isfinite(nxt.thrust_vector_n))
    assert nxt.integral == first.integral


def test_time_going_backwards_is_rejected_once():
    ctrl = PositionSmc(NOMINAL)
    ref = PositionReference((0.0, 0.0, 1.0))
    ctrl.update(1.0, (0, 0, 0), (0, 0, 0), ref)
    out = ctrl.update(0.5, (0, 0, 0), (0, 0, 0), ref)
    assert out.safe_fallback and "backwards" in out.reason
    assert not ctrl.update(0.6, (0, 0, 0), (0, 0, 0), ref).safe_fallback


@pytest.mark.parametrize("name", ["lambda_p", "lambda_i", "beta0", "epsilon"])
@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, math.inf])
def test_bad_gains_raise_naming_the_gain(name, value):
    with pytest.raises(ValueError, match=name):
        PositionSmcGains(**{name: (1.0, value, 1.0)})
    with pytest.raises(ValueError, match=name):
        PositionSmcGains(**{name: (1.0, 1.0)})


def test_gain_sets_limits_and_lqr_weights_are_validated():
    assert PositionSmcGains.thesis_position_only().lambda_p == (8.0, 8.0, 50.0)
    assert PositionSmcGains.hardware().epsilon == (0.01, 0.01, 1.0)
    assert PositionSmcGains.cascade() == PositionSmcGains()
    assert PositionLimits().max_thrust_n == pytest.approx(NOMINAL.max_thrust)
    assert 0.5 < PositionLimits().max_thrust_n < 0.6
    with pytest.raises(ValueError, match="max_tilt_rad"):
        PositionLimits(max_tilt_rad=math.radians(95))
    with pytest.raises(ValueError, match="min_thrust_n"):
        PositionLimits(max_thrust_n=0.3, min_thrust_n=0.4)
    with pytest.raises(ValueError, match="q_weights"):
        IntegralLqrPosition(NOMINAL, q_weights=(1.0, -1.0, 1.0))
    with pytest.raises(ValueError, match="r_weight"):
        IntegralLqrPosition(NOMINAL, r_weight=math.nan)


# --- one axis at a time: asymmetric inputs --------------------------------------------------------


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_anti_windup_freezes_the_integral_of_the_saturated_axis_only_from_its_own_saturation(axis):
    # The error on one axis only, large enough to saturate it (10° of tilt for x or y, the 0.538 N
    # ceiling for z); the other axes are at their references, unsaturated (raw command 0 for x, y).
    limits = PositionLimits(max_tilt_rad=math.radians(10.0))
    ctrl = PositionSmc(NOMINAL, limits=limits)
    p = [0.0, 0.0, 1.0]
    p[axis] -= 2.0  # 2 m short of the reference: the command pushes towards it, into its limit
    ref = PositionReference((0.0, 0.0, 1.0))
    outs = [ctrl.update(0.01 * k, tuple(p), (0.0, 0.0, 0.0), ref) for k in range(4)]
    assert all(o.saturated and not o.safe_fallback for o in outs)
    # integrating -2 m over 10 ms would deepen the saturation: frozen, the integral stays 0
    assert [o.integral for o in outs] == [(0.0, 0.0, 0.0)] * 4


def test_anti_windup_freezes_z_at_the_thrust_floor_while_x_integrates():
    # z above its reference, commanded below the 0.2 N floor (clamped up: frozen); x 5 cm short of
    # its reference, well inside the tilt limit: its integral grows by its error every step.
    limits = PositionLimits(min_thrust_n=0.2)
    ctrl = PositionSmc(NOMINAL, limits=limits)
    ref = PositionReference((0.0, 0.0, 1.0))
    outs = [ctrl.update(0.01 * k, (-0.05, 0.0, 3.0), (0.0, 0.0, 0.0), ref) for k in range(4)]
    assert all(o.saturated for o in outs)
    assert all(o.thrust_vector_n[2] == pytest.approx(0.2) for o in outs)
    assert [o.integral[2] for o in outs] == [0.0] * 4
    assert [o.integral[0] for o in outs] == pytest.approx([0.0, -5e-4, -1e-3, -1.5e-3], rel=1e-9)
    assert [o.integral[1] for o in outs] == [0.0] * 4


def test_a_straight_down_command_is_reported_saturated():
    # climbing at 3 m/s through the reference: the raw command points down (no horizontal part),
    # the limit lifts it to the 0 N floor, and that is a saturation like any other
    ctrl = PositionSmc(NOMINAL)
    out = ctrl.update(0.0, (0.0, 0.0, 1.0), (0.0, 0.0, 3.0), PositionReference((0.0, 0.0, 1.0)))
    assert out.thrust_vector_n == (0.0, 0.0, 0.0) and out.saturated and not out.safe_fallback


# the three ways into the input check: a float time (the 100 Hz path), a numpy float (the vectorised
# check) and an int (the full check, which names the fault)
TIME_TYPES = [float, np.float64, int]


@pytest.mark.parametrize("controller", ["smc", "lqr"])
@pytest.mark.parametrize("time_type", TIME_TYPES, ids=lambda f: f.__name__)
def test_the_reference_distance_is_measured_from_the_position_not_the_velocity(controller, time_type):
    limits = PositionLimits(max_reference_distance_m=1.0)
    make = {"smc": lambda: PositionSmc(NOMINAL, limits=limits),
            "lqr": lambda: IntegralLqrPosition(NOMINAL, limits=limits)}[controller]
    # 2 m from the reference while flying at 1.5 m/s along x: the velocity row is 0.5 "m" from it
    ctrl = make()
    ref = PositionReference((2.0, 0.0, 1.0))
    assert not ctrl.update(0.0, (1.0, 0.0, 1.0), (0.0, 0.0, 0.0), ref).safe_fallback
    out = ctrl.update(time_type(1), (0.0, 0.0, 1.0), (1.5, 0.0, 1.0), ref)
    assert out.safe_fallback and "m from the vehicle" in out.reason
    # hovering at a reference 3 m up: at the reference, whatever the velocity row's distance to it
    ctrl = make()
    ref = PositionReference((0.0, 0.0, 3.0))
    assert not ctrl.update(0.0, (0.0, 0.0, 3.0), (0.0, 0.0, 0.0), ref).safe_fallback
    assert not ctrl.update(time_type(1), (0.0, 0.0, 3.0), (0.0, 0.0, 0.0), ref).safe_fallback


def test_the_fallback_output_carries_no_switching_and_keeps_the_integral():
    ctrl = PositionSmc(NOMINAL, switching="bounds", limits=WIDE)
    ref = PositionReference((0.0, 0.0, 1.0))
    for k in range(3):
        good = ctrl.update(0.01 * k, (0.1, -0.2, 0.9), (0.0, 0.0, 0.0), ref)
    out = ctrl.update(0.03, (math.nan, 0.0, 0.5), (0.0, 0.0, 0.0), ref)
    assert out.safe_fallback and not out.saturated
    assert out.beta == (0.0, 0.0, 0.0) and out.sliding == (0.0, 0.0, 0.0)
    assert out.integral == good.integral and out.integral != (0.0, 0.0, 0.0)
    assert out.thrust_n == out.thrust_vector_n[2]


def test_validation_names_the_field_and_what_was_expected():
    with pytest.raises(ValueError, match="lambda_p must be three numbers"):
        PositionSmcGains(lambda_p=(1.0, "fast", 1.0))
    with pytest.raises(ValueError, match=r"mass_factor entries must be finite and > 0"):
        UncertaintyBounds(mass_factor=(0.0, 1.8))
    assert UncertaintyBounds(drag_factor=(0.0, 1.0)).drag_factor == (0.0, 1.0)  # drag may vanish
    with pytest.raises(ValueError, match="max_tilt_rad"):
        PositionLimits(max_tilt_rad=-0.1)
    # the per-vehicle limits, from the class or from an instance
    assert WIDE.for_params(NOMINAL) == PositionLimits.for_params(NOMINAL) == PositionLimits()


def test_the_switching_input_saturates_at_beta_on_both_sides_of_the_boundary_layer():
    # s beyond +ε and beyond -ε: u = ∓β exactly (3.59), seen through the thrust of a level vehicle
    ctrl = PositionSmc(NOMINAL, limits=WIDE)
    lp, b0 = PositionSmcGains().lambda_p[0], PositionSmcGains().beta0[0]
    for pe in (0.5, -0.5):  # s_x = Λp pe = ±2.5 m/s, outside ε = 1
        ctrl.reset()
        out = ctrl.update(0.0, (pe, 0.0, 1.0), (0.0, 0.0, 0.0), PositionReference((0.0, 0.0, 1.0)))
        li = PositionSmcGains().lambda_i[0]
        expected = NOMINAL.total_mass * (-li * pe - math.copysign(b0, pe))
        assert out.sliding[0] == pytest.approx(lp * pe)
        assert out.thrust_vector_n[0] == pytest.approx(expected, rel=1e-12)


def test_the_thrust_floor_must_lie_below_the_ceiling():
    with pytest.raises(ValueError, match=r"min_thrust_n must be in \[0, max_thrust_n\)"):
        PositionLimits(max_thrust_n=0.4, min_thrust_n=0.4)
    assert PositionLimits(max_thrust_n=0.4, min_thrust_n=0.0).min_thrust_n == 0.0
