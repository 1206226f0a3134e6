"""The channel's two hot loops (`channel.harvest_by_target`, `channel.completion_instant`)
compiled by numba.

Why a second implementation of `channel.mean_log_gain`: evaluated op by op, even in chunks of
episodes that stay in cache, the closed form costs one pass over memory per operation (about
forty of them, and the 6-point quadrature's six log1p on every short move). Here:
- `harvest_by_target` makes two compiled passes over a chunk of pairs: the first computes each
  pair's geometry, takes only the branch the pair needs (hover, quadrature or closed form) and
  writes the arguments of its log1p and atan2; numpy then evaluates those with its vectorised
  log1p and arctan2 (1-3 ns a number here, where the C library's scalar atan2 takes 20-25 ns
  and log1p 13); the second pass puts each pair's value together and sums over agents;
- `completion_instant` runs the safeguarded Newton row by row, in registers (a few rows per
  step, so scalar calls are cheap there).
The formulas, the thresholds and the order of the cases are `channel.mean_log_gain`'s; the
maths is explained there. Both are tested against adaptive quadrature to 1e-9 and against each
other (tests/core/test_core_channel_kernels.py). They agree to rounding of the closed form
(whose own relative error is about 1e-16 * distance / L), not bit for bit: numpy, the C
library and torch each have their own log1p and atan2. Measured by `benchmarks/kernel_scaling.py`.

The torch functions stay the definition wherever a gradient flows (the critic attack
differentiates through the step) and off the CPU; `channel` picks.

Compiled on first use and cached on disk (numba's `cache=True`, beside this file or in the
user's cache directory, NUMBA_CACHE_DIR to choose), so a process pays the compilation once per
machine and then only numba's import and the load of the cached code (about 0.7 s here).
Arguments are C-contiguous float64 arrays.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# One definition of each: the constants and the quadrature rule are channel's (numba freezes
# module globals into the compiled code).
from harvest_core.sim.channel import GAUSS_LEGENDRE_6, LN2, SHORT_MOVE_RATIO

GL6_NODES, GL6_WEIGHTS = GAUSS_LEGENDRE_6

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


# A pair's case; the order of the tests is mean_log_gain's (_SKIP: not needed, not computed).
_SKIP, _HOVER, _SHORT, _CLOSED = 0, 1, 2, 3


@njit(**_JIT)
def _case(length: float, start_sq: float) -> int:
    """Hover (the integrand at the start), the 6-point rule (a move under 1e-3 of its distance
    to the target), or the closed form: `channel.mean_log_gain`'s thresholds."""
    if length <= SHORT_MOVE_RATIO * math.sqrt(start_sq):
        return _SHORT if length > 0.0 else _HOVER
    return _CLOSED


@njit(**_JIT)
def _short_argument(x0: float, length: float, r1_sq: float, k: float, q: int) -> float:
    """k / (x^2 + r1^2) at the rule's q-th node: its log1p is the integrand there."""
    x = x0 + length * GL6_NODES[q]
    return k / (x * x + r1_sq)


@njit(**_JIT)
def _closed_form_arguments(
    x0: float, length: float, r1_sq: float, k: float
) -> tuple[float, float, float, float, float, float, float, float]:
    """What the closed form needs besides log1p(k / start_sq): the log1p argument at the end of
    the move, the (y, x) of its two atan2, then x1, k / (r1 + r2) and r1."""
    r1 = math.sqrt(r1_sq)
    r2_sq = r1_sq + k
    r2 = math.sqrt(r2_sq)
    x1 = x0 + length
    cross = x0 * x1
    r_sum = r1 + r2
    r2_cross = r2_sq + cross
    return (
        k / (x1 * x1 + r1_sq),
        length * r2,
        r2_cross,
        length * k * (cross - r1 * r2) / r_sum,
        r2_cross * (r1_sq + cross) + length * length * r1 * r2,
        x1,
        k / r_sum,
        r1,
    )


