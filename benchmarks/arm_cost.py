"""The firmware on the real board's CPU: the ARM image (Cortex-M0+, -Os as the Arduino build)
run under unicorn on the emulated hardware, every instruction counted and its M0+ cycles added up
(firmware_emu/arm.py states the timings and the approximation), and from those the CPU load at
48 MHz, with the I2C bus time and the USB bytes beside it. The hardware is the timed model
(firmware_emu/hw/emu_hw.h): the bus takes its time at 400 kHz while the loop goes on (a transfer
runs from the SERCOM's interrupt, whose cycles per byte arm.SERCOM_ISR_CYCLES charges), and a USB
packet goes into the IN bank only when the bank is free (the Arduino core's part of each,
arm.USB_SEND_CYCLES, charged per packet), so nothing waits; the CPU on the board is the counted
cycles, the interrupts' and the USB core's (board_cpu_percent_*).

    python benchmarks/arm_cost.py [--seconds 2] [--json FILE]

Prints flash and RAM (arm-none-eabi-size) and the stack's high-water mark; instructions and cycles
per sample at 100 Hz and 1 kHz and the fixed cost per second (heartbeat, reports, idle polls); per
received message (a PARAM_REQUEST_READ answered, a COMMAND_LONG acknowledged, a byte of garbage);
the load at 100 Hz and 1 kHz; and the highest sample rate each of the CPU, the I2C bus (400 kHz),
the CPU with the bus's interrupts and USB full speed would carry, against the MPU-9250's own limit (1 kHz with its filters on).
"""

import argparse
import json
import os
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))


from firmware_emu import arm  # noqa: E402
from helpers import Bench, arm_message_cost, received_messages  # noqa: E402

CLOCK_HZ = 48e6
USB_PACKETS_PER_S = 19 * 1000  # full speed bulk: at most 19 packets per 1 ms frame


