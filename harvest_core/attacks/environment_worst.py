"""`environment-worst` (SPEC §6b): the worst world in the box. The factors of the chosen
parameters range over [1 - r, 1 + r]; the condition is the deterministic policy's episode in
the world, among the box's vertices, that maximises its ECT.

Search. Every vertex is one row of one batched rollout (each row its own world, `BatchedEnv.
disrupt`). With at most `max_vertices` vertices (2^12 for paper-4-targets' k, bandwidth and
data), all of them are flown and the worst is exact over the vertices. Beyond that, a local
search over vertices: `restarts` random vertices, then, from each, rounds in which all its
single-coordinate flips are flown at once (one batched rollout for all restarts) and it
moves to the most damaging neighbour, until no flip increases the ECT or `max_rounds` is
reached (first-improvement ties keep the earlier vertex, so the search is deterministic for a
seed). benchmarks/disruption_speed.py compares it with as many random vertices.

The report's `worst_case.factors`, applied to the scenario (`apply_factors`) and evaluated
nominally, give the condition's ECT: both fly one row with the same products value * factor."""

from __future__ import annotations

from typing import Any

import torch
from pydantic import Field
from torch import Tensor

from harvest_core.attacks.base import Attack, AttackContext, Disruption, policy_act, relative_half_width
from harvest_core.attacks.environment_uniform import (
    EnvironmentSettings,
    Factors,
    factors_disrupt,
    factors_json,
)
from harvest_core.sim.accounting import EpisodeOutcome
from harvest_core.sim.env import BatchedEnv, EnvState
from harvest_core.sim.rollout import play


class WorstEnvironmentSettings(EnvironmentSettings):
    """Settings of `environment-worst`."""

    max_vertices: int = Field(
        4096, ge=1, le=65_536, description="enumerate every vertex when there are at most this many"
    )
    restarts: int = Field(16, ge=1, le=1024, description="local search (more vertices): random starting vertices")
    max_rounds: int = Field(30, ge=1, le=1000, description="local search: rounds of single-coordinate flips")


def coordinates(parameters: list[str], targets: int) -> list[tuple[str, int]]:
    """The box's dimensions, in order: (parameter, target) per target parameter, (height, 0)."""
    return [
        (name, 0) if name == "height" else (name, i)
        for name in parameters
        for i in range(1 if name == "height" else targets)
    ]


def vertex_factors(
    signs: Tensor, dims: list[tuple[str, int]], parameters: list[str], targets: int, r: float
) -> Factors:
    """signs (V, dims) of +-1 -> each vertex's factors 1 + sign * r."""
    out: Factors = {}
    for name in parameters:
        cols = [c for c, (n, _) in enumerate(dims) if n == name]
        f = 1.0 + signs[:, cols].to(torch.float64) * r
        out[name] = f[:, 0] if name == "height" else f
    return out


def all_vertices(count: int) -> Tensor:
    """(2^count, count) of +-1: every vertex, vertex v's bit c its coordinate c."""
    bits = (torch.arange(2**count)[:, None] >> torch.arange(count)) & 1
    return (2 * bits - 1).to(torch.int8)


class WorldSearch:
    """Flies batches of vertices: the ECT of the deterministic policy in each one's world."""

    def __init__(self, context: AttackContext, parameters: list[str]):
        self.context, self.parameters = context, parameters
        self.targets = context.env.tensors.data.shape[0]
        self.dims = coordinates(parameters, self.targets)
        self.flown = 0

    def ect(self, signs: Tensor) -> Tensor:
        """signs (V, dims) -> ECT (V,)"""
        env = BatchedEnv(
            self.context.env.scenario, signs.shape[0], device=self.context.env.device, completion_times=False
        )
        factors = vertex_factors(signs, self.dims, self.parameters, self.targets, self.context.epsilon)
        state = factors_disrupt(env, env.initial_state(), factors)
        self.flown += signs.shape[0]
        return env.outcome(play(env, policy_act(self.context.network, env.rho_max), state)).ect

    def local(self, settings: WorstEnvironmentSettings) -> tuple[Tensor, float]:
        """Steepest-ascent flips from random vertices. -> the best vertex (dims,), its ECT"""
        g, n = self.context.generator, len(self.dims)
        current = (2 * torch.randint(0, 2, (settings.restarts, n), generator=g) - 1).to(torch.int8)
        value = self.ect(current)
        for round_index in range(settings.max_rounds):
            flips = current[:, None, :].repeat(1, n, 1)
            flips[:, torch.arange(n), torch.arange(n)] *= -1
            values = self.ect(flips.view(-1, n)).view(settings.restarts, n)
            best, where = values.max(dim=1)
            better = best > value
            if not bool(better.any()):
                break
            current = torch.where(better[:, None], flips[torch.arange(settings.restarts), where], current)
            value = torch.where(better, best, value)
            self.context.progress((round_index + 1) / settings.max_rounds)
        top = int(value.argmax())
        return current[top], float(value[top])


class WorstEnvironment(Disruption):
    def __init__(self, factors: Factors, flown: int, exhaustive: bool, search_ect: float):
        self.factors, self.flown, self.exhaustive, self.search_ect = factors, flown, exhaustive, search_ect

    def disrupt(self, env: BatchedEnv, state: EnvState, generator: torch.Generator) -> EnvState:
        rows = int(state.steps.shape[0])
        return factors_disrupt(env, state, {n: f.expand(rows, *f.shape[1:]) for n, f in self.factors.items()})

    def worst_case(self, outcome: EpisodeOutcome) -> dict[str, Any]:
        return {"ect": float(outcome.ect[0]), "factors": factors_json(self.factors, 0)}

    def diagnostics(self) -> dict[str, float]:
        return {
            "vertices_flown": float(self.flown),
            "exhaustive": float(self.exhaustive),
            "search_ect": self.search_ect,
        }


def build(context: AttackContext, settings: Any) -> WorstEnvironment:
    assert isinstance(settings, WorstEnvironmentSettings)
    parameters = list(settings.parameters)
    search = WorldSearch(context, parameters)
    n = len(search.dims)
    if context.epsilon == 0.0:
        signs = torch.ones(n, dtype=torch.int8)
        best = float(search.ect(signs[None])[0])
    elif 2**n <= settings.max_vertices:
        vertices = all_vertices(n)
        ects = search.ect(vertices)
        top = int(ects.argmax())  # the first of equal ones
        signs, best = vertices[top], float(ects[top])
    else:
        signs, best = search.local(settings)
    context.progress(1.0)
    factors = vertex_factors(signs[None], search.dims, parameters, search.targets, context.epsilon)
    return WorstEnvironment(factors, search.flown, 2**n <= settings.max_vertices, best)


ATTACK = Attack(
    "environment-worst",
    WorstEnvironmentSettings,
    build,
    prepares=True,
    stochastic=False,
    description="the worst world in the box [1 - r, 1 + r] of the targets' k, bandwidth, data (and height): every "
    "vertex flown when there are at most max_vertices, else a local search of single flips",
    target="environment",
    epsilon_means="relative half-width r in [0, 1) of the box of each parameter's factor",
    check_epsilon=relative_half_width,
    field_words="the worst radio channel and data volumes within ±{pct} of the model: antenna gain, bandwidth, data "
    "estimate",
)
