"""Certified worst-case ECT (SPEC §6c): the bound of `verify.reachability` is never exceeded by
any perturbation sequence we can find (dense random and corner sequences, a brute force over a
discretised ball, pgd and optimal through `evaluate`), holds the float32 nominal run at
epsilon 0, and each transfer function of a step holds the true image of big sets (where a
dropped remainder or a shrunken box shows)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from harvest_core.evaluation.evaluate import evaluate
from harvest_core.policies.network import PolicyNetwork, init_network, polar_action
from harvest_core.sim.channel import harvest_along
from harvest_core.sim.env import BatchedEnv
from harvest_core.sim.rollout import play
from harvest_core.sim.scenario import Scenario
from harvest_core.verify.reach_step import Targets, endpoints, harvest, network_output
from harvest_core.verify.reachability import NOT_PROVED, certify_ect, component_mask, network_model
from harvest_core.verify.zonotope import Zonotope


def _scenario(seed: int, agents: int = 1, targets: int = 1, max_steps: int = 12, data: float | None = None) -> Scenario:
    rng = np.random.default_rng(seed)
    return Scenario.model_validate(
        {
            "name": f"tiny-{seed}",
            "targets": [
                {
                    "position": rng.uniform(1.5, 4.5, 2).tolist(),
                    "data": float(rng.uniform(0.6, 1.6)) if data is None else data,
                    "bandwidth": float(rng.uniform(0.8, 1.6)),
                    "k": 0.7,
                }
                for _ in range(targets)
            ],
            "agents": [
                {"start": rng.uniform(0.2, 1.5, 2).tolist(), "final": rng.uniform(4.0, 5.5, 2).tolist()}
                for _ in range(agents)
            ],
            "height": 0.5,
            "rho_max": 1.0,
            "max_steps": max_steps,
            "arrive_tol": 0.05,
            "termination": "data",
            "bounds": [[0, 6], [0, 6]],
        }
    )


def _network(scenario: Scenario, seed: int, head: str = "polar_clip", activation: str = "tanh") -> PolicyNetwork:
    """A random float32 policy that moves (rho bias 0.6) and reacts to its input (output x 30)."""
    net = init_network(scenario, hidden=(16, 16), activation=activation, action_head=head, seed=seed)
    with torch.no_grad():
        net.actor[-1].weight.mul_(30)
        net.actor[-1].bias[0::2] = 0.6
    bundle, _ = net.to_bundle()
    out = PolicyNetwork.from_bundle(bundle, dtype=torch.float32)
    out.requires_grad_(False)
    return out


def _attacked_ects(
    scenario: Scenario, net: PolicyNetwork, deltas: torch.Tensor, completed: bool = False, steps: bool = False
) -> torch.Tensor:
    """ECT of each perturbation sequence deltas (E, steps, 2M + T), the last step's delta
    repeated beyond its end, through the project's own rollout (what the evaluator runs); or
    whether each completed, or its steps N."""
    env = BatchedEnv(scenario, deltas.shape[0])
    head, last = net.manifest.action_head, deltas.shape[1] - 1

    def act(obs, episodes, n):
        with torch.no_grad():
            out = net.mean_output(obs + deltas[episodes, min(n, last)])
        return polar_action(out, head, scenario.rho_max)

    outcome = env.outcome(play(env, act))
    return outcome.completed if completed else outcome.steps if steps else outcome.ect


def _dense_deltas(eps: float, steps: int, dim: int, mask: np.ndarray, seed: int) -> torch.Tensor:
    """Random uniform and random corner sequences, and every constant corner sequence."""
    g = torch.Generator().manual_seed(seed)
    uniform = 2 * torch.rand((200, steps, dim), generator=g, dtype=torch.float64) - 1
    corners = torch.sign(2 * torch.rand((200, steps, dim), generator=g, dtype=torch.float64) - 1)
    constant = torch.tensor(list(itertools.product([-1.0, 1.0], repeat=dim)), dtype=torch.float64)
    constant = constant[:, None, :].expand(-1, steps, -1)
    zero = torch.zeros((1, steps, dim), dtype=torch.float64)
    return eps * torch.cat([uniform, corners, constant, zero]) * torch.from_numpy(mask)


@pytest.mark.parametrize(
    ("seed", "agents", "targets", "head", "eps", "components"),
    [
        (0, 1, 1, "polar_clip", 0.01, "all"),
        (1, 2, 1, "polar_clip", 0.02, "all"),
        (20, 1, 2, "unit_squash", 0.02, "all"),
        (3, 2, 2, "polar_clip", 0.005, "positions"),
        (4, 2, 1, "polar_clip", 0.03, "agent:1"),
        (20, 1, 2, "unit_squash", 0.05, "data"),
    ],
)
def test_no_dense_perturbation_sequence_exceeds_the_bound(seed, agents, targets, head, eps, components):
    scenario = _scenario(seed, agents, targets)
    net = _network(scenario, seed, head)
    found = certify_ect(scenario, net, eps, components)
    assert found.bound is not None, found
    mask = component_mask(components, agents, targets)
    ect = _attacked_ects(scenario, net, _dense_deltas(eps, scenario.max_steps, len(mask), mask, seed))
    assert float(ect.max()) <= found.bound
    # Not vacuous: the bound stays near what the perturbations reach.
    assert found.bound <= float(ect.max()) + 1.5


def test_brute_force_over_a_discretised_ball_lies_under_the_bound():
    """1 agent, 1 target, 3 steps: every sequence of deltas in {-eps, 0, eps}^3 per step."""
    base = _scenario(11, max_steps=3, data=1.0)
    net = _network(base, 11)
    # Data just below what the nominal run harvests in two steps: it completes at step 2, and
    # the perturbed runs at step 2 or 3 (so the bound's choice of the completion step is tried).
    env = BatchedEnv(base, 1)
    state = env.initial_state()
    for _ in range(2):
        with torch.no_grad():
            rho, alpha = polar_action(net.mean_output(env.observe(state)), "polar_clip", 1.0)
        state = env.step(state, rho, alpha).state
    data = 0.999 * float(state.collected[0, 0])
    scenario = Scenario.model_validate(
        {**base.model_dump(), "targets": [{**base.targets[0].model_dump(), "data": data}]}
    )
    eps = 0.02
    levels = torch.tensor(list(itertools.product([-eps, 0.0, eps], repeat=3)), dtype=torch.float64)  # (27, 3)
    index = torch.tensor(list(itertools.product(range(27), repeat=3)))  # (19683, 3)
    deltas = levels[index]  # (19683, 3 steps, 3)
    ect = _attacked_ects(scenario, net, deltas)
    assert set(_attacked_ects(scenario, net, deltas, steps=True).tolist()) == {2, 3}
    found = certify_ect(scenario, net, eps)
    assert found.bound is not None
    assert float(ect.max()) <= found.bound <= float(ect.max()) + 0.5
    assert float(ect.max()) > float(ect.min())  # the perturbations matter in this case


@pytest.mark.parametrize("seed", range(6))
def test_the_bound_at_epsilon_zero_holds_the_float32_nominal_run(seed):
    """At epsilon 0 the set is the nominal run plus the float32 network's rounding: the bound
    must hold the float32 run (it differs from the float64 one in the last digits, either way)
    and stay within a hair of it; a run that does not complete is not proved to."""
    scenario = _scenario(100 + seed, agents=2, targets=2)
    net = _network(scenario, 100 + seed, "unit_squash" if seed % 2 else "polar_clip")
    zero = torch.zeros((1, 1, 6), dtype=torch.float64)
    nominal = float(_attacked_ects(scenario, net, zero)[0])
    found = certify_ect(scenario, net, 0.0)
    if not bool(_attacked_ects(scenario, net, zero, completed=True)[0]):
        assert found.bound is None
        return
    assert found.bound is not None
    assert nominal <= found.bound <= nominal + 1e-3


def test_an_unprovable_case_is_null_with_the_reason():
    scenario = _scenario(7, max_steps=2, data=50.0)  # 50 units of data cannot be had in 2 steps
    found = certify_ect(scenario, _network(scenario, 7), 0.01)
    assert found.bound is None and found.reason == NOT_PROVED


def _sampled_symbols(symbols: int, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate([np.sign(rng.uniform(-1, 1, (n, symbols))), rng.uniform(-1, 1, (n, symbols))])


def _holds(out: Zonotope, symbols: int, points: np.ndarray, true_values: np.ndarray) -> bool:
    """Each sampled point's true image minus the output's part in the input's symbols lies
    within the output's fresh symbols (a necessary condition of containment)."""
    residual = true_values - (out.centre + points @ out.generators[:, :symbols].T)
    fresh = np.abs(out.generators[:, symbols:]).sum(1)
    return bool(np.all(np.abs(residual) <= fresh * (1 + 1e-9) + 1e-12))


