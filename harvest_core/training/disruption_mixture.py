"""What each training episode row runs: the mixture of SPEC §6b disruptions of `--disrupt`,
drawn per row at its first start and again at every autoreset, and the worst cases that the
adversarial option replays.

Sampling (DisruptionConfig): a row runs undisrupted with probability nominal_share; otherwise
one component, picked uniformly, with the draw that evaluation makes for it:
- `environment-uniform:r`: a factor U[1 - r, 1 + r] per target and parameter (k, bandwidth,
  data), independent per row, as the evaluation's condition draws per episode;
- `failure:f`: the failing agent uniform over the M agents, stopping at the start of step
  max(1, ceil(f * N0)), N0 the steps of the current policy's last nominal episode (evaluation's
  N0 is the evaluated policy's own; during training the policy moves, so N0 is refreshed at
  every nominal evaluation);
- `delay:k`, `dropout:p`, `action-uniform:d`, `uniform:e`: the row's strength is the component's
  epsilon; their noise is drawn per step by the environment (or, for `uniform`, the trainer).
With the adversarial option, a row of an environment or failure component replays, with
probability adversarial_share, one of the worst cases (vertices of the box, failing agents) of
the last search (`WorstCases`), picked uniformly among them.

Everything is a (E, ...) tensor, so that one batch holds every kind of row at once and a
restart replaces the rows that end (`RowDisruptions.where`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from harvest_core.training.config import DisruptionConfig

ENV_PARAMETERS: tuple[str, ...] = ("k", "bandwidth", "data")  # SPEC §6b's default `parameters`
NOMINAL = -1


class RowDisruptions(NamedTuple):
    """The disruption of each of E rows, until the row restarts."""

    component: Tensor  # (E,) int64: index into the mixture's components, NOMINAL (-1) for none
    factors: Tensor  # (E, P, T) float64: multipliers of ENV_PARAMETERS per target, 1 off environment rows
    failure_agent: Tensor  # (E,) int64: the agent that stops, -1 for none
    failure_step: Tensor  # (E,) int64: the 1-based step at whose start it stops (0 where none)
    delay: Tensor  # (E,) int64: steps of observation delay, 0 for none
    dropout: Tensor  # (E,) float64: probability of losing the observation at a step, 0 for none
    action_noise: Tensor  # (E,) float64: half-width of the endpoint noise, 0 for none
    obs_noise: Tensor  # (E,) float64: half-width of the observation noise, 0 for none

    def where(self, mask: Tensor, fresh: RowDisruptions) -> RowDisruptions:
        """Rows where mask (E,) is set take `fresh`'s, the others keep theirs."""
        return RowDisruptions(
            *(torch.where(mask.view(-1, *([1] * (a.dim() - 1))), b, a) for a, b in zip(self, fresh, strict=True))
        )

    def rows(self, index: Tensor) -> RowDisruptions:
        return RowDisruptions(*(t[index] for t in self))


def undisrupted(rows: int, n_agents: int, n_targets: int) -> RowDisruptions:
    """E rows that run the nominal world."""
    del n_agents  # the shape of every field is per row or per target
    zeros_i = torch.zeros(rows, dtype=torch.int64)
    zeros_f = torch.zeros(rows, dtype=torch.float64)
    return RowDisruptions(
        component=torch.full((rows,), NOMINAL, dtype=torch.int64),
        factors=torch.ones(rows, len(ENV_PARAMETERS), n_targets, dtype=torch.float64),
        failure_agent=torch.full((rows,), -1, dtype=torch.int64),
        failure_step=zeros_i.clone(),
        delay=zeros_i.clone(),
        dropout=zeros_f.clone(),
        action_noise=zeros_f.clone(),
        obs_noise=zeros_f.clone(),
    )


def failure_step(fraction: float, nominal_steps: int) -> int:
    """SPEC §6b: the 1-based step at whose start the agent stops, max(1, ceil(f * N0))."""
    return max(1, math.ceil(fraction * nominal_steps))


