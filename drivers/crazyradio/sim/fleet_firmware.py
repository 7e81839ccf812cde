"""The simulated firmwares of a fleet, their hot loops run as one array state (issue 21, item 1).

Each drone keeps its :class:`~groundstation.drivers.crazyradio.sim.firmware.SimulatedCrazyflie`: packets
still go through its ``handle``, its log blocks, parameters, commander, supervisor, battery and
barometer are its own objects. What :class:`FleetFirmware` takes over, for the drones in the common
configuration (gyro calibrated, PID controller, complementary estimator, no stuck motor, booted with
the others, the chip's quantised IMU), is the work of every 2 ms, in numpy over the fleet:

    500 Hz  IMU sample (each drone's own normals, drawn from its own generator in the same blocks as
            the scalar path: the same random stream), boot gyro bias removed; PID attitude and rate
            controllers; power distribution with the battery filter (closed form over 2 ms); one
            (N, 4) motor duty to the world
    250 Hz  complementary filter (Mahony) and the vertical speed it feeds
    50 Hz   the altitude filter on each drone's barometer sample (the sample itself is the drone's)

The loops of 100 Hz and slower (idle high-level setpoint, battery, supervisor) call each drone's
objects as its own tick does, in the same order. Every operation is the scalar path's, in the same
order, in double precision, so a drone gives the same numbers to the last bit either way
(tests/drivers/crazyradio/sim/test_sim_fleet_firmware.py).

A drone outside the common configuration (booting, SMC controller, Kalman estimator, stuck motor,
another boot time) runs its own ``tick``; it joins the arrays when it is back in it. The
configuration is read at the packet boundary: ``handle`` and the fault methods report the drone
(``SimulatedCrazyflie._touched``) and the fleet re-reads it before the next millisecond (its
setpoint, rate modes, supervisor state, battery voltage, configuration). The state the arrays hold is
written back to the drone's objects when somebody reads it: log variables and the firmware's
``acc_g``, ``gyro_dps``, ``motor_ratio``, ``control``, ``target`` and ``estimate()`` bring it up to
date (reading), and its ``complementary``, ``controller``, ``power`` and ``imu`` objects hand the
drone back to its own tick (they may be changed from outside; the fleet reloads them after).

:func:`firmware_backend` picks the scalar loop or this one from the fleet size: the cross-over
:data:`VECTOR_MIN_DRONES` was measured (see its docstring), as the physics' ``backend="auto"``.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable, Sequence

import numpy as np

from groundstation.control.parameter_error import ParameterError
from groundstation.control.vehicle.params import GRAVITY
from groundstation.drivers.crazyradio.sim.battery import (
    _CURRENT_A,
    _THRUST_G,
    BatteryModel,
    motor_current_estimate,
)
from groundstation.drivers.crazyradio.sim.firmware import CONTROLLER_PID, SimulatedCrazyflie
from groundstation.drivers.crazyradio.sim.onboard_control import INT16_LIMIT, PWM_MAX
from groundstation.drivers.crazyradio.sim.onboard_estimator import ESTIMATOR_COMPLEMENTARY, GRAVITY_MAGNITUDE
from groundstation.drivers.crazyradio.sim.sensors import MPS2_PER_G, ImuModel
from groundstation.drivers.crazyradio.sim.world import SimWorld

VECTOR_MIN_DRONES = 8
"""Fleets of at least this many drones run :class:`FleetFirmware` under ``backend="auto"``; smaller
ones the drones' own ticks. Measured (``groundstation bench sim --seconds 2``, firmware + physics,
one core, load average 2-3 on the 2-core machine, 2026-12-18, µs per 1 ms step, medians of 2):

    drones         1      2      4      6      8      10
    scalar      28.4   53.7  101.3  147.2  198.0   248.7
    vector     134.7  147.1  183.7  177.0  190.1   176.3

