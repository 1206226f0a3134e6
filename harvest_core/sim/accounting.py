"""Expected completion time and its parts (SPEC §4), as pure functions of an end state."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

COMPLETE_RTOL = 1e-9


def remaining_data(data: Tensor, collected: Tensor) -> Tensor:
    """D - d, never negative.  data (T,), collected (E, T) -> (E, T)"""
    return (data - collected).clamp_min(0.0)


def is_complete(data: Tensor, collected: Tensor) -> Tensor:
    """SPEC §3.5: D_i - d_i <= 1e-9 * max(1, D_i).  -> (E, T) bool"""
    return (data - collected) <= COMPLETE_RTOL * data.clamp_min(1.0)


def distance_to_final(positions: Tensor, finals: Tensor, running: Tensor | None = None) -> Tensor:
    """Largest distance of any agent to its destination; with `running` (E, M) bool, of the
    agents running only (a stopped one, SPEC §6b, is left out; none running: 0).
    positions (E, M, 2) -> (E,)"""
    gap = torch.linalg.vector_norm(positions - finals, dim=-1)
    if running is not None:
        gap = torch.where(running, gap, 0.0)
    return gap.amax(dim=-1)


def travel_time(positions: Tensor, finals: Tensor, rho_max: float, running: Tensor | None = None) -> Tensor:
    """Straight to the destination at full speed, the slowest (running) agent.  -> (E,)"""
    return distance_to_final(positions, finals, running) / rho_max


def hover_finish_times(remaining: Tensor, complete: Tensor, rates_now: Tensor) -> Tensor:
    """Time to finish each incomplete target by hovering where the agents are; 0 if complete.

    remaining, complete (E, T); rates_now (E, M, T) -> (E, T)
    """
    total_rate = rates_now.sum(dim=-2)
    return torch.where(complete, torch.zeros_like(remaining), remaining / total_rate)


class EpisodeOutcome(NamedTuple):
    """SPEC §4 accounting of E episodes, each a tensor with the episode as first dimension."""

    steps: Tensor  # (E,) int64, N
    completed: Tensor  # (E,) bool, done within max_steps
    ect: Tensor  # (E,) N + hover_time + travel_time
    hover_time: Tensor  # (E,)
    travel_time: Tensor  # (E,)
    target_time: Tensor  # (E, T) tau_i, or N + hover estimate when incomplete
    target_estimated: Tensor  # (E, T) bool


def episode_outcome(
    steps: Tensor,
    done: Tensor,
    positions: Tensor,
    finals: Tensor,
    rho_max: float,
    data: Tensor,
    collected: Tensor,
    completion_time: Tensor,
    rates_now: Tensor,
    running: Tensor | None = None,
) -> EpisodeOutcome:
    """Score episodes from their state after N steps (see SPEC §4 for every term). data (T,)
    or (E, T); `running` (E, M) bool, when agents may have stopped (SPEC §6b): rates_now must
    then be 0 for the stopped ones, and they are left out of travel_time."""
    complete = is_complete(data, collected)
    finish = hover_finish_times(remaining_data(data, collected), complete, rates_now)
    hover = finish.amax(dim=-1)
    travel = travel_time(positions, finals, rho_max, running)
    n = steps.to(positions.dtype)
    target_time = torch.where(complete, completion_time, n[:, None] + finish)
    return EpisodeOutcome(
        steps=steps,
        completed=done,
        ect=n + hover + travel,
        hover_time=hover,
        travel_time=travel,
        target_time=target_time,
        target_estimated=~complete,
    )
