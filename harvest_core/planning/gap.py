"""The report's `reference` block (SPEC v2 §7): how far a policy's nominal ECT is from the
best plan known for the scenario and from the proved lower bound.

    optimality_gap        = nominal mean ECT / best_known_ect - 1      (>= 0 unless the policy is the best known)
    lower_bound_gap       = nominal mean ECT / lower_bound - 1         (the simple bound's upper bound on the true gap)
    proved_optimality_gap = nominal mean ECT / proved_lower_bound - 1  (`harvest bound`'s, tighter: SPEC v3 §4)

The best known ECT is the least of a plan computed now (`plan_reference`, a bounded budget of
the planner, seeded) and the nominal ECT of the policy itself: a best *known* ECT that a policy
in the same report beats would not be the best known.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

from harvest_core.planning.bounds import lower_bound
from harvest_core.sim.scenario import Scenario

DEFAULT_REFERENCE_TIME_LIMIT = 60.0  # CPU seconds of planning per scenario


class BestKnown(NamedTuple):
    ect: float
    source: str
    proved_lower_bound: float | None = None  # `harvest bound`'s, when it was computed


ReferenceFn = Callable[[Scenario], BestKnown]
"""reference(scenario) -> the best known plan's ECT and where it came from."""


def plan_reference(scenario: Scenario, *, time_limit: float = DEFAULT_REFERENCE_TIME_LIMIT, seed: int = 0) -> BestKnown:
    """Run `harvest plan` with its default budget (cut at `time_limit` CPU seconds), then
    `harvest bound` up to the plan's ECT (again at most `time_limit` CPU seconds; each preset
    needs about 15)."""
    from harvest_core.planning.optimize import PlannerSettings, plan
    from harvest_core.verify.lower_bound import proved_lower_bound

    settings = PlannerSettings()
    found = plan(scenario, seed=seed, time_limit=time_limit, settings=settings)
    cut = ", cut by the time limit" if found.stopped_by_time_limit else ""
    # Deterministic unless the CPU limit cuts it (fixed grids, no randomness): the same
    # scenario, the same bound, as the worker's cache assumes.
    proved = proved_lower_bound(scenario, time_limit=time_limit, upper=found.ect)
    return BestKnown(
        found.ect,
        f"planner: gradient descent through the exact rollout, seed {seed}, {settings.restarts} restarts x "
        f"{settings.iterations} iterations per horizon, horizon {found.horizon}, {time_limit:g} CPU s limit{cut}",
        proved.lower_bound,
    )


def reference_block(scenario: Scenario, nominal_mean_ect: float, best: BestKnown) -> dict[str, float | str]:
    """The SPEC §7 `reference` object for a report whose nominal mean ECT is given."""
    lb = lower_bound(scenario)
    proved = best.proved_lower_bound
    block: dict[str, float | str] = {}
    if nominal_mean_ect <= best.ect:
        # The gap is then 0 by construction, which says nothing about the policy: say so, so a
        # max_optimality_gap gate passing on it is not read as evidence.
        block["warning"] = (
            f"the reference plan (ECT {best.ect:.4g}, {best.source}) is no better than this policy's nominal mean "
            f"ECT {nominal_mean_ect:.4g}, so the optimality gap is 0 by construction: give the planner more time "
            "(--reference-time-limit) for a reference that can tell"
        )
        best = BestKnown(nominal_mean_ect, "this policy's nominal episodes (no worse than the planner's plan)", proved)
    block = {
        "lower_bound": lb,
        "best_known_ect": best.ect,
        "best_known_source": best.source,
        "optimality_gap": nominal_mean_ect / best.ect - 1.0,
        "lower_bound_gap": nominal_mean_ect / lb - 1.0,
        **block,
    }
    if proved is not None:
        proved = max(proved, lb)  # the proved bound is never below the simple one
        block["proved_lower_bound"] = proved
        block["proved_optimality_gap"] = nominal_mean_ect / proved - 1.0
    return block
