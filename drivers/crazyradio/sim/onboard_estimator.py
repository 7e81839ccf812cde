"""The Crazyflie firmware's onboard state estimators, simplified, for the simulated firmware.

Two estimators, selected in the firmware by the parameter ``stabilizer.estimator``
(``StateEstimatorType`` in crazyflie-firmware ``src/modules/interface/estimator/estimator.h``:
0 auto-select, 1 complementary, 2 Kalman; the default is complementary, ``estimator.c``):

* :class:`ComplementaryEstimator`: Mahony attitude filter on gyro + accelerometer
  (``sensfusion6.c``, run at 250 Hz by ``estimator_complementary.c``) and the altitude-only
  position estimator (``position_estimator_altitude.c``, 100 Hz). There is no magnetometer, so
  **yaw is unobserved**: it starts at 0 at boot (the heading the drone was switched on with; the
  simulator passes the world's start heading, as if the gyro had followed the drone turned by hand)
  and drifts with the gyro's z bias. x = y = 0 and z is the IIR-filtered barometer altitude
  above SEA LEVEL (not zeroed at boot). External position/pose packets are dropped.
* :class:`KalmanEstimator`: the error-state EKF of ``kalman_core.c`` / ``estimator_kalman.c``
  (state: world position, body-frame velocity, attitude error; attitude kept as a quaternion),
  IMU prediction at 100 Hz, fusing ``extpos`` (position, σ = ``locSrv.extPosStdDev``) and
  ``extpose`` (position and quaternion, σ = ``extPosStdDev`` and ``extQuatStdDev``). With extpose
  yaw is observed directly; with extpos only it is observable only through horizontal
  acceleration, so a hovering drone keeps whatever yaw it booted with. It resets itself when the
  state leaves its bounds (``kalman_supervisor.c``: |position| > 100 m or |velocity| > 10 m/s).

Units are the FIRMWARE's (this module lives in ``drivers/crazyradio``): gyro in deg/s, accelerometer
in g, angles in degrees, position in m. Attitude output follows the firmware's ``state_t``:
roll and yaw right-handed, **pitch in the legacy sign (positive = nose UP = −RH pitch)**, and the
quaternion (scalar first here, w, x, y, z) right-handed and NOT pitch-negated
(crtp-firmware.md §8.1; ``sensfusion6GetEulerRPY`` "Pitch seems to be inverted";
``kalmanCoreExternalizeState``).

Facts (gains, rates, defaults, bounds) are taken from crazyflie-firmware at commit 2a18fc2
(2026-08-21); the code is written anew from the equations. Where this implementation departs from
the firmware on purpose, the docstring of the method says so and why. Everything is pure: no
clock, no threads, no I/O; every time step is passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from groundstation.control.math import quaternion as quat

FloatArray = NDArray[np.float64]

#: Gravity [m/s²] the firmware uses to turn g into m/s² (``GRAVITY_MAGNITUDE``,
#: ``src/utils/interface/physicalConstants.h``; also the ``G`` of position_estimator_altitude.c).
GRAVITY_MAGNITUDE: float = 9.81

#: ``stabilizer.estimator`` values (``estimator.h``).
ESTIMATOR_AUTO_SELECT = 0
ESTIMATOR_COMPLEMENTARY = 1
ESTIMATOR_KALMAN = 2

#: Default standard deviations of external measurements, ``locSrv.extPosStdDev`` [m] and
#: ``locSrv.extQuatStdDev`` [rad] (``src/modules/src/crtp_localization_service.c``).
DEFAULT_EXT_POS_STD_M: float = 0.01
DEFAULT_EXT_QUAT_STD: float = 4.5e-3


# ---------------------------------------------------------------------------------------------
# Input checking and small helpers
# ---------------------------------------------------------------------------------------------


def _finite(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def _positive(name: str, value: float) -> float:
    v = _finite(name, value)
    if v <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return v


def _vector(name: str, value: ArrayLike, size: int) -> FloatArray:
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {size} finite numbers, got {value!r}") from None
    if v.shape != (size,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be {size} finite numbers, got {value!r}")
    return v


def _unit_quaternion(name: str, value: ArrayLike) -> FloatArray:
    """A normalised copy of a 4-vector; raise if it is not finite or far from unit length."""
    q = _vector(name, value, 4)
    n = float(np.linalg.norm(q))
    # A real pose packet carries a unit quaternion up to float32 rounding; a norm far from 1 means
    # a wrong packet (or zeros), which must not silently become some attitude.
    if not 0.5 < n < 1.5:
        raise ValueError(f"{name} must be a unit quaternion, got {value!r} (norm {n:.3g})")
    return q / n


def _legacy_euler_deg(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """(roll, legacy pitch, yaw) [deg] of a unit quaternion, as the firmware's ``state.attitude``.

    ZYX Euler angles of the right-handed rotation; the pitch is then negated (legacy CF2 sign).
    Same formulas as ``sensfusion6GetEulerRPY`` (roll from the gravity direction, pitch =
    asin(gravity x)) and ``kalmanCoreExternalizeState``.
    """
    roll = math.atan2(2.0 * (w * x + y * z), w * w - x * x - y * y + z * z)
    pitch_rh = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - x * z))))
    yaw = math.atan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)
    return math.degrees(roll), -math.degrees(pitch_rh), math.degrees(yaw)


def _deadband(value: float, threshold: float) -> float:
    """Zero inside ±threshold, shifted towards zero by it outside (``deadband``, utils/src/num.c)."""
    if abs(value) < threshold:
        return 0.0
    return value - threshold if value > 0.0 else value + threshold


@dataclass(frozen=True)
class EstimatedState:
    """The estimator output the firmware publishes as ``stateEstimate.*`` / ``stabilizer.*``."""

    roll_deg: float
    """Roll [deg], right-handed about body x (forward)."""
    pitch_deg: float
    """Pitch [deg] in the firmware's LEGACY sign: positive = nose UP (= −RH pitch)."""
    yaw_deg: float
    """Yaw [deg], right-handed about world z (up), in (−180, 180]."""
    quaternion: tuple[float, float, float, float]
    """Attitude q_GB, scalar first (w, x, y, z), right-handed, NOT pitch-negated."""
    position: tuple[float, float, float]
    """Position [m], world frame (complementary: (0, 0, baro altitude above sea level))."""
    velocity: tuple[float, float, float]
    """Velocity [m/s], world frame (complementary: (0, 0, vz))."""