@njit(**_JIT)
def _closed_form(
    x0: float,
    x1: float,
    length: float,
    log_start: float,
    log_end: float,
    angle2: float,
    angle_gap: float,
    k_over_rsum: float,
    r1: float,
) -> float:
    """The closed form's mean log gain from its evaluated logs and angles (channel.mean_log_gain)."""
    return (x1 * log_end - x0 * log_start + 2.0 * k_over_rsum * angle2 + 2.0 * r1 * angle_gap) / length


@njit(**_JIT)
def _mean_log_gain(x0: float, length: float, r1_sq: float, k: float) -> float:
    """(1/L) * integral_{x0}^{x0+L} ln(1 + k/(x^2 + r1^2)) dx: `channel.mean_log_gain` for one pair."""
    start_sq = x0 * x0 + r1_sq
    case = _case(length, start_sq)
    if case == _SHORT:
        total = 0.0
        for q in range(GL6_NODES.shape[0]):
            total += GL6_WEIGHTS[q] * math.log1p(_short_argument(x0, length, r1_sq, k, q))
        return total
    gain_at_start = math.log1p(k / start_sq)
    if case == _HOVER:
        return gain_at_start
    end_arg, a2_y, a2_x, gap_y, gap_x, x1, k_over_rsum, r1 = _closed_form_arguments(x0, length, r1_sq, k)
    angle2, angle_gap = math.atan2(a2_y, a2_x), math.atan2(gap_y, gap_x)
    return _closed_form(x0, x1, length, gain_at_start, math.log1p(end_arg), angle2, angle_gap, k_over_rsum, r1)


# The scalar kernel under a public name, for compiled callers elsewhere (the proved bound's
# per-move bounds, harvest_core.verify.bound_kernels).
mean_log_gain = _mean_log_gain


@njit(**_JIT)
def _direction(mx: float, my: float) -> tuple[float, float, float]:
    """Length and unit vector of a move; a zero move has no direction, and any unit vector
    gives the right (constant) integrand."""
    length = math.sqrt(mx * mx + my * my)
    if length > 0.0:
        return length, mx / length, my / length
    return length, 1.0, 0.0


@njit(**_JIT)
def _along_track(dx: float, dy: float, ux: float, uy: float, h_sq: float) -> tuple[float, float]:
    """x0 and r1^2 (`channel.move_geometry`) of a target at offset (dx, dy) from the start."""
    cross = dx * uy - dy * ux
    return dx * ux + dy * uy, cross * cross + h_sq


# Rows of `closed`: the log1p argument at the end of the move, the two atan2 pairs (y, x), then
# what `_combine` needs to put the closed form together.
_END_ARG, _A2_Y, _A2_X, _GAP_Y, _GAP_X, _X0, _X1, _K_OVER_RSUM, _R1, _LENGTH = range(10)


@njit(**_JIT)
def _classify(
    start: np.ndarray,
    end: np.ndarray,
    target_xy: np.ndarray,
    k: np.ndarray,
    height: np.ndarray,
    needed: np.ndarray,
    active: np.ndarray,
    first: int,
    last: int,
    kind: np.ndarray,
    start_arg: np.ndarray,
    short_args: np.ndarray,
    closed: np.ndarray,
) -> tuple[int, int]:
    """Pass 1 over the pairs of episodes [first, last), in (episode, agent, target) order: each
    pair's case, and the arguments of its log1p and atan2 (evaluated next, vectorised, by numpy).
    Returns the numbers of short and of closed-form pairs (stored in pair order: `_combine`
    finds each pair's by counting). k (E, T) and height (E,) are each episode's own (a
    disrupted world); an agent that is not `active` (stopped) harvests nothing."""
    pair, shorts, closeds = 0, 0, 0
    for e in range(first, last):
        h_sq = height[e] * height[e]
        for j in range(start.shape[1]):
            sx, sy = start[e, j, 0], start[e, j, 1]
            length, ux, uy = _direction(end[e, j, 0] - sx, end[e, j, 1] - sy)
            for i in range(target_xy.shape[0]):
                start_arg[pair] = 0.0
                if not needed[e, i] or not active[e, j]:
                    kind[pair] = _SKIP
                    pair += 1
                    continue
                x0, r1_sq = _along_track(sx - target_xy[i, 0], sy - target_xy[i, 1], ux, uy, h_sq)
                start_sq = x0 * x0 + r1_sq
                case = _case(length, start_sq)
                kind[pair] = case
                if case == _SHORT:
                    for q in range(GL6_NODES.shape[0]):
                        short_args[GL6_NODES.shape[0] * shorts + q] = _short_argument(x0, length, r1_sq, k[e, i], q)
                    shorts += 1
                    pair += 1
                    continue
                start_arg[pair] = k[e, i] / start_sq
                if case == _CLOSED:
                    c = closeds
                    (
                        closed[_END_ARG, c],
                        closed[_A2_Y, c],
                        closed[_A2_X, c],
                        closed[_GAP_Y, c],
                        closed[_GAP_X, c],
                        closed[_X1, c],
                        closed[_K_OVER_RSUM, c],
                        closed[_R1, c],
                    ) = _closed_form_arguments(x0, length, r1_sq, k[e, i])
                    closed[_X0, c], closed[_LENGTH, c] = x0, length
                    closeds += 1
                pair += 1
    return shorts, closeds


