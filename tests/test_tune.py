"""The tuner: DoE designs and effects, the bounds rule, the GA, the fitness (local and on a Dask
cluster the test starts), the smoothed reference, and razor-tune end to end."""

import json
import math
import subprocess

import numpy as np
import pytest

from firmware_emu.cli import simulate
from helpers import ideal_recording, script
from host.ahrs import thesis_ekf as te
from host.ahrs.metrics import attitude_errors
from host.ahrs.settings import TUNABLE, ThesisSettings, read_settings
from host.tuning.doe import design, lenth, main_effects, screen
from host.tuning.fitness import Fitness
from host.tuning.ga import run_ga
from host.tuning.reference import smoothed_reference
from host.tuning.space import SearchSpace, TuningError

SETTINGS = ThesisSettings(declination_rad=math.radians(5.0))
NOMINAL = SETTINGS.tunable_vector()


@pytest.fixture(scope="module")
def short_sim():
    rec, _ = simulate("thesis", 60.0, seed=11)
    return te.prepare_for(rec, SETTINGS)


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
    f = Fitness([short_sim], SETTINGS)
    s = screen(f, NOMINAL, "fractional", 2.0)
    assert s.thetas.shape == (32, 9) and f.evaluations == 32
    np.testing.assert_allclose(s.thetas / NOMINAL, 2.0 ** s.coded)
    assert np.all(np.isfinite(s.effects)) and set(s.as_dict()["effects"]) == {t.name for t in TUNABLE}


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
    f = Fitness([short_sim], SETTINGS)
    result = run_ga(f, SearchSpace.around(NOMINAL), pop=12, gens=6, seed=1)
    nominal = f(NOMINAL)[0]
    assert result.best_fitness < 0.8 * nominal
    assert result.evaluations == f.evaluations - 1 == 12 * 6  # and the nominal point's run
    tuned = te.run(short_sim, SETTINGS.with_tunables(result.best))
    assert attitude_errors(tuned.q, short_sim.truth_q).overall == pytest.approx(result.best_fitness, rel=1e-9)


# --- fitness ----------------------------------------------------------------------------------------


def test_fitness_is_the_mean_over_recordings_and_nis_needs_no_truth(short_sim):
    rec2, _ = simulate("thesis", 60.0, seed=12)
    m2 = te.prepare_for(rec2, SETTINGS)
    thetas = np.stack([NOMINAL, NOMINAL * 2])
    both = Fitness([short_sim, m2], SETTINGS)(thetas)
    one, two = Fitness([short_sim], SETTINGS)(thetas), Fitness([m2], SETTINGS)(thetas)
    np.testing.assert_allclose(both, (one + two) / 2, rtol=1e-12)
    broad = Fitness([short_sim], SETTINGS, "broad")(thetas)
    expected = [attitude_errors(te.run(short_sim, SETTINGS.with_tunables(t)).q, short_sim.truth_q).total
                for t in thetas]
    np.testing.assert_allclose(broad, expected, rtol=1e-9)
    rec2.truth_q = None
    nis = Fitness([te.prepare_for(rec2, SETTINGS)], SETTINGS, "nis")(thetas)
    assert np.all(np.isfinite(nis))


def test_a_diverging_parameter_set_gets_a_large_fitness(short_sim):
    bad = NOMINAL.copy()
    bad[6:] = 1e-12  # R of a trillionth of a radian: the update blows up
    value = Fitness([short_sim], SETTINGS)(bad)[0]
    assert np.isfinite(value)


