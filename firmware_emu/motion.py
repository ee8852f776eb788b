"""Motion scenarios and the inverse kinematics that turns them into ideal sensor readings.

A scenario is an attitude trajectory (ZYX Euler angles as smooth functions of time, defined for every
t >= 0 so the emulator can run as long as it likes) and, for the vehicle, a velocity in NED. Ideal
readings follow DESIGN.md's conventions: body FRD, navigation NED, q = [w, x, y, z] body -> NED;

- gyro: the body angular rate, from the Euler angle rates (ZYX kinematics);
- accelerometer: specific force f = R^T (a_ned - g_ned), g_ned = [0, 0, +g], so a board at rest and
  level reads f_z = -g;
- magnetometer: R^T m_ned with m_ned from the field's total intensity, inclination (dip, positive
  down) and declination (east of true north).

Angle rates come from central differences of the analytic angle functions with a 10 us step, which
is exact to about 1e-9 rad/s for these smooth functions (tests check it against scipy's rotations).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Callable

import numpy as np

from protocol.sensors import STANDARD_GRAVITY

_H = 1e-5  # s, central-difference step for the angle and velocity rates


@dataclass(frozen=True)
class EarthField:
    """The local magnetic field: total intensity in gauss, dip and declination in degrees."""

    intensity_gauss: float = 0.50
    inclination_deg: float = 60.0
    declination_deg: float = 5.0

    def ned(self) -> np.ndarray:
        inc, dec = np.radians(self.inclination_deg), np.radians(self.declination_deg)
        return self.intensity_gauss * np.array(
            [np.cos(inc) * np.cos(dec), np.cos(inc) * np.sin(dec), np.sin(inc)])


@dataclass(frozen=True)
class Scenario:
    """A named motion: angles(t) -> (roll, pitch, yaw) in rad, each shape (n,); velocity(t) -> (n, 3)
    NED m/s or None for a board that does not translate."""

    name: str
    description: str
    angles: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]
    velocity: Callable[[np.ndarray], np.ndarray] | None = None
    default_duration_s: float = 600.0


@dataclass(frozen=True)
class Kinematics:
    """Ideal quantities at n instants: omega_body (n, 3) rad/s; specific_force (n, 3) m/s^2;
    field_body (n, 3) gauss; and, worked out when first read (the emulated chips need neither),
    q (n, 4) [w, x, y, z] body -> NED and euler (n, 3) roll, pitch, yaw in rad."""

    omega_body: np.ndarray
    specific_force: np.ndarray
    field_body: np.ndarray
    angles: tuple  # roll, pitch, yaw (n,) each, rad, unwrapped

    @cached_property
    def q(self) -> np.ndarray:
        return euler_to_quat(*self.angles)

    @cached_property
    def euler(self) -> np.ndarray:
        roll, pitch, yaw = self.angles
        return np.stack([roll, pitch, (yaw + np.pi) % (2 * np.pi) - np.pi], axis=1)


def _sines(t, terms):
    """sum of a * sin(2 pi t / period + phase) over terms (a in degrees), in radians."""
    out = np.zeros_like(t, dtype=np.float64)
    for amp_deg, period_s, phase in terms:
        out += np.radians(amp_deg) * np.sin(2 * np.pi * t / period_s + phase)
    return out


def _stationary(t):
    z = np.zeros_like(t, dtype=np.float64)
    return z + np.radians(0.8), z - np.radians(0.5), z + np.radians(30.0)


def _thesis(t):
    """Slow and fast rotations, large roll and pitch, heading over the full circle (thesis fig. 5-1
    is not given numerically; this trajectory has its features)."""
    slow = 0.5 * (1 - np.cos(2 * np.pi * t / 250.0))  # alternates calm and lively phases
    roll = _sines(t, [(45, 61.0, 0.0), (8, 13.0, 1.0)]) + slow * _sines(t, [(15, 4.1, 0.3)])
    pitch = _sines(t, [(35, 83.0, 0.5), (6, 9.7, 2.0)]) + slow * _sines(t, [(12, 3.3, 1.1)])
    yaw = 2 * np.pi * t / 125.0 + _sines(t, [(40, 47.0, 0.0)]) + slow * _sines(t, [(10, 5.2, 0.7)])
    return roll, pitch, yaw


def _heading_wrap(t):
    """Heading swings across +-180 degrees while the board passes through level and steep pitch."""
    roll = _sines(t, [(30, 20.0, 0.0)])
    pitch = _sines(t, [(75, 45.0, 0.0)])
    yaw = np.pi + _sines(t, [(120, 30.0, 0.0)]) + 2 * np.pi * t / 400.0
    return roll, pitch, yaw


def _vehicle_yaw(t):
    # yaw rate 0.3 sin(2 pi t / 25) + 0.15 sin(2 pi t / 70) rad/s, integrated analytically
    return (np.radians(20.0) - 0.3 * 25 / (2 * np.pi) * np.cos(2 * np.pi * t / 25)
            - 0.15 * 70 / (2 * np.pi) * np.cos(2 * np.pi * t / 70))


def _vehicle_speed(t):
    return 10.0 + 5.0 * np.sin(2 * np.pi * t / 40.0) + 2.0 * np.sin(2 * np.pi * t / 11.0)


def _vehicle_velocity(t):
    yaw, v = _vehicle_yaw(t), _vehicle_speed(t)
    return np.stack([v * np.cos(yaw), v * np.sin(yaw), np.zeros_like(t)], axis=1)


def _vehicle(t):
    """A car: turns, acceleration and braking; the body leans out of turns and pitches under
    acceleration (about 2 degrees), plus road vibration."""
    yaw = _vehicle_yaw(t)
    yaw_rate = (_vehicle_yaw(t + _H) - _vehicle_yaw(t - _H)) / (2 * _H)
    dv = (_vehicle_speed(t + _H) - _vehicle_speed(t - _H)) / (2 * _H)
    lateral = _vehicle_speed(t) * yaw_rate
    roll = np.radians(0.6) * lateral + _sines(t, [(0.3, 0.37, 0.0)])
    pitch = -np.radians(0.8) * dv + _sines(t, [(0.2, 0.29, 1.0)])
    return roll, pitch, yaw


# The cart: accelerations lasting 2, 5, 10 and 20 s (mean 2, 1, 0.6 and 0.4 m/s^2, twice that at
# their peak), each followed by 5 s of cruise, as long a braking and 5 s standing, then a 90-degree
# turn in place over 6 s; 138 s in all, repeated.
_CART = ((2.0, 4.0), (5.0, 5.0), (10.0, 6.0), (20.0, 8.0))  # (seconds of acceleration, m/s reached)
_CART_CRUISE_S, _CART_STAND_S, _CART_TURN_S = 5.0, 5.0, 6.0
_CART_ACCEL_S = np.array([a for a, _ in _CART])
_CART_TOP = np.array([v for _, v in _CART])
_CART_LEG_S = 2 * _CART_ACCEL_S + _CART_CRUISE_S + _CART_STAND_S + _CART_TURN_S
_CART_PERIOD_S = float(_CART_LEG_S.sum())


def _ramp(x):
    """0 to 1 over x in [0, 1] with zero slope at both ends (x - sin(2 pi x) / (2 pi))."""
    x = np.clip(x, 0.0, 1.0)
    return x - np.sin(2 * np.pi * x) / (2 * np.pi)


def _cart_leg(t):
    """The leg (index), the time into it and the turns completed before it, at times t."""
    cycles, tau = np.divmod(np.asarray(t, dtype=np.float64), _CART_PERIOD_S)
    starts = np.concatenate(([0.0], np.cumsum(_CART_LEG_S)[:-1]))
    leg = np.clip(np.searchsorted(starts, tau, side="right") - 1, 0, len(_CART) - 1)
    return leg, tau - starts[leg], cycles * len(_CART) + leg


def _cart_yaw(t):
    leg, u, turns = _cart_leg(t)
    turning = (u - 2 * _CART_ACCEL_S[leg] - _CART_CRUISE_S - _CART_STAND_S) / _CART_TURN_S
    return np.radians(30.0) + np.pi / 2 * (turns + _ramp(turning))


def _cart_velocity(t):
    leg, u, turns = _cart_leg(t)
    accel_s, top = _CART_ACCEL_S[leg], _CART_TOP[leg]
    speed = top * (_ramp(u / accel_s) - _ramp((u - accel_s - _CART_CRUISE_S) / accel_s))
    yaw = np.radians(30.0) + np.pi / 2 * turns  # the heading of this leg: it moves straight ahead
    return np.stack([speed * np.cos(yaw), speed * np.sin(yaw), np.zeros_like(speed)], axis=1)


def _cart(t):
    """A board on a cart, nearly level (a lean of a degree), pitching a degree per m/s^2 of its
    acceleration as a cart's springs let it."""
    t = np.asarray(t, dtype=np.float64)
    v0, v1 = _cart_velocity(t - _H), _cart_velocity(t + _H)
    ahead = ((v1 - v0) / (2 * _H))[:, :2]
    yaw = _cart_yaw(t)
    along = ahead[:, 0] * np.cos(yaw) + ahead[:, 1] * np.sin(yaw)
    return np.radians(0.8) + 0.0 * t, np.radians(-1.0) - np.radians(1.0) * along, yaw


