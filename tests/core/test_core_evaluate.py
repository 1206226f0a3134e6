"""SPEC §6-7: the evaluator's determinism, its conditions, and the report's structure."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from harvest_core import __version__
from harvest_core.attacks import ATTACKS
from harvest_core.attacks.base import Attack, NoSettings
from harvest_core.errors import BudgetViolation, BundleError, EvaluationCancelled, EvaluationError
from harvest_core.evaluation.evaluate import evaluate
from harvest_core.policies.network import init_network
from harvest_core.sim.scenario import PRESETS, parse_scenario, scenario_sha256
from harvest_core.sim.simulate import simulate

PAPER4 = PRESETS["paper-4-targets"]
EPISODES = 5

SPEC_REPORT_KEYS = {
    "scenario_sha256",
    "policy_sha256",
    "seed",
    "episodes",
    "version",
    "conditions",
    "gate",
    "termination",
}
SPEC_CONDITION_KEYS = {
    "attack",
    "epsilon",
    "episodes",
    "ect",
    "completion_rate",
    "steps_mean",
    "hover_time_mean",
    "travel_time_mean",
    "target_completion_time_mean",
    "degradation",
    "sample_trajectory",
}
# Documented additions of this implementation (README, report.py); anything else is a change.
EXTRA_REPORT_KEYS = {"ci_method"}  # robustness_radius and reference only when asked for
EXTRA_CONDITION_KEYS = {
    "action_shift_mean",
    "action_shift_max",
    "certified_action_shift_max",
    "certified_action_shift_ibp_max",
    "attack_settings",
    "diagnostics",
}
ECT_KEYS = {"mean", "std", "min", "max", "p50", "p95", "ci95"}


@pytest.fixture(scope="module")
def report(moving_bundle):
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return evaluate(PAPER4, moving_bundle, attacks=["uniform"], epsilons=[0.05, 0.1], episodes=EPISODES, seed=3)
    finally:
        torch.set_num_threads(before)


def condition(rep, attack: str, epsilon: float):
    (found,) = [c for c in rep["conditions"] if c["attack"] == attack and c["epsilon"] == epsilon]
    return found


def test_same_seed_gives_the_same_report_bit_for_bit(moving_bundle, report) -> None:
    again = evaluate(PAPER4, moving_bundle, attacks=["uniform"], epsilons=[0.05, 0.1], episodes=EPISODES, seed=3)
    assert again == report
    assert json.dumps(again, sort_keys=True) == json.dumps(report, sort_keys=True)


def test_different_seed_gives_different_uniform_numbers(moving_bundle, report) -> None:
    other = evaluate(PAPER4, moving_bundle, attacks=["uniform"], epsilons=[0.05], episodes=EPISODES, seed=4)
    a, b = condition(report, "uniform", 0.05), condition(other, "uniform", 0.05)
    assert a["ect"]["mean"] != b["ect"]["mean"]
    assert a["sample_trajectory"] != b["sample_trajectory"]
    # The nominal condition has no randomness at all.
    assert condition(other, "none", 0.0)["ect"] == condition(report, "none", 0.0)["ect"]


def test_condition_does_not_depend_on_the_other_epsilons(moving_bundle, report) -> None:
    alone = evaluate(PAPER4, moving_bundle, attacks=["uniform"], epsilons=[0.1], episodes=EPISODES, seed=3)
    assert condition(alone, "uniform", 0.1) == condition(report, "uniform", 0.1)
    assert alone["conditions"][0] == report["conditions"][0]
    # Order of the request does not matter either; a repeated one is refused (issue 12).
    for attacks, epsilons in (
        (["uniform", "uniform"], [0.1]),
        (["uniform"], [0.1, 0.05, 0.1]),
        (["uniform"], [0.0, -0.0]),
    ):
        with pytest.raises(EvaluationError, match="given twice"):
            evaluate(PAPER4, moving_bundle, attacks=attacks, epsilons=epsilons, episodes=EPISODES, seed=3)
    swapped = evaluate(PAPER4, moving_bundle, attacks=["uniform"], epsilons=[0.1, 0.05], episodes=EPISODES, seed=3)
    assert [(c["attack"], c["epsilon"]) for c in swapped["conditions"]] == [
        ("none", 0.0),
        ("uniform", 0.1),
        ("uniform", 0.05),
    ]
    for eps in (0.05, 0.1):
        assert condition(swapped, "uniform", eps) == condition(report, "uniform", eps)


def test_report_structure(report, moving_bundle, moving_bundle_bytes) -> None:
    assert set(report) >= SPEC_REPORT_KEYS
    assert set(report) - SPEC_REPORT_KEYS == EXTRA_REPORT_KEYS
    assert report["termination"] == "data"
    assert report["scenario_sha256"] == scenario_sha256(PAPER4)
    assert report["policy_sha256"] == hashlib.sha256(moving_bundle_bytes).hexdigest() == moving_bundle.sha256
    assert report["seed"] == 3
    assert report["episodes"] == EPISODES
    assert report["version"] == __version__
    assert report["gate"] is None
    json.dumps(report, allow_nan=False)  # plain JSON, finite

    plan = [(c["attack"], c["epsilon"]) for c in report["conditions"]]
    assert plan == [("none", 0.0), ("uniform", 0.05), ("uniform", 0.1)]
    nominal = report["conditions"][0]["ect"]["mean"]
    for cond in report["conditions"]:
        assert set(cond) >= SPEC_CONDITION_KEYS
        assert set(cond) - SPEC_CONDITION_KEYS == EXTRA_CONDITION_KEYS
        assert set(cond["ect"]) == ECT_KEYS
        assert cond["episodes"] == EPISODES
        ect = cond["ect"]
        assert ect["min"] <= ect["mean"] <= ect["max"]
        assert ect["min"] <= ect["p50"] <= ect["p95"] <= ect["max"]
        assert ect["ci95"][0] <= ect["mean"] <= ect["ci95"][1]
        assert ect["min"] <= ect["ci95"][0] and ect["ci95"][1] <= ect["max"]
        # ECT = N + hover + travel per episode, so the means add up as well.
        assert ect["mean"] == pytest.approx(
            cond["steps_mean"] + cond["hover_time_mean"] + cond["travel_time_mean"], rel=1e-12
        )
        assert 0.0 <= cond["completion_rate"] <= 1.0
        assert len(cond["target_completion_time_mean"]) == PAPER4.n_targets
        assert cond["degradation"] == pytest.approx(ect["mean"] / nominal - 1.0, rel=1e-12, abs=1e-15)
        traj = cond["sample_trajectory"]
        assert set(traj) == {"positions", "collected"}
        assert len(traj["positions"]) == len(traj["collected"])
        assert traj["positions"][0] == [list(a.start) for a in PAPER4.agents]
        assert traj["collected"][0] == [0.0] * PAPER4.n_targets
        assert all(len(row) == PAPER4.n_agents and all(len(p) == 2 for p in row) for row in traj["positions"])
        assert all(len(row) == PAPER4.n_targets for row in traj["collected"])
    assert report["conditions"][0]["degradation"] == 0.0
    # The sample trajectory is the first episode: N + 1 rows (nominal: every episode alike).
    nominal = report["conditions"][0]
    assert len(nominal["sample_trajectory"]["positions"]) == nominal["steps_mean"] + 1


def test_identical_episodes_have_std_zero_and_mean_equal_to_them(report) -> None:
    """The nominal condition's episodes are all the same episode (deterministic policy, one
    start): its std is 0 and its mean is that episode's ECT, inside [min, max]."""
    ect = report["conditions"][0]["ect"]
    assert ect["min"] == ect["max"] == ect["p50"] == ect["p95"]
    assert ect["mean"] == ect["min"], f"mean {ect['mean']!r} of identical episodes {ect['min']!r}"
    assert ect["std"] == 0.0
    assert ect["ci95"] == [ect["mean"], ect["mean"]]
    # Under noise the episodes differ.
    assert condition(report, "uniform", 0.05)["ect"]["std"] > 0


