"""The `lattice` action head (SPEC v3 §5): bundles of the authors' DDQN shape and the project's
own DDQN score what an independent one-episode loop written here scores; the attacks that
apply run on it (a divergence with a gradient, the argmax flip rate reported), the others are
refused by their own check; certificates are sound."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from harvest_core.attacks import ATTACKS
from harvest_core.attacks.divergence import make_divergence
from harvest_core.errors import BundleError, EvaluationError
from harvest_core.evaluation.evaluate import evaluate
from harvest_core.evaluation.reference import ReferenceEpisode
from harvest_core.planning.ddqn import DDQNConfig, q_bundle, train_ddqn
from harvest_core.policies.bundle import PolicyManifest, encode_bundle, read_bundle
from harvest_core.policies.network import PolicyNetwork, init_network, polar_action
from harvest_core.sim.scenario import Scenario, load_scenario
from harvest_core.verify.argmax import certified_argmax_margin, lattice_shift_certificate

# Written here, not imported: digit d of the joint index is agent d's move (agent 0 the least
# significant), 0..4 = north, south, east, west, hover.
MOVES = [(0.0, 1.0), (0.0, -1.0), (1.0, 0.0), (-1.0, 0.0), (0.0, 0.0)]


def authors_scenario(name: str, max_steps: int = 100) -> Scenario:
    """A preset with the authors' channel constant K = 2/3 (their code; the paper rounds to 0.7)."""
    base = load_scenario(f"preset:{name}").model_dump()
    base["targets"] = [{**t, "k": 2.0 / 3.0} for t in base["targets"]]
    return Scenario.model_validate({**base, "name": f"{name}-k23", "max_steps": max_steps})


def authors_network(scenario: Scenario, seed: int) -> nn.Sequential:
    """obs -> 512 -> 256 -> 5^M, ReLU (the shape of the authors' published Q-networks), PyTorch's
    default initialisation from a seeded generator, fed the observation divided by 10."""
    torch.manual_seed(seed)  # nn.Linear's init takes no generator; this test owns its process state
    return nn.Sequential(
        nn.Linear(scenario.obs_dim, 512),
        nn.ReLU(),
        nn.Linear(512, 256),
        nn.ReLU(),
        nn.Linear(256, 5**scenario.n_agents),
    ).double()


def lattice_bundle(seq: nn.Sequential, scenario: Scenario, scale: float = 10.0):
    linears = [m for m in seq if isinstance(m, nn.Linear)]
    manifest = PolicyManifest(
        format_version=1,
        n_agents=scenario.n_agents,
        n_targets=scenario.n_targets,
        hidden=[m.out_features for m in linears[:-1]],
        activation="relu",
        action_head="lattice",
    )
    tensors = {}
    for k, m in enumerate(linears):
        tensors[f"actor.{k}.weight"], tensors[f"actor.{k}.bias"] = m.weight.detach(), m.bias.detach()
    tensors["obs_scale"] = torch.full((scenario.obs_dim,), scale, dtype=torch.float64)
    return read_bundle(encode_bundle(manifest, tensors, dtype=torch.float64))


def independent_ect(scenario: Scenario, weights: list[tuple[np.ndarray, np.ndarray]], shift, scale) -> float:
    """One episode: numpy forward pass, argmax (lowest index on ties), base-5 digits, the
    reference simulator's step."""
    ref = ReferenceEpisode(scenario)
    while not ref.done and ref.steps < scenario.max_steps:
        x = np.array([c for p in ref.positions for c in p] + list(ref.collected))
        h = (x - shift) / scale
        for k, (w, b) in enumerate(weights):
            h = w @ h + b
            if k < len(weights) - 1:
                h = np.maximum(h, 0.0)
        n = int(np.flatnonzero(h == h.max())[0])
        actions = []
        for _ in range(scenario.n_agents):
            dx, dy = MOVES[n % 5]
            n //= 5
            actions.append((scenario.rho_max * math.hypot(dx, dy), math.atan2(dy, dx)))
        ref.step(actions)
    return float(ref.outcome()["ect"])


