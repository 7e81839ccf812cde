"""Where the MPC planners run: inline in the loop, or in a worker process on the second core.

Each pipeline submits a plan request on its planner tick k and applies the solution on its next
tick k+1, in both modes, so the two give the same commands for the same inputs: the velocity
command u(k) of (6.1) then starts one control period (10 ms) after the state it was planned from,
against a planner sample time T_s of 100 ms. Inline, the plan is computed at submit time;
in the worker, while the loop runs the other drones' ticks, so that ten drones' planners (one plan
per control tick, staggered) do not share the loop's core with their estimators and controllers.

The worker keeps one :class:`~planning.obstacle_mpc.ObstacleMpc` per drone, built from the same
configuration as the pipeline's own and fed the same sequence of requests, so its warm starts and
model match. Obstacles and geofence planes travel once per change (the planner caches their arrays
while the same objects come back); each request names the ones within reach by index.

Failure is always a plan the pipeline can use: a reply that does not come within
``timeout_s`` gives a brake-to-hover fallback with the reason (and the late reply is dropped); a
worker that dies is reported once and the pipelines plan inline from then on.
"""

from __future__ import annotations

import logging
import multiprocessing
import time
from dataclasses import dataclass

import numpy as np

from planning.obstacle_mpc import ObstacleMpc, ObstacleSolution
from planning.obstacles import Ellipsoid, Plane

_log = logging.getLogger(__name__)

STARTUP_TIMEOUT_S = 60.0
"""The worker imports numpy, scipy and OSQP: a few seconds on a cold, busy machine."""


@dataclass(frozen=True)
class PlanRequest:
    """One plan: :meth:`ObstacleMpc.solve`'s arguments, with the scene by index.

    ``state`` [P; V] [m, m/s] and ``previous_command`` u(k−1) [m/s], world frame; ``reference``
    (H_p+1, 6); ``ellipsoid_ids``/``plane_ids`` index the drone's scene (:meth:`set_scene`);
    ``lambda_c`` the model the plan must use (6.2); ``sequence`` numbers the drone's requests."""

    drone: str
    sequence: int
    state: np.ndarray
    previous_command: np.ndarray
    reference: np.ndarray
    ellipsoid_ids: tuple[int, ...]
    plane_ids: tuple[int, ...]
    agents: tuple
    self_radius_m: float
    lambda_c: tuple[float, float, float]


def _solve(mpc: ObstacleMpc, scene: tuple[tuple[Ellipsoid, ...], tuple[Plane, ...]],
           req: PlanRequest) -> ObstacleSolution:
    if tuple(float(x) for x in mpc.lambda_c) != req.lambda_c:
        mpc.set_model(req.lambda_c)
    ellipsoids, planes = scene
    return mpc.solve(req.state, req.previous_command, req.reference,
                     ellipsoids=tuple(ellipsoids[i] for i in req.ellipsoid_ids),
                     agents=req.agents, planes=tuple(planes[i] for i in req.plane_ids),
                     self_radius_m=req.self_radius_m)


class InlinePlanner:
    """Plans in the caller's thread with the pipeline's own planner object (lockstep, 1 drone)."""

    process = False

    def __init__(self) -> None:
        self._mpcs: dict[str, ObstacleMpc] = {}
        self._scenes: dict[str, tuple] = {}
        self._results: dict[str, tuple[int, ObstacleSolution]] = {}

    def register(self, name: str, mpc: ObstacleMpc) -> None:
        self._mpcs[name] = mpc

    def set_scene(self, name: str, ellipsoids: tuple[Ellipsoid, ...], planes: tuple[Plane, ...]) -> None:
        self._scenes[name] = (ellipsoids, planes)

    def submit(self, req: PlanRequest) -> None:
        self._results[req.drone] = (req.sequence, _solve(self._mpcs[req.drone], self._scenes[req.drone], req))

    def collect(self, name: str, sequence: int) -> ObstacleSolution | str:
        seq, sol = self._results.pop(name, (-1, None))
        return sol if seq == sequence and sol is not None else f"no plan {sequence} was submitted"

    def close(self) -> None:
        self._results.clear()


