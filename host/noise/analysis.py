"""Noise characterisation of a stationary Recording: Allan deviation, noise terms and Gauss-Markov
model per gyro and accelerometer axis, the temperature's range and its correlation with the bias,
and the EKF's nominal design point. Pure computation: a Recording in, dataclasses out.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from host.noise.allan import AllanResult, allan_deviation
from host.noise.terms import (GM_MIN_SPAN, GaussMarkov, NoiseTerms, fit_gauss_markov,
                              gauss_markov_autocorr, gm_left_out, noise_terms)
from protocol import Recording, RecordingError
from protocol.recording import ACCEL_FIELDS, GYRO_FIELDS, MAG_FIELDS, MAG_UNITS
from protocol.sensors import STANDARD_GRAVITY

DEG = 180.0 / math.pi
AVERAGE_S = 60.0  # window for the bias-temperature correlation
MOTION_Z = 8.0  # a one-second mean this many robust sigmas off the median is motion
# The sigma is the one-second means' own spread, but at most MOTION_NOISE times what the gyro's
# white noise (from its sample-to-sample differences) leaves in a one-second mean: a recording that
# moves most of the time spreads its means as widely as its motion, which would hide the motion.
MOTION_NOISE = 20.0
MOSTLY_MOVING = 0.5  # a recording moving more than this share of its time is refused
MIN_STRETCH_S = 60.0  # shorter, and not even the white noise is measured (1/sqrt(2 (N - 1)) at tau = 1 s)
WIDEN_BLOCKS = 4096  # seconds of a float32 recording widened to float64 at a time (``_block_means``)


@dataclass(frozen=True)
class AxisNoise:
    sensor: str  # "gyro" (rad/s) or "accel" (m/s^2)
    axis: str
    allan: AllanResult
    terms: NoiseTerms
    gm: GaussMarkov | None  # None: the record does not support the term (a note says why)
    gm_thesis: GaussMarkov
    temp_corr: float | None
    temp_coeff_per_degc: float | None


@dataclass(frozen=True)
class NoiseReport:
    rate_hz: float
    samples: int
    used: tuple[int, int]  # the sample range analysed
    duration_s: float
    axes: tuple[AxisNoise, ...]
    temperature: dict
    motion_s: tuple[tuple[float, float], ...]
    heading_noise_deg: float | None
    notes: tuple[str, ...] = field(default_factory=tuple)

    def axis(self, sensor: str, axis: str) -> AxisNoise:
        return next(a for a in self.axes if a.sensor == sensor and a.axis == axis)


def _longest_clean_stretch(rec: Recording, period: float) -> tuple[int, int]:
    """The longest run of samples without a time gap or a non-finite value."""
    finite = [np.isfinite(a) for a in (rec.gyro, rec.accel)]  # (its columns and-ed: a reduction along each
    bad = ~np.logical_and.reduce([f[:, i] for f in finite for i in range(3)])  # row of three is 7x slower)
    gap = np.abs(np.diff(rec.time_usec) - period) > 0.5 * period
    breaks = np.flatnonzero(gap | bad[1:] | bad[:-1]) + 1
    edges = np.concatenate(([0], breaks, [len(rec)]))
    k = int(np.argmax(np.diff(edges)))
    return int(edges[k]), int(edges[k + 1])


def motion_ranges(gyro: np.ndarray, rate_hz: float) -> list[tuple[int, int]]:
    """Sample ranges [start, end) whose one-second gyro means stand out from the rest: more than
    MOTION_Z robust sigmas off their median, the sigma capped at MOTION_NOISE times the white
    noise's share of a one-second mean."""
    block = max(1, int(round(rate_hz)))
    n = gyro.shape[0] // block
    if n < 10:
        return []
    means = _block_means(gyro, block, rate_hz)
    med = np.median(means, axis=0)
    spread = 1.4826 * np.median(np.abs(means - med), axis=0)
    with ThreadPoolExecutor(2) as pool:  # two axes at once: numpy's partitions let go of the GIL
        white = np.array(list(pool.map(lambda i: _mad(_diff64(gyro[:, i])), range(3))))
    spread = np.minimum(spread, MOTION_NOISE * white / math.sqrt(2.0 * block)) + 1e-12
    moving = (np.abs(means - med) / spread > MOTION_Z).any(axis=1)
    edges = np.flatnonzero(np.diff(np.concatenate(([0], moving.astype(int), [0]))))
    return [(int(lo * block), int(min(hi * block, gyro.shape[0]))) for lo, hi in zip(edges[::2], edges[1::2])]


