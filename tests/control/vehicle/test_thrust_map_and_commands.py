"""Thrust maps (SPEC §4.2, reference §8.3) and thrust vector → cflib RPYT commands (SPEC §4.2 [D])."""

from __future__ import annotations

import ast
import json
import math
import re
from dataclasses import replace

import numpy as np
import pytest
from repo_paths import REPO_ROOT

from groundstation.control.math import quaternion as quat
from groundstation.control.position.command_conversion import (
    CFLIB_MAX_TILT_DEG,
    CFLIB_MAX_YAW_RATE_DPS,
    AttitudeCommand,
    attitude_command_to_world_thrust,
    thrust_vector_to_attitude_command,
)
from groundstation.control.vehicle.params import GRAVITY, ThrustMapParams
from groundstation.control.vehicle.thrust_map import (
    LinearThrustMap,
    PolynomialThrustMap,
    ThrustMap,
    fit_linear_thrust_map,
    fit_polynomial_thrust_map,
    thrust_map_from_dict,
)
from groundstation.drivers.crazyradio import messages

POLY = PolynomialThrustMap()
LINEAR = LinearThrustMap()
HOVER_N = 0.027 * GRAVITY
E_X, E_Y, E_Z = np.eye(3)


def grams_to_n(grams: float) -> float:
    return grams * GRAVITY / 1000.0


# --- polynomial map -------------------------------------------------------------------------------

def test_polynomial_defaults_match_spec_and_params() -> None:
    assert POLY.coefficients == (4.09e-4, 0.1405, -0.099)
    assert (POLY.pwm_max, POLY.command_max, POLY.nominal_voltage) == (255.0, 60000, 3.7)
    assert POLY.version == "thesis-5.1-corrected"
    assert not POLY.voltage_correction
    assert PolynomialThrustMap.from_params(ThrustMapParams()) == POLY
    assert isinstance(POLY, ThrustMap) and isinstance(LINEAR, ThrustMap)


def test_polynomial_inversion_round_trips_to_1e_9() -> None:
    params = ThrustMapParams()
    for pwm in np.linspace(1.0, 255.0, 509):
        grams = POLY.grams_for_pwm(pwm)
        assert grams == pytest.approx(params.thrust_grams(pwm), abs=1e-12)
        assert POLY.pwm_for_grams(grams) == pytest.approx(pwm, abs=1e-9)
    max_n = POLY.max_thrust_n()
    for thrust in np.linspace(1e-4, max_n, 400):
        pwm = POLY.pwm_for_thrust(thrust)
        assert POLY.thrust_for_pwm(pwm) == pytest.approx(thrust, abs=1e-9)


def test_polynomial_command_round_trip_within_one_step() -> None:
    for thrust in np.linspace(0.01, POLY.max_thrust_n(), 200):
        cmd = POLY.command_for_thrust(thrust)
        assert isinstance(cmd, int)
        # One command step is 255/60000 PWM; the slope is at most 2a·255 + b ≈ 0.35 g/PWM.
        assert POLY.thrust_for_command(cmd) == pytest.approx(thrust, abs=grams_to_n(0.35 * 255 / 60000))


def test_polynomial_clamps_to_pwm_and_command_range() -> None:
    assert POLY.pwm_for_grams(1e6) == 255.0
    assert POLY.pwm_for_grams(-5.0) == 0.0
    assert POLY.command_for_thrust(10.0) == 60000
    assert POLY.command_for_thrust(POLY.max_thrust_n() * 1.01) == 60000
    assert POLY.thrust_for_command(70000) == POLY.thrust_for_command(60000) == POLY.max_thrust_n()
    assert POLY.thrust_for_command(-100) == 0.0
    assert POLY.max_thrust_n() == pytest.approx(grams_to_n(62.3), rel=2e-3)   # SPEC §4.2: ≈ 62.3 g


