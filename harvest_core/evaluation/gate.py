"""The gate verdict: thresholds a report must meet for a CI pipeline to pass a policy.

`parse_gate(dict) -> GateSpec` validates the thresholds; `judge(conditions, spec, reference,
baseline)` (and `apply_gate(report, spec)` on a whole report) makes one `GateCheck` per
condition and active metric. Only the thresholds given apply: a gate is what it says, so a CI
pipeline never fails on a threshold nobody wrote down. `"preset": "default"` asks for the usual
pair (DEFAULT_THRESHOLDS: max_degradation 0.1, min_completion_rate 0.95); a threshold given
beside it wins (null switches one off). A gate with no threshold at all is refused: it would
pass every policy. The report's `gate.thresholds` is the gate that applied.

- `degradation` (attacked conditions): mean ECT / nominal mean ECT - 1 <= max_degradation
  (report.degradation, the rule the report's own field follows; undefined, and failed, where
  the nominal mean ECT is 0 and the condition's is not).
- `completion_rate` (every condition, nominal included): share of episodes done within
  max_steps >= min_completion_rate. The report has no interval for it, so it is always the
  observed rate.
- `ect` (every condition, when max_ect is set): mean ECT <= max_ect.
- `optimality_gap` (nominal, when max_optimality_gap is set; needs the report's `reference`):
  nominal mean ECT / best known ECT - 1 <= max_optimality_gap. Judged on the mean: the
  nominal episodes are deterministic, so there is no interval to take.
- `relative_increase` (every condition, when max_relative_increase is set; needs the report's
  `baseline`): ECT / baseline mean ECT - 1 <= max_relative_increase, the challenger against
  the champion on the same condition.
- `worse_conditions` (one check, on the nominal condition, when max_worse_conditions is set;
  needs the `baseline`): how many conditions are worse than the baseline's (their 95% interval
  entirely above it: harvest_core.evaluation.baseline.worse_than) <= max_worse_conditions.
- `certified_action_shift` (attacked conditions, when max_certified_action_shift is set): the
  condition's certified bound on the action shift (SPEC §6) <= the threshold. A proof, not a
  measurement: it holds for every perturbation in the ball on the nominal trajectory's states,
  whatever the attack, so it needs no interval. Only observation attacks have one: a
  disruption (SPEC §6b) moves no observation within a ball, so it gets no such check.
- `certified_ect` (every condition, when max_certified_ect is set; needs certify_ect): the
  condition's certified worst-case ECT (SPEC §6c) <= the threshold; null (not proved) fails.

Under a disruption, every message names it as a drone operator meets it in the field
("telemetry arriving 2 steps late", "a drone lost 50% of the way through the mission"):
the attack's `in_the_field` words.

With use_ci_bound (default) the ECT checks use the pessimistic end of the 95% interval of the
mean: degradation_bound = ci95_upper / nominal_mean - 1, and ci95_upper <= max_ect. A policy
then passes only if the evidence says it is good enough, so a gate cannot be passed by luck
with few episodes; more episodes narrow the interval.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from harvest_core.errors import EvaluationError, settings_object
from harvest_core.evaluation.report import Condition, GateCheck, GateResult, Reference, Report, degradation
from harvest_wire.report import BaselineComparison
from harvest_wire.specs import DEFAULT_THRESHOLDS as DEFAULT_THRESHOLDS
from harvest_wire.specs import GateSpec as GateSpec


def describe_thresholds(thresholds: dict[str, Any]) -> str:
    """One line naming the gate that applied (a report's gate.thresholds), for the summary
    table, the JUnit file and the dashboard: "max_degradation 0.1, min_completion_rate 0.95
    (preset default; ECT judged by the upper 95% bound)"."""
    if not thresholds:
        return "thresholds not recorded (a report from before they were)"
    named = [f"{k} {v:g}" for k, v in thresholds.items() if k not in ("preset", "use_ci_bound")]
    notes = [f"preset {thresholds['preset']}"] if "preset" in thresholds else []
    notes.append(
        "ECT judged by the upper 95% bound" if thresholds.get("use_ci_bound", True) else "ECT judged by the mean"
    )
    return f"{', '.join(named)} ({'; '.join(notes)})"


def parse_gate(data: Any) -> GateSpec:
    """Validate a gate given as a dict; EvaluationError with one line, and `loc`, naming the
    field. A gate without any threshold is refused: it would pass whatever the report says."""
    spec = settings_object(data, GateSpec, "gate", "with thresholds")
    if not spec.active():
        names = ", ".join(n for n in GateSpec.model_fields if n not in ("preset", "use_ci_bound"))
        raise EvaluationError(
            f'invalid gate: no threshold given; set at least one of {names}, or "preset": "default" '
            "(max_degradation 0.1, min_completion_rate 0.95)",
            loc=(),
            type="missing",
        )
    return spec


def _ect_value(condition: Condition, spec: GateSpec) -> tuple[float, str]:
    """The ECT the checks judge, and how to name it in a message."""
    if spec.use_ci_bound:
        return (
            condition.ect.ci95[1],
            f"upper 95% bound of mean ECT {condition.ect.ci95[1]:.4g} (mean {condition.ect.mean:.4g}, "
            f"{condition.episodes} episodes)",
        )
    return condition.ect.mean, f"mean ECT {condition.ect.mean:.4g}"


def _check(
    condition: Condition, metric: str, value: float | None, threshold: float, passed: bool, message: str
) -> GateCheck:
    """One check of one condition (the nominal one for the report-wide checks)."""
    return GateCheck(
        attack=condition.attack,
        epsilon=condition.epsilon,
        metric=metric,
        value=value,
        threshold=threshold,
        passed=passed,
        message=message,
    )


def _named(condition: Condition) -> str:
    """How a check names its condition: its label, and for a disruption what it means in the field."""
    from harvest_core.attacks import ATTACKS  # here: the registry imports torch, parse_gate must not

    attack = ATTACKS.get(condition.attack)
    if attack is None or attack.target == "observation":
        return condition.label
    return f"{condition.label} (in the field: {attack.in_the_field(condition.epsilon)})"


def _degradation_check(condition: Condition, nominal: Condition, spec: GateSpec, threshold: float) -> GateCheck:
    label = _named(condition)
    base = nominal.ect.mean
    ect, named = _ect_value(condition, spec)
    value = degradation(ect, base)
    if value is None:
        return _check(
            condition,
            "degradation",
            None,
            threshold,
            False,
            f"{label}: degradation is undefined because the nominal mean ECT is {base:.4g}; check the nominal "
            "condition",
        )
    kind = "degradation bound" if spec.use_ci_bound else "degradation"
    passed = value <= threshold
    if passed:
        message = (
            f"{label}: {kind} {value:+.2%} is within max_degradation {threshold:.1%} ({named} vs nominal {base:.4g})"
        )
    else:
        advice = "make the policy robust at this epsilon (e.g. SR²L smoothing), or relax max_degradation"
        if label != condition.label:  # a disruption: smoothing the observation does not address it
            advice = "train the policy under this disruption (or a mixture of them), or relax max_degradation"
        mean_degradation = degradation(condition.ect.mean, base)
        if spec.use_ci_bound and mean_degradation is not None and mean_degradation <= threshold:
            advice = (
                "the mean is within the limit but the interval is not: run more episodes to narrow it, or " + advice
            )
        message = (
            f"{label}: {kind} {value:+.2%} exceeds max_degradation {threshold:.1%} ({named} vs nominal "
            f"{base:.4g}); {advice}"
        )
    return _check(condition, "degradation", value, threshold, passed, message)


def _completion_check(condition: Condition, threshold: float) -> GateCheck:
    label, value = _named(condition), condition.completion_rate
    done = round(value * condition.episodes)
    passed = math.isfinite(value) and value >= threshold
    if passed:
        message = (
            f"{label}: completion rate {value:.1%} ({done}/{condition.episodes} episodes) meets "
            f"min_completion_rate {threshold:.1%}"
        )
    else:
        message = (
            f"{label}: completion rate {value:.1%} ({done}/{condition.episodes} episodes) is below "
            f"min_completion_rate {threshold:.1%}; "
            'episodes run out of max_steps before every target is complete (under termination "arrival", also '
            "before every agent is home); inspect the sample trajectory of this condition"
        )
    return _check(condition, "completion_rate", value, threshold, passed, message)


def _max_ect_check(condition: Condition, spec: GateSpec, threshold: float) -> GateCheck:
    label = _named(condition)
    value, named = _ect_value(condition, spec)
    passed = math.isfinite(value) and value <= threshold
    verdict = "is within" if passed else "exceeds"
    message = f"{label}: {named} {verdict} max_ect {threshold:.4g}"
    if not passed:
        message += "; the mission takes too long under this condition: improve the policy or raise max_ect"
    return _check(condition, "ect", value, threshold, passed, message)


def _optimality_check(ref: Reference | None, nominal: Condition, threshold: float) -> GateCheck:
    if ref is None:
        return _check(
            nominal,
            "optimality_gap",
            None,
            threshold,
            False,
            "nominal: max_optimality_gap is set but the report has no reference; evaluate with --reference",
        )
    value = ref.optimality_gap
    passed = math.isfinite(value) and value <= threshold
    verdict = "is within" if passed else "exceeds"
    message = (
        f"nominal: optimality gap {value:+.2%} (mean ECT {nominal.ect.mean:.4g} vs best known "
        f"{ref.best_known_ect:.4g}) "
        f"{verdict} max_optimality_gap {threshold:.1%}"
    )
    if not passed:
        message += (
            "; the policy is far from the best known plan: train it longer or better, or relax max_optimality_gap"
        )
    if ref.warning:
        message += f"; warning: {ref.warning}"
    return _check(nominal, "optimality_gap", value, threshold, passed, message)


def _no_baseline(condition: Condition, metric: str, field: str, threshold: float) -> GateCheck:
    return _check(
        condition,
        metric,
        None,
        threshold,
        False,
        f"{condition.label}: {field} is set but the report has no baseline; evaluate with --baseline",
    )


def _relative_check(
    baseline: BaselineComparison | None, condition: Condition, spec: GateSpec, threshold: float
) -> GateCheck:
    if baseline is None:
        return _no_baseline(condition, "relative_increase", "max_relative_increase", threshold)
    label = condition.label
    base = next(b for b in baseline.conditions if (b.attack, b.epsilon) == (condition.attack, condition.epsilon))
    ect, named = _ect_value(condition, spec)
    value = ect / base.baseline_ect_mean - 1.0
    passed = math.isfinite(value) and value <= threshold
    verdict = "is within" if passed else "exceeds"
    message = (
        f"{label}: increase over the baseline {value:+.2%} {verdict} max_relative_increase {threshold:.1%} ({named} "
        f"vs baseline mean {base.baseline_ect_mean:.4g})"
    )
    if not passed:
        message += "; the challenger is slower than the baseline here: keep the baseline, or relax the threshold"
    return _check(condition, "relative_increase", value, threshold, passed, message)


def _worse_check(baseline: BaselineComparison | None, nominal: Condition, threshold: int) -> GateCheck:
    if baseline is None:
        return _no_baseline(nominal, "worse_conditions", "max_worse_conditions", threshold)
    worse = [c for c in baseline.conditions if c.verdict == "worse"]
    passed = len(worse) <= threshold
    names = ", ".join("nominal" if c.attack == "none" else f"{c.attack} at epsilon {c.epsilon:g}" for c in worse)
    message = (
        f"{len(worse)} of {len(baseline.conditions)} conditions worse than the baseline (95% interval entirely "
        f"above it){': ' + names if names else ''}; max_worse_conditions {threshold}"
    )
    return _check(nominal, "worse_conditions", float(len(worse)), threshold, passed, message)


def _certified_check(condition: Condition, threshold: float) -> GateCheck:
    label, value = condition.label, condition.certified_action_shift_max
    passed = value is not None and math.isfinite(value) and value <= threshold
    if value is None:
        message = f"{label}: no certified bound was computed for this condition"
    elif passed:
        message = (
            f"{label}: certified action shift {value:.4g} is within max_certified_action_shift {threshold:.4g} "
            "(proved for every perturbation in the ball on the nominal trajectory)"
        )
    else:
        message = (
            f"{label}: certified action shift {value:.4g} exceeds max_certified_action_shift {threshold:.4g}; "
            "the bound is not a measured attack, "
            "so the policy may still be fine: make it smoother (SR²L) to prove a smaller bound, or relax the threshold"
        )
    return _check(condition, "certified_action_shift", value, threshold, passed, message)


def _certified_ect_check(condition: Condition, threshold: float) -> GateCheck:
    label, value = condition.label, condition.certified_ect_max
    passed = value is not None and math.isfinite(value) and value <= threshold
    if "certified_ect_max" not in condition.model_fields_set:
        message = f"{label}: no certified ECT was computed; evaluate with --certify-ect"
    elif value is None:
        message = (
            f"{label}: the certified ECT is not proved ({condition.certified_ect_reason}); max_certified_ect "
            f"{threshold:.4g} cannot be shown: lower epsilon or make the policy smoother"
        )
    elif passed:
        message = (
            f"{label}: certified ECT {value:.4g} is within max_certified_ect {threshold:.4g} (proved for every "
            "perturbation sequence within epsilon)"
        )
    else:
        message = (
            f"{label}: certified ECT {value:.4g} exceeds max_certified_ect {threshold:.4g}; the bound is an upper "
            "bound, not an attack, so the true worst case may be lower: make the policy smoother, or relax the "
            "threshold"
        )
    return _check(condition, "certified_ect", value, threshold, passed, message)


def apply_gate(report: Report, spec: GateSpec) -> GateResult:
    """The gate's verdict on a report: `judge` on its conditions, reference and baseline."""
    return judge(report.conditions, spec, report.reference, report.baseline)


def judge(
    conditions: Sequence[Condition],
    spec: GateSpec,
    reference: Reference | None = None,
    baseline: BaselineComparison | None = None,
) -> GateResult:
    """One check per condition and active metric, in the conditions' order; the gate passes
    when every check does. `reference`: the report's reference block, which max_optimality_gap
    needs; `baseline`: its baseline block, which max_relative_increase and max_worse_conditions
    need (every condition must be in it). EvaluationError without a nominal condition, the
    baseline of the degradation."""
    from harvest_core.attacks import ATTACKS  # here: the registry imports torch, parse_gate must not

    nominal = next((c for c in conditions if c.is_nominal), None)
    if nominal is None:
        raise EvaluationError(
            "the report has no nominal condition ('none', epsilon 0); the gate needs it as the baseline"
        )
    checks: list[GateCheck] = []
    for condition in conditions:
        attacked = condition is not nominal
        if attacked and spec.max_degradation is not None:
            checks.append(_degradation_check(condition, nominal, spec, spec.max_degradation))
        if spec.min_completion_rate is not None:
            checks.append(_completion_check(condition, spec.min_completion_rate))
        if spec.max_ect is not None:
            checks.append(_max_ect_check(condition, spec, spec.max_ect))
        if not attacked and spec.max_optimality_gap is not None:
            checks.append(_optimality_check(reference, condition, spec.max_optimality_gap))
        observed = condition.attack in ATTACKS and ATTACKS[condition.attack].target == "observation"
        if attacked and observed and spec.max_certified_action_shift is not None:
            checks.append(_certified_check(condition, spec.max_certified_action_shift))
        if spec.max_certified_ect is not None:
            checks.append(_certified_ect_check(condition, spec.max_certified_ect))
        if spec.max_relative_increase is not None:
            checks.append(_relative_check(baseline, condition, spec, spec.max_relative_increase))
        if not attacked and spec.max_worse_conditions is not None:
            checks.append(_worse_check(baseline, condition, spec.max_worse_conditions))
    return GateResult(passed=all(c.passed for c in checks), checks=checks, thresholds=spec.thresholds())


__all__ = ["DEFAULT_THRESHOLDS", "GateSpec", "apply_gate", "describe_thresholds", "judge", "parse_gate"]
