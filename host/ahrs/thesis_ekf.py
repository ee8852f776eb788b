"""The thesis EKF (Gessesse 2018, section 3.6): the attitude quaternion's vector part and the gyro
bias, the bias a first-order Gauss-Markov process, and the roll / pitch / heading angles turned
into a quaternion as the measurement with H = [I3 0].

State x = [p1, p2, p3, bx, by, bz], p0 = +sqrt(1 - |p_v|^2). The mean is propagated by the exact
rotation with the trapezoidal rate, the covariance with the model's Jacobians; the measurement's
noise is stated as angle noise and mapped onto the quaternion (R = J diag(r^2) J^T). Where the
thesis's form is singular (a rotation of 180 degrees: p0 -> 0), the state is kept in a chart that
moves before p0 falls below 0.5. docs/filters.md derives the model (the thesis's eq. 3.57 is
garbled) and gives the figures; ``tests/test_filters.py`` shows that the step, the batch run and
the kernel agree.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit

from host.ahrs.estimate import ACCEL_UPDATE, BRIDGED, INITIALISED, MAG_UPDATE, PREDICTED, RECHARTED, SKIPPED, TILT_ONLY
from host.ahrs.filter import N_DIAG, Filter
from host.ahrs.kernels import JIT, STEP, compile_for
from host.ahrs.layout import Coef, Coefficients, Slots, counters
from host.ahrs.measurement import HEADING, TILT, Measurements, measure
from host.ahrs.quaternion import (euler_to_q, euler_to_q_jacobian, q_conj, q_from_rotvec, q_mul,
                                  q_normalise, q_rotate, q_to_euler)
from host.ahrs.settings import ThesisSettings

EARTH_RATE = 7.2921150e-5  # rad/s, WGS-84
TILT_ONLY_MAX_PITCH = math.radians(80.0)  # beyond this, roll from the accelerometer is unusable

COUNTS = counters(
    "ThesisCounts", "samples", "predicted", "updated", "tilt_only_updates", "gyro_not_finite",
    "time_not_increasing", "gaps_bridged", "no_tilt", "tilt_only_skipped_near_vertical", "chart_changes",
    "before_initialisation", "update_rejected")
C = COUNTS.at


def _earth_rate_ned(latitude_rad):
    """The Earth's rate in NED at a latitude (zero without one: no compensation)."""
    if latitude_rad is None:
        return (0.0, 0.0, 0.0)
    return (EARTH_RATE * math.cos(latitude_rad), 0.0, -EARTH_RATE * math.sin(latitude_rad))


def _square(v):
    return v * v


COEFFICIENTS = Coefficients(
    "ThesisCoefficients",
    Coef("inv_tau", "gm_tau_s", 3, lambda v: 1.0 / np.asarray(v)),
    Coef("gm_var", "gm_sigma_rad_s", 3, lambda v: _square(np.asarray(v))),
    Coef("r_roll_var", "r_roll_rad", derive=_square), Coef("r_pitch_var", "r_pitch_rad", derive=_square),
    Coef("r_heading_var", "r_heading_rad", derive=_square),
    Coef("gyro_white_var", "gyro_white_rad_s_rt_hz", 3, lambda v: _square(np.asarray(v))),
    Coef("p0_attitude_var", "p0_attitude_rad", derive=lambda v: 0.25 * v * v),  # vector-part units (angle / 2)
    Coef("p0_bias_var", "p0_bias_rad_s", derive=_square),
    Coef("declination", "declination_rad", derive=lambda v: v or 0.0),
    Coef("earth_rate", "latitude_rad", 3, _earth_rate_ned),
    Coef("earth_rate_on", "latitude_rad", derive=lambda v: 0.0 if v is None else 1.0),
    Coef("gap", "gap_s"), Coef("hard_iron", "mag_hard_iron_gauss", 3))
K = COEFFICIENTS.at

AUX_SLOTS = Slots("ThesisAux", """
    t_last          the last sample's time
    initialised     1 once the attitude is initialised
    dt_normal       the last step no longer than gap_s (the mean moves by it over a gap)
    bridged_s       seconds bridged over gaps
    chart_identity  1 while the chart is the identity (the thesis's own form)
    gyro[3]         the last gyro sample (the trapezoidal rate)
    decay_dt        the step whose bias decay is kept (-1: none yet)
    decay[3]        exp(-dt / tau) per axis for that step
""")
AUX = AUX_SLOTS.at

