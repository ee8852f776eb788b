"""The in-memory recording: one type for every part of the toolkit.

Arrays are SI and in the body frame FRD (DESIGN.md): gyro in rad/s, accelerometer specific force in
m/s^2 (level and at rest z reads about -9.81), magnetic field in ``mag_unit``, temperature in degC.
Ground truth ``truth_q`` is [w, x, y, z], body -> NED, NaN rows where there is none.

``Recording.from_tlog`` is a bulk decoder: one compiled pass over the file indexes every record, a
second reads the HIGHRES_IMU payloads' fields straight into the arrays, the ATT_POS_MOCAP payloads
are unpacked as numpy structured arrays; only the few metadata messages (HEARTBEAT, AUTOPILOT_VERSION, PARAM_VALUE, STATUSTEXT) go through pymavlink.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import os
import warnings
from dataclasses import dataclass, field, replace

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from protocol import _kernels, codec, files, params as params_table
from protocol.errors import ManifestError, RecordingError, TlogWarning
from protocol.manifest import manifest_path, read_manifest
from protocol.tlog import STAMP, STAMP_BACK_TOLERANCE_US, TlogWriter, host_now_usec, offsets_text, read_index, release

HIGHRES_IMU = mavlink.MAVLINK_MSG_ID_HIGHRES_IMU
ATT_POS_MOCAP = mavlink.MAVLINK_MSG_ID_ATT_POS_MOCAP

ACCEL_FIELDS = 0x0007
GYRO_FIELDS = 0x0038
MAG_FIELDS = 0x01C0
TEMP_FIELD = 0x1000
IMU_FIELDS = ACCEL_FIELDS | GYRO_FIELDS | MAG_FIELDS | TEMP_FIELD

MAG_UNITS = {"gauss": 1.0, "uT": 0.01}  # factor to gauss, the unit HIGHRES_IMU carries

WRAP_32 = 2**32
DEVICE_BACK_TOLERANCE_US = 1_000_000  # samples out of order by less are no restart of the clock


def unwrap_micros32(time_usec: np.ndarray) -> tuple[np.ndarray, int]:
    """Undo wraps of a 32-bit microsecond clock (SAMD21 ``micros()`` wraps every 71.6 min).

    A wrap is a step from the upper half of the 32-bit range to the lower half that would be a
    forward step of under 2^31 us once 2^32 is added. A 64-bit clock is returned as it is.
    Returns (int64 times, number of wraps undone).
    """
    t = np.asarray(time_usec).astype(np.int64, copy=False)
    if t.size < 2 or t.max() >= WRAP_32:
        return t, 0
    prev, nxt = t[:-1], t[1:]
    wrap = (prev >= 2**31) & (nxt < 2**31) & (nxt + WRAP_32 - prev < 2**31)
    if not wrap.any():
        return t, 0
    out = t.copy()
    out[1:] += np.cumsum(wrap) * WRAP_32
    return out, int(wrap.sum())


VECTORS = {"gyro": ("xgyro", "ygyro", "zgyro"), "accel": ("xacc", "yacc", "zacc"),
           "mag": ("xmag", "ymag", "zmag")}  # HIGHRES_IMU's fields of each vector, x y z
LOAD_CHUNK = 1 << 16  # samples whose payloads are gathered from the file at a time (4 MB of them)


@functools.cache
def return_freed_arrays() -> None:
    """Have glibc's malloc hand the memory of every array of 1 MiB or more back to the system when
    it is freed. By default its threshold for that rises with the largest block freed, up to 32
    MiB: once a long log's first big array is freed, the next ones (a 7-hour log's columns are
    10 to 30 MB) come from the heap, whose freed space stays counted in the process (a 7-hour
    load held 120 MB it no longer used, and razor-noise's analysis added its own on top). For a
    program that makes a few large arrays (razor-noise); one that makes and frees many in turn
    (razor-ahrs's filter, a part at a time) pays each one's pages again (0.7 s on a 7-hour log),
    and keeps the default. Once per process; nothing where the C library is not glibc."""
    mallopt = getattr(ctypes.CDLL(None), "mallopt", None)
    if mallopt is not None:
        mallopt(-3, 1 << 20)  # M_MMAP_THRESHOLD (fixed: no longer adjusted)


def _floats(value) -> np.ndarray:
    """float32 arrays as they are (a tlog's samples as the wire carries them: exact), anything else
    as float64."""
    value = np.asarray(value)
    return value if value.dtype == np.float32 else value.astype(np.float64, copy=False)


@dataclass
class Recording:
    """IMU samples (N of them) with optional ground truth and metadata.

    time_usec (N,) int64 device time since boot, 64-bit; gyro (N, 3) rad/s; accel (N, 3) m/s^2;
    mag (N, 3) in ``mag_unit``; temperature (N,) degC (these four float64, or float32 when given so:
    ``from_tlog(float32=True)``); fields_updated (N,) uint16 HIGHRES_IMU
    fresh-field bits; truth_q (N, 4) or None; host_usec (N,) int64 host Unix time or None;
    meta: JSON-able dict (``device``, ``params``, ``statustext``, ``source``, ``load``, ...).
    """

    time_usec: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    mag: np.ndarray
    temperature: np.ndarray
    fields_updated: np.ndarray
    truth_q: np.ndarray | None = None
    host_usec: np.ndarray | None = None
    mag_unit: str = "gauss"
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = np.shape(self.time_usec)[0] if np.ndim(self.time_usec) == 1 else -1
        if n < 0:
            raise RecordingError("time_usec must be one-dimensional")
        self.time_usec = np.asarray(self.time_usec, dtype=np.int64)
        for name in ("gyro", "accel", "mag"):
            value = _floats(getattr(self, name))
            if value.shape != (n, 3):
                raise RecordingError(f"{name} has shape {value.shape}, expected ({n}, 3)")
            setattr(self, name, value)
        self.temperature = _floats(self.temperature)
        self.fields_updated = np.asarray(self.fields_updated, dtype=np.uint16)
        for name in ("temperature", "fields_updated"):
            if getattr(self, name).shape != (n,):
                raise RecordingError(f"{name} has shape {getattr(self, name).shape}, expected ({n},)")
        if self.truth_q is not None:
            self.truth_q = np.asarray(self.truth_q, dtype=np.float64)
            if self.truth_q.shape != (n, 4):
                raise RecordingError(f"truth_q has shape {self.truth_q.shape}, expected ({n}, 4)")
        if self.host_usec is not None:
            self.host_usec = np.asarray(self.host_usec, dtype=np.int64)
            if self.host_usec.shape != (n,):
                raise RecordingError(f"host_usec has shape {self.host_usec.shape}, expected ({n},)")
        if self.mag_unit not in MAG_UNITS:
            raise RecordingError(f"mag_unit {self.mag_unit!r} is not one of {', '.join(MAG_UNITS)}")

    def __len__(self) -> int:
        return int(self.time_usec.size)

    @property
    def t_s(self) -> np.ndarray:
        """Device time in seconds since boot, float64."""
        return self.time_usec * 1e-6

    @property
    def rate_hz(self) -> float:
        """Sample rate from the median sample period (NaN with fewer than two samples)."""
        if len(self) < 2:
            return float("nan")
        return 1e6 / float(np.median(np.diff(self.time_usec)))

    @property
    def duration_s(self) -> float:
        return float(self.time_usec[-1] - self.time_usec[0]) * 1e-6 if len(self) else 0.0

    def fresh(self, bits: int) -> np.ndarray:
        """Samples where every field in ``bits`` (e.g. MAG_FIELDS) was updated."""
        return (self.fields_updated & bits) == bits

    @property
    def has_truth(self) -> bool:
        return self.truth_q is not None and bool(np.isfinite(self.truth_q).all(axis=1).any())

    def __getitem__(self, index) -> "Recording":
        """A sub-recording (slice, boolean mask or index array) sharing the metadata."""
        if isinstance(index, (int, np.integer)):
            raise TypeError("index a Recording with a slice or mask, not a single integer")

        def take(a):
            return None if a is None else a[index]

        return replace(self, time_usec=self.time_usec[index], gyro=self.gyro[index],
                       accel=self.accel[index], mag=self.mag[index],
                       temperature=self.temperature[index],
                       fields_updated=self.fields_updated[index], truth_q=take(self.truth_q),
                       host_usec=take(self.host_usec), meta=dict(self.meta))

    # --- files ------------------------------------------------------------------------------

    @classmethod
    def from_tlog(cls, path, *, warn: bool = True, float32: bool = False) -> "Recording":
        """Load a tlog written by this toolkit or by any MAVLink tool; float32: the samples' floats
        kept as the wire's float32 (exact, half the memory: for long logs, by programs whose
        arithmetic widens them where it needs to), else float64. The file is read a window at a
        time (``read_index``, ``TlogIndex.payloads``), never all in memory at once.

        Corrupt records are skipped and a truncated last record ignored, with a TlogWarning naming
        the file and byte offsets (``meta["load"]`` keeps the details); device time going back is
        warned about too, unless the manifest beside the tlog explains it (``_device_time_back``).
        Raises TlogError for a file that is not a tlog, RecordingError for one without HIGHRES_IMU
        samples.
        """
        index = read_index(path, warn=warn)
        is_imu = index.msgid == HIGHRES_IMU
        if not is_imu.any():
            seen = ", ".join(f"{mavlink.mavlink_map[i].msgname if i in mavlink.mavlink_map else i}"
                             for i in np.unique(index.msgid)[:12])
            raise RecordingError(f"{index.path}: no HIGHRES_IMU samples in {len(index)} records "
                                 f"(messages: {seen})")
        source_key = index.sysid.astype(np.int32) * 256 + index.compid
        keys, counts = np.unique(source_key[is_imu], return_counts=True)
        main = keys[np.argmax(counts)]
        rows = np.flatnonzero(is_imu & (source_key == main))
        records = index.offset[rows]
        host_usec = index.host_usec.view(np.int64)[rows]  # (a damaged stamp past 2^63: the same bits)
        meta = {
            "source": os.path.abspath(index.path),
            "system": int(main // 256), "component": int(main % 256),
            "load": {
                "records": len(index), "bytes": int(index.data.size),
                "corrupt": [list(r) for r in index.corrupt], "corrupt_bytes": index.corrupt_bytes,
                "truncated": None if index.truncated is None else list(index.truncated),
                "unknown_records": int((~index.known).sum()),
                "other_imu_sources": {f"{k // 256}/{k % 256}": int(c)
                                      for k, c in zip(keys, counts) if k != main},
            },
        }
        meta.update(_metadata(index, int(main // 256), int(main % 256)))
        truth_samples = _truth_samples(index)
        data, path = index.data, index.path
        del index, is_imu, source_key, rows  # every record's arrays, gone before the samples are gathered
        samples = _samples(data, records, np.float32 if float32 else np.float64)
        time_usec, meta["load"]["time_wraps_undone"] = unwrap_micros32(samples.pop("time_usec"))
        if warn:
            for line in _device_time_back(path, records, host_usec, time_usec):
                warnings.warn(TlogWarning(line), stacklevel=2)
        return cls(time_usec=time_usec, **samples, truth_q=_truth(truth_samples, time_usec), host_usec=host_usec,
                   mag_unit="gauss", meta=meta)

    def to_tlog(self, path, *, system: int = codec.BOARD_SYSTEM,
                component: int = codec.BOARD_COMPONENT, start_host_usec: int | None = None,
                append: bool = False, chunk: int = 200_000) -> int:
        """Write the recording as a self-describing tlog: HEARTBEAT, AUTOPILOT_VERSION (when the
        metadata has a device uid), every PARAM_VALUE, then HIGHRES_IMU per sample, each followed
        by ATT_POS_MOCAP where truth exists. Host stamps are ``host_usec`` when present, else
        start_host_usec (default now) plus device time. path is replaced whole, atomically and never
        through a link (``files.replacing``), or appended to (append); or it is a binary file
        object. Returns the number of records written."""
        encoder = codec.Encoder(system, component)
        if self.host_usec is not None:
            host = self.host_usec
        else:
            start = host_now_usec() if start_host_usec is None else int(start_host_usec)
            device, _ = unwrap_micros32(self.time_usec)  # a host clock runs on through the wrap
            host = start + (device - (device[0] if len(self) else 0))
        first = int(host[0]) if len(self) else (start_host_usec or host_now_usec())
        with contextlib.ExitStack() as stack:  # a path is replaced whole (never through a link), or appended to
            target = path if append or hasattr(path, "write") else stack.enter_context(files.replacing(path))
            out = stack.enter_context(TlogWriter(target, append=append, flush_interval_s=None, fsync_interval_s=None))
            for msg in _header_messages(self.meta):
                out.write(encoder.encode(msg), first)
            seq = encoder.seq
            for lo in range(0, len(self), chunk):
                hi = min(lo + chunk, len(self))
                payloads, msgids, order_host = self._payload_rows(lo, hi, host)
                seqs = (seq + np.arange(msgids.size)) & 0xFF
                seq = int(seqs[-1] + 1) & 0xFF
                out.write_records(codec.pack_records(payloads, msgids, seqs, system, component,
                                                     order_host).tobytes(), msgids.size)
            return out.records

    def _payload_rows(self, lo: int, hi: int, host: np.ndarray):
        """Wire payload rows for samples lo:hi: IMU rows, each followed by its truth row if any."""
        imu_dtype = codec.wire_dtype(HIGHRES_IMU)
        imu = np.zeros(hi - lo, imu_dtype)
        imu["time_usec"] = self.time_usec[lo:hi]
        for i, axis in enumerate("xyz"):
            imu[axis + "acc"] = self.accel[lo:hi, i]
            imu[axis + "gyro"] = self.gyro[lo:hi, i]
            imu[axis + "mag"] = self.mag[lo:hi, i] * MAG_UNITS[self.mag_unit]
        imu["temperature"] = self.temperature[lo:hi]
        imu["fields_updated"] = self.fields_updated[lo:hi]
        imu_rows = imu.view(np.uint8).reshape(hi - lo, -1)
        if self.truth_q is None:
            return imu_rows, np.full(hi - lo, HIGHRES_IMU, np.uint32), host[lo:hi]
        has = np.isfinite(self.truth_q[lo:hi]).all(axis=1)
        mocap = np.zeros(int(has.sum()), codec.wire_dtype(ATT_POS_MOCAP))
        mocap["time_usec"] = self.time_usec[lo:hi][has]
        mocap["q"] = self.truth_q[lo:hi][has]
        width = mocap.dtype.itemsize
        rows = np.zeros((hi - lo + mocap.size, width), np.uint8)
        # position of each IMU row once the truth rows are interleaved after their samples
        imu_at = np.arange(hi - lo) + np.concatenate(([0], np.cumsum(has)[:-1]))
        rows[imu_at, :imu_rows.shape[1]] = imu_rows
        rows[imu_at[has] + 1] = mocap.view(np.uint8).reshape(mocap.size, width)
        msgids = np.full(rows.shape[0], ATT_POS_MOCAP, np.uint32)
        msgids[imu_at] = HIGHRES_IMU
        stamps = np.empty(rows.shape[0], np.int64)
        stamps[imu_at] = host[lo:hi]
        stamps[imu_at[has] + 1] = host[lo:hi][has]
        return rows, msgids, stamps


def _samples(data: np.ndarray, records: np.ndarray, floats) -> dict:
    """The HIGHRES_IMU records at byte offsets records of a tlog's bytes data as Recording's arrays
    (time_usec as sent, in int64: the same bits; floats of dtype floats), each payload's fields
    read straight into them (``_kernels.gather_imu``), LOAD_CHUNK samples at a time, the file's
    pages let go behind."""
    n = records.size
    out = {"time_usec": np.empty(n, np.int64), **{name: np.empty((n, 3), floats) for name in VECTORS},
           "temperature": np.empty(n, floats), "fields_updated": np.empty(n, np.uint16)}
    vectors = tuple(out[name] for name in VECTORS)
    for lo in range(0, n, LOAD_CHUNK):
        hi = min(lo + LOAD_CHUNK, n)
        frames = records[lo:hi] + STAMP
        _kernels.gather_imu(data, frames, IMU_FIELD_AT, out["time_usec"][lo:hi], tuple(v[lo:hi] for v in vectors),
                            out["temperature"][lo:hi], out["fields_updated"][lo:hi])
        release(data, int(frames.min()), int(frames.max()) + _kernels.MAX_FRAME)
    return out


def _imu_field_at() -> np.ndarray:
    """The payload byte offsets ``gather_imu`` reads HIGHRES_IMU's fields at, from the codec's
    wire layout: time_usec, each vector's x (its y and z the floats after it), temperature,
    fields_updated."""
    fields = codec.wire_dtype(HIGHRES_IMU).fields
    for name, axes in VECTORS.items():  # (what gather_imu takes for granted)
        assert [fields[a][1] for a in axes] == [fields[axes[0]][1] + 4 * k for k in range(3)], name
        assert all(fields[a][0] == np.float32 for a in axes), name
    names = ("time_usec", *(axes[0] for axes in VECTORS.values()), "temperature", "fields_updated")
    return np.array([fields[name][1] for name in names], np.int64)


IMU_FIELD_AT = _imu_field_at()


def _device_time_back(path: str, records: np.ndarray, host_usec: np.ndarray, time_usec: np.ndarray) -> list[str]:
    """The load warning (none, or one line) naming where the device time of the samples (in the
    records at byte offsets records of the tlog at path, stamped host_usec) goes back: the board
    restarted, or logs were joined end to end. Not where the host time goes back too
    (read_index says so), nor when the manifest beside the tlog counts as many reboots of the
    board (razor-log goes on through a reboot, and counts it)."""
    back = np.empty(max(time_usec.size - 1, 0), np.int64)  # (untouched: no memory)
    back = back[:_kernels.device_steps_back(time_usec, host_usec, DEVICE_BACK_TOLERANCE_US, STAMP_BACK_TOLERANCE_US,
                                            back)].copy()
    if back.size == 0 or back.size <= _reboots_recorded(path):
        return []
    return [f"{path}: device time goes back {back.size} time(s), by up to "
            f"{-(time_usec[back + 1] - time_usec[back]).min() * 1e-6:.3g} s (a board reboot, or logs joined end to end?), at byte offset "
            f"{offsets_text(records[back + 1])}"]


def _reboots_recorded(tlog_path) -> int:
    """The reboots of the board that the manifest beside the tlog counts (razor-log's
    ``device_reboots``); 0 without a readable one."""
    try:
        reboots = read_manifest(manifest_path(tlog_path)).get("device_reboots")
    except ManifestError:
        return 0
    return reboots if isinstance(reboots, int) else 0


def _truth_samples(index) -> tuple[np.ndarray, np.ndarray] | None:
    """The ATT_POS_MOCAP samples: device times (unwrapped, in order) and quaternions; None without."""
    rows = np.flatnonzero(index.msgid == ATT_POS_MOCAP)
    if rows.size == 0:
        return None
    p = index.payloads(rows, ATT_POS_MOCAP)
    t_truth, _ = unwrap_micros32(p["time_usec"])
    q = p["q"].astype(np.float64)
    order = np.argsort(t_truth, kind="stable")
    return t_truth[order], q[order]


def _truth(truth_samples, time_usec: np.ndarray) -> np.ndarray | None:
    """The truth's quaternions (``_truth_samples``) aligned to the IMU samples by device time
    (exact or within half a sample period); NaN where no truth sample matches."""
    if truth_samples is None:
        return None
    t_truth, q = truth_samples
    out = np.full((time_usec.size, 4), np.nan)
    if time_usec.size == 0:
        return out
    tol = 0.5 * float(np.median(np.diff(time_usec))) if time_usec.size > 1 else 0.0
    j = np.clip(np.searchsorted(t_truth, time_usec), 0, t_truth.size - 1)
    j_prev = np.clip(j - 1, 0, t_truth.size - 1)
    closer = np.abs(t_truth[j_prev] - time_usec) < np.abs(t_truth[j] - time_usec)
    j = np.where(closer, j_prev, j)
    match = np.abs(t_truth[j] - time_usec) <= tol
    out[match] = q[j[match]]
    return out


def _metadata(index, system: int, component: int) -> dict:
    """Device identity, parameters and status texts from the (few) metadata messages."""
    src = (index.sysid == system) & (index.compid == component)
    meta: dict = {"device": {}, "params": {}, "params_seen": {}, "statustext": []}
    mav = mavlink.MAVLink(None)

    def decode(row):
        return mav.decode(bytearray(index.frame(row)))

    for msgid in (mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION):
        rows = np.flatnonzero(src & (index.msgid == msgid))
        if rows.size:
            msg = decode(rows[0])
            meta["device"][msg.get_type().lower()] = {
                k: (v.hex() if isinstance(v, (bytes, bytearray)) else
                    list(v) if isinstance(v, (list, tuple)) else v)
                for k, v in msg.to_dict().items() if k != "mavpackettype"}
    for row in np.flatnonzero(src & (index.msgid == mavlink.MAVLINK_MSG_ID_PARAM_VALUE)):
        msg = decode(row)
        name = params_table.decode_param_id(msg.param_id)
        meta["params"][name] = float(msg.param_value)  # the last value: the one in force at the end
        seen = meta["params_seen"].setdefault(name, [])  # every value it had (a range changed mid-run)
        if float(msg.param_value) not in seen:
            seen.append(float(msg.param_value))
    for row in np.flatnonzero(src & (index.msgid == mavlink.MAVLINK_MSG_ID_STATUSTEXT)):
        msg = decode(row)
        meta["statustext"].append({"host_usec": int(index.host_usec[row]),
                                   "severity": int(msg.severity), "text": msg.text})
    return meta


def _header_messages(meta: dict) -> list:
    """The messages that make a tlog self-describing, from a recording's metadata."""
    hb = meta.get("device", {}).get("heartbeat", {})
    msgs = [mavlink.MAVLink_heartbeat_message(
        hb.get("type", mavlink.MAV_TYPE_GENERIC), hb.get("autopilot", mavlink.MAV_AUTOPILOT_GENERIC),
        hb.get("base_mode", 0), hb.get("custom_mode", 0),
        hb.get("system_status", mavlink.MAV_STATE_ACTIVE), 3)]
    av = meta.get("device", {}).get("autopilot_version")
    if av:
        msgs.append(mavlink.MAVLink_autopilot_version_message(
            av.get("capabilities", 0), av.get("flight_sw_version", 0),
            av.get("middleware_sw_version", 0), av.get("os_sw_version", 0),
            av.get("board_version", 0), bytes(av.get("flight_custom_version", [0] * 8)),
            bytes(av.get("middleware_custom_version", [0] * 8)),
            bytes(av.get("os_custom_version", [0] * 8)), av.get("vendor_id", 0),
            av.get("product_id", 0), av.get("uid", 0), bytes(av.get("uid2", [0] * 18))))
    for name, value in meta.get("params", {}).items():
        if name in params_table.BY_NAME:
            msgs.append(params_table.param_value_message(name, value))
    return msgs
