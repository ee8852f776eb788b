"""Helpers shared by the tests (a module, not conftest.py, so any test can import it)."""

import os

import numpy as np

from protocol import Recording
from protocol.recording import IMU_FIELDS, MAG_FIELDS

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def make_recording(n=500, rate_hz=100.0, truth=True, seed=0, t0_usec=1_000_000, meta=None):
    """A small synthetic recording (random but finite values) for file round trips."""
    rng = np.random.default_rng(seed)
    t = t0_usec + np.round(np.arange(n) * 1e6 / rate_hz).astype(np.int64)
    fields = np.full(n, IMU_FIELDS, np.uint16)
    fields[1::2] &= ~np.uint16(MAG_FIELDS)  # magnetometer at half rate
    q = None
    if truth:
        q = rng.normal(size=(n, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        q[n // 3:n // 3 + 5] = np.nan  # a truth dropout
    return Recording(time_usec=t, gyro=rng.normal(0, 0.1, (n, 3)),
                     accel=rng.normal(0, 0.1, (n, 3)) + [0, 0, -9.81],
                     mag=rng.normal(0, 0.01, (n, 3)) + [0.2, 0.0, 0.4],
                     temperature=25 + rng.normal(0, 0.1, n), fields_updated=fields, truth_q=q,
                     meta=meta if meta is not None else {"params": {"IMU_ODR_HZ": rate_hz}})


def script(name):
    """The installed console script ``name`` of this environment, as an argv prefix."""
    import sysconfig

    path = os.path.join(sysconfig.get_path("scripts"), name)
    assert os.path.exists(path), f"{name} is not installed: pip install -e '.[test]'"
    return [path]


def ideal_recording(scenario="thesis", duration_s=60.0, rate_hz=100.0, field=None, mag=True,
                    angles=None):
    """Noise-free sensors (inverse kinematics of a firmware_emu scenario, or of constant angles
    (roll, pitch, yaw) in rad) with truth: the oracle for the measurement models and filters."""
    from firmware_emu.motion import SCENARIOS, EarthField, Scenario, kinematics

    field = field or EarthField()
    if angles is not None:
        def const(t, a=angles):
            z = np.zeros_like(t)
            return z + a[0], z + a[1], z + a[2]
        sc = Scenario("constant", "constant attitude", const)
    else:
        sc = SCENARIOS[scenario]
    n = int(round(duration_s * rate_hz))
    t_usec = np.round(np.arange(n) * 1e6 / rate_hz).astype(np.int64)
    k = kinematics(sc, t_usec * 1e-6, field)
    fields = np.full(n, IMU_FIELDS, np.uint16)
    if not mag:
        fields &= ~np.uint16(MAG_FIELDS)
    return Recording(time_usec=t_usec, gyro=k.omega_body, accel=k.specific_force,
                     mag=k.field_body if mag else np.zeros((n, 3)), temperature=np.full(n, 25.0),
                     fields_updated=fields, truth_q=k.q)
