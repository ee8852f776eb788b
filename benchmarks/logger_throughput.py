"""razor-log's throughput and CPU use, beside a minimal pymavlink logger (mavutil + recv_msg, the
core of MAVProxy-style ground-station logging) on the same emulated board, in the same run.

    python benchmarks/logger_throughput.py [--fast-seconds 300] [--cpu-seconds 60] [--repeat 3]

1. Keeping up: razor-emu --speed max --rate 1000 (as fast as the host reads), no faults; each
   logger logs --fast-seconds of device time; received samples per second of wall time, and loss.
2. CPU at 100 Hz real time: razor-emu --speed 1; each logger for --cpu-seconds; the logger
   process's own user + system CPU time over its wall time (os.wait4).

The figures and their goals: docs/benchmarks.md.
"""

import argparse
import json
import os
import subprocess
import sys
import sysconfig
import tempfile
import time

import numpy as np

from protocol import Recording

SCRIPTS = sysconfig.get_path("scripts")


def emulator(speed, rate, folder):
    link = os.path.join(folder, "tty")
    proc = subprocess.Popen([os.path.join(SCRIPTS, "razor-emu"), "--scenario", "stationary", "--speed",
                             str(speed), "--rate", str(rate), "--link", link],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout.readline().strip() == link
    return proc, link


def _cpu_s(pid):
    """User + system CPU seconds of a running process, from /proc."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_timed(argv, tlog):
    """Run a logger; its CPU over wall time once it is logging (start-up excluded: from its first
    recorded sample to its last look before exit), and over the whole run."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    first = last = None
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        reading = (time.perf_counter(), _cpu_s(proc.pid))
        if first is None and os.path.exists(tlog) and os.path.getsize(tlog) > 20_000:
            first = reading
        last = reading
        time.sleep(0.5)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stderr.read()
    steady = (last[1] - first[1]) / (last[0] - first[0]) if first and last and last[0] > first[0] else float("nan")
    return wall, (usage.ru_utime + usage.ru_stime) / wall, steady


def samples_and_rate(tlog):
    rec = Recording.from_tlog(tlog, warn=False)
    host = rec.host_usec
    rate = (len(rec) - 1) / ((host[-1] - host[0]) * 1e-6)
    expected = int(round((rec.time_usec[-1] - rec.time_usec[0]) / np.median(np.diff(rec.time_usec)))) + 1
    return len(rec), rate, expected - len(rec)


def mavutil_logger(port, seconds, out):
    """The alternative: pymavlink's own connection, stream started, frames written as a tlog."""
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import common as mavlink

    conn = mavutil.mavlink_connection(port, baud=115200, dialect="common", source_system=255,
                                      source_component=190)
    conn.wait_heartbeat(timeout=5)
    conn.mav.command_long_send(1, 200, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 105, 0, 0, 0, 0, 0, 0)
    first = None
    with open(out, "wb") as f:
        while True:
            msg = conn.recv_msg()
            if msg is None:
                conn.select(0.05)
                continue
            f.write(int(time.time() * 1e6).to_bytes(8, "big") + msg.get_msgbuf())
            if msg.get_type() == "HIGHRES_IMU":
                first = first if first is not None else msg.time_usec
                if msg.time_usec - first >= seconds * 1e6:
                    break
    conn.mav.command_long_send(1, 200, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 105, -1, 0, 0, 0, 0, 0)


def measure(kind, speed, rate, seconds, folder):
    emu, link = emulator(speed, rate, folder)
    out = os.path.join(folder, f"{kind}.tlog")
    try:
        if kind == "razor-log":
            argv = [os.path.join(SCRIPTS, "razor-log"), "--port", link, "--seconds", str(seconds),
                    "--out", out[:-5]]
        else:
            argv = [sys.executable, __file__, "--mavutil-logger", link, str(seconds), out]
        wall, cpu_all, cpu_steady = run_timed(argv, out)
    finally:
        emu.terminate()
        emu.wait()
    n, rx_rate, missing = samples_and_rate(out)
    lost = json.load(open(out[:-5] + ".json"))["samples_lost"]["total"] if kind == "razor-log" else missing
    for f in (out, out[:-5] + ".json"):
        if os.path.exists(f):
            os.unlink(f)
    return {"samples": n, "rate": rx_rate, "lost": lost, "cpu_all": cpu_all, "cpu_steady": cpu_steady,
            "wall": wall}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fast-seconds", type=float, default=300)
    ap.add_argument("--cpu-seconds", type=float, default=60)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--skip-fast", action="store_true", help="only the CPU measurement")
    ap.add_argument("--mavutil-logger", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.mavutil_logger:
        port, seconds, out = args.mavutil_logger
        mavutil_logger(port, float(seconds), out)
        return
    folder = tempfile.mkdtemp(prefix="razor-bench-log-")
    for kind in ("razor-log", "mavutil") if not args.skip_fast else ():
        if kind == "razor-log":
            print(f"1. emulator at --speed max, 1 kHz, {args.fast_seconds:g} s of device time per "
                  f"run, {args.repeat} runs")
        runs = [measure(kind, "max", 1000, args.fast_seconds, folder) for _ in range(args.repeat)]
        print(f"   {kind:9s}: median {np.median([r['rate'] for r in runs]):,.0f} samples/s, "
              f"lost {[r['lost'] for r in runs]}")
    print(f"2. emulator at --speed 1, 100 Hz, {args.cpu_seconds:g} s per run, {args.repeat} runs")
    for kind in ("razor-log", "mavutil"):
        runs = [measure(kind, 1, 100, args.cpu_seconds, folder) for _ in range(args.repeat)]
        print(f"   {kind:9s}: median CPU while logging {100 * np.median([r['cpu_steady'] for r in runs]):.2f} % "
              f"of one core; over the whole run with start-up "
              f"{100 * np.median([r['cpu_all'] for r in runs]):.2f} % "
              f"(wall {np.median([r['wall'] for r in runs]):.1f} s), lost {[r['lost'] for r in runs]}")
    os.rmdir(folder)


if __name__ == "__main__":
    main()
