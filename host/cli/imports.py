"""razor-import: public datasets and other firmware's logs as toolkit recordings (tlog + manifest).

    razor-import broad TRIAL.mat [MORE.mat ...] --out REC.tlog
    razor-import broad FOLDER|TRIAL.mat ... --out DIR [--force]
    razor-import sparkfun LOG0.TXT --out REC.tlog [--columns tagm]
    razor-import rosbag2 BAG [MORE ...] --out REC.tlog|DIR [--topic /imu/data_raw] [--mag-topic /imu/mag]

Each BROAD trial becomes REC.tlog (HIGHRES_IMU at the trial's rate, truth as ATT_POS_MOCAP body ->
NED where the optical tracking had it) and REC.json (the movement mask as ``score_mask``, the
trial's provenance and licence, its truth coverage). With several trials or a folder, --out is a
folder and each trial keeps its name.

A SparkFun stock-firmware log (a saved serial capture, or its SD card's LOGn.TXT) becomes
REC.tlog and REC.json: the axes into body FRD, SI units, the millisecond times unwrapped, what the
two printed decimals cost and every skipped line counted in the manifest's provenance. The columns
are told from the number of values a line has; give --columns (letters of tagmqeh, time first)
when that is not enough.

A ROS 2 bag (its folder, or its .mcap or .db3 file) becomes REC.tlog and REC.json: the samples of
a sensor_msgs/Imu topic (--topic, default the first), a sensor_msgs/MagneticField topic joined by
time (--mag-topic, default the first) and a sensor_msgs/Temperature topic, from ROS's body FLU,
+g up and tesla back into the toolkit's FRD, specific force and gauss; stamps that go back or
repeat left out and gaps measured, each counted in the manifest's provenance. A bag razor-export
wrote gives back the device's own times and the truth.

Existing files are not replaced without --force, and an input of the run never is. Each file that
cannot be imported gets one line and the exit code is 2; the others are imported.
"""

from __future__ import annotations

import argparse
import datetime as dt
import glob
import os
import sys

from host.cli.helptext import doc_parser
from host.datasets import broad, rosbag2, sparkfun
from protocol import RazorError
from protocol.manifest import manifest_path, new_manifest, write_manifest
from protocol.outputs import check_outputs, inputs_of

PROG = "razor-import"


def parser() -> argparse.ArgumentParser:
    ap = doc_parser(PROG, __doc__)
    ap.add_argument("dataset", choices=["broad", "sparkfun", "rosbag2"],
                    help="broad: BROAD's trials; sparkfun: logs of SparkFun's stock firmware; rosbag2: ROS 2 bags")
    ap.add_argument("inputs", nargs="+", metavar="FILE|FOLDER",
                    help="BROAD trials (.mat) or stock-firmware logs (.TXT), or folders of them; ROS 2 bags "
                         "(each a folder, or its .mcap or .db3 file)")
    ap.add_argument("--out", required=True, metavar="REC.tlog|DIR",
                    help="REC.tlog for one input, else a folder (each recording keeps its input's name)")
    ap.add_argument("--columns", metavar="LETTERS",
                    help="sparkfun: the columns the log has, e.g. tagm (default: told from the lines)")
    ap.add_argument("--topic", metavar="T", help="rosbag2: the sensor_msgs/Imu topic (default: the first)")
    ap.add_argument("--mag-topic", metavar="T",
                    help="rosbag2: the sensor_msgs/MagneticField topic (default: the first)")
    ap.add_argument("--force", action="store_true", help="replace existing recordings")
    return ap


PATTERNS = {"broad": ("*.mat",), "sparkfun": ("*.TXT", "*.txt")}


def _inputs(paths, dataset: str = "broad") -> list[str]:
    files = []
    for p in paths:
        if dataset == "rosbag2":  # a bag is a folder, or its storage file
            files.append(p.rstrip("/") or p)
        elif os.path.isdir(p):
            found = sorted({f for pattern in PATTERNS[dataset] for f in glob.glob(os.path.join(p, pattern))})
            if not found:
                raise RazorError(f"{p}: no {' or '.join(PATTERNS[dataset])} files in this folder")
            files += found
        else:
            files.append(p)
    return files


def _targets(files, out) -> list[str]:
    if out.endswith(".tlog"):
        if len(files) > 1:
            raise RazorError(f"--out {out}: several trials need a folder, not one .tlog")
        folder = os.path.dirname(os.path.abspath(out))
        if not os.path.isdir(folder):
            raise RazorError(f"cannot write {out}: folder {folder} does not exist")
        return [out]
    if os.path.exists(out) and not os.path.isdir(out):
        raise RazorError(f"--out {out}: not a folder (name a single recording REC.tlog)")
    parent = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(parent):
        raise RazorError(f"cannot write into {out}: folder {parent} does not exist")
    os.makedirs(out, exist_ok=True)
    return [os.path.join(out, os.path.splitext(os.path.basename(os.path.abspath(f)))[0] + ".tlog") for f in files]


