"""The cell-path relaxation behind `harvest bound` (the argument is in lower_bound.py's
docstring): the plane cut in squares, the cells constraint (2) lets each agent hold after each
step, the sound per-move harvest bounds between cells (`bound_kernels`), and one agent's dynamic
programme over cell paths under given multipliers. `lower_bound` searches with it;
`bound_certificate` rebuilds it to re-check a certificate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from harvest_core.sim.scenario import Scenario
from harvest_core.verify import bound_kernels

SLACK = 1e-12  # relative widening of every distance test: rounding never excludes a reachable cell
COMPLETE_TOL = 1e-9  # SPEC §3: complete when D - d <= 1e-9 max(1, D)
SIMULATOR_TOL = 1e-8  # the simulator's integral is accurate to 1e-9 relative; ten times that


@dataclass(frozen=True)
class Grid:
    """Squares of side `delta`, cell (ix, iy) = [x0 + ix delta, x0 + (ix+1) delta] x [...]."""

    x0: float
    y0: float
    delta: float
    nx: int
    ny: int

    def centres(self) -> np.ndarray:
        ix, iy = np.meshgrid(np.arange(self.nx), np.arange(self.ny), indexing="ij")
        return np.stack([self.x0 + (ix.ravel() + 0.5) * self.delta, self.y0 + (iy.ravel() + 0.5) * self.delta], 1)

    def distance_to(self, point: tuple[float, float]) -> np.ndarray:
        """(nx * ny,) distance from `point` to each closed cell (0 inside)."""
        c = self.centres()
        half = self.delta / 2
        dx = np.maximum(np.abs(c[:, 0] - point[0]) - half, 0.0)
        dy = np.maximum(np.abs(c[:, 1] - point[1]) - half, 0.0)
        return np.hypot(dx, dy)

    def as_dict(self) -> dict[str, Any]:
        return {"origin": [self.x0, self.y0], "cell": self.delta, "shape": [self.nx, self.ny]}


def reachable_box(scenario: Scenario, horizon: float) -> tuple[float, float, float, float]:
    """A box holding every position that (2) allows for some agent at `horizon` (the bounds
    where set: positions never leave them)."""
    if scenario.bounds is not None:
        (xl, xh), (yl, yh) = scenario.bounds
        return xl, yl, xh, yh
    reach = horizon * scenario.rho_max * (1 + SLACK)
    lows = [np.maximum(np.subtract(a.start, reach), np.subtract(a.final, reach)) for a in scenario.agents]
    highs = [np.minimum(np.add(a.start, reach), np.add(a.final, reach)) for a in scenario.agents]
    (xl, yl), (xh, yh) = np.min(lows, 0), np.max(highs, 0)
    return float(xl), float(yl), float(xh), float(yh)


def make_grid(scenario: Scenario, delta: float, horizon: float) -> Grid:
    xl, yl, xh, yh = reachable_box(scenario, horizon)
    return Grid(xl, yl, delta, max(1, math.ceil((xh - xl) / delta)), max(1, math.ceil((yh - yl) / delta)))


def covers(grid: Grid, scenario: Scenario, horizon: float) -> bool:
    xl, yl, xh, yh = reachable_box(scenario, horizon)
    return (
        grid.x0 <= xl
        and grid.y0 <= yl
        and grid.x0 + grid.nx * grid.delta >= xh
        and grid.y0 + grid.ny * grid.delta >= yh
    )


def cell_offsets(delta: float, rho: float) -> np.ndarray:
    """(O, 2) integer offsets between cells whose closest points are within rho."""
    r = math.ceil(rho / delta) + 1
    out = [
        (dx, dy)
        for dx in range(-r, r + 1)
        for dy in range(-r, r + 1)
        if delta * math.hypot(max(abs(dx) - 1, 0), max(abs(dy) - 1, 0)) <= rho * (1 + SLACK)
    ]
    return np.array(out, dtype=np.int64)


def required_data(scenario: Scenario) -> np.ndarray:
    """(T,) what the sum of a target's exact move integrals must reach for it to complete:
    D_i less the completion tolerance, less the simulator's own error on the integrals."""
    d = np.array([t.data for t in scenario.targets], dtype=np.float64)
    return (d - COMPLETE_TOL * np.maximum(1.0, d)) / (1.0 + SIMULATOR_TOL)


