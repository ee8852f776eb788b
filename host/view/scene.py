"""What razor-view shows, and how a block of samples is logged to rerun.

The entity tree (all angles in degrees, rates in deg/s, time on the ``time`` timeline as device
seconds; live runs add the host's clock on ``host``):

- ``world``: the NED frame (x north, y east, z down); ``world/board`` the board, oriented by the
  estimate, drawn as a box with its body axes; ``world/truth`` the truth as a ghosted box;
- ``attitude/{roll,pitch,heading}/{estimate,truth}``;
- ``imu/gyro``, ``imu/accel``, ``imu/mag`` (fresh magnetometer samples only);
- ``filter/bias`` (gyro bias estimate), ``filter/nis`` (normalised innovation squared);
- ``link/rate_hz``, ``link/samples_lost``, ``link/crc_errors``, ``link/reconnects``,
  ``link/connected`` and ``link/events`` (text: disconnects, reconnects, restarts).

Everything goes through ``send_columns``: one call per entity for a whole block, so a long
recording is in the viewer within seconds and a live block of samples costs a handful of calls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from host.ahrs.quaternion import to_euler

TIMELINE = "time"
HOST_TIMELINE = "host"
ANGLES = ("roll", "pitch", "heading")
BOARD, TRUTH = "world/board", "world/truth"
BOARD_HALF_SIZE = (0.5, 0.3, 0.05)  # the Razor M0 is about 43 x 25 mm; the box keeps its shape
AXES = ("x forward", "y right", "z down")
RGB = ((230, 60, 60), (60, 190, 60), (60, 110, 230))
SERIES = {  # entity: (series names, plot title)
    "imu/gyro": (("x", "y", "z"), "gyro (deg/s)"),
    "imu/accel": (("x", "y", "z"), "accelerometer (m/s²)"),
    "imu/mag": (("x", "y", "z"), "magnetometer (gauss)"),
    "filter/bias": (("x", "y", "z"), "gyro bias estimate (deg/s)"),
    "filter/nis": (("NIS",), "normalised innovation squared"),
}
LINK = ("rate_hz", "samples_lost", "crc_errors", "reconnects", "connected")


@dataclass
class Block:
    """Consecutive samples and the filter's output for them (SI, body FRD, q body -> NED).

    mag_fresh marks the magnetometer's updates; board_rows the rows whose attitude is drawn (all
    of them when None; live runs decimate the drawing, never the filter)."""

    t_s: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    mag_gauss: np.ndarray
    mag_fresh: np.ndarray
    q: np.ndarray
    bias: np.ndarray
    nis: np.ndarray
    truth_q: np.ndarray | None = None
    host_s: np.ndarray | None = None
    board_rows: np.ndarray | None = None


def blueprint(truth: bool) -> rrb.Blueprint:
    angles = [rrb.TimeSeriesView(origin=f"/attitude/{a}", name=f"{a} (deg)") for a in ANGLES]
    sensors = [rrb.TimeSeriesView(origin=f"/{path}", name=title) for path, (_, title) in SERIES.items()]
    link = [rrb.TimeSeriesView(origin="/link", contents="/link/rate_hz", name="sample rate (Hz)"),
            rrb.TimeSeriesView(origin="/link", contents=[f"/link/{k}" for k in LINK if k != "rate_hz"],
                               name="link health (counts)")]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial3DView(origin="/world", name="attitude" + (" (ghost: truth)" if truth else "")),
                         rrb.TextLogView(origin="/link/events", name="link events"), row_shares=[3, 1]),
            rrb.Vertical(*angles),
            rrb.Vertical(*sensors[:3]),
            rrb.Vertical(*sensors[3:], *link),
            column_shares=[3, 2, 2, 2]),
        collapse_panels=True)


def setup(stream: rr.RecordingStream, truth: bool) -> None:
    """The static scene: frames, the board's box and axes, series names, the blueprint."""
    stream.send_blueprint(blueprint(truth))
    stream.log("world", rr.ViewCoordinates.FRD, static=True)  # NED: forward north, right east
    stream.log("world/ned", rr.Arrows3D(vectors=np.eye(3) * 0.9, colors=[(150, 150, 150)] * 3,
                                        labels=["N", "E", "D"]), static=True)
    stream.log(f"{BOARD}/box", rr.Boxes3D(half_sizes=[BOARD_HALF_SIZE], colors=[(240, 120, 20)],
                                          fill_mode="solid", labels=["estimate"]), static=True)
    stream.log(f"{BOARD}/axes", rr.Arrows3D(vectors=np.eye(3) * 0.8, colors=RGB, labels=AXES), static=True)
    if truth:
        stream.log(f"{TRUTH}/box", rr.Boxes3D(half_sizes=[np.multiply(BOARD_HALF_SIZE, 1.04)],
                                              colors=[(200, 200, 255, 60)], fill_mode="solid",
                                              labels=["truth"]), static=True)
    for a in ANGLES:
        stream.log(f"attitude/{a}/estimate", rr.SeriesLines(names=["estimate"], colors=[(240, 120, 20)]),
                   static=True)
        if truth:
            stream.log(f"attitude/{a}/truth", rr.SeriesLines(names=["truth"], colors=[(120, 120, 255)]),
                       static=True)
    for path, (names, _) in SERIES.items():
        stream.log(path, rr.SeriesLines(names=list(names), colors=list(RGB[:len(names)])), static=True)
    for k in LINK:
        stream.log(f"link/{k}", rr.SeriesLines(names=[k.replace("_", " ")]), static=True)


