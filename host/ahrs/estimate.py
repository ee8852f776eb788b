"""What every filter in ``host.ahrs.FILTERS`` returns (``StepResult`` per sample, ``Estimate`` per
run, with the status bits of ``STATUS``), the arrays its compiled kernel scores against
(``reference``, ``errors_from_sums``), and its one-off compile (``compile_once``)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from host.ahrs.measurement import HEADING, TILT, Measurements
from host.ahrs.metrics import BOTH, LIKELIHOOD, N_ERRORS, AttitudeErrors, rms_errors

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
}
(INITIALISED, PREDICTED, BRIDGED, SKIPPED, ACCEL_UPDATE, MAG_UPDATE, TILT_ONLY, RECHARTED, REST,
 MAG_REJECTED) = STATUS.values()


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
    no usable magnetometer, heading is free); elapsed_s."""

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


class OnlineFilter:
    """What every filter module offers as ``Online``: the filter one sample at a time (live use:
    razor-view, razor-log --view), the same compiled step as its batch ``run``. A filter's subclass
    sets ``name`` and ``COUNTERS`` and gives ``_raw(t, gyro, accel, mag, fresh)`` (one raw sample
    through the compiled step: its status bits), ``_initialised()``, ``_now()`` ((q, bias, P, diag)
    of its state) and ``_counts()``."""

    name = ""
    COUNTERS: tuple = ()

    def step(self, t_s: float, gyro, accel, mag=None, mag_fresh: bool = True) -> StepResult:
        """One sample: time t_s (s), gyro (3) rad/s, accel (3) m/s^2 specific force, mag (3) gauss
        or None (FRD body frame); mag_fresh False when the magnetometer was not updated."""
        fresh = mag is not None and bool(mag_fresh)
        m = np.asarray(mag, dtype=np.float64) if mag is not None else np.zeros(3)
        status = int(self._raw(float(t_s), np.asarray(gyro, dtype=np.float64),
                               np.asarray(accel, dtype=np.float64), m, fresh))
        if not self._initialised():
            nan3 = np.full(3, np.nan)
            return StepResult(np.full(4, np.nan), nan3, np.full(6, np.nan), math.nan, math.nan, nan3, status)
        q, bias, P, diag = self._now()
        return StepResult(q=np.array(q, dtype=np.float64), bias=np.array(bias, dtype=np.float64),
                          p_diag=np.diag(P).copy(), nis=float(diag[0]),
                          nis_dof=float(diag[1]) if diag[0] == diag[0] else math.nan,
                          innovation=diag[2:5].copy(), status=status)

    @property
    def counters(self) -> dict:
        return dict(zip(self.COUNTERS, (int(c) for c in self._counts())))


def run_filter(name: str, counters: tuple, m: Measurements, n_diag: int, kernel) -> Estimate:
    """A filter's batch run over prepared measurements: ``kernel(q, bias, p_diag, diag, status)``
    fills the per-sample arrays (``run_outputs``) and returns (counts, seconds bridged); timed
    apart from its compile (the caller's ``compile_seconds`` first)."""
    q, bias, pdiag, diag, status = run_outputs(len(m), n_diag)
    start = time.perf_counter()
    counts, bridged = kernel(q, bias, pdiag, diag, status)
    elapsed = time.perf_counter() - start
    return Estimate(filter=name, t_s=m.t_s, q=q, bias=bias, p_diag=pdiag, nis=diag[:, 0],
                    nis_dof=np.where(np.isfinite(diag[:, 0]), diag[:, 1], np.nan), innovation=diag[:, 2:5],
                    log_det_s=diag[:, 5], status=status, counters=dict(zip(counters, (int(c) for c in counts))),
                    bridged_s=float(bridged), heading_measured=m.heading_measured, elapsed_s=elapsed)


def run_outputs(n: int, n_diag: int):
    """The per-sample arrays a filter's batch run fills: q (n, 4), bias (n, 3), p_diag (n, 6),
    diag (n, n_diag), status (n,)."""
    return (np.empty((n, 4)), np.empty((n, 3)), np.empty((n, 6)), np.empty((n, n_diag)),
            np.zeros(n, np.uint16))


def kernel_thetas(thetas, tunables, m: Measurements, which: int) -> np.ndarray:
    """Parameter sets for a kernel as a (K, len(tunables)) C array; ValueError for the wrong width,
    or for errors asked of a recording without truth."""
    thetas = np.ascontiguousarray(np.atleast_2d(thetas), dtype=np.float64)
    if thetas.shape[1] != len(tunables):
        raise ValueError(f"thetas must have {len(tunables)} columns, got {thetas.shape}")
    if which & BOTH and m.truth_q is None:
        raise ValueError("errors against truth need a recording with ground truth")
    return thetas


def errors_from_sums(sums: np.ndarray, m: Measurements, mask=None) -> list[AttitudeErrors]:
    """A kernel's sums (K, N_SUMS) as one AttitudeErrors per parameter set."""
    if m.truth_q is None:
        raise ValueError("errors need a recording with ground truth")
    asked = int(reference(m, mask)[2].sum())
    return [rms_errors(row[:N_ERRORS], int(row[N_ERRORS]), asked) for row in sums]


def compile_once(module, kind: str, done: dict) -> float:
    """Load (from the on-disk cache) or compile a filter module's machine code for ``run``,
    ``evaluate`` or ``step`` (``Online``) on a tiny input, once per process (``done`` remembers);
    returns the seconds it took (0 once done), so that the filter's timings can exclude it."""
    if kind in done:
        return 0.0
    start = time.perf_counter()
    n = 3
    m = Measurements(t_s=np.arange(n) * 0.01, gyro=np.zeros((n, 3)), accel=np.tile([0.0, 0, -9.8], (n, 1)),
                     mag=np.tile([0.2, 0, 0.4], (n, 1)), flags=np.full(n, TILT | HEADING, np.uint8),
                     angles=np.zeros((n, 3)), z4=np.tile([1.0, 0, 0, 0], (n, 1)), jac=np.zeros((n, 12)),
                     truth_q=np.tile([1.0, 0, 0, 0], (n, 1)), declination_rad=0.0)
    done[kind] = math.nan  # taken: the calls below time nothing twice
    if kind == "run":
        module.run(m)
    elif kind == "smooth":
        module.run(m, smooth=True)
    elif kind == "step":
        module.Online().step(0.0, m.gyro[0], m.accel[0], m.mag[0], True)
    else:
        module.kernel_sums(m, module.Settings().tunable_vector(), which=BOTH | LIKELIHOOD)
    done[kind] = time.perf_counter() - start
    return done[kind]
