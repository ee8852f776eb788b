"""razor-view: live attitude in the rerun viewer, from a board, the emulator or a recording.

    razor-view (--port PORT | --scenario SCENARIO | REC.tlog) [--params P.toml] [--filter NAME]
               [--save OUT.rrd | --serve [--bind ADDR]] [--hours H | --minutes M | --seconds S]
               [--rate HZ] [--speed X] [--faults SPEC] [--declination DEG] [--draw-hz HZ] [--stats OUT.json]

With no source it looks for a Razor on USB. The filter runs on every sample. By default the rerun
viewer is spawned (without a display, or without the viewer binary, the data goes to an .rrd file,
beside the recording, and the program says where); --serve serves the web viewer (ports 9090 and
9876) to this machine only, or on --bind's address (0.0.0.0: every interface, for other
machines); --save writes an .rrd and opens nothing. Live runs go on until Ctrl-C or the duration
(--hours, --minutes or --seconds: wall time); a recording is played whole, or its first part of that
duration (device time, as razor-log's durations are). A lost port is shown as a disconnect and the
view carries on when it returns; a device lost for good ends it with exit code 1.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
import os
import signal
import sys
import threading
import time
from functools import partial

import numpy as np

from host.acquire.board import find_razor, resolver
from host.acquire.emulated import EmulatorProcess
from host.acquire.link import LinkError
from host.acquire.session import HandshakeError
from host.acquire.stream import LiveStream
import host.ahrs
from host.ahrs import FILTER_HELP, FILTER_NAMES, filter_named
from host.ahrs.site import Site, emulator_site, load_recording, recording_site, with_site
from host.cli.helptext import doc_parser
from host.view import scene
from host.view.live import LiveView
from host.view.sink import check_writable, open_sink
from protocol import RazorError, params as param_table
from protocol.manifest import json_finite, manifest_path, read_manifest, write_atomic
from protocol.outputs import check_outputs, inputs_of
from protocol.programs import SCENARIO_NAMES, Deprecated, add_duration, duration_of, end_now, note, warning
from protocol.recording import MAG_FIELDS, MAG_UNITS

PROG = "razor-view"


_note = partial(note, PROG)
_warn = partial(warning, PROG)


def parser() -> argparse.ArgumentParser:
    ap = doc_parser(PROG, __doc__)
    ap.add_argument("recording", nargs="?", metavar="REC.tlog", help="play a recording")
    ap.add_argument("--port", help="serial port or pyserial URL of a board")
    ap.add_argument("--scenario", dest="emulate", metavar="SCENARIO",
                    help=f"the emulated board, live, with this motion: {', '.join(SCENARIO_NAMES)}")
    ap.add_argument("--emulate", dest="emulate", metavar="SCENARIO", action=Deprecated, use="--scenario")
    ap.add_argument("--params", metavar="P.toml", help="filter settings (default: the filter's defaults)")
    ap.add_argument("--filter", choices=FILTER_NAMES, help=FILTER_HELP)
    out = ap.add_mutually_exclusive_group()
    out.add_argument("--save", metavar="OUT.rrd", help="write an .rrd instead of opening a viewer")
    out.add_argument("--serve", action="store_true",
                     help="serve the web viewer (ports 9090 and 9876), to this machine only unless --bind")
    ap.add_argument("--bind", metavar="ADDR",
                    help="with --serve: the address to serve on (default 127.0.0.1, this machine only; "
                         "0.0.0.0 for every interface)")
    add_duration(ap, "live: stop after this much wall time; a recording: its first part of this much device time")
    ap.add_argument("--rate", type=float, help="live: output data rate to set on the board, Hz")
    ap.add_argument("--speed", default=None, help="with --scenario: time factor, or 'max' for as fast as the viewer "
                                                       "reads (default 1, real time)")
    ap.add_argument("--faults", default=None, metavar="SPEC", help="with --scenario: faults to inject")
    ap.add_argument("--seed", type=int, default=0, help="with --scenario: random seed")
    ap.add_argument("--declination", type=float, metavar="DEG",
                    help="magnetic declination, degrees east of true north")
    ap.add_argument("--draw-hz", type=float, default=50.0, metavar="HZ",
                    help="live: redraw the 3D board at most this often (default 50; every series "
                         "gets every sample)")
    ap.add_argument("--stats", metavar="OUT.json", help="write the run's counters and latencies as JSON")
    return ap


def _fallback_path(recording: str | None) -> str:
    """Where the data goes without a viewer: beside the recording (in the current folder when
    that one cannot be written), or, live, razor-view-DATE.rrd in the current folder."""
    if recording:
        beside = os.path.splitext(recording)[0] + ".rrd"
        return beside if os.access(os.path.dirname(os.path.abspath(beside)), os.W_OK) else os.path.basename(beside)
    return dt.datetime.now().strftime("razor-view-%Y%m%d-%H%M%S.rrd")


def _sink(args, live: bool, name: str):
    mode = "save" if args.save else "serve" if args.serve else "spawn"
    sink = open_sink(mode, args.save, _fallback_path(args.recording), live=live, recording_name=name,
                     bind=args.bind or "127.0.0.1")
    if sink.note:
        print(f"{PROG}: {sink.note}", file=sys.stderr)
    elif sink.kind == "web":
        print(f"{PROG}: web viewer at {sink.where}", file=sys.stderr)
        if not ipaddress.ip_address(args.bind or "127.0.0.1").is_loopback:
            print(f"{PROG}: warning: serving on {args.bind}: whoever reaches this machine on ports 9090 "
                  "and 9876 can watch", file=sys.stderr)
    return sink


def _site_settings(args, module, settings, site: Site, note, where: str):
    """settings with the site of the source (``with_site``), and what they are said through note:
    once the source is open, so that an error about the input comes first, and alone."""
    if not args.params:
        note(f"no --params: {module.Settings.DEFAULTS}")
    return with_site(settings, args.params, args.declination, site, note, where)


def _check_args(args) -> None:
    sources = [s for s in (args.recording, args.port, args.emulate) if s]
    if len(sources) > 1:
        raise RazorError("give one source: --port PORT, --scenario SCENARIO or REC.tlog")
    if (args.speed or args.faults) and not args.emulate:
        raise RazorError("--speed and --faults are for --scenario")
    if args.recording and args.rate:
        raise RazorError("--rate sets a live board's rate; a recording plays at its own")
    args.duration_s = duration_of(args)
    if not args.draw_hz > 0:
        raise RazorError("--draw-hz must be positive")
    if args.bind is not None and not args.serve:
        raise RazorError("--bind is for --serve")
    if args.bind is not None:
        try:
            ipaddress.ip_address(args.bind)
        except ValueError:
            raise RazorError(f"--bind {args.bind}: give an IP address (127.0.0.1, 0.0.0.0, ...)") from None
    check_outputs([args.save, args.stats], inputs_of(args.recording, args.params))
    if args.save:
        check_writable(args.save)
    if args.stats and not os.path.isdir(os.path.dirname(os.path.abspath(args.stats))):
        raise RazorError(f"cannot write {args.stats}: its folder does not exist")
    if args.params and not os.path.isfile(args.params):
        raise RazorError(f"--params {args.params}: no such file")


# --- a recording ----------------------------------------------------------------------------

def link_columns(rec, manifest: dict | None) -> tuple[np.ndarray, dict]:
    """Link health over a recording, once a second: the sample rate and the samples missing so
    far (gaps in device time); the manifest's CRC errors and reconnects as totals."""
    t = rec.t_s
    if len(rec) < 2:
        return t[:0], {}
    period = float(np.median(np.diff(rec.time_usec))) * 1e-6
    missing = np.maximum(np.rint(np.diff(t) / period) - 1, 0)
    lost = np.concatenate(([0.0], np.cumsum(missing)))
    edges = np.arange(t[0], t[-1] + 1.0, 1.0)
    start, end = np.searchsorted(t, edges[:-1]), np.searchsorted(t, edges[1:])
    keep = end > start  # seconds with samples
    start, end = start[keep], end[keep]
    at = end - 1  # each second's last sample
    cols = {"rate_hz": (end - start).astype(np.float64), "samples_lost": lost[at]}
    if manifest:
        for key in ("crc_errors", "reconnects"):
            if isinstance(manifest.get(key), int):
                cols[key] = np.full(at.size, float(manifest[key]))
    return t[at], cols


