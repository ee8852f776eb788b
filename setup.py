"""Build of the firmware core for the host: the emulated board runs the very C firmware the Razor
M0 runs (firmware/core), on the emulated hardware (firmware_emu/hw), as a shared library loaded
with ctypes (firmware_emu/native.py). Everything else is in pyproject.toml.

Before compiling, two things are generated into the build folder, never committed
(protocol/firmware_tables.py): the MAVLink 2 C headers, by pymavlink's mavgen from the common.xml
pymavlink ships, and the firmware's tables (razor_tables.h/.c) from protocol/params.py,
protocol/sensors.py and protocol/device.py. Two
libraries are built from the same sources: the firmware, and the naive build option
(RAZOR_NAIVE_TIME: time_usec is the 32-bit micros()) that the emulator's `naive` fault runs.

Then the build compiles the packages' modules to bytecode beside their sources (``byte_compile``),
and runs the programs once on small inputs (``FIRST_RUNS``), so that numba's on-disk
cache, beside the sources (an editable install) or in the wheel, holds the kernels they compile:
their first use loads them (docs/benchmarks.md, "First use"). That needs the project's own
dependencies in the build's environment (``setup_requires``, from pyproject.toml).
"""

import concurrent.futures
import contextlib
import glob
import hashlib
import os
import re
import shlex
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import tomllib
import types

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

HERE = os.path.dirname(os.path.abspath(__file__))
SOURCES = sorted(glob.glob("firmware/core/*.c")) + sorted(glob.glob("firmware_emu/hw/*.c"))
INCLUDES = ["firmware/core", "firmware_emu/hw"]
# C11, warnings as errors (the generated MAVLink headers need -Wno-address-of-packed-member)
FLAGS = ["-std=c11", "-O2", "-Wall", "-Wextra", "-Werror", "-Wpedantic", "-Wshadow", "-Wundef",
         "-Wno-address-of-packed-member"]
# The programs' first runs, made by the build (and by tests/warm_up.py) with a temporary folder
# for {d}: every kernel the programs compile, each program's own and every filter's
# (every kind of loop of each, Filter.kinds: razor-view's and razor-log --view's live step among them), into numba's
# cache. In stages, each stage's lanes side by side on the cores, a lane's runs one after another;
# a filter's kinds of kernel ("filters", "NAME:KIND", ...) spread over the lanes to even them out
# (their cold compiles: docs/benchmarks.md, "First use"). numba adds a compiled function to its
# index by reading the index, adding the entry and writing it back, and names the entry's file by
# the first number free in what it read: two processes adding to one function's index at once
# could lose an entry or, worse, write two signatures' code to one file. So in the first runs every
# such addition takes a lock (CACHE_LOCK), and lanes may compile the same functions side by side.
EMULATED_RUNS = (  # the emulator's kernels, the logger's and the noise analysis's: nearly every test's
    ("razor-sim", "--scenario", "thesis", "--seconds", "20", "--out", "{d}/thesis.tlog"),
    ("razor-sim", "--scenario", "stationary", "--seconds", "70", "--out", "{d}/still.tlog"),
    ("razor-log", "--scenario", "stationary", "--speed", "max", "--seconds", "1", "--out", "{d}/log"),
    ("razor-noise", "{d}/still.tlog", "--out", "{d}/noise"),
)
FIRST_RUNS = (
    (EMULATED_RUNS + (("filters", "thesis:evaluate", "mekf:evaluate"),),
     (("filters", "thesis:run", "thesis:step", "mekf:run", "mekf:smooth", "mekf:step"),)),
    (  # then what the programs that run a filter compile of their own
        (("razor-ahrs", "{d}/thesis.tlog"),),
        (("razor-tune", "{d}/thesis.tlog", "--filter", "thesis", "--doe", "--pop", "4", "--gens", "1",
          "--out", "{d}/tune"),),
    ),
)
COMPILE_FILTERS = """import sys
from host.ahrs import FILTERS
for name, kind in (a.split(":") for a in sys.argv[1:]):
    FILTERS[name].compile_seconds(kind)
"""
CACHE_LOCK = """import fcntl, os
import numba.core.caching as caching

def _locked(save):
    def save_locked(self, key, data):
        with open(os.environ["RAZOR_CACHE_LOCK"], "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            save(self, key, data)
    return save_locked

caching.IndexDataCacheFile.save = _locked(caching.IndexDataCacheFile.save)
"""
# What the first runs need not import (each only a program they do not run needs): left out of the
# build's environment, which pip fills with the project's dependencies for them (setup_requires)
NOT_FOR_FIRST_RUNS = ("rerun-sdk", "rosbags")


