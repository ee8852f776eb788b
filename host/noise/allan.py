"""Overlapping Allan deviation of rate samples, with confidence intervals from equivalent degrees
of freedom.

For rate samples y_i (i = 0..N-1) at interval tau0, the phase x_k = tau0 * sum_{i<k} y_i has N + 1
points, and the overlapping Allan variance at tau = m tau0 is (NIST SP 1065, eq. 14)

    sigma^2(tau) = sum_{k=0}^{N+1-2m-1} (x_{k+2m} - 2 x_{k+m} + x_k)^2 / (2 m^2 tau0^2 (N + 1 - 2m)).

The confidence interval is chi-squared with the "simple" equivalent degrees of freedom of SP 1065
table 5 for the noise type that the curve's local slope shows (white FM for angle random walk,
flicker FM at the bias-instability floor, random-walk FM for rate random walk), not the
sigma / sqrt(n) of many IMU tools, which is far too narrow at long tau.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from protocol.jit import njit, prange
from scipy.special import gammaincinv

ONE_SIGMA = 0.6826894921370859  # a +-1 sigma interval


@dataclass(frozen=True)
class AllanResult:
    """taus_s, adev (unit of the samples), m (cluster sizes), n_terms (second differences
    averaged), alpha (noise type used for the EDF: 2 white PM, 1 flicker PM, 0 white FM,
    -1 flicker FM, -2 random-walk FM), edf, ci_low / ci_high (the interval's bounds on adev)."""

    taus_s: np.ndarray
    adev: np.ndarray
    m: np.ndarray
    n_terms: np.ndarray
    alpha: np.ndarray
    edf: np.ndarray
    ci_low: np.ndarray
    ci_high: np.ndarray
    confidence: float
    rate_hz: float
    n_samples: int

    @property
    def slope(self) -> np.ndarray:
        return local_slope(self.taus_s, self.adev)


def cluster_sizes(n_samples: int, per_decade: int = 10, min_clusters: int = 10) -> np.ndarray:
    """Log-spaced cluster sizes m from 1 to n / min_clusters (beyond that fewer than about
    min_clusters independent clusters remain and the estimate means little)."""
    m_max = max(1, n_samples // min_clusters)
    decades = math.log10(m_max) if m_max > 1 else 0.0
    m = np.unique(np.round(np.logspace(0, decades, int(decades * per_decade) + 1)).astype(np.int64))
    return m[(m >= 1) & (m <= m_max)]


_BLOCK = 4096  # phase points per block: 32 kB, held in L1 while every cluster size visits it


@njit(cache=True, nogil=True)
def _phase(y, mean, tau0, x):
    """The phase x[0] = 0, x[k] = tau0 sum_{i<k} (y_i - mean), shape (N + 1,), in one pass and with
    the roundings of numpy's subtract, multiply and cumsum (no fastmath)."""
    x[0] = 0.0
    acc = 0.0
    for i in range(y.size):
        acc += (y[i] - mean) * tau0
        x[i + 1] = acc


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def _pair_sums(x0, a1, a2, b1, b2):
    """sum (a2 - 2 a1 + x0)^2 and sum (b2 - 2 b1 + x0)^2: two cluster sizes share the loads of x0,
    and two sums give the core more to do at once."""
    sa = sb = 0.0
    for i in range(x0.size):
        da = a2[i] - 2.0 * a1[i] + x0[i]
        db = b2[i] - 2.0 * b1[i] + x0[i]
        sa += da * da
        sb += db * db
    return sa, sb


@njit(cache=True, parallel=True, nogil=True, fastmath=True)
def _avar_sums(x, ms):
    """sum_k (x[k+2m] - 2 x[k+m] + x[k])^2 for each cluster size m in ms (ascending). One pass over x
    in blocks of k that every m visits in turn, two at a time, so x comes from memory once, not once
    per m; the cores take the blocks in halves, in one parallel region. Slices, not x[k + m], so the
    loop vectorises."""
    n_blocks = -(-x.size // _BLOCK)
    part = np.empty((n_blocks, ms.size))
    for blk in prange(n_blocks):
        lo = blk * _BLOCK
        for j in range(0, ms.size, 2):
            a, b = ms[j], ms[min(j + 1, ms.size - 1)]  # b = a when ms.size is odd
            na = max(0, min(_BLOCK, x.size - 2 * a - lo))
            nb = max(0, min(_BLOCK, x.size - 2 * b - lo))  # nb <= na: the phase's end
            sa, sb = _pair_sums(x[lo:lo + nb], x[lo + a:lo + a + nb], x[lo + 2 * a:lo + 2 * a + nb],
                                x[lo + b:lo + b + nb], x[lo + 2 * b:lo + 2 * b + nb])
            x0, x1, x2 = x[lo + nb:lo + na], x[lo + a + nb:lo + a + na], x[lo + 2 * a + nb:lo + 2 * a + na]
            tail, _ = _pair_sums(x0, x1, x2, x1, x2)  # a's terms beyond b's
            part[blk, j] = sa + tail
            if j + 1 < ms.size:
                part[blk, j + 1] = sb
    sums = np.empty(ms.size)
    for j in range(ms.size):
        sums[j] = 0.0
        for blk in range(n_blocks):
            sums[j] += part[blk, j]
    return sums


def local_slope(taus: np.ndarray, dev: np.ndarray, width: int = 2) -> np.ndarray:
    """d log(dev) / d log(tau), by a least-squares line over +-width neighbouring points."""
    lt, ld = np.log(taus), np.log(np.maximum(dev, 1e-300))
    out = np.empty_like(lt)
    for i in range(lt.size):
        lo, hi = max(0, i - width), min(lt.size, i + width + 1)
        if hi - lo < 2:
            out[i] = np.nan
            continue
        out[i] = np.polyfit(lt[lo:hi], ld[lo:hi], 1)[0]
    return out


def edf_simple(n_phase: int, m: int, alpha: int) -> float:
    """Equivalent degrees of freedom of the overlapping Allan variance (NIST SP 1065 table 5),
    for n_phase phase points, cluster size m and noise exponent alpha."""
    n = float(n_phase)
    if alpha == 2:
        return (n + 1) * (n - 2 * m) / (2 * (n - m))
    if alpha == 1:
        return math.exp(math.sqrt(math.log((n - 1) / (2 * m)) * math.log((2 * m + 1) * (n - 1) / 4)))
    if alpha == 0:
        return (3 * (n - 1) / (2 * m) - 2 * (n - 2) / n) * 4 * m * m / (4 * m * m + 5)
    if alpha == -1:
        return 2 * (n - 2) ** 2 / (2.3 * n - 4.9) if m == 1 else 5 * n * n / (4 * m * (n + 3 * m))
    if alpha == -2:
        return (n - 2) / m * ((n - 1) ** 2 - 3 * m * (n - 1) + 4 * m * m) / (n - 3) ** 2
    raise ValueError(f"alpha must be -2..2, not {alpha}")


def allan_deviation(samples, rate_hz: float, taus_s=None, *,
                    confidence: float = ONE_SIGMA) -> AllanResult:
    """Overlapping Allan deviation of one axis of rate samples (shape (N,), any unit; NaN not
    allowed: split or fill gaps first). taus_s default: about 10 per decade up to N / 10 samples."""
    y = np.asarray(samples, dtype=np.float64)
    if y.ndim != 1:
        raise ValueError(f"samples must be one-dimensional, not shape {y.shape}")
    if y.size < 3:
        raise ValueError(f"need at least 3 samples, not {y.size}")
    with np.errstate(invalid="ignore"):  # no warning for inf - inf: the error below says it
        mean = y.mean()  # not finite if any sample is not: the full check only then
    if not math.isfinite(mean) and not np.isfinite(y).all():
        raise ValueError("samples contain NaN or infinity")
    tau0 = 1.0 / rate_hz
    if taus_s is None:
        m = cluster_sizes(y.size)
    else:
        m = np.unique(np.round(np.asarray(taus_s, dtype=np.float64) / tau0).astype(np.int64))
        m = m[(m >= 1) & (m <= (y.size - 1) // 2)]
    x = np.empty(y.size + 1)  # no more than one copy of the samples
    _phase(y, mean, tau0, x)  # the mean drops out of every second difference
    terms = x.size - 2 * m
    avar = _avar_sums(x, m) / (2.0 * m * m * tau0 * tau0 * terms)
    adev = np.sqrt(avar)
    taus = m * tau0
    slope = local_slope(taus, adev) if taus.size >= 2 else np.full(taus.size, -0.5)
    alpha = np.clip(np.rint(-2.0 * np.nan_to_num(slope, nan=-0.5) - 1.0), -2, 2).astype(int)
    edf = np.array([max(1.0, edf_simple(x.size, int(mi), int(a))) for mi, a in zip(m, alpha)])
    # chi-squared quantiles as scipy.stats.chi2.ppf computes them, without importing scipy.stats (1 s)
    lo_q, hi_q = 2 * gammaincinv(edf / 2, (1 + confidence) / 2), 2 * gammaincinv(edf / 2, (1 - confidence) / 2)
    return AllanResult(taus_s=taus, adev=adev, m=m, n_terms=terms, alpha=alpha, edf=edf,
                       ci_low=adev * np.sqrt(edf / lo_q), ci_high=adev * np.sqrt(edf / hi_q),
                       confidence=confidence, rate_hz=float(rate_hz), n_samples=int(y.size))
