"""The README's main job: seven emulated hours at 100 Hz logged through the pty, timed, beside
the same seven hours simulated straight to a tlog with no link at all (razor-sim), in the same run.

    python benchmarks/seven_hours.py [--hours 7] [--repeat 1]

The logger's run is razor-log --scenario stationary --hours 7 --speed max, the C firmware in the
loop; it must lose nothing. The figures and their goal: docs/benchmarks.md.
"""

import argparse
import json
import os
import subprocess
import sysconfig
import tempfile
import time

import numpy as np


def script(name):
    return os.path.join(sysconfig.get_path("scripts"), name)


def timed(argv):
    t0 = time.perf_counter()
    result = subprocess.run(argv, capture_output=True, text=True)
    elapsed = time.perf_counter() - t0
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed: {result.stderr.strip().splitlines()[-1:]}")
    return elapsed


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=7.0)
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    logged, simulated = [], []
    for k in range(args.repeat):
        with tempfile.TemporaryDirectory(prefix="razor-7h-") as folder:
            out = os.path.join(folder, "log")
            logged.append(timed([script("razor-log"), "--scenario", "stationary", "--hours", str(args.hours),
                                 "--speed", "max", "--out", out]))
            manifest = json.load(open(out + ".json"))
            assert manifest["complete"] and manifest["samples_lost"]["total"] == 0, manifest["samples_lost"]
            received = manifest["samples_received"]
            simulated.append(timed([script("razor-sim"), "--scenario", "stationary", "--seconds", str(args.hours * 3600),
                                    "--out", os.path.join(folder, "sim.tlog")]))
    print(f"{args.hours:g} emulated hours at 100 Hz ({received:,} samples, 0 lost), {args.repeat} run(s)")
    print(f"razor-log --scenario stationary --speed max (C firmware in the loop, pty, logger): "
          f"median {np.median(logged):.1f} s (runs: {', '.join(f'{x:.1f}' for x in logged)})")
    print(f"razor-sim stationary (the same board, no link): median {np.median(simulated):.1f} s")
    print(f"ratio: {np.median(logged) / np.median(simulated):.2f}x")


if __name__ == "__main__":
    main()
