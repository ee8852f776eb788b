"""razor-emu and razor-sim: the emulated board behind a pty, and simulated recordings straight to tlog.

Thin programs over the library: argument parsing, printing, signals. Data on stdout, diagnostics
on stderr, one clear line and exit code 2 for a user's mistake.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import sys
import tempfile
import threading

from firmware_emu.emulator import Emulator, parse_speed
from firmware_emu.faults import parse_faults
from firmware_emu.motion import SCENARIOS
from firmware_emu.native import DEFAULT_CHIP_PPM, DEFAULT_MAG_PPM
from firmware_emu.simulate import record, sensor_model
from firmware_emu.sources import SENSORS, ReplaySource, SimSource
from protocol import RazorError, Recording
from protocol.manifest import manifest_path, write_atomic
from protocol.noise_model import read_noise_model
from protocol.outputs import check_outputs, inputs_of
from protocol.programs import Deprecated, add_common, add_duration, deprecated, duration_of, usage_requiring

STATS_PERIOD_S = 1.0


def _fail(prog: str, message: str, code: int = 2) -> int:
    """One line, and the exit code: 2 for bad input (the default), 1 for an error during the run."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    return code


def check_scenario(name: str) -> None:
    if name not in SCENARIOS:
        raise RazorError(f"unknown scenario {name}; choose one of {', '.join(SCENARIOS)}")


def _param_overrides(args) -> dict:
    out = {}
    if getattr(args, "rate", None) is not None:
        out["IMU_ODR_HZ"] = args.rate
    if getattr(args, "gyro_fsr", None) is not None:
        out["IMU_GYRO_FSR"] = args.gyro_fsr
    if getattr(args, "accel_fsr", None) is not None:
        out["IMU_ACCEL_FSR"] = args.accel_fsr
    if getattr(args, "dlpf", None) is not None:
        out["IMU_DLPF_HZ"] = args.dlpf
    return out


MAX_PPM = 50_000.0  # clock errors beyond 5 % are not a clock's


def _add_sensor_options(ap) -> None:
    ap.add_argument("--rate", type=float, help="output data rate, Hz (default 100)")
    ap.add_argument("--gyro-fsr", type=float, metavar="DPS", help="gyro full scale, deg/s")
    ap.add_argument("--accel-fsr", type=float, metavar="G", help="accelerometer full scale, g")
    ap.add_argument("--dlpf", type=float, metavar="HZ", help="the gyro's low-pass filter bandwidth, Hz (default 41)")
    ap.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    ap.add_argument("--sensor", choices=SENSORS,
                    help="the sensor model: mpu9250 (a typical board) or thesis (the thesis's simulated "
                         "sensor, table 5-1); default: thesis for the thesis scenario, else mpu9250")
    ap.add_argument("--noise", metavar="noise.json",
                    help="the gyro's and accelerometer's white noise and bias wander from this noise "
                         "model (razor-noise's noise.json) instead of the scenario's")
    ap.add_argument("--turn-on-bias", type=float, metavar="DEG_S",
                    help="a fresh gyro turn-on bias for this power-on, each axis drawn from N(0, DEG_S) "
                         "with --seed (default: the model's own fixed bias)")
    ap.add_argument("--declination", type=float, metavar="DEG",
                    help="the simulated place's magnetic declination (default 5)")


def _model_options(args) -> dict:
    """``sensor_model``'s options from --noise, --turn-on-bias and --declination."""
    noise = {"noise": read_noise_model(args.noise), "noise_name": args.noise} if args.noise else {}
    return {**noise, "turn_on_bias_deg_s": args.turn_on_bias, "declination_deg": args.declination}


# --- razor-emu ----------------------------------------------------------------------------------

