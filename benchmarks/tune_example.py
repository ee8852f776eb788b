"""The README's razor-tune example (section 5, thesis EKF, --doe --simulate --validate) as a user
meets it, each run a fresh process, beside an earlier install's razor-tune in the same run,
interleaved: its wall time, its CPU time (user + system, the child's: less moved by a loaded
machine than the wall), the time to its first line on stderr (the plan), the child's peak memory
and the held-out figure (validation overall RMSE, nominal -> tuned). This revision runs twice in
each round: with an empty simulator cache (a first run) and again with the runs the first one
made. Then the simulated training runs alone, in this process (razor-tune's ``simulate_training``):
made, with the cache empty, against copied from it, interleaved.

    python benchmarks/tune_example.py --before /work/wt-base-i34-tune/.venv [--repeat 2]

--before VENV: the environment of the earlier revision (``pip install -e .`` in its worktree).
Both tune the same two recordings, made once by this revision's razor-sim; a warm-up run of each
(--pop 4 --gens 1) fills numba's caches first, and its time is reported apart. The figures:
docs/benchmarks.md.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import re  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import sysconfig  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

EXAMPLE = ["runs/thesis.tlog", "--filter", "thesis", "--doe", "--simulate", "--validate", "runs/other.tlog"]
VALIDATION = re.compile(r"validation other\.tlog: overall RMSE ([\d.]+) \(nominal\) -> ([\d.]+) deg")


def run(argv: list[str], cwd: str, env: dict) -> dict:
    """One program run: wall s, CPU s, s to its first stderr line, peak memory (MB), stdout."""
    start = time.perf_counter()
    proc = subprocess.Popen(argv, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = proc.stderr.readline()
    first_s = time.perf_counter() - start
    err = first + proc.stderr.read()
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({proc.returncode}):\n{err[-2000:]}")
    return {"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime, "first_line_s": first_s,
            "peak_mb": usage.ru_maxrss / 1024, "stdout": out}


def held_out(stdout: str) -> tuple[float, float]:
    found = VALIDATION.search(stdout)
    return float(found.group(1)), float(found.group(2))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", required=True, metavar="VENV", help="the earlier revision's environment")
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    now_bin = sysconfig.get_path("scripts")
    before_bin = os.path.join(args.before, "bin")
    work = tempfile.mkdtemp(prefix="tune-example-")
    cache = os.path.join(work, "cache")
    env = {**os.environ, "RAZOR_CACHE": cache}
    os.makedirs(os.path.join(work, "runs"))
    sim = os.path.join(now_bin, "razor-sim")
    run([sim, "--scenario", "thesis", "--seed", "1", "--out", "runs/thesis.tlog"], work, env)
    run([sim, "--scenario", "heading-wrap", "--sensor", "thesis", "--seed", "2", "--turn-on-bias", "1",
         "--declination", "-8", "--out", "runs/other.tlog"], work, env)
    kinds = {"before": before_bin, "now, first run": now_bin, "now, cache filled": now_bin}
    for label, folder in (("before", before_bin), ("now", now_bin)):
        warm = run([os.path.join(folder, "razor-tune"), *EXAMPLE, "--pop", "4", "--gens", "1", "--out", "warm/"], work, env)
        print(f"warm-up (compile or cache load) {label}: {warm['wall_s']:.1f} s", flush=True)
        shutil.rmtree(os.path.join(work, "warm"))
    rows = {k: [] for k in kinds}
    for r in range(args.repeat):
        for label, folder in kinds.items():
            if label == "now, first run":
                shutil.rmtree(cache, ignore_errors=True)
            out = os.path.join(work, "tuned")
            shutil.rmtree(out, ignore_errors=True)
            result = run([os.path.join(folder, "razor-tune"), *EXAMPLE, "--out", "tuned/"], work, env)
            result["held_out"] = held_out(result["stdout"])
            rows[label].append(result)
            print(f"round {r + 1}, {label}: {result['wall_s']:.1f} s wall, {result['cpu_s']:.1f} s CPU, first line after {result['first_line_s']:.2f} s, "
                  f"{result['peak_mb']:.0f} MB peak; validation {result['held_out'][0]:.4f} -> {result['held_out'][1]:.4f} deg",
                  flush=True)
    base = np.median([x["wall_s"] for x in rows["before"]])
    print(f"\nthe README's razor-tune example, medians of {args.repeat} interleaved rounds "
          f"({os.cpu_count()} cores, python {sys.version.split()[0]}):")
    print("| | wall | CPU | first line | peak memory | validation overall RMSE, nominal -> tuned (deg) | wall, CPU vs before |")
    print("|---|---|---|---|---|---|---|")
    base_cpu = np.median([x["cpu_s"] for x in rows["before"]])
    for label, rs in rows.items():
        wall, cpu = np.median([x["wall_s"] for x in rs]), np.median([x["cpu_s"] for x in rs])
        nominal, tuned = rs[-1]["held_out"]
        print(f"| {label} | {wall:.1f} s | {cpu:.1f} s | {np.median([x['first_line_s'] for x in rs]):.2f} s | "
              f"{np.median([x['peak_mb'] for x in rs]):.0f} MB | {nominal:.4f} -> {tuned:.4f} | "
              f"{base / wall:.2f}x, {base_cpu / cpu:.2f}x |")
    simulated_runs(os.path.join(work, "runs/thesis.tlog"), cache, args.repeat)
    shutil.rmtree(work)


def simulated_runs(training: str, cache: str, repeat: int) -> None:
    """razor-tune --simulate's four runs, made (the cache empty) and copied (the cache filled)."""
    from host.cli.tune import simulate_training
    from host.tuning.pipeline import TuneConfig
    from protocol import Recording

    os.environ["RAZOR_CACHE"] = cache
    config = TuneConfig(filter="thesis", simulate=4)
    board = Recording.from_tlog(training).meta["params"]
    folder = os.path.join(os.path.dirname(training), "simulated")
    times = {"made": [], "copied": []}
    for _ in range(repeat):
        for label in times:
            if label == "made":
                shutil.rmtree(cache, ignore_errors=True)
            t0 = time.perf_counter()
            simulate_training(config, folder, [], board)
            times[label].append(time.perf_counter() - t0)
    made, copied = np.median(times["made"]), np.median(times["copied"])
    print(f"\nthe four simulated training runs (300 s each), median of {repeat}: made {made:.2f} s, "
          f"copied from the cache {copied:.3f} s ({made / copied:.0f}x)")


if __name__ == "__main__":
    main()
