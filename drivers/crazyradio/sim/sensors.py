"""Simulated Crazyflie 2.x sensors: the BMI088 IMU and the BMP388 barometer, in FIRMWARE units.

These models sit between the physics (SI units, :mod:`groundstation.control.vehicle.quadrotor_fleet`) and the
simulated
firmware. Their outputs are what the firmware's sensor task hands to the estimators and to the log
subsystem (``acc.*``, ``gyro.*``, ``baro.*``):

* accelerometer: body-frame specific force in **g** (reads ``(0, 0, +1)`` at rest, level);
* gyroscope: body rates in **deg/s**, right-handed body frame (x forward, y left, z up);
* barometer: altitude above sea level in **m**, pressure in **mbar**, temperature in **°C**.

The structure is the thesis's sensor model (SPEC §3.1, (4.1), (4.2), (4.5)) and its bias random
walk (4.9), in discrete time with the step ``dt`` passed in:

    y(k)      = x(k) + b(k) + w(k)              (measurement = truth + bias + white noise)
    b(k + 1)  = b(k) + w_b(k),   w_b ~ N(0, dt · σ_b²)

For the white noise the datasheets give a noise density ``N`` (per √Hz) and the sensor is
band-limited by its internal filter of bandwidth ``B``, so one output sample has variance
``N² · B`` (independent of the sample rate as long as it is at least 2B). In the SPEC's notation
``N(0, T_s Σ)`` this is ``Σ = N² B / T_s``. Appendix K of the thesis, which held the covariances, is
missing (SPEC §6), so every number below is chosen from a datasheet or the firmware and its source
is stated where it is defined.

Everything is pure: no clock, no I/O; randomness comes only from the ``numpy.random.Generator``
passed in, so a seed gives bit-identical samples. The firmware's own processing after the chip
(boot-time gyro bias calibration, accelerometer scale calibration, the 80 Hz / 30 Hz software
low-pass filters of ``sensors_bmi088_bmp3xx.c``) is NOT done here; it belongs to the simulated
firmware's sensor task.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from groundstation.control.vehicle.params import GRAVITY

FloatArray = NDArray[np.float64]

#: m/s² per g used to express specific force in g. The firmware uses GRAVITY_MAGNITUDE = 9.81
#: (crazyflie-firmware ``src/utils/interface/physicalConstants.h``), the same as the physics, so
#: a drone at rest reads exactly +1 g before noise and bias.
MPS2_PER_G: float = GRAVITY

#: Sea-level reference pressure [hPa = mbar] and temperature [K] of the firmware's altitude
#: formula: ``asl = ((1015.7 / p)^0.1902630958 - 1) · (25 + 273.15) / 0.0065``
#: (crazyflie-firmware ``src/hal/src/sensors_bmi088_bmp3xx.c``, ``sensorsScaleBaro``).
FIRMWARE_BARO_P0_MBAR: float = 1015.7
FIRMWARE_BARO_T0_K: float = 25.0 + 273.15
FIRMWARE_BARO_EXPONENT: float = 0.1902630958
FIRMWARE_BARO_LAPSE_K_PER_M: float = 0.0065


def _finite(name: str, value: float) -> float:
    """``value`` as a float; raise ValueError naming it if it is not a finite real number."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def _non_negative(owner: str, name: str, value: float) -> float:
    v = _finite(f"{owner}.{name}", value)
    if v < 0.0:
        raise ValueError(f"{owner}.{name} must be >= 0, got {value!r}")
    return v


def _positive(owner: str, name: str, value: float) -> float:
    v = _finite(f"{owner}.{name}", value)
    if v <= 0.0:
        raise ValueError(f"{owner}.{name} must be > 0, got {value!r}")
    return v


def _time_step(dt: float) -> float:
    v = _finite("dt", dt)
    if v <= 0.0:
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    return v


def _vec3(name: str, value: ArrayLike) -> FloatArray:
    """A (3,) float array; raise ValueError naming the value if the shape is wrong or not finite."""
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return v


def _check_rng(rng: np.random.Generator) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator (seeded by the caller), got {rng!r}")
    return rng


