"""The emulated board behind a real pty, spoken to by clients we did not write (pymavlink's mavutil,
pyserial) and by our own decoder: handshake, parameters, stream control, faults that reconcile,
no hang when nobody reads, garbage from the host."""

import math
import os
import time

import numpy as np
import pytest
import serial
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from firmware_emu.emulator import emulated_board
from firmware_emu.board import Board
from firmware_emu.native import DEFAULT_CHIP_PPM
from helpers import on_the_chip_clock
from firmware_emu.sources import ReplaySource, SimSource
from protocol import Encoder, Recording, StreamDecoder, params, sensors
from protocol.codec import HOST_COMPONENT, HOST_SYSTEM
from protocol.recording import MAG_FIELDS, unwrap_micros32


def connect(emu, stream=True):
    """mavutil on the port; with stream, start HIGHRES_IMU at every sample (off at boot)."""
    conn = mavutil.mavlink_connection(emu.path, baud=115200, dialect="common",
                                      source_system=HOST_SYSTEM, source_component=HOST_COMPONENT)
    hb = conn.wait_heartbeat(timeout=5)
    assert hb is not None, "no HEARTBEAT from the emulator"
    conn.target_component = hb.get_srcComponent()  # as MAVProxy's --target-component does
    if stream:
        set_interval(conn, 0)
    return conn


def set_interval(conn, interval_us):
    """MAV_CMD_SET_MESSAGE_INTERVAL for HIGHRES_IMU: 0 every sample, -1 off."""
    conn.mav.command_long_send(1, 200, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                               mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, interval_us, 0, 0, 0, 0, 0)


START_STREAM = Encoder(HOST_SYSTEM, HOST_COMPONENT).encode(mavlink.MAVLink_command_long_message(
    1, 200, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 0, 0, 0, 0, 0, 0))


def open_streaming(path):
    """pyserial on the port, stream started with a raw COMMAND_LONG frame."""
    port = serial.serial_for_url(path, timeout=0.05)
    port.write(START_STREAM)
    return port


def recv(conn, kind, timeout=3.0, cond=lambda m: True):
    end = time.time() + timeout
    while time.time() < end:
        msg = conn.recv_match(type=kind, blocking=True, timeout=0.2)
        if msg is not None and cond(msg):
            return msg
    raise AssertionError(f"no {kind} within {timeout} s")


def fetch_all_params(conn, timeout_s=5.0) -> dict:
    """Every PARAM_VALUE the board answers a PARAM_REQUEST_LIST with, by name (pymavlink's way)."""
    conn.param_fetch_all()
    got = {}
    end = time.time() + timeout_s
    while len(got) < len(params.PARAMS) and time.time() < end:
        msg = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
        if msg:
            got[msg.param_id] = msg.param_value
    return got


def imu_samples(conn, n, timeout=5.0):
    out = []
    end = time.time() + timeout
    while len(out) < n and time.time() < end:
        msg = conn.recv_match(type="HIGHRES_IMU", blocking=True, timeout=0.2)
        if msg is not None:
            out.append(msg)
    assert len(out) == n, f"got {len(out)} of {n} samples"
    return out


def test_mavutil_gets_heartbeat_parameters_and_stream():
    with emulated_board(SimSource("stationary"), speed=1.0) as emu:
        conn = connect(emu, stream=False)
        assert conn.recv_match(type="HIGHRES_IMU", blocking=True, timeout=0.5) is None  # off at boot
        set_interval(conn, 0)
        assert conn.target_system == 1 and conn.target_component == mavlink.MAV_COMP_ID_IMU
        assert fetch_all_params(conn) == params.defaults()
        samples = imu_samples(conn, 50)
        t = np.array([m.time_usec for m in samples])
        assert on_the_chip_clock(emu.native, t)
        assert samples[-1].zacc < -9  # level, at rest: z reads about -g
        conn.close()


