"""MAVLink 2 codec on pymavlink's generated common dialect.

Two halves, as in pyubx2: pure encoding (a message becomes bytes, carrying the link's own sequence
number; no port is touched) and a streaming decoder that is fed byte chunks of any size and yields
messages, counting CRC errors, discarded bytes and sequence gaps.

Why not pymavlink's own parser: ``MAVLink.parse_buffer`` trusts the length byte of a frame before it
has checked the CRC, and on a CRC failure it throws the whole claimed frame away. A corrupted length
byte therefore swallows up to 280 bytes of good frames behind it (``benchmarks/decoder_robustness.py``
measures it). This decoder rescans from the byte after a bad frame's start, so no frame that arrived
intact is lost. Its scan is a compiled kernel (``protocol._kernels.scan_stream``) that hands bulk
consumers the frames of a chunk as arrays; the per-message unpacking is still pymavlink's
``MAVLink.decode``, for the messages a consumer asks for.

The array half (bulk packing and unpacking of whole recordings) is in ``protocol._kernels`` and is
exposed here as ``pack_records`` and ``wire_dtype``.
"""

from __future__ import annotations

import functools
import inspect
import re
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from protocol import _kernels

BOARD_SYSTEM = 1
BOARD_COMPONENT = mavlink.MAV_COMP_ID_IMU
HOST_SYSTEM = 255
HOST_COMPONENT = mavlink.MAV_COMP_ID_MISSIONPLANNER

MAGIC_V2 = _kernels.MAGIC_V2
MAGIC_V1 = _kernels.MAGIC_V1
_MAGICS = (MAGIC_V1, MAGIC_V2)


def _crc_extra_table() -> np.ndarray:
    """CRC_EXTRA by message id; -1 where the common dialect does not know the id."""
    table = np.full(max(mavlink.mavlink_map) + 1, -1, dtype=np.int16)
    for msgid, cls in mavlink.mavlink_map.items():
        table[msgid] = cls.crc_extra
    return table


CRC_EXTRA = _crc_extra_table()


def _payload_lengths() -> np.ndarray:
    """Per message id: (the longest MAVLink 2 payload, the MAVLink 1 payload length); -1 where the
    dialect does not know the id. MAVLink 1 frames carry exactly the fields before the extensions
    (those pymavlink's constructors give defaults); MAVLink 2 payloads may be truncated but never
    empty, and never longer than every field together."""
    table = np.full((CRC_EXTRA.size, 2), -1, dtype=np.int16)
    for msgid, cls in mavlink.mavlink_map.items():
        dtype = wire_dtype(msgid)
        params = inspect.signature(cls.__init__).parameters
        extensions = {name for name, p in params.items() if p.default is not inspect.Parameter.empty}
        table[msgid] = (dtype.itemsize, sum(dtype.fields[name][0].itemsize for name in dtype.names
                                            if name not in extensions))
    return table


class Encoder:
    """Turns messages into MAVLink 2 frames for one link endpoint (system, component).

    The sequence number advances once per encoded message, as pymavlink's ``MAVLink.send`` does;
    ``msg.pack()`` alone would not advance it.
    """

    def __init__(self, system: int, component: int):
        self.mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)

    @property
    def seq(self) -> int:
        """The sequence number the next frame will carry."""
        return self.mav.seq

    def encode(self, msg: mavlink.MAVLink_message) -> bytes:
        frame = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return frame


@dataclass
class DecoderStats:
    """Counters of a StreamDecoder. Every input byte ends up in exactly one of ``frame_bytes``,
    ``discarded_bytes`` or the decoder's pending buffer. ``crc_errors`` and ``unknown_frames``
    count candidate frames (one per claimed span, not per rescanned byte)."""

    bytes_in: int = 0
    messages: int = 0
    frame_bytes: int = 0
    crc_errors: int = 0
    discarded_bytes: int = 0
    length_errors: int = 0  # of crc_errors: a length their message cannot have (no CRC check)
    unknown_frames: int = 0
    seq_gaps: int = 0
    seq_lost: int = 0
    seq_duplicates: int = 0
    unknown_ids: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return dict(self.__dict__, unknown_ids=dict(self.unknown_ids))


