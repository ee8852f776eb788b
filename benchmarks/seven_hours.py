"""The README's main job: seven emulated hours at 100 Hz logged through the pty, timed, beside the
same job of another install (the revision before: its venv's bin folder), interleaved in one run.

    python benchmarks/seven_hours.py [--hours 7] [--repeat 3] [--against OTHER_VENV/bin]

The job is razor-log --scenario stationary --hours 7 --speed max, the C firmware in the loop; it
must lose nothing and hold every sample the board's clock gives (7 h: 2,515,464). Each run's wall
time, CPU time (razor-log and the emulator it starts, os.wait4) and peak memory (ru_maxrss: the
larger of the two processes); medians. Each run's start (launch to the tlog's first 100 KB, about
1,300 samples) and end (its last growth to the exit) are watched on the file, 50 times a second,
and the machine's load average (1 min) is said at the start and the end of each run. The figures
and their goal: docs/benchmarks.md.
"""

import argparse
import json
import os
import subprocess
import sysconfig
import tempfile
import threading
import time

import numpy as np


FIRST_BYTES = 100_000


def watch(path, t0, done, marks):
    """The tlog's first FIRST_BYTES and its last growth, in seconds from t0."""
    size = 0
    while not done.is_set():
        try:
            now = os.path.getsize(path)
        except OSError:
            now = 0
        t = time.perf_counter() - t0
        if now >= FIRST_BYTES and "first" not in marks:
            marks["first"] = t
        if now != size:
            size, marks["last"] = now, t
        done.wait(0.02)


def timed(razor_log, hours, folder):
    """One main job: wall s, CPU s, peak MB, samples received, start s, end s."""
    out = os.path.join(folder, "log")
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    t0 = time.perf_counter()
    proc = subprocess.Popen([razor_log, "--scenario", "stationary", "--hours", str(hours), "--speed", "max",
                             "--out", out], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    marks, done = {}, threading.Event()
    watcher = threading.Thread(target=watch, args=(out + ".tlog", t0, done, marks), daemon=True)
    watcher.start()
    stderr = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    done.set()
    watcher.join()
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{razor_log} failed: {stderr.strip().splitlines()[-1:]}")
    manifest = json.load(open(out + ".json"))
    assert manifest["complete"] and manifest["samples_lost"]["total"] == 0, manifest["samples_lost"]
    for name in os.listdir(folder):
        os.unlink(os.path.join(folder, name))
    return (wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024, manifest["samples_received"],
            marks.get("first", float("nan")), wall - marks.get("last", float("nan")))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=7.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--against", metavar="BIN", help="another install's scripts folder (OTHER_VENV/bin)")
    args = ap.parse_args()
    installs = {"this revision": os.path.join(sysconfig.get_path("scripts"), "razor-log")}
    if args.against:
        installs["the other"] = os.path.join(args.against, "razor-log")
    runs = {name: [] for name in installs}
    with tempfile.TemporaryDirectory(prefix="razor-7h-") as folder:
        for k in range(args.repeat):
            order = list(installs) if k % 2 == 0 else list(installs)[::-1]  # interleaved, alternating
            for name in order:
                load0 = os.getloadavg()[0]
                runs[name].append(timed(installs[name], args.hours, folder))
                r = runs[name][-1]
                print(f"  run {k + 1}, {name}: {r[0]:.1f} s (start {r[4]:.1f} s, end {r[5]:.2f} s; CPU {r[1]:.1f} s; "
                      f"load {load0:.1f} -> {os.getloadavg()[0]:.1f})", flush=True)
    received = {r[3] for rs in runs.values() for r in rs}
    print(f"{args.hours:g} emulated hours at 100 Hz ({', '.join(f'{n:,}' for n in sorted(received))} samples, "
          f"0 lost), {args.repeat} run(s) each, interleaved")
    for name, rs in runs.items():
        wall, cpu, peak, _, first, end = (np.median(x) for x in zip(*rs))
        print(f"{name:14s} ({installs[name]}): wall median {wall:.1f} s (runs: "
              f"{', '.join(f'{r[0]:.1f}' for r in rs)}), CPU {cpu:.1f} s, peak {peak:.0f} MB; start {first:.1f} s, "
              f"end {end:.2f} s")
    if args.against:
        this, other = (np.median([r[0] for r in runs[name]]) for name in installs)
        print(f"ratio (the other / this): {other / this:.2f}x")


if __name__ == "__main__":
    main()
