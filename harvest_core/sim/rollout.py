"""The one closed-loop rollout that evaluation, attacks, training and `harvest simulate` share.

None of them steps the environment in a loop of its own, so none can disagree about when an
episode ends: every step is `BatchedEnv.step`, whose `terminated` applies the scenario's
`termination` rule (SPEC §4, `BatchedEnv.is_done`) and whose `truncated` marks max_steps.
What differs between the callers is only how they act on an observation (the mean action on
a perturbed observation, a sampled action, a recorded action) and what they keep of each
step; both are theirs, in the `act` function they pass and in the loop over the transitions.

Two ways to run:
- `run_episodes`: every episode from its current state until none is live (evaluation,
  attacks, simulate). Only the live rows are simulated: finished ones would only be carried
  along frozen, and most episodes of a condition end within a few steps of each other.
- `run_autoreset`: the whole batch for a fixed number of steps, each episode starting again
  as soon as it ends (training; Gymnasium's vector-env convention).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import NamedTuple

import torch
from torch import Tensor

from harvest_core.sim.env import BatchedEnv, EnvState, StepResult

ActFn = Callable[[Tensor, Tensor, int], tuple[Tensor, Tensor]]
"""act(obs, episodes, n) -> (rho, alpha): obs (L, 2M + T) the true observations of the L rows
`episodes` (L,) int64 that step now, n the 0-based index of the step in this rollout;
rho and alpha (L, M)."""


class Transition(NamedTuple):
    """One step of a rollout, as its loop body sees it."""

    step: int  # 0-based index of the step in this rollout
    episodes: Tensor  # (L,) int64: the batch rows that stepped
    obs: Tensor  # (L, 2M + T): their true observations before the step
    result: StepResult  # of those L rows; result.state is their state after it, before any reset
    state: EnvState  # the whole batch after the step (after the resets, in autoreset mode)


def run_episodes(env: BatchedEnv, act: ActFn, state: EnvState | None = None) -> Iterator[Transition]:
    """Step every live episode of `state` (default: the initial state) until none is live."""
    state = env.initial_state() if state is None else state
    batch = int(state.steps.shape[0])
    for n in range(env.max_steps):
        live = env.live(state).nonzero().squeeze(1)
        if live.numel() == 0:
            return
        everyone = live.numel() == batch
        current = state if everyone else EnvState(*(t[live] for t in state))
        obs = env.observe(current)
        rho, alpha = act(obs, live, n)
        result = env.step(current, rho, alpha)
        if everyone:
            state = result.state
        else:
            state = EnvState(*(t.index_copy(0, live, m) for t, m in zip(state, result.state, strict=True)))
        yield Transition(n, live, obs, result, state)


def run_autoreset(env: BatchedEnv, act: ActFn, state: EnvState, steps: int) -> Iterator[Transition]:
    """Step the whole batch `steps` times; an episode that ends starts again at once."""
    rows = torch.arange(int(state.steps.shape[0]))
    for n in range(steps):
        obs = env.observe(state)
        rho, alpha = act(obs, rows, n)
        result = env.step(state, rho, alpha)
        state = env.reset_where(result.state, result.terminated | result.truncated)
        yield Transition(n, rows, obs, result, state)


def play(env: BatchedEnv, act: ActFn, state: EnvState | None = None) -> EnvState:
    """`run_episodes` to the end; the final state of every episode."""
    final = env.initial_state() if state is None else state
    for transition in run_episodes(env, act, final):
        final = transition.state
    return final
