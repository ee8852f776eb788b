"""A MAVLink link over any pyserial URL: a reader thread, our decoder, sending with the link's own
sequence numbers, and automatic reconnection when the port vanishes.

``serial.serial_for_url`` opens a USB port, a pty, ``socket://host:port`` or ``loop://`` alike, so
this code never knows whether it talks to a board or to the emulator. pymavlink does not reconnect
on read errors; this link does: a SerialException, an EIO or the device node disappearing closes
the port and reopens it with back-off (50 ms doubling to 1 s), recording the gap; the session goes
on. Messages and link events reach the caller through callbacks run on the reader thread, a read's intact frames at a time (``protocol.codec.Frames``).
"""

from __future__ import annotations

import errno
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import serial

from protocol import Encoder, RazorError, StreamDecoder
from protocol.codec import HOST_COMPONENT, HOST_SYSTEM

HEARD_KEEP = 1024  # raw bytes kept to say what a port that is not a board is sending: three of
# the stock firmware's longest lines (every column on, about 190 characters) with room to spare
BACKOFF_S = (0.05, 1.0)
READ_TIMEOUT_S = 0.02
READ_CHUNK = 16384  # a crash of the logger loses at most one read it was decoding (a pty gives 4 KiB a
# system call: a read of four of them costs the decoding, accounting and writing once)


class LinkError(RazorError):
    """The port cannot be opened (missing, no permission, busy)."""


class KeptInputSerial(serial.Serial):
    """pyserial's port, except that opening it keeps the input the kernel holds. Its posix open()
    flushes through the implementation hook ``_reset_input_buffer`` (serialposix.py), which
    ``reset_input_buffer()`` also calls: overridden to flush only once the port is open."""

    def _reset_input_buffer(self) -> None:
        if self.is_open:
            super()._reset_input_buffer()


def open_port(url: str, baud: int = 115200):
    """Open a port the same way for every kind; LinkError says why it could not be.

    Unlike pyserial's default, what the kernel already holds for us is kept: after a replug or a
    crash of the logger it is the continuation of the recording (the logger itself decides what
    is stale at the start of a run).
    """
    if baud == 1200:
        raise LinkError("refusing 1200 baud: opening the Razor's port at 1200 baud reboots it "
                        "into its bootloader")
    options = {"baudrate": baud, "timeout": READ_TIMEOUT_S, "write_timeout": 1.0}
    try:
        if "://" in url:  # loop://, socket://, rfc2217://: pyserial's URL handlers
            return serial.serial_for_url(url, **options)
        return KeptInputSerial(url, **options)  # a device or a pty, as serial_for_url opens it
    except serial.SerialException as exc:
        cause = exc.__context__ if isinstance(exc.__context__, OSError) else None
        code = getattr(cause, "errno", None) or getattr(exc, "errno", None)
        if code == errno.ENOENT or (not url.startswith(("socket:", "loop:", "rfc2217:"))
                                    and not os.path.exists(url)):
            raise LinkError(f"cannot open {url}: no such port") from None
        if code == errno.EACCES:
            raise LinkError(f"cannot open {url}: permission denied (on Linux, add yourself to the "
                            "'dialout' group and log in again)") from None
        if code == errno.EBUSY:
            raise LinkError(f"cannot open {url}: busy (another program has it open)") from None
        raise LinkError(f"cannot open {url}: {exc}") from None


@dataclass
class Gap:
    """A time the port was gone: host Unix times in seconds, and why."""

    start: float
    end: float | None
    cause: str

    def as_dict(self) -> dict:
        return {"start": self.start, "end": self.end, "cause": self.cause}


@dataclass
class LinkCounters:
    bytes_in: int = 0
    bytes_out: int = 0
    reconnects: int = 0
    send_failures: int = 0
    gaps: list = field(default_factory=list)


class Link:
    """on_frames(frames, host_usec) and on_state(connected, gap) are called on the reader thread."""

    def __init__(self, url: str, *, baud: int = 115200,
                 on_frames: Callable | None = None, on_state: Callable | None = None,
                 resolve: Callable[[], str] | None = None, clock=time.time,
                 on_chunk_end: Callable | None = None):
        self.url = url
        self.baud = baud
        self.on_frames = on_frames or (lambda frames, host_usec: None)
        self.on_state = on_state or (lambda connected, gap: None)
        self.on_chunk_end = on_chunk_end or (lambda: None)
        self._resolve = resolve
        self._clock = clock
        self.decoder = StreamDecoder()
        self.encoder = Encoder(HOST_SYSTEM, HOST_COMPONENT)
        self.counters = LinkCounters()
        self.heard = bytearray()
        self._port = None
        self._write_lock = threading.Lock()
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def open(self) -> "Link":
        """Open the port (LinkError if it cannot be) and start the reader thread."""
        self._port = open_port(self.url, self.baud)
        self._connected.set()
        self._thread = threading.Thread(target=self._reader, name="razor-link", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._close_port()

    def __enter__(self) -> "Link":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def send(self, msg) -> bool:
        """Encode with the link's sequence number and write; False when the port is gone."""
        frame = self.encoder.encode(msg)
        with self._write_lock:
            port = self._port
            if port is None or not self.connected:
                self.counters.send_failures += 1
                return False
            try:
                port.write(frame)
                self.counters.bytes_out += len(frame)
                return True
            except (serial.SerialException, OSError):
                self.counters.send_failures += 1
                return False

    def _close_port(self) -> None:
        with self._write_lock:
            port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass

    def _reader(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._port.read(READ_CHUNK)
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                self._reconnect(f"port lost: {exc}")
                continue
            if not data:  # a pause: a frame held back to see what follows it is taken now
                if self.decoder.pending:
                    frames = self.decoder.idle_frames()
                    if len(frames):
                        self.on_frames(frames, int(self._clock() * 1e6))
                continue
            host_usec = int(self._clock() * 1e6)
            self.counters.bytes_in += len(data)
            if len(self.heard) < HEARD_KEEP:
                self.heard += data[: HEARD_KEEP - len(self.heard)]
            frames = self.decoder.feed_frames(data)
            if len(frames):
                self.on_frames(frames, host_usec)
            self.on_chunk_end()

    def _reconnect(self, reason: str) -> None:
        self._connected.clear()
        self._close_port()
        gap = Gap(self._clock(), None, "disconnected")
        self.counters.gaps.append(gap)
        self.on_state(False, gap)
        delay = BACKOFF_S[0]
        while not self._stop.is_set():
            url = self._resolve() if self._resolve else self.url
            try:
                port = open_port(url, self.baud) if url else None
            except LinkError:
                port = None
            if port is not None:
                with self._write_lock:
                    self._port = port
                self.url = url
                gap.end = self._clock()
                self.counters.reconnects += 1
                self._connected.set()
                self.on_state(True, gap)
                return
            self._stop.wait(delay)
            delay = min(delay * 2, BACKOFF_S[1])
