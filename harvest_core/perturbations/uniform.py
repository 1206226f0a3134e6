"""`uniform`: delta ~ U[-eps, eps] on every component, independently per step and episode."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from pydantic import BaseModel
from torch import Tensor

from harvest_core.perturbations.base import Attack, AttackContext, NoSettings


@dataclass
class UniformNoise:
    epsilon: float

    def perturb(self, obs: Tensor, generator: torch.Generator) -> Tensor:
        noise = torch.rand(obs.shape, generator=generator, dtype=obs.dtype, device=obs.device)
        return obs + self.epsilon * (2.0 * noise - 1.0)

    def diagnostics(self) -> dict[str, float]:
        return {}


def build(context: AttackContext, settings: BaseModel) -> UniformNoise:
    return UniformNoise(context.epsilon)


ATTACK = Attack("uniform", NoSettings, build, description="independent uniform noise in the L-inf ball")
