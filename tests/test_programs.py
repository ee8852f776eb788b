"""One vocabulary across the nine programs (issue 33, item 5): --version on each, the same exit-code
list at the end of every --help, --scenario and --hours/--minutes/--seconds where a motion or a
duration is given (the old spellings still working, with a note), no Python reprs in messages."""

import signal
import subprocess
import sys
import tomllib
from importlib.metadata import version
from pathlib import Path

import pytest

from firmware_emu.motion import SCENARIOS
from helpers import script
from protocol import Recording
from protocol.programs import EXIT_CODES, SCENARIO_NAMES

ROOT = Path(__file__).resolve().parents[1]
PROGRAMS = sorted(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"])


def run(argv, timeout=60, cwd=None):
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout, cwd=cwd)


def words(text: str) -> str:
    return " ".join(text.split())


def test_there_are_nine_programs():
    assert len(PROGRAMS) == 9


@pytest.mark.parametrize("name", PROGRAMS)
def test_version(name):
    result = run(script(name) + ["--version"])
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f"{name} {version('razor-toolkit')}"


@pytest.mark.parametrize("name", PROGRAMS)
def test_help_ends_with_the_shared_exit_codes(name):
    result = run(script(name) + ["--help"])
    assert result.returncode == 0, result.stderr
    assert words(result.stdout).endswith(words(EXIT_CODES))
    assert words(result.stdout).count("Exit codes") == 1  # no program lists its own besides


def test_the_host_programs_know_the_emulators_scenarios():
    assert SCENARIO_NAMES == tuple(SCENARIOS)


@pytest.mark.parametrize("name, option", [("razor-log", "--filter"), ("razor-view", "--filter"),
                                          ("razor-tune", "--filter")])
def test_choices_are_listed(name, option):
    assert "{mekf,thesis}" in run(script(name) + ["--help"]).stdout


def test_view_speed_mentions_max():
    from host.cli.view import parser

    speed = next(a for a in parser()._actions if "--speed" in a.option_strings)
    assert "'max'" in speed.help


NOTE = "is deprecated and will be removed in the next release; use"


@pytest.mark.parametrize("module, old, new", [
    ("host.cli.log", ["--emulate", "cart"], ["--scenario", "cart"]),
    ("host.cli.view", ["--emulate", "cart"], ["--scenario", "cart"]),
])
def test_host_old_scenario_spelling_still_works_with_a_note(module, old, new, capsys):
    parser = __import__(module, fromlist=["parser"]).parser
    assert vars(parser().parse_args(new)) == vars(parser().parse_args(old))
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"{parser().prog}: note: --emulate {NOTE} --scenario"]


def test_emu_old_scenario_spelling_still_works_with_a_note(capsys):
    from firmware_emu.cli import emu_parser

    assert vars(emu_parser().parse_args(["--sim", "thesis"])) == vars(emu_parser().parse_args(["--scenario", "thesis"]))
    assert capsys.readouterr().err.strip().splitlines() == [f"razor-emu: note: --sim {NOTE} --scenario"]


def test_sim_old_spellings_still_work_with_notes(tmp_path):
    old = run(script("razor-sim") + ["stationary", "--duration", "2", "--out", str(tmp_path / "old.tlog")])
    new = run(script("razor-sim") + ["--scenario", "stationary", "--seconds", "2", "--out", str(tmp_path / "new.tlog")])
    assert old.returncode == new.returncode == 0, old.stderr + new.stderr
    assert new.stderr == ""
    assert old.stderr.splitlines() == [
        f"razor-sim: note: --duration {NOTE} --seconds",
        f"razor-sim: note: the scenario as a positional argument (stationary) {NOTE} --scenario stationary"]
    assert old.stdout.replace("old.tlog", "new.tlog") == new.stdout
    same = [Recording.from_tlog(str(tmp_path / name)) for name in ("old.tlog", "new.tlog")]
    assert (same[0].gyro == same[1].gyro).all() and (same[0].truth_q == same[1].truth_q).all()


@pytest.mark.parametrize("argv", [["--minutes", "0.05"], ["--hours", str(3 / 3600)]])
def test_sim_takes_minutes_and_hours(tmp_path, argv):
    result = run(script("razor-sim") + ["--scenario", "stationary", "--out", str(tmp_path / "r.tlog")] + argv)
    assert result.returncode == 0, result.stderr
    assert ", 3.0 s at " in result.stdout


def test_sim_usage_shows_the_scenario_required():
    result = run(script("razor-sim") + ["--out", "x.tlog"])
    assert result.returncode == 2
    assert "--scenario SCENARIO --out" in result.stderr and "[--scenario" not in result.stderr


def test_emu_says_its_source_in_words():
    proc = subprocess.Popen(script("razor-emu") + ["--scenario", "thesis", "--seed", "3"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = proc.stdout.readline()
        line = proc.stderr.readline().strip()
    finally:
        proc.send_signal(signal.SIGINT)
        rest = proc.communicate(timeout=30)[1]
    assert port.startswith("/dev/"), line + rest
    assert line == "razor-emu: scenario thesis, seed 3 at speed 1, faults: none"
    assert not any(c in line for c in "{}'")


def test_razor_log_shows_a_whole_recording_as_its_request():
    """A 10-minute recording of whole samples at a chip 1,800 ppm slow spans 599.998 s (59,892
    periods of 10.018 ms): shown to the nearest second, not cut to 0:09:59."""
    from host.cli.log import Progress

    assert Progress._hms(599.998) == "0:10:00" and Progress._hms(3599.4) == "0:59:59"


def test_a_job_beside_runs_in_another_process_and_its_failure_is_one_line(tmp_path, capfd):
    import os

    from protocol import RazorError
    from protocol.programs import beside

    here = os.getpid()
    done = tmp_path / "done"
    wait = beside(lambda: done.write_text(str(os.getpid())))
    wait()
    assert int(done.read_text()) != here  # another process wrote it, and it had by the time wait returned

    def refuse():
        raise RazorError("plot.png: no room left")
    with pytest.raises(RazorError, match="^plot.png: no room left$"):
        beside(refuse)()

    def defect():
        raise ZeroDivisionError("a defect")
    with pytest.raises(RazorError, match="ZeroDivisionError"):
        beside(defect)()
    assert "Traceback" in capfd.readouterr().err  # a defect's traceback, from the other process
    assert os.getpid() == here


def test_a_program_stopped_by_ctrl_c_says_so_in_one_line():
    code = ("import os, signal\nfrom protocol.programs import beside, run_to_end\n"
            # Python's own handler, as in a terminal (a shell's background job, as CI's may be,
            # starts with SIGINT ignored)
            "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
            "def main():\n"
            "    beside(lambda: None)()\n"  # a forked copy, ended before the interrupt
            "    os.kill(os.getpid(), signal.SIGINT)\n"
            "    return 0\n"
            "run_to_end('razor-x', main)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert (done.returncode, done.stderr) == (130, "razor-x: interrupted by SIGINT\n")


def test_a_job_beside_stopped_by_ctrl_c_stops_the_program_too():
    from protocol.programs import beside

    def interrupted():
        raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        beside(interrupted)()
