"""How many frames that arrived intact does each decoder recover from a damaged stream?

pymavlink's parser (MAVLink.parse_buffer with robust_parsing) trusts the length byte before the CRC
and discards the whole claimed frame on a CRC failure; protocol.StreamDecoder rescans from the byte
after a bad frame's start. Both get the same stream, in the same 4 KiB chunks.

    python benchmarks/decoder_robustness.py [--frames 100000] [--seed 1]
"""

import argparse

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from protocol import Encoder, StreamDecoder


def make_stream(n, rng, length_rate, bit_rate):
    enc = Encoder(1, 200)
    frames = [bytearray(enc.encode(mavlink.MAVLink_highres_imu_message(
        i * 10_000, *rng.normal(size=13).astype(np.float32).tolist(), 0x1FFF, 0))) for i in range(n)]
    damaged = np.zeros(n, bool)
    for i in np.flatnonzero(rng.random(n) < length_rate):
        frames[i][1] = (frames[i][1] + int(rng.integers(1, 256))) % 256
        damaged[i] = True
    for i, f in enumerate(frames):
        flips = rng.random(len(f) * 8) < bit_rate
        for b in np.flatnonzero(flips):
            f[b // 8] ^= 1 << (b % 8)
            damaged[i] = True
    return b"".join(frames), int((~damaged).sum())


def count_pymavlink(stream):
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    got = 0
    for k in range(0, len(stream), 4096):
        for m in mav.parse_buffer(stream[k:k + 4096]) or []:
            got += m.get_type() == "HIGHRES_IMU"
    return got


def count_ours(stream):
    dec = StreamDecoder()
    got = 0
    for k in range(0, len(stream), 4096):
        got += len(dec.feed(stream[k:k + 4096]))
    return got + len(dec.finish())


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    print("| damage | intact frames | pymavlink recovers | StreamDecoder recovers |")
    print("|---|---|---|---|")
    for label, length_rate, bit_rate in [("1 % of length bytes corrupted", 0.01, 0.0),
                                         ("bit errors, BER 1e-5", 0.0, 1e-5),
                                         ("bit errors, BER 1e-4", 0.0, 1e-4)]:
        rng = np.random.default_rng(args.seed)
        stream, intact = make_stream(args.frames, rng, length_rate, bit_rate)
        theirs, ours = count_pymavlink(stream), count_ours(stream)
        print(f"| {label} | {intact:,} | {theirs:,} ({intact - theirs:,} lost) "
              f"| {ours:,} ({intact - ours:,} lost) |")


if __name__ == "__main__":
    main()
