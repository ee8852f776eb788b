"""The thesis-sized tuning run: 50,000 samples (the thesis's simulation test), population 50, 20
generations, 1,000 filter runs, with the compile cache warm: the GA with the population kernel
(``evaluate``: LANES parameter sets per pass over the samples) and, interleaved in the same run,
with the kernel of one filter per parameter set (``evaluate_each``, the kernel before the lanes);
beside them the same population evaluated one filter run at a time (``run`` per individual, what a
per-run tuner does), timed over one generation and scaled to the run's 1,000 evaluations. Then
where each kernel's time goes: its CPU time per filter-sample on one thread, the filter's step
alone (no error sums) and with the thesis's error sums, and the wall time on both cores.

    python benchmarks/tune_speed.py [--repeat 3]

The figures, their goal and the thesis's own time for the same size of run: docs/benchmarks.md.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import numba  # noqa: E402
import numpy as np  # noqa: E402

from firmware_emu.simulate import simulate  # noqa: E402
from host.ahrs.thesis_ekf import LANES, THESIS_EKF  # noqa: E402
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
    kernels = {"lanes": THESIS_EKF.kernels,
               "each": dataclasses.replace(THESIS_EKF.kernels, evaluate=THESIS_EKF.kernels.evaluate_each)}
    for k in kernels.values():  # (compiled or loaded before the clock starts)
        with_kernels(k, lambda: THESIS_EKF.kernel_sums(m, settings.tunable_vector(), settings, which=THESIS))
    times, results = {k: [] for k in kernels}, {k: [] for k in kernels}
    for seed in range(args.repeat):
        for name, k in kernels.items():
            t0 = time.perf_counter()
            results[name].append(with_kernels(k, lambda: run_ga(fitness, space, pop=50, gens=20, seed=seed)))
            times[name].append(time.perf_counter() - t0)
    evaluations = results["lanes"][0].evaluations

    population = space.from_genes(np.random.default_rng(0).uniform(space.gene_lower, space.gene_upper, (50, 9)))
    t0 = time.perf_counter()
    for theta in population:
        attitude_errors(THESIS_EKF.run(m, settings.with_tunables(theta)).q, rec.truth_q)
    per_run = (time.perf_counter() - t0) / len(population)

    nominal = fitness(settings.tunable_vector())[0]
    lanes, each = np.median(times["lanes"]), np.median(times["each"])
    print(f"thesis-sized run: {len(m):,} samples, population 50, 20 generations, {evaluations} filter runs")
    for name, label in (("lanes", f"the population kernel ({LANES} lanes)"), ("each", "one filter per set")):
        print(f"  GA, {label}: median {np.median(times[name]):.2f} s (runs {', '.join(f'{t:.2f}' for t in times[name])}); "
              f"overall error {nominal:.3f} -> {np.median([r.best_fitness for r in results[name]]):.3f} deg "
              f"(median over seeds)")
    print(f"  the lanes {each / lanes:.2f}x faster; the same best sets: "
          f"{all(np.allclose(a.best, b.best, rtol=1e-9) for a, b in zip(results['lanes'], results['each']))}")
    print(f"  one filter run at a time: {per_run * 1e3:.1f} ms per run, {per_run * evaluations:.1f} s for "
          f"{evaluations} runs: {per_run * evaluations / lanes:.1f}x slower")
    print(f"  the thesis (MATLAB): {THESIS_MINUTES} min = {THESIS_MINUTES * 60 / lanes:.0f}x our time")

    both = numba.config.NUMBA_NUM_THREADS
    cpu = {(name, which, threads): [] for name in kernels for which in (0, THESIS) for threads in (1, both)}
    for _ in range(args.repeat):
        for name, which, threads in cpu:
            numba.set_num_threads(threads)
            t0, c0 = time.perf_counter(), time.process_time()
            with_kernels(kernels[name], lambda: THESIS_EKF.kernel_sums(m, population, settings, which=which))
            cpu[name, which, threads].append((time.perf_counter() - t0, time.process_time() - c0))
    numba.set_num_threads(both)
    per = {k: np.median(v, axis=0) / (len(population) * len(m)) * 1e9 for k, v in cpu.items()}  # ns per filter-sample
    for name in kernels:
        print(f"  the kernel ({name}), ns of CPU per filter-sample on one thread: the step alone {per[name, 0, 1][1]:.0f}, "
              f"with the thesis's error sums {per[name, THESIS, 1][1]:.0f}; wall per filter-sample on {both} threads "
              f"{per[name, THESIS, both][0]:.0f} ns ({per[name, THESIS, 1][0] / per[name, THESIS, both][0]:.2f}x one "
              f"thread's)")


def with_kernels(kernels, call):
    """call() with the thesis EKF's compiled loops set to kernels."""
    THESIS_EKF.kernels = kernels  # (an instance attribute over the class's)
    try:
        return call()
    finally:
        del THESIS_EKF.kernels


if __name__ == "__main__":
    main()
