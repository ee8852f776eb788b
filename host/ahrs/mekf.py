"""The MEKF: a multiplicative EKF for attitude and gyro bias, robust to linear accelerations and
magnetic disturbances (the thesis's own next step; the default filter). What teaches the bias
comes from outside the estimate: the field's rotation in the body frame against the gyro (the
witness), rest judged in absolute terms, and the sensor's bias bound.

State: the attitude q (body FRD -> NED) and the gyro bias b, with a 6-vector error state [dtheta,
db] (a small rotation in NED, the bias error): no Euler angles, so no attitude is singular. The
mean is propagated on every sample with the rate at the step's middle (the gyro's group delay
compensated); the covariance, and the gravity, heading, witness and rest updates (scalar updates on the 6 x
6 covariance), at most every ``update_period_s``. docs/filters.md gives the equations, the
reasons behind each choice and the figures; ``tests/test_filters.py`` shows that the step, the
batch run and the kernel agree.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit

from host.ahrs.estimate import (ACCEL_UPDATE, BRIDGED, INITIALISED, MAG_REJECTED, MAG_UPDATE, PREDICTED, REST,
                                SKIPPED, WITNESS)
from host.ahrs.filter import N_DIAG, Filter
from host.ahrs.kernels import JIT, STEP, compile_for
from host.ahrs.layout import Coef, Coefficients, Slots, counters
from host.ahrs.measurement import HEADING, TILT, accel_tilt, measure, tilt_compensated_heading
from host.ahrs.quaternion import euler_to_q, q_from_rotvec, q_mul, q_normalise, q_rotate, q_to_euler, wrap_pi
from host.ahrs.settings import MekfSettings

G = 9.80665

COUNTS = counters(
    "MekfCounts", "samples", "predicted", "accel_updates", "accel_skipped_motion", "accel_bias_protected",
    "accel_rejected", "mag_updates", "mag_rejected_norm", "mag_rejected_dip", "mag_innovation_clipped",
    "mag_references_reset", "rest_updates", "gyro_not_finite", "time_not_increasing", "gaps_bridged",
    "before_initialisation", "witness_updates", "witness_refused", "bias_bounded", "heading_reacquired",
    "mag_trusted_less", "rest_refused_turning")
C = COUNTS.at

COEFFICIENTS = Coefficients(
    "MekfCoefficients",
    Coef("gyro_noise", "gyro_noise_rad_s_rt_hz"), Coef("bias_sigma", "bias_sigma_rad_s"),
    Coef("bias_tau", "bias_tau_s"), Coef("accel_sigma", "accel_sigma_rad"), Coef("accel_gate", "accel_gate"),
    Coef("mag_sigma", "mag_sigma_rad"), Coef("mag_norm_gate", "mag_norm_gate"),
    Coef("mag_dip_gate", "mag_dip_gate_rad"), Coef("rest_gyro", "rest_gyro_rad_s"),
    Coef("rest_accel", "rest_accel"), Coef("accel_tau", "accel_tau_s"), Coef("rate_noise", "gyro_rate_noise_rt_s"),
    Coef("p0_attitude", "p0_attitude_rad"), Coef("p0_bias", "p0_bias_rad_s"),
    Coef("declination", "declination_rad", derive=lambda v: v or 0.0), Coef("gap", "gap_s"),
    Coef("rest_time", "rest_time_s"), Coef("mag_recover", "mag_recover_s"),
    Coef("hard_iron", "mag_hard_iron_gauss", 3), Coef("update_period", "update_period_s"),
    Coef("gyro_delay", "gyro_delay_s"), Coef("still_dev", "accel_still_dev"),
    Coef("accel_reject", "accel_reject_rad"), Coef("accel_recover", "accel_recover_s"),
    Coef("bias_bound", "bias_bound_rad_s"), Coef("witness_sigma", "witness_sigma_rad_s"))
K = COEFFICIENTS.at

# The auxiliary state, by name ([3]: a vector of three).
AUX_SLOTS = Slots("MekfAux", """
    t_last             the last sample's time
    initialised        1 once the attitude is initialised
    gyro[3]            the last gyro sample (for the rate at the interval's middle)
    mag_norm           the accepted field's norm (NaN: none yet)
    mag_dip            and its dip
    mag_disturbed_s    seconds the field has been rejected
    gyro_lp[3]         the gyro, low-passed for the rest test
    gyro_dev2          the gyro's squared departure from gyro_lp, low-passed likewise (a vibration's rate)
    rest_s             seconds at rest
    force_ned[3]       the specific force in NED, low-passed with tau_a (the second stage)
    since_update_s     seconds since the last measurement update
    bridged_s          seconds bridged over gaps
    force_lp[3]        the specific force in the body frame, low-passed for the rest test
    rate2_dt           the integral of |w|^2 dt since the last covariance propagation
    reacquire          1 after a gap until the attitude is taken anew from the sensors
    force_ned_1st[3]   the force's low-pass, its first stage
    still_s            seconds the specific force has looked like gravity alone (size g, steady)
    force_slow_1st[3]  the specific force in NED, low-passed with SLOW_TAU times tau_a: first stage
    force_slow[3]      and second
    accel_rejected     1 while the low-passed force is rejected (it departs from its slow average)
    accel_agreed_s     seconds the two have agreed again since (the recovery clock)
    field_lp[3]        the field in the body frame, low-passed over WITNESS_LP_S and turned by the bias-corrected gyro
    field_t            the time of the last fresh field sample in it (NaN: none yet)
    field_var          the variance per axis of a field sample about field_lp (gauss^2)
    field_alpha        the low-pass's last gain
    field_start[3]     the witness: the field (field_lp) at its window's start
    witness_q[4]       the bias-corrected gyro's rotation since then (the window's start to now)
    witness_s          seconds into the witness's window (-1: none open)
    witness_norm       the field's norm at the window's start
    witness_rate2      the integral of |w|^2 dt over the window
    witness_r          the variance of its last update
    field_rate         the field's rotation rate in the body frame over the last window (rad/s; NaN: none)
    clipped_s          seconds the heading's innovation has been clipped in a row
    bias_push[3]       how far the updates have pushed the bias past its bound while it is held there
    mag_trust          the log of the heading's variance scale, learned from its NIS (0: mag_sigma's, the least)
""")
AUX = AUX_SLOTS.at

# Scratch, by name (matrices by rows); in one array, since every array of the state is passed to
# each step (each one costs the batch run about 2 % of its speed).
WORK_SLOTS = Slots("MekfWork", """
    r_pbb[9]      R P_bb, in the covariance's propagation
    r_pba[9]      R P_ba, likewise
    gain[6]       a scalar update's gain
    hp[6]         and its row H P
    p_pred[36]    for the smoother: the covariance predicted to the last update
    r_update[9]   the attitude's rotation there
    du            the interval since the update before
    decay         the bias's decay over it
