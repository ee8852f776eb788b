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
import math
import os
import sys
import time
from functools import partial
from dataclasses import replace
from importlib.metadata import entry_points

import host.ahrs
from host.ahrs import FILTER_HELP, FILTER_NAMES, filter_named
from host.ahrs.settings import settings_toml
from host.cli.helptext import doc_parser
from host.tuning.doe import DEFAULT_FACTOR, DESIGNS, pareto_chart
from host.tuning.fitness import DEFAULT_WORST_SHARE, DIVERGED, OBJECTIVES
from host.tuning.pipeline import TuneConfig, TuneResult, Trials, check_folds, check_search, read_bounds, tune
from host.tuning.reference import DEFAULT_CUTOFF_HZ
from host.tuning.space import DEFAULT_SPAN
from host.tuning.trials import SIM_DEFAULT_RUNS, SIM_MOTIONS, check_held_out, load_trial, sim_cache, sim_runs
from protocol import RazorError, params as param_table
from protocol.manifest import manifest_path, write_atomic
from protocol.files import save_figure
from protocol.noise_model import read_noise_model
from protocol.outputs import check_folder, check_outputs, inputs_of
from protocol.programs import note, usage_requiring, warning

PROG = "razor-tune"
OUTPUTS = ("tuned.toml", "candidate.toml", "tune.json", "convergence.png", "pareto.png")  # into --out
SIM_FOLDER = "simulated"  # --simulate's recordings, in --out
SITE_LINE = "site constants (declination, hard iron) come with each recording"


_note = partial(note, PROG)
_warn = partial(warning, PROG)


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
    ap.add_argument("--filter", choices=FILTER_NAMES, help=FILTER_HELP)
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
    # optional to argparse only so that --train and --validate, which take every recording after them,
    # may come first (``missing_recording``): it is required
    usage_requiring(ap, "REC.tlog")
    return ap


def config_of(args) -> TuneConfig:
    """The pipeline's configuration from the command line, checked before any file is read (the
    filter's defaults, no noise model, no bounds yet: ``with_files``)."""
    return TuneConfig(
        filter=filter_named(args.filter, args.nominal), nominal_path=args.nominal, noise_path=args.noise,
        span=args.span, bounds_c=args.bounds_c, doe=args.doe, doe_factor=args.doe_factor, pop=args.pop,
        gens=args.gens, seed=args.seed, fitness=args.fitness, reference=args.reference,
        smooth_hz=args.smooth_hz, worst_share=None if args.worst_share < 0 else args.worst_share, cv=args.cv,
        simulate=args.simulate, declination_deg=args.declination, dask=args.dask)


def with_files(config: TuneConfig, bounds_path: str | None) -> TuneConfig:
    """config with its files read: the nominal point, the noise model (checked as the config is
    made), then the bounds."""
    module = host.ahrs.FILTERS[config.filter]
    config = replace(config, settings=module.read_settings(config.nominal_path) if config.nominal_path
                     else module.Settings(), noise=read_noise_model(config.noise_path) if config.noise_path else None)
    return replace(config, bounds=read_bounds(bounds_path) if bounds_path else {})


def simulator():
    """The device side's simulator (``firmware_emu.simulate.record``), found through its
    ``razor.simulator`` entry point: host never imports firmware_emu."""
    found = entry_points(group="razor.simulator", name="record")
    if not found:
        raise RazorError("--simulate needs the emulator's simulator (the razor.simulator entry point of "
                         "razor-toolkit): install the package")
    return next(iter(found)).load()


