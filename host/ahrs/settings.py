"""Settings of the thesis EKF: the nine tunable noise parameters by name and unit, and the fixed ones.

Inside the code the values are SI (s, rad, rad/s); the TOML that people edit, that ``razor-noise``
writes as the nominal design point and that ``razor-tune`` writes as its result, holds degrees, with
the unit in every key:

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
    p0_bias_deg_s = 1.0
    declination_deg = 5.0           # absent: 0 (heading is magnetic)
    latitude_deg = 45.0              # absent: no Earth-rate compensation
    gap_s = 0.1

The tuner's genes are ``TUNABLE`` in this order, each named (the thesis's text orders its design
vector two different ways; nothing here relies on order alone).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields, replace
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


# Limits: a bias correlation time between 1 s and about 3 h (beyond, a seven-hour log cannot tell
# it from a random walk); a bias instability of 0.0001-1 deg/s (an MPU-9250's is 0.003-0.03); an
# angle noise of 0.02-10 deg (an accelerometer's tilt noise per sample is 0.02-0.1 deg, a
# magnetometer's heading a few tenths; beyond 10 deg the sensor is ignored).
TUNABLE: tuple[Tunable, ...] = tuple(
    [Tunable(f"gm_tau_{a}_s", "gm_tau_s", i, "gyro_bias", "gm_tau_s", 1.0, "s", (1.0, 1e4))
     for i, a in enumerate("xyz")]
    + [Tunable(f"gm_sigma_{a}_deg_s", "gm_sigma_rad_s", i, "gyro_bias", "gm_sigma_deg_s", DEG, "deg/s",
               (1e-4, 1.0)) for i, a in enumerate("xyz")]
    + [Tunable(f"r_{n}_deg", f"r_{n}_rad", None, "measurement", f"r_{n}_deg", DEG, "deg", (0.02, 10.0))
       for n in ("roll", "pitch", "heading")])
TUNABLE_NAMES = tuple(t.name for t in TUNABLE)


class FilterSettings:
    """What every filter's settings (a frozen dataclass, SI inside) share: the tunables by name
    (``TUNABLE``), the TOML layout (``SCHEMA``: section -> key -> (field, scale to SI, length,
    required)) and the filter's name in ``host.ahrs.FILTERS`` (``FILTER``)."""

    TUNABLE: ClassVar[tuple[Tunable, ...]] = ()
    SCHEMA: ClassVar[dict] = {}
    FILTER: ClassVar[str] = ""
    DEFAULTS: ClassVar[str] = ""  # what the default settings are, in a few words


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


