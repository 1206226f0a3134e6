"""What a new user meets first, one test each: --version, presets show, attacks,
the README's actions file, file modes, policy init --force, inspect's metadata, and train's
--out folders, first log line, ETA, shipped horizon and --resume without repeating flags."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pytest

from harvest_cli import train_command
from harvest_cli.errors import OneLineParser
from harvest_cli.main import main
from harvest_core import __version__
from harvest_core.policies.bundle import load_bundle
from harvest_core.sim.scenario import PRESETS, load_scenario

REPO = Path(__file__).resolve().parents[2]


def run(capsys, *argv: str) -> tuple[int, str, str]:
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse's --version exits
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def umask() -> int:
    current = os.umask(0o022)
    os.umask(current)
    return current


def test_version(capsys) -> None:
    code, out, _ = run(capsys, "--version")
    assert code == 0 and out.strip() == f"harvest {__version__}"


def test_presets_show_writes_a_scenario_file(capsys, tmp_path) -> None:
    path = tmp_path / "sub" / "s.json"
    assert run(capsys, "presets", "show", "paper-5-targets", "--out", str(path))[0] == 0
    assert load_scenario(str(path)) == PRESETS["paper-5-targets"]
    code, out, _ = run(capsys, "presets", "show", "preset:paper-4-targets")
    assert code == 0 and json.loads(out) == PRESETS["paper-4-targets"].model_dump(mode="json")
    code, _, err = run(capsys, "presets", "show", "nope")
    assert code == 2 and "unknown preset" in err
    assert run(capsys, "presets")[0] == 0  # still lists without a subcommand


def test_attacks_lists_settings_with_defaults(capsys) -> None:
    code, out, _ = run(capsys, "attacks", "--json")
    catalog = {a["name"]: a for a in json.loads(out)}
    from harvest_core.attacks import ATTACK_NAMES

    assert code == 0 and set(catalog) == set(ATTACK_NAMES)
    assert {"none", "uniform", "learned", "pgd", "optimal", "critic"} <= set(catalog)
    assert catalog["pgd"]["settings"]["steps"]["default"] == 10
    assert catalog["pgd"]["settings"]["step_size"]["default"] == 0.25
    assert catalog["uniform"]["settings"]["support"]["enum"] == ["symmetric", "positive"]
    assert catalog["learned"]["settings"]["hidden"]["default"] == [64, 64]
    code, out, _ = run(capsys, "attacks")
    assert code == 0 and "steps = 10" in out and "--attack-settings" in out


def test_the_readme_actions_file_exists_and_simulates(capsys) -> None:
    path = REPO / "docs" / "examples" / "actions.json"
    assert "docs/examples/actions.json" in (REPO / "README.md").read_text()
    code, out, _ = run(capsys, "simulate", "--scenario", "preset:paper-4-targets", "--actions", str(path))
    assert code == 0 and json.loads(out)["positions"][3][0] == [3.0, 1.0]


def test_reports_and_bundles_are_written_readable(capsys, tmp_path) -> None:
    policy, report = tmp_path / "p.safetensors", tmp_path / "r" / "report.json"
    assert (
        run(capsys, "policy", "init", "--scenario", "preset:paper-4-targets", "--out", str(policy), "--hidden", "4")[0]
        == 0
    )
    scenario = tmp_path / "s.json"
    scenario.write_text(json.dumps({**PRESETS["paper-4-targets"].model_dump(mode="json"), "max_steps": 3}))
    assert (
        run(
            capsys,
            "evaluate",
            "--scenario",
            str(scenario),
            "--policy",
            str(policy),
            "--episodes",
            "1",
            "--quiet",
            "--out",
            str(report),
        )[0]
        == 0
    )
    for path in (policy, report):
        assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask(), path


def test_policy_init_refuses_to_overwrite_without_force(capsys, tmp_path) -> None:
    path = tmp_path / "p.safetensors"
    argv = ("policy", "init", "--scenario", "preset:paper-4-targets", "--out", str(path), "--hidden", "4")
    assert run(capsys, *argv, "--seed", "1")[0] == 0
    before = path.read_bytes()
    code, _, err = run(capsys, *argv, "--seed", "2")
    assert code == 2 and "--force" in err and path.read_bytes() == before
    assert run(capsys, *argv, "--seed", "2", "--force")[0] == 0 and path.read_bytes() != before


def test_inspect_prints_training_metadata_as_an_object(capsys) -> None:
    code, out, _ = run(capsys, "policy", "inspect", str(REPO / "policies" / "paper-4-targets.safetensors"))
    training = json.loads(out)["metadata"]["harvest.training"]
    assert code == 0 and isinstance(training, dict) and isinstance(training["config"]["train_max_steps"], int)


TINY = [
    "--steps",
    "512",
    "--num-envs",
    "16",
    "--train-max-steps",
    "8",
    "--config",
    '{"rollout_steps": 16, "hidden": [8, 8], "critic_hidden": [8, 8], "update_epochs": 1, "eval_every": 3, '
    '"log_every": 1}',
]


@pytest.fixture
def tiny_file(tmp_path) -> Path:
    """One agent, one target (as tests/training's tiny_scenario)."""
    path = tmp_path / "tiny.json"
    path.write_text(
        json.dumps(
            {
                "name": "tiny",
                "targets": [{"position": [1.0, 1.0], "data": 1.0, "bandwidth": 2.0, "k": 0.7}],
                "agents": [{"start": [0.0, 0.0], "final": [0.0, 2.5]}],
                "height": 0.5,
                "rho_max": 1.0,
                "max_steps": 12,
                "arrive_tol": 0.05,
                "bounds": [[0.0, 3.0], [0.0, 3.0]],
            }
        )
    )
    return path


def test_train_creates_out_folders_logs_no_nan_and_an_eta(capsys, tmp_path, tiny_file) -> None:
    out = tmp_path / "runs" / "new" / "p.safetensors"
    assert train_command.main(["--scenario", str(tiny_file), "--out", str(out), *TINY]) == 0
    assert out.exists()
    lines = capsys.readouterr().err.splitlines()
    assert lines[0].startswith("training tiny: 512 env steps")
    first = lines[1]
    assert first.startswith("update 1/2") and "eta " in first, first
    assert "nan" not in first and "inf" not in first, first


def test_resume_needs_no_repeated_flags_and_refuses_changes(capsys, tmp_path, tiny_file) -> None:
    out = tmp_path / "p.safetensors"
    assert train_command.main(["--scenario", str(tiny_file), "--out", str(out), "--quiet", *TINY]) == 0
    ckpt = tmp_path / "p.ckpt.pt"
    # Only the scenario, the output and the checkpoint: the run's settings come from it; more steps continue it.
    assert (
        train_command.main(["--scenario", str(tiny_file), "--out", str(out), "--resume", str(ckpt), "--steps", "768"])
        == 0
    )
    err = capsys.readouterr().err
    assert "update 3/3" in err, err
    training = json.loads(load_bundle(out).metadata["harvest.training"])
    assert training["config"]["num_envs"] == 16 and training["env_steps"] == 768
    assert (
        train_command.main(["--scenario", str(tiny_file), "--out", str(out), "--resume", str(ckpt), "--num-envs", "32"])
        == 2
    )
    assert "num_envs" in capsys.readouterr().err


def test_train_defaults_to_the_shipped_horizon_on_the_paper_presets() -> None:
    parser = OneLineParser()
    train_command.add_arguments(parser)
    args = parser.parse_args(["--scenario", "preset:paper-5-targets", "--out", "x"])
    shipped = json.loads(load_bundle(REPO / "policies" / "paper-5-targets.safetensors").metadata["harvest.training"])
    assert (
        train_command.build_config(args, preset="paper-5-targets").train_max_steps
        == shipped["config"]["train_max_steps"]
        != 30
    )
    assert train_command.build_config(args).train_max_steps == 30
    assert train_command.shipped_horizon("not-a-preset") is None


def test_spec_is_in_docs_and_cited_by_help(capsys) -> None:
    assert "## 5. Observation and policy bundle" in (REPO / "docs" / "SPEC.md").read_text()
    code, out, _ = run(capsys, "--help")
    assert code == 0 and "docs/SPEC.md" in out


def test_light_commands_do_not_import_torch() -> None:
    import subprocess
    import sys

    from harvest_cli.policy_commands import SOURCES
    from harvest_core.policies.imports import SOURCES as CORE_SOURCES

    assert SOURCES == CORE_SOURCES
    code = (
        "import sys; from harvest_cli.main import main\n"
        "for argv in (['presets'], ['report', 'summary', sys.argv[1]]): main(argv)\n"
        "assert 'torch' not in sys.modules, 'torch imported'"
    )
    report = REPO / "tests" / "cli" / "data" / "report.json"
    result = subprocess.run(
        [sys.executable, "-c", code, str(report)],
        capture_output=True,
        text=True,
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        timeout=120,
    )
    assert result.returncode == 0, result.stderr


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--scenario", "paper-4-targets"], "(the preset is preset:paper-4-targets)"),
        (
            ["--gate", "max_degradation: 0.1"],
            "is neither inline JSON (an object starts with '{') nor a file that exists",
        ),
        (["--gate", "{}"], "no threshold given; set at least one of max_degradation"),
        (["--attack", "pgd", "--epsilon", "2"], "epsilons[0]: 2 is over the default limit of 1"),
        (
            ["--attack", "pgd", "--epsilon", "0.1", "--attack-settings", '{"pgd": {"step": 3}}'],
            "(known fields: steps, step_size",
        ),
    ],
)
def test_evaluate_mistakes_say_what_to_do(capsys, argv: list[str], needle: str) -> None:
    base = {"--scenario": "preset:paper-4-targets", "--policy": str(REPO / "policies" / "paper-4-targets.safetensors")}
    for flag, value in base.items():
        if flag not in argv:
            argv = [flag, value, *argv]
    code, _, err = run(capsys, "evaluate", *argv, "--episodes", "1", "--quiet")
    assert code == 2 and needle in err and err.count("\n") == 1, err


def test_attacks_says_which_apply_to_a_policy(capsys, tmp_path) -> None:
    path = tmp_path / "lattice.safetensors"
    code, _, err = run(
        capsys, "policy", "init", "--scenario", "preset:paper-4-targets", "--action-head", "lattice", "--out", str(path)
    )
    assert code == 0, err
    code, out, _ = run(capsys, "attacks", "--json", "--policy", str(path))
    catalog = {a["name"]: a for a in json.loads(out)}
    assert code == 0 and catalog["pgd"]["applies"] and catalog["uniform"]["applies"]
    assert not catalog["critic"]["applies"] and "critic tensors" in catalog["critic"]["refused"]
    code, out, _ = run(capsys, "attacks", "--policy", str(path))
    assert code == 0 and "REFUSED: attack 'critic' needs" in out
