"""Compiled loops of the proved lower bound (`lower_bound`): a sound upper bound on what a move
between two grid cells can harvest, and the dynamic programme over cell paths.

Upper bound of one move's harvest. Let a move start anywhere in cell A and end anywhere in
cell B (squares of side delta, centres a and b). At time t its point is

    (1 - t) p + t q = c(t) + (1 - t) e_p + t e_q,   c(t) = a + t (b - a),  |e_p|, |e_q| <= eps,

with eps = delta / sqrt(2) (half the diagonal), so it lies within eps of c(t) and its rate is
at most g(r) = psi at distance max(0, r - eps), r = |c(t) - s|. For any theta in (0, 1],
2 r eps <= theta r^2 + eps^2 / theta (Young) gives

    max(0, r - eps)^2 >= (1 - theta) r^2 - (1 / theta - 1) eps^2            (also for r < eps),

so g(r) <= B log2(1 + K' / (r^2 + h'^2)), K' = K / (1 - theta), h'^2 = (h^2 - (1/theta - 1)
eps^2) / (1 - theta), whenever h'^2 > 0: a rate of the same family as the channel's, whose
mean along the straight centre path c(t) is the closed form of `channel_kernels.mean_log_gain`
(exact to about 1e-15). Each theta gives a valid bound; theta = eps / r is exact to first order
at distance r, so a few thetas around the centre path's closest approach are tried and the least
is kept, together with theta = 1 (the rate right above the target) and the largest g on the
path. The result is widened by ROUND_UP for the closed form's rounding.

The dynamic programme: a path is one cell per step; value = sum of its moves' bounds, each
weighted over targets by the Lagrange multipliers; allowed cells per step are masks.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from harvest_core.sim.channel_kernels import mean_log_gain

LN2 = math.log(2.0)
ROUND_UP = 1.0 + 1e-12  # the closed form is exact to ~1e-15 relative; the bound is widened far above that
FLOAT32_UP = 1.0 + 1e-6
THETA_SCALES = (1.0, 1.6, 2.6, 4.2)  # theta = eps / (r_near * scale)

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


@njit(**_JIT)
def move_bound(
    ax: float, ay: float, bx: float, by: float, eps: float, sx: float, sy: float, h_sq: float, k: float
) -> float:
    """Upper bound of the mean of ln(1 + k / (|p(t) - s|^2 + h^2)) over t in [0, 1] for every
    straight move p(t) whose point at each t lies within eps of a + t (b - a). Natural log:
    multiply by B / ln 2 for the harvest of a target of bandwidth B."""
    vx, vy = bx - ax, by - ay
    length = math.sqrt(vx * vx + vy * vy)
    dx, dy = ax - sx, ay - sy
    if length > 0.0:
        ux, uy = vx / length, vy / length
    else:
        ux, uy = 1.0, 0.0
    x0 = dx * ux + dy * uy  # along-track coordinate of a, from the foot of the perpendicular from s
    perp = dx * uy - dy * ux
    perp_sq = perp * perp
    # Closest approach of the centre path to s.
    xc = min(max(0.0, -x0), length) + x0
    r_near = math.sqrt(xc * xc + perp_sq)
    near = max(0.0, r_near - eps)
    best = math.log1p(k / (near * near + h_sq))  # the largest g on the path: always valid
    if eps == 0.0:
        return ROUND_UP * min(best, mean_log_gain(x0, length, perp_sq + h_sq, k))
    eps_sq = eps * eps
    for scale in THETA_SCALES:
        theta = eps / (max(r_near, eps) * scale)
        if theta >= 1.0:
            continue
        h2 = (h_sq - (1.0 / theta - 1.0) * eps_sq) / (1.0 - theta)
        if h2 <= 0.0:
            continue
        value = mean_log_gain(x0, length, perp_sq + h2, k / (1.0 - theta))
        best = min(best, value)
    return ROUND_UP * best


@njit(**_JIT)
def move_table(
    centres: np.ndarray,
    nx: int,
    ny: int,
    offsets: np.ndarray,
    cells: np.ndarray,
    targets: np.ndarray,
    h_sq: float,
    eps: float,
) -> np.ndarray:
    """Harvest bounds of every move from a listed cell to each offset cell, per target.

    centres (nx * ny, 2) cell centres; offsets (O, 2) integer cell offsets; cells (C,) flat
    indices of the start cells; targets (T, 4) rows (x, y, B / ln 2, K)  ->  (C, O, T); moves
    leaving the grid get -inf. Stored as float32, rounded up (FLOAT32_UP exceeds float32's
    relative rounding of 6e-8), to halve the memory of the largest array of the bound."""
    n_cells, n_off, n_t = cells.shape[0], offsets.shape[0], targets.shape[0]
    out = np.empty((n_cells, n_off, n_t), dtype=np.float32)
    for c in range(n_cells):
        a = cells[c]
        ix, iy = a // ny, a % ny
        for o in range(n_off):
            jx, jy = ix + offsets[o, 0], iy + offsets[o, 1]
            if jx < 0 or jx >= nx or jy < 0 or jy >= ny:
                for i in range(n_t):
                    out[c, o, i] = -np.inf
                continue
            b = jx * ny + jy
            for i in range(n_t):
                g = move_bound(
                    centres[a, 0], centres[a, 1], centres[b, 0], centres[b, 1], eps,
                    targets[i, 0], targets[i, 1], h_sq, targets[i, 3],
                )  # fmt: skip
                out[c, o, i] = np.float32(FLOAT32_UP * targets[i, 2] * g)
    return out


@njit(**_JIT)
def weigh(table: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """table (C, O, T) float32 bounds, lam (T,) >= 0  ->  (C, O) float64 sum_i lam_i table[..., i]
    (-inf for moves off the grid)."""
    n_cells, n_off, n_t = table.shape
    out = np.empty((n_cells, n_off))
    for c in range(n_cells):
        for o in range(n_off):
            if table[c, o, 0] == -np.inf:
                out[c, o] = -np.inf
                continue
            total = 0.0
            for i in range(n_t):
                if lam[i] != 0.0:
                    total += lam[i] * np.float64(table[c, o, i])
            out[c, o] = total
    return out


@njit(**_JIT)
def best_path(
    first: np.ndarray,
    weights: np.ndarray,
    row_of: np.ndarray,
    masks: np.ndarray,
    offsets: np.ndarray,
    nx: int,
    ny: int,
) -> tuple[float, np.ndarray]:
    """The largest weighted bound over cell paths, and one path attaining it.

    first (nx * ny,): weighted bound of the first move, from the start to each cell (-inf where
    it cannot go); weights (C, O): weighted bound of each tabled move; row_of (nx * ny,): the
    table row of each cell (-1: untabled); masks (S, nx * ny) bool: where the agent may be after
    each step 1..S  ->  (value, path (S,) flat cell indices); value -inf when no path exists."""
    steps, n = masks.shape[0], nx * ny
    value = np.full(n, -np.inf)
    back = np.full((steps, n), -1, dtype=np.int64)
    for b in range(n):
        if masks[0, b]:
            value[b] = first[b]
    for s in range(1, steps):
        new = np.full(n, -np.inf)
        for a in range(n):
            va = value[a]
            if va == -np.inf:
                continue
            r = row_of[a]
            if r < 0:  # a reachable cell must have its moves tabled: never guess a bound
                raise ValueError("a cell some path reaches has no row in the move table")
            ix, iy = a // ny, a % ny
            for o in range(offsets.shape[0]):
                jx, jy = ix + offsets[o, 0], iy + offsets[o, 1]
                if jx < 0 or jx >= nx or jy < 0 or jy >= ny:
                    continue
                b = jx * ny + jy
                if not masks[s, b]:
                    continue
                cand = va + weights[r, o]
                if cand > new[b]:
                    new[b] = cand
                    back[s, b] = a
        value = new
    best, end = -np.inf, -1
    for b in range(n):
        if value[b] > best:
            best, end = value[b], b
    path = np.full(steps, -1, dtype=np.int64)
    if end >= 0:
        path[steps - 1] = end
        for s in range(steps - 1, 0, -1):
            path[s - 1] = back[s, path[s]]
    return best, path
