"""A chip 1 % fast and 1 % slow against the board's crystal, at 1 kHz: what the logger records.

    python benchmarks/chip_clock.py [--minutes 5] [--ppm 10000] [--json FILE]

For each sign, `razor-log --scenario stationary --rate 1000 --chip-ppm +-PPM --minutes M --speed max`
(the emulated board on its timed hardware model, firmware_emu/hw/emu_hw.h), then from its manifest
and tlog: the samples lost (by cause) and the firmware's FIFO resets (the emulator's counters,
as `razor-emu --stats` names them), the recording's sample period against the chip's own (a
least-squares line through the samples' time_usec), and how far the time stamps lie from that
line (p99 and largest). The figures and their goals: docs/benchmarks.md.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from protocol import Recording  # noqa: E402


def run(ppm: float, minutes: float, folder: str) -> dict:
    out = os.path.join(folder, f"chip_{ppm:+.0f}")
    argv = [os.path.join(os.path.dirname(sys.executable), "razor-log"), "--scenario", "stationary",
            "--rate", "1000", "--chip-ppm", repr(ppm), "--minutes", repr(minutes), "--speed", "max",
            "--out", out]
    start = time.perf_counter()
    done = subprocess.run(argv, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"razor-log failed: {done.stderr.strip().splitlines()[-1]}")
    with open(out + ".json") as f:
        manifest = json.load(f)
    rec = Recording.from_tlog(out + ".tlog")
    t = rec.time_usec.astype(np.float64)
    emu = manifest["emulator"]
    model = emu["hardware_model"]
    period = model["imu_period_us"]
    k = np.round((t - t[0]) / period)  # the sample's slot on the chip's grid
    slope, intercept = np.polyfit(k, t, 1)
    residual = np.abs(t - (slope * k + intercept))
    return {"chip_ppm": ppm, "wall_s": wall, "samples": len(rec), "device_s": (t[-1] - t[0]) * 1e-6,
            "lost": manifest["samples_lost"], "fifo_resets": emu["firmware"]["imu_fifo_resets"],
            "imu_lost": emu["firmware"]["imu_lost"], "unstamped": emu["firmware"]["imu_unstamped"],
            "chip_period_us": period, "recorded_period_us": slope,
            "period_error_us": slope - period, "p99_from_line_us": float(np.percentile(residual, 99)),
            "max_from_line_us": float(residual.max()), "manifest_clock": manifest["clock"],
            "hardware_model": model}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=5.0, help="emulated minutes per run (default 5)")
    ap.add_argument("--ppm", type=float, default=10_000.0, help="the chip's clock error, both signs (default 1 %%)")
    ap.add_argument("--json", metavar="FILE", help="write the figures here")
    args = ap.parse_args()
    results = []
    with tempfile.TemporaryDirectory(prefix="razor-chip-clock-") as folder:
        for ppm in (args.ppm, -args.ppm):
            r = run(ppm, args.minutes, folder)
            results.append(r)
            print(f"chip {ppm:+,.0f} ppm, 1 kHz, {r['device_s'] / 60:.1f} emulated min in {r['wall_s']:.0f} s: "
                  f"{r['samples']:,} samples, lost {r['lost']['total']}, FIFO resets {r['fifo_resets']}, "
                  f"unstamped {r['unstamped']}; period {r['recorded_period_us']:.4f} us against the chip's "
                  f"{r['chip_period_us']:.4f} ({r['period_error_us']:+.4f}); from the line p99 "
                  f"{r['p99_from_line_us']:.2f} us, max {r['max_from_line_us']:.2f} us")
    ok = all(r["lost"]["total"] == 0 and r["fifo_resets"] == 0 and abs(r["period_error_us"]) <= 0.5
             and r["p99_from_line_us"] <= 20 for r in results)
    print("figures hold" if ok else "FIGURES DO NOT HOLD")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
