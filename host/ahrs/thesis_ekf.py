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
from host.ahrs.filter import N_DIAG, N_SUMS, Filter
from host.ahrs.kernels import JIT, STEP, compile_for
from host.ahrs.layout import Coef, Coefficients, Slots, counters
from host.ahrs.measurement import HEADING, TILT, Measurements, measure
from host.ahrs import quaternion
from host.ahrs.quaternion import ROTVEC_SERIES_MAX, euler_to_q, euler_to_q_jacobian, q_from_rotvec, q_to_euler
from host.ahrs.settings import ThesisSettings
from host.ahrs.vecmath import exp, select

# The quaternion operations of the lanes' loops, inlined there so that the loops vectorise (the
# same functions as host.ahrs.quaternion's, compiled into their callers).
q_conj, q_mul, q_normalise, q_rotate, rotvec_series = (
    njit(**dict(STEP, cache=False), inline="always")(getattr(quaternion, f).py_func)
    for f in ("q_conj", "q_mul", "q_normalise", "q_rotate", "rotvec_series"))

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
    decay[3]        exp(-dt / tau) per axis for the last step
""")
AUX = AUX_SLOTS.at

# The state of L filters (lanes) side by side: one flat float64 array, lane-innermost (slot k of
# lane l at k * L + l, L = len(lanes), so a loop over the lanes vectorises, L a compile-time
# constant), and the counters the same way. Each lane holds its own coefficients (K), so that a
# lane's loads and stores all fall in one array. One filter is the same with L = 1.
LANE_SLOTS = Slots("ThesisLaneSlots", f"""
    x[6]            the state: p (the attitude's vector part in the chart) and the gyro bias (rad/s)
    P[36]           its covariance, row by row
    chart[4]        the chart C: the attitude is C (x) p
    aux[{AUX_SLOTS.size}]    AUX
    coef[{COEFFICIENTS.size}]   the lane's coefficients (K)
    diag[{N_DIAG}]  the step's diagnostics
    phi[18]         scratch: the transition's attitude blocks A and B, row by row
    noise[6]        scratch: the attitude's process noise, its upper triangle
    phi_p[36]       scratch: Phi P in the propagation
    nu[3]           scratch: an update's innovation
    jp[18]          scratch: J P in a chart's change
    h[6]            scratch: a tilt-only update's H (its first two rows)
    r[6]            scratch: an update's R, its upper triangle
    y[3]            scratch: its innovation in the measurement's units
    s_inv[9]        scratch: S^-1
    hp[18]          scratch: H P in an update
    gain[18]        scratch: the transposed gain
    p_old[4]        scratch: p before the mean's rotation
    rotvec[3]       scratch: the mean's rotation vector
    rot[4]          scratch: its rotation
    z[4]            scratch: a tilt-only update's quaternion
    jac[12]         scratch: and its angle Jacobian
    flag            scratch: the lane's rare path (a large rotation, a chart to move)
    ok              scratch: 1 where the lane's update is taken
    sums[{N_SUMS}]     the population kernel's sums (``host.ahrs.kernels.score_lanes``)
""")


def _absolute(slots: Slots) -> tuple:
    """Every slot's offset in the lane array, those of AUX and K too, by name."""
    at = dict(zip(slots.names, slots.at))
    for inner, base in ((AUX_SLOTS, slots.at.aux), (COEFFICIENTS, slots.at.coef)):
        at.update((n, base + o) for n, o in zip(inner.names, inner.at))
    return namedtuple("ThesisLaneAt", at)(**at)


V = _absolute(LANE_SLOTS)
LANE_SUMS = V.sums
N_SLOTS = LANE_SLOTS.size
LANES = 8  # the population kernel's lanes: one AVX-512 register of doubles
LANE_TUPLE = (0,) * LANES  # its state's ``lanes``: L in the type, a constant in the compiled step

# One filter's state (the shared loops read P, aux and diag: views of v), and L lanes' (the
# population kernel's; likelihood: take log det S, which only the likelihood asks for).
ThesisState = namedtuple("ThesisState", "v counts lanes likelihood P aux diag")
ThesisLanes = namedtuple("ThesisLanes", "v counts lanes likelihood")


# --- the pieces of one step ---------------------------------------------------------------------
# Small helpers take and return tuples; those that update a lane (v, l, L) are inlined into
# ``_step``, whose loops over the lanes they are the bodies of.


@njit(**STEP, inline="always")
def _count(counts, c, L):
    for l in range(L):
        counts[c * L + l] += 1


@njit(**STEP, inline="always")
def _p0(p1, p2, p3):
    return math.sqrt(max(0.0, 1.0 - p1 * p1 - p2 * p2 - p3 * p3))


@njit(**STEP, inline="always")
def _select4(c, a, b):
    """a (a 4-tuple) where c, else b."""
    return select(c, a[0], b[0]), select(c, a[1], b[1]), select(c, a[2], b[2]), select(c, a[3], b[3])


@njit(**STEP, inline="always")
def _chart_attitude(p1, p2, p3, chart):
    """The attitude q = C (x) p, body -> NED, w >= 0 (chart a 4-tuple)."""
    return q_normalise(q_mul(chart, (_p0(p1, p2, p3), p1, p2, p3)))


@njit(**STEP, inline="always")
def _chart(v, l, L):
    return v[V.chart * L + l], v[(V.chart + 1) * L + l], v[(V.chart + 2) * L + l], v[(V.chart + 3) * L + l]


@njit(**STEP, inline="always")
def _set_chart(v, l, L, q):
    for i in range(4):
        v[(V.chart + i) * L + l] = q[i]


@njit(**STEP, inline="always")
def _p(v, l, L):
    return v[V.x * L + l], v[(V.x + 1) * L + l], v[(V.x + 2) * L + l]


@njit(**STEP, inline="always")
def _state_attitude(v, l, L):
    p1, p2, p3 = _p(v, l, L)
    identity = v[V.chart_identity * L + l] > 0.0  # the identity chart: p itself
    return _select4(identity, (_p0(p1, p2, p3), p1, p2, p3), _chart_attitude(p1, p2, p3, _chart(v, l, L)))


@njit(**STEP, inline="always")
def _inv3(s00, s01, s02, s10, s11, s12, s20, s21, s22):
    """The inverse of a 3x3 matrix by cofactors, row by row (9-tuple), and its determinant (0 when
    the matrix is not invertible)."""
    c00 = s11 * s22 - s12 * s21
    c01 = s12 * s20 - s10 * s22
    c02 = s10 * s21 - s11 * s20
    det = s00 * c00 + s01 * c01 + s02 * c02
    ok = math.isfinite(det) & (abs(det) > 1e-300)
    d = 1.0 / det
    return ((select(ok, c00 * d, 0.0), select(ok, (s02 * s21 - s01 * s22) * d, 0.0),
             select(ok, (s01 * s12 - s02 * s11) * d, 0.0), select(ok, c01 * d, 0.0),
             select(ok, (s00 * s22 - s02 * s20) * d, 0.0), select(ok, (s02 * s10 - s00 * s12) * d, 0.0),
             select(ok, c02 * d, 0.0), select(ok, (s01 * s20 - s00 * s21) * d, 0.0),
             select(ok, (s00 * s11 - s01 * s10) * d, 0.0)), select(ok, det, 0.0))


@njit(**STEP, inline="always")
def _initialise(v, l, L, roll, pitch, heading):
    """Attitude from the first measured angles (heading 0 when there is none), bias 0."""
    q = q_normalise(euler_to_q(roll, pitch, heading))
    for i in range(36):
        v[(V.P + i) * L + l] = 0.0
    for i in range(3):
        v[(V.P + 7 * i) * L + l] = v[(V.coef + K.p0_attitude_var) * L + l]
        v[(V.P + 7 * (3 + i)) * L + l] = v[(V.coef + K.p0_bias_var) * L + l]
        v[(V.x + 3 + i) * L + l] = 0.0
    if q[0] >= 0.5:
        _set_chart(v, l, L, (1.0, 0.0, 0.0, 0.0))
        for i in range(3):
            v[(V.x + i) * L + l] = q[1 + i]
        v[V.chart_identity * L + l] = 1.0
    else:
        _set_chart(v, l, L, q)
        for i in range(3):
            v[(V.x + i) * L + l] = 0.0
        v[V.chart_identity * L + l] = 0.0
    v[V.initialised * L + l] = 1.0


@njit(**STEP, inline="always")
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


@njit(**STEP, inline="always")
def _jacobians(p0, p1, p2, p3, w0, w1, w2):
    """The continuous-time Jacobians of ``attitude_rate`` (rows, 9-tuples), p0 = sqrt(1 - |p_v|^2):
    F_qq = d p_v' / d p_v = 1/2 (-w p_v^T / p0 - [w x]); G = 1/2 (p0 I + [p_v x]) = -d p_v' / d b."""
    h = 0.5 / p0
    F = (-h * w0 * p1, -h * w0 * p2 + 0.5 * w2, -h * w0 * p3 - 0.5 * w1,
         -h * w1 * p1 - 0.5 * w2, -h * w1 * p2, -h * w1 * p3 + 0.5 * w0,
         -h * w2 * p1 + 0.5 * w1, -h * w2 * p2 - 0.5 * w0, -h * w2 * p3)
    G = (0.5 * p0, -0.5 * p3, 0.5 * p2, 0.5 * p3, 0.5 * p0, -0.5 * p1, -0.5 * p2, 0.5 * p1, 0.5 * p0)
    return F, G


@njit(**STEP, inline="always")
def _decay(v, l, L, dt):
    """exp(-dt / tau) per axis (``host.ahrs.vecmath.exp``: the sample period varies by the time
    stamps' microseconds, so it is taken every step)."""
    for i in range(3):
        v[(V.decay + i) * L + l] = exp(-dt * v[(V.coef + K.inv_tau + i) * L + l])


@njit(**STEP, inline="always")
def _transition(v, l, L, w0, w1, w2, dt, dt_mean):
    """The transition over dt with the body rate w (gyro minus Earth rate; the bias is taken off
    here): Phi = [[A, B], [0, D]] (A = I + F_qq dt, B = F_qb dt = -G dt, D = exp(-dt / tau) from
    ``_decay``, already taken) into phi, the attitude's process noise G diag(n_g^2) G^T dt into noise; and the
    mean's rotation over dt_mean (smaller across a bridged gap) by its series into rot. Returns 1.0
    where that rotation is too large for the series (its vector in rotvec), else 0.0."""
    p1, p2, p3 = _p(v, l, L)
    p0 = max(_p0(p1, p2, p3), 1e-9)
    w0, w1, w2 = w0 - v[(V.x + 3) * L + l], w1 - v[(V.x + 4) * L + l], w2 - v[(V.x + 5) * L + l]
    F, G = _jacobians(p0, p1, p2, p3, w0, w1, w2)
    for i in range(9):
        v[(V.phi + i) * L + l] = dt * F[i] + (1.0 if i % 4 == 0 else 0.0)
        v[(V.phi + 9 + i) * L + l] = -dt * G[i]
    noise = _sandwich(G, v[(V.coef + K.gyro_white_var) * L + l] * dt, v[(V.coef + K.gyro_white_var + 1) * L + l] * dt,
                      v[(V.coef + K.gyro_white_var + 2) * L + l] * dt)
    for i in range(6):
        v[(V.noise + i) * L + l] = noise[i]
    r0, r1, r2 = w0 * dt_mean, w1 * dt_mean, w2 * dt_mean
    v[V.p_old * L + l], v[(V.p_old + 1) * L + l], v[(V.p_old + 2) * L + l], v[(V.p_old + 3) * L + l] = p0, p1, p2, p3
    v[V.rotvec * L + l], v[(V.rotvec + 1) * L + l], v[(V.rotvec + 2) * L + l] = r0, r1, r2
    e = rotvec_series(r0, r1, r2)
    for i in range(4):
        v[(V.rot + i) * L + l] = e[i]
    return select(r0 * r0 + r1 * r1 + r2 * r2 < ROTVEC_SERIES_MAX, 0.0, 1.0)


@njit(**STEP, inline="always")
def _phi(v, l, L):
    """A and B (rows, 9-tuples) and D (3-tuple) of ``_transition``."""
    return ((v[V.phi * L + l], v[(V.phi + 1) * L + l], v[(V.phi + 2) * L + l], v[(V.phi + 3) * L + l],
             v[(V.phi + 4) * L + l], v[(V.phi + 5) * L + l], v[(V.phi + 6) * L + l], v[(V.phi + 7) * L + l],
             v[(V.phi + 8) * L + l]),
            (v[(V.phi + 9) * L + l], v[(V.phi + 10) * L + l], v[(V.phi + 11) * L + l], v[(V.phi + 12) * L + l],
             v[(V.phi + 13) * L + l], v[(V.phi + 14) * L + l], v[(V.phi + 15) * L + l], v[(V.phi + 16) * L + l],
             v[(V.phi + 17) * L + l]),
            (v[V.decay * L + l], v[(V.decay + 1) * L + l], v[(V.decay + 2) * L + l]))


@njit(**STEP, inline="always")
def _phi_p_column(v, j, l, L):
    """Column j of Phi P."""
    (a00, a01, a02, a10, a11, a12, a20, a21, a22), (b00, b01, b02, b10, b11, b12, b20, b21, b22), D = _phi(v, l, L)
    q0, q1, q2 = v[(V.P + j) * L + l], v[(V.P + 6 + j) * L + l], v[(V.P + 12 + j) * L + l]
    c0, c1, c2 = v[(V.P + 18 + j) * L + l], v[(V.P + 24 + j) * L + l], v[(V.P + 30 + j) * L + l]
    v[(V.phi_p + j) * L + l] = a00 * q0 + a01 * q1 + a02 * q2 + b00 * c0 + b01 * c1 + b02 * c2
    v[(V.phi_p + 6 + j) * L + l] = a10 * q0 + a11 * q1 + a12 * q2 + b10 * c0 + b11 * c1 + b12 * c2
    v[(V.phi_p + 12 + j) * L + l] = a20 * q0 + a21 * q1 + a22 * q2 + b20 * c0 + b21 * c1 + b22 * c2
    v[(V.phi_p + 18 + j) * L + l] = D[0] * c0
    v[(V.phi_p + 24 + j) * L + l] = D[1] * c1
    v[(V.phi_p + 30 + j) * L + l] = D[2] * c2


@njit(**STEP, inline="always")
def _p_row(v, i, l, L):
    """Row i of P = (Phi P) Phi^T, its upper triangle."""
    (a00, a01, a02, a10, a11, a12, a20, a21, a22), (b00, b01, b02, b10, b11, b12, b20, b21, b22), D = _phi(v, l, L)
    t0, t1, t2 = v[(V.phi_p + 6 * i) * L + l], v[(V.phi_p + 6 * i + 1) * L + l], v[(V.phi_p + 6 * i + 2) * L + l]
    u0, u1, u2 = v[(V.phi_p + 6 * i + 3) * L + l], v[(V.phi_p + 6 * i + 4) * L + l], v[(V.phi_p + 6 * i + 5) * L + l]
    if i == 0:
        v[V.P * L + l] = a00 * t0 + a01 * t1 + a02 * t2 + b00 * u0 + b01 * u1 + b02 * u2
    if i <= 1:
        v[(V.P + 6 * i + 1) * L + l] = a10 * t0 + a11 * t1 + a12 * t2 + b10 * u0 + b11 * u1 + b12 * u2
    if i <= 2:
        v[(V.P + 6 * i + 2) * L + l] = a20 * t0 + a21 * t1 + a22 * t2 + b20 * u0 + b21 * u1 + b22 * u2
    if i <= 3:
        v[(V.P + 6 * i + 3) * L + l] = D[0] * u0
    if i <= 4:
        v[(V.P + 6 * i + 4) * L + l] = D[1] * u1
    v[(V.P + 6 * i + 5) * L + l] = D[2] * u2


@njit(**STEP, inline="always")
def _add_noise(v, l, L):
    """Q: the attitude's (``_transition``), the exact Gauss-Markov increment for the bias."""
    for at, i in ((0, 0), (1, 1), (2, 2), (3, 7), (4, 8), (5, 14)):  # noise 00 01 02 11 12 22: P's 0 1 2 7 8 14
        v[(V.P + i) * L + l] += v[(V.noise + at) * L + l]
    for at, i in ((1, 6), (2, 12), (4, 13)):  # and mirrored
        v[(V.P + i) * L + l] += v[(V.noise + at) * L + l]
    for i in range(3):
        D = v[(V.decay + i) * L + l]
        v[(V.P + 7 * (3 + i)) * L + l] += v[(V.coef + K.gm_var + i) * L + l] * (1.0 - D * D)


@njit(**STEP, inline="always")
def _move_mean(v, l, L):
    """The mean: the exact rotation (a product of unit quaternions: the vector part is all the
    state keeps, p0 follows from it), then the bias decay."""
    pq = q_mul((v[V.p_old * L + l], v[(V.p_old + 1) * L + l], v[(V.p_old + 2) * L + l], v[(V.p_old + 3) * L + l]),
               (v[V.rot * L + l], v[(V.rot + 1) * L + l], v[(V.rot + 2) * L + l], v[(V.rot + 3) * L + l]))
    sign = select(pq[0] >= 0.0, 1.0, -1.0)  # -pq is the same rotation: the cross-covariance changes sign
    for i in range(3):
        v[(V.x + i) * L + l] = sign * pq[1 + i]
        for j in range(3):
            v[(V.P + 6 * i + 3 + j) * L + l] *= sign
            v[(V.P + 6 * (3 + j) + i) * L + l] *= sign
        v[(V.x + 3 + i) * L + l] *= v[(V.decay + i) * L + l]


@njit(**STEP, inline="always")
def _chart_measurement(z, J, chart, identity, p):
    """The measured quaternion z and its angle Jacobian J (12-tuple) in the chart (z_c = C* z), in
    the hemisphere of p (4-tuple); returns z_c and the vector-part Jacobian Jv (9-tuple, rows)."""
    cc = q_conj(chart)
    z = _select4(identity, z, q_mul(cc, z))
    c0 = _select4(identity, (J[0], J[1], J[2], J[3]), q_mul(cc, (J[0], J[1], J[2], J[3])))
    c1 = _select4(identity, (J[4], J[5], J[6], J[7]), q_mul(cc, (J[4], J[5], J[6], J[7])))
    c2 = _select4(identity, (J[8], J[9], J[10], J[11]), q_mul(cc, (J[8], J[9], J[10], J[11])))
    s = select(z[0] * p[0] + z[1] * p[1] + z[2] * p[2] + z[3] * p[3] >= 0.0, 1.0, -1.0)
    return ((s * z[0], s * z[1], s * z[2], s * z[3]),
            (s * c0[1], s * c1[1], s * c2[1], s * c0[2], s * c1[2], s * c2[2],
             s * c0[3], s * c1[3], s * c2[3]))


@njit(**STEP, inline="always")
def _innovation(v, l, L, z, Jv, tilt_only):
    """An update's first part: the innovation nu (into nu), y = H nu
    (H = [I3 0], or tilt only: the innovation mapped to roll and pitch by the first two rows of
    Jv^-1, into h), R = Jv diag(r^2) Jv^T (tilt only: diag(r_roll^2, r_pitch^2, 1)). z (4-tuple) and
    Jv (9-tuple) in the chart and the estimate's hemisphere. ok: 0 if Jv is singular."""
    x0, x1, x2 = _p(v, l, L)
    nu0, nu1, nu2 = z[1] - x0, z[2] - x1, z[3] - x2
    rr, rp, rh = v[(V.coef + K.r_roll_var) * L + l], v[(V.coef + K.r_pitch_var) * L + l], v[(V.coef + K.r_heading_var) * L + l]
    v[V.ok * L + l] = 1.0
    if tilt_only:  # (the third row of H zero)
        H, det_j = _inv3(Jv[0], Jv[1], Jv[2], Jv[3], Jv[4], Jv[5], Jv[6], Jv[7], Jv[8])
        v[V.ok * L + l] = select(det_j == 0.0, 0.0, 1.0)
        for i in range(6):
            v[(V.h + i) * L + l] = H[i]
        y = (H[0] * nu0 + H[1] * nu1 + H[2] * nu2, H[3] * nu0 + H[4] * nu1 + H[5] * nu2, 0.0)
        r = (rr, 0.0, 0.0, rp, 0.0, 1.0)
    else:
        y = (nu0, nu1, nu2)
        r = _sandwich(Jv, rr, rp, rh)
    for i in range(3):
        v[(V.y + i) * L + l] = y[i]
    for i in range(6):
        v[(V.r + i) * L + l] = r[i]
    v[V.nu * L + l], v[(V.nu + 1) * L + l], v[(V.nu + 2) * L + l] = nu0, nu1, nu2


@njit(**STEP, inline="always")
def _hp_column(v, j, l, L, tilt_only):
    """Column j of H P[0:3, :]."""
    p0j, p1j, p2j = v[(V.P + j) * L + l], v[(V.P + 6 + j) * L + l], v[(V.P + 12 + j) * L + l]
    if tilt_only:
        h00, h01, h02, h10, h11, h12 = (v[V.h * L + l], v[(V.h + 1) * L + l], v[(V.h + 2) * L + l],
                                        v[(V.h + 3) * L + l], v[(V.h + 4) * L + l], v[(V.h + 5) * L + l])
        v[(V.hp + j) * L + l] = h00 * p0j + h01 * p1j + h02 * p2j
        v[(V.hp + 6 + j) * L + l] = h10 * p0j + h11 * p1j + h12 * p2j
        v[(V.hp + 12 + j) * L + l] = 0.0
    else:
        v[(V.hp + j) * L + l], v[(V.hp + 6 + j) * L + l], v[(V.hp + 12 + j) * L + l] = p0j, p1j, p2j


@njit(**STEP, inline="always")
def _s_inverse(v, l, L, tilt_only):
    """S = H P H^T + R and its inverse (into s_inv); the update is taken (ok) where S is positive
    definite. Writes NIS, its degrees of freedom, the innovation and det S (``_correct`` takes its
    log) into diag where it is taken (selects, not branches: the loop over the lanes vectorises)."""
    if tilt_only:
        h00, h01, h02, h10, h11, h12 = (v[V.h * L + l], v[(V.h + 1) * L + l], v[(V.h + 2) * L + l],
                                        v[(V.h + 3) * L + l], v[(V.h + 4) * L + l], v[(V.h + 5) * L + l])
        h20 = h21 = h22 = 0.0
    else:
        h00, h01, h02, h10, h11, h12, h20, h21, h22 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
    hp00, hp01, hp02 = v[V.hp * L + l], v[(V.hp + 1) * L + l], v[(V.hp + 2) * L + l]
    hp10, hp11, hp12 = v[(V.hp + 6) * L + l], v[(V.hp + 7) * L + l], v[(V.hp + 8) * L + l]
    hp20, hp21, hp22 = v[(V.hp + 12) * L + l], v[(V.hp + 13) * L + l], v[(V.hp + 14) * L + l]
    r00, r01, r02, r11, r12, r22 = (v[V.r * L + l], v[(V.r + 1) * L + l], v[(V.r + 2) * L + l],
                                    v[(V.r + 3) * L + l], v[(V.r + 4) * L + l], v[(V.r + 5) * L + l])
    s00 = hp00 * h00 + hp01 * h01 + hp02 * h02 + r00
    s01 = hp00 * h10 + hp01 * h11 + hp02 * h12 + r01
    s02 = hp00 * h20 + hp01 * h21 + hp02 * h22 + r02
    s11 = hp10 * h10 + hp11 * h11 + hp12 * h12 + r11
    s12 = hp10 * h20 + hp11 * h21 + hp12 * h22 + r12
    s22 = hp20 * h20 + hp21 * h21 + hp22 * h22 + r22
    Si, det_s = _inv3(s00, s01, s02, s01, s11, s12, s02, s12, s22)
    for i in range(9):
        v[(V.s_inv + i) * L + l] = Si[i]
    ok = (det_s > 0.0) & (v[V.ok * L + l] != 0.0)
    v[V.ok * L + l] = select(ok, 1.0, 0.0)
    i00, i01, i02, i10, i11, i12, i20, i21, i22 = Si
    y0, y1, y2 = v[V.y * L + l], v[(V.y + 1) * L + l], v[(V.y + 2) * L + l]
    nis = (y0 * (i00 * y0 + i01 * y1 + i02 * y2) + y1 * (i10 * y0 + i11 * y1 + i12 * y2)
           + y2 * (i20 * y0 + i21 * y1 + i22 * y2))
    _keep_if(v, V.diag, l, L, ok, nis)
    _keep_if(v, V.diag + 1, l, L, ok, select(tilt_only, 2.0, 3.0))
    _keep_if(v, V.diag + 2, l, L, ok, v[V.nu * L + l])
    _keep_if(v, V.diag + 3, l, L, ok, v[(V.nu + 1) * L + l])
    _keep_if(v, V.diag + 4, l, L, ok, v[(V.nu + 2) * L + l])
    _keep_if(v, V.diag + 5, l, L, ok, det_s)


@njit(**STEP, inline="always")
def _keep_if(v, at, l, L, ok, value):
    """Slot at of lane l set to value where ok, else left as it is (a select)."""
    v[at * L + l] = select(ok, value, v[at * L + l])


@njit(**STEP, inline="always")
def _gain_column(v, j, l, L):
    """Column j of the transposed gain, S^-1 H P."""
    u0, u1, u2 = v[(V.hp + j) * L + l], v[(V.hp + 6 + j) * L + l], v[(V.hp + 12 + j) * L + l]
    for i in range(3):
        v[(V.gain + 6 * i + j) * L + l] = (v[(V.s_inv + 3 * i) * L + l] * u0 + v[(V.s_inv + 3 * i + 1) * L + l] * u1
                                            + v[(V.s_inv + 3 * i + 2) * L + l] * u2)


@njit(**STEP, inline="always")
def _correct_mean(v, i, l, L, ok):
    """x_i += (K y)_i where ok."""
    x = v[(V.x + i) * L + l]
    _keep_if(v, V.x + i, l, L, ok, x + (v[(V.gain + i) * L + l] * v[V.y * L + l] + v[(V.gain + 6 + i) * L + l]
                                         * v[(V.y + 1) * L + l] + v[(V.gain + 12 + i) * L + l] * v[(V.y + 2) * L + l]))


@njit(**STEP, inline="always")
def _correct_covariance(v, i, l, L, ok):
    """Row i of P, P_ij = P_ji -= (K H P)_ij for j >= i, where ok."""
    for j in range(i, 6):
        d = v[(V.P + 6 * i + j) * L + l] - (v[(V.gain + i) * L + l] * v[(V.hp + j) * L + l] + v[(V.gain + 6 + i) * L + l]
                                             * v[(V.hp + 6 + j) * L + l] + v[(V.gain + 12 + i) * L + l] * v[(V.hp + 12 + j) * L + l])
        _keep_if(v, V.P + 6 * i + j, l, L, ok, d)
        _keep_if(v, V.P + 6 * j + i, l, L, ok, d)


@njit(**STEP, inline="always")
def _keep_rotation(v, l, L, ok):
    """Keep p a rotation (|p| < 1) where ok."""
    x0, x1, x2 = _p(v, l, L)
    n2 = x0 * x0 + x1 * x1 + x2 * x2
    scale = ok & (n2 >= 1.0)
    sc = math.sqrt((1.0 - 1e-12) / n2)
    _keep_if(v, V.x, l, L, scale, x0 * sc)
    _keep_if(v, V.x + 1, l, L, scale, x1 * sc)
    _keep_if(v, V.x + 2, l, L, scale, x2 * sc)


@njit(**STEP)
def _update(v, lanes, z, J, tilt_only):
    """Every lane's measurement update from z (4-tuple) and its angle Jacobian J (12-tuple; tilt
    only: the lane's own, from ``_tilt_measurement``), taken where S is positive definite (ok).
    The body of its loop over the lanes is one lane's update, its loops over slots written out
    (with constant indices), so that the loop over the lanes is the only loop, and vectorises."""
    L = len(lanes)
    for l in range(L):
        zl, Jl = z, J
        if tilt_only:
            zl = (v[V.z * L + l], v[(V.z + 1) * L + l], v[(V.z + 2) * L + l], v[(V.z + 3) * L + l])
            Jl = (v[V.jac * L + l], v[(V.jac + 1) * L + l], v[(V.jac + 2) * L + l], v[(V.jac + 3) * L + l],
                  v[(V.jac + 4) * L + l], v[(V.jac + 5) * L + l], v[(V.jac + 6) * L + l], v[(V.jac + 7) * L + l],
                  v[(V.jac + 8) * L + l], v[(V.jac + 9) * L + l], v[(V.jac + 10) * L + l], v[(V.jac + 11) * L + l])
        x0, x1, x2 = _p(v, l, L)
        zc, Jv = _chart_measurement(zl, Jl, _chart(v, l, L), v[V.chart_identity * L + l] > 0.0, (_p0(x0, x1, x2), x0, x1, x2))
        _innovation(v, l, L, zc, Jv, tilt_only)
        # the columns written out, not looped over: a rolled loop in this body would make the loop
        # over the lanes an outer one, which LLVM does not vectorise (docs/filters.md, the lanes)
        _hp_column(v, 0, l, L, tilt_only)
        _hp_column(v, 1, l, L, tilt_only)
        _hp_column(v, 2, l, L, tilt_only)
        _hp_column(v, 3, l, L, tilt_only)
        _hp_column(v, 4, l, L, tilt_only)
        _hp_column(v, 5, l, L, tilt_only)
        _s_inverse(v, l, L, tilt_only)
        _gain_column(v, 0, l, L)
        _gain_column(v, 1, l, L)
        _gain_column(v, 2, l, L)
        _gain_column(v, 3, l, L)
        _gain_column(v, 4, l, L)
        _gain_column(v, 5, l, L)
        ok = v[V.ok * L + l] != 0.0
        for i in range(6):
            _correct_mean(v, i, l, L, ok)
        _correct_covariance(v, 0, l, L, ok)  # P -= K H P, symmetric
        _correct_covariance(v, 1, l, L, ok)
        _correct_covariance(v, 2, l, L, ok)
        _correct_covariance(v, 3, l, L, ok)
        _correct_covariance(v, 4, l, L, ok)
        _correct_covariance(v, 5, l, L, ok)
        _keep_rotation(v, l, L, ok)


@njit(**JIT)
def chart_jacobian(D, p):
    """d (D (x) p)_v / d p_v for unit p (4-tuple, p0 = sqrt(1 - |p_v|^2) > 0): L(D)_vv -
    L(D)_v0 p_v^T / p0, with L(D) the matrix of left multiplication by D (rows, 9-tuple)."""
    h = 1.0 / p[0]
    return (D[0] - D[1] * p[1] * h, -D[3] - D[1] * p[2] * h, D[2] - D[1] * p[3] * h,
            D[3] - D[2] * p[1] * h, D[0] - D[2] * p[2] * h, -D[1] - D[2] * p[3] * h,
            -D[2] - D[3] * p[1] * h, D[1] - D[3] * p[2] * h, D[0] - D[3] * p[3] * h)


@njit(**STEP, inline="always")
def _rechart(v, l, L, D):
    """Re-express p as D (x) p (the chart moves by D^-1), the covariance by ``chart_jacobian``."""
    x0, x1, x2 = _p(v, l, L)
    p = (max(_p0(x0, x1, x2), 1e-9), x0, x1, x2)
    n = q_mul(D, p)
    J = chart_jacobian(D, p)
    sign = 1.0 if n[0] >= 0.0 else -1.0  # -n is the same rotation, its Jacobian -J
    for i in range(3):
        v[(V.x + i) * L + l] = sign * n[1 + i]
    for i in range(3):  # sign J P[0:3, :] (3 x 6)
        j0, j1, j2 = sign * J[3 * i], sign * J[3 * i + 1], sign * J[3 * i + 2]
        for j in range(6):
            v[(V.jp + 6 * i + j) * L + l] = (j0 * v[(V.P + j) * L + l] + j1 * v[(V.P + 6 + j) * L + l]
                                              + j2 * v[(V.P + 12 + j) * L + l])
    for i in range(3):
        for j in range(3):
            v[(V.P + 6 * i + j) * L + l] = sign * (v[(V.jp + 6 * i) * L + l] * J[3 * j] + v[(V.jp + 6 * i + 1) * L + l]
                                                    * J[3 * j + 1] + v[(V.jp + 6 * i + 2) * L + l] * J[3 * j + 2])
        for j in range(3, 6):
            v[(V.P + 6 * i + j) * L + l] = v[(V.jp + 6 * i + j) * L + l]
            v[(V.P + 6 * j + i) * L + l] = v[(V.jp + 6 * i + j) * L + l]


@njit(**STEP, inline="always")
def _chart_moves(v, l, L):
    """1.0 if the chart is to move: p0 small (the rotation in the chart beyond 120 degrees), or back
    to the identity (within 90 degrees of it), else 0.0."""
    small = _p0(v[V.x * L + l], v[(V.x + 1) * L + l], v[(V.x + 2) * L + l]) < 0.5
    back = (v[V.chart_identity * L + l] == 0.0) & (_state_attitude(v, l, L)[0] > 0.7071067811865476)
    return select(small | back, 1.0, 0.0)


@njit(**STEP)
def _move_chart(v, counts, l, lanes):
    """Move the chart of lane l where ``_chart_moves``: centred on p when p0 is small, else back to
    the identity (the thesis's form); counted. (A rare path: a function of its own, called.)"""
    L = len(lanes)
    q = _state_attitude(v, l, L)
    x0, x1, x2 = _p(v, l, L)
    p0 = _p0(x0, x1, x2)
    away = p0 < 0.5
    _rechart(v, l, L, _select4(away, (p0, -x0, -x1, -x2), _chart(v, l, L)))
    _set_chart(v, l, L, _select4(away, q, (1.0, 0.0, 0.0, 0.0)))
    for i in range(3):
        v[(V.x + i) * L + l] = select(away, 0.0, q[1 + i])
    v[V.chart_identity * L + l] = select(away, 0.0, 1.0)
    counts[C.chart_changes * L + l] += 1


@njit(**STEP)
def _keep_chart(v, counts, lanes):
    """Move the chart before p0 gets small; return to the identity chart when it can. Returns
    RECHARTED if it moved (in a lane), else 0."""
    L = len(lanes)
    moves = 0.0
    for l in range(L):
        f = _chart_moves(v, l, L)
        v[V.flag * L + l] = f
        moves += f
    if moves == 0.0:
        return 0
    for l in range(L):
        if v[V.flag * L + l] != 0.0:
            _move_chart(v, counts, l, lanes)
    return RECHARTED


@njit(**STEP, inline="always")
def _start(v, counts, L, t, gyro, flags, angles):
    """Initialise from the first sample with a usable tilt; before it, samples are skipped."""
    if not flags & TILT:
        _count(counts, C.before_initialisation, L)
        return SKIPPED
    for l in range(L):
        _initialise(v, l, L, angles[0], angles[1], angles[2] if flags & HEADING else 0.0)
        v[V.t_last * L + l] = t
        for i in range(3):
            v[(V.gyro + i) * L + l] = gyro[i]
    return INITIALISED


@njit(**STEP, inline="always")
def _time_step(v, counts, L, t):
    """(dt, dt for the mean, status): SKIPPED for a step <= 0, BRIDGED for a gap longer than gap_s
    (the mean then moves by the last normal step only). The lanes' times and gap_s are the same."""
    dt = t - v[V.t_last * L + 0]
    if not dt > 0.0:
        _count(counts, C.time_not_increasing, L)
        return 0.0, 0.0, SKIPPED
    for l in range(L):
        v[V.t_last * L + l] = t
    if dt > v[(V.coef + K.gap) * L + 0]:
        _count(counts, C.gaps_bridged, L)
        for l in range(L):
            v[V.bridged_s * L + l] += dt
        return dt, v[V.dt_normal * L + 0], PREDICTED | BRIDGED
    for l in range(L):
        v[V.dt_normal * L + l] = dt
    return dt, dt, PREDICTED


@njit(**STEP, inline="always")
def _body_rate(v, l, L, gyro):
    """The trapezoidal gyro rate over the step, less the Earth rate seen in the body frame."""
    w0 = 0.5 * (gyro[0] + v[V.gyro * L + l])
    w1 = 0.5 * (gyro[1] + v[(V.gyro + 1) * L + l])
    w2 = 0.5 * (gyro[2] + v[(V.gyro + 2) * L + l])
    for i in range(3):
        v[(V.gyro + i) * L + l] = gyro[i]
    on = v[(V.coef + K.earth_rate_on) * L + l] > 0.0
    e = q_rotate(q_conj(_state_attitude(v, l, L)),
                 (v[(V.coef + K.earth_rate) * L + l], v[(V.coef + K.earth_rate + 1) * L + l], v[(V.coef + K.earth_rate + 2) * L + l]))
    return select(on, w0 - e[0], w0), select(on, w1 - e[1], w1), select(on, w2 - e[2], w2)


@njit(**STEP)
def _predict(v, counts, lanes, gyro, dt, dt_mean, status):
    """Every lane's prediction over dt: its covariance, P = Phi P Phi^T + Q (``_transition``), then
    its mean (``_move_mean``); after a gap the attitude is as uncertain as at the start. Each loop
    over the lanes has one lane's whole part as its body, so that LLVM vectorises it across them
    (a small body it would unroll into scalar code: numba leaves the SLP vectoriser off), and
    the slots' loops within it written out (a loop LLVM leaves rolled in the body, the loop over
    the lanes around it stays scalar)."""
    L = len(lanes)
    large = 0.0
    for l in range(L):
        _decay(v, l, L, dt)
        w0, w1, w2 = _body_rate(v, l, L, gyro)
        f = _transition(v, l, L, w0, w1, w2, dt, dt_mean)
        _phi_p_column(v, 0, l, L)
        _phi_p_column(v, 1, l, L)
        _phi_p_column(v, 2, l, L)
        _phi_p_column(v, 3, l, L)
        _phi_p_column(v, 4, l, L)
        _phi_p_column(v, 5, l, L)
        for i in range(6):
            _p_row(v, i, l, L)
        for i in range(1, 6):
            for j in range(i):
                v[(V.P + 6 * i + j) * L + l] = v[(V.P + 6 * j + i) * L + l]
        _add_noise(v, l, L)
        v[V.flag * L + l] = f
        large += f
    if large != 0.0:  # beyond the series: the rotation by cos / sin
        for l in range(L):
            if v[V.flag * L + l] != 0.0:
                e = q_from_rotvec(v[V.rotvec * L + l], v[(V.rotvec + 1) * L + l], v[(V.rotvec + 2) * L + l])
                for i in range(4):
                    v[(V.rot + i) * L + l] = e[i]
    bridged = status & BRIDGED != 0  # unknown motion in the gap
    for l in range(L):
        _move_mean(v, l, L)
        if bridged:
            for i in range(3):
                v[(V.P + 7 * i) * L + l] += v[(V.coef + K.p0_attitude_var) * L + l]
    _count(counts, C.predicted, L)


@njit(**STEP)
def _tilt_measurement(v, lanes, roll, pitch):
    """A tilt-only sample's quaternion and its Jacobian in every lane, the lane's own heading
    completing the angles (into z and jac)."""
    L = len(lanes)
    for l in range(L):
        heading = q_to_euler(_state_attitude(v, l, L))[2]
        z = euler_to_q(roll, pitch, heading)
        J = euler_to_q_jacobian(roll, pitch, heading)
        for i in range(4):
            v[(V.z + i) * L + l] = z[i]
        for i in range(12):
            v[(V.jac + i) * L + l] = J[i]


@njit(**STEP)
def _correct(v, counts, lanes, likelihood, flags, angles, z, J):
    """The measurement update in every lane if the sample has one; returns its status bits
    (ACCEL_UPDATE with MAG_UPDATE, or with TILT_ONLY, where a lane took it) or 0. Without a heading
    the estimate's own heading completes the angles and the update leaves it free; near vertical
    the accelerometer's roll is unusable and there is no update."""
    L = len(lanes)
    if not flags & TILT:
        _count(counts, C.no_tilt, L)
        return 0
    tilt_only = not flags & HEADING
    if tilt_only:
        if abs(angles[1]) > TILT_ONLY_MAX_PITCH:
            _count(counts, C.tilt_only_skipped_near_vertical, L)
            return 0
        _tilt_measurement(v, lanes, angles[0], angles[1])
    _update(v, lanes, z, J, tilt_only)
    updated = 0
    for l in range(L):
        ok = v[V.ok * L + l] != 0.0
        counts[C.updated * L + l] += ok
        counts[C.tilt_only_updates * L + l] += ok and tilt_only
        counts[C.update_rejected * L + l] += not ok
        updated += ok
    if updated == 0:
        return 0
    if likelihood:  # log det S: the innovation's negative log-likelihood with the NIS, less constants
        for l in range(L):
            d = v[(V.diag + 5) * L + l]
            if d == d:
                v[(V.diag + 5) * L + l] = math.log(d)
    return ACCEL_UPDATE | (TILT_ONLY if tilt_only else MAG_UPDATE)


@njit(**STEP)
def _step(s, coef, sample, record):
    """One sample through every lane of s (``_sample``: t (s), gyro (3-tuple, rad/s), the measurement
    flags, angles (3-tuple) and, where HEADING, z (4-tuple) and J (12-tuple) from ``measurement``).
    Returns the status bits (of every lane, or'ed); every sample not used in full is counted. Each
    lane's coefficients are in s (coef: the one filter's, as the shared loops pass it; record:
    nothing to keep, no smoother)."""
    t, gyro, flags, angles, z, J = sample
    v, counts, L = s.v, s.counts, len(s.lanes)
    _count(counts, C.samples, L)
    for l in range(L):
        v[V.diag * L + l] = v[(V.diag + 1) * L + l] = v[(V.diag + 5) * L + l] = np.nan
    if not (math.isfinite(gyro[0]) and math.isfinite(gyro[1]) and math.isfinite(gyro[2])):
        _count(counts, C.gyro_not_finite, L)
        return SKIPPED
    if v[V.initialised * L + 0] == 0.0:  # (the lanes see the same samples: they start together)
        return _start(v, counts, L, t, gyro, flags, angles)
    dt, dt_mean, status = _time_step(v, counts, L, t)
    if status & SKIPPED:
        return status
    # (each part a function of its own, not inlined: numba's inlining grows faster than the code)
    _predict(v, counts, s.lanes, gyro, dt, dt_mean, status)
    status |= _correct(v, counts, s.lanes, s.likelihood, flags, angles, z, J)
    # (one step turns p by |w| dt / 2 at most, so p0 stays well away from 0 until this check)
    return status | _keep_chart(v, counts, s.lanes)


# --- what host.ahrs.kernels builds the shared loops from -----------------------------------------

N_AUX, N_COUNTS = AUX_SLOTS.size, COUNTS.size  # (numba reads module constants)


@njit(**JIT)
def _new_lane(v, l, L, coef):
    """Lane l's state before its first sample, with the coefficients coef."""
    for k in range(coef.size):
        v[(V.coef + k) * L + l] = coef[k]
    v[V.dt_normal * L + l] = min(0.01, coef[K.gap])
    v[V.chart_identity * L + l] = 1.0
    v[V.chart * L + l] = 1.0


@njit(**JIT)
def _new_state(coef):
    v = np.zeros(N_SLOTS)
    _new_lane(v, 0, 1, coef)
    return ThesisState(v=v, counts=np.zeros(N_COUNTS, np.int64), lanes=(0,), likelihood=True,
                       P=v[V.P:V.P + 36].reshape((6, 6)), aux=v[V.aux:V.aux + N_AUX], diag=v[V.diag:V.diag + N_DIAG])


@njit(**JIT)
def _new_lanes(coefs, lo, n, likelihood):
    """LANES lanes for the parameter sets lo:lo + n of coefs (n <= LANES; the spare lanes repeat the
    last set)."""
    v = np.zeros(N_SLOTS * LANES)
    for l in range(LANES):
        _new_lane(v, l, LANES, coefs[lo + min(l, n - 1)])
    return ThesisLanes(v=v, counts=np.zeros(N_COUNTS * LANES, np.int64), lanes=LANE_TUPLE, likelihood=likelihood)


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
    return _state_attitude(s.v, 0, 1)


@njit(**STEP, inline="always")
def _bias(s):
    return s.v[V.x + 3], s.v[V.x + 4], s.v[V.x + 5]


@njit(**STEP, inline="always")
def _lane_attitude(s, l):
    return _state_attitude(s.v, l, len(s.lanes))


@njit(**STEP, inline="always")
def _lane_started(s, l):
    return s.v[V.initialised * len(s.lanes) + l] != 0.0


@njit(**STEP, inline="always")
def _lane_diag(s, l):
    L = len(s.lanes)
    return (s.v[V.diag * L + l], s.v[(V.diag + 1) * L + l], s.v[(V.diag + 2) * L + l],
            s.v[(V.diag + 3) * L + l], s.v[(V.diag + 4) * L + l], s.v[(V.diag + 5) * L + l])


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
