"""Rigid-body and rotor physics of N Crazyflies, stepped at a fixed step (SPEC §1.4-§1.6).

Per drone the state is the thesis's 13-state model (2.22) ``X = [q_GB; ω_B; P_G; V_G]`` plus four
rotors of the DC-motor model (2.35) ``[Ω_i; i_a,i]``. Inputs, held over a step (ZOH, as the thesis
does [A-21]): the PWM duty of each motor (mapped to the drive ratio U_m, see
:mod:`groundstation.control.vehicle.motor_model`), the battery voltage B_e, an external force [N, world
frame] and an
external torque [N·m, body frame].

Dynamics (2.22) with drag (2.13):

    q̇ = ½ q ⊗ [0; ω],   ω̇ = I⁻¹(τ + τ_ext − ω × Iω),   Ṗ = V,
    V̇ = (1/m) R{q} [0, 0, Σ k_l Ω²] − g ẑ − (d_air/m) V + F_ext/m       ([A-6]: F_ext/m)

Integration. The rotors do not depend on the rigid body, and (2.35) is linear for a fixed I_r, so
they are solved exactly over each step (matrix exponential). The inertia switch (2.34) is decided
once per step: I_r⁺ if the I_r⁺ solution ends the step at least as fast as it started (Ω·Ω̇ >= 0 with
Ω >= 0), I_r⁻ otherwise. Deciding on the change over the step rather than on Ω̇ at its start keeps
the choice right when a new input arrives at an equilibrium, where Ω̇(t) is exactly zero.
The rigid body is then integrated with an explicit Runge-Kutta tableau (RK4 by default, or the
5th-order Dormand-Prince weights, [A-21]) driven by the exact rotor speeds at the stage nodes.
Rotor speeds never go below zero. The quaternion is renormalised each step.

Floor. The ground is the plane z = 0. A drone whose step ends below it is put back on it, at rest,
with its roll and pitch levelled and its yaw kept (it sits on its four motor mounts), or upside
down if it arrived with its body z pointing down (so a crash can leave it on its back, as the
firmware's tumble detection expects); the vertical speed at contact is recorded as the impact speed.

Two kernels compute the same step: a vectorised numpy kernel, whose cost barely grows with N, and
a scalar pure-Python kernel, which is faster for one or two drones because numpy's per-call
overhead dominates there. ``backend="auto"`` picks by N; the tests check that both agree.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from groundstation.control.math.runge_kutta import ButcherTableau, tableau
from groundstation.control.vehicle.mixer import MIXER_SIGNS
from groundstation.control.vehicle.motor_model import zoh_discretization
from groundstation.control.vehicle.params import CrazyflieParams, ParameterError

#: Up to this many drones the scalar kernel is faster than the vectorised one (measured with
#: ``groundstation bench sim``; see docs/BENCHMARKS.md).
SCALAR_BACKEND_MAX_DRONES = 3

# State layout of one drone, shared by both kernels:
#   [q0..q3, ωx, ωy, ωz, vx, vy, vz, 1, px, py, pz]
# The vector kernel appends per-stage inputs and per-drone constants as extra columns,
#   [T/m, τ/I (3), F/m − g ẑ (3), γ₂..γ₄ (3), −d/m],
# so that every term of (2.22) is a product of at most three columns with a constant coefficient.
_Q, _W, _V, _ONE, _P = slice(0, 4), slice(4, 7), slice(7, 10), 10, slice(11, 14)
_NSTATE = 14
_TACC, _ANG, _ACC, _GAM, _NDRAG = 14, slice(15, 18), slice(18, 21), slice(21, 24), 24
_NWIDE = 25


def _product_tables() -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Selection and coefficient matrices of the vector kernel's derivative (2.21), (2.22), (2.27).

    ``Y = xs @ SELECT`` gives three factor blocks; ``(Y₁ ⊙ Y₂ ⊙ Y₃) @ COEF`` is the derivative in
    the wide layout (zero in the constant columns).
    """
    q0, q1, q2, q3, wx, wy, wz, vx, vy, vz, one = range(11)
    t, ax, ay, az, fx, fy, fz, g2, g3, g4, nd = range(14, 25)
    terms = [
        # q̇ = ½ q ⊗ [0; ω]
        (0, q1, wx, one, -0.5), (0, q2, wy, one, -0.5), (0, q3, wz, one, -0.5),
        (1, q0, wx, one, 0.5), (1, q2, wz, one, 0.5), (1, q3, wy, one, -0.5),
        (2, q0, wy, one, 0.5), (2, q3, wx, one, 0.5), (2, q1, wz, one, -0.5),
        (3, q0, wz, one, 0.5), (3, q1, wy, one, 0.5), (3, q2, wx, one, -0.5),
        # ω̇ = τ/I + γ ⊙ (ωyωz, ωxωz, ωxωy)
        (4, g2, wy, wz, 1.0), (4, ax, one, one, 1.0),
        (5, g3, wx, wz, 1.0), (5, ay, one, one, 1.0),
        (6, g4, wx, wy, 1.0), (6, az, one, one, 1.0),
        # V̇ = (T/m) R{q} ẑ − (d/m) V + F/m − g ẑ
        (7, t, q1, q3, 2.0), (7, t, q0, q2, 2.0), (7, nd, vx, one, 1.0), (7, fx, one, one, 1.0),
        (8, t, q2, q3, 2.0), (8, t, q0, q1, -2.0), (8, nd, vy, one, 1.0), (8, fy, one, one, 1.0),
        (9, t, q0, q0, 1.0), (9, t, q1, q1, -1.0), (9, t, q2, q2, -1.0), (9, t, q3, q3, 1.0),
        (9, nd, vz, one, 1.0), (9, fz, one, one, 1.0),
        # Ṗ = V
        (11, vx, one, one, 1.0), (12, vy, one, one, 1.0), (13, vz, one, one, 1.0),
    ]
    k = len(terms)
    select = np.zeros((_NWIDE, 3 * k))
    coef = np.zeros((k, _NWIDE))
    for i, (out, a, b, c, value) in enumerate(terms):
        select[a, i] = select[b, k + i] = select[c, 2 * k + i] = 1.0
        coef[i, out] = value
    return select, coef


