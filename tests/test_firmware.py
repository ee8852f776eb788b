"""The C firmware core, compiled for the host and run on the emulated hardware (no pty): the
parameter table it was generated from, every command with good and hostile parameters, garbage
into its MAVLink parser, its 64-bit clock across micros() wraps, the driver's register writes,
missing sensors, a failing I2C bus, magnetometer overflows, the transmit ring, reboot."""

import ctypes
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings, strategies as st
from pymavlink.dialects.v20 import common as mavlink

from firmware_emu.board import DEFAULT_ASA, DEFAULT_SERIAL
from firmware_emu.faults import parse_faults
from firmware_emu.native import AK8963_ADDRESS, MPU9250_ADDRESS, library
from helpers import Bench, of_type, on_the_chip_clock
from protocol import Encoder, ParamError, params, sensors
from protocol.codec import HOST_COMPONENT, HOST_SYSTEM
from protocol.recording import MAG_FIELDS

START = mavlink.MAVLink_command_long_message(1, 200, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                            mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 0, 0, 0, 0, 0, 0)
HOSTILE = st.one_of(st.sampled_from([math.nan, math.inf, -math.inf, -1.0, -2.0, 0.0, 1.0, 1.5,
                                     105.0, 105.5, 1e30, -1e30, 2.0**31, 16777216.0, 65536.0]),
                    st.floats(allow_nan=True, allow_infinity=True, width=32))
FIXED = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def streaming_bench(**kw):
    bench = Bench(**kw)
    bench.send(START)
    bench.run(0.3)  # boot, the chips configured, the stream on
    return bench


def imu(msgs):
    return of_type(msgs, "HIGHRES_IMU")



# --- the parameter table --------------------------------------------------------------------

def test_the_firmware_table_is_the_protocol_table():
    bench = Bench()
    bench.send(mavlink.MAVLink_param_request_list_message(1, 200))
    values = of_type(bench.run(0.2), "PARAM_VALUE")
    assert [params.decode_param_id(m.param_id) for m in values] == [p.name for p in params.PARAMS]
    assert [m.param_type for m in values] == [p.type for p in params.PARAMS]
    assert [m.param_value for m in values] == [p.default for p in params.PARAMS]
    assert {m.param_count for m in values} == {len(params.PARAMS)}
    assert [m.param_index for m in values] == list(range(len(params.PARAMS)))


@FIXED
@given(index=st.integers(0, len(params.PARAMS) - 1), value=HOSTILE)
def test_param_set_accepts_exactly_what_protocol_params_allows(index, value):
    value = float(np.float32(value))  # what travels in PARAM_SET
    param = params.PARAMS[index]
    bench = Bench()
    bench.send(mavlink.MAVLink_param_set_message(1, 200, param.name.encode(), value, param.type))
    msgs = bench.run(0.05)
    echo = of_type(msgs, "PARAM_VALUE")
    assert len(echo) == 1
    try:
        expected = param.validate(value)
    except ParamError as exc:
        assert echo[0].param_value == param.default  # refused: the old value announced
        text = of_type(msgs, "STATUSTEXT")[0].text
        words = str(exc)[:50]  # the same words as protocol.params, as far as 50 characters go
        head, _, number = text.partition(" = ")
        assert head == param.name and text.split(" is not allowed")[-1] == words.split(" is not allowed")[-1]
        shown = float(number.split(" ")[0])
        assert shown == value or math.isclose(shown, value, rel_tol=1e-5) or (math.isnan(shown) and math.isnan(value))
    else:
        assert echo[0].param_value == expected


