"""The accounting under the second round of hostile use (issue 30): gap host times when the samples
of one read share its host time (D5), a rate changed mid-recording (N4), a stream someone else
stopped and a reboot known only from the HEARTBEAT's count (N3)."""

import math

import numpy as np

from host.acquire.accounting import Accounting, LinkMarks


def reads(acc, times, per_read, host0=1_000_000_000, seq_lost=None):
    """The samples at device times `times` as a link delivers them: `per_read` to a read, each
    read stamped with the host time of its last sample's arrival."""
    times = np.asarray(times, dtype=np.int64)
    seq_lost = np.zeros(times.size, np.int64) if seq_lost is None else np.asarray(seq_lost, np.int64)
    for k in range(0, times.size, per_read):
        block = slice(k, k + per_read)
        host = host0 + int(times[block][-1]) + 3_000  # 3 ms of latency
        acc.add_samples(times[block], np.full(times[block].size, host), seq_lost[block],
                        np.zeros(times[block].size, np.int64))


def test_a_gap_inside_one_read_has_a_host_start_before_its_end():
    """Four samples to a read, a sample lost here and there: a gap whose two ends came in one read
    (both had its host time) starts before that read by its device time on the host's clock; a
    gap across two reads keeps the tlog's stamps of both."""
    acc = Accounting(period_usec=10_000)
    times = [k * 10_000 for k in range(400) if k not in (202, 335, 338)]
    seq = np.cumsum([0] + [1 if t in (203 * 10_000, 336 * 10_000, 339 * 10_000) else 0 for t in times[1:]])
    reads(acc, times, 4, seq_lost=seq)
    read_of = {t: 1_000_000_000 + times[min(k // 4 * 4 + 3, len(times) - 1)] + 3_000 for k, t in enumerate(times)}
    kinds = set()
    for g in acc.gaps:
        prev, t = round(g["start_device_s"] * 1e6), round(g["end_device_s"] * 1e6)
        assert g["end_host_usec"] == read_of[t]
        if read_of[prev] == read_of[t]:
            kinds.add("inside")
            assert abs(g["end_host_usec"] - g["start_host_usec"] - (t - prev)) <= 50
        else:
            kinds.add("across")
            assert g["start_host_usec"] == read_of[prev]
    assert kinds == {"inside", "across"} and len(acc.gaps) == 3


def test_a_gap_before_the_clock_fit_spans_its_device_time():
    acc = Accounting(period_usec=10_000)
    reads(acc, [0, 30_000, 40_000, 50_000], 4)  # one read: no fit yet
    (g,) = acc.gaps
    assert g["end_host_usec"] - g["start_host_usec"] == 30_000


def test_a_rate_change_counts_each_segment_by_its_own_period():
    """100 Hz for 3 s, then 50 Hz (the board's IMU_ODR_HZ changed): a 10 s recording is 300 + 350
    samples, none lost."""
    acc = Accounting(period_usec=10_000, duration_usec=10_000_000)
    reads(acc, [k * 10_000 for k in range(300)], 2)
    acc.set_rate(20_000)
    start = 299 * 10_000 + 20_000  # the chip's first sample at the new rate
    reads(acc, [start + k * 20_000 for k in range(360)], 2)
    assert acc.ended and acc.received == 300 + 350 and acc.lost_total == 0
    assert acc.length == 650 and acc.clock()["sample_rate_hz"] is not None
    assert math.isclose(acc.clock()["sample_rate_hz"], 50.0)


def test_a_stream_someone_stopped_loses_its_gap_as_stream_stopped_and_the_board_count_agrees():
    """The stream off for 2 s (its HEARTBEAT said STANDBY), then asked for again: the 199 samples
    of the stop are lost to the recording as stream_stopped; the board emitted 801, which settle
    finds with nothing to move."""
    acc = Accounting(period_usec=10_000, duration_usec=10_000_000)
    reads(acc, [k * 10_000 for k in range(300)], 3)
    acc.stream_off()
    reads(acc, [k * 10_000 for k in range(499, 1000)], 3)
    assert acc.lost["stream_stopped"] == 199 and acc.lost_total == 199 and acc.received == 801
    assert acc.gaps[-1]["cause"] == "stream_stopped"
    assert acc.settle(801, LinkMarks()) == 0 and acc.lost_total == 199  # not emitted: not in its count, still lost


def test_a_reboot_known_only_from_the_heartbeat_is_seen_at_the_first_sample_back_in_time():
    """The board restarted 3 s after boot (its clock back by less than 10 s) without a word: its
    HEARTBEAT's count went back, so the first sample back in time starts its new run (it was
    dropped as a duplicate, with every sample of its first 3 s)."""
    acc = Accounting(period_usec=10_000)
    for t in range(0, 3_000_000, 10_000):
        acc.add(t, 1_000_000 + t, LinkMarks())
    acc.board_restarted()
    assert acc.add(500_000, 5_000_000, LinkMarks()) and acc.add(510_000, 5_010_000, LinkMarks())
    assert acc.reboots == 1 and acc.duplicates == 0 and acc.gaps[-1]["cause"] == "device_reboot"


def test_samples_the_board_count_takes_back_leave_the_gap_list_too():
    """A gap of two periods in which the board emitted one sample fewer (the chip restarted in
    a new phase): settle takes one back from device_overflow, and from the gap that listed it, so
    that the gap list and samples_lost agree (the list held 2, the total 1)."""
    acc = Accounting(period_usec=10_000, duration_usec=1_000_000)
    reads(acc, [k * 10_000 for k in range(40)] + [k * 10_000 + 4_000 for k in range(42, 100)], 2)
    assert acc.lost["device_overflow"] == 2 and acc.gaps[-1]["samples"] == 2
    acc.settle(acc.received + 1, LinkMarks())
    assert acc.lost_total == 1 and sum(g["samples"] for g in acc.gaps) == 1
