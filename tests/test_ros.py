"""ROS 2 (issue 35): razor-export --rosbag2 / --csv and razor-import rosbag2, checked with rosbags'
own reader and serialiser, scipy's rotations, and real files (bags written by rosbags as any other
tool would, truncated ones)."""

import json
import os
import shutil
import subprocess

import numpy as np
import pytest
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from helpers import make_recording, script
from host import ros
from protocol import Recording
from protocol.recording import MAG_FIELDS

STORE = get_typestore(Stores.ROS2_JAZZY)
M = np.diag([1.0, -1.0, -1.0])  # FRD <-> FLU, built here from the axes' definitions
A = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # NED -> ENU


def run(*argv, timeout=120):
    return subprocess.run(list(argv), capture_output=True, text=True, timeout=timeout)


def export(*args):
    return run(*script("razor-export"), *map(str, args))


def import_bag(*args):
    return run(*script("razor-import"), "rosbag2", *map(str, args))


def one_line(result):
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    return lines[0]


def messages(bag):
    """topic -> [(log time, message)] read with rosbags' reader and deserialiser."""
    out = {}
    with Reader(bag) as reader:
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t, STORE.deserialize_cdr(raw, conn.msgtype)))
    return out


def as_wxyz(q):
    return np.array([q.w, q.x, q.y, q.z])


# --- conversions ----------------------------------------------------------------------------------


def test_attitudes_into_enu_flu_and_back_against_scipy():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    ours = ros.q_to_ros(q)
    for qi, oi in zip(q, ours):
        r_ned_frd = Rotation.from_quat(qi[[1, 2, 3, 0]]).as_matrix()
        expected = A @ r_ned_frd @ M  # a FLU vector into FRD, into NED, into ENU
        np.testing.assert_allclose(Rotation.from_quat(oi[[1, 2, 3, 0]]).as_matrix(), expected, atol=1e-12)
    back = ros.q_from_ros(ours)
    np.testing.assert_allclose(np.abs((back * q).sum(axis=1)), 1.0, atol=1e-12)  # the same rotation (q or -q)
    np.testing.assert_allclose(ros.body_to_flu(q[:, 1:]), q[:, 1:] @ M.T)
    level = ros.q_to_ros(np.array([[1.0, 0, 0, 0]]))[0]  # level, facing north: FLU's x north, ENU's y
    np.testing.assert_allclose(Rotation.from_quat(level[[1, 2, 3, 0]]).apply([1.0, 0, 0]), [0, 1, 0], atol=1e-12)


def test_orientation_covariance_turns_with_the_axes():
    p = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_allclose(ros.world_covariance(p).reshape(3, 3), A @ np.diag(p[0]) @ A.T)
    np.testing.assert_allclose(np.diag(ros.world_covariance(p).reshape(3, 3)), [2.0, 1.0, 3.0])


