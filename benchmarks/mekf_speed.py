"""The MEKF's speed on real data (BROAD, 285.7 Hz), beside VQF's compiled batch update and the
thesis EKF in the same run: one filter over a trial, the parallel kernel, and a whole tuning run
(population 50, 20 generations) over five trials.

    python benchmarks/mekf_speed.py [--broad ../shared/datasets/broad] [--repeat 21] [--seeds 3]
                                    [--against REV]

--against REV: the MEKF and the thesis EKF of an earlier git revision (its host package, imported
beside the working tree's), run interleaved with today's over the same trial: the before-and-after
of a change, in one run. Compile time is reported apart. The figures and their goals:
docs/benchmarks.md.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import re  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import sysconfig  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from host.ahrs.mekf import MEKF  # noqa: E402
from host.ahrs.metrics import BROAD  # noqa: E402
from host.ahrs.thesis_ekf import THESIS_EKF  # noqa: E402
from host.ahrs.site import recording_score_mask  # noqa: E402
from host.tuning.fitness import Fitness  # noqa: E402
from host.tuning.ga import run_ga  # noqa: E402
from host.tuning.space import SearchSpace  # noqa: E402
from protocol import Recording  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import others  # noqa: E402
from broad_comparison import DEFAULT_BROAD  # noqa: E402

FIVE = ("01_undisturbed_slow_rotation_A", "06_undisturbed_fast_rotation_A",
        "15_undisturbed_fast_translation_A", "28_disturbed_stationary_magnet_A",
        "32_disturbed_attached_magnet_1cm")


def _revision_filters(rev: str) -> dict:
    """The filters of git revision rev, its whole host package imported beside today's as
    ``host_before`` (each filter as that revision offers it: a Filter, or a module of the same
    entry points)."""
    import importlib

    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    folder = tempfile.mkdtemp()
    archive = subprocess.run(["git", "-C", repo, "archive", rev, "host"], capture_output=True)
    if archive.returncode != 0:
        raise SystemExit(f"--against {rev}: {archive.stderr.decode().strip()}")
    subprocess.run(["tar", "-x", "-C", folder], input=archive.stdout, check=True)
    os.rename(os.path.join(folder, "host"), os.path.join(folder, "host_before"))
    for root, _, files in os.walk(os.path.join(folder, "host_before")):
        for name in (f for f in files if f.endswith(".py")):
            path = os.path.join(root, name)
            with open(path) as f:
                text = f.read()
            text = re.sub(r"\b(from|import) host\b", r"\1 host_before", text)
            with open(path, "w") as f:
                f.write(text)
    sys.path.insert(0, folder)
    return importlib.import_module("host_before.ahrs").FILTERS


def against(rev: str, rec, mask, repeat: int) -> None:
    """Today's filters and revision rev's, interleaved: one filter, and the kernel with 8 sets."""
    before = _revision_filters(rev)
    for name, now in (("mekf", MEKF), ("thesis", THESIS_EKF)):
        times = {"before": [], "now": [], "kernel before": [], "kernel now": []}
        pair = {"before": before[name], "now": now}
        prepared = {}
        for k, f in pair.items():
            st = f.Settings(declination_rad=0.0)
            prepared[k] = (st, f.prepare_for(rec, st), np.tile(st.tunable_vector(), (8, 1)))
            f.run(prepared[k][1], st)
            f.kernel_sums(prepared[k][1], prepared[k][2], st, mask, BROAD)
        for _ in range(repeat):
            for k, f in pair.items():
                st, m, thetas = prepared[k]
                times[k].append(f.run(m, st).elapsed_s)
                s = time.perf_counter()
                f.kernel_sums(m, thetas, st, mask, BROAD)
                times["kernel " + k].append(time.perf_counter() - s)
        ratio = np.median(np.array(times["before"]) / np.array(times["now"]))
        kratio = np.median(np.array(times["kernel before"]) / np.array(times["kernel now"]))
        print(f"{name} against {rev} (interleaved, median of {repeat}): one filter "
              f"{len(rec) / np.median(times['before']) / 1e6:.2f} then, {len(rec) / np.median(times['now']) / 1e6:.2f} "
              f"M samples/s now ({ratio:.2f}x, the median of the paired ratios); the kernel {kratio:.2f}x")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--broad", default=DEFAULT_BROAD)
    ap.add_argument("--repeat", type=int, default=21)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--against", metavar="REV", help="time an earlier revision's filters beside today's")
    args = ap.parse_args()
    t0 = time.perf_counter()
    compile_s = {k: MEKF.compile_seconds(k) for k in ("run", "evaluate", "step")}
    THESIS_EKF.compile_seconds("run")
    print("MEKF compile (or load from the disk cache): " +
          ", ".join(f"{k} {v:.1f} s" for k, v in compile_s.items()) +
          f"; all in {time.perf_counter() - t0:.1f} s")
    with tempfile.TemporaryDirectory() as tmp:
        argv = [os.path.join(sysconfig.get_path("scripts"), "razor-import"), "broad"]
        argv += [os.path.join(args.broad, n + ".mat") for n in FIVE] + ["--out", tmp]
        subprocess.run(argv, check=True, capture_output=True)
        paths = [os.path.join(tmp, n + ".tlog") for n in FIVE]
        recs = [Recording.from_tlog(p) for p in paths]
        masks = [recording_score_mask(p, r) for p, r in zip(paths, recs)]
    settings = MEKF.Settings(declination_rad=0.0)
    rec = recs[0]
    n = len(rec)
    m = MEKF.prepare_for(rec, settings)
    runs = [MEKF.run(m, settings).elapsed_s for _ in range(args.repeat)]
    tm = THESIS_EKF.prepare_for(rec, THESIS_EKF.Settings(declination_rad=0.0))
    runs_t = [THESIS_EKF.run(tm, THESIS_EKF.Settings(declination_rad=0.0)).elapsed_s for _ in range(args.repeat)]
    runs_v = []
    for _ in range(max(3, args.repeat // 3)):
        s = time.perf_counter()
        others.vqf_9d(rec)
        runs_v.append(time.perf_counter() - s)
    one = float(np.median(runs))
    print(f"one filter over {FIVE[0]} ({n:,} samples), median of {args.repeat}:")
    print(f"  MEKF       {one * 1e3:7.2f} ms  {n / one / 1e6:5.2f} M samples/s")
    print(f"  thesis EKF {np.median(runs_t) * 1e3:7.2f} ms  {n / np.median(runs_t) / 1e6:5.2f} M samples/s")
    print(f"  VQF (C++ batch, updateBatch) {np.median(runs_v) * 1e3:7.2f} ms  "
          f"{n / np.median(runs_v) / 1e6:5.2f} M samples/s; MEKF / VQF: {np.median(runs_v) / one:.1f}x")

    if args.against:
        against(args.against, rec, masks[0], args.repeat)

    rng = np.random.default_rng(0)
    thetas = settings.tunable_vector() * np.exp(rng.normal(0, 0.5, (50, len(settings.TUNABLE))))
    k = []
    for _ in range(5):
        s = time.perf_counter()
        MEKF.kernel_sums(m, thetas, settings, masks[0], BROAD)
        k.append(time.perf_counter() - s)
    print(f"parallel kernel, 50 parameter sets over the trial: {50 * n / np.median(k) / 1e6:.2f} M filter-samples/s "
          f"(2 cores, median of 5)")

    prepared = [MEKF.prepare_for(r, settings) for r in recs]
    total = sum(len(r) for r in recs)
    times = []
    for seed in range(1, args.seeds + 1):
        f = Fitness(prepared, settings, "broad", masks=masks)
        space = SearchSpace.around(settings.tunable_vector(), 10.0, settings.TUNABLE)
        result = run_ga(f, space, 50, 20, seed)
        times.append(result.elapsed_s)
        print(f"  tuning, seed {seed}: {result.elapsed_s:.1f} s, {f.evaluations} filter runs, best "
              f"{result.best_fitness:.3f} (nominal {float(f(settings.tunable_vector())[0]):.3f}; {f.unit})", flush=True)
    print(f"tuning over five BROAD trials ({total:,} samples), population 50, 20 generations: "
          f"median {np.median(times):.1f} s (range {min(times):.1f}-{max(times):.1f}) over {args.seeds} seeds")


if __name__ == "__main__":
    main()
