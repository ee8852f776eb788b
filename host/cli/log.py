"""razor-log: acquire from a Razor M0 or the emulator to PATH.tlog + PATH.json.

    razor-log [--port PORT | --scenario SCENARIO] (--hours H | --minutes M | --seconds S)
              [--rate HZ] [--gyro-fsr DPS] [--accel-fsr G] [--speed X] [--faults SPEC]
              [--nvm FILE] [--out PATH] [--resume PATH] [--view [--params P.toml] [--filter NAME]]

With --view the samples also go to the rerun viewer (razor-view's live display, the filter on every
sample; without a display, to PATH.rrd); the recording never waits for the viewer and does not
depend on it. Durations are of device time, and exact: ``--seconds 2`` at 100 Hz is 200 samples,
received or lost (with ``--scenario thesis --speed 100``, seven hours of data take 4.2 minutes). A run
stopped by an error or a signal keeps its recording, whole to its last record, and its manifest says
why (``complete`` false). --resume PATH goes on from the device the recording was made
from (its manifest's ``source``): the emulator with the same scenario, speed, faults, seed and flash
row file, or a board (by --port, or found on USB); a --port or --scenario given must agree. The
manifest's ``settings`` says whether the recorded parameters came from the board's flash, its
defaults, or a host.
"""

from __future__ import annotations

import argparse
import datetime as dt
import math
import os
import signal
import sys
import time
from functools import partial

from host.acquire.board import find_razor, resolver
from host.acquire.emulated import EmulatorProcess
from host.acquire.link import LinkError
from host.acquire.logger import Logger, LoggerError, LogSettings, out_base
from host.acquire.session import HandshakeError
import host.ahrs
from host.ahrs import FILTER_NAMES
from host.cli.helptext import doc_parser
from protocol import RazorError, Recording, params as param_table
from protocol.manifest import read_manifest
from protocol.programs import SCENARIO_NAMES, Deprecated, add_duration, duration_of, end_now, note, warning

PROG = "razor-log"
_note = partial(note, PROG)
_warn = partial(warning, PROG)


def fail(message: str, code: int = 2) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return code


def parser() -> argparse.ArgumentParser:
    ap = doc_parser(PROG, __doc__)
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--port", help="serial port or pyserial URL (default: find the Razor on USB)")
    src.add_argument("--scenario", dest="emulate", metavar="SCENARIO",
                     help=f"run the emulated board (razor-emu) as the device, with this motion: {', '.join(SCENARIO_NAMES)}")
    src.add_argument("--emulate", dest="emulate", metavar="SCENARIO", action=Deprecated, use="--scenario")
    add_duration(ap, "record this much device time")
    ap.add_argument("--rate", type=float, help="output data rate to set, Hz")
    ap.add_argument("--gyro-fsr", type=float, metavar="DPS", help="gyro full scale to set, deg/s")
    ap.add_argument("--accel-fsr", type=float, metavar="G", help="accelerometer full scale to set, g")
    ap.add_argument("--speed", default=None, help="with --scenario: time factor or 'max' (default 1)")
    ap.add_argument("--faults", default=None, metavar="SPEC", help="with --scenario: faults to inject")
    ap.add_argument("--seed", type=int, default=None, help="with --scenario: random seed (default 0)")
    ap.add_argument("--chip-ppm", type=float, default=None, metavar="PPM",
                    help="with --scenario: the MPU-9250's sample clock against the board's crystal, ppm "
                         "(default: razor-emu's, a chip 0.18 %% slow; a real one is within +-1 %%)")
    ap.add_argument("--nvm", metavar="FILE",
                    help="with --scenario: the emulated board's flash row, where it keeps its stored "
                         "parameters, read from and written to FILE (razor-emu --nvm)")
    ap.add_argument("--out", metavar="PATH", help="writes PATH.tlog and PATH.json "
                                                  "(default razor-YYYYMMDD-HHMMSS here)")
    ap.add_argument("--resume", metavar="PATH", help="continue the recording PATH after a crash")
    ap.add_argument("--view", action="store_true",
                    help="also stream to the rerun viewer while logging (as razor-view does)")
    ap.add_argument("--params", metavar="P.toml", help="with --view: the filter's settings")
    ap.add_argument("--filter", choices=FILTER_NAMES,
                    help="with --view: the filter (default mekf, or the filter whose settings --params holds)")
    ap.add_argument("--fsync-interval", type=float, default=5.0, metavar="S",
                    help="force data to disk at least this often (default 5 s)")
    return ap


