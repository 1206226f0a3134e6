"""`delay` (SPEC §6b): the controller sees the state k whole steps late: at step n it acts on
the state after step max(0, n - 1 - k). Set per row (`BatchedEnv.disrupt(delay=k)`), kept in
the row's observation history, read by the rollout (`BatchedEnv.controller_view`).
Deterministic: every episode of the condition is the same."""

from __future__ import annotations

from typing import Any

import torch
from pydantic import BaseModel

from harvest_core.attacks.base import Attack, AttackContext, Disruption, NoSettings, whole_steps
from harvest_core.sim.accounting import EpisodeOutcome
from harvest_core.sim.env import BatchedEnv, EnvState


class Delay(Disruption):
    def __init__(self, steps: int):
        self.steps = steps

    def disrupt(self, env: BatchedEnv, state: EnvState, generator: torch.Generator) -> EnvState:
        return env.disrupt(state, delay=self.steps)

    def worst_case(self, outcome: EpisodeOutcome) -> dict[str, Any]:
        return {"ect": float(outcome.ect[0]), "delay": self.steps}


def build(context: AttackContext, settings: BaseModel) -> Delay:
    return Delay(int(context.epsilon))


ATTACK = Attack(
    "delay",
    NoSettings,
    build,
    stochastic=False,
    description="the controller sees the state k whole steps late (telemetry latency)",
    target="timing",
    epsilon_means="whole steps k >= 1 of latency",
    check_epsilon=whole_steps,
    field_words="telemetry arriving {eps:g} {steps} late: the controller acts on old positions and data readings",
)