@pytest.mark.parametrize("param", params.PARAMS, ids=lambda p: p.name)
def test_a_param_set_of_every_parameter_reaches_the_registers(param):
    bench = streaming_bench()
    native = bench.native
    values = param.values or (param.range[0], param.range[1], 100.0)
    for value in values:
        bench.send(mavlink.MAVLink_param_set_message(1, 200, param.name.encode(), value, param.type))
        msgs = bench.run(max(0.5, 3.0 / value) if param.name == "IMU_ODR_HZ" else 0.5)
        assert of_type(msgs, "PARAM_VALUE")[-1].param_value == value
        mpu = lambda reg: native.peek(MPU9250_ADDRESS, reg)  # noqa: E731
        cntl1 = native.peek(AK8963_ADDRESS, 0x0A)
        samples = imu(msgs)
        if param.name == "IMU_ODR_HZ":
            assert mpu(0x19) == 1000 // int(value) - 1  # SMPLRT_DIV
            # the chip's own period (its clock against the MCU's), to the interrupt's jitter
            period = native.chip_config().imu_period_usec
            assert period == pytest.approx(1e6 / value / (1 + native.chip_ppm * 1e-6))
            assert on_the_chip_clock(native, [m.time_usec for m in samples[-2:]])
        elif param.name == "IMU_GYRO_FSR":
            assert (mpu(0x1B) >> 3) & 3 == sorted(sensors.GYRO_LSB_PER_DPS).index(value)
            counts = np.array([m.ygyro for m in samples[-5:]]) / sensors.gyro_scale(value)
            np.testing.assert_allclose(counts, np.rint(counts), atol=1e-3)
        elif param.name == "IMU_ACCEL_FSR":
            assert (mpu(0x1C) >> 3) & 3 == sorted(sensors.ACCEL_LSB_PER_G).index(value)
            counts = np.array([m.zacc for m in samples[-5:]]) / sensors.accel_scale(value)
            np.testing.assert_allclose(counts, np.rint(counts), atol=1e-3)
        elif param.name == "IMU_DLPF_HZ":
            cfg, acfg = sensors.DLPF_CONFIG[int(value)]
            assert mpu(0x1A) & 7 == cfg and mpu(0x1D) & 7 == acfg and mpu(0x1A) & 0x40
        elif param.name == "MAG_ODR_HZ":
            assert cntl1 & 0x0F == (0x02 if value == 8 else 0x06)
            fresh = np.flatnonzero([m.fields_updated & MAG_FIELDS for m in samples])
            chip = native.chip_config()  # each on its own clock
            assert np.mean(np.diff(fresh)) == pytest.approx(chip.mag_period_usec / chip.imu_period_usec, abs=0.5)
        elif param.name == "MAG_BITS":
            assert bool(cntl1 & 0x10) == (value == 16)
        elif param.name == "IMU_TX_BUF":
            assert native.pending <= value
    assert native.hw_counters()["ak_mode_violations"] == 0  # always through power-down


# --- commands -------------------------------------------------------------------------------

SUPPORTED = [mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
             mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
             mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, mavlink.MAV_CMD_PREFLIGHT_STORAGE]


def _valid(command, p1, p2):
    """The firmware's rule: what a command accepts (DENIED otherwise)."""
    whole = lambda v, lo, hi: math.isfinite(v) and lo <= v <= hi and v == int(v)  # noqa: E731
    if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
        return whole(p1, 0, 2**24 - 1) and p1 == 105 and whole(p2, -1, 2147483520)
    if command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
        return whole(p1, 0, 65535)
    if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
        if not whole(p1, 0, 2**24 - 1) or p1 not in (0, 1, 22, 148, 244, 253):
            return False
        return (p1 != 22 or whole(p2, 0, len(params.PARAMS) - 1)) and (p1 != 244 or whole(p2, 0, 65535))
    if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
        return math.isfinite(p1)
    if command == mavlink.MAV_CMD_PREFLIGHT_STORAGE:
        return whole(p1, 0, 4)
    return whole(p1, 0, 3)


