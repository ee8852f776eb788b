"""The plots, read off their figures before the plotting functions close them."""

import dataclasses
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from helpers import ideal_recording, make_recording
from host.cli import ahrs
from host.cli.ahrs import SETTLE_S, plot, wrap_breaks
from host.cli.noise import plot_allan, plot_autocorr
from host.cli.tune import plot_convergence
from host.noise.analysis import analyse
from host.noise.terms import GaussMarkov
from host.tuning.doe import Screening, lenth, pareto_chart
from host.tuning.fitness import DIVERGED
from protocol import Recording


@pytest.fixture
def figures(monkeypatch):
    """The figures that the plotting functions make, kept open until the test is done."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kept = []
    monkeypatch.setattr(plt, "close", kept.append)
    yield kept
    monkeypatch.undo()
    for fig in kept:
        plt.close(fig)


def legend_apart(fig, legend) -> None:
    """The legend is drawn off every axes and clear of the figure's edges (2 px at least)."""
    renderer = fig.canvas.get_renderer()
    fig.draw_without_rendering()  # the layout's final positions
    box = legend.get_window_extent(renderer)
    for ax in fig.axes:
        for part in (ax, ax.title, ax.xaxis.label):
            if part is ax or part.get_text():
                assert not box.overlaps(part.get_window_extent(renderer)), f"the legend covers {part}"
    edge = fig.bbox
    assert (box.x0 >= edge.x0 + 2 and box.y0 >= edge.y0 + 2 and box.x1 <= edge.x1 - 2
            and box.y1 <= edge.y1 - 2), f"the legend {box} touches the figure's edge {edge}"


def settled_limits(t, curves):
    """What attitude.png's and bias.png's rule gives: the range of the curves from SETTLE_S on,
    a tenth wider each side."""
    settled = np.asarray(t) >= SETTLE_S
    lo = min(np.nanmin(np.asarray(c)[settled]) for c in curves)
    hi = max(np.nanmax(np.asarray(c)[settled]) for c in curves)
    return lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo)


@pytest.fixture(scope="module")
def stationary_tlog(tmp_path_factory):
    """A simulated 90 s stationary recording of the MPU-9250 model (a turn-on bias, a temperature
    drift), as razor-sim writes it: R.tlog and its manifest."""
    from firmware_emu.simulate import record

    path = tmp_path_factory.mktemp("stationary") / "R.tlog"
    record(str(path), "stationary", 90.0, seed=5)
    return path


def test_the_smoothed_bias_starts_where_it_settles_and_is_drawn_with_its_truth(stationary_tlog, tmp_path, figures):
    """razor-ahrs --smooth --plots on a simulated recording: the smoother's first sample is no
    prior of 0 (no vertical line at t = 0), the title claims no clipping when nothing is clipped,
    and the truth the manifest knows is drawn, the legend saying what it is."""
    assert ahrs.main([str(stationary_tlog), "--smooth", "--plots", str(tmp_path)]) == 0
    attitude, errors, bias_plot = figures
    ax = bias_plot.axes[0]
    estimates = [ln for ln in ax.get_lines() if ln.get_label().startswith("b_")]
    truths = [ln for ln in ax.get_lines() if ln.get_linestyle() == "--"]
    assert len(estimates) == len(truths) == 3
    lo, hi = ax.get_ylim()
    for line in estimates:
        y = np.asarray(line.get_ydata())
        assert abs(y[0] - y[1]) < 0.01 * (hi - lo), "a step at t = 0"
        assert lo < y.min() and y.max() < hi
    manifest = json.loads(stationary_tlog.with_suffix(".json").read_text())
    gyro = manifest["emulator"]["sensor_model"]["gyro"]
    for line, turn_on in zip(truths, gyro["bias"]):  # the turn-on bias and a drift of the temperature's
        y = np.asarray(line.get_ydata())
        assert lo < y.min() and y.max() < hi
        assert abs(np.median(y) - math.degrees(turn_on)) < 0.05
    assert "clipped" not in ax.get_title() and "gyro bias" in ax.get_ylabel() and ax.get_xlabel() == "time (s)"
    legend = bias_plot.legends[0]
    texts = [t.get_text() for t in legend.get_texts()]
    assert texts[:3] == ["b_x", "b_y", "b_z"] and "truth" in texts[3] and "turn-on bias" in texts[3]
    legend_apart(bias_plot, legend)


