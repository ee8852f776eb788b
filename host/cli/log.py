"""razor-log: acquire from a Razor M0 or the emulator to PATH.tlog + PATH.json.

    razor-log [--port PORT | --emulate SCENARIO] (--hours H | --minutes M | --seconds S)
              [--rate HZ] [--gyro-fsr DPS] [--accel-fsr G] [--speed X] [--faults SPEC]
              [--out PATH] [--resume PATH]

Durations are of device time (with ``--emulate --speed 100``, seven hours of data take 4.2
minutes). Exit codes: 0 finished, 1 stopped by an error during the run (the manifest says why; all
data written is intact), 2 bad input (one line, nothing recorded), 130 / 143 stopped by SIGINT /
SIGTERM (the recording is kept, ``complete`` false).
"""

from __future__ import annotations

import argparse
import ctypes
import datetime as dt
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import serial.tools.list_ports

from host.acquire.link import LinkError
from host.acquire.logger import Logger, LoggerError, LogSettings, out_base
from host.acquire.session import HandshakeError
from protocol import RazorError, params as param_table
from protocol.manifest import read_manifest, write_manifest

RAZOR_VID, RAZOR_PID, BOOTLOADER_PID = 0x1B4F, 0x9D0F, 0x9D0E
PROG = "razor-log"


def fail(message: str, code: int = 2) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return code


def find_razor() -> tuple[str, str | None]:
    """The port of the Razor on USB (VID:PID 1B4F:9D0F) and its serial number."""
    ports = list(serial.tools.list_ports.comports())
    boards = [p for p in ports if (p.vid, p.pid) == (RAZOR_VID, RAZOR_PID)]
    if boards:
        return boards[0].device, boards[0].serial_number
    loader = [p for p in ports if (p.vid, p.pid) == (RAZOR_VID, BOOTLOADER_PID)]
    if loader:
        raise RazorError(f"a Razor is in its bootloader on {loader[0].device} (1B4F:9D0E): "
                         "press reset once (or flash the firmware), then try again")
    raise RazorError("no Razor found on USB (1B4F:9D0F); connect one, give --port PORT, "
                     "or try --emulate stationary")


def resolver(serial_number: str | None):
    """Re-find the board by its USB serial number after a replug (its port name may change)."""
    def resolve():
        for p in serial.tools.list_ports.comports():
            if (p.vid, p.pid) == (RAZOR_VID, RAZOR_PID) and (serial_number is None
                                                              or p.serial_number == serial_number):
                return p.device
        return None
    return resolve


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 2)[2])
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--port", help="serial port or pyserial URL (default: find the Razor on USB)")
    src.add_argument("--emulate", metavar="SCENARIO",
                     help="run the emulated board (razor-emu) as the device: stationary, thesis, "
                          "heading-wrap, vehicle")
    dur = ap.add_mutually_exclusive_group()
    dur.add_argument("--hours", type=float)
    dur.add_argument("--minutes", type=float)
    dur.add_argument("--seconds", type=float)
    ap.add_argument("--rate", type=float, help="output data rate to set, Hz")
    ap.add_argument("--gyro-fsr", type=float, metavar="DPS", help="gyro full scale to set, deg/s")
    ap.add_argument("--accel-fsr", type=float, metavar="G", help="accelerometer full scale to set, g")
    ap.add_argument("--speed", default=None, help="with --emulate: time factor or 'max' (default 1)")
    ap.add_argument("--faults", default=None, metavar="SPEC", help="with --emulate: faults to inject")
    ap.add_argument("--seed", type=int, default=0, help="with --emulate: random seed")
    ap.add_argument("--out", metavar="PATH", help="writes PATH.tlog and PATH.json "
                                                  "(default razor-YYYYMMDD-HHMMSS here)")
    ap.add_argument("--resume", metavar="PATH", help="continue the recording PATH after a crash")
    ap.add_argument("--fsync-interval", type=float, default=5.0, metavar="S",
                    help="force data to disk at least this often (default 5 s)")
    return ap


