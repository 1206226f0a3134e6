"""SPEC §8: `harvest evaluate` (in-process, capsys): the report on stdout, progress on
stderr, and every user error as one line with exit status 2."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from harvest_core.evaluation.evaluate import evaluate
from harvest_core.policies.bundle import load_bundle
from harvest_core.sim.scenario import PRESETS, load_scenario
from tests.cli.cli_calls import assert_one_line_error, run

# --------------------------------------------------------------------------- evaluate


@pytest.fixture
def short_policy(tmp_path, short_paper4, capsys) -> Path:
    path = tmp_path / "p.safetensors"
    code, out, _ = run(capsys, "policy", "init", "--scenario", str(short_paper4), "--out", str(path), "--seed", "3")
    assert code == 0
    return path


def test_evaluate_stdout_is_the_report_and_progress_goes_to_stderr(
    capsys, tmp_path, short_paper4, short_policy
) -> None:
    out_file = tmp_path / "reports" / "r.json"
    code, out, err = run(
        capsys,
        "evaluate",
        "--scenario",
        str(short_paper4),
        "--policy",
        str(short_policy),
        "--attack",
        "uniform",
        "--epsilon",
        "0.05",
        "0.1",
        "--episodes",
        "3",
        "--seed",
        "7",
        "--out",
        str(out_file),
    )
    assert code == 0
    report = json.loads(out)  # nothing but JSON on stdout
    assert out_file.read_text() == out
    assert err.strip(), "progress is expected on stderr"
    assert "{" not in err
    assert [(c["attack"], c["epsilon"]) for c in report["conditions"]] == [
        ("none", 0.0),
        ("uniform", 0.05),
        ("uniform", 0.1),
    ]
    assert report["seed"] == 7 and report["episodes"] == 3
    # The same numbers as the library call.
    lib = evaluate(
        load_scenario(str(short_paper4)),
        load_bundle(short_policy),
        attacks=["uniform"],
        epsilons=[0.05, 0.1],
        episodes=3,
        seed=7,
    )
    assert report == json.loads(json.dumps(lib))


def test_evaluate_quiet_has_empty_stderr(capsys, short_paper4, short_policy) -> None:
    code, out, err = run(
        capsys, "evaluate", "--scenario", str(short_paper4), "--policy", str(short_policy), "--episodes", "2", "--quiet"
    )
    assert code == 0 and err == ""
    assert [c["attack"] for c in json.loads(out)["conditions"]] == ["none"]


def test_evaluate_errors_are_one_line(capsys, tmp_path, short_paper4, short_policy) -> None:
    pol = str(short_policy)
    assert_one_line_error(
        *run(capsys, "evaluate", "--scenario", str(tmp_path / "missing.json"), "--policy", pol), "cannot read scenario"
    )
    assert_one_line_error(*run(capsys, "evaluate", "--scenario", "preset:nope", "--policy", pol), "unknown preset")
    assert_one_line_error(
        *run(capsys, "evaluate", "--scenario", str(short_paper4), "--policy", str(tmp_path / "none.safetensors")),
        "cannot read policy",
    )
    assert_one_line_error(
        *run(capsys, "evaluate", "--scenario", str(short_paper4), "--policy", pol, "--episodes", "0"), "episodes"
    )
    assert_one_line_error(
        *run(
            capsys,
            "evaluate",
            "--scenario",
            str(short_paper4),
            "--policy",
            pol,
            "--attack",
            "nonsense",
            "--epsilon",
            "0.1",
        ),
        "unknown attack",
    )
    assert_one_line_error(
        *run(capsys, "evaluate", "--scenario", str(short_paper4), "--policy", pol, "--attack", "uniform"), "epsilon"
    )
    assert_one_line_error(
        *run(
            capsys,
            "evaluate",
            "--scenario",
            str(short_paper4),
            "--policy",
            pol,
            "--attack",
            "uniform",
            "--epsilon",
            "nan",
        ),
        "epsilon",
    )
    # A policy made for 5 targets against a 4-target scenario.
    assert_one_line_error(*run(capsys, "evaluate", "--scenario", "preset:paper-5-targets", "--policy", pol), "targets")
    # `policy init` writes no critic: the critic attack is refused before anything runs.
    assert_one_line_error(
        *run(
            capsys,
            "evaluate",
            "--scenario",
            str(short_paper4),
            "--policy",
            pol,
            "--attack",
            "critic",
            "--epsilon",
            "0.05",
        ),
        "critic tensors",
    )


def test_evaluate_refuses_a_policy_with_the_wrong_number_of_agents(capsys, tmp_path, make_scenario) -> None:
    # A bundle made for 2 agents and 4 targets, evaluated on paper-4-targets (3 agents).
    scenario = tmp_path / "two.json"
    two = PRESETS["paper-4-targets"].model_dump(mode="json")
    two["agents"] = two["agents"][:2]
    scenario.write_text(json.dumps(two))
    policy = tmp_path / "two.safetensors"
    assert run(capsys, "policy", "init", "--scenario", str(scenario), "--out", str(policy))[0] == 0
    assert_one_line_error(
        *run(capsys, "evaluate", "--scenario", "preset:paper-4-targets", "--policy", str(policy), "--episodes", "1"),
        "2 agents",
    )


@pytest.mark.parametrize(
    ("content", "pattern"),
    [
        ("{nope", "JSON"),
        ('{"targets": []}', "targets"),
        (json.dumps({**PRESETS["paper-4-targets"].model_dump(mode="json"), "height": 0}), "height"),
    ],
)
def test_bad_scenario_file_is_one_line(capsys, tmp_path, content: str, pattern: str) -> None:
    path = tmp_path / "bad.json"
    path.write_text(content)
    for argv in (
        ["simulate", "--scenario", str(path), "--actions", str(path)],
        ["policy", "init", "--scenario", str(path), "--out", str(tmp_path / "p")],
    ):
        assert_one_line_error(*run(capsys, *argv), pattern)


def test_epsilon_without_attack_is_an_error(capsys, tmp_path) -> None:
    policy = tmp_path / "p.safetensors"
    assert run(capsys, "policy", "init", "--scenario", "preset:paper-4-targets", "--out", str(policy))[0] == 0
    code, out, err = run(
        capsys,
        "evaluate",
        "--scenario",
        "preset:paper-4-targets",
        "--policy",
        str(policy),
        "--epsilon",
        "0.05",
        "--quiet",
    )
    assert_one_line_error(code, out, err, "no attack")
