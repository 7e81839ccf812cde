"""Crazyflie 2.0 parameters (SPEC chapter 1): values, derived quantities, perturbed copies, errors."""

import dataclasses
import math

import pytest

from groundstation.control.parameter_error import ParameterError
from groundstation.control.vehicle.params import CRAZYFLIE_2_0, CrazyflieParams, DCMotorParams


def test_nominal_values_are_the_thesis_and_spec_choices():
    p = CRAZYFLIE_2_0
    assert p.mass == 0.027 and p.gravity == 9.81
    assert (p.k_l, p.b, p.arm_length, p.d_air) == (2.2e-8, 1e-9, 0.046, 0.019)
    assert p.inertia == (1.395e-5, 1.436e-5, 2.173e-5)  # (2.11)
    m = p.motor
    assert (m.R_m, m.L_m, m.K_E, m.K_I, m.I_r_plus, m.I_r_minus, m.b_m) == (
        2.3, 0.12, 0.0011, 580.0, 0.031, 0.13, 0.1)  # Table 2.1
    assert p.battery_voltage == 3.7


def test_derived_quantities_match_spec_sanity_checks():
    p = CRAZYFLIE_2_0
    # SPEC §1.6: Ω_max ≈ 2472 rad/s at 3.7 V, hover ≈ 1735 rad/s, max thrust ≈ 0.54 N.
    assert p.max_rotor_speed == pytest.approx(2472, abs=1)
    assert p.hover_rotor_speed == pytest.approx(1735, abs=1)
    assert p.max_thrust == pytest.approx(0.538, abs=0.002)
    assert p.alpha1 == pytest.approx(p.k_l / 0.027)
    assert p.gamma1 == pytest.approx(-0.019 / 0.027)
    g2, g3, g4 = p.gamma_rot
    assert g2 < 0 and g3 > 0 and g4 < 0  # "γ > 0" in the thesis is false
    assert p.alpha_rot[2] == pytest.approx(p.b / p.I_zz)


def test_perturbed_copies_for_the_robustness_scenarios():
    p = CRAZYFLIE_2_0
    q = p.perturbed(mass_factor=1.8, inertia_factor=1.05, battery_voltage=2.5, payload_grams=4.0)
    assert q.mass == pytest.approx(0.027 * 1.8)
    assert q.total_mass == pytest.approx(0.027 * 1.8 + 0.004)
    assert q.I_zz == pytest.approx(2.173e-5 * 1.05)
    assert q.battery_voltage == 2.5
    assert q.max_rotor_speed < p.max_rotor_speed
    assert p.mass == 0.027  # the nominal object is untouched (frozen)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.mass = 1.0  # type: ignore[misc]


@pytest.mark.parametrize(("field", "value", "match"), [
    ("mass", -0.027, "mass must be > 0"),
    ("mass", math.nan, "mass must be finite"),
    ("k_l", math.inf, "k_l must be finite"),
    ("d_air", -0.1, "d_air must be >= 0"),
    ("battery_voltage", 9.0, "battery_voltage must be <= 5"),
    ("payload_kg", -0.001, "payload_kg must be >= 0"),
    ("I_zz", 1.0, "triangle inequality"),
    ("arm_length", "0.046", "arm_length must be a number"),
])
def test_bad_parameters_name_the_field_and_value(field, value, match):
    with pytest.raises(ParameterError, match=match):
        CrazyflieParams(**{field: value})


def test_bad_motor_and_perturbation_values_are_rejected():
    with pytest.raises(ParameterError, match=r"DCMotorParams\.L_m must be > 0"):
        DCMotorParams(L_m=0.0)
    with pytest.raises(ParameterError, match="mass_factor"):
        CRAZYFLIE_2_0.perturbed(mass_factor=-1.0)
    with pytest.raises(ParameterError, match="payload_grams"):
        CRAZYFLIE_2_0.perturbed(payload_grams=math.nan)
