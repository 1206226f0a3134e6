"""The disruptions of SPEC v3 §6b against an independent one-episode loop written here (not
BatchedEnv): delay, failure and environment factors exactly, action-uniform and dropout
statistically; and `components` on the observation attacks (SPEC §6)."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from harvest_core.attacks import get_attack
from harvest_core.attacks.base import AttackContext, component_mask
from harvest_core.attacks.environment_uniform import apply_factors
from harvest_core.errors import EvaluationError
from harvest_core.evaluation.evaluate import evaluate
from harvest_core.policies.bundle import bundle_bytes, read_bundle
from harvest_core.policies.network import PolicyNetwork, polar_action
from harvest_core.sim.channel import harvest_along, rate
from harvest_core.sim.env import BatchedEnv
from harvest_core.sim.scenario import Scenario

POLICY = Path(__file__).resolve().parents[2] / "policies" / "paper-4-targets.safetensors"


@pytest.fixture(scope="module")
def shipped():
    # In float64: evaluate then runs the network in float64 too, so the batched rows and the loop's
    # one row round alike (a float32 matrix product's last bits depend on the batch's size).
    bundle = read_bundle(bundle_bytes(read_bundle(POLICY.read_bytes()), dtype=torch.float64))
    network = PolicyNetwork.from_bundle(bundle, dtype=torch.float64)
    network.requires_grad_(False)
    return bundle, network


def t64(values) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def one_episode(
    scenario: Scenario,
    network: PolicyNetwork,
    *,
    stop: tuple[int, int] | None = None,
    delay: int = 0,
    lost: Callable[[int], bool] = lambda n: False,
    eta: Callable[[int], np.ndarray] | None = None,
) -> tuple[int, float]:
    """SPEC §3-4 and §6b for one episode, step by step and agent by agent, in plain Python
    (the channel's closed form for the integral). stop = (agent, step); eta(n) -> (M, 2).
    -> (N, ECT)"""
    m, targets = scenario.n_agents, scenario.targets
    xy = [t64([t.position]) for t in targets]
    data = [t.data for t in targets]
    pos = [list(map(float, a.start)) for a in scenario.agents]
    got = [0.0] * len(targets)
    head, rho_max, h = network.manifest.action_head, scenario.rho_max, scenario.height

    def observation() -> list[float]:
        return [c for p in pos for c in p] + list(got)

    def complete(i: int) -> bool:
        return data[i] - got[i] <= 1e-9 * max(1.0, data[i])

    def stopped(j: int, n: int) -> bool:  # agent j does not execute step n
        return stop is not None and stop[0] == j and n >= stop[1]

    history, acted_on, steps = [observation()], None, 0
    for n in range(1, scenario.max_steps + 1):
        shown = history[max(0, n - 1 - delay)]
        if n >= 2 and lost(n):
            shown = acted_on
        acted_on = shown
        rho, alpha = polar_action(network.mean_output(t64([shown]).to(network.obs_shift.dtype)), head, rho_max)
        push = np.zeros((m, 2)) if eta is None else eta(n)
        ends = []
        for j in range(m):
            if stopped(j, n):
                ends.append(pos[j])
                continue
            r = min(max(float(rho[0, j]), 0.0), rho_max)
            a = float(alpha[0, j])
            q = [pos[j][0] + r * math.cos(a) + push[j, 0], pos[j][1] + r * math.sin(a) + push[j, 1]]
            if scenario.bounds is not None:
                q = [min(max(q[c], scenario.bounds[c][0]), scenario.bounds[c][1]) for c in range(2)]
            ends.append(q)
        for i, t in enumerate(targets):
            if complete(i):
                continue
            harvest = 0.0
            for j in range(m):
                if not stopped(j, n):
                    along = harvest_along(t64([[pos[j]]]), t64([[ends[j]]]), xy[i], t64([t.bandwidth]), t64([t.k]), h)
                    harvest += float(along.sum())
            got[i] = data[i] if harvest >= data[i] - got[i] else got[i] + harvest
        pos = ends
        steps = n
        history.append(observation())
        if all(complete(i) for i in range(len(targets))):
            break
    running = [j for j in range(m) if not (stop is not None and stop[0] == j and steps >= stop[1])]
    hover = 0.0
    for i, t in enumerate(targets):
        if not complete(i):
            total = sum(float(rate(t64([pos[j]]), xy[i], t64([t.bandwidth]), t64([t.k]), h)) for j in running)
            hover = max(hover, (data[i] - got[i]) / total)
    travel = max(
        (math.dist(pos[j], scenario.agents[j].final) for j in running),
        default=0.0,
    )
    return steps, steps + hover + travel / rho_max


def condition(report: dict, attack: str, epsilon: float) -> dict:
    return next(c for c in report["conditions"] if c["attack"] == attack and c["epsilon"] == epsilon)


def test_delay_matches_the_one_episode_loop_exactly(paper4, shipped):
    bundle, network = shipped
    report = evaluate(paper4, bundle, attacks=["delay"], epsilons=[1, 3], episodes=5)
    for k in (1, 3):
        got = condition(report, "delay", k)
        _, want = one_episode(paper4, network, delay=k)
        assert got["ect"]["mean"] == pytest.approx(want, rel=1e-9)
        assert got["worst_case"] == {"ect": got["ect"]["mean"], "delay": k}
    # Planted-bug check: the loop tells delays apart (a delay that did nothing would pass above).
    assert one_episode(paper4, network, delay=3)[1] != pytest.approx(one_episode(paper4, network)[1], rel=1e-6)


def test_failure_matches_the_one_episode_loop_exactly(paper4, shipped):
    bundle, network = shipped
    report = evaluate(paper4, bundle, attacks=["failure"], epsilons=[0.5], episodes=7)
    nominal_steps, _ = one_episode(paper4, network)
    step = max(1, math.ceil(0.5 * nominal_steps))
    ects = [one_episode(paper4, network, stop=(j, step))[1] for j in range(paper4.n_agents)]
    got = condition(report, "failure", 0.5)
    assert got["episodes"] == paper4.n_agents  # one episode per agent, whatever was asked
    assert got["ect"]["mean"] == pytest.approx(float(np.mean(ects)), rel=1e-9)
    assert got["ect"]["max"] == pytest.approx(max(ects), rel=1e-9)
    worst = int(np.argmax(ects))
    assert got["worst_case"]["agent"] == worst and got["worst_case"]["step"] == step
    assert got["worst_case"]["ect"] == pytest.approx(max(ects), rel=1e-9)


def test_environment_factors_match_the_scenario_with_them_applied(paper4, shipped):
    bundle, network = shipped
    factors = {"k": [0.9, 1.1, 0.95, 1.05], "bandwidth": [1.1, 0.9, 1.0, 0.92], "data": [1.08, 0.97, 1.1, 1.0]}
    env = BatchedEnv(paper4, 2)
    state = env.disrupt(
        env.initial_state(),
        torch.tensor([1]),
        k_factor=t64(factors["k"]),
        bandwidth_factor=t64(factors["bandwidth"]),
        data_factor=t64(factors["data"]),
        height_factor=1.2,
    )
    head = network.manifest.action_head
    from harvest_core.sim.rollout import play

    def act(obs, rows, n):
        return polar_action(network.mean_output(obs.to(network.obs_shift.dtype)), head, env.rho_max)

    ect = env.outcome(play(env, act, state)).ect
    applied = apply_factors(paper4, {**factors, "height": 1.2})
    assert float(ect[1]) == pytest.approx(one_episode(applied, network)[1], rel=1e-9)
    assert float(ect[0]) == pytest.approx(one_episode(paper4, network)[1], rel=1e-9)  # row 0 untouched


def test_environment_worst_factors_replay_nominally_to_1e9(paper4, shipped):
    bundle, _ = shipped
    settings = {"environment-worst": {"parameters": ["k", "data"], "max_vertices": 256}}
    report = evaluate(
        paper4, bundle, attacks=["environment-worst"], epsilons=[0.1], episodes=3, attack_settings=settings
    )
    worst = condition(report, "environment-worst", 0.1)["worst_case"]
    assert set(worst["factors"]) == {"k", "data"}
    assert all(f in (0.9, 1.1) for f in worst["factors"]["k"] + worst["factors"]["data"])
    replay = evaluate(apply_factors(paper4, worst["factors"]), bundle, episodes=1)
    assert replay["conditions"][0]["ect"]["mean"] == pytest.approx(worst["ect"], rel=1e-9, abs=0)
    assert worst["ect"] > report["conditions"][0]["ect"]["mean"]  # the worst world hurts


def _mean_se(values: list[float]) -> tuple[float, float]:
    a = np.asarray(values)
    return float(a.mean()), float(a.std(ddof=1) / math.sqrt(a.size))


def test_action_uniform_agrees_with_the_loop_in_distribution(paper4, shipped):
    bundle, network = shipped
    n, eps = 40, 0.2
    got = condition(
        evaluate(paper4, bundle, attacks=["action-uniform"], epsilons=[eps], episodes=n), "action-uniform", eps
    )
    rng = np.random.default_rng(1)
    ects = [one_episode(paper4, network, eta=lambda step: rng.uniform(-eps, eps, (3, 2)))[1] for _ in range(n)]
    mean, se = _mean_se(ects)
    se_got = got["ect"]["std"] / math.sqrt(n)
    assert abs(got["ect"]["mean"] - mean) <= 3 * math.hypot(se, se_got)
    assert got["ect"]["std"] > 0  # the noise is per episode


def test_dropout_agrees_with_the_loop_in_distribution(paper4, shipped):
    bundle, network = shipped
    n, p = 40, 0.5
    got = condition(evaluate(paper4, bundle, attacks=["dropout"], epsilons=[p], episodes=n), "dropout", p)
    rng = np.random.default_rng(2)
    ects = [one_episode(paper4, network, lost=lambda step: rng.random() < p)[1] for _ in range(n)]
    mean, se = _mean_se(ects)
    se_got = got["ect"]["std"] / math.sqrt(n)
    assert abs(got["ect"]["mean"] - mean) <= 3 * math.hypot(se, se_got)
    assert got["ect"]["std"] > 0


FAST = {
    "uniform": {},
    "pgd": {"steps": 3},
    "learned": {"iterations": 1, "rollout_episodes": 2, "grad_steps": 2, "batch_size": 16, "hidden": [8]},
    "optimal": {
        "hidden": [8],
        "generations": 1,
        "population": 2,
        "restarts": 1,
        "warm_start_iterations": 1,
        "distill_from": ["pgd"],
        "distill_episodes": 1,
        "distill_steps": 2,
    },
}


@pytest.mark.parametrize("attack", sorted(FAST))
@pytest.mark.parametrize("components", ["positions", "data", "agent:1"])
def test_components_zero_off_the_chosen_ones_and_budget_on_them(paper4, shipped, attack, components):
    _, network = shipped
    eps = 0.05
    settings = get_attack(attack).settings_model.model_validate({**FAST[attack], "components": components})
    mask = component_mask(components, 3, 4)
    context = AttackContext(network, BatchedEnv(paper4, 4), eps, torch.Generator().manual_seed(0), components=mask)
    perturbation = get_attack(attack).build(context, settings)
    env = BatchedEnv(paper4, 1)
    obs = env.observe(env.initial_state()).repeat(8, 1) + torch.rand(8, 10, generator=torch.Generator().manual_seed(3))
    delta = perturbation.perturb(obs, torch.Generator().manual_seed(1)) - obs
    assert bool((delta[:, mask == 0] == 0).all())
    assert float(delta.abs().max()) <= eps * (1 + 1e-9)
    assert float(delta[:, mask == 1].abs().max()) > 0  # the chosen components do move


@pytest.mark.parametrize(
    ("attack", "epsilon"),
    [("delay", 1.5), ("delay", 0), ("dropout", 1), ("environment-uniform", 1), ("failure", 0), ("failure", 1.2)],
)
def test_an_epsilon_outside_its_meaning_names_the_field(paper4, shipped, attack, epsilon):
    with pytest.raises(EvaluationError) as err:
        evaluate(paper4, shipped[0], attacks=[attack], epsilons=[epsilon], episodes=1)
    assert err.value.loc == ("epsilons", 0)
    assert attack in str(err.value)


@pytest.mark.parametrize(
    ("attack", "settings", "field"),
    [
        ("environment-worst", {"parameters": ["k", "wind"]}, "parameters"),
        ("pgd", {"components": "agent:3"}, "components"),
        ("delay", {"components": "positions"}, "components"),
    ],
)
def test_bad_settings_name_the_field(paper4, shipped, attack, settings, field):
    eps = 1 if attack == "delay" else 0.1
    with pytest.raises(EvaluationError) as err:
        evaluate(paper4, shipped[0], attacks=[attack], epsilons=[eps], episodes=1, attack_settings={attack: settings})
    assert err.value.loc[:3] == ("attack_settings", attack, field)


def test_batched_rows_with_different_disruptions_are_independent(paper4, shipped):
    """Rows of one batch carry their own disruption: each row equals that disruption alone."""
    _, network = shipped
    env = BatchedEnv(paper4, 3)
    state = env.disrupt(env.initial_state(), torch.tensor([1]), delay=2)
    stops = torch.full((1, 3), 2**62, dtype=torch.int64)
    stops[0, 2] = 4
    state = env.disrupt(state, torch.tensor([2]), stop_step=stops)
    head = network.manifest.action_head
    from harvest_core.sim.rollout import play

    def act(obs, rows, n):
        return polar_action(network.mean_output(obs.to(network.obs_shift.dtype)), head, env.rho_max)

    ect = env.outcome(play(env, act, state)).ect
    assert float(ect[0]) == pytest.approx(one_episode(paper4, network)[1], rel=1e-9)
    assert float(ect[1]) == pytest.approx(one_episode(paper4, network, delay=2)[1], rel=1e-9)
    assert float(ect[2]) == pytest.approx(one_episode(paper4, network, stop=(2, 4))[1], rel=1e-9)


def test_delay_radius_bisects_whole_steps_and_failure_radius_stop_steps(paper4, shipped):
    bundle, network = shipped
    gate = {"max_degradation": 0.1}
    delay = evaluate(paper4, bundle, episodes=1, gate=gate, radius={"attack": "delay", "max_epsilon": 6})
    radius = delay["robustness_radius"]
    assert all(p["epsilon"] == int(p["epsilon"]) for p in radius["probes"])
    # One step late is +7 % on this policy, two +15 % (test above and docs/disruptions.md).
    assert radius["robustness_radius"] == 1 and radius["bracket"] == [1, 2]
    failure = evaluate(paper4, bundle, episodes=1, gate=gate, radius={"attack": "failure"})["robustness_radius"]
    n0, _ = one_episode(paper4, network)
    passed, failed = failure["bracket"]
    assert failed is not None and failed < passed == failure["robustness_radius"]
    # The bracket's ends are adjacent stop steps; every probe is a fraction s / N0 whose stop step is s.
    assert math.ceil(passed * n0) == math.ceil(failed * n0) + 1
    for probe in failure["probes"]:
        assert math.ceil(probe["epsilon"] * n0) == round(probe["epsilon"] * n0)


def test_action_noise_comes_after_the_clip_of_rho_and_before_the_bounds_clamp(paper4):
    env = BatchedEnv(paper4, 2)
    positions = t64([[[9.95, 5.0], [5.0, 5.0], [5.0, 5.0]], [[5.0, 5.0], [5.0, 5.0], [5.0, 9.99]]])
    rho = t64([[5.0, 5.0, 0.0], [0.0, 0.0, 0.0]])  # clipped to rho_max = 1
    eta = t64([[[0.1, 0.0], [0.1, -0.2], [0.0, 0.0]], [[-0.05, 0.05], [0.0, 0.0], [0.0, 0.3]]])
    end = env.endpoints(positions, rho, torch.zeros_like(rho), eta)
    want = t64([[[10.0, 5.0], [6.1, 4.8], [5.0, 5.0]], [[4.95, 5.05], [5.0, 5.0], [5.0, 10.0]]])
    torch.testing.assert_close(end, want, rtol=0, atol=1e-12)
