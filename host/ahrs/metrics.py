"""Attitude error metrics: the thesis's overall error and BROAD's error angles. The one place they are
computed: the command-line programs, the tuner's compiled fitness and the benchmarks all use it.

Frames: the estimate and the reference are attitudes of the same body frame in the same navigation
frame, both as q = [w, x, y, z] body -> nav. In this toolkit that frame is NED (DESIGN.md); BROAD's
truth is sensor -> ENU and is converted to NED on import. The BROAD angles are unchanged by that
conversion (it rotates the error axis, swapping x and y and negating z, which keeps |w| and |z|),
and the thesis's angles are taken in NED.

- thesis (``../shared/THESIS_NOTES.md``): RMSE of the roll, pitch and heading differences (ZYX Euler
  angles of each; the heading difference wrapped to +-180 degrees), and overall =
  sqrt(RMSE_roll^2 + RMSE_pitch^2 + RMSE_heading^2).
- BROAD (Laidig et al. 2021, ``../shared/datasets/broad/README.md``): q_err = q_est conj(q_ref) in the
  navigation frame; total = 2 acos(|w|), heading = 2 atan(|z / w|), inclination =
  2 acos(sqrt(w^2 + z^2)); each as an RMSE over the samples that count.

Samples count where both attitudes are finite and the optional mask is true.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from host.ahrs.quaternion import q_conj, q_mul, q_to_euler
from host.ahrs.vecmath import acos, atan2, select

N_ERRORS = 6  # roll, pitch, heading (thesis), total, heading, inclination (BROAD)
THESIS, BROAD, BOTH = 1, 2, 3  # which errors a compiled kernel accumulates
LIKELIHOOD = 4  # ... and the innovations' NIS + log det S (needs no truth)


@njit(cache=True, error_model="numpy", inline="always")
def angle_difference(a, b):
    """a - b wrapped to [-pi, pi) for angles a, b in [-pi, pi]."""
    d = a - b
    return select(d >= math.pi, d - 2.0 * math.pi, select(d < -math.pi, d + 2.0 * math.pi, d))


@njit(cache=True, error_model="numpy", inline="always")
def euler_errors(q_est, euler_ref):
    """The thesis's per-sample errors (rad): roll, pitch and wrapped heading of q_est minus the
    reference ZYX angles euler_ref (roll, pitch, yaw)."""
    r, p, y = q_to_euler(q_est)
    return angle_difference(r, euler_ref[0]), p - euler_ref[1], angle_difference(y, euler_ref[2])


@njit(cache=True, error_model="numpy", inline="always")
def broad_errors(q_est, q_ref):
    """BROAD's per-sample error angles (rad): total, heading, inclination of q_est conj(q_ref)."""
    e = q_mul(q_est, q_conj(q_ref))
    n = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2] + e[3] * e[3])
    w, z = abs(e[0]) / n, abs(e[3]) / n
    wz = math.sqrt(w * w + z * z)
    return 2.0 * acos(select(w > 1.0, 1.0, w)), 2.0 * atan2(z, w), 2.0 * acos(select(wz > 1.0, 1.0, wz))


@njit(cache=True, inline="always")
def accumulate_errors(sums, at, stride, q_est, euler_ref, q_ref, which):
    """A compiled kernel's error sums for a counted sample, against the reference's ZYX angles
    euler_ref (3-tuple) and its quaternion q_ref (4-tuple), sum k at
    sums[k * stride + at] (one filter: at 0, stride 1; lane l of L: at l, stride L): the thesis's
    squared roll, pitch and heading errors into sums 0-2 (which & THESIS), BROAD's total, heading
    and inclination into sums 3-5 (which & BROAD), and the sample counted in sum 6. Every filter's
    kernel adds its errors here; without branches (``host.ahrs.vecmath``), so that a loop over
    lanes vectorises."""
    if which & THESIS:
        e = euler_errors(q_est, euler_ref)
        sums[at] += e[0] * e[0]
        sums[stride + at] += e[1] * e[1]
        sums[2 * stride + at] += e[2] * e[2]
    if which & BROAD:
        e = broad_errors(q_est, q_ref)
        sums[3 * stride + at] += e[0] * e[0]
        sums[4 * stride + at] += e[1] * e[1]
        sums[5 * stride + at] += e[2] * e[2]
    sums[6 * stride + at] += 1.0


