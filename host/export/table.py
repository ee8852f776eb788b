"""A recording as a CSV table for spreadsheets and pandas (``razor-export --csv``): one row a
sample, SI units and the toolkit's frames (body FRD, world NED) in the column names, the host's
UTC from the recording's clock fit, the truth and a filter's estimate when there are."""

from __future__ import annotations

import numpy as np

from host.ahrs.quaternion import to_euler
from host import ros
from protocol.files import replacing
from protocol.recording import DEVICE_BACK_TOLERANCE_US, MAG_UNITS, Recording

CHUNK = 1 << 16  # rows formatted at a time


def columns(rec: Recording, estimate=None) -> tuple[list[str], list[np.ndarray], list[str]]:
    """(names, columns, formats) of the table: device and host time, gyro, accelerometer,
    magnetometer (tesla), temperature, fresh-field bits, the truth's quaternion (body -> NED) and
    the estimate's quaternion, angles and gyro bias (a ``host.ahrs.estimate.Estimate``)."""
    fit = ros.fit_clock(rec.time_usec, rec.host_usec, DEVICE_BACK_TOLERANCE_US)
    names = ["time_usec", "host_utc_ns"]
    cols = [rec.time_usec, fit.stamps_ns(rec.time_usec)]
    fmts = ["%d", "%d"]
    for what, unit, values, scale in (("gyro", "rad_s", rec.gyro, 1.0), ("accel", "m_s2", rec.accel, 1.0),
                                      ("mag", "t", rec.mag, MAG_UNITS[rec.mag_unit] / ros.GAUSS_PER_TESLA)):
        names += [f"{what}_frd_{axis}_{unit}" for axis in "xyz"]
        cols += [np.asarray(values[:, i], np.float64) * scale for i in range(3)]
        fmts += ["%.9g"] * 3
    names += ["temperature_degc", "fields_updated"]
    cols += [rec.temperature, rec.fields_updated]
    fmts += ["%.9g", "%d"]
    if rec.truth_q is not None:
        names += [f"truth_q{c}_ned" for c in "wxyz"]
        cols += list(rec.truth_q.T)
        fmts += ["%.9g"] * 4
    if estimate is not None:
        euler = to_euler(estimate.q)
        names += [f"est_q{c}_ned" for c in "wxyz"] + ["est_roll_rad", "est_pitch_rad", "est_heading_rad"]
        names += [f"est_gyro_bias_frd_{axis}_rad_s" for axis in "xyz"]
        cols += list(estimate.q.T) + list(euler.T) + list(estimate.bias.T)
        fmts += ["%.9g"] * 10
    return names, cols, fmts


def write_csv(rec: Recording, path: str, estimate=None) -> int:
    """The table to path (written aside, then renamed); the rows written."""
    names, cols, fmts = columns(rec, estimate)
    with replacing(path, "w") as f:
        f.write(",".join(names) + "\n")
        dtype = np.dtype([(name, np.int64 if fm == "%d" else np.float64) for name, fm in zip(names, fmts)])
        for lo in range(0, len(rec), CHUNK):
            block = np.empty(min(CHUNK, len(rec) - lo), dtype)
            for name, c in zip(names, cols):
                block[name] = c[lo:lo + CHUNK]
            np.savetxt(f, block, delimiter=",", fmt=fmts)
    return len(rec)
