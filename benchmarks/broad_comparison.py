"""Our filters against the open estimators on BROAD's real trials (Laidig, Caruso, Cereatti, Seel,
"BROAD - A Benchmark for Robust Inertial Orientation Estimation", Data 6(7):72, 2021; CC BY 4.0).

    python benchmarks/broad_comparison.py [--broad ../shared/datasets/broad] [--pop 50] [--gens 40]
                                          [--filters thesis,...] [--json OUT.json]

Every trial is imported with ``razor-import broad`` and scored with BROAD's metric: the RMSE of
the total, heading and inclination error angles over the movement samples (NaN truth ignored),
averaged over the trials. Run time is per 10,000 samples (our filters: compiled code, the compile
excluded; the others: as their packages run them).

Rows: each of our filters at its nominal point (its default settings) and tuned by ``razor-tune
--fitness broad`` (population 50, 40 generations, the robust fitness and the physical limits) with
two-fold cross-validation: the trials are split in two halves (alternate trials within the
undisturbed and within the disturbed group), one parameter set is tuned on each half and scores
only the other half's trials, so no trial is scored by parameters that saw it. Then VQF (9D,
default parameters), x-io Fusion (package defaults, and its README's settings) and Madgwick
(``ahrs``, default gain). Beside them, for each filter, the set tuned on all twenty trials against
the nominal point per trial (a training figure: those trials are the ones it was tuned on) and the
wall time of that twenty-trial razor-tune run.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import sysconfig  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from host.ahrs import FILTERS  # noqa: E402
from host.ahrs.metrics import attitude_errors  # noqa: E402
from host.ahrs.site import recording_score_mask  # noqa: E402
from protocol import Recording  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import others  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_BROAD = os.path.join(os.path.dirname(os.path.dirname(HERE)), "shared", "datasets", "broad")


def tool(name):
    return os.path.join(sysconfig.get_path("scripts"), name)


def import_trials(broad_dir, folder):
    """Every trial through ``razor-import broad`` into folder: its tlog path, Recording and score
    mask (the movement samples), by trial name."""
    proc = subprocess.run([tool("razor-import"), "broad", broad_dir, "--out", folder], capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(proc.stderr)
    names = sorted(f[:-5] for f in os.listdir(folder) if f.endswith(".tlog"))
    paths = {n: os.path.join(folder, n + ".tlog") for n in names}
    recs = {n: Recording.from_tlog(paths[n]) for n in names}
    return paths, recs, {n: recording_score_mask(paths[n], recs[n]) for n in names}


def trial_groups(broad_dir):
    """Each BROAD trial's group (undisturbed or disturbed) by name, from its trials.json; one line
    and an exit where the folder is not there."""
    if not os.path.isdir(broad_dir):
        raise SystemExit(f"no BROAD data at {broad_dir} (give --broad DIR)")
    meta = json.load(open(os.path.join(broad_dir, "trials.json")))["trials"]
    return {n: "disturbed" if "disturbed" in m["groups"] else "undisturbed" for n, m in meta.items()}


def folds(names, groups):
    """Two halves: alternate trials within each group."""
    a, b = [], []
    for g in ("undisturbed", "disturbed"):
        members = [n for n in names if groups[n] == g]
        a += members[0::2]
        b += members[1::2]
    return a, b


def tune(module_name, train_paths, out, pop, gens, seed, *extra):
    argv = [tool("razor-tune"), train_paths[0], "--train", *train_paths[1:], "--filter", module_name,
            "--fitness", "broad", "--pop", str(pop), "--gens", str(gens), "--seed", str(seed), "--out", out, *extra]
    t0 = time.perf_counter()
    proc = subprocess.run(argv, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"razor-tune failed: {proc.stderr.strip().splitlines()[-1]}")
    return os.path.join(out, "tuned.toml"), time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--broad", default=DEFAULT_BROAD)
    ap.add_argument("--pop", type=int, default=50)
    ap.add_argument("--gens", type=int, default=40)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--filters", default=",".join(FILTERS))
    ap.add_argument("--json", metavar="OUT.json")
    args = ap.parse_args()
    groups = trial_groups(args.broad)

    with tempfile.TemporaryDirectory() as tmp:
        paths, recs, masks = import_trials(args.broad, tmp)
        names = sorted(paths)
        total_samples = sum(len(r) for r in recs.values())
        fold_a, fold_b = folds(names, groups)
        print(f"{len(names)} BROAD trials ({sum(groups[n] == 'undisturbed' for n in names)} undisturbed, "
              f"{sum(groups[n] == 'disturbed' for n in names)} disturbed), {total_samples:,} samples; "
              f"folds: A = {', '.join(n[:2] for n in fold_a)}; B = {', '.join(n[:2] for n in fold_b)}",
              flush=True)

        results = {}  # row -> {"trials": {name: errors}, "s_per_10k": float}

        def score(row, name, q, seconds):
            e = attitude_errors(q, recs[name].truth_q, masks[name])
            entry = results.setdefault(row, {"trials": {}, "seconds": 0.0, "samples": 0})
            entry["trials"][name] = {"total": e.total, "heading": e.heading_broad, "inclination": e.inclination}
            entry["seconds"] += seconds
            entry["samples"] += len(recs[name])

        tuned_info = {}
        label = {"thesis": "thesis EKF", "mekf": "MEKF"}
        for fname in args.filters.split(","):
            module = FILTERS[fname]
            module.compile_seconds("run")
            nominal = module.Settings(declination_rad=0.0)  # BROAD's heading is magnetic
            for n in names:
                est = module.run(recs[n], nominal)
                score(f"{label.get(fname, fname)}, nominal", n, est.q, est.elapsed_s)
            for fold, train, test in (("A", fold_a, fold_b), ("B", fold_b, fold_a)):
                toml, took = tune(fname, [paths[n] for n in train], os.path.join(tmp, f"tune-{fname}-{fold}"),
                                  args.pop, args.gens, args.seed)
                tuned = module.read_settings(toml)
                tuned_info[f"{fname} fold {fold}"] = {"trained_on": train, "scored_on": test,
                                                      "tuning_s": took, "params": tuned.tunables_in_units()}
                print(f"  {fname}: tuned on fold {fold} in {took:.0f} s", flush=True)
                for n in test:
                    est = module.run(recs[n], tuned)
                    score(f"{label.get(fname, fname)}, tuned (cross-validated)", n, est.q, est.elapsed_s)
            toml, took = tune(fname, [paths[n] for n in names], os.path.join(tmp, f"tune-{fname}-all"),
                              args.pop, args.gens, args.seed, "--cv", "2")
            report = json.load(open(os.path.join(tmp, f"tune-{fname}-all", "tune.json")))
            tuned = module.read_settings(os.path.join(tmp, f"tune-{fname}-all", "candidate.toml"))
            everything = {}
            for n in names:
                est = module.run(recs[n], tuned)
                everything[n] = attitude_errors(est.q, recs[n].truth_q, masks[n]).total
            tuned_info[f"{fname} all"] = {"trained_on": names, "tuning_s": took, "ga_s": report["ga"]["elapsed_s"],
                                          "params": tuned.tunables_in_units(), "total": everything,
                                          "cv": report["cv"], "recommendation": report["recommendation"]}
            print(f"  {fname}: tuned on all twenty in {took:.0f} s (its search {report['ga']['elapsed_s']:.0f} s)",
                  flush=True)
        for row, fn in others.ESTIMATORS.items():
            for n in names:
                t0 = time.perf_counter()
                q = fn(recs[n])
                score(row, n, q, time.perf_counter() - t0)
            print(f"  {row}: done", flush=True)

    def mean(row, key, group=None):
        vals = [v[key] for n, v in results[row]["trials"].items() if group in (None, groups[n])]
        return float(np.mean(vals))

    print("\n| estimator | total | heading | inclination | undisturbed total | disturbed total | ms per 10,000 samples |")
    print("|---|---|---|---|---|---|---|")
    for row, r in results.items():
        ms = r["seconds"] / r["samples"] * 1e4 * 1e3
        print(f"| {row} | {mean(row, 'total'):.2f} | {mean(row, 'heading'):.2f} | {mean(row, 'inclination'):.2f} | "
              f"{mean(row, 'total', 'undisturbed'):.2f} | {mean(row, 'total', 'disturbed'):.2f} | {ms:.1f} |")
    print("\nper trial, total error RMSE (deg):\n")
    rows = list(results)
    print("| trial | " + " | ".join(rows) + " |")
    print("|---" * (len(rows) + 1) + "|")
    for n in names:
        print(f"| {n} | " + " | ".join(f"{results[r]['trials'][n]['total']:.2f}" for r in rows) + " |")
    vqf = "VQF 9D (defaults)"
    print("\none parameter set tuned on one fold, scored on the other fold's trials only (mean total, deg):\n")
    print("| filter | tuned on | scored on | nominal | tuned | tuned better on | VQF (defaults), same trials |")
    print("|---|---|---|---|---|---|---|")
    for fname in args.filters.split(","):
        row = f"{label.get(fname, fname)}, tuned (cross-validated)"
        nominal_row = f"{label.get(fname, fname)}, nominal"
        for train, test, name in (("A", fold_b, "B"), ("B", fold_a, "A")):
            ours = [results[row]["trials"][n]["total"] for n in test]
            nominal = [results[nominal_row]["trials"][n]["total"] for n in test]
            theirs = np.mean([results[vqf]["trials"][n]["total"] for n in test])
            better = sum(o < m for o, m in zip(ours, nominal))
            print(f"| {label.get(fname, fname)} | fold {train} | fold {name} | {np.mean(nominal):.2f} | "
                  f"{np.mean(ours):.2f} | {better} of {len(test)} | {theirs:.2f} |")
    print("\nthe set tuned on all twenty trials (training figures: it saw every one), total error (deg):\n")
    fnames = args.filters.split(",")
    print("| trial | " + " | ".join(f"{label.get(f, f)} nominal | {label.get(f, f)} tuned on all" for f in fnames) + " |")
    print("|---" * (1 + 2 * len(fnames)) + "|")
    for n in names:
        cells = []
        for f in fnames:
            cells += [f"{results[f'{label.get(f, f)}, nominal']['trials'][n]['total']:.2f}",
                      f"{tuned_info[f'{f} all']['total'][n]:.2f}"]
        print(f"| {n} | " + " | ".join(cells) + " |")
    cells = []
    for f in fnames:
        nominal = [results[f"{label.get(f, f)}, nominal"]["trials"][n]["total"] for n in names]
        tuned = [tuned_info[f"{f} all"]["total"][n] for n in names]
        cells += [f"{np.mean(nominal):.2f}", f"{np.mean(tuned):.2f} (better on {sum(t < m for t, m in zip(tuned, nominal))})"]
    print("| mean | " + " | ".join(cells) + " |")
    for f in fnames:
        info = tuned_info[f"{f} all"]
        cv = info["cv"]
        print(f"- {label.get(f, f)}: `razor-tune --cv 2` over the twenty trials: {info['tuning_s']:.0f} s in all, "
              f"the search over all twenty {info['ga_s']:.0f} s (population {args.pop}, {args.gens} generations); "
              f"its own cross-validation: nominal {cv['nominal_mean']:.2f}, tuned {cv['tuned_mean']:.2f} deg, "
              f"tuned better on {cv['better']} of {cv['recordings']}; its recommendation: {info['recommendation']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"trials": names, "groups": groups, "folds": {"A": fold_a, "B": fold_b},
                       "results": results, "tuning": tuned_info}, f, indent=1)


if __name__ == "__main__":
    main()