# ---------------------------------------------------------------------------------------------
# IMU (Bosch BMI088)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ImuNoise:
    """Noise, bias and range of the Crazyflie 2.1's Bosch BMI088 IMU, in firmware units.

    Sources: Bosch Sensortec, *BMI088 data sheet*, BST-BMI088-DS001 (rev. 1.3/1.4, 2018), and the
    sensor configuration of crazyflie-firmware ``src/hal/src/sensors_bmi088_bmp3xx.c``
    (gyro ±2000 °/s, ODR 1000 Hz, 116 Hz bandwidth; accelerometer ±24 g, ODR 1600 Hz, OSR4).
    The datasheet gives no bias random walk: those two values are engineering choices typical of
    consumer MEMS parts (stated below), small enough that the boot calibration stays valid over a
    flight but large enough that yaw drift is visible in the complementary filter.
    """

    accel_noise_density: float = 175e-6
    """Accelerometer white-noise density N_a [g/√Hz]. BMI088 data sheet: 175 µg/√Hz (typ.)."""
    accel_bandwidth_hz: float = 145.0
    """Accelerometer output bandwidth B_a [Hz]: the data sheet's -3 dB cut-off for ODR 1600 Hz
    with OSR4 filtering, the firmware's setting (``BMI088_ACCEL_BW_OSR4``, ``ODR_1600_HZ``).
    Per-sample white-noise std = N_a·√B_a ≈ 2.1 mg."""
    accel_bias_random_walk: float = 5e-5
    """Accelerometer bias random walk σ_ba [g/√s] (bias std grows as σ_ba·√t). Not in the data
    sheet; chosen (≈ 0.5 mm/s²/√s, typical of consumer MEMS): ≈ 1 mg after a 7-minute flight."""
    accel_initial_bias_std: float = 0.01
    """Per-axis std of the accelerometer bias at power-up [g]. BMI088 data sheet: zero-g offset
    ±20 mg (typ.), taken as a 2σ bound. The firmware does not remove it (it calibrates only the
    scale), so it tilts the complementary filter's level by up to ~0.6°."""
    gyro_noise_density: float = 0.014
    """Gyroscope white-noise density N_g [°/s/√Hz]. BMI088 data sheet: 0.014 °/s/√Hz (typ.)."""
    gyro_bandwidth_hz: float = 116.0
    """Gyroscope output bandwidth B_g [Hz]: ``BMI088_GYRO_BW_116_ODR_1000_HZ`` in the firmware.
    Per-sample white-noise std = N_g·√B_g ≈ 0.15 °/s."""
    gyro_bias_random_walk: float = 2e-3
    """Gyroscope bias random walk σ_bω [°/s/√s] (≈ 3.5e-5 rad/s/√s). Not in the data sheet
    (which quotes a bias stability of about 2 °/h); chosen: ≈ 0.04 °/s after a 7-minute flight."""
    gyro_initial_bias_std: float = 0.5
    """Per-axis std of the gyroscope bias at power-up [°/s]. BMI088 data sheet: zero-rate offset
    ±1 °/s (typ.), taken as a 2σ bound. The firmware measures and removes it at boot (512 still
    samples, ``sensors_bmi088_bmp3xx.c``); that is the simulated firmware's job, not this model's."""
    accel_range_g: float = 24.0
    """Accelerometer full scale [g]: ±24 g (``SENSORS_BMI088_ACCEL_CFG 24``); outputs saturate."""
    gyro_range_dps: float = 2000.0
    """Gyroscope full scale [°/s]: ±2000 °/s (``BMI088_GYRO_RANGE_2000_DPS``); outputs saturate."""
    quantize: bool = True
    """Round outputs to the 16-bit LSB of the chosen range, as the chip does:
    2·24/65536 g ≈ 0.73 mg and 2·2000/65536 °/s ≈ 0.061 °/s (the firmware's ``*_PER_LSB_CFG``)."""

    def __post_init__(self) -> None:
        for name in ("accel_noise_density", "accel_bias_random_walk", "accel_initial_bias_std",
                     "gyro_noise_density", "gyro_bias_random_walk", "gyro_initial_bias_std"):
            _non_negative("ImuNoise", name, getattr(self, name))
        for name in ("accel_bandwidth_hz", "gyro_bandwidth_hz", "accel_range_g", "gyro_range_dps"):
            _positive("ImuNoise", name, getattr(self, name))
        if not isinstance(self.quantize, bool):
            raise ValueError(f"ImuNoise.quantize must be a bool, got {self.quantize!r}")

    @property
    def accel_white_std_g(self) -> float:
        """Std of the accelerometer white noise of one sample [g]: N_a·√B_a."""
        return self.accel_noise_density * math.sqrt(self.accel_bandwidth_hz)

    @property
    def gyro_white_std_dps(self) -> float:
        """Std of the gyroscope white noise of one sample [°/s]: N_g·√B_g."""
        return self.gyro_noise_density * math.sqrt(self.gyro_bandwidth_hz)

    @property
    def accel_lsb_g(self) -> float:
        """Accelerometer resolution [g/LSB] of the 16-bit output at the chosen range."""
        return 2.0 * self.accel_range_g / 65536.0

    @property
    def gyro_lsb_dps(self) -> float:
        """Gyroscope resolution [°/s per LSB] of the 16-bit output at the chosen range."""
        return 2.0 * self.gyro_range_dps / 65536.0