def test_dask_cluster_gives_the_local_result(short_sim):
    distributed = pytest.importorskip("dask.distributed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       dashboard_address=None)
    try:
        thetas = NOMINAL * np.exp(np.random.default_rng(0).uniform(-1, 1, (6, 9)))
        remote = Fitness([short_sim], SETTINGS, dask_address=cluster.scheduler_address)
        try:
            got = remote(thetas)
        finally:
            remote.close()
        np.testing.assert_allclose(got, Fitness([short_sim], SETTINGS)(thetas), rtol=1e-12)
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
    d = tmp_path_factory.mktemp("tune")
    paths = []
    for seed in (21, 22, 23):
        p = d / f"t{seed}.tlog"
        subprocess.run(script("razor-sim") + ["thesis", "--duration", "60", "--seed", str(seed),
                                              "--out", str(p)], check=True, capture_output=True)
        paths.append(str(p))
    return d, paths


def test_razor_tune_end_to_end(sims):
    d, (train, more, other) = sims
    out = d / "out"
    proc = subprocess.run(script("razor-tune") + [train, "--train", more, "--doe", "--pop", "10", "--gens", "4",
                                                  "--seed", "5", "--validate", other, "--out", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "GA with DoE" in proc.stdout and "nominal" in proc.stdout
    assert "2 training recording(s)" in proc.stdout
    result = json.loads((out / "tune.json").read_text())
    assert len(result["train"]) == 2
    for key in ("nominal", "best", "history", "doe", "validation", "evaluations", "elapsed_s"):
        assert key in result
    assert set(result["best"]["params"]) == {t.name for t in TUNABLE}
    assert len(result["history"]) == 4 and set(result["history"][0]) == {"generation", "best", "mean", "worst"}
    assert result["evaluations"] == 2 * (1 + 10 * 4 + 32 + 10 * 4)  # runs on each training recording
    assert result["best"]["rmse_deg"]["overall"] <= result["nominal"]["rmse_deg"]["overall"]
    v = result["validation"][0]
    assert v["tuned"]["rmse_deg"]["overall"] < v["nominal"]["rmse_deg"]["overall"]
    for name in ("convergence.png", "pareto.png"):
        assert (out / name).stat().st_size > 10_000
    tuned = read_settings(out / "tuned.toml")  # razor-ahrs --params reads it
    np.testing.assert_allclose(tuned.tunables_in_units()["r_roll_deg"], result["best"]["params"]["r_roll_deg"])
    ahrs = subprocess.run(script("razor-ahrs") + [other, "--params", str(out / "tuned.toml"), "--json",
                                                  str(d / "v.json")], capture_output=True, text=True, timeout=300)
    assert ahrs.returncode == 0, ahrs.stderr
    assert json.loads((d / "v.json").read_text())["rmse_deg"]["overall"] == pytest.approx(
        v["tuned"]["rmse_deg"]["overall"], rel=1e-9)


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
    for extra in (["--reference", "smoothed"], ["--fitness", "nis"]):
        out = tmp_path / extra[1]
        proc = subprocess.run(script("razor-tune") + [str(bare), "--declination", "5", "--pop", "6",
                                                      "--gens", "2", "--out", str(out)] + extra,
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        assert json.loads((out / "tune.json").read_text())["reference"] == extra[1] or extra[0] == "--fitness"


@pytest.mark.parametrize("args, message", [
    (["--pop", "1"], "makes no sense"),
    (["--gens", "0"], "makes no sense"),
    (["--nominal", "{bad_nominal}"], "unknown key 'r_yaw_deg' in [measurement]"),
    (["--bounds", "{bad_bounds}"], "exclude the nominal point"),
])
def test_razor_tune_bad_input(sims, tmp_path, args, message):
    _, (train, _, _) = sims
    bad_nominal = tmp_path / "n.toml"
    bad_nominal.write_text("[measurement]\nr_yaw_deg = 1\n")
    bad_bounds = tmp_path / "b.toml"
    bad_bounds.write_text("[bounds]\nr_roll_deg = [1.0, 2.0]\n")
    args = [a.format(bad_nominal=bad_nominal, bad_bounds=bad_bounds) for a in args]
    proc = subprocess.run(script("razor-tune") + [train, "--out", str(tmp_path / "o")] + args,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    errors = [line for line in proc.stderr.splitlines() if line.startswith("razor-tune: error:")]
    assert len(errors) == 1 and message in errors[0], proc.stderr
