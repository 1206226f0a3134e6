"""SPEC §8: the command line that outside checks call. Most tests call
`harvest_cli.main.main(argv)` in-process (capsys); a few run the real executable."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from harvest_cli.main import main
from harvest_core.bundle import load_bundle
from harvest_core.evaluate import evaluate
from harvest_core.scenario import PRESETS, load_scenario

SIMULATE_KEYS = {
    "steps",
    "completed",
    "ect",
    "hover_time",
    "travel_time",
    "target_completion_times",
    "target_estimated",
    "collected",
    "positions",
}
HARVEST = [sys.executable, "-m", "harvest_cli.main"]


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code: int, out: str, err: str, pattern: str = "") -> None:
    assert code == 2
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("harvest: error: "), err
    assert "Traceback" not in err
    if pattern:
        assert pattern in lines[0], lines[0]


@pytest.fixture
def short_paper4(tmp_path) -> Path:
    """paper-4-targets with max_steps 12 (fast), as a scenario file."""
    path = tmp_path / "short4.json"
    path.write_text(
        json.dumps({**PRESETS["paper-4-targets"].model_dump(mode="json"), "name": "short4", "max_steps": 12})
    )
    return path


@pytest.fixture
def tiny_file(tmp_path) -> Path:
    """One target at the origin (data 5, rate 2 when hovering over it), one agent 1 west of
    it whose destination is the target."""
    path = tmp_path / "tiny.json"
    path.write_text(
        json.dumps(
            {
                "targets": [{"position": [0, 0], "data": 5, "bandwidth": 1, "k": 3}],
                "agents": [{"start": [-1, 0], "final": [0, 0]}],
                "height": 1,
                "rho_max": 1,
                "max_steps": 30,
                "arrive_tol": 0.05,
            }
        )
    )
    return path


# ---------------------------------------------------------------------------- presets


def test_presets_lists_both(capsys) -> None:
    code, out, err = run(capsys, "presets")
    assert code == 0 and err == ""
    assert "preset:paper-4-targets" in out and "preset:paper-5-targets" in out


def test_presets_json_is_the_scenarios(capsys) -> None:
    code, out, _ = run(capsys, "presets", "--json")
    assert code == 0
    assert json.loads(out) == {name: s.model_dump(mode="json") for name, s in PRESETS.items()}


# --------------------------------------------------------------------------- simulate


def test_simulate_prints_the_spec_keys_and_hovers_beyond_the_actions(capsys, tiny_file, tmp_path) -> None:
    actions = tmp_path / "a.json"
    actions.write_text(json.dumps([[[1.0, 0.0]]]))  # one move onto the target, then hover
    code, out, err = run(capsys, "simulate", "--scenario", str(tiny_file), "--actions", str(actions))
    assert code == 0 and err == ""
    result = json.loads(out)
    assert set(result) == SIMULATE_KEYS
    assert result["completed"] is True
    assert result["steps"] > 1  # finished by hovering after the list ran out
    assert all(p == [[0.0, 0.0]] for p in result["positions"][1:])
    assert len(result["positions"]) == len(result["collected"]) == result["steps"] + 1
    assert result["collected"][-1] == [5.0]
    assert result["ect"] == pytest.approx(result["steps"], abs=1e-12)
    assert result["target_estimated"] == [False]


def test_simulate_stops_when_done(capsys, tiny_file, tmp_path) -> None:
    actions = tmp_path / "a.json"
    actions.write_text(json.dumps([[[1.0, 0.0]]] + [[[0.0, 0.0]]] * 25 + [[[1.0, math.pi]]] * 4))
    code, out, _ = run(capsys, "simulate", "--scenario", str(tiny_file), "--actions", str(actions))
    result = json.loads(out)
    assert code == 0
    assert result["completed"] is True
    assert result["steps"] < 26  # the moves away at the end never ran
    assert result["positions"][-1] == [[0.0, 0.0]]


def test_simulate_from_stdin_on_a_preset(capsys, monkeypatch) -> None:
    import io

    monkeypatch.setattr(sys, "stdin", io.StringIO(json.dumps([[[1, 0], [1, 0], [1, 0]]])))
    code, out, _ = run(capsys, "simulate", "--scenario", "preset:paper-5-targets", "--actions", "-")
    assert code == 0
    result = json.loads(out)
    assert result["steps"] == 100 and result["completed"] is False
    assert result["positions"][1] == [[1.0, 0.0]] * 3


@pytest.mark.parametrize(
    "actions",
    ['{"not": "a list"}', "[[[1, 0], [1, 0]]]", '[[[1, "x"]]]', "[[[NaN, 0]]]", "not json"],
)
def test_simulate_bad_actions_is_one_line(capsys, tiny_file, tmp_path, actions: str) -> None:
    path = tmp_path / "a.json"
    path.write_text(actions)
    assert_one_line_error(*run(capsys, "simulate", "--scenario", str(tiny_file), "--actions", str(path)))


def test_simulate_missing_actions_file(capsys, tiny_file, tmp_path) -> None:
    assert_one_line_error(
        *run(capsys, "simulate", "--scenario", str(tiny_file), "--actions", str(tmp_path / "none.json")), "cannot read"
    )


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


# ---------------------------------------------------------------------- policy init/inspect


def test_policy_init_then_inspect(capsys, tmp_path) -> None:
    path = tmp_path / "sub" / "p.safetensors"
    code, out, err = run(
        capsys,
        "policy",
        "init",
        "--scenario",
        "preset:paper-5-targets",
        "--out",
        str(path),
        "--hidden",
        "32",
        "16",
        "--activation",
        "relu",
        "--action-head",
        "unit_squash",
        "--seed",
        "5",
    )
    assert code == 0 and err == ""
    made = json.loads(out)
    assert made["out"] == str(path)
    code, out, err = run(capsys, "policy", "inspect", str(path))
    assert code == 0 and err == ""
    info = json.loads(out)
    assert info["sha256"] == made["sha256"] == load_bundle(path).sha256
    assert (
        info["manifest"]
        == made["manifest"]
        == {
            "format_version": 1,
            "n_agents": 3,
            "n_targets": 5,
            "hidden": [32, 16],
            "activation": "relu",
            "action_head": "unit_squash",
        }
    )
    assert info["tensors"]["actor.0.weight"] == {"shape": [32, 11], "dtype": "F32"}
    assert info["tensors"]["actor.2.weight"] == {"shape": [6, 16], "dtype": "F32"}
    assert info["tensors"]["obs_scale"]["shape"] == [11]


def test_policy_init_is_deterministic_per_seed(capsys, tmp_path) -> None:
    a, b, c = (tmp_path / f"{n}.safetensors" for n in "abc")
    for path, seed in ((a, "1"), (b, "1"), (c, "2")):
        assert (
            run(capsys, "policy", "init", "--scenario", "preset:paper-4-targets", "--out", str(path), "--seed", seed)[0]
            == 0
        )
    assert a.read_bytes() == b.read_bytes() != c.read_bytes()


def test_policy_init_unknown_preset_and_bad_hidden(capsys, tmp_path) -> None:
    assert_one_line_error(
        *run(capsys, "policy", "init", "--scenario", "preset:paper-6-targets", "--out", str(tmp_path / "p")),
        "unknown preset",
    )
    assert_one_line_error(
        *run(
            capsys,
            "policy",
            "init",
            "--scenario",
            "preset:paper-4-targets",
            "--out",
            str(tmp_path / "p"),
            "--hidden",
            "0",
        ),
        "hidden",
    )


# ------------------------------------------------------------------------------- help


@pytest.mark.parametrize(
    "argv",
    [[], ["presets"], ["simulate"], ["evaluate"], ["policy"], ["policy", "init"], ["policy", "inspect"]],
)
def test_help_exits_zero(capsys, argv: list[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main([*argv, "--help"])
    assert info.value.code == 0
    out, _ = capsys.readouterr()
    assert out.startswith("usage: harvest")


def test_no_command_prints_help_and_exits_two(capsys) -> None:
    assert main([]) == 2
    out, err = capsys.readouterr()
    assert out == "" and "usage: harvest" in err


# ------------------------------------------------------------------ the real executable


@pytest.fixture(scope="module")
def real_runs(tmp_path_factory, hostile_builder):
    """A few `python -m harvest_cli.main` processes, started together (each pays the imports
    once; in parallel they cost about half): a real evaluation, and a pickle whose unpickling
    would write a marker file handed to `policy inspect` and to `evaluate`."""
    tmp = tmp_path_factory.mktemp("real")
    scenario = tmp / "s.json"
    scenario.write_text(json.dumps({**PRESETS["paper-4-targets"].model_dump(mode="json"), "max_steps": 6}))
    policy = tmp / "p.safetensors"
    from harvest_core.policy import init_network

    policy.write_bytes(init_network(PRESETS["paper-4-targets"], seed=0).to_bundle()[1])
    marker = tmp / "PWNED"
    evil = tmp / "evil.safetensors"
    evil.write_bytes(hostile_builder("pickle_reduce_marker", marker))
    evil_pt = tmp / "evil.pt"
    evil_pt.write_bytes(hostile_builder("torch_save_zip", marker))
    report = tmp / "r.json"
    commands = {
        "evaluate": [
            "evaluate",
            "--scenario",
            str(scenario),
            "--policy",
            str(policy),
            "--attack",
            "uniform",
            "--epsilon",
            "0.05",
            "--episodes",
            "2",
            "--out",
            str(report),
        ],
        "inspect_pickle": ["policy", "inspect", str(evil)],
        "evaluate_torch_save": ["evaluate", "--scenario", "preset:paper-4-targets", "--policy", str(evil_pt)],
    }
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    env.pop("HARVEST_DEBUG", None)
    procs = {
        name: subprocess.Popen(
            [*HARVEST, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp
        )
        for name, argv in commands.items()
    }
    results = {}
    for name, proc in procs.items():
        out, err = proc.communicate(timeout=120)
        results[name] = (proc.returncode, out, err)
    return results, report, marker


@pytest.mark.slow
def test_real_evaluate_prints_pure_json(real_runs) -> None:
    results, report, _ = real_runs
    code, out, err = results["evaluate"]
    assert code == 0, err
    assert json.loads(out)["conditions"][1]["attack"] == "uniform"
    assert report.read_text() == out
    assert "evaluate" in err and "Traceback" not in err


@pytest.mark.slow
@pytest.mark.parametrize(("name", "pattern"), [("inspect_pickle", "pickle"), ("evaluate_torch_save", "zip")])
def test_real_hostile_files_are_exit_two_one_line_and_never_run(real_runs, name: str, pattern: str) -> None:
    results, _, marker = real_runs
    assert_one_line_error(*results[name], pattern)
    assert not marker.exists()


@pytest.mark.parametrize(
    "content", [b"\xff\xfe not utf-8", b"[" * 100_000 + b"]" * 100_000], ids=["not-utf8", "deeply-nested"]
)
def test_bad_actions_file_is_one_line(capsys, tmp_path, content: bytes) -> None:
    actions = tmp_path / "actions.json"
    actions.write_bytes(content)
    code, out, err = run(capsys, "simulate", "--scenario", "preset:paper-4-targets", "--actions", str(actions))
    assert_one_line_error(code, out, err, "actions file")


@pytest.mark.parametrize("hidden", [["5000"], ["0"], ["8"] * 17])
def test_policy_init_refuses_bad_hidden_sizes_in_one_line(capsys, tmp_path, hidden: list[str]) -> None:
    code, out, err = run(
        capsys,
        "policy",
        "init",
        "--scenario",
        "preset:paper-4-targets",
        "--out",
        str(tmp_path / "p.safetensors"),
        "--hidden",
        *hidden,
    )
    assert_one_line_error(code, out, err, "--hidden")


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
