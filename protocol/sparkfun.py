"""What SparkFun's stock firmware for the Razor M0 prints: the format boards arrive with.

Facts from the firmware's source (sparkfun/9DOF_Razor_IMU, Firmware/_9DoF_Razor_M0_Firmware, and
the SparkFun_MPU-9250-DMP library it bundles): one line per sample, on SerialUSB and into its
SD card's log alike, the enabled columns in the order time (millis(), ms, when the sample was
read), accelerometer (g), gyro (deg/s), magnetometer (uT, the AK8963's sensitivity adjustment
applied), quaternion, Euler angles (pitch, roll, yaw, deg), heading (deg); values joined by
", ", the line ended by CR LF. Calculated units are printed with two decimals (Arduino's
String(float)), the quaternion with four; in raw mode (the 'c' toggle) the sensors print
integer counts. By default time, accelerometer, gyro and magnetometer are on, at 100 Hz. The
accelerometer and gyro are in the MPU-9250's own axes and the magnetometer in the AK8963's (no
remapping), so their body axes are ``protocol.sensors.IMU_AXES`` and ``MAG_AXES``, as for the
project's firmware. Every command is one character, and each one is saved to flash at once:
a host must never send such a board anything.
"""

from __future__ import annotations

import math

# column -> (number of values, decimals printed in calculated units)
COLUMNS = {"t": (1, 0), "a": (3, 2), "g": (3, 2), "m": (3, 2), "q": (4, 4), "e": (3, 2), "h": (1, 2)}
ORDER = "tagmqeh"
DEFAULT = "tagm"
SEPARATOR = ", "
EOL = "\r\n"
RESOLUTION = {"time_ms": 1.0, "accel_g": 0.01, "gyro_dps": 0.01, "mag_ut": 0.01}
# the one-character commands, for the emulation (config.h of the firmware)
TOGGLES = {"t": "t", "a": "a", "g": "g", "m": "m", "q": "q", "e": "e", "h": "h"}
RATES_HZ = (1, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100)  # 'r' cycles through them
ACCEL_FSR_G = (2, 4, 8, 16)  # 'A'
GYRO_FSR_DPS = (250, 500, 1000, 2000)  # 'G'


def fields(columns: str) -> int:
    """How many values a line with these columns has."""
    return sum(COLUMNS[c][0] for c in columns)


def layouts(n_fields: int) -> list[str]:
    """The column sets (time on, in the firmware's order) whose lines have n_fields values."""
    out = []
    optional = ORDER[1:]
    for mask in range(1 << len(optional)):
        columns = "t" + "".join(c for k, c in enumerate(optional) if mask >> k & 1)
        if fields(columns) == n_fields:
            out.append(columns)
    return out


def format_line(columns: str, values: dict) -> str:
    """One line as the firmware prints it: values[column] is a number or a sequence of them."""
    parts = []
    for c in ORDER:
        if c not in columns:
            continue
        v = values[c]
        items = [v] if c in "th" else list(v)
        decimals = COLUMNS[c][1]
        parts += [str(int(x)) if c == "t" else f"{x:.{decimals}f}" for x in items]
    return SEPARATOR.join(parts) + EOL


def parse_line(line: str) -> list[float] | None:
    """The values of a data line, or None for anything else (a command's reply, noise)."""
    parts = line.strip().split(",")
    if len(parts) < 2:
        return None
    try:
        values = [float(p) for p in parts]
    except ValueError:
        return None
    if not all(math.isfinite(v) for v in values) or values[0] < 0 or values[0] != int(values[0]):
        return None
    return values


NAMES = {"t": "time", "a": "accelerometer", "g": "gyro", "m": "magnetometer", "q": "quaternion",
         "e": "Euler angles", "h": "heading"}


def heard_layouts(data: bytes, lines_needed: int = 2) -> list[str]:
    """The column sets that what a port sent could be this firmware's output with: whole lines of
    numbers, ", " apart, of one length that some column set gives ([] if it is not that output)."""
    text = data.decode("ascii", errors="replace")
    complete = text.split("\n")[1:-1]  # the first may have started mid-line, the last is not done
    counts = [len(v) for v in map(parse_line, complete) if v is not None]
    if len(counts) < lines_needed or len(set(counts[-lines_needed:])) != 1:
        return []
    return layouts(counts[-1])


def describe(layout_options: list[str]) -> str:
    """The columns of heard_layouts in words ("time, accelerometer, gyro, magnetometer")."""
    return " or ".join(", ".join(NAMES[c] for c in columns) for columns in layout_options)
