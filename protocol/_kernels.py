"""Compiled byte-level kernels behind the bulk tlog reader and the bulk frame packer.

These are the array halves of the codec: the per-message path is pymavlink's own generated code
(``protocol.codec``); these kernels walk or build whole files at once and are tested against it.
The CRC is CRC-16/MCRF4XX (MAVLink's "X.25"), seeded 0xFFFF, over the frame after the magic byte,
followed by the message's CRC_EXTRA byte (MAVLink 2 serialisation spec).
"""

import importlib.machinery
import importlib.util
import os
import sys

import numpy as np


def _blas_module_alone() -> None:
    """scipy.linalg.cython_blas (the extension module itself, from its file) registered under its
    name, scipy.linalg's package not run. numba's CPU target, loaded on the first compile or cache
    load, imports numba.np.arraymath, whose check that BLAS is there imports that module and with it
    all of scipy.linalg (a sixth of a second; no kernel here calls BLAS). numba's BLAS calls reach
    the module by its name, as before; ``import scipy.linalg`` still loads the package. Nothing
    where scipy or the file is not there (numba then looks as it always does)."""
    name = "scipy.linalg.cython_blas"
    scipy = importlib.util.find_spec("scipy")
    if name in sys.modules or scipy is None or not scipy.submodule_search_locations:
        return
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = os.path.join(scipy.submodule_search_locations[0], "linalg", "cython_blas" + suffix)
        if os.path.exists(path):
            spec = importlib.util.spec_from_file_location(name, path)
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
            sys.modules[name] = module
            return


_blas_module_alone()

from protocol.jit import njit  # noqa: E402 (after the BLAS module: numba and its CPU target are loaded later, on a first call)

MAGIC_V2 = 0xFD
MAGIC_V1 = 0xFE
HEADER_V2 = 10
HEADER_V1 = 6
SIGNATURE_LEN = 13
TLOG_STAMP = 8
MAX_FRAME = HEADER_V2 + 255 + 2 + SIGNATURE_LEN  # the longest MAVLink frame, bytes

# status codes of _frame_at
OK = 0
UNKNOWN = 1
BAD = 2
SHORT = 3


def _crc_table():
    """The byte table of the CRC (row 0) and the table of a byte followed by a zero byte (row 1):
    with both, two bytes a step (the table is linear, T[a ^ b] = T[a] ^ T[b], so the second
    byte's lookup and the first's carry split into T0[high] ^ T1[low])."""
    table = np.zeros((2, 256), dtype=np.uint16)
    for i in range(256):
        crc = i
        for _ in range(8):
            crc = (crc >> 1) ^ 0x8408 if crc & 1 else crc >> 1
        table[0, i] = crc
    table[1] = (table[0] >> 8) ^ table[0, table[0] & 0xFF]
    return table


CRC_TABLE = _crc_table()


@njit(cache=True, nogil=True)
def crc16(data, start, stop, extra, table):
    """CRC-16/MCRF4XX of data[start:stop] followed by the byte ``extra``, two bytes a step."""
    t0, t1 = table[0], table[1]
    crc = np.int64(0xFFFF)
    i = start
    while i + 1 < stop:
        x = crc ^ (np.int64(data[i]) | (np.int64(data[i + 1]) << 8))
        crc = np.int64(t1[x & 0xFF]) ^ np.int64(t0[x >> 8])
        i += 2
    if i < stop:
        crc = (crc >> 8) ^ np.int64(t0[(crc ^ data[i]) & 0xFF])
    crc = (crc >> 8) ^ np.int64(t0[(crc ^ extra) & 0xFF])
    return crc


@njit(cache=True, nogil=True, inline="always")
def _header_len(magic):
    """The header's length of the frame whose first byte is magic (MAVLink 2's, else 1's)."""
    return HEADER_V2 if magic == MAGIC_V2 else HEADER_V1