# One filter's arrays: the state and its covariance, the chart, scratch (Phi P in the propagation,
# J P in a chart's change, H P and the transposed gain in an update), aux, counts and the step's
# diagnostics.
ThesisState = namedtuple("ThesisState", "x P chart phi_p jp hp gain aux counts diag")


# --- the pieces of one step ---------------------------------------------------------------------
# Small helpers take and return tuples; those that update arrays are inlined into ``_step``.


@njit(**JIT)
def _p0(p1, p2, p3):
    return math.sqrt(max(0.0, 1.0 - p1 * p1 - p2 * p2 - p3 * p3))


@njit(**JIT)
def _chart_attitude(p1, p2, p3, chart):
    """The attitude q = C (x) p, body -> NED, w >= 0 (chart a 4-tuple)."""
    return q_normalise(q_mul(chart, (_p0(p1, p2, p3), p1, p2, p3)))


@njit(**JIT, inline="always")
def _state_attitude(x, chart, aux):
    if aux[AUX.chart_identity] > 0.0:  # the identity chart: p itself
        return _p0(x[0], x[1], x[2]), x[0], x[1], x[2]
    return _chart_attitude(x[0], x[1], x[2], (chart[0], chart[1], chart[2], chart[3]))


@njit(**JIT)
def _inv3(s00, s01, s02, s10, s11, s12, s20, s21, s22):
    """The inverse of a 3x3 matrix by cofactors, row by row (9-tuple), and its determinant (0 when
    the matrix is not invertible)."""
    c00 = s11 * s22 - s12 * s21
    c01 = s12 * s20 - s10 * s22
    c02 = s10 * s21 - s11 * s20
    det = s00 * c00 + s01 * c01 + s02 * c02
    if not (math.isfinite(det) and abs(det) > 1e-300):
        return (0.0,) * 9, 0.0
    d = 1.0 / det
    return ((c00 * d, (s02 * s21 - s01 * s22) * d, (s01 * s12 - s02 * s11) * d,
             c01 * d, (s00 * s22 - s02 * s20) * d, (s02 * s10 - s00 * s12) * d,
             c02 * d, (s01 * s20 - s00 * s21) * d, (s00 * s11 - s01 * s10) * d), det)


@njit(**JIT, inline="always")
def _initialise(x, P, chart, aux, coef, roll, pitch, heading):
    """Attitude from the first measured angles (heading 0 when there is none), bias 0."""
    q = q_normalise(euler_to_q(roll, pitch, heading))
    P[:, :] = 0.0
    for i in range(3):
        P[i, i] = coef[K.p0_attitude_var]
        P[3 + i, 3 + i] = coef[K.p0_bias_var]
        x[3 + i] = 0.0
    if q[0] >= 0.5:
        chart[0], chart[1], chart[2], chart[3] = 1.0, 0.0, 0.0, 0.0
        x[0], x[1], x[2] = q[1], q[2], q[3]
        aux[AUX.chart_identity] = 1.0
    else:
        chart[0], chart[1], chart[2], chart[3] = q[0], q[1], q[2], q[3]
        x[0] = x[1] = x[2] = 0.0
        aux[AUX.chart_identity] = 0.0
    aux[AUX.initialised] = 1.0


@njit(**JIT, inline="always")
def _flip_cross(P):
    for i in range(3):
        for j in range(3):
            P[i, 3 + j] = -P[i, 3 + j]
            P[3 + j, i] = -P[3 + j, i]