def emu_parser() -> argparse.ArgumentParser:
    ap = add_common(argparse.ArgumentParser(
        prog="razor-emu",
        description="Run the emulated Razor M0 behind a pseudo-terminal. Prints the port path as "
                    "the first line of stdout, then runs until SIGINT or SIGTERM."))
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--scenario", metavar="SCENARIO",
                     help=f"simulate this motion: {', '.join(SCENARIOS)}")
    src.add_argument("--sim", dest="scenario", metavar="SCENARIO", action=Deprecated, use="--scenario")
    src.add_argument("--replay", metavar="FILE", help="replay a recording (any tlog)")
    _add_sensor_options(ap)
    ap.add_argument("--speed", default="1",
                    help="time factor, or 'max' for as fast as the host reads (default %(default)s, real time)")
    ap.add_argument("--faults", default="", metavar="SPEC",
                    help="faults on the line (flip=P, drop=P, garbage=P, stall=EVERY/FOR, "
                         "unplug=EVERY/FOR), in the chips (imu=absent|wrong, mag=absent|wrong, i2c=P, "
                         "hofl=P) and naive (the 32-bit time), comma-separated, e.g. "
                         "flip=1e-5,i2c=1e-4,unplug=600s/2s")
    ap.add_argument("--clock-ppm", type=float, default=0.0, metavar="PPM",
                    help="the board's crystal against the host's clock, ppm (default %(default)g)")
    ap.add_argument("--chip-ppm", type=float, default=None, metavar="PPM",
                    help="the MPU-9250's sample clock against the board's crystal, ppm (default "
                         f"{DEFAULT_CHIP_PPM:g}; the datasheet's PLL tolerance is +-1 %%, +-10000)")
    ap.add_argument("--mag-ppm", type=float, default=None, metavar="PPM",
                    help=f"the AK8963's clock against the board's crystal, ppm (default {DEFAULT_MAG_PPM:g})")
    ap.add_argument("--uptime", type=float, default=0.0, metavar="S",
                    help="device time at start, s (a board that has been running for a while)")
    ap.add_argument("--uptime-at", type=float, default=None, metavar="UNIX_S",
                    help="the host's Unix time at which the board's clock read --uptime: it has run on "
                         "since, at --speed (a board that kept running while its host was away)")
    ap.add_argument("--link", metavar="PATH", help="stable symlink to the port, re-pointed on replug")
    ap.add_argument("--stream", action="store_true",
                    help="stream samples from boot (default: off until a host sends SET_MESSAGE_INTERVAL)")
    ap.add_argument("--firmware", choices=("razor", "stock"), default="razor",
                    help="the board's firmware: the project's (default), or SparkFun's stock firmware, "
                         "which prints lines of text (with --scenario only)")
    ap.add_argument("--stats", metavar="FILE", help="write the counters here as JSON (every second and at exit)")
    ap.add_argument("--nvm", metavar="FILE",
                    help="the board's flash row, where PREFLIGHT_STORAGE keeps its parameters: read from "
                         "FILE at power-on and written back whenever the firmware writes it, so that "
                         "settings survive a restart of razor-emu (a new FILE starts erased; default: "
                         "an erased row, forgotten at exit)")
    return ap


def build_emulator(args) -> Emulator:
    """The Emulator razor-emu's arguments ask for."""
    firmware = getattr(args, "firmware", "razor")
    if firmware == "stock":
        spec = parse_faults(args.faults)
        chip = [k for k in ("naive", "imu", "mag", "i2c", "hofl") if getattr(spec, k) not in (False, "ok", 0.0)]
        if (getattr(args, "replay", None) or _param_overrides(args) or getattr(args, "stream", False) or chip
                or getattr(args, "nvm", None)):
            raise RazorError("--firmware stock plays --scenario motions with faults on the line only: "
                             "--replay, --rate, --gyro-fsr, --accel-fsr, --stream, --nvm and the faults "
                             f"{', '.join(chip) or 'naive, imu, mag, i2c, hofl'} are for the project's firmware")
    if getattr(args, "replay", None):
        source = ReplaySource(Recording.from_tlog(args.replay), path=args.replay)
    else:
        check_scenario(args.scenario)
        model = sensor_model(args.scenario, sensor=args.sensor, seed=args.seed, **_model_options(args))
        source = SimSource(args.scenario, model=model, seed=args.seed, sensor=args.sensor)
    try:
        speed = parse_speed(args.speed)
    except ValueError as exc:
        raise RazorError(str(exc)) from None
    for name in ("clock_ppm", "chip_ppm", "mag_ppm"):
        value = getattr(args, name, None)
        if value is not None and not (math.isfinite(value) and abs(value) <= MAX_PPM):
            raise RazorError(f"--{name.replace('_', '-')} {value:g}: give a clock error within "
                             f"+-{MAX_PPM:g} ppm (a real part's is within +-10000)")
    return Emulator(source, speed=speed, faults=parse_faults(args.faults), seed=args.seed,
                    link=args.link, params=_param_overrides(args), clock_ppm=args.clock_ppm,
                    uptime_s=args.uptime, uptime_at=args.uptime_at, stream_on_boot=getattr(args, "stream", False), firmware=firmware,
                    chip_ppm=getattr(args, "chip_ppm", None), mag_ppm=getattr(args, "mag_ppm", None),
                    nvm=getattr(args, "nvm", None))


def source_text(source: dict) -> str:
    """A source's ``describe()`` in words: 'scenario thesis, seed 3' or 'replay of R.tlog, 6000
    samples at 100 Hz'."""
    if source["kind"] == "replay":
        return f"replay of {source['path']}, {source['samples']} samples at {source['rate_hz']:g} Hz"
    return f"scenario {source['scenario']}, seed {source['seed']}"


def stats_text(stats: dict) -> str:
    """The counters as JSON, one top-level key a line (about 3.6 KB: a file size limit of a few KiB
    that razor-log runs under, and so its razor-emu, still leaves room for them)."""
    return "{\n" + ",\n".join(f" {json.dumps(k)}: {json.dumps(v)}" for k, v in stats.items()) + "\n}\n"


class StatsFile:
    """--stats: the counters written on ``write``; a failed write (a full disk) is said once and
    kept in ``failed``, and the board goes on."""

    def __init__(self, path: str | None, emu: Emulator):
        self.path, self.emu = path, emu
        self.failed: OSError | None = None

    def write(self) -> None:
        if not self.path:
            return
        try:
            write_atomic(self.path, stats_text(self.emu.stats()))
        except OSError as exc:
            if self.failed is None:
                print(f"razor-emu: warning: cannot write {self.path}: {exc.strerror or exc}; "
                      "the board goes on without its counters", file=sys.stderr)
                self.failed = exc


