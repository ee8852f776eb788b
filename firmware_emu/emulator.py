"""The emulated board behind a pty: the C firmware on the emulated hardware, a sample source, faults,
paced at a speed factor.

Device time follows the wall clock times ``speed`` (and a crystal error in ppm), so 7 hours can be
emulated in minutes; with ``speed="max"`` it advances only as fast as the host drains the port, so
nothing is dropped for speed (only by stalls and unplugs). Every sample the firmware's stream
selects ends in exactly one counter, so tests can reconcile what the host received:

    samples_emitted = samples_sent + samples_damaged + samples_dropped.total + samples_pending

``samples_emitted`` is the firmware's own count (its HEARTBEAT ``custom_mode``); ``samples_sent``
counts HIGHRES_IMU frames written to the pty whole and undamaged (less those still unread in it
when it was unplugged, which count as dropped, disconnected); ``samples_damaged`` those hit by an
injected byte fault, or cut by a reset of the board's USB device (lost to the host's CRC check
or resync); ``samples_dropped`` those never written: ``overflow`` (the firmware's transmit ring,
the host not reading), ``disconnected`` (the ring overflowing while unplugged, what the USB side
and the pty held when the cable went, and the frame the board gave up half sent), ``reboot`` (in
the ring or the board's USB queue when the MCU restarted), ``sensor`` (the firmware skipped them:
a failed I2C read or a FIFO overflow); ``samples_pending`` those still in the ring, the board's
USB queue or the USB buffers.
"""

from __future__ import annotations

import dataclasses
import math
import select
import sys
import threading
import time
import traceback
from contextlib import contextmanager

import numpy as np


from firmware_emu.board import BACKLOG_SAMPLES, DEFAULT_SERIAL, Board
from firmware_emu.faults import FaultInjector, FaultSpec, parse_faults
from firmware_emu.native import BACKLOG
from firmware_emu.nvm import NvmFile
from firmware_emu.stock import StockBoard
from firmware_emu.transport import PtyPort
from protocol import StreamDecoder
from protocol.recording import HIGHRES_IMU

WRITE_CHUNK = 16 * 1024
MAX_STEP_USEC = 2_000_000  # device time advanced per loop turn at most
UNPLUG_MIN_WALL_S = 0.1  # an unplug lasts at least this long in wall time, whatever the speed
TICK_S = (0.004, 0.02)  # shortest and longest wait of the loop (samples go out in small batches)
HOST_BACKLOG = 1 << 30  # at a set speed, a run hands over only when the host's USB buffers fill
SENT_KEPT = 4096  # ends of written frames kept: more than a pty holds unread
# At --speed max the board runs on while the pty is full, its frames queued for the pty (a thread
# of their own writes them as it takes them): the host's buffers of the USB model (emu_hw.h
# EMU_USB_HOST_BYTES, 64 KiB while its program reads) less what a run of the board hands over at
# most (EMU_USB_HANDOVER, 16 KiB) hold them
QUEUE_BYTES = 48 * 1024
SWITCH_INTERVAL_S = 1e-4  # the GIL handed to the writer thread within this (sys.setswitchinterval)
_NO_ENDS = np.zeros(0, np.int64)


def parse_speed(speed) -> float:
    """A speed factor > 0, or "max" (math.inf)."""
    if isinstance(speed, str):
        if speed.strip().lower() == "max":
            return math.inf
        try:
            speed = float(speed)
        except ValueError:
            raise ValueError(f"speed {speed!r} is not a number or 'max'") from None
    speed = float(speed)
    if not speed > 0:
        raise ValueError(f"speed must be positive or 'max', not {speed:g}")
    return speed


