"""The firmware on the real board's CPU: the ARM image (Cortex-M0+, -Os as the Arduino build)
run under unicorn on the emulated hardware, every instruction counted and its M0+ cycles added up
(firmware_emu/arm.py states the timings and the approximation), and from those the CPU load at
48 MHz, with the I2C bus time and the USB bytes beside it.

    python benchmarks/arm_cost.py [--seconds 2]

Prints flash and RAM (arm-none-eabi-size) and the stack's high-water mark; instructions and cycles
per sample at 100 Hz and 1 kHz and the fixed cost per second (heartbeat, reports, idle polls); per
received message (a PARAM_REQUEST_READ answered, a COMMAND_LONG acknowledged, a byte of garbage);
the load at 100 Hz and 1 kHz; and the highest sample rate each of the CPU, the I2C bus (400 kHz),
the two together (Wire busy-waits) and USB full speed would carry, against the MPU-9250's own limit (1 kHz with its filters on).
"""

import argparse
import os
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))


from firmware_emu import arm  # noqa: E402
from helpers import Bench, arm_message_cost, received_messages  # noqa: E402
from protocol import decode_all  # noqa: E402

CLOCK_HZ = 48e6
I2C_HZ = 400e3
USB_PACKETS_PER_S = 19 * 1000  # full speed bulk: at most 19 packets per 1 ms frame
USB_PACKET = 63  # the Arduino SAMD core sends each write in packets of at most 63 bytes (no ZLP)


def measure(image, rate, seconds):
    """Cycles and instructions over `seconds` of streaming at `rate`, and what went over the bus."""
    bench = Bench(params={"IMU_ODR_HZ": rate}, stream_on_boot=True)
    cpu = arm.ArmCpu(image, bench.native)
    bench.run(0.5)  # booted and streaming
    hw0, fw0 = bench.native.hw_counters(), bench.native.counters()
    cpu.counting(True)
    wire = len(bench.wire)
    bench.run(seconds)
    hw, fw = bench.native.hw_counters(), bench.native.counters()
    return {"cycles": cpu.cost.cycles, "instructions": cpu.cost.instructions,
            "samples": fw["samples_sent"] - fw0["samples_sent"],
            "i2c_bytes": hw["i2c_bytes"] - hw0["i2c_bytes"],
            "i2c_transfers": hw["i2c_transfers"] - hw0["i2c_transfers"],
            "usb_bytes": len(bench.wire) - wire, "usb_packets": usb_packets(bytes(bench.wire[wire:])),
            "stack": cpu.stack_used()}


def usb_packets(wire):
    """The USB packets the board sends for these bytes: the core writes one frame per call."""
    return sum(-(-len(m.get_msgbuf()) // USB_PACKET) for m in decode_all(wire))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="streaming time measured per rate")
    args = ap.parse_args()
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
        cpu = r["cycles"] / args.seconds / CLOCK_HZ
        bus_s = r["i2c_bytes"] * 9 / I2C_HZ / args.seconds  # 9 clocks a byte (ACK); starts and stops aside
        print(f"{rate:>5} Hz: CPU {cpu:.1%} of 48 MHz computing; I2C bus busy {bus_s:.1%} "
              f"({r['i2c_bytes'] / r['samples']:.1f} bytes, {r['i2c_transfers'] / r['samples']:.2f} transfers a sample), "
              f"which the Arduino core's Wire waits out: {cpu + bus_s:.1%} of the CPU on the board; "
              f"USB {r['usb_bytes'] / args.seconds / 1e3:.1f} kB/s")
    sample_bytes = hi["usb_bytes"] / hi["samples"]
    sample_packets = hi["usb_packets"] / hi["samples"]
    bus_bytes = hi["i2c_bytes"] / hi["samples"]
    bus_s = bus_bytes * 9 / I2C_HZ  # Wire waits it out: on the board the CPU spends it too
    print(f"highest rate each would carry: CPU {CLOCK_HZ / per_sample:,.0f} Hz, I2C {I2C_HZ / 9 / bus_bytes:,.0f} Hz, "
          f"the CPU waiting out the bus as Wire does {1 / (per_sample / CLOCK_HZ + bus_s):,.0f} Hz, "
          f"USB full speed {USB_PACKETS_PER_S / sample_packets:,.0f} Hz ({sample_bytes:.1f} bytes, "
          f"{sample_packets:.2f} packets a sample); the MPU-9250 with its filters on: 1,000 Hz")


if __name__ == "__main__":
    main()
