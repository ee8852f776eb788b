"""razor-export: a recording as a ROS 2 bag (MCAP or sqlite3) or a CSV table, with a filter's estimate on request.

    razor-export REC.tlog --rosbag2 OUT [--storage mcap|sqlite3] [--frame-id imu_link] [--world-frame-id map]
                          [--imu-topic T] [--mag-topic T] [--temperature-topic T] [--truth-topic T]
    razor-export REC.tlog --csv OUT.csv
                          [--filter mekf|thesis] [--params P.toml] [--declination DEG] [--noise noise.json] [--force]

The bag follows REP-103 and REP-145 (body FLU, world ENU, m/s^2 with +g up at rest, rad/s, tesla):
sensor_msgs/Imu on /imu/data_raw (/imu/data with --filter or --params: the estimate's orientation and,
from the MEKF, its covariance), sensor_msgs/MagneticField on /imu/mag, sensor_msgs/Temperature on
/imu/temperature and the truth, where the recording has it, as geometry_msgs/PoseStamped on
/imu/truth. header.stamp is the host's UTC from the recording's clock fit; the device's own clock
is kept in the bag's metadata, so that ``razor-import rosbag2`` gives it back. With --noise (razor-noise's
noise.json) the gyro's and accelerometer's covariances are their per-sample white-noise variances;
without, zero (unknown). ``ros2 bag play OUT`` plays the bag; Foxglove opens OUT/OUT.mcap.

The CSV has one row a sample in SI units and the toolkit's frames (body FRD, world NED), named in
each column: device and host time, the sensors, the truth and the estimate.

Existing outputs are not replaced without --force (a bag only by a bag); each is written aside and
renamed into place, so a run that fails leaves nothing half-written.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from functools import partial

import host.ahrs
from host.ahrs import FILTER_NAMES, filter_named
from host.ahrs.site import filter_settings, load_recording, recording_manifest, recording_site
from host.cli.helptext import doc_parser
from host.export import rosbag2, table
from protocol import RazorError
from protocol.noise_model import read_noise_model
from protocol.outputs import check_output_folder, check_outputs, inputs_of
from protocol.programs import note, warning

PROG = "razor-export"
_note = partial(note, PROG)
_warn = partial(warning, PROG)


def parser() -> argparse.ArgumentParser:
    ap = doc_parser(PROG, __doc__)
    ap.add_argument("recording", metavar="REC.tlog", help="the recording to export")
    ap.add_argument("--rosbag2", metavar="OUT", help="write a ROS 2 bag (a folder) at OUT")
    ap.add_argument("--storage", choices=sorted(rosbag2.STORAGES), default="mcap",
                    help="the bag's storage: mcap (default) or sqlite3")
    ap.add_argument("--csv", metavar="OUT.csv", help="write a CSV table, one row a sample")
    ap.add_argument("--filter", choices=FILTER_NAMES,
                    help="run this attitude filter and export its estimate (default: none, or the filter "
                         "whose settings --params holds)")
    ap.add_argument("--params", metavar="P.toml", help="the filter's settings (and export its estimate)")
    ap.add_argument("--declination", type=float, metavar="DEG",
                    help="the filter's magnetic declination, degrees east of true north")
    ap.add_argument("--noise", metavar="noise.json",
                    help="razor-noise's noise model: the Imu messages' gyro and accelerometer covariances")
    ap.add_argument("--frame-id", default="imu_link", help="the sensor messages' header.frame_id (default imu_link)")
    ap.add_argument("--world-frame-id", default="map",
                    help="the truth's header.frame_id, the world frame its pose is in (default map, REP-105)")
    defaults = rosbag2.Topics()
    ap.add_argument("--imu-topic", metavar="T",
                    help="the Imu messages' topic (default /imu/data_raw, or /imu/data with an estimate)")
    ap.add_argument("--mag-topic", metavar="T", default=defaults.mag,
                    help=f"the field's topic (default {defaults.mag})")
    ap.add_argument("--temperature-topic", metavar="T", default=defaults.temperature,
                    help=f"the temperature's topic (default {defaults.temperature})")
    ap.add_argument("--truth-topic", metavar="T", default=defaults.truth,
                    help=f"the truth's topic (default {defaults.truth})")
    ap.add_argument("--force", action="store_true", help="replace existing outputs")
    return ap


def check_args(args) -> bool:
    """RazorError for options that do not go together or outputs that cannot be written; whether
    an earlier bag is to be replaced."""
    if not (args.rosbag2 or args.csv):
        raise RazorError("nothing to write: give --rosbag2 OUT, --csv OUT.csv or both")
    if args.declination is not None and not (args.filter or args.params):
        raise RazorError("--declination is the filter's: give --filter or --params with it")
    if args.noise and not args.rosbag2:
        raise RazorError("--noise fills the bag's covariances: give --rosbag2 OUT with it")
    if args.csv and not args.csv.endswith(".csv"):
        raise RazorError(f"--csv {args.csv}: name it .csv")
    topics = [args.imu_topic, args.mag_topic, args.temperature_topic, args.truth_topic]
    for name in filter(None, topics):
        if not name.startswith("/") or " " in name:
            raise RazorError(f"topic {name!r}: a ROS topic name starts with / and has no spaces")
    if len(set(filter(None, topics))) < len(list(filter(None, topics))):
        raise RazorError("each topic needs its own name")
    inputs = inputs_of(args.recording, args.params, args.noise)
    if args.csv:
        check_outputs([args.csv], inputs)
        if not args.force and os.path.lexists(args.csv):
            raise RazorError(f"{args.csv} exists: give --force to replace it")
    if args.rosbag2:
        return check_output_folder(args.rosbag2, inputs, marker="metadata.yaml", what="a ROS 2 bag",
                                   replace=args.force)
    return False


def noise_of(args, rec):
    """The per-sample variances from --noise (None without)."""
    if not args.noise:
        return None
    try:
        return rosbag2.noise_variances(read_noise_model(args.noise), rec.rate_hz)
    except (KeyError, TypeError, ValueError):
        raise RazorError(f"{args.noise}: no white noise of the gyro and accelerometer axes "
                         "(razor-noise's noise.json has them)") from None


def estimate_of(args, rec):
    """The filter's run over rec with --filter / --params (None without either)."""
    if not (args.filter or args.params):
        return None
    name = filter_named(args.filter, args.params)
    module = host.ahrs.FILTERS[name]
    settings = filter_settings(module, args.params, args.declination, recording_site(args.recording, rec), _note)
    est = module.run(rec, settings)
    if name != "mekf":
        _note(f"the {module.label}'s covariance is of its quaternion's vector part, not of angles about fixed "
              "axes: orientation_covariance left zero (unknown)")
    return est