The array loop costs ~130 µs per step whatever the size (some 350 numpy calls' worth per 2 ms,
each ~4,300 instructions on arrays this small; a third of it the physics' fleet-wide accessors),
the scalar loop ~24 µs per drone: the cross-over is at 7-8 drones."""

BACKENDS = ("auto", "scalar", "vector")
_BLOCK = ImuModel.NORMALS_BLOCK
_IMU_DT_S = 2e-3
"""The IMU's sample interval once calibrated [s]: every loop that reads it runs every 2 ms."""
_MIX = np.array([[-1.0, -1.0, 1.0, 1.0],     # roll/2: M3, M4 up (powerDistributionLegacy)
                 [1.0, -1.0, -1.0, 1.0],     # pitch/2: M1, M4 up
                 [1.0, -1.0, 1.0, -1.0]])    # yaw: M1, M3 up
_MIX4 = np.vstack((_MIX, np.ones(4)))        # (roll/2, pitch/2, yaw, thrust) -> M1..M4
_YZX, _ZXY = np.array([1, 2, 0]), np.array([2, 0, 1])


def _battery_steps(models: list[BatteryModel], grams: np.ndarray, dt: float) -> list[float]:
    """``model.step(motor_current_estimate(g), dt)`` for each battery and its motors' thrust ``g``
    [g], at once, for batteries of one OCV table (:meth:`BatteryModel.step_all`; pinned by the tests
    against BatteryModel.step). Returns the terminal voltages [V]."""
    return BatteryModel.step_all(models, np.interp(grams, _THRUST_G, _CURRENT_A), dt)


def firmware_backend(n: int, backend: str = "auto") -> str:
    """``"scalar"`` (each drone's tick) or ``"vector"`` (:class:`FleetFirmware`) for ``n`` drones:
    ``backend`` itself unless it is ``"auto"``, which picks vector from :data:`VECTOR_MIN_DRONES` on."""
    if backend not in BACKENDS:
        raise ParameterError(f"firmware backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend != "auto":
        return backend
    return "vector" if n >= VECTOR_MIN_DRONES else "scalar"


_FLEETS: weakref.WeakKeyDictionary[SimWorld, FleetFirmware] = weakref.WeakKeyDictionary()


def fleet_for(world: SimWorld, firmwares: Sequence[SimulatedCrazyflie]) -> FleetFirmware:
    """The :class:`FleetFirmware` of ``world`` running exactly ``firmwares`` (kept from one call to
    the next, as its arrays hold the drones' state; a different list of firmwares makes a new one,
    the old one handing its drones back first)."""
    fleet = _FLEETS.get(world)
    if fleet is not None and fleet.matches(firmwares):
        return fleet
    if fleet is not None:
        fleet.release_all()
    fleet = _FLEETS[world] = FleetFirmware(world, firmwares)
    return fleet


def release_fleet(world: SimWorld) -> None:
    """Hand every drone of ``world``'s fleet firmware (if any) back to its own tick, and forget it."""
    if not _FLEETS:
        return  # the usual case of a small fleet (advance calls this up to every millisecond)
    fleet = _FLEETS.pop(world, None)
    if fleet is not None:
        fleet.release_all()


def _pid_axes(error: np.ndarray, delta: np.ndarray, integral_before: np.ndarray, gains: tuple,
              dt3: np.ndarray, feedforward: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """One PID stage of every array drone, (rows, 3): the output and the new integral, with
    OnboardPidController's operations in its order (``error`` measured-from-desired, ``delta`` the
    negated change of the measurement, ``gains`` (kp, ki, kd, kff, integral limit), ``dt3`` the
    period per axis, ``feedforward`` None where every kff is 0)."""
    kp, ki, kd, kff, lim = gains
    integral = error * dt3
    integral += integral_before
    np.maximum(integral, -lim, out=integral)
    np.minimum(integral, lim, out=integral)
    out = kp * error
    d = kd * delta
    d /= dt3
    out += d
    out += ki * integral
    if feedforward is not None:
        out += kff * feedforward
    return out, integral


class FleetFirmware:
    """The firmwares ``firmwares`` of ``world`` (module docstring); :meth:`advance` is
    ``server.advance`` for them."""

    def __init__(self, world: SimWorld, firmwares: Sequence[SimulatedCrazyflie]) -> None:
        fws = list(firmwares)
        if not fws:
            raise ParameterError("a fleet firmware needs at least one drone")
        for fw in fws:
            if fw.world is not world:
                raise ParameterError(f"drone {fw.index}'s firmware runs another world")
            fw._release()  # from any other fleet
        self.world = world
        self.firmwares = fws
        self.version = 0
        """Counts the array steps: a drone's objects are up to date when they were synced at it."""
        n = self.n = len(fws)
        self._rows = np.array([fw.index for fw in fws])
        self._all_rows = bool(np.array_equal(self._rows, np.arange(world.n)))
        self._touched: list[int] = list(range(n))  # fleet positions; every drone is read first
        for k, fw in enumerate(fws):
            fw._touch_sink = self._touched
            fw._fleet_position = k
        boots = [fw._boot_step for fw in fws]
        self._boot = max(set(boots), key=boots.count)
        self._in = [False] * n               # the arrays hold drone k's state
        self._vec: list[int] = []            # those drones, in order
        self._scalar: list[int] = list(range(n))
        self._io: set[int] = set()           # array drones with log blocks or delayed replies
        self._index_of = {fw.index: k for k, fw in enumerate(fws)}
        self._arange = np.arange(n)
        self._constants(fws)
        self._allocate(n)
        self._lists_changed()

    # ------------------------------------------------------------------ set-up

    def matches(self, firmwares: Sequence[SimulatedCrazyflie]) -> bool:
        return len(firmwares) == self.n and all(
            a is b for a, b in zip(firmwares, self.firmwares, strict=True))

    def _constants(self, fws: list[SimulatedCrazyflie]) -> None:
        k, d = 1.0 / MPS2_PER_G, 180.0 / math.pi
        # (constants at the full shape of what they multiply: broadcasting costs more than the
        # operation itself on arrays this small)
        self._scale6 = np.array([[k, k, k, d, d, d]] * len(fws))
        sq = math.sqrt(_IMU_DT_S)
        white, walk, lsb = [], [], []
        self._quantized = []
        for fw in fws:
            noise = fw._imu.noise
            aw, gw = fw._imu._acc_white, fw._imu._gyro_white
            sa, sg = noise.accel_bias_random_walk * sq, noise.gyro_bias_random_walk * sq
            white.append([aw] * 3 + [gw] * 3)
            walk.append([sa] * 3 + [sg] * 3)
            lsb.append([noise.accel_lsb_g] * 3 + [noise.gyro_lsb_dps] * 3)
            self._quantized.append(noise.quantize)
        self._white6, self._walk6, self._lsb6 = np.array(white), np.array(walk), np.array(lsb)
        # complementary filter (its per-step constants at the firmware's 4 ms and 20 ms steps, as
        # update_imu_floats and update_baro compute them)
        cps = [fw._complementary.params for fw in fws]
        self._two_kp3 = np.array([[p.two_kp] * 3 for p in cps])
        self._two_ki3 = np.array([[p.two_ki] * 3 for p in cps])
        self._vacc_db = np.array([p.vacc_deadband_g for p in cps])
        self._vacc_db_neg = -self._vacc_db
        self._vel_leak = np.array([p.vel_z_alpha ** (0.004 * p.attitude_rate_hz) for p in cps])
        alpha = [p.est_alpha_asl ** (0.02 * p.position_rate_hz) for p in cps]
        self._alt_alpha = np.array(alpha)
        self._alt_beta = np.array([1.0 - a for a in alpha])
        self._vel_factor = np.array([p.velocity_factor for p in cps])
        # PID: attitude axes (roll, pitch, yaw) and rate axes, (N, 3) each; i_limit 0 = none
        def gains(names: tuple[str, str, str]) -> tuple[np.ndarray, ...]:
            rows = [[getattr(fw._controller.gains, a) for a in names] for fw in fws]
            out = []
            for field in ("kp", "ki", "kd", "kff"):
                out.append(np.array([[getattr(g, field) for g in r] for r in rows]))
            out.append(np.array([[g.i_limit if g.i_limit != 0.0 else math.inf for g in r] for r in rows]))
            return tuple(out)
        self._att_gains = gains(("roll_attitude", "pitch_attitude", "yaw_attitude"))
        self._rate_gains = gains(("roll_rate", "pitch_rate", "yaw_rate"))
        self._att_kff = bool(self._att_gains[3].any())
        self._rate_kff = bool(self._rate_gains[3].any())
        self._pid_dt_list = [fw._controller.dt for fw in fws]
        self._pid_dt3 = np.array([[dt] * 3 for dt in self._pid_dt_list])
        self._gyro_sign = np.array([[1.0, -1.0, 1.0]] * len(fws))    # gyro y into the legacy pitch rate
        self._yaw_negated = np.array([[1.0, 1.0, -1.0]] * len(fws))  # control.yaw = -yaw
        self._half4 = np.array([[0.5, 0.5, 1.0, 1.0]] * len(fws))    # roll, pitch halved into the mix
        # power distribution (PowerDistribution._fast) per drone
        fast = [fw._power._fast for fw in fws]
        self._compensated = np.array([f[0] for f in fast])
        self._all_compensated = bool(self._compensated.all())
        self._compensated4 = np.repeat(self._compensated[:, None], 4, axis=1)
        cols = np.array([f[1:] for f in fast], dtype=np.float64)
        (self._cutoff, self._tmax, self._tlow, self._a3, self._shift, self._ts, self._p3,
         self._idle) = (cols[:, j].copy() for j in range(8))
        self._gain2 = np.array([fw._power._gain[2] for fw in fws])

        def four(col: np.ndarray) -> np.ndarray:
            return np.repeat(col[:, None], 4, axis=1)
        self._tmax4, self._tlow4, self._a34 = four(self._tmax), four(self._tlow), four(self._a3)
        self._shift4, self._ts4, self._p34 = four(self._shift), four(self._ts), four(self._p3)
        self._idle4, self._cutoff4 = four(self._idle), four(self._cutoff)
        self._gain24 = four(self._gain2)
        self._floor_needed = not self._all_compensated or bool(self._idle.max() > 0.0)
        self._cutoff_max = float(self._cutoff.max())
        self._idle_max = float(self._idle.max())
        batteries = [fw.battery for fw in fws]
        self._one_battery_table = all(b.shares_table_with(batteries[0]) for b in batteries)
        self._k_l = np.array([fw.params_physical.k_l for fw in fws])

    def _allocate(self, n: int) -> None:
        # one spare row of zeros: the rows of drones outside the arrays point past their block
        self._blocks = np.zeros((n, _BLOCK + 1, 12))
        self._cursor = np.full(n, _BLOCK, dtype=np.intp)
        self._refill_in = 0
        self._bias6 = np.zeros((n, 6))
        self._boot_bias = np.zeros((n, 3))
        self._acc = np.zeros((n, 3))
        self._gyro = np.zeros((n, 3))
        self._q = [np.ones(n), np.zeros(n), np.zeros(n), np.zeros(n)]  # rows outside: any finite
        self._integral = np.zeros((n, 3))
        self._base_z = np.zeros(n)
        self._z_calibrated = np.zeros(n, dtype=bool)
        self._any_uncalibrated = True
        self._acc_z = np.zeros(n)
        self._vel_z = np.zeros(n)
        self._alt = np.zeros(n)
        self._alt_vz = np.zeros(n)
        self._baro_started = np.zeros(n, dtype=bool)
        self._any_baro_unstarted = True
        self._euler = np.zeros((n, 3))
        self._att_des = np.zeros((n, 3))       # roll and pitch setpoints, yaw_desired
        self._att_int = np.zeros((n, 3))
        self._att_prev = np.zeros((n, 3))
        self._rate_int = np.zeros((n, 3))
        self._rate_prev = np.zeros((n, 3))
        self._rate_des = np.zeros((n, 3))
        self._yaw_step = np.zeros(n)              # yaw-rate setpoint x dt [deg]
        self._ground: list[int] = []
        self._big_yaw_step = False
        self._asl = np.zeros(n)
        self._vbat_seen = [math.nan] * n
        self._thrust = np.zeros(n)
        self._rr_mode = np.zeros(n, dtype=bool)
        self._pr_mode = np.zeros(n, dtype=bool)
        self._any_rate_mode = False
        self._control = np.zeros((n, 4))
        self._fv4 = np.full((n, 4), 4.2)
        self._gain4 = self._gain24.copy()
        self._gain_pending: list[tuple[int, int]] = []
        self._vbat4 = np.full((n, 4), 4.2)
        self._allowed = np.zeros(n, dtype=bool)
        self._allowed4 = np.zeros((n, 4), dtype=bool)
        self._allowed_changed = True
        self._all_allowed = False
        self._were_allowed = np.zeros(n, dtype=bool)
        self._were_allowed_stale = True
        self._cutoff_check = True
        self._requested = np.zeros((n, 4))
        self._ratio = np.zeros((n, 4))
        self._duty = np.zeros((n, 4))
        self._motor_now = -1
        self._joined_at = [0] * n
        self._filter_ms = [0] * n
        self._prev_mode: list[tuple | None] = [None] * n
        self._sp_seen: list[tuple | None] = [None] * n
        self._pending: dict[int, tuple] = {}
        self._target: list[tuple] = [()] * n

    # ------------------------------------------------------------------ the loop

    def advance(self, steps: int, send: Callable[[int, bytes], None] | None = None) -> None:
        """``server.advance`` for these drones: ``steps`` 1 ms steps of their firmwares (each drone's
        loops at their rates) and the world; ``send(i, datagram)`` gets what drone ``i`` transmits."""
        world, fws = self.world, self.firmwares
        for _ in range(steps):
            if self._touched:
                self._refresh()
            now = world.step_count - self._boot
            out: list[tuple[int, list[bytes]]] = []
            joining = []
            if self._scalar:
                for k in tuple(self._scalar):
                    fw = fws[k]
                    sent = fw.tick()
                    if sent:
                        out.append((k, sent))
                    if self._eligible(k) and not fw._motors_dirty:
                        joining.append(k)  # from the next millisecond on (this one is done)
            if self._vec:
                if not now & 1:
                    self._even(now)
                if self._io:
                    for k in sorted(self._io):
                        fw = fws[k]
                        sent = fw._io(now)
                        if sent:
                            out.append((k, sent))
                        if not fw.logs.blocks and not fw._delayed:
                            self._io.discard(k)
            for k in joining:
                self._join(k, now)
            if out and send is not None:
                out.sort(key=lambda item: item[0])
                for k, sent in out:
                    i = fws[k].index
                    for datagram in sent:
                        send(i, datagram)
            world.step(1)

    def _eligible(self, k: int) -> bool:
        """Drone ``k`` is in the configuration the arrays run (module docstring)."""
        fw = self.firmwares[k]
        return (fw.gyro_bias_estimate_dps is not None and fw.controller_type == CONTROLLER_PID
                and fw.estimator_type == ESTIMATOR_COMPLEMENTARY and fw.faults.stuck_motor is None
                and fw._boot_step == self._boot and self._quantized[k])

    def _refresh(self) -> None:
        """Re-read what packets or faults may have changed on the drones that report it."""
        touched = sorted(set(self._touched))
        self._touched.clear()
        odd = (self.world.step_count - self._boot) & 1
        for k in touched:
            if not self._in[k]:
                continue
            fw = self.firmwares[k]
            if not self._eligible(k) or (odd and (fw._motors_dirty or fw.supervisor.motors_allowed
                                                  != self._were_allowed[k])):
                # out of the common configuration, or its motors must change on an odd millisecond
                # (the scalar tick's rule): its own tick runs it from now on
                self.release(fw.index)
                continue
            fw._motors_dirty = False  # this even millisecond's motor step re-derives them anyway
            self._read_setpoint(k)
            v = fw.battery_voltage
            if v != self._vbat_seen[k]:
                self._set_vbat(k, v)
            if fw.logs.blocks or fw._delayed:
                self._io.add(k)

    def _read_setpoint(self, k: int) -> None:
        """The setpoint the controller uses next (the supervisor's filter of the commander's), with
        the rate modes and whether the supervisor lets the motors run."""
        fw = self.firmwares[k]
        sup = fw.supervisor
        sp = sup.filter_setpoint(fw.commander.active)
        seen = (sp, fw.stab_mode[0] == 0, fw.stab_mode[1] == 0)
        allowed = sup.motors_allowed
        if allowed != self._allowed[k]:
            self._allowed[k] = allowed
            self._allowed_changed = self._were_allowed_stale = True
        old = self._sp_seen[k]
        if old is None or old[0] is not sp or old[1] != seen[1] or old[2] != seen[2]:
            self._sp_seen[k] = seen
            self._pending[k] = seen

    def _set_vbat(self, k: int, v: float) -> None:
        self._vbat4[k] = v
        self._vbat_seen[k] = v
        if v < self._cutoff_max:
            self._cutoff_check = True

    def _even(self, now: int) -> None:
        """One even millisecond of every array drone: _sensor_step, _control_step, _motor_step."""
        vec = self._vec
        fws = self.firmwares
        fleet = self.world.fleet
        rows = None if self._all_rows else self._rows
        # [f_B, ω_B] of every drone, a new array; the heights and rotor speeds only when read
        raw = fleet.imu_truth_all()
        self._imu_sample(raw if rows is None else raw[rows])
        if now % 20 == 0:
            height = fleet.positions[:, 2]
            self._baro(vec, (height if rows is None else height[rows]).tolist())
        if now % 4 == 0:
            self._mahony()
        if now % 10 == 0:
            rotor_speed = fleet.rotor_speeds
            self._hundred_hertz(vec, now, rotor_speed if rows is None else rotor_speed[rows])
        if now % 40 == 0:
            acc = self._acc.tolist()
            running = (self._ratio > 0.0).any(axis=1).tolist()
            for k in vec:
                fw = fws[k]
                fw.supervisor.update(now, fw.commander.age_ms(now), running[k], tuple(acc[k]))
                self._read_setpoint(k)
        if self._pending:
            self._commit_setpoints()
        self._pid()
        self._power(now)
        self.version += 1

    # ------------------------------------------------------------------ sensors

    def _imu_sample(self, raw: np.ndarray) -> None:
        """ImuModel.sample_floats over the fleet (2 ms bias walk) of ``raw`` ((rows, 6): the true
        specific force [m/s²] and body rate [rad/s], body frame; scaled in place), then the boot
        gyro bias off."""
        if self._refill_in <= 0:
            self._refill()
        self._refill_in -= 1
        cursor = self._cursor
        at = self._common_cursor
        if at is not None:    # every drone at the same place of its block (booted together)
            z = self._blocks[:, at]
            self._common_cursor = at + 1
        else:
            z = self._blocks[self._arange, cursor]
        cursor += self._mask
        raw *= self._scale6
        raw += self._bias6
        raw += self._white6 * z[:, :6]
        self._bias6 += self._walk6 * z[:, 6:]
        raw /= self._lsb6
        np.rint(raw, out=raw)
        np.maximum(raw, -32768.0, out=raw)
        np.minimum(raw, 32767.0, out=raw)
        raw *= self._lsb6
        self._acc = raw[:, :3]
        self._gyro = raw[:, 3:] - self._boot_bias

    def _refill(self) -> None:
        """Each array drone whose block of normals is used up draws the next from its generator, as
        ImuModel.sample_floats does (the same draw: the same stream)."""
        cursor = self._cursor
        for k in self._vec:
            if cursor[k] >= _BLOCK:
                self.firmwares[k]._imu._rng.standard_normal(out=self._blocks[k, :_BLOCK])
                cursor[k] = 0
        self._refill_in = _BLOCK - int(cursor[self._vec].max())  # samples until the next is used up
        self._find_common_cursor()

    def _find_common_cursor(self) -> None:
        at = {int(self._cursor[k]) for k in self._vec}
        self._common_cursor = at.pop() if len(at) == 1 and len(self._vec) == self.n else None

    def _baro(self, vec: list[int], heights: list[float]) -> None:
        """Each drone's barometer sample (its own generator), then ComplementaryEstimator.update_baro
        over the fleet (dt 20 ms)."""
        fws = self.firmwares
        asl = self._asl
        for k in vec:
            fw = fws[k]
            reading = fw.baro.sample(heights[k], 0.02)
            fw.baro_asl, fw.baro_pressure, fw.baro_temp = (reading.asl_m, reading.pressure_mbar,
                                                           reading.temperature_c)
            asl[k] = reading.asl_m
        z_new = self._alt_alpha * self._alt
        z_new += self._alt_beta * asl
        started = self._baro_started
        first = self._any_baro_unstarted
        if first:  # the first sample is taken as it is, its vz 0
            z_new = np.where(started, z_new, asl)
        z_new += self._vel_factor * self._vel_z * 0.02
        vz = (z_new - self._alt) / 0.02
        self._alt_vz = np.where(started, vz, 0.0) if first else vz
        self._alt = z_new
        started[:] = True  # (rows outside the arrays are reloaded when they join)
        self._any_baro_unstarted = False

    def _mahony(self) -> None:
        """ComplementaryEstimator.update_imu_floats over the fleet (dt 4 ms), then attitude_deg."""
        dt = 0.004
        g = np.radians(self._gyro)
        acc = self._acc
        ax, ay, az = acc[:, 0], acc[:, 1], acc[:, 2]
        qw, qx, qy, qz = self._q
        sq = acc * acc
        norm_a = sq[:, 0] + sq[:, 1]
        norm_a += sq[:, 2]
        np.sqrt(norm_a, out=norm_a)
        has_acc = bool(norm_a.min() > 0.0)
        if has_acc:
            u = acc / norm_a[:, None]
        else:
            with np.errstate(invalid="ignore", divide="ignore"):
                u = acc / norm_a[:, None]
        hv = np.empty((self.n, 3))
        hv[:, 0] = qx * qz - qw * qy
        hv[:, 1] = qw * qx + qy * qz
        t = qw * qw
        t -= 0.5
        t += qz * qz
        hv[:, 2] = t
        # half the error, measured x estimated: (uy hvz - uz hvy, uz hvx - ux hvz, ux hvy - uy hvx)
        he = u[:, _YZX] * hv[:, _ZXY]
        he -= u[:, _ZXY] * hv[:, _YZX]
        integral = self._two_ki3 * he
        integral *= dt
        integral += self._integral
        corrected = g + integral
        corrected += self._two_kp3 * he
        if not has_acc:  # no accelerometer data: no correction (and the integral kept)
            valid = (norm_a > 0.0)[:, None]
            corrected = np.where(valid, corrected, g)
            integral = np.where(valid, integral, self._integral)
        self._integral = integral
        corrected *= 0.5 * dt
        hx, hy, hz = corrected[:, 0], corrected[:, 1], corrected[:, 2]
        nw = qw - qx * hx
        nw -= qy * hy
        nw -= qz * hz
        nx = qx + qw * hx
        nx += qy * hz
        nx -= qz * hy
        ny = qy + qw * hy
        ny -= qx * hz
        ny += qz * hx
        nz = qz + qw * hz
        nz += qx * hy
        nz -= qy * hx
        norm = nw * nw
        norm += nx * nx
        norm += ny * ny
        norm += nz * nz
        np.sqrt(norm, out=norm)
        nw /= norm
        nx /= norm
        ny /= norm
        nz /= norm
        qw, qx, qy, qz = self._q = [nw, nx, ny, nz]
        # vertical acceleration without gravity (a . R^T z) and the vertical speed it integrates;
        # R^T z shares its terms with the Euler angles: gy is roll's numerator, gz its denominator,
        # gx minus pitch's sine (fl(a - b) = -fl(b - a)), each the same operations as both forms
        ww, xx, yy, zz = qw * qw, qx * qx, qy * qy, qz * qz
        gx = qx * qz - qw * qy
        gx *= 2.0
        gy = qw * qx + qy * qz
        gy *= 2.0
        gz = ww - xx
        gz -= yy
        gz += zz
        acc_vertical = ax * gx
        acc_vertical += ay * gy
        acc_vertical += az * gz
        if self._any_uncalibrated:  # sensfusion6's baseZacc: the first vertical acceleration
            self._any_uncalibrated = False
            self._base_z = np.where(self._z_calibrated, self._base_z, acc_vertical)
            self._z_calibrated[:] = True
        acc_z = acc_vertical - self._base_z
        self._acc_z = acc_z
        db = self._vacc_db
        dead = acc_z - np.minimum(np.maximum(acc_z, self._vacc_db_neg), db)   # _deadband
        dead *= dt
        dead *= GRAVITY_MAGNITUDE
        dead += self._vel_z
        dead *= self._vel_leak
        self._vel_z = dead
        # _legacy_euler_deg of the new attitude (the controller reads it twice)
        euler = self._euler = np.empty((self.n, 3))
        euler[:, 0] = np.arctan2(gy, gz)
        np.minimum(gx, 1.0, out=gx)       # asin's argument is -gx, clamped to [-1, 1]
        np.maximum(gx, -1.0, out=gx)
        euler[:, 1] = np.arcsin(gx)       # -asin(-gx): the legacy pitch (nose up) before degrees
        a = qw * qz + qx * qy
        a *= 2.0
        b = ww + xx
        b -= yy
        b -= zz
        euler[:, 2] = np.arctan2(a, b)
        np.degrees(euler, out=euler)

    def _hundred_hertz(self, vec: list[int], now: int, rotor_speed: np.ndarray) -> None:
        """The idle high-level setpoint and the battery of each drone (its own objects; the battery
        step of all at once where they share one battery table: _battery_steps)."""
        fws = self.firmwares
        for k in vec:
            fw = fws[k]
            if fw.supervisor.can_fly and fw.commander.high_level_idle(now):
                self._read_setpoint(k)
        sq = rotor_speed * rotor_speed
        total = sq[:, 0] + sq[:, 1]
        total += sq[:, 2]
        total += sq[:, 3]
        grams = self._k_l * total
        grams *= 1000.0
        grams /= GRAVITY
        if self._one_battery_table:
            volts = _battery_steps([fws[k].battery for k in vec], grams[vec], 0.01)
        else:
            grams_list = grams.tolist()
            volts = [fws[k].battery.step(motor_current_estimate(grams_list[k]), 0.01) for k in vec]
        world = self.world
        for j, k in enumerate(vec):
            fw = fws[k]
            override = fw._voltage_override
            if override is not None:
                volts[j] = override      # held where the override put it (world and firmware)
            else:
                world.set_battery_voltage(volts[j], fw.index)
        vbat = self._vbat4
        vbat[vec] = np.array(volts)[:, None]
        seen = self._vbat_seen
        for j, k in enumerate(vec):
            seen[k] = volts[j]
        low = min(volts)
        # the filter moves between its value and the battery's: below the cut-off only if one is
        self._cutoff_check = min(low, float(self._fv4.min())) < self._cutoff_max

    # ------------------------------------------------------------------ control

    def _commit_setpoints(self) -> None:
        """The setpoints read since the last controller tick become this tick's (a change of mode
        resets the PIDs, as OnboardPidController.update_floats does)."""
        resets = []
        for k, (sp, rr, pr) in self._pending.items():
            if not self._in[k]:
                continue
            mode = (sp.mode, rr, pr)
            if mode != self._prev_mode[k]:
                resets.append(k)
            self._prev_mode[k] = mode
            self._target[k] = (sp.roll_deg, sp.pitch_deg, sp.yaw_rate_dps, sp.thrust, sp.mode, rr, pr)
            self._att_des[k, 0] = sp.roll_deg
            self._att_des[k, 1] = sp.pitch_deg
            self._yaw_step[k] = sp.yaw_rate_dps * self._pid_dt_list[k]
            self._thrust[k] = sp.thrust
            self._control[k, 3] = sp.thrust
            self._rr_mode[k] = rr
            self._pr_mode[k] = pr
        self._pending.clear()
        vec = self._vec
        self._any_rate_mode = bool(self._rr_mode[vec].any() or self._pr_mode[vec].any())
        self._ground = [k for k in vec if self._thrust[k] == 0.0]
        self._big_yaw_step = bool(np.abs(self._yaw_step[vec]).max() > 180.0)
        if resets:
            self._reinitialize(resets)

    def _reinitialize(self, rows) -> None:
        """controllerPidReinitialize of those drones (the yaw setpoint kept)."""
        self._att_int[rows] = 0.0
        self._att_prev[rows] = self._euler[rows]
        self._rate_int[rows] = 0.0
        self._rate_prev[rows] = 0.0

    def _pid(self) -> None:
        """OnboardPidController.update_floats over the fleet (the kff terms only where a gain has
        one: the firmware's are 0, and x + 0·d is x)."""
        des = self._att_des
        dt3 = self._pid_dt3
        yaw_des = des[:, 2]
        yaw_des += self._yaw_step
        if self._big_yaw_step or np.abs(yaw_des).max() > 180.0:
            while True:  # _wrap180: whole turns
                over, under = yaw_des > 180.0, yaw_des < -180.0
                if not (over.any() or under.any()):
                    break
                yaw_des[over] -= 360.0
                yaw_des[under] += 360.0
        euler = self._euler
        # attitude PIDs (the yaw error and step wrapped once: _half_turn_once)
        error = des - euler
        delta = self._att_prev - euler    # -(measured - previous)
        for arr in (error, delta):
            col = arr[:, 2]
            if np.abs(col).max() > 180.0:
                arr[:, 2] = np.where(col > 180.0, col - 360.0, np.where(col < -180.0, col + 360.0, col))
        rate_des, self._att_int = _pid_axes(error, delta, self._att_int, self._att_gains, dt3,
                                            des if self._att_kff else None)
        self._att_prev = euler.copy()
        if self._any_rate_mode:
            rate_des[:, 0] = np.where(self._rr_mode, des[:, 0], rate_des[:, 0])
            rate_des[:, 1] = np.where(self._pr_mode, des[:, 1], rate_des[:, 1])
        self._rate_des = rate_des
        # rate PIDs on the gyro (y negated into the legacy pitch rate)
        measured = self._gyro * self._gyro_sign
        error = rate_des - measured
        delta = self._rate_prev - measured
        out, self._rate_int = _pid_axes(error, delta, self._rate_int, self._rate_gains, dt3,
                                        rate_des if self._rate_kff else None)
        self._rate_prev = measured
        np.trunc(out, out=out)
        np.maximum(out, -INT16_LIMIT, out=out)
        np.minimum(out, INT16_LIMIT, out=out)
        out *= self._yaw_negated
        control = self._control
        control[:, :3] = out
        ground = self._ground
        if ground:  # zero thrust: PIDs reset, the yaw setpoint follows the drone, no output
            self._reinitialize(ground)
            des[ground, 2] = euler[ground, 2]
            control[ground] = 0.0

    def _power(self, now: int) -> None:
        """_motor_step over the fleet: PowerDistribution.update_floats for the drones the supervisor
        lets fly (motors off and the voltage filter held for the others), one duty to the world.
        The battery filter is held as four equal columns, so that every operation is on arrays of
        one shape."""
        vec = self._vec
        if self._allowed_changed:
            self._allowed_changed = False
            self._all_allowed = all(self._allowed[k] for k in vec)
            self._allowed4 = np.repeat(self._allowed[:, None], 4, axis=1)
        all_allowed = self._all_allowed
        gain = self._gain4
        if self._gain_pending:
            gain = gain.copy()
            for k, filter_ms in self._gain_pending:
                steps = max(now - filter_ms, 1)
                power = self.firmwares[k]._power
                g = power._gain.get(steps)
                gain[k] = g if g is not None else 1.0 - (1.0 - power.config.vbat_filter_gain) ** steps
            self._gain_pending.clear()
        fv = self._fv4
        step = self._vbat4 - fv
        step *= gain
        if all_allowed:
            fv += step
        else:
            self._fv4 = fv = np.where(self._allowed4, fv + step, fv)
        ctl = self._control * self._half4
        np.trunc(ctl, out=ctl)              # roll/2, pitch/2 truncated; yaw and thrust whole already
        mixed = ctl @ _MIX4                 # whole numbers: exact in any order
        f = mixed / PWM_MAX
        f *= self._tmax4
        q = self._ts4 - f
        q /= self._a34
        root = q * q
        root /= 4.0
        root += self._p34
        np.sqrt(root, out=root)
        q *= -0.5                           # -q / 2.0, exactly
        volt = np.cbrt(q + root)
        q -= root
        volt += np.cbrt(q)
        volt += self._shift4
        volt *= PWM_MAX
        volt /= fv
        comp = np.trunc(volt, out=volt)
        comp *= f >= self._tlow4            # below THRUST_MIN the motor is off
        if self._cutoff_check:
            comp = np.where(fv >= self._cutoff4, comp, 0.0)   # below the battery cut-off: all off
        requested = comp if self._all_compensated else np.where(self._compensated4, comp, mixed)
        if not all_allowed:
            requested = np.where(self._allowed4, requested, 0.0)
        self._requested = requested
        if requested.max() > PWM_MAX or (self._floor_needed and requested.min() < self._idle_max):
            # powerDistributionCap: the largest motor's excess off all four, then the floor
            excess = np.maximum(requested.max(axis=1) - PWM_MAX, 0.0)
            ratio = np.minimum(np.maximum(requested - excess[:, None], self._idle4), PWM_MAX)
            if not all_allowed:
                ratio = np.where(self._allowed4, ratio, 0.0)
        else:
            ratio = requested
        self._ratio = ratio
        if self._were_allowed_stale:
            self._were_allowed = self._allowed.copy()
            self._were_allowed_stale = False
        self._motor_now = now
        duty = ratio / PWM_MAX
        if (duty != self._duty).any():
            self._duty = duty
            world = self.world
            if self._all_rows and len(vec) == self.n:
                world.set_motor_duty_trusted_all(duty)
            else:
                rows = duty.tolist()
                for k in vec:
                    fw = self.firmwares[k]
                    if fw._last_duty != rows[k]:
                        world.set_drone_motor_duty_trusted(fw.index, rows[k])
                        fw._last_duty = rows[k]

    # ------------------------------------------------------------------ joining and leaving

    def _lists_changed(self) -> None:
        self._vec = [k for k in range(self.n) if self._in[k]]
        self._scalar = [k for k in range(self.n) if not self._in[k]]
        self._mask = np.array(self._in, dtype=np.intp)
        self._refill_in = 0  # re-derive the next refill
        self._common_cursor = None

    def _join(self, k: int, now: int) -> None:
        """Load drone ``k``'s objects into the arrays (after its own tick at ``now``)."""
        fw = self.firmwares[k]
        imu = fw._imu
        if imu._fast_ready:
            ab, gb = list(imu._fast_ab), list(imu._fast_gb)
        else:
            ab, gb = imu._accel_bias.tolist(), imu._gyro_bias.tolist()
        self._bias6[k] = ab + gb
        if len(imu._normals) == _BLOCK and imu._normal_at < _BLOCK:
            self._blocks[k, :_BLOCK] = imu._normals
            self._cursor[k] = imu._normal_at
        else:
            self._cursor[k] = _BLOCK
        self._boot_bias[k] = fw._gyro_bias
        self._acc[k] = fw._acc_g
        self._gyro[k] = fw._gyro_dps
        c = fw._complementary
        for j, v in enumerate((c._qw, c._qx, c._qy, c._qz)):
            self._q[j][k] = v
        self._integral[k] = c._integral
        self._base_z[k] = c._base_z_acc
        self._z_calibrated[k] = c._calibrated
        self._any_uncalibrated = self._any_uncalibrated or not c._calibrated
        self._acc_z[k] = c._acc_z_wo_gravity
        self._vel_z[k] = c._velocity_z
        self._alt[k] = c._z
        self._alt_vz[k] = c._vz
        self._baro_started[k] = c._baro_started
        self._any_baro_unstarted = self._any_baro_unstarted or not c._baro_started
        self._euler[k] = c.attitude_deg()
        pid = fw._controller
        for j, (att, rate) in enumerate(((pid._roll, pid._roll_rate), (pid._pitch, pid._pitch_rate),
                                         (pid._yaw, pid._yaw_rate))):
            self._att_int[k, j], self._att_prev[k, j] = att.integral, att.prev_measured
            self._rate_int[k, j], self._rate_prev[k, j] = rate.integral, rate.prev_measured
        self._att_des[k, 2] = pid._yaw_desired
        self._rate_des[k] = pid._rate_desired
        self._prev_mode[k] = pid._previous_mode
        self._target[k] = fw._target
        roll, pitch, yaw, thrust = fw._control
        self._control[k] = (roll, pitch, yaw, thrust)
        power = fw._power
        self._fv4[k] = power._filtered_vbat
        self._requested[k] = power._requested
        self._ratio[k] = fw._motor_ratio
        self._duty[k] = fw._last_duty if fw._last_duty else [math.nan] * 4  # nothing set yet
        self._were_allowed[k] = fw._motors_were_allowed
        self._set_vbat(k, fw.battery_voltage)
        self._cutoff_check = True
        self._filter_ms[k] = fw._filter_ms
        self._gain_pending.append((k, fw._filter_ms))
        self._joined_at[k] = now
        self._sp_seen[k] = None
        self._in[k] = True
        self._allowed_changed = self._were_allowed_stale = True
        self._lists_changed()
        self._read_setpoint(k)
        # the controller's last setpoint stays until the next controller tick (as in the tick)
        target = fw._target
        if target:
            self._att_des[k, 0], self._att_des[k, 1] = target[0], target[1]
            self._yaw_step[k], self._thrust[k] = target[2] * self._pid_dt_list[k], target[3]
            self._rr_mode[k], self._pr_mode[k] = target[5], target[6]
        if fw.logs.blocks or fw._delayed:
            self._io.add(k)
        fw._fleet = self
        fw._fleet_synced = self.version

    def pull(self, i: int) -> None:
        """Write the values the loops publish of drone ``i`` (its world index) to its objects:
        the IMU sample, motors, control output, target and the complementary estimator (reading
        only: the arrays keep the state)."""
        k = self._position(i)
        fw = self.firmwares[k]
        fw._acc_g = tuple(self._acc[k].tolist())
        fw._gyro_dps = tuple(self._gyro[k].tolist())
        fw._motor_ratio = [int(r) for r in self._ratio[k].tolist()]
        roll, pitch, yaw, thrust = self._control[k].tolist()
        fw._control = (int(roll), int(pitch), int(yaw), float(thrust))
        fw._target = self._target[k]
        c = fw._complementary
        c._qw, c._qx, c._qy, c._qz = (float(q[k]) for q in self._q)
        c._euler = tuple(self._euler[k].tolist())
        c._integral = self._integral[k].tolist()
        c._base_z_acc = float(self._base_z[k])
        c._calibrated = bool(self._z_calibrated[k])
        c._acc_z_wo_gravity = float(self._acc_z[k])
        c._velocity_z = float(self._vel_z[k])
        c._z = float(self._alt[k])
        c._vz = float(self._alt_vz[k])
        c._baro_started = bool(self._baro_started[k])
        fw._fleet_synced = self.version

    def release(self, i: int) -> None:
        """Hand drone ``i`` (its world index) back to its own tick: its whole state written to its
        objects; the fleet reloads them when it is in the common configuration again."""
        k = self._position(i)
        if not self._in[k]:
            return
        fw = self.firmwares[k]
        self.pull(i)
        imu = fw._imu
        ab = self._bias6[k].tolist()
        imu._accel_bias, imu._gyro_bias = np.array(ab[:3]), np.array(ab[3:])
        imu._fast_ready = False
        at = int(self._cursor[k])
        if at < _BLOCK:
            imu._normals, imu._normal_at = self._blocks[k, :_BLOCK].tolist(), at
        else:
            imu._normals, imu._normal_at = [], 0
        pid = fw._controller
        for j, (att, rate) in enumerate(((pid._roll, pid._roll_rate), (pid._pitch, pid._pitch_rate),
                                         (pid._yaw, pid._yaw_rate))):
            att.integral, att.prev_measured = float(self._att_int[k, j]), float(self._att_prev[k, j])
            rate.integral, rate.prev_measured = float(self._rate_int[k, j]), float(self._rate_prev[k, j])
        pid._yaw_desired = float(self._att_des[k, 2])
        pid._rate_desired = tuple(self._rate_des[k].tolist())
        pid._previous_mode = self._prev_mode[k]
        power = fw._power
        power._filtered_vbat = float(self._fv4[k, 0])
        power._requested = tuple(int(r) for r in self._requested[k].tolist())
        duty = self._duty[k].tolist()
        fw._last_duty = duty if not math.isnan(duty[0]) else fw._last_duty
        if self._motor_now > self._joined_at[k]:
            fw._filter_ms = self._motor_now
            fw._motors_were_allowed = bool(self._were_allowed[k])
        fw._smc_duty = None
        self._gain_pending = [(j, f) for j, f in self._gain_pending if j != k]
        self._pending.pop(k, None)
        self._io.discard(k)
        self._in[k] = False
        self._allowed_changed = True
        self._lists_changed()
        fw._fleet = None

    def release_all(self) -> None:
        """Hand every drone back to its own tick and stop listening to them."""
        for k, fw in enumerate(self.firmwares):
            if self._in[k]:
                self.release(fw.index)
            if fw._touch_sink is self._touched:
                fw._touch_sink = None

    def _position(self, i: int) -> int:
        return self._index_of[i]

    @property
    def vector_drones(self) -> tuple[int, ...]:
        """World indices of the drones the arrays run now."""
        return tuple(self.firmwares[k].index for k in self._vec)
