"""The compiled channel loops (harvest_core/sim/channel_kernels.py) against adaptive quadrature,
brentq and the torch definitions they mirror (harvest_core/sim/channel.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import brentq

import harvest_core.sim.channel as channel
from tests.core.test_core_channel import FAMILIES, REL, _completion_cases, _moves, quad_harvest, random_segments, t64

# The closed form's own relative error is about 1e-16 * distance / L, so up to 1e-13 where a
# move is just long enough to leave the quadrature: two faithful implementations agree to
# that, not to the bit (numba calls the C library's log1p and atan2, torch its own).
AGREE = 1e-12


def _one_segment(p0, p1, s, b: float, k: float, h: float) -> float:
    """The compiled harvest_by_target on one agent and one target."""
    got = channel.harvest_by_target(t64([[p0]]), t64([[p1]]), t64([s]), t64([b]), t64([k]), h)
    assert got.shape == (1, 1)
    return float(got[0, 0])


@pytest.mark.parametrize("kind", list(FAMILIES))
def test_compiled_segment_integral_matches_quadrature(kind: str) -> None:
    n, heights = FAMILIES[kind]
    rng = np.random.default_rng(100 + list(FAMILIES).index(kind))
    for h in heights:
        p0, p1, s, b, k = random_segments(rng, n // 3, kind)
        for i in range(p0.shape[0]):
            got, want = _one_segment(p0[i], p1[i], s[i], b[i], k[i], h), quad_harvest(p0[i], p1[i], s[i], b[i], k[i], h)
            assert abs(got - want) <= REL * want, f"{kind} h={h} segment {i}: {got!r} vs quad {want!r}"


@pytest.mark.parametrize(("episodes", "agents", "targets"), [(37, 3, 4), (100, 5, 7), (9, 30, 100), (2, 1, 1)])
def test_compiled_harvest_by_target_agrees_with_torch(episodes: int, agents: int, targets: int) -> None:
    start, end, tgt, bw, k = _moves(episodes, agents, targets, seed=episodes)
    got = channel.harvest_by_target(start, end, tgt, bw, k, 0.5)
    want = channel.harvest_by_target_in_chunks(start, end, tgt, bw, k, 0.5)
    assert got.shape == want.shape == (episodes, targets)
    assert got.dtype == torch.float64
    torch.testing.assert_close(got, want, rtol=AGREE, atol=0)


def test_the_compiled_loop_is_skipped_where_a_gradient_flows() -> None:
    start, end, tgt, bw, k = _moves(20, 2, 3)
    end = end.clone().requires_grad_(True)
    got = channel.harvest_by_target(start, end, tgt, bw, k, 0.5)
    assert got.requires_grad
    with torch.no_grad():
        assert not channel.harvest_by_target(start, end, tgt, bw, k, 0.5).requires_grad


def _instants(rng: np.random.Generator, n: int, m: int, h: float, compiled: bool):
    p0, p1, s, b, k = _completion_cases(rng, n, m, h)
    start, end, tgt, bw, kk = t64(p0), t64(p1), t64(s), t64(b), t64(k)
    total = channel.harvest_along(start, end, tgt[:, None, None, :], bw[:, None, None], kk[:, None, None], h)
    total = total.sum((-2, -1))
    remaining = total * t64(rng.uniform(1e-4, 1.0, n))
    if compiled:
        got = channel.completion_instant(start, end, tgt, bw, kk, h, remaining, total)
    else:
        guess = (remaining / total).clamp(1e-6, 1.0)
        got = channel.completion_instant_by_torch(start, end, tgt, bw, kk, h, remaining, guess)
    return (p0, p1, s, b, k, remaining.numpy()), got.numpy()


@pytest.mark.parametrize("h", [0.05, 0.5])
def test_compiled_completion_instant_matches_brentq_and_torch(h: float) -> None:
    (p0, p1, s, b, k, remaining), compiled = _instants(np.random.default_rng(7), 40, 3, h, compiled=True)
    _, by_torch = _instants(np.random.default_rng(7), 40, 3, h, compiled=False)
    np.testing.assert_allclose(compiled, by_torch, rtol=0, atol=1e-12)
    for i in range(compiled.shape[0]):

        def excess(t: float, i: int = i) -> float:
            return sum(quad_harvest(p0[i, j], p1[i, j], s[i], b[i], k[i], h, t_end=t) for j in range(3)) - remaining[i]

        want = brentq(excess, 0.0, 1.0, xtol=1e-14, rtol=1e-14, maxiter=200)
        assert abs(compiled[i] - want) <= 1e-9, (i, compiled[i], want)


def test_pairs_not_needed_are_zero_and_the_others_unchanged() -> None:
    start, end, tgt, bw, k = _moves(50, 3, 5, seed=3)
    needed = torch.rand(50, 5, generator=torch.Generator().manual_seed(4)) < 0.6
    full = channel.harvest_by_target(start, end, tgt, bw, k, 0.5)
    got = channel.harvest_by_target(start, end, tgt, bw, k, 0.5, needed)
    assert torch.equal(got, torch.where(needed, full, 0.0))
    by_torch = channel.harvest_by_target(start, end.clone().requires_grad_(True), tgt, bw, k, 0.5, needed)
    assert torch.equal(by_torch.detach() == 0, ~needed | (full == 0))