def test_the_clock_fit_gives_the_device_times_back_exactly():
    rng = np.random.default_rng(2)
    t = np.concatenate([1_000_000 + np.cumsum(rng.integers(9_990, 10_010, 50_000)),
                        500_000 + np.cumsum(rng.integers(9_990, 10_010, 20_000))])  # a reboot
    host = 1_766_000_000_000_000 + ((t - t[0]) * (1 + 40e-6)).astype(np.int64) + rng.integers(0, 3000, t.size)
    host[50_000:] += 600_000_000  # the host's clock ran on
    fit = ros.fit_clock(t, host, 1_000_000)
    assert len(fit.first) == 2 and fit.first[1] == 50_000
    assert abs(fit.slope - (1 + 40e-6)) < 1e-6
    stamps = fit.stamps_ns(t)
    assert (np.diff(stamps) > 0).all()
    assert np.abs(stamps // 1000 - host).max() < 5_000  # within the host stamps' jitter
    again = ros.ClockFit.from_dict(json.loads(json.dumps(fit.to_dict())))
    np.testing.assert_array_equal(again.device_usec(stamps), t)


@pytest.mark.parametrize("frame_id", ["", "a", "imu_link", "base_link_imu0"])
def test_the_stamped_codec_is_rosbags_cdr(frame_id):
    rng = np.random.default_rng(3)
    v = rng.normal(size=(5, ros.IMU_FIELDS))
    stamps = 1_766_000_000_000_000_000 + np.arange(5) * 10_000_123
    layout = ros.Stamped(frame_id, ros.IMU_FIELDS)
    rows = layout.encode(stamps, v)
    for row, s, vi in zip(rows, stamps, v):
        msg = STORE.deserialize_cdr(row.tobytes(), "sensor_msgs/msg/Imu")
        assert msg.header.frame_id == frame_id
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == s
        assert bytes(STORE.serialize_cdr(msg, "sensor_msgs/msg/Imu")) == row.tobytes()
        assert [msg.orientation.x, msg.orientation.w, msg.angular_velocity.z] == [vi[0], vi[3], vi[ros.GYRO + 2]]
    got_stamps, got = ros.Stamped.of_message(rows[0].tobytes(), ros.IMU_FIELDS).decode(rows.tobytes(), 5)
    np.testing.assert_array_equal(got_stamps, stamps)
    np.testing.assert_array_equal(got, v)


# --- the programs -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def stationary(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ros_stationary")
    done = run(*script("razor-sim"), "--scenario", "stationary", "--seconds", "5", "--seed", "4",
               "--out", str(folder / "S.tlog"))
    assert done.returncode == 0, done.stderr
    return folder / "S.tlog"


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_round_trip_gives_the_same_samples_and_device_times(thesis_tlog, tmp_path, storage):
    bag, back = tmp_path / "bag", tmp_path / "back.tlog"
    done = export(thesis_tlog / "R.tlog", "--rosbag2", bag, "--storage", storage)
    assert done.returncode == 0, done.stderr
    done = import_bag(bag, "--out", back)
    assert done.returncode == 0, done.stderr
    a, b = Recording.from_tlog(thesis_tlog / "R.tlog", float32=True), Recording.from_tlog(back, float32=True)
    for name in ("time_usec", "gyro", "accel", "mag", "temperature", "fields_updated"):
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name), err_msg=name)
    np.testing.assert_allclose(np.abs((a.truth_q * b.truth_q).sum(axis=1)), 1.0, atol=1e-6)  # float32 in the tlog
    manifest = json.loads(back.with_suffix(".json").read_text())
    assert manifest["provenance"]["lost"] == {k: 0 for k in manifest["provenance"]["lost"]}
    assert manifest["site"] == json.loads((thesis_tlog / "R.json").read_text())["site"]
    assert b.meta["params"] == a.meta["params"]


def test_an_independent_reader_sees_ros_conventions(stationary, tmp_path):
    bag = tmp_path / "rest"
    done = export(stationary, "--rosbag2", bag, "--frame-id", "razor")
    assert done.returncode == 0, done.stderr
    rec = Recording.from_tlog(stationary)
    got = messages(bag)
    imu = [m for _, m in got["/imu/data_raw"]]
    assert len(imu) == len(rec)
    acc = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z] for m in imu])
    assert abs(acc[:, 2].mean() - 9.80665) < 0.2  # +g up at rest
    assert all(m.orientation_covariance[0] == -1 and m.header.frame_id == "razor" for m in imu)
    field = np.array([[m.magnetic_field.x, m.magnetic_field.y, m.magnetic_field.z] for _, m in got["/imu/mag"]])
    assert len(field) == int(rec.fresh(MAG_FIELDS).sum())
    np.testing.assert_allclose(np.linalg.norm(field, axis=1),
                               np.linalg.norm(rec.mag[rec.fresh(MAG_FIELDS)], axis=1) * 1e-4, rtol=1e-6)  # gauss -> tesla
    assert 20e-6 < np.linalg.norm(field, axis=1).mean() < 100e-6  # the Earth's field (and the board's own), in tesla
    stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in imu])
    assert (np.diff(stamps) > 0).all()
    assert np.array_equal(stamps, [t for t, _ in got["/imu/data_raw"]])  # the log time is the stamp
    assert abs(stamps[0] / 1e3 - rec.host_usec[0]) < 50_000  # the host's UTC
    assert {m.header.frame_id for _, m in got["/imu/truth"]} == {"map"}  # a pose is in the world's frame
    temps = [m.temperature for _, m in got["/imu/temperature"]]
    np.testing.assert_array_equal(np.float32(temps), rec.temperature.astype(np.float32))