#: An ideal IMU: no noise, no bias, no quantisation (ranges kept). Handy in tests and demos.
IDEAL_IMU = ImuNoise(accel_noise_density=0.0, accel_bias_random_walk=0.0, accel_initial_bias_std=0.0,
                     gyro_noise_density=0.0, gyro_bias_random_walk=0.0, gyro_initial_bias_std=0.0,
                     quantize=False)


class ImuModel:
    """The BMI088 accelerometer and gyroscope of one Crazyflie, (4.1)-(4.2) with (4.9).

    Args:
        noise: noise densities, bias walks, initial bias spreads and ranges.
        rng: the caller's seeded generator; the initial biases are drawn from it here (accelerometer
            x, y, z first, then gyroscope x, y, z), and every :meth:`sample` draws 12 normals from
            it, so the same seed and the same calls give bit-identical outputs.
    """

    def __init__(self, noise: ImuNoise, rng: np.random.Generator) -> None:
        if not isinstance(noise, ImuNoise):
            raise ValueError(f"noise must be ImuNoise, got {noise!r}")
        self.noise = noise
        self._rng = _check_rng(rng)
        draw = self._rng.standard_normal(6)
        self._accel_bias = draw[:3] * noise.accel_initial_bias_std
        self._gyro_bias = draw[3:] * noise.gyro_initial_bias_std
        # Per-sample white-noise std [g], [°/s] and walk scales, computed once.
        self._acc_white = noise.accel_white_std_g
        self._gyro_white = noise.gyro_white_std_dps
        # The fast path's state (sample_floats): biases as floats, normals drawn a block ahead.
        self._fast_ready = False
        self._normals: list[list[float]] = []
        self._normal_at = 0

    @property
    def accel_bias_g(self) -> FloatArray:
        """Current accelerometer bias a_b [g], body frame (a copy)."""
        self._leave_fast_path()
        return self._accel_bias.copy()

    @property
    def gyro_bias_dps(self) -> FloatArray:
        """Current gyroscope bias ω_b [°/s], body frame (a copy)."""
        self._leave_fast_path()
        return self._gyro_bias.copy()

    def _leave_fast_path(self) -> None:
        if self._fast_ready:
            self._accel_bias = np.array(self._fast_ab)
            self._gyro_bias = np.array(self._fast_gb)
            self._fast_ready = False

    NORMALS_BLOCK = 256
    """Samples' worth of normals :meth:`sample_floats` draws at a time (12 per sample)."""

    def sample_floats(self, fx: float, fy: float, fz: float, wx: float, wy: float, wz: float,
                      dt: float) -> tuple[float, float, float, float, float, float]:
        """:meth:`sample` for the simulated firmware's hot path: the same model on plain floats,
        without the argument checks (the firmware passes the physics' finite floats and its own
        positive ``dt``), returning ``(ax, ay, az [g], gx, gy, gz [°/s])``.

        Each sample uses 12 standard normals as :meth:`sample` does, but they are drawn from the
        generator :data:`NORMALS_BLOCK` samples ahead (one call of the generator instead of one per
        sample), so the stream of values differs from :meth:`sample`'s: still a function of the seed
        and the calls alone. Mixing the two paths on one model is allowed (they share the biases).
        """
        if not self._fast_ready:
            self._fast_ab = [float(v) for v in self._accel_bias]
            self._fast_gb = [float(v) for v in self._gyro_bias]
            n = self.noise
            self._fast_const = (n.accel_bias_random_walk, n.gyro_bias_random_walk, n.quantize,
                                n.accel_lsb_g, n.gyro_lsb_dps, n.accel_range_g, n.gyro_range_dps)
            self._fast_ready = True
        if self._normal_at >= len(self._normals):
            self._normals = self._rng.standard_normal((self.NORMALS_BLOCK, 12)).tolist()
            self._normal_at = 0
        z = self._normals[self._normal_at]
        self._normal_at += 1
        ab, gb = self._fast_ab, self._fast_gb
        aw, gw = self._acc_white, self._gyro_white
        walk_a, walk_g, quantize, lsb_a, lsb_g, range_a, range_g = self._fast_const
        k = 1.0 / MPS2_PER_G
        d = 180.0 / math.pi
        ax = fx * k + ab[0] + aw * z[0]
        ay = fy * k + ab[1] + aw * z[1]
        az = fz * k + ab[2] + aw * z[2]
        gx = wx * d + gb[0] + gw * z[3]
        gy = wy * d + gb[1] + gw * z[4]
        gz = wz * d + gb[2] + gw * z[5]
        # Bias walk after the sample: b(k+1) = b(k) + N(0, dt σ_b²) (4.9).
        sqdt = math.sqrt(dt)
        sa, sg = walk_a * sqdt, walk_g * sqdt
        ab[0] += sa * z[6]
        ab[1] += sa * z[7]
        ab[2] += sa * z[8]
        gb[0] += sg * z[9]
        gb[1] += sg * z[10]
        gb[2] += sg * z[11]
        if quantize:
            # round() is round-half-even, as np.rint; counts saturate at the int16 range
            cax, cay, caz = round(ax / lsb_a), round(ay / lsb_a), round(az / lsb_a)
            cgx, cgy, cgz = round(gx / lsb_g), round(gy / lsb_g), round(gz / lsb_g)
            if not (-32768 <= cax <= 32767 and -32768 <= cay <= 32767 and -32768 <= caz <= 32767
                    and -32768 <= cgx <= 32767 and -32768 <= cgy <= 32767 and -32768 <= cgz <= 32767):
                cax, cay, caz, cgx, cgy, cgz = (min(max(c, -32768), 32767)
                                                for c in (cax, cay, caz, cgx, cgy, cgz))
            return cax * lsb_a, cay * lsb_a, caz * lsb_a, cgx * lsb_g, cgy * lsb_g, cgz * lsb_g
        return (min(max(ax, -range_a), range_a), min(max(ay, -range_a), range_a),
                min(max(az, -range_a), range_a), min(max(gx, -range_g), range_g),
                min(max(gy, -range_g), range_g), min(max(gz, -range_g), range_g))

    def sample(self, specific_force_body_mps2: ArrayLike, angular_velocity_body_rads: ArrayLike,
               dt: float) -> tuple[FloatArray, FloatArray]:
        """One IMU sample, then advance the bias random walks by ``dt``.

        Args:
            specific_force_body_mps2: true specific force R{q}ᵀ(V̇ + g ẑ) [m/s²] in the body frame
                (+g on z at rest or in hover; :meth:`QuadrotorFleet.specific_force_body`).
            angular_velocity_body_rads: true body rates ω_B [rad/s].
            dt: time to the next sample [s] (> 0); scales the bias walk as N(0, dt·σ_b²) (4.9).

        Returns:
            ``(acc_g, gyro_dps)``: accelerometer [g] and gyroscope [°/s] readings, shape (3,) each,
            saturated at the ranges and (if enabled) quantised to the LSB.
        """
        f = _vec3("specific_force_body_mps2", specific_force_body_mps2)
        w = _vec3("angular_velocity_body_rads", angular_velocity_body_rads)
        dt = _time_step(dt)
        self._leave_fast_path()
        n = self.noise
        z = self._rng.standard_normal(12)
        acc = f / MPS2_PER_G + self._accel_bias + self._acc_white * z[0:3]
        gyro = np.degrees(w) + self._gyro_bias + self._gyro_white * z[3:6]
        # Bias walk after the sample: b(k+1) = b(k) + N(0, dt σ_b²) (4.9).
        sqdt = math.sqrt(dt)
        self._accel_bias = self._accel_bias + (n.accel_bias_random_walk * sqdt) * z[6:9]
        self._gyro_bias = self._gyro_bias + (n.gyro_bias_random_walk * sqdt) * z[9:12]
        return (self._digitise(acc, n.accel_range_g, n.accel_lsb_g),
                self._digitise(gyro, n.gyro_range_dps, n.gyro_lsb_dps))

    def _digitise(self, value: FloatArray, full_scale: float, lsb: float) -> FloatArray:
        """Saturate at ±full scale and round to the LSB, as the 16-bit ADC output does."""
        if self.noise.quantize:
            counts = np.clip(np.rint(value / lsb), -32768.0, 32767.0)
            return counts * lsb
        return np.clip(value, -full_scale, full_scale)