_SELECT, _COEF = _product_tables()
_NTERMS = _COEF.shape[0]


@dataclass(frozen=True)
class DroneState:
    """A copy of one drone's physical state (SI units; world frame Z up; q scalar-first)."""

    quaternion: NDArray[np.float64]
    """q_GB [w, x, y, z], body to world."""
    angular_velocity: NDArray[np.float64]
    """ω_B [rad/s] in the body frame."""
    position: NDArray[np.float64]
    """P_G [m]."""
    velocity: NDArray[np.float64]
    """V_G [m/s]."""
    rotor_speed: NDArray[np.float64]
    """Ω_1..4 [rad/s]."""
    motor_current: NDArray[np.float64]
    """i_a,1..4 [A]."""
    on_ground: bool
    """True if the last step ended in contact with the floor."""


@dataclass(frozen=True)
class _Constants:
    """Per-drone constants of the step, precomputed once from :class:`CrazyflieParams`."""

    inv_mass: float
    drag_over_mass: float
    gravity: float
    inv_inertia: tuple[float, float, float]
    gamma: tuple[float, float, float]
    k_l: float
    arm_k: float  # k_l l / √2
    b: float
    K_I: float
    b_m: float
    # Rotor coefficients per mode (0: accelerating I_r⁺, 1: decelerating I_r⁻): for every stage
    # node τ, Ω(t+τ) = c0 Ω + c1 i + c2 V; then i(t+h) = d0 Ω + d1 i + d2 V.
    omega_coef: tuple[tuple[tuple[float, float, float], ...], tuple[tuple[float, float, float], ...]]
    current_coef: tuple[tuple[float, float, float], tuple[float, float, float]]
    # Drive-ratio map h(d) of groundstation.control.vehicle.motor_model, in closed form.
    map_a: float
    map_b: float
    map_c: float
    map_pwm_max: float
    map_speed_scale: float  # sqrt(g/1000/(4 k_l)) / Ω_ss(U_m=1, V_cal)


def _constants(p: CrazyflieParams, nodes: Sequence[float], step: float) -> _Constants:
    omega_coef = []
    current_coef = []
    for accelerating in (True, False):
        per_node = []
        for c in nodes:
            phi, gamma = zoh_discretization(p.motor, accelerating, c * step)
            per_node.append((float(phi[0, 0]), float(phi[0, 1]), float(gamma[0])))
        omega_coef.append(tuple(per_node))
        phi, gamma = zoh_discretization(p.motor, accelerating, step)
        current_coef.append((float(phi[1, 0]), float(phi[1, 1]), float(gamma[1])))
    ixx, iyy, izz = p.inertia
    full_speed = p.motor.steady_state_speed(p.thrust_map.calibration_voltage)
    return _Constants(
        inv_mass=1.0 / p.total_mass,
        drag_over_mass=p.d_air / p.total_mass,
        gravity=p.gravity,
        inv_inertia=(1.0 / ixx, 1.0 / iyy, 1.0 / izz),
        gamma=p.gamma_rot,
        k_l=p.k_l,
        arm_k=p.k_l * p.arm_length / math.sqrt(2.0),
        b=p.b,
        K_I=p.motor.K_I,
        b_m=p.motor.b_m,
        omega_coef=(omega_coef[0], omega_coef[1]),
        current_coef=(current_coef[0], current_coef[1]),
        map_a=p.thrust_map.a,
        map_b=p.thrust_map.b,
        map_c=p.thrust_map.c,
        map_pwm_max=p.thrust_map.pwm_max,
        map_speed_scale=math.sqrt(p.gravity / 1000.0 / (4.0 * p.k_l)) / full_speed,
    )


