"""razor-ahrs and razor-noise on a 7-hour stationary log at 100 Hz (2.52 million samples), as a user
runs them (the installed programs, the process from its start to its end), beside another
revision's in the same run: each program's wall time and peak memory, runs interleaved, medians.
The peak is the process's maximum resident set (its rusage), or, while it has children of its own
(razor-noise draws a figure in a forked copy of itself), the most that the process and its children
hold together, by proportional set size (each shared page counted once: /proc's smaps_rollup, read
every 20 ms while a child lives), whichever is the larger.

    python benchmarks/long_log.py [--tlog REC.tlog] [--base OTHER/.venv/bin/python] [--repeat 3]

Without --tlog the log is made first: the README's main job, razor-log --scenario stationary
--hours 7 --speed max. --base is the Python of another revision's install (a git worktree of the
revision before, with its own venv); without it only this revision runs. Each program runs once
first per revision, not counted: numba's cache loaded (or compiled) then, its time shown apart.
The figures and their goal: docs/benchmarks.md, "Long recordings (issue 34)".
"""

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time

BIN = os.path.dirname(sys.executable)


def children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(c) for c in f.read().split()]
    except OSError:
        return []


def pss_mb(pids: list[int]) -> float:
    """The proportional set size of the processes pids, together (MB); a process that has ended counts 0."""
    total = 0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/smaps_rollup") as f:
                total += int(re.search(r"^Pss:\s+(\d+) kB", f.read(), re.M).group(1))
        except (OSError, AttributeError):
            pass
    return total / 1024


def run(python: str, prog: str, args: list[str], folder: str) -> tuple[float, float]:
    """(wall s, peak MB) of one run of the program razor-PROG that python's install (its revision's)
    has beside it, in folder (not a checkout)."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    t0 = time.perf_counter()
    child = subprocess.Popen([os.path.join(os.path.dirname(python), f"razor-{prog}"), *args], env=env, cwd=folder,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    together = [0.0]  # the most the program and its own children held at once, while it had any
    ended = threading.Event()

    def watch():
        while not ended.wait(0.02):
            if kids := children(child.pid):
                together[0] = max(together[0], pss_mb([child.pid, *kids]))

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    _, status, usage = os.wait4(child.pid, 0)
    wall = time.perf_counter() - t0
    ended.set()
    watcher.join()
    child.returncode = os.waitstatus_to_exitcode(status)
    if child.returncode:
        raise subprocess.CalledProcessError(child.returncode, child.args)
    return wall, max(usage.ru_maxrss / 1024, together[0])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tlog", help="the 7-hour log (default: made with razor-log)")
    ap.add_argument("--base", help="the Python of another revision's install, run beside this one")
    ap.add_argument("--repeat", type=int, default=3, help="counted runs of each program (default: 3)")
    args = ap.parse_args()
    folder = tempfile.mkdtemp(prefix="razor-long-log-")
    tlog = None if args.tlog is None else os.path.abspath(args.tlog)
    if tlog is None:
        tlog = os.path.join(folder, "stationary.tlog")
        subprocess.run([os.path.join(BIN, "razor-log"), "--scenario", "stationary", "--speed", "max",
                        "--hours", "7", "--out", tlog[:-5]], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sides = {"this revision": sys.executable, **({"base": args.base} if args.base else {})}
    programs = {"ahrs": [tlog], "noise": [tlog, "--out", os.path.join(folder, "noise")]}
    first = {(side, prog): run(python, prog, argv, folder)[0]
             for prog, argv in programs.items() for side, python in sides.items()}
    walls = {key: [] for key in first}
    peaks = {key: [] for key in first}
    for _ in range(args.repeat):
        for prog, argv in programs.items():
            for side, python in sides.items():  # interleaved: each side meets the same machine
                wall, peak = run(python, prog, argv, folder)
                walls[side, prog].append(wall)
                peaks[side, prog].append(peak)
    print(f"{os.path.basename(tlog)}, {os.path.getsize(tlog) / 1e6:.0f} MB; {args.repeat} runs each, interleaved")
    print(f"{'program':12s} {'revision':14s} {'wall (median)':>14s} {'runs (s)':>22s} {'peak (max)':>11s} "
          f"{'first run':>10s}")
    for (side, prog), w in walls.items():
        print(f"razor-{prog:6s} {side:14s} {statistics.median(w):12.2f} s {', '.join(f'{x:.2f}' for x in w):>22s} "
              f"{max(peaks[side, prog]):8.0f} MB {first[side, prog]:8.2f} s")
    if args.base:
        for prog in programs:
            new, old = (statistics.median(walls[side, prog]) for side in sides)
            print(f"razor-{prog}: wall {old / new:.2f}x faster, peak {max(peaks['base', prog]) / max(peaks['this revision', prog]):.2f}x "
                  "smaller than the base")


if __name__ == "__main__":
    main()