# ---------------------------------------------------------------------------------------------
# Barometer (Bosch BMP388)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BarometerParams:
    """Parameters of the Crazyflie 2.1's Bosch BMP388 barometer model (SPEC (4.5) plus a bias).

    ``asl = lab_altitude_asl_m + z_true + bias + N(0, noise_std_m²)``, with the bias a random walk.
    The reading is ABSOLUTE altitude above sea level: the firmware does not zero it at boot, so a
    lab 40 m above sea level reads ≈ 40 m on the floor (crtp-firmware.md §8.4).

    Sources: Bosch Sensortec, *BMP388 data sheet*, BST-BMP388-DS001; firmware settings in
    crazyflie-firmware ``sensors_bmi088_bmp3xx.c`` (pressure oversampling x8, temperature x1,
    IIR coefficient 3, ODR 50 Hz, read at ``SENSORS_READ_BARO_HZ`` = 50 Hz).
    """

    lab_altitude_asl_m: float = 40.0
    """Altitude of the lab floor (world z = 0) above sea level [m]."""
    noise_std_m: float = 0.1
    """White noise std of one altitude sample [m]. At x8 oversampling the BMP388 resolves
    0.33 Pa/LSB and its RMS pressure noise is of the order of 1 Pa; near sea level 1 hPa ≈ 8.3 m,
    so 1 Pa ≈ 8 cm, rounded to 0.1 m. (Prop wash makes real in-flight readings noisier.)"""
    bias_random_walk_m: float = 0.01
    """Random walk of the altitude bias [m/√s] (weather, ventilation, self-heating; the data sheet
    quotes a temperature coefficient of offset of about ±0.75 Pa/K). Chosen: ≈ 0.2 m over 7 min."""
    initial_bias_std_m: float = 0.0
    """Std of the bias at power-up [m]. The firmware's formula assumes 1015.7 hPa at sea level, so
    real absolute readings are off by the weather (metres); 0 keeps asl = lab altitude + z."""
    temperature_c: float = 25.0
    """Air temperature at the sensor [°C] (the firmware's formula also assumes 25 °C)."""
    temperature_noise_std_c: float = 0.01
    """White noise std of the temperature reading [°C] (BMP388 resolution ≈ 0.005 °C)."""

    def __post_init__(self) -> None:
        _finite("BarometerParams.lab_altitude_asl_m", self.lab_altitude_asl_m)
        if not -500.0 <= self.lab_altitude_asl_m <= 9000.0:
            raise ValueError("BarometerParams.lab_altitude_asl_m must be within [-500, 9000] m, got "
                             f"{self.lab_altitude_asl_m!r}")
        for name in ("noise_std_m", "bias_random_walk_m", "initial_bias_std_m", "temperature_noise_std_c"):
            _non_negative("BarometerParams", name, getattr(self, name))
        t = _finite("BarometerParams.temperature_c", self.temperature_c)
        if not -40.0 <= t <= 85.0:
            raise ValueError(
                f"BarometerParams.temperature_c must be within the BMP388's -40..85 °C, got {t!r}")


