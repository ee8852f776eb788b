"""The MEKF (host/ahrs/mekf.py): its entry points agree, noise-free sensors as the oracle, no
singular attitude, disturbances handled, and its settings; the tools run it by default."""

import json
import math
import os
import subprocess
from dataclasses import replace

import numpy as np
import pytest

from firmware_emu.motion import EarthField
from firmware_emu.simulate import simulate
from helpers import REPO, ideal_recording, script
from host.ahrs import FILTERS
from host.ahrs.mekf import MEKF
from host.ahrs.estimate import ACCEL_UPDATE, INITIALISED, MAG_REJECTED, MAG_UPDATE, PREDICTED, STATUS
from host.ahrs.metrics import attitude_errors
from host.ahrs.quaternion import rotate
from host.ahrs.settings import MekfSettings, SettingsError, settings_from_dict, settings_toml
from host.tuning.space import rest_accel_floor
from protocol import Recording

DEG = math.pi / 180
NO_DECL = EarthField(declination_deg=0.0)
S0 = MekfSettings(declination_rad=0.0, gyro_delay_s=0.0)  # ideal sensors sample the rate at its instant


def settled(rec, after=0.3):
    return np.arange(len(rec)) > after * len(rec)


@pytest.mark.parametrize("scenario", ["thesis", "heading-wrap"])
def test_noise_free_sensors_give_the_truth(scenario):
    rec = ideal_recording(scenario, duration_s=120.0, field=NO_DECL)
    est = MEKF.run(rec, S0)
    e = attitude_errors(est.q, rec.truth_q, settled(rec, 0.05))
    assert e.total < 0.01, e
    np.testing.assert_allclose(est.bias[-1], 0.0, atol=1e-4)


@pytest.mark.parametrize("delay_ms", [5.0, 12.0])
def test_the_gyro_delay_is_compensated(delay_ms):
    """A filtered gyro lags the rate: its samples are the rate delay_ms before their stamps (the
    other sensors exact). Told the delay, the MEKF integrates the rate at each step's middle: the
    truth again; taken for point samples (the trapezoid), it lags the truth."""
    from firmware_emu.motion import SCENARIOS, kinematics

    rec = ideal_recording("thesis", duration_s=120.0, field=NO_DECL)
    rec.gyro = kinematics(SCENARIOS["thesis"], rec.t_s - delay_ms * 1e-3, NO_DECL).omega_body
    told = attitude_errors(MEKF.run(rec, replace(S0, gyro_delay_s=delay_ms * 1e-3)).q, rec.truth_q, settled(rec, 0.05))
    point = attitude_errors(MEKF.run(rec, S0).q, rec.truth_q, settled(rec, 0.05))
    assert told.total < 0.01 and point.total > 0.05, (told, point)
    with pytest.raises(SettingsError, match="gyro_delay_s"):
        MekfSettings(gyro_delay_s=-0.001)


def test_a_constant_gyro_bias_is_estimated():
    rec = ideal_recording("heading-wrap", duration_s=300.0, field=NO_DECL)
    bias = np.radians([0.3, -0.2, 0.5])
    rec.gyro = rec.gyro + bias
    est = MEKF.run(rec, S0)
    np.testing.assert_allclose(np.degrees(est.bias[-3000:].mean(axis=0)), np.degrees(bias), atol=0.03)
    assert attitude_errors(est.q, rec.truth_q, settled(rec)).total < 0.3


@pytest.mark.parametrize("angles_deg", [(0, 90, 0), (0, -90, 40), (180, 0, 180), (179.9, 89.9, -179.9),
                                        (-120, 60, 90)])
def test_no_attitude_is_singular(angles_deg):
    rec = ideal_recording(angles=tuple(np.radians(angles_deg)), duration_s=20.0, field=NO_DECL)
    est = MEKF.run(rec, S0)
    assert np.isfinite(est.q).all()
    assert attitude_errors(est.q, rec.truth_q).total < 0.01


