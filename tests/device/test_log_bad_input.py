"""razor-log against what a lab throws at it: missing ports, ports without permission, ports with
no board or with a board speaking ASCII, a full disk, folders it cannot write, signals. One clear
line and a non-zero exit for a mistake; data already written stays intact."""

import errno
import json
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
from host.acquire.accounting import MAX_GAP_RECORDS
from protocol import Recording, TlogWarning, read_index
from protocol.recording import HIGHRES_IMU

pytestmark = pytest.mark.device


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


@pytest.mark.slow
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
    """A 16 MB tmpfs of its own (mount needs root, as CI has)."""
    mount = tmp_path / "small"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(mount)],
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
        samples = int((read_index(out + ".tlog").msgid == HIGHRES_IMU).sum())
        # (a limit the first manifest with the board's details overruns may stop the run before
        # its first sample reached the tlog: then it holds the handshake's records alone)
        rec = Recording.from_tlog(out + ".tlog") if samples else None
    assert samples == manifest["samples_received"]
    assert f": {samples} samples, " in result.stdout  # the summary is the manifest's
    lost = manifest["samples_lost"]
    assert lost["total"] == lost["not_written"]  # nothing else went wrong
    if "abridged" in manifest:  # a file size limit below the manifest's size
        assert manifest["gaps"] == [] and "emulator" not in manifest and "written without its gap list" in line
    else:
        assert manifest["samples_received"] + lost["total"] <= manifest["emulator"]["samples_emitted"]
    assert_nothing_left_beside(out)
    return rec


def assert_nothing_left_beside(out):
    """No reserve, no temporary manifest: only the recording's own files."""
    folder, name = os.path.split(out)
    assert sorted(f for f in os.listdir(folder) if f.startswith(f".{name}")) == []


def file_size_limit(limit):
    """For preexec_fn: ulimit -f (razor-log ignores SIGXFSZ: a write fails with EFBIG)."""
    return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))


@pytest.mark.slow
@pytest.mark.parametrize("when", ["early", "midway"])
def test_a_disk_that_fills_while_logging(small_disk, when):
    out = str(small_disk / "full")
    # 120 s at 1 kHz, about 10 MB of the 16 MB disk; at full speed (the emulator paced by the
    # logger's reads: nothing lost by a slow machine) the logger is held (SIGSTOP) while the filler
    # takes the rest of the disk, and so cannot end the run first, however loaded the machine
    proc = subprocess.Popen(script("razor-log") + ["--scenario", "stationary", "--speed", "max",
                                                   "--rate", "1000", "--seconds", "120", "--out", out],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # early: the first samples are on disk (the handshake's records before them are about 1.2 KB)
    threshold = 2_000 if when == "early" else 1_000_000
    wait_for(lambda: os.path.exists(out + ".tlog") and os.path.getsize(out + ".tlog") >= threshold,
             60, f"{threshold} bytes logged")
    proc.send_signal(signal.SIGSTOP)
    try:
        fill(small_disk / "filler")
    finally:
        proc.send_signal(signal.SIGCONT)
    stdout, stderr = proc.communicate(timeout=120)
    rec = assert_stopped_at_the_full_disk(subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr), out)
    if when == "midway":
        assert len(rec) > 10_000


@pytest.mark.slow
def test_a_disk_that_fills_at_the_last_record(tmp_path):
    """A file size limit (ulimit -f) a few records short of what a run writes (1,000 bytes, about
    twelve samples: a run at real time on a loaded machine may record a heartbeat or two more or
    less than the reference run)."""
    reference = str(tmp_path / "reference")
    argv = ["--scenario", "stationary", "--seconds", "5"]
    assert run_log(argv + ["--out", reference]).returncode == 0
    limit = os.path.getsize(reference + ".tlog") - 1000
    out = str(tmp_path / "full")
    result = run_log(argv + ["--out", out], preexec_fn=file_size_limit(limit))
    rec = assert_stopped_at_the_full_disk(result, out, "disk full (file size limit)")
    whole = len(Recording.from_tlog(reference + ".tlog"))  # 500: what comes as the stream stops is past its end
    assert whole - 30 <= len(rec) < whole and os.path.getsize(out + ".tlog") <= limit


@pytest.mark.slow
def test_a_file_size_limit_midway(tmp_path):
    out = str(tmp_path / "full")
    limit = 3_000_000
    result = run_log(["--scenario", "stationary", "--speed", "max", "--rate", "1000", "--minutes", "30",
                      "--out", out], timeout=300, preexec_fn=file_size_limit(limit))
    rec = assert_stopped_at_the_full_disk(result, out, "disk full (file size limit)")
    assert len(rec) > 10_000 and os.path.getsize(out + ".tlog") <= limit


