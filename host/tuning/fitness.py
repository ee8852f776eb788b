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

With several recordings the fitness is the mean over them (an overfitting guard: parameters that
only fit one noise realisation do worse on the others). A parameter set whose filter diverges gets
``DIVERGED`` rather than NaN, so the search moves away from it.

Evaluation runs on the local cores; given a Dask scheduler address the population is split over the
cluster's workers, the recordings sent to each worker once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from host.ahrs import FILTERS
from host.ahrs.measurement import Measurements
from host.ahrs.metrics import BROAD, LIKELIHOOD, N_ERRORS, THESIS
from host.tuning.space import TuningError

OBJECTIVES = ("rmse", "broad", "nis")
DIVERGED = 1e6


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
    evaluations: int = 0
    _dask: DaskEvaluator | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {', '.join(OBJECTIVES)}")
        if self.masks is None:
            self.masks = [None] * len(self.recordings)
        if self.dask_address:
            self._dask = DaskEvaluator(self.dask_address, self.recordings, self.masks)

    def sums(self, index: int, thetas, which: int) -> np.ndarray:
        thetas = np.ascontiguousarray(np.atleast_2d(thetas), dtype=np.float64)
        self.evaluations += thetas.shape[0]
        if self._dask is not None:
            return self._dask.sums(index, thetas, self.settings, which)
        return module_for(self.settings).kernel_sums(self.recordings[index], thetas, self.settings,
                                                     self.masks[index], which)

    def __call__(self, thetas) -> np.ndarray:
        which = which_for(self.objective)
        per = [fitness_from_sums(self.sums(i, thetas, which), self.objective)
               for i in range(len(self.recordings))]
        return np.mean(per, axis=0)

    def close(self) -> None:
        if self._dask is not None:
            self._dask.close()
            self._dask = None


def rmse_report(m: Measurements, theta, settings, mask=None) -> dict:
    """{"rmse_deg": {...}, "error_deg": {...}} of one parameter set on one recording (degrees)."""
    err = module_for(settings).evaluate(m, theta, settings, mask=mask)[0]
    return {"rmse_deg": err.rmse_deg(), "error_deg": err.error_deg(), "samples": err.samples}
