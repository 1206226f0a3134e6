"""The report's `reference` block (SPEC v2 §7) and the gate's max_optimality_gap."""

from __future__ import annotations

import pytest

from harvest_core.errors import EvaluationError
from harvest_core.evaluation.evaluate import evaluate
from harvest_core.planning.bounds import lower_bound
from harvest_core.planning.gap import BestKnown, reference_block
from harvest_core.sim.scenario import PRESETS

PAPER4 = PRESETS["paper-4-targets"]


def test_block_has_the_spec_fields_and_gaps() -> None:
    block = reference_block(PAPER4, 15.0, BestKnown(14.0, "a plan"))
    assert block["best_known_ect"] == 14.0 and block["best_known_source"] == "a plan"
    assert block["optimality_gap"] == pytest.approx(15.0 / 14.0 - 1)
    assert block["lower_bound"] == lower_bound(PAPER4)
    assert block["lower_bound_gap"] == pytest.approx(15.0 / lower_bound(PAPER4) - 1)


def test_block_has_the_proved_bound_and_its_gap_when_the_reference_has_one() -> None:
    assert "proved_lower_bound" not in reference_block(PAPER4, 15.0, BestKnown(14.0, "a plan"))
    block = reference_block(PAPER4, 15.0, BestKnown(14.0, "a plan", 13.5))
    assert block["proved_lower_bound"] == 13.5
    assert block["proved_optimality_gap"] == pytest.approx(15.0 / 13.5 - 1)
    # Never below the simple bound, and kept when the policy beats the plan.
    assert reference_block(PAPER4, 15.0, BestKnown(14.0, "a plan", 1.0))["proved_lower_bound"] == lower_bound(PAPER4)
    assert reference_block(PAPER4, 13.8, BestKnown(14.0, "a plan", 13.5))["proved_lower_bound"] == 13.5


def test_a_policy_better_than_the_plan_is_the_best_known() -> None:
    block = reference_block(PAPER4, 13.0, BestKnown(14.0, "a plan"))
    assert block["best_known_ect"] == 13.0 and block["optimality_gap"] == 0.0
    assert "this policy" in block["best_known_source"]
    # A gap of 0 by construction says nothing: the block says so.
    assert "no better than this policy's" in block["warning"] and "--reference-time-limit" in block["warning"]
    assert "warning" not in reference_block(PAPER4, 15.0, BestKnown(14.0, "a plan"))


def test_a_gap_gate_passing_on_the_policy_itself_warns(moving_bundle) -> None:
    report = run(moving_bundle, lambda scenario: BestKnown(1e6, "a short plan"), gate={"max_optimality_gap": 0.0})
    assert report["reference"]["optimality_gap"] == 0.0 and report["gate"]["passed"]
    (check,) = report["gate"]["checks"]
    assert "warning: the reference plan (ECT 1e+06, a short plan) is no better" in check["message"]


def run(bundle, reference, gate=None):
    return evaluate(PAPER4, bundle, episodes=2, seed=0, reference=reference, gate=gate)


def test_evaluate_adds_the_reference_only_when_asked(moving_bundle) -> None:
    assert "reference" not in run(moving_bundle, None)
    report = run(moving_bundle, lambda scenario: BestKnown(11.0, "fixed"))
    nominal = report["conditions"][0]["ect"]["mean"]
    assert report["reference"]["optimality_gap"] == pytest.approx(nominal / min(11.0, nominal) - 1)


def test_gate_on_the_optimality_gap(moving_bundle) -> None:
    report = run(moving_bundle, lambda scenario: BestKnown(11.0, "fixed"))
    gap = report["reference"]["optimality_gap"]
    assert gap > 0.01
    tight = run(
        moving_bundle,
        lambda scenario: BestKnown(11.0, "fixed"),
        gate={"max_optimality_gap": gap / 2, "max_degradation": None},
    )
    loose = run(
        moving_bundle,
        lambda scenario: BestKnown(11.0, "fixed"),
        gate={"max_optimality_gap": gap * 2, "max_degradation": None},
    )
    (check,) = [c for c in tight["gate"]["checks"] if c["metric"] == "optimality_gap"]
    assert not check["passed"] and "exceeds max_optimality_gap" in check["message"]
    assert [c["passed"] for c in loose["gate"]["checks"] if c["metric"] == "optimality_gap"] == [True]


def test_gap_threshold_without_a_reference_is_refused(moving_bundle) -> None:
    with pytest.raises(EvaluationError, match="--reference"):
        run(moving_bundle, None, gate={"max_optimality_gap": 0.1})
