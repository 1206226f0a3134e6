"""Certificates for the `lattice` head (SPEC §5-6): which joint moves the argmax can reach
within the eps-ball, the action shift that follows, and the certified argmax margin.

The head acts on n* = argmax_n o_n. A joint move m can be chosen at some x_hat in the ball only
if o_m - o_n* can be >= 0 there, so an upper bound of o_m - o_n* below zero rules m out. Those
bounds are taken on the differences themselves, not on each output alone: the last layer is
replaced, per state, by the rows W_m - W_n* (and b_m - b_n*), and the same CROWN backward pass
as certify.py's carries them to the input (intersected with IBP's hi_m - lo_n*). Bounding the
difference keeps the correlation between o_m and o_n* that two separate intervals lose.

- Action shift: the largest per-agent |move_j(m) - move_j(n*)| over the moves m not ruled
  out (0 when only n* is left): an upper bound of what any x_hat in the ball can do.
- Argmax margin: the largest eps at which every m != n* is ruled out at every state of the
  nominal trajectory, found by bisection of log(eps) per state (all states at once, each with
  its own radius). A proof at eps holds at every smaller eps (the balls are nested), so the
  lower end of each bracket is itself certified.

The float32 network's own rounding is covered by requiring o_n* - o_m to be proved above a
slack of ROUNDING_SLACK (1 + |o|), so that a near tie is never called certain.
"""

from __future__ import annotations

import numpy as np
import torch
from threadpoolctl import threadpool_limits
from torch import Tensor

from harvest_core.policies.network import PolicyNetwork, lattice_index, lattice_moves, polar_displacement
from harvest_core.verify.certify import (
    ROUNDING_SLACK,
    Array,
    Layers,
    ShiftCertificate,
    as_array,
    backward_bounds,
    folded_layers,
    interval_of_layers,
    relaxations,
)

MARGIN_MAX_EPSILON = 10.0  # observation units: positions span the area (10 on the presets)
MARGIN_MIN_EPSILON = 1e-6  # below it a margin is reported as 0
MARGIN_ITERATIONS = 16  # bisection of log(eps) on [1e-6, 10]: each bracket within 0.025 % of its ends
CHUNK_STATES = 32  # the per-state difference layer is (S, 5^M, width): bound its memory


def _gap_bounds(
    layers: Layers, activation: str, centre: Array, radius: Array, chosen: Array, slack: Array
) -> tuple[Array, Array]:
    """Upper bounds of o_m - o_chosen over the box, by IBP and by CROWN on the differences
    (the smaller of the two).  centre, radius (S, d), chosen (S,), slack (S, 1) -> ibp, crown (S, 5^M)

    CROWN is run only on the moves IBP has not already ruled out (padded to the same count
    per state): near a margin they are a few of the 5^M, and the difference layer's backward
    pass costs in proportion to them."""
    lo, hi = centre - radius, centre + radius
    ibp = interval_of_layers(layers, activation, lo, hi)
    rows = np.arange(centre.shape[0])
    out_lo, out_hi = ibp[-1]
    ibp_gap = out_hi - out_lo[rows, chosen][:, None]
    crown_gap = ibp_gap.copy()
    open_moves = ibp_gap >= -slack
    open_moves[rows, chosen] = False
    count = int(open_moves.sum(axis=1).max()) if open_moves.size else 0
    if count == 0:
        return ibp_gap, crown_gap
    # Per state, the open moves first (stable), padded with ruled-out ones (harmless: their
    # CROWN bound is only intersected with IBP's, which already rules them out).
    picked = np.argsort(~open_moves, axis=1, kind="stable")[:, :count]
    w, b = layers[-1]
    spec = (w[picked] - w[chosen][:, None, :], b[picked] - b[chosen][:, None])
    relax = relaxations(layers, activation, centre, radius, ibp)
    _, upper = backward_bounds([*layers[:-1], spec], relax, len(layers) - 1, centre, radius)
    crown_gap[rows[:, None], picked] = np.minimum(upper, ibp_gap[rows[:, None], picked])
    return ibp_gap, crown_gap


def _slack(clean: Array) -> Array:
    return ROUNDING_SLACK * (1 + np.abs(clean).max(axis=-1, keepdims=True))


