"""The thesis EKF (Gessesse 2018, section 3.6): quaternion vector part and gyro bias, the bias a
first-order Gauss-Markov process, and the roll / pitch / heading angles turned into a quaternion as
the measurement with H = [I3 0].

State x = [p1, p2, p3, bx, by, bz]: p = [p0, p1, p2, p3] with p0 = +sqrt(1 - |p_v|^2) is the
attitude, and b the gyro bias (rad/s). Model (derived here; the thesis's eq. 3.57 is garbled):

    p' = 1/2 p (x) [0, w],  w = w_m - b - R^T w_ie        (w_ie: Earth rate, when a latitude is set)
    p_v' = 1/2 (p0 w + p_v x w)
    d p_v'/d p_v = 1/2 (-w p_v^T / p0 - [w x]),   d p_v'/d b = -1/2 (p0 I + [p_v x])
    b' = -b / tau + sqrt(2 sigma^2 / tau) n            (per axis)

Discrete: the mean by the exact rotation p <- p (x) exp(w dt / 2) with the trapezoidal rate (the
mean of the step's two gyro samples: second order, where the thesis's Euler step is first) and
b <- exp(-dt / tau) b; the covariance P <- Phi P Phi^T + Q with Phi = I + F dt in the attitude rows and exp(-dt / tau) for the
bias, Q_att = G diag(n_g^2) G^T dt (G = 1/2 (p0 I + [p_v x]), n_g the gyro white-noise density) and
Q_bias = sigma^2 (1 - exp(-2 dt / tau)), the exact Gauss-Markov increment.

Measurement: the quaternion z of the measured angles (``measurement.py``), sign chosen in the
estimate's hemisphere, so heading innovations wrap (179 and -179 degrees are 2 degrees apart, not
358); y = z_v - p_v; R = J diag(r_roll^2, r_pitch^2, r_heading^2) J^T with J = d z_v / d angles, so R
is stated as angle noise and mapped onto the quaternion properly. With no fresh magnetometer the
update is tilt only: the innovation mapped back to roll and pitch (J^-1), heading left free.

Where the thesis's form is singular. p0 -> 0 at a rotation angle of 180 degrees (level with heading
+-180). The filter keeps the thesis's state but in a chart: the attitude is q = C (x) p for a
reference rotation C (the identity normally, so the filter is exactly the thesis's). When the angle
of p passes 120 degrees the chart is moved to the current attitude (p becomes the identity) and the
covariance carried over with the exact Jacobian of the change; when the attitude comes back within
90 degrees of the identity, the chart returns to it. p0 never falls below 0.5.

Bad samples: a non-finite gyro sample is skipped; a time step <= 0 is skipped; a step longer than
gap_s is bridged (the mean is not integrated over the unknown interval, the bias decays, the
attitude covariance grows by the initial one); a sample without usable tilt has no update. Every
case is counted.

Three entry points share these compiled functions: ``ThesisEKF.step`` (one sample, live use),
``run`` (a whole recording, diagnostics per sample) and ``evaluate`` (many parameter sets over one
recording in parallel, returning their errors against truth: the tuner's fitness).
``tests/test_ahrs.py`` shows that they agree.
"""

from __future__ import annotations

import math
import sys

import numpy as np
from numba import njit, prange

from host.ahrs.estimate import (ACCEL_UPDATE, BRIDGED, INITIALISED, MAG_UPDATE, PREDICTED, RECHARTED, SKIPPED,
                                TILT_ONLY, Estimate, OnlineFilter, compile_once, errors_from_sums, kernel_thetas,
                                reference, run_filter)
from host.ahrs.measurement import HEADING, TILT, Measurements, measure, prepare
from host.ahrs.metrics import BOTH, BROAD, LIKELIHOOD, N_ERRORS, THESIS, AttitudeErrors, accumulate_errors
from host.ahrs.quaternion import (euler_to_q, euler_to_q_jacobian, q_conj, q_from_rotvec, q_mul,
                                  q_normalise, q_rotate, q_to_euler)
from host.ahrs.settings import TUNABLE, ThesisSettings, read_settings  # noqa: F401 (the interface)
from protocol.recording import Recording

EARTH_RATE = 7.2921150e-5  # rad/s, WGS-84
TILT_ONLY_MAX_PITCH = math.radians(80.0)  # beyond this, roll from the accelerometer is unusable

