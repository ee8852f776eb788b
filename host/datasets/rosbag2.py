"""Any ROS 2 bag of IMU data as a toolkit recording (``razor-import rosbag2``), read with ``rosbags``.

The samples are a sensor_msgs/Imu topic's (the one asked for, else the first), their header
stamps in order: REP-145's body FLU and +g up at rest turned back into the toolkit's body FRD
specific force (``host.ros``). A sensor_msgs/MagneticField topic (tesla) and a
sensor_msgs/Temperature topic are joined to the samples by stamp (within half a sample period),
their values held between messages as a board holds them, fresh where they came. Device time: a
bag ``razor-export`` wrote keeps the device's own clock in its metadata (``DEVICE_TIME_KEY``), and
its truth (PoseStamped, ENU / FLU) is read back; any other bag's device time is the microseconds
since its first stamp, and the host's the stamps themselves. Stamps that go back or repeat are
left out, as are samples not finite or beyond float32 (what a tlog holds), gaps are measured, and
every message left out is counted by cause in the manifest's provenance. An Imu message's own orientation is not imported (the toolkit's filters make theirs).
"""

from __future__ import annotations

import json
import os

import numpy as np
from rosbags.rosbag2 import Reader
from rosbags.rosbag2.storage_mcap import McapReader, decompress
from rosbags.typesys import get_typestore

from host.export.rosbag2 import DEVICE_TIME_KEY, IMU, MAG, POSE, RECORDING_KEY, TEMPERATURE, TOPICS_KEY, TYPESTORE
from host import ros
from protocol import RazorError, Recording
from protocol.recording import ACCEL_FIELDS, GYRO_FIELDS, MAG_FIELDS, TEMP_FIELD

GAP_PERIODS = 1.5  # a step of more sample periods than this is a gap
JUMP_PERIODS = 1000  # a lone stamp this many periods ahead of the one before, the next back below it: corrupt
FLOAT32_MAX = float(np.finfo(np.float32).max)  # a tlog carries the samples as float32


class BagError(RazorError):
    """A bag that cannot be read, or lacks what a recording needs."""


def _open(path: str) -> Reader:
    try:
        reader = Reader(path)
        reader.open()
    except FileNotFoundError:
        raise BagError(f"{path}: not a ROS 2 bag (no metadata.yaml, nor an .mcap or .db3 file)") from None
    except Exception as exc:  # noqa: BLE001 (rosbags and its storages raise many kinds; each is one line here)
        raise BagError(f"{path}: cannot read the bag: {_reason(exc)}") from None
    return reader


def _reason(exc: Exception) -> str:
    text = str(exc).strip().rstrip(".") or type(exc).__name__
    return text.splitlines()[0]


def _topic(reader: Reader, path: str, name: str | None, msgtype: str, what: str, required: bool):
    """The connection of topic name (of msgtype), else the bag's first of msgtype; None when
    there is none and it is not required."""
    topics = {c.topic: c for c in reader.connections}
    listed = ", ".join(f"{c.topic} ({c.msgtype})" for c in reader.connections) or "none"
    if name is not None:
        if name not in topics:
            raise BagError(f"{path}: no topic {name} (topics: {listed})")
        if topics[name].msgtype != msgtype:
            raise BagError(f"{path}: topic {name} is {topics[name].msgtype}, not {msgtype} ({what})")
        return topics[name]
    found = [c for c in reader.connections if c.msgtype == msgtype]
    if not found and required:
        raise BagError(f"{path}: no {msgtype} topic (topics: {listed})")
    return found[0] if found else None


