"""The certified worst-case ECT in the report (SPEC §6c), when asked (`certify_ect`).

Every observation condition gets `certified_ect_max` (and `certified_ect_reason` when it is
null): the closed-loop bound of `verify.reachability` at the condition's epsilon, on the
components its attack perturbs (SPEC §6 `components`, "all" when it has no such setting).
The report gets `certified_ect`: per (epsilon, components) the bracket [the strongest attack's
ECT, the certified bound] around the true worst case, and the certified completion radius,
the largest epsilon at which completion is still proved (bisection on epsilon, the same
`radius.bisect` as the robustness radius; proved completion at one epsilon implies it at
every smaller one, since the smaller ball's perturbations are also the larger ball's, though
the over-approximation need not be monotone: every probe is listed).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from pydantic import BaseModel

from harvest_core.evaluation.radius import RadiusSpec, bisect
from harvest_core.policies.network import PolicyNetwork
from harvest_core.sim.scenario import Scenario
from harvest_wire.report import CertifiedEctSummary, WorstCaseBracket

RADIUS_MAX_EPSILON = 0.05
RADIUS_TOLERANCE = 0.0005
METHOD = (
    "closed-loop reachability on zonotopes over the perturbation symbols of every step (DeepZ relaxations of the "
    "network and head, linearised endpoint and harvest with proved remainders, float rounding outward), split along "
    "the largest symbol where the positions spread"
)


def components_of(settings: BaseModel | None) -> str:
    """The components an attack perturbs: its `components` setting, else all of them."""
    value = getattr(settings, "components", "all")
    return value if isinstance(value, str) else "all"


def certified_ect(
    conditions: Sequence[Any],
    settings: dict[str, BaseModel],
    bound: Callable[[float, str], tuple[float | None, str | None]],
    observes: Callable[[str], bool] = lambda attack: True,
) -> CertifiedEctSummary:
    """Fill in every observation condition's certified_ect_max (and reason) and summarise.

    Args:
        conditions: the report's conditions (their `certified_ect_*` fields are set here).
        settings: attack name -> its parsed settings (for `components`).
        bound(epsilon, components) -> (certified ECT or None, reason): cached by the caller.
        observes(attack): whether the attack perturbs the observation (§6, not §6b).
    """
    groups: dict[tuple[float, str], list[Any]] = {}
    for condition in conditions:
        if not observes(condition.attack):
            continue
        components = components_of(settings.get(condition.attack))
        value, reason = bound(condition.epsilon, components)
        condition.certified_ect_max = value
        condition.certified_ect_reason = reason
        if condition.attack != "none":
            groups.setdefault((condition.epsilon, components), []).append(condition)
    brackets = []
    for (eps, components), found in groups.items():
        strongest = max(found, key=lambda c: c.ect.max)
        value, reason = bound(eps, components)
        brackets.append(
            WorstCaseBracket(
                epsilon=eps,
                components=components,
                attack=strongest.attack,
                bracket=(strongest.ect.max, value),
                reason=reason,
            )
        )

    def proved(eps: float) -> tuple[bool, float | None]:
        value, _ = bound(eps, "all")
        return value is not None, value

    spec = RadiusSpec(attack="certified-ect", max_epsilon=RADIUS_MAX_EPSILON, tolerance=RADIUS_TOLERANCE)
    radius, bracket, probes = bisect(proved, spec, bound(0.0, "all")[0] is not None)
    return CertifiedEctSummary(
        method=METHOD,
        worst_case_bracket=brackets,
        certified_completion_radius=radius,
        radius_bracket=bracket,
        radius_probes=probes,
    )


def certify_report(
    scenario: Scenario, network: PolicyNetwork, settings: dict[str, BaseModel], conditions: Sequence[Any]
) -> CertifiedEctSummary:
    """`certified_ect` with the closed-loop bound, one per (epsilon, components), on the
    conditions of the observation attacks (SPEC §6; the §6b disruptions are not bounded)."""
    from harvest_core.attacks import get_attack
    from harvest_core.verify.reachability import certify_ect

    bounds: dict[tuple[float, str], tuple[float | None, str | None]] = {}

    def bound(eps: float, components: str) -> tuple[float | None, str | None]:
        if (eps, components) not in bounds:
            found = certify_ect(scenario, network, eps, components)
            bounds[eps, components] = (found.bound, found.reason)
        return bounds[eps, components]

    def observes(attack: str) -> bool:
        return attack == "none" or get_attack(attack).target == "observation"

    return certified_ect(conditions, settings, bound, observes)


__all__ = ["METHOD", "certified_ect", "certify_report", "components_of"]
