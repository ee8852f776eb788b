"""A tightly coupled, disturbance-robust multiplicative EKF (the thesis's own next step).

State: the attitude q (body FRD -> NED) and the gyro bias b, with a 6-vector error state
x = [dtheta, db]: dtheta a small rotation in the navigation frame (q_true = exp(dtheta / 2) q),
db the bias error. No Euler angles anywhere, so no attitude is singular.

Propagation, with w = the gyro rate at the middle of the step minus b: q <- q exp(w dt / 2). A
sample lags the rate by the sensor's low-pass group delay d (``gyro_delay_s``, 5.9 ms on an
MPU-9250 at 41 Hz), so the step's middle is interpolated from this sample and the last, w_k +
(d / dt - 1/2) (w_k - w_k-1): the trapezoid for point samples (d = 0), the sample held over the
step before it for d = dt / 2. (Taking the trapezoid for a filtered sensor puts the attitude
behind the truth by the delay: 1.8 degrees at 300 deg/s for 5.9 ms; that was most of what the
MEKF lost to VQF in inclination on BROAD's fast trials.) Summed over the steps the interpolation
adds c dt (w_K - w_0) to the integrated rate, so it does not accumulate the gyro's noise. b is held (a gyro's bias is its turn-on value, a random constant, plus a
slow wander: its best prediction is the estimate itself; decaying the estimate towards zero, as a
zero-mean Gauss-Markov model would, pulls a 1 deg/s turn-on bias away from where the
measurements put it). The error dynamics dtheta' = -R db - R n_g, db' = -db / tau + n_b (the
wander, first-order Gauss-Markov, e = exp(-dt / tau)) give

    P_aa <- P_aa - dt (R P_ba + P_ab R^T) + dt^2 R P_bb R^T + (N_g^2 dt + K^2 int |w|^2 dt) I
    P_ab <- (P_ab - dt R P_bb) e,   P_bb <- e^2 P_bb + sigma_b^2 (1 - e^2) I

(N_g the rate white-noise density; K, ``gyro_rate_noise_rt_s``, the share of the rate that is
noise too: a gyro's scale-factor and cross-axis errors, a few tenths of a percent to 3 % on an
MPU-9250, grow with the rate, so a fast turn is trusted less than a slow one; sigma_b the
wander's stationary standard deviation).

Measurements, each a scalar update on the 6 x 6 covariance:

- **gravity direction**: the specific force turned into NED, R f, is low-passed there with the
  time constant ``accel_tau_s`` (as VQF does: over a few seconds the linear accelerations of a
  hand-held or pushed board average out, gravity does not; the low-passed vector turns with each
  correction of the frame), by two first-order stages of tau / 2 (a second-order filter: at the
  default 2 s a back-and-forth translation at 1 Hz is attenuated 40 times where one stage of tau
  would do it 13 times, for the same mean delay). Its direction a should be u = [0, 0, -1]; a = u + u x dtheta gives
  a_x = dtheta_y and a_y = -dtheta_x (heading untouched). The noise grows with the relative
  deviation d of its norm from g, r = sigma_a^2 (1 + (d / gate)^2), and the update is skipped while
  d > gate (a sustained acceleration). It teaches the bias only where the force has looked like
  gravity alone (within ``accel_still_dev`` of g in size and of its low-passed value) for STILL_S
  and agrees with the predicted vertical within RESID_MAX; elsewhere it moves the tilt only (the
  gain's bias rows zeroed, Joseph form). A sustained acceleration (a car's turn or speed change)
  is told by the low-passed direction departing from a slow average of the force (five times
  ``accel_tau_s``) by more than ``accel_reject_rad``: the low-passed force is rejected until the
  two have agreed for ``accel_recover_s``; meanwhile the bias is kept out and the average nearer
  the predicted vertical is measured (``_gravity_update``).
- **magnetic heading**: the field turned into NED, m = R m_b; its heading atan2(m_E, m_N) should
  be the declination; the residual is dtheta_z - tan(dip) dtheta_h (dtheta_h the tilt error about
  the field's horizontal direction: through a steep field a tilt error is seen as a heading error,
  2.7 times as large at a dip of 70 degrees, so the tilt's uncertainty weighs in the update), with
  noise sigma_m / cos(dip) (a steep field gives a poor heading), growing as the field's norm and dip depart from the reference ones,
  sigma_m^2 (1 + (dn / norm_gate)^2 + (dd / dip_gate)^2). The gain is restricted to the heading (its other rows are zeroed, the
  covariance updated in Joseph form): the magnetometer moves the heading and nothing else, so a
  disturbed field can never tilt the estimate, directly or through the bias. A sample is
  rejected when the field's norm or dip departs from the reference ones (learned while the field
  is accepted) by more than their gates; an innovation beyond 3 sigma is clipped there; after
  ``mag_recover_s`` of rejections the current field becomes the reference (a lasting change, such
  as a new environment, is adopted rather than rejected forever).
- **rest**: while the low-passed gyro less the bias stays under ``rest_gyro_rad_s`` (plus twice the
  bias's standard deviation, at most twice the threshold: at turn-on the bias is not known yet) and
  the specific force stays within ``rest_accel`` of g in size and of its own low-passed value (no vibration, no tilting),
  for ``rest_time_s``, the low-passed gyro is a measurement of the bias (three scalar updates),
  which sharpens the bias estimate at every pause. A board turning faster than twice the threshold
  (at most 1 deg/s in a search: ``MEKF_TUNABLE``'s limits) is never at rest, whatever its bias.

The mean is propagated on every sample; the covariance (over the whole interval, with the
attitude at its end) and the updates at most every ``update_period_s`` (every sample at 100 Hz,
every third of BROAD's 285 Hz: successive low-passed measurements carry little new information,
and the filter runs two to three times as fast). After the updates the error state is
folded into q and b. A non-finite gyro sample is skipped; a
time step <= 0 is skipped; a step longer than gap_s is bridged: no integration over it, and since
the board may have turned meanwhile, the attitude is taken anew from the first usable specific
force and field after it (the bias and its covariance kept). Everything is counted.

The entry points are those of every filter in ``host.ahrs.FILTERS``: ``Online(settings).step``,
``run``, ``kernel_sums`` / ``evaluate`` (the tuner's parallel kernel) and ``compile_seconds``;
``tests/test_mekf.py`` shows that they agree.
"""

from __future__ import annotations

import math
import sys

import numpy as np
from numba import njit, prange

from host.ahrs.estimate import (ACCEL_UPDATE, BRIDGED, INITIALISED, MAG_REJECTED, MAG_UPDATE, PREDICTED, REST,
                                SKIPPED, Estimate, OnlineFilter, compile_once, errors_from_sums, kernel_thetas,
                                reference, run_filter)
