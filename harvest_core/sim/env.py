"""Batched simulator (SPEC §3-4): E episodes of one scenario stepped at once, in float64.

The state (`harvest_core.sim.state`) is an immutable NamedTuple of tensors, so `step` is a pure
function of (state, action): easy to test against the one-episode reference (`reference.py`)
and to reset episode by episode during training. Episodes that are done or out of steps are frozen: they
neither move nor harvest, and their step count stops.
"""

from __future__ import annotations

import torch
from torch import Tensor

from harvest_core.sim import disruption as disrupted
from harvest_core.sim.accounting import (
    EpisodeOutcome,
    distance_to_final,
    episode_outcome,
    is_complete,
    remaining_data,
)
from harvest_core.sim.channel import completion_instant, harvest_by_target, rate
from harvest_core.sim.disruption import RowDisruption
from harvest_core.sim.scenario import Scenario
from harvest_core.sim.state import DTYPE, PLAIN_FIELDS, EnvState, StepResult, scenario_tensors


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
        """Episodes where mask (E,) is set start again; the others are untouched. A disrupted
        row keeps its disruption (its world, stop steps, delay, dropout, noise: draw new ones
        with `disrupt` on those rows) and starts with a fresh observation history."""
        fresh = self.initial_state()
        pick = [mask.view(-1, *([1] * (f.dim() - 1))) for f in fresh[:PLAIN_FIELDS]]
        plain = [torch.where(m, f, s) for m, f, s in zip(pick, fresh[:PLAIN_FIELDS], state[:PLAIN_FIELDS], strict=True)]
        d = state.disruption
        if d is not None:
            start = self.observe(fresh)
            d = d._replace(
                history=torch.where(mask[:, None, None], start[:, None, :], d.history),
                seen=torch.where(mask[:, None], start, d.seen),
            )
        return EnvState(*plain, d)

    def disrupt(
        self,
        state: EnvState,
        rows: Tensor | None = None,
        *,
        k_factor: Tensor | float | None = None,
        bandwidth_factor: Tensor | float | None = None,
        data_factor: Tensor | float | None = None,
        height_factor: Tensor | float | None = None,
        stop_step: Tensor | int | None = None,
        delay: Tensor | int | None = None,
        dropout: Tensor | float | None = None,
        action_noise: Tensor | float | None = None,
    ) -> EnvState:
        """`state` with the given disruptions set on `rows` (L,) int64 (default: every row);
        what is not given stays as it was (undisrupted for a row never disrupted). SPEC §6b.

        Factors multiply the scenario's own values (not the row's current ones): k, bandwidth,
        data (L, T) or broadcastable, height (L,). stop_step (L, M) int64: agent j stops at the
        start of that step (1-based; disruption.NEVER: never). delay (L,) whole steps >= 0;
        dropout (L,) probability in [0, 1); action_noise (L,) half-width of eta >= 0. Set them at
        an episode's start (after `initial_state` or `reset_where`): a delay raised mid-episode
        sees the start state for the steps the history did not keep."""
        st = self.tensors
        d = state.disruption
        if d is None:
            d = disrupted.neutral(st.data, st.bandwidth, st.k, self.height, st.starts.shape[0], self.observe(state))
        e = d.delay.shape[0]
        at = torch.arange(e, device=self.device) if rows is None else rows.to(self.device)
        fields = d._asdict()

        def put(name: str, value: Tensor | float | int, dtype: torch.dtype) -> None:
            whole = fields[name]
            given = torch.as_tensor(value, dtype=dtype, device=self.device)
            fields[name] = whole.index_copy(0, at, given.expand_as(whole[at]).contiguous())

        for name, factor, base in (
            ("k", k_factor, st.k),
            ("bandwidth", bandwidth_factor, st.bandwidth),
            ("data", data_factor, st.data),
        ):
            if factor is not None:
                put(name, base * torch.as_tensor(factor, dtype=DTYPE, device=self.device), DTYPE)
        if height_factor is not None:
            put("height", self.height * torch.as_tensor(height_factor, dtype=DTYPE, device=self.device), DTYPE)
        for name, value, dtype in (
            ("stop_step", stop_step, torch.int64),
            ("delay", delay, torch.int64),
            ("dropout", dropout, DTYPE),
            ("action_noise", action_noise, DTYPE),
        ):
            if value is not None:
                put(name, value, dtype)
        out = RowDisruption(**fields)
        out = disrupted.with_history_depth(out, int(out.delay.max()) if e else 0)
        return state._replace(disruption=out)

    def controller_view(self, state: EnvState, generator: torch.Generator | None = None) -> tuple[Tensor, EnvState]:
        """What the controller receives before the next step (SPEC §6b delay and dropout) and
        the state that remembers it (the observation acted on, for a later loss).
        -> obs (E, 2M + T), state. Undisrupted: the true observation and the same state."""
        obs = self.observe(state)
        d = state.disruption
        if d is None:
            return obs, state
        seen = disrupted.view(d, obs, state.steps, disrupted.draw_lost(d, generator))
        return seen, state._replace(disruption=d._replace(seen=seen))

    def action_noise(self, state: EnvState, generator: torch.Generator | None = None) -> Tensor | None:
        """eta (E, M, 2) drawn for each row's action-noise width, or None where no row has any."""
        d = state.disruption
        return None if d is None else disrupted.draw_action_noise(d, state.positions.shape[1], generator)

    def world(self, state: EnvState) -> tuple[Tensor, Tensor, Tensor, float | Tensor]:
        """data, bandwidth, k ((T,) shared or (E, T) per row) and height (a number or (E,))."""
        d = state.disruption
        if d is None:
            st = self.tensors
            return st.data, st.bandwidth, st.k, self.height
        return d.data, d.bandwidth, d.k, d.height

    def observe(self, state: EnvState) -> Tensor:
        """x = [p_1x, p_1y, ..., p_Mx, p_My, d_1, ..., d_T]  ->  (E, 2M + T)"""
        return torch.cat([state.positions.flatten(1), state.collected], dim=1)

    def live(self, state: EnvState) -> Tensor:
        """(E,) bool: neither done nor out of steps."""
        return ~state.done & (state.steps < self.max_steps)

    def endpoints(self, positions: Tensor, rho: Tensor, alpha: Tensor, eta: Tensor | None = None) -> Tensor:
        """SPEC §3.1-2: clip rho, move along alpha, add the action noise eta (E, M, 2) when
        given (SPEC §6b), clamp to bounds.  rho, alpha (E, M) -> (E, M, 2)"""
        rho = rho.to(DTYPE).clamp(0.0, self.rho_max)
        alpha = alpha.to(DTYPE)
        end = positions + rho[..., None] * torch.stack([torch.cos(alpha), torch.sin(alpha)], dim=-1)
        if eta is not None:
            end = end + eta.to(DTYPE)
        bounds = self.tensors.bounds
        if bounds is not None:
            end = torch.maximum(torch.minimum(end, bounds[:, 1]), bounds[:, 0])
        return end

    def step(self, state: EnvState, rho: Tensor, alpha: Tensor, eta: Tensor | None = None) -> StepResult:
        """Advance every live episode by one time unit (SPEC §3); finished episodes stay frozen.
        A disrupted row steps in its own world, and its stopped agents neither move nor harvest.

        Args:
            state: the E episodes now (initial_state() at the start).
            rho: (E, M) step lengths, clipped to [0, rho_max].
            alpha: (E, M) headings in radians.
            eta: (E, M, 2) action noise added to the endpoints (SPEC §6b), or None.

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
        st, d = self.tensors, state.disruption
        live = self.live(state)
        start = state.positions
        active = None if d is None else disrupted.agents_executing(d, state.steps)
        moving = live[:, None] if active is None else live[:, None] & active
        end = torch.where(moving[..., None], self.endpoints(start, rho, alpha, eta), start)

        data, bandwidth, k, height = self.world(state)
        remaining = remaining_data(data, state.collected)
        was_complete = is_complete(data, state.collected)
        takes = live[:, None] & ~was_complete
        # What a complete target or a frozen episode would harvest is dropped: not computed.
        harvest = harvest_by_target(start, end, st.target_xy, bandwidth, k, height, takes, active)
        # Snap to D exactly when the step harvests at least what was left.
        collected = torch.where(
            takes & (harvest >= remaining), data, state.collected + torch.where(takes, harvest, 0.0)
        )
        now_complete = is_complete(data, collected)
        newly = now_complete & ~was_complete

        completion = state.completion_time
        if bool(newly.any()):
            completion = self._record_completions(state, start, end, harvest, remaining, newly, active)

        steps = state.steps + live.to(torch.int64)
        running = None if d is None else disrupted.agents_running(d, steps)
        terminated = live & self.is_done(end, now_complete, running)
        done = state.done | terminated
        truncated = live & ~terminated & (steps >= self.max_steps)
        if d is not None:
            d = d._replace(history=disrupted.advanced_history(d, self.observe(state), live))
        new_state = EnvState(end, collected, steps, done, completion, d)
        return StepResult(new_state, live, terminated, truncated)

    def is_done(self, positions: Tensor, complete: Tensor, running: Tensor | None = None) -> Tensor:
        """The scenario's termination rule (SPEC §4), the one place it is written: every target
        complete and, only for "arrival", every agent within arrive_tol of its destination
        (every agent still running, with `running` (E, M) bool: a stopped one never arrives).
        positions (E, M, 2), complete (E, T) -> (E,) bool"""
        done = complete.all(dim=1)
        if self.termination == "arrival":
            done = done & (distance_to_final(positions, self.tensors.finals, running) <= self.arrive_tol)
        return done

    def _record_completions(
        self,
        state: EnvState,
        start: Tensor,
        end: Tensor,
        harvest: Tensor,
        remaining: Tensor,
        newly: Tensor,
        active: Tensor | None,
    ) -> Tensor:
        """tau_i = (n - 1) + t* for each target completed during this step (SPEC §3.5)."""
        if not self.completion_times:
            step_end = state.steps[:, None].to(DTYPE) + 1.0
            return torch.where(newly, step_end, state.completion_time)
        st, d = self.tensors, state.disruption
        ep, tg = newly.nonzero(as_tuple=True)
        if d is None:
            bandwidth, k, height = st.bandwidth[tg], st.k[tg], self.height
        else:
            bandwidth, k, height = d.bandwidth[ep, tg], d.k[ep, tg], d.height[ep]
        t_star = completion_instant(
            start[ep],
            end[ep],
            st.target_xy[tg],
            bandwidth,
            k,
            height,
            remaining[ep, tg],
            harvest[ep, tg],
            active=None if active is None else active[ep],
        )
        # Completed within tolerance without the integral reaching what was left: the end of the step.
        t_star = torch.where(harvest[ep, tg] >= remaining[ep, tg], t_star, torch.ones_like(t_star))
        completion = state.completion_time.clone()
        completion[ep, tg] = state.steps[ep].to(DTYPE) + t_star
        return completion

    def outcome(self, state: EnvState) -> EpisodeOutcome:
        """SPEC §4 accounting of every episode from its current state. In a disrupted row the
        stopped agents harvest nothing while hovering and are left out of travel_time (§6b)."""
        st, d = self.tensors, state.disruption
        if d is None:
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
        running = disrupted.agents_running(d, state.steps)
        rates_now = rate(
            state.positions, st.target_xy, d.bandwidth[:, None, :], d.k[:, None, :], d.height[:, None, None]
        )
        rates_now = torch.where(running[..., None], rates_now, 0.0)
        return episode_outcome(
            state.steps,
            state.done,
            state.positions,
            st.finals,
            self.rho_max,
            d.data,
            state.collected,
            state.completion_time,
            rates_now,
            running,
        )
