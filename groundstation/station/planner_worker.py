"""Where the MPC planners run: inline in the loop, or in a worker process on the second core.

Each pipeline submits a plan request on its planner tick k and applies the solution on its next
tick k+1, in both modes, so the two give the same commands for the same inputs: the velocity
command u(k) of (6.1) then starts one control period (10 ms) after the state it was planned from,
against a planner sample time T_s of 100 ms. Inline, the plan is computed at submit time;
in the worker, while the loop runs the other drones' ticks, so that ten drones' planners (one plan
per control tick, staggered) do not share the loop's core with their estimators and controllers.

The worker keeps one :class:`~groundstation.planning.mpc.obstacle_mpc.ObstacleMpc` per drone, built
from the same configuration as the pipeline's own and fed the same sequence of requests, so its warm
starts and model match, and its own :class:`~groundstation.planning.scene.agent_board.AgentBoard`,
fed every state the station's board accepts in the order it accepts them (one pipe, first in first
out), so that the other drones' predictions it computes for a plan are the ones the station's board
would give. It plans with the inline planner's code (planning/mpc/fleet_planner.py,
``DronePlanner``): the agents' predictions and the choice of what is within reach happen there, on
the worker's core. Obstacles and geofence planes travel once per change (the planner
caches their arrays while the same objects come back).

Failure is always a plan the pipeline can use: a reply that does not come within
``timeout_s`` gives a brake-to-hover fallback with the reason (and the late reply is dropped); a
worker that dies, or stops reading its requests (stopped, hung: its pipe stays full for
``timeout_s``), is reported once and the pipelines plan inline from then on. Nothing the station
does waits on the worker without a bound: a send waits at most ``timeout_s`` for room in the pipe,
a reply at most ``timeout_s``, the start-up :data:`STARTUP_TIMEOUT_S`, the close a few seconds.

The worker ends with the station: it exits at its pipe's end of file (the station gone, however it
went), and on Linux the kernel kills it when the station dies (:func:`end_with_parent`).
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import math
import multiprocessing
import os
import select
import signal
import sys
import time

from groundstation.planning.mpc.fleet_planner import DronePlanner, PlanRequest
from groundstation.planning.mpc.obstacle_mpc import ObstacleMpc, ObstacleSolution
from groundstation.planning.scene.agent_board import AgentBoard, AgentBoardConfig
from groundstation.planning.scene.obstacles import AgentState, Ellipsoid, Plane

_log = logging.getLogger(__name__)

STARTUP_TIMEOUT_S = 60.0
"""The worker imports numpy, scipy and OSQP: a few seconds on a cold, busy machine."""
_PR_SET_PDEATHSIG = 1
"""prctl(2) option: the signal this process gets when its parent dies (linux/prctl.h)."""


def end_with_parent(parent_pid: int | None) -> None:
    """In a child process, at its start: have the kernel kill it (SIGKILL) when its parent dies,
    so that a station killed with ``kill -9`` leaves no simulator or planner running (Linux:
    prctl PR_SET_PDEATHSIG; other platforms skip this and rely on the child noticing its pipe's end
    of file). If the parent already died before this ran (``os.getppid()`` is no longer
    ``parent_pid``), the child exits at once.

    Linux counts as the parent the *thread* that started the child: the children here are started
    and stopped by one call (``run_realtime_sim``) or by the object that owns them, whose thread
    outlives them. A child started from a thread that then ends is killed with it (a planner worker:
    the pipelines then plan inline, as after any worker death)."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
                _log.warning("prctl(PR_SET_PDEATHSIG) failed: errno %d", ctypes.get_errno())
        except (OSError, AttributeError) as exc:   # no libc with prctl: the pipe's EOF still ends us
            _log.warning("prctl(PR_SET_PDEATHSIG) unavailable: %s", exc)
    if parent_pid is not None and os.getppid() != parent_pid:
        os._exit(0)