class Frames:
    """The intact frames one feed of a StreamDecoder found, in arrival order: a view for bulk
    consumers (the logger writes sample frames as they came and reads their fields as arrays),
    with each frame's pymavlink message on demand.

    ``data`` holds the bytes; frame k is ``data[starts[k]:starts[k] + lengths[k]]``, of message
    ``msgids[k]``; ``counters[k]`` are the decoder's counters (``COUNTERS`` order) as of that frame.
    """

    COUNTERS = _kernels.COUNTERS

    def __init__(self, data: np.ndarray, starts, lengths, msgids, counters, mav):
        self.data = data
        self.starts = starts
        self.lengths = lengths
        self.msgids = msgids
        self.counters = counters
        self._mav = mav

    def __len__(self) -> int:
        return self.starts.size

    def frame(self, k: int) -> bytearray:
        s = int(self.starts[k])
        return bytearray(self.data[s:s + int(self.lengths[k])])

    def message(self, k: int) -> mavlink.MAVLink_message:
        """Frame k as pymavlink's message (its CRC already checked)."""
        return self._mav.decode(self.frame(k))

    def counter(self, k: int, name: str) -> int:
        return int(self.counters[k, _COUNTER_SLOT[name]])

    def rows(self, index: np.ndarray, msgid: int) -> np.ndarray:
        """The payloads of frames ``index`` (all of message msgid) as its wire rows."""
        return frame_rows(self.data, self.starts[index], msgid)

    def records(self, index: np.ndarray, host_usec: int) -> np.ndarray:
        """Frames ``index`` as tlog records stamped host_usec (uint8)."""
        return _kernels.stamped_records(self.data, self.starts[index], self.lengths[index], host_usec)


_COUNTER_SLOT = {name: k for k, name in enumerate(_kernels.COUNTERS)}
_NO_BYTES = np.zeros(0, dtype=np.uint8)
BUFFER_START = 16384  # bytes; the decoder's buffer grows to the longest run of undecided bytes


class StreamDecoder:
    """Feed byte chunks of any size; get back the MAVLink messages that arrived intact.

    A candidate frame starts at a magic byte and is taken only when its message id is known, its
    payload length is one the message can have, and its CRC (with the message's CRC_EXTRA)
    checks. A frame that fails drops only its first byte and the scan goes on after it, so a
    corrupt length never swallows the intact frames behind it. A frame that checks but is not
    followed by the header of a possible frame (magic, flags, a known id, a length it can have)
    wins only if no intact frame starts inside it and runs past it (a truncated frame completed by
    a chance CRC match; MAVLink 2's trimmed payloads make a short frame legal, so its length alone
    cannot tell). The last frame of a chunk is held back while that is undecided (a frame header
    inside it runs past it, or its last byte may be the next frame's first), until more bytes, or
    a pause (``idle``), decide.

    Frames of message ids the dialect does not know cannot be CRC-checked: they are counted (by
    id) and their bytes discarded (rescanned).
    Sequence numbers are tracked per (system, component); gaps and duplicates are counted.

    The scan is one compiled kernel (``protocol._kernels.scan_stream``); the per-message unpacking
    is pymavlink's ``MAVLink.decode``, run only for the messages asked for.
    """

    def __init__(self) -> None:
        self._buf = np.zeros(BUFFER_START, dtype=np.uint8)  # bytes held: self._buf[:self._held]
        self._held = 0
        self._mav = mavlink.MAVLink(None)
        self._state = np.zeros(_kernels.N_STATE, dtype=np.int64)
        self._counters = np.zeros(len(_kernels.COUNTERS), dtype=np.int64)
        self._last_seq = np.full(256 * 256, -1, dtype=np.int64)
        self.stats = DecoderStats()
        self._scan(final=False, settle=False)  # the scanner compiled (or loaded) now, not at the first byte

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return self._held - int(self._state[_kernels.S_POS])

    def feed(self, data: bytes) -> list[mavlink.MAVLink_message]:
        return list(self.feed_iter(data))

    def feed_iter(self, data: bytes) -> Iterator[mavlink.MAVLink_message]:
        """Like feed, but yields each message as it is decoded, so that ``stats`` read by the
        consumer are the counters as of that message (a gap is seen at the frame after it)."""
        return self._messages(self.feed_frames(data))

    def feed_frames(self, data: bytes) -> Frames:
        """The intact frames that data completes, as a Frames view (no message objects made);
        ``stats`` are then the counters after them all."""
        self.stats.bytes_in += len(data)
        held = self._held + len(data)
        if held > self._buf.size:
            grown = np.zeros(max(held, 2 * self._buf.size), dtype=np.uint8)
            grown[:self._held] = self._buf[:self._held]
            self._buf = grown
        self._buf[self._held:held] = np.frombuffer(data, dtype=np.uint8)
        self._held = held
        return self._scan(final=False, settle=False)

    def finish(self) -> list[mavlink.MAVLink_message]:
        """End of stream: resolve what is pending (an incomplete frame becomes discarded bytes)."""
        return list(self._messages(self._scan(final=True, settle=True)))

    def idle(self) -> list[mavlink.MAVLink_message]:
        """The sender paused (a read timed out): a whole frame held back to see what follows it
        is a frame; an incomplete one still waits for its bytes."""
        return list(self._messages(self.idle_frames()))

    def idle_frames(self) -> Frames:
        return self._scan(final=False, settle=True)

    def _scan(self, final: bool, settle: bool) -> Frames:
        buf = self._buf
        starts, lengths, msgids, snaps, unknown = _kernels.scan_stream(
            buf, self._held, final, settle, self._state, self._counters, self._last_seq,
            CRC_EXTRA, PAYLOAD_LENGTHS, _kernels.CRC_TABLE)
        pos = int(self._state[_kernels.S_POS])
        data = buf[:pos].copy() if starts.size else _NO_BYTES
        if pos:  # what was decided goes; what is held moves to the front
            rest = self._held - pos
            buf[:rest] = buf[pos:self._held].copy()
            self._held = rest
            self._state[_kernels.S_BASE] += pos
            self._state[_kernels.S_POS] = 0
        for msgid in unknown.tolist():
            self.stats.unknown_ids[msgid] = self.stats.unknown_ids.get(msgid, 0) + 1
        self._set_stats(self._counters.tolist())
        return Frames(data, starts, lengths, msgids, snaps, self._mav)

    def _set_stats(self, counters) -> None:
        self.stats.__dict__.update(zip(_kernels.COUNTERS, counters))

    def _messages(self, frames: Frames) -> Iterator[mavlink.MAVLink_message]:
        final = self._counters.tolist()
        decode = self._mav.decode
        data = frames.data.tobytes()
        try:
            for s, n, counters in zip(frames.starts.tolist(), frames.lengths.tolist(), frames.counters.tolist()):
                self._set_stats(counters)
                yield decode(bytearray(data[s:s + n]))
        finally:
            self._set_stats(final)