class OnboardEstimator(Protocol):
    """What the simulated firmware needs of either estimator."""

    accepts_external_pose: ClassVar[bool]

    def update_imu(self, gyro_dps: ArrayLike, acc_g: ArrayLike, dt: float) -> None: ...

    def update_baro(self, asl_m: float, dt: float) -> bool: ...

    def update_position(self, xyz_m: ArrayLike, std_m: float = ...) -> bool: ...

    def update_pose(self, xyz_m: ArrayLike, quat_xyzw: ArrayLike, std_pos_m: float = ...,
                    std_quat: float = ...) -> bool: ...

    def state(self) -> EstimatedState: ...


# ---------------------------------------------------------------------------------------------
# Complementary estimator (sensfusion6 + position_estimator_altitude)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ComplementaryParams:
    """Gains and rates of the complementary estimator (firmware defaults)."""

    two_kp: float = 2.0 * 0.4
    """2·Kp of the Mahony filter [1/s] (``TWO_KP_DEF``, sensfusion6.c; param ``sensfusion6.kp``)."""
    two_ki: float = 2.0 * 0.001
    """2·Ki of the Mahony filter [1/s²] (``TWO_KI_DEF``; param ``sensfusion6.ki``)."""
    attitude_rate_hz: float = 250.0
    """Rate the firmware runs the attitude update at (``ATTITUDE_UPDATE_RATE``,
    estimator_complementary.c). The per-step constants below are defined at this rate."""
    position_rate_hz: float = 100.0
    """Rate of the altitude estimate (``POS_UPDATE_RATE``); ``est_alpha_asl`` is per step at it."""
    est_alpha_asl: float = 0.90
    """IIR weight of the previous altitude per 100 Hz step (``posEstAlt.estAlphaAsl``)."""
    velocity_factor: float = 1.0
    """Weight of the integrated vertical speed added to z (``posEstAlt.velFactor``)."""
    vacc_deadband_g: float = 0.04
    """Dead band on the vertical acceleration [g] (``posEstAlt.vAccDeadband``)."""
    vel_z_alpha: float = 0.995
    """Leak of the integrated vertical speed per 250 Hz step (``posEstAlt.velZAlpha``)."""

    def __post_init__(self) -> None:
        for name in ("two_kp", "two_ki", "vacc_deadband_g", "velocity_factor"):
            if _finite(f"ComplementaryParams.{name}", getattr(self, name)) < 0.0:
                raise ValueError(f"ComplementaryParams.{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("attitude_rate_hz", "position_rate_hz"):
            _positive(f"ComplementaryParams.{name}", getattr(self, name))
        for name in ("est_alpha_asl", "vel_z_alpha"):
            v = _finite(f"ComplementaryParams.{name}", getattr(self, name))
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"ComplementaryParams.{name} must be within [0, 1], got {v!r}")


