"""Issue 30, N7: a truncated MAVLink 2 frame whose CRC the next frame's bytes happen to complete,
and whose end falls on a magic byte inside that frame. The rule that decides between the two
overlapping frames (docs/protocol.md): a frame is confirmed by the header of a possible frame right
behind it; one that is not loses to an intact frame that starts inside it and runs past its end.
Both the compiled scanner and the reference decoder (tests/codec_reference.py) are held to it."""

import struct

import pytest
from pymavlink.dialects.v20 import common as mavlink
from pymavlink.generator.mavcrc import x25crc

from protocol import codec
from protocol.codec import Encoder, StreamDecoder
from tests.codec_reference import ReferenceDecoder

HEADER = 10


def sample(t: int, pressure_alt: float = 0.5) -> mavlink.MAVLink_highres_imu_message:
    return mavlink.MAVLink_highres_imu_message(t, *[0.5] * 11, pressure_alt, 0.5, 0x1FFF, 0)


def truncated_then_completed(field: int) -> bytes:
    """Samples 0 to 3, sample 1 cut short; sample 2's float field `field` (0: xacc ... 12:
    temperature) carries the cut frame's CRC in its two low bytes and a 0xFD in its third, where the
    cut frame's claimed length ends."""
    enc = Encoder(1, 200)
    frames = [enc.encode(sample(t)) for t in range(4)]
    length = len(frames[1])
    crc_at = HEADER + 8 + 4 * field  # in sample 2's frame: where the cut frame's CRC falls
    keep = length - 2 - crc_at  # the bytes of sample 1 that arrived
    cut = frames[1][:keep]
    enc.mav.seq = 2
    head = enc.encode(sample(2))[:crc_at]  # what the CRC covers does not depend on the field
    crc = x25crc(cut[1:] + head)
    crc.accumulate([mavlink.mavlink_map[105].crc_extra])
    value = struct.unpack("<f", struct.pack("<H", crc.crc) + b"\xfd\x3f")[0]
    enc.mav.seq = 2
    fields = [0.5] * 13
    fields[field] = value
    frames[2] = enc.encode(mavlink.MAVLink_highres_imu_message(2, *fields, 0x1FFF, 0))
    assert frames[2][:crc_at] == head and frames[2][crc_at + 2] == 0xFD
    stream = frames[0] + cut + frames[2] + frames[3]
    start = len(frames[0])
    assert codec.decode_all(stream[start:start + length])  # alone, the cut frame checks
    return stream


def decoded(dec, stream: bytes, step: int) -> list[tuple[int, int]]:
    out = []
    for k in range(0, len(stream), step):
        out += dec.feed(stream[k:k + step])
    out += dec.finish()
    return [(m.get_seq(), m.time_usec) for m in out]


@pytest.mark.parametrize("field", [3, 7, 10])
def test_a_truncated_frame_completed_by_the_next_frame_loses_to_it_at_every_read_size(field):
    stream = truncated_then_completed(field)
    for step in range(1, len(stream) + 1):
        ours, theirs = decoded(StreamDecoder(), stream, step), decoded(ReferenceDecoder(), stream, step)
        assert ours == theirs == [(0, 0), (2, 2), (3, 3)], step

