"""Noise terms read off an Allan deviation curve, and the Gauss-Markov model of the bias.

IEEE Std 952 / 1293 read-offs, each on the part of the curve with the term's slope:
- white noise N (angle or velocity random walk): a line of slope -1/2, N = its value at 1 s;
- bias instability B = the curve's minimum / 0.664 (sqrt(2 ln 2 / pi)), at the minimum's tau;
- rate random walk K: a line of slope +1/2 after the minimum, K = its value at 3 s, when the record
  resolves it (else None, never NaN);
- quantisation Q: a slope -1 at the shortest taus, Q = sigma(tau) tau / sqrt(3), where it shows.

The Gauss-Markov default fits a white + first-order Gauss-Markov model to the whole Allan curve,
AVAR(tau) = N^2 / tau + (sigma T / tau)^2 (2 tau / T - 3 + 4 e^(-tau/T) - e^(-2 tau/T)),
weighted by each point's degrees of freedom, with 1-sigma uncertainties from the fit; a record
supports such a term (``gm_left_out``) when it is at least GM_MIN_SPAN times its time constant T,
T lies within the Allan curve's cluster times, the curve has a floor before the term's peak, and
the fit determines sigma and T. The thesis's method (1/e point of the autocorrelation of the raw
samples) is kept for comparison: at 100 Hz the raw autocorrelation is dominated by white noise, so
it collapses at lag one and reports the white noise's variance as the "bias" sigma (docs/noise.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from host.noise.allan import AllanResult

BI_FACTOR = math.sqrt(2 * math.log(2) / math.pi)  # 0.664
SLOPE_TOLERANCE = 0.15
WHITE_MIN_M = 10
GM_MIN_SPAN = 10  # a Gauss-Markov time constant T is read from a clean stretch of at least 10 T
GM_PEAK = 1.89  # a Gauss-Markov term's Allan deviation peaks at 1.89 T (near 0.62 sigma)


@dataclass(frozen=True)
class Line:
    """A fitted line of fixed slope on the log-log curve: value at the read-off tau, the tau range
    it was fitted over."""

    value: float
    read_tau_s: float
    slope: float
    tau_range_s: tuple[float, float]

    def at(self, taus):
        return self.value * (np.asarray(taus) / self.read_tau_s) ** self.slope


@dataclass(frozen=True)
class NoiseTerms:
    white: Line | None
    bias_instability: float | None
    bias_instability_tau_s: float | None
    rate_random_walk: Line | None
    quantisation: float | None
    notes: tuple[str, ...] = ()


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of each run of True."""
    edges = np.flatnonzero(np.diff(np.concatenate(([0], mask.astype(int), [0]))))
    return list(zip(edges[::2], edges[1::2]))


def first_minimum(dev: np.ndarray) -> int:
    """Index of the first local minimum of a curve (the last index if it only falls)."""
    rising = np.flatnonzero(np.diff(dev) > 0)
    return int(rising[0]) if rising.size else dev.size - 1


def _fit_line(a: AllanResult, lo: int, hi: int, slope: float, read_tau: float) -> Line:
    t, d, w = a.taus_s[lo:hi], a.adev[lo:hi], a.edf[lo:hi]
    log_value = np.average(np.log(d) - slope * np.log(t / read_tau), weights=w)
    return Line(float(math.exp(log_value)), read_tau, slope, (float(t[0]), float(t[-1])))


