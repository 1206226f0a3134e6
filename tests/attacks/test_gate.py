"""Gate verdicts on hand-built reports, gate parsing, the evaluator's use of the gate, and
the JUnit file."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import pytest

from harvest_core.errors import EvaluationError
from harvest_core.evaluation.evaluate import evaluate
from harvest_core.evaluation.gate import GateSpec, apply_gate, parse_gate
from harvest_core.evaluation.junit import write_junit
from harvest_core.evaluation.report import Condition, EctStats, Report, Trajectory
from tests.attacks.attack_helpers import moving_network, short


def condition(
    attack: str, epsilon: float, mean: float, upper: float | None = None, completion: float = 1.0, episodes: int = 100
) -> Condition:
    upper = mean if upper is None else upper
    return Condition(
        attack=attack,
        epsilon=epsilon,
        episodes=episodes,
        ect=EctStats(
            mean=mean, std=0.5, min=mean - 1, max=upper + 1, p50=mean, p95=upper, ci95=(2 * mean - upper, upper)
        ),
        completion_rate=completion,
        steps_mean=mean,
        hover_time_mean=0.0,
        travel_time_mean=0.0,
        target_completion_time_mean=[mean],
        degradation=0.0,
        action_shift_mean=0.0,
        sample_trajectory=Trajectory(positions=[[[0.0, 0.0]]], collected=[[0.0]]),
    )


def report(*conditions: Condition) -> Report:
    nominal = conditions[0].ect.mean
    for c in conditions:
        c.degradation = c.ect.mean / nominal - 1
    return Report(
        scenario_sha256="s" * 64,
        policy_sha256="p" * 64,
        seed=0,
        episodes=100,
        version="test",
        termination="data",
        conditions=list(conditions),
    )


def checks_by(result):
    return {(c.attack, c.epsilon, c.metric): c for c in result.checks}


def test_a_robust_policy_passes_with_one_check_per_condition_and_metric():
    r = report(
        condition("none", 0.0, 20.0, 20.4),
        condition("uniform", 0.05, 20.5, 21.0),
        condition("learned", 0.05, 21.0, 21.8),
    )
    result = apply_gate(r, parse_gate({"preset": "default"}))
    assert result.passed
    assert result.thresholds == {
        "preset": "default",
        "max_degradation": 0.1,
        "min_completion_rate": 0.95,
        "use_ci_bound": True,
    }
    # nominal: completion_rate; each attacked condition: degradation and completion_rate.
    assert sorted(checks_by(result)) == sorted(
        [
            ("none", 0.0, "completion_rate"),
            ("uniform", 0.05, "degradation"),
            ("uniform", 0.05, "completion_rate"),
            ("learned", 0.05, "degradation"),
            ("learned", 0.05, "completion_rate"),
        ]
    )
    learned = checks_by(result)[("learned", 0.05, "degradation")]
    assert learned.value == pytest.approx(21.8 / 20.0 - 1)  # upper CI bound, not the mean
    assert learned.threshold == 0.1


def test_the_ci_bound_is_pessimistic_and_can_be_switched_off():
    # Mean degradation 8% (within 10%), upper bound 12% (beyond).
    r = report(condition("none", 0.0, 20.0), condition("learned", 0.05, 21.6, 22.4))
    strict = apply_gate(r, parse_gate({"preset": "default"}))
    assert not strict.passed
    check = checks_by(strict)[("learned", 0.05, "degradation")]
    assert not check.passed and check.value == pytest.approx(0.12)
    assert "exceeds max_degradation 10.0%" in check.message and "more episodes" in check.message
    lenient = apply_gate(r, parse_gate({"preset": "default", "use_ci_bound": False}))
    assert lenient.passed
    assert checks_by(lenient)[("learned", 0.05, "degradation")].value == pytest.approx(0.08)


def test_completion_rate_fails_for_attacked_and_nominal_conditions():
    r = report(condition("none", 0.0, 20.0, completion=0.9), condition("pgd", 0.1, 20.0, completion=1.0))
    result = apply_gate(r, parse_gate({"min_completion_rate": 0.95}))
    assert not result.passed
    nominal = checks_by(result)[("none", 0.0, "completion_rate")]
    assert (
        not nominal.passed
        and nominal.value == 0.9
        and "90/100" in nominal.message
        and nominal.message.startswith("nominal")
    )
    assert checks_by(result)[("pgd", 0.1, "completion_rate")].passed


@pytest.mark.parametrize("rate", [1.0, 0.95, 0.0])
def test_a_completion_rate_equal_to_the_threshold_passes(rate):
    # min_completion_rate is a minimum: exactly at it passes (else min_completion_rate 1.0
    # could never pass), one episode below it fails.
    episodes = 20
    at = report(condition("none", 0.0, 10.0, completion=rate, episodes=episodes))
    checks = checks_by(apply_gate(at, GateSpec(max_degradation=None, min_completion_rate=rate)))
    assert checks["none", 0.0, "completion_rate"].passed
    if rate > 0:
        below = report(condition("none", 0.0, 10.0, completion=rate - 1 / episodes, episodes=episodes))
        checks = checks_by(apply_gate(below, GateSpec(max_degradation=None, min_completion_rate=rate)))
        assert not checks["none", 0.0, "completion_rate"].passed


def test_report_and_gate_share_one_degradation_rule():
    """One rule (report.degradation): a nominal mean ECT of 0 with an attacked one of 0 is no
    degradation for both; against a positive ECT it is undefined, and the gate fails it."""
    from harvest_core.evaluation.report import degradation

    assert degradation(12.0, 10.0) == pytest.approx(0.2)
    assert degradation(0.0, 0.0) == 0.0
    assert degradation(1.0, 0.0) is None
    assert degradation(float("inf"), 10.0) is None
    nothing_to_do = report(condition("none", 0.0, 1.0), condition("pgd", 0.1, 1.0))
    for c in nothing_to_do.conditions:
        c.ect = c.ect.model_copy(update={"mean": 0.0, "ci95": (0.0, 0.0)})
    check = checks_by(apply_gate(nothing_to_do, GateSpec(max_degradation=0.1)))["pgd", 0.1, "degradation"]
    assert check.passed and check.value == 0.0
    worse = nothing_to_do.model_copy(deep=True)
    worse.conditions[1].ect = worse.conditions[1].ect.model_copy(update={"mean": 1.0, "ci95": (1.0, 1.0)})
    check = checks_by(apply_gate(worse, GateSpec(max_degradation=0.1)))["pgd", 0.1, "degradation"]
    assert not check.passed and check.value is None and "undefined" in check.message


def test_max_ect_checks_every_condition_with_the_upper_bound():
    r = report(condition("none", 0.0, 20.0, 20.5), condition("uniform", 0.05, 20.2, 21.5))
    result = apply_gate(r, parse_gate({"max_ect": 21.0, "max_degradation": None, "min_completion_rate": None}))
    assert [(c.attack, c.metric, c.passed) for c in result.checks] == [("none", "ect", True), ("uniform", "ect", False)]
    assert not result.passed
    assert "21.5" in result.checks[1].message and "max_ect 21" in result.checks[1].message
    assert apply_gate(r, parse_gate({"max_ect": 21.0, "use_ci_bound": False})).passed


def test_only_the_thresholds_given_apply():
    # Degradation 50% and no completion: a gate on max_ect alone judges max_ect alone.
    r = report(condition("none", 0.0, 20.0), condition("uniform", 0.05, 30.0, completion=0.0))
    result = apply_gate(r, parse_gate({"max_ect": 100.0}))
    assert result.passed and {c.metric for c in result.checks} == {"ect"}
    assert result.thresholds == {"max_ect": 100.0, "use_ci_bound": True}


def test_a_preset_fills_only_what_is_not_given():
    assert parse_gate({"preset": "default", "max_degradation": 0.3}).thresholds() == {
        "preset": "default",
        "max_degradation": 0.3,
        "min_completion_rate": 0.95,
        "use_ci_bound": True,
    }
    assert parse_gate({"preset": "default", "min_completion_rate": None}).active() == ["max_degradation"]
    with pytest.raises(EvaluationError, match="preset"):
        parse_gate({"preset": "strict"})


@pytest.mark.parametrize("gate", [{}, {"use_ci_bound": False}, {"max_degradation": None, "min_completion_rate": None}])
def test_a_gate_without_thresholds_is_refused(gate):
    # It would pass every policy: a green pipeline that checked nothing.
    with pytest.raises(EvaluationError, match="no threshold"):
        parse_gate(gate)


def test_gate_needs_a_nominal_condition():
    with pytest.raises(EvaluationError, match="nominal"):
        apply_gate(report(condition("uniform", 0.05, 20.0)), GateSpec())


@pytest.mark.parametrize(
    ("gate", "needle"),
    [
        ({"max_degradation": "lots"}, "max_degradation"),
        ({"min_completion_rate": 1.5}, "min_completion_rate"),
        ({"max_ect": -1}, "max_ect"),
        ({"max_degradation": float("nan")}, "max_degradation"),
        ({"use_ci_bound": "yes"}, "use_ci_bound"),
        ({"max_degredation": 0.2}, "max_degredation"),
        ([0.1], "JSON object"),
    ],
)
def test_bad_gates_are_one_clear_line(gate, needle):
    with pytest.raises(EvaluationError, match=needle) as info:
        parse_gate(gate)
    assert "\n" not in str(info.value)


def test_the_default_preset_is_the_old_defaults():
    assert parse_gate({"preset": "default"}) == GateSpec(
        preset="default", max_degradation=0.1, min_completion_rate=0.95, use_ci_bound=True
    )


@pytest.fixture(scope="module")
def gated_report():
    from harvest_core.sim.scenario import load_scenario

    scenario = short(load_scenario("preset:paper-4-targets"), 12)
    bundle, _ = moving_network(scenario).to_bundle()
    # This policy never completes in 12 steps: the completion checks must fail.
    return evaluate(
        scenario,
        bundle,
        attacks=["uniform"],
        epsilons=[0.05, 0.1],
        episodes=4,
        gate={"preset": "default", "max_ect": 1000.0},
    )


def test_the_evaluator_attaches_the_verdict(gated_report):
    gate = gated_report["gate"]
    assert gate is not None and gate["passed"] is False
    failing = {(c["attack"], c["metric"]) for c in gate["checks"] if not c["passed"]}
    assert failing == {("none", "completion_rate"), ("uniform", "completion_rate")}
    assert len(gate["checks"]) == 1 * 2 + 2 * 3
    assert gated_report["ci_method"]


def test_the_evaluator_rejects_a_bad_gate_before_running():
    from harvest_core.policies.network import init_bundle
    from harvest_core.sim.scenario import load_scenario

    scenario = load_scenario("preset:paper-4-targets")
    with pytest.raises(EvaluationError, match="invalid gate"):
        evaluate(scenario, init_bundle(scenario), episodes=1, gate={"max_ect": "soon"})


def test_junit_has_one_testcase_per_check(gated_report, tmp_path):
    path = tmp_path / "gate.xml"
    write_junit(gated_report, path)
    root = ET.parse(path).getroot()
    checks = gated_report["gate"]["checks"]
    cases = root.findall("./testsuite/testcase")
    assert len(cases) == len(checks) == int(root.get("tests"))
    assert len({c.get("name") for c in cases}) == len(cases)
    failed = [c for c in cases if c.find("failure") is not None]
    assert len(failed) == sum(not c["passed"] for c in checks) == int(root.find("testsuite").get("failures"))
    messages = {c.find("failure").get("message") for c in failed}
    assert messages == {c["message"] for c in checks if not c["passed"]}
    # Same report, same bytes (no timestamps), so CI artifacts diff cleanly.
    again = tmp_path / "again.xml"
    write_junit(gated_report, again)
    assert again.read_bytes() == path.read_bytes()


def test_junit_without_a_gate_or_to_a_bad_path_is_a_clear_error(gated_report, tmp_path):
    with pytest.raises(EvaluationError, match="no gate"):
        write_junit({**gated_report, "gate": None}, tmp_path / "x.xml")
    with pytest.raises(EvaluationError, match="cannot write JUnit"):
        write_junit(gated_report, tmp_path / "missing" / "x.xml")


def test_the_effective_gate_is_in_the_report_junit_and_summary(gated_report, tmp_path):
    from harvest_cli.report_commands import summary_table

    thresholds = {"preset": "default", "max_degradation": 0.1, "min_completion_rate": 0.95, "max_ect": 1000.0}
    assert gated_report["gate"]["thresholds"] == {**thresholds, "use_ci_bound": True}
    path = tmp_path / "gate.xml"
    write_junit(gated_report, path)
    properties = {p.get("name"): p.get("value") for p in ET.parse(path).getroot().iter("property")}
    assert properties["gate.max_degradation"] == "0.1" and properties["gate.use_ci_bound"] == "true"
    assert properties["gate.preset"] == "default"
    table = summary_table(gated_report)
    assert "gate: max_degradation 0.1, min_completion_rate 0.95, max_ect 1000 (preset default;" in table
    failed = sum(not c["passed"] for c in gated_report["gate"]["checks"])
    assert f"gate FAILED ({failed} of 8 checks)" in table
