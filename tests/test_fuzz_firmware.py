"""The firmware core's input path under libFuzzer (firmware/fuzz/): a short, time-boxed pass in CI
(the ten-minute run and its results: docs/firmware.md, "Fuzzing the input path"). clang is needed;
CI installs it, and under RAZOR_REQUIRE_ARM the test fails rather than skips without it."""

import glob
import os

import pytest

from helpers import repo_module

pytestmark = pytest.mark.arm

SECONDS = 30



@pytest.mark.slow
def test_the_firmware_input_path_survives_a_short_fuzzing_pass(tmp_path):
    fuzz = repo_module(os.path.join("firmware", "fuzz", "build.py"), "razor_fuzz_build")
    if fuzz.clang() is None:
        if os.environ.get("RAZOR_REQUIRE_ARM"):
            pytest.fail("clang is required here (RAZOR_REQUIRE_ARM)")
        pytest.skip("clang is not installed (apt-get install clang); CI installs it")
    target = fuzz.build(str(tmp_path))
    fuzz.seeds(str(tmp_path / "seeds"))
    status = fuzz.run(target, str(tmp_path), SECONDS)
    found = [p for kind in ("crash", "leak", "timeout", "oom") for p in glob.glob(str(tmp_path / f"{kind}-*"))]
    assert status == 0 and not found, f"libFuzzer found {found} (exit {status}): replay with {target} FILE"
