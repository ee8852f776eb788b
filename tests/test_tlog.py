"""tlog files and the Recording: round trips, other tools' logs, and every kind of broken file."""

import os
import struct
import warnings

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v10 import common as mavlink_v1
from pymavlink.dialects.v20 import ardupilotmega, common as mavlink
from pymavlink.generator.mavcrc import x25crc

from helpers import make_recording
from protocol import Recording, RecordingError, TlogError, TlogWarning, TlogWriter, read_index
from protocol.codec import CRC_EXTRA, PAYLOAD_LENGTHS, Encoder
from protocol.manifest import new_manifest, write_manifest
from protocol import _kernels
from protocol.recording import DEVICE_BACK_TOLERANCE_US, MAG_FIELDS, unwrap_micros32
from protocol.tlog import MAX_PLAUSIBLE_USEC, STAMP_BACK_TOLERANCE_US, TlogIndex, trim_truncated_tail


def f32(a):
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def assert_same_recording(a: Recording, b: Recording):
    np.testing.assert_array_equal(a.time_usec, b.time_usec)
    for name in ("gyro", "accel", "mag", "temperature"):
        np.testing.assert_array_equal(f32(getattr(a, name)), getattr(b, name), err_msg=name)
    np.testing.assert_array_equal(a.fields_updated, b.fields_updated)
    if a.truth_q is None:
        assert b.truth_q is None
    else:
        np.testing.assert_array_equal(f32(a.truth_q), b.truth_q)


def test_round_trip_keeps_samples_truth_gaps_and_metadata(tmp_path, recording):
    path = tmp_path / "r.tlog"
    written = recording.to_tlog(path, start_host_usec=1_700_000_000_000_000)
    back = Recording.from_tlog(path)
    assert_same_recording(recording, back)
    assert np.isnan(back.truth_q[recording.truth_q[:, 0] != recording.truth_q[:, 0]]).all()
    assert back.meta["params"] == {"IMU_ODR_HZ": 100.0}
    assert back.meta["device"]["heartbeat"]["type"] == mavlink.MAV_TYPE_GENERIC
    assert back.meta["load"]["records"] == written
    assert back.host_usec[0] == 1_700_000_000_000_000
    assert back.fresh(MAG_FIELDS).sum() == (len(recording) + 1) // 2
    assert back.rate_hz == pytest.approx(100.0)
    for name in ("time_usec", "gyro", "accel", "mag", "temperature", "fields_updated", "truth_q", "host_usec"):
        assert getattr(back, name).base is None, name  # no view keeps the file's payloads alive


def test_a_truth_with_no_sample_in_it_writes_no_mocap(tmp_path, recording):
    """Truth rows that are all NaN (an importer's truth topic no sample matched) write a tlog of
    samples alone (the empty block of truth once failed to reshape)."""
    recording.truth_q[:] = np.nan
    recording.to_tlog(tmp_path / "n.tlog", start_host_usec=0)
    back = Recording.from_tlog(tmp_path / "n.tlog")
    assert len(back) == len(recording) and back.truth_q is None


def test_index_iterates_messages_through_pymavlink(tmp_path, recording):
    recording.to_tlog(tmp_path / "m.tlog", start_host_usec=5_000_000)
    index = read_index(tmp_path / "m.tlog")
    params = [(stamp, m) for stamp, m in index.messages([mavlink.MAVLINK_MSG_ID_PARAM_VALUE])]
    assert [m.param_id for _, m in params] == ["IMU_ODR_HZ"] and params[0][0] == 5_000_000
    kinds = {m.get_type() for _, m in index.messages()}
    assert kinds == {"HEARTBEAT", "PARAM_VALUE", "HIGHRES_IMU", "ATT_POS_MOCAP"}


def test_uT_recording_is_stored_in_gauss(tmp_path, recording):
    rec = make_recording(n=20)
    rec.mag_unit = "uT"
    rec.to_tlog(tmp_path / "u.tlog")
    back = Recording.from_tlog(tmp_path / "u.tlog")
    assert back.mag_unit == "gauss"
    np.testing.assert_allclose(back.mag, rec.mag * 0.01, rtol=1e-6)


