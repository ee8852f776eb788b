"""The thesis's experiment (section 5.1, tables 5-2 to 5-4): on `razor-sim thesis` data, the nominal
point against the GA and the GA with DoE over many noise seeds: final error (mean and spread), the
generations needed to come within 1 % of the run's final best, and the error on a second simulated
run with another noise seed that the search never saw. Then, on one seed, how close tuning without
motion capture comes: the smoothed-angle reference (the thesis's zero-speed method) and the
innovation likelihood (`--fitness nis`), each scored against the true truth.

    python benchmarks/tuning_study.py [--seeds 10] [--pop 50] [--gens 20]
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from firmware_emu.simulate import simulate  # noqa: E402
from host.ahrs.thesis_ekf import THESIS_EKF  # noqa: E402
from host.ahrs.metrics import THESIS  # noqa: E402
from host.ahrs.settings import ThesisSettings  # noqa: E402
from host.tuning.doe import screen  # noqa: E402
from host.tuning.fitness import Fitness  # noqa: E402
from host.tuning.ga import run_ga  # noqa: E402
from host.tuning.reference import smoothed_reference  # noqa: E402
from host.tuning.space import SearchSpace  # noqa: E402

THESIS_TABLE = {"nominal": 0.7543, "GA": 0.507, "GA with DoE": 0.4819}  # table 5-2, overall, degrees


def overall(m, theta, settings):
    return THESIS_EKF.evaluate(m, theta, settings, which=THESIS)[0].overall


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--pop", type=int, default=50)
    ap.add_argument("--gens", type=int, default=20)
    args = ap.parse_args()
    settings = ThesisSettings(declination_rad=math.radians(5.0))
    nominal = settings.tunable_vector()
    rows = {"nominal": [], "GA": [], "GA with DoE": []}
    val = {k: [] for k in rows}
    gens = {"GA": [], "GA with DoE": []}
    start = time.perf_counter()
    for seed in range(1, args.seeds + 1):
        train = THESIS_EKF.prepare_for(simulate("thesis", 500.0, seed=seed)[0], settings)
        other = THESIS_EKF.prepare_for(simulate("thesis", 500.0, seed=seed + 1000)[0], settings)
        f = Fitness([train], settings, worst_share=None)  # the thesis's fitness: degrees
        ga = run_ga(f, SearchSpace.around(nominal), args.pop, args.gens, seed)
        doe = screen(f, nominal)
        ga_doe = run_ga(f, SearchSpace.from_effects(nominal, doe.effects), args.pop, args.gens, seed)
        for label, theta in (("nominal", nominal), ("GA", ga.best), ("GA with DoE", ga_doe.best)):
            rows[label].append(f(theta)[0])
            val[label].append(overall(other, theta, settings))
        gens["GA"].append(ga.generations_to_within(0.01))
        gens["GA with DoE"].append(ga_doe.generations_to_within(0.01))
        print(f"seed {seed}: nominal {rows['nominal'][-1]:.4f}, GA {rows['GA'][-1]:.4f} "
              f"({gens['GA'][-1]} gens), GA with DoE {rows['GA with DoE'][-1]:.4f} ({gens['GA with DoE'][-1]} gens); "
              f"DoE significant: {', '.join(doe.as_dict()['significant']) or 'none'}", flush=True)
    print(f"\n{args.seeds} seeds in {time.perf_counter() - start:.0f} s; overall error, degrees RMSE "
          f"(mean ± sd over seeds); population {args.pop}, {args.gens} generations\n")
    print("| | thesis (table 5-2) | training run | validation run (other noise seed) | generations to within 1 % of the final best |")
    print("|---|---|---|---|---|")
    for label in rows:
        g = f"{np.mean(gens[label]):.1f} ± {np.std(gens[label], ddof=1):.1f}" if label in gens else ""
        print(f"| {label} | {THESIS_TABLE[label]:.4f} | {np.mean(rows[label]):.4f} ± {np.std(rows[label], ddof=1):.4f} | "
              f"{np.mean(val[label]):.4f} ± {np.std(val[label], ddof=1):.4f} | {g} |")
    diff = np.array(rows["GA with DoE"]) - np.array(rows["GA"])
    print(f"\nGA with DoE minus GA, training error: mean {np.mean(diff):+.4f} deg, better on "
          f"{int(np.sum(diff < 0))} of {args.seeds} seeds")

    print("\nwithout motion capture (seed 1; each tuned set scored against the true truth of the validation run):")
    rec, _ = simulate("thesis", 500.0, seed=1)
    other = THESIS_EKF.prepare_for(simulate("thesis", 500.0, seed=1001)[0], settings)
    truth = THESIS_EKF.prepare_for(rec, settings)
    smoothed = rec[:]
    smoothed.truth_q = smoothed_reference(rec, settings.declination_rad)
    bare = rec[:]
    bare.truth_q = None
    for label, m, objective in (("true truth", truth, "rmse"),
                                ("smoothed reference (--reference smoothed)", THESIS_EKF.prepare_for(smoothed, settings), "rmse"),
                                ("innovation likelihood (--fitness nis)", THESIS_EKF.prepare_for(bare, settings), "nis")):
        result = run_ga(Fitness([m], settings, objective, worst_share=None), SearchSpace.around(nominal),
                        args.pop, args.gens, 1)
        print(f"  {label:45s} validation overall {overall(other, result.best, settings):.4f} deg "
              f"(nominal {overall(other, nominal, settings):.4f})")


if __name__ == "__main__":
    main()
