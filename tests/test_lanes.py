"""The thesis EKF's population kernel, LANES parameter sets per pass over the samples
(``host.ahrs.kernels.evaluate_lanes``), against the same sets run one filter at a time (its step
with one lane, ``Filter.run``) and scored apart with numpy (its arctan2, arcsin and arccos, not
the kernel's branch-free ones; the run's own NIS and log det S): populations not a multiple of
LANES, over recordings with chart changes, tilt-only updates, non-finite gyro samples, gaps, and
sets that diverge."""

import math
import os
from dataclasses import replace

import numpy as np
import pytest

from host.ahrs import thesis_ekf
from host.ahrs.magcal import fit_hard_iron
from host.ahrs.metrics import BOTH, LIKELIHOOD, N_ERRORS
from host.ahrs.thesis_ekf import LANES, THESIS_EKF
from host.tuning.fitness import DIVERGED, fitness_from_sums
from protocol.recording import MAG_FIELDS

BROAD_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "..", "shared",
                         "datasets", "broad")
# (trial, samples): chart changes, rests; the disturbed trial before its field turns the filter
# chaotic (thousands of rejections, where the rounding decides which, and so the run)
TRIALS = (("01_undisturbed_slow_rotation_A.mat", 30000), ("04_undisturbed_slow_rotation_with_breaks_A.mat", 30000),
          ("32_disturbed_attached_magnet_1cm.mat", 10000))


def population(settings, size, seed):
    """size parameter sets: the settings', a spread of log-uniform factors 0.1-10 around them, and
    (last) one whose filter diverges: an attitude noise of 1e-12 rad and a bias walk of 1e4 rad/s."""
    base = settings.tunable_vector()
    rng = np.random.default_rng(seed)
    thetas = base * np.exp(rng.uniform(np.log(0.1), np.log(10.0), (size, base.size)))
    thetas[0] = base
    names = [t.name for t in THESIS_EKF.TUNABLE]
    for k, name in enumerate(names):
        thetas[-1, k] = 1e-12 if name.startswith("r_") else (1e4 if name.startswith("gm_sigma") else base[k])
    return thetas


def euler(q):
    w, x, y, z = q.T
    return np.stack([np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
                     np.arcsin(np.clip(2 * (w * y - z * x), -1, 1)),
                     np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))], axis=1)


def numpy_sums(q_est, q_ref):
    """The six sums of squared errors (metrics' module docstring) and the samples counted, by numpy."""
    used = np.isfinite(q_est).all(axis=1) & np.isfinite(q_ref).all(axis=1)
    q_est, q_ref = q_est[used], q_ref[used]
    d = euler(q_est) - euler(q_ref)
    d[:, 0] = (d[:, 0] + np.pi) % (2 * np.pi) - np.pi
    d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
    w, x, y, z = q_est.T
    rw, rx, ry, rz = (q_ref * [1, -1, -1, -1]).T  # q_est conj(q_ref)
    ew = w * rw - x * rx - y * ry - z * rz
    ez = w * rz + x * ry - y * rx + z * rw
    n = np.linalg.norm(np.stack([ew, w * rx + x * rw + y * rz - z * ry, w * ry - x * rz + y * rw + z * rx, ez]), axis=0)
    ew, ez = np.abs(ew) / n, np.abs(ez) / n
    broad = np.stack([2 * np.arccos(np.minimum(1, ew)), 2 * np.arctan2(ez, ew),
                      2 * np.arccos(np.minimum(1, np.hypot(ew, ez)))], axis=1)
    return np.concatenate([np.sum(d ** 2, axis=0), np.sum(broad ** 2, axis=0), [used.sum()]])


def one_at_a_time(m, rec, thetas, settings):
    """(K, 9) the kernel's sums from one run per set: the squared errors and the samples counted
    (numpy_sums), NIS + log det S over the updates and their number."""
    rows = []
    for theta in thetas:
        est = THESIS_EKF.run(m, settings.with_tunables(theta))
        upd = np.isfinite(est.nis)
        rows.append(np.concatenate([numpy_sums(est.q, rec.truth_q),
                                    [np.sum(est.nis[upd] + est.log_det_s[upd]), upd.sum()]]))
    return np.array(rows)


