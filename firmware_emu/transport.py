"""The emulated board's USB serial port: a pseudo-terminal in raw mode behind a stable path.

The host opens the slave side like any serial port (``serial.serial_for_url(path)``). The device
writes to the master side without ever blocking: a pty master takes only about 17-20 KB unread, so
a write that does not fit returns what it could write and the firmware's bounded buffer absorbs the
rest. ``--link PATH`` is a symlink to the current pty, re-pointed atomically on every replug;
unplugging closes the pty (the host sees EIO / a hangup) and removes the link until the replug.
"""

from __future__ import annotations

import array
import errno
import fcntl
import os
import termios
import tty

from protocol import RazorError


class TransportError(RazorError):
    """The port or its link path cannot be created."""


class PtyPort:
    def __init__(self, link: str | None = None):
        self.link = os.path.abspath(link) if link else None
        self.master: int | None = None
        self._slave: int | None = None
        self.device: str | None = None
        if self.link:
            folder = os.path.dirname(self.link)
            if not os.path.isdir(folder):
                raise TransportError(f"cannot create link {self.link}: folder {folder} does not exist")
            if not os.access(folder, os.W_OK):
                raise TransportError(f"cannot create link {self.link}: folder {folder} is not writable")
            if os.path.exists(self.link) and not os.path.islink(self.link):
                raise TransportError(f"cannot create link {self.link}: a file that is not a link is there")

    @property
    def path(self) -> str | None:
        """What the host opens: the link when there is one, else the pty itself."""
        return self.link or self.device

    @property
    def plugged(self) -> bool:
        return self.master is not None

    def plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no newline translation: a binary line
        flags = fcntl.fcntl(master, fcntl.F_GETFL)
        fcntl.fcntl(master, fcntl.F_SETFL, flags | os.O_NONBLOCK)
        self.master, self._slave = master, slave
        self.device = os.ttyname(slave)
        if self.link:
            tmp = f"{self.link}.{os.getpid()}.tmp"
            try:
                if os.path.lexists(tmp):
                    os.unlink(tmp)
                os.symlink(self.device, tmp)
                os.replace(tmp, self.link)
            except OSError as exc:
                self.unplug()
                raise TransportError(f"cannot create link {self.link}: {exc.strerror}") from None

    def unread(self) -> int:
        """Bytes written that the host has not read yet (they die with the pty on an unplug)."""
        if self._slave is None:
            return 0
        buf = array.array("i", [0])
        fcntl.ioctl(self._slave, termios.FIONREAD, buf)
        return buf[0]

    def unplug(self) -> None:
        """The cable is pulled: the link vanishes and the pty closes."""
        if self.link and os.path.islink(self.link):
            try:
                os.unlink(self.link)
            except FileNotFoundError:
                pass
        for fd in (self.master, self._slave):
            if fd is not None:
                os.close(fd)
        self.master = self._slave = None

    def write(self, data: bytes) -> int:
        """Write what fits now; never blocks. Returns the number of bytes taken."""
        if self.master is None or not data:
            return 0
        try:
            return os.write(self.master, data)
        except BlockingIOError:
            return 0
        except OSError as exc:
            if exc.errno in (errno.EIO, errno.EAGAIN):
                return 0
            raise

    def read(self, n: int = 65536) -> bytes:
        if self.master is None:
            return b""
        try:
            return os.read(self.master, n)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EIO:  # no slave open at the moment
                return b""
            raise

    def close(self) -> None:
        self.unplug()
