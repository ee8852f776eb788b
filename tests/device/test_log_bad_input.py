"""razor-log against what a lab throws at it: missing ports, ports without permission, ports with
no board or with a board speaking ASCII, a full disk, folders it cannot write, signals. One clear
line and a non-zero exit for a mistake; data already written stays intact."""

import errno
import os
import pathlib
import resource
import shutil
import signal
import subprocess
import sysconfig
import tempfile
import threading
import tty
import warnings

import numpy as np
import pytest

from helpers import script
from devicekit import read_json, run_log, wait_for
from protocol import Recording, TlogWarning


def one_line_error(result, code=2):
    assert result.returncode == code, (result.returncode, result.stderr)
    errors = [l for l in result.stderr.strip().splitlines() if "error:" in l]
    assert len(errors) == 1, result.stderr
    assert "Traceback" not in result.stderr
    return errors[0]


@pytest.fixture
def fake_port():
    """A pty whose far end we control: silent, or writing what a test wants."""
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    stop = threading.Event()

    def speak(text: bytes, every_s: float):
        def run():
            while not stop.is_set():
                try:
                    os.write(master, text)
                except OSError:
                    return
                stop.wait(every_s)
        threading.Thread(target=run, daemon=True).start()

    yield path, speak
    stop.set()
    os.close(master)
    os.close(slave)


def test_a_port_that_does_not_exist(tmp_path):
    line = one_line_error(run_log(["--port", "/dev/ttyNOPE9", "--seconds", "5", "--out", str(tmp_path / "x")]))
    assert "cannot open /dev/ttyNOPE9: no such port" in line
    assert list(tmp_path.iterdir()) == []


def test_a_port_without_permission(tmp_path, fake_port, request):
    path, _ = fake_port
    if os.geteuid() != 0:
        os.chmod(path, 0)
        result = run_log(["--port", path, "--seconds", "5", "--out", str(tmp_path / "x")])
    else:  # root reads everything: run razor-log as nobody, as a user without 'dialout' would
        if not shutil.which("setpriv") or not os.path.exists("/usr/bin/python3"):
            pytest.skip("needs setpriv and a system python3 to drop root")
        os.chmod(path, 0o600)
        out = pathlib.Path(tempfile.mkdtemp(prefix="razor-nobody-"))  # pytest's tmp is root-only
        out.chmod(0o777)
        request.addfinalizer(lambda: shutil.rmtree(out, ignore_errors=True))
        paths = [sysconfig.get_path("purelib"), str(pathlib.Path(__file__).resolve().parents[2])]
        code = (f"import sys; sys.path[:0] = {paths!r}; from host.cli.log import main; "
                f"sys.exit(main(['--port', {path!r}, '--seconds', '5', '--out', {str(out / 'x')!r}]))")
        result = subprocess.run(["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups",
                                 "/usr/bin/python3", "-c", code], capture_output=True, text=True,
                                timeout=120, cwd=str(out), env={**os.environ, "HOME": str(out)})
        if "ModuleNotFoundError" in result.stderr or "ImportError" in result.stderr:
            pytest.skip("the system python3 cannot import this environment's packages")
    assert "permission denied" in one_line_error(result)


def test_a_port_with_no_board(tmp_path, fake_port):
    path, _ = fake_port
    line = one_line_error(run_log(["--port", path, "--seconds", "5", "--out", str(tmp_path / "x")]))
    assert "no HEARTBEAT within 3 s" in line and "nothing at all" in line
    assert not (tmp_path / "x.tlog").exists()  # nothing recorded, nothing left behind


def test_a_port_that_streams_ascii(tmp_path, fake_port):
    path, speak = fake_port
    speak(b"#YPR=-155.12,-1.95,0.33\r\n", 0.02)  # what the SparkFun Razor AHRS sketch prints
    line = one_line_error(run_log(["--port", path, "--seconds", "5", "--out", str(tmp_path / "x")]))
    assert "ASCII text, not MAVLink" in line and "#YPR=" in line


@pytest.fixture
def small_disk(tmp_path):
    """A 4 MB tmpfs of its own (mount needs root, as CI has)."""
    mount = tmp_path / "small"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mount)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=True)


def fill(path: pathlib.Path) -> None:
    """Take every byte left on path's file system."""
    with open(path, "wb", buffering=0) as f:
        try:
            while True:
                f.write(bytes(4096))
        except OSError as exc:
            assert exc.errno == errno.ENOSPC


