"""Certified worst-case ECT by closed-loop reachability (SPEC §6c).

`certify_ect` returns an upper bound on the ECT of the deterministic policy from the fixed
start over *every* sequence of observation perturbations with |delta_n|_inf <= epsilon on the
chosen components (SPEC §6 `components`), or None with the reason when it cannot prove that
every target completes within max_steps.

Method. The set of states the perturbed loop can be in after n steps is over-approximated by
a zonotope over noise symbols shared by every step (`zonotope`): each step's perturbation is
a fresh symbol per perturbed component, and each nonlinearity (the network's activations, the
clip of rho, the endpoint's cos and sin, the bounds clamp, the harvest integral, the min with
the data left) is linearised on the current set with a proved remainder, a further fresh
symbol (`reach_step`). The state after step n is therefore an affine function of every
perturbation so far plus bounded remainders: the correlation through time is kept (a
perturbation that moves an agent at one step is the same symbol that moves the policy's next
input), which is what boxes lose (they grow by the network's interval gain at every step).

Where the set still grows (a piece's positions spread past `split_width`), it is split along
its largest symbol (the two halves cover it) and each half goes on alone, up to `max_pieces`
pieces in all: branch and bound on the perturbations' effect.

ECT (SPEC §4). A target is proved complete at the first step whose lower bound of d_i + H_i
reaches D_i (then every trajectory of the set has it complete, and keeps it); an episode of
the set can end at step n only if every d_i's upper bound reaches D_i - tol_i (and, for
"arrival", every agent may be within arrive_tol of home). An episode that ends at n has
hover time 0 and ECT n + travel_time, so the bound is the largest, over the steps where the
set can end, of n + the travel time's upper bound, up to the step where every target is
proved complete; if that step never comes within max_steps, no bound (the reason says so).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from harvest_core.policies.network import PolicyNetwork
from harvest_core.sim.accounting import COMPLETE_RTOL
from harvest_core.sim.scenario import Scenario
from harvest_core.verify.certify import folded_layers
from harvest_core.verify.reach_step import (
    NetworkModel,
    Targets,
    action_head,
    collected_after,
    endpoints,
    harvest,
    network_output,
)
from harvest_core.verify.zonotope import UNIT_ROUNDOFF, Array, Zonotope, split, stack, with_noise

NOT_PROVED = "completion not proved within max_steps"
BOUNDED_HEADS = ("polar_clip", "unit_squash")
# The attack's budget check allows 1e-6 relative over epsilon plus two float ulps of x.
BUDGET_RTOL = 1e-6


def component_mask(components: str, n_agents: int, n_targets: int) -> Array:
    """SPEC §6 `components` as a 0/1 mask over the observation.  -> (2M + T,)"""
    mask = np.zeros(2 * n_agents + n_targets)
    if components == "all":
        mask[:] = 1.0
    elif components == "positions":
        mask[: 2 * n_agents] = 1.0
    elif components == "data":
        mask[2 * n_agents :] = 1.0
    elif components.startswith("agent:") and components[6:].isdigit() and int(components[6:]) < n_agents:
        j = int(components[6:])
        mask[2 * j : 2 * j + 2] = 1.0
    else:
        raise ValueError(
            f"components must be 'all', 'positions', 'data' or 'agent:J' with J < {n_agents}, got {components!r}"
        )
    return mask


def network_model(network: PolicyNetwork) -> NetworkModel:
    """The network's layers in float64 and the unit roundoff of the dtype it runs in."""
    first = network.actor[0]
    as_array = lambda t: t.detach().to(torch.float64).numpy()  # noqa: E731
    unit = 2.0**-24 if first.weight.dtype == torch.float32 else UNIT_ROUNDOFF
    if network.manifest.action_head not in BOUNDED_HEADS:
        head = network.manifest.action_head
        raise ValueError(f"no closed-loop bound for the {head!r} head (its argmax is not continuous)")
    return NetworkModel(
        layers=folded_layers(network),
        first_weight=as_array(first.weight),
        first_bias=as_array(first.bias),
        shift=as_array(network.obs_shift),
        scale=as_array(network.obs_scale),
        activation=network.manifest.activation,
        action_head=network.manifest.action_head,
        unit=unit,
    )