def check(rec, settings, size, seed=0):
    m = THESIS_EKF.prepare_for(rec, settings)
    thetas = population(settings, size, seed)
    lanes = THESIS_EKF.kernel_sums(m, thetas, settings, which=BOTH | LIKELIHOOD)
    apart = one_at_a_time(m, rec, thetas, settings)
    assert lanes.shape == apart.shape
    finite = np.isfinite(apart).all(axis=1)
    np.testing.assert_array_equal(np.isfinite(lanes).all(axis=1), finite)
    # the thesis's errors, samples, likelihood and updates to rounding; BROAD's angles (acos of
    # numbers near 1, the rounding magnified) to 1e-8
    for cols, rtol in (([0, 1, 2, N_ERRORS, N_ERRORS + 1, N_ERRORS + 2], 1e-10), ([3, 4, 5], 1e-8)):
        np.testing.assert_allclose(lanes[finite][:, cols], apart[finite][:, cols], rtol=rtol, atol=1e-300)
    assert np.all(fitness_from_sums(lanes[~finite], "rmse") == DIVERGED)
    return thetas, lanes


def test_the_kernel_runs_lanes():
    assert THESIS_EKF.kernels.evaluate.py_func.__name__.startswith("evaluate_lanes")
    assert LANES == len(thesis_ekf.LANE_TUPLE) and 13 % LANES and 11 % LANES


@pytest.mark.parametrize("scenario", ["thesis", "vehicle"])
def test_lanes_equal_one_filter_at_a_time_on_simulations(simulated, scenario):
    rec, _ = simulated(scenario, 60.0, seed=3)
    settings = replace(THESIS_EKF.Settings(), declination_rad=math.radians(5.0))
    thetas, lanes = check(rec, settings, 13)
    assert np.isfinite(lanes[:-1]).all()


def test_lanes_equal_one_filter_at_a_time_on_a_difficult_recording(simulated):
    """Heading across +-180 degrees at steep pitch (chart changes), the Earth's rate, 3 non-finite
    gyro samples, 200 samples without a fresh field (tilt-only updates), a 0.5 s gap."""
    rec, _ = simulated("heading-wrap", 40.0, seed=5)
    rec.gyro[500:503] = np.nan
    rec.fields_updated[1000:1400:2] &= ~np.uint16(MAG_FIELDS)
    keep = np.ones(len(rec), bool)
    keep[2000:2050] = False
    rec = rec[keep]
    settings = replace(THESIS_EKF.Settings(), latitude_rad=math.radians(52.0),
                       mag_hard_iron_gauss=fit_hard_iron(rec).offset_gauss)
    est = THESIS_EKF.run(rec, settings)
    c = est.counters
    assert c["chart_changes"] > 0 and c["tilt_only_updates"] >= 200 and c["gaps_bridged"] == 1
    assert c["gyro_not_finite"] == 3
    check(rec, settings, 11, seed=1)


def test_lanes_equal_one_filter_at_a_time_with_rejected_updates(simulated):
    """Sets with no measurement noise and no process noise from a certain start (1e-200: their
    squares are 0): S = 0, every update rejected, beside sets that take theirs, in one group."""
    rec, _ = simulated("vehicle", 20.0, seed=4)
    settings = replace(THESIS_EKF.Settings(), p0_attitude_rad=1e-200, p0_bias_rad_s=1e-200,
                       gyro_white_rad_s_rt_hz=(1e-200,) * 3)
    thetas = population(settings, 11, 3)
    names = [t.name for t in THESIS_EKF.TUNABLE]
    silent = [k for k, n in enumerate(names) if n.startswith(("r_", "gm_sigma"))]
    thetas[1::2, silent] = 1e-200
    for k in (1, 2):
        c = THESIS_EKF.run(rec, settings.with_tunables(thetas[k])).counters
        assert (c["update_rejected"] == c["predicted"]) == (k == 1)
    m = THESIS_EKF.prepare_for(rec, settings)
    lanes = THESIS_EKF.kernel_sums(m, thetas, settings, which=BOTH | LIKELIHOOD)
    apart = one_at_a_time(m, rec, thetas, settings)
    assert np.all(lanes[1::2, N_ERRORS + 2] == 0)
    np.testing.assert_allclose(lanes[:, :N_ERRORS + 1], apart[:, :N_ERRORS + 1], rtol=1e-8)
    np.testing.assert_allclose(lanes[::2, N_ERRORS + 1:], apart[::2, N_ERRORS + 1:], rtol=1e-10)


@pytest.mark.slow
@pytest.mark.parametrize("trial,samples", TRIALS)
def test_lanes_equal_one_filter_at_a_time_on_broad(trial, samples):
    path = os.path.join(BROAD_DIR, trial)
    if not os.path.exists(path):
        pytest.skip(f"BROAD trial not found at {path}")
    from host.datasets import broad
    rec, _ = broad.to_recording(broad.read_trial(path))
    settings = replace(THESIS_EKF.Settings(), mag_hard_iron_gauss=fit_hard_iron(rec).offset_gauss)
    check(rec[:samples], settings, 11, seed=2)