class _YawRate:
    """A heading whose rate steps from one held value to the next, each change a smooth ramp
    (``_ramp``) over ramp_s at the start of its segment; the segments (seconds, rad/s) repeat. The
    heading is the rate's closed-form integral (the ramp's integral over [0, x] is x^2 / 2 +
    (cos(2 pi x) - 1) / (4 pi^2)), so it is defined for every t >= 0."""

    def __init__(self, segments, ramp_s: float, yaw0: float):
        self.seconds = np.array([d for d, _ in segments], dtype=np.float64)
        self.rates = np.array([r for _, r in segments], dtype=np.float64)
        self.before = np.roll(self.rates, 1)  # each segment ramps from the rate before it
        self.ramp_s, self.yaw0 = ramp_s, yaw0
        self.starts = np.concatenate(([0.0], np.cumsum(self.seconds)[:-1]))
        self.period_s = float(self.seconds.sum())
        turned = self._within(np.arange(self.rates.size), self.seconds)
        self.at_start = np.concatenate(([0.0], np.cumsum(turned)[:-1]))
        self.per_period = float(turned.sum())

    def _within(self, seg, u):
        """The heading turned u seconds into segment seg."""
        r0, r1, ramp = self.before[seg], self.rates[seg], self.ramp_s
        x = np.clip(u / ramp, 0.0, 1.0)
        ramped = x * x / 2 + (np.cos(2 * np.pi * x) - 1) / (4 * np.pi ** 2)
        return r0 * np.minimum(u, ramp) + (r1 - r0) * ramp * ramped + r1 * np.maximum(u - ramp, 0.0)

    def __call__(self, t):
        cycles, tau = np.divmod(np.asarray(t, dtype=np.float64), self.period_s)
        seg = np.clip(np.searchsorted(self.starts, tau, side="right") - 1, 0, self.rates.size - 1)
        return self.yaw0 + cycles * self.per_period + self.at_start[seg] + self._within(seg, tau - self.starts[seg])