def test_hover_27_g_is_pwm_137_7_and_command_32400() -> None:
    assert POLY.pwm_for_thrust(HOVER_N) == pytest.approx(137.7, abs=0.05)
    assert abs(POLY.command_for_thrust(HOVER_N) - 32400) <= 10


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, -1.0, 0.0, -1e-12, "x", None])
def test_bad_or_non_positive_thrust_gives_command_zero(bad: object) -> None:
    assert POLY.command_for_thrust(bad) == 0  # type: ignore[arg-type]
    assert LINEAR.command_for_thrust(bad) == 0  # type: ignore[arg-type]


def test_non_finite_command_gives_zero_thrust() -> None:
    for m in (POLY, LINEAR):
        assert m.thrust_for_command(math.nan) == 0.0
        assert m.thrust_for_command(math.inf) == 0.0


def test_battery_correction_raises_command_by_voltage_ratio_squared() -> None:
    corr = replace(POLY, voltage_correction=True)
    ratio = (3.7 / 3.3) ** 2
    for thrust in (0.1, HOVER_N, 0.4):
        low = corr.pwm_for_thrust(thrust, 3.3)
        nom = corr.pwm_for_thrust(thrust, 3.7)
        assert nom == pytest.approx(POLY.pwm_for_thrust(thrust), abs=1e-12)
        assert low > nom
        # In thrust terms (the map at nominal voltage), the sagged command asks for (3.7/3.3)² more.
        assert corr.grams_for_pwm(low) / corr.grams_for_pwm(nom) == pytest.approx(ratio, rel=1e-9)
        c_low, c_nom = corr.command_for_thrust(thrust, 3.3), corr.command_for_thrust(thrust, 3.7)
        assert c_low > c_nom
        achieved = POLY.thrust_for_command(c_low) / POLY.thrust_for_command(c_nom)
        assert achieved == pytest.approx(ratio, rel=1e-3)
        # The inverse at the same voltage gives the thrust back.
        assert corr.thrust_for_command(c_low, 3.3) == pytest.approx(thrust, abs=2e-5)


def test_battery_correction_off_clamped_and_ignores_bad_voltage() -> None:
    assert POLY.command_for_thrust(HOVER_N, 3.0) == POLY.command_for_thrust(HOVER_N)  # correction off
    corr = replace(POLY, voltage_correction=True)
    base = corr.command_for_thrust(HOVER_N)
    for bad in (math.nan, math.inf, -3.0, 0.0):
        assert corr.command_for_thrust(HOVER_N, bad) == base
    assert corr.voltage_factor(1.0) == corr.voltage_factor(2.5) == pytest.approx((2.5 / 3.7) ** 2)
    assert corr.voltage_factor(5.0) == corr.voltage_factor(4.2)


@pytest.mark.parametrize("kwargs, word", [
    ({"coefficients": (0.0, 0.14, -0.1)}, "a"),
    ({"coefficients": (-1e-4, 0.14, -0.1)}, "a"),
    ({"coefficients": (math.nan, 0.14, -0.1)}, "a"),
    ({"coefficients": (4e-4, math.inf, -0.1)}, "b"),
    ({"coefficients": (4e-4, -0.1, -0.1)}, "b"),
    ({"coefficients": (4e-4, 0.1)}, "coefficients"),
    ({"coefficients": (4e-4, 0.1, True)}, "c"),
    ({"coefficients": (4e-4, 0.1, -100.0)}, "positive thrust"),
    ({"pwm_max": 0.0}, "pwm_max"),
    ({"command_max": 70000}, "command_max"),
    ({"command_max": 60000.0}, "command_max"),
    ({"nominal_voltage": math.nan}, "nominal_voltage"),
    ({"voltage_min": 3.8}, "voltage_min"),
    ({"version": ""}, "version"),
])
def test_polynomial_configuration_errors(kwargs: dict, word: str) -> None:
    with pytest.raises(ValueError, match=word):
        PolynomialThrustMap(**kwargs)


# --- linear map -------------------------------------------------------------------------------------

