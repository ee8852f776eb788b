"""The Allan kernel, blocked over the phase, against a plain numpy sum; strided input, the taus kept
and the inputs allan_deviation refuses (its agreement with allantools: test_noise.py)."""

import numpy as np
import pytest

from host.noise import allan_deviation
from host.noise.allan import _BLOCK, _avar_sums


def mixed_noise(n, seed=4):
    """White noise, a random walk and an offset (the mean the phase drops), like a gyro at rest."""
    rng = np.random.default_rng(seed)
    return rng.normal(0, 1e-3, n) + np.cumsum(rng.normal(0, 2e-6, n)) + 0.3


@pytest.mark.parametrize("n_phase", [3 * _BLOCK - 1, 3 * _BLOCK, 3 * _BLOCK + 7])
def test_blocked_sums_equal_a_plain_sum(n_phase):
    """Cluster sizes about the block's length and up to the largest: each block's last terms and
    the ends of the phase are counted once."""
    x = np.cumsum(np.random.default_rng(1).normal(size=n_phase))
    ms = np.unique([1, 2, _BLOCK - 1, _BLOCK, _BLOCK + 1, n_phase // 3, (n_phase - 2) // 2])
    plain = [np.sum((x[2 * m:] - 2 * x[m:-m] + x[:-2 * m]) ** 2) for m in ms]
    for k in (ms.size, ms.size - 1):  # the sizes go in pairs: an odd count and an even one
        np.testing.assert_allclose(_avar_sums(x, ms[:k]), plain[:k], rtol=1e-12)


def test_a_column_is_its_copy():
    """razor-noise passes one column of a recording's (N, 3) array: strided, not copied."""
    triad = np.stack([mixed_noise(50_000, seed) for seed in range(3)], axis=1)
    column = allan_deviation(triad[:, 1], 100.0)
    copy = allan_deviation(triad[:, 1].copy(), 100.0)
    np.testing.assert_array_equal(column.adev, copy.adev)


def test_asked_taus_rounded_to_samples_and_bounded():
    ours = allan_deviation(mixed_noise(1_001), 10.0, taus_s=[0.01, 0.1, 0.12, 0.3, 50.0, 50.1, 60.0])
    np.testing.assert_array_equal(ours.m, [1, 3, 500])  # none below a sample, none beyond (N - 1) / 2
    np.testing.assert_array_equal(ours.n_terms, 1_002 - 2 * ours.m)


@pytest.mark.parametrize("bad, message", [
    (np.r_[np.ones(10), np.nan], "NaN or infinity"),
    (np.r_[np.ones(10), np.inf, -np.inf], "NaN or infinity"),
    (np.r_[np.ones(10), -np.inf], "NaN or infinity"),
    (np.ones((10, 3)), "one-dimensional"),
    (np.ones(2), "at least 3 samples"),
])
@pytest.mark.filterwarnings("error")
def test_refused(bad, message):
    with pytest.raises(ValueError, match=message):
        allan_deviation(bad, 100.0)


def test_confidence_intervals_are_scipy_stats_chi2s():
    # the oracle: the chi-squared interval computed with scipy.stats, which allan.py does not import
    from scipy.stats import chi2

    y = np.random.default_rng(3).normal(0.0, 1e-3, 20_000)
    for confidence in (0.683, 0.95):
        r = allan_deviation(y, 100.0, confidence=confidence)
        lo, hi = chi2.ppf((1 + confidence) / 2, r.edf), chi2.ppf((1 - confidence) / 2, r.edf)
        np.testing.assert_array_equal(r.ci_low, r.adev * np.sqrt(r.edf / lo))
        np.testing.assert_array_equal(r.ci_high, r.adev * np.sqrt(r.edf / hi))
