"""The bench's control scenarios, short versions: they must hold in lockstep (deterministic)."""

import math

import pytest

from groundstation.bench.bench_control import (
    run_cascade,
    run_ground_loop,
    step_metrics,
)
from groundstation.control.vehicle.params import CRAZYFLIE_2_0_SIMULATED
from groundstation.drivers.crazyradio.sim.thrust_calibration import hover_calibrated_map
from groundstation.planning.reference.reference_trajectories import Hover

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("heading", [-150.0, 90.0])
def test_ground_smc_through_rpyt_and_firmware_pid_hovers_at_any_heading(heading):
    # The onboard yaw estimate starts at 0 whatever the heading: the command conversion must use
    # the mocap heading, or x and y drift away as in the thesis's flights.
    result, trace = run_ground_loop(heading, duration=7.0, settle_s=4.0)
    assert not result.diverged
    assert math.sqrt(sum(v * v for v in result.rmse_m)) < 0.02
    assert trace[-1][3] == pytest.approx(0.3, abs=0.02)


def test_hover_calibration_finds_the_command_that_carries_the_weight():
    lin = hover_calibrated_map(CRAZYFLIE_2_0_SIMULATED, True, 3.8)
    poly = hover_calibrated_map(CRAZYFLIE_2_0_SIMULATED, False, 3.8)
    w = CRAZYFLIE_2_0_SIMULATED.weight
    assert 20000 < lin.command_for_thrust(w) < 40000
    assert 20000 < poly.command_for_thrust(w) < 45000
    assert "fit" in lin.version and "fit" in poly.version


def test_cascade_smc_holds_a_constant_reference_with_a_full_battery():
    """run_cascade's default attitude gains (AttitudeSmcGains.simulated_rotors) on the 70 ms rotors:
    measured max error 0.097, 0.097, 0.059 m (the old 20x rotors with Table 3.1: 0.11 m); with
    the thesis's Table 3.1 attitude gains on these rotors 0.57 m (they lose attitude)."""
    r = run_cascade(Hover((0.2, 0.2, 0.5)), duration=4.0, battery_voltage=4.2)
    assert not r.diverged and max(r.max_error_m) < 0.2


def test_step_metrics_on_a_known_response():
    def z(t: float) -> float:
        if t < 1.0:
            return 0.3
        if t < 2.0:
            return 0.3 + 0.33 * (t - 1.0)  # reaches 0.63: 10 % overshoot of the 0.3 m step
        return 0.63 if t < 3.0 else 0.6

    trace = [(k / 100, 0.0, 0.0, z(k / 100)) for k in range(600)]
    m = step_metrics(trace, 1.0, 0.3, 0.6)
    assert m["overshoot_pct"] == pytest.approx(10.0, abs=0.1)
    assert m["rise_time_s"] == pytest.approx(0.27 / 0.33 - 0.03 / 0.33, abs=0.011)
    assert m["sse_m"] == pytest.approx(0.0, abs=1e-9)