@njit(cache=True, nogil=True)
def _frame_at(data, f, crc_extra, payload_len, table):
    """Check the MAVLink frame that starts at byte f. Returns (status, frame length). A frame
    whose payload length its message cannot have (``payload_len``: the longest MAVLink 2 payload and
    the MAVLink 1 length, by id) is BAD before its CRC is looked at."""
    n = data.size
    if f >= n:
        return SHORT, 0
    magic = data[f]
    if magic == MAGIC_V2:
        if f + HEADER_V2 > n:
            return SHORT, 0
        plen = np.int64(data[f + 1])
        incompat = data[f + 2]
        if incompat & 0xFE:
            return BAD, 0
        length = HEADER_V2 + plen + 2
        if incompat & 1:
            length += SIGNATURE_LEN
        msgid = np.int64(data[f + 7]) | (np.int64(data[f + 8]) << 8) | (np.int64(data[f + 9]) << 16)
        header = HEADER_V2
    elif magic == MAGIC_V1:
        if f + HEADER_V1 > n:
            return SHORT, 0
        plen = np.int64(data[f + 1])
        length = HEADER_V1 + plen + 2
        msgid = np.int64(data[f + 5])
        header = HEADER_V1
    else:
        return BAD, 0
    if f + length > n:
        return SHORT, length
    if msgid >= crc_extra.size or crc_extra[msgid] < 0:
        return UNKNOWN, length
    if (plen != payload_len[msgid, 1]) if magic == MAGIC_V1 else (plen == 0 or plen > payload_len[msgid, 0]):
        return BAD, length
    end = f + header + plen
    crc = crc16(data, f + 1, end, crc_extra[msgid], table)
    if crc != (np.int64(data[end]) | (np.int64(data[end + 1]) << 8)):
        return BAD, length
    return OK, length


# slots of scan_tlog's state: where the scan goes on, records and corrupt regions found, and the
# corrupt region it is in (whether, from where) and the offset of a truncated tail (-1 none)
T_POS, T_RECORDS, T_BAD, T_IN_BAD, T_BAD_FROM, T_TRUNCATED = range(6)


def scan_state() -> np.ndarray:
    """A fresh state for scan_tlog (the scan at byte 0, nothing found)."""
    state = np.zeros(6, dtype=np.int64)
    state[T_TRUNCATED] = -1
    return state


@njit(cache=True, nogil=True)
def scan_tlog(data, stop, state, offsets, lengths, stamps, msgids, header, bad, crc_extra, payload_len, table):
    """Walk a tlog: 8-byte big-endian timestamp, then one MAVLink frame, repeated.

    A record is accepted when its frame has a valid CRC, or when its message id is unknown to the
    dialect (no CRC_EXTRA to check; other dialects' messages) and the file ends after it or the next
    record is well formed. Anything else starts a corrupt region, which is rescanned one byte at a
    time so that no intact record is lost.

    The walk goes from state[T_POS] on to the first record that starts at or after stop, and may be
    resumed there (a window at a time over a mapped file, the same records as in one walk; it
    looks past stop only as far as a record's frame and the next one's header). Per record it
    writes (offset, frame length, host stamp, msgid, sysid, compid, seq) into the arrays from
    slot state[T_RECORDS] on, and the corrupt regions as (offset, nbytes) rows of bad; at stop ==
    data.size it closes the corrupt region it is in. A truncated last record's offset ends in
    state[T_TRUNCATED] (-1: none).
    """
    n = data.size
    p, nrec, nbad = state[T_POS], state[T_RECORDS], state[T_BAD]
    in_bad, bad_from, truncated = state[T_IN_BAD] != 0, state[T_BAD_FROM], state[T_TRUNCATED]
    while p < stop:
        status, length = _frame_at(data, p + TLOG_STAMP, crc_extra, payload_len, table)
        if status == UNKNOWN:
            # no CRC to check: accept when the file ends here or a well-formed record follows
            nxt = p + TLOG_STAMP + length
            if nxt < n:
                after, _ = _frame_at(data, nxt + TLOG_STAMP, crc_extra, payload_len, table)
                if after == BAD:
                    status = BAD
        if status == OK or status == UNKNOWN:
            if in_bad:
                bad[nbad, 0] = bad_from
                bad[nbad, 1] = p - bad_from
                nbad += 1
                in_bad = False
                truncated = -1
            offsets[nrec] = p
            lengths[nrec] = length
            t = np.uint64(0)
            for k in range(TLOG_STAMP):
                t = (t << np.uint64(8)) | np.uint64(data[p + k])
            stamps[nrec] = t
            f = p + TLOG_STAMP
            if data[f] == MAGIC_V2:
                msgids[nrec] = np.uint32(data[f + 7]) | (np.uint32(data[f + 8]) << 8) | (np.uint32(data[f + 9]) << 16)
                header[nrec, 0] = data[f + 5]
                header[nrec, 1] = data[f + 6]
                header[nrec, 2] = data[f + 4]
            else:
                msgids[nrec] = data[f + 5]
                header[nrec, 0] = data[f + 3]
                header[nrec, 1] = data[f + 4]
                header[nrec, 2] = data[f + 2]
            nrec += 1
            p += TLOG_STAMP + length
            continue
        if not in_bad:
            # a record running past the end of the file is a truncated tail, unless an intact
            # record follows (then its length byte was corrupt): keep scanning to find out
            in_bad = True
            bad_from = p
            if status == SHORT:
                truncated = p
        p += 1
    if stop >= n and in_bad and truncated < 0:
        bad[nbad, 0] = bad_from
        bad[nbad, 1] = n - bad_from
        nbad += 1
        in_bad = False
    state[T_POS], state[T_RECORDS], state[T_BAD] = p, nrec, nbad
    state[T_IN_BAD], state[T_BAD_FROM], state[T_TRUNCATED] = 1 if in_bad else 0, bad_from, truncated