@dataclass(frozen=True)
class EctCertificate:
    """What `certify_ect` proved: the bound (None with the reason when not proved), the step by
    which every piece proved completion, and how many pieces (after splits) were needed."""

    epsilon: float
    components: str
    bound: float | None
    reason: str | None
    proved_step: int | None
    pieces: int
    blowup_step: int | None = None
    position_width: list[float] = field(default_factory=list)  # first piece: widest position interval per step


@dataclass
class _Piece:
    state: Zonotope  # positions (2M) then collected data (T)
    step: int
    proved: Array  # (T,) bool
    worst: float  # largest ECT over the steps where this piece can end so far


class _Loop:
    """The closed loop of one scenario, network and budget, stepped on zonotopes."""

    def __init__(self, scenario: Scenario, network: PolicyNetwork, epsilon: float, components: str):
        m, t = scenario.n_agents, scenario.n_targets
        self.m, self.t = m, t
        self.model = network_model(network)
        tg = scenario.targets
        self.targets = Targets(
            xy=np.array([x.position for x in tg], dtype=np.float64),
            data=np.array([x.data for x in tg], dtype=np.float64),
            bandwidth=np.array([x.bandwidth for x in tg], dtype=np.float64),
            k=np.array([x.k for x in tg], dtype=np.float64),
            height=float(scenario.height),
        )
        self.tolerance = COMPLETE_RTOL * np.maximum(self.targets.data, 1.0)
        self.finals = np.array([a.final for a in scenario.agents], dtype=np.float64)
        self.rho_max = float(scenario.rho_max)
        self.max_steps = int(scenario.max_steps)
        self.arrival = scenario.termination == "arrival"
        self.arrive_tol = float(scenario.arrive_tol)
        b = scenario.bounds
        self.bounds = None if b is None else (np.array([b[0][0], b[1][0]]), np.array([b[0][1], b[1][1]]))
        self.mask = component_mask(components, m, t)
        self.epsilon = epsilon

    def initial(self, starts: Array) -> _Piece:
        centre = np.concatenate([starts.ravel(), np.zeros(self.t)])
        proved = self.targets.data - 0.0 <= self.tolerance
        return _Piece(Zonotope(centre, np.zeros((centre.shape[0], 0))), 0, proved, -np.inf)

    def step(self, piece: _Piece) -> tuple[_Piece, Array]:
        """One step of every trajectory in the piece.  -> the next piece, the new positions' radius"""
        x = piece.state
        lo, hi = x.bounds()
        magnitude = np.maximum(np.abs(lo), np.abs(hi))
        budget = self.mask * (self.epsilon * (1 + BUDGET_RTOL) + 4 * UNIT_ROUNDOFF * magnitude)
        obs = with_noise(x, budget)
        rho, alpha = action_head(self.model, network_output(self.model, obs), self.rho_max)
        positions = x.rows(slice(0, 2 * self.m))
        q = endpoints(positions, rho, alpha, self.bounds)
        gained = harvest(self.targets, positions, q)
        collected, newly = collected_after(
            self.targets, x.rows(slice(2 * self.m, None)), gained, piece.proved, self.tolerance
        )
        nxt = _Piece(stack([q, collected]), piece.step + 1, piece.proved | newly, piece.worst)
        self._account(nxt)
        return nxt, q.radius

    def _distances(self, z: Zonotope) -> tuple[Array, Array]:
        """Lower and upper bounds of each agent's distance to its destination.  -> (M,), (M,)"""
        lo, hi = z.bounds()
        lo, hi = lo[: 2 * self.m].reshape(self.m, 2) - self.finals, hi[: 2 * self.m].reshape(self.m, 2) - self.finals
        far = np.sqrt((np.maximum(np.abs(lo), np.abs(hi)) ** 2).sum(1)) * (1 + 1e-12)
        near = np.sqrt((np.maximum(0.0, np.maximum(lo, -hi)) ** 2).sum(1)) * (1 - 1e-12)
        return near, far

    def _account(self, piece: _Piece) -> None:
        """Raise piece.worst by the ECT of an episode of the set ending at this step, if one can."""
        _, d_hi = piece.state.rows(slice(2 * self.m, None)).bounds()
        can_end = bool(np.all(piece.proved | (d_hi >= self.targets.data - self.tolerance)))
        near, far = self._distances(piece.state)
        if self.arrival:
            can_end = can_end and bool(np.all(near <= self.arrive_tol))
        if can_end:
            ect = piece.step + float(far.max()) / self.rho_max
            piece.worst = max(piece.worst, ect * (1 + 1e-12))

    def ended(self, piece: _Piece) -> bool:
        """Every trajectory of the piece has ended by now."""
        if not piece.proved.all():
            return False
        return not self.arrival or bool(np.all(self._distances(piece.state)[1] <= self.arrive_tol))


