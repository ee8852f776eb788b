"""Quaternions and Euler angles, in the conventions of DESIGN.md.

q = [w, x, y, z], Hamilton product, scalar first; q rotates body (FRD) vectors into the navigation
frame (NED): v_ned = q v_body q*. Euler angles are ZYX: heading (yaw) psi, then pitch theta, then
roll phi, so R = Rz(psi) Ry(theta) Rx(phi). Angles in rad.

Each operation is written once, as a compiled scalar function on 4-tuples or length-4 arrays (what
the filters call per sample); the array functions below apply that same function row by row, for
(N, 4) / (N, 3) inputs. ``tests/test_quaternion.py`` checks them against
``scipy.spatial.transform.Rotation``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from host.ahrs.vecmath import asin, atan2, select

# sensor -> ENU to sensor -> NED: NED = c ENU with c the 180 degree turn about (1, 1, 0)/sqrt(2)
# (x_ned = y_enu, y_ned = x_enu, z_ned = -z_enu)
ENU_TO_NED = (0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0)


@njit(cache=True)
def q_mul(a, b):
    """Hamilton product a b of two quaternions [w, x, y, z]; returns a 4-tuple."""
    return (a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
            a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
            a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
            a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0])


@njit(cache=True)
def q_conj(q):
    return (q[0], -q[1], -q[2], -q[3])


@njit(cache=True)
def q_normalise(q):
    """q / |q|, with w >= 0 (q and -q are the same rotation)."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    n = select(q[0] < 0.0, -n, n)
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