""")
W = WORK_SLOTS.at

# One filter's arrays: the attitude, the bias, the error state's covariance P and mean x, the
# scratch, aux, counts, and the step's diagnostics.
MekfState = namedtuple("MekfState", "q b P x work aux counts diag")

REF_TAU_S = 30.0  # the reference field's norm and dip follow accepted samples this slowly
REST_LP_S = 0.5  # low-pass time constant of the rest detector's gyro and accelerometer
CLIP_SIGMA = 3.0  # innovations are clipped at this many standard deviations
STILL_S = 0.5  # the specific force must have looked like gravity alone this long to teach the bias
RESID_MAX = 1.0 * math.pi / 180  # and its direction within this of the predicted vertical
SLOW_TAU = 5.0  # the slow average of the force in NED, for sustained accelerations: tau_a times this
# The witness: the field's rotation in the body frame over WITNESS_S against the bias-corrected gyro
# (a field fixed in NED turns in the body frame by the true rate alone: no estimate plays a part),
# where the field's norm holds within WITNESS_NORM over the window (a turn does not change it; a
# disturbance or a hard iron left in does).
WITNESS_S = 1.0
WITNESS_NORM = 0.01
WITNESS_LP_S = 0.1  # the field's low-pass (turned with the gyro, so it does not lag a turn)
WITNESS_SCALE = 0.02  # the witness's noise grows with the rate: the gyro's scale-factor and axis errors
REOPEN_S = 10.0  # a heading clipped this long in a row: the bias re-opened, the heading taken anew
TRUST_TAU_S = 30.0  # the heading's variance scale follows its NIS this slowly
TRUST_RANGE = math.log(16.0)  # within 1 to 16 times mag_sigma's variance (mag_sigma: the most it is trusted)
TRUST_COUNTED = math.log(2.0)  # heading updates at more than twice that variance are counted


@njit(**STEP, inline="always")
def _rot(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


@njit(**STEP, inline="always")
def _apply(R, v):
    return (R[0][0] * v[0] + R[0][1] * v[1] + R[0][2] * v[2],
            R[1][0] * v[0] + R[1][1] * v[1] + R[1][2] * v[2],
            R[2][0] * v[0] + R[2][1] * v[1] + R[2][2] * v[2])


@njit(**STEP)
def _acquire(s, coef, accel, mag, use_mag):
    """The attitude from this sample's specific force and field (without a field, the heading
    held), its covariance the initial one and not correlated with the bias (the bias's own block
    left as it is); the force's low-pass filters start at this sample."""
    q, P, aux = s.q, s.P, s.aux
    roll, pitch = accel_tilt(accel)
    if use_mag:
        heading = tilt_compensated_heading(mag, roll, pitch, coef[K.declination])[0]
    else:
        heading = q_to_euler((q[0], q[1], q[2], q[3]))[2]
    e = euler_to_q(roll, pitch, heading)
    for k in range(4):
        q[k] = e[k]
    for i in range(3):
        for j in range(6):
            P[i, j] = 0.0
            P[j, i] = 0.0
        P[i, i] = coef[K.p0_attitude] ** 2
    f = _apply(_rot(q), accel)
    for i in range(3):
        aux[AUX.force_lp + i] = accel[i]
        aux[AUX.force_ned + i] = f[i]
        aux[AUX.force_ned_1st + i] = f[i]
        aux[AUX.force_slow + i] = f[i]
        aux[AUX.force_slow_1st + i] = f[i]
    aux[AUX.accel_rejected] = 0.0
    aux[AUX.accel_agreed_s] = 0.0
    aux[AUX.reacquire] = 0.0
    aux[AUX.still_s] = 0.0  # the force's low-pass starts here: no history of stillness yet


@njit(**STEP)
def _initialise(s, coef, gyro, accel, mag, use_mag):
    """The first usable sample: the attitude (``_acquire``; heading 0 without a field), the bias's
    covariance the initial one, the gyro's low-pass filter started."""
    P, aux = s.P, s.aux
    for i in range(3):
        for j in range(3):
            P[3 + i, 3 + j] = 0.0
        P[3 + i, 3 + i] = coef[K.p0_bias] ** 2
        aux[AUX.gyro + i] = gyro[i]
        aux[AUX.gyro_lp + i] = gyro[i]
    _acquire(s, coef, accel, mag, use_mag)
    aux[AUX.initialised] = 1.0


@njit(**STEP)
def _predict(q, w0, w1, w2, dt):
    """The mean over one sample: the exact rotation (the bias is held); returns the rotation."""
    dq = q_from_rotvec(w0 * dt, w1 * dt, w2 * dt)
    n = q_normalise(q_mul((q[0], q[1], q[2], q[3]), dq))
    for k in range(4):
        q[k] = n[k]
    return dq


@njit(**STEP)
def _propagate(P, w, R, coef, dt, w2dt):
    """The covariance over dt, the time since its last propagation (the update period), with the
    attitude R at its end; w2dt: the integral of |w|^2 over dt, for the rate's share of the noise
    (the gyro's scale factor and cross-axis errors grow with the rate)."""
    e = math.exp(-dt / coef[K.bias_tau])
    for i in range(3):
        for j in range(3):
            w[W.r_pbb + 3 * i + j] = R[i][0] * P[3, 3 + j] + R[i][1] * P[4, 3 + j] + R[i][2] * P[5, 3 + j]
            w[W.r_pba + 3 * i + j] = R[i][0] * P[3, j] + R[i][1] * P[4, j] + R[i][2] * P[5, j]
    qa = coef[K.gyro_noise] * coef[K.gyro_noise] * dt + coef[K.rate_noise] * coef[K.rate_noise] * w2dt
    for i in range(3):
        for j in range(i, 3):
            rpr = w[W.r_pbb + 3 * i] * R[j][0] + w[W.r_pbb + 3 * i + 1] * R[j][1] + w[W.r_pbb + 3 * i + 2] * R[j][2]
            v = P[i, j] - dt * (w[W.r_pba + 3 * i + j] + w[W.r_pba + 3 * j + i]) + dt * dt * rpr
            if i == j:
                v += qa
            P[i, j] = v
            P[j, i] = v
    for i in range(3):
        for j in range(3):
            v = (P[i, 3 + j] - dt * w[W.r_pbb + 3 * i + j]) * e
            P[i, 3 + j] = v
            P[3 + j, i] = v
    qb = coef[K.bias_sigma] * coef[K.bias_sigma] * (1.0 - e * e)
    for i in range(3):
        for j in range(3):
            P[3 + i, 3 + j] *= e * e
        P[3 + i, 3 + i] += qb