# counters (ThesisEKF.counters and Estimate.counters)
COUNTERS = ("samples", "predicted", "updated", "tilt_only_updates", "gyro_not_finite",
            "time_not_increasing", "gaps_bridged", "no_tilt", "tilt_only_skipped_near_vertical",
            "chart_changes", "before_initialisation", "update_rejected")
_N_COUNT = len(COUNTERS)
_N_COEF = 27  # 0-19 and 24-26 from the settings; 20-23 the cached decay of the last dt and that dt
_N_AUX = 8  # t_last, initialised, last normal dt, bridged seconds, chart is identity, last gyro (3)
N_DIAG = 6  # nis, degrees of freedom, innovation (3), log det S
N_SUMS = N_ERRORS + 3  # the kernel's sums: 6 squared errors, samples counted, NIS + log det S, updates

# Compiled with the cache on disk; divisions are guarded, so numpy's error model (no
# ZeroDivisionError checks). Functions that only index arrays they are given are compiled without
# reference counting (_nrt=False): in the per-sample loop, counting references to shared arrays
# costs more than the filter's arithmetic, and contends between cores in the parallel kernel.
_JIT = dict(cache=True, error_model="numpy")
_STEP = dict(_JIT, _nrt=False, fastmath={"contract", "reassoc", "nsz", "arcp"})


# --- coefficients -------------------------------------------------------------------------------


@njit(**_JIT)
def _coefficients(theta, fixed, coef):
    """Derived coefficients from the nine tunables (SI, TUNABLE order) and the fixed settings
    (ThesisSettings.fixed_vector)."""
    for i in range(3):
        coef[i] = 1.0 / theta[i]  # 1 / tau
        coef[3 + i] = theta[3 + i] * theta[3 + i]  # sigma^2
        coef[6 + i] = theta[6 + i] * theta[6 + i]  # r^2
        coef[9 + i] = fixed[i] * fixed[i]  # gyro white density^2
    coef[12] = 0.25 * fixed[3] * fixed[3]  # attitude variance in vector-part units (angle / 2)
    coef[13] = fixed[4] * fixed[4]
    coef[14] = fixed[5]  # declination
    lat = fixed[6]
    if math.isnan(lat):
        coef[15] = coef[16] = coef[17] = coef[18] = 0.0
    else:
        coef[15], coef[16], coef[17] = EARTH_RATE * math.cos(lat), 0.0, -EARTH_RATE * math.sin(lat)
        coef[18] = 1.0
    coef[19] = fixed[7]  # gap_s
    coef[23] = -1.0  # no decay cached yet
    coef[24], coef[25], coef[26] = fixed[8], fixed[9], fixed[10]  # hard iron, gauss


# --- the pieces of one step ---------------------------------------------------------------------
# Small helpers take and return tuples; those that update arrays are inlined into ``_step``.


@njit(**_JIT)
def _p0(p1, p2, p3):
    return math.sqrt(max(0.0, 1.0 - p1 * p1 - p2 * p2 - p3 * p3))


@njit(**_JIT)
def _attitude(p1, p2, p3, chart):
    """The attitude q = C (x) p, body -> NED, w >= 0 (chart a 4-tuple)."""
    return q_normalise(q_mul(chart, (_p0(p1, p2, p3), p1, p2, p3)))


@njit(**_JIT, inline="always")
def _state_attitude(x, chart, aux):
    if aux[4] > 0.0:  # the identity chart: p itself
        return _p0(x[0], x[1], x[2]), x[0], x[1], x[2]
    return _attitude(x[0], x[1], x[2], (chart[0], chart[1], chart[2], chart[3]))


@njit(**_JIT)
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


@njit(**_JIT, inline="always")
def _initialise(x, P, chart, aux, coef, roll, pitch, heading):
    """Attitude from the first measured angles (heading 0 when there is none), bias 0."""
    q = q_normalise(euler_to_q(roll, pitch, heading))
    P[:, :] = 0.0
    for i in range(3):
        P[i, i] = coef[12]
        P[3 + i, 3 + i] = coef[13]
        x[3 + i] = 0.0
    if q[0] >= 0.5:
        chart[0], chart[1], chart[2], chart[3] = 1.0, 0.0, 0.0, 0.0
        x[0], x[1], x[2] = q[1], q[2], q[3]
        aux[4] = 1.0
    else:
        chart[0], chart[1], chart[2], chart[3] = q[0], q[1], q[2], q[3]
        x[0] = x[1] = x[2] = 0.0
        aux[4] = 0.0
    aux[1] = 1.0


