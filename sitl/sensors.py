"""Sensor models of the SITL: IMU, magnetometer, barometer and GPS, seeded.

The values live in the vehicle file's ``[sensors]`` table (``scenarios/quad_1200g.toml`` cites
their sources), read by :func:`mixers.vehicle.load_sensors` (the firmware's filters read the
same table); every key has a default. Noise is white Gaussian per sample, biases are drawn
once per vehicle at start (turn-on bias). One ``numpy.random.Generator`` per vehicle, seeded with
``(seed, vehicle_id)``, draws in a fixed order, so a run is reproducible sample for sample.

Frames: inputs are the plant's truth (world ENU, body FLU); outputs stay in W/B. The conversion
to MAVLink's NED/FRD is :mod:`comms.frames`' job (at the HIL encoder), nowhere here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mixers.vehicle import MAG_FIELD_W, SensorModel, load_sensors  # noqa: F401 (re-exported)


def pressure_hpa(alt_amsl_m: float) -> float:
    """ISA troposphere: static pressure at ``alt_amsl_m`` (hPa)."""
    # p = 1013.25 (1 - 2.25577e-5 h)^5.25588
    return 1013.25 * (1.0 - 2.25577e-5 * alt_amsl_m) ** 5.25588


@dataclass
class ImuSample:
    """One sensor sample of one vehicle in the paper's frames (body FLU, world ENU)."""

    f_B: np.ndarray       # specific force, m/s^2
    w_B: np.ndarray       # body rate, rad/s
    m_B: np.ndarray       # magnetic field, gauss
    pressure_hpa: float
    pressure_alt_m: float  # above home


@dataclass
class GpsSample:
    """A GPS fix in world ENU relative to home."""

    p_W: np.ndarray
    v_W: np.ndarray


class SensorSuite:
    """Noise and bias state of one vehicle's sensors (the only mutable part of the sensor model)."""

    def __init__(self, model: SensorModel, seed: int, vehicle_id: int, noise: bool,
                 home_alt_m: float) -> None:
        self.model = model
        self.noise = noise
        self.home_alt_m = home_alt_m
        self.rng = np.random.default_rng([seed, vehicle_id])
        if noise:
            self.accel_bias = self.rng.normal(0.0, model.accel_bias_std, 3)
            self.gyro_bias = self.rng.normal(0.0, model.gyro_bias_std, 3)
        else:
            self.accel_bias = np.zeros(3)
            self.gyro_bias = np.zeros(3)
        self.mag_W = np.array(MAG_FIELD_W)
        # one draw of the step's IMU noise: accelerometer (3), gyro (3), magnetometer (3),
        # barometer (1), in the order of their former separate draws; the generator's
        # ``normal(0, s)`` is ``0 + s * standard_normal()``, so ``s * z`` here is the same number
        # from the same stream (the sign of a zero aside: no zero is ever drawn)
        self._imu_std = np.array([model.accel_noise_std] * 3 + [model.gyro_noise_std] * 3
                                 + [model.mag_noise_std] * 3 + [model.baro_noise_std])
        # the GPS fix's: north/east position (2), altitude (1), velocity (3)
        self._gps_std = np.array([model.gps_pos_std] * 2 + [model.gps_alt_std]
                                 + [model.gps_vel_std] * 3)

    def imu(self, R_WB: np.ndarray, f_W: np.ndarray, w_B: np.ndarray, z_W: float) -> ImuSample:
        """Accelerometer, gyro, magnetometer and barometer from the truth at one instant."""
        R_BW = R_WB.T
        f_B = R_BW @ f_W
        m_B = R_BW @ self.mag_W
        alt = z_W
        if self.noise:
            nz = self._imu_std * self.rng.standard_normal(10)
            f_B = f_B + self.accel_bias + nz[0:3]
            w_B = w_B + self.gyro_bias + nz[3:6]
            m_B = m_B + nz[6:9]
            alt = alt + float(nz[9])
        else:
            w_B = w_B.copy()
        return ImuSample(f_B, w_B, m_B, pressure_hpa(self.home_alt_m + alt), alt)

    def gps(self, p_W: np.ndarray, v_W: np.ndarray) -> GpsSample:
        """A GPS fix from the true position and velocity."""
        if not self.noise:
            return GpsSample(p_W.copy(), v_W.copy())
        nz = self._gps_std * self.rng.standard_normal(6)   # one draw (see `_imu_std`)
        return GpsSample(p_W + nz[0:3], v_W + nz[3:6])


def eph_cm(model: SensorModel, noise: bool) -> int:
    """HIL_GPS ``eph`` (horizontal dilution x 100, here the 1-sigma error in cm, >= 1)."""
    return max(1, int(math.ceil(100.0 * model.gps_pos_std))) if noise else 1
