"""Simulated Crazyflie battery: a single-cell (1S) 250 mAh LiPo that sags under load and drains.

The model is the simplest one that shows both effects the firmware reacts to (``pm.vbat``, the
battery compensation of the motor PWM, the low-battery warnings at 3.2 V / 3.0 V):

    V_terminal = OCV(soc) − I · R_int            (sag under load)
    d soc / dt = −I / (3.6 · capacity_mAh)       (coulomb counting; I in A, t in s)

``OCV`` is a piecewise-linear open-circuit-voltage table. Pure: no clock, no I/O; time steps are
passed in. The current is the caller's (the simulated firmware adds the motors' current to the
electronics'); :func:`motor_current_estimate` gives a measured figure for a total thrust.

Sources:

* capacity 250 mAh, 1S LiPo: Bitcraze's Crazyflie 2.x battery (product specification);
* OCV table: the firmware's ``LiPoTypicalChargeCurve`` (crazyflie-firmware
  ``src/hal/src/pm_stm32f4.c``: 0 % 3.00 V, 10 % 3.78 V … 90 % 4.10 V), completed with 4.20 V at
  100 % (the LiPo charge cut-off);
* 3.0 V empty: the firmware's ``DEFAULT_BAT_CRITICAL_LOW_VOLTAGE`` for the CF2
  (``src/platform/interface/platform_defaults_cf2.h``; ``DEFAULT_BAT_LOW_VOLTAGE`` is 3.2 V);
* current versus thrust: Bitcraze's thrust-stand table,
:data:`groundstation.control.vehicle.params.BITCRAZE_THRUST_TABLE`.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from groundstation.control.vehicle.params import BITCRAZE_THRUST_TABLE

#: The firmware's LiPo curve (pm_stm32f4.c, 0..90 % in 10 % steps) plus 4.20 V at 100 %.
CRAZYFLIE_OCV_TABLE: tuple[tuple[float, float], ...] = (
    (0.0, 3.00), (0.1, 3.78), (0.2, 3.83), (0.3, 3.87), (0.4, 3.89), (0.5, 3.92),
    (0.6, 3.96), (0.7, 4.00), (0.8, 4.04), (0.9, 4.10), (1.0, 4.20),
)

#: Thrust [g] and current [A] columns of Bitcraze's measurement (whole Crazyflie: the 0.24 A at
#: 0 g is the electronics; 4.44 A at 57.9 g is 93.75 % PWM).
_THRUST_G = np.array([row[1] for row in BITCRAZE_THRUST_TABLE])
_CURRENT_A = np.array([row[4] for row in BITCRAZE_THRUST_TABLE])


def _finite(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


@dataclass(frozen=True)
class BatteryParams:
    """A 1S LiPo: capacity, internal resistance and open-circuit-voltage curve."""

    capacity_mah: float = 250.0
    """Rated capacity [mAh]: the Crazyflie 2.x's 250 mAh cell."""
    internal_resistance_ohm: float = 0.25
    """Effective series resistance [Ω], including the cell's polarisation at ~8 C, the connector
    and the PCB. Bitcraze's thrust table drops from 4.01 V at 0.24 A to 3.30 V at 4.44 A, i.e.
    ≈ 0.17 Ω with the charge used during the test mixed in; 0.25 Ω is a chosen value (an
    assumption, not a measurement) that also covers the extra polarisation of a long hover and
    an aged cell. At a 2 A hover it sags the battery by 0.5 V."""
    ocv_table: tuple[tuple[float, float], ...] = CRAZYFLIE_OCV_TABLE
    """``(state of charge 0..1, open-circuit voltage V)`` points, state of charge strictly
    increasing from 0 to 1, voltage non-decreasing; linear in between."""
    initial_soc: float = 1.0
    """State of charge at power-up, 0..1."""

    def __post_init__(self) -> None:
        cap = _finite("BatteryParams.capacity_mah", self.capacity_mah)
        if cap <= 0.0:
            raise ValueError(f"BatteryParams.capacity_mah must be > 0, got {self.capacity_mah!r}")
        r = _finite("BatteryParams.internal_resistance_ohm", self.internal_resistance_ohm)
        if r < 0.0:
            raise ValueError("BatteryParams.internal_resistance_ohm must be >= 0, got "
                             f"{self.internal_resistance_ohm!r}")
        soc0 = _finite("BatteryParams.initial_soc", self.initial_soc)
        if not 0.0 <= soc0 <= 1.0:
            raise ValueError(f"BatteryParams.initial_soc must be within [0, 1], got {self.initial_soc!r}")
        table = self.ocv_table
        if not isinstance(table, tuple) or len(table) < 2:
            raise ValueError(f"BatteryParams.ocv_table needs at least two (soc, V) points, got {table!r}")
        for i, point in enumerate(table):
            if not isinstance(point, tuple) or len(point) != 2:
                raise ValueError(f"BatteryParams.ocv_table[{i}] must be a (soc, V) pair, got {point!r}")
            _finite(f"BatteryParams.ocv_table[{i}] soc", point[0])
            v = _finite(f"BatteryParams.ocv_table[{i}] voltage", point[1])
            if not 0.0 < v <= 5.0:
                raise ValueError(f"BatteryParams.ocv_table[{i}] voltage must be in (0, 5] V, got {v!r}")
        socs = [p[0] for p in table]
        volts = [p[1] for p in table]
        if socs[0] != 0.0 or socs[-1] != 1.0 or any(b <= a for a, b in itertools.pairwise(socs)):
            raise ValueError("BatteryParams.ocv_table state of charge must rise strictly from 0 to 1, got "
                             f"{socs!r}")
        if any(b < a for a, b in itertools.pairwise(volts)):
            raise ValueError("BatteryParams.ocv_table voltage must not fall as the charge rises, got "
                             f"{volts!r}")

    @property
    def full_voltage(self) -> float:
        """Open-circuit voltage when full [V] (4.20 V by default)."""
        return self.ocv_table[-1][1]

    @property
    def floor_voltage(self) -> float:
        """Open-circuit voltage when empty [V] (3.00 V by default); it never goes below this."""
        return self.ocv_table[0][1]


