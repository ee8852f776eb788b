"""Recordings from a board still on SparkFun's stock firmware: a saved serial capture, or the log
its SD card keeps (LOG0.TXT ...), made into a toolkit recording (``razor-import sparkfun``).

The lines are parsed as ``protocol.sparkfun`` describes them. The recording keeps the data, in the
toolkit's conventions: the accelerometer and gyro from the MPU-9250's axes and the magnetometer
from the AK8963's into body FRD (``protocol.sensors``), in SI units (g times standard gravity,
deg/s in rad/s) with the magnetometer in uT (``mag_unit``); time from the firmware's milliseconds
(its 32-bit millis() unwrapped), so samples sit on a 1 ms grid with the jitter of when they were
read. What the text cost is in the manifest's ``provenance``: the two decimals (0.01 g, 0.01 deg/s,
0.01 uT, against the MPU-9250's 0.00006 g and 0.06 deg/s at its default ranges), no temperature,
and every line skipped, by cause.
"""

from __future__ import annotations

import math
import os

import numpy as np

from protocol import RazorError, Recording, sensors, sparkfun
from protocol.recording import ACCEL_FIELDS, GYRO_FIELDS, MAG_FIELDS

MILLIS_WRAP = 2**32
MAX_STEP_MS = 10_000  # ten periods of the firmware's slowest rate (1 Hz): a longer step is a gap or a jump
PROVENANCE = ("SparkFun 9DoF Razor IMU M0 stock firmware (sparkfun/9DOF_Razor_IMU, "
              "Firmware/_9DoF_Razor_M0_Firmware): ASCII lines of comma-separated values")


class StockError(RazorError):
    """A file that is not the stock firmware's output (or lacks what a recording needs)."""


def _expected(path: str, found: str) -> StockError:
    return StockError(f"{path}: not SparkFun stock firmware output: expected lines like "
                      f"'10250, 0.01, -0.02, 1.00, 0.12, -0.06, 0.00, -18.30, 27.45, -40.05' (time in ms, "
                      f"then accelerometer g, gyro deg/s, magnetometer uT), found {found!r}")


def _limits() -> dict:
    """What each column can hold, in the units printed (g, deg/s, uT): the sensors' widest full
    scales (the log does not say which was set)."""
    fs = sensors.full_scale(None)
    m = sensors.FULL_SCALE_MARGIN
    return {"a": fs["accel"] / sensors.STANDARD_GRAVITY * m, "g": math.degrees(fs["gyro"]) * m,
            "m": fs["mag_ut"] * m}


def _continued(kept: list, k: int) -> bool:
    """Whether the line after kept[k] follows its time (a gap in the log), rather than coming back
    to the times before it (kept[k]'s time is corrupt)."""
    if k + 1 >= len(kept):
        return False
    step = kept[k + 1][0] - kept[k][0]
    return 0 <= step <= MAX_STEP_MS


