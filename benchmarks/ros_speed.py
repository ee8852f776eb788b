"""An hour at 100 Hz (360,000 samples, magnetometer and temperature fresh every sample, with truth:
four messages a sample) through ``razor-export --rosbag2`` and back through ``razor-import rosbag2``,
each timed as a user runs it (the program's whole wall time, its start-up included), median of
--repeat; then the round trip checked (the same samples, float32 exact, and the same device times).

    python benchmarks/ros_speed.py [--hours 1] [--repeat 3] [--storage mcap] [--out DIR]

The figures and their goal (under 10 s each): docs/ros.md, docs/benchmarks.md.
"""

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

from common import stationary_recording
from protocol import Recording


def timed(cmd) -> float:
    start = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--storage", choices=["mcap", "sqlite3"], default="mcap")
    ap.add_argument("--out", help="folder for the files (default: a temporary one)")
    args = ap.parse_args()
    folder = args.out or tempfile.mkdtemp(prefix="razor-ros-")
    os.makedirs(folder, exist_ok=True)
    rec = stationary_recording(hours=args.hours)
    rec.truth_q = np.tile([1.0, 0.0, 0.0, 0.0], (len(rec), 1))
    tlog, bag, back = (os.path.join(folder, name) for name in ("hour.tlog", "hour_bag", "back.tlog"))
    rec.to_tlog(tlog, start_host_usec=1_766_000_000_000_000)
    bin_dir = os.path.dirname(sys.executable)
    export = [os.path.join(bin_dir, "razor-export"), tlog, "--rosbag2", bag, "--storage", args.storage, "--force"]
    imports = [os.path.join(bin_dir, "razor-import"), "rosbag2", bag, "--out", back, "--force"]
    times = {"export": [], "import": []}
    for _ in range(args.repeat):
        times["export"].append(timed(export))
        times["import"].append(timed(imports))
    a, b = Recording.from_tlog(tlog, float32=True), Recording.from_tlog(back, float32=True)
    same = all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("time_usec", "gyro", "accel", "mag", "temperature"))
    size = sum(os.path.getsize(os.path.join(bag, f)) for f in os.listdir(bag))
    print(f"{len(rec):,} samples ({args.hours:g} h at 100 Hz), {args.storage}, bag {size / 2**20:.0f} MiB; "
          f"load average {os.getloadavg()[0]:.1f}")
    for what, t in times.items():
        print(f"razor-{what}: median {np.median(t):.2f} s (runs: {', '.join(f'{x:.2f}' for x in t)})")
    print(f"round trip: samples and device times {'the same' if same else 'DIFFER'}")
    if not args.out:
        shutil.rmtree(folder)


if __name__ == "__main__":
    main()
