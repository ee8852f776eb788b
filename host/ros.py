"""ROS 2's conventions for the toolkit's samples: frames, stamps and the CDR of the few messages a
bag of IMU data holds (``razor-export --rosbag2``, ``razor-import rosbag2``). Pure code.

REP-103 and REP-145: body FLU (x forward, y left, z up), world ENU, rad/s, m/s^2 with +g up at rest
(the specific force, as the toolkit's accelerometer: only the axes differ), tesla. The toolkit's own
FRD / NED stay inside (DESIGN.md); here they are turned into ROS's and back:

- a body vector FRD -> FLU is (x, -y, -z): the rotation of pi about x, ``M``;
- a world vector NED -> ENU is (y, x, -z): the rotation of pi about (1, 1, 0) / sqrt(2), ``A``;
- so an attitude body -> world is R_enu_flu = A R_ned_frd M, as quaternions q_A (x) q (x) q_M.

A message whose fields after its header are all float64 (sensor_msgs Imu, MagneticField,
Temperature; geometry_msgs PoseStamped) has one CDR layout for every message of a topic once its
frame_id is fixed: ``Stamped`` builds and reads a whole topic's messages as one numpy array.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from host.ahrs.quaternion import ENU_TO_NED, conjugate, multiply

GAUSS_PER_TESLA = 1e4
CDR_LE = b"\x00\x01\x00\x00"  # the encapsulation header of little-endian plain CDR (what ROS 2 writes)

Q_FLU_TO_FRD = np.array([0.0, 1.0, 0.0, 0.0])  # q_M: pi about x (its own inverse, up to sign)
Q_NED_TO_ENU = np.array(ENU_TO_NED)  # q_A: pi about (1, 1, 0) / sqrt(2), its own inverse (up to sign)
BODY = np.array([1.0, -1.0, -1.0])  # M's diagonal
WORLD = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # A, a vector NED -> ENU

# the float64 fields after the header of each message type, in the order they are serialised
IMU_FIELDS = 4 + 9 + 3 + 9 + 3 + 9  # orientation xyzw, its covariance, angular velocity, cov., acceleration, cov.
MAG_FIELDS = 3 + 9  # magnetic_field, its covariance
TEMP_FIELDS = 2  # temperature, variance
POSE_FIELDS = 3 + 4  # position, orientation xyzw
ORIENTATION, ORIENTATION_COV, GYRO, GYRO_COV, ACCEL, ACCEL_COV = 0, 4, 13, 16, 25, 28  # Imu's columns


def body_to_flu(v: np.ndarray) -> np.ndarray:
    """Body vectors (N, 3) FRD -> FLU (or back: the map is its own inverse), float64."""
    return np.asarray(v, np.float64) * BODY


def _positive(q: np.ndarray) -> np.ndarray:
    return np.where(q[..., :1] < 0, -q, q)


def q_to_ros(q_ned_frd: np.ndarray) -> np.ndarray:
    """Attitudes [w, x, y, z] body FRD -> NED (N, 4) as body FLU -> ENU, [w, x, y, z], w >= 0."""
    return _positive(multiply(multiply(Q_NED_TO_ENU, q_ned_frd), Q_FLU_TO_FRD))


def q_from_ros(q_enu_flu: np.ndarray) -> np.ndarray:
    """Attitudes [w, x, y, z] body FLU -> ENU (N, 4) as body FRD -> NED, w >= 0."""
    return _positive(multiply(multiply(conjugate(Q_NED_TO_ENU), q_enu_flu), conjugate(Q_FLU_TO_FRD)))


def world_covariance(p_ned: np.ndarray) -> np.ndarray:
    """Covariances of small rotations about the NED axes, (N, 3, 3) or their diagonals (N, 3), as
    row-major 3 x 3 about the ENU axes (N, 9): A P A^T."""
    p = np.asarray(p_ned, np.float64)
    if p.ndim == 2:
        p = p[:, :, None] * np.eye(3)
    return (WORLD @ p @ WORLD.T).reshape(len(p), 9)


def body_covariance(diag_frd) -> np.ndarray:
    """A body vector's per-axis variances (3) FRD as the row-major 3 x 3 covariance in FLU (9,):
    M D M^T is D, M being diagonal with entries +-1."""
    return np.diag(np.asarray(diag_frd, np.float64)).reshape(9)


# --- stamps: the host's UTC from the device's clock -------------------------------------------------


@dataclass(frozen=True)
class ClockFit:
    """Host time against device time, one straight line per segment of the device clock (a board
    restart starts one), the slope shared: host_usec = host0 + offset + slope (t - device0), with
    device0 and host0 the segment's first sample's times. first: each segment's first sample.
    ``stamps_ns`` turns device times into ROS stamps, ``device_usec`` turns them back exactly."""

    slope: float
    first: tuple[int, ...]
    device0: tuple[int, ...]
    host0: tuple[int, ...]
    offset: tuple[float, ...]

    def to_dict(self) -> dict:
        return {"slope": self.slope, "segments": [
            {"first": f, "device0_usec": d, "host0_usec": h, "offset_usec": o}
            for f, d, h, o in zip(self.first, self.device0, self.host0, self.offset)]}

    @classmethod
    def from_dict(cls, doc: dict) -> "ClockFit":
        segs = doc["segments"]
        return cls(float(doc["slope"]), tuple(int(s["first"]) for s in segs),
                   tuple(int(s["device0_usec"]) for s in segs), tuple(int(s["host0_usec"]) for s in segs),
                   tuple(float(s["offset_usec"]) for s in segs))

    def _segment(self, n: int) -> np.ndarray:
        """Each of n samples' segment (the samples the fit was made from)."""
        seg = np.zeros(n, np.int64)
        for k, f in enumerate(self.first[1:], 1):
            seg[f:] = k
        return seg

    def stamps_ns(self, time_usec: np.ndarray) -> np.ndarray:
        """The host's UTC in ns since the epoch of each sample (device times time_usec, in the
        order the fit was made from), int64."""
        seg = self._segment(time_usec.size)
        d0, h0, off = (np.asarray(v)[seg] for v in (self.device0, self.host0, self.offset))
        rel_ns = np.rint((off + self.slope * (time_usec - d0)) * 1000.0).astype(np.int64)
        return h0 * 1000 + rel_ns

    def device_usec(self, stamps_ns: np.ndarray) -> np.ndarray:
        """The device times whose stamps these are (``stamps_ns``'s inverse: exact, the stamps
        rounding to 0.5 ns), int64; each stamp in the segment whose first stamp it follows (they
        increase: ``fit_clock``)."""
        starts = np.asarray(self.host0, np.int64) * 1000 + np.rint(np.asarray(self.offset) * 1000.0).astype(np.int64)
        seg = np.clip(np.searchsorted(starts, stamps_ns, side="right") - 1, 0, None)
        d0, h0, off = (np.asarray(v)[seg] for v in (self.device0, self.host0, self.offset))
        rel_usec = (stamps_ns - h0 * 1000) / 1000.0
        return d0 + np.rint((rel_usec - off) / self.slope).astype(np.int64)


