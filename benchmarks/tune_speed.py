"""The thesis-sized tuning run: 50,000 samples (the thesis's simulation test), population 50, 20
generations, 1,000 filter runs, with the compile cache warm; beside it in the same run, the same
population evaluated one filter run at a time (``run`` per individual, what a per-run tuner does),
timed over one generation and scaled to the run's 1,000 evaluations. Then where the kernel's time
goes: its CPU time per filter-sample on one thread, the filter's step alone (no error sums) and with
the thesis's error sums, and the wall time on both cores.

    python benchmarks/tune_speed.py [--repeat 3]

The figures, their goal and the thesis's own time for the same size of run: docs/benchmarks.md.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import numba  # noqa: E402
import numpy as np  # noqa: E402

from firmware_emu.simulate import simulate  # noqa: E402
from host.ahrs.thesis_ekf import THESIS_EKF  # noqa: E402
from host.ahrs.metrics import THESIS, attitude_errors  # noqa: E402
from host.ahrs.settings import ThesisSettings  # noqa: E402
from host.tuning.fitness import Fitness  # noqa: E402
from host.tuning.ga import run_ga  # noqa: E402
from host.tuning.space import SearchSpace  # noqa: E402

THESIS_MINUTES = 90.41


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    rec, _ = simulate("thesis", 500.0, seed=1)
    settings = ThesisSettings(declination_rad=math.radians(5.0))
    m = THESIS_EKF.prepare_for(rec, settings)
    THESIS_EKF.compile_seconds("run")
    THESIS_EKF.compile_seconds("evaluate")
    fitness = Fitness([m], settings, worst_share=None)  # the thesis's fitness: degrees
    space = SearchSpace.around(settings.tunable_vector())
    times, results = [], []
    for seed in range(args.repeat):
        t0 = time.perf_counter()
        results.append(run_ga(fitness, space, pop=50, gens=20, seed=seed))
        times.append(time.perf_counter() - t0)
    evaluations = results[0].evaluations

    population = space.from_genes(np.random.default_rng(0).uniform(space.gene_lower, space.gene_upper, (50, 9)))
    t0 = time.perf_counter()
    for theta in population:
        attitude_errors(THESIS_EKF.run(m, settings.with_tunables(theta)).q, rec.truth_q)
    per_run = (time.perf_counter() - t0) / len(population)

    nominal = fitness(settings.tunable_vector())[0]
    print(f"thesis-sized run: {len(m):,} samples, population 50, 20 generations, {evaluations} filter runs")
    print(f"  GA with the parallel kernel: median {np.median(times):.2f} s "
          f"(runs {', '.join(f'{t:.2f}' for t in times)}); overall error {nominal:.3f} -> "
          f"{np.median([r.best_fitness for r in results]):.3f} deg (median over seeds)")
    print(f"  one filter run at a time: {per_run * 1e3:.1f} ms per run, {per_run * evaluations:.1f} s for "
          f"{evaluations} runs: {per_run * evaluations / np.median(times):.1f}x slower")
    print(f"  the thesis (MATLAB): {THESIS_MINUTES} min = {THESIS_MINUTES * 60 / np.median(times):.0f}x our time")

    cpu = {(which, threads): [] for which in (0, THESIS) for threads in (1, numba.config.NUMBA_NUM_THREADS)}
    for _ in range(args.repeat):
        for which, threads in cpu:
            numba.set_num_threads(threads)
            t0, c0 = time.perf_counter(), time.process_time()
            THESIS_EKF.kernel_sums(m, population, settings, which=which)
            cpu[which, threads].append((time.perf_counter() - t0, time.process_time() - c0))
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    per = {k: np.median(v, axis=0) / (len(population) * len(m)) * 1e9 for k, v in cpu.items()}  # ns per filter-sample
    both = numba.config.NUMBA_NUM_THREADS
    print(f"  the kernel, ns of CPU per filter-sample on one thread: the step alone {per[0, 1][1]:.0f}, with the "
          f"thesis's error sums {per[THESIS, 1][1]:.0f}; wall per filter-sample on {both} threads "
          f"{per[THESIS, both][0]:.0f} ns ({per[THESIS, 1][0] / per[THESIS, both][0]:.2f}x one thread's)")


if __name__ == "__main__":
    main()
