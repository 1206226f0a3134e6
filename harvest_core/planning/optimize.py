"""`harvest plan`: an open-loop trajectory planner (SPEC v2 §8) by gradient descent through the
exact, differentiable rollout.

Under the `data` rule an episode ends at the step N in which the last data is harvested, and

    ECT = N + travel_time = N + max_j |p_j(N) - final_j| / rho_max.

For a fixed horizon H the planner therefore asks: which H moves per agent harvest every D_i
and end as close to home as possible? It minimises, over restarts in one batch,

    surrogate = N + max_j |p_j(N) - final_j| / rho_max + w * sum_i (D_i - d_i(N)) / r_i,

where the last term (r_i = the best joint rate of target i, so the term is a time) is zero
exactly when the plan is feasible and the weight w grows during the descent (a penalty
continuation: early on the restarts may trade data for shorter paths, in the end they may
not). The rollout is `harvest_core.sim.rollout.play` on a `BatchedEnv` whose max_steps is H: the
closed-form channel integral (`channel.py`) is differentiable, so autograd gives the exact
gradient of the surrogate with respect to every (rho, alpha). Its rows that finish early stop
there, as in any evaluation, so a plan that completes before H is scored as such.

The planning scenario asks for D_i (1 + 1e-7): a plan it calls complete is complete in the
true scenario even after the rounding differences of a replay, so the exact re-score by
`simulate` (the number the command prints) never loses the plan to a 1e-16 shortfall.

Around it: a search over the horizon (the optimum's N is not known in advance), random
restarts whose initial paths visit random targets on the way home, and the `arrival` rule
handled by appending the straight flight home that the rule makes the policy fly itself.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor

from harvest_core.planning import check_time_limit
from harvest_core.planning.bounds import lower_bound_terms, max_rate
from harvest_core.sim.env import DTYPE, BatchedEnv
from harvest_core.sim.rollout import play
from harvest_core.sim.scenario import Scenario
from harvest_core.sim.simulate import simulate

Actions = list[list[tuple[float, float]]]
ProgressFn = Callable[[str], None]

FEASIBILITY_MARGIN = 1e-7


class PlannerSettings(NamedTuple):
    """The search budget. The defaults meet the issue's targets on both presets."""

    restarts: int = 48  # rows of one batched rollout, each its own plan
    iterations: int = 250  # Adam steps per horizon
    lr: float = 0.08  # initial step (radians for alpha; logit units for rho)
    final_lr: float = 0.002  # cosine decay to this, so the last iterates settle on the boundary
    penalty: tuple[float, float] = (1.0, 30.0)  # w at the first and the last iteration (geometric)
    horizons: tuple[int, ...] | None = None  # None: searched around the lower bound
    polish_iterations: int | None = None  # a last descent from the best plan, smaller steps; None: 1.2 x iterations
    polish_copies: int = 8


class PlanResult(NamedTuple):
    """The best plan found, as re-scored by the exact simulator."""

    ect: float
    steps: int
    actions: Actions
    horizon: int  # the H whose descent produced it
    searched: dict[int, float]  # best exact ECT per horizon tried (inf: no feasible plan)
    stopped_by_time_limit: bool


def planning_scenario(scenario: Scenario, horizon: int) -> Scenario:
    """The scenario the descent rolls out: H steps, data rule, D_i (1 + margin)."""
    targets = [t.model_copy(update={"data": t.data * (1.0 + FEASIBILITY_MARGIN)}) for t in scenario.targets]
    return scenario.model_copy(update={"max_steps": horizon, "termination": "data", "targets": targets})