def test_std_is_ddof1_and_percentiles_are_linear_with_three_episodes(moving_bundle) -> None:
    rep = evaluate(PAPER4, moving_bundle, attacks=["uniform"], epsilons=[0.2], episodes=3, seed=0)
    ect = condition(rep, "uniform", 0.2)["ect"]
    lo, hi, mean = ect["min"], ect["max"], ect["mean"]
    mid = 3 * mean - lo - hi  # the three episodes are min, mid, max
    assert lo < mid < hi
    values = np.array([lo, mid, hi])
    assert ect["std"] == pytest.approx(float(values.std(ddof=1)), rel=1e-8)
    assert ect["std"] != pytest.approx(float(values.std(ddof=0)), rel=1e-3)
    assert ect["p50"] == pytest.approx(mid, rel=1e-12)
    assert ect["p95"] == pytest.approx(mid + 0.9 * (hi - mid), rel=1e-12)


def test_one_episode_has_std_zero(moving_bundle) -> None:
    rep = evaluate(PAPER4, moving_bundle, attacks=["uniform"], epsilons=[0.05], episodes=1, seed=0)
    for cond in rep["conditions"]:
        ect = cond["ect"]
        assert ect["std"] == 0.0
        assert ect["min"] == ect["max"] == ect["mean"] == ect["p50"] == ect["p95"]
        assert ect["ci95"] == [ect["mean"], ect["mean"]]