@njit(**_JIT, inline="always")
def _flip_cross(P):
    for i in range(3):
        for j in range(3):
            P[i, 3 + j] = -P[i, 3 + j]
            P[3 + j, i] = -P[3 + j, i]


@njit(**_JIT)
def _sandwich(M, d0, d1, d2):
    """M diag(d) M^T for a 3x3 M (rows, 9-tuple): its upper triangle 00, 01, 02, 11, 12, 22."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = M
    return (m00 * m00 * d0 + m01 * m01 * d1 + m02 * m02 * d2,
            m00 * m10 * d0 + m01 * m11 * d1 + m02 * m12 * d2,
            m00 * m20 * d0 + m01 * m21 * d1 + m02 * m22 * d2,
            m10 * m10 * d0 + m11 * m11 * d1 + m12 * m12 * d2,
            m10 * m20 * d0 + m11 * m21 * d1 + m12 * m22 * d2,
            m20 * m20 * d0 + m21 * m21 * d1 + m22 * m22 * d2)


@njit(**_JIT)
def attitude_rate(p0, p1, p2, p3, w0, w1, w2):
    """d p_v / dt = 1/2 (p0 w + p_v x w) for body rate w (rad/s): the vector part of 1/2 p (x) w."""
    return (0.5 * (p0 * w0 + p2 * w2 - p3 * w1), 0.5 * (p0 * w1 + p3 * w0 - p1 * w2),
            0.5 * (p0 * w2 + p1 * w1 - p2 * w0))


@njit(**_JIT)
def _jacobians(p0, p1, p2, p3, w0, w1, w2):
    """The continuous-time Jacobians of ``attitude_rate`` (rows, 9-tuples), p0 = sqrt(1 - |p_v|^2):
    F_qq = d p_v' / d p_v = 1/2 (-w p_v^T / p0 - [w x]); G = 1/2 (p0 I + [p_v x]) = -d p_v' / d b."""
    h = 0.5 / p0
    F = (-h * w0 * p1, -h * w0 * p2 + 0.5 * w2, -h * w0 * p3 - 0.5 * w1,
         -h * w1 * p1 - 0.5 * w2, -h * w1 * p2, -h * w1 * p3 + 0.5 * w0,
         -h * w2 * p1 + 0.5 * w1, -h * w2 * p2 - 0.5 * w0, -h * w2 * p3)
    G = (0.5 * p0, -0.5 * p3, 0.5 * p2, 0.5 * p3, 0.5 * p0, -0.5 * p1, -0.5 * p2, 0.5 * p1, 0.5 * p0)
    return F, G


@njit(**_JIT, inline="always")
def _predict(x, P, coef, T, w0, w1, w2, dt, dt_mean):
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
    if abs(dt - coef[23]) > 1e-9:  # exp(-dt / tau), cached: the sample period repeats (to float
        for i in range(3):  # rounding of the time stamps; 1 ns changes D by 1e-9 / tau)
            coef[20 + i] = math.exp(-dt * coef[i])
        coef[23] = dt
    D0, D1, D2 = coef[20], coef[21], coef[22]
    for j in range(6):  # T = Phi P
        q0, q1, q2, c0, c1, c2 = P[0, j], P[1, j], P[2, j], P[3, j], P[4, j], P[5, j]
        T[0, j] = a00 * q0 + a01 * q1 + a02 * q2 + b00 * c0 + b01 * c1 + b02 * c2
        T[1, j] = a10 * q0 + a11 * q1 + a12 * q2 + b10 * c0 + b11 * c1 + b12 * c2
        T[2, j] = a20 * q0 + a21 * q1 + a22 * q2 + b20 * c0 + b21 * c1 + b22 * c2
        T[3, j] = D0 * c0
        T[4, j] = D1 * c1
        T[5, j] = D2 * c2
    for i in range(6):  # P = T Phi^T, the upper triangle, mirrored
        t0, t1, t2, u0, u1, u2 = T[i, 0], T[i, 1], T[i, 2], T[i, 3], T[i, 4], T[i, 5]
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
    q00, q01, q02, q11, q12, q22 = _sandwich(G, coef[9] * dt, coef[10] * dt, coef[11] * dt)
    P[0, 0] += q00
    P[1, 1] += q11
    P[2, 2] += q22
    P[0, 1] += q01
    P[1, 0] += q01
    P[0, 2] += q02
    P[2, 0] += q02
    P[1, 2] += q12
    P[2, 1] += q12
    P[3, 3] += coef[3] * (1.0 - D0 * D0)
    P[4, 4] += coef[4] * (1.0 - D1 * D1)
    P[5, 5] += coef[5] * (1.0 - D2 * D2)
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


@njit(**_JIT)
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


@njit(**_JIT, inline="always")
def _update(x, P, coef, K, z, Jv, tilt_only, diag):
    """The quaternion measurement update, H = [I3 0], R = Jv diag(r^2) Jv^T; tilt only: the
    innovation mapped to roll and pitch by the first two rows of Jv^-1. z (4-tuple) and Jv (9-tuple)
    in the chart and the estimate's hemisphere. Writes NIS, its degrees of freedom, the
    innovation and log det S into diag; returns False if rejected (S not positive definite)."""
    nu0, nu1, nu2 = z[1] - x[0], z[2] - x[1], z[3] - x[2]
    j00, j01, j02, j10, j11, j12, j20, j21, j22 = Jv
    rr, rp, rh = coef[6], coef[7], coef[8]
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
    # U = H P[0:3, :] (3 x 6), kept in K's rows 0-2 (rows 3-5 get the transposed gain)
    if tilt_only:
        for j in range(6):
            K[0, j] = h00 * P[0, j] + h01 * P[1, j] + h02 * P[2, j]
            K[1, j] = h10 * P[0, j] + h11 * P[1, j] + h12 * P[2, j]
            K[2, j] = 0.0
    else:
        for j in range(6):
            K[0, j], K[1, j], K[2, j] = P[0, j], P[1, j], P[2, j]
    s00 = K[0, 0] * h00 + K[0, 1] * h01 + K[0, 2] * h02 + r00
    s01 = K[0, 0] * h10 + K[0, 1] * h11 + K[0, 2] * h12 + r01
    s02 = K[0, 0] * h20 + K[0, 1] * h21 + K[0, 2] * h22 + r02
    s11 = K[1, 0] * h10 + K[1, 1] * h11 + K[1, 2] * h12 + r11
    s12 = K[1, 0] * h20 + K[1, 1] * h21 + K[1, 2] * h22 + r12
    s22 = K[2, 0] * h20 + K[2, 1] * h21 + K[2, 2] * h22 + r22
    Si, det_s = _inv3(s00, s01, s02, s01, s11, s12, s02, s12, s22)
    if not det_s > 0.0:
        return False
    i00, i01, i02, i10, i11, i12, i20, i21, i22 = Si
    for j in range(6):  # gain K^T = S^-1 U in rows 3-5
        u0, u1, u2 = K[0, j], K[1, j], K[2, j]
        K[3, j] = i00 * u0 + i01 * u1 + i02 * u2
        K[4, j] = i10 * u0 + i11 * u1 + i12 * u2
        K[5, j] = i20 * u0 + i21 * u1 + i22 * u2
    for i in range(6):
        x[i] += K[3, i] * y0 + K[4, i] * y1 + K[5, i] * y2
    for i in range(6):  # P -= K U, symmetric
        k0, k1, k2 = K[3, i], K[4, i], K[5, i]
        for j in range(i, 6):
            v = P[i, j] - (k0 * K[0, j] + k1 * K[1, j] + k2 * K[2, j])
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


@njit(**_JIT)
def chart_jacobian(D, p):
    """d (D (x) p)_v / d p_v for unit p (4-tuple, p0 = sqrt(1 - |p_v|^2) > 0): L(D)_vv -
    L(D)_v0 p_v^T / p0, with L(D) the matrix of left multiplication by D (rows, 9-tuple)."""
    h = 1.0 / p[0]
    return (D[0] - D[1] * p[1] * h, -D[3] - D[1] * p[2] * h, D[2] - D[1] * p[3] * h,
            D[3] - D[2] * p[1] * h, D[0] - D[2] * p[2] * h, -D[1] - D[2] * p[3] * h,
            -D[2] - D[3] * p[1] * h, D[1] - D[3] * p[2] * h, D[0] - D[3] * p[3] * h)


@njit(**_JIT, inline="always")
def _rechart(x, P, T, D):
    """Re-express p as D (x) p (the chart moves by D^-1), the covariance by ``chart_jacobian``."""
    p = (max(_p0(x[0], x[1], x[2]), 1e-9), x[0], x[1], x[2])
    n = q_mul(D, p)
    J = chart_jacobian(D, p)
    sign = 1.0 if n[0] >= 0.0 else -1.0  # -n is the same rotation, its Jacobian -J
    x[0], x[1], x[2] = sign * n[1], sign * n[2], sign * n[3]
    for i in range(3):  # T rows 0-2: sign J P[0:3, :] (3 x 6)
        j0, j1, j2 = sign * J[3 * i], sign * J[3 * i + 1], sign * J[3 * i + 2]
        for j in range(6):
            T[i, j] = j0 * P[0, j] + j1 * P[1, j] + j2 * P[2, j]
    for i in range(3):
        for j in range(3):
            P[i, j] = sign * (T[i, 0] * J[3 * j] + T[i, 1] * J[3 * j + 1] + T[i, 2] * J[3 * j + 2])
        for j in range(3, 6):
            P[i, j] = T[i, j]
            P[j, i] = T[i, j]


@njit(**_JIT, inline="always")
def _keep_chart(x, P, chart, aux, counts, T):
    """Move the chart before p0 gets small; return to the identity chart when it can. Returns
    RECHARTED (counted) if it moved, else 0."""
    p0 = _p0(x[0], x[1], x[2])
    if p0 < 0.5:  # rotation angle in the chart beyond 120 degrees: centre the chart on p
        q = _state_attitude(x, chart, aux)
        _rechart(x, P, T, (p0, -x[0], -x[1], -x[2]))
        chart[0], chart[1], chart[2], chart[3] = q[0], q[1], q[2], q[3]
        x[0] = x[1] = x[2] = 0.0
        aux[4] = 0.0
        counts[9] += 1
        return RECHARTED
    if aux[4] == 0.0:
        q = _state_attitude(x, chart, aux)
        if q[0] > 0.7071067811865476:  # within 90 degrees of the identity: back to the thesis's form
            _rechart(x, P, T, (chart[0], chart[1], chart[2], chart[3]))
            chart[0], chart[1], chart[2], chart[3] = 1.0, 0.0, 0.0, 0.0
            x[0], x[1], x[2] = q[1], q[2], q[3]
            aux[4] = 1.0
            counts[9] += 1
            return RECHARTED
    return 0


@njit(**_STEP, inline="always")
def _start(x, P, chart, aux, counts, coef, t, gyro, flags, angles):
    """Initialise from the first sample with a usable tilt; before it, samples are skipped."""
    if not flags & TILT:
        counts[10] += 1
        return SKIPPED
    _initialise(x, P, chart, aux, coef, angles[0], angles[1], angles[2] if flags & HEADING else 0.0)
    aux[0] = t
    aux[5], aux[6], aux[7] = gyro[0], gyro[1], gyro[2]
    return INITIALISED


@njit(**_STEP, inline="always")
def _time_step(aux, counts, coef, t):
    """(dt, dt for the mean, status): SKIPPED for a step <= 0, BRIDGED for a gap longer than gap_s
    (the mean then moves by the last normal step only)."""
    dt = t - aux[0]
    if not dt > 0.0:
        counts[5] += 1
        return 0.0, 0.0, SKIPPED
    aux[0] = t
    if dt > coef[19]:
        counts[6] += 1
        aux[3] += dt
        return dt, aux[2], PREDICTED | BRIDGED
    aux[2] = dt
    return dt, dt, PREDICTED


@njit(**_STEP, inline="always")
def _body_rate(x, chart, aux, coef, gyro):
    """The trapezoidal gyro rate over the step, less the Earth rate seen in the body frame."""
    w0, w1, w2 = 0.5 * (gyro[0] + aux[5]), 0.5 * (gyro[1] + aux[6]), 0.5 * (gyro[2] + aux[7])
    aux[5], aux[6], aux[7] = gyro[0], gyro[1], gyro[2]
    if coef[18] > 0.0:
        e = q_rotate(q_conj(_state_attitude(x, chart, aux)), (coef[15], coef[16], coef[17]))
        w0, w1, w2 = w0 - e[0], w1 - e[1], w2 - e[2]
    return w0, w1, w2


@njit(**_STEP, inline="always")
def _measurement(x, chart, aux, counts, flags, angles, z, J):
    """The measurement to use in the chart: (usable, tilt only, z_c, Jv). Without a heading the
    estimate's own heading completes the angles and the update leaves it free; near vertical the
    accelerometer's roll is unusable and there is no update."""
    tilt_only = not flags & HEADING
    if tilt_only:
        if abs(angles[1]) > TILT_ONLY_MAX_PITCH:
            counts[8] += 1
            return False, True, z, (0.0,) * 9
        heading = q_to_euler(_state_attitude(x, chart, aux))[2]
        z = euler_to_q(angles[0], angles[1], heading)
        J = euler_to_q_jacobian(angles[0], angles[1], heading)
    p = (_p0(x[0], x[1], x[2]), x[0], x[1], x[2])
    zc, Jv = _chart_measurement(z, J, (chart[0], chart[1], chart[2], chart[3]), aux[4] > 0.0, p)
    return True, tilt_only, zc, Jv