_DRIVE_START_S = 10.0  # a driven car starts from a standstill, up to speed over this, then turns


def _driven(name: str, description: str, turns: _YawRate, speed_m_s: float, duration_s: float) -> Scenario:
    """A car that starts from a standstill, reaches speed_m_s along its heading in _DRIVE_START_S
    and then turns as ``turns`` says (whose segments end with a straight one, so the turning starts
    from a rate of 0): it leans out of its turns (0.6 degrees per m/s^2 of lateral force), with
    road vibration that grows with the speed."""

    def yaw(t):
        return turns(np.maximum(np.asarray(t, dtype=np.float64) - _DRIVE_START_S, 0.0))

    def speed(t):
        return speed_m_s * _ramp(np.asarray(t, dtype=np.float64) / _DRIVE_START_S)

    def velocity(t):
        y, v = yaw(t), speed(t)
        return np.stack([v * np.cos(y), v * np.sin(y), np.zeros_like(y)], axis=1)

    def angles(t):
        t = np.asarray(t, dtype=np.float64)
        rate = (yaw(t + _H) - yaw(t - _H)) / (2 * _H)
        v = speed(t)
        shake = v / speed_m_s  # the road's vibration grows with the speed
        roll = np.radians(0.6) * v * rate + shake * _sines(t, [(0.3, 0.37, 0.0)])
        return roll, np.radians(-0.5) + shake * _sines(t, [(0.2, 0.29, 1.0)]), yaw(t)

    return Scenario(name, description, angles, velocity, default_duration_s=duration_s)