def _values(raws, k: int, msgtype: str, fields) -> tuple[np.ndarray, np.ndarray]:
    """A topic's messages (a list of their bytes, or a uint8 (n, size) array of messages of one
    size) as (stamps ns (n,), values (n, k)): in one numpy pass where every message has one layout
    (``ros.Stamped``), else one by one with rosbags' deserialiser (fields: the message to its k
    values)."""
    if not len(raws):
        return np.zeros(0, np.int64), np.zeros((0, k))
    as_array = isinstance(raws, np.ndarray)
    layout = ros.Stamped.of_message(raws[0].tobytes() if as_array else raws[0], k)
    decoded = None if layout is None else layout.decode(raws.tobytes() if as_array else b"".join(raws), len(raws))
    if decoded is not None:
        return decoded
    store = get_typestore(TYPESTORE)
    stamps, values = np.empty(len(raws), np.int64), np.empty((len(raws), k))
    for i, raw in enumerate(raws):
        msg = store.deserialize_cdr(raw.tobytes() if as_array else raw, msgtype)
        stamps[i] = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        values[i] = fields(msg)
    return stamps, values


def _xyz(v) -> list[float]:
    return [v.x, v.y, v.z]


def _xyzw(q) -> list[float]:
    return [q.x, q.y, q.z, q.w]


FIELDS = {  # each message type's float64s after its header, as ros.Stamped lays them out
    IMU: (ros.IMU_FIELDS, lambda m: [*_xyzw(m.orientation), *m.orientation_covariance, *_xyz(m.angular_velocity),
                                     *m.angular_velocity_covariance, *_xyz(m.linear_acceleration),
                                     *m.linear_acceleration_covariance]),
    MAG: (ros.MAG_FIELDS, lambda m: [*_xyz(m.magnetic_field), *m.magnetic_field_covariance]),
    TEMPERATURE: (ros.TEMP_FIELDS, lambda m: [m.temperature, m.variance]),
    POSE: (ros.POSE_FIELDS, lambda m: [*_xyz(m.pose.position), *_xyzw(m.pose.orientation)]),
}


def _read(reader: Reader, path: str, conns: dict) -> dict:
    """Every message of the connections conns (key -> connection) as (stamps, values, log times)."""
    try:
        raws = _mcap_blocks(reader, conns) or _one_by_one(reader, conns)
        out = {}
        for key, conn in conns.items():
            k, fields = FIELDS[conn.msgtype]
            stamps, values = _values(raws[key][0], k, conn.msgtype, fields)
            out[key] = (stamps, values, raws[key][1])
    except Exception as exc:  # noqa: BLE001 (a truncated or damaged storage: rosbags, struct, zstd, sqlite)
        raise BagError(f"{path}: cannot read the bag's messages: {_reason(exc)}") from None
    return out


def _one_by_one(reader: Reader, conns: dict) -> dict:
    """key -> (the messages' bytes, log times), read with rosbags' reader one message at a time."""
    by_id = {c.id: key for key, c in conns.items()}
    raws, logs = {key: [] for key in conns}, {key: [] for key in conns}
    for conn, log_ns, raw in reader.messages(connections=list(conns.values())):
        raws[by_id[conn.id]].append(raw)
        logs[by_id[conn.id]].append(log_ns)
    return {key: (raws[key], np.array(logs[key], np.int64)) for key in conns}


