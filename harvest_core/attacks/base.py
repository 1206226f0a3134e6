"""The one interface every attack implements (SPEC §6, §6b), so the evaluator never knows which
attack it runs: an attack is a name, a settings model, and a `build` that returns a
`Perturbation` ready to perturb batches of observations and, for a disruption of what the
drones do or meet (SPEC §6b), to disrupt the episodes' rows of the batched env.

A disruption (a subclass of `Disruption`) acts through hooks the evaluator calls for every
attack alike (an observation attack has the defaults): `rows` (how many episodes the
condition runs), `disrupt` (per-row env state set before the first step: the world, stopped
agents, delay, dropout, action noise), `action_noise` (an adversary's eta from what the
controller sees) and `worst_case` (what made the condition's deterministic worst case)."""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Protocol

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor

from harvest_core.policies.network import PolicyNetwork, polar_action
from harvest_core.sim.accounting import EpisodeOutcome
from harvest_core.sim.env import BatchedEnv, EnvState

# What an attack disrupts (SPEC §6, §6b): the gate's and the dashboard's words come from it.
Target = Literal["observation", "action", "timing", "environment", "agents"]

COMPONENTS_PATTERN = r"^(all|positions|data|agent:(0|[1-9][0-9]{0,5}))$"
Components = str


def components_field() -> Any:
    """The `components` setting every observation attack takes (SPEC §6, v3)."""
    return Field(
        "all",
        pattern=COMPONENTS_PATTERN,
        description="which observation components delta may change: all, positions, data, or agent:J (agent J's "
        "two position components, 0-based); delta is 0 on the others",
    )


def component_mask(components: str, n_agents: int, n_targets: int) -> Tensor:
    """(2M + T,) float64: 1 on the chosen components, 0 elsewhere. ValueError for agent:J, J >= M."""
    mask = torch.zeros(2 * n_agents + n_targets, dtype=torch.float64)
    if components == "all":
        mask[:] = 1.0
    elif components == "positions":
        mask[: 2 * n_agents] = 1.0
    elif components == "data":
        mask[2 * n_agents :] = 1.0
    else:
        match = re.fullmatch(r"agent:(\d+)", components)
        if match is None:
            raise ValueError(f"components must be all, positions, data or agent:J, got {components!r}")
        j = int(match.group(1))
        if j >= n_agents:
            raise ValueError(f"components {components!r}: agent {j} does not exist (agents 0 to {n_agents - 1})")
        mask[2 * j : 2 * j + 2] = 1.0
    return mask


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
    # (2M + T,) 1 where delta may be non-zero (the `components` setting); None: everywhere.
    components: Tensor | None = None

    @property
    def action_head(self) -> str:
        return self.network.manifest.action_head

    @property
    def rho_max(self) -> float:
        return self.env.rho_max

    def masked(self, delta: Tensor) -> Tensor:
        """delta with the components the attack may not change set to 0."""
        return delta if self.components is None else delta * self.components


class Perturbation(Protocol):
    """Built once per (attack, epsilon) condition and used at every step of its episodes."""

    def perturb(self, obs: Tensor, generator: torch.Generator) -> Tensor:
        """x_hat for true observations x.  obs (E, 2M + T) -> (E, 2M + T), float64.
        Must satisfy |x_hat - x|_inf <= epsilon; the evaluator checks it at every step."""
        ...

    def diagnostics(self) -> dict[str, float]:
        """Numbers about the attack itself for the report (e.g. a final training loss)."""
        ...


class Disruption:
    """A perturbation of more than the observation (SPEC §6b). The defaults disrupt nothing;
    a disruption overrides the hooks it needs. The controller then sees the true observation
    (`perturb` is the identity), unless the row's delay or dropout decides otherwise."""

    def perturb(self, obs: Tensor, generator: torch.Generator) -> Tensor:
        return obs

    def diagnostics(self) -> dict[str, float]:
        return {}

    def rows(self) -> int | None:
        """Episodes the condition runs and reports, whatever was asked (failure: one per
        agent); None: as asked (one, counted as many, for a deterministic attack)."""
        return None

    def disrupt(self, env: BatchedEnv, state: EnvState, generator: torch.Generator) -> EnvState:
        """The rows' disruption, set before the first step (`BatchedEnv.disrupt`)."""
        return state

    def action_noise(self, seen: Tensor) -> Tensor | None:
        """eta (L, M, 2) from what the controller sees (L, 2M + T), or None (the rows' own)."""
        return None

    def worst_case(self, outcome: EpisodeOutcome) -> dict[str, Any] | None:
        """SPEC §6b `worst_case` of a deterministic disruption: {"ect", ...what produced it}."""
        return None