def _diff64(x: np.ndarray) -> np.ndarray:
    """np.diff of x widened to float64, without a widened copy of x (a long log's float32 axis):
    the same figures, in one new array."""
    out = np.empty(max(x.size - 1, 0))
    np.subtract(x[1:], x[:-1], out=out, dtype=np.float64)
    return out


def _mad(x: np.ndarray) -> float:
    """The median absolute deviation, scaled to a normal distribution's sigma. x is scratch: it is
    overwritten (no copy of a long recording's axis; the same figure)."""
    centre = np.median(x, overwrite_input=True)
    np.abs(np.subtract(x, centre, out=x), out=x)
    return 1.4826 * np.median(x, overwrite_input=True)


def _horizontal_field(mag: np.ndarray, fresh: np.ndarray, unit: float) -> tuple[np.ndarray, np.ndarray]:
    """The mean and the variance of the fresh samples' horizontal field (x, y), times unit, in
    float64: one component widened at a time (not the fresh samples' float64 copy)."""
    mean, var = np.empty(2), np.empty(2)
    for c in range(2):
        x = np.multiply(mag[fresh, c], unit, dtype=np.float64)
        mean[c], var[c] = x.mean(), np.var(x)
        del x  # (before the next component's)
    return mean, var


def _longest_still(n: int, moving: list[tuple[int, int]]) -> tuple[int, int]:
    """The longest sample range [start, end) of n between the motion ranges."""
    starts = [0] + [hi for _, hi in moving]
    ends = [lo for lo, _ in moving] + [n]
    k = int(np.argmax([e - s for s, e in zip(starts, ends)]))
    return starts[k], ends[k]


