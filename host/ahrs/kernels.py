"""The compiled loops every filter shares, written once: the batch run, the scoring loop, the
population kernel (many parameter sets over one recording, in parallel) and the live step.

Each is a template over the names a filter module defines (``FILTER_NAMES``):

- ``_new_state(coef)``: its state, a named tuple of arrays with ``P``, ``diag``, ``counts`` and
  ``aux`` among them;
- ``_sample(inputs, i)``: sample i of its input arrays; ``_raw_sample(coef, t, gyro, accel, mag,
  fresh)``: a raw sample, as the live path gets one;
- ``_step(s, coef, sample, record)``: one sample through the filter, its status bits (record:
  keep what a smoother needs);
- ``_attitude(s)``, ``_bias(s)``: tuples; ``_likelihood_updates(diag)``: what one step's NIS sum
  counts as updates;
- ``AUX``: its aux offsets, ``initialised`` and ``bridged_s`` among them.

A filter whose step runs several parameter sets side by side (lanes: its state lane-innermost, so
that the arithmetic vectorises across them) also defines ``LANE_NAMES``: ``LANES``,
``_new_lanes(coefs, lo, n, likelihood)`` (sets lo:lo + n in LANES lanes), ``_lane_attitude(s, l)``,
``_lane_started(s, l)``, ``_lane_diag(s, l)`` and ``LANE_SUMS``, the slot in the lanes' array
``s.v`` where the kernel's N_SUMS sums go (there, loads and stores have fixed distances, and LLVM
needs no run-time alias checks, which it will not make for 8 trips); its population kernel is then
``evaluate_lanes``,
each pass over the samples LANES parameter sets at once, in parallel over groups of lanes
(``evaluate_each``, one filter per parameter set, remains, for comparison).

``compile_for`` compiles the templates against them. numba cannot cache a function that takes
another one as an argument or closes over it, so each template's code is rebound to the filter's
names and source file: its cache lives, and is invalidated, with the filter's (and with this
file's, whose hash is in the compiled names).
"""

from __future__ import annotations

import hashlib
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit, prange

from host.ahrs.metrics import BOTH, BROAD, LIKELIHOOD, THESIS, accumulate_errors
from host.ahrs.vecmath import select

# Compiled with the cache on disk; divisions are guarded, so numpy's error model (no
# ZeroDivisionError checks). The per-sample functions, which only index arrays they are given, are
# compiled without reference counting (_nrt=False): in the per-sample loop, counting references to
# shared arrays costs more than the filter's arithmetic, and contends between cores in the
# parallel kernel.
JIT = dict(cache=True, error_model="numpy")
STEP = dict(JIT, _nrt=False, fastmath={"contract", "reassoc", "nsz", "arcp"})

FILTER_NAMES = ("_new_state", "_sample", "_raw_sample", "_step", "_attitude", "_bias",
                "_likelihood_updates", "AUX")
LANE_NAMES = ("LANES", "_new_lanes", "_lane_attitude", "_lane_started", "_lane_diag", "LANE_SUMS")
_SOURCE_HASH = hashlib.sha1(Path(__file__).read_bytes()).hexdigest()[:10]


@njit(**STEP, inline="always")
def _row3(a, i):
    return a[i, 0], a[i, 1], a[i, 2]


@njit(**STEP, inline="always")
def _row4(a, i):
    return a[i, 0], a[i, 1], a[i, 2], a[i, 3]


def outputs(i, s, q_out, bias_out, pdiag_out, diag_out):
    """Sample i's row of a batch run's outputs (NaN before the filter starts)."""
    for k in range(diag_out.shape[1]):
        diag_out[i, k] = s.diag[k]
    if s.aux[AUX.initialised] == 0.0:
        for k in range(4):
            q_out[i, k] = np.nan
        for k in range(3):
            bias_out[i, k] = np.nan
        for k in range(6):
            pdiag_out[i, k] = np.nan
        return
    q = _attitude(s)
    b = _bias(s)
    for k in range(4):
        q_out[i, k] = q[k]
    for k in range(3):
        bias_out[i, k] = b[k]
    for k in range(6):
        pdiag_out[i, k] = s.P[k, k]


def run_loop(s, coef, inputs, q_out, bias_out, pdiag_out, diag_out, status_out):
    for i in range(status_out.size):
        status_out[i] = _step(s, coef, _sample(inputs, i), False)
        _outputs(i, s, q_out, bias_out, pdiag_out, diag_out)


def run(s, coef, inputs, q_out, bias_out, pdiag_out, diag_out, status_out):
    """The filter from state s (``new_state``, or where the run over the samples before stopped:
    a long recording a part at a time) over every sample of inputs, its outputs per sample;
    (counts, seconds bridged) so far."""
    _run_loop(s, coef, inputs, q_out, bias_out, pdiag_out, diag_out, status_out)
    return s.counts, s.aux[AUX.bridged_s]


def score(s, coef, inputs, q_ref, euler_ref, mask, which, sums):
    """One filter over the samples, into sums (N_SUMS): the squared errors of the counted samples
    and their number, and the innovations' NIS + log det S and the updates (which & LIKELIHOOD)."""
    for i in range(mask.size):
        _step(s, coef, _sample(inputs, i), False)
        if which & LIKELIHOOD and s.diag[0] == s.diag[0]:  # an update happened (NIS not NaN)
            sums[7] += s.diag[0] + s.diag[5]
            sums[8] += _likelihood_updates(s.diag)
        if mask[i] and s.aux[AUX.initialised] != 0.0 and which & BOTH:
            accumulate_errors(sums, 0, 1, _attitude(s), _row3(euler_ref, i), _row4(q_ref, i), which)


