"""The (6.1) reference model: the position SMC's reference, driven by the planner's velocity command.

Per axis (SPEC §5.2, (6.1); the MPC's model of "position SMC + drone"):

    V̇_r = λ (u − V_r),   Ṗ_r = V_r

world frame, z up: P_r [m], V_r [m/s], the command u [m/s] (a velocity command), λ [1/s] the
reciprocal time constant (``planner.response_lambda``). The station integrates it exactly over one
control period with u held (the ZOH discretisation (6.2)–(6.3), planning/mpc/mpc_model.py
``discretise``), and its state with V̇_r = Λ (u − V_r) is the SMC's reference (P_d, V_d, V̇_d)
([A-34], at the control rate rather than held over the planner period): the drone is asked to
move as the planner's model predicts it will, so the plan and the flight agree.

Also here, the model's closed-form stop (:func:`stopping_point`), which the geofence brake uses to
tell whether a command can still stop inside the walls.

Pure: no clock, no I/O; it knows nothing of the station.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from groundstation.control.position.position_smc import PositionReference
from groundstation.planning.mpc.mpc_model import discretise


class ReferenceModel:
    """(6.1) per axis, integrated over ``control_period_s`` [s] per :meth:`step` (module docstring).

    State: :attr:`state` = [P_r; V_r] (6, world frame [m, m/s]) and :attr:`command`, the u [m/s]
    (3) it is driven by until it is given another (the planner's, or a pull past the planner)."""

    def __init__(self, response_lambda: Sequence[float], control_period_s: float) -> None:
        self.response_lambda: tuple[float, float, float] = tuple(float(x) for x in response_lambda)  # type: ignore[assignment]
        """Λ of (6.1) per axis [1/s]."""
        self._a, self._b = discretise(np.asarray(response_lambda, float), control_period_s)
        self.state = np.zeros(6)
        self.command = np.zeros(3)

    @property
    def position(self) -> np.ndarray:
        """P_r [m] (a view of the state)."""
        return self.state[0:3]

    @property
    def velocity(self) -> np.ndarray:
        """V_r [m/s] (a view of the state)."""
        return self.state[3:6]

    def reset(self, position: Sequence[float], velocity: Sequence[float]) -> None:
        """Start again at ``position`` [m] and ``velocity`` [m/s] (where the drone is), with u = 0."""
        self.state = np.concatenate([position, velocity])
        self.command = np.zeros(3)

    def pull_towards(self, position: Sequence[float], velocity: Sequence[float], gain_per_s: float,
                     limit_mps: float) -> None:
        """Drive the model straight at a reference, past the planner: u = V_ref + k (P_ref − P_r),
        each axis within ±``limit_mps`` (k [1/s]; on (6.1) the error then decays at min(k, λ))."""
        pull = np.asarray(velocity) + gain_per_s * (np.asarray(position) - self.state[0:3])
        self.command = np.clip(pull, -limit_mps, limit_mps)

    def step(self) -> PositionReference:
        """One control period on with u held; the SMC's reference (P_r, V_r, Λ (u − V_r)) at its end
        (yaw 0: the mission's yaw is added by the caller)."""
        # ndarray.dot: for these small 2-D-by-1-D products the same BLAS call as ``np.dot`` and ``@``
        # (PyArray_MatrixProduct2), without the module function's Python-level dispatch
        self.state = self._a.dot(self.state) + self._b.dot(self.command)
        shaped = self.state.tolist()
        p_r, v_r, u = shaped[0:3], shaped[3:6], self.command.tolist()
        lam = self.response_lambda
        a_r = (lam[0] * (u[0] - v_r[0]), lam[1] * (u[1] - v_r[1]), lam[2] * (u[2] - v_r[2]))
        return PositionReference(tuple(p_r), tuple(v_r), a_r, 0.0)


def stopping_point(p: float, v: float, u: float, lam: float, period_s: float, u_max: float) -> float:
    """Where one axis of (6.1) comes to rest [m]: from P_r = ``p`` [m], V_r = ``v`` [m/s], driven by
    ``u`` [m/s] for ``period_s`` [s] (the exact solution), then braking at the full command
    (u = −``u_max`` sign V), V̇ = λ (−u_max sign V − V), which stops after ln((|V| + u_max)/u_max)/λ
    having gone |V|/λ − u_max ln(1 + |V|/u_max)/λ further."""
    decay = math.exp(-lam * period_s)
    v1 = u + (v - u) * decay
    p1 = p + u * period_s + (v - u) * (1.0 - decay) / lam
    speed = abs(v1)
    return p1 + math.copysign(speed / lam - u_max * math.log1p(speed / u_max) / lam, v1)
