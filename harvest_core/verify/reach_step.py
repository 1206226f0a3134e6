"""One step of the closed loop on zonotopes (SPEC §3, §5): the policy network and its action
head, the endpoint of the move, the bounds clamp, and the harvest. Each function maps a
zonotope over the shared symbols to one that contains the image of every point of it, the
float rounding of harvest's own evaluation included (see `reachability` for the loop).

Rounding of the evaluated network. harvest runs a float32 bundle in float32: the observation
is rounded to float32, normalised ((x - shift) / scale, two more roundings), and every layer's
product, bias and activation rounds again. The zonotope holds the exact-arithmetic network
(in float64, itself rounded outward); the float32 evaluation's distance from it is added as
fresh symbols: on the input, 8 u (|x| + |shift|) per component (u the unit roundoff of the
network's dtype: the conversion, the subtraction and the division, doubled), after each
affine layer gamma_n (|W| |h| + |b|), after each tanh 4 u (a few ulps; tanh is within 1).

Nonlinear maps are linearised at the zonotope's centre with a proved remainder:
- endpoint q = p + rho (cos alpha, sin alpha): the second derivatives of rho cos alpha are
  0, -sin alpha and -rho cos alpha, so the remainder is at most rho_hi da^2 / 2 + dr da (dr,
  da the half-widths of the interval hulls of rho and alpha);
- harvest H_i = sum_j integral_0^1 psi_ij((1 - t) p_j + t q_j) dt: its Hessian in (p_j, q_j)
  is integral A(t)^T Hess psi A(t) dt with |A(t) v|^2 <= ((1 - t)^2 + t^2) |v|^2, so its norm
  is at most 2/3 of sup |Hess psi| over the segments' box; psi = (B / ln 2) g(u), u = |r - s|^2
  + h^2, g = ln(1 + K / u) has |Hess psi| <= (B / ln 2) 4 K (2u + K) / (u (u + K)^2) (the
  radial eigenvalue 2 g' + 4 g'' (u - h^2), of opposite-signed terms, dominates the tangential
  2 g'), decreasing in u: taken at the box's nearest point to the target. The remainder is
  1/3 of that times |(p, q) - centre|^2.
The harvest's value and gradient at the centre come from `channel.harvest_along` (the SPEC's
closed form, differentiated by autograd); a short move (twice the channel's quadrature branch)
quadrature of the analytic gradient instead (see `_harvest_at_centre`). Both carry a
relative slack of 1e-8, above the simulator's 1e-9 accuracy against the exact integral.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from harvest_core.sim.channel import GAUSS_LEGENDRE_6, LN2, SHORT_MOVE_RATIO, harvest_along
from harvest_core.verify.certify import activation_relaxation
from harvest_core.verify.zonotope import Array, Zonotope, affine, clip_relaxation, gamma, relaxed, stack, with_noise

HARVEST_RTOL = 1e-8


@dataclass(frozen=True)
class NetworkModel:
    """A policy network as the bound sees it: the float64 layers with the normalisation folded
    into the first, the raw first layer and normalisation (for the rounding bound), and the
    unit roundoff of the dtype it is evaluated in."""

    layers: list[tuple[Array, Array]]
    first_weight: Array
    first_bias: Array
    shift: Array
    scale: Array
    activation: str
    action_head: str
    unit: float


def _activation(z: Zonotope, activation: str, unit: float) -> Zonotope:
    lower, upper = z.bounds()
    slope, low, high = activation_relaxation(activation, lower, upper)
    out = relaxed(z, slope, low, high)
    if activation == "tanh":
        out = with_noise(out, np.full(out.centre.shape, 4 * unit))
    return out


def _rounded_layer(z: Zonotope, weight: Array, bias: Array, magnitude_in: Array, unit: float) -> Zonotope:
    """An affine layer and the float rounding of evaluating it on inputs of |h| <= magnitude_in."""
    out = affine(z, weight, bias)
    return with_noise(out, gamma(weight.shape[1], unit) * (np.abs(weight) @ magnitude_in + np.abs(bias)))


def network_output(model: NetworkModel, obs: Zonotope) -> Zonotope:
    """The mean output o over the observation zonotope, float rounding included.  (2M + T) -> (2M)"""
    lower, upper = obs.bounds()
    magnitude = np.maximum(np.abs(lower), np.abs(upper))
    # The float32 evaluation sees fl((fl(x) - shift) / scale): in x's units, within this of x.
    obs = with_noise(obs, 8 * model.unit * (magnitude + np.abs(model.shift)))
    lower, upper = obs.bounds()
    z_magnitude = (np.maximum(np.abs(lower), np.abs(upper)) + np.abs(model.shift)) / model.scale
    h = obs
    last = len(model.layers) - 1
    for k, (weight, bias) in enumerate(model.layers):
        if k == 0:
            # The rounding of the layer as evaluated: on the normalised input, raw weights.
            rounding = gamma(weight.shape[1], model.unit) * (
                np.abs(model.first_weight) @ z_magnitude + np.abs(model.first_bias)
            )
            h = with_noise(affine(h, weight, bias), rounding)
        else:
            lo, hi = h.bounds()
            h = _rounded_layer(h, weight, bias, np.maximum(np.abs(lo), np.abs(hi)), model.unit)
        if k < last:
            h = _activation(h, model.activation, model.unit)
    return h


def action_head(model: NetworkModel, output: Zonotope, rho_max: float) -> tuple[Zonotope, Zonotope]:
    """SPEC §5 heads on the output zonotope: rho and alpha, (M,) each, in the simulator's float64."""
    m = output.centre.shape[0] // 2
    first, second = output.rows(slice(0, 2 * m, 2)), output.rows(slice(1, 2 * m, 2))
    if model.action_head == "polar_clip":
        lower, upper = first.bounds()
        rho = relaxed(first, *clip_relaxation(lower, upper, np.zeros(m), np.full(m, rho_max)))
        return rho, second
    if model.action_head != "unit_squash":
        raise ValueError(f"action head {model.action_head!r} has no closed-loop bound")
    squashed = []
    for part, factor in ((first, rho_max / 2), (second, math.pi)):
        t = _activation(part, "tanh", model.unit)
        # rho_max (tanh + 1) / 2 and 2 pi (tanh + 1) / 2, each a few float32 roundings.
        value = affine(t, np.eye(m) * factor, np.full(m, factor))
        lo, hi = value.bounds()
        squashed.append(with_noise(value, 8 * model.unit * np.maximum(np.abs(lo), np.abs(hi))))
    return squashed[0], squashed[1]


