"""`failure` (SPEC §6b): one drone stops. Agent j stops at the start of step
max(1, ceil(f * N0)), N0 the nominal episode's steps: it stays where it is, harvests nothing,
is left out of travel_time, and still appears, frozen, in the observation. One episode per
agent (row j loses agent j); the condition's statistics are over those M episodes, and its
`worst_case` names the agent and the step of the worst."""

from __future__ import annotations

import math
from typing import Any

import torch
from pydantic import BaseModel

from harvest_core.attacks.base import (
    Attack,
    AttackContext,
    Disruption,
    NoSettings,
    fraction_of_episode,
    policy_act,
)
from harvest_core.sim.accounting import EpisodeOutcome
from harvest_core.sim.disruption import NEVER
from harvest_core.sim.env import BatchedEnv, EnvState
from harvest_core.sim.rollout import play


def stop_step(fraction: float, nominal_steps: int) -> int:
    """SPEC §6b: the step at whose start the agent stops, max(1, ceil(f * N0))."""
    return max(1, math.ceil(fraction * nominal_steps))


class Failure(Disruption):
    def __init__(self, agents: int, step: int):
        self.agents, self.step = agents, step

    def rows(self) -> int:
        return self.agents

    def disrupt(self, env: BatchedEnv, state: EnvState, generator: torch.Generator) -> EnvState:
        stops = torch.full((self.agents, self.agents), NEVER, dtype=torch.int64)
        stops.fill_diagonal_(self.step)  # row j: agent j stops
        return env.disrupt(state, stop_step=stops)

    def worst_case(self, outcome: EpisodeOutcome) -> dict[str, Any]:
        worst = int(outcome.ect.argmax())  # the first of equal ones
        return {"ect": float(outcome.ect[worst]), "agent": worst, "step": self.step}


def build(context: AttackContext, settings: BaseModel) -> Failure:
    env = BatchedEnv(context.env.scenario, 1, device=context.env.device)
    nominal = play(env, policy_act(context.network, env.rho_max))
    return Failure(context.env.scenario.n_agents, stop_step(context.epsilon, int(nominal.steps[0])))


ATTACK = Attack(
    "failure",
    NoSettings,
    build,
    stochastic=False,
    description="one drone stops for good part-way through the mission (one episode per drone)",
    target="agents",
    epsilon_means="fraction f in (0, 1] of the nominal mission after which one drone stops",
    check_epsilon=fraction_of_episode,
    field_words="a drone lost {pct} of the way through the mission: battery, crash, link loss",
)
