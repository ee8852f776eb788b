"""The board's sensors as the host's programs see them: a missing accelerometer/gyro stops razor-log
with one line that names it, a missing magnetometer is a warning and the log goes on without it,
and samples the firmware's sensor reads lose are counted by their own cause, exactly."""

import numpy as np
import pytest

from devicekit import read_json, run_log
from protocol import Recording
from protocol.recording import MAG_FIELDS

pytestmark = pytest.mark.device


def test_a_board_without_its_imu_is_named_in_one_line(tmp_path):
    out = tmp_path / "r"
    result = run_log(["--scenario", "stationary", "--faults", "imu=absent", "--seconds", "5",
                      "--out", str(out)], timeout=60)
    assert result.returncode == 2, result.stderr
    errors = [l for l in result.stderr.splitlines() if "error:" in l]
    assert len(errors) == 1 and "Traceback" not in result.stderr
    assert "MPU-9250 accelerometer and gyro missing (MPU-9250 not found: no answer at 0x68)" in errors[0]
    assert not out.with_suffix(".tlog").exists()


def test_a_board_without_its_magnetometer_logs_the_rest(tmp_path):
    out = str(tmp_path / "r")
    result = run_log(["--scenario", "stationary", "--faults", "mag=wrong", "--speed", "20",
                      "--seconds", "20", "--out", out], timeout=120)
    assert result.returncode == 0, result.stderr
    warning = [l for l in result.stderr.splitlines() if "warning:" in l]
    assert warning == ["razor-log: warning: the board reports its AK8963 magnetometer missing "
                       "(AK8963 not found: WIA 0x00, want 0x48); recording without it"]
    rec = Recording.from_tlog(out + ".tlog")
    assert rec.time_usec[-1] - rec.time_usec[0] >= 19.9e6 and not rec.fresh(MAG_FIELDS).any()  # 20 s
    assert read_json(out + ".json")["device"]["missing_sensors"] == ["AK8963 magnetometer"]


@pytest.mark.slow
def test_samples_lost_to_the_i2c_bus_are_counted_by_their_own_cause(tmp_path):
    out = str(tmp_path / "r")
    result = run_log(["--scenario", "stationary", "--faults", "i2c=2e-3", "--rate", "1000",
                      "--speed", "max", "--seconds", "60", "--out", out], timeout=300)
    assert result.returncode == 0, result.stderr
    manifest = read_json(out + ".json")
    emulator = manifest["emulator"]
    lost = manifest["samples_lost"]
    skipped = emulator["samples_dropped"]["sensor"]  # the firmware's count, read from its memory
    assert skipped > 20
    # the board's own count as the host heard it (SYS_STATUS) is the firmware's
    assert manifest["accounting"]["board_skipped"] == skipped
    rec = Recording.from_tlog(out + ".tlog")
    # the recording holds its 60 s of samples, received or lost (1 kHz on the chip's own clock),
    # and every loss is the sensor's
    rate = manifest["clock"]["sample_rate_hz"]
    assert len(rec) + lost["total"] == pytest.approx(60 * rate, abs=1)
    assert lost["device_sensor"] == lost["total"] and lost["device_overflow"] == 0
    # the skips the recording lacks are its own; the rest came while the stream stopped, past its end
    assert 0 <= skipped - lost["device_sensor"] <= manifest["after_end_discarded"]
    assert (manifest["samples_received"] + lost["total"] + manifest["after_end_discarded"]
            == emulator["samples_emitted"])
    gaps = int((np.round(np.diff(rec.time_usec) * rate / 1e6) - 1).sum())
    assert gaps <= lost["total"]  # and the rest were lost after the last sample received
