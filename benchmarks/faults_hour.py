"""An emulated hour at 100 Hz through the board's resets: razor-log against the emulator with the main
loop hanging every 30 minutes (only the watchdog gets it out), the MPU-9250 resetting itself and
the supply browning out a few times an hour, the I2C bus stuck every 10 minutes, on the timed
hardware model.

    python benchmarks/faults_hour.py [--hours 1] [--faults i2c_stuck=600s/5ms,hang=1800s,chip_reset=1000s,brownout=1300s]
                                     [--speed max] [--json FILE]

Prints whether the recording ended complete, received + lost against its length with the losses
by cause, how long the longest stuck bus took to free and how long the stream was gone after each
hang (device time, last sample before to first after). The figures and their goals:
docs/benchmarks.md.
"""

import argparse
import json
import math
import os
import subprocess
import sysconfig
import tempfile
import time

RESET_CAUSES = {"watchdog_reset": "hangs", "brownout": "brownouts", "device_sensor": "chip_resets"}


def script(name):
    return os.path.join(sysconfig.get_path("scripts"), name)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--faults", default="i2c_stuck=600s/5ms,hang=1800s,chip_reset=1000s,brownout=1300s")
    ap.add_argument("--speed", default="max")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="razor-faults-") as folder:
        out = os.path.join(folder, "log")
        t0 = time.perf_counter()
        result = subprocess.run([script("razor-log"), "--scenario", "stationary", "--hours", str(args.hours),
                                 "--speed", args.speed, "--faults", args.faults, "--out", out],
                                capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if result.returncode != 0:
            raise SystemExit(f"razor-log failed: {result.stderr.strip().splitlines()[-1:]}")
        manifest = json.load(open(out + ".json"))
    emu = manifest["emulator"]
    lost = manifest["samples_lost"]
    period = 1e6 / manifest["clock"]["sample_rate_hz"]
    length = math.ceil(args.hours * 3600e6 / period - 0.25)
    gaps = {}
    for g in manifest["gaps"]:
        if g.get("samples"):
            gaps.setdefault(g["cause"], []).append((g["end_device_s"] - g["start_device_s"], g["samples"]))
    figures = {
        "hardware_model": emu["hardware_model"], "watchdog": emu["watchdog"], "faults": args.faults,
        "speed": args.speed, "wall_s": wall, "complete": manifest["complete"],
        "samples_received": manifest["samples_received"], "samples_lost": lost,
        "recording_length": length,
        "reconciles": manifest["samples_received"] + lost["total"] == length,
        "injected": {k: emu["faults"][k] for k in ("hangs", "chip_resets", "brownouts", "i2c_stuck")
                     if k in emu["faults"]},
        "bus": {"recovered": emu["firmware"].get("i2c_bus_recovers"),
                "timeouts": emu["firmware"].get("i2c_timeouts"),
                "longest_stuck_ms": emu["hardware"].get("i2c_stuck_ns_max", 0) / 1e6},
        "board_resets": emu["resets"], "firmware_resets": {k: emu["firmware"][k] for k in (
            "resets_watchdog", "resets_brownout")},  # since power-on (the imu_* counters: since the last boot)
        "gaps": {cause: {"count": len(v), "longest_s": max(d for d, _ in v), "samples": [n for _, n in v]}
                 for cause, v in gaps.items()},
        "emitted_accounted": (manifest["samples_received"] + manifest["after_end_discarded"]
                              + emu["samples_dropped"]["reboot"] + emu["samples_dropped"]["sensor"]
                              == emu["samples_emitted"]),
    }
    print(f"{args.hours:g} emulated hour(s) at 100 Hz, faults {args.faults}, speed {args.speed}: "
          f"{wall:.1f} s of wall time, complete: {manifest['complete']}")
    print(f"received {manifest['samples_received']:,} + lost {lost['total']:,} = "
          f"{manifest['samples_received'] + lost['total']:,} (the recording's length: {length:,})")
    print("lost by cause: " + ", ".join(f"{k} {v}" for k, v in lost.items() if v and k != "total"))
    for cause, g in figures["gaps"].items():
        print(f"  {cause}: {g['count']} gaps, the longest {g['longest_s'] * 1e3:.0f} ms of device time, "
              f"samples {g['samples']}")
    print(f"injected {figures['injected']}; MCU resets {emu['resets']}; firmware {figures['firmware_resets']}")
    print(f"stuck buses: {figures['bus']['recovered']} recovered (since the last boot), the longest stuck "
          f"{figures['bus']['longest_stuck_ms']:.1f} ms from sticking to freed")
    print(f"watchdog: {emu['watchdog']['cycles']} cycles, {emu['watchdog']['period_us'] / 1e3:.1f} ms "
          f"(its clock {emu['watchdog']['ulp_ppm']:+.0f} ppm)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(figures, f, indent=2)


if __name__ == "__main__":
    main()