@njit(**STEP, inline="always")
def _clipped(innov, s, diag):
    """The innovation clipped at CLIP_SIGMA of its standard deviation (a Huber-like bound: an
    outlier moves the estimate by a bounded step, a lasting offset is still corrected); its NIS
    and log det S added to diag."""
    bound = CLIP_SIGMA * math.sqrt(s)
    innov = max(-bound, min(bound, innov))
    diag[0] += innov * innov / s
    diag[1] += 1.0
    diag[5] += math.log(s)
    return innov


@njit(**STEP)
def _scalar_update(x, P, w, idx, sign, y, r, bias_gain, diag):
    """Measurement y of sign * x[idx] with variance r (a unit row of H): x and P updated, the
    innovation clipped (``_clipped``). bias_gain False keeps the bias out of it (the gain's bias
    rows zeroed, Joseph form since that gain is not the optimal one): a tilt measurement that may
    be a sustained acceleration must not teach the bias, which would carry the error on after the
    acceleration ends."""
    s = P[idx, idx] + r
    innov = _clipped(y - sign * x[idx], s, diag)
    for i in range(6):
        w[W.gain + i] = sign * P[i, idx] / s
        w[W.hp + i] = sign * P[idx, i]
    if not bias_gain:
        for i in range(3, 6):
            w[W.gain + i] = 0.0
    for i in range(6):
        x[i] += w[W.gain + i] * innov
    for i in range(6):  # P - k (h P) - (h P)^T k^T + s k k^T (= P - k (h P) for the optimal gain)
        for j in range(i, 6):
            v = P[i, j] - w[W.gain + i] * w[W.hp + j]
            if not bias_gain:
                v += s * w[W.gain + i] * w[W.gain + j] - w[W.hp + i] * w[W.gain + j]
            P[i, j] = v
            P[j, i] = v
    return innov


@njit(**STEP)
def _heading_row_update(x, P, w, h0, h1, y, r, counts, diag):
    """The field's heading as a measurement of H x with H = [h0, h1, 1, 0, 0, 0]: the heading
    error plus the share of the tilt error the field's dip turns into heading (h0, h1 =
    -tan(dip) along the field's horizontal direction). Only the gain's heading row is kept
    (Joseph form, since that gain is not the optimal one): the magnetometer moves nothing but the
    heading, neither the tilt nor the bias (a bias learned from a disturbed field would tilt the
    estimate later); but its innovation and its weight count the tilt's uncertainty: a steep
    field seen through an uncertain tilt is a poor heading. Clipped like the others."""
    for i in range(6):
        w[W.hp + i] = h0 * P[0, i] + h1 * P[1, i] + P[2, i]
    s = h0 * w[W.hp + 0] + h1 * w[W.hp + 1] + w[W.hp + 2] + r
    raw = y - (h0 * x[0] + h1 * x[1] + x[2])
    clipped = raw * raw > CLIP_SIGMA ** 2 * s
    if clipped:
        counts[C.mag_innovation_clipped] += 1  # an outlier: clipped
    innov = _clipped(raw, s, diag)
    k = w[W.hp + 2] / s
    x[2] += k * innov
    for j in range(6):  # (I - k H) P (I - k H)^T + k r k^T with k nonzero in row 2 only: row and
        v = P[2, j] - k * w[W.hp + j]  # column 2 less k (H P), and the corner less it twice, plus s k^2
        P[2, j] = v
        P[j, 2] = v
    P[2, 2] += s * k * k - k * w[W.hp + 2]
    return innov, clipped, raw, raw * raw / s


@njit(**STEP)
def _bias_row_update(x, P, w, h0, h1, h2, y, r, diag):
    """Measurement y of h . (the bias error) with variance r (h a unit vector): the optimal gain
    on every state (a measure of the bias alone, whose correlation with the attitude corrects that
    too), the innovation clipped (``_clipped``)."""
    for i in range(6):
        w[W.hp + i] = h0 * P[3, i] + h1 * P[4, i] + h2 * P[5, i]
    s = h0 * w[W.hp + 3] + h1 * w[W.hp + 4] + h2 * w[W.hp + 5] + r
    raw = y - (h0 * x[3] + h1 * x[4] + h2 * x[5])
    innov = _clipped(raw, s, diag)
    for i in range(6):
        w[W.gain + i] = w[W.hp + i] / s
        x[i] += w[W.gain + i] * innov
    for i in range(6):
        for j in range(i, 6):
            v = P[i, j] - w[W.gain + i] * w[W.hp + j]
            P[i, j] = v
            P[j, i] = v


# --- one sample, in named parts ------------------------------------------------------------------

@njit(**STEP, inline="always")
def _record_update(s, R, du, coef):
    """For the smoother: the predicted covariance, the attitude's rotation at the update, the
    interval since the last update and the bias's decay over it."""
    w = s.work
    for i in range(6):
        for j in range(6):
            w[W.p_pred + 6 * i + j] = s.P[i, j]
    for i in range(3):
        for j in range(3):
            w[W.r_update + 3 * i + j] = R[i][j]
    w[W.du] = du
    w[W.decay] = math.exp(-du / coef[K.bias_tau])


@njit(**STEP, inline="always")
def _time_step(s, coef, t):
    """The interval since the last sample, or -1 (a time that does not increase: the sample is
    skipped); a gap longer than gap_s is bridged (the caller integrates no rate over it, and the
    attitude is taken anew from the sensors at the first usable sample after it)."""
    P, aux, counts = s.P, s.aux, s.counts
    dt = t - aux[AUX.t_last]
    if not dt > 0.0:
        counts[C.time_not_increasing] += 1
        return -1.0, False
    aux[AUX.t_last] = t
    if dt > coef[K.gap]:  # a gap: no integration over the unknown interval
        counts[C.gaps_bridged] += 1
        aux[AUX.bridged_s] += dt
        for i in range(3):
            P[i, i] += coef[K.p0_attitude] ** 2
        aux[AUX.rest_s] = 0.0
        aux[AUX.still_s] = 0.0
        aux[AUX.reacquire] = 1.0
        aux[AUX.witness_s] = -1.0  # the field's rotation over a gap is unknown
        aux[AUX.field_t] = np.nan
        return dt, True
    return dt, False


