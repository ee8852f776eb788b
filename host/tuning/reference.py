"""A reference attitude without motion capture: the thesis's zero-speed method (section 5.2), or the
MEKF's smoother (``smoother_reference``, razor-tune --reference smoother: every sample's attitude from
the whole recording, forward and backward, at the MEKF's default settings and the recording's site;
good in fast motion too, and independent of the filter being tuned unless that filter is the MEKF,
whose tuning it then pulls towards its defaults). For the zero-speed method the board is turned by
hand while it stays in place (no linear acceleration), and the reference is the attitude from the
accelerometer and magnetometer, smoothed after the fact.

Here the specific force and field vectors are smoothed by a zero-phase Butterworth low-pass
(``scipy.signal.filtfilt``, so the reference does not lag), then turned into roll, pitch and heading by
the filter's own measurement model and into a quaternion. Smoothing the vectors, not the angles,
keeps heading continuous across +-180 degrees. It is a good reference only for slow turns without
translation: fast motion is smoothed away with the noise.
"""

from __future__ import annotations

import numpy as np

from host.ahrs.mekf import MEKF
from host.ahrs.measurement import HEADING, prepare
from protocol.errors import RecordingError
from protocol.recording import MAG_FIELDS, Recording

DEFAULT_CUTOFF_HZ = 1.0


def _smooth(values: np.ndarray, ok: np.ndarray, b, a) -> np.ndarray:
    """Zero-phase low-pass of the rows where ok, over the gaps by linear interpolation."""
    from scipy.signal import filtfilt  # here, not at import: razor-tune's start goes without scipy.signal

    idx = np.flatnonzero(ok)
    filled = np.empty_like(values)
    for k in range(values.shape[1]):
        filled[:, k] = np.interp(np.arange(values.shape[0]), idx, values[idx, k])
    out = filtfilt(b, a, filled, axis=0)
    out[~ok] = np.nan
    return out


def smoothed_reference(rec: Recording, declination_rad: float = 0.0, hard_iron_gauss=(0.0, 0.0, 0.0),
                       cutoff_hz: float = DEFAULT_CUTOFF_HZ) -> np.ndarray:
    """Reference attitudes (N, 4) body -> NED from the smoothed accelerometer and magnetometer
    (NaN where there is no usable heading)."""
    rate = rec.rate_hz
    if not 0 < cutoff_hz < rate / 2:
        raise RecordingError(f"the smoothing cutoff must be between 0 and {rate / 2:g} Hz, not {cutoff_hz:g}")
    acc_ok = np.isfinite(rec.accel).all(axis=1)
    mag_ok = rec.fresh(MAG_FIELDS) & np.isfinite(rec.mag).all(axis=1)
    if acc_ok.sum() < 20 or mag_ok.sum() < 20:
        raise RecordingError("a smoothed reference needs accelerometer and magnetometer samples")
    from scipy.signal import butter  # (see _smooth)

    b, a = butter(2, cutoff_hz, fs=rate)
    smooth = Recording(time_usec=rec.time_usec, gyro=rec.gyro, accel=_smooth(rec.accel, acc_ok, b, a),
                       mag=_smooth(rec.mag, mag_ok, b, a), temperature=rec.temperature,
                       fields_updated=rec.fields_updated, mag_unit=rec.mag_unit)
    m = prepare(smooth, declination_rad, hard_iron_gauss)
    q = m.z4.copy()
    q[(m.flags & HEADING) == 0] = np.nan
    return q


def smoother_reference(rec: Recording, declination_rad: float = 0.0, hard_iron_gauss=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Reference attitudes (N, 4) body -> NED from the MEKF's smoother at its default settings
    (NaN before it starts)."""
    settings = MEKF.Settings(declination_rad=declination_rad, mag_hard_iron_gauss=tuple(hard_iron_gauss))
    est = MEKF.run(rec, settings, smooth=True)
    if not est.heading_measured:
        raise RecordingError("a smoother reference needs magnetometer samples (its heading is free without)")
    return est.q
