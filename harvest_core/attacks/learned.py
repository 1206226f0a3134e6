"""`learned` (SPEC §6, paper Sec. III-B): the SR²L adversary mu_phi(x) = x + eps tanh(g_phi(x)),
g_phi an MLP trained against the frozen policy to maximise D(pi(x), pi(mu_phi(x))) on the
states the policy visits while it is being attacked.

Training alternates (a) rolling out a batch of episodes in which the policy acts on
mu_phi(x), collecting the true states it visits, and (b) Adam steps on those states. So the
adversary learns on the states it causes, which are the states the evaluation will see. The
rollouts are deterministic, so all episodes of a batch would be identical; every episode but
the first therefore swaps, at a random share `explore` of its steps, the adversary's delta
for uniform noise, which spreads the training states around the attacked trajectory. The
first episode stays on the exact trajectory the evaluation will follow.

`Adversary` and `adversary_loss` are public because the trainer's SR²L smoothing
(training/smoothing.py) uses them too, with its own states and policy: one definition of mu_phi
and of its loss. It does not use `train_adversary`, whose rounds of rollouts against a frozen
policy are this attack's schedule; smoothing takes one ascent step per PPO minibatch.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Annotated, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor, nn

from harvest_core.attacks.base import Attack, AttackContext, components_field
from harvest_core.attacks.divergence import (
    DIVERGENCE_APPLIES,
    DivergenceFn,
    DivergenceKind,
    divergence_check,
    make_divergence,
)
from harvest_core.policies.network import PolicyNetwork, polar_action
from harvest_core.sim.env import BatchedEnv
from harvest_core.sim.rollout import play

HiddenSize = Annotated[int, Field(ge=1, le=1024)]
MAX_TRAINING_STATES = 200_000  # states kept per rollout round; the presets visit ~800


class LearnedSettings(BaseModel):
    """Settings of `learned`. The defaults train in a few seconds on one CPU core for the
    paper presets (5 rounds of 8 episodes of at most 100 steps, 40 Adam steps a round)."""

    model_config = ConfigDict(extra="forbid", strict=True)  # JSON types as given: "5" is not 5

    hidden: list[HiddenSize] = Field(
        default_factory=lambda: [64, 64], max_length=4, description="hidden sizes of g_phi (the paper's policy size)"
    )
    activation: Literal["tanh", "relu"] = "tanh"
    iterations: int = Field(5, ge=1, le=200, description="rounds of rollout + gradient steps")
    rollout_episodes: int = Field(8, ge=1, le=256, description="episodes rolled out per round")
    grad_steps: int = Field(40, ge=1, le=10_000, description="Adam steps per round")
    batch_size: int = Field(256, ge=1, le=8192, description="states per Adam step, drawn from the round's states")
    lr: float = Field(3e-3, gt=0, le=1, allow_inf_nan=False)
    explore: float = Field(
        0.2,
        ge=0,
        le=1,
        allow_inf_nan=False,
        description="share of steps (episodes 2..n) acting on uniform noise instead of the adversary",
    )
    divergence: DivergenceKind = Field(
        "displacement", description="D to maximise: displacement, kl (needs log_std) or softmax (lattice heads)"
    )
    components: str = components_field()


class Adversary(nn.Module):
    """mu_phi(x) = x + eps tanh(g_phi(z)), z the policy's normalised input. |delta|_inf <= eps
    holds by construction (|tanh| <= 1), whatever phi is."""

    def __init__(
        self,
        obs_dim: int,
        hidden: Sequence[int],
        activation: str,
        epsilon: float,
        obs_shift: Tensor,
        obs_scale: Tensor,
        generator: torch.Generator,
        dtype: torch.dtype = torch.float64,
    ):
        super().__init__()
        dims = [obs_dim, *hidden, obs_dim]
        self.layers = nn.ModuleList(nn.Linear(a, b, dtype=dtype) for a, b in zip(dims[:-1], dims[1:], strict=True))
        self.activation = torch.tanh if activation == "tanh" else torch.relu
        self.epsilon = float(epsilon)
        # The policy's normalisation keeps g_phi's inputs near [-1, 1] (raw positions reach 10).
        self.register_buffer("obs_shift", obs_shift.detach().to(dtype).clone())
        self.register_buffer("obs_scale", obs_scale.detach().to(dtype).clone())
        # 1 on the components delta may change (SPEC §6 `components`): all, unless restricted.
        self.register_buffer("components", torch.ones(obs_dim, dtype=dtype))
        for i, layer in enumerate(self.layers):
            # Output gain 1, not the policy's 0.01: D is a squared distance, so at delta = 0
            # its gradient vanishes and an adversary starting near zero output would barely
            # move. Starting spread over the ball, it starts about as strong as uniform noise.
            gain = 1.0 if i == len(self.layers) - 1 else math.sqrt(2)
            nn.init.orthogonal_(layer.weight, gain=gain, generator=generator)
            nn.init.zeros_(layer.bias)

    @classmethod
    def against(
        cls,
        network: PolicyNetwork,
        hidden: Sequence[int],
        activation: str,
        epsilon: float,
        generator: torch.Generator,
        dtype: torch.dtype | None = None,
    ) -> Adversary:
        """An adversary of `network`'s observations, fed its normalisation, in its dtype
        unless `dtype` says otherwise."""
        return cls(
            network.manifest.obs_dim,
            hidden,
            activation,
            epsilon,
            network.obs_shift,
            network.obs_scale,
            generator,
            dtype=network.obs_shift.dtype if dtype is None else dtype,
        )

    def direction(self, obs: Tensor) -> Tensor:
        """tanh(g_phi(z)) in [-1, 1].  (..., 2M + T) -> (..., 2M + T)"""
        h = (obs.to(self.obs_shift.dtype) - self.obs_shift) / self.obs_scale
        last = len(self.layers) - 1  # by index: a ModuleList slice is a new module each call
        for k in range(last):
            h = self.activation(self.layers[k](h))
        return torch.tanh(self.layers[last](h))

    def forward(self, obs: Tensor) -> Tensor:
        return obs + self.epsilon * self.components * self.direction(obs)

    def restricted_to(self, components: Tensor | None) -> Adversary:
        """This adversary with delta 0 off `components` ((2M + T,) 0/1; None: all)."""
        if components is not None:
            self.components.copy_(components.to(self.components.dtype))
        return self


def adversary_loss(
    adversary: Adversary,
    network: PolicyNetwork,
    divergence: DivergenceFn,
    states: Tensor,
    clean_out: Tensor | None = None,
) -> Tensor:
    """-mean D(pi(x), pi(mu_phi(x))) over states (n, 2M + T): minimise it to train phi."""
    if clean_out is None:
        with torch.no_grad():
            clean_out = network.mean_output(states)
    return -divergence(clean_out, network.mean_output(adversary(states))).mean()


@dataclass
class TrainingLog:
    """Mean D on each round's states under the adversary of that round, before its Adam
    steps (history[0]: the untrained adversary), and on a last rollout after training."""

    history: list[float] = field(default_factory=list)
    final: float = 0.0
    states: int = 0


def _rollout(
    adversary: Adversary, network: PolicyNetwork, env: BatchedEnv, explore: float, generator: torch.Generator
) -> Tensor:
    """True states visited by env's episodes with the policy acting on mu_phi(x).  -> (n, 2M + T)"""
    head, rho_max, eps = network.manifest.action_head, env.rho_max, adversary.epsilon
    visited: list[Tensor] = []
    kept = 0  # rows in `visited` (a running count: summing the list every step is quadratic)

    def act(obs: Tensor, episodes: Tensor, n: int) -> tuple[Tensor, Tensor]:
        nonlocal visited, kept
        obs_hat = adversary(obs)
        if explore > 0 and env.num_episodes > 1:
            noise = obs + eps * (2.0 * torch.rand(obs.shape, generator=generator, dtype=obs.dtype) - 1.0)
            swap = torch.rand(obs.shape[0], generator=generator, dtype=obs.dtype) < explore
            swap &= episodes != 0  # episode 0 follows the trajectory the evaluation will see
            obs_hat = torch.where(swap[:, None], noise, obs_hat)
        visited.append(obs)
        kept += obs.shape[0]
        if kept > 2 * MAX_TRAINING_STATES:
            # Long episodes at large batch sizes would otherwise hold every state visited
            # (GBs at the service's limits): keep a uniform sample, drawn from `generator`.
            pool = torch.cat(visited, dim=0)
            visited = [pool[torch.randperm(pool.shape[0], generator=generator)[:MAX_TRAINING_STATES]]]
            kept = visited[0].shape[0]
        return polar_action(network.mean_output(obs_hat), head, rho_max)

    with torch.no_grad():
        play(env, act)
    return torch.cat(visited, dim=0)


