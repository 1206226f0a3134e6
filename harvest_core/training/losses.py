"""PPO's clipped objectives (Schulman et al. 2017; as in CleanRL's ppo_continuous_action.py),
as pure functions of tensors so they can be tested by hand."""

from __future__ import annotations

import math

import torch
from torch import Tensor

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def gaussian_log_prob(actions: Tensor, mean: Tensor, log_std: Tensor) -> Tensor:
    """Sum over action dims of log N(a; mean, exp(log_std)^2).  (..., A) -> (...)"""
    z = (actions - mean) * torch.exp(-log_std)
    return (-0.5 * z * z - log_std - _LOG_SQRT_2PI).sum(-1)


def gaussian_entropy(log_std: Tensor) -> Tensor:
    """Entropy of a diagonal Gaussian (state-independent std): sum(log_std + 0.5 log(2 pi e))."""
    return (log_std + 0.5 + _LOG_SQRT_2PI).sum(-1)


def normalize_advantages(adv: Tensor, eps: float = 1e-8) -> Tensor:
    """Zero mean, unit std (ddof 1, as torch.std) within a minibatch."""
    if adv.numel() < 2:
        return adv - adv.mean()
    return (adv - adv.mean()) / (adv.std() + eps)


def policy_loss(
    new_log_prob: Tensor, old_log_prob: Tensor, advantages: Tensor, clip_coef: float
) -> tuple[Tensor, Tensor, Tensor]:
    """Clipped surrogate, to minimise: mean(max(-A r, -A clip(r, 1-c, 1+c))).

    Returns (loss, approx_kl, clip_fraction); approx_kl is the low-variance estimator
    mean((r - 1) - log r) used for monitoring.
    """
    log_ratio = new_log_prob - old_log_prob
    ratio = torch.exp(log_ratio)
    unclipped = -advantages * ratio
    clipped = -advantages * ratio.clamp(1 - clip_coef, 1 + clip_coef)
    loss = torch.maximum(unclipped, clipped).mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1) - log_ratio).mean()
        clip_frac = ((ratio - 1).abs() > clip_coef).to(ratio.dtype).mean()
    return loss, approx_kl, clip_frac


def value_loss(new_values: Tensor, old_values: Tensor, returns: Tensor, clip_coef: float | None) -> Tensor:
    """0.5 * mean squared error; with clip_coef, the pessimistic clipped variant (CleanRL's
    clip_vloss), which keeps one update from moving V far from what generated the rollout."""
    unclipped = (new_values - returns) ** 2
    if clip_coef is None:
        return 0.5 * unclipped.mean()
    clipped_v = old_values + (new_values - old_values).clamp(-clip_coef, clip_coef)
    return 0.5 * torch.maximum(unclipped, (clipped_v - returns) ** 2).mean()


def rho_bound_loss(output: Tensor, rho_max: float) -> Tensor:
    """Squared excess of polar_clip's rho outputs beyond [0, rho_max], summed over agents and
    averaged over rows.  output (..., 2M) -> ()

    polar_clip clamps the sampled rho, so where the mean rho output is far above rho_max every
    sample flies at full speed and slowing down has no policy gradient at all; this pulls the
    mean back to the edge, where the Gaussian's samples straddle it. Free for the deterministic
    policy while the mean stays above rho_max (the clamped action does not change).

    >>> rho_bound_loss(torch.tensor([[1.5, 0.3, -0.5, 2.0]]), 1.0)
    tensor(0.5000)
    """
    rho = output[..., 0::2]
    excess = (rho - rho_max).clamp(min=0.0) + (-rho).clamp(min=0.0)
    return (excess * excess).sum(-1).mean()
