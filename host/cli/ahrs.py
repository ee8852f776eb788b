"""razor-ahrs: run an attitude filter over a recording; with ground truth, its error.

    razor-ahrs REC.tlog [--params P.toml] [--filter mekf|thesis] [--json OUT.json] [--plots DIR]
                        [--estimate OUT.csv|OUT.npz] [--declination DEG] [--latitude DEG]
                        [--fit-hard-iron | --fit-soft-iron] [--smooth]

Prints a summary and, when the recording has truth, the error table: the thesis's roll, pitch and
heading RMSE and their root-sum-square (overall), and BROAD's total, heading and inclination error
angles, all in degrees. The declination, a constant of the place, comes from --declination, else the
recording's manifest (``site``, or a simulated recording's field), else the parameter file (with a
note), else 0 (heading is then magnetic). The MEKF's gyro delay is the parameter file's, else the
datasheet's at the recording's own low-pass (IMU_DLPF_HZ), else 5.9 ms (the firmware's default).

--fit-hard-iron (an offset) and --fit-soft-iron (an ellipsoid: a matrix and an offset) fit the
magnetometer's calibration to the recording's turns and print the field's spread before and after;
a fit that does not explain the field (it must halve the spread of both the field's norm and its
dip) is not applied, with a warning, and the filter runs on the readings as they are.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from functools import partial

import numpy as np

import host.ahrs
from host.ahrs import FILTER_HELP, FILTER_NAMES, filter_named
from host.ahrs.magcal import HardIronFit, field_norms, fit_hard_iron, fit_soft_iron
from host.ahrs.metrics import attitude_errors
from host.ahrs.quaternion import to_euler
from host.ahrs.site import (TruthBias, filter_settings, gyro_delay, load_recording, recording_score_mask,
                            recording_site, recording_truth_bias)
from host.cli.helptext import doc_parser
from protocol import RazorError, Recording
from protocol.manifest import json_finite, write_atomic
from protocol.files import replacing, save_figure
from protocol.outputs import check_folder, check_outputs, inputs_of
from protocol.programs import modules_loaded, note, run_to_end, warning

PROG = "razor-ahrs"
MAX_PLOT_POINTS = 20_000


_note = partial(note, PROG)
_warn = partial(warning, PROG)


def field_norm_spread(rec: Recording, hard_iron_gauss) -> float | None:
    """Relative standard deviation of the magnetometer's norm (after the hard iron): a few percent
    for a calibrated magnetometer that is turned; tens of percent with an uncorrected hard iron."""
    norm = field_norms(rec, hard_iron_gauss)
    if norm.size < 50:
        return None
    return float(norm.std() / norm.mean()) if norm.mean() > 0 else None


def error_table(err) -> str:
    return (f"{'':14s}{'roll':>9s}{'pitch':>9s}{'heading':>9s}{'overall':>9s}\n"
            f"{'RMSE (deg)':14s}{err.roll:9.4f}{err.pitch:9.4f}{err.heading:9.4f}{err.overall:9.4f}\n"
            f"{'':14s}{'total':>9s}{'heading':>9s}{'inclin.':>9s}\n"
            f"{'BROAD (deg)':14s}{err.total:9.4f}{err.heading_broad:9.4f}{err.inclination:9.4f}")


def write_estimate(path: str, est) -> None:
    """The per-sample estimate as CSV or, for a .npz name, numpy arrays (SI)."""
    euler = np.degrees(to_euler(est.q))
    if path.endswith(".npz"):
        with replacing(path) as f:
            np.savez(f, t_s=est.t_s, q=est.q, bias_rad_s=est.bias, p_diag=est.p_diag, nis=est.nis,
                     nis_dof=est.nis_dof, innovation=est.innovation, status=est.status)
        return
    header = ("t_s,qw,qx,qy,qz,roll_deg,pitch_deg,heading_deg,bias_x_deg_s,bias_y_deg_s,bias_z_deg_s,"
              "nis,status")
    cols = np.column_stack([est.t_s, est.q, euler, np.degrees(est.bias), est.nis, est.status])
    with replacing(path, "w") as f:
        np.savetxt(f, cols, delimiter=",", header=header, comments="",
                   fmt=["%.6f"] + ["%.9f"] * 4 + ["%.5f"] * 3 + ["%.6f"] * 3 + ["%.4g", "%d"])


PLOTS = ("attitude.png", "errors.png", "bias.png")  # what --plots writes
SETTLE_S = 30.0  # attitude.png's and bias.png's y ranges: what is drawn from then on (the start-up transient clipped)


def wrap_breaks(t: np.ndarray, angle_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """t and an angle (deg) with a NaN between the samples where it wraps (a step of more than
    180 deg), so that a line through them breaks there instead of crossing the plot."""
    at = np.flatnonzero(np.abs(np.diff(angle_deg)) > 180) + 1
    return np.insert(t, at, np.nan), np.insert(angle_deg, at, np.nan)


def settled_scale(ax, t: np.ndarray, curves: list, bound: float = math.inf) -> bool:
    """The one rule of attitude.png's and bias.png's y ranges: on a recording of 2 SETTLE_S or more,
    ax's y range is that of the curves (arrays along t) from SETTLE_S on, a tenth wider each side
    (within +-bound); whether a sample before SETTLE_S is then off the scale (clipped)."""
    if t[-1] < 2 * SETTLE_S:
        return False
    settled = t >= SETTLE_S
    lo = min(np.nanmin(c[settled]) for c in curves)
    hi = max(np.nanmax(c[settled]) for c in curves)
    if not hi > lo:
        return False
    lo, hi = max(lo - 0.1 * (hi - lo), -bound), min(hi + 0.1 * (hi - lo), bound)
    ax.set_ylim(lo, hi)
    return any(((c[~settled] < lo) | (c[~settled] > hi)).any() for c in curves)


def clipped_note(clipped: bool) -> str:
    return f"\n(the y scale is that of t ≥ {SETTLE_S:g} s: the start-up transient is clipped)" if clipped else ""


def plot_step(samples: int) -> int:
    """The plots draw every plot_step-th sample (at most about MAX_PLOT_POINTS)."""
    return max(1, samples // MAX_PLOT_POINTS)


def kept_every(args, rec: Recording) -> int:
    """The filter's outputs the run keeps (``Filter.run``'s every): every sample's for --estimate,
    --json, --smooth and the errors against truth; else what --plots draws, or only the last's."""
    if args.estimate or args.json or args.smooth or rec.has_truth:
        return 1
    return plot_step(len(rec)) if args.plots else max(len(rec), 1)


