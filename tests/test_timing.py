"""The firmware on the timed hardware: the defects only real timing shows, one test each.

The emulated board keeps the chips' time (firmware_emu/hw/emu_hw.h): the bus at 400 kHz byte by
byte, the MPU-9250 and the AK8963 on their own oscillators against the MCU's crystal, the INT line,
USB as the SAMD core sends it. On it the firmware must read the FIFO by its count alone (a blind
burst loses a sample that arrives during it), reset the FIFO with the chip's writes stopped, time
each sample from its data-ready edge (not from a prediction), follow a chip that is fast or slow,
never let its clock run back, and say how busy it is."""

import ctypes

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from firmware_emu.faults import parse_faults
from firmware_emu.native import EMU_IRQ_JITTER_US, EMU_IRQ_LATENCY_US, library
from helpers import of_type, streaming

def times(msgs):
    return np.array([m.time_usec for m in of_type(msgs, "HIGHRES_IMU")], dtype=np.int64)


def grid_index(bench, t):
    """Which of the chip's samples each time stamp is (its grid: t0 + k period, the chip's clock)."""
    chip = bench.native.chip_config()
    return np.floor((t - chip.imu_t0_usec) / chip.imu_period_usec).astype(np.int64)


@pytest.mark.parametrize("ppm", [-10_000, 10_000])
def test_at_1_khz_every_sample_arrives_once_with_no_blind_read_and_no_fifo_reset(ppm):
    """A blind burst (the count and 14 bytes of FIFO_R_W in one read, whatever the count) reads
    the empty FIFO's filler, and a sample that arrives during it is split between two reads: the
    FIFO out of step, a reset, samples lost. The count alone, then exactly its samples, never."""
    bench = streaming(params={"IMU_ODR_HZ": 1000}, chip_ppm=ppm)
    before, hw_before = bench.native.counters(), bench.native.hw_counters()
    t = times(bench.run(20.0))
    c, hw = bench.native.counters(), bench.native.hw_counters()
    assert hw["fifo_empty_reads"] == hw_before["fifo_empty_reads"] == 0
    for name in ("imu_fifo_resets", "imu_lost", "skipped_sensor", "imu_unstamped", "dropped_overflow"):
        assert c[name] == before[name], name
    k = grid_index(bench, t)
    assert (np.diff(k) == 1).all()  # each of the chip's samples once, in order
    assert t.size == pytest.approx(20e6 / bench.native.chip_config().imu_period_usec, abs=3)


def test_a_sample_time_is_its_data_ready_edge_not_a_prediction():
    """Each time stamp is the chip's sample instant plus the interrupt's latency, however the
    loop is held up (a host sending parameter reads and garbage), on a chip 1 % slow."""
    bench = streaming(params={"IMU_ODR_HZ": 1000}, chip_ppm=-10_000)
    chip = bench.native.chip_config()
    chatter = mavlink.MAVLink_param_request_read_message(1, 200, b"", 2)
    t = []
    for _ in range(200):
        bench.send(chatter)
        bench.give(bytes(range(1, 200)).replace(b"\xfd", b"\0").replace(b"\xfe", b"\0"))
        t.append(times(bench.run(0.01)))
    t = np.concatenate(t)
    true = chip.imu_t0_usec + (grid_index(bench, t) - 0) * chip.imu_period_usec
    late = t - true
    assert late.min() >= EMU_IRQ_LATENCY_US - 1 and late.max() <= EMU_IRQ_LATENCY_US + EMU_IRQ_JITTER_US + 1


