"""The second round of hostile use (issue 30), the inputs: hand-edited manifests (--resume, score
masks), parameter files nested thousands deep, constant data, --validate on the training data,
values and times no sensor could give, corrupted stock-firmware logs and tlogs joined with cat.
Each is refused with one line naming what is wrong, or analysed without the samples that cannot
be, with one line saying so; never a traceback, never a wrong figure without a word."""

import json
import math
import os
import shutil
import subprocess

import numpy as np
import pytest

from helpers import REPO, made_once, make_recording, script
from host.cli import ahrs as ahrs_cli
from host.cli import imports as import_cli
from host.cli import noise as noise_cli
from host.cli import tune as tune_cli
from protocol import Recording, sparkfun

THESIS = os.path.join(REPO, "recordings", "thesis_20s.tlog")
HEADING_WRAP = os.path.join(REPO, "recordings", "heading-wrap_20s.tlog")


def one_error(stderr: str) -> str:
    assert "Traceback" not in stderr, stderr
    errors = [line for line in stderr.splitlines() if "error:" in line]
    assert len(errors) == 1, stderr
    return errors[0]


def copy_recording(src: str, dst) -> str:
    """src's tlog and manifest as dst (a path without extension); returns the tlog's path."""
    shutil.copyfile(src, f"{dst}.tlog")
    shutil.copyfile(src[:-len(".tlog")] + ".json", f"{dst}.json")
    return f"{dst}.tlog"


def edit_manifest(tlog: str, change) -> None:
    path = tlog[:-len(".tlog")] + ".json"
    with open(path) as f:
        manifest = json.load(f)
    change(manifest)
    with open(path, "w") as f:
        json.dump(manifest, f)  # NaN and Infinity as Python's json writes them


def snapshot(folder) -> dict:
    return {p: open(os.path.join(folder, p), "rb").read() for p in sorted(os.listdir(folder))}


# --- N8: --resume of a hand-edited manifest ---------------------------------------------------

