"""The SR²L pieces: the adversary stays in the ball, its ascent raises D and leaves the actor
alone, and the regulariser is the divergence with gradients for the actor only."""

import torch

from harvest_core.policies.network import displacement
from harvest_core.training.ppo import PPOConfig, make_network
from harvest_core.training.smoothing import (
    action_divergence,
    adversary_update,
    make_adversary,
    smoothing_loss,
)


def _setup(tiny_scenario, eps=0.05):
    net = make_network(tiny_scenario, PPOConfig(hidden=(16, 16), critic_hidden=(16,)))
    adv = make_adversary(net, eps, (16,), torch.Generator().manual_seed(0))
    obs = torch.rand(64, 3, generator=torch.Generator().manual_seed(1)) * torch.tensor([3.0, 3.0, 1.0])
    return net, adv, obs


def test_adversary_stays_within_epsilon(tiny_scenario):
    _, adv, obs = _setup(tiny_scenario, eps=0.025)
    with torch.no_grad():
        for layer in adv.layers:
            layer.weight.mul_(100.0)  # saturate tanh: the bound must still hold
    with torch.no_grad():
        delta = adv(obs) - obs
    # The training adversary is float32: allow the rounding of x + delta at |x| <= 3.
    assert float(delta.abs().max()) <= 0.025 + 4 * torch.finfo(torch.float32).eps * 3
    assert float(delta.abs().max()) > 0.024  # saturated, so the bound is what is tested


def test_adversary_update_raises_divergence_and_leaves_actor_untouched(tiny_scenario):
    net, adv, obs = _setup(tiny_scenario)
    before_actor = {k: v.clone() for k, v in net.state_dict().items()}
    opt = torch.optim.Adam(adv.parameters(), lr=1e-2)
    with torch.no_grad():
        first = float(action_divergence(net, obs, adv(obs), 1.0, detach_clean=True))
    adversary_update(adv, opt, net, obs, 1.0, steps=50)
    with torch.no_grad():
        after = float(action_divergence(net, obs, adv(obs), 1.0, detach_clean=True))
    assert after > first
    assert all(p.grad is None for p in net.parameters())
    assert all(torch.equal(before_actor[k], v) for k, v in net.state_dict().items())


def test_smoothing_loss_is_squared_displacement_gap(tiny_scenario):
    net, adv, obs = _setup(tiny_scenario)
    reg = smoothing_loss(adv, net, obs, 1.0)
    head = net.manifest.action_head
    ref = (
        (
            (
                displacement(net.mean_output(obs), head, 1.0)
                - displacement(net.mean_output(adv(obs).detach()), head, 1.0)
            )
            ** 2
        )
        .sum((-2, -1))
        .mean()
    )
    assert torch.allclose(reg, ref)
    reg.backward()
    assert net.actor[0].weight.grad is not None
    assert all(p.grad is None for p in adv.parameters())


def test_smoothing_and_the_attacks_share_one_divergence(tiny_scenario):
    """Smoothing's D is the attacks' `displacement` divergence, bit for bit the squared
    displacement gap the shipped policies were trained with, and its adversary step is a step
    on the `learned` attack's loss."""
    from harvest_core.attacks.divergence import make_divergence
    from harvest_core.attacks.learned import adversary_loss

    net, adv, obs = _setup(tiny_scenario)
    with torch.no_grad():
        x_hat = adv(obs)
        attack_d = make_divergence(net, "displacement", 1.0)(net.mean_output(obs), net.mean_output(x_hat)).mean()
        head = net.manifest.action_head
        before = (
            ((displacement(net.mean_output(obs), head, 1.0) - displacement(net.mean_output(x_hat), head, 1.0)) ** 2)
            .sum((-2, -1))
            .mean()
        )
    assert torch.equal(action_divergence(net, obs, x_hat, 1.0, detach_clean=True), attack_d)
    assert torch.equal(attack_d, before)
    twin = make_adversary(net, 0.05, (16,), torch.Generator().manual_seed(0))
    opt, twin_opt = torch.optim.Adam(adv.parameters(), lr=1e-2), torch.optim.Adam(twin.parameters(), lr=1e-2)
    adversary_update(adv, opt, net, obs, 1.0, steps=1)
    adversary_loss(twin, net, make_divergence(net, "displacement", 1.0), obs).backward(inputs=list(twin.parameters()))
    twin_opt.step()
    assert all(torch.equal(a, b) for a, b in zip(adv.parameters(), twin.parameters(), strict=True))