def read_log(path: str, columns: str | None = None) -> tuple[Recording, dict]:
    """The log as a Recording, and the manifest's extra keys (provenance with the line counts)."""
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as exc:
        raise StockError(f"cannot read {path}: {exc.strerror or exc}") from None
    if b"\0" in raw[:4096]:
        raise _expected(path, raw[:40].decode("latin-1"))
    lines = raw.decode("ascii", errors="replace").splitlines()
    data = [(line, v) for line, v in ((line, sparkfun.parse_line(line)) for line in lines) if v is not None]
    if not data:
        first = next((line for line in lines if line.strip()), "")
        raise _expected(path, first[:60])
    lengths, counts = np.unique([len(v) for _, v in data], return_counts=True)
    n = int(lengths[np.argmax(counts)])
    if columns is None and not sparkfun.layouts(n):  # numbers, but no line the firmware prints
        raise _expected(path, next(line for line, v in data if len(v) == n)[:60])
    if sum("." not in line for line, _ in data) > len(data) / 2:
        raise StockError(f"{path}: the lines are raw counts (the firmware's 'c' toggle): turn calculated "
                         "units back on and record again")
    if columns is None:
        candidates = sparkfun.layouts(n)
        if len(candidates) > 1:  # the default, or the one set with every sensor in it
            sensors_on = [c for c in candidates if set("agm") <= set(c)]
            candidates = [sparkfun.DEFAULT] if sparkfun.DEFAULT in candidates else sensors_on
        if len(candidates) != 1:
            raise StockError(f"{path}: {n} values a line fit "
                             f"{' or '.join(candidates) if candidates else 'no column set'} "
                             "of the stock firmware's (t time, a accel, g gyro, m mag, q quaternion, "
                             "e Euler, h heading): say which with --columns")
        columns = candidates[0]
    else:
        unknown = set(columns) - set(sparkfun.ORDER)
        if unknown or columns[:1] != "t":
            raise StockError(f"--columns {columns}: the letters of {sparkfun.ORDER}, starting with t (time)")
        columns = "".join(c for c in sparkfun.ORDER if c in columns)
    if not {"a", "g"} <= set(columns):
        raise StockError(f"{path}: the columns {columns} lack the accelerometer or the gyro")
    n = sparkfun.fields(columns)
    offsets = {}
    k = 0
    for c in sparkfun.ORDER:
        if c in columns:
            offsets[c] = k
            k += sparkfun.COLUMNS[c][0]
    counts = {"lines": len(lines), "samples": 0, "not_data": len(lines) - len(data),
              "wrong_field_count": 0, "raw_counts": 0, "out_of_range": 0, "time_impossible": 0,
              "time_jump": 0, "time_backwards": 0, "time_repeated": 0}
    limits = _limits()
    kept = []
    for line, values in data:
        if len(values) != n:
            counts["wrong_field_count"] += 1
        elif "." not in line:
            counts["raw_counts"] += 1  # the 'c' toggle: integer counts, not units
        elif values[0] >= MILLIS_WRAP:
            counts["time_impossible"] += 1  # millis() is 32 bits
        elif any(abs(v) > limits[c] for c in "agm" if c in offsets
                 for v in values[offsets[c]:offsets[c] + 3]):
            counts["out_of_range"] += 1  # beyond what the sensor can report: a corrupted line
        else:
            kept.append(values)
    rows = []
    wraps, previous = 0, None
    for k, values in enumerate(kept):
        t_ms = int(values[0])
        if previous is not None and t_ms < previous:
            if t_ms + MILLIS_WRAP - previous <= MAX_STEP_MS:
                wraps += 1  # millis() wrapped (every 49.7 days)
            else:
                counts["time_backwards"] += 1
                continue
        elif previous is not None and t_ms - previous > MAX_STEP_MS and not _continued(kept, k):
            counts["time_jump"] += 1  # a lone time far ahead, which the next line does not follow
            continue
        t = t_ms + wraps * MILLIS_WRAP
        if rows and t == rows[-1][0]:
            counts["time_repeated"] += 1
            continue
        previous = t_ms
        rows.append((t, values))
    if len(rows) < 2:
        raise StockError(f"{path}: {len(rows)} usable samples (of {len(lines)} lines)")
    counts["samples"] = len(rows)
    t_ms = np.array([t for t, _ in rows], dtype=np.int64)
    table = np.array([v for _, v in rows])

    def triad(c):
        return table[:, offsets[c]:offsets[c] + 3]

    gyro = sensors.chip_to_body(np.radians(triad("g")), sensors.IMU_AXES)
    accel = sensors.chip_to_body(triad("a") * sensors.STANDARD_GRAVITY, sensors.IMU_AXES)
    fields = np.full(len(rows), ACCEL_FIELDS | GYRO_FIELDS, np.uint16)
    if "m" in columns:
        mag = sensors.chip_to_body(triad("m"), sensors.MAG_AXES)
        fields |= MAG_FIELDS
    else:
        mag = np.zeros((len(rows), 3))
    period_ms = float(np.median(np.diff(t_ms)))
    rate = 1000.0 / period_ms if period_ms > 0 else math.nan
    rec = Recording(time_usec=t_ms * 1000, gyro=gyro, accel=accel, mag=mag,
                    temperature=np.full(len(rows), np.nan), fields_updated=fields, mag_unit="uT",
                    meta={"params": {}})
    extra = {"provenance": {
        "dataset": "SparkFun stock firmware", "source": os.path.abspath(path), "firmware": PROVENANCE,
        "columns": columns, "lines": counts, "time_wraps_undone": wraps, "rate_hz": rate,
        "resolution": dict(sparkfun.RESOLUTION),
        "resolution_note": "two decimals in the text: 0.01 g, 0.01 deg/s, 0.01 uT; times in whole ms",
        "axes": "accelerometer and gyro from the MPU-9250's axes, magnetometer from the AK8963's, "
                "into body FRD (protocol.sensors.IMU_AXES, MAG_AXES)",
        "temperature": "not in the stock firmware's output"}}
    return rec, extra