def initial_actions(
    scenario: Scenario, horizon: int, restarts: int, generator: torch.Generator
) -> tuple[Tensor, Tensor]:
    """Random starting plans: each agent flies a polyline start -> 0 to 2 random targets ->
    final, at the constant speed that ends it at step H (capped at rho_max), plus angle noise.

    Random angles alone leave the agents dithering near the start; paths through targets put
    the restarts in different basins (which agent serves which target, in which order).
    Returns (rho_logit, alpha), each (restarts, H, M).
    """
    m, n_t = scenario.n_agents, scenario.n_targets
    targets = torch.tensor([t.position for t in scenario.targets], dtype=DTYPE)
    rho = torch.empty(restarts, horizon, m, dtype=DTYPE)
    alpha = torch.empty(restarts, horizon, m, dtype=DTYPE)
    for r in range(restarts):
        for j, agent in enumerate(scenario.agents):
            visits = int(torch.randint(0, min(2, n_t) + 1, (1,), generator=generator))
            order = torch.randperm(n_t, generator=generator)[:visits]
            points = torch.cat(
                [torch.tensor([agent.start], dtype=DTYPE), targets[order], torch.tensor([agent.final], dtype=DTYPE)]
            )
            legs = points[1:] - points[:-1]
            lengths = torch.linalg.vector_norm(legs, dim=-1)
            total = float(lengths.sum())
            speed = min(scenario.rho_max, total / horizon) if total > 0 else 0.0
            # Arc length at the start of each step, mapped to the leg it falls on.
            s = torch.arange(horizon, dtype=DTYPE) * speed + 0.5 * speed
            cum = torch.cumsum(lengths, 0)
            leg = torch.searchsorted(cum, s.clamp(max=max(total - 1e-12, 0.0))).clamp(max=len(legs) - 1)
            alpha[r, :, j] = torch.atan2(legs[leg, 1], legs[leg, 0])
            rho[r, :, j] = max(speed, 0.05 * scenario.rho_max)
    alpha += 0.3 * torch.randn(alpha.shape, generator=generator, dtype=DTYPE)
    frac = (rho / scenario.rho_max).clamp(0.02, 0.98)
    return torch.log(frac / (1.0 - frac)), alpha


class Adam:
    """Adam (Kingma & Ba) on a list of tensors, written out: `torch.optim` imports the
    compiler stack (torch._dynamo) on first use, which costs more than a whole small plan."""

    def __init__(self, params: list[Tensor], lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.params, self.lr, self.betas, self.eps = params, lr, betas, eps
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]
        self.t = 0

    @torch.no_grad()
    def step(self) -> None:
        self.t += 1
        b1, b2 = self.betas
        for p, m, v in zip(self.params, self.m, self.v, strict=True):
            g = p.grad
            m.mul_(b1).add_(g, alpha=1.0 - b1)
            v.mul_(b2).addcmul_(g, g, value=1.0 - b2)
            m_hat = m / (1.0 - b1**self.t)
            v_hat = v / (1.0 - b2**self.t)
            p.sub_(self.lr * m_hat / (v_hat.sqrt() + self.eps))
            p.grad = None


class Rollout(NamedTuple):
    surrogate: Tensor  # (R,) the differentiable objective
    exact: Tensor  # (R,) N + travel_time where the row is complete, inf elsewhere
    steps: Tensor  # (R,) N


def rollout(env: BatchedEnv, rho: Tensor, alpha: Tensor, weight: float, best_rates: Tensor) -> Rollout:
    """Differentiable rollout of open-loop actions rho, alpha (R, H, M) through `play`."""

    def act(obs: Tensor, episodes: Tensor, n: int) -> tuple[Tensor, Tensor]:
        return rho[episodes, n], alpha[episodes, n]

    final = play(env, act)
    st = env.tensors
    travel = torch.linalg.vector_norm(final.positions - st.finals, dim=-1).amax(dim=-1) / env.rho_max
    missing = ((st.data - final.collected).clamp_min(0.0) / best_rates).sum(dim=-1)
    n = final.steps.to(DTYPE)
    surrogate = n + travel + weight * missing
    exact = torch.where(final.done, n + travel, torch.full_like(travel, math.inf))
    return Rollout(surrogate, exact.detach(), final.steps)


