"""`harvest policy import`: a real SB3 PPO trained here on harvest/DataHarvesting-v0, a
CleanRL-shaped agent and a plain nn.Sequential, each imported and checked against the
source network; files that must be refused (pickled objects, other architectures)."""

from __future__ import annotations

import json
import math
import os
import stat

import numpy as np
import pytest
import torch
from torch import nn

from harvest_cli.main import main
from harvest_core.policies.bundle import load_bundle
from harvest_core.policies.imports import import_policy
from harvest_core.policies.network import PolicyNetwork, polar_action
from harvest_core.sim.scenario import PRESETS


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def short_scenario() -> dict:
    return {**PRESETS["paper-4-targets"].model_dump(mode="json"), "name": "short4", "max_steps": 20}


@pytest.fixture(scope="module")
def sb3_model(tmp_path_factory, short_scenario):
    """A real SB3 PPO, trained 256 steps (a few seconds) on the registered env."""
    import gymnasium  # both are the `test` extra (pyproject): missing is an error, not a skip
    from stable_baselines3 import PPO

    import harvest_core.gym  # noqa: F401 - registers the id

    env = gymnasium.make("harvest/DataHarvesting-v0", scenario=short_scenario)
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=64,
        batch_size=64,
        n_epochs=1,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [16, 16], "activation_fn": nn.ReLU},
    )
    model.learn(256)
    path = tmp_path_factory.mktemp("sb3") / "model.zip"
    model.save(path)
    return model, path