def wait_writable(fd: int, timeout_s: float) -> bool:
    """True when ``fd`` (a pipe or socket) has room to write, waiting at most ``timeout_s`` [s].
    On Windows a pipe handle cannot be polled: True (the send may then block, as it always did)."""
    if sys.platform == "win32":
        return True
    timeout_s = max(0.0, timeout_s)
    if hasattr(select, "poll"):
        poller = select.poll()
        poller.register(fd, select.POLLOUT)
        return bool(poller.poll(timeout_s * 1e3))
    return bool(select.select([], [fd], [], timeout_s)[1])


def _worker_main(conn, board_config: AgentBoardConfig, parent_pid: int | None = None) -> None:
    """The worker's loop: ("add", name, config, obstacle config, Λ_c), ("scene", name, obstacles,
    planes), ("agent", state, now) (the station's board accepted it), ("plan", request) answered
    with ("plan", name, sequence, solution) or ("error", name, sequence, text), ("batch", [those],
    handled in order), ("stop",). It ends
    at "stop", at the pipe's end of file, or when a reply cannot be sent: the station is gone."""
    end_with_parent(parent_pid)
    drones: dict[str, DronePlanner] = {}
    board = AgentBoard(board_config)
    try:
        conn.send(("ready",))
    except OSError:
        return
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg[0] == "stop":
            return
        for one in (msg[1] if msg[0] == "batch" else (msg,)):
            reply = _handle(one, drones, board)
            if reply is not None:
                try:
                    conn.send(reply)
                except OSError:      # the station closed its end (or died): nobody to plan for
                    return


def _handle(msg: tuple, drones: dict[str, DronePlanner], board: AgentBoard) -> tuple | None:
    """One request in the worker: the reply to a "plan", None for the others."""
    kind = msg[0]
    try:
        if kind == "agent":
            board.offer(msg[1], msg[2])
        elif kind == "plan":
            req: PlanRequest = msg[1]
            return ("plan", req.drone, req.sequence, drones[req.drone].solve(board, req))
        elif kind == "add":
            _, name, config, obstacle_config, lambda_c = msg
            drones[name] = DronePlanner(ObstacleMpc(config, obstacle_config, lambda_c))
        elif kind == "scene":
            _, name, obstacles, planes = msg
            drones[name].obstacles, drones[name].planes = obstacles, planes
    except Exception as exc:   # a bad message must not end the worker (the loop falls back)
        if kind != "plan":
            _log.error("planner worker: %s failed: %s", kind, exc)
            return None
        return ("error", msg[1].drone, msg[1].sequence, f"{type(exc).__name__}: {exc}")
    return None