def simulate_training(config: TuneConfig, folder: str, inputs: list, board: dict) -> list[str]:
    """--simulate: the pipeline's simulated runs (``sim_runs``) written into folder, each with its
    manifest (its declination and hard iron), from the noise model and the first training
    recording's board settings; each made once and copied from the simulator's cache (``sim_cache``)
    afterwards. They run in this process, one after another: a child process for each kept the
    device side out of the host's imports, which the entry point does too."""
    record = simulator()
    noise = {"noise": config.noise, "noise_name": config.noise_path} if config.noise is not None else {}
    os.makedirs(folder, exist_ok=True)
    paths = []
    for i, run in enumerate(sim_runs(config.simulate, config.seed, board)):
        path = os.path.join(folder, run.name)
        check_outputs([path, manifest_path(path)], inputs, replace_recordings=True)
        try:
            record(path, run.motion, run.duration_s, seed=run.seed, params=run.params, cache=sim_cache(),
                   turn_on_bias_deg_s=run.turn_on_bias_deg_s, declination_deg=run.declination_deg, **noise)
        except (RazorError, OSError, ValueError) as exc:
            raise RazorError(f"the simulated training run {i + 1} failed: {exc}") from None
        paths.append(path)
    return paths


def write_results(result: TuneResult, out: str) -> None:
    """tuned.toml (the recommendation), candidate.toml (the search's best), tune.json and the plots."""
    c = result.config
    n_sim = len(result.simulated)
    where = ", ".join(os.path.basename(p) for p in result.train) + (
        f" and {n_sim} simulated run(s)" if n_sim else "")
    what = f"razor-tune ({result.best_run}, fitness {c.fitness}, reference {c.reference}, seed {c.seed}) on {where}"
    if result.screening is not None:
        pareto_chart(result.screening, os.path.join(out, "pareto.png"), result.fitness_unit)
    plot_convergence(result.runs, os.path.join(out, "convergence.png"), result.fitness_unit)
    write_atomic(os.path.join(out, "candidate.toml"), settings_toml(
        result.tuned, f"the search's best: {what}\n{SITE_LINE}"))
    why = (f"tuned by {what}" if result.recommendation == "tuned" else
           f"the nominal point: the tuned set (candidate.toml) did not beat it on held-out data "
           f"({' and '.join(result.failed)})")
    write_atomic(os.path.join(out, "tuned.toml"), settings_toml(result.recommended, f"{why}\n{SITE_LINE}"))
    write_atomic(os.path.join(out, "tune.json"), result.as_json())


def plot_convergence(runs: dict, path: str, unit: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=(10, 5), layout="constrained")
    for (label, result), color in zip(runs.items(), ("C0", "C1")):
        g = [h["generation"] for h in result.history]
        best = [h["best"] for h in result.history]
        ax.plot(g, best, color=color, lw=1.5, label=f"{label}: best, final {best[-1]:.4g}")
        ax.plot(g[-1], best[-1], "o", color=color)
        ax.plot(g, [h["mean"] for h in result.history], color=color, ls="--", lw=0.9, label=f"{label}: mean")
        ax.plot(g, [h["worst"] for h in result.history], color=color, ls=":", lw=0.9, label=f"{label}: worst")
    values = [h[k] for r in runs.values() for h in r.history for k in ("best", "mean", "worst")]
    if min(values) > 0:
        ax.set_yscale("log")
    else:  # a fitness relative to the nominal point's (0), better below: a plain axis, 0 marked
        shown = [v for v in values if v < DIVERGED]  # a diverged set's worst off the top
        pad = 0.05 * (max(shown) - min(shown)) or 0.1
        ax.set_ylim(min(shown) - pad, max(shown) + pad)
        ax.axhline(0.0, color="k", lw=0.8, label="0: the nominal point")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("generation")
    ax.set_ylabel(f"fitness ({unit}), lower is better")
    ax.grid(alpha=0.3, which="both")
    fig.legend(fontsize=8, loc="outside right upper")
    ax.set_title("GA convergence: best, mean and worst of each generation", fontsize=9)
    save_figure(fig, path)
    plt.close(fig)


ROUGH_RATE = 5e6  # filter-samples/s of the parallel kernel on two cores (docs/benchmarks.md: 7 M), for the plan


