"""MAVLink telemetry logs (tlog): each record is an 8-byte big-endian uint64 of host Unix time in
microseconds followed by one raw MAVLink frame. This is the format of MAVProxy, Mission Planner and
QGroundControl, and pymavlink's ``mavutil.mavlink_connection("x.tlog")`` reads it.

There is one reader: ``read_index`` walks the whole file (mapped, a window at a time) with a
compiled kernel and returns a ``TlogIndex`` (record offsets, host stamps and header fields as
arrays). The bulk loader of ``Recording`` and the message iterator ``TlogIndex.messages`` are both
built on it.
"""

from __future__ import annotations

import mmap
import os
import stat
import threading
import time
import warnings
from dataclasses import dataclass
from typing import Iterator

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from protocol import _kernels, files
from protocol.codec import CRC_EXTRA, PAYLOAD_LENGTHS
from protocol.errors import TlogError, TlogWarning

STAMP = _kernels.TLOG_STAMP
MAX_PLAUSIBLE_USEC = 4_102_444_800 * 10**6  # 2100-01-01: a later host stamp is damage
STAMP_BACK_TOLERANCE_US = 1_000_000  # a host clock stepped back (NTP) by less is not remarkable


def host_now_usec() -> int:
    return time.time_ns() // 1000


def stamp(host_usec: int) -> bytes:
    """The 8-byte big-endian record prefix."""
    return int(host_usec).to_bytes(STAMP, "big")


