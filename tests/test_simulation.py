"""The simulator: inverse kinematics against scipy's rotations, and the MPU-9250 error model's
statistics against its configured values (white-noise density, bias, Gauss-Markov time constant).
Quantisation and saturation belong to the emulated chips (tests/test_chips.py)."""

import math
import json
import subprocess
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation

from helpers import script
from firmware_emu.motion import SCENARIOS, EarthField, Scenario, kinematics
from firmware_emu.native import DEFAULT_CHIP_PPM
from firmware_emu.sensor_model import (NORMALS_BLOCK, MagErrors, NormalStream, SensorConfig, SensorModel,
                                       SensorSimulator, Thermal, TriadErrors, first_order, rotvec_matrix)
from firmware_emu.simulate import simulate
from firmware_emu.sources import SimSource, SourceError
from protocol import Recording, sensors
from protocol.recording import MAG_FIELDS

DEG = math.pi / 180


def test_the_sensor_models_filters_and_rotations_are_scipys():
    """The first-order filters (Gauss-Markov, the chips' low-pass) equal scipy.signal.lfilter to the
    bit, and the misalignment's matrix scipy's Rotation."""
    rng = np.random.default_rng(4)
    x = rng.standard_normal((500, 3))
    for b, c in ((0.3, 0.7), (0.01, 0.99995), (1.0, 0.0)):
        z = rng.standard_normal(3)
        expected, _ = lfilter([b], [1.0, -c], x, axis=0, zi=z[None, :])
        np.testing.assert_array_equal(first_order(b, c, x, z), expected)
    for v in (np.zeros(3), np.radians([0.5, -0.3, 1.0]), np.array([2.0, -1.0, 0.5])):
        np.testing.assert_allclose(rotvec_matrix(v), Rotation.from_rotvec(v).as_matrix(), atol=1e-15)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_gyro_is_the_body_rate_of_the_attitude(name):
    """Integrating the ideal body rate over one step reproduces the next attitude (scipy)."""
    t = np.linspace(0.0, 300.0, 3001)
    kin = kinematics(SCENARIOS[name], t)
    rot = Rotation.from_quat(kin.q, scalar_first=True)
    h = 1e-4
    later = Rotation.from_quat(kinematics(SCENARIOS[name], t + h).q, scalar_first=True)
    numeric = (rot.inv() * later).as_rotvec() / h  # body-frame increment
    np.testing.assert_allclose(kin.omega_body, numeric, atol=2e-3 * max(1.0, np.abs(numeric).max()))
    np.testing.assert_allclose(np.linalg.norm(kin.q, axis=1), 1.0, atol=1e-12)
    from_euler = Rotation.from_euler("ZYX", kin.euler[:, ::-1])  # euler columns: roll, pitch, yaw
    np.testing.assert_allclose((from_euler.inv() * rot).magnitude(), 0, atol=1e-9)
    assert (kin.q[:, 0] >= 0).all()


def test_specific_force_and_field_follow_the_conventions():
    t = np.array([0.0, 10.0])
    kin = kinematics(SCENARIOS["stationary"], t, EarthField(0.5, 60.0, 0.0))
    rot = Rotation.from_quat(kin.q, scalar_first=True)
    # rotated back to NED, the specific force at rest is -g (up) and the field is the Earth's
    np.testing.assert_allclose(rot.apply(kin.specific_force), [[0, 0, -sensors.STANDARD_GRAVITY]] * 2,
                               atol=1e-9)
    np.testing.assert_allclose(rot.apply(kin.field_body), [[0.25, 0, 0.5 * math.sin(math.radians(60))]] * 2,
                               atol=1e-9)
    assert kin.specific_force[0, 2] < -9.7  # nearly level: z reads about -g
    np.testing.assert_allclose(kin.omega_body, 0, atol=1e-9)


def test_vehicle_has_linear_acceleration_and_heading_wrap_crosses_180():
    t = np.linspace(0, 120, 12001)
    kin = kinematics(SCENARIOS["vehicle"], t)
    assert np.abs(np.linalg.norm(kin.specific_force, axis=1) - sensors.STANDARD_GRAVITY).max() > 1.0
    yaw = kinematics(SCENARIOS["heading-wrap"], t).euler[:, 2]
    jumps = np.abs(np.diff(yaw)) > math.pi
    assert jumps.sum() >= 4  # heading crosses +-180 repeatedly
    assert np.abs(kinematics(SCENARIOS["heading-wrap"], t).euler[:, 1]).max() > math.radians(70)


