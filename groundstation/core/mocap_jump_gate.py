"""A gate on the mocap stream of one rigid body: a pose that *jumps* is not the drone.

Not in the thesis. The position KF's own gate (control/estimation/position_kf.py, NIS > ``gate_chi2``) cannot
tell the two ways a pose can disagree with the filter:

* **A jump** (a marker swap, a reflection taken for a marker, a body re-fitted onto the wrong
  markers): the reported position steps from one frame to the next by far more than the drone can
  move in a frame period, then continues from the wrong place, and often steps back. The drone did
  not move; its estimate must not follow.
* **A drift** (the filter's model (5.2) is wrong: a payload, a sagging battery, a thrust the motors
  did not give, a touchdown): consecutive poses are continuous, only the filter's prediction is
  off. These poses are the truth, and refusing them (measured: 0.5 s while a drone with a payload
  and a sagged battery sank 0.3 m) flies the controller on a fiction.

So the gate compares each pose with the previous one: a step of more than
``jump_m + speed_allowance_mps · Δt`` beyond where the last velocity carries it is a jump. It keeps
the sum of the jumps since the stream was last on the drone: a pose is *on* the drone when that sum
is within ``jump_m`` (a swap and its swap back cancel), and *off* otherwise. Poses further apart
than ``max_compare_gap_s`` are not compared (a dropout: the drone moved meanwhile) and restart the
sum. A stream off the drone for ``accept_after_s`` is taken as the truth from then on: a rigid body
really moved (re-defined in Motive), or the gate misjudged; refusing it forever would keep a landed
drone from ever being ready again, and the mocap-lost failsafe has flown the drone down meanwhile.

Pure: no clock, no I/O. All times are the poses' own [s]; positions [m], in the world frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

POSE_JUMP_M = 0.05
"""A step this far [m] beyond the last velocity's reach in one frame is a jump.

What a Crazyflie can do between two frames (8.3-10 ms at 120-100 Hz): off the straight line its
last velocity carries it along, ½ a Δt² ≈ 1 mm even at 2 g (its thrust-to-weight is about 2).
What the gate must still pass is the timing: a real-time pose is stamped on its arrival, and the
arrival jitter (a few ms; up to about 10 ms on a loaded machine) moves its expected place by
v · jitter, 1 cm at the planner's 1 m/s and 3 cm at 3 m/s. 5 cm keeps that margin (and the
speed allowance adds 1 m/s times the gap, for a late pose), and refuses any step of 6 cm or more at
100 Hz (5.8 cm at 120 Hz). At 0.1 m a 0.1 m marker swap was flown: the KF refused the poses, was
restarted on the wrong one after ``KF_TRUST_MOCAP_AFTER`` of them and the drone was flown 0.1 m off
its track, 0.27 m from its reference (``bench faults``, mocap_glitch 0.1 m; 0.17 m clean). A
smaller offset than this threshold is still flown, at the cost of its size."""
SPEED_ALLOWANCE_MPS = 1.0
"""The velocity's error [m/s] allowed on top: a hard acceleration between two frames."""
MAX_COMPARE_GAP_S = 0.1
"""Poses further apart than this [s] are not compared (the stream had a gap)."""
ACCEPT_AFTER_S = 2.0
"""A stream off the drone this long [s] is taken as the truth (module docstring)."""
MIN_VELOCITY_GAP_S = 0.005
"""The velocity is taken from two poses at least this far apart [s] (real-time arrival bunching)."""


@dataclass(frozen=True)
class JumpVerdict:
    """What the gate made of one pose."""

    on_drone: bool
    """True: use the pose. False: it is off the drone (jumped away and not back)."""
    jumped: bool
    """This pose stepped (a jump away or back)."""
    accepted_jump: bool = False
    """A stream off the drone for ``accept_after_s`` was taken as the truth at this pose."""
    offset_m: float = 0.0
    """The size of the summed jumps [m] (0 on the drone)."""


class MocapJumpGate:
    """The jump gate of one rigid body (module docstring)."""

    def __init__(
        self,
        jump_m: float = POSE_JUMP_M,
        speed_allowance_mps: float = SPEED_ALLOWANCE_MPS,
        max_compare_gap_s: float = MAX_COMPARE_GAP_S,
        accept_after_s: float = ACCEPT_AFTER_S,
    ) -> None:
        for name, value in (("jump_m", jump_m), ("speed_allowance_mps", speed_allowance_mps),
                            ("max_compare_gap_s", max_compare_gap_s), ("accept_after_s", accept_after_s)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"MocapJumpGate: {name} must be finite and > 0, got {value!r}")
        self.jump_m = jump_m
        self.speed_allowance_mps = speed_allowance_mps
        self.max_compare_gap_s = max_compare_gap_s
        self.accept_after_s = accept_after_s
        self._last: tuple[float, tuple[float, float, float]] | None = None
        self._velocity = (0.0, 0.0, 0.0)
        self._offset = (0.0, 0.0, 0.0)
        """The sum of the jumps [m] since the stream was last on the drone."""
        self._off_since: float | None = None

    @property
    def on_drone(self) -> bool:
        """Whether the newest pose was on the drone."""
        return self._off_since is None

    def check(self, t: float, position: tuple[float, float, float]) -> JumpVerdict:
        """Judge a (finite, newer) pose at time ``t`` [s]; the gate's state moves on to it."""
        last = self._last
        self._last = (t, position)
        if last is None:
            return _ON
        t0, p0 = last
        dt = t - t0
        if not 0.0 < dt <= self.max_compare_gap_s:
            # a gap: the drone moved meanwhile, nothing to compare with; start afresh from here
            self._velocity = (0.0, 0.0, 0.0)
            self._back_on_drone()
            return _ON
        v = self._velocity
        sx, sy, sz = (position[0] - p0[0] - v[0] * dt, position[1] - p0[1] - v[1] * dt,
                      position[2] - p0[2] - v[2] * dt)
        jumped = math.hypot(sx, sy, sz) > self.jump_m + self.speed_allowance_mps * dt
        if jumped:
            # the velocity stays the one from before the step: it does not straddle a jump
            o = self._offset
            self._offset = (o[0] + sx, o[1] + sy, o[2] + sz)
        elif dt >= MIN_VELOCITY_GAP_S:
            self._velocity = ((position[0] - p0[0]) / dt, (position[1] - p0[1]) / dt,
                              (position[2] - p0[2]) / dt)
        if self._off_since is None and not jumped:
            return _ON                      # the common case: on the drone, and it stays there
        offset = math.hypot(*self._offset)
        if offset <= self.jump_m:
            self._back_on_drone()
            return _ON_JUMPED if jumped else _ON
        if self._off_since is None:
            self._off_since = t
        elif t - self._off_since >= self.accept_after_s:
            self._back_on_drone()
            return JumpVerdict(True, jumped, accepted_jump=True)
        return JumpVerdict(False, jumped, offset_m=offset)

    def _back_on_drone(self) -> None:
        self._offset = (0.0, 0.0, 0.0)
        self._off_since = None


_ON = JumpVerdict(True, False)
_ON_JUMPED = JumpVerdict(True, True)
