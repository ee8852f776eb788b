"""A recording as a ROS 2 bag (rosbag2, MCAP or sqlite3 storage), written with ``rosbags``.

Topics, as ROS IMU drivers lay them out (``Topics``): sensor_msgs/Imu on /imu/data_raw, or
/imu/data when it carries a filter's orientation; sensor_msgs/MagneticField (tesla) on /imu/mag
where the magnetometer was fresh; sensor_msgs/Temperature on /imu/temperature; the truth, where
the recording has it, as geometry_msgs/PoseStamped on /imu/truth (its position zero). Frames and
units follow REP-103 and REP-145 (``host.ros``); the truth's frame_id is the world's (``map``,
REP-105), the others' the sensor's (``imu_link``); header.stamp is the host's UTC from the
recording's clock fit, and the bag's log time is the same stamp. Covariances a recording does not
know are zero, and orientation_covariance[0] is -1 where there is no orientation (REP-145).

The fit is kept in the bag's metadata (``custom_data``, key ``DEVICE_TIME_KEY``), so that
``razor-import rosbag2`` gives the device's own times back, to the microsecond.

MCAP is written a block of messages at a time (``_BulkMcapWriter``): rosbags' MCAP writer with
its per-message Python cost taken out, what makes an hour at 100 Hz a few seconds
(docs/benchmarks.md, ``benchmarks/ros_speed.py``).
"""

from __future__ import annotations

import json
import os
import shutil
from collections import defaultdict
from dataclasses import dataclass
from io import BytesIO

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.storage_mcap import McapWriter, PendingChunk, write_record, write_string, write_uint32, write_uint64
from rosbags.typesys import Stores, get_typestore

from host import ros
from protocol.files import fsync_folder, temp_name
from protocol.recording import DEVICE_BACK_TOLERANCE_US, MAG_FIELDS, MAG_UNITS, TEMP_FIELD, Recording

TYPESTORE = Stores.ROS2_JAZZY
BAG_VERSION = 8  # rosbag2's metadata version (the oldest rosbags writes)
DEVICE_TIME_KEY = "razor.device_time"  # custom_data: the ClockFit, as JSON
TOPICS_KEY = "razor.topics"  # custom_data: which topic holds what, as JSON
RECORDING_KEY = "razor.recording"  # custom_data: the recording's site, parameters and device, as JSON
IMU, MAG, TEMPERATURE, POSE = ("sensor_msgs/msg/Imu", "sensor_msgs/msg/MagneticField",
                               "sensor_msgs/msg/Temperature", "geometry_msgs/msg/PoseStamped")
STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
BLOCK = 1024  # samples encoded at a time (about one MCAP chunk of 1 MiB with every topic)


@dataclass(frozen=True)
class Topics:
    """The topic names (None: the driver's usual one; imu: /imu/data with an orientation, else
    /imu/data_raw)."""

    imu: str | None = None
    mag: str = "/imu/mag"
    temperature: str = "/imu/temperature"
    truth: str = "/imu/truth"

    def imu_name(self, oriented: bool) -> str:
        return self.imu or ("/imu/data" if oriented else "/imu/data_raw")


@dataclass(frozen=True)
class Orientation:
    """A filter's estimate for the Imu messages: q (N, 4) body FRD -> NED (NaN rows before it
    starts); p_ned (N, 3) the variances of its attitude error about the NED axes (rad^2), or None
    where the filter does not state them so (its covariance then unknown: zeros)."""

    q: np.ndarray
    p_ned: np.ndarray | None


