"""The open estimators the comparison runs beside ours, each behind one call that takes a
Recording (FRD body, SI) and returns body -> NED quaternions [w, x, y, z], with its frame
conventions handled here and checked in tests/test_others.py against noise-free data:

- VQF (PyPI ``vqf``, 9D, default parameters), online and offline (``offlineVQF``): output
  relative to ENU;
- x-io Fusion (PyPI ``imufusion``): gyro in deg/s, accelerometer in g; the frame is the
  ``convention`` setting, which ``AhrsSettings(convention=...)`` ignores in its constructor, so
  it is set on the object after construction (NED here);
- Madgwick (``ahrs`` package, MARG, its default gain): output relative to NWU (its reference
  gravity is +z, its magnetic reference has no y component).

Only tests and benchmarks import this (the packages are the ``compare`` extra).
"""

from __future__ import annotations

import numpy as np

from host.ahrs.quaternion import ENU_TO_NED, multiply
from protocol.recording import MAG_UNITS

NWU_TO_NED = np.array([0.0, 1.0, 0.0, 0.0])  # 180 deg about north
G = 9.80665


def _mag_ut(rec) -> np.ndarray:
    return rec.mag * MAG_UNITS[rec.mag_unit] * 100.0


def vqf_9d(rec) -> np.ndarray:
    from vqf import VQF

    out = VQF(1.0 / rec.rate_hz).updateBatch(np.ascontiguousarray(rec.gyro), np.ascontiguousarray(rec.accel),
                                              np.ascontiguousarray(_mag_ut(rec)))
    return multiply(np.array(ENU_TO_NED), out["quat9D"])


def vqf_offline_9d(rec) -> np.ndarray:
    """VQF's offline variant (``vqf.offlineVQF``: forward and backward over the whole recording,
    default parameters), the comparison for razor-ahrs --smooth."""
    from vqf import offlineVQF

    out = offlineVQF(np.ascontiguousarray(rec.gyro), np.ascontiguousarray(rec.accel),
                     np.ascontiguousarray(_mag_ut(rec)), 1.0 / rec.rate_hz)
    return multiply(np.array(ENU_TO_NED), out["quat9D"])


FUSION_README = dict(gain=0.5, gyroscope_range=2000.0, acceleration_rejection=10.0,
                     magnetic_rejection=10.0, rejection_timeout_s=5.0)  # Fusion's README example


def fusion(rec, settings: dict | None = None) -> np.ndarray:
    """x-io Fusion with the package's default settings (gain 0.5, rejections off), or those given
    (FUSION_README: the values its README's example uses)."""
    import imufusion

    s = imufusion.AhrsSettings()
    s.convention = imufusion.CONVENTION_NED  # the constructor ignores convention=
    s.sample_rate = float(rec.rate_hz)
    if settings:
        s.gain = settings["gain"]
        s.gyroscope_range = settings["gyroscope_range"]
        s.acceleration_rejection = settings["acceleration_rejection"]
        s.magnetic_rejection = settings["magnetic_rejection"]
        s.rejection_timeout = int(settings["rejection_timeout_s"] * rec.rate_hz)
    ahrs = imufusion.Ahrs()
    ahrs.set_settings(s)
    gyro, accel, mag = np.degrees(rec.gyro), rec.accel / G, _mag_ut(rec)
    q = np.empty((len(rec), 4))
    for i in range(len(rec)):
        ahrs.update(gyro[i], accel[i], mag[i])
        q[i] = ahrs.get_quaternion()
    return q


def madgwick(rec) -> np.ndarray:
    from ahrs.filters import Madgwick

    m = Madgwick(gyr=rec.gyro, acc=rec.accel, mag=_mag_ut(rec), frequency=float(rec.rate_hz))
    return multiply(NWU_TO_NED, m.Q)


ESTIMATORS = {"VQF 9D (defaults)": vqf_9d, "x-io Fusion (package defaults)": fusion,
              "x-io Fusion (README settings)": lambda rec: fusion(rec, FUSION_README),
              "Madgwick (ahrs, default gain)": madgwick}
