"""Issue 15 item 3: the cost model counts what a request asks for (harvest_core.evaluation.cost)."""

from __future__ import annotations

import json

import pytest

from harvest_core.errors import HarvestError
from harvest_core.evaluation.cost import (
    CALIBRATE_COMMAND,
    FEATURES,
    Coefficients,
    Network,
    describe,
    estimate,
    estimate_request,
    eta_seconds,
    load_coefficients,
    request_work,
)
from harvest_core.evaluation.evaluate import check_request
from harvest_core.planning.gap import DEFAULT_REFERENCE_TIME_LIMIT
from harvest_core.policies.network import init_network
from harvest_core.sim.scenario import PRESETS

SMALL = PRESETS["paper-4-targets"]
NET = Network(3, 4, [10, 64, 64, 6])
ONES = Coefficients({name: 1.0 for name in FEATURES})


def seconds(
    scenario=SMALL, attacks=(), epsilons=(), settings=None, episodes=100, net=NET, coefficients=ONES, **kwargs
) -> float:
    checked = check_request(
        list(attacks), list(epsilons), settings, kwargs.pop("gate", None), radius=kwargs.pop("radius", None)
    )
    return estimate(request_work(scenario, checked, net, episodes, **kwargs), coefficients).seconds


def test_the_shipped_coefficients_cover_every_kind_of_work_and_say_how_they_were_made() -> None:
    coefficients = load_coefficients()
    assert set(coefficients.seconds) == set(FEATURES) and all(v >= 0 for v in coefficients.seconds.values())
    assert coefficients.calibration["command"] == CALIBRATE_COMMAND


def test_an_unreadable_coefficients_file_names_the_command_that_remakes_it(tmp_path) -> None:
    bad = tmp_path / "c.json"
    bad.write_text(json.dumps({"seconds_per_unit": {"step": 1.0}}))
    with pytest.raises(HarvestError, match="benchmarks/cost_calibration.py"):
        load_coefficients(bad)
    bad.write_text(json.dumps({"seconds_per_unit": {name: -1.0 for name in FEATURES}}))
    with pytest.raises(HarvestError, match=">= 0"):
        load_coefficients(bad)


def test_stochastic_conditions_scale_with_episodes_and_deterministic_ones_do_not() -> None:
    assert seconds(attacks=["uniform"], epsilons=[0.05], episodes=1000) > 5 * seconds(
        attacks=["uniform"], epsilons=[0.05], episodes=100
    )
    # none, learned and optimal simulate one episode for all of them (harvest_core.evaluation.evaluate).
    assert seconds(episodes=1000) == seconds(episodes=10)
    learned = {"learned": {"iterations": 1}}
    assert seconds(attacks=["learned"], epsilons=[0.05], settings=learned, episodes=1000) == seconds(
        attacks=["learned"], epsilons=[0.05], settings=learned, episodes=10
    )


def test_every_dimension_of_the_request_costs_more() -> None:
    base = seconds(attacks=["uniform"], epsilons=[0.05])
    assert seconds(attacks=["uniform"], epsilons=[0.05, 0.1]) > base  # conditions and a certificate
    assert seconds(scenario=SMALL.model_copy(update={"max_steps": 200}), attacks=["uniform"], epsilons=[0.05]) > base
    big = PRESETS["field-10x60"].model_copy(update={"max_steps": SMALL.max_steps})
    assert seconds(scenario=big, net=Network(10, 60, [80, 64, 64, 20]), attacks=["uniform"], epsilons=[0.05]) > base
    pairs = Coefficients({"pair": 1.0})  # the channel's work alone: 600 pairs against 12
    assert seconds(
        scenario=big, net=Network(10, 60, [80, 64, 64, 20]), coefficients=pairs, attacks=["uniform"], epsilons=[0.05]
    ) == 50 * seconds(coefficients=pairs, attacks=["uniform"], epsilons=[0.05])
    assert seconds(net=Network(3, 4, [10, 512, 512, 6]), attacks=["uniform"], epsilons=[0.05]) > base
    assert seconds(attacks=["pgd"], epsilons=[0.05], settings={"pgd": {"steps": 20}}) > seconds(
        attacks=["pgd"], epsilons=[0.05]
    )


