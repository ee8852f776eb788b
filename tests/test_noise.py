"""Noise analysis against oracles: NIST SP 1065's published NBS14 deviations, allantools (an
independent implementation), and simulated records with known noise parameters."""

import math
import subprocess
import tomllib

import numpy as np
import pytest

from firmware_emu.motion import SCENARIOS
from firmware_emu.sensor_model import MagErrors, SensorConfig, SensorModel, SensorSimulator, Thermal, TriadErrors
from helpers import script
from host.noise import allan_deviation
from host.noise.allan import edf_simple
from host.noise.analysis import analyse
from host.noise.terms import (AUTOCORR_BLOCK, BI_FACTOR, GaussMarkov, NoiseTerms, autocorrelation, first_minimum,
                              gm_avar, gm_left_out, noise_terms)
from protocol import RazorError, Recording, RecordingError

allantools = pytest.importorskip("allantools", reason="the comparison extra: pip install -e '.[test]'")
DEG = math.pi / 180


def nbs14_1000():
    """NIST SP 1065 section 12.3 (p. 107): the 1000-point NBS14 test set, a Lehmer generator."""
    n = [1234567890]
    for _ in range(999):
        n.append((16807 * n[-1]) % 2147483647)
    assert n[1:4] == [395529916, 1209410747, 633705974]  # as printed in SP 1065
    return np.array(n) / 2147483647.0


def test_nbs14_published_overlapping_adev():
    # SP 1065 table (p. 108): overlapping Allan deviation of the 1000-point set at tau 1, 10, 100
    result = allan_deviation(nbs14_1000(), 1.0, taus_s=[1, 10, 100])
    np.testing.assert_allclose(result.adev, [2.922319e-01, 9.159953e-02, 3.241343e-02], rtol=1e-5)


def test_equals_allantools_on_mixed_noise():
    rng = np.random.default_rng(4)
    n = 200_000
    white = rng.normal(0, 1e-3, n)
    walk = np.cumsum(rng.normal(0, 2e-6, n))
    data = white + walk + 1e-3  # an offset changes nothing
    ours = allan_deviation(data, 100.0)
    taus, theirs, _, _ = allantools.oadev(data, rate=100.0, data_type="freq", taus=ours.taus_s)
    np.testing.assert_allclose(taus, ours.taus_s)
    np.testing.assert_allclose(ours.adev, theirs, rtol=1e-12)


@pytest.mark.parametrize("alpha", [2, 1, 0, -1, -2])
def test_edf_equals_allantools(alpha):
    for m in (1, 2, 10, 100):
        if (alpha, m) == (-1, 1):
            continue  # see below
        assert edf_simple(10_001, m, alpha) == pytest.approx(allantools.edf_simple(10_001, m, alpha), rel=1e-9)


def test_edf_flicker_fm_at_m_1():
    """SP 1065 table 5 gives 2 (N - 2)^2 / (2.3 N - 4.9) for flicker FM at m = 1; allantools 2024.6
    drops the square and returns under one degree of freedom for N = 10,001, less than at m = 2,
    which cannot be: averaging more clusters never adds degrees of freedom."""
    n = 10_001
    assert edf_simple(n, 1, -1) == pytest.approx(2 * (n - 2) ** 2 / (2.3 * n - 4.9))
    assert edf_simple(n, 1, -1) > edf_simple(n, 2, -1) > edf_simple(n, 10, -1)
    assert allantools.edf_simple(n, 1, -1) < 1 < allantools.edf_simple(n, 2, -1)


def test_confidence_intervals_bracket_and_widen():
    rng = np.random.default_rng(1)
    result = allan_deviation(rng.normal(size=100_000), 100.0)
    assert (result.ci_low < result.adev).all() and (result.adev < result.ci_high).all()
    width = result.ci_high / result.ci_low
    assert width[-1] > 1.2 * width[0]  # few clusters at long tau: a wider interval
    # the interval holds the truth (white noise: sigma / sqrt(tau fs)) about 68 % of the time
    truth = 1.0 / np.sqrt(result.taus_s * 100.0)
    inside = ((result.ci_low <= truth) & (truth <= result.ci_high)).mean()
    assert 0.4 < inside <= 1.0


