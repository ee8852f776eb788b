"""Files beside a recording, created the one safe way: never through a symbolic link.

Every file a program writes is made here. A new file is created exclusively (``O_CREAT | O_EXCL``)
and never through a link (``O_NOFOLLOW``); one that replaces another is written to a fresh
temporary beside it and renamed over it (a rename replaces a link, it never writes through one);
a tlog that goes on is opened to append with ``O_NOFOLLOW``. Programs also refuse, before they
start, an output that is a link (dangling or not) or whose name, or the name of a file made from
it (its temporary, a reserve, a lock), is longer than the file system allows (``check_names``),
with one line naming it. ``lock`` keeps a second writer off a recording being written.
"""

from __future__ import annotations

import errno
import fcntl
import os
import secrets
from contextlib import contextmanager

from protocol.errors import RazorError

_NEW = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
TOKEN_CHARS = 8  # the random part of a temporary's name


class UnsafePathError(RazorError):
    """An output that is a symbolic link, or a name the file system cannot hold."""


class LockedError(RazorError):
    """A recording another process is writing."""


def _open_fd(path, flags: int) -> int:
    try:
        return os.open(path, flags, 0o666)  # the umask applies
    except OSError as exc:
        if exc.errno == errno.ELOOP or (exc.errno == errno.EEXIST and os.path.islink(path)):
            raise UnsafePathError(_link_line(path)) from None
        raise


def _opened(path, flags: int, mode: str):
    return os.fdopen(_open_fd(path, flags), mode)


def _link_line(path) -> str:
    return f"{os.fspath(path)} is a symbolic link: not written through; remove it or choose another name"


def create(path, mode: str = "wb"):
    """A new file at path, as a file object; FileExistsError where anything is there (a link
    included: UnsafePathError)."""
    return _opened(path, _NEW, mode)


def open_append(path):
    """path to append to (created where there is nothing), never through a link."""
    return _opened(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, "ab")


def open_update(path):
    """An existing file to read and change in place (cut a torn tail), never through a link."""
    return _opened(path, os.O_RDWR | os.O_NOFOLLOW | os.O_CLOEXEC, "r+b")


def temp_name(path, token: str | None = None) -> str:
    """The temporary beside path that replaces it: ``.NAME.<random>.tmp``."""
    folder, name = os.path.split(os.fspath(path))
    return os.path.join(folder, f".{name}.{token or secrets.token_hex(TOKEN_CHARS // 2)}.tmp")


def fsync_folder(folder: str) -> None:
    """The folder's entries on the disk (after a rename into it)."""
    dir_fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


@contextmanager
def replacing(path, mode: str = "wb"):
    """A file object on a new temporary beside path; when the block ends well it is synced and
    renamed over path (readers see the old file or the new one, never half of one), else removed."""
    path = os.fspath(path)
    tmp = temp_name(path)
    f = create(tmp, mode)
    try:
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    fsync_folder(os.path.dirname(os.path.abspath(path)))


def write_atomic(path, data: str | bytes) -> None:
    """Replace path with data (text or bytes) so that readers never see a partial file."""
    with replacing(path, "w" if isinstance(data, str) else "wb") as f:
        f.write(data)


def save_figure(fig, path, dpi: int = 110) -> None:
    """A matplotlib figure to a PNG at path, as ``replacing`` writes."""
    with replacing(path) as f:
        fig.savefig(f, format="png", dpi=dpi)


def name_limit(folder: str) -> int:
    try:
        return os.pathconf(folder, "PC_NAME_MAX")
    except (OSError, ValueError):
        return 255


def check_names(*paths, made_from=None) -> None:
    """UnsafePathError naming the first path that is a symbolic link, or whose file name is too
    long for its folder's file system. made_from: the path the others' names are made from (said
    in the line, as the name a user gave)."""
    for path in paths:
        path = os.fspath(path)
        folder, name = os.path.split(os.path.abspath(path))
        limit = name_limit(folder if os.path.isdir(folder) else "/")
        if len(os.fsencode(name)) > limit:
            made = f", made from {os.fspath(made_from)}" if made_from and path != os.fspath(made_from) else ""
            raise UnsafePathError(f"file name too long ({len(os.fsencode(name))} bytes, at most {limit}): "
                                  f"{path}{made}; choose a shorter name")
        if os.path.islink(path):
            raise UnsafePathError(_link_line(path))


def replaced_names(path) -> tuple[str, str]:
    """path and (the length of) the temporary that replaces it, for check_names."""
    return os.fspath(path), temp_name(path, "X" * TOKEN_CHARS)


def lock_name(path) -> str:
    folder, name = os.path.split(os.fspath(path))
    return os.path.join(folder, f".{name}.lock")


def lock(path, program: str) -> int:
    """Hold an exclusive lock on the recording at path (``flock`` on ``.NAME.lock``, which the
    kernel drops when the process dies, even by kill -9) and say who holds it in the file.
    LockedError names the process that holds it already. Returns the lock's descriptor, for
    ``unlock``."""
    lock_path = lock_name(path)
    while True:
        fd = _open_fd(lock_path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 200).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise LockedError(f"{os.fspath(path)} is being written by {holder}: wait for it to end, "
                              "or stop it first") from None
        try:  # its last holder may have removed it meanwhile: the lock is the file there now
            if os.fstat(fd).st_ino == os.lstat(lock_path).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    try:  # who holds it, for the line another process says (a full disk leaves it unsaid)
        os.ftruncate(fd, 0)
        os.write(fd, f"{program} (pid {os.getpid()})\n".encode())
    except OSError:
        pass
    return fd


def unlock(path, fd: int) -> None:
    """Remove the lock file, then let go of it."""
    try:
        os.unlink(lock_name(path))
    except FileNotFoundError:
        pass
    os.close(fd)
