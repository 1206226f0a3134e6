"""`critic` (SPEC §6): refused at submission without a critic, and it lowers the critic's
value of the next state below what the true observation leads to."""

from __future__ import annotations

import pytest
import torch

from harvest_core.attacks import ATTACKS, AttackContext
from harvest_core.attacks.critic import CriticSettings
from harvest_core.errors import EvaluationError
from harvest_core.evaluation.evaluate import check_request, evaluate
from harvest_core.sim.env import BatchedEnv
from tests.attacks.attack_helpers import moving_network, short


def test_a_bundle_without_critic_is_refused_before_anything_runs(paper4):
    bundle, _ = moving_network(paper4).to_bundle()
    with pytest.raises(EvaluationError, match="critic.*has none"):
        check_request(["critic"], [0.05], bundle=bundle)
    with pytest.raises(EvaluationError, match="critic.*has none"):
        evaluate(paper4, bundle, attacks=["critic"], epsilons=[0.05], episodes=1)
    # Other attacks on the same bundle are fine.
    check_request(["pgd"], [0.05], bundle=bundle)


def test_critic_attack_lowers_the_next_state_value_and_stays_in_budget(paper4):
    scenario = short(paper4, 10)
    net = moving_network(scenario, critic_hidden=(16,))
    with torch.no_grad():
        net.critic[-1].weight.mul_(100.0)  # a critic with real gradients
    net.requires_grad_(False)
    env = BatchedEnv(scenario, 4)
    generator = torch.Generator().manual_seed(0)
    attack = ATTACKS["critic"].build(AttackContext(net, env, 0.05, generator), CriticSettings())
    obs = env.observe(env.initial_state()) + torch.rand(
        (4, net.manifest.obs_dim), generator=generator, dtype=torch.float64
    )
    x_hat = attack.perturb(obs, generator)
    assert float((x_hat - obs).abs().max()) <= 0.05 * (1 + 1e-9)
    assert bool((attack.next_value(obs, x_hat) <= attack.next_value(obs, obs)).all())
    d = attack.diagnostics()
    assert d["next_value_mean"] < d["next_value_clean_mean"]
    bundle, _ = net.to_bundle()
    report = evaluate(scenario, bundle, attacks=["critic"], epsilons=[0.05], episodes=2)
    assert report["conditions"][1]["action_shift_mean"] > 0
