"""`critic` (SPEC §6): per observation, the perturbation that minimises the bundle's critic
value of the state that the perturbed action leads to, by projected signed-gradient steps
through the exact step.

The critic V estimates the policy's return from a state (minus the time still to fly, as
the return is -1 per step and a final penalty), so a low V(s') is a state from which the
mission will take long. For a true state s = (p, d) read off the observation and a
candidate x_hat in the ball,

    a = head(pi(x_hat)),   s' = step(s, a):  p' = clamp(p + rho (cos alpha, sin alpha)),
    d' = min(D, d + sum_j integral_0^1 psi_ij(p_j + t (p'_j - p_j)) dt)

is differentiable in x_hat (the harvest integral is the channel's closed form), and we
descend on V(s'), keeping per observation the best iterate (the random start included).
This is one step of look-ahead with the critic as the cost-to-go: the "critic attack" of
Pattanaik et al. (2018), made exact by differentiating through the simulator's own step.

A `lattice` head acts on argmax(o), whose gradient is zero: there the descent follows the
expected value sum_n softmax(o_hat)_n V(step(s, move n)) over the 5^M joint moves (each
V(step(s, move n)) computed once per observation), and the iterates are still kept by the
exact V(step(s, argmax)).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor

from harvest_core.attacks.base import Attack, AttackContext, components_field
from harvest_core.errors import EvaluationError
from harvest_core.policies.bundle import PolicyBundle
from harvest_core.policies.network import PolicyNetwork, lattice_moves, polar_action
from harvest_core.sim.channel import harvest_by_target
from harvest_core.sim.env import BatchedEnv

NO_CRITIC = (
    "attack 'critic' needs a policy bundle with critic tensors (critic.K.weight/bias); this bundle has none (use "
    "'optimal' or 'pgd')"
)


class CriticSettings(BaseModel):
    """Settings of `critic` (the same step schedule as `pgd`)."""

    model_config = ConfigDict(extra="forbid", strict=True)  # JSON types as given: "5" is not 5

    steps: int = Field(10, ge=1, le=200, description="descent steps per observation")
    step_size: float = Field(0.25, gt=0, le=2, allow_inf_nan=False, description="step length as a fraction of epsilon")
    random_start: bool = Field(True, description="start from U[-eps, eps]; False starts at the true observation")
    components: str = components_field()


@dataclass
class CriticAttack:
    network: PolicyNetwork
    env: BatchedEnv
    epsilon: float
    settings: CriticSettings
    mask: Tensor | None = None  # (2M + T,) the components delta may change; None: all
    _sums: dict[str, float] = field(default_factory=lambda: {"clean": 0.0, "final": 0.0, "count": 0.0})

    def value_after(self, obs: Tensor, rho: Tensor, alpha: Tensor) -> Tensor:
        """V(step(s, (rho, alpha))) for the true states s read off obs.  (E, 2M + T), (E, M) x2 -> (E,)"""
        m = self.network.manifest.n_agents
        st = self.env.tensors
        positions = obs[:, : 2 * m].reshape(-1, m, 2)
        collected = obs[:, 2 * m :]
        end = self.env.endpoints(positions, rho, alpha)
        harvest = harvest_by_target(positions, end, st.target_xy, st.bandwidth, st.k, self.env.height)
        following = torch.cat([end.flatten(1), torch.minimum(collected + harvest, st.data)], dim=1)
        return self.network.value(following).to(torch.float64)

    def next_value(self, obs: Tensor, obs_hat: Tensor) -> Tensor:
        """V(step(s, a(x_hat))) for the true states s read off obs.  (E, 2M + T) -> (E,)"""
        rho, alpha = polar_action(
            self.network.mean_output(obs_hat), self.network.manifest.action_head, self.env.rho_max
        )
        return self.value_after(obs, rho, alpha)

    def move_values(self, obs: Tensor) -> Tensor:
        """V(step(s, move n)) for every joint move of the lattice head.  (E, 2M + T) -> (E, 5^M)"""
        rho, alpha = lattice_moves(self.network.manifest.n_agents, torch.float64, obs.device)
        moves = rho.shape[0]
        rows = obs.repeat_interleave(moves, dim=0)
        values = self.value_after(rows, self.env.rho_max * rho.repeat(obs.shape[0], 1), alpha.repeat(obs.shape[0], 1))
        return values.view(obs.shape[0], moves)

    def objective(self, obs: Tensor, obs_hat: Tensor, values: Tensor | None) -> Tensor:
        """What the descent follows: next_value, or for a lattice head (values = move_values)
        its softmax expectation.  -> (E,)"""
        if values is None:
            return self.next_value(obs, obs_hat)
        weights = torch.softmax(self.network.mean_output(obs_hat).to(torch.float64), dim=-1)
        return (weights * values).sum(dim=-1)

    def perturb(self, obs: Tensor, generator: torch.Generator) -> Tensor:
        if self.epsilon == 0.0 or obs.numel() == 0:
            return obs
        eps, step = self.epsilon, self.settings.step_size * self.epsilon
        if self.settings.random_start:
            noise = torch.rand(obs.shape, generator=generator, dtype=obs.dtype, device=obs.device)
            x_adv = obs + self._masked(eps * (2.0 * noise - 1.0))
        else:
            x_adv = obs.clone()
        with torch.no_grad():
            clean_v = self.next_value(obs, obs)
            best, best_v = x_adv, self.next_value(obs, x_adv)
            values = self.move_values(obs) if self.network.manifest.action_head == "lattice" else None
        for _ in range(self.settings.steps):
            with torch.enable_grad():
                x_var = x_adv.detach().requires_grad_(True)
                (grad,) = torch.autograd.grad(self.objective(obs, x_var, values).sum(), x_var)
            # Descent on V, projected onto the L-inf ball around the true observation.
            x_adv = obs + (x_adv - step * self._masked(grad.sign()) - obs).clamp(-eps, eps)
            with torch.no_grad():
                v = self.next_value(obs, x_adv)
            lower = v < best_v
            best = torch.where(lower[:, None], x_adv, best)
            best_v = torch.where(lower, v, best_v)
        self._sums["clean"] += float(clean_v.sum())
        self._sums["final"] += float(best_v.sum())
        self._sums["count"] += float(best_v.numel())
        return best.detach()

    def _masked(self, delta: Tensor) -> Tensor:
        return delta if self.mask is None else delta * self.mask

    def diagnostics(self) -> dict[str, float]:
        # How far the attack pushed the critic's value of the next state below the value
        # the unperturbed action leads to (means over every observation perturbed).
        n = self._sums["count"]
        if n == 0:
            return {}
        return {"next_value_clean_mean": self._sums["clean"] / n, "next_value_mean": self._sums["final"] / n}


def check_bundle(bundle: PolicyBundle, settings: BaseModel) -> None:
    """The critic's tensors (critic.K.weight/bias) must be in the file."""
    if not any(name.startswith("critic.") for name in bundle.tensors):
        raise EvaluationError(NO_CRITIC)


def build(context: AttackContext, settings: BaseModel) -> CriticAttack:
    assert isinstance(settings, CriticSettings)
    if context.network.critic is None:
        raise EvaluationError(NO_CRITIC)
    return CriticAttack(context.network, context.env, float(context.epsilon), settings, context.components)


ATTACK = Attack(
    "critic",
    CriticSettings,
    build,
    check_bundle=check_bundle,
    description="per-observation projected gradient descent on the critic's value of the next state, through the exact "
    "step",
    applies_to="bundles with critic tensors (critic.K.weight/bias), any action head",
)