def allowed_cells(scenario: Scenario, grid: Grid, agent: int, horizon: float) -> np.ndarray:
    """(M, nx * ny) bool: the cells where constraint (2) lets `agent` be after steps 1..M."""
    a, rho = scenario.agents[agent], scenario.rho_max
    steps = math.ceil(horizon) - 1
    n = np.arange(1, steps + 1)[:, None]
    from_start, to_final = grid.distance_to(a.start)[None], grid.distance_to(a.final)[None]
    return (from_start <= n * rho * (1 + SLACK) + SLACK) & (to_final <= (horizon - n) * rho * (1 + SLACK) + SLACK)


class Relaxation:
    """The cell-path relaxation of S(H) for every H <= horizon_max on one grid: the move
    bounds (C, O, T) from every cell that some agent may hold, and each agent's first moves."""

    def __init__(self, scenario: Scenario, grid: Grid, horizon_max: float):
        self.scenario, self.grid = scenario, grid
        self.offsets = cell_offsets(grid.delta, scenario.rho_max)
        self.targets = np.array(
            [[*t.position, t.bandwidth / bound_kernels.LN2, t.k] for t in scenario.targets], dtype=np.float64
        )
        n = grid.nx * grid.ny
        held = np.zeros(n, dtype=bool)
        for j in range(scenario.n_agents):
            held |= allowed_cells(scenario, grid, j, horizon_max).any(0)
        self.cells = np.nonzero(held)[0].astype(np.int64)
        self.row_of = np.full(n, -1, dtype=np.int64)
        self.row_of[self.cells] = np.arange(len(self.cells))
        centres = grid.centres()
        eps = grid.delta / math.sqrt(2.0)  # every point of a cell is within eps of its centre
        h_sq = scenario.height**2
        self.table = bound_kernels.move_table(
            centres, grid.nx, grid.ny, self.offsets, self.cells, self.targets, h_sq, eps
        )
        # First moves from the start itself: the point at time t is within t eps <= eps of the
        # centre path. reach[j]: the cells agent j's first move can end in.
        self.first, self.reach = [], []
        for a in scenario.agents:
            first = np.zeros((n, len(self.targets)))
            reach = grid.distance_to(a.start) <= scenario.rho_max * (1 + SLACK)
            for b in np.nonzero(reach)[0]:
                first[b] = [
                    t[2] * bound_kernels.move_bound(*a.start, *centres[b], eps, t[0], t[1], h_sq, t[3])
                    for t in self.targets
                ]
            self.first.append(first)
            self.reach.append(reach)

    @staticmethod
    def entries(scenario: Scenario, grid: Grid) -> int:
        """An upper bound of the table's size, to refuse grids too fine for memory."""
        return grid.nx * grid.ny * len(cell_offsets(grid.delta, scenario.rho_max)) * scenario.n_targets

    def agent_bound(self, agent: int, lam: np.ndarray, masks: np.ndarray) -> tuple[float, np.ndarray]:
        """(the programme's value, per-target bounds along its best path) for multipliers lam."""
        weights = bound_kernels.weigh(self.table, lam)
        return self._best(agent, lam, masks, weights)

    def _best(self, agent: int, lam: np.ndarray, masks: np.ndarray, weights: np.ndarray) -> tuple[float, np.ndarray]:
        first = np.where(self.reach[agent], self.first[agent] @ lam, -np.inf)
        value, path = bound_kernels.best_path(
            first, weights, self.row_of, masks, self.offsets, self.grid.nx, self.grid.ny
        )
        if value == -np.inf:
            return value, np.zeros(len(lam))
        harvest = self.first[agent][path[0]].copy()
        ny = self.grid.ny
        for a, b in zip(path[:-1], path[1:], strict=True):
            o = np.nonzero((self.offsets[:, 0] == b // ny - a // ny) & (self.offsets[:, 1] == b % ny - a % ny))[0][0]
            harvest += self.table[self.row_of[a], o]
        return float(value), harvest

    def all_bounds(self, lam: np.ndarray, masks: list[np.ndarray]) -> list[tuple[float, np.ndarray]]:
        weights = bound_kernels.weigh(self.table, lam)
        return [self._best(j, lam, masks[j], weights) for j in range(self.scenario.n_agents)]