def measure(image, rate, seconds):
    """Cycles and instructions over `seconds` of streaming at `rate`, and what went over the bus."""
    bench = Bench(params={"IMU_ODR_HZ": rate}, stream_on_boot=True)
    cpu = arm.ArmCpu(image, bench.native)
    bench.run(0.5)  # booted and streaming
    hw0, fw0 = bench.native.hw_counters(), bench.native.counters()
    t0 = bench.native.now_ns
    cpu.counting(True)
    wire = len(bench.wire)
    msgs = bench.run(seconds)
    hw, fw = bench.native.hw_counters(), bench.native.counters()
    status = [m for m in msgs if m.get_type() == "SYS_STATUS"]
    return {"cycles": cpu.cost.cycles, "instructions": cpu.cost.instructions, "isr_cycles": cpu.cost.isr_cycles,
            "usb_cycles": cpu.cost.usb_cycles, "pass_us_max": fw["pass_us_max"],
            "seconds": (bench.native.now_ns - t0) * 1e-9,
            "samples": fw["samples_sent"] - fw0["samples_sent"],
            "i2c_bytes": hw["i2c_bytes"] - hw0["i2c_bytes"],
            "i2c_transfers": hw["i2c_transfers"] - hw0["i2c_transfers"],
            "i2c_busy_s": (hw["i2c_busy_ns"] - hw0["i2c_busy_ns"]) * 1e-9,
            "usb_packets_sent": hw["usb_packets"] - hw0["usb_packets"],
            "load_permille": status[-1].load if status else None,
            "usb_bytes": len(bench.wire) - wire,
            "stack": cpu.stack_used(), "hardware_model": bench.native.hardware_model()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="streaming time measured per rate")
    ap.add_argument("--json", metavar="FILE", help="write the figures here")
    args = ap.parse_args()
    figures = {}
    image = arm.build_image(tempfile.mkdtemp(prefix="razor-arm-"))
    reserved = 4096
    print(f"ARM image ({arm.ARM_GCC} -Os, Cortex-M0+): flash {image.flash:,} B (text {image.text:,}, "
          f"data {image.data:,}), RAM {image.ram - reserved:,} B static + {reserved:,} B stack reserved")
    results = {rate: measure(image, rate, args.seconds) for rate in (100, 1000)}
    print(f"stack high-water mark: {max(r['stack'] for r in results.values()):,} B")
    # cycles = fixed per second + per sample x samples: two rates give both
    lo, hi = results[100], results[1000]
    per_sample = (hi["cycles"] - lo["cycles"]) / (hi["samples"] - lo["samples"])
    fixed = (lo["cycles"] - per_sample * lo["samples"]) / args.seconds
    instr = (hi["instructions"] - lo["instructions"]) / (hi["samples"] - lo["samples"])
    print(f"per sample: {instr:,.0f} instructions, {per_sample:,.0f} cycles; fixed: {fixed:,.0f} cycles/s")
    for name, (data, count) in received_messages(20).items():
        cycles, instructions = arm_message_cost(image, data)
        print(f"per {name}: {instructions / count:,.0f} instructions, {cycles / count:,.0f} cycles")
    for rate, r in results.items():
        span = r["seconds"]
        cpu = r["cycles"] / span / CLOCK_HZ
        isr = r["isr_cycles"] / span / CLOCK_HZ  # the SERCOM's interrupt, per bus byte
        bus = r["i2c_busy_s"] / span  # START, address, bytes with their ACKs, repeated START, STOP
        usb = r["usb_cycles"] / span / CLOCK_HZ  # the Arduino core's part of each packet
        board = cpu + isr + usb
        figures[f"cpu_compute_percent_{rate_name(rate)}"] = 100 * cpu
        figures[f"i2c_interrupt_percent_{rate_name(rate)}"] = 100 * isr
        figures[f"i2c_busy_percent_{rate_name(rate)}"] = 100 * bus
        figures[f"usb_core_percent_{rate_name(rate)}"] = 100 * usb
        figures[f"board_cpu_percent_{rate_name(rate)}"] = 100 * board
        figures[f"sys_status_load_percent_{rate_name(rate)}"] = (None if r["load_permille"] is None
                                                                 else r["load_permille"] / 10)
        print(f"{rate:>5} Hz: CPU {cpu:.1%} of 48 MHz computing, {isr:.1%} in the SERCOM's interrupt; I2C bus "
              f"busy {bus:.1%} ({r['i2c_bytes'] / r['samples']:.1f} bytes, {r['i2c_transfers'] / r['samples']:.2f} "
              f"transfers a sample) while the loop goes on; USB packets {usb:.1%}: {board:.1%} of the "
              f"CPU on the board (the firmware's own SYS_STATUS.load: {figures[f'sys_status_load_percent_{rate_name(rate)}']}%); "
              f"USB {r['usb_bytes'] / span / 1e3:.1f} kB/s")
    sample_bytes = hi["usb_bytes"] / hi["samples"]
    sample_packets = hi["usb_packets_sent"] / hi["samples"]
    bus_bytes = hi["i2c_bytes"] / hi["samples"]
    bus_s = hi["i2c_busy_s"] / hi["samples"]
    isr_s = hi["isr_cycles"] / CLOCK_HZ / hi["samples"]
    usb_s = hi["usb_cycles"] / CLOCK_HZ / hi["samples"]
    print(f"highest rate each would carry: CPU {CLOCK_HZ / per_sample:,.0f} Hz, I2C {1 / bus_s:,.0f} Hz, "
          f"the CPU with the bus's interrupts and the USB core {1 / (per_sample / CLOCK_HZ + isr_s + usb_s):,.0f} Hz, "
          f"USB full speed {USB_PACKETS_PER_S / sample_packets:,.0f} Hz ({sample_bytes:.1f} bytes, "
          f"{sample_packets:.2f} packets a sample); the MPU-9250 with its filters on: 1,000 Hz")
    figures.update({"flash_bytes": image.flash, "static_ram_bytes": image.ram - reserved,
                    "stack_high_water_bytes": max(r["stack"] for r in results.values()),
                    "cycles_per_sample": per_sample, "instructions_per_sample": instr,
                    "fixed_cycles_per_s": fixed, "i2c_bytes_per_sample_1khz": bus_bytes,
                    "usb_packets_per_sample_1khz": sample_packets,
                    "loop_pass_us_max": max(r["pass_us_max"] for r in results.values()),
                    "seconds_measured": args.seconds, "hardware_model": hi["hardware_model"]})
    if args.json:
        with open(args.json, "w") as f:
            json.dump(figures, f, indent=2)
        print(f"figures written to {args.json}")


def rate_name(rate):
    return "1khz" if rate == 1000 else f"{rate}hz"


if __name__ == "__main__":
    main()
