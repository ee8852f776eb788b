"""Allan deviation of all six channels of a 7-hour, 100 Hz stationary recording (2.52 million
samples each) at about 100 cluster times: host.noise.allan_deviation (on both cores, and on one)
beside allantools.oadev and beside the revision before (--before, a checkout of it), on the same
data and taus. Each run is a fresh child process: its first call loads the compiled kernels, its
ru_maxrss is its peak memory. The runs are interleaved round by round, and each round also measures
the limits: this machine's memory bandwidth (a streaming sum of 400 MB on one and on two threads),
which with the bytes the computation must read gives a time floor, and the kernel's rate on data
held in cache, which with the number of second differences gives another. The compile time is
taken apart, in a child with an empty numba cache.

    python benchmarks/allan_speed.py [--hours 7] [--taus 100] [--repeat 3] [--before DIR]

The figures and their goals: docs/benchmarks.md.
"""

import argparse
import importlib.util
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

RATE = 100.0
NAMES = {"ours": "host.noise.allan_deviation", "ours-1": "  the same on one thread",
         "before": "the revision before", "allantools": "allantools.oadev"}


def benchmark_sizes(n, n_taus):
    """The benchmark's cluster sizes: n_taus log-spaced from one sample to n / 10."""
    return np.unique(np.round(np.logspace(0, np.log10(n // 10), n_taus))).astype(np.int64)


def implementation(which, before):
    """adev(samples, taus_s) of one implementation. Imported in the child only, as numba is: a child's
    ru_maxrss starts from its parent's."""
    if which == "allantools":
        import allantools
        return lambda c, taus: allantools.oadev(c, rate=RATE, data_type="freq", taus=taus)[1]
    if which == "before":
        spec = importlib.util.spec_from_file_location("allan_before", os.path.join(before, "host/noise/allan.py"))
        module = sys.modules["allan_before"] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return lambda c, taus: module.allan_deviation(c, RATE, taus).adev
    from host.noise import allan_deviation
    return lambda c, taus: allan_deviation(c, RATE, taus).adev


def run(which, args, out):
    """One run in this process: the first call, then all six channels; times, peak memory, adev."""
    n = int(args.hours * 3600 * RATE)
    rng = np.random.default_rng(0)
    channels = [rng.normal(0, 1e-3, n) + np.cumsum(rng.normal(0, 1e-7, n)) for _ in range(6)]
    taus = benchmark_sizes(n, args.taus) / RATE
    adev = implementation(which, args.before)
    t0 = time.perf_counter()
    adev(channels[0][:10_000], taus[:5])  # ours and the revision before: compile, or load the cache
    first_s = time.perf_counter() - t0
    rss_data = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0, cpu0 = time.perf_counter(), time.process_time()
    np.save(out, [adev(c, taus) for c in channels])
    return {"first_s": first_s, "run_s": time.perf_counter() - t0, "cpu_s": time.process_time() - cpu0,
            "rss_data_mb": rss_data, "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def limits():
    """Read bandwidth (bytes/s, a parallel sum of 400 MB of float64) on one thread and on all; the
    Allan kernel's rate on one thread (second differences per CPU-second, 64 cluster sizes over
    65,536 phase points: every block in L1 or L2; CPU time, so that a loaded machine's time share
    does not count)."""
    import numba
    from numba import njit, prange

    from host.noise.allan import _avar_sums

    @njit(parallel=True, fastmath=True, nogil=True)
    def stream(a):
        s = 0.0
        for i in prange(a.size):
            s += a[i]
        return s

    a = np.ones(50_000_000)
    stream(a[:1000])
    out = {}
    for threads in (1, numba.config.NUMBA_NUM_THREADS):
        numba.set_num_threads(threads)
        t0 = time.perf_counter()
        stream(a)
        out[f"bandwidth_{threads}"] = a.nbytes / (time.perf_counter() - t0)
    numba.set_num_threads(1)
    x = np.cumsum(np.random.default_rng(0).normal(size=65_536))
    ms = np.arange(1, 65)
    _avar_sums(x, ms)
    t0 = time.process_time()
    for _ in range(100):
        _avar_sums(x, ms)
    out["kernel"] = 100 * np.sum(x.size - 2 * ms) / (time.process_time() - t0)
    return out


def child(which, args, out, **env):
    """Run `which` in a fresh process (the same script, --child), with env added to its environment."""
    cmd = [sys.executable, __file__, "--child", which, "--out", out, "--hours", str(args.hours),
           "--taus", str(args.taus)] + (["--before", args.before] if args.before else [])
    done = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, check=True, env=dict(os.environ, **env))
    return json.loads(done.stdout.splitlines()[-1])


def fmt(xs, f="{:.2f}"):
    return f"median {f.format(np.median(xs))} (runs {', '.join(f.format(x) for x in xs)})"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=7.0)
    ap.add_argument("--taus", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--before", help="a checkout of the revision before, to run its allan_deviation alongside")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        result = limits() if args.child == "limits" else run(args.child.split("-")[0], args, args.out)
        return print(json.dumps(result))

    which = ["ours", "ours-1"] + (["before"] if args.before else []) + ["allantools"]
    runs = {w: [] for w in which + ["limits"]}
    with tempfile.TemporaryDirectory() as tmp:
        compiled = {w: child(w, args, os.path.join(tmp, "compile.npy"), OPENBLAS_NUM_THREADS="1",
                             NUMBA_CACHE_DIR=os.path.join(tmp, f"numba-{w}"))["first_s"]
                    for w in which if w in ("ours", "before")}
        for _ in range(args.repeat):
            runs["limits"].append(child("limits", args, ""))
            for w in which:
                one = {"NUMBA_NUM_THREADS": "1"} if w == "ours-1" else {}
                runs[w].append(child(w, args, os.path.join(tmp, f"{w}.npy"), OPENBLAS_NUM_THREADS="1", **one))
        adev = {w: np.load(os.path.join(tmp, f"{w}.npy")) for w in which}

    n = int(args.hours * 3600 * RATE)
    m = benchmark_sizes(n, args.taus)
    diffs = 6 * int(np.sum(n + 1 - 2 * m))
    t = {w: np.median([r["run_s"] for r in runs[w]]) for w in which}
    threads = max(int(k.split("_")[1]) for k in runs["limits"][0] if k.startswith("bandwidth_"))
    print(f"{n:,} samples x 6 channels, {m.size} cluster times, {diffs / 1e9:.2f} G second differences")
    print("compile (the first call with an empty numba cache): "
          + ", ".join(f"{NAMES[w]} {s:.2f} s" for w, s in compiled.items()))
    for w in which:
        print(f"{NAMES[w] + ':':28s} {fmt([r['run_s'] for r in runs[w]])} s, CPU "
              f"{np.median([r['cpu_s'] for r in runs[w]]):.2f} s; first call "
              f"{np.median([r['first_s'] for r in runs[w]]):.2f} s; peak memory "
              f"{np.median([r['rss_mb'] for r in runs[w]]):.0f} MB (with the data alone "
              f"{np.median([r['rss_data_mb'] for r in runs[w]]):.0f} MB)")
    for w in which[1:]:
        worst = float(np.max(np.abs(adev["ours"] / adev[w] - 1)))
        print(f"ratio of {w} to ours: {t[w] / t['ours']:.1f}x; largest relative difference {worst:.1e}")
    bw = {th: [r[f"bandwidth_{th}"] / 1e9 for r in runs["limits"]] for th in (1, threads)}
    print("memory bandwidth: " + ", ".join(f"{th} thread(s) {fmt(bw[th], '{:.1f}')}" for th in bw) + " GB/s")
    # bytes per sample: the samples once (8); ours reads them twice (the mean, the phase), writes the
    # phase and reads it once; the revision before also read them to check them, wrote the phase
    # three times (subtract, scale, cumsum) and read it once per cluster time
    floors = {"reading the samples once": 8, "ours (mean, phase written, phase read)": 32,
              "the revision before (a pass per cluster time)": 66 + 8 * m.size}
    for what, per_sample in floors.items():
        floor = 6 * n * per_sample / (np.median(bw[threads]) * 1e9)
        print(f"memory floor, {what}: {6 * n * per_sample / 1e6:,.0f} MB, {floor * 1e3:.0f} ms; "
              f"ours {t['ours'] / floor:.1f}x it")
    kernel = np.median([r["kernel"] for r in runs["limits"]])
    cpu = diffs / kernel
    ours_cpu = np.median([r["cpu_s"] for r in runs["ours-1"]])
    print(f"compute floor: the kernel on data in cache, one thread, {kernel / 1e9:.1f} G second "
          f"differences per CPU-second: {cpu:.2f} CPU-s, {cpu / threads * 1e3:.0f} ms on {threads} whole cores; "
          f"ours on one thread {ours_cpu:.2f} CPU-s ({ours_cpu / cpu:.1f}x it), on {threads} "
          f"{t['ours']:.2f} s ({t['ours'] / (cpu / threads):.1f}x it)")


if __name__ == "__main__":
    main()
