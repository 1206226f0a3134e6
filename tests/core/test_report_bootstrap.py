"""The bootstrap interval of `ect_stats` (harvest_core/evaluation/bootstrap.py): the compiled stream is
SplitMix64 with multiply-high indices, to the bit, and the interval covers the mean as a 95 %
interval should."""

from __future__ import annotations

import numpy as np
import pytest

from harvest_core.evaluation.bootstrap import index_below, resampled_means
from harvest_core.evaluation.report import BOOTSTRAP_RESAMPLES, ect_stats

MASK = 2**64 - 1


def plain_means(values: np.ndarray, resamples: int, seed: int) -> np.ndarray:
    """The same resampling written with Python integers, from the published SplitMix64."""
    n, state, means = len(values), seed, []
    for _ in range(resamples):
        total = 0.0
        for _ in range(n):
            state = (state + 0x9E3779B97F4A7C15) & MASK
            z = state
            z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
            z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
            z ^= z >> 31
            total += values[(z * n) >> 64]
        means.append(total / n)
    return np.array(means)


@pytest.mark.parametrize("n", [1, 2, 13, 257])
def test_resampled_means_are_splitmix64_with_multiply_high_indices(n: int) -> None:
    values = np.random.default_rng(n).gamma(2.0, 3.0, n) + 10
    seed = int(np.random.default_rng(5).integers(0, 2**64, dtype=np.uint64))
    got = resampled_means(values, 40, np.random.default_rng(5))
    assert np.array_equal(got, plain_means(values, 40, seed))


@pytest.mark.parametrize("u", [0, 1, 2**32 - 1, 2**32, 2**63, 2**64 - 2**32, 2**64 - 1, 0x9E3779B97F4A7C15])
@pytest.mark.parametrize("n", [1, 2, 3, 5000, 2**31 + 11, 2**32 - 1])
def test_index_below_is_the_exact_floor(u: int, n: int) -> None:
    got = int(index_below(np.uint64(u), np.uint64(n)))
    assert got == (u * n) >> 64
    assert 0 <= got < n


def test_the_bootstrap_refuses_what_it_cannot_index() -> None:
    with pytest.raises(ValueError, match="1 to 2"):
        resampled_means(np.empty(0), 10, np.random.default_rng(0))


def test_ci95_is_the_percentile_interval_of_the_resampled_means() -> None:
    ect = np.random.default_rng(3).gamma(2.0, 3.0, 500) + 10
    means = resampled_means(ect, BOOTSTRAP_RESAMPLES, np.random.default_rng(11))
    low, high = np.percentile(means, [2.5, 97.5])
    assert ect_stats(ect, np.random.default_rng(11)).ci95 == (float(low), float(high))


def test_the_interval_covers_the_true_mean_about_95_percent_of_the_time() -> None:
    """600 seeded samples of 60 skewed ECTs (gamma, true mean 16): a percentile bootstrap of
    the mean covers it in 93-95 % of samples at this n; a broken index stream (biased, or
    resamples that repeat) would show here. Seeded, so the count is fixed, not flaky."""
    rng = np.random.default_rng(2026)
    covered = 0
    for _ in range(600):
        low, high = ect_stats(rng.gamma(2.0, 3.0, 60) + 10, rng).ci95
        covered += low <= 16.0 <= high
    assert 0.91 <= covered / 600 <= 0.97, covered


def test_the_interval_is_numpys_plain_bootstrap_up_to_resampling_noise() -> None:
    """Another stream, the same method: numpy's gathered resamples give the same interval to
    within the Monte Carlo error of 2000 resamples (a few percent of its width)."""
    ect = np.random.default_rng(8).gamma(2.0, 3.0, 1000) + 10
    rng = np.random.default_rng(9)
    plain = np.percentile(ect[rng.integers(0, 1000, size=(BOOTSTRAP_RESAMPLES, 1000))].mean(axis=1), [2.5, 97.5])
    low, high = ect_stats(ect, np.random.default_rng(9)).ci95
    width = plain[1] - plain[0]
    assert abs(low - plain[0]) <= 0.1 * width and abs(high - plain[1]) <= 0.1 * width
