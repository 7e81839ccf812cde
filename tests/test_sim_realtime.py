"""The service in real time against the simulated back end over loopback sockets.

The back end runs in its own process on 127.0.0.1 (simulated firmwares answering CRTP on UDP, the
simulated Motive streaming NatNet); the station flies through stock cflib ``udp://`` links and the
asyncio NatNet client, exactly as in the lab. Assertions are on what the flight did (states, errors,
rates, the recording), never on the wall clock's speed: a loaded machine may miss deadlines, which
the summary then reports.
"""

from __future__ import annotations

import numpy as np
from rrd_read import log_texts, scalar_series

from groundstation.config import parse_config
from groundstation.realtime_service import run_realtime_sim
from groundstation.rerun_view import RunView


def _config(faults=()):
    return parse_config({
        "mission": {"takeoff_height_m": 0.7, "hover_before_s": 0.5},
        "drones": [{"name": "cf1", "uri": "udp://127.0.0.1:19850", "start": [0.0, 0.0, 0.0],
                    "trajectory": {"kind": "helix", "centre": [0.0, 0.0, 0.7], "radius_m": 0.2,
                                   "frequency_hz": 0.2, "climb_mps": 0.0, "duration_s": 5.0}}],
        "sim": {"duration_s": 40.0, "faults": list(faults)},
        "api": {"command_endpoint": "tcp://127.0.0.1:*", "publish_endpoint": "tcp://127.0.0.1:*"},
    }, "<test>", name="realtime")


def test_one_drone_takeoff_helix_land_over_loopback_sockets(tmp_path):
    cfg = _config()
    rrd = tmp_path / "rt.rrd"
    view = RunView(cfg, "save", rrd)
    try:
        summary = run_realtime_sim(cfg, "realtime", 40.0, observer=view.observe)
    finally:
        view.close()
    assert summary["mode"] == "realtime" and summary["backend"]["error"] is None
    d = summary["drones"]["cf1"]
    assert d["final_state"] == "landed", d
    assert d["failsafes"] == [] and summary["collisions"] == 0
    assert d["rmse_m"] < 0.15
    # NatNet at Motive's 120 Hz reached the pipeline, setpoints went out over cflib
    assert 100.0 <= d["mocap_rate_hz"] <= 125.0
    assert d["setpoints"] > 1500 and d["radio_loss"] < 0.02
    texts = log_texts(rrd)
    assert any("ready → takeoff" in x for x in texts) and any("landing → landed" in x for x in texts)
    z = scalar_series(rrd, "/cf1/plots/position/z")[:, 1]
    assert z.max() > 0.6 and z[-1] < 0.1        # it flew, and it is back on the floor
    assert np.isfinite(z).all()
