"""The emulated board: firmware + sample source + faults + pty, paced at a speed factor.

Device time follows the wall clock times ``speed`` (and a crystal error in ppm), so 7 hours can be
emulated in minutes; with ``speed="max"`` it advances only as fast as the host drains the port, so
nothing is dropped for speed (only by stalls and unplugs). Every sample the firmware emits ends in
exactly one counter, so tests can reconcile what the host received:

    samples_emitted = samples_sent + samples_damaged + samples_dropped.total + samples_pending

``samples_sent`` counts HIGHRES_IMU frames written whole and undamaged (less those still unread in
the pty when it was unplugged, which count as dropped, disconnected); ``samples_damaged`` those
hit by an injected byte fault (lost to the host's CRC check or resync); ``samples_dropped`` those
never written (transmit-buffer overflow, disconnected, reboot); ``samples_pending`` those still
buffered when the emulator stopped.
"""

from __future__ import annotations

import dataclasses
import math
import select
import threading
import time
import traceback
from collections import deque
from contextlib import contextmanager

import numpy as np

from firmware_emu.faults import FaultInjector, FaultSpec, parse_faults
from firmware_emu.firmware import DEFAULT_SERIAL, Firmware
from firmware_emu.transport import PtyPort
from protocol import codec

WRITE_CHUNK = 16 * 1024
MAX_STEP_USEC = 2_000_000  # device time advanced per loop turn at most
UNPLUG_MIN_WALL_S = 0.1  # an unplug lasts at least this long in wall time, whatever the speed
TICK_S = (0.004, 0.02)  # shortest and longest wait of the loop (samples go out in small batches)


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
                 serial: bytes = DEFAULT_SERIAL, uptime_s: float = 0.0, stream_on_boot: bool = False):
        self.speed = parse_speed(speed)
        self.fault_spec = faults if isinstance(faults, FaultSpec) else parse_faults(faults)
        self.firmware = Firmware(source, params=params, serial=serial,
                                 naive_clock=self.fault_spec.naive, uptime_usec=int(uptime_s * 1e6),
                                 stream_on_boot=stream_on_boot)
        self.injector = FaultInjector(self.fault_spec, seed)
        self.port = PtyPort(link)
        self.clock_ppm = clock_ppm
        self.seed = seed
        model = getattr(source, "model", None)  # a simulation's sensor model (its field, its errors)
        self._sensor_model = {"sensor_model": dataclasses.asdict(model)} if model is not None else {}
        self._pending = bytearray()
        self._pending_ends: deque[int] = deque()  # absolute end offsets of intact IMU frames
        self._sent_ends: deque[int] = deque(maxlen=4096)  # the same, written, maybe unread
        self._written = 0  # bytes written since start (absolute offset of _pending[0])
        self.samples_sent = 0
        self.samples_damaged = 0
        self.samples_cut = 0  # intact frames framed but not (fully) written when the port vanished
        self.host_bytes = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._wall0 = 0.0
        self._dev0 = 0
        self._unplugged_since: float | None = None
        self.error: Exception | None = None

    # --- life cycle -----------------------------------------------------------------------

    @property
    def path(self) -> str:
        return self.port.path

    def _warm_up(self) -> None:
        """Load the compiled frame packer now, not on the first sample (that would stall the
        device loop for a moment and overflow its buffer)."""
        codec.pack_records(np.zeros((1, 63), np.uint8), np.array([105]), np.zeros(1), 1, 200)

    def start(self) -> "Emulator":
        """Plug in and run in a background thread (the port exists when this returns)."""
        self._warm_up()
        self.port.plug()
        self._thread = threading.Thread(target=self._run, name="razor-emu", daemon=True)
        self._thread.start()
        return self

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
        self._warm_up()
        self.port.plug()
        self._run()
        self.port.close()
        return self.stats()

    def __enter__(self) -> "Emulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- the loop -------------------------------------------------------------------------

    def _device_clock(self, wall: float) -> int:
        return self._dev0 + int((wall - self._wall0) * self.speed * 1e6 * (1 + self.clock_ppm * 1e-6))

    def _run(self) -> None:
        try:
            self._loop()
        except Exception as exc:  # a bug: keep it visible, and let stop() and the CLI see it
            self.error = exc
            traceback.print_exc()

    def _loop(self) -> None:
        fw = self.firmware
        self._wall0, self._dev0 = time.monotonic(), fw.now_usec
        self._last_wall = self._wall0
        while not self._stop.is_set():
            wall = time.monotonic()
            target = self._target(wall)
            self._last_wall = wall
            self._plug_state(target, wall)
            fw.advance(target)
            if self.port.plugged:
                data = self.port.read()
                if data:
                    self.host_bytes += len(data)
                    fw.receive(data)
                if not self.injector.stalled(fw.now_usec):
                    self._write()
                if fw.reboot_pending:
                    self._write()  # the COMMAND_ACK goes out before the reboot
                    fw.reboot()
                    self._wall0, self._dev0 = time.monotonic(), fw.now_usec
            self._wait(wall)

    def _target(self, wall: float) -> int:
        """The device time to run the firmware up to in this turn."""
        fw = self.firmware
        if math.isinf(self.speed):
            if not self.port.plugged:
                if not self.injector.unplugged(fw.now_usec):
                    return fw.now_usec  # the window is over: wait for the replug in wall time
                target = fw.now_usec + MAX_STEP_USEC  # nobody can drain: time runs to its end
            elif self.injector.stalled(fw.now_usec):
                target = fw.now_usec + MAX_STEP_USEC  # the same for a stall
            else:
                nxt = fw.next_sample_usec()
                if nxt is None or not fw.streaming:
                    # nothing to stream (off, paused or finished): time goes at real speed
                    target = fw.now_usec + int((wall - self._last_wall) * 1e6)
                else:
                    room = fw.capacity // 2 - fw.pending_samples
                    if room <= 0 or self._pending:
                        return fw.now_usec
                    target = nxt + (room - 1) * fw.config.period_usec
        else:
            target = self._device_clock(wall)
        target = min(target, fw.now_usec + MAX_STEP_USEC)
        event = self.injector.next_event_usec(fw.now_usec)
        if event is not None and event > fw.now_usec:
            target = min(target, event)
        return max(target, fw.now_usec)

    def _plug_state(self, t_usec: int, wall: float) -> None:
        """Apply the unplug windows of the fault spec."""
        if self.fault_spec.unplug is None:
            return
        out = self.injector.unplugged(t_usec)
        if out and self.port.plugged:
            self._settle_pty()
            self._cut_pending()
            self.firmware.disconnect()
            self.port.unplug()
            self._unplugged_since = time.monotonic()
        elif not out and not self.port.plugged:
            if wall - self._unplugged_since < UNPLUG_MIN_WALL_S:
                return
            self.port.plug()
            self.firmware.reconnect()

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
        pty, never reach the host."""
        boundary = self._written - self.port.unread()
        unread = sum(1 for end in self._sent_ends if end > boundary)
        self.samples_sent -= unread
        self.samples_cut += unread + len(self._pending_ends)
        self._sent_ends.clear()
        self._written += len(self._pending)
        self._pending.clear()
        self._pending_ends.clear()

    def _write(self) -> None:
        """Frame and write until the port is full or nothing is left; never blocks."""
        fw = self.firmware
        while True:
            if not self._pending:
                out = fw.outgoing(WRITE_CHUNK)
                if out is None:
                    return
                data, damaged, ends = self.injector.corrupt(out.data, out.frame_ends)
                self.samples_damaged += int((damaged & out.is_imu).sum())
                base = self._written
                self._pending += data
                self._pending_ends.extend((base + ends[out.is_imu & ~damaged]).tolist())
            n = self.port.write(bytes(self._pending))
            if n:
                del self._pending[:n]
                self._written += n
                while self._pending_ends and self._pending_ends[0] <= self._written:
                    self._sent_ends.append(self._pending_ends.popleft())
                    self.samples_sent += 1
            if self._pending:
                return  # the port is full

    def _wait(self, wall: float) -> None:
        fw = self.firmware
        if not self.port.plugged:
            time.sleep(TICK_S[0] if math.isinf(self.speed) else TICK_S[1] / 4)
            return
        busy = bool(self._pending) or fw.pending_samples > 0 or bool(fw.control)
        if math.isinf(self.speed):
            # as fast as the host reads: wait for room when busy, else generate at once; with the
            # stream off there is nothing to hurry for
            timeout = TICK_S[1] if busy or not fw.streaming else 0.0
        else:
            nxt = fw.next_sample_usec()
            due = min(x for x in (nxt, fw._next_heartbeat) if x is not None)
            timeout = (due - self._device_clock(wall)) / (self.speed * 1e6)
            # sleep a few ms to batch samples, but never long enough to fill a quarter of the buffer
            floor = min(TICK_S[0], fw.capacity / 4 / (fw.config.odr_hz * self.speed))
            timeout = min(max(timeout, floor), TICK_S[1])
        writers = [self.port.master] if busy and not self.injector.stalled(fw.now_usec) else []
        try:
            select.select([self.port.master], writers, [], timeout)
        except (OSError, ValueError):
            pass

    # --- counters -------------------------------------------------------------------------

    def stats(self) -> dict:
        fw = self.firmware
        s = fw.stats
        dropped = {"overflow": s.dropped_overflow,
                   "disconnected": s.dropped_disconnected + self.samples_cut,
                   "reboot": s.dropped_reboot}
        dropped["total"] = sum(dropped.values())
        return {
            "samples_emitted": s.samples_emitted,
            "samples_sent": self.samples_sent,
            "samples_damaged": self.samples_damaged,
            "samples_dropped": dropped,
            "samples_pending": fw.pending_samples + len(self._pending_ends),
            "faults": self.injector.counts.as_dict(),
            "fault_spec": _spec_dict(self.fault_spec),
            "bytes_written": self._written,
            "device_time_s": fw.now_usec * 1e-6,
            "speed": "max" if math.isinf(self.speed) else self.speed,
            "seed": self.seed,
            "source": fw.source.describe(),
            **self._sensor_model,
            "params": dict(fw.params),
            "device": fw.describe(),
            "heartbeats": s.heartbeats,
            "reboots": s.reboots,
            "control_dropped": s.control_dropped,
            "host": {"bytes": self.host_bytes, "messages": fw.decoder.stats.messages,
                     "crc_errors": fw.decoder.stats.crc_errors, "received": dict(s.received),
                     "commands": {str(k): v for k, v in s.commands.items()},
                     "param_rejects": s.param_rejects},
        }


def _spec_dict(spec: FaultSpec) -> dict:
    out = {}
    for key in ("flip", "drop", "garbage"):
        if getattr(spec, key):
            out[key] = getattr(spec, key)
    for key in ("stall", "unplug"):
        w = getattr(spec, key)
        if w is not None:
            out[key] = {"period_s": w.period_usec * 1e-6, "duration_s": w.duration_usec * 1e-6}
    if spec.naive:
        out["naive"] = True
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