def test_linear_map_defaults_and_inverse() -> None:
    assert LINEAR.k == pytest.approx(65535 / (4 * 0.12))
    assert LinearThrustMap.from_firmware() == LINEAR
    # Reference §8.3: hover of a 29 g CF2.1 ≈ 0.029·9.81/4/0.12·65535 ≈ 38 800.
    assert LINEAR.command_for_thrust(0.029 * GRAVITY) == round(0.029 * GRAVITY / 4 / 0.12 * 65535)
    assert abs(LINEAR.command_for_thrust(0.029 * GRAVITY) - 38800) < 100
    for thrust in np.linspace(0.001, LINEAR.max_thrust_n(), 100):
        cmd = LINEAR.command_for_thrust(thrust)
        assert LINEAR.thrust_for_command(cmd) == pytest.approx(thrust, abs=0.5 / LINEAR.k + 1e-15)
    assert LINEAR.command_for_thrust(1.0) == 60000
    assert LINEAR.thrust_for_command(65000) == pytest.approx(60000 / LINEAR.k)
    assert LINEAR.command_for_thrust(HOVER_N, 3.0) == LINEAR.command_for_thrust(HOVER_N)  # onboard comp.
    with pytest.raises(ValueError, match="k"):
        LinearThrustMap(k=0.0)
    with pytest.raises(ValueError, match="k"):
        LinearThrustMap(k=math.nan)
    with pytest.raises(ValueError, match="motors"):
        LinearThrustMap.from_firmware(motors=0)


# --- refits ------------------------------------------------------------------------------------------

def test_polynomial_fit_recovers_known_coefficients() -> None:
    truth = PolynomialThrustMap(coefficients=(4.2e-4, 0.13, -0.05))
    commands = np.linspace(8000, 56000, 25)
    thrusts = np.array([truth.thrust_for_command(c) for c in commands])
    fitted = fit_polynomial_thrust_map(commands, thrusts)
    np.testing.assert_allclose(fitted.coefficients, truth.coefficients, rtol=1e-8, atol=1e-10)
    assert fitted.version.startswith("thesis-5.1-corrected+fit-full-25pts-")
    assert fit_polynomial_thrust_map(commands, thrusts).version == fitted.version       # deterministic
    assert fit_polynomial_thrust_map(commands, thrusts, version="lab-2024").version == "lab-2024"


def test_polynomial_fit_with_battery_voltages() -> None:
    truth = PolynomialThrustMap(coefficients=(4.0e-4, 0.15, -0.1), voltage_correction=True)
    commands = np.linspace(10000, 50000, 12)
    volts = np.linspace(4.1, 3.4, 12)
    thrusts = np.array([truth.thrust_for_command(c, v) for c, v in zip(commands, volts, strict=True)])
    fitted = fit_polynomial_thrust_map(commands, thrusts, battery_voltages=volts)
    assert fitted.voltage_correction
    np.testing.assert_allclose(fitted.coefficients, truth.coefficients, rtol=1e-8, atol=1e-10)


def test_polynomial_scale_fit_from_one_hover_point() -> None:
    cmd = POLY.command_for_thrust(HOVER_N)
    # The vehicle needed this command to carry 10 % more than the map says.
    fitted = fit_polynomial_thrust_map([cmd], [1.1 * POLY.thrust_for_command(cmd)], mode="scale")
    np.testing.assert_allclose(fitted.coefficients, np.array(POLY.coefficients) * 1.1, rtol=1e-12)
    assert "fit-scale-1pts" in fitted.version


def test_linear_fit_recovers_k() -> None:
    thrusts = np.array([0.25, 0.27, 0.30, 0.33])
    fitted = fit_linear_thrust_map(120000.0 * thrusts, thrusts)
    assert fitted.k == pytest.approx(120000.0, rel=1e-12)
    assert fitted.version.startswith("firmware-cf21plus-batcomp+fit-4pts-")
    single = fit_linear_thrust_map([36000], [HOVER_N], version="hover-2024-05-01")
    assert single.k == pytest.approx(36000 / HOVER_N) and single.version == "hover-2024-05-01"


