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

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from harvest_core.policies.network import PolicyNetwork, polar_action

# |float32 network output - exact output| is a few ulps of the layer magnitudes; 1e-5
# relative plus absolute is far above that and far below any shift worth reporting.
ROUNDING_SLACK = 1e-5


def as_array(t: Tensor) -> NDArray[np.float64]:
    return t.detach().to(torch.float64).cpu().numpy()


@dataclass(frozen=True)
class ShiftCertificate:
    """Per-state bounds (S,) on the largest per-agent action shift within the eps-ball."""

    ibp: Tensor
    crown: Tensor

    @property
    def bound(self) -> Tensor:
        return torch.minimum(self.ibp, self.crown)


def folded_layers(network: PolicyNetwork) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
    layers = [(as_array(layer.weight), as_array(layer.bias)) for layer in network.actor]
    w0, b0 = layers[0]
    w0 = w0 / as_array(network.obs_scale)
    layers[0] = (w0, b0 - w0 @ as_array(network.obs_shift))
    return layers


def affine_layers(network: PolicyNetwork) -> list[tuple[Tensor, Tensor]]:
    """(W, b) of every actor layer in float64, the normalisation folded into the first:
    W0 (x - s) / c + b0 = (W0 / c) x + (b0 - (W0 / c) s)."""
    return [(torch.from_numpy(w), torch.from_numpy(b)) for w, b in folded_layers(network)]


# The bound rules below run in numpy, float64: they act on a few hundred numbers, where the
# cost is per operation, and a numpy operation costs a third of a torch one (measured: 0.34
# against 0.57 ms for IBP and CROWN on a nominal trajectory). The public functions take and
# return torch tensors; the heads (polar_action, one definition in policy.py) stay in torch.
Array = NDArray[np.float64]
Layers = list[tuple[Array, Array]]


def _np_layers(layers: list[tuple[Tensor, Tensor]]) -> Layers:
    return [(as_array(w), as_array(b)) for w, b in layers]


def _act(name: str, t: Array) -> Array:
    return np.tanh(t) if name == "tanh" else np.maximum(t, 0.0)


def interval_of_layers(layers: Layers, activation: str, lo: Array, hi: Array) -> list[tuple[Array, Array]]:
    bounds = []
    for k, (w, b) in enumerate(layers):
        centre, radius = (hi + lo) / 2, (hi - lo) / 2
        mid, rad = centre @ w.T + b, radius @ np.abs(w).T
        bounds.append((mid - rad, mid + rad))
        if k < len(layers) - 1:
            lo, hi = _act(activation, mid - rad), _act(activation, mid + rad)
    return bounds


def interval_bounds(
    layers: list[tuple[Tensor, Tensor]], activation: str, lo: Tensor, hi: Tensor
) -> list[tuple[Tensor, Tensor]]:
    """IBP: (lower, upper) of every pre-activation y_1..y_L and of the output, (S, n_k) each."""
    return [
        (torch.from_numpy(a), torch.from_numpy(b))
        for a, b in interval_of_layers(_np_layers(layers), activation, as_array(lo), as_array(hi))
    ]


def activation_relaxation(activation: str, lower: Array, upper: Array) -> tuple[Array, Array, Array]:
    f_l, f_u = _act(activation, lower), _act(activation, upper)
    k = (f_u - f_l) / np.maximum(upper - lower, 1e-12)
    if activation == "tanh":
        # act'(t) = 1 - tanh(t)^2 = k at t = +-atanh(sqrt(1 - k)) for k in (0, 1] (none for
        # k <= 0; the clip then gives a harmless far-out point).
        root = np.arctanh(np.sqrt(np.clip(1 - k, 0.0, 1.0 - 1e-16)))
        t = np.stack([lower, upper, root, -root])
    else:
        t = np.stack([lower, upper, np.zeros_like(lower)])  # relu's kink
    # A critical point outside the interval is clipped onto it: still a point of [l, u], so
    # its value lies between the true min and max and changes neither. One stacked pass.
    t = np.clip(t, lower, upper)
    gaps = _act(activation, t) - k * t
    b_low, b_up = gaps.min(axis=0), gaps.max(axis=0)
    slack = 1e-12 * (1 + np.abs(b_up) + np.abs(b_low))
    return k, b_low - slack, b_up + slack


