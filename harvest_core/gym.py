"""Gymnasium environments on the batched simulator: `harvest/DataHarvesting-v0`.

    import harvest_core.gym  # registers the id (gymnasium has no plugin auto-loading)
    env = gymnasium.make("harvest/DataHarvesting-v0", scenario="preset:paper-4-targets")
    envs = gymnasium.make_vec("harvest/DataHarvesting-v0", num_envs=64, scenario=...)

Both step `BatchedEnv` (SPEC §3-4): the single env is a batch of one, the vector env a batch
of num_envs stepped at once (no Python loop over sub-environments). Nothing about when an
episode ends or what it scores is written here: `terminated` is `BatchedEnv.is_done` (the
scenario's `termination` rule), `truncated` is max_steps, rewards are
`training.rewards.step_rewards` and the accounting at the last step is `env.outcome`.

Spaces (SPEC §5): observation x = [p_1x, p_1y, ..., p_Mx, p_My, d_1, ..., d_T] (2M + T,),
action = (rho_1, alpha_1, ..., rho_M, alpha_M) (2M,), rho in [0, rho_max], alpha in [-pi, pi].
A policy's mean output in this order is exactly a `polar_clip` bundle's output, which is why
`harvest policy import` can convert an actor trained here without any remapping.

`actions="lattice"` makes the action space Discrete(5^M): action n is the joint move of the
`lattice` head (SPEC §5: agent j takes digit j of n in base 5, north/south/east/west/hover at
rho_max), so a Q-network trained here (SB3's DQN) is a lattice bundle as it stands.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from harvest_core.policies.network import lattice_action
from harvest_core.sim.env import DTYPE, BatchedEnv, EnvState, StepResult
from harvest_core.sim.scenario import Scenario, load_scenario, parse_scenario
from harvest_core.sim.state import select_rows
from harvest_core.training.rewards import PenaltyConfig, data_left_norm, step_rewards

ENV_ID = "harvest/DataHarvesting-v0"
ScenarioArg = str | Scenario | dict[str, Any]
ActionKind = Literal["polar", "lattice"]


def resolve_scenario(scenario: ScenarioArg, max_steps: int | None = None) -> Scenario:
    """`preset:NAME`, a scenario file path, a dict or a Scenario; max_steps overrides the
    scenario's horizon (a training horizon shorter than the evaluation one, as `harvest train`)."""
    if isinstance(scenario, str):
        sc = load_scenario(scenario)
    elif isinstance(scenario, dict):
        sc = parse_scenario(scenario)
    else:
        sc = scenario
    return sc if max_steps is None else sc.model_copy(update={"max_steps": int(max_steps)})


def penalty_config(
    kind: str, lambda_travel: float | None, lambda_data: float | None, large_penalty: float | None
) -> PenaltyConfig:
    """The trainer's PenaltyConfig; weights left out keep its defaults, so the env's rewards
    are `harvest train`'s unless asked otherwise."""
    given = {"lambda_travel": lambda_travel, "lambda_data": lambda_data, "large_penalty": large_penalty}
    return PenaltyConfig(kind=kind, **{k: float(v) for k, v in given.items() if v is not None})  # type: ignore[arg-type]


def observation_space(scenario: Scenario, dtype: type = np.float32) -> spaces.Box:
    """Positions within the bounds (unbounded without them), collected data in [0, D_i]."""
    m = scenario.n_agents
    if scenario.bounds is None:
        lo_xy, hi_xy = [-np.inf, -np.inf], [np.inf, np.inf]
    else:
        (x0, x1), (y0, y1) = scenario.bounds
        lo_xy, hi_xy = [x0, y0], [x1, y1]
    low = np.array(lo_xy * m + [0.0] * scenario.n_targets)
    high = np.array(hi_xy * m + [t.data for t in scenario.targets])
    return spaces.Box(low.astype(dtype), high.astype(dtype), dtype=dtype)


def action_space(scenario: Scenario, dtype: type = np.float32) -> spaces.Box:
    """(rho, alpha) per agent, flattened. The simulator itself accepts any alpha (SPEC §3.1);
    the bounds are for agents that sample or clip actions (SB3 clips to them)."""
    m = scenario.n_agents
    low = np.array([0.0, -math.pi] * m, dtype=dtype)
    high = np.array([scenario.rho_max, math.pi] * m, dtype=dtype)
    return spaces.Box(low, high, dtype=dtype)