def test_training_the_adversaries_is_counted_with_their_settings_and_not_at_epsilon_zero() -> None:
    def training(attack, settings=None, eps=0.05) -> float:
        checked = check_request([attack], [eps], settings)
        return estimate(request_work(SMALL, checked, NET, 100), ONES).parts["attack training"]

    assert training("uniform") == 0.0 and training("learned", eps=0.0) == 0.0
    assert training("learned", {"learned": {"iterations": 10}}) > 1.5 * training(
        "learned", {"learned": {"iterations": 5}}
    )
    assert training("optimal", {"optimal": {"generations": 200}}) > training("optimal") > training("learned")
    assert training("optimal", {"optimal": {"restarts": 6}}) > training("optimal")


def test_the_optimal_attacks_fitted_warm_starts_are_counted() -> None:
    """distill.py's rollouts under pgd and critic and its Adam steps (the critic only for a
    bundle that has one, as the attack itself does)."""

    def training(settings, net=NET) -> float:
        checked = check_request(["optimal"], [0.05], {"optimal": settings})
        return estimate(request_work(SMALL, checked, net, 100), ONES).parts["attack training"]

    with_critic = Network(3, 4, [10, 64, 64, 6], [10, 64, 64, 1])
    none = training({"distill_from": []})
    assert training({"distill_from": ["pgd"]}) > none
    assert training({"distill_from": ["pgd"], "distill_steps": 4000}) > training({"distill_from": ["pgd"]})
    assert training({"distill_from": ["pgd"], "distill_episodes": 64}) > training({"distill_from": ["pgd"]})
    assert training({"distill_from": ["critic"]}) == none  # NET has no critic: nothing to fit
    assert training({"distill_from": ["critic"]}, with_critic) > training({"distill_from": []}, with_critic)


def test_radius_certificates_and_reference_are_parts_of_their_own() -> None:
    parts = estimate(
        request_work(SMALL, check_request(["pgd"], [0.05], radius={"attack": "pgd"}), NET, 100, reference=True), ONES
    ).parts
    assert parts["radius"] > parts["conditions"] > 0 and parts["certificates"] > 0
    assert parts["reference"] == DEFAULT_REFERENCE_TIME_LIMIT
    cached = estimate(
        request_work(SMALL, check_request([], []), NET, 100, reference=True, reference_cached=True), ONES
    ).parts
    assert "reference" not in cached
    # The certified radius bisects too when a shift bound is asked for.
    with_shift = check_request(["pgd"], [0.05], radius={"attack": "pgd", "max_shift": 0.1})
    assert estimate(request_work(SMALL, with_shift, NET, 100), ONES).parts["radius"] > parts["radius"]


def test_the_refusal_names_the_estimate_the_limit_and_what_to_reduce() -> None:
    checked = check_request(["uniform"], [0.05], None)
    found = estimate(parts := request_work(SMALL, checked, NET, 10_000), ONES)
    msg, where = describe(found, 10.0, parts)
    assert f"estimated {found.seconds:.3g} s" in msg and "limit of 10 s" in msg and "fewer episodes" in msg
    assert where == ["body", "episodes"]
    checked = check_request(["optimal"], [0.05], {"optimal": {"generations": 2000}})
    msg, where = describe(found := estimate(parts := request_work(SMALL, checked, NET, 10), ONES), 10.0, parts)
    assert where == ["body", "attack_settings"] and "generations" in msg


def test_a_bundle_gives_its_sizes_critic_included() -> None:
    bundle = init_network(SMALL, hidden=(32,), critic_hidden=(16, 8), seed=0).to_bundle()[0]
    net = Network.of_bundle(bundle)
    assert list(net.actor) == [10, 32, 6] and list(net.critic) == [10, 16, 8, 1]
    checked = check_request(["critic"], [0.05], bundle=bundle)
    found, _ = estimate_request(SMALL, checked, bundle, 10)
    assert found.seconds > 0


@pytest.mark.parametrize(
    ("estimated", "progress", "elapsed", "eta"),
    [
        (100.0, 0.0, None, 100.0),
        (100.0, 0.0, 30.0, 70.0),
        (100.0, 0.0, 130.0, 0.0),
        (100.0, 0.25, 30.0, 90.0),
        (None, 0.5, 10.0, 10.0),
        (None, 0.0, 10.0, None),
        (100.0, 1.0, 50.0, 0.0),
    ],
)
def test_eta_from_progress_else_from_the_estimate(estimated, progress, elapsed, eta) -> None:
    assert eta_seconds(estimated, progress, elapsed) == eta


