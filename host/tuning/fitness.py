"""The tuner's fitness: a filter's error over one or more training recordings for a whole population
of parameter sets at once, by the filter's compiled parallel kernel.

Objectives (``OBJECTIVES``):
- ``rmse``: the thesis's overall orientation error, sqrt(RMSE_roll^2 + RMSE_pitch^2 +
  RMSE_heading^2) in degrees, against the recording's reference;
- ``broad``: BROAD's total error angle RMSE in degrees;
- ``nis``: no reference at all: the innovations' mean negative log-likelihood per update,
  NIS + ln det S (constants dropped). It is smallest where the filter's own covariances match its
  innovations; NIS alone near its expected value does not pin the noise levels down (scaling Q and R
  together leaves it unchanged), the log-determinant does.

Over several recordings the fitness is robust (``Fitness.worst_share``): each recording's objective
is taken relative to the nominal point's on that recording, as the log ratio ln(f / f_nominal)
(for ``nis``, a log-likelihood already, the difference), and the fitness is the mean of these plus
``worst_share`` (default 0.5) times the largest. 0 is the nominal point, -0.1 about 10 % better.
The ratio weighs every recording alike, whatever its own error (a plain mean of degrees is ruled by
the one hard trial and will trade three easy ones for it); the share of the worst makes a set that
is much worse on one recording lose, even when it wins on average: what does not hold everywhere
does not hold on the next recording. ``worst_share=None`` is the plain mean of the objective in its
own unit (the thesis's fitness). A parameter set whose filter diverges gets ``DIVERGED`` rather than
NaN, so the search moves away from it.

Each recording may carry its own fixed settings (``per_recording``: the place's declination and
hard iron come with the recording, never from the tuned parameters).

Evaluation runs on the local cores; given a Dask scheduler address the population is split over the
cluster's workers, the recordings sent to each worker once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from host.ahrs import FILTERS
from host.ahrs.measurement import Measurements
from host.ahrs.metrics import BROAD, LIKELIHOOD, N_ERRORS, THESIS
from host.tuning.space import TuningError

OBJECTIVES = ("rmse", "broad", "nis")
DIVERGED = 1e6
DEFAULT_WORST_SHARE = 0.5


def fitness_from_sums(sums: np.ndarray, objective: str) -> np.ndarray:
    """(K,) fitness from the kernel's sums (K, N_SUMS)."""
    n = sums[:, N_ERRORS]
    with np.errstate(invalid="ignore", divide="ignore"):
        if objective == "rmse":
            f = np.degrees(np.sqrt((sums[:, 0] + sums[:, 1] + sums[:, 2]) / n))
        elif objective == "broad":
            f = np.degrees(np.sqrt(sums[:, 3] / n))
        else:
            f = sums[:, N_ERRORS + 1] / sums[:, N_ERRORS + 2]
    return np.where(np.isfinite(f), f, DIVERGED)


def which_for(objective: str) -> int:
    return {"rmse": THESIS, "broad": BROAD, "nis": LIKELIHOOD}[objective]


def module_for(settings):
    """The filter module (host.ahrs.FILTERS) whose settings these are."""
    return FILTERS[settings.FILTER]


def _remote_sums(m, thetas, settings, mask, which):
    """On a Dask worker: the kernel over one chunk of the population."""
    return module_for(settings).kernel_sums(m, thetas, settings, mask, which)


