"""Champion against challenger: a policy evaluated on the conditions of an earlier report (the
baseline, e.g. the policy in production) and judged relative to it.

`Baseline` is what the comparison needs of the earlier report: its scenario, seed, episodes and,
per condition, the mean ECT, its interval and the completion rate (a report file on the CLI, an
evaluation id in the API, both reduced to this). `request_of(baseline, ...)` makes the
challenger's request the baseline's: the same scenario, seed, episodes, conditions and attack
settings, refusing any that differ, since a comparison across conditions would be no comparison.
`compare(report, baseline)` is the report's `baseline` block: both columns and the deltas.

A condition is *worse* than the baseline's when its 95% interval of the mean ECT lies entirely
above the baseline's (`worse_than`, the rule the summary table uses against nominal too), so
identical policies are not "worse" by sampling noise.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from pydantic import BaseModel, Field, ValidationError

from harvest_core.errors import EvaluationError, first_error
from harvest_wire.report import BaselineComparison, ComparedCondition


class BaselineCondition(BaseModel):
    attack: str
    epsilon: float
    ect_mean: float
    ect_ci95: tuple[float, float]
    completion_rate: float
    attack_settings: dict[str, Any] = Field(default_factory=dict)


class Baseline(BaseModel):
    """The parts of a baseline report the challenger is run and judged against."""

    source: str = Field(description="where the baseline came from: a report file or an evaluation id")
    scenario_sha256: str
    policy_sha256: str
    seed: int
    episodes: int
    conditions: list[BaselineCondition]


def worse_than(ci: Sequence[float], other_ci: Sequence[float]) -> str:
    """ "worse" when interval `ci` lies entirely above `other_ci`, "better" entirely below, else "~"."""
    return "worse" if ci[0] > other_ci[1] else "better" if ci[1] < other_ci[0] else "~"


def baseline_of_report(report: Mapping[str, Any], source: str) -> Baseline:
    """The Baseline of a SPEC §7 report dict; EvaluationError (loc ("baseline",)) when it is not one."""
    try:
        return Baseline(
            source=source,
            scenario_sha256=report["scenario_sha256"],
            policy_sha256=report["policy_sha256"],
            seed=report["seed"],
            episodes=report["episodes"],
            conditions=[
                BaselineCondition(
                    attack=c["attack"],
                    epsilon=c["epsilon"],
                    ect_mean=c["ect"]["mean"],
                    ect_ci95=c["ect"]["ci95"],
                    completion_rate=c["completion_rate"],
                    attack_settings=c.get("attack_settings") or {},
                )
                for c in report["conditions"]
            ],
        )
    except (KeyError, TypeError) as exc:
        raise EvaluationError(
            f"baseline {source}: not a harvest evaluation report (missing {exc})", loc=("baseline",)
        ) from None
    except ValidationError as exc:
        raise EvaluationError(f"baseline {source}: {first_error(exc, 'report')}", loc=("baseline",)) from None


def request_of(
    baseline: Baseline,
    scenario_sha256: str,
    *,
    attacks: Sequence[str] = (),
    epsilons: Sequence[float] = (),
    seed: int | None = None,
    episodes: int | None = None,
    attack_settings: Mapping[str, Mapping[str, Any]] | None = None,
) -> dict[str, Any]:
    """The challenger's attacks, epsilons, seed, episodes and attack_settings: the baseline's.
    Whatever is given must equal the baseline's (None / empty: take the baseline's).

    Raises:
        EvaluationError naming the field that differs (loc: that field).
    """
    where = f"baseline {baseline.source}"
    if scenario_sha256 != baseline.scenario_sha256:
        raise EvaluationError(
            f"{where} was evaluated on another scenario (sha256 {baseline.scenario_sha256[:12]}, this one "
            f"{scenario_sha256[:12]}): a comparison needs the same scenario",
            loc=("scenario",),
        )
    base_attacks = list(dict.fromkeys(c.attack for c in baseline.conditions if c.attack != "none"))
    base_epsilons = list(dict.fromkeys(c.epsilon for c in baseline.conditions if c.attack != "none"))
    planned = {(a, e) for a in base_attacks for e in base_epsilons}
    if planned != {(c.attack, c.epsilon) for c in baseline.conditions if c.attack != "none"}:
        raise EvaluationError(f"{where}: its conditions are not every attack at every epsilon", loc=("baseline",))
    settings = {c.attack: c.attack_settings for c in baseline.conditions if c.attack != "none" and c.attack_settings}
    wanted = {"attacks": base_attacks, "epsilons": base_epsilons, "seed": baseline.seed, "episodes": baseline.episodes}
    given = {
        "attacks": [a for a in attacks if a != "none"],
        "epsilons": [float(e) for e in epsilons],
        "seed": seed,
        "episodes": episodes,
    }
    for field, value in given.items():
        if value in (None, []):
            continue
        same = sorted(value) == sorted(wanted[field]) if isinstance(value, list) else value == wanted[field]
        if not same:
            raise EvaluationError(
                f"{field}: {value} is not the baseline's {wanted[field]}; a comparison runs the baseline's "
                f"conditions (leave {field} out to take them)",
                loc=(field,),
            )
    for name, given_settings in (attack_settings or {}).items():
        base = settings.get(name, {})
        if any(base.get(key) != value for key, value in given_settings.items()):
            raise EvaluationError(
                f"attack_settings of {name!r}: {dict(given_settings)} are not the baseline's {base}; a comparison runs "
                "the baseline's settings (leave them out to take them)",
                loc=("attack_settings", name),
            )
    return {**wanted, "attack_settings": settings or None}


def compare(conditions: Sequence[Any], baseline: Baseline) -> BaselineComparison:
    """The report's `baseline` block for its conditions (report.Condition), matched by (attack, epsilon).

    Raises:
        EvaluationError when a condition has no counterpart in the baseline.
    """
    by_key = {(c.attack, c.epsilon): c for c in baseline.conditions}
    rows: list[ComparedCondition] = []
    for condition in conditions:
        base = by_key.get((condition.attack, condition.epsilon))
        if base is None:
            raise EvaluationError(
                f"baseline {baseline.source} has no condition {condition.attack} at epsilon {condition.epsilon:g}"
            )
        if not base.ect_mean > 0:  # an ECT is positive: a report that says otherwise is not one
            raise EvaluationError(f"baseline {baseline.source}: mean ECT {base.ect_mean} is not positive")
        mean = condition.ect.mean
        rows.append(
            ComparedCondition(
                attack=condition.attack,
                epsilon=condition.epsilon,
                baseline_ect_mean=base.ect_mean,
                baseline_ect_ci95=base.ect_ci95,
                baseline_completion_rate=base.completion_rate,
                ect_mean=mean,
                ect_ci95=condition.ect.ci95,
                completion_rate=condition.completion_rate,
                delta=mean - base.ect_mean,
                relative_delta=mean / base.ect_mean - 1.0,
                verdict=worse_than(condition.ect.ci95, base.ect_ci95),
            )
        )
    return BaselineComparison(source=baseline.source, policy_sha256=baseline.policy_sha256, conditions=rows)


__all__ = [
    "Baseline",
    "BaselineComparison",
    "BaselineCondition",
    "ComparedCondition",
    "baseline_of_report",
    "compare",
    "request_of",
    "worse_than",
]