@njit(**JIT)
def _sandwich(M, d0, d1, d2):
    """M diag(d) M^T for a 3x3 M (rows, 9-tuple): its upper triangle 00, 01, 02, 11, 12, 22."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = M
    return (m00 * m00 * d0 + m01 * m01 * d1 + m02 * m02 * d2,
            m00 * m10 * d0 + m01 * m11 * d1 + m02 * m12 * d2,
            m00 * m20 * d0 + m01 * m21 * d1 + m02 * m22 * d2,
            m10 * m10 * d0 + m11 * m11 * d1 + m12 * m12 * d2,
            m10 * m20 * d0 + m11 * m21 * d1 + m12 * m22 * d2,
            m20 * m20 * d0 + m21 * m21 * d1 + m22 * m22 * d2)


@njit(**JIT)
def attitude_rate(p0, p1, p2, p3, w0, w1, w2):
    """d p_v / dt = 1/2 (p0 w + p_v x w) for body rate w (rad/s): the vector part of 1/2 p (x) w."""
    return (0.5 * (p0 * w0 + p2 * w2 - p3 * w1), 0.5 * (p0 * w1 + p3 * w0 - p1 * w2),
            0.5 * (p0 * w2 + p1 * w1 - p2 * w0))


@njit(**JIT)
def _jacobians(p0, p1, p2, p3, w0, w1, w2):
    """The continuous-time Jacobians of ``attitude_rate`` (rows, 9-tuples), p0 = sqrt(1 - |p_v|^2):
    F_qq = d p_v' / d p_v = 1/2 (-w p_v^T / p0 - [w x]); G = 1/2 (p0 I + [p_v x]) = -d p_v' / d b."""
    h = 0.5 / p0
    F = (-h * w0 * p1, -h * w0 * p2 + 0.5 * w2, -h * w0 * p3 - 0.5 * w1,
         -h * w1 * p1 - 0.5 * w2, -h * w1 * p2, -h * w1 * p3 + 0.5 * w0,
         -h * w2 * p1 + 0.5 * w1, -h * w2 * p2 - 0.5 * w0, -h * w2 * p3)
    G = (0.5 * p0, -0.5 * p3, 0.5 * p2, 0.5 * p3, 0.5 * p0, -0.5 * p1, -0.5 * p2, 0.5 * p1, 0.5 * p0)
    return F, G


@njit(**JIT, inline="always")
def _predict(x, P, aux, coef, phi_p, w0, w1, w2, dt, dt_mean):
    """Propagate the state by dt with the body rate w (gyro minus Earth rate; the bias is taken off
    here), the mean by dt_mean (smaller across a bridged gap)."""
    p1, p2, p3 = x[0], x[1], x[2]
    p0 = max(_p0(p1, p2, p3), 1e-9)
    w0, w1, w2 = w0 - x[3], w1 - x[4], w2 - x[5]
    # Phi = [[A, B], [0, D]]: A = I + F_qq dt, B = F_qb dt = -G dt, D = exp(-dt / tau)
    F, G = _jacobians(p0, p1, p2, p3, w0, w1, w2)
    a00, a01, a02 = 1.0 + dt * F[0], dt * F[1], dt * F[2]
    a10, a11, a12 = dt * F[3], 1.0 + dt * F[4], dt * F[5]
    a20, a21, a22 = dt * F[6], dt * F[7], 1.0 + dt * F[8]
    g00, g01, g02, g10, g11, g12, g20, g21, g22 = G
    b00, b01, b02 = -dt * g00, -dt * g01, -dt * g02
    b10, b11, b12 = -dt * g10, -dt * g11, -dt * g12
    b20, b21, b22 = -dt * g20, -dt * g21, -dt * g22
    if abs(dt - aux[AUX.decay_dt]) > 1e-9:  # exp(-dt / tau), kept: the sample period repeats (to
        for i in range(3):  # float rounding of the time stamps; 1 ns changes D by 1e-9 / tau)
            aux[AUX.decay + i] = math.exp(-dt * coef[K.inv_tau + i])
        aux[AUX.decay_dt] = dt
    D0, D1, D2 = aux[AUX.decay], aux[AUX.decay + 1], aux[AUX.decay + 2]
    for j in range(6):  # Phi P
        q0, q1, q2, c0, c1, c2 = P[0, j], P[1, j], P[2, j], P[3, j], P[4, j], P[5, j]
        phi_p[0, j] = a00 * q0 + a01 * q1 + a02 * q2 + b00 * c0 + b01 * c1 + b02 * c2
        phi_p[1, j] = a10 * q0 + a11 * q1 + a12 * q2 + b10 * c0 + b11 * c1 + b12 * c2
        phi_p[2, j] = a20 * q0 + a21 * q1 + a22 * q2 + b20 * c0 + b21 * c1 + b22 * c2
        phi_p[3, j] = D0 * c0
        phi_p[4, j] = D1 * c1
        phi_p[5, j] = D2 * c2
    for i in range(6):  # P = (Phi P) Phi^T, the upper triangle, mirrored
        t0, t1, t2, u0, u1, u2 = phi_p[i, 0], phi_p[i, 1], phi_p[i, 2], phi_p[i, 3], phi_p[i, 4], phi_p[i, 5]
        if i == 0:
            P[0, 0] = a00 * t0 + a01 * t1 + a02 * t2 + b00 * u0 + b01 * u1 + b02 * u2
        if i <= 1:
            P[i, 1] = a10 * t0 + a11 * t1 + a12 * t2 + b10 * u0 + b11 * u1 + b12 * u2
        if i <= 2:
            P[i, 2] = a20 * t0 + a21 * t1 + a22 * t2 + b20 * u0 + b21 * u1 + b22 * u2
        if i <= 3:
            P[i, 3] = D0 * u0
        if i <= 4:
            P[i, 4] = D1 * u1
        P[i, 5] = D2 * u2
    for i in range(1, 6):
        for j in range(i):
            P[i, j] = P[j, i]
    # Q: G diag(n_g^2) G^T dt for the attitude, the exact Gauss-Markov increment for the bias
    q00, q01, q02, q11, q12, q22 = _sandwich(G, coef[K.gyro_white_var] * dt, coef[K.gyro_white_var + 1] * dt, coef[K.gyro_white_var + 2] * dt)
    P[0, 0] += q00
    P[1, 1] += q11
    P[2, 2] += q22
    P[0, 1] += q01
    P[1, 0] += q01
    P[0, 2] += q02
    P[2, 0] += q02
    P[1, 2] += q12
    P[2, 1] += q12
    P[3, 3] += coef[K.gm_var] * (1.0 - D0 * D0)
    P[4, 4] += coef[K.gm_var + 1] * (1.0 - D1 * D1)
    P[5, 5] += coef[K.gm_var + 2] * (1.0 - D2 * D2)
    # the mean: exact rotation over dt_mean, then the bias decay
    # (a product of unit quaternions: the vector part is all the state keeps, p0 follows from it)
    pq = q_mul((p0, p1, p2, p3), q_from_rotvec(w0 * dt_mean, w1 * dt_mean, w2 * dt_mean))
    if pq[0] >= 0.0:
        x[0], x[1], x[2] = pq[1], pq[2], pq[3]
    else:  # the same rotation as -p: the cross-covariance changes sign
        x[0], x[1], x[2] = -pq[1], -pq[2], -pq[3]
        _flip_cross(P)
    x[3] *= D0
    x[4] *= D1
    x[5] *= D2


@njit(**JIT)
def _chart_measurement(z, J, chart, identity, p):
    """The measured quaternion z and its angle Jacobian J (12-tuple) in the chart (z_c = C* z), in
    the hemisphere of p (4-tuple); returns z_c and the vector-part Jacobian Jv (9-tuple, rows)."""
    c0 = (J[0], J[1], J[2], J[3])
    c1 = (J[4], J[5], J[6], J[7])
    c2 = (J[8], J[9], J[10], J[11])
    if not identity:
        cc = q_conj(chart)
        z = q_mul(cc, z)
        c0, c1, c2 = q_mul(cc, c0), q_mul(cc, c1), q_mul(cc, c2)
    s = 1.0 if z[0] * p[0] + z[1] * p[1] + z[2] * p[2] + z[3] * p[3] >= 0.0 else -1.0
    return ((s * z[0], s * z[1], s * z[2], s * z[3]),
            (s * c0[1], s * c1[1], s * c2[1], s * c0[2], s * c1[2], s * c2[2],
             s * c0[3], s * c1[3], s * c2[3]))


@njit(**JIT, inline="always")
def _update(x, P, coef, hp, gain, z, Jv, tilt_only, diag):
    """The quaternion measurement update, H = [I3 0], R = Jv diag(r^2) Jv^T; tilt only: the
    innovation mapped to roll and pitch by the first two rows of Jv^-1. z (4-tuple) and Jv (9-tuple)
    in the chart and the estimate's hemisphere. Writes NIS, its degrees of freedom, the
    innovation and log det S into diag; returns False if rejected (S not positive definite)."""
    nu0, nu1, nu2 = z[1] - x[0], z[2] - x[1], z[3] - x[2]
    j00, j01, j02, j10, j11, j12, j20, j21, j22 = Jv
    rr, rp, rh = coef[K.r_roll_var], coef[K.r_pitch_var], coef[K.r_heading_var]
    if tilt_only:  # y = H nu with H the roll and pitch rows of Jv^-1 (the third row zero)
        H, det_j = _inv3(j00, j01, j02, j10, j11, j12, j20, j21, j22)
        if det_j == 0.0:
            return False
        h00, h01, h02, h10, h11, h12 = H[0], H[1], H[2], H[3], H[4], H[5]
        h20 = h21 = h22 = 0.0
        r00, r01, r02, r11, r12, r22 = rr, 0.0, 0.0, rp, 0.0, 1.0
    else:
        h00, h01, h02, h10, h11, h12, h20, h21, h22 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
        r00, r01, r02, r11, r12, r22 = _sandwich(Jv, rr, rp, rh)
    y0 = h00 * nu0 + h01 * nu1 + h02 * nu2
    y1 = h10 * nu0 + h11 * nu1 + h12 * nu2
    y2 = h20 * nu0 + h21 * nu1 + h22 * nu2
    # hp = H P[0:3, :] (3 x 6)
    if tilt_only:
        for j in range(6):
            hp[0, j] = h00 * P[0, j] + h01 * P[1, j] + h02 * P[2, j]
            hp[1, j] = h10 * P[0, j] + h11 * P[1, j] + h12 * P[2, j]
            hp[2, j] = 0.0
    else:
        for j in range(6):
            hp[0, j], hp[1, j], hp[2, j] = P[0, j], P[1, j], P[2, j]
    s00 = hp[0, 0] * h00 + hp[0, 1] * h01 + hp[0, 2] * h02 + r00
    s01 = hp[0, 0] * h10 + hp[0, 1] * h11 + hp[0, 2] * h12 + r01
    s02 = hp[0, 0] * h20 + hp[0, 1] * h21 + hp[0, 2] * h22 + r02
    s11 = hp[1, 0] * h10 + hp[1, 1] * h11 + hp[1, 2] * h12 + r11
    s12 = hp[1, 0] * h20 + hp[1, 1] * h21 + hp[1, 2] * h22 + r12
    s22 = hp[2, 0] * h20 + hp[2, 1] * h21 + hp[2, 2] * h22 + r22
    Si, det_s = _inv3(s00, s01, s02, s01, s11, s12, s02, s12, s22)
    if not det_s > 0.0:
        return False
    i00, i01, i02, i10, i11, i12, i20, i21, i22 = Si
    for j in range(6):  # the gain, transposed: S^-1 H P
        u0, u1, u2 = hp[0, j], hp[1, j], hp[2, j]
        gain[0, j] = i00 * u0 + i01 * u1 + i02 * u2
        gain[1, j] = i10 * u0 + i11 * u1 + i12 * u2
        gain[2, j] = i20 * u0 + i21 * u1 + i22 * u2
    for i in range(6):
        x[i] += gain[0, i] * y0 + gain[1, i] * y1 + gain[2, i] * y2
    for i in range(6):  # P -= K H P, symmetric
        k0, k1, k2 = gain[0, i], gain[1, i], gain[2, i]
        for j in range(i, 6):
            v = P[i, j] - (k0 * hp[0, j] + k1 * hp[1, j] + k2 * hp[2, j])
            P[i, j] = v
            P[j, i] = v
    n2 = x[0] * x[0] + x[1] * x[1] + x[2] * x[2]
    if n2 >= 1.0:  # keep p a rotation
        sc = math.sqrt((1.0 - 1e-12) / n2)
        x[0] *= sc
        x[1] *= sc
        x[2] *= sc
    diag[0] = (y0 * (i00 * y0 + i01 * y1 + i02 * y2) + y1 * (i10 * y0 + i11 * y1 + i12 * y2)
               + y2 * (i20 * y0 + i21 * y1 + i22 * y2))
    diag[1] = 2.0 if tilt_only else 3.0
    diag[2], diag[3], diag[4] = nu0, nu1, nu2
    diag[5] = math.log(det_s)  # with the NIS: the innovation's negative log-likelihood, less constants
    return True


@njit(**JIT)
def chart_jacobian(D, p):
    """d (D (x) p)_v / d p_v for unit p (4-tuple, p0 = sqrt(1 - |p_v|^2) > 0): L(D)_vv -
    L(D)_v0 p_v^T / p0, with L(D) the matrix of left multiplication by D (rows, 9-tuple)."""
    h = 1.0 / p[0]
    return (D[0] - D[1] * p[1] * h, -D[3] - D[1] * p[2] * h, D[2] - D[1] * p[3] * h,
            D[3] - D[2] * p[1] * h, D[0] - D[2] * p[2] * h, -D[1] - D[2] * p[3] * h,
            -D[2] - D[3] * p[1] * h, D[1] - D[3] * p[2] * h, D[0] - D[3] * p[3] * h)


@njit(**JIT, inline="always")
def _rechart(x, P, jp, D):
    """Re-express p as D (x) p (the chart moves by D^-1), the covariance by ``chart_jacobian``."""
    p = (max(_p0(x[0], x[1], x[2]), 1e-9), x[0], x[1], x[2])
    n = q_mul(D, p)
    J = chart_jacobian(D, p)
    sign = 1.0 if n[0] >= 0.0 else -1.0  # -n is the same rotation, its Jacobian -J
    x[0], x[1], x[2] = sign * n[1], sign * n[2], sign * n[3]
    for i in range(3):  # sign J P[0:3, :] (3 x 6)
        j0, j1, j2 = sign * J[3 * i], sign * J[3 * i + 1], sign * J[3 * i + 2]
        for j in range(6):
            jp[i, j] = j0 * P[0, j] + j1 * P[1, j] + j2 * P[2, j]
    for i in range(3):
        for j in range(3):
            P[i, j] = sign * (jp[i, 0] * J[3 * j] + jp[i, 1] * J[3 * j + 1] + jp[i, 2] * J[3 * j + 2])
        for j in range(3, 6):
            P[i, j] = jp[i, j]
            P[j, i] = jp[i, j]


@njit(**JIT, inline="always")
def _keep_chart(x, P, chart, aux, counts, jp):
    """Move the chart before p0 gets small; return to the identity chart when it can. Returns
    RECHARTED (counted) if it moved, else 0."""
    p0 = _p0(x[0], x[1], x[2])
    if p0 < 0.5:  # rotation angle in the chart beyond 120 degrees: centre the chart on p
        q = _state_attitude(x, chart, aux)
        _rechart(x, P, jp, (p0, -x[0], -x[1], -x[2]))
        chart[0], chart[1], chart[2], chart[3] = q[0], q[1], q[2], q[3]
        x[0] = x[1] = x[2] = 0.0
        aux[AUX.chart_identity] = 0.0
        counts[C.chart_changes] += 1
        return RECHARTED
    if aux[AUX.chart_identity] == 0.0:
        q = _state_attitude(x, chart, aux)
        if q[0] > 0.7071067811865476:  # within 90 degrees of the identity: back to the thesis's form
            _rechart(x, P, jp, (chart[0], chart[1], chart[2], chart[3]))
            chart[0], chart[1], chart[2], chart[3] = 1.0, 0.0, 0.0, 0.0
            x[0], x[1], x[2] = q[1], q[2], q[3]
            aux[AUX.chart_identity] = 1.0
            counts[C.chart_changes] += 1
            return RECHARTED
    return 0


@njit(**STEP, inline="always")
def _start(x, P, chart, aux, counts, coef, t, gyro, flags, angles):
    """Initialise from the first sample with a usable tilt; before it, samples are skipped."""
    if not flags & TILT:
        counts[C.before_initialisation] += 1
        return SKIPPED
    _initialise(x, P, chart, aux, coef, angles[0], angles[1], angles[2] if flags & HEADING else 0.0)
    aux[AUX.t_last] = t
    aux[AUX.gyro], aux[AUX.gyro + 1], aux[AUX.gyro + 2] = gyro[0], gyro[1], gyro[2]
    return INITIALISED


@njit(**STEP, inline="always")
def _time_step(aux, counts, coef, t):
    """(dt, dt for the mean, status): SKIPPED for a step <= 0, BRIDGED for a gap longer than gap_s
    (the mean then moves by the last normal step only)."""
    dt = t - aux[AUX.t_last]
    if not dt > 0.0:
        counts[C.time_not_increasing] += 1
        return 0.0, 0.0, SKIPPED
    aux[AUX.t_last] = t
    if dt > coef[K.gap]:
        counts[C.gaps_bridged] += 1
        aux[AUX.bridged_s] += dt
        return dt, aux[AUX.dt_normal], PREDICTED | BRIDGED
    aux[AUX.dt_normal] = dt
    return dt, dt, PREDICTED


@njit(**STEP, inline="always")
def _body_rate(x, chart, aux, coef, gyro):
    """The trapezoidal gyro rate over the step, less the Earth rate seen in the body frame."""
    w0, w1, w2 = 0.5 * (gyro[0] + aux[AUX.gyro]), 0.5 * (gyro[1] + aux[AUX.gyro + 1]), 0.5 * (gyro[2] + aux[AUX.gyro + 2])
    aux[AUX.gyro], aux[AUX.gyro + 1], aux[AUX.gyro + 2] = gyro[0], gyro[1], gyro[2]
    if coef[K.earth_rate_on] > 0.0:
        e = q_rotate(q_conj(_state_attitude(x, chart, aux)), (coef[K.earth_rate], coef[K.earth_rate + 1], coef[K.earth_rate + 2]))
        w0, w1, w2 = w0 - e[0], w1 - e[1], w2 - e[2]
    return w0, w1, w2


@njit(**STEP, inline="always")
def _measurement(x, chart, aux, counts, flags, angles, z, J):
    """The measurement to use in the chart: (usable, tilt only, z_c, Jv). Without a heading the
    estimate's own heading completes the angles and the update leaves it free; near vertical the
    accelerometer's roll is unusable and there is no update."""
    tilt_only = not flags & HEADING
    if tilt_only:
        if abs(angles[1]) > TILT_ONLY_MAX_PITCH:
            counts[C.tilt_only_skipped_near_vertical] += 1
            return False, True, z, (0.0,) * 9
        heading = q_to_euler(_state_attitude(x, chart, aux))[2]
        z = euler_to_q(angles[0], angles[1], heading)
        J = euler_to_q_jacobian(angles[0], angles[1], heading)
    p = (_p0(x[0], x[1], x[2]), x[0], x[1], x[2])
    zc, Jv = _chart_measurement(z, J, (chart[0], chart[1], chart[2], chart[3]), aux[AUX.chart_identity] > 0.0, p)
    return True, tilt_only, zc, Jv