class ComplementaryEstimator:
    """The firmware's default estimator: Mahony attitude (sensfusion6) + baro altitude.

    The attitude quaternion starts level at ``initial_yaw_rad`` (0 in the firmware), and nothing
    corrects the yaw later: the accelerometer corrects roll and pitch only.

    Call :meth:`update_imu` at the attitude rate (250 Hz in the firmware) and :meth:`update_baro`
    at the position rate (100 Hz). Other rates work: the per-step constants of the firmware
    (``velZAlpha``, ``estAlphaAsl``) are rescaled to the actual ``dt`` (``α^(dt·rate)``), which is
    exact at the firmware's rates.
    """

    accepts_external_pose: ClassVar[bool] = False

    def __init__(self, params: ComplementaryParams | None = None, initial_yaw_rad: float = 0.0) -> None:
        """``initial_yaw_rad``: the heading the attitude starts at [rad]. The firmware starts at 0,
        i.e. at the heading it was switched on with; a simulated drone placed at another heading
        starts here so that its yaw is the one its gyro would have followed since power-up."""
        if params is None:
            params = ComplementaryParams()
        if not isinstance(params, ComplementaryParams):
            raise ValueError(f"params must be ComplementaryParams, got {params!r}")
        half = 0.5 * _finite("initial_yaw_rad", initial_yaw_rad)
        self.params = params
        self._qw, self._qx, self._qy, self._qz = math.cos(half), 0.0, 0.0, math.sin(half)
        self._euler: tuple[float, float, float] | None = None  # attitude_deg of the current q
        self._integral = [0.0, 0.0, 0.0]
        self._base_z_acc = 1.0
        self._calibrated = False
        self._acc_z_wo_gravity = 0.0
        self._velocity_z = 0.0
        self._z = 0.0
        self._vz = 0.0
        self._baro_started = False
        #: External position/pose packets received and dropped (the complementary filter has no
        #: use for them; the firmware dequeues and discards them).
        self.dropped_external = 0

    # --- attitude -------------------------------------------------------------------------------

    def update_imu(self, gyro_dps: ArrayLike, acc_g: ArrayLike, dt: float) -> None:
        """One Mahony step with gyro [deg/s] and accelerometer [g] readings over ``dt`` [s].

        The algorithm (Mahony et al. 2008, in the form of sensfusion6.c): the error between the
        measured and the estimated gravity direction, ``e = a/|a| × v``, drives a PI correction
        of the body rate, ``ω' = ω + 2Kp·(e/2) + ∫ 2Ki·(e/2) dt``, which is integrated to first
        order, ``q ← normalise(q + ½ q ⊗ [0, ω'] dt)``. An all-zero accelerometer (no data) skips
        the correction. Then, as estimator_complementary.c does, the vertical acceleration
        without gravity updates the altitude estimator's speed (``positionUpdateVelocity``).

        The firmware normalises with the fast inverse square root; this uses the exact one.
        """
        g = _vector("gyro_dps", gyro_dps, 3)
        a = _vector("acc_g", acc_g, 3)
        dt = _positive("dt", dt)
        self.update_imu_floats(float(g[0]), float(g[1]), float(g[2]), float(a[0]), float(a[1]),
                               float(a[2]), dt)

    def update_imu_floats(self, gyro_x: float, gyro_y: float, gyro_z: float, ax: float, ay: float,
                          az: float, dt: float) -> None:
        """:meth:`update_imu` on plain floats without the checks, for the simulated firmware's
        loop (its own finite IMU floats and positive step)."""
        p = self.params
        gx, gy, gz = math.radians(gyro_x), math.radians(gyro_y), math.radians(gyro_z)
        qw, qx, qy, qz = self._qw, self._qx, self._qy, self._qz
        norm_a = math.sqrt(ax * ax + ay * ay + az * az)
        if norm_a > 0.0:
            ux, uy, uz = ax / norm_a, ay / norm_a, az / norm_a
            # Half the estimated gravity direction in the body frame: ½ R{q}ᵀ ẑ.
            hvx = qx * qz - qw * qy
            hvy = qw * qx + qy * qz
            hvz = qw * qw - 0.5 + qz * qz
            # Half the rotation error, measured × estimated.
            hex_ = uy * hvz - uz * hvy
            hey = uz * hvx - ux * hvz
            hez = ux * hvy - uy * hvx
            if p.two_ki > 0.0:
                self._integral[0] += p.two_ki * hex_ * dt
                self._integral[1] += p.two_ki * hey * dt
                self._integral[2] += p.two_ki * hez * dt
                gx += self._integral[0]
                gy += self._integral[1]
                gz += self._integral[2]
            else:
                self._integral = [0.0, 0.0, 0.0]
            gx += p.two_kp * hex_
            gy += p.two_kp * hey
            gz += p.two_kp * hez
        # q ← q + ½ dt · q ⊗ [0, ω] (first-order integration of (2.21)).
        hx, hy, hz = 0.5 * dt * gx, 0.5 * dt * gy, 0.5 * dt * gz
        nw = qw - qx * hx - qy * hy - qz * hz
        nx = qx + qw * hx + qy * hz - qz * hy
        ny = qy + qw * hy - qx * hz + qz * hx
        nz = qz + qw * hz + qx * hy - qy * hx
        n = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        self._qw, self._qx, self._qy, self._qz = nw / n, nx / n, ny / n, nz / n
        self._euler = None

        # Vertical acceleration without gravity [g]: a · (R{q}ᵀ ẑ) − the value at the first step
        # (sensfusion6's baseZacc, "assuming we are in a static position").
        grav_x, grav_y, grav_z = self._gravity_direction()
        acc_vertical = ax * grav_x + ay * grav_y + az * grav_z
        if not self._calibrated:
            self._base_z_acc = acc_vertical
            self._calibrated = True
        self._acc_z_wo_gravity = acc_vertical - self._base_z_acc
        steps = dt * p.attitude_rate_hz
        self._velocity_z += _deadband(self._acc_z_wo_gravity, p.vacc_deadband_g) * dt * GRAVITY_MAGNITUDE
        self._velocity_z *= p.vel_z_alpha ** steps

    def _gravity_direction(self) -> tuple[float, float, float]:
        """R{q}ᵀ ẑ: the world's up direction in the body frame (sensfusion6's gravX/Y/Z)."""
        qw, qx, qy, qz = self._qw, self._qx, self._qy, self._qz
        return (2.0 * (qx * qz - qw * qy), 2.0 * (qw * qx + qy * qz),
                qw * qw - qx * qx - qy * qy + qz * qz)

    # --- altitude -------------------------------------------------------------------------------

    def update_baro(self, asl_m: float, dt: float) -> bool:
        """One step of the altitude estimator with a barometer altitude above sea level [m].

        ``z ← α z + (1 − α) asl + velFactor · v_z · dt`` (position_estimator_altitude.c), with the
        first sample taken as is. ``vz = Δz / dt``. Always returns True (the sample is used).

        Departures from the firmware, both at the first sample only: the firmware detects "first"
        by ``estimatedZ == 0`` and starts its Δz from 0, which makes its first ``vz`` equal to
        asl/dt (~4000 m/s); here a flag marks the first sample and its ``vz`` is 0.
        """
        asl = _finite("asl_m", asl_m)
        dt = _positive("dt", dt)
        p = self.params
        if not self._baro_started:
            filtered = asl
        else:
            alpha = p.est_alpha_asl ** (dt * p.position_rate_hz)
            filtered = alpha * self._z + (1.0 - alpha) * asl
        z_new = filtered + p.velocity_factor * self._velocity_z * dt
        self._vz = (z_new - self._z) / dt if self._baro_started else 0.0
        self._z = z_new
        self._baro_started = True
        return True

    # --- external measurements: dropped ---------------------------------------------------------

    def update_position(self, xyz_m: ArrayLike, std_m: float = DEFAULT_EXT_POS_STD_M) -> bool:
        """Drop an extpos packet (checked, counted, not used): returns False."""
        _vector("xyz_m", xyz_m, 3)
        _positive("std_m", std_m)
        self.dropped_external += 1
        return False

    def update_pose(self, xyz_m: ArrayLike, quat_xyzw: ArrayLike, std_pos_m: float = DEFAULT_EXT_POS_STD_M,
                    std_quat: float = DEFAULT_EXT_QUAT_STD) -> bool:
        """Drop an extpose packet (checked, counted, not used): returns False."""
        _vector("xyz_m", xyz_m, 3)
        _unit_quaternion("quat_xyzw", quat_xyzw)
        _positive("std_pos_m", std_pos_m)
        _positive("std_quat", std_quat)
        self.dropped_external += 1
        return False

    # --- output ---------------------------------------------------------------------------------

    @property
    def acc_z_without_gravity_g(self) -> float:
        """Vertical acceleration minus the boot value [g] (the firmware's ``state.acc.z``)."""
        return self._acc_z_wo_gravity

    def attitude_deg(self) -> tuple[float, float, float]:
        """(roll, legacy pitch, yaw) [deg] of :meth:`state`, without building the state (kept until
        the next attitude update: the 500 Hz controller reads the 250 Hz attitude twice)."""
        euler = self._euler
        if euler is None:
            euler = self._euler = _legacy_euler_deg(self._qw, self._qx, self._qy, self._qz)
        return euler

    def state(self) -> EstimatedState:
        """The current estimate (legacy pitch; quaternion right-handed; x = y = 0)."""
        q = (self._qw, self._qx, self._qy, self._qz)
        roll, pitch, yaw = _legacy_euler_deg(*q)
        return EstimatedState(roll_deg=roll, pitch_deg=pitch, yaw_deg=yaw, quaternion=q,
                              position=(0.0, 0.0, self._z), velocity=(0.0, 0.0, self._vz))


