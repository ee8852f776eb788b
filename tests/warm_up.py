"""numba's on-disk cache for a pytest-xdist run (conftest.py). ``pip install -e`` fills it (setup.py
runs the programs' first runs, FIRST_RUNS), so after an install it is ``fresh`` and nothing is done.
Where it is not (a kernel's source edited since the install, another numba), the same first runs:
``python tests/warm_up.py first FOLDER`` the emulated board's, razor-log's and razor-noise's
(EMULATED_RUNS, which nearly every test needs) before the workers start, ``python tests/warm_up.py
rest FOLDER`` the rest beside the first tests (a test's program that needs a filter's kernel
meanwhile waits for it: Filter.compile_seconds takes turns). Without it every worker, and every
program the tests start, would compile the same kernels at the same time."""

import glob
import hashlib
import importlib.util
import os
import pickle
import sys

from helpers import REPO

WARM_UP_LOCK = "the programs' first runs"  # host.ahrs.filter.one_compiler: one warm-up at a time


def setup_py():
    """setup.py as a module (its FIRST_RUNS, first_run and warm_up)."""
    spec = importlib.util.spec_from_file_location("razor_setup", os.path.join(REPO, "setup.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def fresh(tree: str = REPO) -> bool:
    """Whether numba's cache in the project's packages holds something, every index of it written
    by this numba for its source file as it is now (numba's index: its version, then the source's
    SHA-256 and the entries; an index of another form counts as not fresh)."""
    import numba

    packages = [p.rstrip("*") for p in setup_py()._pyproject()["tool"]["setuptools"]["packages"]["find"]["include"]]
    indexes = [i for p in packages for i in glob.glob(os.path.join(tree, p, "**", "__pycache__", "*.nbi"), recursive=True)]
    for index in indexes:
        source = os.path.join(os.path.dirname(os.path.dirname(index)), os.path.basename(index).split(".")[0] + ".py")
        try:
            with open(index, "rb") as f:
                if pickle.load(f) != numba.__version__:
                    return False
                stamp = pickle.loads(f.read())[0]
            with open(source, "rb") as f:
                if stamp != hashlib.sha256(f.read()).digest():
                    return False
        except (OSError, pickle.UnpicklingError, EOFError, TypeError, IndexError):
            return False
    return bool(indexes)


def main(part: str, folder: str) -> int:
    from host.ahrs.filter import one_compiler

    setup = setup_py()
    emulated = setup.EMULATED_RUNS
    if part == "first":
        stages = ((emulated,),)
    else:  # the first stage without them, then the others
        stages = (tuple(lane[len(emulated):] if lane[:len(emulated)] == emulated else lane
                        for lane in setup.FIRST_RUNS[0]),) + setup.FIRST_RUNS[1:]
    with one_compiler(WARM_UP_LOCK):
        failed = setup.warm_up(REPO, stages, folder)
    for line in failed:
        print(line, file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))
