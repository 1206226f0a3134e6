"""The privileged critic (`--disrupt-privileged-critic`): its features by hand, its start from
the network's own critic, the rollout's plumbing (each row's hidden disruption and its true
observation reach it, at the step they belong to), determinism and resume, the bundle without
it, and on a tiny mixture of worlds a value fit that a critic of the observation alone cannot
reach."""

import dataclasses

import pytest
import torch

from harvest_core.training import ppo
from harvest_core.training.config import DisruptionConfig, PPOConfig
from harvest_core.training.disruption_mixture import undisrupted
from harvest_core.training.ppo import make_network, train
from harvest_core.training.privileged_critic import PrivilegedCritic, feature_count, hidden_features
from harvest_core.training.run_state import RunState


def _rows():
    """Two rows of M = 3 agents, T = 2 targets: a failure of agent 1 at step 3 with
    observation noise 0.05, and a delayed, dropped, noisy row in another world."""
    rows = undisrupted(2, 3, 2)
    factors = torch.ones(2, 3, 2, dtype=torch.float64)
    factors[1] = torch.tensor([[0.9, 1.1], [1.2, 1.0], [0.8, 1.05]])
    return rows._replace(
        factors=factors,
        failure_agent=torch.tensor([1, -1]),
        failure_step=torch.tensor([3, 0]),
        delay=torch.tensor([0, 2]),
        dropout=torch.tensor([0.0, 0.2], dtype=torch.float64),
        action_noise=torch.tensor([0.0, 0.05], dtype=torch.float64),
        obs_noise=torch.tensor([0.05, 0.0], dtype=torch.float64),
    )


def test_features_by_hand():
    z = hidden_features(_rows(), torch.tensor([1, 5]), 3)
    assert z.shape == (2, feature_count(3, 2)) == (2, 17) and z.dtype == torch.float32
    expected = [
        # world (k, bandwidth, data per target) | failing one-hot | running | until | delay dropout act obs
        [0, 0, 0, 0, 0, 0] + [0, 1, 0] + [1, 1, 1] + [0.1] + [0, 0, 0, 0.5],
        [-1, 1, 2, 0, -2, 0.5] + [0, 0, 0] + [1, 1, 1] + [0.0] + [2, 0.2, 0.5, 0],
    ]
    torch.testing.assert_close(z, torch.tensor(expected, dtype=torch.float32))
    # Agent 1 stops at the start of step 3: after 2 executed steps it no longer runs.
    stopped = hidden_features(_rows(), torch.tensor([2, 5]), 3)
    assert stopped[0, 9:12].tolist() == [1.0, 0.0, 1.0] and stopped[0, 12].item() == 0.0


def test_it_starts_as_the_networks_critic_and_reads_the_features(tiny_scenario):
    net = make_network(tiny_scenario, PPOConfig(hidden=(8,), critic_hidden=(8, 8)))
    with torch.no_grad():
        net.obs_shift.fill_(0.3)
        net.obs_scale.fill_(2.0)
    critic = PrivilegedCritic(net, 5)
    g = torch.Generator().manual_seed(0)
    obs, z = torch.randn(10, 3, generator=g), torch.randn(10, 5, generator=g)
    torch.testing.assert_close(critic(obs, z), net.value(obs))
    # The feature columns are trainable: a target that only the features explain is fitted.
    target = 3 * z[:, 0]
    opt = torch.optim.Adam(critic.parameters(), lr=1e-2)
    for _ in range(300):
        opt.zero_grad()
        loss = ((critic(obs, z) - target) ** 2).mean()
        loss.backward()
        opt.step()
    assert loss.item() < 0.05 * float(target.var())


def _config(tiny_config, privileged=True, **disrupt):
    d = DisruptionConfig(
        ("environment-uniform:0.9", "failure:0.5", "delay:1", "uniform:0.05"),
        nominal_share=0.0,
        privileged_critic=privileged,
        eval_episodes=8,
        **disrupt,
    )
    return dataclasses.replace(tiny_config, disrupt=d)


def test_the_rollout_gives_it_each_rows_disruption_and_true_observation(tiny_scenario, tiny_config):
    cfg = dataclasses.replace(_config(tiny_config), rollout_steps=3)
    run = RunState(tiny_scenario, cfg)
    first, start = run.disrupted.rows, run.env.observe(run.state).to(torch.float32)
    roll = ppo.collect_rollout(run)
    steps0 = torch.zeros(cfg.num_envs, dtype=torch.int64)
    assert torch.equal(roll["features"][0], hidden_features(first, steps0, 1))
    # The true observation, not the delayed or noisy one the policy was shown.
    assert torch.equal(roll["true_obs"][0], start)
    assert not torch.equal(roll["obs"][0], roll["true_obs"][0])
    with torch.no_grad():
        torch.testing.assert_close(roll["val"][0], run.critic(roll["true_obs"][0], roll["features"][0]))
    # Step 1's features are of the rows as they acted then: a row that restarted after step 0
    # has its new draw, every other row its old one one step on.
    ended0 = roll["ended"][0]
    steps1 = torch.where(ended0, 0, 1)
    kept = ~ended0
    now = hidden_features(first, steps1, 1)
    assert torch.equal(roll["features"][1][kept], now[kept])


def test_a_privileged_run_differs_keeps_its_critic_out_of_the_bundle_and_resumes_only_itself(
    tiny_scenario, tiny_config, tmp_path
):
    """(Determinism and resume, with and without it: test_disrupted_training.py.)"""
    cfg = dataclasses.replace(_config(tiny_config), total_steps=16 * 16 * 4, eval_every=2, keep_best=False)
    half = tmp_path / "half.ckpt.pt"
    train(tiny_scenario, cfg, checkpoint=half, stop_after=2)
    a = train(tiny_scenario, cfg, resume=half)
    assert all("bundle_value_loss" in r for r in a.curve)
    plain = train(tiny_scenario, _config_like(cfg, privileged=False))
    assert not torch.equal(plain.net.actor[0].weight, a.net.actor[0].weight)
    # The bundle holds the network's tensors only: the privileged critic stays in training.
    assert set(a.net.bundle_tensors()) == set(plain.net.bundle_tensors())
    # A checkpoint of one kind does not resume the other.
    with pytest.raises(Exception, match="privileged"):
        train(tiny_scenario, _config_like(cfg, privileged=False), resume=half)


def _config_like(cfg, privileged):
    return dataclasses.replace(cfg, disrupt=dataclasses.replace(cfg.disrupt, privileged_critic=privileged))


def test_it_fits_values_across_worlds_that_the_observation_alone_cannot(tiny_scenario, tiny_config):
    """Same seed and budget under a wide mixture of worlds, with a narrow policy (so that the
    world, not the action noise, makes the returns differ): the privileged critic's value loss
    at the end is a fraction of the observation-only critic's (the world decides how long the
    target takes to fill, and only the privileged critic sees it). Measured 0.27x."""
    cfg = dataclasses.replace(
        tiny_config,
        total_steps=16 * 16 * 24,
        lr=1e-2,
        init_log_std=-3.0,
        disrupt=DisruptionConfig(("environment-uniform:0.8",), nominal_share=0.0),
    )
    plain = train(tiny_scenario, cfg)
    privileged = train(tiny_scenario, _config_like(cfg, privileged=True))

    def late(result):
        rows = result.curve[-8:]
        return sum(r["value_loss"] for r in rows) / len(rows)

    assert late(privileged) < 0.5 * late(plain), (late(privileged), late(plain))