@pytest.mark.parametrize("commands, thrusts, word", [
    ([10000, 20000, math.nan], [0.1, 0.2, 0.3], "non-finite"),
    ([10000, 20000, 30000], [0.1, math.inf, 0.3], "non-finite"),
    ([10000, 20000, 30000], [0.1, -0.2, 0.3], "> 0"),
    ([0, 20000, 30000], [0.1, 0.2, 0.3], "> 0"),
    ([10000, 20000], [0.1, 0.2], "at least 3"),
    ([10000, 20000, 30000], [0.1, 0.2], "points"),
    ([20000, 20000, 20000], [0.2, 0.21, 0.19], "distinct"),
    ([10000, 20000, 70000], [0.1, 0.2, 0.3], "command_max"),
    ([[10000, 20000, 30000]], [[0.1, 0.2, 0.3]], "one-dimensional"),
    ([10000, 20000, 30000], ["a", "b", "c"], "numeric"),
    # Concave data: the least-squares a is negative, which the map rejects.
    ([10000, 30000, 50000], [0.1, 0.4, 0.5], "unusable"),
])
def test_polynomial_fit_rejects_bad_data(commands: list, thrusts: list, word: str) -> None:
    with pytest.raises(ValueError, match=word):
        fit_polynomial_thrust_map(commands, thrusts)


def test_fits_reject_other_bad_input() -> None:
    with pytest.raises(ValueError, match="at least 1"):
        fit_linear_thrust_map([], [])
    with pytest.raises(ValueError, match="> 0"):
        fit_linear_thrust_map([30000], [-0.2])
    with pytest.raises(ValueError, match="battery_voltages"):
        fit_polynomial_thrust_map([1e4, 2e4, 3e4], [0.1, 0.2, 0.3], battery_voltages=[3.7, math.nan, 3.6])
    with pytest.raises(ValueError, match="mode"):
        fit_polynomial_thrust_map([1e4, 2e4, 3e4], [0.1, 0.2, 0.3], mode="cubic")  # type: ignore[arg-type]


# --- configuration dicts -------------------------------------------------------------------------

@pytest.mark.parametrize("m", [POLY, replace(POLY, voltage_correction=True, version="v2", source="lab"),
                               LINEAR, LinearThrustMap(k=125000.0, version="hover-fit")])
def test_dict_round_trip(m: PolynomialThrustMap | LinearThrustMap) -> None:
    d = m.to_dict()
    assert thrust_map_from_dict(d) == m
    assert thrust_map_from_dict(json.loads(json.dumps(d))) == m


def test_from_dict_minimal_and_errors() -> None:
    m = thrust_map_from_dict({"type": "polynomial", "version": "x",
                              "coefficients": {"a": 4.09e-4, "b": 0.1405, "c": -0.099}})
    assert m == replace(POLY, version="x")
    with pytest.raises(ValueError, match="'cubic'"):
        thrust_map_from_dict({"type": "cubic", "version": "x", "coefficients": {}})
    with pytest.raises(ValueError, match="None"):
        thrust_map_from_dict({"version": "x", "coefficients": {"k": 1.0}})
    with pytest.raises(ValueError, match="pwm_maximum"):
        thrust_map_from_dict({**POLY.to_dict(), "pwm_maximum": 255})
    with pytest.raises(ValueError, match="version"):
        thrust_map_from_dict({"type": "linear", "coefficients": {"k": 1.0}})
    with pytest.raises(ValueError, match="coefficients"):
        thrust_map_from_dict({"type": "linear", "version": "x", "coefficients": {"a": 1.0}})
    with pytest.raises(ValueError, match="a"):
        thrust_map_from_dict({**POLY.to_dict(), "coefficients": {"a": -1.0, "b": 0.1, "c": 0.0}})
    with pytest.raises(ValueError, match="k"):
        thrust_map_from_dict({**LINEAR.to_dict(), "coefficients": {"k": "fast"}})
    with pytest.raises(ValueError, match="mapping"):
        thrust_map_from_dict([("type", "linear")])  # type: ignore[arg-type]


# --- thrust vector → command: signs -----------------------------------------------------------------

YAWS = (0.0, 0.7, math.pi / 2, -2.0, math.pi, 3.0)


def body_axis_world(roll_deg: float, pitch_deg: float, yaw: float, axis: np.ndarray) -> np.ndarray:
    q = quat.from_euler_zyx(math.radians(roll_deg), math.radians(pitch_deg), yaw)
    return quat.rotate(q, axis)


