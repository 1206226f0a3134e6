"""SR²L policy smoothing (Shen et al. 2020; paper Sec. III-B), the training-time regulariser.

An adversary mu_phi(x) = x + eps * tanh(g_phi(x)) proposes, for each visited state, a perturbed
observation inside the L-inf ball of radius eps (raw observation units, as SPEC §6). It is
trained to maximise D(pi(x), pi(mu_phi(x))) against the current actor, and the actor then adds
w * D(pi(x), pi(mu_phi(x))) to its loss, so it learns to act alike on nearby observations.
D is the squared distance between mean displacement vectors rho (cos a, sin a), summed over
agents (SPEC §6's default divergence).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from harvest_core.perturbations.learned import Adversary
from harvest_core.policy import PolicyNetwork, displacement


@dataclass(frozen=True)
class SmoothingConfig:
    """epsilon: radius of the perturbation ball used in training (paper: 0.05).
    coef: weight of the divergence in the actor loss.
    adversary_lr / adversary_steps: Adam step size and ascent steps per PPO minibatch.
    hidden: adversary MLP widths."""

    epsilon: float = 0.05
    coef: float = 5.0
    adversary_lr: float = 1e-3
    adversary_steps: int = 1
    hidden: tuple[int, ...] = (64, 64)


def make_adversary(net: PolicyNetwork, epsilon: float, hidden: Sequence[int], generator: torch.Generator) -> Adversary:
    """The evaluation's `learned` adversary (one definition of mu_phi), in float32 like the
    trainer's networks, fed the policy's normalisation."""
    return Adversary(net.manifest.obs_dim, hidden, "tanh", epsilon, net.obs_shift, net.obs_scale, generator, dtype=torch.float32)


def action_divergence(net: PolicyNetwork, obs: Tensor, perturbed: Tensor, rho_max: float, *, detach_clean: bool) -> Tensor:
    """Mean over the batch of sum_j ||disp_j(x) - disp_j(x_hat)||^2.  obs, perturbed (B, n) -> ()"""
    head = net.manifest.action_head
    clean = displacement(net.mean_output(obs), head, rho_max)
    if detach_clean:
        clean = clean.detach()
    moved = displacement(net.mean_output(perturbed), head, rho_max)
    return ((clean - moved) ** 2).sum(dim=(-2, -1)).mean()


def adversary_update(adversary: Adversary, optimizer: torch.optim.Optimizer, net: PolicyNetwork, obs: Tensor, rho_max: float, steps: int) -> float:
    """Gradient ascent of the adversary on D against the current (frozen here) actor.

    Gradients go into the adversary's parameters only (`backward(inputs=...)`), so the actor's
    .grad is left untouched. Returns the divergence after the last step's forward pass."""
    params = list(adversary.parameters())
    last = 0.0
    for _ in range(steps):
        div = action_divergence(net, obs, adversary(obs), rho_max, detach_clean=True)
        optimizer.zero_grad(set_to_none=True)
        (-div).backward(inputs=params)
        optimizer.step()
        last = float(div.detach())
    return last


def smoothing_loss(adversary: Adversary, net: PolicyNetwork, obs: Tensor, rho_max: float) -> Tensor:
    """The actor's regulariser R = E_x D(pi(x), pi(mu_phi(x))); the perturbation is held fixed
    (the adversary is not trained by the actor's step), gradients flow through both actions."""
    with torch.no_grad():
        perturbed = adversary(obs)
    return action_divergence(net, obs, perturbed, rho_max, detach_clean=False)