#: The name the first design used for the barometer's parameters; the same class.
BarometerModel = BarometerParams


@dataclass(frozen=True)
class BaroReading:
    """One barometer sample as the firmware logs it (``baro.asl``, ``baro.pressure``, ``baro.temp``)."""

    asl_m: float
    """Altitude above sea level [m]."""
    pressure_mbar: float
    """Static pressure [mbar = hPa], consistent with ``asl_m`` through the firmware's formula."""
    temperature_c: float
    """Temperature [°C]."""


def pressure_from_asl(asl_m: float) -> float:
    """Pressure [mbar] whose firmware altitude is ``asl_m``: the inverse of ``sensorsScaleBaro``.

    ``p = 1015.7 · (1 + 0.0065 · asl / 298.15)^(-1 / 0.1902630958)``, so that the simulated
    firmware, converting the pressure back, reports exactly ``asl_m``.
    """
    asl = _finite("asl_m", asl_m)
    base = 1.0 + FIRMWARE_BARO_LAPSE_K_PER_M * asl / FIRMWARE_BARO_T0_K
    if base <= 0.0:
        raise ValueError(f"asl_m {asl_m!r} m is outside the barometric formula's domain")
    return FIRMWARE_BARO_P0_MBAR * base ** (-1.0 / FIRMWARE_BARO_EXPONENT)