@njit(cache=True, nogil=True)
def gather_payloads(data, frame_offsets, width):
    """Zero-padded payloads (MAVLink 2 truncates trailing zeros) of the frames at frame_offsets."""
    n = frame_offsets.size
    out = np.zeros((n, width), dtype=np.uint8)
    for i in range(n):
        f = frame_offsets[i]
        plen = np.int64(data[f + 1])
        start = f + _header_len(data[f])
        m = min(plen, width)
        for k in range(m):
            out[i, k] = data[start + k]
    return out


@njit(cache=True, nogil=True, inline="always")
def _payload_u32(data, start, plen, at):
    """The little-endian 32 bits at byte at of a payload of plen bytes from data[start] (the bytes
    past plen: the zeros MAVLink 2 truncated)."""
    if at + 4 <= plen:
        return (np.uint32(data[start + at]) | (np.uint32(data[start + at + 1]) << np.uint32(8))
                | (np.uint32(data[start + at + 2]) << np.uint32(16)) | (np.uint32(data[start + at + 3]) << np.uint32(24)))
    v = np.uint32(0)
    for k in range(4):
        if at + k < plen:
            v |= np.uint32(data[start + at + k]) << np.uint32(8 * k)
    return v


@njit(cache=True, nogil=True)
def gather_imu(data, frame_offsets, at, time_usec, vectors, temperature, fields_updated):
    """The HIGHRES_IMU payloads of the frames at frame_offsets (MAVLink 2's truncated zeros
    restored) straight into a Recording's arrays: time_usec (n,) int64, the bits as sent;
    vectors, three (n, 3) arrays of floats (float32 or float64: the wire's float32 values), the
    payload's three float triples; temperature (n,) of floats; fields_updated (n,) uint16. at:
    the payload byte offsets of time_usec, of each triple's first float, of temperature and of
    fields_updated (``protocol.recording``: from the codec's wire layout). One pass over the
    file's bytes, no payload rows between."""
    bits = np.empty(1, dtype=np.uint32)
    value = bits.view(np.float32)  # a float32's bits, as the wire has them
    for i in range(frame_offsets.size):
        f = frame_offsets[i]
        plen = np.int64(data[f + 1])
        start = f + _header_len(data[f])
        low = np.uint64(_payload_u32(data, start, plen, at[0]))
        high = np.uint64(_payload_u32(data, start, plen, at[0] + 4))
        time_usec[i] = np.int64(low | (high << np.uint64(32)))
        for v in range(3):
            for k in range(3):
                bits[0] = _payload_u32(data, start, plen, at[1 + v] + 4 * k)
                vectors[v][i, k] = value[0]
        bits[0] = _payload_u32(data, start, plen, at[4])
        temperature[i] = value[0]
        # (a uint16: the payload read as ending after it, so the two bytes beyond come as zeros)
        fields_updated[i] = np.uint16(_payload_u32(data, start, min(plen, at[5] + 2), at[5]))