def _mcap_blocks(reader: Reader, conns: dict) -> dict | None:
    """key -> ([the messages' bytes], log times), a chunk at a time from an indexed MCAP: the
    chunk's message index gives each message's place, numpy gathers them (rosbags' own reader
    costs a few microseconds a message: most of an hour's import). None where that cannot be
    done (sqlite3, an MCAP without its index, messages of one topic of several sizes, counts
    that differ from the bag's): the caller reads them one by one."""
    storages = getattr(reader.storage, "storages", None) or [reader.storage]
    if not all(isinstance(s, McapReader) and s.chunks for s in storages):
        return None
    parts = {key: [] for key in conns}
    for s in storages:
        ids = {cid: key for cid, ch in s.channels.items() for key, c in conns.items()
               if ch.topic == c.topic and ch.schema == c.msgtype}
        for chunk in s.chunks:
            if not chunk.message_index_offsets:
                return None
            wanted = [cid for cid in chunk.message_index_offsets if cid in ids]
            if not wanted:
                continue
            s.bio.seek(chunk.chunk_start_offset + 9 + 24)
            crc = int.from_bytes(s.bio.read(4), "little")
            s.bio.seek(chunk.chunk_start_offset + 9 + 40 + len(chunk.compression))
            data = np.frombuffer(decompress(s.bio.read(chunk.compressed_size), chunk.compression,
                                            chunk.uncompressed_size, crc), np.uint8)
            for cid in wanted:
                s.bio.seek(chunk.message_index_offsets[cid])
                head = s.bio.read(15)  # opcode 0x07, length, channel, the entries' length
                if len(head) < 15 or head[0] != 0x07:
                    return None
                entries = np.frombuffer(s.bio.read(int.from_bytes(head[11:15], "little")), "<u8").reshape(-1, 2)
                logs, at = entries[:, 0].astype(np.int64), entries[:, 1].astype(np.int64)
                if at.size and (at.max() + 31 > data.size or (data[at] != 0x05).any()):
                    return None
                length = data[at[:, None] + 1 + np.arange(8)].copy().view("<u8")[:, 0]
                if at.size and (length != length[0]).any():
                    return None
                size = int(length[0]) - 22 if at.size else 0
                if at.size and at.max() + 31 + size > data.size:
                    return None
                step = 31 + size  # a message record: opcode, length, channel, sequence, two times, then the data
                if at.size and (np.diff(at) == step).all():  # laid end to end (as razor-export writes them): a view
                    rows = data[at[0]:at[0] + at.size * step].reshape(-1, step)[:, 31:]
                else:
                    rows = data[at[:, None] + 31 + np.arange(size)]
                parts[ids[cid]].append((logs, rows))
    out = {}
    for key, conn in conns.items():
        sizes = {rows.shape[1] for _, rows in parts[key] if rows.size}
        n = sum(rows.shape[0] for _, rows in parts[key])
        if len(sizes) > 1 or (conn.msgcount and n != conn.msgcount):
            return None
        logs = np.concatenate([lg for lg, _ in parts[key]]) if parts[key] else np.zeros(0, np.int64)
        rows = np.concatenate([r for _, r in parts[key]]) if parts[key] else np.zeros((0, 0), np.uint8)
        out[key] = (rows, logs)
    return out


def _in_order(stamps: np.ndarray, counts: dict) -> np.ndarray:
    """The messages kept: each stamp after every one before it (counted: stamp_backwards,
    stamp_repeated), once a lone stamp far ahead of its neighbours, which the next one does not
    follow, is left out (stamp_jump; else every message after it would seem to go back)."""
    keep = np.ones(stamps.size, bool)
    if stamps.size >= 3:
        prev, here, nxt = stamps[:-2], stamps[1:-1], stamps[2:]
        typical = float(np.median(np.diff(stamps))) if stamps.size > 1 else 0.0
        lone = (here - prev > JUMP_PERIODS * max(typical, 1.0)) & (nxt < here) & (nxt > prev)
        keep[1:-1] = ~lone
    counts["stamp_jump"] = int((~keep).sum())
    kept = stamps[keep]
    before = np.concatenate(([np.iinfo(np.int64).min], np.maximum.accumulate(kept)[:-1])) if kept.size else kept
    counts["stamp_backwards"] = int((kept < before).sum())
    counts["stamp_repeated"] = int((kept == before).sum())
    keep[keep] = kept > before
    return keep


def _join(stamps: np.ndarray, other: np.ndarray, period_ns: float) -> tuple[np.ndarray, np.ndarray]:
    """Each of the other messages' stamps matched to the nearest of the samples' (increasing, at
    least two) within half a period: (sample index of each matched message, which matched)."""
    j = np.clip(np.searchsorted(stamps, other), 1, stamps.size - 1)
    j = np.where(np.abs(stamps[j - 1] - other) <= np.abs(stamps[j] - other), j - 1, j)
    ok = np.abs(stamps[j] - other) <= 0.5 * period_ns
    return j[ok], ok


