"""Motive-to-world axes, tick-clock synchronisation and per-body health (pure parts of the client)."""

import math

import numpy as np
import pytest

from groundstation.control.math import quaternion as quat
from groundstation.drivers.optitrack_natnet.axes import AxisConvention
from groundstation.drivers.optitrack_natnet.body_health import BodyTracker
from groundstation.drivers.optitrack_natnet.clock_sync import ClockSync

RNG = np.random.default_rng(3)


def test_y_up_motive_maps_to_z_up_world():
    yup = AxisConvention("y")
    # Motive Y-up: up is +y, and the world's +y (left) is Motive's -z.
    assert yup.position_to_world((1.0, 2.0, 3.0)) == (1.0, -3.0, 2.0)
    assert yup.position_from_world(yup.position_to_world((1.0, 2.0, 3.0))) == (1.0, 2.0, 3.0)
    # A body yawed by +30° about Motive's up (y) axis is yawed by +30° about the world's z.
    q_motive = quat.from_axis_angle([0.0, 1.0, 0.0], math.radians(30.0))
    q_world = yup.quaternion_to_world(tuple(quat.to_xyzw(q_motive)))
    roll, pitch, yaw = quat.to_euler_zyx(q_world)
    assert math.degrees(yaw) == pytest.approx(30.0) and abs(roll) < 1e-12 and abs(pitch) < 1e-12


def test_quaternion_conversion_is_consistent_with_positions():
    yup = AxisConvention("y")
    for _ in range(50):
        q = quat.normalize(RNG.standard_normal(4))
        v = RNG.standard_normal(3)
        # Rotating in Motive then converting equals converting then rotating in the world.
        motive_rotated = quat.rotate(q, v)
        qw = np.array(yup.quaternion_to_world(tuple(quat.to_xyzw(q))))
        world = quat.rotate(qw, yup.position_to_world(tuple(v)))
        np.testing.assert_allclose(world, yup.position_to_world(tuple(motive_rotated)), atol=1e-12)
        back = yup.quaternion_from_world(tuple(qw))
        np.testing.assert_allclose(back, quat.to_xyzw(q), atol=1e-15)
    zup = AxisConvention("z")
    assert zup.quaternion_to_world((0.1, 0.2, 0.3, 0.9)) == (0.9, 0.1, 0.2, 0.3)
    with pytest.raises(ValueError, match="up_axis"):
        AxisConvention("x")


def test_clock_sync_keeps_the_lowest_round_trip_sample():
    f = 3312787.0
    true_offset = 1234.5  # server seconds - local seconds
    sync = ClockSync(f)
    assert sync.to_local(0) is None
    for t0, rtt, asym in ((10.0, 0.004, 0.003), (10.1, 0.0005, 0.00025), (10.2, 0.010, 0.009)):
        server_rx = t0 + asym + true_offset  # the request took `asym` to arrive
        sync.add(t0, t0 + rtt, round(server_rx * f))
    est = sync.estimate()
    assert est.round_trip_s == pytest.approx(0.0005)
    assert est.offset_s == pytest.approx(true_offset, abs=0.00026)
    assert sync.to_local(round((11.0 + true_offset) * f)) == pytest.approx(11.0, abs=0.0003)
    sync.add(20.0, 19.0, 0)  # negative round trip: rejected
    assert sync.rejected == 1


def test_body_health_counts_drops_order_and_tracking():
    t = BodyTracker(2, "cf1")
    now = 0.0
    for frame in range(100, 220):
        if frame in (150, 151, 152):  # three frames lost
            continue
        now = (frame - 100) / 120.0
        assert t.accept(frame)
        t.update(frame, now, tracking_valid=frame < 200, latency_ms=5.0)
    assert not t.accept(210)  # older than the last: out of order
    h = t.snapshot(now)
    assert h.dropped == 3 and h.out_of_order == 1
    assert h.rate_hz == pytest.approx(120.0, rel=0.05)
    assert h.tracking_lost == 1 and not h.tracking_valid
    assert t.snapshot(now + 5.0).rate_hz == 0.0  # silent for 5 s