NO_DISRUPTION = Disruption()


def disruption_of(perturbation: Perturbation) -> Disruption:
    """The hooks of a perturbation: its own for a disruption, the defaults for an observation attack."""
    return perturbation if isinstance(perturbation, Disruption) else NO_DISRUPTION


def at_least_zero(epsilon: float) -> str | None:
    """The budget of an observation attack or an action noise: a distance."""
    return None if math.isfinite(epsilon) and epsilon >= 0 else "must be a finite number >= 0"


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
    # Which policy files it can attack, in words for `harvest attacks` (check_bundle decides).
    applies_to: str = "every policy bundle, any action head"
    # SPEC §6b: what the attack disrupts, what its epsilon means, and the check of an epsilon
    # (None if it is valid, else why not, in words that complete "epsilon E ...").
    target: Target = "observation"
    epsilon_means: str = "L-inf radius of delta on the observation"
    check_epsilon: Callable[[float], str | None] = at_least_zero
    # For a drone operator: what the condition means in the field, a format string of `eps`
    # and `pct` (epsilon as a percentage); `in_the_field` fills it in.
    field_words: str = "position and data readings off by up to {eps:g}: sensor noise, GPS spoofing"

    def in_the_field(self, epsilon: float) -> str:
        """The condition at `epsilon` in a drone operator's words."""
        pct = f"{100 * epsilon:.3g}%"
        return self.field_words.format(eps=epsilon, pct=pct, steps="step" if epsilon == 1 else "steps")

    @property
    def has_components(self) -> bool:
        """Only observation attacks take `components` (SPEC §6)."""
        return self.target == "observation" and self.name != "none"


def policy_act(network: PolicyNetwork, rho_max: float) -> Callable[[Tensor, Tensor, int], tuple[Tensor, Tensor]]:
    """The rollout's act function of the deterministic policy on what it is shown (SPEC §5):
    what a disruption's own search rolls out (the evaluator's act adds its checks)."""
    head = network.manifest.action_head

    def act(obs: Tensor, episodes: Tensor, n: int) -> tuple[Tensor, Tensor]:
        with torch.no_grad():
            return polar_action(network.mean_output(obs), head, rho_max)

    return act


def whole_steps(epsilon: float) -> str | None:
    """delay's epsilon: a whole number of steps k >= 1."""
    ok = math.isfinite(epsilon) and epsilon >= 1 and epsilon == int(epsilon) and epsilon <= 10_000
    return None if ok else "must be a whole number of steps from 1 to 10000 (delay k)"


def probability_below_one(epsilon: float) -> str | None:
    """dropout's epsilon: a probability p in [0, 1)."""
    return None if math.isfinite(epsilon) and 0 <= epsilon < 1 else "must be a probability p with 0 <= p < 1"


def relative_half_width(epsilon: float) -> str | None:
    """environment-*'s epsilon: a relative half-width r in [0, 1)."""
    return None if math.isfinite(epsilon) and 0 <= epsilon < 1 else "must be a relative half-width r with 0 <= r < 1"


def fraction_of_episode(epsilon: float) -> str | None:
    """failure's epsilon: the fraction f in (0, 1] of the nominal episode at which an agent stops."""
    return None if math.isfinite(epsilon) and 0 < epsilon <= 1 else "must be a fraction f with 0 < f <= 1"


# Each check above as JSON Schema keywords of one epsilon, for the OpenAPI document
# (service.openapi_limits): the same domain, stated where a client reads it.
EPSILON_SCHEMAS: dict[Callable[[float], str | None], dict[str, float | str]] = {
    at_least_zero: {"minimum": 0},
    whole_steps: {"type": "integer", "minimum": 1, "maximum": 10_000},
    probability_below_one: {"minimum": 0, "exclusiveMaximum": 1},
    relative_half_width: {"minimum": 0, "exclusiveMaximum": 1},
    fraction_of_episode: {"exclusiveMinimum": 0, "maximum": 1},
}