# ---------------------------------------------------------------------------------------------
# Kalman estimator (kalman_core + estimator_kalman + kalman_supervisor)
# ---------------------------------------------------------------------------------------------

# State indices (kalman_core.h): world position, body-frame velocity, attitude error.
_X, _Y, _Z, _PX, _PY, _PZ, _D0, _D1, _D2 = range(9)
_N = 9


@dataclass(frozen=True)
class KalmanParams:
    """Defaults of the firmware's Kalman core (``kalman_core_params_defaults.h``) and supervisor."""

    std_initial_position_xy: float = 100.0
    """Initial std of x, y [m] (``stdDevInitialPosition_xy``; the covariance clamp at
    ``max_covariance`` makes the effective value 10 m)."""
    std_initial_position_z: float = 1.0
    """Initial std of z [m]."""
    std_initial_velocity: float = 0.01
    """Initial std of each body velocity [m/s]."""
    std_initial_attitude_rollpitch: float = 0.01
    """Initial std of the roll and pitch errors [rad]."""
    std_initial_attitude_yaw: float = 0.01
    """Initial std of the yaw error [rad] (``KALMAN_INITIAL_YAW_STD``)."""
    proc_noise_acc_xy: float = 0.5
    """Process noise of horizontal acceleration [m/s²] (``procNoiseAcc_xy``)."""
    proc_noise_acc_z: float = 1.0
    """Process noise of vertical acceleration [m/s²] (``procNoiseAcc_z``, non-general-purpose)."""
    proc_noise_vel: float = 0.0
    """Process noise of velocity [m/s] (``procNoiseVel``)."""
    proc_noise_pos: float = 0.0
    """Process noise of position [m] (``procNoisePos``)."""
    proc_noise_att: float = 0.0
    """Process noise of attitude [rad] (``procNoiseAtt``)."""
    meas_noise_gyro_rollpitch: float = 0.1
    """Gyro noise on roll/pitch [rad/s] (``measNoiseGyro_rollpitch``)."""
    meas_noise_gyro_yaw: float = 0.1
    """Gyro noise on yaw [rad/s] (``measNoiseGyro_yaw``)."""
    initial_position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Position at (re)start [m] (``kalman.initialX/Y/Z``)."""
    initial_yaw_rad: float = 0.0
    """Yaw at (re)start [rad] (``kalman.initialYaw``)."""
    attitude_reversion: float = 0.001
    """Per-prediction pull of the attitude towards the initial one while NOT flying
    (``attitudeReversion``)."""
    predict_rate_hz: float = 100.0
    """Prediction rate (``PREDICT_RATE``, estimator_kalman.c); IMU samples are averaged in between."""
    task_rate_hz: float = 1000.0
    """Rate of the firmware's Kalman task loop, which adds process noise every round: it is woken
    by every 1 kHz stabilizer tick (``estimatorKalman``). The noise added over a period depends on
    this rate (``(σ·dt)²`` per round), so it is emulated whatever rate :meth:`update_imu` is
    called at."""
    max_position_m: float = 100.0
    """Any of |x|, |y|, |z| above this [m] resets the filter (``kalman.maxPos``, kalman_supervisor.c)."""
    max_velocity_mps: float = 10.0
    """Any body-velocity component beyond ± this [m/s] resets the filter (``kalman.maxVel``)."""
    max_covariance: float = 100.0
    """Covariance entries are clamped to this (``MAX_COVARIANCE``)."""
    min_covariance: float = 1e-6
    """Diagonal covariance entries are kept at least this (``MIN_COVARIANCE``)."""

    def __post_init__(self) -> None:
        for name in ("std_initial_position_xy", "std_initial_position_z", "std_initial_velocity",
                     "std_initial_attitude_rollpitch", "std_initial_attitude_yaw", "proc_noise_acc_xy",
                     "proc_noise_acc_z", "proc_noise_vel", "proc_noise_pos", "proc_noise_att",
                     "meas_noise_gyro_rollpitch", "meas_noise_gyro_yaw", "attitude_reversion"):
            if _finite(f"KalmanParams.{name}", getattr(self, name)) < 0.0:
                raise ValueError(f"KalmanParams.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.attitude_reversion > 1.0:
            raise ValueError(f"KalmanParams.attitude_reversion must be <= 1, got {self.attitude_reversion!r}")
        _vector("KalmanParams.initial_position", self.initial_position, 3)
        _finite("KalmanParams.initial_yaw_rad", self.initial_yaw_rad)
        for name in ("predict_rate_hz", "task_rate_hz", "max_position_m", "max_velocity_mps",
                     "max_covariance", "min_covariance"):
            _positive(f"KalmanParams.{name}", getattr(self, name))


class KalmanEstimator:
    """The firmware's error-state EKF (``stabilizer.estimator = 2``), simplified.

    State (kalman_core.h): ``S = [x, y, z, px, py, pz, d0, d1, d2]``: world position [m],
    BODY-frame velocity [m/s] and a body-frame attitude error [rad] that is folded into the
    attitude quaternion after every update ("finalize"), with a 9×9 covariance.

    * :meth:`update_imu` averages IMU samples and predicts at ``predict_rate_hz`` (100 Hz) with the
      firmware's model: ``ẋ = R p``, ``ṗ = a − ω × p − g Rᵀẑ``, ``q ← q ⊗ Exp(ω dt)``. On the ground
      (``flying=False``) the whole accelerometer vector drives ``p`` and the attitude is pulled
      slightly towards the initial one (``attitudeReversion``); in flight only its z component
      (the thrust) is used. Process noise is added at every call, as the firmware's 1 kHz task
      loop would have added it over that call's ``dt``.
    * :meth:`update_position` (extpos) and :meth:`update_pose` (extpose) are sequential scalar
      Kalman updates with the Joseph form, as ``kalmanCoreScalarUpdate``.
    * After each step the supervisor checks the bounds; out of bounds (or a non-finite state) the
      filter re-initialises itself and :attr:`reset_count` goes up.

    Simplifications (deliberate, for clarity; none changes the observable behaviour that matters):
    no drag or centre-of-pressure terms (their firmware defaults are 0), no barometer fusion
    (``KALMAN_USE_BARO_UPDATE`` is off by default), no other measurement models (TDoA, flow, ToF,
    sweep angles), double precision, and the covariance rotations use the exact ``Exp(−ω dt)`` in
    the prediction and the first-order reset Jacobian ``I − [d/2]×`` in the finalize step
    (Solà 2017, "Quaternion kinematics for the error-state Kalman filter", §7.2).
    """

    accepts_external_pose: ClassVar[bool] = True

    def __init__(self, params: KalmanParams | None = None) -> None:
        if params is None:
            params = KalmanParams()
        if not isinstance(params, KalmanParams):
            raise ValueError(f"params must be KalmanParams, got {params!r}")
        self.params = params
        self._initial_position = np.asarray(params.initial_position, dtype=np.float64)
        self._initial_yaw = float(params.initial_yaw_rad)
        #: Times the filter re-initialised ITSELF because the state left its bounds (a call of
        #: :meth:`reset` does not count).
        self.reset_count = 0
        self.reset()

    # --- (re)initialisation ---------------------------------------------------------------------

    def reset(self, position_m: ArrayLike | None = None, yaw_rad: float | None = None) -> None:
        """Re-initialise (``kalmanCoreInit``): state at the initial position, at rest, level, with the
        initial yaw, and the initial covariance. ``position_m`` [m] and ``yaw_rad`` [rad], when
        given, become the new initial values (like setting ``kalman.initialX/Y/Z``,
        ``kalman.initialYaw`` and then ``kalman.resetEstimation``).
        """
        if position_m is not None:
            self._initial_position = _vector("position_m", position_m, 3).copy()
        if yaw_rad is not None:
            self._initial_yaw = _finite("yaw_rad", yaw_rad)
        p = self.params
        self._S = np.zeros(_N)
        self._S[_X:_Z + 1] = self._initial_position
        half = 0.5 * self._initial_yaw
        self._q0 = np.array([math.cos(half), 0.0, 0.0, math.sin(half)])
        self._q = self._q0.copy()
        # As the firmware, R starts as the identity (it only affects the first prediction) and is
        # recomputed from q at the first finalize.
        self._R = np.eye(3)
        self._P = np.diag([p.std_initial_position_xy ** 2, p.std_initial_position_xy ** 2,
                           p.std_initial_position_z ** 2] + [p.std_initial_velocity ** 2] * 3
                          + [p.std_initial_attitude_rollpitch ** 2] * 2 + [p.std_initial_attitude_yaw ** 2])
        self._acc_sum = np.zeros(3)
        self._gyro_sum = np.zeros(3)
        self._samples = 0
        self._since_predict = 0.0

    # --- prediction -----------------------------------------------------------------------------

    def update_imu(self, gyro_dps: ArrayLike, acc_g: ArrayLike, dt: float, flying: bool = False) -> None:
        """Accumulate one IMU sample (gyro [deg/s], accelerometer [g]) covering ``dt`` [s].

        When ``1/predict_rate_hz`` has accumulated, predict with the average sample over the
        accumulated time. ``flying`` is the supervisor's "is flying" (``supervisorIsFlying``).
        """
        g = _vector("gyro_dps", gyro_dps, 3)
        a = _vector("acc_g", acc_g, 3)
        dt = _positive("dt", dt)
        # The firmware's sub-samplers convert to SI on the way in (DEG_TO_RAD, GRAVITY_MAGNITUDE).
        self._gyro_sum += np.radians(g)
        self._acc_sum += a * GRAVITY_MAGNITUDE
        self._samples += 1
        self._since_predict += dt
        # Tolerance so that ten 1 ms steps, whose float sum is a hair under 0.01, do trigger it.
        if self._since_predict >= 1.0 / self.params.predict_rate_hz - 1e-9:
            self._predict(self._acc_sum / self._samples, self._gyro_sum / self._samples,
                          self._since_predict, bool(flying))
            self._acc_sum[:] = 0.0
            self._gyro_sum[:] = 0.0
            self._samples = 0
            self._since_predict = 0.0
        self._add_process_noise(dt)
        self._supervise()

    def _predict(self, acc: FloatArray, gyro: FloatArray, dt: float, flying: bool) -> None:
        """Propagate the state and covariance by ``dt`` with the mean acc [m/s²] and gyro [rad/s]."""
        g = GRAVITY_MAGNITUDE
        R = self._R
        S = self._S
        vel = S[_PX:_PZ + 1].copy()
        up_body = R[2, :]  # Rᵀ ẑ: the world's up axis in body coordinates

        # Linearised dynamics of the error state (derived from the model above).
        A = np.eye(_N)
        A[_X:_Z + 1, _PX:_PZ + 1] = R * dt
        A[_X:_Z + 1, _D0:_D2 + 1] = -(R @ quat.skew(vel)) * dt
        A[_PX:_PZ + 1, _PX:_PZ + 1] = np.eye(3) - quat.skew(gyro) * dt
        A[_PX:_PZ + 1, _D0:_D2 + 1] = -g * quat.skew(up_body) * dt
        A[_D0:_D2 + 1, _D0:_D2 + 1] = quat.to_rotation_matrix(quat.from_rotation_vector(-gyro * dt))
        self._P = A @ self._P @ A.T

        # In flight the accelerometer measures the thrust, along body z only (kalman_core.c).
        acc_used = np.array([0.0, 0.0, acc[2]]) if flying else acc
        delta_body = vel * dt + acc_used * (0.5 * dt * dt)
        S[_X:_Z + 1] += R @ delta_body
        S[_Z] -= 0.5 * g * dt * dt
        S[_PX:_PZ + 1] = vel + dt * (acc_used - np.cross(gyro, vel) - g * up_body)

        q = quat.multiply(self._q, quat.from_rotation_vector(gyro * dt))
        if not flying and self.params.attitude_reversion > 0.0:
            keep = 1.0 - self.params.attitude_reversion
            # Blend towards the initial attitude in the same hemisphere (q and −q are one rotation).
            q0 = self._q0 if float(np.dot(q, self._q0)) >= 0.0 else -self._q0
            q = keep * q + self.params.attitude_reversion * q0
        self._q = quat.normalize(q)
        self._R = quat.to_rotation_matrix(self._q)

    def _add_process_noise(self, dt_total: float) -> None:
        """Add the firmware's process noise for ``dt_total`` [s] (``addProcessNoiseDt``), as the
        task would in ``n = dt_total · task_rate_hz`` rounds of ``dt = dt_total / n`` each."""
        p = self.params
        P = self._P
        rounds = max(1, round(dt_total * p.task_rate_hz))
        dt = dt_total / rounds
        pos_xy = (p.proc_noise_acc_xy * dt * dt + p.proc_noise_vel * dt + p.proc_noise_pos) ** 2
        pos_z = (p.proc_noise_acc_z * dt * dt + p.proc_noise_vel * dt + p.proc_noise_pos) ** 2
        vel_xy = (p.proc_noise_acc_xy * dt + p.proc_noise_vel) ** 2
        vel_z = (p.proc_noise_acc_z * dt + p.proc_noise_vel) ** 2
        att_rp = (p.meas_noise_gyro_rollpitch * dt + p.proc_noise_att) ** 2
        att_y = (p.meas_noise_gyro_yaw * dt + p.proc_noise_att) ** 2
        P[np.diag_indices(_N)] += rounds * np.array(
            (pos_xy, pos_xy, pos_z, vel_xy, vel_xy, vel_z, att_rp, att_rp, att_y))
        self._bound_covariance()

    def _bound_covariance(self) -> None:
        """Symmetrise P and clamp it as the firmware does: NaN or > max → max; diagonal ≥ min."""
        p = self.params
        P = 0.5 * (self._P + self._P.T)
        too_big = np.isnan(P) | (p.max_covariance < P)
        P = np.where(too_big, p.max_covariance, P)
        d = np.diag_indices(_N)
        P[d] = np.maximum(P[d], p.min_covariance)
        self._P = P

    # --- measurements ---------------------------------------------------------------------------

    def _scalar_update(self, index: int, error: float, std: float) -> None:
        """Kalman update with a measurement of state ``index`` alone (H = e_index), Joseph form."""
        P = self._P
        r = std * std
        K = P[:, index] / (P[index, index] + r)
        self._S += K * error
        IKH = np.eye(_N)
        IKH[:, index] -= K
        self._P = IKH @ P @ IKH.T + r * np.outer(K, K)
        self._bound_covariance()

    def update_position(self, xyz_m: ArrayLike, std_m: float = DEFAULT_EXT_POS_STD_M) -> bool:
        """Fuse an extpos position [m] (world frame) with std ``std_m`` [m]. Returns True."""
        xyz = _vector("xyz_m", xyz_m, 3)
        std = _positive("std_m", std_m)
        for i in range(3):
            self._scalar_update(_X + i, float(xyz[i] - self._S[_X + i]), std)
        self._finalize()
        self._supervise()
        return True

    def update_pose(self, xyz_m: ArrayLike, quat_xyzw: ArrayLike, std_pos_m: float = DEFAULT_EXT_POS_STD_M,
                    std_quat: float = DEFAULT_EXT_QUAT_STD) -> bool:
        """Fuse an extpose: position [m] and attitude quaternion in the WIRE order (x, y, z, w).

        ``std_pos_m`` [m] and ``std_quat`` [rad] are the firmware's ``extPosStdDev`` and
        ``extQuatStdDev``. The attitude residual is the rotation vector of ``q_est⁻¹ ⊗ q_meas``,
        i.e. the body-frame error that the state's ``d`` means. (The firmware, mm_pose.c, forms
        ``q_meas ⊗ q_est⁻¹``, a world-frame error, with the small-angle ``2 v / w``; both agree for
        yaw when level and for small errors, and the exact form here also behaves at large ones.)
        Returns True.
        """
        xyz = _vector("xyz_m", xyz_m, 3)
        q_meas = quat.from_xyzw(_unit_quaternion("quat_xyzw", quat_xyzw))
        std_pos = _positive("std_pos_m", std_pos_m)
        std_q = _positive("std_quat", std_quat)
        for i in range(3):
            self._scalar_update(_X + i, float(xyz[i] - self._S[_X + i]), std_pos)
        err = quat.to_rotation_vector(quat.multiply(quat.conjugate(self._q), q_meas))
        for i in range(3):
            # Sequential scalar updates: the innovation is measured minus the current error state.
            self._scalar_update(_D0 + i, float(err[i] - self._S[_D0 + i]), std_q)
        self._finalize()
        self._supervise()
        return True

    def update_baro(self, asl_m: float, dt: float) -> bool:
        """Barometer sample: checked and not fused (the firmware's ``KALMAN_USE_BARO_UPDATE`` is
        off by default). Returns False."""
        _finite("asl_m", asl_m)
        _positive("dt", dt)
        return False

    def _finalize(self) -> None:
        """Fold the attitude error into the quaternion and reset it (``kalmanCoreFinalize``)."""
        d = self._S[_D0:_D2 + 1].copy()
        big = np.abs(d)
        # The firmware skips tiny errors (< 1e-4 rad) and implausible ones (>= 10 rad).
        if np.any(big > 1e-4) and np.all(big < 10.0):
            self._q = quat.normalize(quat.multiply(self._q, quat.from_rotation_vector(d)))
            G = np.eye(_N)
            G[_D0:_D2 + 1, _D0:_D2 + 1] = np.eye(3) - quat.skew(0.5 * d)
            self._P = G @ self._P @ G.T
        self._R = quat.to_rotation_matrix(self._q)
        self._S[_D0:_D2 + 1] = 0.0
        self._bound_covariance()

    def _supervise(self) -> None:
        """Reset when the state leaves its bounds (kalman_supervisor.c) or is not finite."""
        p = self.params
        S = self._S
        ok = (np.all(np.isfinite(S)) and np.all(np.isfinite(self._q))
              and np.all(np.abs(S[_X:_Z + 1]) <= p.max_position_m)
              and np.all(np.abs(S[_PX:_PZ + 1]) <= p.max_velocity_mps))
        if not ok:
            self.reset()
            self.reset_count += 1

    # --- output ---------------------------------------------------------------------------------

    @property
    def covariance(self) -> FloatArray:
        """The 9×9 covariance of ``[x, y, z, px, py, pz, d0, d1, d2]`` (a copy)."""
        return self._P.copy()

    def attitude_deg(self) -> tuple[float, float, float]:
        """(roll, legacy pitch, yaw) [deg] of :meth:`state`, without building the state."""
        w, x, y, z = self._q.tolist()
        return _legacy_euler_deg(w, x, y, z)

    def state(self) -> EstimatedState:
        """The current estimate (``kalmanCoreExternalizeState``): velocity rotated to the world
        frame, legacy pitch, right-handed quaternion."""
        w, x, y, z = (float(c) for c in self._q)
        roll, pitch, yaw = _legacy_euler_deg(w, x, y, z)
        v_world = self._R @ self._S[_PX:_PZ + 1]
        return EstimatedState(roll_deg=roll, pitch_deg=pitch, yaw_deg=yaw, quaternion=(w, x, y, z),
                              position=(float(self._S[_X]), float(self._S[_Y]), float(self._S[_Z])),
                              velocity=(float(v_world[0]), float(v_world[1]), float(v_world[2])))


def make_estimator(estimator_type: int, initial_yaw_rad: float = 0.0
                   ) -> ComplementaryEstimator | KalmanEstimator:
    """A fresh estimator for a value of the ``stabilizer.estimator`` parameter (0 auto → the
    firmware's default, complementary; 1 complementary; 2 Kalman), its attitude starting at
    ``initial_yaw_rad`` [rad]. Other values raise."""
    if isinstance(estimator_type, bool) or not isinstance(estimator_type, int | np.integer):
        raise ValueError(f"estimator_type must be an integer, got {estimator_type!r}")
    if estimator_type in (ESTIMATOR_AUTO_SELECT, ESTIMATOR_COMPLEMENTARY):
        return ComplementaryEstimator(initial_yaw_rad=initial_yaw_rad)
    if estimator_type == ESTIMATOR_KALMAN:
        return KalmanEstimator(KalmanParams(initial_yaw_rad=_finite("initial_yaw_rad", initial_yaw_rad)))
    raise ValueError("estimator_type must be 0 (auto), 1 (complementary) or 2 (Kalman), got "
                     f"{estimator_type!r}")