def descend(
    scenario: Scenario,
    horizon: int,
    settings: PlannerSettings,
    generator: torch.Generator,
    deadline: float,
    start: tuple[Tensor, Tensor] | None = None,
) -> tuple[float, Actions, bool]:
    """Adam on every restart of one horizon; the best feasible iterate (by its exact
    N + travel in the planning rollout) and whether the deadline cut the descent short.
    `start` (rho_logit, alpha), each (R, H, M), replaces the random initial plans."""
    rho_logit, alpha = start if start is not None else initial_actions(scenario, horizon, settings.restarts, generator)
    env = BatchedEnv(planning_scenario(scenario, horizon), rho_logit.shape[0], completion_times=False)
    best_rates = torch.tensor(
        [scenario.n_agents * max_rate(t.bandwidth, t.k, scenario.height) for t in scenario.targets], dtype=DTYPE
    )
    rho_logit.requires_grad_(True)
    alpha.requires_grad_(True)
    optimiser = Adam([rho_logit, alpha], lr=settings.lr)
    best, best_actions = math.inf, []
    w0, w1 = settings.penalty
    iters = settings.iterations
    for it in range(iters):
        if time.process_time() > deadline:
            return best, best_actions, True
        frac = it / max(1, iters - 1)
        optimiser.lr = settings.final_lr + 0.5 * (settings.lr - settings.final_lr) * (1.0 + math.cos(math.pi * frac))
        weight = w0 * (w1 / w0) ** frac
        rho = scenario.rho_max * torch.sigmoid(rho_logit)
        out = rollout(env, rho, alpha, weight, best_rates)
        row = int(torch.argmin(out.exact))
        if float(out.exact[row]) < best:
            best = float(out.exact[row])
            n = int(out.steps[row])
            best_actions = [
                [(float(rho[row, s, j].detach()), float(alpha[row, s, j].detach())) for j in range(scenario.n_agents)]
                for s in range(n)
            ]
        out.surrogate.sum().backward()
        optimiser.step()
    return best, best_actions, False


def polish_start(
    scenario: Scenario, actions: Actions, copies: int, noise: float, generator: torch.Generator
) -> tuple[Tensor, Tensor]:
    """`copies` restarts around one plan: the plan itself, and copies with angle noise."""
    plan_t = torch.tensor(actions, dtype=DTYPE)  # (H, M, 2)
    frac = (plan_t[..., 0] / scenario.rho_max).clamp(1e-6, 1.0 - 1e-6)
    logit = torch.log(frac / (1.0 - frac)).expand(copies, -1, -1).clone()
    alpha = plan_t[..., 1].expand(copies, -1, -1).clone()
    alpha[1:] += noise * torch.randn(alpha[1:].shape, generator=generator, dtype=DTYPE)
    return logit, alpha


def home_actions(scenario: Scenario, positions: list[list[float]]) -> Actions:
    """Every agent straight home at full speed, the last step exactly onto its destination:
    what the `arrival` rule asks the plan itself to fly after the data is in."""
    dist = [math.dist(p, a.final) for p, a in zip(positions, scenario.agents, strict=True)]
    steps = math.ceil(max(dist) / scenario.rho_max - 1e-12) if max(dist) > 0 else 0
    actions = []
    for s in range(steps):
        row = []
        for p, a, d in zip(positions, scenario.agents, dist, strict=True):
            left = max(0.0, d - s * scenario.rho_max)
            row.append((min(scenario.rho_max, left), math.atan2(a.final[1] - p[1], a.final[0] - p[0])))
        actions.append(row)
    return actions


def snap_home(scenario: Scenario, actions: Actions, positions: list[list[list[float]]]) -> Actions:
    """The plan with each agent's last move aimed exactly at its destination where one move
    from the position before it reaches it. Descent leaves the final positions within about
    its last step size of home (travel ~1e-4); the exact move removes that residue, at the
    price of a slightly different harvest on the last segment, which `rescore` then judges.
    positions: the simulator's N + 1 rows for `actions` (N = len(actions) >= 1)."""
    before, last = positions[-2], []
    for p, a, (rho, alpha) in zip(before, scenario.agents, actions[-1], strict=True):
        d = math.dist(p, a.final)
        last.append((d, math.atan2(a.final[1] - p[1], a.final[0] - p[0])) if d <= scenario.rho_max else (rho, alpha))
    return [*actions[:-1], last]


def rescore(scenario: Scenario, actions: Actions) -> tuple[dict, Actions]:
    """The exact simulator's verdict on a plan (for `arrival`, with the flight home appended),
    and the actions it was given, trimmed to the steps it ran."""
    if scenario.termination == "arrival":
        data_only = simulate(scenario.model_copy(update={"termination": "data"}), actions)
        actions = actions[: data_only["steps"]] + home_actions(scenario, data_only["positions"][-1])
    result = simulate(scenario, actions)
    return result, actions[: result["steps"]]


