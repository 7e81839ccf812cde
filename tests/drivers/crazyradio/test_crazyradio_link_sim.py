"""Stock cflib through the driver against the simulated Crazyflie, over real UDP on 127.0.0.1.

These run in real time (cflib has its own threads and timeouts), each on fresh ephemeral ports.
No mock anywhere: the driver uses cflib's ``udp://`` link and the simulated firmware answers CRTP.
"""

from __future__ import annotations

import math
import socket
import struct
import time
from collections.abc import Iterator

import pytest

from groundstation.drivers.crazyradio.link import ConnectTimeoutError, CrazyflieLink, LinkConfig, LinkError
from groundstation.drivers.crazyradio.messages import (
    AttitudeTelemetry,
    ExternalPose,
    ImuTelemetry,
    MotorTelemetry,
    RpytSetpoint,
    SetpointError,
)
from groundstation.drivers.crazyradio.sim.firmware import SimulatedCrazyflie
from groundstation.drivers.crazyradio.sim.server import LinkFaults, SimServer, build_simulation
from groundstation.drivers.crazyradio.sim.supervisor import FlightState

pytestmark = pytest.mark.slow

#: Thrust commands for the simulated 27 g Crazyflie with battery-compensated thrust: about 29 000
#: holds it with a fresh battery sagging under load to ≈ 3.65 V; 31 000 climbs at ≈ 0.5 m/s².
CLIMB_THRUST = 31000
HOVER_THRUST = 29000


class Sim:
    def __init__(self, seed: int = 0, n: int = 1) -> None:
        self.world, self.firmwares = build_simulation(n, seed=seed)
        self.server = SimServer(self.world, self.firmwares, base_port=0, seed=seed).start()

    @property
    def uri(self) -> str:
        return self.server.uris[0]

    @property
    def fw(self) -> SimulatedCrazyflie:
        return self.firmwares[0]

    def stop(self) -> None:
        self.server.stop()
        assert self.server.error is None, f"the simulator failed: {self.server.error!r}"


@pytest.fixture
def sim() -> Iterator[Sim]:
    s = Sim()
    yield s
    s.stop()


class Recorder:
    def __init__(self) -> None:
        self.messages: list = []

    def __call__(self, msg) -> None:
        self.messages.append(msg)

    def of(self, kind: type) -> list:
        return [m for m in self.messages if isinstance(m, kind)]


def open_link(sim: Sim, tmp_path, **config) -> tuple[CrazyflieLink, Recorder]:
    rec = Recorder()
    link = CrazyflieLink(sim.uri, LinkConfig(cache_dir=str(tmp_path / "toc"), **config), on_message=rec)
    link.connect()
    return link, rec


def stream(link: CrazyflieLink, seconds: float, setpoint: RpytSetpoint) -> None:
    """Send a setpoint at 100 Hz for ``seconds`` (wall clock: cflib and the simulator run in it)."""
    end = time.monotonic() + seconds
    next_t = time.monotonic()
    while time.monotonic() < end:
        link.send_setpoint(setpoint)
        next_t += 0.01
        time.sleep(max(0.0, next_t - time.monotonic()))