@njit(**STEP, inline="always")
def _mean_propagation(s, coef, gyro, dt, bridged):
    """The attitude over dt with the rate at the interval's middle less the bias (none over a
    gap). A sample lags the rate by the sensor's group delay d (its low-pass filter), so the
    middle of the interval before it, dt / 2 earlier, is at d - dt / 2 after the sample's instant:
    the rate there is interpolated (extrapolated beyond d = dt / 2) from this sample and the last
    one, w = w_k + (d / dt - 1/2) (w_k - w_k-1): the trapezoid for point samples (d = 0), this
    sample held over the interval for d = dt / 2."""
    q, b, aux = s.q, s.b, s.aux
    if bridged:
        _predict(q, 0.0, 0.0, 0.0, dt)
    else:
        c = coef[K.gyro_delay] / dt - 0.5
        w0 = gyro[0] + c * (gyro[0] - aux[AUX.gyro]) - b[0]
        w1 = gyro[1] + c * (gyro[1] - aux[AUX.gyro + 1]) - b[1]
        w2 = gyro[2] + c * (gyro[2] - aux[AUX.gyro + 2]) - b[2]
        dq = _predict(q, w0, w1, w2, dt)
        aux[AUX.rate2_dt] += (w0 * w0 + w1 * w1 + w2 * w2) * dt  # the rate squared over time, for its noise
        at = AUX.field_lp  # a field fixed in NED turns in the body frame as m' = m x w
        p0, p1, p2 = aux[at], aux[at + 1], aux[at + 2]
        aux[at] += dt * (p1 * w2 - p2 * w1)
        aux[at + 1] += dt * (p2 * w0 - p0 * w2)
        aux[at + 2] += dt * (p0 * w1 - p1 * w0)
        if aux[AUX.witness_s] >= 0.0:
            at = AUX.witness_q
            n = q_mul((aux[at], aux[at + 1], aux[at + 2], aux[at + 3]), dq)
            for k in range(4):
                aux[at + k] = n[k]
            aux[AUX.witness_s] += dt
            aux[AUX.witness_rate2] += (w0 * w0 + w1 * w1 + w2 * w2) * dt
    for i in range(3):
        aux[AUX.gyro + i] = gyro[i]


@njit(**STEP, inline="always")
def _rest_detection(s, coef, dt, gyro, accel, tilt_ok):
    """The rest clock: the low-passed gyro less the bias within the threshold (widened by twice the
    bias's own uncertainty, at most doubled: a turning board is never at rest), and a specific
    force of g's size that stays with its low-passed value (no vibration, no tilting). Neither test
    alone can tell a wrong bias that matches a steady turn from rest, so two more come from outside
    the estimate: the low-passed gyro itself within the sensor's bias bound (plus the threshold),
    the gyro's own departures from it within twice the threshold (a vibration's rate averages out
    of the low-pass, not out of the gyro: a car's body rolling on the road is not at rest), and the
    field's rotation in the body frame over the witness's last window within the threshold
    (plus three times the witness's noise, ``_witness_update``): a field that turns is not rest."""
    b, P, aux = s.b, s.P, s.aux
    a_lp = min(1.0, dt / REST_LP_S)
    dev_g = 0.0
    for i in range(3):
        aux[AUX.gyro_lp + i] += a_lp * (gyro[i] - aux[AUX.gyro_lp + i])
        dev_g += (gyro[i] - aux[AUX.gyro_lp + i]) ** 2
    aux[AUX.gyro_dev2] += a_lp * (dev_g - aux[AUX.gyro_dev2])
    rest = False
    if tilt_ok:
        dev = 0.0
        for i in range(3):
            aux[AUX.force_lp + i] += a_lp * (accel[i] - aux[AUX.force_lp + i])
            dev += (accel[i] - aux[AUX.force_lp + i]) ** 2
        fn = math.sqrt(aux[AUX.force_lp] ** 2 + aux[AUX.force_lp + 1] ** 2 + aux[AUX.force_lp + 2] ** 2)
        w = math.sqrt((aux[AUX.gyro_lp] - b[0]) ** 2 + (aux[AUX.gyro_lp + 1] - b[1]) ** 2
                      + (aux[AUX.gyro_lp + 2] - b[2]) ** 2)
        widen = min(2.0 * math.sqrt(max(P[3, 3], P[4, 4], P[5, 5])), coef[K.rest_gyro])
        raw = math.sqrt(aux[AUX.gyro_lp] ** 2 + aux[AUX.gyro_lp + 1] ** 2 + aux[AUX.gyro_lp + 2] ** 2)
        turning = aux[AUX.field_rate] > coef[K.rest_gyro] + 3.0 * math.sqrt(aux[AUX.witness_r])  # (NaN: no field)
        rest = (w < coef[K.rest_gyro] + widen and math.sqrt(dev) < coef[K.rest_accel] * G
                and abs(fn / G - 1.0) < coef[K.rest_accel])
        shaking = not aux[AUX.gyro_dev2] < (2.0 * coef[K.rest_gyro]) ** 2
        if rest and (turning or shaking or not raw < coef[K.bias_bound] + coef[K.rest_gyro]):
            rest = False  # still to the estimate, but not in absolute terms
            s.counts[C.rest_refused_turning] += 1
    if rest:
        aux[AUX.rest_s] += dt
    else:
        aux[AUX.rest_s] = 0.0


@njit(**STEP, inline="always")
def _low_pass2(aux, first, second, a, f):
    """Two first-order stages (gain a each, a = 2 dt / tau: tau / 2 apiece) of the vector f, at the
    aux slots first and second."""
    for i in range(3):
        aux[first + i] += a * (f[i] - aux[first + i])
        aux[second + i] += a * (aux[first + i] - aux[second + i])


@njit(**STEP, inline="always")
def _still(aux, coef, f, dt):
    """The clock of a specific force that looks like gravity alone: f (in NED) within
    ``accel_still_dev`` of g in size and of its low-passed value (no acceleration, steady or
    changing)."""
    dev = math.sqrt((f[0] - aux[AUX.force_ned]) ** 2 + (f[1] - aux[AUX.force_ned + 1]) ** 2
                    + (f[2] - aux[AUX.force_ned + 2]) ** 2)
    fn = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
    if dev < coef[K.still_dev] * G and abs(fn / G - 1.0) < coef[K.still_dev]:
        aux[AUX.still_s] += dt
    else:
        aux[AUX.still_s] = 0.0


