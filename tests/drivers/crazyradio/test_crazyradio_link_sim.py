"""Stock cflib through the driver against the simulated Crazyflie, over real UDP on 127.0.0.1.

These run in real time (cflib has its own threads and timeouts), each on fresh ephemeral ports.
No mock anywhere: the driver uses cflib's ``udp://`` link and the simulated firmware answers CRTP.

What a busy machine cannot change is what is asserted: physics is flown for a span of the
simulated world's time (:func:`stream_world`), the firmware's watchdog and log blocks are timed on
the firmware's clock, and a wall-clock wait only bounds a hang (generous, ended by the event it
waits for). The TOCs are fetched once for the module (:func:`toc_cache`); only the connect test
downloads them cold.
"""

from __future__ import annotations

import math
import socket
import struct
import time
from collections.abc import Iterator

import numpy as np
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


HANG_S = 10.0
"""A wait on the wall clock this long is a hang, not a busy machine: it bounds, it does not time."""


@pytest.fixture(scope="module")
def toc_cache(tmp_path_factory) -> str:
    """A TOC cache directory filled once for the module (a cold connect downloads ~200 TOC items:
    the connect test does that itself; the others connect from the cache, as the lab does)."""
    path = tmp_path_factory.mktemp("toc")
    s = Sim()
    try:
        link = CrazyflieLink(s.uri, LinkConfig(cache_dir=str(path), connect_timeout_s=3 * HANG_S))
        link.connect()
        link.close()
    finally:
        s.stop()
    return str(path)


class Recorder:
    def __init__(self) -> None:
        self.messages: list = []

    def __call__(self, msg) -> None:
        self.messages.append(msg)

    def of(self, kind: type) -> list:
        return [m for m in self.messages if isinstance(m, kind)]


def open_link(sim: Sim, cache_dir, **config) -> tuple[CrazyflieLink, Recorder]:
    """A connected link (the connect bounded by 3 HANG_S: on a loaded machine a cached connect took
    more than the default 5 s to fetch 19 parameter values)."""
    rec = Recorder()
    config = {"connect_timeout_s": 3 * HANG_S, **config}
    link = CrazyflieLink(sim.uri, LinkConfig(cache_dir=str(cache_dir), **config), on_message=rec)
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


def stream_world(sim: Sim, link: CrazyflieLink, seconds: float, setpoint: RpytSetpoint) -> None:
    """Send a setpoint at 100 Hz until the simulated world has run ``seconds`` [s] more (bounded by
    HANG_S of wall time): what the physics does in that span does not depend on how busy this
    machine is (a busy one only makes the world lag behind the wall clock)."""
    end = sim.world.time + seconds
    deadline = time.monotonic() + HANG_S + seconds
    while sim.world.time < end and time.monotonic() < deadline:
        stream(link, 0.01, setpoint)
    assert sim.world.time >= end, "the simulated world stopped"