def test_tumbling_through_every_attitude():
    """Fast turns about all three axes, through pitch +-90 and roll 180 again and again."""
    from firmware_emu.motion import Scenario, kinematics
    from protocol import Recording
    from protocol.recording import IMU_FIELDS

    def tumble(t):
        return 2.0 * np.sin(0.7 * t), 1.6 * np.sin(0.45 * t + 0.3), 3.0 * np.sin(0.33 * t)
    n = 6000
    t_usec = np.round(np.arange(n) * 1e4).astype(np.int64)
    k = kinematics(Scenario("tumble", "tumbling", tumble), t_usec * 1e-6, NO_DECL)
    rec = Recording(time_usec=t_usec, gyro=k.omega_body, accel=k.specific_force, mag=k.field_body,
                    temperature=np.full(n, 25.0), fields_updated=np.full(n, IMU_FIELDS, np.uint16),
                    truth_q=k.q)
    est = MEKF.run(rec, S0)
    assert attitude_errors(est.q, rec.truth_q).total < 0.05


def _with_magnet(rec, start_s, stop_s, field_ned_gauss):
    """A magnet beside the board between start and stop: a field offset fixed in NED."""
    out = rec[np.arange(len(rec))]
    t = out.t_s
    near = (t >= start_s) & (t < stop_s)
    from host.ahrs.quaternion import conjugate
    out.mag[near] += rotate(conjugate(out.truth_q[near]), np.tile(field_ned_gauss, (near.sum(), 1)))
    return out, near


def test_a_magnetic_disturbance_cannot_tilt_the_estimate_and_is_rejected():
    rec = ideal_recording("heading-wrap", duration_s=120.0, field=NO_DECL)
    rec.gyro = rec.gyro + np.radians([0.0, 0.0, 0.05])
    disturbed, near = _with_magnet(rec, 40.0, 55.0, [0.0, 0.25, 0.1])
    est = MEKF.run(disturbed, S0)
    e = attitude_errors(est.q, rec.truth_q, near)
    assert e.inclination < 0.05  # tilt untouched by the magnet
    assert e.heading_broad < 1.0 and est.counters["mag_rejected_norm"] + est.counters["mag_rejected_dip"] > 1000
    gullible = MEKF.run(disturbed, replace(S0, mag_norm_gate=10.0, mag_dip_gate_rad=3.0))
    g = attitude_errors(gullible.q, rec.truth_q, near)
    assert g.heading_broad > 5 * e.heading_broad
    assert g.inclination < 0.05  # even a filter that takes the disturbed field is not tilted by it
    after = (rec.t_s > 70.0)
    assert attitude_errors(est.q, rec.truth_q, after).total < 0.1  # recovered
    # the status bits say the same, sample by sample: rejected within the magnet's interval only
    rejected = (est.status & MAG_REJECTED) != 0
    assert rejected[near].mean() > 0.5 and not rejected[~near & (rec.t_s < 40.0)].any()
    assert not (est.status[rejected] & MAG_UPDATE).any()


def test_after_a_gap_the_attitude_is_taken_anew():
    """A 3 s gap (a USB hiccup, a logger stall) while the hand-held board turns: the attitude after
    it comes from the sensors, not from where it was before the gap (which was 159 degrees off and
    took a minute to recover at 3 sigma per update)."""
    rec, desc = simulate("handheld", 60.0, seed=2)
    keep = np.ones(len(rec), bool)
    keep[2000:2300] = False
    gap = rec[np.flatnonzero(keep)]
    model = desc["sensor_model"]
    settings = replace(S0, declination_rad=math.radians(model["earth_field"]["declination_deg"]),
                       mag_hard_iron_gauss=tuple(model["mag"]["hard_iron_gauss"]))
    est = MEKF.run(gap, settings)
    assert est.counters["gaps_bridged"] == 1
    after = (gap.t_s > gap.t_s[2000]) & (gap.t_s < gap.t_s[2000] + 1.0)
    assert attitude_errors(est.q, gap.truth_q, after).total < 3.0
    whole = attitude_errors(MEKF.run(rec, settings).q, rec.truth_q).total
    assert attitude_errors(est.q, gap.truth_q).total < 1.5 * whole