def test_attitude_and_bias_share_one_scale_rule_and_the_legend_covers_no_curve(stationary_tlog, tmp_path, figures):
    """razor-ahrs --plots (the forward filter): each attitude axis and the bias take the range of
    what is drawn from SETTLE_S on (as the bias does: the test above), the start-up transient
    clipped and said so in the title only when it is, and the legends sit off the axes."""
    assert ahrs.main([str(stationary_tlog), "--plots", str(tmp_path)]) == 0
    attitude, errors, bias_plot = figures
    transient = False
    for ax in attitude.axes:
        lines = ax.get_lines()
        assert [ln.get_label() for ln in lines] == ["estimate", "truth"]
        t = lines[0].get_xdata()
        expected = settled_limits(t, [ln.get_ydata() for ln in lines])
        np.testing.assert_allclose(ax.get_ylim(), expected, rtol=1e-9)
        early = np.concatenate([np.asarray(ln.get_ydata())[np.asarray(t) < SETTLE_S] for ln in lines])
        transient |= bool(((early < expected[0]) | (early > expected[1])).any())
    assert ("start-up transient is clipped" in attitude.axes[0].get_title()) == transient
    assert attitude.axes[-1].get_xlabel() == "time (s)" and attitude.axes[0].get_ylabel() == "roll (deg)"
    legend_apart(attitude, attitude.legends[0])
    legend_apart(bias_plot, bias_plot.legends[0])


def test_an_angle_breaks_where_it_wraps():
    t = np.arange(6.0)
    heading = np.array([150.0, 175.0, -175.0, -150.0, 170.0, 179.0])  # wraps up, then down
    x, y = wrap_breaks(t, heading)
    assert np.array_equal(np.flatnonzero(np.isnan(y)), [2, 5]) and np.array_equal(np.isnan(x), np.isnan(y))
    assert np.array_equal(x[~np.isnan(x)], t) and np.array_equal(y[~np.isnan(y)], heading)


def test_attitude_heading_breaks_at_wraps_and_the_bias_scale_is_the_settled_one(tmp_path, figures):
    rec = ideal_recording("heading-wrap", duration_s=3 * SETTLE_S)
    t = rec.t_s - rec.t_s[0]
    bias = np.radians(np.column_stack([0.2 + 0.01 * np.sin(t), 0.4 + 0 * t, 0.6 + 0 * t]))
    bias[t < 5] = np.radians(1.0)  # a start-up transient far off the settled estimate
    p_diag = np.full((len(rec), 6), np.radians(0.005) ** 2)
    est = SimpleNamespace(t_s=rec.t_s, q=rec.truth_q, bias=bias, p_diag=p_diag, rows=None)
    written = plot(rec, est, str(tmp_path), "R.tlog: thesis filter")
    assert [p.rsplit("/", 1)[-1] for p in written] == ["attitude.png", "errors.png", "bias.png"]
    attitude, _, bias_plot = figures
    heading = attitude.axes[2]
    for line in heading.get_lines():  # estimate and truth
        y = np.asarray(line.get_ydata())
        assert np.isnan(y).any() and np.nanmax(np.abs(np.diff(y))) < 180
    ax = bias_plot.axes[0]
    low, high = ax.get_ylim()
    assert 0.1 < low < 0.19 and 0.6 < high < 0.7  # not the transient's 1 deg/s
    assert "gyro bias" in ax.get_title() and "start-up transient is clipped" in ax.get_title()


