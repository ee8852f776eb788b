"""Do the recordings agree on which way to tune? The MEKF's error gradient at its nominal point, per
recording, on BROAD's twenty trials and, for contrast, on simulated power-ons of one sensor.

    python benchmarks/tune_agreement.py [--broad ../shared/datasets/broad] [--step 0.3] [--sims 6]
                                        [--per-trial]

For every tunable, d ln(error) / d ln(parameter) at the nominal point (the MEKF's defaults), by
central differences of step x/÷ e^step, per recording (BROAD's total error over the movement
samples; for the simulated runs the total error over the run). A tuning can hold on recordings it
never saw only as far as the recordings agree on these directions, so the script prints:

- per parameter, the mean gradient over the recordings, its t statistic (mean / standard error) and
  how many recordings share the mean's sign, over BROAD's twenty and within each of the two folds of
  ``benchmarks/broad_comparison.py``;
- the mean cosine similarity between two recordings' gradient vectors (1: all agree, 0: unrelated),
  the norm of the mean gradient beside the mean norm of one recording's, and the largest abs(t);
- for each fold, the mean descent direction of its trials and on how many of the other fold's
  trials the error falls along it;
- with ``--per-trial``, every trial's gradient.

The simulated runs are ``razor-sim handheld`` (300 s, declination 0, a gyro turn-on bias from N(0,
2 deg/s) per axis), one sensor model and a new noise seed and turn-on bias each.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402

import numpy as np  # noqa: E402

from host.ahrs import FILTERS  # noqa: E402
from host.tuning.doe import sharing_sign  # noqa: E402
from host.tuning.fitness import Fitness  # noqa: E402
from protocol import Recording  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import broad_comparison as bc  # noqa: E402

MEKF = FILTERS["mekf"]


def gradients(recordings, masks, settings, step):
    """(recordings, tunables): d ln(total error) / d ln(parameter) at the settings' point."""
    nominal = settings.tunable_vector()
    thetas = []
    for i in range(nominal.size):
        for sign in (1.0, -1.0):
            theta = nominal.copy()
            theta[i] *= np.exp(sign * step)
            thetas.append(theta)
    fitness = Fitness([MEKF.prepare_for(r, settings) for r in recordings], settings, "broad", masks=masks,
                      worst_share=None)
    per = np.log(fitness.per(np.array(thetas)))  # (recordings, 2 P): +step, -step for each parameter
    return (per[:, 0::2] - per[:, 1::2]) / (2 * step)


def mean_cosine(g):
    unit = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
    c = unit @ unit.T
    n = len(g)
    return float((c.sum() - n) / (n * (n - 1)))


def agreement_rows(g, names):
    """Per parameter: mean, t, recordings sharing the mean's sign."""
    mean = g.mean(axis=0)
    se = g.std(axis=0, ddof=1) / np.sqrt(len(g))
    same = sharing_sign(g, mean)
    return [(n, m, m / s if s > 0 else 0.0, int(k)) for n, m, s, k in zip(names, mean, se, same)]


def print_table(title, blocks, names):
    print(f"\n{title}")
    print("| parameter | " + " | ".join(f"{label}: mean, t, same sign" for label, _ in blocks) + " |")
    print("|---|" + "---|" * len(blocks))
    rows = [agreement_rows(g, names) for _, g in blocks]
    for i, n in enumerate(names):
        cells = [f"{r[i][1]:+.3f}, {r[i][2]:+.1f}, {r[i][3]} of {len(g)}" for r, (_, g) in zip(rows, blocks)]
        print(f"| {n} | " + " | ".join(cells) + " |")
    print("| mean cosine between two recordings | " + " | ".join(f"{mean_cosine(g):+.2f}" for _, g in blocks) + " |")
    print("| norm of the mean gradient / mean norm of one recording's | "
          + " | ".join(f"{np.linalg.norm(g.mean(axis=0)):.2f} / {np.linalg.norm(g, axis=1).mean():.2f}"
                       for _, g in blocks) + " |")
    print("| largest abs(t) | " + " | ".join(f"{max(abs(row[2]) for row in r):.1f}" for r in rows) + " |")


def simulated(folder, count):
    recs = []
    for i in range(count):
        path = os.path.join(folder, f"sim{i}.tlog")
        subprocess.run([bc.tool("razor-sim"), "handheld", "--out", path, "--duration", "300", "--seed",
                        str(500 + i), "--turn-on-bias", "2", "--declination", "0"], check=True,
                       capture_output=True)
        recs.append(Recording.from_tlog(path))
    return recs


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--broad", default=bc.DEFAULT_BROAD)
    ap.add_argument("--step", type=float, default=0.3)
    ap.add_argument("--sims", type=int, default=6)
    ap.add_argument("--per-trial", action="store_true", help="print every BROAD trial's gradient too")
    args = ap.parse_args()
    groups = bc.trial_groups(args.broad)
    settings = MEKF.Settings(declination_rad=0.0)
    names = [t.name for t in settings.TUNABLE]
    with tempfile.TemporaryDirectory() as tmp:
        paths, recs, masks = bc.import_trials(args.broad, os.path.join(tmp, "broad"))
        trials = sorted(paths)
        fold_a, fold_b = bc.folds(trials, groups)
        g = gradients([recs[n] for n in trials], [masks[n] for n in trials], settings, args.step)
        sims = simulated(tmp, args.sims) if args.sims else []
        gs = gradients(sims, [None] * len(sims), settings, args.step) if sims else None
    index = {n: i for i, n in enumerate(trials)}
    ga, gb = g[[index[n] for n in fold_a]], g[[index[n] for n in fold_b]]
    blocks = [(f"BROAD, {len(trials)} trials", g), ("fold A", ga), ("fold B", gb)]
    if gs is not None:
        blocks.append((f"razor-sim handheld, {len(gs)} runs", gs))
    print_table(f"d ln(total error) / d ln(parameter) at the MEKF's nominal point (step x/÷ e^{args.step:g})",
                blocks, names)
    print()
    for label, train, test in (("A", ga, gb), ("B", gb, ga)):
        d = -train.mean(axis=0)
        print(f"- the mean descent direction of fold {label}: the error falls along it on "
              f"{int((train @ d < 0).sum())} of {len(train)} of its own trials and on "
              f"{int((test @ d < 0).sum())} of {len(test)} of the other fold's")
    if gs is not None:
        half = len(gs) // 2
        d = -gs[:half].mean(axis=0)
        print(f"- the simulated runs: the mean descent direction of the first {half} runs lowers the error "
              f"on {int((gs[half:] @ d < 0).sum())} of the other {len(gs) - half}")
    if args.per_trial:
        print("\n| trial | " + " | ".join(names) + " |")
        print("|---|" + "---|" * len(names))
        for n, row in zip(trials, g):
            print(f"| {n} | " + " | ".join(f"{x:+.2f}" for x in row) + " |")


if __name__ == "__main__":
    main()
