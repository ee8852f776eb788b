"""numba's on-disk cache for a pytest-xdist run (conftest.py). ``pip install -e`` fills it (setup.py
runs the programs' first runs, FIRST_RUNS), so after an install it is ``fresh`` and nothing is done.
Where it is not (a source of the packages edited since the install, another numba: setup.py's
stamp), the cache is cleared (numba would serve a kernel whose inlined helpers changed in another
file) and the same first runs made:
``python tests/warm_up.py first FOLDER`` the emulated board's, razor-log's and razor-noise's
(EMULATED_RUNS, which nearly every test needs) before the workers start, ``python tests/warm_up.py
rest FOLDER`` the rest beside the first tests (a test's program that needs a filter's kernel
meanwhile waits for it: Filter.compile_seconds takes turns). Without it every worker, and every
program the tests start, would compile the same kernels at the same time."""

import sys

from helpers import REPO, repo_module

WARM_UP_LOCK = "the programs' first runs"  # host.ahrs.filter.one_compiler: one warm-up at a time


def setup_py():
    """setup.py as a module (its FIRST_RUNS, first_run and warm_up)."""
    return repo_module("setup.py", "razor_setup")


def fresh(tree: str = REPO) -> bool:
    """Whether the install's first runs (or this warm-up's) filled numba's cache in the project's
    packages from the sources as they are now, with this numba (setup.py's stamp)."""
    return setup_py().cache_filled(tree)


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
        if part == "first":  # what the cache holds may be stale (setup.kernels_digest): from nothing
            setup.clear_cache(REPO)
        failed = setup.warm_up(REPO, stages, folder)
        if part != "first" and not failed:
            setup.mark_filled(REPO)
    for line in failed:
        print(line, file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))
