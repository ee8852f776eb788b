"""razor-ahrs --smooth (the MEKF's Rauch-Tung-Striebel smoother) on BROAD's real trials, beside
the MEKF's forward pass, VQF and VQF's own offline mode (``vqf.offlineVQF``), in the same run.

    python benchmarks/smoother.py [--broad ../shared/datasets/broad] [--repeat 5]

Every estimator at its defaults (BROAD's heading is magnetic: declination 0), each trial scored
with BROAD's metric over its movement samples (the total error angle's RMSE, degrees), averaged
over the trials, the undisturbed and the disturbed ones. Speed: samples per second over each trial
(compile excluded), the median over trials and repeats, the estimators interleaved so that they
share the machine's load alike.

The figures: docs/filters.md; the goals: docs/benchmarks.md.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from host.ahrs import FILTERS  # noqa: E402
from host.ahrs.mekf import MEKF  # noqa: E402
from host.ahrs.metrics import attitude_errors  # noqa: E402
from host.tuning.fitness import Fitness  # noqa: E402
from host.tuning.ga import run_ga  # noqa: E402
from host.tuning.reference import smoothed_reference  # noqa: E402
from host.tuning.space import SearchSpace  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import others  # noqa: E402
from broad_comparison import DEFAULT_BROAD, import_trials  # noqa: E402

SETTINGS = MEKF.Settings(declination_rad=0.0)


def forward(rec):
    est = MEKF.run(rec, SETTINGS)
    return est.q, est.elapsed_s


def smoothed(rec):
    est = MEKF.run(rec, SETTINGS, smooth=True)
    return est.q, est.elapsed_s


def timed(fn):
    def call(rec):
        t0 = time.perf_counter()
        q = fn(rec)
        return q, time.perf_counter() - t0
    return call


ROWS = {"MEKF forward": forward, "MEKF smoother (razor-ahrs --smooth; razor-tune --reference smoother)": smoothed,
        "VQF 9D (defaults)": timed(others.vqf_9d), "VQF offline (offlineVQF, defaults)": timed(others.vqf_offline_9d),
        "smoothed angles (razor-tune --reference smoothed, 1 Hz)": timed(smoothed_reference)}


def tuned_against(reference, train, test, recs, masks, pop, gens):
    """The thesis EKF tuned (GA, the robust fitness) on the train trials against a reference
    (truth, or one made without it), then scored against the optical truth on the test trials: the
    mean total error of the nominal and of the tuned set."""
    module = FILTERS["thesis"]
    settings = module.Settings(declination_rad=0.0)
    prepared = []
    for n in train:
        rec = recs[n][np.arange(len(recs[n]))]
        if reference == "smoothed":
            rec.truth_q = smoothed_reference(rec)
        elif reference == "smoother":
            rec.truth_q = MEKF.run(rec, SETTINGS, smooth=True).q
        prepared.append(module.prepare_for(rec, settings))
    fitness = Fitness(prepared, settings, "broad", masks=[masks[n] for n in train])
    space = SearchSpace.around(settings.tunable_vector(), 10.0, settings.TUNABLE)
    best = run_ga(fitness, space, pop, gens, 1).best
    scored = []
    for theta in (space.nominal, best):
        s = settings.with_tunables(theta)
        scored.append(np.mean([attitude_errors(module.run(recs[n], s).q, recs[n].truth_q, masks[n]).total
                               for n in test]))
    return scored


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--broad", default=DEFAULT_BROAD)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--pop", type=int, default=30)
    ap.add_argument("--gens", type=int, default=15)
    args = ap.parse_args()
    if not os.path.isdir(args.broad):
        raise SystemExit(f"no BROAD data at {args.broad} (give --broad DIR)")
    meta = json.load(open(os.path.join(args.broad, "trials.json")))["trials"]
    compile_s = MEKF.compile_seconds("run") + MEKF.compile_seconds("smooth")
    with tempfile.TemporaryDirectory() as tmp:
        _, recs, masks = import_trials(args.broad, tmp)
    names = sorted(recs)
    disturbed = {n: "disturbed" in meta[n]["groups"] for n in names}
    total = {row: {} for row in ROWS}
    rate = {row: [] for row in ROWS}
    for n in names:
        for k in range(args.repeat):
            for row, fn in ROWS.items():
                q, seconds = fn(recs[n])
                rate[row].append(len(recs[n]) / seconds)
                if k == 0:
                    total[row][n] = attitude_errors(q, recs[n].truth_q, masks[n]).total
        print(f"  {n}: " + ", ".join(f"{total[row][n]:.2f}" for row in ROWS), flush=True)

    def mean(row, group=None):
        return float(np.mean([v for n, v in total[row].items() if group is None or disturbed[n] == group]))

    print(f"\n{len(names)} BROAD trials ({sum(not d for d in disturbed.values())} undisturbed, "
          f"{sum(disturbed.values())} disturbed); the MEKF compiled in {compile_s:.1f} s (not counted)\n")
    print("| estimator | total (deg) | undisturbed | disturbed | M samples/s (median) |")
    print("|---|---|---|---|---|")
    for row in ROWS:
        print(f"| {row} | {mean(row):.2f} | {mean(row, False):.2f} | {mean(row, True):.2f} | "
              f"{np.median(rate[row]) / 1e6:.2f} |")
    s, o = "MEKF smoother (razor-ahrs --smooth; razor-tune --reference smoother)", "VQF offline (offlineVQF, defaults)"
    better = sum(total[s][n] < total[o][n] for n in names)
    ratio = np.median(np.array(rate[s]) / np.array(rate[o]))
    print(f"\nsmoother better than offlineVQF on {better} of {len(names)} trials; its speed {ratio:.2f} times "
          "offlineVQF's (median of the paired runs)")

    # as a tuning reference where there is no motion capture, on the motion the zero-speed method
    # is made for (a board turned by hand in place: the slow rotations): the thesis EKF tuned on
    # two trials against each reference, scored against the optical truth on the other two
    slow = [n for n in names if "slow_rotation" in n]
    halves = (slow[0::2], slow[1::2])
    print(f"\nthe thesis EKF tuned against a reference on two slow-rotation trials (population {args.pop}, "
          f"{args.gens} generations), scored against the optical truth on the other two (mean total, deg):\n")
    print("| reference | tuned on | nominal | tuned |")
    print("|---|---|---|---|")
    for reference in ("truth", "smoothed", "smoother"):
        for k, (train, test) in enumerate((halves, halves[::-1])):
            nominal, tuned = tuned_against(reference, train, test, recs, masks, args.pop, args.gens)
            print(f"| {reference} | half {'AB'[k]} | {nominal:.2f} | {tuned:.2f} |", flush=True)


if __name__ == "__main__":
    main()