def test_param_set_takes_effect_and_reads_back():
    with emulated_board(SimSource("stationary"), speed=1.0) as emu:
        conn = connect(emu)
        conn.param_set_send("IMU_GYRO_FSR", 250)
        echo = recv(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "IMU_GYRO_FSR")
        assert echo.param_value == 250
        conn.mav.param_request_read_send(1, 200, b"IMU_GYRO_FSR", -1)
        assert recv(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "IMU_GYRO_FSR").param_value == 250
        time.sleep(0.1)
        conn.recv_match(type="HIGHRES_IMU", blocking=False)
        later = imu_samples(conn, 30)[-10:]
        counts = np.array([m.xgyro for m in later]) / sensors.gyro_scale(250)
        np.testing.assert_allclose(counts, np.rint(counts), atol=1e-3)  # the new quantisation
        # a value the table does not allow is refused and the old value announced
        conn.param_set_send("IMU_GYRO_FSR", 300)
        seen = {}
        end = time.time() + 3
        while len(seen) < 2 and time.time() < end:
            msg = conn.recv_match(type=["PARAM_VALUE", "STATUSTEXT"], blocking=True, timeout=0.2)
            if msg is not None:
                seen[msg.get_type()] = msg
        assert seen["PARAM_VALUE"].param_value == 250
        assert "IMU_GYRO_FSR = 300 is not allowed" in seen["STATUSTEXT"].text
        conn.close()


def test_rate_changes_are_measured_on_the_stream():
    with emulated_board(SimSource("stationary"), speed=1.0) as emu:
        conn = connect(emu)
        set_interval(conn, 50_000)
        ack = recv(conn, "COMMAND_ACK")
        assert ack.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and ack.result == mavlink.MAV_RESULT_ACCEPTED
        samples = imu_samples(conn, 12)
        assert on_the_chip_clock(emu.native, [m.time_usec for m in samples[2:]], every=5)
        conn.mav.command_long_send(1, 200, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 0,
                                   mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 0, 0, 0, 0, 0, 0)
        assert recv(conn, "MESSAGE_INTERVAL").interval_us == 50_000
        # the sensor rate itself: 200 Hz, the message interval back to every sample
        set_interval(conn, 0)
        conn.param_set_send("IMU_ODR_HZ", 200)
        recv(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "IMU_ODR_HZ" and m.param_value == 200)
        time.sleep(0.2)
        samples = imu_samples(conn, 200)
        assert on_the_chip_clock(emu.native, [m.time_usec for m in samples[-100:]])
        conn.close()