class EmulatorProcess:
    """razor-emu as a child process (the device side is never imported by the host); it dies
    with the logger, and its counters are read from its --stats file."""

    def __init__(self, scenario, speed, faults, seed, uptime_s=0.0):
        self.dir = tempfile.mkdtemp(prefix="razor-log-emu-")
        self.link = os.path.join(self.dir, "ttyRAZOR0")
        self.stats_path = os.path.join(self.dir, "stats.json")
        argv = [sys.executable, "-m", "firmware_emu", "--sim", scenario, "--speed", speed or "1",
                "--seed", str(seed), "--link", self.link, "--stats", self.stats_path,
                "--uptime", f"{uptime_s:.6f}"]
        if faults:
            argv += ["--faults", faults]
        self.stderr_path = os.path.join(self.dir, "stderr.txt")
        with open(self.stderr_path, "w") as err:  # a file, not a pipe nobody drains
            self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, text=True,
                                         preexec_fn=_die_with_parent)
        first = self.proc.stdout.readline().strip()
        if not first:
            self.proc.wait()
            message = self.last_error() or "razor-emu did not start"
            shutil.rmtree(self.dir, ignore_errors=True)
            raise RazorError(message)
        self.port = first

    def last_error(self) -> str | None:
        try:
            lines = open(self.stderr_path).read().strip().splitlines()
        except OSError:
            return None
        chosen = [l for l in lines if "error:" in l] or lines
        return chosen[-1].replace("razor-emu: error: ", "") if chosen else None

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stats(self):
        try:
            with open(self.stats_path) as f:
                return json.load(f)
        except (OSError, ValueError):
            return None

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        stats = self.stats()
        shutil.rmtree(self.dir, ignore_errors=True)
        return stats


def _die_with_parent():
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _emulated_uptime(base: str, speed: str | None) -> float:
    """Resuming with --emulate: the emulated board died with the crashed logger; a new one starts
    where its clock would be now, as a board that kept running (its samples meanwhile are lost)."""
    try:
        acc = read_manifest(base + ".json").get("accounting", {})
    except RazorError:
        return 0.0  # the logger's own resume check will say what is wrong
    if acc.get("last_usec") is None or acc.get("last_host_usec") is None:
        return 0.0
    factor = 1.0 if speed in (None, "max") else float(speed)
    return acc["last_usec"] * 1e-6 + max(0.0, time.time() - acc["last_host_usec"] * 1e-6) * factor


def _duration(args) -> float | None:
    for value, unit in ((args.hours, 3600.0), (args.minutes, 60.0), (args.seconds, 1.0)):
        if value is not None:
            if not value > 0:
                raise RazorError("the duration must be positive")
            return value * unit
    return None


