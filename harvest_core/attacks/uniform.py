"""`uniform`: independent noise in the L-inf ball on every component, step and episode.

support "symmetric" (the default) draws delta ~ U[-eps, eps]; "positive" draws U[0, eps), the
authors' noise, which the paper's Table II used (SPEC §6): it always over-reports positions
and collected data, so it biases the policy instead of only blurring its input.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor

from harvest_core.attacks.base import Attack, AttackContext, components_field

Support = Literal["symmetric", "positive"]


class UniformSettings(BaseModel):
    """Settings of `uniform`."""

    model_config = ConfigDict(extra="forbid", strict=True)  # JSON types as given: "5" is not 5

    support: Support = Field(
        "symmetric", description="symmetric: U[-eps, eps]; positive: U[0, eps) (the authors' code)"
    )
    components: str = components_field()


@dataclass
class UniformNoise:
    epsilon: float
    support: Support = "symmetric"
    mask: Tensor | None = None  # (2M + T,) the components noise may change; None: all

    def perturb(self, obs: Tensor, generator: torch.Generator) -> Tensor:
        noise = torch.rand(obs.shape, generator=generator, dtype=obs.dtype, device=obs.device)
        # In place on the fresh draw: obs + eps * (2 u - 1), the same roundings in the same
        # order, without a buffer per operation (the evaluator's step is memory-bound).
        if self.support == "symmetric":
            noise.mul_(2.0).sub_(1.0)
        noise.mul_(self.epsilon)
        if self.mask is not None:
            noise.mul_(self.mask)
        return noise.add_(obs)

    def diagnostics(self) -> dict[str, float]:
        return {}


def build(context: AttackContext, settings: BaseModel) -> UniformNoise:
    assert isinstance(settings, UniformSettings)
    return UniformNoise(context.epsilon, settings.support, context.components)


ATTACK = Attack(
    "uniform",
    UniformSettings,
    build,
    description="independent uniform noise in the L-inf ball (support symmetric or positive)",
)
