"""``groundstation serve-sim``: simulated Crazyflies on UDP, for cflib, cfclient or your own script.

Runs until Ctrl-C (or ``--duration``), printing the URIs first and a status line per drone every
``--status-period`` seconds: position, battery, supervisor state, link counters.
"""

from __future__ import annotations

import signal
import sys
import threading
import time

from drivers.crazyradio.sim_firmware import ESTIMATOR_KALMAN, SimFirmwareConfig
from drivers.crazyradio.sim_server import LinkFaults, SimServer, build_simulation


def run_serve_sim(drones: int, base_port: int, seed: int, raw_pwm: bool, kalman: bool, loss: float,
                  latency_ms: float, duration: float | None, status_period: float) -> int:
    firmware = SimFirmwareConfig(battery_compensated=not raw_pwm,
                                 estimator=ESTIMATOR_KALMAN if kalman else 1)
    world, firmwares = build_simulation(drones, firmware=firmware, seed=seed)
    server = SimServer(world, firmwares, base_port=base_port, seed=seed)
    for i in range(drones):
        server.set_faults(i, LinkFaults(loss=loss, extra_latency_s=latency_ms / 1000.0))
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    server.start()
    print(f"serve-sim: {drones} simulated Crazyflie 2.0 "
          f"({'raw PWM duty' if raw_pwm else 'battery-compensated thrust'}, "
          f"{'Kalman' if kalman else 'complementary'} estimator), seed {seed}")
    for uri in server.uris:
        print(f"  {uri}")
    print("  Ctrl-C to stop.", flush=True)
    t0 = time.monotonic()
    next_status = t0 + status_period
    try:
        while not stop.is_set():
            if duration is not None and time.monotonic() - t0 >= duration:
                break
            if server.error is not None:
                print(f"serve-sim: error: the simulator stopped: {server.error}", file=sys.stderr)
                return 1
            stop.wait(0.1)
            if time.monotonic() >= next_status:
                next_status += status_period
                print(f"t = {world.time:7.1f} s")
                for i, fw in enumerate(firmwares):
                    s = world.state(i)
                    c = server.counters(i)
                    print(f"  cf{i + 1} {server.uris[i]}: z = {s.position[2]:5.2f} m  "
                          f"vbat = {fw.battery.voltage:4.2f} V  {fw.supervisor.state.value:<16} "
                          f"rx {c.received} tx {c.sent} dropped {c.dropped_in + c.dropped_out}",
                          flush=True)
    finally:
        server.stop()
    print(f"serve-sim: stopped after {world.time:.1f} s of simulated time "
          f"(wall {time.monotonic() - t0:.1f} s, skipped {server.pacer.stats.skipped_s:.2f} s)")
    return 0