def _random_zonotope(rng, centre, spread, symbols):
    return Zonotope(np.asarray(centre, dtype=np.float64), rng.uniform(-spread, spread, (len(centre), symbols)))


@pytest.mark.parametrize("bounded", [False, True])
def test_the_endpoint_holds_the_true_moves_of_a_wide_set(bounded):
    rng = np.random.default_rng(3)
    s = 6
    p = _random_zonotope(rng, [0.5, 5.6, 3.0, 3.0], 0.05, s)
    rho = _random_zonotope(rng, [0.7, 0.4], 0.08, s)
    alpha = _random_zonotope(rng, [1.0, -2.0], 0.25, s)
    box = (np.array([0.0, 0.0]), np.array([6.0, 6.0])) if bounded else None
    out = endpoints(p, rho, alpha, box)
    e = _sampled_symbols(s, 300, 4)
    pv, rv, av = (e @ z.generators.T + z.centre for z in (p, rho, alpha))
    q = pv.reshape(-1, 2, 2) + rv[..., None] * np.stack([np.cos(av), np.sin(av)], -1)
    if bounded:
        q = np.clip(q, 0.0, 6.0)
    assert _holds(out, s, e, q.reshape(-1, 4))


def test_the_harvest_holds_the_true_harvest_of_a_wide_set_of_moves():
    rng = np.random.default_rng(5)
    s = 5
    targets = Targets(
        xy=np.array([[2.0, 2.0], [3.0, 1.0]]),
        data=np.array([5.0, 5.0]),
        bandwidth=np.array([1.0, 2.0]),
        k=np.array([0.7, 0.7]),
        height=0.5,
    )
    start = _random_zonotope(rng, [1.5, 2.0, 2.0, 1.2], 0.06, s)
    end = _random_zonotope(rng, [2.3, 2.1, 2.0, 1.2], 0.06, s)  # the second agent hovers at the centre
    out = harvest(targets, start, end)
    e = _sampled_symbols(s, 300, 6)
    p, q = (torch.from_numpy(e @ z.generators.T + z.centre).view(-1, 2, 2) for z in (start, end))
    tensors = [torch.from_numpy(a) for a in (targets.xy, targets.bandwidth, targets.k)]
    true = harvest_along(p, q, *tensors, targets.height).sum(1).numpy()
    assert _holds(out, s, e, true)


