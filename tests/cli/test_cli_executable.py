"""SPEC §8: `--help`, no command, and the real `python -m harvest_cli.main` executable."""

from __future__ import annotations

import json
import os
import subprocess

import pytest

from harvest_cli.main import main
from harvest_core.sim.scenario import PRESETS
from tests.cli.cli_calls import HARVEST, assert_one_line_error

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
    from harvest_core.policies.network import init_network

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