@njit(**STEP, inline="always")
def _correct(x, P, chart, aux, counts, coef, hp, gain, diag, flags, angles, z, J):
    """The measurement update if the sample has one; returns its status bits (ACCEL_UPDATE with
    MAG_UPDATE, or with TILT_ONLY) or 0."""
    if not flags & TILT:
        counts[C.no_tilt] += 1
        return 0
    usable, tilt_only, zc, Jv = _measurement(x, chart, aux, counts, flags, angles, z, J)
    if not usable:
        return 0
    if not _update(x, P, coef, hp, gain, zc, Jv, tilt_only, diag):
        counts[C.update_rejected] += 1
        return 0
    counts[C.updated] += 1
    counts[C.tilt_only_updates] += tilt_only
    return ACCEL_UPDATE | (TILT_ONLY if tilt_only else MAG_UPDATE)


@njit(**STEP, inline="always")
def _step(s, coef, sample, record):
    """One sample (``_sample``: t (s), gyro (3-tuple, rad/s), the measurement flags, angles
    (3-tuple) and, where HEADING, z (4-tuple) and J (12-tuple) from ``measurement``). Returns the
    status bits; every sample not used in full is counted. (record: nothing to keep, no smoother.)"""
    t, gyro, flags, angles, z, J = sample
    x, P, chart, aux, counts, diag = s.x, s.P, s.chart, s.aux, s.counts, s.diag
    counts[C.samples] += 1
    diag[0] = diag[1] = diag[5] = np.nan
    if not (math.isfinite(gyro[0]) and math.isfinite(gyro[1]) and math.isfinite(gyro[2])):
        counts[C.gyro_not_finite] += 1
        return SKIPPED
    if aux[AUX.initialised] == 0.0:
        return _start(x, P, chart, aux, counts, coef, t, gyro, flags, angles)
    dt, dt_mean, status = _time_step(aux, counts, coef, t)
    if status & SKIPPED:
        return status
    w0, w1, w2 = _body_rate(x, chart, aux, coef, gyro)
    _predict(x, P, aux, coef, s.phi_p, w0, w1, w2, dt, dt_mean)
    counts[C.predicted] += 1
    if status & BRIDGED:  # unknown motion in the gap: the attitude is as uncertain as at the start
        for i in range(3):
            P[i, i] += coef[K.p0_attitude_var]
    status |= _correct(x, P, chart, aux, counts, coef, s.hp, s.gain, diag, flags, angles, z, J)
    # (one step turns p by |w| dt / 2 at most, so p0 stays well away from 0 until this check)
    return status | _keep_chart(x, P, chart, aux, counts, s.jp)


