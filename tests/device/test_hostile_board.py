"""razor-log while another program talks to the same board (razor-emu in its own process behind a
real pty; the other program writes pymavlink frames to the port, as a ground station would): it
stops the stream, reboots the board, changes its rate or its gyro range, floods it with PARAM_SETs.
What the board reports wins: razor-log asks for a stopped stream again, sees a reboot as one,
follows a change of rate or range (the manifest records each with its time), counts every sample
the recording lost with its cause, and never waits without a limit."""

import math
import os
import signal
import subprocess
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from devicekit import read_json, wait_for
from helpers import script
from protocol import Recording
from protocol.sensors import gyro_scale

pytestmark = pytest.mark.device

OTHER = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)  # another ground station


def another_program(port, *msgs):
    """Frames written to the board's port by a second process's own file handle: the board hears
    them as it hears razor-log (and razor-log hears the board's answers)."""
    fd = os.open(port, os.O_WRONLY | os.O_NOCTTY)
    try:
        os.write(fd, b"".join(m.pack(OTHER) for m in msgs))
    finally:
        os.close(fd)


def command(cmd, *params):
    p = list(params) + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(1, 200, cmd, 0, *p)


def param_set(name, value):
    return mavlink.MAVLink_param_set_message(1, 200, name.encode(), value, mavlink.MAV_PARAM_TYPE_UINT16)


def start_log(dev, out, seconds):
    return subprocess.Popen(script("razor-log") + ["--port", dev.port, "--seconds", str(seconds), "--out", out],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def once_logging(out, samples=150):
    wait_for(lambda: (read_json(out + ".json") or {}).get("samples_received", 0) >= samples, 60,
             f"{samples} samples logged")


def stopped_with_one_line(code, stderr, out, line, reason):
    """razor-log stopped with exit 1 and one error line (no traceback) saying `line`, its data intact,
    and a manifest that says it is not complete, why, and what the tlog holds."""
    manifest = read_json(out + ".json")
    errors = [e for e in stderr.splitlines() if "error:" in e]
    assert code == 1 and len(errors) == 1 and "Traceback" not in stderr, stderr
    assert line in errors[0] and "intact" in errors[0]
    assert not manifest["complete"] and manifest["stop_reason"].startswith(reason)
    assert manifest["samples_received"] == len(Recording.from_tlog(out + ".tlog")) > 0


def finish(proc, timeout):
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        stdout, stderr = proc.communicate()
        raise AssertionError(f"razor-log still running after {timeout} s: {stderr[-600:]}")
    return proc.returncode, stdout, stderr


def reconciles_with_the_board(manifest, emu):
    """Every sample the board emitted was received or came past the end; the recording's own
    samples it never emitted (its stream off) are lost as stream_stopped; the gap list and the
    loss totals agree."""
    lost = manifest["samples_lost"]
    assert (manifest["samples_received"] + lost["total"] - lost["stream_stopped"] + manifest["after_end_discarded"]
            == emu["samples_emitted"]), (manifest["samples_received"], lost, manifest["after_end_discarded"], emu)
    assert sum(g["samples"] for g in manifest["gaps"] if g.get("samples") is not None) == lost["total"]


@pytest.mark.slow
def test_a_stream_stopped_by_another_program_is_asked_for_again(device_factory, tmp_path):
    """SET_MESSAGE_INTERVAL(HIGHRES_IMU, -1) from another program: the board's HEARTBEAT says it is
    not streaming, razor-log asks for the stream again, and the samples of the stop are lost as
    stream_stopped; the run ends at its length (it hung at "0:00:03 of 0:00:10" for ever)."""
    dev = device_factory(speed="2", needs_emulator=True)
    out = str(tmp_path / "s")
    proc = start_log(dev, out, 10)
    once_logging(out)
    another_program(dev.port, command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 105, -1))
    code, stdout, stderr = finish(proc, 60)
    emu = dev.stop()
    manifest = read_json(out + ".json")
    assert code == 0 and manifest["complete"], stderr
    lost = manifest["samples_lost"]
    assert 0 < lost["stream_stopped"] < 400 and "asking for it again" in stderr
    period = 1e6 / manifest["clock"]["sample_rate_hz"]
    assert manifest["samples_received"] + lost["total"] == math.ceil(10e6 / period - 0.25)
    assert [g["cause"] for g in manifest["gaps"] if g["cause"] == "stream_stopped"] == ["stream_stopped"]
    reconciles_with_the_board(manifest, emu)