def test_pymavlink_reads_our_tlog(tmp_path, recording):
    path = tmp_path / "r.tlog"
    recording.to_tlog(path)
    conn = mavutil.mavlink_connection(str(path))
    imu, mocap, types = [], 0, set()
    while (msg := conn.recv_match()) is not None:
        types.add(msg.get_type())
        if msg.get_type() == "HIGHRES_IMU":
            imu.append((msg.time_usec, msg.xgyro, msg.zacc))
        mocap += msg.get_type() == "ATT_POS_MOCAP"
    assert {"HEARTBEAT", "PARAM_VALUE", "HIGHRES_IMU", "ATT_POS_MOCAP"} <= types
    assert len(imu) == len(recording)
    assert mocap == int(np.isfinite(recording.truth_q).all(axis=1).sum())
    np.testing.assert_array_equal([i[0] for i in imu], recording.time_usec)
    np.testing.assert_array_equal([i[1] for i in imu], f32(recording.gyro[:, 0]))


def _other_tool_tlog(path, n=50):
    """A tlog as MAVProxy writes one: '>Q' stamp + frame, with MAVLink 1 frames, signed frames,
    another dialect's messages, several systems, and our HIGHRES_IMU stream interleaved."""
    imu_link = mavlink.MAVLink(None, srcSystem=1, srcComponent=200)
    gcs_v1 = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    apm = ardupilotmega.MAVLink(None, srcSystem=1, srcComponent=1)
    signed = mavlink.MAVLink(None, srcSystem=2, srcComponent=1)
    signed.signing.secret_key = bytes(range(32))
    signed.signing.sign_outgoing = True
    signed.signing.link_id = 1
    with open(path, "wb") as f:
        for i in range(n):
            t = 1_600_000_000_000_000 + i * 10_000
            frames = [
                mavlink.MAVLink_highres_imu_message(i * 10_000, 0.0, 0.0, -9.8, 0.01 * i, 0.0, 0.0,
                                                    0.2, 0.0, 0.4, 0, 0, 0, 30.0, 0x11FF, 0).pack(imu_link),
                mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(gcs_v1, force_mavlink1=True),
                ardupilotmega.MAVLink_simstate_message(*[0.1] * 9, 0, 0).pack(apm),
                mavlink.MAVLink_system_time_message(t, i).pack(signed),
            ]
            imu_link.seq = (imu_link.seq + 1) & 0xFF
            for frame in frames:
                f.write(struct.pack(">Q", t) + frame)


def test_reads_tlogs_written_by_other_tools(tmp_path):
    path = tmp_path / "mavproxy.tlog"
    _other_tool_tlog(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing here is corrupt
        rec = Recording.from_tlog(path)
    assert len(rec) == 50
    np.testing.assert_allclose(rec.gyro[:, 0], f32(0.01 * np.arange(50)))
    assert rec.meta["load"]["unknown_records"] == 50  # ardupilotmega SIMSTATE: not in common
    assert rec.meta["load"]["corrupt"] == []
    index = read_index(path)
    assert len(index) == 200
    assert set(np.unique(index.msgid)) == {105, 0, 164, 2}


def test_truncated_last_record_is_ignored_with_a_warning(tmp_path, recording):
    path = tmp_path / "t.tlog"
    recording.to_tlog(path)
    size = os.path.getsize(path)
    with open(path, "r+b") as f:
        f.truncate(size - 30)
    with pytest.warns(TlogWarning, match=r"t\.tlog: last record truncated at byte offset \d+"):
        back = Recording.from_tlog(path)
    assert len(back) >= len(recording) - 1
    # the cut took the last truth record (and perhaps the last sample): all before it is intact
    assert_same_recording(recording[: len(back) - 1], back[:-1])
    removed = trim_truncated_tail(path)
    assert 0 < removed < 200
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(Recording.from_tlog(path)) == len(back)
    assert trim_truncated_tail(path) == 0


@pytest.mark.parametrize("damage", ["length", "bit", "stamp_and_magic", "garbage_insert"])
def test_a_corrupt_record_costs_only_itself(tmp_path, damage):
    rec = make_recording(n=300, truth=False)
    path = tmp_path / "c.tlog"
    rec.to_tlog(path)
    index = read_index(path)
    data = bytearray(open(path, "rb").read())
    victim = int(np.flatnonzero(index.msgid == 105)[100])
    off = int(index.offset[victim])
    if damage == "length":
        data[off + 9] = 255
    elif damage == "bit":
        data[off + 40] ^= 0x10
    elif damage == "stamp_and_magic":
        data[off + 8] = 0x55
    else:
        data[off:off] = os.urandom(37).replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x00")
    open(path, "wb").write(bytes(data))
    with pytest.warns(TlogWarning, match=rf"c\.tlog: skipped 1 corrupt region.*byte offset {off}"):
        back = Recording.from_tlog(path)
    expected = len(rec) if damage == "garbage_insert" else len(rec) - 1
    assert len(back) == expected
    keep = np.ones(len(rec), bool)
    if damage != "garbage_insert":
        keep[100] = False
    assert_same_recording(rec[keep], back)


def test_garbage_prefix_is_skipped(tmp_path, recording):
    path = tmp_path / "g.tlog"
    recording.to_tlog(path)
    data = open(path, "rb").read()
    open(path, "wb").write(b"not a record\n" * 10 + data)
    with pytest.warns(TlogWarning, match="byte offset 0"):
        back = Recording.from_tlog(path)
    assert_same_recording(recording, back)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 7)), max_size=8), st.data())