def _params(args) -> tuple:
    pairs = []
    for name, value in (("IMU_ODR_HZ", args.rate), ("IMU_GYRO_FSR", args.gyro_fsr),
                        ("IMU_ACCEL_FSR", args.accel_fsr)):
        if value is not None:
            pairs.append((name, param_table.get(name).validate(value)))
    return tuple(pairs)


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a file size limit is an error, not a kill
    try:
        duration = _duration(args)
        if args.resume:
            if duration is not None or args.rate or args.gyro_fsr or args.accel_fsr:
                raise RazorError("--resume continues with the duration and settings the recording was "
                                 "started with; give no --hours/--minutes/--seconds/--rate/--*-fsr")
            base = out_base(args.resume)
        else:
            if duration is None:
                raise RazorError("give a duration: --hours H, --minutes M or --seconds S")
            base = out_base(args.out or dt.datetime.now().strftime("razor-%Y%m%d-%H%M%S"))
        if (args.speed or args.faults) and not args.emulate:
            raise RazorError("--speed and --faults are for --emulate")
        settings = LogSettings(out_base=base, duration_s=duration, params=_params(args),
                               fsync_interval_s=args.fsync_interval, resume=bool(args.resume))
        emulator = resolve = None
        if args.emulate:
            emulator = EmulatorProcess(args.emulate, args.speed, args.faults, args.seed,
                                       _emulated_uptime(base, args.speed) if args.resume else 0.0)
            port = emulator.port
        elif args.port:
            port = args.port
        else:
            port, serial_number = find_razor()
            resolve = resolver(serial_number)
    except RazorError as exc:
        return fail(str(exc))

    logger = Logger(port, settings, resolve=resolve, emulator=emulator.stats if emulator else None,
                    device_alive=(lambda: emulator.alive() or f"the emulator stopped: {emulator.last_error()}")
                    if emulator else None)
    signals = {signal.SIGINT: "interrupted by SIGINT", signal.SIGTERM: "terminated by SIGTERM"}
    got = []

    def on_signal(signum, frame):
        got.append(signum)
        logger.stop_reason = signals[signum]
        logger.stop_event.set()

    for signum in signals:
        signal.signal(signum, on_signal)
    progress = Progress(sys.stderr)
    try:
        print(f"{PROG}: logging {port} to {settings.tlog}", file=sys.stderr)
        manifest = logger.run(progress=progress)
    except (LoggerError, LinkError, HandshakeError, RazorError) as exc:
        return fail(str(exc))
    finally:
        progress.close()
        if emulator is not None:
            stats = emulator.stop()
            if stats is not None and logger.manifest:
                logger.manifest["emulator"] = stats
                write_manifest(settings.manifest, logger.manifest)
    lost = manifest["samples_lost"]
    print(f"{settings.tlog}: {manifest['samples_received']} samples, {lost['total']} lost "
          f"({', '.join(f'{k} {v}' for k, v in lost.items() if k != 'total' and v)}"
          f"{'' if lost['total'] else 'none'}), complete: {str(manifest['complete']).lower()}, "
          f"stop: {manifest['stop_reason']}")
    if logger.error:
        return fail(f"{logger.error}; data written so far is intact", 1)
    if got:
        return 128 + got[0]
    return 0


class Progress:
    """A live panel on a terminal (rich), plain lines every 10 s otherwise."""

    PLAIN_PERIOD_S = 10.0

    def __init__(self, stream):
        self.stream = stream
        self.live = None
        self._last = -1e9
        if stream.isatty():
            from rich.console import Console
            from rich.live import Live
            self.live = Live(console=Console(file=stream), refresh_per_second=4, transient=False)
            self.live.start()

    def __call__(self, snap: dict, final: bool = False) -> None:
        if self.live is not None:
            self.live.update(self._table(snap))
            return
        now = time.monotonic()
        if final or now - self._last >= self.PLAIN_PERIOD_S:
            self._last = now
            print(self._line(snap), file=self.stream, flush=True)

    @staticmethod
    def _hms(seconds: float) -> str:
        seconds = int(seconds)
        return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"

    def _line(self, s: dict) -> str:
        return (f"{PROG}: logged {self._hms(s['logged_s'])} of {self._hms(s['requested_s'])}, "
                f"{s['samples']} samples, {s['lost']} lost, {s['crc_errors']} CRC errors, "
                f"{s['reconnects']} reconnects, {s['file_bytes'] / 1e6:.1f} MB, "
                f"{s['free_bytes'] / 1e9:.1f} GB free{'' if s['connected'] else ', DISCONNECTED'}")

    def _table(self, s: dict):
        from rich.table import Table
        t = Table(title=f"{PROG}", show_header=False, box=None)
        rate = s["samples"] / s["elapsed_s"] if s["elapsed_s"] > 0 else 0
        for k, v in (("device time logged", f"{self._hms(s['logged_s'])} of {self._hms(s['requested_s'])}"),
                     ("remaining", self._hms(s["remaining_s"])),
                     ("wall time", self._hms(s["elapsed_s"])),
                     ("samples", f"{s['samples']:,} ({rate:,.0f}/s, board at {s['rate_hz']:g} Hz)"),
                     ("samples lost", f"{s['lost']:,}"), ("CRC errors", f"{s['crc_errors']:,}"),
                     ("reconnects", f"{s['reconnects']}" + ("" if s["connected"] else "  [red]disconnected[/red]")),
                     ("file", f"{s['file_bytes'] / 1e6:,.1f} MB"), ("free disk", f"{s['free_bytes'] / 1e9:,.1f} GB")):
            t.add_row(k, v)
        return t

    def close(self) -> None:
        if self.live is not None:
            self.live.stop()
