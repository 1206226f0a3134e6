"""The channel's two hot loops (`channel.harvest_by_target`, `channel.completion_instant`)
compiled by numba, one agent-target pair at a time.

Why a second implementation of `channel.mean_log_gain`: evaluated op by op, even in chunks of
episodes that stay in cache, the closed form costs one pass over memory per operation (about
forty of them, and the 6-point quadrature's six log1p on every short move); the loop below
computes each pair in registers, takes only the branch the pair needs (hover, quadrature or
closed form), and sums over agents as it goes. Measured by `benchmarks/kernel_scaling.py`.
The formulas, the thresholds and the order of the cases are `channel.mean_log_gain`'s; the
maths is explained there. Both are tested against adaptive quadrature to 1e-9 and against each
other (tests/core/test_core_channel_kernels.py). They agree to rounding of the closed form
(whose own relative error is about 1e-16 * distance / L), not bit for bit: numba calls the C
library's log1p and atan2, torch its vectorised ones.

The torch functions stay the definition wherever a gradient flows (the critic attack
differentiates through the step) and off the CPU; `channel` picks.

Compiled on first use and cached on disk (numba's `cache=True`, beside this file or in the
user's cache directory), so a process pays the compilation once per machine and then only the
load of the cached code (~0.1 s). Arguments are C-contiguous float64 arrays.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# One definition of each: the constants and the quadrature rule are channel's (numba freezes
# module globals into the compiled code).
from harvest_core.channel import GAUSS_LEGENDRE_6, LN2, SHORT_MOVE_RATIO

GL6_NODES, GL6_WEIGHTS = GAUSS_LEGENDRE_6

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


@njit(**_JIT)
def _mean_log_gain(x0: float, length: float, r1_sq: float, k: float) -> float:
    """(1/L) * integral_{x0}^{x0+L} ln(1 + k/(x^2 + r1^2)) dx: `channel.mean_log_gain` for one pair."""
    start_sq = x0 * x0 + r1_sq
    gain_at_start = math.log1p(k / start_sq)
    if length <= SHORT_MOVE_RATIO * math.sqrt(start_sq):
        if length > 0.0:
            total = 0.0
            for q in range(GL6_NODES.shape[0]):
                x = x0 + length * GL6_NODES[q]
                total += GL6_WEIGHTS[q] * math.log1p(k / (x * x + r1_sq))
            return total
        return gain_at_start
    r1 = math.sqrt(r1_sq)
    r2_sq = r1_sq + k
    r2 = math.sqrt(r2_sq)
    x1 = x0 + length
    cross = x0 * x1
    r_sum = r1 + r2
    r2_cross = r2_sq + cross
    angle2 = math.atan2(length * r2, r2_cross)
    angle_gap = math.atan2(
        length * k * (cross - r1 * r2) / r_sum, r2_cross * (r1_sq + cross) + length * length * r1 * r2
    )
    return (
        x1 * math.log1p(k / (x1 * x1 + r1_sq)) - x0 * gain_at_start + 2.0 * (k / r_sum) * angle2 + 2.0 * r1 * angle_gap
    ) / length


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


@njit(**_JIT)
def harvest_by_target(
    start: np.ndarray,
    end: np.ndarray,
    target_xy: np.ndarray,
    bandwidth: np.ndarray,
    k: np.ndarray,
    height: float,
    needed: np.ndarray,
    out: np.ndarray,
) -> None:
    """out[e, i] = data all agents harvest from target i over the step start -> end where
    needed[e, i], else 0 (not computed).

    start, end (E, M, 2); target_xy (T, 2); bandwidth, k (T,); needed (E, T) bool; out (E, T), overwritten.
    """
    episodes, agents, targets = start.shape[0], start.shape[1], target_xy.shape[0]
    h_sq = height * height
    for e in range(episodes):
        for i in range(targets):
            out[e, i] = 0.0
        for j in range(agents):
            sx, sy = start[e, j, 0], start[e, j, 1]
            length, ux, uy = _direction(end[e, j, 0] - sx, end[e, j, 1] - sy)
            for i in range(targets):
                if not needed[e, i]:
                    continue
                x0, r1_sq = _along_track(sx - target_xy[i, 0], sy - target_xy[i, 1], ux, uy, h_sq)
                out[e, i] += bandwidth[i] / LN2 * _mean_log_gain(x0, length, r1_sq, k[i])


@njit(**_JIT)
def _harvest_until(t: float, geometry: np.ndarray, bandwidth: float, k: float) -> float:
    """Data harvested from one target over the first t of the step, summed over the agents
    (geometry (M, 3): each agent's x0, L and r1^2 against the target)."""
    total = 0.0
    for j in range(geometry.shape[0]):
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
    height: float,
    remaining: np.ndarray,
    guess: np.ndarray,
    iterations: int,
    out: np.ndarray,
) -> None:
    """`channel.completion_instant` row by row: the same safeguarded Newton, the same stops.

    start, end (B, M, 2); target_xy (B, 2); bandwidth, k, remaining, guess (B,); out (B,).
    """
    agents = start.shape[1]
    h_sq = height * height
    geometry = np.empty((agents, 3))
    move = np.empty((agents, 2))
    for b in range(start.shape[0]):
        tx, ty, bw, kk = target_xy[b, 0], target_xy[b, 1], bandwidth[b], k[b]
        for j in range(agents):
            sx, sy = start[b, j, 0], start[b, j, 1]
            move[j, 0], move[j, 1] = end[b, j, 0] - sx, end[b, j, 1] - sy
            length, ux, uy = _direction(move[j, 0], move[j, 1])
            x0, r1_sq = _along_track(sx - tx, sy - ty, ux, uy, h_sq)
            geometry[j, 0], geometry[j, 1], geometry[j, 2] = x0, length, r1_sq
        lo, hi, t = 0.0, 1.0, guess[b]
        for _ in range(iterations):
            f = _harvest_until(t, geometry, bw, kk) - remaining[b]
            if f < 0.0:
                lo = t
            else:
                hi = t
            slope = 0.0
            for j in range(agents):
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