def plan_line(config: TuneConfig, trials: list, sims: list) -> str:
    """What the run will do and roughly how long it will take, said before any of it (the
    simulated runs too: sims, ``sim_runs``'s, not made yet): the GA runs (with --doe a second, and
    one per fold of --cv), their filter runs and the samples each passes over, at ROUGH_RATE; the
    first run on a fresh install compiles the kernel first."""
    searches = 1 + bool(config.doe) + (config.cv or 0)
    runs = searches * config.pop * config.gens
    samples = sum(len(t.m.t_s) for t in trials)
    simulated = len(sims)
    parts = [f"{config.pop} x {config.gens} generations"] + (["a DoE screening and a second GA"] if config.doe else []) \
        + ([f"{config.cv} folds of cross-validation"] if config.cv else [])
    default_rate = param_table.get("IMU_ODR_HZ").default
    seconds = runs * (samples + sum(r.duration_s * r.params.get("IMU_ODR_HZ", default_rate) for r in sims)) / ROUGH_RATE
    return (f"{PROG}: tuning the {host.ahrs.FILTERS[config.filter].label}'s {len(host.ahrs.FILTERS[config.filter].TUNABLE)} parameters on "
            f"{len(trials)} recording(s) ({samples:,} samples{f', and {simulated} simulated' if simulated else ''}): "
            f"GA of {', '.join(parts)}, about {runs:,} parameter sets, each run over "
            f"{len(trials) + simulated} recording(s): roughly {_duration(seconds)} "
            "(plus the kernel's compile on a first run)")


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.0f} min"


