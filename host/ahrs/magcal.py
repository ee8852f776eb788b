"""Hard-iron calibration of the magnetometer: the offset that the board's own magnetised parts add to
every reading. Without it the tilt-compensated heading is wrong by tens of degrees (a typical
MPU-9250 board has 0.1-0.2 gauss of hard iron against a horizontal field of about 0.2 gauss).

Readings m = M f + c + noise, with f the Earth's field in the body frame (constant norm) and M close
to a rotation, lie on a sphere around c. The least-squares sphere |m - c|^2 = r^2 is linear in c and
k = r^2 - |c|^2: 2 m.c + k = |m|^2 (the linear sphere fit). It is only determined when the
board was turned through enough directions; ``HardIronFit.spread`` says how well: the readings'
smallest standard deviation (over all directions) relative to that of an even cover of the sphere,
r / sqrt(3). It is near 0 when they lie in a plane (turns about one axis only) or in one spot (a board
at rest). A fitted radius far from any Earth field (0.15-1 gauss) also means the turns did not
determine the sphere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.errors import RazorError
from protocol.recording import MAG_FIELDS, MAG_UNITS, Recording

MIN_SPREAD = 0.3  # below this the turns were too few (nearly planar) for a trustworthy centre
MIN_SAMPLES = 50
EARTH_FIELD_GAUSS = (0.15, 1.0)  # a plausible fitted radius


class CalibrationError(RazorError):
    """The magnetometer data cannot determine a calibration."""


@dataclass(frozen=True)
class HardIronFit:
    """offset_gauss (3); radius_gauss (field norm seen); residual_gauss (RMS of |m - c| - r);
    spread (0..1, how many directions the turns covered); samples used."""

    offset_gauss: tuple[float, float, float]
    radius_gauss: float
    residual_gauss: float
    spread: float
    samples: int


def fit_sphere(m: np.ndarray) -> tuple[np.ndarray, float, float, float]:
    """Least-squares sphere through points m (N, 3): centre (3), radius, RMS radial residual, spread."""
    m = np.asarray(m, dtype=np.float64)
    A = np.hstack([2.0 * m, np.ones((m.shape[0], 1))])
    b = np.einsum("ij,ij->i", m, m)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    centre = sol[:3]
    radius = float(np.sqrt(max(sol[3] + centre @ centre, 0.0)))
    d = m - centre
    dist = np.linalg.norm(d, axis=1)
    residual = float(np.sqrt(np.mean((dist - radius) ** 2)))
    sd_min = math.sqrt(max(float(np.linalg.eigvalsh(np.cov(m.T))[0]), 0.0))
    spread = min(1.0, sd_min * math.sqrt(3.0) / radius) if radius > 0 else 0.0
    return centre, radius, residual, spread


def fit_hard_iron(rec: Recording, min_spread: float = MIN_SPREAD) -> HardIronFit:
    """The hard-iron offset (gauss) from the fresh, finite magnetometer samples of a recording in
    which the board was turned through many directions. CalibrationError if the data cannot
    determine it (too few samples, or turns that did not cover enough directions)."""
    use = rec.fresh(MAG_FIELDS) & np.isfinite(rec.mag).all(axis=1) & (np.abs(rec.mag).sum(axis=1) > 0)
    m = rec.mag[use] * MAG_UNITS[rec.mag_unit]
    if m.shape[0] < MIN_SAMPLES:
        raise CalibrationError(f"only {m.shape[0]} usable magnetometer samples; a hard-iron fit needs "
                               f"at least {MIN_SAMPLES}")
    centre, radius, residual, spread = fit_sphere(m)
    lo, hi = EARTH_FIELD_GAUSS
    if spread < min_spread or not lo <= radius <= hi:
        raise CalibrationError(f"the board was not turned through enough directions to fit the "
                               f"hard iron (spread {spread:.2f}, need {min_spread:.2f}; fitted field "
                               f"{radius:.3f} gauss): record a "
                               "calibration with turns about every axis")
    return HardIronFit(offset_gauss=tuple(float(c) for c in centre), radius_gauss=radius,
                       residual_gauss=residual, spread=spread, samples=int(m.shape[0]))