def _fail(message: str):
    raise SystemExit(f"razor-toolkit: {message}")


def _protocol_module(name: str):
    """A module of protocol/ without running protocol/__init__.py (which needs numba)."""
    if "protocol" not in sys.modules:
        package = types.ModuleType("protocol")
        package.__path__ = [os.path.join(HERE, "protocol")]
        sys.modules["protocol"] = package
    __import__(f"protocol.{name}")
    return sys.modules[f"protocol.{name}"]


def generate(folder: str) -> list[str]:
    """The MAVLink headers and the firmware tables into folder; the C files to compile."""
    tables = _protocol_module("firmware_tables")
    try:
        return tables.generate(folder)
    except tables.GenerateError as exc:
        _fail(str(exc))


def _pyproject() -> dict:
    with open(os.path.join(HERE, "pyproject.toml"), "rb") as f:
        return tomllib.load(f)


def first_runs_need() -> list[str]:
    """The project's dependencies the first runs import (pyproject.toml's, less NOT_FOR_FIRST_RUNS)."""
    return [d for d in _pyproject()["project"]["dependencies"]
            if re.match(r"[A-Za-z0-9_.-]+", d).group(0) not in NOT_FOR_FIRST_RUNS]


def first_run(run: tuple, tree: str, folder: str, env=None) -> subprocess.CompletedProcess:
    """One of FIRST_RUNS with the packages in tree: the program's entry point (pyproject.toml's
    [project.scripts]) in a Python of its own, as its command runs it."""
    name, *args = run
    if name == "filters":
        code = COMPILE_FILTERS
    else:
        module, function = _pyproject()["project"]["scripts"][name].split(":")
        code = f"import sys\nfrom {module} import {function}\nsys.argv[0] = {name!r}\nsys.exit({function}())\n"
    code = CACHE_LOCK + code
    env = dict(os.environ if env is None else env, MPLBACKEND="Agg", RAZOR_CACHE_LOCK=os.path.join(folder, "numba-index.lock"))
    env["PYTHONPATH"] = os.pathsep.join(p for p in (tree, env.get("PYTHONPATH")) if p)  # pip's build keeps its own
    return subprocess.run([sys.executable, "-c", code] + [a.format(d=folder) for a in args], cwd=folder, env=env,
                          stdin=subprocess.DEVNULL, capture_output=True, text=True)


def warm_up(tree: str, stages=FIRST_RUNS, folder=None, env=None) -> list[str]:
    """The stages of FIRST_RUNS with the packages in tree (folder: {d}, a temporary one if None);
    what failed, one line each."""
    if folder is None:
        with tempfile.TemporaryDirectory() as temporary:
            return warm_up(tree, stages, temporary, env)

    def lane(runs) -> list[str]:
        failed = []
        for run in runs:
            done = first_run(run, tree, folder, env)
            if done.returncode:
                last = (done.stderr.strip().splitlines() or ["no message"])[-1]
                failed.append(f"{' '.join(run[:2])}: exit {done.returncode}: {last}")
        return failed

    failed = []
    for stage in stages:
        with concurrent.futures.ThreadPoolExecutor(len(stage)) as pool:
            failed += [line for lines in pool.map(lane, stage) for line in lines]
    return failed


STAMP = os.path.join("host", "__pycache__", "first-runs.sha256")  # in the tree: what the cache was filled from


def _packages() -> list[str]:
    return [p.rstrip("*") for p in _pyproject()["tool"]["setuptools"]["packages"]["find"]["include"]]


def kernels_digest(tree: str) -> str:
    """SHA-256 of the numba that runs and of every Python source of the project's packages in
    tree. numba keys a cached kernel by its own file's content only, not by that of what it
    inlines from other files (host/ahrs/quaternion.py's helpers into a filter's step): a cache
    filled by the first runs holds for exactly the sources it was filled from."""
    from importlib.metadata import version

    digest = hashlib.sha256(f"numba {version('numba')}\n".encode())
    for package in _packages():
        for source in sorted(glob.glob(os.path.join(tree, package, "**", "*.py"), recursive=True)):
            digest.update(os.path.relpath(source, tree).encode() + b"\0")
            with open(source, "rb") as f:
                digest.update(f.read())
    return digest.hexdigest()


