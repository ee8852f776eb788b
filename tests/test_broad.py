"""BROAD import (razor-import), the score mask, BROAD's metric, and the comparison estimators'
frame conventions. Tests that need the dataset skip when ../shared/datasets/broad is absent."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import scipy.io

from helpers import REPO, ideal_recording, script
from host.ahrs.metrics import attitude_errors, broad_errors, per_sample_errors
from host.ahrs.quaternion import euler_to_q, multiply
from host.datasets import broad
from protocol import Recording
from protocol.manifest import read_manifest, score_mask

BROAD_DIR = os.path.join(os.path.dirname(REPO), "shared", "datasets", "broad")
HAVE_BROAD = os.path.isdir(BROAD_DIR) and any(f.endswith(".mat") for f in os.listdir(BROAD_DIR))
needs_broad = pytest.mark.skipif(not HAVE_BROAD, reason=f"BROAD data not found at {BROAD_DIR}")
TRIAL = os.path.join(BROAD_DIR, "01_undisturbed_slow_rotation_A.mat")

sys.path.insert(0, os.path.join(REPO, "benchmarks"))
import others  # noqa: E402


def run(args, cwd=None):
    return subprocess.run(args, capture_output=True, text=True, timeout=300, cwd=cwd)


def fake_trial(path, n=2000, rate=285.714, drop=None, keys=None):
    """A small synthetic trial in BROAD's layout: a turn about the sensor's vertical axis."""
    t = np.arange(n) / rate
    yaw = 0.5 * np.sin(0.5 * t)
    half = yaw / 2
    q_enu = np.column_stack([np.cos(half), 0 * t, 0 * t, np.sin(half)])
    if drop is not None:
        q_enu[drop] = np.nan
    movement = ((t > 1) & (t < 5)).astype(np.uint8)[:, None]
    d = {"imu_gyr": np.column_stack([0 * t, 0 * t, 0.25 * np.cos(0.5 * t)]),
         "imu_acc": np.tile([0.0, 0.0, 9.81], (n, 1)), "imu_mag": np.tile([10.0, 15.0, -40.0], (n, 1)),
         "opt_quat": q_enu, "opt_pos": np.zeros((n, 3)), "movement": movement,
         "sampling_rate": np.array([[rate]])}
    if keys is not None:
        d = {k: v for k, v in d.items() if k in keys}
    scipy.io.savemat(path, d)
    return d


@pytest.mark.slow
def test_import_round_trips_truth_frames_and_mask(tmp_path):
    src = fake_trial(tmp_path / "trial.mat", drop=slice(700, 760))
    out = tmp_path / "trial.tlog"
    proc = run(script("razor-import") + ["broad", str(tmp_path / "trial.mat"), "--out", str(out)])
    assert proc.returncode == 0, proc.stderr
    rec = Recording.from_tlog(out)
    manifest = read_manifest(tmp_path / "trial.json")
    assert len(rec) == 2000 and abs(rec.rate_hz - 285.714) < 0.01
    # truth: NaN kept as missing, the rest equal to the ENU source after conversion back (float32)
    missing = ~np.isfinite(rec.truth_q).all(axis=1)
    np.testing.assert_array_equal(missing, ~np.isfinite(src["opt_quat"]).all(axis=1))
    back = broad.truth_to_enu(rec.truth_q[~missing])
    back *= np.sign(back[:, :1]) * np.sign(src["opt_quat"][~missing][:, :1])
    np.testing.assert_allclose(back, src["opt_quat"][~missing], atol=2e-7)
    # the body frame is FRD: level and at rest z reads -g; the magnetometer in the tlog is gauss
    np.testing.assert_allclose(rec.accel[0], [0, 0, -9.81], atol=1e-5)
    np.testing.assert_allclose(rec.mag[0], np.array([10.0, -15.0, 40.0]) / 100, rtol=1e-6)
    # the truth turns body vectors into NED: gravity's specific force points up (-z in NED)
    from host.ahrs.quaternion import rotate
    up = rotate(rec.truth_q[~missing], rec.accel[~missing])
    np.testing.assert_allclose(up, np.tile([0, 0, -9.81], (up.shape[0], 1)), atol=1e-4)
    mask = score_mask(manifest, rec.time_usec)
    np.testing.assert_array_equal(mask, src["movement"][:, 0].astype(bool))
    prov = manifest["provenance"]
    assert prov["licence"] == "CC BY 4.0" and "Laidig" in prov["citation"]
    assert prov["truth_coverage"]["all"] == pytest.approx(1940 / 2000)
    assert prov["truth_coverage"]["longest_dropout_s"] == pytest.approx(60 / 285.714, rel=1e-3)
    assert manifest["site"] == {"declination_deg": 0.0}  # the truth's heading is magnetic


def test_import_reports_long_truth_dropouts_while_moving(tmp_path):
    fake_trial(tmp_path / "gappy.mat", drop=slice(400, 1000))  # 2.1 s without truth while moving
    proc = run(script("razor-import") + ["broad", str(tmp_path / "gappy.mat"), "--out", str(tmp_path / "g.tlog")])
    assert proc.returncode == 0, proc.stderr
    assert "warning" in proc.stderr and "2.1 s" in proc.stderr and "covered" in proc.stderr
    assert "truth 70.0 %" in proc.stdout


@pytest.mark.parametrize("make, message", [
    (lambda p: fake_trial(p, keys={"imu_gyr", "imu_acc", "sampling_rate"}), "missing imu_mag, opt_quat, movement"),
    (lambda p: open(p, "wb").write(open(p.parent / "good.mat", "rb").read()[:3000]), "truncated"),
    (lambda p: p.write_text("not a mat file"), "not a readable MATLAB file"),
])
def test_bad_trials_get_one_line_and_the_others_are_imported(make, message, tmp_path):
    fake_trial(tmp_path / "good.mat")
    make(tmp_path / "bad.mat")
    proc = run(script("razor-import") + ["broad", str(tmp_path / "good.mat"), str(tmp_path / "bad.mat"),
                                         "--out", str(tmp_path / "out")])
    assert proc.returncode == 2
    errors = [l for l in proc.stderr.splitlines() if "error" in l]
    assert len(errors) == 1 and message in errors[0] and "bad.mat" in errors[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert len(Recording.from_tlog(tmp_path / "out" / "good.tlog")) == 2000


def test_import_does_not_replace_without_force(tmp_path):
    fake_trial(tmp_path / "t.mat")
    argv = script("razor-import") + ["broad", str(tmp_path / "t.mat"), "--out", str(tmp_path / "t.tlog")]
    assert run(argv).returncode == 0
    before = (tmp_path / "t.tlog").read_bytes()
    proc = run(argv)
    assert proc.returncode == 2 and "--force" in proc.stderr
    assert (tmp_path / "t.tlog").read_bytes() == before
    assert run(argv + ["--force"]).returncode == 0


def test_broad_metric_on_a_hand_computed_case():
    """Estimate = truth turned 10 deg about the vertical then 5 deg about north (NED frame):
    error q_e = q_x(5) q_z(10); total 2 acos|w|, heading 2 atan|z/w|, inclination 2 acos sqrt(w^2+z^2)."""
    truth = euler_to_q(0.3, -0.2, 1.0)
    qz = np.array([math.cos(math.radians(5)), 0, 0, math.sin(math.radians(5))])
    qx = np.array([math.cos(math.radians(2.5)), math.sin(math.radians(2.5)), 0, 0])
    qe = multiply(qx, qz)
    est = multiply(qe, np.array(truth))
    # by hand: q_e = [c2.5 c5, s2.5 c5, -s2.5 s5, c2.5 s5], so heading 2 atan(tan 5) = 10 deg,
    # inclination 2 acos(c2.5) = 5 deg and total 2 acos(c2.5 c5)
    c5, s5 = math.cos(math.radians(5)), math.sin(math.radians(5))
    c25, s25 = math.cos(math.radians(2.5)), math.sin(math.radians(2.5))
    np.testing.assert_allclose(qe, [c25 * c5, s25 * c5, -s25 * s5, c25 * s5], atol=1e-15)
    expect = (2 * math.acos(c25 * c5), math.radians(10.0), math.radians(5.0))
    got = broad_errors(tuple(est), tuple(truth))
    np.testing.assert_allclose(got, expect, atol=1e-12)
    # RMSE over a mask, NaN truth ignored: errors 0 and this case on alternate samples
    q_est = np.array([truth, est, truth, est, est])
    q_ref = np.array([truth, truth, truth, truth, [np.nan] * 4])
    e = attitude_errors(q_est, q_ref, np.array([True, True, True, True, True]))
    assert e.samples == 4 and e.coverage == pytest.approx(0.8)
    assert e.total == pytest.approx(math.degrees(expect[0]) / math.sqrt(2), rel=1e-9)
    assert e.inclination == pytest.approx(math.degrees(expect[2]) / math.sqrt(2), rel=1e-9)
    err, used = per_sample_errors(q_est, q_ref, np.array([False, True, True, True, True]))
    assert used.tolist() == [False, True, True, True, False]


@pytest.mark.parametrize("name", sorted(others.ESTIMATORS))
def test_comparison_estimators_frames(name):
    """Each open estimator, through its adapter, on noise-free data with no declination (turns
    through north and tilts): within a degree of the truth once settled, about 0.2 deg; a wrong
    frame or sign is off by 90 or 180 deg."""
    from firmware_emu.motion import EarthField

    rec = ideal_recording("heading-wrap", duration_s=120.0, field=EarthField(declination_deg=0.0))
    q = others.ESTIMATORS[name](rec)
    settled = np.arange(len(rec)) > len(rec) // 2
    e = attitude_errors(q, rec.truth_q, settled)
    assert e.total < 1.0, (name, e)


@pytest.mark.broad
@needs_broad
def test_real_trial_imports_and_the_filter_scores_on_its_movement_phase(tmp_path):
    out = tmp_path / "t01.tlog"
    proc = run(script("razor-import") + ["broad", TRIAL, "--out", str(out)])
    assert proc.returncode == 0, proc.stderr
    d = scipy.io.loadmat(TRIAL)
    rec = Recording.from_tlog(out)
    assert len(rec) == d["imu_gyr"].shape[0]
    have = np.isfinite(d["opt_quat"]).all(axis=1)
    np.testing.assert_array_equal(np.isfinite(rec.truth_q).all(axis=1), have)
    back = broad.truth_to_enu(rec.truth_q[have])
    back *= np.sign(back[:, :1] * d["opt_quat"][have][:, :1])
    np.testing.assert_allclose(back, d["opt_quat"][have], atol=3e-7)
    np.testing.assert_allclose(rec.gyro, broad.sensor_to_body(d["imu_gyr"]), atol=1e-6)
    proc = run(script("razor-ahrs") + [str(out), "--json", str(tmp_path / "r.json")])
    assert proc.returncode == 0, proc.stderr
    assert "score mask" in proc.stderr
    r = json.load(open(tmp_path / "r.json"))
    assert r["samples_scored"] == int((have & d["movement"][:, 0].astype(bool)).sum())
    assert r["error_deg"]["total"] < 15  # undisturbed: about 7 deg at the nominal point; a frame error is 90 or 180


@pytest.mark.slow
@pytest.mark.broad
@needs_broad
def test_the_smoother_beats_offline_vqf_on_broad(tmp_path):
    """razor-ahrs --smooth's figure (issue 19): over the twenty trials, at the MEKF's defaults, the
    mean total error below VQF's offline mode's (its defaults) on the same movement samples."""
    from host.ahrs.mekf import MEKF
    from host.ahrs.site import recording_score_mask

    proc = run(script("razor-import") + ["broad", BROAD_DIR, "--out", str(tmp_path)])
    assert proc.returncode == 0, proc.stderr
    ours, theirs = [], []
    for path in sorted(str(p) for p in tmp_path.glob("*.tlog")):
        rec = Recording.from_tlog(path)
        mask = recording_score_mask(path, rec)
        est = MEKF.run(rec, MEKF.Settings(declination_rad=0.0), smooth=True)
        ours.append(attitude_errors(est.q, rec.truth_q, mask).total)
        theirs.append(attitude_errors(others.vqf_offline_9d(rec), rec.truth_q, mask).total)
    assert len(ours) == 20 and np.mean(ours) < np.mean(theirs), (np.mean(ours), np.mean(theirs))


@pytest.mark.broad
@needs_broad
def test_the_hard_iron_fit_of_an_attached_magnet_trial_is_not_applied(tmp_path):
    """BROAD's trial 32 carries a magnet 1 cm from the IMU for its middle minute only: an offset
    fitted to the whole recording turns the heading by tens of degrees; the check says so and
    razor-ahrs runs on the readings as they are (docs/filters.md, the magnetometer)."""
    trial = os.path.join(BROAD_DIR, "32_disturbed_attached_magnet_1cm.mat")
    out = tmp_path / "t32.tlog"
    proc = run(script("razor-import") + ["broad", trial, "--out", str(out)])
    assert proc.returncode == 0, proc.stderr
    results = {}
    for name, extra in (("raw", []), ("fit", ["--fit-hard-iron"])):
        proc = run(script("razor-ahrs") + [str(out), "--json", str(tmp_path / f"{name}.json")] + extra)
        assert proc.returncode == 0, proc.stderr
        results[name] = json.load(open(tmp_path / f"{name}.json"))
    assert "does not explain the field" in proc.stderr and ": not applied" in proc.stdout
    fit = results["fit"]["magnetometer_fit"]
    assert not fit["applied"] and fit["check"]["norm_after_gauss"] > fit["check"]["norm_before_gauss"]
    assert results["fit"]["error_deg"] == results["raw"]["error_deg"]
