"""The tuner's search space: the filter's tunables by name, each positive, searched in log space.

A gene is ln(value in SI). Bounds are per parameter, lower <= nominal <= upper, and never leave the
parameter's physical limits (``Tunable.limits``: the range where the filter means what it says),
nor, given the sensor's own noise model (``razor-noise``'s noise.json), go below what that model
measured for the rate noise and the bias instability, nor put a rest detector's accelerometer
threshold where that sensor's own noise keeps a board at rest from being seen at rest
(``noise_floor``):

- without screening: nominal x/÷ ``span`` for every parameter (default 10);
- from a DoE screening, the thesis's rule "nominal +- S * C" (S the factor's main effect, C a
  constant), which widens the bounds of the factors with an effect: in its multiplicative form,
  parameter i ranges over nominal x/÷ span^(1 + C |S_i| / max |S|), so a factor without effect keeps
  the default span and the one with the largest effect gets span^(1 + C). C (default 1) sets how much
  wider. (The thesis adds S * C in the parameter's own unit; with nine parameters in three units
  and errors in degrees, a share of the largest effect is the form that carries from one recording
  to another.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from host.ahrs.settings import TUNABLE, SettingsError
from protocol.sensors import STANDARD_GRAVITY

DEFAULT_SPAN = 10.0


class TuningError(SettingsError):
    """A tuning request that makes no sense (bounds, population, generations, references)."""


@dataclass(frozen=True)
class SearchSpace:
    """nominal, lower, upper: SI values in the order of tunables (a filter's settings' TUNABLE;
    the thesis EKF's nine by default)."""

    nominal: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    tunables: tuple = TUNABLE

    def __post_init__(self) -> None:
        TUNABLE = self.tunables
        for name in ("nominal", "lower", "upper"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (len(TUNABLE),) or not np.all(np.isfinite(value)) or np.any(value <= 0):
                raise TuningError(f"{name} must be {len(TUNABLE)} positive numbers")
            object.__setattr__(self, name, value)
        outside = [t.name for t, lo, x, hi in zip(TUNABLE, self.lower, self.nominal, self.upper)
                   if not lo * (1 - 1e-12) <= x <= hi * (1 + 1e-12)]
        if outside:
            t = next(t for t in TUNABLE if t.name == outside[0])
            i = TUNABLE.index(t)
            raise TuningError(f"the bounds of {t.name} [{self.lower[i] / t.scale:g}, {self.upper[i] / t.scale:g}] "
                              f"{t.unit} exclude the nominal point {self.nominal[i] / t.scale:g} {t.unit}")

    @property
    def gene_lower(self) -> np.ndarray:
        return np.log(self.lower)

    @property
    def gene_upper(self) -> np.ndarray:
        return np.log(self.upper)

    @staticmethod
    def to_genes(theta) -> np.ndarray:
        return np.log(np.asarray(theta, dtype=np.float64))

    @staticmethod
    def from_genes(genes) -> np.ndarray:
        return np.exp(np.asarray(genes, dtype=np.float64))

    @classmethod
    def within_limits(cls, nominal, lower, upper, tunables: tuple) -> SearchSpace:
        """lower and upper clipped to each tunable's physical limits (kept around the nominal point
        where a user's nominal lies outside them)."""
        nominal = np.asarray(nominal, dtype=np.float64)
        lo = np.array([t.limits[0] * t.scale for t in tunables])
        hi = np.array([t.limits[1] * t.scale for t in tunables])
        lower = np.minimum(np.maximum(lower, lo), nominal)
        upper = np.maximum(np.minimum(upper, hi), nominal)
        return cls(nominal, lower, upper, tunables)

    @classmethod
    def around(cls, nominal, span: float = DEFAULT_SPAN, tunables: tuple = TUNABLE) -> SearchSpace:
        if not span > 1:
            raise TuningError(f"the span must be more than 1, not {span:g}")
        nominal = np.asarray(nominal, dtype=np.float64)
        return cls.within_limits(nominal, nominal / span, nominal * span, tunables)

    @classmethod
    def from_effects(cls, nominal, effects, span: float = DEFAULT_SPAN, c: float = 1.0,
                     tunables: tuple = TUNABLE) -> SearchSpace:
        """The thesis's bounds rule (module docstring) from the main effects (9,) of a screening."""
        if not c > 0:
            raise TuningError(f"the bounds constant C must be positive, not {c:g}")
        if not span > 1:
            raise TuningError(f"the span must be more than 1, not {span:g}")
        effects = np.abs(np.asarray(effects, dtype=np.float64))
        largest = effects.max() if np.isfinite(effects).all() and effects.max() > 0 else 1.0
        width = (1.0 + c * effects / largest) * math.log(span)
        nominal = np.asarray(nominal, dtype=np.float64)
        return cls.within_limits(nominal, nominal * np.exp(-width), nominal * np.exp(width), tunables)

    def with_bounds(self, bounds: dict) -> SearchSpace:
        """These bounds replaced by {name: (low, high)} in the name's unit (deg, deg/s, s)."""
        lower, upper = self.lower.copy(), self.upper.copy()
        TUNABLE = self.tunables
        by_name = {t.name: i for i, t in enumerate(TUNABLE)}
        for name, pair in bounds.items():
            if name not in by_name:
                raise TuningError(f"unknown parameter {name!r} in the bounds (known: {', '.join(by_name)}; "
                                  "the other filter's bounds need its --filter)")
            if (not isinstance(pair, (list, tuple)) or len(pair) != 2
                    or not all(isinstance(v, (int, float)) and v > 0 for v in pair) or pair[0] > pair[1]):
                raise TuningError(f"the bounds of {name} must be [low, high] with 0 < low <= high, not {pair!r}")
            i = by_name[name]
            lower[i], upper[i] = pair[0] * TUNABLE[i].scale, pair[1] * TUNABLE[i].scale
        return SearchSpace(self.nominal, lower, upper, self.tunables)

    def in_units(self) -> dict:
        """{name: [low, high]} in the name's unit, for reports."""
        return {t.name: [float(lo / t.scale), float(hi / t.scale)]
                for t, lo, hi in zip(self.tunables, self.lower, self.upper)}

    def with_floor(self, floor: dict) -> SearchSpace:
        """Lower bounds raised to {name: value in the name's unit} (``noise_floor``), but never
        beyond the parameter's physical limit; the nominal point and the upper bound move up with
        them where they lie below."""
        lower, upper, nominal = self.lower.copy(), self.upper.copy(), self.nominal.copy()
        for i, t in enumerate(self.tunables):
            if t.name in floor:
                value = min(floor[t.name], t.limits[1]) * t.scale
                lower[i] = max(lower[i], value)
                nominal[i] = max(nominal[i], value)
                upper[i] = max(upper[i], value)
        return SearchSpace(nominal, lower, upper, self.tunables)


def rest_accel_floor(sigma_m_s2: float, rate_hz: float, rest_time_s: float) -> float:
    """The smallest rest threshold (a fraction of g) at which a board at rest, its accelerometer's
    white noise sigma_m_s2 per axis and per sample at rate_hz, is seen at rest for rest_time_s
    half the time: the MEKF's test resets its rest clock on any sample whose deviation from
    its low-passed value exceeds the threshold, and that squared deviation over sigma^2 is
    chi-square with 3 degrees of freedom; n = rest_time_s * rate_hz samples in a row must pass, so
    each must with probability 0.5^(1/n). Below this a resting board is more often declared moving
    than at rest."""
    from scipy.stats import chi2  # here, not at import: razor-tune's start goes without scipy.stats

    n = max(1.0, rest_time_s * rate_hz)
    per_sample = -math.expm1(math.log(0.5) / n)  # 1 - 0.5^(1/n), exact for small values
    return sigma_m_s2 * math.sqrt(float(chi2.isf(per_sample, 3))) / STANDARD_GRAVITY


def noise_floor(doc: dict, tunables: tuple, source: str = "noise.json") -> dict:
    """What this sensor's noise model (razor-noise's noise.json) says the filter cannot assume
    less of, {tunable name: value in its unit}: the gyro's white-noise density (rate noise) and
    its Gauss-Markov bias sigma (the bias process), per axis where the filter has axes, else the
    smallest of the three axes (a filter that assumes one axis quieter than the quietest axis
    measured is fitting a trajectory, not this sensor). A bias sigma razor-noise left out (null: the
    record did not support the term) sets no floor. (The rest threshold's floor depends on the
    recordings' rate: ``rest_noise_floor``.)"""
    try:
        gyro = doc["gyro"]
        white = {a: float(gyro[a]["white_noise_rad_s_rt_hz"]) * 180.0 / math.pi for a in "xyz"}
        sigma = {a: float(gyro[a]["gm_sigma_deg_s"]) for a in "xyz" if gyro[a]["gm_sigma_deg_s"] is not None}
    except (KeyError, TypeError, ValueError):
        raise TuningError(f"{source}: not a noise model of razor-noise (no gyro x, y, z with "
                          "white_noise_rad_s_rt_hz and gm_sigma_deg_s)") from None
    if not all(math.isfinite(v) and v > 0 for v in [*white.values(), *sigma.values()]):
        raise TuningError(f"{source}: the gyro's white noise and bias sigma must be positive numbers")
    floor = {}
    for t in tunables:
        if t.name in ("gyro_noise_deg_s_rt_hz",):
            floor[t.name] = min(white.values())
        elif t.name == "bias_sigma_deg_s" and sigma:
            floor[t.name] = min(sigma.values())
        elif t.name.startswith("gm_sigma_") and t.name[9] in sigma:
            floor[t.name] = sigma[t.name[9]]
    return floor


def rest_noise_floor(doc: dict, rate_hz: float, rest_time_s: float, source: str = "noise.json") -> float | None:
    """The floor of a rest detector's accelerometer threshold (a fraction of g) that this sensor's
    noise model sets for recordings at rate_hz: ``rest_accel_floor`` of the accelerometer's white
    noise per sample at that rate (density x sqrt(rate), the RMS of the three axes: the test is on
    the deviation's norm; with unequal axes a board lying still passes at the floor less than half
    the time, so the floor errs low). None when the model has no accelerometer or razor-noise left
    its white noise out (null)."""
    accel = doc.get("accel")
    if accel is None:
        return None
    try:
        white = [accel[a]["white_noise_m_s2_rt_hz"] for a in "xyz"]
        if any(w is None for w in white):
            return None
        white = [float(w) for w in white]
    except (KeyError, TypeError, ValueError):
        raise TuningError(f"{source}: the accelerometer's noise needs white_noise_m_s2_rt_hz for x, y and z") from None
    if not all(math.isfinite(w) and w > 0 for w in white):
        raise TuningError(f"{source}: the accelerometer's white noise must be positive numbers")
    return rest_accel_floor(math.sqrt(sum(w * w for w in white) / 3.0) * math.sqrt(rate_hz), rate_hz, rest_time_s)
