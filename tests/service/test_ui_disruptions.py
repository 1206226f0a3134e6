"""The dashboard's figures of a report with disruptions (SPEC §6b): their conditions get a chart
of their own (not the ε axis of the observation attacks), and the map draws a failure's worst case."""

from __future__ import annotations

from harvest_core.evaluation.evaluate import evaluate
from harvest_core.evaluation.report import Report
from harvest_core.policies.bundle import load_bundle
from harvest_core.sim.scenario import PRESETS
from service.ui.views import by_attack, evaluation_charts


def test_disruptions_get_their_own_chart_and_the_worst_case_is_on_the_map() -> None:
    scenario = PRESETS["paper-4-targets"]
    raw = evaluate(
        scenario,
        load_bundle("policies/paper-4-targets.safetensors"),
        attacks=["uniform", "failure"],
        epsilons=[0.05],
        attack_epsilons={"failure": [0.5]},
        episodes=2,
    )
    report = Report.model_validate(raw)
    failure = next(i for i, c in enumerate(report.conditions) if c.attack == "failure")
    assert report.conditions[failure].worst_case is not None
    assert set(by_attack(report)) == {"uniform"}  # the ε chart: observation attacks only
    charts = evaluation_charts(report, scenario.model_dump(mode="json"), failure)
    assert "failure ε=0.5" in str(charts["disruptions"])
    worst = report.conditions[failure].worst_case
    label = "(worst case)" if worst.trajectory is not None else "failure ε=0.5"
    assert label in str(charts["map"])


def test_the_new_evaluation_form_takes_an_attacks_own_epsilons() -> None:
    import pytest

    from service.ui.form_body import attack_epsilons_of

    assert attack_epsilons_of("delay: 1 2; failure: 0.5") == {"delay": [1.0, 2.0], "failure": [0.5]}
    assert attack_epsilons_of("  ") == {}
    with pytest.raises(ValueError, match="NAME: E E"):
        attack_epsilons_of("delay 1 2")
