"""``groundstation serve-sim``: simulated Crazyflies on UDP, for cflib, cfclient or your own script.

Runs until Ctrl-C (or ``--duration``), printing the URIs first and a status line per drone every
``--status-period`` seconds: position, battery, supervisor state, link counters.
"""

from __future__ import annotations

import signal
import sys
import threading
import time

from groundstation.drivers.crazyradio.sim.firmware import SimFirmwareConfig
from groundstation.drivers.crazyradio.sim.onboard_estimator import ESTIMATOR_KALMAN
from groundstation.drivers.crazyradio.sim.server import LinkFaults, SimServer, build_simulation
from groundstation.drivers.optitrack_natnet.sim.motive import MotiveBody, MotiveConfig, SimulatedMotive


def world_pose_source(server: SimServer):
    """The simulated drones as Motive rigid bodies ``cf1..cfN`` (ids 1..N), read consistently."""
    world = server.world

    def poses() -> list[MotiveBody]:
        with server.lock:
            positions, quaternions = world.poses()
        return [MotiveBody(i + 1, f"cf{i + 1}", tuple(positions[i]), tuple(quaternions[i]))
                for i in range(world.n)]
    return poses


def run_serve_sim(drones: int, base_port: int, seed: int, raw_pwm: bool, kalman: bool, loss: float,
                  latency_ms: float, duration: float | None, status_period: float,
                  natnet: bool = True, natnet_version: str = "4.1", natnet_multicast: str | None = None,
                  natnet_rate: float = 120.0, natnet_port: int = 1510, up_axis: str = "y") -> int:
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
    motive = None
    if natnet:
        config = MotiveConfig(natnet_version=natnet_version, rate_hz=natnet_rate, up_axis=up_axis,
                              command_port=natnet_port, multicast=natnet_multicast is not None,
                              multicast_group=natnet_multicast or "239.255.42.99", seed=seed)
        try:
            motive = SimulatedMotive(world_pose_source(server), config)
        except ValueError:
            server.close()
            raise
    server.start()
    if motive is not None:
        motive.start()
    print(f"serve-sim: {drones} simulated Crazyflie 2.0 "
          f"({'raw PWM duty' if raw_pwm else 'battery-compensated thrust'}, "
          f"{'Kalman' if kalman else 'complementary'} estimator), seed {seed}")
    for uri in server.uris:
        print(f"  {uri}")
    if motive is not None:
        mode = (f"multicast {motive.config.multicast_group}:{motive.data_port}"
                if motive.config.multicast else "unicast")
        print(f"  NatNet {motive.version} on {motive.config.host}:{motive.command_port} ({mode}, "
              f"{motive.config.rate_hz:g} Hz, {motive.config.up_axis.upper()}-up), rigid bodies "
              + ", ".join(f"cf{i + 1}" for i in range(drones)))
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
        if motive is not None:
            motive.stop()
        server.stop()
    print(f"serve-sim: stopped after {world.time:.1f} s of simulated time "
          f"(wall {time.monotonic() - t0:.1f} s, skipped {server.pacer.stats.skipped_s:.2f} s)")
    return 0
