"""`harvest/DataHarvesting-v0`: Gymnasium's own checker, and both the single and the vector
env against the one-episode reference (positions, collected data, termination, rewards and
the SPEC §4 accounting at the last step)."""

from __future__ import annotations

import math
import warnings

import gymnasium  # the `test` extra (pyproject): a missing one is an error, not a skip
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from harvest_core.evaluation.reference import ReferenceEpisode
from harvest_core.gym import ENV_ID, HarvestEnv, HarvestVectorEnv
from harvest_core.sim.scenario import parse_scenario

TOL = 1e-9
OBS_TOL = 1e-5  # observations are float32

SCENARIO = {
    "name": "gym-vs-reference",
    "targets": [
        {"position": [1.0, 1.0], "data": 1.5, "bandwidth": 1.0, "k": 0.7},
        {"position": [3.0, 3.0], "data": 2.0, "bandwidth": 1.5, "k": 0.7},
        {"position": [0.5, 3.5], "data": 0.8, "bandwidth": 0.5, "k": 0.9},
    ],
    "agents": [{"start": [0.0, 0.0], "final": [0.5, 0.5]}, {"start": [4.0, 4.0], "final": [3.5, 3.5]}],
    "height": 0.5,
    "rho_max": 0.8,
    "max_steps": 14,
    "arrive_tol": 1.0,
    "bounds": [[0.0, 4.0], [0.0, 4.0]],
}


WEIGHTS = {"lambda_travel": 20.0, "lambda_data": 10.0}  # explicit: the tests do not follow the defaults


def reference_penalty(ref: ReferenceEpisode, outcome: dict) -> float:
    """SPEC §4 Lagrangian terminal penalty, from the reference's own numbers."""
    left = [t.data - d for t, d in zip(ref.scenario.targets, ref.collected, strict=True)]
    return WEIGHTS["lambda_travel"] * outcome["travel_time"] + WEIGHTS["lambda_data"] * math.sqrt(
        sum(x * x for x in left)
    )


def assert_accounting(info: dict, row: int | None, outcome: dict) -> None:
    def pick(key: str):
        return info[key] if row is None else info[key][row]

    assert int(pick("steps")) == outcome["steps"]
    assert bool(pick("completed")) == outcome["completed"]
    for key in ("ect", "hover_time", "travel_time"):
        assert math.isclose(float(pick(key)), outcome[key], rel_tol=TOL, abs_tol=TOL), key
    np.testing.assert_allclose(
        np.asarray(pick("target_completion_times"), dtype=float), outcome["target_time"], rtol=1e-7, atol=1e-7
    )
    assert list(map(bool, pick("target_estimated"))) == outcome["target_estimated"]


def test_check_env_passes_on_the_registered_env() -> None:
    env = gymnasium.make(ENV_ID, scenario="preset:paper-4-targets")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # The only warning: Box actions not in [-1, 1]. Deliberate: (rho, alpha) in raw units
        # is what a polar_clip bundle outputs, so an actor imports without remapping.
        warnings.filterwarnings("ignore", message=".*symmetric and normalized space.*")
        check_env(env.unwrapped)
    assert env.observation_space.shape == (3 * 2 + 4,) and env.action_space.shape == (6,)


def test_single_env_matches_the_reference_and_reports_ect_at_the_last_step() -> None:
    scenario = parse_scenario(SCENARIO)
    rng = np.random.default_rng(3)
    for termination in ("data", "arrival"):
        sc = scenario.model_copy(update={"termination": termination})
        env, ref = HarvestEnv(sc, **WEIGHTS), ReferenceEpisode(sc)
        obs, info = env.reset(seed=1)
        assert info == {}
        total, ended = 0.0, False
        while not ended:
            action = np.concatenate([[rng.uniform(0, 0.8), rng.uniform(-math.pi, math.pi)] for _ in range(2)]).astype(
                np.float32
            )
            obs, reward, terminated, truncated, info = env.step(action)
            ref.step([(float(action[0]), float(action[1])), (float(action[2]), float(action[3]))])
            ended = terminated or truncated
            assert terminated == ref.done and truncated == (not ref.done and ref.steps == sc.max_steps)
            expected_obs = [c for p in ref.positions for c in p] + ref.collected
            np.testing.assert_allclose(obs, expected_obs, rtol=OBS_TOL, atol=OBS_TOL)
            total += reward
            if not ended:
                assert info == {}
        outcome = ref.outcome()
        assert_accounting(info, None, outcome)
        assert math.isclose(total, -outcome["steps"] - reference_penalty(ref, outcome), rel_tol=1e-9)
        with pytest.raises(RuntimeError, match="reset"):
            env.step(action)


