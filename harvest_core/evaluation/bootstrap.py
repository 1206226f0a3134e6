"""The resampled means of the report's percentile bootstrap (`report.ect_stats`), compiled.

A bootstrap of n episodes with R resamples draws R * n random indices (10 million for 5000
episodes): drawn by numpy and gathered into an R x n array, that is three passes over memory
per index, the larger part of a condition's cost once the simulator is fast. Here each index is
drawn, used and dropped in registers:

- the stream is SplitMix64 (Steele, Lea and Flood 2014; the seeding generator of Java's
  SplittableRandom and of xoshiro), started from 64 bits drawn from the caller's numpy
  Generator, so the interval stays a pure function of the evaluation's seed;
- an index in [0, n) is floor(u * n / 2^64) for a 64-bit u (Lemire's multiply-high without the
  rejection step): each index's probability is off by at most n / 2^64 (5e-15 at a million
  episodes), far below anything a 2000-resample interval can resolve.

numba compiles it on first use and caches it on disk, as `channel_kernels`.
"""

from __future__ import annotations

import numpy as np
from numba import njit, uint64

_GOLDEN = uint64(0x9E3779B97F4A7C15)
_MIX1 = uint64(0xBF58476D1CE4E5B9)
_MIX2 = uint64(0x94D049BB133111EB)
_LOW32 = uint64(0xFFFFFFFF)


@njit(uint64(uint64), cache=True, nogil=True)
def splitmix64_output(state: int) -> int:
    """The output for a state (the state advances by _GOLDEN before each output)."""
    z = state
    z = (z ^ (z >> uint64(30))) * _MIX1
    z = (z ^ (z >> uint64(27))) * _MIX2
    return z ^ (z >> uint64(31))


@njit(uint64(uint64, uint64), cache=True, nogil=True)
def index_below(u: int, n: int) -> int:
    """floor(u * n / 2^64) for n < 2^32, from 32-bit halves (no 128-bit product needed)."""
    return ((u >> uint64(32)) * n + (((u & _LOW32) * n) >> uint64(32))) >> uint64(32)


@njit(cache=True, nogil=True)
def _resampled_means(values: np.ndarray, resamples: int, seed: int) -> np.ndarray:
    n = uint64(values.shape[0])
    state = uint64(seed)
    means = np.empty(resamples)
    for r in range(resamples):
        total = 0.0
        for _ in range(values.shape[0]):
            state += _GOLDEN
            total += values[index_below(splitmix64_output(state), n)]
        means[r] = total / values.shape[0]
    return means


def resampled_means(values: np.ndarray, resamples: int, rng: np.random.Generator) -> np.ndarray:
    """The means of `resamples` resamples with replacement of `values` (float64, 1 <= n < 2^32)."""
    if not 1 <= values.shape[0] < 2**32:
        raise ValueError("the bootstrap takes 1 to 2^32 - 1 values")
    seed = rng.integers(0, 2**64, dtype=np.uint64)  # a numpy uint64: numba takes Python ints as int64
    return _resampled_means(np.ascontiguousarray(values, dtype=np.float64), resamples, seed)
