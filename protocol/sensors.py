"""MPU-9250 and AK8963 scale tables and the conversions between raw counts and SI units.

Sources: InvenSense "MPU-9250 Product Specification" PS-MPU-9250A-01 rev 1.1, table 1 (gyroscope
sensitivity scale factor), table 2 (accelerometer sensitivity), section 3.3 (magnetometer
sensitivity 0.6 uT/LSB at 14 bit, 0.15 uT/LSB at 16 bit, full scale +-4800 uT) and section 3.4.2 /
register map 4.23 (temperature: 333.87 LSB/degC, 21 degC at 0 LSB).

HIGHRES_IMU carries SI floats. The firmware converts counts with the tables below, so the host can
recover the exact integer counts (``*_counts``), and the emulator quantises and saturates the same
way. The magnetometer unit on the wire (HIGHRES_IMU) is gauss; 1 uT = 0.01 gauss.
"""

from __future__ import annotations

import math

import numpy as np

STANDARD_GRAVITY = 9.80665  # m/s^2, the constant the firmware uses for g

# Gyroscope: full-scale range (deg/s) -> LSB per deg/s (datasheet table 1, FS_SEL 0..3)
GYRO_LSB_PER_DPS = {250: 131.0, 500: 65.5, 1000: 32.8, 2000: 16.4}
# Accelerometer: full-scale range (g) -> LSB per g (datasheet table 2, AFS_SEL 0..3)
ACCEL_LSB_PER_G = {2: 16384.0, 4: 8192.0, 8: 4096.0, 16: 2048.0}
# Magnetometer (AK8963): output resolution (bits) -> uT per LSB, and the largest count it reports
MAG_UT_PER_LSB = {14: 0.6, 16: 0.15}
MAG_MAX_COUNT = {14: 8190, 16: 32760}
# Temperature sensor
TEMP_LSB_PER_DEGC = 333.87
TEMP_OFFSET_DEGC = 21.0

INT16_MIN = -32768
INT16_MAX = 32767

GAUSS_PER_UT = 0.01


def gyro_scale(fsr_dps: int) -> float:
    """rad/s per LSB at a gyro full scale in deg/s."""
    return math.radians(1.0 / GYRO_LSB_PER_DPS[int(fsr_dps)])


def accel_scale(fsr_g: int) -> float:
    """m/s^2 per LSB at an accelerometer full scale in g."""
    return STANDARD_GRAVITY / ACCEL_LSB_PER_G[int(fsr_g)]


def mag_scale(bits: int) -> float:
    """gauss per LSB at an AK8963 resolution of 14 or 16 bits."""
    return MAG_UT_PER_LSB[int(bits)] * GAUSS_PER_UT


def temp_scale() -> float:
    """degC per LSB of the MPU-9250 temperature sensor."""
    return 1.0 / TEMP_LSB_PER_DEGC


def quantise(value, scale: float, lo: int = INT16_MIN, hi: int = INT16_MAX) -> np.ndarray:
    """SI value -> saturated integer counts (round to nearest), as the ADC would report."""
    return np.clip(np.rint(np.asarray(value, dtype=np.float64) / scale), lo, hi).astype(np.int32)


def counts_to_si(counts, scale: float) -> np.ndarray:
    """Integer counts -> SI value, rounded to float32 as it travels in HIGHRES_IMU."""
    return (np.asarray(counts, dtype=np.float64) * scale).astype(np.float32)


def gyro_counts(rate_rad_s, fsr_dps: int) -> np.ndarray:
    """Recover raw gyro counts from HIGHRES_IMU rad/s."""
    return quantise(rate_rad_s, gyro_scale(fsr_dps))


def accel_counts(accel_m_s2, fsr_g: int) -> np.ndarray:
    """Recover raw accelerometer counts from HIGHRES_IMU m/s^2."""
    return quantise(accel_m_s2, accel_scale(fsr_g))


def mag_counts(field_gauss, bits: int = 16) -> np.ndarray:
    """Recover raw AK8963 counts from HIGHRES_IMU gauss (saturating at the sensor's limit)."""
    limit = MAG_MAX_COUNT[int(bits)]
    return quantise(field_gauss, mag_scale(bits), -limit, limit)
