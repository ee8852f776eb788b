"""Samples no sensor could have given, flagged per sample before any analysis uses a recording.

Every analysis program loads its recordings through ``screened`` (``host.ahrs.site.load_recording``):

- a gyro or accelerometer reading that is not finite, or beyond the full scale the recording's
  parameters set (``protocol.sensors.full_scale``): the sample is left out;
- a device time that is not after every earlier sample's (a second log joined on with ``cat``, a
  board that rebooted, a repeated sample), or a lone leap ahead that the next sample comes back
  from (a corrupted time): the sample is left out;
- a fresh magnetometer reading that is not finite or beyond its range: the sample stays, its
  magnetometer is marked not fresh.

A sample left out is out of the filters and out of the error scores alike; ``Screen.line`` says in
one line how many of each were found.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from protocol.jit import njit

from protocol.recording import DEVICE_BACK_TOLERANCE_US, MAG_FIELDS, MAG_UNITS, Recording
from protocol.sensors import FULL_SCALE_MARGIN, GAUSS_PER_UT, STANDARD_GRAVITY, full_scale

# per-sample flags
GYRO_BAD = 1  # not finite, or beyond the gyro's full scale
ACCEL_BAD = 2  # not finite, or beyond the accelerometer's full scale
TIME_BAD = 4  # a device time not after the earlier samples', or a lone leap ahead
MAG_BAD = 8  # a fresh magnetometer reading not finite or beyond its range (the sample is kept)
LEFT_OUT = GYRO_BAD | ACCEL_BAD | TIME_BAD


@dataclass(frozen=True)
class Screen:
    """flags (N,) uint8 per sample of the recording as loaded; limits: the full scales used (SI)."""

    flags: np.ndarray
    limits: dict

    @property
    def left_out(self) -> np.ndarray:
        return (self.flags & LEFT_OUT) != 0

    def counts(self) -> dict:
        return {"left_out": int(self.left_out.sum()), "gyro": int(np.count_nonzero(self.flags & GYRO_BAD)),
                "accel": int(np.count_nonzero(self.flags & ACCEL_BAD)),
                "time": int(np.count_nonzero(self.flags & TIME_BAD)),
                "mag": int(np.count_nonzero(self.flags & MAG_BAD))}

    def line(self) -> str | None:
        """One line naming what was found, or None for a clean recording."""
        c = self.counts()
        parts = []
        if c["gyro"]:
            parts.append(f"{c['gyro']:,} with a gyro reading not finite or beyond its "
                         f"{np.degrees(self.limits['gyro']):.0f} deg/s full scale")
        if c["accel"]:
            parts.append(f"{c['accel']:,} with an accelerometer reading not finite or beyond its "
                         f"{self.limits['accel'] / STANDARD_GRAVITY:.0f} g full scale")
        if c["time"]:
            parts.append(f"{c['time']:,} whose device time does not follow the samples before "
                         "(logs joined end to end, a board reboot, or a corrupted time)")
        if not parts and not c["mag"]:
            return None
        text = ""
        if parts:
            text = (f"{c['left_out']:,} of {self.flags.size:,} samples left out of the filter and the "
                    f"error: {'; '.join(parts)}")
        if c["mag"]:
            text += ("; " if text else "") + (f"{c['mag']:,} magnetometer readings not finite or beyond "
                                              "its range left unused")
        return text


@njit(cache=True, nogil=True)
def _time_flags(t):
    """Samples whose time is no sample's: lone leaps ahead (more than DEVICE_BACK_TOLERANCE_US
    past the sample before, and the next one comes back), then every one not after all earlier
    kept times. One pass, no copies of t."""
    n = t.size
    out = np.zeros(n, np.bool_)
    latest = np.iinfo(np.int64).min  # the latest time of the samples before that are not leaps
    for i in range(n):
        leap = 0 < i < n - 1 and t[i] - t[i - 1] > DEVICE_BACK_TOLERANCE_US and t[i + 1] - t[i] < 0
        out[i] = leap or t[i] <= latest
        if not leap:
            latest = max(latest, t[i])
    return out


@njit(cache=True, nogil=True)
def _within(v, i, limit, scale):
    """Every axis of v[i] finite and its size (times scale, in float64) within limit."""
    return abs(v[i, 0]) * scale <= limit and abs(v[i, 1]) * scale <= limit and abs(v[i, 2]) * scale <= limit


@njit(cache=True, nogil=True)
def _range_flags(gyro, accel, mag, fields, gyro_limit, accel_limit, mag_limit, mag_scale, flags):
    """GYRO_BAD, ACCEL_BAD and MAG_BAD (a fresh field's) into flags, one pass over the samples
    (float32 or float64; compared in float64)."""
    for i in range(flags.size):
        if not _within(gyro, i, gyro_limit, 1.0):
            flags[i] |= GYRO_BAD
        if not _within(accel, i, accel_limit, 1.0):
            flags[i] |= ACCEL_BAD
        if (fields[i] & MAG_FIELDS) == MAG_FIELDS and not _within(mag, i, mag_limit, mag_scale):
            flags[i] |= MAG_BAD


def screen(rec: Recording) -> Screen:
    """The flags of rec's samples against the full scales of its parameters (``rec.meta['params']``)."""
    limits = full_scale(rec.meta.get("params"), rec.meta.get("params_seen"))
    m = FULL_SCALE_MARGIN
    flags = np.zeros(len(rec), np.uint8)
    _range_flags(rec.gyro, rec.accel, rec.mag, rec.fields_updated, limits["gyro"] * m, limits["accel"] * m,
                 limits["mag_ut"] * m, MAG_UNITS[rec.mag_unit] / GAUSS_PER_UT, flags)
    flags[_time_flags(rec.time_usec)] |= TIME_BAD
    return Screen(flags, limits)


def screened(rec: Recording) -> tuple[Recording, Screen]:
    """rec without the samples ``screen`` leaves out (the same object when there are none), and its
    screen; a magnetometer reading flagged is marked not fresh. ``meta['screen']`` holds the counts."""
    s = screen(rec)
    if not s.flags.any():
        return rec, s
    out = rec[~s.left_out]
    mag_bad = (s.flags[~s.left_out] & MAG_BAD) != 0
    if mag_bad.any():
        out.fields_updated = out.fields_updated.copy()
        out.fields_updated[mag_bad] &= ~np.uint16(MAG_FIELDS)
    out.meta["screen"] = s.counts()
    return out, s
