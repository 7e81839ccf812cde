"""The mocap jump gate: a marker swap is refused, a drift (the KF's model wrong) is not."""

from __future__ import annotations

import math

import pytest

from groundstation.core.mocap_jump_gate import ACCEPT_AFTER_S, POSE_JUMP_M, SPEED_ALLOWANCE_MPS, MocapJumpGate

RATE_HZ = 100.0


def _stream(gate: MocapJumpGate, t0: float, seconds: float, position, velocity=(0.0, 0.0, 0.0)):
    """Feed poses at 100 Hz along a straight line; the verdicts."""
    out = []
    n = round(seconds * RATE_HZ)
    for k in range(n):
        t = t0 + k / RATE_HZ
        dt = t - t0
        p = tuple(position[i] + velocity[i] * dt for i in range(3))
        out.append((t, gate.check(t, p)))
    return out


def test_a_smooth_flight_and_a_hard_sink_are_all_on_the_drone():
    gate = MocapJumpGate()
    # 2 m/s across the room, then a sink that accelerates at 8 m/s² (a drone falling out of the sky)
    verdicts = [v for _, v in _stream(gate, 0.0, 2.0, (-2.0, 0.0, 1.0), (2.0, 0.0, 0.0))]
    for k in range(60):
        t = 2.0 + k / RATE_HZ
        tau = k / RATE_HZ
        verdicts.append(gate.check(t, (2.0, 0.0, 1.0 - 4.0 * tau * tau)))
    assert all(v.on_drone for v in verdicts)
    assert not any(v.jumped for v in verdicts)


def test_a_marker_swap_is_refused_and_the_swap_back_is_the_drone_again():
    gate = MocapJumpGate()
    _stream(gate, 0.0, 1.0, (0.5, 0.0, 0.8), (0.3, 0.0, 0.0))
    swapped = []
    for k in range(60):                     # 0.6 s reported 0.3 m to the side, still moving
        t = 1.0 + k / RATE_HZ
        swapped.append(gate.check(t, (0.5 + 0.3 * t, -0.3, 0.8)))
    assert swapped[0].jumped and not swapped[0].on_drone
    assert not any(v.on_drone for v in swapped)
    assert swapped[-1].offset_m == pytest.approx(0.3, abs=0.02)
    back = gate.check(1.6, (0.5 + 0.3 * 1.6, 0.0, 0.8))
    assert back.on_drone and back.jumped
    assert gate.on_drone


def test_a_step_below_the_threshold_is_not_a_jump():
    gate = MocapJumpGate()
    _stream(gate, 0.0, 0.5, (0.0, 0.0, 1.0))
    assert gate.check(0.5, (0.03, 0.0, 1.0)).on_drone   # 3 cm in one frame: jitter, a bump


@pytest.mark.parametrize("rate_hz", [100.0, 120.0])
def test_a_tenth_of_a_metre_in_one_frame_is_a_jump(rate_hz):
    # a 0.1 m marker swap passes a 0.1 m + 1 m/s × dt gate and is flown (the KF, restarted on the
    # wrong poses, puts the drone 0.1 m off its track); a drone can move about 1 mm
    # off its straight line in a frame, so 0.1 m is a swap, at either of Motive's usual rates
    gate = MocapJumpGate()
    dt = 1.0 / rate_hz
    for k in range(50):
        gate.check(k * dt, (0.3 * k * dt, 0.0, 0.8))
    t = 50 * dt
    verdict = gate.check(t, (0.3 * t, -0.1, 0.8))
    assert verdict.jumped and not verdict.on_drone
    assert verdict.offset_m == pytest.approx(0.1, abs=0.005)
    assert POSE_JUMP_M + SPEED_ALLOWANCE_MPS * dt < 0.1


def test_real_time_arrival_jitter_at_flying_speed_is_not_a_jump():
    # poses stamped on arrival on a loaded station: a 60 ms stall, then the queued frames within
    # 0.1 ms of each other, while the drone flies at 1.5 m/s (1.5 the planner's limit); Motive's
    # frames are 8.3 ms apart
    gate = MocapJumpGate()
    v, period = 1.5, 1.0 / 120.0
    frames = [(k * period, (v * k * period, 0.0, 0.8)) for k in range(240)]
    arrival, out = 0.0, []
    for k, (t_motive, p) in enumerate(frames):
        if k in (60, 150):
            arrival += 0.06                                   # the loop stalls
        elif k in range(61, 68) or k in range(151, 158):
            arrival += 1e-4                                   # the queued frames, bunched
        else:
            arrival = max(arrival + 1e-4, t_motive + 0.002)   # on time, 2 ms late
        out.append(gate.check(arrival, p))
    assert all(verdict.on_drone for verdict in out)
    assert not any(verdict.jumped for verdict in out)


def test_after_a_dropout_the_first_pose_is_taken_wherever_it_is():
    gate = MocapJumpGate()
    _stream(gate, 0.0, 0.5, (0.0, 0.0, 1.0))
    verdict = gate.check(1.0, (0.6, 0.0, 0.4))          # 0.5 s without poses: the drone moved
    assert verdict.on_drone and not verdict.jumped


def test_a_stream_off_the_track_for_long_is_taken_as_the_truth():
    gate = MocapJumpGate()
    _stream(gate, 0.0, 0.5, (0.0, 0.0, 1.0))
    verdicts = [v for _, v in _stream(gate, 0.5, ACCEPT_AFTER_S + 0.2, (1.0, 0.0, 1.0))]
    accepted = [i for i, v in enumerate(verdicts) if v.accepted_jump]
    assert len(accepted) == 1
    first = accepted[0]
    assert first == pytest.approx(ACCEPT_AFTER_S * RATE_HZ, abs=1)
    assert not any(v.on_drone for v in verdicts[:first])
    assert all(v.on_drone for v in verdicts[first:])


@pytest.mark.parametrize("name", ["jump_m", "speed_allowance_mps", "max_compare_gap_s", "accept_after_s"])
@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, math.inf])
def test_bad_settings_are_refused_by_name(name, value):
    with pytest.raises(ValueError, match=name):
        MocapJumpGate(**{name: value})
