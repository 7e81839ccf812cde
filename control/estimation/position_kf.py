"""Position / attitude-drift Kalman filter of the thesis's Ch. 5, (5.2)-(5.4) and Algorithm 2 (SPEC §4.3),
written about the drone's yaw.

State (5.2), 12 entries::

    X = [x, y, z, vx, vy, vz, phi_b, theta_b, psi, wxb, wyb, wzb]

position [m] and velocity [m/s] in the global (mocap) frame, the drift of the onboard roll/pitch
estimate [rad] (the true attitude is the commanded one *plus* the drift; body frame, i.e. in the
yaw-rotated frame the commands act in), the yaw ψ [rad] and the rate biases that make the drift (and
the yaw) move [rad/s].

**[AnyYaw] (issue 19, beyond SPEC §4.3).** SPEC §4.3 linearises (5.2) for ψ ≈ 0: there the
commanded roll/pitch act along the world axes and the thesis's yaw-drift state ψ_b *is* the yaw,
since its desired yaw is 0 ("the yaw drift is measured by OptiTrack", (5.4)). That model refused
every pose of a drone standing more than ~30° from yaw 0 (the yaw innovation alone out of the
gate). Here the small-angle model is the thesis's in the yaw-rotated frame: roll and pitch
(commanded plus drift) are small, the yaw is not.
The commanded angles act in the body frame, so the horizontal acceleration is

    [ẍ, ÿ] = R_z(ψ) · [s_θ g (θ_r + θ_b),  s_φ g (φ_r + φ_b)]

(the (5.2) rows rotated by ψ), and index 8 is the yaw ψ itself, started from the mocap yaw at
:meth:`PositionKf.initialize`: (5.4) keeps measuring it directly (ψ_b of (5.4) with the desired yaw
0 *is* ψ). The roll/pitch drift is relative to the yaw frame (it belongs to the onboard estimator,
which turns with the body). ψ moves with the commanded yaw rate r (a fifth entry of (5.3)'s
input u, the RPYT setpoint's yaw rate, right-handed [rad/s]) plus its bias ω_zb:
ψ+ = ψ + Ts (r + ω_zb) + w_ψ, where w_ψ, the
unmodelled yaw rate (the onboard yaw loop lags the commanded rate), enters with ``Ts``. For the
rotation ψ is taken at its estimate at the start of each step (A_kf, B_kf are time-varying but the
filter stays linear): the neglected term ∂ẍ/∂ψ · δψ = g θ δψ is a product of two small quantities,
the same order as the tilt products the small-angle linearisation already drops (0.17 rad of tilt and
a 5 mrad yaw error: 8 mm/s², against the 0.3-2 m/s² process noise). At ψ = 0 the position, velocity
and drift rows are SPEC §4.3's exactly; the yaw row adds r and w_ψ (the thesis's desired yaw 0 made
r = 0, and its ψ_b was fed by ω_zb alone).

Process model (5.2)/(5.3), per step ``Ts`` taken from the timestamps, with ``g`` = GRAVITY,
``a_f = s_θ g (θ_r + θ_b)`` and ``a_l = s_φ g (φ_r + φ_b)`` (forward and left, yaw frame)::

    x+  = x + Ts vx + Ts²/2 (cψ a_f − sψ a_l)       vx+ = vx + Ts (cψ a_f − sψ a_l) + w_x
    y+  = y + Ts vy + Ts²/2 (sψ a_f + cψ a_l)       vy+ = vy + Ts (sψ a_f + cψ a_l) + w_y
    z+  = z + Ts vz + Ts²/2 (T/m − g)                vz+ = vz + Ts (T/m − g)        + w_z
    φ_b+ = φ_b + Ts ω_xb,  θ_b+ = θ_b + Ts ω_yb,  ψ+ = ψ + Ts (r + ω_zb) + w_ψ,  ω_·b+ = ω_·b + w_ωb·

Decisions:

* **[A-26] signs.** The thesis printed ``+g`` on both horizontal rows. For a right-handed ZYX frame
  with yaw 0, ``ẍ ≈ g θ`` and ``ÿ ≈ −g φ``; the signs are the convention flags ``pitch_sign`` (s_θ)
  and ``roll_sign`` (s_φ) with the right-handed defaults ``+1`` and ``−1``. The commands are the
  right-handed radians the ground station computes (SPEC §4.2: φ_r = asin(−T_y/T),
  θ_r = atan2(T_x, T_z), in the yaw frame); a firmware sign flip belongs in the command conversion,
  not here.
* **[A-27] thrust.** ``T`` in N and ``m`` in kg: the consistent rows above (no stray ``g`` in the
  z-row, no stray ``1/2`` in the vz-row).
* **Process noise (5.3).** ``w_x, w_y, w_z`` are modelled as a piecewise-constant unmodelled
  acceleration of standard deviation ``accel_process_std`` held over the step, so they enter with
  ``E = [Ts²/2; Ts]`` in the (position, velocity) rows. (5.2) prints only the velocity-row entry,
  its leading term; the position-row entry keeps the covariance consistent with the input model.
  The same in x and y, so it is unchanged by the rotation. ``w_ωb`` is a random walk: variance
  ``gyro_bias_walk_std² · Ts`` per step; ``w_ψ`` has variance ``(yaw_rate_process_std · Ts)²``.
* **Measurement (5.4).** ``y = C X + ν = [x, y, z, ψ] + ν``: the mocap position and yaw. The yaw
  innovation is wrapped to (−π, π], and so is the yaw state.
* **Algorithm 2, corrected (SPEC §4.3).** Prediction from the *estimate*; gain
  ``K = C Hᵀ S⁻¹`` with ``S = H C Hᵀ + R`` (C the covariance, H ≡ C_kf); the missing state update
  ``X̂(k+1|k+1) = X̂(k+1|k) + K ỹ`` is done; covariance by the Joseph form
  ``(I − K H) C (I − K H)ᵀ + K R Kᵀ``.
* **Outlier gate (not in the thesis).** A measurement whose squared Mahalanobis distance
  ``ỹᵀ S⁻¹ ỹ`` exceeds ``gate_chi2`` (default 30: χ²(4) tail probability ≈ 5·10⁻⁶) is rejected
  and ``update`` returns False. After ``max_consecutive_rejects`` rejections in a row the filter is
  reported unhealthy (it has probably lost track; re-initialise from mocap).
* **Bad input.** Non-finite values, timestamps going backwards, a gap over ``max_gap_s`` or an
  uninitialised filter are refused: the estimate is left unchanged and :meth:`PositionKf.state`
  reports ``healthy=False`` with the reason. A refused *input* (NaN, time going backwards) is
  transient: the next accepted call makes the filter healthy again. A *gap* makes the estimate
  stale: every call is refused until :meth:`PositionKf.initialize` is called again. No NaN ever
  reaches the state.
* **Timing.** ``predict(t, ...)`` propagates from the filter time to ``t`` with the command held
  (zero-order hold) over that interval. ``update(t, ...)`` at a ``t`` later than the filter time
  first propagates to ``t`` with the last command given to ``predict`` (hover thrust ``m g``, zero
  angles and yaw rate before the first one).

How the drift is used (not stated in the thesis; SPEC §4.3): send ``φ_r − φ̂_b``, ``θ_r − θ̂_b``
(both body frame, as the commands), see :meth:`PositionKf.compensated_attitude_command`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from groundstation.control.vehicle.params import GRAVITY

N_STATE = 12
N_MEAS = 4

IX_POS = slice(0, 3)
IX_VEL = slice(3, 6)
IX_ATT_BIAS = slice(6, 9)
IX_GYRO_BIAS = slice(9, 12)
IX_YAW = 8


# the off-diagonal entries of a row-major 4x4 matrix
_OFF_DIAGONAL_4 = tuple(i for i in range(16) if i % 5)

# The model (5.2)/(5.3) couples the states in three separate blocks: the horizontal one (x, y, vx,
# vy, φ_b, θ_b, ω_xb, ω_yb: the tilt moves x and y, whatever the yaw), the vertical one (z, vz) and
# the yaw one (ψ, ω_zb); H (5.4) measures x, y in the first, z in the second and ψ in the third, and
# R is diagonal. A covariance that is block-diagonal so (the default one) stays so exactly (the
# entries between the blocks are sums of products with zeros), so the filter can run per block: an
# 8x8 numpy block and two 2x2 blocks in floats, about 0.6 of the dense filter's cost per step
# (measured, a predict and an update: :meth:`PositionKf._propagate_blocks`,
# :meth:`PositionKf._update_blocks`; the same numbers up to rounding,
# tests/control/estimation/test_position_kf_blocks.py).
_H_BLOCK = (0, 1, 3, 4, 6, 7, 9, 10)
_H_FLAT = np.array([12 * i + j for i in _H_BLOCK for j in _H_BLOCK])
_HH = np.ix_(_H_BLOCK, _H_BLOCK)
_H_INDEX = np.array(_H_BLOCK)
# the vertical (z, vz) = (2, 5) and yaw (ψ, ω_zb) = (8, 11) blocks' entries, row-major, in one put
_ZY_FLAT = np.array([2 * 12 + 2, 2 * 12 + 5, 5 * 12 + 2, 5 * 12 + 5, 8 * 12 + 8, 8 * 12 + 11, 11 * 12 + 8,
                     11 * 12 + 11])
_ZY_STATE = np.array([2, 5, 8, 11])
_OFF_BLOCK = np.ones((N_STATE, N_STATE), dtype=bool)
for _block in (_H_BLOCK, (2, 5), (8, 11)):
    _OFF_BLOCK[np.ix_(_block, _block)] = False
del _block
# the tilt entries of the horizontal block's A, in :meth:`PositionKf._propagate_blocks`' order: rows
# (x, y) then (vx, vy), columns θ_b (5) and φ_b (4)
_TILT_FLAT = np.array([8 * r + c for r0 in (0, 2) for r, c in ((r0, 5), (r0, 4), (r0 + 1, 5), (r0 + 1, 4))])
_NO_INPUT = (0.0, 0.0, 0.0, 0.0)
# the 6x6 position-velocity covariance from the blocks: the horizontal block's (x, y, vx, vy) rows and
# columns (block indices 0-3: full 0, 1, 3, 4) and the vertical block's (z, vz) = (2, 5)
_PV_H = (0, 1, 3, 4)
_H_PV = np.array([8 * i + j for i in range(4) for j in range(4)])
_PV_FROM_H = np.array([6 * i + j for i in _PV_H for j in _PV_H])
_PV_ZV = np.array([6 * 2 + 2, 6 * 2 + 5, 6 * 5 + 2, 6 * 5 + 5])
# The small products below are ``ndarray.dot``: the same BLAS call as ``np.dot`` and ``@``
# (PyArray_MatrixProduct2), without the module function's Python-level dispatch (``@`` costs more still).
_sum = np.add.reduce


@dataclass(frozen=True)
class PositionKfNoise:
    """Noise levels of Σ_kf (5.3) and R_kf (5.4); the thesis gives none (Appendices K and M absent).

    * ``accel_process_std`` = 0.3 m/s² per axis: the unmodelled acceleration ``w_x, w_y, w_z``.
      It covers the small-angle and yaw ≈ 0 approximations, drag (a few 0.01 m/s² at 1 m/s),
      the lag of the onboard attitude loop behind the command (0.01 rad ≈ 0.1 m/s²) and part of the
      thrust-map error (SPEC §4.2: up to ~8 % of g in z, which mostly shows up as a slow offset).
      Smaller values trust the commands more and smooth velocity more; larger ones follow the mocap.
    * ``gyro_bias_walk_std`` = 1e-3 rad/s/√s: random walk of ``ω_b`` (the drift rate of the onboard
      attitude estimate). The onboard complementary filter ties roll/pitch to the accelerometer, so
      the drift is slow; 1e-3 rad/s/√s lets the drift move by ~0.5° over a minute.
    * ``mocap_position_std_m`` = 0.5 mm per axis: OptiTrack-class position noise ("mm-level",
      SPEC §6 Appendix M.3).
    * ``mocap_yaw_std_rad`` = 0.005 rad (0.3°): mocap rigid-body yaw noise for a small marker base.
    * ``yaw_rate_process_std`` = 1.0 rad/s: the yaw rate not explained by the commanded one. The
      onboard yaw loop (angle P 6 /s on the integrated rate setpoint, ``PID_YAW_KP``) lags a rate
      step by ~1/6 s, so the yaw falls up to ~0.25 rad behind a 90 °/s command's integral before it
      catches up; with 1 rad/s (1 cm-rad per 10 ms step, twice the mocap yaw noise) the filter
      follows the mocap yaw through such a turn without gating it.
    """

    accel_process_std: float = 0.3
    """Std of the unmodelled acceleration w_x, w_y, w_z [m/s²] per axis (5.3)."""
    gyro_bias_walk_std: float = 1e-3
    """Random-walk density of the gyro biases ω_xb, ω_yb, ω_zb [rad/s/√s] (5.3)."""
    mocap_position_std_m: float = 0.0005
    """Mocap position noise [m] per axis, R_kf (5.4)."""
    mocap_yaw_std_rad: float = 0.005
    """Mocap yaw noise [rad], R_kf (5.4)."""
    yaw_rate_process_std: float = 1.0
    """Std of the unmodelled yaw rate w_ψ [rad/s] ([AnyYaw] in the module docstring)."""

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"PositionKfNoise.{name} must be finite and > 0, got {value!r}")


@dataclass(frozen=True)
class PositionKfState:
    """A snapshot of the filter: the estimate of (5.2), its covariance and its health."""

    time: float
    """Filter time [s] (the timestamp of the last accepted call); NaN before initialisation."""
    position: tuple[float, float, float]
    """x, y, z [m], global frame."""
    velocity: tuple[float, float, float]
    """vx, vy, vz [m/s], global frame."""
    attitude_bias: tuple[float, float, float]
    """(φ_b, θ_b, ψ) [rad]: the roll/pitch drift (true attitude = command + drift (5.2), body frame)
    and the yaw (the thesis's ψ_b, which is the yaw for its desired yaw 0; [AnyYaw])."""
    gyro_bias: tuple[float, float, float]
    """Gyro biases (ω_xb, ω_yb, ω_zb) [rad/s] (5.2)."""
    covariance: np.ndarray
    """12x12 covariance C of the state error (read-only copy)."""
    healthy: bool
    """False if the last call was refused or the filter needs re-initialisation."""
    reason: str
    """Why the filter is unhealthy (or a note on the last call); "" when all is well."""
    yaw: float = 0.0
    """The yaw ψ [rad] in (−π, π] (the same as ``attitude_bias[2]``)."""

    def as_dict(self) -> dict[str, object]:
        """The fields as a plain dict (the covariance as nested lists)."""
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["covariance"] = self.covariance.tolist()
        return d


def wrap_angle(a: float) -> float:
    """Wrap an angle [rad] to (−π, π]."""
    w = math.remainder(a, 2.0 * math.pi)
    return math.pi if w == -math.pi else w


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _joseph_2x2(p00: float, p01: float, p10: float, p11: float, k0: float, k1: float,
                r: float) -> tuple[float, float, float, float, float, float]:
    """The Joseph-form update (I − K H) C (I − K H)ᵀ + K r Kᵀ of a 2x2 block C whose first state is
    measured (H = [1, 0]) with gain K = (k0, k1), symmetrised: (C00, C01, C10, C11, k0, k1)."""
    a = 1.0 - k0
    m00, m01 = a * p00, a * p01                   # (I − K H) C
    m10, m11 = p10 - k1 * p00, p11 - k1 * p01
    c00 = m00 * a + k0 * r * k0
    c01 = m01 - m00 * k1 + k0 * r * k1
    c10 = m10 * a + k1 * r * k0
    c11 = m11 - m10 * k1 + k1 * r * k1
    off = 0.5 * (c01 + c10)
    return (c00, off, off, c11, k0, k1)


class PositionKf:
    """The linear position/drift Kalman filter (5.2)-(5.4), Algorithm 2 with the SPEC's fixes.

    Usage at each mocap frame ``t_k``: ``predict(t_k, φ_r, θ_r, T, r)`` with the command held since
    the previous frame, then ``update(t_k, position, yaw)``.
    """

    def __init__(
        self,
        mass_kg: float,
        noise: PositionKfNoise = PositionKfNoise(),  # frozen, so a shared default is safe
        roll_sign: float = -1.0,
        pitch_sign: float = +1.0,
        *,
        gravity: float = GRAVITY,
        gate_chi2: float = 30.0,
        max_gap_s: float = 0.5,
        max_consecutive_rejects: int = 50,
    ) -> None:
        if not (math.isfinite(mass_kg) and mass_kg > 0.0):
            raise ValueError(f"mass_kg must be finite and > 0, got {mass_kg!r}")
        if roll_sign not in (-1.0, 1.0) or pitch_sign not in (-1.0, 1.0):
            raise ValueError("roll_sign and pitch_sign must be +1 or -1 [A-26]")
        if not (math.isfinite(gate_chi2) and gate_chi2 > 0.0):
            raise ValueError("gate_chi2 must be finite and > 0")
        if not (math.isfinite(max_gap_s) and max_gap_s > 0.0):
            raise ValueError("max_gap_s must be finite and > 0")
        if max_consecutive_rejects < 1:
            raise ValueError("max_consecutive_rejects must be >= 1")
        self.mass = float(mass_kg)
        self.noise = noise
        self.roll_sign = float(roll_sign)
        self.pitch_sign = float(pitch_sign)
        self.g = float(gravity)
        self._model_cache: tuple | None = None
        self._block_cache: tuple | None = None
        self._xf: np.ndarray | None = None
        self._Pf: np.ndarray | None = None
        """The 12-state estimate and 12x12 covariance as arrays (None while only the blocks hold
        them: :attr:`_x`, :attr:`_P` build them when read)."""
        self._blk: tuple | None = None
        """The per-block filter's own storage while the covariance is block-diagonal (module
        constants): (x_h (8,), C_h (8, 8), (z, vz, ψ, ω_zb), the eight entries of the vertical and
        yaw blocks row-major) or None while the arrays hold the state. The per-block steps read and
        write these alone: taking the blocks out of the 12-state arrays and putting them back on
        every predict and update was a fifth of the filter's time (issue 21)."""
        self.structured = True
        """Run per block (module constants) while the covariance is block-diagonal; False forces the
        dense filter (the reference the per-block one is tested against)."""
        self._blocks = False
        """The covariance is block-diagonal now (set by :meth:`initialize`)."""
        self.gate_chi2 = float(gate_chi2)
        self.max_gap_s = float(max_gap_s)
        self.max_consecutive_rejects = int(max_consecutive_rejects)

        # Measurement matrix C_kf = H (5.4) and R_kf.
        self.H = np.zeros((N_MEAS, N_STATE))
        self.H[0:3, IX_POS] = np.eye(3)
        self.H[3, 8] = 1.0
        self.R = np.diag([noise.mocap_position_std_m**2] * 3 + [noise.mocap_yaw_std_rad**2])
        # H selects states 0, 1, 2 (position) and 8 (yaw drift): products with H are index picks
        self._meas_idx = np.array([0, 1, 2, 8])
        self._r_diag = np.diag(self.R).copy()
        self._eye = np.eye(N_STATE)
        self._eye8 = np.eye(8)
        self._r_list = tuple(float(r) for r in self._r_diag)
        self._r_xy = self._r_diag[0:2].copy()

        self._xf, self._Pf = np.zeros(N_STATE), np.eye(N_STATE)
        self._t = math.nan
        self._initialized = False
        self._stale = False
        self._healthy = False
        self._reason = "not initialised"
        self._rejects = 0
        self._u = (0.0, 0.0, self.mass * self.g, 0.0)
        self.last_nis: float = math.nan
        """Squared Mahalanobis distance (NIS) of the last measurement offered to :meth:`update`."""

    # ------------------------------------------------------------------ set-up
    def default_covariance(self) -> np.ndarray:
        """Initial covariance C(0|0) when none is given (the thesis gives none).

        Position: the mocap noise (the first fix); velocity 0.1 m/s (typically started at rest);
        roll/pitch drift 0.05 rad (3°, a badly levelled estimator); yaw 0.1 rad (the first mocap yaw
        settles it); gyro biases 0.01 rad/s.
        """
        sp = self.noise.mocap_position_std_m
        return np.diag([sp**2] * 3 + [0.1**2] * 3 + [0.05**2] * 2 + [0.1**2] + [0.01**2] * 3)

    def initialize(
        self,
        t: float,
        position: Sequence[float],
        velocity: Sequence[float] = (0.0, 0.0, 0.0),
        covariance: np.ndarray | None = None,
        yaw_rad: float = 0.0,
    ) -> None:
        """Set X̂(0|0) = μ_kf0 (Algorithm 2; drift and biases 0, the yaw ``yaw_rad`` [rad], the
        mocap's: [AnyYaw]) and C(0|0) at time ``t`` [s].

        Raises ValueError on non-finite or mis-shaped input (this is set-up, not a stream).
        """
        p = np.asarray(position, dtype=float).reshape(-1)
        v = np.asarray(velocity, dtype=float).reshape(-1)
        if p.shape != (3,) or v.shape != (3,):
            raise ValueError("position and velocity must have 3 entries")
        if not (math.isfinite(t) and np.isfinite(p).all() and np.isfinite(v).all()
                and isinstance(yaw_rad, int | float) and math.isfinite(yaw_rad)):
            raise ValueError(f"initialize: non-finite time, position, velocity or yaw (yaw {yaw_rad!r})")
        if covariance is None:
            P = self.default_covariance()
        else:
            P = np.array(covariance, dtype=float)
            if P.shape != (N_STATE, N_STATE) or not np.isfinite(P).all():
                raise ValueError("covariance must be a finite 12x12 matrix")
            P = 0.5 * (P + P.T)
            if np.min(np.linalg.eigvalsh(P)) < 0.0:
                raise ValueError("covariance must be positive semi-definite")
        x = np.zeros(N_STATE)
        x[IX_POS] = p
        x[IX_VEL] = v
        x[IX_YAW] = wrap_angle(float(yaw_rad))
        self._xf, self._Pf, self._blk = x, P, None
        self._blocks = not bool(np.any(P[_OFF_BLOCK]))
        self._t = float(t)
        self._initialized = True
        self._stale = False
        self._rejects = 0
        self._u = (0.0, 0.0, self.mass * self.g, 0.0)
        self._set_ok("")

    # ------------------------------------------------------------------ storage
    @property
    def _x(self) -> np.ndarray:
        """The 12-state estimate X̂ (built from the blocks when they hold it; not to be written into)."""
        x = self._xf
        if x is None:
            x = self._xf = self._full_state()
        return x

    @_x.setter
    def _x(self, x: np.ndarray) -> None:
        if self._Pf is None:
            self._Pf = self._full_covariance()
        self._xf, self._blk = x, None

    @property
    def _P(self) -> np.ndarray:
        """The 12x12 covariance C (built from the blocks when they hold it; not to be written into)."""
        P = self._Pf
        if P is None:
            P = self._Pf = self._full_covariance()
        return P

    @_P.setter
    def _P(self, P: np.ndarray) -> None:
        if self._xf is None:
            self._xf = self._full_state()
        self._Pf, self._blk = P, None

    def _full_state(self) -> np.ndarray:
        """A new 12-vector of the state the blocks hold."""
        xh, _, floats, _ = self._blk
        x = np.empty(N_STATE)
        x.put(_H_INDEX, xh)
        x.put(_ZY_STATE, floats)
        return x

    def _full_covariance(self) -> np.ndarray:
        """A new 12x12 array of the covariance the blocks hold."""
        _, Ph, _, zy = self._blk
        P = np.zeros((N_STATE, N_STATE))
        P.put(_H_FLAT, Ph)
        P.put(_ZY_FLAT, zy)
        return P

    def _block_state(self) -> tuple:
        """The blocks of the state and covariance (taken out of the arrays when these hold them)."""
        blk = self._blk
        if blk is None:
            x, P = self._xf, self._Pf
            blk = self._blk = (x.take(_H_INDEX), P.take(_H_FLAT).reshape(8, 8),
                               tuple(x.take(_ZY_STATE).tolist()), tuple(P.take(_ZY_FLAT).tolist()))
        return blk

    def _set_blocks(self, xh: np.ndarray, Ph: np.ndarray, floats: tuple, zy: tuple) -> None:
        self._blk = (xh, Ph, floats, zy)
        self._xf = self._Pf = None

    def _saved(self) -> tuple:
        """The storage as it is (never written into, only replaced): what a refused update restores."""
        return self._xf, self._Pf, self._blk

    def _restore(self, saved: tuple) -> None:
        self._xf, self._Pf, self._blk = saved

    # ------------------------------------------------------------------ model (5.2)/(5.3)
    def model(self, Ts: float, yaw_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A_kf, B_kf and Q = E Σ_kf Eᵀ of (5.3) for a step ``Ts`` [s] at the yaw ``yaw_rad`` [rad].

        ``u = [φ_r, θ_r, T_th, g, r]``: (5.3)'s inputs and the commanded yaw rate r [rad/s,
        right-handed] ([AnyYaw]). The drift enters through the same columns as the command, i.e. the
        model acts on φ_r + φ_b and θ_r + θ_b (5.2), rotated from the yaw frame by R_z(ψ).
        """
        A0, B0, Q = self._base_model(Ts)
        A, B = A0.copy(), B0.copy()
        self._rotate(A, B, Ts, yaw_rad)
        return A, B, Q

    def _base_model(self, Ts: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The yaw-independent entries of A_kf, B_kf and Q for ``Ts`` (the horizontal tilt columns 0)."""
        h2 = 0.5 * Ts * Ts
        A = np.eye(N_STATE)
        for i in range(3):
            A[i, 3 + i] = Ts  # position += Ts v
            A[6 + i, 9 + i] = Ts  # drift (and yaw) += Ts ω_b
        B = np.zeros((N_STATE, 5))
        B[2, 2] = h2 / self.mass
        B[5, 2] = Ts / self.mass
        B[2, 3] = -h2
        B[5, 3] = -Ts
        B[IX_YAW, 4] = Ts  # ψ += Ts r [AnyYaw]

        E = np.zeros((N_STATE, 7))
        for i in range(3):
            E[i, i] = h2
            E[3 + i, i] = Ts
            E[9 + i, 3 + i] = 1.0
        E[IX_YAW, 6] = Ts
        sig_w = np.diag(
            [self.noise.accel_process_std**2] * 3 + [self.noise.gyro_bias_walk_std**2 * Ts] * 3
            + [self.noise.yaw_rate_process_std**2]
        )
        return A, B, E @ sig_w @ E.T

    def _rotate(self, A: np.ndarray, B: np.ndarray, Ts: float, yaw_rad: float) -> None:
        """Write the tilt columns of (5.2) rotated by R_z(ψ) into A (drift) and B (command) [AnyYaw]:
        x-rows get cψ·a_f − sψ·a_l, y-rows sψ·a_f + cψ·a_l, with a_f = s_θ g θ, a_l = s_φ g φ."""
        g, h2 = self.g, 0.5 * Ts * Ts
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        f, left = self.pitch_sign * g, self.roll_sign * g
        for row, k in ((0, h2), (3, Ts)):           # position rows, then velocity rows
            # x ← θ (forward) and φ (left); y likewise
            A[row, 7] = B[row, 1] = k * c * f
            A[row, 6] = B[row, 0] = -k * s * left
            A[row + 1, 7] = B[row + 1, 1] = k * s * f
            A[row + 1, 6] = B[row + 1, 0] = k * c * left

    # ------------------------------------------------------------------ health helpers
    def _set_ok(self, note: str) -> None:
        self._healthy = True
        self._reason = note

    def _refuse(self, reason: str) -> None:
        self._healthy = False
        self._reason = reason

    def _gated(self) -> bool:
        """The measurement was out of the gate (``last_nis``): counted, unhealthy after too many."""
        self._rejects += 1
        msg = f"update: outlier rejected (NIS {self.last_nis:.3g} > {self.gate_chi2:g})"
        if self._rejects >= self.max_consecutive_rejects:
            self._refuse(f"{msg}; {self._rejects} in a row, re-initialise")
        else:
            self._set_ok(msg)
        return False

    def _check_time(self, t: float, what: str) -> float | None:
        """Ts = t − t_filter, or None (and the filter marked unhealthy) if the call is refused."""
        if not self._initialized:
            self._refuse(f"{what}: not initialised")
            return None
        if self._stale:
            self._refuse(f"{what}: stale after a gap; re-initialise")
            return None
        if not math.isfinite(t):
            self._refuse(f"{what}: non-finite timestamp")
            return None
        Ts = t - self._t
        if Ts < 0.0:
            self._refuse(f"{what}: timestamp {t:.6f} before filter time {self._t:.6f}")
            return None
        if Ts > self.max_gap_s:
            self._stale = True
            self._refuse(f"{what}: gap of {Ts:.3f} s > {self.max_gap_s:.3f} s; re-initialise")
            return None
        return Ts

    def _model_for(self, Ts: float, yaw_rad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`model` for ``Ts`` and ``yaw_rad``. The yaw-independent part is kept while ``Ts``
        and the parameters stay the same (the step is the tick or the mocap period nearly always:
        rebuilding three matrices per call was a fifth of the filter's time); the eight rotated
        entries are written into a copy on every step (the yaw moves)."""
        key = (Ts, self.g, self.mass, self.pitch_sign, self.roll_sign, self.noise)
        if self._model_cache is None or self._model_cache[0] != key:
            matrices = self._base_model(Ts)
            for m in matrices:
                m.setflags(write=False)
            self._model_cache = (key, matrices)
        A0, B0, Q = self._model_cache[1]
        A, B = A0.copy(), B0.copy()
        self._rotate(A, B, Ts, yaw_rad)
        return A, B, Q

    def _propagate(self, Ts: float, u: tuple[float, float, float, float]) -> bool:
        if Ts == 0.0:
            return True
        if self._blocks and self.structured:
            return self._propagate_blocks(round(Ts, 9) or Ts, u)
        # the model for Ts rounded to the nanosecond: a difference of two tick times varies in its
        # last bits (0.01 vs 0.010000000000000009), which defeated the cache on nearly every step;
        # rotated by the yaw estimate at the start of the step [AnyYaw]
        A, B, Q = self._model_for(round(Ts, 9) or Ts, float(self._x[IX_YAW]))
        # X̂(k+1|k) from X̂(k|k) (SPEC fix of Algorithm 2)
        x = A @ self._x + B @ (u[0], u[1], u[2], self.g, u[3])
        # not symmetrised here: the update does it; between updates (at most max_gap_s of
        # prediction) the rounding asymmetry stays near 1e-16 relative
        P = A @ self._P @ A.T + Q
        # one sum for both: NaN or inf anywhere makes it non-finite
        if not math.isfinite(float(x.sum() + P.sum())):
            self._refuse("predict: numerical failure")
            return False
        x[IX_YAW] = wrap_angle(float(x[IX_YAW]))
        self._x, self._P = x, P
        return True

    # ------------------------------------------------------------------ per block (module constants)
    def _block_model(self, Ts: float) -> tuple:
        """:meth:`_base_model`'s entries for ``Ts``, per block: the horizontal block's A (8x8, the tilt
        columns 0) and Q, and the vertical and yaw blocks' entries as floats; kept while ``Ts`` and
        the parameters stay the same."""
        key = (Ts, self.g, self.mass, self.pitch_sign, self.roll_sign, self.noise)
        if self._block_cache is None or self._block_cache[0] != key:
            self._block_cache = (key, self._block_entries(Ts))
        return self._block_cache[1]

    def _block_entries(self, Ts: float) -> tuple:
        """:meth:`_base_model`'s block entries for ``Ts`` written out: A = I + Ts (the position and
        drift rows), Q = E Σ Eᵀ entry by entry, each product in the order the matrix product forms it
        (so the same numbers: tests/control/estimation/test_position_kf_blocks.py). In real time the
        step differs on every tick, so the cache above rarely holds: building the 12x12 model for each
        step was a tenth of the station's loop at 10 drones (measured)."""
        h2 = 0.5 * Ts * Ts
        n = self.noise
        a2, w2, y2 = n.accel_process_std ** 2, n.gyro_bias_walk_std ** 2 * Ts, n.yaw_rate_process_std ** 2
        A = np.eye(8)
        A[0, 2] = A[1, 3] = A[4, 6] = A[5, 7] = Ts
        pp, pv, vp, vv = (h2 * a2) * h2, (h2 * a2) * Ts, (Ts * a2) * h2, (Ts * a2) * Ts
        Q = np.zeros((8, 8))
        Q[0, 0] = Q[1, 1] = pp
        Q[0, 2] = Q[1, 3] = pv
        Q[2, 0] = Q[3, 1] = vp
        Q[2, 2] = Q[3, 3] = vv
        Q[6, 6] = Q[7, 7] = w2
        m = self.mass
        vertical = (Ts, h2 / m, -h2, Ts / m, -Ts, pp, pv, vp, vv)
        yaw = (Ts, Ts, (Ts * y2) * Ts, 0.0, 0.0, w2)
        return A, Q, vertical, yaw

    def _propagate_blocks(self, Ts: float, u: tuple[float, float, float, float]) -> bool:
        """:meth:`_propagate` per block (the covariance is block-diagonal: module constants)."""
        A, Q_h, (a_z, b_zt, b_zg, b_vt, b_vg, q_zz, q_zv, q_vz, q_vv), (a_y, b_y, q_pp, q_pw, q_wp, q_ww) \
            = self._block_model(Ts)
        A = A.copy()
        xh_old, Ph_old, (z, vz, psi, w), (p_zz, p_zv, p_vz, p_vv, p_pp, p_pw, p_wp, p_ww) = \
            self._block_state()
        # the tilt entries of :meth:`_rotate`, in the block's order (x, y, vx, vy, φ_b, θ_b, ω_xb, ω_yb)
        g, h2 = self.g, 0.5 * Ts * Ts
        c, s = math.cos(psi), math.sin(psi)
        f, left = self.pitch_sign * g, self.roll_sign * g
        roll, pitch, thrust, yaw_rate = u
        tilt, bu = [], []
        for k in (h2, Ts):
            fx, lx, fy, ly = k * c * f, -k * s * left, k * s * f, k * c * left
            tilt += (fx, lx, fy, ly)
            bu += (lx * roll + fx * pitch, ly * roll + fy * pitch)
        A.put(_TILT_FLAT, tilt)              # A[row, 5], A[row, 4], A[row + 1, 5], A[row + 1, 4]
        bu += _NO_INPUT                       # the drift and bias rows: no command
        xh = A.dot(xh_old) + np.array(bu)
        Ph = A.dot(Ph_old).dot(A.T) + Q_h
        z_new = z + a_z * vz + (b_zt * thrust + b_zg * g)
        vz_new = vz + (b_vt * thrust + b_vg * g)
        psi_new = psi + a_y * w + b_y * yaw_rate
        # A P Aᵀ + Q of the 2x2 blocks A = [[1, a], [0, 1]]
        r0, r1 = p_zz + a_z * p_vz, p_zv + a_z * p_vv
        zy = (r0 + a_z * r1 + q_zz, r1 + q_zv, p_vz + a_z * p_vv + q_vz, p_vv + q_vv)
        r0, r1 = p_pp + a_y * p_wp, p_pw + a_y * p_ww
        zy += (r0 + a_y * r1 + q_pp, r1 + q_pw, p_wp + a_y * p_ww + q_wp, p_ww + q_ww)
        if not math.isfinite(float(_sum(xh) + _sum(Ph, None)) + z_new + vz_new + psi_new + w + sum(zy)):
            self._refuse("predict: numerical failure")
            return False
        self._set_blocks(xh, Ph, (z_new, vz_new, wrap_angle(psi_new), w), zy)
        return True

    def _update_blocks(self, t: float, p: Sequence[float], yaw_rad: float, saved: tuple) -> bool | None:
        """The measurement update of :meth:`update` at ``t`` per block, after the prediction: True if
        used, False if refused (the storage ``saved`` before the prediction restored), None if gated
        out (the caller counts the rejection)."""
        xh, Ph, (z, vz, psi, w), (p_zz, p_zv, p_vz, p_vv, p_pp, p_pw, p_wp, p_ww) = self._block_state()
        r_x, r_y, r_z, r_psi = self._r_list
        y0, y1, y2 = float(p[0]) - float(xh[0]), float(p[1]) - float(xh[1]), float(p[2]) - z
        y3 = wrap_angle(float(yaw_rad) - psi)
        # S = H C Hᵀ + R: a 2x2 block (x, y) and two scalars (z, ψ)
        (a, b), (c, d) = Ph[0:2, 0:2].tolist()
        a += r_x
        d += r_y
        s_z, s_psi = p_zz + r_z, p_pp + r_psi
        det = a * d - b * c
        if not (a > 0.0 and det > 0.0 and s_z > 0.0 and s_psi > 0.0):
            self._restore(saved)
            self._refuse("update: singular innovation covariance")
            return False
        i00, i01, i10, i11 = d / det, -b / det, -c / det, a / det
        nis = y0 * (i00 * y0 + i01 * y1) + y1 * (i10 * y0 + i11 * y1) + y2 * y2 / s_z + y3 * y3 / s_psi
        self.last_nis = nis
        self._t = float(t)
        if not math.isfinite(nis) or nis > self.gate_chi2:
            return None
        K = Ph[:, 0:2].dot(np.array(((i00, i01), (i10, i11))))          # C Hᵀ S⁻¹, (8, 2)
        xh = xh + K.dot(np.array((y0, y1)))
        IKH = self._eye8.copy()
        IKH[:, 0:2] -= K
        Ph = IKH.dot(Ph).dot(IKH.T) + (K * self._r_xy).dot(K.T)          # Joseph form (R diagonal)
        Ph += Ph.T
        Ph *= 0.5
        zy = _joseph_2x2(p_zz, p_zv, p_vz, p_vv, p_zz / s_z, p_vz / s_z, r_z)
        z, vz = z + zy[4] * y2, vz + zy[5] * y2
        zy_psi = _joseph_2x2(p_pp, p_pw, p_wp, p_ww, p_pp / s_psi, p_wp / s_psi, r_psi)
        psi, w = psi + zy_psi[4] * y3, w + zy_psi[5] * y3
        values = zy[0:4] + zy_psi[0:4]
        if not math.isfinite(float(_sum(xh) + _sum(Ph, None)) + z + vz + psi + w + sum(values)):
            self._restore(saved)
            self._refuse("update: numerical failure")
            return False
        self._set_blocks(xh, Ph, (z, vz, wrap_angle(psi), w), values)
        return True

    # ------------------------------------------------------------------ Algorithm 2
    def predict(self, t: float, roll_cmd_rad: float, pitch_cmd_rad: float, thrust_n: float,
                yaw_rate_cmd_rps: float = 0.0) -> None:
        """Time update of Algorithm 2 with (5.2)/(5.3) from the filter time to ``t`` [s].

        ``roll_cmd_rad``, ``pitch_cmd_rad`` are the right-handed commands φ_r, θ_r [rad] (body
        frame), ``thrust_n`` the total thrust T_th [N] and ``yaw_rate_cmd_rps`` the commanded yaw
        rate r [rad/s, right-handed: counter-clockwise seen from above] held over the interval; the
        drift states offset the angles. Refused (state unchanged, ``healthy=False``) on bad input.
        """
        if not _finite(roll_cmd_rad, pitch_cmd_rad, thrust_n, yaw_rate_cmd_rps):
            self._refuse("predict: non-finite command")
            return
        Ts = self._check_time(t, "predict")
        if Ts is None:
            return
        u = (float(roll_cmd_rad), float(pitch_cmd_rad), float(thrust_n), float(yaw_rate_cmd_rps))
        if not self._propagate(Ts, u):
            return
        self._u = u
        self._t = float(t)
        self._set_ok("")

    def update(self, t: float, position: Sequence[float], yaw_rad: float) -> bool:
        """Measurement update of Algorithm 2 with (5.4): mocap position [m] and yaw [rad] at ``t``.

        Returns True if the measurement was used; False if refused (bad input) or gated out.
        """
        if type(position) is tuple and len(position) == 3:
            p = position      # the pipeline's case: no array needed
        else:
            p = np.asarray(position, dtype=float).reshape(-1)
            if p.shape != (3,):
                self._refuse("update: position must have 3 entries")
                return False
        try:
            finite = math.isfinite(float(p[0]) + float(p[1]) + float(p[2]) + float(yaw_rad))
        except (TypeError, ValueError):
            finite = False
        if not finite:
            self._refuse("update: non-finite measurement")
            return False
        Ts = self._check_time(t, "update")
        if Ts is None:
            return False
        # _propagate and the update below build new arrays, never write into these: kept for a rollback
        saved = self._saved()
        if not self._propagate(Ts, self._u):
            return False

        if self._blocks and self.structured:
            used = self._update_blocks(t, p, yaw_rad, saved)
            if used is None:
                return self._gated()
            if used:
                self._rejects = 0
                self._set_ok("")
            return used
        R, idx = self.R, self._meas_idx
        xs = self._x.take(idx).tolist()
        innov = np.array((float(p[0]) - xs[0], float(p[1]) - xs[1], float(p[2]) - xs[2],
                          wrap_angle(float(yaw_rad) - xs[3])))   # y − H x̂
        PHt = self._P[:, idx]                         # C Hᵀ
        S = PHt[idx, :] + R                           # H C Hᵀ + R
        s = S.ravel().tolist()
        if not any(s[i] for i in _OFF_DIAGONAL_4):
            # at yaw 0 the model (5.2)/(5.3) never couples the measured states with each other (x,
            # y, z and the yaw sit in separate blocks of C), so S is diagonal: invert it as such
            # (at another yaw the drift states couple x and y: the general inverse below)
            if not (s[0] > 0.0 and s[5] > 0.0 and s[10] > 0.0 and s[15] > 0.0):
                self._restore(saved)
                self._refuse("update: singular innovation covariance")
                return False
            inv_diag = (1.0 / s[0], 1.0 / s[5], 1.0 / s[10], 1.0 / s[15])
            S_inv = np.diag(inv_diag)
            y = innov.tolist()
            nis = y[0] * y[0] * inv_diag[0] + y[1] * y[1] * inv_diag[1] + y[2] * y[2] * inv_diag[2] \
                + y[3] * y[3] * inv_diag[3]
        else:
            try:
                S_inv = np.linalg.inv(S)
            except np.linalg.LinAlgError:
                self._restore(saved)
                self._refuse("update: singular innovation covariance")
                return False
            nis = float(innov @ S_inv @ innov)
        self.last_nis = nis
        self._t = float(t)
        if not math.isfinite(nis) or nis > self.gate_chi2:
            return self._gated()

        K = PHt @ S_inv  # K = C Hᵀ S⁻¹ (SPEC fix of Algorithm 2)
        x_new = self._x + K @ innov  # the state update missing in Algorithm 2
        IKH = self._eye.copy()
        IKH[:, idx] -= K                              # I − K H
        P_new = IKH @ self._P @ IKH.T + (K * self._r_diag) @ K.T  # Joseph form (R diagonal)
        P_new += P_new.T
        P_new *= 0.5
        if not math.isfinite(float(x_new.sum() + P_new.sum())):
            self._restore(saved)
            self._refuse("update: numerical failure")
            return False
        x_new[IX_YAW] = wrap_angle(float(x_new[IX_YAW]))
        self._x, self._P = x_new, P_new
        self._rejects = 0
        self._set_ok("")
        return True

    @property
    def time(self) -> float:
        """The filter's time [s]: its last predict or update (NaN before initialisation)."""
        return self._t

    # ------------------------------------------------------------------ outputs
    def compensated_attitude_command(self, roll_cmd_rad: float, pitch_cmd_rad: float) -> tuple[float, float]:
        """(φ_r − φ̂_b, θ_r − θ̂_b): the command that makes the true attitude the desired one (SPEC §4.3)."""
        blk = self._blk
        if blk is not None:
            xh = blk[0]
            return (roll_cmd_rad - float(xh[4]), pitch_cmd_rad - float(xh[5]))
        return (roll_cmd_rad - float(self._x[6]), pitch_cmd_rad - float(self._x[7]))

    def estimate_parts(self) -> tuple[float, tuple[float, float, float], tuple[float, float, float],
                                      tuple[float, float], np.ndarray, bool, str]:
        """(time, position, velocity, (φ̂_b, θ̂_b), covariance, healthy, reason): what :meth:`state`
        holds that the pipeline reads on every tick, without building the snapshot (the same values;
        the covariance the 6x6 position-velocity part, as the ESEKF's: what the planner reads, a
        read-only copy)."""
        blk = self._blk
        if blk is not None and self._Pf is None:
            # a new array (never the filter's own): the blocks are the filter's storage
            P = np.zeros((6, 6))
            P.put(_PV_FROM_H, blk[1].take(_H_PV))
            P.put(_PV_ZV, blk[3][0:4])
            P.setflags(write=False)
            xh = blk[0].tolist()
            z, vz = blk[2][0], blk[2][1]
            return (self._t, (xh[0], xh[1], z), (xh[2], xh[3], vz), (xh[4], xh[5]), P, self._healthy,
                    self._reason)
        P = self._P[0:6, 0:6].copy()
        P.setflags(write=False)
        x = self._x.tolist()
        return (self._t, (x[0], x[1], x[2]), (x[3], x[4], x[5]), (x[6], x[7]), P, self._healthy,
                self._reason)

    def state(self) -> PositionKfState:
        """A frozen snapshot of the estimate, its 12x12 covariance and the health flag."""
        # a copy: a read-only flag alone does not protect the filter's own array, since the owner of
        # an array may set it writable again (144 floats: 0.7 µs with the flag, measured)
        P = self._P.copy()
        P.setflags(write=False)
        x = self._x

        def t3(sl: slice) -> tuple[float, float, float]:
            return tuple(x[sl].tolist())  # type: ignore[return-value]

        return PositionKfState(
            time=self._t,
            position=t3(IX_POS),
            velocity=t3(IX_VEL),
            attitude_bias=t3(IX_ATT_BIAS),
            gyro_bias=t3(IX_GYRO_BIAS),
            covariance=P,
            healthy=self._healthy,
            reason=self._reason,
            yaw=float(x[IX_YAW]),
        )
