"""The logger's reader side (decode, account, write the tlog) on one stream of MAVLink frames, two
ways in the same run:

- per read, as razor-log runs it: ``StreamDecoder.feed_frames`` (the compiled scanner) hands each
  read's frames (READ_CHUNK, 16 KiB) over as arrays, ``Accounting.add_samples`` takes the run of samples (its
  compiled loop for the plain ones), the new ones go to the tlog in one write;
- per message: ``StreamDecoder.feed_iter`` makes a pymavlink message of each frame,
  ``Accounting.add`` takes each sample, each is written as its own record.

Both must write the same tlog byte for byte and leave the same accounting.

    python benchmarks/logger_path.py [--hours 1] [--repeat 3]

The figures and their goal: docs/benchmarks.md.
"""

import argparse
import os
import tempfile
import time
from types import SimpleNamespace

import numpy as np

from common import stationary_recording
from host.acquire.accounting import Accounting, LinkMarks
from host.acquire.link import READ_CHUNK
from host.acquire.session import DeviceSession
from protocol import StreamDecoder, TlogWriter, read_index
from protocol.recording import HIGHRES_IMU

CHUNK = READ_CHUNK  # the logger's read size
HOST_USEC = 1_800_000_000_000_000


def frames_of(hours):
    """The board's stream: the frames of a simulated stationary recording, stamps stripped."""
    folder = tempfile.mkdtemp(prefix="razor-bench-")
    path = os.path.join(folder, "s.tlog")
    rec = stationary_recording(hours)
    rec.to_tlog(path, start_host_usec=1_700_000_000_000_000)
    index = read_index(path, warn=False)
    keep = np.zeros(index.data.size, bool)
    for off, n in zip(index.offset + 8, index.frame_len):  # every frame, its stamp left out
        keep[off:off + n] = True
    stream = index.data[keep].tobytes()
    os.unlink(path)
    os.rmdir(folder)
    return stream, int((index.msgid == HIGHRES_IMU).sum()), int(rec.time_usec[1] - rec.time_usec[0])


def per_read(stream, period, out):
    dec, acc = StreamDecoder(), Accounting(period_usec=period)
    with TlogWriter(out, append=False, flush_interval_s=None, fsync_interval_s=None) as writer:
        def on_samples(block):  # as Logger._on_samples
            new = acc.add_samples(block.time_usec, np.full(len(block), block.host_usec),
                                  block.seq_lost, block.crc_errors, block.disconnects)
            writer.write_records(block.records(new), int(new.sum()))

        link = SimpleNamespace(counters=SimpleNamespace(gaps=[]))  # what the session asks of a link
        DeviceSession(link, on_samples=on_samples)  # it takes the link's reads (link.on_frames)
        for k in range(0, len(stream), CHUNK):
            link.on_frames(dec.feed_frames(stream[k:k + CHUNK]), HOST_USEC)  # as the link delivers a read
    return acc


def per_message(stream, period, out):
    dec, acc = StreamDecoder(), Accounting(period_usec=period)
    with TlogWriter(out, append=False, flush_interval_s=None, fsync_interval_s=None) as writer:
        for k in range(0, len(stream), CHUNK):
            for msg in dec.feed_iter(stream[k:k + CHUNK]):
                if msg.get_msgId() == HIGHRES_IMU:
                    if acc.add(msg.time_usec, HOST_USEC, LinkMarks(dec.stats.seq_lost, dec.stats.crc_errors, 0)):
                        writer.write(msg.get_msgbuf(), HOST_USEC)
    return acc


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    stream, samples, period = frames_of(args.hours)
    folder = tempfile.mkdtemp(prefix="razor-bench-")
    outs = {name: os.path.join(folder, f"{name}.tlog") for name in ("read", "message")}
    per_read(stream[:CHUNK * 4], period, outs["read"])  # the kernels loaded from the cache
    times = {"read": [], "message": []}
    for _ in range(args.repeat):
        for name, fn in (("read", per_read), ("message", per_message)):
            if os.path.exists(outs[name]):
                os.unlink(outs[name])  # the run before's (the tlog writer never overwrites)
            t0 = time.perf_counter()
            acc = fn(stream, period, outs[name])
            times[name].append(time.perf_counter() - t0)
            assert acc.received == samples and acc.lost_total == 0, (name, acc.received, acc.lost)
    same = open(outs["read"], "rb").read() == open(outs["message"], "rb").read()
    for path in outs.values():
        os.unlink(path)
    os.rmdir(folder)
    assert same, "the two paths wrote different tlogs"
    fast, slow = (float(np.median(times[n])) for n in ("read", "message"))
    print(f"{samples:,} HIGHRES_IMU frames ({len(stream) / 1e6:.1f} MB) in {CHUNK} B reads, "
          f"median of {args.repeat}; the two tlogs byte-identical")
    print(f"per read (razor-log):       {fast:.2f} s = {samples / fast:,.0f} samples/s")
    print(f"per message (the path before): {slow:.2f} s = {samples / slow:,.0f} samples/s")
    print(f"ratio: {slow / fast:.1f}x")


if __name__ == "__main__":
    main()
