"""Certified bound on the action shift (SPEC §6, `certified_action_shift_max`).

For a state x and a budget eps, we bound, over *every* x_hat with |x_hat - x|_inf <= eps,

    max_j || a_j(x_hat) - a_j(x) ||,     a_j = rho_j (cos alpha_j, sin alpha_j),

in three stages: bounds on the network's mean output o over the ball, then on (rho, alpha)
through the action head, then the exact maximum of the displacement gap over that box.

1. Output bounds, two sound methods (the certificate takes the smaller per state):
   - IBP (interval bound propagation): boxes through each affine layer by centre/radius,
     y_c = W c + b, y_r = |W| r, and through the monotone activation by its end points.
   - CROWN-style linear bounds (Zhang et al. 2018; DeepPoly): every neuron's activation is
     enclosed between two parallel lines on its pre-activation interval [l, u],
         k t + b_L <= act(t) <= k t + b_U,   k = (act(u) - act(l)) / (u - l),
     with b_L, b_U the exact min and max of act(t) - k t on [l, u] (attained at l, u, or a
     critical point: t = +-atanh(sqrt(1 - k)) for tanh, the kink 0 for relu). For one-sided
     tanh intervals this is the chord plus the parallel tangent. A linear bound of any
     neuron in terms of the input is then carried backward layer by layer (positive
     coefficients take the upper line, negative ones the lower line) and concretised on the
     input box: sum_i L_i x_i is at most L.c + |L|.r. Each layer's pre-activation bounds are
     computed this way before the next layer is relaxed, and intersected with IBP's.
2. Heads: clip and tanh are monotone, so [o_l, o_u] maps to [rho_l, rho_u] and
   [alpha_l, alpha_u] end point by end point (SPEC §5).
3. Displacement: with the true action (rho0, alpha0) and delta = alpha - alpha0,
       |a - a0|^2 = rho^2 + rho0^2 - 2 rho rho0 cos(delta).
   For fixed rho >= 0 it is largest at the smallest cos on the delta interval (-1 if the
   interval holds an odd multiple of pi), and it is convex in rho, so its maximum over the
   box is at rho_l or rho_u: an exact maximum over the box, hence sound.

The input normalisation z = (x - shift) / scale is folded into the first layer, so the box is
the eps-ball itself. Bounds are computed in float64 and widened by a small slack for the
rounding of a float32 network's own evaluation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from harvest_core.policy import PolicyNetwork, polar_action

# |float32 network output - exact output| is a few ulps of the layer magnitudes; 1e-5
# relative plus absolute is far above that and far below any shift worth reporting.
ROUNDING_SLACK = 1e-5


@dataclass(frozen=True)
class ShiftCertificate:
    """Per-state bounds (S,) on the largest per-agent action shift within the eps-ball."""

    ibp: Tensor
    crown: Tensor

    @property
    def bound(self) -> Tensor:
        return torch.minimum(self.ibp, self.crown)


def affine_layers(network: PolicyNetwork) -> list[tuple[Tensor, Tensor]]:
    """(W, b) of every actor layer in float64, the normalisation folded into the first:
    W0 (x - s) / c + b0 = (W0 / c) x + (b0 - (W0 / c) s)."""
    layers = [(layer.weight.detach().double(), layer.bias.detach().double()) for layer in network.actor]
    w0, b0 = layers[0]
    scale, shift = network.obs_scale.double(), network.obs_shift.double()
    w0 = w0 / scale
    layers[0] = (w0, b0 - w0 @ shift)
    return layers


def _act(name: str, t: Tensor) -> Tensor:
    return torch.tanh(t) if name == "tanh" else torch.relu(t)


def interval_bounds(layers: list[tuple[Tensor, Tensor]], activation: str, lo: Tensor, hi: Tensor) -> list[tuple[Tensor, Tensor]]:
    """IBP: (lower, upper) of every pre-activation y_1..y_L and of the output, (S, n_k) each."""
    bounds = []
    for k, (w, b) in enumerate(layers):
        centre, radius = (hi + lo) / 2, (hi - lo) / 2
        mid, rad = centre @ w.T + b, radius @ w.abs().T
        bounds.append((mid - rad, mid + rad))
        if k < len(layers) - 1:
            lo, hi = _act(activation, mid - rad), _act(activation, mid + rad)
    return bounds


def relaxation(activation: str, lower: Tensor, upper: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Slope k and offsets b_L <= b_U with k t + b_L <= act(t) <= k t + b_U on [lower, upper].

    Sound for *any* slope k, as long as b_L, b_U are the min and max of act(t) - k t over the
    interval: those are attained at the end points or where act'(t) = k, and every such point
    is a candidate below. So k only decides how tight the lines are: the chord's slope, with
    the width floored at 1e-12 so that a (near-)flat interval gives a finite k (there the
    lines are a pair of constants act(l), act(u) up to 1e-12 of slope times the width).
    """
    f_l, f_u = _act(activation, lower), _act(activation, upper)
    k = (f_u - f_l) / (upper - lower).clamp_min(1e-12)
    if activation == "tanh":
        # act'(t) = 1 - tanh(t)^2 = k at t = +-atanh(sqrt(1 - k)) for k in (0, 1] (none for
        # k <= 0; the clamp then gives a harmless far-out point).
        root = torch.atanh(torch.sqrt((1 - k).clamp(0.0, 1.0 - 1e-16)))
        t = torch.stack([lower, upper, root, -root])
    else:
        t = torch.stack([lower, upper, torch.zeros_like(lower)])  # relu's kink
    # A critical point outside the interval is clamped onto it: still a point of [l, u], so
    # its value lies between the true min and max and changes neither. One stacked pass:
    # this runs on a few hundred numbers, where the cost is per operation, not per number.
    t = torch.clamp(t, min=lower, max=upper)
    gaps = _act(activation, t) - k * t
    b_low, b_up = gaps.amin(0), gaps.amax(0)
    slack = 1e-12 * (1 + b_up.abs() + b_low.abs())
    return k, b_low - slack, b_up + slack