class Emulator:
    def __init__(self, source, *, speed=1.0, faults: FaultSpec | str | None = None, seed: int = 0,
                 link: str | None = None, params: dict | None = None, clock_ppm: float = 0.0,
                 serial: bytes = DEFAULT_SERIAL, uptime_s: float = 0.0, uptime_at: float | None = None,
                 stream_on_boot: bool = False,
                 firmware: str = "razor", chip_ppm: float | None = None, mag_ppm: float | None = None,
                 nvm: str | None = None):
        """clock_ppm: the MCU crystal against the host's clock; chip_ppm, mag_ppm: the MPU-9250's
        and AK8963's sample clocks against the MCU's crystal (default: the board's, see
        firmware_emu.board.Board); nvm: a file that keeps the board's settings row in flash across
        emulated power cycles (firmware_emu.nvm; created erased where there is none); uptime_at:
        the host's Unix time at which the board's clock read uptime_s, and it has run on since (at a
        set speed): its time when the loop starts is where a board that kept running would be."""
        self.speed = parse_speed(speed)
        self.clock_ppm = clock_ppm
        # uptime_s at the host's time uptime_at: the board ran on since (at a set speed), so it
        # starts where it is now, and the loop starts where it is then (_ran_on)
        self._anchor = (uptime_at, uptime_s * 1e6) if uptime_at is not None and math.isfinite(self.speed) else None
        if self._anchor is not None:
            uptime_s = self._ran_on() * 1e-6
        self.fault_spec = faults if isinstance(faults, FaultSpec) else parse_faults(faults)
        self.nvm = NvmFile(nvm) if nvm is not None else None
        self.nvm_save_errors = 0  # rows the board wrote that the file could not take
        if firmware == "stock":  # a board still on SparkFun's firmware: lines of text
            self.board = StockBoard(source, uptime_usec=int(uptime_s * 1e6), serial=serial)
        else:
            self.board = Board(source, params=params, faults=self.fault_spec, seed=seed,
                               uptime_usec=int(uptime_s * 1e6), stream_on_boot=stream_on_boot,
                               serial=serial, chip_ppm=chip_ppm, mag_ppm=mag_ppm,
                               nvm=self.nvm.row if self.nvm else None)
        self.native = self.board.native
        self.source = source
        self.injector = FaultInjector(self.fault_spec, seed)
        self.port = PtyPort(link)
        self.seed = seed
        model = getattr(source, "model", None)  # a simulation's sensor model (its field, its errors)
        self._sensor_model = {"sensor_model": dataclasses.asdict(model)} if model is not None else {}
        self._pending = bytearray()
        self._pending_ends = _NO_ENDS  # absolute end offsets of intact IMU frames, ascending
        self._sent_ends = _NO_ENDS  # the same, written, maybe unread (the last SENT_KEPT)
        self._written = 0  # bytes written since start (absolute offset of _pending[0])
        self._to_board = bytearray()  # host bytes the USB side could not take yet
        self.samples_sent = 0
        self.samples_damaged = 0
        self.samples_cut = 0  # intact frames taken but not (fully) written when the port vanished
        self.overflow_unplugged = 0  # ring overflow while the cable was out
        self._overflow_at_unplug: int | None = None
        self.host_bytes = 0
        self.host = StreamDecoder()  # what the host sends, as the cable sees it
        self.received: dict[str, int] = {}
        self.commands: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # --speed max: the pty written by a thread of its own while the board runs (_write_loop);
        # the lock guards the queue and what counts it (_pending, its ends, _written, samples_sent)
        self._lock = threading.Lock()
        self._hand_off = False  # the writer thread may write (set by the board's loop each turn)
        self._queued = threading.Event()  # frames queued: the writer looks
        self._drained = threading.Event()  # frames written: the board's loop looks
        self._writer: threading.Thread | None = None
        self._writer_done = False
        self._wall0 = 0.0
        self._dev0 = 0
        self._unplugged_since: float | None = None
        self.error: Exception | None = None

    # --- life cycle -----------------------------------------------------------------------

    @property
    def path(self) -> str:
        return self.port.path

    @property
    def running(self) -> bool:
        """The board's thread (``start``) is running: False once it stopped, by ``stop`` or an error."""
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> "Emulator":
        """Plug in and run in a background thread (the port exists when this returns)."""
        self.port.plug()
        self._thread = threading.Thread(target=self._run, name="razor-emu", daemon=True)
        self._thread.start()
        return self

    def _start_writer(self) -> None:
        self._writer_done = False
        if math.isinf(self.speed):
            # the writer wakes when the pty has room and wants the GIL at once: with Python's 5 ms
            # switch interval it waited behind the board's Python (its sensor model), the pty
            # empty meanwhile (half the throughput, measured); 0.1 ms
            sys.setswitchinterval(SWITCH_INTERVAL_S)
            self._writer = threading.Thread(target=self._write_loop, name="razor-emu-pty", daemon=True)
            self._writer.start()

    def _stop_writer(self) -> None:
        with self._lock:
            self._hand_off = False
            self._writer_done = True
        self._queued.set()
        if self._writer is not None:
            self._writer.join(timeout=10)
            self._writer = None

    def halt(self) -> dict:
        """Stop the device but leave the port open, so a host can drain what was sent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        return self.stats()

    def stop(self) -> dict:
        """Stop the device and close the port."""
        stats = self.halt()
        self.port.close()
        return stats

    def run(self, stop: threading.Event | None = None) -> dict:
        """Run in this thread until ``stop`` is set (or ``stop()`` is called)."""
        if stop is not None:
            self._stop = stop
        self.port.plug()
        self._run()
        self.port.close()
        return self.stats()

    def __enter__(self) -> "Emulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- the loop -------------------------------------------------------------------------

    def _ran_on(self) -> int:
        """The device time now of a board whose clock read the anchor's uptime at its host time."""
        at, uptime_usec = self._anchor
        return int(uptime_usec) + int(max(0.0, time.time() - at) * self.speed * 1e6 * (1 + self.clock_ppm * 1e-6))

    def _device_clock(self, wall: float) -> int:
        return self._dev0 + int((wall - self._wall0) * self.speed * 1e6 * (1 + self.clock_ppm * 1e-6))

    def _run(self) -> None:
        try:
            self._start_writer()
            self._loop()
        except Exception as exc:  # a bug: keep it visible, and let stop() and the CLI see it
            self.error = exc
            traceback.print_exc()
        finally:
            self._stop_writer()

    def _loop(self) -> None:
        self._wall0, self._dev0 = time.monotonic(), self.board.now_usec
        if self._anchor is not None:  # the board ran on while it was made
            self._dev0 = max(self._dev0, self._ran_on())
        self._last_wall = self._wall0
        while not self._stop.is_set():
            wall = time.monotonic()
            target = self._target(wall)
            self._last_wall = wall
            self._plug_state(target, wall)
            if self.port.plugged:
                self._from_host(self.port.read())
            # a host that takes what is written keeps its USB buffers drained: the run hands over
            # when they fill; one that does not (the pty full) lets them throttle the board; at
            # --speed max a host that reads is one whatever the pty holds (it is the board that is
            # fast: what the pty cannot take yet waits in the host's buffers, QUEUE_BYTES)
            paced = self._paced_by_host()
            reading = (self.port.plugged and (paced or not self._pending)
                       and not self.injector.stalled(self.board.now_usec))
            self.native.host_reading(reading)
            backlog = BACKLOG_SAMPLES if paced else (HOST_BACKLOG if reading else 0)
            result = self.board.run(target, backlog)
            self._save_nvm()
            paced = self._paced_by_host()
            with self._lock:  # the writer thread writes while the host paces the board, else this loop
                self._hand_off = paced and self._writer is not None
            if self.port.plugged and not self.injector.stalled(self.board.now_usec):
                self._write()
            self._wait(result == BACKLOG)

    def _save_nvm(self) -> None:
        """The row to its file as soon as the board has written it (a kill a moment later leaves
        it there); a file that cannot take it is said once and counted, and the board goes on."""
        if self.nvm is None:
            return
        row = self.native.nvm_row()
        if row == self.nvm.row:
            return
        try:
            self.nvm.save(row)
        except OSError as exc:
            if not self.nvm_save_errors:
                print(f"razor-emu: warning: cannot write {self.nvm.path}: {exc.strerror or exc}; the "
                      "board's flash goes on in memory only", file=sys.stderr)
            self.nvm_save_errors += 1
            self.nvm.row = row  # said once per row written, not once per turn

    def _paced_by_host(self) -> bool:
        """At --speed max, time waits for a host that reads (not while it cannot)."""
        return (math.isinf(self.speed) and self.port.plugged
                and not self.injector.stalled(self.board.now_usec))

    def _target(self, wall: float) -> int:
        """The device time to run the firmware up to in this turn."""
        now = self.board.now_usec
        if math.isinf(self.speed):
            if not self.port.plugged:
                if not self.injector.unplugged(now):
                    return now  # the window is over: wait for the replug in wall time
                target = now + MAX_STEP_USEC  # nobody can drain: time runs to its end
            elif self.injector.stalled(now):
                target = now + MAX_STEP_USEC  # the same for a stall
            elif not self.native.streaming or getattr(self.source, "exhausted", False):
                # nothing to stream (off, or a replay over): time goes at real speed
                target = now + int((wall - self._last_wall) * 1e6)
            elif len(self._pending) >= QUEUE_BYTES:
                return now  # the pty and the host's buffers are full: the host reads first
            else:
                target = now + MAX_STEP_USEC  # until the backlog stops it
        else:
            target = self._device_clock(wall)
        target = min(target, now + MAX_STEP_USEC)
        event = self.injector.next_event_usec(now)
        if event is not None and event > now:
            target = min(target, event)
        return max(target, now)

    def _from_host(self, data: bytes) -> None:
        """Bytes the host wrote: counted by kind as the cable sees them, then to the board."""
        if data:
            self.host_bytes += len(data)
            for msg in self.host.feed(data):
                kind = msg.get_type()
                self.received[kind] = self.received.get(kind, 0) + 1
                if kind in ("COMMAND_LONG", "COMMAND_INT"):
                    self.commands[msg.command] = self.commands.get(msg.command, 0) + 1
            self._to_board += data
        if self._to_board:
            del self._to_board[:self.native.give(bytes(self._to_board))]

    def _plug_state(self, t_usec: int, wall: float) -> None:
        """Apply the unplug windows of the fault spec."""
        if self.fault_spec.unplug is None:
            return
        out = self.injector.unplugged(t_usec)
        if out and self.port.plugged:
            with self._lock:
                self._hand_off = False  # the writer thread stops writing: what is queued is counted here
            self._settle_pty()
            self._cut_pending()
            self.native.set_connected(False)
            data, ends, msgids, _ = self.native.take(WRITE_CHUNK)
            while ends.size:  # what the USB side held is lost with the cable
                self.samples_cut += int((msgids == HIGHRES_IMU).sum())
                data, ends, msgids, _ = self.native.take(WRITE_CHUNK)
            self._overflow_at_unplug = self._totals()["dropped_overflow"]
            self._to_board.clear()
            self.port.unplug()
            self._unplugged_since = time.monotonic()
        elif not out and not self.port.plugged:
            if wall - self._unplugged_since < UNPLUG_MIN_WALL_S:
                return
            self.port.plug()
            self.native.set_connected(True)
            self.overflow_unplugged += self._totals()["dropped_overflow"] - self._overflow_at_unplug
            self._overflow_at_unplug = None
            self.host = StreamDecoder()

    def _settle_pty(self, timeout_s: float = 0.1) -> None:
        """Before an unplug, give a reading host a moment to take what is in the pty, so that
        the count of frames lost with it is exact: data in the kernel's flip buffers is invisible
        to FIONREAD until the line discipline takes it in. A host that does not read leaves
        FIONREAD's figure, a lower bound."""
        end = time.monotonic() + timeout_s
        quiet_since = None
        while time.monotonic() < end:
            now = time.monotonic()
            if self.port.unread():
                quiet_since = None
            elif quiet_since is None:
                quiet_since = now
            elif now - quiet_since >= 0.02:  # the kernel's flip-buffer work has run by now
                return
            time.sleep(0.002)

    def _cut_pending(self) -> None:
        """The port vanishes: frames not written, and frames written but still unread in the
        pty, never reach the host (the writer thread is not writing: the loop has said so)."""
        boundary = self._written - self.port.unread()
        unread = int((self._sent_ends > boundary).sum())
        self.samples_sent -= unread
        self.samples_cut += unread + self._pending_ends.size
        self._sent_ends = _NO_ENDS
        self._written += len(self._pending)
        self._pending.clear()
        self._pending_ends = _NO_ENDS

    def _write(self) -> None:
        """Move whole frames from the board's USB side to the pty until it is full or nothing is
        left; never blocks. Byte faults strike on the way. At --speed max the frames the pty cannot
        take yet wait for it (QUEUE_BYTES), so that the board runs on meanwhile, and the writer
        thread writes them."""
        hand_off = self._hand_off  # only this loop sets it
        queue = QUEUE_BYTES if hand_off else 1
        while True:
            while len(self._pending) < queue:
                data, ends, msgids, cut = self.native.take(WRITE_CHUNK)
                if not ends.size:
                    break
                is_imu = msgids == HIGHRES_IMU
                data, damaged, ends = self.injector.corrupt(data, ends)
                damaged = damaged | cut  # a reset of the USB device kept a part of it from the host
                self.samples_damaged += int((damaged & is_imu).sum())
                with self._lock:
                    base = self._written + len(self._pending)  # where these bytes start on the line
                    self._pending += data
                    self._pending_ends = np.concatenate([self._pending_ends, base + ends[is_imu & ~damaged]])
                if hand_off:
                    self._queued.set()
            if hand_off or not self._pending:
                return
            with self._lock:
                self._send()
            if self._pending:
                return  # the port is full

    def _send(self) -> None:
        """One write of what is queued (what the pty takes of it), counted; under the lock."""
        n = self.port.write(self._pending)
        if n:
            del self._pending[:n]
            self._written += n
            k = int(np.searchsorted(self._pending_ends, self._written, side="right"))
            if k:
                self._sent_ends = np.concatenate([self._sent_ends, self._pending_ends[:k]])[-SENT_KEPT:]
                self._pending_ends = self._pending_ends[k:]
                self.samples_sent += k

    def _write_loop(self) -> None:
        """The writer thread (--speed max): the queued frames to the pty as it takes them, while the
        board's loop runs the board (the C code and the write both let go of the GIL)."""
        while True:
            self._queued.clear()
            with self._lock:
                if self._writer_done:
                    return
                fd = self.port.master if self._hand_off and self._pending else None
            if fd is None:
                self._queued.wait(TICK_S[1])
                continue
            try:
                select.select([], [fd], [], TICK_S[1])
            except (OSError, ValueError):
                continue
            with self._lock:
                if self._hand_off and self.port.master == fd:
                    self._send()
                room = len(self._pending) <= QUEUE_BYTES - WRITE_CHUNK
            if room:  # a whole run of the board fits again: the loop may go on
                self._drained.set()

    def _wait(self, backlogged: bool) -> None:
        if not self.port.plugged:
            time.sleep(TICK_S[0] if math.isinf(self.speed) else TICK_S[1] / 4)
            return
        busy = bool(self._pending) or self.native.usb_collected > 0 or backlogged
        if self._hand_off:  # the writer thread writes what is queued
            if len(self._pending) >= QUEUE_BYTES:  # the host's buffers full: wait for the writer
                self._drained.clear()  # to make room for a whole run of the board
                if len(self._pending) > QUEUE_BYTES - WRITE_CHUNK:
                    self._drained.wait(TICK_S[1])  # (the host's bytes read at least this often)
                return
            if self.native.streaming and not getattr(self.source, "exhausted", False):
                return  # the board has more to give: on at once
            busy = False  # nothing for this loop to write: it waits as an idle board does
        if math.isinf(self.speed):
            # as fast as the host reads: wait for room when busy, else go on at once; with the
            # stream off there is nothing to hurry for
            timeout = TICK_S[1] if busy or not self.native.streaming else 0.0
        else:
            timeout = TICK_S[0] if self.native.streaming else TICK_S[1]
        writers = [self.port.master] if busy and not self.injector.stalled(self.board.now_usec) else []
        try:
            select.select([self.port.master], writers, [], timeout)
        except (OSError, ValueError):
            pass

    # --- counters -------------------------------------------------------------------------

    def fault_counts(self, hw: dict) -> dict:
        """Every fault injected so far: the line's (flips, drops, ...) and, from the hardware's
        counters hw, the emulated chips' (I2C errors, magnetometer overflows; a stock board has no
        emulated chips to fault)."""
        resets = {k: v for k, v in self.native.reset_counts().items() if k in ("hangs", "chip_resets", "brownouts")}
        return {**self.injector.counts.as_dict(), **{k: hw[k] for k in ("i2c_errors", "mag_overflows", "i2c_stuck") if k in hw},
                **resets}

    def _totals(self) -> dict:
        """The firmware's counters over every boot (a stock board's own)."""
        totals = getattr(self.native, "counter_totals", None)
        return totals() if totals is not None else self.native.counters()

    def stats(self) -> dict:
        with self._lock:  # the writer thread's counts, at one moment
            sent, queued, written = self.samples_sent, self._pending_ends.size, self._written
        fw, hw, total = self.native.counters(), self.native.hw_counters(), self._totals()
        unplugged = self.overflow_unplugged
        if self._overflow_at_unplug is not None:
            unplugged += total["dropped_overflow"] - self._overflow_at_unplug
        dropped = {"overflow": total["dropped_overflow"] - unplugged,
                   # lost with the cable: on the USB side, and the frames the board gave up
                   "disconnected": unplugged + self.samples_cut + total.get("usb_cut_samples", 0),
                   "reboot": self.native.dropped_reboot,
                   "sensor": total["skipped_sensor"]}
        dropped["total"] = sum(dropped.values())
        return {
            "samples_emitted": total["samples_emitted"],  # over every boot
            "samples_sent": sent,
            "samples_damaged": self.samples_damaged,
            "samples_dropped": dropped,
            "samples_pending": (self.native.pending + self.native.usb_held_frames(HIGHRES_IMU)
                                + queued),
            "faults": self.fault_counts(hw),
            "fault_spec": _spec_dict(self.fault_spec),
            "bytes_written": written,
            "device_time_s": self.board.now_usec * 1e-6,
            "speed": "max" if math.isinf(self.speed) else self.speed,
            "seed": self.seed,
            "source": self.source.describe(),
            **self._sensor_model,
            "params": self.board.params_in_force(),  # as set since boot, by any host
            "boot_params": dict(self.board.boot_params),
            "device": self.board.describe(),
            "hardware_model": self.native.hardware_model(),
            "heartbeats": fw["heartbeats"],
            "nvm": {"file": self.nvm.path if self.nvm else None, "save_errors": self.nvm_save_errors,
                    **(self.native.nvm_counters() if hasattr(self.native, "nvm_counters") else {})},
            "reboots": self.native.reboots,
            "resets": {k: v for k, v in self.native.reset_counts().items() if k in ("watchdog", "brownout", "software")},
            "watchdog": self.native.watchdog(),
            "control_dropped": fw["ctrl_dropped"],
            "firmware": fw,
            "hardware": hw,
            "host": {"bytes": self.host_bytes, "messages": self.host.stats.messages,
                     "crc_errors": self.host.stats.crc_errors, "received": dict(self.received),
                     "commands": {str(k): v for k, v in self.commands.items()},
                     "param_rejects": fw["param_rejects"]},
        }


def _spec_dict(spec: FaultSpec) -> dict:
    out = {}
    for key in ("flip", "drop", "garbage", "i2c", "hofl"):
        if getattr(spec, key):
            out[key] = getattr(spec, key)
    for key in ("stall", "unplug"):
        w = getattr(spec, key)
        if w is not None:
            out[key] = {"period_s": w.period_usec * 1e-6, "duration_s": w.duration_usec * 1e-6}
    for key in ("imu", "mag"):
        if getattr(spec, key) != "ok":
            out[key] = getattr(spec, key)
    if spec.naive:
        out["naive"] = True
    for key in ("hang", "chip_reset", "brownout"):
        if getattr(spec, key):
            out[key] = {"every_s": getattr(spec, key) * 1e-6}
    return out


@contextmanager
def emulated_board(source, **kwargs):
    """In-process emulator for tests: ``with emulated_board(SimSource("stationary")) as emu:``
    then open ``emu.path`` like a serial port."""
    emu = Emulator(source, **kwargs)
    emu.start()
    try:
        yield emu
    finally:
        emu.stop()