@njit(**_STEP, inline="always")
def _correct(x, P, chart, aux, counts, coef, K, diag, flags, angles, z, J):
    """The measurement update if the sample has one; returns its status bits (ACCEL_UPDATE with
    MAG_UPDATE, or with TILT_ONLY) or 0."""
    if not flags & TILT:
        counts[7] += 1
        return 0
    usable, tilt_only, zc, Jv = _measurement(x, chart, aux, counts, flags, angles, z, J)
    if not usable:
        return 0
    if not _update(x, P, coef, K, zc, Jv, tilt_only, diag):
        counts[11] += 1
        return 0
    counts[2] += 1
    counts[3] += tilt_only
    return ACCEL_UPDATE | (TILT_ONLY if tilt_only else MAG_UPDATE)


@njit(**_STEP, inline="always")
def _step(x, P, chart, aux, counts, coef, T, K, diag, t, gyro, flags, angles, z, J):
    """One sample through the filter: t (s), gyro (3-tuple, rad/s), the measurement flags, angles
    (3-tuple) and, where HEADING, z (4-tuple) and J (12-tuple) from ``measurement``. Returns the
    status bits; every sample not used in full is counted."""
    counts[0] += 1
    diag[0] = diag[1] = diag[5] = np.nan
    if not (math.isfinite(gyro[0]) and math.isfinite(gyro[1]) and math.isfinite(gyro[2])):
        counts[4] += 1
        return SKIPPED
    if aux[1] == 0.0:
        return _start(x, P, chart, aux, counts, coef, t, gyro, flags, angles)
    dt, dt_mean, status = _time_step(aux, counts, coef, t)
    if status & SKIPPED:
        return status
    w0, w1, w2 = _body_rate(x, chart, aux, coef, gyro)
    _predict(x, P, coef, T, w0, w1, w2, dt, dt_mean)
    counts[1] += 1
    if status & BRIDGED:  # unknown motion in the gap: the attitude is as uncertain as at the start
        for i in range(3):
            P[i, i] += coef[12]
    status |= _correct(x, P, chart, aux, counts, coef, K, diag, flags, angles, z, J)
    # (one step turns p by |w| dt / 2 at most, so p0 stays well away from 0 until this check)
    return status | _keep_chart(x, P, chart, aux, counts, T)