def _block_means(x: np.ndarray, w: int, rate_hz: float) -> np.ndarray:
    """The means of x (float64, or float32 widened WIDEN_BLOCKS seconds of samples at a time: the
    same figures) over its whole blocks of w samples, along its first axis (shape (N,) or (N, k))."""
    n = x.shape[0] // w
    rows = max(1, int(WIDEN_BLOCKS * rate_hz) // w)
    return np.concatenate([np.asarray(x[lo * w:min(lo + rows, n) * w], np.float64).reshape(-1, w, *x.shape[1:])
                           .mean(axis=1) for lo in range(0, n, rows)] or [np.zeros((0, *x.shape[1:]))])


def _minute_means(x: np.ndarray, rate_hz: float) -> np.ndarray:
    """The means of x over whole AVERAGE_S windows (``_block_means``)."""
    return _block_means(x, max(1, int(AVERAGE_S * rate_hz)), rate_hz)


def _temp_relation(tm: np.ndarray, temp_span: float, x: np.ndarray, rate_hz: float):
    """The correlation of the minute means tm of the temperature (spanning temp_span) and of x,
    and x's slope against the temperature."""
    if tm.size < 5 or temp_span < 0.05:
        return None, None
    xm = _minute_means(x, rate_hz)
    if np.std(tm) == 0 or np.std(xm) == 0:
        return None, None
    return float(np.corrcoef(tm, xm)[0, 1]), float(np.polyfit(tm, xm, 1)[0])


def analyse(rec: Recording, *, taus_s=None) -> NoiseReport:
    """Characterise every gyro and accelerometer axis of a stationary recording (float64 or
    float32 samples: the arithmetic is float64, one axis widened at a time)."""
    notes: list[str] = []
    if len(rec) < 100:
        raise RecordingError(f"{len(rec)} samples: far too short for an Allan analysis")
    period = float(np.median(np.diff(rec.time_usec), overwrite_input=True))
    rate = 1e6 / period
    lo, hi = _longest_clean_stretch(rec, period)
    if (lo, hi) != (0, len(rec)):
        notes.append(f"gaps or invalid samples: analysed the longest clean stretch, samples {lo} to "
                     f"{hi} ({(hi - lo) / rate / 3600:.2f} h of {len(rec) / rate / 3600:.2f} h)")
    part = rec[lo:hi]
    n = len(part)
    if n / rate < MIN_STRETCH_S:
        where = "recording" if (lo, hi) == (0, len(rec)) else f"longest clean stretch (samples {lo} to {hi})"
        raise RecordingError(
            f"the {where} is {n / rate:.3g} s: a noise analysis needs at least {MIN_STRETCH_S:g} s of "
            f"clean stationary data (white noise, read at tau = 1 s, from {MIN_STRETCH_S:g} clusters: "
            f"+-9 %); bias instability needs far longer, a Gauss-Markov term {GM_MIN_SPAN} times its "
            "time constant")
    moving = motion_ranges(part.gyro, rate)
    t0 = rec.time_usec[0] * 1e-6  # (as t_s has them, without every sample's)
    motion = [(float(part.time_usec[a] * 1e-6 - t0), float(part.time_usec[b - 1] * 1e-6 - t0)) for a, b in moving]
    if moving:
        where = ", ".join(f"{a:.0f}-{b:.0f} s" for a, b in motion[:5]) + (" and more" if len(motion) > 5 else "")
        moved = sum(b - a for a, b in moving) / rate
        still_lo, still_hi = _longest_still(n, moving)
        if moved > MOSTLY_MOVING * n / rate or (still_hi - still_lo) / rate < MIN_STRETCH_S:
            raise RecordingError(
                f"not stationary: the board moved for {moved:.0f} s of the {n / rate:.0f} s (at {where}), "
                f"and the longest still stretch is {(still_hi - still_lo) / rate:.0f} s: a noise analysis "
                f"needs the board at rest for at least {MIN_STRETCH_S:g} s (record it standing still)")
        notes.append(f"not stationary: motion at {where}; analysed the longest still stretch, "
                     f"{part.time_usec[still_lo] * 1e-6 - t0:.0f}-{part.time_usec[still_hi - 1] * 1e-6 - t0:.0f} s")
        lo, hi = lo + still_lo, lo + still_hi
        part = rec[lo:hi]
        n = len(part)
    sensors = []
    if (rec.fields_updated & GYRO_FIELDS).any():
        sensors.append(("gyro", part.gyro))
    else:
        notes.append("no gyroscope data")
    has_accel = bool((rec.fields_updated & ACCEL_FIELDS).any()) and part.accel.any()
    if has_accel:
        sensors.append(("accel", part.accel))
    else:
        notes.append("no accelerometer data: roll and pitch noise fall back to defaults")
    constant = [f"{name} {axis}" for name, data in sensors for i, axis in enumerate("xyz") if np.ptp(data[:, i]) == 0]
    if constant:
        raise RecordingError(f"{', '.join(constant)}: the same value in every sample of the {n / rate:.0f} s "
                             "analysed: no noise to measure (a stuck sensor, or a channel that is not "
                             "recorded); a noise model needs readings that vary")
    # the temperature's extremes (float32's exact values: their span in float64) and minute means
    temp_min, temp_max = float(part.temperature.min()), float(part.temperature.max())
    temp_means = _minute_means(part.temperature, rate)
    axes = []
    for name, data in sensors:
        for i, axis in enumerate("xyz"):
            y = np.asarray(data[:, i], np.float64)  # widened once (a float32 recording's): every step reads it
            allan = allan_deviation(y, rate, taus_s)
            terms = noise_terms(allan)
            for note in terms.notes:
                notes.append(f"{name} {axis}: {note}")
            corr, coeff = _temp_relation(temp_means, temp_max - temp_min, y, rate)
            gm = fit_gauss_markov(allan, terms)
            why = gm_left_out(gm, allan, terms)
            if why:
                notes.append(f"{name} {axis}: Gauss-Markov term left out: {why}")
            thesis = gauss_markov_autocorr(y, rate, max_lag_s=3600.0, overwrite_input=not np.may_share_memory(y, data))
            del y
            axes.append(AxisNoise(name, axis, allan, terms, None if why else gm, thesis, corr, coeff))
    temperature = {"min_degc": temp_min, "max_degc": temp_max, "range_degc": temp_max - temp_min}
    heading = None
    fresh = part.fresh(MAG_FIELDS)
    if fresh.sum() > 100:
        mean, var = _horizontal_field(part.mag, fresh, MAG_UNITS[part.mag_unit])
        horizontal = float(np.hypot(*mean))
        if horizontal > 0:
            heading = float(np.degrees(np.sqrt(var.sum()) / horizontal / math.sqrt(2)))
    else:
        notes.append("no magnetometer data: heading noise falls back to its default")
    return NoiseReport(rate_hz=rate, samples=len(rec), used=(lo, hi), duration_s=n / rate,
                       axes=tuple(axes), temperature=temperature, motion_s=tuple(motion),
                       heading_noise_deg=heading, notes=tuple(notes))


# --- reports in the units people read -----------------------------------------------------------

def _maybe(x, scale=1.0):
    return None if x is None else float(x) * scale


def _gm(gm: GaussMarkov | None, name: str, scale: float = 1.0):
    """A figure of a Gauss-Markov term, None where the term is left out."""
    return None if gm is None else _maybe(getattr(gm, name), scale)


def axis_dict(a: AxisNoise) -> dict:
    t = a.terms
    white = t.white.value if t.white else None
    rrw = t.rate_random_walk.value if t.rate_random_walk else None
    common = {"bias_instability_tau_s": t.bias_instability_tau_s, "gm_tau_s": _gm(a.gm, "tau_s"),
              "gm_tau_rel_unc": _gm(a.gm, "tau_rel_unc"), "gm_sigma_rel_unc": _gm(a.gm, "sigma_rel_unc"),
              "gm_method": "allan-fit", "gm_thesis_tau_s": a.gm_thesis.tau_s,
              "temp_corr": a.temp_corr,
              "allan": {"taus_s": a.allan.taus_s.tolist(), "adev": a.allan.adev.tolist(),
                        "ci_low": a.allan.ci_low.tolist(), "ci_high": a.allan.ci_high.tolist(),
                        "edf": a.allan.edf.tolist(), "confidence": a.allan.confidence}}
    if a.sensor == "gyro":
        return {"arw_deg_rt_h": _maybe(white, DEG * 60), "white_noise_rad_s_rt_hz": white,
                "bias_instability_deg_h": _maybe(t.bias_instability, DEG * 3600),
                "rrw_deg_h_rt_h": _maybe(rrw, DEG * 3600 * 60),
                "quantisation_rad": t.quantisation,
                "gm_sigma_deg_s": _gm(a.gm, "sigma", DEG), "gm_thesis_sigma_deg_s": a.gm_thesis.sigma * DEG,
                "temp_coeff_deg_s_per_degc": _maybe(a.temp_coeff_per_degc, DEG), **common}
    return {"vrw_m_s_rt_h": _maybe(white, 60.0), "white_noise_m_s2_rt_hz": white,
            "bias_instability_m_s2": t.bias_instability,
            "rrw_m_s2_rt_s": rrw, "quantisation_m_s": t.quantisation,
            "gm_sigma_m_s2": _gm(a.gm, "sigma"), "gm_thesis_sigma_m_s2": a.gm_thesis.sigma,
            "temp_coeff_m_s2_per_degc": a.temp_coeff_per_degc, **common}


def report_dict(report: NoiseReport, source: str) -> dict:
    out = {"source": source, "samples": report.samples, "rate_hz": report.rate_hz,
           "used_samples": list(report.used), "duration_s": report.duration_s,
           "stationary": not report.motion_s, "motion_s": [list(m) for m in report.motion_s],
           "temperature": report.temperature, "heading_noise_deg": report.heading_noise_deg,
           "notes": list(report.notes)}
    for a in report.axes:
        out.setdefault(a.sensor, {})[a.axis] = axis_dict(a)
    return out


DEFAULT_R_DEG = {"roll": 0.5, "pitch": 0.5, "heading": 2.0}


def nominal_point(report: NoiseReport, gm_method: str = "allan-fit") -> dict:
    """The EKF's nominal design point: GM time constants and sigmas of the gyro bias (per axis;
    from the Allan fit, or with gm_method="autocorr" the thesis's 1/e autocorrelation point; left
    out unless the record supports all three, so that the filters' defaults apply), and the
    measurement noise of roll, pitch and heading as angle standard deviations (per sample:
    accelerometer white noise over g; magnetometer noise over the horizontal field)."""
    gyro = [report.axis("gyro", ax) for ax in "xyz"]
    gm = [a.gm if gm_method == "allan-fit" else a.gm_thesis for a in gyro]
    nominal = {"gyro_white_deg_s_rt_hz": [(a.terms.white.value if a.terms.white else math.nan) * DEG for a in gyro],
               "r_deg": dict(DEFAULT_R_DEG)}
    if all(gm):
        nominal.update(gm_method=gm[0].method, gm_tau_s=[g.tau_s for g in gm],
                       gm_sigma_deg_s=[g.sigma * DEG for g in gm])
    accel = [a for a in report.axes if a.sensor == "accel"]
    if accel:
        per_sample = {ax.axis: (ax.terms.white.value if ax.terms.white else math.nan) * math.sqrt(report.rate_hz)
                      for ax in accel}
        nominal["r_deg"]["roll"] = float(np.degrees(math.hypot(per_sample["y"], per_sample["z"]) / STANDARD_GRAVITY))
        nominal["r_deg"]["pitch"] = float(np.degrees(math.hypot(per_sample["x"], per_sample["z"]) / STANDARD_GRAVITY))
    if report.heading_noise_deg is not None:
        nominal["r_deg"]["heading"] = report.heading_noise_deg
    return nominal