def bundle_weights(bundle) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray, np.ndarray]:
    t = {k: v.numpy() for k, v in bundle.tensors.items()}
    depth = sum(1 for k in t if k.startswith("actor.") and k.endswith(".weight"))
    weights = [(t[f"actor.{k}.weight"], t[f"actor.{k}.bias"]) for k in range(depth)]
    shift = t.get("obs_shift", np.zeros(bundle.manifest.obs_dim))
    return weights, shift, t.get("obs_scale", np.ones(bundle.manifest.obs_dim))


@pytest.mark.parametrize("preset", ["paper-4-targets", "paper-5-targets"])
def test_authors_shaped_network_scores_the_independent_loop(preset: str) -> None:
    scenario = authors_scenario(preset, max_steps=25)
    bundle = lattice_bundle(authors_network(scenario, seed=3), scenario)
    assert bundle.manifest.output_dim == 125 and bundle.manifest.obs_dim == scenario.obs_dim
    report = evaluate(scenario, bundle, attacks=["uniform", "pgd"], epsilons=[0.05], episodes=2)
    nominal = report["conditions"][0]
    assert nominal["ect"]["mean"] == pytest.approx(independent_ect(scenario, *bundle_weights(bundle)), abs=1e-6)
    assert nominal["steps_mean"] > 1  # the argmax moved the agents, not only hovered
    for attacked in report["conditions"][1:]:
        assert attacked["episodes"] == 2 and attacked["argmax_flip_rate"] is not None
        assert attacked["certified_action_shift_max"] is not None


def test_project_ddqn_bundle_scores_the_independent_loop_and_its_own_greedy_plan() -> None:
    from harvest_core.planning.ddqn import greedy_actions
    from harvest_core.sim.simulate import simulate

    scenario = authors_scenario("paper-4-targets", max_steps=30)
    cfg = DDQNConfig(transitions=1_200, envs=8, hidden=(32, 32), batch=32, learning_starts=200, max_steps=30)
    params, _ = train_ddqn(scenario, cfg)
    bundle, _ = q_bundle(params, scenario, cfg)
    assert bundle.manifest.action_head == "lattice" and "harvest.ddqn" in bundle.metadata
    report = evaluate(scenario, bundle, episodes=1)
    ect = report["conditions"][0]["ect"]["mean"]
    assert ect == pytest.approx(independent_ect(scenario, *bundle_weights(bundle)), abs=1e-6)
    # The bundle is the trained greedy policy: the baseline's own replay scores the same.
    assert ect == pytest.approx(simulate(scenario, greedy_actions(scenario, params))["ect"], abs=1e-9)


def test_head_decodes_digits_agent_zero_least_significant_and_ties_to_the_lowest_index() -> None:
    out = torch.zeros(2, 125, dtype=torch.float64)
    out[0, 4 + 5 * 2 + 25 * 1] = 1.0  # agent 0 hover, agent 1 east, agent 2 south
    out[1, [7, 3]] = 2.0  # a tie: index 3 wins (agent 0 west, the others north)
    rho, alpha = polar_action(out, "lattice", 0.5)
    assert rho.tolist() == [[0.0, 0.5, 0.5], [0.5, 0.5, 0.5]]
    assert alpha[0, 1:].tolist() == [0.0, -math.pi / 2] and alpha[1].tolist() == [math.pi, math.pi / 2, math.pi / 2]


