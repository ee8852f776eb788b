"""Sustained linear acceleration: the MEKF beside the thesis EKF and VQF on the simulated `vehicle`
(a car: turns with up to 0.8 g of centripetal acceleration, speeding up and braking) and `cart`
(a board on a cart: accelerations lasting 2, 5, 10 and 20 s, braking, turns in place) scenarios.

    python benchmarks/sustained_acceleration.py [--seeds 1,2,3,4,5,6] [--minutes 10]

Each recording through the project's own simulator (``razor-sim``: the MPU-9250 model, its noise
and a turn-on bias per seed); every estimator at its defaults, given the simulated site's
declination and the magnetometer's hard iron (VQF: the field with the hard iron taken off, its
heading turned by the declination), and the MEKF once more with its rejection of sustained
accelerations switched off (``accel_reject_rad`` 2: a chord no two directions exceed); the total
error angle's RMSE after the first 30 s (degrees). The figures: docs/filters.md.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import copy  # noqa: E402
import sys  # noqa: E402
from dataclasses import replace  # noqa: E402

import numpy as np  # noqa: E402

from firmware_emu.simulate import simulate  # noqa: E402
from host.ahrs import FILTERS  # noqa: E402
from host.ahrs.metrics import attitude_errors  # noqa: E402
from host.ahrs.quaternion import multiply  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import others  # noqa: E402

SKIP_S = 30.0


def scores(rec, desc, rejection_off: bool = True):
    """Each estimator's total error after SKIP_S; rejection_off: the MEKF once more without its
    rejection of sustained accelerations."""
    model = desc["sensor_model"]
    dec = np.radians(model["earth_field"]["declination_deg"])
    hard_iron = tuple(model["mag"]["hard_iron_gauss"])
    mask = rec.t_s - rec.t_s[0] >= SKIP_S
    out = {}
    for name in ("mekf", "thesis"):
        module = FILTERS[name]
        settings = replace(module.Settings(), declination_rad=dec, mag_hard_iron_gauss=hard_iron)
        est = module.run(rec, settings)
        out[name] = attitude_errors(est.q, rec.truth_q, mask).total
        if name == "mekf":
            out["mekf_bias_end"] = est.bias[-1]
            updates = max(1, est.counters["accel_updates"])
            out["protected"] = est.counters["accel_bias_protected"] / updates
            out["rejected"] = est.counters["accel_rejected"] / updates
            if rejection_off:
                off = module.run(rec, replace(settings, accel_reject_rad=2.0))
                out["mekf_off"] = attitude_errors(off.q, rec.truth_q, mask).total
    calibrated = copy.copy(rec)
    calibrated.mag = rec.mag - np.array(hard_iron)
    turn = np.array([np.cos(dec / 2), 0.0, 0.0, np.sin(dec / 2)])
    out["vqf"] = attitude_errors(multiply(turn, others.vqf_9d(calibrated)), rec.truth_q, mask).total
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="1,2,3,4,5,6")
    ap.add_argument("--minutes", type=float, default=10.0)
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    print(f"total error RMSE after the first {SKIP_S:.0f} s (deg), {args.minutes:g} minutes per run, seeds {seeds}\n")
    print("| scenario | seed | MEKF | MEKF, no rejection | thesis EKF | VQF 9D | MEKF updates rejected | kept from the bias |")
    print("|---|---|---|---|---|---|---|---|")
    for scenario in ("vehicle", "cart"):
        rows = []
        for seed in seeds:
            rec, desc = simulate(scenario, args.minutes * 60.0, seed=seed)
            s = scores(rec, desc)
            rows.append(s)
            print(f"| {scenario} | {seed} | {s['mekf']:.1f} | {s['mekf_off']:.1f} | {s['thesis']:.1f} | {s['vqf']:.1f} | "
                  f"{100 * s['rejected']:.0f} % | {100 * s['protected']:.0f} % |", flush=True)
        mean = {k: np.mean([r[k] for r in rows]) for k in ("mekf", "mekf_off", "thesis", "vqf")}
        print(f"| {scenario} | mean | {mean['mekf']:.1f} | {mean['mekf_off']:.1f} | {mean['thesis']:.1f} | "
              f"{mean['vqf']:.1f} | | |")


if __name__ == "__main__":
    main()
