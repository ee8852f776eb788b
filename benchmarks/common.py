"""Helpers shared by the benchmark scripts: timing (medians of repeats) and synthetic recordings."""

import time

import numpy as np

from protocol import Recording
from protocol.recording import GYRO_FIELDS, ACCEL_FIELDS, TEMP_FIELD, MAG_FIELDS


def median_time(fn, repeat=3):
    """Median wall time of fn() over repeat calls, and the last result."""
    times, result = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), result


def stationary_recording(hours=7.0, rate_hz=100.0, seed=0):
    """A stationary board at room temperature: white noise around gravity and the Earth field,
    magnetometer fresh every sample (100 Hz), as the 7-hour log of the thesis."""
    n = int(round(hours * 3600 * rate_hz))
    rng = np.random.default_rng(seed)
    t = np.round(np.arange(n) * (1e6 / rate_hz)).astype(np.int64) + 1_000_000
    return Recording(
        time_usec=t,
        gyro=rng.normal(0, 0.005, (n, 3)).astype(np.float32),
        accel=(rng.normal(0, 0.02, (n, 3)) + [0.0, 0.0, -9.80665]).astype(np.float32),
        mag=(rng.normal(0, 0.004, (n, 3)) + [0.18, 0.0, 0.45]).astype(np.float32),
        temperature=(25 + rng.normal(0, 0.05, n)).astype(np.float32),
        fields_updated=np.full(n, GYRO_FIELDS | ACCEL_FIELDS | MAG_FIELDS | TEMP_FIELD, np.uint16),
        meta={"params": {"IMU_ODR_HZ": rate_hz}},
    )
