"""A recording's site and the filter settings for it: the place's declination, the board's hard
iron (its manifest) and the board's low-pass filter (its parameters) come with a recording, never
from tuned parameters; and the recording loaded as every analysis program loads it (screened, its
warnings said through a callback).
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings

import numpy as np

from host.ahrs.settings import read_toml
from protocol import RazorError, Recording, TlogWarning
from protocol.manifest import manifest_path, read_manifest, score_mask
from protocol.screen import screened
from protocol.sensors import GYRO_DLPF_DELAY_S


@dataclasses.dataclass(frozen=True)
class Site:
    """A place's and a board's constants, which come with a recording, never from tuned
    parameters: the declination (deg, magnetic north east of true north), the magnetometer's
    hard iron (gauss) and the gyro's low-pass bandwidth (``IMU_DLPF_HZ``, Hz), whose group delay
    the MEKF compensates; None: the recording does not say."""

    declination_deg: float | None = None
    hard_iron_gauss: tuple[float, float, float] | None = None
    dlpf_hz: float | None = None

    @property
    def gyro_delay_s(self) -> float | None:
        """The gyro's group delay at the board's low-pass (the MPU-9250 register map's table,
        ``protocol.sensors.GYRO_DLPF_DELAY_S``); None when the recording does not say it, or
        says a bandwidth the table does not have."""
        return None if self.dlpf_hz is None else GYRO_DLPF_DELAY_S.get(float(self.dlpf_hz))


def recording_manifest(tlog_path) -> dict | None:
    """The manifest beside a tlog, validated (``protocol.manifest.SCHEMA``); None when there is
    none. A manifest that is there but malformed is ManifestError, one line naming the field."""
    path = manifest_path(tlog_path)
    if not os.path.exists(path):
        return None
    return read_manifest(path)


def recording_site(tlog_path, rec: Recording) -> Site:
    """What the manifest beside a tlog says of its site (``site``: razor-sim and razor-import write
    it; for an emulated recording without one, the simulated field's), and the board's low-pass
    from the recording's own parameters (rec, loaded from that tlog: its PARAM_VALUEs). A real
    board's log does not know its place: --declination gives it."""
    dlpf = (rec.meta.get("params") or {}).get("IMU_DLPF_HZ")
    dlpf = float(dlpf) if _finite(dlpf) else None
    manifest = recording_manifest(tlog_path)
    if manifest is None:
        return Site(dlpf_hz=dlpf)
    emulated = emulator_site(manifest.get("emulator"))
    site = manifest.get("site", {})
    declination = float(site["declination_deg"]) if "declination_deg" in site else emulated.declination_deg
    return Site(declination, _triad(site.get("hard_iron_gauss")) or emulated.hard_iron_gauss, dlpf)


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _triad(value) -> tuple[float, float, float] | None:
    if isinstance(value, (list, tuple)) and len(value) == 3 and all(_finite(v) for v in value):
        return tuple(float(v) for v in value)
    return None


def emulator_site(stats) -> Site:
    """The emulated board's site, from its counters (--stats) or a manifest's ``emulator``: its
    simulated field's declination and its simulated magnetometer's hard iron."""
    try:
        model = stats["sensor_model"]
    except (KeyError, TypeError):
        return Site()
    try:
        declination = model["earth_field"]["declination_deg"]
    except (KeyError, TypeError):
        declination = None
    try:
        hard_iron = _triad(model["mag"]["hard_iron_gauss"])
    except (KeyError, TypeError):
        hard_iron = None
    return Site(float(declination) if _finite(declination) else None, hard_iron)


@dataclasses.dataclass(frozen=True)
class TruthBias:
    """The gyro bias an emulated board's sensor model gave its recording: ``rad_s`` (N, 3), its
    turn-on bias plus its temperature coefficients times the recorded temperature's distance from
    the model's reference; ``wander_rad_s``, the standard deviation of the Gauss-Markov wander on
    top of it, which the recording does not keep."""

    rad_s: np.ndarray
    wander_rad_s: float


def emulator_gyro_bias(stats, temperature_degc: np.ndarray) -> TruthBias | None:
    """The gyro bias of an emulated board (its counters or a manifest's ``emulator``: its sensor
    model) at the recorded temperatures; None when there is no complete sensor model."""
    try:
        model = stats["sensor_model"]
        gyro, reference = model["gyro"], model["thermal"]["reference_degc"]
        bias, coeff, wander = _triad(gyro["bias"]), _triad(gyro["temp_coeff"]), gyro["gm_sigma"]
    except (KeyError, TypeError):
        return None
    if bias is None or coeff is None or not (_finite(reference) and _finite(wander)):
        return None
    drift = np.outer(np.asarray(temperature_degc, dtype=np.float64) - reference, coeff)
    return TruthBias(np.asarray(bias) + drift, float(wander))


def recording_truth_bias(tlog_path, rec: Recording) -> TruthBias | None:
    """The gyro bias the manifest beside a tlog knows (a simulated or emulated recording's), at
    rec's temperatures (rec: loaded from that tlog); None for a real board's."""
    manifest = recording_manifest(tlog_path)
    return None if manifest is None else emulator_gyro_bias(manifest.get("emulator"), rec.temperature)


def load_recording(path: str, warn, float32: bool = False) -> Recording:
    """A tlog as a Recording without the samples no sensor could have given (``protocol.screen``:
    out of range, not finite, impossible times); its loader's warnings and a line naming what was
    left out go to warn, one line each. RazorError when no sample is left. float32: the samples as
    the wire's float32 (``Recording.from_tlog``)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", TlogWarning)
        rec = Recording.from_tlog(path, float32=float32)
    for w in caught:
        warn(str(w.message))
    rec, found = screened(rec)
    if found.line():
        warn(f"{path}: {found.line()}")
    if len(rec) == 0:
        raise RazorError(f"{path}: no sample a sensor could have given ({found.line()})")
    return rec


def filter_settings(module, params_path: str | None, declination_deg: float | None,
                    site: Site, note, where: str = "the recording"):
    """The filter's settings: the parameter file, else the filter's defaults. The declination,
    the hard iron and the gyro delay, constants of a place and a board and not of the filter: the
    command line's declination, else the recording's own (its ``site``), else the parameter file's;
    the parameter file's gyro delay, else the recording's low-pass's (``gyro_delay``); each choice
    that overrides or assumes one says so in one line (declination still None: not given, heading
    magnetic)."""
    settings = module.read_settings(params_path) if params_path else module.Settings()
    return with_site(settings, params_path, declination_deg, site, note, where)


def with_site(settings, params_path: str | None, declination_deg: float | None, site: Site, note,
              where: str = "the recording"):
    """settings (read from params_path, or None) with the site's constants, as ``filter_settings``
    chooses them."""
    in_file = None if settings.declination_rad is None else math.degrees(settings.declination_rad)
    chosen = in_file
    if declination_deg is not None:
        chosen = declination_deg
        if site.declination_deg is not None and abs(site.declination_deg - declination_deg) > 0.05:
            note(f"{where} says declination {site.declination_deg:g} deg; using the {declination_deg:g} deg "
                 "given by --declination")
    elif site.declination_deg is not None:
        chosen = site.declination_deg
        if in_file is not None and abs(in_file - site.declination_deg) > 0.05:
            note(f"declination {site.declination_deg:g} deg from {where}, not the {in_file:g} deg of "
                 f"{params_path} (a place's declination comes with its recording)")
        elif in_file is None:
            note(f"declination {site.declination_deg:g} deg from {where}")
    elif in_file is not None:
        note(f"{where} does not say its declination: assuming the {in_file:g} deg of {params_path} "
             "(give --declination DEG for this place)")
    changes = {}
    if chosen != in_file:
        changes["declination_rad"] = math.radians(chosen)
    if site.hard_iron_gauss is not None and tuple(site.hard_iron_gauss) != tuple(settings.mag_hard_iron_gauss):
        if any(settings.mag_hard_iron_gauss):
            note(f"hard iron from {where}, not the one of {params_path}")
        changes["mag_hard_iron_gauss"] = tuple(site.hard_iron_gauss)
    if hasattr(settings, "gyro_delay_s"):
        delay, source = gyro_delay(settings, params_path, site, where)
        board = site.gyro_delay_s
        if source == params_path and board is not None and not math.isclose(delay, board, abs_tol=1e-6):
            note(f"gyro delay {delay * 1e3:.2f} ms from {params_path}, not the {board * 1e3:.2f} ms of "
                 f"{where}'s {site.dlpf_hz:g} Hz low-pass (IMU_DLPF_HZ, MPU-9250 datasheet)")
        if delay != settings.gyro_delay_s:
            changes["gyro_delay_s"] = delay
    return dataclasses.replace(settings, **changes) if changes else settings


def gyro_delay(settings, params_path: str | None, site: Site, where: str = "the recording") -> tuple[float, str]:
    """The gyro delay (s) for settings that have one, and where it comes from: the parameter file
    when it gives ``[sensor] delay_s``, else the datasheet's at the recording's low-pass
    (``IMU_DLPF_HZ``), else the settings' default (the firmware's default 41 Hz low-pass's)."""
    section, key = next((section, key) for section, keys in type(settings).SCHEMA.items()
                        for key, (name, *_) in keys.items() if name == "gyro_delay_s")
    if params_path and key in read_toml(params_path).get(section, {}):
        return settings.gyro_delay_s, params_path
    if site.gyro_delay_s is not None:
        return site.gyro_delay_s, f"{where}'s IMU_DLPF_HZ {site.dlpf_hz:g} Hz (MPU-9250 datasheet)"
    return settings.gyro_delay_s, f"the default: {where} does not say its IMU_DLPF_HZ"


def recording_score_mask(tlog_path: str, rec: Recording):
    """The samples that count in the error, from the manifest beside the tlog (an imported
    dataset's ``score_mask``, such as BROAD's movement phase); None: all of them. A malformed
    manifest is ManifestError (one line)."""
    return score_mask(recording_manifest(tlog_path), rec.time_usec)