def endpoints(positions: Zonotope, rho: Zonotope, alpha: Zonotope, bounds: tuple[Array, Array] | None) -> Zonotope:
    """q = clamp(p + rho (cos alpha, sin alpha)) for every agent.  positions (2M,) -> (2M,)"""
    m = rho.centre.shape[0]
    symbols = max(positions.symbols, rho.symbols, alpha.symbols)
    p, r, a = (z.widened(symbols) for z in (positions, rho, alpha))
    r_lo, r_hi = r.bounds()
    a_lo, a_hi = a.bounds()
    dr, da = (r_hi - r_lo) / 2, (a_hi - a_lo) / 2
    rc, ac = r.centre, a.centre
    cos, sin = np.cos(ac), np.sin(ac)
    centre = p.centre.copy()
    generators = p.generators.copy()
    # d(rho cos a) = cos a dr - rho sin a da; d(rho sin a) = sin a dr + rho cos a da.
    centre[0::2] += rc * cos
    centre[1::2] += rc * sin
    generators[0::2] += cos[:, None] * r.generators - (rc * sin)[:, None] * a.generators
    generators[1::2] += sin[:, None] * r.generators + (rc * cos)[:, None] * a.generators
    remainder = np.maximum(np.abs(r_lo), np.abs(r_hi)) * da * da / 2 + dr * da
    # The float64 cos, sin and products (a few ulps of each term), and the simulator's own.
    magnitude = np.abs(rc) * (1 + np.abs(ac)) + np.abs(r.generators).sum(1) + np.abs(rc) * np.abs(a.generators).sum(1)
    pad = remainder + 16 * 2.0**-53 * magnitude
    error = np.repeat(pad, 2) + 8 * 2.0**-53 * (np.abs(p.centre) + np.abs(p.generators).sum(1))
    q = with_noise(Zonotope(centre, generators), error)
    if bounds is None:
        return q
    lower, upper = q.bounds()
    floor, ceiling = np.tile(bounds[0], m), np.tile(bounds[1], m)
    return relaxed(q, *clip_relaxation(lower, upper, floor, ceiling))


@dataclass(frozen=True)
class Targets:
    xy: Array  # (T, 2)
    data: Array  # (T,)
    bandwidth: Array  # (T,)
    k: Array  # (T,)
    height: float


def _hessian_bound(targets: Targets, box_lo: Array, box_hi: Array) -> Array:
    """sup |Hess psi_ij| over the box of agent j's segment points (M, 2) -> (M, T)."""
    gap = np.maximum(0.0, np.maximum(box_lo[:, None, :] - targets.xy, targets.xy - box_hi[:, None, :]))
    u = (gap * gap).sum(-1) + targets.height**2
    k = targets.k
    return targets.bandwidth / LN2 * 4 * k * (2 * u + k) / (u * (u + k) ** 2) * (1 + 1e-12)


