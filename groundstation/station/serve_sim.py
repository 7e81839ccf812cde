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
from groundstation.drivers.optitrack_natnet.sim.motive import MotiveBodies, MotiveConfig, SimulatedMotive


def world_pose_source(server: SimServer):
    """The simulated drones as Motive rigid bodies ``cf1..cfN`` (ids 1..N), read consistently
    without waiting for the world."""
    n = server.world.n
    ids = tuple(range(1, n + 1))
    names = tuple(f"cf{i + 1}" for i in range(n))

    def poses() -> MotiveBodies:
        # the server's snapshot after its latest step: the world's lock is held while it steps
        snap = server.pose_snapshot()
        return MotiveBodies(ids, names, snap.positions, snap.quaternions)
    return poses


def run_serve_sim(drones: int, base_port: int, seed: int, raw_pwm: bool, kalman: bool, loss: float,
                  latency_ms: float, duration: float | None, status_period: float,
                  natnet: bool = True, natnet_version: str = "4.1", natnet_multicast: str | None = None,
                  natnet_rate: float = 120.0, natnet_port: int = 1510, up_axis: str = "y",
                  radios: int | None = None, radio_protocol: str = "legacy") -> int:
    """``radios``: the drones share that many simulated Crazyradios (drone k on radio k mod R, each
    of ``radio_protocol``'s capacity: drivers/crazyradio/radio_capacity.py); None: ideal links."""
    firmware = SimFirmwareConfig(battery_compensated=not raw_pwm,
                                 estimator=ESTIMATOR_KALMAN if kalman else 1)
    if radios is not None and not 1 <= radios <= drones:
        print(f"serve-sim: error: --radios must be within 1..{drones} (the drones), got {radios}",
              file=sys.stderr)
        return 2
    world, firmwares = build_simulation(drones, firmware=firmware, seed=seed)
    on_radio = None if radios is None else [k % radios for k in range(drones)]
    profiles = None if radios is None else dict.fromkeys(range(radios), radio_protocol)
    server = SimServer(world, firmwares, base_port=base_port, seed=seed, radios=on_radio,
                       radio_profiles=profiles)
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
    for i, uri in enumerate(server.uris):
        shared = "" if on_radio is None else f"  (simulated {radio_protocol} radio {on_radio[i]})"
        print(f"  {uri}{shared}")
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
                for key, r in server.radio_report([f"cf{i + 1}" for i in range(drones)]).items():
                    w = r["uplink_wait"]
                    print(f"  radio {key} ({r['protocol']}, {r['links']} drones): load "
                          f"{100 * r['load']:.0f} %, uplink lost {100 * r['uplink_loss']:.1f} %, downlink "
                          f"lost {100 * r['downlink_loss']:.1f} %, uplink wait mean {w['mean_ms']:.1f} ms, "
                          "setpoints " + ", ".join(f"{n} {d['setpoint_hz']:.0f} Hz"
                                                   for n, d in r["drones"].items()),
                          flush=True)
    finally:
        if motive is not None:
            motive.stop()
        server.stop()
    print(f"serve-sim: stopped after {world.time:.1f} s of simulated time "
          f"(wall {time.monotonic() - t0:.1f} s, skipped {server.pacer.stats.skipped_s:.2f} s)")
    return 0
