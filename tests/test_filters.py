"""Every filter in host.ahrs.FILTERS through the one contract: its per-sample step, its batch run
and its tuning kernel agree; its declarations (coefficients, state slots, counters) are whole."""

import math
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

from host.ahrs import FILTERS
from host.ahrs.filter import N_SUMS, Filter, one_compiler
from host.ahrs.magcal import fit_hard_iron
from host.ahrs.measurement import TILT
from host.ahrs.metrics import BROAD, LIKELIHOOD, N_ERRORS, THESIS, attitude_errors
from protocol.recording import MAG_FIELDS

DEG = math.pi / 180

# what each filter's run over a difficult recording is given, and what it counts as updates in the
# kernel's likelihood sums (the thesis EKF: each 2- or 3-dof update; the MEKF: each scalar update)
CASES = {
    "thesis": dict(settings=lambda s: replace(s, latitude_rad=math.radians(52.0)),
                   updates=lambda est, upd: upd.sum()),
    "mekf": dict(settings=lambda s: replace(s, declination_rad=5 * DEG),
                 updates=lambda est, upd: np.sum(est.nis_dof[upd])),
}


@pytest.fixture(scope="module")
def difficult(simulated):
    """40 s of heading across +-180 degrees at steep pitch, with 3 non-finite gyro samples, 200
    samples without a fresh field and a 0.5 s gap."""
    rec, _ = simulated("heading-wrap", 40.0, seed=5)
    rec.gyro[500:503] = np.nan
    rec.fields_updated[1000:1400:2] &= ~np.uint16(MAG_FIELDS)
    keep = np.ones(len(rec), bool)
    keep[2000:2050] = False
    return rec[keep]


def test_every_filter_is_one():
    assert set(FILTERS) == set(CASES)
    for name, f in FILTERS.items():
        assert isinstance(f, Filter) and f.name == name
        assert f.TUNABLE is f.Settings.TUNABLE and len(f.COUNTERS) == len(set(f.COUNTERS))


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CASES))
def test_step_batch_and_kernel_agree(name, difficult):
    f, case = FILTERS[name], CASES[name]
    rec = difficult
    settings = replace(case["settings"](f.Settings()), mag_hard_iron_gauss=fit_hard_iron(rec).offset_gauss)
    est = f.run(rec, settings)
    online = f.online(settings)
    fresh = rec.fresh(MAG_FIELDS)
    steps = [online.step(t, g, a, m, fr) for t, g, a, m, fr in zip(rec.t_s, rec.gyro, rec.accel, rec.mag, fresh)]
    np.testing.assert_allclose(np.array([s.q for s in steps]), est.q, atol=1e-12)
    np.testing.assert_allclose(np.array([s.bias for s in steps]), est.bias, atol=1e-12)
    np.testing.assert_allclose(np.array([s.p_diag for s in steps]), est.p_diag, rtol=1e-9, atol=1e-18)
    np.testing.assert_allclose(np.array([s.nis for s in steps]), est.nis, rtol=1e-9)
    np.testing.assert_array_equal(np.array([s.status for s in steps]), est.status)
    assert online.counters == est.counters
    assert est.counters["gyro_not_finite"] == 3 and est.counters["gaps_bridged"] == 1
    assert est.bridged_s == pytest.approx(0.51, abs=0.005)
    m = f.prepare_for(rec, settings)
    if name == "thesis":  # a sample without a fresh field is a tilt-only update
        tilt_only = int(np.count_nonzero(m.flags == TILT))
        assert tilt_only >= 200 and est.counters["tilt_only_updates"] == tilt_only
    thetas = np.stack([settings.tunable_vector(), settings.tunable_vector() * 1.5])
    kernel = f.evaluate(m, thetas, settings)
    direct = attitude_errors(est.q, rec.truth_q)
    for a, b in zip(kernel[0].error_deg().values(), direct.error_deg().values()):
        assert a == pytest.approx(b, rel=1e-9)
    for a, b in zip(kernel[0].rmse_deg().values(), direct.rmse_deg().values()):
        assert a == pytest.approx(b, rel=1e-9)
    other = f.run(rec, settings.with_tunables(thetas[1]))  # the kernel's second set is that filter
    assert kernel[1].total == pytest.approx(attitude_errors(other.q, rec.truth_q).total, rel=1e-9)
    assert kernel[1].overall == pytest.approx(attitude_errors(other.q, rec.truth_q).overall, rel=1e-9)
    only = f.evaluate(m, thetas, settings, which=THESIS)[0]
    assert only.overall == pytest.approx(direct.overall, rel=1e-9) and math.isnan(only.total)
    only = f.evaluate(m, thetas, settings, which=BROAD)[0]
    assert only.total == pytest.approx(direct.total, rel=1e-9) and math.isnan(only.overall)
    assert f.compile_seconds("run") == 0.0  # compiled once per process


