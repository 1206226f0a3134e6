"""Generalised advantage estimation with separate termination and truncation.

Rollouts are stored time-major, shape (S, E): S steps of E parallel episodes. Because the
batched env is reset right after an episode ends, the value of the state an episode ended in is
passed explicitly (`next_values[t]` = V(s_{t+1}) of the *real* successor, before any reset), so a
truncated episode can still be bootstrapped while a terminated one is not.
"""

from __future__ import annotations

from torch import Tensor


def gae(
    rewards: Tensor,
    values: Tensor,
    next_values: Tensor,
    terminated: Tensor,
    ended: Tensor,
    gamma: float,
    lam: float,
) -> tuple[Tensor, Tensor]:
    """Advantages and returns (both (S, E)).

    rewards, values, next_values: (S, E) floats; V(s_t), V(s_{t+1}).
    terminated: (S, E) bool, the MDP ended at s_{t+1}: no bootstrap (value of a terminal state is 0).
    ended: (S, E) bool, the episode ended at step t for any reason (terminated or truncated): the
        advantage recursion stops there, since step t+1 of that env belongs to a new episode.
    delta_t = r_t + gamma * (1 - terminated_t) * V(s_{t+1}) - V(s_t)
    A_t = delta_t + gamma * lam * (1 - ended_t) * A_{t+1},  A_S = 0.
    """
    if not (rewards.shape == values.shape == next_values.shape == terminated.shape == ended.shape):
        raise ValueError("gae: every input must have the same (steps, envs) shape")
    # A terminated step has ended its episode too; enforce it so a caller's slip cannot leak
    # advantages across episodes.
    ended = ended | terminated
    not_term = (~terminated).to(values.dtype)
    not_ended = (~ended).to(values.dtype)
    deltas = rewards + gamma * not_term * next_values - values
    advantages = deltas.clone()
    running = deltas.new_zeros(deltas.shape[1:])
    for t in range(rewards.shape[0] - 1, -1, -1):
        running = deltas[t] + gamma * lam * not_ended[t] * running
        advantages[t] = running
    return advantages, advantages + values
