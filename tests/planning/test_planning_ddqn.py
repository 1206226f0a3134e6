"""DDQN learns a 1-agent, 1-target lattice case, and its network round-trips through a
lattice policy bundle."""

from __future__ import annotations

import pytest

from harvest_core.planning.ddqn import DDQNConfig, greedy_actions, load_q, save_q, train_ddqn
from harvest_core.sim.scenario import parse_scenario
from harvest_core.sim.simulate import simulate

# Fly (0, 0) -> (3, 0) on a 4 x 4 grid; the target sits at the destination and its data is
# finished on the way, so the optimum is east, east, east: ECT 3. A random walk takes tens.
LINE = {
    "name": "line",
    "targets": [{"position": [3.0, 0.0], "data": 1.0, "bandwidth": 1.0, "k": 1.0}],
    "agents": [{"start": [0.0, 0.0], "final": [3.0, 0.0]}],
    "height": 0.5,
    "rho_max": 1.0,
    "max_steps": 30,
    "arrive_tol": 0.05,
    "bounds": [[0.0, 3.0], [0.0, 3.0]],
}
FAST = DDQNConfig(
    transitions=6_000,
    envs=16,
    hidden=(32,),
    batch=64,
    learning_starts=256,
    target_every=10,
    updates_per_step=2,
    eps_fraction=0.4,
    max_steps=20,
    lr=3e-3,
)


def test_ddqn_learns_the_straight_line(tmp_path) -> None:
    scenario = parse_scenario(LINE)
    untrained = simulate(
        scenario, greedy_actions(scenario, train_ddqn(scenario, DDQNConfig(transitions=16, envs=16, hidden=(32,)))[0])
    )["ect"]
    params, log = train_ddqn(scenario, FAST)
    ect = simulate(scenario, greedy_actions(scenario, params))["ect"]
    assert ect == pytest.approx(3.0, abs=1e-9), (untrained, ect)
    assert log.episodes > 0
    path = tmp_path / "q.safetensors"
    save_q(path, params, scenario, FAST)
    loaded, manifest = load_q(path)
    assert manifest.action_head == "lattice" and manifest.output_dim == 5
    assert simulate(scenario, greedy_actions(scenario, loaded))["ect"] == pytest.approx(3.0, abs=1e-9)
    assert path.read_bytes()[:1] != b"\x80"  # not a pickle