def test_nominal_numbers_are_the_accounting_of_its_own_trajectory(report) -> None:
    """Replay the nominal sample trajectory as polar moves through `simulate`: the same ECT,
    steps and collected data (nominal episodes are all alike, so the mean is that episode)."""
    nominal = report["conditions"][0]
    positions = nominal["sample_trajectory"]["positions"]
    actions = []
    for before, after in zip(positions[:-1], positions[1:], strict=True):
        actions.append(
            [
                (math.hypot(q[0] - p[0], q[1] - p[1]), math.atan2(q[1] - p[1], q[0] - p[0]))
                for p, q in zip(before, after, strict=True)
            ]
        )
    out = simulate(PAPER4, actions)
    assert out["steps"] == len(positions) - 1 == nominal["steps_mean"]
    assert out["ect"] == pytest.approx(nominal["ect"]["mean"], rel=1e-9)
    assert out["hover_time"] == pytest.approx(nominal["hover_time_mean"], rel=1e-9, abs=1e-12)
    assert out["travel_time"] == pytest.approx(nominal["travel_time_mean"], rel=1e-9)
    assert out["target_completion_times"] == pytest.approx(nominal["target_completion_time_mean"], rel=1e-9)
    flat = [c for row in out["collected"] for c in row]
    assert flat == pytest.approx(
        [c for row in nominal["sample_trajectory"]["collected"] for c in row], rel=1e-9, abs=1e-12
    )
    assert nominal["completion_rate"] == float(out["completed"])


def test_completing_policy_on_a_small_scenario(make_scenario) -> None:
    """A policy that completes: ECT = N + travel, completion_rate 1, N+1 trajectory rows."""
    sc = make_scenario(targets=[{"position": [0, 0], "data": 3, "bandwidth": 1, "k": 3}], arrive_tol=0.2, max_steps=20)
    net = init_network(sc, seed=1)  # rho ~ clip(0.01 * noise, 0, 1): it (nearly) hovers
    bundle, _ = net.to_bundle()
    rep = evaluate(sc, bundle, attacks=["uniform"], epsilons=[0.01], episodes=4, seed=0)
    for cond in rep["conditions"]:
        assert cond["completion_rate"] == 1.0
        assert cond["hover_time_mean"] == 0.0
        n = len(cond["sample_trajectory"]["positions"]) - 1
        assert 2 <= n < 20
        assert cond["sample_trajectory"]["collected"][-1] == [3.0]
    nominal = rep["conditions"][0]
    assert len(nominal["sample_trajectory"]["positions"]) == nominal["steps_mean"] + 1


