"""Champion against challenger: the challenger runs the baseline's conditions, the report's
baseline block holds both columns and the deltas, and the gate's relative thresholds judge it."""

from __future__ import annotations

import pytest

from harvest_core.errors import EvaluationError
from harvest_core.evaluation.baseline import baseline_of_report, request_of, worse_than
from harvest_core.evaluation.evaluate import check_request, evaluate
from harvest_core.sim.scenario import load_scenario, scenario_sha256
from tests.attacks.attack_helpers import moving_network, short

REQUEST = {"attacks": ["uniform"], "epsilons": [0.05, 0.1], "episodes": 4, "seed": 3}


@pytest.fixture(scope="module")
def scenario():
    return short(load_scenario("preset:paper-4-targets"), 40)


@pytest.fixture(scope="module")
def champion(scenario):
    bundle, _ = moving_network(scenario, seed=0).to_bundle()
    return evaluate(scenario, bundle, **REQUEST)


def test_the_same_policy_against_itself_has_zero_deltas(scenario, champion):
    bundle, _ = moving_network(scenario, seed=0).to_bundle()
    base = baseline_of_report(champion, "champion.json")
    gate = {"max_relative_increase": 0.5, "max_worse_conditions": 0, "use_ci_bound": False}
    report = evaluate(scenario, bundle, **REQUEST, gate=gate, baseline=base)
    rows = report["baseline"]["conditions"]
    assert [(r["attack"], r["epsilon"]) for r in rows] == [(c["attack"], c["epsilon"]) for c in champion["conditions"]]
    assert all(r["delta"] == 0.0 and r["relative_delta"] == 0.0 and r["verdict"] == "~" for r in rows)
    assert report["gate"]["passed"]
    assert {c["metric"] for c in report["gate"]["checks"]} == {"relative_increase", "worse_conditions"}
    assert report["conditions"] == champion["conditions"]


def test_a_slower_challenger_fails_relative_to_the_champion(scenario, champion):
    # A policy that barely moves: every condition slower than the champion's.
    slow = moving_network(scenario, seed=0)
    import torch

    with torch.no_grad():
        slow.actor[-1].bias[0::2] = -3.0
    bundle, _ = slow.to_bundle()
    base = baseline_of_report(champion, "champion.json")
    report = evaluate(
        scenario, bundle, **REQUEST, gate={"max_relative_increase": 0.05, "max_worse_conditions": 1}, baseline=base
    )
    by = {(c["attack"], c["epsilon"]): c for c in report["conditions"]}
    for row in report["baseline"]["conditions"]:
        mine = by[(row["attack"], row["epsilon"])]["ect"]["mean"]
        theirs = next(
            c for c in champion["conditions"] if (c["attack"], c["epsilon"]) == (row["attack"], row["epsilon"])
        )
        assert row["delta"] == pytest.approx(mine - theirs["ect"]["mean"])
        assert row["relative_delta"] == pytest.approx(mine / theirs["ect"]["mean"] - 1)
        assert row["verdict"] == worse_than(by[(row["attack"], row["epsilon"])]["ect"]["ci95"], theirs["ect"]["ci95"])
    assert not report["gate"]["passed"]
    failed = [c for c in report["gate"]["checks"] if not c["passed"]]
    assert {c["metric"] for c in failed} >= {"relative_increase"}
    assert all("baseline" in c["message"] for c in failed)
    worse = next(c for c in report["gate"]["checks"] if c["metric"] == "worse_conditions")
    assert worse["value"] == sum(r["verdict"] == "worse" for r in report["baseline"]["conditions"])


def test_the_request_is_the_baselines(scenario, champion):
    base = baseline_of_report(champion, "champion.json")
    sha = scenario_sha256(scenario)
    taken = request_of(base, sha)
    assert taken == {**REQUEST, "attack_settings": taken["attack_settings"]}
    assert request_of(base, sha, attacks=["none", "uniform"], epsilons=[0.1, 0.05], seed=3)["seed"] == 3
    for given, field in (({"seed": 4}, "seed"), ({"episodes": 5}, "episodes"), ({"attacks": ["pgd"]}, "attacks")):
        with pytest.raises(EvaluationError, match=field) as info:
            request_of(base, sha, **given)
        assert info.value.loc == (field,)
    with pytest.raises(EvaluationError, match="another scenario"):
        request_of(base, scenario_sha256(short(scenario, 41)))
    with pytest.raises(EvaluationError, match="attack_settings"):
        request_of(base, sha, attack_settings={"uniform": {"support": "positive"}})
    with pytest.raises(EvaluationError, match="not a harvest evaluation report"):
        baseline_of_report({"conditions": []}, "x.json")


def test_relative_thresholds_need_a_baseline():
    with pytest.raises(EvaluationError, match="baseline") as info:
        check_request([], [], gate={"max_worse_conditions": 0}, baseline=False)
    assert info.value.loc == ("gate", "max_worse_conditions")