@njit(cache=True, nogil=True)
def pack_frames(payloads, msgid, crc_extra, seq, sysid, compid, host_usec, with_stamp, table):
    """Serialise rows of wire-order payloads as MAVLink 2 frames (tlog records if with_stamp).

    payloads (n, W) uint8; msgid (n,) and crc_extra (n,) per row; seq (n,) uint8; host_usec (n,)
    uint64 big-endian stamps written only when with_stamp. Trailing zero bytes of each payload are
    truncated, keeping at least one, exactly as pymavlink's MAVLink 2 packer does. Returns the
    bytes and the end offset of each record.
    """
    n, width = payloads.shape
    plens = np.empty(n, dtype=np.int64)
    total = 0
    for i in range(n):
        plen = width
        while plen > 1 and payloads[i, plen - 1] == 0:
            plen -= 1
        plens[i] = plen
        total += HEADER_V2 + plen + 2 + (TLOG_STAMP if with_stamp else 0)
    out = np.empty(total, dtype=np.uint8)
    ends = np.empty(n, dtype=np.int64)
    p = 0
    for i in range(n):
        if with_stamp:
            t = host_usec[i]
            for k in range(TLOG_STAMP):
                out[p + k] = (t >> np.uint64(8 * (TLOG_STAMP - 1 - k))) & np.uint64(0xFF)
            p += TLOG_STAMP
        plen = plens[i]
        mid = msgid[i]
        out[p] = MAGIC_V2
        out[p + 1] = plen
        out[p + 2] = 0
        out[p + 3] = 0
        out[p + 4] = seq[i]
        out[p + 5] = sysid
        out[p + 6] = compid
        out[p + 7] = mid & 0xFF
        out[p + 8] = (mid >> 8) & 0xFF
        out[p + 9] = (mid >> 16) & 0xFF
        for k in range(plen):
            out[p + HEADER_V2 + k] = payloads[i, k]
        end = p + HEADER_V2 + plen
        crc = crc16(out, p + 1, end, crc_extra[i], table)
        out[end] = crc & 0xFF
        out[end + 1] = crc >> 8
        p = end + 2
        ends[i] = p
    return out, ends


# --- the live stream's scanner (protocol.codec.StreamDecoder) ------------------------------------

# state slots of scan_stream: where to go on in the buffer, and absolute stream offsets up to which
# a rejected frame, and a frame of an unknown id, claimed bytes
S_POS = 0
S_BAD_UNTIL = 1
S_UNKNOWN_UNTIL = 2
S_BASE = 3
N_STATE = 4

# counter slots (DecoderStats' fields, in this order)
COUNTERS = ("messages", "frame_bytes", "crc_errors", "discarded_bytes", "length_errors",
            "unknown_frames", "seq_gaps", "seq_lost", "seq_duplicates")
C_MESSAGES, C_FRAME_BYTES, C_CRC, C_DISCARDED, C_LENGTH, C_UNKNOWN, C_GAPS, C_LOST, C_DUPS = range(9)


@njit(cache=True, nogil=True)
def _magic(b):
    return b == MAGIC_V2 or b == MAGIC_V1


@njit(cache=True, nogil=True)
def _next_magic(buf, start, stop):
    """The first MAVLink magic byte in buf[start:stop], or -1."""
    for j in range(start, stop):
        if buf[j] == MAGIC_V2 or buf[j] == MAGIC_V1:
            return j
    return -1


@njit(cache=True, nogil=True)
def _header(buf, i):
    """(claimed frame length, msgid, incompat flags) of the frame whose magic is at i; its header
    must be all there."""
    if buf[i] == MAGIC_V2:
        incompat = np.int64(buf[i + 2])
        length = np.int64(buf[i + 1]) + 12 + (13 if incompat & 1 else 0)
        msgid = np.int64(buf[i + 7]) | (np.int64(buf[i + 8]) << 8) | (np.int64(buf[i + 9]) << 16)
        return length, msgid, incompat
    return np.int64(buf[i + 1]) + 8, np.int64(buf[i + 5]), np.int64(0)


