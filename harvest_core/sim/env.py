"""Batched simulator (SPEC §3-4): E episodes of one scenario stepped at once, in float64.

The state is an immutable NamedTuple of tensors, so `step` is a pure function of (state,
action): easy to test against the one-episode reference (`reference.py`) and to reset
episode by episode during training. Episodes that are done or out of steps are frozen: they
neither move nor harvest, and their step count stops.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from harvest_core.sim.accounting import (
    EpisodeOutcome,
    distance_to_final,
    episode_outcome,
    is_complete,
    remaining_data,
)
from harvest_core.sim.channel import completion_instant, harvest_by_target, rate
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


class BatchedEnv:
    """E parallel episodes of one scenario. Shapes: M agents, T targets, obs dim 2M + T."""

    def __init__(
        self,
        scenario: Scenario,
        num_episodes: int,
        device: torch.device | str = "cpu",
        *,
        completion_times: bool = True,
    ):
        """completion_times=False records a target completed during step n at n instead of
        solving for tau_i inside the step: the trainer's choice, since rewards and ECT do not
        use tau_i and the solve costs more than the rest of a step at training batch sizes."""
        if num_episodes < 1:
            raise ValueError("num_episodes must be at least 1")
        self.completion_times = completion_times
        self.scenario = scenario
        self.num_episodes = num_episodes
        self.device = torch.device(device)
        self.tensors = scenario_tensors(scenario, self.device)
        self.height = float(scenario.height)
        self.rho_max = float(scenario.rho_max)
        self.max_steps = int(scenario.max_steps)
        self.arrive_tol = float(scenario.arrive_tol)
        self.termination = scenario.termination

    def initial_state(self) -> EnvState:
        """Every episode at the start: agents at `start`, nothing collected."""
        e, st = self.num_episodes, self.tensors
        collected = torch.zeros(e, st.data.shape[0], dtype=DTYPE, device=self.device)
        # Targets with no data are complete before the first step, at time 0.
        completion = torch.where(
            is_complete(st.data, collected), torch.zeros_like(collected), torch.full_like(collected, torch.nan)
        )
        return EnvState(
            positions=st.starts.expand(e, -1, -1).clone(),
            collected=collected,
            steps=torch.zeros(e, dtype=torch.int64, device=self.device),
            done=torch.zeros(e, dtype=torch.bool, device=self.device),
            completion_time=completion,
        )

    def reset_where(self, state: EnvState, mask: Tensor) -> EnvState:
        """Episodes where mask (E,) is set start again; the others are untouched."""
        fresh = self.initial_state()
        pick = [mask.view(-1, *([1] * (f.dim() - 1))) for f in fresh]
        return EnvState(*(torch.where(m, f, s) for m, f, s in zip(pick, fresh, state, strict=True)))

    def observe(self, state: EnvState) -> Tensor:
        """x = [p_1x, p_1y, ..., p_Mx, p_My, d_1, ..., d_T]  ->  (E, 2M + T)"""
        return torch.cat([state.positions.flatten(1), state.collected], dim=1)

    def live(self, state: EnvState) -> Tensor:
        """(E,) bool: neither done nor out of steps."""
        return ~state.done & (state.steps < self.max_steps)

    def endpoints(self, positions: Tensor, rho: Tensor, alpha: Tensor) -> Tensor:
        """SPEC §3.1-2: clip rho, move along alpha, clamp to bounds.  rho, alpha (E, M) -> (E, M, 2)"""
        rho = rho.to(DTYPE).clamp(0.0, self.rho_max)
        alpha = alpha.to(DTYPE)
        end = positions + rho[..., None] * torch.stack([torch.cos(alpha), torch.sin(alpha)], dim=-1)
        bounds = self.tensors.bounds
        if bounds is not None:
            end = torch.maximum(torch.minimum(end, bounds[:, 1]), bounds[:, 0])
        return end

    def step(self, state: EnvState, rho: Tensor, alpha: Tensor) -> StepResult:
        """Advance every live episode by one time unit (SPEC §3); finished episodes stay frozen.

        Args:
            state: the E episodes now (initial_state() at the start).
            rho: (E, M) step lengths, clipped to [0, rho_max].
            alpha: (E, M) headings in radians.

        Returns:
            StepResult: the new state, which episodes moved (were live), and which terminated
            (became done: every target complete, and for 'arrival' every agent home) or were
            truncated (reached max_steps without being done) at this step.

        Example:
            >>> import torch
            >>> from harvest_core.sim.env import BatchedEnv
            >>> from harvest_core.sim.scenario import load_scenario
            >>> env = BatchedEnv(load_scenario("preset:paper-4-targets"), num_episodes=2)
            >>> state = env.initial_state()
            >>> rho = torch.full((2, 3), 0.5, dtype=torch.float64)
            >>> result = env.step(state, rho, torch.zeros(2, 3, dtype=torch.float64))
            >>> result.state.positions[0, 0].tolist()  # agent 0 from (0, 1), half a unit east
            [0.5, 1.0]
            >>> result.moved.tolist(), result.terminated.tolist(), result.state.steps.tolist()
            ([True, True], [False, False], [1, 1])
        """
        st = self.tensors
        live = self.live(state)
        start = state.positions
        end = torch.where(live[:, None, None], self.endpoints(start, rho, alpha), start)

        remaining = remaining_data(st.data, state.collected)
        was_complete = is_complete(st.data, state.collected)
        takes = live[:, None] & ~was_complete
        # What a complete target or a frozen episode would harvest is dropped: not computed.
        harvest = harvest_by_target(start, end, st.target_xy, st.bandwidth, st.k, self.height, takes)
        # Snap to D exactly when the step harvests at least what was left.
        collected = torch.where(
            takes & (harvest >= remaining), st.data, state.collected + torch.where(takes, harvest, 0.0)
        )
        now_complete = is_complete(st.data, collected)
        newly = now_complete & ~was_complete

        completion = state.completion_time
        if bool(newly.any()):
            completion = self._record_completions(state, start, end, harvest, remaining, newly)

        steps = state.steps + live.to(torch.int64)
        terminated = live & self.is_done(end, now_complete)
        done = state.done | terminated
        truncated = live & ~terminated & (steps >= self.max_steps)
        new_state = EnvState(end, collected, steps, done, completion)
        return StepResult(new_state, live, terminated, truncated)

    def is_done(self, positions: Tensor, complete: Tensor) -> Tensor:
        """The scenario's termination rule (SPEC §4), the one place it is written: every target
        complete and, only for "arrival", every agent within arrive_tol of its destination.
        positions (E, M, 2), complete (E, T) -> (E,) bool"""
        done = complete.all(dim=1)
        if self.termination == "arrival":
            done = done & (distance_to_final(positions, self.tensors.finals) <= self.arrive_tol)
        return done

    def _record_completions(
        self, state: EnvState, start: Tensor, end: Tensor, harvest: Tensor, remaining: Tensor, newly: Tensor
    ) -> Tensor:
        """tau_i = (n - 1) + t* for each target completed during this step (SPEC §3.5)."""
        if not self.completion_times:
            step_end = state.steps[:, None].to(DTYPE) + 1.0
            return torch.where(newly, step_end, state.completion_time)
        st = self.tensors
        ep, tg = newly.nonzero(as_tuple=True)
        t_star = completion_instant(
            start[ep],
            end[ep],
            st.target_xy[tg],
            st.bandwidth[tg],
            st.k[tg],
            self.height,
            remaining[ep, tg],
            harvest[ep, tg],
        )
        # Completed within tolerance without the integral reaching what was left: the end of the step.
        t_star = torch.where(harvest[ep, tg] >= remaining[ep, tg], t_star, torch.ones_like(t_star))
        completion = state.completion_time.clone()
        completion[ep, tg] = state.steps[ep].to(DTYPE) + t_star
        return completion

    def outcome(self, state: EnvState) -> EpisodeOutcome:
        """SPEC §4 accounting of every episode from its current state."""
        st = self.tensors
        rates_now = rate(state.positions, st.target_xy, st.bandwidth, st.k, self.height)
        return episode_outcome(
            state.steps,
            state.done,
            state.positions,
            st.finals,
            self.rho_max,
            st.data,
            state.collected,
            state.completion_time,
            rates_now,
        )
