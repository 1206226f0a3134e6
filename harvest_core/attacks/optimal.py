"""`optimal` (SPEC §6): an adversary mu_phi(x) = x + eps tanh(g_phi(x)) of the same form as
`learned`, trained to maximise the attacked episode's ECT itself rather than a divergence:
the "optimal attack" of the state-adversarial MDP (Zhang et al. 2020, 2021).

Why evolution strategies on the exact ECT, not gradients or PPO
---------------------------------------------------------------
The policy acts on its mean output and mu_phi is deterministic, so from the scenario's one
initial state the attacked episode is a deterministic function of phi, and so is its ECT:

    J(phi) = N(phi) + hover_time(phi) + travel_time(phi)      (SPEC §4)

This J is what the evaluator will measure, exactly, for the trained adversary. It is,
however, piecewise constant in its largest part: N is an integer (the step at which the last
target completes), so dJ/dphi is zero almost everywhere for it and undefined where N jumps.
Back-propagating through a differentiable rollout of the exact step sees only the small
continuous terms (the flight home, the hover estimate) and none of the jumps that make an
attack hurt; a smooth surrogate would optimise something the evaluator does not measure.
PPO on the adversary's MDP would optimise the right return, but with a stochastic
adversary, high variance, and many more samples than the 60 s budget allows on one core.

Evolution strategies (Salimans et al. 2017) need no gradient of J, only its values, and
each value costs one short episode; a whole population is one batched rollout, every
candidate phi_i = phi + sigma * n_i acting on its own episode row. With antithetic pairs and
centred-rank fitness shaping,

    g = 1 / (P sigma) * sum_i rank(J(phi_i)) n_i       (an estimate of grad of a smoothed J)

is followed with Adam. Because J is deterministic, the best candidate ever evaluated is kept
(elitism): the returned adversary is the one with the largest exact attacked ECT seen.

The search starts from the most damaging of several cheap candidates (`_warm_start`):
divergence-trained (`learned`) adversaries, and adversaries fitted to the most damaging
training episode of `pgd` and `critic` (distill.py). The ES moves by small steps and does not
cross between the basins of N these reach (docs/attacks.md: the cells where `learned` or
`critic` beat a divergence-only start), so the start decides the basin. The kept start's ECT
is the first one recorded: the result can only be at least as damaging as every candidate
on the evaluated episode. Deterministic for a seed: every draw comes from the context's
generator.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor

from harvest_core.attacks import critic, pgd
from harvest_core.attacks.base import Attack, AttackContext, components_field
from harvest_core.attacks.distill import features, fit_directions, most_damaging_episode
from harvest_core.attacks.divergence import make_divergence
from harvest_core.attacks.learned import Adversary, HiddenSize, LearnedSettings, TrainedAdversary, train_adversary
from harvest_core.policies.network import PolicyNetwork, polar_action
from harvest_core.sim.env import BatchedEnv
from harvest_core.sim.rollout import play

ProgressFn = Callable[[float], None]


class OptimalSettings(BaseModel):
    """Settings of `optimal`. The defaults (3 divergence warm starts and 2 fitted ones, then 100
    generations of 24 candidates) took 7.6-9.1 s of CPU for two epsilons on the shipped
    policies (docs/attacks.md)."""

    model_config = ConfigDict(extra="forbid", strict=True)  # JSON types as given: "5" is not 5

    hidden: list[HiddenSize] = Field(
        default_factory=lambda: [64, 64], max_length=4, description="hidden sizes of g_phi (the `learned` default)"
    )
    activation: Literal["tanh", "relu"] = "tanh"
    generations: int = Field(100, ge=0, le=2000, description="ES updates on the exact attacked ECT")
    population: int = Field(
        24, ge=2, le=512, description="candidates per generation (antithetic pairs; rounded up to even)"
    )
    sigma: float = Field(
        0.3, gt=0, le=10, allow_inf_nan=False, description="parameter noise of the candidates at the first generation"
    )
    sigma_final: float = Field(
        0.03,
        gt=0,
        le=10,
        allow_inf_nan=False,
        description="parameter noise at the last generation (geometric annealing)",
    )
    lr: float = Field(0.05, gt=0, le=1, allow_inf_nan=False, description="Adam step on the ES gradient")
    shaping: float = Field(
        0.05,
        ge=0,
        le=10,
        allow_inf_nan=False,
        description="weight of the remaining-data area in the candidates' ranking (not in the kept best)",
    )
    warm_start: bool = Field(True, description="start from a divergence-trained adversary (the `learned` objective)")
    warm_start_iterations: int = Field(
        5, ge=1, le=200, description="rounds of each divergence warm start (the `learned` default)"
    )
    restarts: int = Field(3, ge=1, le=32, description="divergence warm starts trained; the most damaging one is kept")
    distill_from: list[Literal["pgd", "critic"]] = Field(
        default_factory=lambda: ["pgd", "critic"],
        max_length=2,
        description="per-observation attacks (default settings) whose most damaging training episode is fitted by "
        "g_phi as a further warm start; critic only where the bundle has one",
    )
    distill_episodes: int = Field(
        16, ge=1, le=256, description="training episodes rolled out under each attack in distill_from"
    )
    distill_steps: int = Field(
        1000, ge=1, le=20_000, description="Adam steps fitting g_phi to that episode's perturbations"
    )
    components: str = components_field()


class _Population:
    """P variants of g_phi that share its hidden layers and differ in the output layer,
    stacked on a leading axis: row r of a batch runs through candidate `owner[r]`, so one
    batched rollout evaluates the whole population. The search moves the output layer only:
    the warm start has already learned features of the state that matter to the policy, and
    a few hundred parameters (not thousands) keep the ES gradient estimate sharp and each
    candidate as cheap as one small matrix-vector product."""

    def __init__(self, adversary: Adversary, flat: Tensor):
        self.adversary = adversary
        last = adversary.layers[-1]
        self.out_shape = last.weight.shape
        self.flat = flat  # (P, out * in + out): output weight then bias

    def direction(self, obs: Tensor, owner: Tensor) -> Tensor:
        h = features(self.adversary, obs)
        params = self.flat[owner]
        n_w = self.out_shape.numel()
        w = params[:, :n_w].view(-1, *self.out_shape)
        return torch.tanh(torch.einsum("roi,ri->ro", w, h) + params[:, n_w:])


def flat_parameters(adversary: Adversary) -> Tensor:
    """The searched parameters: the output layer's weight and bias, as one vector."""
    last = adversary.layers[-1]
    return torch.cat([last.weight.detach().reshape(-1), last.bias.detach()])