def test_the_estimate_is_within_two_degrees_of_the_truth_in_enu_flu(thesis_tlog, tmp_path):
    bag = tmp_path / "est"
    done = export(thesis_tlog / "R.tlog", "--rosbag2", bag, "--filter", "mekf")
    assert done.returncode == 0, done.stderr
    rec = Recording.from_tlog(thesis_tlog / "R.tlog")
    got = messages(bag)
    imu = [m for _, m in got["/imu/data"]]
    truth = [m for _, m in got["/imu/truth"]]
    assert len(imu) == len(truth) == len(rec)
    angles = []
    for m, qt in zip(imu[200:], rec.truth_q[200:]):  # after the first 2 s
        expected = A @ Rotation.from_quat(qt[[1, 2, 3, 0]]).as_matrix() @ M  # the truth into ENU / FLU, independently
        got_r = Rotation.from_quat([m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w])
        angles.append(np.degrees((Rotation.from_matrix(expected).inv() * got_r).magnitude()))
        cov = np.reshape(m.orientation_covariance, (3, 3))
        assert (np.diag(cov) > 0).all() and np.allclose(cov, np.diag(np.diag(cov)))
    assert max(angles) < 2.0, max(angles)
    t = truth[300].pose.orientation
    np.testing.assert_allclose(Rotation.from_quat([t.x, t.y, t.z, t.w]).as_matrix(),
                               A @ Rotation.from_quat(rec.truth_q[300][[1, 2, 3, 0]]).as_matrix() @ M, atol=1e-9)


def test_covariances_from_the_noise_model(stationary, tmp_path):
    noise = tmp_path / "noise.json"
    white = {"gyro": {a: {"white_noise_rad_s_rt_hz": 1e-4 * (i + 1)} for i, a in enumerate("xyz")},
             "accel": {a: {"white_noise_m_s2_rt_hz": 2e-3 * (i + 1)} for i, a in enumerate("xyz")}}
    noise.write_text(json.dumps(white))
    bag = tmp_path / "cov"
    done = export(stationary, "--rosbag2", bag, "--noise", noise)
    assert done.returncode == 0, done.stderr
    rate = Recording.from_tlog(stationary).rate_hz
    m = messages(bag)["/imu/data_raw"][0][1]
    np.testing.assert_allclose(np.reshape(m.angular_velocity_covariance, (3, 3)),
                               np.diag([(1e-4 * k) ** 2 * rate for k in (1, 2, 3)]))
    np.testing.assert_allclose(np.reshape(m.linear_acceleration_covariance, (3, 3)),
                               np.diag([(2e-3 * k) ** 2 * rate for k in (1, 2, 3)]))
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    line = one_line(export(stationary, "--rosbag2", tmp_path / "never", "--noise", bad))
    assert "white noise" in line and not (tmp_path / "never").exists()