@FIXED
@given(command=st.sampled_from(SUPPORTED), p1=HOSTILE, p2=HOSTILE, long=st.booleans())
def test_every_command_with_hostile_parameters_gets_one_ack_and_the_stream_goes_on(command, p1, p2, long):
    p1, p2 = float(np.float32(p1)), float(np.float32(p2))
    if command == mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN and p1 == 1:
        p1 = 0.0  # a real reboot is its own test
    bench = streaming_bench()
    before = bench.run(0.1)
    ack, msgs = bench.command(command, p1, p2, long=long)
    valid = _valid(command, p1, p2)
    if command == mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN and valid and p1 in (2, 3):
        assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
    elif command == mavlink.MAV_CMD_PREFLIGHT_STORAGE and valid and p1 != 1 and p1 != 2:
        # 0 loads the row, and the board has none; 3, 4 (sensor, module defaults): not from here
        assert ack.result == (mavlink.MAV_RESULT_FAILED if p1 == 0 else mavlink.MAV_RESULT_UNSUPPORTED)
    else:
        assert ack.result == (mavlink.MAV_RESULT_ACCEPTED if valid else mavlink.MAV_RESULT_DENIED)
    after = bench.run(0.2)
    if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and valid and p2 != 0:
        return  # the stream was changed on purpose
    assert len(imu(after)) == len(imu(before)) * 2  # 100 Hz as before: nothing changed


def test_get_message_interval_and_requests_answer_with_their_message():
    bench = streaming_bench()
    ack, msgs = bench.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 105, 50_000)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    ack, msgs = bench.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 105)
    assert of_type(msgs, "MESSAGE_INTERVAL")[0].interval_us == 50_000
    ack, msgs = bench.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 22, 3, long=False)
    assert params.decode_param_id(of_type(msgs, "PARAM_VALUE")[0].param_id) == params.PARAMS[3].name
    ack, msgs = bench.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148)
    version = of_type(msgs, "AUTOPILOT_VERSION")[0]
    assert version.uid == int.from_bytes(DEFAULT_SERIAL[:8], "little")
    assert bytes(version.uid2[:16]) == DEFAULT_SERIAL
    assert (version.vendor_id, version.product_id) == (0x1B4F, 0x9D0F)
    assert bytes(version.flight_custom_version).rstrip(b"\0") == b"razorfw"
    assert version.flight_sw_version >> 8 == int.from_bytes(bytes(bench.native.firmware_version), "big")
    ack, msgs = bench.command(mavlink.MAV_CMD_NAV_TAKEOFF)
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED


def test_timesync_answers_with_device_time():
    bench = streaming_bench()
    bench.send(mavlink.MAVLink_timesync_message(0, 123456789))
    reply = of_type(bench.run(0.05), "TIMESYNC")[0]
    assert reply.ts1 == 123456789
    assert abs(reply.tc1 / 1000 - bench.native.now_usec) < 60_000


def test_reboot_restarts_the_clock_and_the_boot_values():
    bench = streaming_bench(params={"IMU_ODR_HZ": 200})
    bench.send(mavlink.MAVLink_param_set_message(1, 200, b"IMU_ODR_HZ", 50, mavlink.MAV_PARAM_TYPE_UINT16))
    bench.run(1.0)
    ack, msgs = bench.command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and bench.native.reboots == 1
    later = bench.run(1.5)
    heartbeat = of_type(later, "HEARTBEAT")[0]
    assert heartbeat.custom_mode == 0 and heartbeat.system_status in (mavlink.MAV_STATE_BOOT, mavlink.MAV_STATE_STANDBY)
    bench.send(START, mavlink.MAVLink_param_request_read_message(1, 200, b"IMU_ODR_HZ", -1))
    msgs = bench.run(0.5)
    assert of_type(msgs, "PARAM_VALUE")[0].param_value == 200  # RAM only: the boot value again
    t = [m.time_usec for m in imu(msgs)]
    assert t[0] < 3_000_000 and on_the_chip_clock(bench.native, t)
    assert bench.native.chip_config().imu_nominal_usec == 5_000


# --- the parser -----------------------------------------------------------------------------

