"""What every filter in ``host.ahrs.FILTERS`` returns (``StepResult`` per sample, ``Estimate`` per
run, with the status bits of ``STATUS``) and the arrays its compiled kernel scores against
(``reference``, ``errors_from_sums``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from host.ahrs.measurement import Measurements
from host.ahrs.metrics import N_ERRORS, AttitudeErrors, rms_errors

# A sample's status bits, one table for every filter (Estimate.status, StepResult.status; the
# status column of razor-ahrs's CSV): what the filter did with the sample.
STATUS = {
    "INITIALISED": 1,  # the attitude initialised from it
    "PREDICTED": 2,  # the state propagated over its interval
    "BRIDGED": 4,  # a gap longer than gap_s before it: no rate integrated over it
    "SKIPPED": 8,  # not used: a non-finite gyro or a time that does not increase
    "ACCEL_UPDATE": 16,  # the accelerometer's tilt measured
    "MAG_UPDATE": 32,  # the magnetometer's heading measured
    "TILT_ONLY": 64,  # the thesis EKF: an update without heading (no usable field, or near vertical)
    "RECHARTED": 128,  # the thesis EKF: its Euler chart moved away from gimbal lock
    "REST": 256,  # the MEKF: the board at rest, its gyro a measurement of the bias
    "MAG_REJECTED": 512,  # the MEKF: the field rejected (its norm or dip departs from the reference)
    "WITNESS": 1024,  # the MEKF: the field's rotation in the body frame measured the gyro's bias
}
(INITIALISED, PREDICTED, BRIDGED, SKIPPED, ACCEL_UPDATE, MAG_UPDATE, TILT_ONLY, RECHARTED, REST,
 MAG_REJECTED, WITNESS) = STATUS.values()


@dataclass(frozen=True)
class StepResult:
    """One step's output: q (4) body -> NED; bias (3) rad/s; p_diag (6) the state covariance's
    diagonal; nis and its degrees of freedom (NaN without an update); innovation (3, the filter's
    own: the thesis EKF's quaternion vector part, the MEKF's gravity x, y and heading); status bits."""

    q: np.ndarray
    bias: np.ndarray
    p_diag: np.ndarray
    nis: float
    nis_dof: float
    innovation: np.ndarray
    status: int


@dataclass(frozen=True)
class Estimate:
    """A filter run over a recording: t_s (N,) s; q (N, 4) body -> NED (NaN before the filter
    starts); bias (N, 3) rad/s; p_diag (N, 6) state covariance diagonal; nis (N,), nis_dof (N,)
    (NaN where no update); innovation (N, 3); log_det_s (N,) log det of the innovation covariance;
    status (N,) bits; counters; bridged_s (time spent in bridged gaps); heading_measured (False:
    no usable magnetometer, heading is free); elapsed_s; rows: the samples of the recording whose
    outputs these are, when not every sample's (``Filter.run(every=...)``)."""

    filter: str
    t_s: np.ndarray
    q: np.ndarray
    bias: np.ndarray
    p_diag: np.ndarray
    nis: np.ndarray
    nis_dof: np.ndarray
    innovation: np.ndarray
    log_det_s: np.ndarray
    status: np.ndarray
    counters: dict
    bridged_s: float
    heading_measured: bool
    elapsed_s: float
    rows: np.ndarray | None = None


def reference(m: Measurements, mask=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q_ref (N, 4), euler_ref (N, 3), counted (N,) bool) for a kernel: the truth, its angles and
    the samples that count (truth finite and mask true); zeros and none counted without truth."""
    n = len(m)
    if m.truth_q is None:
        return np.zeros((n, 4)), np.zeros((n, 3)), np.zeros(n, bool)
    counted = np.isfinite(m.truth_q).all(axis=1)
    if mask is not None:
        counted &= np.asarray(mask, bool)
    return m.truth_q, m.truth_euler, counted


def errors_from_sums(sums: np.ndarray, m: Measurements, mask=None) -> list[AttitudeErrors]:
    """A kernel's sums (K, N_SUMS) as one AttitudeErrors per parameter set."""
    if m.truth_q is None:
        raise ValueError("errors need a recording with ground truth")
    asked = int(reference(m, mask)[2].sum())
    return [rms_errors(row[:N_ERRORS], int(row[N_ERRORS]), asked) for row in sums]
