"""The radio channel (SPEC §2) and what one straight move harvests (SPEC §3).

Rate from target i to an agent at p, flying at height h:

    psi(p) = B * log2(1 + K / (|p - s|^2 + h^2))

Along a move p(t) = p0 + t v, t in [0, 1], write x for the signed distance along the move
(measured from the foot of the perpendicular from s) and r1^2 = (perpendicular distance)^2 + h^2,
r2^2 = r1^2 + K. Then |p - s|^2 + h^2 = x^2 + r1^2 and an antiderivative of
ln((x^2 + r2^2) / (x^2 + r1^2)) in x is

    G(x) = x ln((x^2 + r2^2)/(x^2 + r1^2)) + 2 r2 atan(x / r2) - 2 r1 atan(x / r1).

The time integral over the move is (G(x0 + L) - G(x0)) / (L ln 2). Two numerical cares:
- the atan differences are taken as one atan2, which neither loses the branch when the move
  crosses the foot of the perpendicular nor cancels when the move is far from the target;
- when L is tiny against the distance to the target, G(x1) - G(x0) cancels (the relative
  error grows like 1e-16 * distance / L), so below L = 1e-3 * distance a 6-point
  Gauss-Legendre rule is used instead; there the integrand's nearest complex singularity is
  a thousand move-lengths away and the rule is exact to rounding;
- the difference of the two atan2 terms is itself written as one atan2 plus a term in
  r2 - r1 = k / (r1 + r2), so it does not cancel when k is small against r1^2 (a tiny k, or
  the line of the move far from the target).
All functions take float64 tensors and broadcast over leading dimensions.

Speed. Evaluated op by op in torch, each of the few dozen operations above is one pass over
E x M x T numbers. Where no gradient is needed and the tensors are on the CPU (evaluation,
training rollouts, the Gymnasium env), `harvest_by_target` and `completion_instant` therefore
run compiled loops instead (`channel_kernels`, numba): each pair is computed in registers,
taking only the branch it needs (hover, quadrature or closed form), and summed over agents as it
goes. They mirror the functions here, which stay the definition (and the path wherever a
gradient flows: the critic attack differentiates through the step); tests hold the two to
1e-12 of each other and both to adaptive quadrature.

On the torch path, at 2000 episodes x 30 agents x 100 targets each temporary is 48 MB, and the
passes are then bound by memory (and by the allocator's fresh pages), not by the arithmetic.
`harvest_by_target_in_chunks` therefore runs the same operations on chunks of episodes of about
CHUNK_PAIRS agent-target pairs (a few hundred KiB per temporary, so they stay in cache), and
sums over the agents inside the chunk: memory and cost per episode stay flat in E. A chunk's
length is a multiple of 64 numbers, so that torch's vectorised loops split every chunk as they
split the whole batch (their last few numbers take a scalar path, whose log1p and atan2 may
differ from the vector path's in the last bit): the results are the same to the bit as without
chunks. Only the short moves given to the quadrature are gathered per chunk, not per batch;
no difference from that was seen in the tests or the benchmarks' reports.
"""

from __future__ import annotations

import functools
import math
from types import ModuleType

import numpy as np
import torch
from torch import Tensor

LN2 = math.log(2.0)

SHORT_MOVE_RATIO = 1e-3

# Agent-target pairs per chunk of episodes in `harvest_by_target_in_chunks`: 2^14 float64 are 128 KiB
# per temporary. Measured on the benchmark machine: 2^13 to 2^15 alike; 2^16 and more, or no
# chunks, up to twice as slow per pair at 2000 x 30 x 100.
CHUNK_PAIRS = 2**14