def test_random_corruption_never_loses_an_intact_record(tmp_path_factory, hits, data):
    rec = make_recording(n=120, truth=False, seed=3)
    path = tmp_path_factory.mktemp("h") / "h.tlog"
    rec.to_tlog(path)
    raw = bytearray(open(path, "rb").read())
    clean = read_index(path)
    for pos, bit in hits:
        raw[pos % len(raw)] ^= 1 << bit
    open(path, "wb").write(bytes(raw))
    damaged = {int(np.searchsorted(clean.offset, pos % len(raw), side="right") - 1) for pos, _ in hits}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TlogWarning)
        index = read_index(path)
    survivors = set(range(len(clean))) - damaged
    kept = set(map(int, index.offset))
    assert {int(clean.offset[i]) for i in survivors} <= kept


def test_empty_file_is_an_error_naming_it(tmp_path):
    path = tmp_path / "empty.tlog"
    path.write_bytes(b"")
    with pytest.raises(TlogError, match=r"empty\.tlog: empty file"):
        Recording.from_tlog(path)


def test_text_file_is_not_a_tlog(tmp_path):
    path = tmp_path / "notes.tlog"
    path.write_text("roll,pitch,yaw\n1,2,3\n" * 100)
    with pytest.raises(TlogError, match=r"notes\.tlog: not a tlog"):
        Recording.from_tlog(path)


def test_missing_file_and_folder_are_errors(tmp_path):
    with pytest.raises(TlogError, match="cannot read"):
        Recording.from_tlog(tmp_path / "nope.tlog")
    with pytest.raises(TlogError, match="is a folder"):
        Recording.from_tlog(tmp_path)


def test_tlog_without_imu_samples_says_what_it_has(tmp_path):
    enc = Encoder(1, 1)
    with TlogWriter(tmp_path / "hb.tlog") as w:
        for _ in range(3):
            w.write(enc.encode(mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)), 1)
    with pytest.raises(RecordingError, match="no HIGHRES_IMU samples in 3 records.*HEARTBEAT"):
        Recording.from_tlog(tmp_path / "hb.tlog")


def test_writer_flush_policy_follows_the_callers_clock(tmp_path):
    now = [0.0]
    path = tmp_path / "w.tlog"
    enc = Encoder(1, 200)
    frame = enc.encode(mavlink.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3))
    w = TlogWriter(path, flush_interval_s=1.0, fsync_interval_s=None, clock=lambda: now[0])
    w.write(frame, 5)
    assert os.path.getsize(path) == 0  # still in the buffer
    now[0] = 1.5
    w.write(frame, 6)
    assert os.path.getsize(path) == 2 * (8 + len(frame))
    w.close()
    index = read_index(path)
    assert list(index.host_usec) == [5, 6]
    w2 = TlogWriter(path)  # appends
    w2.write(frame, 7)
    w2.close()
    assert list(read_index(path).host_usec) == [5, 6, 7]


