"""`dropout` (SPEC §6b): at each step n >= 2, with probability p, the observation is lost and
the controller acts again on the one it acted on at step n - 1. Set per row
(`BatchedEnv.disrupt(dropout=p)`); the rollout draws the losses from the condition's
generator, independently per episode and step."""

from __future__ import annotations

import torch
from pydantic import BaseModel

from harvest_core.attacks.base import Attack, AttackContext, Disruption, NoSettings, probability_below_one
from harvest_core.sim.env import BatchedEnv, EnvState


class Dropout(Disruption):
    def __init__(self, probability: float):
        self.probability = float(probability)

    def disrupt(self, env: BatchedEnv, state: EnvState, generator: torch.Generator) -> EnvState:
        return env.disrupt(state, dropout=self.probability)


def build(context: AttackContext, settings: BaseModel) -> Dropout:
    return Dropout(context.epsilon)


ATTACK = Attack(
    "dropout",
    NoSettings,
    build,
    description="each step's observation lost with probability p; the controller reuses its last one (lost packets)",
    target="timing",
    epsilon_means="probability p in [0, 1) that a step's observation is lost",
    check_epsilon=probability_below_one,
    field_words="{pct} of telemetry packets lost: the controller reuses its last reading",
)