class GenerationProgress:
    """One progress bar per GA run (rich, on a terminal: the generations done, elapsed and to go),
    or, when stderr is not a terminal, a line per generation with the same figures."""

    def __init__(self, stream=sys.stderr):
        self.stream = stream
        self.bar = None
        if stream.isatty():
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, \
                TimeRemainingColumn

            self.bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                TextColumn("best {task.fields[best]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                                console=Console(file=stream), transient=False)

    def __call__(self, label: str, gens: int):
        """The callable the GA run ``label`` tells each of its gens generations to."""
        started = time.perf_counter()
        if self.bar is not None:
            if not self.bar.live.is_started:
                self.bar.start()
            task = self.bar.add_task(label, total=gens, best="-")

            def generation(n: int, best: float) -> None:
                self.bar.update(task, completed=n, best=f"{best:.4g}")
            return generation

        def line(n: int, best: float) -> None:
            spent = time.perf_counter() - started
            print(f"{PROG}: {label}: generation {n} of {gens}, best {best:.4g}, {spent:.0f} s, about "
                  f"{_duration(spent / n * (gens - n))} to go", file=self.stream, flush=True)
        return line

    def close(self) -> None:
        if self.bar is not None and self.bar.live.is_started:
            self.bar.stop()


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
    try:
        config = config_of(args)
        user_paths = [args.recording] + args.train
        check_folds(config.cv, len(user_paths))
        check_held_out(args.validate, user_paths)
        inputs = inputs_of(*user_paths, *args.validate, args.nominal, args.bounds, args.noise)
        check_folder(args.out, OUTPUTS, inputs)
        config = with_files(config, args.bounds)
        train = [load_trial(p, config, note=_note, warn=_warn) for p in user_paths]
        check_search(config, train, _note)
        print(plan_line(config, train, sim_runs(config.simulate, config.seed, train[0].board)),
              file=sys.stderr, flush=True)
        os.makedirs(args.out, exist_ok=True)  # once the inputs are accepted: a refused run leaves no folder
        sim_paths = (simulate_training(config, os.path.join(args.out, SIM_FOLDER), inputs, train[0].board)
                     if config.simulate else [])
        if config.simulate and config.noise is None:
            _note("--simulate without --noise: the simulator's MPU-9250 noise model, not this sensor's")
        sims = [load_trial(p, config, prefer_truth=True, simulated=True, note=_note, warn=_warn) for p in sim_paths]
        validate = [load_trial(p, config, prefer_truth=True, note=_note, warn=_warn) for p in args.validate]
        progress = GenerationProgress()
        try:
            result = tune(Trials(train, sims, validate), config, started=start, progress=progress)
        finally:
            progress.close()
        write_results(result, args.out)
    except (RazorError, OSError, ValueError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    print_result(result, args.out)
    return 0


def print_result(result: TuneResult, out: str) -> None:
    """The thesis's table (nominal, GA, GA with DoE) on the training data, then the held-out figures."""
    c, runs, doe = result.config, result.runs, result.screening
    n_sim = len(result.simulated)
    metric = {"rmse": "overall RMSE", "broad": "total error", "nis": "NLL per update"}[c.fitness]
    unit = " deg" if c.needs_reference else ""
    print(f"{len(result.train)} training recording(s)" + (f" and {n_sim} simulated run(s)" if n_sim else "")
          + f", fitness {c.fitness} against {c.reference if c.needs_reference else 'no reference'} "
          f"({result.fitness_unit}); {result.evaluations:,} filter runs in {result.elapsed_s:.1f} s")
    print("training data (what the search saw):")
    print(f"{'':16s}{'roll':>9s}{'pitch':>9s}{'heading':>9s}{'overall':>9s}{'fitness':>11s}{'gens to 1%':>12s}")
    rows = [("nominal", result.nominal, None), ("GA", result.ga, runs["GA"])]
    if doe:
        rows.append(("GA with DoE", result.ga_doe, runs["GA with DoE"]))
    for label, e, run in rows:
        r = e["rmse_deg"] or {}
        cells = "".join(f"{r.get(k, math.nan):9.4f}" for k in ("roll", "pitch", "heading", "overall"))
        gens = f"{run.generations_to_within(0.01):12d}" if run else " " * 12
        print(f"{label:16s}{cells}{e['fitness']:11.4f}{gens}")
    if doe:
        d = result.doe
        agree = d.get("agreeing_recordings") if d.get("recordings", 0) > 1 else None
        which = "recordings, simulated runs included," if n_sim else "recordings"
        print("DoE: " + ", ".join(f"{k} {v:+.3g}" + (f" ({agree[k]} of {d['recordings']} {which} share its sign)"
                                                        if agree else "")
                                  for k, v in list(d["effects"].items())[:4])
              + f" ... (Lenth margin {doe.margin:.3g}; significant: {', '.join(d['significant']) or 'none'})")
    cv = result.cv
    if cv:
        print(f"cross-validation, {cv['k']} folds ({metric}{unit}, each recording scored by a set tuned without it):")
        for fold in cv["folds"]:
            for row in fold["held_out"]:
                print(f"  fold {fold['fold']}  {os.path.basename(row['recording'])[:44]:44s} nominal "
                      f"{row['nominal']:8.4f}  tuned {row['tuned']:8.4f}")
    for v in result.validation:
        print(f"validation {os.path.basename(v['recording'])}: {metric} {v['nominal']:.4f} (nominal) -> "
              f"{v['tuned']:.4f}{unit} (tuned)")
    for label, h in result.held_out.items():
        print(f"held out ({label}): {metric} {h['nominal_mean']:.4f} nominal, {h['tuned_mean']:.4f} tuned{unit}, "
              f"tuned better on {h['better']} of {h['recordings']}")
    if not result.held_out:
        _note("no held-out check (give --cv K or --validate OTHER.tlog): the figures above are on the "
              "training data")
    if result.recommendation == "nominal":
        print("the tuned set is not better than the nominal point on held-out data: tuned.toml is the "
              "nominal point (the tuned set is in candidate.toml)")
    print(f"wrote {os.path.join(out, 'tuned.toml')} ({result.recommendation}), candidate.toml, tune.json, "
          "convergence.png" + (", pareto.png" if doe else "") + (f", {SIM_FOLDER}/" if n_sim else ""))