class TlogWriter:
    """Appends tlog records. The caller chooses the durability policy:

    ``flush_interval_s``: hand buffered records to the OS at least this often (None: only on
    ``flush``/``close``); ``fsync_interval_s``: force them to the disk this often (None: never
    automatically). Checked on every write against a monotonic clock. OSError (disk full, file size
    limit) propagates to the caller; records written before it stay readable. ``target`` is a path,
    opened never through a link (``protocol.files``: appended to, or created new where append is
    False), or a binary file object to write to (``files.replacing``'s).
    """

    def __init__(self, target, *, append: bool = True, flush_interval_s: float | None = 1.0,
                 fsync_interval_s: float | None = 5.0, clock=time.monotonic):
        self._owned = not hasattr(target, "write")
        if not self._owned:
            self.path, self._file = getattr(target, "name", None), target
        else:
            self.path = os.fspath(target)
            self._file = files.open_append(self.path) if append else files.create(self.path)
        self._flush_interval = flush_interval_s
        self._fsync_interval = fsync_interval_s
        self._clock = clock
        now = clock()
        self._last_flush = now
        self._last_fsync = now
        self.records = 0
        self.bytes = 0

    def write(self, frame: bytes, host_usec: int | None = None) -> None:
        """One record: the frame stamped with host_usec (now when None)."""
        record = stamp(host_now_usec() if host_usec is None else host_usec) + bytes(frame)
        self.write_records(record, 1)

    def write_records(self, records: bytes, count: int) -> None:
        """Pre-built records (as ``codec.pack_records(..., host_usec=...)`` makes them)."""
        self._file.write(records)
        self.records += count
        self.bytes += len(records)
        self._apply_policy()

    def _apply_policy(self) -> None:
        now = self._clock()
        if self._fsync_interval is not None and now - self._last_fsync >= self._fsync_interval:
            self.sync()
        elif self._flush_interval is not None and now - self._last_flush >= self._flush_interval:
            self.flush()

    def flush(self) -> None:
        self._file.flush()
        self._last_flush = self._clock()

    def sync(self) -> None:
        self.flush()
        os.fsync(self._file.fileno())
        self._last_fsync = self._last_flush

    def close(self) -> None:
        """Synced and closed; a file object it was given is flushed, and left to its owner."""
        if self._file.closed:
            return
        if not self._owned:
            self.flush()
            return
        try:
            self.sync()
        finally:
            self._file.close()

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class TlogIndex:
    """Every record of a tlog, as arrays of length n (record order = file order).

    ``corrupt`` holds (byte offset, byte count) of each skipped region; ``truncated`` is the
    (offset, byte count) of an incomplete last record, or None.
    """

    path: str
    data: np.ndarray  # the file's bytes, uint8, read-only (a map of the file)
    offset: np.ndarray  # record start, int64
    frame_len: np.ndarray  # int32
    host_usec: np.ndarray  # uint64
    msgid: np.ndarray  # uint32
    sysid: np.ndarray  # uint8
    compid: np.ndarray  # uint8
    seq: np.ndarray  # uint8
    corrupt: tuple[tuple[int, int], ...]
    truncated: tuple[int, int] | None

    def __len__(self) -> int:
        return int(self.offset.size)

    @property
    def corrupt_bytes(self) -> int:
        return sum(n for _, n in self.corrupt)

    @property
    def known(self) -> np.ndarray:
        """Records whose message id the common dialect knows (their CRC was checked)."""
        ids = self.msgid
        ok = ids < CRC_EXTRA.size
        ok[ok] = CRC_EXTRA[ids[ok]] >= 0
        return ok

    def frame(self, i: int) -> bytes:
        start = int(self.offset[i]) + STAMP
        return self.data[start:start + int(self.frame_len[i])].tobytes()

    def payloads(self, rows: np.ndarray, msgid: int) -> np.ndarray:
        """Payloads of the records ``rows`` (all of message ``msgid``) as a structured array."""
        return payloads(self.data, self.offset[rows], msgid)

    def messages(self, msgids=None) -> Iterator[tuple[int, mavlink.MAVLink_message]]:
        """(host_usec, pymavlink message) for the known records, optionally of some ids only."""
        mav = mavlink.MAVLink(None)
        rows = np.flatnonzero(self.known if msgids is None
                              else np.isin(self.msgid, np.asarray(list(msgids), dtype=np.uint32)))
        for i in rows:
            yield int(self.host_usec[i]), mav.decode(bytearray(self.frame(i)))

    def problems(self) -> list[str]:
        """Human-readable lines naming the file and the byte offsets of what was skipped."""
        lines = []
        if self.corrupt:
            where = ", ".join(f"{o} (+{n})" for o, n in self.corrupt[:5])
            more = f" and {len(self.corrupt) - 5} more" if len(self.corrupt) > 5 else ""
            lines.append(f"{self.path}: skipped {len(self.corrupt)} corrupt region(s), "
                         f"{self.corrupt_bytes} bytes, at byte offset {where}{more}")
        if self.truncated:
            lines.append(f"{self.path}: last record truncated at byte offset {self.truncated[0]} "
                         f"({self.truncated[1]} bytes ignored)")
        damaged, back, by = self.stamp_anomalies()
        if damaged.size:
            lines.append(f"{self.path}: {damaged.size} host timestamp(s) no clock can give (a flipped bit?), "
                         f"at byte offset {offsets_text(self.offset[damaged])}; kept as they are")
        if back.size:
            lines.append(f"{self.path}: host time goes back {back.size} time(s), by up to "
                         f"{by.max() * 1e-6:.3g} s (logs joined end to end?), at byte offset "
                         f"{offsets_text(self.offset[back])}")
        return lines

    def stamp_anomalies(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Records whose host stamp is damage; records whose stamp is more than
        STAMP_BACK_TOLERANCE_US before the undamaged one before them, and by how much (us).

        Damage is a stamp no clock can give: beyond the year 2100 or negative as a signed number
        (a flipped high bit), or a spike: a stamp out of line (ahead or behind by more than the
        tolerance) with the records either side of it, which are in line with each other (a
        flipped lower bit)."""
        n = self.host_usec.size
        damaged, back, by = np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, np.int64)  # (untouched: no memory)
        nd, nb = _kernels.stamp_anomalies(self.host_usec, np.uint64(MAX_PLAUSIBLE_USEC), STAMP_BACK_TOLERANCE_US,
                                          damaged, back, by)
        return np.sort(damaged[:nd]), back[:nb].copy(), by[:nb].copy()


def payloads(data: np.ndarray, records: np.ndarray, msgid: int) -> np.ndarray:
    """Payloads of the records at byte offsets records of a tlog's bytes data (all of message
    msgid) as a structured array; the file's pages they were read from are released."""
    from protocol.codec import wire_dtype

    dtype = wire_dtype(msgid)
    frames = records + STAMP
    raw = _kernels.gather_payloads(data, frames, dtype.itemsize)
    if frames.size:
        release(data, int(frames.min()), int(frames.max()) + _kernels.MAX_FRAME)
    return raw.view(dtype).reshape(-1)