def test_cli_estimate_prints_the_estimate_without_running(capsys, tmp_path) -> None:
    from harvest_cli.main import main

    policy = tmp_path / "p.safetensors"
    policy.write_bytes(init_network(SMALL, seed=0).to_bundle()[1])
    argv = [
        "evaluate",
        "--scenario",
        "preset:paper-4-targets",
        "--policy",
        str(policy),
        "--attack",
        "uniform",
        "--epsilon",
        "0.05",
        "--episodes",
        "300",
        "--estimate",
    ]
    assert main(argv) == 0
    out, err = capsys.readouterr()
    printed = json.loads(out)
    expected, _ = estimate_request(
        SMALL, check_request(["uniform"], [0.05]), init_network(SMALL, seed=0).to_bundle()[0], 300
    )
    assert printed["estimated_seconds"] == pytest.approx(expected.seconds) and set(printed["parts"]) == set(
        expected.parts
    )
    assert "conditions" not in err  # no report, no progress: nothing ran
    assert main([*argv[:-3], "--episodes", "0", "--estimate"]) == 2
    assert "episodes must be" in capsys.readouterr().err


def test_a_lattice_head_adds_its_argmax_margin_to_the_certificates() -> None:
    lattice = Network(3, 4, [10, 64, 64, 125], head="lattice")
    polar = Network(3, 4, [10, 64, 64, 125])
    checked = check_request([], [])  # the margin is taken over the nominal states, attacked or not
    assert estimate(request_work(SMALL, checked, lattice, 10), ONES).parts["certificates"] > 0
    assert estimate(request_work(SMALL, checked, polar, 10), ONES).parts["certificates"] == 0


def test_environment_worst_beyond_enumeration_is_priced_by_rounds_of_flips() -> None:
    from harvest_core.evaluation.cost import search_rounds

    assert search_rounds(15, 30) == 9 and search_rounds(15, 4) == 4
    steps = Coefficients({"step": 1.0})  # one batched rollout a round: its steps count rounds

    def flown(settings=None, targets=5):
        scenario = PRESETS["paper-5-targets"]
        checked = check_request(
            ["environment-worst"],
            [],
            {"environment-worst": settings} if settings else None,
            attack_epsilons={"environment-worst": [0.1]},
        )
        net = Network(3, targets, [3 * 2 + targets, 64, 6])
        return estimate(request_work(scenario, checked, net, 10), steps).parts["attack training"]

    # 2^15 vertices, over the limit: the restarts' rollout and 9 rounds of flips.
    assert flown() == (1 + 9) * PRESETS["paper-5-targets"].max_steps
    assert flown({"max_vertices": 2**15}) == 1 * PRESETS["paper-5-targets"].max_steps  # every vertex, one batch


def test_activations_are_counted_per_hidden_unit_of_every_pass() -> None:
    """The hidden units' activations of each pass, priced apart from the multiply-adds: a
    uniform condition passes each row twice a step (the action and the clean one), the nominal
    condition's one row once, the certificate CERT_ACTIVATIONS times per state and unit."""
    from harvest_core.evaluation.cost_work import CERT_ACTIVATIONS

    acts = Coefficients({"act": 1.0})
    steps, hidden = SMALL.max_steps, 64 + 64
    parts = estimate(request_work(SMALL, check_request(["uniform"], [0.05]), NET, 100), acts).parts
    assert parts["conditions"] == steps * hidden * (1 + 2 * 100)
    assert parts["certificates"] == steps * hidden * CERT_ACTIVATIONS
    wide = Network(3, 4, [10, 256, 256, 6])  # 4x the units, 16x the multiply-adds
    assert seconds(net=wide, coefficients=acts) == 4 * seconds(coefficients=acts)


def test_a_pair_costs_the_same_at_every_batch_size() -> None:
    """No cache-spill term: the channel works in chunks of pairs that stay in cache."""
    per_episode = [
        estimate(request_work(SMALL, check_request(["uniform"], [0.05]), NET, e), ONES).parts["conditions"]
        - estimate(request_work(SMALL, check_request([], []), NET, e), ONES).parts["conditions"]
        for e in (10, 100, 10_000)
    ]
    assert per_episode[1] - per_episode[0] == pytest.approx((per_episode[2] - per_episode[1]) / 110)
