"""The magnetometer's calibration (host/ahrs/magcal.py): the sphere and ellipsoid fits against known
offsets and matrices and against scipy's geometric least squares, and the check that a fit
explains the field, on simulated recordings with a hard iron and with disturbances that no offset
fixed to the board explains."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import least_squares

from helpers import ideal_recording, make_recording
import host.ahrs.quaternion as Q
from host.ahrs.magcal import CalibrationError, field_norms, fit_ellipsoid, fit_hard_iron, fit_soft_iron, fit_sphere
from protocol.recording import MAG_FIELDS, MAG_UNITS

# a soft iron as a board's soft magnetic parts make one: symmetric, within about 10 % of the identity
SOFT = np.array([[1.08, 0.04, -0.03], [0.04, 0.95, 0.02], [-0.03, 0.02, 1.02]])
OFFSET = np.array([0.12, -0.08, 0.20])
MAGNET = np.array([0.1, 0.05, -0.15])  # gauss: a magnet beside the board


def unit_directions(n, seed=0):
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def expected_correction(S):
    """The W with det 1 that undoes S (m = S f + c): W = S^-1 det(S)^(1/3)."""
    return np.linalg.inv(S) * np.linalg.det(S) ** (1 / 3)


def test_sphere_and_ellipsoid_recover_known_ones_exactly():
    f = 0.5 * unit_directions(2000)
    centre, radius, residual, spread = fit_sphere(f + OFFSET)
    np.testing.assert_allclose(centre, OFFSET, atol=1e-12)
    assert radius == pytest.approx(0.5, abs=1e-12) and residual < 1e-12 and spread > 0.9
    centre, W, radius = fit_ellipsoid(f @ SOFT.T + OFFSET)
    np.testing.assert_allclose(centre, OFFSET, atol=1e-10)
    np.testing.assert_allclose(W, expected_correction(SOFT), atol=1e-10)
    np.testing.assert_allclose(W, W.T, atol=0)
    assert radius == pytest.approx(0.5 * np.linalg.det(SOFT) ** (1 / 3), abs=1e-10)


def test_ellipsoid_agrees_with_scipy_geometric_fit():
    rng = np.random.default_rng(3)
    m = 0.5 * unit_directions(3000, seed=3) @ SOFT.T + OFFSET + rng.normal(0, 0.002, (3000, 3))
    centre, W, radius = fit_ellipsoid(m)

    def residual(p):  # the geometric form: |W (m - c)| = 1, W symmetric
        Wp = np.array([[p[3], p[4], p[5]], [p[4], p[6], p[7]], [p[5], p[7], p[8]]])
        return np.linalg.norm((m - p[:3]) @ Wp.T, axis=1) - 1.0

    p = least_squares(residual, np.r_[m.mean(axis=0), 2, 0, 0, 2, 0, 2]).x
    Wg = np.array([[p[3], p[4], p[5]], [p[4], p[6], p[7]], [p[5], p[7], p[8]]])
    scale = np.linalg.det(Wg) ** (1 / 3)
    np.testing.assert_allclose(centre, p[:3], atol=2e-4)
    np.testing.assert_allclose(W, Wg / scale, atol=2e-3)
    assert radius == pytest.approx(1 / scale, rel=1e-3)
    # and both are near the truth, within what 2 mG of noise leaves
    np.testing.assert_allclose(W, expected_correction(SOFT), atol=5e-3)


def test_soft_iron_fit_of_a_recording_recovers_the_board_s_and_explains_it(simulated):
    rec, description = simulated("heading-wrap", 300.0, seed=2)
    hard = np.asarray(description["sensor_model"]["mag"]["hard_iron_gauss"])
    rec.mag = (rec.mag - hard) @ SOFT.T + hard
    fit = fit_soft_iron(rec)
    np.testing.assert_allclose(fit.offset_gauss, hard, atol=0.003)
    np.testing.assert_allclose(fit.matrix, expected_correction(SOFT), atol=0.01)
    eig = np.linalg.eigvalsh(SOFT)
    assert fit.axis_ratio == pytest.approx(eig[-1] / eig[0], rel=0.02)
    assert fit.check.explains and fit.check.norm_after_gauss < 0.1 * fit.check.norm_before_gauss
    corrected = fit.corrected(rec)
    norm = np.linalg.norm(corrected.mag, axis=1)
    assert norm.std() / norm.mean() < 0.02  # the sphere the fit promised
    hard_only = fit_hard_iron(rec)  # an offset alone explains less of it
    assert hard_only.residual_gauss > 2 * fit.residual_gauss


def test_a_fit_the_turns_do_not_determine_is_refused(simulated):
    rest, _ = simulated("stationary", 30.0, seed=1)  # noise in every direction, but no turns
    level_turn = ideal_recording(angles=(0.0, 0.0, 0.0), duration_s=10.0)
    level_turn.mag = Q.rotate(Q.from_euler(np.column_stack([0 * level_turn.t_s, 0 * level_turn.t_s,
                                                              level_turn.t_s])), level_turn.mag)
    for rec in (rest, level_turn):
        for fit in (fit_hard_iron, fit_soft_iron):
            with pytest.raises(CalibrationError, match="not turned through enough directions|no ellipsoid"):
                fit(rec)


def test_the_check_accepts_a_hard_iron_and_refuses_what_no_offset_explains(simulated):
    rec, description = simulated("heading-wrap", 300.0, seed=2)
    hard = np.asarray(description["sensor_model"]["mag"]["hard_iron_gauss"])
    good = fit_hard_iron(rec)
    assert good.check.explains and good.check.dip_after_deg < 0.1 * good.check.dip_before_deg
    n = len(rec)
    middle = np.zeros((n, 3))
    middle[n // 3:2 * n // 3] = MAGNET
    calibrated = rec.mag - hard
    cases = {"nothing to correct": calibrated,
             "a magnet on the board for a third of the time": calibrated + middle,
             "a magnet in the room (fixed in NED) for a third of the time":
                 calibrated + Q.rotate(Q.conjugate(rec.truth_q), middle)}
    for what, mag in cases.items():
        rec.mag = mag
        for fit in (fit_hard_iron(rec), fit_soft_iron(rec)):
            assert not fit.check.explains, (what, fit.check.line())
            assert "does not explain" in fit.check.verdict()


def test_the_field_norms_are_numpy_s_over_the_fresh_finite_samples():
    rec = make_recording(n=3000, seed=9)
    rec.mag[5] = np.nan
    rec.mag[8, 2] = np.inf
    offset = np.array([0.02, -0.05, 0.1])
    use = np.flatnonzero(rec.fresh(MAG_FIELDS) & np.isfinite(rec.mag).all(axis=1))
    assert 0 < use.size < len(rec) - 2  # stale samples (the field at half rate) and the two not finite left out
    for mag in (rec.mag, rec.mag.astype(np.float32)):
        expected = np.linalg.norm(mag[use].astype(np.float64) * MAG_UNITS[rec.mag_unit] - offset, axis=1)
        np.testing.assert_array_equal(field_norms(replace(rec, mag=mag), offset), expected)