def test_unwrap_micros32():
    t = (np.arange(0, 3 * 2**32, 7_000_000_000 // 7, dtype=np.int64)) % 2**32
    unwrapped, wraps = unwrap_micros32(t)
    assert wraps == 2
    assert (np.diff(unwrapped) > 0).all()
    big = np.array([2**33, 2**33 + 10], np.int64)
    assert unwrap_micros32(big)[1] == 0
    reboot = np.array([600_000_000, 600_010_000, 5, 10_005])  # a restart, not a wrap
    assert unwrap_micros32(reboot)[1] == 0


def test_naive_firmware_wrap_is_undone_on_load(tmp_path):
    rec = make_recording(n=200, truth=False, t0_usec=2**32 - 1_000_000)
    rec.time_usec = rec.time_usec % 2**32  # what a 32-bit micros() would have sent
    rec.to_tlog(tmp_path / "wrap.tlog")
    back = Recording.from_tlog(tmp_path / "wrap.tlog")
    assert back.meta["load"]["time_wraps_undone"] == 1
    assert (np.diff(back.time_usec) == 10_000).all()


def test_recording_rejects_inconsistent_arrays():
    rec = make_recording(n=10)
    with pytest.raises(RecordingError, match=r"gyro has shape \(9, 3\)"):
        Recording(rec.time_usec, rec.gyro[:9], rec.accel, rec.mag, rec.temperature, rec.fields_updated)
    with pytest.raises(RecordingError, match="mag_unit"):
        Recording(rec.time_usec, rec.gyro, rec.accel, rec.mag, rec.temperature, rec.fields_updated,
                  mag_unit="tesla")


def test_a_chance_frame_of_impossible_length_costs_no_record(tmp_path):
    """Garbage whose CRC checks by chance, as a MAVLink 1 HEARTBEAT with a 254-byte payload (its
    only length is 9) covering the records behind it: rejected by its length, so every record
    is read; believed, it would take three records with it."""
    rec = make_recording(n=50, truth=False)
    path = tmp_path / "t.tlog"
    rec.to_tlog(path)
    index = read_index(path)
    data = open(path, "rb").read()
    k = int(np.flatnonzero(index.msgid == 105)[20])
    at, after = int(index.offset[k]), int(index.offset[k + 3])
    covered = data[at:after]  # three whole records
    assert len(covered) <= 254
    pad = b"\x00" * (254 - len(covered))
    header = bytes([0xFE, 254, 0, 1, 1, 0])
    crc = x25crc(header[1:] + covered + pad)
    crc.accumulate([mavlink.MAVLink_heartbeat_message.crc_extra])
    trap = struct.pack(">Q", 1) + header
    open(path, "wb").write(data[:at] + trap + covered + pad + struct.pack("<H", crc.crc) + data[after:])
    with pytest.warns(TlogWarning, match=r"skipped 2 corrupt region\(s\), 24 bytes"):
        back = Recording.from_tlog(path)
    assert_same_recording(rec, back)


@pytest.mark.parametrize("bit", [63, 56, 40, 50])
def test_a_flipped_bit_in_a_host_stamp_is_named_by_its_byte_offset(tmp_path, bit):
    """Past the year 2100 (bits 63, 56), or out of line with the records either side of it, which
    agree with each other (bit 40: 12.7 days ahead; bit 50: 36 years behind): the damaged record
    itself is named, and time going back to its neighbours is not a join."""
    rec = make_recording(n=300, truth=False)
    path = tmp_path / "f.tlog"
    rec.to_tlog(path, start_host_usec=1_700_000_000_000_000)  # bit 50 set: its flip goes back
    index = read_index(path)
    off = int(index.offset[150])
    data = bytearray(open(path, "rb").read())
    data[off + 7 - bit // 8] ^= 1 << (bit % 8)  # the stamp is big-endian
    open(path, "wb").write(bytes(data))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", TlogWarning)
        back = Recording.from_tlog(path)
    assert [str(w.message) for w in caught] == [
        f"{path}: 1 host timestamp(s) no clock can give (a flipped bit?), at byte offset {off}; kept as they are"]
    assert len(back) == len(rec)


def test_logs_joined_end_to_end_warn_that_time_goes_back(tmp_path):
    rec = make_recording(n=300, truth=False)
    one = tmp_path / "one.tlog"
    rec.to_tlog(one)
    both = tmp_path / "both.tlog"
    both.write_bytes(one.read_bytes() * 2)
    with pytest.warns(TlogWarning, match=rf"host time goes back 1 time\(s\).*byte offset {one.stat().st_size}$"):
        read_index(both)
    with warnings.catch_warnings():
        warnings.simplefilter("error", TlogWarning)
        read_index(one)  # an intact log says nothing


def load_warnings(path) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", TlogWarning)
        Recording.from_tlog(path)
    return [str(w.message) for w in caught]


def test_logs_joined_in_time_order_warn_where_device_time_goes_back(tmp_path):
    """G.tlog then a later K.tlog: host time runs on, the device's clock starts again (70.0 s to
    5.25 s): one line names where, unless the recording's manifest counts a reboot of the board
    there (razor-log records through one). G.tlog twice is named by its host time alone."""
    g, k = tmp_path / "G.tlog", tmp_path / "K.tlog"
    make_recording(n=300, truth=False, t0_usec=70_000_000 - 299 * 10_000).to_tlog(g, start_host_usec=10**15)
    make_recording(n=300, truth=False, t0_usec=5_250_000).to_tlog(k, start_host_usec=10**15 + 10**8)
    k_index = read_index(k)
    first_imu = int(k_index.offset[k_index.msgid == 105][0])
    joined = tmp_path / "GK.tlog"
    joined.write_bytes(g.read_bytes() + k.read_bytes())
    assert load_warnings(joined) == [
        f"{joined}: device time goes back 1 time(s), by up to 64.8 s (a board reboot, or logs joined end "
        f"to end?), at byte offset {g.stat().st_size + first_imu}"]
    write_manifest(tmp_path / "GK.json", new_manifest("GK.tlog", "2001-09-09T01:46:40Z", device_reboots=1))
    assert load_warnings(joined) == []  # razor-log went on through a reboot, and counted it
    back = tmp_path / "GG.tlog"
    back.write_bytes(g.read_bytes() * 2)
    (line,) = load_warnings(back)
    assert "host time goes back 1 time(s)" in line
    assert load_warnings(g) == load_warnings(k) == []


def joined_log(tmp_path):
    """A log of everything a long recording meets: truth, a gap, a resumed segment with a
    parameter changed, a board reboot, corrupt bytes between records and a truncated tail."""
    path = tmp_path / "long.tlog"
    first = make_recording(n=700, seed=1, meta={"params": {"IMU_ODR_HZ": 100.0, "IMU_GYRO_FSR": 2000.0}})
    first[np.r_[0:300, 340:700]].to_tlog(path, start_host_usec=10**15)  # a gap of 40 samples
    resumed = make_recording(n=600, seed=2, t0_usec=int(first.time_usec[-1]) + 10_000,
                             meta={"params": {"IMU_ODR_HZ": 100.0, "IMU_GYRO_FSR": 500.0}})
    resumed.to_tlog(path, append=True, start_host_usec=10**15 + 8 * 10**6)
    rebooted = make_recording(n=500, seed=3, truth=False, t0_usec=2_000_000)
    rebooted.to_tlog(path, append=True, start_host_usec=10**15 + 20 * 10**6)
    data = bytearray(path.read_bytes())
    data[len(data) // 2:len(data) // 2 + 7] = b"garbage"
    path.write_bytes(bytes(data[:-9]))
    return path


def loaded(path, **kw):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", TlogWarning)
        rec = Recording.from_tlog(path, **kw)
    return rec, [str(w.message) for w in caught]


def test_a_windowed_mapped_read_gives_the_whole_file_read(tmp_path, monkeypatch):
    """The tlog walked a few hundred bytes at a time (its pages released behind) and its samples
    gathered a few at a time: the same records, regions, arrays, metadata and warnings as one
    walk and one gather; float32 storage holds the very same values."""
    path = joined_log(tmp_path)
    whole, whole_warnings = loaded(path)
    index = read_index(path, warn=False)
    assert whole.meta["params_seen"]["IMU_GYRO_FSR"] == [2000.0, 500.0] and index.corrupt and index.truncated
    assert any("device time goes back" in w for w in whole_warnings)
    monkeypatch.setattr("protocol.tlog.SCAN_WINDOW", 333)
    monkeypatch.setattr("protocol.recording.LOAD_CHUNK", 37)
    windowed = read_index(path, warn=False)
    for name in ("offset", "frame_len", "host_usec", "msgid", "sysid", "compid", "seq"):
        np.testing.assert_array_equal(getattr(windowed, name), getattr(index, name), err_msg=name)
    assert (windowed.corrupt, windowed.truncated) == (index.corrupt, index.truncated)
    for kw in ({}, {"float32": True}):
        rec, lines = loaded(path, **kw)
        assert lines == whole_warnings and rec.meta == whole.meta
        for name in ("time_usec", "gyro", "accel", "mag", "temperature", "fields_updated", "truth_q", "host_usec"):
            a, b = getattr(rec, name), getattr(whole, name)
            assert a.dtype == (np.float32 if kw and name in ("gyro", "accel", "mag", "temperature") else b.dtype)
            np.testing.assert_array_equal(a, b, err_msg=name)


def test_the_samples_are_pymavlinks_fields_whatever_the_frame(tmp_path):
    """Recording.from_tlog's gather of HIGHRES_IMU fields (``_kernels.gather_imu``, straight from
    the file's bytes) against pymavlink's decoding of every frame: MAVLink 1 frames, signed frames,
    and MAVLink 2 payloads truncated anywhere (trailing zero fields: a payload of the time alone,
    of the time and one float, a fields_updated with a zero high byte), extreme values (NaN, inf,
    signed zeros, subnormals, a time past 2^63), in float64 and in float32."""
    rng = np.random.default_rng(5)
    link = mavlink.MAVLink(None, srcSystem=1, srcComponent=200)
    link_v1 = mavlink_v1.MAVLink(None, srcSystem=1, srcComponent=200)
    signing = mavlink.MAVLink(None, srcSystem=1, srcComponent=200)
    signing.signing.secret_key, signing.signing.sign_outgoing, signing.signing.link_id = bytes(range(32)), True, 1
    odd = [np.nan, np.inf, -np.inf, -0.0, 1e-45, 3.4e38, -1.5]
    frames, messages = [], []
    for i in range(400):
        floats = [float(v) for v in rng.normal(0, 3, 13).astype(np.float32)]
        zeros_from = int(rng.integers(0, 14)) if i % 3 else 13  # trailing fields zero: the payload truncated
        floats[zeros_from:] = [0.0] * (13 - zeros_from)
        if i % 11 == 0:
            floats[int(rng.integers(0, 13))] = odd[i % len(odd)]
        fields = 0 if zeros_from < 13 and i % 2 else int(rng.choice([0x00FF, 0x1FFF, 0x0100, 0xFFFF]))
        time_usec = 2**63 + i if i == 7 else (0 if i == 8 else 10_000 * i)
        if i % 4 == 2:  # MAVLink 1, as its dialect packs it (no extension field)
            frame = mavlink_v1.MAVLink_highres_imu_message(time_usec, *floats, fields).pack(link_v1)
        else:
            frame = mavlink.MAVLink_highres_imu_message(time_usec, *floats, fields, 0).pack(signing if i % 5 == 1 else link)
        frames.append(frame)
        messages.append(mavlink.MAVLink(None).decode(bytearray(frame)))
    path = tmp_path / "mixed.tlog"
    with open(path, "wb") as f:
        for i, frame in enumerate(frames):
            f.write(struct.pack(">Q", 1_600_000_000_000_000 + 10_000 * i) + frame)
    lengths = {f[1] for f in frames if f[0] == 0xFD}  # MAVLink 2 payloads' lengths: truncated ones among them
    assert min(lengths) < 8 and 62 in lengths and len(lengths) > 10
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (the device time goes back at the odd times)
        for kw in ({}, {"float32": True}):
            rec = Recording.from_tlog(path, **kw)
            floats = np.float32 if kw else np.float64
            assert len(rec) == len(messages)
            np.testing.assert_array_equal(rec.time_usec.view(np.uint64), [m.time_usec for m in messages])
            for name, axes in (("accel", "acc"), ("gyro", "gyro"), ("mag", "mag")):
                expect = np.array([[getattr(m, c + axes) for c in "xyz"] for m in messages], np.float32)
                assert getattr(rec, name).dtype == floats
                np.testing.assert_array_equal(getattr(rec, name), expect.astype(floats), err_msg=name)
            np.testing.assert_array_equal(rec.temperature, np.array([m.temperature for m in messages], np.float32))
            np.testing.assert_array_equal(rec.fields_updated, [m.fields_updated for m in messages])


def _stamp_anomalies_by_numpy(stamps):
    """The host stamps' checks as whole-array numpy (the compiled walk's oracle)."""
    fine = np.flatnonzero(stamps <= MAX_PLAUSIBLE_USEC)
    t = stamps[fine].astype(np.int64)
    step = np.diff(t)
    back = step < -STAMP_BACK_TOLERANCE_US
    spike = np.zeros(t.size, bool)
    spike[1:-1] = (back[:-1] | back[1:]) & (t[2:] - t[:-2] >= -STAMP_BACK_TOLERANCE_US)
    damaged = np.union1d(np.flatnonzero(stamps > MAX_PLAUSIBLE_USEC), fine[spike])
    back &= ~spike[:-1] & ~spike[1:]
    return damaged, fine[1:][back], -step[back]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.sampled_from(["step", "back", "spike_up", "spike_down", "damaged", "joined"]), max_size=40),
       st.integers(0, 2**32))
def test_the_host_stamps_checks_are_the_whole_array_ones(events, seed):
    rng = np.random.default_rng(seed)
    t, stamps = 1_700_000_000_000_000, []
    for e in events:  # a 10 ms step, a step back, a spike either way, a flipped high bit, a clock back by hours
        t += 10_000
        if e == "back":
            t -= int(rng.integers(1, 3)) * STAMP_BACK_TOLERANCE_US
        elif e == "joined":
            t -= 3_600 * 10**6
        stamp = t
        if e.startswith("spike"):
            stamp = t + (1 if e == "spike_up" else -1) * int(rng.integers(2, 50)) * STAMP_BACK_TOLERANCE_US
        elif e == "damaged":
            stamp = t | (1 << 63)
        stamps.append(stamp)
    index = TlogIndex(path="x", data=np.zeros(0, np.uint8), offset=np.arange(len(stamps), dtype=np.int64),
                      frame_len=np.zeros(len(stamps), np.int32), host_usec=np.array(stamps, np.uint64),
                      msgid=np.zeros(len(stamps), np.uint32), sysid=np.zeros(len(stamps), np.uint8),
                      compid=np.zeros(len(stamps), np.uint8), seq=np.zeros(len(stamps), np.uint8), corrupt=(),
                      truncated=None)
    for got, expected in zip(index.stamp_anomalies(), _stamp_anomalies_by_numpy(np.array(stamps, np.uint64))):
        np.testing.assert_array_equal(got, expected)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(-3 * 10**6, 3 * 10**6), st.integers(-3 * 10**6, 3 * 10**6)), max_size=30))