class DaskEvaluator:
    """Spreads each population over a Dask cluster's workers (the recordings scattered once)."""

    def __init__(self, address: str, recordings: list[Measurements], masks: list):
        try:
            from dask.distributed import Client
        except ImportError:
            raise TuningError("--dask needs Dask: pip install 'razor-toolkit[cluster]'") from None
        try:
            self.client = Client(address, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise TuningError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
        self.workers = max(1, len(self.client.scheduler_info()["workers"]))
        self._data = [self.client.scatter(m, broadcast=True) for m in recordings]
        self._masks = [None if mk is None else self.client.scatter(mk, broadcast=True) for mk in masks]

    def sums(self, index: int, thetas: np.ndarray, settings, which: int) -> np.ndarray:
        chunks = [c for c in np.array_split(thetas, self.workers) if len(c)]
        futures = [self.client.submit(_remote_sums, self._data[index], c, settings,
                                      self._masks[index], which, pure=False) for c in chunks]
        return np.concatenate(self.client.gather(futures))

    def close(self) -> None:
        self.client.close()


@dataclass
class Fitness:
    """Mean objective over the recordings (prepared Measurements, each with its reference as
    truth_q, and an optional mask of the samples that count) for populations of tunable vectors.
    ``evaluations`` counts filter runs."""

    recordings: list[Measurements]
    settings: object  # a filter's settings (its type names the filter)
    objective: str = "rmse"
    masks: list | None = None
    dask_address: str | None = None
    worst_share: float | None = DEFAULT_WORST_SHARE
    per_recording: list | None = None  # each recording's settings (its site); default: settings
    evaluations: int = 0
    _dask: DaskEvaluator | None = field(default=None, repr=False)
    _nominal: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {', '.join(OBJECTIVES)}")
        if self.worst_share is not None and not (math.isfinite(self.worst_share) and self.worst_share >= 0):
            raise TuningError(f"the worst recording's share must be a number >= 0, not {self.worst_share:g}")
        if self.masks is None:
            self.masks = [None] * len(self.recordings)
        if self.per_recording is None:
            self.per_recording = [self.settings] * len(self.recordings)
        if self.dask_address:
            self._dask = DaskEvaluator(self.dask_address, self.recordings, self.masks)

    @property
    def unit(self) -> str:
        if self.worst_share is not None:
            return "vs nominal, ln ratio" if self.objective != "nis" else "vs nominal, NLL difference"
        return "deg" if self.objective != "nis" else "NLL per update"

    def sums(self, index: int, thetas, which: int) -> np.ndarray:
        thetas = np.ascontiguousarray(np.atleast_2d(thetas), dtype=np.float64)
        self.evaluations += thetas.shape[0]
        settings = self.per_recording[index]
        if self._dask is not None:
            return self._dask.sums(index, thetas, settings, which)
        return module_for(settings).kernel_sums(self.recordings[index], thetas, settings,
                                                self.masks[index], which)

    def per(self, thetas) -> np.ndarray:
        """(recordings, K): each recording's objective, in its own unit."""
        which = which_for(self.objective)
        return np.array([fitness_from_sums(self.sums(i, thetas, which), self.objective)
                         for i in range(len(self.recordings))])

    def nominal_per(self) -> np.ndarray:
        """(recordings,): the objective of the nominal point (the settings' own), once."""
        if self._nominal is None:
            self._nominal = self.per(self.settings.tunable_vector())[:, 0]
        return self._nominal

    def aggregate(self, per: np.ndarray) -> np.ndarray:
        """(K,) fitness from the per-recording objectives (recordings, K) (module docstring)."""
        if self.worst_share is None:
            return per.mean(axis=0)
        nominal = self.nominal_per()[:, None]
        if self.objective == "nis":
            rel = per - nominal
        else:
            rel = np.log(np.maximum(per, 1e-12) / np.maximum(nominal, 1e-12))
        return rel.mean(axis=0) + self.worst_share * rel.max(axis=0)

    def __call__(self, thetas) -> np.ndarray:
        return self.aggregate(self.per(thetas))

    def close(self) -> None:
        if self._dask is not None:
            self._dask.close()
            self._dask = None


def rmse_report(m: Measurements, theta, settings, mask=None) -> dict:
    """{"rmse_deg": {...}, "error_deg": {...}} of one parameter set on one recording (degrees)."""
    err = module_for(settings).evaluate(m, theta, settings, mask=mask)[0]
    return {"rmse_deg": err.rmse_deg(), "error_deg": err.error_deg(), "samples": err.samples}
