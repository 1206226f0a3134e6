"""The one closed-loop rollout that evaluation, attacks, training and `harvest simulate` share.

None of them steps the environment in a loop of its own, so none can disagree about when an
episode ends: every step is `BatchedEnv.step`, whose `terminated` applies the scenario's
`termination` rule (SPEC §4, `BatchedEnv.is_done`) and whose `truncated` marks max_steps.
What differs between the callers is only how they act on an observation (the mean action on
a perturbed observation, a sampled action, a recorded action) and what they keep of each
step; both are theirs, in the `act` function they pass and in the loop over the transitions.

Disrupted rows (SPEC §6b, `EnvState.disruption`) need nothing of the caller: the controller
is given what the row's delay and dropout leave it (`BatchedEnv.controller_view`), and the
row's action noise is drawn and added to its endpoints, from the `generator` passed here.
An act function may also return its own action noise (rho, alpha, eta): an adversary on the
actuators.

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
from harvest_core.sim.state import put_rows, select_rows

ActFn = Callable[[Tensor, Tensor, int], tuple[Tensor, ...]]
"""act(obs, episodes, n) -> (rho, alpha) or (rho, alpha, eta): obs (L, 2M + T) what the
controller of the L rows `episodes` (L,) int64 that step now receives (the true observations,
unless a disruption delays or drops them), n the 0-based index of the step in this rollout;
rho and alpha (L, M); eta (L, M, 2) action noise added to the endpoints (SPEC §6b)."""


class Transition(NamedTuple):
    """One step of a rollout, as its loop body sees it."""

    step: int  # 0-based index of the step in this rollout
    episodes: Tensor  # (L,) int64: the batch rows that stepped
    obs: Tensor  # (L, 2M + T): their true observations before the step (not what a delay showed)
    result: StepResult  # of those L rows; result.state is their state after it, before any reset
    state: EnvState  # the whole batch after the step (after the resets, in autoreset mode)


def _step(
    env: BatchedEnv, act: ActFn, state: EnvState, rows: Tensor, n: int, generator: torch.Generator | None
) -> tuple[Tensor, StepResult]:
    """One step of the rows `state` holds: the controller's view, its action, the action
    noise of disrupted rows, the env's step. -> (true observations, result)"""
    obs = env.observe(state)
    seen, state = env.controller_view(state, generator) if state.disruption is not None else (obs, state)
    rho, alpha, *given = act(seen, rows, n)
    eta = given[0] if given else env.action_noise(state, generator)
    return obs, env.step(state, rho, alpha, eta)


def run_episodes(
    env: BatchedEnv, act: ActFn, state: EnvState | None = None, generator: torch.Generator | None = None
) -> Iterator[Transition]:
    """Step every live episode of `state` (default: the initial state) until none is live.
    `generator` draws the disrupted rows' dropout and action noise (needed only for those)."""
    state = env.initial_state() if state is None else state
    batch = int(state.steps.shape[0])
    for n in range(env.max_steps):
        live = env.live(state).nonzero().squeeze(1)
        if live.numel() == 0:
            return
        everyone = live.numel() == batch
        current = state if everyone else select_rows(state, live)
        obs, result = _step(env, act, current, live, n, generator)
        state = result.state if everyone else put_rows(state, live, result.state)
        yield Transition(n, live, obs, result, state)


def run_autoreset(
    env: BatchedEnv,
    act: ActFn,
    state: EnvState,
    steps: int,
    generator: torch.Generator | None = None,
    on_reset: Callable[[EnvState, Tensor], EnvState] | None = None,
) -> Iterator[Transition]:
    """Step the whole batch `steps` times; an episode that ends starts again at once. A
    disrupted row keeps its disruption (`BatchedEnv.reset_where`) unless `on_reset(state,
    rows)` gives the restarted rows (L,) int64 new ones (e.g. `training.disruption_mixture.Mixture`)."""
    rows = torch.arange(int(state.steps.shape[0]))
    for n in range(steps):
        obs, result = _step(env, act, state, rows, n, generator)
        ended = result.terminated | result.truncated
        state = env.reset_where(result.state, ended)
        if on_reset is not None and bool(ended.any()):
            state = on_reset(state, ended.nonzero().squeeze(1))
        yield Transition(n, rows, obs, result, state)


def play(
    env: BatchedEnv, act: ActFn, state: EnvState | None = None, generator: torch.Generator | None = None
) -> EnvState:
    """`run_episodes` to the end; the final state of every episode."""
    final = env.initial_state() if state is None else state
    for transition in run_episodes(env, act, final, generator):
        final = transition.state
    return final