def test_one_status_table_for_both_filters():
    bits = list(STATUS.values())
    assert len(set(bits)) == len(bits) and all(b > 0 and b & (b - 1) == 0 for b in bits)
    rec = ideal_recording("heading-wrap", duration_s=20.0, field=NO_DECL)
    every = 0
    for name, module in FILTERS.items():
        est = module.run(rec, module.Settings())
        used = np.bitwise_or.reduce(est.status.astype(np.int64))
        assert used & ~sum(bits) == 0, name  # no bit outside the table
        assert est.status[0] == INITIALISED and (est.status[1:] & PREDICTED).all()
        assert ((est.status & (ACCEL_UPDATE | MAG_UPDATE)) != 0).sum() > len(rec) / 10, name
        every |= used
    assert every & ACCEL_UPDATE and every & MAG_UPDATE


def test_linear_acceleration_is_averaged_out_of_the_tilt():
    """Hard pushes back and forth (8 and 6 m/s^2, about 1 Hz) on a level board whose gyro bias
    steps when they start: the raw specific force is far from g most of the time (a gate on it
    leaves the tilt to the biased gyro), its low-passed version in NED is not."""
    rec = ideal_recording(angles=(0.0, 0.0, 0.3), duration_s=60.0, field=NO_DECL)
    t = rec.t_s
    push = np.zeros((len(rec), 3))
    push[:, 0] = 8.0 * np.sin(2 * np.pi * t) * (t > 10)
    push[:, 1] = 6.0 * np.sin(2 * np.pi * 0.7 * t) * (t > 10)
    from host.ahrs.quaternion import conjugate
    rec.accel = rec.accel + rotate(conjugate(rec.truth_q), push)  # f = R^T (a - g)
    rec.gyro = rec.gyro + np.radians([0.3, -0.3, 0.0]) * (t[:, None] > 10)
    est = MEKF.run(rec, S0)
    raw = MEKF.run(rec, replace(S0, accel_tau_s=1e-3))  # the force taken as it comes
    e, e_raw = (attitude_errors(x.q, rec.truth_q, t > 15) for x in (est, raw))
    assert raw.counters["accel_skipped_motion"] > 2000 and est.counters["accel_skipped_motion"] == 0
    assert e.inclination < 0.5 * e_raw.inclination


def _simulated(scenario, duration_s, seed):
    """razor-sim's recording, the MEKF's defaults with its site (declination, hard iron), its
    sensor model, and the samples after the first 30 s."""
    rec, desc = simulate(scenario, duration_s, seed=seed)
    model = desc["sensor_model"]
    settings = MekfSettings(declination_rad=math.radians(model["earth_field"]["declination_deg"]),
                            mag_hard_iron_gauss=tuple(model["mag"]["hard_iron_gauss"]))
    return rec, settings, model, rec.t_s - rec.t_s[0] > 30


def test_sustained_accelerations_do_not_teach_the_bias():
    """A board on a cart (razor-sim cart: accelerations lasting 2 to 20 s, braking, turns in
    place; the MPU-9250's noise and a turn-on bias): the low-passed force tilts while the cart
    speeds up, but it teaches the bias only when it looks like gravity alone, so the bias stays
    where the rests put it and the heading holds. Taught by any force (``accel_still_dev`` 100 g),
    the bias takes the accelerations' tilt and the heading is lost."""
    rec, settings, model, later = _simulated("cart", 276.0, 1)
    est = MEKF.run(rec, settings)
    e = attitude_errors(est.q, rec.truth_q, later)
    assert e.total < 2.5 and est.counters["accel_bias_protected"] > 0.5 * est.counters["accel_updates"], e
    bias = np.degrees(est.bias[later] - np.array(model["gyro"]["bias"]))
    assert np.abs(bias).max() < 0.3, np.abs(bias).max(axis=0)
    unguarded = MEKF.run(rec, replace(settings, accel_still_dev=100.0))
    assert attitude_errors(unguarded.q, rec.truth_q, later).total > 10 * e.total