@njit(**_JIT)
def _new_state(coef):
    """x, P, chart, aux, counts, and the scratch T (6 x 6), K (6 x 6) and diag of one filter."""
    aux = np.zeros(_N_AUX)
    aux[2] = min(0.01, coef[19])
    aux[4] = 1.0
    return (np.zeros(6), np.zeros((6, 6)), np.array([1.0, 0.0, 0.0, 0.0]), aux,
            np.zeros(_N_COUNT, np.int64), np.zeros((6, 6)), np.zeros((6, 6)), np.zeros(N_DIAG))


@njit(**_STEP, inline="always")
def _sample(i, t, gyro, flags, angles, z4, jac):
    """Sample i of prepared arrays as the scalars and tuples ``_step`` takes."""
    return (t[i], (gyro[i, 0], gyro[i, 1], gyro[i, 2]), flags[i],
            (angles[i, 0], angles[i, 1], angles[i, 2]), (z4[i, 0], z4[i, 1], z4[i, 2], z4[i, 3]),
            (jac[i, 0], jac[i, 1], jac[i, 2], jac[i, 3], jac[i, 4], jac[i, 5], jac[i, 6], jac[i, 7],
             jac[i, 8], jac[i, 9], jac[i, 10], jac[i, 11]))


# --- batch and kernel ---------------------------------------------------------------------------