@njit(cache=True, nogil=True)
def _possible(buf, i, msgid, payload_len):
    """A payload length the message can have: MAVLink 1 exactly its one, MAVLink 2 1 to its
    longest (msgid known)."""
    plen = buf[i + 1]
    if buf[i] == MAGIC_V1:
        return plen == payload_len[msgid, 1]
    return 0 < plen <= payload_len[msgid, 0]


@njit(cache=True, nogil=True)
def _crc_ok(buf, i, length, msgid, crc_extra, table):
    """The frame at i (length bytes, its whole span present, msgid known) checks."""
    header = _header_len(buf[i])
    end = i + header + np.int64(buf[i + 1])
    crc = crc16(buf, i + 1, end, crc_extra[msgid], table)
    return crc == (np.int64(buf[end]) | (np.int64(buf[end + 1]) << 8))


@njit(cache=True, nogil=True)
def _known(msgid, crc_extra):
    return msgid < crc_extra.size and crc_extra[msgid] >= 0


@njit(cache=True, nogil=True)
def _followed(buf, end, n, settle, crc_extra, payload_len):
    """Does the header of a possible frame (a known id, a length it can have) start at end? 1 yes,
    0 no, -1 its bytes have not all arrived (and more are coming)."""
    if end == n or not _magic(buf[end]):
        return -1 if end == n and not settle else 0
    if end + _header_len(buf[end]) > n:
        return 0 if settle else -1
    _, msgid, incompat = _header(buf, end)
    if incompat & 0xFE or not _known(msgid, crc_extra):
        return 0
    return 1 if _possible(buf, end, msgid, payload_len) else 0


@njit(cache=True, nogil=True)
def _frame_inside(buf, i, end, n, settle, wait_headers, crc_extra, payload_len, table):
    """Does an intact frame start inside buf[i + 1:end] and end beyond end? 1 yes, 0 no, -1 one
    may, but its bytes have not all arrived (and more are coming; for its header's bytes, only
    when wait_headers)."""
    j = i
    while True:
        j = _next_magic(buf, j + 1, end)
        if j < 0:
            return 0
        if buf[j] == MAGIC_V2:
            if j + HEADER_V2 > n:
                return -1 if wait_headers and not settle else 0
            if buf[j + 2] & 0xFE:
                continue
        elif j + HEADER_V1 > n:
            return -1 if wait_headers and not settle else 0
        length, msgid, _ = _header(buf, j)
        if not _known(msgid, crc_extra) or j + length <= end or not _possible(buf, j, msgid, payload_len):
            continue
        if j + length > n:
            if settle:
                continue
            return -1
        if _crc_ok(buf, j, length, msgid, crc_extra, table):
            return 1


@njit(cache=True, nogil=True)
def _reject(state, counters, start, claimed):
    """The candidate frame at start failed: its first byte is dropped and the scan goes on after it."""
    absolute = state[S_BASE] + start
    if absolute >= state[S_BAD_UNTIL]:
        counters[C_CRC] += 1
    state[S_BAD_UNTIL] = max(state[S_BAD_UNTIL], absolute + claimed)
    counters[C_DISCARDED] += 1
    state[S_POS] = start + 1


