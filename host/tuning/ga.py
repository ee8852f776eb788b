"""The genetic algorithm (the thesis's section 4.2, population 50 and 20 generations by default), with
pymoo: real-coded genes (ln of each parameter) in bounds, simulated binary crossover and polynomial
mutation, tournament selection, and one batch evaluation of the whole population per generation
(the compiled kernel runs it in parallel). The nominal point is one member of the first generation,
so the result is never worse than it. Seeded: the same seed gives the same run.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from pymoo.algorithms.soo.nonconvex.ga import GA
from pymoo.core.callback import Callback
from pymoo.core.problem import Problem
from pymoo.operators.crossover.sbx import SBX
from pymoo.operators.mutation.pm import PM
from pymoo.optimize import minimize

from host.tuning.space import SearchSpace, TuningError


class _Problem(Problem):
    def __init__(self, fitness, space: SearchSpace):
        super().__init__(n_var=space.nominal.size, n_obj=1, xl=space.gene_lower, xu=space.gene_upper)
        self.fitness = fitness
        self.space = space

    def _evaluate(self, X, out, *args, **kwargs):
        out["F"] = np.asarray(self.fitness(self.space.from_genes(X)), dtype=np.float64)[:, None]


class _History(Callback):
    """Each generation's best, mean and worst, told to progress(generation, best) as it ends."""

    def __init__(self, progress=None):
        super().__init__()
        self.rows = []
        self.progress = progress

    def notify(self, algorithm):
        f = algorithm.pop.get("F")[:, 0]
        self.rows.append({"generation": int(algorithm.n_gen), "best": float(f.min()),
                          "mean": float(f.mean()), "worst": float(f.max())})
        if self.progress is not None:
            self.progress(int(algorithm.n_gen), float(f.min()))


@dataclass(frozen=True)
class GAResult:
    """best (9,) SI; best_fitness; history (per generation: generation, best, mean, worst);
    evaluations (filter runs); elapsed_s."""

    best: np.ndarray
    best_fitness: float
    history: list
    evaluations: int
    elapsed_s: float

    def generations_to_within(self, fraction: float = 0.01) -> int:
        """First generation whose best is within ``fraction`` of the final best (of its size: the
        likelihood fitness can be negative)."""
        target = self.best_fitness + fraction * abs(self.best_fitness)
        return next(h["generation"] for h in self.history if h["best"] <= target)


def run_ga(fitness, space: SearchSpace, pop: int = 50, gens: int = 20, seed: int = 0, progress=None) -> GAResult:
    """Minimise ``fitness`` ((K, 9) SI -> (K,)) over ``space``; progress(generation, best), if
    given, as each generation ends."""
    if pop < 4:
        raise TuningError(f"a population of {pop} makes no sense; use at least 4")
    if gens < 1:
        raise TuningError(f"{gens} generations make no sense; use at least 1")
    rng = np.random.default_rng(seed)
    first = rng.uniform(space.gene_lower, space.gene_upper, (pop, space.nominal.size))
    first[0] = space.to_genes(space.nominal)
    algorithm = GA(pop_size=pop, sampling=first, crossover=SBX(prob=0.9, eta=15),
                   mutation=PM(eta=20), eliminate_duplicates=True)
    history = _History(progress)
    start = time.perf_counter()
    before = getattr(fitness, "evaluations", 0)
    res = minimize(_Problem(fitness, space), algorithm, ("n_gen", gens), seed=seed,
                   callback=history, verbose=False)
    elapsed = time.perf_counter() - start
    evaluations = getattr(fitness, "evaluations", 0) - before
    return GAResult(best=space.from_genes(np.atleast_1d(res.X)), best_fitness=float(np.min(res.F)),
                    history=history.rows, evaluations=int(evaluations), elapsed_s=elapsed)