def noise_terms(a: AllanResult) -> NoiseTerms:
    slope = a.slope
    notes = []
    n = a.taus_s.size
    # white noise: the longest run of slope -1/2 in the first part of the curve, from ten samples
    # on (the sensor's low-pass filter correlates neighbouring samples and bends the first points)
    usable = np.abs(slope + 0.5) < SLOPE_TOLERANCE
    if (a.m >= WHITE_MIN_M).sum() >= 3:
        usable &= a.m >= WHITE_MIN_M
    white_runs = [(lo, hi) for lo, hi in _runs(usable) if hi - lo >= 2 and lo < n // 2]
    white = None
    if white_runs:
        lo, hi = max(white_runs, key=lambda r: r[1] - r[0])
        white = _fit_line(a, lo, hi, -0.5, 1.0)
    else:
        notes.append("white noise: no part of the curve has slope -1/2")
    # bias instability: the floor where the falling curve first stops falling (its first local
    # minimum; a Gauss-Markov bias makes a bump after it, and the curve may fall again beyond)
    i_min = first_minimum(a.adev)
    bi = bi_tau = None
    if i_min < n - 1 or (n > 3 and abs(slope[-1]) < SLOPE_TOLERANCE):
        bi, bi_tau = float(a.adev[i_min] / BI_FACTOR), float(a.taus_s[i_min])
    else:
        notes.append("bias instability: not resolved (the curve still falls at the longest tau; "
                     "record longer)")
    # rate random walk: slope +1/2 after the minimum
    rrw = None
    rising = [(lo, hi) for lo, hi in _runs(np.abs(slope - 0.5) < SLOPE_TOLERANCE)
              if lo > i_min and hi - lo >= 3]
    if rising:
        lo, hi = max(rising, key=lambda r: r[1] - r[0])
        rrw = _fit_line(a, lo, hi, 0.5, 3.0)
    else:
        notes.append("rate random walk: not resolved (no +1/2 slope after the minimum)")
    # quantisation: slope -1 at the start
    q = None
    quant = [(lo, hi) for lo, hi in _runs(np.abs(slope + 1.0) < SLOPE_TOLERANCE) if lo == 0 and hi >= 3]
    if quant:
        lo, hi = quant[0]
        q = float(np.average(a.adev[lo:hi] * a.taus_s[lo:hi] / math.sqrt(3), weights=a.edf[lo:hi]))
    return NoiseTerms(white, bi, bi_tau, rrw, q, tuple(notes))


# --- Gauss-Markov ------------------------------------------------------------------------------

@dataclass(frozen=True)
class GaussMarkov:
    """First-order Gauss-Markov bias: stationary sigma (unit of the samples), time constant T (s),
    their 1-sigma relative uncertainties (inf: the fit does not determine them; None: the method
    gives none), the white density fitted with them, and the method."""

    sigma: float
    tau_s: float
    sigma_rel_unc: float | None
    tau_rel_unc: float | None
    white: float | None
    method: str


def gm_avar(taus, sigma, t):
    """Allan variance of a first-order Gauss-Markov process (stationary sigma, time constant t)."""
    r = np.asarray(taus) / t
    return (sigma / r) ** 2 * (2 * r - 3 + 4 * np.exp(-r) - np.exp(-2 * r))


def fit_gauss_markov(a: AllanResult, terms: NoiseTerms | None = None) -> GaussMarkov:
    """White + first-order GM fitted to the Allan variance (log residuals, EDF weights)."""
    terms = terms or noise_terms(a)
    use = a.m >= WHITE_MIN_M if (a.m >= WHITE_MIN_M).sum() >= 6 else np.ones(a.m.size, bool)
    taus, avar = a.taus_s[use], a.adev[use] ** 2  # past the low-pass filter's reach, as for white
    w = np.sqrt(a.edf[use])
    n0 = terms.white.value if terms.white else float(a.adev[0] * math.sqrt(a.taus_s[0]))
    dev = np.sqrt(avar)
    i_min = first_minimum(dev)
    i_peak = i_min + int(np.argmax(dev[i_min:]))
    s0 = max(float(dev[i_peak]) / 0.62, 1e-30)
    t0 = float(np.clip(taus[i_peak] / GM_PEAK, taus[0], taus[-1]))

    def residual(p):
        n, s, t = np.exp(p)
        return w * (np.log(n * n / taus + gm_avar(taus, s, t)) - np.log(avar))

    lo = [-np.inf, -np.inf, math.log(taus[0] / 10)]
    hi = [np.inf, np.inf, math.log(taus[-1] * 100)]
    fit = least_squares(residual, [math.log(n0), math.log(s0), math.log(t0)], bounds=(lo, hi))
    n, s, t = np.exp(fit.x)
    try:
        dof = max(1, taus.size - 3)
        cov = np.linalg.inv(fit.jac.T @ fit.jac) * (2 * fit.cost / dof)
        s_unc, t_unc = float(math.sqrt(cov[1, 1])), float(math.sqrt(cov[2, 2]))
    except (np.linalg.LinAlgError, ValueError):  # a singular fit (or a negative variance from a
        s_unc = t_unc = math.inf                   # nearly singular one): sigma gone to nothing, T anything
    return GaussMarkov(float(s), float(t), s_unc, t_unc, float(n), "allan-fit")


def _span(seconds: float) -> str:
    return (f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.0f} min" if seconds < 7200
            else f"{seconds / 3600:.1f} h")