@dataclass(frozen=True)
class ThesisSettings(FilterSettings):
    """The thesis EKF's settings (SI). Tunable: gm_tau_s (3) s, gm_sigma_rad_s (3) rad/s (the
    stationary standard deviation of the gyro bias), r_roll_rad, r_pitch_rad, r_heading_rad (angle
    noise standard deviations). Fixed: gyro_white_rad_s_rt_hz (3) rate white-noise density
    (rad/s/sqrt(Hz), the angle random walk), p0_attitude_rad and p0_bias_rad_s (initial standard
    deviations), declination_rad (magnetic north east of true north; None: not given, taken as
    0, so heading is magnetic), latitude_rad (None: no Earth-rate compensation), gap_s (a time step longer than this is a gap, bridged)."""

    TUNABLE: ClassVar[tuple[Tunable, ...]] = TUNABLE
    FILTER: ClassVar[str] = "thesis"
    DEFAULTS: ClassVar[str] = "the thesis's simulation design point (GM 0.01 deg/s, 100 s; R 0.5 deg)"

    gm_tau_s: tuple[float, float, float] = (100.0, 100.0, 100.0)
    gm_sigma_rad_s: tuple[float, float, float] = (0.01 * DEG,) * 3
    r_roll_rad: float = 0.5 * DEG
    r_pitch_rad: float = 0.5 * DEG
    r_heading_rad: float = 0.5 * DEG
    gyro_white_rad_s_rt_hz: tuple[float, float, float] = (0.005 * DEG,) * 3
    p0_attitude_rad: float = 5.0 * DEG
    p0_bias_rad_s: float = 1.0 * DEG
    declination_rad: float | None = None
    latitude_rad: float | None = None
    gap_s: float = 0.1
    mag_hard_iron_gauss: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("gm_tau_s", "gm_sigma_rad_s", "gyro_white_rad_s_rt_hz", "mag_hard_iron_gauss"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != 3:
                raise SettingsError(f"{name} needs three values (x, y, z), got {len(value)}")
            object.__setattr__(self, name, value)
        checks = [("gm_tau_s", self.gm_tau_s), ("gm_sigma_rad_s", self.gm_sigma_rad_s),
                  ("r_roll_rad", (self.r_roll_rad,)), ("r_pitch_rad", (self.r_pitch_rad,)),
                  ("r_heading_rad", (self.r_heading_rad,)), ("p0_attitude_rad", (self.p0_attitude_rad,)),
                  ("p0_bias_rad_s", (self.p0_bias_rad_s,)), ("gap_s", (self.gap_s,))]
        for name, values in checks:
            if not all(math.isfinite(v) and v > 0 for v in values):
                raise SettingsError(f"{name} must be positive and finite, not {list(values)}")
        if not all(math.isfinite(v) and v >= 0 for v in self.gyro_white_rad_s_rt_hz):
            raise SettingsError(f"gyro_white_rad_s_rt_hz must be >= 0, not {list(self.gyro_white_rad_s_rt_hz)}")
        if self.declination_rad is not None and not abs(self.declination_rad) <= math.pi:
            raise SettingsError(f"declination must be within +-180 degrees, not {math.degrees(self.declination_rad):g}")
        if self.latitude_rad is not None and not abs(self.latitude_rad) <= math.pi / 2:
            raise SettingsError(f"latitude must be within +-90 degrees, not {math.degrees(self.latitude_rad):g}")


# --- TOML -------------------------------------------------------------------------------------

# section -> key -> (settings field, scale to SI, length (3 for per-axis, 1 for scalar), required)
_SCHEMA: dict[str, dict[str, tuple[str, float, int, bool]]] = {
    "gyro_bias": {"gm_tau_s": ("gm_tau_s", 1.0, 3, False),
                  "gm_sigma_deg_s": ("gm_sigma_rad_s", DEG, 3, False)},
    "measurement": {"r_roll_deg": ("r_roll_rad", DEG, 1, True),
                    "r_pitch_deg": ("r_pitch_rad", DEG, 1, True),
                    "r_heading_deg": ("r_heading_rad", DEG, 1, True)},
    "sensor": {"gyro_white_deg_s_rt_hz": ("gyro_white_rad_s_rt_hz", DEG, 3, True)},
    "filter": {"p0_attitude_deg": ("p0_attitude_rad", DEG, 1, False),
               "p0_bias_deg_s": ("p0_bias_rad_s", DEG, 1, False),
               "declination_deg": ("declination_rad", DEG, 1, False),
               "latitude_deg": ("latitude_rad", DEG, 1, False),
               "gap_s": ("gap_s", 1.0, 1, False)},
    "magnetometer": {"hard_iron_gauss": ("mag_hard_iron_gauss", 1.0, 3, False)},
}


ThesisSettings.SCHEMA = _SCHEMA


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


def settings_toml(settings: FilterSettings, comment: str = "") -> str:
    """The settings as TOML in the units of ``read_settings`` (round-trips exactly to 1e-12)."""
    _SCHEMA = type(settings).SCHEMA
    by_field = {f.name: getattr(settings, f.name) for f in fields(settings)}
    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    for section, keys in _SCHEMA.items():
        body = []
        for key, (name, scale, length, _) in keys.items():
            value = by_field[name]
            if value is None or (name == "mag_hard_iron_gauss" and not any(value)):
                continue  # not given (a zero hard iron is the default)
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
MEKF_TUNABLE: tuple[Tunable, ...] = (
    Tunable("gyro_noise_deg_s_rt_hz", "gyro_noise_rad_s_rt_hz", None, "sensor", "gyro_noise_deg_s_rt_hz", DEG,
            "deg/s/rtHz", (1e-3, 0.1)),
    Tunable("bias_sigma_deg_s", "bias_sigma_rad_s", None, "gyro_bias", "sigma_deg_s", DEG, "deg/s", (1e-4, 1.0)),
    Tunable("bias_tau_s", "bias_tau_s", None, "gyro_bias", "tau_s", 1.0, "s", (10.0, 1e5)),
    Tunable("accel_sigma_deg", "accel_sigma_rad", None, "accelerometer", "sigma_deg", DEG, "deg", (0.05, 20.0)),
    Tunable("accel_gate", "accel_gate", None, "accelerometer", "gate", 1.0, "of g", (0.02, 0.5)),
    Tunable("mag_sigma_deg", "mag_sigma_rad", None, "magnetometer", "sigma_deg", DEG, "deg", (0.1, 30.0)),
    Tunable("mag_norm_gate", "mag_norm_gate", None, "magnetometer", "norm_gate", 1.0, "of the norm", (0.02, 0.5)),
    Tunable("mag_dip_gate_deg", "mag_dip_gate_rad", None, "magnetometer", "dip_gate_deg", DEG, "deg", (1.0, 30.0)),
    Tunable("rest_gyro_deg_s", "rest_gyro_rad_s", None, "rest", "gyro_deg_s", DEG, "deg/s", (0.05, 1.0)),
    Tunable("rest_accel", "rest_accel", None, "rest", "accel", 1.0, "of g", (0.002, 0.05)),
    Tunable("accel_tau_s", "accel_tau_s", None, "accelerometer", "tau_s", 1.0, "s", (0.05, 10.0)),
    Tunable("gyro_rate_noise_rt_s", "gyro_rate_noise_rt_s", None, "sensor", "rate_noise_rt_s", 1.0,
            "rad/s/rtHz per rad/s", (1e-5, 3e-3)),
)


@dataclass(frozen=True)
class MekfSettings(FilterSettings):
    """The MEKF's settings (SI). Tunable: gyro_noise_rad_s_rt_hz (rate white-noise density),
    bias_sigma_rad_s and bias_tau_s (the bias's Gauss-Markov model), accel_sigma_rad (direction
    noise of the direction of the specific force), accel_tau_s (the force is low-passed in NED with
    this time constant, so that linear accelerations average out) and accel_gate (relative
    deviation of its norm from g beyond which the accelerometer is skipped), mag_sigma_rad (heading noise of a horizontal field), mag_norm_gate
    and mag_dip_gate_rad (departures of the field's norm, relative, and dip from the reference that
    reject a sample), rest_gyro_rad_s and rest_accel (rest thresholds), gyro_rate_noise_rt_s (the
    rate noise that grows with the rate: density gyro_rate_noise_rt_s * |w| in rad/s/sqrt(Hz), for
    the scale-factor and cross-axis errors a fast turn brings out). Fixed: p0_attitude_rad,
    p0_bias_rad_s, declination_rad (None: 0, heading magnetic), gap_s, rest_time_s (rest this long
    before the bias is measured), mag_recover_s (rejections this long adopt the current field),
    mag_hard_iron_gauss, update_period_s (the measurement updates run at most this often; the
    propagation on every sample: 100 Hz data is updated at every sample, BROAD's 285 Hz at every
    third), gyro_delay_s (the gyro's group delay behind its time stamps, compensated in the
    propagation: 5.9 ms, the MPU-9250's at the firmware's default 41 Hz low-pass, datasheet
    register map DLPF_CFG = 3; 0 for point samples, as an ideal simulation has), accel_still_dev
    (the accelerometer teaches the bias only where the specific force has stayed within this share
    of g of g in size and of its low-passed value in NED for half a second, and its direction
    within a degree of the predicted vertical: a sustained acceleration tilts the low-passed
    force, and a bias learned from that tilt turns the attitude long after), accel_reject_rad and
    accel_recover_s (a sustained acceleration: where the low-passed force's direction departs from
    its slow average, five times accel_tau_s, by more than accel_reject_rad, it is rejected until
    the two have agreed for accel_recover_s; meanwhile the bias is kept out and the average nearer
    the predicted vertical is measured)."""

    TUNABLE: ClassVar[tuple[Tunable, ...]] = MEKF_TUNABLE
    FILTER: ClassVar[str] = "mekf"
    DEFAULTS: ClassVar[str] = "the MEKF's defaults (gyro 0.01 deg/s/rtHz, accelerometer 1 deg, magnetometer 2 deg)"

    gyro_noise_rad_s_rt_hz: float = 0.01 * DEG
    bias_sigma_rad_s: float = 0.01 * DEG
    bias_tau_s: float = 300.0
    accel_sigma_rad: float = 1.0 * DEG
    accel_gate: float = 0.1
    mag_sigma_rad: float = 2.0 * DEG
    mag_norm_gate: float = 0.1
    mag_dip_gate_rad: float = 5.0 * DEG
    rest_gyro_rad_s: float = 0.5 * DEG
    rest_accel: float = 0.03
    accel_tau_s: float = 2.0
    p0_attitude_rad: float = 5.0 * DEG
    p0_bias_rad_s: float = 1.0 * DEG
    declination_rad: float | None = None
    gap_s: float = 0.1
    rest_time_s: float = 1.5
    mag_recover_s: float = 60.0
    mag_hard_iron_gauss: tuple[float, float, float] = (0.0, 0.0, 0.0)
    update_period_s: float = 0.009
    gyro_rate_noise_rt_s: float = 0.0002
    gyro_delay_s: float = 0.0059
    accel_still_dev: float = 0.02
    accel_reject_rad: float = 5.0 * DEG
    accel_recover_s: float = 8.0

    def __post_init__(self) -> None:
        value = tuple(float(v) for v in self.mag_hard_iron_gauss)
        if len(value) != 3:
            raise SettingsError(f"mag_hard_iron_gauss needs three values (x, y, z), got {len(value)}")
        object.__setattr__(self, "mag_hard_iron_gauss", value)
        for name in [t.field for t in MEKF_TUNABLE] + ["p0_attitude_rad", "p0_bias_rad_s", "gap_s",
                                                       "rest_time_s", "mag_recover_s", "update_period_s",
                                                       "accel_still_dev", "accel_reject_rad", "accel_recover_s"]:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise SettingsError(f"{name} must be positive and finite, not {v}")
        if self.declination_rad is not None and not abs(self.declination_rad) <= math.pi:
            raise SettingsError(f"declination must be within +-180 degrees, not {math.degrees(self.declination_rad):g}")
        if not (math.isfinite(self.gyro_delay_s) and 0.0 <= self.gyro_delay_s <= 0.1):
            raise SettingsError(f"gyro_delay_s must be within 0 and 0.1 s, not {self.gyro_delay_s:g}")


MekfSettings.SCHEMA = {
    "sensor": {"gyro_noise_deg_s_rt_hz": ("gyro_noise_rad_s_rt_hz", DEG, 1, True),
               "rate_noise_rt_s": ("gyro_rate_noise_rt_s", 1.0, 1, False),
               "delay_s": ("gyro_delay_s", 1.0, 1, False)},
    "gyro_bias": {"sigma_deg_s": ("bias_sigma_rad_s", DEG, 1, True), "tau_s": ("bias_tau_s", 1.0, 1, True)},
    "accelerometer": {"sigma_deg": ("accel_sigma_rad", DEG, 1, True), "gate": ("accel_gate", 1.0, 1, True),
                      "tau_s": ("accel_tau_s", 1.0, 1, True),
                      "still_dev": ("accel_still_dev", 1.0, 1, False),
                      "reject_deg": ("accel_reject_rad", DEG, 1, False),
                      "recover_s": ("accel_recover_s", 1.0, 1, False)},
    "magnetometer": {"sigma_deg": ("mag_sigma_rad", DEG, 1, True), "norm_gate": ("mag_norm_gate", 1.0, 1, True),
                     "dip_gate_deg": ("mag_dip_gate_rad", DEG, 1, True),
                     "hard_iron_gauss": ("mag_hard_iron_gauss", 1.0, 3, False)},
    "rest": {"gyro_deg_s": ("rest_gyro_rad_s", DEG, 1, True), "accel": ("rest_accel", 1.0, 1, True),
             "time_s": ("rest_time_s", 1.0, 1, False)},
    "filter": {"p0_attitude_deg": ("p0_attitude_rad", DEG, 1, False),
               "p0_bias_deg_s": ("p0_bias_rad_s", DEG, 1, False),
               "declination_deg": ("declination_rad", DEG, 1, False),
               "gap_s": ("gap_s", 1.0, 1, False), "mag_recover_s": ("mag_recover_s", 1.0, 1, False),
               "update_period_s": ("update_period_s", 1.0, 1, False)},
}
