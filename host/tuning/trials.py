"""The recordings a tuning runs on: each loaded with its own site and the chosen reference as its
truth, the simulated training runs to add, and the checks that held-out recordings are held out.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field, replace

import numpy as np

from host.ahrs import FILTERS
from host.ahrs.site import load_recording, recording_score_mask, recording_site, with_site
from host.tuning.reference import smoothed_reference, smoother_reference
from host.tuning.space import TuningError
from protocol import RazorError, params as param_table

# the simulated training runs, in turn: a hand-held board with rests (drawn anew for every run),
# the thesis's large rotations, heading across +-180 deg at steep pitch; every run a new power-on:
# its own noise seed, a gyro turn-on bias from N(0, SIM_TURN_ON_BIAS_DEG_S) per axis and a
# declination drawn from +-SIM_DECLINATION_DEG (the filter is told it, as a user would)
SIM_MOTIONS = ("handheld", "thesis", "handheld", "heading-wrap")
SIM_DEFAULT_RUNS = 4
SIM_DURATION_S = 300.0
SIM_TURN_ON_BIAS_DEG_S = 2.0
SIM_DECLINATION_DEG = 15.0
SIM_BOARD = ("IMU_ODR_HZ", "IMU_GYRO_FSR", "IMU_ACCEL_FSR", "IMU_DLPF_HZ")  # copied from the recording

SIM_CACHE_ENV = "RAZOR_CACHE"  # the folder of the simulated runs made before, if not the user's cache

SHARED_SHARE = 0.01  # a validation recording with this share of the training samples is not held out


def _quiet(text: str) -> None:
    """A note or warning nobody asked to hear."""


@dataclass
class Trial:
    """One recording as the tuner uses it: its path, prepared measurements (with the reference as
    truth), score mask, its own settings (the nominal point with its site) and whether simulated."""

    path: str
    m: object
    mask: object
    settings: object
    simulated: bool = False
    board: dict = field(default_factory=dict)  # the board's parameters as the tlog recorded them
    rate_hz: float = 0.0  # the recording's sample rate

    @property
    def name(self) -> str:
        return os.path.basename(self.path)


def load_trial(path: str, config, *, prefer_truth: bool = False, simulated: bool = False,
               note=_quiet, warn=_quiet) -> Trial:
    """One recording with its own site (declination, hard iron, gyro delay; ``with_site``'s choices said
    through note, the loader's warnings through warn) and config's reference as its truth
    (prefer_truth: the recording's own truth where it has one, as for validation, which then
    needs one)."""
    rec = load_recording(path, warn)
    settings = with_site(config.settings, config.nominal_path, config.declination_deg, recording_site(path, rec),
                         note, os.path.basename(path))
    if settings.declination_rad is None:
        settings = replace(settings, declination_rad=0.0)
    reference = config.reference
    if reference == "smoother" and not (prefer_truth and rec.has_truth):
        rec.truth_q = smoother_reference(rec, settings.declination_rad, settings.mag_hard_iron_gauss)
    elif reference == "smoothed" and not (prefer_truth and rec.has_truth):
        rec.truth_q = smoothed_reference(rec, settings.declination_rad, settings.mag_hard_iron_gauss,
                                         config.smooth_hz)
    elif (prefer_truth or config.needs_reference) and not rec.has_truth:
        raise RazorError(f"{path} has no ground truth: tuning against truth needs it "
                         "(or --reference smoothed or smoother, or --fitness nis)")
    return Trial(path, FILTERS[config.filter].prepare_for(rec, settings), recording_score_mask(path, rec),
                 settings, simulated, dict((rec.meta or {}).get("params") or {}), rec.rate_hz)


@dataclass(frozen=True)
class SimRun:
    """One simulated training run, a new power-on of the board: the options of the device side's
    simulator (``firmware_emu.simulate.record``) and the name of its recording."""

    name: str
    motion: str
    seed: int
    declination_deg: float
    params: dict  # the board's settings (IMU_ODR_HZ, ...), as the first training recording has them
    duration_s: float = SIM_DURATION_S
    turn_on_bias_deg_s: float = SIM_TURN_ON_BIAS_DEG_S


def sim_params(board: dict) -> dict:
    """The board settings of a training recording that a simulated run copies: its rate, ranges
    and low-pass filter, where the board allows them (an imported dataset's 285 Hz is not a rate
    this board has, and is left at the default)."""
    out = {}
    for name in SIM_BOARD:
        if name in board:
            try:
                out[name] = param_table.get(name).validate(board[name])
            except RazorError:
                continue
    return out


def sim_runs(runs: int, seed: int, board: dict) -> list[SimRun]:
    """The simulated training runs: the motions in turn, seeds and declinations drawn from seed,
    the board settings of the first training recording (board)."""
    rng = np.random.default_rng([seed, 0x51A])
    params = sim_params(board)
    out = []
    for i in range(runs):
        motion = SIM_MOTIONS[i % len(SIM_MOTIONS)]
        declination = float(np.round(rng.uniform(-SIM_DECLINATION_DEG, SIM_DECLINATION_DEG), 1))
        out.append(SimRun(f"sim{i + 1:02d}_{motion}.tlog", motion, 10_000 + 100 * seed + i, declination, params))
    return out


def sim_cache() -> str:
    """Where the simulated training runs are kept once made (the simulator's cache folder, its
    runs keyed by everything that decides them): $RAZOR_CACHE, else $XDG_CACHE_HOME/razor-toolkit,
    else ~/.cache/razor-toolkit; then simulated/."""
    root = os.environ.get(SIM_CACHE_ENV) or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "razor-toolkit")
    return os.path.join(root, "simulated")


def _digest(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sample_keys(trial: Trial) -> np.ndarray:
    """One 64-bit key per sample of a trial: its time, gyro and accelerometer bits mixed."""
    rows = np.ascontiguousarray(np.column_stack([trial.m.t_s, trial.m.gyro, trial.m.accel]))
    mix = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9, 0xD6E8FEB86659FD93,
                    0xFF51AFD7ED558CCD, 0xC4CEB9FE1A85EC53, 0x27D4EB2F165667C5], np.uint64)
    return (rows.view(np.uint64) * mix).sum(axis=1, dtype=np.uint64)


def check_held_out(validate: list[str], train: list[str]) -> None:
    """--validate recordings must be none of the training ones: not the same file, nor a copy
    (the same bytes); TuningError names the pair. (The same samples in another file:
    ``check_held_out_samples``.)"""
    digests = {}
    for v in validate:
        for t in train:
            if os.path.realpath(v) == os.path.realpath(t):
                raise TuningError(f"--validate {v}: not held out: it is the training recording {t}")
            if os.path.isfile(v) and os.path.isfile(t) and os.path.getsize(v) == os.path.getsize(t):
                for p in (v, t):
                    digests.setdefault(p, _digest(p))
                if digests[v] == digests[t]:
                    raise TuningError(f"--validate {v}: not held out: a copy of the training recording {t} "
                                      "(the same bytes)")


def check_held_out_samples(validate: list[Trial], train: list[Trial]) -> None:
    """A validation recording that holds SHARED_SHARE or more of its samples (time, gyro and
    accelerometer alike) in a training recording is not held out: TuningError names both."""
    train_keys = [(t, sample_keys(t)) for t in train]
    for v in validate:
        keys = sample_keys(v)
        for t, tk in train_keys:
            shared = int(np.isin(keys, tk).sum())
            if shared >= SHARED_SHARE * keys.size:
                raise TuningError(f"--validate {v.path}: not held out: {shared:,} of its {keys.size:,} samples "
                                  f"are samples of the training recording {t.path}")
