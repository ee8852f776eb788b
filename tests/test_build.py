"""Building the firmware for the host: what the generated C tables hold, and a build that cannot
work (no C compiler, mavgen failing) stopping with one line that says why."""

import os
import subprocess
import sys

import numpy as np
import pytest

from helpers import REPO, repo_module
from protocol import firmware_tables, params, sensors



def test_the_c_tables_are_generated_from_the_python_declarations(tmp_path):
    header, source = (open(p).read() for p in firmware_tables.write(str(tmp_path)))
    assert f"#define RAZOR_PARAM_COUNT {len(params.PARAMS)}" in header
    for i, p in enumerate(params.PARAMS):
        assert f"RAZOR_P_{p.name} = {i}" in header and f'"{p.name}"' in source
    for fsr in sensors.GYRO_LSB_PER_DPS:  # read back as the very same float protocol.sensors uses
        assert repr(float(np.float32(sensors.gyro_scale(fsr)))) + "f" in source
    assert repr(sensors.MAG_UT_PER_LSB[16]) in header


def test_a_build_without_a_c_compiler_says_what_to_install(tmp_path):
    env = dict(os.environ, CC=str(tmp_path / "no-such-cc"))
    result = subprocess.run([sys.executable, "setup.py", "-q", "build_ext", "--build-temp",
                             str(tmp_path / "temp"), "--build-lib", str(tmp_path / "lib")],
                            cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode != 0
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("razor-toolkit: building the emulated board's firmware needs a C compiler")
    assert "apt-get install gcc" in last and "Traceback" not in result.stderr


def test_a_failing_mavgen_stops_the_build_with_one_line(tmp_path, monkeypatch):
    setup = repo_module("setup.py", "razor_setup")
    from pymavlink.generator import mavgen

    def broken(opts, args):
        raise OSError("no space left on device")

    monkeypatch.setattr(mavgen, "mavgen", broken)
    with pytest.raises(SystemExit) as exc:
        setup.generate(str(tmp_path))  # the build's one line
    assert str(exc.value).startswith("razor-toolkit: mavgen could not generate the MAVLink C headers")
    assert str(exc.value).endswith("no space left on device")


def test_a_firmware_built_from_other_tables_is_refused(monkeypatch):
    """An editable install whose protocol tables were edited since the build: one line, rebuild."""
    from firmware_emu import native
    from protocol import RazorError

    native.library()  # the built one agrees with the tables as they are
    monkeypatch.setattr(native, "_LIBRARIES", {})
    monkeypatch.setattr(firmware_tables, "digest", lambda: "0" * 64)
    with pytest.raises(RazorError, match="built from other tables.*pip install -e . again"):
        native.library()