@njit(**STEP, inline="always")
def _gravity_update(s, coef, du):
    """The direction of the low-passed specific force in NED as gravity's (two scalar updates):
    noisier as its norm departs from g, skipped beyond the gate. It teaches the bias only where the
    force has looked like gravity alone for STILL_S (``_still``) and agrees with the predicted
    vertical within RESID_MAX: a bias learned from a sustained acceleration's tilt would turn the
    attitude long after (the witness, ``_witness_update``, teaches it from outside the estimate). Where the low-passed force's
    direction departs from its slow average by more than accel_reject_rad (a sustained
    acceleration), it is rejected until the two have agreed for accel_recover_s; meanwhile the bias
    is kept out and the average nearer the predicted vertical is measured. Both averages are in
    NED and turn with the frame's corrections, so the test does not depend on the estimate's own
    tilt (docs/filters.md, "The MEKF's equations")."""
    aux, counts, diag = s.aux, s.counts, s.diag
    ln = math.sqrt(aux[AUX.force_ned] ** 2 + aux[AUX.force_ned + 1] ** 2 + aux[AUX.force_ned + 2] ** 2)
    d = abs(ln / G - 1.0)
    if not (d <= coef[K.accel_gate] and ln > 0.0):
        counts[C.accel_skipped_motion] += 1
        return 0
    ax, ay = aux[AUX.force_ned] / ln, aux[AUX.force_ned + 1] / ln
    learn = aux[AUX.still_s] >= STILL_S and ax * ax + ay * ay < RESID_MAX ** 2
    ls = math.sqrt(aux[AUX.force_slow] ** 2 + aux[AUX.force_slow + 1] ** 2 + aux[AUX.force_slow + 2] ** 2)
    apart = 0.0  # the chord between the two averages' directions (the angle, for small ones)
    for i in range(3):
        apart += (aux[AUX.force_ned + i] / ln - aux[AUX.force_slow + i] / ls) ** 2
    if not apart <= coef[K.accel_reject] ** 2:  # (a slow average of norm 0 gives NaN: rejected)
        aux[AUX.accel_rejected] = 1.0
        aux[AUX.accel_agreed_s] = 0.0
    elif aux[AUX.accel_rejected] != 0.0:
        aux[AUX.accel_agreed_s] += du
        if aux[AUX.accel_agreed_s] >= coef[K.accel_recover]:  # taken back
            aux[AUX.accel_rejected] = 0.0
    if aux[AUX.accel_rejected] != 0.0:
        counts[C.accel_rejected] += 1
        learn = False
        sx, sy = aux[AUX.force_slow] / ls, aux[AUX.force_slow + 1] / ls
        if sx * sx + sy * sy < ax * ax + ay * ay:  # the slow average stands in
            ax, ay, d = sx, sy, abs(ls / G - 1.0)
    r = coef[K.accel_sigma] * coef[K.accel_sigma] * (1.0 + (d / coef[K.accel_gate]) ** 2)
    diag[2] = _scalar_update(s.x, s.P, s.work, 1, 1.0, ax, r, learn, diag)
    diag[3] = _scalar_update(s.x, s.P, s.work, 0, -1.0, ay, r, learn, diag)
    counts[C.accel_updates] += 1
    if not learn:
        counts[C.accel_bias_protected] += 1
    return ACCEL_UPDATE


@njit(**STEP, inline="always")
def _heading_update(s, coef, R, mag, du):
    """The field's heading in NED against the declination (heading-only gain), unless its norm or
    dip departs from the reference ones beyond their gates; after mag_recover_s of rejections the
    current field becomes the reference."""
    aux, counts, diag = s.aux, s.counts, s.diag
    mx, my, mz = _apply(R, mag)
    h = math.sqrt(mx * mx + my * my)
    norm = math.sqrt(h * h + mz * mz)
    dip = math.atan2(mz, h)
    if not aux[AUX.mag_norm] == aux[AUX.mag_norm]:  # no reference yet
        aux[AUX.mag_norm], aux[AUX.mag_dip] = norm, dip
    rejected = False
    dn = abs(norm / aux[AUX.mag_norm] - 1.0) / coef[K.mag_norm_gate]
    dd = abs(dip - aux[AUX.mag_dip]) / coef[K.mag_dip_gate]
    if dn > 1.0:
        rejected = True
        counts[C.mag_rejected_norm] += 1
    elif dd > 1.0:
        rejected = True
        counts[C.mag_rejected_dip] += 1
    if rejected:
        aux[AUX.mag_disturbed_s] += du
        if aux[AUX.mag_disturbed_s] > coef[K.mag_recover]:  # a lasting change of the field: adopt it
            aux[AUX.mag_norm], aux[AUX.mag_dip], aux[AUX.mag_disturbed_s] = norm, dip, 0.0
            counts[C.mag_references_reset] += 1
            rejected = False
    if rejected:
        return MAG_REJECTED
    if not h > 1e-3 * norm:
        return 0
    y = wrap_pi(coef[K.declination] - math.atan2(my, mx))
    trust = aux[AUX.mag_trust]
    if trust > TRUST_COUNTED:
        counts[C.mag_trusted_less] += 1
    r = (coef[K.mag_sigma] * norm / h) ** 2 * (1.0 + dn * dn + dd * dd) * math.exp(trust)
    tan_dip = mz / h
    diag[4], clipped, raw, nis = _heading_row_update(s.x, s.P, s.work, -tan_dip * mx / h, -tan_dip * my / h, y,
                                                     r, counts, diag)
    t = aux[AUX.mag_trust] + min(1.0, du / TRUST_TAU_S) * (min(nis, CLIP_SIGMA ** 2) - 1.0)
    aux[AUX.mag_trust] = max(0.0, min(TRUST_RANGE, t))
    aux[AUX.clipped_s] = aux[AUX.clipped_s] + du if clipped else 0.0
    if aux[AUX.clipped_s] > REOPEN_S:  # the field keeps disagreeing with the gyro's heading: start again
        _reopen(s, coef, raw - diag[4])
    counts[C.mag_updates] += 1
    aux[AUX.mag_disturbed_s] = 0.0
    f = min(1.0, du / REF_TAU_S)
    aux[AUX.mag_norm] += f * (norm - aux[AUX.mag_norm])
    aux[AUX.mag_dip] += f * (dip - aux[AUX.mag_dip])
    return MAG_UPDATE


@njit(**STEP, inline="always")
def _reopen(s, coef, rest):
    """The heading taken from the field (the innovation's part the clip held back, ``rest``), its
    variance the initial one and no longer correlated; the bias's covariance the initial one, not
    correlated with the attitude: a bias that has kept the heading from the field is learned anew."""
    x, P = s.x, s.P
    x[2] += rest
    for j in range(6):
        P[2, j] = 0.0
        P[j, 2] = 0.0
    P[2, 2] = coef[K.p0_attitude] ** 2
    for i in range(3, 6):
        for j in range(6):
            P[i, j] = 0.0
            P[j, i] = 0.0
        P[i, i] = coef[K.p0_bias] ** 2
    s.aux[AUX.clipped_s] = 0.0
    s.aux[AUX.mag_trust] = 0.0  # what the field's disagreement taught its trust is resolved here
    s.counts[C.heading_reacquired] += 1


@njit(**STEP, inline="always")
def _field_low_pass(aux, t, mag):
    """A fresh field sample into the field's low-pass (turned with the gyro between samples), and
    its spread about it into the field's variance (over REF_TAU_S)."""
    if not aux[AUX.field_t] == aux[AUX.field_t]:  # the first
        for i in range(3):
            aux[AUX.field_lp + i] = mag[i]
        aux[AUX.field_t] = t
        return
    a = min(1.0, (t - aux[AUX.field_t]) / WITNESS_LP_S)
    dev = 0.0
    for i in range(3):
        e = mag[i] - aux[AUX.field_lp + i]
        dev += e * e
        aux[AUX.field_lp + i] += a * e
    v = dev / 3.0
    if not aux[AUX.field_var] > 0.0:
        aux[AUX.field_var] = v
    aux[AUX.field_var] += min(1.0, (t - aux[AUX.field_t]) / REF_TAU_S) * (v - aux[AUX.field_var])
    aux[AUX.field_alpha] = a
    aux[AUX.field_t] = t


