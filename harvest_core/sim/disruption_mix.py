"""A mixture of SPEC §6b disruptions drawn per episode row, for training against them: each
row gets one kind (or none) with the mixture's weights, at a strength drawn in its range.
Everything is drawn from the caller's generator, so the same seed gives the same rows."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from harvest_core.sim.disruption import NEVER
from harvest_core.sim.env import BatchedEnv, EnvState

KINDS = ("none", "action-uniform", "delay", "dropout", "environment-uniform", "failure")


@dataclass(frozen=True)
class DisruptionMix:
    """Weights of each kind (normalised; missing kinds 0) and the range of each strength.

    action_noise: half-width of eta, U[lo, hi]; delay: whole steps, uniform in [lo, hi];
    dropout: probability, U[lo, hi]; environment: relative half-width r, U[lo, hi], then the
    factors U[1 - r, 1 + r] per target of k, bandwidth and data; failure: the step at whose
    start one random agent stops, uniform in [lo, hi]."""

    weights: dict[str, float] = field(default_factory=lambda: {"none": 1.0})
    action_noise: tuple[float, float] = (0.0, 0.1)
    delay: tuple[int, int] = (1, 2)
    dropout: tuple[float, float] = (0.0, 0.5)
    environment: tuple[float, float] = (0.0, 0.2)
    failure: tuple[int, int] = (1, 20)

    def __post_init__(self) -> None:
        unknown = set(self.weights) - set(KINDS)
        if unknown:
            raise ValueError(f"unknown disruption kinds {sorted(unknown)}; known: {', '.join(KINDS)}")
        if sum(self.weights.values()) <= 0 or min(self.weights.values()) < 0:
            raise ValueError("weights must be >= 0 and not all 0")


def _uniform(lo: float, hi: float, n: int, g: torch.Generator) -> Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)


def _integers(lo: int, hi: int, n: int, g: torch.Generator) -> Tensor:
    return torch.randint(lo, hi + 1, (n,), generator=g)


def draw_mixture(
    env: BatchedEnv, state: EnvState, rows: Tensor, mix: DisruptionMix, generator: torch.Generator
) -> tuple[EnvState, Tensor]:
    """`state` with a fresh disruption drawn for each of `rows` (L,) int64 (call it at their
    episodes' start: after `initial_state`, or on the rows `reset_where` restarted); every
    other field of those rows back to undisrupted. -> (state, kind index (L,) into KINDS)"""
    n, m, t = rows.numel(), env.tensors.starts.shape[0], env.tensors.data.shape[0]
    weights = torch.tensor([mix.weights.get(k, 0.0) for k in KINDS], dtype=torch.float64)
    kind = torch.multinomial(weights, n, replacement=True, generator=generator) if n else rows.new_zeros(0)

    def where(name: str) -> Tensor:
        return kind == KINDS.index(name)

    factors = torch.ones(3, n, t, dtype=torch.float64)
    r = torch.where(where("environment-uniform"), _uniform(*mix.environment, n, generator), 0.0)
    factors += r[None, :, None] * (2.0 * torch.rand(3, n, t, generator=generator, dtype=torch.float64) - 1.0)
    stops = torch.full((n, m), NEVER, dtype=torch.int64)
    agent = torch.randint(0, m, (n,), generator=generator)
    step = _integers(*mix.failure, n, generator)
    fails = where("failure")
    stops[fails.nonzero().squeeze(1), agent[fails]] = step[fails]
    state = env.disrupt(
        state,
        rows,
        k_factor=factors[0],
        bandwidth_factor=factors[1],
        data_factor=factors[2],
        height_factor=torch.ones(n, dtype=torch.float64),
        stop_step=stops,
        delay=torch.where(where("delay"), _integers(*mix.delay, n, generator), 0),
        dropout=torch.where(where("dropout"), _uniform(*mix.dropout, n, generator), 0.0),
        action_noise=torch.where(where("action-uniform"), _uniform(*mix.action_noise, n, generator), 0.0),
    )
    return state, kind