def plot(rec: Recording, est, out: str, title: str, truth_bias: TruthBias | None = None) -> list[str]:
    """attitude.png (with the truth when the recording has it), errors.png (with truth) and
    bias.png (with truth_bias, the gyro bias a simulated recording's manifest knows) into out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    os.makedirs(out, exist_ok=True)
    step = plot_step(len(rec))
    rows = slice(None, None, step) if est.rows is None else np.searchsorted(est.rows, np.arange(0, len(rec), step))
    t = est.t_s[rows] - est.t_s[0]
    euler = np.degrees(to_euler(est.q[rows]))
    truth = np.degrees(to_euler(rec.truth_q[::step])) if rec.has_truth else None
    names = ("roll", "pitch", "heading")
    written = []

    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True, layout="constrained")
    clipped = False
    for i, ax in enumerate(axes):
        ax.plot(*wrap_breaks(t, euler[:, i]), lw=0.8, label="estimate")
        if truth is not None:
            ax.plot(*wrap_breaks(t, truth[:, i]), lw=0.8, ls="--", label="truth")
        drawn = [euler[:, i]] + ([truth[:, i]] if truth is not None else [])
        clipped |= settled_scale(ax, t, drawn, bound=180.0)
        ax.set_ylabel(f"{names[i]} (deg)")
        ax.grid(alpha=0.3)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside right upper", fontsize=8)
    axes[0].set_title(title + clipped_note(clipped), fontsize=9)
    axes[-1].set_xlabel("time (s)")
    written.append(os.path.join(out, PLOTS[0]))
    save_figure(fig, written[-1])
    plt.close(fig)

    if truth is not None:
        d = euler - truth
        d[:, 0] = (d[:, 0] + 180) % 360 - 180
        d[:, 2] = (d[:, 2] + 180) % 360 - 180
        fig, axes = plt.subplots(3, 1, figsize=(11, 7), sharex=True)
        for i, ax in enumerate(axes):
            ax.plot(t, d[:, i], lw=0.6)
            ax.set_ylabel(f"{names[i]} error (deg)")
            ax.grid(alpha=0.3)
        axes[0].set_title(title + ": estimate minus truth", fontsize=9)
        axes[-1].set_xlabel("time (s)")
        fig.tight_layout()
        written.append(os.path.join(out, PLOTS[1]))
        save_figure(fig, written[-1])
        plt.close(fig)

    fig, ax = plt.subplots(figsize=(11, 4.5), layout="constrained")
    bias = np.degrees(est.bias[rows])
    sd = np.degrees(np.sqrt(np.abs(est.p_diag[rows, 3:])))
    low, high = bias - sd, bias + sd
    true = None if truth_bias is None else np.degrees(truth_bias.rad_s[::step])
    for i, (axis, color) in enumerate(zip("xyz", ("C0", "C1", "C2"))):
        ax.plot(t, bias[:, i], color=color, lw=0.9, label=f"b_{axis}")
        ax.fill_between(t, low[:, i], high[:, i], color=color, alpha=0.15)
        if true is not None:
            ax.plot(t, true[:, i], color=color, lw=1.2, ls="--")
    handles, _ = ax.get_legend_handles_labels()
    if true is not None:
        handles.append(Line2D([], [], color="k", lw=1.2, ls="--",
                              label="truth (the simulated turn-on bias and temperature drift; its Gauss-Markov "
                                    f"wander, σ {math.degrees(truth_bias.wander_rad_s):.2g} deg/s, is not recorded)"))
    drawn = [low, high] + ([true] if true is not None else [])
    clipped = settled_scale(ax, t, drawn)
    ax.set_ylabel("gyro bias estimate (deg/s), ±1σ")
    ax.set_xlabel("time (s)")
    ax.grid(alpha=0.3)
    fig.legend(handles=handles, fontsize=8, ncol=len(handles), loc="outside lower center")
    ax.set_title(title + ": gyro bias estimate and its ±1σ band" + clipped_note(clipped), fontsize=9)
    written.append(os.path.join(out, PLOTS[2]))
    save_figure(fig, written[-1])
    plt.close(fig)
    return written


def parser() -> argparse.ArgumentParser:
    ap = doc_parser(PROG, __doc__)
    ap.add_argument("recording", metavar="REC.tlog", help="the recording to run the filter over")
    ap.add_argument("--params", metavar="P.toml",
                    help="filter settings (razor-noise's nominal.toml, razor-tune's tuned.toml); "
                         "default: the filter's defaults")
    ap.add_argument("--filter", choices=FILTER_NAMES, help=FILTER_HELP)
    ap.add_argument("--json", metavar="OUT.json", help="write the results as JSON")
    ap.add_argument("--plots", metavar="DIR", help="write attitude.png, errors.png and bias.png")
    ap.add_argument("--estimate", metavar="OUT", help="write the per-sample estimate (.csv or .npz)")
    ap.add_argument("--declination", type=float, metavar="DEG",
                    help="magnetic declination, degrees east of true north")
    ap.add_argument("--latitude", type=float, metavar="DEG",
                    help="compensate the Earth's rotation (the thesis EKF: with --filter thesis)")
    fit = ap.add_mutually_exclusive_group()
    fit.add_argument("--fit-hard-iron", action="store_true",
                     help="fit the magnetometer's hard-iron offset to this recording's turns (applied when "
                          "it explains the field)")
    fit.add_argument("--fit-soft-iron", action="store_true",
                     help="fit the magnetometer's soft and hard iron (an ellipsoid: a matrix and an offset) to "
                          "this recording's turns (applied when it explains the field)")
    ap.add_argument("--smooth", action="store_true",
                    help="the MEKF forward, then backward over the whole recording (a Rauch-Tung-Striebel "
                         "smoother): every attitude from all of the data, for analysis after the fact "
                         "(with --filter mekf)")
    return ap


def check_args(args) -> None:
    """RazorError for options that do not go together or outputs that cannot be written."""
    if args.smooth and args.filter != "mekf":
        given = (f"{args.params} holds the {args.filter} filter's settings" if args.params
                 else f"--filter {args.filter}")
        raise RazorError(f"--smooth: the smoother is the MEKF's, and {given}; run it with the MEKF's "
                         "settings, or without --smooth")
    for path, what in ((args.json, "JSON"), (args.estimate, "estimate")):
        if path and not os.path.isdir(os.path.dirname(os.path.abspath(path))):
            raise RazorError(f"cannot write the {what} to {path}: its folder does not exist")
    if args.estimate and not args.estimate.endswith((".csv", ".npz")):
        raise RazorError(f"--estimate {args.estimate}: name it .csv or .npz")
    inputs = inputs_of(args.recording, args.params)
    check_outputs([args.json, args.estimate], inputs)
    if args.plots:
        check_folder(args.plots, PLOTS, inputs)


def fit_magnetometer(args, rec: Recording):
    """--fit-hard-iron or --fit-soft-iron: the fit (None without either), printed with its check;
    one that does not explain the field is said in a warning (and not applied, ``settings_for``)."""
    if not (args.fit_hard_iron or args.fit_soft_iron):
        return None
    fit = fit_hard_iron(rec) if args.fit_hard_iron else fit_soft_iron(rec)
    what = "hard iron" if isinstance(fit, HardIronFit) else "soft iron"
    line = f"{what} offset {', '.join(f'{v:+.4f}' for v in fit.offset_gauss)} gauss"
    if not isinstance(fit, HardIronFit):
        line += ", matrix " + "; ".join(", ".join(f"{v:.4f}" for v in row) for row in fit.matrix)
        line += f" (axis ratio {fit.axis_ratio:.3f})"
    print(f"{line}; field {fit.radius_gauss:.3f} gauss, residual {fit.residual_gauss * 1e3:.1f} mG, "
          f"{fit.samples} samples, spread {fit.spread:.2f}; {fit.check.line()}: "
          + ("applied" if fit.check.explains else "not applied"))
    if not fit.check.explains:
        _warn(f"the {what} fit {fit.check.verdict()}: not applied")
    return fit


def settings_for(args, module, site, fit):
    """The filter's settings for this recording: the parameter file's (or the defaults) with the
    recording's site, --latitude and the magnetometer's fit where it explains the field (a soft-iron fit is
    applied to the recording, ``corrected``: the settings then have no hard iron)."""
    if not args.params:
        _note(f"no --params: {module.Settings.DEFAULTS}")
    settings = filter_settings(module, args.params, args.declination, site, _note)
    changes = {}
    if args.latitude is not None:
        if not hasattr(settings, "latitude_rad"):
            raise RazorError(f"--latitude: the {args.filter} filter has no Earth-rate compensation (the thesis "
                             "EKF has: add --filter thesis)")
        changes["latitude_rad"] = math.radians(args.latitude)
    if fit is not None and fit.check.explains:
        changes["mag_hard_iron_gauss"] = fit.offset_gauss if isinstance(fit, HardIronFit) else (0.0, 0.0, 0.0)
    if changes:
        settings = dataclasses.replace(settings, **changes)
    if settings.declination_rad is None:
        _note("no declination given: heading is magnetic (use --declination)")
    return settings


def corrected(rec: Recording, fit) -> Recording:
    """rec with a soft-iron fit that explains the field applied to its magnetometer."""
    if fit is None or isinstance(fit, HardIronFit) or not fit.check.explains:
        return rec
    return fit.corrected(rec)


def fit_dict(fit) -> dict | None:
    """--json's account of the magnetometer's fit: its figures, its check and whether it was applied."""
    if fit is None:
        return None
    return {"kind": "hard iron" if isinstance(fit, HardIronFit) else "soft iron", **dataclasses.asdict(fit),
            "applied": fit.check.explains, "verdict": fit.check.verdict()}


LOST = ("gyro_not_finite", "time_not_increasing", "gaps_bridged", "no_tilt", "tilt_only_skipped_near_vertical",
        "update_rejected", "before_initialisation")  # the counters of samples not used in full


def usage_notes(rec: Recording, est, settings, fit) -> None:
    """Notes on what the filter could not use: no magnetometer, a magnetometer whose norm varies
    (an uncorrected hard iron, or where a fit did not explain it a disturbed field), samples not
    used in full."""
    c = est.counters
    if not est.heading_measured:
        _note("no usable magnetometer: tilt only; heading is free (not observable) and drifts with "
              "the gyro")
    else:
        spread = field_norm_spread(rec, settings.mag_hard_iron_gauss)
        if spread is not None and spread > 0.1:
            _note(f"the magnetometer's norm varies by {100 * spread:.0f} %: "
                  + ("a disturbed field, which the fit did not explain" if fit is not None and not fit.check.explains
                     else "an uncorrected hard iron? (--fit-hard-iron, or [magnetometer] hard_iron_gauss in "
                          "the parameters)"))
    lost = {k: v for k, v in c.items() if k in LOST and v}
    if lost:
        _note("samples not used in full: " + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in lost.items())
              + (f" ({est.bridged_s:.2f} s bridged)" if c["gaps_bridged"] else ""))


def print_summary(args, module, rec: Recording, est, compile_s: float, mask, delay):
    """The run's summary, its gyro delay, its final attitude and, with truth, the error table; the
    errors (or None)."""
    rate = len(rec) / est.elapsed_s if est.elapsed_s > 0 else math.inf
    print(f"{args.recording}: {len(rec):,} samples, {rec.duration_s:.1f} s; {est.filter} filter in "
          f"{est.elapsed_s * 1e3:.1f} ms ({rate / 1e6:.1f} M samples/s"
          + (f"; compiled in {compile_s:.1f} s" if compile_s > 0.5 else "") + ")")
    if delay is not None:
        print(f"gyro delay {delay[0] * 1e3:.2f} ms, from {delay[1]}")
    print(f"updates: {module.updates_line(est.counters)}")
    final = est.q[np.flatnonzero(np.isfinite(est.q).all(axis=1))[-1]] if np.isfinite(est.q).any() else None
    if final is not None:
        r, p, y = np.degrees(to_euler(final))
        b = np.degrees(est.bias[-1])
        print(f"final attitude roll {r:.2f}, pitch {p:.2f}, heading {y:.2f} deg; gyro bias "
              f"{b[0]:+.4f}, {b[1]:+.4f}, {b[2]:+.4f} deg/s")
    if not rec.has_truth:
        _note("no ground truth in the recording: no error table")
        return None
    err = attitude_errors(est.q, rec.truth_q, mask)
    if mask is not None:
        _note(f"errors over the manifest's score mask ({int(mask.sum()):,} of {len(rec):,} samples)")
    print(error_table(err) + ("" if est.heading_measured else "   (heading free)"))
    if err.coverage < 0.99:
        _note(f"errors over {err.samples:,} samples with truth ({100 * err.coverage:.1f} %)")
    return err


def result_dict(args, rec: Recording, est, err, settings, compile_s: float, fit, delay) -> dict:
    """--json: the run, its errors, the settings it ran with (the gyro delay and where it came
    from) and the magnetometer's fit."""
    nis = est.nis[np.isfinite(est.nis)]
    dof = est.nis_dof[np.isfinite(est.nis)]
    return {
        "filter": args.filter, "smoothed": args.smooth, "recording": os.path.abspath(args.recording),
        "rmse_deg": err.rmse_deg() if err else None,
        "error_deg": err.error_deg() if err else None,
        "samples": len(rec), "samples_scored": err.samples if err else 0,
        "samples_left_out": rec.meta.get("screen"),
        "elapsed_s": est.elapsed_s, "compile_s": compile_s,
        "heading_measured": est.heading_measured, "counters": est.counters, "bridged_s": est.bridged_s,
        "nis": {"mean": float(nis.mean()) if nis.size else None,
                "expected": float(dof.mean()) if dof.size else None},
        "final_bias_deg_s": [float(v) for v in np.degrees(est.bias[-1])] if len(rec) else None,
        "settings": {"tunable": settings.tunables_in_units(),
                     "declination_deg": math.degrees(settings.declination_rad or 0.0),
                     "latitude_deg": None if getattr(settings, "latitude_rad", None) is None
                     else math.degrees(settings.latitude_rad),
                     "mag_hard_iron_gauss": list(settings.mag_hard_iron_gauss),
                     "gyro_delay_s": None if delay is None else delay[0],
                     "gyro_delay_from": None if delay is None else delay[1]},
        "magnetometer_fit": fit_dict(fit),
    }


