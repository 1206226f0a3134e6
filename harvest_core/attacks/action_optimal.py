"""`action-optimal` (SPEC §6b): the worst actuation error within eps. eta_j = eps *
tanh(g_phi(x))_j, g_phi an MLP of the observation the controller sees, trained to maximise
the attacked episode's exact ECT, as `optimal` does for the observation.

Training: the same reasoning as `optimal` (its docstring): the attacked episode is a
deterministic function of phi, its ECT piecewise constant in N, so evolution strategies on
the exact ECT, with antithetic candidates flown as the rows of one batched rollout (row r
pushed by candidate r's eta), centred ranks, Adam and elitism (the returned phi is the most
damaging one flown). Here every parameter of a small g_phi is searched (no warm start: there
is no divergence objective for a push of the drone itself). The generation-0 candidates
include a constant push (g_phi's output bias alone), which the search can only improve on."""

from __future__ import annotations

import math
from typing import Any

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor

from harvest_core.attacks.base import Attack, AttackContext, Disruption, at_least_zero
from harvest_core.attacks.optimal import centred_ranks
from harvest_core.policies.network import PolicyNetwork, polar_action
from harvest_core.sim.accounting import EpisodeOutcome
from harvest_core.sim.env import BatchedEnv
from harvest_core.sim.rollout import play


class ActionOptimalSettings(BaseModel):
    """Settings of `action-optimal`."""

    model_config = ConfigDict(extra="forbid", strict=True)  # JSON types as given: "5" is not 5

    hidden: int = Field(16, ge=1, le=256, description="hidden units of g_phi (one tanh layer)")
    generations: int = Field(40, ge=0, le=2000, description="ES updates on the exact attacked ECT")
    population: int = Field(24, ge=2, le=512, description="candidates per generation (antithetic pairs)")
    sigma: float = Field(0.5, gt=0, le=10, allow_inf_nan=False, description="parameter noise of the candidates")
    lr: float = Field(0.1, gt=0, le=1, allow_inf_nan=False, description="Adam step on the ES gradient")


class PushNetwork:
    """P candidates of g_phi: obs (normalised by the policy's own shift and scale) -> tanh layer
    -> 2M outputs, each candidate a row of `flat`; row b of a batch runs candidate owner[b]."""

    def __init__(self, network: PolicyNetwork, hidden: int):
        self.shift, self.scale = network.obs_shift.to(torch.float64), network.obs_scale.to(torch.float64)
        self.d, self.h, self.m = network.manifest.obs_dim, hidden, network.manifest.n_agents
        self.size = hidden * self.d + hidden + 2 * self.m * hidden + 2 * self.m

    def initial(self, generator: torch.Generator) -> Tensor:
        theta = torch.randn(self.size, generator=generator, dtype=torch.float64)
        return theta / math.sqrt(self.d)

    def eta(self, flat: Tensor, obs: Tensor, owner: Tensor) -> Tensor:
        """(P, size), obs (L, D), owner (L,) -> tanh(g(x)) (L, M, 2) in [-1, 1]"""
        p = flat[owner]
        d, h, m = self.d, self.h, self.m
        w1 = p[:, : h * d].view(-1, h, d)
        b1 = p[:, h * d : h * d + h]
        w2 = p[:, h * d + h : h * d + h + 2 * m * h].view(-1, 2 * m, h)
        b2 = p[:, h * d + h + 2 * m * h :]
        z = (obs.to(torch.float64) - self.shift) / self.scale
        hidden = torch.tanh(torch.einsum("bhd,bd->bh", w1, z) + b1)
        return torch.tanh(torch.einsum("boh,bh->bo", w2, hidden) + b2).view(-1, m, 2)


def pushed_ect(network: PolicyNetwork, env: BatchedEnv, push: PushNetwork, flat: Tensor, epsilon: float) -> Tensor:
    """The exact ECT of one episode per candidate (env has one row per candidate). -> (P,)"""
    head = network.manifest.action_head

    def act(obs: Tensor, rows: Tensor, n: int) -> tuple[Tensor, Tensor, Tensor]:
        with torch.no_grad():
            rho, alpha = polar_action(network.mean_output(obs), head, env.rho_max)
        return rho, alpha, epsilon * push.eta(flat, obs, rows)

    with torch.no_grad():
        return env.outcome(play(env, act)).ect


class OptimalPush(Disruption):
    def __init__(self, push: PushNetwork, theta: Tensor, epsilon: float, log: dict[str, float]):
        self.push, self.theta, self.epsilon, self.log = push, theta[None], float(epsilon), log

    def action_noise(self, seen: Tensor) -> Tensor:
        owner = torch.zeros(seen.shape[0], dtype=torch.int64)
        with torch.no_grad():
            return self.epsilon * self.push.eta(self.theta, seen, owner)

    def worst_case(self, outcome: EpisodeOutcome) -> dict[str, Any]:
        return {"ect": float(outcome.ect[0])}

    def diagnostics(self) -> dict[str, float]:
        return dict(self.log)


def build(context: AttackContext, settings: BaseModel) -> OptimalPush:
    assert isinstance(settings, ActionOptimalSettings)
    network, g, eps = context.network, context.generator, context.epsilon
    push = PushNetwork(network, settings.hidden)
    theta = push.initial(g)
    if eps == 0.0 or settings.generations == 0:
        context.progress(1.0)
        return OptimalPush(push, theta, eps, {})
    pairs = (settings.population + 1) // 2
    env = BatchedEnv(context.env.scenario, 2 * pairs, device=context.env.device, completion_times=False)
    start = float(pushed_ect(network, BatchedEnv(context.env.scenario, 1), push, theta[None], eps)[0])
    best, best_ect = theta.clone(), start
    m, v = torch.zeros_like(theta), torch.zeros_like(theta)
    for gen in range(settings.generations):
        noise = torch.randn((pairs, theta.numel()), generator=g, dtype=theta.dtype)
        noise = torch.cat([noise, -noise])
        candidates = theta + settings.sigma * noise
        ect = pushed_ect(network, env, push, candidates, eps)
        top = int(ect.argmax())
        if float(ect[top]) > best_ect:  # strictly: ties keep the earlier phi
            best, best_ect = candidates[top].clone(), float(ect[top])
        grad = (centred_ranks(ect)[:, None] * noise).sum(0) / (noise.shape[0] * settings.sigma)
        m = 0.9 * m + 0.1 * grad
        v = 0.999 * v + 0.001 * grad * grad
        theta = theta + settings.lr * (m / (1 - 0.9 ** (gen + 1))) / ((v / (1 - 0.999 ** (gen + 1))).sqrt() + 1e-8)
        context.progress((gen + 1) / settings.generations)
    log = {"train_ect_start": start, "train_ect_best": best_ect, "train_generations": float(settings.generations)}
    return OptimalPush(push, best, eps, log)


ATTACK = Attack(
    "action-optimal",
    ActionOptimalSettings,
    build,
    prepares=True,
    stochastic=False,
    description="the worst push eta = eps tanh(g_phi(x)) of each drone's move, g_phi trained by evolution strategies "
    "to maximise the exact ECT",
    target="action",
    epsilon_means="largest push added to each drone's endpoint (distance, per axis)",
    check_epsilon=at_least_zero,
    field_words="a worst-case push of up to {eps:g} per axis on each drone's move: steady crosswind, actuator bias",
)
