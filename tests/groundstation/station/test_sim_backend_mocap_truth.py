"""The simulated back end's mocap frames carry the world's truth at their own mid-exposure, for every
body, whatever step the world is at when the frame is built (lockstep: the test sets the pacer's
anchor and builds the frames itself, no wall clock)."""

from __future__ import annotations

import numpy as np
import pytest

from groundstation.config.station_config import parse_config
from groundstation.drivers.optitrack_natnet.axes import AxisConvention
from groundstation.drivers.optitrack_natnet.natnet_codec import decode_frame
from groundstation.station.sim_backend import SimulatedBackEnd

NOISE_BOUND_M = 1.2e-3
"""Six standard deviations of the simulated Motive's position noise (0.2 mm) per axis."""
NOISE_BOUND_RAD = 0.012
"""Its attitude noise (2 mrad per axis) as a rotation angle, with room (six sigma per axis)."""


def _config():
    return parse_config({
        "drones": [{"name": f"cf{k + 1}", "uri": f"sim://cf{k + 1}", "start": [0.8 * k - 0.4, 0.0, 0.0],
                    "trajectory": {"kind": "hover", "duration_s": 5.0}} for k in range(2)],
        "outputs": {"rerun": "none"},
        "api": {"command_endpoint": "tcp://127.0.0.1:*", "publish_endpoint": "tcp://127.0.0.1:*"},
    }, "<test>", name="test")


@pytest.mark.parametrize("behind_steps", [1, 3])
def test_a_frame_carries_each_bodys_truth_at_its_mid_exposure(behind_steps):
    """Two drones thrown in different directions (2-3 m/s, motors off); a frame whose mid-exposure
    falls ``behind_steps`` ms after the world's newest step (the world a step or a few behind the
    clock, as in real time) must carry each body's position at that exposure: the world stepped
    on to it afterwards is the truth. Before, a frame carried the newest step's poses: 2.5-10 mm
    off at these speeds, five to twenty times the mocap noise the station's filter expects."""
    backend = SimulatedBackEnd(_config(), 0, 0)
    server, world, motive = backend.server, backend.world, backend.motive
    try:
        velocities = ([2.0, -1.0, 0.5], [-1.5, 2.0, -1.0])
        rates = ([0.0, 0.0, 8.0], [6.0, 0.0, 0.0])             # a fast yaw, a fast roll [rad/s]
        for i, (v, w) in enumerate(zip(velocities, rates, strict=True)):
            world.fleet.set_state(i, position=[0.8 * i - 0.4, 0.0, 2.0], velocity=v, angular_velocity=w)
        # the pacer's schedule from clock time 0 (the world's steps from now on due 1 ms apart)
        server._anchor, server._anchor_steps = 0.0, world.step_count
        server._advance(5)
        exposure = (5 + behind_steps) * world.dt      # the clock time of a step not yet run
        motive._make_frame(exposure)
        _, _, datagram = motive._outbox[-1]
        frame = decode_frame(datagram, motive.version)
        server._advance(behind_steps)                 # the world reaches the exposure's time
        truth, truth_q = world.poses()
        axes = AxisConvention(motive.config.up_axis)
        got = {rb.id: np.array(axes.position_to_world(rb.position)) for rb in frame.rigid_bodies}
        got_q = {rb.id: np.array(axes.quaternion_to_world(rb.quaternion_xyzw)) for rb in frame.rigid_bodies}
        assert sorted(got) == [1, 2]
        for i in range(2):
            err = np.abs(got[i + 1] - truth[i])
            assert err.max() < NOISE_BOUND_M, (
                f"body {i + 1}: frame {got[i + 1]} vs truth at its exposure {truth[i]} "
                f"({1e3 * err.max():.2f} mm off)")
            q = got_q[i + 1] / np.linalg.norm(got_q[i + 1])
            angle = 2.0 * np.arccos(min(1.0, abs(float(q @ truth_q[i]))))
            assert angle < NOISE_BOUND_RAD, f"body {i + 1}: attitude {1e3 * angle:.1f} mrad off its truth"
    finally:
        server.close()
        motive.close()
