"""A link that flaps for hours does not grow the station's memory (realtime_service ``_LinkLog``:
the sibling of issue 21's soak growth): the counts cover the run, the kept times the latest."""

from __future__ import annotations

from groundstation.drivers.crazyradio.messages import LinkEvent
from groundstation.station.realtime_service import _LinkLog


def test_the_link_log_keeps_counts_of_everything_and_times_of_the_latest():
    log = _LinkLog("cf1")
    n = 3000
    for k in range(n):
        log.event(k * 0.5, LinkEvent("udp://x", k * 0.5, "link_lost", "silence"))
        log.event(k * 0.5 + 0.1, LinkEvent("udp://x", k * 0.5 + 0.1, "reconnected", "back"), 40.0)
    d = log.to_dict()
    assert d["losses"] == n and d["reconnects"] == n
    assert len(d["lost_at"]) == len(d["reconnected_at"]) == len(d["reconnect_ms"]) == 1000
    assert d["lost_at"][-1] == (n - 1) * 0.5          # the latest are the ones kept