def test_the_device_time_s_steps_back_are_the_whole_array_ones(steps):
    device = np.cumsum([0] + [d for d, _ in steps]).astype(np.int64)
    host = np.cumsum([0] + [h for _, h in steps]).astype(np.int64)
    out = np.empty(max(device.size - 1, 0), np.int64)
    n = _kernels.device_steps_back(device, host, DEVICE_BACK_TOLERANCE_US, STAMP_BACK_TOLERANCE_US, out)
    expected = np.flatnonzero((np.diff(device) < -DEVICE_BACK_TOLERANCE_US)
                              & (np.diff(host) >= -STAMP_BACK_TOLERANCE_US))
    np.testing.assert_array_equal(out[:n], expected)


def _index_arrays(index):
    return ([getattr(index, name) for name in ("offset", "frame_len", "host_usec", "msgid", "sysid", "compid", "seq")],
            index.corrupt, index.truncated)


@pytest.mark.parametrize("damage", ["none", "flip_near_middle", "garbage_at_middle", "truncated", "many"])
def test_a_long_tlog_walked_in_two_halves_gives_the_one_walk(tmp_path, monkeypatch, damage):
    """The two halves at once (the second from a record boundary found after the middle) give the
    records, corrupt regions and truncated tail of one walk from the start, with damage where the
    halves meet too (where the guessed boundary is none, the first half goes on alone)."""
    path = tmp_path / "long.tlog"
    make_recording(n=3000, seed=4).to_tlog(path, start_host_usec=1_700_000_000_000_000)
    raw = bytearray(path.read_bytes())
    middle = len(raw) // 2
    rng = np.random.default_rng(len(damage))
    if damage == "flip_near_middle":
        for at in (middle - 40, middle + 3, middle + 90):
            raw[at] ^= 0x5A
    elif damage == "garbage_at_middle":
        raw[middle:middle] = rng.integers(0, 256, 500, dtype=np.uint8).tobytes()
    elif damage == "truncated":
        del raw[-30:]
    elif damage == "many":
        for at in rng.integers(0, len(raw), 60):
            raw[at] ^= 0xFF
    path.write_bytes(bytes(raw))
    monkeypatch.setattr("protocol.tlog.SPLIT_BYTES", 1 << 62)
    one = _index_arrays(read_index(path, warn=False))
    monkeypatch.setattr("protocol.tlog.SPLIT_BYTES", 0)
    for window in (1 << 24, 333):
        monkeypatch.setattr("protocol.tlog.SCAN_WINDOW", window)
        halves = _index_arrays(read_index(path, warn=False))
        for a, b in zip(halves[0], one[0]):
            np.testing.assert_array_equal(a, b)
        assert halves[1:] == one[1:]
    assert bool(one[1]) == (damage != "none" and damage != "truncated") and bool(one[2]) == (damage == "truncated")


