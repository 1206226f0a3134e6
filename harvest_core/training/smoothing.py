"""SR²L policy smoothing (Shen et al. 2020; paper Sec. III-B), the training-time regulariser.

An adversary mu_phi(x) = x + eps * tanh(g_phi(x)) proposes, for each visited state, a perturbed
observation inside the L-inf ball of radius eps (raw observation units, as SPEC §6). It is
trained to maximise D(pi(x), pi(mu_phi(x))) against the current actor, and the actor then adds
w * D(pi(x), pi(mu_phi(x))) to its loss, so it learns to act alike on nearby observations.
D is the `displacement` divergence of the attacks (attacks/divergence.py: the squared
distance between mean displacement vectors rho (cos a, sin a), summed over agents, SPEC §6's
default), and mu_phi the `learned` attack's Adversary, trained on its adversary_loss.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from harvest_core.attacks.divergence import DivergenceFn, make_divergence
from harvest_core.attacks.learned import Adversary, adversary_loss
from harvest_core.policies.network import PolicyNetwork
from harvest_core.training.config import SmoothingConfig

__all__ = ["SmoothingConfig", "action_divergence", "adversary_update", "make_adversary", "smoothing_loss"]


def make_adversary(net: PolicyNetwork, epsilon: float, hidden: Sequence[int], generator: torch.Generator) -> Adversary:
    """The evaluation's `learned` adversary (one definition of mu_phi), in float32 like the
    trainer's networks, fed the policy's normalisation."""
    return Adversary.against(net, hidden, "tanh", epsilon, generator, dtype=torch.float32)


def _divergence(net: PolicyNetwork, rho_max: float) -> DivergenceFn:
    return make_divergence(net, "displacement", rho_max)


def action_divergence(
    net: PolicyNetwork, obs: Tensor, perturbed: Tensor, rho_max: float, *, detach_clean: bool
) -> Tensor:
    """Mean over the batch of D(pi(x), pi(x_hat)), D the attacks' `displacement` divergence
    (attacks/divergence.py).  obs, perturbed (B, n) -> ()"""
    clean = net.mean_output(obs)
    if detach_clean:
        clean = clean.detach()
    return _divergence(net, rho_max)(clean, net.mean_output(perturbed)).mean()


def adversary_update(
    adversary: Adversary, optimizer: torch.optim.Optimizer, net: PolicyNetwork, obs: Tensor, rho_max: float, steps: int
) -> float:
    """Gradient ascent of the adversary on D against the current (frozen here) actor, on the
    `learned` attack's loss (adversary_loss). Its schedule is not train_adversary's: one
    ascent step per PPO minibatch, on PPO's states, rather than rounds of its own rollouts.

    Gradients go into the adversary's parameters only (`backward(inputs=...)`), so the actor's
    .grad is left untouched. Returns the divergence after the last step's forward pass."""
    params = list(adversary.parameters())
    divergence = _divergence(net, rho_max)
    last = 0.0
    for _ in range(steps):
        loss = adversary_loss(adversary, net, divergence, obs)
        optimizer.zero_grad(set_to_none=True)
        loss.backward(inputs=params)
        optimizer.step()
        last = -float(loss.detach())
    return last


def smoothing_loss(adversary: Adversary, net: PolicyNetwork, obs: Tensor, rho_max: float) -> Tensor:
    """The actor's regulariser R = E_x D(pi(x), pi(mu_phi(x))); the perturbation is held fixed
    (the adversary is not trained by the actor's step), gradients flow through both actions."""
    with torch.no_grad():
        perturbed = adversary(obs)
    return action_divergence(net, obs, perturbed, rho_max, detach_clean=False)
