"""Where the logged data goes: the rerun viewer (spawned), the web viewer served on localhost, or
an ``.rrd`` file. Without a display or a viewer binary, spawning falls back to a file and says
where it is."""

from __future__ import annotations

import os
import shutil
import sys
from dataclasses import dataclass

import rerun as rr

from protocol import RazorError

APP_ID = "razor-view"


@dataclass
class Sink:
    stream: rr.RecordingStream
    kind: str  # "viewer", "web", "file"
    where: str  # the file, the web viewer's address, or "the rerun viewer"
    note: str | None = None  # why it is not what was asked for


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


def open_sink(mode: str, save_path: str | None, fallback_path: str, *, live: bool,
              recording_name: str | None = None) -> Sink:
    """mode "spawn" (the viewer), "serve" (web viewer on localhost) or "save" (to save_path)."""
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
        try:
            uri = stream.serve_grpc(server_memory_limit="1GiB")
            rr.serve_web_viewer(connect_to=uri, open_browser=False)
        except Exception as exc:  # a port in use: rerun raises plain exceptions
            raise RazorError(f"cannot serve the web viewer: {exc}") from None
        return Sink(stream, "web", f"http://localhost:9090/?url={uri}")
    check_writable(save_path)
    stream.save(save_path)
    return Sink(stream, "file", save_path, note)
