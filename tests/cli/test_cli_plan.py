"""SPEC v2 §8: `harvest plan` and `harvest baseline astar|ddqn` print plans whose actions
`harvest simulate` replays to the same ECT; errors are one line with exit status 2."""

from __future__ import annotations

import json

import pytest

from harvest_cli.main import main

DETOUR = {
    "name": "detour",
    "targets": [{"position": [2.0, 2.0], "data": 3.0, "bandwidth": 1.0, "k": 1.0}],
    "agents": [{"start": [0.0, 0.0], "final": [4.0, 0.0]}],
    "height": 0.5,
    "rho_max": 1.0,
    "max_steps": 30,
    "arrive_tol": 0.05,
    "bounds": [[0.0, 5.0], [0.0, 5.0]],
}
PLAN_KEYS = {"ect", "steps", "lower_bound", "actions", "source"}


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def scenario_file(tmp_path):
    path = tmp_path / "detour.json"
    path.write_text(json.dumps(DETOUR))
    return str(path)


def replayed_ect(capsys, tmp_path, scenario: str, actions: list) -> float:
    actions_file = tmp_path / "actions.json"
    actions_file.write_text(json.dumps(actions))
    code, out, _ = run(capsys, "simulate", "--scenario", scenario, "--actions", str(actions_file))
    assert code == 0
    return json.loads(out)["ect"]


@pytest.mark.parametrize(
    "command",
    [
        ["plan", "--restarts", "4", "--iterations", "30"],
        ["baseline", "astar", "--time-limit", "5"],
        ["baseline", "astar", "--time-limit", "5", "--improved"],
    ],
)
def test_plans_replay_to_their_ect(capsys, tmp_path, scenario_file, command) -> None:
    code, out, err = run(capsys, *command, "--scenario", scenario_file)
    assert code == 0, err
    plan = json.loads(out)
    assert set(plan) >= PLAN_KEYS
    assert plan["ect"] >= plan["lower_bound"]
    assert abs(replayed_ect(capsys, tmp_path, scenario_file, plan["actions"]) - plan["ect"]) <= 1e-9
    if command[0] == "plan":
        assert "plan: horizon" in err  # progress on stderr, JSON alone on stdout


def test_ddqn_command_defaults_are_the_trainers() -> None:
    """The CLI parses without importing torch, so it repeats DDQNConfig's defaults: they must agree
    (the shipped DDQN bundles are rebuilt by the command with its defaults)."""
    from harvest_cli.main import build_parser
    from harvest_core.planning.ddqn import DDQNConfig

    args = build_parser().parse_args(["baseline", "ddqn", "--scenario", "preset:paper-4-targets"])
    cfg = DDQNConfig()
    assert (args.transitions, args.train_max_steps, args.lambda_travel, args.seed) == (
        cfg.transitions,
        cfg.max_steps,
        cfg.lambda_travel,
        cfg.seed,
    )


def test_ddqn_trains_saves_and_replays(capsys, tmp_path, scenario_file) -> None:
    q = tmp_path / "q.safetensors"
    code, out, err = run(
        capsys, "baseline", "ddqn", "--scenario", scenario_file, "--transitions", "64", "--save", str(q), "--quiet"
    )
    assert code == 0, err
    trained = json.loads(out)
    code, out, err = run(capsys, "baseline", "ddqn", "--scenario", scenario_file, "--load", str(q), "--quiet")
    assert code == 0, err
    assert json.loads(out)["ect"] == trained["ect"]
    assert abs(replayed_ect(capsys, tmp_path, scenario_file, trained["actions"]) - trained["ect"]) <= 1e-9


@pytest.mark.parametrize(
    ("argv", "pattern"),
    [
        (["plan", "--scenario", "preset:nope"], "unknown preset"),
        (
            ["baseline", "ddqn", "--scenario", "preset:paper-4-targets", "--load", "/nonexistent.safetensors"],
            "cannot read policy file '/nonexistent.safetensors': No such file",
        ),
    ],
)
def test_errors_are_one_line(capsys, argv, pattern) -> None:
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == ""
    assert len(err.splitlines()) == 1 and pattern in err, err


def test_bad_time_limit_is_a_usage_error(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["plan", "--scenario", "preset:paper-4-targets", "--time-limit", "-1"])
    assert exc.value.code == 2
    assert len(capsys.readouterr().err.splitlines()) == 1


def test_evaluate_reference_block(capsys, moving_policy_file) -> None:
    # A tiny planning budget keeps the test fast: the plan is then cut short (its source says so).
    code, out, err = run(
        capsys,
        "evaluate",
        "--scenario",
        "preset:paper-4-targets",
        "--policy",
        str(moving_policy_file),
        "--episodes",
        "1",
        "--reference",
        "--reference-time-limit",
        "0.3",
    )
    assert code == 0, err
    ref = json.loads(out)["reference"]
    assert set(ref) >= {"lower_bound", "best_known_ect", "best_known_source", "optimality_gap"}
    assert ref["best_known_ect"] >= ref["lower_bound"]
    # The proved bound, cut by the same tiny limit, still never falls below the simple one.
    assert ref["best_known_ect"] >= ref["proved_lower_bound"] >= ref["lower_bound"]
    assert "planning the reference" in err


def test_bound_prints_a_certified_bound_no_plan_beats(capsys, tmp_path, scenario_file) -> None:
    code, out, err = run(capsys, "plan", "--scenario", scenario_file, "--quiet", "--time-limit", "20")
    assert code == 0, err
    planned = json.loads(out)["ect"]
    code, out, err = run(
        capsys, "bound", "--scenario", scenario_file, "--time-limit", "60", "--out", str(tmp_path / "b")
    )
    assert code == 0, err
    bound = json.loads(out)
    assert {"lower_bound", "simple_lower_bound", "method", "certificate"} <= set(bound)
    assert json.loads((tmp_path / "b").read_text()) == bound
    # The detour to the target costs more than the straight flight the simple bound knows of.
    assert bound["simple_lower_bound"] == 4.0 < bound["lower_bound"] <= planned
    assert bound["certificate"]["kind"] == "lagrangian" and bound["certificate"]["horizon"] == bound["lower_bound"]
    assert "bound: cell" in err  # progress on stderr


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--time-limit", "0"], "--time-limit: must be between 0 (excluded) and 86400 seconds"),
        (["--upper", "-3"], "--upper: must be a positive ECT"),
        (["--upper", "x"], "--upper: expected a number, got 'x'"),
        (["--max-table-mb", "0.5"], "--max-table-mb: must be between 1 and 100000 MB"),
    ],
)
def test_bound_refuses_bad_arguments_in_one_line(capsys, scenario_file, argv, message) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["bound", "--scenario", scenario_file, *argv])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and message in err and len(err.strip().splitlines()) == 1
