"""BROAD trials (Laidig, Caruso, Cereatti, Seel 2021, CC BY 4.0) as toolkit recordings.

A trial (`.mat`) holds the myon aktos-t's gyro (rad/s), accelerometer (specific force, m/s^2,
about +9.81 on the axis pointing up at rest) and magnetometer (uT) in the sensor frame, the
optical truth as sensor -> ENU quaternions (heading referenced to magnetic north; NaN where
tracking dropped out), and ``movement``, the samples that count in the error.

The recording keeps the data, in the toolkit's conventions:

- **body frame FRD**: the sensor frame turned 180 deg about its x axis (y and z negated), so that
  level and at rest the accelerometer's z reads about -9.81, as DESIGN.md has it. A fixed change
  of body frame applied to the estimate and the truth alike leaves BROAD's error angles unchanged.
- **truth body -> NED**: q_ned = c_enu_ned * q_enu * conj(q_body_sensor); NaN rows stay NaN (no
  ATT_POS_MOCAP is written for them: missing, not invented). The declination is 0 (magnetic
  north is the reference).
- the magnetometer in uT (``mag_unit``; the tlog carries gauss, HIGHRES_IMU's unit);
- time: sample k at k * 1e6 / rate microseconds of device time (the trials have no clock of
  their own), from 1 s;
- the movement mask as run-length segments of device time in the manifest (``score_mask``), with
  the trial's provenance and licence (``provenance``).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from dataclasses import dataclass

import numpy as np

from host.ahrs.quaternion import ENU_TO_NED, conjugate, enu_to_ned, multiply
from protocol import RazorError, Recording
from protocol.recording import IMU_FIELDS, TEMP_FIELD

KEYS = ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "movement", "sampling_rate")
Q_BODY_TO_SENSOR = np.array([0.0, 1.0, 0.0, 0.0])  # 180 deg about x: FRD body -> BROAD sensor
T0_USEC = 1_000_000
LICENCE = "CC BY 4.0"
CITATION = ('D. Laidig, M. Caruso, A. Cereatti, T. Seel, "BROAD - A Benchmark for Robust Inertial '
            'Orientation Estimation", Data 6(7):72, 2021, doi:10.3390/data6070072')
SOURCE = "https://github.com/dlaidig/broad (data_mat/)"
LONG_DROPOUT_S = 1.0
FLOAT32_MAX = float(np.finfo(np.float32).max)  # HIGHRES_IMU's fields
MAX_TIME_USEC = 2**62  # a trial's last time, well inside the tlog's int64


class BroadError(RazorError):
    """A file that is not a readable BROAD trial."""


@dataclass
class Trial:
    name: str
    rate_hz: float
    gyro: np.ndarray  # (N, 3) rad/s, sensor frame
    accel: np.ndarray  # (N, 3) m/s^2
    mag_ut: np.ndarray  # (N, 3) uT
    truth_enu: np.ndarray  # (N, 4) sensor -> ENU, NaN rows missing
    movement: np.ndarray  # (N,) bool
    info: str = ""


@dataclass(frozen=True)
class Coverage:
    """Truth coverage: over all samples and over the movement samples; the longest dropout."""

    all: float
    movement: float
    longest_dropout_s: float
    dropouts: int
    longest_movement_dropout_s: float  # truth missing while the samples count

    def as_dict(self) -> dict:
        return {"all": self.all, "movement": self.movement,
                "longest_dropout_s": self.longest_dropout_s, "dropouts": self.dropouts,
                "longest_movement_dropout_s": self.longest_movement_dropout_s}


def read_trial(path) -> Trial:
    """A BROAD .mat file; BroadError names what is wrong (missing keys, shapes, a damaged file)."""
    path = os.fspath(path)
    name = os.path.splitext(os.path.basename(path))[0]
    if os.path.isdir(path):
        raise BroadError(f"{path} is a folder, not a .mat file")
    d = _loadmat(path)
    missing = [k for k in KEYS if k not in d]
    if missing:
        have = ", ".join(k for k in d if not k.startswith("__")) or "nothing"
        raise BroadError(f"{path}: not a BROAD trial: missing {', '.join(missing)} (it has {have})")
    for key in KEYS:
        _numbers(path, key, d[key])
    n = d["imu_gyr"].shape[0] if d["imu_gyr"].ndim == 2 else -1
    shapes = {"imu_gyr": (n, 3), "imu_acc": (n, 3), "imu_mag": (n, 3), "opt_quat": (n, 4)}
    for key, shape in shapes.items():
        if d[key].shape != shape:
            raise BroadError(f"{path}: {key} has shape {d[key].shape}, expected {shape}")
    movement = np.asarray(d["movement"]).reshape(-1)
    if movement.size != n:
        raise BroadError(f"{path}: movement has {movement.size} samples, the IMU {n}")
    rate = float(d["sampling_rate"].reshape(-1)[0]) if d["sampling_rate"].size else float("nan")
    # one sample per microsecond at most (the tlog's time step), and times that fit its 64 bits
    if not (np.isfinite(rate) and n * 1e6 / MAX_TIME_USEC < rate <= 1e6) or n < 2:
        raise BroadError(f"{path}: sampling_rate {rate} and {n} samples: nothing to import")
    for key in ("imu_gyr", "imu_acc", "imu_mag"):
        if not np.isfinite(d[key]).all():
            raise BroadError(f"{path}: {key} has non-finite values")
        if (np.abs(d[key]) > FLOAT32_MAX).any():
            raise BroadError(f"{path}: {key} has values beyond what a tlog's float32 holds")
    q = d["opt_quat"]
    norm = np.linalg.norm(np.where(np.abs(q) > 2.0, 0.0, q), axis=1)  # NaN rows (dropouts) stay NaN
    if (np.abs(q) > 2.0).any() or (norm < 0.5).any():
        raise BroadError(f"{path}: opt_quat has rows that are no rotation (a component beyond 2, or a norm below 0.5)")
    info = d.get("info")
    return Trial(name=name, rate_hz=rate, gyro=np.asarray(d["imu_gyr"], np.float64),
                 accel=np.asarray(d["imu_acc"], np.float64), mag_ut=np.asarray(d["imu_mag"], np.float64),
                 truth_enu=np.asarray(d["opt_quat"], np.float64), movement=movement.astype(bool),
                 info=str(info.reshape(-1)[0]) if info is not None and info.size else "")


def _loadmat(path: str) -> dict:
    """scipy.io.loadmat in a child process: on some damaged files its reader crashes the process
    (scipy 1.17.1: a segmentation fault in _mio5's read_var_array, found by tests/test_fuzz_inputs.py),
    which must cost one line, not the program."""
    ctx = multiprocessing.get_context("fork")
    receive, send = ctx.Pipe(duplex=False)
    child = ctx.Process(target=_loadmat_child, args=(path, send))
    child.start()
    send.close()
    try:
        kind, value = receive.recv()
    except EOFError:  # the child died before it could answer
        kind, value = "crash", None
    finally:
        receive.close()
        child.join()
    if kind == "missing":
        raise BroadError(f"{path}: no such file")
    if kind == "crash":
        how = signal.Signals(-child.exitcode).name if child.exitcode and child.exitcode < 0 else child.exitcode
        raise BroadError(f"{path}: not a readable MATLAB file (damaged: scipy's reader crashed, {how})")
    if kind == "error":
        raise BroadError(f"{path}: not a readable MATLAB file (truncated or damaged? {value})")
    return value


def _loadmat_child(path: str, send) -> None:
    import faulthandler

    import scipy.io

    faulthandler.disable()  # a crash here is the parent's one line, not a dump on stderr
    try:
        send.send(("ok", scipy.io.loadmat(path)))
    except FileNotFoundError:
        send.send(("missing", None))
    except Exception as exc:  # scipy raises ValueError, MatReadError, TypeError... on damaged files
        send.send(("error", str(exc)))
    finally:
        send.close()


def _numbers(path, key: str, value) -> None:
    """A field that must be an array of real numbers (MATLAB can hold text, cells, structs there)."""
    if not isinstance(value, np.ndarray) or value.dtype.kind not in "biuf":
        kind = value.dtype if isinstance(value, np.ndarray) else type(value).__name__
        raise BroadError(f"{path}: {key} is not an array of real numbers ({kind})")


def sensor_to_body(v: np.ndarray) -> np.ndarray:
    """Vectors in BROAD's sensor frame as FRD body vectors (180 deg about x)."""
    return v * np.array([1.0, -1.0, -1.0])


def truth_to_ned(q_enu: np.ndarray) -> np.ndarray:
    """Sensor -> ENU quaternions as FRD body -> NED ones (NaN rows stay NaN)."""
    return enu_to_ned(multiply(q_enu, Q_BODY_TO_SENSOR))


def truth_to_enu(q_ned: np.ndarray) -> np.ndarray:
    """The inverse of truth_to_ned: body -> NED back to BROAD's sensor -> ENU."""
    return multiply(multiply(conjugate(np.array(ENU_TO_NED)), q_ned), conjugate(Q_BODY_TO_SENSOR))


def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Starts and (exclusive) ends of the runs of True in mask."""
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)


def coverage(trial: Trial) -> Coverage:
    have = np.isfinite(trial.truth_enu).all(axis=1)
    mov = trial.movement
    starts, ends = _runs(~have)
    m_starts, m_ends = _runs(~have & mov)
    return Coverage(all=float(have.mean()), movement=float(have[mov].mean()) if mov.any() else 0.0,
                    longest_dropout_s=float((ends - starts).max() / trial.rate_hz) if starts.size else 0.0,
                    dropouts=int(starts.size),
                    longest_movement_dropout_s=float((m_ends - m_starts).max() / trial.rate_hz)
                    if m_starts.size else 0.0)


def segments(mask: np.ndarray, time_usec: np.ndarray) -> list[list[int]]:
    """Run-length [first, last] device times (us) of the samples where mask is true."""
    starts, ends = _runs(mask)
    return [[int(time_usec[a]), int(time_usec[b - 1])] for a, b in zip(starts, ends)]


def to_recording(trial: Trial) -> tuple[Recording, dict]:
    """The trial as a Recording, and the manifest's extra keys (provenance, score_mask)."""
    n = trial.gyro.shape[0]
    time_usec = T0_USEC + np.round(np.arange(n) * 1e6 / trial.rate_hz).astype(np.int64)
    fields = np.full(n, IMU_FIELDS & ~TEMP_FIELD, np.uint16)  # every field fresh; no temperature
    rec = Recording(time_usec=time_usec, gyro=sensor_to_body(trial.gyro),
                    accel=sensor_to_body(trial.accel), mag=sensor_to_body(trial.mag_ut),
                    temperature=np.full(n, np.nan), fields_updated=fields,
                    truth_q=truth_to_ned(trial.truth_enu), mag_unit="uT",
                    meta={"params": {"IMU_ODR_HZ": trial.rate_hz}})
    cov = coverage(trial)
    extra = {
        "provenance": {"dataset": "BROAD", "trial": trial.name, "source": SOURCE, "licence": LICENCE,
                       "citation": CITATION, "sensor": "myon aktos-t", "truth": "OptiTrack, 8 cameras",
                       "body_frame": "FRD: BROAD's sensor frame turned 180 deg about x",
                       "truth_frame": "NED, heading from magnetic north (declination 0)",
                       "magnetometer": "uT in the trial; gauss in the tlog, HIGHRES_IMU's unit",
                       "info": trial.info, "truth_coverage": cov.as_dict(), "rate_hz": trial.rate_hz},
        "score_mask": {"name": "movement", "samples": int(trial.movement.sum()),
                       "segments_usec": segments(trial.movement, time_usec)},
        # the truth's heading is magnetic: its "declination" is 0 (BROAD's magnetometer is calibrated)
        "site": {"declination_deg": 0.0},
    }
    return rec, extra
