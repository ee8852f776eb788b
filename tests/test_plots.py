"""The plots, read off their figures before the plotting functions close them."""

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest

from helpers import ideal_recording, make_recording
from host.cli.ahrs import BIAS_SETTLE_S, plot, wrap_breaks
from host.cli.noise import plot_autocorr
from host.cli.tune import plot_convergence
from host.noise.analysis import analyse
from host.noise.terms import GaussMarkov
from host.tuning.doe import Screening, lenth, pareto_chart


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


def test_an_angle_breaks_where_it_wraps():
    t = np.arange(6.0)
    heading = np.array([150.0, 175.0, -175.0, -150.0, 170.0, 179.0])  # wraps up, then down
    x, y = wrap_breaks(t, heading)
    assert np.array_equal(np.flatnonzero(np.isnan(y)), [2, 5]) and np.array_equal(np.isnan(x), np.isnan(y))
    assert np.array_equal(x[~np.isnan(x)], t) and np.array_equal(y[~np.isnan(y)], heading)


def test_attitude_heading_breaks_at_wraps_and_the_bias_scale_is_the_settled_one(tmp_path, figures):
    rec = ideal_recording("heading-wrap", duration_s=3 * BIAS_SETTLE_S)
    t = rec.t_s - rec.t_s[0]
    bias = np.radians(np.column_stack([0.2 + 0.01 * np.sin(t), 0.4 + 0 * t, 0.6 + 0 * t]))
    bias[t < 5] = np.radians(1.0)  # a start-up transient far off the settled estimate
    p_diag = np.full((len(rec), 6), np.radians(0.005) ** 2)
    est = SimpleNamespace(t_s=rec.t_s, q=rec.truth_q, bias=bias, p_diag=p_diag)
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
    assert "GA: best, final 0.1688" in [t.get_text() for t in ax.get_legend().get_texts()]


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
    legend = [t.get_text() for t in left.get_legend().get_texts()]
    assert len(legend) == 2 and "right axis" in legend[1]


def test_autocorrelation_curves_end_at_one_lag_and_say_what_they_are(tmp_path, figures):
    rec = make_recording(n=7_000)
    report = analyse(rec)
    fits = {"x": GaussMarkov(0.01, 4.0, 0.1, 0.1, 0.1, "allan-fit"),
            "y": GaussMarkov(0.01, 10.0, 0.1, 0.1, 0.1, "allan-fit"), "z": None}
    report = dataclasses.replace(report, axes=tuple(dataclasses.replace(a, gm=fits[a.axis]) if a.sensor == "gyro"
                                                    else a for a in report.axes))
    plot_autocorr(report, rec, str(tmp_path / "autocorr.png"))
    fig = figures[0]
    raw, means = fig.axes[:2]
    assert "gyro" in fig.get_suptitle() and all(ax.get_ylabel() for ax in (raw, means))
    assert any(ln.get_label().startswith("1/e") and np.allclose(ln.get_ydata(), 1 / math.e) for ln in raw.get_lines())
    ends = {ln.get_label(): ln.get_xdata()[-1] for ln in means.get_lines()}
    assert len(ends) == 5 and set(ends.values()) == {50.0}  # 5 T of the slowest fit, for all three axes
    assert any(label.startswith("z: 1 s means") and "no Gauss-Markov term" in label for label in ends)
    assert "not one Gauss-Markov process" in means.get_legend().get_title().get_text()