@st.composite
def random_frames(draw):
    """Well-formed frames whose CRC passes: MAVLink 2 or 1, to us or to anyone, with any message id
    (one the dialect knows, its CRC_EXTRA used, or none), any length and payload."""
    from protocol._kernels import CRC_TABLE, crc16
    from protocol.codec import CRC_EXTRA

    v2 = draw(st.booleans())
    msgid = draw(st.one_of(st.sampled_from([m for m in sorted(mavlink.mavlink_map) if v2 or m < 256]),
                           st.integers(0, 2**24 - 1 if v2 else 255)))
    payload = draw(st.binary(min_size=0 if v2 else 1, max_size=255))
    seq, system, component = draw(st.integers(0, 255)), draw(st.integers(0, 255)), draw(st.integers(0, 255))
    if v2:
        head = bytes([0xFD, len(payload), 0, 0, seq, system, component]) + msgid.to_bytes(3, "little")
    else:
        head = bytes([0xFE, len(payload), seq, system, component, msgid])
    body = head + payload
    known = msgid < len(CRC_EXTRA) and CRC_EXTRA[msgid] >= 0
    extra = int(CRC_EXTRA[msgid]) if known else draw(st.integers(0, 255))
    crc = crc16(np.frombuffer(body, np.uint8), 1, len(body), extra, CRC_TABLE)
    return body + bytes([crc & 0xFF, crc >> 8])


@settings(max_examples=60, deadline=None)
@example(chunks=[b"\xfd\x00\x00\x00\x00\x00\x00\x14\x00\x00q\x9e"], index=1)  # a request itself
@given(chunks=st.lists(st.one_of(st.binary(min_size=1, max_size=300),
                                 st.binary(min_size=1, max_size=40).map(lambda b: b"\xfd" + b),
                                 st.binary(min_size=1, max_size=40).map(lambda b: b"\xfe" + b),
                                 random_frames()),
                       min_size=1, max_size=12),
       index=st.integers(0, len(params.PARAMS) - 1))
def test_garbage_and_random_frames_never_stop_the_parser(chunks, index):
    bench = streaming_bench()
    enc = Encoder(HOST_SYSTEM, HOST_COMPONENT)
    request = enc.encode(mavlink.MAVLink_param_request_read_message(1, 200, b"", index))
    for chunk in chunks:
        bench.give(chunk)
        bench.give(b"\x00" * 300)  # garbage may open a frame that claims up to 280 bytes
        bench.give(request)
    msgs = bench.run(0.3)
    answers = of_type(msgs, "PARAM_VALUE")
    # ours is answered (a random frame may be a well-formed request itself, answered too: a
    # MAVLink 2 PARAM_REQUEST_READ of length 0 is a broadcast request for parameter 0)
    assert any(m.param_index == index for m in answers)
    assert len(imu(msgs)) >= 29  # still streaming at 100 Hz


def test_frames_longer_than_their_message_are_refused():
    bench = streaming_bench()
    counters = bench.native.counters()
    enc = Encoder(HOST_SYSTEM, HOST_COMPONENT)
    frame = bytearray(enc.encode(mavlink.MAVLink_param_request_list_message(1, 200)))
    # the same request padded to 40 payload bytes, CRC made right: no such PARAM_REQUEST_LIST
    payload = bytes(frame[10:-2]) + b"\x00" * (40 - (len(frame) - 12))
    long = bytearray(frame[:10] + payload)
    long[1] = len(payload)
    from protocol.codec import CRC_EXTRA
    from protocol._kernels import CRC_TABLE, crc16
    crc = crc16(np.frombuffer(bytes(long), np.uint8), 1, len(long), CRC_EXTRA[21], CRC_TABLE)
    bench.give(bytes(long) + bytes([crc & 0xFF, crc >> 8]))
    assert not of_type(bench.run(0.1), "PARAM_VALUE")
    assert bench.native.counters()["rx_errors"] == counters["rx_errors"] + 1


# --- time -----------------------------------------------------------------------------------