@njit(**STEP, inline="always")
def _witness_update(s, coef):
    """The witness (``WITNESS_S``): at a window's end, the field now against the field at its start
    turned by the bias-corrected gyro's rotation over the window, R: e = m_end - R^T m_start. A
    field fixed in NED turns in the body frame by the true rotation alone, so e shows what the
    estimate gets wrong about the rotation, the field played no part in: with the bias error b_e,
    e / |m| = W (b_e x u) over the window W (u the field's direction), which along two unit vectors
    e1, e2 = u x e1 perpendicular to u measures b_e . e2 = e1 . e / (W |m|) and -b_e . e1 = e2 .
    e / (W |m|) (two scalar updates; the bias's component along the field is not seen). The field
    is its low-pass (``_field_low_pass``); the updates' variance is what its samples' spread leaves
    in it, at the ends of the window (at least witness_sigma, plus WITNESS_SCALE of the window's
    rate): learned from the recording. A window whose field's norm did not hold (WITNESS_NORM, the
    field) teaches the bias nothing. The next window starts here."""
    aux, counts = s.aux, s.counts
    m0, m1, m2 = aux[AUX.field_lp], aux[AUX.field_lp + 1], aux[AUX.field_lp + 2]
    n = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
    if not n > 0.0:
        return 0
    status = 0
    window = aux[AUX.witness_s]
    if window >= WITNESS_S:
        wq = aux[AUX.witness_q:AUX.witness_q + 4]
        Rt = _rot((wq[0], -wq[1], -wq[2], -wq[3]))  # R^T (a product of unit quaternions: of unit norm)
        ms = (aux[AUX.field_start], aux[AUX.field_start + 1], aux[AUX.field_start + 2])
        p = _apply(Rt, ms)
        e0, e1_, e2_ = m0 - p[0], m1 - p[1], m2 - p[2]
        a = aux[AUX.field_alpha]
        r = (max(coef[K.witness_sigma] ** 2, 2.0 * aux[AUX.field_var] / (n * n) * a / (2.0 - a) / (window * window))
             + WITNESS_SCALE ** 2 * aux[AUX.witness_rate2] / window)
        u0, u1, u2 = m0 / n, m1 / n, m2 / n
        if abs(n / aux[AUX.witness_norm] - 1.0) < WITNESS_NORM:
            # e1: the unit vector perpendicular to u in the plane of u and its smallest axis
            if abs(u0) <= abs(u1) and abs(u0) <= abs(u2):
                a0, a1, a2 = 1.0 - u0 * u0, -u0 * u1, -u0 * u2
            elif abs(u1) <= abs(u2):
                a0, a1, a2 = -u1 * u0, 1.0 - u1 * u1, -u1 * u2
            else:
                a0, a1, a2 = -u2 * u0, -u2 * u1, 1.0 - u2 * u2
            an = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
            a0, a1, a2 = a0 / an, a1 / an, a2 / an
            b0, b1, b2 = u1 * a2 - u2 * a1, u2 * a0 - u0 * a2, u0 * a1 - u1 * a0
            z1 = (a0 * e0 + a1 * e1_ + a2 * e2_) / (window * n)
            z2 = (b0 * e0 + b1 * e1_ + b2 * e2_) / (window * n)
            _bias_row_update(s.x, s.P, s.work, b0, b1, b2, z1, r, s.diag)
            _bias_row_update(s.x, s.P, s.work, -a0, -a1, -a2, z2, r, s.diag)
            aux[AUX.witness_r] = r
            counts[C.witness_updates] += 1
            status = WITNESS
        else:
            counts[C.witness_refused] += 1
        aux[AUX.field_rate] = math.sqrt(e0 * e0 + e1_ * e1_ + e2_ * e2_) / (window * n)
    elif window >= 0.0:
        return 0  # the window goes on
    aux[AUX.field_start], aux[AUX.field_start + 1], aux[AUX.field_start + 2] = m0, m1, m2
    aux[AUX.witness_q], aux[AUX.witness_q + 1], aux[AUX.witness_q + 2], aux[AUX.witness_q + 3] = 1.0, 0.0, 0.0, 0.0
    aux[AUX.witness_norm] = n
    aux[AUX.witness_s] = 0.0
    aux[AUX.witness_rate2] = 0.0
    return status


@njit(**STEP, inline="always")
def _rest_update(s, coef):
    """After rest_time_s at rest, the low-passed gyro as a measurement of the bias (three scalar
    updates)."""
    if s.aux[AUX.rest_s] < coef[K.rest_time]:
        return 0
    r = coef[K.gyro_noise] * coef[K.gyro_noise] / (2.0 * REST_LP_S)
    for i in range(3):
        _scalar_update(s.x, s.P, s.work, 3 + i, 1.0, s.aux[AUX.gyro_lp + i] - s.b[i], r, True, s.diag)
    s.counts[C.rest_updates] += 1
    return REST


@njit(**STEP, inline="always")
def _fold(s, coef):
    """The error state into q and b (the low-passed force turns with the frame)."""
    q, b, x, aux = s.q, s.b, s.x, s.aux
    dq = q_from_rotvec(x[0], x[1], x[2])
    n = q_normalise(q_mul(dq, (q[0], q[1], q[2], q[3])))
    for k in range(4):
        q[k] = n[k]
    for at in (AUX.force_ned, AUX.force_ned_1st, AUX.force_slow, AUX.force_slow_1st):
        v = q_rotate(dq, (aux[at], aux[at + 1], aux[at + 2]))
        for i in range(3):
            aux[at + i] = v[i]
    bound = coef[K.bias_bound]
    for i in range(3):
        b[i] += x[3 + i]
        excess = abs(b[i]) - bound
        if excess > 0.0:  # beyond what the sensor can have: held at the bound, as uncertain as the
            b[i] = math.copysign(bound, b[i])  # updates have pushed it past since it was held there
            aux[AUX.bias_push + i] += excess
            s.P[3 + i, 3 + i] = max(s.P[3 + i, 3 + i], aux[AUX.bias_push + i] ** 2)
            s.counts[C.bias_bounded] += 1
        else:
            aux[AUX.bias_push + i] = 0.0