@njit(**_STEP)
def _run_loop(x, P, chart, aux, counts, coef, T, K, diag, t, gyro, flags, angles, z4, jac, q_out,
              bias_out, pdiag_out, diag_out, status_out):
    for i in range(t.size):
        ti, g, f, a, z, J = _sample(i, t, gyro, flags, angles, z4, jac)
        status_out[i] = _step(x, P, chart, aux, counts, coef, T, K, diag, ti, g, f, a, z, J)
        for k in range(N_DIAG):
            diag_out[i, k] = diag[k]
        if aux[1] == 0.0:
            for k in range(4):
                q_out[i, k] = np.nan
            for k in range(3):
                bias_out[i, k] = np.nan
            for k in range(6):
                pdiag_out[i, k] = np.nan
            continue
        q = _state_attitude(x, chart, aux)
        for k in range(4):
            q_out[i, k] = q[k]
        for k in range(3):
            bias_out[i, k] = x[3 + k]
        for k in range(6):
            pdiag_out[i, k] = P[k, k]


@njit(**_JIT)
def _run(coef, t, gyro, flags, angles, z4, jac, q_out, bias_out, pdiag_out, diag_out, status_out):
    x, P, chart, aux, counts, T, K, diag = _new_state(coef)
    _run_loop(x, P, chart, aux, counts, coef, T, K, diag, t, gyro, flags, angles, z4, jac, q_out,
              bias_out, pdiag_out, diag_out, status_out)
    return counts, aux[3]