@pytest.mark.slow
@pytest.mark.parametrize("limit", [5120, 7168])
def test_a_file_size_limit_below_the_manifests_size(tmp_path, limit):
    """ulimit -f 5 and 7: the final manifest (about 7 KB with the emulator's counters) does not
    fit. At 5 KiB the first manifest with the board's details is the write that fails; at 7 KiB
    the tlog, or that manifest, whichever comes first. The final one is written abridged, and
    counts what the tlog holds. (The limit holds for the emulator too, whose own counters file,
    about 4.3 KB, must fit.)"""
    out = str(tmp_path / "full")
    result = run_log(["--scenario", "stationary", "--seconds", "25", "--out", out],
                     preexec_fn=file_size_limit(limit))
    assert_stopped_at_the_full_disk(result, out, "disk full (file size limit)")
    assert os.path.getsize(out + ".json") <= limit
    if limit == 5120:
        assert "abridged" in read_json(out + ".json")


def test_a_file_size_limit_below_even_an_abridged_manifest(device_factory, tmp_path):
    """1,500 bytes: room for the first manifest (the run's request), not for the next one, even
    abridged. That first one stays as it was, and the line says what the tlog holds; no summary
    line, which would be the manifest's. (The board is razor-emu in a process of its own: its
    counters file needs more than this limit.)"""
    dev = device_factory(sim="stationary", speed=1)
    out = str(tmp_path / "full")
    result = run_log(["--port", dev.port, "--seconds", "25", "--out", out],
                     preexec_fn=file_size_limit(1500))
    line = one_line_error(result, code=1)
    assert line.startswith("razor-log: error: disk full (file size limit): cannot write "), line
    index = read_index(out + ".tlog")
    assert index.truncated is None  # whole to its last record
    samples = int((index.msgid == HIGHRES_IMU).sum())
    assert (f"{out}.tlog holds {samples} samples, whole to its last record, but {out}.json could "
            "not be updated (File too large): it still says 0 samples") in line, line
    assert result.stdout == ""
    first = read_json(out + ".json")
    assert first["samples_received"] == 0 and first["accounting"] is None and first["requested_s"] == 25
    assert_nothing_left_beside(out)


def test_a_disk_too_small_for_the_manifest_is_refused(small_disk):
    fill(small_disk / "filler")
    line = one_line_error(run_log(["--scenario", "stationary", "--seconds", "1",
                                   "--out", str(small_disk / "x")]))
    assert "not enough disk" in line
    assert sorted(os.listdir(small_disk)) == ["filler"]  # nothing left behind


def test_not_enough_disk_is_refused_before_starting(tmp_path):
    line = one_line_error(run_log(["--scenario", "stationary", "--hours", "1e7", "--out", str(tmp_path / "x")]))
    assert "not enough disk" in line


@pytest.mark.parametrize("out, message", [
    ("/nonexistent/dir/x", "does not exist"),
    ("/proc/razor/x", "does not exist"),
    ("/proc/x", "cannot write"),
])
def test_an_output_folder_that_cannot_be_written(out, message):
    assert message in one_line_error(run_log(["--scenario", "stationary", "--seconds", "5", "--out", out]))


@pytest.mark.parametrize("argv, message", [
    (["--scenario", "stationary"], "give a duration"),
    (["--scenario", "stationary", "--seconds", "-4"], "must be positive"),
    (["--port", "/dev/null", "--seconds", "4", "--speed", "3"], "--speed, --faults, --seed and --chip-ppm are for --scenario"),
    (["--port", "/dev/null", "--seconds", "4", "--seed", "3"], "--speed, --faults, --seed and --chip-ppm are for --scenario"),
    (["--port", "/dev/null", "--seconds", "4", "--chip-ppm", "5"], "--speed, --faults, --seed and --chip-ppm are for --scenario"),
    (["--scenario", "stationary", "--seconds", "4", "--chip-ppm", "1e6"], "--chip-ppm 1e+06: give a clock error within +-50000 ppm"),
    (["--scenario", "stationary", "--seconds", "4", "--rate", "33"], "IMU_ODR_HZ = 33 is not allowed"),
    (["--scenario", "nowhere", "--seconds", "4"], "unknown scenario nowhere"),
    (["--scenario", "stationary", "--seconds", "4", "--speed", "fast"], "--speed fast: not a number or 'max'"),
    (["--scenario", "stationary", "--seconds", "4", "--faults", "flip=two"], "fault 'flip=two'"),
    (["--seconds", "4"], "no Razor found on USB (1B4F:9D0F)"),
])
def test_bad_arguments(tmp_path, argv, message):
    assert message in one_line_error(run_log(argv + ["--out", str(tmp_path / "x")]))