from host.ahrs.measurement import (HEADING, TILT, Measurements, accel_tilt, measure, prepare,
                                   tilt_compensated_heading)
from host.ahrs.metrics import BOTH, BROAD, LIKELIHOOD, N_ERRORS, THESIS, AttitudeErrors, accumulate_errors
from host.ahrs.quaternion import euler_to_q, q_from_rotvec, q_mul, q_normalise, q_rotate, q_to_euler, wrap_pi
from host.ahrs.settings import MEKF_TUNABLE as TUNABLE, MekfSettings, read_mekf_settings as read_settings  # noqa: F401 (the interface)
from protocol.recording import Recording

G = 9.80665
N_SUMS = N_ERRORS + 3
N_DIAG = 6  # nis, degrees of freedom, innovation (accel x, accel y, heading), log det S
COUNTERS = ("samples", "predicted", "accel_updates", "accel_skipped_motion", "accel_bias_protected", "accel_rejected", "mag_updates",
            "mag_rejected_norm", "mag_rejected_dip", "mag_innovation_clipped", "mag_references_reset",
            "rest_updates", "gyro_not_finite", "time_not_increasing", "gaps_bridged", "before_initialisation")
_N_COUNT = len(COUNTERS)
(C_SAMPLES, C_PREDICTED, C_ACCEL_UPDATES, C_ACCEL_SKIPPED, C_ACCEL_BIAS_PROTECTED, C_ACCEL_REJECTED, C_MAG_UPDATES, C_MAG_REJECTED_NORM,
 C_MAG_REJECTED_DIP, C_MAG_CLIPPED, C_MAG_REFERENCE_RESET, C_REST_UPDATES, C_GYRO_NOT_FINITE,
 C_TIME_NOT_INCREASING, C_GAPS_BRIDGED, C_BEFORE_INITIALISATION) = range(_N_COUNT)  # COUNTERS, by name

# The coefficients (coef), by name: the tunables, then the fixed settings (``_coefficients``).
(K_GYRO_NOISE, K_BIAS_SIGMA, K_BIAS_TAU, K_ACCEL_SIGMA, K_ACCEL_GATE, K_MAG_SIGMA, K_MAG_NORM_GATE,
 K_MAG_DIP_GATE, K_REST_GYRO, K_REST_ACCEL, K_ACCEL_TAU, K_P0_ATTITUDE, K_P0_BIAS, K_DECLINATION, K_GAP,
 K_REST_TIME, K_MAG_RECOVER, K_HARD_IRON, _, _, K_UPDATE_PERIOD, K_RATE_NOISE, K_GYRO_DELAY,
 K_STILL_DEV, K_ACCEL_REJECT, K_ACCEL_RECOVER) = range(26)
_N_COEF = 26

# The auxiliary state (aux), by name; a name with a 3 after it is a vector of three slots.
A_T_LAST = 0  # the last sample's time
A_INITIALISED = 1  # 1 once the attitude is initialised
A_GYRO3 = 2  # the last gyro sample (for the rate at the interval's middle)
A_MAG_NORM = 5  # the accepted field's norm and dip (NaN: none yet)
A_MAG_DIP = 6
A_MAG_DISTURBED_S = 7  # seconds the field has been rejected
A_GYRO_LP3 = 8  # the gyro, low-passed for the rest test
A_REST_S = 11  # seconds at rest
A_FORCE_NED3 = 12  # the specific force in NED, low-passed with tau_a
A_SINCE_UPDATE_S = 15  # seconds since the last measurement update
A_BRIDGED_S = 16  # seconds bridged over gaps
A_FORCE_LP3 = 17  # the specific force in the body frame, low-passed for the rest test
A_RATE2_DT = 20  # the integral of |w|^2 dt since the last covariance propagation
A_REACQUIRE = 21  # 1 after a gap until the attitude is taken anew from the sensors
A_FORCE_NED_1ST3 = 22  # the low-pass's first stage (A_FORCE_NED3 is its second)
A_STILL_S = 25  # seconds the specific force has looked like gravity alone (size g, steady)
A_FORCE_SLOW_1ST3 = 26  # the specific force in NED, low-passed with SLOW_TAU times tau_a (two stages)
A_FORCE_SLOW3 = 29
A_ACCEL_REJECTED = 32  # 1 while the low-passed force is rejected (it departs from its slow average)
A_ACCEL_AGREED_S = 33  # seconds the two have agreed again since (the recovery clock)
A_GRAVITY_NORM_S = 34  # seconds the specific force has kept gravity's size (the estimate plays no part)
_N_AUX = 35

REF_TAU_S = 30.0  # the reference field's norm and dip follow accepted samples this slowly
REST_LP_S = 0.5  # low-pass time constant of the rest detector's gyro and accelerometer
CLIP_SIGMA = 3.0  # innovations are clipped at this many standard deviations
STILL_S = 0.5  # the specific force must have looked like gravity alone this long to teach the bias
RESID_MAX = 1.0 * math.pi / 180  # and its direction within this of the predicted vertical
# A force that has kept gravity's size (within accel_still_dev) this long is gravity: it teaches the
# bias and is not rejected, whatever the estimate says. The tests of stillness, of the residual and of
# a sustained acceleration all look at the force through the estimate, so a wrong bias (its tilt
# error turning with the motion) looks like an acceleration to them and would stop its own
# correction for good: on `heading-wrap`, seeds 1 and 6, a z bias learned 1.5 deg/s wrong in the
# first seconds held for the whole run (8.1 and 6.1 deg). Shorter times (20-40 s) also learn from the
# cart's 20-s accelerations of 0.04 g, which keep gravity's size (`cart`: 1.53 deg against 1.46).
GRAVITY_NORM_S = 60.0
SLOW_TAU = 5.0  # the slow average of the force in NED, for sustained accelerations: tau_a times this

_JIT = dict(cache=True, error_model="numpy")
_STEP = dict(_JIT, _nrt=False, fastmath={"contract", "reassoc", "nsz", "arcp"})


@njit(**_JIT)
def _coefficients(theta, fixed, coef):
    """coef from the tunables (theta, TUNABLE order: the first eleven, then the rate noise) and the
    fixed settings (``MekfSettings.fixed_vector``), at the K_ names."""
    for i in range(11):
        coef[i] = theta[i]
    coef[K_RATE_NOISE] = theta[11]
    for i in range(10):
        coef[K_P0_ATTITUDE + i] = fixed[i]
    coef[K_GYRO_DELAY] = fixed[10]
    coef[K_STILL_DEV] = fixed[11]
    coef[K_ACCEL_REJECT] = fixed[12]
    coef[K_ACCEL_RECOVER] = fixed[13]