def test_fifo_resets_stop_the_chips_writes_first_and_every_loss_is_counted():
    """Resets after reconfigurations and after broken reads (a failing bus, which also breaks the
    resets' own writes): never a FIFO_RST while the FIFO_EN register lets the chip write, every
    reset finished, and every sample a reset threw away counted, exactly as the gaps show."""
    bench = streaming(params={"IMU_ODR_HZ": 1000}, faults=parse_faults("i2c=3e-3"), seed=11)
    for rate in (500, 1000, 250, 1000):
        bench.send(mavlink.MAVLink_param_set_message(1, 200, b"IMU_ODR_HZ", rate, mavlink.MAV_PARAM_TYPE_UINT16))
        bench.run(0.5)
    anchor = times(bench.run(0.2))[-1:]
    before = bench.native.counters()
    t = np.concatenate([anchor, times(bench.run(20.0))])
    c, hw = bench.native.counters(), bench.native.hw_counters()
    assert hw["fifo_reset_violations"] == 0 and hw["i2c_errors"] > 50
    assert c["imu_fifo_resets"] - before["imu_fifo_resets"] > 5
    k = grid_index(bench, t)
    assert (np.diff(k) >= 1).all()  # no sample twice, none out of order, none mistimed
    assert int((np.diff(k) - 1).sum()) == c["skipped_sensor"] - before["skipped_sensor"] > 0


def test_the_clock_never_runs_back():
    """A micros() reading behind the last one (an interrupt's stamp, a glitch) leaves the 64-bit
    time where it is; it used to become a 71-minute jump forward."""
    lib = library()
    clock = ctypes.create_string_buffer(16)
    lib.clock_init.argtypes = [ctypes.c_void_p, ctypes.c_uint32]
    lib.clock_extend.argtypes = [ctypes.c_void_p, ctypes.c_uint32]
    lib.clock_extend.restype = ctypes.c_uint64
    lib.clock_init(clock, 1_000_000)
    assert lib.clock_extend(clock, 1_000_500) == 1_000_500
    assert lib.clock_extend(clock, 1_000_400) == 1_000_500  # behind: held
    assert lib.clock_extend(clock, 1_000_600) == 1_000_600
    assert lib.clock_extend(clock, 5) == 1_000_600  # far behind (not a wrap): held
    lib.clock_init(clock, 2**32 - 100)
    assert lib.clock_extend(clock, 2**32 - 50) == 2**32 - 50
    assert lib.clock_extend(clock, 20) == 2**32 + 20  # a wrap: a small step forward


def test_nothing_in_a_pass_waits_so_sys_status_load_reads_no_waits():
    """SYS_STATUS.load (per mille) is the time the loop spent in passes that did something. On the
    emulated board the host build's instructions take no emulated time, so the load is what the
    passes wait: a transfer runs on its own while the loop goes on, and a USB packet goes into the
    bank only when the bank is free, so it reads 0 at 100 Hz and 1 kHz (the Arduino core's
    SerialUSB.write, waiting for each packet, made it 6 % at 1 kHz), and the longest pass stays
    under a millisecond. The board's CPU itself is measured on the ARM image
    (benchmarks/arm_cost.py)."""
    for rate in (100, 1000):
        bench = streaming(params={"IMU_ODR_HZ": rate})
        msgs = bench.run(3.0)
        status = of_type(msgs, "SYS_STATUS")
        assert len(status) >= 2 and all(m.load <= 1 for m in status[1:])
        assert bench.native.counters()["pass_us_max"] < 1000
        assert bench.native.hw_counters()["usb_refused_sends"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("ppm", [-10_000, 10_000])
def test_the_logger_follows_a_chip_1_percent_fast_or_slow(tmp_path, ppm):
    """razor-log against the emulated board at 1 kHz, its MPU-9250 1 % off the board's crystal: 20 s
    of device time holds 20 s / the chip's period samples, none lost and none invented (the nominal
    period would count a slow chip's every 100th step as a lost sample), and the manifest measures
    the chip's rate."""
    import json
    import math
    import subprocess

    from helpers import script
    from protocol import Recording

    out = str(tmp_path / "chip")
    done = subprocess.run(script("razor-log") + ["--scenario", "stationary", "--rate", "1000", "--chip-ppm",
                                                 str(ppm), "--seconds", "20", "--speed", "max", "--out", out],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    with open(out + ".json") as f:
        manifest = json.load(f)
    period = 1000 / (1 + ppm * 1e-6)
    assert manifest["samples_lost"]["total"] == 0
    assert manifest["samples_received"] == len(Recording.from_tlog(out + ".tlog")) == math.ceil(20e6 / period - 0.25)
    assert manifest["clock"]["sample_rate_ppm"] == pytest.approx(ppm, abs=5)
    assert manifest["emulator"]["firmware"]["imu_fifo_resets"] == 0
