"""The one interface every attack implements (SPEC §6), so the evaluator never knows which
attack it runs: an attack is a name, a settings model, and a `build` that returns a
`Perturbation` ready to perturb batches of observations."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import torch
from pydantic import BaseModel, ConfigDict
from torch import Tensor

from harvest_core.policies.network import PolicyNetwork
from harvest_core.sim.env import BatchedEnv

if TYPE_CHECKING:
    from harvest_core.policies.bundle import PolicyBundle


class NoSettings(BaseModel):
    """An attack without settings."""

    model_config = ConfigDict(extra="forbid", strict=True)  # JSON types as given: "5" is not 5


@dataclass(frozen=True)
class AttackContext:
    """What an attack may use when it is built: the frozen policy, the scenario's batched env
    (an attack may roll out its own episodes, e.g. to train on visited states), the budget,
    a generator of its own, and a progress callback for long preparations (0..1). Call it
    often: it raises EvaluationCancelled when the caller has asked the evaluation to stop."""

    network: PolicyNetwork
    env: BatchedEnv
    epsilon: float
    generator: torch.Generator
    progress: Callable[[float], None] = field(default=lambda fraction: None)

    @property
    def action_head(self) -> str:
        return self.network.manifest.action_head

    @property
    def rho_max(self) -> float:
        return self.env.rho_max


class Perturbation(Protocol):
    """Built once per (attack, epsilon) condition and used at every step of its episodes."""

    def perturb(self, obs: Tensor, generator: torch.Generator) -> Tensor:
        """x_hat for true observations x.  obs (E, 2M + T) -> (E, 2M + T), float64.
        Must satisfy |x_hat - x|_inf <= epsilon; the evaluator checks it at every step."""
        ...

    def diagnostics(self) -> dict[str, float]:
        """Numbers about the attack itself for the report (e.g. a final training loss)."""
        ...


def needs_nothing_more(bundle: PolicyBundle, settings: BaseModel) -> None:
    """The check of an attack that needs nothing of the policy file beyond its network."""


@dataclass(frozen=True)
class Attack:
    """A registered attack: `build(context, settings)` makes its Perturbation;
    `check_bundle(bundle, settings)` refuses a policy file it cannot run on."""

    name: str
    settings_model: type[BaseModel]
    build: Callable[[AttackContext, BaseModel], Perturbation]
    # Attacks that train before use take a share of the progress bar for it.
    prepares: bool = False
    # A deterministic attack (x_hat a function of x alone) makes every episode of a condition
    # identical, since all start alike and the policy acts on its mean: the evaluator then
    # simulates one episode and counts it `episodes` times (the same numbers, far cheaper).
    stochastic: bool = True
    # What the attack, with these settings, needs of the policy file beyond its network (a
    # critic, log_std): EvaluationError (about the policy, no `loc`) when the file lacks it.
    # Called at submission, so such a request is refused before it is queued.
    check_bundle: Callable[[PolicyBundle, BaseModel], None] = needs_nothing_more
    description: str = ""
