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

from protocol import params as params_table
from protocol.errors import ManifestError, RazorError
from protocol.files import write_atomic  # noqa: F401 (the manifest's writer; others import it from here)
from protocol.schema import Bool, Free, Int, List, Num, Str, Table, check, parse

SCHEMA_VERSION = 1

# Causes a sample can be lost to; samples_lost holds "total" and one count for each.
LOSS_CAUSES = ("crc", "sequence_gap", "device_overflow", "device_sensor", "disconnected", "not_written",
               "watchdog_reset", "brownout", "device_reboot",  # these three: the board reset (protocol.resets)
               "stream_stopped")  # someone else turned the board's stream off: samples it never emitted

COUNT = Int(lo=0)
DEVICE_USEC = Int()  # device or host time, microseconds (int64)
OBJECT = Table(extra=Free())  # a dict whose contents its writer and readers agree on
LIST = List(Free())

# the samples that count in the error: [first, last] device times (an imported dataset's movement)
SCORE_MASK = Table({"name": Str(), "samples": COUNT, "segments_usec": List(List(DEVICE_USEC, length=2))},
                   required=frozenset({"segments_usec"}))
# where it was recorded: declination_deg (magnetic north east of true), the board's hard iron
SITE = Table({"declination_deg": Num(-180, 180), "hard_iron_gauss": List(Num(-100, 100), length=3)})
# razor-log's Accounting.state() and the counter it started from: what --resume carries on with
ACCOUNTING = Table({
    "period_usec": Int(1, 10_000_000), "received": COUNT,
    "lost": Table({cause: COUNT for cause in LOSS_CAUSES}),
    "duplicates": COUNT, "reboots": COUNT, "time_wraps": COUNT,
    "first_usec": Int(nullable=True), "last_usec": Int(nullable=True),
    "last_host_usec": Int(lo=0, nullable=True), "last_raw": Int(0, 2**64 - 1, nullable=True),
    "wrap_offset": COUNT, "board_skipped": COUNT, "sensor_assigned": COUNT,
    "skipped_raw": Int(0, 2**16 - 1, nullable=True), "after_end": COUNT,
    "last_slot": Int(), "end_slot": Int(nullable=True),
    "period_fit": Table({"usec": Num(0, 2.0**63), "periods": Num(0, 2.0**63)}, required=frozenset({"usec", "periods"})),
    "counter_base": Int(0, 2**32 - 1, nullable=True),
    # the device clock's fit against the host's: the closed segments' sums and the open one's
    "clock_fit": Table({"segments": List(Num(), length=3), "open": List(Num(), length=7)},
                       required=frozenset({"segments", "open"})),
}, required=frozenset({"period_usec", "received", "lost"}), nullable=True)

# Every manifest: the keys every writer gives (required), and the ones some give, each checked
# down to the fields its readers use; other keys are kept as they are.
SCHEMA = Table({
    "schema_version": Int(lo=1), "software_version": Str(), "tlog": Str(), "complete": Bool(),
    "stop_reason": Str(nullable=True), "start_utc": Str(), "stop_utc": Str(nullable=True),
    "device": OBJECT, "params": OBJECT, "samples_received": COUNT,
    "samples_lost": Table({"total": COUNT, **{cause: COUNT for cause in LOSS_CAUSES}},
                          required=frozenset({"total"}), extra=COUNT),
    "crc_errors": COUNT, "reconnects": COUNT, "gaps": LIST,
    # the device clock against the host's (device_rate_ppm, timesync) and the sensor's sample rate in
    # device time (sample_rate_hz, sample_rate_ppm against the nominal rate_hz)
    "clock": OBJECT, "emulator": OBJECT, "sessions": LIST,
    "source": Table(extra=Free(), nullable=True),  # razor-log's device: a board, or the emulator and its options
    "provenance": OBJECT,  # imported recordings: dataset, source, licence, citation
    "score_mask": SCORE_MASK, "site": SITE,
    # where the board's values came from: its flash row, its defaults, or a host (razor-log)
    "settings": OBJECT,
    # razor-log's: what was asked for and what --resume goes on from
    "requested_s": Num(0, 1e9, gt=True), "requested_params": List(List(Free(), length=2)),
    "rate_hz": Num(0, 1e6, gt=True), "logged_s": Num(lo=0, nullable=True),
    "gaps_unlisted": COUNT, "duplicates": COUNT, "time_wraps": COUNT, "device_reboots": COUNT,
    "stale_discarded": COUNT, "after_end_discarded": COUNT, "board_resets": LIST, "link": OBJECT,
    "accounting": ACCOUNTING,
}, required=frozenset({"schema_version", "software_version", "tlog", "complete", "stop_reason", "start_utc",
                       "stop_utc", "device", "params", "samples_received", "samples_lost", "crc_errors",
                       "reconnects", "gaps"}), extra=Free())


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
    """Check the manifest against SCHEMA and its sums; ManifestError names the first field that is
    wrong."""
    if not isinstance(manifest, dict):
        raise ManifestError(f"{where}: not a JSON object")
    check(SCHEMA, manifest, where, ManifestError)
    lost = manifest["samples_lost"]
    causes = sum(v for k, v in lost.items() if k != "total")
    if causes != lost["total"]:
        raise ManifestError(f"{where}: samples_lost total {lost['total']} != sum of causes {causes}")
    for i, gap in enumerate(manifest["gaps"]):
        if not isinstance(gap, dict) or not {"start", "end", "cause"} <= set(gap):
            raise ManifestError(f"{where}: gaps[{i}] needs start, end and cause")
    acc = manifest.get("accounting") or {}
    if (acc.get("first_usec") is None) != (acc.get("last_usec") is None):
        raise ManifestError(f"{where}: key 'accounting.first_usec' and 'accounting.last_usec' should both be "
                            "null (nothing counted yet) or both device times")
    for i, pair in enumerate(manifest.get("requested_params", [])):
        try:
            params_table.get(pair[0]).validate(pair[1])
        except (RazorError, TypeError, ValueError) as exc:
            raise ManifestError(f"{where}: key 'requested_params[{i}]' should be [name, value] of a board "
                                f"parameter, not {pair!r:.60} ({exc})") from None
    for i, (first, last) in enumerate(manifest.get("score_mask", {}).get("segments_usec", [])):
        if first > last:
            raise ManifestError(f"{where}: key 'score_mask.segments_usec[{i}]' should be [first, last], "
                                f"not [{first}, {last}]")
    return manifest


def score_mask(manifest: dict | None, time_usec: np.ndarray) -> np.ndarray | None:
    """The manifest's ``score_mask`` (``segments_usec``: [first, last] device times) as a boolean
    array over the samples at time_usec; None when the manifest has none."""
    spec = (manifest or {}).get("score_mask")
    if not spec:
        return None
    mask = np.zeros(len(time_usec), dtype=bool)
    for first, last in spec["segments_usec"]:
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
    manifest = validate(json_finite(manifest), os.fspath(path))  # as it is written: NaN is null
    write_atomic(path, json.dumps(manifest, indent=indent, sort_keys=False) + "\n")


def read_manifest(path) -> dict:
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            manifest = parse(lambda: json.load(f), path, ManifestError)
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