class WorstCases:
    """The worst cases of the last adversarial search, per component index: for an environment
    component, factor tensors (K, P, T); for a failure component, agents (K,)."""

    def __init__(self) -> None:
        self.factors: dict[int, Tensor] = {}
        self.agents: dict[int, Tensor] = {}
        self.ects: dict[int, Tensor] = {}  # (K,) their ECTs, highest first

    def state(self) -> dict[str, dict[int, Tensor]]:
        return {"factors": self.factors, "agents": self.agents, "ects": self.ects}

    def restore(self, saved: dict[str, dict[int, Tensor]]) -> None:
        self.factors, self.agents, self.ects = (dict(saved[k]) for k in ("factors", "agents", "ects"))


class Mixture:
    """The components of a DisruptionConfig and their draws for a scenario of M agents, T targets."""

    def __init__(self, cfg: DisruptionConfig, n_agents: int, n_targets: int):
        self.cfg = cfg
        self.components = cfg.parsed
        self.n_agents, self.n_targets = n_agents, n_targets
        self.worst = WorstCases()
        # The share the draws use: the config's, or where the nominal constraint adapts it
        # (DisruptedTraining.adapt_nominal_share), the current one.
        self.nominal_share = cfg.nominal_share

    def draw(self, rows: int, generator: torch.Generator, nominal_steps: int) -> RowDisruptions:
        """Fresh disruptions for `rows` rows (module docstring), from `generator` only."""
        cfg, m, t = self.cfg, self.n_agents, self.n_targets
        out = undisrupted(rows, m, t)
        k = len(self.components)
        u = torch.rand(rows, generator=generator, dtype=torch.float64)
        pick = torch.randint(0, k, (rows,), generator=generator)
        component = torch.where(u < self.nominal_share, NOMINAL, pick)
        # Every draw below is made for every row, used or not, so that a row's draw does not
        # depend on which components the other rows picked.
        box = torch.rand(rows, len(ENV_PARAMETERS), t, generator=generator, dtype=torch.float64) * 2 - 1
        agent = torch.randint(0, m, (rows,), generator=generator)
        replay = torch.rand(rows, generator=generator, dtype=torch.float64) < cfg.adversarial_share
        which = torch.rand(rows, generator=generator, dtype=torch.float64)
        factors, failure_agent, failure_at = out.factors, out.failure_agent, out.failure_step
        delay, dropout, action_noise, obs_noise = out.delay, out.dropout, out.action_noise, out.obs_noise
        for index, (name, eps) in enumerate(self.components):
            here = component == index
            if name == "environment-uniform":
                drawn = 1 + eps * box
                worst = self.worst.factors.get(index)
                if worst is not None and worst.shape[0]:
                    chosen = worst[(which * worst.shape[0]).long().clamp(max=worst.shape[0] - 1)]
                    drawn = torch.where(replay[:, None, None], chosen, drawn)
                factors = torch.where(here[:, None, None], drawn, factors)
            elif name == "failure":
                chosen_agent = agent
                worst = self.worst.agents.get(index)
                if worst is not None and worst.shape[0]:
                    replayed = worst[(which * worst.shape[0]).long().clamp(max=worst.shape[0] - 1)]
                    chosen_agent = torch.where(replay, replayed, agent)
                failure_agent = torch.where(here, chosen_agent, failure_agent)
                failure_at = torch.where(here, failure_step(eps, nominal_steps), failure_at)
            elif name == "delay":
                delay = torch.where(here, int(eps), delay)
            elif name == "dropout":
                dropout = torch.where(here, eps, dropout)
            elif name == "action-uniform":
                action_noise = torch.where(here, eps, action_noise)
            elif name == "uniform":
                obs_noise = torch.where(here, eps, obs_noise)
            else:  # parse_component admits only the names above
                raise AssertionError(name)
        return RowDisruptions(component, factors, failure_agent, failure_at, delay, dropout, action_noise, obs_noise)