def write_outputs(args, rec: Recording, est, err, settings, compile_s: float, fit, delay) -> None:
    """--estimate, --plots and --json, each said in a line."""
    if args.estimate:
        write_estimate(args.estimate, est)
        print(f"wrote the estimate to {args.estimate}")
    if args.plots:
        title = f"{os.path.basename(args.recording)}: {est.filter} filter"
        if err is not None:
            title += f", overall RMSE {err.overall:.3f} deg"
        written = plot(rec, est, args.plots, title, recording_truth_bias(args.recording, rec))
        print(f"wrote {', '.join(written)}")
    if args.json:
        write_atomic(args.json, json.dumps(json_finite(result_dict(args, rec, est, err, settings, compile_s, fit, delay)),
                                           indent=1) + "\n")
        print(f"wrote {args.json}")


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    modules_loaded()
    try:
        args.filter = filter_named(args.filter, args.params)
        module = host.ahrs.FILTERS[args.filter]
        check_args(args)
        rec = load_recording(args.recording, _warn, float32=True)
        modules_loaded()  # numba's too (its first kernel, the load's, imported it)
        mask = recording_score_mask(args.recording, rec) if rec.has_truth else None
        fit = fit_magnetometer(args, rec)
        site = recording_site(args.recording, rec)
        settings = settings_for(args, module, site, fit)
        delay = gyro_delay(settings, args.params, site) if hasattr(settings, "gyro_delay_s") else None
        rec = corrected(rec, fit)
        compile_s = module.compile_seconds("smooth" if args.smooth else "run")
        est = module.run(rec, settings, smooth=args.smooth, every=kept_every(args, rec))
    except (RazorError, OSError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    usage_notes(rec, est, settings, fit)
    err = print_summary(args, module, rec, est, compile_s, mask, delay)
    try:
        write_outputs(args, rec, est, err, settings, compile_s, fit, delay)
    except (RazorError, OSError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    return 0


def run() -> None:
    """The razor-ahrs program: ``main``, then the process ends at once, everything written (its files
    closed, its last line said): the interpreter's teardown (numba's and LLVM's modules) would take
    most of a second more. Ctrl-C: one line, 130."""
    run_to_end(PROG, main)