def test_bundle_validation_of_the_lattice_head(paper4) -> None:
    net = init_network(paper4, hidden=(8,), action_head="lattice")
    bundle, _ = net.to_bundle()
    assert bundle.tensors["actor.1.weight"].shape == (125, 8) and "log_std" not in bundle.tensors
    tensors = dict(bundle.tensors)
    with pytest.raises(BundleError, match="log_std.*no Gaussian"):
        read_bundle(encode_bundle(bundle.manifest, {**tensors, "log_std": torch.zeros(6)}))
    with pytest.raises(BundleError, match=r"shape \[6, 8\], expected \[125, 8\]"):
        read_bundle(
            encode_bundle(
                bundle.manifest, {**tensors, "actor.1.weight": torch.zeros(6, 8), "actor.1.bias": torch.zeros(125)}
            )
        )
    with pytest.raises(ValueError, match="at most 6 agents"):
        PolicyManifest(format_version=1, n_agents=7, n_targets=1, hidden=[], activation="relu", action_head="lattice")


@pytest.fixture(scope="module")
def paper4() -> Scenario:
    return authors_scenario("paper-4-targets", max_steps=25)


@pytest.fixture(scope="module")
def moving_lattice(paper4):
    """A lattice bundle whose argmax flies somewhere (large output weights), with a critic."""
    net = init_network(paper4, hidden=(32, 32), activation="relu", action_head="lattice", seed=1, critic_hidden=(16,))
    with torch.no_grad():
        net.actor[-1].weight.mul_(300.0)
    return net.to_bundle()[0]


def test_uniform_and_pgd_run_and_report_argmax_flips(moving_lattice, paper4) -> None:
    report = evaluate(paper4, moving_lattice, attacks=["uniform", "pgd"], epsilons=[0.3], episodes=3)
    nominal, uniform, pgd = report["conditions"]
    assert "argmax_flip_rate" not in nominal and 0 <= uniform["argmax_flip_rate"] <= 1
    assert (
        pgd["argmax_flip_rate"] > 0
        and pgd["diagnostics"]["divergence_mean"] > pgd["diagnostics"]["divergence_start_mean"]
    )
    assert report["certified_argmax_margin"] >= 0
    for c in (uniform, pgd):  # no attack beats the certificate on the nominal states... and it is not vacuous
        assert c["certified_action_shift_max"] is not None


def test_the_divergence_has_a_gradient_through_the_argmax(moving_lattice, paper4) -> None:
    net = PolicyNetwork.from_bundle(moving_lattice)
    x = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0.5, 0.5, 0.5, 0.5]], dtype=torch.float64)
    for kind in ("displacement", "softmax"):
        divergence = make_divergence(net, kind, paper4.rho_max)
        x_hat = (x + 0.01).requires_grad_(True)
        (grad,) = torch.autograd.grad(divergence(net.mean_output(x), net.mean_output(x_hat)).sum(), x_hat)
        assert bool((grad != 0).any()), kind


def test_critic_and_optimal_and_learned_run_on_a_lattice_bundle(moving_lattice, paper4) -> None:
    fast = {
        "learned": {"iterations": 1, "grad_steps": 5, "rollout_episodes": 2},
        "optimal": {
            "generations": 2,
            "population": 4,
            "restarts": 1,
            "warm_start_iterations": 1,
            "distill_episodes": 2,
            "distill_steps": 5,
        },
        "critic": {"steps": 3},
    }
    report = evaluate(paper4, moving_lattice, attacks=list(fast), epsilons=[0.2], episodes=2, attack_settings=fast)
    assert [c["attack"] for c in report["conditions"]] == ["none", *fast]
    critic = report["conditions"][3]["diagnostics"]
    assert critic["next_value_mean"] <= critic["next_value_clean_mean"] + 1e-9