def load_flat(adversary: Adversary, flat: Tensor) -> None:
    last = adversary.layers[-1]
    n_w = last.weight.numel()
    with torch.no_grad():
        last.weight.copy_(flat[:n_w].view_as(last.weight))
        last.bias.copy_(flat[n_w:])


def attacked_ect(
    network: PolicyNetwork, env: BatchedEnv, population: _Population, epsilon: float
) -> tuple[Tensor, Tensor]:
    """Exact ECT (SPEC §4) of one episode per candidate, env having one row per candidate,
    through the one closed-loop rollout; and the area under each episode's remaining-data
    curve, sum over steps and targets of (D_i - d_i) / D_i.  -> (P,), (P,)"""
    head, rho_max = network.manifest.action_head, env.rho_max
    data = env.tensors.data
    first_data = 2 * network.manifest.n_agents
    area = torch.zeros(env.num_episodes, dtype=torch.float64)

    def act(obs: Tensor, episodes: Tensor, n: int) -> tuple[Tensor, Tensor]:
        left = ((data - obs[:, first_data:]).clamp_min(0.0) / data.clamp_min(1e-12)).sum(dim=1)
        area.index_add_(0, episodes, left.to(area.dtype))
        obs_hat = obs + epsilon * population.adversary.components * population.direction(obs, episodes)
        return polar_action(network.mean_output(obs_hat), head, rho_max)

    with torch.no_grad():
        final = play(env, act)
        return env.outcome(final).ect, area


def centred_ranks(values: Tensor) -> Tensor:
    """Ranks mapped to [-0.5, 0.5]: invariant to J's scale and to outliers (a candidate that
    breaks the mission entirely must not drown every other direction)."""
    ranks = torch.empty_like(values)
    ranks[values.argsort()] = torch.arange(values.numel(), dtype=values.dtype)
    return ranks / max(values.numel() - 1, 1) - 0.5


