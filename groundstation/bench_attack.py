"""``groundstation bench attack``: a real-time simulated flight under hostile input on loopback.

The same one-drone flight (take-off, a helix, landing) is flown twice over loopback sockets (stock
cflib on UDP to the simulated firmware, real NatNet datagrams from the simulated Motive): once
clean, once while a separate process (:mod:`groundstation.attack_peer`) floods the station's NatNet
socket with malformed datagrams and its ZeroMQ API with malformed requests, bounded in count and
time. The flight must be unaffected (tracking RMSE within 10 % of the clean run's, the same final
state, no failsafe) and the bad input counted (the NatNet client's malformed / invalid-pose /
out-of-order counters, the API's error count). Writes JSON with ``{"clean", "attacked", "sent",
"counted", "rmse_ratio", "passed"}``.
"""

from __future__ import annotations

import datetime
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

from groundstation.config import parse_config

RMSE_TOLERANCE = 0.10


def attack_config(helix_s: float = 15.0):
    return parse_config({
        "mission": {"takeoff_height_m": 0.7, "hover_before_s": 0.5},
        "drones": [{"name": "cf1", "uri": "sim://cf1", "start": [0.0, 0.0, 0.0],
                    "trajectory": {"kind": "helix", "centre": [0.0, 0.0, 0.7], "radius_m": 0.3,
                                   "frequency_hz": 0.2, "climb_mps": 0.0, "duration_s": helix_s}}],
        "sim": {"duration_s": helix_s + 20.0, "seed": 3},
        "api": {"command_endpoint": "tcp://127.0.0.1:*", "publish_endpoint": "tcp://127.0.0.1:*"},
        "outputs": {"rerun": "none"},
    }, "<bench attack>", name="bench-attack")


def _flight_facts(summary: dict) -> dict:
    d = summary["drones"]["cf1"]
    return {"rmse_m": d["rmse_m"], "max_error_m": d["max_error_m"], "final_state": d["final_state"],
            "failsafes": d["failsafes"], "deadline_misses": d["deadline_misses"],
            "tick_p99_ms": d["tick_p99_ms"], "mocap_rate_hz": d["mocap_rate_hz"],
            "backend_max_lag_ms": summary.get("backend", {}).get("max_lag_ms")}


def fly(helix_s: float, attack_s: float | None, natnet_rate: float = 1000.0, api_rate: float = 200.0
        ) -> tuple[dict, dict, dict]:
    """One real-time flight; with ``attack_s``, the hostile peer runs that long from 1 s after the
    station's loop starts. Returns (summary, what the peer sent, what the station counted)."""
    from groundstation.realtime_service import run_realtime_sim

    cfg = attack_config(helix_s)
    holder: dict = {}
    peer = None
    if attack_s is not None:
        # started now, so that its interpreter's start-up is over before the flight
        peer = subprocess.Popen(
            [sys.executable, "-m", "groundstation.attack_peer", "--wait-stdin", "--seconds", str(attack_s),
             "--natnet-rate", str(natnet_rate), "--api-rate", str(api_rate)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def arm(station) -> None:
        holder["station"] = station

        def wait_then_attack() -> None:
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline:
                mocap, api = station.mocap, station.api
                if mocap is not None and api is not None and mocap.local_address is not None \
                        and any(p.pose is not None for p in station.pipelines):
                    host, port = mocap.local_address
                    host = "127.0.0.1" if host in ("0.0.0.0", "") else host   # bound to any: loopback
                    time.sleep(1.0)
                    peer.stdin.write(f"{host}:{port} {api.command_endpoint}\n")
                    peer.stdin.flush()
                    return
                time.sleep(0.05)

        if peer is not None:
            threading.Thread(target=wait_then_attack, daemon=True).start()

    try:
        summary = run_realtime_sim(cfg, "bench-attack", cfg.sim.duration_s, station_hook=arm)
    finally:
        sent: dict = {}
        if peer is not None:
            try:
                out, _ = peer.communicate(timeout=attack_s + 30.0)
                sent = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
            except (subprocess.TimeoutExpired, ValueError):
                peer.kill()
    station = holder["station"]
    m, api = station.mocap, station.api
    counted = {"natnet_malformed": m.malformed, "natnet_invalid_poses": m.invalid_poses,
               "natnet_out_of_order": m.out_of_order, "natnet_version_mismatch": m.version_mismatch,
               "natnet_frames": m.frames,
               "api_requests": api.requests if api else 0, "api_errors": api.errors if api else 0}
    return summary, sent, counted


def run_bench_attack(json_path: str | None = None, seconds: float = 15.0) -> int:
    print(f"bench attack: a clean {seconds:.0f} s helix over loopback ...")
    clean, _, clean_counted = fly(seconds, None)
    print(f"bench attack: the same flight while a peer floods NatNet and the API for {seconds:.0f} s ...")
    attacked, sent, counted = fly(seconds, seconds)
    out = judge(_flight_facts(clean), _flight_facts(attacked), sent, counted)
    out["clean_counted"] = clean_counted
    out["date"] = datetime.date.today().isoformat()
    for label, f in (("clean:   ", out["clean"]), ("attacked:", out["attacked"])):
        print(f"  {label} RMSE {f['rmse_m'] * 100:.2f} cm, final {f['final_state']}, failsafes "
              f"{f['failsafes']}, tick p99 {f['tick_p99_ms']:.2f} ms, deadline misses {f['deadline_misses']}")
    print(f"  RMSE ratio {out['rmse_ratio']:.3f} (at most {1 + RMSE_TOLERANCE:.2f})")
    print(f"  sent: {sent}")
    print(f"  counted: {counted}")
    print("PASS" if out["passed"] else f"FAIL: {'; '.join(out['why'])}")
    if json_path:
        Path(json_path).write_text(json.dumps(out, indent=2))
        print(f"wrote {json_path}")
    return 0 if out["passed"] else 1


def judge(clean: dict, attacked: dict, sent: dict, counted: dict) -> dict:
    """Did the attack leave the flight as it was, and was the bad input counted? (pure, tested)"""
    ratio = attacked["rmse_m"] / clean["rmse_m"] if clean["rmse_m"] > 0 else float("inf")
    why = []
    if ratio > 1.0 + RMSE_TOLERANCE:
        why.append(f"RMSE {ratio:.3f}x the clean run's (more than {1 + RMSE_TOLERANCE:.2f}x)")
    if attacked["final_state"] != clean["final_state"]:
        why.append(f"final state {attacked['final_state']} (clean: {clean['final_state']})")
    if attacked["failsafes"]:
        why.append(f"failsafes {attacked['failsafes']}")
    bad_natnet = sum(counted[k] for k in ("natnet_malformed", "natnet_invalid_poses", "natnet_out_of_order"))
    if sent.get("natnet", 0) and bad_natnet == 0:
        why.append("no malformed NatNet datagram was counted")
    if sent.get("api", 0) and counted["api_errors"] == 0:
        why.append("no bad API request was counted")
    if not sent:
        why.append("the peer reported nothing sent")
    return {"clean": clean, "attacked": attacked, "sent": sent, "counted": counted,
            "rmse_ratio": round(ratio, 4), "passed": not why, "why": why}
