"""Certified action-shift bounds (SPEC §6): sound against dense sampling of the ball on random
networks of both activations and heads, tighter than IBP, not vacuous, and never exceeded by
any attack on the nominal trajectory's states."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from harvest_core.attacks import ATTACK_NAMES, ATTACKS, AttackContext
from harvest_core.evaluation.evaluate import evaluate
from harvest_core.policies.network import displacement, init_network, polar_action
from harvest_core.sim.env import BatchedEnv
from harvest_core.sim.rollout import play
from harvest_core.sim.scenario import Scenario, load_scenario
from harvest_core.verify.certify import (
    affine_layers,
    certify_action_shift,
    interval_bounds,
    linear_bounds,
    relaxation,
)


def _scenario(max_steps: int = 20) -> Scenario:
    base = load_scenario("preset:paper-4-targets")
    return Scenario.model_validate({**base.model_dump(), "max_steps": max_steps})


def _network(scenario, seed, activation="tanh", head="polar_clip", gain=3.0, bias=0.6):
    net = init_network(
        scenario, hidden=(16, 16), activation=activation, action_head=head, seed=seed, critic_hidden=(16,)
    )
    with torch.no_grad():
        # Larger output weights than a fresh network: real shifts, tight cases for the bound.
        net.actor[-1].weight.mul_(gain * 100)
        net.actor[-1].bias[0::2] = bias
    net.requires_grad_(False)
    return net


def _samples(states, eps, n, generator):
    """Corners (where an affine-ish map is extreme) and interior points of each ball."""
    s = states.shape
    corners = torch.sign(2 * torch.rand((n, *s), generator=generator, dtype=torch.float64) - 1)
    inner = 2 * torch.rand((n, *s), generator=generator, dtype=torch.float64) - 1
    return states + eps * torch.cat([corners, inner])


def _shift(net, x_hat, states, rho_max):
    head = net.manifest.action_head
    clean = displacement(net.mean_output(states), head, rho_max)
    return torch.linalg.vector_norm(displacement(net.mean_output(x_hat), head, rho_max) - clean, dim=-1).amax(-1)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**16),
    activation=st.sampled_from(["tanh", "relu"]),
    head=st.sampled_from(["polar_clip", "unit_squash"]),
    eps=st.sampled_from([1e-3, 0.01, 0.05, 0.2, 1.0]),
    bias=st.floats(-0.5, 1.5),
)
def test_bounds_hold_on_dense_samples_of_the_ball(seed, activation, head, eps, bias):
    scenario = _scenario()
    net = _network(scenario, seed, activation, head, bias=bias)
    g = torch.Generator().manual_seed(seed)
    states = torch.rand((6, net.manifest.obs_dim), generator=g, dtype=torch.float64) * 8
    x_hat = _samples(states, eps, 200, g)
    layers = affine_layers(net)
    ibp = interval_bounds(layers, activation, states - eps, states + eps)
    crown = linear_bounds(layers, activation, states - eps, states + eps, ibp)
    out = net.mean_output(x_hat)
    tol = 1e-9 * (1 + out.abs())
    for low, up in (ibp[-1], crown):
        assert bool((out >= low - tol).all()) and bool((out <= up + tol).all())
    cert = certify_action_shift(net, states, eps, scenario.rho_max)
    worst = _shift(net, x_hat, states, scenario.rho_max).amax(0)
    assert bool((worst <= cert.crown + 1e-9).all()), (worst - cert.crown).max()
    assert bool((worst <= cert.ibp + 1e-9).all())
    # Both the heads and the displacement box are maximised exactly; a shift never exceeds
    # the largest possible one (two full-length opposite moves).
    assert bool((cert.bound <= 2 * scenario.rho_max + 1e-9).all())


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_relaxation_encloses_the_activation(activation):
    g = torch.Generator().manual_seed(0)
    a, b = (torch.randn((2, 500), generator=g, dtype=torch.float64) * 3).sort(dim=0).values
    k, lo, hi = relaxation(activation, a, b)
    t = a + (b - a) * torch.rand((200, 500), generator=g, dtype=torch.float64)
    f = torch.tanh(t) if activation == "tanh" else torch.relu(t)
    assert bool((k * t + lo <= f + 1e-12).all()) and bool((f <= k * t + hi + 1e-12).all())


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_relaxation_encloses_the_activation_on_flat_and_saturated_intervals(activation):
    # The slope's width is floored (no special case for flat intervals) and critical points
    # are clamped onto the interval: both must stay sound where the interval is a point,
    # narrower than the floor, or deep in tanh's saturation.
    g = torch.Generator().manual_seed(1)
    centre = torch.cat(
        [
            torch.randn(300, generator=g, dtype=torch.float64) * 3,
            torch.tensor([-40.0, -20.0, 0.0, 20.0, 40.0], dtype=torch.float64),
        ]
    )
    for width in (0.0, 1e-16, 1e-13, 1e-12, 1e-11, 1e-6, 60.0):
        a, b = centre - width / 2, centre + width / 2
        k, lo, hi = relaxation(activation, a, b)
        assert bool(torch.isfinite(k).all() & torch.isfinite(lo).all() & torch.isfinite(hi).all())
        t = torch.cat([a[None], b[None], a + (b - a) * torch.rand((200, a.numel()), generator=g, dtype=torch.float64)])
        f = torch.tanh(t) if activation == "tanh" else torch.relu(t)
        assert bool((k * t + lo <= f + 1e-12).all()) and bool((f <= k * t + hi + 1e-12).all()), width


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**16),
    depth=st.integers(1, 3),
    activation=st.sampled_from(["tanh", "relu"]),
    eps=st.sampled_from([0.01, 0.1, 0.5]),
)
def test_linear_bounds_hold_for_one_to_three_hidden_layers(seed, depth, activation, eps):
    # The back-substitution takes the first step (state-independent W) and the later ones
    # (per-state Lambda) on different code paths; depth 1..3 runs none, one and two later steps.
    scenario = _scenario()
    net = init_network(scenario, hidden=(12,) * depth, activation=activation, seed=seed)
    with torch.no_grad():
        for layer in net.actor:
            layer.weight.mul_(2.0)
        net.actor[-1].weight.mul_(50)
    g = torch.Generator().manual_seed(seed)
    states = torch.rand((5, net.manifest.obs_dim), generator=g, dtype=torch.float64) * 8
    x_hat = _samples(states, eps, 200, g)
    layers = affine_layers(net)
    ibp = interval_bounds(layers, activation, states - eps, states + eps)
    low, up = linear_bounds(layers, activation, states - eps, states + eps, ibp)
    out = net.mean_output(x_hat)
    tol = 1e-9 * (1 + out.abs())
    assert bool((out >= low - tol).all()) and bool((out <= up + tol).all())
    # Tighter than IBP somewhere (else the linear bounds would be pointless).
    assert float((up - low).sum()) < float((ibp[-1][1] - ibp[-1][0]).sum())


def _nominal_states(scenario, net):
    env, seen = BatchedEnv(scenario, 1), []
    head = net.manifest.action_head

    def act(obs, episodes, n):
        seen.append(obs)
        return polar_action(net.mean_output(obs), head, env.rho_max)

    with torch.no_grad():
        play(env, act)
    return torch.cat(seen)


FAST = {
    "learned": {"iterations": 2, "rollout_episodes": 4, "grad_steps": 20, "hidden": [16]},
    "optimal": {
        "hidden": [16],
        "warm_start_iterations": 2,
        "restarts": 1,
        "generations": 5,
        "population": 8,
        "distill_episodes": 4,
        "distill_steps": 100,
    },
    "pgd": {"steps": 40, "step_size": 0.1},
    "critic": {"steps": 20},
}


@pytest.mark.parametrize("activation,head", [("tanh", "polar_clip"), ("relu", "unit_squash")])
def test_no_attack_shifts_an_action_beyond_the_certificate_on_the_nominal_trajectory(activation, head):
    scenario = _scenario(15)
    net = _network(scenario, 4, activation, head)
    states = _nominal_states(scenario, net)
    eps = 0.05
    cert = certify_action_shift(net, states, eps, scenario.rho_max)
    reached = {}
    for name in ATTACK_NAMES:
        attack = ATTACKS[name]
        generator = torch.Generator().manual_seed(1)
        context = AttackContext(net, BatchedEnv(scenario, 4), eps, generator)
        perturbation = attack.build(context, attack.settings_model.model_validate(FAST.get(name, {})))
        shift = _shift(net, perturbation.perturb(states, generator), states, scenario.rho_max)
        assert bool((shift <= cert.bound + 1e-9).all()), (name, float((shift - cert.bound).max()))
        reached[name] = float(shift.max())
    # Not vacuous: a strong pgd reaches a good share of the proved bound, and the linear
    # bounds are much tighter than IBP's.
    assert reached["pgd"] > 0.5 * float(cert.bound.max()), (reached, float(cert.bound.max()))
    assert float(cert.crown.max()) < float(cert.ibp.max())


def test_report_has_the_certificate_and_the_gate_checks_it():
    scenario = _scenario(15)
    net = _network(scenario, 2)
    bundle, _ = net.to_bundle()
    report = evaluate(
        scenario,
        bundle,
        attacks=["uniform"],
        epsilons=[0.0, 0.02],
        episodes=3,
        gate={"max_certified_action_shift": 1e-6, "max_degradation": None, "min_completion_rate": None},
    )
    nominal, zero, attacked = report["conditions"]
    assert nominal["certified_action_shift_max"] is None
    assert zero["certified_action_shift_max"] == 0.0
    assert 0 < attacked["certified_action_shift_max"] <= attacked["certified_action_shift_ibp_max"]
    assert math.isfinite(attacked["action_shift_max"])
    checks = {c["epsilon"]: c for c in report["gate"]["checks"]}
    assert checks[0.0]["passed"] and not checks[0.02]["passed"] and not report["gate"]["passed"]
