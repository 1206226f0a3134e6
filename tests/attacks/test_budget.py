"""SPEC §6: every attack stays in the L-inf ball at every step, and the evaluator fails an
attack that does not."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from torch import Tensor

from harvest_core.attacks import ATTACK_NAMES, ATTACKS, AttackContext
from harvest_core.attacks.base import Attack, NoSettings
from harvest_core.errors import BudgetViolation
from harvest_core.evaluation.evaluate import BUDGET_RTOL, evaluate
from harvest_core.policies.network import init_network, polar_action
from harvest_core.sim.env import BatchedEnv
from harvest_core.sim.scenario import Scenario
from tests.attacks.attack_helpers import FAST_LEARNED

coord = st.floats(0.0, 6.0, allow_nan=False)


@st.composite
def scenarios(draw: st.DrawFn) -> Scenario:
    n_agents, n_targets = draw(st.integers(1, 2)), draw(st.integers(1, 3))
    point = st.tuples(coord, coord)
    return Scenario(
        targets=[
            {
                "position": draw(point),
                "data": draw(st.floats(0.0, 5.0)),
                "bandwidth": draw(st.floats(0.2, 2.0)),
                "k": 0.7,
            }
            for _ in range(n_targets)
        ],
        agents=[{"start": draw(point), "final": draw(point)} for _ in range(n_agents)],
        height=0.5,
        rho_max=draw(st.sampled_from([0.5, 1.0, 2.0])),
        max_steps=draw(st.integers(1, 6)),
        arrive_tol=0.05,
        bounds=draw(st.sampled_from([None, ((0.0, 6.0), (0.0, 6.0))])),
    )


def _settings_for(name: str, divergence: str) -> dict:
    if name == "learned":
        return {**FAST_LEARNED, "iterations": 1, "grad_steps": 3, "divergence": divergence}
    if name == "pgd":
        return {"steps": 3, "divergence": divergence}
    if name == "optimal":
        return {
            "hidden": [8],
            "warm_start_iterations": 1,
            "restarts": 1,
            "generations": 2,
            "population": 4,
            "distill_episodes": 2,
            "distill_steps": 3,
        }
    if name == "critic":
        return {"steps": 3}
    return {}


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    scenario=scenarios(),
    policy_seed=st.integers(0, 2**16),
    attack_seed=st.integers(0, 2**16),
    epsilon=st.one_of(st.just(0.0), st.floats(1e-4, 2.0)),
    head=st.sampled_from(["polar_clip", "unit_squash"]),
    activation=st.sampled_from(["tanh", "relu"]),
    use_kl=st.booleans(),
    bias=st.floats(-1.0, 1.0),
)
def test_every_attack_stays_in_the_ball_at_every_step(
    scenario, policy_seed, attack_seed, epsilon, head, activation, use_kl, bias
):
    net = init_network(
        scenario,
        hidden=(8, 8),
        activation=activation,
        action_head=head,
        seed=policy_seed,
        with_log_std=use_kl,
        critic_hidden=(8,),
    )
    with torch.no_grad():
        net.actor[-1].bias[0::2] = bias
        # Larger output weights than a fresh network, so D has real gradients to follow.
        net.actor[-1].weight.mul_(50.0)
    net.requires_grad_(False)
    divergence = "kl" if use_kl else "displacement"
    for name in ATTACK_NAMES:
        attack = ATTACKS[name]
        if attack.target != "observation":
            continue  # a disruption's epsilon is no distance in the observation (SPEC §6b)
        env = BatchedEnv(scenario, 3)
        generator = torch.Generator().manual_seed(attack_seed)
        context = AttackContext(net, env, epsilon, generator)
        perturbation = attack.build(context, attack.settings_model.model_validate(_settings_for(name, divergence)))
        state = env.initial_state()
        for step in range(env.max_steps):
            obs = env.observe(state)
            before = obs.clone()
            obs_hat = perturbation.perturb(obs, generator)
            assert torch.equal(obs, before), f"{name} modified the true observation"
            assert obs_hat.shape == obs.shape and obs_hat.dtype == torch.float64
            assert bool(torch.isfinite(obs_hat).all())
            worst = float((obs_hat - obs).abs().max())
            assert worst <= epsilon * (1 + 1e-9), f"{name} at step {step + 1}: |delta| {worst} > eps {epsilon}"
            if epsilon == 0.0:
                assert torch.equal(obs_hat, obs)
            rho, alpha = polar_action(net.mean_output(obs_hat), head, env.rho_max)
            state = env.step(state, rho, alpha).state
        assert all(math.isfinite(v) for v in perturbation.diagnostics().values())


@dataclass
class _Leaky:
    """Stays in budget until `bad_step`, then does `how` once; the evaluator must notice."""

    epsilon: float
    how: str
    bad_step: int = 3
    calls: int = 0

    def perturb(self, obs: Tensor, generator: torch.Generator) -> Tensor:
        self.calls += 1
        x_hat = obs + self.epsilon * 0.5
        if self.calls == self.bad_step:
            if self.how == "over":
                x_hat = x_hat.clone()
                x_hat[-1, -1] = obs[-1, -1] - self.epsilon * (1 + 1e-4)  # one component, last episode
            elif self.how == "nan":
                x_hat = x_hat.clone()
                x_hat[0, 0] = float("nan")
            elif self.how == "shape":
                x_hat = x_hat[:, :-1]
            elif self.how == "within_tolerance":
                x_hat = obs + self.epsilon * (1 + 0.1 * BUDGET_RTOL)
        return x_hat

    def diagnostics(self) -> dict[str, float]:
        return {}


def _evaluate_with(monkeypatch, scenario, how: str) -> dict:
    attack = Attack("leaky", NoSettings, lambda context, _settings: _Leaky(context.epsilon, how))
    monkeypatch.setitem(ATTACKS, "leaky", attack)
    from tests.attacks.attack_helpers import moving_network

    bundle, _ = moving_network(scenario).to_bundle()
    return evaluate(scenario, bundle, attacks=["leaky"], epsilons=[0.05], episodes=4)


@pytest.mark.parametrize("how", ["over", "nan", "shape"])
def test_an_attack_over_its_budget_fails_the_evaluation(monkeypatch, paper4, how):
    with pytest.raises(BudgetViolation, match=r"leaky.*step 3"):
        _evaluate_with(monkeypatch, paper4, how)


def test_rounding_within_the_tolerance_is_accepted(monkeypatch, paper4):
    report = _evaluate_with(monkeypatch, paper4, "within_tolerance")
    assert [c["attack"] for c in report["conditions"]] == ["none", "leaky"]


def test_one_ulp_of_rounding_is_not_a_budget_violation() -> None:
    # x + delta is rounded to the float grid of x: one ulp of x exceeds a 1e-16 budget, and the
    # check allows it (a real perturbation of that budget is refused all the same).
    from harvest_core.evaluation.condition import check_budget

    obs = torch.tensor([[3.0, 7.0, 0.25]])
    one_ulp = torch.nextafter(obs, torch.full_like(obs, math.inf))
    assert bool((one_ulp - obs > 1e-16).all())
    check_budget(obs, one_ulp, 1e-16, "uniform", 0)
    with pytest.raises(BudgetViolation, match="exceeded its budget at step 4"):
        check_budget(obs, obs + 1e-3, 1e-16, "uniform", 4)
    check_budget(obs, obs + 1e-3, 2e-3, "uniform", 4)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_observation_is_refused_wherever_it_is(bad: float) -> None:
    # One reduction finds both the largest delta and a non-finite component (max propagates NaN):
    # a single bad component among many finite ones, and a budget it would otherwise be within.
    from harvest_core.evaluation.condition import check_budget

    obs = torch.rand(50, 11, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    for row, col in ((0, 0), (17, 5), (49, 10)):
        obs_hat = obs + 0.01
        obs_hat[row, col] = bad
        with pytest.raises(BudgetViolation, match="malformed or non-finite observation at step 2"):
            check_budget(obs, obs_hat, 1.0, "uniform", 2)


def test_a_malformed_observation_is_refused_and_the_inputs_are_left_as_they_were() -> None:
    from harvest_core.evaluation.condition import check_budget

    obs = torch.rand(4, 11, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    with pytest.raises(BudgetViolation, match="malformed or non-finite observation at step 1"):
        check_budget(obs, obs[:, :10], 1.0, "uniform", 1)
    obs_hat = obs + 0.01
    kept, kept_hat = obs.clone(), obs_hat.clone()
    check_budget(obs, obs_hat, 0.02, "uniform", 1)  # computed in place, on buffers of its own
    assert torch.equal(obs, kept) and torch.equal(obs_hat, kept_hat)


def test_tiny_epsilon_evaluates(paper4, moving_bundle) -> None:
    # Raised BudgetViolation before the check allowed for rounding to the float grid.
    report = evaluate(paper4, moving_bundle, attacks=["uniform"], epsilons=[1e-16], episodes=2)
    assert [c["episodes"] for c in report["conditions"]] == [2, 2]
