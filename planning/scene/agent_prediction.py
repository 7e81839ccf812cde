"""Other drones over the planner's horizon: the constant-velocity prediction (6.20)–(6.21) of an
:class:`~groundstation.planning.scene.obstacles.AgentState` with its growing constraint radius r_omin
(6.18) and cost threshold r_th (6.16), as the obstacle MPC (planning/mpc/obstacle_mpc.py) takes them
and the agent board (planning/scene/agent_board.py) makes them.

Pure: numpy only; positions in the world frame [m], times [s].
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from groundstation.planning.scene.obstacles import (
    SF_CONSTRAINT,
    SF_COST,
    AgentState,
    agent_radius,
    velocity_growth,
)

FloatArray = np.ndarray


@dataclass(frozen=True)
class AgentPrediction:
    """Another drone over the horizon: positions (H_p+1, 3) [m] at k..k+H_p, the constraint radius
    r_omin (6.18) and the cost threshold r_th (6.16) per step [m], both growing with its covariance."""

    positions: FloatArray
    constraint_radii: FloatArray
    cost_radii: FloatArray
    table: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # validated once here, at the edge, so that the planner's tick need not re-check each agent
        pos = np.asarray(self.positions, dtype=float)
        con = np.asarray(self.constraint_radii, dtype=float).reshape(-1)
        cost = np.asarray(self.cost_radii, dtype=float).reshape(-1)
        if pos.ndim != 2 or pos.shape[1] != 3 or con.shape != (pos.shape[0],) or cost.shape != con.shape:
            raise ValueError("agent prediction needs positions (n, 3) and radii (n,), got "
                             f"{pos.shape}, {con.shape}, {cost.shape}")
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(con)) and np.all(np.isfinite(cost))):
            raise ValueError("agent prediction positions and radii must be finite")
        if np.min(con) <= 0 or np.any(cost < con):
            raise ValueError("agent prediction radii must be > 0 m with the cost radius at least the "
                             "constraint radius (sf_cost >= sf_con)")
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "constraint_radii", con)
        object.__setattr__(self, "cost_radii", cost)
        # [position, constraint radius, cost radius] per step: one array for the planner's tick
        object.__setattr__(self, "table", np.column_stack((pos, con, cost)))

    @classmethod
    def _checked(cls, positions: FloatArray, constraint_radii: FloatArray,
                 cost_radii: FloatArray, table: FloatArray | None = None) -> AgentPrediction:
        """An instance from arrays already checked as :meth:`__post_init__` would (shapes, finite,
        radii): :func:`predict_agents`, which checks all agents at once (and stacks their tables
        at once: ``table``, the three side by side)."""
        self = object.__new__(cls)
        self.__dict__.update(positions=positions, constraint_radii=constraint_radii, cost_radii=cost_radii,
                             table=np.column_stack((positions, constraint_radii, cost_radii))
                             if table is None else table)
        return self

    @classmethod
    def from_state(cls, agent: AgentState, sample_time_s: float, horizon: int, self_radius_m: float,
                   sf_con: float = SF_CONSTRAINT, sf_cost: float = SF_COST,
                   age_s: float = 0.0, velocity_memory_s: float | None = None) -> AgentPrediction:
        """Constant-velocity prediction (6.20)–(6.21) from ``agent``, first brought forward by
        ``age_s`` (the message's age) so that index 0 is now; ``velocity_memory_s``: see
        groundstation.planning.scene.obstacles.velocity_growth (None: the thesis's growth)."""
        pos, sig3 = agent.predict(sample_time_s, horizon, max(float(age_s), 0.0), velocity_memory_s)
        return cls(pos, agent_radius(sig3, agent.half_size_m, self_radius_m, sf_con),
                   agent_radius(sig3, agent.half_size_m, self_radius_m, sf_cost))


def predict_agents(agents: Sequence[AgentState], ages_s: Sequence[float], sample_time_s: float,
                   horizon: int, self_radius_m: float, sf_con: float = SF_CONSTRAINT,
                   sf_cost: float = SF_COST,
                   velocity_memory_s: float | None = None) -> list[AgentPrediction | None]:
    """:meth:`AgentPrediction.from_state` for many agents at once (one numpy chain instead of one
    per agent: the per-agent calls were a third of a plan with eight neighbours). Each state is
    brought forward by its age (clipped at 0). An agent whose prediction is not finite gets None
    (the caller drops and counts it); the others are checked as the constructor would."""
    k = len(agents)
    if k == 0:
        return []
    ages = np.maximum(np.asarray(ages_s, float).reshape(k), 0.0)
    p0 = np.array([a.position for a in agents], float)
    v0 = np.array([a.velocity for a in agents], float)
    c = np.array([a.covariance for a in agents], float)
    half = np.array([a.half_size_m for a in agents], float)
    tau = ages[:, None] + sample_time_s * np.arange(horizon + 1)[None, :]            # (k, H+1)
    pos = p0[:, None, :] + tau[:, :, None] * v0[:, None, :]                            # (k, H+1, 3)
    g = velocity_growth(tau, velocity_memory_s)                                         # τ in (6.21)
    cpp = (c[:, None, 0:3, 0:3] + g[:, :, None, None] * (c[:, 0:3, 3:6] + c[:, 3:6, 0:3])[:, None]
           + (g**2)[:, :, None, None] * c[:, None, 3:6, 3:6])                            # (6.21)
    sig3 = 3.0 * np.sqrt(np.maximum(np.linalg.eigvalsh(cpp)[..., -1], 0.0))            # (k, H+1)
    base = half[:, None] + sig3 + self_radius_m
    con, cost = sf_con * base, sf_cost * base                                          # (6.18), (6.16)
    ok = (np.isfinite(pos).all(axis=(1, 2)) & np.isfinite(base).all(axis=1)
          & (con.min(axis=1) > 0.0) & (cost >= con).all(axis=1))
    tables = np.concatenate((pos, con[:, :, None], cost[:, :, None]), axis=2)          # (k, H+1, 5)
    checked = AgentPrediction._checked
    return [checked(pos[i], con[i], cost[i], tables[i]) if good else None
            for i, good in enumerate(ok.tolist())]
