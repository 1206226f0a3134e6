"""SPEC §5: the network of a bundle and its two action heads, against a by-hand numpy forward."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from harvest_core.policies.bundle import read_bundle
from harvest_core.policies.network import PolicyNetwork, displacement, init_network, polar_action
from harvest_core.sim.scenario import PRESETS


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_mean_output_is_the_spec_mlp(activation: str) -> None:
    scenario = PRESETS["paper-5-targets"]
    net = init_network(scenario, hidden=(7, 5), activation=activation, seed=4)
    with torch.no_grad():
        for layer in net.actor:  # make every term matter
            layer.bias.uniform_(-0.5, 0.5)
            layer.weight.mul_(3.0)
    _, data = net.to_bundle(dtype=torch.float64)
    t = {k: v.numpy() for k, v in read_bundle(data).tensors.items()}
    act = np.tanh if activation == "tanh" else (lambda v: np.maximum(v, 0.0))
    x = np.random.default_rng(0).uniform(0, 10, (4, scenario.obs_dim))
    h = (x - t["obs_shift"]) / t["obs_scale"]
    for k in range(2):
        h = act(h @ t[f"actor.{k}.weight"].T + t[f"actor.{k}.bias"])
    want = h @ t["actor.2.weight"].T + t["actor.2.bias"]
    got = PolicyNetwork.from_bundle(read_bundle(data)).mean_output(torch.as_tensor(x)).detach().numpy()
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_gradients_through_the_in_place_forward_are_the_out_of_place_ones(activation: str) -> None:
    # The forward pass applies its activations and input scaling in place (policy._ACTIVATIONS):
    # the attacks differentiate through it with respect to the observation, training with
    # respect to the weights. Both gradients must be those of the same network written out of place.
    scenario = PRESETS["paper-5-targets"]
    net = init_network(scenario, hidden=(7, 5), activation=activation, seed=4)
    with torch.no_grad():
        for layer in net.actor:
            layer.bias.uniform_(-0.5, 0.5)
            layer.weight.mul_(3.0)
    act = torch.tanh if activation == "tanh" else torch.relu
    x = torch.rand(6, scenario.obs_dim, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 10

    def out_of_place(obs: torch.Tensor) -> torch.Tensor:
        h = (obs - net.obs_shift) / net.obs_scale
        for k in range(2):
            h = act(net.actor[k](h))
        return net.actor[2](h)

    grads = []
    for forward in (net.mean_output, out_of_place):
        obs = x.clone().requires_grad_(True)
        net.zero_grad()
        (forward(obs) ** 2).sum().backward()
        grads.append([obs.grad.clone(), *(p.grad.clone() for p in net.actor.parameters())])
    for got, want in zip(*grads, strict=True):
        assert torch.equal(got, want)


def test_polar_clip_head() -> None:
    out = torch.tensor([[-0.5, 7.0, 0.3, -2.0, 4.0, 0.1]], dtype=torch.float64)
    rho, alpha = polar_action(out, "polar_clip", 1.5)
    assert rho.tolist() == [[0.0, 0.3, 1.5]]
    assert alpha.tolist() == [[7.0, -2.0, 0.1]]


def test_unit_squash_head() -> None:
    out = torch.tensor([[0.0, 0.0, 50.0, -50.0, -0.7, 1.3]], dtype=torch.float64)
    rho, alpha = polar_action(out, "unit_squash", 2.0)
    u = lambda v: (math.tanh(v) + 1) / 2  # noqa: E731
    assert rho[0].tolist() == pytest.approx([2.0 * u(0.0), 2.0, 2.0 * u(-0.7)], abs=1e-15)
    assert alpha[0].tolist() == pytest.approx([math.pi, 0.0, 2 * math.pi * u(1.3)], abs=1e-15)


def test_displacement_is_rho_cos_sin() -> None:
    out = torch.tensor([[0.5, math.pi / 2, 2.0, math.pi]], dtype=torch.float64)
    d = displacement(out, "polar_clip", 1.0)
    assert d.shape == (1, 2, 2)
    assert d[0].tolist() == [[pytest.approx(0.0, abs=1e-15), 0.5], [-1.0, pytest.approx(0.0, abs=1e-15)]]


def test_fresh_network_manifest_and_normalisation() -> None:
    scenario = PRESETS["paper-4-targets"]
    net = init_network(scenario)
    m = net.manifest
    assert (m.n_agents, m.n_targets, m.hidden, m.activation, m.action_head) == (3, 4, [64, 64], "tanh", "polar_clip")
    bundle, _ = net.to_bundle()
    assert set(bundle.tensors) == {
        "actor.0.weight",
        "actor.0.bias",
        "actor.1.weight",
        "actor.1.bias",
        "actor.2.weight",
        "actor.2.bias",
        "obs_shift",
        "obs_scale",
    }
    assert bundle.tensors["actor.0.weight"].shape == (64, 10)
    assert bundle.tensors["actor.2.weight"].shape == (6, 64)