@njit(cache=True)
def q_rotate(q, v):
    """The vector v (3) rotated by unit q: q v q*; returns a 3-tuple."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    # v + 2 w (u x v) + 2 u x (u x v), u = (x, y, z)
    tx = 2.0 * (y * v[2] - z * v[1])
    ty = 2.0 * (z * v[0] - x * v[2])
    tz = 2.0 * (x * v[1] - y * v[0])
    return (v[0] + w * tx + y * tz - z * ty,
            v[1] + w * ty + z * tx - x * tz,
            v[2] + w * tz + x * ty - y * tx)


ROTVEC_SERIES_MAX = 0.0025  # |r|^2 below which ``q_from_rotvec`` takes its series (|r| < 0.05 rad)


@njit(cache=True)
def rotvec_series(rx, ry, rz):
    """``q_from_rotvec`` by its series to the sixth order, within 1e-14 of cos / sin for |r|^2 <
    ROTVEC_SERIES_MAX (a gyro sample's rotation): branch-free, so a loop over filters vectorises."""
    a2 = rx * rx + ry * ry + rz * rz
    c = 1.0 - a2 * (1.0 / 8.0 - a2 * (1.0 / 384.0 - a2 / 46080.0))
    s = 0.5 - a2 * (1.0 / 48.0 - a2 * (1.0 / 3840.0 - a2 / 645120.0))
    return _rotvec_quaternion(c, s, rx, ry, rz, a2)


@njit(cache=True, inline="always")
def _rotvec_quaternion(c, s, rx, ry, rz, a2):
    """(cos(|r|/2), sin(|r|/2) r/|r|) from c ~ cos(|r|/2), s ~ sin(|r|/2) / |r|, normalised."""
    n = 1.0 / math.sqrt(c * c + a2 * s * s)
    c, s = c * n, s * n
    return (c, s * rx, s * ry, s * rz)


@njit(cache=True)
def q_from_rotvec(rx, ry, rz):
    """exp of the rotation vector (rx, ry, rz) (rad): the rotation by |r| about r / |r|; below
    0.05 rad ``rotvec_series``. Normalised."""
    a2 = rx * rx + ry * ry + rz * rz
    if a2 < ROTVEC_SERIES_MAX:
        return rotvec_series(rx, ry, rz)
    angle = math.sqrt(a2)
    return _rotvec_quaternion(math.cos(0.5 * angle), math.sin(0.5 * angle) / angle, rx, ry, rz, a2)


@njit(cache=True, error_model="numpy", inline="always")
def q_to_euler(q):
    """ZYX Euler angles (roll, pitch, yaw) of unit q, yaw in (-pi, pi]; pitch clipped to +-pi/2.
    Branch-free (``host.ahrs.vecmath``), so that a loop over filters vectorises."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    roll = atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    pitch = asin(select(s > 1.0, 1.0, select(s < -1.0, -1.0, s)))
    yaw = atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


@njit(cache=True)
def euler_to_q(roll, pitch, yaw):
    """Unit quaternion of ZYX Euler angles (rad); w >= 0 when |angles| are in their usual ranges."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


@njit(cache=True)
def euler_to_q_jacobian(roll, pitch, yaw):
    """d q / d (roll, pitch, yaw) of ``euler_to_q`` as a 12-tuple, column by column: dq/droll (4),
    dq/dpitch (4), dq/dyaw (4) (derived by hand; tests check it against central differences)."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (0.5 * (-sr * cp * cy + cr * sp * sy), 0.5 * (cr * cp * cy + sr * sp * sy),
            0.5 * (-sr * sp * cy + cr * cp * sy), 0.5 * (-sr * cp * sy - cr * sp * cy),
            0.5 * (-cr * sp * cy + sr * cp * sy), 0.5 * (-sr * sp * cy - cr * cp * sy),
            0.5 * (cr * cp * cy - sr * sp * sy), 0.5 * (-cr * sp * sy - sr * cp * cy),
            0.5 * (-cr * cp * sy + sr * sp * cy), 0.5 * (-sr * cp * sy - cr * sp * cy),
            0.5 * (-cr * sp * sy + sr * cp * cy), 0.5 * (cr * cp * cy + sr * sp * sy))


@njit(cache=True)
def wrap_pi(angle):
    """angle wrapped to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


# --- the same operations on arrays of rows --------------------------------------------------


@njit(cache=True)
def _mul_rows(a, b, out):
    for i in range(out.shape[0]):
        out[i] = q_mul(a[i], b[i])


@njit(cache=True)
def _rotate_rows(q, v, out):
    for i in range(out.shape[0]):
        out[i] = q_rotate(q[i], v[i])


@njit(cache=True)
def _to_euler_rows(q, out):
    for i in range(out.shape[0]):
        out[i] = q_to_euler(q[i])


@njit(cache=True)
def _from_euler_rows(e, out):
    for i in range(out.shape[0]):
        out[i] = euler_to_q(e[i, 0], e[i, 1], e[i, 2])


def _apply(kernel, width_out: int, *inputs) -> np.ndarray:
    """kernel(rows..., out) over inputs given as (array, row width), their leading dimensions
    broadcast; returns (..., width_out)."""
    arrays = [np.asarray(a, dtype=np.float64) for a, _ in inputs]
    for a, (_, width) in zip(arrays, inputs):
        if a.ndim == 0 or a.shape[-1] != width:
            raise ValueError(f"expected rows of {width}, got shape {a.shape}")
    lead = np.broadcast_shapes(*(a.shape[:-1] for a in arrays))
    rows = [np.ascontiguousarray(np.broadcast_to(a, lead + (w,))).reshape(-1, w)
            for a, (_, w) in zip(arrays, inputs)]
    out = np.empty((rows[0].shape[0], width_out))
    kernel(*rows, out)
    return out.reshape(lead + (width_out,))


def multiply(a, b) -> np.ndarray:
    """Hamilton products of quaternion rows (..., 4), broadcasting."""
    return _apply(_mul_rows, 4, (a, 4), (b, 4))


def conjugate(q) -> np.ndarray:
    q = np.array(q, dtype=np.float64)
    q[..., 1:] *= -1.0
    return q


def rotate(q, v) -> np.ndarray:
    """Vectors v (..., 3) rotated by unit quaternions q (..., 4): body -> NED for our attitudes."""
    return _apply(_rotate_rows, 3, (q, 4), (v, 3))


def to_euler(q) -> np.ndarray:
    """ZYX Euler angles (..., 3) = roll, pitch, yaw (rad) of unit quaternions (..., 4)."""
    return _apply(_to_euler_rows, 3, (q, 4))


def from_euler(euler) -> np.ndarray:
    """Unit quaternions (..., 4) from ZYX Euler angles (..., 3) = roll, pitch, yaw (rad)."""
    return _apply(_from_euler_rows, 4, (euler, 3))


def enu_to_ned(q_enu) -> np.ndarray:
    """Attitudes body -> ENU (..., 4) as body -> NED (same body frame): q_ned = c q_enu."""
    return multiply(np.array(ENU_TO_NED), q_enu)