def _backward(layers: list[tuple[Tensor, Tensor]], relax: list[tuple[Tensor, Tensor, Tensor]], m: int, centre: Tensor, radius: Tensor) -> tuple[Tensor, Tensor]:
    """Linear (CROWN) bounds of layer m's pre-activation y_{m+1} = W_m h_m + b_m over the input
    box (centre, radius), relax[k] = (slope, mid, half) enclosing the activation of y_{k+1} for
    k < m as slope t + mid +- half.  -> lower, upper (S, n)

    Both relaxation lines share the slope, so the upper bound of y and the upper bound of -y
    (minus the lower bound of y) carry the same coefficients Lambda back to the input and
    differ only in the sign of the offset and radius terms: one pass gives both,
        y in Lambda.c + const_c +- (|Lambda|.r + const_r),
    const_c collecting Lambda.(mid, b) and const_r collecting |Lambda|.half layer by layer.
    """
    lam, const_c = layers[m]  # W_m is the same for every state until the first slope
    const_r: Tensor | float = 0.0
    for k in range(m - 1, -1, -1):
        slope, mid, half = relax[k]
        wk, bk = layers[k]
        if lam.dim() == 2:
            # Lambda diag(slope) W_k as Lambda (diag(slope) W_k): the state-dependent factor
            # is the small (S, n_k+1, n_k) one, not (S, n, n_k+1).
            const_c = const_c + (mid + slope * bk) @ lam.T
            const_r = const_r + half @ lam.abs().T
            lam = lam @ (slope[..., None] * wk)
        else:
            const_c = const_c + (lam @ (mid + slope * bk)[..., None]).squeeze(-1)
            const_r = const_r + (lam.abs() @ half[..., None]).squeeze(-1)
            lam = (lam * slope[:, None, :]) @ wk
    if lam.dim() == 2:  # m == 0: the affine layer itself, exact
        lam = lam.expand(centre.shape[0], -1, -1)
    mid_out = const_c + (lam @ centre[..., None]).squeeze(-1)
    rad_out = const_r + (lam.abs() @ radius[..., None]).squeeze(-1)
    return mid_out - rad_out, mid_out + rad_out


