"""numba's on-disk cache filled for a pytest-xdist run (conftest.py): ``python tests/warm_up.py
programs`` compiles (or on a warm checkout only loads) what razor-log and the emulator run, which
nearly every test needs, before the workers start; ``python tests/warm_up.py filters`` the filters'
kernels, beside the first tests (a test's program that needs a kernel meanwhile waits for it:
Filter.compile_seconds takes turns). Without it every worker, and every program the tests start,
compiles the same kernels at the same time on a fresh checkout."""

import subprocess
import sys
import tempfile

from helpers import script


def programs():
    """razor-log and its emulated board, one emulated second: the stream decoder, the accounting,
    the tlog's writer and reader."""
    from protocol import Recording

    with tempfile.TemporaryDirectory() as folder:
        out = f"{folder}/warm"
        subprocess.run(script("razor-log") + ["--scenario", "stationary", "--speed", "max", "--seconds", "1",
                                              "--out", out], check=True, capture_output=True)
        Recording.from_tlog(out + ".tlog")


def filters():
    from host.ahrs import FILTERS

    for f in FILTERS.values():
        for kind in ("run", "smooth", "evaluate", "step"):
            if kind != "smooth" or f.smoother() is not None:  # the MEKF's
                f.compile_seconds(kind)


if __name__ == "__main__":
    {"programs": programs, "filters": filters}[sys.argv[1]]()