def _worker_main(conn) -> None:
    """The worker's loop: ("add", name, config, obstacle config, Λ_c), ("scene", name, ellipsoids,
    planes), ("plan", request) answered with ("plan", name, sequence, solution) or ("error", name,
    sequence, text), ("stop",)."""
    mpcs: dict[str, ObstacleMpc] = {}
    scenes: dict[str, tuple] = {}
    conn.send(("ready",))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        kind = msg[0]
        if kind == "stop":
            return
        try:
            if kind == "add":
                _, name, config, obstacle_config, lambda_c = msg
                mpcs[name] = ObstacleMpc(config, obstacle_config, lambda_c)
            elif kind == "scene":
                _, name, ellipsoids, planes = msg
                scenes[name] = (ellipsoids, planes)
            elif kind == "plan":
                req: PlanRequest = msg[1]
                conn.send(("plan", req.drone, req.sequence, _solve(mpcs[req.drone], scenes[req.drone], req)))
        except Exception as exc:   # a bad message must not end the worker (the loop falls back)
            if kind == "plan":
                conn.send(("error", msg[1].drone, msg[1].sequence, f"{type(exc).__name__}: {exc}"))
            else:
                _log.error("planner worker: %s failed: %s", kind, exc)


class PlannerProcess:
    """Plans in one worker process (module docstring). ``timeout_s`` is how long :meth:`collect`
    waits for a reply on top of the tick that passed since the submit: one control period in
    real time; lockstep (no real-time budget) waits as long as a plan takes."""

    process = True

    def __init__(self, timeout_s: float = 0.01) -> None:
        self.timeout_s = float(timeout_s)
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(target=_worker_main, args=(child,), name="planner-worker", daemon=True)
        self._proc.start()
        child.close()
        if not self._conn.poll(STARTUP_TIMEOUT_S):
            self.close()
            raise RuntimeError(f"planner worker did not start within {STARTUP_TIMEOUT_S:g} s")
        self._conn.recv()
        self.alive = True
        self.late = 0
        """Plans that missed ``timeout_s`` (a brake-to-hover fallback each)."""
        self.dead_reason = ""
        self._replies: dict[str, tuple] = {}

    def _send(self, msg: tuple) -> bool:
        if not self.alive:
            return False
        try:
            self._conn.send(msg)
            return True
        except (OSError, ValueError) as exc:
            self._died(f"send failed: {exc}")
            return False

    def _died(self, reason: str) -> None:
        if self.alive:
            self.alive = False
            self.dead_reason = reason
            _log.error("planner worker stopped (%s): the pipelines plan inline from now on", reason)

    def register(self, name: str, mpc: ObstacleMpc) -> None:
        self._send(("add", name, mpc.config, mpc.oc, tuple(float(x) for x in mpc.lambda_c)))

    def set_scene(self, name: str, ellipsoids: tuple[Ellipsoid, ...], planes: tuple[Plane, ...]) -> None:
        self._send(("scene", name, ellipsoids, planes))

    def submit(self, req: PlanRequest) -> bool:
        """False if the worker is gone (the caller then plans inline)."""
        return self._send(("plan", req))

    def collect(self, name: str, sequence: int) -> ObstacleSolution | str:
        """The solution of request ``sequence`` of drone ``name``, or the reason there is none."""
        deadline = time.monotonic() + self.timeout_s
        while True:
            got = self._replies.pop(name, None)
            if got is not None and got[0] == sequence:
                return got[1]
            remaining = deadline - time.monotonic()
            try:
                if not self._conn.poll(max(remaining, 0.0)):
                    self.late += 1
                    return f"planner worker late: no plan within {self.timeout_s * 1e3:.0f} ms"
                kind, drone, seq, payload = self._conn.recv()
            except (EOFError, OSError) as exc:
                self._died(f"connection lost: {exc!r}")
                return "planner worker stopped"
            answer = payload if kind == "plan" else f"planner worker error: {payload}"
            if drone == name and seq == sequence:
                return answer
            if drone != name:
                self._replies[drone] = (seq, answer)
            # else: a late reply to an older request of this drone: dropped

    def close(self) -> None:
        if getattr(self, "alive", False):
            self._send(("stop",))
        self.alive = False
        self._proc.join(timeout=2.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=2.0)
        self._conn.close()