def lattice_action_space(scenario: Scenario) -> spaces.Discrete:
    """One action per joint move of the lattice head (5^M)."""
    return spaces.Discrete(5**scenario.n_agents)


def single_action_space(scenario: Scenario, actions: ActionKind, dtype: type) -> spaces.Space:
    if actions == "lattice":
        return lattice_action_space(scenario)
    if actions != "polar":
        raise ValueError(f"actions must be 'polar' or 'lattice', got {actions!r}")
    return action_space(scenario, dtype)


def lattice_actions(actions: np.ndarray, scenario: Scenario) -> tuple[torch.Tensor, torch.Tensor]:
    """(E,) joint move indices -> rho, alpha (E, M) float64; an index outside [0, 5^M) is refused."""
    index = torch.as_tensor(np.asarray(actions)).reshape(-1)
    if index.is_floating_point() or index.dtype == torch.bool:
        if not bool((index == index.round()).all()):
            raise ValueError("lattice actions must be integers")
        index = index.to(torch.int64)
    n = 5**scenario.n_agents
    if bool(((index < 0) | (index >= n)).any()):
        raise ValueError(f"lattice actions must be in [0, {n})")
    return lattice_action(index.to(torch.int64), scenario.n_agents, scenario.rho_max)


def split_actions(actions: np.ndarray, n_agents: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(E, 2M) flattened polar actions -> rho, alpha (E, M) float64; non-finite is refused,
    since a NaN would silently freeze an agent (clamp passes NaN on)."""
    a = torch.as_tensor(np.asarray(actions, dtype=np.float64)).reshape(-1, n_agents, 2)
    if not bool(torch.isfinite(a).all()):
        raise ValueError("actions must be finite numbers")
    return a[..., 0].to(DTYPE), a[..., 1].to(DTYPE)


class _Stepper:
    """What both envs share: a BatchedEnv, its rewards and the SPEC §4 info of ended episodes."""

    def __init__(self, scenario: Scenario, num_envs: int, penalty: PenaltyConfig, actions: ActionKind = "polar"):
        self.scenario = scenario
        self.env = BatchedEnv(scenario, num_envs)
        self.penalty = penalty
        self.actions = actions

    def step(self, state: EnvState, actions: np.ndarray) -> tuple[StepResult, np.ndarray]:
        """One step of every row; rewards (E,) float64 as in `harvest train` (unscaled)."""
        if self.actions == "lattice":
            rho, alpha = lattice_actions(actions, self.scenario)
        else:
            rho, alpha = split_actions(actions, self.scenario.n_agents)
        result = self.env.step(state, rho, alpha)
        after, st = result.state, self.env.tensors
        ended = result.terminated | result.truncated
        outcome = self.env.outcome(after)
        left = data_left_norm(st.data, after.collected)
        reward = step_rewards(self.penalty, result.moved, ended, after.done, outcome.travel_time, left)
        return result, reward.numpy()

    def final_info(self, state: EnvState, rows: torch.Tensor) -> dict[str, np.ndarray]:
        """SPEC §4 accounting of the given rows: ect, steps, completed, hover_time, travel_time
        (each (L,)), target_completion_times and target_estimated (each (L, T))."""
        o = self.env.outcome(select_rows(state, rows))
        return {
            "ect": o.ect.numpy(),
            "steps": o.steps.numpy(),
            "completed": o.completed.numpy(),
            "hover_time": o.hover_time.numpy(),
            "travel_time": o.travel_time.numpy(),
            "target_completion_times": o.target_time.numpy(),
            "target_estimated": o.target_estimated.numpy(),
        }


class HarvestEnv(gymnasium.Env):
    """One episode of a scenario. The start state is fixed (SPEC §1), so `seed` only seeds
    `np_random` and the spaces; `info` is empty except at the last step, which carries the
    SPEC §4 accounting (ect, hover_time, travel_time, steps, completed, per-target times)."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        scenario: ScenarioArg = "preset:paper-4-targets",
        *,
        penalty: str = "lagrangian",
        lambda_travel: float | None = None,
        lambda_data: float | None = None,
        large_penalty: float | None = None,
        max_steps: int | None = None,
        dtype: type = np.float32,
        actions: ActionKind = "polar",
    ):
        self.scenario = resolve_scenario(scenario, max_steps)
        self.action_space = single_action_space(self.scenario, actions, dtype)
        self._stepper = _Stepper(
            self.scenario, 1, penalty_config(penalty, lambda_travel, lambda_data, large_penalty), actions
        )
        self.observation_space = observation_space(self.scenario, dtype)
        self._state: EnvState | None = None

    def _obs(self) -> np.ndarray:
        assert self._state is not None
        return self._stepper.env.observe(self._state)[0].numpy().astype(self.observation_space.dtype)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._state = self._stepper.env.initial_state()
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if not bool(self._stepper.env.live(self._state)[0]):
            raise RuntimeError("the episode has ended: call reset()")
        result, reward = self._stepper.step(self._state, np.asarray(action)[None])  # a batch of one
        self._state = result.state
        terminated, truncated = bool(result.terminated[0]), bool(result.truncated[0])
        info: dict[str, Any] = {}
        if terminated or truncated:
            info = {
                k: v[0].item() if v.ndim == 1 else v[0].tolist()
                for k, v in self._stepper.final_info(self._state, torch.tensor([0])).items()
            }
        return self._obs(), float(reward[0]), terminated, truncated, info