@njit(**_STEP)
def _score(x, P, chart, aux, counts, coef, T, K, diag, t, gyro, flags, angles, z4, jac, q_ref,
           euler_ref, mask, which, sums):
    """One filter over the samples, accumulating into sums (N_SUMS): the squared errors of the
    counted samples and their number, and the innovations' NIS + log det S and the updates."""
    for i in range(t.size):
        ti, g, f, a, z, J = _sample(i, t, gyro, flags, angles, z4, jac)
        _step(x, P, chart, aux, counts, coef, T, K, diag, ti, g, f, a, z, J)
        if which & LIKELIHOOD and diag[0] == diag[0]:  # an update happened (NIS not NaN)
            sums[7] += diag[0] + diag[5]
            sums[8] += 1.0
        if mask[i] and aux[1] != 0.0 and which & BOTH:
            accumulate_errors(sums, _state_attitude(x, chart, aux), i, q_ref, euler_ref, which)


@njit(**_JIT, parallel=True)
def _evaluate(thetas, fixed, t, gyro, flags, angles, z4, jac, q_ref, euler_ref, mask, which, out):
    """For each parameter set (row of thetas), the sums of ``_score`` into out (K, N_SUMS); the
    errors not asked for (which) are NaN."""
    for k in prange(thetas.shape[0]):
        coef = np.empty(_N_COEF)
        _coefficients(thetas[k], fixed, coef)
        x, P, chart, aux, counts, T, K, diag = _new_state(coef)
        sums = np.zeros(N_SUMS)
        _score(x, P, chart, aux, counts, coef, T, K, diag, t, gyro, flags, angles, z4, jac,
               q_ref, euler_ref, mask, which, sums)
        for e in range(N_SUMS):
            out[k, e] = sums[e]
        if not which & THESIS:
            out[k, 0] = out[k, 1] = out[k, 2] = np.nan
        if not which & BROAD:
            out[k, 3] = out[k, 4] = out[k, 5] = np.nan


# --- the Python API -----------------------------------------------------------------------------


def coefficients(settings: ThesisSettings) -> np.ndarray:
    coef = np.empty(_N_COEF)
    _coefficients(settings.tunable_vector(), settings.fixed_vector(), coef)
    return coef


@njit(**_JIT)
def _step_raw(x, P, chart, aux, counts, coef, T, K, diag, t, gyro, accel, mag, mag_fresh):
    """One raw sample through ``measure`` and ``_step`` (the live path)."""
    f, roll, pitch, heading = measure((accel[0], accel[1], accel[2]),
                                      (mag[0] - coef[24], mag[1] - coef[25], mag[2] - coef[26]),
                                      mag_fresh, coef[14])
    z = euler_to_q(roll, pitch, heading)
    J = euler_to_q_jacobian(roll, pitch, heading)
    return _step(x, P, chart, aux, counts, coef, T, K, diag, t, (gyro[0], gyro[1], gyro[2]), f,
                 (roll, pitch, heading), z, J)