def offsets_text(offsets: np.ndarray, shown: int = 5) -> str:
    """The first few byte offsets, as the load warnings list them."""
    more = f" and {offsets.size - shown} more" if offsets.size > shown else ""
    return ", ".join(str(int(o)) for o in offsets[:shown]) + more


SCAN_WINDOW = 1 << 24  # bytes of a mapped tlog walked between releases of its pages (16 MiB)


def _map_bytes(path) -> tuple[str, np.ndarray]:
    """The file's bytes, read-only and memory-mapped: pages are read as the scan reaches them and
    let go behind it (``release``), so a long log is never all in memory. What is not a regular
    file (a pipe) is read whole."""
    path = os.fspath(path)
    if os.path.isdir(path):
        raise TlogError(f"{path}: is a folder, not a tlog file")
    try:
        with open(path, "rb") as f:
            info = os.fstat(f.fileno())
            if not stat.S_ISREG(info.st_mode):
                return path, np.frombuffer(f.read(), dtype=np.uint8)
            if info.st_size == 0:
                return path, np.zeros(0, dtype=np.uint8)
            data = np.frombuffer(mmap.mmap(f.fileno(), info.st_size, access=mmap.ACCESS_READ), dtype=np.uint8)
    except OSError as exc:
        raise TlogError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return path, data