# --- what host.ahrs.kernels builds the shared loops from -----------------------------------------

N_AUX, N_COUNTS = AUX_SLOTS.size, COUNTS.size  # (numba reads module constants)


@njit(**JIT)
def _new_state(coef):
    aux = np.zeros(N_AUX)
    aux[AUX.dt_normal] = min(0.01, coef[K.gap])
    aux[AUX.chart_identity] = 1.0
    aux[AUX.decay_dt] = -1.0  # no decay kept yet
    return ThesisState(x=np.zeros(6), P=np.zeros((6, 6)), chart=np.array([1.0, 0.0, 0.0, 0.0]),
                       phi_p=np.zeros((6, 6)), jp=np.zeros((3, 6)), hp=np.zeros((3, 6)), gain=np.zeros((3, 6)),
                       aux=aux, counts=np.zeros(N_COUNTS, np.int64), diag=np.zeros(N_DIAG))


@njit(**STEP, inline="always")
def _sample(inputs, i):
    t, gyro, flags, angles, z4, jac = inputs
    return (t[i], (gyro[i, 0], gyro[i, 1], gyro[i, 2]), flags[i],
            (angles[i, 0], angles[i, 1], angles[i, 2]), (z4[i, 0], z4[i, 1], z4[i, 2], z4[i, 3]),
            (jac[i, 0], jac[i, 1], jac[i, 2], jac[i, 3], jac[i, 4], jac[i, 5], jac[i, 6], jac[i, 7],
             jac[i, 8], jac[i, 9], jac[i, 10], jac[i, 11]))


