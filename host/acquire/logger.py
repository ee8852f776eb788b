"""Crash-safe acquisition to tlog + manifest.

The reader thread (Link) hands every device message to the logger, which writes it to the tlog at
once (flushed at least every second, fsynced on a period), counts samples and their losses
(``Accounting``) and drops duplicates; the calling thread runs the session (handshake,
configuration, stream start and stop), rewrites the manifest atomically every few seconds, and
stops at the requested duration of device time, a signal or a write error. The manifest is
written before the tlog is created, so a recording always has one; a failed write (a full disk)
stops the run with a final manifest in space set aside at the start; ``resume=True`` carries a
recording on after a crash. The duration, the emulated clock, full disks and resuming in full:
docs/logging.md.
"""

from __future__ import annotations

import datetime as dt
import errno
import os
import resource
import shutil
import threading
import time
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from host.acquire.accounting import MAX_GAP_RECORDS, Accounting, LinkMarks
from host.acquire.link import Link
from host.acquire.session import DeviceSession, HandshakeError
from host.acquire.stream import link_health
from protocol import Recording, RazorError, files, outputs, params as param_table, read_index
from protocol.manifest import new_manifest, read_manifest, write_manifest
from protocol.recording import HIGHRES_IMU, unwrap_micros32
from protocol.resets import parse_reset_text
from protocol.tlog import TlogWriter, stamp, trim_truncated_tail

RECORD_BYTES = 8 + 12 + 63  # a tlog record of one HIGHRES_IMU, at most
RESERVE_BYTES = 512 * 1024  # set aside for the final manifest (its gap list is capped to fit)
QUIET_S = 0.3  # no sample for this long: the device's buffer is drained
STALL_S = 2.0  # no sample for this long with the port up: the stream is asked for again
STREAM_TRIES = 4  # times it is asked for, each pause twice the one before (1 s first); then the run stops
REPLUG_GRACE_S = 30.0  # an unplugged board is waited for the rest of the recording and this much more
DEVICE_TYPES = {"HEARTBEAT", "SYS_STATUS", "AUTOPILOT_VERSION", "PARAM_VALUE", "STATUSTEXT",
                "COMMAND_ACK", "TIMESYNC", "MESSAGE_INTERVAL"}


class _Stop(threading.Event):
    """stop_event, which wakes the run's loop at once."""

    def __init__(self, wake: threading.Event):
        super().__init__()
        self._wake = wake

    def set(self) -> None:
        super().set()
        self._wake.set()


class LoggerError(RazorError):
    """Output that cannot be written, a recording that cannot be resumed, too little disk."""


@dataclass(frozen=True)
class LogSettings:
    out_base: str  # PATH: writes PATH.tlog and PATH.json
    duration_s: float | None = None  # device time to log; None on resume (from the manifest)
    params: tuple = ()  # (name, value) pairs to set on the board
    flush_interval_s: float = 1.0
    fsync_interval_s: float = 5.0
    manifest_interval_s: float = 2.0
    handshake_timeout_s: float = 3.0
    resume: bool = False

    @property
    def tlog(self) -> str:
        return self.out_base + ".tlog"

    @property
    def manifest(self) -> str:
        return self.out_base + ".json"

    @property
    def reserve(self) -> str:
        folder, name = os.path.split(self.manifest)
        return os.path.join(folder, f".{name}.reserve")


def utc(t: float | None = None) -> str:
    return dt.datetime.fromtimestamp(time.time() if t is None else t, dt.timezone.utc).isoformat(
        timespec="milliseconds").replace("+00:00", "Z")


def out_base(path: str) -> str:
    """PATH, PATH.tlog or PATH.json -> PATH"""
    base, ext = os.path.splitext(path)
    return base if ext in (".tlog", ".json") else path


def abridged(manifest: dict, why: str) -> dict:
    """A manifest for the little room a file size limit leaves: its gaps counted in gaps_unlisted
    (the tlog's times show them again), the emulator's counters left out."""
    short = {key: value for key, value in manifest.items() if key != "emulator"}
    short.update(gaps=[], gaps_unlisted=manifest["gaps_unlisted"] + len(manifest["gaps"]),
                 abridged=f"without its gap list and the emulator's counters: the whole manifest "
                          f"could not be written ({why})")
    return short


def settings_entry(said: dict | None, params_set) -> dict:
    """The manifest's ``settings``: where the recorded values (``params``) came from. ``source``
    is ``flash`` (the board's stored settings), ``defaults`` (its firmware's, ``why``: no row,
    corrupt, other table, reset), ``host`` (set by PARAM_SET since they were loaded: by this
    logger, ``set_by_logger``, or a host before it), or null (the board does not say, and this
    logger set nothing); ``board`` is the board's own words."""
    set_by_logger = [name for name, _ in params_set]
    if said is None:
        source = "host" if set_by_logger else None
    else:
        source = "host" if said["set_by_host"] else said["from"]
    return {"source": source, "why": said["why"] if said else None, "board": said["text"] if said else None,
            "set_by_logger": set_by_logger}