def relaxation(activation: str, lower: Tensor, upper: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Slope k and offsets b_L <= b_U with k t + b_L <= act(t) <= k t + b_U on [lower, upper].

    Sound for *any* slope k, as long as b_L, b_U are the min and max of act(t) - k t over the
    interval: those are attained at the end points or where act'(t) = k, and every such point
    is a candidate. So k only decides how tight the lines are: the chord's slope, with the
    width floored at 1e-12 so that a (near-)flat interval gives a finite k (there the lines
    are a pair of constants act(l), act(u) up to 1e-12 of slope times the width).
    """
    k, b_low, b_up = activation_relaxation(activation, as_array(lower), as_array(upper))
    return torch.from_numpy(k), torch.from_numpy(b_low), torch.from_numpy(b_up)


def backward_bounds(
    layers: Layers, relax: list[tuple[Array, Array, Array]], m: int, centre: Array, radius: Array
) -> tuple[Array, Array]:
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
    const_r: Array | float = 0.0
    for k in range(m - 1, -1, -1):
        slope, mid, half = relax[k]
        wk, bk = layers[k]
        if lam.ndim == 2:
            # Lambda diag(slope) W_k as Lambda (diag(slope) W_k): the state-dependent factor
            # is the small (S, n_k+1, n_k) one, not (S, n, n_k+1).
            const_c = const_c + (mid + slope * bk) @ lam.T
            const_r = const_r + half @ np.abs(lam).T
            lam = lam @ (slope[..., None] * wk)
        else:
            const_c = const_c + (lam @ (mid + slope * bk)[..., None])[..., 0]
            const_r = const_r + (np.abs(lam) @ half[..., None])[..., 0]
            lam = (lam * slope[:, None, :]) @ wk
    if lam.ndim == 2:  # m == 0: the affine layer itself, exact
        lam = np.broadcast_to(lam, (centre.shape[0], *lam.shape))
    mid_out = const_c + (lam @ centre[..., None])[..., 0]
    rad_out = const_r + (np.abs(lam) @ radius[..., None])[..., 0]
    return mid_out - rad_out, mid_out + rad_out


def relaxations(
    layers: Layers, activation: str, centre: Array, radius: Array, ibp: list[tuple[Array, Array]]
) -> list[tuple[Array, Array, Array]]:
    """The linear enclosure (slope, mid, half) of every hidden activation, layer by layer, each
    from CROWN bounds of its pre-activation intersected with IBP's."""
    relax: list[tuple[Array, Array, Array]] = []
    for m in range(len(layers) - 1):
        lower, upper = backward_bounds(layers, relax, m, centre, radius) if m > 0 else ibp[0]
        lower, upper = np.maximum(lower, ibp[m][0]), np.minimum(upper, ibp[m][1])
        slope, b_low, b_up = activation_relaxation(activation, lower, upper)
        relax.append((slope, (b_up + b_low) / 2, (b_up - b_low) / 2))
    return relax


def _linear(
    layers: Layers, activation: str, lo: Array, hi: Array, ibp: list[tuple[Array, Array]]
) -> tuple[Array, Array]:
    centre, radius = (hi + lo) / 2, (hi - lo) / 2
    relax = relaxations(layers, activation, centre, radius, ibp)
    m = len(layers) - 1
    lower, upper = backward_bounds(layers, relax, m, centre, radius) if m > 0 else ibp[0]
    return np.maximum(lower, ibp[m][0]), np.minimum(upper, ibp[m][1])


def linear_bounds(
    layers: list[tuple[Tensor, Tensor]], activation: str, lo: Tensor, hi: Tensor, ibp: list[tuple[Tensor, Tensor]]
) -> tuple[Tensor, Tensor]:
    """CROWN-style bounds of the output, layer by layer (each intersected with IBP's)."""
    lower, upper = _linear(
        _np_layers(layers), activation, as_array(lo), as_array(hi), [(as_array(a), as_array(b)) for a, b in ibp]
    )
    return torch.from_numpy(lower), torch.from_numpy(upper)


def _min_cos(lo: Array, hi: Array) -> Array:
    """min of cos on [lo, hi] (elementwise): -1 when an odd multiple of pi lies inside."""
    k = np.ceil((lo - math.pi) / (2 * math.pi))
    holds_pi = (math.pi + 2 * math.pi * k <= hi) | (hi - lo >= 2 * math.pi)
    return np.where(holds_pi, -1.0, np.minimum(np.cos(lo), np.cos(hi)))


def max_displacement_gap(out_lo: Tensor, out_hi: Tensor, clean_out: Tensor, action_head: str, rho_max: float) -> Tensor:
    """Exact max over the output box of max_j |a_j - a_j(clean)|.  (S, 2M) x3 -> (S,)"""
    # The head is policy.py's (one definition), applied to the three at once.
    rho, alpha = (as_array(t) for t in polar_action(torch.stack([out_lo, out_hi, clean_out]), action_head, rho_max))
    rho0, alpha0 = rho[2], alpha[2]
    c_min = _min_cos(alpha[0] - alpha0, alpha[1] - alpha0)
    gaps = [np.sqrt(np.maximum(r * r + rho0 * rho0 - 2 * r * rho0 * c_min, 0.0)) for r in (rho[0], rho[1])]
    return torch.from_numpy(np.maximum(*gaps).max(axis=-1))


def certify_action_shift(network: PolicyNetwork, states: Tensor, epsilon: float, rho_max: float) -> ShiftCertificate:
    """IBP and CROWN-style certificates of the action shift at each state (S, 2M + T); for a
    lattice head, through the moves its argmax can reach (verify/argmax.py)."""
    x = states.double()
    if epsilon == 0.0 or x.shape[0] == 0:
        zero = torch.zeros(x.shape[0], dtype=torch.float64)
        return ShiftCertificate(zero, zero)
    if network.manifest.action_head == "lattice":
        from harvest_core.verify.argmax import lattice_shift_certificate

        return lattice_shift_certificate(network, states, epsilon, rho_max)
    layers = folded_layers(network)
    activation = network.manifest.activation
    centre = as_array(x)
    lo, hi = centre - epsilon, centre + epsilon
    ibp = interval_of_layers(layers, activation, lo, hi)
    crown = _linear(layers, activation, lo, hi, ibp)
    with torch.no_grad():
        clean = as_array(network.mean_output(states.to(network.obs_shift.dtype)))
    # IBP's and CROWN's boxes in one pass through the heads (rows 0..S-1 and S..2S-1).
    low, up = np.concatenate([ibp[-1][0], crown[0]]), np.concatenate([ibp[-1][1], crown[1]])
    both = np.concatenate([clean, clean])
    slack = ROUNDING_SLACK * (1 + np.maximum(np.abs(low), np.abs(up)))
    # The clean output is itself rounded: the box must hold it and the perturbed ones.
    low, up = np.minimum(low - slack, both), np.maximum(up + slack, both)
    gap = max_displacement_gap(
        torch.from_numpy(low), torch.from_numpy(up), torch.from_numpy(both), network.manifest.action_head, rho_max
    )
    gap_ibp, gap_crown = gap.split(x.shape[0])
    return ShiftCertificate(gap_ibp, gap_crown)


__all__ = [
    "ShiftCertificate",
    "activation_relaxation",
    "affine_layers",
    "certify_action_shift",
    "interval_bounds",
    "linear_bounds",
    "max_displacement_gap",
    "relaxation",
]
