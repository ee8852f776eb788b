"""The Arduino sketch (firmware/razor_m0) built by Arduino's own build, as the README tells a user
to: the core and the generated sources handed over as two libraries, Arduino's library discovery
finding both from the sketch's includes, and everything compiled with warnings as errors and
linked. The Arduino SAMD core itself is a stand-in (tests/data/arduino_standin): the real one is in
no registry CI reaches; docs/firmware.md says what was checked against it."""

import os
import shutil
import struct
import subprocess

import pytest

from helpers import made_once
from protocol import firmware_tables

pytestmark = pytest.mark.arm

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STANDIN = os.path.join(ROOT, "tests", "data", "arduino_standin")


@pytest.fixture(scope="module")
def builder():
    missing = [tool for tool in ("arduino-builder", "arm-none-eabi-gcc", "arm-none-eabi-g++", "arm-none-eabi-nm",
                                 "arm-none-eabi-objcopy")
               if shutil.which(tool) is None]
    if missing:
        if os.environ.get("RAZOR_REQUIRE_ARM"):
            pytest.fail(f"{', '.join(missing)} required here (RAZOR_REQUIRE_ARM)")
        pytest.skip(f"{', '.join(missing)} not installed (apt-get install arduino-builder "
                    "gcc-arm-none-eabi libnewlib-arm-none-eabi); CI installs them")
    return shutil.which("arduino-builder")


def build(builder, tmp_path, sketch):
    libraries = tmp_path / "libraries"
    shutil.copytree(os.path.join(ROOT, "firmware", "core"), libraries / "core")
    firmware_tables.generate(str(libraries / "razor-generated"))
    out = tmp_path / "build"
    out.mkdir()
    return subprocess.run(
        [builder, "-compile", "-verbose", "-warnings", "all", "-hardware", STANDIN, "-tools", "/usr/bin",
         "-fqbn", "stand-in:samd:razor",
         "-libraries", str(libraries), "-build-path", str(out), str(sketch)],
        capture_output=True, text=True, timeout=600), out


@pytest.fixture(scope="module")
def sketch(builder, tmp_path_factory):
    """The sketch as the README builds it, once for the run (made_once) for the tests that read its
    build: (result, build folder)."""
    return made_once(tmp_path_factory, "sketch",
                     lambda folder: build(builder, folder, os.path.join(ROOT, "firmware", "razor_m0", "razor_m0.ino")))


def test_the_sketch_builds_with_arduinos_library_discovery(sketch):
    result, out = sketch
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Using library core" in result.stdout and "Using library razor-generated" in result.stdout
    assert (out / "razor_m0.ino.elf").stat().st_size > 0
    # every file of the sketch and the core compiled with warnings as errors (arduino-builder
    # takes the flags of its -warnings level: without one, none at all)
    compiles = [line for line in result.stdout.splitlines() if " -c " in line and '-o "/dev/null"' not in line]
    compiled = {os.path.basename(line.split('"')[-4]) for line in compiles}
    assert {"board.c", "nvm.c", "hal_arduino.cpp", "razor.c", "settings.c", "imu.c"} <= compiled
    assert all("-Werror" in line for line in compiles)


def test_without_the_generated_header_named_the_discovery_fails(builder, tmp_path):
    """What the sketch's include of razor_tables.h is for: Arduino finds a library only by a header
    at its top level, never by "common/mavlink.h"."""
    sketch = tmp_path / "razor_m0"
    shutil.copytree(os.path.join(ROOT, "firmware", "razor_m0"), sketch)
    ino = sketch / "razor_m0.ino"
    ino.write_text("".join(line for line in ino.read_text().splitlines(True) if "razor_tables.h" not in line))
    result, _ = build(builder, tmp_path, ino)
    assert result.returncode != 0
    assert "common/mavlink.h: No such file or directory" in result.stdout + result.stderr


def test_the_sketchs_interrupt_handlers_take_their_slots_in_the_exception_table(sketch, tmp_path):
    """board.c's NMI_Handler (the MPU-9250's INT line) and i2c_sercom.c's SERCOM3_Handler (the I2C
    master) replace the core's weak aliases of Dummy_Handler, as they must on the real core: one
    compiled as C++ (a mangled name) or misspelt would leave Dummy_Handler in its slot, and the
    board would hang at its first interrupt. Slots: the NMI 2, SERCOM3 16 + 12."""
    result, out = sketch
    assert result.returncode == 0, result.stdout + result.stderr
    elf = str(out / "razor_m0.ino.elf")
    nm = subprocess.run(["arm-none-eabi-nm", elf], capture_output=True, text=True, check=True).stdout
    symbols = {fields[2]: (fields[1], int(fields[0], 16)) for fields in map(str.split, nm.splitlines())
               if len(fields) == 3}
    table = tmp_path / "isr_vector.bin"
    subprocess.run(["arm-none-eabi-objcopy", "-O", "binary", "-j", ".isr_vector", elf, str(table)], check=True)
    words = table.read_bytes()
    slots = struct.unpack(f"<{len(words) // 4}I", words)
    for handler, slot in (("NMI_Handler", 2), ("SERCOM3_Handler", 16 + 12)):
        kind, address = symbols[handler]
        assert kind == "T", f"{handler} is the core's weak alias ({kind})"
        assert slots[slot] == address | 1, handler  # a Thumb function's address
