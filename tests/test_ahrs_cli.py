"""razor-ahrs end to end: real tlogs on disk, the installed program, its JSON, plots and estimate."""

import json
import math
import os
import subprocess

import numpy as np
import pytest

from helpers import REPO, script
from host.ahrs import filter_named
from host.ahrs.settings import MekfSettings, settings_toml
from host.cli.ahrs import main
from protocol import Recording
from protocol.recording import MAG_FIELDS

THESIS_20S = os.path.join(REPO, "recordings", "thesis_20s.tlog")


@pytest.mark.slow
def test_program_on_a_shipped_recording(tmp_path):
    out = tmp_path / "r.json"
    proc = subprocess.run(script("razor-ahrs") + [THESIS_20S, "--json", str(out), "--plots",
                                                  str(tmp_path / "plots"), "--estimate",
                                                  str(tmp_path / "est.csv")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "RMSE (deg)" in proc.stdout and "declination 5 deg from the recording" in proc.stderr
    result = json.loads(out.read_text())
    assert result["filter"] == "mekf" and result["samples"] == 2000  # the default filter
    assert set(result["rmse_deg"]) == {"roll", "pitch", "heading", "overall"}
    assert set(result["error_deg"]) == {"total", "heading", "inclination"}
    r = result["rmse_deg"]
    assert r["overall"] == pytest.approx(math.sqrt(r["roll"] ** 2 + r["pitch"] ** 2 + r["heading"] ** 2))
    assert r["overall"] < 1.5 and result["elapsed_s"] > 0
    for name in ("attitude.png", "errors.png", "bias.png"):
        assert (tmp_path / "plots" / name).stat().st_size > 10_000
    est = np.genfromtxt(tmp_path / "est.csv", delimiter=",", names=True)
    assert est.size == 2000 and np.isfinite(est["qw"]).all()
    # the CSV's angles are those of its quaternions
    rec = Recording.from_tlog(THESIS_20S)
    np.testing.assert_allclose(est["t_s"], rec.t_s, atol=1e-6)


def test_recording_without_truth_saves_the_estimate(tmp_path, capsys, simulated):
    rec, _ = simulated("thesis", 10.0, seed=1)
    rec.truth_q = None
    path = tmp_path / "notruth.tlog"
    rec.to_tlog(path)
    assert main([str(path), "--json", str(tmp_path / "r.json"), "--estimate", str(tmp_path / "e.npz")]) == 0
    out = capsys.readouterr()
    assert "no ground truth" in out.err and "RMSE" not in out.out
    result = json.loads((tmp_path / "r.json").read_text())
    assert result["rmse_deg"] is None and result["error_deg"] is None
    e = np.load(tmp_path / "e.npz")
    assert e["q"].shape == (1000, 4) and np.isfinite(e["q"]).all()


def test_recording_without_magnetometer_is_tilt_only(tmp_path, capsys, simulated):
    rec, _ = simulated("thesis", 10.0, seed=1)
    rec.fields_updated = rec.fields_updated & ~np.uint16(MAG_FIELDS)
    path = tmp_path / "nomag.tlog"
    rec.to_tlog(path)
    assert main([str(path), "--json", str(tmp_path / "r.json")]) == 0
    out = capsys.readouterr()
    assert "heading is free" in out.err and "(heading free)" in out.out
    result = json.loads((tmp_path / "r.json").read_text())
    assert result["heading_measured"] is False
    assert result["error_deg"]["inclination"] < 0.5


def test_bad_samples_and_gaps_are_reported(tmp_path, capsys, simulated):
    rec, _ = simulated("thesis", 10.0, seed=1)
    rec.gyro[100:105] = np.nan
    keep = np.ones(len(rec), bool)
    keep[300:400] = False
    rec = rec[keep]
    path = tmp_path / "holes.tlog"
    rec.to_tlog(path)
    assert main([str(path), "--json", str(tmp_path / "r.json")]) == 0
    err = capsys.readouterr().err
    # the non-finite gyro samples are left out before the filter (protocol.screen), and said
    assert "5 of 900 samples left out of the filter and the error: 5 with a gyro reading not finite" in err
    assert "gaps bridged 1" in err
    result = json.loads((tmp_path / "r.json").read_text())
    assert result["samples_left_out"]["gyro"] == 5 and result["counters"]["gaps_bridged"] == 1


def test_uncalibrated_magnetometer_is_flagged_and_fitted(tmp_path, capsys, simulated):
    rec, _ = simulated("heading-wrap", 120.0, seed=4)
    path = tmp_path / "hw.tlog"
    rec.to_tlog(path)
    # no manifest beside this tlog: the simulator's declination is given by hand
    assert main([str(path), "--declination", "5", "--json", str(tmp_path / "raw.json")]) == 0
    assert "uncorrected hard iron" in capsys.readouterr().err
    assert main([str(path), "--declination", "5", "--fit-hard-iron", "--json", str(tmp_path / "fit.json")]) == 0
    out = capsys.readouterr()
    assert "hard iron offset" in out.out and ": applied" in out.out and "uncorrected" not in out.err
    raw = json.loads((tmp_path / "raw.json").read_text())["error_deg"]["total"]
    result = json.loads((tmp_path / "fit.json").read_text())
    fit, fitted = result["magnetometer_fit"], result["error_deg"]["total"]
    assert fit["kind"] == "hard iron" and fit["applied"] and fit["verdict"] == "explains the field"
    assert fit["check"]["norm_after_gauss"] < 0.1 * fit["check"]["norm_before_gauss"]
    assert result["settings"]["mag_hard_iron_gauss"] == fit["offset_gauss"]
    # the fitted error of one 120 s realization spreads from 1.0 to 2.4 degrees over seeds 1-5 (the
    # emulated board's timing decides the noise drawn): the fit must take most of the error away
    assert fitted < 2.5 and fitted < raw / 3, (fitted, raw)


SOFT = np.array([[1.08, 0.04, -0.03], [0.04, 0.95, 0.02], [-0.03, 0.02, 1.02]])  # a board's soft iron


def test_soft_iron_fit_is_applied_to_the_readings(tmp_path, capsys, simulated):
    rec, description = simulated("heading-wrap", 120.0, seed=4)
    hard = np.asarray(description["sensor_model"]["mag"]["hard_iron_gauss"])
    rec.mag = (rec.mag - hard) @ SOFT.T + hard
    path = tmp_path / "board.tlog"
    rec.to_tlog(path)
    assert main([str(path), "--declination", "5", "--fit-hard-iron", "--json", str(tmp_path / "hard.json")]) == 0
    assert main([str(path), "--declination", "5", "--fit-soft-iron", "--json", str(tmp_path / "soft.json")]) == 0
    assert "soft iron offset" in capsys.readouterr().out
    hard, soft = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("hard", "soft"))
    fit = soft["magnetometer_fit"]
    assert fit["kind"] == "soft iron" and fit["applied"] and np.shape(fit["matrix"]) == (3, 3)
    assert fit["check"]["norm_after_gauss"] < 0.5 * hard["magnetometer_fit"]["check"]["norm_after_gauss"]
    assert soft["settings"]["mag_hard_iron_gauss"] == [0.0, 0.0, 0.0]  # the offset went with the matrix
    assert soft["error_deg"]["total"] < hard["error_deg"]["total"], (soft["error_deg"], hard["error_deg"])


def test_a_fit_that_does_not_explain_the_field_is_not_applied(tmp_path, capsys, simulated):
    """A calibrated board that carries a magnet for the middle third of the recording: the fit
    pulls the field where no offset fixed to the board is, and would make the heading worse."""
    rec, description = simulated("heading-wrap", 120.0, seed=4)
    n = len(rec)
    rec.mag = rec.mag - np.asarray(description["sensor_model"]["mag"]["hard_iron_gauss"])
    rec.mag[n // 3:2 * n // 3] += [0.1, 0.05, -0.15]
    path = tmp_path / "magnet.tlog"
    rec.to_tlog(path)
    assert main([str(path), "--declination", "5", "--json", str(tmp_path / "raw.json")]) == 0
    capsys.readouterr()
    for option in ("--fit-hard-iron", "--fit-soft-iron"):
        assert main([str(path), "--declination", "5", option, "--json", str(tmp_path / "fit.json")]) == 0
        out = capsys.readouterr()
        assert ": not applied" in out.out and "norm spread" in out.out and "dip spread" in out.out
        warnings = [line for line in out.err.splitlines() if line.startswith("razor-ahrs: warning:")]
        assert len(warnings) == 1 and "does not explain the field" in warnings[0], out.err
        result = json.loads((tmp_path / "fit.json").read_text())
        fit = result["magnetometer_fit"]
        assert not fit["applied"] and fit["check"]["norm_after_gauss"] > 0.5 * fit["check"]["norm_before_gauss"]
        assert result["settings"]["mag_hard_iron_gauss"] == [0.0, 0.0, 0.0]
        raw = json.loads((tmp_path / "raw.json").read_text())
        assert result["error_deg"] == raw["error_deg"]  # the filter ran on the readings as they are
    # what applying it would have done
    fitted = run_with_hard_iron(path, fit["offset_gauss"], tmp_path)
    assert fitted["error_deg"]["total"] > raw["error_deg"]["total"] + 0.5


def run_with_hard_iron(path, offset, folder) -> dict:
    """razor-ahrs's JSON for path with this hard iron given in a parameter file."""
    params = folder / "hard.toml"
    params.write_text(settings_toml(MekfSettings(mag_hard_iron_gauss=tuple(offset))))
    assert main([str(path), "--declination", "5", "--params", str(params), "--json", str(folder / "h.json")]) == 0
    return json.loads((folder / "h.json").read_text())


def test_gyro_delay_comes_from_the_recording_s_low_pass(tmp_path, capsys):
    """At IMU_DLPF_HZ 20 the chip's gyro lags 9.9 ms (register map 4.5): razor-ahrs takes it from the
    recording, and the handheld board is integrated better than with the 41 Hz filter's 5.9 ms,
    which a parameter file may still impose (with a note)."""
    tlog = tmp_path / "hh20.tlog"
    done = subprocess.run(script("razor-sim") + ["--scenario", "handheld", "--seconds", "60", "--dlpf", "20", "--seed", "1",
                                                 "--out", str(tlog)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert main([str(tlog), "--json", str(tmp_path / "own.json")]) == 0
    out = capsys.readouterr()
    assert "gyro delay 9.90 ms, from the recording's IMU_DLPF_HZ 20 Hz" in out.out
    own = json.loads((tmp_path / "own.json").read_text())
    assert own["settings"]["gyro_delay_s"] == pytest.approx(9.9e-3)
    params = tmp_path / "p.toml"
    params.write_text(settings_toml(MekfSettings()).replace("[sensor]\n", "[sensor]\ndelay_s = 0.0059\n"))
    assert main([str(tlog), "--params", str(params), "--json", str(tmp_path / "file.json")]) == 0
    out = capsys.readouterr()
    notes = [line for line in out.err.splitlines() if "gyro delay" in line]
    assert notes == [f"razor-ahrs: note: gyro delay 5.90 ms from {params}, not the 9.90 ms of the recording's "
                     "20 Hz low-pass (IMU_DLPF_HZ, MPU-9250 datasheet)"]
    assert f"gyro delay 5.90 ms, from {params}" in out.out
    imposed = json.loads((tmp_path / "file.json").read_text())
    assert imposed["settings"]["gyro_delay_s"] == pytest.approx(5.9e-3)
    for angle in ("total", "inclination"):
        assert own["error_deg"][angle] < imposed["error_deg"][angle], (own["error_deg"], imposed["error_deg"])


def test_a_recording_that_does_not_say_its_low_pass_keeps_the_default_delay(tmp_path, capsys):
    rec = Recording.from_tlog(THESIS_20S)
    rec.meta["params"] = {k: v for k, v in rec.meta["params"].items() if k != "IMU_DLPF_HZ"}
    path = tmp_path / "nodlpf.tlog"
    rec.to_tlog(path)
    assert Recording.from_tlog(path).meta["params"].get("IMU_DLPF_HZ") is None
    assert main([str(path), "--declination", "5", "--json", str(tmp_path / "r.json")]) == 0
    assert "gyro delay 5.90 ms, from the default: the recording does not say its IMU_DLPF_HZ" in capsys.readouterr().out
    settings = json.loads((tmp_path / "r.json").read_text())["settings"]
    assert settings["gyro_delay_s"] == pytest.approx(MekfSettings().gyro_delay_s)
    assert "does not say" in settings["gyro_delay_from"]


def test_params_file_is_used_and_declination_overrides(tmp_path, capsys):
    params = tmp_path / "p.toml"
    params.write_text("[gyro_bias]\ngm_tau_s = [1000, 1000, 1000]\ngm_sigma_deg_s = [1, 1, 1]\n"
                      "[measurement]\nr_roll_deg = 1.0\nr_pitch_deg = 1.0\nr_heading_deg = 2.0\n"
                      "[sensor]\ngyro_white_deg_s_rt_hz = [0.005, 0.005, 0.005]\n"
                      "[filter]\ndeclination_deg = 5.0\nlatitude_deg = 45.0\n")
    assert main([THESIS_20S, "--params", str(params), "--json", str(tmp_path / "a.json")]) == 0
    a = json.loads((tmp_path / "a.json").read_text())
    assert a["filter"] == "thesis"  # the file holds the thesis EKF's settings: no --filter needed
    assert a["settings"]["tunable"]["r_heading_deg"] == pytest.approx(2.0)
    assert a["settings"]["latitude_deg"] == pytest.approx(45.0)
    assert main([THESIS_20S, "--params", str(params), "--declination", "-30", "--json",
                 str(tmp_path / "b.json")]) == 0
    b = json.loads((tmp_path / "b.json").read_text())
    assert b["settings"]["declination_deg"] == pytest.approx(-30.0)
    assert b["error_deg"]["heading"] > 20 > a["error_deg"]["heading"]  # the wrong declination shows


@pytest.mark.parametrize("setup, message", [
    (lambda d: ["missing.tlog"], "missing.tlog"),
    (lambda d: [_write(d / "x.tlog", b"not a tlog at all" * 10)], "x.tlog"),
    (lambda d: [THESIS_20S, "--params", _write(d / "p.toml", b"[measurement]\nr_yaw_deg = 1\n")],
     "unknown key 'r_yaw_deg' in [measurement]"),
    (lambda d: [THESIS_20S, "--params", _write(d / "p.toml", b"[gyro_bias]\ngm_tau_s = [1, 1, 1]\n")],
     "missing key 'r_roll_deg' in [measurement]"),
    (lambda d: [THESIS_20S, "--params", _write(d / "p.toml", b"[gyro_bias\n")], "not valid TOML"),
    (lambda d: [THESIS_20S, "--params", _write(d / "p.toml", b"\xff\xfe[filter]\n")], "not a text file"),
    (lambda d: [THESIS_20S, "--params", str(d / "none.toml")], "cannot read"),
    (lambda d: [THESIS_20S, "--json", str(d / "no" / "such" / "r.json")], "folder does not exist"),
    (lambda d: [THESIS_20S, "--estimate", str(d / "e.txt")], "name it .csv or .npz"),
    (lambda d: [os.path.join(REPO, "recordings", "stationary_20s.tlog"), "--fit-hard-iron"],
     "not turned through enough directions"),
    (lambda d: [THESIS_20S, "--fit-hard-iron", "--fit-soft-iron"], "not allowed with argument"),
])
def test_bad_input_gets_one_line_and_exit_2(tmp_path, setup, message):
    proc = subprocess.run(script("razor-ahrs") + setup(tmp_path), capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    errors = [line for line in lines if line.startswith("razor-ahrs: error:")]
    assert len(errors) == 1 and message in errors[0], proc.stderr
    assert "Traceback" not in proc.stderr


def test_the_filter_is_the_one_named_else_the_parameter_file_s_else_the_mekf(tmp_path):
    thesis = _write(tmp_path / "t.toml", b"[gyro_bias]\ngm_tau_s = [1, 1, 1]\n")
    mekf_file = _write(tmp_path / "m.toml", b"[accelerometer]\ntau_s = 2.0\n")
    either = _write(tmp_path / "e.toml", b"[filter]\ndeclination_deg = 5.0\n")
    assert [filter_named(None, p) for p in (thesis, mekf_file, either, None)] == ["thesis", "mekf", "mekf", "mekf"]
    assert filter_named("thesis", mekf_file) == "thesis" and filter_named("mekf") == "mekf"


def _write(path, data: bytes) -> str:
    path.write_bytes(data)
    return str(path)


@pytest.mark.slow
def test_a_place_s_declination_comes_with_the_recording(tmp_path):
    """A parameter file's declination does not override the recording's own (its manifest's site);
    the command line does; each choice that overrides or assumes one says so in one line."""
    rec_path = tmp_path / "r.tlog"
    subprocess.run(script("razor-sim") + ["--scenario", "heading-wrap", "--seconds", "30", "--declination", "0", "--seed", "3",
                                          "--out", str(rec_path)], check=True, capture_output=True)
    params = tmp_path / "p.toml"
    params.write_text("[gyro_bias]\ngm_tau_s = [100, 100, 100]\ngm_sigma_deg_s = [0.01, 0.01, 0.01]\n"
                      "[measurement]\nr_roll_deg = 0.5\nr_pitch_deg = 0.5\nr_heading_deg = 0.5\n"
                      "[sensor]\ngyro_white_deg_s_rt_hz = [0.005, 0.005, 0.005]\n[filter]\ndeclination_deg = 5.0\n")

    def run(*args):
        out = tmp_path / "o.json"
        proc = subprocess.run(script("razor-ahrs") + [str(rec_path), "--json", str(out), *args],
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        notes = [line for line in proc.stderr.splitlines() if "declination" in line]
        return json.loads(out.read_text()), notes

    own, notes = run("--params", str(params))
    assert own["settings"]["declination_deg"] == 0.0
    assert notes == [f"razor-ahrs: note: declination 0 deg from the recording, not the 5 deg of {params} "
                     "(a place's declination comes with its recording)"]
    given, notes = run("--params", str(params), "--declination", "3")
    assert given["settings"]["declination_deg"] == pytest.approx(3.0)
    assert notes == ["razor-ahrs: note: the recording says declination 0 deg; using the 3 deg given by --declination"]
    os.unlink(tmp_path / "r.json")  # a recording from elsewhere: nothing says where it was made
    assumed, notes = run("--params", str(params))
    assert assumed["settings"]["declination_deg"] == pytest.approx(5.0)
    assert notes == [f"razor-ahrs: note: the recording does not say its declination: assuming the 5 deg of "
                     f"{params} (give --declination DEG for this place)"]
    assert own["error_deg"]["total"] < assumed["error_deg"]["total"]
