"""Allan deviation of all six channels of a 7-hour, 100 Hz stationary recording (2.52 million
samples each) at about 100 cluster times: host.noise.allan_deviation beside allantools.oadev on the
same data and taus, in the same run; and the peak memory of ours.

    python benchmarks/allan_speed.py [--hours 7] [--taus 100] [--repeat 3]

The figures and their goals: docs/benchmarks.md.
"""

import argparse
import resource
import time

import numpy as np

from host.noise import allan_deviation


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=7.0)
    ap.add_argument("--taus", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    import allantools

    rate = 100.0
    n = int(args.hours * 3600 * rate)
    rng = np.random.default_rng(0)
    channels = [rng.normal(0, 1e-3, n) + np.cumsum(rng.normal(0, 1e-7, n)) for _ in range(6)]
    taus = np.unique(np.round(np.logspace(0, np.log10(n // 10), args.taus))) / rate
    t0 = time.perf_counter()
    allan_deviation(channels[0][:10_000], rate, taus[:5])  # compile (or load the cache)
    compile_s = time.perf_counter() - t0
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    ours = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        results = [allan_deviation(c, rate, taus) for c in channels]
        ours.append(time.perf_counter() - t0)
    rss_after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    theirs = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        ref = [allantools.oadev(c, rate=rate, data_type="freq", taus=taus) for c in channels]
        theirs.append(time.perf_counter() - t0)
    worst = max(float(np.max(np.abs(r.adev / t[1] - 1))) for r, t in zip(results, ref))
    print(f"{n:,} samples x 6 channels, {results[0].taus_s.size} cluster times; "
          f"first call (compile or cache load) {compile_s:.2f} s")
    print(f"host.noise.allan_deviation: median {np.median(ours):.2f} s  (runs {', '.join(f'{x:.2f}' for x in ours)})")
    print(f"allantools.oadev:           median {np.median(theirs):.2f} s  (runs {', '.join(f'{x:.2f}' for x in theirs)})")
    print(f"ratio {np.median(theirs) / np.median(ours):.1f}x; largest relative difference {worst:.1e}")
    print(f"peak memory of the process: {rss_after:.0f} MB (the 6 input channels alone: "
          f"{6 * n * 8 / 1e6:.0f} MB; before our runs {rss_before:.0f} MB)")


if __name__ == "__main__":
    main()