def _indexes(t_s, host_s, rows):
    idx = [rr.TimeColumn(TIMELINE, duration=t_s[rows])]
    if host_s is not None:
        idx.append(rr.TimeColumn(HOST_TIMELINE, timestamp=host_s[rows]))
    return idx


def _scalars(stream, path, t_s, host_s, values, rows=None):
    values = np.asarray(values, dtype=np.float64)
    if rows is None:
        rows = np.flatnonzero(np.isfinite(values).all(axis=1) if values.ndim == 2 else np.isfinite(values))
    if rows.size:
        stream.send_columns(path, indexes=_indexes(t_s, host_s, rows),
                            columns=rr.Scalars.columns(scalars=values[rows]))


def _attitude(stream, path, t_s, host_s, q, rows=None):
    """The box's orientation: q [w, x, y, z] body -> NED as rerun's [x, y, z, w]."""
    if rows is None:
        rows = np.arange(len(t_s))
    rows = rows[np.isfinite(q[rows]).all(axis=1)]
    if rows.size:
        stream.send_columns(path, indexes=_indexes(t_s, host_s, rows),
                            columns=rr.Transform3D.columns(quaternion=q[rows][:, [1, 2, 3, 0]]))


def log_block(stream: rr.RecordingStream, b: Block) -> None:
    """A block of samples, one send_columns per entity."""
    t, h = b.t_s, b.host_s
    _attitude(stream, BOARD, t, h, b.q, b.board_rows)
    euler = np.degrees(to_euler(b.q))
    for i, a in enumerate(ANGLES):
        _scalars(stream, f"attitude/{a}/estimate", t, h, euler[:, i])
    if b.truth_q is not None:
        _attitude(stream, TRUTH, t, h, b.truth_q, b.board_rows)
        truth = np.degrees(to_euler(b.truth_q))
        for i, a in enumerate(ANGLES):
            _scalars(stream, f"attitude/{a}/truth", t, h, truth[:, i])
    _scalars(stream, "imu/gyro", t, h, np.degrees(b.gyro))
    _scalars(stream, "imu/accel", t, h, b.accel)
    fresh = np.flatnonzero(b.mag_fresh & np.isfinite(b.mag_gauss).all(axis=1))
    _scalars(stream, "imu/mag", t, h, b.mag_gauss, fresh)
    _scalars(stream, "filter/bias", t, h, np.degrees(b.bias))
    _scalars(stream, "filter/nis", t, h, b.nis)


def log_link(stream: rr.RecordingStream, t_s: float, health: dict, host_s: float | None = None) -> None:
    """One reading of the link's health (the keys of LINK that health has) at device time t_s."""
    stream.set_time(TIMELINE, duration=t_s)
    if host_s is not None:
        stream.set_time(HOST_TIMELINE, timestamp=host_s)
    for k in LINK:
        v = health.get(k)
        if v is not None and math.isfinite(float(v)):
            stream.log(f"link/{k}", rr.Scalars([float(v)]))


def log_event(stream: rr.RecordingStream, t_s: float, text: str, level: str = "INFO",
              host_s: float | None = None) -> None:
    stream.set_time(TIMELINE, duration=t_s)
    if host_s is not None:
        stream.set_time(HOST_TIMELINE, timestamp=host_s)
    stream.log("link/events", rr.TextLog(text, level=level))


def log_link_columns(stream: rr.RecordingStream, t_s: np.ndarray, columns: dict) -> None:
    """Link health over a whole recording: each key of LINK present in columns, sampled at t_s."""
    for k, v in columns.items():
        _scalars(stream, f"link/{k}", t_s, None, v)
