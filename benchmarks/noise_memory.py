"""razor-noise on a 7-hour stationary log at 100 Hz (2.52 million samples), as a user runs it: its
peak memory (the child process's maximum resident set) and its wall time, each of --repeat runs.

    python benchmarks/noise_memory.py [--hours 7] [--repeat 3]

The log is the README's main job, razor-log --scenario stationary --hours 7 --speed max. The
figures and their goal: docs/benchmarks.md.
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time

BIN = os.path.dirname(sys.executable)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=7.0, help="hours of samples (default: 7)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of razor-noise (default: 3)")
    args = ap.parse_args()
    folder = tempfile.mkdtemp(prefix="razor-noise-memory-")
    tlog = os.path.join(folder, "stationary.tlog")
    subprocess.run([os.path.join(BIN, "razor-log"), "--scenario", "stationary", "--speed", "max",
                    "--hours", str(args.hours), "--out", tlog[:-5]], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    peaks, walls = [], []
    # razor-noise's own main in a child that reports its peak resident set as it exits
    child = ("import resource, sys\nfrom host.cli.noise import main\ntry:\n    code = main(sys.argv[1:])\n"
             "finally:\n    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\n"
             "sys.exit(code)")
    for k in range(args.repeat):
        t0 = time.perf_counter()
        run = subprocess.run([sys.executable, "-c", child, tlog, "--out", os.path.join(folder, f"out{k}")],
                             check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        walls.append(time.perf_counter() - t0)
        peaks.append(int(run.stderr.split()[-1]) / 1024)
    print(f"razor-noise, {args.hours:g} h at 100 Hz: peak memory {max(peaks):,.0f} MB "
          f"(goal < 1,024 MB), wall time median {sorted(walls)[len(walls) // 2]:.1f} s "
          f"(runs {', '.join(f'{w:.1f}' for w in walls)} s)")


if __name__ == "__main__":
    main()