def test_evaluate_refuses_bad_requests(moving_bundle, make_scenario) -> None:
    with pytest.raises(EvaluationError, match="episodes"):
        evaluate(PAPER4, moving_bundle, episodes=0)
    with pytest.raises(EvaluationError, match="unknown attack"):
        evaluate(PAPER4, moving_bundle, attacks=["nonsense"], epsilons=[0.1], episodes=1)
    with pytest.raises(EvaluationError, match="epsilon"):
        evaluate(PAPER4, moving_bundle, attacks=["uniform"], epsilons=[], episodes=1)
    for eps in (-0.1, float("nan"), float("inf")):
        with pytest.raises(EvaluationError, match="epsilon"):
            evaluate(PAPER4, moving_bundle, attacks=["uniform"], epsilons=[eps], episodes=1)
    other = make_scenario(agents=[{"start": [0, 0], "final": [0, 0]}] * 2)
    with pytest.raises(BundleError, match="agents"):
        evaluate(other, moving_bundle, episodes=1)


@dataclass
class _Overshoot:
    factor: float

    def perturb(self, obs, generator):
        return obs + self.factor

    def diagnostics(self):
        return {}


@pytest.mark.parametrize(("factor", "ok"), [(1.0, True), (1.0 + 1e-7, True), (1.0 + 1e-5, False), (2.0, False)])
def test_every_step_is_checked_against_the_budget(monkeypatch, make_scenario, factor: float, ok: bool) -> None:
    sc = make_scenario(max_steps=3)
    bundle, _ = init_network(sc, seed=0).to_bundle()
    eps = 0.05
    monkeypatch.setitem(
        ATTACKS, "overshoot", Attack("overshoot", NoSettings, lambda ctx, s: _Overshoot(factor * ctx.epsilon))
    )
    if ok:
        evaluate(sc, bundle, attacks=["overshoot"], epsilons=[eps], episodes=2)
    else:
        with pytest.raises(BudgetViolation, match="budget"):
            evaluate(sc, bundle, attacks=["overshoot"], epsilons=[eps], episodes=2)


def test_report_of_a_float64_bundle_is_also_deterministic(make_scenario) -> None:
    sc = parse_scenario({**PAPER4.model_dump(mode="json"), "max_steps": 10})
    net = init_network(sc, seed=2)
    net.actor[-1].bias.data[0::2] = 0.8
    bundle, _ = net.to_bundle(dtype=torch.float64)
    a = evaluate(sc, bundle, attacks=["uniform"], epsilons=[0.05], episodes=3, seed=1)
    b = evaluate(sc, bundle, attacks=["uniform"], epsilons=[0.05], episodes=3, seed=1)
    assert a == b


def test_weights_that_would_overflow_float32_are_refused_naming_the_tensor():
    # A last layer of 1e38 once made the policy's output infinite at step 1; such a bundle is
    # now refused when it is read, before any episode runs (issue 28, D4).
    scenario = PRESETS["paper-4-targets"]
    net = init_network(scenario, seed=0)
    net.actor[-1].weight.data.fill_(1e38)
    net.actor[-1].bias.data.fill_(1e38)
    with pytest.raises(BundleError, match=r"tensor 'actor\.\d+\.(weight|bias)' has a value of magnitude"):
        bundle, _ = net.to_bundle()  # written through the same check that reading applies
        evaluate(scenario, bundle, episodes=1)


def test_cancel_stops_the_learned_adversary_while_it_trains(moving_bundle):
    polls = {"n": 0}

    def should_cancel() -> bool:
        polls["n"] += 1
        return polls["n"] > 3  # the first polls pass; the first training step then cancels

    settings = {"learned": {"iterations": 50, "grad_steps": 1000}}
    with pytest.raises(EvaluationCancelled):
        evaluate(
            PRESETS["paper-4-targets"],
            moving_bundle,
            attacks=["learned"],
            epsilons=[0.05],
            episodes=2,
            attack_settings=settings,
            should_cancel=should_cancel,
        )
    assert polls["n"] < 20  # it stopped at once, not after 50 x 1000 steps
