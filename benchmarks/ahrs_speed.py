"""The thesis EKF's speed on the thesis's simulation test (50,000 samples at 100 Hz), beside the
`ahrs` package's EKF on the same data in the same run; the parallel kernel that the tuner calls
(many parameter sets over one recording, errors against truth) on one and on two cores; and the
first-call compile time, cold and from the on-disk cache, in fresh processes.

    python benchmarks/ahrs_speed.py [--sets 200] [--repeat 21]

The figures and their goals: docs/benchmarks.md.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import math  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numba  # noqa: E402
import numpy as np  # noqa: E402

from firmware_emu.simulate import simulate  # noqa: E402
from host.ahrs import quaternion as Q  # noqa: E402
from host.ahrs.thesis_ekf import THESIS_EKF  # noqa: E402
from host.ahrs.metrics import BOTH, THESIS, attitude_errors  # noqa: E402
from host.ahrs.settings import ThesisSettings  # noqa: E402

COMPILE = ("import time; t = time.perf_counter(); from host.ahrs.thesis_ekf import THESIS_EKF; "
           "i = time.perf_counter(); THESIS_EKF.compile_seconds('run'); r = time.perf_counter(); "
           "THESIS_EKF.compile_seconds('evaluate'); e = time.perf_counter(); "
           "print(f'{i - t:.2f} {r - i:.2f} {e - r:.2f}')")


def compile_times(cache_dir: str) -> list[float]:
    """(import, run, evaluate) seconds in a fresh process using cache_dir as numba's cache."""
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run([sys.executable, "-c", COMPILE], env=env, capture_output=True, text=True,
                         check=True, cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    return [float(v) for v in out.stdout.split()]


def ahrs_ekf(rec, declination_rad):
    """The `ahrs` package's EKF (NED): it wants the accelerometer pointing down (minus our specific
    force), a magnetic reference by its dip angle, and gives heading from magnetic north."""
    from ahrs.filters import EKF

    q = EKF(gyr=rec.gyro, acc=-rec.accel, mag=rec.mag * 100.0, frequency=rec.rate_hz, frame="NED",
            magnetic_ref=60.0).Q
    return Q.multiply(Q.from_euler([[0.0, 0.0, declination_rad]]), q)  # to true north


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", type=int, default=200, help="parameter sets for the kernel")
    ap.add_argument("--repeat", type=int, default=21)
    ap.add_argument("--skip-compile", action="store_true", help="skip the fresh-process compile timing")
    args = ap.parse_args()

    if not args.skip_compile:
        with tempfile.TemporaryDirectory() as cache:
            cold = compile_times(cache)
            warm = compile_times(cache)
        print(f"first call in a fresh process: cold compile run {cold[1]:.1f} s + evaluate {cold[2]:.1f} s; "
              f"from the disk cache run {warm[1]:.2f} s + evaluate {warm[2]:.2f} s (import {warm[0]:.2f} s)")

    rec, _ = simulate("thesis", 500.0, seed=1)
    settings = ThesisSettings(declination_rad=math.radians(5.0))
    m = THESIS_EKF.prepare_for(rec, settings)
    THESIS_EKF.compile_seconds("run")
    THESIS_EKF.compile_seconds("evaluate")

    ours = [THESIS_EKF.run(m, settings).elapsed_s for _ in range(args.repeat)]
    est = THESIS_EKF.run(m, settings)
    t0 = time.perf_counter()
    q_ahrs = ahrs_ekf(rec, settings.declination_rad)
    theirs = time.perf_counter() - t0
    e_ours, e_ahrs = attitude_errors(est.q, rec.truth_q), attitude_errors(q_ahrs, rec.truth_q)
    n = len(rec)
    print(f"\none filter, {n:,} samples (thesis simulation, 100 Hz):")
    print(f"  ours (thesis EKF)  median {np.median(ours) * 1e3:7.2f} ms  {n / np.median(ours) / 1e6:6.2f} M samples/s"
          f"  (min {min(ours) * 1e3:.2f}, max {max(ours) * 1e3:.2f} ms over {args.repeat} runs)"
          f"  overall RMSE {e_ours.overall:.3f} deg")
    print(f"  ahrs.filters.EKF          {theirs * 1e3:7.0f} ms  {n / theirs / 1e6:6.3f} M samples/s"
          f"  (one run)  overall RMSE {e_ahrs.overall:.3f} deg (its default noises)")
    print(f"  ratio {theirs / np.median(ours):.0f}x")

    rng = np.random.default_rng(0)
    base = settings.tunable_vector()
    thetas = base * np.exp(rng.uniform(-1.0, 1.0, (args.sets, base.size)))  # x/÷ e around nominal
    print(f"\nkernel: {args.sets} parameter sets x {n:,} samples, errors against truth:")
    for which, label in ((THESIS, "thesis RMSE"), (BOTH, "thesis + BROAD errors")):
        for threads in (1, 2):
            numba.set_num_threads(threads)
            THESIS_EKF.evaluate(m, thetas[:2], settings, which=which)
            times = []
            for _ in range(max(3, args.repeat // 4)):
                t0 = time.perf_counter()
                THESIS_EKF.evaluate(m, thetas, settings, which=which)
                times.append(time.perf_counter() - t0)
            rate = args.sets * n / np.median(times)
            print(f"  {label:22s} {threads} core{'s' if threads > 1 else ' '}: median {np.median(times):.2f} s"
                  f"  {rate / 1e6:5.2f} M filter-samples/s")
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)


if __name__ == "__main__":
    main()