def _record(gyro, n, rate=100.0, seed=1, cfg=None, accel=None):
    model = SensorModel(gyro=gyro, accel=accel or TriadErrors(white_density=300e-6 * 9.80665),
                        mag=MagErrors(noise_gauss=0.002),
                        thermal=Thermal(warmup_degc=0, swing_degc=0, noise_degc=0.02))
    cfg = cfg or SensorConfig(odr_hz=rate, gyro_dlpf_hz=41)
    sim = SensorSimulator(SCENARIOS["stationary"], model, seed)
    times = np.arange(1, n + 1, dtype=np.int64) * cfg.period_usec
    blocks = [sim.sample(times[i:i + 200_000], cfg) for i in range(0, n, 200_000)]
    return Recording(**{k: np.concatenate([getattr(b, k) for b in blocks])
                        for k in ("time_usec", "gyro", "accel", "mag", "temperature", "fields_updated")})


def test_white_noise_density_within_3_percent():
    density = 0.01 * DEG
    rec = _record(TriadErrors(white_density=density), 360_000)  # 1 h, datasheet density, DLPF on
    report = analyse(rec)
    for axis in "xyz":
        white = report.axis("gyro", axis).terms.white
        assert white.value == pytest.approx(density, rel=0.03)
    accel = report.axis("accel", "x").terms.white.value
    assert accel == pytest.approx(300e-6 * 9.80665, rel=0.03)


def test_bias_instability_and_gauss_markov_of_a_known_process():
    white, sigma, tau = 0.01 * DEG, 0.01 * DEG, 100.0
    rec = _record(TriadErrors(white_density=white, gm_sigma=sigma, gm_tau_s=tau), 1_440_000, seed=7)  # 4 h
    report = analyse(rec)
    taus = np.logspace(0, 3.5, 400)
    model = np.sqrt(white ** 2 / taus + gm_avar(taus, sigma, tau))
    model_min = model[first_minimum(model)]  # the floor before the Gauss-Markov bump
    for axis in "xyz":
        a = report.axis("gyro", axis)
        assert a.terms.bias_instability == pytest.approx(model_min / BI_FACTOR, rel=0.20)
        assert a.gm.tau_s == pytest.approx(tau, rel=0.25)
        assert a.gm.sigma == pytest.approx(sigma, rel=0.25)
        assert a.gm.tau_rel_unc is not None and a.gm.tau_rel_unc < 0.5
        # the thesis's 1/e point of the raw autocorrelation reads one sample and the white noise
        assert a.gm_thesis.tau_s == pytest.approx(0.01)
        assert a.gm_thesis.sigma > 5 * sigma


def test_rate_random_walk_is_read_at_3_s_when_resolved():
    rng = np.random.default_rng(3)
    k = 1e-5  # rad/s/sqrt(s)
    n = 720_000
    data = rng.normal(0, 1e-4, n) + np.cumsum(rng.normal(0, k * math.sqrt(0.01), n))
    terms = noise_terms(allan_deviation(data, 100.0))
    assert terms.rate_random_walk is not None
    # a +1/2 line of an RRW K has the value K sqrt(tau / 3) (IEEE 952): K at tau = 3 s
    assert terms.rate_random_walk.value == pytest.approx(k, rel=0.3)


def test_short_record_says_which_terms_are_not_resolved():
    rec = _record(TriadErrors(white_density=0.01 * DEG, gm_sigma=0.005 * DEG, gm_tau_s=500), 6_000)
    report = analyse(rec)
    notes = " ".join(report.notes)
    assert "rate random walk: not resolved" in notes
    assert report.axis("gyro", "x").terms.rate_random_walk is None


def test_motion_gaps_nan_and_missing_sensors_are_reported():
    rec = _record(TriadErrors(white_density=0.01 * DEG), 100_000)
    rec.gyro[40_000:40_500, 2] += 0.5  # someone turned it
    rec.gyro[70_000, 0] = np.nan
    keep = np.ones(len(rec), bool)
    keep[90_000:90_010] = False  # a gap
    rec = rec[keep]
    rec.accel[:] = 0.0
    rec.fields_updated &= ~np.uint16(0x0007)
    report = analyse(rec)
    notes = " ".join(report.notes)
    assert "not stationary: motion at" in notes and report.motion_s
    assert "longest clean stretch" in notes and "analysed the longest still stretch" in notes
    lo, hi = report.used  # the still part of the clean stretch (0 to 70,000) before the turn
    assert lo == 0 and 39_000 <= hi <= 40_000
    assert "no accelerometer data" in notes
    assert {a.sensor for a in report.axes} == {"gyro"}


