"""Does a set tuned on the thesis's simulation hold elsewhere? Two tunings of `razor-sim thesis --seed 1`
(DoE + GA, BROAD's total error as the fitness): on that recording alone, and with the sensor's noise
model (razor-noise's noise.json from a two-hour stationary log of the same sensor) and the four
simulated runs of `--simulate` added. Each scored with razor-ahrs against the nominal point
(razor-ahrs without --params) on recordings the search never saw: other motions (heading across
+-180 deg, a board turned by hand with rests), the same kind of sensor (the thesis's) but a new
noise seed, a new gyro turn-on bias (N(0, 1 deg/s) per axis) and another declination, given the
way a user gives it (`--declination`, the recording's manifest removed). Every step is the
programs a user runs.

    python benchmarks/tune_generalisation.py [--filter thesis] [--work DIR]

Prints the training figure beside the held-out ones, per recording and their mean.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
# (motion, seed, declination in degrees): none of them the training run's motion, seed or declination (5)
HELD_OUT = [("heading-wrap", 101, 0.0), ("handheld", 102, -8.0), ("handheld", 103, 12.0),
            ("handheld", 104, 3.0), ("heading-wrap", 105, -15.0)]


def tool(name, *args, env=None):
    code = {"razor-sim": "from firmware_emu.cli import sim_main as m",
            "razor-noise": "from host.cli.noise import main as m",
            "razor-tune": "from host.cli.tune import main as m",
            "razor-ahrs": "from host.cli.ahrs import main as m"}[name]
    proc = subprocess.run([sys.executable, "-c", code + "; raise SystemExit(m())", *map(str, args)],
                          capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise SystemExit(f"{name} {' '.join(map(str, args))} failed:\n{proc.stderr}")
    return proc


def total_error(path, *args):
    fd, out = tempfile.mkstemp(suffix=".json")
    os.close(fd)
    try:
        tool("razor-ahrs", path, "--json", out, *args)
        with open(out) as f:
            return json.load(f)["error_deg"]["total"]
    finally:
        os.unlink(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--filter", default="thesis", choices=("thesis", "mekf"))
    ap.add_argument("--work", help="keep the recordings here (default: a temporary folder)")
    args = ap.parse_args()
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    work = args.work or tempfile.mkdtemp(prefix="razor-generalise-")
    os.makedirs(work, exist_ok=True)
    train = os.path.join(work, "train.tlog")
    tool("razor-sim", "--scenario", "thesis", "--seed", 1, "--out", train, "--force")
    still = os.path.join(work, "still.tlog")
    tool("razor-sim", "--scenario", "stationary", "--sensor", "thesis", "--seconds", 7200, "--seed", 7, "--out", still, "--force")
    tool("razor-noise", still, "--out", os.path.join(work, "noise"))
    noise = os.path.join(work, "noise", "noise.json")
    filt = ["--filter", args.filter]
    tunings = {"tuned on the recording": [], "tuned with --noise and --simulate": ["--noise", noise, "--simulate"]}
    tomls = {}
    for label, extra in tunings.items():
        out = os.path.join(work, "tuned_" + ("plain" if not extra else "sim") + f"_{args.filter}")
        proc = tool("razor-tune", train, "--doe", *filt, "--fitness", "broad", "--out", out, *extra, env=env)
        print(f"{label}: {proc.stdout.strip().splitlines()[0]}")
        tomls[label] = os.path.join(out, "tuned.toml")
    cells = "".join(f"{total_error(train, *filt, '--params', t):>12.3f}" for t in tomls.values())
    print(f"\ntotal error (deg){'':29s}{'nominal':>9s}" + "".join(f"{k.split()[-1]:>12s}" for k in tomls))
    print(f"{'training run (thesis, seed 1, declination 5)':46s}{total_error(train, *filt):9.3f}{cells}")
    rows = []
    for motion, seed, declination in HELD_OUT:
        path = os.path.join(work, f"{motion}_{seed}.tlog")
        tool("razor-sim", motion, "--sensor", "thesis", "--seed", seed, "--turn-on-bias", 1,
             "--declination", declination, "--out", path, "--force")
        os.unlink(path[:-5] + ".json")  # as a user's recording from elsewhere: no manifest
        given = ["--declination", declination, *filt]
        row = [total_error(path, *given)] + [total_error(path, *given, "--params", t) for t in tomls.values()]
        rows.append(row)
        print(f"{motion:13s} seed {seed:3d}, declination {declination:+5.1f} deg{'':7s}{row[0]:9.3f}"
              + "".join(f"{v:12.3f}" for v in row[1:]))
    rows = np.array(rows)
    print(f"{'held out, mean':46s}{rows[:, 0].mean():9.3f}" + "".join(f"{v:12.3f}" for v in rows[:, 1:].mean(axis=0)))
    print(f"{'held out, tuned better than nominal on':46s}{'':9s}"
          + "".join(f"{int((rows[:, j] < rows[:, 0]).sum()):>9d} of {len(rows)}" for j in range(1, rows.shape[1])))


if __name__ == "__main__":
    main()
