"""First use after a fresh install (issue 34, item 1): the install's time, then the first run of
razor-sim, razor-ahrs, razor-log and razor-noise, for two revisions side by side, each exported
from git into a folder of its own with a fresh virtual environment and ``pip install -e``, the
revisions interleaved round by round; with --wheel, also a plain ``pip install`` (not editable)
of the newer one. Wall time, CPU time and peak memory (ru_maxrss) of each child.

    python benchmarks/first_use.py [--base 70bf987] [--new HEAD] [--rounds 1] [--wheel]

The runs, in each fresh install: razor-sim --scenario thesis --seconds 500 (its first run), then
razor-ahrs on it, razor-log --scenario stationary --speed max --seconds 60, razor-sim --scenario
stationary --seconds 120 and razor-noise on that; then razor-ahrs and razor-noise again, which
compile nothing in either revision. The figures: docs/benchmarks.md, "First use".
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIRST_USE = (
    ("razor-sim", "--scenario", "thesis", "--seconds", "500", "--out", "thesis.tlog"),
    ("razor-ahrs", "thesis.tlog"),
    ("razor-log", "--scenario", "stationary", "--speed", "max", "--seconds", "60", "--out", "log"),
    ("razor-sim", "--scenario", "stationary", "--seconds", "120", "--out", "still.tlog"),
    ("razor-noise", "still.tlog", "--out", "noise"),
    ("razor-ahrs", "thesis.tlog"),  # a second run: what the first's would be with nothing compiled
    ("razor-noise", "still.tlog", "--out", "noise2"),
)


def timed(argv, cwd, env=None) -> tuple[float, float, float]:
    """(wall s, CPU s, peak MB) of one child, which must succeed."""
    start = time.perf_counter()
    with open(os.path.join(cwd, "log.txt"), "a") as log:
        proc = subprocess.Popen(argv, cwd=cwd, env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    if status:
        raise SystemExit(f"first_use: {' '.join(argv[:3])} failed ({status}): see {cwd}/log.txt")
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024


def one_install(rev: str, folder: str, editable: bool) -> dict:
    """rev exported into folder/src, installed into folder/venv, then FIRST_USE in folder/work."""
    src, venv, work = (os.path.join(folder, p) for p in ("src", "venv", "work"))
    os.makedirs(src)
    os.makedirs(work)
    subprocess.run(f"git -C {REPO} archive {rev} | tar -x -C {src}", shell=True, check=True)
    subprocess.run([sys.executable, "-m", "venv", venv], check=True)
    env = dict(os.environ, PATH=os.path.join(venv, "bin") + os.pathsep + os.environ["PATH"], VIRTUAL_ENV=venv)
    env.pop("PYTHONPATH", None)
    figures = {"install": timed([os.path.join(venv, "bin", "pip"), "install", "-q"] + (["-e"] if editable else [])
                                + [src], work, env)}
    for run in FIRST_USE:
        key = run[0] if run[0] not in figures else f"{run[0]} (again)"
        figures[key] = timed([os.path.join(venv, "bin", run[0])] + list(run[1:]), work, env)
    return figures


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="70bf987", help="the revision before (default 70bf987)")
    ap.add_argument("--new", default="HEAD", help="the revision measured (default HEAD)")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--wheel", action="store_true", help="also the new revision as a plain pip install")
    ap.add_argument("--keep", action="store_true", help="keep the folders (their log.txt)")
    args = ap.parse_args()
    variants = [("base -e", args.base, True), ("new -e", args.new, True)] + ([("new wheel", args.new, False)]
                                                                           if args.wheel else [])
    results = {name: [] for name, _, _ in variants}
    root = tempfile.mkdtemp(prefix="first_use-")
    for r in range(args.rounds):
        for name, rev, editable in (variants if r % 2 == 0 else variants[::-1]):
            folder = os.path.join(root, f"{name.replace(' ', '_')}-{r}")
            results[name].append(one_install(rev, folder, editable))
            print(f"round {r + 1}, {name}: " + ", ".join(f"{k} {w:.1f} s" for k, (w, _, _) in results[name][-1].items()),
                  flush=True)
            if not args.keep:
                subprocess.run(["rm", "-rf", folder], check=True)
    print(f"\nmedians over {args.rounds} round(s): wall s / CPU s / peak MB  (load {os.getloadavg()[0]:.1f} at the end)")
    steps = list(results[variants[0][0]][0])
    print(f"{'step':18s}" + "".join(f"{name:>24s}" for name, _, _ in variants) + f"{'new/base':>10s}")
    for step in steps:
        med = {name: [statistics.median(f[step][i] for f in results[name]) for i in range(3)] for name, _, _ in variants}
        print(f"{step:18s}" + "".join(f"{w:9.1f} {c:6.1f} {m:6.0f}  " for w, c, m in med.values())
              + f"{med['new -e'][0] / med['base -e'][0]:9.2f}x")
    if args.keep:
        print(f"folders kept in {root}")
    else:
        os.rmdir(root)


if __name__ == "__main__":
    main()
