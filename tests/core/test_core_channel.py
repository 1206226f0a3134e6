"""SPEC §2-3: the rate, the segment integral and completion instants, against scipy.

The reference integrand uses log1p: log2(1 + K/d) loses ~1e-10 relative when K/d ~ 1e-6
(far-away targets), which would be the reference's error, not the code's.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.integrate import quad
from scipy.optimize import brentq

from harvest_core.sim.channel import completion_instant, harvest_along, mean_log_gain, rate

F64 = torch.float64
REL = 1e-9


def t64(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=float), dtype=F64)


def psi(x: float, y: float, s, b: float, k: float, h: float) -> float:
    return b / math.log(2.0) * math.log1p(k / ((x - s[0]) ** 2 + (y - s[1]) ** 2 + h * h))


def quad_harvest(p0, p1, s, b, k, h, t_end: float = 1.0) -> float:
    """integral_0^t_end psi(p0 + u (p1 - p0)) du by adaptive quadrature (epsrel 1e-13)."""
    vx, vy = p1[0] - p0[0], p1[1] - p0[1]

    def f(u: float) -> float:
        return psi(p0[0] + u * vx, p0[1] + u * vy, s, b, k, h)

    points = None
    l2 = vx * vx + vy * vy
    if l2 > 0:
        # The rate peaks at the foot of the perpendicular: tell quad where.
        u_foot = ((s[0] - p0[0]) * vx + (s[1] - p0[1]) * vy) / l2
        if 0 < u_foot < t_end:
            points = [u_foot]
    value, _ = quad(f, 0.0, t_end, epsabs=0.0, epsrel=1e-13, limit=500, points=points)
    return value


def random_segments(rng: np.random.Generator, n: int, kind: str):
    """n segments (p0, p1), targets s, bandwidths, ks of one family."""
    p0 = rng.uniform(-10, 10, (n, 2))
    angle = rng.uniform(-math.pi, math.pi, n)
    direction = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    s = rng.uniform(-10, 10, (n, 2))
    if kind == "random":
        length = rng.uniform(0, 1.5, n)
    elif kind == "zero":
        length = np.zeros(n)
    elif kind == "1e-9":
        length = np.full(n, 1e-9)
        s = p0 + rng.normal(0, 1, (n, 2))
    elif kind == "1e-6":
        length = np.full(n, 1e-6)
        s = p0 + rng.normal(0, 1, (n, 2))
    elif kind == "long":
        length = rng.uniform(5, 20, n)
    elif kind == "far":
        length = rng.uniform(0, 2, n)
        # Far away in every direction, and far away straight ahead / behind on the line of motion.
        dist = 10 ** rng.uniform(1.5, 3, n)
        off = angle + np.where(rng.random(n) < 0.5, rng.uniform(-math.pi, math.pi, n), rng.normal(0, 1e-3, n))
        s = p0 + dist[:, None] * np.stack([np.cos(off), np.sin(off)], axis=1)
    elif kind == "over":
        # Straight over a target (h is 0.05 for this family): the target lies on the segment.
        length = rng.uniform(0.01, 1.5, n)
        s = p0 + rng.uniform(0, 1, n)[:, None] * length[:, None] * direction
    else:  # pragma: no cover
        raise KeyError(kind)
    p1 = p0 + length[:, None] * direction
    b = rng.uniform(0.3, 3, n)
    k = rng.uniform(0.1, 3, n)
    return p0, p1, s, b, k


FAMILIES = {  # kind: (segments, heights)
    "random": (600, (0.05, 0.5, 1.0)),
    "zero": (150, (0.05, 0.5)),
    "1e-9": (150, (0.05, 0.5)),
    "1e-6": (150, (0.05, 0.5)),
    "long": (300, (0.05, 0.5, 2.0)),
    "far": (300, (0.05, 0.5)),
    "over": (400, (0.05,)),
}


@pytest.mark.parametrize("kind", list(FAMILIES))
def test_segment_integral_matches_quadrature(kind: str) -> None:
    n, heights = FAMILIES[kind]
    rng = np.random.default_rng(list(FAMILIES).index(kind))
    worst = 0.0
    for h in heights:
        p0, p1, s, b, k = random_segments(rng, n, kind)
        # One vectorised call: segment i is one batch row, with its own target (as
        # completion_instant calls it): start (n, 1, 2), target (n, 1, 1, 2) -> (n, 1, 1).
        got = harvest_along(
            t64(p0)[:, None, :],
            t64(p1)[:, None, :],
            t64(s)[:, None, None, :],
            t64(b)[:, None, None],
            t64(k)[:, None, None],
            h,
        )
        assert got.shape == (n, 1, 1)
        got = got.reshape(n).numpy()
        for i in range(n):
            want = quad_harvest(p0[i], p1[i], s[i], b[i], k[i], h)
            err = abs(got[i] - want) / want
            worst = max(worst, err)
            assert err <= REL, (
                f"{kind} h={h} segment {i}: p0={p0[i].tolist()} p1={p1[i].tolist()} s={s[i].tolist()} "
                f"b={b[i]} k={k[i]}: {got[i]!r} vs quad {want!r} (rel {err:.2e})"
            )
    assert worst < REL


def test_segment_integral_h005_straight_over_target_closed_form_cases() -> None:
    """h = 0.05 with the target exactly on the path, at the centre, at an end, and with the
    move length on both sides of r1 = h (closed form vs 16-point rule switch)."""
    h, b, k = 0.05, 1.0, 0.7
    s = (0.0, 0.0)
    for length in (0.01, 0.049, 0.05, 0.0500001, 0.051, 0.1, 0.3, 1.0):
        for where in (0.0, 0.25, 0.5, 1.0):
            p0 = (-where * length, 0.0)
            p1 = (p0[0] + length, 0.0)
            got = float(harvest_along(t64([p0])[None], t64([p1])[None], t64([s]), t64([b]), t64([k]), h)[0, 0, 0])
            want = quad_harvest(p0, p1, s, b, k, h)
            assert got == pytest.approx(want, rel=REL, abs=0), (length, where)


# Geometries checked against mpmath at 40 digits (independent of scipy). The first is a far
# target (~700 away, k = 0.116) with a 1.19-long move: the atan2 pair of the closed form cancels
# there (its terms are ~2L each, their difference ~2Lk/d^2), which a quadrature does not.
MPMATH_CASES = [
    (
        (-6.583811133758268, -9.225745301395488),
        (-5.596302846781798, -9.890333288188433),
        (-268.17297604535815, -672.26749965561),
        2.77671402243745,
        0.11619659197645055,
        0.5,
    ),
    ((0.0, 0.0), (0.12, 0.0), (70.0, 70.0), 1.0, 0.1, 0.5),
    ((0.0, 0.0), (1.0, 0.0), (0.5, 0.0), 1.0, 0.7, 0.05),
    ((0.0, 0.0), (0.05, 0.0), (0.025, 0.0), 1.0, 0.7, 0.05),
    ((3.0, 1.0), (3.0, 1.0 + 1e-9), (3.0, 1.0), 0.5, 0.7, 0.5),
    ((0.0, 0.0), (20.0, 0.0), (10.0, 0.3), 2.0, 0.7, 0.5),
    ((0.0, 0.0), (1.0, 0.0), (1000.0, 0.0), 1.0, 0.7, 0.5),
    # Tiny k against r1^2 (the atan2 pair cancelled before it was rewritten), and a long move
    # whose line passes far from the target.
    ((0.0, 0.0), (3.0, 0.0), (1.5, 2.0), 1.0, 1e-9, 0.5),
    ((0.0, 0.0), (3.0, 0.0), (1.5, 0.5), 1.0, 1e-9, 0.05),
    ((0.0, 0.0), (20000.0, 0.0), (10000.0, 10000.0), 1.0, 0.7, 0.5),
    ((0.0, 0.0), (1.0, 0.0), (0.5, 30.0), 1.0, 1e-12, 0.5),
]


@pytest.mark.parametrize("case", range(len(MPMATH_CASES)))
def test_segment_integral_matches_mpmath(case: int) -> None:
    mpmath = pytest.importorskip("mpmath")
    p0, p1, s, b, k, h = MPMATH_CASES[case]
    mp = mpmath.mp
    got = float(harvest_along(t64([p0])[None], t64([p1])[None], t64([s]), t64([b]), t64([k]), h)[0, 0, 0])
    with mpmath.workdps(40):
        P0, P1, S = ([mp.mpf(c) for c in v] for v in (p0, p1, s))

        def f(u):
            d2 = (P0[0] + u * (P1[0] - P0[0]) - S[0]) ** 2 + (P0[1] + u * (P1[1] - P0[1]) - S[1]) ** 2 + mp.mpf(h) ** 2
            return mp.mpf(b) / mp.log(2) * mp.log1p(mp.mpf(k) / d2)

        want = mp.quad(f, [0, mp.mpf(1) / 2, 1])
        err = float(abs((mp.mpf(got) - want) / want))
    assert err <= REL, f"case {case}: {got!r} vs mpmath {mpmath.nstr(want, 20)} (rel {err:.2e})"


def test_harvest_along_broadcasts_agents_and_targets() -> None:
    """The documented layout: E episodes x M agents against T shared targets -> (E, M, T)."""
    rng = np.random.default_rng(7)
    e, m, t = 4, 3, 5
    h = 0.5
    start = rng.uniform(0, 10, (e, m, 2))
    end = start + rng.uniform(-1, 1, (e, m, 2))
    end[0, 0] = start[0, 0]  # one hover
    targets = rng.uniform(0, 10, (t, 2))
    bw = rng.uniform(0.5, 2, t)
    kk = rng.uniform(0.5, 1, t)
    got = harvest_along(t64(start), t64(end), t64(targets), t64(bw), t64(kk), h)
    assert got.shape == (e, m, t)
    assert got.dtype == F64
    for i in range(e):
        for j in range(m):
            for q in range(t):
                want = quad_harvest(start[i, j], end[i, j], targets[q], bw[q], kk[q], h)
                assert float(got[i, j, q]) == pytest.approx(want, rel=REL, abs=0)


def test_fraction_is_the_integral_over_the_first_part_of_the_step() -> None:
    rng = np.random.default_rng(11)
    n, h = 60, 0.05
    p0 = rng.uniform(0, 3, (n, 2))
    p1 = p0 + rng.uniform(-1, 1, (n, 2))
    s = p0 + rng.uniform(-1, 1, (n, 2))
    frac = rng.uniform(0, 1, n)
    got = harvest_along(
        t64(p0)[:, None],
        t64(p1)[:, None],
        t64(s)[:, None, None],
        t64(np.ones(n))[:, None, None],
        t64(np.full(n, 0.7))[:, None, None],
        h,
        fraction=t64(frac)[:, None, None],
    )
    for i in range(n):
        want = quad_harvest(p0[i], p1[i], s[i], 1.0, 0.7, h, t_end=frac[i])
        assert float(got[i, 0, 0]) == pytest.approx(want, rel=REL, abs=1e-300)


def test_zero_length_move_is_the_rate_times_one() -> None:
    pos = t64([[[1.0, 2.0], [3.5, -1.0]]])
    targets = t64([[0.0, 0.0], [3.5, -1.0]])
    bw, kk, h = t64([0.5, 2.0]), t64([0.7, 0.7]), 0.5
    got = harvest_along(pos, pos.clone(), targets, bw, kk, h)
    torch.testing.assert_close(got, rate(pos, targets, bw, kk, h), rtol=1e-15, atol=0)
    # psi over the target itself: B log2(1 + K / h^2).
    assert float(got[0, 1, 1]) == pytest.approx(2.0 * math.log2(1 + 0.7 / 0.25), rel=1e-15)


def test_rate_is_shannon_friis_and_rates_of_agents_add() -> None:
    pos = t64([[[0.0, 0.0], [3.0, 4.0]]])
    target = t64([[0.0, 0.0]])
    got = rate(pos, target, t64([1.5]), t64([2.0]), 1.0)
    assert float(got[0, 0, 0]) == pytest.approx(1.5 * math.log2(1 + 2.0 / 1.0), rel=1e-15)
    assert float(got[0, 1, 0]) == pytest.approx(1.5 * math.log2(1 + 2.0 / 26.0), rel=1e-15)


def test_mean_log_gain_at_zero_length_is_the_integrand() -> None:
    x0, r1_sq, k = t64([0.3, -2.0, 50.0]), t64([0.0025, 1.0, 0.25]), t64([0.7, 0.7, 2.0])
    got = mean_log_gain(x0, torch.zeros(3, dtype=F64), r1_sq, k)
    torch.testing.assert_close(got, torch.log1p(k / (x0 * x0 + r1_sq)), rtol=1e-15, atol=0)


# ----------------------------------------------------------------- completion instants


def _completion_cases(rng: np.random.Generator, n: int, m: int, h: float):
    p0 = rng.uniform(0, 4, (n, m, 2))
    length = rng.uniform(0, 1.0, (n, m))
    length[rng.random((n, m)) < 0.2] = 0.0  # some agents hover
    angle = rng.uniform(-math.pi, math.pi, (n, m))
    p1 = p0 + length[..., None] * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    s = rng.uniform(0, 4, (n, 2))
    over = rng.random(n) < 0.3  # target right under the first agent's path
    s[over] = p0[over, 0] + rng.uniform(0, 1, over.sum())[:, None] * (p1[over, 0] - p0[over, 0])
    b = rng.uniform(0.5, 2, n)
    k = rng.uniform(0.3, 1, n)
    return p0, p1, s, b, k


@pytest.mark.parametrize("with_total", [False, True], ids=["no-total", "with-total"])
@pytest.mark.parametrize("h", [0.05, 0.5, 1.0])
def test_completion_instant_matches_brentq(h: float, with_total: bool) -> None:
    rng = np.random.default_rng(int(h * 100))
    n, m = 50, 2
    p0, p1, s, b, k = _completion_cases(rng, n, m, h)
    totals = np.array([sum(quad_harvest(p0[i, j], p1[i, j], s[i], b[i], k[i], h) for j in range(m)) for i in range(n)])
    frac = rng.uniform(1e-4, 1.0, n)
    frac[:3] = [1e-9, 0.999999, 1.0]
    remaining = frac * totals
    if with_total:  # as the environment calls it: the whole step's harvest as a starting guess
        got = completion_instant(t64(p0), t64(p1), t64(s), t64(b), t64(k), h, t64(remaining), t64(totals)).numpy()
    else:
        got = completion_instant(t64(p0), t64(p1), t64(s), t64(b), t64(k), h, t64(remaining)).numpy()
    assert got.shape == (n,)
    for i in range(n):

        def excess(t: float, i: int = i) -> float:
            return sum(quad_harvest(p0[i, j], p1[i, j], s[i], b[i], k[i], h, t_end=t) for j in range(m)) - remaining[i]

        want = 1.0 if frac[i] == 1.0 else brentq(excess, 0.0, 1.0, xtol=1e-14, rtol=1e-14, maxiter=200)
        assert abs(got[i] - want) <= 1e-9, f"row {i} (frac {frac[i]}): t*={got[i]!r}, brentq {want!r}"


def test_completion_instant_hovering_is_remaining_over_rate() -> None:
    """Hovering at constant rate r: t* = remaining / r exactly (closed form)."""
    h, b, k = 1.0, 1.0, 3.0  # rate over the target: log2(4) = 2
    start = t64([[[0.0, 0.0]], [[0.0, 0.0]], [[0.0, 0.0]]])
    got = completion_instant(
        start, start.clone(), t64([[0.0, 0.0]] * 3), t64([b] * 3), t64([k] * 3), h, t64([0.2, 1.0, 1.999999])
    )
    torch.testing.assert_close(got, t64([0.1, 0.5, 0.9999995]), rtol=0, atol=1e-12)


def test_completion_instant_short_of_remaining_gives_one() -> None:
    start = t64([[[0.0, 0.0]]])
    got = completion_instant(start, start.clone(), t64([[0.0, 0.0]]), t64([1.0]), t64([3.0]), 1.0, t64([5.0]))
    assert float(got[0]) == pytest.approx(1.0, abs=1e-9)


def test_completion_instant_of_a_row_does_not_depend_on_its_batch():
    gen = torch.Generator().manual_seed(0)
    start = torch.rand(6, 3, 2, generator=gen, dtype=torch.float64) * 10
    end = start + torch.rand(6, 3, 2, generator=gen, dtype=torch.float64) - 0.5
    tgt = torch.rand(6, 2, generator=gen, dtype=torch.float64) * 10
    bw = torch.full((6,), 1.0, dtype=torch.float64)
    k = torch.full((6,), 0.7, dtype=torch.float64)
    total = harvest_along(start, end, tgt[:, None, None, :], bw[:, None, None], k[:, None, None], 0.5).sum((-2, -1))
    rem = total * torch.linspace(0.05, 0.95, 6, dtype=torch.float64)
    together = completion_instant(start, end, tgt, bw, k, 0.5, rem, total)
    alone = torch.cat(
        [
            completion_instant(
                start[i : i + 1],
                end[i : i + 1],
                tgt[i : i + 1],
                bw[i : i + 1],
                k[i : i + 1],
                0.5,
                rem[i : i + 1],
                total[i : i + 1],
            )
            for i in range(6)
        ]
    )
    assert torch.equal(together, alone)


def _moves(episodes: int, agents: int, targets: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    start = torch.rand(episodes, agents, 2, generator=g, dtype=F64) * 10
    end = start + torch.rand(episodes, agents, 2, generator=g, dtype=F64) * 2 - 1
    end[::3] = start[::3]  # hovering
    end[1::5] = start[1::5] + 1e-6  # short moves: the quadrature
    tgt = torch.rand(targets, 2, generator=g, dtype=F64) * 10
    return start, end, tgt, torch.rand(targets, generator=g, dtype=F64) + 0.5, torch.full((targets,), 0.7, dtype=F64)


@pytest.mark.parametrize(
    ("episodes", "agents", "targets", "chunk"), [(37, 3, 4, 64), (100, 5, 7, 300), (9, 30, 100, 2**14), (2, 1, 1, 1)]
)
def test_harvest_by_target_on_chunks_is_the_sum_over_agents_to_the_bit(
    monkeypatch, episodes, agents, targets, chunk
) -> None:
    import harvest_core.sim.channel as channel

    start, end, tgt, bw, k = _moves(episodes, agents, targets)
    whole = harvest_along(start, end, tgt, bw, k, 0.5).sum(dim=1)
    monkeypatch.setattr(channel, "CHUNK_PAIRS", chunk)
    got = channel.harvest_by_target_in_chunks(start, end, tgt, bw, k, 0.5)
    assert got.shape == (episodes, targets)
    assert torch.equal(got, whole)


def test_harvest_by_target_on_chunks_passes_gradients(monkeypatch) -> None:
    import harvest_core.sim.channel as channel

    monkeypatch.setattr(channel, "CHUNK_PAIRS", 8)  # many chunks
    start, end, tgt, bw, k = _moves(20, 2, 3)
    end = end.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(channel.harvest_by_target(start, end, tgt, bw, k, 0.5).sum(), end)
    (want,) = torch.autograd.grad(harvest_along(start, end, tgt, bw, k, 0.5).sum(), end)
    torch.testing.assert_close(grad, want, rtol=1e-12, atol=0)