def fit_clock(time_usec: np.ndarray, host_usec: np.ndarray | None, back_tolerance_usec: int) -> ClockFit:
    """The least-squares ClockFit of the host stamps host_usec (int64, N; None: the device's own
    time taken for the host's) on the device times time_usec (int64, N): segments where the device
    time goes back by more than back_tolerance_usec, the slope pooled over them (each with its own
    offset; 1 with fewer than two samples apart); a segment's stamps start after the last one's
    (host time runs on), so the stamps increase wherever the device times do."""
    t = np.asarray(time_usec, np.int64)
    h = t if host_usec is None else np.asarray(host_usec, np.int64)
    cuts = np.flatnonzero(np.diff(t) < -back_tolerance_usec) + 1
    first = np.concatenate(([0], cuts)).astype(np.int64) if t.size else np.zeros(0, np.int64)
    bounds = list(zip(first, np.append(first[1:], t.size)))
    sxx = sxy = 0.0
    means = []
    for lo, hi in bounds:
        x = (t[lo:hi] - t[lo]).astype(np.float64)
        y = (h[lo:hi] - h[lo]).astype(np.float64)
        mx, my = float(x.mean()), float(y.mean())
        sxx += float(((x - mx) ** 2).sum())
        sxy += float(((x - mx) * (y - my)).sum())
        means.append((mx, my))
    slope = sxy / sxx if sxx > 0 and sxy > 0 else 1.0
    offsets, host0, last = [], [], None
    for (lo, hi), (mx, my) in zip(bounds, means):
        off = my - slope * mx
        if last is not None:  # never before the segment before's last stamp
            off = max(off, last - h[lo] + 1.0)
        offsets.append(off)
        host0.append(int(h[lo]))
        last = h[lo] + off + slope * float(t[hi - 1] - t[lo])
    return ClockFit(slope, tuple(int(f) for f in first), tuple(int(t[f]) for f in first), tuple(host0),
                    tuple(offsets))


