"""HIGHRES_IMU messages per second through the pty, with the emulator at --speed max (its own
process, as razor-emu runs) and a host reading in this process, two ways in the same run: our
StreamDecoder on pyserial reads, and pymavlink's mavutil.recv_match.

    python benchmarks/emulator_throughput.py [--seconds 10] [--rate 1000] [--repeat 3]

The figures and their goal: docs/benchmarks.md.
"""

import argparse
import os
import subprocess
import sysconfig
import time

import numpy as np
import serial
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from protocol import Encoder, StreamDecoder
from protocol.codec import HOST_COMPONENT, HOST_SYSTEM


def start_emulator(rate):
    exe = os.path.join(sysconfig.get_path("scripts"), "razor-emu")
    proc = subprocess.Popen([exe, "--scenario", "stationary", "--speed", "max", "--rate", str(rate)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    return proc, proc.stdout.readline().strip()


START_STREAM = Encoder(HOST_SYSTEM, HOST_COMPONENT).encode(mavlink.MAVLink_command_long_message(
    1, 200, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 0, 0, 0, 0, 0, 0))


def read_ours(path, seconds):
    port = serial.serial_for_url(path, timeout=0.05)
    port.write(START_STREAM)
    dec = StreamDecoder()
    n = 0
    t_first = None
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        for m in dec.feed(port.read(65536)):
            if m.get_type() == "HIGHRES_IMU":
                if t_first is None:
                    t_first, t0 = m.time_usec, time.perf_counter()
                n += 1
    elapsed = time.perf_counter() - t0
    port.close()
    return n / elapsed, dec.stats


def read_pymavlink(path, seconds):
    conn = mavutil.mavlink_connection(path, baud=115200, dialect="common")
    conn.write(START_STREAM)
    n = 0
    t0 = None
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        m = conn.recv_match(type="HIGHRES_IMU", blocking=True, timeout=0.1)
        if m is not None:
            t0 = t0 or time.perf_counter()
            n += 1
    elapsed = time.perf_counter() - t0
    conn.close()
    return n / elapsed


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    ours, theirs = [], []
    for _ in range(args.repeat):
        for reader, results in ((read_ours, ours), (read_pymavlink, theirs)):
            proc, path = start_emulator(args.rate)
            try:
                result = reader(path, args.seconds)
            finally:
                proc.terminate()
                proc.wait(timeout=10)
            results.append(result[0] if isinstance(result, tuple) else result)
            if isinstance(result, tuple):
                stats = result[1]
                assert stats.crc_errors == 0 and stats.seq_lost == 0, stats
    print(f"emulator --speed max --rate {args.rate}, {args.seconds:g} s per run, {args.repeat} runs")
    print(f"host = StreamDecoder + pyserial:   median {np.median(ours):,.0f} HIGHRES_IMU/s "
          f"(runs: {', '.join(f'{x:,.0f}' for x in ours)})")
    print(f"host = pymavlink mavutil recv_match: median {np.median(theirs):,.0f} HIGHRES_IMU/s "
          f"(runs: {', '.join(f'{x:,.0f}' for x in theirs)})")
    print(f"ratio: {np.median(ours) / np.median(theirs):.1f}x")


if __name__ == "__main__":
    main()