@njit(cache=True)
def sample_errors(q_est, q_ref):
    """The six per-sample error angles (rad): ``euler_errors`` then ``broad_errors``."""
    a = euler_errors(q_est, q_to_euler(q_ref))
    b = broad_errors(q_est, q_ref)
    return a[0], a[1], a[2], b[0], b[1], b[2]


@njit(cache=True)
def _sample_errors_rows(q_est, q_ref, mask, out):
    used = np.zeros(q_est.shape[0], dtype=np.bool_)
    for i in range(q_est.shape[0]):
        if not mask[i]:
            continue
        ok = True
        for k in range(4):
            if not (math.isfinite(q_est[i, k]) and math.isfinite(q_ref[i, k])):
                ok = False
        if ok:
            e = sample_errors((q_est[i, 0], q_est[i, 1], q_est[i, 2], q_est[i, 3]),
                              (q_ref[i, 0], q_ref[i, 1], q_ref[i, 2], q_ref[i, 3]))
            for k in range(N_ERRORS):
                out[i, k] = e[k]
            used[i] = True
    return used


@dataclass(frozen=True)
class AttitudeErrors:
    """RMSE in degrees. Thesis: roll, pitch, heading, overall. BROAD: total, heading_broad,
    inclination. samples: how many counted; coverage: samples / samples asked for (mask)."""

    roll: float
    pitch: float
    heading: float
    overall: float
    total: float
    heading_broad: float
    inclination: float
    samples: int
    coverage: float

    def rmse_deg(self) -> dict:
        return {"roll": self.roll, "pitch": self.pitch, "heading": self.heading, "overall": self.overall}

    def error_deg(self) -> dict:
        return {"total": self.total, "heading": self.heading_broad, "inclination": self.inclination}


def per_sample_errors(q_est, q_ref, mask=None) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample error angles (N, 6) in rad (NaN where not counted) and the counted mask (N,)."""
    q_est = np.ascontiguousarray(q_est, dtype=np.float64)
    q_ref = np.ascontiguousarray(q_ref, dtype=np.float64)
    if q_est.shape != q_ref.shape or q_est.ndim != 2 or q_est.shape[1] != 4:
        raise ValueError(f"estimate {q_est.shape} and reference {q_ref.shape} must both be (N, 4)")
    mask = np.ones(q_est.shape[0], bool) if mask is None else np.asarray(mask, bool)
    out = np.full((q_est.shape[0], N_ERRORS), np.nan)
    used = _sample_errors_rows(q_est, q_ref, mask, out)
    return out, used


def rms_errors(sums_sq: np.ndarray, samples: int, asked: int) -> AttitudeErrors:
    """AttitudeErrors from the sums of squared per-sample errors (rad^2, the six of
    ``sample_errors``): the form the compiled kernels accumulate."""
    if samples == 0:
        rms = np.full(N_ERRORS, np.nan)
    else:
        rms = np.degrees(np.sqrt(np.asarray(sums_sq, dtype=np.float64) / samples))
    return AttitudeErrors(roll=float(rms[0]), pitch=float(rms[1]), heading=float(rms[2]),
                          overall=float(math.sqrt(rms[0] ** 2 + rms[1] ** 2 + rms[2] ** 2)),
                          total=float(rms[3]), heading_broad=float(rms[4]), inclination=float(rms[5]),
                          samples=int(samples), coverage=float(samples / asked) if asked else 0.0)


def attitude_errors(q_est, q_ref, mask=None) -> AttitudeErrors:
    """Thesis and BROAD RMSE (degrees) of estimate q_est against reference q_ref, both (N, 4) body ->
    NED [w, x, y, z], over the samples where both are finite and ``mask`` (N,) is true."""
    err, used = per_sample_errors(q_est, q_ref, mask)
    asked = int(np.count_nonzero(np.ones(len(used), bool) if mask is None else np.asarray(mask, bool)))
    return rms_errors(np.sum(err[used] ** 2, axis=0), int(used.sum()), asked)
