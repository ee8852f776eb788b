"""The gyro bias on motion that can fool a filter's own tests: the MEKF beside the thesis EKF and
VQF, each seed a new power-on (its own turn-on bias).

    python benchmarks/bias_witness.py [--seeds 1,2,3] [--scenarios weaving,vehicle,...]
                                      [--turn-on-bias 1.0] [--minutes 10] [--json OUT.json]

Scenarios (``razor-sim``'s, the MPU-9250 model on the emulated board's timed hardware): `weaving`
(a car at walking pace turning +-29 deg/s every 10-15 s: a force of gravity's size that is not
gravity's direction), `vehicle`, `cart`, `turntable` (10-30 deg/s), `curves` (steady curves
of 17-33 deg/s) and `heading-wrap` (turns through 75 degrees of pitch, where a wrong bias once
locked itself in). Every estimator at its defaults, given the site's declination and the hard iron,
as ``sustained_acceleration.py`` runs them. Per run: the total error angle's RMSE after the first
30 s (degrees), and the MEKF's final gyro bias against the truth's (the largest axis's error,
deg/s; the truth: ``host.ahrs.site.emulator_gyro_bias``, the turn-on bias plus the temperature's
share at the last sample, the Gauss-Markov wander of 0.005 deg/s left out). The figures: docs/filters.md.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402

import numpy as np  # noqa: E402

from firmware_emu.simulate import sensor_model, simulate  # noqa: E402
from host.ahrs.site import emulator_gyro_bias  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import sustained_acceleration as sa  # noqa: E402

SCENARIOS = ("weaving", "vehicle", "cart", "turntable", "curves", "heading-wrap")
BIAS_LIMIT_DEG_S = 0.5  # issue 32's bound on the final bias error
DEG = np.pi / 180


def run(scenario: str, seed: int, minutes: float, turn_on_bias: float) -> dict:
    model = sensor_model(scenario, turn_on_bias_deg_s=turn_on_bias, seed=seed)
    rec, desc = simulate(scenario, minutes * 60.0, seed=seed, model=model)
    out = sa.scores(rec, desc, rejection_off=False)
    truth = emulator_gyro_bias(desc, rec.temperature[-1:]).rad_s[0]
    out["bias_error_deg_s"] = float(np.abs(out.pop("mekf_bias_end") - truth).max() / DEG)
    out["truth_bias_deg_s"] = [float(v / DEG) for v in truth]
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    ap.add_argument("--turn-on-bias", type=float, default=1.0, help="its standard deviation per axis, deg/s")
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--json")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    print(f"{args.minutes:g} minutes per run, turn-on bias N(0, {args.turn_on_bias:g} deg/s) per axis and seed; "
          f"total error RMSE after the first {sa.SKIP_S:.0f} s (deg)\n")
    print("| scenario | seed | MEKF | thesis EKF | VQF 9D | MEKF final bias error (deg/s) | below both | bias within "
          f"{BIAS_LIMIT_DEG_S} |")
    print("|---|---|---|---|---|---|---|---|")
    results, failures = [], 0
    for scenario in args.scenarios.split(","):
        for seed in seeds:
            s = run(scenario, seed, args.minutes, args.turn_on_bias)
            below = s["mekf"] < min(s["thesis"], s["vqf"])
            within = s["bias_error_deg_s"] <= BIAS_LIMIT_DEG_S
            failures += (not below) + (not within)
            results.append({"scenario": scenario, "seed": seed, **s})
            print(f"| {scenario} | {seed} | {s['mekf']:.2f} | {s['thesis']:.2f} | {s['vqf']:.2f} | "
                  f"{s['bias_error_deg_s']:.3f} | {'yes' if below else 'NO'} | {'yes' if within else 'NO'} |",
                  flush=True)
    print(f"\n{failures} figure(s) missed")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
