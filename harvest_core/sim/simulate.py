"""Replay a fixed list of polar actions through the simulator (`harvest simulate`, SPEC §8)."""

from __future__ import annotations

import math
from typing import Any

import torch

from harvest_core.errors import EvaluationError
from harvest_core.sim.env import DTYPE, BatchedEnv
from harvest_core.sim.rollout import run_episodes
from harvest_core.sim.scenario import Scenario


def parse_actions(raw: Any, n_agents: int) -> list[list[tuple[float, float]]]:
    """[[[rho, alpha], ...per agent], ...per step], every number finite."""
    if not isinstance(raw, list):
        raise EvaluationError("actions must be a JSON list of steps, each a list of [rho, alpha] per agent")
    steps = []
    for n, step in enumerate(raw):
        if not isinstance(step, list) or len(step) != n_agents:
            raise EvaluationError(f"actions[{n}] must list one [rho, alpha] for each of the {n_agents} agents")
        row = []
        for j, pair in enumerate(step):
            ok = (
                isinstance(pair, list)
                and len(pair) == 2
                and all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in pair)
            )
            if not ok:
                raise EvaluationError(f"actions[{n}][{j}] must be [rho, alpha], two finite numbers")
            row.append((float(pair[0]), float(pair[1])))
        steps.append(row)
    return steps


def simulate(scenario: Scenario, actions: list[list[tuple[float, float]]]) -> dict[str, Any]:
    """Run one episode; steps beyond the list hover (rho = 0); stops when done or at max_steps.
    `positions` and `collected` hold the state before the first step and after each step."""
    env = BatchedEnv(scenario, 1)
    state = env.initial_state()
    positions, collected = [state.positions[0].tolist()], [state.collected[0].tolist()]
    hover = [(0.0, 0.0)] * scenario.n_agents

    def act(obs: torch.Tensor, episodes: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        step = torch.tensor(actions[n] if n < len(actions) else hover, dtype=DTYPE)
        return step[None, :, 0], step[None, :, 1]

    for transition in run_episodes(env, act, state):
        state = transition.state
        positions.append(state.positions[0].tolist())
        collected.append(state.collected[0].tolist())
    outcome = env.outcome(state)
    if not bool(torch.isfinite(outcome.ect).all()):
        raise EvaluationError(
            "ECT is not finite: a target's rate underflows to 0 where the agents stopped (bandwidth or k too "
            "small, or targets too far)"
        )
    return {
        "steps": int(outcome.steps[0]),
        "completed": bool(outcome.completed[0]),
        "ect": float(outcome.ect[0]),
        "hover_time": float(outcome.hover_time[0]),
        "travel_time": float(outcome.travel_time[0]),
        "target_completion_times": outcome.target_time[0].tolist(),
        "target_estimated": outcome.target_estimated[0].tolist(),
        "collected": collected,
        "positions": positions,
    }