class PlannerProcess:
    """Plans in one worker process (module docstring). ``timeout_s`` is how long :meth:`collect`
    waits for a reply on top of the tick that passed since the submit: one control period in
    real time; lockstep (no real-time budget) waits as long as a plan takes."""

    process = True

    def __init__(self, board: AgentBoard, timeout_s: float = 0.01, tick_wait_s: float | None = None) -> None:
        self.board = board
        self.timeout_s = float(timeout_s)
        self.tick_wait_s = tick_wait_s
        """The longest the loop waits for replies in one fleet tick, all drones together [s] (None: as
        long as a reply's deadline allows). A reply not in by then is asked for again on the next
        tick, until its deadline: a late worker never stalls the loop for a period per drone
        (measured, 8 drones: 50-90 ms without a datagram read, every drone's mocap lost)."""
        self._budget_s = math.inf if tick_wait_s is None else float(tick_wait_s)
        self._submitted: dict[str, tuple[int, float]] = {}
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(target=_worker_main, args=(child, board.config, os.getpid()),
                                 name="planner-worker", daemon=True)
        self._proc.start()
        child.close()
        try:
            if not self._conn.poll(STARTUP_TIMEOUT_S):
                raise RuntimeError(f"planner worker did not start within {STARTUP_TIMEOUT_S:g} s")
            self._conn.recv()
        except (EOFError, OSError, RuntimeError) as exc:
            self._proc.join(timeout=5.0)
            self._conn.close()
            raise RuntimeError(
                f"planner worker exited (code {self._proc.exitcode}) before it started ({exc!r}); a script "
                'that flies needs an `if __name__ == "__main__":` guard (multiprocessing spawn)') from None
        self.alive = True
        self.late = 0
        """Plans that missed ``timeout_s`` (a brake-to-hover fallback each)."""
        self.dead_reason = ""
        self._replies: dict[str, tuple] = {}
        self._queued: list[tuple] = []
        """Board updates not sent yet (:meth:`_on_agent`), in the order the board accepted them."""
        # the worker's board mirrors this one: every state accepted from now on, and those held now
        for state in board.stored_states():
            self._send(("agent", state, state.stamp_s))
        board.listeners.append(self._on_agent)

    def _on_agent(self, state: AgentState, now_s: float) -> None:
        # queued: sent with the next request or at the end of the fleet's tick (:meth:`flush`), in
        # one write. One write per accepted state woke the worker on the loop's core each time
        # (measured, 10 drones: a twentieth of the loop's time in the pipe's sends)
        self._queued.append(("agent", state, now_s))

    def flush(self) -> None:
        """Send the queued board updates (the fleet shell calls it after every tick), and give the
        next tick its wait for replies (``tick_wait_s``)."""
        self._budget_s = math.inf if self.tick_wait_s is None else float(self.tick_wait_s)
        self._send_queued()

    def _send_queued(self) -> None:
        if self._queued:
            queued, self._queued = self._queued, []
            self._send(("batch", queued))

    @property
    def pid(self) -> int | None:
        """The worker's process id (None before it started)."""
        return self._proc.pid

    def _send(self, msg: tuple) -> bool:
        if not self.alive:
            return False
        try:
            # a worker that stopped reading (SIGSTOP, a hang) fills the pipe; a blocking send would
            # then stop the control loop for good: wait for room at most timeout_s, then give up
            if not wait_writable(self._conn.fileno(), self.timeout_s):
                self._died(f"the worker has not read its requests for {self.timeout_s * 1e3:.0f} ms "
                           "(stopped or hung)")
                return False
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
        self._send_queued()
        self._send(("add", name, mpc.config, mpc.oc, tuple(float(x) for x in mpc.lambda_c)))

    def set_scene(self, name: str, obstacles: tuple[Ellipsoid, ...], planes: tuple[Plane, ...]) -> None:
        self._send_queued()          # in order, without giving the tick a new wait
        self._send(("scene", name, obstacles, planes))

    def submit(self, req: PlanRequest) -> bool:
        """False if the worker is gone (the caller then plans inline). The queued board updates go in
        the same write, first: the worker's board is then the station's as the request was made."""
        queued, self._queued = self._queued, []
        self._submitted[req.drone] = (req.sequence, time.monotonic())
        return self._send(("batch", [*queued, ("plan", req)]))

    def collect(self, name: str, sequence: int) -> ObstacleSolution | str | None:
        """The solution of request ``sequence`` of drone ``name``, the reason there is none, or None:
        not in yet, and its deadline (the tick since the submit and ``timeout_s`` more) not passed,
        but this tick's wait (``tick_wait_s``) spent: ask again on the next tick."""
        deferrable = self.tick_wait_s is not None
        seq_at = self._submitted.get(name)
        if deferrable and seq_at is not None and seq_at[0] == sequence:
            deadline = seq_at[1] + 2.0 * self.timeout_s
        else:   # one wait of timeout_s, now
            deadline = time.monotonic() + self.timeout_s
        while True:
            got = self._replies.pop(name, None)
            if got is not None and got[0] == sequence:
                return got[1]
            now = time.monotonic()
            wait = max(deadline - now, 0.0)
            if deferrable:
                wait = min(wait, max(self._budget_s, 0.0))
            try:
                ready = self._conn.poll(wait)
                self._budget_s -= time.monotonic() - now
                if not ready:
                    if deferrable and time.monotonic() < deadline:
                        return None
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
        with contextlib.suppress(ValueError):
            self.board.listeners.remove(self._on_agent)
        if getattr(self, "alive", False):
            self._send(("stop",))
        self.alive = False
        self._proc.join(timeout=2.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=2.0)
        self._conn.close()
