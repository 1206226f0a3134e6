"""The divergence D(pi(x), pi(x_hat)) that the adversarial attacks maximise (SPEC §6) and
that SR²L smoothing (training/smoothing.py) minimises in training: both call `make_divergence`,
so the two sides share one definition.

- `displacement` (default): squared Euclidean distance between the mean displacement
  vectors rho (cos alpha, sin alpha) of all agents. It lives in the space where the agents
  actually move, so it is comparable across action heads and is what `action_shift_mean`
  (the evaluator's mean per-agent distance) summarises.
- `kl`: KL(N(o, s^2) || N(o_hat, s^2)) of the policy's diagonal Gaussians over the raw
  mean output o, with s = exp(log_std). The bundle's log_std is state independent, so the
  two Gaussians share s and the KL reduces to sum_k (o_k - o_hat_k)^2 / (2 s_k^2), which is
  also symmetric. Only bundles that carry `log_std` have a Gaussian to compare.

Every function returns one value per observation (leading batch shape kept), so the
attacks can sum them for a batched gradient without mixing observations.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import torch
from pydantic import BaseModel
from torch import Tensor

from harvest_core.errors import EvaluationError
from harvest_core.policies.bundle import PolicyBundle
from harvest_core.policies.network import PolicyNetwork, displacement

DivergenceKind = Literal["displacement", "kl"]
# (mean output for x, mean output for x_hat), both (..., 2M) -> (...,)
DivergenceFn = Callable[[Tensor, Tensor], Tensor]


def displacement_divergence(clean_out: Tensor, adv_out: Tensor, action_head: str, rho_max: float) -> Tensor:
    """sum_j |disp_j(o) - disp_j(o_hat)|^2.  (..., 2M), (..., 2M) -> (...,)"""
    gap = displacement(adv_out, action_head, rho_max) - displacement(clean_out, action_head, rho_max)
    return gap.square().sum(dim=(-2, -1))


def gaussian_kl(clean_out: Tensor, adv_out: Tensor, log_std: Tensor) -> Tensor:
    """KL of two diagonal Gaussians with the same std exp(log_std).  -> (...,)"""
    inv_var = torch.exp(-2.0 * log_std)
    return 0.5 * ((adv_out - clean_out).square() * inv_var).sum(dim=-1)


def make_divergence(network: PolicyNetwork, kind: str, rho_max: float) -> DivergenceFn:
    """D for this policy on a scenario with this rho_max (rho_max belongs to the scenario,
    not the bundle). Raises EvaluationError (one line) for `kl` on a policy without log_std
    or for an unknown kind."""
    if kind == "displacement":
        head = network.manifest.action_head
        return lambda clean, adv: displacement_divergence(clean, adv, head, float(rho_max))
    if kind == "kl":
        if network.log_std is None:
            raise EvaluationError(
                "divergence 'kl' needs a policy bundle with a log_std tensor; this one has none (use "
                "divergence 'displacement')"
            )
        # Detached: the attacks treat the policy as frozen, and a smoothing term should not
        # move the exploration std through the regulariser either.
        log_std = network.log_std.detach()
        return lambda clean, adv: gaussian_kl(clean, adv, log_std)
    raise EvaluationError(f"unknown divergence {kind!r}; known: displacement, kl")


def kl_needs_log_std(attack: str) -> Callable[[PolicyBundle, BaseModel], None]:
    """The check_bundle of an attack with a `divergence` setting: "kl" needs the Gaussians'
    spread, which only a policy file with log_std has."""

    def check_bundle(bundle: PolicyBundle, settings: BaseModel) -> None:
        if getattr(settings, "divergence", None) == "kl" and "log_std" not in bundle.tensors:
            raise EvaluationError(
                f"attack {attack!r}: divergence 'kl' needs a policy with log_std; this bundle has none (use "
                "'displacement')"
            )

    return check_bundle
