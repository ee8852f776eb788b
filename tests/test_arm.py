"""The firmware cross-compiled for the SAMD21's Cortex-M0+ (the CI's check of the ARM build): its
size against a budget, and the ARM image run in the loop under unicorn on the same emulated
hardware as the host build, sending the very bytes the host build sends."""

import pytest
from pymavlink.dialects.v20 import common as mavlink

from firmware_emu import arm
from helpers import Bench, arm_message_cost, received_messages
from protocol import decode_all, params

pytestmark = pytest.mark.arm

# Budgets (the SAMD21G18: 256 KB of flash less the 8 KB bootloader, 32 KB of RAM). The sketch adds
# the Arduino SAMD core (its USB CDC, Wire, start-up: about 11 KB of flash and 3 KB of RAM) to the
# core's image, and the stack needs room beside the static RAM.
FLASH_BUDGET = 64 * 1024  # the core's image: a quarter of the flash, the rest free for the Arduino core
STATIC_RAM_BUDGET = 18 * 1024  # the core's .data and .bss (the 14 KB transmit ring in it), stack apart
STACK_BUDGET = 2 * 1024  # the deepest the stack goes in the loop, of the 4 KB the image reserves
# 32 KB = 18 KB static + 4 KB stack + about 3 KB of the Arduino core's own, leaving 7 KB spare


def arm_bench(image, **kw):
    bench = Bench(**kw)
    cpu = arm.ArmCpu(image, bench.native)
    return bench, cpu


def other_value(p):
    values = p.values or (p.range[0], 64.0)
    return next(v for v in values if v != p.default)


def session(bench):
    """Boot, the parameter list, a PARAM_SET of each parameter, the stream at several rates,
    requests, garbage, a reboot: what a host does to a board."""
    bench.run(0.2)
    bench.send(mavlink.MAVLink_param_request_list_message(1, 200))
    bench.run(0.1)
    for p in params.PARAMS:
        bench.send(mavlink.MAVLink_param_set_message(1, 200, p.name.encode(), other_value(p), p.type))
        bench.run(0.05)
    bench.send(mavlink.MAVLink_param_set_message(1, 200, b"IMU_GYRO_FSR", 300, mavlink.MAV_PARAM_TYPE_UINT16))
    for name in ("IMU_ODR_HZ", "IMU_DLPF_HZ", "MAG_ODR_HZ", "IMU_TX_BUF"):
        p = params.get(name)
        bench.send(mavlink.MAVLink_param_set_message(1, 200, name.encode(), p.default, p.type))
    bench.run(0.2)
    for interval in (0, 20_000, 5_000, -1, 0):
        bench.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 105, interval, seconds=0.3)
    bench.send(mavlink.MAVLink_param_set_message(1, 200, b"IMU_ODR_HZ", 500, mavlink.MAV_PARAM_TYPE_UINT16))
    bench.run(0.3)
    bench.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148)
    bench.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 105, long=False)
    bench.command(mavlink.MAV_CMD_REQUEST_MESSAGE, float("nan"))
    bench.command(mavlink.MAV_CMD_NAV_TAKEOFF)
    bench.send(mavlink.MAVLink_timesync_message(0, 42))
    bench.give(bytes(range(256)) * 2)
    bench.run(0.2)
    bench.command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)
    bench.run(0.5)
    bench.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 105, 0, seconds=1.0)
    return bytes(bench.wire)


def test_the_arm_image_fits_its_budget(arm_image):
    bench, cpu = arm_bench(arm_image, stream_on_boot=True, params={"IMU_ODR_HZ": 1000})
    bench.run(2.0)
    stack = arm_image.bss - (cpu.stack_top - cpu.stack_bottom)  # the reservation is in .bss
    assert arm_image.flash <= FLASH_BUDGET, arm_image
    assert arm_image.data + stack <= STATIC_RAM_BUDGET, arm_image
    assert 0 < cpu.stack_used() <= STACK_BUDGET


def test_the_arm_image_and_the_host_build_send_the_same_bytes(arm_image):
    host_bench = Bench(seed=7)
    host = session(host_bench)
    bench, cpu = arm_bench(arm_image, seed=7)
    board = session(bench)
    assert len(host) > 20_000
    assert board == host
    assert bench.native.counters() == host_bench.native.counters()  # every counter, the image's too
    kinds = {m.get_type() for m in decode_all(board)}  # the session did all it meant to
    assert {"HIGHRES_IMU", "PARAM_VALUE", "COMMAND_ACK", "AUTOPILOT_VERSION", "TIMESYNC",
            "MESSAGE_INTERVAL", "STATUSTEXT", "SYS_STATUS"} <= kinds
    assert bench.native.reboots == 1 and cpu.stack_used() <= STACK_BUDGET


