"""Magnetometer calibration: the hard iron (an offset that the board's own magnetised parts add to
every reading) and the soft iron (a distortion of the field by the board's soft magnetic parts),
each fitted to a recording in which the board was turned through many directions, each with the
check that it explains the field. Without the hard iron the tilt-compensated heading is wrong by
tens of degrees (a typical MPU-9250 board has 0.1-0.2 gauss of it against a horizontal field of
about 0.2 gauss).

Readings m = S f + c + noise, with f the Earth's field in the body frame (constant norm), S
symmetric and close to the identity, lie on an ellipsoid around c; with S = I on a sphere. The
least-squares sphere |m - c|^2 = r^2 is linear in c and k = r^2 - |c|^2: 2 m.c + k = |m|^2 (the
linear sphere fit). The ellipsoid m' A m' + 2 b.m' = 1 (m' the readings centred and scaled) is
linear in A and b (the algebraic ellipsoid fit of Li and Griffiths, "Least squares ellipsoid
specific fitting", 2004, without their constraint: an A that is not positive definite is refused);
its correction is f = W (m - c), W = S^-1 symmetric with det W = 1, so |f| is the ellipsoid's
geometric-mean radius.

A fit is only determined when the board was turned through enough directions: ``spread`` is the
readings' smallest standard deviation (over all directions) relative to that of an even cover of
the sphere, r / sqrt(3), near 0 when they lie in a plane (turns about one axis only) or in one
spot (a board at rest). A fitted radius far from any Earth field (0.15-1 gauss) also means the
turns did not determine it.

A determined fit may still not explain the field: a magnet near the board for part of the
recording only, or one fixed in the room (in NED, not in the body), pulls the fit where no offset
fixed to the board is. ``FieldCheck`` compares the field before and after the correction: a
constant field fixed to the board keeps its norm and its dip (its angle below the plane that the
accelerometer's gravity defines) while the board turns, so a correction that is right makes both
more constant. It explains the field when it at least halves the robust spread (the median
absolute deviation, so that a disturbed part of the recording does not decide) of both.
docs/filters.md has the figures that chose this rule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from protocol.errors import RazorError
from protocol.recording import ACCEL_FIELDS, MAG_FIELDS, MAG_UNITS, Recording
from protocol.sensors import STANDARD_GRAVITY

MIN_SPREAD = 0.3  # below this the turns were too few (nearly planar) for a trustworthy centre
MIN_SAMPLES = 50
EARTH_FIELD_GAUSS = (0.15, 1.0)  # a plausible fitted radius
MAX_AXIS_RATIO = 2.0  # an ellipsoid more elongated is no board's soft iron: the turns did not determine it
EXPLAINED = 0.5  # a fit explains the field when the spreads after are at most this share of those before
STILL_FORCE = 0.03  # the dip is measured where the specific force is within this share of g
MAD_TO_SD = 1.4826  # the median absolute deviation of normal data times this is its standard deviation


class CalibrationError(RazorError):
    """The magnetometer data cannot determine a calibration."""


@njit(cache=True, nogil=True)
def _field_norms(mag, fields, bits, unit, offset, out):
    """Into out, |mag * unit - offset| (float64) of each sample whose ``bits`` are all fresh and
    whose three components are finite, in order; returns how many (np.linalg.norm's sum order)."""
    n = 0
    for i in range(mag.shape[0]):
        if fields[i] & bits != bits:
            continue
        x, y, z = np.float64(mag[i, 0]), np.float64(mag[i, 1]), np.float64(mag[i, 2])
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            continue
        x, y, z = x * unit - offset[0], y * unit - offset[1], z * unit - offset[2]
        out[n] = math.sqrt(x * x + y * y + z * z)
        n += 1
    return n


def field_norms(rec: Recording, hard_iron_gauss) -> np.ndarray:
    """The field's norm (gauss) after the hard iron, at every fresh, finite magnetometer sample."""
    out = np.empty(len(rec))
    n = _field_norms(rec.mag, rec.fields_updated, MAG_FIELDS, MAG_UNITS[rec.mag_unit],
                     np.asarray(hard_iron_gauss, np.float64), out)
    return out[:n]


def robust_spread(x: np.ndarray) -> float:
    """The spread of x (N,) as a standard deviation robust to outliers: 1.4826 times its median
    absolute deviation."""
    return float(MAD_TO_SD * np.median(np.abs(x - np.median(x))))


@dataclass(frozen=True)
class FieldCheck:
    """Whether a correction explains the field: the robust spread of the field's norm (gauss)
    and of its dip (deg, over the samples whose specific force is within 3 % of g; None when
    fewer than MIN_SAMPLES are), before and after the correction."""

    norm_before_gauss: float
    norm_after_gauss: float
    dip_before_deg: float | None
    dip_after_deg: float | None

    @property
    def explains(self) -> bool:
        """At least halves the spread of the norm and of the dip."""
        pairs = [(self.norm_before_gauss, self.norm_after_gauss)]
        if self.dip_before_deg is not None:
            pairs.append((self.dip_before_deg, self.dip_after_deg))
        return all(after <= EXPLAINED * before and before > 0 for before, after in pairs)

    def line(self) -> str:
        """The spreads in words, e.g. "norm spread 113.1 -> 3.1 mG, dip spread 12.4 -> 0.6 deg"."""
        text = f"norm spread {self.norm_before_gauss * 1e3:.1f} -> {self.norm_after_gauss * 1e3:.1f} mG"
        if self.dip_before_deg is not None:
            text += f", dip spread {self.dip_before_deg:.2f} -> {self.dip_after_deg:.2f} deg"
        return text

    def verdict(self) -> str:
        """What the check says, in a few words."""
        if self.explains:
            return "explains the field"
        return ("does not explain the field (it must halve the spreads of its norm and dip): is the field "
                "disturbed in part of the recording or by something not fixed to the board, or already calibrated?")


def _dips_deg(m: np.ndarray, down: np.ndarray) -> np.ndarray:
    """The field's dip (deg, positive below the horizontal) for fields m (N, 3) and unit vectors
    down (N, 3) along gravity."""
    sin_dip = np.einsum("ij,ij->i", m, down) / np.linalg.norm(m, axis=1)
    return np.degrees(np.arcsin(np.clip(sin_dip, -1.0, 1.0)))


def field_check(m: np.ndarray, accel: np.ndarray, corrected: np.ndarray) -> FieldCheck:
    """The check of a correction: fields m (N, 3) before it and ``corrected`` (N, 3) after it, with
    the specific force accel (N, 3, m/s^2) of the same samples (NaN where there is none)."""
    force = np.linalg.norm(accel, axis=1)
    still = np.abs(force / STANDARD_GRAVITY - 1.0) < STILL_FORCE
    dips = [None, None]
    if still.sum() >= MIN_SAMPLES:
        down = -accel[still] / force[still, None]  # the specific force points up at rest
        dips = [robust_spread(_dips_deg(v[still], down)) for v in (m, corrected)]
    return FieldCheck(robust_spread(np.linalg.norm(m, axis=1)), robust_spread(np.linalg.norm(corrected, axis=1)),
                      *dips)


@dataclass(frozen=True)
class HardIronFit:
    """offset_gauss (3); radius_gauss (field norm seen); residual_gauss (RMS of |m - c| - r);
    spread (0..1, how many directions the turns covered); samples used; check (whether
    subtracting the offset explains the field)."""

    offset_gauss: tuple[float, float, float]
    radius_gauss: float
    residual_gauss: float
    spread: float
    samples: int
    check: FieldCheck


@dataclass(frozen=True)
class SoftIronFit:
    """The correction f = W (m - c): offset_gauss c (3); matrix W (3x3, symmetric, det 1, rows);
    radius_gauss (the corrected field's norm); residual_gauss (RMS of |W (m - c)| - r); spread
    (0..1, as for the hard iron); axis_ratio (the ellipsoid's longest axis over its shortest, the
    condition of W: 1 for a sphere); samples used; check (whether the correction explains the
    field)."""

    offset_gauss: tuple[float, float, float]
    matrix: tuple[tuple[float, float, float], ...]
    radius_gauss: float
    residual_gauss: float
    spread: float
    axis_ratio: float
    samples: int
    check: FieldCheck

    def corrected(self, rec: Recording) -> Recording:
        """rec with its magnetometer readings corrected (in its own unit)."""
        unit = MAG_UNITS[rec.mag_unit]
        offset = np.asarray(self.offset_gauss) / unit
        return replace(rec, mag=(rec.mag - offset) @ np.asarray(self.matrix).T)


def fit_sphere(m: np.ndarray) -> tuple[np.ndarray, float, float, float]:
    """Least-squares sphere through points m (N, 3): centre (3), radius, RMS radial residual, spread."""
    m = np.asarray(m, dtype=np.float64)
    A = np.hstack([2.0 * m, np.ones((m.shape[0], 1))])
    b = np.einsum("ij,ij->i", m, m)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    centre = sol[:3]
    radius = float(np.sqrt(max(sol[3] + centre @ centre, 0.0)))
    dist = np.linalg.norm(m - centre, axis=1)
    residual = float(np.sqrt(np.mean((dist - radius) ** 2)))
    return centre, radius, residual, _spread(m, radius)


def fit_ellipsoid(m: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Least-squares (algebraic) ellipsoid through points m (N, 3): its centre c (3), the symmetric
    matrix W (3, 3) with det W = 1 that maps it onto a sphere, |W (m - c)| = r, and r; None when
    the quadric fitted is no ellipsoid."""
    m = np.asarray(m, dtype=np.float64)
    mean = m.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((m - mean) ** 2, axis=1))))
    x, y, z = ((m - mean) / scale).T  # centred and scaled: the normal equations well conditioned
    D = np.column_stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, 2 * x, 2 * y, 2 * z])
    v, *_ = np.linalg.lstsq(D, np.ones_like(x), rcond=None)
    A = np.array([[v[0], v[3], v[4]], [v[3], v[1], v[5]], [v[4], v[5], v[2]]])
    try:
        centre = -np.linalg.solve(A, v[6:])
    except np.linalg.LinAlgError:
        return None
    A = A / (1.0 + centre @ A @ centre)  # (x - centre)' A (x - centre) = 1
    eigval, eigvec = np.linalg.eigh(A)
    if eigval[0] <= 0:
        return None
    root = (eigvec * np.sqrt(eigval)) @ eigvec.T / scale  # |root (m - c)| = 1 in m's unit
    radius = float(np.linalg.det(root) ** (-1.0 / 3.0))
    return mean + scale * centre, radius * root, radius


def _spread(m: np.ndarray, radius: float) -> float:
    sd_min = math.sqrt(max(float(np.linalg.eigvalsh(np.cov(m.T))[0]), 0.0))
    return min(1.0, sd_min * math.sqrt(3.0) / radius) if radius > 0 else 0.0


def _usable(rec: Recording, what: str) -> tuple[np.ndarray, np.ndarray]:
    """The fresh, finite magnetometer readings (gauss, (N, 3)) and the specific force of the same
    samples (NaN where not fresh); CalibrationError when too few for a fit."""
    use = rec.fresh(MAG_FIELDS) & np.isfinite(rec.mag).all(axis=1) & (np.abs(rec.mag).sum(axis=1) > 0)
    m = rec.mag[use].astype(np.float64) * MAG_UNITS[rec.mag_unit]  # (a long log's are float32)
    if m.shape[0] < MIN_SAMPLES:
        raise CalibrationError(f"only {m.shape[0]} usable magnetometer samples; a {what} fit needs "
                               f"at least {MIN_SAMPLES}")
    accel = np.where(rec.fresh(ACCEL_FIELDS)[use, None], rec.accel[use].astype(np.float64), np.nan)
    return m, accel


def _determined(what: str, spread: float, radius: float, min_spread: float) -> None:
    lo, hi = EARTH_FIELD_GAUSS
    if spread < min_spread or not lo <= radius <= hi:
        raise CalibrationError(f"the board was not turned through enough directions to fit the "
                               f"{what} (spread {spread:.2f}, need {min_spread:.2f}; fitted field "
                               f"{radius:.3f} gauss): record a calibration with turns about every axis")


def fit_hard_iron(rec: Recording, min_spread: float = MIN_SPREAD) -> HardIronFit:
    """The hard-iron offset (gauss) from the fresh, finite magnetometer samples of a recording in
    which the board was turned through many directions, with its check. CalibrationError if the
    data cannot determine it (too few samples, or turns that did not cover enough directions)."""
    m, accel = _usable(rec, "hard-iron")
    centre, radius, residual, spread = fit_sphere(m)
    _determined("hard iron", spread, radius, min_spread)
    return HardIronFit(offset_gauss=tuple(float(c) for c in centre), radius_gauss=radius,
                       residual_gauss=residual, spread=spread, samples=int(m.shape[0]),
                       check=field_check(m, accel, m - centre))


def fit_soft_iron(rec: Recording, min_spread: float = MIN_SPREAD) -> SoftIronFit:
    """The soft- and hard-iron correction (an ellipsoid) from the fresh, finite magnetometer
    samples of a recording in which the board was turned through many directions, with its
    check. CalibrationError if the data cannot determine it (too few samples, turns that did not
    cover enough directions, no ellipsoid, or one more elongated than MAX_AXIS_RATIO)."""
    m, accel = _usable(rec, "soft-iron")
    fit = fit_ellipsoid(m)
    if fit is None:
        raise CalibrationError("the magnetometer's readings lie on no ellipsoid: the turns did not determine "
                               "a soft-iron fit (record a calibration with turns about every axis)")
    centre, W, radius = fit
    spread = _spread(m, radius)
    _determined("soft iron", spread, radius, min_spread)
    eig = np.linalg.eigvalsh(W)
    ratio = float(eig[-1] / eig[0])
    if ratio > MAX_AXIS_RATIO:
        raise CalibrationError(f"the fitted ellipsoid's axes differ {ratio:.1f} times (no board's soft iron "
                               f"does more than {MAX_AXIS_RATIO:g}): the turns did not determine it")
    corrected = (m - centre) @ W.T
    residual = float(np.sqrt(np.mean((np.linalg.norm(corrected, axis=1) - radius) ** 2)))
    return SoftIronFit(offset_gauss=tuple(float(c) for c in centre), matrix=tuple(tuple(float(v) for v in row) for row in W),
                       radius_gauss=radius, residual_gauss=residual, spread=spread, axis_ratio=ratio,
                       samples=int(m.shape[0]), check=field_check(m, accel, corrected))
