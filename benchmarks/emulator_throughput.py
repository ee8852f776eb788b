"""HIGHRES_IMU messages per second through the pty, with the emulator at --speed max (its own
process, as razor-emu runs) and a host reading in this process, two ways in the same run: our
StreamDecoder on pyserial reads, and pymavlink's mavutil.recv_match. With --against, the board
alone instead (razor-sim's path: the sensor model feeding the C firmware, no pty), CPU time per
sample at 100 Hz, stationary, of this install and another (its venv's bin folder), interleaved,
each in a fresh process: the whole board and its sensor model (SimSource.fill).

    python benchmarks/emulator_throughput.py [--seconds 10] [--rate 1000] [--repeat 3]
    python benchmarks/emulator_throughput.py --against OTHER_VENV/bin [--seconds 600] [--repeat 3]

The figures and their goal: docs/benchmarks.md.
"""

import argparse
import os
import subprocess
import sys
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


BOARD_ALONE = """
import sys, time
from firmware_emu.board import Board
from firmware_emu.sources import SimSource
source = SimSource("stationary", seed=0)
fill, spent = source.fill, [0.0]
def timed(native, owed):
    t0 = time.process_time()
    fill(native, owed)
    spent[0] += time.process_time() - t0
source.fill = timed
board = Board(source, stream_on_boot=True)
board.collect(2_000_000)  # start-up, imports and the compiled kernels' cache loaded
spent[0], t0, n, t = 0.0, time.process_time(), 0, 2_000_000
while t < 2_000_000 + float(sys.argv[1]) * 1e6:
    t += 1_000_000
    n += int((board.collect(t)[2] == 105).sum())
print((time.process_time() - t0) / n * 1e6, spent[0] / n * 1e6)
"""


def board_alone(python, seconds):
    """(board, sensor model) CPU us per sample in a fresh process of that python."""
    out = subprocess.run([python, "-c", BOARD_ALONE, str(seconds)], capture_output=True, text=True, check=True,
                         env={**os.environ, "OPENBLAS_NUM_THREADS": "1"}, cwd="/")
    return tuple(map(float, out.stdout.split()))


def compare_board(against, seconds, repeat):
    pythons = {"this revision": sys.executable, "the other": os.path.join(against, "python")}
    runs = {name: [] for name in pythons}
    for k in range(repeat):
        for name in (list(pythons) if k % 2 == 0 else list(pythons)[::-1]):
            runs[name].append(board_alone(pythons[name], seconds))
    print(f"the board alone (Board.collect: SimSource + the C firmware, no pty), stationary, 100 Hz, "
          f"{seconds:g} s of device time per run, {repeat} runs each, interleaved; CPU time per sample")
    medians = {name: np.median(rs, axis=0) for name, rs in runs.items()}
    for name, rs in runs.items():
        print(f"{name:14s}: board median {medians[name][0]:.2f} us (runs: {', '.join(f'{r[0]:.2f}' for r in rs)}), "
              f"of which the sensor model (SimSource.fill) {medians[name][1]:.2f} us")
    board, model = medians["the other"] / medians["this revision"]
    print(f"ratio (the other / this): board {board:.2f}x, sensor model {model:.2f}x")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--against", metavar="BIN", help="the board alone, beside another install's (OTHER_VENV/bin)")
    args = ap.parse_args()
    if args.against:
        return compare_board(args.against, args.seconds, args.repeat)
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