EMULATOR_DEFAULTS = {"speed": "1", "faults": None, "seed": 0, "chip_ppm": None, "nvm": None}  # None: razor-emu's own


def _recorded(base: str) -> dict:
    """The manifest of the recording to resume, validated (one line naming a bad field, before
    anything starts), or {} when there is none (the logger's own resume check says what then)."""
    if not os.path.exists(base + ".json"):
        return {}
    return read_manifest(base + ".json")


def _speed(text: str | None) -> str | None:
    """--speed written one way ('20' for 20.0), so that a recording's and a given one compare."""
    if text in (None, "max"):
        return text
    try:
        return f"{float(text):g}"
    except ValueError:
        raise RazorError(f"--speed {text}: not a number or 'max'") from None


def _describe(source: dict) -> str:
    if source["kind"] == "board":
        return "a board (by --port or found on USB)"
    faults = f" --faults {source['faults']}" if source["faults"] else ""
    chip = f" --chip-ppm {source['chip_ppm']:g}" if source.get("chip_ppm") is not None else ""
    nvm = f" --nvm {source['nvm']}" if source.get("nvm") else ""
    return f"--scenario {source['scenario']} --speed {source['speed']}{faults} --seed {source['seed']}{chip}{nvm}"


def _source(args, recorded: dict | None, manifest: str) -> dict:
    """The device to log from, as the manifest records it: a board, or the emulator with its
    options. Resuming a recording whose manifest records one (recorded), what is not given is the
    recording's, and what is given must agree with it."""
    if recorded is not None and recorded.get("kind") == "emulator" and "chip_ppm" not in recorded:
        recorded = {**recorded, "chip_ppm": 0.0}  # recorded before the chips had clocks of their own
    if args.emulate:
        given = {"kind": "emulator", "scenario": args.emulate, "speed": _speed(args.speed),
                 "faults": args.faults or None, "seed": args.seed, "chip_ppm": args.chip_ppm,
                 "nvm": os.path.abspath(args.nvm) if args.nvm else None}
    elif args.port or recorded is None:
        given = {"kind": "board"}
    else:
        return recorded
    fill = recorded if recorded is not None and recorded["kind"] == given["kind"] else EMULATOR_DEFAULTS
    source = {**given, **{key: fill.get(key) for key, value in given.items() if value is None}}
    if source.get("nvm", 0) is None:
        del source["nvm"]  # no flash row file: the emulator's row is forgotten, as before there was one
    if recorded is not None and source != recorded:
        raise RazorError(f"{manifest} records {_describe(recorded)}, not {_describe(source)}: resume "
                         "with the same, or with neither --port nor --scenario")
    return source


def _emulated_uptime(base: str, recorded: dict, speed: str) -> tuple[float, float | None]:
    """Resuming with the emulator: the emulated board died with the crashed logger; a new one
    goes on where its clock would be, as a board that kept running (its samples meanwhile are
    lost): its clock (s) at a host Unix time (s), from which razor-emu runs it on to its own
    start (--uptime-at). The last sample is the manifest's, or the tlog's when the manifest has
    none; its time is the board's own clock (``last_raw``), not the recording's (which goes on
    across a reboot)."""
    last = None
    acc = recorded.get("accounting") or {}
    board_usec = acc.get("last_raw", acc.get("last_usec"))
    if board_usec is not None and acc.get("last_host_usec") is not None:
        last = board_usec, acc["last_host_usec"]
    if last is None:
        try:
            rec = Recording.from_tlog(base + ".tlog", warn=False)
            last = int(rec.time_usec[-1]), int(rec.host_usec[-1])
        except RazorError:
            return 0.0, None  # nothing recorded yet (the logger's own resume check says what is wrong)
    now = time.time()
    factor = 1.0 if speed == "max" else float(speed)
    return last[0] * 1e-6 + max(0.0, now - last[1] * 1e-6) * factor, now