def noise_variances(noise: dict, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample variances (3 axes, FRD; the same in FLU) of the gyro (rad^2/s^2) and the
    accelerometer (m^2/s^4) from razor-noise's noise.json: white noise density squared times the
    sample rate. KeyError / TypeError for a file without them."""
    gyro = [float(noise["gyro"][a]["white_noise_rad_s_rt_hz"]) ** 2 * rate_hz for a in "xyz"]
    accel = [float(noise["accel"][a]["white_noise_m_s2_rt_hz"]) ** 2 * rate_hz for a in "xyz"]
    return np.array(gyro), np.array(accel)


class _BulkMcapWriter(McapWriter):
    """rosbags' MCAP storage with ``write_block``: n messages of one channel, all one size, in one
    numpy pass (the records as MCAP lays them out: opcode 0x05, length, channel, sequence, log and
    publish times, data) instead of n calls of ``write``; ``close_chunk`` writes the chunk's
    message indexes (MCAP's opcode 0x07: channel, then log time and offset per message) from
    numpy arrays, as rosbags' own does from its per-message list."""

    def write_block(self, cid: int, stamps_ns: np.ndarray, rows: np.ndarray) -> None:
        n, size = rows.shape
        rec = np.zeros(n, np.dtype({"names": ["op", "length", "channel", "log", "publish", "data"],
                                    "formats": ["u1", "<u8", "<u2", "<u8", "<u8", ("u1", (size,))],
                                    "offsets": [0, 1, 9, 15, 23, 31], "itemsize": 31 + size}))
        rec["op"], rec["length"], rec["channel"] = 0x05, 22 + size, cid
        rec["log"] = rec["publish"] = stamps_ns
        rec["data"] = rows
        at = self.chunk.bio.tell() + np.arange(n, dtype=np.int64) * rec.dtype.itemsize
        self.chunk.bio.write(rec.tobytes())
        self.chunk.msgs[cid].append(np.column_stack([stamps_ns, at]))
        lo, hi = int(stamps_ns.min()), int(stamps_ns.max())
        self.chunk.message_start_time = min(lo, self.chunk.message_start_time)
        self.chunk.message_end_time = max(hi, self.chunk.message_end_time)
        self.message_start_time = min(lo, self.message_start_time)
        self.message_end_time = max(hi, self.message_end_time)
        self.channel_stats[cid] += n
        if self.chunk.bio.tell() > 2**20:
            self.close_chunk()

    def close_chunk(self) -> None:
        """The pending chunk (opcode 0x06), its message indexes and its chunk index entry, as
        rosbags' ``McapWriter.close_chunk`` writes them."""
        chunk = self.chunk
        rec = BytesIO()
        write_uint64(rec, chunk.message_start_time)
        write_uint64(rec, chunk.message_end_time)
        write_uint64(rec, chunk.bio.tell())
        write_uint32(rec, 0)
        compressed = self.compressor(chunk.bio.getvalue())
        write_string(rec, self.compression)
        write_uint64(rec, len(compressed))
        rec.write(compressed)
        chunk_start = self.bio.tell()
        write_record(self.bio, 0x06, rec)
        chunk_end = self.bio.tell()
        offsets = []
        for cid, parts in chunk.msgs.items():
            entries = np.concatenate([np.asarray(p, np.int64).reshape(-1, 2) for p in parts]).astype("<u8")
            offsets.append((cid, self.bio.tell()))
            rec = BytesIO()
            rec.write(int(cid).to_bytes(2, "little"))
            write_uint32(rec, entries.size * 8)
            rec.write(entries.tobytes())
            write_record(self.bio, 0x07, rec)
        rec = BytesIO()
        write_uint64(rec, chunk.message_start_time)
        write_uint64(rec, chunk.message_end_time)
        write_uint64(rec, chunk_start)
        write_uint64(rec, chunk_end - chunk_start)
        write_uint32(rec, len(offsets) * 10)
        for cid, offset in offsets:
            rec.write(int(cid).to_bytes(2, "little"))
            write_uint64(rec, offset)
        write_uint64(rec, self.bio.tell() - chunk_end)
        write_string(rec, self.compression)
        write_uint64(rec, len(compressed))
        write_uint64(rec, chunk.bio.tell())
        self.chunks.append(rec)
        self.chunk = PendingChunk(2**63 - 1, 0, BytesIO(), defaultdict(list))


def _write_block(writer: Writer, conn, stamps_ns: np.ndarray, rows: np.ndarray) -> None:
    """n messages to conn: in one block on MCAP, one by one on sqlite3."""
    if not stamps_ns.size:
        return
    if isinstance(writer.storage, _BulkMcapWriter):
        writer.storage.write_block(conn.id, stamps_ns, rows)
        writer.counts[conn.id] += stamps_ns.size
        writer.min_timestamp = min(writer.min_timestamp, int(stamps_ns.min()))
        writer.max_timestamp = max(writer.max_timestamp, int(stamps_ns.max()))
        return
    for stamp, row in zip(stamps_ns.tolist(), rows):
        writer.write(conn, stamp, row.tobytes())


def _imu_values(rec: Recording, lo: int, hi: int, orientation: Orientation | None, cov) -> np.ndarray:
    """Samples lo:hi's Imu fields after the header (n, ros.IMU_FIELDS)."""
    v = np.zeros((hi - lo, ros.IMU_FIELDS))
    v[:, ros.GYRO:ros.GYRO + 3] = ros.body_to_flu(rec.gyro[lo:hi])
    v[:, ros.ACCEL:ros.ACCEL + 3] = ros.body_to_flu(rec.accel[lo:hi])
    if cov is not None:
        v[:, ros.GYRO_COV:ros.GYRO_COV + 9] = ros.body_covariance(cov[0])
        v[:, ros.ACCEL_COV:ros.ACCEL_COV + 9] = ros.body_covariance(cov[1])
    if orientation is None:
        v[:, ros.ORIENTATION_COV] = -1.0
        return v
    q = orientation.q[lo:hi]
    known = np.isfinite(q).all(axis=1)
    v[:, ros.ORIENTATION + 3] = 1.0  # the identity where the filter has not started, marked unknown
    v[known, ros.ORIENTATION:ros.ORIENTATION + 4] = ros.q_to_ros(q[known])[:, [1, 2, 3, 0]]
    if orientation.p_ned is not None:
        v[known, ros.ORIENTATION_COV:ros.ORIENTATION_COV + 9] = ros.world_covariance(orientation.p_ned[lo:hi][known])
    v[~known, ros.ORIENTATION_COV] = -1.0
    return v


def _streams(rec: Recording, lo: int, hi: int, stamps: np.ndarray, orientation, cov):
    """(topic key, stamps, values) of each topic's messages from samples lo:hi."""
    s = stamps[lo:hi]
    yield "imu", s, _imu_values(rec, lo, hi, orientation, cov)
    mag = rec.fresh(MAG_FIELDS)[lo:hi] & np.isfinite(rec.mag[lo:hi]).all(axis=1)
    tesla = ros.body_to_flu(rec.mag[lo:hi][mag]) * (MAG_UNITS[rec.mag_unit] / ros.GAUSS_PER_TESLA)
    yield "mag", s[mag], np.hstack([tesla, np.zeros((tesla.shape[0], 9))])
    temp = rec.fresh(TEMP_FIELD)[lo:hi] & np.isfinite(rec.temperature[lo:hi])
    yield "temperature", s[temp], np.column_stack([rec.temperature[lo:hi][temp], np.zeros(int(temp.sum()))])
    if rec.truth_q is not None:
        truth = np.isfinite(rec.truth_q[lo:hi]).all(axis=1)
        q = ros.q_to_ros(rec.truth_q[lo:hi][truth])
        yield "truth", s[truth], np.hstack([np.zeros((q.shape[0], 3)), q[:, [1, 2, 3, 0]]])


def write_bag(rec: Recording, out: str, *, storage: str = "mcap", frame_id: str = "imu_link",
              world_frame_id: str = "map", topics: Topics = Topics(), orientation: Orientation | None = None,
              noise=None, site: dict | None = None, replace: bool = False) -> dict:
    """rec as the bag (a folder) out, built in a temporary folder beside it, synced and renamed
    into place (replace: over an earlier bag; the caller checks it is one). frame_id: the sensor
    messages' frame; world_frame_id: the truth's (a pose is given in the world's). noise: the per-sample
    variances of ``noise_variances``, or None; site: the manifest's ``site`` (kept in the bag's
    metadata with the recording's parameters and device). Returns the messages written per topic."""
    fit = ros.fit_clock(rec.time_usec, rec.host_usec, DEVICE_BACK_TOLERANCE_US)
    stamps = fit.stamps_ns(rec.time_usec)
    names = {"imu": topics.imu_name(orientation is not None), "mag": topics.mag,
             "temperature": topics.temperature, "truth": topics.truth}
    types = {"imu": IMU, "mag": MAG, "temperature": TEMPERATURE, "truth": POSE}
    layouts = {key: ros.Stamped(frame, k) for key, frame, k in
               (("imu", frame_id, ros.IMU_FIELDS), ("mag", frame_id, ros.MAG_FIELDS),
                ("temperature", frame_id, ros.TEMP_FIELDS), ("truth", world_frame_id, ros.POSE_FIELDS))}
    work = temp_name(out)
    os.mkdir(work)
    try:
        bag = os.path.join(work, os.path.basename(os.path.abspath(out)))
        writer = Writer(bag, version=BAG_VERSION, storage_plugin=STORAGES[storage])
        writer.STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: _BulkMcapWriter}
        typestore = get_typestore(TYPESTORE)
        with writer:
            keys = [k for k in types if k != "truth" or rec.truth_q is not None]
            conns = {k: writer.add_connection(names[k], types[k], typestore=typestore) for k in keys}
            writer.set_custom_data(DEVICE_TIME_KEY, json.dumps(fit.to_dict()))
            writer.set_custom_data(TOPICS_KEY, json.dumps({k: names[k] for k in keys}))
            writer.set_custom_data(RECORDING_KEY, json.dumps({
                "site": site or {}, "params": rec.meta.get("params", {}), "device": rec.meta.get("device", {})}))
            for lo in range(0, len(rec), BLOCK):
                for key, s, values in _streams(rec, lo, min(lo + BLOCK, len(rec)), stamps, orientation, noise):
                    _write_block(writer, conns[key], s, layouts[key].encode(s, values))
        counts = {conns[k].topic: writer.counts[conns[k].id] for k in keys}
        _synced(bag)
        _into_place(bag, out, replace)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return counts


def _synced(folder: str) -> None:
    """Every file of folder, and the folder, on the disk (before the rename that publishes it)."""
    for name in os.listdir(folder):
        with open(os.path.join(folder, name), "rb") as f:
            os.fsync(f.fileno())
    fsync_folder(folder)


def _into_place(bag: str, out: str, replace: bool) -> None:
    """The finished bag renamed to out; an earlier bag there (replace) moved aside first and
    removed once the new one is in place."""
    old = None
    if replace and os.path.isdir(out):
        old = temp_name(out)
        os.rename(out, old)
    try:
        os.rename(bag, out)
    except OSError:
        if old is not None:
            os.rename(old, out)
        raise
    fsync_folder(os.path.dirname(os.path.abspath(out)))
    if old is not None:
        shutil.rmtree(old)