def test_the_second_half_starts_where_records_check(tmp_path):
    path = tmp_path / "long.tlog"
    make_recording(n=400, seed=5).to_tlog(path)
    data = np.fromfile(path, np.uint8)
    index = read_index(path, warn=False)
    found = _kernels.record_chain_at(data, data.size // 2, data.size, 8, CRC_EXTRA, PAYLOAD_LENGTHS,
                                     _kernels.CRC_TABLE)
    assert found == index.offset[np.searchsorted(index.offset, data.size // 2)]  # the first record from there
    assert _kernels.record_chain_at(np.zeros(5000, np.uint8), 0, 5000, 8, CRC_EXTRA, PAYLOAD_LENGTHS,
                                    _kernels.CRC_TABLE) == -1


def test_a_tlog_loads_without_scipy_linalg_and_numba_still_has_blas(tmp_path):
    """A fresh process reads a tlog (numba's CPU target loaded by its kernels) without importing
    scipy.linalg's package (protocol._kernels registers its BLAS module alone); a compiled matrix
    product and scipy.linalg itself then work."""
    import subprocess
    import sys

    path = tmp_path / "r.tlog"
    make_recording(50).to_tlog(path)
    code = ("import sys\nfrom protocol import read_index\nread_index(sys.argv[1])\n"
            "assert 'scipy.linalg' not in sys.modules, 'scipy.linalg imported'\n"
            "import numba, numpy as np\nassert (numba.njit(lambda a: a @ a)(np.eye(2) * 2) == 4 * np.eye(2)).all()\n"
            "import scipy.linalg\nassert scipy.linalg.blas.ddot(np.ones(3), np.ones(3)) == 3.0\n")
    done = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