class _Lattice:
    """One network and its nominal states: the chosen moves and the bounds at any radii."""

    def __init__(self, network: PolicyNetwork, states: Tensor):
        self.layers = folded_layers(network)
        self.activation = network.manifest.activation
        self.n_agents = network.manifest.n_agents
        self.centre = as_array(states.double())
        with torch.no_grad():
            clean = network.mean_output(states.to(network.obs_shift.dtype))
        self.chosen = lattice_index(clean).cpu().numpy()
        self.slack = _slack(as_array(clean))

    @threadpool_limits.wrap(limits=1, user_api="blas")
    def reachable(self, radius: Array) -> tuple[Array, Array]:
        """Moves the argmax may take within the ball, by IBP and by the tighter bound.
        radius (S,) -> (S, 5^M) bool x2 (the chosen move is always reachable). One BLAS thread:
        the products are many and mid-sized, and BLAS threads contend with the evaluator's."""
        ibp_parts, crown_parts = [], []
        for start in range(0, self.centre.shape[0], CHUNK_STATES):
            part = slice(start, start + CHUNK_STATES)
            centre = self.centre[part]
            # Materialised: numpy's matmul falls back to a slow loop on a zero-stride view.
            box = np.ascontiguousarray(np.broadcast_to(radius[part, None], centre.shape))
            ibp, crown = _gap_bounds(self.layers, self.activation, centre, box, self.chosen[part], self.slack[part])
            ibp_parts.append(ibp >= -self.slack[part])
            crown_parts.append(crown >= -self.slack[part])
        rows = np.arange(self.centre.shape[0])
        ibp, crown = np.concatenate(ibp_parts), np.concatenate(crown_parts)
        ibp[rows, self.chosen] = crown[rows, self.chosen] = True
        return ibp, crown

    def shift(self, reachable: Array, rho_max: float) -> Array:
        """Largest per-agent |move_j(m) - move_j(chosen)| over reachable m.  -> (S,)"""
        rho, alpha = lattice_moves(self.n_agents)
        moves = polar_displacement(rho_max * rho, alpha).numpy()  # (5^M, M, 2)
        gaps = np.linalg.norm(moves[None, :, :, :] - moves[self.chosen][:, None, :, :], axis=-1).max(axis=-1)
        return np.where(reachable, gaps, 0.0).max(axis=-1)


def lattice_shift_certificate(
    network: PolicyNetwork, states: Tensor, epsilon: float, rho_max: float
) -> ShiftCertificate:
    """IBP and CROWN certificates of the lattice head's action shift at each state (S, 2M + T)."""
    lattice = _Lattice(network, states)
    ibp, crown = lattice.reachable(np.full(states.shape[0], float(epsilon)))
    return ShiftCertificate(
        torch.from_numpy(lattice.shift(ibp, rho_max)), torch.from_numpy(lattice.shift(crown, rho_max))
    )


def certified_argmax_margin(
    network: PolicyNetwork,
    states: Tensor,
    max_epsilon: float = MARGIN_MAX_EPSILON,
    iterations: int = MARGIN_ITERATIONS,
) -> Tensor:
    """Per state, an eps at which the chosen move provably cannot change within the ball: the
    lower end of a bisection bracket of log(eps) on [MARGIN_MIN_EPSILON, max_epsilon] (0 when
    not even MARGIN_MIN_EPSILON is proved, e.g. at a near tie; max_epsilon when proved there).
    states (S, 2M + T) -> (S,) float64"""
    if states.shape[0] == 0:
        return torch.zeros(0, dtype=torch.float64)
    lattice = _Lattice(network, states)

    def proved(radius: Array) -> Array:
        _, crown = lattice.reachable(radius)
        return crown.sum(axis=-1) == 1  # only the chosen move is left

    low = np.full(states.shape[0], MARGIN_MIN_EPSILON)
    high = np.full(states.shape[0], float(max_epsilon))
    at_min, at_max = proved(low), proved(high)
    low[at_max] = high[at_max]
    open_rows = at_min & ~at_max
    for _ in range(iterations):
        if not open_rows.any():
            break
        mid = np.where(open_rows, np.sqrt(low * high), low)
        ok = proved(mid)
        low = np.where(open_rows & ok, mid, low)
        high = np.where(open_rows & ~ok, mid, high)
    low[~at_min] = 0.0
    return torch.from_numpy(low)


__all__ = ["certified_argmax_margin", "lattice_shift_certificate"]
