"""Training rewards (SPEC §4, paper Sec. II-B): -1 per step, and at the end of an episode a
terminal penalty that encodes the constraints the episode failed to meet."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from harvest_core.accounting import remaining_data
from harvest_core.training import PENALTIES, PenaltyKind


@dataclass(frozen=True)
class PenaltyConfig:
    """Terminal penalty of an episode that ends (done, or out of training steps).

    lagrangian: lambda_travel * travel_time + lambda_data * ||D - d||_2 (SPEC §4). Under the
        default `termination: "data"` an episode that is done pays exactly its travel_time at
        lambda_travel = 1 (the default), so its return is -ECT: training optimises the number
        the evaluation reports. The authors use 20 (and 10 on the data left), which prices the
        flight home at 20x what ECT charges for it; under "data" that buys policies that fly
        home before they finish (16.00 against 14.04 on paper-4-targets at horizon 17,
        docs/results.md).
        Under "arrival" a large lambda_travel is what makes finishing beat failing (paper:
        "choosing the Lagrange multipliers sufficiently large"); pass 20 there.
    large: a constant `large_penalty` whenever the episode is not done (100 = the evaluation
        horizon, the paper's "large terminal penalty").
    none: no terminal term, only -1 per step.
    """

    kind: PenaltyKind = "lagrangian"
    lambda_travel: float = 1.0
    lambda_data: float = 10.0
    large_penalty: float = 100.0

    def __post_init__(self) -> None:
        if self.kind not in PENALTIES:
            raise ValueError(f"unknown penalty {self.kind!r}; known: {', '.join(PENALTIES)}")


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


def step_rewards(cfg: PenaltyConfig, moved: Tensor, ended: Tensor, done: Tensor, travel_time: Tensor, remaining_norm: Tensor) -> Tensor:
    """Reward of one batched step: -1 for every episode that moved, minus the terminal penalty
    where the episode ended at this step (`ended` = terminated | truncated).  All (E,) -> (E,)"""
    reward = -moved.to(travel_time.dtype)
    penalty = terminal_penalty(cfg, travel_time, remaining_norm, done)
    return reward - torch.where(ended, penalty, torch.zeros_like(penalty))
