"""What every filter in ``host.ahrs.FILTERS`` returns (``StepResult`` per sample, ``Estimate`` per
run), the arrays its compiled kernel scores against (``reference``, ``errors_from_sums``), and its
one-off compile (``compile_once``)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from host.ahrs.measurement import HEADING, TILT, Measurements
from host.ahrs.metrics import BOTH, LIKELIHOOD, N_ERRORS, AttitudeErrors, rms_errors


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


def run_outputs(n: int, n_diag: int):
    """The per-sample arrays a filter's batch run fills: q (n, 4), bias (n, 3), p_diag (n, 6),
    diag (n, n_diag), status (n,)."""
    return (np.empty((n, 4)), np.empty((n, 3)), np.empty((n, 6)), np.empty((n, n_diag)),
            np.zeros(n, np.uint8))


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
    elif kind == "step":
        module.Online().step(0.0, m.gyro[0], m.accel[0], m.mag[0], True)
    else:
        module.kernel_sums(m, module.Settings().tunable_vector(), which=BOTH | LIKELIHOOD)
    done[kind] = time.perf_counter() - start
    return done[kind]
