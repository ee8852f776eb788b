"""razor-noise: Allan deviation and Gauss-Markov analysis of a stationary recording.

    razor-noise REC.tlog --out DIR [--gm-method allan-fit|autocorr]

Writes DIR/noise.json (per sensor and axis), DIR/nominal.toml (the EKF's nominal design point that
razor-ahrs and razor-tune read), DIR/allan_gyro.png, DIR/allan_accel.png (log-log curves with their
confidence bands, fitted lines and read-off points), DIR/autocorr.png (the Gauss-Markov fits), and
prints a summary table. A Gauss-Markov term the record cannot support (one at least ten times its
time constant, among other things: ``host.noise.terms.gm_left_out``) is left out of the table,
noise.json (null) and nominal.toml (the filters' defaults apply), with a note saying what it needs.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
from functools import partial

import numpy as np

from host.ahrs.site import load_recording
from host.cli.helptext import doc_parser
from host.noise.analysis import DEG, NoiseReport, analyse, nominal_point, report_dict
from host.noise.terms import autocorrelation, gm_avar
from protocol import RazorError
from protocol.manifest import write_atomic
from protocol.files import save_figure
from protocol.outputs import check_folder, inputs_of
from protocol.recording import return_freed_arrays
from protocol.programs import beside, modules_loaded, note, run_to_end, warning

PROG = "razor-noise"
OUTPUTS = ("noise.json", "nominal.toml", "allan_gyro.png", "allan_accel.png", "autocorr.png")  # into --out
FIT_ZORDER = 3  # the plots' fitted lines and read-off points, over the data (lines at matplotlib's 2)
# The figures' margins, fixed (figure fractions): room for the labels, titles and legends outside
# the axes (the Allan figure's legend right of its axes, the autocorrelation's below each)
ALLAN_MARGINS = dict(left=0.075, right=0.745, bottom=0.09, top=0.955)
AUTOCORR_MARGINS = dict(left=0.05, right=0.99, bottom=0.25, top=0.87, wspace=0.14)
# The axes' titles, at the top of their axes: given the height, matplotlib does not lay out every
# tick label again at each draw to see whether something above the axes pushes a title up (nothing
# is there in these figures: the same pixels, a tenth of each figure's time)
TITLE = dict(fontsize=9, y=1.0)


def nominal_toml(nominal: dict, source: str) -> str:
    """The nominal design point as TOML (parameters by name, units in the names); without its
    gyro bias Gauss-Markov terms when the record does not support them (the filters' defaults)."""
    def vec(v):
        return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"

    r = nominal["r_deg"]
    values = {**{f"r_{k}_deg": v for k, v in r.items()},
              **{f"{k}[{i}]": x for k in ("gm_tau_s", "gm_sigma_deg_s", "gyro_white_deg_s_rt_hz")
                 for i, x in enumerate(nominal.get(k, ()))}}
    bad = [k for k, v in values.items() if not math.isfinite(v)]
    if bad:  # (a settings file must never hold one: every filter would refuse it, far from the cause)
        raise RazorError(f"the recording gives no finite {', '.join(bad)}: nominal.toml not written")
    if "gm_tau_s" in nominal:
        bias = f"first-order Gauss-Markov per axis (x, y, z), by {nominal['gm_method']}"
        section = ("[gyro_bias]\n"
                   f"gm_tau_s = {vec(nominal['gm_tau_s'])}\n"
                   f"gm_sigma_deg_s = {vec(nominal['gm_sigma_deg_s'])}\n\n")
    else:
        bias = "no Gauss-Markov term (the record does not support one: see razor-noise's notes), the filter's defaults"
        section = ""
    return (f"# EKF nominal design point from razor-noise, source: {source}\n"
            f"# gyro bias: {bias}; R: angle standard deviations\n"
            f"{section}"
            "[measurement]\n"
            f"r_roll_deg = {r['roll']:.6g}\n"
            f"r_pitch_deg = {r['pitch']:.6g}\n"
            f"r_heading_deg = {r['heading']:.6g}\n\n"
            "[sensor]\n"
            f"gyro_white_deg_s_rt_hz = {vec(nominal['gyro_white_deg_s_rt_hz'])}\n")


def pyplot():
    """matplotlib's pyplot, drawing with the Agg backend (imported only by the plots)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


SUPERSCRIPT = str.maketrans("0123456789-", "⁰¹²³⁴⁵⁶⁷⁸⁹⁻")


def power_of_ten_labels(axis) -> None:
    """axis's log-scale tick labels (10⁻³, 2×10⁻³: matplotlib's own choice of label) written in
    Unicode superscripts rather than mathtext: the same look, without mathtext's parser and layout
    for every label (a third of the two Allan figures' time)."""
    from matplotlib.ticker import LogFormatterSciNotation

    class PowerOfTen(LogFormatterSciNotation):
        def __call__(self, x, pos=None):
            label = super().__call__(x, pos)
            if not label.startswith("$"):
                return label
            label = label.strip("$").replace(r"\mathdefault", "").replace(r"\times", "×")
            label = re.sub(r"\^\{([^}]*)\}", lambda m: m.group(1).translate(SUPERSCRIPT), label)
            return label.replace("{", "").replace("}", "")

    axis.set_major_formatter(PowerOfTen())
    axis.set_minor_formatter(PowerOfTen(labelOnlyBase=False))  # (matplotlib's log scale's own minor labels)


def plot_allan(report: NoiseReport, sensor: str, path: str) -> None:
    plt = pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    scale, unit = (DEG, "deg/s") if sensor == "gyro" else (1.0, "m/s²")
    confidence = 100 * report.axes[0].allan.confidence
    key = {"band": Patch(color="k", alpha=0.2, label=f"{confidence:.0f} % confidence band"),
           "white": Line2D([], [], color="k", ls="--", lw=1.2, marker="o", label="white noise (● read at τ = 1 s)"),
           "floor": Line2D([], [], color="k", ls="", marker="s", label="bias-instability floor"),
           "rrw": Line2D([], [], color="k", ls=":", lw=1.2, marker="^", label="rate random walk (▲ read at τ = 3 s)"),
           "gm": Line2D([], [], color="k", lw=1.2, label="white + Gauss-Markov fit")}
    shown = {"band"}
    fig, ax = plt.subplots(figsize=(10, 5.5))
    fig.subplots_adjust(**ALLAN_MARGINS)  # fixed: matplotlib's constrained layout was half the figure's time
    fit = {"lw": 1.2, "zorder": FIT_ZORDER}  # the fitted terms over every axis's data and band
    for a, color in zip([a for a in report.axes if a.sensor == sensor], ("C0", "C1", "C2")):
        al, t = a.allan, a.terms
        ax.loglog(al.taus_s, al.adev * scale, color=color, lw=1.0, alpha=0.6, label=f"{a.axis}")
        ax.fill_between(al.taus_s, al.ci_low * scale, al.ci_high * scale, color=color, alpha=0.15, lw=0)
        if t.white:
            ax.loglog(al.taus_s, t.white.at(al.taus_s) * scale, "--", color=color, **fit)
            ax.plot([1.0], [t.white.value * scale], "o", color=color, zorder=FIT_ZORDER)
            shown.add("white")
        if t.bias_instability:
            ax.plot([t.bias_instability_tau_s], [t.bias_instability * 0.664 * scale], "s", color=color,
                    zorder=FIT_ZORDER)
            shown.add("floor")
        if t.rate_random_walk:
            ax.loglog(al.taus_s, t.rate_random_walk.at(al.taus_s) * scale, ":", color=color, **fit)
            ax.plot([3.0], [t.rate_random_walk.value * scale], "^", color=color, zorder=FIT_ZORDER)
            shown.add("rrw")
        if a.gm:
            model = np.sqrt(a.gm.white ** 2 / al.taus_s + gm_avar(al.taus_s, a.gm.sigma, a.gm.tau_s))
            ax.loglog(al.taus_s, model * scale, "-", color=color, **fit)
            shown.add("gm")
    for axis in (ax.xaxis, ax.yaxis):  # (after loglog: setting the scale resets an axis's formatters)
        power_of_ten_labels(axis)
    ax.set_xlabel("cluster time τ (s)")
    ax.set_ylabel(f"Allan deviation ({unit})")
    ax.set_title(f"{sensor}: Allan deviation of each axis, with its noise terms", **TITLE)
    ax.grid(True, which="both", alpha=0.3)
    axis_lines, _ = ax.get_legend_handles_labels()
    fig.legend(handles=axis_lines + [h for name, h in key.items() if name in shown], fontsize=8,
               loc="upper left", bbox_to_anchor=(ALLAN_MARGINS["right"] + 0.005, 0.99))
    save_figure(fig, path)
    plt.close(fig)


def plot_autocorr(report: NoiseReport, gyro: np.ndarray, path: str) -> None:
    """autocorr.png from the analysed stretch's gyro (report.used's samples, (N, 3) rad/s)."""
    plt = pyplot()

    gyro_axes = [a for a in report.axes if a.sensor == "gyro"]
    decimate = max(1, int(round(report.rate_hz)))  # one-second means: the white noise averages out
    n = gyro.shape[0] // decimate
    slowest = max((a.gm.tau_s for a in gyro_axes if a.gm), default=None)
    # every axis to one lag: five time constants of the slowest fit, or a tenth of the record without one
    lags = min(n - 1, int(5 * slowest) if slowest else n // 10)
    fig, axes = plt.subplots(1, 2, figsize=(13, 6.5))
    fig.subplots_adjust(**AUTOCORR_MARGINS)
    for i, (a, color) in enumerate(zip(gyro_axes, ("C0", "C1", "C2"))):
        samples = gyro[:, i].astype(np.float64)  # (a long log's samples are float32)
        raw = autocorrelation(samples, 200)
        axes[0].plot(np.arange(raw.size) / report.rate_hz, raw, color=color, label=a.axis)
        if lags > 2:
            means = samples[: n * decimate].reshape(n, decimate).mean(axis=1)
            t = np.arange(1, lags + 1) * decimate / report.rate_hz  # from lag 1: lag 0 is 1 by definition
            temp = "" if a.temp_corr is None else f", r = {a.temp_corr:+.2f} with temperature"
            fit = "" if a.gm else " (no Gauss-Markov term)"
            axes[1].plot(t, autocorrelation(means, lags)[1:], color=color, lw=0.8, alpha=0.7,
                         label=f"{a.axis}: 1 s means{temp}{fit}")
            if a.gm:
                white_var = (a.gm.white or 0.0) ** 2 / (decimate / report.rate_hz)
                share = a.gm.sigma ** 2 / (a.gm.sigma ** 2 + white_var)
                axes[1].plot(t, share * np.exp(-t / a.gm.tau_s), "--", color=color, lw=1.5, zorder=FIT_ZORDER,
                             label=f"{a.axis}: white + Gauss-Markov fit, T = {a.gm.tau_s:.0f} s")
    axes[0].axhline(1 / math.e, color="k", lw=0.8, ls="-.", label="1/e: the thesis's read-off of T")
    axes[0].set_title(f"raw {report.rate_hz:g} Hz samples: white noise takes it to 0 in one sample\n"
                      "(the thesis's 1/e method reads T = one sample)", **TITLE)
    if lags > 2:
        if slowest:
            axes[1].set_title("1 s means (the white noise averaged out) and the Allan curve's fit (--), from a lag\n"
                              f"of 1 s to one end for all axes: five time constants of the slowest fit (T = "
                              f"{slowest:.0f} s)", **TITLE)
        else:
            axes[1].set_title("1 s means (the white noise averaged out), from a lag of 1 s to a tenth of the\n"
                              "record: no axis has a Gauss-Markov term to fit", **TITLE)
        parting = ("where data and fit part, the bias is not one Gauss-Markov process: it drifts with\n"
                   "the temperature (r), or it wanders more slowly than the record can resolve") if slowest else None
        axes[1].legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, title_fontsize=8,
                       title=parting)
    else:
        axes[1].set_title("1 s means (the white noise averaged out)", **TITLE)
        axes[1].text(0.5, 0.5, "too short for the 1 s means' autocorrelation", ha="center",
                     transform=axes[1].transAxes, fontsize=9)
    fig.suptitle(f"gyro: autocorrelation of each axis's rate, {report.duration_s / 3600:.2f} h", fontsize=10)
    for ax in axes:
        ax.set_xlabel("lag (s)")
        ax.set_ylabel("normalised autocorrelation")
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2)
    save_figure(fig, path)
    plt.close(fig)