def auto_link(args) -> str | None:
    """With unplug faults and no --link, a link in a new folder (the pty's name changes on every
    replug: the host is given a path that does not); the folder, to remove at exit."""
    if parse_faults(args.faults).unplug is None or args.link:
        return None
    folder = tempfile.mkdtemp(prefix="razor-emu-")
    args.link = os.path.join(folder, "ttyRAZOR0")
    return folder


def stop_on_signals() -> threading.Event:
    """An event that SIGINT and SIGTERM set."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def emu_main(argv=None) -> int:
    args = emu_parser().parse_args(argv)
    try:
        link_dir = auto_link(args)
        check_outputs([args.stats, args.nvm], inputs_of(args.replay))
        emu = build_emulator(args)
    except (RazorError, OSError) as exc:
        return _fail("razor-emu", str(exc))
    stop = stop_on_signals()
    stats = StatsFile(args.stats, emu)
    try:
        emu.start()
    except RazorError as exc:
        return _fail("razor-emu", str(exc))
    stats.write()  # before the port is announced: a host that reads it finds it there
    if stats.failed:
        emu.stop()
        return _fail("razor-emu", f"cannot write {args.stats}: {stats.failed.strerror or stats.failed}")
    print(emu.path, flush=True)
    print(f"razor-emu: {source_text(emu.source.describe())} at speed {args.speed}, "
          f"faults: {args.faults or 'none'}", file=sys.stderr)
    try:
        while not stop.wait(STATS_PERIOD_S) and emu.running:
            stats.write()
    finally:
        counters = emu.stop()
        stats.write()
        if link_dir:
            shutil.rmtree(link_dir, ignore_errors=True)
    if emu.error is not None:
        return _fail("razor-emu", f"emulator stopped: {emu.error}", 1)  # during the run: the shared list's 1
    print(f"razor-emu: {counters['samples_emitted']} samples emitted, {counters['samples_sent']} sent, "
          f"{counters['samples_dropped']['total']} dropped", file=sys.stderr)
    return 0


# --- razor-sim ----------------------------------------------------------------------------------

def sim_parser() -> argparse.ArgumentParser:
    ap = add_common(argparse.ArgumentParser(
        prog="razor-sim",
        description="Write a simulated recording with ground truth (ATT_POS_MOCAP) straight to a "
                    "tlog, with its manifest (NAME.json) describing the simulation."))
    which = ap.add_mutually_exclusive_group(required=True)
    which.add_argument("--scenario", metavar="SCENARIO",
                       help=f"the motion to simulate: {', '.join(SCENARIOS)}")
    which.add_argument("old_scenario", nargs="?", metavar="SCENARIO", help=argparse.SUPPRESS)
    ap.add_argument("--out", required=True, metavar="FILE.tlog",
                    help="the recording to write (its manifest beside it, FILE.json)")
    ap.add_argument("--force", action="store_true", help="replace the recording at --out if there is one")
    add_duration(ap, "the recording's length (default: the scenario's, 500 s for thesis)", deprecated_seconds="--duration")
    _add_sensor_options(ap)
    usage_requiring(ap, "--scenario SCENARIO")  # the group is required, not its one shown member
    return ap


def check_sim_out(out: str, force: bool, noise: str | None) -> None:
    """RazorError unless razor-sim may write the recording out (FILE.tlog) and its manifest."""
    folder = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(folder):
        raise RazorError(f"cannot write {out}: folder {folder} does not exist")
    if not out.endswith(".tlog"):
        raise RazorError(f"--out {out}: name it FILE.tlog (its manifest is FILE.json)")
    for path in (out, manifest_path(out)):
        if os.path.exists(path) and not os.path.islink(path) and not force:  # a link: check_outputs
            raise RazorError(f"{path} exists: give --force to replace the recording, or choose another --out")
    check_outputs([out, manifest_path(out)], inputs_of(noise), replace_recordings=force)


def sim_scenario(prog: str, args) -> str:
    """--scenario, or the positional scenario of before (deprecated, with its note)."""
    if args.old_scenario is None:
        return args.scenario
    deprecated(prog, f"the scenario as a positional argument ({args.old_scenario})", f"--scenario {args.old_scenario}")
    return args.old_scenario


def sim_main(argv=None) -> int:
    args = sim_parser().parse_args(argv)
    scenario = sim_scenario("razor-sim", args)
    try:
        check_sim_out(args.out, args.force, args.noise)
        check_scenario(scenario)
        rec = record(args.out, scenario, duration_of(args), seed=args.seed, params=_param_overrides(args),
                     sensor=args.sensor, **_model_options(args))
    except (RazorError, OSError) as exc:
        return _fail("razor-sim", str(exc))
    print(f"{args.out}: {len(rec)} samples, {rec.duration_s:.1f} s at {rec.rate_hz:g} Hz, "
          f"scenario {scenario}, seed {args.seed}")
    return 0
