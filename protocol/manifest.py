"""The manifest beside every tlog (``NAME.json``): what was recorded, and what was lost and why.

Written atomically (``protocol.files.write_atomic``: a new temporary file in the same folder, fsync,
rename, fsync of the folder), so a reader, or a crash at any moment, sees either the previous
manifest or the new one, never half of one, and never writes through a link. The logger rewrites it during a run.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

from protocol.errors import ManifestError
from protocol.files import write_atomic  # noqa: F401 (the manifest's writer; others import it from here)

SCHEMA_VERSION = 1

# Causes a sample can be lost to; samples_lost holds "total" and one count for each.
LOSS_CAUSES = ("crc", "sequence_gap", "device_overflow", "device_sensor", "disconnected", "not_written",
               "watchdog_reset", "brownout", "device_reboot")  # the last three: the board reset (protocol.resets)

# key -> (accepted types, required). None is accepted only where listed.
SCHEMA: dict[str, tuple[tuple[type, ...], bool]] = {
    "schema_version": ((int,), True),
    "software_version": ((str,), True),
    "tlog": ((str,), True),
    "complete": ((bool,), True),
    "stop_reason": ((str, type(None)), True),
    "start_utc": ((str,), True),
    "stop_utc": ((str, type(None)), True),
    "device": ((dict,), True),
    "params": ((dict,), True),
    "samples_received": ((int,), True),
    "samples_lost": ((dict,), True),
    "crc_errors": ((int,), True),
    "reconnects": ((int,), True),
    "gaps": ((list,), True),
    # the device clock against the host's (device_rate_ppm, timesync) and the sensor's sample rate in
    # device time (sample_rate_hz, sample_rate_ppm against the nominal rate_hz)
    "clock": ((dict,), False),
    "emulator": ((dict,), False),
    "sessions": ((list,), False),
    "source": ((dict, type(None)), False),  # razor-log's device: a board, or the emulator and its options
    "provenance": ((dict,), False),  # imported recordings: dataset, source, licence, citation
    "score_mask": ((dict,), False),  # the samples that count in the error: segments of device time
    "site": ((dict,), False),  # where it was recorded: declination_deg (magnetic north east of true)
    # where the board's values came from: its flash row, its defaults, or a host (razor-log)
    "settings": ((dict,), False),
}


def software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("razor-toolkit")
    except PackageNotFoundError:
        return "unknown"


def new_manifest(tlog_name: str, start_utc: str, **fields) -> dict:
    """A manifest for a run that has just started, with every required key present."""
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "software_version": software_version(),
        "tlog": tlog_name,
        "complete": False,
        "stop_reason": None,
        "start_utc": start_utc,
        "stop_utc": None,
        "device": {},
        "params": {},
        "samples_received": 0,
        "samples_lost": {"total": 0, **{cause: 0 for cause in LOSS_CAUSES}},
        "crc_errors": 0,
        "reconnects": 0,
        "gaps": [],
    }
    manifest.update(fields)
    validate(manifest)
    return manifest


def validate(manifest: dict, where: str = "manifest") -> dict:
    """Check keys and types; ManifestError names the first key that is wrong."""
    if not isinstance(manifest, dict):
        raise ManifestError(f"{where}: not a JSON object")
    for key, (types, required) in SCHEMA.items():
        if key not in manifest:
            if required:
                raise ManifestError(f"{where}: missing key {key!r}")
            continue
        value = manifest[key]
        if not isinstance(value, types) or (bool not in types and isinstance(value, bool)):
            names = " or ".join("null" if t is type(None) else t.__name__ for t in types)
            raise ManifestError(f"{where}: key {key!r} should be {names}, not {value!r:.60}")
    lost = manifest["samples_lost"]
    if "total" not in lost:
        raise ManifestError(f"{where}: samples_lost has no 'total'")
    causes = sum(v for k, v in lost.items() if k != "total")
    if causes != lost["total"]:
        raise ManifestError(f"{where}: samples_lost total {lost['total']} != sum of causes {causes}")
    for i, gap in enumerate(manifest["gaps"]):
        if not isinstance(gap, dict) or not {"start", "end", "cause"} <= set(gap):
            raise ManifestError(f"{where}: gaps[{i}] needs start, end and cause")
    return manifest


def score_mask(manifest: dict | None, time_usec: np.ndarray) -> np.ndarray | None:
    """The manifest's ``score_mask`` (``segments_usec``: [first, last] device times) as a boolean
    array over the samples at time_usec; None when the manifest has none."""
    spec = (manifest or {}).get("score_mask")
    if not spec:
        return None
    mask = np.zeros(len(time_usec), dtype=bool)
    for first, last in spec.get("segments_usec", []):
        mask[np.searchsorted(time_usec, first):np.searchsorted(time_usec, last, side="right")] = True
    return mask


def json_finite(obj):
    """JSON has no NaN or infinity: store them as null."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: json_finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_finite(v) for v in obj]
    return obj


def write_manifest(path, manifest: dict, indent: int | None = 2) -> None:
    """indent None: on one line, where little room is left."""
    validate(manifest, os.fspath(path))
    write_atomic(path, json.dumps(json_finite(manifest), indent=indent, sort_keys=False) + "\n")


def read_manifest(path) -> dict:
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            manifest = json.load(f)
    except FileNotFoundError:
        raise ManifestError(f"{path}: no such manifest") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ManifestError(f"{path}: cannot read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise ManifestError(f"{path}: not valid JSON at line {exc.lineno}, column {exc.colno}") from None
    return validate(manifest, path)


def manifest_path(tlog_path) -> str:
    """NAME.tlog -> NAME.json"""
    base, ext = os.path.splitext(os.fspath(tlog_path))
    return (base if ext == ".tlog" else os.fspath(tlog_path)) + ".json"
