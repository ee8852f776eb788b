"""What a program may write: never over one of its own inputs, never over a recording.

Every program checks its outputs with ``check_outputs`` before it computes anything, so that a
slip such as ``razor-ahrs R.tlog --json R.json`` (R.json is the recording's manifest: its
provenance, loss accounting and score mask) stops with one line and destroys nothing.

A recording is a ``NAME.tlog`` and its manifest ``NAME.json``; a JSON file whose keys are a
manifest's (``schema_version`` and ``tlog``) counts as one wherever it is. An output that is a
symbolic link, or whose name (or its temporary's) is too long, is refused too (``protocol.files``).
"""

from __future__ import annotations

import json
import os
import tempfile

from protocol.errors import RazorError
from protocol.files import check_names, replaced_names

MANIFEST_PEEK_BYTES = 4096  # a manifest says what it is in its first lines


def _real(path) -> str:
    return os.path.realpath(os.path.abspath(os.fspath(path)))


def recording_of(path) -> str | None:
    """The tlog of the recording that path belongs to (the tlog itself, or its manifest), or None
    when path is not part of a recording (or does not exist)."""
    p = _real(path)
    if not os.path.isfile(p):
        return None
    if p.endswith(".tlog"):
        return p
    if not p.endswith(".json"):
        return None
    beside = p[: -len(".json")] + ".tlog"
    if os.path.exists(beside):
        return beside
    try:
        with open(p, encoding="utf-8") as f:
            head = f.read(MANIFEST_PEEK_BYTES)
        if '"schema_version"' not in head or '"tlog"' not in head:
            return None
        with open(p, encoding="utf-8") as f:
            doc = json.load(f)
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):  # nested thousands deep: no manifest
        return None
    if isinstance(doc, dict) and "schema_version" in doc and isinstance(doc.get("tlog"), str):
        return os.path.join(os.path.dirname(p), doc["tlog"])
    return None


def inputs_of(*paths) -> list[str]:
    """The files a run reads: the given ones, and the manifest beside each tlog among them."""
    out = []
    for p in paths:
        if not p:
            continue
        out.append(_real(p))
        if os.fspath(p).endswith(".tlog"):
            out.append(_real(os.fspath(p)[: -len(".tlog")] + ".json"))
    return out


def check_writable(path) -> None:
    """RazorError (one line) unless a file can be made at path: its folder, or the nearest one of
    its parents that exists (the program makes the rest), takes a file. Tried with a file made and
    removed there: os.access says yes to root where a read-only file system says no."""
    folder = os.path.dirname(os.path.abspath(os.fspath(path)))
    while not os.path.isdir(folder):
        if os.path.exists(folder):
            raise RazorError(f"cannot write {path}: {folder} is a file, not a folder")
        parent = os.path.dirname(folder)
        if parent == folder:
            break
        folder = parent
    try:
        tempfile.NamedTemporaryFile(dir=folder, prefix=".razor-probe-").close()
    except OSError as exc:
        raise RazorError(f"cannot write {path}: folder {folder} is not writable ({exc.strerror or exc})") from None


def check_outputs(outputs, inputs=(), *, replace_recordings: bool = False) -> None:
    """RazorError (one line) when an output file would overwrite an input of the run or a
    recording (unless replace_recordings: a program whose output is a recording, told to
    replace it), is a symbolic link, has a name too long (``files.check_names``), or cannot be
    made (``check_writable``). outputs: paths (None is skipped); inputs: from ``inputs_of``."""
    inputs = set(inputs)
    for out in outputs:
        if not out:
            continue
        check_names(*replaced_names(out), made_from=out)
        p = _real(out)
        tlog = recording_of(p)
        if tlog is not None and (not replace_recordings or p in inputs):
            what = "a recording" if p == tlog else f"the manifest of the recording {os.path.basename(tlog)}"
            raise RazorError(f"{out} is {what}: writing it would destroy it; choose another output")
        if p in inputs:
            raise RazorError(f"{out} is an input of this run: choose another output")
        if os.path.isdir(p):
            raise RazorError(f"{out} is a folder: name a file")
        check_writable(out)


def check_folder(folder, names, inputs=()) -> list[str]:
    """The files a program writes into folder, checked as ``check_outputs`` does (folder may not
    exist yet, but may not be a file). Returns their paths."""
    if folder and os.path.exists(folder) and not os.path.isdir(folder):
        raise RazorError(f"{folder} is a file, not a folder: name a folder for the outputs")
    paths = [os.path.join(folder, name) for name in names]
    check_outputs(paths, inputs)
    return paths


def check_output_folder(path, inputs=(), *, marker: str, what: str, replace: bool = False) -> bool:
    """RazorError (one line) unless a folder output (a ROS 2 bag) can be made at path: not an input
    of the run, not a link, a name the file system holds (its temporary's too), its parent an
    existing writable folder; where something is there already, it must be such a folder (it has
    the file marker, 'metadata.yaml') and replace given. Returns whether one is there to replace."""
    check_names(*replaced_names(path), made_from=path)
    p = _real(path)
    if p in set(inputs):
        raise RazorError(f"{path} is an input of this run: choose another output")
    parent = os.path.dirname(p)
    if not os.path.isdir(parent):
        raise RazorError(f"cannot write {path}: folder {parent} does not exist")
    check_writable(path)
    if not os.path.lexists(path):
        return False
    if not os.path.isdir(p) or not os.path.isfile(os.path.join(p, marker)):
        raise RazorError(f"{path} exists and is not {what}: choose another output")
    if not replace:
        raise RazorError(f"{path} exists: give --force to replace it")
    return True