def gm_left_out(gm: GaussMarkov, a: AllanResult, terms: NoiseTerms) -> str | None:
    """Why the record behind the Allan curve a (read as terms) cannot support the fitted
    Gauss-Markov term gm, or None when it can: shorter than GM_MIN_SPAN times its time constant T;
    T outside the curve's cluster times; no floor on the curve before the term's peak (a bias that
    wanders rises from one: without, the fit has taken the low-pass filter's bend or a chance
    wiggle for it); sigma or T not determined by the fit (a relative uncertainty of one or more)."""
    span, tau = a.n_samples / a.rate_hz, gm.tau_s
    if span < GM_MIN_SPAN * tau:
        return (f"its time constant of {tau:.3g} s needs a clean stretch of {GM_MIN_SPAN} times as long, "
                f"{_span(GM_MIN_SPAN * tau)} (this one is {_span(span)})")
    if not a.taus_s[0] <= tau <= a.taus_s[-1]:
        return (f"its time constant of {tau:.3g} s is outside the Allan curve's cluster times "
                f"({a.taus_s[0]:.3g} to {a.taus_s[-1]:.3g} s)")
    floor = terms.bias_instability_tau_s
    if floor is None or floor > GM_PEAK * tau:
        return (f"the Allan curve has no floor before the term's peak ({GM_PEAK:g} times its time constant "
                f"of {tau:.3g} s): no bias wander shows; record longer")
    if not (gm.sigma_rel_unc < 1 and gm.tau_rel_unc < 1):
        return "the fit does not determine its sigma and time constant (to within a factor e): record longer"
    return None


def gauss_markov_autocorr(samples: np.ndarray, rate_hz: float, max_lag_s: float | None = None) -> GaussMarkov:
    """The thesis's method: the lag where the normalised autocorrelation of the raw samples first
    falls below 1/e gives T; sigma is the samples' standard deviation."""
    x = np.array(samples, dtype=np.float64)  # a copy, centred in place
    x -= x.mean()
    n = x.size
    limit = n // 2 if max_lag_s is None else min(n // 2, int(max_lag_s * rate_hz))
    energy = float(x @ x)
    lag = None
    for k in range(1, min(64, limit) + 1):  # raw data: white noise makes it cross at once
        if float(x[:-k] @ x[k:]) / energy < 1 / math.e:
            lag = k
            break
    if lag is None:
        r = autocorrelation(x, limit)
        below = np.flatnonzero(r[1:] < 1 / math.e)
        lag = (below[0] + 1) if below.size else limit
    return GaussMarkov(float(x.std()), float(lag / rate_hz), None, None, None, "autocorr-1/e")


AUTOCORR_BLOCK = 1 << 14  # the transforms' length when the lags are few against the record's length
AUTOCORR_ROWS = 64  # blocks transformed together (on both cores): 8 MB a group


def autocorrelation(samples: np.ndarray, max_lag: int) -> np.ndarray:
    """Normalised (biased) autocorrelation at lags 0..max_lag, by FFT. When the lags are few
    against the record (a raw 7-hour log's 200), the sum over blocks of AUTOCORR_BLOCK - max_lag
    samples, each correlated with itself and the max_lag samples after it: the blocks' transforms
    are short and stay in cache, and go on both cores, where one transform of the whole record
    does neither. Otherwise one transform, zero-padded to at least n + max_lag (no wrapped product
    falls on these lags; the next length of small prime factors, not the next power of two: 1.7x
    faster on a 7-hour log). Either way no wrapped product falls on the lags asked for."""
    import scipy.fft

    x = np.array(samples, dtype=np.float64)  # a copy, centred in place
    x -= x.mean()
    m = AUTOCORR_BLOCK
    if 4 * (max_lag + 1) <= m and x.size > 2 * m:
        step = m - max_lag  # each block's own samples; its row holds the max_lag after them too
        blocks = -(-x.size // step)
        padded = np.zeros(blocks * step + max_lag)
        padded[: x.size] = x
        del x
        rows = np.lib.stride_tricks.sliding_window_view(padded, m)[::step]
        power = np.zeros(m // 2 + 1, dtype=np.complex128)
        for b in range(0, blocks, AUTOCORR_ROWS):
            following = rows[b: b + AUTOCORR_ROWS]
            own = following.copy()
            own[:, step:] = 0.0
            power += (np.conj(scipy.fft.rfft(own, axis=1, workers=-1))
                      * scipy.fft.rfft(following, axis=1, workers=-1)).sum(axis=0)
        r = scipy.fft.irfft(power, m)[: max_lag + 1]
        return r / r[0]
    size = scipy.fft.next_fast_len(x.size + max_lag, real=True)
    spectrum = scipy.fft.rfft(x, size)
    del x
    power = spectrum.real ** 2 + spectrum.imag ** 2
    del spectrum
    r = scipy.fft.irfft(power, size)[: max_lag + 1]
    return r / r[0]
