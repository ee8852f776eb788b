"""Build of the firmware core for the host: the emulated board runs the very C firmware the Razor
M0 runs (firmware/core), on the emulated hardware (firmware_emu/hw), as a shared library loaded
with ctypes (firmware_emu/native.py). Everything else is in pyproject.toml.

Before compiling, two things are generated into the build folder, never committed
(protocol/firmware_tables.py): the MAVLink 2 C headers, by pymavlink's mavgen from the common.xml
pymavlink ships, and the firmware's tables (razor_tables.h/.c) from protocol/params.py,
protocol/sensors.py and protocol/device.py. Two
libraries are built from the same sources: the firmware, and the naive build option
(RAZOR_NAIVE_TIME: time_usec is the 32-bit micros()) that the emulator's `naive` fault runs.
"""

import glob
import os
import shlex
import shutil
import sys
import sysconfig
import types

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

HERE = os.path.dirname(os.path.abspath(__file__))
SOURCES = sorted(glob.glob("firmware/core/*.c")) + sorted(glob.glob("firmware_emu/hw/*.c"))
INCLUDES = ["firmware/core", "firmware_emu/hw"]
# C11, warnings as errors (the generated MAVLink headers need -Wno-address-of-packed-member)
FLAGS = ["-std=c11", "-O2", "-Wall", "-Wextra", "-Werror", "-Wpedantic", "-Wshadow", "-Wundef",
         "-Wno-address-of-packed-member"]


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
    )