def _unit_rule(points: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre mapped from [-1, 1] to [0, 1]; weights sum to 1, so it gives a mean."""
    nodes, weights = np.polynomial.legendre.leggauss(points)
    return (nodes + 1.0) / 2.0, weights / 2.0


GAUSS_LEGENDRE_6 = _unit_rule(6)


def rate(positions: Tensor, target_xy: Tensor, bandwidth: Tensor, k: Tensor, height: float | Tensor) -> Tensor:
    """Rate psi_ij of every target to every agent.

    positions (..., M, 2); target_xy (T, 2); bandwidth, k (T,) or, per episode, (..., 1, T);
    height a number or (..., 1, 1)  ->  (..., M, T)
    """
    diff = positions[..., :, None, :] - target_xy
    dist_sq = (diff * diff).sum(-1) + height * height
    return bandwidth / LN2 * torch.log1p(k / dist_sq)


def mean_log_gain(x0: Tensor, length: Tensor, r1_sq: Tensor, k: Tensor) -> Tensor:
    """(1/L) * integral_{x0}^{x0+L} ln(1 + k/(x^2 + r1^2)) dx, exact to ~1e-15 relative.

    L = 0 gives the integrand at x0. All arguments broadcast together.
    """
    # Materialised, so that each operation below is one flat loop over contiguous numbers
    # rather than a loop per row of T (the values, and so the results, are the same).
    x0, length, r1_sq, k = (t.contiguous() for t in torch.broadcast_tensors(x0, length, r1_sq, k))
    r1 = torch.sqrt(r1_sq)
    r2_sq = r1_sq + k
    r2 = torch.sqrt(r2_sq)
    x1 = x0 + length
    cross = x0 * x1
    moving = length > 0
    safe_length = torch.where(moving, length, 1.0)
    start_sq = x0 * x0 + r1_sq  # |p0 - s|^2 + h^2
    gain_at_start = torch.log1p(k / start_sq)
    # 2 r2 A2 - 2 r1 A1 with A = atan2(L r, r^2 + x0 x1), rewritten as
    # 2 (r2 - r1) A2 + 2 r1 (A2 - A1) so that nothing cancels when k << r1^2: r2 - r1 is
    # k / (r1 + r2), and A2 - A1 is one atan2 of the two angles' cross and dot products.
    r_sum = r1 + r2
    r2_cross = r2_sq + cross
    angle2 = torch.atan2(length * r2, r2_cross)
    angle_gap = torch.atan2(
        length * k * (cross - r1 * r2) / r_sum, r2_cross * (r1_sq + cross) + length * length * r1 * r2
    )
    gain = (
        x1 * torch.log1p(k / (x1 * x1 + r1_sq)) - x0 * gain_at_start + 2.0 * (k / r_sum) * angle2 + 2.0 * r1 * angle_gap
    ) / safe_length
    # Closed-form relative error is about 1e-16 * distance / L: only moves shorter than a
    # thousandth of their distance to the target go to the quadrature (there the integrand
    # varies by under 0.1% and a 6-point Gauss-Legendre rule is exact to rounding).
    short = length <= SHORT_MOVE_RATIO * torch.sqrt(start_sq)
    # Zero-length moves (hovering, or pushing against a bound) are common: the integrand is
    # then constant and needs no quadrature.
    gain = torch.where(short, gain_at_start, gain)
    tiny = short & moving
    if bool(tiny.any()):
        # Flat positions (every operand is contiguous and of one shape): index_select and one
        # index, cheaper than indexing with one index tensor per dimension; the same numbers.
        flat = tiny.view(-1).nonzero().squeeze(1)
        picked = [t.view(-1).index_select(0, flat) for t in (x0, length, r1_sq, k)]
        gain = gain.view(-1).index_put((flat,), _gauss_legendre_mean(*picked, GAUSS_LEGENDRE_6)).view_as(gain)
    return gain


def _gauss_legendre_mean(
    x0: Tensor, length: Tensor, r1_sq: Tensor, k: Tensor, rule: tuple[np.ndarray, np.ndarray]
) -> Tensor:
    t = torch.as_tensor(rule[0], dtype=x0.dtype, device=x0.device)
    w = torch.as_tensor(rule[1], dtype=x0.dtype, device=x0.device)
    xs = x0[..., None] + length[..., None] * t
    return (w * torch.log1p(k[..., None] / (xs * xs + r1_sq[..., None]))).sum(-1)


def move_geometry(
    start: Tensor, end: Tensor, target_xy: Tensor, height: float | Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Along-track start x0, move length L and r1^2 for every (agent, target) pair.

    start, end (..., M, 2); target_xy (T, 2); height a number or (..., 1, 1)
    ->  x0 (..., M, T), L (..., M, 1), r1_sq (..., M, T)
    """
    move = end - start
    length = torch.linalg.vector_norm(move, dim=-1, keepdim=True)
    # A zero move has no direction; any unit vector gives the right (constant) integrand.
    unit_x = torch.where(length > 0, move[..., :1] / torch.where(length > 0, length, 1.0), 1.0)
    unit_y = torch.where(length > 0, move[..., 1:] / torch.where(length > 0, length, 1.0), 0.0)
    # x and y apart (not one (..., T, 2) difference sliced): contiguous, so the products
    # below run as flat loops.
    dx = start[..., :, None, 0] - target_xy[..., 0]
    dy = start[..., :, None, 1] - target_xy[..., 1]
    x0 = dx * unit_x + dy * unit_y
    cross = dx * unit_y - dy * unit_x
    return x0, length, cross * cross + height * height


def harvest_along(
    start: Tensor,
    end: Tensor,
    target_xy: Tensor,
    bandwidth: Tensor,
    k: Tensor,
    height: float | Tensor,
    fraction: Tensor | None = None,
) -> Tensor:
    """Data each agent harvests from each target while moving start -> end in one time unit.

    With `fraction` (broadcastable to (..., 1, 1)), only the first `fraction` of the unit step.
    start, end (..., M, 2); bandwidth, k (T,) or (..., 1, T); height a number or (..., 1, 1) -> (..., M, T)
    """
    x0, length, r1_sq = move_geometry(start, end, target_xy, height)
    if fraction is not None:
        length = length * fraction
    gain = mean_log_gain(x0, length, r1_sq, k)
    duration = 1.0 if fraction is None else fraction
    return duration * bandwidth / LN2 * gain


@functools.cache
def _compiled() -> ModuleType:
    """The numba kernels (`channel_kernels`), imported on first use: importing numba costs a
    few tenths of a second that commands which never step the simulator should not pay."""
    import harvest_core.sim.channel_kernels as kernels

    return kernels


def _compiled_applies(*tensors: Tensor) -> bool:
    """The compiled loops compute values only: on the CPU, with no gradient to carry."""
    if any(t.device.type != "cpu" or t.dtype != torch.float64 for t in tensors):
        return False
    return not (torch.is_grad_enabled() and any(t.requires_grad for t in tensors))


def _array(t: Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().numpy())


def harvest_by_target(
    start: Tensor,
    end: Tensor,
    target_xy: Tensor,
    bandwidth: Tensor,
    k: Tensor,
    height: float | Tensor,
    needed: Tensor | None = None,
    active: Tensor | None = None,
) -> Tensor:
    """Data all agents together harvest from each target over one step: `harvest_along`
    summed over the agents, by the compiled loop where it applies, else on chunks of episodes
    (see the module's note on speed). With `needed` (E, T) bool, the pairs not needed (a
    target already complete: its harvest is dropped) are 0 and, in the compiled loop, not
    computed at all. Each episode may have a world of its own (a disruption of the environment:
    bandwidth, k (E, T), height (E,)), and with `active` (E, M) bool an agent that is not active
    (stopped) harvests nothing.

    start, end (E, M, 2); target_xy (T, 2); bandwidth, k (T,) or (E, T); height a number or (E,) -> (E, T)
    """
    episodes, targets, agents = start.shape[0], target_xy.shape[0], start.shape[1]
    per_row = _per_row(episodes, targets, bandwidth, k, height)
    if _compiled_applies(start, end, target_xy, *per_row):
        out = np.empty((episodes, targets))
        wanted = np.ones((episodes, targets), dtype=np.bool_) if needed is None else _array(needed)
        on = np.ones((episodes, agents), dtype=np.bool_) if active is None else _array(active)
        bw, kk, h = (_array(t) for t in per_row)
        _compiled().harvest_by_target(_array(start), _array(end), _array(target_xy), bw, kk, h, wanted, on, out)
        return torch.from_numpy(out)
    harvest = harvest_by_target_in_chunks(start, end, target_xy, *per_row, active)
    return harvest if needed is None else torch.where(needed, harvest, 0.0)


def _per_row(episodes: int, targets: int, bandwidth: Tensor, k: Tensor, height: float | Tensor) -> tuple[Tensor, ...]:
    """bandwidth, k as (E, T) and height as (E,): one world per episode, the scenario's shared
    ones repeated (a view: no copy is made until the compiled loop asks for contiguous numbers)."""
    h = torch.as_tensor(height, dtype=bandwidth.dtype, device=bandwidth.device)
    return (bandwidth.expand(episodes, targets), k.expand(episodes, targets), h.expand(episodes))


def harvest_by_target_in_chunks(
    start: Tensor,
    end: Tensor,
    target_xy: Tensor,
    bandwidth: Tensor,
    k: Tensor,
    height: float | Tensor,
    active: Tensor | None = None,
) -> Tensor:
    """`harvest_by_target` by torch operations on chunks of episodes (differentiable).
    bandwidth, k (T,) or (E, T); height a number or (E,); active (E, M) bool or None."""
    episodes, pairs = start.shape[0], start.shape[1] * target_xy.shape[0]
    bandwidth, k, height = _per_row(episodes, target_xy.shape[0], bandwidth, k, height)
    # Rows per chunk: about CHUNK_PAIRS pairs, and rows * pairs a multiple of 64.
    step = 64 // math.gcd(64, pairs)
    rows = max(step, CHUNK_PAIRS // pairs // step * step)

    def chunk(i: int, j: int) -> Tensor:
        along = harvest_along(
            start[i:j], end[i:j], target_xy, bandwidth[i:j, None, :], k[i:j, None, :], height[i:j, None, None]
        )
        if active is not None:
            along = along * active[i:j, :, None]
        return along.sum(dim=1)

    if episodes <= rows:
        return chunk(0, episodes)
    # torch.cat, not writes into one buffer: the critic attack differentiates through this.
    return torch.cat([chunk(i, min(i + rows, episodes)) for i in range(0, episodes, rows)])


def completion_instant(
    start: Tensor,
    end: Tensor,
    target_xy: Tensor,
    bandwidth: Tensor,
    k: Tensor,
    height: float | Tensor,
    remaining: Tensor,
    total: Tensor | None = None,
    iterations: int = 50,
    active: Tensor | None = None,
) -> Tensor:
    """Smallest t in (0, 1] at which the harvest of the step reaches `remaining`.

    Safeguarded Newton on F(t) = sum_j harvest_j(t) - remaining (F is increasing, F' = the rates
    at time t), started from the constant-rate guess remaining / total, where `total` is the
    harvest of the whole step; it converges in a handful of iterations.
    start, end (B, M, 2); target_xy (B, 2); bandwidth, k, remaining, total (B,); height a number or
    (B,); active (B, M) bool or None (a stopped agent harvests nothing) -> t (B,).
    Rows whose total harvest falls short of `remaining` (within the completion tolerance) get 1.
    Computed row by row by the compiled loop where it applies (the same iterations and stops).
    """
    guess = torch.full_like(remaining, 0.5) if total is None else (remaining / total).clamp(1e-6, 1.0)
    rows, agents = start.shape[0], start.shape[1]
    h = torch.as_tensor(height, dtype=remaining.dtype, device=remaining.device).expand(rows)
    on = torch.ones(rows, agents, dtype=torch.bool, device=start.device) if active is None else active
    if _compiled_applies(start, end, target_xy, bandwidth, k, remaining, guess):
        kernels = _compiled()
        out = np.empty(rows)
        arrays = [_array(t) for t in (start, end, target_xy, bandwidth, k, h)]
        kernels.completion_instant(*arrays, _array(on), _array(remaining), _array(guess), iterations, out)
        return torch.from_numpy(out)
    return completion_instant_by_torch(start, end, target_xy, bandwidth, k, h, remaining, guess, iterations, on)


def completion_instant_by_torch(
    start: Tensor,
    end: Tensor,
    target_xy: Tensor,
    bandwidth: Tensor,
    k: Tensor,
    height: float | Tensor,
    remaining: Tensor,
    guess: Tensor,
    iterations: int = 50,
    active: Tensor | None = None,
) -> Tensor:
    """`completion_instant` by torch operations on all rows at once, from the first guess t (B,).
    height a number or (B,); active (B, M) bool or None."""
    # One target per row: (B, 1, 1, 2) broadcasts against the (B, M, 1, 2) agent offsets.
    tgt, bw, kk = target_xy[:, None, None, :], bandwidth[:, None, None], k[:, None, None]
    on = 1.0 if active is None else active[:, :, None].to(remaining.dtype)
    height = torch.as_tensor(height, dtype=remaining.dtype, device=remaining.device).expand(remaining.shape[0])
    height = height[:, None, None]
    lo = torch.zeros_like(remaining)
    hi = torch.ones_like(remaining)
    t = guess
    settled = torch.zeros_like(remaining, dtype=torch.bool)
    # The geometry of the move does not depend on t: only its length is scaled (as in
    # `harvest_along` with a fraction, which this loop computes, without redoing the geometry).
    x0, full_length, r1_sq = move_geometry(start, end, tgt, height)
    for _ in range(iterations):
        fraction = t[:, None, None]
        got = fraction * bw / LN2 * mean_log_gain(x0, full_length * fraction, r1_sq, kk) * on
        f = got.sum(dim=(-2, -1)) - remaining
        lo = torch.where(f < 0, t, lo)
        hi = torch.where(f >= 0, t, hi)
        here = start + t[:, None, None] * (end - start)
        slope = (rate(here, tgt, bw, kk, height) * on).sum(dim=(-2, -1))
        newton = t - f / slope
        inside = (newton >= lo) & (newton <= hi)  # inclusive: at the root newton == t == hi
        t_next = torch.where(inside, newton, 0.5 * (lo + hi))
        # 1e-14 in t is far below the 1e-9 the SPEC asks; waiting for exact equality would
        # spin on rounding noise. A row that has converged stays put, so that its answer does
        # not depend on which other rows share the batch.
        done = ((t_next - t).abs() <= 1e-14) | (hi - lo <= 1e-14)
        t = torch.where(settled, t, t_next)
        settled = settled | done
        if bool(settled.all()):
            break
    return t.clamp(0.0, 1.0)
