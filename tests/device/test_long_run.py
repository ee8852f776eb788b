"""Seven emulated hours at 100 Hz through faults (byte errors, unplug/replug every emulated hour) and
a kill -9 of the logger followed by --resume: nothing that arrived intact is lost or duplicated,
and the logger's count of received plus lost samples equals what the device emitted (with what it
sent past the recording's end, discarded). The duration requested is the duration logged, at any
speed, across resumed runs too."""

import datetime as dt
import math
import signal
import subprocess

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from helpers import script
from devicekit import read_json, run_log, wait_for
from host.acquire.link import READ_CHUNK
from protocol import Recording

pytestmark = pytest.mark.device

SPEED = "max"  # 7 h of device time as fast as the logger takes it (the 2 s unplugs run on meanwhile)
READ_CHUNK_FRAMES = READ_CHUNK // 60 + 1  # what a killed logger can hold undecoded: one read
# what the pty's kernel side holds at the kill, which the resumed logger flushes on opening it:
# a tty's flip buffers (Linux's TTYB_DEFAULT_MEM_LIMIT, 64 KiB) and n_tty's read buffer (4 KiB)
PTY_HELD_FRAMES = (64 * 1024 + 4096) // 60 + 1


@pytest.mark.slow
def test_seven_emulated_hours_with_faults_and_a_crash(device_factory, tmp_path):
    dev = device_factory(sim="stationary", speed=SPEED, seed=3, needs_emulator=True,
                         faults="flip=1e-6,unplug=3600s/2s")
    out = str(tmp_path / "seven")
    first = subprocess.Popen(script("razor-log") + ["--port", dev.port, "--hours", "7", "--out", out],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: (read_json(out + ".json") or {}).get("logged_s", 0) > 3.2 * 3600, 300,
             "3.2 emulated hours logged")
    first.send_signal(signal.SIGKILL)
    first.wait()
    before = Recording.from_tlog(out + ".tlog", warn=False)  # readable after the crash
    at_kill = read_json(out + ".json")  # the last manifest the killed logger wrote
    # every sample it had counted is on disk, but for what it held in its last read; how many were
    # lost on the way depends on the faults and on how busy the machine is (each one counted): the
    # accounting below holds whatever the load
    assert len(before) >= at_kill["samples_received"] - READ_CHUNK_FRAMES
    assert len(before) + at_kill["samples_lost"]["total"] > 0.99 * 3.2 * 3600 * 100
    assert len(before) > 0.5 * 3.2 * 3600 * 100  # however loaded, most of it arrived

    resumed = run_log(["--port", dev.port, "--resume", out], timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    emulator = dev.stop()
    manifest = read_json(out + ".json")

    rec = Recording.from_tlog(out + ".tlog")
    t = rec.time_usec
    period = emulator["hardware_model"]["imu_period_us"]  # the chip's own clock, not 10 ms
    assert (np.diff(t) > 0).all()  # every sample once, in order
    steps = np.diff(t) / period
    assert np.abs(steps - np.round(steps)).max() < 0.01  # whole periods of the chip's apart
    assert manifest["complete"] and manifest["stop_reason"] == "finished"
    assert manifest["samples_received"] == len(rec)
    lost = manifest["samples_lost"]
    # the span of the samples received: the whole 7 h but for samples lost at its very end
    assert 7 * 3600 - (lost["total"] + 1) * period * 1e-6 <= manifest["logged_s"] <= 7 * 3600 + period * 1e-6
    # 7 h of device time: as many samples as the chip's periods in it, not 7 h x 100 Hz
    assert manifest["samples_received"] + lost["total"] == pytest.approx(7 * 3600e6 / period, abs=1)
    assert (manifest["samples_received"] + lost["total"] + manifest["after_end_discarded"]
            == emulator["samples_emitted"])
    assert lost["total"] == sum(v for k, v in lost.items() if k != "total")
    assert emulator["faults"]["unplugs"] >= 5 and manifest["reconnects"] >= 5
    assert emulator["faults"]["bits_flipped"] > 0 and manifest["crc_errors"] > 0 and lost["crc"] > 0
    assert lost["disconnected"] > 0  # unplugs and the logger's own downtime
    assert len(manifest["sessions"]) == 2
    # what the emulator wrote whole is in the tlog, but for what the killed logger held unread (its
    # last read and the pty's buffers) and what it sent past the recording's end
    assert 0 <= emulator["samples_sent"] - len(rec) <= (READ_CHUNK_FRAMES + PTY_HELD_FRAMES
                                                        + manifest["after_end_discarded"])

    # pymavlink's parser takes every record of the file as one whole MAVLink message, and its
    # HIGHRES_IMU are ours to the microsecond
    imu = [m.time_usec for m in pymavlink_messages(out + ".tlog") if m.get_type() == "HIGHRES_IMU"]
    assert np.array_equal(np.array(imu, dtype=np.int64), rec.time_usec)


def pymavlink_messages(path):
    """Each record of a tlog (an 8-byte time, then one frame) given to pymavlink's parser on its
    own: it checks the frame's magic, length and CRC and decodes it, and a record must make one
    message. The records are framed here from the MAVLink header, not by protocol.tlog, so that
    the check does not lean on the reader it checks. (mavutil's tlog reader does the same at about
    a ninth of the speed: for this file, a fifth of the whole suite's CPU time.)"""
    data = memoryview(open(path, "rb").read())
    mav = mavlink.MAVLink(None)
    pos = 0
    while pos < len(data):
        frame = pos + 8
        length = (12 + data[frame + 1] + (13 if data[frame + 2] & mavlink.MAVLINK_IFLAG_SIGNED else 0)
                  if data[frame] == mavlink.PROTOCOL_MARKER_V2 else 8 + data[frame + 1])
        pos = frame + length
        messages = mav.parse_buffer(data[frame:pos])
        assert messages is not None and len(messages) == 1, f"record at byte {frame - 8}"
        yield messages[0]
    assert pos == len(data)  # no record cut short


@pytest.mark.slow
def test_kill_and_resume_with_the_emulator_in_tow(tmp_path):
    """razor-log --scenario: the emulated board dies with the killed logger; on --resume (no
    --scenario: the manifest says which emulator) a new one starts where the board's clock would
    be, so device time runs on and the downtime is a gap."""
    out = str(tmp_path / "emu")
    first = subprocess.Popen(script("razor-log") + ["--scenario", "stationary", "--speed", "20",
                                                    "--minutes", "20", "--out", out],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: (read_json(out + ".json") or {}).get("samples_received", 0) > 3000, 120, "samples")
    first.send_signal(signal.SIGKILL)
    first.wait()
    resumed = run_log(["--resume", out], timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    manifest = read_json(out + ".json")
    assert manifest["source"] == {"kind": "emulator", "scenario": "stationary", "speed": "20",
                                  "faults": None, "seed": 0, "chip_ppm": None}
    rec = Recording.from_tlog(out + ".tlog")
    assert (np.diff(rec.time_usec) > 0).all()
    # (the new board's clock is not in phase with the first one's: within one period; and the span
    # of the samples received is shorter by any lost at the very end)
    rate = manifest["clock"]["sample_rate_hz"]  # 100 Hz on the chip's own clock
    lost_s = manifest["samples_lost"]["total"] / rate
    assert manifest["complete"] and 20 * 60 - lost_s - 0.011 <= manifest["logged_s"] <= 20 * 60 + 0.011
    assert manifest["samples_received"] + manifest["samples_lost"]["total"] == pytest.approx(20 * 60 * rate, abs=1)
    assert manifest["samples_lost"]["disconnected"] > 0 and manifest["device_reboots"] == 0, \
        (manifest["samples_lost"], manifest["gaps"], resumed.stderr[-2000:])  # what a rare failure shows
    assert len(rec) == manifest["samples_received"]
    assert [s["stop_reason"] for s in manifest["sessions"]] == [None, "finished"]
    # the logger's downtime is listed as the gap it was: from the last sample before the kill to
    # the first after the resume, by the tlog's own host stamps
    down = [g for g in manifest["gaps"] if g["cause"] == "disconnected" and g.get("samples")]
    assert len(down) == 1
    i = int(np.argmax(np.diff(rec.time_usec)))
    stamp = lambda usec: dt.datetime.fromtimestamp(usec * 1e-6, dt.timezone.utc)
    start, end = (dt.datetime.fromisoformat(down[0][k].replace("Z", "+00:00")) for k in ("start", "end"))
    assert abs((start - stamp(rec.host_usec[i])).total_seconds()) < 0.002
    assert abs((end - stamp(rec.host_usec[i + 1])).total_seconds()) < 0.002
    assert (end - start).total_seconds() > 0.5  # the kill, the emulator's restart, the handshake
    assert down[0]["samples"] == round(np.diff(rec.time_usec)[i] * rate / 1e6) - 1
    # every gap is listed: together they are every sample lost
    assert sum(g.get("samples") or 0 for g in manifest["gaps"]) == manifest["samples_lost"]["total"]
    assert manifest["gaps_unlisted"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("speed", ["max", "1"])
def test_the_requested_duration_is_the_duration_logged(tmp_path, speed):
    """--seconds 2 is 2 s of device time at any speed (at 100 Hz on the chip's own clock, 200 samples
    give or take one): what the board sends while its stream
    stops is past the end, neither written nor lost (after_end_discarded). Emulated time at a
    speed other than 1 has no clock rate or TIMESYNC beside the host's, and a note says why."""
    out = str(tmp_path / "two")
    result = run_log(["--scenario", "stationary", "--speed", speed, "--seconds", "2", "--out", out],
                     timeout=120)
    assert result.returncode == 0, result.stderr
    manifest = read_json(out + ".json")
    rec = Recording.from_tlog(out + ".tlog")
    period = manifest["emulator"]["hardware_model"]["imu_period_us"]  # the chip's own: 2 s holds
    assert len(rec) == manifest["samples_received"] == math.ceil(2e6 / period - 0.25)  # 2 s / its period
    assert manifest["samples_lost"]["total"] == 0
    assert np.abs(np.diff(rec.time_usec) - period).max() <= 5
    assert manifest["logged_s"] == pytest.approx(2.0, abs=period * 1e-6)
    assert f"logged 0:00:02 of 0:00:02, {len(rec)} samples" in result.stderr
    assert len(rec) + manifest["after_end_discarded"] == manifest["emulator"]["samples_emitted"]
    clock, sync = manifest["clock"], manifest["sessions"][-1]["timesync"]
    if speed == "max":
        assert clock["device_rate_ppm"] is None and clock["timesync"] is None and sync is None
        assert clock["note"] == "emulated time at speed max: not comparable with the host clock"
    else:
        assert "note" not in clock and clock["timesync"] == sync and 0 < sync["rtt_s"] < 0.5