def play(args, module, settings) -> int:
    rec = load_recording(args.recording, _warn)
    if len(rec) == 0:
        raise RazorError(f"{args.recording}: no IMU samples to show")
    settings = _site_settings(args, module, settings, recording_site(args.recording, rec), _note, "the recording")
    if args.duration_s is not None:
        rec = rec[rec.t_s - rec.t_s[0] < args.duration_s]  # N seconds: N x rate samples, as razor-log's
    est = module.run(rec, settings)
    try:
        manifest = read_manifest(manifest_path(args.recording))
    except RazorError:
        manifest = None
    sink = _sink(args, live=False, name=os.path.basename(args.recording))
    started = time.perf_counter()
    stream = sink.stream
    scene.setup(stream, truth=rec.has_truth)
    mag = rec.mag * MAG_UNITS[rec.mag_unit]
    scene.log_block(stream, scene.Block(rec.t_s, rec.gyro, rec.accel, mag, rec.fresh(MAG_FIELDS), est.q,
                                        est.bias, est.nis, truth_q=rec.truth_q if rec.has_truth else None))
    t_link, cols = link_columns(rec, manifest)
    scene.log_link_columns(stream, t_link, cols)
    if manifest:
        lost = manifest.get("samples_lost", {})
        scene.log_event(stream, rec.t_s[0], f"recording: {manifest.get('samples_received')} samples, "
                        f"{lost.get('total', 0)} lost ({', '.join(f'{k} {v}' for k, v in lost.items() if k != 'total' and v) or 'none'}), "
                        f"{manifest.get('crc_errors', 0)} CRC errors, {manifest.get('reconnects', 0)} reconnects")
    stream.flush()
    logged_s = time.perf_counter() - started
    print(f"{args.recording}: {len(rec):,} samples ({rec.duration_s:.1f} s), {args.filter} filter on "
          f"every one in {est.elapsed_s * 1e3:.0f} ms, logged in {logged_s:.2f} s to {sink.where}")
    _write_stats(args, {"source": os.path.abspath(args.recording), "samples": len(rec),
                        "processed": len(rec), "filter_s": est.elapsed_s, "logged_s": logged_s,
                        "sink": sink.kind, "where": sink.where})
    if sink.kind == "web":
        _serve_until_interrupted(sink)
        # the server is ended and everything written: rerun's own exit handler can wait without
        # end on its client of the server that is gone (seen once in five Ctrl-Cs), so end here
        end_now(0)
    if sink.kind == "file":
        stream.disconnect()
    return 0


