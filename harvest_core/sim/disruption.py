"""Per-episode-row disruption state of the batched env (SPEC v3 §6b).

A disrupted row runs in a world of its own (its targets' k, bandwidth and data, its height),
may lose agents (an agent stops at the start of a given step), sees the state late or loses
observations, and has its executed endpoints pushed by action noise. All of it is one
NamedTuple of tensors with the episode as first dimension, carried in `EnvState.disruption`,
so the one rollout selects, steps and resets disrupted rows exactly as it does the others.
`EnvState.disruption` is None for an undisrupted batch: nothing here is computed then.

The env reads this state (`BatchedEnv.step`, `outcome`, `controller_view`); attacks and
training code write it with `BatchedEnv.disrupt`.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

# stop_step of an agent that never stops: past any max_steps (SPEC §1 bounds nothing, int64 does).
NEVER = 2**62

WORLD_PARAMETERS = ("k", "bandwidth", "data", "height")


class RowDisruption(NamedTuple):
    """What disrupts each of E episodes (M agents, T targets, observation dimension D)."""

    data: Tensor  # (E, T) float64: each target's D_i in this row's world
    bandwidth: Tensor  # (E, T) float64: B_i
    k: Tensor  # (E, T) float64: K_i
    height: Tensor  # (E,) float64: h
    stop_step: Tensor  # (E, M) int64: agent j executes step n (1-based) only while n < stop_step
    delay: Tensor  # (E,) int64: at step n the controller sees the state after step max(0, n - 1 - delay)
    dropout: Tensor  # (E,) float64: probability that the observation at a step n >= 2 is lost
    action_noise: Tensor  # (E,) float64: eta_j ~ U[-w, w]^2 per agent and step added to the endpoint
    history: Tensor  # (E, H, D): [:, j] the true observation after step N - 1 - j (H >= every delay)
    seen: Tensor  # (E, D): the observation the controller acted on at the previous step


def neutral(
    data: Tensor, bandwidth: Tensor, k: Tensor, height: float, agents: int, observation: Tensor
) -> RowDisruption:
    """E undisrupted rows: the scenario's world, no agent stops, no delay, no loss, no noise.
    data, bandwidth, k (T,); observation (E, D) the rows' current observations."""
    e, dtype, device = observation.shape[0], observation.dtype, observation.device

    def rows(values: Tensor) -> Tensor:
        return values.expand(e, -1).clone()

    return RowDisruption(
        data=rows(data),
        bandwidth=rows(bandwidth),
        k=rows(k),
        height=torch.full((e,), float(height), dtype=dtype, device=device),
        stop_step=torch.full((e, agents), NEVER, dtype=torch.int64, device=device),
        delay=torch.zeros(e, dtype=torch.int64, device=device),
        dropout=torch.zeros(e, dtype=dtype, device=device),
        action_noise=torch.zeros(e, dtype=dtype, device=device),
        history=observation[:, None, :].expand(-1, 0, -1).clone(),
        seen=observation.clone(),
    )


def with_history_depth(d: RowDisruption, depth: int) -> RowDisruption:
    """The history made at least `depth` deep, new slots copies of each row's oldest one (of
    `seen` when it had none): exact for rows still at their first step, as a row that has
    executed N steps keeps only its last N observations apart from the start."""
    have = d.history.shape[1]
    if depth <= have:
        return d
    oldest = d.history[:, -1:, :] if have else d.seen[:, None, :]
    return d._replace(history=torch.cat([d.history, oldest.expand(-1, depth - have, -1)], dim=1))


def agents_executing(d: RowDisruption, steps: Tensor) -> Tensor:
    """(E, M) bool: the agents that execute step steps + 1."""
    return (steps + 1)[:, None] < d.stop_step


def agents_running(d: RowDisruption, steps: Tensor) -> Tensor:
    """(E, M) bool: the agents that have not stopped after `steps` steps (SPEC §6b: a stopped
    agent harvests nothing and is left out of travel_time)."""
    return d.stop_step > steps[:, None]


def advanced_history(d: RowDisruption, observation_before: Tensor, moved: Tensor) -> Tensor:
    """The history after a step: the observation before it becomes the newest past one, on the
    rows that moved.  observation_before (E, D), moved (E,) bool -> (E, H, D)"""
    if d.history.shape[1] == 0:
        return d.history
    shifted = torch.cat([observation_before[:, None, :], d.history[:, :-1, :]], dim=1)
    return torch.where(moved[:, None, None], shifted, d.history)


def view(d: RowDisruption, observation: Tensor, steps: Tensor, lost: Tensor | None) -> Tensor:
    """What the controller receives at step steps + 1: the delayed observation, or, where
    `lost` (E,) bool and the step is not the first, the one it acted on at the previous step.
    observation (E, D) the true one now -> (E, D)"""
    seen = observation
    if d.history.shape[1] > 0 and bool((d.delay > 0).any()):
        late = d.history.gather(1, (d.delay - 1).clamp_min(0)[:, None, None].expand(-1, 1, d.history.shape[2]))
        seen = torch.where((d.delay > 0)[:, None], late[:, 0, :], observation)
    if lost is not None:
        seen = torch.where((lost & (steps >= 1))[:, None], d.seen, seen)
    return seen


def draw_lost(d: RowDisruption, generator: torch.Generator | None) -> Tensor | None:
    """(E,) bool: the rows whose observation is lost this step (None when no row drops any)."""
    if not bool((d.dropout > 0).any()):
        return None
    if generator is None:
        raise ValueError("rows with dropout need a generator (run_episodes(..., generator=...))")
    u = torch.rand(d.dropout.shape, generator=generator, dtype=d.dropout.dtype, device=d.dropout.device)
    return u < d.dropout


def draw_action_noise(d: RowDisruption, agents: int, generator: torch.Generator | None) -> Tensor | None:
    """eta (E, M, 2) ~ U[-w, w] per row's width w (None when no row has action noise)."""
    if not bool((d.action_noise > 0).any()):
        return None
    if generator is None:
        raise ValueError("rows with action noise need a generator (run_episodes(..., generator=...))")
    w = d.action_noise
    u = torch.rand((w.shape[0], agents, 2), generator=generator, dtype=w.dtype, device=w.device)
    return u.mul_(2.0).sub_(1.0).mul_(w[:, None, None])
