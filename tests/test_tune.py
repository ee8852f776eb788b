"""The tuner: DoE designs and effects, the bounds rule, the GA, the fitness (local and on a Dask
cluster the test starts), the smoothed reference, and razor-tune end to end."""

import json
import math
import os
import subprocess
from dataclasses import replace

import numpy as np
import pytest

from helpers import REPO, ideal_recording, made_once, script
from host.ahrs.thesis_ekf import THESIS_EKF
from host.ahrs.metrics import attitude_errors
from host.ahrs.settings import TUNABLE, TUNABLE_NAMES, MekfSettings, ThesisSettings, read_settings
from host.cli.tune import main as tune_main, parser as tune_parser
from host.tuning.doe import design, lenth, main_effects, screen
from host.tuning.fitness import Fitness
from host.tuning.ga import run_ga
from host.tuning.reference import smoothed_reference
from host.tuning.space import SearchSpace, TuningError, noise_floor, rest_noise_floor

SETTINGS = ThesisSettings(declination_rad=math.radians(5.0))
NOMINAL = SETTINGS.tunable_vector()


@pytest.fixture(scope="module")
def short_sim(simulated):
    rec, _ = simulated("thesis", 60.0, seed=11)
    return THESIS_EKF.prepare_for(rec, SETTINGS)


# --- DoE --------------------------------------------------------------------------------------------


def test_designs_are_balanced_two_level_and_resolution_iv():
    frac = design("fractional")
    assert frac.shape == (32, 9) and set(np.unique(frac)) == {-1.0, 1.0}
    assert np.all(frac.sum(axis=0) == 0)  # balanced
    assert np.allclose(frac.T @ frac, 32 * np.eye(9))  # main effects orthogonal
    for i in range(9):  # resolution IV: no main effect aliased with a two-factor interaction
        for j in range(9):
            for k in range(j + 1, 9):
                if i not in (j, k):
                    assert abs(frac[:, i] @ (frac[:, j] * frac[:, k])) < 32
    full = design("full")
    assert full.shape == (512, 9) and np.allclose(full.T @ full, 512 * np.eye(9))
    with pytest.raises(TuningError, match="unknown design"):
        design("half")


def test_main_effects_of_a_known_response():
    coded = design("fractional")
    coef = np.arange(1.0, 10.0)
    y = 5.0 + coded @ coef + 0.5 * coded[:, 0] * coded[:, 1]  # an interaction does not leak in
    np.testing.assert_allclose(main_effects(coded, y), 2 * coef, atol=1e-12)


def test_lenth_flags_the_one_large_effect():
    effects = np.array([0.1, -0.12, 0.08, 5.0, 0.05, -0.09, 0.11, 0.07, -0.1])
    pse, me = lenth(effects)
    assert pse == pytest.approx(1.5 * np.median(np.abs(np.delete(effects, 3))), rel=1e-12)
    assert np.flatnonzero(np.abs(effects) > me).tolist() == [3]


def test_screening_runs_the_design_around_the_nominal_point(short_sim):
    f = Fitness([short_sim], SETTINGS, worst_share=None)
    s = screen(f, NOMINAL, "fractional", 2.0)
    assert s.thetas.shape == (32, 9) and f.evaluations == 32
    np.testing.assert_allclose(s.thetas / NOMINAL, 2.0 ** s.coded)
    assert np.all(np.isfinite(s.effects)) and set(s.as_dict()["effects"]) == {t.name for t in TUNABLE}