@njit(**STEP, inline="always")
def _raw_sample(coef, t, gyro, accel, mag, fresh):
    """A raw sample through ``measure`` (less the hard iron), as ``_sample`` gives one."""
    f, roll, pitch, heading = measure((accel[0], accel[1], accel[2]),
                                      (mag[0] - coef[K.hard_iron], mag[1] - coef[K.hard_iron + 1],
                                       mag[2] - coef[K.hard_iron + 2]), fresh, coef[K.declination])
    return (t, (gyro[0], gyro[1], gyro[2]), f, (roll, pitch, heading), euler_to_q(roll, pitch, heading),
            euler_to_q_jacobian(roll, pitch, heading))


@njit(**STEP, inline="always")
def _attitude(s):
    return _state_attitude(s.x, s.chart, s.aux)


@njit(**STEP, inline="always")
def _bias(s):
    return s.x[3], s.x[4], s.x[5]


@njit(**STEP, inline="always")
def _likelihood_updates(diag):
    return 1.0  # every update (of two or three degrees of freedom)


KERNELS = compile_for(globals())


class ThesisEkf(Filter):
    """The thesis EKF (``host.ahrs.FILTERS["thesis"]``)."""

    name = "thesis"
    label = "thesis EKF"
    Settings = ThesisSettings
    COEFFICIENTS = COEFFICIENTS
    COUNTS = COUNTS
    INPUTS = ("t_s", "gyro", "flags", "angles", "z4", "jac")
    kernels = KERNELS

    def check_prepared(self, m: Measurements, settings: ThesisSettings) -> None:
        """The measured angles hold the declination too."""
        super().check_prepared(m, settings)
        if not math.isclose(m.declination_rad, settings.declination_rad or 0.0, abs_tol=1e-12):
            raise ValueError("measurements prepared with another declination than the settings have: use "
                             "prepare_for(recording, settings)")

    def updates_line(self, c: dict) -> str:
        return (f"{c['updated']:,} ({c['tilt_only_updates']:,} tilt only), {c['update_rejected']:,} rejected, "
                f"{c['chart_changes']:,} chart changes")


THESIS_EKF = ThesisEkf()