@njit(**_JIT)
def _combine(
    first: int,
    last: int,
    agents: int,
    bandwidth: np.ndarray,
    kind: np.ndarray,
    start_log: np.ndarray,
    short_logs: np.ndarray,
    closed: np.ndarray,
    out: np.ndarray,
) -> None:
    """Pass 2: each pair's mean log gain from the evaluated logs and angles, summed over agents."""
    pair, short, c, points = 0, 0, 0, GL6_NODES.shape[0]
    for e in range(first, last):
        for i in range(out.shape[1]):
            out[e, i] = 0.0
        for _ in range(agents):
            for i in range(out.shape[1]):
                case = kind[pair]
                if case == _HOVER:
                    gain = start_log[pair]
                elif case == _SHORT:
                    gain = 0.0
                    for q in range(points):
                        gain += GL6_WEIGHTS[q] * short_logs[points * short + q]
                    short += 1
                elif case == _CLOSED:
                    gain = _closed_form(
                        closed[_X0, c],
                        closed[_X1, c],
                        closed[_LENGTH, c],
                        start_log[pair],
                        closed[_END_ARG, c],
                        closed[_A2_Y, c],
                        closed[_GAP_Y, c],
                        closed[_K_OVER_RSUM, c],
                        closed[_R1, c],
                    )
                    c += 1
                else:
                    pair += 1
                    continue
                out[e, i] += bandwidth[e, i] / LN2 * gain
                pair += 1