def export(args, rec, est, noise, replace: bool) -> None:
    """The outputs asked for, each said in a line."""
    if args.rosbag2:
        start = time.perf_counter()
        orientation = None if est is None else rosbag2.Orientation(
            est.q, est.p_diag[:, :3] if est.filter == "mekf" else None)  # the MEKF's: a rotation about the NED axes
        topics = rosbag2.Topics(args.imu_topic, args.mag_topic, args.temperature_topic, args.truth_topic)
        counts = rosbag2.write_bag(rec, args.rosbag2, storage=args.storage, frame_id=args.frame_id,
                                   world_frame_id=args.world_frame_id, topics=topics,
                                   orientation=orientation, noise=noise,
                                   site=(recording_manifest(args.recording) or {}).get("site"), replace=replace)
        said = ", ".join(f"{topic} {n:,}" for topic, n in counts.items())
        print(f"wrote {args.rosbag2} ({args.storage}, {time.perf_counter() - start:.1f} s): {said}")
    if args.csv:
        rows = table.write_csv(rec, args.csv, est)
        print(f"wrote {args.csv}: {rows:,} rows")


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        replace = check_args(args)
        rec = load_recording(args.recording, _warn, float32=True)
        noise = noise_of(args, rec)
        est = estimate_of(args, rec)
    except (RazorError, OSError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    try:
        export(args, rec, est, noise, replace)
    except (RazorError, OSError) as exc:  # while writing: nothing half-written is left
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    return 0
