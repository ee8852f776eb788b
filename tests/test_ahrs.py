"""The thesis EKF and its parts, against oracles: scipy's rotations, central differences, noise-free
inverse kinematics from the simulator, hand-computed metrics."""

import math
from dataclasses import replace

import numpy as np
import pytest
from numba import njit
from scipy.spatial.transform import Rotation

from firmware_emu.motion import EarthField
from helpers import ideal_recording
from host.ahrs import quaternion as Q
from host.ahrs import vecmath
from host.ahrs import thesis_ekf as te
from host.ahrs.thesis_ekf import THESIS_EKF
from host.ahrs.magcal import fit_hard_iron
from host.ahrs.measurement import HEADING, TILT, prepare
from host.ahrs.metrics import attitude_errors, per_sample_errors
from host.ahrs.settings import (DEG, TUNABLE, TUNABLE_NAMES, SettingsError, ThesisSettings,
                                read_settings, settings_from_dict, settings_toml)
from protocol.recording import MAG_FIELDS

RNG = np.random.default_rng(7)


def random_quats(n):
    q = RNG.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def same_rotation(a, b, atol=1e-12):
    """q and -q are the same rotation."""
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    return np.all(np.minimum(np.abs(a - b).max(axis=1), np.abs(a + b).max(axis=1)) < atol)


# --- quaternions ----------------------------------------------------------------------------------


def test_quaternion_operations_match_scipy():
    a, b = random_quats(200), random_quats(200)
    ra = Rotation.from_quat(a, scalar_first=True)
    rb = Rotation.from_quat(b, scalar_first=True)
    assert same_rotation(Q.multiply(a, b), (ra * rb).as_quat(scalar_first=True))
    v = RNG.normal(size=(200, 3))
    np.testing.assert_allclose(Q.rotate(a, v), ra.apply(v), atol=1e-12)
    euler = Q.to_euler(a)
    np.testing.assert_allclose(euler[:, ::-1], ra.as_euler("ZYX"), atol=1e-9)
    assert same_rotation(Q.from_euler(euler), a, atol=1e-9)
    assert same_rotation(Q.multiply(a, Q.conjugate(a)), np.tile([1.0, 0, 0, 0], (200, 1)))


@njit
def _vec_rows(which, a, b, out):
    for i in range(out.size):
        if which == 0:
            out[i] = vecmath.atan2(a[i], b[i])
        elif which == 1:
            out[i] = vecmath.asin(a[i])
        elif which == 2:
            out[i] = vecmath.acos(a[i])
        else:
            out[i] = vecmath.exp(a[i])


def _vec(which, a, b=None):
    a = np.ascontiguousarray(a, dtype=np.float64)
    out = np.empty_like(a)
    _vec_rows(which, a, a if b is None else np.ascontiguousarray(b, dtype=np.float64), out)
    return out


def _ulps(ours, ref):
    return np.abs(ours - ref) / np.spacing(np.maximum(np.abs(ref), np.finfo(float).tiny))


def test_branch_free_functions_match_numpy():
    """host.ahrs.vecmath against numpy (libm) over millions of arguments across the magnitudes, the
    octants, near-equal magnitudes (atan2's pi / 4 reduction), and the domains' ends."""
    rng = np.random.default_rng(11)
    n = 1_000_000
    y = rng.standard_normal(n) * np.exp(rng.uniform(-300, 300, n))
    x = rng.standard_normal(n) * np.exp(rng.uniform(-300, 300, n))
    near = rng.uniform(-1, 1, n)
    for a, b in ((y, x), (near, near * rng.uniform(0.3, 3.0, n) * rng.choice([-1.0, 1.0], n))):
        assert _ulps(_vec(0, a, b), np.arctan2(a, b)).max() <= 2.0
    s = np.concatenate([rng.uniform(-1, 1, n), 1 - np.exp(rng.uniform(-36, 0, 1000)), [1.0, -1.0, 0.0, -0.0]])
    s = np.concatenate([s, -s])
    assert _ulps(_vec(1, s), np.arcsin(s)).max() <= 2.0
    assert _ulps(_vec(2, s), np.arccos(s)).max() <= 2.0
    e = np.concatenate([rng.uniform(-708, 709.78, n), rng.uniform(-1e-3, 1e-3, n), [0.0, -0.0, 1.0, 709.78]])
    assert _ulps(_vec(3, e), np.exp(e)).max() <= 2.0


