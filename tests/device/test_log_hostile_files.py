"""razor-log's files attacked (issue 30): a --resume of a recording still being written (N1), links
planted beside a recording (N2), names too long (N17), and the messages for what cannot be resumed
or logged. One line and exit 2 for each, nothing written, the data already written intact."""

import os
import signal
import subprocess

import pytest

from helpers import script
from devicekit import read_json, run_log, wait_for
from test_log_bad_input import one_line_error
from protocol import read_index

pytestmark = pytest.mark.device

PRECIOUS = b"precious: must never be overwritten\n"


def listing(folder) -> dict:
    """Every entry of folder, links as links."""
    return {f: ("->", os.readlink(folder / f)) if os.path.islink(folder / f) else (folder / f).read_bytes()
            for f in os.listdir(folder)}


def started(out, *argv):
    """razor-log of the emulated board at speed 1, once its manifest counts samples."""
    proc = subprocess.Popen(script("razor-log") + ["--scenario", "stationary", *argv, "--out", out],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: (read_json(out + ".json") or {}).get("samples_received", 0) > 100, 60, "samples")
    return proc


@pytest.mark.slow
def test_a_recording_being_written_is_locked_against_resume_and_a_second_writer(tmp_path):
    """N1: --resume of a recording another razor-log is writing (and a second --out of it) is one
    line naming that process, and writes nothing; the first goes on and its manifest counts what
    its tlog holds, with no corrupt region. Killed with -9, the lock goes with it: --resume works."""
    out = str(tmp_path / "r")
    first = started(out, "--seconds", "120")
    for argv in (["--resume", out], ["--scenario", "stationary", "--resume", out],
                 ["--scenario", "stationary", "--seconds", "5", "--out", out]):
        line = one_line_error(run_log(argv, timeout=120))
        assert f"{out}.tlog is being written by razor-log (pid {first.pid})" in line, line
    first.send_signal(signal.SIGINT)
    _, err = first.communicate(timeout=120)
    assert first.returncode == 130, err
    manifest = read_json(out + ".json")
    index = read_index(out + ".tlog", warn=False)
    assert index.corrupt == () and index.truncated is None
    assert int((index.msgid == 105).sum()) == manifest["samples_received"]
    assert manifest["sessions"][-1]["stop_reason"] == "interrupted by SIGINT" and len(manifest["sessions"]) == 1
    assert not any(f.endswith(".lock") for f in os.listdir(tmp_path))  # removed at the end

    killed = str(tmp_path / "k")
    proc = started(killed, "--speed", "20", "--seconds", "60")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert os.path.exists(f"{tmp_path}/.k.tlog.lock")  # left, but no longer held
    resumed = run_log(["--resume", killed], timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    assert read_json(killed + ".json")["complete"]


@pytest.mark.parametrize("at", [".r.json.reserve", "r.tlog", "r.json", ".r.tlog.lock"])
@pytest.mark.parametrize("dangling", [False, True], ids=["to-a-file", "dangling"])
def test_a_link_planted_beside_a_new_recording_is_refused(tmp_path, at, dangling):
    """N2: a link (to a file, or dangling) where razor-log would make a file is one line naming
    it; nothing is written through it, nothing else is made."""
    (tmp_path / "victim.txt").write_bytes(PRECIOUS)
    os.symlink(tmp_path / ("nothing-here" if dangling else "victim.txt"), tmp_path / at)
    before = listing(tmp_path)
    line = one_line_error(run_log(["--scenario", "stationary", "--speed", "max", "--seconds", "2",
                                   "--out", str(tmp_path / "r")], timeout=120))
    assert f"{tmp_path / at} is a symbolic link" in line, line
    assert listing(tmp_path) == before and (tmp_path / "victim.txt").read_bytes() == PRECIOUS


@pytest.mark.parametrize("at", [".k.json.reserve", "k.tlog"])
def test_a_link_planted_beside_a_killed_recording_is_refused_on_resume(tmp_path, at):
    """N2: after kill -9 the reserve is left; replaced by a link to another file (or the tlog by a
    link to a copy of it), --resume refuses with one line and the file is as it was (it was
    overwritten with 524,288 zero bytes)."""
    out = str(tmp_path / "k")
    proc = started(out, "--speed", "20", "--seconds", "60")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    victim = tmp_path / "victim.tlog"
    if at == "k.tlog":
        os.replace(tmp_path / at, victim)
    else:
        victim.write_bytes(PRECIOUS)
        os.unlink(tmp_path / at)
    os.symlink(victim, tmp_path / at)
    before = listing(tmp_path)
    line = one_line_error(run_log(["--resume", out], timeout=120))
    assert f"{tmp_path / at} is a symbolic link" in line, line
    assert listing(tmp_path) == before


@pytest.mark.parametrize("length, named", [
    (238, ".r.json.XXXXXXXX.tmp"),  # the tlog, manifest and reserve fit: the manifest's temporary does not
    (246, ".r.json.reserve"),  # (this gave a traceback)
    (252, "r.tlog"),
])
def test_an_output_name_too_long_is_refused_naming_the_file(tmp_path, length, named):
    """N17: the names of every file made from --out are checked first: one line naming the one
    too long (not the tlog when it is the temporary that fails), nothing written."""
    name = "r" * length
    line = one_line_error(run_log(["--scenario", "stationary", "--speed", "max", "--seconds", "2",
                                   "--out", str(tmp_path / name)], timeout=120))
    assert "file name too long" in line, line
    shown = os.path.basename(line.split("file name too long", 1)[1].split(", made from")[0])
    assert shown == named.replace("r", name, 1), line
    assert os.listdir(tmp_path) == []


def test_resume_of_nothing_says_what_is_wrong(tmp_path):
    """--resume of a run killed before its manifest was written (only its reserve left), or of a
    name with no recording: one line saying so, not "no Razor found on USB"."""
    out = str(tmp_path / "early")
    (tmp_path / ".early.json.reserve").write_bytes(bytes(16))
    line = one_line_error(run_log(["--resume", out]))
    assert f"cannot resume {out}: {out}.json does not exist" in line and "nothing was recorded" in line, line
    assert f"start it again with --out {out}" in line
    line = one_line_error(run_log(["--resume", str(tmp_path / "nosuch")]))
    assert "nosuch.json does not exist" in line and "no Razor" not in line, line


@pytest.mark.parametrize("argv, says", [
    (["--fsync-interval", "nan"], "--fsync-interval nan: give a positive number of seconds"),
    (["--fsync-interval", "-1"], "--fsync-interval -1: give a positive number of seconds"),
    (["--fsync-interval", "0"], "--fsync-interval 0: give a positive number of seconds"),
])
def test_a_bad_fsync_interval_is_refused(tmp_path, argv, says):
    line = one_line_error(run_log(["--scenario", "stationary", "--seconds", "2", *argv,
                                   "--out", str(tmp_path / "x")]))
    assert says in line, line
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("argv, says", [
    (["--seconds", "inf"], "--seconds inf: the duration must be finite, within what the board's 64-bit clock counts"),
    (["--hours", "1e300"], "--hours 1e+300: the duration must be finite, within what the board's 64-bit clock"),
    (["--minutes", "nan"], "the duration must be positive"),
])
def test_an_absurd_duration_is_refused(tmp_path, argv, says):
    line = one_line_error(run_log(["--scenario", "stationary", *argv, "--out", str(tmp_path / "x")]))
    assert says in line and "GB" not in line, line
    assert os.listdir(tmp_path) == []
