"""The emulator's firmware under AddressSanitizer and UndefinedBehaviorSanitizer
(scripts/sanitized_tests.py): a short pass of the tests that send the board hostile input. The
whole emulator session under the sanitizers, and what it found: docs/firmware.md, "Sanitizers"."""

import os
import subprocess
import sys

import pytest

from helpers import REPO, repo_module

pytestmark = pytest.mark.arm

HOSTILE = ["tests/test_firmware.py", "-k", "garbage or hostile or accepts_exactly or longer_than or reboot"]



@pytest.mark.slow
def test_the_hostile_input_tests_pass_on_the_sanitized_firmware(tmp_path):
    script = repo_module(os.path.join("scripts", "sanitized_tests.py"), "razor_sanitized")
    preload = script.runtime()
    if preload is None:
        pytest.skip("gcc has no libasan/libubsan here")
    script.build(str(tmp_path))
    result = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *HOSTILE], cwd=REPO,
                            env=script.environment(str(tmp_path), preload), capture_output=True, text=True,
                            timeout=900)
    report = (result.stdout + result.stderr)[-3000:]
    assert result.returncode == 0 and "passed" in result.stdout, report
    assert "runtime error" not in report and "AddressSanitizer" not in report, report
