"""`none`: the controller sees the true state."""

from __future__ import annotations

import torch
from pydantic import BaseModel
from torch import Tensor

from harvest_core.attacks.base import Attack, AttackContext, NoSettings


class Nominal:
    def perturb(self, obs: Tensor, generator: torch.Generator) -> Tensor:
        return obs

    def diagnostics(self) -> dict[str, float]:
        return {}


def build(context: AttackContext, settings: BaseModel) -> Nominal:
    return Nominal()


ATTACK = Attack("none", NoSettings, build, stochastic=False, description="no perturbation (the nominal condition)")