def weaving(seed: int) -> Scenario:
    """A car weaving at walking pace (2 m/s): its heading turns at 25-33 deg/s, to the left and to
    the right in turn, for 10-15 s each, drawn from the seed, 5 s straight after every eight. The lateral force of about 1 m/s^2
    keeps the specific force within 0.5 % of g in size while its direction leaves the vertical by 5
    degrees, side to side: a force of gravity's size that is not gravity's direction."""
    rng = np.random.default_rng([seed, 0x5745])
    segments = [(float(rng.uniform(10.0, 15.0)), (-1) ** k * math.radians(float(rng.uniform(25.0, 33.0))))
                for k in range(8)] + [(5.0, 0.0)]
    yaw = _YawRate(segments, 2.0, float(rng.uniform(-np.pi, np.pi)))
    return _driven("weaving", f"a car weaving at walking pace, +-29 deg/s every 10-15 s (seed {seed})",
                   yaw, 2.0, 600.0)


def curves(seed: int) -> Scenario:
    """A car holding steady curves at 5 m/s: 15-30 s turning at 17-33 deg/s, to either side, then
    5-10 s straight, drawn from the seed (a lateral force of 1.5-2.9 m/s^2 in the curves)."""
    rng = np.random.default_rng([seed, 0x4355])
    segments = []
    for _ in range(8):
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        segments += [(float(rng.uniform(15.0, 30.0)), side * math.radians(float(rng.uniform(17.0, 33.0)))),
                     (float(rng.uniform(5.0, 10.0)), 0.0)]
    yaw = _YawRate(segments, 3.0, float(rng.uniform(-np.pi, np.pi)))
    return _driven("curves", f"a car in steady curves of 17-33 deg/s (seed {seed})", yaw, 5.0, 600.0)


def turntable(seed: int) -> Scenario:
    """A board on a turntable, tilted by a few degrees: it turns at 10, 20 and 30 deg/s (their order
    and sense drawn from the seed) for 40-80 s each, standing for 10 s between."""
    rng = np.random.default_rng([seed, 0x5454])
    segments = []
    for rate in rng.permutation([10.0, 20.0, 30.0]):
        segments += [(float(rng.uniform(40.0, 80.0)), float(rng.choice([-1.0, 1.0])) * math.radians(rate)),
                     (10.0, 0.0)]
    yaw = _YawRate(segments, 2.0, float(rng.uniform(-np.pi, np.pi)))
    roll, pitch = (math.radians(float(a)) for a in rng.uniform(-4.0, 4.0, 2))

    def angles(t):
        t = np.asarray(t, dtype=np.float64)
        return roll + 0.0 * t, pitch + 0.0 * t, yaw(t)

    return Scenario("turntable", f"a board on a turntable at 10-30 deg/s (seed {seed})", angles,
                    default_duration_s=600.0)


def _paused_time(t, period_s: float):
    """A time that stands still for about a fifth of every period: tau(t) with tau' =
    (1 - cos(2 pi t / P))^3 / (5/2), whose mean is 1 and which stays below 0.5 % of its mean for
    about 6 s of a 30 s period (the board rests there, as a hand puts it down). The integral is
    closed-form: (1 - cos x)^3 = 5/2 - 15/4 cos x + 3/2 cos 2x - 1/4 cos 3x."""
    x = 2 * np.pi * t / period_s
    integral = 2.5 * x - 3.75 * np.sin(x) + 0.75 * np.sin(2 * x) - np.sin(3 * x) / 12.0
    return integral * period_s / (2 * np.pi) / 2.5


def handheld(seed: int) -> Scenario:
    """A board turned by hand, different for every seed: roll up to about 50 deg and pitch up to
    40, heading over the whole circle and back, rates up to about 150 deg/s, and a rest of about
    6 s in every 20-40 s (put down, picked up again)."""
    rng = np.random.default_rng([seed, 0x4A4E])
    period = float(rng.uniform(20.0, 40.0))
    pick = lambda amps, lo, hi: [(float(a), float(rng.uniform(lo, hi)), float(rng.uniform(0, 2 * np.pi)))  # noqa: E731
                                 for a in amps]
    roll_terms = pick(rng.uniform(5, 20, 3), 3.0, 25.0)
    pitch_terms = pick(rng.uniform(4, 15, 3), 3.0, 25.0)
    yaw_terms = pick(rng.uniform(20, 90, 3), 8.0, 60.0)
    yaw0 = float(rng.uniform(-np.pi, np.pi))

    def angles(t):
        tau = _paused_time(np.asarray(t, dtype=np.float64), period)
        return _sines(tau, roll_terms), _sines(tau, pitch_terms), yaw0 + _sines(tau, yaw_terms)

    return Scenario("handheld", f"a board turned by hand, with rests (seed {seed})", angles,
                    default_duration_s=300.0)


