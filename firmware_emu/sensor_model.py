"""The MPU-9250 / AK8963 error model applied to ideal readings.

Per gyro and accelerometer axis: reading = ideal + constant bias + first-order Gauss-Markov bias
+ temperature coefficient * (T - T_ref) + white noise, then the DLPF, then quantisation and
saturation at the configured full scale (``protocol.sensors``). The magnetometer: a small axis
misalignment (a rotation, as the thesis's 0.5 degree DCM error), hard-iron offset and white noise,
quantised at the AK8963 resolution and held between its (slower) measurements.

Noise is given as a density: white noise of density N (unit/sqrt(Hz)) sampled at f_s has a
per-sample standard deviation N sqrt(f_s), and an Allan deviation N / sqrt(tau) (IEEE Std 952).
The Gauss-Markov bias b' = -b / tau + w is discretised exactly:
b[k+1] = exp(-dt / tau) b[k] + sigma sqrt(1 - exp(-2 dt / tau)) w[k], started in its stationary
distribution. Settings are frozen dataclasses in SI units; state lives in ``SensorSimulator``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation

from firmware_emu.motion import EarthField, Scenario, kinematics
from protocol import sensors
from protocol.recording import ACCEL_FIELDS, GYRO_FIELDS, MAG_FIELDS, TEMP_FIELD, Recording

DEG = math.pi / 180.0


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


@dataclass(frozen=True)
class SensorConfig:
    """The sensor settings the firmware applies, read from the parameter table."""

    odr_hz: float = 100.0
    gyro_fsr_dps: int = 2000
    accel_fsr_g: int = 2
    dlpf_hz: float = 41.0
    mag_odr_hz: float = 100.0
    mag_bits: int = 16

    @classmethod
    def from_params(cls, p: dict) -> "SensorConfig":
        return cls(odr_hz=p["IMU_ODR_HZ"], gyro_fsr_dps=int(p["IMU_GYRO_FSR"]),
                   accel_fsr_g=int(p["IMU_ACCEL_FSR"]), dlpf_hz=p["IMU_DLPF_HZ"],
                   mag_odr_hz=p["MAG_ODR_HZ"], mag_bits=int(p["MAG_BITS"]))

    @property
    def period_usec(self) -> int:
        return int(round(1e6 / self.odr_hz))


def _dlpf_alpha(bandwidth_hz: float, rate_hz: float) -> float:
    """First-order low-pass coefficient for the DLPF; 1 (no filtering) at or above Nyquist."""
    if bandwidth_hz >= rate_hz / 2:
        return 1.0
    return 1.0 - math.exp(-2 * math.pi * bandwidth_hz / rate_hz)


class SensorSimulator:
    """Turns a motion scenario into sensor samples, block after block, with continuous state
    (Gauss-Markov biases, DLPF memory, magnetometer hold) and one seeded random generator."""

    def __init__(self, scenario: Scenario, model: SensorModel, seed: int = 0):
        self.scenario = scenario
        self.model = model
        self.rng = np.random.default_rng(seed)
        self._gm = {name: self.rng.normal(0.0, 1.0, 3) * getattr(model, name).gm_sigma
                    for name in ("gyro", "accel")}
        self._dlpf: dict[str, np.ndarray | None] = {"gyro": None, "accel": None}
        self._mag_index = -1
        self._mag_value = np.zeros(3)
        self._mag_dcm = Rotation.from_rotvec(np.radians(model.mag.misalignment_deg)).as_matrix()

    def _gauss_markov(self, name: str, n: int, dt: float) -> np.ndarray:
        errors: TriadErrors = getattr(self.model, name)
        if errors.gm_sigma == 0.0:
            return np.zeros((n, 3))
        a = math.exp(-dt / errors.gm_tau_s)
        gain = errors.gm_sigma * math.sqrt(1 - a * a)
        w = self.rng.standard_normal((n, 3))
        out, zf = lfilter([gain], [1.0, -a], w, axis=0, zi=(a * self._gm[name])[None, :])
        self._gm[name] = out[-1]
        return out

    def _triad(self, name: str, ideal: np.ndarray, temp: np.ndarray, cfg: SensorConfig,
               scale: float) -> np.ndarray:
        errors: TriadErrors = getattr(self.model, name)
        n = ideal.shape[0]
        dt = 1.0 / cfg.odr_hz
        value = (ideal + np.asarray(errors.bias) + self._gauss_markov(name, n, dt)
                 + np.outer(temp - self.model.thermal.reference_degc, errors.temp_coeff))
        if errors.white_density:
            value += self.rng.standard_normal((n, 3)) * errors.white_density * math.sqrt(cfg.odr_hz)
        alpha = _dlpf_alpha(cfg.dlpf_hz, cfg.odr_hz)
        if alpha < 1.0:
            state = self._dlpf[name]
            if state is None:
                state = value[0]
            value, _ = lfilter([alpha], [1.0, alpha - 1.0], value, axis=0,
                               zi=((1 - alpha) * state)[None, :])
        self._dlpf[name] = value[-1]
        return sensors.counts_to_si(sensors.quantise(value, scale), scale)

    def sample(self, time_usec: np.ndarray, cfg: SensorConfig) -> Recording:
        """Samples at device times time_usec (int64, evenly spaced at the configured rate)."""
        t = np.asarray(time_usec, dtype=np.int64)
        t_s = t * 1e-6
        n = t.size
        kin = kinematics(self.scenario, t_s, self.model.earth_field, self.model.gravity)
        temp_true = self.model.thermal.at(t_s)
        temp = temp_true + self.rng.standard_normal(n) * self.model.thermal.noise_degc
        temp_wire = sensors.counts_to_si(
            sensors.quantise(temp - sensors.TEMP_OFFSET_DEGC, sensors.temp_scale()),
            sensors.temp_scale()) + np.float32(sensors.TEMP_OFFSET_DEGC)
        gyro = self._triad("gyro", kin.omega_body, temp_true, cfg, sensors.gyro_scale(cfg.gyro_fsr_dps))
        accel = self._triad("accel", kin.specific_force, temp_true, cfg,
                            sensors.accel_scale(cfg.accel_fsr_g))
        mag, fresh = self._magnetometer(t_s, kin.field_body, cfg)
        fields = np.full(n, ACCEL_FIELDS | GYRO_FIELDS | TEMP_FIELD, np.uint16)
        fields[fresh] |= MAG_FIELDS
        return Recording(time_usec=t, gyro=gyro, accel=accel, mag=mag, temperature=temp_wire,
                         fields_updated=fields, truth_q=kin.q)

    def _magnetometer(self, t_s: np.ndarray, field_body: np.ndarray, cfg: SensorConfig):
        """AK8963 readings, new at each multiple of 1/mag_odr, held in between."""
        index = np.floor(t_s * cfg.mag_odr_hz + 1e-9).astype(np.int64)
        fresh = index != np.concatenate(([self._mag_index], index[:-1]))
        m = self.model.mag
        rows = np.flatnonzero(fresh)
        reading = field_body[rows] @ self._mag_dcm.T + np.asarray(m.hard_iron_gauss)
        if m.noise_gauss:
            reading += self.rng.standard_normal(reading.shape) * m.noise_gauss
        scale = sensors.mag_scale(cfg.mag_bits)
        reading = sensors.counts_to_si(sensors.mag_counts(reading, cfg.mag_bits), scale)
        out = np.empty((t_s.size, 3))
        # each sample carries the latest reading: index into [previous hold, new readings...]
        held = np.vstack([self._mag_value[None, :], reading])
        out[:] = held[np.cumsum(fresh)]
        if rows.size:
            self._mag_value = reading[-1].astype(np.float64)
            self._mag_index = int(index[-1])
        return out, fresh