def _foreign_bag(path, storage=StoragePlugin.MCAP):
    """A bag another driver wrote, message by message with rosbags' serialiser, logged as they came:
    Imu at 200 Hz on /sensors/imu (frame ids of two lengths), one stamp repeated, two out of order,
    one an hour ahead, a gap of 0.1 s; the field at half the rate on /sensors/mag."""
    Imu, Header, Time = (STORE.types[t] for t in ("sensor_msgs/msg/Imu", "std_msgs/msg/Header", "builtin_interfaces/msg/Time"))
    V, Q, B = STORE.types["geometry_msgs/msg/Vector3"], STORE.types["geometry_msgs/msg/Quaternion"], \
        STORE.types["sensor_msgs/msg/MagneticField"]
    t0 = 1_700_000_000_000_000_000
    stamps = [t0 + i * 5_000_000 for i in range(400)]
    stamps[100] = stamps[99]  # repeated
    stamps[200], stamps[201] = stamps[201], stamps[200]  # out of order: 201 comes first, 200 after it
    stamps[250] += 3600 * 10**9  # a lone stamp an hour ahead
    stamps = stamps[:300] + [s + 100_000_000 for s in stamps[300:]]  # a gap
    logged = [t0 + i * 5_000_000 + 700_000 + (100_000_000 if i >= 300 else 0) for i in range(400)]
    with Writer(path, version=8, storage_plugin=storage) as w:
        imu = w.add_connection("/sensors/imu", "sensor_msgs/msg/Imu", typestore=STORE)
        mag = w.add_connection("/sensors/mag", "sensor_msgs/msg/MagneticField", typestore=STORE)
        for i, s in enumerate(stamps):
            h = Header(Time(s // 10**9, s % 10**9), "imu" if i % 2 else "imu_frame")
            msg = Imu(h, Q(0.0, 0.0, 0.0, 1.0), np.zeros(9), V(0.01 * i, 0.02, 0.03), np.zeros(9),
                      V(0.1, 0.2, 9.81), np.zeros(9))
            w.write(imu, logged[i], STORE.serialize_cdr(msg, "sensor_msgs/msg/Imu"))
            if i % 2 == 0 and i not in (100, 200):
                field = B(h, V(2e-5, 1e-6, -4e-5), np.zeros(9))
                w.write(mag, logged[i], STORE.serialize_cdr(field, "sensor_msgs/msg/MagneticField"))
    return stamps


@pytest.mark.parametrize("storage", [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
def test_any_imu_bag_becomes_a_recording_with_its_losses_counted(tmp_path, storage):
    bag, out = tmp_path / "other", tmp_path / "other.tlog"
    _foreign_bag(bag, storage)
    done = import_bag(bag, "--out", out)
    assert done.returncode == 0, done.stderr
    # each message left out leaves a step of two periods: a gap, as the 0.1 s one
    assert "warning" in done.stderr and "1 stamp jump, 1 stamp backwards, 1 stamp repeated, 1 mag unmatched; 4 gaps" in done.stderr
    rec = Recording.from_tlog(out)
    p = json.loads(out.with_suffix(".json").read_text())["provenance"]
    assert p["lost"]["stamp_backwards"] == 1 and p["lost"]["stamp_repeated"] == 1 and p["lost"]["stamp_jump"] == 1
    assert p["gaps"]["count"] == 4 and abs(p["gaps"]["longest_s"] - 0.105) < 1e-6
    assert len(rec) == 397 and p["device_time"].startswith("microseconds since the first")
    assert (np.diff(rec.time_usec) > 0).all() and rec.time_usec[0] == 0
    np.testing.assert_allclose(rec.accel[0], [0.1, -0.2, -9.81], rtol=1e-6)  # FLU, +g up -> FRD specific force
    np.testing.assert_allclose(rec.gyro[3], [0.03, -0.02, -0.03], rtol=1e-6)
    fresh = rec.fresh(MAG_FIELDS)
    assert fresh.sum() == 197 and fresh[0] and not fresh[1] and p["lost"]["mag_unmatched"] == 1  # 250's
    np.testing.assert_allclose(rec.mag[1], [0.2, -0.01, 0.4], rtol=1e-6)  # tesla -> gauss, FRD, held
    analysed = run(*script("razor-ahrs"), str(out))
    assert analysed.returncode == 0, analysed.stderr


def test_bad_bags_get_one_line_and_nothing_is_written(thesis_tlog, tmp_path):
    no_imu = tmp_path / "no_imu"
    with Writer(no_imu, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/t", "sensor_msgs/msg/Temperature", typestore=STORE)
        msg = STORE.types["sensor_msgs/msg/Temperature"](
            STORE.types["std_msgs/msg/Header"](STORE.types["builtin_interfaces/msg/Time"](1, 0), "x"), 20.0, 0.0)
        w.write(c, 1, STORE.serialize_cdr(msg, "sensor_msgs/msg/Temperature"))
    good = tmp_path / "good"
    assert export(thesis_tlog / "R.tlog", "--rosbag2", good).returncode == 0
    truncated = tmp_path / "truncated"
    shutil.copytree(good, truncated)
    mcap = truncated / "good.mcap"
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    cases = [((no_imu,), "no sensor_msgs/msg/Imu topic"),
             ((good, "--topic", "/imu/mag"), "is sensor_msgs/msg/MagneticField, not sensor_msgs/msg/Imu"),
             ((good, "--topic", "/nothing"), "no topic /nothing"),
             ((truncated,), "cannot read the bag"),
             ((mcap,), "cannot read the bag"),
             ((tmp_path / "absent",), "not a ROS 2 bag")]
    for args, said in cases:
        out = tmp_path / "out.tlog"
        line = one_line(import_bag(*args, "--out", out))
        assert said in line, line
        assert sorted(os.listdir(tmp_path)) == ["good", "no_imu", "truncated"]


def test_export_refuses_what_it_must_not_replace(thesis_tlog, tmp_path):
    rec = thesis_tlog / "R.tlog"
    folder = tmp_path / "photos"
    folder.mkdir()
    (folder / "keep.jpg").write_text("x")
    assert "is not a ROS 2 bag" in one_line(export(rec, "--rosbag2", folder, "--force"))
    assert (folder / "keep.jpg").exists()
    bag = tmp_path / "bag"
    assert export(rec, "--rosbag2", bag).returncode == 0
    assert "give --force" in one_line(export(rec, "--rosbag2", bag))
    assert "nothing to write" in one_line(export(rec))
    assert "give --filter or --params" in one_line(export(rec, "--rosbag2", tmp_path / "b2", "--declination", "3"))
    assert "give --rosbag2" in one_line(export(rec, "--csv", tmp_path / "c.csv", "--noise", "n.json"))
    before = sorted(os.listdir(bag))
    again = export(rec, "--rosbag2", bag, "--force", "--filter", "mekf")
    assert again.returncode == 0, again.stderr
    assert sorted(os.listdir(bag)) == before and "/imu/data" in messages(bag)
    assert sorted(os.listdir(tmp_path)) == ["bag", "photos"]  # no temporary left beside it
    assert "is an input of this run" in one_line(export(rec, "--csv", tmp_path / "x.csv", "--rosbag2", thesis_tlog / "R.json"))
    assert not (tmp_path / "x.csv").exists()


def test_csv_has_named_si_columns_and_the_estimate(thesis_tlog, tmp_path):
    out = tmp_path / "R.csv"
    done = export(thesis_tlog / "R.tlog", "--csv", out, "--filter", "mekf")
    assert done.returncode == 0, done.stderr
    rec = Recording.from_tlog(thesis_tlog / "R.tlog")
    table = np.genfromtxt(out, delimiter=",", names=True)
    assert table.size == len(rec)
    np.testing.assert_array_equal(table["time_usec"], rec.time_usec)
    np.testing.assert_allclose(table["mag_frd_x_t"], rec.mag[:, 0] * 1e-4, rtol=1e-8)
    np.testing.assert_allclose(table["accel_frd_z_m_s2"], rec.accel[:, 2], rtol=1e-8)
    assert {"truth_qw_ned", "est_qw_ned", "est_heading_rad", "est_gyro_bias_frd_z_rad_s"} <= set(table.dtype.names)
    with open(out) as f:
        f.readline()
        host = [int(line.split(",")[1]) for line in f]
    assert (np.diff(host) > 0).all() and abs(host[0] / 1e3 - rec.host_usec[0]) < 50_000


def test_a_recording_without_host_stamps_still_exports(tmp_path):
    rec = make_recording(300)
    rec.host_usec = None
    from host.export.rosbag2 import write_bag

    counts = write_bag(rec, str(tmp_path / "b"))
    assert counts["/imu/data_raw"] == 300 and counts["/imu/mag"] == 150


@pytest.mark.parametrize("written_by", ["razor-export", "another driver"])
def test_the_chunked_mcap_read_is_rosbags_own(thesis_tlog, tmp_path, written_by):
    """The importer's read of an MCAP a chunk at a time gives what rosbags' reader gives one
    message at a time, in bytes and log times."""
    from host.datasets.rosbag2 import _mcap_blocks, _one_by_one

    bag = tmp_path / "bag"
    if written_by == "razor-export":
        assert export(thesis_tlog / "R.tlog", "--rosbag2", bag).returncode == 0
    else:
        Imu, Header, Time = (STORE.types[t] for t in ("sensor_msgs/msg/Imu", "std_msgs/msg/Header",
                                                         "builtin_interfaces/msg/Time"))
        V, Q = STORE.types["geometry_msgs/msg/Vector3"], STORE.types["geometry_msgs/msg/Quaternion"]
        with Writer(bag, version=8, storage_plugin=StoragePlugin.MCAP) as w:
            c = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=STORE)
            t = w.add_connection("/t", "sensor_msgs/msg/Temperature", typestore=STORE)
            for i in range(20_000):  # chunks of 1 MiB: several, the two topics interleaved in each
                s = 10**18 + i * 10**7
                h = Header(Time(s // 10**9, s % 10**9), "imu")
                w.write(c, s, STORE.serialize_cdr(Imu(h, Q(0.0, 0.0, 0.0, 1.0), np.zeros(9), V(i, 0.0, 0.0), np.zeros(9),
                                                      V(0.0, 0.0, 9.8), np.zeros(9)), "sensor_msgs/msg/Imu"))
                if i % 3 == 0:
                    w.write(t, s, STORE.serialize_cdr(STORE.types["sensor_msgs/msg/Temperature"](h, 20.0 + i, 0.0),
                                                      "sensor_msgs/msg/Temperature"))
    with Reader(bag) as reader:
        conns = {f"k{i}": c for i, c in enumerate(reader.connections)}
        fast, slow = _mcap_blocks(reader, conns), _one_by_one(reader, conns)
    assert fast is not None
    for key in conns:
        order = np.argsort(fast[key][1], kind="stable")
        np.testing.assert_array_equal(fast[key][1][order], slow[key][1])
        assert fast[key][0][order].tobytes() == b"".join(slow[key][0])


def test_a_bag_never_stamped_takes_its_receive_times(tmp_path):
    Imu, Header, Time = (STORE.types[t] for t in ("sensor_msgs/msg/Imu", "std_msgs/msg/Header", "builtin_interfaces/msg/Time"))
    V, Q = STORE.types["geometry_msgs/msg/Vector3"], STORE.types["geometry_msgs/msg/Quaternion"]
    bag = tmp_path / "unstamped"
    with Writer(bag, version=8, storage_plugin=StoragePlugin.SQLITE3) as w:
        c = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=STORE)
        for i in range(50):
            msg = Imu(Header(Time(0, 0), "imu"), Q(0.0, 0.0, 0.0, 1.0), np.zeros(9), V(0.0, 0.0, 0.0), np.zeros(9),
                      V(0.0, 0.0, 9.8), np.zeros(9))
            w.write(c, 10**18 + i * 20_000_000, STORE.serialize_cdr(msg, "sensor_msgs/msg/Imu"))
    done = import_bag(bag, "--out", tmp_path / "u.tlog")
    assert done.returncode == 0, done.stderr
    p = json.loads((tmp_path / "u.json").read_text())["provenance"]
    assert p["stamps"].startswith("the bag's receive times") and abs(p["rate_hz"] - 50.0) < 1e-9
    assert len(Recording.from_tlog(tmp_path / "u.tlog")) == 50