def certify_ect(
    scenario: Scenario,
    network: PolicyNetwork,
    epsilon: float,
    components: str = "all",
    *,
    split_width: float | None = None,
    max_pieces: int = 16,
) -> EctCertificate:
    """Upper bound on the deterministic policy's ECT over every perturbation sequence within
    epsilon on `components` (SPEC §6c).

    Args:
        scenario, network: what the evaluator runs (the network in the dtype it evaluates in).
        epsilon: the budget, >= 0.
        components: SPEC §6 `components` ("all", "positions", "data", "agent:J").
        split_width: split a piece when a position's interval is wider than this (default:
            rho_max / 4); max_pieces: the most pieces in all (then no more splits).
    Returns:
        EctCertificate; `bound` None with `reason` when completion was not proved, or for a
        head with no bound (`lattice`: its argmax jumps, no linear relaxation encloses it).
    Raises:
        ValueError: a bad components setting or a negative epsilon.
    """
    if not epsilon >= 0:
        raise ValueError(f"epsilon must be >= 0, got {epsilon!r}")
    head = network.manifest.action_head
    if head not in BOUNDED_HEADS:
        reason = f"no closed-loop bound for the {head!r} head (its argmax is not continuous in the observation)"
        return EctCertificate(epsilon, components, None, reason, None, 0)
    loop = _Loop(scenario, network, float(epsilon), components)
    width = loop.rho_max / 4 if split_width is None else split_width
    blowup = max(loop.rho_max * 4, 1.0)
    starts = np.array([a.start for a in scenario.agents], dtype=np.float64)
    pending = [loop.initial(starts)]
    pieces, worst, proved_step, history = 1, -np.inf, 0, []
    first = True
    while pending:
        piece = pending.pop()
        while not loop.ended(piece):
            if piece.step >= loop.max_steps:
                return _failed(epsilon, components, pieces, None, history)
            piece, radius = loop.step(piece)
            spread = float(radius.max()) * 2
            if first:
                history.append(spread)
            if spread > blowup and pieces >= max_pieces:
                return _failed(epsilon, components, pieces, piece.step, history)
            if spread > width and pieces < max_pieces and piece.state.symbols > 0:
                pending.append(_split(piece))
                pieces += 1
        first = False
        worst = max(worst, piece.worst)
        proved_step = max(proved_step, piece.step)
    return EctCertificate(epsilon, components, float(worst), None, proved_step, pieces, None, history)


def _split(piece: _Piece) -> _Piece:
    """Split `piece` in place along its largest symbol (by its weight on the positions) and
    return the other half."""
    weight = np.abs(piece.state.generators[: -len(piece.proved)]).sum(0)
    low, high = split(piece.state, int(np.argmax(weight)))
    piece.state = low
    return _Piece(high, piece.step, piece.proved.copy(), piece.worst)


def _failed(
    epsilon: float, components: str, pieces: int, blowup_step: int | None, history: list[float]
) -> EctCertificate:
    return EctCertificate(epsilon, components, None, NOT_PROVED, None, pieces, blowup_step, history)


__all__ = ["NOT_PROVED", "EctCertificate", "certify_ect", "component_mask", "network_model"]