def asl_from_pressure(pressure_mbar: float) -> float:
    """Altitude [m] the firmware computes from a pressure [mbar] (``sensorsScaleBaro``)."""
    p = _finite("pressure_mbar", pressure_mbar)
    if p <= 0.0:
        raise ValueError(f"pressure_mbar must be > 0, got {pressure_mbar!r}")
    return ((FIRMWARE_BARO_P0_MBAR / p) ** FIRMWARE_BARO_EXPONENT - 1.0) * FIRMWARE_BARO_T0_K \
        / FIRMWARE_BARO_LAPSE_K_PER_M


class Barometer:
    """The BMP388 of one Crazyflie (SPEC (4.5) with a random-walk bias).

    Args:
        params: the lab altitude, noise and drift.
        rng: the caller's seeded generator; the initial bias is drawn here (one normal), and every
            :meth:`sample` draws 3 normals (altitude noise, bias walk, temperature noise).
    """

    def __init__(self, params: BarometerParams, rng: np.random.Generator) -> None:
        if not isinstance(params, BarometerParams):
            raise ValueError(f"params must be BarometerParams, got {params!r}")
        self.params = params
        self._rng = _check_rng(rng)
        self._bias = float(self._rng.standard_normal()) * params.initial_bias_std_m

    @property
    def bias_m(self) -> float:
        """Current altitude bias [m]."""
        return self._bias

    def sample(self, altitude_m: float, dt: float) -> BaroReading:
        """One reading at true height ``altitude_m`` [m] above the lab floor (world z), then advance
        the bias walk by ``dt`` [s] (> 0)."""
        z_true = _finite("altitude_m", altitude_m)
        dt = _time_step(dt)
        p = self.params
        z = self._rng.standard_normal(3)
        asl = p.lab_altitude_asl_m + z_true + self._bias + p.noise_std_m * float(z[0])
        self._bias += p.bias_random_walk_m * math.sqrt(dt) * float(z[1])
        temperature = p.temperature_c + p.temperature_noise_std_c * float(z[2])
        return BaroReading(asl_m=asl, pressure_mbar=pressure_from_asl(asl), temperature_c=temperature)
