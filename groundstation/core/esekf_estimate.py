"""The ESEKF (Algorithm 1, control/estimation/esekf.py) as a pipeline stage: IMU telemetry in, mocap pose in,
position and velocity out (``[[drones]] estimator = "esekf"``).

Unlike the position KF (Algorithm 2), nothing here reads the commanded roll, pitch or thrust: the
prediction is the accelerometer's specific force and the gyro's rate, so a payload, a sagging
battery or a wrong thrust map do not bias it (the KF's model (5.2) is what failed with a payload).

Inputs, all on the pipeline's clock [s]:

* :meth:`EsekfEstimate.on_imu` at the telemetry rate (the firmware's ``gyro.*``/``acc.*`` log block,
  100 Hz over the radio, converted to SI by the driver; body frame x forward, y left, z up; specific
  force, +9.81 m/s² on z at rest). Each sample drives the interval that ends at its time and is held
  beyond it (groundstation.control.estimation.esekf ``predict``).
* :meth:`EsekfEstimate.on_pose` for every mocap pose, at its own time. A pose newer than the last IMU
  sample is applied after holding that sample up to the pose's time (so a pose is never compared with
  a state up to one IMU period older than it: 2.5 mm at 0.25 m/s); a pose older than the last IMU
  sample is applied at its time from the filter's event history and the later samples re-run.

Health (:attr:`healthy`, :attr:`reason`): unhealthy, with the reason, while there has been no IMU
sample ("no IMU telemetry"), while the last one is older than ``max_imu_age_s``, before the first
pose, and after a fault of the filter (an IMU gap longer than ``max_gap_s``: its covariance is reset,
and the next accepted pose makes it healthy again). There is no silent fallback to another model:
:meth:`estimate` returns None while unhealthy. Bad samples (non-finite, mis-shaped, beyond the
sensors' ranges, or not after the previous one) are refused and counted (:meth:`stats`) without
touching the state. Poses the filter's gate refuses ``RESET_AFTER_GATED`` times in a row (about
0.1 s of mocap that the filter cannot explain) restart it from the pose, counted: mocap is the truth
the pipeline's jump gate already vetted.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from groundstation.control.estimation.esekf import Esekf, EsekfNoise
from groundstation.control.vehicle.params import GRAVITY

_DEG = math.pi / 180.0

TELEMETRY_IMU_NOISE = EsekfNoise(
    gyro_noise_density=5e-4,
    accel_noise_density=5e-3,
    gyro_bias_random_walk=1e-4,
    accel_bias_random_walk=1e-3,
    position_std=0.5e-3,
    attitude_std=0.005,
)
"""Noise for IMU samples taken from the 100 Hz log block. One logged sample is one sample of the
firmware's 1 kHz stream, not an average of ten, so its white noise is the sensor's per-sample std
N·√B (BMI088: 175 µg/√Hz over 145 Hz = 2.1 mg; 0.014 °/s/√Hz over 116 Hz = 0.15 °/s;
drivers/crazyradio/sim/sensors.py) and held over T = 10 ms it acts as a density N·√(B·T):
2.1e-3 m/s²/√Hz and 2.6e-4 rad/s/√Hz. Both are taken about twice as large for the rotor vibration a
flying frame adds and for the hold itself (the motion between two samples is not constant).
Mocap: OptiTrack's 0.5 mm and 0.005 rad per sample (groundstation.control.estimation.esekf EsekfNoise)."""

INITIAL_STD = np.concatenate((
    np.full(3, 0.002),   # position [m]: from a mocap pose
    np.full(3, 0.1),     # velocity [m/s]
    np.full(3, 0.02),    # attitude [rad]: from the same pose
    np.full(3, 0.3),     # accelerometer bias [m/s²]: the firmware leaves the BMI088's ±20 mg offset in
    np.full(3, 0.02),    # gyro bias [rad/s]: the firmware removes it at boot; what is left is small
))
"""Initial standard deviations in the deviation order of groundstation.control.estimation.esekf (4.18)."""

MAX_GYRO_RAD_S = 2000.0 * _DEG * 1.05
"""A gyro sample beyond the BMI088's ±2000 °/s range (5 % slack) is not a measurement."""
MAX_ACCEL_MPS2 = 24.0 * GRAVITY * 1.05
"""An accelerometer sample beyond the firmware's ±24 g range (5 % slack) is not a measurement."""
RESET_AFTER_GATED = 10
"""Poses refused by the filter's gate in a row after which it restarts from the pose."""
SHOCK_POSITION_M = 0.03
"""A pose the gate refuses but within this distance of the estimate is taken as a shock the 100 Hz
IMU samples missed (a touchdown stops the drone within milliseconds, between two samples: the
filter went on at the descent's speed, into the floor); the velocity uncertainty is widened by
:data:`SHOCK_VELOCITY_STD` and the pose tried again, once. Farther off is not a shock: the pipeline's
jump gate handles marker swaps, and :data:`RESET_AFTER_GATED` the rest."""
SHOCK_MIN_M = 0.004
"""A refused pose nearer than this [m] is mocap noise beyond the 99.9 % gate (0.5 mm noise: 2 mm
is 4 σ), not a shock: widening the velocity for it would turn the noise into a velocity jump."""
SHOCK_VELOCITY_STD = 0.5
"""[m/s]: the speed a shock can take away (a landing touches down at 0.1-0.3 m/s)."""

