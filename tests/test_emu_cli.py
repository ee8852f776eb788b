"""razor-emu and razor-sim as a user runs them: the port on the first line, a clean exit on
SIGINT/SIGTERM with the counters written, and one clear line (no traceback) for bad input."""

import json
import signal
import subprocess
import time

import pytest
import serial

from helpers import script
from protocol import StreamDecoder


def run(argv, timeout=60):
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("name", ["razor-emu", "razor-sim"])
def test_help(name):
    result = run(script(name) + ["--help"])
    assert result.returncode == 0 and "usage:" in result.stdout


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_emu_prints_the_port_streams_and_exits_cleanly(tmp_path, sig):
    stats_path = tmp_path / "stats.json"
    proc = subprocess.Popen(script("razor-emu") + ["--scenario", "stationary", "--speed", "5", "--stream",
                                                   "--stats", str(stats_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port_path = proc.stdout.readline().strip()
        port = serial.serial_for_url(port_path, timeout=0.1)
        decoder = StreamDecoder()
        msgs = []
        end = time.time() + 1.5
        while time.time() < end:
            msgs += decoder.feed(port.read(4096))
        port.close()
    finally:
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert sum(m.get_type() == "HIGHRES_IMU" for m in msgs) > 100
    stats = json.loads(stats_path.read_text())
    assert stats["samples_emitted"] >= stats["samples_sent"] > 100
    assert set(stats["samples_dropped"]) == {"overflow", "disconnected", "reboot", "sensor", "total"}
    assert "Traceback" not in err


@pytest.mark.parametrize("argv, message", [
    (["--scenario", "loop"], "unknown scenario loop"),
    (["--replay", "/nonexistent/r.tlog"], "cannot read"),
    (["--scenario", "stationary", "--faults", "flip=lots"], "fault 'flip=lots'"),
    (["--scenario", "stationary", "--faults", "unplug=10s"], "PERIOD/DURATION"),
    (["--scenario", "stationary", "--faults", "wobble=1"], "unknown fault 'wobble'"),
    (["--scenario", "stationary", "--faults", "hang=soon"], "fault 'hang=soon'"),
    (["--scenario", "stationary", "--link", "/nonexistent/dir/tty"], "cannot create link"),
    (["--scenario", "stationary", "--rate", "33"], "IMU_ODR_HZ = 33 is not allowed"),
    (["--scenario", "stationary", "--speed", "fast"], "speed 'fast'"),
    (["--scenario", "stationary", "--chip-ppm", "nan"], "--chip-ppm nan: give a clock error within +-50000 ppm"),
    (["--scenario", "stationary", "--mag-ppm", "-60000"], "--mag-ppm -60000: give a clock error within"),
])
def test_emu_bad_input_gets_one_line(argv, message):
    result = run(script("razor-emu") + argv, timeout=30)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and lines[0].startswith("razor-emu: error:")


def test_emu_replay_of_a_file_that_is_not_a_tlog(tmp_path):
    bad = tmp_path / "notes.tlog"
    bad.write_text("hello\n" * 100)
    result = run(script("razor-emu") + ["--replay", str(bad)])
    assert result.returncode == 2 and "not a tlog" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("argv, message", [
    (["--scenario", "loop", "--out", "{tmp}/x.tlog"], "unknown scenario loop; choose one of stationary, thesis"),
    (["--scenario", "thesis", "--out", "/nonexistent/x.tlog"], "does not exist"),
    (["--scenario", "thesis", "--out", "{tmp}/x.tlog", "--seconds", "-3"], "duration must be positive"),
    (["--scenario", "thesis", "--out", "{tmp}/x.tlog", "--gyro-fsr", "300"], "IMU_GYRO_FSR = 300"),
])
def test_sim_bad_input_gets_one_line(tmp_path, argv, message):
    result = run(script("razor-sim") + [a.format(tmp=tmp_path) for a in argv])
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0]