@pytest.mark.parametrize("name", sorted(CASES))
def test_a_run_a_part_at_a_time_is_the_run_in_one(name, difficult, monkeypatch):
    """The recording prepared and filtered 333 samples at a time (the state carried on), from the
    recording or its prepared measurements: every output the very same as in one part; every
    n-th sample's outputs (and the last's) are those samples' rows."""
    f = FILTERS[name]
    settings = CASES[name]["settings"](f.Settings())
    whole = f.run(difficult, settings)
    monkeypatch.setattr("host.ahrs.filter.RUN_CHUNK", 333)
    fields = ("t_s", "q", "bias", "p_diag", "nis", "nis_dof", "innovation", "log_det_s", "status")
    for parts in (f.run(difficult, settings), f.run(f.prepare_for(difficult, settings), settings)):
        for name_ in fields:
            np.testing.assert_array_equal(getattr(parts, name_), getattr(whole, name_), err_msg=name_)
        assert (parts.counters, parts.bridged_s, parts.heading_measured) == (
            whole.counters, whole.bridged_s, whole.heading_measured)
    kept = f.run(difficult, settings, every=100)
    rows = np.union1d(np.arange(0, len(difficult), 100), [len(difficult) - 1])
    np.testing.assert_array_equal(kept.rows, rows)
    for name_ in fields:
        np.testing.assert_array_equal(getattr(kept, name_), getattr(whole, name_)[rows], err_msg=name_)
    assert kept.counters == whole.counters


@pytest.mark.parametrize("name", sorted(CASES))
def test_kernel_likelihood_equals_the_batch_diagnostics(name, difficult):
    f = FILTERS[name]
    settings = CASES[name]["settings"](f.Settings())
    m = f.prepare_for(difficult, settings)
    est = f.run(m, settings)
    sums = f.kernel_sums(m, settings.tunable_vector(), settings, which=LIKELIHOOD)[0]
    assert sums.shape == (N_SUMS,) and np.isnan(sums[:N_ERRORS]).all()
    upd = np.isfinite(est.nis)
    assert sums[N_ERRORS + 1] == pytest.approx(np.sum(est.nis[upd] + est.log_det_s[upd]), rel=1e-9)
    assert sums[N_ERRORS + 2] == pytest.approx(CASES[name]["updates"](est, upd), rel=1e-12)
    rec = difficult[:]
    rec.truth_q = None  # the likelihood needs no truth
    again = f.kernel_sums(f.prepare_for(rec, settings), settings.tunable_vector(), settings, which=LIKELIHOOD)[0]
    assert again[N_ERRORS + 1] == pytest.approx(sums[N_ERRORS + 1], rel=1e-12)


@pytest.mark.parametrize("name", sorted(CASES))
def test_the_population_kernel_derives_each_set_as_the_settings_do(name):
    """A row of the kernel's coefficients is the coefficient vector of the settings with that row's
    tunables: the tuner's genes reach the step exactly as a parameter file's values do."""
    f = FILTERS[name]
    base = f.Settings()
    rng = np.random.default_rng(3)
    thetas = base.tunable_vector() * rng.uniform(0.5, 2.0, size=(5, len(f.TUNABLE)))
    population = f.COEFFICIENTS.population(base, thetas)
    for row, theta in zip(population, thetas):
        np.testing.assert_array_equal(row, f.coefficients(base.with_tunables(theta)))


@pytest.mark.parametrize("name", sorted(CASES))
def test_the_declarations_are_whole(name):
    """Every slot named once; every tunable reaches a coefficient; the counters are the state's."""
    f = FILTERS[name]
    for slots in (f.COEFFICIENTS, f.COUNTS):
        assert len(set(slots.names)) == len(slots.names)
        offsets = list(slots.at)
        assert offsets == sorted(offsets) and slots.size == offsets[-1] + slots.lengths[-1]
    assert len(f.coefficients(f.Settings())) == f.COEFFICIENTS.size
    state = f.kernels.new_state(f.coefficients(f.Settings()))
    assert state.counts.shape == (f.COUNTS.size,) and state.P.shape == (6, 6)
    coefs = f.COEFFICIENTS
    assert all(any(c.field == t.field for c in coefs.coefs) for t in f.TUNABLE)


def test_processes_that_compile_at_once_take_turns(tmp_path):
    """Filter.compile_seconds holds one_compiler's lock: a second process enters only once the
    first has left (and numba's cache holds what it compiled)."""
    what = f"{tmp_path}:run"  # a key of this test's own
    log = tmp_path / "log"
    first = subprocess.Popen([sys.executable, "-c", f"""
import pathlib, time
from host.ahrs.filter import one_compiler
log = pathlib.Path({str(log)!r})
with one_compiler({what!r}):
    log.write_text("entered ")
    time.sleep(0.5)
    log.write_text("entered left")
"""])
    while not log.exists() and first.poll() is None:
        time.sleep(0.01)
    with one_compiler(what):
        assert log.read_text() == "entered left"
    assert first.wait() == 0
