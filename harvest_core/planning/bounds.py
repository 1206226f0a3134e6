"""A proved lower bound on the expected completion time of any plan or policy (SPEC v2 §4).

    LB = max( max_j |start_j - final_j| / rho_max ,  max_i D_i / sum_j max_p psi_ij(p) )

Why each term holds, whatever the actions and the termination rule:
- Travel: an agent moves at most rho_max per unit step, so after N steps it is at least
  |start_j - final_j| - N rho_max from home, and ECT >= N + travel_time >= that distance /
  rho_max. (The hover time is never negative.)
- Data: psi_ij(p) = B_i log2(1 + K_i / (|p - s_i|^2 + h^2)) is largest right above the target,
  at B_i log2(1 + K_i / h^2). M agents together never harvest faster than M times that, so
  target i needs at least D_i / (M B_i log2(1 + K_i / h^2)) time units, whether they are spent
  in steps or in the hover time of the accounting.
The bound is tight when one term is achievable: e.g. no data and agents flying straight home
(travel term), or agents starting above a target they must not leave (data term).
"""

from __future__ import annotations

import math
from typing import NamedTuple

from harvest_core.sim.scenario import Scenario


class LowerBound(NamedTuple):
    """The bound and its two terms, so that a report can say which one binds."""

    value: float
    travel: float  # max_j |start_j - final_j| / rho_max
    data: float  # max_i D_i / (M * max rate of target i)


def max_rate(bandwidth: float, k: float, height: float) -> float:
    """max over positions of B log2(1 + K / (d^2 + h^2)): right above the target, d = 0."""
    return bandwidth * math.log2(1.0 + k / (height * height))


def lower_bound_terms(scenario: Scenario) -> LowerBound:
    """Both terms of the SPEC §4 lower bound and their maximum."""
    travel = max(math.dist(a.start, a.final) for a in scenario.agents) / scenario.rho_max
    m = scenario.n_agents
    data = max(t.data / (m * max_rate(t.bandwidth, t.k, scenario.height)) for t in scenario.targets)
    return LowerBound(max(travel, data), travel, data)


def lower_bound(scenario: Scenario) -> float:
    """LB of SPEC §4: no policy or plan has a smaller ECT on `scenario`."""
    return lower_bound_terms(scenario).value