@njit(cache=True, nogil=True)
def scan_stream(buf, n, final, settle, state, counters, last_seq, crc_extra, payload_len, table):
    """The intact MAVLink frames of buf[state[S_POS]:n], as protocol.codec.StreamDecoder defines
    them (its docstring says the rules; this is their one implementation).

    final: the stream has ended (an incomplete frame is discarded); settle: nothing more is coming
    for now (a frame held back only to see what follows it is taken). state and counters (slots
    above) and last_seq (the last sequence number by system * 256 + component, -1 none) are
    updated in place. Returns per frame found, in order: start, length, msgid, the counters after
    it (n_frames, len(COUNTERS)); and the ids of counted frames of unknown ids.
    """
    cap = max(n - state[S_POS], 0) // 8 + 1
    starts = np.empty(cap, dtype=np.int64)
    lengths = np.empty(cap, dtype=np.int64)
    msgids = np.empty(cap, dtype=np.int64)
    snaps = np.empty((cap, counters.size), dtype=np.int64)
    unknown = np.empty(cap, dtype=np.int64)
    nf = 0
    nu = 0
    while state[S_POS] < n:
        pos = state[S_POS]
        if _magic(buf[pos]):
            i = pos
        else:
            i = _next_magic(buf, pos, n)
            if i < 0:
                counters[C_DISCARDED] += n - pos
                state[S_POS] = n
                break
            counters[C_DISCARDED] += i - pos
            state[S_POS] = i
        avail = n - i
        if avail < _header_len(buf[i]):
            if final:
                _reject(state, counters, i, avail)
                continue
            break
        length, msgid, incompat = _header(buf, i)  # (MAVLink 1 has no incompat flags: 0)
        if incompat & 0xFE:
            _reject(state, counters, i, length)
            continue
        known = _known(msgid, crc_extra)
        if known and not _possible(buf, i, msgid, payload_len):
            # a length the message cannot have: not a frame, whatever its CRC would say (a chance
            # match would swallow the intact frames behind it): rescanned at once
            counters[C_LENGTH] += 1
            _reject(state, counters, i, length)
            continue
        if avail < length:
            if final:
                _reject(state, counters, i, length)
                continue
            break
        if not known:
            # no CRC_EXTRA to check it by: counted, but its bytes rescanned, so that a corrupt
            # header that happens to name an unknown id cannot swallow the frames behind it
            if avail == length and not settle:
                break  # one more byte tells whether another frame follows it
            absolute = state[S_BASE] + i
            if (avail == length or _magic(buf[i + length])) and absolute >= state[S_UNKNOWN_UNTIL]:
                counters[C_UNKNOWN] += 1
                unknown[nu] = msgid
                nu += 1
                state[S_UNKNOWN_UNTIL] = absolute + length
            counters[C_DISCARDED] += 1
            state[S_POS] = i + 1
            continue
        if not _crc_ok(buf, i, length, msgid, crc_extra, table):
            _reject(state, counters, i, length)
            continue
        end = i + length
        if end == n and not settle and _magic(buf[end - 1]):
            break  # its last byte may be the next frame's first: one more byte tells
        followed = _followed(buf, end, n, settle, crc_extra, payload_len)
        if followed <= 0:
            # no frame header right behind it (or not yet): a truncated frame that the next
            # frame's bytes completed by a chance CRC match would swallow that frame; it wins
            # only if none starts inside it and runs past it
            # (a frame whose header has not all arrived is waited for only when what follows is
            # known not to be a frame header)
            inside = _frame_inside(buf, i, end, n, settle, followed == 0, crc_extra, payload_len, table)
            if inside < 0:
                break  # that frame is not all here yet
            if inside:
                if followed < 0:
                    break  # what follows it decides, and it is not all here yet
                _reject(state, counters, i, length)
                continue
        state[S_POS] = end
        counters[C_MESSAGES] += 1
        counters[C_FRAME_BYTES] += length
        if buf[i] == MAGIC_V2:
            seq, key = np.int64(buf[i + 4]), np.int64(buf[i + 5]) * 256 + buf[i + 6]
        else:
            seq, key = np.int64(buf[i + 2]), np.int64(buf[i + 3]) * 256 + buf[i + 4]
        last = last_seq[key]
        last_seq[key] = seq
        if last >= 0:
            step = (seq - last) & 0xFF
            if step == 0:
                counters[C_DUPS] += 1
            elif step != 1:
                counters[C_GAPS] += 1
                counters[C_LOST] += step - 1
        starts[nf] = i
        lengths[nf] = length
        msgids[nf] = msgid
        snaps[nf, :] = counters
        nf += 1
    return (starts[:nf].copy(), lengths[:nf].copy(), msgids[:nf].copy(), snaps[:nf].copy(),
            unknown[:nu].copy())