def cache_filled(tree: str) -> bool:
    """Whether the first runs filled numba's cache in tree from the sources there now."""
    try:
        with open(os.path.join(tree, STAMP)) as f:
            return f.read().strip() == kernels_digest(tree)
    except OSError:
        return False


def clear_cache(tree: str) -> None:
    """numba's cache files in the project's packages in tree, and the stamp, removed."""
    for package in _packages():
        for path in glob.glob(os.path.join(tree, package, "**", "__pycache__", "*.nb[ic]"), recursive=True):
            os.remove(path)
    with contextlib.suppress(FileNotFoundError):
        os.remove(os.path.join(tree, STAMP))


def mark_filled(tree: str) -> None:
    """The stamp: the cache in tree was filled from the sources there now."""
    os.makedirs(os.path.dirname(os.path.join(tree, STAMP)), exist_ok=True)
    with open(os.path.join(tree, STAMP), "w") as f:
        f.write(kernels_digest(tree) + "\n")


def byte_compile(tree: str) -> None:
    """The packages' modules in tree compiled to bytecode (their __pycache__), as pip compiles a
    wheel's on install but not an editable install's sources: every program's start then loads
    them instead of compiling each module (about 0.1 s a start) where PYTHONDONTWRITEBYTECODE keeps
    Python from writing them itself. A module edited later is compiled from its source again (the
    bytecode records its source's time and size)."""
    import compileall

    for package in _packages():
        if not compileall.compile_dir(os.path.join(tree, package), quiet=1):
            _fail(f"byte-compiling {package} failed (the lines above say where)")


def fill_cache(tree: str) -> list[str]:
    """numba's cache in tree filled by the first runs, from nothing (what an older cache holds may
    be stale: ``kernels_digest``), unless the stamp says it holds these very sources; what
    failed, one line each."""
    if cache_filled(tree):
        return []
    clear_cache(tree)
    failed = warm_up(tree)
    if not failed:
        mark_filled(tree)
    return failed


def _compiler_found(build) -> bool:
    compiler = getattr(build.compiler, "compiler_so", None) or shlex.split(sysconfig.get_config_var("CC") or "cc")
    return shutil.which(compiler[0]) is not None


class BuildFirmware(build_ext):
    def run(self):
        generated = os.path.join(self.build_temp, "firmware-gen")
        tables = generate(generated)
        for ext in self.extensions:
            ext.include_dirs += [generated]
            ext.sources += tables
        super().run()
        tree = HERE if self.inplace else os.path.abspath(self.build_lib)  # inplace: an editable install
        if os.path.exists(os.path.join(tree, "host", "__init__.py")):  # not a bare build_ext
            byte_compile(tree)  # (the first runs' programs load it too)
            failed = fill_cache(tree)
            for line in failed:
                print(f"razor-toolkit: numba's cache not filled by the build ({line}); the programs "
                      "compile their kernels on first use instead", file=sys.stderr)

    def build_extensions(self):
        if not _compiler_found(self):
            _fail("building the emulated board's firmware needs a C compiler and none was found: "
                  "install gcc (Debian/Ubuntu: apt-get install gcc), then pip install again")
        super().build_extensions()

    def build_extension(self, ext):
        base = self.build_temp
        self.build_temp = os.path.join(base, ext.name)  # each variant compiles its own objects
        try:
            super().build_extension(ext)
        finally:
            self.build_temp = base

    def get_export_symbols(self, ext):
        return []  # a library for ctypes, not a Python module


def firmware(name: str, *macros) -> Extension:
    return Extension(name, sources=list(SOURCES), include_dirs=list(INCLUDES),
                     define_macros=list(macros), extra_compile_args=FLAGS, libraries=["m"])


if __name__ == "__main__":  # as pip's build runs it (tests import the functions above)
    setup(
        ext_modules=[firmware("firmware_emu._razor_native"),
                     firmware("firmware_emu._razor_native_naive", ("RAZOR_NAIVE_TIME", "1"))],
        cmdclass={"build_ext": BuildFirmware},
        setup_requires=first_runs_need(),
    )