class QuadrotorFleet:
    """State and fixed-step physics of N Crazyflies (pure: no clock, no I/O, deterministic).

    Args:
        params: one :class:`CrazyflieParams` per drone (the TRUE plant, perturbed or not).
        step: integration step h [s] (default 1 ms); positive, finite, at most 10 ms.
        integrator: ``"rk4"`` or ``"rk5"`` (Dormand-Prince 5th-order weights, fixed step).
        backend: ``"auto"``, ``"scalar"`` or ``"vector"`` (same results, different speed).
    """

    def __init__(self, params: Sequence[CrazyflieParams], step: float = 1e-3,
                 integrator: str = "rk4", backend: str = "auto") -> None:
        if (not isinstance(step, int | float) or isinstance(step, bool)
                or not math.isfinite(step) or step <= 0.0):
            raise ParameterError(
                f"physics step must be a positive finite number of seconds, got {step!r}")
        if step > 0.01:
            raise ParameterError(f"physics step {step} s is too coarse for the rotor and attitude "
                                 "dynamics; expected at most 0.01 s")
        params = list(params)
        if not params:
            raise ParameterError("a fleet needs at least one drone")
        for i, p in enumerate(params):
            if not isinstance(p, CrazyflieParams):
                raise ParameterError(f"params[{i}] must be CrazyflieParams, got {type(p).__name__}")
        if backend not in ("auto", "scalar", "vector"):
            raise ParameterError(
                f"unknown backend {backend!r}; expected 'auto', 'scalar' or 'vector'")
        self.params: tuple[CrazyflieParams, ...] = tuple(params)
        self.n = len(params)
        self.step_size = float(step)
        self.tableau: ButcherTableau = tableau(integrator)
        self.backend = (("scalar" if self.n <= SCALAR_BACKEND_MAX_DRONES else "vector")
                        if backend == "auto" else backend)
        nodes = self.tableau.distinct_nodes
        if nodes[0] != 0.0 or nodes[-1] != 1.0:
            raise ParameterError(f"integrator {integrator!r} must have nodes spanning [0, 1]")
        self._nodes = nodes
        self._stage_node = tuple(nodes.index(c) for c in self.tableau.c)
        h = self.step_size
        self._stage_terms = tuple(tuple((j, h * a) for j, a in enumerate(row) if a != 0.0)
                                  for row in self.tableau.a)
        self._weights = tuple((j, h * b) for j, b in enumerate(self.tableau.b) if b != 0.0)
        self._consts = [_constants(p, nodes, h) for p in params]
        self.steps_taken = 0
        n = self.n
        # Canonical state as arrays; the scalar kernel works on lists and syncs on access.
        self._x = np.zeros((n, _NSTATE))
        self._x[:, 0] = 1.0
        self._x[:, _ONE] = 1.0
        self._z = np.zeros((n, 4, 3))  # per rotor [Ω, i_a, applied voltage B_e·U_m]
        self._drive = np.zeros((n, 4))
        self._voltage = np.array([p.battery_voltage for p in params])
        self._force = np.zeros((n, 3))
        self._torque = np.zeros((n, 3))
        self.on_ground = np.zeros(n, dtype=bool)
        self._any_on_ground = False
        self.last_impact_speed = np.zeros(n)
        self.max_impact_speed = np.zeros(n)
        self._scalar_dirty = False
        if self.backend == "vector":
            self._setup_vector()
        else:
            self._setup_scalar()
        self._inputs_changed()

    # ------------------------------------------------------------------ inputs

    def set_motor_duty(self, duty: ArrayLike) -> None:
        """PWM duty [0, 1] per motor, shape (N, 4) (or (4,) for all drones). Clipped to [0, 1];
        non-finite values raise. The duty is mapped to the drive ratio U_m = h(d)."""
        d = np.clip(self._checked(duty, (self.n, 4), "motor duty"), 0.0, 1.0)
        u = np.empty_like(d)
        for i, c in enumerate(self._consts):
            pwm = d[i] * c.map_pwm_max
            grams = np.maximum((c.map_a * pwm + c.map_b) * pwm + c.map_c, 0.0)
            u[i] = np.minimum(np.sqrt(grams) * c.map_speed_scale, 1.0)
        self._drive[:] = u
        self._inputs_changed()

    def set_drone_motor_duty(self, index: int, duty: Sequence[float]) -> None:
        """Fast path of :meth:`set_motor_duty` for one drone (four floats, same map and clipping),
        for the simulated firmware that sets its motors every millisecond."""
        c = self._consts[index]
        u = []
        for d in duty:
            d = float(d)
            if not math.isfinite(d):
                raise ParameterError(f"motor duty must be finite, got {list(duty)}")
            d = min(max(d, 0.0), 1.0)
            pwm = d * c.map_pwm_max
            grams = max((c.map_a * pwm + c.map_b) * pwm + c.map_c, 0.0)
            u.append(min(math.sqrt(grams) * c.map_speed_scale, 1.0))
        if len(u) != 4:
            raise ParameterError(f"motor duty of one drone must be 4 numbers, got {list(duty)}")
        self._drive[index] = u
        self._drone_inputs_changed(index)

    def set_drone_battery_voltage(self, index: int, voltage: float) -> None:
        """Fast path of :meth:`set_battery_voltage` for one drone [V], in [0, 5]."""
        v = float(voltage)
        if not math.isfinite(v) or not 0.0 <= v <= 5.0:
            raise ParameterError(f"battery voltage must be within [0, 5] V, got {voltage!r}")
        self._voltage[index] = v
        self._drone_inputs_changed(index)

    def _drone_inputs_changed(self, i: int) -> None:
        v = float(self._voltage[i])
        applied = [float(u) * v for u in self._drive[i]]
        if self.backend == "vector":
            self._z[i, :, 2] = applied
        else:
            self._s_inputs[i] = (applied, self._s_inputs[i][1])

    def sensor_truth(self, index: int) -> tuple[tuple[float, float, float], tuple[float, float, float],
                                                float, tuple[float, float, float, float]]:
        """What the simulated sensors need of drone ``index``, as floats: body rates ω_B [rad/s],
        specific force in the body frame [m/s²] (see :meth:`specific_force_body`), height z [m],
        and rotor speeds Ω [rad/s]. Cheaper than :meth:`state` + :meth:`specific_force_body`."""
        if self.backend == "scalar":
            x = self._s_x[index]
            om = self._s_om[index]
        else:
            x = self._x[index, :_NSTATE].tolist()
            om = self._z[index, :, 0].tolist()
        q0, q1, q2, q3 = x[0], x[1], x[2], x[3]
        c = self._consts[index]
        if self.on_ground[index]:
            wx, wy, wz = 0.0, 0.0, c.gravity
            thrust = 0.0
        else:
            f = self._force[index]
            dm = c.drag_over_mass
            wx = float(f[0]) * c.inv_mass - dm * x[7]
            wy = float(f[1]) * c.inv_mass - dm * x[8]
            wz = float(f[2]) * c.inv_mass - dm * x[9]
            thrust = c.k_l * (om[0] * om[0] + om[1] * om[1] + om[2] * om[2] + om[3] * om[3]) * c.inv_mass
        # R{q}ᵀ w
        sx = ((q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3) * wx + 2 * (q1 * q2 + q0 * q3) * wy
              + 2 * (q1 * q3 - q0 * q2) * wz)
        sy = (2 * (q1 * q2 - q0 * q3) * wx + (q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3) * wy
              + 2 * (q2 * q3 + q0 * q1) * wz)
        sz = (2 * (q1 * q3 + q0 * q2) * wx + 2 * (q2 * q3 - q0 * q1) * wy
              + (q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3) * wz + thrust)
        return (x[4], x[5], x[6]), (sx, sy, sz), x[13], (om[0], om[1], om[2], om[3])

    def set_drive_ratio(self, drive_ratio: ArrayLike) -> None:
        """Set U_m ∈ [0, 1] of (2.33) directly (bypassing the PWM map), shape (N, 4)."""
        u = self._checked(drive_ratio, (self.n, 4), "drive ratio")
        self._drive[:] = np.clip(u, 0.0, 1.0)
        self._inputs_changed()

    def set_battery_voltage(self, voltage: ArrayLike) -> None:
        """Battery voltage B_e [V] per drone, shape (N,), in [0, 5]."""
        v = self._checked(voltage, (self.n,), "battery voltage")
        if np.any(v < 0.0) or np.any(v > 5.0):
            raise ParameterError(f"battery voltage must be within [0, 5] V, got {v.tolist()}")
        self._voltage[:] = v
        self._inputs_changed()

    def set_external_wrench(self, force_world: ArrayLike, torque_body: ArrayLike) -> None:
        """External force [N] in the world frame and torque [N·m] in the body frame, (N, 3)."""
        self._force[:] = self._checked(force_world, (self.n, 3), "external force")
        self._torque[:] = self._checked(torque_body, (self.n, 3), "external torque")
        self._inputs_changed()

    @property
    def drive_ratio(self) -> NDArray[np.float64]:
        """Current U_m per motor, (N, 4) copy."""
        return self._drive.copy()

    @property
    def battery_voltage(self) -> NDArray[np.float64]:
        """Current B_e [V] per drone, (N,) copy."""
        return self._voltage.copy()

    @staticmethod
    def _checked(value: ArrayLike, shape: tuple[int, ...], what: str) -> NDArray:
        a = np.asarray(value, dtype=np.float64)
        try:
            a = np.broadcast_to(a, shape)
        except ValueError:
            raise ParameterError(f"{what} must have shape {shape}, got {a.shape}") from None
        if not np.all(np.isfinite(a)):
            raise ParameterError(f"{what} must be finite, got {a.tolist()}")
        return a

    def _inputs_changed(self) -> None:
        applied = self._drive * self._voltage[:, None]
        inv_m = np.array([[c.inv_mass] for c in self._consts])
        inv_i = np.array([c.inv_inertia for c in self._consts])
        grav = np.array([[0.0, 0.0, c.gravity] for c in self._consts])
        acc_const = self._force * inv_m - grav
        tau_acc = self._torque * inv_i
        if self.backend == "vector":
            self._z[:, :, 2] = applied
            self._x[:, _ACC] = acc_const
            self._v_tau_acc[:, 1:4, 0] = tau_acc
        else:
            volts = applied.tolist()
            ext = np.concatenate((acc_const, tau_acc), axis=1).tolist()
            self._s_inputs = [(volts[i], tuple(ext[i])) for i in range(self.n)]

    # ------------------------------------------------------------------ state access

    def set_state(self, index: int, *, position: ArrayLike = (0.0, 0.0, 0.0),
                  quaternion: ArrayLike = (1.0, 0.0, 0.0, 0.0),
                  velocity: ArrayLike = (0.0, 0.0, 0.0),
                  angular_velocity: ArrayLike = (0.0, 0.0, 0.0),
                  rotor_speed: ArrayLike | None = None,
                  motor_current: ArrayLike | None = None) -> None:
        """Place drone ``index``. Rotor speeds default to 0; the current defaults to the steady
        state of the given rotor speeds (so spinning rotors start in equilibrium)."""
        if not isinstance(index, int | np.integer) or not 0 <= index < self.n:
            raise ParameterError(f"drone index {index!r} out of range 0..{self.n - 1}")
        self._sync_to_arrays()
        q = np.asarray(quaternion, dtype=np.float64)
        nq = float(np.linalg.norm(q)) if q.shape == (4,) else 0.0
        if q.shape != (4,) or not math.isfinite(nq) or nq == 0.0:
            raise ParameterError(f"quaternion must be 4 finite numbers, not all zero; got {q!r}")
        row = np.empty(_NSTATE)
        row[_Q] = q / nq
        row[_W] = self._vec(angular_velocity, 3, "angular velocity")
        row[_V] = self._vec(velocity, 3, "velocity")
        row[_ONE] = 1.0
        row[_P] = self._vec(position, 3, "position")
        self._x[index, :_NSTATE] = row
        om = np.zeros(4) if rotor_speed is None else self._vec(rotor_speed, 4, "rotor speed")
        if np.any(om < 0.0):
            raise ParameterError(f"rotor speeds must be >= 0 rad/s, got {om.tolist()}")
        motor = self.params[index].motor
        self._z[index, :, 0] = om
        self._z[index, :, 1] = (om * motor.b_m / motor.K_I if motor_current is None
                                else self._vec(motor_current, 4, "motor current"))
        self.on_ground[index] = False
        self._any_on_ground = bool(self.on_ground.any())
        self._sync_from_arrays()

    @staticmethod
    def _vec(value: ArrayLike, size: int, what: str) -> NDArray:
        v = np.asarray(value, dtype=np.float64).reshape(-1)
        if v.shape != (size,) or not np.all(np.isfinite(v)):
            raise ParameterError(f"{what} must be {size} finite numbers, got {value!r}")
        return v

    def state(self, index: int) -> DroneState:
        """A copy of drone ``index``'s state."""
        self._sync_to_arrays()
        x = self._x[index]
        return DroneState(quaternion=x[_Q].copy(), angular_velocity=x[_W].copy(),
                          position=x[_P].copy(), velocity=x[_V].copy(),
                          rotor_speed=self._z[index, :, 0].copy(),
                          motor_current=self._z[index, :, 1].copy(),
                          on_ground=bool(self.on_ground[index]))

    @property
    def positions(self) -> NDArray[np.float64]:
        """P_G [m] of all drones, (N, 3) copy."""
        self._sync_to_arrays()
        return self._x[:, _P].copy()

    @property
    def quaternions(self) -> NDArray[np.float64]:
        """q_GB of all drones, (N, 4) copy."""
        self._sync_to_arrays()
        return self._x[:, _Q].copy()

    @property
    def velocities(self) -> NDArray[np.float64]:
        """V_G [m/s], (N, 3) copy."""
        self._sync_to_arrays()
        return self._x[:, _V].copy()

    @property
    def angular_velocities(self) -> NDArray[np.float64]:
        """ω_B [rad/s], (N, 3) copy."""
        self._sync_to_arrays()
        return self._x[:, _W].copy()

    @property
    def rotor_speeds(self) -> NDArray[np.float64]:
        """Ω [rad/s], (N, 4) copy."""
        self._sync_to_arrays()
        return self._z[:, :, 0].copy()

    @property
    def motor_currents(self) -> NDArray[np.float64]:
        """i_a [A], (N, 4) copy."""
        self._sync_to_arrays()
        return self._z[:, :, 1].copy()

    def specific_force_body(self, index: int | None = None) -> NDArray[np.float64]:
        """What an ideal accelerometer measures [m/s²], body frame, (N, 3): R{q}ᵀ (V̇ + g ẑ);
        with ``index``, only that drone's (3,).

        In flight this is ``(T/m) ẑ + R{q}ᵀ (F_ext − d_air V)/m`` with the current rotor speeds
        (the thrust is along body z; gravity is not felt). On the floor the ground carries the
        drone, so it is ``R{q}ᵀ g ẑ`` (+g on body z when level) [A-19].
        """
        self._sync_to_arrays()
        indices = range(self.n) if index is None else (index,)
        out = np.empty((self.n if index is None else 1, 3))
        q = self._x[:, _Q]
        v = self._x[:, _V]
        om = self._z[:, :, 0]
        for row, i in enumerate(indices):
            c = self._consts[i]
            qi = q[i]
            if self.on_ground[i]:
                world = np.array([0.0, 0.0, c.gravity])
                thrust = 0.0
            else:
                world = (self._force[i] - self.params[i].d_air * v[i]) * c.inv_mass
                thrust = c.k_l * float(np.sum(om[i] * om[i])) * c.inv_mass
            # R{q}ᵀ w for unit q
            w0, w1, w2, w3 = qi
            rt = np.array([
                [w0 * w0 + w1 * w1 - w2 * w2 - w3 * w3, 2 * (w1 * w2 + w0 * w3), 2 * (w1 * w3 - w0 * w2)],
                [2 * (w1 * w2 - w0 * w3), w0 * w0 - w1 * w1 + w2 * w2 - w3 * w3, 2 * (w2 * w3 + w0 * w1)],
                [2 * (w1 * w3 + w0 * w2), 2 * (w2 * w3 - w0 * w1), w0 * w0 - w1 * w1 - w2 * w2 + w3 * w3],
            ])
            out[row] = rt @ world
            out[row, 2] += thrust
        return out if index is None else out[0]

    def state_vector(self) -> NDArray[np.float64]:
        """All states as one (N, 21) array [q, ω, P, V, Ω, i_a] (for logging and determinism)."""
        self._sync_to_arrays()
        x = self._x
        return np.concatenate((x[:, _Q], x[:, _W], x[:, _P], x[:, _V], self._z[:, :, 0],
                               self._z[:, :, 1]), axis=1)

    # ------------------------------------------------------------------ stepping

    def step(self, count: int = 1) -> None:
        """Advance all drones by ``count`` steps of h with the inputs held."""
        if self.backend == "vector":
            for _ in range(count):
                self._step_vector()
        else:
            step_one = self._step_scalar
            for _ in range(count):
                step_one()
        self.steps_taken += count

    @staticmethod
    def _contact_reset(q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        """Attitude of a drone put back on the floor: level with its yaw kept, or, if it arrived
        with its body z pointing down, upside down (rolled by 180°) with its yaw kept."""
        q0, q1, q2, q3 = q
        yaw = math.atan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3))
        c, s = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
        if q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3 < 0.0:  # R33 < 0: upside down
            return 0.0, c, s, 0.0  # q_z(yaw) ⊗ q_x(π)
        return c, 0.0, 0.0, s

    # ---- vector kernel

    def _setup_vector(self) -> None:
        c = self._consts
        n = self.n
        s = len(self._nodes)
        # The vector kernel keeps its state transposed, (25, N): every row is contiguous, which
        # makes numpy's small-array operations cheaper. self._x stays an (N, 25) view of it.
        wide = np.zeros((_NWIDE, n))
        wide[:_NSTATE] = self._x.T
        wide[_GAM] = np.array([k.gamma for k in c]).T
        wide[_NDRAG] = [-k.drag_over_mass for k in c]
        self._X = wide
        self._x = wide.T
        # [Ω, i, V] -> [Ω(t + c_j h) for each node, i(t + h)] for I_r⁺, then the same for I_r⁻.
        maps = np.zeros((n, 3, 2 * (s + 1)))
        for i, k in enumerate(c):
            for mode in (0, 1):
                base = mode * (s + 1)
                for j, coef in enumerate(k.omega_coef[mode]):
                    maps[i, :, base + j] = coef
                maps[i, :, base + s] = k.current_coef[mode]
        self._v_motor_maps = maps
        # Mixer (2.9a) with rows scaled to accelerations: T/m and τ/I.
        row_scale = np.array(
            [[k.k_l * k.inv_mass, k.arm_k * k.inv_inertia[0], k.arm_k * k.inv_inertia[1],
              k.b * k.inv_inertia[2]] for k in c])
        self._v_mixer = row_scale[:, :, None] * MIXER_SIGNS[None, :, :]  # (N, 4, 4)
        self._v_tau_acc = np.zeros((n, 4, 1))  # row 0 (thrust) stays 0
        # Stage algebra on the products P_j: f_s = SELECTᵀ x_node(s) + Σ_j h a_sj (SELECTᵀ COEFᵀ) P_j.
        self._v_select_t = np.ascontiguousarray(_SELECT.T)
        self._v_coef_t = np.ascontiguousarray(_COEF.T)
        chain = self._v_select_t @ self._v_coef_t
        self._v_stage_maps = tuple(tuple((j, ha * chain) for j, ha in terms)
                                   for terms in self._stage_terms)
        self._v_products = np.zeros((self.tableau.stages, _NTERMS, n))
        self._v_hb = np.array([self.step_size * b for b in self.tableau.b])
        self._v_ones4 = np.ones(4)
        self._v_x_nodes = np.zeros((s, _NWIDE, n))
        self._v_tmp = np.zeros((3 * _NTERMS, n))

    def _step_vector(self) -> None:
        n = self.n
        s = len(self._nodes)
        z = self._z
        # Rotors: exact solution of (2.35), I_r chosen by sign(Ω·Ω̇) at the step start (2.34).
        both = z @ self._v_motor_maps
        accelerating = both[..., s - 1] >= z[:, :, 0]
        r = np.where(accelerating[..., None], both[..., :s + 1], both[..., s + 1:])
        om_nodes = np.maximum(r[..., :s], 0.0)
        acc = np.matmul(self._v_mixer, om_nodes * om_nodes)  # (N, 4, S): T/m, τ/I
        acc += self._v_tau_acc
        # Rigid body (2.22): explicit Runge-Kutta driven by the rotor speeds at the stage nodes.
        x = self._X
        x_nodes = self._v_x_nodes
        x_nodes[:] = x
        x_nodes[:, 14:18, :] = acc.transpose(2, 1, 0)
        f_nodes = self._v_select_t @ x_nodes  # (S, 3K, N)
        k = _NTERMS
        prods = self._v_products
        tmp = self._v_tmp
        for stage, node in enumerate(self._stage_node):
            f = f_nodes[node]
            maps = self._v_stage_maps[stage]
            if maps:
                f = f + np.matmul(maps[0][1], prods[maps[0][0]], out=tmp)
                for j, m in maps[1:]:
                    f += np.matmul(m, prods[j], out=tmp)
            np.multiply(f[:k], f[k:2 * k], out=prods[stage])
            prods[stage] *= f[2 * k:]
        weighted = (self._v_hb @ prods.reshape(prods.shape[0], -1)).reshape(k, n)
        xn = x + self._v_coef_t @ weighted
        q = xn[0:4]
        q *= 1.0 / np.sqrt(self._v_ones4 @ (q * q))
        z[:, :, 0] = om_nodes[..., s - 1]
        z[:, :, 1] = r[..., s]
        self._X = xn
        self._x = xn.T
        if xn[13].min() < 0.0:
            below = xn[13] < 0.0
            self._floor_contact_vector(self._x, np.flatnonzero(below))
            self.on_ground[:] = below
            self._any_on_ground = True
        elif self._any_on_ground:
            self.on_ground[:] = False
            self._any_on_ground = False

    def _floor_contact_vector(self, x: NDArray, idx: NDArray) -> None:
        for i in idx.tolist():
            row = x[i]
            impact = max(-float(row[9]), 0.0)
            if not self.on_ground[i]:
                self.last_impact_speed[i] = impact
            self.max_impact_speed[i] = max(self.max_impact_speed[i], impact)
            r0, r1, r2, r3 = self._contact_reset((row[0], row[1], row[2], row[3]))
            px, py = row[11], row[12]
            row[:_NSTATE] = 0.0
            row[0], row[1], row[2], row[3], row[_ONE], row[11], row[12] = r0, r1, r2, r3, 1.0, px, py

    # ---- scalar kernel

    def _setup_scalar(self) -> None:
        make = (self._make_scalar_rk4 if self.tableau.name == "rk4"
                else self._make_scalar_generic)
        self._s_steppers = [make(c) for c in self._consts]
        self._sync_from_arrays()

    def _sync_from_arrays(self) -> None:
        if self.backend != "scalar":
            return
        self._s_x = self._x.tolist()
        self._s_om = self._z[:, :, 0].tolist()
        self._s_ia = self._z[:, :, 1].tolist()
        self._scalar_dirty = False

    def _sync_to_arrays(self) -> None:
        if not self._scalar_dirty:
            return
        self._x = np.array(self._s_x)
        self._z[:, :, 0] = self._s_om
        self._z[:, :, 1] = self._s_ia
        self._scalar_dirty = False

    def _scalar_rotors(self, c: _Constants):
        """Closure: exact rotor update; returns (Ω² at every node, new Ω, new i_a)."""
        omega_plus, omega_minus = c.omega_coef
        cur_plus, cur_minus = c.current_coef
        n_nodes = len(self._nodes)
        last = n_nodes - 1
        sqrt = math.sqrt

        def rotors(om, ia, volts):
            nodes_sq = [[0.0, 0.0, 0.0, 0.0] for _ in range(n_nodes)]
            new_om = [0.0, 0.0, 0.0, 0.0]
            new_ia = [0.0, 0.0, 0.0, 0.0]
            for m in range(4):
                o = om[m]
                i = ia[m]
                v = volts[m]
                a0, a1, a2 = omega_plus[last]
                if a0 * o + a1 * i + a2 * v >= o:
                    coefs, cc = omega_plus, cur_plus
                else:
                    coefs, cc = omega_minus, cur_minus
                for k in range(n_nodes):
                    a0, a1, a2 = coefs[k]
                    w = a0 * o + a1 * i + a2 * v
                    if w < 0.0:
                        w = 0.0
                    nodes_sq[k][m] = w * w
                new_om[m] = sqrt(nodes_sq[last][m])
                new_ia[m] = cc[0] * o + cc[1] * i + cc[2] * v
            return nodes_sq, new_om, new_ia

        return rotors

    @staticmethod
    def _node_accelerations(c: _Constants, nodes_sq, tau_acc):
        """Per node: (T/m, τ_x/I_xx + τext, τ_y/I_yy + τext, τ_z/I_zz + τext) from Ω²."""
        klm = c.k_l * c.inv_mass
        akx, aky = c.arm_k * c.inv_inertia[0], c.arm_k * c.inv_inertia[1]
        bz = c.b * c.inv_inertia[2]
        tx, ty, tz = tau_acc
        return [(klm * (s1 + s2 + s3 + s4), akx * (-s1 - s2 + s3 + s4) + tx,
                 aky * (-s1 + s2 + s3 - s4) + ty, bz * (-s1 + s2 - s3 + s4) + tz)
                for s1, s2, s3, s4 in nodes_sq]

    def _make_scalar_rk4(self, c: _Constants):
        """Closure: one RK4 step of one drone, unrolled on floats (the fast path for small N)."""
        h = self.step_size
        hh, h6 = 0.5 * h, h / 6.0
        dm = c.drag_over_mass
        g2, g3, g4 = c.gamma
        rotors = self._scalar_rotors(c)
        node_acc = self._node_accelerations
        sqrt = math.sqrt

        def deriv(q0, q1, q2, q3, wx, wy, wz, vx, vy, vz, ta, aa, ab, ac, fx, fy, fz):
            return (
                -0.5 * (q1 * wx + q2 * wy + q3 * wz),
                0.5 * (q0 * wx + q2 * wz - q3 * wy),
                0.5 * (q0 * wy + q3 * wx - q1 * wz),
                0.5 * (q0 * wz + q1 * wy - q2 * wx),
                aa + g2 * wy * wz,
                ab + g3 * wx * wz,
                ac + g4 * wx * wy,
                ta * 2.0 * (q1 * q3 + q0 * q2) + fx - dm * vx,
                ta * 2.0 * (q2 * q3 - q0 * q1) + fy - dm * vy,
                ta * (q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3) + fz - dm * vz,
            )

        def stepper(x, om, ia, volts, ext):
            fx, fy, fz, tx, ty, tz = ext
            nodes_sq, new_om, new_ia = rotors(om, ia, volts)
            (t0, a0, b0, c0), (t1, a1, b1, c1), (t2, a2, b2, c2) = node_acc(
                c, nodes_sq, (tx, ty, tz))
            q0, q1, q2, q3, wx, wy, wz, vx, vy, vz, _, px, py, pz = x
            k1 = deriv(q0, q1, q2, q3, wx, wy, wz, vx, vy, vz, t0, a0, b0, c0, fx, fy, fz)
            v1x, v1y, v1z = vx, vy, vz
            v2x, v2y, v2z = vx + hh * k1[7], vy + hh * k1[8], vz + hh * k1[9]
            k2 = deriv(q0 + hh * k1[0], q1 + hh * k1[1], q2 + hh * k1[2], q3 + hh * k1[3],
                       wx + hh * k1[4], wy + hh * k1[5], wz + hh * k1[6], v2x, v2y, v2z,
                       t1, a1, b1, c1, fx, fy, fz)
            v3x, v3y, v3z = vx + hh * k2[7], vy + hh * k2[8], vz + hh * k2[9]
            k3 = deriv(q0 + hh * k2[0], q1 + hh * k2[1], q2 + hh * k2[2], q3 + hh * k2[3],
                       wx + hh * k2[4], wy + hh * k2[5], wz + hh * k2[6], v3x, v3y, v3z,
                       t1, a1, b1, c1, fx, fy, fz)
            v4x, v4y, v4z = vx + h * k3[7], vy + h * k3[8], vz + h * k3[9]
            k4 = deriv(q0 + h * k3[0], q1 + h * k3[1], q2 + h * k3[2], q3 + h * k3[3],
                       wx + h * k3[4], wy + h * k3[5], wz + h * k3[6], v4x, v4y, v4z,
                       t2, a2, b2, c2, fx, fy, fz)
            n0 = q0 + h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
            n1 = q1 + h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
            n2 = q2 + h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2])
            n3 = q3 + h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3])
            inv = 1.0 / sqrt(n0 * n0 + n1 * n1 + n2 * n2 + n3 * n3)
            xn = [
                n0 * inv, n1 * inv, n2 * inv, n3 * inv,
                wx + h6 * (k1[4] + 2.0 * (k2[4] + k3[4]) + k4[4]),
                wy + h6 * (k1[5] + 2.0 * (k2[5] + k3[5]) + k4[5]),
                wz + h6 * (k1[6] + 2.0 * (k2[6] + k3[6]) + k4[6]),
                vx + h6 * (k1[7] + 2.0 * (k2[7] + k3[7]) + k4[7]),
                vy + h6 * (k1[8] + 2.0 * (k2[8] + k3[8]) + k4[8]),
                vz + h6 * (k1[9] + 2.0 * (k2[9] + k3[9]) + k4[9]),
                1.0,
                px + h6 * (v1x + 2.0 * (v2x + v3x) + v4x),
                py + h6 * (v1y + 2.0 * (v2y + v3y) + v4y),
                pz + h6 * (v1z + 2.0 * (v2z + v3z) + v4z),
            ]
            return xn, new_om, new_ia

        return stepper

    def _make_scalar_generic(self, c: _Constants):
        """Closure: one step of any explicit tableau for one drone, on lists of floats."""
        dm = c.drag_over_mass
        g2, g3, g4 = c.gamma
        rotors = self._scalar_rotors(c)
        node_acc = self._node_accelerations
        stage_node = self._stage_node
        stage_terms = self._stage_terms
        weights = self._weights
        sqrt = math.sqrt

        def deriv(x, ta, aa, ab, ac, fx, fy, fz):
            q0, q1, q2, q3, wx, wy, wz, vx, vy, vz = x[:10]
            return [
                -0.5 * (q1 * wx + q2 * wy + q3 * wz),
                0.5 * (q0 * wx + q2 * wz - q3 * wy),
                0.5 * (q0 * wy + q3 * wx - q1 * wz),
                0.5 * (q0 * wz + q1 * wy - q2 * wx),
                aa + g2 * wy * wz, ab + g3 * wx * wz, ac + g4 * wx * wy,
                ta * 2.0 * (q1 * q3 + q0 * q2) + fx - dm * vx,
                ta * 2.0 * (q2 * q3 - q0 * q1) + fy - dm * vy,
                ta * (q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3) + fz - dm * vz,
                0.0, vx, vy, vz,
            ]

        def stepper(x, om, ia, volts, ext):
            fx, fy, fz, tx, ty, tz = ext
            nodes_sq, new_om, new_ia = rotors(om, ia, volts)
            acc = node_acc(c, nodes_sq, (tx, ty, tz))
            ks: list[list[float]] = []
            for stage, node in enumerate(stage_node):
                xs = list(x)
                for j, ha in stage_terms[stage]:
                    kj = ks[j]
                    for e in range(_NSTATE):
                        xs[e] += ha * kj[e]
                ta, aa, ab, ac = acc[node]
                ks.append(deriv(xs, ta, aa, ab, ac, fx, fy, fz))
            xn = list(x)
            for j, hb in weights:
                kj = ks[j]
                for e in range(_NSTATE):
                    xn[e] += hb * kj[e]
            inv = 1.0 / sqrt(xn[0] * xn[0] + xn[1] * xn[1] + xn[2] * xn[2] + xn[3] * xn[3])
            for e in range(4):
                xn[e] *= inv
            return xn, new_om, new_ia

        return stepper

    def _step_scalar(self) -> None:
        on_ground = self.on_ground
        for i, stepper in enumerate(self._s_steppers):
            volts, ext = self._s_inputs[i]
            xn, om, ia = stepper(self._s_x[i], self._s_om[i], self._s_ia[i], volts, ext)
            if xn[13] < 0.0:
                impact = max(-xn[9], 0.0)
                if not on_ground[i]:
                    self.last_impact_speed[i] = impact
                if impact > self.max_impact_speed[i]:
                    self.max_impact_speed[i] = impact
                r0, r1, r2, r3 = self._contact_reset((xn[0], xn[1], xn[2], xn[3]))
                xn = [r0, r1, r2, r3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, xn[11], xn[12], 0.0]
                on_ground[i] = True
                self._any_on_ground = True
            elif self._any_on_ground and on_ground[i]:
                on_ground[i] = False
            self._s_x[i] = xn
            self._s_om[i] = om
            self._s_ia[i] = ia
        self._scalar_dirty = True
