"""Each Crazyradio's budget, warnings and report (groundstation/station/radio_budget.py)."""

from __future__ import annotations

import pytest

from groundstation.config.station_config import parse_config
from groundstation.station.radio_budget import budget_warnings, measured_radio, radio_budgets


def _fleet(n: int, per_radio: int, protocol: str = "inline", uri: str = "udp") -> dict:
    drones = []
    for k in range(n):
        start = [-1.5 + 0.6 * (k % 6), -1.5 + 0.6 * (k // 6), 0.0]
        d = {"name": f"cf{k + 1}", "start": start, "trajectory": {"kind": "hover", "duration_s": 1.0}}
        if uri == "udp":
            d |= {"uri": f"udp://127.0.0.1:{19850 + k}", "radio": k // per_radio}
        else:
            d |= {"uri": f"radio://{k // per_radio}/80/2M/E7E7E7E7{k:02X}"}
        drones.append(d)
    return {"radio": {"protocol": protocol}, "drones": drones}


def test_ten_drones_on_three_inline_radios_fit_and_report_each_radio():
    """The issue's 10 drones on 3 simulated radios: 4 + 4 + 2 drones × 160 pk/s of 1370 each."""
    cfg = parse_config(_fleet(10, 4), "<t>")
    budgets = radio_budgets(cfg)
    assert [b.label for b in budgets] == ["radio 0", "radio 1", "radio 2"]
    assert [len(b.drones) for b in budgets] == [4, 4, 2]
    first = budgets[0].to_dict()
    assert first["demand_pps"] == 640.0 and first["capacity_pps"] == 1370.0
    assert first["utilisation"] == pytest.approx(640 / 1370, abs=1e-3) and first["status"] == "ok"
    assert first["setpoint_hz"] == {"cf1": 100.0, "cf2": 100.0, "cf3": 100.0, "cf4": 100.0}
    assert budget_warnings(cfg) == []


def test_a_crowded_radio_is_warned_with_the_numbers():
    """Seven drones on one inline radio: 1120 of 1370 pk/s, 82 %: flown, but warned."""
    cfg = parse_config(_fleet(7, 7), "<t>")
    (budget,) = radio_budgets(cfg)
    assert budget.status == "crowded"
    (line,) = budget_warnings(cfg)
    assert "radio 0: 7 drones × 160 pk/s = 1120 pk/s of its 1370 pk/s" in line and "82 %" in line


def test_inline_figures_for_a_real_radio_are_warned_about_cflib():
    """cflib 0.1.34 speaks the legacy protocol: inline figures for radio:// links are a warning."""
    cfg = parse_config(_fleet(2, 2, uri="radio"), "<t>")
    (line,) = budget_warnings(cfg)
    assert "radio 0" in line and "legacy protocol" in line and "capacity_pps" in line


def test_what_the_links_measured_is_the_worst_drone_of_the_radio():
    class H:
        def __init__(self, loss, latency, answered=5):
            self.packet_loss, self.latency_ms, self.pings_answered = loss, latency, answered

    got = measured_radio([H(0.01, 4.0), H(0.2, 9.0), H(0.5, 99.0, answered=0)], [None, 150.0, 160.0])
    assert got.loss == 0.5 and got.latency_ms == 9.0 and got.packets_per_s == 310.0
    nothing = measured_radio([], [None])
    assert (nothing.loss, nothing.latency_ms, nothing.packets_per_s) == (None, None, None)


def test_the_checks_radio_row_gives_the_budget_the_measurements_and_the_simulated_counters():
    from groundstation.cli.preflight_check import radio_load_judgment
    from groundstation.station.radio_budget import MeasuredRadio

    (budget, *_) = radio_budgets(parse_config(_fleet(10, 4), "<t>"))
    sim = {"busy": 0.66, "transactions_per_s": 905.0, "uplink_loss": 0.0, "downlink_loss": 0.012,
           "uplink_wait": {"mean_ms": 1.4},
           "drones": {"cf1": {"setpoint_hz": 99.0}, "cf2": {"setpoint_hz": 97.0}}}
    row = radio_load_judgment(budget, MeasuredRadio(0.02, 6.5, None), sim).row(budget.label, "radio load")
    assert row.go and row.subject == "radio 0"
    assert "4 drones × 160 pk/s = 640 pk/s of its 1370 pk/s" in row.value
    assert "loss 2.0 %" in row.value and "ping 6.5 ms" in row.value and "(worst drone)" in row.value
    assert "busy 66 %" in row.value and "downlink loss 1.2 %" in row.value and "setpoints 97 Hz" in row.value
    # a report of another shape is said, never a traceback
    odd = radio_load_judgment(budget, MeasuredRadio(None, None, None), {"busy": "?"})
    assert "could not be read" in odd.value