def _mean_divergence(
    adversary: Adversary, network: PolicyNetwork, divergence: DivergenceFn, states: Tensor, clean_out: Tensor
) -> float:
    with torch.no_grad():
        return float(divergence(clean_out, network.mean_output(adversary(states))).mean())


def train_adversary(
    adversary: Adversary,
    network: PolicyNetwork,
    env: BatchedEnv,
    divergence: DivergenceFn,
    settings: LearnedSettings,
    generator: torch.Generator,
    progress: Callable[[float], None] = lambda fraction: None,
) -> TrainingLog:
    """Alternate rollouts with the current adversary and Adam steps on their states.

    Gradients are taken with autograd.grad on phi only, so a policy whose parameters still
    require grad (the trainer's) gets no .grad side effects from the adversary's training.
    """
    log = TrainingLog()
    params = list(adversary.parameters())
    optimizer = torch.optim.Adam(params, lr=settings.lr)
    rounds = settings.iterations
    for round_index in range(rounds):
        states = _rollout(adversary, network, env, settings.explore, generator)
        with torch.no_grad():
            clean = network.mean_output(states)
        log.history.append(_mean_divergence(adversary, network, divergence, states, clean))
        for step in range(settings.grad_steps):
            idx = torch.randint(states.shape[0], (settings.batch_size,), generator=generator)
            with torch.enable_grad():
                loss = adversary_loss(adversary, network, divergence, states[idx], clean[idx])
                grads = torch.autograd.grad(loss, params)
            for p, g in zip(params, grads, strict=True):
                p.grad = g
            optimizer.step()
            # Reported every step: the evaluator's callback is also where a cancel is raised.
            progress((round_index + (step + 1) / settings.grad_steps) / (rounds + 1))
    states = _rollout(adversary, network, env, settings.explore, generator)
    with torch.no_grad():
        clean = network.mean_output(states)
    log.final = _mean_divergence(adversary, network, divergence, states, clean)
    log.states = int(states.shape[0])
    progress(1.0)
    return log