def test_the_64_bit_time_runs_on_across_micros_wraps():
    start = 2**32 - 1_500_000  # 1.5 s before the first wrap of the 32-bit micros()
    bench = streaming_bench(params={"IMU_ODR_HZ": 4, "MAG_ODR_HZ": 8}, uptime_usec=start)
    t = np.array([m.time_usec for m in imu(bench.run(3 * 4295.0))])  # three wraps, 71.6 min each
    assert t.size > 50_000 and t.max() > 3 * 2**32
    assert on_the_chip_clock(bench.native, t) and bench.native.chip_config().imu_nominal_usec == 250_000


def test_the_naive_build_sends_the_32_bit_micros():
    start = 2**32 - 1_500_000
    bench = streaming_bench(faults=parse_faults("naive"), uptime_usec=start)
    t = np.array([m.time_usec for m in imu(bench.run(3.0))])
    assert t.max() < 2**32 and (np.diff(t) < 0).sum() == 1
    assert on_the_chip_clock(bench.native, t)


def test_clock_extend_is_exact_over_wraps():
    lib = library()
    clock = ctypes.create_string_buffer(16)
    lib.clock_init.argtypes = [ctypes.c_void_p, ctypes.c_uint32]
    lib.clock_extend.argtypes = [ctypes.c_void_p, ctypes.c_uint32]
    lib.clock_extend.restype = ctypes.c_uint64
    rng = np.random.default_rng(2)
    truth = int(rng.integers(0, 2**32))
    lib.clock_init(clock, truth)
    for step in rng.integers(0, 2**31, 2000):
        truth += int(step)
        assert lib.clock_extend(clock, truth % 2**32) == truth


# --- sensors --------------------------------------------------------------------------------

def test_the_magnetometer_reading_is_adjusted_by_its_fuse_rom():
    bench = streaming_bench()
    msgs = bench.run(1.0)
    raw = [bench.native.peek(AK8963_ADDRESS, 0x03 + k) for k in range(6)]  # the latest measurement
    samples = [m for m in imu(msgs + bench.run(0.05)) if m.fields_updated & MAG_FIELDS]  # ... sent by now
    body = np.array([[m.xmag, m.ymag, m.zmag] for m in samples], dtype=np.float64)
    adjust = np.array([(a - 128) * 0.5 / 128 + 1 for a in DEFAULT_ASA])  # AK8963 8.3.11
    counts = sensors.body_to_chip(body, sensors.MAG_AXES) / (adjust * sensors.mag_scale(16))
    np.testing.assert_allclose(counts, np.rint(counts), atol=1e-3)  # whole raw counts, adjusted
    last = [int.from_bytes(bytes(raw[2 * k:2 * k + 2]), "little", signed=True) for k in range(3)]
    assert any((np.rint(c) == last).all() for c in counts[-8:])


@pytest.mark.parametrize("fault, text", [("imu=absent", "MPU-9250 not found: no answer at 0x68"),
                                         ("imu=wrong", "MPU-9250 not found: WHO_AM_I 0x70, want 0x71"),
                                         ("mag=absent", "AK8963 not found: no answer at 0x0c"),
                                         ("mag=wrong", "AK8963 not found: WIA 0x00, want 0x48")])
def test_a_missing_sensor_is_named_and_the_board_is_critical(fault, text):
    bench = streaming_bench(faults=parse_faults(fault))
    msgs = bench.run(12.0)
    assert {m.system_status for m in of_type(msgs, "HEARTBEAT")} == {mavlink.MAV_STATE_CRITICAL}
    texts = [m.text for m in of_type(msgs, "STATUSTEXT")]
    assert texts.count(text) >= 2 and set(texts) == {text}  # said again every 5 s
    assert all(m.severity == mavlink.MAV_SEVERITY_CRITICAL for m in of_type(msgs, "STATUSTEXT"))
    health = of_type(msgs, "SYS_STATUS")[-1].onboard_control_sensors_health
    samples = imu(msgs)
    if fault.startswith("imu"):
        assert not samples and health == 0
    else:
        assert len(samples) > 1000 and not any(m.fields_updated & MAG_FIELDS for m in samples)
        assert health == mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL


def test_a_failing_bus_skips_samples_counts_them_and_never_hangs():
    bench = streaming_bench(params={"IMU_ODR_HZ": 1000}, faults=parse_faults("i2c=1e-3"), seed=3)
    anchor = imu(bench.run(0.2))[-1]  # the last sample before: a loss right after it is a gap too
    before = bench.native.counters()
    msgs = bench.run(30.0)
    c = bench.native.counters()
    assert len(of_type(msgs, "HEARTBEAT")) == 30  # the loop went on
    skipped = c["skipped_sensor"] - before["skipped_sensor"]
    assert skipped > 10 and c["imu_fifo_resets"] > 0
    t = np.array([m.time_usec for m in [anchor] + imu(msgs)])
    gaps = int((np.round(np.diff(t) / bench.native.chip_config().imu_period_usec) - 1).sum())
    assert gaps == skipped  # every skipped sample is a gap in time of exactly its size
    assert c["samples_emitted"] == c["samples_sent"] + c["skipped_sensor"] + c["samples_pending"]
    hw = bench.native.hw_counters()
    assert c["imu_i2c_errors"] + c["mag_i2c_errors"] == hw["i2c_errors"]


def test_magnetometer_overflows_are_not_fresh_readings():
    bench = streaming_bench(faults=parse_faults("hofl=0.2"), seed=5)
    before = bench.native.counters()
    msgs = bench.run(20.0)
    c = bench.native.counters()
    overflows = c["mag_overflows"] - before["mag_overflows"]
    fresh = sum(bool(m.fields_updated & MAG_FIELDS) for m in imu(msgs))
    read = c["mag_samples"] - before["mag_samples"]
    chip = bench.native.chip_config()  # the AK8963 a little faster than the MPU-9250 here: now and
    # then two readings come between two samples, and the sample carries the newer one
    doubles = 20e6 * (1 / chip.mag_period_usec - 1 / chip.imu_period_usec)
    assert 300 < overflows < 500 and 0 <= read - fresh <= doubles + 2
    measured = 20e6 / chip.mag_period_usec  # on the AK8963's own clock
    assert read + overflows + c["mag_overruns"] - before["mag_overruns"] == pytest.approx(measured, abs=3)


def test_a_host_that_stops_reading_never_stalls_the_loop():
    """At 1 kHz on the timed hardware, a host that opens the port and reads nothing for 5 s: the
    USB bank stays full, and the loop goes on as before (the Arduino core's SerialUSB.write would
    wait 70 ms for it, and the FIFO fill meanwhile). Its longest pass stays under a millisecond,
    no sample is lost at the chip, the board layer never sends into a full bank, and every sample
    the stream selected is sent, dropped from the ring (counted) or still waiting; once the host
    reads again the stream goes on, frames whole."""
    bench = streaming_bench(params={"IMU_ODR_HZ": 1000})
    native = bench.native
    bench.run(1.0)
    before = native.counters()
    native.host_reading(False)
    bench.board.run(native.now_usec + 5_000_000)
    native.host_reading(True)
    msgs = bench.run(2.0)
    c, hw = native.counters(), native.hw_counters()
    assert c["pass_us_max"] < 1000
    assert c["dropped_overflow"] - before["dropped_overflow"] > 3000  # the host was away 5 s
    assert c["skipped_sensor"] == c["imu_lost"] == 0 and hw["fifo_bytes_lost"] == 0
    assert hw["usb_refused_sends"] == 0 and hw["usb_lost_packets"] == 0
    assert c["samples_emitted"] == c["samples_sent"] + c["dropped_overflow"] + c["samples_pending"]
    assert bench.decoder.stats.crc_errors == 0 and imu(msgs)