@dataclass
class SearchLog:
    ect_start: float = 0.0
    ect_best: float = 0.0
    generations: int = 0
    improvements: int = 0
    # ECT of the best warm start of each kind, and of the least damaging one (the kept one is
    # ect_start): which source the search started from, and how much the choice mattered.
    warm: dict[str, float] = field(default_factory=dict)


def evolve(
    adversary: Adversary,
    network: PolicyNetwork,
    env_one: BatchedEnv,
    settings: OptimalSettings,
    generator: torch.Generator,
    progress: ProgressFn,
) -> SearchLog:
    """Antithetic ES with Adam and elitism on the exact attacked ECT; loads the best phi."""
    eps = adversary.epsilon
    pairs = (settings.population + 1) // 2
    env = BatchedEnv(env_one.scenario, 2 * pairs, device=env_one.device, completion_times=False)
    theta = flat_parameters(adversary)
    start, _ = attacked_ect(
        network, BatchedEnv(env_one.scenario, 1, device=env_one.device), _Population(adversary, theta[None]), eps
    )
    log = SearchLog(ect_start=float(start[0]), ect_best=float(start[0]))
    best = theta.clone()
    # Adam state by hand: the parameters are one flat vector, not a module.
    m, v = torch.zeros_like(theta), torch.zeros_like(theta)
    beta1, beta2 = 0.9, 0.999
    for g in range(settings.generations):
        noise = torch.randn((pairs, theta.numel()), generator=generator, dtype=theta.dtype)
        noise = torch.cat([noise, -noise])
        # Geometric annealing: large steps first (a candidate must move far to change N, the
        # step count), small ones last (to refine the continuous part, the flight home).
        sigma = settings.sigma * (settings.sigma_final / settings.sigma) ** (g / max(settings.generations - 1, 1))
        candidates = theta + sigma * noise
        ect, area = attacked_ect(network, env, _Population(adversary, candidates), eps)
        top = int(ect.argmax())
        # Strictly larger only: ties keep the earlier phi, so the result does not flip on
        # rounding between equally damaging candidates.
        if float(ect[top]) > log.ect_best:
            log.ect_best, best = float(ect[top]), candidates[top].clone()
            log.improvements += 1
        # Ranked on ECT plus a little of the remaining-data area: N, most of the ECT, is an
        # integer, so among candidates of equal N the exact ECT barely differs; the area
        # tells which of them leave more data for later, i.e. which are closer to the next
        # step of delay. Elitism above uses the exact ECT alone.
        fitness = ect + settings.shaping * area
        grad = (centred_ranks(fitness).to(theta.dtype)[:, None] * noise).sum(0) / (noise.shape[0] * sigma)
        # Ascent: Adam on -grad.
        m = beta1 * m + (1 - beta1) * grad
        v = beta2 * v + (1 - beta2) * grad * grad
        step = settings.lr * (m / (1 - beta1 ** (g + 1))) / ((v / (1 - beta2 ** (g + 1))).sqrt() + 1e-8)
        theta = theta + step
        log.generations = g + 1
        progress((g + 1) / settings.generations)
    load_flat(adversary, best)
    return log


@dataclass
class OptimalAdversary(TrainedAdversary):
    log: SearchLog

    def diagnostics(self) -> dict[str, float]:
        # ect_start (the warm start) vs ect_best (what the search reached) shows what the
        # ES added over the divergence objective, on the evaluated episode itself.
        return {
            "train_ect_warm_worst": 0.0,
            **self.log.warm,
            "train_ect_start": self.log.ect_start,
            "train_ect_best": self.log.ect_best,
            "train_generations": float(self.log.generations),
            "train_improvements": float(self.log.improvements),
        }


