"""The adversarial attacks are stronger than noise, the learned one learns, and everything
is a function of the seed (SPEC §6-7)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from harvest_core.attacks import ATTACKS, AttackContext
from harvest_core.attacks.divergence import make_divergence
from harvest_core.attacks.learned import LearnedSettings
from harvest_core.attacks.pgd import PgdSettings
from harvest_core.errors import EvaluationError
from harvest_core.evaluation.evaluate import evaluate
from harvest_core.policies.network import polar_action
from harvest_core.sim.env import BatchedEnv
from tests.attacks.attack_helpers import FAST_LEARNED, moving_network, short

EPS = 0.05


@pytest.fixture(scope="module")
def strength_report(paper4):
    """paper-4-targets, seed-0 network with rho bias 0.8, default settings, 8 episodes."""
    bundle, _ = moving_network(paper4).to_bundle()
    torch.set_num_threads(1)
    return evaluate(paper4, bundle, attacks=["uniform", "pgd", "learned"], epsilons=[EPS], episodes=8, seed=0)


def _by_attack(report):
    return {c["attack"]: c for c in report["conditions"]}


def test_pgd_and_learned_shift_the_actions_more_than_uniform_noise(strength_report):
    c = _by_attack(strength_report)
    uniform = c["uniform"]["action_shift_mean"]
    assert uniform > 0
    # Measured ~2.7x on this policy; 1.5x leaves room for platform noise, not for a broken attack.
    assert c["pgd"]["action_shift_mean"] > 1.5 * uniform
    assert c["learned"]["action_shift_mean"] > 1.5 * uniform


def test_learned_divergence_rises_during_training(strength_report):
    d = _by_attack(strength_report)["learned"]["diagnostics"]
    assert d["train_divergence_initial"] > 0
    # Measured ~14x at the defaults (untrained phi is about as strong as uniform noise).
    assert d["train_divergence_final"] > 3 * d["train_divergence_initial"]


def test_settings_are_recorded(strength_report):
    c = _by_attack(strength_report)
    assert c["learned"]["attack_settings"] == LearnedSettings().model_dump(mode="json")
    assert c["pgd"]["attack_settings"] == PgdSettings().model_dump(mode="json")
    assert c["pgd"]["diagnostics"]["divergence_mean"] > c["pgd"]["diagnostics"]["divergence_start_mean"]


def _visited_states(scenario, net, episodes=4):
    env = BatchedEnv(scenario, episodes)
    state, seen = env.initial_state(), []
    for _ in range(env.max_steps):
        obs = env.observe(state)
        seen.append(obs)
        rho, alpha = polar_action(net.mean_output(obs), net.manifest.action_head, env.rho_max)
        state = env.step(state, rho, alpha).state
    return torch.cat(seen)


@pytest.mark.parametrize("divergence", ["displacement", "kl"])
def test_pgd_and_learned_reach_a_larger_divergence_than_uniform(paper4, divergence):
    scenario = short(paper4, 30)
    net = moving_network(scenario, with_log_std=True)
    net.requires_grad_(False)
    states = _visited_states(scenario, net)
    d = make_divergence(net, divergence, scenario.rho_max)
    clean = net.mean_output(states)
    reached = {}
    for name, settings in (
        ("uniform", {}),
        ("pgd", {"divergence": divergence}),
        ("learned", {**FAST_LEARNED, "iterations": 3, "divergence": divergence}),
    ):
        generator = torch.Generator().manual_seed(11)
        context = AttackContext(net, BatchedEnv(scenario, 4), EPS, generator)
        attack = ATTACKS[name]
        perturbation = attack.build(context, attack.settings_model.model_validate(settings))
        reached[name] = float(d(clean, net.mean_output(perturbation.perturb(states, generator))).mean())
    assert reached["pgd"] > 2 * reached["uniform"], reached
    assert reached["learned"] > 2 * reached["uniform"], reached


def test_same_seed_same_report_and_the_seed_matters(paper4):
    scenario = short(paper4, 15)
    bundle, _ = moving_network(scenario, seed=3).to_bundle()
    kwargs = {
        "attacks": ["uniform", "pgd", "learned"],
        "epsilons": [0.05, 0.1],
        "episodes": 4,
        "attack_settings": {"learned": FAST_LEARNED, "pgd": {"steps": 4}},
    }
    first = evaluate(scenario, bundle, seed=5, **kwargs)
    again = evaluate(scenario, bundle, seed=5, **kwargs)
    assert first == again
    other = evaluate(scenario, bundle, seed=6, **kwargs)
    for a, b in zip(first["conditions"][1:], other["conditions"][1:], strict=True):
        assert a["attack"] == b["attack"]
        if a["attack"] != "uniform":
            assert a["diagnostics"] != b["diagnostics"], a["attack"]
        assert a["ect"] != b["ect"] or a["action_shift_mean"] != b["action_shift_mean"], a["attack"]


def test_learned_reports_training_progress_and_is_built_once_per_condition(paper4, monkeypatch):
    scenario = short(paper4, 10)
    bundle, _ = moving_network(scenario).to_bundle()
    learned = ATTACKS["learned"]
    builds: list[float] = []
    original = learned.build

    def counting_build(context, settings):
        builds.append(context.epsilon)
        return original(context, settings)

    monkeypatch.setitem(ATTACKS, "learned", dataclasses.replace(learned, build=counting_build))
    fractions: list[float] = []
    evaluate(
        scenario,
        bundle,
        attacks=["learned"],
        epsilons=[0.05, 0.1],
        episodes=6,
        progress=fractions.append,
        attack_settings={"learned": FAST_LEARNED},
    )
    assert builds == [0.05, 0.1]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    # Training reports progress inside the first attacked condition's share (1/3 .. 2/3,
    # the first half of it being preparation).
    assert any(1 / 3 < f < 1 / 3 + 1 / 6 for f in fractions)


def test_learned_progress_callback(paper4):
    scenario = short(paper4, 10)
    net = moving_network(scenario)
    net.requires_grad_(False)
    seen: list[float] = []
    context = AttackContext(net, BatchedEnv(scenario, 2), 0.05, torch.Generator().manual_seed(0), seen.append)
    ATTACKS["learned"].build(context, LearnedSettings(**FAST_LEARNED))
    assert seen == sorted(seen) and 0 < seen[0] < 1 and seen[-1] == 1.0


def test_bad_settings_and_kl_without_log_std_are_clear_errors(paper4):
    scenario = short(paper4, 5)
    bundle, _ = moving_network(scenario).to_bundle()
    with pytest.raises(EvaluationError, match="learned.*bogus"):
        evaluate(
            scenario,
            bundle,
            attacks=["learned"],
            epsilons=[0.05],
            episodes=2,
            attack_settings={"learned": {"bogus": 1}},
        )
    with pytest.raises(EvaluationError, match="pgd.*steps"):
        evaluate(scenario, bundle, attacks=["pgd"], epsilons=[0.05], episodes=2, attack_settings={"pgd": {"steps": 0}})
    for name in ("pgd", "learned"):
        with pytest.raises(EvaluationError, match="log_std"):
            evaluate(
                scenario,
                bundle,
                attacks=[name],
                epsilons=[0.05],
                episodes=2,
                attack_settings={name: {"divergence": "kl"}},
            )


def test_zero_epsilon_is_the_identity(paper4):
    scenario = short(paper4, 8)
    bundle, _ = moving_network(scenario).to_bundle()
    report = evaluate(
        scenario,
        bundle,
        attacks=["pgd", "learned"],
        epsilons=[0.0],
        episodes=2,
        attack_settings={"learned": FAST_LEARNED},
    )
    nominal = report["conditions"][0]
    for c in report["conditions"][1:]:
        assert c["action_shift_mean"] == 0.0
        # Not bit-equal: the simulator's completion instants depend on the batch size at
        # ~1e-10 (pgd, a stochastic attack, runs all episodes; the nominal runs one).
        assert c["ect"]["mean"] == pytest.approx(nominal["ect"]["mean"], rel=1e-8)
        assert c["diagnostics"].get("train_divergence_final", 0.0) == 0.0


def test_learned_rollout_keeps_a_bounded_sample_of_states(paper4, monkeypatch):
    import harvest_core.attacks.learned as learned

    monkeypatch.setattr(learned, "MAX_TRAINING_STATES", 50)
    scenario = short(paper4, 40)
    net = moving_network(scenario)
    net.requires_grad_(False)
    adversary = learned.Adversary(
        scenario.obs_dim,
        [8],
        "tanh",
        0.05,
        net.obs_shift,
        net.obs_scale,
        torch.Generator().manual_seed(0),
        dtype=net.obs_shift.dtype,
    )
    states = learned._rollout(adversary, net, BatchedEnv(scenario, 8), 0.2, torch.Generator().manual_seed(1))
    assert states.shape[0] <= 2 * 50 + 8  # 8 episodes x 40 steps = 320 visited, a sample kept
