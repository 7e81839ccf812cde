"""The rotor-lag lead (control/position/rotor_lag_lead.py): what it does to a thrust, and that it
does nothing when it is off or after a gap."""

from __future__ import annotations

import math

import pytest

from groundstation.control.position.rotor_lag_lead import LEAD_FILTER_S, RotorLagLead

DT = 0.01
HOVER_N = 0.27


def _run(lead: RotorLagLead, thrusts, t0: float = 0.0) -> list[float]:
    return [lead.step(t0 + k * DT, f) for k, f in enumerate(thrusts)]


def test_a_constant_thrust_passes_unchanged_and_a_step_is_boosted_then_settles():
    lead = RotorLagLead(0.07, DT, max_boost_n=1.0)
    out = _run(lead, [HOVER_N] * 20 + [HOVER_N + 0.03] * 60)
    assert out[19] == pytest.approx(HOVER_N)                       # steady: T_cmd = T
    # the step's first tick: T + (τ_r − τ_f)/τ_f · (1 − e^(−dt/τ_f)) · ΔT, more than the step
    alpha = 1.0 - math.exp(-DT / LEAD_FILTER_S)
    expected = HOVER_N + 0.03 + (0.07 - LEAD_FILTER_S) / LEAD_FILTER_S * (1.0 - alpha) * 0.03
    assert out[20] == pytest.approx(expected, rel=1e-12)
    assert out[20] > HOVER_N + 0.05
    assert out[-1] == pytest.approx(HOVER_N + 0.03, abs=1e-6)      # and back to the SMC's thrust
    assert all(out[k] >= out[k + 1] for k in range(20, 79))         # monotone decay of the boost


def test_the_lead_makes_a_first_order_rotor_reach_the_command_sooner():
    """A 70 ms first-order rotor driven through the lead follows a thrust step much faster than
    its own 70 ms (63 % of the step), in about τ_f: the point of the filter."""
    tau = 0.07

    def time_to_63_percent(rotor_lag_s: float) -> float:
        lead = RotorLagLead(rotor_lag_s, DT, max_boost_n=1.0)
        lead.step(0.0, HOVER_N)                     # at rest at the old thrust
        rotor = HOVER_N
        sub = 10                                    # the rotor integrated at 1 ms, the command held
        for k in range(1, 100):
            cmd = lead.step(k * DT, HOVER_N + 0.03)
            for j in range(sub):
                rotor += (1.0 - math.exp(-DT / sub / tau)) * (cmd - rotor)
                if rotor >= HOVER_N + 0.03 * (1.0 - math.exp(-1.0)):
                    return (k - 1) * DT + (j + 1) * DT / sub
        raise AssertionError("the rotor never got there")

    plain, led = time_to_63_percent(0.0), time_to_63_percent(tau)
    assert plain == pytest.approx(tau, abs=0.002)
    assert led <= LEAD_FILTER_S + 0.01       # about the lead's own pole (35 ms at 100 Hz ticks)


def test_the_boost_is_limited():
    lead = RotorLagLead(0.14, DT, max_boost_n=0.05)
    out = _run(lead, [HOVER_N] * 5 + [0.5] * 5)
    assert out[5] == pytest.approx(0.5 + 0.05)
    out = _run(RotorLagLead(0.14, DT, max_boost_n=0.05), [0.5] * 5 + [HOVER_N] * 5)
    assert out[5] == pytest.approx(HOVER_N - 0.05)


def test_off_is_a_pass_through_and_a_gap_restarts_the_filter():
    off = RotorLagLead(0.0, DT, max_boost_n=1.0)
    assert not off.active
    assert _run(off, [0.1, 0.3, 0.2]) == [0.1, 0.3, 0.2]
    lead = RotorLagLead(0.07, DT, max_boost_n=1.0)
    _run(lead, [0.2] * 10)
    # the next tick comes 0.5 s later (the link was lost): the old 0.2 N is not led against
    assert lead.step(0.09 + 0.5, 0.3) == pytest.approx(0.3)
    lead.reset()
    assert lead.step(1.0, 0.25) == pytest.approx(0.25)


@pytest.mark.parametrize("kwargs, word", [
    ({"rotor_lag_s": -0.01}, "rotor_lag_s"),
    ({"rotor_lag_s": math.nan}, "rotor_lag_s"),
    ({"rotor_lag_s": 0.9}, "not a Crazyflie's"),
    ({"dt": 0.0}, "dt"),
    ({"max_boost_n": -1.0}, "max_boost_n"),
])
def test_bad_settings_are_refused_with_their_name(kwargs, word):
    args = {"rotor_lag_s": 0.07, "dt": DT, "max_boost_n": 0.1, **kwargs}
    with pytest.raises(ValueError, match=word):
        RotorLagLead(**args)