@pytest.mark.slow
def test_a_board_that_goes_quiet_stops_the_run_with_one_line(device_factory, tmp_path):
    """The board goes quiet with its port open (the emulator's process stopped, SIGSTOP: no
    HEARTBEAT, no answer): razor-log asks for the stream a few times, then stops with one line and
    a manifest that says so, within half a minute (it waited for ever)."""
    dev = device_factory(speed="1", needs_emulator=True)
    out = str(tmp_path / "q")
    proc = start_log(dev, out, 60)
    once_logging(out)
    dev.proc.send_signal(signal.SIGSTOP)
    quiet = time.monotonic()
    try:
        code, stdout, stderr = finish(proc, 60)
    finally:
        dev.proc.send_signal(signal.SIGCONT)
    waited = time.monotonic() - quiet
    stopped_with_one_line(code, stderr, out, "the board stopped streaming: no sample for", "stream stopped")
    assert 10 < waited < 40


@pytest.mark.slow
def test_a_board_unplugged_for_good_stops_the_run_with_one_line(device_factory, tmp_path):
    """The board unplugged partway into a 12 s recording (its clock from 990 s, the cable out at
    1000 s for 999 s: the 10 s leave a loaded machine time to start razor-log) and never plugged
    again: razor-log waits for it as long as the rest of the recording would take and
    REPLUG_GRACE_S more, then stops with one line and a manifest that says so (it waited for ever)."""
    from host.acquire.logger import REPLUG_GRACE_S

    dev = device_factory(speed="1", faults="unplug=1000s/999s", args=["--uptime", "990"], needs_emulator=True)
    out = str(tmp_path / "u")
    proc = start_log(dev, out, 12)
    once_logging(out, 100)
    wait_for(lambda: not os.path.lexists(dev.port), 30, "the board unplugged")
    gone = time.monotonic()
    code, stdout, stderr = finish(proc, 120)
    waited = time.monotonic() - gone
    stopped_with_one_line(code, stderr, out, "the board has been gone", "board gone")
    assert REPLUG_GRACE_S < waited < REPLUG_GRACE_S + 30


@pytest.mark.slow
def test_a_reboot_by_another_program_is_seen_and_the_run_goes_on(device_factory, tmp_path):
    """PREFLIGHT_REBOOT from another program: the board says why it reset, razor-log counts the
    reboot and its gap (device_reboot) and streams again."""
    dev = device_factory(speed="2", needs_emulator=True)
    out = str(tmp_path / "b")
    proc = start_log(dev, out, 10)
    once_logging(out)
    another_program(dev.port, command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1))
    code, stdout, stderr = finish(proc, 60)
    emu = dev.stop()
    manifest = read_json(out + ".json")
    assert code == 0 and manifest["complete"], stderr
    assert manifest["device_reboots"] == 1 and emu["reboots"] == 1
    lost = manifest["samples_lost"]
    assert lost["device_reboot"] > 0 and lost["total"] == lost["device_reboot"] + lost["crc"] + lost["sequence_gap"]
    period = 1e6 / manifest["clock"]["sample_rate_hz"]
    assert manifest["samples_received"] + lost["total"] == math.ceil(10e6 / period - 0.25)


