"""Where the logged data goes: the rerun viewer (spawned), the web viewer served (on this machine
only unless another bind address is given), or an ``.rrd`` file. Without a display or a viewer
binary, spawning falls back to a file and says where it is.

Serving: rerun-sdk's own ``serve_grpc`` and ``serve_web_viewer`` listen on every interface and
take no address, so ``serve`` runs rerun's binary as a child (``rerun --serve-web --bind ADDR``:
its gRPC server buffers the data for viewers that connect late, its web server hands out the
viewer) and logs to it over gRPC; the child ends with the sink."""

from __future__ import annotations

import atexit
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

import rerun as rr

from protocol import RazorError

APP_ID = "razor-view"
GRPC_PORT, WEB_PORT = 9876, 9090  # rerun's defaults
SERVE_MEMORY = "1GiB"  # what the server keeps for viewers that connect late; the oldest goes first
SERVE_START_S = 20.0  # the longest the server may take to listen


@dataclass
class Sink:
    stream: rr.RecordingStream
    kind: str  # "viewer", "web", "file"
    where: str  # the file, the web viewer's address, or "the rerun viewer"
    note: str | None = None  # why it is not what was asked for
    server: subprocess.Popen | None = None  # the rerun server a served sink logs to

    def close(self) -> None:
        """Flush what is logged; a served sink's server ends with it (its stream was flushed
        before serving began: waiting on a server that a viewer left mid-transfer can take
        minutes, so it is ended at once, then the stream let go)."""
        if self.server is None:
            self.stream.flush()
            return
        if self.server.poll() is None:
            self.server.terminate()
            try:
                self.server.wait(5.0)
            except subprocess.TimeoutExpired:
                self.server.kill()
        self.stream.flush(timeout_sec=0.0)  # started, not waited for: the server is gone
        self.stream.disconnect()  # nothing left for the exit to send to it


def _display_problem() -> str | None:
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display (DISPLAY and WAYLAND_DISPLAY are unset)"
    return None


def _viewer_binary() -> str | None:
    """The rerun viewer that rerun-sdk ships (rerun_cli), else one on PATH."""
    try:
        import rerun_cli  # the wheel's binary package

        exe = os.path.join(os.path.dirname(rerun_cli.__file__), "rerun")
        if os.access(exe, os.X_OK):
            return exe
    except ImportError:
        pass
    return shutil.which("rerun")


def check_writable(path: str) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise RazorError(f"cannot write {path}: folder {folder} does not exist")
    if not path.endswith(".rrd"):
        raise RazorError(f"--save {path}: name the file .rrd")


def listening(host: str, port: int) -> bool:
    """Something accepts TCP connections on host:port."""
    try:
        with socket.create_connection((host, port), timeout=0.5):
            return True
    except OSError:
        return False


def _end_with_parent() -> None:
    """In the server's process, before it runs (Linux): a SIGTERM when razor-view dies, however
    it dies (a SIGKILL runs no atexit)."""
    import ctypes
    import signal

    ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG


def _serve(stream: rr.RecordingStream, bind: str) -> tuple[str, subprocess.Popen]:
    """rerun's server on bind (its gRPC and web ports), stream logging to it: the web viewer's
    address and the server's process."""
    exe = _viewer_binary()
    if exe is None:
        raise RazorError("cannot serve the web viewer: no rerun binary found (rerun-sdk ships one)")
    host = "127.0.0.1" if bind in ("0.0.0.0", "::", "") else bind  # where this machine reaches it
    busy = [str(p) for p in (GRPC_PORT, WEB_PORT) if listening(host, p)]
    if busy:
        raise RazorError(f"cannot serve the web viewer: port {' and '.join(busy)} in use on {host} "
                         "(another razor-view --serve?)")
    with tempfile.TemporaryFile("w+b") as log:  # its log, read only if it fails to start
        server = subprocess.Popen([exe, "--serve-web", "--bind", bind, "--port", str(GRPC_PORT),
                                   "--web-viewer-port", str(WEB_PORT), "--server-memory-limit", SERVE_MEMORY],
                                  stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                  env={**os.environ, "RUST_LOG_STYLE": "never", "NO_COLOR": "1"},  # plain lines
                                  preexec_fn=_end_with_parent if sys.platform.startswith("linux") else None)
        end = time.monotonic() + SERVE_START_S
        while not (listening(host, GRPC_PORT) and listening(host, WEB_PORT)):
            if server.poll() is not None or time.monotonic() > end:
                if server.poll() is None:
                    server.kill()
                server.wait()
                log.seek(0)
                lines = [l for l in log.read().decode(errors="replace").splitlines() if l.strip()]
                why = lines[-1].strip() if lines else f"it did not listen within {SERVE_START_S:g} s"
                raise RazorError(f"cannot serve the web viewer on {bind}: {why}")
            time.sleep(0.1)
    at = f"[{host}]" if ":" in host else host  # an IPv6 address in a URL
    uri = f"rerun+http://{at}:{GRPC_PORT}/proxy"
    stream.connect_grpc(uri)
    return f"http://{at}:{WEB_PORT}/?url={uri}", server


def open_sink(mode: str, save_path: str | None, fallback_path: str, *, live: bool,
              recording_name: str | None = None, bind: str = "127.0.0.1") -> Sink:
    """mode "spawn" (the viewer), "serve" (the web viewer, on bind) or "save" (to save_path)."""
    batcher = rr.ChunkBatcherConfig.LOW_LATENCY() if live else rr.ChunkBatcherConfig.DEFAULT()
    stream = rr.RecordingStream(APP_ID, batcher_config=batcher)
    if recording_name:
        stream.send_recording_name(recording_name)
    note = None
    if mode == "spawn":
        problem = _display_problem() or (None if _viewer_binary() else "no rerun viewer binary found")
        if problem is None:
            try:
                stream.spawn(memory_limit="25%")
                return Sink(stream, "viewer", "the rerun viewer")
            except Exception as exc:  # rerun raises plain RuntimeErrors here
                problem = f"the viewer did not start ({exc})"
        size = "; a live view takes about 30 MB a minute at 100 Hz" if live else ""
        mode, save_path, note = "save", fallback_path, f"{problem}: saving to {fallback_path} instead " \
                                                       f"(open it later with: rerun {fallback_path}{size})"
    if mode == "serve":
        where, server = _serve(stream, bind)
        sink = Sink(stream, "web", where, server=server)
        atexit.register(sink.close)  # however the program ends, the server ends with it
        return sink
    check_writable(save_path)
    stream.save(save_path)
    return Sink(stream, "file", save_path, note)
