"""The MPU-9250 / AK8963 error model applied to ideal readings: the physics before the chips' ADCs.

Per gyro and accelerometer axis: reading = ideal + constant bias + first-order Gauss-Markov bias
+ temperature coefficient * (T - T_ref) + white noise, then the DLPF. Each triad lags the motion by
the delay the register map gives for its bandwidth (RM-MPU-9250A-00 4.5, 4.8): its ideal reading
is taken that much earlier, less what the first-order low-pass at that bandwidth, run after it at
the output rate, lags by itself (its DC group delay, (1 - alpha) / alpha samples), so that the two
lag the datasheet's delay together at any rate; noise and biases pass the low-pass only. The
magnetometer is not filtered: a small axis misalignment (a rotation, as the thesis's 0.5 degree
DCM error), hard-iron offset and white noise, at its own measurement times. Quantisation and
saturation at the configured full scale, and each chip's own axes, belong to the emulated chips
(firmware_emu/hw, the register model the firmware reads): this module hands them physical values.

Noise is given as a density: white noise of density N (unit/sqrt(Hz)) sampled at f_s has a
per-sample standard deviation N sqrt(f_s), and an Allan deviation N / sqrt(tau) (IEEE Std 952).
The Gauss-Markov bias b' = -b / tau + w is discretised exactly:
b[k+1] = exp(-dt / tau) b[k] + sigma sqrt(1 - exp(-2 dt / tau)) w[k], started in its stationary
distribution. Settings are frozen dataclasses in SI units; state lives in ``SensorSimulator``.

The emulator asks for a few hundred samples at a time; so that this costs little per sample, the
normal numbers are drawn in large blocks (``NormalStream``: the same numbers in the same order)
and the motion is worked out for the chip's sample grid well ahead (``ahead``: the same values, as
the motion is computed time by time), so recordings are those of one call per block.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
from protocol.jit import njit

from firmware_emu.motion import EarthField, Scenario, euler_to_quat, kinematics
from protocol import sensors
from protocol.recording import ACCEL_FIELDS, GYRO_FIELDS, MAG_FIELDS, TEMP_FIELD, Recording

DEG = math.pi / 180.0
NORMALS_BLOCK = 1 << 16  # normal numbers drawn at a time


# The emulator starts in a fresh process for every run: these two stand in for scipy.signal's
# lfilter and scipy.spatial's Rotation, whose imports were most of its start (docs/emulator.md).
@njit(cache=True)
def first_order(b, c, x, z):
    """Each column of x through y[n] = b x[n] + c y[n-1], z = c y[-1] the state before x[0]: what
    scipy.signal.lfilter([b], [1, -c], x, axis=0, zi=z) computes, to the bit."""
    y = np.empty_like(x)
    for j in range(x.shape[1]):
        state = z[j]
        for i in range(x.shape[0]):
            y[i, j] = b * x[i, j] + state
            state = c * y[i, j]
    return y


def rotvec_matrix(v) -> np.ndarray:
    """The rotation matrix of the rotation vector v (rad), by Rodrigues' formula."""
    angle = float(np.linalg.norm(v))
    if angle == 0.0:
        return np.eye(3)
    kx, ky, kz = np.asarray(v, dtype=np.float64) / angle
    k = np.array([[0.0, -kz, ky], [kz, 0.0, -kx], [-ky, kx, 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


@dataclass(frozen=True)
class TriadErrors:
    """Errors of a gyro (rad/s) or accelerometer (m/s^2) triad; densities per sqrt(Hz)."""

    bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    white_density: float = 0.0
    gm_sigma: float = 0.0
    gm_tau_s: float = 100.0
    temp_coeff: tuple[float, float, float] = (0.0, 0.0, 0.0)  # per degC


@dataclass(frozen=True)
class MagErrors:
    noise_gauss: float = 0.0  # per-sample standard deviation
    hard_iron_gauss: tuple[float, float, float] = (0.0, 0.0, 0.0)
    misalignment_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rotation vector of the axes


@dataclass(frozen=True)
class Thermal:
    """Die temperature: ambient + warm-up + a slow (daily) swing, degC."""

    ambient_degc: float = 24.0
    warmup_degc: float = 3.0
    warmup_tau_s: float = 1200.0
    swing_degc: float = 1.5
    swing_period_s: float = 86400.0
    noise_degc: float = 0.02
    reference_degc: float = 25.0  # where the temperature coefficients are zero

    def at(self, t_s: np.ndarray) -> np.ndarray:
        return (self.ambient_degc + self.warmup_degc * (1 - np.exp(-t_s / self.warmup_tau_s))
                + self.swing_degc * np.sin(2 * np.pi * t_s / self.swing_period_s))


@dataclass(frozen=True)
class SensorModel:
    gyro: TriadErrors = field(default_factory=TriadErrors)
    accel: TriadErrors = field(default_factory=TriadErrors)
    mag: MagErrors = field(default_factory=MagErrors)
    thermal: Thermal = field(default_factory=Thermal)
    earth_field: EarthField = field(default_factory=EarthField)
    gravity: float = sensors.STANDARD_GRAVITY

    @classmethod
    def mpu9250(cls) -> "SensorModel":
        """A typical MPU-9250 on a desk: datasheet noise densities (gyro 0.01 deg/s/sqrt(Hz),
        accelerometer 300 ug/sqrt(Hz)), turn-on biases, GM bias wander, temperature drift."""
        g = sensors.STANDARD_GRAVITY
        return cls(
            gyro=TriadErrors(bias=(0.5 * DEG, -0.3 * DEG, 0.2 * DEG), white_density=0.01 * DEG,
                             gm_sigma=0.005 * DEG, gm_tau_s=500.0,
                             temp_coeff=(0.003 * DEG, -0.002 * DEG, 0.004 * DEG)),
            accel=TriadErrors(bias=(0.05, -0.03, 0.08), white_density=300e-6 * g,
                              gm_sigma=50e-6 * g, gm_tau_s=300.0,
                              temp_coeff=(0.5e-3 * g, -0.3e-3 * g, 0.8e-3 * g)),
            mag=MagErrors(noise_gauss=0.003, hard_iron_gauss=(0.12, -0.08, 0.20),
                          misalignment_deg=(0.3, -0.2, 0.4)),
        )

    @classmethod
    def thesis(cls, rate_hz: float = 100.0) -> "SensorModel":
        """Table 5-1 of the thesis: gyro bias [0.2, 0.4, 0.6] deg/s, GM 0.01 deg/s with 100 s,
        white 0.05 deg/s per sample; accelerometer white 0.0048 m/s^2 per sample (both at
        rate_hz); magnetometer through a DCM with a 0.5 degree orientation error; no drift."""
        root = math.sqrt(rate_hz)
        return cls(
            gyro=TriadErrors(bias=(0.2 * DEG, 0.4 * DEG, 0.6 * DEG), white_density=0.05 * DEG / root,
                             gm_sigma=0.01 * DEG, gm_tau_s=100.0),
            accel=TriadErrors(white_density=0.0048 / root),
            mag=MagErrors(misalignment_deg=(0.5 / math.sqrt(3),) * 3),
            thermal=Thermal(warmup_degc=0.0, swing_degc=0.0),
        )


    def with_noise(self, doc: dict, source: str = "noise.json") -> "SensorModel":
        """This model with the gyro's and accelerometer's white noise and Gauss-Markov bias, and the
        magnetometer's noise, taken from a measured noise model (razor-noise's noise.json: per axis,
        the mean of the three axes, for the Gauss-Markov bias of those that have one (null: the
        record did not support it; on none: this model's own is kept); the magnetometer's from its
        heading noise over this field's horizontal part); the rest (turn-on biases, temperature,
        hard iron) kept. ValueError names what is missing."""
        def triad(errors: TriadErrors, sensor: str, white_key: str, sigma_key: str, sigma_scale: float):
            try:
                axes = [doc[sensor][a] for a in "xyz"]
                white = [float(a[white_key]) for a in axes]
                measured = [a for a in axes if a[sigma_key] is not None]
                sigma = [float(a[sigma_key]) * sigma_scale for a in measured]
                tau = [float(a["gm_tau_s"]) for a in measured]
            except (KeyError, TypeError, ValueError):
                raise ValueError(f"{source}: not razor-noise's noise.json (needs {sensor} x, y, z with "
                                 f"{white_key}, {sigma_key} and gm_tau_s)") from None
            if not all(math.isfinite(v) and v > 0 for v in white + sigma + tau):
                raise ValueError(f"{source}: the {sensor}'s noise figures must be positive numbers")
            gm = {"gm_sigma": float(np.mean(sigma)), "gm_tau_s": float(np.mean(tau))} if measured else {}
            return replace(errors, white_density=float(np.mean(white)), **gm)

        gyro = triad(self.gyro, "gyro", "white_noise_rad_s_rt_hz", "gm_sigma_deg_s", DEG)
        accel = triad(self.accel, "accel", "white_noise_m_s2_rt_hz", "gm_sigma_m_s2", 1.0) if "accel" in doc else self.accel
        mag = self.mag
        heading = doc.get("heading_noise_deg")
        if isinstance(heading, (int, float)) and math.isfinite(heading) and 0 <= heading < 90:
            horizontal = self.earth_field.intensity_gauss * math.cos(math.radians(self.earth_field.inclination_deg))
            mag = replace(mag, noise_gauss=math.radians(heading) * horizontal)
        return replace(self, gyro=gyro, accel=accel, mag=mag)

    def with_turn_on_bias(self, sigma_rad_s: float, seed: int) -> "SensorModel":
        """This model with a gyro turn-on bias drawn per axis from N(0, sigma) for this power-on
        (seed): what an MPU-9250 does every time it is switched on (up to several deg/s)."""
        rng = np.random.default_rng([seed, 0x0B1A5])
        return replace(self, gyro=replace(self.gyro, bias=tuple(float(v) for v in rng.normal(0.0, sigma_rad_s, 3))))

    def with_declination(self, declination_deg: float) -> "SensorModel":
        return replace(self, earth_field=replace(self.earth_field, declination_deg=float(declination_deg)))


def _dlpf_delay_s(bandwidth_hz: float, delays: dict[float, float]) -> float:
    """The datasheet's delay (s) of a DLPF of this bandwidth, from sensors.GYRO_DLPF_DELAY_S or
    ACCEL_DLPF_DELAY_S: the listed one, or for a bandwidth the register map does not list (the
    emulated accelerometer's 1130 Hz bypass, a gyro bandwidth given to the accelerometer)
    interpolated in log delay over log bandwidth between its neighbours (the delays fall about as
    1 / bandwidth), and the nearest end's beyond the table."""
    bandwidths = sorted(delays)
    return float(np.exp(np.interp(math.log(bandwidth_hz), np.log(bandwidths),
                                  np.log([delays[b] for b in bandwidths]))))


@dataclass(frozen=True)
class SensorConfig:
    """What the chips' configuration means for the physics: the sample rate and the low-pass
    filters, with the delays the datasheet gives for their bandwidths (gyro_delay_s and
    accel_delay_s, in s, derived) (quantisation and saturation at the full scale are the emulated
    chip's, in C)."""

    odr_hz: float = 100.0
    gyro_dlpf_hz: float = 41.0
    accel_dlpf_hz: float = 44.8
    mag_odr_hz: float = 100.0
    gyro_delay_s: float = field(init=False)
    accel_delay_s: float = field(init=False)

    def __post_init__(self):
        object.__setattr__(self, "gyro_delay_s", _dlpf_delay_s(self.gyro_dlpf_hz, sensors.GYRO_DLPF_DELAY_S))
        object.__setattr__(self, "accel_delay_s", _dlpf_delay_s(self.accel_dlpf_hz, sensors.ACCEL_DLPF_DELAY_S))

    @classmethod
    def from_chip(cls, chip) -> "SensorConfig":
        """From the emulated chips' registers (``firmware_emu.native.ChipConfig``)."""
        mag = 1e6 / chip.mag_period_usec if chip.mag_period_usec else 100.0
        return cls(odr_hz=chip.odr_hz, gyro_dlpf_hz=chip.gyro_dlpf_hz,
                   accel_dlpf_hz=chip.accel_dlpf_hz, mag_odr_hz=mag)

    @property
    def period_usec(self) -> int:
        return int(round(1e6 / self.odr_hz))


@dataclass(frozen=True)
class ImuBlock:
    """Physical readings at n instants t_s (s), body FRD, before the ADC: gyro (n, 3) rad/s, accel
    (n, 3) m/s^2, temperature (n,) degC; truth_q (n, 4) body -> NED at those instants (the readings
    lag it by their filters' delays), worked out when first read: the emulated chips need none."""

    gyro: np.ndarray
    accel: np.ndarray
    temperature: np.ndarray
    scenario: Scenario
    t_s: np.ndarray

    @cached_property
    def truth_q(self) -> np.ndarray:
        return euler_to_quat(*self.scenario.angles(self.t_s))


def _dlpf(bandwidth_hz: float, delay_s: float, rate_hz: float) -> tuple[float, float]:
    """The DLPF as the model runs it at the output rate: the first-order low-pass coefficient
    alpha (1, no filtering, at or above Nyquist), and the pure delay (s) before it that makes the
    two lag delay_s together: delay_s less the low-pass's DC group delay, (1 - alpha) / alpha
    sample periods, and not below zero."""
    alpha = 1.0 if bandwidth_hz >= rate_hz / 2 else 1.0 - math.exp(-2 * math.pi * bandwidth_hz / rate_hz)
    return alpha, max(0.0, delay_s - (1.0 - alpha) / alpha / rate_hz)


class NormalStream:
    """Standard normal numbers from one Generator, drawn NORMALS_BLOCK at a time and handed out
    in order: the very numbers, in the very order, that drawing each request from the generator
    would give (``standard_normal`` fills its output one number after the other), in a fraction
    of the calls."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self._block = np.zeros(0)
        self._at = 0

    def __call__(self, shape) -> np.ndarray:
        n = math.prod(shape) if isinstance(shape, tuple) else int(shape)
        if self._at + n > self._block.size:
            self._block = np.concatenate([self._block[self._at:], self.rng.standard_normal(max(NORMALS_BLOCK, n))])
            self._at = 0
        out = self._block[self._at:self._at + n].reshape(shape)
        self._at += n
        return out


class _Ahead:
    """Values worked out for a run of times ahead (compute(key, times) -> arrays of rows per
    time), handed out block by block while the blocks asked for are the run's next times under the
    same key (the configuration); anything else is worked out anew, over the run ahead() gives
    (times that start with the block's; the block alone without it)."""

    def __init__(self, compute):
        self.compute = compute
        self._key = None
        self._times = np.zeros(0)
        self._values: tuple = ()
        self._at = 0

    def take(self, key, t: np.ndarray, ahead=None) -> tuple:
        n, at = t.size, self._at
        if not (key == self._key and at + n <= self._times.size and np.array_equal(self._times[at:at + n], t)):
            run = np.asarray(ahead(), dtype=np.float64) * 1e-6 if ahead is not None else t
            run = run if run.size >= n and np.array_equal(run[:n], t) else t
            self._key, self._times, self._values, at = key, run, self.compute(key, run), 0
        self._at = at + n
        return tuple(v[at:at + n] for v in self._values)


class SensorSimulator:
    """Turns a motion scenario into sensor samples, block after block, with continuous state
    (Gauss-Markov biases, DLPF memory, magnetometer hold) and one seeded random generator."""

    def __init__(self, scenario: Scenario, model: SensorModel, seed: int = 0):
        self.scenario = scenario
        self.model = model
        self.normal = NormalStream(np.random.default_rng(seed))
        self._gm = {name: self.normal(3) * getattr(model, name).gm_sigma for name in ("gyro", "accel")}
        self._dlpf: dict[str, np.ndarray | None] = {"gyro": None, "accel": None}
        self._mag_index = -1
        self._mag_value = np.zeros(3)
        self._mag_dcm = rotvec_matrix(np.radians(model.mag.misalignment_deg))
        self._imu_motion = _Ahead(self._ideal_imu)
        self._mag_motion = _Ahead(self._ideal_field)

    def _gauss_markov(self, name: str, n: int, dt: float) -> np.ndarray:
        errors: TriadErrors = getattr(self.model, name)
        if errors.gm_sigma == 0.0:
            return np.zeros((n, 3))
        a = math.exp(-dt / errors.gm_tau_s)
        gain = errors.gm_sigma * math.sqrt(1 - a * a)
        w = self.normal((n, 3))
        out = first_order(gain, a, w, a * self._gm[name])
        self._gm[name] = out[-1]
        return out

    def _triad(self, name: str, ideal: np.ndarray, temp: np.ndarray, rate_hz: float,
               alpha: float) -> np.ndarray:
        errors: TriadErrors = getattr(self.model, name)
        n = ideal.shape[0]
        dt = 1.0 / rate_hz
        value = (ideal + np.asarray(errors.bias) + self._gauss_markov(name, n, dt)
                 + np.outer(temp - self.model.thermal.reference_degc, errors.temp_coeff))
        if errors.white_density:
            value += self.normal((n, 3)) * errors.white_density * math.sqrt(rate_hz)
        if alpha < 1.0:
            state = self._dlpf[name]
            if state is None:
                state = value[0]
            value = first_order(alpha, -(alpha - 1.0), value, (1 - alpha) * state)
        self._dlpf[name] = value[-1]
        return value

    def _ideal_imu(self, cfg: "SensorConfig", t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The ideal gyro and accelerometer readings at times t_s, each at the time its filter's
        delay puts it, in one call of the motion."""
        n = t_s.size
        gyro_lag = _dlpf(cfg.gyro_dlpf_hz, cfg.gyro_delay_s, cfg.odr_hz)[1]
        accel_lag = _dlpf(cfg.accel_dlpf_hz, cfg.accel_delay_s, cfg.odr_hz)[1]
        kin = kinematics(self.scenario, np.concatenate([t_s - gyro_lag, t_s - accel_lag]),
                         self.model.earth_field, self.model.gravity)
        return kin.omega_body[:n], kin.specific_force[n:]

    def _ideal_field(self, _, t_s: np.ndarray) -> tuple[np.ndarray]:
        return (kinematics(self.scenario, t_s, self.model.earth_field, self.model.gravity).field_body,)

    def imu(self, time_usec: np.ndarray, cfg: SensorConfig, ahead: np.ndarray | None = None) -> ImuBlock:
        """Gyro, accelerometer and die temperature at device times time_usec (us, integers or
        float64: the chip's clock need not tick in the MCU's whole microseconds; evenly spaced at
        the configured rate), with the truth at those times. ahead: a function giving the chip's
        grid from time_usec on, further (us), when the motion must be worked out: it is, for the
        calls that ask for the next times (the result is the same without it)."""
        t_s = np.asarray(time_usec, dtype=np.float64) * 1e-6
        n = t_s.size
        gyro_alpha = _dlpf(cfg.gyro_dlpf_hz, cfg.gyro_delay_s, cfg.odr_hz)[0]
        accel_alpha = _dlpf(cfg.accel_dlpf_hz, cfg.accel_delay_s, cfg.odr_hz)[0]
        omega, force = self._imu_motion.take(cfg, t_s, ahead)
        temp_true = self.model.thermal.at(t_s)
        temp = temp_true + self.normal(n) * self.model.thermal.noise_degc
        gyro = self._triad("gyro", omega, temp_true, cfg.odr_hz, gyro_alpha)
        accel = self._triad("accel", force, temp_true, cfg.odr_hz, accel_alpha)
        return ImuBlock(gyro=gyro, accel=accel, temperature=temp, scenario=self.scenario, t_s=t_s)

    def mag(self, time_usec: np.ndarray, ahead: np.ndarray | None = None) -> np.ndarray:
        """AK8963 measurements (n, 3) in gauss, body FRD, at their own times (us, integers or
        float64): the Earth's field through the axis misalignment, plus hard iron and noise;
        ahead as for imu()."""
        t_s = np.asarray(time_usec, dtype=np.float64) * 1e-6
        field_body, = self._mag_motion.take(None, t_s, ahead)
        m = self.model.mag
        reading = field_body @ self._mag_dcm.T + np.asarray(m.hard_iron_gauss)
        if m.noise_gauss:
            reading += self.normal(reading.shape) * m.noise_gauss
        return reading

    def sample(self, time_usec: np.ndarray, cfg: SensorConfig) -> Recording:
        """IMU samples at time_usec with the magnetometer's latest measurement held on each (its
        own rate, cfg.mag_odr_hz, fresh where it is new): the readings before any chip, for
        analysis code that wants the error model alone (the emulator feeds imu() and mag() to
        the emulated chips instead); the recording's times are time_usec rounded to whole us."""
        t = np.asarray(time_usec, dtype=np.float64)
        block = self.imu(t, cfg)
        index = np.floor(t * 1e-6 * cfg.mag_odr_hz + 1e-9).astype(np.int64)
        fresh = index != np.concatenate(([self._mag_index], index[:-1]))
        rows = np.flatnonzero(fresh)
        held = np.vstack([self._mag_value[None, :], self.mag(t[rows])])
        mag = held[np.cumsum(fresh)]
        if rows.size:
            self._mag_value = held[-1]
            self._mag_index = int(index[-1])
        fields = np.full(t.size, ACCEL_FIELDS | GYRO_FIELDS | TEMP_FIELD, np.uint16)
        fields[fresh] |= MAG_FIELDS
        return Recording(time_usec=np.rint(t).astype(np.int64), gyro=block.gyro, accel=block.accel,
                         mag=mag, temperature=block.temperature, fields_updated=fields, truth_q=block.truth_q)
