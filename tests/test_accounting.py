"""Loss accounting, fed by hand: gaps in device time attributed to their causes, the 32-bit clock
unwrapped, duplicates dropped, the device's own count making the total exact, the recording ending
at its duration."""

import pytest

from host.acquire.accounting import MAX_GAP_RECORDS, Accounting, LinkMarks


def feed(acc, times, marks=None):
    marks = marks or {}
    return [acc.add(t, 1_000_000 + t, marks.get(i, LinkMarks())) for i, t in enumerate(times)]


def test_each_gap_gets_its_cause():
    acc = Accounting(period_usec=10_000)
    times = [0, 10_000, 50_000, 60_000, 100_000, 110_000, 200_000]
    marks = {2: LinkMarks(seq_lost=3, crc_errors=1),      # 3 lost frames, CRC seen: crc
             3: LinkMarks(seq_lost=3, crc_errors=1),
             4: LinkMarks(seq_lost=5, crc_errors=1),      # 3 missing, 2 by sequence: 2 seq + 1 overflow
             5: LinkMarks(seq_lost=5, crc_errors=1),
             6: LinkMarks(seq_lost=5, crc_errors=1, disconnects=1)}  # 8 missing while unplugged
    assert all(feed(acc, times, marks))
    assert acc.lost == {"crc": 3, "sequence_gap": 2, "device_overflow": 1, "device_sensor": 0,
                        "disconnected": 8, "not_written": 0}
    assert acc.received == 7 and acc.lost_total == 14
    assert (acc.last_usec - acc.first_usec) // 10_000 + 1 == acc.received + acc.lost_total


def test_every_gap_is_listed_from_the_last_sample_before_to_the_first_after():
    acc = Accounting(period_usec=10_000)
    times = [0, 10_000, 50_000, 60_000, 100_000, 110_000, 200_000]
    marks = {2: LinkMarks(seq_lost=3, crc_errors=1), 3: LinkMarks(seq_lost=3, crc_errors=1),
             4: LinkMarks(seq_lost=5, crc_errors=1), 5: LinkMarks(seq_lost=5, crc_errors=1),
             6: LinkMarks(seq_lost=5, crc_errors=1, disconnects=1)}
    feed(acc, times, marks)
    assert [(g["cause"], g["samples"], g["start_host_usec"], g["end_host_usec"]) for g in acc.gaps] == [
        ("crc", 3, 1_010_000, 1_050_000),  # even a gap of three samples
        ("device", 3, 1_060_000, 1_100_000),  # two by sequence (in samples_lost), one the board's
        ("disconnected", 8, 1_110_000, 1_200_000)]
    assert sum(g["samples"] for g in acc.gaps) == acc.lost_total


def test_gaps_beyond_the_list_are_counted():
    acc = Accounting(period_usec=10_000)
    feed(acc, [k * 20_000 for k in range(MAX_GAP_RECORDS + 6)])  # one sample lost every other
    assert len(acc.gaps) == MAX_GAP_RECORDS and acc.gaps_unlisted == 5  # the manifest carries them on


def test_duplicates_are_dropped_and_a_reboot_is_noticed():
    acc = Accounting(period_usec=10_000)
    assert feed(acc, [0, 10_000, 10_000, 5_000, 20_000]) == [True, True, False, False, True]
    assert acc.duplicates == 2
    acc.add(30_000_000, 0, LinkMarks())
    assert acc.add(10_000, 0, LinkMarks())  # back by 30 s: the board restarted
    assert acc.reboots == 1


def test_a_32_bit_clock_is_unwrapped():
    acc = Accounting(period_usec=10_000)
    start = 2**32 - 30_000
    feed(acc, [(start + k * 10_000) % 2**32 for k in range(6)])
    assert acc.time_wraps == 1 and acc.lost_total == 0 and acc.last_usec == start + 50_000


def test_settle_makes_the_total_exact_both_ways():
    acc = Accounting(period_usec=10_000)
    feed(acc, [0, 10_000, 20_000])
    assert acc.settle(5, LinkMarks(seq_lost=2, crc_errors=1)) == 2  # two lost after the last one
    assert acc.lost == {"crc": 2, "sequence_gap": 0, "device_overflow": 0, "device_sensor": 0,
                        "disconnected": 0, "not_written": 0}
    acc2 = Accounting(period_usec=10_000)
    feed(acc2, [0, 100_000], {1: LinkMarks(disconnects=1)})  # 9 'lost', but the stream was off
    acc2.settle(2, LinkMarks(disconnects=1))
    assert acc2.lost_total == 0