def yaw_frame(yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """World directions of body +x and +y at heading ``yaw`` (level)."""
    return np.array([math.cos(yaw), math.sin(yaw), 0.0]), np.array([-math.sin(yaw), math.cos(yaw), 0.0])


@pytest.mark.parametrize("yaw", YAWS)
def test_positive_cflib_roll_is_right_side_down_towards_minus_y_body(yaw: float) -> None:
    _, y_b = yaw_frame(yaw)
    # Thrust tilted towards −y body (to the right): the drone must roll right side down.
    t = HOVER_N * (E_Z - 0.2 * y_b)
    cmd = thrust_vector_to_attitude_command(t, yaw, yaw, POLY)
    assert cmd.roll_deg > 5.0
    assert cmd.pitch_deg == pytest.approx(0.0, abs=1e-9)
    assert cmd.roll_deg == pytest.approx(math.degrees(math.atan(0.2)), abs=1e-9)
    # Rotating e_z by the commanded angles (ZYX, cflib roll = RH roll) reproduces that direction,
    # and the right side (−y body) goes down.
    z_b = body_axis_world(cmd.roll_deg, cmd.pitch_deg, yaw, E_Z)
    np.testing.assert_allclose(z_b, t / np.linalg.norm(t), atol=1e-12)
    assert float(np.dot(z_b, -y_b)) > 0.0
    assert body_axis_world(cmd.roll_deg, cmd.pitch_deg, yaw, -E_Y)[2] < 0.0


@pytest.mark.parametrize("yaw", YAWS)
def test_positive_cflib_pitch_is_nose_down_towards_plus_x_body(yaw: float) -> None:
    x_b, _ = yaw_frame(yaw)
    t = HOVER_N * (E_Z + 0.3 * x_b)
    cmd = thrust_vector_to_attitude_command(t, yaw, yaw, POLY)
    assert cmd.pitch_deg == pytest.approx(math.degrees(math.atan(0.3)), abs=1e-9)
    assert cmd.roll_deg == pytest.approx(0.0, abs=1e-9)
    z_b = body_axis_world(cmd.roll_deg, cmd.pitch_deg, yaw, E_Z)
    np.testing.assert_allclose(z_b, t / np.linalg.norm(t), atol=1e-12)
    assert body_axis_world(cmd.roll_deg, cmd.pitch_deg, yaw, E_X)[2] < 0.0      # nose down


@pytest.mark.parametrize("yaw", YAWS)
@pytest.mark.parametrize("roll_deg, pitch_deg", [(10.0, 0.0), (0.0, -12.0), (15.0, 20.0), (-8.0, 5.0)])
def test_general_direction_reproduced_by_rotating_e_z(yaw: float, roll_deg: float, pitch_deg: float) -> None:
    t = 0.3 * body_axis_world(roll_deg, pitch_deg, yaw, E_Z)
    cmd = thrust_vector_to_attitude_command(t, yaw, yaw, LINEAR, max_tilt_deg=45.0)
    assert cmd.roll_deg == pytest.approx(roll_deg, abs=1e-9)
    assert cmd.pitch_deg == pytest.approx(pitch_deg, abs=1e-9)
    assert not cmd.tilt_clamped and not cmd.safe_fallback and cmd.reason == ""
    back = attitude_command_to_world_thrust(cmd, yaw, LINEAR)
    np.testing.assert_allclose(back, t, atol=0.5 / LINEAR.k)
    # The onboard frame is the CURRENT heading: the same world vector gives other angles at another yaw.
    other = thrust_vector_to_attitude_command(t, yaw, yaw + 0.5, LINEAR, max_tilt_deg=45.0)
    np.testing.assert_allclose(attitude_command_to_world_thrust(other, yaw + 0.5, LINEAR), t,
                               atol=0.5 / LINEAR.k)


def test_yaw_rate_sign_is_clockwise_positive_and_wraps() -> None:
    t = HOVER_N * E_Z
    ccw = thrust_vector_to_attitude_command(t, 0.3, 0.0, POLY, yaw_rate_gain=2.0)
    assert ccw.yaw_rate_dps == pytest.approx(-math.degrees(0.6))       # CCW wanted → cflib negative
    cw = thrust_vector_to_attitude_command(t, -0.2, 0.1, POLY, yaw_rate_gain=1.0)
    assert cw.yaw_rate_dps == pytest.approx(math.degrees(0.3))
    # Across ±π the short way: from −π+0.1 to π−0.1 is 0.2 rad clockwise.
    wrap = thrust_vector_to_attitude_command(t, math.pi - 0.1, -math.pi + 0.1, POLY, yaw_rate_gain=1.0)
    assert wrap.yaw_rate_dps == pytest.approx(math.degrees(0.2))
    big = thrust_vector_to_attitude_command(t, 3.0, 0.0, POLY, yaw_rate_gain=5.0, max_yaw_rate_dps=45.0)
    assert big.yaw_rate_dps == -45.0 and "yaw rate clamped" in big.reason


def test_thrust_magnitude_goes_through_the_map() -> None:
    cmd = thrust_vector_to_attitude_command([0.0, 0.0, HOVER_N], 0.0, 0.0, POLY)
    assert cmd.thrust == POLY.command_for_thrust(HOVER_N)
    assert cmd.thrust_map_version == POLY.version
    corr = replace(POLY, voltage_correction=True)
    sag = thrust_vector_to_attitude_command([0.0, 0.0, HOVER_N], 0.0, 0.0, corr, battery_voltage=3.3)
    assert sag.thrust == corr.command_for_thrust(HOVER_N, 3.3) > cmd.thrust


# --- clamps and fallbacks --------------------------------------------------------------------------------

@pytest.mark.parametrize("yaw", (0.0, 1.0, -2.5))
def test_tilt_clamp_keeps_direction_and_vertical_component(yaw: float) -> None:
    x_b, y_b = yaw_frame(yaw)
    horizontal = 0.6 * x_b - 0.8 * y_b                 # unit, towards forward-right
    t = HOVER_N * (E_Z + math.tan(math.radians(60.0)) * horizontal)
    cmd = thrust_vector_to_attitude_command(t, yaw, yaw, LINEAR, max_tilt_deg=30.0)
    assert cmd.tilt_clamped and "tilt clamped" in cmd.reason and not cmd.safe_fallback
    assert cmd.roll_deg > 0.0 and cmd.pitch_deg > 0.0
    z_b = body_axis_world(cmd.roll_deg, cmd.pitch_deg, yaw, E_Z)
    assert math.degrees(math.acos(z_b[2])) == pytest.approx(30.0, abs=1e-9)
    h = z_b - z_b[2] * E_Z
    np.testing.assert_allclose(h / np.linalg.norm(h), horizontal, atol=1e-12)
    back = attitude_command_to_world_thrust(cmd, yaw, LINEAR)
    assert back[2] == pytest.approx(HOVER_N, abs=1.0 / LINEAR.k)    # altitude keeps priority
    assert max(abs(cmd.roll_deg), abs(cmd.pitch_deg)) <= 30.0


def test_downward_or_horizontal_thrust_gives_zero_thrust() -> None:
    for t in ([0.1, 0.0, 0.0], [0.0, 0.1, -0.2], [0.0, 0.0, -0.3], [0.0, 0.0, 0.0]):
        cmd = thrust_vector_to_attitude_command(t, 0.0, 0.0, POLY, max_tilt_deg=20.0)
        assert cmd.thrust == 0
        assert max(abs(cmd.roll_deg), abs(cmd.pitch_deg)) <= 20.0
    assert thrust_vector_to_attitude_command([0.1, 0.0, 0.0], 0.0, 0.0, POLY, max_tilt_deg=20.0).tilt_clamped
    zero = thrust_vector_to_attitude_command([0.0, 0.0, 0.0], 0.0, 0.0, POLY)
    assert (zero.roll_deg, zero.pitch_deg, zero.thrust, zero.tilt_clamped) == (0.0, 0.0, 0, False)


@pytest.mark.parametrize("t, desired, current", [
    ([math.nan, 0.0, 0.3], 0.0, 0.0),
    ([0.0, 0.0, math.inf], 0.0, 0.0),
    ([0.0, -math.inf, 0.3], 0.0, 0.0),
    ([0.0, 0.0, 0.3], math.nan, 0.0),
    ([0.0, 0.0, 0.3], 0.0, math.inf),
])
def test_non_finite_input_gives_safe_level_command(t: list, desired: float, current: float) -> None:
    cmd = thrust_vector_to_attitude_command(t, desired, current, POLY, fallback_thrust_n=0.8 * HOVER_N)
    assert cmd.safe_fallback and cmd.reason.startswith("non-finite")
    assert (cmd.roll_deg, cmd.pitch_deg, cmd.yaw_rate_dps) == (0.0, 0.0, 0.0)
    assert cmd.thrust == POLY.command_for_thrust(0.8 * HOVER_N)
    assert all(math.isfinite(v) for v in cmd.cflib_args())
    none = thrust_vector_to_attitude_command(t, desired, current, POLY)
    assert none.safe_fallback and none.thrust == 0
    nan_fallback = thrust_vector_to_attitude_command(t, desired, current, POLY, fallback_thrust_n=math.nan)
    assert nan_fallback.thrust == 0


def test_nan_battery_voltage_only_disables_correction() -> None:
    corr = replace(POLY, voltage_correction=True)
    cmd = thrust_vector_to_attitude_command([0.0, 0.0, HOVER_N], 0.0, 0.0, corr, battery_voltage=math.nan)
    assert not cmd.safe_fallback and cmd.thrust == corr.command_for_thrust(HOVER_N)


def test_bad_limits_raise() -> None:
    t = [0.0, 0.0, HOVER_N]
    with pytest.raises(ValueError, match="max_tilt_deg"):
        thrust_vector_to_attitude_command(t, 0.0, 0.0, POLY, max_tilt_deg=70.0)
    with pytest.raises(ValueError, match="max_tilt_deg"):
        thrust_vector_to_attitude_command(t, 0.0, 0.0, POLY, max_tilt_deg=0.0)
    with pytest.raises(ValueError, match="max_yaw_rate_dps"):
        thrust_vector_to_attitude_command(t, 0.0, 0.0, POLY, max_yaw_rate_dps=1000.0)
    with pytest.raises(ValueError, match="yaw_rate_gain"):
        thrust_vector_to_attitude_command(t, 0.0, 0.0, POLY, yaw_rate_gain=-1.0)
    with pytest.raises(ValueError, match="shape"):
        thrust_vector_to_attitude_command([0.0, HOVER_N], 0.0, 0.0, POLY)
    with pytest.raises(ValueError, match="roll_deg"):
        AttitudeCommand(math.nan, 0.0, 0.0, 0)


# --- handing over to the driver -------------------------------------------------------------------------

def test_limits_match_the_driver() -> None:
    assert CFLIB_MAX_TILT_DEG == messages.MAX_TILT_COMMAND_DEG
    assert CFLIB_MAX_YAW_RATE_DPS == messages.MAX_YAW_RATE_COMMAND_DPS
    assert POLY.command_max == LINEAR.command_max == messages.MAX_THRUST_COMMAND


@pytest.mark.parametrize("m", [POLY, LINEAR])
def test_commands_build_valid_rpyt_setpoints(m: PolynomialThrustMap | LinearThrustMap) -> None:
    rng = np.random.default_rng(7)
    cases = [rng.normal(0.0, 0.5, 3) for _ in range(200)]
    cases += [np.array([1e6, -1e6, 1e6]), np.array([0.0, 0.0, 1e9]), np.array([math.nan, 0.0, 0.0])]
    for t in cases:
        yaw_d, yaw_c = rng.uniform(-10.0, 10.0, 2)
        cmd = thrust_vector_to_attitude_command(t, yaw_d, yaw_c, m, yaw_rate_gain=100.0,
                                                max_tilt_deg=CFLIB_MAX_TILT_DEG,
                                                max_yaw_rate_dps=CFLIB_MAX_YAW_RATE_DPS)
        sp = messages.RpytSetpoint(*cmd.cflib_args())
        assert (sp.roll_deg, sp.pitch_deg, sp.yaw_rate_dps, sp.thrust) == cmd.cflib_args()


def test_control_modules_do_not_import_drivers() -> None:
    for path in ("control/vehicle/thrust_map.py", "control/position/command_conversion.py"):
        tree = ast.parse((REPO_ROOT / path).read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                assert not any(a.name.startswith("groundstation.drivers") for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                assert not (node.module or "").startswith("groundstation.drivers")


# --- the ends of the ranges and what a fit reports --------------------------------------------------

# a map through the origin (c = 0): any positive command gives some thrust, so that a clip moved off
# zero shows (the default map's c < 0 gives 0 N for every command below PWM ≈ 0.7 anyway)
POLY_ORIGIN = PolynomialThrustMap(coefficients=(4.0e-4, 0.14, 0.0))


@pytest.mark.parametrize("m", [POLY_ORIGIN, POLY, LINEAR], ids=["poly-origin", "poly", "linear"])
def test_a_command_at_or_below_zero_gives_zero_thrust(m: PolynomialThrustMap | LinearThrustMap) -> None:
    for command in (0, 0.0, -1, -1e-9, -65535):
        assert m.thrust_for_command(command) == 0.0
        assert m.thrust_for_command(command, 3.5) == 0.0
    assert m.thrust_for_command(m.command_max + 5000) == m.max_thrust_n()  # clipped at the top too


def test_the_smallest_commands_of_a_map_through_the_origin() -> None:
    assert POLY_ORIGIN.thrust_for_command(1) == pytest.approx(grams_to_n(0.14 * 255 / 60000), rel=1e-3)
    assert LINEAR.thrust_for_command(1) == pytest.approx(1 / LINEAR.k, rel=1e-12)
    # a thrust whose command rounds to 0 gives 0, not the smallest non-zero command
    assert POLY_ORIGIN.command_for_thrust(1e-7) == 0 and LINEAR.command_for_thrust(1e-7) == 0
    assert POLY_ORIGIN.command_for_thrust(grams_to_n(0.14 * 255 / 60000)) == 1


def _reported_rms(source: str, unit: str) -> float:
    found = re.search(rf"rms (\S+) {unit}\)", source)
    assert found, source
    return float(found.group(1))


def test_a_fit_reports_the_rms_of_its_own_residual() -> None:
    # 9 commands on a known map, every other thrust 0.5 g too high: the fitted curve cannot follow
    # that, and its residual is the data minus the FITTED map (in grams), not minus the template
    truth = PolynomialThrustMap(coefficients=(4.2e-4, 0.13, -0.05))
    commands = np.linspace(8000, 56000, 9)
    wobble = np.where(np.arange(9) % 2 == 0, 0.5, 0.0)
    thrusts = np.array([truth.thrust_for_command(c) for c in commands]) + grams_to_n(1.0) * wobble
    for mode in ("full", "scale"):
        fitted = fit_polynomial_thrust_map(commands, thrusts, mode=mode)  # type: ignore[arg-type]
        residual_g = 1000.0 * thrusts / GRAVITY - np.array(
            [fitted.grams_for_pwm(c * fitted.pwm_max / fitted.command_max) for c in commands])
        rms = float(np.sqrt(np.mean(residual_g**2)))
        assert 0.05 < rms < 0.5
        assert _reported_rms(fitted.source, "g") == pytest.approx(rms, rel=2e-3)
    # the linear fit's residual is in commands: 4 points off the line k = 120000 by ±300
    thrusts = np.array([0.25, 0.27, 0.30, 0.33])
    commands = 120000.0 * thrusts + np.array([300.0, -300.0, 300.0, -300.0])
    fitted = fit_linear_thrust_map(commands, thrusts)
    rms = float(np.sqrt(np.mean((commands - fitted.k * thrusts) ** 2)))
    assert 250.0 < rms < 350.0
    assert _reported_rms(fitted.source, "commands") == pytest.approx(rms, rel=2e-3)


def test_the_coefficient_properties_name_their_own_coefficient() -> None:
    m = PolynomialThrustMap(coefficients=(4.0e-4, 0.14, -0.05))
    assert (m.a, m.b, m.c) == (4.0e-4, 0.14, -0.05)