@pytest.fixture(scope="module")
def stopped_log(tmp_path_factory):
    """A recording of razor-log (the emulator, 3 s), its manifest made that of a run that stopped;
    made once for the run (made_once), to copy from."""
    def make(folder):
        out = str(folder / "run")
        proc = subprocess.run(script("razor-log") + ["--scenario", "stationary", "--speed", "max", "--seconds", "3",
                                                     "--out", out], capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        edit_manifest(out + ".tlog", lambda m: m.update(complete=False, stop_reason="killed"))
        return out
    return made_once(tmp_path_factory, "stopped_log", make)


def _set(path: str, value):
    def change(manifest):
        *parents, last = path.split(".")
        node = manifest
        for key in parents:
            node = node[key]
        node[last] = value
    return change


@pytest.mark.parametrize("field, value, named", [
    ("accounting.received", math.nan, None),
    ("requested_s", 1e308, None),
    ("accounting.period_usec", "abc", None),
    ("accounting.period_usec", 0, None),
    ("requested_s", -7195.0, None),  # was "0:00:20 of -1:59:55", and complete
    ("accounting.received", -999447, None),  # was "-999447 samples"
    ("samples_received", -999447, None),
    ("accounting.period_fit.usec", math.inf, None),
    ("accounting.lost.crc", 1.5, None),
    ("accounting.last_usec", "soon", None),
    ("accounting.first_usec", None, "accounting.first_usec"),
    ("requested_params", [["IMU_ODR_HZ", "fast"]], "requested_params[0]"),
    ("requested_params", [["IMU_ODR_HZ", 77.0]], "requested_params[0]"),
])
def test_resume_of_a_hand_edited_manifest_names_the_field_and_writes_nothing(stopped_log, tmp_path, field, value,
                                                                             named):
    out = str(tmp_path / "run")
    copy_recording(stopped_log + ".tlog", out)
    edit_manifest(out + ".tlog", _set(field, value))
    before = snapshot(tmp_path)
    proc = subprocess.run(script("razor-log") + ["--resume", out], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 2, proc.stderr
    line = one_error(proc.stderr)
    assert f"'{named or field}'" in line and "run.json" in line, line
    assert snapshot(tmp_path) == before


# --- N9, N10: score masks and parameter files ----------------------------------------------------

@pytest.mark.parametrize("mask", ["abc", [[1, 2, 3]], {"segments_usec": [[1, 2, 3]]},
                                  {"segments_usec": "all"}, {"segments_usec": [[2_000_000, 1_000_000]]},
                                  {"segments_usec": [[1, math.nan]]}])
def test_a_malformed_score_mask_is_one_line_naming_it(tmp_path, capsys, mask):
    tlog = copy_recording(THESIS, tmp_path / "r")
    edit_manifest(tlog, lambda m: m.update(score_mask=mask))
    assert ahrs_cli.main([tlog]) == 2
    assert "score_mask" in one_error(capsys.readouterr().err)


def test_a_parameter_file_nested_thousands_deep_is_one_line(tmp_path, capsys):
    params = tmp_path / "deep.toml"
    params.write_text("[measurement]\nr_roll_deg = " + "[" * 5000 + "]" * 5000 + "\n")
    assert ahrs_cli.main([THESIS, "--params", str(params)]) == 2
    assert "deep.toml: nested too deep" in one_error(capsys.readouterr().err)
    params.write_text("[measurement]\nr_roll_deg = " + "[" * 40 + "1" + "]" * 40 + "\n")  # read, then refused
    assert ahrs_cli.main([THESIS, "--params", str(params)]) == 2
    assert "deep.toml: nested more than 32 deep" in one_error(capsys.readouterr().err)


def test_a_manifest_nested_thousands_deep_is_one_line(tmp_path, capsys):
    tlog = copy_recording(THESIS, tmp_path / "r")
    with open(tmp_path / "r.json") as f:
        text = f.read()
    with open(tmp_path / "r.json", "w") as f:
        f.write(text.rstrip().rstrip("}") + ', "extra": ' + "[" * 5000 + "]" * 5000 + "}\n")
    assert ahrs_cli.main([tlog]) == 2
    assert "r.json: nested too deep" in one_error(capsys.readouterr().err)


@pytest.mark.parametrize("text, field", [
    ("[bounds]\nr_roll_deg = [0.1, nan]\n", "[bounds] r_roll_deg[1] is not a finite number"),
    ("[bounds]\nr_roll_deg = [[0.1], 1]\n", "[bounds] r_roll_deg[0] must be a number"),
    ("[bounds]\nr_roll_deg = [0.1, 1, 2]\n", "[bounds] r_roll_deg must be a list of 2 numbers > 0"),
])
def test_a_malformed_bounds_file_names_the_field(tmp_path, capsys, text, field):
    bounds = tmp_path / "b.toml"
    bounds.write_text(text)
    assert tune_cli.main([THESIS, "--filter", "thesis", "--bounds", str(bounds), "--out", str(tmp_path / "o")]) == 2
    assert field in one_error(capsys.readouterr().err)


# --- N19: constant data ---------------------------------------------------------------------------

@pytest.mark.parametrize("constant, named", [(("gyro", "accel"), "gyro x, gyro y, gyro z, accel x"),
                                             (("gyro",), "gyro x, gyro y, gyro z:")])
def test_noise_analysis_of_constant_data_is_one_line(tmp_path, capsys, constant, named):
    """A channel with the same value in every sample has no noise to measure: razor-noise says
    which (a stuck sensor), rather than a zero noise model that no filter can use."""
    rec = make_recording(n=7000, truth=False)  # 70 s at 100 Hz
    for name in constant:
        getattr(rec, name)[:] = getattr(rec, name)[0]
    rec.to_tlog(tmp_path / "still.tlog", start_host_usec=0)
    out = tmp_path / "out"
    assert noise_cli.main([str(tmp_path / "still.tlog"), "--out", str(out)]) == 2
    line = one_error(capsys.readouterr().err)
    assert named in line and "no noise to measure" in line
    if constant == ("gyro",):
        assert "accel" not in line
    assert not out.exists()


# --- N6: --validate with the training data ----------------------------------------------------------

def _same_samples(tmp_path) -> str:
    rec = Recording.from_tlog(THESIS)
    rec.host_usec = None
    rec.to_tlog(tmp_path / "again.tlog", start_host_usec=123_456_789)  # other bytes, the same samples
    return str(tmp_path / "again.tlog")


@pytest.mark.parametrize("other, why", [
    (lambda d: THESIS, "it is the training recording"),
    (lambda d: copy_recording(THESIS, d / "copy"), "a copy of the training recording"),
    (_same_samples, "2,000 of its 2,000 samples are samples of the training recording"),
])
def test_validation_on_the_training_data_is_refused(tmp_path, capsys, other, why):
    out = tmp_path / "out"
    assert tune_cli.main([THESIS, "--validate", other(tmp_path), "--pop", "4", "--gens", "1", "--filter", "thesis",
                          "--out", str(out)]) == 2
    line = one_error(capsys.readouterr().err)
    assert "not held out" in line and why in line
    assert not (out / "tuned.toml").exists()


# --- N20, D6: values and times no sensor could give ---------------------------------------------

def _rmse(tlog: str, capsys, *extra) -> tuple[dict, str]:
    out = tlog + ".result.json"
    assert ahrs_cli.main([tlog, "--filter", "thesis", "--json", out, *extra]) == 0
    with open(out) as f:
        return json.load(f), capsys.readouterr().err


@pytest.mark.parametrize("value", [100.0, 3e38, math.nan])
def test_an_impossible_gyro_sample_is_left_out_and_said(tmp_path, capsys, value):
    """One gyro sample of 100 rad/s (the recording's range is 250 deg/s), or 3e38, or NaN: left out
    of the filter and the error, counted, named in one line; the error is the clean recording's."""
    clean, _ = _rmse(copy_recording(THESIS, tmp_path / "clean"), capsys)
    rec = Recording.from_tlog(THESIS)
    rec.gyro[1000, 0] = value
    rec.to_tlog(tmp_path / "spike.tlog")
    shutil.copyfile(THESIS[:-5] + ".json", tmp_path / "spike.json")
    spiked, err = _rmse(str(tmp_path / "spike.tlog"), capsys)
    assert spiked["rmse_deg"]["overall"] == pytest.approx(clean["rmse_deg"]["overall"], abs=0.02)
    assert spiked["samples_left_out"]["gyro"] == 1 and spiked["samples"] == 1999
    warned = [line for line in err.splitlines() if "left out" in line]
    assert len(warned) == 1 and "1 of 2,000 samples" in warned[0] and "250 deg/s full scale" in warned[0]


def test_a_range_changed_during_the_recording_judges_by_the_widest_it_had():
    """The board's gyro range went from 2000 to 250 deg/s during the recording (anyone may set
    it): the recording's PARAM_VALUEs hold both, and a 1,500 deg/s reading from before the change
    is a reading, not an impossible one; 3,000 deg/s still is."""
    from protocol.screen import GYRO_BAD, screen

    rec = Recording.from_tlog(THESIS)
    assert rec.meta["params"]["IMU_GYRO_FSR"] == 250 and rec.meta["params_seen"]["IMU_GYRO_FSR"] == [250]
    rec.meta["params_seen"]["IMU_GYRO_FSR"] = [2000.0, 250.0]
    rec.gyro[100, 2] = math.radians(1500)
    rec.gyro[200, 2] = math.radians(3000)
    flags = screen(rec).flags
    assert not flags[100] & GYRO_BAD and flags[200] & GYRO_BAD
    rec.meta["params_seen"]["IMU_GYRO_FSR"] = [250.0]  # without the history: 1,500 is beyond it
    assert screen(rec).flags[100] & GYRO_BAD


def test_the_compiled_screen_flags_what_the_array_expressions_did():
    """The screen's one compiled pass against the revision before's numpy (the oracle): range flags
    at the full scales' edges, non-finite values, stale magnetometers, and device times going
    back, repeating and leaping ahead; float32 samples as their float64 values."""
    from protocol.recording import DEVICE_BACK_TOLERANCE_US, MAG_FIELDS, MAG_UNITS
    from protocol.screen import ACCEL_BAD, GYRO_BAD, MAG_BAD, TIME_BAD, screen
    from protocol.sensors import FULL_SCALE_MARGIN, GAUSS_PER_UT

    def oracle(rec, limits):
        m, flags = FULL_SCALE_MARGIN, np.zeros(len(rec), np.uint8)
        with np.errstate(invalid="ignore", over="ignore"):
            gyro, accel, mag = (np.asarray(v, np.float64) for v in (rec.gyro, rec.accel, rec.mag))
            flags[~(np.abs(gyro) <= limits["gyro"] * m).all(axis=1)] |= GYRO_BAD
            flags[~(np.abs(accel) <= limits["accel"] * m).all(axis=1)] |= ACCEL_BAD
            mag_ut = np.abs(mag) * (MAG_UNITS[rec.mag_unit] / GAUSS_PER_UT)
            flags[rec.fresh(MAG_FIELDS) & ~(mag_ut <= limits["mag_ut"] * m).all(axis=1)] |= MAG_BAD
        t = rec.time_usec
        step = np.diff(t)
        leap = np.zeros(t.size, bool)
        leap[1:-1] = (step[:-1] > DEVICE_BACK_TOLERANCE_US) & (step[1:] < 0)
        lowest = np.iinfo(np.int64).min
        before = np.maximum.accumulate(np.concatenate(([lowest], np.where(leap, lowest, t)[:-1])))
        flags[leap | (t <= before)] |= TIME_BAD
        return flags

    rng = np.random.default_rng(34)
    for k in range(200):
        n = int(rng.integers(1, 60))
        rec = make_recording(n=n, truth=False, seed=k)
        limits = screen(rec).limits
        edges = [limits["gyro"] * FULL_SCALE_MARGIN, limits["accel"] * FULL_SCALE_MARGIN, math.inf, math.nan]
        for name in ("gyro", "accel", "mag"):
            values = getattr(rec, name)
            hit = rng.random(values.shape) < 0.1
            values[hit] = rng.choice(edges + [np.nextafter(edges[0], 0), 1e3], hit.sum()) * rng.choice([-1, 1], hit.sum())
        rec.time_usec[:] = rec.time_usec[0] + np.cumsum(
            rng.choice([10_000, 0, -5_000, DEVICE_BACK_TOLERANCE_US + 1, -3 * DEVICE_BACK_TOLERANCE_US], n,
                       p=[0.6, 0.1, 0.1, 0.1, 0.1]))
        for kind in (np.float64, np.float32):
            same = rec[:]
            for name in ("gyro", "accel", "mag"):
                setattr(same, name, getattr(rec, name).astype(kind))
            np.testing.assert_array_equal(screen(same).flags, oracle(same, limits))


def test_an_accelerometer_beyond_its_range_and_a_lone_time_leap_are_left_out(tmp_path, capsys):
    clean, _ = _rmse(copy_recording(THESIS, tmp_path / "clean"), capsys)
    rec = Recording.from_tlog(THESIS)
    rec.accel[500] = [0.0, 0.0, -1e6]
    rec.time_usec[1500] += 10**12  # one corrupted time, far ahead
    rec.to_tlog(tmp_path / "bad.tlog")
    shutil.copyfile(THESIS[:-5] + ".json", tmp_path / "bad.json")
    bad, err = _rmse(str(tmp_path / "bad.tlog"), capsys)
    assert bad["samples_left_out"] == {"left_out": 2, "gyro": 0, "accel": 1, "time": 1, "mag": 0}
    assert bad["rmse_deg"]["overall"] == pytest.approx(clean["rmse_deg"]["overall"], abs=0.02)
    assert "2 of 2,000 samples left out" in err


def test_tlogs_joined_with_cat_score_only_what_the_filter_used(tmp_path, capsys):
    """Two recordings joined end to end: the second's device times go back, so its samples are
    left out of the filter and of the error alike, and one line says so; the error is the first
    recording's own."""
    first = tmp_path / "first.tlog"
    shutil.copyfile(THESIS, first)
    with open(tmp_path / "joined.tlog", "wb") as out:
        for path in (THESIS, HEADING_WRAP):
            with open(path, "rb") as f:
                out.write(f.read())
    alone, _ = _rmse(str(first), capsys, "--declination", "0")
    joined, err = _rmse(str(tmp_path / "joined.tlog"), capsys, "--declination", "0")
    assert joined["samples_scored"] == alone["samples_scored"] == 2000
    assert joined["rmse_deg"]["overall"] == pytest.approx(alone["rmse_deg"]["overall"], rel=1e-9)
    assert "2,000 of 4,000 samples left out of the filter and the error" in err
    assert "time not increasing" not in err


# --- N21: a corrupted stock-firmware log ----------------------------------------------------------

def _stock_log(path, n=3000, t0_ms=10_000, corrupt=None):
    rng = np.random.default_rng(5)
    lines = []
    for i in range(n):
        values = {"t": (t0_ms + 10 * i) % 2**32, "a": rng.normal(0, 0.01, 3) + [0, 0, 1], "g": rng.normal(0, 0.1, 3),
                  "m": rng.normal(0, 0.1, 3) + [20, 0, -40]}
        if corrupt:
            corrupt(i, values)
        lines.append(sparkfun.format_line("tagm", values))
    path.write_text("".join(lines))
    return str(path)


@pytest.mark.filterwarnings("error")  # no RuntimeWarning leaks out
def test_a_corrupted_stock_log_is_imported_without_the_impossible_lines(tmp_path, capsys):
    def corrupt(i, values):
        if i == 1000:
            values["t"] = 4_294_967_000  # one oversized time
        if i == 1500:
            values["g"] = [1e300, 0.0, 0.0]
        if i == 2000:
            values["a"] = [0.0, 0.0, 1e9]
    log = _stock_log(tmp_path / "LOG0.TXT", corrupt=corrupt)
    out = str(tmp_path / "log0.tlog")
    assert import_cli.main(["sparkfun", log, "--out", out]) == 0
    said = capsys.readouterr().out
    assert "1 time jump" in said and "2 out of range" in said and "3 of 3,000 lines skipped" in said
    rec = Recording.from_tlog(out)
    assert len(rec) == 2997 and rec.duration_s == pytest.approx(29.99, abs=0.01)
    for name in ("gyro", "accel", "mag"):
        assert np.isfinite(getattr(rec, name)).all()
    with open(out[:-5] + ".json") as f:
        lines = json.load(f)["provenance"]["lines"]
    assert lines["time_jump"] == 1 and lines["out_of_range"] == 2


def test_a_gap_in_a_stock_log_is_kept_and_a_wrap_still_unwrapped(tmp_path, capsys):
    """A long step that the following lines continue is a gap (kept); millis() wrapping is undone."""
    def gap(i, values):
        if i >= 1000:
            values["t"] += 60_000
    log = _stock_log(tmp_path / "GAP.TXT", corrupt=gap)
    assert import_cli.main(["sparkfun", log, "--out", str(tmp_path / "gap.tlog")]) == 0
    rec = Recording.from_tlog(str(tmp_path / "gap.tlog"))
    assert len(rec) == 3000 and rec.duration_s == pytest.approx(89.99, abs=0.01)
    log = _stock_log(tmp_path / "WRAP.TXT", t0_ms=2**32 - 5000)
    assert import_cli.main(["sparkfun", log, "--out", str(tmp_path / "wrap.tlog")]) == 0
    rec = Recording.from_tlog(str(tmp_path / "wrap.tlog"))
    assert len(rec) == 3000 and rec.duration_s == pytest.approx(29.99, abs=0.01)
