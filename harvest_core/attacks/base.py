"""The one interface every attack implements (SPEC §6), so the evaluator never knows which
attack it runs: an attack is a name, a settings model, and a `build` that returns a
`Perturbation` ready to perturb batches of observations."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import torch
from pydantic import BaseModel, ConfigDict
from torch import Tensor

from harvest_core.policies.bundle import PolicyManifest
from harvest_core.policies.network import PolicyNetwork
from harvest_core.sim.env import BatchedEnv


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


# (the bundle's manifest, the names of its tensors, the attack's parsed settings) -> why the
# attack cannot run against that bundle, in one line, or None when it can.
BundleCheck = Callable[[PolicyManifest, frozenset[str], BaseModel], "str | None"]


def any_bundle(manifest: PolicyManifest, tensors: frozenset[str], settings: BaseModel) -> str | None:
    """The check of an attack that runs against every bundle (it only perturbs observations)."""
    return None


@dataclass(frozen=True)
class Attack:
    """A registered attack: `build(context, settings)` makes its Perturbation."""

    name: str
    settings_model: type[BaseModel]
    build: Callable[[AttackContext, BaseModel], Perturbation]
    # Attacks that train before use take a share of the progress bar for it.
    prepares: bool = False
    # A deterministic attack (x_hat a function of x alone) makes every episode of a condition
    # identical, since all start alike and the policy acts on its mean: the evaluator then
    # simulates one episode and counts it `episodes` times (the same numbers, far cheaper).
    stochastic: bool = True
    description: str = ""
    # Which bundles it can attack: the evaluator (and the service, at submission) asks this
    # before anything runs, so an attack that does not apply is refused with its own reason.
    check_bundle: BundleCheck = any_bundle
    applies_to: str = "every policy bundle"