def _harvest_at_centre(targets: Targets, p: Array, q: Array) -> tuple[Array, Array]:
    """Harvest of each target summed over agents at the centre move, and its gradient in
    (p, q) flattened as the agents' [p_x, p_y] then [q_x, q_y].  p, q (M, 2) -> (T,), (T, 4M)"""
    start = torch.tensor(p, dtype=torch.float64, requires_grad=True)
    end = torch.tensor(q, dtype=torch.float64, requires_grad=True)
    tensors = [torch.from_numpy(a) for a in (targets.xy, targets.bandwidth, targets.k)]
    per_pair = harvest_along(start, end, tensors[0], tensors[1], tensors[2], targets.height)  # (M, T)
    m, t = per_pair.shape
    value = per_pair.detach().numpy().sum(0)
    grad = np.zeros((t, 4 * m))
    for i in range(t):
        gp, gq = torch.autograd.grad(per_pair[:, i].sum(), (start, end), retain_graph=True)
        grad[i, : 2 * m], grad[i, 2 * m :] = gp.numpy().ravel(), gq.numpy().ravel()
    # A short move (the closed form's quadrature or hover branch, under SHORT_MOVE_RATIO of
    # its distance to the target) differentiates badly through the move's direction (1 / L):
    # there the gradient is the quadrature of the analytic one, integral (1 - t, t) grad psi,
    # exact to rounding since the integrand barely varies along the move.
    nodes, weights = GAUSS_LEGENDRE_6
    points = p[None] + nodes[:, None, None] * (q - p)[None]  # (6, M, 2)
    diff = points[:, :, None, :] - targets.xy  # (6, M, T, 2)
    u = (diff * diff).sum(-1) + targets.height**2
    grad_psi = (targets.bandwidth / LN2 * (-2 * targets.k / (u * (u + targets.k))))[..., None] * diff
    along_p = np.einsum("s,smtc->mtc", weights * (1 - nodes), grad_psi)
    along_q = np.einsum("s,smtc->mtc", weights * nodes, grad_psi)
    start_dist = np.sqrt(((p[:, None, :] - targets.xy) ** 2).sum(-1) + targets.height**2)  # (M, T)
    short = np.linalg.norm(q - p, axis=1)[:, None] <= 2 * SHORT_MOVE_RATIO * start_dist
    for j, i in zip(*np.nonzero(short), strict=True):
        grad[i, 2 * j : 2 * j + 2] = along_p[j, i]
        grad[i, 2 * m + 2 * j : 2 * m + 2 * j + 2] = along_q[j, i]
    return value, grad


def harvest(targets: Targets, start: Zonotope, end: Zonotope) -> Zonotope:
    """The data all agents harvest from each target in one step, before the min with what is
    left.  start, end (2M,) positions -> (T,)"""
    m = start.centre.shape[0] // 2
    pq = stack([start, end])
    p_c, q_c = start.centre.reshape(m, 2), end.centre.reshape(m, 2)
    value, grad = _harvest_at_centre(targets, p_c, q_c)
    lo, hi = pq.bounds()
    box_lo = np.minimum(lo[: 2 * m], lo[2 * m :]).reshape(m, 2)
    box_hi = np.maximum(hi[: 2 * m], hi[2 * m :]).reshape(m, 2)
    half = pq.radius
    spread = (half[: 2 * m].reshape(m, 2) ** 2).sum(1) + (half[2 * m :].reshape(m, 2) ** 2).sum(1)  # (M,)
    remainder = (_hessian_bound(targets, box_lo, box_hi) * spread[:, None]).sum(0) / 3
    grad_slack = HARVEST_RTOL * np.abs(grad)
    linear = affine(pq, grad, value - grad @ pq.centre)
    slack = remainder + HARVEST_RTOL * np.abs(value) + 1e-15 + grad_slack @ half
    return with_noise(linear, slack)


def collected_after(
    targets: Targets, collected: Zonotope, gained: Zonotope, proved: Array, tolerance: Array
) -> tuple[Zonotope, Array]:
    """d' = min(D, d + H) for the targets not proved complete (the simulator snaps to D, and one
    already complete within tolerance keeps its d, up to `tolerance` below the formula); a
    target proved complete stays within [D - tolerance, D].  -> d' (T,), newly proved (T,) bool"""
    t = len(proved)
    total = affine(stack([collected, gained]), np.hstack([np.eye(t), np.eye(t)]), np.zeros(t))
    lower, upper = total.bounds()
    # A margin of a few ulps of D: the simulator compares its rounded harvest with its rounded
    # D - d, and only snaps to D (complete) when the harvest is at least that.
    newly = ~proved & (lower >= targets.data * (1 + 8 * 2.0**-53))
    slope, low, high = clip_relaxation(lower, upper, np.full(len(proved), -np.inf), targets.data)
    low = low - np.where(proved, 0.0, tolerance)
    after = relaxed(total, slope, low, high)
    done = proved | newly
    # Complete for good: a constant band, its old generators dropped.
    centre = np.where(done, targets.data - tolerance / 2, after.centre)
    generators = np.where(done[:, None], 0.0, after.generators)
    return with_noise(Zonotope(centre, generators), np.where(done, tolerance / 2, 0.0)), newly


__all__ = ["NetworkModel", "Targets", "action_head", "collected_after", "endpoints", "harvest", "network_output"]