@njit(cache=True, nogil=True)
def stamped_records(data, starts, lengths, host_usec):
    """tlog records of the frames data[starts[k]:starts[k] + lengths[k]], each stamped host_usec
    (8 bytes big-endian before the frame)."""
    total = 0
    for k in range(starts.size):
        total += TLOG_STAMP + lengths[k]
    out = np.empty(total, dtype=np.uint8)
    t = np.uint64(host_usec)
    p = 0
    for k in range(starts.size):
        for b in range(TLOG_STAMP):
            out[p + b] = (t >> np.uint64(8 * (TLOG_STAMP - 1 - b))) & np.uint64(0xFF)
        p += TLOG_STAMP
        s = starts[k]
        for b in range(lengths[k]):
            out[p + b] = data[s + b]
        p += lengths[k]
    return out


@njit(cache=True, nogil=True)
def stamp_anomalies(stamps, max_plausible, tolerance, damaged, back, by):
    """TlogIndex.stamp_anomalies in one pass (no copy of the stamps): into damaged, the records
    whose host stamp (uint64) is beyond max_plausible or a spike; into back and by, the records
    more than tolerance before the undamaged one before them and by how much. The arrays have a
    slot for every record; returns (damaged, back) counts, damaged not in order.

    Over the plausible stamps t: back_j = t[j+1] - t[j] < -tolerance; a spike is an inner stamp k
    with back_(k-1) or back_k while t[k+1] - t[k-1] >= -tolerance; a step back is reported at j + 1
    unless a spike is on either side. A stamp's verdict needs the next plausible one, so the walk
    keeps the last two (prev, cur) and settles cur's spike and the step into it when the next one
    comes."""
    nd = 0
    nb = 0
    seen = 0  # plausible stamps so far
    t_prev = np.int64(0)
    t_cur = np.int64(0)
    p_cur = 0
    back_prev = False  # the step into cur
    spike_prev = False  # whether prev is a spike
    for i in range(stamps.size):
        s = stamps[i]
        if s > max_plausible:
            damaged[nd] = i
            nd += 1
            continue
        t = np.int64(s)
        if seen >= 1:
            back_next = t - t_cur < -tolerance  # the step out of cur
            spike_cur = seen >= 2 and (back_prev or back_next) and t - t_prev >= -tolerance
            if spike_cur:
                damaged[nd] = p_cur
                nd += 1
            if seen >= 2 and back_prev and not spike_prev and not spike_cur:
                back[nb] = p_cur
                by[nb] = t_prev - t_cur
                nb += 1
            back_prev = back_next
            spike_prev = spike_cur
        t_prev = t_cur
        t_cur = t
        p_cur = i
        seen += 1
    if seen >= 2 and back_prev and not spike_prev:  # the last step (the last stamp is no spike)
        back[nb] = p_cur
        by[nb] = t_prev - t_cur
        nb += 1
    return nd, nb


@njit(cache=True, nogil=True)
def device_steps_back(time_usec, host_usec, device_tolerance, host_tolerance, out):
    """Into out, each j where the device time steps back more than device_tolerance from j to j + 1
    while the host time does not step back more than host_tolerance (int64s, wrapping as numpy's
    differences do); returns how many."""
    n = 0
    for j in range(time_usec.size - 1):
        if (time_usec[j + 1] - time_usec[j] < -device_tolerance
                and host_usec[j + 1] - host_usec[j] >= -host_tolerance):
            out[n] = j
            n += 1
    return n


@njit(cache=True, nogil=True)
def record_chain_at(data, start, limit, chain, crc_extra, payload_len, table):
    """The first byte offset p in [start, limit) where ``chain`` records in a row check (each a
    stamp and a frame of a known message with a valid CRC, each starting where the one before
    ends); -1 if there is none. A guess at a record boundary, for a walk to start from: only a walk
    from the file's start that arrives at p proves it one."""
    for p in range(start, min(limit, data.size)):
        q = p
        k = 0
        while k < chain:
            status, length = _frame_at(data, q + TLOG_STAMP, crc_extra, payload_len, table)
            if status != OK:
                break
            q += TLOG_STAMP + length
            k += 1
        if k == chain:
            return p
    return -1
