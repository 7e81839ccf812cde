"""The simulated Motive at fleet scale: frames on their own clock whatever the world is doing (its
pose source never waits for the world's lock), and all bodies of a frame converted together."""

from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np
import pytest

from groundstation.config.station_config import parse_config
from groundstation.drivers.optitrack_natnet.axes import AxisConvention
from groundstation.drivers.optitrack_natnet.natnet_codec import decode_packet, encode_connect
from groundstation.drivers.optitrack_natnet.natnet_types import FrameOfData
from groundstation.drivers.optitrack_natnet.sim.motive import (
    NO_NOISE,
    MocapEvent,
    MotiveBodies,
    MotiveBody,
    MotiveConfig,
    MotiveFrameBuilder,
    MotiveStats,
)


def _config(n: int = 2):
    return parse_config({
        "drones": [{"name": f"cf{k + 1}", "uri": f"sim://cf{k + 1}", "start": [0.8 * k - 0.4, 0.0, 0.0],
                    "trajectory": {"kind": "hover", "duration_s": 5.0}} for k in range(n)],
        "outputs": {"rerun": "none"},
        "api": {"command_endpoint": "tcp://127.0.0.1:*", "publish_endpoint": "tcp://127.0.0.1:*"},
    }, "<test>", name="test")


@pytest.mark.parametrize("up", ["y", "z"])
def test_all_bodies_of_a_frame_are_converted_as_each_alone(up):
    axes = AxisConvention(up)
    rng = np.random.default_rng(1)
    bodies = []
    for i in range(6):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        bodies.append(MotiveBody(i + 1, f"cf{i + 1}", tuple(rng.uniform(-2, 2, 3)), tuple(q)))
    events = [MocapEvent(0.0, 10.0, "missing", 3), MocapEvent(0.5, 10.0, "invalid", 5)]
    builder = MotiveFrameBuilder(MotiveConfig(up_axis=up, noise=NO_NOISE), rng, events)
    builder.build(bodies, 0.0, 0, 0)              # body 5 still valid: its last pose is kept
    frame = builder.build(MotiveBodies.of(bodies), 1.0, 100, 200)
    by_id = {rb.id: rb for rb in frame.rigid_bodies}
    assert [rb.id for rb in frame.rigid_bodies] == [1, 2, 4, 5, 6]       # 3 missing, order kept
    for b in bodies:
        if b.id == 3:
            continue
        rb = by_id[b.id]
        want_p = tuple(float(np.float32(v)) for v in axes.position_from_world(b.position))
        want_q = tuple(float(np.float32(v)) for v in axes.quaternion_from_world(b.quaternion))
        assert rb.position == pytest.approx(want_p, abs=1e-6)
        assert rb.quaternion_xyzw == pytest.approx(want_q, abs=1e-6)
        assert rb.params == (0 if b.id == 5 else 1)                       # 5: tracking lost


def test_send_lateness_is_summarised():
    st = MotiveStats()
    for late_ms in (0.2, 0.4, 0.9, 3.0, 12.0):
        st.note_send_late(late_ms / 1e3)
    s = st.send_late_summary()
    assert s == {"frames": 5, "max_ms": 12.0, "within_1ms": 0.6, "within_5ms": 0.8}


def test_the_back_ends_pose_source_answers_while_the_world_holds_its_lock():
    """The world holds its lock while it steps; the simulated Motive's poses must not wait for it
    (before: they were read under that lock, so a busy world stalled the frames)."""
    from groundstation.station.sim_backend import SimulatedBackEnd

    backend = SimulatedBackEnd(_config(), 0, 0)
    try:
        backend.server._advance(3)
        out: list = []
        with backend.server.lock:                    # the world mid-step
            t = threading.Thread(target=lambda: out.append(backend.motive.pose_source()), daemon=True)
            t.start()
            t.join(2.0)
            answered = bool(out)
        t.join(5.0)
        assert answered, "the pose source waited for the world's lock"
        bodies = out[0]
        positions, _ = backend.world.poses()
        assert np.allclose(MotiveBodies.of(bodies).positions, positions)
        assert MotiveBodies.of(bodies).names == ("cf1", "cf2")
    finally:
        backend.server.close()
        backend.motive.close()


def test_frames_keep_their_schedule_while_the_world_is_busy():
    """Real time (about 0.7 s): the world holds its lock and the interpreter for 0.5 s (a slow
    step); the simulated Motive keeps streaming, its exposures one period apart."""
    from groundstation.station.sim_backend import SimulatedBackEnd

    backend = SimulatedBackEnd(_config(), 0, 0)
    motive = backend.motive
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.settimeout(1.0)
    try:
        motive.start()
        client.sendto(encode_connect(None), ("127.0.0.1", motive.command_port))
        client.recv(65536)                              # its server info: it streams to us now
        frames: list[FrameOfData] = []
        stop = threading.Event()

        def receive() -> None:
            while not stop.is_set():
                try:
                    data = client.recv(65536)
                except OSError:
                    continue
                msg = decode_packet(data, motive.version)
                if isinstance(msg, FrameOfData):
                    frames.append(msg)

        reader = threading.Thread(target=receive, daemon=True)
        reader.start()
        time.sleep(0.1)
        before = len(frames)
        with backend.server.lock:                     # a world step that takes 0.5 s
            end = time.monotonic() + 0.5
            x = 0
            while time.monotonic() < end:
                x += 1                                # pure Python: holds the interpreter too
        during = len(frames) - before
        time.sleep(0.1)
        stop.set()
        reader.join(2.0)
    finally:
        motive.stop()
        backend.server.close()
        client.close()
    # 60 frames are due in 0.5 s at 120 Hz; before, none came (the poses waited for the lock)
    assert during >= 20, f"{during} frames while the world was busy"
    period_ticks = motive.config.clock_frequency_hz / motive.config.rate_hz
    gaps = np.diff([f.camera_mid_exposure_ticks for f in frames])
    periods = np.round(gaps / period_ticks)
    assert np.all(np.abs(gaps - periods * period_ticks) <= 2)  # on the schedule (ticks rounded)
    assert math.isclose(float(np.median(periods)), 1.0)