def assert_stopped_at_the_full_disk(result, out, reason="disk full"):
    """One line, exit 1; the tlog whole to its last record; the manifest says why and counts
    exactly what the tlog holds; what was received and not written is counted, not lost silently."""
    line = one_line_error(result, code=1)
    assert line.startswith("razor-log: error: disk full") and "intact" in line, line
    manifest = read_json(out + ".json")
    assert manifest["complete"] is False and manifest["stop_reason"].startswith(reason), manifest["stop_reason"]
    with warnings.catch_warnings():
        warnings.simplefilter("error", TlogWarning)  # no torn record at the end
        rec = Recording.from_tlog(out + ".tlog")
    assert len(rec) == manifest["samples_received"]
    lost = manifest["samples_lost"]
    assert lost["total"] == lost["not_written"]  # nothing else went wrong
    assert manifest["samples_received"] + lost["total"] <= manifest["emulator"]["samples_emitted"]
    assert not os.path.exists(os.path.join(os.path.dirname(out), ".full.json.reserve"))
    return rec


@pytest.mark.parametrize("when", ["early", "midway"])
def test_a_disk_that_fills_while_logging(small_disk, when):
    out = str(small_disk / "full")
    proc = subprocess.Popen(script("razor-log") + ["--emulate", "stationary", "--speed", "max",
                                                   "--rate", "1000", "--seconds", "30", "--out", out],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    threshold = 1 if when == "early" else 1_000_000
    wait_for(lambda: os.path.exists(out + ".tlog") and os.path.getsize(out + ".tlog") >= threshold,
             60, f"{threshold} bytes logged")
    fill(small_disk / "filler")
    stdout, stderr = proc.communicate(timeout=120)
    rec = assert_stopped_at_the_full_disk(subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr), out)
    if when == "midway":
        assert len(rec) > 10_000


def test_a_disk_that_fills_at_the_last_record(tmp_path):
    """A file size limit (ulimit -f) a few records short of what a run writes (1,000 bytes, about
    twelve samples: a run at real time on a loaded machine may record a heartbeat or two more or
    less than the reference run)."""
    reference = str(tmp_path / "reference")
    argv = ["--emulate", "stationary", "--seconds", "5"]
    assert run_log(argv + ["--out", reference]).returncode == 0
    limit = os.path.getsize(reference + ".tlog") - 1000

    def limited():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    out = str(tmp_path / "full")
    result = run_log(argv + ["--out", out], preexec_fn=limited)
    rec = assert_stopped_at_the_full_disk(result, out, "disk full (file size limit)")
    whole = len(Recording.from_tlog(reference + ".tlog"))  # 500, and what came as the stream stopped
    assert whole - 30 <= len(rec) < whole and os.path.getsize(out + ".tlog") <= limit


def test_a_file_size_limit_midway(tmp_path):
    out = str(tmp_path / "full")
    limit = 3_000_000

    def limited():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    result = run_log(["--emulate", "stationary", "--speed", "max", "--rate", "1000", "--minutes", "30",
                      "--out", out], timeout=300, preexec_fn=limited)
    rec = assert_stopped_at_the_full_disk(result, out, "disk full (file size limit)")
    assert len(rec) > 10_000 and os.path.getsize(out + ".tlog") <= limit


def test_a_disk_too_small_for_the_manifest_is_refused(small_disk):
    fill(small_disk / "filler")
    line = one_line_error(run_log(["--emulate", "stationary", "--seconds", "1",
                                   "--out", str(small_disk / "x")]))
    assert "not enough disk" in line
    assert sorted(os.listdir(small_disk)) == ["filler"]  # nothing left behind


def test_not_enough_disk_is_refused_before_starting(tmp_path):
    line = one_line_error(run_log(["--emulate", "stationary", "--hours", "1e7", "--out", str(tmp_path / "x")]))
    assert "not enough disk" in line


@pytest.mark.parametrize("out, message", [
    ("/nonexistent/dir/x", "does not exist"),
    ("/proc/razor/x", "does not exist"),
    ("/proc/x", "cannot write"),
])
def test_an_output_folder_that_cannot_be_written(out, message):
    assert message in one_line_error(run_log(["--emulate", "stationary", "--seconds", "5", "--out", out]))


@pytest.mark.parametrize("argv, message", [
    (["--emulate", "stationary"], "give a duration"),
    (["--emulate", "stationary", "--seconds", "-4"], "must be positive"),
    (["--port", "/dev/null", "--seconds", "4", "--speed", "3"], "--speed and --faults are for --emulate"),
    (["--emulate", "stationary", "--seconds", "4", "--rate", "33"], "IMU_ODR_HZ = 33 is not allowed"),
    (["--emulate", "nowhere", "--seconds", "4"], "unknown scenario 'nowhere'"),
    (["--emulate", "stationary", "--seconds", "4", "--faults", "flip=two"], "fault 'flip=two'"),
    (["--seconds", "4"], "no Razor found on USB (1B4F:9D0F)"),
])
def test_bad_arguments(tmp_path, argv, message):
    assert message in one_line_error(run_log(argv + ["--out", str(tmp_path / "x")]))