def linear_bounds(layers: list[tuple[Tensor, Tensor]], activation: str, lo: Tensor, hi: Tensor, ibp: list[tuple[Tensor, Tensor]]) -> tuple[Tensor, Tensor]:
    """CROWN-style bounds of the output, layer by layer (each intersected with IBP's)."""
    centre, radius = (hi + lo) / 2, (hi - lo) / 2
    relax: list[tuple[Tensor, Tensor, Tensor]] = []
    for m in range(len(layers)):
        lower, upper = _backward(layers, relax, m, centre, radius) if m > 0 else ibp[0]
        lower, upper = torch.maximum(lower, ibp[m][0]), torch.minimum(upper, ibp[m][1])
        if m == len(layers) - 1:
            return lower, upper
        slope, b_low, b_up = relaxation(activation, lower, upper)
        relax.append((slope, (b_up + b_low) / 2, (b_up - b_low) / 2))
    raise AssertionError("unreachable")


def _min_cos(lo: Tensor, hi: Tensor) -> Tensor:
    """min of cos on [lo, hi] (elementwise): -1 when an odd multiple of pi lies inside."""
    k = torch.ceil((lo - math.pi) / (2 * math.pi))
    holds_pi = (math.pi + 2 * math.pi * k <= hi) | (hi - lo >= 2 * math.pi)
    return torch.where(holds_pi, -torch.ones_like(lo), torch.minimum(torch.cos(lo), torch.cos(hi)))


def max_displacement_gap(out_lo: Tensor, out_hi: Tensor, clean_out: Tensor, action_head: str, rho_max: float) -> Tensor:
    """Exact max over the output box of max_j |a_j - a_j(clean)|.  (S, 2M) x3 -> (S,)"""
    rho_l, alpha_l = polar_action(out_lo, action_head, rho_max)
    rho_u, alpha_u = polar_action(out_hi, action_head, rho_max)
    rho0, alpha0 = polar_action(clean_out, action_head, rho_max)
    c_min = _min_cos(alpha_l - alpha0, alpha_u - alpha0)
    gaps = [(r * r + rho0 * rho0 - 2 * r * rho0 * c_min).clamp_min(0.0).sqrt() for r in (rho_l, rho_u)]
    return torch.maximum(*gaps).amax(dim=-1)


def certify_action_shift(network: PolicyNetwork, states: Tensor, epsilon: float, rho_max: float) -> ShiftCertificate:
    """IBP and CROWN-style certificates of the action shift at each state (S, 2M + T)."""
    x = states.double()
    if epsilon == 0.0 or x.shape[0] == 0:
        zero = torch.zeros(x.shape[0], dtype=torch.float64)
        return ShiftCertificate(zero, zero)
    layers = affine_layers(network)
    activation = network.manifest.activation
    lo, hi = x - epsilon, x + epsilon
    with torch.no_grad():
        ibp = interval_bounds(layers, activation, lo, hi)
        crown = linear_bounds(layers, activation, lo, hi, ibp)
        clean = network.mean_output(states.to(network.obs_shift.dtype)).double()
        head = network.manifest.action_head

        # IBP's and CROWN's boxes in one pass through the heads (rows 0..S-1 and S..2S-1).
        low = torch.cat([ibp[-1][0], crown[0]])
        up = torch.cat([ibp[-1][1], crown[1]])
        both = torch.cat([clean, clean])
        slack = ROUNDING_SLACK * (1 + torch.maximum(low.abs(), up.abs()))
        # The clean output is itself rounded: the box must hold it and the perturbed ones.
        low, up = torch.minimum(low - slack, both), torch.maximum(up + slack, both)
        gap_ibp, gap_crown = max_displacement_gap(low, up, both, head, rho_max).split(x.shape[0])
        return ShiftCertificate(gap_ibp, gap_crown)


__all__ = ["ShiftCertificate", "affine_layers", "certify_action_shift", "interval_bounds", "linear_bounds", "max_displacement_gap", "relaxation"]
