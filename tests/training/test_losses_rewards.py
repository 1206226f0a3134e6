"""PPO losses and the SPEC §4 terminal penalties on constructed terminal states."""

import math

import pytest
import torch

from harvest_core.sim.accounting import travel_time
from harvest_core.sim.env import BatchedEnv
from harvest_core.sim.scenario import PRESETS
from harvest_core.training.losses import (
    gaussian_entropy,
    gaussian_log_prob,
    policy_loss,
    rho_bound_loss,
    value_loss,
)
from harvest_core.training.rewards import (
    PenaltyConfig,
    data_left_norm,
    step_rewards,
    terminal_penalty,
)


def test_gaussian_log_prob_matches_torch_distributions():
    mean, log_std = torch.tensor([[0.1, -0.3]]), torch.tensor([-0.5, 0.2])
    a = torch.tensor([[0.4, 0.0]])
    ref = torch.distributions.Normal(mean, log_std.exp()).log_prob(a).sum(-1)
    assert torch.allclose(gaussian_log_prob(a, mean, log_std), ref)
    assert torch.allclose(gaussian_entropy(log_std), torch.distributions.Normal(mean, log_std.exp()).entropy().sum(-1))


def test_policy_loss_clips_by_hand():
    old = torch.zeros(2)
    new = torch.log(torch.tensor([1.5, 0.5]))  # ratios 1.5 and 0.5
    adv = torch.tensor([1.0, -1.0])
    loss, _, clip_frac = policy_loss(new, old, adv, 0.2)
    # A>0, r=1.5: max(-1.5, -1.2) = -1.2;  A<0, r=0.5: max(0.5, 0.8) = 0.8
    assert loss.item() == pytest.approx((-1.2 + 0.8) / 2)
    assert clip_frac.item() == 1.0


def test_value_loss_plain_and_clipped():
    new, old, ret = torch.tensor([2.0]), torch.tensor([0.0]), torch.tensor([1.0])
    assert value_loss(new, old, ret, None).item() == pytest.approx(0.5)
    # clipped value 0.5 -> (0.5-1)^2 = 0.25 < (2-1)^2 = 1: the max keeps 1
    assert value_loss(new, old, ret, 0.5).item() == pytest.approx(0.5)
    assert value_loss(torch.tensor([-2.0]), old, torch.tensor([-3.0]), 0.5).item() == pytest.approx(0.5 * 2.5**2)


def test_rho_bound_loss_by_hand_and_only_on_rho_outside_the_range():
    # Two rows of two agents (rho, alpha): excesses 0.5 and 0.25 (row 0), 0 and 0.2 (row 1);
    # the alphas (even 9 or -9) never count.
    out = torch.tensor([[1.5, 9.0, -0.25, -9.0], [0.4, 9.0, 1.2, 0.0]], requires_grad=True)
    loss = rho_bound_loss(out, 1.0)
    assert loss.item() == pytest.approx(((0.5**2 + 0.25**2) + 0.2**2) / 2)
    loss.backward()
    # d/d rho of excess^2 / rows: 2 * 0.5 / 2 above, -2 * 0.25 / 2 below, 0 inside; alpha 0.
    expected = torch.tensor([[0.5, 0.0, -0.25, 0.0], [0.0, 0.0, 0.2, 0.0]])
    torch.testing.assert_close(out.grad, expected)


def _terminal_state():
    """One agent at (4, 5) of its destination (7, 9): distance 5; targets 2 and 4 complete."""
    sc = PRESETS["paper-4-targets"]
    env = BatchedEnv(sc, 1)
    s = env.initial_state()
    positions = torch.tensor([[[7.0, 9.0], [4.0, 5.0], [7.0, 9.0]]], dtype=torch.float64)
    collected = torch.tensor([[1.0, 6.0, 2.5, 3.0]], dtype=torch.float64)
    s = s._replace(positions=positions, collected=collected)
    st = env.tensors
    return s, travel_time(s.positions, st.finals, env.rho_max), data_left_norm(st.data, s.collected)


def test_lagrangian_penalty_on_constructed_state():
    _, travel, left = _terminal_state()
    assert travel.item() == pytest.approx(5.0)
    assert left.item() == pytest.approx(math.hypot(4.0, 0.5))  # the L2 norm of the data left
    pen = terminal_penalty(PenaltyConfig(), travel, left, torch.tensor([False]))
    assert pen.item() == pytest.approx(1 * 5.0 + 10 * math.hypot(4.0, 0.5))
    authors = terminal_penalty(PenaltyConfig(lambda_travel=20.0, lambda_data=2.0), travel, left, torch.tensor([False]))
    assert authors.item() == pytest.approx(100.0 + 2 * math.hypot(4.0, 0.5))


def test_large_and_none_penalties():
    _, travel, left = _terminal_state()
    large = PenaltyConfig(kind="large", large_penalty=77.0)
    assert terminal_penalty(large, travel, left, torch.tensor([False])).item() == 77.0
    assert terminal_penalty(large, travel, left, torch.tensor([True])).item() == 0.0
    assert terminal_penalty(PenaltyConfig(kind="none"), travel, left, torch.tensor([False])).item() == 0.0
    with pytest.raises(ValueError):
        PenaltyConfig(kind="huge")  # type: ignore[arg-type]


def test_step_rewards_minus_one_per_step_and_penalty_only_at_the_end():
    cfg = PenaltyConfig()
    moved = torch.tensor([True, True, False])
    ended = torch.tensor([False, True, False])
    done = torch.tensor([False, False, False])
    travel = torch.tensor([3.0, 0.5, 9.0], dtype=torch.float64)
    left = torch.tensor([1.0, 0.25, 9.0], dtype=torch.float64)
    r = step_rewards(cfg, moved, ended, done, travel, left)
    assert r.tolist() == pytest.approx([-1.0, -1.0 - (0.5 + 2.5), 0.0])
    assert not any(math.isnan(x) for x in r.tolist())