def _held(n: int, at: np.ndarray, values: np.ndarray, before) -> tuple[np.ndarray, np.ndarray]:
    """(n, ...) values given at samples at, held until the next (before the first: before), and
    where they are fresh."""
    fresh = np.zeros(n, bool)
    fresh[at] = True
    out = np.full((n,) + values.shape[1:], before, np.float64)
    out[at] = values
    last = np.maximum.accumulate(np.where(fresh, np.arange(n), -1))
    has = last >= 0
    out[has] = out[last[has]]
    return out, fresh


def _device_time(reader: Reader, stamps: np.ndarray) -> tuple[np.ndarray, str]:
    """The samples' device times from the bag's clock fit (razor-export's), else from the stamps."""
    custom = getattr(reader.storage, "metadata", None)
    custom = getattr(custom, "custom", None) or {}
    if DEVICE_TIME_KEY in custom:
        try:
            fit = ros.ClockFit.from_dict(json.loads(custom[DEVICE_TIME_KEY]))
            return fit.device_usec(stamps), f"the device's clock, from the bag's {DEVICE_TIME_KEY} (razor-export)"
        except (ValueError, KeyError, TypeError, ZeroDivisionError):
            pass
    return np.rint((stamps - stamps[0]) / 1000.0).astype(np.int64), "microseconds since the first header stamp"


def _custom(reader: Reader, key: str) -> dict:
    """A JSON object razor-export kept in the bag's metadata; {} where there is none (or it is not)."""
    custom = getattr(getattr(reader.storage, "metadata", None), "custom", None) or {}
    try:
        doc = json.loads(custom.get(key, "{}"))
    except (ValueError, TypeError):
        return {}
    return doc if isinstance(doc, dict) else {}


def read_bag(path: str, topic: str | None = None, mag_topic: str | None = None) -> tuple[Recording, dict]:
    """The bag at path as a Recording, and the manifest's extra keys (provenance with the counts)."""
    reader = _open(path)
    try:
        razor, about = _custom(reader, TOPICS_KEY), _custom(reader, RECORDING_KEY)
        conns = {"imu": _topic(reader, path, topic, IMU, "the samples", True)}
        for key, name, msgtype in (("mag", mag_topic, MAG), ("temperature", None, TEMPERATURE)):
            c = _topic(reader, path, name or razor.get(key), msgtype, key, False)
            if c is not None:
                conns[key] = c
        if "truth" in razor and any(c.topic == razor["truth"] and c.msgtype == POSE for c in reader.connections):
            conns["truth"] = _topic(reader, path, razor["truth"], POSE, "truth", True)
        data = _read(reader, path, conns)
        rec, counts = _recording(reader, path, data)
    finally:
        reader.close()
    extra = {"provenance": {
        "dataset": "ROS 2 bag", "source": os.path.abspath(path),
        "topics": {key: {"name": c.topic, "type": c.msgtype} for key, c in conns.items()},
        **counts,
        "axes": "REP-103 / REP-145: body FLU into FRD (x, -y, -z), world ENU into NED; +g up at rest into the "
                "accelerometer's specific force in FRD; tesla into gauss",
        "orientation": "the Imu messages' own orientation is not imported"}}
    if isinstance(about.get("site"), dict) and about["site"]:
        extra["site"] = about["site"]
    for key in ("params", "device"):
        if isinstance(about.get(key), dict):
            rec.meta[key] = about[key]
    return rec, extra


