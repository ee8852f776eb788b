"""The watchdog, the reset cause and the faults that prove them, on the emulated board: a main loop
that hangs is reset by the SAMD21's watchdog (its period on its own RC clock) and says why, a
loop that only waits is never reset, the MPU-9250 that resets itself is found by the driver's
register check and configured again with its gap counted, a brown-out restarts everything, and
a host that connects after a reset learns its cause. The host build and the ARM image under
unicorn are checked alike where it matters."""

import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from firmware_emu.emulator import emulated_board
from firmware_emu.faults import parse_faults
from firmware_emu.sources import SimSource
from helpers import Bench
from protocol.resets import parse_reset_text

STREAM = (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 105, 0)


def texts(msgs):
    """The board's reset lines (not the other STATUSTEXTs it sends: the settings it booted on, ...)."""
    return [m.text for m in msgs if m.get_type() == "STATUSTEXT" and parse_reset_text(m.text) is not None]


def samples(msgs):
    return [m for m in msgs if m.get_type() == "HIGHRES_IMU"]


def test_a_hang_is_reset_by_the_watchdog_within_its_period():
    """The loop stops at 3 s; the WDT, fed at most every 50 ms and timing out after 256 cycles of
    its clock (here 4.5 % slow: 261.8 ms), resets the MCU within that; the board says so, with the
    time its run ended at (within a sample period of the reset), and streams again once asked."""
    bench = Bench(faults=parse_faults("hang=3s"))
    wdt = bench.native.watchdog()
    assert wdt["running"] and wdt["cycles"] == 256 and wdt["period_us"] == pytest.approx(261_780, abs=1)
    bench.command(*STREAM)
    before = samples(bench.run(2.9))
    msgs = bench.run(0.5)  # the hang at 3.0 s and the reset
    resets = [parse_reset_text(t) for t in texts(msgs)]
    assert len(resets) == 1 and resets[0].cause == "watchdog" and resets[0].count == 1
    c = bench.native.counters()
    assert c["reset_cause"] == 0x20 and c["resets_watchdog"] == 1
    assert bench.native.reset_counts()["watchdog"] == 1 and bench.native.reset_counts()["hangs"] == 1
    # the reset came one WDT period after the last feed, which was at most 50 ms before the hang
    last = max(m.time_usec for m in before + samples(msgs))
    assert 3_000_000 - 60_000 + wdt["period_us"] <= resets[0].uptime_usec <= 3_000_000 + wdt["period_us"]
    assert last <= resets[0].uptime_usec
    assert samples(msgs) == [] or max(m.time_usec for m in samples(msgs)) < 3_000_000  # stream off after it
    bench.command(*STREAM)
    assert len(samples(bench.run(1.0))) >= 95  # streaming again within 0.2 s of being asked


def test_a_loop_that_waits_is_never_reset():
    """Idle (stream off, nothing due for a second at a time), then streaming through USB stalls (the
    host reads nothing for 2 s in every 4, the bank stays full): the loop feeds the watchdog all
    along."""
    bench = Bench(faults=parse_faults("stall=4s/2s"))
    bench.run(5.0)
    bench.command(*STREAM)
    bench.run(10.0)
    c = bench.native.counters()
    assert c["resets_watchdog"] == 0 and bench.native.reboots == 0 and c["watchdog_feeds"] >= 15 * 15


def test_the_watchdog_period_follows_its_clock():
    """OSCULP32K over temperature: 25.559 to 38.011 kHz (SAMD21 datasheet 37.13.5)."""
    for ppm, period in ((-220_000, 256 / 1024 / 0.78), (160_000, 256 / 1024 / 1.16)):
        bench = Bench()
        bench.native.set_resets(ulp_ppm=ppm)
        bench.run(0.2)  # fed again: the period on the new clock
        assert bench.native.watchdog()["period_us"] == pytest.approx(period * 1e6, rel=1e-9)