def wait_for(predicate, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def wait_calibrated(sim: Sim) -> None:
    assert wait_for(lambda: sim.fw.supervisor.state is FlightState.READY_TO_FLY, HANG_S)


def take_off(sim: Sim, link: CrazyflieLink, height: float = 0.4) -> None:
    wait_calibrated(sim)
    link.unlock_thrust()
    end = time.monotonic() + HANG_S
    while sim.world.state(0).position[2] < height and time.monotonic() < end:
        stream(link, 0.05, RpytSetpoint(0.0, 0.0, 0.0, CLIMB_THRUST + 2000))
    assert sim.world.state(0).position[2] >= height, "the simulated drone did not take off"


# ---------------------------------------------------------------------------------------- connect

def test_connect_cold_then_from_the_toc_cache_which_downloads_nothing(sim, tmp_path):
    # (how long a connect takes is the bench's to judge: here it only may not hang)
    t0 = time.monotonic()
    link, rec = open_link(sim, tmp_path / "toc")
    cold = time.monotonic() - t0
    link.close()
    cold_requests = sim.fw.stats.toc_item_requests
    assert cold_requests == len(sim.fw.log_toc) + len(sim.fw.param_toc)
    t0 = time.monotonic()
    link, rec = open_link(sim, tmp_path / "toc")  # same cache directory: TOCs come from the cache
    cached = time.monotonic() - t0
    link.close()
    assert cold < HANG_S and cached < HANG_S, (cold, cached)
    assert sim.fw.stats.toc_item_requests == cold_requests  # nothing downloaded the second time
    assert any(m.kind == "connected" for m in rec.messages if hasattr(m, "kind"))


def test_nothing_listening_and_a_silent_drone_fail_with_clear_errors(sim):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    free_port = sock.getsockname()[1]
    sock.close()
    # each fails within its timeout; the bound on the wall clock only catches a connect that hangs
    t0 = time.monotonic()
    with pytest.raises(LinkError, match="connection failed"):
        CrazyflieLink(f"udp://127.0.0.1:{free_port}",
                      LinkConfig(cache_dir="", connect_timeout_s=1.0)).connect()
    assert time.monotonic() - t0 < 1.0 + HANG_S
    sim.server.set_faults(0, LinkFaults(silent=True))
    t0 = time.monotonic()
    with pytest.raises(ConnectTimeoutError, match=r"no complete answer within 0\.5 s"):
        CrazyflieLink(sim.uri, LinkConfig(cache_dir="", connect_timeout_s=0.5)).connect()
    assert time.monotonic() - t0 < 0.5 + HANG_S
    with pytest.raises(LinkError, match="unsupported Crazyflie URI"):
        CrazyflieLink("tcp://127.0.0.1:19850")


def test_radio_uri_without_a_dongle_fails_fast_with_a_hint():
    # No Crazyradio on this machine: cflib's radio driver must fail, and the driver say what to do.
    t0 = time.monotonic()
    with pytest.raises(LinkError, match="Crazyradio"):
        CrazyflieLink("radio://0/80/2M/E7E7E7E7E7", LinkConfig(cache_dir="", connect_timeout_s=2.0)).connect()
    assert time.monotonic() - t0 < 2.0 + HANG_S


# ---------------------------------------------------------------------------------------- telemetry

def test_100hz_log_blocks_arrive_every_one_with_correct_values(sim, toc_cache):
    link, rec = open_link(sim, toc_cache)
    try:
        wait_calibrated(sim)
        n0 = len(rec.of(ImuTelemetry))
        # a second of the firmware's clock (a busy machine stretches it on the wall clock)
        assert wait_for(lambda: len(rec.of(ImuTelemetry)) > n0 + 1
                        and rec.of(ImuTelemetry)[-1].cf_time_s - rec.of(ImuTelemetry)[n0].cf_time_s >= 1.0,
                        HANG_S)
        imu = rec.of(ImuTelemetry)[n0:]
        att = rec.of(AttitudeTelemetry)
        motors = rec.of(MotorTelemetry)
        health = link.health()
    finally:
        link.close()
    # every block of the firmware's 100 Hz arrived: Crazyflie timestamps 10 ms apart, none missing
    # (what the station receives per second of its own clock is the machine's: the bench's to judge)
    steps = np.diff([m.cf_time_s for m in imu])
    assert len(imu) >= 101 and np.all(np.abs(steps - 0.01) < 0.0015), steps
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
    assert health.packet_loss == 0.0 and health.log_rate_hz > 0.0 and health.latency_ms > 0.0


# ---------------------------------------------------------------------------------------- parameters

def test_parameter_round_trips_and_refusals(sim, toc_cache):
    link, _ = open_link(sim, toc_cache)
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

def test_thrust_is_ignored_until_a_zero_thrust_setpoint(sim, toc_cache):
    link, _ = open_link(sim, toc_cache)
    try:
        wait_calibrated(sim)
        stream_world(sim, link, 0.5, RpytSetpoint(0.0, 0.0, 0.0, CLIMB_THRUST))
        assert sim.fw.commander.thrust_locked and sim.fw.motor_ratio == [0, 0, 0, 0]
        assert sim.world.state(0).position[2] == 0.0
        link.unlock_thrust()
        stream_world(sim, link, 0.5, RpytSetpoint(0.0, 0.0, 0.0, CLIMB_THRUST))
        assert not sim.fw.commander.thrust_locked and min(sim.fw.motor_ratio) > 10000
    finally:
        link.stop()
        link.close()


def test_nan_and_out_of_range_setpoints_are_refused_before_sending(sim, toc_cache):
    link, _ = open_link(sim, toc_cache)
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


def test_sign_conventions_of_roll_pitch_and_yaw_rate(sim, toc_cache):
    link, _ = open_link(sim, toc_cache)
    try:
        take_off(sim, link, height=0.25)
        v0 = body_velocity(sim)
        stream_world(sim, link, 0.4, RpytSetpoint(10.0, 0.0, 0.0, HOVER_THRUST))
        vy_roll = body_velocity(sim)[1] - v0[1]
        stream_world(sim, link, 0.4, RpytSetpoint(0.0, 0.0, 0.0, HOVER_THRUST))
        v1 = body_velocity(sim)
        stream_world(sim, link, 0.4, RpytSetpoint(0.0, 10.0, 0.0, HOVER_THRUST))
        vx_pitch = body_velocity(sim)[0] - v1[0]
        stream_world(sim, link, 0.3, RpytSetpoint(0.0, 0.0, 0.0, HOVER_THRUST))
        stream_world(sim, link, 0.5, RpytSetpoint(0.0, 0.0, 90.0, HOVER_THRUST))
        yaw_rate = sim.world.state(0).angular_velocity[2]
    finally:
        link.stop()
        link.close()
    assert vy_roll < -0.2  # positive roll: towards -y body (right side down)
    assert vx_pitch > 0.2  # positive pitch: towards +x body (nose down)
    assert yaw_rate < -0.5  # positive yaw rate: clockwise seen from above (negative about z up)


# ---------------------------------------------------------------------------------------- safety

def test_watchdog_levels_out_at_500ms_and_locks_at_2000ms(sim, toc_cache):
    link, rec = open_link(sim, toc_cache)
    try:
        take_off(sim, link, height=0.25)
        stream_world(sim, link, 0.3, RpytSetpoint(5.0, 0.0, 0.0, HOVER_THRUST))
        sup = sim.fw.supervisor
        assert wait_for(lambda: sup.state is FlightState.LOCKED, HANG_S)
        last_setpoint_ms = sim.fw.commander.active.timestamp_ms
        assert wait_for(lambda: sim.fw.motor_ratio == [0, 0, 0, 0]
                        and rec.of(AttitudeTelemetry)[-1].is_locked, HANG_S)
    finally:
        link.close()
    # on the firmware's clock (its uptime, whatever the wall clock did): level after 0.5 s of
    # silence, shut down after 2 s, then locked (the supervisor looks at 100 Hz, and a setpoint
    # still in flight may land a tick late: within 0.1 s)
    level = next(e for e in sup.events if e.new is FlightState.WARNING_LEVEL_OUT)
    shutdown = next(e for e in sup.events if e.new is FlightState.EXCEPT_FREE_FALL)
    lock = next(e for e in sup.events if e.new is FlightState.LOCKED)
    assert 0 < last_setpoint_ms < level.time_ms < shutdown.time_ms <= lock.time_ms
    assert 500 < level.time_ms - last_setpoint_ms <= 600, (level, last_setpoint_ms)
    assert 2000 < shutdown.time_ms - last_setpoint_ms <= 2100, (shutdown, last_setpoint_ms)
    events = [(e.new.value, e.reason) for e in sup.events]
    assert ("WarningLevelOut" in [e[0] for e in events]) and events[-1][0] == "Locked"


def test_emergency_stop_locks_and_reconnect_keeps_boot_state(sim, toc_cache):
    link, rec = open_link(sim, toc_cache)
    take_off(sim, link, height=0.2)
    link.set_param("locSrv.extQuatStdDev", 0.02)
    uptime_before = rec.of(ImuTelemetry)[-1].cf_time_s
    link.close()
    # Reconnect: still unlocked (no zero-thrust setpoint needed), parameter kept, uptime continues.
    link, rec = open_link(sim, toc_cache)
    try:
        assert float(link.get_param("locSrv.extQuatStdDev")) == pytest.approx(0.02)
        assert wait_for(lambda: bool(rec.of(ImuTelemetry)), HANG_S)
        assert rec.of(ImuTelemetry)[0].cf_time_s > uptime_before
        assert not sim.fw.commander.thrust_locked
        stream_world(sim, link, 0.3, RpytSetpoint(0.0, 0.0, 0.0, CLIMB_THRUST))
        assert min(sim.fw.motor_ratio) > 10000
        link.emergency_stop()
        assert wait_for(lambda: sim.fw.supervisor.locked, HANG_S)
        stream_world(sim, link, 0.3, RpytSetpoint(0.0, 0.0, 0.0, CLIMB_THRUST))
        assert sim.fw.motor_ratio == [0, 0, 0, 0]
    finally:
        link.close()
    link, rec = open_link(sim, toc_cache)
    try:
        assert wait_for(lambda: bool(rec.of(AttitudeTelemetry)), HANG_S)
        assert rec.of(AttitudeTelemetry)[-1].is_locked  # Locked survives a reconnect
    finally:
        link.close()


def test_extpose_is_used_only_by_the_kalman_estimator(sim, toc_cache):
    link, _ = open_link(sim, toc_cache)
    try:
        pose = ExternalPose((0.5, -0.25, 0.0), (math.cos(0.4), 0.0, 0.0, math.sin(0.4)))  # yaw 0.8
        for _ in range(20):
            link.send_extpose(pose)
            time.sleep(0.01)
        assert wait_for(lambda: sim.fw.stats.extpos_dropped >= 10, HANG_S)
        assert sim.fw.stats.extpos_accepted == 0
        assert link.set_param("stabilizer.estimator", 2) == "2"
        for _ in range(100):
            link.send_extpose(pose)
            time.sleep(0.01)
        assert wait_for(lambda: sim.fw.stats.extpos_accepted >= 50, HANG_S)
        est = sim.fw.estimate()
        assert est.position[0] == pytest.approx(0.5, abs=0.05)
        assert est.position[1] == pytest.approx(-0.25, abs=0.05)
        assert est.yaw_deg == pytest.approx(math.degrees(0.8), abs=5.0)
        assert sim.fw.ext_pose[:3] == pytest.approx([0.5, -0.25, 0.0], abs=1e-6)
    finally:
        link.close()


# ---------------------------------------------------------------------------------------- flights

def test_scripted_flight_unlock_hover_3s_stop_lands_without_tumbling(sim, toc_cache):
    link, _ = open_link(sim, toc_cache)
    heights, tilts = [], []
    try:
        wait_calibrated(sim)
        link.unlock_thrust()
        for _ in range(30):                        # 3 s of the simulated world's time
            stream_world(sim, link, 0.1, RpytSetpoint(0.0, 0.0, 0.0, HOVER_THRUST + 1000))
            s = sim.world.state(0)
            heights.append(float(s.position[2]))
            roll, pitch, _ = sim.fw.true_attitude_deg()
            tilts.append(max(abs(roll), abs(pitch)))
        link.stop()
        assert wait_for(lambda: sim.world.state(0).on_ground, HANG_S)
        settled = sim.world.time + 0.5
        assert wait_for(lambda: sim.world.time >= settled, HANG_S)
    finally:
        link.close()
    assert max(heights) > 0.3  # it lifted off
    assert max(tilts) < 15.0  # and flew level
    assert sim.world.state(0).position[2] == 0.0  # landed
    states = {e.new for e in sim.fw.supervisor.events}
    assert FlightState.CRASHED not in states and not sim.fw.supervisor.tumbled
    assert FlightState.FLYING in states


@pytest.mark.realtime
def test_flying_through_10_percent_packet_loss_reports_it(sim, toc_cache):
    # realtime: whether the link is still up is the wall clock's (cflib's and the link's timeouts);
    # twice, at nice 19 on a machine loaded to 9 runnable tasks, the starved link was seen down
    link, _ = open_link(sim, toc_cache)
    try:
        wait_calibrated(sim)
        sim.server.set_faults(0, LinkFaults(loss=0.10))
        link.reset_loss_counters()
        link.unlock_thrust()
        time.sleep(0.05)
        stream_world(sim, link, 2.5, RpytSetpoint(0.0, 0.0, 0.0, CLIMB_THRUST))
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

def raw_exchange(port: int, datagrams: list[bytes], expect: int = 0, wait: float = 0.2) -> list[bytes]:
    """Send ``datagrams``, then collect the replies: the first ``expect`` of them however long a
    busy machine takes (bounded by HANG_S), then any more that come within ``wait`` [s]."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.connect(("127.0.0.1", port))
    replies = []
    try:
        for d in datagrams:
            sock.send(d)
        end = time.monotonic() + HANG_S
        while True:
            left = (end if len(replies) < expect else time.monotonic() + wait) - time.monotonic()
            if left <= 0:
                break
            sock.settimeout(left)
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
    assert wait_for(lambda: sim.fw.commander.rejected_non_finite == 1, HANG_S)
    assert sim.fw.stats.malformed >= 3 and sim.fw.stats.unknown_port >= 1
    # It still answers properly afterwards.
    assert raw_exchange(port, [b"\xfd\x00"], expect=1)[0][:19] == b"\xfdBitcraze Crazyflie"
    assert sim.server.error is None


def test_log_and_param_errors_are_answered_as_the_firmware_does(sim):
    port = sim.server.drones[0].port
    fw = sim.fw
    unknown_var = struct.pack("<BBBH", 6, 1, 7, 9999)
    too_big = bytes((6, 2)) + b"".join(struct.pack("<BH", 7, i) for i in range(7))  # 28 bytes
    replies = raw_exchange(port, [b"\x5d\x05", b"\x5d" + unknown_var, b"\x5d" + too_big], expect=3)
    control = [r[1:] for r in replies if r[0] >> 4 == 5 and r[0] & 3 == 1]
    assert control == [b"\x05\x00\x00", b"\x06\x01\x02", b"\x06\x02\x07"]  # ok, ENOENT, E2BIG
    ro = fw.param_toc.by_name("cpu.flash")
    rw = fw.param_toc.by_name("locSrv.extPosStdDev")
    replies = raw_exchange(port, [b"\x2e" + struct.pack("<HH", ro.ident, 7)])
    assert replies == []  # a write to a read-only parameter gets no reply
    replies = raw_exchange(port, [b"\x2e" + struct.pack("<Hf", 999, 1.0)], expect=1)
    assert replies[0][1:] == struct.pack("<HB", 999, 2)  # unknown id: ENOENT
    replies = raw_exchange(port, [b"\x2d" + struct.pack("<H", rw.ident)], expect=1)
    assert len(replies[0]) == 1 + 3 + 4  # exactly sizeof(float) value bytes
    assert fw.ext_pos_std == pytest.approx(0.01)


# ---------------------------------------------------------------------------------------- health

def test_link_lost_and_restored_events_and_reconnect(sim, toc_cache):
    link, rec = open_link(sim, toc_cache, link_lost_timeout_s=0.3)
    try:
        time.sleep(0.3)
        sim.server.set_faults(0, LinkFaults(silent=True))
        t_silent = time.monotonic()
        assert wait_for(lambda: any(getattr(m, "kind", "") == "link_lost" for m in rec.messages), HANG_S)
        lost = next(m for m in rec.messages if getattr(m, "kind", "") == "link_lost")
        # not before its 0.3 s timeout (a busy machine can only make it later: how much later the
        # watchdog takes is timed on a clock of the test's own below, _unit_link)
        assert 0.25 < lost.receive_time - t_silent < HANG_S
        assert not link.is_connected
        sim.server.set_faults(0, LinkFaults())
        assert wait_for(lambda: any(getattr(m, "kind", "") == "link_restored" for m in rec.messages), HANG_S)
        link.reconnect()
        assert link.is_connected
        assert any(getattr(m, "kind", "") == "reconnected" for m in rec.messages)
    finally:
        link.close()


def test_a_link_thread_stuck_in_cflib_still_reports_the_link_lost(sim, toc_cache):
    import threading

    # cflib's UDP driver reports a send error from inside send_packet, holding its send lock; its
    # "disconnected" callbacks then join the ping thread, which waits for that lock: the link
    # thread never comes back (seen when the back end died). The watchdog must not live on it.
    link, rec = open_link(sim, toc_cache, link_lost_timeout_s=0.3)
    stuck, release = threading.Event(), threading.Event()

    def blocked(*args) -> None:
        stuck.set()
        release.wait(10.0)

    link._cf.commander.send_setpoint = blocked
    try:
        link.send_setpoint(RpytSetpoint(0.0, 0.0, 0.0, 0))
        assert stuck.wait(HANG_S)
        sim.server.set_faults(0, LinkFaults(silent=True))
        assert wait_for(lambda: any(getattr(m, "kind", "") == "link_lost" for m in rec.messages), HANG_S)
        assert not link.is_connected
    finally:
        release.set()
        link.close()


def test_injected_latency_shows_in_the_ping(sim, toc_cache):
    sim.server.set_faults(0, LinkFaults(extra_latency_s=0.02))
    link, _ = open_link(sim, toc_cache)
    try:
        # the first pings' round trips (cflib pings every 100 ms; the link reports them in its health)
        assert wait_for(lambda: link.health().latency_ms > 0.0, HANG_S)
        latency = link.health().latency_ms
    finally:
        link.close()
    # 2 x 20 ms each way, plus the loopback: at least 40 ms (a busy machine only adds to it; the
    # upper bound only says it is the injected delay, not a dead link)
    assert 40.0 <= latency < 1000.0


def test_two_drones_two_links_and_the_asyncio_adapter(toc_cache):
    import asyncio

    from groundstation.drivers.crazyradio.async_link import AsyncCrazyflieLink

    two = Sim(n=2)

    async def main() -> dict:
        links = [AsyncCrazyflieLink(uri, LinkConfig(cache_dir=toc_cache, connect_timeout_s=3 * HANG_S))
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
        wait_for(lambda: all(fw.supervisor.state is FlightState.READY_TO_FLY for fw in two.firmwares), HANG_S)
        counts = asyncio.run(asyncio.wait_for(main(), 3 * HANG_S))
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