def test_screening_gives_each_recordings_effects_and_their_agreement(short_sim, simulated):
    """Oracle: each recording's error from a plain filter run at every design point, its ln ratio to
    the nominal point's, the thesis's main effect of that, and the signs counted by hand."""
    rec2, _ = simulated("heading-wrap", 60.0, seed=13)
    recs = [short_sim, THESIS_EKF.prepare_for(rec2, SETTINGS)]
    f = Fitness(recs, SETTINGS, "broad")
    s = screen(f, NOMINAL, "fractional", 2.0)

    def error(m, theta):
        return attitude_errors(THESIS_EKF.run(m, SETTINGS.with_tunables(theta)).q, m.truth_q).total

    rel = np.array([[math.log(error(m, t) / error(m, NOMINAL)) for t in s.thetas] for m in recs])
    want = np.array([[r[s.coded[:, j] > 0].mean() - r[s.coded[:, j] < 0].mean() for j in range(9)] for r in rel])
    np.testing.assert_allclose(s.recording_effects, want, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(s.response, rel.mean(axis=0) + 0.5 * rel.max(axis=0), rtol=1e-9, atol=1e-12)
    by_hand = [sum(np.sign(want[r, j]) == np.sign(s.effects[j]) for r in range(2)) for j in range(9)]
    assert s.agreeing.tolist() == by_hand
    d = s.as_dict()
    assert d["recordings"] == 2 and d["agreeing_recordings"] == {n: by_hand[i] for i, n in enumerate(s.names)}
    assert d["recording_effects_unit"] == "ln error"
    plain = screen(lambda th: f(th), NOMINAL, "fractional", 2.0, names=s.names)  # a bare callable: no recordings
    assert plain.recording_effects is None and "agreeing_recordings" not in plain.as_dict()
    np.testing.assert_allclose(plain.effects, s.effects, rtol=1e-12)
    # an effect of exactly 0 has no sign: it shares none, and an overall 0 is shared by no recording
    zero = replace(s, effects=np.r_[0.0, 1.0, -1.0, s.effects[3:]],
                   recording_effects=np.array([[0.0, 0.0, -2.0, *want[0, 3:]], [1.0, 3.0, 0.0, *want[1, 3:]]]))
    assert zero.agreeing[:3].tolist() == [0, 1, 1]
    # the likelihood: each recording's effects are of its NLL itself, not of a log
    n = Fitness(recs, SETTINGS, "nis")
    sn = screen(n, NOMINAL, "fractional", 2.0)
    per = n.per(sn.thetas)
    np.testing.assert_allclose(sn.recording_effects, [main_effects(sn.coded, r) for r in per], rtol=1e-12)
    assert sn.as_dict()["recording_effects_unit"] == "NLL per update"


# --- search space and GA ----------------------------------------------------------------------------


def test_bounds_rule_and_bad_bounds():
    space = SearchSpace.around(NOMINAL, 10.0)
    np.testing.assert_allclose(space.upper / NOMINAL, 10.0)
    effects = np.array([4.0, 2.0, 0, 0, 0, 0, 0, 0, 1.0])
    s = SearchSpace.from_effects(NOMINAL, effects, span=10.0, c=1.0)
    width = np.log(s.upper / NOMINAL) / math.log(10.0)
    np.testing.assert_allclose(width, [2.0, 1.5] + [1.0] * 6 + [1.25])  # widened by the effects
    s2 = SearchSpace.from_effects(NOMINAL, effects, span=10.0, c=2.0)
    assert np.log(s2.upper[1] / NOMINAL[1]) == pytest.approx(2 * math.log(10.0))
    with pytest.raises(TuningError, match="exclude the nominal point"):
        space.with_bounds({"r_roll_deg": [1.0, 2.0]})  # nominal is 0.5 deg
    with pytest.raises(TuningError, match="unknown parameter 'r_yaw_deg'"):
        space.with_bounds({"r_yaw_deg": [0.1, 1.0]})
    with pytest.raises(TuningError, match="low <= high"):
        space.with_bounds({"r_roll_deg": [2.0, 0.1]})
    narrowed = space.with_bounds({"r_roll_deg": [0.4, 0.6]})
    assert narrowed.in_units()["r_roll_deg"] == pytest.approx([0.4, 0.6])


def test_no_search_leaves_the_physical_limits():
    """The MEKF's rest detector: at most 1 deg/s and 5 % of g however wide the span, and a GA whose
    optimum lies beyond stops at the limit; a nominal point outside the limits stays searchable."""
    s = MekfSettings()
    space = SearchSpace.around(s.tunable_vector(), 100.0, s.TUNABLE)
    bounds = space.in_units()
    assert bounds["rest_gyro_deg_s"][1] == pytest.approx(1.0) and bounds["rest_accel"][1] == pytest.approx(0.05)
    assert all(t.limits[0] <= bounds[t.name][0] and bounds[t.name][1] <= t.limits[1] for t in s.TUNABLE)
    i = [t.name for t in s.TUNABLE].index("rest_gyro_deg_s")
    seen = []

    def wants_it_large(thetas):
        seen.append(thetas[:, i].copy())
        return -thetas[:, i]

    result = run_ga(wants_it_large, space, pop=12, gens=15, seed=0)
    assert 0.95 < math.degrees(result.best[i]) <= 1.0 + 1e-9
    assert math.degrees(np.concatenate(seen).max()) <= 1.0 + 1e-9  # no member ever beyond
    odd = s.tunable_vector()
    odd[i] = math.radians(3.0)  # a user's nominal point beyond the limit
    assert SearchSpace.around(odd, 10.0, s.TUNABLE).in_units()["rest_gyro_deg_s"] == pytest.approx([0.3, 3.0])


def test_the_noise_model_is_a_floor():
    doc = {"gyro": {a: {"white_noise_rad_s_rt_hz": math.radians(w), "gm_sigma_deg_s": g}
                    for a, w, g in zip("xyz", (0.004, 0.006, 0.005), (0.02, 0.001, 0.005))}}
    thesis = noise_floor(doc, TUNABLE)
    assert thesis == pytest.approx({"gm_sigma_x_deg_s": 0.02, "gm_sigma_y_deg_s": 0.001, "gm_sigma_z_deg_s": 0.005})
    mekf_floor = noise_floor(doc, MekfSettings.TUNABLE)
    assert mekf_floor == pytest.approx({"gyro_noise_deg_s_rt_hz": 0.004, "bias_sigma_deg_s": 0.001})
    space = SearchSpace.around(NOMINAL, 10.0).with_floor(thesis)
    units = space.in_units()
    assert units["gm_sigma_x_deg_s"][0] == pytest.approx(0.02)  # above the nominal 0.01: nominal raised
    assert space.nominal[3] == pytest.approx(math.radians(0.02)) and units["gm_sigma_y_deg_s"][0] == pytest.approx(0.001)
    with pytest.raises(TuningError, match="not a noise model"):
        noise_floor({"accel": {}}, TUNABLE)
    assert rest_noise_floor(doc, 100.0, 1.5) is None  # no accelerometer in it
    left_out = {**doc, "accel": {a: {"white_noise_m_s2_rt_hz": None} for a in "xyz"}}  # razor-noise's null
    assert rest_noise_floor(left_out, 100.0, 1.5) is None
    with pytest.raises(TuningError, match="white_noise_m_s2_rt_hz for x, y and z"):
        rest_noise_floor({**doc, "accel": {"x": {}}}, 100.0, 1.5)
    with pytest.raises(TuningError, match="must be positive"):
        rest_noise_floor({**doc, "accel": {a: {"white_noise_m_s2_rt_hz": -1.0} for a in "xyz"}}, 100.0, 1.5)


def test_the_rest_threshold_floor_is_where_a_resting_board_is_seen_at_rest():
    """The noise model's floor of the MEKF's rest_accel: a simulation of the test it guards (iid
    accelerometer noise, 150 samples in a row within the threshold) passes half the time at the
    floor; and the MEKF itself, on a board lying still with that noise, is at rest throughout a
    quarter above the floor and hardly ever a fifth below it."""
    from host.ahrs import FILTERS
    from host.tuning.space import rest_accel_floor

    sigma, rate, rest_s = 0.05, 100.0, 1.5  # m/s^2 per axis per sample: a BROAD-like accelerometer
    doc = {"gyro": {a: {"white_noise_rad_s_rt_hz": math.radians(0.005), "gm_sigma_deg_s": None} for a in "xyz"},
           "accel": {a: {"white_noise_m_s2_rt_hz": sigma / math.sqrt(rate)} for a in "xyz"}, "rate_hz": 1000.0}
    floor = rest_noise_floor(doc, rate, rest_s)  # at the recordings' rate, not the noise record's
    assert floor == pytest.approx(rest_accel_floor(sigma, rate, rest_s))
    rng = np.random.default_rng(5)
    windows = rng.normal(0.0, sigma, (20_000, int(rest_s * rate), 3))
    passed = (np.linalg.norm(windows, axis=2) < floor * 9.80665).all(axis=1).mean()
    assert passed == pytest.approx(0.5, abs=0.02)
    assert 0.01 < floor < MekfSettings.rest_accel  # the nominal 3 % of g clears this sensor's noise
    mekf = FILTERS["mekf"]
    still = ideal_recording(angles=(0.1, -0.05, 0.0), duration_s=120.0)
    still.accel = still.accel + rng.normal(0.0, sigma, still.accel.shape)
    updates = {f: mekf.run(still, replace(MekfSettings(declination_rad=0.0), rest_accel=f * floor)).counters["rest_updates"]
               for f in (0.8, 1.25)}
    assert updates[1.25] > 0.8 * 118 * rate and updates[0.8] < 0.1 * updates[1.25], updates
    space = SearchSpace.around(MekfSettings().tunable_vector(), 10.0, MekfSettings.TUNABLE).with_floor({"rest_accel": floor})
    assert space.in_units()["rest_accel"][0] == pytest.approx(floor)


def test_ga_finds_the_minimum_of_a_known_function_and_is_reproducible():
    target = NOMINAL * np.array([3.0, 0.5, 2.0, 1.5, 0.3, 4.0, 0.7, 1.2, 2.5])

    def f(thetas):
        return np.sum(np.log(thetas / target) ** 2, axis=1)

    space = SearchSpace.around(NOMINAL, 10.0)
    a = run_ga(f, space, pop=40, gens=40, seed=3)
    b = run_ga(f, space, pop=40, gens=40, seed=3)
    np.testing.assert_array_equal(a.best, b.best)
    assert a.best_fitness < 0.05 * f(NOMINAL[None])[0]
    best = [h["best"] for h in a.history]
    assert len(best) == 40 and all(x >= y for x, y in zip(best, best[1:]))  # elitist
    assert all(h["best"] <= h["mean"] <= h["worst"] for h in a.history)
    with pytest.raises(TuningError, match="population"):
        run_ga(f, space, pop=2, gens=5)
    with pytest.raises(TuningError, match="generations"):
        run_ga(f, space, pop=10, gens=0)


def test_ga_beats_the_nominal_point_on_the_thesis_simulation(short_sim):
    f = Fitness([short_sim], SETTINGS, worst_share=None)
    result = run_ga(f, SearchSpace.around(NOMINAL), pop=12, gens=6, seed=1)
    nominal = f(NOMINAL)[0]
    assert result.best_fitness < 0.8 * nominal
    assert result.evaluations == f.evaluations - 1 == 12 * 6  # and the nominal point's run
    tuned = THESIS_EKF.run(short_sim, SETTINGS.with_tunables(result.best))
    assert attitude_errors(tuned.q, short_sim.truth_q).overall == pytest.approx(result.best_fitness, rel=1e-9)


# --- fitness ----------------------------------------------------------------------------------------


def test_fitness_is_the_mean_over_recordings_and_nis_needs_no_truth(short_sim, simulated):
    rec2, _ = simulated("thesis", 60.0, seed=12)
    m2 = THESIS_EKF.prepare_for(rec2, SETTINGS)
    thetas = np.stack([NOMINAL, NOMINAL * 2])
    both = Fitness([short_sim, m2], SETTINGS, worst_share=None)(thetas)
    one, two = (Fitness([m], SETTINGS, worst_share=None)(thetas) for m in (short_sim, m2))
    np.testing.assert_allclose(both, (one + two) / 2, rtol=1e-12)
    broad = Fitness([short_sim], SETTINGS, "broad", worst_share=None)(thetas)
    expected = [attitude_errors(THESIS_EKF.run(short_sim, SETTINGS.with_tunables(t)).q, short_sim.truth_q).total
                for t in thetas]
    np.testing.assert_allclose(broad, expected, rtol=1e-9)
    rec2.truth_q = None
    nis = Fitness([THESIS_EKF.prepare_for(rec2, SETTINGS)], SETTINGS, "nis", worst_share=None)(thetas)
    assert np.all(np.isfinite(nis))


def test_robust_fitness_is_the_log_ratio_mean_plus_a_share_of_the_worst(short_sim, simulated):
    """Oracle: each recording's error from a plain filter run, then mean(ln(f / f_nominal)) + W max(...)."""
    rec2, _ = simulated("heading-wrap", 60.0, seed=13)
    s2 = ThesisSettings(declination_rad=math.radians(5.0))
    recs = [short_sim, THESIS_EKF.prepare_for(rec2, s2)]
    thetas = np.stack([NOMINAL, NOMINAL * 0.5, NOMINAL * np.r_[np.ones(6) * 3, np.ones(3) * 0.3]])

    def error(m, theta):
        return attitude_errors(THESIS_EKF.run(m, SETTINGS.with_tunables(theta)).q, m.truth_q).total

    f0 = np.array([error(m, NOMINAL) for m in recs])
    per = np.array([[error(m, t) for t in thetas] for m in recs])
    rel = np.log(per / f0[:, None])
    for share in (0.0, 0.5, 2.0):
        got = Fitness(recs, SETTINGS, "broad", worst_share=share)(thetas)
        np.testing.assert_allclose(got, rel.mean(axis=0) + share * rel.max(axis=0), rtol=1e-9, atol=1e-12)
    assert Fitness(recs, SETTINGS, "broad")(NOMINAL)[0] == pytest.approx(0.0, abs=1e-12)  # nominal: 0
    with pytest.raises(TuningError, match="share"):
        Fitness(recs, SETTINGS, worst_share=-1.0)


def test_each_recording_is_scored_with_its_own_site(short_sim, simulated):
    """A recording made at declination -10 deg, scored with its own site, is the plain filter run with
    that declination, whatever the shared settings say."""
    rec, _ = simulated("heading-wrap", 60.0, seed=14)
    site = ThesisSettings(declination_rad=math.radians(-10.0))
    m = THESIS_EKF.prepare_for(rec, site)
    got = Fitness([m], ThesisSettings(), "broad", worst_share=None, per_recording=[site])(NOMINAL)[0]
    expected = attitude_errors(THESIS_EKF.run(rec, site).q, rec.truth_q).total
    assert got == pytest.approx(expected, rel=1e-9)


def test_a_diverging_parameter_set_gets_a_large_fitness(short_sim):
    bad = NOMINAL.copy()
    bad[6:] = 1e-12  # R of a trillionth of a radian: the update blows up
    value = Fitness([short_sim], SETTINGS, worst_share=None)(bad)[0]
    assert np.isfinite(value)


@pytest.mark.slow
def test_dask_cluster_gives_the_local_result(short_sim):
    distributed = pytest.importorskip("dask.distributed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       dashboard_address=None)
    try:
        thetas = NOMINAL * np.exp(np.random.default_rng(0).uniform(-1, 1, (6, 9)))
        remote = Fitness([short_sim], SETTINGS, dask_address=cluster.scheduler_address, worst_share=None)
        try:
            got = remote(thetas)
        finally:
            remote.close()
        np.testing.assert_allclose(got, Fitness([short_sim], SETTINGS, worst_share=None)(thetas), rtol=1e-12)
    finally:
        cluster.close()


# --- smoothed reference -----------------------------------------------------------------------------


def test_smoothed_reference_follows_slow_turns():
    rec = ideal_recording("heading-wrap", 120.0)
    rng = np.random.default_rng(0)
    rec.accel = rec.accel + rng.normal(0, 0.05, rec.accel.shape)
    rec.mag = rec.mag + rng.normal(0, 0.003, rec.mag.shape)
    ref = smoothed_reference(rec, math.radians(5.0), cutoff_hz=1.0)
    err = attitude_errors(ref[200:-200], rec.truth_q[200:-200])
    assert err.total < 0.5 and err.samples > 0.9 * len(rec)


# --- razor-tune --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sims(tmp_path_factory):
    """Three simulated 60 s thesis recordings (seeds 21-23), made once for the run (made_once: the
    same recordings whichever worker makes them), and a folder of this worker's for outputs."""
    def make(folder):
        paths = []
        for seed in (21, 22, 23):
            p = folder / f"t{seed}.tlog"
            subprocess.run(script("razor-sim") + ["--scenario", "thesis", "--seconds", "60", "--seed", str(seed),
                                                  "--out", str(p)], check=True, capture_output=True)
            paths.append(str(p))
        return paths
    return tmp_path_factory.mktemp("tune"), made_once(tmp_path_factory, "tune_sims", make)


@pytest.mark.slow
def test_razor_tune_end_to_end(sims):
    d, (train, more, other) = sims
    out = d / "out"
    proc = subprocess.run(script("razor-tune") + [train, "--train", more, "--filter", "thesis", "--doe", "--pop", "10", "--gens", "4",
                                                  "--seed", "5", "--validate", other, "--out", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "GA with DoE" in proc.stdout and "nominal" in proc.stdout
    assert "2 training recording(s)" in proc.stdout and "held out (validation)" in proc.stdout
    assert "of 2 recordings share its sign" in proc.stdout
    result = json.loads((out / "tune.json").read_text())
    assert len(result["train"]) == 2
    for key in ("nominal", "best", "history", "doe", "validation", "evaluations", "elapsed_s", "recommendation"):
        assert key in result
    assert set(result["best"]["params"]) == {t.name for t in TUNABLE}
    assert result["doe"]["recordings"] == 2 and set(result["doe"]["agreeing_recordings"]) == set(TUNABLE_NAMES)
    assert all(0 <= k <= 2 for k in result["doe"]["agreeing_recordings"].values())
    assert len(result["history"]) == 4 and set(result["history"][0]) == {"generation", "best", "mean", "worst"}
    # runs on each training recording: the nominal point once for the ratios, then the fitness calls
    assert result["evaluations"] == 2 * (1 + 1 + 10 * 4 + 32 + 10 * 4)
    assert result["nominal"]["fitness"] == 0.0 and result["best"]["fitness"] < 0
    assert result["best"]["rmse_deg"]["overall"] <= result["nominal"]["rmse_deg"]["overall"]
    v = result["validation"][0]
    assert v["tuned"] == pytest.approx(v["tuned_report"]["rmse_deg"]["overall"], rel=1e-9)
    assert v["tuned"] < v["nominal"] and result["recommendation"] == "tuned"
    for name in ("convergence.png", "pareto.png"):
        assert (out / name).stat().st_size > 10_000
    tuned = read_settings(out / "tuned.toml")  # razor-ahrs --params reads it
    assert tuned == read_settings(out / "candidate.toml")
    np.testing.assert_allclose(tuned.tunables_in_units()["r_roll_deg"], result["best"]["params"]["r_roll_deg"])
    text = (out / "tuned.toml").read_text()
    assert "declination_deg" not in text and "hard_iron" not in text  # a place's constants are not tuning
    ahrs = subprocess.run(script("razor-ahrs") + [other, "--params", str(out / "tuned.toml"), "--json",
                                                  str(d / "v.json")], capture_output=True, text=True, timeout=300)
    assert ahrs.returncode == 0, ahrs.stderr
    assert "declination 5 deg from the recording" in ahrs.stderr
    assert json.loads((d / "v.json").read_text())["rmse_deg"]["overall"] == pytest.approx(v["tuned"], rel=1e-9)


def test_the_nominal_point_is_recommended_when_tuning_does_not_hold():
    from host.tuning.pipeline import failed_checks

    better = {"nominal_mean": 1.0, "tuned_mean": 0.8}
    assert failed_checks([("cross-validation", better), ("validation", better)]) == []
    assert failed_checks([("cross-validation", better), ("validation", {"nominal_mean": 1.0, "tuned_mean": 1.0})]) \
        == ["validation"]
    assert failed_checks([("cross-validation", {"nominal_mean": 1.0, "tuned_mean": 1.3})]) == ["cross-validation"]


@pytest.mark.slow
def test_razor_tune_cross_validation_and_simulated_training(sims, tmp_path):
    """--cv 3 over three recordings plus two simulated runs (a noise model, a new turn-on bias and
    declination each): every recording scored by a set tuned without it, and the recommendation the
    rule applied to the figures it prints."""
    d, paths = sims
    noise = tmp_path / "noise.json"
    axis = {"white_noise_rad_s_rt_hz": math.radians(0.006), "gm_sigma_deg_s": 0.012, "gm_tau_s": 150.0}
    acc = {"white_noise_m_s2_rt_hz": 0.0005, "gm_sigma_m_s2": 0.0004, "gm_tau_s": 300.0}
    noise.write_text(json.dumps({"gyro": {a: axis for a in "xyz"}, "accel": {a: acc for a in "xyz"}}))
    out = tmp_path / "cv"
    cache = tmp_path / "cache"
    proc = subprocess.run(script("razor-tune") + [paths[0], "--train", *paths[1:], "--filter", "thesis", "--cv", "3", "--simulate", "2",
                                                  "--noise", str(noise), "--pop", "6", "--gens", "2",
                                                  "--fitness", "broad", "--out", str(out)],
                          capture_output=True, text=True, timeout=900, env={**os.environ, "RAZOR_CACHE": str(cache)})
    assert proc.returncode == 0, proc.stderr
    result = json.loads((out / "tune.json").read_text())
    cv = result["cv"]
    assert cv["k"] == 3 and len(cv["folds"]) == 3
    held = [os.path.basename(r["recording"]) for f in cv["folds"] for r in f["held_out"]]
    assert sorted(held) == sorted(os.path.basename(p) for p in paths)
    for fold in cv["folds"]:  # no fold was tuned on what it is scored on
        assert not {r["recording"] for r in fold["held_out"]} & set(fold["train"])
        assert len([p for p in fold["train"] if "simulated" in p]) == 2
    rows = [r for f in cv["folds"] for r in f["held_out"]]
    assert cv["nominal_mean"] == pytest.approx(np.mean([r["nominal"] for r in rows]))
    assert result["recommendation"] == ("tuned" if cv["tuned_mean"] < cv["nominal_mean"] else "nominal")
    assert "held out (cross-validation)" in proc.stdout
    for row in rows:
        assert f"{row['nominal']:8.4f}" in proc.stdout
    recommended = read_settings(out / "tuned.toml")
    expected = ThesisSettings().with_tunables({t.name: result["recommended"][t.name] * t.scale for t in TUNABLE})
    np.testing.assert_allclose(recommended.tunable_vector(), expected.tunable_vector(), rtol=1e-9)
    # the noise model is a floor: no bias sigma below its 0.012 deg/s
    assert min(result["bounds"]["GA"][f"gm_sigma_{a}_deg_s"][0] for a in "xyz") == pytest.approx(0.012)
    assert all(v >= 0.012 * (1 - 1e-9) for k, v in result["recommended"].items() if k.startswith("gm_sigma"))
    sims_made = result["simulated"]
    assert len(sims_made) == 2 and all(os.path.exists(p) for p in sims_made)
    sites = [result["sites"][os.path.basename(p)]["declination_deg"] for p in sims_made]
    biases = [json.loads(open(p[:-5] + ".json").read())["emulator"]["sensor_model"]["gyro"]["bias"] for p in sims_made]
    assert sites[0] != sites[1] and biases[0] != biases[1]
    gyro = json.loads(open(sims_made[0][:-5] + ".json").read())["emulator"]["sensor_model"]["gyro"]
    assert gyro["white_density"] == pytest.approx(math.radians(0.006)) and gyro["gm_tau_s"] == pytest.approx(150.0)
    kept = sorted((cache / "simulated").glob("*.tlog"))  # $RAZOR_CACHE/simulated: made once, for the next run
    assert len(kept) == 2 and sorted(p.read_bytes() for p in kept) == sorted(open(p, "rb").read() for p in sims_made)


def test_a_simulated_run_is_made_once_and_copied_from_the_cache(tmp_path, monkeypatch):
    """record(cache=): a run with the same options is copied (its host times, the first run's,
    show it was not made again); another seed or noise model is another run; the folder keeps the
    CACHE_RUNS most recently used."""
    from firmware_emu import simulate as sim
    from protocol import Recording

    cache = tmp_path / "cache"
    options = dict(seed=3, turn_on_bias_deg_s=2.0, declination_deg=4.0)

    def run(name, **changed):
        path = tmp_path / name
        rec = sim.record(str(path), "thesis", 5.0, cache=str(cache), **{**options, **changed})
        return path.read_bytes(), (tmp_path / name).with_suffix(".json").read_text(), rec

    first, manifest, made = run("a.tlog")
    again, manifest_again, copied = run("a.tlog")
    assert again == first and manifest_again == manifest and copied is None
    np.testing.assert_array_equal(Recording.from_tlog(tmp_path / "a.tlog").gyro, made.gyro)
    assert not np.array_equal(run("a.tlog", seed=4)[2].gyro, made.gyro)
    noise = {"gyro": {a: {"white_noise_rad_s_rt_hz": 1e-4, "gm_sigma_deg_s": 0.01, "gm_tau_s": 100.0} for a in "xyz"}}
    other_noise, _, noisy = run("a.tlog", noise=noise)
    assert other_noise != first and not np.array_equal(noisy.gyro, made.gyro)
    assert len(list(cache.glob("*.tlog"))) == 3 and not list(cache.glob("*.part"))
    monkeypatch.setattr(sim, "CACHE_RUNS", 2)
    run("b.tlog")  # a new run: the least recently used of the three goes
    assert len(list(cache.glob("*.tlog"))) == 2 and len(list(cache.glob("*.json"))) == 2


@pytest.mark.slow
def test_razor_tune_without_truth_smoothed_and_nis(sims, tmp_path):
    from protocol import Recording

    _, (train, _, _) = sims
    rec = Recording.from_tlog(train)
    rec.truth_q = None
    bare = tmp_path / "bare.tlog"
    rec.to_tlog(bare)
    proc = subprocess.run(script("razor-tune") + [str(bare), "--out", str(tmp_path / "a")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "has no ground truth" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "a").exists()  # a refused run leaves no folder behind
    for extra in (["--reference", "smoothed"], ["--reference", "smoother"], ["--fitness", "nis"]):
        out = tmp_path / extra[1]
        proc = subprocess.run(script("razor-tune") + [str(bare), "--declination", "5", "--pop", "6",
                                                      "--gens", "2", "--out", str(out)] + extra,
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        assert json.loads((out / "tune.json").read_text())["reference"] == extra[1] or extra[0] == "--fitness"
    # the smoother's reference is the smoother's estimate (razor-ahrs --smooth), the reference's error small
    from host.ahrs.mekf import MEKF
    from host.tuning.reference import smoother_reference
    from protocol.errors import RecordingError

    truth = Recording.from_tlog(train)
    ref = smoother_reference(truth, np.radians(5.0), MEKF.Settings().mag_hard_iron_gauss)
    np.testing.assert_array_equal(ref, MEKF.run(truth, MEKF.Settings(declination_rad=np.radians(5.0)), smooth=True).q)
    rec.mag[:] = np.nan
    with pytest.raises(RecordingError, match="needs magnetometer"):
        smoother_reference(rec)


def test_razor_tune_lists_take_every_recording_after_them(capsys):
    args = tune_parser().parse_args(["rec.tlog", "--train", "a.tlog", "--validate", "b.tlog", "c.tlog",
                                     "--train", "d.tlog", "--out", "o"])
    assert (args.recording, args.train, args.validate) == ("rec.tlog", ["a.tlog", "d.tlog"], ["b.tlog", "c.tlog"])
    with pytest.raises(SystemExit) as stop:  # REC.tlog after a list: what the list took, said in one line
        tune_main(["--validate", "other.tlog", "thesis.tlog", "--out", "o"])
    assert stop.value.code == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("razor-tune: error:")]
    assert errors == ["razor-tune: error: REC.tlog is missing: --validate took other.tlog thesis.tlog (a list "
                      "takes every recording after it): give REC.tlog before --train and --validate"]


@pytest.mark.slow
@pytest.mark.parametrize("args, message", [
    (["--pop", "1"], "makes no sense"),
    (["--gens", "0"], "makes no sense"),
    (["--nominal", "{bad_nominal}"], "unknown key 'r_yaw_deg' in [measurement]"),
    (["--filter", "thesis", "--bounds", "{bad_bounds}"], "exclude the nominal point"),
    (["--cv", "2"], "--cv 2: each fold holds out a training recording of its own, and there is 1: add "
                    "training recordings with --train MORE.tlog"),
    (["--noise", "{bad_noise}"], "not a noise model of razor-noise"),
    (["--simulate", "-1"], "give 0 to 100 runs"),
])
def test_razor_tune_bad_input(sims, tmp_path, args, message):
    _, (train, _, _) = sims
    bad_nominal = tmp_path / "n.toml"
    bad_nominal.write_text("[measurement]\nr_yaw_deg = 1\n")
    bad_bounds = tmp_path / "b.toml"
    bad_bounds.write_text("[bounds]\nr_roll_deg = [1.0, 2.0]\n")
    bad_noise = tmp_path / "noise.json"
    bad_noise.write_text('{"gyro": {"x": {}}}')
    args = [a.format(bad_nominal=bad_nominal, bad_bounds=bad_bounds, bad_noise=bad_noise) for a in args]
    proc = subprocess.run(script("razor-tune") + [train, "--out", str(tmp_path / "o")] + args,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    errors = [line for line in proc.stderr.splitlines() if line.startswith("razor-tune: error:")]
    assert len(errors) == 1 and message in errors[0], proc.stderr


def test_usage_shows_the_recording_required():
    usage = tune_parser().format_usage()
    assert " REC.tlog" in usage and "[REC.tlog]" not in usage


@pytest.mark.parametrize("k, recordings, says", [
    (3, 1, "--cv 3: each fold holds out a training recording of its own, and there is 1: add training "
           "recordings with --train MORE.tlog (--simulate's runs are never held out), or leave out --cv"),
    (5, 3, "--cv 5: each fold holds out a training recording of its own, and there are 3: give --cv from "
           "2 to 3, or add training recordings with --train"),
    (1, 3, "--cv 1: each fold holds out a training recording of its own, and there are 3: give --cv from 2 to 3"),
])
def test_cv_says_what_is_wrong_and_what_to_do(k, recordings, says):
    from host.tuning.pipeline import check_folds

    with pytest.raises(TuningError) as error:
        check_folds(k, recordings)
    assert str(error.value).startswith(says)
    check_folds(2, 2)  # as many folds as recordings is fine


def test_a_refused_run_leaves_no_folder(tmp_path, capsys, simulated):
    rec, _ = simulated("thesis", 10.0, seed=1)
    rec.truth_q = None
    bare = tmp_path / "bare.tlog"
    rec.to_tlog(bare)
    out = tmp_path / "tuned"
    assert tune_main([str(bare), "--out", str(out)]) == 2
    assert "has no ground truth" in capsys.readouterr().err
    assert not out.exists()


def test_razor_tune_says_its_plan_first_and_then_every_generation(tmp_path):
    """Before any work: one line with what it will do and roughly how long; then a line (a bar on
    a terminal) at every generation of every GA run, each with the time to go."""
    rec = os.path.join(REPO, "recordings", "thesis_20s.tlog")
    done = subprocess.run(script("razor-tune") + [rec, "--out", str(tmp_path / "t"), "--pop", "6", "--gens", "4"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    lines = [x for x in done.stderr.splitlines() if "note:" not in x]
    assert lines[0].startswith("razor-tune: tuning the MEKF's 12 parameters on 1 recording(s)")
    assert "about 24 parameter sets, each run over 1 recording(s): roughly" in lines[0]
    gens = [x for x in lines if ": GA: generation " in x]
    assert [x.split("generation ")[1].split(",")[0] for x in gens] == [f"{n} of 4" for n in range(1, 5)]
    assert all("to go" in x for x in gens)
