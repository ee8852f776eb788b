#!/usr/bin/env python3
"""Run emulator tests on the firmware built with AddressSanitizer and UndefinedBehaviorSanitizer.

    python scripts/sanitized_tests.py [--build DIR] [PYTEST ARGS ...]
    (default: tests/test_firmware.py tests/test_emulator.py)

It builds the emulator's two firmware libraries (setup.py, the same sources and warnings) with
gcc's -fsanitize=address,undefined (no recovery: the first report ends the run) into DIR
(default build/sanitized), then runs pytest with them in place of the installed ones
(RAZOR_NATIVE_DIR, firmware_emu/native.py) and gcc's libasan and libubsan preloaded into Python
(a library loaded by ctypes cannot bring its own ASan runtime). Leak checking is off: Python's
own allocations would be reported. The exit status is pytest's; a sanitizer's report ends the
process with a stack trace. docs/firmware.md, "Sanitizers", has the results.
"""

import os
import subprocess
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SANITIZE = "-fsanitize=address,undefined"
CFLAGS = f"{SANITIZE} -fno-sanitize-recover=all -fno-omit-frame-pointer -g"
DEFAULT_TESTS = ["tests/test_firmware.py", "tests/test_emulator.py"]


def runtime() -> list[str] | None:
    """gcc's sanitizer runtimes, to preload; None when gcc has none."""
    paths = []
    for name in ("libasan.so", "libubsan.so"):
        found = subprocess.run(["gcc", f"-print-file-name={name}"], capture_output=True, text=True).stdout.strip()
        if not os.path.isabs(found):
            return None
        paths.append(found)
    return paths


def build(folder: str) -> None:
    """The sanitized libraries into folder (the files native.py looks for, by name)."""
    env = dict(os.environ, CFLAGS=CFLAGS, LDFLAGS=SANITIZE)
    subprocess.run([sys.executable, "setup.py", "-q", "build_ext", "--build-temp", os.path.join(folder, "temp"),
                    "--build-lib", folder], cwd=REPO, env=env, check=True, capture_output=True)


def environment(folder: str, preload: list[str]) -> dict:
    libs = os.path.join(folder, "firmware_emu")
    return dict(os.environ, RAZOR_NATIVE_DIR=libs, LD_PRELOAD=":".join(preload),
                ASAN_OPTIONS="detect_leaks=0:abort_on_error=1",
                UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1")


def main(argv=None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    folder = os.path.join(REPO, "build", "sanitized")
    if args[:1] == ["--build"]:
        folder, args = os.path.abspath(args[1]), args[2:]
    preload = runtime()
    if preload is None:
        print("sanitized_tests: gcc has no libasan/libubsan here (Debian: apt-get install gcc)", file=sys.stderr)
        return 2
    build(folder)
    tests = args or DEFAULT_TESTS
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *tests], cwd=REPO,
                          env=environment(folder, preload)).returncode


if __name__ == "__main__":
    sys.exit(main())
