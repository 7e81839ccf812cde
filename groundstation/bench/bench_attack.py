"""``groundstation bench attack``: a real-time simulated flight under hostile input on loopback.

The same one-drone flight (take-off, a helix, landing) is flown twice over loopback sockets (stock
cflib on UDP to the simulated firmware, real NatNet datagrams from the simulated Motive): once
clean, once while a separate process (:mod:`groundstation.bench.attack_peer`) floods the station's NatNet
socket with malformed datagrams and its ZeroMQ API with malformed requests, bounded in count and
time, and sends a burst of well-formed frames with 200 000 forged rigid-body ids (200 frames of 1000
new ids, numbered as Motive's next frame) and unsolicited model definitions. The flight must be
unaffected (tracking RMSE within 10 % of the clean run's, the same final state, no failsafe), the
bad input counted (the NatNet client's malformed / invalid-pose / out-of-order / foreign counters, the forged
ids it gave no state, the API's error count), the client's per-body state bounded, and the
station's memory flat: its resident set at most ``MEMORY_FLAT_MB`` larger at the end of the flight
than when the attack began. It also times a normal one-body frame through the client after each
flight (decode and dispatch, median). Writes JSON with ``{"clean", "attacked", "sent", "counted",
"memory", "frame_cost", "rmse_ratio", "passed"}``.
"""

from __future__ import annotations

import datetime
import json
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

from groundstation.config.station_config import parse_config

RMSE_TOLERANCE = 0.10
RMSE_FLOOR_M = 0.003
"""The attacked flight's RMSE may exceed the clean one's by RMSE_TOLERANCE of it or by this [m],
whichever is more. The relative bound was set on a helix tracked at 9 cm (the defects the attack
found then cost 1.25x and 2.02x: +2 cm and +9 cm); with the model input reference the helix
tracks at 0.5-0.7 cm, where real-time jitter alone moves it by a millimetre (10-20 %), and a 3 mm
floor still catches anything the attack broke before."""
MEMORY_FLAT_MB = 5.0
"""The station's resident set may grow at most this much from the attack's start to the flight's end
(the forged ids' state alone was 200 MB before the client bounded it)."""
FRAME_COST_SAMPLES = 300


def rss_mb() -> float | None:
    """This process's resident set [MB] (Linux ``/proc/self/status`` VmRSS), None elsewhere."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


class MemoryWatch:
    """The station's RSS when the attack starts (``mark``), its highest after, and at the end."""

    def __init__(self, period_s: float = 0.25) -> None:
        self.period_s = period_s
        self.before: float | None = None
        self.max: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def mark(self) -> None:
        self.before = self.max = rss_mb()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            now = rss_mb()
            if now is not None and (self.max is None or now > self.max):
                self.max = now

    def result(self) -> dict:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
        after = rss_mb()
        growth = None if self.before is None or after is None else after - self.before
        return {"before_mb": _r(self.before), "max_mb": _r(self.max), "after_mb": _r(after),
                "growth_mb": _r(growth)}


def _r(v: float | None, digits: int = 2) -> float | None:
    return None if v is None else round(v, digits)


def _mb(v: float | None) -> str:
    return "? MB (no /proc)" if v is None else f"{v:+.2f} MB"


def normal_frame_cost(client, samples: int = FRAME_COST_SAMPLES) -> dict:
    """Median and p99 time [µs] of one normal frame (the flown body alone, as Motive sends it) through
    the client's datagram handler: decode, checks, state, dispatch (to a no-op callback). Run after
    the flight, on the client as the flight left it."""
    from groundstation.drivers.optitrack_natnet.natnet_codec import encode_frame
    from groundstation.drivers.optitrack_natnet.natnet_types import FrameOfData, RigidBody

    ids = {name: body_id for body_id, name in client.body_names.items()}
    body = RigidBody(ids.get("cf1", 1), (0.0, 0.7, 0.0), (0.0, 0.0, 0.0, 1.0), 0.0002, 1)
    first = (client._last_frame_number or 0) + 1
    frames = [encode_frame(FrameOfData(frame_number=first + k, rigid_bodies=(body,), timestamp=0.0,
                                       camera_mid_exposure_ticks=0, camera_data_received_ticks=0,
                                       transmit_ticks=0, precision_timestamp_secs=0,
                                       precision_timestamp_fraction=0, params=0), client.version)
              for k in range(samples)]
    client.on_pose = lambda pose: None      # the flight is over: nothing downstream
    client.on_datagram = None
    source = (client.config.server, client.config.command_port)
    times = []
    for data in frames:
        t = time.perf_counter()
        client._datagram(data, source, "command")
        times.append((time.perf_counter() - t) * 1e6)
    times.sort()
    return {"median_us": round(statistics.median(times), 1),
            "p99_us": round(times[int(0.99 * (len(times) - 1))], 1),
            "bodies_with_state": len(client.health().bodies)}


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


