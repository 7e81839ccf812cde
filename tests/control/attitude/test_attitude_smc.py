"""Attitude sliding-mode controller (3.25)-(3.47), control/attitude/attitude_smc.py (SPEC §2.3, §2.4,
§2.6)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.control.attitude.attitude_smc import AttitudeSmc, AttitudeSmcGains, AttitudeSmcOutput
from groundstation.control.math import quaternion as quat
from groundstation.control.vehicle.mixer import mixer_matrix
from groundstation.control.vehicle.motor_model import (
    MotorInputMap,
    duty_for_rotor_speed,
    small_signal_speed_response,
)
from groundstation.control.vehicle.params import CRAZYFLIE_2_0 as P
from groundstation.control.vehicle.params import CRAZYFLIE_2_0_SIMULATED
from groundstation.control.vehicle.quadrotor_fleet import QuadrotorFleet

INERTIA = np.array(P.inertia)
B_DIAG = np.array([P.k_l * P.arm_length, P.k_l * P.arm_length, P.b])

# --------------------------------------------------------------------------- gains


def test_gain_presets_are_table_3_1_and_3_47():
    c = AttitudeSmcGains.cascade()
    assert c == AttitudeSmcGains()
    assert (c.lambda_q, c.beta0, c.epsilon) == ((50, 50, 10), (350, 350, 400), (0.1, 0.1, 0.1))
    a = AttitudeSmcGains.attitude_only()
    assert (a.lambda_q, a.beta0, a.epsilon) == ((100, 100, 80), (350, 350, 350), (0.1, 0.1, 0.1))


def test_rotor_lag_gains_put_both_poles_at_half_the_rotor_bandwidth():
    """for_rotor_lag(τ): Λ/2 = β/ε = fraction/τ on every axis, β0 kept (Table 3.1's by default)."""
    g = AttitudeSmcGains.for_rotor_lag(0.070)
    np.testing.assert_allclose(g.lambda_q, [1 / 0.070] * 3, rtol=1e-12)  # Λ/2 = 0.5/τ
    assert g.beta0 == (350, 350, 400)
    np.testing.assert_allclose(np.array(g.beta0) / np.array(g.epsilon), [0.5 / 0.070] * 3, rtol=1e-12)
    assert AttitudeSmcGains.simulated_rotors() == g  # the simulated vehicle's 70 ms rotors
    f = AttitudeSmcGains.for_rotor_lag(0.1, beta0=(100, 200, 300), fraction=0.25)
    np.testing.assert_allclose(f.lambda_q, [5.0] * 3)
    np.testing.assert_allclose(f.epsilon, [40.0, 80.0, 120.0])
    for bad in (0.0, -0.07, math.nan, math.inf, True, "0.07"):
        with pytest.raises(ValueError, match="rotor_time_constant_s"):
            AttitudeSmcGains.for_rotor_lag(bad)
    for bad in (0.0, 1.5, math.nan):
        with pytest.raises(ValueError, match="fraction"):
            AttitudeSmcGains.for_rotor_lag(0.07, fraction=bad)
    with pytest.raises(ValueError, match="beta0"):
        AttitudeSmcGains.for_rotor_lag(0.07, beta0=(350.0, -1.0, 400.0))


def _boundary_layer_loop(gains, axis, inertia_ratio, w, delay_s=0.0):
    """Open loop of one axis inside the boundary layer, linearised at hover (small angles,
    q_ev ≈ θ/2): ``L = r G_m(s) e^{−s·delay} ((Λ/2 + k) s + k Λ/2) / s²`` with k = β0/ε, G_m the
    simulated rotors' (2.35) response (DC gain 1) and r = I_nominal/I_plant; also the closed-loop
    poles without the delay, from the characteristic polynomial s² D(s) + r N (K_d s + K_p)."""
    m = CRAZYFLIE_2_0_SIMULATED.motor
    lam, k = gains.lambda_q[axis], gains.beta0[axis] / gains.epsilon[axis]
    kd, kp = lam / 2 + k, k * lam / 2
    s = 1j * w
    loop = (inertia_ratio * small_signal_speed_response(m, True, s) * np.exp(-s * delay_s)
            * (kd * s + kp) / s**2)
    dc = m.b_m * m.R_m + m.K_I * m.K_E
    den = np.polymul([m.I_r_plus, m.b_m], [m.L_m, m.R_m])
    den[-1] += m.K_I * m.K_E
    poles = np.roots(np.polyadd(np.polymul([1.0, 0.0, 0.0], den), inertia_ratio * dc * np.array([kd, kp])))
    return loop, poles


def test_rotor_lag_gains_keep_phase_margin_on_the_simulated_rotors_and_the_thesis_gains_do_not():
    """Linear check of for_rotor_lag's design on the 70 ms rotors, every axis, the plant's inertia
    equal to the nominal model's or Förster's (1.15-1.35 times it), 1.5 or 3 ms of delay: measured
    crossover 9.5-11.6 rad/s, phase margin 31.1-34.4°, gain margin 22-29 dB. Table 3.1 and (3.47)
    have closed-loop poles in the right half-plane on the same rotors (even without the delay)."""
    w = np.logspace(-1, 3.3, 20000)
    sim = AttitudeSmcGains.simulated_rotors()
    for axis in range(3):
        for r in (1.0, P.inertia[axis] / CRAZYFLIE_2_0_SIMULATED.inertia[axis]):
            for delay in (0.0015, 0.003):
                loop, poles = _boundary_layer_loop(sim, axis, r, w, delay)
                mag, phase = np.abs(loop), np.degrees(np.unwrap(np.angle(loop)))
                i, j = np.argmax(mag < 1.0), np.argmax(phase < -180.0)
                assert 8.0 < w[i] < 14.0  # crossover below the rotor bandwidth 1/τ = 14.3 rad/s
                assert 180.0 + phase[i] > 30.0
                assert -20.0 * np.log10(mag[j]) > 20.0
                assert np.all(poles.real < 0)
            for thesis in (AttitudeSmcGains.cascade(), AttitudeSmcGains.attitude_only()):
                assert np.any(_boundary_layer_loop(thesis, axis, r, w)[1].real > 0)


@pytest.mark.parametrize(("name", "value"), [
    ("lambda_q", (50.0, 0.0, 10.0)), ("lambda_q", (50.0, -1.0, 10.0)), ("beta0", (math.nan, 1, 1)),
    ("epsilon", (0.1, math.inf, 0.1)), ("epsilon", (0.1, 0.1)), ("a_max", (1.0, 0.0, 0.0)),
    ("r_max", (-0.1, 0.0, 0.0)),
])
def test_bad_gains_raise_naming_the_gain(name, value):
    with pytest.raises(ValueError, match=name):
        AttitudeSmcGains(**{name: value})


def test_bad_constructor_arguments_raise():
    with pytest.raises(ValueError, match="feedforward"):
        AttitudeSmc(P, feedforward="analytic")
    with pytest.raises(ValueError, match="rate_filter_tau_s"):
        AttitudeSmc(P, rate_filter_tau_s=-1.0)
    with pytest.raises(ValueError, match="battery_voltage"):
        AttitudeSmc(P, battery_voltage=math.nan)


# --------------------------------------------------------------------------- the control law


def test_control_law_3_31_against_a_hand_computed_case():
    """q_d = identity, q = (0.8, 0.6, 0, 0), ω_B = (1, 2, 0.05), ω_Bd = ω̇_Bd = 0, Table 3.1 gains.

    s = ω + Λ q_ev = (1 + 50·0.6, 2, 0.05) = (31, 2, 0.05)                        (3.25)
    u = −β sat(s/ε) = (−350, −350, −400·0.5) = (−350, −350, −200)                  (3.37)
    q̇_ev = ½(q_e0 ω + q_ev × ω) = ½((0.8, 1.6, 0.04) + (0, −0.03, 1.2)) = (0.4, 0.785, 0.62)
    Λ q̇_ev = (20, 39.25, 6.2);  g(ω) = (ω_y ω_z, ω_x ω_z, ω_x ω_y) = (0.1, 0.05, 2)
    τ_B = I ᾱ⁻¹ B... = I_ii(−γ̄_i g_i − (Λ q̇_ev)_i + u_i), with I_xx γ̄_2 = I_yy − I_zz etc.:
      τ_x = −(I_yy − I_zz)·0.1  + I_xx(−20 − 350)    = 7.37e-7 − 5.1615e-3    = −5.160763e-3
      τ_y = −(I_zz − I_xx)·0.05 + I_yy(−39.25 − 350) = −3.89e-7 − 5.58963e-3  = −5.590019e-3
      τ_z = −(I_xx − I_yy)·2    + I_zz(−6.2 − 200)   = 8.2e-7 − 4.480726e-3   = −4.479906e-3
    """
    ctl = AttitudeSmc(P, AttitudeSmcGains.cascade())
    out = ctl.update(0.0, [0.8, 0.6, 0.0, 0.0], [1.0, 2.0, 0.05], [1.0, 0.0, 0.0, 0.0], P.weight,
                     omega_desired=(0.0, 0.0, 0.0), omega_dot_desired=(0.0, 0.0, 0.0))
    assert isinstance(out, AttitudeSmcOutput) and not out.safe_fallback and out.reason == ""
    np.testing.assert_allclose(out.q_error, [0.8, 0.6, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(out.sliding, [31.0, 2.0, 0.05], rtol=1e-12)
    np.testing.assert_allclose(out.torque_nm, [-5.160763e-3, -5.590019e-3, -4.479906e-3], rtol=1e-6)
    # (2.19): τ_B = B τ_Bm with B = diag(k_l l, k_l l, b); τ_xm = −5.160763e-3 / 1.012e-9.
    np.testing.assert_allclose(out.torque_scaled * B_DIAG, out.torque_nm, rtol=1e-12)
    assert out.torque_scaled[0] == pytest.approx(-5.160763e-3 / 1.012e-9, rel=1e-6)


def _qd_of(t: float) -> np.ndarray:
    """q_d(t) = q_d0 ⊗ Exp(a(t) n) about a fixed axis: ω_Bd = ȧ n, ω̇_Bd = ä n exactly (3.11)."""
    a = 0.3 * math.sin(2.0 * t)
    n = np.array([0.48, -0.6, 0.64])
    return quat.multiply(quat.from_euler_zyx(0.3, -0.2, 0.5), quat.from_rotation_vector(a * n))


def _wd_of(t: float) -> tuple[np.ndarray, np.ndarray]:
    n = np.array([0.48, -0.6, 0.64])
    return 0.6 * math.cos(2.0 * t) * n, -1.2 * math.sin(2.0 * t) * n


def _rigid_body_rk4(q, w, tau, duration, substeps=20):
    """Ideal rotational dynamics (2.18), (2.21) of the nominal vehicle, torque held."""
    def f(q, w):
        return quat.kinematics(q, w), (tau - np.cross(w, INERTIA * w)) / INERTIA
    h = duration / substeps
    for _ in range(substeps):
        k1 = f(q, w)
        k2 = f(q + 0.5 * h * k1[0], w + 0.5 * h * k1[1])
        k3 = f(q + 0.5 * h * k2[0], w + 0.5 * h * k2[1])
        k4 = f(q + h * k3[0], w + h * k3[1])
        q = q + h / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        w = w + h / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return q, w


def _sliding(t, q, w, lam):
    """s_q (3.25) computed independently of the module: ω_B − ω_Bd + Λ Im(q_d* ⊗ q)."""
    return w - _wd_of(t)[0] + lam * quat.multiply(quat.conjugate(_qd_of(t)), q)[1:]


@pytest.mark.parametrize("omega", [(3.0, -2.0, 4.0), (-0.2, 0.1, 0.3)])
def test_sliding_dynamics_3_32_hold_exactly_on_the_nominal_model(omega):
    """ṡ_q = u_q: finite-difference s_q along (2.18) with the unconstrained torque of (3.31).

    The reference rotates (ω_Bd, ω̇_Bd ≠ 0, passed exactly), so this fails if the [q_ev]× ω_Bd
    term of the exact q̇_ev is dropped ((3.18) form, [A-12]) or the sign of ω̇_Bd is flipped [A-13].
    """
    gains = AttitudeSmcGains.cascade()
    lam = np.array(gains.lambda_q)
    t = 0.4
    q = quat.multiply(_qd_of(t), quat.from_rotation_vector([0.5, -0.4, 0.3]))  # large error
    w = np.array(omega)
    wd, wdd = _wd_of(t)
    out = AttitudeSmc(P, gains).update(t, q, w, _qd_of(t), 0.0, omega_desired=wd,
                                       omega_dot_desired=wdd)
    np.testing.assert_allclose(out.sliding, _sliding(t, q, w, lam), rtol=1e-12)
    u = -np.array(gains.beta0) * np.clip(out.sliding / np.array(gains.epsilon), -1.0, 1.0)
    h = 1e-5
    q_plus, w_plus = _rigid_body_rk4(q, w, out.torque_nm, h)
    q_minus, w_minus = _rigid_body_rk4(q, w, out.torque_nm, -h)
    s_dot = (_sliding(t + h, q_plus, w_plus, lam) - _sliding(t - h, q_minus, w_minus, lam)) / (2 * h)
    np.testing.assert_allclose(s_dot, u, rtol=1e-6, atol=1e-4)
    # Outside the boundary layer |s_i| decreases at the rate β_i (3.36).
    outside = np.abs(out.sliding) > np.array(gains.epsilon)
    assert outside.any()
    np.testing.assert_allclose((np.sign(out.sliding) * s_dot)[outside],
                               -np.array(gains.beta0)[outside], rtol=1e-6)


def test_computed_switching_gain_3_43_and_its_cap():
    gains = AttitudeSmcGains(a_max=(0.5, 0.0, 0.2), r_max=(1.0, 2.0, 0.0), beta_max=(1e3, 1e3, 1e3))
    ctl = AttitudeSmc(P, gains)
    e, g = np.array([10.0, -3.0, 5.0]), np.array([-4.0, 1.0, 7.0])
    # ρ = a_max|e| + r_max|g| = (5 + 4, 0 + 2, 1 + 0); β = ρ/(1 − a_max) + β0.
    np.testing.assert_allclose(ctl.switching_gain(e, g), [9 / 0.5 + 350, 2 + 350, 1 / 0.8 + 400])
    np.testing.assert_allclose(ctl.switching_gain(1e6 * e, g), [1e3, 352, 1e3])
    np.testing.assert_allclose(AttitudeSmc(P).switching_gain(e, g), [350, 350, 400])  # β0 only


# --------------------------------------------------------------------------- allocation and motor


def test_allocation_round_trip_drive_ratio_and_duty():
    ctl = AttitudeSmc(P)
    q = quat.from_rotation_vector([0.0, 0.0, 1e-4])
    out = ctl.update(0.0, q, [0.0, 0.0, 0.0], [1, 0, 0, 0], P.weight, (0, 0, 0), (0, 0, 0))
    assert np.all(out.rotor_speed > 0) and np.all(out.rotor_speed < P.max_rotor_speed)
    wrench = mixer_matrix(P) @ out.rotor_speed ** 2  # M Ω² (2.8)
    np.testing.assert_allclose(wrench, [P.weight, *out.torque_nm], rtol=1e-9, atol=1e-15)
    # U_m = steady-state inverse of (2.35); duty through h⁻¹ of the Hammerstein map.
    np.testing.assert_allclose(out.drive_ratio, out.rotor_speed / P.max_rotor_speed, rtol=1e-12)
    h = MotorInputMap(P)
    np.testing.assert_allclose([h.drive_ratio(d) for d in out.duty], out.drive_ratio, rtol=1e-9)
    # A lower battery needs a larger drive ratio for the same speeds.
    low = AttitudeSmc(P).update(0.0, q, [0, 0, 0], [1, 0, 0, 0], P.weight, (0, 0, 0), (0, 0, 0),
                                battery_voltage=3.0)
    np.testing.assert_allclose(low.rotor_speed, out.rotor_speed, rtol=1e-12)
    np.testing.assert_allclose(low.drive_ratio, out.drive_ratio * 3.7 / 3.0, rtol=1e-12)


def test_allocation_clips_at_zero_and_at_full_speed():
    out = AttitudeSmc(P).update(0.0, quat.from_rotation_vector([1.0, 0.0, 0.0]), [40.0, 0, 0],
                                [1, 0, 0, 0], 0.5 * P.max_thrust)
    assert np.any(out.rotor_speed == 0.0)
    assert np.any(np.isclose(out.rotor_speed, P.max_rotor_speed, rtol=1e-12))
    assert np.all(out.drive_ratio >= 0) and np.all(out.drive_ratio <= 1)
    assert np.all((out.duty >= 0) & (out.duty <= 1))


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(("kwargs", "reason"), [
    ({"q": [math.nan, 0, 0, 1]}, "q"), ({"q": [0, 0, 0, 0]}, "q"),
    ({"omega_body": [0, math.inf, 0]}, "omega_body"), ({"q_desired": [1, math.nan, 0, 0]}, "q_desired"),
    ({"omega_desired": [0, math.nan, 0]}, "omega_desired"), ({"t": math.nan}, "time"),
])
def test_bad_state_gives_zero_torque_and_at_most_hover(kwargs, reason):
    args = {"t": 0.0, "q": [1, 0, 0, 0], "omega_body": [0, 0, 0], "q_desired": [1, 0, 0, 0],
            "thrust_n": 2.0 * P.weight} | kwargs
    out = AttitudeSmc(P).update(**args)
    assert out.safe_fallback and reason in out.reason
    np.testing.assert_array_equal(out.torque_nm, 0.0)
    for field in (out.torque_scaled, out.rotor_speed, out.drive_ratio, out.duty, out.sliding, out.q_error):
        assert np.all(np.isfinite(field))
    np.testing.assert_allclose(out.duty, duty_for_rotor_speed(P, P.hover_rotor_speed), rtol=1e-9)


@pytest.mark.parametrize("thrust", [-0.1, math.nan, math.inf])
def test_bad_thrust_gives_zero_duty(thrust):
    out = AttitudeSmc(P).update(0.0, [1, 0, 0, 0], [0, 0, 0], [1, 0, 0, 0], thrust)
    assert out.safe_fallback and "thrust" in out.reason
    np.testing.assert_array_equal(out.duty, 0.0)
    np.testing.assert_array_equal(out.torque_nm, 0.0)


def test_small_thrust_fallback_keeps_the_requested_thrust():
    out = AttitudeSmc(P).update(0.0, [1, 0, 0, 0], [0, math.nan, 0], [1, 0, 0, 0], 0.1)
    np.testing.assert_allclose(mixer_matrix(P)[0] @ out.rotor_speed ** 2, 0.1, rtol=1e-9)


# --------------------------------------------------------------------------- feedforward


def test_reference_rates_from_filtered_finite_differences_and_zero_mode():
    """q_d rotating at a constant rate: the default estimates ω_Bd, so s_q → 0 on the reference."""
    rate = np.array([0.5, -1.0, 2.0])
    for mode, expected_s in (("filtered", np.zeros(3)), ("zero", rate)):
        ctl = AttitudeSmc(P, feedforward=mode)
        for k in range(200):
            t = k * 1e-3
            qd = quat.multiply(quat.from_euler_zyx(0.2, 0.1, -0.3), quat.from_rotation_vector(rate * t))
            out = ctl.update(t, qd, rate, qd, P.weight)
        np.testing.assert_allclose(out.sliding, expected_s, atol=2e-6)
    # Given values override the estimate; reset() forgets the history.
    ctl.reset()
    out = ctl.update(0.0, [1, 0, 0, 0], rate, [1, 0, 0, 0], P.weight, omega_desired=rate)
    np.testing.assert_allclose(out.sliding, 0.0, atol=1e-15)


# --------------------------------------------------------------------------- closed loop


def _fly(plant, gains, q_ref, duration, *, ideal_torque=False, ff=None):
    """1 ms physics (QuadrotorFleet, RK4) with the controller computed every 1 ms and held (ZOH).

    ``ideal_torque``: the thesis's §2.4 setting, τ_B applied directly as an external body torque
    (no rotors). Otherwise the duty goes to the DC-motor model of ``plant``. The drone starts far
    above the floor so that falling does not matter (attitude only). Returns the attitude error
    angle [rad] after each step.
    """
    fleet = QuadrotorFleet([plant])
    fleet.set_state(0, position=(0.0, 0.0, 100.0),
                    rotor_speed=[0.0 if ideal_torque else plant.hover_rotor_speed] * 4)
    ctl = AttitudeSmc(P, gains)
    errors = np.empty(round(duration / 1e-3))
    zero = np.zeros((1, 3))
    for k in range(len(errors)):
        t = k * 1e-3
        st = fleet.state(0)
        extra = {} if ff is None else dict(zip(("omega_desired", "omega_dot_desired"), ff(t), strict=True))
        out = ctl.update(t, st.quaternion, st.angular_velocity, q_ref(t), plant.weight, **extra)
        assert not out.safe_fallback
        if ideal_torque:
            fleet.set_external_wrench(zero, out.torque_nm[None, :])
        else:
            fleet.set_motor_duty(out.duty[None, :])
        fleet.step(1)
        errors[k] = quat.angle_between(fleet.state(0).quaternion, q_ref(t + 1e-3))
    return errors


SCENARIO_1 = quat.from_euler_zyx(math.pi / 3, math.pi / 4, math.pi / 4)


def _settling_time(errors, threshold):
    above = np.nonzero(errors > threshold)[0]
    return 0.0 if len(above) == 0 else (above[-1] + 1) * 1e-3


def test_scenario_1_ideal_torque_converges_with_the_3_47_gains():
    """§2.4 scenario 1 as in the thesis (rigid body (2.18), no rotors), T_s = 1 ms ZOH.

    Measured: error < 0.1 rad at 0.144 s, < 0.02 rad at 0.178 s, then a 2.6e-3 rad chatter: at
    1 ms, β/ε·T_s = 3.5 > 2 makes the boundary layer unstable in discrete time (the thesis's
    scenario 2: larger T_s, larger steady error). At T_s = 0.2 ms the error goes to 1e-14.
    """
    errors = _fly(P, AttitudeSmcGains.attitude_only(), lambda t: SCENARIO_1, 1.0, ideal_torque=True)
    assert errors[0] > 1.2
    assert _settling_time(errors, 0.1) < 0.2
    assert _settling_time(errors, 0.02) < 0.25
    assert errors[500:].max() < 5e-3


def test_scenario_1_with_the_simulated_rotors():
    """Same with CRAZYFLIE_2_0_SIMULATED (70 ms rotors both ways, Förster's inertia), thrust = weight.

    The thesis's (3.47) gains never hold attitude on these rotors: β/ε = 3500 1/s against a rotor
    bandwidth of 14 1/s; measured, the error swings between 0.24 and 0.8 rad and never settles.
    With :meth:`AttitudeSmcGains.simulated_rotors` (both poles at 1/(2τ) = 7.1 1/s) it converges,
    but a real rotor sets the pace, not the thesis's 0.2 s: measured, error < 0.1 rad at 0.445 s,
    < 0.02 rad at 0.924 s, at most 9.1e-3 rad on [1.0, 1.5] s and 1.4e-3 rad at 1.5 s (the bounds
    below leave about 10-40 % over these; on the old 20x faster rotors (3.47) settled in 0.15 s).
    """
    thesis = _fly(CRAZYFLIE_2_0_SIMULATED, AttitudeSmcGains.attitude_only(), lambda t: SCENARIO_1, 0.6)
    assert thesis[300:].min() > 0.2
    errors = _fly(CRAZYFLIE_2_0_SIMULATED, AttitudeSmcGains.simulated_rotors(), lambda t: SCENARIO_1, 1.5)
    assert errors[0] > 1.2
    assert _settling_time(errors, 0.1) < 0.5
    assert _settling_time(errors, 0.02) < 1.0
    assert errors[1000:].max() < 0.012
    assert errors[-1] < 2e-3


def test_scenario_1_fails_with_the_table_2_1_motors():
    """Honest negative result: with the thesis's own slow DC motors (Table 2.1, 90/300 ms) the
    (3.47) gains do not hold attitude; the vehicle tumbles (error reaches ~π). The same holds on
    the simulated vehicle's realistic 70 ms rotors (test_scenario_1_with_the_simulated_rotors):
    the thesis's gains need rotors many times faster than a real Crazyflie's."""
    errors = _fly(P, AttitudeSmcGains.attitude_only(), lambda t: SCENARIO_1, 1.5)
    assert errors[500:].max() > 1.0


def _scenario_4_ref(t: float) -> np.ndarray:
    """§2.4 scenario 4: roll −0.1·(π/4) sin 2t [R], pitch (π/4) sin 2t, yaw (π/4) sin 2t."""
    a = math.pi / 4 * math.sin(2.0 * t)
    return quat.from_euler_zyx(-0.1 * a, a, a)


def _scenario_4_rates(t: float) -> tuple[np.ndarray, np.ndarray]:
    """ω_Bd = 2 Im(q_d* ⊗ q̇_d) (3.11) and ω̇_Bd by central differences of the closed form."""
    def wd(t):
        dq = (_scenario_4_ref(t + 1e-6) - _scenario_4_ref(t - 1e-6)) / 2e-6
        return 2.0 * quat.multiply(quat.conjugate(_scenario_4_ref(t)), dq)[1:]
    return wd(t), (wd(t + 1e-4) - wd(t - 1e-4)) / 2e-4


def test_tracking_sinusoidal_references_ideal_torque():
    """Scenario 4 without the disturbance. Measured on t ∈ [1, 3] s: max error 1.8e-3 rad with
    the reference's kinematics, 3.9e-3 rad with the default filtered differences of q_d, and
    5.3e-2 rad with zero feed-forward."""
    gains = AttitudeSmcGains.attitude_only()
    given = _fly(P, gains, _scenario_4_ref, 1.5, ideal_torque=True, ff=_scenario_4_rates)
    filtered = _fly(P, gains, _scenario_4_ref, 1.5, ideal_torque=True)
    assert given[500:].max() < 3e-3
    assert filtered[500:].max() < 6e-3


def test_tracking_sinusoidal_references_with_the_simulated_rotors():
    """Scenario 4 on CRAZYFLIE_2_0_SIMULATED with :meth:`AttitudeSmcGains.simulated_rotors` and the
    reference's kinematics, measured on t ∈ [1, 2] s (after the start-up transient, whose 0.2 s
    time constant is the rotors'): max 2.7e-2 rad. Why more than the 0.025 rad the thesis's gains
    held on the old 20x faster rotors: the feed-forward torque arrives through the 70 ms rotor lag,
    and the plant's inertia (Förster's) is 15-35 % above the controller's nominal model, which a
    boundary layer this wide (linear for |s_q| < 49 rad/s) no longer rejects. Measured with these
    gains: 1.4e-2 rad with the nominal inertia (the lag alone), 2.1e-2 rad on the old fast rotors
    with Förster's inertia, 2.4e-3 rad on the old rotors with the nominal inertia. The thesis's
    (3.47) gains lose the reference entirely on these rotors (1.25 rad)."""
    errors = _fly(CRAZYFLIE_2_0_SIMULATED, AttitudeSmcGains.simulated_rotors(), _scenario_4_ref, 2.0,
                  ff=_scenario_4_rates)
    assert errors[1000:].max() < 0.035