class HarvestVectorEnv(VectorEnv):
    """num_envs episodes stepped as one batch. Autoreset SAME_STEP (like `harvest train`): an
    episode that ends starts again at once; the step returns the new episode's first
    observation, and `info["final_obs"]` (E, 2M + T) and the SPEC §4 accounting keys
    (`info["ect"]` etc., (E,) or (E, T)) hold the ended rows, masked by `info["_ect"]` (E,)."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        scenario: ScenarioArg = "preset:paper-4-targets",
        *,
        penalty: str = "lagrangian",
        lambda_travel: float | None = None,
        lambda_data: float | None = None,
        large_penalty: float | None = None,
        max_steps: int | None = None,
        dtype: type = np.float32,
        actions: ActionKind = "polar",
        **_: Any,
    ):
        # **_ takes what make_vec passes on for every env (max_episode_steps, render_mode).
        self.scenario = resolve_scenario(scenario, max_steps)
        self.num_envs = int(num_envs)
        self.single_action_space = single_action_space(self.scenario, actions, dtype)
        self._stepper = _Stepper(
            self.scenario, self.num_envs, penalty_config(penalty, lambda_travel, lambda_data, large_penalty), actions
        )
        self.single_observation_space = observation_space(self.scenario, dtype)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._state = self._stepper.env.initial_state()

    def _obs(self, state: EnvState) -> np.ndarray:
        return self._stepper.env.observe(state).numpy().astype(self.single_observation_space.dtype)

    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            first = seed if isinstance(seed, int) else seed[0]
            self._np_random, self._np_random_seed = gymnasium.utils.seeding.np_random(first)
            self.action_space.seed(first)
        self._state = self._stepper.env.initial_state()
        return self._obs(self._state), {}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        result, reward = self._stepper.step(self._state, actions)
        ended = result.terminated | result.truncated
        info: dict[str, Any] = {}
        if bool(ended.any()):
            rows = ended.nonzero().squeeze(1)
            info["final_obs"] = self._obs(result.state)
            info["_final_obs"] = ended.numpy()
            for key, value in self._stepper.final_info(result.state, rows).items():
                full = np.zeros((self.num_envs, *value.shape[1:]), dtype=value.dtype)
                full[rows.numpy()] = value
                info[key], info[f"_{key}"] = full, ended.numpy()
        self._state = self._stepper.env.reset_where(result.state, ended)
        return self._obs(self._state), reward, result.terminated.numpy(), result.truncated.numpy(), info


def register_envs() -> None:
    """Register `harvest/DataHarvesting-v0` (idempotent)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(
            ENV_ID, entry_point=HarvestEnv, vector_entry_point=HarvestVectorEnv, disable_env_checker=False
        )


register_envs()
