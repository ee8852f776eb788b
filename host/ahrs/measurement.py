"""The thesis EKF's measurement: roll and pitch from the accelerometer, tilt-compensated heading from
the magnetometer plus declination, and the three angles as a quaternion (``euler_to_q``).

Body FRD, specific force (level and at rest f = [0, 0, -g]), ZYX angles (DESIGN.md):

    roll  = atan2(-f_y, -f_z)
    pitch = atan2(f_x, sqrt(f_y^2 + f_z^2))

Tilt compensation levels the field with the measured roll and pitch, m_h = Ry(pitch) Rx(roll) m; since
m = R^T m_ned and R = Rz(psi) Ry Rx, m_h = Rz(-psi) [m_N, 0, m_D] = [m_N cos psi, -m_N sin psi, m_D],
so the magnetic heading is atan2(-m_h,y, m_h,x):

    heading = atan2(sin(roll) m_z - cos(roll) m_y,
                    cos(pitch) m_x + sin(pitch) (sin(roll) m_y + cos(roll) m_z)) + declination

(the thesis's eq. 3.37 is garbled; this is derived here and tested against simulated ideal sensors).
The quaternion of the angles and its Jacobian with respect to them (``euler_to_q_jacobian``) map the
angle noise R = diag(r_roll^2, r_pitch^2, r_heading^2) onto the quaternion measurement.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from host.ahrs.quaternion import euler_to_q, euler_to_q_jacobian, to_euler, wrap_pi
from protocol.recording import MAG_FIELDS, MAG_UNITS, Recording

TILT = 1  # flags: roll and pitch measured (accelerometer usable)
HEADING = 2  # heading measured (fresh, usable magnetometer)
MIN_SPECIFIC_FORCE = 0.5  # m/s^2: below it (free fall, a zeroed sample) the tilt is unknown
MIN_HORIZONTAL_FIELD = 0.02  # of the field's norm: below it the heading is unknown (field vertical)


@njit(cache=True)
def accel_tilt(f):
    """(roll, pitch) in rad from specific force f (3) m/s^2 in FRD."""
    return math.atan2(-f[1], -f[2]), math.atan2(f[0], math.sqrt(f[1] * f[1] + f[2] * f[2]))


@njit(cache=True)
def tilt_compensated_heading(m, roll, pitch, declination):
    """Heading (rad, true north, in [-pi, pi)) from field m (3, any unit) in FRD and roll, pitch;
    also returns the levelled horizontal field's share of |m| (to judge whether heading is usable)."""
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    hy = sr * m[2] - cr * m[1]
    hx = cp * m[0] + sp * (sr * m[1] + cr * m[2])
    norm = math.sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2])
    share = math.sqrt(hx * hx + hy * hy) / norm if norm > 0.0 else 0.0
    return wrap_pi(math.atan2(hy, hx) + declination), share


@njit(cache=True)
def measure(accel, mag, mag_fresh, declination):
    """(flags, roll, pitch, heading) from accel (3) m/s^2 and mag (3) in FRD; flags holds TILT and
    HEADING for what was measured. Non-finite or degenerate readings give no measurement (flag
    clear, angle NaN)."""
    fn = math.sqrt(accel[0] * accel[0] + accel[1] * accel[1] + accel[2] * accel[2])
    if not (math.isfinite(fn) and fn > MIN_SPECIFIC_FORCE):
        return 0, np.nan, np.nan, np.nan
    roll, pitch = accel_tilt(accel)
    if mag_fresh and math.isfinite(mag[0]) and math.isfinite(mag[1]) and math.isfinite(mag[2]):
        heading, share = tilt_compensated_heading(mag, roll, pitch, declination)
        if share > MIN_HORIZONTAL_FIELD:
            return TILT | HEADING, roll, pitch, heading
    return TILT, roll, pitch, np.nan


@njit(cache=True, nogil=True)
def _prepare(accel, mag, mag_fresh, declination, flags, full, angles, z4, jac):
    """flags per sample and, if full, the angles, quaternions and Jacobians (else not touched)."""
    for i in range(accel.shape[0]):
        f, roll, pitch, heading = measure((accel[i, 0], accel[i, 1], accel[i, 2]),
                                          (mag[i, 0], mag[i, 1], mag[i, 2]), mag_fresh[i], declination)
        flags[i] = f
        if not full:
            continue
        angles[i, 0], angles[i, 1], angles[i, 2] = roll, pitch, heading
        if f & HEADING:
            q = euler_to_q(roll, pitch, heading)
            J = euler_to_q_jacobian(roll, pitch, heading)
            for k in range(4):
                z4[i, k] = q[k]
            for k in range(12):
                jac[i, k] = J[k]


@dataclass(frozen=True)
class Measurements:
    """A recording prepared for the filters: t_s (N,) s; gyro (N, 3) rad/s; flags (N,) uint8 of
    TILT / HEADING; angles (N, 3) measured roll, pitch, heading (rad, NaN where not measured);
    z4 (N, 4), jac (N, 12) the quaternion measurement and its Jacobian
    (``euler_to_q_jacobian``'s order; where HEADING), these three None when not prepared; truth_q
    (N, 4) body -> NED or None; accel (N, 3), mag (N, 3) (less the hard iron, in the recording's
    unit) for filters that read the raw vectors; the declination and hard iron used."""

    t_s: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    mag: np.ndarray
    flags: np.ndarray
    angles: np.ndarray | None
    z4: np.ndarray | None
    jac: np.ndarray | None
    truth_q: np.ndarray | None
    declination_rad: float
    hard_iron_gauss: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __len__(self) -> int:
        return int(self.t_s.size)

    @property
    def heading_measured(self) -> bool:
        """True when some sample has a usable magnetometer heading."""
        return bool(np.any(self.flags & HEADING))

    @functools.cached_property
    def truth_euler(self) -> np.ndarray | None:
        """ZYX Euler angles (N, 3) of truth_q (NaN where there is none)."""
        return None if self.truth_q is None else to_euler(self.truth_q)


def prepare(rec: Recording, declination_rad: float = 0.0,
            hard_iron_gauss=(0.0, 0.0, 0.0), angles: bool = True) -> Measurements:
    """Measured angles and quaternions for every sample of rec (magnetometer read where its
    fields_updated bits say it is fresh, less the hard-iron offset), the vectors in float64;
    angles False: without the angles, z4 and jac (None), for a filter that reads the raw vectors."""
    n = len(rec)
    accel = np.ascontiguousarray(rec.accel, dtype=np.float64)
    hard_iron = np.asarray(hard_iron_gauss, dtype=np.float64) / MAG_UNITS[rec.mag_unit]
    mag = np.ascontiguousarray(rec.mag - hard_iron)
    flags = np.zeros(n, np.uint8)
    size = n if angles else 0
    measured, z4, jac = np.empty((size, 3)), np.full((size, 4), np.nan), np.zeros((size, 12))
    _prepare(accel, mag, rec.fresh(MAG_FIELDS), float(declination_rad), flags, angles, measured, z4, jac)
    truth = None if rec.truth_q is None else np.ascontiguousarray(rec.truth_q)
    return Measurements(t_s=rec.t_s,
                        gyro=np.ascontiguousarray(rec.gyro, dtype=np.float64), accel=accel, mag=mag, flags=flags,
                        angles=measured if angles else None, z4=z4 if angles else None,
                        jac=jac if angles else None, truth_q=truth,
                        declination_rad=float(declination_rad),
                        hard_iron_gauss=tuple(float(v) for v in hard_iron_gauss))
