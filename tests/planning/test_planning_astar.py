"""A* on the lattice: on a scenario small enough to enumerate every joint move sequence, both
the paper's A* and the improved one return the brute-force optimum, and the simulator agrees."""

from __future__ import annotations

import itertools

import pytest
import torch

from harvest_core.planning.astar import MOVES, astar
from harvest_core.sim.env import BatchedEnv
from harvest_core.sim.rollout import play
from harvest_core.sim.scenario import parse_scenario
from harvest_core.sim.simulate import simulate

TINY = {
    "name": "tiny-lattice",
    "targets": [
        {"position": [1.0, 1.0], "data": 1.2, "bandwidth": 1.0, "k": 1.0},
        {"position": [0.0, 2.0], "data": 0.8, "bandwidth": 1.0, "k": 1.0},
    ],
    "agents": [{"start": [0.0, 0.0], "final": [2.0, 0.0]}],
    "height": 0.5,
    "rho_max": 1.0,
    "max_steps": 6,
    "arrive_tol": 0.05,
    "bounds": [[0.0, 3.0], [0.0, 3.0]],
}


def brute_force(scenario) -> float:
    """min ECT over all 5^max_steps move sequences (rows that finish early stop there)."""
    h = scenario.max_steps
    seqs = torch.tensor(list(itertools.product(range(len(MOVES)), repeat=h)))
    table = torch.tensor(MOVES, dtype=torch.float64)
    env = BatchedEnv(scenario, seqs.shape[0], completion_times=False)

    def act(obs, episodes, n):
        move = table[seqs[episodes, n]]
        return move[:, None, 0] * scenario.rho_max, move[:, None, 1]

    return float(env.outcome(play(env, act)).ect.min())


@pytest.mark.parametrize("termination", ["data", "arrival"])
def test_astar_finds_the_brute_force_optimum(termination) -> None:
    scenario = parse_scenario({**TINY, "termination": termination})
    best = brute_force(scenario)
    for improved in (False, True):
        found = astar(scenario, time_limit=30, improved=improved)
        assert found.optimal
        assert found.estimate == pytest.approx(best, abs=1e-9)
        assert simulate(scenario, found.actions)["ect"] == pytest.approx(best, abs=1e-9)


def test_improved_astar_prunes_and_expands_no_more() -> None:
    scenario = parse_scenario(TINY)
    plain, improved = astar(scenario, time_limit=30), astar(scenario, time_limit=30, improved=True)
    assert improved.pruned > 0
    assert improved.expanded <= plain.expanded


def test_astar_returns_the_best_seen_when_time_runs_out() -> None:
    scenario = parse_scenario({**TINY, "max_steps": 40})
    found = astar(scenario, time_limit=1e-9)
    assert not found.optimal
    assert simulate(scenario, found.actions)["ect"] >= found.estimate - 1e-9


def test_baseline_figures_script_draws_both_pngs(tmp_path) -> None:
    import json
    from pathlib import Path

    from tests.benchmarks.test_paper_scripts import script

    baselines_figures = script("baselines_figures")

    scenario = parse_scenario(TINY)
    found = astar(scenario, time_limit=30, improved=True)
    run_file = tmp_path / "astar.json"
    run_file.write_text(json.dumps({"actions": [[list(p) for p in row] for row in found.actions]}))
    scenario_file = tmp_path / "tiny.json"
    scenario_file.write_text(json.dumps(TINY))
    out = str(tmp_path / "fig")
    assert baselines_figures.main(["--scenario", str(scenario_file), "--run", f"A*={run_file}", "--out", out]) == 0
    for suffix in ("-trajectories.png", "-completion.png"):
        assert Path(out + suffix).read_bytes()[:4] == b"\x89PNG"
