"""The batched simulator (E episodes at once) against the one-episode scalar reference,
episode by episode, with action sequences that hover, clip, push out of bounds and wander."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from harvest_core.evaluation.reference import ReferenceEpisode
from harvest_core.sim.env import BatchedEnv
from harvest_core.sim.scenario import parse_scenario

TOL = 1e-9

SCENARIO = {
    "name": "batched-vs-reference",
    "targets": [
        {"position": [1.0, 1.0], "data": 1.5, "bandwidth": 1.0, "k": 0.7},
        {"position": [3.0, 3.0], "data": 2.0, "bandwidth": 1.5, "k": 0.7},
        {"position": [2.0, 0.5], "data": 0.0, "bandwidth": 1.0, "k": 0.7},
        {"position": [0.5, 3.5], "data": 0.8, "bandwidth": 0.5, "k": 0.9},
    ],
    "agents": [
        {"start": [0.0, 0.0], "final": [0.5, 0.5]},
        {"start": [4.0, 4.0], "final": [3.5, 3.5]},
    ],
    "height": 0.5,
    "rho_max": 0.8,
    "max_steps": 14,
    "arrive_tol": 1.0,
    "bounds": [[0.0, 4.0], [0.0, 4.0]],
}


def action_sequences(rng: np.random.Generator, episodes: int, steps: int, agents: int) -> np.ndarray:
    """(E, steps, M, 2) polar actions; episode kinds cycle through the patterns below."""
    out = np.zeros((episodes, steps, agents, 2))
    for e in range(episodes):
        kind = e % 6
        rho = rng.uniform(-0.3, 1.4, (steps, agents))
        alpha = rng.uniform(-10, 10, (steps, agents))
        if kind == 0:  # hover throughout
            rho[:] = 0.0
        elif kind == 1:  # negative rho: never moves
            rho = -rng.uniform(0, 2, (steps, agents))
        elif kind == 2:  # always over rho_max: clipped
            rho = rng.uniform(1.0, 5.0, (steps, agents))
        elif kind == 3:  # push out of bounds: agent 0 to the south-west, agent 1 north-east
            rho[:] = 1.0
            alpha[:, 0] = rng.choice([math.pi, -math.pi / 2, -3 * math.pi / 4], steps)
            alpha[:, 1] = rng.choice([0.0, math.pi / 2, math.pi / 4], steps)
        elif kind == 4:  # head for the targets then home, with some hovering
            rho[rng.random((steps, agents)) < 0.3] = 0.0
            alpha[:, 0] = math.pi / 4 + rng.normal(0, 0.3, steps)
            alpha[:, 1] = -3 * math.pi / 4 + rng.normal(0, 0.3, steps)
            alpha[steps // 2 :, 0] += math.pi
            alpha[steps // 2 :, 1] += math.pi
        # kind 5: uniform random
        out[e, :, :, 0] = rho
        out[e, :, :, 1] = alpha
    return out


def rule_scenario(termination: str) -> dict:
    """SCENARIO under a termination rule. Under "data" the targets hold 2.5 times more, so that the
    mix still has episodes that end done and episodes that run out of steps."""
    if termination == "arrival":
        return {**SCENARIO, "termination": "arrival"}
    more = [{**t, "data": 2.5 * t["data"]} for t in SCENARIO["targets"]]
    return {**SCENARIO, "targets": more, "termination": "data"}


@pytest.mark.parametrize("termination", ["data", "arrival"])
@pytest.mark.parametrize("seed", [0, 1])
def test_batched_env_matches_reference_episode_by_episode(seed: int, termination: str) -> None:
    scenario = parse_scenario(rule_scenario(termination))
    episodes, steps = 18, scenario.max_steps + 3  # a few actions past max_steps: ignored
    actions = action_sequences(np.random.default_rng(seed), episodes, steps, scenario.n_agents)

    env = BatchedEnv(scenario, episodes)
    state = env.initial_state()
    refs = [ReferenceEpisode(scenario) for _ in range(episodes)]
    for n in range(steps):
        act = torch.as_tensor(actions[:, n], dtype=torch.float64)
        state = env.step(state, act[..., 0], act[..., 1]).state
        for e, ref in enumerate(refs):
            ref.step([(float(a[0]), float(a[1])) for a in actions[e, n]])
            assert state.positions[e].flatten().tolist() == pytest.approx(
                [c for p in ref.positions for c in p], abs=TOL
            ), (e, n)
            assert state.collected[e].tolist() == pytest.approx(ref.collected, abs=TOL), (e, n)
            assert int(state.steps[e]) == ref.steps, (e, n)
            assert bool(state.done[e]) == ref.done, (e, n)

    outcome = env.outcome(state)
    for e, ref in enumerate(refs):
        want = ref.outcome()
        assert int(outcome.steps[e]) == want["steps"]
        assert bool(outcome.completed[e]) == want["completed"]
        assert float(outcome.ect[e]) == pytest.approx(want["ect"], rel=TOL, abs=TOL), e
        assert float(outcome.hover_time[e]) == pytest.approx(want["hover_time"], rel=TOL, abs=TOL)
        assert float(outcome.travel_time[e]) == pytest.approx(want["travel_time"], rel=TOL, abs=TOL)
        assert outcome.target_time[e].tolist() == pytest.approx(want["target_time"], rel=TOL, abs=TOL), e
        assert outcome.target_estimated[e].tolist() == want["target_estimated"]
        got_tau = state.completion_time[e].tolist()
        for i, tau in enumerate(ref.completion):
            if tau is None:
                assert math.isnan(got_tau[i])
            else:
                assert got_tau[i] == pytest.approx(tau, abs=TOL), (e, i)

    # The mix really exercised what it should: done, truncated, mid-step completions.
    done = outcome.completed
    assert bool(done.any()) and bool((~done).any())
    assert bool((outcome.steps == scenario.max_steps).any()) and bool((outcome.steps < scenario.max_steps).any())
    taus = state.completion_time[~torch.isnan(state.completion_time)]
    assert bool(((taus > 0) & (taus != taus.round())).any())


def test_frozen_episodes_do_not_move_or_harvest() -> None:
    scenario = parse_scenario({**SCENARIO, "max_steps": 2})
    env = BatchedEnv(scenario, 2)
    state = env.initial_state()
    go = torch.tensor([[0.5, 0.5], [0.5, 0.5]], dtype=torch.float64)
    for _ in range(2):
        state = env.step(state, go, torch.zeros_like(go)).state
    before = state
    after = env.step(state, go, torch.zeros_like(go))
    assert not bool(after.moved.any())
    for a, b in zip(after.state, before, strict=True):
        torch.testing.assert_close(a, b, equal_nan=True, rtol=0, atol=0)


def test_reset_where_restarts_only_the_masked_episodes() -> None:
    scenario = parse_scenario(SCENARIO)
    env = BatchedEnv(scenario, 3)
    state = env.initial_state()
    rho = torch.full((3, 2), 0.5, dtype=torch.float64)
    state = env.step(state, rho, torch.ones_like(rho)).state
    fresh = env.initial_state()
    reset = env.reset_where(state, torch.tensor([False, True, False]))
    assert reset.disruption is None  # an undisrupted batch stays so
    for field_reset, field_state, field_fresh in zip(reset[:-1], state[:-1], fresh[:-1], strict=True):
        torch.testing.assert_close(field_reset[[0, 2]], field_state[[0, 2]], equal_nan=True, rtol=0, atol=0)
        torch.testing.assert_close(field_reset[1], field_fresh[1], equal_nan=True, rtol=0, atol=0)


def test_observation_layout() -> None:
    scenario = parse_scenario(SCENARIO)
    env = BatchedEnv(scenario, 1)
    state = env.initial_state()
    rho = torch.tensor([[0.5, 0.25]], dtype=torch.float64)
    state = env.step(state, rho, torch.zeros_like(rho)).state
    obs = env.observe(state)
    assert obs.shape == (1, 2 * 2 + 4)
    p, d = state.positions[0], state.collected[0]
    assert obs[0].tolist() == [p[0, 0], p[0, 1], p[1, 0], p[1, 1], *d.tolist()]
