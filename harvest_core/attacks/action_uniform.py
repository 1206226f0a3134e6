"""`action-uniform` (SPEC §6b): wind and actuation error. Each agent's executed endpoint is
pushed by eta_j ~ U[-eps, eps]^2, drawn per agent, step and episode, after the clip of rho
and before the bounds clamp: `BatchedEnv.step` adds the row's noise, drawn by the rollout
from the condition's generator."""

from __future__ import annotations

import torch
from pydantic import BaseModel

from harvest_core.attacks.base import Attack, AttackContext, Disruption, NoSettings
from harvest_core.sim.env import BatchedEnv, EnvState


class ActionNoise(Disruption):
    def __init__(self, epsilon: float):
        self.epsilon = float(epsilon)

    def disrupt(self, env: BatchedEnv, state: EnvState, generator: torch.Generator) -> EnvState:
        return env.disrupt(state, action_noise=self.epsilon)


def build(context: AttackContext, settings: BaseModel) -> ActionNoise:
    return ActionNoise(context.epsilon)


ATTACK = Attack(
    "action-uniform",
    NoSettings,
    build,
    description="each drone's executed move pushed by uniform noise U[-eps, eps]^2 per step (wind, actuation error)",
    target="action",
    epsilon_means="half-width of the push added to each drone's endpoint (distance, per axis)",
    field_words="wind gusts or actuation error pushing each drone up to {eps:g} off its commanded move, per axis "
    "and step",
)
