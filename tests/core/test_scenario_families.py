"""Issue 15 item 1: scenario families and the larger presets."""

from __future__ import annotations

import json

import pytest

from harvest_cli.main import main
from harvest_core.errors import ScenarioError
from harvest_core.evaluation.evaluate import evaluate
from harvest_core.policies.network import init_network
from harvest_core.sim.scenario import PRESETS, load_scenario, parse_scenario, scenario_sha256
from harvest_core.sim.scenario_families import FAMILY_PRESETS, LAYOUTS, family_scenario


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize(("agents", "targets"), [(1, 1), (3, 7), (10, 60)])
def test_every_layout_is_a_valid_scenario_of_the_size_asked(layout, agents, targets) -> None:
    scenario = parse_scenario(family_scenario(agents, targets, layout, seed=3))
    assert (scenario.n_agents, scenario.n_targets) == (agents, targets)
    (x0, x1), (y0, y1) = scenario.bounds
    for t in scenario.targets:
        assert x0 < t.position[0] < x1 and y0 < t.position[1] < y1  # strictly inside: the margin
        assert 3.0 <= t.data <= 6.0 and 0.5 <= t.bandwidth <= 2.5
    # Every mission crosses the field: west edge to east edge.
    assert all(a.start[0] == x0 and a.final[0] == x1 for a in scenario.agents)
    assert scenario.max_steps >= 100 and scenario.termination == "data"


def test_the_field_keeps_the_paper_density_and_the_corridor_is_long() -> None:
    small = parse_scenario(family_scenario(3, 5, "uniform"))
    assert small.bounds == ((0.0, 10.0), (0.0, 10.0)) and small.max_steps == 100
    big = parse_scenario(family_scenario(3, 20, "uniform"))
    assert big.bounds[0][1] == pytest.approx(20.0) and big.max_steps == 200
    (_, w), (_, h) = parse_scenario(family_scenario(3, 20, "corridor")).bounds
    assert w == pytest.approx(4 * h, rel=0.02)


def test_grid_targets_are_distinct_cells_and_clusters_are_tighter_than_uniform() -> None:
    grid = parse_scenario(family_scenario(2, 12, "grid"))
    assert len({t.position for t in grid.targets}) == 12
    xs = {t.position[0] for t in grid.targets}
    assert len(xs) < 12  # columns repeat: a grid, not a scatter

    def spread(layout: str) -> float:
        import numpy as np

        pos = np.array([t.position for t in parse_scenario(family_scenario(2, 64, layout, seed=1)).targets])
        return float(np.linalg.norm(pos[:, None] - pos[None], axis=-1).mean())

    assert spread("clustered") < spread("uniform")


def test_the_same_seed_gives_the_same_scenario_and_another_seed_another() -> None:
    for layout in LAYOUTS:
        a, b = family_scenario(4, 30, layout, seed=7), family_scenario(4, 30, layout, seed=7)
        assert json.dumps(a) == json.dumps(b)
    assert family_scenario(4, 30, "uniform", seed=7) != family_scenario(4, 30, "uniform", seed=8)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((0, 5, "uniform", 0), "agents"),
        ((2, 0, "uniform", 0), "targets"),
        ((2, 5, "hexagonal", 0), "layout"),
        ((2, 5, "uniform", -1), "seed"),
        ((2.5, 5, "uniform", 0), "agents"),
        ((True, 5, "uniform", 0), "agents"),
    ],
)
def test_bad_arguments_name_themselves(args, message) -> None:
    with pytest.raises(ScenarioError, match=message):
        family_scenario(*args)


def test_the_larger_presets_are_presets_and_a_policy_of_their_shape_evaluates() -> None:
    for name, (agents, targets, _, _) in FAMILY_PRESETS.items():
        scenario = load_scenario(f"preset:{name}")
        assert scenario is PRESETS[name] and scenario.name == name
        assert (scenario.n_agents, scenario.n_targets) == (agents, targets)
    short = PRESETS["field-10x60"].model_copy(update={"max_steps": 3})
    report = evaluate(
        short, init_network(short, seed=0).to_bundle()[0], attacks=["uniform"], epsilons=[0.05], episodes=4
    )
    assert [c["attack"] for c in report["conditions"]] == ["none", "uniform"]


# ------------------------------------------------------------------------------ the CLI


def test_cli_prints_the_scenario_and_writes_it_with_o(capsys, tmp_path) -> None:
    assert (
        main(["scenario", "generate", "--agents", "10", "--targets", "60", "--layout", "clustered", "--seed", "5"]) == 0
    )
    printed, err = capsys.readouterr()
    assert err == ""
    scenario = parse_scenario(printed)
    assert scenario == parse_scenario(family_scenario(10, 60, "clustered", 5))
    out = tmp_path / "s.json"
    assert (
        main(
            [
                "scenario",
                "generate",
                "--agents",
                "10",
                "--targets",
                "60",
                "--layout",
                "clustered",
                "--seed",
                "5",
                "-o",
                str(out),
            ]
        )
        == 0
    )
    assert capsys.readouterr().out == ""
    assert scenario_sha256(load_scenario(str(out))) == scenario_sha256(scenario)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--agents", "0", "--targets", "4"], "agents must be"),
        (["--agents", "2", "--targets", "5000"], "targets must be"),
        (["--agents", "2", "--targets", "4", "--seed", "-3"], "seed must be"),
        (["--agents", "2", "--targets", "4", "--layout", "ring"], "invalid choice"),
        (["--agents", "two", "--targets", "4"], "invalid int"),
        (["--targets", "4"], "--agents"),
    ],
)
def test_cli_bad_arguments_exit_2_with_one_line(capsys, argv, message) -> None:
    with pytest.raises(SystemExit) as raised:
        code = main(["scenario", "generate", *argv])
        raise SystemExit(code)
    out, err = capsys.readouterr()
    assert raised.value.code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and message in err and "Traceback" not in err
