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
- `softmax` (the `lattice` head only): KL(softmax(o) || softmax(o_hat)) between the
  categorical distributions over the 5^M joint moves that the outputs (Q-values or logits)
  define at temperature 1.

The lattice head acts on argmax(o), which is piecewise constant: its displacement has a zero
gradient almost everywhere, so gradient attacks could not move. For that head, `displacement`
is therefore taken between the *expected* displacements under softmax(o) and softmax(o_hat)
(the usual relaxation of an argmax), which is smooth and, once softmax(o) is peaked, is the
displacement of the chosen move; the evaluator reports how often the argmax itself flipped.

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
from harvest_core.policies.network import PolicyNetwork, displacement, lattice_agents, lattice_moves, polar_displacement

DivergenceKind = Literal["displacement", "kl", "softmax"]
# (mean output for x, mean output for x_hat), both (..., 2M) -> (...,)
DivergenceFn = Callable[[Tensor, Tensor], Tensor]


def smooth_displacement(output: Tensor, action_head: str, rho_max: float) -> Tensor:
    """The displacement the divergence compares: the head's own, or for `lattice` the expected
    one under softmax(o).  output (..., 2M) or (..., 5^M) -> (..., M, 2)"""
    if action_head != "lattice":
        return displacement(output, action_head, rho_max)
    rho, alpha = lattice_moves(lattice_agents(output), output.dtype, output.device)
    moves = polar_displacement(rho_max * rho, alpha)  # (5^M, M, 2)
    return torch.einsum("...n,nmk->...mk", torch.softmax(output, dim=-1), moves)


def displacement_divergence(clean_out: Tensor, adv_out: Tensor, action_head: str, rho_max: float) -> Tensor:
    """sum_j |disp_j(o) - disp_j(o_hat)|^2.  (..., 2M), (..., 2M) -> (...,)"""
    gap = smooth_displacement(adv_out, action_head, rho_max) - smooth_displacement(clean_out, action_head, rho_max)
    return gap.square().sum(dim=(-2, -1))


def softmax_kl(clean_out: Tensor, adv_out: Tensor) -> Tensor:
    """KL(softmax(o) || softmax(o_hat)) over the last axis.  (..., n), (..., n) -> (...,)"""
    log_p, log_q = torch.log_softmax(clean_out, dim=-1), torch.log_softmax(adv_out, dim=-1)
    return (log_p.exp() * (log_p - log_q)).sum(dim=-1)


def divergence_refusal(action_head: str, has_log_std: bool, kind: str) -> str | None:
    """Why divergence `kind` cannot be used with such a bundle (one line), or None."""
    if kind == "kl" and not has_log_std:
        hint = "'softmax' or 'displacement'" if action_head == "lattice" else "'displacement'"
        return f"divergence 'kl' needs a policy bundle with a log_std tensor; this one has none (use {hint})"
    if kind == "softmax" and action_head != "lattice":
        return (
            f"divergence 'softmax' compares distributions over joint moves: it needs action_head 'lattice', this "
            f"bundle's is {action_head!r} (use 'displacement')"
        )
    return None


def gaussian_kl(clean_out: Tensor, adv_out: Tensor, log_std: Tensor) -> Tensor:
    """KL of two diagonal Gaussians with the same std exp(log_std).  -> (...,)"""
    inv_var = torch.exp(-2.0 * log_std)
    return 0.5 * ((adv_out - clean_out).square() * inv_var).sum(dim=-1)


DIVERGENCE_APPLIES = (
    "every policy bundle (divergence 'kl': bundles with log_std; 'softmax': lattice bundles; 'displacement' on a "
    "lattice head: between the softmax-expected moves)"
)


def make_divergence(network: PolicyNetwork, kind: str, rho_max: float) -> DivergenceFn:
    """D for this policy on a scenario with this rho_max (rho_max belongs to the scenario,
    not the bundle). Raises EvaluationError (one line) for `kl` on a policy without log_std
    or for an unknown kind."""
    head = network.manifest.action_head
    refusal = divergence_refusal(head, network.log_std is not None, kind)
    if refusal is not None:
        raise EvaluationError(refusal)
    if kind == "displacement":
        return lambda clean, adv: displacement_divergence(clean, adv, head, float(rho_max))
    if kind == "softmax":
        return softmax_kl
    if kind == "kl":
        assert network.log_std is not None
        # Detached: the attacks treat the policy as frozen, and a smoothing term should not
        # move the exploration std through the regulariser either.
        log_std = network.log_std.detach()
        return lambda clean, adv: gaussian_kl(clean, adv, log_std)
    raise EvaluationError(f"unknown divergence {kind!r}; known: displacement, kl, softmax")


def divergence_check(attack: str) -> Callable[[PolicyBundle, BaseModel], None]:
    """The check_bundle of an attack with a `divergence` setting: "kl" needs the Gaussians'
    spread, which only a policy file with log_std has; "softmax" a lattice head's outputs."""

    def check_bundle(bundle: PolicyBundle, settings: BaseModel) -> None:
        kind = getattr(settings, "divergence", "displacement")
        refusal = divergence_refusal(bundle.manifest.action_head, "log_std" in bundle.tensors, kind)
        if refusal is not None:
            raise EvaluationError(f"attack {attack!r}: {refusal}")

    return check_bundle
