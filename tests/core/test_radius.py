"""Robustness radius: bisection brackets the boundary to the tolerance, the evaluator's
radius is consistent with its own probes, and the certified radius with the certificate."""

from __future__ import annotations

import pytest

from harvest_core.errors import EvaluationError
from harvest_core.evaluation.evaluate import check_request, evaluate
from harvest_core.evaluation.radius import RadiusSpec, bisect, expected_probes
from harvest_core.policies.network import init_network
from harvest_core.sim.scenario import Scenario, load_scenario
from harvest_core.verify.certify import certify_action_shift


@pytest.mark.parametrize("boundary", [0.0, 0.0001, 0.0731, 0.19999, 0.2, 0.5])
def test_bisection_brackets_a_threshold_to_the_tolerance(boundary):
    spec = RadiusSpec(attack="pgd", max_epsilon=0.2, tolerance=0.001)
    radius, (lo, hi), probes = bisect(lambda e: (e <= boundary, None), spec)
    assert radius == lo
    if boundary >= 0.2:
        assert (lo, hi) == (0.2, None)
    else:
        assert lo <= boundary < hi and hi - lo <= spec.tolerance
    assert len(probes) <= expected_probes(spec)
    assert all(p.passed == (p.epsilon <= boundary) for p in probes)


@pytest.mark.parametrize("passes_at_max", [True, False])
def test_a_tolerance_covering_the_range_is_one_probe(passes_at_max):
    """[0, max_epsilon] is already narrower than the tolerance: the search probes max_epsilon
    alone (issue 28: the request was refused though the schema allowed it)."""
    spec = check_request([], [], radius={"attack": "pgd", "max_epsilon": 0.2, "tolerance": 0.3}).radius
    assert spec is not None and expected_probes(spec) == 1
    radius, bracket, probes = bisect(lambda e: (passes_at_max, None), spec)
    assert [p.epsilon for p in probes] == [0.2]
    assert (radius, bracket) == ((0.2, (0.2, None)) if passes_at_max else (0.0, (0.0, 0.2)))


def test_a_failing_nominal_condition_has_radius_zero():
    spec = RadiusSpec(attack="pgd")
    assert bisect(lambda e: (True, None), spec, start_passes=False)[:2] == (0.0, (0.0, 0.0))


def test_bad_radius_requests_are_clear_errors():
    for bad, pattern in (
        ({"attack": "none"}, "none"),
        ({"attack": "nope"}, "unknown attack"),
        ({"attack": "pgd", "max_epsilon": -1}, "max_epsilon"),
        ("pgd", "JSON object"),
    ):
        with pytest.raises(EvaluationError, match=pattern):
            check_request([], [], radius=bad)
    # Settings for the radius's attack are accepted although it is not in `attacks`.
    assert check_request([], [], {"pgd": {"steps": 3}}, radius={"attack": "pgd"}).settings["pgd"].steps == 3


def test_evaluate_reports_a_radius_consistent_with_its_probes_and_the_certificate():
    base = load_scenario("preset:paper-4-targets")
    scenario = Scenario.model_validate({**base.model_dump(), "max_steps": 15})
    net = init_network(scenario, hidden=(16, 16), seed=2)
    import torch

    with torch.no_grad():
        net.actor[-1].weight.mul_(300)
        net.actor[-1].bias[0::2] = 0.6
    bundle, _ = net.to_bundle()
    gate = {"max_degradation": 0.05, "min_completion_rate": None, "max_certified_action_shift": 0.05}
    report = evaluate(
        scenario, bundle, episodes=2, gate=gate, radius={"attack": "uniform", "max_epsilon": 0.4, "tolerance": 0.02}
    )
    r = report["robustness_radius"]
    assert [c["attack"] for c in report["conditions"]] == ["none"]
    lo, hi = r["bracket"]
    assert r["robustness_radius"] == lo
    passed = {p["epsilon"]: p["passed"] for p in r["probes"]}
    assert hi is None or (passed[hi] is False and hi - lo <= 0.02)
    assert lo == 0.0 or passed[lo]
    # Certified radius: the certificate at its lower end is within the bound, at its upper end not.
    c_lo, c_hi = r["certified_bracket"]
    assert r["certified_max_shift"] == 0.05 and r["certified_radius"] == c_lo
    states = torch.tensor(
        [
            [*sum(p, []), *d]
            for p, d in zip(
                report["conditions"][0]["sample_trajectory"]["positions"][:-1],
                report["conditions"][0]["sample_trajectory"]["collected"][:-1],
                strict=True,
            )
        ],
        dtype=torch.float64,
    )
    assert float(certify_action_shift(net, states, c_lo, scenario.rho_max).bound.max()) <= 0.05
    assert c_hi is not None and float(certify_action_shift(net, states, c_hi, scenario.rho_max).bound.max()) > 0.05
    assert (
        evaluate(
            scenario, bundle, episodes=2, gate=gate, radius={"attack": "uniform", "max_epsilon": 0.4, "tolerance": 0.02}
        )
        == report
    )


def test_a_gate_with_max_optimality_gap_still_probes_the_radius():
    # The radius's gate judged reports without the reference block: the optimality check then
    # failed on the nominal condition, and the radius was 0.0 with no probes.
    from harvest_core.planning.gap import BestKnown

    base = load_scenario("preset:paper-4-targets")
    scenario = Scenario.model_validate({**base.model_dump(), "max_steps": 15})
    bundle, _ = init_network(scenario, hidden=(8,), seed=1).to_bundle()
    radius = {"attack": "uniform", "max_epsilon": 0.2, "tolerance": 0.05}
    report = evaluate(
        scenario,
        bundle,
        episodes=2,
        gate={"max_optimality_gap": 1e6, "max_degradation": 1.0},
        radius=radius,
        reference=lambda s: BestKnown(1.0, "test"),
    )
    assert report["gate"]["passed"]
    r = report["robustness_radius"]
    assert r["probes"], "the radius made no probe"
    assert r["robustness_radius"] > 0.0