def test_a_sustained_acceleration_is_rejected_and_taken_back():
    """A car (razor-sim vehicle: turns and speed changes lasting seconds, up to 0.8 g): the
    low-passed force departs from its slow average, so it is rejected and the average nearer the
    predicted vertical measured; the inclination error is then at most three quarters of what it
    is with the rejection switched off (accel_reject_rad 2, a chord no two unit vectors exceed), and
    the total error lower. On a hand-held board's
    motion the two averages agree and nothing is rejected. A 5 s push of 0.3 g on a still board
    is rejected while it lasts (the tilt error under 0.7 of what it is without), and the force is taken
    back once the two averages have agreed for accel_recover_s."""
    rec, settings, _, later = _simulated("vehicle", 180.0, 4)
    est = MEKF.run(rec, settings)
    off = MEKF.run(rec, replace(settings, accel_reject_rad=2.0))
    e, e_off = (attitude_errors(x.q, rec.truth_q, later) for x in (est, off))
    assert off.counters["accel_rejected"] == 0
    assert est.counters["accel_rejected"] > 0.5 * est.counters["accel_updates"]
    assert e.inclination < 0.75 * e_off.inclination and e.total < e_off.total, (e, e_off)

    hand, hand_settings, _, _ = _simulated("handheld", 120.0, 4)
    assert MEKF.run(hand, hand_settings).counters["accel_rejected"] == 0

    push = ideal_recording(angles=(0.0, 0.0, 0.3), duration_s=100.0, field=NO_DECL)
    t = push.t_s
    a = np.where((t > 20) & (t < 25), 3.0, 0.0)  # m/s^2, forward
    push.accel = push.accel + np.stack([a, 0 * a, 0 * a], axis=1)
    during = (t > 20) & (t < 30)
    runs = [MEKF.run(push[:n], s) for n, s in ((2000, S0), (6000, S0), (10000, S0),
                                              (10000, replace(S0, accel_reject_rad=2.0)))]
    before, by_60, by_100, unguarded = (r.counters["accel_rejected"] for r in runs)
    assert before == 0 and by_60 > 0 and by_100 == by_60  # rejected in the push, taken back after it
    e_push, e_unguarded = (attitude_errors(r.q, push.truth_q, during).inclination for r in runs[2:])
    assert unguarded == 0 and e_push < 0.7 * e_unguarded, (e_push, e_unguarded)


@pytest.mark.parametrize("seed", [1, 6])
def test_a_wrong_bias_does_not_lock_itself_in(seed):
    """razor-sim heading-wrap (turns through 75 deg of pitch, no linear acceleration): on these
    seeds the first seconds teach a z bias about 1.5 deg/s wrong, whose tilt error, turning with
    the motion, looks like an acceleration to every test that sees the force through the estimate
    (stillness, the residual, the sustained acceleration's), so the bias stopped its own correction
    for the whole run (8.1 and 6.1 deg). The force has kept gravity's size, which the estimate
    plays no part in: after GRAVITY_NORM_S of it, it is taken as gravity, and the bias is found."""
    rec, settings, model, _ = _simulated("heading-wrap", 300.0, seed)
    est = MEKF.run(rec, settings)
    last = rec.t_s - rec.t_s[0] > 150
    assert attitude_errors(est.q, rec.truth_q, last).total < 1.0
    error = np.degrees(est.bias[-1] - np.array(model["gyro"]["bias"]))
    assert np.abs(error).max() < 0.1, error
    assert est.counters["accel_bias_protected"] < 0.5 * est.counters["accel_updates"]