def harvest_by_target(
    start: np.ndarray,
    end: np.ndarray,
    target_xy: np.ndarray,
    bandwidth: np.ndarray,
    k: np.ndarray,
    height: np.ndarray,
    needed: np.ndarray,
    active: np.ndarray,
    out: np.ndarray,
    chunk_pairs: int = 2**13,
) -> None:
    """out[e, i] = data all agents harvest from target i over the step start -> end where
    needed[e, i], else 0 (not computed); agents not `active` (stopped) are left out.

    In chunks of episodes of about `chunk_pairs` pairs (their buffers stay in cache), two
    compiled passes around numpy's vectorised log1p and arctan2: a scalar loop calling the C
    library's (20-25 ns an atan2, 13 a log1p here) spent most of its time in them, numpy's
    take 1-3 ns a number.
    start, end (E, M, 2); target_xy (T, 2); bandwidth, k (E, T) (each episode's world); height (E,);
    needed (E, T) bool; active (E, M) bool; out (E, T), overwritten.
    """
    episodes, agents, targets = start.shape[0], start.shape[1], target_xy.shape[0]
    rows = max(1, chunk_pairs // max(1, agents * targets))
    capacity = min(rows, episodes) * agents * targets
    kind = np.empty(capacity, dtype=np.int8)
    start_arg = np.empty(capacity)
    short_args = np.empty(GL6_NODES.shape[0] * capacity)
    closed = np.empty((10, capacity))
    for first in range(0, episodes, rows):
        last = min(episodes, first + rows)
        pairs = (last - first) * agents * targets
        args = (start, end, target_xy, k, height, needed, active, first, last, kind, start_arg, short_args, closed)
        shorts, closeds = _classify(*args)
        np.log1p(start_arg[:pairs], out=start_arg[:pairs])
        if shorts:
            points = GL6_NODES.shape[0] * shorts
            np.log1p(short_args[:points], out=short_args[:points])
        if closeds:
            np.log1p(closed[_END_ARG, :closeds], out=closed[_END_ARG, :closeds])
            np.arctan2(closed[_A2_Y, :closeds], closed[_A2_X, :closeds], out=closed[_A2_Y, :closeds])
            np.arctan2(closed[_GAP_Y, :closeds], closed[_GAP_X, :closeds], out=closed[_GAP_Y, :closeds])
        _combine(first, last, agents, bandwidth, kind, start_arg, short_args, closed, out)


@njit(**_JIT)
def _harvest_until(t: float, geometry: np.ndarray, bandwidth: float, k: float, active: np.ndarray) -> float:
    """Data harvested from one target over the first t of the step, summed over the active
    agents (geometry (M, 3): each agent's x0, L and r1^2 against the target)."""
    total = 0.0
    for j in range(geometry.shape[0]):
        if not active[j]:
            continue
        x0, length, r1_sq = geometry[j, 0], geometry[j, 1], geometry[j, 2]
        total += t * bandwidth / LN2 * _mean_log_gain(x0, length * t, r1_sq, k)
    return total


@njit(**_JIT)
def completion_instant(
    start: np.ndarray,
    end: np.ndarray,
    target_xy: np.ndarray,
    bandwidth: np.ndarray,
    k: np.ndarray,
    height: np.ndarray,
    active: np.ndarray,
    remaining: np.ndarray,
    guess: np.ndarray,
    iterations: int,
    out: np.ndarray,
) -> None:
    """`channel.completion_instant` row by row: the same safeguarded Newton, the same stops.

    start, end (B, M, 2); target_xy (B, 2); bandwidth, k, height, remaining, guess (B,); active (B, M)
    bool (a stopped agent harvests nothing: its rate and harvest count 0); out (B,).
    """
    agents = start.shape[1]
    geometry = np.empty((agents, 3))
    move = np.empty((agents, 2))
    for b in range(start.shape[0]):
        tx, ty, bw, kk = target_xy[b, 0], target_xy[b, 1], bandwidth[b], k[b]
        h_sq = height[b] * height[b]
        for j in range(agents):
            sx, sy = start[b, j, 0], start[b, j, 1]
            move[j, 0], move[j, 1] = end[b, j, 0] - sx, end[b, j, 1] - sy
            length, ux, uy = _direction(move[j, 0], move[j, 1])
            x0, r1_sq = _along_track(sx - tx, sy - ty, ux, uy, h_sq)
            geometry[j, 0], geometry[j, 1], geometry[j, 2] = x0, length, r1_sq
        lo, hi, t = 0.0, 1.0, guess[b]
        for _ in range(iterations):
            f = _harvest_until(t, geometry, bw, kk, active[b]) - remaining[b]
            if f < 0.0:
                lo = t
            else:
                hi = t
            slope = 0.0
            for j in range(agents):
                if not active[b, j]:
                    continue
                px = start[b, j, 0] + t * move[j, 0] - tx
                py = start[b, j, 1] + t * move[j, 1] - ty
                slope += bw / LN2 * math.log1p(kk / (px * px + py * py + h_sq))
            newton = t - f / slope
            t_next = newton if lo <= newton <= hi else 0.5 * (lo + hi)
            done = abs(t_next - t) <= 1e-14 or hi - lo <= 1e-14
            t = t_next
            if done:
                break
        out[b] = min(max(t, 0.0), 1.0)