Vec3 = tuple[float, float, float]


def _vec(x, n: int) -> np.ndarray | None:
    try:
        a = np.asarray(x, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        return None
    return a


def _time(t) -> float | None:
    try:
        v = float(t)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


class EsekfEstimate:
    """Position and velocity of one drone from its IMU telemetry and mocap poses (module doc)."""

    def __init__(
        self,
        noise: EsekfNoise | None = None,
        *,
        max_imu_age_s: float = 0.1,
        max_gap_s: float = 0.25,
        history_s: float = 0.5,
        initial_std: Sequence[float] | None = None,
    ) -> None:
        """``max_imu_age_s``: the newest IMU sample may be this old before the estimate is unhealthy
        (ten samples at 100 Hz). ``max_gap_s``: the longest interval between samples the filter
        integrates (longer: its covariance is reset, unhealthy until the next pose). ``history_s``:
        how late a pose may be and still be applied at its time."""
        for name, value in (("max_imu_age_s", max_imu_age_s), ("max_gap_s", max_gap_s),
                            ("history_s", history_s)):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"EsekfEstimate {name} must be a positive number of seconds, got {value!r}")
        std = np.asarray(INITIAL_STD if initial_std is None else initial_std, dtype=np.float64)
        if std.shape != (15,) or not np.all(np.isfinite(std)) or np.any(std <= 0.0):
            raise ValueError(f"EsekfEstimate initial_std must be 15 positive numbers, got {initial_std!r}")
        self.noise = noise if noise is not None else TELEMETRY_IMU_NOISE
        self.max_imu_age_s = float(max_imu_age_s)
        self._initial_var = std ** 2
        self._filter = Esekf(self.noise, max_gap_s=max_gap_s, history_s=history_s)
        self._initialized = False
        self._last_imu: tuple[float, np.ndarray, np.ndarray] | None = None
        self._now = -math.inf
        self._gated_in_row = 0
        self._gated_seen = 0
        self._counts = dict.fromkeys(("imu", "imu_refused", "poses", "poses_accepted", "poses_refused",
                                      "poses_gated", "shocks", "resets"), 0)

    # ------------------------------------------------------------------ inputs
    def on_imu(self, t: float, gyro_rad_s: Sequence[float], accel_mps2: Sequence[float]) -> bool:
        """One IMU sample (body rate [rad/s], specific force [m/s²], body frame). Returns False if
        refused (bad values, or not after the previous sample)."""
        tt, w, a = _time(t), _vec(gyro_rad_s, 3), _vec(accel_mps2, 3)
        if (tt is None or w is None or a is None or float(np.max(np.abs(w))) > MAX_GYRO_RAD_S
                or float(np.max(np.abs(a))) > MAX_ACCEL_MPS2
                or (self._last_imu is not None and tt <= self._last_imu[0])):
            self._counts["imu_refused"] += 1
            return False
        self._counts["imu"] += 1
        self._last_imu = (tt, w, a)
        self._now = max(self._now, tt)
        if self._initialized and tt > self._filter.state().time:
            # (a sample at or before the state's time, just after a reset from a pose, has nothing
            # left to integrate: the pose already fixed the state at its time)
            self._filter.predict(tt, w, a)
        return True

    def on_pose(self, t: float, position: Sequence[float], quaternion: Sequence[float]) -> bool:
        """One mocap pose (world frame, z up [m]; unit quaternion [w, x, y, z] body to world).
        Returns True if the filter used it. The first pose initialises the filter at rest."""
        tt, p, q = _time(t), _vec(position, 3), _vec(quaternion, 4)
        if tt is None or p is None or q is None or abs(float(q @ q) - 1.0) > 0.05:
            self._counts["poses_refused"] += 1
            return False
        self._counts["poses"] += 1
        self._now = max(self._now, tt)
        if not self._initialized:
            self.reset(tt, p, q)
            return True
        f = self._filter
        state_t = f.state().time
        if tt > state_t and self._last_imu is not None:
            # hold the newest sample up to the pose's time, so the pose meets the state of its time
            f.predict(tt, self._last_imu[1], self._last_imu[2])
        gated_before = f.stats()["gated_position"]
        accepted = f.update_pose(tt, p, q)
        if not accepted and f.stats()["gated_position"] > gated_before and tt >= f.state().time:
            s = f.state()
            if SHOCK_MIN_M <= float(np.linalg.norm(p - s.position)) < SHOCK_POSITION_M:
                self._counts["shocks"] += 1
                f.inflate_velocity(SHOCK_VELOCITY_STD)
                accepted = f.update_pose(tt, p, q)
        if accepted:
            self._counts["poses_accepted"] += 1
            self._gated_in_row = 0
            return True
        if self._gated_total() > self._gated_seen:
            self._gated_seen = self._gated_total()
            self._counts["poses_gated"] += 1
            self._gated_in_row += 1
            if self._gated_in_row >= RESET_AFTER_GATED:
                s = f.state()
                self.reset(tt, p, q, tuple(s.velocity))
        return False

    def reset(self, t: float, position: Sequence[float], quaternion: Sequence[float],
              velocity: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Start (again) at this pose and velocity. Biases learned so far are kept (they belong to the
        sensors, not to the flight), their uncertainty reset. Raises ValueError on bad input."""
        tt, p, q, v = _time(t), _vec(position, 3), _vec(quaternion, 4), _vec(velocity, 3)
        if tt is None or p is None or q is None or v is None or float(q @ q) < 1e-6:
            raise ValueError(f"EsekfEstimate.reset: t, position (3), quaternion (4, non-zero) and velocity "
                             f"(3) must be finite; got {t!r}, {position!r}, {quaternion!r}, {velocity!r}")
        ab = wb = np.zeros(3)
        if self._initialized:
            s = self._filter.state()
            ab, wb = s.accel_bias, s.gyro_bias
            self._counts["resets"] += 1
        self._filter.initialize(tt, p, q, velocity=v, accel_bias=ab, gyro_bias=wb,
                                covariance=self._initial_var)
        self._initialized = True
        self._gated_in_row = 0
        self._gated_seen = self._gated_total()   # its counters run on over a re-initialisation
        self._now = max(self._now, tt)

    def _gated_total(self) -> int:
        stats = self._filter.stats()
        return stats["gated_position"] + stats["gated_attitude"]

    # ------------------------------------------------------------------ outputs
    def estimate(self, t: float) -> tuple[Vec3, Vec3] | None:
        """Position [m] and velocity [m/s] at ``t`` (world frame), or None while unhealthy. The
        filter's state is at its last IMU sample or pose; it is brought to ``t`` by holding the newest
        IMU sample (position + v·dt + a·dt²/2), without changing the filter."""
        tt = _time(t)
        if tt is None:
            return None
        self._now = max(self._now, tt)
        if not self.healthy:
            return None
        s = self._filter.state()
        p, v = s.position, s.velocity
        dt = tt - s.time
        if dt > 0.0 and self._last_imu is not None:
            R = _rotation(s.quaternion)
            a_g = R @ (self._last_imu[2] - s.accel_bias)
            a_g[2] -= GRAVITY
            p = p + v * dt + 0.5 * dt * dt * a_g
            v = v + dt * a_g
        return (float(p[0]), float(p[1]), float(p[2])), (float(v[0]), float(v[1]), float(v[2]))

    def covariance(self) -> np.ndarray:
        """6x6 covariance of [position, velocity] (world frame) [m², m²/s²]; zeros before the first pose."""
        if not self._initialized:
            return np.zeros((6, 6))
        return self._filter.state().covariance[:6, :6].copy()

    @property
    def healthy(self) -> bool:
        return not self.reason

    @property
    def reason(self) -> str:
        """Why the estimate is unhealthy ("" when it is healthy), as of the latest time it was given."""
        if self._last_imu is None:
            return "no IMU telemetry"
        age = self._now - self._last_imu[0]
        if age > self.max_imu_age_s:
            return (f"IMU telemetry stale: the last sample is {age:.2f} s old "
                    f"(at most {self.max_imu_age_s:g} s)")
        if not self._initialized:
            return "no mocap pose yet"
        s = self._filter.state()
        if not s.healthy:
            return f"ESEKF: {s.reason}"
        return ""

    @property
    def initialized(self) -> bool:
        return self._initialized

    def attitude(self) -> tuple[float, float, float, float] | None:
        """The filter's attitude quaternion [w, x, y, z] body to world, or None before the first pose."""
        if not self._initialized:
            return None
        q = self._filter.state().quaternion
        return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))

    def biases(self) -> tuple[Vec3, Vec3] | None:
        """(accelerometer bias [m/s²], gyro bias [rad/s]) as estimated, or None before the first pose."""
        if not self._initialized:
            return None
        s = self._filter.state()
        return (tuple(float(x) for x in s.accel_bias), tuple(float(x) for x in s.gyro_bias))  # type: ignore[return-value]

    def stats(self) -> dict[str, int]:
        """This stage's counters and the filter's (``esekf_*``)."""
        out = dict(self._counts)
        if self._initialized:
            out.update({f"esekf_{k}": v for k, v in self._filter.stats().items()})
        return out


def _rotation(q: np.ndarray) -> np.ndarray:
    w, x, y, z = (float(c) for c in q)
    return np.array(((w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)),
                     (2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)),
                     (2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z)))
