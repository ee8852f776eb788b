"""The stream decoder's rules in plain Python, one frame at a time: the oracle that
protocol._kernels.scan_stream (the decoder the toolkit runs) is tested against. Kept to the
letter of the rules in StreamDecoder's docstring; never imported outside the tests."""

from __future__ import annotations

from typing import Iterator

from pymavlink.dialects.v20 import common as mavlink

from protocol.codec import MAGIC_V1, MAGIC_V2, PAYLOAD_LENGTHS, DecoderStats

_MAGICS = (MAGIC_V1, MAGIC_V2)
_LENGTHS = {msgid: (int(PAYLOAD_LENGTHS[msgid, 0]), int(PAYLOAD_LENGTHS[msgid, 1])) for msgid in mavlink.mavlink_map}


class ReferenceDecoder:
    """Feed byte chunks of any size; get back the MAVLink messages that arrived intact.

    Frames of message ids the dialect does not know cannot be CRC-checked: they are counted (by
    id) and their bytes discarded.
    Sequence numbers are tracked per (system, component); gaps and duplicates are counted.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._pos = 0
        self._mav = mavlink.MAVLink(None)
        self._last_seq: dict[tuple[int, int], int] = {}
        self._bad_until = 0  # absolute stream offset up to which a failed frame claimed bytes
        self._unknown_until = 0  # the same for a frame of an unknown message id
        self._base = 0  # absolute stream offset of self._buf[0]
        self.stats = DecoderStats()

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf) - self._pos

    def feed(self, data: bytes) -> list[mavlink.MAVLink_message]:
        return list(self.feed_iter(data))

    def feed_iter(self, data: bytes) -> Iterator[mavlink.MAVLink_message]:
        """Like feed, but yields each message as it is decoded, so that ``stats`` read by the
        consumer are the counters as of that message (a gap is seen at the frame after it)."""
        self.stats.bytes_in += len(data)
        self._buf += data
        return self._parse(final=False)

    def finish(self) -> list[mavlink.MAVLink_message]:
        """End of stream: resolve what is pending (an incomplete frame becomes discarded bytes)."""
        return list(self._parse(final=True))

    def idle(self) -> list[mavlink.MAVLink_message]:
        """The sender paused (a read timed out): a whole frame held back to see what follows it
        is a frame; an incomplete one still waits for its bytes."""
        return list(self._parse(final=False, idle=True))

    def _reject(self, start: int, claimed: int) -> None:
        """The candidate frame at start failed; drop its first byte and rescan after it."""
        absolute = self._base + start
        if absolute >= self._bad_until:
            self.stats.crc_errors += 1
        self._bad_until = max(self._bad_until, absolute + claimed)
        self.stats.discarded_bytes += 1
        self._pos = start + 1

    def _unknown(self, start: int, claimed: int, msgid: int, well_formed: bool) -> None:
        """A frame of an unknown id: counted when another frame follows it; rescanned after its
        first byte either way."""
        absolute = self._base + start
        if well_formed and absolute >= self._unknown_until:
            self.stats.unknown_frames += 1
            self.stats.unknown_ids[msgid] = self.stats.unknown_ids.get(msgid, 0) + 1
            self._unknown_until = absolute + claimed
        self.stats.discarded_bytes += 1
        self._pos = start + 1

    def _parse(self, final: bool, idle: bool = False) -> Iterator[mavlink.MAVLink_message]:
        buf = self._buf
        stats = self.stats
        n = len(buf)
        try:
            yield from self._frames(buf, n, final, stats, final or idle)
        finally:
            if self._pos:
                del buf[: self._pos]
                self._base += self._pos
                self._pos = 0

    def _frames(self, buf, n, final, stats, settle):
        """settle: nothing more is coming for now (the end, or a pause); a frame held back only
        to see what follows it is taken."""
        while self._pos < n:
            pos = self._pos
            if buf[pos] in _MAGICS:
                i = pos
            else:
                i2 = buf.find(b"\xfd", pos)
                i1 = buf.find(b"\xfe", pos, i2 if i2 >= 0 else n)
                i = i1 if i1 >= 0 else i2
                if i < 0:
                    stats.discarded_bytes += n - pos
                    self._pos = n
                    break
                stats.discarded_bytes += i - pos
                self._pos = i
            avail = n - i
            if buf[i] == MAGIC_V2:
                if avail < 10:
                    if final:
                        self._reject(i, avail)
                        continue
                    break
                incompat = buf[i + 2]
                length = buf[i + 1] + 12 + (13 if incompat & 1 else 0)
                msgid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
                if incompat & 0xFE:
                    self._reject(i, length)
                    continue
            else:
                if avail < 6:
                    if final:
                        self._reject(i, avail)
                        continue
                    break
                length = buf[i + 1] + 8
                msgid = buf[i + 5]
            limits = _LENGTHS.get(msgid)
            if limits is not None and ((buf[i + 1] != limits[1]) if buf[i] == MAGIC_V1
                                       else not 0 < buf[i + 1] <= limits[0]):  # _possible_length
                # a length the message cannot have: not a frame, whatever its CRC would say (a
                # chance match would swallow the intact frames behind it): rescan at once
                stats.length_errors += 1
                self._reject(i, length)  # a damaged frame, as one whose CRC fails
                continue
            if avail < length:
                if final:
                    self._reject(i, length)
                    continue
                break
            if msgid not in mavlink.mavlink_map:
                # no CRC_EXTRA to check it by: count it, but rescan its bytes, so that a corrupt
                # header that happens to name an unknown id cannot swallow the frames behind it
                if avail == length and not settle:
                    break  # one more byte tells whether another frame follows it
                self._unknown(i, length, msgid, avail == length or buf[i + length] in _MAGICS)
                continue
            try:
                msg = self._mav.decode(buf[i:i + length])
            except Exception:  # pymavlink raises MAVError, and struct/str errors on odd payloads
                self._reject(i, length)
                continue
            end = i + length
            if end == n and not settle and buf[end - 1] in _MAGICS:
                break  # its last byte may be the next frame's first: one more byte tells
            followed = self._followed(buf, end, n, settle)
            if not followed:
                # no frame header right behind it (or not yet): a truncated frame that the next
                # frame's bytes completed by a chance CRC match would swallow that frame; it wins
                # only if none starts inside it and runs past it
                # (a frame whose header has not all arrived is waited for only when what
                # follows is known not to be a frame header)
                inside = self._frame_inside(buf, i, end, n, settle, wait_headers=followed is False)
                if inside is None:
                    break  # that frame is not all here yet
                if inside:
                    if followed is None:
                        break  # what follows it decides, and it is not all here yet
                    self._reject(i, length)
                    continue
            self._pos = end
            stats.messages += 1
            stats.frame_bytes += length
            self._track(msg._header)
            yield msg

    def _followed(self, buf, end: int, n: int, settle: bool) -> bool | None:
        """Does the header of a possible frame (a known id, a length it can have) start at end?
        None: its bytes have not all arrived (and more are coming)."""
        if end == n or buf[end] not in _MAGICS:
            return None if end == n and not settle else False
        if end + (10 if buf[end] == MAGIC_V2 else 6) > n:
            return False if settle else None
        if buf[end] == MAGIC_V2:
            if buf[end + 2] & 0xFE:
                return False
            msgid = buf[end + 7] | (buf[end + 8] << 8) | (buf[end + 9] << 16)
        else:
            msgid = buf[end + 5]
        limits = _LENGTHS.get(msgid)
        return limits is not None and _possible_length(buf[end], buf[end + 1], limits)

    def _frame_inside(self, buf, i: int, end: int, n: int, settle: bool, wait_headers: bool) -> bool | None:
        """Does an intact frame start inside buf[i + 1:end] and end beyond end? None: one may,
        but its bytes have not all arrived (and more are coming; for its header's bytes, only
        when wait_headers)."""
        j = i
        while True:
            j2 = buf.find(b"\xfd", j + 1, end)
            j1 = buf.find(b"\xfe", j + 1, j2 if j2 >= 0 else end)
            j = j1 if j1 >= 0 else j2
            if j < 0:
                return False
            if buf[j] == MAGIC_V2:
                if j + 10 > n:
                    return None if wait_headers and not settle else False
                if buf[j + 2] & 0xFE:
                    continue
                length = buf[j + 1] + 12 + (13 if buf[j + 2] & 1 else 0)
                msgid = buf[j + 7] | (buf[j + 8] << 8) | (buf[j + 9] << 16)
            else:
                if j + 6 > n:
                    return None if wait_headers and not settle else False
                length = buf[j + 1] + 8
                msgid = buf[j + 5]
            limits = _LENGTHS.get(msgid)
            if limits is None or j + length <= end or not _possible_length(buf[j], buf[j + 1], limits):
                continue
            if j + length > n:
                if settle:
                    continue
                return None
            try:
                self._mav.decode(buf[j:j + length])
            except Exception:
                continue
            return True

    def _track(self, header) -> None:
        key = (header.srcSystem, header.srcComponent)
        last = self._last_seq.get(key)
        self._last_seq[key] = header.seq
        if last is None:
            return
        step = (header.seq - last) & 0xFF
        if step == 0:
            self.stats.seq_duplicates += 1
        elif step != 1:
            self.stats.seq_gaps += 1
            self.stats.seq_lost += step - 1


def _possible_length(magic: int, length: int, limits: tuple[int, int]) -> bool:
    """MAVLink 1 payloads have the message's one length; MAVLink 2 ones are 1 to its longest."""
    return length == limits[1] if magic == MAGIC_V1 else 0 < length <= limits[0]