def test_make_vec_uses_the_batched_env_and_matches_the_reference_episode_by_episode() -> None:
    num_envs, steps = 6, 40
    envs = gymnasium.make_vec(ENV_ID, num_envs=num_envs, scenario=SCENARIO, **WEIGHTS)
    assert isinstance(envs.unwrapped, HarvestVectorEnv)
    scenario = envs.unwrapped.scenario
    rng = np.random.default_rng(0)
    obs, _ = envs.reset(seed=0)
    refs = [ReferenceEpisode(scenario) for _ in range(num_envs)]
    returns, checked = np.zeros(num_envs), 0
    for _ in range(steps):
        actions = np.stack(
            [
                np.concatenate([[rng.uniform(-0.2, 1.2) if e % 3 else 0.8, rng.uniform(-4, 4)] for _ in range(2)])
                for e in range(num_envs)
            ]
        ).astype(np.float32)
        obs, reward, terminated, truncated, info = envs.step(actions)
        returns += reward
        for e, ref in enumerate(refs):
            ref.step([(float(actions[e, 0]), float(actions[e, 1])), (float(actions[e, 2]), float(actions[e, 3]))])
            ended = bool(terminated[e] or truncated[e])
            assert bool(terminated[e]) == ref.done
            expected = [c for p in ref.positions for c in p] + ref.collected
            if ended:
                assert info["_ect"][e] and info["_final_obs"][e]
                np.testing.assert_allclose(info["final_obs"][e], expected, rtol=OBS_TOL, atol=OBS_TOL)
                outcome = ref.outcome()
                assert_accounting(info, e, outcome)
                assert math.isclose(returns[e], -outcome["steps"] - reference_penalty(ref, outcome), rel_tol=1e-9)
                refs[e], returns[e] = ReferenceEpisode(scenario), 0.0  # autoreset: same step
                fresh = refs[e]
                expected = [c for p in fresh.positions for c in p] + fresh.collected
                checked += 1
            else:
                assert "_ect" not in info or not info["_ect"][e]
            np.testing.assert_allclose(obs[e], expected, rtol=OBS_TOL, atol=OBS_TOL)
    assert checked >= num_envs  # every row ended at least once (14-step horizon, 40 steps)
    envs.close()


def test_default_rewards_are_the_trainers() -> None:
    from harvest_core.training.rewards import PenaltyConfig

    assert HarvestEnv()._stepper.penalty == PenaltyConfig()
    assert HarvestVectorEnv(2, penalty="large", large_penalty=7)._stepper.penalty == PenaltyConfig(
        kind="large", large_penalty=7.0
    )


def test_bad_actions_and_kwargs() -> None:
    env = HarvestEnv("preset:paper-5-targets", max_steps=3, penalty="none")
    env.reset()
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full(6, np.nan, dtype=np.float32))
    rewards = [env.step(np.zeros(6, dtype=np.float32))[1] for _ in range(3)]
    assert rewards == [-1.0, -1.0, -1.0]  # penalty none: only -1 per step, horizon 3


# The lattice variant's decoding, written here: digit j of the action is agent j's move (agent 0
# the least significant), 0..4 = north, south, east, west, hover.
_UNIT = [(0.0, 1.0), (0.0, -1.0), (1.0, 0.0), (-1.0, 0.0), (0.0, 0.0)]


def test_lattice_variant_passes_check_env_and_matches_the_reference() -> None:
    env = gymnasium.make(ENV_ID, scenario="preset:paper-4-targets", actions="lattice")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    assert env.action_space == gymnasium.spaces.Discrete(125)
    scenario = parse_scenario(SCENARIO)
    single, ref = HarvestEnv(scenario, actions="lattice", **WEIGHTS), ReferenceEpisode(scenario)
    single.reset(seed=0)
    rng = np.random.default_rng(5)
    ended = False
    while not ended:
        n = int(rng.integers(25))
        moves = [_UNIT[n % 5], _UNIT[n // 5]]
        obs, _, terminated, truncated, _ = single.step(n)
        ref.step([(scenario.rho_max * math.hypot(dx, dy), math.atan2(dy, dx)) for dx, dy in moves])
        np.testing.assert_allclose(
            obs, [c for p in ref.positions for c in p] + ref.collected, rtol=OBS_TOL, atol=OBS_TOL
        )
        ended = terminated or truncated
    vector = HarvestVectorEnv(3, scenario, actions="lattice")
    vector.reset(seed=0)
    vector.step(np.array([0, 7, 24]))
    with pytest.raises(ValueError, match=r"in \[0, 25\)"):
        vector.step(np.array([0, 25, 1]))
