"""razor-log through the board's resets (razor-emu in its own process behind a real pty): a hang that
the watchdog resets, an MPU-9250 that resets itself, a brown-out. Each time the stream is back
within a second of device time, every sample of the recording is received or lost with its
cause, and what the board emitted is what the logger received (a reset's gap was never emitted,
but for what the transmit ring held when the MCU restarted)."""

import math

import numpy as np
import pytest

from devicekit import read_json, run_log
from protocol import Recording

pytestmark = pytest.mark.device


def log(tmp_path, faults, seconds, speed="max"):
    out = str(tmp_path / "r")
    result = run_log(["--scenario", "stationary", "--faults", faults, "--speed", speed, "--seconds",
                      str(seconds), "--out", out], timeout=300)
    assert result.returncode == 0, result.stderr
    return read_json(out + ".json"), Recording.from_tlog(out + ".tlog"), result.stderr


def after_the_end(emu: dict, fault: str) -> int:
    """How many of the emulator's faults of a kind struck, at least 3 (the recording's), and the
    firmware's own count of what it recovered from agrees. The emulator counts its whole run: at
    --speed max its clock runs on while the logger drains the stream after the recording's end
    (after_end_discarded), where a loaded machine can meet one more."""
    n = emu["faults"][fault]
    assert n >= 3
    return n


def reconciles(manifest, rec, seconds):
    """Received + lost is the recording's length on the chip's own clock, and the tlog holds the
    received samples once each, in order."""
    period = 1e6 / manifest["clock"]["sample_rate_hz"]
    assert manifest["complete"] and manifest["samples_received"] == len(rec)
    assert manifest["samples_received"] + manifest["samples_lost"]["total"] == math.ceil(seconds * 1e6 / period - 0.25)
    assert (np.diff(rec.time_usec) > 0).all() or manifest["device_reboots"]


def test_a_hang_is_reset_by_the_watchdog_and_the_recording_reconciles(tmp_path):
    manifest, rec, stderr = log(tmp_path, "hang=20s", 65)
    emu = manifest["emulator"]
    lost = manifest["samples_lost"]
    reconciles(manifest, rec, 65)
    n = after_the_end(emu, "hangs")
    assert emu["resets"]["watchdog"] == n
    assert emu["firmware"]["resets_watchdog"] == n and emu["firmware"]["reset_cause"] == 0x20
    assert lost["watchdog_reset"] == lost["total"] > 0
    gaps = [g for g in manifest["gaps"] if g["cause"] == "watchdog_reset"]
    assert len(gaps) == 3 and sum(g["samples"] for g in gaps) == lost["total"]
    for g in gaps:  # from the last sample before the hang to the first after the reset
        assert g["end_device_s"] - g["start_device_s"] < 1.0
    assert [r["cause"] for r in manifest["board_resets"]][:3] == ["watchdog"] * 3 and len(manifest["board_resets"]) <= n
    assert 3 <= stderr.count("the board reset: reset by watchdog") <= n
    # every sample the board emitted reached the tlog, came past the end, or was in its ring at a reset
    assert (manifest["samples_received"] + manifest["after_end_discarded"] + emu["samples_dropped"]["reboot"]
            == emu["samples_emitted"])


def test_a_chip_reset_is_recovered_and_its_gap_is_the_sensors(tmp_path):
    manifest, rec, _ = log(tmp_path, "chip_reset=15s", 50)
    emu = manifest["emulator"]
    lost = manifest["samples_lost"]
    reconciles(manifest, rec, 50)
    n = after_the_end(emu, "chip_resets")
    assert emu["reboots"] == 0
    assert emu["firmware"]["imu_register_mismatches"] == n and emu["firmware"]["imu_resets"] == n
    assert lost["device_sensor"] == lost["total"] > 0 and manifest["accounting"]["board_skipped"] >= lost["total"]
    assert len([g for g in manifest["gaps"] if g["cause"] == "device"]) == 3  # the recording's own
    assert (manifest["samples_received"] + lost["total"] + manifest["after_end_discarded"]
            == emu["samples_emitted"])  # each slot of the gap counted by the board itself
    assert not manifest["board_resets"]


def test_a_brownout_is_recovered(tmp_path):
    manifest, rec, _ = log(tmp_path, "brownout=15s", 50)
    emu = manifest["emulator"]
    lost = manifest["samples_lost"]
    reconciles(manifest, rec, 50)
    n = after_the_end(emu, "brownouts")
    assert emu["resets"]["brownout"] == n
    assert emu["firmware"]["resets_brownout"] == n and emu["firmware"]["reset_cause"] == 0x04
    assert lost["brownout"] == lost["total"] > 0
    gaps = [g for g in manifest["gaps"] if g["cause"] == "brownout"]
    assert len(gaps) == 3 and all(g["end_device_s"] - g["start_device_s"] < 1.0 for g in gaps)


@pytest.mark.slow
def test_a_hang_at_a_set_speed(tmp_path):
    """At a set speed the board's clock runs with the host's (the logger's own latency counts in
    device time); the recording starts after the handshake, so it meets two or three hangs."""
    manifest, rec, _ = log(tmp_path, "hang=8s", 20, speed="5")
    reconciles(manifest, rec, 20)
    gaps = [g for g in manifest["gaps"] if g["cause"] == "watchdog_reset"]
    assert len(gaps) >= 2 and all(g["end_device_s"] - g["start_device_s"] < 1.0 for g in gaps)
    assert manifest["samples_lost"]["watchdog_reset"] == manifest["samples_lost"]["total"]
