"""Fixtures the whole suite shares: a small synthetic recording, the simulator's recordings built
once per session, and the firmware's ARM image built once per run. Under pytest-xdist a session
is one worker's; the ARM image is shared by the workers too (built by the first, under a lock),
and numba's cache is filled before they start. And the run's order: the slow tests first, so
that the workers share them from the start."""

import copy
import fcntl
import os
import pickle
import shutil
import subprocess
import sys
import tempfile

import pytest

from helpers import made_once, make_recording, run_folder as _run_folder, script


@pytest.fixture
def recording():
    return make_recording()


@pytest.fixture(scope="session")
def simulated():
    """simulated(scenario, duration_s, seed=...) -> (Recording, description): what
    ``simulate(scenario, duration_s, seed=seed)`` returns, simulated once per session for each
    (scenario, duration, seed) and handed out as a copy each time (tests edit theirs)."""
    from firmware_emu.simulate import simulate

    built = {}

    def get(scenario: str, duration_s: float, *, seed: int):
        key = (scenario, float(duration_s), seed)
        if key not in built:
            built[key] = simulate(scenario, duration_s, seed=seed)
        return copy.deepcopy(built[key])
    return get


@pytest.fixture(scope="session")
def thesis_tlog(tmp_path_factory):
    """``razor-sim --scenario thesis --seconds 20 --out R.tlog``: a folder with R.tlog and its manifest R.json,
    to read only (a test that writes beside them links or copies them into a folder of its own).
    Made once for the run (made_once)."""
    def make(folder):
        done = subprocess.run(script("razor-sim") + ["--scenario", "thesis", "--seconds", "20", "--out", str(folder / "R.tlog")],
                              capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        return folder
    return made_once(tmp_path_factory, "thesis_tlog", make)


@pytest.fixture(scope="session")
def arm_image(tmp_path_factory):
    """The firmware cross-compiled for the SAMD21 (firmware_emu.arm.build_image), built once for
    the whole run. Skips without arm-none-eabi-gcc and its newlib, or fails under RAZOR_REQUIRE_ARM."""
    from firmware_emu import arm

    gcc = shutil.which(arm.ARM_GCC)
    newlib = gcc and os.path.isabs(subprocess.run([gcc, "-print-file-name=nano.specs"], capture_output=True,
                                                  text=True).stdout.strip())
    if not newlib:
        if os.environ.get("RAZOR_REQUIRE_ARM"):
            pytest.fail(f"{arm.ARM_GCC} is required here (RAZOR_REQUIRE_ARM)")
        pytest.skip(f"{arm.ARM_GCC} or its newlib is not installed (apt-get install gcc-arm-none-eabi "
                    "libnewlib-arm-none-eabi); CI installs it")
    root = _run_folder(tmp_path_factory)
    built = root / "arm" / "image.pickle"
    with open(root / "arm.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # the other workers wait for the first one's build
        if not built.exists():
            (root / "arm").mkdir(exist_ok=True)
            image = arm.build_image(str(root / "arm"))
            built.write_bytes(pickle.dumps(image))
    return pickle.loads(built.read_bytes())


@pytest.hookimpl(tryfirst=True)  # before -m selects by marker
def pytest_collection_modifyitems(config, items):
    # the slow tests first: xdist hands the first quarter out one test at a time, in turn, so the
    # long ones run side by side from the start instead of one of them last on its own
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


def warm_up(part: str) -> tuple:
    err = tempfile.TemporaryFile()  # not a pipe, which a busy part could fill
    return subprocess.Popen([sys.executable, os.path.join(os.path.dirname(__file__), "warm_up.py"), part],
                            stdout=subprocess.DEVNULL, stderr=err), err


def warmed_up(part: str, proc, err) -> None:
    """Waits for a part of the warm-up; one that failed is reported here (the tests that need its
    kernels fail on their own)."""
    try:
        failed = proc.wait(timeout=900)
    except subprocess.TimeoutExpired:
        proc.kill()
        failed = "timed out"
    if failed:
        err.seek(0)
        print(f"\nnumba's warm-up ({part}) failed ({failed}): {err.read().decode()[-2000:]}", file=sys.stderr)
    err.close()


def pytest_sessionstart(session):
    """Under xdist, the run's controller fills numba's cache (tests/warm_up.py): the programs'
    kernels before the workers start, the filters' beside the first tests, rather than each worker,
    and each program the tests start, compiling the same kernels at once on a fresh checkout."""
    config = session.config
    if getattr(config.option, "numprocesses", None) and not hasattr(config, "workerinput"):
        warmed_up("programs", *warm_up("programs"))
        config._razor_warm = warm_up("filters")


def pytest_sessionfinish(session):
    warm = getattr(session.config, "_razor_warm", None)
    if warm is not None:
        warmed_up("filters", *warm)


def pytest_addoption(parser):
    parser.addoption("--device-port", default=None,
                     help="run tests/device against a real Razor M0 on this port instead of the emulator")
