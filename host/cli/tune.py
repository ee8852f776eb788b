"""razor-tune: DoE screening and genetic-algorithm tuning of a filter's noise parameters, checked on
data the search never saw.

    razor-tune REC.tlog [--train MORE.tlog ...] [--nominal nominal.toml] [--noise noise.json]
               [--simulate [N]] [--cv K] [--validate OTHER.tlog ...] [--doe [fractional|full]]
               [--pop 50] [--gens 20] [--seed N] [--filter mekf|thesis] [--fitness rmse|broad|nis]
               [--reference truth|smoothed|smoother] [--worst-share 0.5] --out DIR

Writes DIR/tuned.toml, the recommendation for razor-ahrs --params (the tuned set when it beats the
nominal point on the recordings it was not tuned on, else the nominal point), DIR/candidate.toml (the
search's best, always), DIR/tune.json, DIR/convergence.png and, with --doe, DIR/pareto.png; with
--simulate, the simulated training recordings in DIR/simulated/. Prints the thesis's table (nominal,
GA, GA with DoE) on the training data, then the held-out figures of --cv and --validate. Tuned files
hold tuning only: a place's declination and a board's hard iron come with each recording.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace

import numpy as np

from host.ahrs import FILTERS, filter_named
from host.ahrs.settings import read_toml, settings_toml
from host.ahrs.site import load_recording, recording_score_mask, recording_site, with_site
from host.cli.ahrs import FILTER_HELP
from host.cli.helptext import doc_parser
from host.tuning.doe import DEFAULT_FACTOR, DESIGNS, pareto_chart, screen
from host.tuning.fitness import DEFAULT_WORST_SHARE, OBJECTIVES, Fitness, rmse_report
from host.tuning.ga import run_ga
from host.tuning.reference import DEFAULT_CUTOFF_HZ, smoothed_reference, smoother_reference
from host.tuning.space import DEFAULT_SPAN, SearchSpace, TuningError, noise_floor, rest_noise_floor
from protocol import RazorError, params as param_table
from protocol.manifest import json_finite, write_atomic
from protocol.files import save_figure
from protocol.noise_model import read_noise_model
from protocol.outputs import check_folder, check_outputs, inputs_of
from protocol.schema import TOML, List, Num, Table, check

PROG = "razor-tune"
OUTPUTS = ("tuned.toml", "candidate.toml", "tune.json", "convergence.png", "pareto.png")  # into --out
SIM_FOLDER = "simulated"  # --simulate's recordings, in --out

# --simulate: the motions, in turn (a hand-held board with rests, drawn anew for every run; the
# thesis's large rotations; heading across +-180 deg at steep pitch), 300 s each at 100 Hz, every
# run a new power-on: its own noise seed, a gyro turn-on bias from N(0, 1 deg/s) per axis and a
# declination drawn from +-15 deg (the filter is told it, as a user would).
SIM_MOTIONS = ("handheld", "thesis", "handheld", "heading-wrap")
SIM_DEFAULT_RUNS = 4
SIM_DURATION_S = 300.0
SIM_TURN_ON_BIAS_DEG_S = 2.0
SIM_DECLINATION_DEG = 15.0


def _note(text: str) -> None:
    print(f"{PROG}: note: {text}", file=sys.stderr)


def _warn(text: str) -> None:
    print(f"{PROG}: warning: {text}", file=sys.stderr)


def parser() -> argparse.ArgumentParser:
    ap = doc_parser(PROG, __doc__)
    ap.add_argument("recording", nargs="?", metavar="REC.tlog",
                    help="the training recording (required; before --train and --validate, which take "
                         "every recording after them)")
    ap.add_argument("--train", nargs="+", action="extend", default=[], metavar="MORE.tlog",
                    help="more training recordings: the fitness weighs them all (--worst-share)")
    ap.add_argument("--nominal", metavar="nominal.toml",
                    help="the nominal design point (razor-noise's nominal.toml); default: the filter's defaults")
    ap.add_argument("--noise", metavar="noise.json",
                    help="this sensor's noise model (razor-noise's noise.json): no search goes below its "
                         "rate noise and bias instability, nor puts the MEKF's rest threshold within its "
                         "accelerometer noise, and --simulate uses it")
    ap.add_argument("--simulate", nargs="?", type=int, const=SIM_DEFAULT_RUNS, default=0, metavar="N",
                    help=f"add N simulated training runs (default {SIM_DEFAULT_RUNS}: "
                         f"{', '.join(SIM_MOTIONS)}), each a new power-on, from --noise's model")
    ap.add_argument("--cv", type=int, metavar="K",
                    help="K-fold cross-validation over the training recordings: tune on K-1 folds, score "
                         "nominal and tuned on the one left out")
    ap.add_argument("--validate", nargs="+", action="extend", default=[], metavar="OTHER.tlog",
                    help="recordings the search never sees, scored with nominal and tuned parameters")
    ap.add_argument("--doe", nargs="?", const="fractional", choices=DESIGNS,
                    help="screen first (32-run fractional factorial, or the full 512) and shape the "
                         "GA's bounds by the effects")
    ap.add_argument("--pop", type=int, default=50, metavar="N",
                    help="the GA's population (default %(default)s)")
    ap.add_argument("--gens", type=int, default=20, metavar="N",
                    help="the GA's generations (default %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="random seed of the GA and of --simulate (default %(default)s)")
    ap.add_argument("--filter", choices=sorted(FILTERS), help=FILTER_HELP)
    ap.add_argument("--fitness", choices=OBJECTIVES, default="rmse",
                    help="rmse: the thesis's overall error; broad: BROAD's total error; nis: the "
                         "innovations' likelihood (no reference needed)")
    ap.add_argument("--worst-share", type=float, default=DEFAULT_WORST_SHARE, metavar="W",
                    help="fitness: the mean over the recordings of the error's log ratio to the nominal "
                         f"point's, plus W times the worst recording's (default {DEFAULT_WORST_SHARE:g}); "
                         "a negative W: the thesis's plain mean")
    ap.add_argument("--reference", choices=("truth", "smoothed", "smoother"), default="truth",
                    help="truth: the recording's ground truth; smoothed: the thesis's zero-speed "
                         "method (smoothed accelerometer and magnetometer angles); smoother: the MEKF's "
                         "forward-backward smoother at its defaults (razor-ahrs --smooth)")
    ap.add_argument("--smooth-hz", type=float, default=DEFAULT_CUTOFF_HZ, metavar="HZ",
                    help="cutoff of --reference smoothed, Hz (default %(default)g)")
    ap.add_argument("--span", type=float, default=DEFAULT_SPAN,
                    help="GA bounds: nominal x/÷ span (default %(default)g), within each parameter's physical limits")
    ap.add_argument("--doe-factor", type=float, default=DEFAULT_FACTOR, metavar="FACTOR",
                    help="DoE levels: nominal x/÷ this factor (default %(default)g)")
    ap.add_argument("--bounds-c", type=float, default=1.0, metavar="C",
                    help="the constant C of the thesis's bounds rule nominal +- S C (see host/tuning/space.py; "
                         "default %(default)g)")
    ap.add_argument("--bounds", metavar="B.toml", help="[bounds] name = [low, high] in the name's unit")
    ap.add_argument("--declination", type=float, metavar="DEG",
                    help="the declination of every recording given (each recording's own otherwise)")
    ap.add_argument("--dask", metavar="ADDRESS", help="evaluate on a Dask distributed scheduler")
    ap.add_argument("--out", required=True, metavar="DIR",
                    help="the folder for tuned.toml, candidate.toml, tune.json and the plots")
    return ap


@dataclass
class Trial:
    """One recording as the tuner uses it: its path, prepared measurements (with the reference as
    truth), score mask, its own settings (the nominal point with its site) and whether simulated."""

    path: str
    m: object
    mask: object
    settings: object
    simulated: bool = False
    board: dict = field(default_factory=dict)  # the board's parameters as the tlog recorded them
    rate_hz: float = 0.0  # the recording's sample rate

    @property
    def name(self) -> str:
        return os.path.basename(self.path)


def load(path: str, base, args, module, need_reference: bool, prefer_truth: bool = False,
         simulated: bool = False) -> Trial:
    """One recording with its own site (declination, hard iron) and the chosen reference as its
    truth (prefer_truth: the recording's own truth where it has one, as for validation)."""
    settings = with_site(base, args.nominal, args.declination, recording_site(path), _note,
                         os.path.basename(path))
    if settings.declination_rad is None:
        settings = replace(settings, declination_rad=0.0)
    rec = load_recording(path, _warn)
    if args.reference == "smoother" and not (prefer_truth and rec.has_truth):
        rec.truth_q = smoother_reference(rec, settings.declination_rad, settings.mag_hard_iron_gauss)
    elif args.reference == "smoothed" and not (prefer_truth and rec.has_truth):
        rec.truth_q = smoothed_reference(rec, settings.declination_rad, settings.mag_hard_iron_gauss,
                                         args.smooth_hz)
    elif need_reference and not rec.has_truth:
        raise RazorError(f"{path} has no ground truth: tuning against truth needs it "
                         "(or --reference smoothed or smoother, or --fitness nis)")
    return Trial(path, module.prepare_for(rec, settings), recording_score_mask(path, rec), settings, simulated,
                 dict((rec.meta or {}).get("params") or {}), rec.rate_hz)


SIM_BOARD = {"IMU_ODR_HZ": "--rate", "IMU_GYRO_FSR": "--gyro-fsr", "IMU_ACCEL_FSR": "--accel-fsr",
             "IMU_DLPF_HZ": "--dlpf"}  # the board settings a simulated run copies from the recording


def sim_board_args(board: dict) -> list[str]:
    """razor-sim options for the board settings of a training recording (its rate, ranges and
    low-pass filter, where the board allows them: an imported dataset's 285 Hz is not a rate
    this board has, and is left at the default)."""
    out = []
    for name, option in SIM_BOARD.items():
        if name in board:
            try:
                value = param_table.get(name).validate(board[name])
            except RazorError:
                continue
            out += [option, f"{value:g}"]
    return out


def simulate_training(args, out: str, inputs: list, board: dict) -> list[str]:
    """--simulate: N recordings by razor-sim (the project's simulator, in a child process) from the
    noise model and the first training recording's board settings, into out/simulated/; their
    manifests carry each run's declination and hard iron."""
    folder = os.path.join(out, SIM_FOLDER)
    os.makedirs(folder, exist_ok=True)
    rng = np.random.default_rng([args.seed, 0x51A])
    paths = []
    for i in range(args.simulate):
        motion = SIM_MOTIONS[i % len(SIM_MOTIONS)]
        path = os.path.join(folder, f"sim{i + 1:02d}_{motion}.tlog")
        check_outputs([path], inputs, replace_recordings=True)
        declination = float(np.round(rng.uniform(-SIM_DECLINATION_DEG, SIM_DECLINATION_DEG), 1))
        argv = [sys.executable, "-c", "from firmware_emu.cli import sim_main; raise SystemExit(sim_main())",
                motion, "--out", path, "--force", "--duration", f"{SIM_DURATION_S:g}",
                "--seed", str(10_000 + 100 * args.seed + i), "--turn-on-bias", f"{SIM_TURN_ON_BIAS_DEG_S:g}",
                "--declination", f"{declination:g}", *sim_board_args(board)]
        if args.noise:
            argv += ["--noise", args.noise]
        proc = subprocess.run(argv, capture_output=True, text=True)
        if proc.returncode != 0:
            lines = [line for line in proc.stderr.splitlines() if line.strip()]
            raise RazorError(f"the simulated training run {i + 1} failed: {lines[-1] if lines else proc.returncode}")
        paths.append(path)
    return paths


def plot_convergence(runs: dict, path: str, unit: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=(9, 5))
    for (label, result), color in zip(runs.items(), ("C0", "C1")):
        g = [h["generation"] for h in result.history]
        best = [h["best"] for h in result.history]
        ax.plot(g, best, color=color, lw=1.5, label=f"{label}: best, final {best[-1]:.4g}")
        ax.plot(g[-1], best[-1], "o", color=color)
        ax.plot(g, [h["mean"] for h in result.history], color=color, ls="--", lw=0.9, label=f"{label}: mean")
        ax.plot(g, [h["worst"] for h in result.history], color=color, ls=":", lw=0.9, label=f"{label}: worst")
    if all(h["best"] > 0 for r in runs.values() for h in r.history):
        ax.set_yscale("log")
    else:
        ax.set_yscale("symlog", linthresh=0.01)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("generation")
    ax.set_ylabel(f"fitness ({unit})")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title("GA convergence: best, mean and worst of each generation", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def mean_report(reports: list[dict]) -> dict:
    """The mean of several recordings' error reports, key by key."""
    return {group: {k: float(np.mean([r[group][k] for r in reports])) for k in reports[0][group]}
            for group in ("rmse_deg", "error_deg")}


def make_fitness(trials: list[Trial], args, settings) -> Fitness:
    return Fitness([t.m for t in trials], settings, args.fitness, masks=[t.mask for t in trials],
                   dask_address=args.dask, worst_share=None if args.worst_share < 0 else args.worst_share,
                   per_recording=[t.settings for t in trials])


def objective_of(trial: Trial, theta, args) -> float:
    """The objective (degrees; for nis the NLL per update) of one parameter set on one recording."""
    f = Fitness([trial.m], trial.settings, args.fitness, masks=[trial.mask], worst_share=None)
    return float(f(theta)[0])


def held_out_rows(trials: list[Trial], nominal, tuned, args) -> list[dict]:
    return [{"recording": os.path.abspath(t.path), "nominal": objective_of(t, nominal, args),
             "tuned": objective_of(t, tuned, args)} for t in trials]


def summary(rows: list[dict]) -> dict:
    nominal = [r["nominal"] for r in rows]
    tuned = [r["tuned"] for r in rows]
    return {"recordings": len(rows), "nominal_mean": float(np.mean(nominal)), "tuned_mean": float(np.mean(tuned)),
            "better": int(sum(t < n for t, n in zip(tuned, nominal)))}


def failed_checks(checks: list) -> list[str]:
    """The held-out checks ((label, summary) pairs) where the tuned set is not better than the
    nominal point on the mean over the recordings it was not tuned on: any one makes the nominal
    point the recommendation."""
    return [label for label, c in checks if not c["tuned_mean"] < c["nominal_mean"]]


def cross_validate(trials: list[Trial], sims: list[Trial], k: int, args, space, settings) -> dict:
    """K folds over the (non-simulated) training recordings, in turn (recording i in fold i mod K):
    each fold tuned on the others and the simulated runs, then scored where it was not tuned."""
    folds = []
    for j in range(k):
        held = [t for i, t in enumerate(trials) if i % k == j]
        train = [t for i, t in enumerate(trials) if i % k != j] + sims
        fitness = make_fitness(train, args, settings)
        try:
            run = run_ga(fitness, space, args.pop, args.gens, args.seed)
        finally:
            fitness.close()
        rows = held_out_rows(held, space.nominal, run.best, args)
        folds.append({"fold": j + 1, "train": [os.path.abspath(t.path) for t in train],
                      "params": settings.with_tunables(run.best).tunables_in_units(),
                      "held_out": rows, **summary(rows)})
    every = [r for f in folds for r in f["held_out"]]
    return {"k": k, "folds": folds, **summary(every)}


SHARED_SHARE = 0.01  # a validation recording with this share of the training samples is not held out


def _digest(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sample_keys(trial: Trial) -> np.ndarray:
    """One 64-bit key per sample of a trial: its time, gyro and accelerometer bits mixed."""
    rows = np.ascontiguousarray(np.column_stack([trial.m.t_s, trial.m.gyro, trial.m.accel]))
    mix = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9, 0xD6E8FEB86659FD93,
                    0xFF51AFD7ED558CCD, 0xC4CEB9FE1A85EC53, 0x27D4EB2F165667C5], np.uint64)
    return (rows.view(np.uint64) * mix).sum(axis=1, dtype=np.uint64)


def check_held_out(validate: list[str], train: list[str]) -> None:
    """--validate recordings must be none of the training ones: not the same file, nor a copy
    (the same bytes); TuningError names the pair. (The same samples in another file:
    ``check_held_out_samples``.)"""
    digests = {}
    for v in validate:
        for t in train:
            if os.path.realpath(v) == os.path.realpath(t):
                raise TuningError(f"--validate {v}: not held out: it is the training recording {t}")
            if os.path.isfile(v) and os.path.isfile(t) and os.path.getsize(v) == os.path.getsize(t):
                for p in (v, t):
                    digests.setdefault(p, _digest(p))
                if digests[v] == digests[t]:
                    raise TuningError(f"--validate {v}: not held out: a copy of the training recording {t} "
                                      "(the same bytes)")


def check_held_out_samples(validate: list[Trial], train: list[Trial]) -> None:
    """A validation recording that holds SHARED_SHARE or more of its samples (time, gyro and
    accelerometer alike) in a training recording is not held out: TuningError names both."""
    train_keys = [(t, sample_keys(t)) for t in train]
    for v in validate:
        keys = sample_keys(v)
        for t, tk in train_keys:
            shared = int(np.isin(keys, tk).sum())
            if shared >= SHARED_SHARE * keys.size:
                raise TuningError(f"--validate {v.path}: not held out: {shared:,} of its {keys.size:,} samples "
                                  f"are samples of the training recording {t.path}")


def missing_recording(args) -> str:
    """The error for a command line without REC.tlog: what --train and --validate took (each takes
    every recording after it, REC.tlog too when it comes later)."""
    took = [f"--{name} took {' '.join(paths)}" for name, paths in (("train", args.train), ("validate", args.validate))
            if paths]
    if not took:
        return "the following arguments are required: REC.tlog"
    return (f"REC.tlog is missing: {'; '.join(took)} (a list takes every recording after it): "
            "give REC.tlog before --train and --validate")


def main(argv=None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    if args.recording is None:
        ap.error(missing_recording(args))
    start = time.perf_counter()
    fitness = None
    try:
        args.filter = filter_named(args.filter, args.nominal)
        module = FILTERS[args.filter]
        if args.pop < 4 or args.gens < 1:
            raise TuningError(f"--pop {args.pop} --gens {args.gens} makes no sense: use a population "
                              "of at least 4 and at least 1 generation")
        if args.simulate < 0 or args.simulate > 100:
            raise TuningError(f"--simulate {args.simulate}: give 0 to 100 runs")
        if not math.isfinite(args.worst_share):
            raise TuningError("--worst-share must be a number")
        user_paths = [args.recording] + args.train
        if args.cv is not None and not 2 <= args.cv <= len(user_paths):
            raise TuningError(f"--cv {args.cv}: cross-validation needs 2 to {len(user_paths)} folds (one "
                              f"training recording or more per fold; there are {len(user_paths)})")
        check_held_out(args.validate, user_paths)
        inputs = inputs_of(*user_paths, *args.validate, args.nominal, args.bounds, args.noise)
        check_folder(args.out, OUTPUTS, inputs)
        os.makedirs(args.out, exist_ok=True)
        base = module.read_settings(args.nominal) if args.nominal else module.Settings()
        noise = read_noise_model(args.noise) if args.noise else None
        floor = noise_floor(noise, base.TUNABLE, args.noise) if noise is not None else {}
        user_bounds = read_bounds(args.bounds) if args.bounds else {}
        need_reference = args.fitness != "nis"
        trials = [load(p, base, args, module, need_reference) for p in user_paths]
        if noise is not None and any(t.name == "rest_accel" for t in base.TUNABLE):
            # at the fastest recording's rate: there a rest_time_s holds the most samples to pass
            rest = rest_noise_floor(noise, max(t.rate_hz for t in trials), base.rest_time_s, args.noise)
            if rest is not None:
                floor["rest_accel"] = rest
        for t in base.TUNABLE:
            if floor.get(t.name, 0.0) > t.limits[1]:  # SearchSpace.with_floor keeps it at the limit
                _note(f"{args.noise}: {t.name} would need at least {floor[t.name]:.3g}, beyond its limit "
                      f"{t.limits[1]:g}: searched at the limit")

        def shaped(space: SearchSpace) -> SearchSpace:
            """Every search space: the physical limits (SearchSpace), the noise model's floor, --bounds."""
            return space.with_floor(floor).with_bounds(user_bounds)

        space = shaped(SearchSpace.around(base.tunable_vector(), args.span, base.TUNABLE))
        raised = [f"{t.name} {v / t.scale:.3g}" for t, v, was in zip(base.TUNABLE, space.nominal, base.tunable_vector())
                  if v > was * (1 + 1e-9)]
        if raised:
            _note(f"the nominal point raised to {args.noise}'s noise floor: {', '.join(raised)}")
        nominal = space.nominal
        base = base.with_tunables(nominal)
        trials = [replace(t, settings=t.settings.with_tunables(nominal)) for t in trials]
        settings = replace(base, declination_rad=None, mag_hard_iron_gauss=(0.0, 0.0, 0.0))  # tuning only
        sim_paths = simulate_training(args, args.out, inputs, trials[0].board) if args.simulate else []
        if args.simulate and not args.noise:
            _note("--simulate without --noise: the simulator's MPU-9250 noise model, not this sensor's")
        sims = [load(p, base, args, module, True, prefer_truth=True, simulated=True) for p in sim_paths]
        validate = [load(p, base, args, module, True, prefer_truth=True) for p in args.validate]
        check_held_out_samples(validate, trials)
        train = trials + sims
        fitness = make_fitness(train, args, settings)
        module.compile_seconds("evaluate")
        unit = fitness.unit

        def report(theta, group):
            if not all(t.m.truth_q is not None for t in group):
                return None
            return mean_report([rmse_report(t.m, theta, t.settings, t.mask) for t in group])

        nominal_f = float(fitness(nominal)[0])
        runs = {"GA": run_ga(fitness, space, args.pop, args.gens, args.seed)}
        doe = None
        if args.doe:
            doe = screen(fitness, nominal, args.doe, args.doe_factor)
            pareto_chart(doe, os.path.join(args.out, "pareto.png"), unit)
            doe_space = shaped(SearchSpace.from_effects(nominal, doe.effects, args.span, args.bounds_c, settings.TUNABLE))
            runs["GA with DoE"] = run_ga(fitness, doe_space, args.pop, args.gens, args.seed)
        best_label = min(runs, key=lambda k: runs[k].best_fitness)  # with --doe, the better of the two
        best = runs[best_label]
        evaluations = fitness.evaluations
        fitness.close()
        fitness = None
        cv = cross_validate(trials, sims, args.cv, args, space, settings) if args.cv else None
        validation = held_out_rows(validate, nominal, best.best, args)
        checks = ([("cross-validation", cv)] if cv else []) + (
            [("validation", summary(validation))] if validation else [])
        fails = failed_checks(checks)
        recommend = "nominal" if fails else "tuned"
        plot_convergence(runs, os.path.join(args.out, "convergence.png"), unit)
        where = ", ".join(os.path.basename(p) for p in user_paths) + (
            f" and {len(sim_paths)} simulated run(s)" if sim_paths else "")
        tuned = settings.with_tunables(best.best)
        what = (f"razor-tune ({best_label}, fitness {args.fitness}, reference {args.reference}, seed "
                f"{args.seed}) on {where}")
        write_atomic(os.path.join(args.out, "candidate.toml"), settings_toml(
            tuned, f"the search's best: {what}\nsite constants (declination, hard iron) come with each recording"))
        write_atomic(os.path.join(args.out, "tuned.toml"), settings_toml(
            tuned if recommend == "tuned" else settings,
            (f"tuned by {what}" if recommend == "tuned" else
             f"the nominal point: the tuned set (candidate.toml) did not beat it on held-out data "
             f"({' and '.join(fails)})")
            + "\nsite constants (declination, hard iron) come with each recording"))

        def entry(theta, f_value, result=None):
            e = {"params": settings.with_tunables(theta).tunables_in_units(), "fitness": f_value,
                 "rmse_deg": None, "error_deg": None}
            r = report(theta, train)
            if r:
                e.update(r)
            if result is not None:
                e.update({"history": result.history, "evaluations": result.evaluations,
                          "elapsed_s": result.elapsed_s,
                          "generations_to_1pct": result.generations_to_within(0.01)})
            return e

        result = {
            "filter": args.filter, "fitness": args.fitness, "fitness_unit": unit,
            "worst_share": None if args.worst_share < 0 else args.worst_share, "reference": args.reference,
            "train": [os.path.abspath(p) for p in user_paths],
            "simulated": [os.path.abspath(p) for p in sim_paths],
            "sites": {t.name: {"declination_deg": math.degrees(t.settings.declination_rad),
                               "hard_iron_gauss": list(t.settings.mag_hard_iron_gauss)} for t in train + validate},
            "seed": args.seed, "pop": args.pop, "gens": args.gens,
            "nominal": entry(nominal, nominal_f),
            "best": {"run": best_label, **entry(best.best, best.best_fitness)},
            "ga": entry(runs["GA"].best, runs["GA"].best_fitness, runs["GA"]),
            "ga_doe": entry(runs["GA with DoE"].best, runs["GA with DoE"].best_fitness, runs["GA with DoE"]) if doe else None,
            "history": best.history,
            "doe": doe.as_dict() if doe else None,
            "bounds": {"GA": space.in_units(),
                       **({"GA with DoE": doe_space.in_units()} if doe else {})},
            "per_recording": {t.name: {"nominal": objective_of(t, nominal, args),
                                       "tuned": objective_of(t, best.best, args)} for t in train},
            "cv": cv,
            "validation": [{**row, "nominal_report": rmse_report(t.m, nominal, t.settings, t.mask),
                            "tuned_report": rmse_report(t.m, best.best, t.settings, t.mask)}
                           for row, t in zip(validation, validate)],
            "held_out": {label: {k: c[k] for k in ("recordings", "nominal_mean", "tuned_mean", "better")}
                         for label, c in checks},
            "recommendation": recommend,
            "recommended": (tuned if recommend == "tuned" else settings).tunables_in_units(),
        }
        result["evaluations"] = evaluations
        result["elapsed_s"] = time.perf_counter() - start
        write_atomic(os.path.join(args.out, "tune.json"), json.dumps(json_finite(result), indent=1) + "\n")
    except (RazorError, OSError, ValueError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if fitness is not None:
            fitness.close()

    print_result(result, runs, doe, args, len(trials), len(sims))
    return 0


BOUNDS = Table({"bounds": Table(extra=List(Num(0, gt=True), length=2))}, required=frozenset({"bounds"}))


def read_bounds(path: str) -> dict:
    """--bounds B.toml: [bounds] name = [low, high] (``BOUNDS``; the names are checked against the
    filter's tunables by ``SearchSpace.with_bounds``)."""
    return check(BOUNDS, read_toml(path), path, TuningError, TOML)["bounds"]


def print_result(result: dict, runs: dict, doe, args, n_user: int, n_sim: int) -> None:
    metric = {"rmse": "overall RMSE", "broad": "total error", "nis": "NLL per update"}[args.fitness]
    unit = "" if args.fitness == "nis" else " deg"
    need_reference = args.fitness != "nis"
    print(f"{n_user} training recording(s)" + (f" and {n_sim} simulated run(s)" if n_sim else "")
          + f", fitness {args.fitness} against {args.reference if need_reference else 'no reference'} "
          f"({result['fitness_unit']}); {result['evaluations']:,} filter runs in {result['elapsed_s']:.1f} s")
    print("training data (what the search saw):")
    print(f"{'':16s}{'roll':>9s}{'pitch':>9s}{'heading':>9s}{'overall':>9s}{'fitness':>11s}{'gens to 1%':>12s}")
    rows = [("nominal", result["nominal"], None), ("GA", result["ga"], runs["GA"])]
    if doe:
        rows.append(("GA with DoE", result["ga_doe"], runs["GA with DoE"]))
    for label, e, run in rows:
        r = e["rmse_deg"] or {}
        cells = "".join(f"{r.get(k, math.nan):9.4f}" for k in ("roll", "pitch", "heading", "overall"))
        gens = f"{run.generations_to_within(0.01):12d}" if run else " " * 12
        print(f"{label:16s}{cells}{e['fitness']:11.4f}{gens}")
    if doe:
        d = result["doe"]
        agree = d.get("agreeing_recordings") if d.get("recordings", 0) > 1 else None
        which = "recordings, simulated runs included," if n_sim else "recordings"
        print("DoE: " + ", ".join(f"{k} {v:+.3g}" + (f" ({agree[k]} of {d['recordings']} {which} share its sign)"
                                                        if agree else "")
                                  for k, v in list(d["effects"].items())[:4])
              + f" ... (Lenth margin {doe.margin:.3g}; significant: {', '.join(d['significant']) or 'none'})")
    cv = result["cv"]
    if cv:
        print(f"cross-validation, {cv['k']} folds ({metric}{unit}, each recording scored by a set tuned without it):")
        for fold in cv["folds"]:
            for row in fold["held_out"]:
                print(f"  fold {fold['fold']}  {os.path.basename(row['recording'])[:44]:44s} nominal "
                      f"{row['nominal']:8.4f}  tuned {row['tuned']:8.4f}")
    for v in result["validation"]:
        print(f"validation {os.path.basename(v['recording'])}: {metric} {v['nominal']:.4f} (nominal) -> "
              f"{v['tuned']:.4f}{unit} (tuned)")
    for label, c in result["held_out"].items():
        print(f"held out ({label}): {metric} {c['nominal_mean']:.4f} nominal, {c['tuned_mean']:.4f} tuned{unit}, "
              f"tuned better on {c['better']} of {c['recordings']}")
    if not result["held_out"]:
        print(f"{PROG}: note: no held-out check (give --cv K or --validate OTHER.tlog): the figures "
              "above are on the training data", file=sys.stderr)
    if result["recommendation"] == "nominal":
        print("the tuned set is not better than the nominal point on held-out data: tuned.toml is the "
              "nominal point (the tuned set is in candidate.toml)")
    out = args.out
    print(f"wrote {os.path.join(out, 'tuned.toml')} ({result['recommendation']}), candidate.toml, tune.json, "
          "convergence.png" + (", pareto.png" if doe else "") + (f", {SIM_FOLDER}/" if n_sim else ""))