@pytest.mark.parametrize("n, max_lag", [(1000, 10), (1000, 999), (1025, 512), (2, 1),
                                        # in blocks (few lags, a long record): a last block cut short,
                                        # whole blocks, the longest lag blocks take
                                        (100_003, 200), (5 * (AUTOCORR_BLOCK - 100), 100),
                                        (3 * AUTOCORR_BLOCK, AUTOCORR_BLOCK // 4 - 1)])
def test_autocorrelation_is_the_direct_sum_at_every_lag(n, max_lag):
    x = np.random.default_rng(n).normal(size=n).cumsum()
    centred = x - x.mean()
    direct = np.array([centred[: n - k] @ centred[k:] for k in range(max_lag + 1)])
    np.testing.assert_allclose(autocorrelation(x, max_lag), direct / direct[0], rtol=0, atol=1e-12)


@pytest.mark.slow
def test_razor_noise_writes_results_plots_and_nominal_point(tmp_path):
    sim = tmp_path / "still.tlog"
    subprocess.run(script("razor-sim") + ["--scenario", "stationary", "--seconds", "1800", "--out", str(sim)],
                   check=True, capture_output=True)
    out = tmp_path / "noise"
    run = subprocess.run(script("razor-noise") + [str(sim), "--out", f"{out}/"], capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "gyro x" in run.stdout and "°/√h" in run.stdout
    assert f"wrote {out / 'noise.json'}, " in run.stdout  # one slash, whatever --out ends with
    import json
    result = json.loads((out / "noise.json").read_text())
    gyro = result["gyro"]["x"]
    for key in ("arw_deg_rt_h", "white_noise_rad_s_rt_hz", "bias_instability_deg_h",
                "bias_instability_tau_s", "rrw_deg_h_rt_h", "gm_tau_s", "gm_sigma_deg_s"):
        assert key in gyro
    assert gyro["arw_deg_rt_h"] == pytest.approx(0.01 * 60, rel=0.05)  # datasheet 0.01 deg/s/rt(Hz)
    for key in ("vrw_m_s_rt_h", "white_noise_m_s2_rt_hz", "bias_instability_m_s2"):
        assert key in result["accel"]["y"]
    nominal = tomllib.loads((out / "nominal.toml").read_text())
    # half an hour of a bias wandering with 500 s: too short for its Gauss-Markov term (5000 s)
    assert gyro["gm_tau_s"] is None and "gyro_bias" not in nominal
    assert set(nominal["measurement"]) == {"r_roll_deg", "r_pitch_deg", "r_heading_deg"}
    for png in ("allan_gyro.png", "allan_accel.png", "autocorr.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_razor_noise_bad_input(tmp_path):
    bad = tmp_path / "x.tlog"
    bad.write_text("not a log\n")
    run = subprocess.run(script("razor-noise") + [str(bad), "--out", str(tmp_path / "o")],
                         capture_output=True, text=True)
    assert run.returncode == 2 and "not a tlog" in run.stderr and "Traceback" not in run.stderr


def test_a_stretch_too_short_for_the_terms_is_refused(tmp_path):
    """A heavily damaged log leaves a 0.9 s clean stretch: no noise table from that."""
    rec = _record(TriadErrors(white_density=0.01 * DEG), 30_000)
    keep = np.ones(len(rec), bool)
    keep[90::100] = False  # a sample lost every 0.9 s
    damaged = tmp_path / "damaged.tlog"
    rec[keep].to_tlog(damaged)
    run = subprocess.run(script("razor-noise") + [str(damaged), "--out", str(tmp_path / "o")],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and run.stdout == "", run.stdout
    assert run.stderr.count("\n") == 1 and "Traceback" not in run.stderr
    assert "longest clean stretch (samples" in run.stderr and "is 0.99 s" in run.stderr
    assert "at least 60 s" in run.stderr
    assert not (tmp_path / "o").exists()


def test_a_recording_under_a_minute_is_refused_naming_it():
    rec = _record(TriadErrors(white_density=0.01 * DEG), 5_900)
    with pytest.raises(RecordingError, match=r"^the recording is 59 s: .* at least 60 s .* Gauss-Markov term 10 "):
        analyse(rec)


def test_a_gauss_markov_term_needs_ten_time_constants_a_floor_before_it_and_a_determined_fit():
    allan = allan_deviation(np.random.default_rng(2).normal(size=6_000), 100.0)  # 60 s: taus 0.01-6 s
    floor_at_1_s = NoiseTerms(None, 1e-3, 1.0, None, None)

    def why(tau, unc=0.2, terms=floor_at_1_s):
        return gm_left_out(GaussMarkov(1e-3, tau, unc, unc, 1e-2, "allan-fit"), allan, terms)

    assert why(1.0) is None and why(6.0) is None
    assert why(198.0) == ("its time constant of 198 s needs a clean stretch of 10 times as long, 33 min "
                          "(this one is 60 s)")
    assert why(0.005) == "its time constant of 0.005 s is outside the Allan curve's cluster times (0.01 to 6 s)"
    no_floor = "the Allan curve has no floor before the term's peak (1.89 times its time constant of "
    assert why(0.3).startswith(no_floor + "0.3 s)")  # the floor at 1 s comes after the peak at 0.57 s
    assert why(1.0, terms=NoiseTerms(None, None, None, None, None)).startswith(no_floor)
    assert why(1.0, math.inf).startswith("the fit does not determine its sigma and time constant")
    assert why(1.0, 1.0).startswith("the fit does not determine")


@pytest.mark.parametrize("seconds", [61, 90])
def test_a_short_clean_log_leaves_out_the_gauss_markov_terms_it_cannot_support(tmp_path, seconds):
    """A minute or so of a gyro whose bias wanders with a 500 s time constant (and an accelerometer,
    300 s): no Gauss-Markov term in the table, noise.json or nominal.toml (the fit reads 70 to 900 s,
    or a wiggle at a fraction of a second), one note per term saying what it needs; nominal.toml
    without it reads as the filter's defaults, and noise.json still serves razor-tune's floor and
    razor-sim's model (which keeps its own bias wander)."""
    import json

    from host.ahrs.settings import ThesisSettings, read_settings
    from host.tuning.space import noise_floor

    rec = _record(TriadErrors(white_density=0.01 * DEG, gm_sigma=0.005 * DEG, gm_tau_s=500.0), seconds * 100,
                  accel=TriadErrors(white_density=300e-6 * 9.80665, gm_sigma=50e-6 * 9.80665, gm_tau_s=300.0))
    rec.to_tlog(tmp_path / "short.tlog")
    out = tmp_path / "noise"
    run = subprocess.run(script("razor-noise") + [str(tmp_path / "short.tlog"), "--out", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    result = json.loads((out / "noise.json").read_text())
    for sensor, sigma_key in (("gyro", "gm_sigma_deg_s"), ("accel", "gm_sigma_m_s2")):
        for axis in "xyz":
            assert result[sensor][axis]["gm_tau_s"] is None and result[sensor][axis][sigma_key] is None
            assert f"note: {sensor} {axis}: Gauss-Markov term left out: " in run.stderr
    assert "needs a clean stretch of 10 times as long" in run.stderr
    assert all(row.split()[-2:] == ["-", "-"] for row in run.stdout.splitlines()[2:8]), run.stdout
    nominal = tomllib.loads((out / "nominal.toml").read_text())
    assert "gyro_bias" not in nominal and "no gyro bias Gauss-Markov term" in run.stderr
    settings = read_settings(out / "nominal.toml")
    assert settings.gm_tau_s == ThesisSettings.gm_tau_s and settings.gm_sigma_rad_s == ThesisSettings.gm_sigma_rad_s
    assert noise_floor(result, ThesisSettings.TUNABLE) == {}
    model = SensorModel.mpu9250().with_noise(result)
    assert model.gyro.white_density == pytest.approx(0.01 * DEG, rel=0.1)
    assert model.gyro.gm_tau_s == SensorModel.mpu9250().gyro.gm_tau_s


def test_plots_without_matplotlib_warnings(tmp_path):
    """A Gauss-Markov time too short for the 1 s means' plot leaves that panel empty: a note in
    it, and no "No artists with labels found" from matplotlib."""
    import dataclasses
    import warnings

    from host.cli.noise import plot_allan, plot_autocorr

    rec = _record(TriadErrors(white_density=0.01 * DEG), 7_000)
    report = analyse(rec)
    short = GaussMarkov(0.001 * DEG, 0.2, 0.1, 0.1, 0.01 * DEG, "allan-fit")
    report = dataclasses.replace(report, axes=tuple(dataclasses.replace(a, gm=short) for a in report.axes))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plot_autocorr(report, rec.gyro[slice(*report.used)], str(tmp_path / "autocorr.png"))
        plot_allan(report, "gyro", str(tmp_path / "allan_gyro.png"))
    assert (tmp_path / "autocorr.png").read_bytes()[:4] == b"\x89PNG"


def test_a_recording_that_moves_most_of_the_time_is_refused():
    """razor-sim thesis moves all the time: its one-second means spread as widely as its motion,
    which a spread taken from them alone would call stationary; against the gyro's own white
    noise the motion stands out, and the analysis refuses in one line saying so."""
    from firmware_emu.simulate import simulate

    rec, _ = simulate("thesis", 300.0, seed=1)
    with pytest.raises(RecordingError, match="not stationary: the board moved for"):
        analyse(rec)


def test_no_settings_file_is_written_with_a_value_that_is_not_finite():
    """nominal.toml with a NaN would be refused by every filter that reads it, far from the cause:
    razor-noise says so and writes nothing."""
    from host.cli.noise import nominal_toml

    nominal = {"r_deg": {"roll": float("nan"), "pitch": 0.5, "heading": 2.0},
               "gyro_white_deg_s_rt_hz": [0.01, 0.01, 0.01]}
    assert "r_pitch_deg = 0.5" in nominal_toml({**nominal, "r_deg": {**nominal["r_deg"], "roll": 0.5}}, "x")
    with pytest.raises(RazorError, match="no finite r_roll_deg: nominal.toml not written"):
        nominal_toml(nominal, "x")


@pytest.mark.parametrize("span", [(1e-2, 3e3), (1.1e-3, 4e-3)])  # many decades (base labels only), and few
def test_the_allan_figures_tick_labels_are_matplotlibs_in_unicode(span):
    """razor-noise's log axes label the ticks matplotlib labels, as matplotlib writes them, with
    Unicode superscripts for its mathtext (10⁻³, 2×10⁻³)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import LogFormatterSciNotation

    from host.cli.noise import power_of_ten_labels

    def labels(axis):
        fig = axis.figure
        fig.canvas.draw()
        return [t.get_text() for t in axis.get_majorticklabels() + axis.get_minorticklabels()]

    fig, ax = plt.subplots()
    ax.loglog(span, [1.0, 2.0])
    theirs = labels(ax.xaxis)
    assert isinstance(ax.xaxis.get_major_formatter(), LogFormatterSciNotation) and any(t.startswith("$") for t in theirs)
    power_of_ten_labels(ax.xaxis)
    ours = labels(ax.xaxis)
    plt.close(fig)
    expected = {r"$\mathdefault{10^{-2}}$": "10⁻²", r"$\mathdefault{10^{0}}$": "10⁰", r"$\mathdefault{10^{3}}$": "10³",
                r"$\mathdefault{10^{-3}}$": "10⁻³", r"$\mathdefault{2\times10^{-3}}$": "2×10⁻³"}
    assert len(ours) == len(theirs) and not any("$" in t or "\\" in t for t in ours)
    assert all((a == "") == (b == "") for a, b in zip(ours, theirs))  # the same ticks labelled
    assert all(expected[b] == a for a, b in zip(ours, theirs) if b in expected)
    assert sum(b in expected for b in theirs) >= 2