def summary(report: NoiseReport) -> str:
    rows = [f"{'axis':8s} {'white':>12s} {'bias inst.':>12s} {'at tau':>8s} {'RRW':>12s} "
            f"{'GM tau':>9s} {'GM sigma':>11s}"]
    for a in report.axes:
        t = a.terms
        if a.sensor == "gyro":
            white = f"{t.white.value * DEG * 60:.4f} °/√h" if t.white else "-"
            bi = f"{t.bias_instability * DEG * 3600:.2f} °/h" if t.bias_instability else "not resolved"
            rrw = f"{t.rate_random_walk.value * DEG * 3600 * 60:.2f} °/h/√h" if t.rate_random_walk else "not resolved"
            sigma = f"{a.gm.sigma * DEG:.3g} °/s" if a.gm else "-"
        else:
            white = f"{t.white.value * 60:.4f} m/s/√h" if t.white else "-"
            bi = f"{t.bias_instability * 1e3:.3f} mm/s²" if t.bias_instability else "not resolved"
            rrw = f"{t.rate_random_walk.value * 1e3:.3f} mm/s²√s" if t.rate_random_walk else "not resolved"
            sigma = f"{a.gm.sigma * 1e3:.3g} mm/s²" if a.gm else "-"
        tau = f"{t.bias_instability_tau_s:.0f} s" if t.bias_instability_tau_s else "-"
        gm_tau = f"{a.gm.tau_s:.4g} s" if a.gm else "-"
        rows.append(f"{a.sensor + ' ' + a.axis:8s} {white:>12s} {bi:>12s} {tau:>8s} {rrw:>12s} "
                    f"{gm_tau:>9s} {sigma:>11s}")
    return "\n".join(rows)


