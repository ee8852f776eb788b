"""The magnetometer fits and their check, on BROAD's trials and on simulated boards: the total
error of the MEKF (its defaults) without a fit, with each fit applied whatever it explains, and
as razor-ahrs --fit-hard-iron / --fit-soft-iron run it (applied only where the check says it
explains the field), with the check's figures.

    python benchmarks/hard_iron_check.py [--broad ../shared/datasets/broad] [--json OUT.json]

BROAD (Laidig, Caruso, Cereatti, Seel, Data 6(7):72, 2021; CC BY 4.0): every trial through
``razor-import broad``, scored on its movement samples. Simulated: ``razor-sim heading-wrap`` (300
s, seed 2, an MPU-9250-like magnetometer with 0.25 gauss of hard iron), as it is; with a magnet
beside the board for its middle third; with a magnet fixed in the room (NED) for its middle
third; and the same two on a calibrated board (its hard iron taken out), scored on every sample.
"""

import argparse
import json
import math
import os
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from broad_comparison import DEFAULT_BROAD, import_trials, trial_groups  # noqa: E402

from firmware_emu.simulate import simulate  # noqa: E402
import host.ahrs.quaternion as Q  # noqa: E402
from host.ahrs.magcal import CalibrationError, HardIronFit, fit_hard_iron, fit_soft_iron  # noqa: E402
from host.ahrs.metrics import attitude_errors  # noqa: E402
from host.ahrs.mekf import MEKF  # noqa: E402

MAGNET = np.array([0.1, 0.05, -0.15])  # gauss


def total(rec, mask, declination_deg, fit=None):
    """The MEKF's total error (deg) on rec, with fit applied (None: the readings as they are)."""
    settings = MEKF.Settings(declination_rad=math.radians(declination_deg))
    if isinstance(fit, HardIronFit):
        settings = MEKF.Settings(declination_rad=settings.declination_rad, mag_hard_iron_gauss=fit.offset_gauss)
    elif fit is not None:
        rec = fit.corrected(rec)
    return attitude_errors(MEKF.run(rec, settings).q, rec.truth_q, mask).total


def score(name, rec, mask, declination_deg):
    row = {"case": name, "none": total(rec, mask, declination_deg)}
    for kind, fitter in (("hard", fit_hard_iron), ("soft", fit_soft_iron)):
        try:
            fit = fitter(rec)
        except CalibrationError as exc:
            row[kind] = {"refused": str(exc)}
            continue
        forced = total(rec, mask, declination_deg, fit)
        row[kind] = {"forced": forced, "checked": forced if fit.check.explains else row["none"],
                     "explains": fit.check.explains, "line": fit.check.line(),
                     "check": {k: getattr(fit.check, k) for k in ("norm_before_gauss", "norm_after_gauss",
                                                                   "dip_before_deg", "dip_after_deg")}}
    return row


def simulated_cases():
    rec, description = simulate("heading-wrap", 300.0, seed=2)
    hard = np.asarray(description["sensor_model"]["mag"]["hard_iron_gauss"])
    declination = description["sensor_model"]["earth_field"]["declination_deg"]
    n = len(rec)
    middle = np.zeros((n, 3))
    middle[n // 3:2 * n // 3] = MAGNET
    in_ned = Q.rotate(Q.conjugate(rec.truth_q), middle)
    for name, mag in (("board's hard iron", rec.mag), ("+ magnet on the board, middle third", rec.mag + middle),
                      ("+ magnet in the room, middle third", rec.mag + in_ned),
                      ("calibrated + magnet on the board, middle third", rec.mag - hard + middle),
                      ("calibrated + magnet in the room, middle third", rec.mag - hard + in_ned)):
        case = rec[:]
        case.mag = mag
        yield f"sim heading-wrap: {name}", case, None, declination


def broad_cases(broad_dir, folder):
    trial_groups(broad_dir)  # one line and an exit where the data is not there
    paths, recs, masks = import_trials(broad_dir, folder)
    for name in sorted(recs):
        yield name, recs[name], masks[name], 0.0


def show(row):
    cells = [f"{row['case'][:48]:48s} {row['none']:6.2f}"]
    for kind in ("hard", "soft"):
        r = row[kind]
        cells.append(f"{'not determined':>22s}" if "refused" in r else
                     f"{r['forced']:6.2f} {r['checked']:6.2f} {'yes' if r['explains'] else 'no':>3s}   ")
    print(" | ".join(cells) + "  " + " / ".join(row[k].get("line", "") for k in ("hard",)), flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--broad", default=DEFAULT_BROAD)
    ap.add_argument("--json")
    args = ap.parse_args()
    print(f"{'case':48s} {'none':>6s} | hard: forced checked applied | soft: forced checked applied")
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for case in list(simulated_cases()) + list(broad_cases(args.broad, folder)):
            rows.append(score(*case))
            show(rows[-1])
    broad = [r for r in rows if not r["case"].startswith("sim")]
    for kind in ("hard", "soft"):
        forced = [r[kind].get("forced", r["none"]) for r in broad]
        checked = [r[kind].get("checked", r["none"]) for r in broad]
        print(f"BROAD mean total, {kind} iron: none {np.mean([r['none'] for r in broad]):.3f}, fit always "
              f"{np.mean(forced):.3f}, fit where the check accepts it {np.mean(checked):.3f} "
              f"(accepted on {sum(r[kind].get('explains', False) for r in broad)} of {len(broad)})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