SCENARIOS: dict[str, Scenario] = {s.name: s for s in (
    Scenario("stationary", "the board at rest on a bench, slightly tilted", _stationary,
             default_duration_s=3600.0),
    Scenario("thesis", "the thesis's simulation test (section 5.1): slow and fast rotations, large "
             "roll and pitch, heading over the full circle", _thesis, default_duration_s=500.0),
    Scenario("heading-wrap", "heading crossing +-180 deg, pitch up to 75 deg, level passes",
             _heading_wrap, default_duration_s=300.0),
    Scenario("vehicle", "a car turning, accelerating and braking", _vehicle, _vehicle_velocity,
             default_duration_s=600.0),
    Scenario("cart", "a board on a cart: accelerations lasting 2, 5, 10 and 20 s, braking, turns "
             "in place", _cart, _cart_velocity, default_duration_s=552.0),
    handheld(0), weaving(0), curves(0), turntable(0),
)}
SEEDED = {"handheld": handheld, "weaving": weaving, "curves": curves, "turntable": turntable}  # scenarios whose motion is drawn from the run's seed


def scenario_for(name: str, seed: int = 0) -> Scenario:
    """The scenario by name (KeyError if unknown); a seeded one drawn for this seed."""
    return SEEDED[name](seed) if name in SEEDED else SCENARIOS[name]


def euler_to_quat(roll, pitch, yaw) -> np.ndarray:
    """ZYX Euler angles (rad) -> q [w, x, y, z] body -> NED, shape (n, 4), w >= 0 (closed form:
    the emulator evaluates this for every sample, where scipy's Rotation costs a few us each)."""
    cr, sr = np.cos(0.5 * roll), np.sin(0.5 * roll)
    cp, sp = np.cos(0.5 * pitch), np.sin(0.5 * pitch)
    cy, sy = np.cos(0.5 * yaw), np.sin(0.5 * yaw)
    q = np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                  cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], axis=-1)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def _to_body(trig, v_ned: np.ndarray) -> np.ndarray:
    """NED vectors (n, 3) in the body frame of ZYX Euler angles: C^T v, with C = Rz Ry Rx; trig:
    the angles' cosines and sines (cr, sr, cp, sp, cy, sy)."""
    cr, sr, cp, sp, cy, sy = trig
    n, e, d = v_ned[:, 0], v_ned[:, 1], v_ned[:, 2]
    return np.stack([cp * cy * n + cp * sy * e - sp * d,
                     (sr * sp * cy - cr * sy) * n + (sr * sp * sy + cr * cy) * e + sr * cp * d,
                     (cr * sp * cy + sr * sy) * n + (cr * sp * sy - sr * cy) * e + cr * cp * d], axis=1)


def body_rates(trig, droll, dpitch, dyaw) -> np.ndarray:
    """Body angular rate (p, q, r) from ZYX Euler angle rates; trig as for _to_body."""
    cr, sr, cp, sp = trig[:4]
    return np.stack([droll - dyaw * sp,
                     dpitch * cr + dyaw * sr * cp,
                     -dpitch * sr + dyaw * cr * cp], axis=1)


def kinematics(scenario: Scenario, t_s: np.ndarray, field: EarthField = EarthField(),
               gravity: float = STANDARD_GRAVITY) -> Kinematics:
    """Ideal attitude, rates, specific force and field at times t_s (s), by inverse kinematics
    (each angle's cosine and sine worked out once)."""
    t = np.asarray(t_s, dtype=np.float64)
    roll, pitch, yaw = scenario.angles(t)
    r1, p1, y1 = scenario.angles(t + _H)
    r0, p0, y0 = scenario.angles(t - _H)
    trig = (np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw))
    omega = body_rates(trig, (r1 - r0) / (2 * _H), (p1 - p0) / (2 * _H), (y1 - y0) / (2 * _H))
    accel_ned = np.zeros((t.size, 3))
    if scenario.velocity is not None:
        accel_ned = (scenario.velocity(t + _H) - scenario.velocity(t - _H)) / (2 * _H)
    force = _to_body(trig, accel_ned - np.array([0.0, 0.0, gravity]))
    field_body = _to_body(trig, np.broadcast_to(field.ned(), (t.size, 3)))
    return Kinematics(omega_body=omega, specific_force=force, field_body=field_body, angles=(roll, pitch, yaw))
