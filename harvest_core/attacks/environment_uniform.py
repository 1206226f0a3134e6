"""`environment-uniform` (SPEC §6b): the world differs from the scenario the policy was built
for (model mismatch). Per episode, each chosen parameter of each target is multiplied by an
independent factor U[1 - r, 1 + r]; `height`, when chosen, by one factor per episode. The
factors are the rows' world in the batched env (`BatchedEnv.disrupt`), drawn from the
condition's generator. `EnvironmentSettings` and `apply_factors` are shared with
`environment-worst`."""

from __future__ import annotations

from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator
from torch import Tensor

from harvest_core.attacks.base import Attack, AttackContext, Disruption, relative_half_width
from harvest_core.sim.env import BatchedEnv, EnvState
from harvest_core.sim.scenario import Scenario

Parameter = Literal["k", "bandwidth", "data", "height"]
PER_TARGET = ("k", "bandwidth", "data")


class EnvironmentSettings(BaseModel):
    """Settings of `environment-uniform` (and `environment-worst`)."""

    model_config = ConfigDict(extra="forbid", strict=True)  # JSON types as given: "5" is not 5

    parameters: list[Parameter] = Field(
        default_factory=lambda: ["k", "bandwidth", "data"],
        min_length=1,
        max_length=4,
        description="the parameters disrupted: targets' k, bandwidth, data (one factor per target each), and "
        "height (one factor for the scenario)",
    )

    @field_validator("parameters")
    @classmethod
    def _distinct(cls, value: list[str]) -> list[str]:
        if len(set(value)) != len(value):
            raise ValueError("each parameter at most once")
        return value


Factors = dict[str, Tensor]  # name -> (E, T) per-target factors, or (E,) for height


def factors_disrupt(env: BatchedEnv, state: EnvState, factors: Factors) -> EnvState:
    """The rows' world: the scenario's parameters times `factors`."""
    return env.disrupt(
        state,
        k_factor=factors.get("k"),
        bandwidth_factor=factors.get("bandwidth"),
        data_factor=factors.get("data"),
        height_factor=factors.get("height"),
    )


def factors_json(factors: Factors, row: int) -> dict[str, list[float] | float]:
    """One row's factors as SPEC §6b's `worst_case.factors` (the chosen parameters only)."""
    return {name: (f[row].tolist() if name != "height" else float(f[row])) for name, f in factors.items()}


def apply_factors(scenario: Scenario, factors: dict[str, list[float] | float]) -> Scenario:
    """The scenario with `worst_case.factors` applied: evaluated nominally, it gives the
    condition's ECT (the same products, value * factor, as the batched env's)."""
    raw = scenario.model_dump(mode="json")
    for name in PER_TARGET:
        if name in factors:
            given = factors[name]
            assert isinstance(given, list)
            for target, factor in zip(raw["targets"], given, strict=True):
                target[name] = target[name] * factor
    if "height" in factors:
        height = factors["height"]
        assert isinstance(height, float)
        raw["height"] = raw["height"] * height
    return Scenario.model_validate(raw)


def uniform_factors(parameters: list[str], rows: int, targets: int, r: float, generator: torch.Generator) -> Factors:
    """Independent U[1 - r, 1 + r] factors: (rows, T) per target parameter, (rows,) for height."""
    out: Factors = {}
    for name in parameters:
        shape = (rows,) if name == "height" else (rows, targets)
        u = torch.rand(shape, generator=generator, dtype=torch.float64)
        out[name] = 1.0 - r + 2.0 * r * u
    return out


class EnvironmentNoise(Disruption):
    def __init__(self, epsilon: float, parameters: list[str]):
        self.epsilon, self.parameters = float(epsilon), parameters

    def disrupt(self, env: BatchedEnv, state: EnvState, generator: torch.Generator) -> EnvState:
        rows, targets = int(state.steps.shape[0]), env.tensors.data.shape[0]
        return factors_disrupt(env, state, uniform_factors(self.parameters, rows, targets, self.epsilon, generator))


def build(context: AttackContext, settings: BaseModel) -> EnvironmentNoise:
    assert isinstance(settings, EnvironmentSettings)
    return EnvironmentNoise(context.epsilon, list(settings.parameters))


ATTACK = Attack(
    "environment-uniform",
    EnvironmentSettings,
    build,
    description="each episode in a world whose targets' k, bandwidth, data (and height) are off by random factors "
    "U[1 - r, 1 + r] (model mismatch)",
    target="environment",
    epsilon_means="relative half-width r in [0, 1) of each parameter's factor",
    check_epsilon=relative_half_width,
    field_words="radio channel and data volumes off the model by up to ±{pct}: antenna gain, bandwidth, data estimate",
)
