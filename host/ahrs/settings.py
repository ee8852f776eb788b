"""The filters' settings: each parameter declared once (``param``), with its default (SI), its place
in the TOML people edit (section, key, unit scale), its check and, for a tunable one, the tuner's
name, unit and limits; a filter's settings class is a frozen dataclass of such fields
(``declared``), its TOML layout (``SCHEMA``) and genes (``TUNABLE``, in field order) derived.

Inside the code the values are SI (s, rad, rad/s); the TOML that ``razor-noise`` writes as the
nominal design point and ``razor-tune`` as its result holds degrees, the unit in every key, e.g. the
thesis EKF's:

    [gyro_bias]                      # first-order Gauss-Markov per axis (x, y, z); absent (as
    gm_tau_s = [100, 100, 100]       # razor-noise leaves it from a short record): these defaults
    gm_sigma_deg_s = [0.01, 0.01, 0.01]
    [measurement]                    # angle noise (standard deviation) of the derived angles
    r_roll_deg = 0.5
    r_pitch_deg = 0.5
    r_heading_deg = 0.5
    [sensor]
    gyro_white_deg_s_rt_hz = [0.005, 0.005, 0.005]
    [filter]                         # optional; defaults below
    p0_attitude_deg = 5.0
    declination_deg = 5.0            # absent: 0 (heading is magnetic)
    latitude_deg = 45.0              # absent: no Earth-rate compensation
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from typing import ClassVar

import numpy as np

from protocol.errors import RazorError
from protocol.schema import TOML, List, Num, Table, check, parse

DEG = math.pi / 180.0


class SettingsError(RazorError):
    """A parameter file is unreadable, has an unknown or missing key, or a value out of range."""


@dataclass(frozen=True)
class Tunable:
    """One tunable parameter: settings field (SI) and axis, TOML section and key, TOML unit scale
    (TOML value * scale = SI value), its unit, and ``limits``: the range (in that unit) where the
    filter still means what it says, which no search may leave (a rest threshold of several deg/s
    calls a turning board at rest; a measurement noise of 0.001 deg trusts an accelerometer
    that shakes)."""

    name: str
    field: str
    axis: int | None
    section: str
    key: str
    scale: float
    unit: str
    limits: tuple[float, float] = (0.0, math.inf)


POSITIVE, NONNEGATIVE = "positive", "nonnegative"  # a value's check (or a (low, high) range, or None)


def param(default, section: str, key: str, scale: float = 1.0, *, required: bool = False, check=POSITIVE,
          tunable: tuple | None = None):
    """A settings field: its default (SI; a 3-tuple for one value per axis), its TOML section and
    key (TOML value * scale = SI), whether a parameter file must give it, its check (POSITIVE,
    NONNEGATIVE, a (low, high) range in SI, or None), and if it is tunable (tuner's name with
    ``{axis}`` for a per-axis one, unit, limits in that unit)."""
    return field(default=default, metadata=dict(section=section, key=key, scale=scale, required=required,
                                                check=check, tunable=tunable))


def declared(cls):
    """A frozen-dataclass settings class with its TOML layout (``SCHEMA``: section -> key ->
    (field, scale to SI, length, required)) and its tunables (``TUNABLE``) from its fields."""
    schema: dict = {}
    tunables = []
    for f in fields(cls):
        if not f.metadata:
            continue
        md = f.metadata
        length = 3 if isinstance(f.default, tuple) else 1
        schema.setdefault(md["section"], {})[md["key"]] = (f.name, md["scale"], length, md["required"])
        if md["tunable"]:
            name, unit, limits = md["tunable"]
            axes = enumerate("xyz") if length == 3 else [(None, "")]
            tunables += [Tunable(name.format(axis=a), f.name, i, md["section"], md["key"], md["scale"], unit, limits)
                         for i, a in axes]
    cls.SCHEMA = schema
    cls.TUNABLE = tuple(tunables)
    return cls


def _check(name: str, value, kind) -> None:
    shown = list(value) if isinstance(value, tuple) else value
    values = value if isinstance(value, tuple) else (value,)
    if kind == POSITIVE and not all(math.isfinite(v) and v > 0 for v in values):
        raise SettingsError(f"{name} must be positive and finite, not {shown}")
    if kind == NONNEGATIVE and not all(math.isfinite(v) and v >= 0 for v in values):
        raise SettingsError(f"{name} must be >= 0, not {shown}")
    if isinstance(kind, tuple) and not all(kind[0] <= v <= kind[1] for v in values):
        if name.endswith("_rad"):  # an angle: said in degrees
            raise SettingsError(f"{name.removesuffix('_rad')} must be within +-{math.degrees(kind[1]):g} degrees, "
                                f"not {math.degrees(values[0]):g}")
        raise SettingsError(f"{name} must be within {kind[0]:g} and {kind[1]:g}, not {values[0]:g}")


class FilterSettings:
    """What every filter's settings share: the tunables by name (``TUNABLE``), the TOML layout
    (``SCHEMA``), the filter's name in ``host.ahrs.FILTERS`` (``FILTER``) and the checks of every
    declared field (a per-axis value as a tuple of three floats)."""

    TUNABLE: ClassVar[tuple[Tunable, ...]] = ()
    SCHEMA: ClassVar[dict] = {}
    FILTER: ClassVar[str] = ""
    DEFAULTS: ClassVar[str] = ""  # what the default settings are, in a few words

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(f.default, tuple):
                value = tuple(float(v) for v in value)
                if len(value) != 3:
                    raise SettingsError(f"{f.name} needs three values (x, y, z), got {len(value)}")
                object.__setattr__(self, f.name, value)
            if value is not None and f.metadata.get("check"):
                _check(f.name, value, f.metadata["check"])

    def tunable_vector(self) -> np.ndarray:
        """The tunable values (SI) in ``TUNABLE`` order."""
        out = []
        for t in self.TUNABLE:
            v = getattr(self, t.field)
            out.append(v[t.axis] if t.axis is not None else v)
        return np.array(out, dtype=np.float64)

    def with_tunables(self, values):
        """A copy with the tunable values (SI, ``TUNABLE`` order, or a dict by name)."""
        if isinstance(values, dict):
            unknown = set(values) - {t.name for t in self.TUNABLE}
            if unknown:
                raise SettingsError(f"unknown tunable parameter {sorted(unknown)[0]!r}")
            vec = self.tunable_vector()
            for i, name in enumerate(t.name for t in self.TUNABLE):
                if name in values:
                    vec[i] = values[name]
            values = vec
        values = np.asarray(values, dtype=np.float64)
        if values.shape != (len(self.TUNABLE),):
            raise SettingsError(f"expected {len(self.TUNABLE)} tunable values, got shape {values.shape}")
        changes: dict = {}
        for t, v in zip(self.TUNABLE, values):
            if t.axis is None:
                changes[t.field] = float(v)
            else:
                cur = list(changes.get(t.field, getattr(self, t.field)))
                cur[t.axis] = float(v)
                changes[t.field] = tuple(cur)
        return replace(self, **changes)

    def tunables_in_units(self) -> dict:
        """{name: value in the unit of the name (deg, deg/s, s)} for reports and JSON."""
        return {t.name: float(v / t.scale) for t, v in zip(self.TUNABLE, self.tunable_vector())}


# Limits: a bias correlation time between 1 s and about 3 h (beyond, a seven-hour log cannot tell
# it from a random walk); a bias instability of 0.0001-1 deg/s (an MPU-9250's is 0.003-0.03); an
# angle noise of 0.02-10 deg (an accelerometer's tilt noise per sample is 0.02-0.1 deg, a
# magnetometer's heading a few tenths; beyond 10 deg the sensor is ignored).
ANGLE = (-math.pi, math.pi)


@declared
@dataclass(frozen=True)
class ThesisSettings(FilterSettings):
    """The thesis EKF's settings (SI). Tunable: gm_tau_s (3) s, gm_sigma_rad_s (3) rad/s (the
    stationary standard deviation of the gyro bias), r_roll_rad, r_pitch_rad, r_heading_rad (angle
    noise standard deviations). Fixed: gyro_white_rad_s_rt_hz (3) rate white-noise density
    (rad/s/sqrt(Hz), the angle random walk), p0_attitude_rad and p0_bias_rad_s (initial standard
    deviations), declination_rad (magnetic north east of true north; None: not given, taken as
    0, so heading is magnetic), latitude_rad (None: no Earth-rate compensation), gap_s (a time
    step longer than this is a gap, bridged), mag_hard_iron_gauss."""

    FILTER: ClassVar[str] = "thesis"
    DEFAULTS: ClassVar[str] = "the thesis's simulation design point (GM 0.01 deg/s, 100 s; R 0.5 deg)"

    gm_tau_s: tuple[float, float, float] = param((100.0,) * 3, "gyro_bias", "gm_tau_s",
                                                 tunable=("gm_tau_{axis}_s", "s", (1.0, 1e4)))
    gm_sigma_rad_s: tuple[float, float, float] = param((0.01 * DEG,) * 3, "gyro_bias", "gm_sigma_deg_s", DEG,
                                                       tunable=("gm_sigma_{axis}_deg_s", "deg/s", (1e-4, 1.0)))
    r_roll_rad: float = param(0.5 * DEG, "measurement", "r_roll_deg", DEG, required=True,
                              tunable=("r_roll_deg", "deg", (0.02, 10.0)))
    r_pitch_rad: float = param(0.5 * DEG, "measurement", "r_pitch_deg", DEG, required=True,
                               tunable=("r_pitch_deg", "deg", (0.02, 10.0)))
    r_heading_rad: float = param(0.5 * DEG, "measurement", "r_heading_deg", DEG, required=True,
                                 tunable=("r_heading_deg", "deg", (0.02, 10.0)))
    gyro_white_rad_s_rt_hz: tuple[float, float, float] = param((0.005 * DEG,) * 3, "sensor", "gyro_white_deg_s_rt_hz",
                                                               DEG, required=True, check=NONNEGATIVE)
    p0_attitude_rad: float = param(5.0 * DEG, "filter", "p0_attitude_deg", DEG)
    p0_bias_rad_s: float = param(1.0 * DEG, "filter", "p0_bias_deg_s", DEG)
    declination_rad: float | None = param(None, "filter", "declination_deg", DEG, check=ANGLE)
    latitude_rad: float | None = param(None, "filter", "latitude_deg", DEG, check=(-math.pi / 2, math.pi / 2))
    gap_s: float = param(0.1, "filter", "gap_s")
    mag_hard_iron_gauss: tuple[float, float, float] = param((0.0, 0.0, 0.0), "magnetometer", "hard_iron_gauss",
                                                            check=None)


TUNABLE = ThesisSettings.TUNABLE  # the thesis EKF's, the tuner's default
TUNABLE_NAMES = tuple(t.name for t in TUNABLE)


# --- TOML -------------------------------------------------------------------------------------

def toml_schema(cls, required: bool = True) -> Table:
    """A settings class's TOML layout (``cls.SCHEMA``) as a schema: a number for a scalar, a list
    of 3 numbers for a per-axis value; the required keys (unless not required)."""
    return Table({section: Table({key: List(Num(), length=length) if length > 1 else Num()
                                  for key, (_, _, length, _) in keys.items()},
                                 required=frozenset(k for k, (_, _, _, req) in keys.items() if req and required))
                  for section, keys in cls.SCHEMA.items()})


def settings_from_dict(doc: dict, source: str = "parameters", cls=None) -> FilterSettings:
    """Settings (of cls, default ThesisSettings) from a parsed TOML document; SettingsError names
    any unknown, missing or malformed key (``toml_schema``)."""
    cls = cls or ThesisSettings
    check(toml_schema(cls, required=False), doc, source, SettingsError, TOML)  # what is there, first
    # then what is missing (an absent section is an empty one: its required keys are missing)
    check(toml_schema(cls), {**{section: {} for section in cls.SCHEMA}, **doc}, source, SettingsError, TOML)
    values: dict = {}
    for section, keys in cls.SCHEMA.items():
        for key, (name, scale, length, _) in keys.items():
            if key in doc.get(section, {}):
                raw = doc[section][key]
                values[name] = tuple(float(v) * scale for v in raw) if length > 1 else float(raw) * scale
    try:
        return cls(**values)
    except SettingsError as exc:
        raise SettingsError(f"{source}: {exc}") from None


def read_toml(path) -> dict:
    """A TOML file as a dict; SettingsError with one line for a missing or malformed file."""
    try:
        with open(path, "rb") as f:
            return parse(lambda: tomllib.load(f), str(path), SettingsError)
    except OSError as exc:
        raise SettingsError(f"cannot read {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SettingsError(f"{path}: not valid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise SettingsError(f"{path}: not a text file (TOML is UTF-8 text)") from None


def read_settings(path, cls=None) -> FilterSettings:
    """Settings (of cls, default ThesisSettings) from a TOML file (razor-noise's nominal.toml,
    razor-tune's tuned.toml, or by hand)."""
    return settings_from_dict(read_toml(path), str(path), cls)


FROM_RECORDING = ("mag_hard_iron_gauss", "gyro_delay_s")  # a board's constants: written only when set


def settings_toml(settings: FilterSettings, comment: str = "") -> str:
    """The settings as TOML in the units of ``read_settings`` (round-trips exactly to 1e-12)."""
    schema = type(settings).SCHEMA
    by_field = {f.name: getattr(settings, f.name) for f in fields(settings)}
    default = {f.name: f.default for f in fields(settings)}
    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    for section, keys in schema.items():
        body = []
        for key, (name, scale, length, _) in keys.items():
            value = by_field[name]
            if value is None or (name in FROM_RECORDING and value == default[name]):
                continue  # not given: the recording's own (host/ahrs/site.py) is taken
            if length > 1:
                body.append(f"{key} = [{', '.join(repr(v / scale) for v in value)}]")
            else:
                body.append(f"{key} = {value / scale!r}")
        if body:
            lines += ["", f"[{section}]"] + body
    return "\n".join(lines).lstrip("\n") + "\n"


# --- the MEKF (host/ahrs/mekf.py) -------------------------------------------------------------

# Limits: a rate noise density from a tactical gyro's 0.001 to ten times a consumer MEMS gyro's;
# a bias sigma and correlation time as for the thesis EKF; accelerometer and magnetometer direction
# noise of 0.05-20 and 0.1-30 deg; gates of 2-50 % (the norm) and 1-30 deg (the dip); the rest
# detector at most 1 deg/s and 5 % of g (a board turning faster, or shaking more, is not at rest:
# above these the bias is "measured" while the board moves, which a training set can reward and
# every other recording punishes); the force's low-pass 0.05-10 s; the rate-proportional rate noise
# (the gyro's scale-factor and cross-axis errors, which grow with the rate) 1e-5-3e-3 per sqrt(Hz):
# at 3e-3 a 200 deg/s turn would triple a consumer gyro's noise.

@declared
@dataclass(frozen=True)
class MekfSettings(FilterSettings):
    """The MEKF's settings (SI). Tunable: gyro_noise_rad_s_rt_hz (rate white-noise density),
    bias_sigma_rad_s and bias_tau_s (the bias's Gauss-Markov model), accel_sigma_rad (noise of the
    direction of the specific force), accel_gate (relative deviation of its norm from g beyond which
    the accelerometer is skipped), mag_sigma_rad (heading noise of a horizontal field), mag_norm_gate
    and mag_dip_gate_rad (departures of the field's norm, relative, and dip from the reference that
    reject a sample), rest_gyro_rad_s and rest_accel (rest thresholds), accel_tau_s (the force is
    low-passed in NED with this time constant, so that linear accelerations average out),
    gyro_rate_noise_rt_s (the rate noise that grows with the rate: density gyro_rate_noise_rt_s *
    |w|). Fixed: p0_attitude_rad, p0_bias_rad_s, declination_rad (None: 0, heading magnetic), gap_s,
    rest_time_s (rest this long before the bias is measured), mag_recover_s (rejections this long
    adopt the current field), mag_hard_iron_gauss, update_period_s (the measurement updates run at
    most this often), gyro_delay_s (the gyro's group delay behind its time stamps: 5.9 ms at the
    firmware's default 41 Hz low-pass, datasheet register map DLPF_CFG = 3; the programs take the
    recording's own IMU_DLPF_HZ's unless a parameter file gives it, host/ahrs/site.py; 0 for point
    samples),
    accel_still_dev, accel_reject_rad and accel_recover_s (when the accelerometer may teach the
    bias, and when a sustained acceleration is rejected; docs/filters.md), bias_bound_rad_s (the
    gyro's largest bias per axis: the MPU-9250's initial zero-rate tolerance, +-5 deg/s, datasheet
    table 1) and witness_sigma_rad_s (the noise of the field's rotation in the body frame, over a
    second, as a measure of the bias-corrected rate)."""

    FILTER: ClassVar[str] = "mekf"
    DEFAULTS: ClassVar[str] = "the MEKF's defaults (gyro 0.01 deg/s/rtHz, accelerometer 1 deg, magnetometer 2 deg)"

    gyro_noise_rad_s_rt_hz: float = param(0.01 * DEG, "sensor", "gyro_noise_deg_s_rt_hz", DEG, required=True,
                                          tunable=("gyro_noise_deg_s_rt_hz", "deg/s/rtHz", (1e-3, 0.1)))
    bias_sigma_rad_s: float = param(0.01 * DEG, "gyro_bias", "sigma_deg_s", DEG, required=True,
                                    tunable=("bias_sigma_deg_s", "deg/s", (1e-4, 1.0)))
    bias_tau_s: float = param(300.0, "gyro_bias", "tau_s", required=True, tunable=("bias_tau_s", "s", (10.0, 1e5)))
    accel_sigma_rad: float = param(1.0 * DEG, "accelerometer", "sigma_deg", DEG, required=True,
                                   tunable=("accel_sigma_deg", "deg", (0.05, 20.0)))
    accel_gate: float = param(0.1, "accelerometer", "gate", required=True, tunable=("accel_gate", "of g", (0.02, 0.5)))
    mag_sigma_rad: float = param(2.0 * DEG, "magnetometer", "sigma_deg", DEG, required=True,
                                 tunable=("mag_sigma_deg", "deg", (0.1, 30.0)))
    mag_norm_gate: float = param(0.1, "magnetometer", "norm_gate", required=True,
                                 tunable=("mag_norm_gate", "of the norm", (0.02, 0.5)))
    mag_dip_gate_rad: float = param(5.0 * DEG, "magnetometer", "dip_gate_deg", DEG, required=True,
                                    tunable=("mag_dip_gate_deg", "deg", (1.0, 30.0)))
    rest_gyro_rad_s: float = param(0.5 * DEG, "rest", "gyro_deg_s", DEG, required=True,
                                   tunable=("rest_gyro_deg_s", "deg/s", (0.05, 1.0)))
    rest_accel: float = param(0.03, "rest", "accel", required=True, tunable=("rest_accel", "of g", (0.002, 0.05)))
    accel_tau_s: float = param(2.0, "accelerometer", "tau_s", required=True, tunable=("accel_tau_s", "s", (0.05, 10.0)))
    p0_attitude_rad: float = param(5.0 * DEG, "filter", "p0_attitude_deg", DEG)
    p0_bias_rad_s: float = param(1.0 * DEG, "filter", "p0_bias_deg_s", DEG)
    declination_rad: float | None = param(None, "filter", "declination_deg", DEG, check=ANGLE)
    gap_s: float = param(0.1, "filter", "gap_s")
    rest_time_s: float = param(1.5, "rest", "time_s")
    mag_recover_s: float = param(60.0, "filter", "mag_recover_s")
    mag_hard_iron_gauss: tuple[float, float, float] = param((0.0, 0.0, 0.0), "magnetometer", "hard_iron_gauss",
                                                            check=None)
    update_period_s: float = param(0.009, "filter", "update_period_s")
    gyro_rate_noise_rt_s: float = param(0.0002, "sensor", "rate_noise_rt_s",
                                        tunable=("gyro_rate_noise_rt_s", "rad/s/rtHz per rad/s", (1e-5, 3e-3)))
    gyro_delay_s: float = param(0.0059, "sensor", "delay_s", check=(0.0, 0.1))
    accel_still_dev: float = param(0.02, "accelerometer", "still_dev")
    accel_reject_rad: float = param(5.0 * DEG, "accelerometer", "reject_deg", DEG)
    accel_recover_s: float = param(8.0, "accelerometer", "recover_s")
    bias_bound_rad_s: float = param(5.0 * DEG, "gyro_bias", "bound_deg_s", DEG)
    witness_sigma_rad_s: float = param(0.5 * DEG, "magnetometer", "witness_sigma_deg_s", DEG)