@njit(**STEP)
def _step(s, coef, sample, record):
    """One sample (``_sample``): the time step, the mean's propagation and the rest test on every
    sample; at most every update_period_s the covariance's propagation and the gravity, heading and
    rest updates, then the error state folded in (x keeps it). Returns the status bits
    (host.ahrs.estimate). record: keep what the smoother needs of an update (``_record_update``)."""
    t, gyro, accel, mag, tilt_ok, mag_ok = sample
    aux, counts, diag = s.aux, s.counts, s.diag
    counts[C.samples] += 1
    for k in range(N_DIAG):
        diag[k] = 0.0
    diag[0] = np.nan  # no update (yet)
    if not (math.isfinite(gyro[0]) and math.isfinite(gyro[1]) and math.isfinite(gyro[2])):
        counts[C.gyro_not_finite] += 1
        return SKIPPED
    if aux[AUX.initialised] == 0.0:
        if not tilt_ok:
            counts[C.before_initialisation] += 1
            return 0
        _initialise(s, coef, gyro, accel, mag, mag_ok)
        aux[AUX.t_last] = t
        return INITIALISED
    dt, bridged = _time_step(s, coef, t)
    if dt < 0.0:
        return SKIPPED
    _mean_propagation(s, coef, gyro, dt, bridged)
    if aux[AUX.reacquire] != 0.0 and tilt_ok:
        _acquire(s, coef, accel, mag, mag_ok)  # after a gap: the board may have turned unseen
    counts[C.predicted] += 1
    status = PREDICTED | (BRIDGED if bridged else 0)
    if mag_ok:
        _field_low_pass(aux, t, mag)
    for i in range(6):
        s.x[i] = 0.0
    R = _rot(s.q)
    _rest_detection(s, coef, dt, gyro, accel, tilt_ok)
    if tilt_ok:  # the specific force in NED, low-passed: linear accelerations average out
        f = _apply(R, accel)
        _low_pass2(aux, AUX.force_ned_1st, AUX.force_ned, min(1.0, 2.0 * dt / coef[K.accel_tau]), f)
        _low_pass2(aux, AUX.force_slow_1st, AUX.force_slow, min(1.0, 2.0 * dt / (SLOW_TAU * coef[K.accel_tau])), f)
        _still(aux, coef, f, dt)

    aux[AUX.since_update_s] += dt  # the updates at most every update_period_s
    if aux[AUX.since_update_s] < coef[K.update_period]:
        return status
    du = aux[AUX.since_update_s]
    aux[AUX.since_update_s] = 0.0
    _propagate(s.P, s.work, R, coef, du, aux[AUX.rate2_dt])
    aux[AUX.rate2_dt] = 0.0
    if record:
        _record_update(s, R, du, coef)
    diag[0] = 0.0
    if tilt_ok:
        status |= _gravity_update(s, coef, du)
    if mag_ok:
        heading = _heading_update(s, coef, R, mag, du)
        status |= heading
        if heading & MAG_REJECTED:
            aux[AUX.witness_s] = -1.0  # a disturbed field: the window starts again once it is accepted
        else:
            status |= _witness_update(s, coef)
    status |= _rest_update(s, coef)
    if diag[1] > 0.0:
        _fold(s, coef)
    else:
        diag[0] = np.nan
    return status


# --- what host.ahrs.kernels builds the shared loops from -----------------------------------------

N_AUX, N_COUNTS, N_WORK = AUX_SLOTS.size, COUNTS.size, WORK_SLOTS.size  # (numba reads module constants)


@njit(**JIT)
def _new_state(coef):
    aux = np.zeros(N_AUX)
    aux[AUX.mag_norm] = np.nan
    aux[AUX.mag_dip] = np.nan
    aux[AUX.witness_s] = -1.0
    aux[AUX.field_rate] = np.nan
    aux[AUX.field_t] = np.nan
    return MekfState(q=np.array([1.0, 0.0, 0.0, 0.0]), b=np.zeros(3), P=np.zeros((6, 6)), x=np.zeros(6),
                     work=np.zeros(N_WORK), aux=aux,
                     counts=np.zeros(N_COUNTS, np.int64), diag=np.zeros(N_DIAG))


@njit(**STEP, inline="always")
def _sample(inputs, i):
    t, gyro, accel, mag, flags = inputs
    return (t[i], (gyro[i, 0], gyro[i, 1], gyro[i, 2]), (accel[i, 0], accel[i, 1], accel[i, 2]),
            (mag[i, 0], mag[i, 1], mag[i, 2]), (flags[i] & TILT) != 0, (flags[i] & HEADING) != 0)


@njit(**STEP, inline="always")
def _raw_sample(coef, t, gyro, accel, mag, fresh):
    """A raw sample as ``_sample`` gives one: usability as ``measure`` judges it, less the hard iron."""
    m = (mag[0] - coef[K.hard_iron], mag[1] - coef[K.hard_iron + 1], mag[2] - coef[K.hard_iron + 2])
    a = (accel[0], accel[1], accel[2])
    f, _, _, _ = measure(a, m, fresh, 0.0)
    return t, (gyro[0], gyro[1], gyro[2]), a, m, (f & TILT) != 0, (f & HEADING) != 0


@njit(**STEP, inline="always")
def _attitude(s):
    return s.q[0], s.q[1], s.q[2], s.q[3]


@njit(**STEP, inline="always")
def _bias(s):
    return s.b[0], s.b[1], s.b[2]


@njit(**STEP, inline="always")
def _likelihood_updates(diag):
    return diag[1]  # every scalar update


KERNELS = compile_for(globals())
_outputs = KERNELS.outputs


# --- the smoother --------------------------------------------------------------------------------

@njit(**STEP)
def _rts_gain(pf, pp, R, du, dec, mats):
    """The smoother's gain C_j = P_j F^T P_{j+1|j}^-1 into mats[1] (mats: four 6 x 6 work matrices),
    with F = [[I, -du R], [0, dec I]] and P_{j+1|j} by its Cholesky factor (positive definite)."""
    FP, Cj, L = mats[0], mats[1], mats[2]
    for r in range(3):
        for c in range(6):
            FP[r, c] = pf[r, c] - du * (R[r, 0] * pf[3, c] + R[r, 1] * pf[4, c] + R[r, 2] * pf[5, c])
            FP[3 + r, c] = dec * pf[3 + r, c]
    for r in range(6):  # L L^T = pp
        for c in range(r + 1):
            acc = pp[r, c]
            for m in range(c):
                acc -= L[r, m] * L[c, m]
            if r == c:
                L[r, r] = math.sqrt(max(acc, 1e-300))
            else:
                L[r, c] = acc / L[c, c]
    for col in range(6):  # pp X = FP, column by column; C_j = X^T
        for r in range(6):
            acc = FP[r, col]
            for m in range(r):
                acc -= L[r, m] * Cj[col, m]
            Cj[col, r] = acc / L[r, r]
        for r in range(5, -1, -1):
            acc = Cj[col, r]
            for m in range(r + 1, 6):
                acc -= L[m, r] * Cj[col, m]
            Cj[col, r] = acc / L[r, r]


