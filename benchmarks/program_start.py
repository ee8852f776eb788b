"""How long each program takes to say something and end: its --help, and its one line for a
recording that is not there, beside another revision's source tree in the same run (each program's
entry point in a Python of its own, as its command runs it; runs interleaved; medians).

    python benchmarks/program_start.py --base-tree OTHER_CHECKOUT [--repeat 7]

OTHER_CHECKOUT is a checkout of the revision before (git worktree), its modules compiled to
bytecode (python -m compileall host protocol firmware_emu) as an install compiles them; it runs
with this environment's packages. Also says whether the program imported numba. The figures:
docs/benchmarks.md, "Program starts (issue 34)".
"""

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CODE = ("import atexit, os, sys\nsys.argv[0] = {name!r}\n"
        "def said():\n    print('numba' in sys.modules, file=sys.stderr)\n"
        "atexit.register(said)\n_exit = os._exit\n"
        "os._exit = lambda code: (said(), _exit(code))  # (the programs that end by os._exit)\n"
        "from {module} import {function}\nsys.exit({function}())\n")
MISSING = "/nonexistent/recording.tlog"
CASES = {  # program: (--help, the one line for a missing recording)
    "razor-log": (["--help"], ["--resume", MISSING]),
    "razor-emu": (["--help"], ["--replay", MISSING]),
    "razor-sim": (["--help"], ["--scenario", "stationary", "--noise", MISSING, "--out", "x.tlog"]),
    "razor-noise": (["--help"], [MISSING, "--out", "noise"]),
    "razor-ahrs": (["--help"], [MISSING]),
    "razor-tune": (["--help"], [MISSING, "--out", "tune"]),
    "razor-view": (["--help"], [MISSING]),
    "razor-export": (["--help"], [MISSING, "--rosbag2", "bag"]),
}


def entry_points() -> dict:
    with open(os.path.join(HERE, "pyproject.toml"), "rb") as f:
        return tomllib.load(f)["project"]["scripts"]


def run(tree: str, name: str, args: list[str], folder: str) -> tuple[float, bool]:
    module, function = entry_points()[name].split(":")
    code = CODE.format(name=name, module=module, function=function)
    env = dict(os.environ, PYTHONPATH=tree)
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", code, *args], cwd=folder, env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    lines = done.stderr.strip().splitlines()
    return wall, bool(lines) and lines[-1] == "True"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base-tree", help="a checkout of another revision, run beside this one")
    ap.add_argument("--repeat", type=int, default=7, help="runs of each case (default: 7)")
    args = ap.parse_args()
    folder = tempfile.mkdtemp(prefix="razor-start-")
    sides = {"this revision": HERE, **({"base": os.path.abspath(args.base_tree)} if args.base_tree else {})}
    walls = {(side, name, kind): [] for side in sides for name in CASES for kind in ("help", "missing")}
    numba = {}
    for _ in range(args.repeat):
        for name, cases in CASES.items():
            for kind, case in zip(("help", "missing"), cases):
                for side, tree in sides.items():  # interleaved: each side meets the same machine
                    wall, numba[side, name, kind] = run(tree, name, case, folder)
                    walls[side, name, kind].append(wall)
    print(f"{args.repeat} runs each, interleaved; median wall time (s), and whether numba was imported")
    print(f"{'program':13s} {'case':8s} " + " ".join(f"{side:>20s}" for side in sides) + ("  ratio" if len(sides) > 1 else ""))
    ratios = []
    for name in CASES:
        for kind in ("help", "missing"):
            medians = [statistics.median(walls[side, name, kind]) for side in sides]
            cells = " ".join(f"{m:12.2f} ({'numba' if numba[side, name, kind] else 'no numba'})".rjust(20)
                             for m, side in zip(medians, sides))
            ratio = medians[-1] / medians[0] if len(sides) > 1 else None
            if ratio:
                ratios.append(ratio)
            print(f"{name:13s} {kind:8s} {cells}" + (f"  {ratio:5.2f}x" if ratio else ""))
    if ratios:
        print(f"median ratio {statistics.median(ratios):.2f}x")


if __name__ == "__main__":
    main()
