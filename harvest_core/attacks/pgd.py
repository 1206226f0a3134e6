"""`pgd` (SPEC §6): per observation, projected signed-gradient ascent on the divergence D
between the policy's action for the true state and for the perturbed one, in the L-inf ball
of radius epsilon, from a uniform random start (defaults: 10 steps of 0.25 epsilon).

All episodes are attacked at once: D is computed per observation and summed, and since the
observations do not interact, the gradient of the sum with respect to one observation is the
gradient of that observation's own D. The attack returns, per observation, the best point
it visited (the random start included): ascent on a non-concave D can overshoot, and the
budget is the same for every iterate, so keeping the best can only make the attack stronger.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor

from harvest_core.attacks.base import Attack, AttackContext, components_field
from harvest_core.attacks.divergence import (
    DIVERGENCE_APPLIES,
    DivergenceFn,
    DivergenceKind,
    divergence_check,
    make_divergence,
)
from harvest_core.policies.network import PolicyNetwork


class PgdSettings(BaseModel):
    """Settings of `pgd`; the defaults are SPEC §6's."""

    model_config = ConfigDict(extra="forbid", strict=True)  # JSON types as given: "5" is not 5

    steps: int = Field(10, ge=1, le=200, description="ascent steps per observation")
    step_size: float = Field(0.25, gt=0, le=2, allow_inf_nan=False, description="step length as a fraction of epsilon")
    random_start: bool = Field(True, description="start from U[-eps, eps]; False starts at the true observation")
    divergence: DivergenceKind = Field(
        "displacement", description="D to maximise: displacement, kl (needs log_std) or softmax (lattice heads)"
    )
    components: str = components_field()


@dataclass
class ProjectedGradientAttack:
    network: PolicyNetwork
    divergence: DivergenceFn
    epsilon: float
    settings: PgdSettings
    mask: Tensor | None = None  # (2M + T,) the components delta may change; None: all
    # Running sums over every observation perturbed, for diagnostics().
    _sums: dict[str, float] = field(default_factory=lambda: {"start": 0.0, "final": 0.0, "count": 0.0})

    def perturb(self, obs: Tensor, generator: torch.Generator) -> Tensor:
        if self.epsilon == 0.0 or obs.numel() == 0:
            return obs
        eps, alpha = self.epsilon, self.settings.step_size * self.epsilon
        with torch.no_grad():
            clean = self.network.mean_output(obs)
        if self.settings.random_start:
            noise = torch.rand(obs.shape, generator=generator, dtype=obs.dtype, device=obs.device)
            x_adv = obs + self._masked(eps * (2.0 * noise - 1.0))
        else:
            # At delta = 0, D is at its minimum and its gradient is 0 (D is a squared
            # distance): sign ascent would not move. Only useful with a smooth non-zero
            # gradient, e.g. a clipped rho; kept as an explicit, non-default choice.
            x_adv = obs.clone()
        best, best_d = x_adv, self._divergence(clean, x_adv)
        start_d = best_d
        for _ in range(self.settings.steps):
            with torch.enable_grad():
                x_var = x_adv.detach().requires_grad_(True)
                d = self.divergence(clean, self.network.mean_output(x_var))
                (grad,) = torch.autograd.grad(d.sum(), x_var)
            # Project onto the ball around the true observation (L-inf: clamp each component).
            x_adv = obs + (x_adv + alpha * self._masked(grad.sign()) - obs).clamp(-eps, eps)
            d_new = self._divergence(clean, x_adv)
            better = d_new > best_d
            best = torch.where(better[..., None], x_adv, best)
            best_d = torch.where(better, d_new, best_d)
        self._sums["start"] += float(start_d.sum())
        self._sums["final"] += float(best_d.sum())
        self._sums["count"] += float(best_d.numel())
        return best.detach()

    def _masked(self, delta: Tensor) -> Tensor:
        return delta if self.mask is None else delta * self.mask

    def _divergence(self, clean: Tensor, x_hat: Tensor) -> Tensor:
        with torch.no_grad():
            return self.divergence(clean, self.network.mean_output(x_hat))

    def diagnostics(self) -> dict[str, float]:
        # Over every observation the evaluator passed (live episodes only): how much the
        # ascent gained over its random start, which is itself a uniform perturbation.
        n = self._sums["count"]
        if n == 0:
            return {}
        return {"divergence_start_mean": self._sums["start"] / n, "divergence_mean": self._sums["final"] / n}


def build(context: AttackContext, settings: BaseModel) -> ProjectedGradientAttack:
    assert isinstance(settings, PgdSettings)
    divergence = make_divergence(context.network, settings.divergence, context.rho_max)
    return ProjectedGradientAttack(context.network, divergence, float(context.epsilon), settings, context.components)


ATTACK = Attack(
    "pgd",
    PgdSettings,
    build,
    description="per-observation projected signed-gradient ascent on the action divergence (maximal action difference)",
    check_bundle=divergence_check("pgd"),
    applies_to=DIVERGENCE_APPLIES,
)