def test_commands_are_always_answered():
    with emulated_board(SimSource("stationary"), speed=1.0) as emu:
        conn = connect(emu)
        conn.mav.command_long_send(1, 200, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                   mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
        assert recv(conn, "COMMAND_ACK").result == mavlink.MAV_RESULT_ACCEPTED
        version = recv(conn, "AUTOPILOT_VERSION")
        assert version.uid == emu.board.describe()["uid"] != 0
        assert (version.vendor_id, version.product_id) == (0x1B4F, 0x9D0F)
        conn.mav.command_long_send(1, 200, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0)
        ack = recv(conn, "COMMAND_ACK", cond=lambda m: m.command == mavlink.MAV_CMD_NAV_TAKEOFF)
        assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
        conn.mav.timesync_send(0, 123456789)
        reply = recv(conn, "TIMESYNC", cond=lambda m: m.ts1 == 123456789)
        assert reply.tc1 > 0
        conn.close()
    # the uid is stable: another emulated board of the same make reports the same
    assert Board(SimSource("stationary")).describe()["uid"] == version.uid


def test_reboot_restarts_the_device_clock():
    with emulated_board(SimSource("stationary"), speed=1.0, uptime_s=100.0) as emu:
        conn = connect(emu)
        assert imu_samples(conn, 5)[-1].time_usec > 100_000_000
        conn.mav.command_long_send(1, 200, mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0,
                                   1, 0, 0, 0, 0, 0, 0)
        ack = recv(conn, "COMMAND_ACK", cond=lambda m: m.command == mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN)
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        hb = recv(conn, "HEARTBEAT", cond=lambda m: m.system_status == mavlink.MAV_STATE_STANDBY)
        assert hb.custom_mode == 0  # samples emitted since boot: none yet, the stream is off
        set_interval(conn, 0)
        recv(conn, "HIGHRES_IMU", cond=lambda m: m.time_usec < 5_000_000)
        assert emu.stats()["reboots"] == 1
        conn.close()


def test_ground_station_chatter_and_garbage_never_stop_the_stream():
    with emulated_board(SimSource("stationary"), speed=5.0) as emu:
        conn = connect(emu)
        rng = np.random.default_rng(0)
        for _ in range(20):
            conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            conn.mav.request_data_stream_send(1, 200, mavlink.MAV_DATA_STREAM_ALL, 4, 1)
            conn.write(rng.integers(0, 256, 500, dtype=np.uint8).tobytes())
            conn.mav.system_time_send(0, 0)  # a message the board has no use for
        before = imu_samples(conn, 10)[-1].time_usec
        after = imu_samples(conn, 200)[-1].time_usec
        assert after > before
        received = emu.stats()["host"]["received"]
        assert received.get("REQUEST_DATA_STREAM", 0) > 0 and received.get("HEARTBEAT", 0) > 0
        # REQUEST_DATA_STREAM (a ground station's habit) does not change the stream rate
        tail = imu_samples(conn, 20)
        assert on_the_chip_clock(emu.native, [m.time_usec for m in tail])
        conn.close()


def _drain(emu, port, decoder, seconds):
    out = []
    end = time.time() + seconds
    while time.time() < end:
        data = port.read(65536)
        out += decoder.feed(data) if data else decoder.idle()
    return out


@pytest.mark.parametrize("faults", ["flip=2e-4,drop=2e-5,garbage=2e-3", "stall=2s/0.5s"])
def test_fault_counters_reconcile_with_what_the_host_received(faults):
    with emulated_board(SimSource("stationary"), speed="max", faults=faults, seed=5,
                        params={"IMU_ODR_HZ": 1000}) as emu:
        port = open_streaming(emu.path)
        decoder = StreamDecoder()
        msgs = _drain(emu, port, decoder, 3.0)
        stats = emu.halt()  # the device stops; what it wrote is still in the pty
        msgs += _drain(emu, port, decoder, 0.5)
        msgs += decoder.finish()
        port.close()
    imu = [m for m in msgs if m.get_type() == "HIGHRES_IMU"]
    assert stats["samples_emitted"] > 5_000
    dropped = stats["samples_dropped"]["total"]
    assert stats["samples_emitted"] == (stats["samples_sent"] + stats["samples_damaged"]
                                        + dropped + stats["samples_pending"])
    assert len(imu) == stats["samples_sent"]  # every intact frame arrived, no damaged one passed
    t = np.array([m.time_usec for m in imu])
    assert (np.diff(t) > 0).all()
    period = stats["hardware_model"]["imu_period_us"]  # the chip's own, against the board's clock
    lost_by_time = int(round((t[-1] - t[0]) / period) + 1 - t.size)
    if faults.startswith("flip"):
        assert stats["faults"]["bits_flipped"] > 0 and stats["faults"]["garbage_bursts"] > 0
        assert stats["samples_damaged"] > 0 and decoder.stats.crc_errors > 0
    else:
        assert stats["faults"]["stalls"] >= 1 and stats["samples_dropped"]["overflow"] > 0
        assert b"tx buffer full" in b"".join(m.text.encode() for m in msgs if m.get_type() == "STATUSTEXT")
    # the gaps in device time are samples lost on the way (some may precede the first received)
    assert 0 < lost_by_time <= stats["samples_damaged"] + dropped


def test_at_max_speed_the_board_runs_ahead_of_a_slow_host_within_the_host_buffers():
    """--speed max: while the pty is full the board runs on, its frames queued for the pty (a
    thread writes them as the pty takes them) within the host's buffers of the USB model; a host
    that reads a little at a time, with pauses, gets every sample, in order, none lost, damaged or
    dropped, and the counts reconcile exactly."""
    from firmware_emu.emulator import QUEUE_BYTES, WRITE_CHUNK
    with emulated_board(SimSource("stationary"), speed="max") as emu:
        port = open_streaming(emu.path)
        decoder = StreamDecoder()
        msgs, most = [], 0
        end = time.time() + 3.0
        while time.time() < end:
            msgs += decoder.feed(port.read(4096))
            most = max(most, len(emu._pending))
            time.sleep(0.005)  # a slow host: the board waits for it, ahead by the queue at most
        stats = emu.halt()
        msgs += _drain(emu, port, decoder, 0.5)
        msgs += decoder.finish()
        port.close()
    imu = [m for m in msgs if m.get_type() == "HIGHRES_IMU"]
    assert stats["samples_dropped"]["total"] == 0 and stats["samples_damaged"] == 0
    assert stats["samples_emitted"] == stats["samples_sent"] + stats["samples_pending"]
    assert len(imu) == stats["samples_sent"] > 2_000
    t = np.array([m.time_usec for m in imu])
    assert (np.diff(t) > 0).all()
    period = stats["hardware_model"]["imu_period_us"]
    assert int(round((t[-1] - t[0]) / period)) + 1 == t.size  # no sample missing between
    assert QUEUE_BYTES // 2 < most <= QUEUE_BYTES + WRITE_CHUNK  # it ran ahead, and no further


def test_nothing_hangs_when_nobody_reads():
    with emulated_board(SimSource("stationary"), speed=20.0, stream_on_boot=True) as emu:
        time.sleep(1.5)
        stats = emu.stats()
        assert emu._thread.is_alive()
        assert stats["samples_dropped"]["overflow"] > 0  # the device dropped its oldest samples
        assert stats["heartbeats"] >= 20  # and kept running
        conn = connect(emu)  # a late host still gets a working board
        imu_samples(conn, 20)
        conn.close()


def test_unplug_and_replug_repoint_the_link(tmp_path):
    link = str(tmp_path / "ttyRAZOR")
    with emulated_board(SimSource("stationary"), speed=1.0, faults="unplug=2s/0.3s", link=link,
                        stream_on_boot=True) as emu:
        first = os.readlink(link)
        seen_gone = False
        end = time.time() + 4
        while time.time() < end:
            if not os.path.lexists(link):
                seen_gone = True
            elif seen_gone:
                break
            time.sleep(0.01)
        assert seen_gone and os.path.islink(link)  # gone, then back (the pty name may repeat)
        port = serial.serial_for_url(link, timeout=0.05)  # the same path works again
        msgs = _drain(emu, port, StreamDecoder(), 0.3)
        port.close()
        assert any(m.get_type() == "HIGHRES_IMU" for m in msgs)
        stats = emu.stats()
        assert stats["faults"]["unplugs"] >= 1
        assert stats["samples_dropped"]["disconnected"] > 0
    assert first.startswith("/dev/pts/")
    assert not os.path.lexists(link)  # removed when the emulator stops


def test_naive_firmware_clock_wraps_at_32_bits():
    start = 2**32 / 1e6 - 2.5  # 2.5 s before micros() wraps
    with emulated_board(SimSource("stationary"), speed=1.0, faults="naive", uptime_s=start) as emu:
        conn = connect(emu)
        t = np.array([m.time_usec for m in imu_samples(conn, 300)])
        conn.close()
        assert t.max() < 2**32 and (np.diff(t) < 0).sum() == 1  # one wrap
        unwrapped, wraps = unwrap_micros32(t)
        assert wraps == 1 and on_the_chip_clock(emu.native, unwrapped)


@pytest.mark.parametrize("start_after_s", [0.0, 0.1, 1.5])
def test_replay_streams_the_recording(tmp_path, start_after_s, simulated):
    """Whenever the host starts the stream (as the board boots, with the AK8963 not yet measuring
    at 0.1 s, or later, with the two chips' grids in another phase), every recorded sample plays,
    each recorded magnetometer reading with it."""
    rec, _ = simulated("thesis", 5.0, seed=1)
    rec.to_tlog(tmp_path / "r.tlog")
    source = ReplaySource(Recording.from_tlog(tmp_path / "r.tlog"), path=str(tmp_path / "r.tlog"))
    with emulated_board(source, speed="max") as emu:
        time.sleep(start_after_s)
        port = open_streaming(emu.path)
        decoder = StreamDecoder()
        msgs = _drain(emu, port, decoder, 1.5)
        port.close()
    imu = [m for m in msgs if m.get_type() == "HIGHRES_IMU"]
    assert len(imu) == len(rec)
    # the board's own clock, the recording's spacing; the chip measures the recorded values again
    # (the chip runs at the recording's measured rate; each time stamp its own interrupt's)
    np.testing.assert_allclose(np.diff([m.time_usec for m in imu]), np.diff(rec.time_usec), atol=8)
    for axis, column in (("xgyro", rec.gyro[:, 0]), ("zacc", rec.accel[:, 2])):
        np.testing.assert_array_equal([getattr(m, axis) for m in imu], column.astype(np.float32))
    # the emulated AK8963 measures on its own clock: the same readings, at other samples
    fresh = [m.ymag for m in imu if m.fields_updated & MAG_FIELDS]
    recorded = list(rec.mag[rec.fresh(MAG_FIELDS), 1].astype(np.float32))
    assert len(fresh) >= len(recorded) - 2 and set(fresh) <= set(recorded)


def test_a_ground_station_that_never_asks_gets_the_stream_with_razor_emu_stream():
    """What MAVProxy-style ground stations do: wait for a HEARTBEAT, fetch the parameters, ask
    for data streams the old way (REQUEST_DATA_STREAM), never SET_MESSAGE_INTERVAL."""
    import subprocess

    from helpers import script

    proc = subprocess.Popen(script("razor-emu") + ["--scenario", "stationary", "--stream"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        path = proc.stdout.readline().strip()
        conn = mavutil.mavlink_connection(path, baud=115200, dialect="common",
                                          source_system=HOST_SYSTEM, source_component=HOST_COMPONENT)
        hb = conn.wait_heartbeat(timeout=5)
        assert hb is not None and conn.target_system == 1
        conn.target_component = hb.get_srcComponent()
        conn.mav.request_data_stream_send(1, 200, mavlink.MAV_DATA_STREAM_ALL, 4, 1)
        assert fetch_all_params(conn) == params.defaults()
        samples = imu_samples(conn, 100)
        steps = np.diff([m.time_usec for m in samples])  # not throttled to 4 Hz: razor-emu's own chip
        assert np.abs(steps - 1e4 / (1 + DEFAULT_CHIP_PPM * 1e-6)).max() <= 5
        status = recv(conn, "SYS_STATUS")
        assert status.onboard_control_sensors_health == status.onboard_control_sensors_present == 7
        conn.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_hostile_commands_over_the_port_never_stop_the_emulated_board():
    """Every supported command with NaN, infinities, negative, huge and fractional parameters:
    each one DENIED, and the stream goes on (the firmware's own rules are in test_firmware)."""
    hostile = [(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 105, math.nan),
               (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 105, math.inf),
               (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 105, -math.inf),
               (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 105, 1e30),
               (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 105.5, 10_000),
               (mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, -1, 0),
               (mavlink.MAV_CMD_REQUEST_MESSAGE, math.inf, 0),
               (mavlink.MAV_CMD_REQUEST_MESSAGE, 22, 1e9),
               (mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, math.nan, 0),
               (mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1.5, 0),
               (mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, -math.inf, 0)]
    with emulated_board(SimSource("stationary"), speed=1.0) as emu:
        conn = connect(emu)
        assert recv(conn, "COMMAND_ACK").result == mavlink.MAV_RESULT_ACCEPTED  # the stream's start
        for command, p1, p2 in hostile:
            for send in (lambda: conn.mav.command_long_send(1, 200, command, 0, p1, p2, 0, 0, 0, 0, 0),
                         lambda: conn.mav.command_int_send(1, 200, 0, command, 0, 0, p1, p2, 0, 0, 0, 0, 0)):
                send()
                ack = recv(conn, "COMMAND_ACK", cond=lambda m: m.command == command)
                assert ack.result == mavlink.MAV_RESULT_DENIED, (command, p1, p2)
        samples = imu_samples(conn, 50)
        assert on_the_chip_clock(emu.native, [m.time_usec for m in samples])
        assert emu._thread.is_alive() and emu.error is None and emu.native.reboots == 0
        conn.close()