def _fsync_interval(value: float) -> float:
    if not (math.isfinite(value) and value > 0):
        raise RazorError(f"--fsync-interval {value:g}: give a positive number of seconds")
    return value


def _resumable(base: str) -> None:
    """RazorError where there is nothing to resume at base: no tlog and no manifest."""
    if os.path.lexists(base + ".tlog") or os.path.lexists(base + ".json"):
        return
    if os.path.lexists(LogSettings(out_base=base).reserve):  # the logger's first file
        why = ("it was stopped before its manifest was written, so nothing was recorded; start it "
               f"again with --out {base}")
    else:
        why = f"check the name, or start a recording with --out {base}"
    raise RazorError(f"cannot resume {base}: {base}.json does not exist, nor {base}.tlog: {why}")


def _params(args) -> tuple:
    pairs = []
    for name, value in (("IMU_ODR_HZ", args.rate), ("IMU_GYRO_FSR", args.gyro_fsr),
                        ("IMU_ACCEL_FSR", args.accel_fsr)):
        if value is not None:
            pairs.append((name, param_table.get(name).validate(value)))
    return tuple(pairs)


def start_view(args, base: str, emulator):
    """razor-view's live display as the logger's observer (imported only with --view)."""
    global _viewed
    _viewed = True
    from host.ahrs import filter_named
    from host.ahrs.site import Site, emulator_site, filter_settings
    from host.view import scene
    from host.view.live import LiveView
    from host.view.sink import open_sink

    name = filter_named(args.filter, args.params)
    module = host.ahrs.FILTERS[name]
    fs = filter_settings(module, args.params, None,
                         emulator_site(emulator.stats()) if emulator else Site(), _note,
                         "the emulated board")
    module.compile_seconds("step")
    sink = open_sink("spawn", None, base + ".rrd", live=True, recording_name=os.path.basename(base))
    if sink.note:
        print(f"{PROG}: {sink.note}", file=sys.stderr)
    scene.setup(sink.stream, truth=False)
    return LiveView(sink.stream, lambda: module.online(fs)).start()


def log_settings(args) -> LogSettings:
    """The recording to make, or to resume, from the command line; RazorError for options that
    do not go together."""
    duration = duration_of(args)
    fsync_interval = _fsync_interval(args.fsync_interval)
    if args.resume:
        base = out_base(args.resume)
        _resumable(base)
        if args.rate or args.gyro_fsr or args.accel_fsr or (
                duration is not None and os.path.exists(base + ".json")):
            raise RazorError("--resume continues with the duration and settings the recording was "
                             "started with; give no --hours/--minutes/--seconds/--rate/--*-fsr")
    else:
        if duration is None:
            raise RazorError("give a duration: --hours H, --minutes M or --seconds S")
        base = out_base(args.out or dt.datetime.now().strftime("razor-%Y%m%d-%H%M%S"))
    if (args.speed or args.faults or args.seed is not None or args.chip_ppm is not None) and not args.emulate:
        raise RazorError("--speed, --faults, --seed and --chip-ppm are for --scenario")
    if args.nvm and not args.emulate:
        raise RazorError("--nvm is for --scenario (a board keeps its own flash)")
    return LogSettings(out_base=base, duration_s=duration, params=_params(args),
                       fsync_interval_s=fsync_interval, resume=bool(args.resume))


def open_device(args, settings: LogSettings):
    """The device to log from: its port, its source (as the manifest records it), the emulator
    when it is one (started here) and, for a board found on USB, the resolver that finds it again."""
    base = settings.out_base
    recorded = _recorded(base) if args.resume else {}
    source = _source(args, recorded.get("source"), settings.manifest)
    if source["kind"] == "emulator":
        uptime, at = _emulated_uptime(base, recorded, source["speed"]) if args.resume else (0.0, None)
        emulator = EmulatorProcess(source["scenario"], source["speed"], source["faults"], source["seed"],
                                   uptime, uptime_at=at, chip_ppm=source.get("chip_ppm"), nvm=source.get("nvm"))
        return emulator.port, source, emulator, None
    if args.port:
        return args.port, source, None, None
    port, serial_number = find_razor()
    return port, source, None, resolver(serial_number)