def test_state_round_trip_for_resume():
    acc = Accounting(period_usec=10_000)
    feed(acc, [0, 10_000, 40_000])
    again = Accounting.from_state(acc.state())
    assert again.state() == acc.state()
    assert again.add(50_000, 0, LinkMarks()) and again.received == 4


def test_clock_rate_from_host_and_device_times():
    acc = Accounting(period_usec=10_000)
    for k in range(2000):  # the device clock runs 50 ppm fast
        acc.add(int(k * 10_000 * (1 + 50e-6)), k * 10_000, LinkMarks())
    assert abs(acc.clock()["device_rate_ppm"] - 50) < 1


def test_the_boards_own_count_names_the_samples_its_sensor_skipped():
    acc = Accounting(period_usec=10_000)
    acc.board_status(65534)  # the board's count, 16 bits, from SYS_STATUS
    feed(acc, [0, 10_000, 60_000, 70_000, 120_000])  # two device-side gaps of 4 samples each
    assert acc.lost["device_overflow"] == 8
    acc.board_status(3)  # 5 more since: over its 16-bit wrap
    assert acc.lost["device_sensor"] == 5 and acc.lost["device_overflow"] == 3
    acc.board_status(4)  # one more skipped, whose gap the host has not seen yet
    assert acc.lost["device_sensor"] == 6 and acc.lost["device_overflow"] == 2
    again = Accounting.from_state(acc.state())
    again.board_status(4)
    assert again.lost == acc.lost and acc.lost_total == 8


def test_a_recording_ends_at_its_duration_and_what_comes_after_is_neither_recorded_nor_lost():
    acc = Accounting(period_usec=10_000, duration_usec=50_000)  # device time below first + 50 ms
    assert acc.length == 5
    assert feed(acc, [0, 10_000, 20_000, 50_000, 60_000, 60_000, 80_000]) == [True] * 3 + [False] * 4
    # 30 and 40 ms lost before the end; 50, 60 (twice: counted once), 70 (unseen) and 80 ms past it
    assert acc.received == 3 and acc.lost["device_overflow"] == 2 and acc.lost_total == 2
    assert acc.after_end == 4 and acc.ended and acc.logged_s == pytest.approx(0.03)
    assert acc.gaps[-1]["samples"] == 2 and acc.gaps[-1]["end_device_s"] == pytest.approx(0.05)
    assert acc.settle(10, LinkMarks()) == 1  # 90 ms emitted too: past the end, not lost
    assert acc.lost_total == 2 and acc.after_end == 5
    stopped = Accounting.from_state(acc.state(), duration_usec=50_000)
    assert stopped.settle(9, LinkMarks()) == -1  # one period past the end had no sample after all
    assert stopped.lost_total == 2 and stopped.after_end == 4  # the recording's own losses stand
    again = Accounting.from_state(acc.state(), duration_usec=50_000)
    assert again.ended and not again.add(100_000, 0, LinkMarks()) and again.lost_total == 2


def test_a_recording_ends_with_its_last_sample():
    acc = Accounting(period_usec=10_000, duration_usec=25_000)  # 0, 10 and 20 ms
    feed(acc, [0, 10_000])
    assert not acc.ended
    feed(acc, [20_000])
    assert acc.ended and acc.received == 3 and acc.after_end == 0
    assert acc.settle(3 + 4, LinkMarks(seq_lost=4)) == 4 and acc.after_end == 4 and acc.lost_total == 0


def test_a_reboot_does_not_stretch_the_recording():
    """The count of a recording's samples carries on across a reboot of the board: its new clock
    starts near 0, far below where the recording started."""
    acc = Accounting(period_usec=10_000, duration_usec=100_000)  # ten samples
    first = 20_000_000  # the board had been up for 20 s
    ok = feed(acc, [first + k * 10_000 for k in range(5)] + [k * 10_000 for k in range(10)])
    assert acc.reboots == 1 and ok == [True] * 10 + [False] * 5
    assert acc.received == 10 and acc.lost_total == 0 and acc.after_end == 5
    assert acc.ended and acc.logged_s == pytest.approx(0.1)