def decode_all(data: bytes) -> list[mavlink.MAVLink_message]:
    """Every message in a byte string that is whole (a capture, a file's frames)."""
    decoder = StreamDecoder()
    return decoder.feed(data) + decoder.finish()


def iter_stream(stream, chunk_size: int = 4096) -> Iterator[mavlink.MAVLink_message]:
    """Messages from anything with ``read(n)`` until it returns b"" (end of stream)."""
    decoder = StreamDecoder()
    while True:
        data = stream.read(chunk_size)
        if not data:
            break
        yield from decoder.feed(data)
    yield from decoder.finish()


# --- the array half --------------------------------------------------------------------------

_FORMAT_ITEM = re.compile(r"(\d*)([a-zA-Z])")
_NUMPY_CODE = {"Q": "<u8", "q": "<i8", "I": "<u4", "i": "<i4", "H": "<u2", "h": "<i2",
               "B": "u1", "b": "i1", "f": "<f4", "d": "<f8", "c": "S1", "s": "S"}


@functools.lru_cache(maxsize=None)
def wire_dtype(msgid: int) -> np.dtype:
    """numpy structured dtype of a message's payload in wire order (fields sorted by size).

    Built from pymavlink's own struct format, so the byte layout cannot drift from the codec;
    made once per message id (the logger asks for it at every read).
    """
    cls = mavlink.mavlink_map[msgid]
    fmt = cls.unpacker.format
    fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    names = list(cls.ordered_fieldnames)
    fields = []
    for count, code in _FORMAT_ITEM.findall(fmt.lstrip("<")):
        name = names[len(fields)]
        if code == "s":
            fields.append((name, f"S{count or 1}"))
        elif count and int(count) > 1:
            fields.append((name, _NUMPY_CODE[code], (int(count),)))
        else:
            fields.append((name, _NUMPY_CODE[code]))
    dtype = np.dtype(fields)
    assert dtype.itemsize == cls.unpacker.size, (msgid, dtype, cls.unpacker.size)
    return dtype


def pack_records(payloads: np.ndarray, msgids: np.ndarray, seq: np.ndarray, system: int,
                 component: int, host_usec: np.ndarray | None = None, *, ends: bool = False):
    """Many messages at once as MAVLink 2 frames, or as tlog records when host_usec is given.

    payloads: (n, W) uint8 wire-order payload rows (zero padded); msgids (n,); seq (n,) uint8.
    Byte-identical to pymavlink's ``pack`` for each row (tested). Returns the uint8 buffer, and with
    ``ends=True`` also the end offset of each record.
    """
    msgids = np.asarray(msgids, dtype=np.uint32)
    crc_extra = CRC_EXTRA[msgids].astype(np.uint8)
    stamps = np.zeros(0, np.uint64) if host_usec is None else np.asarray(host_usec, np.uint64)
    buf, record_ends = _kernels.pack_frames(
        np.ascontiguousarray(payloads, dtype=np.uint8), msgids, crc_extra,
        np.asarray(seq, dtype=np.uint8), system, component, stamps, host_usec is not None,
        _kernels.CRC_TABLE)
    return (buf, record_ends) if ends else buf


def frame_rows(data: np.ndarray, starts: np.ndarray, msgid: int) -> np.ndarray:
    """The payloads of intact frames of one message that start at byte offsets ``starts`` of data
    (uint8), as a structured array of its wire rows (MAVLink 2's truncated zeros restored)."""
    dtype = wire_dtype(msgid)
    rows = _kernels.gather_payloads(np.asarray(data, np.uint8), np.asarray(starts, np.int64), dtype.itemsize)
    return rows.view(dtype).reshape(-1)


PAYLOAD_LENGTHS = _payload_lengths()
