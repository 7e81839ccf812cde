"""The simulated world: N Crazyflies of the thesis's model, stepped in lockstep or in real time.

:class:`SimWorld` owns simulated time (an integer step count times the step h, so it never
drifts), the seeded random generator, the disturbances, and a
:class:`~groundstation.control.vehicle.quadrotor_fleet.
QuadrotorFleet` with the physics. It is advanced in one of two ways that share every line of the
physics:

* **lockstep**: :meth:`SimWorld.step` / :meth:`SimWorld.run_for` advance virtual time as fast as
  the CPU allows; deterministic for a given seed (bit-identical trajectories);
* **real time**: :class:`RealTimePacer` calls the same :meth:`SimWorld.step` as the monotonic
  clock advances, catching up in bounded batches when it falls behind.

The simulated Crazyflie firmware (motor outputs, battery) and the simulated Motive (poses) are
the world's clients; they read and write it through this API only.

The clock steps by h (1 ms), but the physics integrates each interval over which nothing changed
in one step, up to :attr:`WorldConfig.max_held_interval` (2 ms: the firmware's controller sets
the motors and its IMU reads the world every 2 ms), and earlier whenever the state is read or an
input changes, so that no reader ever sees a stale state. The disturbances are sampled on the
same grid (once per held interval).
"""

from __future__ import annotations

import copy
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from groundstation.control.parameter_error import ParameterError
from groundstation.control.vehicle.disturbances import Disturbance
from groundstation.control.vehicle.params import CrazyflieParams
from groundstation.control.vehicle.quadrotor_fleet import DroneState, QuadrotorFleet