def test_convergence_has_whole_generations_and_the_final_fitness(tmp_path, figures):
    history = [{"generation": g, "best": b, "mean": 2 * b, "worst": 4 * b}
               for g, b in ((1, 0.4), (2, 0.2), (3, 0.1688))]
    plot_convergence({"GA": SimpleNamespace(history=history)}, str(tmp_path / "c.png"), "deg")
    ax = figures[0].axes[0]
    lo, hi = ax.get_xlim()
    ticks = [x for x in ax.get_xticks() if lo <= x <= hi]
    assert ticks == [1, 2, 3]
    assert "GA: best, final 0.1688" in [t.get_text() for t in figures[0].legends[0].get_texts()]
    assert ax.get_yscale() == "log" and ax.get_xlabel() == "generation"
    legend_apart(figures[0], figures[0].legends[0])


def test_a_fitness_relative_to_the_nominal_point_reads_on_a_plain_axis(tmp_path, figures):
    """Several recordings' fitness is a log ratio to the nominal point's, negative when better: a
    plain axis over all but a diverged set, with 0 (the nominal point) marked, not a symmetric-log
    one whose ticks run 10^1, 0, -10^0."""
    history = [{"generation": g, "best": b, "mean": m, "worst": w}
               for g, b, m, w in ((1, -0.05, 1.2, 9.0), (2, -0.21, 0.4, DIVERGED), (3, -0.34, -0.1, 2.5))]
    plot_convergence({"GA": SimpleNamespace(history=history)}, str(tmp_path / "c.png"), "vs nominal, ln ratio")
    fig = figures[0]
    ax = fig.axes[0]
    assert ax.get_yscale() == "linear"
    lo, hi = ax.get_ylim()
    assert lo < -0.34 and 9.0 < hi < 10  # every value but the diverged one
    zero = [ln for ln in ax.get_lines() if np.allclose(ln.get_ydata(), 0.0)]
    assert len(zero) == 1 and "nominal" in zero[0].get_label()
    assert "lower is better" in ax.get_ylabel() and "ln ratio" in ax.get_ylabel()
    legend_apart(fig, fig.legends[0])


def test_the_lenth_margin_is_on_the_left_axis_apart_from_the_100_percent_line(tmp_path, figures):
    effects = np.array([0.23, 0.23, -0.21, -0.2, -0.18, -0.08, 0.035, -0.012, -0.005])
    pse, margin = lenth(effects)
    s = Screening("fractional", 2.0, tuple(f"p{i}" for i in range(9)), np.ones((32, 9)), np.ones((32, 9)),
                  np.zeros(32), effects, pse, margin, np.abs(effects) > margin)
    pareto_chart(s, str(tmp_path / "p.png"))
    left, right = figures[0].axes
    line = next(ln for ln in left.get_lines() if "Lenth margin" in ln.get_label())
    assert np.allclose(line.get_ydata(), margin) and f"{margin:.3g}" in line.get_label()
    # where the margin sits on the right axis's scale: well below its 100 %
    share = np.interp(margin, left.get_ylim(), right.get_ylim())
    assert share < 90
    legend = [t.get_text() for t in figures[0].legends[0].get_texts()]
    assert len(legend) == 4 and "right axis" in legend[3]


def test_pareto_says_both_colours_and_keeps_the_sign_counts_off_the_bars_and_line(tmp_path, figures):
    """With several recordings each effect's k/n is in its name on the axis, where neither the bars
    nor the cumulative line can run through it; the legend explains the red and the blue and covers
    neither."""
    effects = np.array([0.23, -0.21, 0.035, -0.012, -0.005])
    pse, margin = lenth(effects)
    per_recording = np.array([effects, effects * [1, 1, -1, 1, 1], effects * [1, -1, 1, 1, -1]])
    s = Screening("fractional", 2.0, tuple(f"p{i}" for i in range(5)), np.ones((8, 5)), np.ones((8, 5)),
                  np.zeros(8), effects, pse, margin, np.abs(effects) > margin, per_recording)
    pareto_chart(s, str(tmp_path / "p.png"))
    fig = figures[0]
    left, right = fig.axes
    ticks = [t.get_text() for t in left.get_xticklabels()]
    assert ticks == ["p0 (3/3)", "p1 (2/3)", "p2 (2/3)", "p3 (3/3)", "p4 (2/3)"]
    assert [t for t in left.texts if "/" in t.get_text()] == []  # no count over a bar, under the line
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "error grows with the parameter" in legend and "error falls as the parameter grows" in legend
    colours = {tuple(p.get_facecolor()) for p in left.patches}
    assert len(colours) == 2
    assert "|main effect|" in left.get_ylabel() and "(%)" in right.get_ylabel() and right.get_ylim() == (0, 105)
    legend_apart(fig, fig.legends[0])