def new_logger(port: str, settings: LogSettings, source: dict, resolve, emulator, view) -> Logger:
    """The logger, its notices and announcements printed, the emulator's counters and health
    watched, the viewer shown the logger's health."""
    logger = Logger(port, settings, source=source, resolve=resolve,
                    emulator=emulator.stats if emulator else None,
                    device_alive=(lambda: emulator.alive() or f"the emulator stopped: {emulator.last_error()}")
                    if emulator else None, observer=view,
                    notice=_warn,
                    announce=lambda text: print(f"{PROG}: {text}", file=sys.stderr))
    if view is not None:
        view.health = logger.health
    return logger


def stop_on_signals(logger: Logger) -> list:
    """SIGINT and SIGTERM stop the logger, saying why; the signals received, in order."""
    signals = {signal.SIGINT: "interrupted by SIGINT", signal.SIGTERM: "terminated by SIGTERM"}
    got = []

    def on_signal(signum, frame):
        got.append(signum)
        logger.stop_reason = signals[signum]
        logger.stop_event.set()

    for signum in signals:
        signal.signal(signum, on_signal)
    return got


def close_devices(view, emulator) -> dict | None:
    """The viewer flushed and stopped, the emulator stopped; its final counters (None: no emulator)."""
    if view is not None:
        view.stop()
        view.stream.flush()
    return emulator.stop() if emulator is not None else None


def finish(logger: Logger, settings: LogSettings, manifest: dict, got: list) -> int:
    """The recording's line, and the exit code: 1 for an error during the run, 128 + the signal
    that stopped it, else 0."""
    if logger.manifest_error:  # the previous manifest stays: this line says what there is instead
        return fail(f"{logger.error}; {settings.tlog} holds {logger.acc.received} samples, whole to its "
                    f"last record, but {settings.manifest} could not be updated ({logger.manifest_error}): "
                    f"it still says {manifest['samples_received']} samples", 1)
    lost = manifest["samples_lost"]
    print(f"{settings.tlog}: {manifest['samples_received']} samples, {lost['total']} lost "
          f"({', '.join(f'{k} {v}' for k, v in lost.items() if k != 'total' and v)}"
          f"{'' if lost['total'] else 'none'}), complete: {str(manifest['complete']).lower()}, "
          f"stop: {manifest['stop_reason']}")
    if logger.error:
        short = f"; {settings.manifest} written {manifest['abridged']}" if "abridged" in manifest else ""
        return fail(f"{logger.error}; data written so far is intact{short}", 1)
    if got:
        return 128 + got[0]
    return 0


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a file size limit is an error, not a kill
    emulator = view = None
    try:
        settings = log_settings(args)
        port, source, emulator, resolve = open_device(args, settings)
        if (args.params or args.filter) and not args.view:
            raise RazorError("--params and --filter are for --view")
        view = start_view(args, settings.out_base, emulator) if args.view else None
    except RazorError as exc:
        if emulator is not None:
            emulator.stop()
        return fail(str(exc))
    logger = new_logger(port, settings, source, resolve, emulator, view)
    got = stop_on_signals(logger)
    progress = Progress(sys.stderr)
    try:
        manifest = logger.run(progress=progress)
    except (LoggerError, LinkError, HandshakeError, RazorError) as exc:
        return fail(str(exc))
    finally:
        progress.close()
        stats = close_devices(view, emulator)
    if stats is not None:
        logger.amend_manifest(emulator=stats)
    logger.release()
    return finish(logger, settings, manifest, got)


_viewed = False  # a live display was started (its viewer's exit handlers must run)


def run() -> None:
    """The razor-log program: ``main``, then the process ends at once, everything written (the
    tlog closed, the manifest on disk, the emulator ended, the last line said): the interpreter's
    teardown (numba's and LLVM's modules) would take most of a second more. With --view it ends
    as any program does, its viewer's exit handlers run."""
    code = main()
    if _viewed:
        raise SystemExit(code)
    end_now(code)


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
        seconds = int(round(seconds))  # (a recording of whole samples ends within a period of its request)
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
