"""Bulk-load a 7-hour, 100 Hz tlog (2.52 million HIGHRES_IMU records) with Recording.from_tlog and
with pymavlink's own reader (mavutil.mavlink_connection + recv_match), in the same run; then the live
streaming decoder's throughput.

    python benchmarks/tlog_load.py [--hours 7] [--repeat 3] [--out DIR]

The figures and their goals: docs/benchmarks.md.
"""

import argparse
import os
import tempfile
import time

import numpy as np
from pymavlink import mavutil

from common import median_time, stationary_recording
from protocol import Recording, StreamDecoder


def pymavlink_read(path):
    conn = mavutil.mavlink_connection(path)
    count = 0
    gyro_sum = 0.0
    while True:
        msg = conn.recv_match(type="HIGHRES_IMU")
        if msg is None:
            break
        count += 1
        gyro_sum += msg.xgyro
    conn.close()
    return count, gyro_sum


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=7.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", help="folder for the generated tlog (default: a temporary one)")
    args = ap.parse_args()

    folder = args.out or tempfile.mkdtemp(prefix="razor-bench-")
    path = os.path.join(folder, f"stationary_{args.hours:g}h.tlog")
    t0 = time.perf_counter()
    rec = stationary_recording(args.hours)
    rec.to_tlog(path, start_host_usec=1_700_000_000_000_000)
    size = os.path.getsize(path)
    print(f"generated {len(rec):,} samples, {size / 1e6:.0f} MB in {time.perf_counter() - t0:.1f} s: {path}")

    t0 = time.perf_counter()
    first = Recording.from_tlog(path)
    first_s = time.perf_counter() - t0
    ours_s, loaded = median_time(lambda: Recording.from_tlog(path), args.repeat)
    assert len(loaded) == len(rec) and np.array_equal(loaded.gyro, rec.gyro)
    print(f"Recording.from_tlog: first call {first_s:.2f} s (includes loading the compile cache, "
          f"or compiling if it is cold); median of {args.repeat} {ours_s:.2f} s "
          f"= {len(rec) / ours_s / 1e6:.2f} M records/s")
    del first, loaded

    t0 = time.perf_counter()
    count, gyro_sum = pymavlink_read(path)
    theirs_s = time.perf_counter() - t0
    assert count == len(rec)
    assert abs(gyro_sum - float(rec.gyro[:, 0].astype(np.float64).sum())) < 1e-3 * len(rec)
    print(f"pymavlink recv_match loop: {theirs_s:.1f} s = {count / theirs_s:,.0f} records/s")
    print(f"ratio: from_tlog is {theirs_s / ours_s:.0f}x faster than pymavlink")

    data = open(path, "rb").read()[: 40 * 1024 * 1024]  # the stream without tlog stamps is close
    frames = _strip_stamps(data)
    def stream():
        dec = StreamDecoder()
        n = 0
        for k in range(0, len(frames), 4096):
            n += len(dec.feed(frames[k:k + 4096]))
        return n + len(dec.finish())
    stream_s, n = median_time(stream, args.repeat)
    print(f"StreamDecoder: {n:,} messages in {stream_s:.2f} s = {n / stream_s:,.0f} messages/s "
          f"(4 KiB chunks)")
    if not args.out:
        os.unlink(path)
        os.rmdir(folder)


def _strip_stamps(data):
    from protocol import read_index
    tmp = tempfile.NamedTemporaryFile(suffix=".tlog", delete=False)
    tmp.write(data)
    tmp.close()
    try:
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            index = read_index(tmp.name)
        return b"".join(index.frame(i) for i in range(min(len(index), 300_000)))
    finally:
        os.unlink(tmp.name)


if __name__ == "__main__":
    main()