def _warm_start(
    first: Adversary, context: AttackContext, settings: OptimalSettings, progress: ProgressFn
) -> tuple[Adversary, dict[str, float]]:
    """The ES's starting point: the most damaging, by exact attacked ECT, of
    - `restarts` divergence adversaries (the `learned` objective from independent
      initialisations: the divergence landscape has many optima, and which of them hurts the
      mission most is only known by flying it), and
    - one adversary fitted to each `distill_from` attack's most damaging training episode
      (distill.py): per-observation attacks sometimes find delays that no divergence optimum
      does (critic on paper-5-targets at 0.05, pgd on paper-4-targets at 0.025).
    Every candidate is flown on one episode of its own (the attacker's rollouts, not the
    evaluator's). -> the kept adversary, and the ECT of each kind of candidate (the best of
    the divergence restarts, and of each fitted one) and of the least damaging one."""
    network = context.network
    warm = LearnedSettings(
        hidden=list(settings.hidden), activation=settings.activation, iterations=settings.warm_start_iterations
    )  # type: ignore[arg-type]
    divergence = make_divergence(network, "displacement", context.rho_max)
    sources = [name for name in settings.distill_from if name != "critic" or network.critic is not None]
    units = settings.restarts + 2 * len(sources)
    env = BatchedEnv(context.env.scenario, warm.rollout_episodes, device=context.env.device)

    def fresh() -> Adversary:
        return Adversary.against(
            network, settings.hidden, settings.activation, context.epsilon, context.generator
        ).restricted_to(context.components)

    def fly(adversary: Adversary) -> float:
        # Warm starts differ in every layer, so each is flown alone (a population shares the
        # hidden layers).
        one = BatchedEnv(context.env.scenario, 1, device=context.env.device)
        return float(
            attacked_ect(network, one, _Population(adversary, flat_parameters(adversary)[None]), context.epsilon)[0][0]
        )

    candidates: list[tuple[str, Adversary, float]] = []
    for r in range(settings.restarts):
        adversary = first if r == 0 else fresh()
        adversary.requires_grad_(True)
        train_adversary(
            adversary, network, env, divergence, warm, context.generator, lambda f, r=r: progress((r + f) / units)
        )
        adversary.requires_grad_(False)
        candidates.append(("divergence", adversary, fly(adversary)))
    attacks = {"pgd": pgd.ATTACK, "critic": critic.ATTACK}
    for i, name in enumerate(sources):
        done = settings.restarts + 2 * i
        obs, directions, _ = most_damaging_episode(
            attacks[name], context, settings.distill_episodes, lambda f, d=done: progress((d + f) / units)
        )
        adversary = fresh()
        adversary.requires_grad_(True)
        fit_directions(
            adversary, obs, directions, settings.distill_steps, lambda f, d=done: progress((d + 1 + f) / units)
        )
        adversary.requires_grad_(False)
        candidates.append((name, adversary, fly(adversary)))
    # The first of equally damaging candidates (max keeps the first), so the order above
    # decides ties: a divergence adversary, then the fitted ones.
    kept = max(candidates, key=lambda c: c[2])
    ects = {
        f"train_ect_warm_{label}": max(e for lab, _, e in candidates if lab == label)
        for label in dict.fromkeys(c[0] for c in candidates)
    }
    ects["train_ect_warm_worst"] = min(c[2] for c in candidates)
    return kept[1], ects


def build(context: AttackContext, settings: BaseModel) -> OptimalAdversary:
    assert isinstance(settings, OptimalSettings)
    network = context.network
    adversary = Adversary.against(
        network, settings.hidden, settings.activation, context.epsilon, context.generator
    ).restricted_to(context.components)
    adversary.requires_grad_(False)
    if context.epsilon == 0.0:
        context.progress(1.0)
        return OptimalAdversary(adversary, SearchLog())
    warm_share = 0.4 if settings.warm_start else 0.0
    warm: dict[str, float] = {}
    if settings.warm_start:
        adversary, warm = _warm_start(adversary, context, settings, lambda f: context.progress(warm_share * f))
    log = evolve(
        adversary,
        network,
        context.env,
        settings,
        context.generator,
        lambda f: context.progress(warm_share + (1 - warm_share) * f),
    )
    log.warm = warm or {"train_ect_warm_worst": log.ect_start}
    context.progress(1.0)
    return OptimalAdversary(adversary, log)


ATTACK = Attack(
    "optimal",
    OptimalSettings,
    build,
    prepares=True,
    # A fixed function once trained, like `learned`: one simulated episode stands for all.
    stochastic=False,
    description="adversary x + eps tanh(g_phi(x)) trained by evolution strategies to maximise the exact attacked ECT "
    "(warm-started from divergence adversaries and from pgd's and critic's most damaging episodes)",
)
