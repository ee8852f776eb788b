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
- whether a recording's direction is its own or the motion's: the cosine between the gradients of
  the first and the second half of one recording's scored samples (the same run of the filter,
  scored on each half), against the cosine between a half of one recording and the other half of
  another; and between two BROAD trials of the same motion recorded in another session (names that
  differ only in the session letter: 01/02, 04/05, 10/11, 28/29/30); and, to show that the
  gradients are not noise of the finite differences, the cosine between each trial's gradient at
  the step and at half of it;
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


def half_masks(mask, n):
    """The first and the second half of a recording's scored samples (all n when mask is None)."""
    mask = np.ones(n, bool) if mask is None else np.asarray(mask, bool)
    scored = np.flatnonzero(mask)
    cut = scored[len(scored) // 2]
    first, second = mask.copy(), mask.copy()
    first[cut:] = False
    second[:cut] = False
    return first, second


def unit_rows(g):
    return g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)


def split_half(recordings, masks, settings, step):
    """(the mean cosine between one recording's two halves, the mean cosine between a half of one
    recording and the other half of another)."""
    halves = [half_masks(m, r.time_usec.size) for r, m in zip(recordings, masks)]
    first = unit_rows(gradients(recordings, [h[0] for h in halves], settings, step))
    second = unit_rows(gradients(recordings, [h[1] for h in halves], settings, step))
    c = first @ second.T
    off = ~np.eye(len(c), dtype=bool)
    return float(np.diag(c).mean()), float(c[off].mean())


def session_pairs(trials):
    """Pairs of BROAD trials of one motion in two sessions: names equal but for the number and the
    final session letter (01_undisturbed_slow_rotation_A, 02_undisturbed_slow_rotation_B)."""
    motion = {}
    for n in trials:
        head, _, letter = n.rpartition("_")
        if len(letter) == 1 and letter.isupper():
            motion.setdefault(head.split("_", 1)[1], []).append(n)
    return [(a, b) for group in motion.values() for i, a in enumerate(group) for b in group[i + 1:]]


def mean_cosine(g):
    unit = unit_rows(g)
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
        subprocess.run([bc.tool("razor-sim"), "--scenario", "handheld", "--out", path, "--seconds", "300", "--seed",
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
        g_half_step = gradients([recs[n] for n in trials], [masks[n] for n in trials], settings, args.step / 2)
        halves = split_half([recs[n] for n in trials], [masks[n] for n in trials], settings, args.step)
        sims = simulated(tmp, args.sims) if args.sims else []
        gs = gradients(sims, [None] * len(sims), settings, args.step) if sims else None
        sim_halves = split_half(sims, [None] * len(sims), settings, args.step) if sims else None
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
    unit = unit_rows(g)
    pairs = session_pairs(trials)
    same = [float(unit[index[a]] @ unit[index[b]]) for a, b in pairs]
    print(f"- the finite differences: a trial's gradient at step x/÷ e^{args.step / 2:g} against the one at "
          f"e^{args.step:g}, mean cosine {(unit * unit_rows(g_half_step)).sum(axis=1).mean():+.2f}")
    print(f"- one recording's own direction: the cosine between the two halves of one BROAD trial, "
          f"mean {halves[0]:+.2f}; between a half of one trial and the other half of another, "
          f"{halves[1]:+.2f}")
    if sim_halves is not None:
        print(f"- the same for the simulated runs: {sim_halves[0]:+.2f} within a run, "
              f"{sim_halves[1]:+.2f} across two")
    if pairs:
        print(f"- one motion, another session ({len(pairs)} pairs: "
              + ", ".join(f"{a[:2]}/{b[:2]} {c:+.2f}" for (a, b), c in zip(pairs, same))
              + f"): mean cosine {np.mean(same):+.2f}")
    if args.per_trial:
        print("\n| trial | " + " | ".join(names) + " |")
        print("|---|" + "---|" * len(names))
        for n, row in zip(trials, g):
            print(f"| {n} | " + " | ".join(f"{x:+.2f}" for x in row) + " |")


if __name__ == "__main__":
    main()
