"""What a filter is: its settings, its compiled step and its counters (``Filter``), and everything
built from them once for every filter: the batch run, the per-sample filter (``OnlineFilter``),
the scoring kernel the tuner calls, and the one-off compile.

A filter module declares its coefficients, state slots and counters (``host.ahrs.layout``), its
compiled step and the few names ``host.ahrs.kernels`` needs, and a ``Filter`` subclass with what
differs; ``host.ahrs.FILTERS`` holds one instance of each.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import math
import os
import sys
import tempfile
import time
from abc import ABC, abstractmethod
from concurrent.futures import ThreadPoolExecutor
from typing import ClassVar

import numpy as np

from host.ahrs.estimate import Estimate, StepResult, errors_from_sums, reference
from host.ahrs.kernels import Kernels
from host.ahrs.layout import Coefficients, Slots
from host.ahrs.measurement import HEADING, TILT, Measurements, prepare
from host.ahrs.metrics import BOTH, LIKELIHOOD, N_ERRORS, AttitudeErrors
from host.ahrs.settings import FilterSettings, read_settings
from protocol.recording import Recording

N_DIAG = 6  # a step's diagnostics: nis, degrees of freedom, innovation (3), log det S
N_SUMS = N_ERRORS + 3  # the kernel's sums: 6 squared errors, samples counted, NIS + log det S, updates
RUN_CHUNK = 1 << 16  # samples prepared and filtered at a time by a forward run


class Filter(ABC):
    """An attitude filter: ``Settings`` (a FilterSettings class, its ``TUNABLE`` the tuner's genes),
    ``COEFFICIENTS`` (derived from the settings once), ``COUNTS`` (its counters), ``INPUTS`` (the
    Measurements arrays its step reads, in ``_sample``'s order) and ``kernels`` (its compiled loops,
    ``host.ahrs.kernels.compile_for``)."""

    name: ClassVar[str]
    label: ClassVar[str]  # the filter's name in reports
    Settings: ClassVar[type[FilterSettings]]
    COEFFICIENTS: ClassVar[Coefficients]
    COUNTS: ClassVar[Slots]
    INPUTS: ClassVar[tuple[str, ...]]
    kernels: ClassVar[Kernels]

    def __init__(self) -> None:
        fields = {c.field for c in self.COEFFICIENTS.coefs}
        unused = [t.name for t in self.TUNABLE if t.field not in fields]
        if unused:
            raise TypeError(f"{self.name}: tunables without a coefficient: {', '.join(unused)}")
        self._compiled: dict[str, float] = {}

    @property
    def TUNABLE(self):  # noqa: N802 (the settings' constant)
        return self.Settings.TUNABLE

    @property
    def COUNTERS(self) -> tuple[str, ...]:  # noqa: N802
        return self.COUNTS.names

    @abstractmethod
    def updates_line(self, counters: dict) -> str:
        """What the filter made of the measurements, from its counters (razor-ahrs prints it)."""

    def read_settings(self, path) -> FilterSettings:
        return read_settings(path, self.Settings)

    def prepare_for(self, rec: Recording, settings: FilterSettings) -> Measurements:
        """The recording's measurements with the settings' declination and hard iron."""
        return prepare(rec, settings.declination_rad or 0.0, settings.mag_hard_iron_gauss,
                       angles="angles" in self.INPUTS)

    def check_prepared(self, m: Measurements, settings: FilterSettings) -> None:
        """ValueError unless m was prepared for these settings (``prepare_for``)."""
        if not np.allclose(m.hard_iron_gauss, settings.mag_hard_iron_gauss, rtol=0, atol=1e-12):
            raise ValueError("measurements prepared with another hard iron than the settings have: use "
                             "prepare_for(recording, settings)")

    def coefficients(self, settings: FilterSettings) -> np.ndarray:
        return self.COEFFICIENTS.of(settings)

    def _inputs(self, m: Measurements) -> tuple:
        return tuple(getattr(m, name) for name in self.INPUTS)

    def smoother(self):
        """The compiled forward-backward pass, if the filter has one (None: it has not); it takes
        the arguments of ``kernels.run`` after the state (it starts its own)."""
        return None

    def run(self, rec: Recording | Measurements, settings: FilterSettings | None = None,
            smooth: bool = False, every: int = 1) -> Estimate:
        """The filter over a whole recording (or its prepared measurements), diagnostics per
        sample, timed apart from its compile; smooth: forward and then backward (the filter's
        ``smoother``: every attitude from every sample, for analysis after the fact). Forward
        only, the recording is prepared and filtered RUN_CHUNK samples at a time, and every > 1
        keeps the outputs of every every-th sample and the last one only (``Estimate.rows``):
        what a summary and a plot of a long recording need."""
        settings = self.Settings() if settings is None else settings
        if isinstance(rec, Measurements):
            self.check_prepared(rec, settings)
        self.compile_seconds("smooth" if smooth else "run")
        coef = self.coefficients(settings)
        if smooth:
            smoother = self.smoother()
            if smoother is None:
                raise ValueError(f"the {self.label} has no smoother")
            m = rec if isinstance(rec, Measurements) else self.prepare_for(rec, settings)
            out = _outputs(len(m))
            start = time.perf_counter()
            counts, bridged = smoother(coef, self._inputs(m), *out)
            return self._estimate(" smoother", m.t_s, out, counts, bridged, m.heading_measured,
                                  time.perf_counter() - start)
        n = len(rec)
        rows = None if every == 1 else np.union1d(np.arange(0, n, every), np.arange(max(n - 1, 0), n))
        out, t_s = _outputs(n if rows is None else rows.size), np.empty(n if rows is None else rows.size)
        s = self.kernels.new_state(coef)
        elapsed, heading = 0.0, False
        for lo, hi, m in self._parts(rec, settings):
            part = [a[lo:hi] for a in out] if rows is None else _outputs(hi - lo)
            start = time.perf_counter()
            counts, bridged = self.kernels.run(s, coef, self._inputs(m), *part)
            elapsed += time.perf_counter() - start
            heading |= m.heading_measured
            if rows is None:
                t_s[lo:hi] = m.t_s
                continue
            at = slice(*np.searchsorted(rows, (lo, hi)))
            for whole, a in zip(out, part):
                whole[at] = a[rows[at] - lo]
            t_s[at] = m.t_s[rows[at] - lo]
        return self._estimate("", t_s, out, counts, bridged, heading, elapsed, rows)

    def _parts(self, rec: Recording | Measurements, settings: FilterSettings):
        """(lo, hi, samples lo:hi prepared) for each RUN_CHUNK of rec in turn, the next part prepared
        on another core while the caller filters this one (the kernels run without the GIL)."""
        bounds = [(lo, min(lo + RUN_CHUNK, len(rec))) for lo in range(0, max(len(rec), 1), RUN_CHUNK)]
        with ThreadPoolExecutor(1, thread_name_prefix="filter-prepare") as helper:
            coming = helper.submit(self._part, rec, settings, *bounds[0])
            for k, (lo, hi) in enumerate(bounds):
                m = coming.result()
                if k + 1 < len(bounds):
                    coming = helper.submit(self._part, rec, settings, *bounds[k + 1])
                yield lo, hi, m

    def _part(self, rec: Recording | Measurements, settings: FilterSettings, lo: int, hi: int) -> Measurements:
        """Samples lo:hi of rec prepared (``prepare_for``), or of prepared measurements."""
        if isinstance(rec, Recording):
            return self.prepare_for(rec[lo:hi], settings)
        values = {f.name: getattr(rec, f.name) for f in dataclasses.fields(rec)}
        return Measurements(**{k: v[lo:hi] if isinstance(v, np.ndarray) else v for k, v in values.items()})

    def _estimate(self, kind: str, t_s, out, counts, bridged, heading: bool, elapsed: float, rows=None) -> Estimate:
        q, bias, pdiag, diag, status = out
        return Estimate(filter=self.name + kind, t_s=t_s, q=q, bias=bias, p_diag=pdiag, nis=diag[:, 0],
                        nis_dof=np.where(np.isfinite(diag[:, 0]), diag[:, 1], np.nan), innovation=diag[:, 2:5],
                        log_det_s=diag[:, 5], status=status,
                        counters=dict(zip(self.COUNTERS, (int(c) for c in counts))), bridged_s=float(bridged),
                        heading_measured=heading, elapsed_s=elapsed, rows=rows)

    def kernel_sums(self, m: Measurements, thetas, settings: FilterSettings | None = None, mask=None,
                    which: int = BOTH) -> np.ndarray:
        """The filter with each row of thetas (K, tunables: SI, ``TUNABLE`` order; the other
        settings from ``settings``) over m, in parallel over the cores: (K, N_SUMS) sums of squared
        errors against m.truth_q (the thesis's three if which & THESIS, BROAD's three if which &
        BROAD, else NaN), the samples counted (truth finite and ``mask`` true), and with which &
        LIKELIHOOD the sum of NIS + log det S over the updates and their number (needs no truth)."""
        settings = self.Settings() if settings is None else settings
        thetas = np.ascontiguousarray(np.atleast_2d(thetas), dtype=np.float64)
        if thetas.shape[1] != len(self.TUNABLE):
            raise ValueError(f"thetas must have {len(self.TUNABLE)} columns, got {thetas.shape}")
        if which & BOTH and m.truth_q is None:
            raise ValueError("errors against truth need a recording with ground truth")
        self.check_prepared(m, settings)
        self.compile_seconds("evaluate")
        q_ref, euler_ref, counted = reference(m, mask)
        out = np.empty((thetas.shape[0], N_SUMS))
        self.kernels.evaluate(self.COEFFICIENTS.population(settings, thetas), self._inputs(m), q_ref, euler_ref,
                              counted, int(which), out)
        return out

    def evaluate(self, m: Measurements, thetas, settings: FilterSettings | None = None, mask=None,
                 which: int = BOTH) -> list[AttitudeErrors]:
        """``kernel_sums`` as one AttitudeErrors per parameter set."""
        return errors_from_sums(self.kernel_sums(m, thetas, settings, mask, which), m, mask)

    def online(self, settings: FilterSettings | None = None) -> OnlineFilter:
        """The filter one sample at a time (live use), the same compiled step as ``run``."""
        return OnlineFilter(self, self.Settings() if settings is None else settings)

    def compile_seconds(self, kind: str = "run") -> float:
        """Load (from the on-disk cache) or compile the machine code for ``run``, ``smooth``,
        ``evaluate`` or ``step`` on a tiny input, once per process; the seconds it took (0 once
        done), so that the filter's timings can exclude it. Processes started at once on a fresh
        install take turns (``one_compiler``): the first compiles, the others load its work."""
        if kind in self._compiled:
            return 0.0
        start = time.perf_counter()
        with one_compiler(f"{sys.modules[type(self).__module__].__file__}:{kind}"):
            self._compile(kind)
        self._compiled[kind] = time.perf_counter() - start
        return self._compiled[kind]

    def kinds(self) -> tuple[str, ...]:
        """The kinds of compiled loop the filter has (``compile_seconds``'s): the install's first
        runs compile each (setup.py's FIRST_RUNS)."""
        return tuple(k for k in ("run", "smooth", "evaluate", "step") if k != "smooth" or self.smoother() is not None)

    def _compile(self, kind: str) -> None:
        n = 3
        m = Measurements(t_s=np.arange(n) * 0.01, gyro=np.zeros((n, 3)), accel=np.tile([0.0, 0, -9.8], (n, 1)),
                         mag=np.tile([0.2, 0, 0.4], (n, 1)), flags=np.full(n, TILT | HEADING, np.uint8),
                         angles=np.zeros((n, 3)), z4=np.tile([1.0, 0, 0, 0], (n, 1)), jac=np.zeros((n, 12)),
                         truth_q=np.tile([1.0, 0, 0, 0], (n, 1)), declination_rad=0.0)
        self._compiled[kind] = math.nan  # taken: the calls below time nothing twice
        if kind in ("run", "smooth"):
            self.run(m, smooth=kind == "smooth")
        elif kind == "step":
            self.online().step(0.0, m.gyro[0], m.accel[0], m.mag[0], True)
        else:
            self.kernel_sums(m, self.Settings().tunable_vector(), which=BOTH | LIKELIHOOD)


@contextlib.contextmanager
def one_compiler(what: str):
    """A lock for the machine while ``what`` (a filter's source and a kind) is compiled into, or
    loaded from, numba's on-disk cache: a second process waits for the first to write the cache,
    then loads it instead of compiling the same code at the same time. Where the lock file cannot
    be opened (another user's), each compiles on its own, as numba does."""
    key = hashlib.sha1(f"{sys.version_info[:2]}:{what}".encode()).hexdigest()[:16]
    try:
        lock = open(os.path.join(tempfile.gettempdir(), f"razor-compile-{key}.lock"), "a")
    except OSError:
        yield
        return
    with lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def _outputs(n: int) -> tuple:
    """A run's output arrays for n samples: q, bias, p_diag, diagnostics (N_DIAG) and status."""
    return np.empty((n, 4)), np.empty((n, 3)), np.empty((n, 6)), np.empty((n, N_DIAG)), np.zeros(n, np.uint16)


class OnlineFilter:
    """A filter one sample at a time (live use: razor-view, razor-log --view), the same compiled
    step as its batch ``run``."""

    def __init__(self, filt: Filter, settings: FilterSettings):
        self.filter = filt
        self.settings = settings
        self.name = filt.name
        self._coef = filt.coefficients(settings)
        self._state = filt.kernels.new_state(self._coef)

    def step(self, t_s: float, gyro, accel, mag=None, mag_fresh: bool = True) -> StepResult:
        """One sample: time t_s (s), gyro (3) rad/s, accel (3) m/s^2 specific force, mag (3) gauss
        or None (FRD body frame); mag_fresh False when the magnetometer was not updated."""
        fresh = mag is not None and bool(mag_fresh)
        m = np.asarray(mag, dtype=np.float64) if mag is not None else np.zeros(3)
        q, bias, pdiag, diag = np.empty((1, 4)), np.empty((1, 3)), np.empty((1, 6)), np.empty((1, N_DIAG))
        status = int(self.filter.kernels.step_raw(self._state, self._coef, float(t_s),
                                                  np.asarray(gyro, dtype=np.float64),
                                                  np.asarray(accel, dtype=np.float64), m, fresh, q, bias, pdiag, diag))
        if not q[0, 0] == q[0, 0]:  # not started: nothing to report
            diag[0, :] = np.nan
        nis = float(diag[0, 0])
        return StepResult(q=q[0], bias=bias[0], p_diag=pdiag[0], nis=nis,
                          nis_dof=float(diag[0, 1]) if nis == nis else math.nan,
                          innovation=diag[0, 2:5], status=status)

    @property
    def counters(self) -> dict:
        return dict(zip(self.filter.COUNTERS, (int(c) for c in self._state.counts)))
