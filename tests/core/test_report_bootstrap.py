"""The bootstrap interval of `ect_stats` is the plain percentile bootstrap, to the bit: the
blocked averaging (for speed) must not change the random stream or the means."""

from __future__ import annotations

import numpy as np
import pytest

from harvest_core.report import BOOTSTRAP_RESAMPLES, ect_stats


def plain_interval(ect: np.ndarray, seed: int) -> tuple[float, float]:
    rng, n = np.random.default_rng(seed), ect.shape[0]
    chunk = max(1, min(BOOTSTRAP_RESAMPLES, 2_000_000 // n))
    means = np.concatenate(
        [
            ect[rng.integers(0, n, size=(min(chunk, BOOTSTRAP_RESAMPLES - s), n))].mean(axis=1)
            for s in range(0, BOOTSTRAP_RESAMPLES, chunk)
        ]
    )
    low, high = np.percentile(means, [2.5, 97.5])
    mean = float(ect.mean())
    return min(float(low), mean), max(float(high), mean)


@pytest.mark.parametrize("n", [2, 7, 1001, 3000, 2_000_001 // 1000])
def test_bootstrap_interval_is_the_plain_one_to_the_bit(n: int) -> None:
    ect = np.random.default_rng(n).gamma(2.0, 3.0, n) + 10
    assert ect_stats(ect, np.random.default_rng(11)).ci95 == plain_interval(ect, 11)
