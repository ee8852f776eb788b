"""The MEKF's Rauch-Tung-Striebel smoother (razor-ahrs --smooth): its gain against numpy's, its
attitudes against the forward pass's and the truth, the program around it, and (with BROAD's
data) the figure it must reach against VQF's offline mode."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from firmware_emu.motion import EarthField
from firmware_emu.simulate import simulate
from helpers import REPO, ideal_recording, script
from host.ahrs import mekf
from host.ahrs.mekf import MEKF
from host.ahrs.metrics import attitude_errors

sys.path.insert(0, os.path.join(REPO, "benchmarks"))
import others  # noqa: E402

REC20 = os.path.join(REPO, "recordings", "thesis_20s.tlog")


def _spd(rng, n=6):
    a = rng.normal(size=(n, n))
    return a @ a.T + n * np.eye(n)


def test_the_gain_is_p_f_transposed_over_the_predicted_covariance():
    """The oracle: numpy's dense inverse, C = P_j F^T P_pred^-1, F = [[I, -du R], [0, e I]]."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        pf, pp = _spd(rng), _spd(rng)
        R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        du, dec = rng.uniform(0.001, 0.05), rng.uniform(0.9, 1.0)
        F = np.block([[np.eye(3), -du * R], [np.zeros((3, 3)), dec * np.eye(3)]])
        W = np.zeros((4, 6, 6))
        mekf._rts_gain(pf, pp, R, du, dec, W)
        np.testing.assert_allclose(W[1], pf @ F.T @ np.linalg.inv(pp), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("scenario", ["handheld", "heading-wrap"])
def test_smoothing_beats_the_forward_pass_on_noisy_motion(scenario, simulated):
    """With the MPU-9250's noise and a turn-on bias the smoother, seeing the whole recording, is
    more accurate in tilt than the forward pass and no less accurate in all (within 3 %), and ends
    where it ends (the last sample has no future). (Its heading is not better everywhere: on the
    hand-held motion it is 0.47 against 0.40 degrees, the forward heading-only gain being one the
    backward pass does not model, and in all 0.502 against 0.497 in this realization: the emulated
    board's timing decides the noise drawn.)"""
    rec, desc = simulated(scenario, 120.0, seed=4)
    model = desc["sensor_model"]
    settings = MEKF.Settings(declination_rad=np.radians(model["earth_field"]["declination_deg"]),
                             mag_hard_iron_gauss=tuple(model["mag"]["hard_iron_gauss"]))
    forward = MEKF.run(rec, settings)
    smoothed = MEKF.run(rec, settings, smooth=True)
    f, s = attitude_errors(forward.q, rec.truth_q), attitude_errors(smoothed.q, rec.truth_q)
    assert s.inclination < 0.8 * f.inclination and s.total < 1.03 * f.total, (f, s)
    np.testing.assert_allclose(smoothed.q[-1], forward.q[-1], atol=1e-12)
    assert smoothed.counters == forward.counters and smoothed.filter == "mekf smoother"
    np.testing.assert_array_equal(smoothed.status, forward.status)
    # the smoothed covariance is the smaller one, and the bias is the one the whole recording gives
    assert (smoothed.p_diag[len(rec) // 2] <= forward.p_diag[len(rec) // 2] + 1e-18).all()


def test_noise_free_sensors_stay_on_the_truth():
    rec = ideal_recording("heading-wrap", duration_s=60.0, field=EarthField(declination_deg=0.0))
    est = MEKF.run(rec, MEKF.Settings(declination_rad=0.0, gyro_delay_s=0.0), smooth=True)  # point samples
    assert attitude_errors(est.q, rec.truth_q).total < 0.05


def test_offline_vqf_adapter_frames():
    """The comparison's offline VQF, through its adapter, on noise-free data: within a degree."""
    rec = ideal_recording("heading-wrap", duration_s=120.0, field=EarthField(declination_deg=0.0))
    e = attitude_errors(others.vqf_offline_9d(rec), rec.truth_q, np.arange(len(rec)) > len(rec) // 2)
    assert e.total < 1.0, e


def test_razor_ahrs_smooth(tmp_path):
    out = tmp_path / "s.json"
    proc = subprocess.run(script("razor-ahrs") + [REC20, "--filter", "mekf", "--smooth", "--json", str(out),
                                                  "--estimate", str(tmp_path / "s.csv"), "--plots", str(tmp_path / "p")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    r = json.load(open(out))
    assert r["smoothed"] is True and r["filter"] == "mekf" and r["error_deg"]["total"] < 1.0
    assert "mekf smoother filter" in proc.stdout and (tmp_path / "p" / "attitude.png").exists()
    assert len(open(tmp_path / "s.csv").read().splitlines()) == 2001  # a header and every sample
    proc = subprocess.run(script("razor-ahrs") + [REC20, "--filter", "thesis", "--smooth"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2 and "the smoother is the MEKF's" in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