def default_horizons(scenario: Scenario) -> list[int]:
    """Horizons to try, most promising first: the ECT of a good plan is the length of a path
    a little longer than the straight flight home, so N is near the travel term of the lower
    bound; then outwards, one step either side at a time."""
    lb = lower_bound_terms(scenario)
    centre = min(scenario.max_steps, max(1, math.ceil(max(lb.travel, lb.data))))
    order = [centre]
    for d in range(1, scenario.max_steps):
        order += [h for h in (centre + d, centre - d) if 1 <= h <= scenario.max_steps]
    return order


def plan(
    scenario: Scenario,
    *,
    seed: int = 0,
    time_limit: float = 60.0,
    settings: PlannerSettings | None = None,
    progress: ProgressFn | None = None,
) -> PlanResult:
    """Search horizons and restarts for the open-loop plan of least exact ECT.

    `time_limit` is in CPU seconds of this process. Deterministic for a seed when the time
    limit does not cut the search (then `stopped_by_time_limit` says so). A horizon is skipped
    once it cannot beat the best ECT found (ECT >= N). Falls back to the straight flight home
    with hovering at the end when no descent finds a feasible plan.
    """
    check_time_limit(time_limit)
    settings = settings or PlannerSettings()
    say = progress or (lambda message: None)
    # CPU seconds of this process (one torch thread: one core), not wall time: on a shared
    # machine the same budget then buys the same search, and the same seed the same plan.
    deadline = time.process_time() + time_limit
    generator = torch.Generator().manual_seed(seed)
    horizons = list(settings.horizons) if settings.horizons else default_horizons(scenario)
    best: tuple[float, int, Actions, int] | None = None
    searched: dict[int, float] = {}
    cut = False
    misses = 0
    for horizon in horizons:
        if best is not None and horizon >= best[0]:
            continue
        found, actions, cut = descend(scenario, horizon, settings, generator, deadline)
        if actions:
            result, actions = rescore(scenario, actions)
            # The exact ECT even when max_steps cuts the plan short (it then includes the hover).
            found = result["ect"]
            if best is None or found < best[0]:
                best, misses = (found, result["steps"], actions, horizon), 0
            else:
                misses += 1
        else:
            misses += 1
        searched[horizon] = found
        say(f"plan: horizon {horizon}: best exact ECT {found:.4f}; overall {best[0] if best else math.inf:.4f}")
        # Two horizons in a row that do not improve on the best: the optimum is behind us.
        if cut or (best is not None and misses >= 2):
            break
    if best is not None and best[1] > 0 and not cut:
        # Polish: the descent's last iterates still oscillate around the feasibility boundary
        # by about the final step size; a short descent from the best plan with smaller steps
        # and the final penalty settles it (it only ever replaces the plan by a better one).
        polish_iters = (
            settings.polish_iterations if settings.polish_iterations is not None else round(1.2 * settings.iterations)
        )
        polish = settings._replace(
            iterations=polish_iters,
            lr=settings.final_lr * 5,
            final_lr=settings.final_lr / 10,
            penalty=(settings.penalty[1], settings.penalty[1]),
        )
        start = polish_start(scenario, best[2], settings.polish_copies, 0.003, generator)
        found, actions, cut = descend(scenario, best[1], polish, generator, deadline, start)
        if actions:
            result, actions = rescore(scenario, actions)
            if result["ect"] < best[0]:
                best = (result["ect"], result["steps"], actions, best[3])
        say(f"plan: polish at horizon {best[1]}: best exact ECT {best[0]:.6f}")
    if best is not None and best[1] > 0:
        shown, _ = rescore(scenario, best[2])
        result, actions = rescore(scenario, snap_home(scenario, best[2], shown["positions"]))
        if result["ect"] < best[0]:
            best = (result["ect"], result["steps"], actions, best[3])
            say(f"plan: last moves snapped onto the destinations: best exact ECT {best[0]:.6f}")
    if best is None:
        fallback = home_actions(scenario, [list(a.start) for a in scenario.agents])
        result, actions = rescore(scenario, fallback)
        best = (result["ect"], result["steps"], actions, 0)
    return PlanResult(best[0], best[1], best[2], best[3], searched, cut)