def test_a_chip_reset_is_found_and_configured_again():
    """The MPU-9250 resets itself at 2 s: its registers read back their power-on values, the driver's
    register check (one register every 100 ms) finds a mismatch, resets and configures it; the
    samples of the gap are counted as the sensor's (SYS_STATUS errors_count2), and no more."""
    bench = Bench(faults=parse_faults("chip_reset=2s"))
    bench.command(*STREAM)
    msgs = bench.run(3.5)
    c = bench.native.counters()
    assert bench.native.reset_counts()["chip_resets"] == 1 and bench.native.reboots == 0
    assert c["imu_register_mismatches"] == 1 and c["imu_resets"] == 1
    t = [m.time_usec for m in samples(msgs)]
    steps = [round((b - a) / 10_018) for a, b in zip(t, t[1:])]  # the chip 1,800 ppm slow
    gaps = [s - 1 for s in steps if s > 1]
    assert len(gaps) == 1 and 10 <= gaps[0] <= 22  # 100 ms of H_RESET and up to 100 ms to notice
    assert c["skipped_sensor"] == gaps[0]
    assert c["samples_emitted"] == c["samples_sent"] + c["skipped_sensor"] + c["samples_pending"]


def test_a_brownout_restarts_the_chips_and_the_mcu():
    bench = Bench(faults=parse_faults("brownout=2s"))
    bench.command(*STREAM)
    msgs = bench.run(2.5)
    resets = [parse_reset_text(t) for t in texts(msgs)]
    assert [r.cause for r in resets] == ["brownout"] and 1_990_000 < resets[0].uptime_usec <= 2_000_000
    c = bench.native.counters()
    assert c["reset_cause"] == 0x04 and c["resets_brownout"] == 1 and c["imu_resets"] == 0
    assert bench.native.reset_counts() == {"watchdog": 0, "brownout": 1, "software": 0, "hangs": 0,
                                           "chip_resets": 0, "brownouts": 1}
    bench.command(*STREAM)
    assert len(samples(bench.run(1.0))) >= 85  # the chips configured from power-on again


def test_the_resets_are_counted_since_power_on_and_a_reboot_is_one():
    bench = Bench(faults=parse_faults("hang=2s"))
    bench.run(4.5)
    _, msgs = bench.command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)
    msgs += bench.run(0.3)
    assert [parse_reset_text(t).cause for t in texts(msgs)] == ["software"]
    c = bench.native.counters()
    assert (c["resets_watchdog"], c["resets_software"], c["reset_cause"]) == (2, 1, 0x40)


@pytest.mark.arm
def test_the_arm_image_is_reset_by_the_watchdog_the_same_way(arm_image):
    from firmware_emu import arm

    runs = []
    for use_arm in (False, True):
        bench = Bench(faults=parse_faults("hang=1s"))
        if use_arm:
            arm.ArmCpu(arm_image, bench.native)
        bench.command(*STREAM)
        msgs = bench.run(1.6)
        runs.append((texts(msgs), bench.native.counters()["resets_watchdog"], bench.native.reboots))
    assert runs[0] == runs[1] and runs[0][1] == 1 and len(runs[0][0]) == 1


def test_a_host_that_connects_after_a_reset_learns_its_cause():
    """Over the pty with pymavlink: the board reset by its watchdog before anyone listened; the line
    it queued at boot is the first thing a host hears, and REQUEST_MESSAGE(STATUSTEXT, 1) repeats it."""
    with emulated_board(SimSource("stationary"), speed=5, faults="hang=3s") as emu:
        while emu.native.reset_counts()["watchdog"] == 0:
            time.sleep(0.02)
        conn = mavutil.mavlink_connection(emu.path, baud=115200, source_system=255, source_component=190)
        try:
            first = conn.recv_match(type="STATUSTEXT", blocking=True, timeout=5)
            assert first is not None and parse_reset_text(first.text).cause == "watchdog"
            conn.mav.command_long_send(1, 200, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                       mavlink.MAVLINK_MSG_ID_STATUSTEXT, 1, 0, 0, 0, 0, 0)  # 1: the reset's
            again = conn.recv_match(type="STATUSTEXT", blocking=True, timeout=5)
            assert again is not None and again.text == first.text
        finally:
            conn.close()