@pytest.mark.slow
def test_existing_recordings_are_never_overwritten_and_complete_ones_not_resumed(tmp_path):
    out = str(tmp_path / "r")
    ok = run_log(["--scenario", "stationary", "--speed", "max", "--seconds", "30", "--out", out])
    assert ok.returncode == 0, ok.stderr
    before = open(out + ".tlog", "rb").read()
    again = one_line_error(run_log(["--scenario", "stationary", "--seconds", "5", "--out", out]))
    assert "exists, a complete recording" in again and "--resume" not in again  # not advice it then refuses
    assert "says the recording is complete" in one_line_error(
        run_log(["--scenario", "stationary", "--resume", out]))
    assert open(out + ".tlog", "rb").read() == before
    assert "does not exist" in one_line_error(run_log(["--scenario", "stationary", "--resume", str(tmp_path / "none")]))


@pytest.mark.slow
def test_a_resume_must_agree_with_the_recordings_source(tmp_path):
    """The manifest records the device (the emulator and its options here): a --port or --scenario
    given to --resume that says otherwise is one line naming both, and nothing is touched. (This
    recording is complete: the source is checked first.)"""
    out = str(tmp_path / "r")
    ok = run_log(["--scenario", "stationary", "--speed", "max", "--seconds", "1", "--out", out])
    assert ok.returncode == 0, ok.stderr
    assert read_json(out + ".json")["source"] == {"kind": "emulator", "scenario": "stationary",
                                                  "speed": "max", "faults": None, "seed": 0, "chip_ppm": None}
    before = [open(out + ext, "rb").read() for ext in (".tlog", ".json")]
    for argv, given in ((["--scenario", "vehicle"], "--scenario vehicle --speed max --seed 0"),
                        (["--scenario", "stationary", "--speed", "5"], "--scenario stationary --speed 5 --seed 0"),
                        (["--scenario", "stationary", "--seed", "3"], "--scenario stationary --speed max --seed 3"),
                        (["--scenario", "stationary", "--chip-ppm", "100"],
                         "--scenario stationary --speed max --seed 0 --chip-ppm 100"),
                        (["--port", "/dev/null"], "a board (by --port or found on USB)")):
        line = one_line_error(run_log(argv + ["--resume", out]))
        assert (f"{out}.json records --scenario stationary --speed max --seed 0, not {given}: resume "
                "with the same, or with neither --port nor --scenario") in line, line
    assert [open(out + ext, "rb").read() for ext in (".tlog", ".json")] == before


@pytest.mark.parametrize("sig, code, reason", [(signal.SIGINT, 130, "interrupted by SIGINT"),
                                                (signal.SIGTERM, 143, "terminated by SIGTERM")])