@pytest.mark.slow
def test_a_sample_costs_the_arm_firmware_under_a_third_of_the_cpu_at_1_khz(arm_image):
    bench, cpu = arm_bench(arm_image, params={"IMU_ODR_HZ": 1000}, stream_on_boot=True)
    bench.run(0.5)
    cpu.counting(True)
    before = bench.native.counters()["samples_sent"]
    bench.run(1.0)
    samples = bench.native.counters()["samples_sent"] - before
    load = (cpu.cost.cycles + cpu.cost.isr_cycles) / 48e6  # one second at 48 MHz, the bus's interrupts in
    per_second = 1e6 / bench.native.chip_config().imu_period_usec  # 1 kHz on the chip's own clock
    # (the window's ends may cut a FIFO burst, at most RAZOR_IMU_READS_PER_POLL samples)
    assert abs(samples - per_second) <= 8 and 0.0 < load < 0.30, (cpu.cost, samples)


@pytest.mark.slow
def test_what_a_received_message_costs_the_arm_firmware(arm_image):
    """Counted instructions (deterministic) and their M0+ cycles per message received: a
    parameter read answered, a command acknowledged, a byte of garbage skipped. Budgets: each
    answered message under 0.5 ms of the CPU (24,000 cycles), a garbage byte under 500 cycles,
    so that a ground station's chatter, or 1 MB/s of noise, cannot starve the stream."""
    budgets = {"a byte of garbage": 500}
    for name, (data, count) in received_messages(10).items():
        budget = budgets.get(name, 24_000)
        cycles, instructions = arm_message_cost(arm_image, data)
        assert 0 < instructions <= cycles <= budget * count, (cycles, instructions, count)


# --- the settings row in flash --------------------------------------------------------------------

def storage_session(bench):
    """What a host does with the stored settings: set, store (at 1 kHz), ask, reboot, set,
    load, reset; the frames written and the row after the store and at the end."""
    from firmware_emu import nvm

    bench.run(0.3)
    bench.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 105, 0, seconds=0.2)
    bench.send(mavlink.MAVLink_param_set_message(1, 200, b"IMU_ODR_HZ", 1000, mavlink.MAV_PARAM_TYPE_UINT16))
    bench.run(0.5)
    assert bench.command(mavlink.MAV_CMD_PREFLIGHT_STORAGE, 1, seconds=0.3)[0].result == mavlink.MAV_RESULT_ACCEPTED
    stored = bench.native.nvm_row()
    bench.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_STATUSTEXT)
    bench.command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)
    bench.run(1.0)
    bench.send(mavlink.MAVLink_param_set_message(1, 200, b"IMU_ODR_HZ", 50, mavlink.MAV_PARAM_TYPE_UINT16))
    bench.run(0.3)
    bench.command(mavlink.MAV_CMD_PREFLIGHT_STORAGE, 0, seconds=0.3)
    bench.command(mavlink.MAV_CMD_PREFLIGHT_STORAGE, 2, seconds=0.3)
    assert nvm.decode_row(stored)["params"]["IMU_ODR_HZ"] == 1000.0
    return bytes(bench.wire), stored, bench.native.nvm_row()


def test_the_arm_image_keeps_its_settings_in_flash_as_the_host_build_does(arm_image):
    host = storage_session(Bench(seed=3))
    bench, cpu = arm_bench(arm_image, seed=3)
    board = storage_session(bench)
    assert board == host and board[2] == b"\xff" * 256  # erased by the reset
    assert bench.native.nvm_counters()["stall_ns"] == 8_500_000 + 6_000_000 and cpu.stack_used() <= STACK_BUDGET


@pytest.mark.slow
def test_a_firmware_with_another_table_boots_on_its_defaults(tmp_path, monkeypatch):
    """A row the firmware of this table wrote, on a firmware whose table has another default (so
    another digest): not loaded, and said once."""
    import dataclasses

    from firmware_emu import nvm

    row = nvm.encode_row({"IMU_ODR_HZ": 500})
    changed = tuple(dataclasses.replace(p, default=256) if p.name == "IMU_TX_BUF" else p for p in params.PARAMS)
    monkeypatch.setattr(params, "PARAMS", changed)
    digest = params.table_digest()
    other = arm.build_image(str(tmp_path))
    monkeypatch.undo()
    assert digest != params.table_digest()
    bench, cpu = arm_bench(other, nvm=row)
    bench.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    msgs = bench.run(3.0)
    assert [m.text for m in msgs if m.get_type() == "STATUSTEXT"] == [
        params.SETTINGS_DEFAULTS + params.SETTINGS_WHY["other table"]]
    bench.send(mavlink.MAVLink_param_request_read_message(1, 200, b"IMU_ODR_HZ", -1))
    echo = [m for m in bench.run(0.2) if m.get_type() == "PARAM_VALUE"]
    assert echo[0].param_value == params.get("IMU_ODR_HZ").default