@njit(**_STEP, inline="always")
def _rot(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


@njit(**_STEP, inline="always")
def _apply(R, v):
    return (R[0][0] * v[0] + R[0][1] * v[1] + R[0][2] * v[2],
            R[1][0] * v[0] + R[1][1] * v[1] + R[1][2] * v[2],
            R[2][0] * v[0] + R[2][1] * v[1] + R[2][2] * v[2])


@njit(**_STEP)
def _acquire(q, P, aux, coef, accel, mag, use_mag):
    """The attitude from this sample's specific force and field (without a field, the heading
    held), its covariance the initial one and not correlated with the bias (the bias's own block
    left as it is); the force's low-pass filters start at this sample."""
    roll, pitch = accel_tilt(accel)
    if use_mag:
        heading = tilt_compensated_heading(mag, roll, pitch, coef[K_DECLINATION])[0]
    else:
        heading = q_to_euler((q[0], q[1], q[2], q[3]))[2]
    e = euler_to_q(roll, pitch, heading)
    for k in range(4):
        q[k] = e[k]
    for i in range(3):
        for j in range(6):
            P[i, j] = 0.0
            P[j, i] = 0.0
        P[i, i] = coef[K_P0_ATTITUDE] ** 2
    f = _apply(_rot(q), accel)
    for i in range(3):
        aux[A_FORCE_LP3 + i] = accel[i]
        aux[A_FORCE_NED3 + i] = f[i]
        aux[A_FORCE_NED_1ST3 + i] = f[i]
        aux[A_FORCE_SLOW3 + i] = f[i]
        aux[A_FORCE_SLOW_1ST3 + i] = f[i]
    aux[A_ACCEL_REJECTED] = 0.0
    aux[A_ACCEL_AGREED_S] = 0.0
    aux[A_REACQUIRE] = 0.0
    aux[A_STILL_S] = 0.0  # the force's low-pass starts here: no history of stillness yet
    aux[A_GRAVITY_NORM_S] = 0.0


@njit(**_STEP)
def _initialise(q, P, aux, coef, gyro, accel, mag, use_mag):
    """The first usable sample: the attitude (``_acquire``; heading 0 without a field), the bias's
    covariance the initial one, the gyro's low-pass filter started."""
    for i in range(3):
        for j in range(3):
            P[3 + i, 3 + j] = 0.0
        P[3 + i, 3 + i] = coef[K_P0_BIAS] ** 2
        aux[A_GYRO3 + i] = gyro[i]
        aux[A_GYRO_LP3 + i] = gyro[i]
    _acquire(q, P, aux, coef, accel, mag, use_mag)
    aux[A_INITIALISED] = 1.0


@njit(**_STEP)
def _predict(q, w0, w1, w2, dt):
    """The mean over one sample: the exact rotation (the bias is held)."""
    dq = q_from_rotvec(w0 * dt, w1 * dt, w2 * dt)
    n = q_normalise(q_mul((q[0], q[1], q[2], q[3]), dq))
    for k in range(4):
        q[k] = n[k]


@njit(**_STEP)
def _propagate(P, S, R, coef, dt, w2dt):
    """The covariance over dt, the time since its last propagation (the update period), with the
    attitude R at its end; w2dt: the integral of |w|^2 over dt, for the rate's share of the noise
    (the gyro's scale factor and cross-axis errors grow with the rate)."""
    e = math.exp(-dt / coef[K_BIAS_TAU])
    # A = R P_bb (S[0:3, 0:3]), C = R P_ba (S[3:6, 0:3])
    for i in range(3):
        for j in range(3):
            S[i, j] = R[i][0] * P[3, 3 + j] + R[i][1] * P[4, 3 + j] + R[i][2] * P[5, 3 + j]
            S[3 + i, j] = R[i][0] * P[3, j] + R[i][1] * P[4, j] + R[i][2] * P[5, j]
    qa = coef[K_GYRO_NOISE] * coef[K_GYRO_NOISE] * dt + coef[K_RATE_NOISE] * coef[K_RATE_NOISE] * w2dt
    for i in range(3):
        for j in range(i, 3):
            rpr = S[i, 0] * R[j][0] + S[i, 1] * R[j][1] + S[i, 2] * R[j][2]
            v = P[i, j] - dt * (S[3 + i, j] + S[3 + j, i]) + dt * dt * rpr
            if i == j:
                v += qa
            P[i, j] = v
            P[j, i] = v
    for i in range(3):
        for j in range(3):
            v = (P[i, 3 + j] - dt * S[i, j]) * e
            P[i, 3 + j] = v
            P[3 + j, i] = v
    qb = coef[K_BIAS_SIGMA] * coef[K_BIAS_SIGMA] * (1.0 - e * e)
    for i in range(3):
        for j in range(3):
            P[3 + i, 3 + j] *= e * e
        P[3 + i, 3 + i] += qb


@njit(**_STEP, inline="always")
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


@njit(**_STEP)
def _scalar_update(x, P, S, idx, sign, y, r, bias_gain, diag):
    """Measurement y of sign * x[idx] with variance r (a unit row of H): x and P updated, the
    innovation clipped (``_clipped``). bias_gain False keeps the bias out of it (the gain's bias
    rows zeroed, Joseph form since that gain is not the optimal one): a tilt measurement that may
    be a sustained acceleration must not teach the bias, which would carry the error on after the
    acceleration ends."""
    s = P[idx, idx] + r
    innov = _clipped(y - sign * x[idx], s, diag)
    for i in range(6):  # S[6]: the gain, S[7]: the row H P
        S[6, i] = sign * P[i, idx] / s
        S[7, i] = sign * P[idx, i]
    if not bias_gain:
        for i in range(3, 6):
            S[6, i] = 0.0
    for i in range(6):
        x[i] += S[6, i] * innov
    for i in range(6):  # P - k (h P) - (h P)^T k^T + s k k^T (= P - k (h P) for the optimal gain)
        for j in range(i, 6):
            v = P[i, j] - S[6, i] * S[7, j]
            if not bias_gain:
                v += s * S[6, i] * S[6, j] - S[7, i] * S[6, j]
            P[i, j] = v
            P[j, i] = v
    return innov


@njit(**_STEP)
def _heading_row_update(x, P, S, h0, h1, y, r, counts, diag):
    """The field's heading as a measurement of H x with H = [h0, h1, 1, 0, 0, 0]: the heading
    error plus the share of the tilt error the field's dip turns into heading (h0, h1 =
    -tan(dip) along the field's horizontal direction). Only the gain's heading row is kept
    (Joseph form, since that gain is not the optimal one): the magnetometer moves nothing but the
    heading, neither the tilt nor the bias (a bias learned from a disturbed field would tilt the
    estimate later); but its innovation and its weight count the tilt's uncertainty: a steep
    field seen through an uncertain tilt is a poor heading. Clipped like the others."""
    for i in range(6):  # S[7]: the row H P
        S[7, i] = h0 * P[0, i] + h1 * P[1, i] + P[2, i]
    s = h0 * S[7, 0] + h1 * S[7, 1] + S[7, 2] + r
    raw = y - (h0 * x[0] + h1 * x[1] + x[2])
    if raw * raw > CLIP_SIGMA ** 2 * s:
        counts[C_MAG_CLIPPED] += 1  # an outlier: clipped
    innov = _clipped(raw, s, diag)
    k = S[7, 2] / s
    x[2] += k * innov
    for j in range(6):  # (I - k H) P (I - k H)^T + k r k^T with k nonzero in row 2 only: row and
        v = P[2, j] - k * S[7, j]  # column 2 less k (H P), and the corner less it twice, plus s k^2
        P[2, j] = v
        P[j, 2] = v
    P[2, 2] += s * k * k - k * S[7, 2]
    return innov


# --- one sample, in named parts ------------------------------------------------------------------

@njit(**_STEP, inline="always")
def _record_update(S, P, R, du, coef):
    """For the smoother, in S's rows 8-15: the predicted covariance (8-13), the attitude's rotation
    matrix at the update (row 14: its first two rows, row 15: its third), the interval since the
    last update and the bias's decay over it (row 15, columns 3 and 4)."""
    for i in range(6):
        for j in range(6):
            S[8 + i, j] = P[i, j]
    for i in range(3):
        for j in range(3):
            S[14 + i // 2, 3 * (i % 2) + j] = R[i][j]
    S[15, 3] = du
    S[15, 4] = math.exp(-du / coef[K_BIAS_TAU])


@njit(**_STEP, inline="always")
def _time_step(P, aux, counts, coef, t):
    """The interval since the last sample, or -1 (a time that does not increase: the sample is
    skipped); a gap longer than gap_s is bridged (the caller integrates no rate over it, and the
    attitude is taken anew from the sensors at the first usable sample after it)."""
    dt = t - aux[A_T_LAST]
    if not dt > 0.0:
        counts[C_TIME_NOT_INCREASING] += 1
        return -1.0, False
    aux[A_T_LAST] = t
    if dt > coef[K_GAP]:  # a gap: no integration over the unknown interval
        counts[C_GAPS_BRIDGED] += 1
        aux[A_BRIDGED_S] += dt
        for i in range(3):
            P[i, i] += coef[K_P0_ATTITUDE] ** 2
        aux[A_REST_S] = 0.0
        aux[A_STILL_S] = 0.0
        aux[A_GRAVITY_NORM_S] = 0.0
        aux[A_REACQUIRE] = 1.0
        return dt, True
    return dt, False


@njit(**_STEP, inline="always")
def _mean_propagation(q, b, aux, coef, gyro, dt, bridged):
    """The attitude over dt with the rate at the interval's middle less the bias (none over a
    gap). A sample lags the rate by the sensor's group delay d (its low-pass filter), so the
    middle of the interval before it, dt / 2 earlier, is at d - dt / 2 after the sample's instant:
    the rate there is interpolated (extrapolated beyond d = dt / 2) from this sample and the last
    one, w = w_k + (d / dt - 1/2) (w_k - w_k-1): the trapezoid for point samples (d = 0), this
    sample held over the interval for d = dt / 2."""
    if bridged:
        _predict(q, 0.0, 0.0, 0.0, dt)
    else:
        c = coef[K_GYRO_DELAY] / dt - 0.5
        w0 = gyro[0] + c * (gyro[0] - aux[A_GYRO3]) - b[0]
        w1 = gyro[1] + c * (gyro[1] - aux[A_GYRO3 + 1]) - b[1]
        w2 = gyro[2] + c * (gyro[2] - aux[A_GYRO3 + 2]) - b[2]
        _predict(q, w0, w1, w2, dt)
        aux[A_RATE2_DT] += (w0 * w0 + w1 * w1 + w2 * w2) * dt  # the rate squared over time, for its noise
    for i in range(3):
        aux[A_GYRO3 + i] = gyro[i]


@njit(**_STEP, inline="always")
def _rest_detection(b, P, aux, coef, dt, gyro, accel, tilt_ok):
    """The rest clock: the low-passed gyro less the bias within the threshold (widened by twice the
    bias's own uncertainty, at most doubled: a turning board is never at rest), and a specific
    force of g's size that stays with its low-passed value (no vibration, no tilting)."""
    a_lp = min(1.0, dt / REST_LP_S)
    for i in range(3):
        aux[A_GYRO_LP3 + i] += a_lp * (gyro[i] - aux[A_GYRO_LP3 + i])
    rest = False
    if tilt_ok:
        dev = 0.0
        for i in range(3):
            aux[A_FORCE_LP3 + i] += a_lp * (accel[i] - aux[A_FORCE_LP3 + i])
            dev += (accel[i] - aux[A_FORCE_LP3 + i]) ** 2
        fn = math.sqrt(aux[A_FORCE_LP3] ** 2 + aux[A_FORCE_LP3 + 1] ** 2 + aux[A_FORCE_LP3 + 2] ** 2)
        w = math.sqrt((aux[A_GYRO_LP3] - b[0]) ** 2 + (aux[A_GYRO_LP3 + 1] - b[1]) ** 2
                      + (aux[A_GYRO_LP3 + 2] - b[2]) ** 2)
        widen = min(2.0 * math.sqrt(max(P[3, 3], P[4, 4], P[5, 5])), coef[K_REST_GYRO])
        rest = (w < coef[K_REST_GYRO] + widen and math.sqrt(dev) < coef[K_REST_ACCEL] * G
                and abs(fn / G - 1.0) < coef[K_REST_ACCEL])
    if rest:
        aux[A_REST_S] += dt
    else:
        aux[A_REST_S] = 0.0


@njit(**_STEP, inline="always")
def _low_pass2(aux, first, second, a, f):
    """Two first-order stages (gain a each, a = 2 dt / tau: tau / 2 apiece) of the vector f, at the
    aux slots first and second."""
    for i in range(3):
        aux[first + i] += a * (f[i] - aux[first + i])
        aux[second + i] += a * (aux[first + i] - aux[second + i])


@njit(**_STEP, inline="always")
def _still(aux, coef, f, dt):
    """The clock of a specific force that looks like gravity alone: f (in NED) within
    ``accel_still_dev`` of g in size and of its low-passed value (no acceleration, steady or
    changing)."""
    dev = math.sqrt((f[0] - aux[A_FORCE_NED3]) ** 2 + (f[1] - aux[A_FORCE_NED3 + 1]) ** 2
                    + (f[2] - aux[A_FORCE_NED3 + 2]) ** 2)
    fn = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
    if dev < coef[K_STILL_DEV] * G and abs(fn / G - 1.0) < coef[K_STILL_DEV]:
        aux[A_STILL_S] += dt
    else:
        aux[A_STILL_S] = 0.0
    if abs(fn / G - 1.0) < coef[K_STILL_DEV]:
        aux[A_GRAVITY_NORM_S] += dt
    else:
        aux[A_GRAVITY_NORM_S] = 0.0


@njit(**_STEP, inline="always")
def _gravity_update(x, P, S, aux, counts, coef, diag, du):
    """The direction of the low-passed specific force in NED as gravity's (two scalar updates):
    noisier as its norm departs from g, skipped beyond the gate. It teaches the bias only where the
    force has looked like gravity alone for STILL_S (``_still``) and agrees with the predicted
    vertical within RESID_MAX: a car's seconds-long acceleration or turn tilts the low-passed
    force, and a bias learned from that tilt would turn the heading and the tilt long after (on
    `vehicle`, 28 deg/s of bias about the vertical).

    A sustained acceleration: where the low-passed force's direction departs from its slow average
    (SLOW_TAU times longer) by more than accel_reject_rad, the low-passed force is rejected until
    the two have agreed again for accel_recover_s. While it is rejected the bias is kept out, and
    of the two averages the one nearer the predicted vertical is the measurement: in a car's turn
    the slow one (a few seconds of acceleration tilt the low-passed force by 10-20 degrees, their
    slow average by 5-9), after a long push has ended the low-passed one (the slow average still
    remembers the push). Over a few seconds a hand-held board's accelerations average out and the
    two agree (BROAD's trials: within 4 degrees), so nothing is rejected. The test, and the
    recovery clock, run only where the low-passed force passes the norm gate. Both averages are in NED
    and turn with the frame's corrections, so the test does not depend on the estimate's own tilt
    (a residual against the predicted vertical would: the estimate follows the accelerometer and
    so hides a slow acceleration from such a test). The estimate's error still turns both averages
    alike only while it holds still: a wrong bias's tilt error turns with the motion and parts
    them, as the stillness and the residual tests see it too; so a force that has kept gravity's
    size for GRAVITY_NORM_S is gravity, teaches the bias and is not rejected."""
    ln = math.sqrt(aux[A_FORCE_NED3] ** 2 + aux[A_FORCE_NED3 + 1] ** 2 + aux[A_FORCE_NED3 + 2] ** 2)
    d = abs(ln / G - 1.0)
    if not (d <= coef[K_ACCEL_GATE] and ln > 0.0):
        counts[C_ACCEL_SKIPPED] += 1
        return 0
    ax, ay = aux[A_FORCE_NED3] / ln, aux[A_FORCE_NED3 + 1] / ln
    gravity = aux[A_GRAVITY_NORM_S] >= GRAVITY_NORM_S
    learn = gravity or (aux[A_STILL_S] >= STILL_S and ax * ax + ay * ay < RESID_MAX ** 2)
    ls = math.sqrt(aux[A_FORCE_SLOW3] ** 2 + aux[A_FORCE_SLOW3 + 1] ** 2 + aux[A_FORCE_SLOW3 + 2] ** 2)
    apart = 0.0  # the chord between the two averages' directions (the angle, for small ones)
    for i in range(3):
        apart += (aux[A_FORCE_NED3 + i] / ln - aux[A_FORCE_SLOW3 + i] / ls) ** 2
    if gravity:
        aux[A_ACCEL_REJECTED] = 0.0
    elif not apart <= coef[K_ACCEL_REJECT] ** 2:  # (a slow average of norm 0 gives NaN: rejected)
        aux[A_ACCEL_REJECTED] = 1.0
        aux[A_ACCEL_AGREED_S] = 0.0
    elif aux[A_ACCEL_REJECTED] != 0.0:
        aux[A_ACCEL_AGREED_S] += du
        if aux[A_ACCEL_AGREED_S] >= coef[K_ACCEL_RECOVER]:  # taken back
            aux[A_ACCEL_REJECTED] = 0.0
    if aux[A_ACCEL_REJECTED] != 0.0:
        counts[C_ACCEL_REJECTED] += 1
        learn = False
        sx, sy = aux[A_FORCE_SLOW3] / ls, aux[A_FORCE_SLOW3 + 1] / ls
        if sx * sx + sy * sy < ax * ax + ay * ay:  # the slow average stands in
            ax, ay, d = sx, sy, abs(ls / G - 1.0)
    r = coef[K_ACCEL_SIGMA] * coef[K_ACCEL_SIGMA] * (1.0 + (d / coef[K_ACCEL_GATE]) ** 2)
    diag[2] = _scalar_update(x, P, S, 1, 1.0, ax, r, learn, diag)
    diag[3] = _scalar_update(x, P, S, 0, -1.0, ay, r, learn, diag)
    counts[C_ACCEL_UPDATES] += 1
    if not learn:
        counts[C_ACCEL_BIAS_PROTECTED] += 1
    return ACCEL_UPDATE


@njit(**_STEP, inline="always")
def _heading_update(x, P, S, aux, counts, coef, diag, R, mag, du):
    """The field's heading in NED against the declination (heading-only gain), unless its norm or
    dip departs from the reference ones beyond their gates; after mag_recover_s of rejections the
    current field becomes the reference."""
    mx, my, mz = _apply(R, mag)
    h = math.sqrt(mx * mx + my * my)
    norm = math.sqrt(h * h + mz * mz)
    dip = math.atan2(mz, h)
    if not aux[A_MAG_NORM] == aux[A_MAG_NORM]:  # no reference yet
        aux[A_MAG_NORM], aux[A_MAG_DIP] = norm, dip
    rejected = False
    dn = abs(norm / aux[A_MAG_NORM] - 1.0) / coef[K_MAG_NORM_GATE]
    dd = abs(dip - aux[A_MAG_DIP]) / coef[K_MAG_DIP_GATE]
    if dn > 1.0:
        rejected = True
        counts[C_MAG_REJECTED_NORM] += 1
    elif dd > 1.0:
        rejected = True
        counts[C_MAG_REJECTED_DIP] += 1
    if rejected:
        aux[A_MAG_DISTURBED_S] += du
        if aux[A_MAG_DISTURBED_S] > coef[K_MAG_RECOVER]:  # a lasting change of the field: adopt it
            aux[A_MAG_NORM], aux[A_MAG_DIP], aux[A_MAG_DISTURBED_S] = norm, dip, 0.0
            counts[C_MAG_REFERENCE_RESET] += 1
            rejected = False
    if rejected:
        return MAG_REJECTED
    if not h > 1e-3 * norm:
        return 0
    y = wrap_pi(coef[K_DECLINATION] - math.atan2(my, mx))
    r = (coef[K_MAG_SIGMA] * norm / h) ** 2 * (1.0 + dn * dn + dd * dd)  # less weight as it departs
    tan_dip = mz / h
    diag[4] = _heading_row_update(x, P, S, -tan_dip * mx / h, -tan_dip * my / h, y, r, counts, diag)
    counts[C_MAG_UPDATES] += 1
    aux[A_MAG_DISTURBED_S] = 0.0
    f = min(1.0, du / REF_TAU_S)
    aux[A_MAG_NORM] += f * (norm - aux[A_MAG_NORM])
    aux[A_MAG_DIP] += f * (dip - aux[A_MAG_DIP])
    return MAG_UPDATE


@njit(**_STEP, inline="always")
def _rest_update(x, b, P, S, aux, counts, coef, diag):
    """After rest_time_s at rest, the low-passed gyro as a measurement of the bias (three scalar
    updates)."""
    if aux[A_REST_S] < coef[K_REST_TIME]:
        return 0
    r = coef[K_GYRO_NOISE] * coef[K_GYRO_NOISE] / (2.0 * REST_LP_S)
    for i in range(3):
        _scalar_update(x, P, S, 3 + i, 1.0, aux[A_GYRO_LP3 + i] - b[i], r, True, diag)
    counts[C_REST_UPDATES] += 1
    return REST


@njit(**_STEP, inline="always")
def _fold(q, b, x, aux):
    """The error state into q and b (the low-passed force turns with the frame)."""
    dq = q_from_rotvec(x[0], x[1], x[2])
    n = q_normalise(q_mul(dq, (q[0], q[1], q[2], q[3])))
    for k in range(4):
        q[k] = n[k]
    for at in (A_FORCE_NED3, A_FORCE_NED_1ST3, A_FORCE_SLOW3, A_FORCE_SLOW_1ST3):
        v = q_rotate(dq, (aux[at], aux[at + 1], aux[at + 2]))
        for i in range(3):
            aux[at + i] = v[i]
    for i in range(3):
        b[i] += x[3 + i]


@njit(**_STEP)
def _step(q, b, P, x, S, aux, counts, coef, diag, t, gyro, accel, mag, tilt_ok, mag_ok, record=False):
    """One sample: the time step, the mean's propagation and the rest test on every sample; at most
    every update_period_s the covariance's propagation and the gravity, heading and rest updates,
    then the error state folded in (x keeps it). Returns the status bits (host.ahrs.estimate).
    record: keep what the smoother needs of an update in S (``_record_update``)."""
    counts[C_SAMPLES] += 1
    for k in range(N_DIAG):
        diag[k] = 0.0
    diag[0] = np.nan  # no update (yet)
    if not (math.isfinite(gyro[0]) and math.isfinite(gyro[1]) and math.isfinite(gyro[2])):
        counts[C_GYRO_NOT_FINITE] += 1
        return SKIPPED
    if aux[A_INITIALISED] == 0.0:
        if not tilt_ok:
            counts[C_BEFORE_INITIALISATION] += 1
            return 0
        _initialise(q, P, aux, coef, gyro, accel, mag, mag_ok)
        aux[A_T_LAST] = t
        return INITIALISED
    dt, bridged = _time_step(P, aux, counts, coef, t)
    if dt < 0.0:
        return SKIPPED
    _mean_propagation(q, b, aux, coef, gyro, dt, bridged)
    if aux[A_REACQUIRE] != 0.0 and tilt_ok:
        _acquire(q, P, aux, coef, accel, mag, mag_ok)  # after a gap: the board may have turned unseen
    counts[C_PREDICTED] += 1
    status = PREDICTED | (BRIDGED if bridged else 0)
    for i in range(6):
        x[i] = 0.0
    R = _rot(q)
    _rest_detection(b, P, aux, coef, dt, gyro, accel, tilt_ok)
    if tilt_ok:  # the specific force in NED, low-passed: linear accelerations average out
        f = _apply(R, accel)
        _low_pass2(aux, A_FORCE_NED_1ST3, A_FORCE_NED3, min(1.0, 2.0 * dt / coef[K_ACCEL_TAU]), f)
        _low_pass2(aux, A_FORCE_SLOW_1ST3, A_FORCE_SLOW3, min(1.0, 2.0 * dt / (SLOW_TAU * coef[K_ACCEL_TAU])), f)
        _still(aux, coef, f, dt)

    aux[A_SINCE_UPDATE_S] += dt  # the updates at most every update_period_s
    if aux[A_SINCE_UPDATE_S] < coef[K_UPDATE_PERIOD]:
        return status
    du = aux[A_SINCE_UPDATE_S]
    aux[A_SINCE_UPDATE_S] = 0.0
    _propagate(P, S, R, coef, du, aux[A_RATE2_DT])
    aux[A_RATE2_DT] = 0.0
    if record:
        _record_update(S, P, R, du, coef)
    diag[0] = 0.0
    if tilt_ok:
        status |= _gravity_update(x, P, S, aux, counts, coef, diag, du)
    if mag_ok:
        status |= _heading_update(x, P, S, aux, counts, coef, diag, R, mag, du)
    status |= _rest_update(x, b, P, S, aux, counts, coef, diag)
    if diag[1] > 0.0:
        _fold(q, b, x, aux)
    else:
        diag[0] = np.nan
    return status


@njit(**_JIT)
def _new_state():
    """q, b, P, x (error state), S (scratch, and the smoother's record), aux, counts, diag of one
    filter."""
    aux = np.zeros(_N_AUX)
    aux[A_MAG_NORM] = np.nan
    aux[A_MAG_DIP] = np.nan
    return (np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), np.zeros((6, 6)), np.zeros(6),
            np.zeros((16, 6)), aux, np.zeros(_N_COUNT, np.int64), np.zeros(N_DIAG))


@njit(**_STEP, inline="always")
def _sample(i, t, gyro, accel, mag, flags):
    return (t[i], (gyro[i, 0], gyro[i, 1], gyro[i, 2]), (accel[i, 0], accel[i, 1], accel[i, 2]),
            (mag[i, 0], mag[i, 1], mag[i, 2]), (flags[i] & TILT) != 0, (flags[i] & HEADING) != 0)


@njit(**_STEP, inline="always")
def _outputs(i, q, b, P, aux, diag, q_out, bias_out, pdiag_out, diag_out):
    """Sample i's row of a batch run's outputs (NaN before the filter starts)."""
    ok = aux[A_INITIALISED] != 0.0
    for k in range(N_DIAG):
        diag_out[i, k] = diag[k]
    for k in range(4):
        q_out[i, k] = q[k] if ok else np.nan
    for k in range(3):
        bias_out[i, k] = b[k] if ok else np.nan
    for k in range(6):
        pdiag_out[i, k] = P[k, k] if ok else np.nan


@njit(**_STEP)
def _run_loop(q, b, P, x, S, aux, counts, coef, diag, t, gyro, accel, mag, flags, q_out, bias_out,
              pdiag_out, diag_out, status_out):
    for i in range(t.size):
        ti, g, a, m, tilt, head = _sample(i, t, gyro, accel, mag, flags)
        status_out[i] = _step(q, b, P, x, S, aux, counts, coef, diag, ti, g, a, m, tilt, head)
        _outputs(i, q, b, P, aux, diag, q_out, bias_out, pdiag_out, diag_out)


@njit(**_JIT)
def _run(coef, t, gyro, accel, mag, flags, q_out, bias_out, pdiag_out, diag_out, status_out):
    q, b, P, x, S, aux, counts, diag = _new_state()
    _run_loop(q, b, P, x, S, aux, counts, coef, diag, t, gyro, accel, mag, flags, q_out, bias_out,
              pdiag_out, diag_out, status_out)
    return counts, aux[A_BRIDGED_S]


@njit(**_STEP)
def _rts_gain(pf, pp, R, du, dec, W):
    """The smoother's gain C = P_j F^T P_{j+1|j}^-1 into W[1] (W: four 6 x 6 work matrices),
    with F = [[I, -du R], [0, dec I]] and P_{j+1|j} by its Cholesky factor (positive definite)."""
    FP, C, L = W[0], W[1], W[2]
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
    for col in range(6):  # pp X = FP, column by column; C = X^T
        for r in range(6):
            acc = FP[r, col]
            for m in range(r):
                acc -= L[r, m] * C[col, m]
            C[col, r] = acc / L[r, r]
        for r in range(5, -1, -1):
            acc = C[col, r]
            for m in range(r + 1, 6):
                acc -= L[m, r] * C[col, m]
            C[col, r] = acc / L[r, r]


@njit(**_JIT)
def _smooth(coef, t, gyro, accel, mag, flags, q_out, bias_out, pdiag_out, diag_out, status_out):
    """The filter forward over the samples (as ``_run``), each update recorded, then the
    Rauch-Tung-Striebel pass backward over the updates: the smoothed error state at update j is
    C_j (e_{j+1} + d_{j+1}), with C_j = P_j F_{j+1}^T P_{j+1|j}^-1, d the correction the filter
    made at an update and F the error state's transition between updates ([[I, -du R], [0, e I]]);
    the covariance P^s_j = P_j + C_j (P^s_{j+1} - P_{j+1|j}) C_j^T. Each sample's filtered
    attitude and bias then take the correction of the update before it, carried to the sample
    (the attitude error grows by -dt R db). pdiag_out: the smoothed covariance's diagonal."""
    n = t.size
    q, b, P, x, S, aux, counts, diag = _new_state()
    # each update takes update_period_s of the recording at least: 0.6 KB of record per update
    most = min(n, int((np.max(t) - np.min(t)) / coef[K_UPDATE_PERIOD]) + 2) if n else 0
    at = np.empty(most, np.int64)  # the sample of each update
    p_pred = np.empty((most, 6, 6))
    p_filt = np.empty((most, 6, 6))
    rot = np.empty((most, 3, 3))
    interval = np.empty((most, 2))  # du, the bias's decay
    made = np.empty((most, 6))  # the correction folded in
    k = 0
    for i in range(n):
        ti, g, a, m, tilt, head = _sample(i, t, gyro, accel, mag, flags)
        status = _step(q, b, P, x, S, aux, counts, coef, diag, ti, g, a, m, tilt, head, True)
        status_out[i] = status
        _outputs(i, q, b, P, aux, diag, q_out, bias_out, pdiag_out, diag_out)
        if status & PREDICTED and aux[A_SINCE_UPDATE_S] == 0.0 and k < most:  # propagated: the record
            at[k] = i
            for r in range(6):
                for c in range(6):
                    p_pred[k, r, c] = S[8 + r, c]
                    p_filt[k, r, c] = P[r, c]
                made[k, r] = x[r]
            for r in range(3):
                for c in range(3):
                    rot[k, r, c] = S[14 + r // 2, 3 * (r % 2) + c]
            interval[k, 0] = S[15, 3]
            interval[k, 1] = S[15, 4]
            k += 1
    if k == 0:
        return counts, aux[A_BRIDGED_S]
    e = np.zeros(6)
    v = np.zeros(6)
    ps = p_filt[k - 1].copy()
    corr = np.zeros((k, 6))
    sdiag = np.empty((k, 6))
    for c in range(6):
        sdiag[k - 1, c] = ps[c, c]
    W = np.empty((4, 6, 6))  # F P_j, then C (C^T solved in place), L, C D
    for j in range(k - 2, -1, -1):
        _rts_gain(p_filt[j], p_pred[j + 1], rot[j + 1], interval[j + 1, 0], interval[j + 1, 1], W)
        C = W[1]
        for r in range(6):
            v[r] = e[r] + made[j + 1, r]
        for r in range(6):
            acc = 0.0
            for c in range(6):
                acc += C[r, c] * v[c]
            e[r] = acc
        # P^s_j = P_j + C (P^s_{j+1} - P_{j+1|j}) C^T
        CD = W[3]
        for r in range(6):
            for c in range(6):
                acc = 0.0
                for m_ in range(6):
                    acc += C[r, m_] * (ps[m_, c] - p_pred[j + 1, m_, c])
                CD[r, c] = acc
        for r in range(6):
            for c in range(r, 6):
                acc = p_filt[j, r, c]
                for m_ in range(6):
                    acc += CD[r, m_] * C[c, m_]
                ps[r, c] = acc
                ps[c, r] = acc
        for c in range(6):
            corr[j, c] = e[c]
            sdiag[j, c] = ps[c, c]
    j = -1
    for i in range(n):
        while j + 1 < k and at[j + 1] <= i:
            j += 1
        if j < 0 or not q_out[i, 0] == q_out[i, 0]:
            continue
        qi = (q_out[i, 0], q_out[i, 1], q_out[i, 2], q_out[i, 3])
        R = _rot(qi)
        dt = t[i] - t[at[j]]
        db = (corr[j, 3], corr[j, 4], corr[j, 5])
        rdb = _apply(R, db)
        dq = q_from_rotvec(corr[j, 0] - dt * rdb[0], corr[j, 1] - dt * rdb[1], corr[j, 2] - dt * rdb[2])
        qs = q_normalise(q_mul(dq, qi))
        for c in range(4):
            q_out[i, c] = qs[c]
        for c in range(3):
            bias_out[i, c] += db[c]
        for c in range(6):
            pdiag_out[i, c] = sdiag[j, c]
    return counts, aux[A_BRIDGED_S]


@njit(**_STEP)
def _score(q, b, P, x, S, aux, counts, coef, diag, t, gyro, accel, mag, flags, q_ref, euler_ref, mask,
           which, sums):
    for i in range(t.size):
        ti, g, a, m, tilt, head = _sample(i, t, gyro, accel, mag, flags)
        _step(q, b, P, x, S, aux, counts, coef, diag, ti, g, a, m, tilt, head)
        if which & LIKELIHOOD and diag[0] == diag[0]:
            sums[7] += diag[0] + diag[5]
            sums[8] += diag[1]
        if mask[i] and aux[A_INITIALISED] != 0.0 and which & BOTH:
            accumulate_errors(sums, (q[0], q[1], q[2], q[3]), i, q_ref, euler_ref, which)


@njit(**_JIT, parallel=True)
def _evaluate(thetas, fixed, t, gyro, accel, mag, flags, q_ref, euler_ref, mask, which, out):
    for k in prange(thetas.shape[0]):
        coef = np.empty(_N_COEF)
        _coefficients(thetas[k], fixed, coef)
        q, b, P, x, S, aux, counts, diag = _new_state()
        sums = np.zeros(N_SUMS)
        _score(q, b, P, x, S, aux, counts, coef, diag, t, gyro, accel, mag, flags, q_ref, euler_ref, mask,
               which, sums)
        for e in range(N_SUMS):
            out[k, e] = sums[e]
        if not which & THESIS:
            out[k, 0] = out[k, 1] = out[k, 2] = np.nan
        if not which & BROAD:
            out[k, 3] = out[k, 4] = out[k, 5] = np.nan


@njit(**_JIT)
def _step_raw(q, b, P, x, S, aux, counts, coef, diag, t, gyro, accel, mag, mag_fresh):
    """One raw sample (the live path): usability as ``measure`` judges it, less the hard iron."""
    m = (mag[0] - coef[K_HARD_IRON], mag[1] - coef[K_HARD_IRON + 1], mag[2] - coef[K_HARD_IRON + 2])
    f, _, _, _ = measure((accel[0], accel[1], accel[2]), m, mag_fresh, 0.0)
    return _step(q, b, P, x, S, aux, counts, coef, diag, t, (gyro[0], gyro[1], gyro[2]),
                 (accel[0], accel[1], accel[2]), m, (f & TILT) != 0, (f & HEADING) != 0)


# --- the Python API -----------------------------------------------------------------------------


def coefficients(settings: MekfSettings) -> np.ndarray:
    coef = np.empty(_N_COEF)
    _coefficients(settings.tunable_vector(), settings.fixed_vector(), coef)
    return coef


class Online(OnlineFilter):
    """The MEKF one sample at a time (live use). Same compiled maths as ``run``."""

    name = "mekf"
    COUNTERS = COUNTERS

    def __init__(self, settings: MekfSettings = MekfSettings()):
        self.settings = settings
        self._coef = coefficients(settings)
        self._state = _new_state()

    def _raw(self, t, gyro, accel, mag, fresh):
        q, b, P, x, S, aux, counts, diag = self._state
        return _step_raw(q, b, P, x, S, aux, counts, self._coef, diag, t, gyro, accel, mag, fresh)

    def _initialised(self) -> bool:
        return self._state[5][A_INITIALISED] != 0.0

    def _now(self):
        q, b, P, _, _, _, _, diag = self._state
        return q, b, P, diag

    def _counts(self):
        return self._state[6]


def updates_line(c: dict) -> str:
    """What the filter made of the measurements, from its counters (razor-ahrs prints it)."""
    return (f"accelerometer {c['accel_updates']:,} ({c['accel_skipped_motion']:,} skipped in motion, "
            f"{c['accel_rejected']:,} rejected in a sustained acceleration, "
            f"{c['accel_bias_protected']:,} kept from the bias), "
            f"magnetometer {c['mag_updates']:,} (rejected {c['mag_rejected_norm']:,} by norm and "
            f"{c['mag_rejected_dip']:,} by dip, {c['mag_innovation_clipped']:,} clipped, reference adopted "
            f"{c['mag_references_reset']:,} times), rest {c['rest_updates']:,}")


def prepare_for(rec: Recording, settings: MekfSettings) -> Measurements:
    """The recording's measurements with the settings' hard iron (the declination is applied
    inside the filter, but kept with the measurements to check they match)."""
    return prepare(rec, settings.declination_rad or 0.0, settings.mag_hard_iron_gauss)


def _check_prepared(m: Measurements, settings: MekfSettings) -> None:
    if not np.allclose(m.hard_iron_gauss, settings.mag_hard_iron_gauss, rtol=0, atol=1e-12):
        raise ValueError("measurements prepared with another hard iron than the settings have: use "
                         "prepare_for(recording, settings)")


_COMPILE_S: dict = {}


def compile_seconds(kind: str = "run") -> float:
    """Load or compile the filter's machine code for ``run``, ``evaluate`` or ``step`` once per
    process; the seconds it took (0 once done). Timings of the filter exclude it."""
    return compile_once(sys.modules[__name__], kind, _COMPILE_S)


def run(rec: Recording | Measurements, settings: MekfSettings = MekfSettings(), smooth: bool = False) -> Estimate:
    """The filter over a whole recording (or its prepared measurements), diagnostics per sample;
    smooth: forward and then backward (``_smooth``, a Rauch-Tung-Striebel smoother: each attitude
    from every sample of the recording, for analysis after the fact; the NIS, innovations and
    status are the forward pass's, p_diag the smoothed covariance's)."""
    m = rec if isinstance(rec, Measurements) else prepare_for(rec, settings)
    _check_prepared(m, settings)
    compile_seconds("smooth" if smooth else "run")
    coef = coefficients(settings)
    pass_ = _smooth if smooth else _run

    def kernel(*out):
        return pass_(coef, m.t_s, m.gyro, m.accel, m.mag, m.flags, *out)

    return run_filter(Online.name + (" smoother" if smooth else ""), COUNTERS, m, N_DIAG, kernel)


def kernel_sums(m: Measurements, thetas, settings: MekfSettings = MekfSettings(), mask=None,
                which: int = BOTH) -> np.ndarray:
    """Each row of thetas (K, 10: the tunables in SI, TUNABLE order) over m in parallel: (K, N_SUMS)
    as thesis_ekf.kernel_sums (squared errors, samples counted, NIS + log det S, updates)."""
    thetas = kernel_thetas(thetas, TUNABLE, m, which)
    _check_prepared(m, settings)
    compile_seconds("evaluate")
    q_ref, euler_ref, counted = reference(m, mask)
    out = np.empty((thetas.shape[0], N_SUMS))
    _evaluate(thetas, settings.fixed_vector(), m.t_s, m.gyro, m.accel, m.mag, m.flags, q_ref, euler_ref,
              counted, int(which), out)
    return out


def evaluate(m: Measurements, thetas, settings: MekfSettings = MekfSettings(), mask=None,
             which: int = BOTH) -> list[AttitudeErrors]:
    """``kernel_sums`` as one AttitudeErrors per parameter set."""
    return errors_from_sums(kernel_sums(m, thetas, settings, mask, which), m, mask)


Settings = MekfSettings
