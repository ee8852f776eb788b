"""A board still on SparkFun's stock firmware (emulated: razor-emu --firmware stock): razor-log
says in one line what it found and how to flash ours, and never sends it a character; what it
prints, saved, becomes a recording with razor-import sparkfun."""

import json
import math
import time

import numpy as np
import pytest
import serial

from devicekit import run_log
from helpers import script
from protocol import Recording, sensors

import subprocess

pytestmark = pytest.mark.device


def test_razor_log_recognises_a_stock_board_and_sends_it_nothing(device_factory, tmp_path):
    dev = device_factory(firmware="stock", needs_emulator=True)
    result = run_log(["--port", dev.port, "--seconds", "10", "--out", str(tmp_path / "r")], timeout=60)
    stats = dev.stop()
    assert result.returncode == 2
    errors = [l for l in result.stderr.splitlines() if "error:" in l]
    assert len(errors) == 1 and "Traceback" not in result.stderr
    assert "runs SparkFun's stock firmware" in errors[0] and "flash the project's firmware" in errors[0]
    assert "razor-import sparkfun" in errors[0]  # told from its lines: a board that says nothing
    # for the 3 s a HEARTBEAT is waited for is "no HEARTBEAT", not this
    assert stats["firmware"]["chars_received"] == 0 and stats["firmware"]["commands"] == 0


def test_a_stock_board_with_every_column_on_is_recognised_too(device_factory, tmp_path):
    """Its longest lines (every column: about 190 characters) are still told apart in time."""
    dev = device_factory(firmware="stock", needs_emulator=True)
    port = serial.serial_for_url(dev.port, timeout=0.1)
    port.write(b"qeh")  # quaternion, Euler angles and heading on, as a user may have left them
    port.flush()
    time.sleep(0.3)
    port.close()
    result = run_log(["--port", dev.port, "--seconds", "10", "--out", str(tmp_path / "r")], timeout=60)
    stats = dev.stop()
    assert result.returncode == 2
    errors = [l for l in result.stderr.splitlines() if "error:" in l]
    assert len(errors) == 1 and "runs SparkFun's stock firmware" in errors[0], result.stderr
    assert "quaternion, Euler angles, heading" in errors[0]
    assert stats["firmware"]["chars_received"] == 3  # ours; razor-log sent nothing


def test_a_saved_stock_capture_becomes_a_recording(device_factory, tmp_path):
    dev = device_factory(firmware="stock", needs_emulator=True)
    port = serial.serial_for_url(dev.port, timeout=0.1)
    data = b""
    end = time.time() + 3.0
    while time.time() < end:
        data += port.read(4096)
    port.close()
    stats = dev.stop()
    assert stats["firmware"]["chars_received"] == 0
    lines = data.split(b"\r\n")[1:-1]  # whole lines, as a terminal program would save them
    junk = [b"IMU rate set to 10 Hz", b"1234, 0.01, 0.02", b"garbage \xff\xfe"]
    log = tmp_path / "LOG0.TXT"
    log.write_bytes(b"\r\n".join(lines[:50] + junk + lines[50:]) + b"\r\n")
    out = tmp_path / "stock.tlog"
    result = subprocess.run(script("razor-import") + ["sparkfun", str(log), "--out", str(out)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "3 of" in result.stdout and "lines skipped" in result.stdout
    rec = Recording.from_tlog(out)
    assert len(rec) == len(lines) > 200
    assert abs(np.median(np.diff(rec.time_usec)) - 10_000) <= 1000  # 100 Hz, whole milliseconds
    # level at rest: body z reads about -g; the gyro's bias (0.5, -0.3, 0.2 deg/s in body axes)
    np.testing.assert_allclose(np.median(rec.accel, axis=0), [0, 0, -sensors.STANDARD_GRAVITY], atol=0.3)
    np.testing.assert_allclose(np.degrees(np.median(rec.gyro, axis=0)), [0.5, -0.3, 0.2], atol=0.05)
    field = np.linalg.norm(np.median(rec.mag, axis=0))  # gauss, as the tlog carries it
    assert 0.4 < field < 0.9  # the Earth's 0.5 G and the simulated board's hard iron
    manifest = json.loads(out.with_suffix(".json").read_text())
    p = manifest["provenance"]
    assert p["dataset"] == "SparkFun stock firmware" and p["columns"] == "tagm"
    assert p["lines"]["wrong_field_count"] == 1 and p["lines"]["not_data"] == 2
    assert p["resolution"]["accel_g"] == 0.01 and "temperature" in p


def _log(tmp_path, lines, name="LOG1.TXT"):
    path = tmp_path / name
    path.write_text("".join(l + "\r\n" for l in lines))
    return path


def test_millisecond_times_are_unwrapped(tmp_path):
    from host.datasets import sparkfun

    start = 2**32 - 30  # millis() wraps after 49.7 days
    lines = [f"{(start + 10 * k) % 2**32}, 0.00, 0.00, 1.00, 0.10, 0.00, 0.00, 20.00, 5.00, -40.00"
             for k in range(10)]
    rec, extra = sparkfun.read_log(str(_log(tmp_path, lines)))
    assert extra["provenance"]["time_wraps_undone"] == 1
    assert (np.diff(rec.time_usec) == 10_000).all()
    np.testing.assert_allclose(rec.gyro[0], [math.radians(0.1), 0, 0])
    np.testing.assert_allclose(rec.mag[0], [5.0, -20.0, -40.0])  # AK8963 axes into body FRD, uT


def test_bad_input_gets_one_line_naming_what_was_expected(tmp_path):
    def run(*argv):
        return subprocess.run(script("razor-import") + ["sparkfun", *map(str, argv)],
                              capture_output=True, text=True, timeout=60)

    notes = _log(tmp_path, ["Dear diary,", "today the IMU was calm."], "notes.txt")
    result = run(notes, "--out", tmp_path / "x.tlog")
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1
    assert "not SparkFun stock firmware output: expected lines like" in result.stderr
    odd = _log(tmp_path, ["100, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0"] * 5, "odd.txt")  # 8 values: tagq? no
    result = run(odd, "--out", tmp_path / "y.tlog")
    assert result.returncode == 2 and "say which with --columns" in result.stderr
    csv = _log(tmp_path, ["1,2,3"] * 5, "counts.csv")  # whole numbers, but no stock line's length
    result = run(csv, "--out", tmp_path / "w.tlog")
    assert result.returncode == 2 and "expected lines like" in result.stderr and "'1,2,3'" in result.stderr
    raw = _log(tmp_path, ["100, 16, -3, 16384, 2, 1, 0, 100, 200, -300"] * 5, "raw.txt")
    result = run(raw, "--out", tmp_path / "z.tlog")
    assert result.returncode == 2 and "raw counts" in result.stderr
    assert not list(tmp_path.glob("*.tlog"))