class BatteryModel:
    """State of charge and terminal voltage of one battery.

    Args:
        params: capacity, resistance, OCV curve and initial charge.
    """

    def __init__(self, params: BatteryParams | None = None) -> None:
        if params is None:
            params = BatteryParams()
        if not isinstance(params, BatteryParams):
            raise ValueError(f"params must be BatteryParams, got {params!r}")
        self.params = params
        self._soc_points = np.array([p[0] for p in params.ocv_table])
        self._v_points = np.array([p[1] for p in params.ocv_table])
        # Coulombs in a full battery: mAh · 3.6 C/mAh.
        self._capacity_c = params.capacity_mah * 3.6
        self._soc = float(params.initial_soc)
        self._current = 0.0
        self._voltage: float | None = None  # cached terminal voltage (the firmware reads it every 2 ms)

    @property
    def soc(self) -> float:
        """State of charge, 0 (empty) .. 1 (full)."""
        return self._soc

    @property
    def ocv(self) -> float:
        """Open-circuit voltage [V] at the present state of charge."""
        return float(np.interp(self._soc, self._soc_points, self._v_points))

    @property
    def current(self) -> float:
        """The current [A] of the last :meth:`step` (positive = discharging)."""
        return self._current

    @property
    def voltage(self) -> float:
        """Terminal voltage [V] at the last step's current: OCV(soc) − I·R, never below 0."""
        v = self._voltage
        if v is None:
            v = self._voltage = max(0.0, self.ocv - self._current * self.params.internal_resistance_ohm)
        return v

    def step(self, current_a: float, dt: float) -> float:
        """Draw ``current_a`` [A] for ``dt`` [s] and return the terminal voltage [V] at its end.

        Positive current discharges; a negative one charges (USB). The state of charge is held in
        [0, 1], so a fully discharged battery stays at the floor voltage OCV(0) = 3.0 V (minus the
        sag of whatever current is still drawn) instead of extrapolating the curve.
        """
        i = _finite("current_a", current_a)
        dt = _finite("dt", dt)
        if dt < 0.0:
            raise ValueError(f"dt must be >= 0 s, got {dt!r}")
        self._current = i
        self._soc = min(1.0, max(0.0, self._soc - i * dt / self._capacity_c))
        self._voltage = None
        return self.voltage

    @staticmethod
    def step_all(models: Sequence[BatteryModel], currents_a: np.ndarray, dt: float) -> list[float]:
        """:meth:`step` of each of ``models`` with its current ``currents_a[k]`` [A] for ``dt`` [s], at
        once (a fleet's batteries), for batteries of one OCV table (the first's): the same
        operations, so the same floats (tests/drivers/crazyradio/sim/test_sim_fleet_firmware.py).
        The currents are trusted (the simulated firmware's own, finite); returns the terminal
        voltages [V]."""
        first = models[0]
        soc = np.array([m._soc for m in models])
        soc -= currents_a * dt / np.array([m._capacity_c for m in models])
        np.maximum(soc, 0.0, out=soc)
        np.minimum(soc, 1.0, out=soc)
        ocv = np.interp(soc, first._soc_points, first._v_points)
        volts = ocv - currents_a * np.array([m.params.internal_resistance_ohm for m in models])
        np.maximum(volts, 0.0, out=volts)
        out = volts.tolist()
        for m, i, s, v in zip(models, currents_a.tolist(), soc.tolist(), out, strict=True):
            m._current, m._soc, m._voltage = i, s, v
        return out

    def shares_table_with(self, other: BatteryModel) -> bool:
        """Whether ``other`` has this battery's OCV table (:meth:`step_all` takes the first's)."""
        return self.params.ocv_table == other.params.ocv_table

    def set_state_of_charge(self, soc: float) -> None:
        """Set the state of charge (0..1), e.g. for the fault "nearly empty battery"."""
        s = _finite("soc", soc)
        if not 0.0 <= s <= 1.0:
            raise ValueError(f"soc must be within [0, 1], got {soc!r}")
        self._soc = s
        self._voltage = None

    def time_to_voltage(self, current_a: float, cutoff_v: float) -> float:
        """Seconds of a constant ``current_a`` [A] > 0 from the present charge until the terminal
        voltage first falls to ``cutoff_v`` [V] (0 if already there, ``inf`` if it never does).

        Exact for the piecewise-linear OCV: solves OCV(soc) = cutoff + I·R on the table, then
        divides the charge above that point by the current. Does not change the state.
        """
        i = _finite("current_a", current_a)
        v_cut = _finite("cutoff_v", cutoff_v)
        if i <= 0.0:
            raise ValueError(f"current_a must be > 0 A to discharge, got {current_a!r}")
        target_ocv = v_cut + i * self.params.internal_resistance_ohm
        if self.ocv <= target_ocv:
            return 0.0
        if target_ocv < self._v_points[0]:
            return math.inf
        # The OCV is non-decreasing in soc: find the highest soc at which it is <= the target.
        soc_cut = 0.0
        for k in range(len(self._v_points) - 1):
            v0, v1 = self._v_points[k], self._v_points[k + 1]
            s0, s1 = self._soc_points[k], self._soc_points[k + 1]
            if v0 <= target_ocv <= v1:
                soc_cut = s1 if v1 == v0 else s0 + (target_ocv - v0) / (v1 - v0) * (s1 - s0)
        return (self._soc - soc_cut) * self._capacity_c / i


def motor_current_estimate(total_thrust_grams: float) -> float:
    """Total current [A] of a Crazyflie producing ``total_thrust_grams`` [g] of thrust.

    Linear interpolation of Bitcraze's thrust-stand measurement
    (:data:`groundstation.control.vehicle.params.BITCRAZE_THRUST_TABLE`: 0.24 A at 0 g … 4.44 A at 57.9 g).
    The figure
    includes the electronics (the 0.24 A at zero thrust). Above the table's 57.9 g, which is near
    the most the motors give, the current is held at 4.44 A. Negative or non-finite thrust raises.
    """
    g = _finite("total_thrust_grams", total_thrust_grams)
    if g < 0.0:
        raise ValueError(f"total_thrust_grams must be >= 0 g, got {total_thrust_grams!r}")
    return float(np.interp(g, _THRUST_G, _CURRENT_A))