class ThesisEKF(OnlineFilter):
    """The thesis EKF one sample at a time (live use). Same compiled maths as ``run``."""

    name = "thesis"
    COUNTERS = COUNTERS

    def __init__(self, settings: ThesisSettings = ThesisSettings()):
        self.settings = settings
        self._coef = coefficients(settings)
        self._state = _new_state(self._coef)

    def _raw(self, t, gyro, accel, mag, fresh):
        x, P, chart, aux, counts, T, K, diag = self._state
        return _step_raw(x, P, chart, aux, counts, self._coef, T, K, diag, t, gyro, accel, mag, fresh)

    def _initialised(self) -> bool:
        return self._state[3][1] != 0.0

    def _now(self):
        x, P, chart, _, _, _, _, diag = self._state
        return _attitude(x[0], x[1], x[2], (chart[0], chart[1], chart[2], chart[3])), x[3:], P, diag

    def _counts(self):
        return self._state[4]


Online = ThesisEKF  # the filter interface's per-sample entry point (razor-view)


def updates_line(c: dict) -> str:
    """What the filter made of the measurements, from its counters (razor-ahrs prints it)."""
    return (f"{c['updated']:,} ({c['tilt_only_updates']:,} tilt only), {c['update_rejected']:,} rejected, "
            f"{c['chart_changes']:,} chart changes")


def prepare_for(rec: Recording, settings: ThesisSettings) -> Measurements:
    """The recording's measurements with the settings' declination and hard iron."""
    return prepare(rec, settings.declination_rad or 0.0, settings.mag_hard_iron_gauss)


def _check_prepared(m: Measurements, settings: ThesisSettings) -> None:
    if not (math.isclose(m.declination_rad, settings.declination_rad or 0.0, abs_tol=1e-12)
            and np.allclose(m.hard_iron_gauss, settings.mag_hard_iron_gauss, rtol=0, atol=1e-12)):
        raise ValueError("measurements prepared with another declination or hard iron than the "
                         "settings have: use prepare_for(recording, settings)")


_COMPILE_S: dict = {}


def compile_seconds(kind: str = "run") -> float:
    """Load or compile the filter's machine code for ``run``, ``evaluate`` or ``step`` once per
    process; the seconds it took (0 once done). Timings of the filter exclude it."""
    return compile_once(sys.modules[__name__], kind, _COMPILE_S)


def run(rec: Recording | Measurements, settings: ThesisSettings = ThesisSettings()) -> Estimate:
    """The filter over a whole recording (or its prepared measurements), diagnostics per sample."""
    m = rec if isinstance(rec, Measurements) else prepare_for(rec, settings)
    _check_prepared(m, settings)
    compile_seconds("run")
    coef = coefficients(settings)

    def kernel(*out):
        return _run(coef, m.t_s, m.gyro, m.flags, m.angles, m.z4, m.jac, *out)

    return run_filter(ThesisEKF.name, COUNTERS, m, N_DIAG, kernel)


def kernel_sums(m: Measurements, thetas, settings: ThesisSettings = ThesisSettings(), mask=None,
                which: int = BOTH) -> np.ndarray:
    """The filter with each row of thetas (K, 9: the tunables in SI, TUNABLE order; the other
    settings from ``settings``) over m, in parallel over the cores: (K, N_SUMS) sums of squared
    errors against m.truth_q (the thesis's three if which & THESIS, BROAD's three if which & BROAD,
    else NaN), the samples counted (truth finite and ``mask`` true), and with which & LIKELIHOOD
    the sum of NIS + log det S over the updates and their number (needs no truth)."""
    thetas = kernel_thetas(thetas, TUNABLE, m, which)
    _check_prepared(m, settings)
    compile_seconds("evaluate")
    q_ref, euler_ref, counted = reference(m, mask)
    out = np.empty((thetas.shape[0], N_SUMS))
    _evaluate(thetas, settings.fixed_vector(), m.t_s, m.gyro, m.flags, m.angles, m.z4, m.jac,
              q_ref, euler_ref, counted, int(which), out)
    return out


def evaluate(m: Measurements, thetas, settings: ThesisSettings = ThesisSettings(), mask=None,
             which: int = BOTH) -> list[AttitudeErrors]:
    """``kernel_sums`` as one AttitudeErrors per parameter set."""
    return errors_from_sums(kernel_sums(m, thetas, settings, mask, which), m, mask)


# the interface every filter module in host.ahrs.FILTERS offers (with read_settings, prepare_for,
# run, kernel_sums, evaluate, compile_seconds above)
Settings = ThesisSettings