def wait_for(predicate, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def wait_calibrated(sim: Sim) -> None:
    assert wait_for(lambda: sim.fw.supervisor.state is FlightState.READY_TO_FLY, 3.0)


def take_off(sim: Sim, link: CrazyflieLink, height: float = 0.4) -> None:
    wait_calibrated(sim)
    link.unlock_thrust()
    end = time.monotonic() + 5.0
    while sim.world.state(0).position[2] < height and time.monotonic() < end:
        stream(link, 0.05, RpytSetpoint(0.0, 0.0, 0.0, CLIMB_THRUST + 2000))
    assert sim.world.state(0).position[2] >= height, "the simulated drone did not take off"


# ---------------------------------------------------------------------------------------- connect

def test_connect_cold_and_cached_in_under_2s(sim, tmp_path):
    t0 = time.monotonic()
    link, rec = open_link(sim, tmp_path)
    cold = time.monotonic() - t0
    link.close()
    cold_requests = sim.fw.stats.toc_item_requests
    assert cold_requests == len(sim.fw.log_toc) + len(sim.fw.param_toc)
    t0 = time.monotonic()
    link, rec = open_link(sim, tmp_path)  # same cache directory: TOCs come from the cache
    cached = time.monotonic() - t0
    link.close()
    assert cold < 2.0 and cached < 2.0, (cold, cached)
    assert sim.fw.stats.toc_item_requests == cold_requests  # nothing downloaded the second time
    assert any(m.kind == "connected" for m in rec.messages if hasattr(m, "kind"))


def test_nothing_listening_and_a_silent_drone_fail_with_clear_errors(sim, tmp_path):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    free_port = sock.getsockname()[1]
    sock.close()
    t0 = time.monotonic()
    with pytest.raises(LinkError, match="connection failed"):
        CrazyflieLink(f"udp://127.0.0.1:{free_port}",
                      LinkConfig(cache_dir="", connect_timeout_s=2.0)).connect()
    assert time.monotonic() - t0 < 3.0
    sim.server.set_faults(0, LinkFaults(silent=True))
    t0 = time.monotonic()
    with pytest.raises(ConnectTimeoutError, match="no complete answer within 1 s"):
        CrazyflieLink(sim.uri, LinkConfig(cache_dir="", connect_timeout_s=1.0)).connect()
    assert time.monotonic() - t0 < 4.0
    with pytest.raises(LinkError, match="unsupported Crazyflie URI"):
        CrazyflieLink("tcp://127.0.0.1:19850")


def test_radio_uri_without_a_dongle_fails_fast_with_a_hint():
    # No Crazyradio on this machine: cflib's radio driver must fail, and the driver say what to do.
    t0 = time.monotonic()
    with pytest.raises(LinkError, match="Crazyradio"):
        CrazyflieLink("radio://0/80/2M/E7E7E7E7E7", LinkConfig(cache_dir="", connect_timeout_s=2.0)).connect()
    assert time.monotonic() - t0 < 3.0


# ---------------------------------------------------------------------------------------- telemetry

def test_100hz_log_blocks_arrive_at_95hz_with_correct_values(sim, tmp_path):
    link, rec = open_link(sim, tmp_path)
    try:
        wait_calibrated(sim)
        n0 = len(rec.of(ImuTelemetry))
        time.sleep(2.0)
        imu = rec.of(ImuTelemetry)[n0:]
        att = rec.of(AttitudeTelemetry)
        motors = rec.of(MotorTelemetry)
        health = link.health()
    finally:
        link.close()
    span = imu[-1].receive_time - imu[0].receive_time
    assert (len(imu) - 1) / span >= 95.0
    cf_span = imu[-1].cf_time_s - imu[0].cf_time_s
    assert cf_span == pytest.approx(0.01 * (len(imu) - 1), abs=0.02)  # Crazyflie timestamps, 10 ms apart
    last = imu[-1]
    # +1 g on z at rest, within the simulated BMI088's power-up bias (0.01 g std per axis)
    assert last.specific_force[2] == pytest.approx(9.81, abs=0.35)
    assert max(abs(v) for v in last.specific_force[:2]) < 0.35
    assert max(abs(w) for w in last.angular_velocity) < math.radians(1.0)
    a = att[-1]
    assert abs(a.roll) < math.radians(1.0) and abs(a.pitch) < math.radians(1.0)
    assert 3.0 < a.battery_voltage <= 4.2
    assert a.supervisor_info & (1 << 3) and not a.is_flying  # can fly, not flying
    assert motors[-1].motor_ratio == (0, 0, 0, 0)
    assert motors[-1].barometer_asl == pytest.approx(40.0, abs=1.0)  # above sea level, not zeroed
    assert health.packet_loss == 0.0 and health.log_rate_hz > 95.0 and health.latency_ms > 0.0


# ---------------------------------------------------------------------------------------- parameters

def test_parameter_round_trips_and_refusals(sim, tmp_path):
    link, _ = open_link(sim, tmp_path)
    try:
        assert link.get_param("stabilizer.estimator") == "1"  # complementary, resolved at boot
        assert float(link.set_param("locSrv.extPosStdDev", 0.05)) == pytest.approx(0.05)
        assert sim.fw.ext_pos_std == pytest.approx(0.05)
        assert link.set_param("flightmode.yawMode", 1) == "1"
        assert sim.fw.yaw_mode == 1
        with pytest.raises(LinkError, match="read-only"):
            link.set_param("cpu.flash", 2048)
        with pytest.raises(LinkError, match="unknown parameter"):
            link.set_param("stabilizer.nope", 1)
        with pytest.raises(LinkError, match="finite"):
            link.set_param("locSrv.extPosStdDev", math.nan)
        assert link.get_param("locSrv.extPosStdDev").startswith("0.05")
    finally:
        link.close()


# ---------------------------------------------------------------------------------------- commands

def test_thrust_is_ignored_until_a_zero_thrust_setpoint(sim, tmp_path):
    link, _ = open_link(sim, tmp_path)
    try:
        wait_calibrated(sim)
        stream(link, 0.5, RpytSetpoint(0.0, 0.0, 0.0, CLIMB_THRUST))
        assert sim.fw.commander.thrust_locked and sim.fw.motor_ratio == [0, 0, 0, 0]
        assert sim.world.state(0).position[2] == 0.0
        link.unlock_thrust()
        stream(link, 0.5, RpytSetpoint(0.0, 0.0, 0.0, CLIMB_THRUST))
        assert not sim.fw.commander.thrust_locked and min(sim.fw.motor_ratio) > 10000
    finally:
        link.stop()
        link.close()


def test_nan_and_out_of_range_setpoints_are_refused_before_sending(sim, tmp_path):
    link, _ = open_link(sim, tmp_path)
    try:
        before = link.setpoints_sent
        for bad in (dict(roll_deg=math.nan), dict(pitch_deg=math.inf), dict(thrust=70000),
                    dict(thrust=-1), dict(thrust=1.5), dict(yaw_rate_dps=1e4)):
            args = {"roll_deg": 0.0, "pitch_deg": 0.0, "yaw_rate_dps": 0.0, "thrust": 0, **bad}
            with pytest.raises(SetpointError):
                link.send_setpoint(RpytSetpoint(**args))
        with pytest.raises(SetpointError):
            link.send_extpose(ExternalPose((0.0, 0.0, math.nan), (1.0, 0.0, 0.0, 0.0)))
        time.sleep(0.1)
        assert link.setpoints_sent == before
        assert sim.fw.commander.rejected_non_finite == 0
    finally:
        link.close()


def body_velocity(sim: Sim) -> tuple[float, float]:
    from groundstation.control.math import quaternion as quat

    s = sim.world.state(0)
    v = quat.rotate_inverse(s.quaternion, s.velocity)
    return float(v[0]), float(v[1])


def test_sign_conventions_of_roll_pitch_and_yaw_rate(sim, tmp_path):
    link, _ = open_link(sim, tmp_path)
    try:
        take_off(sim, link)
        v0 = body_velocity(sim)
        stream(link, 0.4, RpytSetpoint(10.0, 0.0, 0.0, HOVER_THRUST))
        vy_roll = body_velocity(sim)[1] - v0[1]
        stream(link, 0.4, RpytSetpoint(0.0, 0.0, 0.0, HOVER_THRUST))
        v1 = body_velocity(sim)
        stream(link, 0.4, RpytSetpoint(0.0, 10.0, 0.0, HOVER_THRUST))
        vx_pitch = body_velocity(sim)[0] - v1[0]
        stream(link, 0.3, RpytSetpoint(0.0, 0.0, 0.0, HOVER_THRUST))
        stream(link, 0.5, RpytSetpoint(0.0, 0.0, 90.0, HOVER_THRUST))
        yaw_rate = sim.world.state(0).angular_velocity[2]
    finally:
        link.stop()
        link.close()
    assert vy_roll < -0.2  # positive roll: towards -y body (right side down)
    assert vx_pitch > 0.2  # positive pitch: towards +x body (nose down)
    assert yaw_rate < -0.5  # positive yaw rate: clockwise seen from above (negative about z up)


# ---------------------------------------------------------------------------------------- safety

def test_watchdog_levels_out_at_500ms_and_locks_at_2000ms(sim, tmp_path):
    link, rec = open_link(sim, tmp_path)
    try:
        take_off(sim, link)
        stream(link, 0.3, RpytSetpoint(5.0, 0.0, 0.0, HOVER_THRUST))
        last_setpoint = time.monotonic()
        sup = sim.fw.supervisor
        assert wait_for(lambda: sup.state is FlightState.WARNING_LEVEL_OUT, 1.0)
        t_level = time.monotonic() - last_setpoint
        assert wait_for(lambda: sup.state is FlightState.LOCKED, 3.0)
        t_lock = time.monotonic() - last_setpoint
        time.sleep(0.2)
        assert sim.fw.motor_ratio == [0, 0, 0, 0]
        att = rec.of(AttitudeTelemetry)[-1]
        assert att.is_locked
    finally:
        link.close()
    assert 0.45 < t_level < 0.75, t_level
    assert 1.95 < t_lock < 2.3, t_lock
    events = [(e.new.value, e.reason) for e in sup.events]
    assert ("WarningLevelOut" in [e[0] for e in events]) and events[-1][0] == "Locked"


def test_emergency_stop_locks_and_reconnect_keeps_boot_state(sim, tmp_path):
    link, rec = open_link(sim, tmp_path)
    take_off(sim, link, height=0.2)
    link.set_param("locSrv.extQuatStdDev", 0.02)
    uptime_before = rec.of(ImuTelemetry)[-1].cf_time_s
    link.close()
    # Reconnect: still unlocked (no zero-thrust setpoint needed), parameter kept, uptime continues.
    link, rec = open_link(sim, tmp_path)
    try:
        assert float(link.get_param("locSrv.extQuatStdDev")) == pytest.approx(0.02)
        assert wait_for(lambda: bool(rec.of(ImuTelemetry)), 1.0)
        assert rec.of(ImuTelemetry)[0].cf_time_s > uptime_before
        assert not sim.fw.commander.thrust_locked
        stream(link, 0.3, RpytSetpoint(0.0, 0.0, 0.0, CLIMB_THRUST))
        assert min(sim.fw.motor_ratio) > 10000
        link.emergency_stop()
        assert wait_for(lambda: sim.fw.supervisor.locked, 1.0)
        stream(link, 0.3, RpytSetpoint(0.0, 0.0, 0.0, CLIMB_THRUST))
        assert sim.fw.motor_ratio == [0, 0, 0, 0]
    finally:
        link.close()
    link, rec = open_link(sim, tmp_path)
    try:
        assert wait_for(lambda: bool(rec.of(AttitudeTelemetry)), 1.0)
        assert rec.of(AttitudeTelemetry)[-1].is_locked  # Locked survives a reconnect
    finally:
        link.close()


def test_extpose_is_used_only_by_the_kalman_estimator(sim, tmp_path):
    link, _ = open_link(sim, tmp_path)
    try:
        pose = ExternalPose((0.5, -0.25, 0.0), (math.cos(0.4), 0.0, 0.0, math.sin(0.4)))  # yaw 0.8
        for _ in range(20):
            link.send_extpose(pose)
            time.sleep(0.01)
        assert wait_for(lambda: sim.fw.stats.extpos_dropped >= 10, 1.0)
        assert sim.fw.stats.extpos_accepted == 0
        assert link.set_param("stabilizer.estimator", 2) == "2"
        for _ in range(100):
            link.send_extpose(pose)
            time.sleep(0.01)
        assert sim.fw.stats.extpos_accepted >= 50
        est = sim.fw.estimate()
        assert est.position[0] == pytest.approx(0.5, abs=0.05)
        assert est.position[1] == pytest.approx(-0.25, abs=0.05)
        assert est.yaw_deg == pytest.approx(math.degrees(0.8), abs=5.0)
        assert sim.fw.ext_pose[:3] == pytest.approx([0.5, -0.25, 0.0], abs=1e-6)
    finally:
        link.close()


# ---------------------------------------------------------------------------------------- flights

def test_scripted_flight_unlock_hover_3s_stop_lands_without_tumbling(sim, tmp_path):
    link, _ = open_link(sim, tmp_path)
    heights, tilts = [], []
    try:
        wait_calibrated(sim)
        link.unlock_thrust()
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            stream(link, 0.1, RpytSetpoint(0.0, 0.0, 0.0, HOVER_THRUST + 1000))
            s = sim.world.state(0)
            heights.append(float(s.position[2]))
            roll, pitch, _ = sim.fw.true_attitude_deg()
            tilts.append(max(abs(roll), abs(pitch)))
        link.stop()
        assert wait_for(lambda: sim.world.state(0).on_ground, 5.0)
        time.sleep(0.5)
    finally:
        link.close()
    assert max(heights) > 0.3  # it lifted off
    assert max(tilts) < 15.0  # and flew level
    assert sim.world.state(0).position[2] == 0.0  # landed
    states = {e.new for e in sim.fw.supervisor.events}
    assert FlightState.CRASHED not in states and not sim.fw.supervisor.tumbled
    assert FlightState.FLYING in states


def test_flying_through_10_percent_packet_loss_reports_it(sim, tmp_path):
    link, _ = open_link(sim, tmp_path)
    try:
        wait_calibrated(sim)
        sim.server.set_faults(0, LinkFaults(loss=0.10))
        link.reset_loss_counters()
        link.unlock_thrust()
        time.sleep(0.05)
        stream(link, 2.5, RpytSetpoint(0.0, 0.0, 0.0, CLIMB_THRUST))
        health = link.health()
        z = sim.world.state(0).position[2]
    finally:
        sim.server.set_faults(0, LinkFaults())
        link.stop()
        link.close()
    assert z > 0.3  # it kept flying
    assert health.connected
    assert health.packet_loss == pytest.approx(0.10, abs=0.04)
    assert sim.fw.supervisor.state is not FlightState.LOCKED


# ---------------------------------------------------------------------------------------- bad input

def raw_exchange(port: int, datagrams: list[bytes], wait: float = 0.2) -> list[bytes]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(wait)
    sock.connect(("127.0.0.1", port))
    replies = []
    try:
        for d in datagrams:
            sock.send(d)
        end = time.monotonic() + wait
        while time.monotonic() < end:
            try:
                replies.append(sock.recv(64))
            except TimeoutError:
                break
    finally:
        sock.close()
    return replies


def test_malformed_packets_never_crash_the_simulator(sim):
    port = sim.server.drones[0].port
    garbage = [b"", bytes(40), b"\x5d", b"\x5c\x02", b"\x2d\x01", b"\xe0hello", b"\x3c" + bytes(3),
               b"\x7c\x09" + bytes(8), b"\x9c", b"\x6c" + bytes(5), b"\x6d\x08" + bytes(10)]
    raw_exchange(port, garbage)
    nan_rpyt = b"\x3c" + struct.pack("<fffH", math.nan, 0.0, 0.0, 1000)
    raw_exchange(port, [nan_rpyt])
    assert sim.fw.commander.rejected_non_finite == 1
    assert sim.fw.stats.malformed >= 3 and sim.fw.stats.unknown_port >= 1
    # It still answers properly afterwards.
    assert raw_exchange(port, [b"\xfd\x00"])[0][:19] == b"\xfdBitcraze Crazyflie"
    assert sim.server.error is None


def test_log_and_param_errors_are_answered_as_the_firmware_does(sim):
    port = sim.server.drones[0].port
    fw = sim.fw
    unknown_var = struct.pack("<BBBH", 6, 1, 7, 9999)
    too_big = bytes((6, 2)) + b"".join(struct.pack("<BH", 7, i) for i in range(7))  # 28 bytes
    replies = raw_exchange(port, [b"\x5d\x05", b"\x5d" + unknown_var, b"\x5d" + too_big])
    control = [r[1:] for r in replies if r[0] >> 4 == 5 and r[0] & 3 == 1]
    assert control == [b"\x05\x00\x00", b"\x06\x01\x02", b"\x06\x02\x07"]  # ok, ENOENT, E2BIG
    ro = fw.param_toc.by_name("cpu.flash")
    rw = fw.param_toc.by_name("locSrv.extPosStdDev")
    replies = raw_exchange(port, [b"\x2e" + struct.pack("<HH", ro.ident, 7)])
    assert replies == []  # a write to a read-only parameter gets no reply
    replies = raw_exchange(port, [b"\x2e" + struct.pack("<Hf", 999, 1.0)])
    assert replies[0][1:] == struct.pack("<HB", 999, 2)  # unknown id: ENOENT
    replies = raw_exchange(port, [b"\x2d" + struct.pack("<H", rw.ident)])
    assert len(replies[0]) == 1 + 3 + 4  # exactly sizeof(float) value bytes
    assert fw.ext_pos_std == pytest.approx(0.01)


# ---------------------------------------------------------------------------------------- health

def test_link_lost_and_restored_events_and_reconnect(sim, tmp_path):
    link, rec = open_link(sim, tmp_path, link_lost_timeout_s=0.3)
    try:
        time.sleep(0.3)
        sim.server.set_faults(0, LinkFaults(silent=True))
        t_silent = time.monotonic()
        assert wait_for(lambda: any(getattr(m, "kind", "") == "link_lost" for m in rec.messages), 2.0)
        lost = next(m for m in rec.messages if getattr(m, "kind", "") == "link_lost")
        assert 0.25 < lost.receive_time - t_silent < 0.8
        assert not link.is_connected
        sim.server.set_faults(0, LinkFaults())
        assert wait_for(lambda: any(getattr(m, "kind", "") == "link_restored" for m in rec.messages), 2.0)
        link.reconnect()
        assert link.is_connected
        assert any(getattr(m, "kind", "") == "reconnected" for m in rec.messages)
    finally:
        link.close()


def test_a_link_thread_stuck_in_cflib_still_reports_the_link_lost(sim, tmp_path):
    import threading

    # cflib's UDP driver reports a send error from inside send_packet, holding its send lock; its
    # "disconnected" callbacks then join the ping thread, which waits for that lock: the link
    # thread never comes back (seen when the back end died). The watchdog must not live on it.
    link, rec = open_link(sim, tmp_path, link_lost_timeout_s=0.3)
    stuck, release = threading.Event(), threading.Event()

    def blocked(*args) -> None:
        stuck.set()
        release.wait(10.0)

    link._cf.commander.send_setpoint = blocked
    try:
        link.send_setpoint(RpytSetpoint(0.0, 0.0, 0.0, 0))
        assert stuck.wait(2.0)
        sim.server.set_faults(0, LinkFaults(silent=True))
        assert wait_for(lambda: any(getattr(m, "kind", "") == "link_lost" for m in rec.messages), 3.0)
        assert not link.is_connected
    finally:
        release.set()
        link.close()


def test_injected_latency_shows_in_the_ping(sim, tmp_path):
    sim.server.set_faults(0, LinkFaults(extra_latency_s=0.02))
    link, _ = open_link(sim, tmp_path)
    try:
        time.sleep(1.5)
        latency = link.health().latency_ms
    finally:
        link.close()
    assert 40.0 <= latency < 80.0  # 2 x 20 ms each way, plus the loopback


def test_two_drones_two_links_and_the_asyncio_adapter(tmp_path):
    import asyncio

    from groundstation.drivers.crazyradio.async_link import AsyncCrazyflieLink

    two = Sim(n=2)

    async def main() -> dict:
        links = [AsyncCrazyflieLink(uri, LinkConfig(cache_dir=str(tmp_path / "toc")))
                 for uri in two.server.uris]
        await asyncio.gather(*(link.connect() for link in links))
        counts = {}
        for link in links:
            n = 0
            async for msg in link.messages():
                if isinstance(msg, ImuTelemetry):
                    assert msg.uri == link.uri
                    n += 1
                    if n == 50:
                        break
            counts[link.uri] = n
            link.unlock_thrust()
            link.send_setpoint(RpytSetpoint(0.0, 0.0, 0.0, CLIMB_THRUST))
        await asyncio.sleep(0.2)
        await asyncio.gather(*(link.close() for link in links))
        return counts

    try:
        wait_for(lambda: all(fw.supervisor.state is FlightState.READY_TO_FLY for fw in two.firmwares), 3)
        counts = asyncio.run(asyncio.wait_for(main(), 20.0))
        assert sorted(counts.values()) == [50, 50]
        assert all(max(fw.motor_ratio) > 0 or fw.commander.accepted > 0 for fw in two.firmwares)
        assert all(not fw.commander.thrust_locked for fw in two.firmwares)
    finally:
        two.stop()


def test_one_slot_mailbox_keeps_only_the_newest():
    from groundstation.drivers.crazyradio.link import OneSlotMailbox

    box = OneSlotMailbox()
    for k in range(5):
        box.put(k)
    assert box.take() == 4 and box.take() is None and box.superseded == 4


# ------------------------------------------------- lost and restored, driven through cflib's callbacks

class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _unit_link(timeout_s: float = 0.5) -> tuple[CrazyflieLink, _Clock, list]:
    """A link whose cflib callbacks and watchdog the test calls itself, on its own clock."""
    clock, events = _Clock(), []
    link = CrazyflieLink("udp://127.0.0.1:9", LinkConfig(link_lost_timeout_s=timeout_s),
                         on_message=lambda m: events.append(m.kind) if hasattr(m, "kind") else None,
                         clock=clock)
    link._health_due = math.inf
    return link, clock, events


def _stream(link: CrazyflieLink, clock: _Clock, seconds: float, period: float = 0.01) -> None:
    """Packets every ``period`` for ``seconds``, the watchdog after each (as the link thread runs it)."""
    for _ in range(round(seconds / period)):
        clock.t += period
        link._on_packet(None)
        link._watch()


def test_no_link_restored_after_cflib_reports_the_link_lost():
    # defect 5: cflib's connection_lost (the back end killed: ECONNREFUSED) came while packets were
    # fresh; the watchdog then saw a recent packet and reported the link back, on a closed link
    link, clock, events = _unit_link()
    _stream(link, clock, 0.5)
    link._on_connection_lost(link.uri, "Error communicating with the Crazyflie\nException: [Errno 111]")
    for _ in range(200):                  # 2 s of the link thread's watchdog
        clock.t += 0.01
        link._watch()
    assert events == ["link_lost"] and not link.is_connected
    _stream(link, clock, 0.5)             # whatever cflib still hands over: closed until a reconnect
    assert events == ["link_lost"]


def test_a_backlog_after_a_silence_is_not_a_restored_link_but_a_steady_stream_is():
    link, clock, events = _unit_link()
    _stream(link, clock, 0.3)
    for _ in range(60):                   # 0.6 s of silence: lost
        clock.t += 0.01
        link._watch()
    assert events == ["link_lost"]
    for _ in range(30):                   # a backlog handed over at once (2 ms), then silence again
        clock.t += 0.0001
        link._on_packet(None)
    link._watch()
    for _ in range(100):
        clock.t += 0.01
        link._watch()
    assert events == ["link_lost"]
    _stream(link, clock, 0.3)             # packets at 100 Hz again: back, once
    assert events == ["link_lost", "link_restored"] and not link._lost