@dataclass(frozen=True)
class WorldConfig:
    """Settings of the simulated world."""

    step: float = 1e-3
    """Physics step h [s] (default 1 ms = 1 kHz)."""
    integrator: str = "rk4"
    """``"rk4"`` or ``"rk5"`` (the thesis's fixed-step 5th order, [A-21])."""
    seed: int = 0
    """Seed of the world's random generator (gusts; later sensor noise)."""
    backend: str = "auto"
    """Physics kernel: ``"auto"``, ``"scalar"`` or ``"vector"``."""
    max_held_interval: float = 2e-3
    """Longest interval [s] over which inputs that did not change are integrated as one step
    (default 2 ms; at most 10 ms). The world's clock keeps its step (:attr:`step`, 1 ms): every
    step still advances :attr:`SimWorld.time`, but the physics integrates the interval since the
    last integration in one step of its length when it reaches this limit, or earlier when the
    state is read or an input (motor duty, battery voltage, external wrench, state) changes.
    The simulated firmware sets its motors on its 500 Hz controller ticks and samples the IMU
    every 2 ms, so 2 ms halves the cost of the physics at the integrator's step-size error (RK4
    over 2 ms; the rotors are solved exactly over any interval). It is rounded down to a whole
    number of steps, at least one: ``step`` (1 ms) integrates every step, exactly as before."""

    @property
    def held_steps(self) -> int:
        """:attr:`max_held_interval` in whole steps (rounded down, at least 1)."""
        return max(1, math.floor(self.max_held_interval / self.step * (1.0 + 1e-9)))

    def __post_init__(self) -> None:
        if (not isinstance(self.step, int | float) or isinstance(self.step, bool)
                or not math.isfinite(self.step) or self.step <= 0.0):
            raise ParameterError(
                f"world step must be a positive finite number of seconds, got {self.step!r}")
        held = self.max_held_interval
        if (not isinstance(held, int | float) or isinstance(held, bool) or not math.isfinite(held)
                or not 0.0 < held <= 0.01):
            raise ParameterError("max_held_interval must be a positive number of seconds, at most "
                                 f"0.01 s, got {held!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ParameterError(f"world seed must be a non-negative integer, got {self.seed!r}")


@dataclass(frozen=True)
class Pose:
    """Ground-truth pose of one drone at one instant (world frame Z up, SI, q scalar-first)."""

    time: float
    """Simulated time [s]."""
    index: int
    position: NDArray[np.float64]
    quaternion: NDArray[np.float64]


class SimWorld:
    """N simulated Crazyflies sharing one clock.

    Args:
        drones: the true plant parameters of each drone.
        config: step, integrator, seed and kernel.
        disturbances: external forces/torques over time (deep-copied, so they can be reused).
        initial_positions: (N, 3) start positions [m]; default: on the floor, 0.5 m apart in x.
        initial_yaws_rad: (N,) start headings [rad] about world z (level, at rest); default all 0
            (body x along world +x). Kept in :attr:`initial_yaws_rad` so that a simulated firmware
            can start its estimators at the heading it was switched on with.
    """

    def __init__(self, drones: Sequence[CrazyflieParams], config: WorldConfig | None = None,
                 disturbances: Sequence[Disturbance] = (),
                 initial_positions: ArrayLike | None = None,
                 initial_yaws_rad: ArrayLike | None = None) -> None:
        self.config = config or WorldConfig()
        self.fleet = QuadrotorFleet(drones, step=self.config.step,
                                    integrator=self.config.integrator,
                                    backend=self.config.backend,
                                    max_held_steps=self.config.held_steps,
                                    # a read from another thread (a status print beside the
                                    # real-time server's thread) may integrate pending steps:
                                    # never the same ones as a step in progress
                                    guard=threading.Lock())
        self.n = self.fleet.n
        for d in disturbances:
            if not isinstance(d, Disturbance):
                raise ParameterError(f"disturbance must be a Disturbance, got {d!r}")
            bad = [i for i in d.drones if not 0 <= i < self.n]
            if bad:
                raise ParameterError(f"disturbance acts on drones {bad}, but the world has "
                                     f"drones 0..{self.n - 1}")
        self.disturbances = tuple(copy.deepcopy(list(disturbances)))
        self.rng = np.random.default_rng(self.config.seed)
        self.step_count = 0
        # the duty last set per motor: rows of floats (the per-drone setters), or, after
        # set_motor_duty_trusted_all, None and the array _duty_all (made rows when next needed)
        self._duty_rows: list[list[float]] | None = [[0.0, 0.0, 0.0, 0.0] for _ in range(self.n)]
        self._duty_all = np.zeros((self.n, 4))
        if initial_positions is None:
            start = np.zeros((self.n, 3))
            start[:, 0] = 0.5 * np.arange(self.n)
        else:
            start = np.asarray(initial_positions, dtype=np.float64)
            if start.shape != (self.n, 3) or not np.all(np.isfinite(start)):
                raise ParameterError(
                    f"initial_positions must be {self.n}x3 finite numbers, got shape {start.shape}")
        if initial_yaws_rad is None:
            yaws = np.zeros(self.n)
        else:
            try:
                yaws = np.asarray(initial_yaws_rad, dtype=np.float64)
            except (TypeError, ValueError):
                raise ParameterError(f"initial_yaws_rad must be {self.n} finite numbers [rad], "
                                     f"got {initial_yaws_rad!r}") from None
            if yaws.shape != (self.n,) or not np.all(np.isfinite(yaws)):
                raise ParameterError(f"initial_yaws_rad must be {self.n} finite numbers [rad], "
                                     f"got {initial_yaws_rad!r}")
        self.initial_yaws_rad: tuple[float, ...] = tuple(float(y) for y in yaws)
        """Start heading of each drone [rad] about world z (what its onboard estimators start at)."""
        for i in range(self.n):
            half = 0.5 * self.initial_yaws_rad[i]
            self.fleet.set_state(i, position=start[i],
                                 quaternion=(math.cos(half), 0.0, 0.0, math.sin(half)))

    # ------------------------------------------------------------------ time

    @property
    def dt(self) -> float:
        """Physics step h [s]."""
        return self.fleet.step_size

    @property
    def time(self) -> float:
        """Simulated time [s] = step count × h (exact, no accumulated rounding)."""
        return self.step_count * self.fleet.step_size

    def step(self, count: int = 1) -> None:
        """Advance ``count`` physics steps with the current motor inputs (lockstep).

        Disturbances are inputs held like the motors: each is sampled once per held interval of
        :attr:`WorldConfig.max_held_interval` on the world's own grid (at the steps that are whole
        multiples of :attr:`WorldConfig.held_steps`, ``t = k·M·h``, for ``dt = M·h``), whoever
        reads the state in between; with ``max_held_interval = step`` that is every step, as
        before. A wrench that does not change (a :class:`ConstantWrench` inside its window) costs
        no integration; a :class:`Gust` draws once per held interval (its Ornstein-Uhlenbeck
        discretisation is exact for any dt, so its statistics do not change)."""
        if not isinstance(count, int | np.integer) or count < 0:
            raise ParameterError(f"step count must be a non-negative integer, got {count!r}")
        count = int(count)
        if not self.disturbances:
            self.fleet.step(count)
            self.step_count += count
            return
        held = self.config.held_steps
        while count > 0:
            phase = self.step_count % held
            if phase == 0:
                self._apply_disturbances(held * self.dt)
            run = min(count, held - phase)
            self.fleet.step(run)
            self.step_count += run
            count -= run

    def _apply_disturbances(self, dt: float) -> None:
        """Sample every disturbance at the current time for an interval of ``dt`` [s] and set the
        sum as the fleet's external wrench."""
        t = self.time
        force = np.zeros((self.n, 3))
        torque = np.zeros((self.n, 3))
        for d in self.disturbances:
            f, tau = d.wrench(t, dt, self.rng)
            if not d.active(t):
                continue
            idx = list(d.drones) if d.drones else slice(None)
            force[idx] += f
            torque[idx] += tau
        self.fleet.set_external_wrench(force, torque)

    def run_for(self, seconds: float) -> None:
        """Advance by ``seconds`` of simulated time, rounded to whole steps (lockstep)."""
        if not math.isfinite(seconds) or seconds < 0.0:
            raise ParameterError(f"duration must be a finite number of seconds >= 0, got {seconds!r}")
        self.step(round(seconds / self.dt))

    # ------------------------------------------------------------------ inputs

    def set_motor_duty(self, duty: ArrayLike, index: int | None = None) -> None:
        """PWM duty in [0, 1] of the four motors of drone ``index`` (shape (4,)), or of all drones
        (shape (N, 4)) when ``index`` is None."""
        if index is None:
            self.fleet.set_motor_duty(duty)
            self._duty_rows = np.clip(np.broadcast_to(np.asarray(duty, dtype=np.float64),
                                                      (self.n, 4)), 0.0, 1.0).tolist()
            return
        self.check_index(index)
        d = np.asarray(duty, dtype=np.float64)
        if d.shape != (4,):
            raise ParameterError(f"motor duty of one drone must have shape (4,), got {d.shape}")
        self.fleet.set_drone_motor_duty(int(index), d.tolist())
        rows = self._duty_rows if self._duty_rows is not None else self._duty_rows_from_array()
        rows[index] = np.clip(d, 0.0, 1.0).tolist()

    def set_drone_motor_duty_trusted(self, index: int, duty: list[float]) -> None:
        """:meth:`set_motor_duty` of one drone for the simulated firmware, which calls it up to
        every millisecond: ``index`` a drone of this world and ``duty`` four floats in [0, 1] by
        construction (PWM ratios over 65535, a checked stuck-motor duty), so nothing is checked
        here; the list is kept (the caller must not change it afterwards)."""
        self.fleet.set_drone_motor_duty_trusted(index, duty)
        rows = self._duty_rows
        if rows is None:
            rows = self._duty_rows_from_array()
        rows[index] = duty

    def set_motor_duty_trusted_all(self, duty: NDArray[np.float64]) -> None:
        """:meth:`set_drone_motor_duty_trusted` of every drone at once, for a vectorised simulated
        firmware: ``duty`` an (N, 4) float64 array of values in [0, 1] by construction, not
        checked (not even its shape); the same result, to the last bit, as the per-drone call for
        each row. The array is not kept (the caller may reuse it): it is copied into the world's
        own (N, 4) array, which :attr:`motor_duty` and the per-drone setters read."""
        self.fleet.set_motor_duty_trusted_all(duty)
        self._duty_all[:] = duty
        self._duty_rows = None

    def _duty_rows_from_array(self) -> list[list[float]]:
        """The duty rows again, from the array of the last :meth:`set_motor_duty_trusted_all`
        (before a per-drone setter changes one of them)."""
        rows = self._duty_rows = self._duty_all.tolist()
        return rows

    @property
    def motor_duty(self) -> NDArray[np.float64]:
        """The PWM duty last set per motor, (N, 4) copy."""
        if self._duty_rows is None:
            return self._duty_all.copy()
        return np.array(self._duty_rows, dtype=np.float64)

    def set_battery_voltage(self, voltage: float, index: int) -> None:
        """Battery voltage [V] of drone ``index`` (the firmware's battery model drives this)."""
        self.check_index(index)
        self.fleet.set_drone_battery_voltage(int(index), voltage)

    def check_index(self, index: int) -> None:
        """:class:`ParameterError` naming ``index`` unless it is a drone of this world (0..N−1)."""
        if not isinstance(index, int | np.integer) or not 0 <= index < self.n:
            raise ParameterError(f"drone index {index!r} out of range 0..{self.n - 1}")

    # ------------------------------------------------------------------ outputs

    def state(self, index: int) -> DroneState:
        """Copy of drone ``index``'s full physical state."""
        self.check_index(index)
        return self.fleet.state(index)

    def pose(self, index: int) -> Pose:
        """Ground-truth pose of drone ``index`` now (what a perfect motion-capture system sees)."""
        s = self.state(index)
        return Pose(time=self.time, index=index, position=s.position, quaternion=s.quaternion)

    def poses(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Positions (N, 3) [m] and quaternions (N, 4) of all drones now."""
        return self.fleet.positions, self.fleet.quaternions

    def integrated_snapshot(self) -> tuple[float, NDArray[np.float64], NDArray[np.float64],
                                           NDArray[np.float64], NDArray[np.float64]]:
        """``(t, positions (N, 3), quaternions (N, 4), velocities (N, 3) [m/s], body rates (N, 3)
        [rad/s])`` of the newest integrated state, at its own time ``t`` [s] (at most
        :attr:`WorldConfig.max_held_interval` − one step before :attr:`time`), without making the
        physics integrate the steps it holds (see :meth:`QuadrotorFleet.integrated_state`). For
        the simulated Motive's per-step snapshot, which moves the poses on to each frame's
        exposure with these velocities anyway."""
        behind, p, q, v, w = self.fleet.integrated_state()
        return (self.step_count - behind) * self.fleet.step_size, p, q, v, w


@dataclass
class PacerStats:
    """What the real-time pacer measured (for the service's health view)."""

    steps: int = 0
    batches: int = 0
    max_batch: int = 0
    max_lag_s: float = 0.0
    skipped_s: float = 0.0
    """Wall time [s] given up because the simulation could not keep up (never re-simulated)."""
    lag_samples: list[float] = field(default_factory=list, repr=False)


class RealTimePacer:
    """Advance a world as the wall clock advances (real time, or ``speed`` times real time).

    Each :meth:`poll` runs every step that is due, in batches of at most ``max_batch`` steps; if
    the simulation is more than ``max_lag_s`` behind, the excess is skipped (counted in
    :attr:`stats`) rather than letting the lag grow without bound. ``clock`` and ``sleep`` are
    injectable so tests can drive the pacer with a virtual clock.

    Args:
        world: the world to advance.
        step_fn: what advances the simulation by ``n`` steps; default ``world.step``. The
            simulated firmware passes its own, which interleaves its loops with the physics.
    """

    def __init__(self, world: SimWorld, *, speed: float = 1.0, max_batch: int = 50,
                 max_lag_s: float = 0.5, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep,
                 step_fn: Callable[[int], None] | None = None) -> None:
        if not math.isfinite(speed) or speed <= 0.0:
            raise ParameterError(f"real-time speed must be a positive finite factor, got {speed!r}")
        if max_batch < 1:
            raise ParameterError(f"max_batch must be >= 1 step, got {max_batch!r}")
        if not math.isfinite(max_lag_s) or max_lag_s <= 0.0:
            raise ParameterError(f"max_lag_s must be a positive number of seconds, got {max_lag_s!r}")
        self.world = world
        self.speed = speed
        self.max_batch = int(max_batch)
        self.max_lag_s = max_lag_s
        self.clock = clock
        self.sleep = sleep
        self.step_fn = step_fn or world.step
        self.stats = PacerStats()
        self._t0: float | None = None
        self._steps_at_start = 0

    def start(self) -> None:
        """Anchor simulated time to the clock now."""
        self._t0 = self.clock()
        self._steps_at_start = self.world.step_count

    def due_steps(self) -> int:
        """Steps the simulation is behind the clock."""
        if self._t0 is None:
            self.start()
        assert self._t0 is not None
        elapsed = (self.clock() - self._t0) * self.speed
        target = math.floor(elapsed / self.world.dt + 1e-9)
        return target - (self.world.step_count - self._steps_at_start)

    def poll(self) -> int:
        """Run the steps that are due now (in batches); returns how many were run."""
        return self._advance(None)

    def _advance(self, limit: int | None) -> int:
        due = self.due_steps()
        if limit is not None:
            due = min(due, limit)
        if due <= 0:
            return 0
        lag = due * self.world.dt / self.speed
        self.stats.max_lag_s = max(self.stats.max_lag_s, lag)
        if lag > self.max_lag_s:
            # Too far behind: give up the excess instead of spiralling (re-anchor the clock).
            skip = due - int(self.max_lag_s * self.speed / self.world.dt)
            assert self._t0 is not None
            self._t0 += skip * self.world.dt / self.speed
            self.stats.skipped_s += skip * self.world.dt / self.speed
            due -= skip
        ran = 0
        while ran < due:
            n = min(self.max_batch, due - ran)
            self.step_fn(n)
            ran += n
            self.stats.batches += 1
            self.stats.max_batch = max(self.stats.max_batch, n)
        self.stats.steps += ran
        return ran

    def run(self, duration: float, on_poll: Callable[[int], None] | None = None) -> None:
        """Run for ``duration`` seconds of simulated time, paced by the clock."""
        if not math.isfinite(duration) or duration < 0.0:
            raise ParameterError(
                f"duration must be a finite number of seconds >= 0, got {duration!r}")
        if self._t0 is None:
            self.start()
        end_step = self.world.step_count + round(duration / self.world.dt)
        while self.world.step_count < end_step:
            ran = self._advance(end_step - self.world.step_count)
            if ran:
                if on_poll is not None:
                    on_poll(ran)
                continue
            assert self._t0 is not None
            next_wall = self._t0 + ((self.world.step_count - self._steps_at_start + 1)
                                    * self.world.dt / self.speed)
            self.sleep(max(0.0, next_wall - self.clock()))
