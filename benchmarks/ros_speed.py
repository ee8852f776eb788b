"""An hour at 100 Hz (360,000 samples, magnetometer and temperature fresh every sample, with truth:
four messages a sample) through ``razor-export --rosbag2`` and back through ``razor-import rosbag2``,
each timed as a user runs it (the program's whole wall time, its start-up included), median of
--repeat; then the round trip checked (the same samples, float32 exact, and the same device times).
Beside them, in the same run, the alternative: the same messages written and read with rosbags'
own per-message Writer.write and Reader.messages (what the programs do for sqlite3, and did first).

    python benchmarks/ros_speed.py [--hours 1] [--repeat 3] [--storage mcap] [--out DIR]

The figures and their goal (under 10 s each): docs/ros.md, docs/benchmarks.md.
"""

import argparse
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from common import stationary_recording
from protocol import Recording


def per_message(bag: str, copy: str) -> tuple[float, float]:
    """rosbags' own way, on the bag's messages: read each with Reader.messages, write each with
    Writer.write to copy (MCAP); the two times in seconds."""
    start = time.perf_counter()
    with Reader(bag) as reader:
        conns = list(reader.connections)  # (the list is emptied when the reader closes)
        msgs = [(conn.topic, t, raw) for conn, t, raw in reader.messages()]
    read_s = time.perf_counter() - start
    start = time.perf_counter()
    with Writer(copy, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        out = {c.topic: writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, rihs01=c.digest) for c in conns}
        for topic, t, raw in msgs:
            writer.write(out[topic], t, raw)
    return read_s, time.perf_counter() - start


def timed(cmd) -> tuple[float, float]:
    """cmd's wall time and CPU time (user + system), in seconds."""
    used = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    now = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, now.ru_utime + now.ru_stime - used.ru_utime - used.ru_stime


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
        wall, cpu = zip(*t)
        print(f"razor-{what}: median {np.median(wall):.2f} s wall (runs: {', '.join(f'{x:.2f}' for x in wall)}), "
              f"{np.median(cpu):.2f} s CPU")
    print(f"round trip: samples and device times {'the same' if same else 'DIFFER'}")
    if args.storage == "mcap":
        shutil.rmtree(os.path.join(folder, "copy"), ignore_errors=True)
        read_s, write_s = per_message(bag, os.path.join(folder, "copy"))
        print(f"the alternative, rosbags one message at a time (in this process, the bag's messages only): "
              f"Reader.messages {read_s:.2f} s, Writer.write {write_s:.2f} s")
    if not args.out:
        shutil.rmtree(folder)


if __name__ == "__main__":
    main()