@pytest.mark.slow
def test_a_rate_changed_by_another_program_is_followed(device_factory, tmp_path):
    """IMU_ODR_HZ set to 50 by another program mid-log: the manifest records the change with its
    time, the accounting counts the rest of the recording at 50 Hz, and the losses and the gap
    list agree (it said complete with 602 received and 1 lost, its gap list holding 400)."""
    dev = device_factory(speed="2", needs_emulator=True)
    out = str(tmp_path / "r")
    proc = start_log(dev, out, 10)
    once_logging(out, 250)
    another_program(dev.port, param_set("IMU_ODR_HZ", 50))
    code, stdout, stderr = finish(proc, 60)
    emu = dev.stop()
    manifest = read_json(out + ".json")
    assert code == 0 and manifest["complete"], stderr
    changes = [c for c in manifest["param_changes"] if c["name"] == "IMU_ODR_HZ"]
    assert len(changes) == 1 and changes[0]["value"] == 50 and changes[0]["previous"] == 100
    assert changes[0]["host"].endswith("Z") and 2.4 < changes[0]["device_s"] - manifest["accounting"]["first_usec"] * 1e-6 < 8
    assert manifest["params"]["IMU_ODR_HZ"] == 50 and manifest["rate_hz"] == 50
    lost = manifest["samples_lost"]
    assert lost["total"] <= 3, lost  # the chip's reconfiguration, at most
    rec = Recording.from_tlog(out + ".tlog")
    assert len(rec) == manifest["samples_received"]
    at = changes[0]["device_s"] * 1e6
    steps = np.diff(rec.time_usec)
    assert 9_900 < np.median(steps[rec.time_usec[1:] <= at]) < 10_100
    assert 19_900 < np.median(steps[rec.time_usec[:-1] > at]) < 20_100
    # per rate segment: 100 Hz to the change, 50 Hz after it, to the recording's end
    first = manifest["accounting"]["first_usec"]
    expected = (at - first) / 10_000 + (first + 10e6 - at) / 20_000
    assert abs(manifest["samples_received"] + lost["total"] - expected) <= 4  # the chip's own clock: 0.2 % slow
    reconciles_with_the_board(manifest, emu)


@pytest.mark.slow
def test_a_param_set_flood_changing_the_gyro_range_is_followed(device_factory, tmp_path):
    """Three hundred PARAM_SETs at once from another program, walking IMU_GYRO_FSR through its
    ranges and leaving it at 250 deg/s: the board applies them (the data's step becomes 250 deg/s'
    count), and the manifest and razor-emu's counters say 250, with the change's time (they said
    2000)."""
    dev = device_factory(speed="2", needs_emulator=True)
    out = str(tmp_path / "f")
    proc = start_log(dev, out, 8)
    once_logging(out)
    walk = [2000, 1000, 500] * 100
    another_program(dev.port, *[param_set("IMU_GYRO_FSR", v) for v in walk[:-1] + [250]])
    code, stdout, stderr = finish(proc, 60)
    emu = dev.stop()
    manifest = read_json(out + ".json")
    assert code == 0 and manifest["complete"], stderr
    assert manifest["params"]["IMU_GYRO_FSR"] == 250 and emu["params"]["IMU_GYRO_FSR"] == 250
    changes = [c for c in manifest["param_changes"] if c["name"] == "IMU_GYRO_FSR"]
    assert changes and changes[-1]["value"] == 250 and changes[0]["previous"] == 2000
    rec = Recording.from_tlog(out + ".tlog")
    assert {2000, 1000, 500, 250} <= set(rec.meta["params_seen"]["IMU_GYRO_FSR"])  # every range it had
    after = rec.time_usec > changes[-1]["device_s"] * 1e6 + 100_000  # the chip configured by then
    assert after.sum() > 200
    counts = rec.gyro[after] / gyro_scale(250)
    assert np.abs(counts - np.round(counts)).max() < 1e-3  # whole counts of the 250 deg/s range
    before = rec.time_usec < changes[0]["device_s"] * 1e6
    assert np.abs(rec.gyro[before] / gyro_scale(2000) - np.round(rec.gyro[before] / gyro_scale(2000))).max() < 1e-3
    reconciles_with_the_board(manifest, emu)


@pytest.mark.slow
def test_gap_host_times_span_the_gap(device_factory, tmp_path):
    """Bit errors at speed 1: every gap whose device span is > 0 has a host start before its end
    (samples of one read share the read's host time: 3 gaps in 12 had start == end)."""
    dev = device_factory(speed="1", faults="flip=3e-4", needs_emulator=True)
    out = str(tmp_path / "g")
    proc = start_log(dev, out, 10)
    code, stdout, stderr = finish(proc, 60)
    dev.stop()
    manifest = read_json(out + ".json")
    assert code == 0, stderr
    gaps = [g for g in manifest["gaps"] if g.get("end_device_s") is not None]
    assert len(gaps) >= 5
    for g in gaps:
        assert g["start"] < g["end"], g  # ISO times to the millisecond: a gap of a period or more
