"""The batched simulator's data (SPEC §3-4): a scenario's numbers as tensors, the state of E
episodes, a step's result, and the row operations on a state (select some episodes, write them
back, map a function over every field). `BatchedEnv` (env.py) steps these states.

The state is an immutable NamedTuple of tensors, so a step is a pure function of (state, action)
and a subset of rows is a state like any other.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor

from harvest_core.sim.disruption import RowDisruption
from harvest_core.sim.scenario import Scenario

DTYPE = torch.float64


class ScenarioTensors(NamedTuple):
    """A scenario's numbers as float64 tensors on one device."""

    target_xy: Tensor  # (T, 2)
    data: Tensor  # (T,)
    bandwidth: Tensor  # (T,)
    k: Tensor  # (T,)
    starts: Tensor  # (M, 2)
    finals: Tensor  # (M, 2)
    bounds: Tensor | None  # (2, 2): [[xmin, xmax], [ymin, ymax]]


class EnvState(NamedTuple):
    """E episodes after some steps."""

    positions: Tensor  # (E, M, 2)
    collected: Tensor  # (E, T)
    steps: Tensor  # (E,) int64: steps executed, N
    done: Tensor  # (E,) bool: every target complete (and, for 'arrival', every agent home)
    completion_time: Tensor  # (E, T): tau_i for complete targets, NaN otherwise
    # SPEC §6b: each row's world, stopped agents, observation history and action noise; None
    # for an undisrupted batch (see harvest_core.sim.disruption and BatchedEnv.disrupt).
    disruption: RowDisruption | None = None


PLAIN_FIELDS = len(EnvState._fields) - 1  # the fields before `disruption`


def map_state(fn: Callable[..., Tensor], *states: EnvState) -> EnvState:
    """fn applied field by field (the disruption's fields too) across states of one layout."""
    first = states[0]
    plain = [fn(*fields) for fields in zip(*(s[:PLAIN_FIELDS] for s in states), strict=True)]
    if first.disruption is None:
        return EnvState(*plain)
    parts = [s.disruption for s in states]
    assert all(p is not None for p in parts), "states of one batch are all disrupted or none is"
    return EnvState(*plain, RowDisruption(*(fn(*fields) for fields in zip(*parts, strict=True))))


def select_rows(state: EnvState, rows: Tensor) -> EnvState:
    """The rows (L,) int64 of a state, as a state of L episodes."""
    return map_state(lambda t: t[rows], state)


def put_rows(state: EnvState, rows: Tensor, part: EnvState) -> EnvState:
    """`state` with its rows (L,) replaced by the L episodes of `part`, a step of those rows:
    of a disruption only what a step changes (the history, the observation acted on) is
    written back, as `BatchedEnv.step` never changes a row's parameters."""
    plain = [
        whole.index_copy(0, rows, some) for whole, some in zip(state[:PLAIN_FIELDS], part[:PLAIN_FIELDS], strict=True)
    ]
    d, stepped = state.disruption, part.disruption
    if d is None or stepped is None:
        return EnvState(*plain)
    return EnvState(
        *plain,
        d._replace(
            history=d.history.index_copy(0, rows, stepped.history), seen=d.seen.index_copy(0, rows, stepped.seen)
        ),
    )


class StepResult(NamedTuple):
    state: EnvState
    moved: Tensor  # (E,) bool: the episode was live and executed this step
    terminated: Tensor  # (E,) bool: became done at this step
    truncated: Tensor  # (E,) bool: reached max_steps at this step without being done


def scenario_tensors(scenario: Scenario, device: torch.device | str = "cpu") -> ScenarioTensors:
    def as_tensor(values: object) -> Tensor:
        return torch.tensor(values, dtype=DTYPE, device=device)

    targets, agents = scenario.targets, scenario.agents
    return ScenarioTensors(
        target_xy=as_tensor([t.position for t in targets]),
        data=as_tensor([t.data for t in targets]),
        bandwidth=as_tensor([t.bandwidth for t in targets]),
        k=as_tensor([t.k for t in targets]),
        starts=as_tensor([a.start for a in agents]),
        finals=as_tensor([a.final for a in agents]),
        bounds=None if scenario.bounds is None else as_tensor(scenario.bounds),
    )
