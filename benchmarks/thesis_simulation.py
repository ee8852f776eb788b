"""The thesis's simulation test (section 5.1, table 5-2) with our thesis EKF at the thesis's nominal
design point (GM sigma 0.01 deg/s, tau 100 s, R 0.5 deg per angle), over several noise seeds; and the
heading-wrap scenario (heading across +-180 degrees, pitch to 75 degrees, an uncalibrated
magnetometer whose hard iron is fitted from the same turns).

    python benchmarks/thesis_simulation.py [--seeds 10]

Prints the error table (degrees RMSE) beside the thesis's row for its nominal point.
"""

import argparse
import math
from dataclasses import replace

import numpy as np

from firmware_emu.simulate import simulate
from host.ahrs.thesis_ekf import THESIS_EKF
from host.ahrs.magcal import fit_hard_iron
from host.ahrs.metrics import attitude_errors, per_sample_errors
from host.ahrs.settings import ThesisSettings

THESIS_NOMINAL = (0.1763, 0.2912, 0.6731, 0.7543)  # table 5-2: roll, pitch, heading, overall


def row(label, values):
    return f"| {label} | " + " | ".join(f"{v:.4f}" for v in values) + " |"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    args = ap.parse_args()
    settings = ThesisSettings(declination_rad=math.radians(5.0))  # the simulator's field
    errs = []
    for seed in range(1, args.seeds + 1):
        rec, _ = simulate("thesis", 500.0, seed=seed)
        errs.append(attitude_errors(THESIS_EKF.run(rec, settings).q, rec.truth_q))
    table = np.array([[e.roll, e.pitch, e.heading, e.overall] for e in errs])
    print("| test | roll | pitch | heading | overall |\n|---|---|---|---|---|")
    print(row("thesis, table 5-2, nominal", THESIS_NOMINAL))
    print(row("ours, nominal, seed 1", table[0]))
    print(row(f"ours, nominal, mean of {args.seeds} seeds", table.mean(axis=0)))
    print(row(f"ours, nominal, sd over {args.seeds} seeds", table.std(axis=0, ddof=1)))
    print(f"\nBROAD angles, mean over seeds: total {np.mean([e.total for e in errs]):.4f}, heading "
          f"{np.mean([e.heading_broad for e in errs]):.4f}, inclination "
          f"{np.mean([e.inclination for e in errs]):.4f} deg")

    print("\nheading-wrap, 300 s (hard iron fitted from the recording):")
    for seed in (1, 2, 3):
        rec, description = simulate("heading-wrap", 300.0, seed=seed)
        fit = fit_hard_iron(rec)
        est = THESIS_EKF.run(rec, replace(settings, mag_hard_iron_gauss=fit.offset_gauss))
        e = attitude_errors(est.q, rec.truth_q)
        per, used = per_sample_errors(est.q, rec.truth_q)
        print(f"  seed {seed}: overall {e.overall:.3f}, total {e.total:.3f}, worst sample "
              f"{np.degrees(per[used, 3]).max():.2f} deg; chart changes {est.counters['chart_changes']}; "
              f"hard iron error {1e3 * np.abs(np.subtract(fit.offset_gauss, description['sensor_model']['mag']['hard_iron_gauss'])).max():.1f} mG")


if __name__ == "__main__":
    main()
