"""numba's on-disk cache filled before a pytest-xdist run's workers start (conftest.py runs the
parts side by side and waits): ``python tests/warm_up.py N`` compiles, or on a warm checkout only
loads, part N of PARTS. Without it every worker, and every program the tests start, compiles the
same kernels at the same time on a fresh checkout."""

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
        subprocess.run(script("razor-log") + ["--emulate", "stationary", "--speed", "max", "--seconds", "1",
                                              "--out", out], check=True, capture_output=True)
        Recording.from_tlog(out + ".tlog")


# (filter, kind) as Filter.compile_seconds takes them; the two parts take about as long (some 30 s
# each on a fresh checkout)
PARTS = (
    (programs, ("thesis", "run"), ("thesis", "step"), ("mekf", "step")),
    (("thesis", "evaluate"), ("mekf", "run"), ("mekf", "smooth"), ("mekf", "evaluate")),
)


def main(part: int) -> None:
    from host.ahrs import FILTERS

    for task in PARTS[part]:
        if callable(task):
            task()
        else:
            name, kind = task
            FILTERS[name].compile_seconds(kind)


if __name__ == "__main__":
    main(int(sys.argv[1]))