def release(data: np.ndarray, start: int, stop: int) -> None:
    """Let the pages of a mapped file's bytes data[start:stop] go (they are read again if needed):
    what a long log's walk has passed stops counting in the process's memory. Nothing for bytes
    that are not a map."""
    mapped = getattr(data.base, "obj", None)  # np.frombuffer's memoryview of the map
    if not isinstance(mapped, mmap.mmap):
        return
    lo = start // mmap.PAGESIZE * mmap.PAGESIZE
    hi = min(-(-stop // mmap.PAGESIZE) * mmap.PAGESIZE, data.size)
    if hi > lo:
        mapped.madvise(mmap.MADV_DONTNEED, lo, hi - lo)


SPLIT_BYTES = 1 << 26  # a tlog at least this long is walked in two halves at once (64 MiB)
SPLIT_CHAIN = 8  # records in a row that check where the second half's walk starts
SPLIT_SEARCH = 1 << 20  # bytes after the middle searched for them


def _walk(data, state, stop, arrays) -> None:
    """scan_tlog from state[T_POS] on to stop, a window (SCAN_WINDOW) at a time, each window's
    pages released behind it."""
    for window_stop in range(int(state[_kernels.T_POS]) + SCAN_WINDOW, stop + SCAN_WINDOW, SCAN_WINDOW):
        start = int(state[_kernels.T_POS])
        _kernels.scan_tlog(data, min(window_stop, stop), state, *arrays, CRC_EXTRA, PAYLOAD_LENGTHS,
                           _kernels.CRC_TABLE)
        release(data, start, int(state[_kernels.T_POS]))


def _move_down(a: np.ndarray, src: int, dst: int, n: int) -> None:
    """a[dst:dst + n] = a[src:src + n] for dst < src, in pieces that do not overlap (no copy of it all)."""
    piece = src - dst
    for k in range(0, n, piece):
        m = min(piece, n - k)
        a[dst + k:dst + k + m] = a[src + k:src + k + m]


def _walk_halves(data, state, arrays) -> None:
    """The walk of the whole file, as ``_walk`` makes it, on two cores for a long file: the second
    half from a record boundary after the middle (``record_chain_at``) beside the first half up to
    it, its records then moved down after the first half's. The first half's walk must arrive at
    that boundary, outside a corrupt region; if it does not, it goes on alone over the second half
    (its results thrown away): either way, the records and regions of one walk (scan_tlog is
    compiled without the GIL, so the threads run at once)."""
    n = data.size
    middle = -1
    if n >= SPLIT_BYTES:
        middle = _kernels.record_chain_at(data, n // 2, n // 2 + SPLIT_SEARCH, SPLIT_CHAIN, CRC_EXTRA,
                                          PAYLOAD_LENGTHS, _kernels.CRC_TABLE)
    if middle < 0:
        _walk(data, state, n, arrays)
        return
    slot = middle // 16 + 1  # more records (and corrupt regions) than this cannot lie before the middle
    second = _kernels.scan_state()
    second[_kernels.T_POS], second[_kernels.T_RECORDS], second[_kernels.T_BAD] = middle, slot, slot
    helper = threading.Thread(target=_walk, args=(data, second, n, arrays), name="tlog-second-half")
    helper.start()
    try:
        _walk(data, state, middle, arrays)
    finally:
        helper.join()
    if state[_kernels.T_POS] != middle or state[_kernels.T_IN_BAD]:
        _walk(data, state, n, arrays)  # no boundary there after all: on alone, over the second half's slots
        return
    records, bad = int(second[_kernels.T_RECORDS]) - slot, int(second[_kernels.T_BAD]) - slot
    for a in arrays[:-1]:
        _move_down(a, slot, int(state[_kernels.T_RECORDS]), records)
    _move_down(arrays[-1], slot, int(state[_kernels.T_BAD]), bad)
    state[_kernels.T_RECORDS] += records
    state[_kernels.T_BAD] += bad
    state[_kernels.T_POS] = second[_kernels.T_POS]
    state[_kernels.T_IN_BAD], state[_kernels.T_BAD_FROM] = second[_kernels.T_IN_BAD], second[_kernels.T_BAD_FROM]
    state[_kernels.T_TRUNCATED] = second[_kernels.T_TRUNCATED]


def read_index(path, *, warn: bool = True) -> TlogIndex:
    """Index every record of a tlog. Raises TlogError for an empty or unreadable file and for one
    with no MAVLink record in it; warns (TlogWarning) about skipped regions, keeping the rest.
    The file is mapped and walked a window (SCAN_WINDOW) at a time, the pages behind released;
    a long one in two halves at once (``_walk_halves``)."""
    path, data = _map_bytes(path)
    if data.size == 0:
        raise TlogError(f"{path}: empty file, not a tlog")
    cap = data.size // 16 + 1  # the shortest record: a stamp and a MAVLink 1 frame without payload
    offsets, lengths = np.empty(cap, np.int64), np.empty(cap, np.int32)
    stamps, msgids = np.empty(cap, np.uint64), np.empty(cap, np.uint32)
    header, bad = np.empty((cap, 3), np.uint8), np.empty((cap, 2), np.int64)  # sysid, compid, seq
    state = _kernels.scan_state()
    _walk_halves(data, state, (offsets, lengths, stamps, msgids, header, bad))
    nrec, nbad, truncated = (int(state[k]) for k in (_kernels.T_RECORDS, _kernels.T_BAD, _kernels.T_TRUNCATED))
    if nrec == 0:
        head = data[:16].tobytes()
        raise TlogError(f"{path}: not a tlog: no MAVLink record found in {data.size} bytes "
                        f"(starts with {head!r})")
    for a in (offsets, lengths, stamps, msgids, header):  # in place: the unused capacity is handed back
        a.resize((nrec,) + a.shape[1:], refcheck=False)
    index = TlogIndex(
        path=path, data=data, offset=offsets, frame_len=lengths, host_usec=stamps, msgid=msgids,
        sysid=header[:, 0], compid=header[:, 1], seq=header[:, 2],
        corrupt=tuple((int(o), int(n)) for o, n in bad[:nbad]),
        truncated=None if truncated < 0 else (truncated, int(data.size - truncated)),
    )
    if warn:
        for line in index.problems():
            warnings.warn(TlogWarning(line), stacklevel=2)
    return index


def trim_truncated_tail(path) -> int:
    """Cut an incomplete last record (left by a crash mid-write) so appending can continue cleanly.
    Returns the number of bytes removed. Corrupt regions inside the file are left as they are."""
    path = os.fspath(path)
    if not os.path.exists(path) or os.path.getsize(path) == 0:
        return 0
    index = read_index(path, warn=False)
    if index.truncated is None:
        return 0
    with files.open_update(path) as f:
        f.truncate(index.truncated[0])
        os.fsync(f.fileno())
    return index.truncated[1]