def test_branch_free_functions_special_values():
    """IEEE 754's signed zeros, infinities and NaN, as numpy gives them (exp: no subnormal results)."""
    special = np.array([0.0, -0.0, 1.0, -1.0, np.inf, -np.inf, np.nan, 1e-310, -1e-310, 5e-324, -5e-324,
                        1e308, -1e308])
    a, b = (g.ravel() for g in np.meshgrid(special, special))
    ours, ref = _vec(0, a, b), np.arctan2(a, b)
    same = ((ours == ref) & (np.signbit(ours) == np.signbit(ref))) | (np.isnan(ours) & np.isnan(ref))
    exact = np.isinf(a) | np.isinf(b) | (a == 0) | (b == 0) | np.isnan(a) | np.isnan(b)
    assert np.all(same[exact]) and np.all(_ulps(ours, ref)[~exact] <= 1.0)
    with np.errstate(invalid="ignore"):
        for which, f in ((1, np.arcsin), (2, np.arccos)):
            args = np.array([1.0, -1.0, 0.0, -0.0, 1.5, -1.5, np.inf, np.nan])
            np.testing.assert_array_equal(_vec(which, args), f(args))
            assert np.signbit(_vec(which, args)[3]) == np.signbit(f(args)[3])
    e = np.array([0.0, -0.0, 709.79, 1e300, np.inf, -1e300, -np.inf, np.nan])
    with np.errstate(over="ignore"):
        np.testing.assert_array_equal(_vec(3, e), np.exp(e))
    assert _vec(3, np.array([-708.5]))[0] == 0.0  # (numpy: 2.2e-308, subnormal)


def test_euler_angles_match_numpy_arctan2():
    """q_to_euler (vecmath's atan2 and asin) against the same formula with numpy's."""
    q = random_quats(100_000)
    w, x, y, z = q.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1, 1))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    np.testing.assert_allclose(Q.to_euler(q), np.stack([roll, pitch, yaw], axis=1), rtol=0, atol=2e-15)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-6, 0.01, 0.049, 0.051, 0.5, 3.1])
def test_rotation_vector_exponential_matches_scipy(angle):
    axis = RNG.normal(size=3)
    r = angle * axis / np.linalg.norm(axis)
    ours = np.array(Q.q_from_rotvec(*r))
    assert same_rotation(ours, Rotation.from_rotvec(r).as_quat(scalar_first=True), atol=2e-15)
    assert abs(np.linalg.norm(ours) - 1) < 1e-15


def test_euler_jacobian_matches_central_differences():
    h = 1e-6
    for roll, pitch, yaw in RNG.uniform([-3, -1.5, -3], [3, 1.5, 3], size=(50, 3)):
        jac = np.array(Q.euler_to_q_jacobian(roll, pitch, yaw)).reshape(3, 4).T
        num = np.empty((4, 3))
        for k in range(3):
            d = np.zeros(3)
            d[k] = h
            num[:, k] = (np.array(Q.euler_to_q(*(np.array([roll, pitch, yaw]) + d)))
                         - np.array(Q.euler_to_q(*(np.array([roll, pitch, yaw]) - d)))) / (2 * h)
        np.testing.assert_allclose(jac, num, atol=1e-9)


