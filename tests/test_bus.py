"""The I2C bus on a real board: transfers that run on their own (the loop never waits for the bus),
a transfer that never ends given up at its deadline, a stuck bus (a slave holding SDA low) freed
by clocking SCL, and the chips configured again after it, every lost sample counted."""

import json
import subprocess

import numpy as np
import pytest

from firmware_emu.faults import FaultSpecError, parse_faults
from helpers import of_type, script, streaming

@pytest.mark.parametrize("rate", [100, 1000])
def test_a_stuck_bus_is_freed_within_10_ms_and_every_sample_it_cost_is_counted(rate):
    bench = streaming(params={"IMU_ODR_HZ": rate}, faults=parse_faults("i2c_stuck=2s/5ms"), seed=3)
    before = bench.native.counters()
    msgs = bench.run(10.0)
    c, hw = bench.native.counters(), bench.native.hw_counters()
    stuck = hw["i2c_stuck"]
    assert stuck >= 4
    assert c["i2c_timeouts"] - before["i2c_timeouts"] == stuck  # each found by a transfer's deadline
    assert c["i2c_bus_recovers"] - before["i2c_bus_recovers"] == stuck  # and freed
    assert hw["i2c_stuck_ns_max"] <= 10_000_000  # from sticking to freed: within 10 ms
    assert c["imu_resets"] == before["imu_resets"]  # configured again, not reset: no 100 ms wait
    t = np.array([m.time_usec for m in of_type(msgs, "HIGHRES_IMU")], dtype=np.int64)
    period = bench.native.chip_config().imu_period_usec
    gaps = np.round(np.diff(t) / period).astype(int) - 1
    skipped = c["skipped_sensor"] - before["skipped_sensor"]
    assert (gaps >= 0).all() and gaps.sum() == skipped > 0  # every sample lost is counted, as the sensor's
    assert skipped <= stuck * (0.030 * rate + 2)  # a stuck bus costs its 5 ms and the chips' set-up
    assert len(of_type(msgs, "HEARTBEAT")) == 10


def test_a_transfer_under_way_is_never_waited_for():
    """The loop goes on while the bus carries the FIFO: at 1 kHz the bus is busy four tenths of
    the time, and the firmware's own busy time (SYS_STATUS.load) is the USB waits alone."""
    bench = streaming(params={"IMU_ODR_HZ": 1000})
    msgs = bench.run(3.0)
    hw = bench.native.hw_counters()
    elapsed_ns = bench.native.now_usec * 1e3
    assert hw["i2c_busy_ns"] / elapsed_ns > 0.3
    load = of_type(msgs, "SYS_STATUS")[-1].load / 1000
    assert load < hw["i2c_busy_ns"] / elapsed_ns / 4


@pytest.mark.parametrize("spec", ["i2c_stuck=5ms", "i2c_stuck=1s/2s", "i2c_stuck=x/1ms"])
def test_a_bad_stuck_bus_spec_gets_one_line(spec):
    with pytest.raises(FaultSpecError, match="i2c_stuck"):
        parse_faults(spec)


def test_razor_log_through_stuck_buses_is_complete_and_reconciles(tmp_path):
    out = str(tmp_path / "stuck")
    done = subprocess.run(script("razor-log") + ["--scenario", "stationary", "--speed", "max", "--seconds", "20",
                                                "--faults", "i2c_stuck=3s/5ms", "--out", out],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    manifest = json.load(open(out + ".json"))
    lost = manifest["samples_lost"]
    assert manifest["complete"] and 0 < lost["total"] == lost["device_sensor"]  # each with its cause
    assert manifest["samples_received"] + lost["total"] == manifest["accounting"]["last_slot"] + 1
    firmware = manifest["emulator"]["firmware"]
    assert firmware["i2c_bus_recovers"] == manifest["emulator"]["faults"]["i2c_stuck"] >= 6
