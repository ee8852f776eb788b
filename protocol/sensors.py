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

# The low-pass filters (register map 4.5, 4.6, 4.8). Gyro: DLPF_CFG -> (bandwidth Hz, internal
# sample rate Hz); SMPLRT_DIV divides the internal rate only for DLPF_CFG 1 to 6. Accelerometer:
# A_DLPFCFG -> bandwidth Hz (ACCEL_FCHOICE_B = 0), always sampled at 1 kHz.
GYRO_DLPF = {0: (250.0, 8000.0), 1: (184.0, 1000.0), 2: (92.0, 1000.0), 3: (41.0, 1000.0),
             4: (20.0, 1000.0), 5: (10.0, 1000.0), 6: (5.0, 1000.0), 7: (3600.0, 8000.0)}
ACCEL_DLPF = {0: 218.1, 1: 218.1, 2: 99.0, 3: 44.8, 4: 21.2, 5: 10.2, 6: 5.05, 7: 420.0}
# Their delays (register map 4.5 and 4.8, the tables' "Delay (ms)" columns): bandwidth Hz -> s, for
# every bandwidth above and for the filters the FCHOICE bits put in their place (gyro FCHOICE_B x1:
# 8800 Hz, 10: 3600 Hz; ACCEL_FCHOICE_B = 1: 1046 Hz). 3600 Hz is DLPF_CFG 7's 0.17 ms; FCHOICE_B 10's
# is 0.11 ms, but the chip's configuration tells a source only the bandwidth.
GYRO_DLPF_DELAY_S = {8800.0: 0.064e-3, 3600.0: 0.17e-3, 250.0: 0.97e-3, 184.0: 2.9e-3, 92.0: 3.9e-3,
                     41.0: 5.9e-3, 20.0: 9.9e-3, 10.0: 17.85e-3, 5.0: 33.48e-3}
ACCEL_DLPF_DELAY_S = {1046.0: 0.503e-3, 420.0: 1.38e-3, 218.1: 1.88e-3, 99.0: 2.88e-3, 44.8: 4.88e-3,
                      21.2: 8.87e-3, 10.2: 16.83e-3, 5.05: 32.48e-3}
# IMU_DLPF_HZ -> (DLPF_CFG, A_DLPFCFG): the gyro filter of that bandwidth, the nearest accelerometer one
DLPF_CONFIG = {184: (1, 1), 92: (2, 2), 41: (3, 3), 20: (4, 4), 10: (5, 5), 5: (6, 6)}

# How the chips sit on the board: body axis i (FRD: x forward, y right, z down, the board lying
# component side up) is sign * chip axis k, as (k, sign) per body axis. The MPU-9250's accelerometer
# and gyro axes (x, y in the package plane, z out of its top) turned 180 degrees about x; the
# AK8963 inside the package has its own axes (PS-MPU-9250A-01 section 9.1): its x is the MPU's y,
# its y the MPU's x, its z the MPU's -z.
IMU_AXES = ((0, 1), (1, -1), (2, -1))
MAG_AXES = ((1, 1), (0, -1), (2, 1))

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
    """Integer counts -> SI value in float32, as the firmware computes it for HIGHRES_IMU: counts
    times the scale, both float32, in single precision (the SAMD21 has no FPU, and a software
    double multiply costs its Cortex-M0+ about 480 cycles, a float one a quarter of that)."""
    return np.asarray(counts, dtype=np.float32) * np.float32(scale)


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


def chip_to_body(values, axes) -> np.ndarray:
    """Chip-axis vectors (..., 3) -> body FRD, with IMU_AXES or MAG_AXES."""
    v = np.asarray(values, dtype=np.float64)
    return np.stack([sign * v[..., k] for k, sign in axes], axis=-1)


def body_to_chip(values, axes) -> np.ndarray:
    """Body FRD vectors (..., 3) -> the chip's own axes (the inverse of chip_to_body)."""
    v = np.asarray(values, dtype=np.float64)
    out = np.empty_like(v)
    for i, (k, sign) in enumerate(axes):
        out[..., k] = sign * v[..., i]
    return out


# --- what a sensor can report ----------------------------------------------------------------

FULL_SCALE_MARGIN = 1.05  # a reading beyond its full scale times this is no reading (saturation: 1.0)


def full_scale(params: dict | None, seen: dict | None = None) -> dict:
    """The largest magnitude each sensor can report, in SI (``gyro`` rad/s, ``accel`` m/s^2, ``mag_ut``
    uT): the ranges the recording's parameters (IMU_GYRO_FSR, IMU_ACCEL_FSR) set, the widest of
    every value they had (``seen``: a range changed during the recording, by anyone), else the
    widest this chip has (a recording that does not say, an imported one). A reading is impossible
    beyond FULL_SCALE_MARGIN times these."""
    params, seen = params or {}, seen or {}

    def fsr(name, table):
        values = [v for v in (params.get(name), *seen.get(name, ())) if v in table]
        return max(values) if values else max(table)

    return {"gyro": math.radians(fsr("IMU_GYRO_FSR", GYRO_LSB_PER_DPS)),
            "accel": fsr("IMU_ACCEL_FSR", ACCEL_LSB_PER_G) * STANDARD_GRAVITY,
            "mag_ut": MAG_MAX_COUNT[16] * MAG_UT_PER_LSB[16]}