@dataclass
class TrainedAdversary:
    """A trained mu_phi as an attack's perturbation (`learned`, `optimal`): a fixed function,
    applied without gradients."""

    adversary: Adversary

    def perturb(self, obs: Tensor, generator: torch.Generator) -> Tensor:
        with torch.no_grad():
            return self.adversary(obs)


@dataclass
class LearnedAdversary(TrainedAdversary):
    log: TrainingLog

    def diagnostics(self) -> dict[str, float]:
        # Initial vs final shows the training worked (final > initial); both are means over
        # visited states, so they are comparable with each other and across epsilons.
        return {
            "train_divergence_initial": self.log.history[0] if self.log.history else 0.0,
            "train_divergence_final": self.log.final,
            "train_states_final": float(self.log.states),
        }


def build(context: AttackContext, settings: BaseModel) -> LearnedAdversary:
    assert isinstance(settings, LearnedSettings)
    network = context.network
    divergence = make_divergence(network, settings.divergence, context.rho_max)
    # Only context.generator: the same seed gives the same phi, the same rollouts, the same
    # minibatches, hence the same report.
    adversary = Adversary.against(
        network, settings.hidden, settings.activation, context.epsilon, context.generator
    ).restricted_to(context.components)
    if context.epsilon == 0.0:
        # Nothing to learn: every mu_phi is the identity. Skip the rollouts.
        context.progress(1.0)
        return LearnedAdversary(adversary, TrainingLog(history=[0.0], final=0.0))
    env = BatchedEnv(context.env.scenario, settings.rollout_episodes, device=context.env.device)
    log = train_adversary(adversary, network, env, divergence, settings, context.generator, context.progress)
    adversary.requires_grad_(False)
    return LearnedAdversary(adversary, log)


ATTACK = Attack(
    "learned",
    LearnedSettings,
    build,
    prepares=True,
    # mu_phi is a fixed function once trained: every episode of the condition is the same,
    # so the evaluator may simulate one and count it `episodes` times.
    stochastic=False,
    description="SR²L adversary mu_phi(x) = x + eps tanh(g_phi(x)), trained against the frozen policy on the states it "
    "visits",
    check_bundle=divergence_check("learned"),
    applies_to=DIVERGENCE_APPLIES,
)
