"""The tuning pipeline (razor-tune's work) as a function of a frozen configuration: the search space
from the physical limits, the noise model's floor and the user's bounds; the GA, with a DoE
screening first if asked; K-fold cross-validation and validation on recordings the search never
saw; and the recommendation: the tuned set when it beats the nominal point on every held-out
check, else the nominal point. Trials in, a TuneResult out; plots and files are the program's.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field, replace

import numpy as np

from host.ahrs import FILTERS
from host.ahrs.settings import read_toml
from host.tuning.doe import DEFAULT_FACTOR, Screening, screen
from host.tuning.fitness import DEFAULT_WORST_SHARE, Fitness, rmse_report
from host.tuning.ga import GAResult, run_ga
from host.tuning.reference import DEFAULT_CUTOFF_HZ
from host.tuning.space import DEFAULT_SPAN, SearchSpace, TuningError, noise_floor, rest_noise_floor
from host.tuning.trials import Trial, check_held_out_samples
from protocol.manifest import json_finite
from protocol.schema import TOML, List, Num, Table, check

MAX_SIMULATED_RUNS = 100
RUN_ONLY = ("history", "evaluations", "elapsed_s", "generations_to_1pct")  # a search's entry, not the best's


@dataclass(frozen=True)
class TuneConfig:
    """Everything a tuning needs besides its recordings. settings: the nominal point (the filter's
    defaults when None), read from nominal_path (named in notes); noise: the sensor's noise model
    (razor-noise's noise.json, parsed), a floor for every search, from noise_path; bounds: name ->
    (low, high) in the name's unit; worst_share None: the thesis's plain mean; simulate: how many
    simulated training runs the program adds; dask: a scheduler's address to evaluate on."""

    filter: str
    settings: object = None
    nominal_path: str | None = None
    noise: dict | None = None
    noise_path: str | None = None
    bounds: dict = field(default_factory=dict)
    span: float = DEFAULT_SPAN
    bounds_c: float = 1.0
    doe: str | None = None
    doe_factor: float = DEFAULT_FACTOR
    pop: int = 50
    gens: int = 20
    seed: int = 0
    fitness: str = "rmse"
    reference: str = "truth"
    smooth_hz: float = DEFAULT_CUTOFF_HZ
    worst_share: float | None = DEFAULT_WORST_SHARE
    cv: int | None = None
    simulate: int = 0
    declination_deg: float | None = None
    dask: str | None = None

    def __post_init__(self):
        if self.filter not in FILTERS:
            raise TuningError(f"no filter {self.filter!r}: one of {', '.join(sorted(FILTERS))}")
        if self.settings is None:
            object.__setattr__(self, "settings", FILTERS[self.filter].Settings())
        if self.pop < 4 or self.gens < 1:
            raise TuningError(f"--pop {self.pop} --gens {self.gens} makes no sense: use a population "
                              "of at least 4 and at least 1 generation")
        if not 0 <= self.simulate <= MAX_SIMULATED_RUNS:
            raise TuningError(f"--simulate {self.simulate}: give 0 to {MAX_SIMULATED_RUNS} runs")
        if self.worst_share is not None and not math.isfinite(self.worst_share):
            raise TuningError("--worst-share must be a number")
        if self.noise is not None:
            noise_floor(self.noise, self.settings.TUNABLE, self.noise_path)  # TuningError if it is not one

    @property
    def needs_reference(self) -> bool:
        return self.fitness != "nis"


BOUNDS = Table({"bounds": Table(extra=List(Num(0, gt=True), length=2))}, required=frozenset({"bounds"}))


def read_bounds(path: str) -> dict:
    """--bounds B.toml: [bounds] name = [low, high] (``BOUNDS``; the names are checked against the
    filter's tunables by ``SearchSpace.with_bounds``)."""
    return check(BOUNDS, read_toml(path), path, TuningError, TOML)["bounds"]


def check_folds(k: int | None, recordings: int) -> None:
    """TuningError unless K-fold cross-validation (k None: none) has a training recording or more per fold."""
    if k is None or 2 <= k <= recordings:
        return
    given = f"--cv {k}: each fold holds out a training recording of its own, and there " + (
        "is 1" if recordings == 1 else f"are {recordings}")
    if recordings < 2:
        raise TuningError(f"{given}: add training recordings with --train MORE.tlog (--simulate's "
                          "runs are never held out), or leave out --cv")
    raise TuningError(f"{given}: give --cv from 2 to {recordings}, or add training recordings with --train")


def _floor(config: TuneConfig, train: list[Trial]) -> dict:
    """The noise model's floor of each tunable (SI): the rest threshold's at the fastest training
    recording's rate, where a rest_time_s holds the most samples to pass."""
    if config.noise is None:
        return {}
    base = config.settings
    floor = noise_floor(config.noise, base.TUNABLE, config.noise_path)
    if any(t.name == "rest_accel" for t in base.TUNABLE):
        rest = rest_noise_floor(config.noise, max(t.rate_hz for t in train), base.rest_time_s, config.noise_path)
        if rest is not None:
            floor["rest_accel"] = rest
    return floor


def _shaped(space: SearchSpace, config: TuneConfig, floor: dict) -> SearchSpace:
    """Every search space: the physical limits (SearchSpace), the noise model's floor, the bounds."""
    return space.with_floor(floor).with_bounds(config.bounds)


def _space(config: TuneConfig, floor: dict) -> SearchSpace:
    base = config.settings
    return _shaped(SearchSpace.around(base.tunable_vector(), config.span, base.TUNABLE), config, floor)


def check_search(config: TuneConfig, train: list[Trial], note) -> None:
    """The search space for these training recordings, checked before any work: says through
    note where the noise model's floor is beyond a parameter's limit (searched at the limit) and
    raises the nominal point; TuningError for bounds that make no sense."""
    floor = _floor(config, train)
    base = config.settings
    for t in base.TUNABLE:
        if floor.get(t.name, 0.0) > t.limits[1]:  # SearchSpace.with_floor keeps it at the limit
            note(f"{config.noise_path}: {t.name} would need at least {floor[t.name]:.3g}, beyond its limit "
                 f"{t.limits[1]:g}: searched at the limit")
    space = _space(config, floor)
    raised = [f"{t.name} {v / t.scale:.3g}" for t, v, was in zip(base.TUNABLE, space.nominal, base.tunable_vector())
              if v > was * (1 + 1e-9)]
    if raised:
        note(f"the nominal point raised to {config.noise_path}'s noise floor: {', '.join(raised)}")


def _fitness(trials: list[Trial], config: TuneConfig, settings) -> Fitness:
    return Fitness([t.m for t in trials], settings, config.fitness, masks=[t.mask for t in trials],
                   dask_address=config.dask, worst_share=config.worst_share,
                   per_recording=[t.settings for t in trials])


def objective_of(trial: Trial, theta, config: TuneConfig) -> float:
    """The objective (degrees; for nis the NLL per update) of one parameter set on one recording."""
    f = Fitness([trial.m], trial.settings, config.fitness, masks=[trial.mask], worst_share=None)
    return float(f(theta)[0])


def _held_out_rows(trials: list[Trial], nominal, tuned, config: TuneConfig) -> list[dict]:
    return [{"recording": os.path.abspath(t.path), "nominal": objective_of(t, nominal, config),
             "tuned": objective_of(t, tuned, config)} for t in trials]


def _summary(rows: list[dict]) -> dict:
    nominal = [r["nominal"] for r in rows]
    tuned = [r["tuned"] for r in rows]
    return {"recordings": len(rows), "nominal_mean": float(np.mean(nominal)), "tuned_mean": float(np.mean(tuned)),
            "better": int(sum(t < n for t, n in zip(tuned, nominal)))}


def failed_checks(checks: list) -> list[str]:
    """The held-out checks ((label, summary) pairs) where the tuned set is not better than the
    nominal point on the mean over the recordings it was not tuned on: any one makes the nominal
    point the recommendation."""
    return [label for label, c in checks if not c["tuned_mean"] < c["nominal_mean"]]


def _no_progress(label: str, gens: int):
    return None


def cross_validate(trials: list[Trial], sims: list[Trial], config: TuneConfig, space: SearchSpace, settings,
                   progress=_no_progress) -> dict:
    """K folds over the (non-simulated) training recordings, in turn (recording i in fold i mod K):
    each fold tuned on the others and the simulated runs, then scored where it was not tuned.
    progress: as ``tune``'s."""
    k = config.cv
    folds = []
    for j in range(k):
        held = [t for i, t in enumerate(trials) if i % k == j]
        train = [t for i, t in enumerate(trials) if i % k != j] + sims
        fitness = _fitness(train, config, settings)
        try:
            run = run_ga(fitness, space, config.pop, config.gens, config.seed,
                         progress(f"cross-validation, fold {j + 1} of {k}", config.gens))
        finally:
            fitness.close()
        rows = _held_out_rows(held, space.nominal, run.best, config)
        folds.append({"fold": j + 1, "train": [os.path.abspath(t.path) for t in train],
                      "params": settings.with_tunables(run.best).tunables_in_units(),
                      "held_out": rows, **_summary(rows)})
    every = [r for f in folds for r in f["held_out"]]
    return {"k": k, "folds": folds, **_summary(every)}


def _mean_report(reports: list[dict]) -> dict:
    """The mean of several recordings' error reports, key by key."""
    return {group: {k: float(np.mean([r[group][k] for r in reports])) for k in reports[0][group]}
            for group in ("rmse_deg", "error_deg")}


@dataclass(frozen=True)
class Trials:
    """A tuning's recordings: the user's training recordings, the simulated runs trained on with
    them, and the validation recordings the search never sees."""

    train: list[Trial]
    simulated: list[Trial] = field(default_factory=list)
    validate: list[Trial] = field(default_factory=list)


@dataclass(frozen=True)
class TuneResult:
    """What a tuning found: tune.json's figures as fields (``as_dict``), and the objects the
    program plots and writes: each GA run, the screening, the tuning-only nominal settings and
    the search's best."""

    config: TuneConfig
    fitness_unit: str
    train: list[str]
    simulated: list[str]
    sites: dict
    nominal: dict
    best: dict
    ga: dict
    ga_doe: dict | None
    doe: dict | None
    bounds: dict
    per_recording: dict
    cv: dict | None
    validation: list[dict]
    held_out: dict
    recommendation: str
    evaluations: int
    elapsed_s: float
    runs: dict[str, GAResult]
    screening: Screening | None
    settings: object  # the nominal point, tuning only (no site)
    tuned: object  # the search's best, tuning only
    failed: list[str]  # the held-out checks the tuned set did not pass

    @property
    def best_run(self) -> str:
        return self.best["run"]

    @property
    def recommended(self):
        """The settings to use: the tuned set, or the nominal point when it did not hold."""
        return self.tuned if self.recommendation == "tuned" else self.settings

    def as_dict(self) -> dict:
        c = self.config
        return {
            "filter": c.filter, "fitness": c.fitness, "fitness_unit": self.fitness_unit,
            "worst_share": c.worst_share, "reference": c.reference, "train": self.train,
            "simulated": self.simulated, "sites": self.sites, "seed": c.seed, "pop": c.pop, "gens": c.gens,
            "nominal": self.nominal, "best": self.best, "ga": self.ga, "ga_doe": self.ga_doe,
            "history": self.runs[self.best_run].history, "doe": self.doe, "bounds": self.bounds,
            "per_recording": self.per_recording, "cv": self.cv, "validation": self.validation,
            "held_out": self.held_out, "recommendation": self.recommendation,
            "recommended": self.recommended.tunables_in_units(), "evaluations": self.evaluations,
            "elapsed_s": self.elapsed_s,
        }

    def as_json(self) -> str:
        """tune.json's text (non-finite numbers as null)."""
        return json.dumps(json_finite(self.as_dict()), indent=1) + "\n"


def tune(trials: Trials, config: TuneConfig, started: float | None = None, progress=_no_progress) -> TuneResult:
    """The whole tuning of config on trials; started: the ``time.perf_counter()`` the work began
    (default: now), from which elapsed_s counts; progress(label, generations) before each GA run
    gives the callable its generations are told to (or None). TuningError when a validation
    recording is not held out or the search makes no sense."""
    started = time.perf_counter() if started is None else started
    check_folds(config.cv, len(trials.train))
    check_held_out_samples(trials.validate, trials.train)
    floor = _floor(config, trials.train)
    space = _space(config, floor)
    nominal = space.nominal
    user, sims, validate = ([replace(t, settings=t.settings.with_tunables(nominal)) for t in group]
                            for group in (trials.train, trials.simulated, trials.validate))
    settings = replace(config.settings.with_tunables(nominal), declination_rad=None,
                       mag_hard_iron_gauss=(0.0, 0.0, 0.0))  # tuning only
    train = user + sims
    fitness = _fitness(train, config, settings)
    try:
        FILTERS[config.filter].compile_seconds("evaluate")
        nominal_f = float(fitness(nominal)[0])
        runs = {"GA": run_ga(fitness, space, config.pop, config.gens, config.seed, progress("GA", config.gens))}
        doe = doe_space = None
        if config.doe:
            doe = screen(fitness, nominal, config.doe, config.doe_factor)
            doe_space = _shaped(SearchSpace.from_effects(nominal, doe.effects, config.span, config.bounds_c,
                                                         settings.TUNABLE), config, floor)
            runs["GA with DoE"] = run_ga(fitness, doe_space, config.pop, config.gens, config.seed,
                                         progress("GA with DoE", config.gens))
        evaluations, unit = fitness.evaluations, fitness.unit
    finally:
        fitness.close()
    best_label = min(runs, key=lambda k: runs[k].best_fitness)  # with --doe, the better of the two
    best = runs[best_label]
    cv = cross_validate(user, sims, config, space, settings, progress) if config.cv else None
    validation = _held_out_rows(validate, nominal, best.best, config)
    checks = ([("cross-validation", cv)] if cv else []) + ([("validation", _summary(validation))] if validation else [])
    failed = failed_checks(checks)

    def entry(theta, f_value, result=None):
        e = {"params": settings.with_tunables(theta).tunables_in_units(), "fitness": f_value,
             "rmse_deg": None, "error_deg": None}
        if all(t.m.truth_q is not None for t in train):
            e.update(_mean_report([rmse_report(t.m, theta, t.settings, t.mask) for t in train]))
        if result is not None:
            e.update(zip(RUN_ONLY, (result.history, result.evaluations, result.elapsed_s,
                                    result.generations_to_within(0.01))))
        return e

    by_run = {label: entry(r.best, r.best_fitness, r) for label, r in runs.items()}  # each filter pass once
    return TuneResult(
        config=config, fitness_unit=unit,
        train=[os.path.abspath(t.path) for t in user], simulated=[os.path.abspath(t.path) for t in sims],
        sites={t.name: {"declination_deg": math.degrees(t.settings.declination_rad),
                        "hard_iron_gauss": list(t.settings.mag_hard_iron_gauss)} for t in train + validate},
        nominal=entry(nominal, nominal_f),
        best={"run": best_label, **{k: v for k, v in by_run[best_label].items() if k not in RUN_ONLY}},
        ga=by_run["GA"],
        ga_doe=by_run.get("GA with DoE"),
        doe=doe.as_dict() if doe else None,
        bounds={"GA": space.in_units(), **({"GA with DoE": doe_space.in_units()} if doe else {})},
        per_recording={t.name: {"nominal": objective_of(t, nominal, config),
                                "tuned": objective_of(t, best.best, config)} for t in train},
        cv=cv,
        validation=[{**row, "nominal_report": rmse_report(t.m, nominal, t.settings, t.mask),
                     "tuned_report": rmse_report(t.m, best.best, t.settings, t.mask)}
                    for row, t in zip(validation, validate)],
        held_out={label: {k: c[k] for k in ("recordings", "nominal_mean", "tuned_mean", "better")}
                  for label, c in checks},
        recommendation="nominal" if failed else "tuned",
        evaluations=evaluations, elapsed_s=time.perf_counter() - started,
        runs=runs, screening=doe, settings=settings, tuned=settings.with_tunables(best.best), failed=failed)