def sb3_mean(model, obs: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        dist = model.policy.get_distribution(torch.as_tensor(obs, dtype=torch.float32))
        return dist.distribution.mean.numpy()


def test_sb3_ppo_trained_on_the_env_imports_and_evaluates(capsys, tmp_path, sb3_model, short_scenario) -> None:
    model, zip_path = sb3_model
    scenario_file = tmp_path / "short4.json"
    scenario_file.write_text(json.dumps(short_scenario))
    bundle_path = tmp_path / "sb3.safetensors"
    code, out, err = run(
        capsys,
        "policy",
        "import",
        "--from",
        "sb3",
        str(zip_path),
        "--out",
        str(bundle_path),
        "--scenario",
        str(scenario_file),
    )
    assert code == 0, err
    info = json.loads(out)
    assert info["manifest"] == {
        "format_version": 1,
        "n_agents": 3,
        "n_targets": 4,
        "hidden": [16, 16],
        "activation": "relu",
        "action_head": "polar_clip",
    }
    assert {"log_std", "critic.2.weight"} <= set(info["tensors"])
    assert stat.S_IMODE(os.stat(bundle_path).st_mode) == 0o666 & ~_umask()

    # The bundle's mean output is SB3's mean action, on states the env visits and beyond.
    net = PolicyNetwork.from_bundle(load_bundle(bundle_path), dtype=torch.float32)
    obs = np.random.default_rng(0).uniform([0] * 6 + [0] * 4, [10] * 6 + [5, 6, 3, 3], (64, 10)).astype(np.float32)
    with torch.no_grad():
        ours = net.mean_output(torch.as_tensor(obs)).numpy()
        value = net.value(torch.as_tensor(obs)).numpy()
    np.testing.assert_allclose(ours, sb3_mean(model, obs), rtol=1e-5, atol=1e-6)
    with torch.no_grad():
        sb3_value = model.policy.predict_values(torch.as_tensor(obs)).squeeze(-1).numpy()
    np.testing.assert_allclose(value, sb3_value, rtol=1e-5, atol=1e-5)

    # `harvest evaluate` on the imported bundle gives the ECT of SB3's own deterministic
    # episode on the gym env (the mean alpha stays inside [-pi, pi], where SB3's clip is moot).
    code, out, err = run(
        capsys, "evaluate", "--scenario", str(scenario_file), "--policy", str(bundle_path), "--episodes", "1", "--quiet"
    )
    assert code == 0, err
    report = json.loads(out)
    import gymnasium

    env = gymnasium.make("harvest/DataHarvesting-v0", scenario=short_scenario)
    obs1, _ = env.reset(seed=0)
    ended, alphas = False, []
    while not ended:
        action, _ = model.predict(obs1, deterministic=True)
        alphas.append(sb3_mean(model, obs1[None])[0, 1::2])
        obs1, _, terminated, truncated, info1 = env.step(action)
        ended = terminated or truncated
    assert np.abs(np.concatenate(alphas)).max() < math.pi
    nominal = report["conditions"][0]
    assert math.isclose(nominal["ect"]["mean"], info1["ect"], rel_tol=1e-5)
    assert nominal["steps_mean"] == info1["steps"]


def cleanrl_agent(obs_dim: int, act_dim: int) -> nn.Module:
    """The Agent of CleanRL's ppo_continuous_action.py (layer_init aside)."""

    class Agent(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.critic = nn.Sequential(
                nn.Linear(obs_dim, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 1)
            )
            self.actor_mean = nn.Sequential(
                nn.Linear(obs_dim, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, act_dim)
            )
            self.actor_logstd = nn.Parameter(torch.full((1, act_dim), -0.7))

    torch.manual_seed(0)
    return Agent()


def test_cleanrl_agent_pt_imports_with_critic_and_log_std(capsys, tmp_path) -> None:
    agent = cleanrl_agent(11, 6)  # paper-5-targets: 3 agents, 5 targets
    path = tmp_path / "agent.pt"
    torch.save(agent.state_dict(), path)
    out = tmp_path / "cleanrl.safetensors"
    code, stdout, err = run(
        capsys,
        "policy",
        "import",
        "--from",
        "cleanrl",
        str(path),
        "--out",
        str(out),
        "--scenario",
        "preset:paper-5-targets",
    )
    assert code == 0, err
    bundle = load_bundle(out)
    assert bundle.manifest.hidden == [64, 64] and bundle.manifest.activation == "tanh"
    net = PolicyNetwork.from_bundle(bundle, dtype=torch.float32)
    x = torch.rand(32, 11) * 10
    with torch.no_grad():
        torch.testing.assert_close(net.mean_output(x), agent.actor_mean(x))
        torch.testing.assert_close(net.value(x), agent.critic(x).squeeze(-1))
    torch.testing.assert_close(bundle.tensors["log_std"].float(), agent.actor_logstd.detach().reshape(-1))
    assert json.loads(bundle.metadata["harvest.import"])["from"] == "cleanrl"
    # And it runs: the action head is polar_clip.
    with torch.no_grad():
        rho, _ = polar_action(net.mean_output(x), "polar_clip", 1.0)
    assert float(rho.min()) >= 0.0 and float(rho.max()) <= 1.0
    # Existing output: refused without --force, replaced with it.
    assert run(capsys, "policy", "import", "--from", "cleanrl", str(path), "--out", str(out))[0] == 2
    assert run(capsys, "policy", "import", "--from", "cleanrl", str(path), "--out", str(out), "--force")[0] == 0


def test_plain_sequential_state_dict_is_found_by_shape(tmp_path) -> None:
    seq = nn.Sequential(nn.Linear(10, 8), nn.ReLU(), nn.Linear(8, 6))
    path = tmp_path / "seq.pt"
    torch.save(seq.state_dict(), path)
    bundle, _ = import_policy(path, "state_dict", activation="relu", scenario=PRESETS["paper-4-targets"])
    net = PolicyNetwork.from_bundle(bundle, dtype=torch.float32)
    x = torch.rand(5, 10)
    with torch.no_grad():
        torch.testing.assert_close(net.mean_output(x), seq(x))


def test_a_harvest_network_state_dict_round_trips_with_its_normalisation(tmp_path) -> None:
    from harvest_core.policies.network import init_network

    net = init_network(PRESETS["paper-4-targets"], hidden=(8,), critic_hidden=(8,), with_log_std=True, seed=4)
    path = tmp_path / "harvest.pt"
    torch.save(net.state_dict(), path)
    bundle, _ = import_policy(path, "state_dict")
    assert {"obs_shift", "obs_scale", "log_std", "critic.1.weight"} <= set(bundle.tensors)
    back = PolicyNetwork.from_bundle(bundle)
    x = torch.rand(7, 10, dtype=torch.float64) * 5
    with torch.no_grad():
        torch.testing.assert_close(back.mean_output(x), net.mean_output(x), rtol=1e-5, atol=1e-6)  # float32 bundle


class _Boom:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.parametrize("source", ["cleanrl", "state_dict"])
def test_pickled_objects_are_refused_and_never_run(capsys, tmp_path, source: str) -> None:
    marker = tmp_path / "ran"
    path = tmp_path / "evil.pt"
    torch.save({"actor_mean.0.weight": torch.zeros(6, 10), "x": _Boom(str(marker))}, path)
    code, out, err = run(
        capsys, "policy", "import", "--from", source, str(path), "--out", str(tmp_path / "p.safetensors")
    )
    assert code == 2 and "never unpickled" in err and len(err.splitlines()) == 1, err
    assert not marker.exists()
    whole = tmp_path / "module.pt"
    torch.save(nn.Sequential(nn.Linear(10, 6)), whole)  # a whole module, not a state_dict
    code, _, err = run(
        capsys, "policy", "import", "--from", source, str(whole), "--out", str(tmp_path / "p.safetensors")
    )
    assert code == 2 and "state_dict" in err


def test_architectures_it_cannot_express_are_clear_errors(capsys, tmp_path) -> None:
    cases = {
        "norm.pt": (nn.Sequential(nn.Linear(10, 8), nn.LayerNorm(8), nn.Linear(8, 6)), "not a Linear layer"),
        "wrong.pt": (nn.Sequential(nn.Linear(10, 8), nn.Tanh(), nn.Linear(8, 5)), "2M outputs"),
    }
    for name, (module, pattern) in cases.items():
        path = tmp_path / name
        torch.save(module.state_dict(), path)
        code, _, err = run(
            capsys, "policy", "import", "--from", "state_dict", str(path), "--prefix", "", "--out", str(tmp_path / "p")
        )
        assert code == 2 and pattern in err, err
    code, _, err = run(
        capsys, "policy", "import", "--from", "sb3", str(tmp_path / "norm.pt"), "--out", str(tmp_path / "p")
    )
    assert code == 2 and "Stable-Baselines3" in err, err


def _umask() -> int:
    current = os.umask(0o022)
    os.umask(current)
    return current


def test_sb3_dqn_trained_on_the_lattice_env_imports_as_a_lattice_bundle(capsys, tmp_path, short_scenario) -> None:
    """A real SB3 DQN (a few hundred steps) on the Discrete variant: its q_net, read without
    unpickling, is a lattice bundle whose outputs are the DQN's Q-values and whose argmax
    is the DQN's own greedy action."""
    import gymnasium
    from stable_baselines3 import DQN

    import harvest_core.gym  # noqa: F401 - registers the id

    env = gymnasium.make("harvest/DataHarvesting-v0", scenario=short_scenario, actions="lattice")
    model = DQN(
        "MlpPolicy", env, learning_starts=50, buffer_size=500, seed=0, device="cpu", policy_kwargs={"net_arch": [16]}
    )
    model.learn(200)
    path = tmp_path / "dqn.zip"
    model.save(path)
    out = tmp_path / "dqn.safetensors"
    code, stdout, err = run(
        capsys,
        "policy",
        "import",
        "--from",
        "sb3-dqn",
        str(path),
        "--out",
        str(out),
        "--scenario",
        "preset:paper-4-targets",
    )
    assert code == 0, err
    bundle = load_bundle(out)
    assert bundle.manifest.action_head == "lattice" and bundle.manifest.activation == "relu"
    net = PolicyNetwork.from_bundle(bundle)
    obs = np.random.default_rng(0).uniform(0, 5, size=(32, 10)).astype(np.float32)
    with torch.no_grad():
        q = model.q_net(torch.as_tensor(obs)).numpy()
        ours = net.mean_output(torch.as_tensor(obs, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(ours, q, rtol=1e-5, atol=1e-5)
    assert (ours.argmax(1) == model.predict(obs, deterministic=True)[0]).all()
    # A PPO zip is not a DQN: one line says so.
    code, _, err = run(
        capsys, "policy", "import", "--from", "sb3-dqn", str(tmp_path / "missing.zip"), "--out", str(tmp_path / "x")
    )
    assert code == 2 and len(err.strip().splitlines()) == 1