def _write(rec, extra: dict, target: str, params: dict) -> None:
    """The recording to target (tlog written aside, then renamed) and its manifest."""
    now = dt.datetime.now(dt.timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")
    rec.to_tlog(target, start_host_usec=0)  # written beside it, then renamed
    manifest = new_manifest(os.path.basename(target), now, complete=True, stop_reason="imported",
                            stop_utc=now, params=params, samples_received=len(rec), **extra)
    write_manifest(manifest_path(target), manifest)


def _outputs(targets) -> list[str]:
    """Every file the run writes: each recording's tlog and manifest."""
    return [path for target in targets for path in (target, manifest_path(target))]


def _refuse_existing(target: str, force: bool) -> None:
    for path in _outputs([target]):
        if not force and os.path.exists(path):
            raise RazorError(f"{path} exists: give --force to replace it")


def import_sparkfun(path: str, target: str, force: bool, columns: str | None) -> str:
    """One stock-firmware log to target; returns the summary line."""
    _refuse_existing(target, force)
    rec, extra = sparkfun.read_log(path, columns)
    _write(rec, extra, target, params={})
    p = extra["provenance"]
    skipped = {k: v for k, v in p["lines"].items() if k not in ("lines", "samples") and v}
    said = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in skipped.items()) or "none"
    return (f"{os.path.basename(path)}: {len(rec):,} samples, {rec.duration_s:.1f} s at {p['rate_hz']:.1f} Hz "
            f"(columns {p['columns']}), {sum(skipped.values())} of {p['lines']['lines']:,} lines skipped "
            f"({said}) -> {target}")


def import_rosbag2(path: str, target: str, force: bool, topic: str | None, mag_topic: str | None) -> str:
    """One bag to target; returns the summary line (and warns of what was left out, and of gaps)."""
    _refuse_existing(target, force)
    rec, extra = rosbag2.read_bag(path, topic, mag_topic)
    _write(rec, extra, target, params=rec.meta.get("params", {}))
    p = extra["provenance"]
    lost = {k: v for k, v in p["lost"].items() if v}
    said = ", ".join(f"{v:,} {k.replace('_', ' ')}" for k, v in lost.items()) or "none"
    gaps = p["gaps"]
    topics = ", ".join(f"{t['name']}" for t in p["topics"].values())
    if lost or gaps["count"]:
        print(f"{PROG}: warning: {os.path.basename(path)}: messages left out: {said}; {gaps['count']:,} gaps "
              f"(longest {gaps['longest_s']:.3f} s, {gaps['total_s']:.3f} s in all)", file=sys.stderr)
    return (f"{os.path.basename(path)}: {len(rec):,} samples, {rec.duration_s:.1f} s at {p['rate_hz']:.1f} Hz "
            f"from {topics}; device time: {p['device_time']}; left out: {said}; {gaps['count']:,} gaps -> {target}")


def import_broad(path: str, target: str, force: bool) -> str:
    """One trial to target (tlog + manifest); returns the summary line."""
    _refuse_existing(target, force)
    trial = broad.read_trial(path)
    rec, extra = broad.to_recording(trial)
    _write(rec, extra, target, params={"IMU_ODR_HZ": trial.rate_hz})
    cov = extra["provenance"]["truth_coverage"]
    line = (f"{trial.name}: {len(rec):,} samples, {rec.duration_s:.1f} s at {trial.rate_hz:.3f} Hz; "
            f"truth {100 * cov['all']:.1f} % (movement samples {100 * cov['movement']:.1f} %), "
            f"longest dropout {cov['longest_dropout_s']:.2f} s ({cov['longest_movement_dropout_s']:.2f} s "
            f"while moving); movement "
            f"{100 * trial.movement.mean():.0f} % -> {target}")
    if cov["longest_movement_dropout_s"] > broad.LONG_DROPOUT_S or cov["movement"] < 0.95:
        print(f"{PROG}: warning: {trial.name}: the truth drops out while the samples count (the longest "
              f"{cov['longest_movement_dropout_s']:.1f} s; {100 * cov['movement']:.1f} % of the movement "
              "samples covered): errors count only where there is truth", file=sys.stderr)
    return line


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        if args.columns and args.dataset != "sparkfun":
            raise RazorError("--columns is for sparkfun logs")
        if (args.topic or args.mag_topic) and args.dataset != "rosbag2":
            raise RazorError("--topic and --mag-topic are for rosbag2 bags")
        files = _inputs(args.inputs, args.dataset)
        targets = _targets(files, args.out)
        # never over an input, even with --force (which replaces earlier imports, file by file below)
        check_outputs(_outputs(targets), inputs_of(*files), replace_recordings=True)
    except (RazorError, OSError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    failed = 0
    for path, target in zip(files, targets):
        try:
            if args.dataset == "sparkfun":
                print(import_sparkfun(path, target, args.force, args.columns), flush=True)
            elif args.dataset == "rosbag2":
                print(import_rosbag2(path, target, args.force, args.topic, args.mag_topic), flush=True)
            else:
                print(import_broad(path, target, args.force), flush=True)
        except (RazorError, OSError) as exc:
            failed += 1
            print(f"{PROG}: error: {exc}", file=sys.stderr)
    if failed and len(files) > 1:
        print(f"{PROG}: {len(files) - failed} of {len(files)} files imported", file=sys.stderr)
    return 2 if failed else 0