def evaluate(coefs, inputs, q_ref, euler_ref, mask, which, out):
    """For each parameter set (a row of coefs), the sums of ``score`` into out (K, N_SUMS); the
    errors not asked for (which) are NaN."""
    for k in prange(coefs.shape[0]):
        s = _new_state(coefs[k])
        sums = np.zeros(out.shape[1])
        _score(s, coefs[k], inputs, q_ref, euler_ref, mask, which, sums)
        for e in range(out.shape[1]):
            out[k, e] = sums[e]
        if not which & THESIS:
            out[k, 0] = out[k, 1] = out[k, 2] = np.nan
        if not which & BROAD:
            out[k, 3] = out[k, 4] = out[k, 5] = np.nan


def score_lanes(s, inputs, q_ref, euler_ref, mask, which):
    """``score`` for every lane of s at once, into the lanes' sums (``LANE_SUMS``: sum k of lane l
    at s.v[(LANE_SUMS + k) * LANES + l]); each loop over the lanes without branches, and with the
    references read before it (it vectorises)."""
    L, v = LANES, s.v
    for i in range(mask.size):
        _step(s, v, _sample(inputs, i), False)
        if which & LIKELIHOOD:
            for l in range(L):
                d = _lane_diag(s, l)
                update = d[0] == d[0]  # (the NIS is NaN without one)
                v[(LANE_SUMS + 7) * L + l] += select(update, d[0] + d[5], 0.0)
                v[(LANE_SUMS + 8) * L + l] += select(update, _likelihood_updates(d), 0.0)
        if mask[i] and which & BOTH and _lane_started(s, 0):  # (the lanes start together)
            e_ref, q_r = _row3(euler_ref, i), _row4(q_ref, i)
            for l in range(L):
                accumulate_errors(v, LANE_SUMS * L + l, L, _lane_attitude(s, l), e_ref, q_r, which)


def evaluate_lanes(coefs, inputs, q_ref, euler_ref, mask, which, out):
    """``evaluate`` LANES parameter sets per pass over the samples, the groups in parallel."""
    groups = (coefs.shape[0] + LANES - 1) // LANES
    for g in prange(groups):
        lo = g * LANES
        n = min(LANES, coefs.shape[0] - lo)
        s = _new_lanes(coefs, lo, n, which & LIKELIHOOD != 0)
        _score_lanes(s, inputs, q_ref, euler_ref, mask, which)
        for k in range(n):
            for e in range(out.shape[1]):
                out[lo + k, e] = s.v[(LANE_SUMS + e) * LANES + k]
            if not which & THESIS:
                out[lo + k, 0] = out[lo + k, 1] = out[lo + k, 2] = np.nan
            if not which & BROAD:
                out[lo + k, 3] = out[lo + k, 4] = out[lo + k, 5] = np.nan


def step_raw(s, coef, t, gyro, accel, mag, fresh, q_out, bias_out, pdiag_out, diag_out):
    """One raw sample (the live path), its outputs into the arrays' first rows: its status bits."""
    status = _step(s, coef, _raw_sample(coef, t, gyro, accel, mag, fresh), False)
    _outputs(0, s, q_out, bias_out, pdiag_out, diag_out)
    return status


@dataclass(frozen=True)
class Kernels:
    """A filter's compiled loops (numba dispatchers), from ``compile_for``."""

    new_state: object
    outputs: object
    run: object
    evaluate: object  # the population kernel: evaluate_lanes where the filter has lanes
    step_raw: object
    evaluate_each: object  # one filter (one lane) per parameter set


def _bound(template, path: str, names: dict, options: dict):
    """template compiled against names, its cache with the source file at path."""
    name = f"{template.__name__}_{_SOURCE_HASH}"
    code = template.__code__.replace(co_filename=path, co_name=name, co_qualname=name)
    function = types.FunctionType(code, {**globals(), **names}, name)
    function.__qualname__ = name
    function.__module__ = names["__name__"]
    function.__doc__ = template.__doc__
    return njit(**options)(function)


def compile_for(module_globals: dict) -> Kernels:
    """The shared loops for the filter module whose globals are given (``FILTER_NAMES`` in them)."""
    missing = [n for n in FILTER_NAMES if n not in module_globals]
    if missing:
        raise TypeError(f"{module_globals['__name__']} lacks {', '.join(missing)}")
    lanes = "LANES" in module_globals
    names = {n: module_globals[n] for n in FILTER_NAMES + (LANE_NAMES if lanes else ())}
    names["__name__"] = module_globals["__name__"]
    path = module_globals["__file__"]
    names["_outputs"] = _bound(outputs, path, names, dict(STEP, inline="always"))
    names["_run_loop"] = _bound(run_loop, path, names, STEP)
    names["_score"] = _bound(score, path, names, STEP)
    each = _bound(evaluate, path, names, dict(JIT, parallel=True))
    population = each
    if lanes:
        names["_score_lanes"] = _bound(score_lanes, path, names, STEP)
        population = _bound(evaluate_lanes, path, names, dict(JIT, parallel=True))
    return Kernels(new_state=module_globals["_new_state"], outputs=names["_outputs"],
                   run=_bound(run, path, names, dict(JIT, nogil=True)), evaluate=population, step_raw=_bound(step_raw, path, names, JIT),
                   evaluate_each=each)