def test_signals_finish_cleanly(tmp_path, sig, code, reason):
    out = str(tmp_path / "s")
    proc = subprocess.Popen(script("razor-log") + ["--scenario", "stationary", "--speed", "20",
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
    proc = subprocess.Popen(script("razor-log") + ["--scenario", "stationary", "--speed", "5",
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


@pytest.mark.slow
def test_a_logger_killed_during_the_handshake_can_be_resumed(tmp_path):
    """kill -9 before the first sample: the manifest was written before the tlog, so --resume
    goes on with the duration and settings the recording was started with."""
    out = str(tmp_path / "early")
    proc = subprocess.Popen(script("razor-log") + ["--scenario", "stationary", "--speed", "max",
                                                   "--rate", "50", "--minutes", "2", "--out", out],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: os.path.exists(out + ".tlog"), 60, "the tlog")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    first = read_json(out + ".json")
    assert first["accounting"] is None and first["requested_s"] == 120
    assert first["requested_params"] == [["IMU_ODR_HZ", 50.0]]
    assert "exists: continue it with --resume" in one_line_error(
        run_log(["--scenario", "stationary", "--seconds", "5", "--out", out]))
    resumed = run_log(["--scenario", "stationary", "--speed", "max", "--resume", out], timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    manifest = read_json(out + ".json")
    assert manifest["complete"] and manifest["rate_hz"] == 50
    assert len(Recording.from_tlog(out + ".tlog")) == manifest["samples_received"]
    rate = manifest["clock"]["sample_rate_hz"]  # 50 Hz on the chip's own clock: 120 s holds
    assert manifest["samples_received"] + manifest["samples_lost"]["total"] == pytest.approx(120 * rate, abs=1)
    assert manifest["samples_received"] >= 120 * rate - 2


@pytest.mark.slow
def test_a_logger_killed_before_its_tlog_was_created_can_be_resumed(tmp_path, fake_port, device_factory):
    """kill -9 between the first manifest and the tlog's creation (made here by killing it while
    it waits for a board that never answers, and deleting the tlog it had just created): the
    manifest holds the run's request and nothing was recorded, so --out points to --resume,
    which starts the tlog (from a board, by --port, as the manifest's source says)."""
    path, _ = fake_port
    out = str(tmp_path / "early")
    proc = subprocess.Popen(script("razor-log") + ["--port", path, "--rate", "50", "--seconds", "40",
                                                   "--out", out],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: os.path.exists(out + ".tlog"), 60, "the tlog")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    os.unlink(out + ".tlog")
    before = open(out + ".json").read()
    assert read_json(out + ".json")["accounting"] is None
    assert f"start it with --resume {out}" in one_line_error(
        run_log(["--scenario", "stationary", "--seconds", "5", "--out", out]))
    assert open(out + ".json").read() == before and not os.path.exists(out + ".tlog")
    dev = device_factory(sim="stationary", speed=20)
    resumed = run_log(["--port", dev.port, "--resume", out], timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    manifest = read_json(out + ".json")
    assert manifest["complete"] and manifest["rate_hz"] == 50 and manifest["requested_s"] == 40
    assert manifest["source"] == {"kind": "board"}
    rate = manifest["clock"]["sample_rate_hz"]  # 50 Hz on the chip's own clock: 40 s holds
    assert len(Recording.from_tlog(out + ".tlog")) == manifest["samples_received"] == pytest.approx(40 * rate, abs=1)


def killed_after(out, duration, samples):
    """razor-log of the emulated board (50 Hz, 20 times real time) killed with SIGKILL once its
    manifest counts more than `samples`."""
    proc = subprocess.Popen(script("razor-log") + ["--scenario", "stationary", "--speed", "20", "--rate", "50",
                                                   *duration, "--out", out],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: (read_json(out + ".json") or {}).get("samples_received", 0) > samples, 60, "samples")
    proc.send_signal(signal.SIGKILL)
    proc.wait()


@pytest.mark.slow
def test_the_gap_list_is_capped_across_resumed_sessions(tmp_path):
    """Gaps past MAX_GAP_RECORDS, of all sessions together, are counted in gaps_unlisted: a
    recording whose manifest lists that many already lists no more after --resume."""
    out = str(tmp_path / "gappy")
    killed_after(out, ["--seconds", "60"], 200)
    manifest = read_json(out + ".json")
    listed = [{"start": "2026-01-01T00:00:00.000Z", "end": "2026-01-01T00:00:01.000Z",
               "cause": "disconnected"}] * MAX_GAP_RECORDS  # as many as a long session may list
    manifest.update(gaps=listed, gaps_unlisted=7)
    with open(out + ".json", "w") as f:
        json.dump(manifest, f)
    resumed = run_log(["--scenario", "stationary", "--speed", "20", "--resume", out], timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    manifest = read_json(out + ".json")
    assert manifest["complete"] and manifest["gaps"] == listed
    assert manifest["gaps_unlisted"] >= 8  # the earlier 7 and the time the logger was down


@pytest.mark.slow
def test_a_recording_that_lost_its_manifest_is_rebuilt_from_its_tlog(tmp_path):
    """(Ten minutes: the board's clock runs on, 20 times real time, while the logger is down and
    while the next two razor-logs start, which on a loaded machine took more than the 13 s of wall
    time that five minutes left.)"""
    out = str(tmp_path / "lost")
    killed_after(out, ["--minutes", "10"], 500)
    before = len(Recording.from_tlog(out + ".tlog", warn=False))
    os.unlink(out + ".json")
    line = one_line_error(run_log(["--scenario", "stationary", "--resume", out]))
    assert "without its manifest" in line and "give the duration" in line
    resumed = run_log(["--scenario", "stationary", "--speed", "20", "--resume", out, "--minutes", "10"],
                      timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    manifest = read_json(out + ".json")
    rec = Recording.from_tlog(out + ".tlog")
    assert manifest["complete"] and manifest["rate_hz"] == 50  # the tlog's own setting, again
    assert len(rec) == manifest["samples_received"] > before
    rate = manifest["clock"]["sample_rate_hz"]  # 50 Hz on the chip's own clock
    assert manifest["samples_received"] + manifest["samples_lost"]["total"] == pytest.approx(10 * 60 * rate, abs=1)
    assert (np.diff(rec.time_usec) > 0).all()