def test_enu_to_ned_keeps_the_body_and_swaps_the_navigation_axes():
    # body x pointing east, z up: in ENU the identity rotated to put x east is the identity itself
    q_enu = np.array([[1.0, 0, 0, 0]])
    q_ned = Q.enu_to_ned(q_enu)
    np.testing.assert_allclose(Q.rotate(q_ned, [1.0, 0, 0]), [[0, 1, 0]], atol=1e-15)  # east
    np.testing.assert_allclose(Q.rotate(q_ned, [0, 0, 1.0]), [[0, 0, -1]], atol=1e-15)  # up
    q = random_quats(50)
    v = RNG.normal(size=(50, 3))
    v_enu = Q.rotate(q, v)
    np.testing.assert_allclose(Q.rotate(Q.enu_to_ned(q), v), v_enu[:, [1, 0, 2]] * [1, 1, -1], atol=1e-12)


# --- measurement models -----------------------------------------------------------------------------


def test_measured_angles_equal_truth_with_ideal_sensors():
    field = EarthField(declination_deg=7.5)
    rec = ideal_recording("thesis", 500.0, rate_hz=5.0, field=field)
    m = prepare(rec, math.radians(field.declination_deg))
    truth = Q.to_euler(rec.truth_q)
    assert np.all(m.flags == TILT | HEADING)
    ok = np.abs(truth[:, 1]) < math.radians(85)  # away from gimbal lock, where roll means little
    np.testing.assert_allclose(m.angles[ok, :2], truth[ok, :2], atol=1e-9)
    dh = (m.angles[ok, 2] - truth[ok, 2] + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(dh, 0, atol=1e-9)
    assert same_rotation(m.z4, rec.truth_q, atol=1e-9)


def test_unusable_readings_give_no_measurement():
    rec = ideal_recording("stationary", 1.0)
    rec.accel[3] = np.nan
    rec.accel[4] = 0.0  # a zeroed sample
    rec.mag[5] = np.nan
    rec.fields_updated[6] &= ~np.uint16(MAG_FIELDS)  # stale magnetometer
    m = prepare(rec)
    assert m.flags[3] == 0 and m.flags[4] == 0
    assert m.flags[5] == TILT and m.flags[6] == TILT
    assert m.flags[7] == TILT | HEADING


# --- the filter's Jacobians -------------------------------------------------------------------------


def test_attitude_rate_is_the_quaternion_kinematics():
    for q, w in zip(random_quats(20), RNG.normal(size=(20, 3))):
        q = q * np.sign(q[0])
        expected = 0.5 * np.array(Q.q_mul(q, (0.0, *w)))
        np.testing.assert_allclose(te.attitude_rate(*q, *w), expected[1:], atol=1e-15)


def test_jacobians_match_central_differences():
    h = 1e-7

    def rate(pv, b, w):
        p0 = math.sqrt(1 - pv @ pv)
        return np.array(te.attitude_rate(p0, *pv, *(w - b)))

    for q, w in zip(random_quats(30), RNG.normal(size=(30, 3))):
        q = q * np.sign(q[0])
        if q[0] < 0.3:
            continue
        pv, b = q[1:], np.zeros(3)
        F, G = te._jacobians(*q, *w)
        F, G = np.array(F).reshape(3, 3), np.array(G).reshape(3, 3)
        num_f, num_b = np.empty((3, 3)), np.empty((3, 3))
        for k in range(3):
            d = np.zeros(3)
            d[k] = h
            num_f[:, k] = (rate(pv + d, b, w) - rate(pv - d, b, w)) / (2 * h)
            num_b[:, k] = (rate(pv, b + d, w) - rate(pv, b - d, w)) / (2 * h)
        np.testing.assert_allclose(F, num_f, atol=1e-7)
        np.testing.assert_allclose(-G, num_b, atol=1e-7)


def test_chart_jacobian_matches_central_differences():
    h = 1e-7

    def moved(D, pv):
        return np.array(Q.q_mul(D, (math.sqrt(1 - pv @ pv), *pv)))[1:]

    for D, q in zip(random_quats(30), random_quats(30)):
        q = q * np.sign(q[0])
        if q[0] < 0.3:  # the filter's chart keeps p0 >= 0.5
            continue
        J = np.array(te.chart_jacobian(tuple(D), tuple(q))).reshape(3, 3)
        num = np.empty((3, 3))
        for k in range(3):
            d = np.zeros(3)
            d[k] = h
            num[:, k] = (moved(D, q[1:] + d) - moved(D, q[1:] - d)) / (2 * h)
        np.testing.assert_allclose(J, num, atol=2e-6)


# --- the filter -------------------------------------------------------------------------------------


NOMINAL = ThesisSettings(declination_rad=math.radians(5.0))  # the simulator's field


@pytest.fixture(scope="module")
def thesis_sim(simulated):
    rec, _ = simulated("thesis", 500.0, seed=3)
    return rec


@pytest.mark.slow
def test_ideal_sensors_give_near_exact_attitude():
    rec = ideal_recording("thesis", 120.0)
    est = THESIS_EKF.run(rec, NOMINAL)
    err = attitude_errors(est.q, rec.truth_q)
    assert err.total < 0.02 and err.overall < 0.05, err


def test_thesis_simulation_nominal_point(thesis_sim):
    """Table 5-2 of the thesis, nominal design point: 0.1763 / 0.2912 / 0.6731 / 0.7543 deg. Ours on
    this trajectory and noise realisation is of the same size (docs/filters.md has the table)."""
    est = THESIS_EKF.run(thesis_sim, NOMINAL)
    err = attitude_errors(est.q, thesis_sim.truth_q)
    assert err.samples == len(thesis_sim)
    assert err.roll < 0.3 and err.pitch < 0.4 and err.heading < 1.0 and err.overall < 1.0, err
    assert est.counters["updated"] == len(thesis_sim) - 1
    assert np.isfinite(est.nis[1:]).all() and np.all(est.nis_dof[1:] == 3)


def test_hard_iron_fit_recovers_the_simulated_offset(simulated):
    rec, description = simulated("heading-wrap", 300.0, seed=2)
    fit = fit_hard_iron(rec)
    np.testing.assert_allclose(fit.offset_gauss, description["sensor_model"]["mag"]["hard_iron_gauss"],
                               atol=0.003)
    assert fit.radius_gauss == pytest.approx(0.5, rel=0.01) and fit.spread > 0.3  # refusals: test_magcal.py


def test_heading_wrap_stays_bounded(simulated):
    rec, _ = simulated("heading-wrap", 300.0, seed=2)
    settings = replace(NOMINAL, mag_hard_iron_gauss=fit_hard_iron(rec).offset_gauss)
    est = THESIS_EKF.run(rec, settings)
    err = attitude_errors(est.q, rec.truth_q)
    assert np.isfinite(est.q).all()
    assert est.counters["chart_changes"] >= 2  # it went through the thesis form's singular angle
    assert est.counters["update_rejected"] == 0
    per, used = per_sample_errors(est.q, rec.truth_q)
    assert err.overall < 1.5 and np.degrees(per[used, 3]).max() < 5.0, err


@pytest.mark.parametrize("heading_deg", [180.0, -179.99, 179.5])
def test_level_at_heading_180_is_not_singular(heading_deg):
    """The thesis's form has q0 = 0 here: level, heading +-180."""
    rec = ideal_recording(angles=(0.0, 0.0, math.radians(heading_deg)), duration_s=20.0)
    est = THESIS_EKF.run(rec, NOMINAL)
    err = attitude_errors(est.q, rec.truth_q)
    assert np.isfinite(est.q).all() and np.isfinite(est.p_diag).all()
    assert err.total < 1e-6, err
    assert np.all(np.diff(est.p_diag[1:, 3:], axis=0) <= 1e-18)  # bias variance only shrinks


def test_slow_turn_through_180_level():
    yaw = lambda t: np.radians(100.0) + np.radians(8.0) * t  # noqa: E731  (100 to 260 degrees)
    from firmware_emu.motion import Scenario, kinematics
    from protocol import Recording
    from protocol.recording import IMU_FIELDS

    sc = Scenario("turn", "level turn through 180", lambda t: (0 * t, 0 * t, yaw(t)))
    t = np.arange(2000) * 10_000
    k = kinematics(sc, t * 1e-6)
    rec = Recording(time_usec=t, gyro=k.omega_body, accel=k.specific_force, mag=k.field_body,
                    temperature=np.full(t.size, 25.0), fields_updated=np.full(t.size, IMU_FIELDS, np.uint16),
                    truth_q=k.q)
    est = THESIS_EKF.run(rec, NOMINAL)
    per, used = per_sample_errors(est.q, rec.truth_q)
    assert np.degrees(per[used, 3]).max() < 1e-4
    assert est.counters["chart_changes"] >= 1


def test_without_magnetometer_tilt_only(thesis_sim):
    rec = thesis_sim[:6000]
    rec.fields_updated = rec.fields_updated & ~np.uint16(MAG_FIELDS)
    est = THESIS_EKF.run(rec, NOMINAL)
    assert not est.heading_measured
    assert est.counters["tilt_only_updates"] + est.counters["tilt_only_skipped_near_vertical"] == len(rec) - 1
    err = attitude_errors(est.q, rec.truth_q)
    assert err.inclination < 0.5 and err.roll < 0.5 and err.pitch < 0.5, err


def test_bias_is_estimated_with_a_wide_gauss_markov_model(thesis_sim):
    """The simulator's gyro bias is [0.2, 0.4, 0.6] deg/s plus a 0.01 deg/s GM part."""
    settings = NOMINAL.with_tunables({f"gm_sigma_{a}_deg_s": 1.0 * DEG for a in "xyz"}
                                     | {f"gm_tau_{a}_s": 1e5 for a in "xyz"})
    est = THESIS_EKF.run(thesis_sim, settings)
    np.testing.assert_allclose(np.degrees(est.bias[-1]), [0.2, 0.4, 0.6], atol=0.05)
    # tilt improves; heading stays at the magnetometer's 0.5 degree misalignment
    nominal = attitude_errors(THESIS_EKF.run(thesis_sim, NOMINAL).q, thesis_sim.truth_q)
    assert attitude_errors(est.q, thesis_sim.truth_q).inclination < 0.5 * nominal.inclination


def test_earth_rate_compensation_stops_the_heading_drift():
    lat = math.radians(45.0)
    rec = ideal_recording(angles=(0.0, 0.0, math.radians(30.0)), duration_s=600.0, rate_hz=50.0, mag=False)
    w_ie = te.EARTH_RATE * np.array([math.cos(lat), 0.0, -math.sin(lat)])
    rec.gyro = Q.rotate(Q.conjugate(rec.truth_q), np.tile(w_ie, (len(rec), 1)))
    rec.mag[:] = 0.0
    drift = {}
    for name, latitude in (("off", None), ("on", lat)):
        est = THESIS_EKF.run(rec, replace(NOMINAL, latitude_rad=latitude))
        drift[name] = abs(np.degrees(Q.to_euler(est.q[-1])[2] - Q.to_euler(est.q[1])[2]))
    expected = math.degrees(te.EARTH_RATE * math.sin(lat) * 600.0)  # 1.77 degrees
    assert drift["off"] == pytest.approx(expected, rel=0.02)
    assert drift["on"] < 1e-3


def test_bad_samples_are_counted():
    rec = ideal_recording("stationary", 10.0)
    rec.gyro[10:15] = np.nan
    rec.time_usec[40] = rec.time_usec[39]  # a repeated time stamp
    rec.accel[60] = np.nan
    keep = np.ones(len(rec), bool)
    keep[100:300] = False  # 2 s gap
    rec = rec[keep]
    est = THESIS_EKF.run(rec, NOMINAL)
    c = est.counters
    assert c["gyro_not_finite"] == 5 and c["time_not_increasing"] == 1 and c["no_tilt"] == 1
    assert c["gaps_bridged"] == 1 and est.bridged_s == pytest.approx(2.01)
    assert np.isfinite(est.q).all()
    assert attitude_errors(est.q, rec.truth_q).total < 1e-3


def test_a_recording_that_starts_without_tilt_waits():
    rec = ideal_recording("stationary", 2.0)
    rec.accel[:20] = np.nan
    est = THESIS_EKF.run(rec, NOMINAL)
    assert np.isnan(est.q[:20]).all() and np.isfinite(est.q[20:]).all()
    assert est.counters["before_initialisation"] == 20


def test_declination_must_match_the_measurements():
    rec = ideal_recording("stationary", 1.0)
    m = prepare(rec, 0.0)
    with pytest.raises(ValueError, match="declination"):
        THESIS_EKF.run(m, NOMINAL)


# --- settings ---------------------------------------------------------------------------------------


def test_settings_round_trip_through_toml(tmp_path):
    s = ThesisSettings(gm_tau_s=(10.0, 200.0, 3000.0), gm_sigma_rad_s=(1e-4, 2e-4, 3e-4),
                       r_roll_rad=0.01, r_pitch_rad=0.02, r_heading_rad=0.03,
                       gyro_white_rad_s_rt_hz=(1e-4, 1e-4, 2e-4), declination_rad=0.1, latitude_rad=0.8)
    path = tmp_path / "p.toml"
    path.write_text(settings_toml(s, "a comment"))
    back = read_settings(path)
    for f in ("gm_tau_s", "gm_sigma_rad_s", "gyro_white_rad_s_rt_hz"):
        np.testing.assert_allclose(getattr(back, f), getattr(s, f), rtol=1e-12)
    for f in ("r_roll_rad", "r_pitch_rad", "r_heading_rad", "declination_rad", "latitude_rad"):
        assert getattr(back, f) == pytest.approx(getattr(s, f), rel=1e-12)


def test_reads_the_nominal_point_razor_noise_writes(tmp_path):
    from host.cli.noise import nominal_toml

    nominal = {"gm_method": "allan-fit", "gm_tau_s": [120.0, 130.0, 140.0],
               "gm_sigma_deg_s": [0.002, 0.003, 0.004], "gyro_white_deg_s_rt_hz": [0.01, 0.011, 0.012],
               "r_deg": {"roll": 0.05, "pitch": 0.06, "heading": 0.5}}
    path = tmp_path / "nominal.toml"
    path.write_text(nominal_toml(nominal, "x.tlog"))
    s = read_settings(path)
    assert s.gm_tau_s == (120.0, 130.0, 140.0)
    assert s.gm_sigma_rad_s[2] == pytest.approx(0.004 * DEG)
    assert s.r_heading_rad == pytest.approx(0.5 * DEG)
    assert s.gyro_white_rad_s_rt_hz[1] == pytest.approx(0.011 * DEG)
    assert s.declination_rad is None and s.latitude_rad is None


GOOD = {"gyro_bias": {"gm_tau_s": [100, 100, 100], "gm_sigma_deg_s": [0.01, 0.01, 0.01]},
        "measurement": {"r_roll_deg": 0.5, "r_pitch_deg": 0.5, "r_heading_deg": 0.5},
        "sensor": {"gyro_white_deg_s_rt_hz": [0.005, 0.005, 0.005]}}


@pytest.mark.parametrize("change, message", [
    (lambda d: d["measurement"].update(r_yaw_deg=1.0), "unknown key 'r_yaw_deg' in [measurement]"),
    (lambda d: d["measurement"].pop("r_pitch_deg"), "missing key 'r_pitch_deg' in [measurement]"),
    (lambda d: d.update(extra={"a": 1}), "unknown section [extra]"),
    (lambda d: d["gyro_bias"].update(gm_tau_s=[1, 2]), "gm_tau_s must be a list of 3 numbers"),
    (lambda d: d["gyro_bias"].update(gm_tau_s=[1, -2, 3]), "gm_tau_s must be positive"),
    (lambda d: d["measurement"].update(r_roll_deg="0.5"), "r_roll_deg must be a number"),
    (lambda d: d["sensor"].update(gyro_white_deg_s_rt_hz=[float("nan")] * 3), "not a finite number"),
    (lambda d: d.update(filter={"latitude_deg": 95.0}), "latitude must be within"),
])
def test_bad_parameter_files_name_the_key(change, message):
    doc = {k: dict(v) for k, v in GOOD.items()}
    change(doc)
    with pytest.raises(SettingsError) as exc:
        settings_from_dict(doc, "p.toml")
    assert message in str(exc.value) and str(exc.value).startswith("p.toml")


def test_tunables_are_named_and_map_onto_the_settings():
    assert len(TUNABLE_NAMES) == 9 == len(set(TUNABLE_NAMES))
    s = ThesisSettings()
    v = np.arange(1.0, 10.0)
    t = s.with_tunables(v)
    np.testing.assert_array_equal(t.tunable_vector(), v)
    assert t.gm_tau_s == (1.0, 2.0, 3.0) and t.r_heading_rad == 9.0
    units = s.tunables_in_units()
    assert units["gm_sigma_x_deg_s"] == pytest.approx(0.01) and units["r_roll_deg"] == pytest.approx(0.5)
    assert {x.unit for x in TUNABLE} == {"s", "deg/s", "deg"}
    with pytest.raises(SettingsError, match="unknown tunable"):
        s.with_tunables({"r_yaw_deg": 1.0})


# --- metrics ----------------------------------------------------------------------------------------


def test_metrics_on_hand_computed_cases():
    ident = np.tile([1.0, 0, 0, 0], (4, 1))
    about_z = Rotation.from_euler("z", 10, degrees=True).as_quat(scalar_first=True)
    about_x = Rotation.from_euler("x", 10, degrees=True).as_quat(scalar_first=True)
    err = attitude_errors(np.tile(about_z, (4, 1)), ident)
    assert err.heading == pytest.approx(10) and err.heading_broad == pytest.approx(10)
    assert err.total == pytest.approx(10) and err.inclination == pytest.approx(0, abs=1e-6)
    assert err.roll == pytest.approx(0, abs=1e-9) and err.overall == pytest.approx(10)
    err = attitude_errors(np.tile(about_x, (4, 1)), ident)
    assert err.inclination == pytest.approx(10) and err.heading_broad == pytest.approx(0, abs=1e-6)
    assert err.roll == pytest.approx(10)
    # heading wraps: 179 against -179 is 2 degrees
    a = Q.from_euler([[0, 0, math.radians(179)]])
    b = Q.from_euler([[0, 0, math.radians(-179)]])
    assert attitude_errors(a, b).heading == pytest.approx(2.0)
    # RMSE over two samples of 3 and 4 degrees heading error; NaN truth and the mask leave samples out
    est = Q.from_euler(np.radians([[0, 0, 3], [0, 0, 4], [0, 0, 50], [0, 0, 60]]))
    ref = np.tile([1.0, 0, 0, 0], (4, 1))
    ref[3] = np.nan
    err = attitude_errors(est, ref, mask=[True, True, False, True])
    assert err.heading == pytest.approx(math.sqrt((9 + 16) / 2)) and err.samples == 2
    assert err.coverage == pytest.approx(2 / 3)


def test_broad_angles_do_not_depend_on_enu_or_ned():
    est, ref = random_quats(100), random_quats(100)
    a = attitude_errors(est, ref)
    b = attitude_errors(Q.enu_to_ned(est), Q.enu_to_ned(ref))
    assert a.total == pytest.approx(b.total) and a.heading_broad == pytest.approx(b.heading_broad)
    assert a.inclination == pytest.approx(b.inclination)