def fly(helix_s: float, attack_s: float | None, natnet_rate: float = 1000.0, api_rate: float = 200.0,
        burst_frames: int = 200, burst_ids: int = 1000, modeldefs: int = 5) -> tuple[dict, dict, dict]:
    """One real-time flight; with ``attack_s``, the hostile peer runs that long from 1 s after the
    station's loop starts (its forged-id burst from 2 s into the attack, with ``modeldefs``
    unsolicited MODELDEFs; ``burst_frames`` and ``modeldefs`` 0: none).
    Returns (summary, what the peer sent, what the station counted); ``counted["memory"]`` is the
    station's RSS from that moment (the same moment in a clean flight) to the flight's end, and
    ``counted["frame_cost"]`` a normal frame's cost through the client after the flight."""
    from groundstation.station.sim_backend import run_realtime_sim

    cfg = attack_config(helix_s)
    holder: dict = {}
    memory = MemoryWatch()
    peer = None
    if attack_s is not None:
        # started now, so that its interpreter's start-up (and encoding the burst) is over before
        # the flight
        peer = subprocess.Popen(
            [sys.executable, "-m", "groundstation.bench.attack_peer", "--wait-stdin", "--seconds",
            str(attack_s),
             "--natnet-rate", str(natnet_rate), "--api-rate", str(api_rate),
             "--burst-frames", str(burst_frames), "--burst-ids", str(burst_ids),
             "--modeldefs", str(modeldefs), "--burst-after", str(min(2.0, attack_s / 3))],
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
                    memory.mark()
                    holder["attack_start_t"] = round(time.monotonic() - station._t0, 3)
                    if peer is not None:
                        peer.stdin.write(f"{host}:{port} {api.command_endpoint} "
                                         f"127.0.0.1:{station.natnet_port}\n")
                        peer.stdin.flush()
                    return
                time.sleep(0.05)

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
    mem = memory.result()
    station = holder["station"]
    m, api = station.mocap, station.api
    counted = {"natnet_malformed": m.malformed, "natnet_invalid_poses": m.invalid_poses,
               "natnet_out_of_order": m.out_of_order, "natnet_version_mismatch": m.version_mismatch,
               "natnet_frames": m.frames,
               "natnet_ignored_bodies": getattr(m, "ignored_bodies", 0),
               "natnet_table_full": getattr(m, "table_full", 0),
               "natnet_evicted_bodies": getattr(m, "evicted_bodies", 0),
               "natnet_foreign_datagrams": getattr(m, "foreign_datagrams", 0),
               "natnet_unsolicited_modeldefs": getattr(m, "unsolicited_modeldefs", 0),
               "natnet_bodies_with_state": len(m.health().bodies),
               "natnet_max_bodies": getattr(m.config, "max_bodies", None),
               "natnet_bodies_named": len(m.body_names),
               "api_requests": api.requests if api else 0, "api_errors": api.errors if api else 0}
    counted["memory"] = mem
    # when the peer was told to start, on the flight's clock [s]: the burst's times in ``sent`` are from it
    counted["attack_start_t"] = holder.get("attack_start_t")
    counted["frame_cost"] = normal_frame_cost(m)
    return summary, sent, counted


def run_bench_attack(json_path: str | None = None, seconds: float = 15.0) -> int:
    print(f"bench attack: a clean {seconds:.0f} s helix over loopback ...")
    clean, _, clean_counted = fly(seconds, None)
    print(f"bench attack: the same flight while a peer floods NatNet and the API for {seconds:.0f} s, "
          "with a burst of forged rigid-body ids ...")
    attacked, sent, counted = fly(seconds, seconds)
    memory = {"clean": clean_counted.pop("memory"), "attacked": counted.pop("memory")}
    frame_cost = {"clean": clean_counted.pop("frame_cost"), "attacked": counted.pop("frame_cost")}
    out = judge(_flight_facts(clean), _flight_facts(attacked), sent, counted, memory)
    out["frame_cost"] = frame_cost
    out["clean_counted"] = clean_counted
    out["date"] = datetime.date.today().isoformat()
    try:
        with open("/proc/loadavg") as f:
            out["loadavg"] = f.read().split()[:3]
    except OSError:
        out["loadavg"] = ["?"]
    for label, f in (("clean:   ", out["clean"]), ("attacked:", out["attacked"])):
        rmse = "?" if f["rmse_m"] is None else f"{f['rmse_m'] * 100:.2f}"
        print(f"  {label} RMSE {rmse} cm, final {f['final_state']}, failsafes {f['failsafes']}, tick p99 "
              f"{f['tick_p99_ms']} ms, deadline misses {f['deadline_misses']}, back end lag max "
              f"{f['backend_max_lag_ms']} ms")
    ratio = "?" if out["rmse_ratio"] is None else f"{out['rmse_ratio']:.3f}"
    print(f"  RMSE ratio {ratio} (at most {1 + RMSE_TOLERANCE:.2f}, or {RMSE_FLOOR_M * 1000:g} mm above the "
          "clean run's)")
    for label in ("clean", "attacked"):
        mem, cost = memory[label], frame_cost[label]
        print(f"  {label + ':':<9} station RSS {mem['before_mb']} MB at the attack's start, max "
              f"{mem['max_mb']}, {mem['after_mb']} at the end ({_mb(mem['growth_mb'])}); a normal frame "
              f"after the flight {cost['median_us']:.1f} us median ({cost['p99_us']:.1f} p99), "
              f"{cost['bodies_with_state']} bodies with state")
    print(f"  memory growth {_mb(memory['attacked']['growth_mb'])} (at most {MEMORY_FLAT_MB:g} MB)")
    print(f"  sent: {sent}")
    print(f"  counted: {counted}")
    print(f"  load average {' '.join(out['loadavg'])}")
    print("PASS" if out["passed"] else f"FAIL: {'; '.join(out['why'])}")
    if json_path:
        Path(json_path).write_text(json.dumps(out, indent=2))
        print(f"wrote {json_path}")
    return 0 if out["passed"] else 1


def attacked_rmse_within(clean_m: float, attacked_m: float) -> bool:
    """The attacked flight tracked as the clean one did (:data:`RMSE_FLOOR_M`)."""
    return attacked_m <= clean_m + max(RMSE_TOLERANCE * clean_m, RMSE_FLOOR_M)


def judge(clean: dict, attacked: dict, sent: dict, counted: dict, memory: dict | None = None) -> dict:
    """Did the attack leave the flight as it was, the station's memory flat and its per-body state
    bounded, and was the bad input counted? (pure, tested)"""
    why = []
    if clean["rmse_m"] is None or attacked["rmse_m"] is None:
        # no mission phase (a failsafe before it, or a back end that fell behind): nothing to compare
        ratio = None
        which = " and ".join(k for k, f in (("clean", clean), ("attacked", attacked)) if f["rmse_m"] is None)
        why.append(f"no tracking error measured in the {which} flight (it never flew its mission; "
                   f"final state {clean['final_state']} clean, {attacked['final_state']} attacked)")
    else:
        ratio = attacked["rmse_m"] / clean["rmse_m"] if clean["rmse_m"] > 0 else float("inf")
        if not attacked_rmse_within(clean["rmse_m"], attacked["rmse_m"]):
            why.append(f"RMSE {ratio:.3f}x the clean run's ({attacked['rmse_m']:.4f} m against "
                       f"{clean['rmse_m']:.4f} m: more than {1 + RMSE_TOLERANCE:.2f}x and more than "
                       f"{RMSE_FLOOR_M * 1000:g} mm above it)")
    if attacked["final_state"] != clean["final_state"]:
        why.append(f"final state {attacked['final_state']} (clean: {clean['final_state']})")
    if attacked["failsafes"]:
        why.append(f"failsafes {attacked['failsafes']}")
    bad_natnet = sum(counted.get(k, 0) for k in ("natnet_malformed", "natnet_invalid_poses",
                                                  "natnet_out_of_order", "natnet_foreign_datagrams"))
    if sent.get("natnet", 0) and bad_natnet == 0:
        why.append("no malformed NatNet datagram was counted")
    if sent.get("api", 0) and counted["api_errors"] == 0:
        why.append("no bad API request was counted")
    if not sent:
        why.append("the peer reported nothing sent")
    if sent.get("burst_frames", 0):
        forged_seen = (counted.get("natnet_ignored_bodies", 0) + counted.get("natnet_table_full", 0)
                       + max(0, counted.get("natnet_bodies_with_state", 0) - 1))
        if forged_seen == 0:
            why.append("no forged rigid-body id reached the client (the burst's frames were not taken)")
        cap = counted.get("natnet_max_bodies")
        held = counted.get("natnet_bodies_with_state", 0)
        if cap is None or held > cap:
            why.append(f"{held} rigid bodies have state in the client (the bound: {cap})")
        growth = (memory or {}).get("attacked", {}).get("growth_mb")
        if growth is not None and growth > MEMORY_FLAT_MB:
            why.append(f"the station's memory grew {growth:.1f} MB during the attack (at most "
                       f"{MEMORY_FLAT_MB:g} MB)")
    return {"clean": clean, "attacked": attacked, "sent": sent, "counted": counted, "memory": memory,
            "rmse_ratio": None if ratio is None else round(ratio, 4), "passed": not why, "why": why}