def _stationary_model(**gyro):
    return SensorModel(gyro=TriadErrors(**gyro), accel=TriadErrors(), mag=MagErrors(),
                       thermal=Thermal(warmup_degc=0, swing_degc=0, noise_degc=0))


FINE = SensorConfig(odr_hz=100, gyro_dlpf_hz=250, accel_dlpf_hz=250, mag_odr_hz=100)  # unfiltered


def _run(model, n, cfg=FINE, seed=1):
    sim = SensorSimulator(SCENARIOS["stationary"], model, seed)
    times = np.arange(1, n + 1, dtype=np.int64) * cfg.period_usec
    blocks = [sim.sample(times[i:i + 50_000], cfg) for i in range(0, n, 50_000)]
    return np.concatenate([b.gyro for b in blocks]), blocks


def test_white_noise_density_within_3_percent():
    density = 0.01 * DEG  # rad/s/sqrt(Hz), the datasheet figure
    gyro, _ = _run(_stationary_model(white_density=density), 200_000)
    measured = gyro.std(axis=0) / math.sqrt(FINE.odr_hz)
    np.testing.assert_allclose(measured, density, rtol=0.03)
    # and the Allan deviation at 1 s (100-sample cluster averages) equals the density
    clusters = gyro[: 200_000 // 100 * 100].reshape(-1, 100, 3).mean(axis=1)
    adev1 = np.sqrt(0.5 * np.mean(np.diff(clusters, axis=0) ** 2, axis=0))
    np.testing.assert_allclose(adev1, density, rtol=0.05)


def test_constant_bias_is_the_mean():
    bias = (0.2 * DEG, 0.4 * DEG, 0.6 * DEG)
    gyro, _ = _run(_stationary_model(bias=bias, white_density=0.01 * DEG), 50_000)
    np.testing.assert_allclose(gyro.mean(axis=0), bias, atol=0.01 * DEG)


def test_gauss_markov_sigma_and_time_constant():
    sigma, tau = 0.1 * DEG, 5.0
    gyro, _ = _run(_stationary_model(gm_sigma=sigma, gm_tau_s=tau), 400_000, seed=7)
    x = gyro - gyro.mean(axis=0)
    lag = 100  # 1 s: the AR(1) coefficient at one second is exp(-1 / tau)
    r = (x[lag:] * x[:-lag]).mean(axis=0) / (x * x).mean(axis=0)
    np.testing.assert_allclose(-1.0 / np.log(r), tau, rtol=0.15)
    np.testing.assert_allclose(x.std(axis=0), sigma, rtol=0.15)


def test_dlpf_lowers_per_sample_noise_but_keeps_the_density():
    model = _stationary_model(white_density=0.01 * DEG)
    wide, _ = _run(model, 100_000)
    narrow, _ = _run(model, 100_000, cfg=SensorConfig(odr_hz=100, gyro_dlpf_hz=5))
    assert narrow.std() < 0.5 * wide.std()
    slow = lambda g: g[: 100_000 // 200 * 200].reshape(-1, 200, 3).mean(axis=1).std()
    assert slow(narrow) == pytest.approx(slow(wide), rel=0.15)


# The register map's delays (RM-MPU-9250A-00 4.5 and 4.8), ms, of the filters IMU_DLPF_HZ selects:
# the gyro's (DLPF_CFG 1-6) and the accelerometer's (A_DLPFCFG 1-6), as the datasheet prints them.
DATASHEET_DELAY_MS = {184: (2.9, 1.88), 92: (3.9, 2.88), 41: (5.9, 4.88), 20: (9.9, 8.87),
                      10: (17.85, 16.83), 5: (33.48, 32.48)}
SPIN, JERK = 0.5, 1.0  # rad/s^2 about z, m/s^3 along z: both readings ramp
RAMP = Scenario("ramp", "a level board spinning up about z while accelerating ever harder down",
                lambda t: (0 * t, 0 * t, 0.5 * SPIN * t * t),
                lambda t: np.stack([0 * t, 0 * t, 0.5 * JERK * t * t], axis=1))


def _chip(rate_hz, dlpf_hz):
    """What the emulated chips' registers say for IMU_ODR_HZ and IMU_DLPF_HZ (ChipConfig's fields)."""
    gyro, accel = sensors.DLPF_CONFIG[dlpf_hz]
    return SimpleNamespace(odr_hz=rate_hz, gyro_dlpf_hz=sensors.GYRO_DLPF[gyro][0],
                           accel_dlpf_hz=sensors.ACCEL_DLPF[accel], mag_period_usec=10_000)


@pytest.mark.parametrize("rate_hz", [100, 1000])
@pytest.mark.parametrize("dlpf_hz", sorted(sensors.DLPF_CONFIG))
def test_filters_lag_as_the_datasheet_says(dlpf_hz, rate_hz):
    """On noise-free ramps, once the filters have settled, (truth - reading) / slope is the
    register map's delay at every filter the firmware offers and at either rate; the truth
    quaternion and the (unfiltered) magnetometer stay at the sample times."""
    t_s = np.arange(1, 2 * rate_hz + 1) / rate_hz
    sim = SensorSimulator(RAMP, _stationary_model())
    block = sim.imu(t_s * 1e6, SensorConfig.from_chip(_chip(rate_hz, dlpf_hz)))
    settled = t_s > 1.0  # 30 time constants of the narrowest filter
    gyro_lag = (SPIN * t_s - block.gyro[:, 2])[settled] / SPIN
    accel_lag = (JERK * t_s - sensors.STANDARD_GRAVITY - block.accel[:, 2])[settled] / JERK
    for lag, delay_ms in zip((gyro_lag, accel_lag), DATASHEET_DELAY_MS[dlpf_hz]):
        np.testing.assert_allclose(lag, delay_ms * 1e-3, atol=max(0.1e-3, 0.03 * delay_ms * 1e-3))
    truth = kinematics(RAMP, t_s)
    np.testing.assert_allclose(block.truth_q, truth.q, atol=1e-12)
    np.testing.assert_allclose(sim.mag(t_s * 1e6), truth.field_body, atol=1e-12)


def test_every_bandwidth_has_a_delay():
    """The chips' bandwidths have the datasheet's delays; others (the emulated accelerometer's
    1130 Hz bypass, a gyro bandwidth given to the accelerometer) one between their neighbours'."""
    for chip in (_chip(100, hz) for hz in DATASHEET_DELAY_MS):
        cfg = SensorConfig.from_chip(chip)
        assert cfg.gyro_delay_s == pytest.approx(sensors.GYRO_DLPF_DELAY_S[chip.gyro_dlpf_hz])
        assert cfg.accel_delay_s == pytest.approx(sensors.ACCEL_DLPF_DELAY_S[chip.accel_dlpf_hz])
    assert 1.88e-3 < SensorConfig(accel_dlpf_hz=184).accel_delay_s < 2.88e-3
    assert 1.38e-3 < SensorConfig(accel_dlpf_hz=250).accel_delay_s < 1.88e-3
    assert SensorConfig(accel_dlpf_hz=1130).accel_delay_s == pytest.approx(0.503e-3)
    assert SensorConfig(gyro_dlpf_hz=8800).gyro_delay_s == pytest.approx(0.064e-3)


def test_fractional_times_are_not_truncated():
    """A chip whose clock runs off the MCU's samples between whole microseconds: imu() and mag()
    read the motion there, and sample() rounds only the recording's times."""
    cfg = SensorConfig(odr_hz=100)
    t = np.arange(1, 101, dtype=np.int64) * 10_000
    whole = SensorSimulator(RAMP, _stationary_model()).imu(t, cfg)
    late = SensorSimulator(RAMP, _stationary_model()).imu(t + 0.25, cfg)
    np.testing.assert_allclose(late.gyro[:, 2] - whole.gyro[:, 2], SPIN * 0.25e-6, rtol=1e-3)
    field = lambda times: SensorSimulator(RAMP, _stationary_model()).mag(times)  # noqa: E731
    assert not np.array_equal(field(t + 0.25), field(t))
    rec = SensorSimulator(RAMP, _stationary_model()).sample(t + 0.4, cfg)
    assert rec.time_usec.dtype == np.int64
    np.testing.assert_array_equal(rec.time_usec, t)
    np.testing.assert_allclose(rec.gyro, late.gyro + SPIN * 0.15e-6 * np.array([0, 0, 1]), atol=1e-12)


def test_magnetometer_runs_at_its_own_rate_and_holds():
    model = SensorModel.mpu9250()
    sim = SensorSimulator(SCENARIOS["stationary"], model, 0)
    cfg = SensorConfig(odr_hz=100, mag_odr_hz=8)
    block = sim.sample(np.arange(1, 1001, dtype=np.int64) * 10_000, cfg)
    fresh = block.fresh(MAG_FIELDS)
    assert fresh.sum() == 81  # 8 Hz from 0.01 s to 10 s: readings 0 to 80
    held = ~fresh
    assert (block.mag[1:][held[1:]] == block.mag[:-1][held[1:]]).all()


def test_temperature_drifts_and_drives_the_bias():
    model = SensorModel.mpu9250()
    sim = SensorSimulator(SCENARIOS["stationary"], model, 0)
    cfg = SensorConfig(odr_hz=10, gyro_dlpf_hz=250)
    block = sim.sample(np.arange(1, 72_001, dtype=np.int64) * 100_000, cfg)  # 2 hours
    assert block.temperature[-100:].mean() - block.temperature[:100].mean() > 2.0
    minute = lambda x: x.reshape(120, -1).mean(axis=1)
    # the Gauss-Markov wander (0.005 deg/s) blurs the 0.004 deg/s/degC drift a little
    assert np.corrcoef(minute(block.temperature), minute(block.gyro[:, 2]))[0, 1] > 0.6


def test_normals_drawn_in_blocks_are_the_generators_own():
    """The stream hands out the numbers one call per request of the generator would, in order,
    across the blocks' seams."""
    stream, rng = NormalStream(np.random.default_rng(9)), np.random.default_rng(9)
    for shape in [3, (200, 3), 200, (NORMALS_BLOCK - 500, 1), (2 * NORMALS_BLOCK, 3), 7]:
        np.testing.assert_array_equal(stream(shape), rng.standard_normal(shape))


@pytest.mark.parametrize("name", ["thesis", "vehicle", "cart", "stationary"])
def test_motion_worked_out_ahead_is_the_same(name):
    """Blocks whose motion was worked out ahead on the chip's grid, and a configuration that
    changes on the way, give the numbers blocks worked out one at a time give."""
    model, cfgs = SensorModel.mpu9250(), [SensorConfig(odr_hz=100), SensorConfig(odr_hz=100, gyro_dlpf_hz=5)]
    grid = np.arange(1, 4001) * 10_018.0
    ahead, alone = (SensorSimulator(SCENARIOS[name], model, 4) for _ in range(2))
    for k in range(0, 4000, 200):
        cfg, times = cfgs[k >= 2400], grid[k:k + 200]
        a, b = ahead.imu(times, cfg, ahead=lambda: grid[k:k + 1600]), alone.imu(times, cfg)
        for x, y in ((a.gyro, b.gyro), (a.accel, b.accel), (a.temperature, b.temperature),
                     (ahead.mag(times, ahead=lambda: grid[k:]), alone.mag(times))):
            np.testing.assert_array_equal(x, y)


def test_simulation_is_reproducible_by_seed():
    a, _ = simulate("thesis", 20, seed=3)
    b, _ = simulate("thesis", 20, seed=3)
    c, _ = simulate("thesis", 20, seed=4)
    np.testing.assert_array_equal(a.gyro, b.gyro)
    assert not np.array_equal(a.gyro, c.gyro)


@pytest.mark.slow
def test_thesis_simulation_has_the_thesis_noise():
    rec, desc = simulate("thesis", 500)
    # 100 Hz on the emulated chip's own clock (DEFAULT_CHIP_PPM against the board's crystal)
    assert len(rec) == 50_000 and rec.rate_hz == pytest.approx(100 * (1 + DEFAULT_CHIP_PPM * 1e-6), rel=1e-5)
    ideal = kinematics(SCENARIOS["thesis"], rec.t_s).omega_body
    err = rec.gyro - ideal
    np.testing.assert_allclose(err.mean(axis=0), np.radians([0.2, 0.4, 0.6]), atol=np.radians(0.02))
    white = np.diff(err, axis=0).std(axis=0) / math.sqrt(2)  # differencing removes the slow bias
    np.testing.assert_allclose(white, np.radians(0.05), rtol=0.05)
    assert desc["params"]["IMU_GYRO_FSR"] == 250


def test_unknown_scenario_is_refused():
    with pytest.raises(SourceError, match="unknown scenario 'loop'"):
        SimSource("loop")


def test_razor_sim_writes_a_self_describing_tlog_with_truth(tmp_path):
    out = tmp_path / "t.tlog"
    run = subprocess.run(script("razor-sim") + ["--scenario", "heading-wrap", "--out", str(out),
                                                "--seconds", "30", "--rate", "50", "--seed", "2"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    rec = Recording.from_tlog(out)
    assert len(rec) == 1500 and rec.has_truth
    assert rec.meta["params"]["IMU_ODR_HZ"] == 50
    assert rec.meta["device"]["autopilot_version"]["vendor_id"] == 0x1B4F
    manifest = json.loads((tmp_path / "t.json").read_text())
    assert manifest["emulator"]["source"] == {"kind": "sim", "scenario": "heading-wrap", "seed": 2}
    assert manifest["samples_received"] == 1500 and manifest["complete"]


def test_handheld_is_drawn_from_the_seed_and_rests():
    """A new motion for every seed, with rests where the board is still (rate below 0.3 deg/s for
    about a fifth of the time) and turns up to 100-200 deg/s in between."""
    from firmware_emu.motion import scenario_for

    t = np.arange(0.0, 300.0, 0.01)
    runs = [kinematics(scenario_for("handheld", seed), t) for seed in (1, 2)]
    assert not np.allclose(runs[0].q, runs[1].q)
    np.testing.assert_array_equal(kinematics(scenario_for("handheld", 1), t).q, runs[0].q)  # reproducible
    for k in runs:
        rate = np.degrees(np.linalg.norm(k.omega_body, axis=1))
        assert 0.15 < np.mean(rate < 0.3) < 0.45 and 80 < rate.max() < 250


@pytest.mark.slow
def test_razor_sim_noise_model_turn_on_bias_and_declination(tmp_path):
    """--noise sets the gyro's and accelerometer's white noise and bias wander (the mean of the axes)
    and the magnetometer's noise from the heading noise; --turn-on-bias draws a new gyro bias per
    seed; --declination is the simulated field's and the manifest's site."""
    noise = tmp_path / "noise.json"
    gyro = {"white_noise_rad_s_rt_hz": math.radians(0.02), "gm_sigma_deg_s": 0.03, "gm_tau_s": 200.0}
    acc = {"white_noise_m_s2_rt_hz": 0.001, "gm_sigma_m_s2": 0.002, "gm_tau_s": 400.0}
    noise.write_text(json.dumps({"gyro": {a: gyro for a in "xyz"}, "accel": {a: acc for a in "xyz"},
                                 "heading_noise_deg": 0.5}))
    biases = []
    for seed in (1, 2):
        out = tmp_path / f"s{seed}.tlog"
        run = subprocess.run(script("razor-sim") + ["--scenario", "handheld", "--out", str(out), "--seconds", "20", "--seed",
                                                    str(seed), "--noise", str(noise), "--turn-on-bias", "2",
                                                    "--declination", "-12.5"],
                             capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stderr
        manifest = json.loads((tmp_path / f"s{seed}.json").read_text())
        model = manifest["emulator"]["sensor_model"]
        assert model["gyro"]["white_density"] == pytest.approx(math.radians(0.02))
        assert model["gyro"]["gm_sigma"] == pytest.approx(math.radians(0.03)) and model["gyro"]["gm_tau_s"] == 200.0
        assert model["accel"]["white_density"] == pytest.approx(0.001) and model["accel"]["gm_tau_s"] == 400.0
        horizontal = 0.5 * math.cos(math.radians(60.0))
        assert model["mag"]["noise_gauss"] == pytest.approx(math.radians(0.5) * horizontal)
        assert manifest["site"]["declination_deg"] == -12.5 and model["earth_field"]["declination_deg"] == -12.5
        assert manifest["site"]["hard_iron_gauss"] == model["mag"]["hard_iron_gauss"]
        biases.append(model["gyro"]["bias"])
    assert biases[0] != biases[1] and max(abs(np.degrees(biases[0]))) < 10
    bad = noise.with_name("bad.json")
    bad.write_text('{"gyro": {"x": {}}}')
    for args, message in ((["--noise", str(bad)], "not razor-noise's noise.json"),
                          (["--noise", str(tmp_path / "none.json")], "cannot read"),
                          (["--turn-on-bias", "-1"], "--turn-on-bias -1"),
                          (["--declination", "200"], "--declination 200")):
        run = subprocess.run(script("razor-sim") + ["--scenario", "thesis", "--out", str(tmp_path / "x.tlog"), "--seconds", "5",
                                                    *args], capture_output=True, text=True, timeout=120)
        assert run.returncode == 2 and message in run.stderr and "Traceback" not in run.stderr
        assert not (tmp_path / "x.tlog").exists()
