"""Training rewards (SPEC §4, paper Sec. II-B): -1 per step, and at the end of an episode a
terminal penalty that encodes the constraints the episode failed to meet."""

from __future__ import annotations

import torch
from torch import Tensor

from harvest_core.sim.accounting import remaining_data
from harvest_core.training import PENALTIES, PenaltyKind
from harvest_core.training.config import PenaltyConfig

__all__ = ["PENALTIES", "PenaltyConfig", "PenaltyKind", "data_left_norm", "step_rewards", "terminal_penalty"]


def data_left_norm(data: Tensor, collected: Tensor) -> Tensor:
    """||D - d||_2, the Lagrangian's measure of the data left (SPEC §4).  (T,), (E, T) -> (E,)"""
    return torch.linalg.vector_norm(remaining_data(data, collected), dim=-1)


def terminal_penalty(cfg: PenaltyConfig, travel_time: Tensor, remaining_norm: Tensor, done: Tensor) -> Tensor:
    """Penalty (>= 0, subtracted from the reward) at the end of each episode.  All (E,) -> (E,)"""
    if cfg.kind == "lagrangian":
        return cfg.lambda_travel * travel_time + cfg.lambda_data * remaining_norm
    if cfg.kind == "large":
        return torch.where(done, torch.zeros_like(travel_time), torch.full_like(travel_time, cfg.large_penalty))
    return torch.zeros_like(travel_time)


def step_rewards(
    cfg: PenaltyConfig, moved: Tensor, ended: Tensor, done: Tensor, travel_time: Tensor, remaining_norm: Tensor
) -> Tensor:
    """Reward of one batched step: -1 for every episode that moved, minus the terminal penalty
    where the episode ended at this step (`ended` = terminated | truncated).  All (E,) -> (E,)"""
    reward = -moved.to(travel_time.dtype)
    penalty = terminal_penalty(cfg, travel_time, remaining_norm, done)
    return reward - torch.where(ended, penalty, torch.zeros_like(penalty))