def test_autocorrelation_curves_end_at_one_lag_and_say_what_they_are(tmp_path, figures):
    rec = make_recording(n=7_000)
    report = analyse(rec)
    fits = {"x": GaussMarkov(0.01, 4.0, 0.1, 0.1, 0.1, "allan-fit"),
            "y": GaussMarkov(0.01, 10.0, 0.1, 0.1, 0.1, "allan-fit"), "z": None}
    report = dataclasses.replace(report, axes=tuple(dataclasses.replace(a, gm=fits[a.axis]) if a.sensor == "gyro"
                                                    else a for a in report.axes))
    plot_autocorr(report, rec.gyro[slice(*report.used)], str(tmp_path / "autocorr.png"))
    fig = figures[0]
    raw, means = fig.axes[:2]
    assert "gyro" in fig.get_suptitle() and all(ax.get_ylabel() for ax in (raw, means))
    assert any(ln.get_label().startswith("1/e") and np.allclose(ln.get_ydata(), 1 / math.e) for ln in raw.get_lines())
    ends = {ln.get_label(): ln.get_xdata()[-1] for ln in means.get_lines()}
    assert len(ends) == 5 and set(ends.values()) == {50.0}  # 5 T of the slowest fit, for all three axes
    assert any(label.startswith("z: 1 s means") and "no Gauss-Markov term" in label for label in ends)
    assert "not one Gauss-Markov process" in means.get_legend().get_title().get_text()
    for ax in (raw, means):
        legend_apart(fig, ax.get_legend())


def test_allan_fits_are_drawn_over_the_data_and_the_legend_off_it(stationary_tlog, tmp_path, figures):
    """allan_gyro.png of a simulated recording: every fitted line and read-off point above every
    axis's data and band, opaque; log-log axes with their labels; the legend off the curves."""
    rec = Recording.from_tlog(str(stationary_tlog))
    plot_allan(analyse(rec), "gyro", str(tmp_path / "allan_gyro.png"))
    fig = figures[0]
    ax = fig.axes[0]
    data = [ln for ln in ax.get_lines() if ln.get_label() in ("x", "y", "z")]
    fits = [ln for ln in ax.get_lines() if ln not in data]
    assert len(data) == 3 and fits
    below = max(a.get_zorder() for a in data + list(ax.collections))
    for line in fits:
        assert line.get_zorder() > below and line.get_alpha() in (None, 1.0)
    assert ax.get_xscale() == ax.get_yscale() == "log"
    assert ax.get_xlabel() == "cluster time τ (s)" and ax.get_ylabel() == "Allan deviation (deg/s)"
    legend_apart(fig, fig.legends[0])


def test_autocorrelation_without_a_fit_does_not_speak_of_one(stationary_tlog, tmp_path, figures):
    """autocorr.png of a short simulated recording (no Gauss-Markov term it can support): no fit
    drawn, so no legend that tells where data and fit part; both legends clear of the edges."""
    rec = Recording.from_tlog(str(stationary_tlog))
    report = analyse(rec)
    assert not any(a.gm for a in report.axes if a.sensor == "gyro")
    plot_autocorr(report, rec.gyro[slice(*report.used)], str(tmp_path / "autocorr.png"))
    fig = figures[0]
    raw, means = fig.axes[:2]
    assert not any("fit" in ln.get_label() for ln in means.get_lines())
    assert means.get_legend().get_title().get_text() == ""
    assert "no axis has a Gauss-Markov term" in means.get_title()
    for ax in (raw, means):
        assert ax.get_xlabel() == "lag (s)" and ax.get_ylabel() == "normalised autocorrelation"
        legend_apart(fig, ax.get_legend())