def test_usb_packets_run_across_frames_and_the_host_gets_them_whole():
    """The USB queue hands the bank 63-byte packets whatever the frames' bounds (a 75-byte sample
    is 1.2 packets, not 2), and what the host reassembles is every frame in order, sequence
    numbers without a gap."""
    bench = streaming_bench(params={"IMU_ODR_HZ": 1000})
    hw0 = bench.native.hw_counters()
    msgs = bench.run(2.0)
    hw = bench.native.hw_counters()
    frames = [m for m in msgs if m.get_srcComponent() == 200]
    packets = hw["usb_packets"] - hw0["usb_packets"]
    one_frame_each = sum(-(-len(m.get_msgbuf()) // 63) for m in frames)  # a write per frame, as SerialUSB
    fewest = sum(len(m.get_msgbuf()) for m in frames) / 63
    assert fewest <= packets < 0.85 * one_frame_each  # measured: 2,996 against 3,996 and at least 2,347
    seqs = np.array([m.get_seq() for m in frames])
    assert np.all(np.diff(seqs) % 256 == 1)


def test_an_unplug_with_the_bank_full_loses_its_packet_and_gives_up_the_frame_begun():
    """The host stops reading (the bank stays full, its buffers throttled), then the cable goes: the
    packet in the bank never arrives, what the board's USB queue holds (the frame it had begun
    with it) is given up when it sees no host, and the stream the next host gets starts at a
    frame. Every sample the firmware packed is then the host's (whole), lost with the cable (held
    on the USB side, or the bank's), given up, or still in the board's USB queue: exactly."""
    bench = streaming_bench(params={"IMU_ODR_HZ": 1000})
    native = bench.native
    c0 = native.counters()
    msgs = bench.run(0.5)
    native.host_reading(False)
    bench.board.run(native.now_usec + 1_000_000)
    native.set_connected(False)
    lost_with_cable = 0
    data, ends, msgids, cut = native.take()
    while ends.size:  # what the host side held goes with the cable
        lost_with_cable += int((msgids == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU).sum())
        data, ends, msgids, cut = native.take()
    bench.board.run(native.now_usec + 300_000)  # the board sees no host
    native.set_connected(True)
    native.host_reading(True)
    errors = bench.decoder.stats.crc_errors + bench.decoder.stats.discarded_bytes
    msgs += bench.run(1.0)
    c, hw = native.counters(), native.hw_counters()
    assert hw["usb_lost_packets"] == 1 and hw["usb_refused_sends"] == 0
    assert c["usb_cut_frames"] >= c["usb_cut_samples"] >= 10  # the queue was full: 13 samples' worth
    assert bench.decoder.stats.crc_errors + bench.decoder.stats.discarded_bytes == errors  # at a frame
    # (the samples packed before, less those still queued then, the host had had whole)
    packed = c["samples_sent"] - (c0["samples_sent"] - c0["usb_queued_samples"])
    assert packed == len(imu(msgs)) + lost_with_cable + c["usb_cut_samples"] + c["usb_queued_samples"]


def test_the_ring_drops_its_oldest_when_nobody_reads_and_says_so():
    bench = streaming_bench(params={"IMU_TX_BUF": 16})
    native = bench.native
    native.host_reading(False)  # the port open, nothing read: the host's buffers throttle it
    bench.board.run(native.now_usec + 5_000_000)  # five seconds without reading
    native.host_reading(True)
    c = native.counters()
    assert c["dropped_overflow"] > 0 and c["samples_pending"] == 16
    assert native.pending == 16 + c["usb_queued_samples"] and c["usb_queued_samples"] > 0
    msgs = bench.run(1.5)
    c = native.counters()
    texts = [m.text for m in of_type(msgs, "STATUSTEXT")]
    reported = sum(int(t.split()[4]) for t in texts if t.startswith("tx buffer full: dropped"))
    assert reported == c["dropped_overflow"]
    assert c["samples_emitted"] == c["samples_sent"] + c["dropped_overflow"] + c["samples_pending"]