@pytest.mark.parametrize("head", ["polar_clip", "unit_squash"])
def test_the_network_output_holds_the_float32_network_on_a_wide_set(head):
    scenario = _scenario(9, agents=2, targets=1)
    net = _network(scenario, 9, head)
    rng = np.random.default_rng(8)
    s = 5
    obs = _random_zonotope(rng, [1.0, 1.0, 3.0, 2.0, 0.5], 0.3, s)
    out = network_output(network_model(net), obs)
    e = _sampled_symbols(s, 300, 9)
    x = torch.from_numpy(e @ obs.generators.T + obs.centre)
    with torch.no_grad():
        true = net.mean_output(x).double().numpy()
    assert _holds(out, s, e, true)


def test_evaluate_brackets_the_worst_case_under_pgd_and_optimal(tmp_path):
    scenario = _scenario(21, agents=2, targets=1)
    net = _network(scenario, 21)
    bundle, _ = net.to_bundle()
    report = evaluate(
        scenario,
        bundle,
        attacks=["pgd", "optimal"],
        epsilons=[0.01, 0.03],
        episodes=2,
        certify_ect=True,
        attack_settings={"optimal": {"generations": 4, "population": 8, "restarts": 1, "warm_start_iterations": 1}},
        gate={"max_certified_ect": 1e6, "max_degradation": None, "min_completion_rate": None},
    )
    for condition in report["conditions"]:
        bound = condition["certified_ect_max"]
        assert bound is not None and condition["ect"]["max"] <= bound, condition["attack"]
    summary = report["certified_ect"]
    assert {b["epsilon"] for b in summary["worst_case_bracket"]} == {0.01, 0.03}
    for b in summary["worst_case_bracket"]:
        low, high = b["bracket"]
        assert high is None or low <= high
    assert summary["certified_completion_radius"] >= 0.03 or summary["worst_case_bracket"][1]["bracket"][1] is None
    assert report["gate"]["passed"]
    assert {c["metric"] for c in report["gate"]["checks"]} == {"certified_ect"}
    plain = evaluate(scenario, bundle, episodes=1)
    assert "certified_ect_max" not in plain["conditions"][0] and "certified_ect" not in plain


def test_the_gate_on_the_certified_ect_needs_it_asked_for():
    from harvest_core.errors import EvaluationError

    scenario = _scenario(22)
    bundle, _ = _network(scenario, 22).to_bundle()
    with pytest.raises(EvaluationError, match="certify-ect") as caught:
        evaluate(scenario, bundle, attacks=["pgd"], epsilons=[0.01], episodes=1, gate={"max_certified_ect": 10})
    assert caught.value.loc == ("gate", "max_certified_ect")


def test_components_are_checked():
    with pytest.raises(ValueError, match="components"):
        component_mask("agent:3", 2, 1)
    assert component_mask("agent:1", 2, 1).tolist() == [0, 0, 1, 1, 0]
    assert math.isclose(component_mask("data", 2, 1).sum(), 1)