def _recording(reader: Reader, path: str, data: dict) -> tuple[Recording, dict]:
    """The Recording of the messages read (``_read``), and the provenance's counts."""
    stamps, values, logs = data["imu"]
    counts = {"messages": {key: int(d[0].size) for key, d in data.items()}}
    lost = {}
    by_log = bool(stamps.size) and not stamps.any()  # a driver that never stamped: when they were logged
    counts["stamps"] = ("the bag's receive times (every header stamp is zero)" if by_log
                        else "the Imu messages' header stamps")
    stamps = logs if by_log else stamps
    order = np.argsort(logs, kind="stable")  # the order the messages were recorded in
    stamps, values = stamps[order], values[order]
    keep = _in_order(stamps, lost)
    finite = _fits(values[:, ros.GYRO:ros.GYRO + 3]) & _fits(values[:, ros.ACCEL:ros.ACCEL + 3])
    lost["not_finite"] = int((keep & ~finite).sum())
    keep &= finite
    stamps, values = stamps[keep], values[keep]
    if stamps.size < 2:
        raise BagError(f"{path}: {stamps.size} usable Imu samples (of {counts['messages']['imu']} messages)")
    steps = np.diff(stamps)
    period = float(np.median(steps))
    gaps = steps > GAP_PERIODS * period
    counts["gaps"] = {"count": int(gaps.sum()), "longest_s": float(steps.max() * 1e-9) if gaps.any() else 0.0,
                      "total_s": float((steps[gaps] - period).sum() * 1e-9)}
    others = {key: (d[2] if by_log else d[0], d[1]) for key, d in data.items() if key != "imu"}
    mag, temperature, truth, fields = _joined(others, stamps, period, lost)
    time_usec, counts["device_time"] = _device_time(reader, stamps)
    counts["lost"] = lost
    counts["rate_hz"] = 1e9 / period
    rec = Recording(time_usec=time_usec, gyro=ros.body_to_flu(values[:, ros.GYRO:ros.GYRO + 3]),
                    accel=ros.body_to_flu(values[:, ros.ACCEL:ros.ACCEL + 3]), mag=mag, temperature=temperature,
                    fields_updated=fields, truth_q=truth, host_usec=stamps // 1000, mag_unit="gauss",
                    meta={"params": {}})
    return rec, counts


def _fits(v: np.ndarray) -> np.ndarray:
    """Rows (n, 3) whose values are finite and within float32 (what a tlog holds)."""
    with np.errstate(invalid="ignore"):
        return (np.abs(v) <= FLOAT32_MAX).all(axis=1)


def _joined(others: dict, stamps: np.ndarray, period: float, lost: dict):
    """The field (gauss, FRD; held), the temperature (held) and the truth (NED / FRD) at the samples
    stamped stamps, from the other topics' (stamps, values), and the fresh-field bits; the messages
    no sample matched counted in lost."""
    n = stamps.size
    fields = np.full(n, ACCEL_FIELDS | GYRO_FIELDS, np.uint16)
    mag, temperature, truth = np.zeros((n, 3)), np.full(n, np.nan), None
    for key, (other, values) in others.items():
        finite = {"mag": lambda v: _fits(v[:, :3] * ros.GAUSS_PER_TESLA), "temperature": lambda v: _fits(v[:, :1]),
                  "truth": lambda v: np.ones(len(v), bool)}[key](values)
        at, ok = _join(stamps, other, period)
        lost[f"{key}_unmatched"] = int((~ok).sum())
        if key != "truth":
            lost[f"{key}_not_finite"] = int((ok & ~finite).sum())
        at, v = at[finite[ok]], values[ok & finite]
        if key == "mag":
            mag, fresh = _held(n, at, ros.body_to_flu(v[:, :3]) * ros.GAUSS_PER_TESLA, 0.0)
            fields[fresh] |= MAG_FIELDS
        elif key == "temperature":
            temperature, fresh = _held(n, at, v[:, 0], np.nan)
            fields[fresh] |= TEMP_FIELD
        else:
            truth = np.full((n, 4), np.nan)
            truth[at] = ros.q_from_ros(v[:, [6, 3, 4, 5]])  # the pose's orientation x, y, z, w as w, x, y, z
    return mag, temperature, truth, fields