def test_rest_sharpens_the_bias():
    """A board at rest with a gyro bias and noise: the rest detector measures the bias within
    0.02 deg/s in 10 s; without it (an accelerometer threshold of 0: never at rest; the gyro's
    threshold alone is widened by the bias's own uncertainty) only the field's witness teaches the
    heading axis's bias, a window a second, and it is still further off at the end."""
    rec = ideal_recording(angles=(0.2, -0.1, 1.0), duration_s=30.0, field=NO_DECL)
    rng = np.random.default_rng(2)
    bias = np.radians([0.3, -0.2, 0.5])
    rec.gyro = rec.gyro + bias + rng.normal(0, 0.05 * DEG, rec.gyro.shape)
    rec.accel = rec.accel + rng.normal(0, 0.02, rec.accel.shape)
    est = MEKF.run(rec, S0)
    lazy = MEKF.run(rec, replace(S0, rest_accel=1e-9))
    assert est.counters["rest_updates"] > 2500 and lazy.counters["rest_updates"] == 0
    np.testing.assert_allclose(np.degrees(est.bias[1000:]), np.degrees(np.tile(bias, (2000, 1))), atol=0.02)
    assert abs(np.degrees(lazy.bias[-1, 2] - bias[2])) > 2 * abs(np.degrees(est.bias[-1, 2] - bias[2]))
    assert lazy.counters["witness_updates"] > 25


def test_settings_round_trip_and_bad_keys(tmp_path):
    s = MekfSettings(accel_sigma_rad=0.7 * DEG, mag_hard_iron_gauss=(0.1, -0.2, 0.05), declination_rad=3 * DEG)
    path = tmp_path / "m.toml"
    path.write_text(settings_toml(s, "a comment"))
    back = MEKF.read_settings(path)
    np.testing.assert_allclose(back.tunable_vector(), s.tunable_vector(), rtol=1e-12)
    assert back == s
    assert set(s.tunables_in_units()) == {t.name for t in MEKF.TUNABLE} and len(MEKF.TUNABLE) == 12
    with pytest.raises(SettingsError, match="unknown key 'r_roll_deg'"):
        settings_from_dict({"accelerometer": {"r_roll_deg": 1.0}}, "m.toml", MekfSettings)
    with pytest.raises(SettingsError, match="accel_gate must be positive"):
        MekfSettings(accel_gate=0.0)
    with pytest.raises(SettingsError, match="accel_reject_rad must be positive"):
        MekfSettings(accel_reject_rad=-1.0)
    with pytest.raises(SettingsError, match="accel_recover_s must be positive"):
        MekfSettings(accel_recover_s=float("nan"))
    assert FILTERS["mekf"] is MEKF and MEKF.Settings is MekfSettings