def clock_note(source: dict | None) -> str | None:
    """Why the device clock is not comparable with the host's, or None: an emulated board at any
    speed but 1 runs that many times faster than real time, or as fast as the host reads."""
    if source is not None and source["kind"] == "emulator" and source["speed"] != "1":
        return f"emulated time at speed {source['speed']}: not comparable with the host clock"
    return None


def _size(n_bytes: float) -> str:
    return f"{n_bytes / 1e9:.2f} GB" if n_bytes >= 1e9 else f"{n_bytes / 1e6:.1f} MB"


def _duration(seconds: float) -> str:
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds:g} s"


class Logger:
    def __init__(self, url: str, settings: LogSettings, *, resolve=None, emulator=None,
                 device_alive=None, observer=None, notice=None, announce=None, source=None):
        self.url = url
        self.source = source  # what the manifest says the device is (razor-log's --resume reads it)
        self.clock_note = clock_note(source)
        self.notice = notice or (lambda text: None)  # one-line warnings for the user
        self.announce = announce or (lambda text: None)  # what was found, once
        self.observer = observer  # sees each sample written and each link event (razor-log --view)
        self.settings = settings
        self.resolve = resolve
        self.emulator = emulator  # a callable returning the emulator's counters, or None
        self.device_alive = device_alive  # a callable: True, or why the device is gone for good
        self._wake = threading.Event()  # the run's turn: a stop, a reconnect, a board's reset
        self.stop_event = _Stop(self._wake)
        self.stop_reason: str | None = None
        self.error: str | None = None
        self.writer: TlogWriter | None = None
        self.link: Link | None = None
        self.session: DeviceSession | None = None
        self.acc: Accounting | None = None
        self.accepting = False
        self._downtime_pending = False
        self._lock = threading.Lock()
        self._last_sample_wall = 0.0
        self.stale_discarded = 0
        self.observer_errors = 0
        self.info = None
        self.manifest: dict = {}  # the manifest on disk, as last written (or read to resume)
        self._starts_afresh = False  # resuming a recording killed before its tlog was created
        self.manifest_error: str | None = None  # why the final manifest could not be written
        self._prior = {"crc_errors": 0, "reconnects": 0, "gaps": [], "gaps_unlisted": 0, "sessions": []}
        self._counter_base: int | None = None
        self._reconnected = threading.Event()
        self._board_reset = threading.Event()  # the board restarted with the port open: stream again
        self._last_emitted: int | None = None  # its HEARTBEAT custom_mode, last seen
        self.board_resets: list = []  # the resets it reported during this run
        self.started_wall = time.time()
        self.params_to_set = settings.params
        self.session_start: str | None = None
        self.timesync: dict | None = None
        self.write_failed = False
        self.board_settings: dict | None = None  # where the board says its values came from
        self.param_changes: list = []  # the board's parameters changed during this run, by anyone
        self.param_changes_unlisted = 0  # beyond MAX_GAP_RECORDS of them, all runs together
        self._changes_said: set = set()  # the parameters whose change was said on stderr
        self._following = False  # the board's PARAM_VALUEs update the values in force
        self._stream_seen_off = False  # a HEARTBEAT said the board is not streaming
        self._stream_asked = False  # the stream was asked for and no sample has come since
        self._stream_tries = 0  # requests for the stream since the last sample
        self._next_stream_try = 0.0
        self._lock_fd: int | None = None  # the recording's lock (protocol.files.lock), while held
        self._gone_since: float | None = None  # when the port went away, while it is away

    # --- preparation ----------------------------------------------------------------------

    def _prepare_files(self) -> None:
        s = self.settings
        folder = os.path.dirname(os.path.abspath(s.tlog))
        if not os.path.isdir(folder):
            raise LoggerError(f"cannot write {s.tlog}: folder {folder} does not exist")
        # every file made beside the recording: none a link, none with a name too long
        files.check_names(s.tlog, s.manifest, s.reserve, files.lock_name(s.tlog),
                          files.replaced_names(s.manifest)[1], made_from=s.out_base)
        try:
            outputs.check_writable(s.tlog)
        except RazorError as exc:
            raise LoggerError(str(exc)) from None
        try:  # another writer, or --resume, is refused
            self._lock_fd = files.lock(s.tlog, "razor-log")
        except OSError as exc:
            raise LoggerError(f"cannot write {files.lock_name(s.tlog)}: {exc.strerror or exc}") from None
        if s.resume:
            self._load_for_resume()
        else:
            if os.path.exists(s.tlog):
                if self._complete():
                    raise LoggerError(f"{s.tlog} exists, a complete recording ({s.manifest} says so): "
                                      "choose another --out")
                raise LoggerError(f"{s.tlog} exists: continue it with --resume {s.out_base}, or choose "
                                  "another --out")
            if self._not_started():
                raise LoggerError(f"{s.manifest} exists, of a recording stopped before its tlog was "
                                  f"created: start it with --resume {s.out_base}, or choose another --out")
            if os.path.exists(s.manifest):
                raise LoggerError(f"{s.manifest} exists (and would be the new recording's manifest): "
                                  "choose another --out")
            need = s.duration_s * 1000 * RECORD_BYTES * 1.1 + RESERVE_BYTES  # at 1 kHz, the fastest
            free = shutil.disk_usage(folder).free
            if need > free:
                raise LoggerError(f"not enough disk: {_duration(s.duration_s)} may need up to "
                                  f"{_size(need)}, {_size(free)} free in {folder}")
        limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]  # each file's own: a smaller reserve
        reserve = RESERVE_BYTES if limit == resource.RLIM_INFINITY else min(RESERVE_BYTES, limit)
        try:  # room for the final manifest, whatever happens to the disk meanwhile
            self._release_reserve()  # one left by a run killed (kill -9): this one's anew
            with files.create(s.reserve) as f:
                f.write(bytes(reserve))
                os.fsync(f.fileno())
        except OSError as exc:
            self._release_reserve()
            raise LoggerError(f"not enough disk in {folder} for {s.manifest}: {exc.strerror or exc}") from None

    def _release_reserve(self) -> None:
        try:
            os.unlink(self.settings.reserve)
        except FileNotFoundError:
            pass

    def _not_started(self) -> bool:
        """Killed between the first manifest and the tlog's creation: a manifest of razor-log's
        that counted nothing (no accounting yet), and no tlog."""
        s = self.settings
        if os.path.exists(s.tlog) or not os.path.exists(s.manifest):
            return False
        try:
            manifest = read_manifest(s.manifest)
        except RazorError:
            return False
        return {"accounting", "requested_s"} <= manifest.keys() and manifest["accounting"] is None

    def _complete(self) -> bool:
        """The manifest beside the tlog says the recording is complete (it cannot be resumed)."""
        try:
            return bool(read_manifest(self.settings.manifest).get("complete"))
        except RazorError:
            return False  # none, or not readable: --resume says what then

    def _load_for_resume(self) -> None:
        s = self.settings
        self._starts_afresh = self._not_started()  # the tlog starts now, as a new recording's would
        if not os.path.exists(s.tlog) and not self._starts_afresh:
            raise LoggerError(f"cannot resume: {s.tlog} does not exist")
        if not os.path.exists(s.manifest):
            # killed before it was written (an older razor-log), or lost: the tlog says the rest
            if s.duration_s is None:
                raise LoggerError(f"cannot resume {s.tlog} without its manifest {s.manifest}: give the "
                                  "duration it was started with (--hours, --minutes or --seconds)")
            manifest = new_manifest(os.path.basename(s.tlog), utc(os.path.getmtime(s.tlog)),
                                    requested_s=s.duration_s, requested_params=self._recorded_params(),
                                    accounting=None)
        else:
            manifest = read_manifest(s.manifest)
        if manifest["complete"]:
            raise LoggerError(f"cannot resume: {s.manifest} says the recording is complete")
        if "accounting" not in manifest or "requested_s" not in manifest:
            raise LoggerError(f"cannot resume: {s.manifest} was not written by razor-log")
        trim_truncated_tail(s.tlog)
        self.manifest = manifest
        self._prior = {"crc_errors": manifest["crc_errors"], "reconnects": manifest["reconnects"],
                       "gaps": list(manifest["gaps"]), "gaps_unlisted": manifest.get("gaps_unlisted", 0),
                       "sessions": list(manifest.get("sessions", [])),
                       "board_resets": list(manifest.get("board_resets", [])),
                       "param_changes": list(manifest.get("param_changes", [])),
                       "param_changes_unlisted": manifest.get("param_changes_unlisted", 0)}
        self.params_to_set = tuple(tuple(p) for p in manifest.get("requested_params", ()))
        if manifest["accounting"] is not None:
            self._counter_base = manifest["accounting"].get("counter_base")
            self.acc = Accounting.from_state(manifest["accounting"], round(self.requested_s * 1e6))
            self._catch_up_from_tlog()
        # else: killed before its first sample was counted: the accounting is made from the tlog
        # once the board has said its rate (_start_session)

    def _recorded_params(self) -> list:
        """The settings a tlog was recorded with (its PARAM_VALUE records; the last of each
        counts), so that a resumed recording goes on with them."""
        try:
            recorded = Recording.from_tlog(self.settings.tlog, warn=False).meta.get("params", {})
        except RazorError:
            return []  # no sample yet: nothing to keep the same
        return [[name, recorded[name]] for name in ("IMU_ODR_HZ", "IMU_GYRO_FSR", "IMU_ACCEL_FSR")
                if name in recorded]

    def _catch_up_from_tlog(self) -> None:
        """Samples written after the manifest's last rewrite: count them from the tlog itself
        (sequence gaps from its frames' sequence numbers)."""
        empty = os.path.getsize(self.settings.tlog) == 0  # killed before its first record
        index = None if empty else read_index(self.settings.tlog, warn=False)
        rows = np.zeros(0, int) if empty else np.flatnonzero(index.msgid == HIGHRES_IMU)
        if rows.size:
            step = np.concatenate(([1], np.diff(index.seq.astype(np.int64)) & 0xFF))
            seq_lost = np.cumsum(np.where(step == 0, 0, step - 1))[rows]
            raw = index.payloads(rows, HIGHRES_IMU)["time_usec"].astype(np.int64)
            host = index.host_usec[rows].astype(np.int64)
            last_raw = self.acc.state()["last_raw"]
            hits = np.flatnonzero(raw == last_raw) if last_raw is not None else np.array([-1])
            start = int(hits[-1]) + 1 if hits.size else raw.size
            base = int(seq_lost[start - 1]) if start > 0 else 0
            self.acc.add_samples(raw[start:], host[start:], seq_lost[start:] - base,
                                 np.zeros(raw.size - start, np.int64))
        self.acc.new_link()

    # --- the reader thread's side ---------------------------------------------------------

    def _marks(self) -> LinkMarks:
        """The link's counters now (the end of a run: after the last sample)."""
        link = self.link
        return LinkMarks(seq_lost=link.decoder.stats.seq_lost, crc_errors=link.decoder.stats.crc_errors,
                         disconnects=len(link.counters.gaps))

    def _on_samples(self, samples) -> None:
        """A read's samples: accounted, the new ones written as they came (one write), then shown."""
        self._last_sample_wall = time.monotonic()
        self._stream_tries, self._next_stream_try = 0, 0.0
        self._stream_asked = False
        if not self.accepting or self.acc is None:  # no accounting before a resumed one knows the rate
            self.stale_discarded += len(samples)
            return
        if self.error:
            return  # nothing is recorded after a write failed: the run is over
        with self._lock:
            downtime, self._downtime_pending = self._downtime_pending, False
            new = self.acc.add_samples(samples.time_usec, np.full(len(samples), samples.host_usec),
                                       samples.seq_lost, samples.crc_errors, samples.disconnects,
                                       downtime=downtime)
            count = int(new.sum())
            if count:
                self._write_records(samples.records(new), count)
        if not self.stop_event.is_set() and self.acc.ended:
            self.stop_event.set()  # at once: what comes while the stream stops is past the end
        if self.observer is not None:
            for j in np.flatnonzero(new):
                self._notify("sample", samples.message(j), samples.host_usec)

    def _notify(self, what: str, *args) -> None:
        """Tell the observer, whose failures never touch the recording."""
        if self.observer is None:
            return
        try:
            getattr(self.observer, what)(*args)
        except Exception:
            self.observer_errors += 1

    def _on_other(self, msg, host_usec: int) -> None:
        if msg.get_type() in DEVICE_TYPES and msg.get_srcSystem() == self.session.target[0]:
            with self._lock:
                self._write(msg, host_usec)
                if msg.get_type() == "SYS_STATUS" and self.acc is not None and self.accepting:
                    self.acc.board_status(msg.errors_count2)
                if self.accepting and self.acc is not None:
                    self._watch_resets(msg, host_usec)
                    self._watch_stream(msg)
                if msg.get_type() == "PARAM_VALUE" and self._following:
                    self._follow_param(msg, host_usec)

    def _watch_stream(self, msg) -> None:
        """A HEARTBEAT saying the board is not streaming (STANDBY) while the recording runs: someone
        else turned the stream off; the run's loop asks for it again (_keep_streaming). Not one
        sent before the board took the logger's own request (no sample since it asked): on a
        resume that one would take the downtime's gap for a stream someone stopped."""
        if (msg.get_type() == "HEARTBEAT" and msg.system_status == mavlink.MAV_STATE_STANDBY
                and self._following and not self._stream_asked and not self.stop_event.is_set()):
            self._stream_seen_off = True
            self._wake.set()

    def _follow_param(self, msg, host_usec: int) -> None:
        """What the board reports wins: a parameter it says changed (by this logger, by another
        program, after a reset) is the value in force from here on, recorded with its time; a new
        IMU_ODR_HZ starts a rate segment in the accounting."""
        name, value = param_table.decode_param_id(msg.param_id), float(msg.param_value)
        previous = self.info.params.get(name)
        if previous is None or previous == value:
            return
        self.info.params[name] = value
        acc = self.acc
        if name == "IMU_ODR_HZ":
            acc.set_rate(int(round(1e6 / value)))
        if name not in self._changes_said:  # one line per parameter, however many changes
            self._changes_said.add(name)
            self.notice(f"the board's {name} is now {value:g} (was {previous:g}); recording with it "
                        "(each change in the manifest's param_changes)")
        if len(self._prior.get("param_changes", [])) + len(self.param_changes) >= MAX_GAP_RECORDS:
            self.param_changes_unlisted += 1  # a flood: the tlog has each PARAM_VALUE
            return
        self.param_changes.append({"name": name, "value": value, "previous": previous,
                                   "host": utc(host_usec * 1e-6),
                                   "device_s": None if acc.last_usec is None else acc.last_usec * 1e-6})

    def _watch_resets(self, msg, host_usec: int) -> None:
        """A board that restarted while the port stayed open says why (STATUSTEXT, protocol.resets),
        and its HEARTBEAT's count of samples emitted starts again: the accounting learns of the reset
        before the new run's first sample (which follows in the same stream), the stream is started
        again, and the end is no longer settled by the board's count (it started again)."""
        reset = parse_reset_text(msg.text) if msg.get_type() == "STATUSTEXT" else None
        restarted = False
        if msg.get_type() == "HEARTBEAT":
            emitted = int(msg.custom_mode)
            restarted = self._last_emitted is not None and emitted < self._last_emitted
            self._last_emitted = emitted
        if reset is not None:
            self.acc.board_reset(reset)
            self.board_resets.append({"host": utc(host_usec * 1e-6), **reset.as_dict()})
            self.notice(f"the board reset: {msg.text.rstrip(chr(0))}; streaming again")
        if restarted and reset is None:
            self.acc.board_restarted()
        if reset is not None or restarted:
            self._counter_base = None
            if not self.stop_event.is_set():
                self._board_reset.set()
                self._wake.set()

    def _write(self, msg, host_usec: int) -> None:
        self._write_records(stamp(host_usec) + bytes(msg.get_msgbuf()), 1)

    def _write_records(self, records, count: int) -> None:
        if self.writer is None or self.error:
            return
        try:
            self.writer.write_records(records, count)
        except OSError as exc:
            self._write_failed(exc)

    def _write_failed(self, exc: OSError, path: str | None = None) -> None:
        """A write failed (a full disk, a file size limit): stop at once, keeping what was written;
        what the tlog holds is then what was recorded (_settle_to_file)."""
        self.write_failed = True
        if self.error:
            return
        what = {errno.ENOSPC: "disk full", errno.EDQUOT: "disk full (quota)",
                errno.EFBIG: "disk full (file size limit)"}.get(exc.errno, "write error")
        self.stop_reason = f"{what}: {exc.strerror or exc}"
        self.error = f"{what}: cannot write {path or self.settings.tlog}: {exc.strerror or exc}"
        self.stop_event.set()

    def _flush(self) -> None:
        """After each chunk read from the port: hand the records to the OS, so that a crash of
        this process loses at most the chunk it was decoding."""
        with self._lock:
            if self.writer is not None and not self.error:
                try:
                    self.writer.flush()
                except OSError as exc:
                    self._write_failed(exc)

    def _on_state(self, connected: bool, gap) -> None:
        if connected:
            self._reconnected.set()
            self._wake.set()
        self._notify("link_state", connected)

    # --- the run --------------------------------------------------------------------------

    def run(self, progress=None) -> dict:
        """Log until done, signalled (``stop_event``) or failed. Returns the final manifest.
        Raises LoggerError, LinkError or HandshakeError before anything is recorded. The recording
        is locked from the start (another writer or --resume is refused) until ``release``, which
        the caller calls when it is done with the manifest (razor-log amends it after the run)."""
        try:
            return self._run(progress)
        except BaseException:
            self.release()
            raise

    def release(self) -> None:
        """Let go of the recording's lock."""
        if self._lock_fd is not None:
            files.unlock(self.settings.tlog, self._lock_fd)
            self._lock_fd = None

    def _run(self, progress) -> dict:
        s = self.settings
        self._prepare_files()
        self.accepting = s.resume  # a resumed recording takes every sample that comes
        self._downtime_pending = s.resume
        self.link = Link(self.url, resolve=self.resolve, on_state=self._on_state,
                         on_chunk_end=self._flush)
        self.session = DeviceSession(self.link, on_samples=self._on_samples, on_other=self._on_other)
        created = not s.resume
        try:
            if not os.path.exists(s.manifest):  # before the tlog: never a tlog without a manifest
                first = self.manifest or self._first_manifest()  # (or the one rebuilt to resume)
                write_manifest(s.manifest, first)
                self.manifest = first
            self.writer = TlogWriter(s.tlog, append=s.resume, flush_interval_s=s.flush_interval_s,
                                     fsync_interval_s=s.fsync_interval_s)
        except OSError as exc:
            self._release_reserve()
            if created and os.path.exists(s.manifest):
                os.unlink(s.manifest)
            raise LoggerError(f"cannot write {s.tlog}: {exc.strerror or exc}") from None
        try:
            self.link.open()
            self._start_session()
        except BaseException:
            self.link.close()  # the reader thread first: it writes to the tlog
            self.writer.close()
            self._release_reserve()
            if created and (self.acc is None or self.acc.received == 0):
                os.unlink(s.tlog)  # nothing was recorded
                os.unlink(s.manifest)
            raise
        self.session_start = utc()
        self._write_manifest()
        last_manifest = time.monotonic()
        try:
            while not self.stop_event.is_set():
                self._wake.wait(0.2)
                self._wake.clear()
                if self.stop_event.is_set():
                    break
                alive = True if self.device_alive is None else self.device_alive()
                if alive is not True:
                    self.error = str(alive)
                    self.stop_reason = f"device lost: {alive}"
                    break
                if self._reconnected.is_set():
                    self._reconnected.clear()
                    self._restart_stream()
                if self._board_reset.is_set():
                    self._board_reset.clear()
                    self._restart_stream(self._board_reset)
                self._keep_streaming()
                self._wait_for_the_board()
                if time.monotonic() - last_manifest >= s.manifest_interval_s:
                    self._write_manifest()
                    last_manifest = time.monotonic()
                if progress is not None:
                    progress(self.snapshot())
            if self.stop_reason is None and self.acc.ended:
                self.stop_reason = "finished"
        finally:
            self._finish()
        if progress is not None:
            progress(self.snapshot(), final=True)
        return self.manifest

    def _first_manifest(self) -> dict:
        """What a recording's manifest says before its first sample."""
        s = self.settings
        return new_manifest(os.path.basename(s.tlog), utc(), requested_s=s.duration_s,
                            requested_params=[list(p) for p in self.params_to_set], accounting=None,
                            source=self.source,
                            sessions=[{"start_utc": utc(), "stop_utc": None, "stop_reason": None,
                                       "port": self.url, "timesync": None}])

    def _start_session(self) -> None:
        s, sess = self.settings, self.session
        self.info = sess.handshake(timeout=s.handshake_timeout_s)
        if self.info.missing:
            self.notice(f"{self.info.missing_line()}; recording without it")
        if s.resume and self.manifest["device"].get("uid") not in (None, self.info.uid):
            raise LoggerError(f"{self.url}: this board (uid {self.info.uid}) is not the one "
                              f"{s.tlog} was recorded from (uid {self.manifest['device']['uid']})")
        if not s.resume or self._starts_afresh:
            # whoever streamed before us left samples that belong to no recording: stop, drain
            sess.set_stream(-1)
            self._drain()
        for name, value in self.params_to_set:
            sess.set_param(name, value)
        if self.params_to_set:
            self.info.params = sess.fetch_params()
        try:
            self.board_settings = sess.settings()
        except HandshakeError:  # the recording does not depend on it: said as unknown
            self.board_settings = None
        self.announce(f"{self.url}: {self.info.firmware()}, board uid {self.info.uid:016x}, "
                      f"{self.info.params.get('IMU_ODR_HZ', 0):g} Hz; logging to {s.tlog}")
        self.timesync = None if self.clock_note else sess.timesync()
        counter = self._emitted_counter()
        rate = self.info.params.get("IMU_ODR_HZ", 100.0)
        period = int(round(1e6 / rate))  # nominal: the accounting measures the chip's own
        if self.acc is None:
            self.acc = Accounting(period_usec=period, duration_usec=round(self.requested_s * 1e6))
            self._counter_base = counter
            if s.resume and not self._starts_afresh:
                self._counter_base = None  # what the board emitted before is not known
                self._catch_up_from_tlog()
        else:
            if period != self.acc.period_usec:
                raise LoggerError(f"cannot resume: the board now runs at {rate:g} Hz, the recording "
                                  f"at {1e6 / self.acc.period_usec:g} Hz")
            expected = self.acc.received + self.acc.lost_total
            if counter is None or self._counter_base is None or (counter - self._counter_base) % 2**32 < expected:
                self._counter_base = None  # the board restarted meanwhile: no exact total
        self.acc.board_status(sess.sys_status().errors_count2)  # its count before our stream
        self.accepting = True
        self._following = True
        self._stream_asked = True
        sess.set_stream(0)
        self._last_sample_wall = time.monotonic()

    def _drain(self) -> None:
        """Wait until the device's buffer is empty (no sample for QUIET_S). What comes meanwhile
        is logged when accepting (a resumed recording, the end of a run: up to the recording's
        end), else discarded as stale (left by whoever streamed before us)."""
        self._last_sample_wall = time.monotonic()
        end = time.monotonic() + 10.0
        while time.monotonic() - self._last_sample_wall < QUIET_S and time.monotonic() < end:
            time.sleep(0.05)

    def _emitted_counter(self) -> int | None:
        """Samples emitted since boot, from a HEARTBEAT asked for now (custom_mode)."""
        hb = self.session.heartbeat_now(2.5)
        return None if hb is None else int(hb.custom_mode)

    def _restart_stream(self, retry: threading.Event | None = None) -> None:
        """After a reconnect or a reset: the board may have restarted; configuration and stream
        again, its values read again first (a restart loads them from its flash or defaults, and
        says nothing: the PARAM_VALUEs are followed as any)."""
        try:
            self.session.fetch_params()
        except HandshakeError:
            pass  # said again by the echoes of what is set, or the next time
        self._stream_asked = True
        if self.session.restream(self.params_to_set):
            self._last_sample_wall = time.monotonic()
        else:
            (retry or self._reconnected).set()  # try again next turn

    def _wait_for_the_board(self) -> None:
        """An unplugged board is waited for as long as the rest of the recording would take (on its
        clock, at the most) and REPLUG_GRACE_S more; a board gone longer cannot end the recording,
        and the run stops with one line and a manifest that says so."""
        now = time.monotonic()
        if self.link.connected or self.acc.duration_usec is None:
            self._gone_since = None
            return
        if self._gone_since is None:
            self._gone_since = now
            return
        waited, left = now - self._gone_since, self.acc.left_s
        if waited > left + REPLUG_GRACE_S:
            self.stop_reason = f"board gone: unplugged for {waited:.0f} s"
            self.error = (f"the board has been gone {waited:.0f} s, longer than the {left:.0f} s left of "
                          f"the recording and {REPLUG_GRACE_S:.0f} s more")
            self.stop_event.set()

    def _keep_streaming(self) -> None:
        """A stream that stopped while the board lives (its HEARTBEAT says it is not streaming,
        or no sample came for STALL_S with the port up) is asked for again, STREAM_TRIES times at
        most, each pause twice the one before; past that, the run stops with one line. A stream
        that was off (not a board that was slow) loses its gap as ``stream_stopped``."""
        now = time.monotonic()
        quiet = now - self._last_sample_wall
        stalled = quiet > max(STALL_S, 10e-6 * self.acc.period_usec)  # ten periods, at the slowest rates
        if not self.link.connected or not (self._stream_seen_off or stalled) or now < self._next_stream_try:
            return
        if self._stream_tries >= STREAM_TRIES:
            why = "its HEARTBEAT says it is not streaming" if self._stream_seen_off else "it sends nothing"
            self.stop_reason = f"stream stopped: no sample for {quiet:.0f} s ({why})"
            self.error = (f"the board stopped streaming: no sample for {quiet:.0f} s after asking for it "
                          f"{STREAM_TRIES} times ({why})")
            self.stop_event.set()
            return
        self._next_stream_try = now + 2.0 ** self._stream_tries
        self._stream_tries += 1
        if self._stream_seen_off:
            with self._lock:
                self.acc.stream_off()
            self.notice("the board's stream was turned off (by another program?); asking for it again")
        self._stream_seen_off = False
        try:
            self.session.set_stream(0)
        except HandshakeError:
            pass  # counted as a try: the board may be busy, or gone quiet

    @property
    def requested_s(self) -> float:
        """Device time to log: as given, else (resuming) as the recording was started with."""
        return self.settings.duration_s if self.settings.duration_s is not None else self.manifest["requested_s"]

    def _finish(self) -> None:
        sess = self.session
        try:
            if self.link.connected and not self.error:
                sess.set_stream(-1)
                self._drain()
                counter = self._emitted_counter()
                if counter is not None and self._counter_base is not None:
                    self.acc.settle((counter - self._counter_base) % 2**32, self._marks())
                status = sess.sys_status()  # its count of what its sensor skipped, to the end
                with self._lock:
                    self.acc.board_status(status.errors_count2)
        except HandshakeError:
            pass
        finally:
            self.accepting = False
            self.link.close()
            with self._lock:
                try:
                    self.writer.close()
                except OSError as exc:
                    self._write_failed(exc)
            if self.write_failed:  # a record may be torn: only a failed write leaves one
                try:
                    trim_truncated_tail(self.settings.tlog)
                except OSError:
                    pass  # the index below reads what is whole
                self._settle_to_file()
            if self.stop_reason is None:
                self.stop_reason = "stopped"
            self._release_reserve()  # the final manifest goes into the space it held
            self._write_manifest(final=True)

    def _settle_to_file(self) -> None:
        """After a failed write: what the tlog holds is what was recorded; the samples received
        but not written are lost, not_written."""
        path = self.settings.tlog
        try:
            index = read_index(path, warn=False) if os.path.getsize(path) else None
        except (OSError, RazorError):
            index = None
        rows = np.flatnonzero(index.msgid == HIGHRES_IMU) if index is not None else np.zeros(0, int)
        acc = self.acc
        lost = acc.received - rows.size
        if lost > 0:
            acc.lost["not_written"] += lost
            acc.received = rows.size
        acc.first_usec = acc.last_usec = None
        if rows.size:
            t, _ = unwrap_micros32(index.payloads(rows, HIGHRES_IMU)["time_usec"].astype(np.int64))
            acc.first_usec, acc.last_usec = int(t[0]), int(t[-1])

    # --- reporting ------------------------------------------------------------------------

    def snapshot(self) -> dict:
        acc, link = self.acc, self.link
        folder = os.path.dirname(os.path.abspath(self.settings.tlog))
        return {
            "elapsed_s": time.time() - self.started_wall, "logged_s": acc.logged_s,
            "remaining_s": max(0.0, self.requested_s - acc.logged_s), "requested_s": self.requested_s,
            "samples": acc.received, "lost": acc.lost_total,
            "rate_hz": 1e6 / acc.period_usec,
            "crc_errors": link.decoder.stats.crc_errors + self._prior["crc_errors"],
            "reconnects": link.counters.reconnects + self._prior["reconnects"],
            "connected": link.connected,
            "file_bytes": os.path.getsize(self.settings.tlog) if os.path.exists(self.settings.tlog) else 0,
            "free_bytes": shutil.disk_usage(folder).free,
        }

    def health(self) -> dict:
        """The link's health in the live viewer's terms."""
        return link_health(self.acc, self.link, self._prior["crc_errors"], self._prior["reconnects"])

    def _write_manifest(self, final: bool = False) -> None:
        """A failure stops the run, the previous manifest staying as it was; the final manifest
        that cannot be written whole is written abridged, or not at all (``manifest_error``)."""
        path = self.settings.manifest
        manifest = self._manifest(final)
        try:
            write_manifest(path, manifest)
        except OSError as exc:
            self._write_failed(exc, path)
            if not final:
                return
            manifest = abridged(self._manifest(final), exc.strerror or str(exc))  # anew: with the error
            try:
                write_manifest(path, manifest, indent=None)
            except OSError as again:
                self.manifest_error = again.strerror or str(again)
                return
        self.manifest = manifest

    def amend_manifest(self, **fields) -> None:
        """Add what is known only after the run (the emulator's last counters) to the manifest
        written at its end, where that was written whole; else, or where this cannot be
        written, the manifest stays as it is."""
        if self.manifest_error or "abridged" in self.manifest:
            return
        try:
            write_manifest(self.settings.manifest, {**self.manifest, **fields})
        except OSError:
            return
        self.manifest.update(fields)

    def _manifest(self, final: bool) -> dict:
        acc, link, s = self.acc, self.link, self.settings
        gaps = list(self._prior["gaps"])
        for g in link.counters.gaps:
            gaps.append({"start": utc(g.start), "end": utc(g.end) if g.end else None,
                         "cause": "disconnected"})
        for g in acc.gaps:
            entry = dict(g)
            start, end = entry.pop("start_host_usec"), entry.pop("end_host_usec")
            entry["start"] = utc(start * 1e-6) if start is not None else None
            entry["end"] = utc(end * 1e-6)
            gaps.append(entry)
        unlisted = self._prior["gaps_unlisted"] + acc.gaps_unlisted + max(0, len(gaps) - MAX_GAP_RECORDS)
        session = {"start_utc": (self.session_start or utc()), "stop_utc": utc() if final else None,
                   "stop_reason": self.stop_reason if final else None, "port": self.url,
                   "timesync": self.timesync}
        manifest = new_manifest(
            os.path.basename(s.tlog), self.manifest.get("start_utc", (self.session_start or utc())),
            complete=bool(final and self.stop_reason == "finished" and not self.error),
            stop_reason=self.stop_reason if final else None,
            stop_utc=utc() if final else None,
            device=self.info.as_dict() if self.info else self.manifest.get("device", {}),
            params=self.info.params if self.info else self.manifest.get("params", {}),
            samples_received=acc.received,
            samples_lost={"total": acc.lost_total, **acc.lost},
            crc_errors=link.decoder.stats.crc_errors + self._prior["crc_errors"],
            reconnects=link.counters.reconnects + self._prior["reconnects"],
            gaps=gaps[:MAX_GAP_RECORDS],
            clock={**acc.clock(), "timesync": self.timesync},
            source=self.source, sessions=self._prior["sessions"] + [session],
        )
        if self.clock_note:
            manifest["clock"].update(device_rate_ppm=None, note=self.clock_note)
        manifest.update({
            "requested_s": self.requested_s, "requested_params": [list(p) for p in self.params_to_set],
            "rate_hz": 1e6 / acc.period_usec,
            "logged_s": acc.logged_s,
            "gaps_unlisted": unlisted,
            "duplicates": acc.duplicates, "time_wraps": acc.time_wraps,
            "device_reboots": acc.reboots, "stale_discarded": self.stale_discarded,
            "board_resets": self._prior.get("board_resets", []) + self.board_resets,
            "param_changes": self._prior.get("param_changes", []) + self.param_changes,
            "param_changes_unlisted": self._prior.get("param_changes_unlisted", 0) + self.param_changes_unlisted,
            "after_end_discarded": acc.after_end,
            "link": link.decoder.stats.as_dict(),
            "accounting": {**acc.state(), "counter_base": self._counter_base},
        })
        if self.info is not None:
            manifest["settings"] = settings_entry(self.board_settings, self.params_to_set)
        if self.error:
            manifest["error"] = self.error
        if self.emulator is not None:
            emu = self.emulator()
            if emu is not None:
                manifest["emulator"] = emu
        return manifest