def test_existing_recordings_are_never_overwritten_and_complete_ones_not_resumed(tmp_path):
    out = str(tmp_path / "r")
    ok = run_log(["--emulate", "stationary", "--speed", "max", "--seconds", "30", "--out", out])
    assert ok.returncode == 0, ok.stderr
    before = open(out + ".tlog", "rb").read()
    again = one_line_error(run_log(["--emulate", "stationary", "--seconds", "5", "--out", out]))
    assert "exists: continue it with --resume" in again
    assert "says the recording is complete" in one_line_error(
        run_log(["--emulate", "stationary", "--resume", out]))
    assert open(out + ".tlog", "rb").read() == before
    assert "does not exist" in one_line_error(run_log(["--emulate", "stationary", "--resume", str(tmp_path / "none")]))


@pytest.mark.parametrize("sig, code, reason", [(signal.SIGINT, 130, "interrupted by SIGINT"),
                                                (signal.SIGTERM, 143, "terminated by SIGTERM")])
def test_signals_finish_cleanly(tmp_path, sig, code, reason):
    out = str(tmp_path / "s")
    proc = subprocess.Popen(script("razor-log") + ["--emulate", "stationary", "--speed", "20",
                                                   "--hours", "1", "--out", out],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: (read_json(out + ".json") or {}).get("samples_received", 0) > 500, 60, "samples")
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == code, stderr
    manifest = read_json(out + ".json")
    assert manifest["complete"] is False and manifest["stop_reason"] == reason
    assert manifest["stop_utc"] is not None
    rec = Recording.from_tlog(out + ".tlog")
    assert len(rec) == manifest["samples_received"]
    assert "emulator" in manifest and manifest["emulator"]["samples_emitted"] == (
        manifest["samples_received"] + manifest["samples_lost"]["total"])


def test_the_logger_stops_when_its_emulator_dies(tmp_path):
    out = str(tmp_path / "d")
    proc = subprocess.Popen(script("razor-log") + ["--emulate", "stationary", "--speed", "5",
                                                   "--hours", "1", "--out", out],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: (read_json(out + ".json") or {}).get("samples_received", 0) > 200, 60, "samples")
    children = open(f"/proc/{proc.pid}/task/{proc.pid}/children").read().split()
    assert len(children) == 1
    os.kill(int(children[0]), signal.SIGKILL)  # the emulated board is gone for good
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 1, stderr
    assert "the emulator stopped" in stderr and "Traceback" not in stderr
    manifest = read_json(out + ".json")
    assert manifest["complete"] is False and manifest["stop_reason"].startswith("device lost")
    assert len(Recording.from_tlog(out + ".tlog")) == manifest["samples_received"]


def test_a_logger_killed_during_the_handshake_can_be_resumed(tmp_path):
    """kill -9 before the first sample: the manifest was written before the tlog, so --resume
    goes on with the duration and settings the recording was started with."""
    out = str(tmp_path / "early")
    proc = subprocess.Popen(script("razor-log") + ["--emulate", "stationary", "--speed", "100",
                                                   "--rate", "50", "--minutes", "2", "--out", out],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: os.path.exists(out + ".tlog"), 60, "the tlog")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    first = read_json(out + ".json")
    assert first["accounting"] is None and first["requested_s"] == 120
    assert first["requested_params"] == [["IMU_ODR_HZ", 50.0]]
    assert "exists: continue it with --resume" in one_line_error(
        run_log(["--emulate", "stationary", "--seconds", "5", "--out", out]))
    resumed = run_log(["--emulate", "stationary", "--speed", "100", "--resume", out], timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    manifest = read_json(out + ".json")
    assert manifest["complete"] and manifest["rate_hz"] == 50
    assert len(Recording.from_tlog(out + ".tlog")) == manifest["samples_received"]
    assert manifest["samples_received"] >= 120 * 50


def test_a_recording_that_lost_its_manifest_is_rebuilt_from_its_tlog(tmp_path):
    out = str(tmp_path / "lost")
    proc = subprocess.Popen(script("razor-log") + ["--emulate", "stationary", "--speed", "20",
                                                   "--rate", "50", "--minutes", "2", "--out", out],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: (read_json(out + ".json") or {}).get("samples_received", 0) > 500, 60, "samples")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    before = len(Recording.from_tlog(out + ".tlog", warn=False))
    os.unlink(out + ".json")
    line = one_line_error(run_log(["--emulate", "stationary", "--resume", out]))
    assert "without its manifest" in line and "give the duration" in line
    resumed = run_log(["--emulate", "stationary", "--speed", "20", "--resume", out, "--minutes", "2"],
                      timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    manifest = read_json(out + ".json")
    rec = Recording.from_tlog(out + ".tlog")
    assert manifest["complete"] and manifest["rate_hz"] == 50  # the tlog's own setting, again
    assert len(rec) == manifest["samples_received"] > before
    assert (np.diff(rec.time_usec) > 0).all()