def _serve_until_interrupted(sink) -> None:
    """Serve until Ctrl-C or SIGTERM (or until the server is ended from outside); the server ends
    with it. The handlers are set here, as the live view sets them: a SIGINT its parent left
    ignored (a shell's background job, a test runner's worker) would otherwise never end it."""
    stop = threading.Event()
    previous = {signum: signal.signal(signum, lambda *_: stop.set()) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        print(f"{PROG}: serving; Ctrl-C to stop", file=sys.stderr)
        while sink.server.poll() is None and not stop.wait(0.5):
            pass
        if not stop.is_set():
            print(f"{PROG}: the rerun server ended (exit code {sink.server.returncode})", file=sys.stderr)
    finally:
        sink.close()
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _write_stats(args, stats: dict) -> None:
    if args.stats:
        write_atomic(args.stats, json.dumps(json_finite(stats), indent=1) + "\n")


# --- live -----------------------------------------------------------------------------------

def latency_summary(latency_s: np.ndarray) -> dict:
    if latency_s.size == 0:
        return {}
    p = np.percentile(latency_s, [50, 90, 99, 100]) * 1e3
    return {"p50_ms": p[0], "p90_ms": p[1], "p99_ms": p[2], "max_ms": p[3], "samples": int(latency_s.size)}


def live(args, module, settings) -> int:
    params = ()
    if args.rate is not None:
        params = (("IMU_ODR_HZ", param_table.get("IMU_ODR_HZ").validate(args.rate)),)
    emulator = resolve = None
    site, where = Site(), "the board"
    if args.emulate:
        emulator = EmulatorProcess(args.emulate, args.speed, args.faults, args.seed)
        port = emulator.port
        site, where = emulator_site(emulator.stats()), "the emulated board"
    elif args.port:
        port = args.port
    else:
        port, serial_number = find_razor()
        resolve = resolver(serial_number)
    notes = []  # said once the board answers
    settings = _site_settings(args, module, settings, site, notes.append, where)

    stop = threading.Event()
    reason = []

    def on_signal(signum, frame):
        reason.append("interrupted")
        stop.set()

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, on_signal)
    try:
        compile_s = module.compile_seconds("step")  # before the stream: no sample waits for it
        if compile_s > 0.5:
            notes.append(f"filter compiled in {compile_s:.1f} s")
        sink = _sink(args, live=True, name=f"{args.emulate or port} (live)")
        view = LiveView(sink.stream, lambda: module.online(settings), draw_hz=args.draw_hz)
        stream = LiveStream(port, view, params=params, resolve=resolve)
        view.health = stream.health
        scene.setup(sink.stream, truth=False)
        view.start()
        info = stream.start()
        for text in notes:
            _note(text)
        if info.missing:
            print(f"{PROG}: warning: {info.missing_line()}; heading without it", file=sys.stderr)
        rate = info.params.get("IMU_ODR_HZ")
        print(f"{PROG}: {port}: board uid {info.uid:016x} at {rate:g} Hz, {args.filter} filter on every "
              f"sample, to {sink.where}; Ctrl-C to stop", file=sys.stderr)
        started = time.monotonic()
        cpu0 = time.process_time()
        code = 0
        while not stop.wait(0.2):
            stream.poll()
            if args.duration_s is not None and time.monotonic() - started >= args.duration_s:
                break
            if emulator is not None and not emulator.alive():
                print(f"{PROG}: error: the emulator stopped: {emulator.last_error()}", file=sys.stderr)
                code = 1
                break
        wall = time.monotonic() - started
        stream.stop()
        cpu = time.process_time() - cpu0
        view.stop()
    finally:
        if emulator is not None:
            emulator.stop()
    health = stream.health()
    lat = latency_summary(view.latency_s())
    sink.stream.flush()
    lost = health["lost_by_cause"]
    print(f"{port}: {health['samples']:,} samples, {view.processed:,} through the filter, "
          f"{health['samples_lost']} lost ({', '.join(f'{k} {v}' for k, v in lost.items() if v) or 'none'}), "
          f"{health['crc_errors']} CRC errors, {health['reconnects']} reconnects; arrival to logged "
          + (f"p50 {lat['p50_ms']:.1f} ms, p99 {lat['p99_ms']:.1f} ms; " if lat else "")
          + f"{100 * cpu / wall if wall > 0 else 0:.0f} % of one core; to {sink.where}")
    if view.errors:
        print(f"{PROG}: warning: the viewer had {len(view.errors)} errors, first: {view.errors[0]}",
              file=sys.stderr)
    _write_stats(args, {"source": args.emulate or port, "wall_s": wall, "cpu_s": cpu,
                        "cpu_share_of_one_core": cpu / wall if wall > 0 else None,
                        "viewer_thread_cpu_s": view.cpu_s, "rate_hz": rate, **health,
                        "processed": view.processed, "dropped_by_viewer": view.dropped,
                        "filter_restarts": view.filter_restarts, "latency": lat,
                        "viewer_errors": view.errors, "sink": sink.kind, "where": sink.where})
    if sink.kind == "web" and code == 0 and not reason:
        _serve_until_interrupted(sink)
    if sink.kind == "file":
        sink.stream.disconnect()
    return code


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        _check_args(args)
        args.filter = filter_named(args.filter, args.params)
        module = host.ahrs.FILTERS[args.filter]
        # read now (a bad file stops before any source opens); with the source's site once it is open
        settings = module.read_settings(args.params) if args.params else module.Settings()
        return play(args, module, settings) if args.recording else live(args, module, settings)
    except (RazorError, LinkError, HandshakeError, OSError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
