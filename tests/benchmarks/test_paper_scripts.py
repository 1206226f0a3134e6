"""The paper-reproduction scripts under benchmarks/, run end to end on tiny cases: the tables
of docs/results.md come from these, so a broken script must fail here, not in a study."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
TINY = {
    "name": "tiny",
    "targets": [{"position": [1.0, 1.0], "data": 1.0, "bandwidth": 2.0, "k": 0.7}],
    "agents": [{"start": [0.0, 0.0], "final": [0.0, 2.5]}],
    "height": 0.5,
    "rho_max": 1.0,
    "max_steps": 12,
    "arrive_tol": 0.05,
    "bounds": [[0.0, 3.0], [0.0, 3.0]],
}
TINY_PPO = {
    "num_envs": 8,
    "rollout_steps": 8,
    "train_max_steps": 8,
    "update_epochs": 1,
    "hidden": [8],
    "critic_hidden": [8],
    "eval_every": 1,
}


def script(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_table1_trains_every_penalty_and_seed_and_draws_the_curves(tmp_path, capsys) -> None:
    scenario = tmp_path / "tiny.json"
    scenario.write_text(json.dumps(TINY))
    out, fig = tmp_path / "t1.json", tmp_path / "t1.png"
    config = json.dumps({**TINY_PPO, "penalty": {"lambda_travel": 1.0}})
    assert (
        script("table1_penalties").main(
            [
                "--scenario",
                str(scenario),
                "--steps",
                "192",
                "--seeds",
                "0",
                "1",
                "--penalties",
                "lagrangian",
                "none",
                "--config",
                config,
                "--out",
                str(out),
                "--figure",
                str(fig),
            ]
        )
        == 0
    )
    table = capsys.readouterr().out
    assert "| lagrangian | 2 |" in table and "| none | 2 |" in table and "18.08 ± 0.845" in table
    runs = json.loads(out.read_text())["runs"]
    assert sorted((r["penalty"], r["seed"]) for r in runs) == [
        ("lagrangian", 0),
        ("lagrangian", 1),
        ("none", 0),
        ("none", 1),
    ]
    assert json.loads(out.read_text())["config"]["penalty"]["lambda_travel"] == 1.0
    for run in runs:
        assert len(run["curve"]) == 3  # one evaluation per update
        # The authors' final steps add the sum of the distances home, SPEC's ECT the largest:
        # equal for one agent (rho_max 1) with no hover time.
        assert run["authors_final_steps"] == pytest.approx(run["nominal_ect"])
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_table2_evaluates_positive_uniform_as_its_own_row(tmp_path, moving_policy_file, capsys) -> None:
    out = tmp_path / "t2.json"
    args = [
        "--group",
        "non-smooth",
        "preset:paper-4-targets",
        str(moving_policy_file),
        str(moving_policy_file),
        "--attacks",
        "uniform",
        "--epsilons",
        "0.05",
        "--episodes",
        "2",
        "--out",
        str(out),
    ]
    assert script("table2_robustness").main(args) == 0
    table = capsys.readouterr().out
    rows = [line for line in table.splitlines() if line.startswith("| non-smooth")]
    assert [row.split(" | ")[1] for row in rows] == ["none", "uniform", "uniform+"]
    assert all(" | 2 | " in row for row in rows)  # two models per row
    # The same file twice: the spread over models is exactly zero.
    assert all("± 0.00" in row for row in rows)
    saved = json.loads(out.read_text())["results"]["non-smooth"]
    assert [c["attack_settings"].get("support") for c in saved[0][1:]] == ["symmetric", "positive"]


def test_ect_vs_epsilon_writes_a_row_per_attack_and_the_figure(tmp_path, moving_policy_file, capsys) -> None:
    fig = tmp_path / "eps.png"
    args = [
        "--policy",
        "preset:paper-4-targets",
        str(moving_policy_file),
        "--attacks",
        "uniform",
        "uniform+",
        "--epsilons",
        "0.025",
        "0.05",
        "--episodes",
        "2",
        "--figure",
        str(fig),
    ]
    assert script("ect_vs_epsilon").main(args) == 0
    table = capsys.readouterr().out
    assert "| moving | uniform |" in table and "| moving | uniform+ |" in table
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_kernel_scaling_prints_the_ratio_for_each_size(capsys) -> None:
    argv = ["--sizes", "2x3,3x4", "--episodes", "16", "--steps", "3", "--flat", "2x3:4,8", "--repeats", "1"]
    assert script("kernel_scaling").main(argv) == 0
    out = capsys.readouterr().out
    result = json.loads(out[out.index('{\n  "sizes"') :])
    assert [row["size"] for row in result["sizes"]] == ["2x3", "3x4"]
    for row in result["sizes"]:
        # Timings of a tiny run: only the arithmetic between the printed figures is checked.
        assert row["naive_six_point_ns_per_pair"] > 0
        if row["whole_ns_per_pair_step"] > 0:
            ratio = row["naive_six_point_ns_per_pair"] / row["whole_ns_per_pair_step"]
            assert row["ratio"] == pytest.approx(ratio, abs=0.006)
        else:
            assert row["ratio"] is None
    assert [row["episodes"] for row in result["flat"]] == [4, 8]


def test_kernel_scaling_scenario_is_valid_and_sized() -> None:
    scenario = script("kernel_scaling").scenario_of(7, 11, steps=5)
    assert (scenario.n_agents, scenario.n_targets, scenario.max_steps) == (7, 11, 5)


def test_naive_six_point_matches_the_exact_harvest() -> None:
    import torch

    from harvest_core.sim.channel import harvest_by_target

    module = script("kernel_scaling")
    rng = np.random.default_rng(0)
    start = rng.uniform(0, 5, (4, 3, 2))
    end = start + rng.uniform(-1, 1, (4, 3, 2))
    s, bw, k = rng.uniform(0, 5, (2, 2)), np.array([1.0, 2.0]), np.array([0.7, 0.3])
    exact = harvest_by_target(*(torch.from_numpy(a) for a in (start, end, s, bw, k)), 0.5).numpy()
    # Six Gauss points on a smooth integrand: close to the closed form, not equal to it.
    np.testing.assert_allclose(module.naive_six_point(start, end, s, bw, k, 0.5), exact, rtol=1e-4)


def test_startup_script_reports_each_command(capsys) -> None:
    assert script("startup").main(["--repeats", "1"]) == 0
    result = json.loads(capsys.readouterr().out)
    inspect = next(row for row in result["commands"] if "inspect" in row["command"])
    assert inspect["imports_torch"] is False and inspect["wall_s"] > 0


def test_evaluate_speed_prints_the_speedup(capsys) -> None:
    argv = [
        "--policy",
        "random",
        "--episodes",
        "10",
        "--loop-episodes",
        "3",
        "--repeats",
        "1",
        "--skip-memory",
        "--skip-startup",
    ]
    assert script("evaluate_speed").main(argv) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["policy"] == "random 64x64 tanh policy" and result["nominal_steps"] > 50
    if result["batched_marginal_ms_per_episode"] > 0:  # a tiny run: only the arithmetic is checked
        assert result["speedup"] == pytest.approx(
            result["authors_loop_marginal_ms_per_episode"] / result["batched_marginal_ms_per_episode"]
        )
    else:
        assert result["speedup"] is None


def test_proved_bound_figures_on_a_tiny_case(tmp_path) -> None:
    scenario = tmp_path / "tiny.json"
    scenario.write_text(json.dumps(TINY))
    figures = script("proved_bound")
    argv = ["--scenario", str(scenario), "--plan-time-limit", "5", "--bound-time-limit", "30", "--quiet"]
    assert figures.main([*argv, "--out", str(tmp_path / "out")]) == 0
    (row,) = json.loads((tmp_path / "out" / "results.json").read_text())
    assert row["simple_lower_bound"] <= row["proved_lower_bound"] <= row["best_plan"]
    assert row["ratio"] == row["proved_lower_bound"] / row["best_plan"] and row["shipped"] == {}
    assert "| tiny |" in (tmp_path / "out" / "table.md").read_text()


def test_certified_ect_writes_the_bracket_and_the_radius(tmp_path, capsys) -> None:
    import torch

    from harvest_core.policies.network import init_network
    from harvest_core.sim.scenario import Scenario

    scenario_file = tmp_path / "tiny.json"
    scenario_file.write_text(json.dumps(TINY))
    net = init_network(Scenario.model_validate(TINY), hidden=(8, 8), seed=2)
    with torch.no_grad():
        net.actor[-1].bias[0::2] = 0.6  # it moves
    _, data = net.to_bundle()
    policy = tmp_path / "p.safetensors"
    policy.write_bytes(data)
    args = ["--scenario", str(scenario_file), "--policy", str(policy), "--epsilon", "0.01"]
    assert script("certified_ect").main([*args, "--attack", "pgd", "--episodes", "1", "--out", str(tmp_path)]) == 0
    (result,) = json.loads((tmp_path / "certified_ect.json").read_text())
    (row,) = result["rows"]
    assert row["certified"] is None or row["attack_ect"] <= row["certified"]
    assert result["nominal_certified"] >= result["nominal_ect"]
    assert "| p | 0.01 |" in capsys.readouterr().out