def parser() -> argparse.ArgumentParser:
    ap = doc_parser(PROG, __doc__)
    ap.add_argument("recording", metavar="REC.tlog", help="a stationary recording, hours long for the bias terms")
    ap.add_argument("--out", required=True, metavar="DIR",
                    help="the folder for noise.json, nominal.toml and the plots")
    ap.add_argument("--gm-method", choices=("allan-fit", "autocorr"), default="allan-fit",
                    help="Gauss-Markov model for nominal.toml: a white + GM fit to the Allan curve "
                         "(default), or the thesis's 1/e point of the raw autocorrelation")
    return ap

_warn = partial(warning, PROG)


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    modules_loaded()
    try:
        check_folder(args.out, OUTPUTS, inputs_of(args.recording))
        return_freed_arrays()  # a few large arrays: their memory back as each goes
        rec = load_recording(args.recording, _warn, float32=True)
        rec.host_usec = None  # the analysis reads no host time: its memory back
        report = analyse(rec)
        gyro = rec.gyro[slice(*report.used)]  # what the plots read (a view): the recording's other arrays let go
        del rec
        os.makedirs(args.out, exist_ok=True)
        result = report_dict(report, os.path.abspath(args.recording))
        write_atomic(os.path.join(args.out, "noise.json"), json.dumps(result, indent=1) + "\n")
        nominal = nominal_point(report, args.gm_method)
        write_atomic(os.path.join(args.out, "nominal.toml"), nominal_toml(nominal, os.path.abspath(args.recording)))
        pyplot()
        modules_loaded()  # numba's (imported by the load's first kernel) and matplotlib's too
        sensors = [sensor for sensor in ("gyro", "accel") if any(a.sensor == sensor for a in report.axes)]
        # the Allan figures on the other core (matplotlib alone), the autocorrelation's here (its sums
        # on numba's and scipy's threads, which a forked copy would not have)
        allan = beside(lambda: [plot_allan(report, sensor, os.path.join(args.out, f"allan_{sensor}.png"))
                                for sensor in sensors])
        try:
            plot_autocorr(report, gyro, os.path.join(args.out, "autocorr.png"))
        finally:
            allan()
    except (RazorError, OSError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    for text in report.notes:
        note(PROG, text)
    if "gm_tau_s" not in nominal:
        note(PROG, "nominal.toml has no gyro bias Gauss-Markov term: razor-ahrs and razor-tune use the "
             "filter's defaults for it")
    print(f"{args.recording}: {report.duration_s / 3600:.2f} h at {report.rate_hz:g} Hz, temperature "
          f"{report.temperature['min_degc']:.1f} to {report.temperature['max_degc']:.1f} °C")
    print(summary(report))
    print(f"wrote {os.path.join(args.out, 'noise.json')}, nominal.toml and plots")
    return 0


def run() -> None:
    """The razor-noise program: ``main``, then the process ends at once, everything written (its files
    closed, its last line said): the interpreter's teardown (numba's and LLVM's modules) would take
    most of a second more. Ctrl-C: one line, 130."""
    run_to_end(PROG, main)
