"""How the MEKF's defaults were chosen, and what they score on BROAD trials that never saw them.

    python benchmarks/mekf_defaults.py [--broad ../shared/datasets/broad] [--json OUT.json]

The model's constants that no sensor datasheet fixes (the low-pass of the specific force
``accel_tau_s``, the bias wander ``bias_sigma_rad_s``, the rate-proportional noise
``gyro_rate_noise_rt_s``, the field's heading noise ``mag_sigma_rad``) are chosen on a small grid
by the mean total error over BROAD trials, ties (points within TIE_DEG of the best) broken by the
simulated `vehicle` (the sustained accelerations BROAD does not have: a car's turns and speed
changes, 5 minutes, seed 1); the gyro's group delay is the MPU-9250 datasheet's at the firmware's
default low-pass (5.9 ms), not fitted. The defaults a user gets are the point so chosen on all
twenty trials. That choice is scored honestly by two-fold cross-validation (the folds
of ``broad_comparison.py``): the procedure run on fold A picks the point that scores fold B, and
vice versa, so every trial is scored by settings chosen without it. Beside it: VQF (9D, package
defaults) on the same trials, and the previous defaults.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import itertools  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from dataclasses import replace  # noqa: E402

import numpy as np  # noqa: E402

from firmware_emu.simulate import simulate  # noqa: E402
from host.ahrs.mekf import MEKF  # noqa: E402
from host.ahrs.metrics import attitude_errors  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import broad_comparison as bc  # noqa: E402
import others  # noqa: E402

DEG = np.pi / 180
GRID = {"accel_tau_s": [1.0, 2.0], "bias_sigma_rad_s": [0.01 * DEG, 0.02 * DEG, 0.05 * DEG],
        "gyro_rate_noise_rt_s": [0.0002, 0.0005], "mag_sigma_rad": [1.0 * DEG, 2.0 * DEG]}
PREVIOUS = {"accel_tau_s": 1.0, "bias_sigma_rad_s": 0.05 * DEG}  # the defaults before this choice
TIE_DEG = 0.02  # grid points this close on BROAD's mean are told apart by the vehicle


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--broad", default=bc.DEFAULT_BROAD)
    ap.add_argument("--json", metavar="OUT.json")
    args = ap.parse_args()
    groups = bc.trial_groups(args.broad)
    with tempfile.TemporaryDirectory() as tmp:
        paths, recs, masks = bc.import_trials(args.broad, tmp)
    names = sorted(paths)
    fold_a, fold_b = bc.folds(names, groups)

    def scores(settings):
        return {n: attitude_errors(MEKF.run(recs[n], settings).q, recs[n].truth_q, masks[n]).total for n in names}

    base = MEKF.Settings(declination_rad=0.0)  # BROAD's heading is magnetic
    vqf = {n: attitude_errors(others.vqf_9d(recs[n]), recs[n].truth_q, masks[n]).total for n in names}
    grid = [dict(zip(GRID, values)) for values in itertools.product(*GRID.values())]
    table = [(point, scores(replace(base, **point))) for point in grid]
    mean = lambda s, ns: float(np.mean([s[n] for n in ns]))
    car, car_desc = simulate("vehicle", 300.0, seed=1)
    car_model = car_desc["sensor_model"]
    car_base = replace(base, declination_rad=np.radians(car_model["earth_field"]["declination_deg"]),
                       mag_hard_iron_gauss=tuple(car_model["mag"]["hard_iron_gauss"]))
    later = car.t_s - car.t_s[0] >= 30.0
    vehicle = [attitude_errors(MEKF.run(car, replace(car_base, **point)).q, car.truth_q, later).total
               for point, _ in table]

    def choose(trials):
        best = min(mean(s, trials) for _, s in table)
        return min((k for k, (_, s) in enumerate(table) if mean(s, trials) <= best + TIE_DEG),
                   key=lambda k: vehicle[k])

    best_all = table[choose(names)]
    print(f"vehicle (total, deg) over the grid: {min(vehicle):.1f} to {max(vehicle):.1f}; "
          f"at the choice {vehicle[choose(names)]:.1f}")
    held, chosen = {}, {}
    for train, test, label in ((fold_a, fold_b, "A"), (fold_b, fold_a, "B")):
        point, s = table[choose(train)]
        chosen[label] = point
        held.update({n: s[n] for n in test})
    previous = scores(replace(base, **PREVIOUS))
    defaults = scores(base)

    und = [n for n in names if groups[n] == "undisturbed"]
    dis = [n for n in names if groups[n] == "disturbed"]
    units = lambda p: {k: (round(v / DEG, 4) if k.endswith("_rad") or k.endswith("_rad_s") else v) for k, v in p.items()}
    print(f"grid of {len(grid)} points over {len(names)} trials; chosen on all twenty: {units(best_all[0])}")
    if any(not np.isclose(getattr(base, k), v) for k, v in best_all[0].items()):
        print("NOTE: the MEKF's defaults are not this grid point: update MekfSettings")
    print(f"chosen on fold A (scores B): {units(chosen['A'])}; on fold B (scores A): {units(chosen['B'])}")
    print("\n| MEKF settings | scored on | total (deg) | undisturbed | disturbed | better than VQF on |")
    print("|---|---|---|---|---|---|")
    rows = (("chosen on the other fold (cross-validated)", held, "trials it never saw"),
            ("the defaults (chosen on all twenty)", defaults, "the trials it was chosen on"),
            ("the previous values (tau 1 s, bias 0.05 deg/s), this model", previous, "all twenty"),
            ("VQF 9D (defaults)", vqf, "all twenty"))
    for label, s, on in rows:
        better = "" if s is vqf else f"{sum(s[n] < vqf[n] for n in names)} of {len(names)}"
        print(f"| {label} | {on} | {mean(s, names):.2f} | {mean(s, und):.2f} | {mean(s, dis):.2f} | {better} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"chosen_all": units(best_all[0]), "chosen": {k: units(v) for k, v in chosen.items()},
                       "cross_validated": held, "defaults": defaults, "previous": previous, "vqf": vqf}, f, indent=1)


if __name__ == "__main__":
    main()
