"""A sweep split into parts that can run anywhere, and its report assembled from theirs.

`evaluate` runs the nominal condition first and seeds every condition from (seed, attack,
epsilon) alone, so a request narrowed to one attack at one epsilon reports that condition (and
the nominal one, which its degradation and certificate are measured against) exactly as the
whole request's report does. A sweep therefore splits into one such request per attack
condition, plus one for the robustness radius (a bisection, sequential by nature), each an
ordinary `evaluate` call wherever it runs; `assemble` puts their conditions back in the plan's
order and adds what needs them all, in evaluate's order: the reference block, then the gate.
The result is the single-process report, byte for byte.

Nothing here knows where the parts run: the workers queue them as tasks (workers.sweep).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from harvest_core.sim.scenario import Scenario
from harvest_wire.report import NOMINAL


@dataclass(frozen=True)
class Part:
    """One part of a sweep: the arguments of `evaluate` it narrows the request to."""

    attacks: list[str]
    epsilons: list[float]
    attack_settings: dict[str, dict[str, Any]] | None
    gate: dict[str, Any] | None = None
    radius: dict[str, Any] | None = None
    reference: bool = False  # the radius part's gate may need it (max_optimality_gap)


def condition_count(
    attacks: Sequence[str], epsilons: Sequence[float], attack_epsilons: dict[str, Sequence[float]] | None = None
) -> int:
    """How many conditions a request has (nominal + every attack at every epsilon, or at its
    own ones), without validating it: what decides whether splitting it is worth it."""
    own = attack_epsilons or {}
    return 1 + sum(len(own.get(a, epsilons)) for a in attacks if a != NOMINAL)


def split(
    attacks: Sequence[str],
    epsilons: Sequence[float],
    attack_settings: dict[str, dict[str, Any]] | None = None,
    gate: dict[str, Any] | None = None,
    radius: dict[str, Any] | None = None,
    reference: bool = False,
    attack_epsilons: dict[str, Sequence[float]] | None = None,
) -> list[Part]:
    """The parts of a request (validated as evaluate validates it): one per attack condition,
    in the plan's order, then one for the radius if asked for; a request of the nominal
    condition alone is one part."""
    from harvest_core.evaluation.request import plan_conditions

    settings = attack_settings or {}

    def only(name: str) -> dict[str, dict[str, Any]] | None:
        return {name: settings[name]} if name in settings else None

    plan = plan_conditions(attacks, epsilons, attack_epsilons)
    parts = [Part([c.attack], [c.epsilon], only(c.attack)) for c in plan[1:]]
    if radius is not None:
        parts.append(Part([], [], only(str(radius.get("attack"))), gate=gate, radius=radius, reference=reference))
    return parts or [Part([], [], None)]


def assemble(
    reports: Sequence[dict[str, Any]],
    scenario: Scenario,
    *,
    attacks: Sequence[str],
    epsilons: Sequence[float],
    gate: dict[str, Any] | None = None,
    reference: Callable[[Scenario], Any] | None = None,
    attack_epsilons: dict[str, Sequence[float]] | None = None,
) -> dict[str, Any]:
    """The whole request's report from its parts' reports (any order), as `evaluate` returns
    it: conditions in the plan's order, then the reference block, the gate, the radius."""
    from harvest_core.evaluation.evaluate import add_verdicts
    from harvest_core.evaluation.gate import parse_gate
    from harvest_core.evaluation.report import Report
    from harvest_core.evaluation.request import plan_conditions

    parsed = [Report.model_validate(r) for r in reports]
    if not parsed:
        raise ValueError("a sweep has at least one part")
    found = {(c.attack, c.epsilon): c for r in parsed for c in r.conditions}
    first = parsed[0]
    report = Report(
        scenario_sha256=first.scenario_sha256,
        policy_sha256=first.policy_sha256,
        seed=first.seed,
        episodes=first.episodes,
        version=first.version,
        termination=first.termination,
        conditions=[found[(c.attack, c.epsilon)] for c in plan_conditions(attacks, epsilons, attack_epsilons)],
    )
    add_verdicts(report, scenario, None if gate is None else parse_gate(gate), reference)
    report.robustness_radius = next((r.robustness_radius for r in parsed if r.robustness_radius is not None), None)
    return report.model_dump(mode="json")