@pytest.mark.slow
def test_the_tools_select_it(tmp_path):
    rec20 = os.path.join(REPO, "recordings", "thesis_20s.tlog")
    proc = subprocess.run(script("razor-ahrs") + [rec20, "--filter", "mekf", "--json", str(tmp_path / "a.json")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    r = json.load(open(tmp_path / "a.json"))
    assert r["filter"] == "mekf" and r["error_deg"]["total"] < 2.0
    c = r["counters"]  # the MEKF's own counters, in a line as in the JSON
    assert (f"updates: accelerometer {c['accel_updates']:,} ({c['accel_skipped_motion']:,} skipped in motion, "
            f"{c['accel_rejected']:,} rejected in a sustained acceleration, {c['accel_bias_protected']:,} kept "
            f"from the bias), magnetometer {c['mag_updates']:,} (rejected {c['mag_rejected_norm']:,} by norm") in proc.stdout
    assert c["accel_updates"] > 1000 and f"rest {c['rest_updates']:,}" in proc.stdout
    noise = tmp_path / "noise.json"  # an accelerometer so noisy that the rest threshold would need more than its limit
    noise.write_text(json.dumps({"rate_hz": 1000.0,
                                 "gyro": {a: {"white_noise_rad_s_rt_hz": math.radians(0.005), "gm_sigma_deg_s": None}
                                          for a in "xyz"},
                                 "accel": {a: {"white_noise_m_s2_rt_hz": 0.015} for a in "xyz"}}))
    proc = subprocess.run(script("razor-tune") + [rec20, "--filter", "mekf", "--fitness", "broad", "--doe",
                                                  "--noise", str(noise), "--pop", "8", "--gens", "2",
                                                  "--out", str(tmp_path / "t")],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    rate = Recording.from_tlog(rec20).rate_hz  # 100 Hz on the emulated chip's own clock
    floor = rest_accel_floor(0.015 * math.sqrt(rate), rate, MekfSettings.rest_time_s)  # at the recording's rate
    limit = next(x for x in MEKF.TUNABLE if x.name == "rest_accel").limits[1]
    assert floor > limit and f"rest_accel would need at least {floor:.3g}, beyond its limit {limit:g}" in proc.stderr
    assert "noise floor: " in proc.stderr and f"rest_accel {limit:.3g}" in proc.stderr, proc.stderr
    tuned = MEKF.read_settings(tmp_path / "t" / "tuned.toml")
    t = json.load(open(tmp_path / "t" / "tune.json"))
    assert t["filter"] == "mekf" and set(t["doe"]["effects"]) == {x.name for x in MEKF.TUNABLE}
    assert t["best"]["fitness"] <= t["nominal"]["fitness"] + 1e-9
    assert tuned.tunables_in_units() == pytest.approx(t["best"]["params"])
    assert t["bounds"]["GA"]["rest_accel"] == pytest.approx([limit, limit]) and tuned.rest_accel == pytest.approx(limit)
    proc = subprocess.run(script("razor-view") + [rec20, "--filter", "mekf", "--save", str(tmp_path / "v.rrd")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and (tmp_path / "v.rrd").stat().st_size > 100_000, proc.stderr
    proc = subprocess.run(script("razor-ahrs") + [rec20, "--filter", "mekf", "--latitude", "45"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "no Earth-rate compensation" in proc.stderr
    proc = subprocess.run(script("razor-ahrs") + [rec20, "--filter", "mekf", "--params",
                                                  os.path.join(REPO, "recordings", "thesis_20s.json")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr


def test_a_turning_board_is_never_at_rest():
    """A board turning steadily at 2.5 deg/s, quiet sensors, a 1 deg/s turn-on bias not yet known: with the
    rest threshold at its upper limit (1 deg/s) no sample is taken for rest, so the turn never becomes
    "bias"; at 0.2 deg/s the board on the bench next to it is at rest within seconds."""
    def yaw(t):
        z = np.zeros_like(t)
        return z + 0.1, z - 0.05, np.radians(2.5) * t

    from firmware_emu.motion import Scenario, kinematics

    t = np.arange(0, 60.0, 0.01)
    k = kinematics(Scenario("turn", "a slow steady turn", yaw), t, NO_DECL)
    rng = np.random.default_rng(3)
    fields = np.full(len(t), 0xFFFF, np.uint16)
    from protocol import Recording

    limit = next(x for x in MEKF.TUNABLE if x.name == "rest_gyro_deg_s").limits[1]
    s = replace(S0, rest_gyro_rad_s=math.radians(limit))
    turning = Recording(time_usec=np.round(t * 1e6).astype(np.int64),
                        gyro=k.omega_body + np.radians([0.6, -0.5, 0.55]) + rng.normal(0, 0.01 * DEG, (len(t), 3)),
                        accel=k.specific_force, mag=k.field_body, temperature=np.full(len(t), 25.0),
                        fields_updated=fields, truth_q=k.q)
    assert MEKF.run(turning, s).counters["rest_updates"] == 0
    still = ideal_recording(angles=(0.1, -0.05, 0.0), duration_s=60.0, field=NO_DECL)
    still.gyro = still.gyro + np.radians([0.6, -0.5, 0.55])
    assert MEKF.run(still, s).counters["rest_updates"] > 3000


# --- what teaches the bias comes from outside the estimate -------------------------------------

def _steady_turn(rate_deg_s, duration_s, mag=True):
    """A board a little off level turning steadily about the vertical, noise-free."""
    from firmware_emu.motion import Scenario

    def angles(t):
        z = np.zeros_like(t)
        return z + 0.02, z - 0.01, 0.5 + math.radians(rate_deg_s) * t

    return ideal_recording(Scenario("turn", "a steady turn", angles), duration_s=duration_s, field=NO_DECL, mag=mag)


def test_a_bias_that_cancels_a_steady_turn_is_not_rest():
    """A board turning at 3 deg/s whose gyro's bias cancels the turn: the gyro reads nothing but
    its noise. Without a field, a rest test through the estimate (the low-passed gyro less a bias of
    0) takes that for rest and teaches the bias 0. With one, the field turns in the body frame, so
    it is not rest, and the witness (the field's rotation against the bias-corrected gyro) finds
    the bias: the heading follows the turn."""
    rng = np.random.default_rng(5)
    runs = []
    for field in (True, False):
        rec = _steady_turn(3.0, 120.0, mag=field)
        bias = -rec.gyro.mean(axis=0)
        rec.gyro = rec.gyro + bias + rng.normal(0, 0.02 * DEG, rec.gyro.shape)
        assert np.abs(np.degrees(rec.gyro)).max() < 0.2  # the gyro sees no turn
        runs.append((rec, bias, MEKF.run(rec, S0)))
    (rec, bias, est), (_, _, blind) = runs
    assert est.counters["rest_updates"] == 0 and est.counters["witness_updates"] > 100
    np.testing.assert_allclose(np.degrees(est.bias[-1]), np.degrees(bias), atol=0.05)
    assert attitude_errors(est.q, rec.truth_q, rec.t_s > 60).total < 0.5
    assert blind.counters["rest_updates"] > 5000 and abs(np.degrees(blind.bias[-1, 2])) < 0.2


def test_the_bias_is_held_within_its_bound_and_stays_uncertain_there():
    """Told the gyro's bias can be at most 0.2 deg/s (``bias_bound_rad_s``), a gyro whose x bias is
    0.6 deg/s gets an estimate held at the bound, counted, whose variance stays at least the
    excess's square (it is not sure of a value the data keep pushing past), while the other axes
    are learned as usual."""
    rec = ideal_recording("heading-wrap", duration_s=120.0, field=NO_DECL)
    bias = np.radians([0.6, -0.1, 0.05])
    rec.gyro = rec.gyro + bias
    est = MEKF.run(rec, replace(S0, bias_bound_rad_s=0.2 * DEG))
    assert np.abs(est.bias).max() <= 0.2 * DEG * (1 + 1e-12)
    assert est.counters["bias_bounded"] > 100
    np.testing.assert_allclose(np.degrees(est.bias[-1, 1:]), np.degrees(bias[1:]), atol=0.05)
    sd = np.degrees(np.sqrt(est.p_diag[-1, 3:]))
    assert sd[0] > 5 * max(sd[1], sd[2]), sd
    free = MEKF.run(rec, S0)  # the datasheet's bound (5 deg/s): nothing held
    assert free.counters["bias_bounded"] == 0
    np.testing.assert_allclose(np.degrees(free.bias[-1]), np.degrees(bias), atol=0.05)


def test_a_heading_that_keeps_disagreeing_is_taken_anew():
    """The field turns by 60 degrees in NED after a minute, keeping its norm and dip (a board
    carried to another place, a compass swung): no gate rejects it, and its heading disagrees with
    the gyro's for good, its innovation clipped at every update. After REOPEN_S of that the
    heading is taken from the field and the bias re-opened, instead of the field being clipped for
    ever: within 15 s the estimate is where the new field puts it."""
    from host.ahrs.mekf import REOPEN_S
    from host.ahrs.quaternion import multiply

    rec = ideal_recording("heading-wrap", duration_s=150.0, field=NO_DECL)
    turned = ideal_recording("heading-wrap", duration_s=150.0, field=EarthField(declination_deg=60.0))
    late = rec.t_s >= 60.0
    rec.mag[late] = turned.mag[late]
    est = MEKF.run(rec, S0)
    assert est.counters["heading_reacquired"] == 1
    assert est.counters["mag_rejected_norm"] + est.counters["mag_rejected_dip"] == 0
    assert 100 * REOPEN_S <= est.counters["mag_innovation_clipped"] < 100 * (REOPEN_S + 1)
    where = multiply(np.array([math.cos(-30 * DEG), 0.0, 0.0, math.sin(-30 * DEG)]), rec.truth_q)
    assert attitude_errors(est.q, where, rec.t_s > 75).total < 0.1
    assert attitude_errors(est.q, rec.truth_q, rec.t_s < 60).total < 0.05


def test_the_heading_trust_is_learned_from_the_recording():
    """The heading's variance is mag_sigma_deg's scaled by what its innovations say (their NIS),
    never below it: a clean field keeps mag_sigma_deg's trust, a field whose heading jitters by 8
    degrees (turned about the vertical: its norm and dip unchanged) is trusted less."""
    from scipy.spatial.transform import Rotation

    clean = ideal_recording("heading-wrap", duration_s=120.0, field=NO_DECL)
    noisy = ideal_recording("heading-wrap", duration_s=120.0, field=NO_DECL)
    rng = np.random.default_rng(8)
    body = Rotation.from_quat(noisy.truth_q, scalar_first=True)
    jitter = Rotation.from_rotvec(np.outer(rng.normal(0, 8 * DEG, len(noisy)), [0.0, 0.0, 1.0]))
    noisy.mag = body.inv().apply(jitter.apply(body.apply(noisy.mag)))
    a, b = (MEKF.run(r, S0).counters for r in (clean, noisy))
    assert a["mag_trusted_less"] == 0
    assert b["mag_trusted_less"] > 0.5 * b["mag_updates"]


@pytest.mark.parametrize("scenario", ["weaving", "curves", "turntable"])
def test_motion_that_fooled_the_bias_keeps_it(scenario):
    """razor-sim weaving (a car at walking pace turning +-29 deg/s every 10-15 s: a force of
    gravity's size that is not gravity's direction; the MEKF's bias learned -28 deg/s there before
    the witness), curves (steady curves of 17-33 deg/s) and turntable (10-30 deg/s), a new
    power-on's bias (seed 7, a seed the model's choices never saw): the final bias within 0.3
    deg/s of the truth and the total error below the thesis EKF's."""
    from firmware_emu.simulate import sensor_model
    from host.ahrs.site import emulator_gyro_bias

    model = sensor_model(scenario, turn_on_bias_deg_s=1.0, seed=7)
    rec, desc = simulate(scenario, 300.0, seed=7, model=model)
    site = desc["sensor_model"]
    settings = MekfSettings(declination_rad=math.radians(site["earth_field"]["declination_deg"]),
                            mag_hard_iron_gauss=tuple(site["mag"]["hard_iron_gauss"]))
    later = rec.t_s - rec.t_s[0] > 30
    est = MEKF.run(rec, settings)
    truth = emulator_gyro_bias(desc, rec.temperature[-1:]).rad_s[0]
    assert np.abs(np.degrees(est.bias[-1] - truth)).max() < 0.3
    thesis = FILTERS["thesis"]
    other = thesis.run(rec, replace(thesis.Settings(), declination_rad=settings.declination_rad,
                                    mag_hard_iron_gauss=settings.mag_hard_iron_gauss))
    assert attitude_errors(est.q, rec.truth_q, later).total < attitude_errors(other.q, rec.truth_q, later).total
