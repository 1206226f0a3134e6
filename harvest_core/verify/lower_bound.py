"""The proved lower bound on the ECT (`harvest bound`, SPEC v3 §4): a number H such that no
plan and no policy has an episode with ECT < H, with a certificate that `verify_certificate`
re-checks.

Why one infeasibility proves ECT >= H (H <= max_steps). Let an episode have ECT < H. It is then
done after some N steps (an episode not done by max_steps has ECT >= max_steps >= H), so
N + travel_time < H and N <= M = ceil(H) - 1. Extend it to exactly M steps by flying every
agent straight home at full speed (and then staying): the data stays complete, and after every
step n <= M each agent is within (H - n) rho_max of its destination (before N because it still
reaches the point of step N and flies home in time; after N because it flies home at full
speed). Under the `arrival` rule the episode is no shorter than the `data` rule's on the same
moves, and its travel time falls by at most one per extra step, so the same holds. Hence
ECT < H implies a schedule S(H) of M moves of length <= rho_max per agent (inside `bounds`
where set; positions are clamped there, so the moves stay that short) that

    (1) harvests sum_j sum_n I_ij(move n of agent j) >= D_i (minus the completion tolerance and
        the simulator's 1e-9) for every target i, and
    (2) keeps every agent j within n rho_max of its start and (H - n) rho_max of its
        destination after every step n.

S(H) grows with H, so its infeasibility at H is infeasibility below H too: one proof suffices.

How infeasibility is proved (Lagrangian duality, decoupled over agents). For any multipliers
lambda >= 0 with sum_i lambda_i D_i = 1, a schedule meeting (1) has
sum_j V_j(lambda) >= 1, where V_j(lambda) = max over agent j's moves meeting (2) of its
lambda-weighted harvest. The rates of the agents add and (2) is per agent, so each V_j is a
one-agent problem. It is bounded above by a dynamic programme over cell paths: the plane is cut
in squares of side delta, a path is one cell per step, consecutive cells at least as close as
rho_max, every cell meeting (2), and each move is credited with a sound upper bound of the
harvest of every move between the two cells (`bound_kernels.move_bound`). Every real schedule
maps to a cell path credited at least its harvest, so the programme's value bounds V_j. A
certificate is lambda with sum_j (programme value of agent j) < 1.

The multipliers are found by column generation: a linear programme over the cell paths found
so far (max t such that convex combinations per agent harvest t D_i of every target) gives
lambda by duality; each agent's programme under lambda gives a new path; this stops when the
bound proves or when the programme is exact for the relaxation (which then cannot prove H; the
relaxation is the convex hull over each agent's paths, so it is looser where one agent would
have to be in two places at once in different paths).

Around it, a search: integers H first (the ECT of an episode is N + travel), then bisection in
the first interval that fails, on a sequence of grids that get finer while the time lasts.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from harvest_core.planning.bounds import lower_bound
from harvest_core.sim.scenario import Scenario
from harvest_core.verify.relaxation import Relaxation, allowed_cells, make_grid, required_data

PROOF_MARGIN = 1e-9  # a proof needs sum_j V_j <= 1 - PROOF_MARGIN (rounding of the programme's sums)
DEFAULT_TABLE_MB = 240.0  # float32 move bounds (60 M of them): finer grids are skipped
# Cell sides, in units of rho_max, tried in turn while the table fits: on the presets 0.075 is
# the finest within the default memory (0.06 needs about 520 MB and proves more on paper-5).
RESOLUTIONS = (0.25, 0.14, 0.1, 0.075, 0.06, 0.05)
BISECTIONS = 7  # halvings of the first unproved unit interval (1/128 of a step)
METHOD = (
    "Lagrangian relaxation of the data constraints (multipliers by column generation), each "
    "agent's weighted harvest bounded by a dynamic programme over cell paths with sound per-move "
    "bounds; search over the horizon H (integers, then bisection)"
)


@dataclass
class Attempt:
    """The outcome of trying to prove S(H) infeasible."""

    proved: bool
    certificate: dict[str, Any] | None = None
    relaxed_fraction: float = math.nan  # best Lagrangian bound on the fraction of the data S(H) can reach
    iterations: int = 0


def _lp_multipliers(columns: list[list[np.ndarray]], req: np.ndarray, active: np.ndarray) -> tuple[float, np.ndarray]:
    """max t s.t. sum_j sum_c mu_jc h_jc >= t req on active targets, sum_c mu_jc = 1, mu >= 0;
    its value and the duals of the data rows, scaled to lam . req = 1."""
    from scipy.optimize import linprog

    act = np.nonzero(active)[0]
    sizes = [len(c) for c in columns]
    nv = sum(sizes) + 1
    a_ub = np.zeros((len(act), nv))
    a_ub[:, :-1] = -np.concatenate([np.array(c) for c in columns])[:, act].T
    a_ub[:, -1] = req[act]
    a_eq = np.zeros((len(columns), nv))
    start = 0
    for j, size in enumerate(sizes):
        a_eq[j, start : start + size] = 1.0
        start += size
    objective = np.zeros(nv)
    objective[-1] = -1.0
    res = linprog(
        objective,
        A_ub=a_ub,
        b_ub=np.zeros(len(act)),
        A_eq=a_eq,
        b_eq=np.ones(len(columns)),
        bounds=[(0, None)] * (nv - 1) + [(None, None)],
        method="highs",
    )
    lam = np.zeros(len(req))
    lam[act] = np.maximum(-res.ineqlin.marginals, 0.0)
    scale = float(lam @ req)
    if not scale > 0:  # degenerate duals: weigh the targets by their data
        lam[act] = 1.0 / (len(act) * req[act])
        scale = 1.0
    return -float(res.fun), lam / scale


def prove_horizon(relaxation: Relaxation, horizon: float, *, deadline: float, max_iterations: int = 60) -> Attempt:
    """Try to prove that no schedule reaches ECT < horizon (module docstring)."""
    sc, grid = relaxation.scenario, relaxation.grid
    steps = math.ceil(horizon) - 1
    if steps < 1:
        return Attempt(True, {"kind": "one-step", "horizon": horizon})
    masks = [allowed_cells(sc, grid, j, horizon) for j in range(sc.n_agents)]
    req = required_data(sc)
    active = req > 0
    base = {"horizon": horizon, "steps": steps, "grid": grid.as_dict()}
    if not active.any():
        for j, (value, _) in enumerate(relaxation.all_bounds(np.zeros(len(req)), masks)):
            if value == -np.inf:
                return Attempt(True, {"kind": "unreachable", "agent": j, **base})
        return Attempt(False, relaxed_fraction=math.inf)
    columns: list[list[np.ndarray]] = [[] for _ in range(sc.n_agents)]
    for i in np.nonzero(active)[0]:
        lam = np.zeros(len(req))
        lam[i] = 1.0 / req[i]
        for j, (value, harvest) in enumerate(relaxation.all_bounds(lam, masks)):
            if value == -np.inf:
                return Attempt(True, {"kind": "unreachable", "agent": j, **base})
            columns[j].append(harvest)
    best = math.inf
    for it in range(1, max_iterations + 1):
        lp_value, lam = _lp_multipliers(columns, req, active)
        bounds = relaxation.all_bounds(lam, masks)
        total = sum(value for value, _ in bounds)
        best = min(best, total)
        if total <= 1.0 - PROOF_MARGIN:
            certificate = {
                "kind": "lagrangian",
                **base,
                "required_data": req.tolist(),
                "multipliers": lam.tolist(),
                "agent_bounds": [value for value, _ in bounds],
                "weighted_requirement": float(lam @ req),
            }
            return Attempt(True, certificate, total, it)
        if total - lp_value <= 1e-7 or time.process_time() > deadline:
            return Attempt(False, relaxed_fraction=best, iterations=it)
        for j, (_, harvest) in enumerate(bounds):
            columns[j].append(harvest)
    return Attempt(False, relaxed_fraction=best, iterations=max_iterations)


@dataclass
class ProvedBound:
    lower_bound: float
    simple_lower_bound: float
    method: str
    certificate: dict[str, Any] | None
    attempts: list[dict[str, Any]] = field(default_factory=list)
    stopped_by_time_limit: bool = False
    cpu_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "lower_bound": self.lower_bound,
            "simple_lower_bound": self.simple_lower_bound,
            "method": self.method,
            "certificate": self.certificate,
            "attempts": self.attempts,
            "stopped_by_time_limit": self.stopped_by_time_limit,
            "cpu_s": round(self.cpu_s, 3),
        }


def proved_lower_bound(
    scenario: Scenario,
    *,
    time_limit: float = 600.0,
    upper: float | None = None,
    resolutions: tuple[float, ...] = RESOLUTIONS,
    max_table_mb: float = DEFAULT_TABLE_MB,
    progress: Any = None,
) -> ProvedBound:
    """The largest H this method proves within `time_limit` CPU seconds, and its certificate.

    `upper` (e.g. the best plan's ECT) stops the search there: no bound can exceed an achieved
    ECT. Grids whose move table would exceed `max_table_mb` are not built (the bound gets
    tighter with finer grids; memory grows about as 1 / cell^4). The result is never below the
    simple bound of SPEC §4 (`planning.bounds`)."""
    say = progress or (lambda message: None)
    started = time.process_time()
    deadline = started + time_limit
    simple = lower_bound(scenario)
    ceiling = float(scenario.max_steps) if upper is None else min(float(scenario.max_steps), upper)
    proved, certificate = 1.0, {"kind": "one-step", "horizon": 1.0}  # every episode runs a step
    attempts: list[dict[str, Any]] = []

    def attempt(relaxation: Relaxation, horizon: float) -> bool:
        nonlocal proved, certificate
        outcome = prove_horizon(relaxation, horizon, deadline=deadline)
        attempts.append(
            {
                "cell": relaxation.grid.delta,
                "horizon": horizon,
                "proved": outcome.proved,
                "relaxed_fraction": outcome.relaxed_fraction,
                "iterations": outcome.iterations,
            }
        )
        say(
            f"bound: cell {relaxation.grid.delta:g}, H {horizon:.6g}: "
            f"{'proved' if outcome.proved else 'not proved'} (fraction {outcome.relaxed_fraction:.4f})"
        )
        if outcome.proved and horizon > proved:
            proved, certificate = horizon, outcome.certificate
        return outcome.proved

    # Integers first, on grids that get finer: each grid is built for horizons up to two above
    # the last proved integer, and climbs while it proves.
    failed: float | None = None  # the least integer horizon the finest grid so far failed
    finest: Relaxation | None = None
    for resolution in resolutions:
        top = min(ceiling, math.floor(max(proved, simple)) + 2.0)
        grid = make_grid(scenario, resolution * scenario.rho_max, top)
        too_big = 4 * Relaxation.entries(scenario, grid) > max_table_mb * 1e6
        if too_big or time.process_time() > deadline:
            break
        finest = Relaxation(scenario, grid, top)
        candidate = min(ceiling, math.floor(max(proved, simple)) + 1.0)
        failed = None
        while candidate <= top and candidate > proved and time.process_time() <= deadline:
            if not attempt(finest, candidate):
                failed = candidate
                break
            candidate = min(ceiling, candidate + 1.0)
        if proved >= ceiling:
            break
    # Then bisection on the finest grid, between the best proved and the failed integer.
    if finest is not None and failed is not None:
        hi = failed
        for _ in range(BISECTIONS):
            if time.process_time() > deadline:
                break
            mid = 0.5 * (max(proved, simple) + hi)
            if not attempt(finest, mid):
                hi = mid
    cut = time.process_time() > deadline
    cpu = time.process_time() - started
    if simple >= proved:
        return ProvedBound(simple, simple, "simple bound of SPEC §4 (the relaxation proved no more)", None,
                           attempts, cut, cpu)  # fmt: skip
    return ProvedBound(proved, simple, METHOD, certificate, attempts, cut, cpu)
