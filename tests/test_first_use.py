"""The install's first runs (setup.py's FIRST_RUNS) cover what the programs compile: once they are
made, the programs run on other recordings and with other options compile nothing more: every
process they start (the emulator's too) reports at exit what its numba dispatchers compiled rather
than loaded (their ``stats.cache_misses``), through a sitecustomize on the path (at exit, or before os._exit)."""

import os
import subprocess

import pytest

import warm_up as first_runs
from helpers import REPO, script
from host.ahrs import FILTERS
from host.ahrs.filter import one_compiler

REPORT = """
import atexit, os, sys

def report():
    if "numba" in sys.modules:
        import gc
        from numba.core.dispatcher import Dispatcher

        compiled = [f"{d.py_func.__module__}.{d.py_func.__qualname__} {sig}" for d in gc.get_objects()
                    if isinstance(d, Dispatcher) for sig in d.stats.cache_misses]
        with open(os.path.join(os.environ["RAZOR_COMPILED"], f"{os.getpid()}.txt"), "w") as f:
            f.write("\\n".join(compiled))

atexit.register(report)
_exit = os._exit


def exit_reported(code):  # the programs that end by os._exit once everything is written (end_now)
    report()
    _exit(code)


os._exit = exit_reported
"""
OTHER_RUNS = (  # {d}: a folder with thesis_tlog's R.tlog
    ("razor-sim", "--scenario", "turntable", "--seconds", "5", "--out", "{d}/turntable.tlog"),
    ("razor-sim", "--scenario", "stationary", "--seconds", "65", "--seed", "3", "--out", "{d}/still.tlog"),
    ("razor-log", "--scenario", "thesis", "--speed", "max", "--seconds", "2", "--out", "{d}/log"),
    ("razor-noise", "{d}/still.tlog", "--gm-method", "autocorr", "--out", "{d}/noise"),
    ("razor-ahrs", "{d}/R.tlog", "--filter", "thesis", "--plots", "{d}/plots"),
    ("razor-ahrs", "{d}/turntable.tlog", "--smooth"),
    ("razor-tune", "{d}/R.tlog", "--pop", "4", "--gens", "1", "--out", "{d}/tune"),
    ("razor-view", "{d}/R.tlog", "--save", "{d}/view.rrd", "--seconds", "5"),
)


def test_the_first_runs_compile_every_kind_of_every_filter():
    named = [a for stage in first_runs.setup_py().FIRST_RUNS for lane in stage for run in lane
             if run[0] == "filters" for a in run[1:]]
    assert sorted(named) == sorted(f"{name}:{kind}" for name, f in FILTERS.items() for kind in f.kinds())


@pytest.mark.slow
def test_after_the_first_runs_the_programs_compile_nothing(thesis_tlog, tmp_path):
    with one_compiler(first_runs.WARM_UP_LOCK):  # after the install, loads only
        assert first_runs.setup_py().warm_up(REPO) == []
    os.link(thesis_tlog / "R.tlog", tmp_path / "R.tlog")
    os.link(thesis_tlog / "R.json", tmp_path / "R.json")
    (tmp_path / "hook").mkdir()
    (tmp_path / "hook" / "sitecustomize.py").write_text(REPORT)
    for name, *args in OTHER_RUNS:
        reports = tmp_path / name / str(len(list(tmp_path.glob(f"{name}/*"))))
        reports.mkdir(parents=True)
        env = dict(os.environ, PYTHONPATH=str(tmp_path / "hook"), RAZOR_COMPILED=str(reports), MPLBACKEND="Agg")
        done = subprocess.run(script(name) + [a.format(d=tmp_path) for a in args], env=env, cwd=tmp_path,
                              stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, f"{name}: {done.stderr[-2000:]}"
        compiled = [line for report in reports.iterdir() for line in report.read_text().splitlines()]
        assert any(reports.iterdir()), f"{name}: no process reported"  # the hook ran
        assert compiled == [], f"{name} {' '.join(args)} compiled what the first runs did not: {compiled}"