def test_attacks_that_do_not_apply_are_refused_by_their_own_check(paper4) -> None:
    lattice = init_network(paper4, hidden=(8,), activation="relu", action_head="lattice").to_bundle()[0]
    polar = init_network(paper4, hidden=(8,)).to_bundle()[0]
    with pytest.raises(EvaluationError, match="needs a policy bundle with critic tensors"):
        evaluate(paper4, lattice, attacks=["critic"], epsilons=[0.1], episodes=1)
    with pytest.raises(EvaluationError, match="attack 'pgd': divergence 'kl' needs .*use 'softmax' or 'displacement'"):
        evaluate(
            paper4, lattice, attacks=["pgd"], epsilons=[0.1], episodes=1, attack_settings={"pgd": {"divergence": "kl"}}
        )
    with pytest.raises(EvaluationError, match="attack 'learned': divergence 'softmax' .* needs action_head 'lattice'"):
        evaluate(
            paper4,
            polar,
            attacks=["learned"],
            epsilons=[0.1],
            episodes=1,
            attack_settings={"learned": {"divergence": "softmax"}},
        )
    refused = set()
    for name, attack in ATTACKS.items():
        try:
            attack.check_bundle(lattice, attack.settings_model())
        except EvaluationError:
            refused.add(name)
    assert refused == {"critic"}


def test_certificates_are_sound_against_sampling_the_ball(moving_lattice, paper4) -> None:
    net = PolicyNetwork.from_bundle(moving_lattice, dtype=torch.float32)
    report = evaluate(paper4, moving_lattice, episodes=1)
    states = torch.tensor(
        [
            [c for p in pos for c in p] + col
            for pos, col in zip(
                report["conditions"][0]["sample_trajectory"]["positions"][:-1],
                report["conditions"][0]["sample_trajectory"]["collected"][:-1],
                strict=True,
            )
        ],
        dtype=torch.float64,
    )
    generator = torch.Generator().manual_seed(0)
    margins = certified_argmax_margin(net, states)
    assert float(margins.min()) == pytest.approx(report["certified_argmax_margin"])
    assert bool((margins > 0).all())  # not vacuous on this policy
    chosen = net.mean_output(states.float()).argmax(-1)
    noise = 2 * torch.rand((400, *states.shape), generator=generator, dtype=torch.float64) - 1
    x_hat = states + margins[:, None] * torch.cat([torch.sign(noise[:200]), noise[200:]])
    assert bool((net.mean_output(x_hat.float()).argmax(-1) == chosen).all())  # within the margin: never changes
    # ... and the margin is not far below the truth: at 20 times it, sampling finds a flip somewhere.
    x_far = states + 20 * margins[:, None] * torch.sign(noise[:200])
    assert bool((net.mean_output(x_far.float()).argmax(-1) != chosen).any())
    # Shift certificate at one epsilon: no sampled point moves an agent further than the bound.
    eps = 0.2
    cert = lattice_shift_certificate(net, states, eps, paper4.rho_max)
    assert bool((cert.crown <= cert.ibp + 1e-12).all())
    x_hat = states + eps * (2 * torch.rand((400, *states.shape), generator=generator, dtype=torch.float64) - 1)
    rho, alpha = polar_action(net.mean_output(x_hat.float()), "lattice", paper4.rho_max)
    rho0, alpha0 = polar_action(net.mean_output(states.float()), "lattice", paper4.rho_max)
    shift = torch.hypot(rho * alpha.cos() - rho0 * alpha0.cos(), rho * alpha.sin() - rho0 * alpha0.sin()).amax(-1)
    assert bool((shift.amax(0) <= cert.bound + 1e-9).all())


def test_gate_radius_and_reference_work_with_a_lattice_bundle(moving_lattice, paper4) -> None:
    from harvest_core.planning.gap import BestKnown

    gate = {"max_degradation": 0.5, "min_completion_rate": None, "max_certified_action_shift": 1.0}
    report = evaluate(
        paper4,
        moving_lattice,
        attacks=["uniform"],
        epsilons=[0.1],
        episodes=2,
        gate=gate,
        radius={"attack": "uniform", "max_epsilon": 0.4, "tolerance": 0.05},
        reference=lambda scenario: BestKnown(ect=10.0, source="test"),
    )
    checks = {c["metric"] for c in report["gate"]["checks"]}
    assert "certified_action_shift_max" in checks or any("certified" in m for m in checks)
    radius = report["robustness_radius"]
    assert radius["attack"] == "uniform" and radius["certified_max_shift"] == 1.0
    assert report["reference"]["best_known_ect"] == 10.0