# --- CDR of the stamped float64 messages ----------------------------------------------------------


def _align(n: int, to: int) -> int:
    return (n + to - 1) // to * to


class Stamped:
    """The CDR layout of a message of a std_msgs/Header (stamp, frame_id) then k float64s, for one
    frame_id: every message of a topic the same bytes long. ``encode`` builds n messages at once,
    ``decode`` reads them (None where the messages are not of this layout: another encapsulation,
    a frame_id of another length; a caller then deserialises them one by one)."""

    def __init__(self, frame_id: str, k: int):
        name = frame_id.encode() + b"\0"
        self.frame = name
        self.k = k
        start = _align(12 + len(name), 8)  # after sec, nanosec, the string's length and bytes; CDR aligns doubles to 8
        self.dtype = np.dtype({"names": ["cdr", "sec", "nanosec", "length", "frame", "values"],
                               "formats": ["V4", "<i4", "<u4", "<u4", f"V{len(name)}", ("<f8", (k,))],
                               "offsets": [0, 4, 8, 12, 16, 4 + start], "itemsize": 4 + start + 8 * k})

    @property
    def size(self) -> int:
        return self.dtype.itemsize

    def encode(self, stamps_ns: np.ndarray, values: np.ndarray) -> np.ndarray:
        """n messages (uint8 (n, size)) stamped stamps_ns (int64 ns since the epoch) carrying
        values (n, k) float64."""
        n = stamps_ns.size
        out = np.zeros(n, self.dtype)
        out["cdr"] = np.frombuffer(CDR_LE, "V4")[0]
        out["sec"], out["nanosec"] = np.divmod(stamps_ns, 1_000_000_000)
        out["length"] = len(self.frame)
        out["frame"] = np.frombuffer(self.frame, f"V{len(self.frame)}")[0]
        out["values"] = values
        return out.view(np.uint8).reshape(n, self.size)

    def decode(self, raw: bytes, n: int) -> tuple[np.ndarray, np.ndarray] | None:
        """n messages of this layout laid end to end in raw: (stamps ns int64 (n,), values (n, k));
        None unless all n are of it."""
        if len(raw) != n * self.size:
            return None
        a = np.frombuffer(raw, self.dtype, count=n)
        if not ((a["cdr"] == np.frombuffer(CDR_LE, "V4")[0]).all() and (a["length"] == len(self.frame)).all()):
            return None
        stamps = a["sec"].astype(np.int64) * 1_000_000_000 + a["nanosec"]
        return stamps, np.array(a["values"])

    @classmethod
    def of_message(cls, raw: bytes, k: int) -> "Stamped | None":
        """The layout of the message raw (its frame_id read from it) with k float64s; None when raw
        is not little-endian plain CDR of a header and k float64s."""
        if len(raw) < 16 or bytes(raw[:4]) != CDR_LE:
            return None
        length = int.from_bytes(raw[12:16], "little")
        if length < 1 or 16 + length > len(raw) or raw[16 + length - 1] != 0:
            return None
        try:
            frame_id = bytes(raw[16:16 + length - 1]).decode()
        except UnicodeDecodeError:
            return None
        layout = cls(frame_id, k)
        return layout if layout.size == len(raw) else None