@njit(**JIT)
def _smooth(coef, inputs, q_out, bias_out, pdiag_out, diag_out, status_out):
    """The filter forward over the samples (as the batch run), each update recorded, then the
    Rauch-Tung-Striebel pass backward over the updates: the smoothed error state at update j is
    C_j (e_{j+1} + d_{j+1}), with C_j = P_j F_{j+1}^T P_{j+1|j}^-1, d the correction the filter
    made at an update and F the error state's transition between updates ([[I, -du R], [0, e I]]);
    the covariance P^s_j = P_j + C_j (P^s_{j+1} - P_{j+1|j}) C_j^T. Each sample's filtered
    attitude and bias then take the correction of the update before it, carried to the sample
    (the attitude error grows by -dt R db). pdiag_out: the smoothed covariance's diagonal."""
    t = inputs[0]
    n = t.size
    s = _new_state(coef)
    # each update takes update_period_s of the recording at least: 0.6 KB of record per update
    most = min(n, int((np.max(t) - np.min(t)) / coef[K.update_period]) + 2) if n else 0
    at = np.empty(most, np.int64)  # the sample of each update
    p_pred = np.empty((most, 6, 6))
    p_filt = np.empty((most, 6, 6))
    rot = np.empty((most, 3, 3))
    interval = np.empty((most, 2))  # du, the bias's decay
    made = np.empty((most, 6))  # the correction folded in
    k = 0
    for i in range(n):
        status = _step(s, coef, _sample(inputs, i), True)
        status_out[i] = status
        _outputs(i, s, q_out, bias_out, pdiag_out, diag_out)
        if status & PREDICTED and s.aux[AUX.since_update_s] == 0.0 and k < most:  # propagated: the record
            at[k] = i
            for r in range(6):
                for c in range(6):
                    p_pred[k, r, c] = s.work[W.p_pred + 6 * r + c]
                    p_filt[k, r, c] = s.P[r, c]
                made[k, r] = s.x[r]
            for r in range(3):
                for c in range(3):
                    rot[k, r, c] = s.work[W.r_update + 3 * r + c]
            interval[k, 0] = s.work[W.du]
            interval[k, 1] = s.work[W.decay]
            k += 1
    if k == 0:
        return s.counts, s.aux[AUX.bridged_s]
    e = np.zeros(6)
    v = np.zeros(6)
    ps = p_filt[k - 1].copy()
    corr = np.zeros((k, 6))
    sdiag = np.empty((k, 6))
    for c in range(6):
        sdiag[k - 1, c] = ps[c, c]
    mats = np.empty((4, 6, 6))  # F P_j, then C_j (C_j^T solved in place), L, C_j D
    for j in range(k - 2, -1, -1):
        _rts_gain(p_filt[j], p_pred[j + 1], rot[j + 1], interval[j + 1, 0], interval[j + 1, 1], mats)
        Cj = mats[1]
        for r in range(6):
            v[r] = e[r] + made[j + 1, r]
        for r in range(6):
            acc = 0.0
            for c in range(6):
                acc += Cj[r, c] * v[c]
            e[r] = acc
        # P^s_j = P_j + C_j (P^s_{j+1} - P_{j+1|j}) C_j^T
        CD = mats[3]
        for r in range(6):
            for c in range(6):
                acc = 0.0
                for m_ in range(6):
                    acc += Cj[r, m_] * (ps[m_, c] - p_pred[j + 1, m_, c])
                CD[r, c] = acc
        for r in range(6):
            for c in range(r, 6):
                acc = p_filt[j, r, c]
                for m_ in range(6):
                    acc += CD[r, m_] * Cj[c, m_]
                ps[r, c] = acc
                ps[c, r] = acc
        for c in range(6):
            corr[j, c] = e[c]
            sdiag[j, c] = ps[c, c]
    # the samples before the first update hold the prior (a bias of 0): they take the correction the
    # first update folded in and the smoothed one at it, carried back to them
    j = -1
    for i in range(n):
        while j + 1 < k and at[j + 1] <= i:
            j += 1
        if not q_out[i, 0] == q_out[i, 0]:
            continue
        u = max(j, 0)
        e0, e1, e2, e3, e4, e5 = corr[u, 0], corr[u, 1], corr[u, 2], corr[u, 3], corr[u, 4], corr[u, 5]
        if j < 0:  # the prior, before the first update's correction was folded in
            e0, e1, e2 = e0 + made[0, 0], e1 + made[0, 1], e2 + made[0, 2]
            e3, e4, e5 = e3 + made[0, 3], e4 + made[0, 4], e5 + made[0, 5]
        qi = (q_out[i, 0], q_out[i, 1], q_out[i, 2], q_out[i, 3])
        R = _rot(qi)
        dt = t[i] - t[at[u]]
        db = (e3, e4, e5)
        rdb = _apply(R, db)
        dq = q_from_rotvec(e0 - dt * rdb[0], e1 - dt * rdb[1], e2 - dt * rdb[2])
        qs = q_normalise(q_mul(dq, qi))
        for c in range(4):
            q_out[i, c] = qs[c]
        for c in range(3):
            bias_out[i, c] += db[c]
        for c in range(6):
            pdiag_out[i, c] = sdiag[u, c]
    return s.counts, s.aux[AUX.bridged_s]


class Mekf(Filter):
    """The MEKF (``host.ahrs.FILTERS["mekf"]``)."""

    name = "mekf"
    label = "MEKF"
    Settings = MekfSettings
    COEFFICIENTS = COEFFICIENTS
    COUNTS = COUNTS
    INPUTS = ("t_s", "gyro", "accel", "mag", "flags")
    kernels = KERNELS

    def smoother(self):
        return _smooth

    def updates_line(self, c: dict) -> str:
        return (f"accelerometer {c['accel_updates']:,} ({c['accel_skipped_motion']:,} skipped in motion, "
                f"{c['accel_rejected']:,} rejected in a sustained acceleration, "
                f"{c['accel_bias_protected']:,} kept from the bias), "
                f"magnetometer {c['mag_updates']:,} (rejected {c['mag_rejected_norm']:,} by norm and "
                f"{c['mag_rejected_dip']:,} by dip, {c['mag_innovation_clipped']:,} clipped, reference adopted "
                f"{c['mag_references_reset']:,} times; trusted less than mag_sigma_deg says "
                f"{c['mag_trusted_less']:,} times; heading re-acquired {c['heading_reacquired']:,} times), "
                f"rest {c['rest_updates']:,} ({c['rest_refused_turning']:,} samples refused: the gyro or the field "
                f"turning), field's witness {c['witness_updates']:,} ({c['witness_refused']:,} refused: the field's "
                f"norm changed), bias held at its bound {c['bias_bounded']:,} times")


MEKF = Mekf()
